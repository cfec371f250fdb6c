#include "robocse/model.h"

#include <Eigen/Core>
#include <algorithm>
#include <cassert>
#include <cmath>
#include <complex>
#include <cstring>
#include <limits>

#if defined(__linux__)
#include <sys/mman.h>
#endif

namespace robocse {

namespace {

using VecMap = Eigen::Map<Eigen::VectorXf>;
using ConstVecMap = Eigen::Map<const Eigen::VectorXf>;
using CVecMap = Eigen::Map<Eigen::VectorXcf>;
using ConstCVecMap = Eigen::Map<const Eigen::VectorXcf>;

// The complex part of a row, (re, im) interleaved, viewed as complex numbers
// (std::complex<float> is layout-compatible with float[2]).
inline ConstCVecMap Complex(const float* row, uint32_t dim, uint32_t real_dims) {
  return ConstCVecMap(reinterpret_cast<const std::complex<float>*>(row + real_dims),
                      (dim - real_dims) / 2);
}
inline CVecMap Complex(float* row, uint32_t dim, uint32_t real_dims) {
  return CVecMap(reinterpret_cast<std::complex<float>*>(row + real_dims), (dim - real_dims) / 2);
}

uint32_t RealDims(ModelKind kind, uint32_t dim) {
  switch (kind) {
    case ModelKind::kDistMult: return dim;
    case ModelKind::kComplEx: return 0;
    case ModelKind::kAnalogy: break;
  }
  // Half real, the other half complex; keep the complex half even.
  uint32_t complex_dims = (dim / 2) & ~uint32_t{1};
  return dim - complex_dims;
}

uint64_t Mix(uint64_t x) {
  x += 0x9E3779B97F4A7C15ull;
  x = (x ^ (x >> 30)) * 0xBF58476D1CE4E5B9ull;
  x = (x ^ (x >> 27)) * 0x94D049BB133111EBull;
  return x ^ (x >> 31);
}

void InitRows(std::vector<float>* table, size_t from_row, size_t to_row, uint32_t dim, float scale,
              uint64_t seed, uint64_t table_tag) {
  table->resize(to_row * dim);
  for (size_t row = from_row; row < to_row; ++row) {
    Rng rng(Mix(seed ^ Mix(table_tag)) ^ Mix(row));
    float* p = table->data() + row * dim;
    for (uint32_t i = 0; i < dim; ++i) p[i] = scale * rng.Normal();
  }
}

}  // namespace

std::string_view ModelKindName(ModelKind kind) {
  switch (kind) {
    case ModelKind::kAnalogy: return "analogy";
    case ModelKind::kDistMult: return "distmult";
    case ModelKind::kComplEx: return "complex";
  }
  return "unknown";
}

Result<ModelKind> ParseModelKind(std::string_view name) {
  if (name == "analogy") return ModelKind::kAnalogy;
  if (name == "distmult") return ModelKind::kDistMult;
  if (name == "complex") return ModelKind::kComplEx;
  return Status::InvalidArgument("unknown model kind '" + std::string(name) +
                                 "' (expected analogy, distmult or complex)");
}

Status ValidateModelOptions(const ModelOptions& o) {
  if (o.kind != ModelKind::kAnalogy && o.kind != ModelKind::kDistMult &&
      o.kind != ModelKind::kComplEx) {
    return Status::InvalidArgument("unknown model kind " + std::to_string(int(o.kind)));
  }
  if (o.dim < 2 || o.dim > kMaxModelDim) {
    return Status::InvalidArgument("dim " + std::to_string(o.dim) + " is outside [2, " +
                                   std::to_string(kMaxModelDim) + "]");
  }
  if (o.kind != ModelKind::kDistMult && o.dim % 2 != 0) {
    return Status::InvalidArgument("dim " + std::to_string(o.dim) + " must be even for " +
                                   std::string(ModelKindName(o.kind)));
  }
  if (!(o.init_scale >= 0.0f) || !std::isfinite(o.init_scale)) {
    return Status::InvalidArgument("init_scale must be finite and >= 0");
  }
  return Status::OK();
}

// ---- Rng ----

void Rng::Seed(uint64_t seed) {
  uint64_t x = seed;
  for (auto& s : s_) {
    x += 0x9E3779B97F4A7C15ull;
    uint64_t z = x;
    z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ull;
    z = (z ^ (z >> 27)) * 0x94D049BB133111EBull;
    s = z ^ (z >> 31);
  }
}

uint64_t Rng::Next() {
  auto rotl = [](uint64_t v, int k) { return (v << k) | (v >> (64 - k)); };
  const uint64_t result = rotl(s_[1] * 5, 7) * 9;
  const uint64_t t = s_[1] << 17;
  s_[2] ^= s_[0];
  s_[3] ^= s_[1];
  s_[1] ^= s_[2];
  s_[0] ^= s_[3];
  s_[2] ^= t;
  s_[3] = rotl(s_[3], 45);
  return result;
}

float Rng::Normal() {
  // Box-Muller on doubles for accuracy; u1 in (0, 1].
  double u1 = (static_cast<double>(Next() >> 11) + 1.0) * (1.0 / 9007199254740992.0);
  double u2 = static_cast<double>(Next() >> 11) * (1.0 / 9007199254740992.0);
  return static_cast<float>(std::sqrt(-2.0 * std::log(u1)) * std::cos(6.283185307179586 * u2));
}

// ---- kernels ----

namespace kernels {

float Dot(const float* a, const float* b, uint32_t dim) {
  return ConstVecMap(a, dim).dot(ConstVecMap(b, dim));
}

float ServedDot(const float* q, const float* row, uint32_t dim) {
  // Two running sums of 8 lanes, block b of 8 coordinates going to sum
  // b mod 2 (the last partial block zero-padded, adding +0 to the lanes
  // beyond it), then a fixed pairwise reduction: the order of every
  // addition is fixed by this source, not by the build's vector unit or by
  // the caller.
  using Lanes = Eigen::Array<float, 8, 1>;
  using ConstLanes = Eigen::Map<const Lanes>;
  Lanes even = Lanes::Zero(), odd = Lanes::Zero();
  uint32_t j = 0;
  for (; j + 16 <= dim; j += 16) {
    even += ConstLanes(q + j) * ConstLanes(row + j);
    odd += ConstLanes(q + j + 8) * ConstLanes(row + j + 8);
  }
  if (j + 8 <= dim) {
    even += ConstLanes(q + j) * ConstLanes(row + j);
    j += 8;
  }
  if (j < dim) {
    Lanes a = Lanes::Zero(), b = Lanes::Zero();
    for (uint32_t k = 0; j + k < dim; ++k) a[k] = q[j + k], b[k] = row[j + k];
    odd += a * b;
  }
  const Lanes s8 = even + odd;
  const Eigen::Array<float, 4, 1> s4 = s8.head<4>() + s8.tail<4>();
  const Eigen::Array<float, 2, 1> s2 = s4.head<2>() + s4.tail<2>();
  return s2[0] + s2[1];
}

void ServedScores(const float* rows, size_t n, uint32_t dim, const float* q, float* out) {
  for (size_t i = 0; i < n; ++i) out[i] = ServedDot(q, rows + i * dim, dim);
}

float Score(const float* h, const float* r, const float* t, uint32_t dim, uint32_t real_dims) {
  float s = 0.0f;
  if (real_dims > 0) {
    s = (ConstVecMap(h, real_dims).array() * ConstVecMap(r, real_dims).array() *
         ConstVecMap(t, real_dims).array())
            .sum();
  }
  if (real_dims < dim) {
    // Re(sum conj(h) * r * t) = v_h^T [[a,-b],[b,a]] v_t per block.
    auto hc = Complex(h, dim, real_dims);
    auto rc = Complex(r, dim, real_dims);
    auto tc = Complex(t, dim, real_dims);
    s += (hc.conjugate().array() * rc.array() * tc.array()).sum().real();
  }
  return s;
}

void TailQuery(const float* h, const float* r, uint32_t dim, uint32_t real_dims, float* q) {
  if (real_dims > 0) {
    VecMap(q, real_dims) = ConstVecMap(h, real_dims).cwiseProduct(ConstVecMap(r, real_dims));
  }
  if (real_dims < dim) {
    // q = h * conj(r): f = Re(conj(h) r t) = <q, t> as real vectors.
    Complex(q, dim, real_dims) =
        Complex(h, dim, real_dims).cwiseProduct(Complex(r, dim, real_dims).conjugate());
  }
}

void HeadQuery(const float* r, const float* t, uint32_t dim, uint32_t real_dims, float* p) {
  if (real_dims > 0) {
    VecMap(p, real_dims) = ConstVecMap(r, real_dims).cwiseProduct(ConstVecMap(t, real_dims));
  }
  if (real_dims < dim) {
    // p = r * t = W_r v_t per block.
    Complex(p, dim, real_dims) =
        Complex(r, dim, real_dims).cwiseProduct(Complex(t, dim, real_dims));
  }
}

void RelationQuery(const float* h, const float* t, uint32_t dim, uint32_t real_dims, float* g) {
  if (real_dims > 0) {
    VecMap(g, real_dims) = ConstVecMap(h, real_dims).cwiseProduct(ConstVecMap(t, real_dims));
  }
  if (real_dims < dim) {
    // f = Re(r * conj(h) t) = <(a,b), conj(conj(h) t)> = <(a,b), h conj(t)>.
    Complex(g, dim, real_dims) =
        Complex(h, dim, real_dims).cwiseProduct(Complex(t, dim, real_dims).conjugate());
  }
}

void TailQueryBackward(const float* h, const float* r, const float* dq, uint32_t dim,
                       uint32_t real_dims, float* dh, float* dr) {
  if (real_dims > 0) {
    ConstVecMap dqr(dq, real_dims);
    VecMap(dh, real_dims) += dqr.cwiseProduct(ConstVecMap(r, real_dims));
    VecMap(dr, real_dims) += dqr.cwiseProduct(ConstVecMap(h, real_dims));
  }
  if (real_dims < dim) {
    // q = h conj(r): <dq, q> = <dq r, h> = <conj(dq) h, r>.
    auto dqc = Complex(dq, dim, real_dims);
    Complex(dh, dim, real_dims) += dqc.cwiseProduct(Complex(r, dim, real_dims));
    Complex(dr, dim, real_dims) += dqc.conjugate().cwiseProduct(Complex(h, dim, real_dims));
  }
}

void HeadQueryBackward(const float* r, const float* t, const float* dp, uint32_t dim,
                       uint32_t real_dims, float* dr, float* dt) {
  if (real_dims > 0) {
    ConstVecMap dpr(dp, real_dims);
    VecMap(dr, real_dims) += dpr.cwiseProduct(ConstVecMap(t, real_dims));
    VecMap(dt, real_dims) += dpr.cwiseProduct(ConstVecMap(r, real_dims));
  }
  if (real_dims < dim) {
    // p = r t: <dp, p> = <conj(t) dp, r> = <conj(r) dp, t>.
    auto dpc = Complex(dp, dim, real_dims);
    Complex(dr, dim, real_dims) += dpc.cwiseProduct(Complex(t, dim, real_dims).conjugate());
    Complex(dt, dim, real_dims) += dpc.cwiseProduct(Complex(r, dim, real_dims).conjugate());
  }
}

void AdaGradUpdate(float* x, float* g2, const float* d, float scale, float l2, float lr,
                   float eps, size_t n) {
  // One pass in blocks of 8 that stay in registers; rsqrt is the SSE
  // approximation refined by one Newton step (Eigen's fast math), several
  // times cheaper than sqrt and a division.
  using Block = Eigen::Array<float, 8, 1>;
  size_t i = 0;
  for (; i + 8 <= n; i += 8) {
    Eigen::Map<Block> xb(x + i), gb(g2 + i);
    const Block g = scale * Eigen::Map<const Block>(d + i) + l2 * xb;
    const Block acc = gb + g.square();
    gb = acc;
    xb -= (lr * g) * (acc + eps).rsqrt();
  }
  for (; i < n; ++i) {
    const float g = scale * d[i] + l2 * x[i];
    g2[i] += g * g;
    x[i] -= lr * g / std::sqrt(g2[i] + eps);
  }
}

namespace {
using RowMat = Eigen::Matrix<float, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;
using ConstMat = Eigen::Map<const RowMat>;
using MutMat = Eigen::Map<RowMat>;
inline Eigen::Index I(size_t v) { return static_cast<Eigen::Index>(v); }
}  // namespace

void GemmNT(const float* a, const float* b, size_t m, size_t n, size_t k, float* out) {
  MutMat(out, I(m), I(n)).noalias() = ConstMat(a, I(m), I(k)) * ConstMat(b, I(n), I(k)).transpose();
}

void GemmTN(const float* a, const float* b, size_t m, size_t n, size_t k, float* out) {
  MutMat(out, I(m), I(n)).noalias() = ConstMat(a, I(k), I(m)).transpose() * ConstMat(b, I(k), I(n));
}

void GemmNN(const float* a, const float* b, size_t m, size_t n, size_t k, float* out) {
  MutMat(out, I(m), I(n)).noalias() = ConstMat(a, I(m), I(k)) * ConstMat(b, I(k), I(n));
}

}  // namespace kernels

// ---- Model ----

void PrepareForFill(void* data, size_t bytes) {
#if defined(__linux__) && defined(MADV_HUGEPAGE)
  constexpr uintptr_t kHuge = uintptr_t{2} << 20, kPage = 4096;
  if (data == nullptr || bytes < kHuge) return;
  const uintptr_t begin = reinterpret_cast<uintptr_t>(data), end = begin + bytes;
  // Advice only: a kernel without transparent huge pages or without
  // MADV_POPULATE_WRITE (5.14) says EINVAL and the buffer keeps its pages.
  const uintptr_t lo = (begin + kHuge - 1) & ~(kHuge - 1), hi = end & ~(kHuge - 1);
  if (hi > lo) (void)madvise(reinterpret_cast<void*>(lo), hi - lo, MADV_HUGEPAGE);
#ifdef MADV_POPULATE_WRITE
  const uintptr_t plo = (begin + kPage - 1) & ~(kPage - 1), phi = end & ~(kPage - 1);
  if (phi > plo) (void)madvise(reinterpret_cast<void*>(plo), phi - plo, MADV_POPULATE_WRITE);
#endif
#else
  (void)data;
  (void)bytes;
#endif
}

namespace {

std::vector<float> CopyTable(const std::vector<float>& from) {
  std::vector<float> to;
  to.reserve(from.size());  // allocated, not yet touched
  PrepareForFill(to.data(), from.size() * sizeof(float));
  to.assign(from.begin(), from.end());
  return to;
}

}  // namespace

Model::Model(const Model& other)
    : options_(other.options_),
      real_dims_(other.real_dims_),
      num_entities_(other.num_entities_),
      num_relations_(other.num_relations_),
      entities_(CopyTable(other.entities_)),
      relations_(CopyTable(other.relations_)),
      inverse_relations_(CopyTable(other.inverse_relations_)) {}

Model Model::CopyByBlocks(const Model& other, const RowBlockFn& after_block, std::vector<float>* reuse,
                          bool keep_equal_rows) {
  Model m;
  m.options_ = other.options_;
  m.real_dims_ = other.real_dims_;
  m.num_entities_ = other.num_entities_;
  m.num_relations_ = other.num_relations_;
  m.relations_ = CopyTable(other.relations_);
  m.inverse_relations_ = CopyTable(other.inverse_relations_);
  const size_t dim = other.options_.dim, n = other.num_entities_;
  std::vector<float>& to = m.entities_;
  const size_t want = other.entities_.size();
  if (reuse != nullptr && reuse->capacity() >= want) {
    // Into memory mapped already, row by row; with keep_equal_rows, the
    // rows equal to the old ones are left as they are.
    to = std::move(*reuse);
    *reuse = {};
    const size_t old_rows = keep_equal_rows && dim > 0 && to.size() % dim == 0 ? to.size() / dim : 0;
    to.resize(want);
    const float* from = other.entities_.data();
    const size_t row_bytes = dim * sizeof(float);
    size_t run = n;  // first row of the current run of changed rows, n: none
    for (size_t i = 0; i < n; ++i) {
      float* dst = to.data() + i * dim;
      const float* src = from + i * dim;
      if (i < old_rows && std::memcmp(dst, src, row_bytes) == 0) {
        if (run < i) after_block(run, i - run, to.data() + run * dim);
        run = n;
        continue;
      }
      std::memcpy(dst, src, row_bytes);
      if (run == n) run = i;
      // Runs of at most 64 KiB, quantized while in cache.
      if ((i + 1 - run) * row_bytes >= (size_t{64} << 10)) {
        after_block(run, i + 1 - run, to.data() + run * dim);
        run = n;
      }
    }
    if (run < n) after_block(run, n - run, to.data() + run * dim);
    return m;
  }
  // Allocated, not yet touched; the room to grow stays unmapped until a
  // later copy that reuses this memory needs it.
  to.reserve(reuse != nullptr ? want + want / 16 : want);
  PrepareForFill(to.data(), want * sizeof(float));
  if (reuse != nullptr) *reuse = {};
  // Blocks of about 64 KiB: they stay in the core's L2 cache until read back.
  const size_t block = dim == 0 ? n : std::max<size_t>(1, (size_t{64} << 10) / (dim * sizeof(float)));
  const float* from = other.entities_.data();
  for (size_t first = 0; first < n; first += block) {
    const size_t rows = std::min(block, n - first);
    to.insert(to.end(), from + first * dim, from + (first + rows) * dim);  // within capacity: no reallocation
    after_block(first, rows, to.data() + first * dim);
  }
  return m;
}

Model& Model::operator=(const Model& other) {
  if (this != &other) *this = Model(other);
  return *this;
}

Result<Model> Model::Create(const ModelOptions& options, size_t num_entities,
                            size_t num_relations, uint64_t seed) {
  ROBOCSE_RETURN_IF_ERROR(ValidateModelOptions(options));
  if (num_entities > std::numeric_limits<uint32_t>::max() ||
      num_relations > std::numeric_limits<uint32_t>::max()) {
    return Status::InvalidArgument("a model holds at most 2^32 - 1 entities and relations");
  }
  Model m;
  m.options_ = options;
  m.real_dims_ = RealDims(options.kind, options.dim);
  m.Resize(num_entities, num_relations, seed);
  return m;
}

Result<Model> Model::FromTables(const ModelOptions& options, size_t num_entities,
                                size_t num_relations, std::vector<float> entities,
                                std::vector<float> relations,
                                std::vector<float> inverse_relations) {
  ROBOCSE_RETURN_IF_ERROR(ValidateModelOptions(options));
  if (num_entities > std::numeric_limits<uint32_t>::max() ||
      num_relations > std::numeric_limits<uint32_t>::max()) {
    return Status::InvalidArgument("a model holds at most 2^32 - 1 entities and relations");
  }
  if (entities.size() != num_entities * options.dim ||
      relations.size() != num_relations * options.dim ||
      inverse_relations.size() != (options.reciprocal ? num_relations * options.dim : 0)) {
    return Status::InvalidArgument("parameter tables do not match the entity/relation counts");
  }
  Model m;
  m.options_ = options;
  m.real_dims_ = RealDims(options.kind, options.dim);
  m.num_entities_ = num_entities;
  m.num_relations_ = num_relations;
  m.entities_ = std::move(entities);
  m.relations_ = std::move(relations);
  m.inverse_relations_ = std::move(inverse_relations);
  return m;
}

void Model::Resize(size_t num_entities, size_t num_relations, uint64_t seed) {
  if (num_entities > num_entities_) {
    InitRows(&entities_, num_entities_, num_entities, options_.dim, options_.init_scale, seed, 1);
    num_entities_ = num_entities;
  }
  if (num_relations > num_relations_) {
    InitRows(&relations_, num_relations_, num_relations, options_.dim, options_.init_scale, seed,
             2);
    if (options_.reciprocal) {
      InitRows(&inverse_relations_, num_relations_, num_relations, options_.dim,
               options_.init_scale, seed, 3);
    }
    num_relations_ = num_relations;
  }
}

namespace {
// A query vector of `dim` floats for one score, reused by the thread so
// that scoring one triple allocates nothing. Eigen-aligned like the query
// vectors of ScoreTails and ScoreHeads: Eigen's element-wise kernels peel
// an unaligned start into scalar steps, which may round differently, so
// every served query vector must have the same alignment to give the same
// floats.
float* QueryScratch(uint32_t dim) {
  thread_local Eigen::VectorXf scratch;
  if (scratch.size() < static_cast<Eigen::Index>(dim)) scratch.resize(dim);
  return scratch.data();
}
}  // namespace

// The served scores are <query vector, entity row> through
// kernels::ServedDot, so Score and ScoreTails agree bit for bit (as
// ScoreHead and ScoreHeads do).
float Model::Score(const Triple& x) const {
  assert(x.h < num_entities_ && x.t < num_entities_ && x.r < num_relations_);
  float* q = QueryScratch(options_.dim);
  kernels::TailQuery(entity(x.h), relation(x.r), options_.dim, real_dims_, q);
  return kernels::ServedDot(q, entity(x.t), options_.dim);
}

void Model::ScoreTails(EntityId h, RelationId r, float* out) const {
  assert(h < num_entities_ && r < num_relations_);
  Eigen::VectorXf q(options_.dim);
  kernels::TailQuery(entity(h), relation(r), options_.dim, real_dims_, q.data());
  kernels::ServedScores(entities_.data(), num_entities_, options_.dim, q.data(), out);
}

float Model::ScoreHead(const Triple& x) const {
  assert(x.h < num_entities_ && x.t < num_entities_ && x.r < num_relations_);
  if (!options_.reciprocal) return Score(x);
  float* p = QueryScratch(options_.dim);
  HeadQueryVector(x.r, x.t, p);
  return kernels::ServedDot(p, entity(x.h), options_.dim);
}

void Model::HeadQueryVector(RelationId r, EntityId t, float* p) const {
  assert(t < num_entities_ && r < num_relations_);
  if (options_.reciprocal) {
    kernels::TailQuery(entity(t), inverse_relation(r), options_.dim, real_dims_, p);
  } else {
    kernels::HeadQuery(relation(r), entity(t), options_.dim, real_dims_, p);
  }
}

void Model::TailQueryVector(EntityId h, RelationId r, float* q) const {
  assert(h < num_entities_ && r < num_relations_);
  kernels::TailQuery(entity(h), relation(r), options_.dim, real_dims_, q);
}

void Model::ScoreHeads(RelationId r, EntityId t, float* out) const {
  assert(t < num_entities_ && r < num_relations_);
  Eigen::VectorXf p(options_.dim);
  if (options_.reciprocal) {
    HeadQueryVector(r, t, p.data());
    kernels::ServedScores(entities_.data(), num_entities_, options_.dim, p.data(), out);
    return;
  }
  // Each candidate's score as Score() computes it, so that a head query, a
  // tail query and `score` give one triple the same float.
  for (size_t e = 0; e < num_entities_; ++e) {
    kernels::TailQuery(entity(static_cast<EntityId>(e)), relation(r), options_.dim, real_dims_, p.data());
    out[e] = kernels::ServedDot(p.data(), entity(t), options_.dim);
  }
}

void Model::ScoreRelations(EntityId h, EntityId t, float* out) const {
  assert(h < num_entities_ && t < num_entities_);
  // Each relation's score as Score() computes it (see ScoreHeads).
  Eigen::VectorXf q(options_.dim);
  for (size_t r = 0; r < num_relations_; ++r) {
    kernels::TailQuery(entity(h), relation(static_cast<RelationId>(r)), options_.dim, real_dims_, q.data());
    out[r] = kernels::ServedDot(q.data(), entity(t), options_.dim);
  }
}

bool operator==(const Model& a, const Model& b) {
  return a.options_.kind == b.options_.kind && a.options_.dim == b.options_.dim &&
         a.options_.reciprocal == b.options_.reciprocal &&
         a.num_entities_ == b.num_entities_ && a.num_relations_ == b.num_relations_ &&
         (a.inverse_relations_.empty() ||
          std::memcmp(a.inverse_relations_.data(), b.inverse_relations_.data(),
                      a.inverse_relations_.size() * sizeof(float)) == 0) &&
         std::memcmp(a.entities_.data(), b.entities_.data(), a.entities_.size() * sizeof(float)) ==
             0 &&
         std::memcmp(a.relations_.data(), b.relations_.data(),
                     a.relations_.size() * sizeof(float)) == 0;
}

// ---- Probabilities ----

double LogSumExp(const float* scores, size_t n, float temperature) {
  if (n == 0) return -std::numeric_limits<double>::infinity();
  Eigen::Map<const Eigen::ArrayXf> s(scores, static_cast<Eigen::Index>(n));
  const float inv_t = 1.0f / temperature;
  const float mx = s.maxCoeff() * inv_t;
  const double sum = static_cast<double>((s * inv_t - mx).exp().sum());
  return static_cast<double>(mx) + std::log(sum);
}

float SoftmaxProbability(float score, float temperature, double log_normalizer) {
  const double p = std::exp(static_cast<double>(score) / temperature - log_normalizer);
  return static_cast<float>(std::min(1.0, p));
}

float Confidence(float score) {
  if (score >= 0) return 1.0f / (1.0f + std::exp(-score));
  const float e = std::exp(score);
  return e / (1.0f + e);
}

float PlattProbability(float score, const Calibration& c) {
  const double z = static_cast<double>(c.score_scale) * score + c.score_bias;
  return static_cast<float>(1.0 / (1.0 + std::exp(-z)));
}

// ---- TopK ----

namespace {
// Total order: higher score first, NaN as -inf, then smaller id first.
inline float Key(float s) { return std::isnan(s) ? -std::numeric_limits<float>::infinity() : s; }
inline bool Better(const ScoredId& a, const ScoredId& b) {
  float ka = Key(a.score), kb = Key(b.score);
  return ka > kb || (ka == kb && a.id < b.id);
}
}  // namespace

std::vector<ScoredId> TopK(const float* scores, size_t n, size_t k,
                           const std::function<bool(uint32_t)>& exclude) {
  std::vector<ScoredId> heap;
  if (k == 0 || n == 0) return heap;
  k = std::min(k, n);
  heap.reserve(k);
  // A bounded heap whose top is the worst kept candidate: O(n log k). Once
  // it is full, a block of scores is skipped whole when its maximum cannot
  // beat the worst kept one: a candidate of a later block has a larger id,
  // so it needs a strictly higher score. The maximum is a plain loop that
  // vectorizes, and ignores NaN as Key does (std::max keeps its first
  // argument when the second is NaN).
  constexpr size_t kBlock = 16;
  auto offer = [&](size_t i) {
    const uint32_t id = static_cast<uint32_t>(i);
    ScoredId c{id, scores[i]};
    if (heap.size() == k) {
      if (!Better(c, heap.front())) return;
      if (exclude && exclude(id)) return;
      std::pop_heap(heap.begin(), heap.end(), Better);
      heap.back() = c;
      std::push_heap(heap.begin(), heap.end(), Better);
    } else {
      if (exclude && exclude(id)) return;
      heap.push_back(c);
      std::push_heap(heap.begin(), heap.end(), Better);
    }
  };
  size_t i = 0;
  for (; i < n && heap.size() < k; ++i) offer(i);
  for (; i < n; i += kBlock) {
    const size_t end = std::min(n, i + kBlock);
    float block_max = -std::numeric_limits<float>::infinity();
    for (size_t j = i; j < end; ++j) block_max = std::max(block_max, scores[j]);
    if (heap.size() == k && !(block_max > Key(heap.front().score))) continue;
    for (size_t j = i; j < end; ++j) offer(j);
  }
  std::sort_heap(heap.begin(), heap.end(), Better);
  return heap;
}

}  // namespace robocse
