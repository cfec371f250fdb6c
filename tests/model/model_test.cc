#include <algorithm>
#include <catch2/catch.hpp>
#include <cmath>
#include <vector>

#include "robocse/model.h"

using namespace robocse;

namespace {

const ModelKind kKinds[] = {ModelKind::kAnalogy, ModelKind::kDistMult, ModelKind::kComplEx};

Model MakeModel(ModelKind kind, uint32_t dim, size_t ne = 7, size_t nr = 3, uint64_t seed = 42) {
  ModelOptions o;
  o.kind = kind;
  o.dim = dim;
  o.init_scale = 0.5f;
  auto m = Model::Create(o, ne, nr, seed);
  REQUIRE(m.ok());
  return std::move(m).value();
}

// The explicit d x d normal matrix of a relation row.
std::vector<double> ExplicitMatrix(const Model& m, RelationId r) {
  const uint32_t d = m.dim(), rd = m.real_dims();
  std::vector<double> w(size_t{d} * d, 0.0);
  const float* x = m.relation(r);
  for (uint32_t i = 0; i < rd; ++i) w[i * d + i] = x[i];
  for (uint32_t i = rd; i < d; i += 2) {
    double a = x[i], b = x[i + 1];
    w[i * d + i] = a;
    w[i * d + i + 1] = -b;
    w[(i + 1) * d + i] = b;
    w[(i + 1) * d + i + 1] = a;
  }
  return w;
}

double ExplicitScore(const Model& m, const Triple& x) {
  const uint32_t d = m.dim();
  auto w = ExplicitMatrix(m, x.r);
  const float* h = m.entity(x.h);
  const float* t = m.entity(x.t);
  double s = 0;
  for (uint32_t i = 0; i < d; ++i) {
    for (uint32_t j = 0; j < d; ++j) s += h[i] * w[i * d + j] * t[j];
  }
  return s;
}

}  // namespace

TEST_CASE("model kinds parse and options are validated", "[model]") {
  for (ModelKind k : kKinds) {
    auto p = ParseModelKind(ModelKindName(k));
    REQUIRE(p.ok());
    CHECK(*p == k);
  }
  CHECK(!ParseModelKind("transe").ok());
  ModelOptions o;
  o.dim = 7;
  CHECK(ValidateModelOptions(o).code() == StatusCode::kInvalidArgument);
  o.kind = ModelKind::kDistMult;
  CHECK(ValidateModelOptions(o).ok());
  o.dim = 0;
  CHECK(!Model::Create(o, 3, 3, 1).ok());
  o.dim = kMaxModelDim + 2;
  CHECK(!ValidateModelOptions(o).ok());
}

TEST_CASE("real and complex parts follow the kind", "[model]") {
  CHECK(MakeModel(ModelKind::kAnalogy, 200).real_dims() == 100);
  CHECK(MakeModel(ModelKind::kAnalogy, 10).real_dims() == 6);
  CHECK(MakeModel(ModelKind::kDistMult, 10).real_dims() == 10);
  CHECK(MakeModel(ModelKind::kComplEx, 10).real_dims() == 0);
  auto m = MakeModel(ModelKind::kAnalogy, 8, 5, 2);
  CHECK(m.ParameterBytes() == (5 + 2) * 8 * 4);
}

TEST_CASE("block-diagonal relation equals an explicit normal matrix product", "[model]") {
  for (ModelKind k : kKinds) {
    for (uint32_t d : {8u, 12u, 200u}) {
      Model m = MakeModel(k, d);
      auto w = ExplicitMatrix(m, 1);
      // W W^T == W^T W: the matrix is normal.
      for (uint32_t i = 0; i < d; ++i) {
        for (uint32_t j = 0; j < d; ++j) {
          double a = 0, b = 0;
          for (uint32_t l = 0; l < d; ++l) {
            a += w[i * d + l] * w[j * d + l];
            b += w[l * d + i] * w[l * d + j];
          }
          REQUIRE(a == Approx(b).margin(1e-9));
        }
      }
      for (EntityId h = 0; h < 7; ++h) {
        for (EntityId t = 0; t < 7; t += 2) {
          Triple x{h, 1, t};
          REQUIRE(m.Score(x) == Approx(ExplicitScore(m, x)).margin(1e-4).epsilon(1e-4));
        }
      }
    }
  }
}

