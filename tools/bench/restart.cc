// bench_restart: how long robocsed takes from process start until it
// answers, on a store holding a large observation log and persisted model
// snapshots.
//
//   bench_restart [--observations 1000000] [--entities 15000] [--relations 15]
//                 [--unique 200000] [--snapshots 5] [--dim 200] [--runs 5]
//                 [--signal kill|term] [--daemon PATH] [--dir DIR] [--keep] [--json]
//
// 1. Fill: --observations observations (drawn uniformly from --unique
//    distinct random triples over --entities and --relations) are written
//    through the Store API in batches of --batch; then --snapshots model
//    snapshots (random parameters, trained through the last seq, as the
//    online trainer would have left them) are published through a Service,
//    which persists them in the store as the daemon does.
// 2. Runs: robocsed is started on the store (online training on), and the
//    bench times, from just before the process is spawned: its log lines
//    "store ...: N observations" (the store is open) and "serving snapshot"
//    (the retained snapshots are loaded), its "listening" line (the socket
//    is bound), the first `stats` reply, the first `query` reply, and the
//    moment the trainer has resumed (training.trained_through_seq back at
//    the last seq: its scan of the log is done). Then it is killed (SIGKILL, or SIGTERM with --signal term)
//    and started again. Run 1 is the first open after the fill (RocksDB
//    then replays the fill's WAL); p50 and max are over all runs.
// 3. Breakdown in this process: Store::Open, Service::Open, reading and
//    decoding the retained snapshots, and a ReadLog scan of the whole log
//    (what the trainer's resume does), each timed alone.
#include <time.h>
#include <unistd.h>

#include <spdlog/spdlog.h>

#include <CLI/CLI.hpp>
#include <chrono>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <nlohmann/json.hpp>
#include <random>
#include <string>
#include <thread>
#include <vector>

#include "bench/bench_daemon.h"
#include "robocse/client.h"
#include "robocse/model.h"
#include "robocse/server.h"
#include "robocse/snapshot.h"
#include "robocse/store.h"

namespace {

using namespace robocse;
using bench::Clock;
using bench::SecondsBetween;
using WallClock = std::chrono::system_clock;

FILE* g_text = stdout;

void Fail(const std::string& what) {
  std::fprintf(stderr, "bench_restart: %s\n", what.c_str());
  std::exit(1);
}

std::string EntityName(uint32_t i) { return "object_" + std::to_string(i) + ".o"; }
std::string RelationName(uint32_t i) { return "relation_" + std::to_string(i); }

double WallSeconds(WallClock::time_point t) {
  return std::chrono::duration<double>(t.time_since_epoch()).count();
}

// The time (seconds since the Unix epoch) of the first line of the daemon
// log at `path` whose message starts with `prefix`, or -1. Log lines start
// "YYYY-MM-DDTHH:MM:SS.mmm level message" in local time.
double LogLineTime(const std::string& path, const std::string& prefix) {
  std::ifstream in(path);
  std::string line;
  while (std::getline(in, line)) {
    const size_t sp1 = line.find(' ');
    if (sp1 == std::string::npos) continue;
    const size_t sp2 = line.find(' ', sp1 + 1);
    if (sp2 == std::string::npos || line.compare(sp2 + 1, prefix.size(), prefix) != 0) continue;
    std::tm tm{};
    const char* rest = ::strptime(line.c_str(), "%Y-%m-%dT%H:%M:%S", &tm);
    if (rest == nullptr || *rest != '.') continue;
    tm.tm_isdst = -1;
    const time_t secs = std::mktime(&tm);
    return static_cast<double>(secs) + std::atoi(rest + 1) / 1000.0;
  }
  return -1;
}

struct Run {
  double store_open_s = -1;   // spawn -> "store ..." log line
  double serving_s = -1;      // spawn -> "serving snapshot ..." log line (Service::Open done)
  double listening_s = 0;     // spawn -> listening line read
  double first_stats_s = 0;   // spawn -> first stats reply
  double first_query_s = 0;   // spawn -> first query reply
  double trainer_resumed_s = -1;  // spawn -> trained_through_seq back at last seq
  double stop_s = 0;          // signal -> exit
  double cpu_at_first_stats_s = -1;  // CPU seconds the daemon had used by its first stats reply
  uint64_t rss_bytes = 0;
  uint64_t version = 0;
};

struct Breakdown {
  double store_open_s = 0, service_open_s = 0, log_scan_s = 0;
  double read_snapshots_s = 0, decode_snapshots_s = 0;  // every retained version
  uint64_t snapshot_file_bytes = 0;                      // the newest
};

double Median(std::vector<double> v) { return bench::Percentile(v, 0.5); }
double Max(const std::vector<double>& v) { return v.empty() ? 0 : *std::max_element(v.begin(), v.end()); }

}  // namespace

