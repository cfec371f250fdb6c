// The paper's experiment protocols: triple generalization, environment
// generalization and memory (robocse/experiments.h).
#include <malloc.h>
#include <unistd.h>

#include <algorithm>
#include <cstdio>
#include <fstream>
#include <map>
#include <optional>
#include <nlohmann/json.hpp>
#include <unordered_set>

#include "robocse/experiments.h"

namespace robocse {

namespace {

using json = nlohmann::json;

// Rank under a lexicographic key (count, marginal): 1 + greater + equal / 2.
double PairRank(const std::vector<std::pair<uint64_t, uint64_t>>& keys, size_t answer) {
  const auto k = keys[answer];
  size_t greater = 0, equal = 0;
  for (const auto& x : keys) {
    greater += x > k;
    equal += x == k;
  }
  return 1.0 + static_cast<double>(greater) + 0.5 * static_cast<double>(equal - 1);
}

// Scratch for one query side, over the candidates only.
struct QueryScratch {
  std::vector<double> ref;                               // reference counts (G)
  std::vector<float> scores;                             // the model's
  std::vector<std::pair<uint64_t, uint64_t>> freq;       // (train count, marginal)
  std::vector<uint8_t> typed;                            // in the answer's type
  void Clear() {
    ref.clear();
    scores.clear();
    freq.clear();
    typed.clear();
  }
};

void Record(const QueryScratch& q, size_t answer, StarValues* out) {
  const double g = CompetitionRank(q.ref.data(), q.ref.size(), static_cast<uint32_t>(answer));
  const double im = MeanTieRank(q.scores.data(), q.scores.size(), static_cast<uint32_t>(answer));
  const double ifreq = PairRank(q.freq, answer);
  size_t in_type = 0;
  for (uint8_t b : q.typed) in_type += b;
  if (!q.typed[answer]) ++in_type;  // the answer always belongs to its own type
  const StarExpectation tc = ExpectedStarUniform(g, in_type);
  const StarExpectation rnd = ExpectedStarUniform(g, q.ref.size());
  const double mrr[kNumMethods] = {StarReciprocal(g, im), StarReciprocal(g, ifreq), tc.mrr, rnd.mrr};
  const double hit[kNumMethods] = {StarHit(g, im), StarHit(g, ifreq), tc.hits5, rnd.hits5};
  for (size_t m = 0; m < kNumMethods; ++m) {
    out->mrr[m].push_back(mrr[m]);
    out->hits5[m].push_back(hit[m]);
  }
  out->g.push_back(g);
}

json SummaryJson(const Summary& s) {
  return {{"mean", s.mean}, {"std", s.std}, {"min", s.min}, {"max", s.max}, {"n", s.n}};
}

double Mean(const std::vector<double>& xs) {
  if (xs.empty()) return 0;
  double s = 0;
  for (double x : xs) s += x;
  return s / static_cast<double>(xs.size());
}

json DataJson(const ExperimentData& d) {
  return {{"name", d.name},
          {"layout", d.layout},
          {"entities", d.entities.size()},
          {"relations", d.relations.size()},
          {"distinct_triples", d.counts.distinct()},
          {"observations", d.counts.total()},
          {"max_count", d.counts.max_count()},
          {"has_counts", d.has_counts},
          {"notes", d.notes}};
}

// Statistics of one group over runs: per-run means, their summary, and the
// Mann-Whitney U test of robocse's pooled per-query values against each
// baseline's.
json GroupJson(const std::vector<StarValues>& per_run) {
  json j;
  StarValues pooled;
  for (const StarValues& v : per_run) pooled.Append(v);
  j["queries"] = pooled.size();
  j["mean_g"] = Mean(pooled.g);
  size_t g1 = 0;
  for (double g : pooled.g) g1 += g == 1.0;
  j["share_g1"] = pooled.size() ? static_cast<double>(g1) / static_cast<double>(pooled.size()) : 0.0;
  json methods = json::object();
  for (size_t m = 0; m < kNumMethods; ++m) {
    json jm;
    for (int metric = 0; metric < 2; ++metric) {
      std::vector<double> run_means;
      for (const StarValues& v : per_run) {
        const auto& xs = metric == 0 ? v.mrr[m] : v.hits5[m];
        if (!xs.empty()) run_means.push_back(Mean(xs));
      }
      json s = SummaryJson(Summarize(run_means));
      s["per_run"] = run_means;
      s["pooled_mean"] = Mean(metric == 0 ? pooled.mrr[m] : pooled.hits5[m]);
      jm[metric == 0 ? "mrr" : "hits5"] = s;
    }
    methods[kMethodNames[m]] = jm;
  }
  j["methods"] = methods;
  // Fold level: each method's per-run means (like for like for every
  // baseline, chance expectations included).
  auto test_json = [](const MannWhitney& t) {
    return json{{"u", t.u}, {"z", t.z}, {"p", t.p}, {"exact", t.exact}, {"n1", t.n1}, {"n2", t.n2}};
  };
  json mw = json::object();
  for (size_t m = 1; m < kNumMethods; ++m) {
    json jm;
    for (const char* key : {"mrr", "hits5"}) {
      jm[key] = test_json(MannWhitneyU(methods["robocse"][key]["per_run"].get<std::vector<double>>(),
                                       methods[kMethodNames[m]][key]["per_run"].get<std::vector<double>>()));
    }
    mw[kMethodNames[m]] = jm;
  }
  // Query level, robocse against the frequency baseline (both are realised
  // ranks per query; the chance baselines are expectations, not samples).
  json mq;
  mq["mrr"] = test_json(MannWhitneyU(pooled.mrr[0], pooled.mrr[1]));
  mq["hits5"] = test_json(MannWhitneyU(pooled.hits5[0], pooled.hits5[1]));
  j["mann_whitney_queries_vs_frequency"] = mq;
  j["mann_whitney"] = mw;
  return j;
}

json MetricDefinitions() {
  return {
      {"G", "1 + candidates whose completed triple was observed strictly more often than the "
            "answer's (ties share the best place)"},
      {"I", "1 + candidates scored strictly higher + half of those scored equal (mean of the "
            "optimistic and pessimistic rank); the same rule for the frequency baseline's keys"},
      {"hits5", "mean(|G - I| < 5)"},
      {"mrr", "mean(1 / (|G - I| + 1))"},
      {"type_chance", "exact expectation of a uniform order of the candidates of the answer's "
                      "type above all others; types: range (tails) of r for (h,r,?), domain "
                      "(heads) of r for (?,r,t), relations whose domain holds h and range holds t "
                      "for (h,?,t), all taken from the whole data"},
      {"random", "exact expectation of a uniform order of all candidates"},
      {"frequency", "candidates ordered by the training count of the completed triple, then by "
                    "the training count of the completion in its role (tails of r / heads of r / "
                    "relation r)"},
      {"mann_whitney", "two-sided two-sample Mann-Whitney U of robocse's per-fold means against "
                       "the baseline's (exact without ties, else normal approximation with tie "
                       "and continuity correction); mann_whitney_queries_vs_frequency: the same "
                       "test on per-query values pooled over folds, robocse against frequency"}};
}

std::vector<std::string> RelationNames(const ExperimentData& d) { return d.relations.names(); }

}  // namespace

StarRun EvaluateStar(const Model& model, const std::vector<Triple>& test,
                     const KnownTriples& exclude, const TripleCounts& reference,
                     const TripleCounts& train_counts, const AnswerTypes& types) {
  StarRun run;
  const size_t ne = model.num_entities(), nr = model.num_relations();
  run.groups.resize(nr);
  std::vector<float> ent(ne), rel(nr);
  std::vector<uint8_t> excluded_e(ne, 0), excluded_r(nr, 0), type_e(ne, 0), type_r(nr, 0);
  QueryScratch q;
  for (const Triple& x : test) {
    // (h, r, ?)
    {
      model.ScoreTails(x.h, x.r, ent.data());
      const auto& ex = exclude.Tails(x.h, x.r);
      for (EntityId e : ex) excluded_e[e] = 1;
      for (EntityId e : types.Range(x.r)) type_e[e] = 1;
      q.Clear();
      size_t answer = 0;
      for (EntityId e = 0; e < ne; ++e) {
        if (excluded_e[e] && e != x.t) continue;
        if (e == x.t) answer = q.ref.size();
        const Triple c{x.h, x.r, e};
        q.ref.push_back(static_cast<double>(reference.Count(c)));
        q.scores.push_back(ent[e]);
        q.freq.emplace_back(train_counts.Count(c), train_counts.TailMarginal(x.r, e));
        q.typed.push_back(type_e[e]);
      }
      Record(q, answer, &run.groups[x.r][static_cast<size_t>(QuerySide::kTail)]);
      for (EntityId e : ex) excluded_e[e] = 0;
      for (EntityId e : types.Range(x.r)) type_e[e] = 0;
    }
    // (?, r, t)
    {
      model.ScoreHeads(x.r, x.t, ent.data());
      const auto& ex = exclude.Heads(x.r, x.t);
      for (EntityId e : ex) excluded_e[e] = 1;
      for (EntityId e : types.Domain(x.r)) type_e[e] = 1;
      q.Clear();
      size_t answer = 0;
      for (EntityId e = 0; e < ne; ++e) {
        if (excluded_e[e] && e != x.h) continue;
        if (e == x.h) answer = q.ref.size();
        const Triple c{e, x.r, x.t};
        q.ref.push_back(static_cast<double>(reference.Count(c)));
        q.scores.push_back(ent[e]);
        q.freq.emplace_back(train_counts.Count(c), train_counts.HeadMarginal(e, x.r));
        q.typed.push_back(type_e[e]);
      }
      Record(q, answer, &run.groups[x.r][static_cast<size_t>(QuerySide::kHead)]);
      for (EntityId e : ex) excluded_e[e] = 0;
      for (EntityId e : types.Domain(x.r)) type_e[e] = 0;
    }
    // (h, ?, t)
    {
      model.ScoreRelations(x.h, x.t, rel.data());
      const auto& ex = exclude.Relations(x.h, x.t);
      for (RelationId r : ex) excluded_r[r] = 1;
      const std::vector<RelationId> typed = types.RelationsFor(x.h, x.t);
      for (RelationId r : typed) type_r[r] = 1;
      q.Clear();
      size_t answer = 0;
      for (RelationId r = 0; r < nr; ++r) {
        if (excluded_r[r] && r != x.r) continue;
        if (r == x.r) answer = q.ref.size();
        const Triple c{x.h, r, x.t};
        q.ref.push_back(static_cast<double>(reference.Count(c)));
        q.scores.push_back(rel[r]);
        q.freq.emplace_back(train_counts.Count(c), train_counts.RelationMarginal(r));
        q.typed.push_back(type_r[r]);
      }
      Record(q, answer, &run.groups[x.r][static_cast<size_t>(QuerySide::kRelation)]);
      for (RelationId r : ex) excluded_r[r] = 0;
      for (RelationId r : typed) type_r[r] = 0;
    }
  }
  return run;
}

ValidationStar EvaluateValidationStar(const Model& model, const Fold& fold,
                                      const TripleCounts& counts) {
  ValidationStar out;
  TripleCounts train_counts;
  train_counts.Add(fold.train);
  KnownTriples exclude;
  std::vector<Triple> known = train_counts.Distinct();
  for (const Triple& x : known) exclude.Add(x);
  // The reference: what validation data knows (training observations and
  // the validation triples' own counts); test triples are not in it.
  TripleCounts reference = train_counts;
  for (const Triple& x : fold.valid) {
    if (reference.Count(x) > 0) continue;
    const uint64_t c = counts.Count(x);
    reference.Add(x, c > 0 ? c : 1);
  }
  known.insert(known.end(), fold.valid.begin(), fold.valid.end());
  const AnswerTypes types(known, model.num_entities(), model.num_relations());
  const StarRun run = EvaluateStar(model, fold.valid, exclude, reference, train_counts, types);
  for (size_t s = 0; s < 3; ++s) {
    StarValues all;
    for (const auto& g : run.groups) all.Append(g[s]);
    out.mrr[s] = Mean(all.mrr[0]);
    out.hits5[s] = Mean(all.hits5[0]);
    out.queries = all.size();
    out.score += out.mrr[s] / 3.0;
  }
  return out;
}

namespace {
json ValidationJson(const ValidationStar& v) {
  json mrr, hits;
  for (QuerySide side : kQuerySides) {
    mrr[std::string(QuerySideKey(side))] = v.mrr[static_cast<size_t>(side)];
    hits[std::string(QuerySideKey(side))] = v.hits5[static_cast<size_t>(side)];
  }
  return {{"mrr", mrr}, {"hits5", hits}, {"queries", v.queries}, {"score", v.score}};
}
}  // namespace

Result<std::string> RunTripleGeneralization(const ExperimentData& data,
                                            const TripleGeneralizationOptions& options,
                                            const ModelTrainer& trainer) {
  return RunTripleGeneralization(data, options, std::vector<NamedTrainer>{{"", trainer}});
}

Result<std::string> RunTripleGeneralization(const ExperimentData& data,
                                            const TripleGeneralizationOptions& options,
                                            const std::vector<NamedTrainer>& settings) {
  if (settings.empty()) return Status::InvalidArgument("no training setting");
  std::vector<Fold> generated;
  const std::vector<Fold>* folds = &data.folds;
  std::string protocol = "published folds";
  if (options.folds != "published") {
    int k = 0;
    try {
      k = std::stoi(options.folds);
    } catch (...) {
      k = 0;
    }
    if (k < 2 || k > 100) return Status::InvalidArgument("--folds must be 'published' or 2..100");
    if (data.counts.distinct() < size_t(2 * k)) return Status::InvalidArgument("too few triples for the folds");
    generated = MakeTripleFolds(data.counts, static_cast<uint32_t>(k), options.fold_seed);
    folds = &generated;
    protocol = std::to_string(k) + " folds made from the whole data (MakeTripleFolds, seed " +
               std::to_string(options.fold_seed) + ")";
  }
  if (folds->empty()) return Status::InvalidArgument(data.name + ": no folds (is it env data?)");
  const size_t nfolds = options.max_folds ? std::min<size_t>(options.max_folds, folds->size()) : folds->size();
  const size_t ne = data.entities.size(), nr = data.relations.size();
  const AnswerTypes types(data.counts.Distinct(), ne, nr);

  // [relation][side] -> per-fold values; relation nr = all relations.
  std::vector<std::array<std::vector<StarValues>, 3>> groups(nr + 1);
  json fold_info = json::array();
  json selection = json::array();
  for (size_t f = 0; f < nfolds; ++f) {
    const Fold& fold = (*folds)[f];
    std::optional<Model> best;
    ValidationStar best_valid;
    size_t chosen = 0;
    json tried = json::array();
    for (size_t s = 0; s < settings.size(); ++s) {
      ROBOCSE_ASSIGN_OR_RETURN(Model m, settings[s].trainer(fold.train, fold.valid, ne, nr,
                                                            static_cast<uint32_t>(f)));
      if (m.num_entities() != ne || m.num_relations() != nr) {
        return Status::Internal("the trainer returned a model of the wrong size");
      }
      const ValidationStar v = EvaluateValidationStar(m, fold, data.counts);
      json jv = ValidationJson(v);
      jv["setting"] = settings[s].name;
      tried.push_back(std::move(jv));
      if (!best || v.score > best_valid.score) {
        best.emplace(std::move(m));
        best_valid = v;
        chosen = s;
      }
    }
    const Model& model = *best;
    selection.push_back({{"fold", f}, {"settings", tried}, {"chosen", chosen},
                         {"chosen_setting", settings[chosen].name}});
    KnownTriples exclude;
    TripleCounts train_counts;
    train_counts.Add(fold.train);
    for (const Triple& x : train_counts.Distinct()) exclude.Add(x);
    const StarRun run = EvaluateStar(model, fold.test, exclude, data.counts, train_counts, types);
    for (size_t s = 0; s < 3; ++s) {
      StarValues all;
      for (size_t r = 0; r < nr; ++r) {
        groups[r][s].push_back(run.groups[r][s]);
        all.Append(run.groups[r][s]);
      }
      groups[nr][s].push_back(std::move(all));
    }
    size_t unseen = 0;
    std::unordered_set<EntityId> seen;
    for (const Triple& x : fold.train) {
      seen.insert(x.h);
      seen.insert(x.t);
    }
    for (const Triple& x : fold.test) unseen += !seen.count(x.h) || !seen.count(x.t);
    fold_info.push_back({{"train_observations", fold.train.size()},
                         {"train_distinct", train_counts.distinct()},
                         {"valid", fold.valid.size()},
                         {"test", fold.test.size()},
                         {"test_with_entity_unseen_in_train", unseen},
                         {"validation", ValidationJson(best_valid)}});
  }
  json j;
  j["experiment"] = "triple-generalization";
  j["data"] = DataJson(data);
  j["protocol"] = protocol;
  j["folds"] = fold_info;
  if (settings.size() > 1) j["selection"] = selection;
  j["methods"] = kMethodNames;
  j["relations"] = RelationNames(data);
  j["definitions"] = MetricDefinitions();
  json out = json::array();
  for (size_t r = 0; r <= nr; ++r) {
    for (QuerySide side : kQuerySides) {
      json g = GroupJson(groups[r][static_cast<size_t>(side)]);
      if (g["queries"].get<size_t>() == 0) continue;
      g["relation"] = r == nr ? std::string("all") : data.relations.Name(static_cast<uint32_t>(r));
      g["side"] = QuerySideKey(side);
      g["side_name"] = QuerySideName(side);
      out.push_back(std::move(g));
    }
  }
  j["groups"] = out;
  return j.dump();
}

Result<std::string> RunEnvironmentGeneralization(const ExperimentData& data,
                                                 const EnvironmentGeneralizationOptions& options,
                                                 const ModelTrainer& trainer) {
  ROBOCSE_ASSIGN_OR_RETURN(EnvSplit split, MakeEnvFolds(data, options.folds, options.seed));
  const size_t ne = data.entities.size(), nr = data.relations.size();
  const AnswerTypes types(data.counts.Distinct(), ne, nr);
  std::vector<std::vector<Triple>> env_obs(data.env_names.size());
  for (size_t i = 0; i < data.observations.size(); ++i) {
    env_obs[data.observation_env[i]].push_back(data.observations[i]);
  }
  size_t max_train = SIZE_MAX;
  for (const EnvFold& f : split.folds) {
    for (const auto& t : f.train) max_train = std::min(max_train, t.size());
  }
  std::vector<uint32_t> rooms;
  for (uint32_t n : options.rooms) {
    if (n >= 1 && n <= max_train) rooms.push_back(n);
  }
  std::sort(rooms.begin(), rooms.end());
  rooms.erase(std::unique(rooms.begin(), rooms.end()), rooms.end());
  if (rooms.empty()) return Status::InvalidArgument("no room count within 1.." + std::to_string(max_train));
  const size_t nfolds = options.max_folds ? std::min<size_t>(options.max_folds, split.folds.size())
                                          : split.folds.size();
  // [N][relation or nr = all][side] -> per-fold values.
  std::vector<std::vector<std::array<std::vector<StarValues>, 3>>> groups(
      rooms.size(), std::vector<std::array<std::vector<StarValues>, 3>>(nr + 1));
  std::vector<std::vector<double>> novel(rooms.size());  // share of test triples unseen in training
  uint32_t run_index = 0;
  for (size_t f = 0; f < nfolds; ++f) {
    const EnvFold& fold = split.folds[f];
    TripleCounts test_ref, valid_counts;
    for (uint32_t e : fold.test) test_ref.Add(env_obs[e]);
    for (uint32_t e : fold.valid) valid_counts.Add(env_obs[e]);
    const std::vector<Triple> test = test_ref.Distinct();
    const std::vector<Triple> valid = valid_counts.Distinct();
    for (size_t ni = 0; ni < rooms.size(); ++ni) {
      std::vector<Triple> train;
      for (const auto& type_rooms : fold.train) {
        for (size_t i = 0; i < rooms[ni]; ++i) {
          const auto& obs = env_obs[type_rooms[i]];
          train.insert(train.end(), obs.begin(), obs.end());
        }
      }
      ROBOCSE_ASSIGN_OR_RETURN(Model model, trainer(train, valid, ne, nr, run_index++));
      TripleCounts train_counts;
      train_counts.Add(train);
      size_t unseen = 0;
      for (const Triple& x : test) unseen += train_counts.Count(x) == 0;
      novel[ni].push_back(test.empty() ? 0.0 : static_cast<double>(unseen) / static_cast<double>(test.size()));
      const StarRun run = EvaluateStar(model, test, KnownTriples(), test_ref, train_counts, types);
      for (size_t s = 0; s < 3; ++s) {
        StarValues all;
        for (size_t r = 0; r < nr; ++r) {
          groups[ni][r][s].push_back(run.groups[r][s]);
          all.Append(run.groups[r][s]);
        }
        groups[ni][nr][s].push_back(std::move(all));
      }
    }
  }
  json j;
  j["experiment"] = "environment-generalization";
  j["data"] = DataJson(data);
  j["room_types"] = split.types;
  j["rooms_per_type"] = split.rooms_per_type;
  j["train_rooms_per_type_max"] = max_train;
  j["folds"] = nfolds;
  j["methods"] = kMethodNames;
  j["relations"] = RelationNames(data);
  j["definitions"] = MetricDefinitions();
  j["definitions"]["macro"] = "per fold, the mean over relations of each relation's mean; then "
                              "mean and spread over folds (the paper's trend lines)";
  json trend = json::array();
  for (size_t ni = 0; ni < rooms.size(); ++ni) {
    json point;
    point["rooms"] = rooms[ni];
    point["test_triples_unseen_in_training"] = SummaryJson(Summarize(novel[ni]));
    json sides = json::object();
    for (QuerySide side : kQuerySides) {
      const size_t s = static_cast<size_t>(side);
      json js;
      js["micro"] = GroupJson(groups[ni][nr][s]);
      // Macro: per fold, mean over relations with queries.
      json macro = json::object();
      for (size_t m = 0; m < kNumMethods; ++m) {
        json jm;
        for (int metric = 0; metric < 2; ++metric) {
          std::vector<double> per_fold;
          for (size_t f = 0; f < nfolds; ++f) {
            std::vector<double> rel_means;
            for (size_t r = 0; r < nr; ++r) {
              const StarValues& v = groups[ni][r][s][f];
              const auto& xs = metric == 0 ? v.mrr[m] : v.hits5[m];
              if (!xs.empty()) rel_means.push_back(Mean(xs));
            }
            if (!rel_means.empty()) per_fold.push_back(Mean(rel_means));
          }
          json sj = SummaryJson(Summarize(per_fold));
          sj["per_run"] = per_fold;
          jm[metric == 0 ? "mrr" : "hits5"] = sj;
        }
        macro[kMethodNames[m]] = jm;
      }
      // Fold level on the macro values: robocse against each baseline.
      json mw = json::object();
      for (size_t m = 1; m < kNumMethods; ++m) {
        json jm;
        for (const char* key : {"mrr", "hits5"}) {
          const MannWhitney t =
              MannWhitneyU(macro["robocse"][key]["per_run"].get<std::vector<double>>(),
                           macro[kMethodNames[m]][key]["per_run"].get<std::vector<double>>());
          jm[key] = {{"u", t.u}, {"z", t.z}, {"p", t.p}, {"exact", t.exact}};
        }
        mw[kMethodNames[m]] = jm;
      }
      macro["mann_whitney"] = mw;
      js["macro"] = macro;
      js["side_name"] = QuerySideName(side);
      sides[std::string(QuerySideKey(side))] = js;
    }
    point["sides"] = sides;
    trend.push_back(std::move(point));
  }
  j["trend"] = trend;
  return j.dump();
}

size_t AllocatedBytes() {
#if defined(__GLIBC__) && (__GLIBC__ > 2 || (__GLIBC__ == 2 && __GLIBC_MINOR__ >= 33))
  const struct mallinfo2 mi = mallinfo2();
  return mi.uordblks + mi.hblkhd;
#else
  return 0;
#endif
}

size_t ResidentBytes() {
  std::ifstream in("/proc/self/statm");
  size_t pages = 0, resident = 0;
  if (!(in >> pages >> resident)) return 0;
  return resident * static_cast<size_t>(sysconf(_SC_PAGESIZE));
}

Result<std::string> RunMemory(const ExperimentData& data, const MemoryOptions& options) {
  struct Row {
    std::string label;
    size_t entities, relations;
    bool with_snapshot;
  };
  std::vector<Row> rows;
  rows.push_back({data.name, data.entities.size(), data.relations.size(), true});
  for (size_t n : options.scale_entities) rows.push_back({"synthetic", n, data.relations.size(), false});
  json out = json::array();
  for (uint32_t dim : options.dims) {
    for (const Row& row : rows) {
      ModelOptions mo;
      mo.dim = dim;
      const int64_t heap0 = static_cast<int64_t>(AllocatedBytes());
      const int64_t rss0 = static_cast<int64_t>(ResidentBytes());
      auto model = Model::Create(mo, row.entities, row.relations, 1);
      if (!model.ok()) return model.status();
      const int64_t heap1 = static_cast<int64_t>(AllocatedBytes());
      const int64_t rss1 = static_cast<int64_t>(ResidentBytes());
      json j = {{"label", row.label},
                {"entities", row.entities},
                {"relations", row.relations},
                {"dim", dim},
                {"paper_formula_bytes", (row.entities + row.relations) * size_t{dim} * 8},
                {"float32_formula_bytes", (row.entities + row.relations) * size_t{dim} * 4},
                {"parameter_bytes", model->ParameterBytes()},
                {"model_heap_bytes", heap1 - heap0},
                {"model_rss_bytes", rss1 - rss0}};
      if (row.with_snapshot && options.hold_snapshot) {
        const int64_t h0 = static_cast<int64_t>(AllocatedBytes());
        const int64_t r0 = static_cast<int64_t>(ResidentBytes());
        std::shared_ptr<const void> held = options.hold_snapshot(data, *model);
        const int64_t h1 = static_cast<int64_t>(AllocatedBytes());
        const int64_t r1 = static_cast<int64_t>(ResidentBytes());
        if (held) {
          j["snapshot_heap_bytes"] = h1 - h0;
          j["snapshot_rss_bytes"] = r1 - r0;
        }
      }
      out.push_back(std::move(j));
    }
  }
  json j;
  j["experiment"] = "memory";
  j["data"] = DataJson(data);
  j["rows"] = out;
  j["definitions"] = {
      {"paper_formula_bytes", "(|E| + |R|) x d x 8, the paper's formula (8-byte numbers)"},
      {"float32_formula_bytes", "(|E| + |R|) x d x 4: our parameters are 4-byte floats"},
      {"model_heap_bytes", "growth of the heap bytes in use (glibc mallinfo2: arena in use + "
                           "mmapped) while a freshly built Model is held"},
      {"model_rss_bytes", "growth of the resident set (/proc/self/statm) over the same window; "
                          "page-granular, and 0 when the allocator reuses resident memory"},
      {"snapshot_heap_bytes", "heap growth while a Snapshot decoded from the model's snapshot "
                              "file (model + vocabularies + metadata) is held"}};
  return j.dump();
}

}  // namespace robocse
