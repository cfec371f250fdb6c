#include <catch2/catch.hpp>
#include <algorithm>
#include <cmath>
#include <vector>
#include <nlohmann/json.hpp>

#include "robocse/eval.h"

using namespace robocse;

TEST_CASE("filtered rank counts ties as the mean of both ranks", "[eval]") {
  //                 0     1     2     3     4     5
  float s[6] = {0.9f, 0.5f, 0.5f, 0.7f, 0.5f, 0.1f};
  // Answer 1 (0.5): greater {0, 3}, equal {2, 4} -> 1 + 2 + 1 = 4.
  CHECK(FilteredRank(s, 6, 1, {}) == 4.0);
  // Filtering 0 and 2 (other true answers) removes them: 1 + 1 + 0.5 = 2.5.
  CHECK(FilteredRank(s, 6, 1, {0, 2, 1}) == 2.5);
  CHECK(FilteredRank(s, 6, 0, {}) == 1.0);
  CHECK(FilteredRank(s, 6, 5, {}) == 6.0);
  float flat[4] = {1, 1, 1, 1};
  CHECK(FilteredRank(flat, 4, 2, {}) == 2.5);  // (1 + 4) / 2
  CHECK(FilteredRank(flat, 4, 2, {0, 1, 3}) == 1.0);
}

TEST_CASE("rank metrics aggregate", "[eval]") {
  RankMetrics m;
  m.AddRank(1);
  m.AddRank(2.5);
  m.AddRank(4);
  m.AddRank(20);
  CHECK(m.count == 4);
  CHECK(m.mrr() == Approx((1 + 0.4 + 0.25 + 0.05) / 4));
  CHECK(m.hits_at1() == 0.25);
  CHECK(m.hits_at3() == 0.5);
  CHECK(m.hits_at10() == 0.75);
}

TEST_CASE("filtered ranking on a hand-made graph", "[eval]") {
  // DistMult with d = 1: f(h, r, t) = e_h * w_r * e_t.
  ModelOptions o;
  o.kind = ModelKind::kDistMult;
  o.dim = 2;
  // Entities 0..3 with first coordinate 3, 2, 2, 1 (second coordinate 0);
  // relations 0 and 1 with weight 1 and 0.5.
  std::vector<float> e = {3, 0, 2, 0, 2, 0, 1, 0};
  std::vector<float> r = {1, 0, 0.5f, 0};
  auto m = Model::FromTables(o, 4, 2, e, r);
  REQUIRE(m.ok());
  KnownTriples known;
  known.Add({1, 0, 0});  // a train triple
  known.Add({1, 0, 2});  // the test triple
  known.Add({1, 0, 2});  // duplicates count once
  CHECK(known.size() == 2);
  CHECK(known.Contains({1, 0, 0}));
  CHECK(!known.Contains({0, 0, 1}));
  std::vector<Triple> test = {{1, 0, 2}};
  RankingReport rep = EvaluateRanking(*m, test, known);
  // Tail (1, 0, ?): scores 6, 4, 4, 2; entity 0 is filtered; the answer 2
  // ties with entity 1 -> rank 1.5.
  CHECK(rep.tail.count == 1);
  CHECK(rep.tail.mrr() == Approx(1 / 1.5));
  // Head (?, 0, 2): scores 6, 4, 4, 2; nothing filtered but the answer 1;
  // entity 0 is above, entity 2 ties -> 1 + 1 + 0.5 = 2.5.
  CHECK(rep.head.mrr() == Approx(1 / 2.5));
  // Relation (1, ?, 2): scores 4, 2 -> the answer 0 is first.
  CHECK(rep.relation.mrr() == 1.0);
  CHECK(rep.overall.count == 2);
  CHECK(rep.overall.mrr() == Approx((1 / 1.5 + 1 / 2.5) / 2));
  CHECK(rep.overall.hits_at1() == 0.0);
  CHECK(rep.overall.hits_at3() == 1.0);
  REQUIRE(rep.per_relation.size() == 2);
  CHECK(rep.per_relation[0].count == 2);
  CHECK(rep.per_relation[1].count == 0);

  // Two skipped test triples: four more queries, each a miss at rank 4.
  CHECK(rep.entities == 4);
  RankMetrics all = OverallWithSkipped(rep, 2);
  CHECK(all.count == 6);
  CHECK(all.mrr() == Approx((1 / 1.5 + 1 / 2.5 + 4 * 0.25) / 6));
  CHECK(all.hits_at3() == Approx(2.0 / 6));
  CHECK(OverallWithSkipped(rep, 0).mrr() == Approx(rep.overall.mrr()));

  // Threads give the same figures.
  RankingOptions ro;
  ro.threads = 3;
  std::vector<Triple> more = {{1, 0, 2}, {0, 1, 3}, {3, 1, 0}, {2, 0, 1}};
  for (auto& x : more) known.Add(x);
  RankingReport a = EvaluateRanking(*m, more, known);
  RankingReport b = EvaluateRanking(*m, more, known, ro);
  CHECK(a.overall.sum_rr == Approx(b.overall.sum_rr));
  CHECK(a.relation.count == b.relation.count);
  CHECK(b.triples == 4);

  std::string json = RankingReportJson(rep, {"r0", "r1"}, 5);
  auto j = nlohmann::json::parse(json);
  for (const char* k : {"overall", "head", "tail", "relation"}) {
    REQUIRE(j.contains(k));
    for (const char* f : {"mrr", "hits1", "hits3", "hits10"}) CHECK(j[k].contains(f));
  }
  CHECK(j["per_relation"].contains("r0"));
  CHECK(!j["per_relation"].contains("r1"));
  CHECK(j["skipped"] == 5);
  CHECK(j["overall"]["mrr"].get<double>() == Approx(rep.overall.mrr()));
  CHECK(RankingReportText(rep, {"r0", "r1"}, 5).find("5 skipped") != std::string::npos);
}

