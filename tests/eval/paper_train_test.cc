// The training options the paper experiments select among: 1-vs-all's
// relation queries (SgdOptions::relation_softmax) and the selection of a
// setting per fold on validation data (RunTripleGeneralization with
// NamedTrainer settings, EvaluateValidationStar).
#include <unistd.h>

#include <catch2/catch.hpp>
#include <cmath>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <nlohmann/json.hpp>
#include <string>
#include <vector>

#include "robocse/experiments.h"
#include "robocse/train.h"
#include "temp_dir.h"

using namespace robocse;
using json = nlohmann::json;

namespace {

double LogSumExpMinus(const std::vector<float>& s, uint32_t answer) {
  double mx = s[0];
  for (float x : s) mx = std::max(mx, double{x});
  double sum = 0;
  for (float x : s) sum += std::exp(double{x} - mx);
  return std::log(sum) + mx - double{s[answer]};
}

// The 1-vs-all objective of one batch, by the model's own scoring:
// sum over positives of CE(tail) + CE(head) + w CE(relation).
double Objective(const Model& m, const std::vector<Triple>& batch, float w) {
  std::vector<float> ent(m.num_entities()), rel(m.num_relations());
  double loss = 0;
  for (const Triple& x : batch) {
    m.ScoreTails(x.h, x.r, ent.data());
    loss += LogSumExpMinus(ent, x.t);
    m.ScoreHeads(x.r, x.t, ent.data());
    loss += LogSumExpMinus(ent, x.h);
    if (w > 0) {
      m.ScoreRelations(x.h, x.t, rel.data());
      loss += w * LogSumExpMinus(rel, x.r);
    }
  }
  return loss;
}

}  // namespace

TEST_CASE("1-vs-all relation queries: the step follows the objective's gradient", "[paper][train]") {
  // candidates = 1 takes the sampled-softmax path; the batch's own
  // entities are then every entity, so its objective is the full one.
  for (uint32_t candidates : {0u, 1u})
  for (ModelKind kind : {ModelKind::kAnalogy, ModelKind::kDistMult, ModelKind::kComplEx}) {
    ModelOptions mo;
    mo.kind = kind;
    mo.dim = 6;
    mo.init_scale = 0.5f;
    auto created = Model::Create(mo, 5, 3, 7);
    REQUIRE(created.ok());
    Model model = std::move(*created);
    const std::vector<Triple> batch = {{0, 1, 2}, {3, 2, 4}, {1, 0, 3}};
    SgdOptions o;
    o.mode = TrainMode::kOneVsAll;
    o.l2 = 0;
    o.relation_softmax = 2.0f;
    o.learning_rate = 1e-4f;
    o.candidates = candidates;
    const double before = Objective(model, batch, o.relation_softmax);
    // Central differences of the objective for every parameter.
    std::vector<float*> params;
    for (EntityId e = 0; e < 5; ++e) {
      for (uint32_t j = 0; j < mo.dim; ++j) params.push_back(model.entity(e) + j);
    }
    for (RelationId r = 0; r < 3; ++r) {
      for (uint32_t j = 0; j < mo.dim; ++j) params.push_back(model.relation(r) + j);
    }
    std::vector<double> grad;
    for (float* p : params) {
      const float x = *p;
      *p = x + 1e-3f;
      const double up = Objective(model, batch, o.relation_softmax);
      *p = x - 1e-3f;
      const double down = Objective(model, batch, o.relation_softmax);
      *p = x;
      grad.push_back((up - down) / 2e-3);
    }
    std::vector<float> old_values;
    for (float* p : params) old_values.push_back(*p);
    Model copy = model;
    AdaGradState g(model);
    SgdWorker worker(1);
    const StepStats stats = worker.Step(o, nullptr, batch.data(), batch.size(), &model, &g);
    CHECK(stats.loss == Approx(before).epsilon(1e-4));
    // AdaGrad's first step moves each parameter by about -lr sign(g).
    size_t checked = 0;
    for (size_t i = 0; i < params.size(); ++i) {
      if (std::fabs(grad[i]) < 1e-2) continue;
      const double moved = double{*params[i]} - double{old_values[i]};
      CHECK(moved * grad[i] < 0);
      ++checked;
    }
    CHECK(checked > params.size() / 2);
    // Without relation queries the relation gradient differs: the option
    // does change the step.
    SgdOptions off = o;
    off.relation_softmax = 0;
    AdaGradState g2(copy);
    SgdWorker worker2(1);
    worker2.Step(off, nullptr, batch.data(), batch.size(), &copy, &g2);
    bool differs = false;
    for (RelationId r = 0; r < 3; ++r) {
      for (uint32_t j = 0; j < mo.dim; ++j) differs |= copy.relation(r)[j] != model.relation(r)[j];
    }
    CHECK(differs);
  }
}

