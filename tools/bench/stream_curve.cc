// bench_stream_curve: how fast a live robocsed's served model gets good on a
// large graph. A real robocsed (its defaults; an empty store in a temporary
// folder) is fed a dataset's train.txt through `observe` in batches, as fast
// as it acknowledges them, and every --every seconds the bench exports the
// served snapshot (the `export` op) and notes the trainer's SGD updates. The
// snapshots are kept on disk and evaluated once streaming is over, so the
// evaluation takes no CPU from the daemon: filtered test MRR, Hits@1 and
// Hits@10 over head and tail queries (`robocse eval` semantics: filtered by
// train + valid + test, ties at the mean of the optimistic and pessimistic
// rank, test triples naming what the model never saw counted as misses).
// The curve is printed against wall time and SGD updates, beside a
// reference MRR (--reference, e.g. the offline recipe's figure at the same
// dimension from docs/accuracy.md), and written as JSON for
// tools/plot_stream_curve.py.
//
//   build/bin/bench_stream_curve --data ../shared/data/wn18rr --minutes 30
//       --reference 0.4408 --out out/stream-curve-wn18rr    (one line)
#include <CLI/CLI.hpp>
#include <algorithm>
#include <atomic>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <nlohmann/json.hpp>
#include <string>
#include <thread>
#include <vector>

#include "bench/bench_daemon.h"
#include "robocse/client.h"
#include "robocse/eval.h"
#include "robocse/protocol.h"
#include "robocse/snapshot.h"
#include "robocse/triples.h"

#ifndef ROBOCSE_DATA_DIR
#define ROBOCSE_DATA_DIR "../shared/data"
#endif

namespace {

using namespace robocse;
using bench::Clock;
using bench::SecondsBetween;
using json = nlohmann::json;

struct Args {
  std::string data = std::string(ROBOCSE_DATA_DIR) + "/wn18rr";
  std::string daemon = bench::DefaultDaemonPath();
  std::vector<std::string> daemon_args;
  std::string out = "out/stream-curve";
  size_t batch = 500;
  double minutes = 30;
  double every = 60;
  double reference = 0;
  uint32_t threads = 2;
  size_t test_max = 0;
};

[[noreturn]] void Fail(const std::string& what) {
  std::fprintf(stderr, "bench_stream_curve: %s\n", what.c_str());
  std::exit(1);
}

struct Dataset {
  Vocabulary entities, relations;
  std::vector<Triple> train, valid, test;
};

Dataset Read(const std::string& dir) {
  Dataset d;
  for (auto [name, dst] : {std::pair{"train.txt", &d.train}, std::pair{"valid.txt", &d.valid},
                           std::pair{"test.txt", &d.test}}) {
    auto f = ReadTripleFile(dir + "/" + name, &d.entities, &d.relations, UnknownNames::kAdd);
    if (!f.ok()) Fail(f.status().ToString());
    *dst = std::move(f->triples);
  }
  return d;
}

// The filtered figures of `snap` on the test triples (names mapped to the
// snapshot's ids; a triple naming what it lacks is a miss at the last rank).
RankMetrics Evaluate(const Snapshot& snap, const Dataset& d, size_t test_max, uint32_t threads) {
  const TripleMapper map(d.entities, d.relations, snap.entities(), snap.relations());
  KnownTriples known;
  for (const auto* set : {&d.train, &d.valid, &d.test}) {
    for (const Triple& x : *set) {
      if (auto y = map.Map(x)) known.Add(*y);
    }
  }
  const size_t n = test_max ? std::min(test_max, d.test.size()) : d.test.size();
  std::vector<Triple> mapped;
  size_t skipped = 0;
  for (size_t i = 0; i < n; ++i) {
    if (auto y = map.Map(d.test[i])) {
      mapped.push_back(*y);
    } else {
      ++skipped;
    }
  }
  RankingOptions ro;
  ro.relations = false;
  ro.threads = threads;
  RankingReport r = EvaluateRanking(snap.model(), mapped, known, ro);
  // Misses rank last among every entity of the dataset.
  r.entities = std::max(r.entities, d.entities.size());
  return OverallWithSkipped(r, skipped);
}

}  // namespace

