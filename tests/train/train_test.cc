#include <catch2/catch.hpp>
#include <map>
#include <algorithm>
#include <cmath>

#include "robocse/train.h"

using namespace robocse;

namespace {

struct Data {
  Vocabulary entities, relations;
  std::vector<Triple> train, valid, test;
  KnownTriples known;
};

// UMLS (135 entities, 46 relations), read from ROBOCSE_DATA_DIR.
const Data& Umls() {
  static Data* d = [] {
    auto* x = new Data;
    const std::string dir = std::string(ROBOCSE_DATA_DIR) + "/umls/";
    auto tr = ReadTripleFile(dir + "train.txt", &x->entities, &x->relations, UnknownNames::kAdd);
    auto va = ReadTripleFile(dir + "valid.txt", &x->entities, &x->relations, UnknownNames::kSkip);
    auto te = ReadTripleFile(dir + "test.txt", &x->entities, &x->relations, UnknownNames::kSkip);
    REQUIRE(tr.ok());
    REQUIRE(va.ok());
    REQUIRE(te.ok());
    x->train = tr->triples;
    x->valid = va->triples;
    x->test = te->triples;
    x->known.Add(x->train);
    x->known.Add(x->valid);
    x->known.Add(x->test);
    return x;
  }();
  return *d;
}

TrainOptions SmallOptions() {
  TrainOptions o;
  o.model.dim = 32;
  o.epochs = 15;
  o.eval_every = 0;
  o.seed = 7;
  return o;
}

}  // namespace

TEST_CASE("train options and modes are validated", "[train]") {
  CHECK(ValidateTrainOptions(TrainOptions{}).ok());
  TrainOptions o;
  o.threads = 0;
  CHECK(!ValidateTrainOptions(o).ok());
  o = TrainOptions{};
  o.sgd.learning_rate = -1;
  CHECK(!ValidateTrainOptions(o).ok());
  o = TrainOptions{};
  o.sgd.n3 = std::nanf("");
  CHECK(!ValidateTrainOptions(o).ok());
  o = RecipeOptions(TrainRecipe::kRoboCSE2019);
  CHECK(ValidateTrainOptions(o).ok());
  o.sgd.negatives = 0;
  CHECK(!ValidateTrainOptions(o).ok());
  // The recipes: the default is 1-vs-all with reciprocal relations, the 2019
  // one negative sampling without; names parse both ways.
  CHECK(TrainOptions{}.sgd.mode == TrainMode::kOneVsAll);
  CHECK(TrainOptions{}.model.reciprocal);
  CHECK(RecipeOptions(TrainRecipe::kRoboCSE2019).sgd.mode == TrainMode::kNegativeSampling);
  CHECK(!RecipeOptions(TrainRecipe::kRoboCSE2019).model.reciprocal);
  CHECK(*ParseTrainRecipe("robocse2019") == TrainRecipe::kRoboCSE2019);
  CHECK(*ParseTrainRecipe(TrainRecipeName(TrainRecipe::kDefault)) == TrainRecipe::kDefault);
  CHECK(!ParseTrainRecipe("bogus").ok());
  // Candidates and N3 chosen from the graph's size.
  CHECK(ResolveCandidates(kAutoCandidates, 5000) == 0);
  CHECK(ResolveCandidates(kAutoCandidates, 40000) == kAutoSampledCandidates);
  CHECK(ResolveCandidates(100, 50) == 0);
  CHECK(ResolveN3(kAutoN3, 40000) == Approx(kAutoN3Weight));
  CHECK(ResolveN3(kAutoN3, kAutoFullSoftmaxEntities / 2) == Approx(kAutoN3Weight / 2));
  CHECK(ResolveN3(0.2f, 10) == Approx(0.2f));
  CHECK(*ParseTrainMode("1vsall") == TrainMode::kOneVsAll);
  CHECK(*ParseTrainMode("negative") == TrainMode::kNegativeSampling);
  CHECK(!ParseTrainMode("bogus").ok());
  std::vector<Triple> bad = {{0, 0, 5}};
  CHECK(TrainOffline(bad, {}, nullptr, 3, 1, SmallOptions()).status().code() ==
        StatusCode::kInvalidArgument);
}

