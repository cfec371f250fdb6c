// bench_freshness: how soon an acknowledged observation is answered from a
// served snapshot while robocsed ingests a steady stream, and what the
// stream does to query latency.
//
//   bench_freshness [--seconds 30] [--rate 10000] [--batch 500] [--observers 2]
//                   [--query-rate 200] [--query-clients 2] [--ping-rate 100] [--idle-seconds S]
//                   [--poll-ms 10] [--base FILE] [--stream FILE]
//                   [--publish-every-seconds 0.5] [--cpu-share 1] ...
//                   [--daemon PATH] [--daemon-arg ARG]... [--json]
//
// 1. A base graph (default: robocse-thor-u/train.txt) is written into a
//    fresh store in a temp folder through the Store API, then the real
//    robocsed is started on it (loopback, ephemeral port, online training
//    on); its first training pass publishes the first model.
// 2. Idle: the query clients send (h, r, ?) and (?, r, t) queries at a
//    steady rate for --idle-seconds (default: --seconds, so that both
//    phases' p99 rest on as many queries) while nothing is ingested.
// 3. Streaming: for --seconds, observer clients send observe batches at
//    --rate observations per second in all (open loop, each batch at its
//    scheduled time), drawn from --stream (default: the graph's gt.txt, so
//    known facts observed again and some not seen before) with a fraction
//    naming new entities; the same query load runs alongside.
// In both phases one more client pings at --ping-rate: the ping is
// answered on the daemon's front thread with no model work, so its p99
// ratio is the floor of the query ratio on this machine under this load.
// Throughout, one client polls `stats` every --poll-ms. For each
// acknowledged batch (ack time, last seq), its lag is the time from the ack
// to the first stats reply whose training.served_through_seq (trained-
// through seq of the newest served snapshot) is >= that seq; it splits into
// ack -> trained (training.trained_through_seq >= seq) and trained ->
// served (the wait for a publish). Times are taken when the stats reply is
// received, so a lag is overstated by at most one poll interval plus one
// round trip.
#include <CLI/CLI.hpp>
#include <atomic>
#include <chrono>
#include <cstdio>
#include <filesystem>
#include <mutex>
#include <optional>
#include <nlohmann/json.hpp>
#include <random>
#include <string>
#include <thread>
#include <unistd.h>
#include <vector>

#include "bench/bench_daemon.h"
#include "robocse/client.h"
#include "robocse/online.h"
#include "robocse/protocol.h"
#include "robocse/store.h"
#include "robocse/triples.h"

namespace {

using namespace robocse;
using bench::Clock;
using bench::SecondsBetween;
using protocol::NamedTriple;

struct Options {
  double seconds = 30;
  double rate = 10000;
  size_t batch = 500;
  int observers = 2;
  double new_entity_fraction = 0.001;
  double query_rate = 200;
  double ping_rate = 100;
  int query_clients = 2;
  uint32_t k = 10;
  double idle_seconds = -1;  // -1: as long as the streaming phase
  int poll_ms = 10;
  double drain_seconds = 15;
  double ready_timeout = 300;
  std::string base;
  std::string stream;
  std::string daemon;
  // Daemon flags passed explicitly (printed with the results).
  double publish_every_seconds = 0.5;  // the daemon's default
  double publish_fresh_seconds = OnlineTrainerOptions{}.publish_fresh_seconds;  // the daemon's default
  double publish_spacing = OnlineTrainerOptions{}.publish_spacing;  // the daemon's default
  double cpu_share = OnlineTrainerOptions{}.cpu_share;  // the daemon's default
  uint32_t train_batch = OnlineTrainerOptions{}.batch_size;  // the daemon's default
  uint32_t streaming_batch = OnlineTrainerOptions{}.streaming_batch_size;  // the daemon's default
  uint32_t fresh_passes = OnlineTrainerOptions{}.fresh_passes;  // the daemon's default
  double catch_up_lag = OnlineTrainerOptions{}.catch_up_lag_seconds;  // the daemon's default
  uint32_t catch_up_candidates = OnlineTrainerOptions{}.catch_up_candidates;  // the daemon's default
  double replay_ratio = 2.0;
  uint32_t epochs = 100;
  uint32_t workers = 4;
  std::vector<std::string> daemon_args;
  bool keep = false;
  bool json = false;
  uint64_t seed = 1;
};

// Text goes to stdout, or to stderr under --json (stdout then holds only
// the JSON object).
FILE* g_text = stdout;

void Fail(const std::string& what) {
  std::fprintf(stderr, "bench_freshness: %s\n", what.c_str());
  std::exit(1);
}

// One acknowledged observe batch.
struct Ack {
  Clock::time_point sent, acked;
  Seq seq = 0;
  uint32_t accepted = 0;
};

// One stats reply.
struct Sample {
  Clock::time_point t;  // reply received
  Seq last = 0, trained = 0, served = 0;
  uint64_t version = 0;
  double steps = 0, publishes = 0, backoffs = 0, sgd_updates = 0;
  double updates_per_s = 0, fresh_fraction = 0, in_flight = 0;
  bool caught_up = false;
};

Sample ToSample(const protocol::StatsReply& j, Clock::time_point t) {
  Sample s;
  s.t = t;
  s.last = j.observations;
  s.version = j.version.value_or(0);
  s.in_flight = static_cast<double>(j.in_flight);
  if (j.training) {
    const protocol::TrainingStats& tr = *j.training;
    s.trained = tr.trained_through_seq;
    s.served = tr.served_through_seq;
    s.steps = static_cast<double>(tr.steps);
    s.publishes = static_cast<double>(tr.publishes);
    s.backoffs = static_cast<double>(tr.backoffs);
    s.sgd_updates = static_cast<double>(tr.sgd_updates);
    s.updates_per_s = tr.updates_per_s;
    s.fresh_fraction = tr.fresh_fraction;
    s.caught_up = tr.caught_up;
  }
  return s;
}

std::unique_ptr<Client> MakeClient(const std::string& endpoint, int timeout_ms, int retries) {
  return bench::ConnectOrExit("bench_freshness", endpoint, timeout_ms, retries);
}

// Sends queries (or, with `ping`, pings: the daemon's floor, answered on
// its front thread with no model work) at a steady total rate from several
// clients until Stop().
class QueryLoad {
 public:
  QueryLoad(const std::string& endpoint, const std::vector<NamedTriple>& pool, double rate, int clients,
            uint32_t k, uint64_t seed, bool ping = false)
      : endpoint_(endpoint), pool_(pool), rate_(rate), clients_(clients), k_(k), seed_(seed), ping_(ping) {}