TEST_CASE("ANALOGY reduces to DistMult and ComplEx scores on its parts", "[model]") {
  // An ANALOGY model whose complex half is zero scores as DistMult on the real half.
  Model a = MakeModel(ModelKind::kAnalogy, 8);
  ModelOptions o;
  o.kind = ModelKind::kDistMult;
  o.dim = 4;
  std::vector<float> e, r;
  for (size_t i = 0; i < a.num_entities(); ++i) e.insert(e.end(), a.entity(i), a.entity(i) + 4);
  for (size_t i = 0; i < a.num_relations(); ++i) r.insert(r.end(), a.relation(i), a.relation(i) + 4);
  auto dm = Model::FromTables(o, a.num_entities(), a.num_relations(), e, r);
  REQUIRE(dm.ok());
  for (size_t i = 0; i < a.num_relations(); ++i) std::fill(a.relation(i) + 4, a.relation(i) + 8, 0.0f);
  CHECK(a.Score({1, 2, 3}) == Approx(dm->Score({1, 2, 3})).margin(1e-6));
}

TEST_CASE("gradients match finite differences", "[model]") {
  for (ModelKind k : kKinds) {
    Model m = MakeModel(k, 12);
    const uint32_t d = m.dim(), rd = m.real_dims();
    Triple x{2, 1, 5};
    std::vector<float> gh(d), gr(d), gt(d);
    kernels::HeadQuery(m.relation(x.r), m.entity(x.t), d, rd, gh.data());
    kernels::TailQuery(m.entity(x.h), m.relation(x.r), d, rd, gt.data());
    kernels::RelationQuery(m.entity(x.h), m.entity(x.t), d, rd, gr.data());
    CHECK(kernels::Dot(m.entity(x.h), gh.data(), d) == Approx(m.Score(x)).margin(1e-5));
    const float eps = 1e-2f;
    auto fd = [&](float* p, uint32_t i) {
      float old = p[i];
      p[i] = old + eps;
      double up = m.Score(x);
      p[i] = old - eps;
      double down = m.Score(x);
      p[i] = old;
      return (up - down) / (2 * eps);
    };
    for (uint32_t i = 0; i < d; ++i) {
      CHECK(gh[i] == Approx(fd(m.entity(x.h), i)).margin(2e-3));
      CHECK(gt[i] == Approx(fd(m.entity(x.t), i)).margin(2e-3));
      CHECK(gr[i] == Approx(fd(m.relation(x.r), i)).margin(2e-3));
    }
    // Backward of the query vectors: L = <c, q(h, r)> and L = <c, p(r, t)>.
    std::vector<float> c(d), q(d), dh(d, 0.0f), dr(d, 0.0f), dt(d, 0.0f);
    Rng rng(3);
    for (auto& v : c) v = rng.Normal();
    kernels::TailQueryBackward(m.entity(x.h), m.relation(x.r), c.data(), d, rd, dh.data(), dr.data());
    auto tail_loss = [&] {
      kernels::TailQuery(m.entity(x.h), m.relation(x.r), d, rd, q.data());
      return double(kernels::Dot(c.data(), q.data(), d));
    };
    std::fill(gr.begin(), gr.end(), 0.0f);
    kernels::HeadQueryBackward(m.relation(x.r), m.entity(x.t), c.data(), d, rd, gr.data(), dt.data());
    auto head_loss = [&] {
      kernels::HeadQuery(m.relation(x.r), m.entity(x.t), d, rd, q.data());
      return double(kernels::Dot(c.data(), q.data(), d));
    };
    auto fd_of = [&](auto&& loss, float* p, uint32_t i) {
      float old = p[i];
      p[i] = old + eps;
      double up = loss();
      p[i] = old - eps;
      double down = loss();
      p[i] = old;
      return (up - down) / (2 * eps);
    };
    for (uint32_t i = 0; i < d; ++i) {
      CHECK(dh[i] == Approx(fd_of(tail_loss, m.entity(x.h), i)).margin(2e-3));
      CHECK(dr[i] == Approx(fd_of(tail_loss, m.relation(x.r), i)).margin(2e-3));
      CHECK(gr[i] == Approx(fd_of(head_loss, m.relation(x.r), i)).margin(2e-3));
      CHECK(dt[i] == Approx(fd_of(head_loss, m.entity(x.t), i)).margin(2e-3));
    }
  }
}