TEST_CASE("1-vs-all relation queries: training fits which relation links two entities",
          "[paper][train]") {
  // Three relations over disjoint tail types: entities 0..9 objects,
  // 10..12 places (rel 0), 13..15 materials (rel 1), 16..18 affordances
  // (rel 2). Full and sampled softmax.
  std::vector<Triple> train;
  for (EntityId h = 0; h < 10; ++h) {
    for (RelationId r = 0; r < 3; ++r) train.push_back({h, r, EntityId(10 + 3 * r + (h % 3))});
  }
  for (uint32_t candidates : {0u, 4u}) {
    TrainOptions o;
    o.model.dim = 16;
    o.sgd.mode = TrainMode::kOneVsAll;
    o.sgd.l2 = 0;
    o.sgd.relation_softmax = 1.0f;
    o.sgd.candidates = candidates;
    o.epochs = 200;
    o.batch_size = 8;
    o.eval_every = 0;
    auto r = TrainOffline(train, {}, nullptr, 19, 3, o);
    REQUIRE(r.ok());
    std::vector<float> rel(3);
    size_t right = 0;
    for (const Triple& x : train) {
      r->model.ScoreRelations(x.h, x.t, rel.data());
      right += rel[x.r] > rel[(x.r + 1) % 3] && rel[x.r] > rel[(x.r + 2) % 3];
    }
    CHECK(right == train.size());
  }
}

TEST_CASE("triple generalization selects a setting per fold on validation data", "[paper][train]") {
  auto d = LoadExperimentData(std::string(ROBOCSE_DATA_DIR) + "/robocse-thor-icra2019");
  REQUIRE(d.ok());
  auto trained = [](uint32_t epochs) -> ModelTrainer {
    return [epochs](const std::vector<Triple>& train, const std::vector<Triple>&, size_t ne,
                    size_t nr, uint32_t run) -> Result<Model> {
      TrainOptions o;
      o.model.dim = 16;
      o.sgd.mode = TrainMode::kOneVsAll;
      o.sgd.relation_softmax = 1.0f;
      o.epochs = epochs;
      o.eval_every = 0;
      o.seed = 1 + run;
      ROBOCSE_ASSIGN_OR_RETURN(TrainResult r, TrainOffline(train, {}, nullptr, ne, nr, o));
      return std::move(r.model);
    };
  };
  ModelTrainer untrained = [](const std::vector<Triple>&, const std::vector<Triple>&, size_t ne,
                              size_t nr, uint32_t run) -> Result<Model> {
    ModelOptions mo;
    mo.dim = 16;
    return Model::Create(mo, ne, nr, 1 + run);
  };
  TripleGeneralizationOptions o;
  o.max_folds = 1;
  const std::vector<NamedTrainer> settings = {{"untrained", untrained}, {"trained", trained(20)}};
  auto text = RunTripleGeneralization(*d, o, settings);
  REQUIRE(text.ok());
  const json j = json::parse(*text);
  REQUIRE(j.contains("selection"));
  REQUIRE(j["selection"].size() == 1);
  const json& sel = j["selection"][0];
  CHECK(sel["chosen_setting"] == "trained");
  REQUIRE(sel["settings"].size() == 2);
  CHECK(sel["settings"][1]["score"].get<double>() > sel["settings"][0]["score"].get<double>());
  CHECK(j["folds"][0]["validation"]["score"].get<double>() ==
        Approx(sel["settings"][1]["score"].get<double>()));
  // One setting: no selection block, the validation metrics still reported.
  auto single = RunTripleGeneralization(*d, o, trained(2));
  REQUIRE(single.ok());
  const json js = json::parse(*single);
  CHECK_FALSE(js.contains("selection"));
  CHECK(js["folds"][0]["validation"]["queries"] == 35);
  CHECK(RunTripleGeneralization(*d, o, std::vector<NamedTrainer>{}).status().code() ==
        StatusCode::kInvalidArgument);
}