int main(int argc, char** argv) {
  CLI::App app("Time from robocsed's process start to its first answer, on a store with a large log");
  uint64_t observations = 1000000;
  uint32_t entities = 15000, relations = 15, dim = 200;
  uint64_t unique = 200000;
  size_t batch = 10000, snapshots = 5;
  int runs = 5;
  std::string signal_name = "kill", daemon_path, dir;
  std::vector<std::string> daemon_args;
  bool keep = false, json = false;
  app.add_option("--observations", observations, "Observations in the store")->check(CLI::Range(1ull, 1ull << 34))->capture_default_str();
  app.add_option("--entities", entities, "Entities")->check(CLI::Range(2u, 1u << 26))->capture_default_str();
  app.add_option("--relations", relations, "Relations")->check(CLI::Range(1u, 1u << 20))->capture_default_str();
  app.add_option("--unique", unique, "Distinct triples the observations are drawn from")->check(CLI::Range(1ull, 1ull << 34))->capture_default_str();
  app.add_option("--batch", batch, "Observations per Store::Observe batch while filling")->check(CLI::Range(1, 100000))->capture_default_str();
  app.add_option("--snapshots", snapshots, "Persisted snapshots (the daemon retains and loads this many)")
      ->check(CLI::Range(1, 100))
      ->capture_default_str();
  app.add_option("--dim", dim, "Embedding dimension of the snapshots")->check(CLI::Range(2, 8192))->capture_default_str();
  app.add_option("--runs", runs, "Daemon starts")->check(CLI::Range(1, 1000))->capture_default_str();
  app.add_option("--signal", signal_name, "How each run ends: kill (SIGKILL) or term (SIGTERM)")
      ->check(CLI::IsMember({"kill", "term"}))
      ->capture_default_str();
  app.add_option("--daemon", daemon_path, "The robocsed binary (default: next to this program)");
  app.add_option("--daemon-arg", daemon_args, "Further robocsed argument (repeatable), e.g. --daemon-arg=--train=false");
  app.add_option("--dir", dir, "Folder for the store (default: the temp folder); emptied first");
  app.add_flag("--keep", keep, "Keep the store and the daemon logs");
  app.add_flag("--json", json, "Print one JSON object on stdout (the text goes to stderr)");
  CLI11_PARSE(app, argc, argv);
  if (json) g_text = stderr;
  // The Service logs to stdout at info level; keep stdout for the results.
  spdlog::set_level(spdlog::level::warn);
  if (dim % 2 != 0) Fail("--dim must be even for ANALOGY");
  if (daemon_path.empty()) daemon_path = bench::DefaultDaemonPath();
  if (!std::filesystem::exists(daemon_path)) Fail("no robocsed at " + daemon_path + " (build it, or pass --daemon)");
  if (dir.empty()) {
    dir = (std::filesystem::temp_directory_path() / ("robocse_bench_restart_" + std::to_string(::getpid()))).string();
  }
  std::filesystem::remove_all(dir);
  std::filesystem::create_directories(dir);
  const std::string db = dir + "/db";

  // ---- 1. Fill ----
  uint64_t bytes_on_disk_after_fill = 0;
  double fill_s = 0, snapshot_s = 0;
  Seq last_seq = 0;
  {
    Result<std::unique_ptr<Store>> store = Store::Open(db, StoreOptions{});
    if (!store.ok()) Fail(store.status().ToString());
    std::mt19937_64 rng(1);
    struct Named {
      uint32_t h, r, t;
    };
    std::vector<Named> pool(unique);
    for (auto& x : pool) {
      x = {static_cast<uint32_t>(rng() % entities), static_cast<uint32_t>(rng() % relations),
           static_cast<uint32_t>(rng() % entities)};
    }
    std::vector<std::string> enames(entities), rnames(relations);
    for (uint32_t i = 0; i < entities; ++i) enames[i] = EntityName(i);
    for (uint32_t i = 0; i < relations; ++i) rnames[i] = RelationName(i);
    std::fprintf(stderr, "filling %s with %llu observations\n", db.c_str(), static_cast<unsigned long long>(observations));
    const auto t0 = Clock::now();
    for (uint64_t done = 0; done < observations;) {
      ObserveBatch b;
      b.source = "bench-restart";
      const uint64_t n = std::min<uint64_t>(batch, observations - done);
      b.triples.reserve(n);
      for (uint64_t i = 0; i < n; ++i) {
        const Named& x = pool[rng() % pool.size()];
        b.triples.push_back({enames[x.h], rnames[x.r], enames[x.t]});
      }
      Result<ObserveResult> r = (*store)->Observe(b);
      if (!r.ok()) Fail(r.status().ToString());
      done += n;
    }
    fill_s = SecondsBetween(t0, Clock::now());
    last_seq = (*store)->last_seq();

    const auto t1 = Clock::now();
    ServiceOptions so;
    so.publishing.retention.retain = snapshots;
    Result<std::unique_ptr<Service>> service = Service::Open(store->get(), so);
    if (!service.ok()) Fail(service.status().ToString());
    ModelOptions mo;
    mo.dim = dim;
    Vocabulary ev = (*store)->Entities(), rv = (*store)->Relations();
    Result<Model> model = Model::Create(mo, ev.size(), rv.size(), 1);
    if (!model.ok()) Fail(model.status().ToString());
    for (size_t i = 0; i < snapshots; ++i) {
      SnapshotMeta meta;
      meta.version = i + 1;
      meta.created_unix_ms = static_cast<int64_t>(WallSeconds(WallClock::now()) * 1000);
      meta.trained_through_seq = last_seq;
      meta.training_steps = 1;
      meta.hyperparameters["trainer"] = std::string("online");
      meta.hyperparameters["adagrad_entity_mean"] = 1.0;
      meta.hyperparameters["adagrad_relation_mean"] = 1.0;
      Result<uint64_t> v = (*service)->publisher()->Publish(std::make_shared<const Snapshot>(std::move(meta), ev, rv, *model));
      if (!v.ok()) Fail(v.status().ToString());
    }
    snapshot_s = SecondsBetween(t1, Clock::now());
    bytes_on_disk_after_fill = (*store)->Stats().bytes_on_disk;
  }
  const uint64_t dir_bytes_after_fill = bench::DirectoryBytes(db);
  uint64_t wal_bytes_after_fill = 0;
  for (const auto& e : std::filesystem::directory_iterator(db)) {
    if (e.path().extension() == ".log") wal_bytes_after_fill += e.file_size();
  }
  std::fprintf(stderr, "filled in %.1f s (%.0f obs/s); %zu snapshots in %.1f s; store %.1f MiB on disk\n", fill_s,
               static_cast<double>(observations) / fill_s, snapshots, snapshot_s,
               static_cast<double>(dir_bytes_after_fill) / (1 << 20));

  // ---- 2. Daemon runs ----
  std::vector<std::string> args = {"--db", db, "--bind", "tcp://127.0.0.1:*", "--retain", std::to_string(snapshots)};
  args.insert(args.end(), daemon_args.begin(), daemon_args.end());
  std::string command = daemon_path;
  for (const auto& a : args) command += " " + a;
  std::fprintf(stderr, "$ %s\n", command.c_str());
  const int sig = signal_name == "term" ? SIGTERM : SIGKILL;
  std::vector<Run> results;
  for (int i = 0; i < runs; ++i) {
    Run run;
    const std::string log = dir + "/robocsed-run" + std::to_string(i + 1) + ".log";
    bench::DaemonProcess daemon;
    const double wall0 = WallSeconds(WallClock::now());
    const auto t0 = Clock::now();
    if (Status s = daemon.Start(daemon_path, args, log); !s.ok()) Fail(s.ToString());
    Result<std::string> endpoint = daemon.WaitListening(600);
    if (!endpoint.ok()) Fail(endpoint.status().ToString() + "; log: " + log);
    run.listening_s = SecondsBetween(t0, Clock::now());
    ClientOptions co;
    co.endpoint = *endpoint;
    co.timeout_ms = 5000;
    co.retries = 2;
    Result<std::unique_ptr<Client>> client = Client::Create(co);
    if (!client.ok()) Fail(client.status().ToString());
    Result<protocol::StatsReply> st = bench::Stats(**client);
    if (!st.ok()) Fail("stats: " + st.status().ToString());
    run.first_stats_s = SecondsBetween(t0, Clock::now());
    run.cpu_at_first_stats_s = bench::ProcessCpuSeconds(daemon.pid());
    run.version = st->version.value_or(0);
    if (st->observations != last_seq) Fail("the daemon reports another observation count");
    protocol::QueryRequest q;
    q.h = EntityName(0);
    q.r = RelationName(0);
    q.missing = protocol::Slot::kTail;
    Result<protocol::QueryReply> qr = (*client)->Query(q);
    if (!qr.ok()) Fail("query: " + qr.status().ToString());
    run.first_query_s = SecondsBetween(t0, Clock::now());
    const auto deadline = Clock::now() + std::chrono::seconds(300);
    while (Clock::now() < deadline) {
      Result<protocol::StatsReply> s = bench::Stats(**client);
      if (!s.ok()) break;
      if (!s->training) break;  // --train=false
      if (s->training->trained_through_seq >= last_seq) {
        run.trainer_resumed_s = SecondsBetween(t0, Clock::now());
        break;
      }
      std::this_thread::sleep_for(std::chrono::milliseconds(20));
    }
    uint64_t hwm = 0;
    bench::ProcessMemory(daemon.pid(), &run.rss_bytes, &hwm);
    client->reset();
    const auto ts = Clock::now();
    daemon.Signal(sig, 120);
    run.stop_s = SecondsBetween(ts, Clock::now());
    const double store_line = LogLineTime(log, "store ");
    if (store_line > 0) run.store_open_s = std::max(0.0, store_line - wall0);
    const double serving_line = LogLineTime(log, "serving snapshot ");
    if (serving_line > 0) run.serving_s = std::max(0.0, serving_line - wall0);
    std::fprintf(stderr,
                 "run %d: store open %.3f s, listening %.3f s, first stats %.3f s, first query %.3f s, trainer resumed %.3f s\n",
                 i + 1, run.store_open_s, run.listening_s, run.first_stats_s, run.first_query_s, run.trainer_resumed_s);
    results.push_back(run);
  }
  const uint64_t dir_bytes_after_runs = bench::DirectoryBytes(db);

  // ---- 3. Breakdown in this process ----
  Breakdown bd;
  {
    auto t0 = Clock::now();
    Result<std::unique_ptr<Store>> store = Store::Open(db, StoreOptions{});
    if (!store.ok()) Fail(store.status().ToString());
    bd.store_open_s = SecondsBetween(t0, Clock::now());
    ServiceOptions so;
    so.publishing.retention.retain = snapshots;
    t0 = Clock::now();
    Result<std::unique_ptr<Service>> service = Service::Open(store->get(), so);
    if (!service.ok()) Fail(service.status().ToString());
    bd.service_open_s = SecondsBetween(t0, Clock::now());
    const std::vector<uint64_t> versions = (*store)->SnapshotVersions();
    std::vector<std::string> files;
    t0 = Clock::now();
    for (size_t i = versions.size() > snapshots ? versions.size() - snapshots : 0; i < versions.size(); ++i) {
      Result<std::string> bytes = (*store)->GetSnapshot(versions[i]);
      if (!bytes.ok()) Fail(bytes.status().ToString());
      files.push_back(std::move(bytes).value());
    }
    bd.read_snapshots_s = SecondsBetween(t0, Clock::now());
    if (!files.empty()) bd.snapshot_file_bytes = files.back().size();
    t0 = Clock::now();
    for (const std::string& file : files) {
      Result<std::shared_ptr<const Snapshot>> d = DecodeSnapshot(file);
      if (!d.ok()) Fail(d.status().ToString());
    }
    bd.decode_snapshots_s = SecondsBetween(t0, Clock::now());
    t0 = Clock::now();
    std::vector<LoggedObservation> records;
    for (Seq s = 1; s <= (*store)->last_seq();) {
      Status rs = (*store)->ReadLog(s, 65536, &records);
      if (!rs.ok()) Fail(rs.ToString());
      if (records.empty()) break;
      s = records.back().seq + 1;
    }
    bd.log_scan_s = SecondsBetween(t0, Clock::now());
  }

  // ---- Report ----
  auto column = [&](double Run::*field, bool skip_first) {
    std::vector<double> v;
    for (size_t i = skip_first ? 1 : 0; i < results.size(); ++i) v.push_back(results[i].*field);
    return v;
  };
  const std::vector<double> stats_all = column(&Run::first_stats_s, false);
  const std::vector<double> query_all = column(&Run::first_query_s, false);
  const std::vector<double> stats_warm = column(&Run::first_stats_s, true);
  const std::vector<double> resumed_all = column(&Run::trainer_resumed_s, false);
  const std::vector<double> store_all = column(&Run::store_open_s, false);
  const std::vector<double> listen_all = column(&Run::listening_s, false);

  FILE* f = g_text;
  std::fprintf(f, "bench_restart: %llu observations (%llu distinct triples drawn from, %u entities, %u relations), %zu snapshots of d=%u\n",
               static_cast<unsigned long long>(observations), static_cast<unsigned long long>(unique), entities, relations,
               snapshots, dim);
  std::fprintf(f, "  daemon: %s (each run ended by %s)\n", command.c_str(), sig == SIGKILL ? "SIGKILL" : "SIGTERM");
  std::fprintf(f, "  fill: %.1f s (%.0f obs/s through Store::Observe, batches of %zu), snapshots published in %.1f s\n", fill_s,
               static_cast<double>(observations) / fill_s, batch, snapshot_s);
  std::fprintf(f, "  store on disk: %.1f MiB after the fill (RocksDB reports %.1f MiB of SST+WAL), %.1f MiB after the runs\n",
               static_cast<double>(dir_bytes_after_fill) / (1 << 20), static_cast<double>(bytes_on_disk_after_fill) / (1 << 20),
               static_cast<double>(dir_bytes_after_runs) / (1 << 20));
  std::fprintf(f, "%4s %12s %12s %12s %12s %12s %16s %10s %10s %10s\n", "run", "store open", "snapshots", "listening",
               "first stats", "first query", "trainer resumed", "stop", "rss MiB", "cpu s");
  for (size_t i = 0; i < results.size(); ++i) {
    const Run& r = results[i];
    std::fprintf(f, "%4zu %11.3fs %11.3fs %11.3fs %11.3fs %11.3fs %15.3fs %9.3fs %10.1f %10.2f\n", i + 1, r.store_open_s,
                 r.serving_s, r.listening_s,
                 r.first_stats_s, r.first_query_s, r.trainer_resumed_s, r.stop_s,
                 static_cast<double>(r.rss_bytes) / (1 << 20), r.cpu_at_first_stats_s);
  }
  std::fprintf(f, "  (cpu s = CPU seconds, all threads, the daemon had used by its first stats reply; what the wall time\n"
                  "   to the first stats reply has beyond it is waiting: for the disk, or for a core on a busy machine)\n");
  std::fprintf(f, "start -> first stats: p50 %.3f s, max %.3f s (all %d runs); runs 2..%d: p50 %.3f s, max %.3f s\n",
               Median(stats_all), Max(stats_all), runs, runs, Median(stats_warm), Max(stats_warm));
  std::fprintf(f, "start -> first query: p50 %.3f s, max %.3f s; start -> trainer resumed: p50 %.3f s, max %.3f s\n",
               Median(query_all), Max(query_all), Median(resumed_all), Max(resumed_all));
  const std::vector<double> cpu_all = column(&Run::cpu_at_first_stats_s, false);
  std::fprintf(f, "daemon CPU used by the first stats reply: p50 %.2f s, max %.2f s\n", Median(cpu_all), Max(cpu_all));
  std::fprintf(f, "in-process breakdown (warm page cache): Store::Open %.3f s; Service::Open %.3f s (it loads the newest\n"
                  "  snapshot only; all %zu of %.1f MiB: reading them from the store %.3f s, decoding them %.3f s);\n"
                  "  ReadLog scan of the whole log %.3f s (what the trainer's resume reads, after the first answer)\n",
               bd.store_open_s, bd.service_open_s, snapshots, static_cast<double>(bd.snapshot_file_bytes) / (1 << 20),
               bd.read_snapshots_s, bd.decode_snapshots_s, bd.log_scan_s);
  // The stages up to the first answer, p50 over the runs, from the
  // daemon's log lines and the listening line.
  const std::vector<double> serving_all = column(&Run::serving_s, false);
  const double store_p50 = std::max(0.0, Median(store_all));
  const double serving_p50 = std::max(store_p50, Median(serving_all));
  const double listen_p50 = std::max(serving_p50, Median(listen_all));
  const double stats_p50 = Median(stats_all);
  const std::vector<std::pair<std::string, double>> stages = {
      {"process start and Store::Open (RocksDB open and WAL replay, loading vocabularies and counts)", store_p50},
      {"Service::Open (reading and decoding the retained snapshots)", serving_p50 - store_p50},
      {"binding the socket and starting the workers", listen_p50 - serving_p50},
      {"the first stats request (connect and reply)", std::max(0.0, stats_p50 - listen_p50)}};
  std::string dominant;
  double dominant_s = -1;
  for (const auto& [name, sec] : stages) {
    if (sec > dominant_s) {
      dominant = name;
      dominant_s = sec;
    }
  }
  std::fprintf(f, "stages to the first stats reply (p50 over runs): store %.3f s, snapshots %.3f s, bind %.3f s, first reply %.3f s\n",
               stages[0].second, stages[1].second, stages[2].second, stages[3].second);
  std::fprintf(f, "  -> dominant: %s\n", dominant.c_str());
  if (runs > 1) {
    std::fprintf(f, "  run 1 (first open after the fill, %.1f MiB of WAL to replay): store open %.3f s vs p50 %.3f s of runs 2..%d\n",
                 static_cast<double>(wal_bytes_after_fill) / (1 << 20), results[0].store_open_s,
                 Median(column(&Run::store_open_s, true)), runs);
  }

  if (json) {
    nlohmann::json rs = nlohmann::json::array();
    for (const Run& r : results) {
      rs.push_back({{"store_open_s", r.store_open_s},
                    {"serving_s", r.serving_s},
                    {"listening_s", r.listening_s},
                    {"first_stats_s", r.first_stats_s},
                    {"first_query_s", r.first_query_s},
                    {"trainer_resumed_s", r.trainer_resumed_s},
                    {"stop_s", r.stop_s},
                    {"cpu_at_first_stats_s", r.cpu_at_first_stats_s},
                    {"rss_bytes", r.rss_bytes},
                    {"version", r.version}});
    }
    nlohmann::json j = {
        {"bench", "restart"},
        {"observations", observations},
        {"unique_pool", unique},
        {"entities", entities},
        {"relations", relations},
        {"snapshots", snapshots},
        {"dim", dim},
        {"daemon_command", command},
        {"signal", signal_name},
        {"fill_s", fill_s},
        {"snapshot_publish_s", snapshot_s},
        {"store_bytes_after_fill", dir_bytes_after_fill},
        {"store_bytes_rocksdb_after_fill", bytes_on_disk_after_fill},
        {"store_bytes_after_runs", dir_bytes_after_runs},
        {"runs", rs},
        {"first_stats_p50_s", Median(stats_all)},
        {"first_stats_max_s", Max(stats_all)},
        {"first_stats_warm_p50_s", Median(stats_warm)},
        {"first_stats_warm_max_s", Max(stats_warm)},
        {"first_query_p50_s", Median(query_all)},
        {"first_query_max_s", Max(query_all)},
        {"cpu_at_first_stats_p50_s", Median(cpu_all)},
        {"trainer_resumed_p50_s", Median(resumed_all)},
        {"trainer_resumed_max_s", Max(resumed_all)},
        {"breakdown",
         {{"store_open_s", bd.store_open_s},
          {"service_open_s", bd.service_open_s},
          {"read_snapshots_s", bd.read_snapshots_s},
          {"decode_snapshots_s", bd.decode_snapshots_s},
          {"snapshot_file_bytes", bd.snapshot_file_bytes},
          {"log_scan_s", bd.log_scan_s}}},
        {"stages_p50_s",
         {{"store_open", stages[0].second},
          {"service_open", stages[1].second},
          {"bind", stages[2].second},
          {"first_reply", stages[3].second}}},
        {"wal_bytes_after_fill", wal_bytes_after_fill},
        {"dominant", dominant},
    };
    std::printf("%s\n", j.dump(2).c_str());
  }
  if (keep) {
    std::fprintf(stderr, "kept %s\n", dir.c_str());
  } else {
    std::filesystem::remove_all(dir);
  }
  return 0;
}
