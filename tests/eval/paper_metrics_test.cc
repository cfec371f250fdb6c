// MRR* / Hits@5*, the baselines and the statistics of the paper's
// experiments, on hand-made count tables with known answers.
#include <catch2/catch.hpp>

#include "robocse/experiments.h"

using namespace robocse;

namespace {

// DistMult, d = 2: f(h, r, t) = h0 r0 t0 + h1 r1 t1. With r = (1, 0) and
// v_0 = (1, 0), the tail score of e is the first coordinate of v_e.
Model TailScoreModel(const std::vector<float>& first_coordinates) {
  ModelOptions o;
  o.kind = ModelKind::kDistMult;
  o.dim = 2;
  std::vector<float> ents;
  for (float x : first_coordinates) {
    ents.push_back(x);
    ents.push_back(0.0f);
  }
  auto m = Model::FromTables(o, first_coordinates.size(), 1, std::move(ents), {1.0f, 0.0f});
  REQUIRE(m.ok());
  return std::move(m).value();
}

}  // namespace

TEST_CASE("competition rank shares the best place, mean-tie rank averages", "[paper]") {
  const double counts[] = {0, 3, 3, 1, 5};
  CHECK(CompetitionRank(counts, 5, 4) == 1.0);
  CHECK(CompetitionRank(counts, 5, 1) == 2.0);  // behind the 5
  CHECK(CompetitionRank(counts, 5, 2) == 2.0);  // tied with 1: the same, best place
  CHECK(CompetitionRank(counts, 5, 3) == 4.0);
  CHECK(CompetitionRank(counts, 5, 0) == 5.0);
  const float scores[] = {0.1f, 0.5f, 0.5f, 0.5f, 0.9f};
  CHECK(MeanTieRank(scores, 5, 4) == 1.0);
  CHECK(MeanTieRank(scores, 5, 1) == 3.0);  // 1 above, 2 tied: 1 + 1 + 2/2
  CHECK(MeanTieRank(scores, 5, 0) == 5.0);
}

TEST_CASE("starred metrics and their uniform expectations", "[paper]") {
  CHECK(StarReciprocal(1, 1) == 1.0);
  CHECK(StarReciprocal(3, 4) == 0.5);
  CHECK(StarReciprocal(2, 4.5) == Approx(1.0 / 3.5));
  CHECK(StarHit(1, 5) == 1.0);
  CHECK(StarHit(1, 6) == 0.0);  // |G - I| = 5 is not < 5
  CHECK(StarHit(10, 6) == 1.0);
  const StarExpectation e = ExpectedStarUniform(3, 3);
  CHECK(e.mrr == Approx((1.0 / 3 + 1.0 / 2 + 1.0) / 3));
  CHECK(e.hits5 == 1.0);
  const StarExpectation f = ExpectedStarUniform(1, 10);
  CHECK(f.hits5 == Approx(0.5));  // I in 1..5 of 1..10
  double h = 0;
  for (int i = 1; i <= 10; ++i) h += 1.0 / i;
  CHECK(f.mrr == Approx(h / 10));
}