TEST_CASE("AdaGrad update follows its formula", "[model]") {
  float x[3] = {1.0f, -2.0f, 0.5f}, g2[3] = {0.0f, 1.0f, 4.0f}, d[3] = {1.0f, 2.0f, -1.0f};
  kernels::AdaGradUpdate(x, g2, d, 0.5f, 0.1f, 0.2f, 1e-8f, 3);
  // g = 0.5 d + 0.1 x0 = {0.6, 0.8, -0.45}
  CHECK(g2[0] == Approx(0.36f));
  CHECK(g2[1] == Approx(1.64f));
  CHECK(g2[2] == Approx(4.2025f));
  CHECK(x[0] == Approx(1.0f - 0.2f * 0.6f / std::sqrt(0.36f + 1e-8f)));
  CHECK(x[1] == Approx(-2.0f - 0.2f * 0.8f / std::sqrt(1.64f + 1e-8f)));
  CHECK(x[2] == Approx(0.5f + 0.2f * 0.45f / std::sqrt(4.2025f)));
}

TEST_CASE("batched scoring equals one score per candidate, bit for bit", "[model]") {
  // Dimensions with and without a tail beyond the 16 running sums of
  // kernels::ServedDot: the served score of a triple is one float whichever
  // path computes it.
  for (uint32_t dim : {16u, 40u, 200u}) {
    for (ModelKind k : kKinds) {
      Model m = MakeModel(k, dim, 11, 4);
      std::vector<float> out(11), rel(4);
      m.ScoreTails(3, 2, out.data());
      for (EntityId e = 0; e < 11; ++e) CHECK(out[e] == m.Score({3, 2, e}));
      m.ScoreHeads(1, 7, out.data());
      for (EntityId e = 0; e < 11; ++e) CHECK(out[e] == m.Score({e, 1, 7}));
      for (EntityId e = 0; e < 11; ++e) CHECK(m.ScoreHead({e, 1, 7}) == m.Score({e, 1, 7}));
      m.ScoreRelations(4, 9, rel.data());
      for (RelationId r = 0; r < 4; ++r) CHECK(rel[r] == m.Score({4, r, 9}));
      // And the value is f(h, r, t) = v_h^T W_r v_t up to rounding.
      for (EntityId e = 0; e < 11; ++e) {
        CHECK(out[e] == Approx(kernels::Score(m.entity(e), m.relation(1), m.entity(7), dim, m.real_dims()))
                            .margin(1e-5));
      }
    }
  }
}

TEST_CASE("dense products match loops", "[model]") {
  Rng rng(9);
  const size_t m = 3, n = 4, k = 5;
  std::vector<float> a(m * k), b(n * k), bt(k * n), out(m * n), out2(m * n);
  for (auto& v : a) v = rng.Normal();
  for (auto& v : b) v = rng.Normal();
  for (size_t i = 0; i < n; ++i)
    for (size_t j = 0; j < k; ++j) bt[j * n + i] = b[i * k + j];
  kernels::GemmNT(a.data(), b.data(), m, n, k, out.data());
  kernels::GemmNN(a.data(), bt.data(), m, n, k, out2.data());
  for (size_t i = 0; i < m; ++i) {
    for (size_t j = 0; j < n; ++j) {
      double s = 0;
      for (size_t l = 0; l < k; ++l) s += a[i * k + l] * b[j * k + l];
      CHECK(out[i * n + j] == Approx(s).margin(1e-5));
      CHECK(out2[i * n + j] == Approx(s).margin(1e-5));
    }
  }
  // A^T B with A = a as k' x m' = 3 x 5 viewed as (rows m=3 = k', cols 5 = m').
  std::vector<float> c(m * n), out3(k * n);
  for (auto& v : c) v = rng.Normal();
  kernels::GemmTN(a.data(), c.data(), k, n, m, out3.data());
  for (size_t i = 0; i < k; ++i) {
    for (size_t j = 0; j < n; ++j) {
      double s = 0;
      for (size_t l = 0; l < m; ++l) s += a[l * k + i] * c[l * n + j];
      CHECK(out3[i * n + j] == Approx(s).margin(1e-5));
    }
  }
}

TEST_CASE("creation is deterministic and growth keeps rows", "[model]") {
  Model a = MakeModel(ModelKind::kAnalogy, 8, 10, 3, 5);
  Model b = MakeModel(ModelKind::kAnalogy, 8, 10, 3, 5);
  CHECK(a == b);
  Model c = MakeModel(ModelKind::kAnalogy, 8, 10, 3, 6);
  CHECK(!(a == c));
  Model small = MakeModel(ModelKind::kAnalogy, 8, 4, 1, 5);
  small.Resize(10, 3, 5);
  CHECK(small == a);
  small.Resize(2, 1, 5);  // never shrinks
  CHECK(small.num_entities() == 10);
  CHECK(small.num_relations() == 3);
}