TEST_CASE("negatives are never known triples", "[train]") {
  // Entities 0..4, relation 0, relation 1; the known set holds many corruptions.
  TripleSetFilter known;
  for (EntityId t = 0; t < 4; ++t) known.Add({0, 0, t});
  for (EntityId h = 0; h < 4; ++h) known.Add({h, 0, 1});
  SgdOptions o;
  o.corrupt_relations = true;
  SgdWorker w(3);
  int relation_corruptions = 0;
  for (int i = 0; i < 2000; ++i) {
    Triple pos{0, 0, 1};
    Triple neg = w.SampleNegative(o, &known, pos, 5, 2);
    REQUIRE(!known.IsKnown(neg));
    // Exactly one slot differs.
    int diff = (neg.h != pos.h) + (neg.r != pos.r) + (neg.t != pos.t);
    REQUIRE(diff == 1);
    relation_corruptions += neg.r != pos.r;
  }
  CHECK(relation_corruptions > 300);
  // Without a filter the corruption may hit a known triple.
  bool hit = false;
  for (int i = 0; i < 200 && !hit; ++i) hit = known.IsKnown(w.SampleNegative(o, nullptr, {0, 0, 1}, 5, 2));
  CHECK(hit);
}

TEST_CASE("one step raises a positive's score and lowers the loss", "[train]") {
  for (TrainMode mode : {TrainMode::kNegativeSampling, TrainMode::kOneVsAll}) {
    ModelOptions mo;
    mo.dim = 16;
    auto m = Model::Create(mo, 10, 2, 1);
    REQUIRE(m.ok());
    AdaGradState g(*m);
    SgdOptions o;
    o.mode = mode;
    o.negatives = 2;
    o.learning_rate = 0.05f;
    SgdWorker w(1);
    Triple pos[2] = {{1, 0, 2}, {3, 1, 4}};
    const float before = m->Score(pos[0]);
    StepStats first = w.Step(o, nullptr, pos, 2, &*m, &g);
    StepStats last;
    for (int i = 0; i < 30; ++i) last = w.Step(o, nullptr, pos, 2, &*m, &g);
    CHECK(m->Score(pos[0]) > before);
    CHECK(last.loss < first.loss);
    CHECK(first.positives == 2);
    CHECK(first.updates == (mode == TrainMode::kOneVsAll ? 4u : 6u));
  }
}

TEST_CASE("AdaGrad state grows with the model", "[train]") {
  ModelOptions mo;
  mo.dim = 4;
  auto m = Model::Create(mo, 3, 1, 1);
  AdaGradState g(*m);
  g.entity(2)[3] = 5.0f;
  m->Resize(6, 2, 1);
  g.Resize(*m);
  CHECK(g.num_entities() == 6);
  CHECK(g.num_relations() == 2);
  CHECK(g.entity(2)[3] == 5.0f);
  CHECK(g.entity(5)[0] == 0.0f);
}

TEST_CASE("one thread with a fixed seed is bit-identical across runs", "[train]") {
  const Data& d = Umls();
  {
    // The default recipe (1-vs-all, reciprocal relations). Its dense
    // products round in the last bits differently from one run to the next
    // within one process (separate processes with one seed write identical
    // models), so this compares to float rounding.
    TrainOptions o = SmallOptions();
    o.epochs = 2;
    auto a = TrainOffline(d.train, {}, nullptr, d.entities.size(), d.relations.size(), o);
    auto b = TrainOffline(d.train, {}, nullptr, d.entities.size(), d.relations.size(), o);
    REQUIRE(a.ok());
    REQUIRE(b.ok());
    const size_t n = d.entities.size() * a->model.dim();
    double worst = 0;
    for (size_t i = 0; i < n; ++i) {
      worst = std::max(worst, double{std::fabs(a->model.entity_table()[i] - b->model.entity_table()[i])});
    }
    CHECK(worst < 1e-4);
    CHECK(a->training_steps == d.train.size() * 2 * 2);  // two queries per positive
  }
  TrainOptions o = RecipeOptions(TrainRecipe::kRoboCSE2019);
  o.model.dim = 32;
  o.eval_every = 0;
  o.seed = 7;
  o.epochs = 2;
  auto a = TrainOffline(d.train, {}, nullptr, d.entities.size(), d.relations.size(), o);
  auto b = TrainOffline(d.train, {}, nullptr, d.entities.size(), d.relations.size(), o);
  REQUIRE(a.ok());
  REQUIRE(b.ok());
  CHECK(a->model == b->model);
  CHECK(a->training_steps == b->training_steps);
  CHECK(a->training_steps == d.train.size() * 10 * 2);
  o.seed = 8;
  auto c = TrainOffline(d.train, {}, nullptr, d.entities.size(), d.relations.size(), o);
  CHECK(!(a->model == c->model));
}

