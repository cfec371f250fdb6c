// `robocse experiment lkge`: the growing-graph protocol of the LKGE
// benchmark (Cui et al., AAAI 2023; the tables of LKGE, IncDE and FastKGE),
// driven through the daemon's own path: every snapshot's new triples go
// into a real Store through Store::Observe and an OnlineTrainer consumes
// the log and publishes, as robocsed does.
//
// The data folder holds snapshots 0, 1, ..., N-1, one folder each with
// train.txt, valid.txt and test.txt (tab-separated head, relation, tail):
// snapshot i's train.txt holds only the triples new in snapshot i, and its
// valid.txt and test.txt are drawn from the same new triples. Methods:
//   online    one store and one trainer for all snapshots, the daemon's
//             defaults: the first snapshot gets the initial pass, later
//             ones are learnt online with replay of the whole history;
//   finetune  the same trainer with replay_ratio 0 and the replay method's
//             compute per fresh observation (fresh_passes x (1 + ratio));
//   retrain   after each snapshot a fresh store holding snapshots 0..i and
//             a fresh trainer whose initial pass trains from scratch.
// No method reads valid.txt (a live daemon has no labelled validation set):
// the valid triples only filter rankings. Evaluation (filtered MRR, Hits@1,
// Hits@10 over head and tail queries, ties as the mean of the optimistic
// and pessimistic rank): the test triples of snapshot j are ranked
//   - protocol: among the entities named in train 0..j, filtered by every
//     train/valid/test triple of snapshots 0..j;
//   - strict: among every entity named in train 0..N-1 (also those that
//     came after snapshot j), with the same filter.
// A test triple naming an entity that is not a candidate (or a name the
// model lacks) counts as two misses ranked last among the candidates.
// a[i][j] is the protocol MRR on test j after snapshot i. Reported after
// the last snapshot: per test set and their test-size-weighted means;
// BWT = mean over j < N-1 of (a[N-1][j] - a[j][j]); FWT = mean over
// j >= 1 of a[j-1][j] (the model before it trained on snapshot j); compute
// as SGD updates and seconds inside SGD.
#include <algorithm>
#include <charconv>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <memory>
#include <nlohmann/json.hpp>
#include <numeric>
#include <string>
#include <vector>

#include "continual_run.h"
#include "robocse/command.h"
#include "robocse/eval.h"
#include "robocse/experiment.h"
#include "robocse/online.h"
#include "robocse/snapshot.h"
#include "robocse/store.h"
#include "robocse/train.h"
#include "robocse/triples.h"

