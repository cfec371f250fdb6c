// bench_query: query latency and throughput of robocsed, beside the bare
// ZeroMQ echo floor of the same machine, in one run.
//
//   bench_query [--sizes 117,15000,100000] [--relations 10,100,200] [--clients 1,16,64]
//               [--dim 200] [--seconds 4] [--warmup 0.5] [--workers 4]
//               [--robocsed build/bin/robocsed] [--json]
//
// For each size a model of random ANALOGY parameters (latency does not
// depend on their values) is written to a snapshot file, a robocsed process
// is started on an empty store with the trainer off, and the file is
// restored into it through the restore op. Then the load generator's client
// code (tools/loadgen) runs closed-loop REQ clients with queries (h, r, ?)
// of k = 10 only. The same client code measures, in the same run, the bare
// echo floor (tools/loadgen EchoServer, replies of a query reply's size)
// and the daemon's own floor (ping, which goes through every hop of the
// daemon but computes nothing). A single-thread, in-process breakdown of one
// query's handling (decode, score every candidate, top-k, encode) says
// where a query's time goes, the full float32 scan beside the compact scan
// the daemon runs. It ends with the targets' figures (docs/benchmarks.md):
// 15,000 entities, query p50 <= 2.0x echo at 1 client and throughput
// >= 0.6x echo at 16; 100,000 entities, >= 2,500 req/s at 16 clients and
// p50 <= 1.5 ms at 1; 117 entities, ping and query >= 0.8x echo at 16;
// and the CPU ceiling of 16 clients on this machine, from the CPU each
// request costs the client, the daemon's front end and the query's work.
#include <signal.h>
#include <unistd.h>

#include <CLI/CLI.hpp>
#include <algorithm>
#include <chrono>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <map>
#include <nlohmann/json.hpp>
#include <optional>
#include <random>
#include <span>
#include <thread>
#include <sstream>
#include <string>
#include <vector>

#include <Eigen/Core>

#include "bench/bench_daemon.h"
#include "loadgen/loadgen.h"
#include "robocse/client.h"
#include "robocse/model.h"
#include "robocse/protocol.h"
#include "robocse/scan.h"
#include "robocse/snapshot.h"


namespace {

using namespace robocse;
using Clock = std::chrono::steady_clock;

const char* kMethod =
    "Serving path: the robocsed binary in its own process (front thread, 4 workers by default, as users run it), "
    "with the online trainer off (--train false) so that no training competes for the CPU, on a fresh store into "
    "which the model was restored from a snapshot file through the restore op. This is the path a robot's query "
    "takes; an in-process Service would share the benchmark's process, allocator and ZeroMQ context with the "
    "clients. Clients: closed-loop REQ sockets over loopback TCP, one request at a time each, on one driver "
    "thread. Echo floor: a bare ROUTER socket on its own context and thread in this process, answering every "
    "request at once with a frame the size of a k=10 query reply.";

[[noreturn]] void Die(const std::string& what) {
  std::fprintf(stderr, "bench_query: %s\n", what.c_str());
  std::exit(1);
}

template <typename T>
T Check(Result<T> r, const std::string& what) {
  if (!r.ok()) Die(what + ": " + r.status().ToString());
  return std::move(r).value();
}

// A robocsed process on a store in `dir`, serving on a free loopback port.
class Daemon {
 public:
  Daemon(const std::string& binary, const std::string& dir, uint32_t workers,
         const std::vector<std::string>& extra_args) {
    std::filesystem::create_directories(dir);
    const std::string log = dir + "/robocsed.log";
    std::vector<std::string> args = {"--db",          dir + "/db",  "--bind",      "tcp://127.0.0.1:*",
                                     "--train",       "false",      "--workers",   std::to_string(workers),
                                     "--max-message-mb", "1024",    "--log-level", "warn"};
    args.insert(args.end(), extra_args.begin(), extra_args.end());
    if (Status s = process_.Start(binary, args, log); !s.ok()) Die(s.ToString());
    Result<std::string> ep = process_.WaitListening(30);
    if (!ep.ok()) Die(ep.status().ToString() + "; see " + log);
    endpoint_ = *ep;
  }