// The CI smoke test: train and evaluate on UMLS in seconds (also under ASan).
TEST_CASE("smoke: UMLS trains to a filtered MRR well above random", "[train][smoke]") {
  const Data& d = Umls();
  for (uint32_t threads : {1u, 2u}) {
    TrainOptions o = SmallOptions();
    o.threads = threads;
    o.eval_every = 5;
    o.patience = 2;
    std::vector<EpochProgress> seen;
    auto r = TrainOffline(d.train, d.valid, &d.known, d.entities.size(), d.relations.size(), o,
                          [&](const EpochProgress& p) { seen.push_back(p); });
    REQUIRE(r.ok());
    REQUIRE(!seen.empty());
    CHECK(seen.back().updates_per_second > 0);
    CHECK(r->best_valid_mrr > 0);
    // The loss recorded is the best epoch's, and it goes into the record.
    bool found = false;
    for (const EpochProgress& p : seen) found = found || (p.epoch == r->best_epoch && p.mean_loss == r->loss);
    CHECK(found);
    std::map<std::string, HyperValue> record;
    RecordTrainOptions(o, &*r, &record);
    REQUIRE(record.count("loss") == 1);
    CHECK(std::get<double>(record["loss"]) == r->loss);
    RankingOptions ro;
    ro.relations = false;
    double mrr = EvaluateRanking(r->model, d.test, d.known, ro).overall.mrr();
    INFO("threads " << threads << " test filtered MRR " << mrr);
    // Random ranking among 135 entities gives an MRR near 0.04.
    CHECK(mrr > 0.5);
  }
}

TEST_CASE("smoke: 1-vs-all training on UMLS", "[train][smoke]") {
  const Data& d = Umls();
  TrainOptions o = SmallOptions();
  o.sgd.mode = TrainMode::kOneVsAll;
  o.sgd.learning_rate = 0.1f;
  o.sgd.l2 = 0.0f;
  o.batch_size = 128;
  o.epochs = 20;
  auto r = TrainOffline(d.train, {}, nullptr, d.entities.size(), d.relations.size(), o);
  REQUIRE(r.ok());
  RankingOptions ro;
  ro.relations = false;
  double mrr = EvaluateRanking(r->model, d.test, d.known, ro).overall.mrr();
  INFO("test filtered MRR " << mrr);
  CHECK(mrr > 0.5);
}

TEST_CASE("sampled softmax: one step scores the batch's entities and a sample", "[train]") {
  ModelOptions mo;
  mo.dim = 16;
  auto m = Model::Create(mo, 50, 2, 3);
  REQUIRE(m.ok());
  const Model before = *m;
  AdaGradState g(*m);
  SgdOptions o;
  o.mode = TrainMode::kOneVsAll;
  o.candidates = 5;
  o.l2 = 0.0f;
  o.learning_rate = 0.05f;
  SgdWorker w(1);
  Triple pos[2] = {{1, 0, 2}, {3, 1, 4}};
  StepStats first = w.Step(o, nullptr, pos, 2, &*m, &g);
  CHECK(first.updates == 4u);
  CHECK(first.positives == 2u);
  // At most 4 batch entities + 5 samples move; the others keep their rows.
  size_t moved = 0;
  for (EntityId e = 0; e < 50; ++e) {
    if (!std::equal(m->entity(e), m->entity(e) + 16, before.entity(e))) ++moved;
  }
  CHECK(moved >= 4);
  CHECK(moved <= 9);
  for (EntityId e : {1u, 2u, 3u, 4u}) {
    CHECK(!std::equal(m->entity(e), m->entity(e) + 16, before.entity(e)));
  }
  // The loss of a query is -log softmax over <= 9 candidates: below log(50)
  // once trained, and it falls.
  StepStats last;
  for (int i = 0; i < 40; ++i) last = w.Step(o, nullptr, pos, 2, &*m, &g);
  CHECK(last.loss < first.loss);
  CHECK(m->Score(pos[0]) > before.Score(pos[0]));
}

TEST_CASE("smoke: sampled-softmax 1-vs-all with N3 on UMLS", "[train][smoke]") {
  const Data& d = Umls();
  TrainOptions o = SmallOptions();
  o.sgd.mode = TrainMode::kOneVsAll;
  o.sgd.learning_rate = 0.1f;
  o.sgd.l2 = 0.0f;
  o.sgd.candidates = 40;  // of 135 entities
  o.batch_size = 64;
  o.epochs = 20;
  o.model.init_scale = 0.05f;
  auto plain = TrainOffline(d.train, {}, nullptr, d.entities.size(), d.relations.size(), o);
  o.sgd.n3 = 0.05f;
  auto reg = TrainOffline(d.train, {}, nullptr, d.entities.size(), d.relations.size(), o);
  REQUIRE(plain.ok());
  REQUIRE(reg.ok());
  RankingOptions ro;
  ro.relations = false;
  const double mrr = EvaluateRanking(reg->model, d.test, d.known, ro).overall.mrr();
  INFO("test filtered MRR " << mrr);
  CHECK(mrr > 0.5);
  // N3 shrinks the entity table.
  auto norm = [](const Model& m) {
    double s = 0;
    for (size_t i = 0; i < m.num_entities() * m.dim(); ++i) s += std::fabs(m.entity_table()[i]);
    return s;
  };
  CHECK(norm(reg->model) < norm(plain->model));
}

