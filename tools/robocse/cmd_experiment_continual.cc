// `robocse experiment continual`: the continual-learning protocol of Daruna
// et al., "Continual Learning of Knowledge Graph Embeddings" (RA-L 2021),
// driven through the daemon's own path: a real Store in a temporary folder,
// observations going in through Store::Observe, an OnlineTrainer consuming
// them and publishing snapshots that are persisted in the store.
//
// The training triples arrive in S sessions: disjoint random fifths for
// S = 5 (--split random), or disjoint groups of relations (--split
// relation: every relation's triples arrive in one session, the groups
// balanced by triple count), where later sessions teach other relations
// over the same entities, so a method that forgets loses the earlier
// relations. After each session every method is evaluated (filtered MRR and
// Hits@10, head and tail queries, filtered by train + valid + test) on the
// test triples of every session so far. The test triples of session j are
// the j-th of S disjoint random parts of test.txt (--split relation: the
// test triples of session j's relations), keeping those whose
// entities and relation all occur in the training triples of sessions
// 1..j. Methods:
//   replay    one store and one trainer for all sessions, replay on;
//   finetune  the same with replay_ratio 0 (the lower bound: it forgets);
//   retrain   after each session a fresh store holding sessions 1..j and a
//             fresh trainer, whose full initial pass trains from scratch
//             (the upper bound).
// Reported: the accuracy matrices a[i][j] (after session i, on the test of
// session j), ACC = mean_j a[S][j], BWT = mean_{j<S} (a[S][j] - a[j][j]),
// and the SGD updates and seconds each method used.
#include <algorithm>
#include <array>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <memory>
#include <nlohmann/json.hpp>
#include <numeric>
#include <random>
#include <string>
#include <vector>

#include "continual_run.h"
#include "robocse/command.h"
#include "robocse/experiment.h"
#include "robocse/eval.h"
#include "robocse/online.h"
#include "robocse/snapshot.h"
#include "robocse/store.h"
#include "robocse/train.h"
#include "robocse/triples.h"

