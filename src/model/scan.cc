#include "robocse/scan.h"

#include <algorithm>
#include <atomic>
#include <cassert>
#include <chrono>
#include <cmath>
#include <condition_variable>
#include <cstdlib>
#include <cstring>
#include <limits>
#include <mutex>
#include <new>
#include <thread>

#include <Eigen/Core>

#if defined(__AVX512VNNI__) && defined(__AVX512VL__)
#include <immintrin.h>
#define ROBOCSE_SCAN_VNNI 1
#endif

namespace robocse {
namespace {

constexpr uint32_t kStrideAlign = 32;  // one 256-bit chunk of codes: the scan's step
constexpr uint32_t kRowAlign = 8;      // a row's bytes are rounded up to this
constexpr float kInf = std::numeric_limits<float>::infinity();
// The unit roundoff of float.
constexpr double kU = 0x1p-24;

// Rounds a non-negative bound up by a margin covering its own float rounding.
float RoundUp(double x) {
  if (!std::isfinite(x)) return kInf;
  return static_cast<float>(x * (1.0 + 1e-6)) * (1.0f + 1e-6f);
}

// The compact scores of 8 rows e..e+7: scale * s_e * (sum_i q[i] (c_e[i] +
// 128) - 128 code_sum): the rows' codes are offset by +128 to be unsigned,
// the query's signed (zero past dim, so whatever a row's last load reads
// beyond its end counts nothing).
inline void Approx8(const int8_t* q, float scale, int32_t offset, const CompactTable& t, size_t e, uint32_t chunks,
                    float* out) {
  const size_t stride = t.stride();
  const uint8_t* rows = t.codes(e);
#ifdef ROBOCSE_SCAN_VNNI
  // Eight named accumulators (an array of them makes GCC copy registers
  // around every step).
  __m256i a0 = _mm256_setzero_si256(), a1 = a0, a2 = a0, a3 = a0, a4 = a0, a5 = a0, a6 = a0, a7 = a0;
  auto row = [&](int r, uint32_t c) {
    return _mm256_loadu_si256(reinterpret_cast<const __m256i*>(rows + r * stride + 32 * c));
  };
  for (uint32_t c = 0; c < chunks; ++c) {
    const __m256i qv = _mm256_load_si256(reinterpret_cast<const __m256i*>(q + 32 * c));
    a0 = _mm256_dpbusd_epi32(a0, row(0, c), qv);
    a1 = _mm256_dpbusd_epi32(a1, row(1, c), qv);
    a2 = _mm256_dpbusd_epi32(a2, row(2, c), qv);
    a3 = _mm256_dpbusd_epi32(a3, row(3, c), qv);
    a4 = _mm256_dpbusd_epi32(a4, row(4, c), qv);
    a5 = _mm256_dpbusd_epi32(a5, row(5, c), qv);
    a6 = _mm256_dpbusd_epi32(a6, row(6, c), qv);
    a7 = _mm256_dpbusd_epi32(a7, row(7, c), qv);
  }
  const __m256i t01 = _mm256_hadd_epi32(a0, a1), t23 = _mm256_hadd_epi32(a2, a3);
  const __m256i t45 = _mm256_hadd_epi32(a4, a5), t67 = _mm256_hadd_epi32(a6, a7);
  const __m256i u0 = _mm256_hadd_epi32(t01, t23), u1 = _mm256_hadd_epi32(t45, t67);
  const __m256i dots =
      _mm256_add_epi32(_mm256_permute2x128_si256(u0, u1, 0x20), _mm256_permute2x128_si256(u0, u1, 0x31));
  const __m256 adj = _mm256_cvtepi32_ps(_mm256_sub_epi32(dots, _mm256_set1_epi32(offset)));
  const __m256 scales = _mm256_mul_ps(_mm256_set1_ps(scale), _mm256_loadu_ps(t.scales() + e));
  _mm256_storeu_ps(out, _mm256_mul_ps(scales, adj));
#else
  const uint32_t n = chunks * kStrideAlign;
  for (int r = 0; r < 8; ++r) {
    const uint8_t* row = rows + r * stride;
    int32_t acc = 0;
    for (uint32_t i = 0; i < n; ++i) acc += static_cast<int32_t>(row[i]) * static_cast<int32_t>(q[i]);
    out[r] = (scale * t.scales()[e + r]) * static_cast<float>(acc - offset);
  }
#endif
}

// A query's floor over a range of rows: the k best lower bounds seen among
// the rows kept (a min-heap), and tau, the k-th of them once there are k
// (else -inf). Lower bounds are each row's own, so the k best of two
// ranges' heaps are the k best of both ranges.
struct FloorState {
  std::vector<float> heap;
  float tau = 0;
};

// A query vector prepared for the compact scan.
struct PreparedQuery {
  // The float query vector (dim). An Eigen vector, as Model's own query
  // vectors are: Eigen's kernels take the same path (and round the same
  // way) for equally aligned buffers, so the re-scored floats are bit for
  // bit the full scan's.
  Eigen::VectorXf q;
  int8_t* codes = nullptr;   // c_q, zero padded to a multiple of 32 bytes
  int32_t offset = 0;        // 128 * sum of c_q, what the rows' +128 adds
  float scale = 1;           // s_q
  float coef_residual = 0;   // multiplies a row's residual in err_e
  float coef_norm = 0;       // multiplies a row's norm in err_e
  bool compact = false;      // false: score the whole table from float32
  // During the scan of the rows before a split (all of them when the scan
  // is not split): see FloorState.
  FloorState lead;
};

double Norm(const float* x, uint32_t n) {
  double s = 0;
  for (uint32_t i = 0; i < n; ++i) s += static_cast<double>(x[i]) * x[i];
  return std::sqrt(s);
}

// Quantizes p->q into p->codes and sets the error coefficients; `rounding`
// bounds |served score - real <q, v_e>| + |real <q, v_e> - f| per unit of
// ||v_e|| (see scan.h). Leaves p->compact false when the vector is not finite.
void Prepare(PreparedQuery* p, uint32_t dim, uint32_t padded, double rounding) {
  double maxabs = 0;
  for (uint32_t i = 0; i < dim; ++i) maxabs = std::max(maxabs, std::fabs(static_cast<double>(p->q[i])));
  if (!std::isfinite(maxabs) || !std::isfinite(rounding) || maxabs > 1e30) return;
  const double s = maxabs > 0 ? maxabs / 127.0 : 1.0;
  double code_norm2 = 0, residual2 = 0;
  int32_t sum = 0;
  for (uint32_t i = 0; i < dim; ++i) {
    const double c = std::clamp(std::nearbyint(p->q[i] / s), -127.0, 127.0);
    p->codes[i] = static_cast<int8_t>(c);
    sum += static_cast<int32_t>(c);
    code_norm2 += c * c;
    const double r = p->q[i] - s * c;
    residual2 += r * r;
  }
  for (uint32_t i = dim; i < padded; ++i) p->codes[i] = 0;
  p->offset = 128 * sum;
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

// The bounds of 8 rows from their compact scores x: lower (lo) and upper
// (up) = x -+ err_e. A NaN bound (an infinite error of a non-finite row) is
// no bound: the row's lower bound is -inf and its upper +inf, so it is always
// a candidate and never sets tau. Returns whether a lower bound is above tau.
inline bool Bounds8(float cr, float cn, const float* residuals, const float* norms, const float* x, float tau,
                    float* lo, float* up) {
#ifdef ROBOCSE_SCAN_VNNI
  const __m256 v = _mm256_loadu_ps(x);
  const __m256 absv = _mm256_andnot_ps(_mm256_set1_ps(-0.0f), v);
  __m256 err = _mm256_fmadd_ps(_mm256_set1_ps(cr), _mm256_loadu_ps(residuals),
                               _mm256_mul_ps(_mm256_set1_ps(cn), _mm256_loadu_ps(norms)));
  err = _mm256_fmadd_ps(_mm256_set1_ps(5e-7f), absv, err);
  err = _mm256_fmadd_ps(err, _mm256_set1_ps(1.0f + 1e-6f), _mm256_set1_ps(std::numeric_limits<float>::min()));
  __m256 l = _mm256_sub_ps(v, err), h = _mm256_add_ps(v, err);
  l = _mm256_blendv_ps(l, _mm256_set1_ps(-kInf), _mm256_cmp_ps(l, l, _CMP_UNORD_Q));
  h = _mm256_blendv_ps(h, _mm256_set1_ps(kInf), _mm256_cmp_ps(h, h, _CMP_UNORD_Q));
  _mm256_store_ps(lo, l);
  _mm256_storeu_ps(up, h);
  return _mm256_movemask_ps(_mm256_cmp_ps(l, _mm256_set1_ps(tau), _CMP_GT_OQ)) != 0;
#else
  bool any = false;
  for (int r = 0; r < 8; ++r) {
    const float err = RowError(cr, cn, residuals[r], norms[r], x[r]);
    const float l = x[r] - err, h = x[r] + err;
    lo[r] = std::isnan(l) ? -kInf : l;
    up[r] = std::isnan(h) ? kInf : h;
    any |= lo[r] > tau;
  }
  return any;
#endif
}

// One row's codes (written to c) and terms.
struct RowCode {
  float scale, residual, norm;
};

// The codes of row v: c_i = clamp(round(v_i / s), -127, 127) + 128 with
// s = max |v_i| / 127, its float scale, and upper bounds of its residual
// norm ||v - s_f c|| and its norm. Any code is sound, since the residual
// is measured against the codes chosen; the sums are taken in double, far
// inside RoundUp's margin in any order. A row with a value that is not
// finite (or so large that its norm overflows) gets infinite terms.
RowCode QuantizeRow(const float* v, uint32_t dim, uint8_t* c) {
  constexpr RowCode kUnbounded{1.0f, kInf, kInf};
  uint32_t i = 0;
#ifdef ROBOCSE_SCAN_VNNI
  __m256 vmax = _mm256_setzero_ps(), bad = _mm256_setzero_ps();
  __m256d n0 = _mm256_setzero_pd(), n1 = n0;
  const __m256 sign = _mm256_set1_ps(-0.0f);
  for (; i + 8 <= dim; i += 8) {
    const __m256 x = _mm256_loadu_ps(v + i);
    bad = _mm256_or_ps(bad, _mm256_cmp_ps(x, x, _CMP_UNORD_Q));
    vmax = _mm256_max_ps(vmax, _mm256_andnot_ps(sign, x));
    const __m256d lo = _mm256_cvtps_pd(_mm256_castps256_ps128(x)), hi = _mm256_cvtps_pd(_mm256_extractf128_ps(x, 1));
    n0 = _mm256_fmadd_pd(lo, lo, n0);
    n1 = _mm256_fmadd_pd(hi, hi, n1);
  }
  alignas(32) float mx[8];
  alignas(32) double nn[4];
  _mm256_store_ps(mx, vmax);
  _mm256_store_pd(nn, _mm256_add_pd(n0, n1));
  bool finite = _mm256_movemask_ps(bad) == 0;
  double maxabs = 0, norm2 = nn[0] + nn[1] + nn[2] + nn[3];
  for (float m : mx) maxabs = std::max(maxabs, static_cast<double>(m));
#else
  bool finite = true;
  double maxabs = 0, norm2 = 0;
#endif
  for (uint32_t j = i; j < dim; ++j) {
    finite = finite && std::isfinite(v[j]);
    maxabs = std::max(maxabs, std::fabs(static_cast<double>(v[j])));
    norm2 += static_cast<double>(v[j]) * v[j];
  }
  if (!finite || !std::isfinite(maxabs) || maxabs > 1e30) return kUnbounded;
  const double s = maxabs > 0 ? maxabs / 127.0 : 1.0;
  const float sf = static_cast<float>(s);
  if (!(1.0 / s < 1e38)) {
    // So small (|v_i| below about 1e-36) that 1 / s would overflow float:
    // every code 0, the residual the row.
    std::memset(c, 128, dim);
    return RowCode{sf, RoundUp(std::sqrt(norm2)), RoundUp(std::sqrt(norm2))};
  }
  const float inv = static_cast<float>(1.0 / s);
  double residual2 = 0;
  i = 0;
#ifdef ROBOCSE_SCAN_VNNI
  __m256d r0 = _mm256_setzero_pd(), r1 = r0;
  const __m256 vinv = _mm256_set1_ps(inv), lim = _mm256_set1_ps(127.0f);
  const __m256d vsf = _mm256_set1_pd(static_cast<double>(sf));
  for (; i + 8 <= dim; i += 8) {
    const __m256 x = _mm256_loadu_ps(v + i);
    __m256 q = _mm256_round_ps(_mm256_mul_ps(x, vinv), _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
    q = _mm256_min_ps(_mm256_max_ps(q, _mm256_sub_ps(_mm256_setzero_ps(), lim)), lim);
    const __m256i qi = _mm256_add_epi32(_mm256_cvtps_epi32(q), _mm256_set1_epi32(128));
    _mm_storel_epi64(reinterpret_cast<__m128i*>(c + i), _mm256_cvtepi32_epi8(qi));
    const __m256d xl = _mm256_cvtps_pd(_mm256_castps256_ps128(x)), xh = _mm256_cvtps_pd(_mm256_extractf128_ps(x, 1));
    const __m256d ql = _mm256_cvtps_pd(_mm256_castps256_ps128(q)), qh = _mm256_cvtps_pd(_mm256_extractf128_ps(q, 1));
    const __m256d dl = _mm256_fnmadd_pd(vsf, ql, xl), dh = _mm256_fnmadd_pd(vsf, qh, xh);
    r0 = _mm256_fmadd_pd(dl, dl, r0);
    r1 = _mm256_fmadd_pd(dh, dh, r1);
  }
  alignas(32) double rr[4];
  _mm256_store_pd(rr, _mm256_add_pd(r0, r1));
  residual2 = rr[0] + rr[1] + rr[2] + rr[3];
#endif
  for (uint32_t j = i; j < dim; ++j) {
    const double q = std::clamp(static_cast<double>(std::nearbyint(v[j] * inv)), -127.0, 127.0);
    c[j] = static_cast<uint8_t>(static_cast<int>(q) + 128);
    const double r = v[j] - static_cast<double>(sf) * q;
    residual2 += r * r;
  }
  return RowCode{sf, RoundUp(std::sqrt(residual2)), RoundUp(std::sqrt(norm2))};
}

}  // namespace

void CompactTable::Free::operator()(uint8_t* p) const { std::free(p); }

namespace {
uint32_t StrideFor(uint32_t dim) {
  return std::max<uint32_t>(kRowAlign, (dim + kRowAlign - 1) / kRowAlign * kRowAlign);
}
// Eight rows of padding at the end so that the scan's 8-row kernel never
// needs a separate tail, and 64 bytes for its last loads past a row's end.
size_t CodeBytesFor(size_t n, uint32_t dim) { return (n + 8) * StrideFor(dim) + 64; }
}  // namespace

CompactTable CompactTable::Start(size_t n, uint32_t dim) { return Start(n, dim, CompactTable(), false); }

bool CompactTable::Fits(size_t n, uint32_t dim) const {
  return codes_ != nullptr && codes_capacity_ >= CodeBytesFor(n, dim);
}

CompactTable CompactTable::Start(size_t n, uint32_t dim, CompactTable&& reuse, bool keep_rows) {
  CompactTable t;
  t.rows_ = n;
  t.dim_ = dim;
  t.stride_ = StrideFor(dim);
  const size_t bytes = CodeBytesFor(n, dim);
  // Rows whose codes and terms stay as they are.
  const size_t kept = keep_rows && reuse.dim_ == dim && reuse.Fits(n, dim) ? std::min(n, reuse.rows_) : 0;
  uint8_t* mem = nullptr;
  if (reuse.Fits(n, dim)) {
    t.codes_ = std::move(reuse.codes_);
    t.codes_capacity_ = reuse.codes_capacity_;
    mem = t.codes_.get();
    t.scales_ = std::move(reuse.scales_);
    t.residuals_ = std::move(reuse.residuals_);
    t.norms_ = std::move(reuse.norms_);
  } else {
    // Room to grow, for a later table that reuses this memory (mapped only
    // when used).
    const size_t capacity = (bytes + bytes / 16 + 63) / 64 * 64;
    mem = static_cast<uint8_t*>(std::aligned_alloc(64, capacity));
    if (mem == nullptr) throw std::bad_alloc();
    t.codes_.reset(mem);
    t.codes_capacity_ = capacity;
    PrepareForFill(mem, bytes);
  }
  reuse = CompactTable();
  // Only what no row's codes cover: the padding rows and the bytes past the
  // last. A row's bytes past dim are set by FillRows.
  std::memset(mem + n * t.stride_, 128, bytes - n * t.stride_);
  for (std::vector<float>* terms : {&t.scales_, &t.residuals_, &t.norms_}) {
    terms->resize(n + 8);
    std::fill(terms->begin() + static_cast<std::ptrdiff_t>(kept), terms->end(), 0.0f);
  }
  return t;
}

void CompactTable::FillRows(size_t first, size_t count, const float* rows) {
  uint8_t* mem = codes_.get();
  for (size_t i = 0; i < count; ++i) {
    const size_t e = first + i;
    uint8_t* c = mem + e * stride_;
    const RowCode rc = QuantizeRow(rows + i * dim_, dim_, c);
    if (stride_ > dim_) std::memset(c + dim_, 128, stride_ - dim_);
    scales_[e] = rc.scale;
    residuals_[e] = rc.residual;
    norms_[e] = rc.norm;
  }
}

CompactTable CompactTable::Build(const float* rows, size_t n, uint32_t dim) {
  CompactTable t = Start(n, dim);
  t.FillRows(0, n, rows);
  return t;
}

size_t CompactTable::BytesFor(size_t n, uint32_t dim) {
  return (n + 8) * (StrideFor(dim) + 3 * sizeof(float)) + 64;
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

// The answer once the scan has set the query's compact scores (approx),
// upper bounds and tau, the k-th best lower bound among the rows kept.
void Finish(const Model& model, const CompactTable& table, const EntityQuery& q, const PreparedQuery& p,
            float tau, const float* upper, float* approx, EntityAnswer* out) {
  const size_t n = table.rows();
  thread_local std::vector<float> cand_scores;
  thread_local std::vector<uint32_t> cands;
  // Blocks of 16 rows whose upper bounds are all below tau are skipped
  // whole (a plain maximum that vectorizes).
  // Grown only: resizing down and up again would zero the whole table's
  // worth each query.
  if (cands.size() < n) cands.resize(n);
  uint32_t* cand = cands.data();
  const float* up = upper;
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
  if (cand_scores.size() < count) cand_scores.resize(count);
  for (size_t i = 0; i < count; ++i) {
    const float s = ExactScore(model, q, p.q.data(), cand[i]);
    cand_scores[i] = s;
    approx[cand[i]] = s;
  }
  // Candidates are in ascending id order, so TopK's tie rule (smaller index
  // first) is the full scan's (smaller id first).
  std::function<bool(uint32_t)> exclude;
  if (q.exclude) exclude = [&](uint32_t i) { return q.exclude(cand[i]); };
  std::vector<ScoredId> top = TopK(cand_scores.data(), count, q.k, exclude);
  for (ScoredId& s : top) s.id = cand[s.id];
  out->top = std::move(top);
  out->log_normalizer = out->top.empty() ? 0.0 : LogSumExp(approx, n, q.temperature);
  out->rescored = count;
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
  thread_local std::vector<uint8_t> code_storage;
  thread_local std::vector<size_t> which;
  which.clear();
  if (prepared.size() < queries.size()) prepared.resize(queries.size());
  // Each query's codes: dim rounded up to the scan's 32-byte step.
  const uint32_t qbytes = usable ? (dim + kStrideAlign - 1) / kStrideAlign * kStrideAlign : 0;
  code_storage.resize(queries.size() * qbytes + 64);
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
    p.codes = reinterpret_cast<int8_t*>(code_base + which.size() * qbytes);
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
    Prepare(&p, dim, qbytes, rounding);
    if (!p.compact) {
      AnswerWhole(model, q, &out[i]);
      continue;
    }
    which.push_back(i);
  }
  if (which.empty()) return;

  // One pass over the table for every compact query: blocks of rows small
  // enough to stay in the first-level cache while each query passes over
  // them. For each 8 rows: the compact scores, their bounds, and tau kept
  // up to date (rows whose lower bound beats it enter the query's floor).
  const size_t m = which.size();
  thread_local std::vector<float> approx_storage, upper_storage;
  // Each query's scores padded to a multiple of 8 rows.
  const size_t n_pad = (n + 7) / 8 * 8;
  approx_storage.resize(m * n_pad);
  upper_storage.resize(m * n_pad);
  // Named here, not through the thread_local names, so that a helper
  // thread scanning part of the rows writes this thread's arrays.
  float* const approx = approx_storage.data();
  float* const upper = upper_storage.data();
  std::vector<PreparedQuery>& prep = prepared;
  const std::vector<size_t>& which_q = which;
  for (size_t j = 0; j < m; ++j) {
    PreparedQuery& p = prep[which_q[j]];
    p.lead.heap.clear();
    p.lead.tau = -kInf;
  }
  const uint32_t chunks = qbytes / kStrideAlign;
  const float* residuals = table.residuals();
  const float* norms = table.norms();
  constexpr size_t kBlock = 64;
  // Several queries pass over each block in turn, which hides the table's
  // stream from the hardware prefetcher: the first query fetches the rows
  // ahead itself. (One query alone streams, which the hardware follows.)
  constexpr size_t kPrefetchRows = 2 * kBlock;
  const bool prefetch = m > 1;
  // Rows [from, to) (from a multiple of kBlock) for every compact query,
  // with each query's floor from floor_of(j).
  auto scan = [&, approx, upper](size_t from, size_t to, auto floor_of) {
    for (size_t base = from; base < to; base += kBlock) {
      const size_t end = std::min(to, base + kBlock);
      for (size_t j = 0; j < m; ++j) {
        PreparedQuery& p = prep[which_q[j]];
        const EntityQuery& q = queries[which_q[j]];
        FloorState& f = floor_of(j);
        float* a = approx + j * n_pad;
        float* up = upper + j * n_pad;
        const float cr = p.coef_residual, cn = p.coef_norm;
        // Rows past n are the table's zero padding; their scores land in
        // the query's slack and are never read.
        for (size_t e = base; e < end; e += 8) {
          if (prefetch && j == 0 && e + kPrefetchRows + 8 <= to) {
            // The rows two blocks ahead, while the first query passes.
            const char* rows = reinterpret_cast<const char*>(table.codes(e + kPrefetchRows));
            for (size_t off = 0; off < 8 * size_t{table.stride()}; off += 64) __builtin_prefetch(rows + off, 0, 3);
          }
          Approx8(p.codes, p.scale, p.offset, table, e, chunks, a + e);
          alignas(32) float lo[8];
          if (!Bounds8(cr, cn, residuals + e, norms + e, a + e, f.tau, lo, up + e)) continue;
          for (int r = 0; r < 8; ++r) {
            const size_t id = e + static_cast<size_t>(r);
            if (!(lo[r] > f.tau) || id >= n) continue;
            if (q.exclude && q.exclude(static_cast<uint32_t>(id))) continue;
            f.heap.push_back(lo[r]);
            std::push_heap(f.heap.begin(), f.heap.end(), std::greater<float>());
            if (f.heap.size() > q.k) {
              std::pop_heap(f.heap.begin(), f.heap.end(), std::greater<float>());
              f.heap.pop_back();
            }
            if (f.heap.size() == q.k) f.tau = f.heap.front();
          }
        }
      }
    }
  };
  auto lead_of = [&](size_t j) -> FloorState& { return prep[which_q[j]].lead; };
  bool split = options.helper != nullptr && m <= options.max_split_queries &&
               n >= std::max<size_t>(options.min_split_rows, 2 * kBlock);
  for (size_t j = 0; split && j < m; ++j) split = !queries[which_q[j]].exclude;
  if (split) {
    ScanHelper& helper = *options.helper;
    helper.Enter();
    // The rows in eight chunks that this thread and the helper claim in
    // turn, each with a floor of its own: a helper that begins late (or is
    // preempted) takes fewer chunks instead of holding this thread up.
    const size_t chunk = std::max(kBlock, (n / 8 + kBlock - 1) / kBlock * kBlock);
    const size_t chunks_n = (n + chunk - 1) / chunk;
    std::atomic<size_t> next{0};
    auto drain = [&](auto floor_of) {
      for (size_t c; (c = next.fetch_add(1, std::memory_order_relaxed)) < chunks_n;) {
        scan(c * chunk, std::min(n, (c + 1) * chunk), floor_of);
      }
    };
    std::vector<FloorState> tail(m);
    for (FloorState& f : tail) f.tau = -kInf;
    const bool started = helper.TryStart([&] { drain([&](size_t j) -> FloorState& { return tail[j]; }); });
    drain(lead_of);
    if (started) helper.Wait();
    helper.Leave();
    // tau as the unsplit scan ends with it: the k-th best lower bound of
    // the rows kept (-inf for fewer than k), from the two floors' k best.
    // So the rows re-scored, and the answer, are the unsplit scan's, bit
    // for bit.
    for (size_t j = 0; j < m; ++j) {
      FloorState& f = prep[which_q[j]].lead;
      const size_t k = queries[which_q[j]].k;
      std::vector<float>& both = f.heap;
      both.insert(both.end(), tail[j].heap.begin(), tail[j].heap.end());
      if (both.size() < k) {
        f.tau = -kInf;
      } else {
        std::nth_element(both.begin(), both.begin() + static_cast<std::ptrdiff_t>(k - 1), both.end(),
                         std::greater<float>());
        f.tau = both[k - 1];
      }
    }
  } else {
    scan(0, n, lead_of);
  }
  for (size_t j = 0; j < m; ++j) {
    const size_t i = which_q[j];
    Finish(model, table, queries[i], prep[i], prep[i].lead.tau, upper + j * n_pad, approx + j * n_pad, &out[i]);
  }
}

// ---- ScanHelper ----

// How long after two scans overlapped no scan is split: 0.1 s.
constexpr int64_t kQuietNanos = 100'000'000;

struct ScanHelper::State {
  std::mutex mu;
  std::condition_variable cv;
  std::function<void()> task;  // guarded by mu: set while a task waits or runs
  bool running = false;        // guarded by mu
  bool stop = false;           // guarded by mu
  std::atomic<int> scans{0};
  // When a scan last began while another was under way (steady clock).
  std::atomic<int64_t> last_overlap_ns{std::numeric_limits<int64_t>::min() / 2};
  std::atomic<uint64_t> helped{0};
  std::thread thread;
};

ScanHelper::ScanHelper() : state_(std::make_unique<State>()) {
  State* st = state_.get();
  st->thread = std::thread([st] {
    std::unique_lock<std::mutex> l(st->mu);
    while (true) {
      st->cv.wait(l, [st] { return st->stop || (st->task && !st->running); });
      if (st->task && !st->running) {
        st->running = true;
        std::function<void()> task = st->task;
        l.unlock();
        task();
        l.lock();
        st->task = nullptr;
        st->running = false;
        st->cv.notify_all();
        continue;
      }
      if (st->stop) return;
    }
  });
}

ScanHelper::~ScanHelper() {
  {
    std::lock_guard<std::mutex> l(state_->mu);
    state_->stop = true;
  }
  state_->cv.notify_all();
  state_->thread.join();
}

namespace {
int64_t SteadyNanos() {
  return std::chrono::duration_cast<std::chrono::nanoseconds>(std::chrono::steady_clock::now().time_since_epoch())
      .count();
}
}  // namespace

void ScanHelper::Enter() {
  if (state_->scans.fetch_add(1, std::memory_order_acq_rel) >= 1) {
    state_->last_overlap_ns.store(SteadyNanos(), std::memory_order_relaxed);
  }
}
void ScanHelper::Leave() { state_->scans.fetch_sub(1, std::memory_order_acq_rel); }

bool ScanHelper::TryStart(std::function<void()> task) {
  State& st = *state_;
  if (st.scans.load(std::memory_order_acquire) != 1) return false;
  // Scans overlapped lately: the queries come from many clients at once and
  // the cores are busy with them; a split would only add a thread.
  if (SteadyNanos() - st.last_overlap_ns.load(std::memory_order_relaxed) < kQuietNanos) return false;
  {
    std::lock_guard<std::mutex> l(st.mu);
    if (st.task || st.stop) return false;
    st.task = std::move(task);
  }
  st.cv.notify_all();
  st.helped.fetch_add(1, std::memory_order_relaxed);
  return true;
}

void ScanHelper::Wait() {
  State& st = *state_;
  std::unique_lock<std::mutex> l(st.mu);
  if (st.task && !st.running) {
    st.task = nullptr;  // not begun: withdrawn, never to run
    return;
  }
  st.cv.wait(l, [&st] { return !st.task; });
}

uint64_t ScanHelper::helped() const { return state_->helped.load(std::memory_order_relaxed); }

}  // namespace robocse