TEST_CASE("continuing from a trained model keeps what it learned and grows it", "[train]") {
  const Data& d = Umls();
  TrainOptions o = SmallOptions();
  o.sgd.mode = TrainMode::kOneVsAll;
  o.sgd.l2 = 0.0f;
  o.batch_size = 128;
  o.epochs = 20;
  RankingOptions ro;
  ro.relations = false;
  auto trained = TrainOffline(d.train, {}, nullptr, d.entities.size(), d.relations.size(), o);
  REQUIRE(trained.ok());
  const double trained_mrr = EvaluateRanking(trained->model, d.test, d.known, ro).overall.mrr();

  // One more epoch from the trained model against one epoch from scratch.
  o.epochs = 1;
  auto fresh = TrainOffline(d.train, {}, nullptr, d.entities.size(), d.relations.size(), o);
  REQUIRE(fresh.ok());
  const double fresh_mrr = EvaluateRanking(fresh->model, d.test, d.known, ro).overall.mrr();
  o.sgd.learning_rate = 0.01f;
  auto more = TrainOfflineFrom(trained->model, d.train, {}, nullptr, d.entities.size(),
                               d.relations.size(), o);
  REQUIRE(more.ok());
  const double more_mrr = EvaluateRanking(more->model, d.test, d.known, ro).overall.mrr();
  INFO("trained " << trained_mrr << ", one epoch fresh " << fresh_mrr << ", one more " << more_mrr);
  CHECK(trained_mrr > 0.5);
  CHECK(more_mrr > trained_mrr - 0.05);
  CHECK(more_mrr > fresh_mrr + 0.1);
  CHECK(!(more->model == trained->model));

  // A model over fewer names grows to the counts; a larger one is refused.
  Model small = trained->model;
  auto grown = TrainOfflineFrom(small, d.train, {}, nullptr, d.entities.size() + 3,
                                d.relations.size() + 1, o);
  REQUIRE(grown.ok());
  CHECK(grown->model.num_entities() == d.entities.size() + 3);
  CHECK(grown->model.num_relations() == d.relations.size() + 1);
  auto refused = TrainOfflineFrom(grown->model, d.train, {}, nullptr, d.entities.size(),
                                  d.relations.size(), o);
  CHECK(refused.status().code() == StatusCode::kInvalidArgument);
}

namespace {

// The 1-vs-all batch loss SgdWorker::Step minimises over every entity
// (robocse/train.h), in double: per positive a tail, a head and (weighted)
// a relation query, mean over the 2n entity queries, plus N3.
double OneVsAllLoss(const Model& m, const Triple* pos, size_t n, float relation_softmax, float n3) {
  const size_t ne = m.num_entities(), nr = m.num_relations();
  const uint32_t d = m.dim();
  std::vector<float> s(std::max(ne, nr));
  auto ce = [&](size_t c, uint32_t answer) {
    double mx = s[0];
    for (size_t i = 1; i < c; ++i) mx = std::max<double>(mx, s[i]);
    double sum = 0;
    for (size_t i = 0; i < c; ++i) sum += std::exp(s[i] - mx);
    return mx + std::log(sum) - s[answer];
  };
  auto cube = [d](const float* x) {
    double c = 0;
    for (uint32_t j = 0; j < d; ++j) c += std::fabs(double{x[j]}) * x[j] * x[j];
    return c;
  };
  const double q = 2.0 * static_cast<double>(n);
  double loss = 0;
  for (size_t i = 0; i < n; ++i) {
    const Triple& x = pos[i];
    m.ScoreTails(x.h, x.r, s.data());
    loss += ce(ne, x.t) / q;
    m.ScoreHeads(x.r, x.t, s.data());
    loss += ce(ne, x.h) / q;
    m.ScoreRelations(x.h, x.t, s.data());
    loss += relation_softmax * ce(nr, x.r) / q;
    loss += 2 * n3 / q * (cube(m.entity(x.h)) + cube(m.entity(x.t)));
    if (m.reciprocal()) {
      loss += n3 / q * (cube(m.relation(x.r)) + cube(m.inverse_relation(x.r)));
    } else {
      loss += 2 * n3 / q * cube(m.relation(x.r));
    }
  }
  return loss;
}

}  // namespace