  ~Daemon() { process_.Signal(SIGTERM, 60); }

  const std::string& endpoint() const { return endpoint_; }
  pid_t pid() const { return process_.pid(); }

 private:
  harness::DaemonProcess process_;
  std::string endpoint_;
};

struct Run {
  std::string kind;  // "echo", "ping" or "query"
  size_t entities = 0, relations = 0;
  uint32_t clients = 0;
  loadgen::LoadReport report;
  double server_cpu_s = -1;  // the daemon's CPU time in the measured phase; -1: not measured
  // robocsed's own p50 of the op (start of handling to reply, from its stats),
  // for the first run of the op on a daemon, when it covers that run alone
  // (and its warm-up); -1 otherwise.
  double server_p50_us = -1;
};

// The p50 robocsed's stats report for `op`, in microseconds, or -1.
double ServerP50Us(const std::string& endpoint, const std::string& op) {
  ClientOptions co;
  co.endpoint = endpoint;
  auto client = Client::Create(co);
  if (!client.ok()) return -1;
  Result<RawReply> raw = (*client)->Stats();
  if (!raw.ok()) return -1;
  Result<protocol::StatsReply> stats = protocol::DecodeStatsReply(raw->bytes);
  if (!stats.ok()) return -1;
  for (const protocol::OpStats& o : stats->ops) {
    if (protocol::OpName(o.op) == op) return o.p50_ms * 1000.0;
  }
  return -1;
}

nlohmann::json RunJson(const Run& r) {
  const auto& o = r.report.overall;
  nlohmann::json j = {{"kind", r.kind},
                      {"clients", r.clients},
                      {"throughput_rps", o.throughput_rps},
                      {"p50_us", o.latency.p50_us},
                      {"p90_us", o.latency.p90_us},
                      {"p99_us", o.latency.p99_us},
                      {"max_us", o.latency.max_us},
                      {"mean_us", o.latency.mean_us},
                      {"requests", o.requests},
                      {"errors", o.errors},
                      {"error_codes", o.error_codes},
                      {"reply_bytes_mean", o.reply_bytes_mean},
                      {"elapsed_s", r.report.elapsed_s},
                      {"client_cpu_us_per_request", o.ok ? r.report.process_cpu_s * 1e6 / o.ok : 0}};
  if (r.kind != "echo") {
    j["entities"] = r.entities;
    j["relations"] = r.relations;
  }
  if (r.server_cpu_s >= 0) j["server_cpu_us_per_request"] = o.ok ? r.server_cpu_s * 1e6 / o.ok : 0;
  if (r.server_p50_us >= 0) j["server_handling_p50_us"] = r.server_p50_us;
  return j;
}

void PrintRun(const Run& r) {
  const auto& o = r.report.overall;
  char entities[32] = "-";
  if (r.kind != "echo") std::snprintf(entities, sizeof(entities), "%zu", r.entities);
  char server_cpu[32] = "-";
  if (r.server_cpu_s >= 0 && o.ok) std::snprintf(server_cpu, sizeof(server_cpu), "%.1f", r.server_cpu_s * 1e6 / o.ok);
  std::printf("%-6s %8s %7u %11.0f %9.1f %9.1f %9.1f %9.1f %8.1f %8s %7llu\n", r.kind.c_str(), entities, r.clients,
              o.throughput_rps, o.latency.p50_us, o.latency.p90_us, o.latency.p99_us, o.latency.max_us,
              o.ok ? r.report.process_cpu_s * 1e6 / o.ok : 0.0, server_cpu,
              static_cast<unsigned long long>(o.errors));
  for (const auto& [code, n] : o.error_codes) std::printf("         errors %s: %llu\n", code.c_str(), (unsigned long long)n);
  std::fflush(stdout);
}

// One query's handling in this process, one thread, no sockets: the best
// microseconds of each step over `iterations` queries.
struct Breakdown {
  size_t entities = 0;
  double decode_us = 0, score_us = 0, topk_us = 0, encode_us = 0, total_us = 0;
  size_t iterations = 0;
  // What other ways of scoring would cost, per query: 16 queries scored in
  // one matrix product (the entity table read once for all of them), and
  // half the table (one query split over the 2 cores).
  double batch16_score_us = 0, half_table_score_us = 0;
  // Reading the entity table once (a vectorized sum, one add per float):
  // the memory floor of any exact scan of the float32 table.
  double read_table_us = 0;
  // What the daemon runs (robocse/scan.h): a query answered from the
  // compact table (scan, bounds, re-scoring, top-k, normalizer), alone and
  // per query in a batch of 16; and the rows re-scored from float32.
  double compact_us = 0, compact2_us = 0, compact16_us = 0;
  double rescored = 0;
};

Breakdown MeasureBreakdown(const Snapshot& snap, uint32_t k, double budget_s) {
  const Model& model = snap.model();
  const loadgen::Names names = loadgen::SyntheticNames(snap.entities().size(), snap.relations().size());
  std::mt19937_64 rng(7);
  std::vector<std::string> requests;
  for (int i = 0; i < 64; ++i) {
    protocol::QueryRequest q;
    q.h = names.entities[rng() % names.entities.size()];
    q.r = names.relations[rng() % names.relations.size()];
    q.missing = protocol::Slot::kTail;
    q.k = k;
    requests.push_back(protocol::EncodeRequest({"\x01", q}));
  }
  std::vector<float> scores(model.num_entities());
  std::vector<double> decode, score, topk, encode;
  const auto deadline = Clock::now() + std::chrono::duration_cast<Clock::duration>(std::chrono::duration<double>(budget_s));
  size_t i = 0;
  while (i < 20 || (Clock::now() < deadline && i < 20000)) {
    const std::string& bytes = requests[i++ % requests.size()];
    const auto t0 = Clock::now();
    protocol::Request req;
    if (!protocol::DecodeRequest(bytes.data(), bytes.size(), protocol::DecodeLimits{}, &req).ok()) Die("decode");
    const auto& q = std::get<protocol::QueryRequest>(req.body);
    const uint32_t h = *snap.entities().Find(*q.h);
    const uint32_t r = *snap.relations().Find(*q.r);
    const auto t1 = Clock::now();
    model.ScoreTails(h, r, scores.data());
    const auto t2 = Clock::now();
    std::vector<ScoredId> top = TopK(scores.data(), scores.size(), q.k);
    const auto t3 = Clock::now();
    protocol::QueryReply reply;
    reply.version = 1;
    for (const ScoredId& s : top) reply.results.push_back({std::string(snap.entities().Name(s.id)), s.score, Confidence(s.score), 0.0f});
    const std::string out = protocol::EncodeQueryReply(req.id, reply);
    const auto t4 = Clock::now();
    auto us = [](auto a, auto b) { return std::chrono::duration<double, std::micro>(b - a).count(); };
    decode.push_back(us(t0, t1));
    score.push_back(us(t1, t2));
    topk.push_back(us(t2, t3));
    encode.push_back(us(t3, t4));
    if (out.empty()) Die("encode");
  }
  // The fastest of many runs: the step's own cost, with as little as can be
  // of the preemptions and cache evictions other processes cause.
  auto best = [](std::vector<double>& v) { return *std::min_element(v.begin(), v.end()); };
  // The alternatives, on the same table, with Eigen as the model uses it.
  using RowMajor = Eigen::Matrix<float, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;
  const Eigen::Index n = static_cast<Eigen::Index>(model.num_entities()), d = model.dim();
  Eigen::Map<const RowMajor> table(model.entity_table(), n, d);
  Eigen::MatrixXf queries = Eigen::MatrixXf::Random(d, 16), batch_scores(n, 16);
  Eigen::VectorXf q = queries.col(0), half_scores(n / 2);
  std::vector<double> batch, half, read;
  const float* raw = model.entity_table();
  const size_t floats = model.num_entities() * model.dim();
  const auto deadline2 = Clock::now() + std::chrono::duration_cast<Clock::duration>(std::chrono::duration<double>(budget_s));
  for (size_t j = 0; j < 5 || (Clock::now() < deadline2 && j < 2000); ++j) {
    const auto t0 = Clock::now();
    batch_scores.noalias() = table * queries;
    const auto t1 = Clock::now();
    half_scores.noalias() = table.topRows(n / 2) * q;
    const auto t2 = Clock::now();
    const float sum = Eigen::Map<const Eigen::ArrayXf>(raw, static_cast<Eigen::Index>(floats)).sum();
    const auto t3 = Clock::now();
    if (sum == 1.2345f) std::printf(" ");  // keeps the sum
    batch.push_back(std::chrono::duration<double, std::micro>(t1 - t0).count() / 16);
    half.push_back(std::chrono::duration<double, std::micro>(t2 - t1).count());
    read.push_back(std::chrono::duration<double, std::micro>(t3 - t2).count());
  }
  // The compact scan, as the service answers (snapshot compact table).
  const CompactTable& compact = snap.compact();
  std::vector<double> alone, batch2, batch16;
  std::vector<EntityQuery> eq(16);
  std::vector<EntityAnswer> answers(16);
  std::mt19937_64 qrng(5);
  size_t rescored = 0, answered = 0;
  const auto deadline3 = Clock::now() + std::chrono::duration_cast<Clock::duration>(std::chrono::duration<double>(budget_s));
  for (size_t j = 0; j < 5 || (Clock::now() < deadline3 && j < 2000); ++j) {
    for (auto& q : eq) {
      q.h = static_cast<EntityId>(qrng() % model.num_entities());
      q.r = static_cast<RelationId>(qrng() % model.num_relations());
      q.k = k;
    }
    // Microseconds per query of the first `count` queries answered as one batch.
    auto per_query = [&](size_t count) {
      const auto t0 = Clock::now();
      AnswerEntityQueries(model, compact, std::span<const EntityQuery>(eq.data(), count),
                          std::span<EntityAnswer>(answers.data(), count));
      return std::chrono::duration<double, std::micro>(Clock::now() - t0).count() / static_cast<double>(count);
    };
    alone.push_back(per_query(1));
    batch2.push_back(per_query(2));
    batch16.push_back(per_query(eq.size()));
    for (const auto& a : answers) rescored += a.rescored;
    answered += answers.size();
  }
  Breakdown b;
  b.compact_us = best(alone);
  b.compact2_us = best(batch2);
  b.compact16_us = best(batch16);
  b.rescored = static_cast<double>(rescored) / static_cast<double>(answered);
  b.batch16_score_us = best(batch);
  b.half_table_score_us = best(half);
  b.read_table_us = best(read);
  b.entities = model.num_entities();
  b.iterations = i;
  b.decode_us = best(decode);
  b.score_us = best(score);
  b.topk_us = best(topk);
  b.encode_us = best(encode);
  b.total_us = b.decode_us + b.score_us + b.topk_us + b.encode_us;
  return b;
}

std::string DefaultRobocsed() {
  std::error_code ec;
  const auto self = std::filesystem::read_symlink("/proc/self/exe", ec);
  if (ec) return "robocsed";
  return (self.parent_path() / "robocsed").string();
}

}  // namespace

