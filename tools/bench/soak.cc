// bench_soak: robocsed under an endless stream, compressed into one run.
// Simulated robots stream observations of a slowly growing world while
// clients query; every few million observations it prints the daemon's
// resident memory, the store's size on disk and the bytes written per hour,
// query p50/p99, ack -> served lag p50/p99, the observe round trip's p99
// (sent -> acknowledged, of the batches whose lag the row counts) and the
// ingest rate, and at the end compares the growth of memory and disk after
// warm-up with what the vocabulary, the counts and the retained snapshots
// need.
//
//   bench_soak [--observations 50000000] [--rate 20000] [--batch 500]
//              [--observers 4] [--entities-start 10000] [--entities-end 100000]
//              [--facts-per-entity 5] [--relations 20] [--envs 8]
//              [--query-rate 100] [--query-clients 2] [--report-every 2000000]
//              [--warmup 0.1] [--dim D] [--epochs 3] [--out DIR]
//              [--max-log-records N] [--daemon PATH] [--daemon-arg ARG]...
//              [--keep] [--json]
//
// Exit code 1 on any observe, query or stats error, or (with
// --max-log-records) when the raw log ends holding more records than N.
//
// The world: entity i (named "obj<i>") has `facts-per-entity` facts (i,
// r_j, target) whose targets are earlier entities; the first
// entities-start entities exist from the start and their facts are written
// into the store before robocsed starts (its first training pass learns
// them). While observation n of N is sent, the world holds
// entities-start + (entities-end - entities-start) * n / N entities, and each
// observation picks a uniformly random fact of it, in one of `envs`
// environments: repeated observations of known facts, with new entities
// arriving steadily. Observers send batches open-loop at --rate in all;
// query clients send (h, r, ?) and (?, r, t) of known facts at
// --query-rate. A poller reads `stats` every 20 ms; a batch's lag is the
// time from its ack to the first stats reply whose served-through seq
// reaches it.
//
// Writes DIR/soak.json (every report row and the summary);
// /usr/bin/python3 tools/plot_soak.py DIR/soak.json PNG draws the curves.
#include <CLI/CLI.hpp>
#include <atomic>
#include <chrono>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <mutex>
#include <nlohmann/json.hpp>
#include <random>
#include <string>
#include <thread>
#include <unistd.h>
#include <vector>

#include "bench/bench_daemon.h"
#include "robocse/client.h"
#include "robocse/protocol.h"
#include "robocse/store.h"
#include "robocse/train.h"