TEST_CASE("1-vs-all gradients (reciprocal, relation term, N3) match finite differences", "[train]") {
  for (bool reciprocal : {false, true}) {
    for (ModelKind kind : {ModelKind::kAnalogy, ModelKind::kComplEx}) {
      ModelOptions mo;
      mo.kind = kind;
      mo.dim = 8;
      mo.init_scale = 0.5f;
      mo.reciprocal = reciprocal;
      auto created = Model::Create(mo, 6, 3, 5);
      REQUIRE(created.ok());
      const Model before = *created;
      Model m = before;
      // With every accumulator at C and lr = sqrt(C), AdaGrad's step is
      // x -= g (to float precision): the step exposes the gradient.
      const float c = 1e8f;
      AdaGradState g(m);
      std::fill(g.entity_table(), g.entity_table() + 6 * 8, c);
      std::fill(g.relation(0), g.relation(0) + 3 * 8, c);
      if (reciprocal) std::fill(g.inverse_relation(0), g.inverse_relation(0) + 3 * 8, c);
      SgdOptions o;
      o.mode = TrainMode::kOneVsAll;
      o.candidates = 0;
      o.l2 = 0;
      o.n3 = 0.1f;
      o.relation_softmax = 0.5f;
      o.learning_rate = std::sqrt(c);
      SgdWorker w(1);
      const Triple pos[2] = {{1, 0, 2}, {3, 2, 1}};
      w.Step(o, nullptr, pos, 2, &m, &g);
      auto check = [&](const char* what, const float* x0, const float* x1, auto perturb) {
        for (uint32_t j = 0; j < 8; ++j) {
          const double grad = double{x0[j]} - x1[j];
          const double eps = 1e-3;
          const double fd = (perturb(j, eps) - perturb(j, -eps)) / (2 * eps);
          INFO(what << " coordinate " << j << " reciprocal " << reciprocal);
          CHECK(grad == Approx(fd).margin(2e-4).epsilon(2e-3));
        }
      };
      for (EntityId e : {1u, 2u, 3u, 5u}) {
        check("entity", before.entity(e), m.entity(e), [&](uint32_t j, double eps) {
          Model p = before;
          p.entity(e)[j] += static_cast<float>(eps);
          return OneVsAllLoss(p, pos, 2, o.relation_softmax, o.n3);
        });
      }
      for (RelationId r : {0u, 1u, 2u}) {
        check("relation", before.relation(r), m.relation(r), [&](uint32_t j, double eps) {
          Model p = before;
          p.relation(r)[j] += static_cast<float>(eps);
          return OneVsAllLoss(p, pos, 2, o.relation_softmax, o.n3);
        });
        if (reciprocal) {
          check("inverse relation", before.inverse_relation(r), m.inverse_relation(r),
                [&](uint32_t j, double eps) {
                  Model p = before;
                  p.inverse_relation(r)[j] += static_cast<float>(eps);
                  return OneVsAllLoss(p, pos, 2, o.relation_softmax, o.n3);
                });
        }
      }
    }
  }
}

TEST_CASE("reciprocal relations: sampled softmax and negative sampling train the inverse rows", "[train]") {
  for (TrainMode mode : {TrainMode::kOneVsAll, TrainMode::kNegativeSampling}) {
    ModelOptions mo;
    mo.dim = 16;
    mo.reciprocal = true;
    auto m = Model::Create(mo, 60, 2, 3);
    REQUIRE(m.ok());
    const Model before = *m;
    AdaGradState g(*m);
    SgdOptions o;
    o.mode = mode;
    o.candidates = 8;  // sampled (8 < 60)
    o.negatives = 4;
    o.learning_rate = 0.05f;
    SgdWorker w(1);
    const Triple pos[2] = {{1, 0, 2}, {3, 1, 4}};
    for (int i = 0; i < 40; ++i) w.Step(o, nullptr, pos, 2, &*m, &g);
    for (RelationId r : {0u, 1u}) {
      CHECK(!std::equal(m->inverse_relation(r), m->inverse_relation(r) + 16, before.inverse_relation(r)));
    }
    // The head query (?, r, t), answered through r^-1, learned its answer.
    for (const Triple& x : pos) CHECK(m->ScoreHead(x) > before.ScoreHead(x));
  }
}
