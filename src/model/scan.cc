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
#if defined(ROBOCSE_SCAN_VNNI) && defined(__AVX512F__) && defined(__AVX512BW__)
#define ROBOCSE_SCAN_VNNI512 1
#endif

namespace robocse {
namespace {

constexpr size_t kTile = CompactTable::kTileRows;
// The scan's block: four tiles, the rows one pass of the kernel scores.
constexpr size_t kBlock = 4 * kTile;
// Queries the kernel scores together over a block.
constexpr size_t kQueryGroup = 4;
constexpr float kInf = std::numeric_limits<float>::infinity();
// The unit roundoff of float.
constexpr double kU = 0x1p-24;

// Rounds a non-negative bound up by a margin covering its own float rounding.
float RoundUp(double x) {
  if (!std::isfinite(x)) return kInf;
  return static_cast<float>(x * (1.0 + 1e-6)) * (1.0f + 1e-6f);
}

// Where code j of a row sits in the row's lane of its tile (the lane of row
// e starts at CompactTable::code_offset(e, 0)): group j / 4, byte j % 4.
constexpr size_t InLane(uint32_t j) { return 64 * size_t{j / 4} + j % 4; }
// Sets codes [from, to) of a lane to `code`.
inline void SetLane(uint8_t* lane, uint32_t from, uint32_t to, uint8_t code) {
  for (uint32_t j = from; j < to; ++j) lane[InLane(j)] = code;
}

// Group g (4 codes) of a query's codes, as one 32-bit word.
inline int32_t QueryWord(const int8_t* codes, uint32_t g) {
  int32_t w;
  std::memcpy(&w, codes + 4 * size_t{g}, sizeof(w));
  return w;
}

#ifdef ROBOCSE_SCAN_VNNI512
// acc + the dot products of a's unsigned and b's signed bytes, 4 by 4. In
// place: written with the intrinsic, GCC copies each of the kernel's
// accumulators to another register and back around every step.
inline __m512i Dpbusd(__m512i acc, __m512i a, __m512i b) {
  asm("vpdpbusd %2, %1, %0" : "+v"(acc) : "v"(a), "v"(b));
  return acc;
}
#endif

// The compact scores of the 64 rows [e, e + 64) (four tiles) for the Q
// queries of `codes` (their codes, zero past dim, so that the rows' codes
// of 128 there count nothing), `scales` (s_q) and `offsets` (128 times the
// sum of the query's codes, what the rows' +128 adds): out[q][i] =
// (s_q s_e) (sum_i c_q,i (c_e,i + 128) - offset). above[4 q + r] gets a bit
// for each row of tile r whose compact score is above taus[q] (only those
// rows' lower bounds can be). With `prefetch`, the 64 rows from there are
// fetched into the cache meanwhile.
template <size_t Q>
inline void Approx64(const CompactTable& t, size_t e, const int8_t* const* codes, const float* scales,
                     const int32_t* offsets, const float* taus, float* const* out, uint32_t* above,
                     const uint8_t* prefetch) {
#ifdef ROBOCSE_SCAN_VNNI512
  const uint32_t groups = t.stride() / 4;
  const size_t tile_bytes = t.tile_bytes();
  const uint8_t* base = t.tile(e);
  // 4 x Q accumulators of 16 rows each: each 64-byte load of a tile's group
  // is multiplied by Q broadcast query words.
  __m512i acc[4][Q];
#pragma GCC unroll 4
  for (size_t r = 0; r < 4; ++r) {
#pragma GCC unroll 4
    for (size_t q = 0; q < Q; ++q) acc[r][q] = _mm512_setzero_si512();
  }
  for (uint32_t g = 0; g < groups; ++g) {
    const uint8_t* p = base + 64 * size_t{g};
    if (prefetch != nullptr) {
#pragma GCC unroll 4
      for (size_t r = 0; r < 4; ++r)
        _mm_prefetch(reinterpret_cast<const char*>(prefetch + r * tile_bytes + 64 * size_t{g}), _MM_HINT_T0);
    }
    __m512i rows[4];
#pragma GCC unroll 4
    for (size_t r = 0; r < 4; ++r) rows[r] = _mm512_load_si512(p + r * tile_bytes);
#pragma GCC unroll 4
    for (size_t q = 0; q < Q; ++q) {
      const __m512i w = _mm512_set1_epi32(QueryWord(codes[q], g));
#pragma GCC unroll 4
      for (size_t r = 0; r < 4; ++r) acc[r][q] = Dpbusd(acc[r][q], rows[r], w);
    }
  }
#pragma GCC unroll 4
  for (size_t r = 0; r < 4; ++r) {
    const __m512 row_scales = _mm512_loadu_ps(t.scales() + e + r * kTile);
#pragma GCC unroll 4
    for (size_t q = 0; q < Q; ++q) {
      const __m512 adj = _mm512_cvtepi32_ps(_mm512_sub_epi32(acc[r][q], _mm512_set1_epi32(offsets[q])));
      const __m512 sc = _mm512_mul_ps(_mm512_set1_ps(scales[q]), row_scales);
      const __m512 x = _mm512_mul_ps(sc, adj);
      _mm512_storeu_ps(out[q] + e + r * kTile, x);
      above[4 * q + r] = _mm512_cmp_ps_mask(x, _mm512_set1_ps(taus[q]), _CMP_GT_OQ);
    }
  }
#else
  (void)prefetch;
  for (size_t q = 0; q < Q; ++q) {
    for (size_t i = 0; i < kBlock; ++i) {
      const uint8_t* lane = t.code_bytes() + t.code_offset(e + i, 0);
      int32_t acc = 0;
      for (uint32_t j = 0; j < t.stride(); ++j) {
        acc += static_cast<int32_t>(lane[InLane(j)]) * static_cast<int32_t>(codes[q][j]);
      }
      const float x = (scales[q] * t.scales()[e + i]) * static_cast<float>(acc - offsets[q]);
      out[q][e + i] = x;
      if (i % kTile == 0) above[4 * q + i / kTile] = 0;
      if (x > taus[q]) above[4 * q + i / kTile] |= uint32_t{1} << (i % kTile);
    }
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
  int8_t* codes = nullptr;   // c_q, zero padded to a multiple of 64 bytes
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

#ifdef ROBOCSE_SCAN_VNNI512
// err_e of 16 rows (RowError's sum, the same way).
inline __m512 Error16(float cr, float cn, const float* residuals, const float* norms, __m512 x) {
  __m512 err = _mm512_fmadd_ps(_mm512_set1_ps(cr), _mm512_loadu_ps(residuals),
                               _mm512_mul_ps(_mm512_set1_ps(cn), _mm512_loadu_ps(norms)));
  err = _mm512_fmadd_ps(_mm512_set1_ps(5e-7f), _mm512_abs_ps(x), err);
  return _mm512_fmadd_ps(err, _mm512_set1_ps(1.0f + 1e-6f),
                         _mm512_set1_ps(std::numeric_limits<float>::min()));
}
#endif

// The lower bounds lo = x - err_e of the 16 rows of a tile from their
// compact scores x. A NaN bound (an infinite error of a non-finite row) is
// no bound: the row's lower bound is -inf, so it never sets tau. Returns the
// rows whose lower bound is above tau, one bit each.
inline uint32_t Lower16(float cr, float cn, const float* residuals, const float* norms, const float* x,
                        float tau, float* lo) {
#ifdef ROBOCSE_SCAN_VNNI512
  const __m512 v = _mm512_loadu_ps(x);
  __m512 l = _mm512_sub_ps(v, Error16(cr, cn, residuals, norms, v));
  l = _mm512_mask_blend_ps(_mm512_cmp_ps_mask(l, l, _CMP_UNORD_Q), l, _mm512_set1_ps(-kInf));
  _mm512_storeu_ps(lo, l);
  return _mm512_cmp_ps_mask(l, _mm512_set1_ps(tau), _CMP_GT_OQ);
#else
  uint32_t above = 0;
  for (size_t r = 0; r < kTile; ++r) {
    const float l = x[r] - RowError(cr, cn, residuals[r], norms[r], x[r]);
    lo[r] = std::isnan(l) ? -kInf : l;
    if (lo[r] > tau) above |= uint32_t{1} << r;
  }
  return above;
#endif
}

// The rows of a tile whose upper bound x + err_e is not below tau, one bit
// each: every row that can be in the top k. A NaN bound is no bound: the
// row is one of them.
inline uint32_t Candidates16(float cr, float cn, const float* residuals, const float* norms, const float* x,
                             float tau) {
#ifdef ROBOCSE_SCAN_VNNI512
  const __m512 v = _mm512_loadu_ps(x);
  const __m512 h = _mm512_add_ps(v, Error16(cr, cn, residuals, norms, v));
  return static_cast<uint16_t>(~_mm512_cmp_ps_mask(h, _mm512_set1_ps(tau), _CMP_LT_OQ));
#else
  uint32_t cand = 0;
  for (size_t r = 0; r < kTile; ++r) {
    if (!(x[r] + RowError(cr, cn, residuals[r], norms[r], x[r]) < tau)) cand |= uint32_t{1} << r;
  }
  return cand;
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
// finite (or so large that its norm overflows) gets infinite terms and
// codes of 0. The codes are written to the row's lane of its tile: code j
// at lane[InLane(j)]; the lane's codes past dim are left as they
// are.
RowCode QuantizeRow(const float* v, uint32_t dim, uint8_t* lane) {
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
  if (!finite || !std::isfinite(maxabs) || maxabs > 1e30) {
    SetLane(lane, 0, dim, 128);
    return kUnbounded;
  }
  const double s = maxabs > 0 ? maxabs / 127.0 : 1.0;
  const float sf = static_cast<float>(s);
  if (!(1.0 / s < 1e38)) {
    // So small (|v_i| below about 1e-36) that 1 / s would overflow float:
    // every code 0, the residual the row.
    SetLane(lane, 0, dim, 128);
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
    // Codes i..i+7: groups i / 4 and i / 4 + 1 of the lane (i is a
    // multiple of 8).
    const uint64_t eight = static_cast<uint64_t>(_mm_cvtsi128_si64(_mm256_cvtepi32_epi8(qi)));
    const uint32_t lo4 = static_cast<uint32_t>(eight), hi4 = static_cast<uint32_t>(eight >> 32);
    std::memcpy(lane + InLane(i), &lo4, 4);
    std::memcpy(lane + InLane(i + 4), &hi4, 4);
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
    lane[InLane(j)] = static_cast<uint8_t>(static_cast<int>(q) + 128);
    const double r = v[j] - static_cast<double>(sf) * q;
    residual2 += r * r;
  }
  return RowCode{sf, RoundUp(std::sqrt(residual2)), RoundUp(std::sqrt(norm2))};
}

}  // namespace

void CompactTable::Free::operator()(uint8_t* p) const { std::free(p); }

namespace {
uint32_t StrideFor(uint32_t dim) { return std::max<uint32_t>(4, (dim + 3) / 4 * 4); }
// The rows padded to whole blocks of four tiles, so that the scan's kernel
// never needs a separate tail, and 64 bytes past them.
size_t CodeBytesFor(size_t n, uint32_t dim) { return CompactTable::PaddedRows(n) * StrideFor(dim) + 64; }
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
  // Only what no row's codes cover: the padding rows (in the last partial
  // tile, their lanes of each group; then whole tiles) and the bytes past
  // the last. A row's codes past dim are set by FillRows.
  const size_t whole = (n + kTile - 1) / kTile * kTile;
  for (size_t e = n; e < whole; ++e) SetLane(mem + t.code_offset(e, 0), 0, t.stride_, 128);
  std::memset(mem + whole * t.stride_, 128, bytes - whole * t.stride_);
  for (std::vector<float>* terms : {&t.scales_, &t.residuals_, &t.norms_}) {
    terms->resize(PaddedRows(n));
    std::fill(terms->begin() + static_cast<std::ptrdiff_t>(kept), terms->end(), 0.0f);
  }
  return t;
}

void CompactTable::FillRows(size_t first, size_t count, const float* rows) {
  uint8_t* mem = codes_.get();
  for (size_t i = 0; i < count; ++i) {
    const size_t e = first + i;
    uint8_t* lane = mem + code_offset(e, 0);
    const RowCode rc = QuantizeRow(rows + i * dim_, dim_, lane);
    // The last group's codes past dim count nothing (the query's are 0).
    SetLane(lane, dim_, stride_, 128);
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
  return PaddedRows(n) * (StrideFor(dim) + 3 * sizeof(float)) + 64;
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

// The answer once the scan has set the query's compact scores (approx) and
// tau, the k-th best lower bound among the rows kept.
void Finish(const Model& model, const CompactTable& table, const EntityQuery& q, const PreparedQuery& p,
            float tau, float* approx, EntityAnswer* out) {
  const size_t n = table.rows();
  thread_local std::vector<float> cand_scores;
  thread_local std::vector<uint32_t> cands;
  // Grown only: resizing down and up again would zero the whole table's
  // worth each query.
  if (cands.size() < n + kTile) cands.resize(n + kTile);
  uint32_t* cand = cands.data();
  size_t count = 0;
  const float* residuals = table.residuals();
  const float* norms = table.norms();
  for (size_t e = 0; e < n; e += kTile) {
    uint32_t bits = Candidates16(p.coef_residual, p.coef_norm, residuals + e, norms + e, approx + e, tau);
    if (n - e < kTile) bits &= (uint32_t{1} << (n - e)) - 1;  // the padding rows past n
    for (; bits != 0; bits &= bits - 1)
      cand[count++] = static_cast<uint32_t>(e + static_cast<size_t>(__builtin_ctz(bits)));
  }
  if (cand_scores.size() < count) cand_scores.resize(count);
  // The candidates' float rows are scattered over a table far larger than
  // the caches: each is fetched a few candidates ahead, so that the misses
  // overlap.
  constexpr size_t kAhead = 4;
  const size_t row_bytes = size_t{model.dim()} * sizeof(float);
  auto fetch = [&](size_t i) {
    const char* row = reinterpret_cast<const char*>(model.entity(cand[i]));
    for (size_t off = 0; off < row_bytes; off += 64) __builtin_prefetch(row + off, 0, 3);
  };
  for (size_t i = 0; i < std::min(kAhead, count); ++i) fetch(i);
  for (size_t i = 0; i < count; ++i) {
    if (i + kAhead < count) fetch(i + kAhead);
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
  // Each query's codes: dim rounded up to 64 bytes (at least the table's
  // stride, so a word of every group is there).
  const uint32_t qbytes = usable ? (dim + 63) / 64 * 64 : 0;
  code_storage.resize(queries.size() * qbytes + 64);
  // 64-byte alignment.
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

  // One pass over the table for every compact query: blocks of four tiles,
  // small enough to stay in the first-level cache while the queries pass
  // over them, up to four queries at a time. For each tile and query: the
  // compact scores, their bounds, and tau kept up to date (rows whose lower
  // bound beats it enter the query's floor).
  const size_t m = which.size();
  thread_local std::vector<float> approx_storage;
  // Each query's scores padded to the table's padded rows.
  const size_t n_pad = CompactTable::PaddedRows(n);
  approx_storage.resize(m * n_pad);
  // Named here, not through the thread_local name, so that a helper thread
  // scanning part of the rows writes this thread's array.
  float* const approx = approx_storage.data();
  std::vector<PreparedQuery>& prep = prepared;
  const std::vector<size_t>& which_q = which;
  for (size_t j = 0; j < m; ++j) {
    PreparedQuery& p = prep[which_q[j]];
    p.lead.heap.clear();
    p.lead.tau = -kInf;
  }
  const float* residuals = table.residuals();
  const float* norms = table.norms();
  // Several queries pass over each block in turn, which hides the table's
  // stream from the hardware prefetcher: the first group of queries fetches
  // the rows two blocks ahead itself. (One query alone streams, which the
  // hardware follows.)
  constexpr size_t kPrefetchRows = 2 * kBlock;
  const bool prefetch = m > 1;
  // Rows [from, to) (from a multiple of kBlock) for every compact query,
  // with each query's floor from floor_of(j).
  auto scan = [&, approx](size_t from, size_t to, auto floor_of) {
    for (size_t base = from; base < to; base += kBlock) {
      const uint8_t* ahead =
          prefetch && base + kPrefetchRows + kBlock <= to ? table.tile(base + kPrefetchRows) : nullptr;
      for (size_t j0 = 0; j0 < m; j0 += kQueryGroup) {
        const size_t qn = std::min(kQueryGroup, m - j0);
        const int8_t* codes[kQueryGroup];
        float scales[kQueryGroup], taus[kQueryGroup];
        int32_t offsets[kQueryGroup];
        float* outs[kQueryGroup];
        for (size_t i = 0; i < qn; ++i) {
          const PreparedQuery& p = prep[which_q[j0 + i]];
          codes[i] = p.codes;
          scales[i] = p.scale;
          offsets[i] = p.offset;
          taus[i] = floor_of(j0 + i).tau;
          outs[i] = approx + (j0 + i) * n_pad;
        }
        // Rows past n are the table's padding; their scores land in the
        // query's slack and are never read.
        const uint8_t* pf = j0 == 0 ? ahead : nullptr;
        uint32_t above[4 * kQueryGroup];
        switch (qn) {
          case 1:
            Approx64<1>(table, base, codes, scales, offsets, taus, outs, above, pf);
            break;
          case 2:
            Approx64<2>(table, base, codes, scales, offsets, taus, outs, above, pf);
            break;
          case 3:
            Approx64<3>(table, base, codes, scales, offsets, taus, outs, above, pf);
            break;
          default:
            Approx64<4>(table, base, codes, scales, offsets, taus, outs, above, pf);
            break;
        }
        for (size_t i = 0; i < qn; ++i) {
          const size_t j = j0 + i;
          const PreparedQuery& p = prep[which_q[j]];
          const EntityQuery& q = queries[which_q[j]];
          FloorState& f = floor_of(j);
          const float* a = outs[i];
          for (size_t r = 0; r < 4; ++r) {
            // A row's lower bound is below its compact score: only the
            // tiles with a score above tau (as it was when the block began;
            // it only rises) can have a row that enters the floor.
            const size_t e = base + r * kTile;
            if (above[4 * i + r] == 0 || e >= to) continue;
            alignas(64) float lo[kTile];
            for (uint32_t bits =
                     Lower16(p.coef_residual, p.coef_norm, residuals + e, norms + e, a + e, f.tau, lo);
                 bits != 0; bits &= bits - 1) {
              const size_t row = static_cast<size_t>(__builtin_ctz(bits));
              const size_t id = e + row;
              if (!(lo[row] > f.tau) || id >= n) continue;
              if (q.exclude && q.exclude(static_cast<uint32_t>(id))) continue;
              f.heap.push_back(lo[row]);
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
    Finish(model, table, queries[i], prep[i], prep[i].lead.tau, approx + j * n_pad, &out[i]);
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