  void Start() {
    stop_ = false;
    const auto t0 = Clock::now();
    latencies_.assign(clients_, {});
    errors_.assign(clients_, 0);
    for (int c = 0; c < clients_; ++c) {
      threads_.emplace_back([this, c, t0] { Run(c, t0); });
    }
  }

  // Joins the clients; returns every latency in seconds.
  std::vector<double> Stop(uint64_t* errors) {
    stop_ = true;
    for (auto& t : threads_) t.join();
    threads_.clear();
    std::vector<double> all;
    *errors = 0;
    for (int c = 0; c < clients_; ++c) {
      all.insert(all.end(), latencies_[c].begin(), latencies_[c].end());
      *errors += errors_[c];
    }
    return all;
  }

 private:
  void Run(int c, Clock::time_point t0) {
    auto client = MakeClient(endpoint_, 5000, 0);
    std::mt19937_64 rng(seed_ * 7919 + static_cast<uint64_t>(c));
    const double interval = static_cast<double>(clients_) / rate_;
    // Clients start staggered within one interval.
    double next = interval * c / clients_;
    while (!stop_) {
      const auto due = bench::Plus(t0, next);
      std::this_thread::sleep_until(due);
      if (stop_) break;
      std::optional<protocol::QueryRequest> q;
      if (!ping_) q = bench::CompletionQueryOf(pool_[rng() % pool_.size()], k_, rng);
      const auto s = Clock::now();
      const bool ok = q ? client->Query(*q).ok() : client->Ping().ok();
      const auto e = Clock::now();
      if (ok) {
        latencies_[c].push_back(SecondsBetween(s, e));
      } else {
        ++errors_[c];
      }
      next += interval;
      // Behind by more than a second (a stall): do not send a burst after it.
      const double now = SecondsBetween(t0, Clock::now());
      if (next < now - 1.0) next = now;
    }
  }