TEST_CASE("EvaluateStar on a hand-made count table", "[paper]") {
  // Whole data: (0,0,1) x5, (0,0,2) x3, (0,0,3) x3, (0,0,4) x1; training: (0,0,1) x5.
  TripleCounts all;
  all.Add({0, 0, 1}, 5);
  all.Add({0, 0, 2}, 3);
  all.Add({0, 0, 3}, 3);
  all.Add({0, 0, 4}, 1);
  TripleCounts train;
  train.Add({0, 0, 1}, 5);
  KnownTriples exclude;
  exclude.Add(Triple{0, 0, 1});
  const AnswerTypes types(all.Distinct(), 5, 1);
  REQUIRE(types.Range(0) == std::vector<EntityId>{1, 2, 3, 4});
  REQUIRE(types.Domain(0) == std::vector<EntityId>{0});
  const Model model = TailScoreModel({1.0f, 0.9f, 0.5f, 0.7f, 0.3f});

  SECTION("answer with count 1 behind two held-out triples") {
    // Candidates e0, e2, e3, e4 (e1 completes a training triple).
    // G = 3 (e2, e3 observed 3 times > 1). The model ranks e4 last: I = 4.
    const StarRun run = EvaluateStar(model, {{0, 0, 4}}, exclude, all, train, types);
    const StarValues& v = run.groups[0][static_cast<size_t>(QuerySide::kTail)];
    REQUIRE(v.size() == 1);
    CHECK(v.g[0] == 3.0);
    CHECK(v.mrr[0][0] == Approx(0.5));
    CHECK(v.hits5[0][0] == 1.0);
    // Frequency: every candidate has training count 0 and tail marginal 0:
    // all four tie, I = 1 + 3/2 = 2.5, |G - I| = 0.5.
    CHECK(v.mrr[1][0] == Approx(1.0 / 1.5));
    // Type chance: the type (range of r) among candidates is {2, 3, 4}: T = 3.
    CHECK(v.mrr[2][0] == Approx((1.0 / 3 + 1.0 / 2 + 1.0) / 3));
    CHECK(v.hits5[2][0] == 1.0);
    // Random: T = 4 candidates.
    CHECK(v.mrr[3][0] == Approx((1.0 / 3 + 1.0 / 2 + 1.0 + 1.0 / 2) / 4));
  }
  SECTION("answer tied at the top shares the best place") {
    // G = 1: e3 ties with e2 at 3. Model: e0 (1.0) and e3 (0.7) above e2: I = 3.
    const StarRun run = EvaluateStar(model, {{0, 0, 2}}, exclude, all, train, types);
    const StarValues& v = run.groups[0][static_cast<size_t>(QuerySide::kTail)];
    CHECK(v.g[0] == 1.0);
    CHECK(v.mrr[0][0] == Approx(1.0 / 3));
    // The head side: only e0 is in the domain; candidates are all five heads
    // (no training triple (e, 0, 2)); G = 1 and the model ranks e0 first
    // (its score v_e0 . (1,0) . v_e2 = 0.5 is the highest head score).
    const StarValues& h = run.groups[0][static_cast<size_t>(QuerySide::kHead)];
    CHECK(h.g[0] == 1.0);
    CHECK(h.mrr[0][0] == 1.0);
    CHECK(h.mrr[2][0] == 1.0);  // the type holds the answer alone
    // The relation side has a single candidate.
    const StarValues& r = run.groups[0][static_cast<size_t>(QuerySide::kRelation)];
    CHECK(r.mrr[0][0] == 1.0);
    CHECK(r.mrr[3][0] == 1.0);
  }
  SECTION("without counts G is 1 and MRR* is the reciprocal rank") {
    TripleCounts ones;
    for (const Triple& x : all.Distinct()) ones.Add(x);
    const StarRun run = EvaluateStar(model, {{0, 0, 4}}, exclude, ones, train, types);
    const StarValues& v = run.groups[0][static_cast<size_t>(QuerySide::kTail)];
    CHECK(v.g[0] == 1.0);
    CHECK(v.mrr[0][0] == Approx(1.0 / 4));
    CHECK(v.hits5[0][0] == 1.0);
  }
  SECTION("the frequency baseline memorises training counts") {
    // Without exclusion (environment generalization) e1, seen 5 times in
    // training, is the frequency baseline's first answer.
    const StarRun run = EvaluateStar(model, {{0, 0, 1}}, KnownTriples(), all, train, types);
    const StarValues& v = run.groups[0][static_cast<size_t>(QuerySide::kTail)];
    CHECK(v.g[0] == 1.0);
    CHECK(v.mrr[1][0] == 1.0);
    CHECK(v.mrr[0][0] == Approx(0.5));  // the model puts e0 first
  }
}

TEST_CASE("Mann-Whitney U agrees with scipy", "[paper]") {
  // Without ties: scipy.stats.mannwhitneyu(..., alternative='two-sided', method='exact').
  MannWhitney t = MannWhitneyU({0.5, 0.6, 0.7, 0.8, 0.9}, {0.1, 0.2, 0.3, 0.4, 0.45});
  CHECK(t.exact);
  CHECK(t.u == 25.0);
  CHECK(t.p == Approx(0.007936507936507936).epsilon(1e-9));
  CHECK(MannWhitneyU({0.5, 0.6, 0.2, 0.8, 0.9}, {0.1, 0.25, 0.3, 0.4, 0.45}).p ==
        Approx(0.09523809523809523).epsilon(1e-9));
  t = MannWhitneyU({1.5, 2, 3, 7}, {4, 5, 6});
  CHECK(t.u == 3.0);
  CHECK(t.p == Approx(0.4).epsilon(1e-9));
  // With ties: method='asymptotic', use_continuity=True.
  t = MannWhitneyU({1, 1, 0, 1, 0.5, 1}, {0.5, 0, 0, 0.5, 0, 1, 0});
  CHECK_FALSE(t.exact);
  CHECK(t.u == 33.0);
  CHECK(t.p == Approx(0.07974509182823225).epsilon(1e-9));
  CHECK(MannWhitneyU({1, 1}, {1, 1}).p == 1.0);
  CHECK(MannWhitneyU({}, {1}).p == 1.0);
}

TEST_CASE("Summarize gives the sample spread", "[paper]") {
  const Summary s = Summarize({1, 2, 3, 4});
  CHECK(s.mean == 2.5);
  CHECK(s.std == Approx(1.2909944487));
  CHECK(s.min == 1);
  CHECK(s.max == 4);
  CHECK(Summarize({}).n == 0);
}
