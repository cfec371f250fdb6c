// bench_stream_mrr: does a serving daemon learn as well as offline training?
//
// Starts a real robocsed (empty store in a temporary folder, loopback port,
// online training on), streams a dataset's train.txt through `observe` in
// batches, waits until the trainer has trained through the last
// acknowledged seq and settled (stats: caught_up, nothing left to serve, no
// step and no publish for a while), then measures the filtered MRR of the
// served model through `query` requests: for every test triple whose names
// the model knows, (h, r, ?) and (?, r, t) with k = every entity, ranked
// client-side after removing every other known true triple (train + valid +
// test), ties at the mean of the optimistic and pessimistic rank (DESIGN.md,
// Metrics). Then it trains offline with the same model settings on the same
// triples (TrainOffline, what `robocse train` runs) twice: all --epochs on
// train.txt (`robocse train --train`, the data the daemon saw), and with
// early stopping on valid.txt (`robocse train --train --valid`, which also
// picks its epoch on data the daemon never saw), and evaluates each with
// EvaluateRanking (what `robocse eval` runs) on the same test triples and
// filter. Prints the MRRs and the ratios streamed / offline. Finally it
// observes one triple naming a new entity and times until a newer snapshot
// answers a query naming it.
//
//   build/bin/bench_stream_mrr --repeats 5            (robocse-thor-u)
//   build/bin/bench_stream_mrr --data ../shared/data/wn18rr --batch 1000
//       --publish-every-seconds 10 --time-limit 540 --progress   (one line)
//
// --repeats N runs N daemons and offline pairs, seeds seed..seed+N-1, and
// prints the mean and the range of each ratio; --daemon-arg passes trainer
// flags through (--daemon-arg=--fresh-passes=10).
#include <fcntl.h>
#include <poll.h>
#include <signal.h>
#include <stdlib.h>
#include <sys/wait.h>
#include <unistd.h>

#include <CLI/CLI.hpp>
#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <memory>
#include <nlohmann/json.hpp>
#include <optional>
#include <string>
#include <thread>
#include <unordered_set>
#include <vector>

#include "bench_daemon.h"
#include "robocse/client.h"
#include "robocse/eval.h"
#include "robocse/online.h"
#include "robocse/protocol.h"
#include "robocse/train.h"
#include "robocse/triples.h"

#ifndef ROBOCSE_DATA_DIR
#define ROBOCSE_DATA_DIR "../shared/data"
#endif

