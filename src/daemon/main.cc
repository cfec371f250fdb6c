// robocsed: the robocse daemon. Opens the store, serves protocol v1 on a
// ZeroMQ ROUTER socket, trains a first model when it has observations but
// none, and on SIGINT/SIGTERM finishes the requests in flight, checks the
// latest snapshot is persisted and closes the store. schemas/config.md
// documents every option and the config file.
#include <malloc.h>
#include <signal.h>
#include <spdlog/sinks/stdout_color_sinks.h>
#include <spdlog/spdlog.h>

#include <CLI/CLI.hpp>
#include <rocksdb/env.h>
#include <algorithm>
#include <atomic>
#include <chrono>
#include <condition_variable>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <fstream>
#include <mutex>
#include <nlohmann/json.hpp>
#include <optional>
#include <string>
#include <thread>
#include <type_traits>
#include <vector>

#include <unistd.h>

#include <cctype>
#include <cerrno>

#include "daemon/metrics.h"
#include "robocse/fleet.h"
#include "robocse/server.h"
#include "robocse/snapshot.h"
#include "robocse/store.h"
#include "robocse/online.h"
#include "robocse/thread_priority.h"
#include "robocse/train.h"
#include "robocse/trainer_link.h"

namespace {

using namespace robocse;

// The command line fills the option structs of the parts it configures
// directly: each setting's default is the one its header states.
struct DaemonOptions {
  std::string db = "./robocse-data";
  std::string config;
  // HOST:PORT of the Prometheus endpoint (daemon/metrics.h); "" is off.
  std::string metrics_bind;
  bool train = true;
  std::string log_level = "info";
  // The time slice every thread of the daemon asks of the kernel
  // (robocse/thread_priority.h); 0: the kernel's default.
  uint32_t reply_slice_us = 100;
  // CurveZMQ (schemas/config.md, "Security").
  std::string curve_secret_key_file;
  std::string allow_keys;
  std::string admin_keys;
  // --max-batch (server.limits) also bounds the store's batches.
  ServerOptions server;
  StoreOptions store;
  OnlineTrainerOptions trainer;
  // Fleet mode (docs/fleet.md): on when fleet.servers is not empty.
  FleetOptions fleet;
  std::string nats;  // --nats, comma-separated
};

// Exit codes.
constexpr int kExitOk = 0;
constexpr int kExitFailure = 1;
constexpr int kExitUsage = 2;

// Turns the config file's keys into command-line arguments placed before
// the real ones, so that a flag given on the command line wins (every
// option takes its last value). A key is the option's long name without
// the leading dashes, with '_' or '-': {"max_message_mb": 128}.
Result<std::vector<std::string>> ConfigArgs(const std::string& path, const CLI::App& app) {
  std::ifstream in(path);
  if (!in) return Status::IOError("cannot read config file " + path);
  nlohmann::json j;
  try {
    j = nlohmann::json::parse(in);
  } catch (const nlohmann::json::exception& e) {
    return Status::InvalidArgument("config file " + path + " is not valid JSON: " + e.what());
  }
  if (!j.is_object()) return Status::InvalidArgument("config file " + path + " must hold one JSON object");
  std::vector<std::string> args;
  for (const auto& [key, value] : j.items()) {
    std::string flag = key;
    for (char& c : flag) {
      if (c == '_') c = '-';
    }
    flag = "--" + flag;
    if (flag == "--config") return Status::InvalidArgument("config file " + path + ": 'config' cannot nest");
    try {
      (void)app.get_option(flag);
    } catch (const CLI::OptionNotFound&) {
      return Status::InvalidArgument("config file " + path + ": unknown key '" + key + "'");
    }
    std::string text;
    if (value.is_string()) {
      text = value.get<std::string>();
    } else if (value.is_boolean()) {
      text = value.get<bool>() ? "true" : "false";
    } else if (value.is_number()) {
      text = value.dump();
    } else {
      return Status::InvalidArgument("config file " + path + ": key '" + key + "' must be a string, number or boolean");
    }
    args.push_back(flag + "=" + text);
  }
  return args;
}

// What the Service tells the trainer (acknowledged batches, restores), and
// the trainer's figures in the stats reply.
ServiceHooks HooksFor(TrainerLink* link) {
  ServiceHooks h;
  h.observed = [link](Seq seq) { link->NoteAcknowledged(seq); };
  h.before_restore = [link] { link->BeforeRestore(); };
  h.after_restore = [link](std::shared_ptr<const Snapshot> published) { link->AfterRestore(std::move(published)); };
  h.stats = [link](protocol::StatsReply* r) {
    const OnlineStats t = link->Totals();
    protocol::TrainingStats out;
    out.running = t.running;
    out.caught_up = t.caught_up;
    out.steps = t.steps;
    out.sgd_updates = t.sgd_updates;
    out.steps_per_s = t.steps_per_second;
    out.updates_per_s = t.updates_per_second;
    out.loss = t.loss;
    out.fresh_fraction = t.fresh_fraction;
    out.trained_through_seq = t.trained_through_seq;
    out.served_through_seq = t.served_through_seq;
    out.lag_observations = t.lag_observations;
    out.lag_s = t.lag_seconds;
    out.ack_to_served_p50_s = t.ack_to_served.p50_seconds;
    out.ack_to_served_p99_s = t.ack_to_served.p99_seconds;
    out.publishes = t.publishes;
    out.backoffs = t.backoffs;
    out.catch_up_steps = t.catch_up_steps;
    out.errors = t.errors;
    out.last_error = t.last_error;
    r->training = out;
  };
  return h;
}

// A node name from the host and the bound port: "host-5555".
std::string DefaultNodeName(const std::string& endpoint) {
  char host[256] = {};
  if (gethostname(host, sizeof(host) - 1) != 0 || !host[0]) std::snprintf(host, sizeof(host), "node");
  std::string name;
  for (const char* c = host; *c; ++c) name += std::isalnum(static_cast<unsigned char>(*c)) ? *c : '-';
  const size_t colon = endpoint.rfind(':');
  if (colon != std::string::npos) name += "-" + endpoint.substr(colon + 1);
  return name;
}

// Whether the endpoint can be reached only from this machine.
bool IsLocalEndpoint(const std::string& endpoint) {
  for (const char* prefix : {"tcp://127.", "tcp://localhost:", "tcp://[::1]:", "ipc://", "inproc://"}) {
    if (endpoint.rfind(prefix, 0) == 0) return true;
  }
  return false;
}

// The CURVE options from the key files, or nullopt with CURVE off. Sets
// *exit_code when the files are unusable.
std::optional<CurveServerOptions> CurveOptions(const DaemonOptions& o, int* exit_code) {
  *exit_code = kExitOk;
  if (o.curve_secret_key_file.empty()) return std::nullopt;
  auto fail = [exit_code](const Status& s) {
    spdlog::error("{}", s.message());
    *exit_code = s.code() == StatusCode::kIOError ? kExitFailure : kExitUsage;
    return std::nullopt;
  };
  CurveServerOptions c;
  Result<CurveKeyPair> keys = ReadCurveKeyPairFile(o.curve_secret_key_file);
  if (!keys.ok()) return fail(keys.status());
  c.keys = *keys;
  Result<std::vector<std::string>> allowed = ReadCurveKeyList(o.allow_keys);
  if (!allowed.ok()) return fail(allowed.status());
  c.allowed_keys = *allowed;
  if (!o.admin_keys.empty()) {
    Result<std::vector<std::string>> admins = ReadCurveKeyList(o.admin_keys);
    if (!admins.ok()) return fail(admins.status());
    c.admin_keys = *admins;
  }
  if (c.allowed_keys.empty() && c.admin_keys.empty()) {
    return fail(Status::InvalidArgument("the allowlist " + o.allow_keys + " holds no key: the daemon would admit nobody"));
  }
  return c;
}

int Run(const DaemonOptions& o) {
  auto level = spdlog::level::from_str(o.log_level);
  spdlog::set_level(level);

  // SIGINT and SIGTERM are taken by sigwait in this thread only; block them
  // before any other thread exists so every thread inherits the mask.
  sigset_t signals;
  sigemptyset(&signals);
  sigaddset(&signals, SIGINT);
  sigaddset(&signals, SIGTERM);
  pthread_sigmask(SIG_BLOCK, &signals, nullptr);
  // The time slice too, before any other thread exists: they all inherit it.
  errno = 0;
  if (!SetThreadTimeSlice(std::chrono::microseconds{o.reply_slice_us})) {
    spdlog::warn("the kernel did not take a time slice of {} us (--reply-slice-us): {}", o.reply_slice_us,
                 errno != 0 ? std::strerror(errno) : "the daemon's scheduling policy has no time slices");
  } else if (std::optional<std::chrono::microseconds> slice = ThreadTimeSlice()) {
    spdlog::debug("time slice of every thread: {} us", slice->count());
  } else {
    spdlog::debug("this kernel keeps its own time slices (--reply-slice-us has no effect before Linux 6.12)");
  }

  int curve_exit = kExitOk;
  std::optional<CurveServerOptions> curve = CurveOptions(o, &curve_exit);
  if (curve_exit != kExitOk) return curve_exit;
  if (!curve && !IsLocalEndpoint(o.server.bind)) {
    spdlog::warn("serving {} without CURVE: anyone who can reach it may observe and restore; see the README, "
                 "\"Security\"", o.server.bind);
  }

  if (!o.metrics_bind.empty()) {
    if (Status s = CheckMetricsBind(o.metrics_bind); !s.ok()) {
      spdlog::error("--metrics-bind: {}", s.message());
      return kExitUsage;
    }
  }

  // RocksDB's flushes and compactions (snapshots are large writes) yield to
  // the query workers, as the trainer does.
  for (auto pool : {rocksdb::Env::Priority::LOW, rocksdb::Env::Priority::HIGH}) {
    (void)rocksdb::Env::Default()->LowerThreadPoolCPUPriority(pool, rocksdb::CpuPriority::kLow);
  }
  Result<std::unique_ptr<Store>> store = Store::Open(o.db, o.store);
  if (!store.ok()) {
    spdlog::error("cannot open the store in {}: {}", o.db, store.status().ToString());
    return kExitFailure;
  }
  spdlog::info("store {}: {} observations, {} entities, {} relations", o.db, (*store)->last_seq(),
               (*store)->num_entities(), (*store)->num_relations());

  ServerOptions opts = o.server;
  opts.curve = std::move(curve);
  Result<std::unique_ptr<Server>> server = Server::Start(opts, store->get());
  if (!server.ok()) {
    spdlog::error("cannot start the server: {}", server.status().ToString());
    return kExitFailure;
  }
  std::unique_ptr<TrainerLink> trainer;
  if (o.train) {
    Server* srv = server->get();
    trainer = std::make_unique<TrainerLink>(o.trainer, store->get(), srv->service()->publisher(),
                                            [srv] { return static_cast<size_t>(srv->counters().in_flight); });
  }

  // Fleet mode: the replicated log takes the observes; the trainer runs
  // while this node holds the lease.
  std::unique_ptr<Fleet> fleet;
  if (!o.fleet.servers.empty()) {
    FleetOptions fo = o.fleet;
    if (fo.advertise.empty()) fo.advertise = (*server)->endpoint();
    if (fo.node.empty()) fo.node = DefaultNodeName((*server)->endpoint());
    if (opts.curve) {
      fo.curve_public_key = opts.curve->keys.public_key;
      fo.curve_secret_key = opts.curve->keys.secret_key;
      fo.curve_server_key = opts.curve->keys.public_key;
    }
    Fleet::Hooks fh;
    TrainerLink* t = trainer.get();
    fh.role = [t, node = fo.node](bool lead) {
      if (!t) return;
      if (lead) {
        if (Status s = t->Start(); !s.ok()) spdlog::error("fleet: cannot start the trainer: {}", s.ToString());
      } else {
        t->Stop();
      }
    };
    fh.applied = [t](Seq seq) {
      if (t) t->NoteAcknowledged(seq);
    };
    Result<std::unique_ptr<Fleet>> f = Fleet::Start(fo, store->get(), (*server)->service()->publisher(), fh);
    if (!f.ok()) {
      spdlog::error("cannot join the fleet: {}", f.status().ToString());
      return f.status().code() == StatusCode::kInvalidArgument ? kExitUsage : kExitFailure;
    }
    fleet = std::move(f).value();
    spdlog::info("fleet: node {} on NATS {} (stream {}, {} replicas), reachable at {}", fo.node, o.nats,
                 fo.stream, fo.replicas, fo.advertise);
  }

  std::unique_ptr<MetricsEndpoint> metrics;
  if (!o.metrics_bind.empty()) {
    MetricsSources sources;
    sources.server = server->get();
    sources.store = store->get();
    if (TrainerLink* t = trainer.get()) sources.training = [t] { return t->Totals(); };
    Result<std::unique_ptr<MetricsEndpoint>> m = MetricsEndpoint::Start(o.metrics_bind, std::move(sources));
    if (!m.ok()) {
      spdlog::error("cannot start the metrics endpoint: {}", m.status().ToString());
      return kExitFailure;
    }
    metrics = std::move(m).value();
    if (!IsLocalEndpoint("tcp://" + o.metrics_bind)) {
      spdlog::warn("metrics are served on {}, beyond this machine, without authentication", metrics->url());
    }
  }

  if (o.server.serving_cpu >= 0) {
    spdlog::info("the front end and ZeroMQ's I/O thread run on CPU {}", o.server.serving_cpu);
  }
  // The lines tests and scripts wait for; they name the bound endpoints.
  std::printf("robocsed listening on %s\n", (*server)->endpoint().c_str());
  if (metrics) std::printf("robocsed metrics on %s\n", metrics->url().c_str());
  std::fflush(stdout);

  if (fleet) {
    ServiceHooks h = trainer ? HooksFor(trainer.get()) : ServiceHooks{};
    Fleet* f = fleet.get();
    h.observe = [f](const protocol::ObserveRequest& r) { return f->Observe(r); };
    h.serve_cap = [f] { return f->ServeCap(); };
    h.stats = [f, trained = h.stats](protocol::StatsReply* r) {
      if (trained) trained(r);
      const FleetStats s = f->Stats();
      protocol::FleetStatsReply out;
      out.node = s.node;
      out.trainer = s.trainer;
      out.lease_holder = s.lease_holder;
      out.connected = s.connected;
      out.applied_stream_seq = s.applied_stream_seq;
      out.stream_last_seq = s.stream_last_seq;
      out.announced_version = s.announced_version;
      out.installed = s.installed;
      out.takeovers = s.takeovers;
      out.skipped_messages = s.skipped_messages;
      out.publish_errors = s.publish_errors;
      out.last_error = s.last_error;
      r->fleet = std::move(out);
    };
    (*server)->service()->SetHooks(std::move(h));
  } else if (trainer) {
    (*server)->service()->SetHooks(HooksFor(trainer.get()));
    Status s = trainer->Start();
    if (!s.ok()) {
      spdlog::error("cannot start the trainer: {}", s.ToString());
      return kExitFailure;
    }
  }

  // Once a second, give the heap's free pages back (the 4 MiB mmap
  // threshold, main(), leaves snapshots below it and the training steps'
  // buffers in the heap; between trims a step reuses its buffers' pages).
  int sig = 0;
  const timespec tick{1, 0};
  while ((sig = sigtimedwait(&signals, nullptr, &tick)) < 0) {
    if (errno == EAGAIN) malloc_trim(0);
  }
  spdlog::info("received {}; finishing the requests in flight", sig == SIGINT ? "SIGINT" : "SIGTERM");
  metrics.reset();

  (*server)->Stop();
  // Releases the lease (stopping the trainer, which publishes its last
  // state while the versions are still its own).
  if (fleet) fleet->Stop();
  if (trainer) {
    // Publishes the model's last state, so a restart resumes from it.
    (*server)->service()->SetHooks({});
    trainer->Stop();
  }
  if (Status s = (*server)->service()->publisher()->FlushPersists(); !s.ok()) {
    spdlog::warn("a snapshot was served without being persisted: {}", s.ToString());
  }
  if (auto latest = (*server)->service()->Latest()) {
    const uint64_t v = latest->meta().version;
    std::vector<uint64_t> stored = (*store)->SnapshotVersions();
    if (std::find(stored.begin(), stored.end(), v) == stored.end()) {
      Status s = (*store)->PutSnapshot(v, EncodeSnapshot(*latest),
                                       std::min(latest->meta().trained_through_seq, (*store)->last_seq()));
      if (!s.ok()) spdlog::error("persisting snapshot {} failed: {}", v, s.ToString());
    }
    spdlog::info("latest snapshot {} is persisted", v);
  }
  server->reset();
  store->reset();
  spdlog::info("store closed; bye");
  spdlog::shutdown();
  return kExitOk;
}

}  // namespace

