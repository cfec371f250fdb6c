#include <catch2/catch.hpp>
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
  o.sgd.negatives = 0;
  CHECK(!ValidateTrainOptions(o).ok());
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
  TrainOptions o = SmallOptions();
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