namespace {

using namespace robocse;
using Clock = std::chrono::steady_clock;

double Since(Clock::time_point t) { return std::chrono::duration<double>(Clock::now() - t).count(); }

struct NameTriple {
  std::string h, r, t;
};

struct NameTripleHash {
  size_t operator()(const NameTriple& x) const noexcept {
    std::hash<std::string> s;
    return s(x.h) * 0x9E3779B97F4A7C15ull ^ s(x.r) * 0xff51afd7ed558ccdull ^ s(x.t);
  }
};
struct NameTripleEq {
  bool operator()(const NameTriple& a, const NameTriple& b) const {
    return a.h == b.h && a.r == b.r && a.t == b.t;
  }
};
using NameSet = std::unordered_set<NameTriple, NameTripleHash, NameTripleEq>;

Result<std::vector<NameTriple>> ReadNames(const std::string& path) {
  Vocabulary e, r;
  ROBOCSE_ASSIGN_OR_RETURN(TripleFile f, ReadTripleFile(path, &e, &r, UnknownNames::kAdd));
  std::vector<NameTriple> out;
  out.reserve(f.triples.size());
  for (const Triple& x : f.triples) out.push_back({std::string(e.Name(x.h)), std::string(r.Name(x.r)), std::string(e.Name(x.t))});
  return out;
}

// The `training` map of a stats reply, as JSON.
struct TrainingView {
  bool caught_up = false;
  uint64_t steps = 0, sgd_updates = 0, served_through = 0, trained_through = 0, lag = 0, errors = 0;
  uint64_t observations = 0, version = 0;
  std::string last_error;
};

Result<TrainingView> ReadTraining(Client& client) {
  ROBOCSE_ASSIGN_OR_RETURN(RawReply raw, client.Stats());
  ROBOCSE_ASSIGN_OR_RETURN(protocol::StatsReply stats, protocol::DecodeStatsReply(raw.bytes));
  TrainingView v;
  v.observations = stats.observations;
  v.version = stats.version.value_or(0);
  const bool has_training = stats.training.has_value();
  if (has_training) {
    const protocol::TrainingStats& t = *stats.training;
    v.caught_up = t.caught_up;
    v.steps = t.steps;
    v.sgd_updates = t.sgd_updates;
    v.served_through = t.served_through_seq;
    v.trained_through = t.trained_through_seq;
    v.lag = t.lag_observations;
    v.errors = t.errors;
    v.last_error = t.last_error;
  }
  if (!has_training) return Status::Internal("the daemon's stats have no training section: is --train off?");
  return v;
}

// Waits until the trainer served every observation up to `last_seq`,
// reports caught_up, and neither stepped nor published for `quiet_seconds`.
// With `progress`, prints the trainer's state to stderr every 10 s.
Result<TrainingView> WaitSettled(Client& client, Seq last_seq, double quiet_seconds, double timeout_seconds,
                                 bool progress) {
  const auto start = Clock::now();
  auto next_report = start + std::chrono::seconds(10);
  std::optional<Clock::time_point> quiet_since;
  TrainingView last;
  while (Since(start) < timeout_seconds) {
    ROBOCSE_ASSIGN_OR_RETURN(TrainingView v, ReadTraining(client));
    if (progress && Clock::now() >= next_report) {
      next_report += std::chrono::seconds(10);
      std::fprintf(stderr, "  %.0fs: trained through seq %llu, served through %llu of %llu, version %llu, %.1fM updates%s\n",
                   Since(start), static_cast<unsigned long long>(v.trained_through),
                   static_cast<unsigned long long>(v.served_through), static_cast<unsigned long long>(last_seq),
                   static_cast<unsigned long long>(v.version), v.sgd_updates / 1e6, v.caught_up ? ", caught up" : "");
    }
    if (v.errors > 0) return Status::Internal("the trainer reported an error: " + v.last_error);
    const bool done = v.caught_up && v.served_through >= last_seq && v.lag == 0;
    if (done && quiet_since && v.steps == last.steps && v.version == last.version) {
      if (Since(*quiet_since) >= quiet_seconds) return v;
    } else {
      quiet_since = done ? std::optional<Clock::time_point>(Clock::now()) : std::nullopt;
    }
    last = v;
    std::this_thread::sleep_for(std::chrono::milliseconds(50));
  }
  return Status::Unavailable("the trainer did not settle within " + std::to_string(timeout_seconds) +
                             " s (served through seq " + std::to_string(last.served_through) + " of " +
                             std::to_string(last_seq) + ", caught_up " + (last.caught_up ? "true" : "false") +
                             ")");
}

// The filtered rank (DESIGN.md, Metrics) of `answer` in a reply holding
// every candidate; `is_known(name)` says whether the completed triple is a
// known true triple. -1 when the answer is not in the reply.
template <typename Known>
double FilteredRankOf(const protocol::QueryReply& reply, const std::string& answer, const Known& is_known) {
  const protocol::Completion* a = nullptr;
  for (const auto& c : reply.results) {
    if (c.name == answer) a = &c;
  }
  if (!a) return -1;
  uint64_t greater = 0, equal = 0;
  for (const auto& c : reply.results) {
    if (&c == a || is_known(c.name)) continue;
    if (c.score > a->score) ++greater;
    if (c.score == a->score) ++equal;
  }
  return 1.0 + static_cast<double>(greater) + static_cast<double>(equal) / 2.0;
}

struct StreamedMetrics {
  RankMetrics overall, head, tail;
  size_t skipped = 0;  // test triples with a name the model does not know
  uint64_t version = 0;
  double seconds = 0;
};

// Filtered head and tail ranks of `test` through query requests against
// snapshot `version`, filtered by `known`.
Result<StreamedMetrics> StreamedRanking(Client& client, uint64_t version, uint32_t k,
                                        const std::vector<NameTriple>& test, const NameSet& known,
                                        const std::unordered_set<std::string>& entities,
                                        const std::unordered_set<std::string>& relations) {
  const auto start = Clock::now();
  StreamedMetrics m;
  m.version = version;
  for (const auto& x : test) {
    if (!entities.count(x.h) || !entities.count(x.t) || !relations.count(x.r)) {
      ++m.skipped;
      continue;
    }
    for (const bool tail : {true, false}) {
      protocol::QueryRequest q;
      q.k = k;
      q.version = version;
      if (tail) {
        q.h = x.h, q.r = x.r, q.missing = protocol::Slot::kTail;
      } else {
        q.r = x.r, q.t = x.t, q.missing = protocol::Slot::kHead;
      }
      ROBOCSE_ASSIGN_OR_RETURN(protocol::QueryReply reply, client.Query(q));
      const double rank =
          tail ? FilteredRankOf(reply, x.t, [&](const std::string& e) { return known.count({x.h, x.r, e}) > 0; })
               : FilteredRankOf(reply, x.h, [&](const std::string& e) { return known.count({e, x.r, x.t}) > 0; });
      if (rank < 0) return Status::Internal("the answer " + (tail ? x.t : x.h) + " is missing from a reply");
      (tail ? m.tail : m.head).AddRank(rank);
      m.overall.AddRank(rank);
    }
  }
  m.seconds = Since(start);
  return m;
}

struct Args {
  std::string data, daemon, work_dir;
  std::vector<std::string> daemon_args;
  uint32_t batch = 100;
  uint32_t dim = 200;
  uint32_t epochs = 100;
  float learning_rate = 0.1f, l2 = 1e-3f;
  uint32_t negatives = 9;
  uint64_t seed = 1;
  uint32_t repeats = 1;
  double cpu_share = OnlineTrainerOptions{}.cpu_share;  // the daemon's default
  double publish_every_seconds = 0.1;
  double time_limit = 600;
  double offline_time_limit = 0;
  bool offline_full = true;   // all --epochs on train.txt, as `robocse train --train`
  bool offline_early = true;  // early stopping on valid.txt, as `robocse train --train --valid`
  uint32_t threads = 1;
  bool new_entity = true;
  bool json = false;
  bool progress = false;
  size_t test_max = 0;
  size_t valid_max = 0;
  bool paced = false;
};

// One offline baseline.
struct OfflineResult {
  bool ran = false;
  double mrr = 0, head = 0, tail = 0, seconds = 0, ratio = 0;  // ratio: streamed / this
  uint64_t updates = 0;
  uint32_t epochs = 0, best_epoch = 0;
};

struct RunResult {
  uint64_t seed = 0;
  double streamed_mrr = 0, streamed_head = 0, streamed_tail = 0;
  double ingest_seconds = 0, settle_seconds = 0, query_seconds = 0;
  uint64_t online_updates = 0, version = 0;
  OfflineResult full, early;
  size_t test_ranked = 0, test_skipped = 0;
  bool new_entity_ok = false;
  double new_entity_seconds = 0;
};

int Fail(const std::string& what) {
  std::fprintf(stderr, "bench_stream_mrr: %s\n", what.c_str());
  return 1;
}

Result<RunResult> RunOnce(const Args& a, uint64_t seed, const std::vector<NameTriple>& train,
                          const std::vector<NameTriple>& valid, const std::vector<NameTriple>& test_all,
                          const std::vector<NameTriple>& test) {
  RunResult out;
  out.seed = seed;
  std::string tmpl = (std::filesystem::path(a.work_dir) / "robocse-stream-XXXXXX").string();
  if (!mkdtemp(tmpl.data())) return Status::IOError("cannot make a temporary folder in " + a.work_dir);
  const std::string dir = tmpl;
  struct Cleanup {
    std::string dir;
    ~Cleanup() {
      std::error_code ec;
      std::filesystem::remove_all(dir, ec);
    }
  } cleanup{dir};

  // Names, the model's vocabulary (train only) and the filter.
  Vocabulary ev, rv;
  for (const auto& x : train) ev.Add(x.h), rv.Add(x.r), ev.Add(x.t);
  const std::vector<std::string> entity_names = ev.names(), relation_names = rv.names();
  std::unordered_set<std::string> entities(entity_names.begin(), entity_names.end());
  std::unordered_set<std::string> relations(relation_names.begin(), relation_names.end());
  NameSet known;
  for (const auto* split : {&train, &valid, &test_all}) {
    for (const auto& x : *split) known.insert(x);
  }

  // ---- Streaming through a real daemon ----
  {
    std::vector<std::string> args = {"--db", dir + "/db", "--bind", "tcp://127.0.0.1:*", "--log-level", "warn",
                                     "--dim", std::to_string(a.dim), "--epochs", std::to_string(a.epochs),
                                     "--learning-rate", std::to_string(a.learning_rate), "--l2",
                                     std::to_string(a.l2), "--negatives", std::to_string(a.negatives), "--seed",
                                     std::to_string(seed), "--cpu-share", std::to_string(a.cpu_share),
                                     "--publish-every-seconds", std::to_string(a.publish_every_seconds),
                                     "--max-k", std::to_string(std::max<size_t>(ev.size() + 1, 1000)),
                                     "--max-batch", std::to_string(std::max<uint32_t>(a.batch, 10000))};
    args.insert(args.end(), a.daemon_args.begin(), a.daemon_args.end());
    const std::string log = dir + "/robocsed.log";
    bench::DaemonProcess daemon;
    ROBOCSE_RETURN_IF_ERROR(daemon.Start(a.daemon, args, log));
    Result<std::string> listening = daemon.WaitListening(30);
    if (!listening.ok()) return listening.status().WithContext("robocsed did not start; see its log " + log);
    const std::string endpoint = *listening;
    ClientOptions co;
    co.endpoint = endpoint;
    co.timeout_ms = 60000;
    co.source = "bench-stream";
    ROBOCSE_ASSIGN_OR_RETURN(std::unique_ptr<Client> client, Client::Create(co));

    const auto ingest = Clock::now();
    Seq last = 0;
    for (size_t i = 0; i < train.size(); i += a.batch) {
      protocol::ObserveRequest b;
      for (size_t j = i; j < std::min(train.size(), i + a.batch); ++j) {
        b.triples.push_back({train[j].h, train[j].r, train[j].t});
      }
      b.batch_id = std::to_string(i);
      ROBOCSE_ASSIGN_OR_RETURN(protocol::ObserveReply r, client->Observe(std::move(b)));
      last = r.seq;
      // Paced: the next batch comes once this one had its first pass.
      while (a.paced) {
        ROBOCSE_ASSIGN_OR_RETURN(TrainingView v, ReadTraining(*client));
        if (v.trained_through >= last) break;
        if (Since(ingest) > a.time_limit) return Status::Unavailable("the trainer fell behind the paced stream");
        std::this_thread::sleep_for(std::chrono::milliseconds(2));
      }
    }
    out.ingest_seconds = Since(ingest);
    const auto settle = Clock::now();
    ROBOCSE_ASSIGN_OR_RETURN(TrainingView tv,
                             WaitSettled(*client, last, std::max(0.5, 3 * a.publish_every_seconds), a.time_limit, a.progress));
    out.settle_seconds = Since(settle);
    out.online_updates = tv.sgd_updates;
    out.version = tv.version;
    ROBOCSE_ASSIGN_OR_RETURN(
        StreamedMetrics sm,
        StreamedRanking(*client, tv.version, static_cast<uint32_t>(ev.size()), test, known, entities, relations));
    out.streamed_mrr = sm.overall.mrr();
    out.streamed_head = sm.head.mrr();
    out.streamed_tail = sm.tail.mrr();
    out.query_seconds = sm.seconds;
    out.test_ranked = test.size() - sm.skipped;
    out.test_skipped = sm.skipped;

    if (a.new_entity) {
      // A brand-new entity observed once is in the next snapshot and answerable.
      const std::string fresh = "stream-bench-new-entity-" + std::to_string(seed);
      const NameTriple& like = train.front();
      protocol::ObserveRequest b;
      b.triples.push_back({fresh, like.r, like.t});
      const auto t0 = Clock::now();
      ROBOCSE_ASSIGN_OR_RETURN(protocol::ObserveReply r, client->Observe(std::move(b)));
      while (Since(t0) < 30) {
        protocol::QueryRequest q;
        q.h = fresh, q.r = like.r, q.k = 10;
        Result<protocol::QueryReply> reply = client->Query(q);
        if (reply.ok() && reply->version > tv.version && !reply->results.empty()) {
          out.new_entity_ok = true;
          break;
        }
        if (!reply.ok() && reply.status().code() != StatusCode::kUnknownEntity) return reply.status();
        std::this_thread::sleep_for(std::chrono::milliseconds(10));
      }
      out.new_entity_seconds = Since(t0);
      (void)r;
    }
  }

  // ---- Offline, same model settings, same triples ----
  {
    std::vector<Triple> ids, vids, tids, all_tids;
    Vocabulary e = ev, r = rv;
    for (const auto& x : train) ids.push_back({*e.Find(x.h), *r.Find(x.r), *e.Find(x.t)});
    auto map = [&](const std::vector<NameTriple>& xs, std::vector<Triple>* to) {
      for (const auto& x : xs) {
        auto h = e.Find(x.h), rr = r.Find(x.r), t = e.Find(x.t);
        if (h && rr && t) to->push_back({*h, *rr, *t});
      }
    };
    map(valid, &vids);
    map(test, &tids);
    map(test_all, &all_tids);
    KnownTriples all;  // the test filter: train + valid + test
    all.Add(ids);
    all.Add(vids);
    all.Add(all_tids);
    KnownTriples valid_known;  // early stopping's filter, as robocse train's: train + valid
    valid_known.Add(ids);
    valid_known.Add(vids);
    auto run = [&](bool early, OfflineResult* res) -> Status {
      TrainOptions o;
      o.model.dim = a.dim;
      o.epochs = a.epochs;
      o.sgd.learning_rate = a.learning_rate;
      o.sgd.l2 = a.l2;
      o.sgd.negatives = a.negatives;
      o.seed = seed;
      o.threads = a.threads;
      o.time_limit_seconds = a.offline_time_limit;
      o.valid_max = a.valid_max;
      if (!early) o.eval_every = 0;
      const std::vector<Triple> none;
      if (a.progress) std::fprintf(stderr, "  offline, %s:\n", early ? "early stopping on valid" : "all epochs");
      ROBOCSE_ASSIGN_OR_RETURN(TrainResult tr, TrainOffline(ids, early ? vids : none, early ? &valid_known : nullptr,
                                                            e.size(), r.size(), o,
                                                            a.progress ? StderrProgress() : ProgressFn{}));
      RankingOptions ro;
      ro.relations = false;
      ro.threads = a.threads;
      const RankingReport rep = EvaluateRanking(tr.model, tids, all, ro);
      res->ran = true;
      res->mrr = rep.overall.mrr();
      res->head = rep.head.mrr();
      res->tail = rep.tail.mrr();
      res->seconds = tr.seconds;
      res->updates = tr.training_steps;
      res->epochs = tr.epochs_run;
      res->best_epoch = tr.best_epoch;
      res->ratio = res->mrr > 0 ? out.streamed_mrr / res->mrr : 0;
      return Status::OK();
    };
    if (a.offline_full) ROBOCSE_RETURN_IF_ERROR(run(false, &out.full));
    if (a.offline_early) ROBOCSE_RETURN_IF_ERROR(run(true, &out.early));
  }
  return out;
}

}  // namespace

