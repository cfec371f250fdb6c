// bench_disk: what a training robocsed writes to disk. A fresh daemon is fed
// a graph through `observe` and left training; the bench samples its data
// folder's size and the bytes the process has written to storage, and at
// the end exports the served snapshot to compare with. Each
// --persist-every-seconds value given is one run on a fresh folder, in the
// same process, so a baseline (0: every publish persisted) is measured
// beside the default.
//
//   bench_disk [--data FILE] [--triples 34000] [--seconds 150] [--dim 200]
//              [--persist-every 0,60] [--sample-seconds 10] [--daemon PATH] [--json]
//
// Figures per run: the folder's size (every sample, its maximum and at the
// end after a clean stop), one exported snapshot's size, the ratio of the
// folder to it, the bytes written (/proc/PID/io write_bytes) and that per
// hour of training, and the publishes made.
#include <CLI/CLI.hpp>
#include <cstdio>
#include <filesystem>
#include <nlohmann/json.hpp>
#include <sstream>
#include <string>
#include <thread>
#include <vector>

#include "bench/bench_daemon.h"
#include "robocse/client.h"
#include "robocse/protocol.h"

namespace {

using namespace robocse;
using bench::Clock;
using bench::SecondsBetween;
using json = nlohmann::json;
using protocol::NamedTriple;

struct Options {
  std::string data;
  size_t triples = 34000;
  double seconds = 150;
  uint32_t dim = 200;
  std::string persist_every = "0,60";
  double sample_seconds = 10;
  std::string daemon = bench::DefaultDaemonPath();
  bool json_out = false;
};

void Fail(const std::string& what) {
  std::fprintf(stderr, "bench_disk: %s\n", what.c_str());
  std::exit(1);
}

double MiB(uint64_t b) { return static_cast<double>(b) / (1 << 20); }

json RunOne(const Options& o, const std::vector<NamedTriple>& triples, double persist_every) {
  const std::string dir = (std::filesystem::temp_directory_path() /
                           ("robocse-bench-disk-" + std::to_string(::getpid()) + "-" +
                            std::to_string(static_cast<int>(persist_every * 1000))))
                              .string();
  std::filesystem::remove_all(dir);
  std::filesystem::create_directories(dir);
  const std::string db = dir + "/db";
  bench::DaemonProcess d;
  char every[32];
  std::snprintf(every, sizeof every, "%g", persist_every);
  Status s = d.Start(o.daemon,
                     {"--db", db, "--bind", "tcp://127.0.0.1:*", "--dim", std::to_string(o.dim),
                      "--persist-every-seconds", every},
                     dir + "/robocsed.log");
  if (!s.ok()) Fail(s.ToString());
  Result<std::string> ep = d.WaitListening(60);
  if (!ep.ok()) Fail(ep.status().ToString());
  ClientOptions co;
  co.endpoint = *ep;
  co.timeout_ms = 60000;
  auto client = Client::Create(co);
  if (!client.ok()) Fail(client.status().ToString());
  const auto t0 = Clock::now();
  for (size_t i = 0; i < triples.size(); i += 500) {
    protocol::ObserveRequest req;
    req.triples.assign(triples.begin() + static_cast<std::ptrdiff_t>(i),
                       triples.begin() + static_cast<std::ptrdiff_t>(std::min(triples.size(), i + 500)));
    auto r = (*client)->Observe(std::move(req));
    if (!r.ok()) Fail("observe: " + r.status().ToString());
  }
  json samples = json::array();
  uint64_t max_bytes = 0;
  for (double at = o.sample_seconds;; at += o.sample_seconds) {
    at = std::min(at, o.seconds);
    std::this_thread::sleep_until(bench::Plus(t0, at));
    const uint64_t bytes = bench::DirectoryBytes(db);
    const uint64_t written = bench::WrittenBytes(d.pid());
    max_bytes = std::max(max_bytes, bytes);
    samples.push_back({{"seconds", at}, {"folder_bytes", bytes}, {"written_bytes", written}});
    if (!o.json_out) {
      std::fprintf(stderr, "  persist every %gs, %5.0fs: folder %8.1f MiB, written %8.1f MiB\n", persist_every, at,
                   MiB(bytes), MiB(written));
    }
    if (at >= o.seconds) break;
  }
  auto ex = (*client)->Export(std::nullopt);
  if (!ex.ok()) Fail("export: " + ex.status().ToString());
  auto stats = bench::Stats(**client);
  double publishes = 0;
  if (stats.ok() && stats->training) publishes = static_cast<double>(stats->training->publishes);
  const uint64_t written = bench::WrittenBytes(d.pid());
  const double elapsed = SecondsBetween(t0, Clock::now());
  client->reset();
  d.Signal(SIGTERM, 60);
  const uint64_t after_stop = bench::DirectoryBytes(db);
  std::filesystem::remove_all(dir);
  const uint64_t snap = ex->data.size();
  return {{"persist_every_seconds", persist_every},
          {"snapshot_bytes", snap},
          {"max_folder_bytes", max_bytes},
          {"folder_bytes_after_stop", after_stop},
          {"max_folder_vs_snapshot", snap ? static_cast<double>(max_bytes) / static_cast<double>(snap) : 0.0},
          {"written_bytes", written},
          {"written_bytes_per_hour", elapsed > 0 ? static_cast<double>(written) * 3600.0 / elapsed : 0.0},
          {"publishes", publishes},
          {"seconds", elapsed},
          {"samples", samples}};
}

}  // namespace