namespace {

using namespace robocse;
using bench::Clock;
using bench::SecondsBetween;
using protocol::NamedTriple;

struct Options {
  uint64_t observations = 50000000;
  double rate = 20000;
  size_t batch = 500;
  int observers = 4;
  uint64_t entities_start = 10000;
  uint64_t entities_end = 100000;
  uint32_t facts_per_entity = 5;
  uint32_t relations = 20;
  uint32_t envs = 8;
  double query_rate = 100;
  int query_clients = 2;
  uint64_t report_every = 2000000;
  double warmup = 0.1;
  uint32_t dim = 0;  // 0: the daemon's default
  uint32_t epochs = 3;
  std::string out;
  uint64_t max_log_records = 0;  // > 0: fail when the final raw log holds more
  std::string daemon;
  std::vector<std::string> daemon_args;
  bool keep = false;
  bool json = false;
  uint64_t seed = 1;
};

FILE* g_text = stdout;

[[noreturn]] void Fail(const std::string& what) {
  std::fprintf(stderr, "bench_soak: %s\n", what.c_str());
  std::exit(1);
}

uint64_t Mix(uint64_t x) {
  x += 0x9E3779B97F4A7C15ull;
  x = (x ^ (x >> 30)) * 0xBF58476D1CE4E5B9ull;
  x = (x ^ (x >> 27)) * 0x94D049BB133111EBull;
  return x ^ (x >> 31);
}

std::string Name(const char* prefix, uint64_t i) {
  std::string s(prefix);
  s.append(std::to_string(i));
  return s;
}

// Fact j of entity i: a pure function of (i, j).
NamedTriple Fact(const Options& o, uint64_t i, uint32_t j) {
  const uint64_t h = Mix(i * 1000003u + j);
  const uint64_t target = i == 0 ? 1 : h % i;  // an earlier entity (entity 0 points at 1)
  return {Name("obj", i), Name("rel", (i * 7 + j) % o.relations), Name("obj", target)};
}

uint64_t EntitiesAt(const Options& o, uint64_t n) {
  const double f = o.observations ? static_cast<double>(n) / static_cast<double>(o.observations) : 1.0;
  return o.entities_start +
         static_cast<uint64_t>(f * static_cast<double>(o.entities_end - o.entities_start));
}

std::unique_ptr<Client> MakeClient(const std::string& endpoint, int timeout_ms, int retries) {
  return bench::ConnectOrExit("bench_soak", endpoint, timeout_ms, retries);
}

struct Ack {
  Clock::time_point acked;
  Seq seq = 0;
  double round_trip_s = 0;  // observe sent -> acknowledged
};

struct Poll {
  Clock::time_point t;
  Seq served = 0;
};

struct Row {
  uint64_t observations = 0, entities = 0, unique_triples = 0, log_records = 0;
  double seconds = 0;
  uint64_t rss = 0, store_dir = 0, model_bytes = 0, written = 0;
  double written_per_hour = 0, ingest_per_s = 0;
  double query_p50_ms = 0, query_p99_ms = 0, lag_p50_s = 0, lag_p99_s = 0, observe_p99_ms = 0;
  uint64_t queries = 0, errors = 0, unserved = 0;
};

nlohmann::json ToJson(const Row& r) {
  return {{"observations", r.observations}, {"seconds", r.seconds},
          {"entities", r.entities},         {"unique_triples", r.unique_triples},
          {"log_records", r.log_records},   {"rss_bytes", r.rss},
          {"store_dir_bytes", r.store_dir}, {"model_bytes", r.model_bytes},
          {"written_bytes", r.written},     {"written_per_hour_bytes", r.written_per_hour},
          {"ingest_per_s", r.ingest_per_s}, {"query_p50_ms", r.query_p50_ms},
          {"query_p99_ms", r.query_p99_ms}, {"lag_p50_s", r.lag_p50_s},
          {"lag_p99_s", r.lag_p99_s},       {"observe_p99_ms", r.observe_p99_ms},
          {"queries", r.queries},
          {"errors", r.errors},             {"unserved_batches", r.unserved}};
}

double MiB(uint64_t b) { return static_cast<double>(b) / (1 << 20); }

}  // namespace