TEST_CASE("validation metrics are blind to the test triples", "[paper][train]") {
  auto d = LoadExperimentData(std::string(ROBOCSE_DATA_DIR) + "/robocse-thor-icra2019");
  REQUIRE(d.ok());
  const Fold& fold = d->folds[0];
  TrainOptions o;
  o.model.dim = 16;
  o.epochs = 5;
  o.eval_every = 0;
  auto r = TrainOffline(fold.train, {}, nullptr, d->entities.size(), d->relations.size(), o);
  REQUIRE(r.ok());
  const ValidationStar a = EvaluateValidationStar(r->model, fold, d->counts);
  // The same fold with other test triples, and counts without the test
  // triples: the same validation metrics.
  Fold other = fold;
  other.test.clear();
  TripleCounts no_test;
  for (const Triple& x : d->counts.Distinct()) {
    bool is_test = false;
    for (const Triple& y : fold.test) is_test |= x == y;
    if (!is_test) no_test.Add(x, d->counts.Count(x));
  }
  const ValidationStar b = EvaluateValidationStar(r->model, other, no_test);
  CHECK(a.queries == fold.valid.size());
  for (size_t s = 0; s < 3; ++s) {
    CHECK(a.mrr[s] == b.mrr[s]);
    CHECK(a.hits5[s] == b.hits5[s]);
    CHECK(a.mrr[s] > 0.0);
    CHECK(a.mrr[s] <= 1.0);
  }
  CHECK(a.score == Approx((a.mrr[0] + a.mrr[1] + a.mrr[2]) / 3));
}

TEST_CASE("robocse experiment triple-generalization --grid selects on validation", "[paper][train]") {
  const robocse::testing::TempDir tmp("paper-grid");
  const std::string& out = tmp.path();
  const std::string cmd = std::string(ROBOCSE_BIN_DIR) +
                          "/robocse experiment triple-generalization --data " + ROBOCSE_DATA_DIR +
                          "/robocse-thor-icra2019 --out " + out +
                          " --max-folds 1 --dim 8 --epochs 2 --mode 1vsall --relation-softmax 1"
                          " --grid n3=0,0.01 --grid l2=0,0.001 --quiet --json > /dev/null";
  REQUIRE(std::system(cmd.c_str()) == 0);
  std::ifstream f(out + "/results.json");
  const json j = json::parse(f);
  REQUIRE(j["selection"].size() == 1);
  const json& tried = j["selection"][0]["settings"];
  REQUIRE(tried.size() == 4);
  CHECK(tried[0]["setting"] == "n3=0 l2=0");
  CHECK(tried[3]["setting"] == "n3=0.01 l2=0.001");
  CHECK(j["runs"].size() == 4);
  CHECK(j["settings"]["relation_softmax"].get<double>() == 1.0);
  const std::string bad = std::string(ROBOCSE_BIN_DIR) +
                          "/robocse experiment triple-generalization --data " + ROBOCSE_DATA_DIR +
                          "/robocse-thor-icra2019 --out " + out + " --grid bogus=1 --quiet 2>/dev/null";
  CHECK(std::system(bad.c_str()) != 0);
}