int main(int argc, char** argv) {
  Args a;
  CLI::App app{"bench_stream_mrr: filtered MRR of a daemon fed by observe, against offline training"};
  a.data = std::string(ROBOCSE_DATA_DIR) + "/robocse-thor-u";
  app.add_option("--data", a.data, "Dataset folder with train.txt, valid.txt, test.txt")->capture_default_str();
  app.add_option("--daemon", a.daemon, "The robocsed binary (default: next to this program)");
  app.add_option("--daemon-arg", a.daemon_args,
                 "One more robocsed flag, e.g. --daemon-arg=--fresh-passes=10 (repeatable); they follow "
                 "(and so override) the bench's own flags");
  app.add_option("--work-dir", a.work_dir, "Where the temporary store goes (default: the temp folder)");
  app.add_option("--batch", a.batch, "Triples per observe request")->capture_default_str()->check(CLI::Range(1, 1000000));
  app.add_option("--dim", a.dim, "Embedding dimension (daemon and offline)")->capture_default_str();
  app.add_option("--epochs", a.epochs, "Offline epochs (also the daemon's --epochs)")->capture_default_str();
  app.add_option("--lr", a.learning_rate, "AdaGrad learning rate (both)")->capture_default_str();
  app.add_option("--l2", a.l2, "L2 weight (both)")->capture_default_str();
  app.add_option("--negatives", a.negatives, "Negatives per positive (both)")->capture_default_str();
  app.add_option("--seed", a.seed, "Seed of the first run (both)")->capture_default_str();
  app.add_option("--repeats", a.repeats, "Runs, with seeds seed, seed+1, ...")->capture_default_str()->check(CLI::Range(1, 100));
  app.add_option("--cpu-share", a.cpu_share, "The daemon's --cpu-share")->capture_default_str();
  app.add_option("--publish-every-seconds", a.publish_every_seconds, "The daemon's --publish-every-seconds")
      ->capture_default_str();
  app.add_option("--time-limit", a.time_limit, "Seconds to wait for the trainer to settle")->capture_default_str();
  app.add_option("--offline-time-limit", a.offline_time_limit, "Seconds offline training may take (0: none)")
      ->capture_default_str();
  app.add_flag("!--no-offline-full", a.offline_full,
               "Skip the offline baseline that runs all --epochs on train.txt (`robocse train --train`)");
  app.add_flag("!--no-offline-valid", a.offline_early,
               "Skip the offline baseline that stops early on valid.txt (`robocse train --train --valid`)");
  app.add_option("--threads", a.threads, "Offline training and ranking threads")->capture_default_str();
  app.add_flag("!--no-new-entity", a.new_entity, "Skip the new-entity check");
  app.add_flag("--json", a.json, "Print one JSON object");
  app.add_option("--test-max", a.test_max, "Rank only the first this many test triples, both ways (0: all)")
      ->capture_default_str();
  app.add_option("--valid-max", a.valid_max, "Offline early stopping: validation triples used (0: all)")
      ->capture_default_str();
  app.add_flag("--paced", a.paced, "Send the next batch only once the trainer has had a first pass of the last");
  app.add_flag("--progress", a.progress, "Print the trainer's progress to stderr every 10 s");
  CLI11_PARSE(app, argc, argv);

  if (a.daemon.empty()) {
    std::error_code ec;
    auto self = std::filesystem::read_symlink("/proc/self/exe", ec);
    a.daemon = ((ec ? std::filesystem::path(argv[0]) : self).parent_path() / "robocsed").string();
  }
  if (access(a.daemon.c_str(), X_OK) != 0) return Fail("no robocsed at " + a.daemon + " (give --daemon)");
  if (a.work_dir.empty()) a.work_dir = std::filesystem::temp_directory_path().string();

  auto train = ReadNames(a.data + "/train.txt");
  if (!train.ok()) return Fail(train.status().ToString());
  auto valid = ReadNames(a.data + "/valid.txt");
  if (!valid.ok()) return Fail(valid.status().ToString());
  auto test = ReadNames(a.data + "/test.txt");
  if (!test.ok()) return Fail(test.status().ToString());
  // The filter holds every test triple; only the ranked ones are cut.
  const std::vector<NameTriple> test_all = *test;
  if (a.test_max > 0 && test->size() > a.test_max) test->resize(a.test_max);

  std::vector<RunResult> runs;
  nlohmann::json j;
  j["data"] = a.data;
  j["train"] = train->size();
  j["batch"] = a.batch;
  j["dim"] = a.dim;
  j["epochs"] = a.epochs;
  j["daemon_args"] = a.daemon_args;
  j["cpu_share"] = a.cpu_share;
  j["paced"] = a.paced;
  j["publish_every_seconds"] = a.publish_every_seconds;
  j["runs"] = nlohmann::json::array();
  auto offline_json = [](const OfflineResult& x) {
    return nlohmann::json{{"mrr", x.mrr},       {"head_mrr", x.head},     {"tail_mrr", x.tail},
                          {"ratio", x.ratio},   {"updates", x.updates},   {"epochs_run", x.epochs},
                          {"best_epoch", x.best_epoch}, {"seconds", x.seconds}};
  };
  auto offline_text = [](const char* what, const OfflineResult& x) {
    if (!x.ran) return std::string();
    char buf[320];
    std::snprintf(buf, sizeof buf,
                  " | offline %s MRR %.4f (head %.4f tail %.4f; %.2fM updates, %u epochs%s, %.1fs), ratio %.3f", what,
                  x.mrr, x.head, x.tail, x.updates / 1e6, x.epochs,
                  x.best_epoch && x.best_epoch != x.epochs ? (", best " + std::to_string(x.best_epoch)).c_str() : "",
                  x.seconds, x.ratio);
    return std::string(buf);
  };
  for (uint32_t i = 0; i < a.repeats; ++i) {
    auto r = RunOnce(a, a.seed + i, *train, *valid, test_all, *test);
    if (!r.ok()) return Fail(r.status().ToString());
    runs.push_back(*r);
    const RunResult& x = *r;
    if (!a.json) {
      std::printf(
          "seed %llu: streamed MRR %.4f (head %.4f tail %.4f; version %llu, %.2fM updates, ingest %.1fs, settle "
          "%.1fs; %zu test triples by query in %.1fs, %zu skipped)%s%s | new entity %s in %.2fs\n",
          static_cast<unsigned long long>(x.seed), x.streamed_mrr, x.streamed_head, x.streamed_tail,
          static_cast<unsigned long long>(x.version), x.online_updates / 1e6, x.ingest_seconds, x.settle_seconds,
          x.test_ranked, x.query_seconds, x.test_skipped, offline_text("all epochs", x.full).c_str(),
          offline_text("early-stopped", x.early).c_str(),
          a.new_entity ? (x.new_entity_ok ? "answerable" : "NOT answerable") : "not checked", x.new_entity_seconds);
      std::fflush(stdout);
    }
    nlohmann::json run = {{"seed", x.seed},
                          {"streamed_mrr", x.streamed_mrr},
                          {"streamed_head_mrr", x.streamed_head},
                          {"streamed_tail_mrr", x.streamed_tail},
                          {"online_updates", x.online_updates},
                          {"ingest_seconds", x.ingest_seconds},
                          {"settle_seconds", x.settle_seconds},
                          {"query_seconds", x.query_seconds},
                          {"version", x.version},
                          {"test_ranked", x.test_ranked},
                          {"test_skipped", x.test_skipped}};
    if (a.new_entity) run["new_entity_answerable"] = x.new_entity_ok;
    if (x.full.ran) run["offline_all_epochs"] = offline_json(x.full);
    if (x.early.ran) run["offline_early_stopped"] = offline_json(x.early);
    j["runs"].push_back(run);
  }
  auto summary = [&](const char* key, OfflineResult RunResult::*which) {
    double sum = 0, lo = 1e9, hi = -1e9;
    for (const auto& x : runs) {
      const double q = (x.*which).ratio;
      sum += q, lo = std::min(lo, q), hi = std::max(hi, q);
    }
    const double mean = sum / static_cast<double>(runs.size());
    j[std::string("ratio_") + key] = {{"mean", mean}, {"min", lo}, {"max", hi}};
    if (!a.json && runs.size() > 1) {
      std::printf("ratio streamed / offline %s over %zu runs: mean %.3f, min %.3f, max %.3f\n", key, runs.size(), mean,
                  lo, hi);
    }
  };
  if (a.offline_full) summary("all_epochs", &RunResult::full);
  if (a.offline_early) summary("early_stopped", &RunResult::early);
  if (a.json) std::printf("%s\n", j.dump(2).c_str());
  return 0;
}