int main(int argc, char** argv) {
  // Snapshots and model tables are megabytes each and come and go several
  // times a second. glibc raises its mmap threshold after each such free
  // (up to 32 MiB), after which they come from the heap and a freed one
  // stays resident: under bench_soak RSS kept growing with nothing else
  // growing. A fixed threshold keeps them mmapped, returned on free. It is
  // 4 MiB, above the 1-2 MiB packing buffers that every matrix product of
  // a training step allocates and frees: mmapped, each step paid for their
  // pages again (page faults were a third of the trainer's time on a 14.5k-
  // entity graph, bench_freshness). A fixed mmap threshold also fixes the
  // trim threshold at 128 KiB, which returned the heap's top after every
  // step; 16 MiB keeps it, and a malloc_trim once a second returns what is
  // free (Run).
  mallopt(M_MMAP_THRESHOLD, 4 << 20);
  mallopt(M_TRIM_THRESHOLD, 16 << 20);
  spdlog::set_default_logger(spdlog::stderr_color_mt("robocsed"));
  spdlog::set_pattern("%Y-%m-%dT%H:%M:%S.%e %^%l%$ %v");

  DaemonOptions o;
  CLI::App app{"robocsed: the robocse daemon (protocol v1 over ZeroMQ; see schemas/protocol.md)"};
  app.option_defaults()->multi_option_policy(CLI::MultiOptionPolicy::TakeLast);
  app.set_version_flag("--version", kServerName);
  ServerOptions& sv = o.server;
  PublisherOptions& pub = sv.service.publishing;
  OnlineTrainerOptions& tr = o.trainer;
  // A setting kept in other units than its flag's: the flag's value goes
  // through `set`, and --help shows the struct's default in the flag's units.
  auto scaled = [&app](const std::string& name, auto current, auto set, const std::string& help) {
    using T = decltype(current);
    std::string shown;
    if constexpr (std::is_same_v<T, std::string>) {
      shown = current;
    } else {
      shown = std::to_string(current);
    }
    return app.add_option_function<T>(name, set, help)->default_str(shown);
  };
  app.add_option("--db", o.db, "Data folder (RocksDB store)")->capture_default_str();
  app.add_option("--bind", sv.bind, "ZeroMQ endpoint of the ROUTER socket")->capture_default_str();
  app.add_option("--config", o.config, "JSON config file; command-line flags override it");
  app.add_option("--metrics-bind", o.metrics_bind,
                 "HOST:PORT of a Prometheus endpoint serving GET /metrics (schemas/metrics.md); off when empty")
      ->capture_default_str();
  app.add_option("--workers", sv.workers, "Worker threads")->capture_default_str()->check(CLI::Range(1, 256));
  app.add_option("--query-batch", sv.max_batch,
                 "Queries waiting for a worker are answered together, up to this many in one pass over the "
                 "entity table (1: one at a time)")
      ->capture_default_str()
      ->check(CLI::Range(1, 4096));
  app.add_option("--scan-helper", sv.service.scan_helper,
                 "A helper thread takes part of a lone query's scan of a large table (32,768 entities or more), "
                 "so one query uses two cores")
      ->capture_default_str();
  app.add_option("--query-threads", sv.query_threads,
                 "Workers that answer queries at once (0: every core for queries on 40,000 entities x 200 dims "
                 "or more, one fewer than the cores for smaller ones); queries arriving meanwhile form the "
                 "next batch")
      ->capture_default_str()
      ->check(CLI::Range(0, 256));
  app.add_option(
         "--front-scan", sv.front_scan,
         "When one thread scans at a time (--query-threads 1, or automatic below 40,000 entities x 200 "
         "dims), the front end's thread answers each batch of queries itself, with no hand-off to a "
         "worker")
      ->capture_default_str();
  app.add_option(
         "--serving-cpu", sv.serving_cpu,
         "Pin the front end's thread and ZeroMQ's I/O thread to this CPU, so that their wake-ups of "
         "each other stay on one CPU; workers and the trainer stay unpinned, and batches of queries go "
         "to the workers (-1: not pinned)")
      ->capture_default_str()
      ->check(CLI::Range(-1, 4095));
  app.add_option("--poll-us", sv.poll_us,
                 "When the front end has nothing left to do, it polls for this many microseconds before it "
                 "sleeps, so that a request arriving soon after a reply wakes no thread; costs the CPU spent "
                 "polling (0: it sleeps at once)")
      ->capture_default_str()
      ->check(CLI::Range(0, 10000));
  scaled("--hwm", sv.send_hwm, [&sv](int hwm) { sv.send_hwm = sv.receive_hwm = hwm; },
         "ZMQ_SNDHWM and ZMQ_RCVHWM of every socket, in messages")
      ->check(CLI::NonNegativeNumber);
  scaled("--max-message-mb", sv.max_message_bytes >> 20, [&sv](size_t mb) { sv.max_message_bytes = mb << 20; },
         "Largest request in MiB (ZMQ_MAXMSGSIZE)")
      ->check(CLI::Range(1, 4095));
  app.add_option("--max-batch", sv.limits.max_batch_triples, "Most triples in one observe or score request")
      ->capture_default_str()
      ->check(CLI::Range(1, 1000000));
  app.add_option("--max-k", sv.limits.max_k, "Largest k of a query")
      ->capture_default_str()
      ->check(CLI::Range(1, 1000000));
  app.add_option("--retain", pub.retention.retain, "Snapshot versions retained for pinned queries")
      ->capture_default_str()
      ->check(CLI::Range(1, 1000));
  app.add_option("--retain-seconds", pub.retention.retain_seconds,
                 "Also retain every version published or pinned by a request in the last S seconds (0: off)")
      ->capture_default_str()
      ->check(CLI::Range(0.0, 86400.0));
  scaled("--retain-memory-mb", pub.retention.max_bytes >> 20, [&pub](size_t mb) { pub.retention.max_bytes = mb << 20; },
         "Memory budget in MiB of the versions retained by --retain-seconds (the --retain newest stay)")
      ->check(CLI::Range(0, 1 << 20));
  app.add_option("--persist-every-seconds", pub.persist_every_seconds,
                 "Write the newest trained snapshot to the store at most once every S seconds "
                 "(0: after every publish; a clean stop and restore always write)")
      ->check(CLI::Range(0.0, 86400.0))
      ->capture_default_str();
  app.add_option("--dedup-window-seconds", o.store.dedup_window_seconds,
                 "Remember an observe batch's (source, batch_id) this long; a retry after it is stored again (0: no "
                 "age bound)")
      ->check(CLI::Range(0.0, 1e9))
      ->capture_default_str();
  app.add_option("--dedup-window-observations", o.store.dedup_window_observations,
                 "Remember an observe batch's (source, batch_id) while fewer than N observations came after it "
                 "(0: no count bound)")
      ->capture_default_str();
  app.add_option("--retention-observations", o.store.retention_max_observations,
                 "Keep the newest N observations in the raw log; older ones are folded into the per-triple and "
                 "per-(env, triple) counts, which are kept forever (0: no count bound)")
      ->capture_default_str();
  app.add_option("--retention-age-seconds", o.store.retention_max_age_seconds,
                 "Fold raw log records stored more than S seconds ago into the counts (0: no age bound)")
      ->check(CLI::Range(0.0, 1e10))
      ->capture_default_str();
  app.add_option("--retention-every-seconds", o.store.retention_every_seconds,
                 "How often the retention pass runs (0: never)")
      ->check(CLI::Range(0.0, 86400.0))
      ->capture_default_str();
  app.add_option("--drain-timeout-ms", sv.drain_timeout_ms, "On SIGINT/SIGTERM, how long requests in flight may take")
      ->capture_default_str()
      ->check(CLI::NonNegativeNumber);
  app.add_option("--train", o.train,
                 "Run the online trainer: a first pass when there are observations but no model, then "
                 "fine-tuning on every new observation with replay of older ones")
      ->capture_default_str();
  scaled("--model", std::string(ModelKindName(tr.initial.model.kind)),
         [&tr](const std::string& name) { tr.initial.model.kind = *ParseModelKind(name); },
         "Model kind: analogy, distmult or complex")
      ->check(CLI::IsMember({"analogy", "distmult", "complex"}));
  app.add_option("--dim", tr.initial.model.dim, "Embedding dimension")
      ->capture_default_str()
      ->check(CLI::Range(2, 8192));
  app.add_option("--epochs", tr.initial.epochs, "Epochs of the first training pass")
      ->capture_default_str()
      ->check(CLI::Range(1, 100000));
  app.add_option("--train-threads", tr.initial.threads, "Hogwild threads of the first training pass")
      ->capture_default_str()
      ->check(CLI::Range(1, 64));
  app.add_option("--learning-rate", tr.sgd.learning_rate, "AdaGrad learning rate")->capture_default_str();
  app.add_option("--l2", tr.sgd.l2, "L2 regularisation weight")->capture_default_str();
  app.add_option("--negatives", tr.sgd.negatives, "Filtered negatives per positive")->capture_default_str();
  app.add_option("--seed", tr.seed, "Training seed")->capture_default_str();
  app.add_option("--train-time-limit", tr.initial.time_limit_seconds,
                 "Seconds the first training pass may take (0: no limit)")
      ->capture_default_str()
      ->check(CLI::NonNegativeNumber);
  app.add_option("--train-batch", tr.batch_size, "Fresh positives per online step, at most")
      ->capture_default_str()
      ->check(CLI::Range(1, 1 << 20));
  app.add_option("--streaming-batch", tr.streaming_batch_size,
                 "Fresh positives per online step, at most, while observations stream in (catch-up on)")
      ->capture_default_str()
      ->check(CLI::Range(1, 1 << 20));
  app.add_option("--train-min-batch", tr.min_batch_size,
                 "Fresh positives per online step when little is owed (steps take 1/8 of what is owed)")
      ->capture_default_str()
      ->check(CLI::Range(1, 1 << 20));
  app.add_option("--replay-ratio", tr.replay_ratio, "Replayed old positives per fresh one (0: plain fine-tuning)")
      ->capture_default_str()
      ->check(CLI::NonNegativeNumber);
  scaled("--replay-weighting", std::string(ReplayWeightingName(tr.replay_weighting)),
         [&tr](const std::string& name) { tr.replay_weighting = *ParseReplayWeighting(name); },
         "Replay by observation count or by unique triple")
      ->check(CLI::IsMember({"observation", "unique"}));
  app.add_option("--fresh-passes", tr.fresh_passes, "Passes each new observation gets")
      ->capture_default_str()
      ->check(CLI::Range(1, 10000));
  app.add_option("--idle-epochs", tr.idle_epochs,
                 "Replay-only consolidation after new data, in epochs of the history (0: none)")
      ->capture_default_str()
      ->check(CLI::NonNegativeNumber);
  app.add_option("--catch-up-lag", tr.catch_up_lag_seconds,
                 "Seconds of backlog after which steps train only on new observations (0: never)")
      ->capture_default_str()
      ->check(CLI::NonNegativeNumber);
  app.add_option("--catch-up-candidates", tr.catch_up_candidates,
                 "Sampled candidates of a catch-up step's softmax (0: the steps' own)")
      ->capture_default_str()
      ->check(CLI::Range(0u, kAutoCandidates - 1));
  app.add_option("--publish-every-steps", tr.publish_every_steps, "Publish after this many steps (0: off)")
      ->capture_default_str();
  app.add_option("--publish-every-seconds", tr.publish_every_seconds,
                 "Publish after this many seconds when the model changed (0: off)")
      ->capture_default_str()
      ->check(CLI::NonNegativeNumber);
  app.add_option("--publish-fresh-seconds", tr.publish_fresh_seconds,
                 "Publish this soon after the last publish when the model learnt an acknowledged observation not yet "
                 "served (0: wait for --publish-every-seconds)")
      ->capture_default_str()
      ->check(CLI::NonNegativeNumber);
  app.add_option("--publish-spacing", tr.publish_spacing,
                 "No publish sooner than this many times the last publish's CPU time after it (publishing takes at "
                 "most 1 / (1 + this) of the trainer; 0: no floor)")
      ->capture_default_str()
      ->check(CLI::NonNegativeNumber);
  app.add_option("--cpu-share", tr.cpu_share, "Share of one core the trainer may use, in (0, 1]")
      ->capture_default_str()
      ->check(CLI::Range(0.01, 1.0));
  app.add_option("--reply-slice-us", o.reply_slice_us,
                 "Time slice in microseconds that every thread of the daemon asks of the kernel (Linux 6.12 and "
                 "later; clamped to 100..100000): a query worker that wakes while the cores are busy usually gets "
                 "one at once, not after the running thread's slice (about 1.4 ms by default on 2 cores); 0: the "
                 "kernel's default")
      ->capture_default_str()
      ->check(CLI::Range(0u, 100000u));
  app.add_option("--trainer-nice", tr.nice,
                 "Nice value of the trainer's threads, 0..19 (0: the daemon's own priority)")
      ->capture_default_str()
      ->check(CLI::Range(0, 19));
  app.add_option("--backoff-queue-depth", tr.backoff_queue_depth,
                 "The trainer waits while this many requests are in flight (0: never)")
      ->capture_default_str();
  app.add_option("--max-backoff-ms", tr.max_backoff_ms, "The longest the trainer waits in a row for the queue")
      ->capture_default_str();
  app.add_option("--log-level", o.log_level, "trace, debug, info, warn, error, critical or off")
      ->capture_default_str()
      ->check(CLI::IsMember({"trace", "debug", "info", "warn", "error", "critical", "off"}));

  app.add_option("--curve-secret-key-file", o.curve_secret_key_file,
                 "Turn on CurveZMQ with the server key pair in this file (robocse keygen; mode 600)");
  app.add_option("--allow-keys", o.allow_keys,
                 "With CURVE: file of client public keys (Z85, one a line, '#' comments) admitted; required");
  app.add_option("--admin-keys", o.admin_keys,
                 "With CURVE: file of client public keys that may also run restore (admin ops)");

  FleetOptions& fl = o.fleet;
  app.add_option("--nats", o.nats,
                 "Fleet mode (docs/fleet.md): NATS server URLs, comma-separated (nats://host:4222,...); off when "
                 "empty");
  app.add_option("--node", fl.node, "Fleet: this node's name, unique in the fleet (default: host-port)");
  app.add_option("--advertise", fl.advertise,
                 "Fleet: the ZeroMQ endpoint other nodes reach this one at (default: the bound endpoint)");
  app.add_option("--nats-replicas", fl.replicas, "Fleet: copies of the replicated log (3 on a 3-server cluster)")
      ->capture_default_str()
      ->check(CLI::Range(1, 5));
  app.add_option("--nats-stream", fl.stream, "Fleet: the JetStream stream of observations")->capture_default_str();
  app.add_option("--nats-subject", fl.subject, "Fleet: the stream's subject")->capture_default_str();
  app.add_option("--nats-max-bytes", fl.max_bytes,
                 "Fleet: the stream's size limit in bytes; beyond it observes are refused (-1: none)")
      ->capture_default_str();
  app.add_option("--nats-duplicate-window", fl.duplicate_window_seconds,
                 "Fleet: seconds within which the stream drops a batch resent with the same (source, batch_id)")
      ->capture_default_str()
      ->check(CLI::PositiveNumber);
  app.add_option("--lease-seconds", fl.lease_seconds,
                 "Fleet: the trainer lease's life without a refresh; another node trains after it lapses")
      ->capture_default_str()
      ->check(CLI::Range(0.5, 600.0));
  app.add_option("--nats-timeout", fl.publish_timeout_seconds,
                 "Fleet: seconds an observe waits for the replicated log's acknowledgement, then for this node to "
                 "apply it")
      ->capture_default_str()
      ->check(CLI::Range(0.05, 600.0));
  app.add_option("--nats-user", fl.user, "Fleet: NATS user name");
  app.add_option("--nats-password", fl.password, "Fleet: NATS password");
  app.add_option("--nats-token", fl.token, "Fleet: NATS authentication token");
  app.add_option("--nats-creds", fl.creds_file, "Fleet: NATS credentials file (JWT and NKey seed)");
  app.add_option("--nats-tls-ca", fl.tls_ca_file, "Fleet: CA certificate file; turns on TLS to NATS");

  std::vector<std::string> args;
  for (int i = 1; i < argc; ++i) args.emplace_back(argv[i]);
  // The config file, if named, is read first; its values go before the
  // command line's so that the command line wins.
  std::string config;
  for (size_t i = 0; i < args.size(); ++i) {
    if (args[i] == "--config" && i + 1 < args.size()) config = args[i + 1];
    if (args[i].rfind("--config=", 0) == 0) config = args[i].substr(9);
  }
  if (!config.empty()) {
    auto extra = ConfigArgs(config, app);
    if (!extra.ok()) {
      std::fprintf(stderr, "robocsed: %s\n", extra.status().message().c_str());
      return extra.status().code() == StatusCode::kIOError ? kExitFailure : kExitUsage;
    }
    args.insert(args.begin(), extra->begin(), extra->end());
  }
  std::reverse(args.begin(), args.end());  // CLI11 takes the vector reversed
  try {
    app.parse(args);
  } catch (const CLI::ParseError& e) {
    int code = app.exit(e);
    return code == 0 ? kExitOk : kExitUsage;
  }
  if (o.curve_secret_key_file.empty() && !(o.allow_keys.empty() && o.admin_keys.empty())) {
    std::fprintf(stderr, "robocsed: --allow-keys and --admin-keys need --curve-secret-key-file (CURVE)\n");
    return kExitUsage;
  }
  if (!o.curve_secret_key_file.empty() && o.allow_keys.empty()) {
    std::fprintf(stderr,
                 "robocsed: CURVE is on (--curve-secret-key-file) but there is no allowlist: give --allow-keys FILE "
                 "with the client public keys to admit\n");
    return kExitUsage;
  }
  for (size_t start = 0; !o.nats.empty() && start <= o.nats.size();) {
    const size_t comma = std::min(o.nats.find(',', start), o.nats.size());
    if (comma > start) fl.servers.push_back(o.nats.substr(start, comma - start));
    start = comma + 1;
  }
  // One bound for a request's batch and the store's.
  o.store.max_batch_triples = sv.limits.max_batch_triples;
  // The first pass steps with the online steps' settings and seed, and
  // validates nothing (the daemon has no validation file).
  tr.initial.sgd = tr.sgd;
  tr.initial.seed = tr.seed;
  tr.initial.eval_every = 0;
  try {
    return Run(o);
  } catch (const std::exception& e) {
    spdlog::critical("robocsed stopped: {}", e.what());
    return kExitFailure;
  }
}