namespace {

using namespace robocse;
using json = nlohmann::json;
using cli::Publisher;
using cli::Seconds;
using cli::TempStore;
using cli::TrainSecondsOf;
using cli::UpdatesOf;
using Clock = std::chrono::steady_clock;

struct ContinualArgs {
  std::string data, out;
  uint32_t sessions = 5;
  std::string split = "random";  // or "relation"
  bool json_out = false;
  std::string methods = "replay,finetune,retrain";
  std::string weighting = "observation";
  std::string mode;          // empty: the trainer's default loss
  bool no_reciprocal = false;
  size_t observe_batch = 1000;
  uint32_t eval_threads = 1;
  bool keep_stores = false;
  uint32_t finetune_passes = 0;
  uint32_t repeats = 1;
  OnlineTrainerOptions trainer;
};

int Fail(const Status& s) {
  std::fprintf(stderr, "robocse experiment continual: %s\n", s.ToString().c_str());
  return cli::kExitFailure;
}

// The dataset in the tool's own (global) ids, with names for Observe.
struct Dataset {
  Vocabulary entities, relations;
  std::vector<Triple> train, valid, test;
};

struct SessionResult {
  std::vector<double> mrr, hits10;  // on the test of sessions 1..i
  uint64_t updates = 0;             // SGD updates spent in this session
  double train_seconds = 0;         // inside SGD (initial pass + steps)
  double wall_seconds = 0;          // observe + train + publish
  uint64_t entities = 0;
};

struct MethodResult {
  std::string name;
  std::vector<SessionResult> sessions;
};

// Evaluates `snap` on each test set, mapping the tool's ids to the
// snapshot's by name.
void Evaluate(const Snapshot& snap, const Dataset& ds, const std::vector<std::vector<Triple>>& tests,
              size_t upto, uint32_t threads, SessionResult* out) {
  const TripleMapper map(ds.entities, ds.relations, snap.entities(), snap.relations());
  KnownTriples known;
  for (const auto* set : {&ds.train, &ds.valid, &ds.test}) {
    for (const Triple& x : *set) {
      if (auto y = map.Map(x)) known.Add(*y);
    }
  }
  RankingOptions ro;
  ro.relations = false;
  ro.threads = threads;
  for (size_t j = 0; j < upto; ++j) {
    std::vector<Triple> mapped;
    for (const Triple& x : tests[j]) {
      if (auto y = map.Map(x)) mapped.push_back(*y);
    }
    RankingReport r = EvaluateRanking(snap.model(), mapped, known, ro);
    out->mrr.push_back(r.overall.mrr());
    out->hits10.push_back(r.overall.hits_at10());
  }
}

// The training triples of session `session` (1-based): order[begin..end).
std::vector<Triple> SessionTriples(const Dataset& ds, const std::vector<uint32_t>& order, size_t begin,
                                   size_t end) {
  std::vector<Triple> xs;
  xs.reserve(end - begin);
  for (size_t j = begin; j < end; ++j) xs.push_back(ds.train[order[j]]);
  return xs;
}

Status ObserveSession(Store* store, const Dataset& ds, const std::vector<uint32_t>& order, size_t begin,
                      size_t end, size_t batch_size, uint32_t session) {
  return cli::ObserveTriples(store, ds.entities, ds.relations, SessionTriples(ds, order, begin, end), batch_size,
                        "s" + std::to_string(session));
}

json Matrix(const MethodResult& m, bool hits) {
  json rows = json::array();
  for (const auto& s : m.sessions) rows.push_back(hits ? s.hits10 : s.mrr);
  return rows;
}

// ACC and BWT of an accuracy matrix given row by row (row i has i+1 entries).
std::pair<double, double> AccBwt(const std::vector<std::vector<double>>& a) {
  const size_t n = a.size();
  if (n == 0) return {0, 0};
  const auto& last = a.back();
  double acc = std::accumulate(last.begin(), last.end(), 0.0) / static_cast<double>(last.size());
  double bwt = 0;
  for (size_t j = 0; j + 1 < n; ++j) bwt += last[j] - a[j][j];
  if (n > 1) bwt /= static_cast<double>(n - 1);
  return {acc, bwt};
}

Status RunRepeat(const ContinualArgs& a, const Dataset& ds, uint64_t seed, json* out);
void PrintRepeat(const json& j);

int RunContinual(ContinualArgs& a) {
  if (a.repeats < 1) return Fail(Status::InvalidArgument("repeats must be >= 1"));
  if (a.sessions < 1 || a.sessions > 100) return Fail(Status::InvalidArgument("sessions must be in [1, 100]"));
  if (a.split != "random" && a.split != "relation") {
    return Fail(Status::InvalidArgument("--split must be random or relation, not '" + a.split + "'"));
  }
  auto w = ParseReplayWeighting(a.weighting);
  if (!w.ok()) return Fail(w.status());
  a.trainer.replay_weighting = *w;
  if (!a.mode.empty()) {
    auto mode = ParseTrainMode(a.mode);
    if (!mode.ok()) return Fail(mode.status());
    a.trainer.sgd.mode = a.trainer.initial.sgd.mode = *mode;
  }
  if (a.no_reciprocal) a.trainer.initial.model.reciprocal = false;
  // The experiment drives the trainer synchronously: no cadence publishes
  // mid-session (one publish when a session is caught up).
  a.trainer.publish_every_seconds = 0;
  a.trainer.publish_every_steps = 0;
  a.trainer.catch_up_lag_seconds = 0;
  if (Status s = ValidateOnlineTrainerOptions(a.trainer); !s.ok()) return Fail(s);

  Dataset ds;
  auto train = ReadTripleFile(a.data + "/train.txt", &ds.entities, &ds.relations, UnknownNames::kAdd);
  if (!train.ok()) return Fail(train.status());
  ds.train = std::move(train->triples);
  for (auto [name, dst] : {std::pair{"valid.txt", &ds.valid}, std::pair{"test.txt", &ds.test}}) {
    auto f = ReadTripleFile(a.data + "/" + name, &ds.entities, &ds.relations, UnknownNames::kAdd);
    if (!f.ok()) return Fail(f.status());
    *dst = std::move(f->triples);
  }
  json all;
  all["experiment"] = "continual";
  all["data"] = a.data;
  all["sessions"] = a.sessions;
  all["repeats"] = json::array();
  for (uint32_t k = 0; k < a.repeats; ++k) {
    json j;
    if (Status s = RunRepeat(a, ds, a.trainer.seed + k, &j); !s.ok()) return Fail(s);
    all["repeats"].push_back(std::move(j));
  }
  // Mean and standard deviation over the repeats.
  json summary = json::object();
  for (auto& [name, m0] : all["repeats"][0]["methods"].items()) {
    (void)m0;
    json sm = json::object();
    for (const char* key : {"acc_mrr", "bwt_mrr", "acc_hits10", "bwt_hits10", "updates",
                            "train_seconds", "acc_mrr_vs_retrain", "updates_vs_retrain"}) {
      std::vector<double> v;
      for (const auto& r : all["repeats"]) {
        if (r["methods"][name].contains(key)) v.push_back(r["methods"][name][key].get<double>());
      }
      if (v.empty()) continue;
      const double mean = std::accumulate(v.begin(), v.end(), 0.0) / static_cast<double>(v.size());
      double var = 0;
      for (double x : v) var += (x - mean) * (x - mean);
      const double sd = v.size() > 1 ? std::sqrt(var / static_cast<double>(v.size() - 1)) : 0.0;
      sm[key] = {{"mean", mean}, {"sd", sd}, {"values", v}};
    }
    summary[name] = sm;
  }
  all["summary"] = summary;
  std::error_code ec;
  std::filesystem::create_directories(a.out, ec);
  const std::string path = a.out + "/continual.json";
  {
    std::ofstream f(path);
    f << all.dump(2) << "\n";
    if (!f) return Fail(Status::IOError("cannot write " + path));
  }
  if (a.json_out) {
    std::printf("%s\n", all.dump(2).c_str());
    return cli::kExitOk;
  }
  for (const auto& j : all["repeats"]) PrintRepeat(j);
  std::printf("\nover %u repeat(s) (seeds %llu..%llu): mean (sd)\n", a.repeats,
              static_cast<unsigned long long>(a.trainer.seed),
              static_cast<unsigned long long>(a.trainer.seed + a.repeats - 1));
  for (auto& [name, sm] : summary.items()) {
    auto f = [&sm = sm](const char* key) {
      return sm.contains(key) ? std::pair{sm[key]["mean"].get<double>(), sm[key]["sd"].get<double>()}
                              : std::pair{0.0, 0.0};
    };
    std::printf("  %-8s ACC(MRR) %.4f (%.4f)  BWT(MRR) %+.4f (%.4f)  ACC(H@10) %.4f  BWT(H@10) %+.4f"
                "  updates %.2fM  ACC/retrain %.3f  updates/retrain %.3f\n",
                name.c_str(), f("acc_mrr").first, f("acc_mrr").second, f("bwt_mrr").first,
                f("bwt_mrr").second, f("acc_hits10").first, f("bwt_hits10").first,
                f("updates").first / 1e6, f("acc_mrr_vs_retrain").first,
                f("updates_vs_retrain").first);
  }
  std::printf("\nwrote %s\n", path.c_str());
  return cli::kExitOk;
}

// One run of the protocol with `seed` (session split, test split, trainers).
Status RunRepeat(const ContinualArgs& a, const Dataset& ds, uint64_t seed, json* out) {
  const uint32_t S = a.sessions;
  std::mt19937_64 rng(seed * 7919 + 1);
  std::vector<uint32_t> order(ds.train.size());
  std::iota(order.begin(), order.end(), 0u);
  std::shuffle(order.begin(), order.end(), rng);
  std::vector<size_t> bounds(S + 1);
  for (uint32_t i = 0; i <= S; ++i) bounds[i] = order.size() * i / S;
  std::vector<uint32_t> test_order(ds.test.size());
  std::iota(test_order.begin(), test_order.end(), 0u);
  std::shuffle(test_order.begin(), test_order.end(), rng);
  std::vector<size_t> test_bounds(S + 1);
  for (uint32_t i = 0; i <= S; ++i) test_bounds[i] = test_order.size() * i / S;
  if (a.split == "relation") {
    if (ds.relations.size() < S) {
      return Status::InvalidArgument("--split relation needs at least as many relations as sessions (" +
                                     std::to_string(ds.relations.size()) + " < " + std::to_string(S) + ")");
    }
    // Relations in random order, each to the session with the fewest
    // training triples so far (largest first), then the triples grouped by
    // their relation's session.
    std::vector<size_t> per_relation(ds.relations.size(), 0);
    for (const Triple& x : ds.train) ++per_relation[x.r];
    std::vector<uint32_t> rels(ds.relations.size());
    std::iota(rels.begin(), rels.end(), 0u);
    std::shuffle(rels.begin(), rels.end(), rng);
    std::stable_sort(rels.begin(), rels.end(),
                     [&](uint32_t x, uint32_t y) { return per_relation[x] > per_relation[y]; });
    std::vector<uint32_t> session_of(ds.relations.size(), 0);
    std::vector<size_t> load(S, 0);
    for (uint32_t r : rels) {
      const uint32_t s = static_cast<uint32_t>(std::min_element(load.begin(), load.end()) - load.begin());
      session_of[r] = s;
      load[s] += per_relation[r];
    }
    auto by_session = [&](const std::vector<Triple>& xs, std::vector<uint32_t>* ord, std::vector<size_t>* b) {
      std::stable_sort(ord->begin(), ord->end(),
                       [&](uint32_t x, uint32_t y) { return session_of[xs[x].r] < session_of[xs[y].r]; });
      std::fill(b->begin(), b->end(), 0);
      for (uint32_t k : *ord) ++(*b)[session_of[xs[k].r] + 1];
      for (uint32_t i = 0; i < S; ++i) (*b)[i + 1] += (*b)[i];
    };
    by_session(ds.train, &order, &bounds);
    by_session(ds.test, &test_order, &test_bounds);
  }

  // Test triples per session.
  std::vector<uint8_t> seen_e(ds.entities.size(), 0), seen_r(ds.relations.size(), 0);
  std::vector<std::vector<Triple>> tests(S);
  std::vector<size_t> test_dropped(S, 0);
  for (uint32_t i = 0; i < S; ++i) {
    for (size_t j = bounds[i]; j < bounds[i + 1]; ++j) {
      const Triple& x = ds.train[order[j]];
      seen_e[x.h] = seen_e[x.t] = seen_r[x.r] = 1;
    }
    const size_t tb = test_bounds[i], te = test_bounds[i + 1];
    for (size_t j = tb; j < te; ++j) {
      const Triple& x = ds.test[test_order[j]];
      if (seen_e[x.h] && seen_e[x.t] && seen_r[x.r]) {
        tests[i].push_back(x);
      } else {
        ++test_dropped[i];
      }
    }
  }
  if (!a.json_out) {
    std::fprintf(stderr, "continual (seed %llu):", static_cast<unsigned long long>(seed));
    std::fprintf(stderr, " %zu train triples in %u sessions; test per session:", ds.train.size(), S);
    for (uint32_t i = 0; i < S; ++i) std::fprintf(stderr, " %zu (-%zu)", tests[i].size(), test_dropped[i]);
    std::fprintf(stderr, "\n");
  }

  const std::vector<std::string> methods = cli::SplitComma(a.methods);
  std::vector<MethodResult> results;
  for (const std::string& method : methods) {
    if (method != "replay" && method != "finetune" && method != "retrain") {
      return Status::InvalidArgument("unknown method '" + method + "'");
    }
    MethodResult mr;
    mr.name = method;
    OnlineTrainerOptions o = a.trainer;
    o.seed = seed;
    o.initial.seed = seed;
    if (method == "finetune") {
      // Equal compute by default: the passes replay spends on fresh and
      // replayed positives all go to the fresh ones.
      o.fresh_passes = cli::FinetunePasses(o, a.finetune_passes);
      o.replay_ratio = 0;
    }
    std::unique_ptr<TempStore> ts;
    Publisher pub;
    std::unique_ptr<OnlineTrainer> trainer;
    uint64_t prev_updates = 0;
    double prev_seconds = 0;
    for (uint32_t i = 0; i < S; ++i) {
      const auto t0 = Clock::now();
      if (method == "retrain" || i == 0) {
        trainer.reset();
        ts.reset();
        auto made = cli::MakeTempStore("continual", a.keep_stores);
        if (!made.ok()) return made.status();
        ts = std::move(*made);
        pub = Publisher{};
        pub.store = ts->store.get();
        prev_updates = 0;
        prev_seconds = 0;
        // A fresh store receives every session so far.
        const size_t begin = method == "retrain" ? 0 : bounds[i];
        if (Status s = ObserveSession(ts->store.get(), ds, order, begin, bounds[i + 1], a.observe_batch, i + 1); !s.ok()) {
          return s;
        }
        trainer = std::make_unique<OnlineTrainer>(ts->store.get(), o, pub.Fn());
      } else {
        if (Status s = ObserveSession(ts->store.get(), ds, order, bounds[i], bounds[i + 1], a.observe_batch, i + 1); !s.ok()) {
          return s;
        }
      }
      ROBOCSE_RETURN_IF_ERROR(trainer->RunUntilCaughtUp());
      const auto t1 = Clock::now();
      if (!pub.latest) return Status::Internal("the trainer published nothing");
      const OnlineStats st = trainer->Stats();
      if (st.trained_through_seq != ts->store->last_seq()) {
        return Status::Internal("the trainer did not catch up with the log");
      }
      SessionResult sr;
      sr.updates = UpdatesOf(st) - prev_updates;
      sr.train_seconds = TrainSecondsOf(st) - prev_seconds;
      sr.wall_seconds = Seconds(t0, t1);
      sr.entities = pub.latest->meta().num_entities;
      prev_updates = UpdatesOf(st);
      prev_seconds = TrainSecondsOf(st);
      Evaluate(*pub.latest, ds, tests, i + 1, a.eval_threads, &sr);
      if (!a.json_out) {
        std::fprintf(stderr, "  %-8s session %u: %.2fM updates %.1fs; MRR", method.c_str(), i + 1,
                     sr.updates / 1e6, sr.train_seconds);
        for (double x : sr.mrr) std::fprintf(stderr, " %.3f", x);
        std::fprintf(stderr, "\n");
      }
      mr.sessions.push_back(std::move(sr));
    }
    results.push_back(std::move(mr));
  }

  json j;
  j["experiment"] = "continual";
  j["split"] = a.split;
  j["protocol"] = std::string("Daruna et al. RA-L 2021: training triples in disjoint ") +
                  (a.split == "relation" ? "sessions of disjoint relation groups; " : "random sessions; ") +
                  "after each session filtered MRR / Hits@10 (head + tail, filtered by "
                  "train+valid+test, ties: mean of optimistic and pessimistic rank) on every "
                  "session's test triples so far";
  j["data"] = a.data;
  j["sessions"] = S;
  j["train_per_session"] = json::array();
  for (uint32_t i = 0; i < S; ++i) j["train_per_session"].push_back(bounds[i + 1] - bounds[i]);
  j["test_per_session"] = json::array();
  j["test_dropped_per_session"] = json::array();
  for (uint32_t i = 0; i < S; ++i) {
    j["test_per_session"].push_back(tests[i].size());
    j["test_dropped_per_session"].push_back(test_dropped[i]);
  }
  const OnlineTrainerOptions& o = a.trainer;
  j["config"] = {{"dim", o.initial.model.dim},
                 {"kind", std::string(ModelKindName(o.initial.model.kind))},
                 {"initial_epochs", o.initial.epochs},
                 {"initial_batch", o.initial.batch_size},
                 {"threads", o.initial.threads},
                 {"lr", o.sgd.learning_rate},
                 {"l2", o.sgd.l2},
                 {"negatives", o.sgd.negatives},
                 {"batch", o.batch_size},
                 {"min_batch", o.min_batch_size},
                 {"replay_ratio", o.replay_ratio},
                 {"replay_weighting", std::string(ReplayWeightingName(o.replay_weighting))},
                 {"fresh_passes", o.fresh_passes},
                 {"idle_epochs", o.idle_epochs},
                 {"finetune_passes", cli::FinetunePasses(o, a.finetune_passes)},
                 {"seed", seed}};
  j["methods"] = json::object();
  for (const auto& m : results) {
    std::vector<std::vector<double>> mrr, h10;
    json per = json::array();
    uint64_t updates = 0;
    double secs = 0, wall = 0;
    for (const auto& s : m.sessions) {
      mrr.push_back(s.mrr);
      h10.push_back(s.hits10);
      updates += s.updates;
      secs += s.train_seconds;
      wall += s.wall_seconds;
      per.push_back({{"updates", s.updates}, {"train_seconds", s.train_seconds},
                     {"wall_seconds", s.wall_seconds}, {"entities", s.entities}});
    }
    auto [acc, bwt] = AccBwt(mrr);
    auto [acc10, bwt10] = AccBwt(h10);
    j["methods"][m.name] = {{"mrr", Matrix(m, false)},
                            {"hits10", Matrix(m, true)},
                            {"acc_mrr", acc},
                            {"bwt_mrr", bwt},
                            {"acc_hits10", acc10},
                            {"bwt_hits10", bwt10},
                            {"updates", updates},
                            {"train_seconds", secs},
                            {"wall_seconds", wall},
                            {"per_session", per}};
  }
  if (j["methods"].contains("retrain")) {
    const json& r = j["methods"]["retrain"];
    for (auto& [name, m] : j["methods"].items()) {
      m["acc_mrr_vs_retrain"] = r["acc_mrr"].get<double>() > 0
                                    ? m["acc_mrr"].get<double>() / r["acc_mrr"].get<double>() : 0.0;
      m["updates_vs_retrain"] = r["updates"].get<double>() > 0
                                    ? m["updates"].get<double>() / r["updates"].get<double>() : 0.0;
    }
  }
  *out = std::move(j);
  return Status::OK();
}

void PrintRepeat(const json& j) {
  std::printf("continual learning, %u sessions, seed %llu (filtered MRR, head+tail)\n",
              j["sessions"].get<unsigned>(), j["config"]["seed"].get<unsigned long long>());
  for (auto& [name, jm] : j["methods"].items()) {
    std::printf("\n%s: MRR matrix (row: after session i; column: test of session j)\n", name.c_str());
    for (const auto& row : jm["mrr"]) {
      std::printf("  ");
      for (const auto& x : row) std::printf(" %.3f", x.get<double>());
      std::printf("\n");
    }
    std::printf("  ACC(MRR) %.4f  BWT(MRR) %+.4f  ACC(H@10) %.4f  BWT(H@10) %+.4f\n",
                jm["acc_mrr"].get<double>(), jm["bwt_mrr"].get<double>(),
                jm["acc_hits10"].get<double>(), jm["bwt_hits10"].get<double>());
    std::printf("  compute: %.2fM SGD updates, %.1fs in SGD, %.1fs wall", jm["updates"].get<double>() / 1e6,
                jm["train_seconds"].get<double>(), jm["wall_seconds"].get<double>());
    if (jm.contains("acc_mrr_vs_retrain")) {
      std::printf("; vs retrain: ACC x%.3f, updates x%.3f", jm["acc_mrr_vs_retrain"].get<double>(),
                  jm["updates_vs_retrain"].get<double>());
    }
    std::printf("\n");
  }
  std::printf("\n");
}

cli::RegisterExperiment reg(
    "continual",
    "Continual learning in sessions (Daruna et al. 2021): replay vs fine-tuning vs retraining",
    [](CLI::App& app) -> cli::Runner {
  auto a = std::make_shared<ContinualArgs>();
  CLI::App* c = &app;
  OnlineTrainerOptions& o = a->trainer;
  o.publish_on_stop = false;
  c->add_option("--data", a->data, "Dataset folder with train.txt, valid.txt, test.txt")->required();
  c->add_option("--out", a->out, "Folder for continual.json")->required();
  c->add_option("--sessions", a->sessions, "Sessions the training data arrives in")->capture_default_str();
  c->add_option("--split", a->split,
                "random: disjoint random parts; relation: disjoint groups of relations, one session each")
      ->capture_default_str();
  c->add_flag("--json", a->json_out, "Print the results as JSON on stdout");
  c->add_option("--methods", a->methods, "Comma-separated: replay, finetune, retrain")->capture_default_str();
  c->add_option("--dim", o.initial.model.dim, "Embedding dimension")->capture_default_str();
  c->add_option("--epochs", o.initial.epochs, "Epochs of a full (initial / retraining) pass")->capture_default_str();
  c->add_option("--initial-batch", o.initial.batch_size, "Positives per step of a full pass")->capture_default_str();
  c->add_option("--threads", o.initial.threads, "Hogwild threads of a full pass")->capture_default_str();
  c->add_option("--lr", o.sgd.learning_rate, "AdaGrad learning rate (online and full passes)")->capture_default_str();
  c->add_option("--l2", o.sgd.l2, "L2 weight")->capture_default_str();
  c->add_option("--negatives", o.sgd.negatives, "Negatives per positive")->capture_default_str();
  c->add_option("--mode", a->mode, "Loss of the online steps and full passes: 1vsall or negative (default: the trainer's, 1vsall)");
  c->add_flag("--no-reciprocal", a->no_reciprocal, "No inverse relations");
  c->add_option("--batch", o.batch_size, "Fresh positives per online step, at most")->capture_default_str();
  c->add_option("--min-batch", o.min_batch_size, "Fresh positives per online step when little is owed")
      ->capture_default_str();
  c->add_option("--replay-ratio", o.replay_ratio, "Replayed positives per fresh one (replay method)")->capture_default_str();
  c->add_option("--replay-weighting", a->weighting, "observation or unique")->capture_default_str();
  c->add_option("--fresh-passes", o.fresh_passes, "Passes per fresh observation")->capture_default_str();
  c->add_option("--idle-epochs", o.idle_epochs, "Replay-only consolidation after a session, in epochs")
      ->capture_default_str();
  c->add_option("--seed", o.seed, "Seed of the session split and the trainers")->capture_default_str();
  c->add_option("--observe-batch", a->observe_batch, "Triples per Store::Observe batch")->capture_default_str();
  c->add_option("--eval-threads", a->eval_threads, "Threads for ranking")->capture_default_str();
  c->add_option("--finetune-passes", a->finetune_passes,
                "Passes per fresh observation of finetune (0: fresh-passes x (1 + replay-ratio), "
                "the replay method's compute)")
      ->capture_default_str();
  c->add_option("--repeats", a->repeats, "Runs with seeds seed, seed+1, ... (mean and sd reported)")
      ->capture_default_str();
  c->add_flag("--keep-stores", a->keep_stores, "Keep the temporary stores");
  return [a]() -> int {
    a->trainer.initial.sgd.learning_rate = a->trainer.sgd.learning_rate;
    a->trainer.initial.sgd.l2 = a->trainer.sgd.l2;
    a->trainer.initial.sgd.negatives = a->trainer.sgd.negatives;
    a->trainer.initial.seed = a->trainer.seed;
    return RunContinual(*a);
  };
});

}  // namespace