TEST_CASE("top-k equals a full sort", "[model]") {
  Rng rng(17);
  for (size_t n : {1u, 5u, 100u, 1000u}) {
    std::vector<float> s(n);
    // Few distinct values so ties are common.
    for (auto& v : s) v = static_cast<float>(rng.Uniform(20)) * 0.5f;
    std::vector<ScoredId> all;
    for (size_t i = 0; i < n; ++i) all.push_back({static_cast<uint32_t>(i), s[i]});
    std::sort(all.begin(), all.end(), [](const ScoredId& a, const ScoredId& b) {
      return a.score > b.score || (a.score == b.score && a.id < b.id);
    });
    for (size_t k : {0u, 1u, 3u, 10u, 2000u}) {
      auto top = TopK(s.data(), n, k);
      std::vector<ScoredId> want(all.begin(), all.begin() + std::min(k, n));
      CHECK(top == want);
    }
    auto odd = [](uint32_t id) { return id % 2 == 1; };
    auto top = TopK(s.data(), n, 7, odd);
    std::vector<ScoredId> want;
    for (const auto& x : all) {
      if (!odd(x.id) && want.size() < 7) want.push_back(x);
    }
    CHECK(top == want);
  }
  // Long inputs, where whole blocks are skipped: continuous scores with NaN
  // and -inf among them, k small and k beyond the finite scores.
  for (size_t n : {64u, 65u, 5000u, 20011u}) {
    std::vector<float> s(n);
    for (size_t i = 0; i < n; ++i) {
      const uint32_t u = rng.Uniform(100);
      s[i] = u < 8 ? NAN : u < 10 ? -INFINITY : rng.Normal() + static_cast<float>(i % 7) * 0.01f;
    }
    auto key = [](float v) { return std::isnan(v) ? -INFINITY : v; };
    std::vector<ScoredId> all;
    for (size_t i = 0; i < n; ++i) all.push_back({static_cast<uint32_t>(i), s[i]});
    std::sort(all.begin(), all.end(), [&](const ScoredId& a, const ScoredId& b) {
      return key(a.score) > key(b.score) || (key(a.score) == key(b.score) && a.id < b.id);
    });
    for (size_t k : {size_t{1}, size_t{10}, size_t{100}, n - n / 20, n}) {
      auto top = TopK(s.data(), n, k);
      REQUIRE(top.size() == std::min(k, n));
      size_t mismatches = 0;
      for (size_t i = 0; i < top.size(); ++i) {
        mismatches += top[i].id != all[i].id;
      }
      CHECK(mismatches == 0);
    }
  }
  float with_nan[3] = {NAN, 1.0f, 2.0f};
  auto top = TopK(with_nan, 3, 3);
  REQUIRE(top.size() == 3);
  CHECK(top[0].id == 2);
  CHECK(top[1].id == 1);
  CHECK(top[2].id == 0);
}

TEST_CASE("rng is reproducible", "[model]") {
  Rng a(1), b(1);
  for (int i = 0; i < 100; ++i) REQUIRE(a.Next() == b.Next());
  Rng c(2);
  uint32_t counts[4] = {};
  for (int i = 0; i < 4000; ++i) ++counts[c.Uniform(4)];
  for (uint32_t x : counts) CHECK(x > 800);
  double sum = 0, sq = 0;
  for (int i = 0; i < 10000; ++i) {
    double v = c.Normal();
    sum += v;
    sq += v * v;
  }
  CHECK(std::abs(sum / 10000) < 0.05);
  CHECK(sq / 10000 == Approx(1.0).margin(0.05));
}