int main(int argc, char** argv) {
  Options o;
  CLI::App app{"bench_disk: a training robocsed's data folder and bytes written, by persist cadence"};
  app.add_option("--data", o.data, "Triples file (default: ../shared/data/wn18rr/train.txt)");
  app.add_option("--triples", o.triples, "Triples observed (the file's first N)")->capture_default_str();
  app.add_option("--seconds", o.seconds, "Seconds from the first observe to the export")->capture_default_str();
  app.add_option("--dim", o.dim, "robocsed --dim")->capture_default_str();
  app.add_option("--persist-every", o.persist_every, "Comma-separated --persist-every-seconds values, one run each")
      ->capture_default_str();
  app.add_option("--sample-seconds", o.sample_seconds, "Seconds between samples")->capture_default_str();
  app.add_option("--daemon", o.daemon, "robocsed binary")->capture_default_str();
  app.add_flag("--json", o.json_out, "Print one JSON object on stdout");
  CLI11_PARSE(app, argc, argv);
  if (o.data.empty()) o.data = bench::FindDataFile("wn18rr/train.txt");
  if (o.data.empty()) Fail("no --data and no ../shared/data/wn18rr/train.txt");
  if (o.sample_seconds <= 0 || o.seconds <= 0) Fail("--seconds and --sample-seconds must be > 0");
  std::vector<double> cadences;
  {
    std::stringstream ss(o.persist_every);
    std::string item;
    while (std::getline(ss, item, ',')) {
      try {
        cadences.push_back(std::stod(item));
      } catch (const std::exception&) {
        Fail("--persist-every: '" + item + "' is not a number");
      }
    }
  }
  if (cadences.empty()) Fail("--persist-every names no value");
  const std::vector<NamedTriple> triples = bench::ReadNamedTriplesOrExit("bench_disk", o.data, o.triples);
  if (triples.empty()) Fail(o.data + " holds no triples");
  json runs = json::array();
  for (double c : cadences) runs.push_back(RunOne(o, triples, c));
  json out = {{"bench", "disk"}, {"data", o.data}, {"triples", triples.size()}, {"dim", o.dim},
              {"seconds", o.seconds}, {"runs", runs}};
  if (o.json_out) {
    std::printf("%s\n", out.dump(2).c_str());
    return 0;
  }
  std::printf("bench_disk: %zu triples of %s observed, robocsed --dim %u training %.0f s\n", triples.size(),
              o.data.c_str(), o.dim, o.seconds);
  std::printf("%-14s %10s %14s %10s %16s %14s %16s %10s\n", "persist every", "snapshot", "max folder", "x snap",
              "after stop", "written", "written/hour", "publishes");
  for (const auto& r : runs) {
    std::printf("%12gs %8.1f MiB %10.1f MiB %9.1fx %12.1f MiB %10.1f MiB %12.1f GiB %10.0f\n",
                r["persist_every_seconds"].get<double>(), MiB(r["snapshot_bytes"].get<uint64_t>()),
                MiB(r["max_folder_bytes"].get<uint64_t>()), r["max_folder_vs_snapshot"].get<double>(),
                MiB(r["folder_bytes_after_stop"].get<uint64_t>()), MiB(r["written_bytes"].get<uint64_t>()),
                r["written_bytes_per_hour"].get<double>() / (1 << 30), r["publishes"].get<double>());
  }
  return 0;
}