TEST_CASE("ranking among candidates leaves the other entities out of every rank", "[eval]") {
  // DistMult, d = 1 in effect: entities 0..4 score 5, 4, 3, 2, 1 times the
  // query's other entity and relation weight.
  ModelOptions o;
  o.kind = ModelKind::kDistMult;
  o.dim = 2;
  std::vector<float> e = {5, 0, 4, 0, 3, 0, 2, 0, 1, 0};
  std::vector<float> r = {1, 0};
  auto m = Model::FromTables(o, 5, 1, e, r);
  REQUIRE(m.ok());
  KnownTriples known;
  known.Add({3, 0, 2});
  std::vector<Triple> test = {{3, 0, 2}};
  // Every entity: tail (3, 0, ?) ranks 2 third (0 and 1 above); head
  // (?, 0, 2) ranks 3 fourth (0, 1, 2 above).
  RankingReport all = EvaluateRanking(*m, test, known);
  CHECK(all.tail.mrr() == Approx(1.0 / 3));
  CHECK(all.head.mrr() == Approx(1.0 / 4));
  CHECK(all.entities == 5);
  // Candidates {1, 2, 3}: entity 0 is gone from both, entity 4 from none
  // (it was below): tail rank 2, head rank 3.
  std::vector<uint8_t> cand = {0, 1, 1, 1, 0};
  RankingOptions ro;
  ro.candidates = &cand;
  ro.threads = 2;
  RankingReport some = EvaluateRanking(*m, test, known, ro);
  CHECK(some.tail.mrr() == Approx(1.0 / 2));
  CHECK(some.head.mrr() == Approx(1.0 / 3));
  CHECK(some.entities == 3);
  // A miss among the candidates ranks last among them.
  CHECK(OverallWithSkipped(some, 1).count == 4);
  CHECK(OverallWithSkipped(some, 1).sum_rr == Approx(0.5 + 1.0 / 3 + 2.0 / 3));
}

TEST_CASE("calibration: the fitted temperature recovers the one the answers were drawn with", "[eval]") {
  // Queries whose top answer is true with exactly its softmax(score / T*)
  // probability: the fit must find T* again, and the Platt map of triples
  // drawn with sigmoid(2 s - 1) its a = 2, b = -1.
  for (float truth : {0.5f, 2.0f}) {
    CalibrationSamples samples(4000);
    Rng rng(3);
    for (int q = 0; q < 4000; ++q) {
      std::vector<float> s(50);
      for (float& x : s) x = 3.0f * rng.Normal();
      const float top = *std::max_element(s.begin(), s.end());
      const double p = SoftmaxProbability(top, truth, LogSumExp(s.data(), s.size(), truth));
      samples.AddEntityQuery(&s, top, rng.UniformFloat() < p);
      const float t = 2.0f * rng.Normal();
      samples.AddTriple(t, rng.UniformFloat() < 1 / (1 + std::exp(-(2 * t - 1))));
    }
    const Calibration c = samples.Fit();
    CHECK(c.temperature == Approx(truth).epsilon(0.15));
    CHECK(c.fitted_queries == 4000);
    if (truth == 2.0f) {
      CHECK(c.score_scale == Approx(2.0).epsilon(0.15));
      CHECK(c.score_bias == Approx(-1.0).margin(0.15));
    }
  }
  // Without evidence the calibration stays unfitted.
  CHECK(CalibrationSamples().Fit() == Calibration{});
}