int main(int argc, char** argv) {
  CLI::App app("Query latency and throughput of robocsed beside the bare ZeroMQ echo floor");
  std::vector<long> sizes = {117, 15000, 100000}, relations = {10, 100, 200}, clients = {1, 16, 64};
  std::string robocsed = DefaultRobocsed(), scratch;
  std::vector<std::string> daemon_args;
  uint32_t dim = 200, workers = 4, k = 10, threads = 1;
  double seconds = 4, warmup = 0.5;
  bool json = false, no_ping = false;
  app.add_option("--sizes", sizes, "Entity counts, comma separated")->delimiter(',')->capture_default_str();
  app.add_option("--relations", relations, "Relation counts, one per size")->delimiter(',')->capture_default_str();
  app.add_option("--clients", clients, "Concurrent REQ clients, comma separated")->delimiter(',')->capture_default_str();
  app.add_option("--dim", dim, "Embedding dimension")->capture_default_str()->check(CLI::Range(2, 8192));
  app.add_option("--seconds", seconds, "Measured seconds per configuration")
      ->capture_default_str()
      ->check(CLI::PositiveNumber);
  app.add_option("--warmup", warmup, "Warm-up seconds per configuration")
      ->capture_default_str()
      ->check(CLI::NonNegativeNumber);
  app.add_option("--workers", workers, "robocsed --workers")->capture_default_str()->check(CLI::Range(1, 256));
  app.add_option("--daemon-arg", daemon_args, "A further robocsed argument (repeat for several), e.g. --daemon-arg=--query-batch=1");
  app.add_option("--k", k, "k of every query")->capture_default_str()->check(CLI::Range(1, 1000));
  app.add_option("--threads", threads, "Client driver threads")->capture_default_str()->check(CLI::Range(1, 64));
  app.add_option("--robocsed", robocsed, "The robocsed binary")->capture_default_str();
  app.add_option("--dir", scratch, "Scratch folder (default: a new one in the temp folder)");
  app.add_flag("--no-ping", no_ping, "Skip the daemon floor (ping) runs");
  app.add_flag("--json", json, "Print JSON");
  CLI11_PARSE(app, argc, argv);

  if (sizes.empty() || sizes.size() != relations.size()) Die("--relations needs one count per --sizes entry");
  for (long c : clients) {
    if (c < 1) Die("client counts must be positive");
  }
  for (size_t i = 0; i < sizes.size(); ++i) {
    if (sizes[i] < static_cast<long>(k) || relations[i] < 1) Die("every size needs at least k entities and 1 relation");
  }
  if (!std::filesystem::exists(robocsed)) Die("no robocsed at " + robocsed + " (give --robocsed)");
  const bool own_scratch = scratch.empty();
  if (own_scratch) {
    std::string tmpl = (std::filesystem::temp_directory_path() / "bench_query-XXXXXX").string();
    if (!mkdtemp(tmpl.data())) Die("cannot make a scratch folder");
    scratch = tmpl;
  }
  const auto bench_start = Clock::now();

  const std::vector<loadgen::OpWeight> query_mix = {{protocol::Op::kQuery, 1}};
  const std::vector<loadgen::OpWeight> ping_mix = {{protocol::Op::kPing, 1}};
  loadgen::RequestOptions ro;
  ro.k = k;
  auto load_options = [&](const std::string& endpoint, uint32_t c) {
    loadgen::LoadOptions lo;
    lo.endpoint = endpoint;
    lo.clients = c;
    lo.socket = loadgen::SocketKind::kReq;
    lo.seconds = seconds;
    lo.warmup_seconds = warmup;
    lo.threads = threads;
    lo.timeout_ms = 30000;
    return lo;
  };

  if (!json) {
    std::printf("bench_query: %u-dim ANALOGY models, k=%u, %g s measured (+%g s warm-up) per row, %u workers\n", dim,
                k, seconds, warmup, workers);
    std::printf("%s\n\n", kMethod);
    std::printf("%-6s %8s %7s %11s %9s %9s %9s %9s %8s %8s %7s\n", "kind", "entities", "clients", "ok/s", "p50_us",
                "p90_us", "p99_us", "max_us", "cli_cpu", "srv_cpu", "errors");
    std::printf("(cli_cpu, srv_cpu: CPU microseconds per request of this process and of robocsed)\n");
  }

  std::vector<Run> runs;
  // The echo floor, with replies the size of this benchmark's query replies.
  {
    const loadgen::Names names = loadgen::SyntheticNames(15000, 100);
    loadgen::EchoOptions eo;
    eo.reply = loadgen::TypicalQueryReply(names, k);
    const loadgen::RequestPool pool = Check(loadgen::BuildRequestPool(names, query_mix, ro), "echo requests");
    for (long c : clients) {
      auto server = Check(loadgen::EchoServer::Start(eo), "echo server");
      Run r;
      r.kind = "echo";
      r.clients = static_cast<uint32_t>(c);
      r.report = Check(loadgen::RunLoad(load_options(server->endpoint(), r.clients), pool), "echo load");
      if (!json) PrintRun(r);
      runs.push_back(std::move(r));
    }
  }

  std::vector<Breakdown> breakdowns;
  std::vector<double> restore_seconds;
  for (size_t si = 0; si < sizes.size(); ++si) {
    const size_t n_entities = static_cast<size_t>(sizes[si]), n_relations = static_cast<size_t>(relations[si]);
    const loadgen::Names names = loadgen::SyntheticNames(n_entities, n_relations);
    std::shared_ptr<const Snapshot> snap;
    {
      ModelOptions mo;
      mo.dim = dim;
      Model model = Check(Model::Create(mo, n_entities, n_relations, 42 + si), "model");
      Vocabulary ev, rv;
      for (const auto& n : names.entities) ev.Add(n);
      for (const auto& n : names.relations) rv.Add(n);
      SnapshotMeta meta;
      meta.created_unix_ms = std::chrono::duration_cast<std::chrono::milliseconds>(
                                 std::chrono::system_clock::now().time_since_epoch())
                                 .count();
      meta.hyperparameters["origin"] = std::string("bench_query random parameters");
      snap = std::make_shared<const Snapshot>(meta, std::move(ev), std::move(rv), std::move(model));
    }
    const std::string dir = scratch + "/" + std::to_string(n_entities);
    std::filesystem::create_directories(dir);
    const std::string file = dir + "/model.snapshot";
    if (Status s = WriteSnapshotFile(file, *snap); !s.ok()) Die(s.ToString());
    {
      Daemon daemon(robocsed, dir, workers, daemon_args);
      {
        std::ifstream in(file, std::ios::binary);
        std::string bytes((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
        ClientOptions co;
        co.endpoint = daemon.endpoint();
        co.timeout_ms = 600000;
        co.retries = 0;
        auto client = Check(Client::Create(co), "client");
        const auto t0 = Clock::now();
        Check(client->Restore(std::move(bytes)), "restoring " + file);
        restore_seconds.push_back(std::chrono::duration<double>(Clock::now() - t0).count());
      }
      auto measure = [&](const std::string& kind, const loadgen::RequestPool& pool, uint32_t c) {
        Run r;
        r.kind = kind;
        r.entities = n_entities;
        r.relations = n_relations;
        r.clients = c;
        loadgen::LoadOptions lo = load_options(daemon.endpoint(), c);
        double cpu0 = 0, cpu1 = 0;
        lo.measure_started = [&] { cpu0 = bench::ProcessCpuSeconds(daemon.pid()); };
        lo.measure_ended = [&] { cpu1 = bench::ProcessCpuSeconds(daemon.pid()); };
        r.report = Check(loadgen::RunLoad(lo, pool), kind + " load");
        r.server_cpu_s = cpu1 - cpu0;
        if (c == clients.front()) r.server_p50_us = ServerP50Us(daemon.endpoint(), kind);
        if (!json) PrintRun(r);
        runs.push_back(std::move(r));
      };
      if (si == 0 && !no_ping) {
        const loadgen::RequestPool pool = Check(loadgen::BuildRequestPool(names, ping_mix, ro), "ping requests");
        for (long c : clients) measure("ping", pool, static_cast<uint32_t>(c));
      }
      const loadgen::RequestPool pool = Check(loadgen::BuildRequestPool(names, query_mix, ro), "query requests");
      for (long c : clients) measure("query", pool, static_cast<uint32_t>(c));
    }
    breakdowns.push_back(MeasureBreakdown(*snap, k, 0.5));
  }
  if (own_scratch) std::filesystem::remove_all(scratch);

  // The ratios of the targets.
  auto find = [&](const std::string& kind, size_t entities, uint32_t c) -> const Run* {
    for (const Run& r : runs) {
      if (r.kind == kind && r.clients == c && (kind == "echo" || r.entities == entities)) return &r;
    }
    return nullptr;
  };
  nlohmann::json ratios = nlohmann::json::object();
  std::vector<std::string> ratio_lines;
  auto line = [&](const std::string& key, const std::string& what, double value, const char* target, bool met) {
    ratios[key] = value;
    char buf[240];
    std::snprintf(buf, sizeof(buf), "%s: %.2f (target %s)%s", what.c_str(), value, target, met ? "" : "  MISSED");
    ratio_lines.push_back(buf);
  };
  const Run* echo1 = find("echo", 0, 1);
  const Run* echo16 = find("echo", 0, 16);
  auto p50 = [](const Run* r) { return r->report.overall.latency.p50_us; };
  auto rps = [](const Run* r) { return r->report.overall.throughput_rps; };
  if (const Run* q = find("query", 15000, 1); q && echo1) {
    const double v = p50(q) / p50(echo1);
    line("p50_query_15k_over_echo_1_client", "query p50 / echo p50, 15000 entities, 1 client", v, "<= 2.0", v <= 2.0);
  }
  if (const Run* q = find("query", 15000, 16); q && echo16) {
    const double v = rps(q) / rps(echo16);
    line("throughput_query_15k_over_echo_16_clients", "query / echo throughput, 15000 entities, 16 clients", v,
         ">= 0.6", v >= 0.6);
  }
  if (const Run* q = find("query", 100000, 16)) {
    line("throughput_query_100k_16_clients", "query throughput (req/s), 100000 entities, 16 clients", rps(q),
         ">= 2500", rps(q) >= 2500);
  }
  if (const Run* q = find("query", 100000, 1)) {
    line("p50_ms_query_100k_1_client", "query p50 (ms), 100000 entities, 1 client", p50(q) / 1000, "<= 1.5",
         p50(q) <= 1500);
  }
  for (const char* kind : {"ping", "query"}) {
    if (const Run* q = find(kind, 117, 16); q && echo16) {
      const double v = rps(q) / rps(echo16);
      line(std::string("throughput_") + kind + "_117_over_echo_16_clients",
           std::string(kind) + " / echo throughput, 117 entities, 16 clients", v, ">= 0.8", v >= 0.8);
    }
  }
  // The CPU ceiling of 16 clients on this machine: every request costs the
  // client's CPU (this process, as measured), the daemon's per-request
  // front-end CPU (its ping, as measured) and the query's own work (the
  // batched compact answer, in process); the machine has `cores` of them.
  const double cores = std::max(1u, std::thread::hardware_concurrency());
  if (const Run* ping = find("ping", 117, 16); ping && ping->server_cpu_s >= 0) {
    const double ping_srv_us = ping->server_cpu_s * 1e6 / std::max<double>(1, static_cast<double>(ping->report.overall.ok));
    for (size_t i = 0; i < breakdowns.size(); ++i) {
      const Run* q = find("query", breakdowns[i].entities, 16);
      if (!q) continue;
      const double cli_us = q->report.process_cpu_s * 1e6 / std::max<double>(1, static_cast<double>(q->report.overall.ok));
      const double ceiling = cores * 1e6 / (cli_us + ping_srv_us + breakdowns[i].compact16_us);
      ratios["cpu_ceiling_rps_16_clients"][std::to_string(breakdowns[i].entities)] = ceiling;
      char buf[240];
      std::snprintf(buf, sizeof(buf),
                    "CPU ceiling at 16 clients, %zu entities: %.0f req/s = %.0f cores / (client %.1f + daemon "
                    "front end %.1f + query %.1f us); measured %.0f (%.2f of it)",
                    breakdowns[i].entities, ceiling, cores, cli_us, ping_srv_us, breakdowns[i].compact16_us, rps(q),
                    rps(q) / ceiling);
      ratio_lines.push_back(buf);
    }
  }
  const double total_s = std::chrono::duration<double>(Clock::now() - bench_start).count();

  if (json) {
    nlohmann::json j;
    j["method"] = kMethod;
    j["dim"] = dim;
    j["k"] = k;
    j["workers"] = workers;
    j["seconds"] = seconds;
    j["warmup_seconds"] = warmup;
    j["runs"] = nlohmann::json::array();
    for (const Run& r : runs) j["runs"].push_back(RunJson(r));
    j["breakdown"] = nlohmann::json::array();
    for (size_t i = 0; i < breakdowns.size(); ++i) {
      const Breakdown& b = breakdowns[i];
      j["breakdown"].push_back({{"entities", b.entities},
                                {"decode_us", b.decode_us},
                                {"score_us", b.score_us},
                                {"topk_us", b.topk_us},
                                {"encode_us", b.encode_us},
                                {"total_us", b.total_us},
                                {"batch16_score_us_per_query", b.batch16_score_us},
                                {"half_table_score_us", b.half_table_score_us},
                                {"read_table_us", b.read_table_us},
                                {"compact_answer_us", b.compact_us},
                                {"compact_answer_us_per_query_batch2", b.compact2_us},
                                {"compact_answer_us_per_query_batch16", b.compact16_us},
                                {"rescored_rows_per_query", b.rescored},
                                {"iterations", b.iterations},
                                {"restore_s", restore_seconds[i]}});
    }
    j["ratios"] = ratios;
    j["total_s"] = total_s;
    std::printf("%s\n", j.dump(2).c_str());
  } else {
    std::printf("\none query handled in this process, one thread, no sockets (us, best of many):\n");
    std::printf("%8s %9s %9s %9s %9s %9s %10s %12s %11s %11s %9s %10s %10s %9s\n", "entities", "decode", "score",
                "top-k", "encode", "total", "restore_s", "score/16q", "score/2", "read_table", "compact", "compact/2q",
                "compact/16", "rescored");
    for (size_t i = 0; i < breakdowns.size(); ++i) {
      const Breakdown& b = breakdowns[i];
      std::printf("%8zu %9.1f %9.1f %9.1f %9.1f %9.1f %10.2f %12.1f %11.1f %11.1f %9.1f %10.1f %10.1f %9.1f\n",
                  b.entities, b.decode_us, b.score_us, b.topk_us, b.encode_us, b.total_us, restore_seconds[i],
                  b.batch16_score_us, b.half_table_score_us, b.read_table_us, b.compact_us, b.compact2_us,
                  b.compact16_us, b.rescored);
    }
    std::printf("(score, top-k: the full float32 scan; score/16q: per query when 16 queries are scored in one matrix\n"
                " product; score/2: half the entity table, i.e. one query split over 2 cores; read_table: summing the\n"
                " float32 entity table once, the memory floor of any exact scan of it; compact: what the\n"
                " daemon runs, an exact answer from the compact scan (robocse/scan.h), alone; compact/2q, compact/16:\n"
                " per query in a batch of 2 and of 16; rescored: rows per query scored again from float32)\n\n");
    std::printf("robocsed's own p50 (start of handling to reply, its stats; log buckets, +-19%%) beside the clients':\n");
    for (const Run& r : runs) {
      if (r.server_p50_us < 0) continue;
      std::printf("  %-5s %6zu entities, %2u client%s: daemon %8.1f us, client %8.1f us\n", r.kind.c_str(), r.entities,
                  r.clients, r.clients == 1 ? " " : "s", r.server_p50_us, r.report.overall.latency.p50_us);
    }
    std::printf("\n");
    for (const auto& l : ratio_lines) std::printf("%s\n", l.c_str());
    std::printf("total %.1f s\n", total_s);
  }
  return 0;
}