TEST_CASE("reciprocal relations: a head query is the inverse relation's tail query", "[model]") {
  for (ModelKind kind : kKinds) {
    ModelOptions o;
    o.kind = kind;
    o.dim = 8;
    o.init_scale = 0.5f;
    o.reciprocal = true;
    auto created = Model::Create(o, 9, 3, 7);
    REQUIRE(created.ok());
    const Model& m = *created;
    REQUIRE(m.reciprocal());
    std::vector<float> heads(9), tails(9);
    for (RelationId r = 0; r < 3; ++r) {
      // The inverse row is its own parameters, not the forward one.
      CHECK(!std::equal(m.relation(r), m.relation(r) + 8, m.inverse_relation(r)));
      for (EntityId t = 0; t < 9; ++t) {
        m.ScoreHeads(r, t, heads.data());
        // (t, r^-1, ?) scored with the inverse row as a plain tail query.
        ModelOptions plain = o;
        plain.reciprocal = false;
        std::vector<float> e(m.entity_table(), m.entity_table() + 9 * 8);
        std::vector<float> inv(m.inverse_relation_table(), m.inverse_relation_table() + 3 * 8);
        auto as_tail = Model::FromTables(plain, 9, 3, e, inv);
        REQUIRE(as_tail.ok());
        as_tail->ScoreTails(t, r, tails.data());
        for (EntityId h = 0; h < 9; ++h) {
          CHECK(heads[h] == Approx(tails[h]).margin(1e-5));
          CHECK(m.ScoreHead({h, r, t}) == heads[h]);  // bit for bit
          CHECK(m.ScoreHead({h, r, t}) == Approx(kernels::Score(m.entity(t), m.inverse_relation(r),
                                                                m.entity(h), 8, m.real_dims()))
                                              .margin(1e-6));
        }
      }
    }
    // Tail queries and Score use the forward relation, as without reciprocal relations.
    for (EntityId h = 0; h < 9; ++h) {
      m.ScoreTails(h, 1, tails.data());
      for (EntityId t = 0; t < 9; ++t) CHECK(tails[t] == Approx(m.Score({h, 1, t})).margin(1e-5));
    }
  }
}

TEST_CASE("reciprocal relations grow, compare and count their parameters", "[model]") {
  ModelOptions o;
  o.dim = 4;
  o.reciprocal = true;
  auto a = Model::Create(o, 3, 2, 1);
  REQUIRE(a.ok());
  CHECK(a->ParameterBytes() == (3 + 2 + 2) * 4 * sizeof(float));
  Model grown = *a;
  grown.Resize(5, 4, 9);
  CHECK(grown.num_relations() == 4);
  for (RelationId r = 0; r < 2; ++r) {
    CHECK(std::equal(a->inverse_relation(r), a->inverse_relation(r) + 4, grown.inverse_relation(r)));
  }
  CHECK(std::any_of(grown.inverse_relation(3), grown.inverse_relation(3) + 4, [](float x) { return x != 0; }));
  Model b = *a;
  CHECK(b == *a);
  b.inverse_relation(1)[2] += 1.0f;
  CHECK(!(b == *a));
  // A reciprocal model needs its inverse table.
  std::vector<float> e(12), r(8);
  CHECK(!Model::FromTables(o, 3, 2, e, r).ok());
  CHECK(Model::FromTables(o, 3, 2, e, r, std::vector<float>(8)).ok());
}

TEST_CASE("probabilities of every candidate sum to 1 and follow the temperature", "[model]") {
  std::vector<float> s = {2.0f, -1.0f, 0.5f, 3.5f, -7.0f};
  for (float t : {0.25f, 1.0f, 3.0f}) {
    const double lse = LogSumExp(s.data(), s.size(), t);
    double sum = 0;
    for (float x : s) sum += SoftmaxProbability(x, t, lse);
    CHECK(sum == Approx(1.0).epsilon(1e-6));
  }
  // A lower temperature sharpens: the best candidate's probability grows.
  CHECK(SoftmaxProbability(3.5f, 0.5f, LogSumExp(s.data(), s.size(), 0.5f)) >
        SoftmaxProbability(3.5f, 2.0f, LogSumExp(s.data(), s.size(), 2.0f)));
  // Large scores do not overflow.
  std::vector<float> big = {1000.0f, 999.0f};
  const double lse = LogSumExp(big.data(), 2, 1.0f);
  CHECK(SoftmaxProbability(1000.0f, 1.0f, lse) == Approx(1 / (1 + std::exp(-1.0))));
  Calibration c;
  c.score_scale = 2;
  c.score_bias = -1;
  CHECK(PlattProbability(0.5f, c) == Approx(0.5f));
  CHECK(PlattProbability(3.0f, c) == Approx(1 / (1 + std::exp(-5.0))));
}

TEST_CASE("confidence is the logistic sigmoid and saturates without overflow") {
  CHECK(Confidence(0) == Approx(0.5f));
  CHECK(Confidence(2) == Approx(1 / (1 + std::exp(-2.0))));
  CHECK(Confidence(-2) == Approx(1 / (1 + std::exp(2.0))));
  CHECK(Confidence(1000) == 1.0f);
  CHECK(Confidence(-1000) == 0.0f);
}