namespace {

using namespace robocse;
using json = nlohmann::json;
using Clock = std::chrono::steady_clock;

struct LkgeArgs {
  std::string data, out;
  bool json_out = false;
  std::string methods = "online,finetune,retrain";
  uint32_t seeds = 5;
  size_t observe_batch = 500;
  uint32_t eval_threads = 2;
  size_t max_test = 0;
  uint32_t finetune_passes = 0;
  bool keep_stores = false;
  OnlineTrainerOptions trainer;
};

int Fail(const Status& s) {
  std::fprintf(stderr, "robocse experiment lkge: %s\n", s.ToString().c_str());
  return cli::kExitFailure;
}

// Every snapshot in the tool's own ids, with names for Observe.
struct Growing {
  Vocabulary entities, relations;
  std::vector<std::vector<Triple>> train, valid, test;
  // known[i][e]: entity e is named in train 0..i.
  std::vector<std::vector<uint8_t>> known;
  size_t snapshots() const { return train.size(); }
};

// The snapshot folders 0, 1, ... of `dir`, in order; they must be numbered
// from 0 without gaps and each must hold the three files.
Result<std::vector<std::string>> SnapshotFolders(const std::string& dir) {
  std::error_code ec;
  if (!std::filesystem::is_directory(dir, ec)) return Status::InvalidArgument("no folder " + dir);
  std::vector<uint32_t> numbers;
  for (const auto& entry : std::filesystem::directory_iterator(dir, ec)) {
    if (!entry.is_directory()) continue;
    const std::string name = entry.path().filename().string();
    uint32_t n = 0;
    auto [p, e] = std::from_chars(name.data(), name.data() + name.size(), n);
    if (e == std::errc() && p == name.data() + name.size()) numbers.push_back(n);
  }
  if (ec) return Status::IOError("cannot list " + dir + ": " + ec.message());
  std::sort(numbers.begin(), numbers.end());
  if (numbers.empty()) {
    return Status::InvalidArgument(dir + " holds no snapshot folders (0, 1, ... each with train.txt, valid.txt, test.txt)");
  }
  std::vector<std::string> out;
  for (size_t i = 0; i < numbers.size(); ++i) {
    if (numbers[i] != i) {
      return Status::InvalidArgument(dir + ": snapshot folders must be numbered 0.." +
                                     std::to_string(numbers.size() - 1) + " without gaps; " +
                                     std::to_string(i) + " is missing");
    }
    const std::string f = dir + "/" + std::to_string(i);
    for (const char* file : {"train.txt", "valid.txt", "test.txt"}) {
      if (!std::filesystem::is_regular_file(f + "/" + file, ec)) {
        return Status::InvalidArgument(f + " has no " + file);
      }
    }
    out.push_back(f);
  }
  return out;
}

Result<Growing> ReadGrowing(const std::string& dir) {
  ROBOCSE_ASSIGN_OR_RETURN(std::vector<std::string> folders, SnapshotFolders(dir));
  Growing g;
  for (const std::string& f : folders) {
    for (auto [file, dst] : {std::pair{"train.txt", &g.train}, std::pair{"valid.txt", &g.valid},
                             std::pair{"test.txt", &g.test}}) {
      ROBOCSE_ASSIGN_OR_RETURN(TripleFile t, ReadTripleFile(f + "/" + file, &g.entities, &g.relations,
                                                            UnknownNames::kAdd));
      dst->push_back(std::move(t.triples));
    }
    if (g.train.back().empty()) return Status::InvalidArgument(f + "/train.txt holds no triples");
  }
  std::vector<uint8_t> known(g.entities.size(), 0);
  for (const auto& xs : g.train) {
    for (const Triple& x : xs) known[x.h] = known[x.t] = 1;
    g.known.push_back(known);
  }
  return g;
}

// Filtered MRR / Hits of snapshot model `snap` on one test set.
struct Figure {
  RankMetrics m;
  size_t triples = 0, missed = 0;
};

// Ranks `test` against the candidates known[cand_upto], filtered by every
// triple of snapshots 0..filter_upto.
Figure Evaluate(const Snapshot& snap, const Growing& g, const std::vector<Triple>& test, size_t cand_upto,
                size_t filter_upto, uint32_t threads) {
  const TripleMapper map(g.entities, g.relations, snap.entities(), snap.relations());
  const std::vector<uint8_t>& known = g.known[cand_upto];
  std::vector<uint8_t> cand(snap.model().num_entities(), 0);
  for (size_t e = 0; e < known.size(); ++e) {
    if (auto id = map.Entity(static_cast<EntityId>(e)); known[e] && id) cand[*id] = 1;
  }
  KnownTriples filter;
  for (size_t i = 0; i <= filter_upto; ++i) {
    for (const auto* set : {&g.train[i], &g.valid[i], &g.test[i]}) {
      for (const Triple& x : *set) {
        if (auto y = map.Map(x)) filter.Add(*y);
      }
    }
  }
  Figure f;
  std::vector<Triple> mapped;
  for (const Triple& x : test) {
    const auto y = map.Map(x);
    if (y && cand[y->h] && cand[y->t]) {
      mapped.push_back(*y);
    } else {
      ++f.missed;
    }
  }
  RankingOptions ro;
  ro.relations = false;
  ro.threads = threads;
  ro.candidates = &cand;
  RankingReport r = EvaluateRanking(snap.model(), mapped, filter, ro);
  // The misses rank last among the protocol's candidates.
  r.entities = static_cast<size_t>(std::count(known.begin(), known.end(), uint8_t{1}));
  f.m = OverallWithSkipped(r, f.missed);
  f.triples = test.size();
  return f;
}

json FigureJson(const Figure& f) {
  return {{"mrr", f.m.mrr()}, {"hits1", f.m.hits_at1()}, {"hits10", f.m.hits_at10()},
          {"triples", f.triples}, {"missed", f.missed}};
}

// Test-size-weighted means of per-test-set figures (each test triple's two
// queries weigh the same).
json Weighted(const std::vector<Figure>& fs) {
  RankMetrics all;
  for (const Figure& f : fs) all.Merge(f.m);
  return {{"mrr", all.mrr()}, {"hits1", all.hits_at1()}, {"hits10", all.hits_at10()}};
}

struct MethodRun {
  std::vector<Figure> diagonal;   // a[j][j]
  std::vector<Figure> forward;    // a[j-1][j], j >= 1
  std::vector<Figure> final_protocol, final_strict;
  std::vector<std::vector<double>> rows;  // a[i][j] for j <= i + 1 evaluated
  uint64_t updates = 0;
  uint64_t first_pass_updates = 0;  // snapshot 0's: a fresh trainer's full pass over train 0
  double train_seconds = 0, wall_seconds = 0;
  json per_snapshot = json::array();
};

// Retraining's SGD updates, exactly, from one full pass over train 0: a full
// pass steps every observation in the store the same number of times per
// epoch, so retraining on the union of 0..i costs first_pass x |0..i| /
// |train 0|.
double RetrainUpdates(const Growing& g, uint64_t first_pass_updates) {
  if (g.train.empty() || g.train[0].empty()) return 0;
  double unions = 0, size = 0;
  for (const auto& t : g.train) {
    size += static_cast<double>(t.size());
    unions += size;
  }
  return static_cast<double>(first_pass_updates) * unions / static_cast<double>(g.train[0].size());
}

Status RunMethod(const LkgeArgs& a, const Growing& g, const std::vector<std::vector<Triple>>& tests,
                 const std::string& method, uint64_t seed, MethodRun* run) {
  const size_t N = g.snapshots();
  OnlineTrainerOptions o = a.trainer;
  o.seed = seed;
  o.initial.seed = seed;
  if (method == "finetune") {
    o.fresh_passes = cli::FinetunePasses(o, a.finetune_passes);
    o.replay_ratio = 0;
    o.idle_epochs = 0;
  }
  std::unique_ptr<cli::TempStore> ts;
  cli::Publisher pub;
  std::unique_ptr<OnlineTrainer> trainer;
  uint64_t prev_updates = 0;
  double prev_seconds = 0;
  for (size_t i = 0; i < N; ++i) {
    const auto t0 = Clock::now();
    const std::string prefix = "snapshot" + std::to_string(i);
    if (method == "retrain" || i == 0) {
      trainer.reset();
      ts.reset();
      ROBOCSE_ASSIGN_OR_RETURN(ts, cli::MakeTempStore("lkge", a.keep_stores));
      pub = cli::Publisher{};
      pub.store = ts->store.get();
      prev_updates = 0;
      prev_seconds = 0;
      for (size_t k = method == "retrain" ? 0 : i; k <= i; ++k) {
        ROBOCSE_RETURN_IF_ERROR(cli::ObserveTriples(ts->store.get(), g.entities, g.relations, g.train[k],
                                                    a.observe_batch, "snapshot" + std::to_string(k)));
      }
      trainer = std::make_unique<OnlineTrainer>(ts->store.get(), o, pub.Fn());
    } else {
      ROBOCSE_RETURN_IF_ERROR(cli::ObserveTriples(ts->store.get(), g.entities, g.relations, g.train[i],
                                                  a.observe_batch, prefix));
    }
    ROBOCSE_RETURN_IF_ERROR(trainer->RunUntilCaughtUp());
    const auto t1 = Clock::now();
    if (!pub.latest) return Status::Internal("the trainer published nothing");
    const OnlineStats st = trainer->Stats();
    if (st.trained_through_seq != ts->store->last_seq()) {
      return Status::Internal("the trainer did not catch up with the log");
    }
    const uint64_t updates = cli::UpdatesOf(st) - prev_updates;
    const double secs = cli::TrainSecondsOf(st) - prev_seconds;
    prev_updates = cli::UpdatesOf(st);
    prev_seconds = cli::TrainSecondsOf(st);
    run->updates += updates;
    if (i == 0) run->first_pass_updates = updates;
    run->train_seconds += secs;
    run->wall_seconds += cli::Seconds(t0, t1);
    const Snapshot& snap = *pub.latest;
    // a[i][i], and a[i][i+1] for the forward transfer.
    std::vector<double> row;
    const Figure d = Evaluate(snap, g, tests[i], i, i, a.eval_threads);
    run->diagonal.push_back(d);
    row.push_back(d.m.mrr());
    if (i + 1 < N) {
      const Figure fw = Evaluate(snap, g, tests[i + 1], i + 1, i + 1, a.eval_threads);
      run->forward.push_back(fw);
    }
    if (i + 1 == N) {
      for (size_t j = 0; j < N; ++j) {
        run->final_protocol.push_back(j == i ? d : Evaluate(snap, g, tests[j], j, j, a.eval_threads));
        run->final_strict.push_back(Evaluate(snap, g, tests[j], N - 1, j, a.eval_threads));
      }
    }
    run->per_snapshot.push_back({{"updates", updates},
                                 {"train_seconds", secs},
                                 {"wall_seconds", cli::Seconds(t0, t1)},
                                 {"entities", snap.meta().num_entities},
                                 {"mrr_own_test", d.m.mrr()}});
    {  // progress on stderr (with --json too: the JSON goes to stdout)
      std::fprintf(stderr, "  %-8s snapshot %zu: %.2fM updates %.1fs, %llu entities; MRR on its test %.4f", method.c_str(),
                   i, updates / 1e6, secs, static_cast<unsigned long long>(snap.meta().num_entities), d.m.mrr());
      if (i + 1 < N) std::fprintf(stderr, ", on the next one's %.4f", run->forward.back().m.mrr());
      std::fprintf(stderr, "\n");
    }
  }
  return Status::OK();
}

json MethodJson(const MethodRun& r) {
  const size_t N = r.diagonal.size();
  json j;
  j["weighted"] = Weighted(r.final_protocol);
  j["weighted_strict"] = Weighted(r.final_strict);
  j["weighted_mrr"] = j["weighted"]["mrr"];
  j["weighted_hits1"] = j["weighted"]["hits1"];
  j["weighted_hits10"] = j["weighted"]["hits10"];
  j["weighted_mrr_strict"] = j["weighted_strict"]["mrr"];
  j["weighted_hits1_strict"] = j["weighted_strict"]["hits1"];
  j["weighted_hits10_strict"] = j["weighted_strict"]["hits10"];
  json per = json::array(), strict = json::array(), diag = json::array(), fwd = json::array();
  double bwt = 0, fwt = 0;
  for (size_t k = 0; k < N; ++k) {
    per.push_back(FigureJson(r.final_protocol[k]));
    strict.push_back(FigureJson(r.final_strict[k]));
    diag.push_back(FigureJson(r.diagonal[k]));
    if (k + 1 < N) bwt += r.final_protocol[k].m.mrr() - r.diagonal[k].m.mrr();
  }
  for (const Figure& f : r.forward) {
    fwd.push_back(FigureJson(f));
    fwt += f.m.mrr();
  }
  j["per_test"] = per;
  j["per_test_strict"] = strict;
  j["right_after"] = diag;
  j["before"] = fwd;
  j["bwt"] = N > 1 ? json(bwt / static_cast<double>(N - 1)) : json(nullptr);
  j["fwt"] = r.forward.empty() ? json(nullptr) : json(fwt / static_cast<double>(r.forward.size()));
  j["compute"] = {{"updates", r.updates}, {"train_seconds", r.train_seconds}, {"wall_seconds", r.wall_seconds}};
  j["per_snapshot"] = r.per_snapshot;
  return j;
}

// Mean and standard deviation of the value at `key` (a JSON pointer) over
// the seeds' results of one method; nothing when a seed lacks it.
json MeanSd(const json& seeds, const std::string& method, const std::string& pointer) {
  std::vector<double> v;
  for (const auto& s : seeds) {
    const json& m = s["methods"][method];
    const json::json_pointer p(pointer);
    if (!m.contains(p) || !m[p].is_number()) return nullptr;
    v.push_back(m[p].get<double>());
  }
  if (v.empty()) return nullptr;
  const double mean = std::accumulate(v.begin(), v.end(), 0.0) / static_cast<double>(v.size());
  double var = 0;
  for (double x : v) var += (x - mean) * (x - mean);
  const double sd = v.size() > 1 ? std::sqrt(var / static_cast<double>(v.size() - 1)) : 0.0;
  return {{"mean", mean}, {"sd", sd}, {"values", v}};
}

int RunLkge(LkgeArgs& a) {
  if (a.seeds < 1) return Fail(Status::InvalidArgument("--seeds must be >= 1"));
  const std::vector<std::string> methods = cli::SplitComma(a.methods);
  if (methods.empty()) return Fail(Status::InvalidArgument("--methods names no method"));
  for (const std::string& m : methods) {
    if (m != "online" && m != "finetune" && m != "retrain") {
      return Fail(Status::InvalidArgument("unknown method '" + m + "' (online, finetune, retrain)"));
    }
  }
  // Driven synchronously: one publish when a snapshot is caught up.
  a.trainer.publish_every_seconds = 0;
  a.trainer.publish_every_steps = 0;
  a.trainer.catch_up_lag_seconds = 0;
  a.trainer.publish_on_stop = false;
  if (Status s = ValidateOnlineTrainerOptions(a.trainer); !s.ok()) return Fail(s);
  auto read = ReadGrowing(a.data);
  if (!read.ok()) return Fail(read.status());
  const Growing& g = *read;
  const size_t N = g.snapshots();
  std::vector<std::vector<Triple>> tests = g.test;
  if (a.max_test > 0) {
    for (auto& t : tests) t.resize(std::min(t.size(), a.max_test));
  }
  {
    std::fprintf(stderr, "lkge: %s, %zu snapshots, %zu entities, %zu relations; train / test per snapshot:",
                 a.data.c_str(), N, g.entities.size(), g.relations.size());
    for (size_t i = 0; i < N; ++i) std::fprintf(stderr, " %zu/%zu", g.train[i].size(), tests[i].size());
    std::fprintf(stderr, "\n");
  }

  json seeds = json::array();
  const auto started = Clock::now();
  for (uint32_t k = 0; k < a.seeds; ++k) {
    const uint64_t seed = a.trainer.seed + k;
    json s;
    s["seed"] = seed;
    s["methods"] = json::object();
    for (const std::string& m : methods) {
      std::fprintf(stderr, "seed %llu, %s\n", static_cast<unsigned long long>(seed), m.c_str());
      MethodRun run;
      if (Status st = RunMethod(a, g, tests, m, seed, &run); !st.ok()) return Fail(st);
      s["methods"][m] = MethodJson(run);
      if (!s.contains("retrain_updates_derived")) {
        s["retrain_updates_derived"] = RetrainUpdates(g, run.first_pass_updates);
      }
    }
    // Against retraining's measured updates when it ran, else against the
    // exact count derived from a full pass (retraining's seconds only when
    // it ran: they are not derivable).
    const bool ran = s["methods"].contains("retrain");
    const double ru = ran ? s["methods"]["retrain"]["compute"]["updates"].get<double>()
                          : s["retrain_updates_derived"].get<double>();
    s["retrain_updates_source"] = ran ? "measured" : "derived";
    for (auto& [name, m] : s["methods"].items()) {
      m["compute"]["updates_vs_retrain"] = ru > 0 ? m["compute"]["updates"].get<double>() / ru : 0.0;
      if (ran) {
        const double rs = s["methods"]["retrain"]["compute"]["train_seconds"].get<double>();
        m["compute"]["seconds_vs_retrain"] = rs > 0 ? m["compute"]["train_seconds"].get<double>() / rs : 0.0;
      }
    }
    seeds.push_back(std::move(s));
  }

  json out;
  out["experiment"] = "lkge";
  out["data"] = a.data;
  out["snapshots"] = N;
  out["entities"] = g.entities.size();
  out["relations"] = g.relations.size();
  out["train_per_snapshot"] = json::array();
  out["test_per_snapshot"] = json::array();
  for (size_t i = 0; i < N; ++i) {
    out["train_per_snapshot"].push_back(g.train[i].size());
    out["test_per_snapshot"].push_back(tests[i].size());
  }
  out["protocol"] =
      "LKGE (Cui et al. 2023): each snapshot's new train triples observed in turn; after the last, filtered "
      "MRR / Hits@1 / Hits@10 (head + tail queries; ties: mean of optimistic and pessimistic rank) on every "
      "snapshot's test set. weighted_*: candidates the entities of train 0..j, filtered by the triples of "
      "snapshots 0..j; weighted_*_strict: candidates every entity of train 0..N-1, the same filter. Means weighted "
      "by test size. BWT: mean over j < N-1 of (MRR on test j at the end - right after j). FWT: mean over "
      "j >= 1 of MRR on test j before training on snapshot j. No method reads valid.txt.";
  const OnlineTrainerOptions& o = a.trainer;
  out["config"] = {{"kind", std::string(ModelKindName(o.initial.model.kind))},
                   {"dim", o.initial.model.dim},
                   {"reciprocal", o.initial.model.reciprocal},
                   {"mode", std::string(TrainModeName(o.sgd.mode))},
                   {"initial_epochs", o.initial.epochs},
                   {"initial_threads", o.initial.threads},
                   {"batch", o.batch_size},
                   {"min_batch", o.min_batch_size},
                   {"replay_ratio", o.replay_ratio},
                   {"fresh_passes", o.fresh_passes},
                   {"idle_epochs", o.idle_epochs},
                   {"finetune_passes", cli::FinetunePasses(o, a.finetune_passes)},
                   {"observe_batch", a.observe_batch},
                   {"max_test", a.max_test},
                   {"first_seed", o.seed},
                   {"seeds", a.seeds}};
  out["seeds"] = seeds;
  json summary = json::object();
  for (const std::string& m : methods) {
    json sm = json::object();
    for (const char* key : {"weighted_mrr", "weighted_hits1", "weighted_hits10", "weighted_mrr_strict",
                            "weighted_hits1_strict", "weighted_hits10_strict", "bwt", "fwt"}) {
      sm[key] = MeanSd(seeds, m, std::string("/") + key);
    }
    sm["compute"] = {{"updates", MeanSd(seeds, m, "/compute/updates")},
                     {"train_seconds", MeanSd(seeds, m, "/compute/train_seconds")},
                     {"updates_vs_retrain", MeanSd(seeds, m, "/compute/updates_vs_retrain")},
                     {"seconds_vs_retrain", MeanSd(seeds, m, "/compute/seconds_vs_retrain")}};
    json per = json::array();
    for (size_t j = 0; j < N; ++j) per.push_back(MeanSd(seeds, m, "/per_test/" + std::to_string(j) + "/mrr"));
    sm["per_test_mrr"] = per;
    summary[m] = sm;
  }
  out["methods"] = summary;
  // updates_vs_retrain's denominator: measured when retraining ran, else
  // derived exactly from a full pass (RetrainUpdates).
  out["retrain_updates_source"] = seeds.empty() ? json(nullptr) : seeds[0]["retrain_updates_source"];
  out["retrain_updates_derived"] = seeds.empty() ? json(nullptr) : seeds[0]["retrain_updates_derived"];
  out["wall_seconds"] = cli::Seconds(started, Clock::now());

  if (!a.out.empty()) {
    std::error_code ec;
    std::filesystem::create_directories(a.out, ec);
    const std::string path = a.out + "/lkge.json";
    std::ofstream f(path);
    f << out.dump(2) << "\n";
    if (!f) return Fail(Status::IOError("cannot write " + path));
  }
  if (a.json_out) {
    std::printf("%s\n", out.dump(2).c_str());
    return cli::kExitOk;
  }
  auto mean = [](const json& x) { return x.is_null() ? NAN : x["mean"].get<double>(); };
  auto sd = [](const json& x) { return x.is_null() ? NAN : x["sd"].get<double>(); };
  std::printf("LKGE protocol on %s: %zu snapshots, %u seed(s) from %llu; after the last snapshot, mean (sd)\n",
              a.data.c_str(), N, a.seeds, static_cast<unsigned long long>(o.seed));
  std::printf("%-9s %16s %8s %8s %16s %16s %8s %12s %10s\n", "method", "MRR", "Hits@1", "Hits@10",
              "MRR (strict)", "BWT", "FWT", "updates", "vs retrain");
  for (const std::string& m : methods) {
    const json& sm = summary[m];
    std::printf("%-9s %8.4f (%.4f) %8.4f %8.4f %8.4f (%.4f) %+8.4f (%.4f) %8.4f %11.2fM %10.3f\n", m.c_str(),
                mean(sm["weighted_mrr"]), sd(sm["weighted_mrr"]), mean(sm["weighted_hits1"]),
                mean(sm["weighted_hits10"]), mean(sm["weighted_mrr_strict"]), sd(sm["weighted_mrr_strict"]),
                mean(sm["bwt"]), sd(sm["bwt"]), mean(sm["fwt"]), mean(sm["compute"]["updates"]) / 1e6,
                mean(sm["compute"]["updates_vs_retrain"]));
  }
  if (out["retrain_updates_source"] == "derived") {
    std::printf("vs retrain: retraining not run; its %.2fM updates are derived exactly from a full pass over "
                "train 0 (x the sizes of the unions 0..i over |train 0|)\n",
                out["retrain_updates_derived"].get<double>() / 1e6);
  }
  if (!a.out.empty()) std::printf("wrote %s/lkge.json\n", a.out.c_str());
  return cli::kExitOk;
}

cli::RegisterExperiment reg(
    "lkge", "The LKGE growing-graph protocol (snapshots 0..N-1): online trainer vs fine-tuning vs retraining",
    [](CLI::App& app) -> cli::Runner {
      auto a = std::make_shared<LkgeArgs>();
      OnlineTrainerOptions& o = a->trainer;
      app.add_option("--data", a->data, "Folder of snapshot folders 0, 1, ... each with train.txt, valid.txt, test.txt")
          ->required();
      app.add_option("--out", a->out, "Folder for lkge.json (none: not written)");
      app.add_flag("--json", a->json_out, "Print the results as one JSON object on stdout");
      app.add_option("--methods", a->methods, "Comma-separated: online, finetune, retrain")->capture_default_str();
      app.add_option("--seeds", a->seeds, "Runs with seeds seed, seed+1, ... (mean and sd reported)")
          ->capture_default_str();
      app.add_option("--seed", o.seed, "First seed")->capture_default_str();
      app.add_option("--dim", o.initial.model.dim, "Embedding dimension")->capture_default_str();
      app.add_option("--epochs", o.initial.epochs, "Epochs of a full (first-snapshot / retraining) pass")
          ->capture_default_str();
      app.add_option("--threads", o.initial.threads, "Hogwild threads of a full pass")->capture_default_str();
      app.add_option("--batch", o.batch_size, "Fresh positives per online step, at most")->capture_default_str();
      app.add_option("--min-batch", o.min_batch_size, "Fresh positives per online step when little is owed")
          ->capture_default_str();
      app.add_option("--replay-ratio", o.replay_ratio, "Replayed positives per fresh one (online)")
          ->capture_default_str();
      app.add_option("--fresh-passes", o.fresh_passes, "Passes per fresh observation")->capture_default_str();
      app.add_option("--idle-epochs", o.idle_epochs, "Replay-only consolidation after a snapshot, in epochs")
          ->capture_default_str();
      app.add_option("--finetune-passes", a->finetune_passes,
                     "Passes per fresh observation of finetune (0: fresh-passes x (1 + replay-ratio))")
          ->capture_default_str();
      app.add_option("--observe-batch", a->observe_batch, "Triples per Store::Observe batch")->capture_default_str();
      app.add_option("--eval-threads", a->eval_threads, "Threads for ranking")->capture_default_str();
      app.add_option("--max-test", a->max_test, "Rank only the first N test triples of each snapshot (0: all)")
          ->capture_default_str();
      app.add_flag("--keep-stores", a->keep_stores, "Keep the temporary stores");
      return [a]() -> int {
        a->trainer.initial.seed = a->trainer.seed;
        return RunLkge(*a);
      };
    });

}  // namespace