  const std::string endpoint_;
  const std::vector<NamedTriple>& pool_;
  const double rate_;
  const int clients_;
  const uint32_t k_;
  const uint64_t seed_;
  const bool ping_;
  std::atomic<bool> stop_{false};
  std::vector<std::thread> threads_;
  std::vector<std::vector<double>> latencies_;  // per client, written by its thread only
  std::vector<uint64_t> errors_;
};

struct LatencySummary {
  uint64_t count = 0, errors = 0;
  double p50_ms = 0, p90_ms = 0, p99_ms = 0, max_ms = 0;
};

LatencySummary Summarise(std::vector<double> seconds, uint64_t errors) {
  LatencySummary s;
  s.count = seconds.size();
  s.errors = errors;
  s.p50_ms = bench::Percentile(seconds, 0.50) * 1000;
  s.p90_ms = bench::Percentile(seconds, 0.90) * 1000;
  s.p99_ms = bench::Percentile(seconds, 0.99) * 1000;
  s.max_ms = seconds.empty() ? 0 : seconds.back() * 1000;
  return s;
}

// One phase's request load: the queries and, at --ping-rate, the pings.
struct PhaseLoad {
  PhaseLoad(const std::string& endpoint, const std::vector<NamedTriple>& pool, const Options& o, uint64_t seed)
      : queries(endpoint, pool, o.query_rate, o.query_clients, o.k, seed),
        pings(endpoint, pool, o.ping_rate, 1, o.k, seed + 2, true),
        ping(o.ping_rate > 0) {}
  void Start() {
    queries.Start();
    if (ping) pings.Start();
  }
  void Stop(LatencySummary* query_latency, LatencySummary* ping_latency) {
    uint64_t errors = 0;
    std::vector<double> lat = queries.Stop(&errors);
    *query_latency = Summarise(std::move(lat), errors);
    if (ping) {
      lat = pings.Stop(&errors);
      *ping_latency = Summarise(std::move(lat), errors);
    }
  }
  QueryLoad queries, pings;
  const bool ping;
};

void PrintLatency(FILE* f, const char* phase, const LatencySummary& s) {
  std::fprintf(f, "  %-9s n=%llu  p50 %.2f ms  p90 %.2f ms  p99 %.2f ms  max %.2f ms  errors %llu\n", phase,
               static_cast<unsigned long long>(s.count), s.p50_ms, s.p90_ms, s.p99_ms, s.max_ms,
               static_cast<unsigned long long>(s.errors));
}

nlohmann::json ToJson(const LatencySummary& s) {
  return {{"count", s.count}, {"errors", s.errors}, {"p50_ms", s.p50_ms},
          {"p90_ms", s.p90_ms}, {"p99_ms", s.p99_ms}, {"max_ms", s.max_ms}};
}

struct LagSummary {
  uint64_t count = 0, unserved = 0;
  double p50 = 0, p90 = 0, p99 = 0, max = 0;
};

LagSummary SummariseLag(std::vector<double> v, uint64_t unserved) {
  LagSummary s;
  s.count = v.size();
  s.unserved = unserved;
  s.p50 = bench::Percentile(v, 0.50);
  s.p90 = bench::Percentile(v, 0.90);
  s.p99 = bench::Percentile(v, 0.99);
  s.max = v.empty() ? 0 : v.back();
  return s;
}

nlohmann::json ToJson(const LagSummary& s) {
  return {{"batches", s.count}, {"unserved", s.unserved}, {"p50_s", s.p50},
          {"p90_s", s.p90}, {"p99_s", s.p99}, {"max_s", s.max}};
}

// The first sample index at or after `from` whose field is >= seq, or
// samples.size(). The fields only grow (no restore runs here).
template <typename Field>
size_t FirstReaching(const std::vector<Sample>& samples, Seq seq, Field field) {
  size_t lo = 0, hi = samples.size();
  while (lo < hi) {
    const size_t mid = (lo + hi) / 2;
    if (field(samples[mid]) >= seq) {
      hi = mid;
    } else {
      lo = mid + 1;
    }
  }
  return lo;
}

}  // namespace

