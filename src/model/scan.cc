#include "robocse/scan.h"

#include <algorithm>
#include <cassert>
#include <cmath>
#include <cstdlib>
#include <cstring>
#include <limits>
#include <new>

#include <Eigen/Core>

#if defined(__AVX512VNNI__) && defined(__AVX512VL__)
#include <immintrin.h>
#define ROBOCSE_SCAN_VNNI 1
#endif

namespace robocse {
namespace {

constexpr uint32_t kStrideAlign = 32;  // one 256-bit chunk of codes
constexpr float kInf = std::numeric_limits<float>::infinity();
// The unit roundoff of float.
constexpr double kU = 0x1p-24;

// Rounds a non-negative bound up by a margin covering its own float rounding.
float RoundUp(double x) {
  if (!std::isfinite(x)) return kInf;
  return static_cast<float>(x * (1.0 + 1e-6)) * (1.0f + 1e-6f);
}

// The compact scores of 8 rows e..e+7: scale * s_e * (sum_i q[i] c_e[i] -
// 128 code_sum_e) (the query's codes are offset by +128 to be unsigned).
inline void Approx8(const uint8_t* q, float scale, const CompactTable& t, size_t e, uint32_t chunks, float* out) {
  const size_t stride = t.stride();
  const int8_t* rows = t.codes(e);
#ifdef ROBOCSE_SCAN_VNNI
  // Eight named accumulators (an array of them makes GCC copy registers
  // around every step).
  __m256i a0 = _mm256_setzero_si256(), a1 = a0, a2 = a0, a3 = a0, a4 = a0, a5 = a0, a6 = a0, a7 = a0;
  auto row = [&](int r, uint32_t c) {
    return _mm256_load_si256(reinterpret_cast<const __m256i*>(rows + r * stride + 32 * c));
  };
  for (uint32_t c = 0; c < chunks; ++c) {
    const __m256i qv = _mm256_load_si256(reinterpret_cast<const __m256i*>(q + 32 * c));
    a0 = _mm256_dpbusd_epi32(a0, qv, row(0, c));
    a1 = _mm256_dpbusd_epi32(a1, qv, row(1, c));
    a2 = _mm256_dpbusd_epi32(a2, qv, row(2, c));
    a3 = _mm256_dpbusd_epi32(a3, qv, row(3, c));
    a4 = _mm256_dpbusd_epi32(a4, qv, row(4, c));
    a5 = _mm256_dpbusd_epi32(a5, qv, row(5, c));
    a6 = _mm256_dpbusd_epi32(a6, qv, row(6, c));
    a7 = _mm256_dpbusd_epi32(a7, qv, row(7, c));
  }
  const __m256i t01 = _mm256_hadd_epi32(a0, a1), t23 = _mm256_hadd_epi32(a2, a3);
  const __m256i t45 = _mm256_hadd_epi32(a4, a5), t67 = _mm256_hadd_epi32(a6, a7);
  const __m256i u0 = _mm256_hadd_epi32(t01, t23), u1 = _mm256_hadd_epi32(t45, t67);
  const __m256i dots =
      _mm256_add_epi32(_mm256_permute2x128_si256(u0, u1, 0x20), _mm256_permute2x128_si256(u0, u1, 0x31));
  const __m256i sums = _mm256_loadu_si256(reinterpret_cast<const __m256i*>(t.code_sums() + e));
  const __m256 adj = _mm256_cvtepi32_ps(_mm256_sub_epi32(dots, _mm256_slli_epi32(sums, 7)));
  const __m256 scales = _mm256_mul_ps(_mm256_set1_ps(scale), _mm256_loadu_ps(t.scales() + e));
  _mm256_storeu_ps(out, _mm256_mul_ps(scales, adj));
#else
  const uint32_t n = chunks * kStrideAlign;
  for (int r = 0; r < 8; ++r) {
    const int8_t* row = rows + r * stride;
    int32_t acc = 0;
    for (uint32_t i = 0; i < n; ++i) acc += static_cast<int32_t>(q[i]) * static_cast<int32_t>(row[i]);
    out[r] = (scale * t.scales()[e + r]) * static_cast<float>(acc - 128 * t.code_sums()[e + r]);
  }
#endif
}

// A query vector prepared for the compact scan.
struct PreparedQuery {
  // The float query vector (dim). An Eigen vector, as Model's own query
  // vectors are: Eigen's kernels take the same path (and round the same
  // way) for equally aligned buffers, so the re-scored floats are bit for
  // bit the full scan's.
  Eigen::VectorXf q;
  uint8_t* codes = nullptr;  // stride bytes, c_q + 128
  float scale = 1;           // s_q
  float coef_residual = 0;   // multiplies a row's residual in err_e
  float coef_norm = 0;       // multiplies a row's norm in err_e
  bool compact = false;      // false: score the whole table from float32
};

double Norm(const float* x, uint32_t n) {
  double s = 0;
  for (uint32_t i = 0; i < n; ++i) s += static_cast<double>(x[i]) * x[i];
  return std::sqrt(s);
}

// Quantizes p->q into p->codes and sets the error coefficients; `rounding`
// bounds |served score - real <q, v_e>| + |real <q, v_e> - f| per unit of
// ||v_e|| (see scan.h). Leaves p->compact false when the vector is not finite.
void Prepare(PreparedQuery* p, uint32_t dim, uint32_t stride, double rounding) {
  double maxabs = 0;
  for (uint32_t i = 0; i < dim; ++i) maxabs = std::max(maxabs, std::fabs(static_cast<double>(p->q[i])));
  if (!std::isfinite(maxabs) || !std::isfinite(rounding) || maxabs > 1e30) return;
  const double s = maxabs > 0 ? maxabs / 127.0 : 1.0;
  double code_norm2 = 0, residual2 = 0;
  for (uint32_t i = 0; i < dim; ++i) {
    const double c = std::clamp(std::nearbyint(p->q[i] / s), -127.0, 127.0);
    p->codes[i] = static_cast<uint8_t>(static_cast<int>(c) + 128);
    code_norm2 += c * c;
    const double r = p->q[i] - s * c;
    residual2 += r * r;
  }
  for (uint32_t i = dim; i < stride; ++i) p->codes[i] = 128;
  p->scale = static_cast<float>(s);
  // The scan computes scale * s_e * <c_q, c_e>, and scale is s rounded to
  // float: the scale's own rounding is a relative u of the compact score,
  // covered with the score's other roundings in RowError.
  p->coef_residual = RoundUp(s * std::sqrt(code_norm2));
  p->coef_norm = RoundUp(std::sqrt(residual2) + rounding);
  p->compact = std::isfinite(p->coef_residual) && std::isfinite(p->coef_norm);
}

// err_e of scan.h for one row, given its compact score.
inline float RowError(float coef_residual, float coef_norm, float residual, float norm, float approx) {
  // 8u of |approx| covers the float roundings of the compact score (code
  // sum to float, two products, the query scale) with room to spare; the
  // final factor covers the roundings of this sum.
  const float e = coef_residual * residual + coef_norm * norm + 5e-7f * std::fabs(approx);
  return e * (1.0f + 1e-6f) + std::numeric_limits<float>::min();
}

}  // namespace

void CompactTable::Free::operator()(int8_t* p) const { std::free(p); }

CompactTable CompactTable::Build(const float* rows, size_t n, uint32_t dim) {
  CompactTable t;
  t.rows_ = n;
  t.dim_ = dim;
  t.stride_ = (dim + kStrideAlign - 1) / kStrideAlign * kStrideAlign;
  if (t.stride_ == 0) t.stride_ = kStrideAlign;
  // Eight rows of padding at the end so that the scan's 8-row kernel never
  // needs a separate tail.
  const size_t bytes = (n + 8) * t.stride_;
  auto* mem = static_cast<int8_t*>(std::aligned_alloc(64, (bytes + 63) / 64 * 64));
  if (mem == nullptr) throw std::bad_alloc();
  t.codes_.reset(mem);
  std::memset(mem, 0, bytes);
  t.scales_.assign(n + 8, 0.0f);
  t.code_sums_.assign(n + 8, 0);
  t.residuals_.assign(n + 8, 0.0f);
  t.norms_.assign(n + 8, 0.0f);
  for (size_t e = 0; e < n; ++e) {
    const float* v = rows + e * dim;
    int8_t* c = mem + e * t.stride_;
    double maxabs = 0, norm2 = 0;
    bool finite = true;
    for (uint32_t i = 0; i < dim; ++i) {
      finite = finite && std::isfinite(v[i]);
      maxabs = std::max(maxabs, std::fabs(static_cast<double>(v[i])));
      norm2 += static_cast<double>(v[i]) * v[i];
    }
    if (!finite || maxabs > 1e30) {
      t.scales_[e] = 1.0f;
      t.residuals_[e] = kInf;
      t.norms_[e] = kInf;
      continue;
    }
    const double s = maxabs > 0 ? maxabs / 127.0 : 1.0;
    const float sf = static_cast<float>(s);
    double residual2 = 0;
    int32_t sum = 0;
    for (uint32_t i = 0; i < dim; ++i) {
      const double q = std::clamp(std::nearbyint(v[i] / s), -127.0, 127.0);
      c[i] = static_cast<int8_t>(q);
      sum += static_cast<int32_t>(q);
      // The residual against the float scale the scan multiplies by.
      const double r = v[i] - static_cast<double>(sf) * q;
      residual2 += r * r;
    }
    t.scales_[e] = sf;
    t.code_sums_[e] = sum;
    t.residuals_[e] = RoundUp(std::sqrt(residual2));
    t.norms_[e] = RoundUp(std::sqrt(norm2));
  }
  return t;
}

size_t CompactTable::BytesFor(size_t n, uint32_t dim) {
  const size_t stride = std::max<size_t>(kStrideAlign, (dim + kStrideAlign - 1) / kStrideAlign * kStrideAlign);
  return (n + 8) * (stride + sizeof(Row));
}

namespace {

// The whole-table answer: exactly what the service computed before the
// compact scan existed.
void AnswerWhole(const Model& model, const EntityQuery& q, EntityAnswer* out) {
  thread_local std::vector<float> scores;
  const size_t n = model.num_entities();
  scores.resize(n);
  if (q.head) {
    model.ScoreHeads(q.r, q.t, scores.data());
  } else {
    model.ScoreTails(q.h, q.r, scores.data());
  }
  out->top = TopK(scores.data(), n, q.k, q.exclude);
  out->log_normalizer = out->top.empty() ? 0.0 : LogSumExp(scores.data(), n, q.temperature);
  out->rescored = n;
  out->compact = false;
}

// The exact served score of entity e for query q (bit for bit the float
// ScoreTails / ScoreHeads give it).
inline float ExactScore(const Model& model, const EntityQuery& q, const float* qvec, EntityId e) {
  if (!q.head || model.reciprocal()) return kernels::ServedDot(qvec, model.entity(e), model.dim());
  return model.ScoreHead(Triple{e, q.r, q.t});
}

void Finish(const Model& model, const CompactTable& table, const EntityQuery& q, const PreparedQuery& p,
            float* approx, EntityAnswer* out) {
  const size_t n = table.rows();
  thread_local std::vector<float> lower, upper, cand_scores;
  thread_local std::vector<uint32_t> cands;
  lower.resize(n);
  upper.resize(n);
  const float* residuals = table.residuals();
  const float* norms = table.norms();
  const float cr = p.coef_residual, cn = p.coef_norm;
  for (size_t e = 0; e < n; ++e) {
    const float err = RowError(cr, cn, residuals[e], norms[e], approx[e]);
    // A NaN bound (an infinite error of a non-finite row) is no bound: the
    // row is always a candidate and never sets tau.
    const float lo = approx[e] - err, hi = approx[e] + err;
    lower[e] = std::isnan(lo) ? -kInf : lo;
    upper[e] = std::isnan(hi) ? kInf : hi;
  }
  // tau: the k-th best lower bound among the rows kept.
  const std::vector<ScoredId> floor = TopK(lower.data(), n, q.k, q.exclude);
  float tau = -kInf;
  if (floor.size() == std::min(q.k, n) && !floor.empty() && !std::isnan(floor.back().score)) {
    tau = floor.back().score;
  }
  // Blocks of 16 rows whose upper bounds are all below tau are skipped
  // whole (a plain maximum that vectorizes).
  cands.resize(n);
  uint32_t* cand = cands.data();
  const float* up = upper.data();
  size_t count = 0;
  constexpr size_t kBlock = 16;
  size_t e = 0;
  for (; e + kBlock <= n; e += kBlock) {
    float block_max = -kInf;
    for (size_t j = e; j < e + kBlock; ++j) block_max = std::max(block_max, up[j]);
    if (block_max < tau) continue;
    for (size_t j = e; j < e + kBlock; ++j) {
      cand[count] = static_cast<uint32_t>(j);
      count += !(up[j] < tau);
    }
  }
  for (; e < n; ++e) {
    cand[count] = static_cast<uint32_t>(e);
    count += !(up[e] < tau);
  }
  cands.resize(count);
  cand_scores.resize(cands.size());
  for (size_t i = 0; i < cands.size(); ++i) {
    const float s = ExactScore(model, q, p.q.data(), cands[i]);
    cand_scores[i] = s;
    approx[cands[i]] = s;
  }
  // Candidates are in ascending id order, so TopK's tie rule (smaller index
  // first) is the full scan's (smaller id first).
  std::function<bool(uint32_t)> exclude;
  if (q.exclude) exclude = [&](uint32_t i) { return q.exclude(cands[i]); };
  std::vector<ScoredId> top = TopK(cand_scores.data(), cands.size(), q.k, exclude);
  for (ScoredId& s : top) s.id = cands[s.id];
  out->top = std::move(top);
  out->log_normalizer = out->top.empty() ? 0.0 : LogSumExp(approx, n, q.temperature);
  out->rescored = cands.size();
  out->compact = true;
}

}  // namespace

void AnswerEntityQueries(const Model& model, const CompactTable& table, std::span<const EntityQuery> queries,
                         std::span<EntityAnswer> out, const ScanOptions& options) {
  assert(out.size() == queries.size());
  const size_t n = model.num_entities();
  const uint32_t dim = model.dim();
  const bool usable = table.rows() == n && table.dim() == dim && n >= std::max<size_t>(options.min_compact_rows, 8);
  // The queries that go through the compact scan, and their prepared vectors.
  thread_local std::vector<PreparedQuery> prepared;
  thread_local std::vector<uint8_t, std::allocator<uint8_t>> code_storage;
  thread_local std::vector<size_t> which;
  which.clear();
  if (prepared.size() < queries.size()) prepared.resize(queries.size());
  const uint32_t stride = usable ? table.stride() : 0;
  code_storage.resize(queries.size() * stride + 64);
  // 32-byte alignment for the scan's aligned loads.
  uint8_t* code_base = reinterpret_cast<uint8_t*>((reinterpret_cast<uintptr_t>(code_storage.data()) + 63) & ~uintptr_t{63});
  for (size_t i = 0; i < queries.size(); ++i) {
    const EntityQuery& q = queries[i];
    const size_t kfrac = std::max<size_t>(options.max_k_fraction, 1);
    if (!usable || q.k == 0 || q.k > n / kfrac) {
      AnswerWhole(model, q, &out[i]);
      continue;
    }
    PreparedQuery& p = prepared[i];
    p.q.resize(static_cast<Eigen::Index>(dim));
    p.compact = false;
    p.codes = code_base + which.size() * stride;
    // The rounding term per unit of ||v_e|| (scan.h): the served score
    // <q, v_e> summed in float is within d u sum |q_i v_i| <= d u ||q|| ||v_e||
    // of the real product; for a head query without reciprocal relations the
    // served score is f(e, r, t) computed through e's own query vector, and q
    // is W_r v_t rounded: both within (d + 5) u ||v_e|| ||P|| of the real f,
    // with ||P|| <= 2 ||r||_inf ||v_t||. Doubled for safety.
    double rounding;
    if (q.head) {
      model.HeadQueryVector(q.r, q.t, p.q.data());
    } else {
      model.TailQueryVector(q.h, q.r, p.q.data());
    }
    if (q.head && !model.reciprocal()) {
      double rmax = 0;
      const float* r = model.relation(q.r);
      for (uint32_t j = 0; j < dim; ++j) rmax = std::max(rmax, std::fabs(static_cast<double>(r[j])));
      rounding = 2.0 * (dim + 8) * kU * 2.0 * rmax * Norm(model.entity(q.t), dim) * 2.0;
    } else {
      rounding = 2.0 * (dim + 8) * kU * Norm(p.q.data(), dim);
    }
    Prepare(&p, dim, stride, rounding);
    if (!p.compact) {
      AnswerWhole(model, q, &out[i]);
      continue;
    }
    which.push_back(i);
  }
  if (which.empty()) return;

  // One pass over the table for every compact query: blocks of rows small
  // enough to stay in the first-level cache while each query passes over
  // them.
  const size_t m = which.size();
  thread_local std::vector<float> approx;
  // Each query's scores padded to a multiple of 8 rows.
  const size_t n_pad = (n + 7) / 8 * 8;
  approx.resize(m * n_pad);
  const uint32_t chunks = stride / kStrideAlign;
  constexpr size_t kBlock = 64;
  for (size_t base = 0; base < n; base += kBlock) {
    const size_t end = std::min(n, base + kBlock);
    for (size_t j = 0; j < m; ++j) {
      const PreparedQuery& p = prepared[which[j]];
      float* a = approx.data() + j * n_pad;
      // Rows past n are the table's zero padding; their scores land in
      // the query's slack and are never read.
      for (size_t e = base; e < end; e += 8) Approx8(p.codes, p.scale, table, e, chunks, a + e);
    }
  }
  for (size_t j = 0; j < m; ++j) {
    const size_t i = which[j];
    Finish(model, table, queries[i], prepared[i], approx.data() + j * n_pad, &out[i]);
  }
}

}  // namespace robocse