int main(int argc, char** argv) {
  Args a;
  CLI::App app{"bench_stream_curve: test MRR of a live robocsed's served model against time while streaming"};
  app.add_option("--data", a.data, "Dataset folder with train.txt, valid.txt, test.txt")->capture_default_str();
  app.add_option("--daemon", a.daemon, "The robocsed binary")->capture_default_str();
  app.add_option("--daemon-arg", a.daemon_args, "An extra robocsed flag (repeatable), e.g. --daemon-arg=--dim=400");
  app.add_option("--out", a.out, "Folder for curve.json and the exported snapshots")->capture_default_str();
  app.add_option("--batch", a.batch, "Triples per observe request")->capture_default_str()->check(CLI::Range(1, 10000));
  app.add_option("--minutes", a.minutes, "Minutes from the first observe to the last export")->capture_default_str();
  app.add_option("--every", a.every, "Seconds between exports")->capture_default_str();
  app.add_option("--reference", a.reference, "A reference test MRR printed beside the curve (0: none)")
      ->capture_default_str();
  app.add_option("--threads", a.threads, "Ranking threads (after streaming)")->capture_default_str();
  app.add_option("--test-max", a.test_max, "Rank only the first this many test triples (0: all)")->capture_default_str();
  CLI11_PARSE(app, argc, argv);
  if (a.every <= 0 || a.minutes <= 0) Fail("--every and --minutes must be > 0");

  const Dataset d = Read(a.data);
  std::error_code ec;
  std::filesystem::create_directories(a.out + "/snapshots", ec);
  if (ec) Fail("cannot create " + a.out + ": " + ec.message());
  const std::string db = a.out + "/db";
  std::filesystem::remove_all(db, ec);

  bench::DaemonProcess daemon;
  std::vector<std::string> args = {"--db", db, "--bind", "tcp://127.0.0.1:*"};
  args.insert(args.end(), a.daemon_args.begin(), a.daemon_args.end());
  if (Status s = daemon.Start(a.daemon, args, a.out + "/robocsed.log"); !s.ok()) Fail(s.ToString());
  auto ep = daemon.WaitListening(60);
  if (!ep.ok()) Fail(ep.status().ToString());
  ClientOptions co;
  co.endpoint = *ep;
  co.timeout_ms = 120000;
  auto client = Client::Create(co);
  if (!client.ok()) Fail(client.status().ToString());

  // Streaming on its own thread (its own client), exports on this one.
  const auto t0 = Clock::now();
  std::atomic<double> streamed_at{0};
  std::thread streamer([&] {
    auto c = Client::Create(co);
    if (!c.ok()) Fail(c.status().ToString());
    for (size_t i = 0; i < d.train.size(); i += a.batch) {
      protocol::ObserveRequest req;
      for (size_t j = i; j < std::min(d.train.size(), i + a.batch); ++j) {
        const Triple& x = d.train[j];
        req.triples.push_back(bench::NamedOf(x, d.entities, d.relations));
      }
      auto r = (*c)->Observe(std::move(req));
      if (!r.ok()) Fail("observe: " + r.status().ToString());
    }
    streamed_at = SecondsBetween(t0, Clock::now());
  });

  struct Point {
    double seconds = 0;
    uint64_t version = 0, updates = 0;
    std::string file;
  };
  std::vector<Point> points;
  for (double at = a.every; at <= a.minutes * 60 + 1e-9; at += a.every) {
    std::this_thread::sleep_until(bench::Plus(t0, at));
    Point p;
    p.seconds = SecondsBetween(t0, Clock::now());
    auto stats = bench::Stats(**client);
    if (stats.ok() && stats->training) p.updates = stats->training->sgd_updates;
    auto ex = (*client)->Export(std::nullopt);
    if (!ex.ok()) {
      std::fprintf(stderr, "  %6.0f s: no model yet (%s)\n", p.seconds, ex.status().ToString().c_str());
      continue;
    }
    p.version = ex->version;
    p.file = a.out + "/snapshots/" + std::to_string(static_cast<int>(at)) + ".robocse";
    std::ofstream f(p.file, std::ios::binary);
    f.write(ex->data.data(), static_cast<std::streamsize>(ex->data.size()));
    if (!f) Fail("cannot write " + p.file);
    std::fprintf(stderr, "  %6.0f s: version %llu, %.1fM SGD updates, exported\n", p.seconds,
                 static_cast<unsigned long long>(p.version), static_cast<double>(p.updates) / 1e6);
    points.push_back(std::move(p));
  }
  streamer.join();
  client->reset();
  daemon.Signal(SIGTERM, 60);

  json curve = json::array();
  std::printf("bench_stream_curve: %s, %zu train triples in batches of %zu, streamed in %.0f s\n", a.data.c_str(),
              d.train.size(), a.batch, streamed_at.load());
  std::printf("%10s %10s %14s %8s %8s %8s %12s\n", "seconds", "version", "SGD updates", "MRR", "Hits@1", "Hits@10",
              "x reference");
  for (const Point& p : points) {
    std::ifstream f(p.file, std::ios::binary);
    std::string bytes((std::istreambuf_iterator<char>(f)), std::istreambuf_iterator<char>());
    auto snap = DecodeSnapshot(bytes);
    if (!snap.ok()) Fail(p.file + ": " + snap.status().ToString());
    const RankMetrics m = Evaluate(**snap, d, a.test_max, a.threads);
    const double ratio = a.reference > 0 ? m.mrr() / a.reference : 0;
    std::printf("%10.0f %10llu %14llu %8.4f %8.4f %8.4f %12.3f\n", p.seconds,
                static_cast<unsigned long long>(p.version), static_cast<unsigned long long>(p.updates), m.mrr(),
                m.hits_at1(), m.hits_at10(), ratio);
    std::fflush(stdout);
    curve.push_back({{"seconds", p.seconds}, {"version", p.version}, {"sgd_updates", p.updates},
                     {"mrr", m.mrr()}, {"hits1", m.hits_at1()}, {"hits10", m.hits_at10()}, {"vs_reference", ratio}});
    std::filesystem::remove(p.file, ec);
  }
  json out = {{"bench", "stream_curve"}, {"data", a.data}, {"batch", a.batch}, {"daemon_args", a.daemon_args},
              {"streamed_seconds", streamed_at.load()}, {"reference_mrr", a.reference}, {"curve", curve}};
  std::ofstream f(a.out + "/curve.json");
  f << out.dump(2) << "\n";
  if (!f) Fail("cannot write " + a.out + "/curve.json");
  std::printf("wrote %s/curve.json\n", a.out.c_str());
  return 0;
}