int main(int argc, char** argv) {
  Options o;
  CLI::App app("Ack-to-served freshness and query latency of robocsed under a steady observation stream");
  app.add_option("--seconds", o.seconds, "Seconds of streaming")->check(CLI::PositiveNumber)->capture_default_str();
  app.add_option("--rate", o.rate, "Target observations per second, all observers together")
      ->check(CLI::PositiveNumber)
      ->capture_default_str();
  app.add_option("--batch", o.batch, "Observations per observe batch")->check(CLI::Range(1, 10000))->capture_default_str();
  app.add_option("--observers", o.observers, "Observer clients (threads)")->check(CLI::Range(1, 64))->capture_default_str();
  app.add_option("--new-entity-fraction", o.new_entity_fraction,
                 "Fraction of streamed observations whose head is an entity never seen before")
      ->check(CLI::Range(0.0, 1.0))
      ->capture_default_str();
  app.add_option("--query-rate", o.query_rate, "Queries per second, all query clients together")
      ->check(CLI::PositiveNumber)
      ->capture_default_str();
  app.add_option("--query-clients", o.query_clients, "Query clients (threads)")->check(CLI::Range(1, 64))->capture_default_str();
  app.add_option("--k", o.k, "k of every query")->check(CLI::Range(1, 1000))->capture_default_str();
  app.add_option("--ping-rate", o.ping_rate,
                 "Pings per second from one more client in both phases: the daemon's floor, with no model work "
                 "(0: none)")
      ->check(CLI::NonNegativeNumber)
      ->capture_default_str();
  app.add_option("--idle-seconds", o.idle_seconds,
                 "Seconds of the same query load on the idle daemon (default: --seconds, as many queries as streaming)")
      ->check(CLI::PositiveNumber);
  app.add_option("--poll-ms", o.poll_ms, "Stats polling interval in ms")->check(CLI::Range(1, 1000))->capture_default_str();
  app.add_option("--drain-seconds", o.drain_seconds, "After streaming, how long to wait for the last batches to be served")
      ->capture_default_str();
  app.add_option("--ready-timeout", o.ready_timeout, "Seconds to wait for the first model")->capture_default_str();
  app.add_option("--base", o.base, "Base graph (TSV head relation tail) (default: robocse-thor-u/train.txt)");
  app.add_option("--stream", o.stream, "Triples the stream draws from (default: gt.txt beside --base, else --base)");
  app.add_option("--daemon", o.daemon, "The robocsed binary (default: next to this program)");
  app.add_option("--publish-every-seconds", o.publish_every_seconds, "robocsed --publish-every-seconds")->capture_default_str();
  app.add_option("--publish-fresh-seconds", o.publish_fresh_seconds, "robocsed --publish-fresh-seconds")
      ->capture_default_str();
  app.add_option("--publish-spacing", o.publish_spacing, "robocsed --publish-spacing")->capture_default_str();
  app.add_option("--cpu-share", o.cpu_share, "robocsed --cpu-share")->capture_default_str();
  app.add_option("--train-batch", o.train_batch, "robocsed --train-batch")->capture_default_str();
  app.add_option("--streaming-batch", o.streaming_batch, "robocsed --streaming-batch")->capture_default_str();
  app.add_option("--fresh-passes", o.fresh_passes, "robocsed --fresh-passes")->capture_default_str();
  app.add_option("--catch-up-lag", o.catch_up_lag, "robocsed --catch-up-lag")->capture_default_str();
  app.add_option("--catch-up-candidates", o.catch_up_candidates, "robocsed --catch-up-candidates")
      ->capture_default_str();
  app.add_option("--replay-ratio", o.replay_ratio, "robocsed --replay-ratio")->capture_default_str();
  app.add_option("--epochs", o.epochs, "robocsed --epochs (the first pass over the base graph)")->capture_default_str();
  app.add_option("--workers", o.workers, "robocsed --workers")->capture_default_str();
  app.add_option("--daemon-arg", o.daemon_args, "Further robocsed argument (repeatable), e.g. --daemon-arg=--negatives=5")
      ->allow_extra_args(false);
  app.add_option("--seed", o.seed, "Seed of the stream and the queries")->capture_default_str();
  app.add_flag("--keep", o.keep, "Keep the temp folder (store and daemon log)");
  app.add_flag("--json", o.json, "Print one JSON object on stdout (the text goes to stderr)");
  CLI11_PARSE(app, argc, argv);
  if (o.idle_seconds < 0) o.idle_seconds = o.seconds;
  if (o.json) g_text = stderr;

  if (o.base.empty()) o.base = bench::FindDataFile("robocse-thor-u/train.txt");
  if (o.base.empty()) Fail("no base graph found (run from the project root, or pass --base FILE)");
  if (o.stream.empty()) {
    const auto gt = std::filesystem::path(o.base).parent_path() / "gt.txt";
    o.stream = std::filesystem::exists(gt) ? gt.string() : o.base;
  }
  if (o.daemon.empty()) o.daemon = bench::DefaultDaemonPath();
  if (!std::filesystem::exists(o.daemon)) Fail("no robocsed at " + o.daemon + " (build it, or pass --daemon)");

  const std::vector<NamedTriple> base = bench::ReadNamedTriplesOrExit("bench_freshness", o.base);
  const std::vector<NamedTriple> stream_pool = bench::ReadNamedTriplesOrExit("bench_freshness", o.stream);
  if (base.empty() || stream_pool.empty()) Fail("empty base or stream file");

  const std::string tmp =
      (std::filesystem::temp_directory_path() / ("robocse_bench_freshness_" + std::to_string(::getpid()))).string();
  std::filesystem::remove_all(tmp);
  std::filesystem::create_directories(tmp);
  const std::string db = tmp + "/db", log = tmp + "/robocsed.log";

  // 1. The base graph, straight into the store.
  {
    Result<std::unique_ptr<Store>> store = Store::Open(db, StoreOptions{});
    if (!store.ok()) Fail(store.status().ToString());
    for (size_t i = 0; i < base.size(); i += 10000) {
      ObserveBatch b;
      b.source = "bench-base";
      for (size_t j = i; j < std::min(base.size(), i + 10000); ++j) b.triples.push_back({base[j].h, base[j].r, base[j].t});
      Result<ObserveResult> r = (*store)->Observe(b);
      if (!r.ok()) Fail(r.status().ToString());
    }
  }

  auto num = [](double x) {
    std::string s = std::to_string(x);
    s.erase(s.find_last_not_of('0') + 1);
    if (!s.empty() && s.back() == '.') s.pop_back();
    return s;
  };
  std::vector<std::string> args = {"--db", db,
                                   "--bind", "tcp://127.0.0.1:*",
                                   "--workers", std::to_string(o.workers),
                                   "--epochs", std::to_string(o.epochs),
                                   "--publish-every-seconds", num(o.publish_every_seconds),
                                   "--publish-fresh-seconds", num(o.publish_fresh_seconds),
                                   "--publish-spacing", num(o.publish_spacing),
                                   "--cpu-share", num(o.cpu_share),
                                   "--train-batch", std::to_string(o.train_batch),
                                   "--streaming-batch", std::to_string(o.streaming_batch),
                                   "--fresh-passes", std::to_string(o.fresh_passes),
                                   "--catch-up-lag", num(o.catch_up_lag),
                                   "--catch-up-candidates", std::to_string(o.catch_up_candidates),
                                   "--replay-ratio", num(o.replay_ratio),
                                   "--seed", std::to_string(o.seed)};
  args.insert(args.end(), o.daemon_args.begin(), o.daemon_args.end());
  std::string command = o.daemon;
  for (const auto& a : args) command += " " + a;

  std::fprintf(stderr, "base %s (%zu triples), stream from %s (%zu triples)\n", o.base.c_str(), base.size(),
               o.stream.c_str(), stream_pool.size());
  std::fprintf(stderr, "$ %s\n", command.c_str());
  bench::DaemonProcess daemon;
  const auto t_spawn = Clock::now();
  if (Status s = daemon.Start(o.daemon, args, log); !s.ok()) Fail(s.ToString());
  Result<std::string> endpoint = daemon.WaitListening(60);
  if (!endpoint.ok()) Fail(endpoint.status().ToString() + "; log: " + log);
  std::fprintf(stderr, "robocsed pid %d listening on %s\n", static_cast<int>(daemon.pid()), endpoint->c_str());

  // 2. The first model: published, and nothing left to train.
  auto poll_client = MakeClient(*endpoint, 5000, 2);
  double first_model_s = -1;
  {
    const auto deadline = bench::Plus(Clock::now(), o.ready_timeout);
    while (true) {
      Result<protocol::StatsReply> j = bench::Stats(*poll_client);
      if (!j.ok()) Fail("stats: " + j.status().ToString());
      const Sample s = ToSample(*j, Clock::now());
      if (s.version > 0 && first_model_s < 0) first_model_s = SecondsBetween(t_spawn, Clock::now());
      if (s.version > 0 && s.caught_up) break;
      if (Clock::now() > deadline) Fail("no caught-up model within --ready-timeout; log: " + log);
      if (!daemon.Running()) Fail("robocsed exited; log: " + log);
      std::this_thread::sleep_for(std::chrono::milliseconds(50));
    }
  }
  std::fprintf(stderr, "first model after %.2f s\n", first_model_s);

  // The stats poller runs through both phases (so both carry its load).
  std::vector<Sample> samples;
  std::atomic<bool> stop_poll{false};
  std::atomic<uint64_t> polled_served{0};
  std::thread poller([&] {
    const auto period = std::chrono::milliseconds(o.poll_ms);
    auto next = Clock::now();
    while (!stop_poll) {
      Result<protocol::StatsReply> j = bench::Stats(*poll_client);
      const auto t = Clock::now();
      if (j.ok()) {
        samples.push_back(ToSample(*j, t));
        polled_served = samples.back().served;
      }
      next += period;
      if (next < t) next = t;
      std::this_thread::sleep_until(next);
    }
  });

  // 3. Idle phase.
  std::fprintf(stderr, "idle: %.0f queries/s for %.1f s\n", o.query_rate, o.idle_seconds);
  LatencySummary idle, idle_ping;
  {
    PhaseLoad load(*endpoint, base, o, o.seed);
    load.Start();
    std::this_thread::sleep_for(std::chrono::duration<double>(o.idle_seconds));
    load.Stop(&idle, &idle_ping);
  }

  // 4. Streaming phase.
  std::fprintf(stderr, "streaming: %.0f observations/s in batches of %zu from %d observers, %.0f queries/s, %.1f s\n",
               o.rate, o.batch, o.observers, o.query_rate, o.seconds);
  std::vector<std::vector<Ack>> acks(o.observers);
  std::vector<uint64_t> observe_errors(o.observers, 0);
  std::atomic<uint64_t> new_entity_counter{0};
  LatencySummary streaming, streaming_ping;
  Clock::time_point t_stream0, t_stream1;
  {
    PhaseLoad load(*endpoint, base, o, o.seed + 1);
    std::atomic<bool> stop_observe{false};
    std::vector<std::thread> observers;
    t_stream0 = Clock::now();
    const auto t_end = bench::Plus(t_stream0, o.seconds);
    for (int w = 0; w < o.observers; ++w) {
      observers.emplace_back([&, w] {
        auto client = MakeClient(*endpoint, 10000, 2);
        std::mt19937_64 rng(o.seed * 104729 + static_cast<uint64_t>(w));
        std::uniform_real_distribution<double> u(0, 1);
        const double batch_period = static_cast<double>(o.batch) / o.rate;  // between batches of all observers
        for (uint64_t j = 0;; ++j) {
          const double at = (static_cast<double>(j) * o.observers + w) * batch_period;
          const auto due = bench::Plus(t_stream0, at);
          if (due >= t_end) break;
          std::this_thread::sleep_until(due);
          protocol::ObserveRequest req;
          req.triples.reserve(o.batch);
          for (size_t i = 0; i < o.batch; ++i) {
            NamedTriple x = stream_pool[rng() % stream_pool.size()];
            if (o.new_entity_fraction > 0 && u(rng) < o.new_entity_fraction) {
              x.h = "bench_new_" + std::to_string(new_entity_counter++) + ".o";
            }
            req.triples.push_back(std::move(x));
          }
          Ack a;
          a.sent = Clock::now();
          Result<protocol::ObserveReply> r = client->Observe(std::move(req));
          a.acked = Clock::now();
          if (!r.ok()) {
            ++observe_errors[w];
            continue;
          }
          a.seq = r->seq;
          a.accepted = static_cast<uint32_t>(r->accepted);
          acks[w].push_back(a);
        }
      });
    }
    load.Start();
    for (auto& t : observers) t.join();
    t_stream1 = Clock::now();
    load.Stop(&streaming, &streaming_ping);
  }

  // 5. Drain: wait until the newest acknowledged batch is served.
  Seq max_acked = 0;
  for (const auto& v : acks) {
    for (const Ack& a : v) max_acked = std::max(max_acked, a.seq);
  }
  const auto drain_deadline = bench::Plus(Clock::now(), o.drain_seconds);
  while (polled_served.load() < max_acked && Clock::now() < drain_deadline) {
    std::this_thread::sleep_for(std::chrono::milliseconds(o.poll_ms));
  }
  const double drain_s = SecondsBetween(t_stream1, Clock::now());
  stop_poll = true;
  poller.join();
  protocol::StatsReply final_stats;
  if (Result<protocol::StatsReply> j = bench::Stats(*poll_client); j.ok()) final_stats = *j;
  uint64_t rss = 0, hwm = 0;
  bench::ProcessMemory(daemon.pid(), &rss, &hwm);
  poll_client.reset();
  const int exit_status = daemon.Signal(SIGTERM, 60);

  // ---- Analysis ----
  std::vector<Ack> all;
  for (const auto& v : acks) all.insert(all.end(), v.begin(), v.end());
  std::sort(all.begin(), all.end(), [](const Ack& a, const Ack& b) { return a.seq < b.seq; });
  uint64_t observed = 0, errors_obs = 0;
  for (const Ack& a : all) observed += a.accepted;
  for (uint64_t e : observe_errors) errors_obs += e;
  const double stream_s = SecondsBetween(t_stream0, t_stream1);
  const double achieved_rate = static_cast<double>(observed) / stream_s;
  std::vector<double> ack_latency;
  for (const Ack& a : all) ack_latency.push_back(SecondsBetween(a.sent, a.acked));
  std::vector<double> ack_copy = ack_latency;
  const double ack_p50 = bench::Percentile(ack_copy, 0.5), ack_p99 = bench::Percentile(ack_copy, 0.99);

  // The served and trained fields as running maxima, so the search is valid
  // even if a reply raced a publish.
  for (size_t i = 1; i < samples.size(); ++i) {
    samples[i].served = std::max(samples[i].served, samples[i - 1].served);
    samples[i].trained = std::max(samples[i].trained, samples[i - 1].trained);
  }
  std::vector<double> lag, trained_lag, publish_wait;
  uint64_t unserved = 0;
  const Clock::time_point t_last_sample = samples.empty() ? Clock::now() : samples.back().t;
  for (const Ack& a : all) {
    const size_t si = FirstReaching(samples, a.seq, [](const Sample& s) { return s.served; });
    const size_t ti = FirstReaching(samples, a.seq, [](const Sample& s) { return s.trained; });
    const double tl = ti < samples.size() ? std::max(0.0, SecondsBetween(a.acked, samples[ti].t))
                                          : SecondsBetween(a.acked, t_last_sample);
    if (si < samples.size()) {
      const double l = std::max(0.0, SecondsBetween(a.acked, samples[si].t));
      lag.push_back(l);
      trained_lag.push_back(std::min(tl, l));
      publish_wait.push_back(std::max(0.0, l - tl));
    } else {
      ++unserved;
      // A lower bound: not served by the end of the drain.
      lag.push_back(SecondsBetween(a.acked, t_last_sample));
      trained_lag.push_back(tl);
    }
  }
  const LagSummary lag_s = SummariseLag(lag, unserved);
  const LagSummary trained_s = SummariseLag(trained_lag, 0);
  const LagSummary wait_s = SummariseLag(publish_wait, 0);

  // Trainer and publisher over the streaming window.
  const Sample* s0 = nullptr;
  const Sample* s1 = nullptr;
  uint64_t max_backlog_train = 0, max_backlog_serve = 0;
  std::vector<double> publish_intervals;
  Clock::time_point last_version_change{};
  uint64_t last_version = 0;
  double in_flight_max = 0;
  for (const Sample& s : samples) {
    if (s.t < t_stream0) {
      s0 = &s;
      last_version = s.version;
      continue;
    }
    if (s.t > t_stream1) break;
    s1 = &s;
    max_backlog_train = std::max<uint64_t>(max_backlog_train, s.last > s.trained ? s.last - s.trained : 0);
    max_backlog_serve = std::max<uint64_t>(max_backlog_serve, s.last > s.served ? s.last - s.served : 0);
    in_flight_max = std::max(in_flight_max, s.in_flight);
    if (s.version != last_version) {
      if (last_version_change != Clock::time_point{}) {
        publish_intervals.push_back(SecondsBetween(last_version_change, s.t));
      }
      last_version_change = s.t;
      last_version = s.version;
    }
  }
  double first_pass_rate = 0, steps = 0, publishes = 0, backoffs = 0, updates = 0;
  if (s0 && s1) {
    const double dt = SecondsBetween(s0->t, s1->t);
    first_pass_rate = dt > 0 ? static_cast<double>(s1->trained - s0->trained) / dt : 0;
    steps = s1->steps - s0->steps;
    publishes = s1->publishes - s0->publishes;
    backoffs = s1->backoffs - s0->backoffs;
    updates = s1->sgd_updates - s0->sgd_updates;
  }
  std::vector<double> pi = publish_intervals;
  const double publish_interval_p50 = bench::Percentile(pi, 0.5);
  const double publish_interval_max = pi.empty() ? 0 : pi.back();
  double fresh_fraction_mean = 0;
  {
    size_t n = 0;
    for (const Sample& s : samples) {
      if (s.t >= t_stream0 && s.t <= t_stream1) {
        fresh_fraction_mean += s.fresh_fraction;
        ++n;
      }
    }
    if (n) fresh_fraction_mean /= static_cast<double>(n);
  }
  const double daemon_p50 = final_stats.training ? final_stats.training->ack_to_served_p50_s : 0;
  const double daemon_p99 = final_stats.training ? final_stats.training->ack_to_served_p99_s : 0;

  const bool lag_ok = lag_s.p99 <= 0.2 && unserved == 0;
  const double query_ratio = idle.p99_ms > 0 ? streaming.p99_ms / idle.p99_ms : 0;
  const bool query_ok = query_ratio > 0 && query_ratio <= 2.0;
  const bool ingest_ok = achieved_rate >= 0.95 * o.rate;

  // Which stage holds the lag: ingest falling behind, else the larger share
  // of the p99 (trainer: ack -> trained; publish: trained -> served).
  std::string bottleneck;
  if (!ingest_ok) {
    bottleneck = "ingest: observe acknowledgements do not keep up with the target rate";
  } else if (first_pass_rate < 0.95 * achieved_rate || trained_s.p99 > wait_s.p99) {
    bottleneck = "trainer: ack -> trained is the larger share of the p99 lag";
  } else {
    bottleneck = "publish: trained -> served (waiting for the next publish) is the larger share of the p99 lag";
  }

  FILE* f = g_text;
  std::fprintf(f, "bench_freshness\n");
  std::fprintf(f, "  daemon: %s\n", command.c_str());
  std::fprintf(f, "  base: %s (%zu triples); stream: %s, new-entity fraction %.4f\n", o.base.c_str(), base.size(),
               o.stream.c_str(), o.new_entity_fraction);
  std::fprintf(f, "  first model published %.2f s after start\n", first_model_s);
  std::fprintf(f, "ingest: target %.0f obs/s, achieved %.0f obs/s (%llu observations in %.2f s, %zu batches of %zu, %d observers, %llu errors)\n",
               o.rate, achieved_rate, static_cast<unsigned long long>(observed), stream_s, all.size(), o.batch,
               o.observers, static_cast<unsigned long long>(errors_obs));
  std::fprintf(f, "  observe ack latency p50 %.1f ms, p99 %.1f ms\n", ack_p50 * 1000, ack_p99 * 1000);
  std::fprintf(f, "freshness (ack -> first stats reply showing a served snapshot trained through the batch):\n");
  std::fprintf(f, "  lag p50 %.3f s  p90 %.3f s  p99 %.3f s  max %.3f s  over %llu batches, %llu unserved after %.1f s drain  [target p99 <= 0.2 s: %s]\n",
               lag_s.p50, lag_s.p90, lag_s.p99, lag_s.max, static_cast<unsigned long long>(lag_s.count),
               static_cast<unsigned long long>(unserved), drain_s, lag_ok ? "met" : "MISSED");
  std::fprintf(f, "  ack -> trained   p50 %.3f s  p99 %.3f s  max %.3f s\n", trained_s.p50, trained_s.p99, trained_s.max);
  std::fprintf(f, "  trained -> served p50 %.3f s  p99 %.3f s  max %.3f s\n", wait_s.p50, wait_s.p99, wait_s.max);
  std::fprintf(f, "  the daemon's own ack_to_served: p50 %.3f s  p99 %.3f s (last 4096 acknowledgements)\n", daemon_p50,
               daemon_p99);
  std::fprintf(f, "  stats polled every %d ms (%zu replies)\n", o.poll_ms, samples.size());
  std::fprintf(f, "trainer during streaming: first passes %.0f obs/s (vs %.0f acknowledged), %.0f steps, %.0f SGD updates (%.0f/s),\n"
                  "  mean fresh fraction %.2f, max backlog %llu untrained / %llu unserved observations,\n"
                  "  %.0f backoffs (deep request queue; up to %.0f in flight seen)\n",
               first_pass_rate, achieved_rate, steps, updates, stream_s > 0 ? updates / stream_s : 0, fresh_fraction_mean,
               static_cast<unsigned long long>(max_backlog_train), static_cast<unsigned long long>(max_backlog_serve),
               backoffs, in_flight_max);
  std::fprintf(f,
               "publishing during streaming: %.0f publishes, interval p50 %.3f s, max %.3f s (--publish-every-seconds %s, "
               "--publish-fresh-seconds %s, --publish-spacing %s)\n",
               publishes, publish_interval_p50, publish_interval_max, num(o.publish_every_seconds).c_str(),
               num(o.publish_fresh_seconds).c_str(), num(o.publish_spacing).c_str());
  std::fprintf(f, "  -> %s\n", bottleneck.c_str());
  std::fprintf(f, "query latency (k=%u, %.0f queries/s from %d clients):\n", o.k, o.query_rate, o.query_clients);
  PrintLatency(f, "idle", idle);
  PrintLatency(f, "streaming", streaming);
  std::fprintf(f, "  streaming p99 / idle p99 = %.2f  [target <= 2: %s]\n", query_ratio, query_ok ? "met" : "MISSED");
  const double ping_ratio = idle_ping.p99_ms > 0 ? streaming_ping.p99_ms / idle_ping.p99_ms : 0;
  if (o.ping_rate > 0) {
    std::fprintf(f, "ping latency, the daemon's floor (no model work; %.0f/s from 1 client, same phases):\n", o.ping_rate);
    PrintLatency(f, "idle", idle_ping);
    PrintLatency(f, "streaming", streaming_ping);
    std::fprintf(f, "  streaming p99 / idle p99 = %.2f (the query ratio's floor on this machine and load)\n", ping_ratio);
  }
  std::fprintf(f, "daemon: rss %.1f MiB (peak %.1f MiB), exit status %d\n", static_cast<double>(rss) / (1 << 20),
               static_cast<double>(hwm) / (1 << 20), exit_status);

  if (o.json) {
    nlohmann::json j = {
        {"bench", "freshness"},
        {"daemon_command", command},
        {"daemon_flags",
         {{"publish_every_seconds", o.publish_every_seconds},
          {"publish_fresh_seconds", o.publish_fresh_seconds},
          {"publish_spacing", o.publish_spacing},
          {"cpu_share", o.cpu_share},
          {"train_batch", o.train_batch},
          {"streaming_batch", o.streaming_batch},
          {"fresh_passes", o.fresh_passes},
          {"catch_up_lag", o.catch_up_lag},
          {"catch_up_candidates", o.catch_up_candidates},
          {"replay_ratio", o.replay_ratio},
          {"epochs", o.epochs},
          {"workers", o.workers},
          {"extra", o.daemon_args}}},
        {"base", o.base},
        {"base_triples", base.size()},
        {"stream", o.stream},
        {"new_entity_fraction", o.new_entity_fraction},
        {"first_model_s", first_model_s},
        {"ingest",
         {{"target_obs_per_s", o.rate},
          {"achieved_obs_per_s", achieved_rate},
          {"observations", observed},
          {"batches", all.size()},
          {"batch", o.batch},
          {"observers", o.observers},
          {"errors", errors_obs},
          {"seconds", stream_s},
          {"ack_p50_ms", ack_p50 * 1000},
          {"ack_p99_ms", ack_p99 * 1000},
          {"met", ingest_ok}}},
        {"lag", ToJson(lag_s)},
        {"lag_met", lag_ok},
        {"ack_to_trained", ToJson(trained_s)},
        {"trained_to_served", ToJson(wait_s)},
        {"daemon_ack_to_served", {{"p50_s", daemon_p50}, {"p99_s", daemon_p99}}},
        {"poll_ms", o.poll_ms},
        {"stats_samples", samples.size()},
        {"drain_s", drain_s},
        {"trainer",
         {{"first_pass_obs_per_s", first_pass_rate},
          {"steps", steps},
          {"sgd_updates", updates},
          {"mean_fresh_fraction", fresh_fraction_mean},
          {"max_untrained_backlog", max_backlog_train},
          {"max_unserved_backlog", max_backlog_serve},
          {"backoffs", backoffs},
          {"max_in_flight", in_flight_max}}},
        {"publishing",
         {{"publishes", publishes}, {"interval_p50_s", publish_interval_p50}, {"interval_max_s", publish_interval_max}}},
        {"bottleneck", bottleneck},
        {"query",
         {{"k", o.k},
          {"rate", o.query_rate},
          {"clients", o.query_clients},
          {"idle", ToJson(idle)},
          {"streaming", ToJson(streaming)},
          {"p99_ratio", query_ratio},
          {"met", query_ok}}},
        {"ping",
         {{"rate", o.ping_rate},
          {"idle", ToJson(idle_ping)},
          {"streaming", ToJson(streaming_ping)},
          {"p99_ratio", ping_ratio}}},
        {"daemon_rss_bytes", rss},
        {"daemon_peak_rss_bytes", hwm},
        {"daemon_exit_status", exit_status},
    };
    std::printf("%s\n", j.dump(2).c_str());
  }
  if (o.keep) {
    std::fprintf(stderr, "kept %s\n", tmp.c_str());
  } else {
    std::filesystem::remove_all(tmp);
  }
  return 0;
}