int main(int argc, char** argv) {
  Options o;
  CLI::App app("robocsed under a long stream with a growing vocabulary: memory, disk, latency and lag over time");
  app.add_option("--observations", o.observations, "Observations to stream")
      ->check(CLI::PositiveNumber)
      ->capture_default_str();
  app.add_option("--rate", o.rate, "Observations per second, all observers together")
      ->check(CLI::PositiveNumber)
      ->capture_default_str();
  app.add_option("--batch", o.batch, "Observations per observe batch")->check(CLI::Range(1, 10000))->capture_default_str();
  app.add_option("--observers", o.observers, "Observer clients")->check(CLI::Range(1, 64))->capture_default_str();
  app.add_option("--entities-start", o.entities_start, "Entities of the world at the start")
      ->check(CLI::Range(2, 100000000))
      ->capture_default_str();
  app.add_option("--entities-end", o.entities_end, "Entities of the world at the end")
      ->check(CLI::Range(2, 100000000))
      ->capture_default_str();
  app.add_option("--facts-per-entity", o.facts_per_entity, "Facts of each entity")
      ->check(CLI::Range(1, 1000))
      ->capture_default_str();
  app.add_option("--relations", o.relations, "Relations of the world")->check(CLI::Range(1, 100000))->capture_default_str();
  app.add_option("--envs", o.envs, "Environments observations come from")->check(CLI::Range(1, 100000))->capture_default_str();
  app.add_option("--query-rate", o.query_rate, "Queries per second, all query clients together")
      ->check(CLI::PositiveNumber)
      ->capture_default_str();
  app.add_option("--query-clients", o.query_clients, "Query clients")->check(CLI::Range(1, 64))->capture_default_str();
  app.add_option("--report-every", o.report_every, "Observations between report rows")
      ->check(CLI::PositiveNumber)
      ->capture_default_str();
  app.add_option("--warmup", o.warmup, "Fraction of the run before the growth is measured")
      ->check(CLI::Range(0.0, 0.9))
      ->capture_default_str();
  app.add_option("--dim", o.dim, "robocsed --dim (default: the daemon's)")->check(CLI::Range(2, 4096));
  app.add_option("--epochs", o.epochs, "robocsed --epochs (the first pass over the starting world)")
      ->capture_default_str();
  app.add_option("--max-log-records", o.max_log_records,
                 "Fail when the raw log holds more than N records at the end (a check that retention folds)");
  app.add_option("--out", o.out, "Folder for soak.json (default: the temp folder, kept)");
  app.add_option("--daemon", o.daemon, "The robocsed binary (default: next to this program)");
  app.add_option("--daemon-arg", o.daemon_args, "Further robocsed argument (repeatable), e.g. --daemon-arg=--retention-observations=5000000")
      ->allow_extra_args(false);
  app.add_option("--seed", o.seed, "Seed of the stream and the queries")->capture_default_str();
  app.add_flag("--keep", o.keep, "Keep the temp folder (store and daemon log)");
  app.add_flag("--json", o.json, "Print the result as one JSON object on stdout (the text goes to stderr)");
  CLI11_PARSE(app, argc, argv);
  if (o.json) g_text = stderr;
  if (o.entities_end < o.entities_start) Fail("--entities-end must be at least --entities-start");
  if (o.daemon.empty()) o.daemon = bench::DefaultDaemonPath();
  if (!std::filesystem::exists(o.daemon)) Fail("no robocsed at " + o.daemon + " (build it, or pass --daemon)");

  const std::string tmp =
      (std::filesystem::temp_directory_path() / ("robocse_bench_soak_" + std::to_string(::getpid()))).string();
  std::filesystem::remove_all(tmp);
  std::filesystem::create_directories(tmp);
  const std::string db = tmp + "/db", log = tmp + "/robocsed.log";
  if (o.out.empty()) o.out = tmp;
  std::filesystem::create_directories(o.out);

  // 1. The starting world, each fact once, straight into the store.
  {
    Result<std::unique_ptr<Store>> store = Store::Open(db, StoreOptions{});
    if (!store.ok()) Fail(store.status().ToString());
    ObserveBatch b;
    b.source = "bench-soak-base";
    for (uint64_t i = 0; i < o.entities_start; ++i) {
      for (uint32_t j = 0; j < o.facts_per_entity; ++j) {
        const NamedTriple x = Fact(o, i, j);
        b.triples.push_back({x.h, x.r, x.t});
        if (b.triples.size() == 10000) {
          if (auto r = (*store)->Observe(b); !r.ok()) Fail(r.status().ToString());
          b.triples.clear();
        }
      }
    }
    if (!b.triples.empty()) {
      if (auto r = (*store)->Observe(b); !r.ok()) Fail(r.status().ToString());
    }
  }

  std::vector<std::string> args = {"--db", db, "--bind", "tcp://127.0.0.1:*", "--epochs", std::to_string(o.epochs),
                                   "--seed", std::to_string(o.seed)};
  if (o.dim > 0) args.insert(args.end(), {"--dim", std::to_string(o.dim)});
  args.insert(args.end(), o.daemon_args.begin(), o.daemon_args.end());
  std::string command = o.daemon;
  for (const auto& a : args) command += " " + a;
  std::fprintf(g_text, "$ %s\n", command.c_str());
  std::fprintf(g_text,
               "world: %llu -> %llu entities, %u facts each, %u relations, %u envs; %llu observations at %.0f/s in "
               "batches of %zu from %d observers; %.0f queries/s from %d clients\n",
               static_cast<unsigned long long>(o.entities_start), static_cast<unsigned long long>(o.entities_end),
               o.facts_per_entity, o.relations, o.envs, static_cast<unsigned long long>(o.observations), o.rate,
               o.batch, o.observers, o.query_rate, o.query_clients);
  std::fflush(g_text);

  bench::DaemonProcess daemon;
  if (Status s = daemon.Start(o.daemon, args, log); !s.ok()) Fail(s.ToString());
  Result<std::string> endpoint = daemon.WaitListening(120);
  if (!endpoint.ok()) Fail(endpoint.status().ToString() + "; log: " + log);
  auto poll_client = MakeClient(*endpoint, 10000, 2);
  {
    const auto deadline = bench::Plus(Clock::now(), 1800);
    for (;;) {
      Result<protocol::StatsReply> j = bench::Stats(*poll_client);
      if (!j.ok()) Fail("stats: " + j.status().ToString());
      if (j->version && j->training && j->training->caught_up) break;
      if (Clock::now() > deadline) Fail("no caught-up first model within 30 minutes; log: " + log);
      if (!daemon.Running()) Fail("robocsed exited; log: " + log);
      std::this_thread::sleep_for(std::chrono::milliseconds(100));
    }
  }

  // 2. The stream, the queries and the poller.
  const auto t0 = Clock::now();
  std::atomic<uint64_t> sent{0};  // observations handed to observers, in stream order
  std::atomic<bool> stop{false};
  std::mutex mu;  // guards the four vectors below
  std::vector<Ack> acks;
  std::vector<Poll> polls;
  std::vector<std::pair<Clock::time_point, double>> query_latencies;
  uint64_t errors = 0;

  std::vector<std::thread> threads;
  for (int w = 0; w < o.observers; ++w) {
    threads.emplace_back([&, w] {
      auto client = MakeClient(*endpoint, 30000, 3);
      std::mt19937_64 rng(o.seed * 104729 + static_cast<uint64_t>(w));
      const double period = static_cast<double>(o.batch) / o.rate;
      for (uint64_t k = 0;; ++k) {
        const uint64_t slot = k * static_cast<uint64_t>(o.observers) + static_cast<uint64_t>(w);
        const uint64_t first = slot * o.batch;
        if (first >= o.observations) break;
        std::this_thread::sleep_until(bench::Plus(t0, static_cast<double>(slot) * period));
        const uint64_t n = std::min<uint64_t>(o.batch, o.observations - first);
        const uint64_t world = EntitiesAt(o, first);
        protocol::ObserveRequest req;
        req.env = Name("home", rng() % o.envs);
        req.source = Name("robot", static_cast<uint64_t>(w));
        req.batch_id = Name("b", slot);
        req.triples.reserve(n);
        for (uint64_t i = 0; i < n; ++i) {
          const uint64_t e = rng() % world;
          req.triples.push_back(Fact(o, e, static_cast<uint32_t>(rng() % o.facts_per_entity)));
        }
        const auto sent_at = Clock::now();
        Result<protocol::ObserveReply> r = client->Observe(std::move(req));
        const auto t = Clock::now();
        std::lock_guard l(mu);
        if (!r.ok()) {
          ++errors;
          std::fprintf(stderr, "observe: %s\n", r.status().ToString().c_str());
          continue;
        }
        acks.push_back({t, r->seq, SecondsBetween(sent_at, t)});
        sent += n;
      }
    });
  }
  for (int c = 0; c < o.query_clients; ++c) {
    threads.emplace_back([&, c] {
      auto client = MakeClient(*endpoint, 10000, 0);
      std::mt19937_64 rng(o.seed * 7919 + static_cast<uint64_t>(c));
      const double interval = static_cast<double>(o.query_clients) / o.query_rate;
      double next = interval * c / o.query_clients;
      while (!stop) {
        std::this_thread::sleep_until(bench::Plus(t0, next));
        const uint64_t world = EntitiesAt(o, sent.load());
        const NamedTriple x = Fact(o, rng() % world, static_cast<uint32_t>(rng() % o.facts_per_entity));
        const protocol::QueryRequest q = bench::CompletionQueryOf(x, 10, rng);
        const auto s = Clock::now();
        Result<protocol::QueryReply> r = client->Query(q);
        const auto e = Clock::now();
        {
          std::lock_guard l(mu);
          if (r.ok() || r.status().code() == StatusCode::kUnknownEntity) {
            // An entity newer than the served model is a clean unknown_entity.
            query_latencies.emplace_back(e, SecondsBetween(s, e));
          } else {
            ++errors;
            std::fprintf(stderr, "query: %s\n", r.status().ToString().c_str());
          }
        }
        next += interval;
        const double now = SecondsBetween(t0, Clock::now());
        if (next < now - 1.0) next = now;
      }
    });
  }
  std::atomic<Seq> served_now{0};
  std::thread poller([&] {
    while (!stop) {
      Result<protocol::StatsReply> j = bench::Stats(*poll_client);
      const auto t = Clock::now();
      if (j.ok() && j->training) {
        std::lock_guard l(mu);
        polls.push_back({t, j->training->served_through_seq});
        served_now = j->training->served_through_seq;
      }
      std::this_thread::sleep_for(std::chrono::milliseconds(20));
    }
  });

  // 3. Reports.
  std::vector<Row> rows;
  uint64_t next_report = o.report_every;
  size_t ack_from = 0, query_from = 0;
  Clock::time_point last_t = t0;
  uint64_t last_obs = 0, last_written = bench::WrittenBytes(daemon.pid());
  const uint64_t written0 = last_written;
  std::fprintf(g_text, "%12s %7s %8s %9s %9s %9s %9s %10s %9s %9s %9s %8s %8s %10s %9s %6s\n", "observations",
               "min", "entities", "unique", "log", "RSS MiB", "snap MiB", "store MiB", "GiB/hour", "q p50 ms",
               "q p99 ms", "lag p50", "lag p99", "obs p99 ms", "ingest/s", "errors");
  auto report_client = MakeClient(*endpoint, 10000, 2);  // a client is used by one thread only
  auto report = [&](bool final_row) {
    Row r;
    const auto now = Clock::now();
    Result<protocol::StatsReply> j = bench::Stats(*report_client);
    if (!j.ok()) Fail("stats: " + j.status().ToString());
    uint64_t hwm = 0;
    bench::ProcessMemory(daemon.pid(), &r.rss, &hwm);
    r.observations = sent.load();
    r.seconds = SecondsBetween(t0, now);
    r.entities = j->entities;
    r.unique_triples = j->unique_triples;
    r.log_records = j->log_records;
    r.model_bytes = j->model_bytes;
    r.store_dir = bench::DirectoryBytes(db);
    r.written = bench::WrittenBytes(daemon.pid()) - written0;
    const double dt = SecondsBetween(last_t, now);
    r.written_per_hour = dt > 0 ? static_cast<double>(r.written - (last_written - written0)) / dt * 3600 : 0;
    r.ingest_per_s = dt > 0 ? static_cast<double>(r.observations - last_obs) / dt : 0;
    std::vector<double> q, lag, rtt;
    {
      std::lock_guard l(mu);
      for (size_t i = query_from; i < query_latencies.size(); ++i) q.push_back(query_latencies[i].second);
      query_from = query_latencies.size();
      // Lags of the acks of this interval that are served by now.
      size_t i = ack_from;
      for (; i < acks.size(); ++i) {
        const Ack& a = acks[i];
        auto it = std::lower_bound(polls.begin(), polls.end(), a.seq,
                                   [](const Poll& p, Seq s) { return p.served < s; });
        if (it == polls.end()) break;  // not served yet: next interval
        lag.push_back(std::max(0.0, SecondsBetween(a.acked, it->t)));
        rtt.push_back(a.round_trip_s);
      }
      r.unserved = acks.size() - i;
      ack_from = i;
      r.errors = errors;
    }
    r.queries = q.size();
    r.query_p50_ms = bench::Percentile(q, 0.5) * 1000;
    r.query_p99_ms = bench::Percentile(q, 0.99) * 1000;
    r.lag_p50_s = bench::Percentile(lag, 0.5);
    r.lag_p99_s = bench::Percentile(lag, 0.99);
    r.observe_p99_ms = bench::Percentile(rtt, 0.99) * 1000;
    last_t = now;
    last_obs = r.observations;
    last_written = r.written + written0;
    rows.push_back(r);
    std::fprintf(g_text, "%12llu %7.1f %8llu %9llu %9llu %9.1f %9.1f %10.1f %9.2f %9.2f %9.2f %8.3f %8.3f %10.1f %9.0f %6llu%s\n",
                 static_cast<unsigned long long>(r.observations), r.seconds / 60,
                 static_cast<unsigned long long>(r.entities), static_cast<unsigned long long>(r.unique_triples),
                 static_cast<unsigned long long>(r.log_records), MiB(r.rss), MiB(r.model_bytes), MiB(r.store_dir),
                 r.written_per_hour / (1 << 30), r.query_p50_ms, r.query_p99_ms, r.lag_p50_s, r.lag_p99_s,
                 r.observe_p99_ms, r.ingest_per_s, static_cast<unsigned long long>(r.errors), final_row ? "  (end)" : "");
    std::fflush(g_text);
  };
  // The first minute's row is the baseline the flatness is measured against.
  bool first_minute_done = false;
  for (;;) {
    std::this_thread::sleep_for(std::chrono::milliseconds(200));
    if (!daemon.Running()) Fail("robocsed exited; log: " + log);
    const uint64_t n = sent.load();
    if (!first_minute_done && SecondsBetween(t0, Clock::now()) >= 60) {
      first_minute_done = true;
      report(false);
    } else if (n >= next_report && n < o.observations) {
      report(false);
      while (next_report <= n) next_report += o.report_every;
    }
    if (n >= o.observations) break;
  }
  for (int w = 0; w < o.observers; ++w) threads[static_cast<size_t>(w)].join();
  // Let the last batches be served (at most 60 s), then the final row.
  {
    Seq last_ack = 0;
    {
      std::lock_guard l(mu);
      for (const Ack& a : acks) last_ack = std::max(last_ack, a.seq);
    }
    const auto deadline = bench::Plus(Clock::now(), 60);
    while (served_now.load() < last_ack && Clock::now() < deadline) {
      std::this_thread::sleep_for(std::chrono::milliseconds(50));
    }
  }
  report(true);
  stop = true;
  for (size_t i = static_cast<size_t>(o.observers); i < threads.size(); ++i) threads[i].join();
  poller.join();
  const double total_s = SecondsBetween(t0, Clock::now());
  const uint64_t written_total = bench::WrittenBytes(daemon.pid()) - written0;
  if (daemon.Signal(SIGTERM, 60) != 0) std::fprintf(stderr, "bench_soak: robocsed did not stop cleanly; log: %s\n", log.c_str());

  // 4. Growth after warm-up against what the state needs.
  //
  // Memory: per entity its name (in the store's vocabulary, the trainer's,
  // and each retained snapshot's: 3 + S copies of ~48 bytes with the hash
  // index) and its rows (the trainer's model and AdaGrad state, d floats
  // each; the retained snapshots' rows are model_bytes, read from stats);
  // per unique triple the store's count, hash index, sampler and three
  // known-answer lists and the trainer's neighbour lists: at most 600
  // bytes (schemas/storage.md, docs/benchmarks.md). Disk: per unique
  // triple its count keys (13 + 8 bytes, and 17 + 8 per env it was seen
  // in: at most 4 of them on average), the log's records (8 + 28 bytes
  // each), the persisted snapshots (the daemon keeps --retain = 5 in the
  // store, and one more is being written or awaits compaction: 6 x
  // entities x (4 d + 16) bytes) and at most 64 MiB of write-ahead log.
  // A query scans every entity, so its latency is also given per 10,000
  // entities.
  const Row& last = rows.back();
  size_t w0 = 0;
  while (w0 + 1 < rows.size() && rows[w0].observations < static_cast<uint64_t>(o.warmup * static_cast<double>(o.observations))) {
    ++w0;
  }
  const Row& warm = rows[w0];
  const double d_e = static_cast<double>(last.entities) - static_cast<double>(warm.entities);
  const double d_u = static_cast<double>(last.unique_triples) - static_cast<double>(warm.unique_triples);
  const double d_model = static_cast<double>(last.model_bytes) - static_cast<double>(warm.model_bytes);
  const double name_bytes = 48 * 4;
  const uint32_t dim = o.dim > 0 ? o.dim : DefaultRecipeModel().dim;
  const double mem_need = d_e * (name_bytes + 2.0 * dim * 4) + d_model + d_u * 600;
  const double mem_grew = static_cast<double>(last.rss) - static_cast<double>(warm.rss);
  const double env_fan = std::min<double>(o.envs, 4);
  const double disk_need_per_u = 21 + 25 * env_fan;
  const double d_log = static_cast<double>(last.log_records) - static_cast<double>(warm.log_records);
  const double snapshot_row_bytes = 6.0 * (4.0 * dim + 16);
  const double disk_need = d_u * disk_need_per_u + d_log * 36 + d_e * snapshot_row_bytes + 64.0 * (1 << 20);
  const double disk_grew = static_cast<double>(last.store_dir) - static_cast<double>(warm.store_dir);
  const Row& first = rows.front();
  double worst_q = 0, worst_lag = 0, worst_q_per_e = 0;
  uint64_t errors_total = last.errors;
  auto per_10k = [](const Row& r) { return r.entities ? r.query_p99_ms * 1e4 / static_cast<double>(r.entities) : 0; };
  for (size_t i = w0; i < rows.size(); ++i) {
    worst_q = std::max(worst_q, rows[i].query_p99_ms);
    worst_lag = std::max(worst_lag, rows[i].lag_p99_s);
    worst_q_per_e = std::max(worst_q_per_e, per_10k(rows[i]));
  }
  const double q_ratio = first.query_p99_ms > 0 ? worst_q / first.query_p99_ms : 0;
  const double q_per_e_ratio = per_10k(first) > 0 ? worst_q_per_e / per_10k(first) : 0;
  const double lag_ratio = first.lag_p99_s > 0 ? worst_lag / first.lag_p99_s : 0;
  std::fprintf(g_text,
               "\n%llu observations in %.1f min (%.0f/s), %llu errors; the daemon wrote %.2f GiB (%.2f GiB per hour)\n",
               static_cast<unsigned long long>(last.observations), total_s / 60,
               static_cast<double>(last.observations) / total_s, static_cast<unsigned long long>(errors_total),
               static_cast<double>(written_total) / (1 << 30), static_cast<double>(written_total) / total_s * 3600 / (1 << 30));
  std::fprintf(g_text,
               "after warm-up (from %llu observations): +%.0f entities, +%.0f unique triples, +%.0f log records\n"
               "  RSS   grew %8.1f MiB; need (entities x (%.0f + 2 x %u x 4) + model_bytes growth + unique x 600) "
               "%8.1f MiB: %.2fx\n"
               "  store grew %8.1f MiB; need (unique x %.0f + log records x 36 + entities x %.0f + 64 MiB WAL) "
               "%8.1f MiB: %.2fx\n"
               "  query p99: first minute %.2f ms, worst after warm-up %.2f ms (%.2fx); per 10,000 entities %.3f ms, "
               "worst %.3f ms (%.2fx)\n"
               "  lag p99: first minute %.3f s, worst after warm-up %.3f s (%.2fx)\n",
               static_cast<unsigned long long>(warm.observations), d_e, d_u, d_log, mem_grew / (1 << 20), name_bytes,
               dim, mem_need / (1 << 20), mem_need > 0 ? mem_grew / mem_need : 0, disk_grew / (1 << 20),
               disk_need_per_u, snapshot_row_bytes, disk_need / (1 << 20), disk_need > 0 ? disk_grew / disk_need : 0,
               first.query_p99_ms, worst_q, q_ratio, per_10k(first), worst_q_per_e, q_per_e_ratio, first.lag_p99_s,
               worst_lag, lag_ratio);

  nlohmann::json rows_json = nlohmann::json::array();
  for (const Row& r : rows) rows_json.push_back(ToJson(r));
  nlohmann::json out = {
      {"command", command},
      {"observations", last.observations},
      {"seconds", total_s},
      {"errors", errors_total},
      {"written_bytes", written_total},
      {"written_per_hour_bytes", static_cast<double>(written_total) / total_s * 3600},
      {"warmup_row", w0},
      {"memory", {{"grew_bytes", mem_grew}, {"need_bytes", mem_need}, {"ratio", mem_need > 0 ? mem_grew / mem_need : 0}}},
      {"disk", {{"grew_bytes", disk_grew}, {"need_bytes", disk_need}, {"ratio", disk_need > 0 ? disk_grew / disk_need : 0}}},
      {"query_p99_ratio", q_ratio},
      {"query_p99_per_10k_entities_ratio", q_per_e_ratio},
      {"lag_p99_ratio", lag_ratio},
      {"rows", rows_json}};
  const std::string json_path = o.out + "/soak.json";
  std::ofstream(json_path) << out.dump(2) << "\n";
  std::fprintf(g_text, "rows in %s\n", json_path.c_str());
  if (o.json) std::printf("%s\n", out.dump(2).c_str());
  if (!o.keep) {
    std::filesystem::remove_all(db);
    if (o.out != tmp) std::filesystem::remove_all(tmp);
  }
  if (o.max_log_records > 0 && last.log_records > o.max_log_records) {
    std::fprintf(stderr, "bench_soak: the raw log holds %llu records at the end, over --max-log-records %llu\n",
                 static_cast<unsigned long long>(last.log_records), static_cast<unsigned long long>(o.max_log_records));
    return 1;
  }
  return errors_total == 0 ? 0 : 1;
}
