// The ANALOGY model (Liu, Wu, Yang 2017) as used by RoboCSE: its parameters
// and its math (score, gradients, scoring of every candidate of a query, top-k).
//
// Every entity e has a vector v_e in R^d. Every relation r is a normal matrix
// W_r kept in block-diagonal form and stored as d numbers:
//   - the first real_dims() coordinates are real diagonal entries;
//   - the remaining d - real_dims() coordinates are pairs (a, b), each the 2x2
//     block [[a, -b], [b, a]] on the coordinates (2i, 2i+1) of that part,
//     i.e. the complex number a + ib.
// The score is f(h, r, t) = v_h^T W_r v_t, O(d). DistMult (all real) and
// ComplEx (all complex) are the two extremes and are exposed as kinds.
//
// Storage: two contiguous row-major float tables (entities x d, relations x
// d), row i at offset i * d. Entity and relation vectors use the same layout
// (real part first, then interleaved (re, im) pairs).
//
// Reciprocal relations (Lacroix et al. 2018; Dettmers et al. 2018): with
// ModelOptions::reciprocal every relation r also has an inverse r^-1 with
// its own d numbers (a third table, relations x d), and a head query
// (?, r, t) is answered as the tail query (t, r^-1, ?):
//   score of head e = f(t, r^-1, e) = v_t^T W_{r^-1} v_e.
// Tail queries, Score() and relation queries use W_r.
//
// Thread-safety: a Model is a value. Concurrent const use is safe. Writers
// (training) must be coordinated by the caller; the trainer's Hogwild
// workers write rows without locks by design (see robocse/train.h) and
// never write a Model that a published Snapshot holds.
#pragma once

#include <cstddef>
#include <cstdint>
#include <functional>
#include <string>
#include <string_view>
#include <vector>

#include "robocse/status.h"
#include "robocse/triples.h"

namespace robocse {

// Frozen values: they are stored in snapshot files (schemas/snapshot.md).
enum class ModelKind : uint8_t {
  kAnalogy = 0,   // half real diagonal, half 2x2 (complex) blocks
  kDistMult = 1,  // all real diagonal
  kComplEx = 2,   // all 2x2 (complex) blocks
};

// "analogy", "distmult", "complex".
std::string_view ModelKindName(ModelKind kind);
// The inverse of ModelKindName; InvalidArgument for any other string.
Result<ModelKind> ParseModelKind(std::string_view name);

// The largest dimension accepted (bounds memory use of a decoded file).
inline constexpr uint32_t kMaxModelDim = 8192;

struct ModelOptions {
  // Which block structure the relation matrices have.
  // Default: kAnalogy (the RoboCSE model).
  ModelKind kind = ModelKind::kAnalogy;

  // Embedding dimension d. Must be in [2, kMaxModelDim] and even for
  // kAnalogy and kComplEx (a complex coordinate takes two floats).
  // Default: 200 (Liu et al. 2017; RoboCSE). Memory is (|E|+|R|) * d * 4 bytes.
  uint32_t dim = 200;

  // New parameters are drawn from N(0, init_scale^2).
  // Default: 0.1. Smaller (1e-3) suits 1-vs-all training.
  float init_scale = 0.1f;

  // Each relation also gets an inverse relation with its own parameters,
  // used for head queries (see the top of this file). Doubles the relation
  // parameters (|R| x d more floats). Default: false (the plain model; the
  // training recipes turn it on, see robocse/train.h).
  bool reciprocal = false;
};

// OK when `options` is usable, else InvalidArgument saying why.
Status ValidateModelOptions(const ModelOptions& options);

// A small deterministic generator (xoshiro256**, seeded by splitmix64), the
// same on every platform and standard library, so a fixed seed reproduces a
// run bit for bit. Not thread-safe: one per thread.
class Rng {
 public:
  explicit Rng(uint64_t seed = 0) { Seed(seed); }
  void Seed(uint64_t seed);
  uint64_t Next();
  // Uniform in [0, n). REQUIRES: n > 0.
  uint32_t Uniform(uint32_t n) { return static_cast<uint32_t>((Next() >> 32) * n >> 32); }
  // Uniform in [0, 1).
  float UniformFloat() { return static_cast<float>(Next() >> 40) * (1.0f / 16777216.0f); }
  // N(0, 1) by Box-Muller.
  float Normal();

 private:
  uint64_t s_[4];
};

// Readies a fresh allocation of `bytes` that is about to be filled whole:
// asks the kernel to back its 2 MiB-aligned part with transparent huge
// pages (madvise MADV_HUGEPAGE) and to map all its pages at once
// (MADV_POPULATE_WRITE). Linux only, advice only (a kernel that refuses
// leaves the buffer as it was), nothing for buffers under 2 MiB. Filling a
// 12 MB table then takes a few page faults instead of 3,000, which on a
// virtual machine is about 4 ms against 40.
void PrepareForFill(void* data, size_t bytes);

class Model {
 public:
  // An empty model (no entities, no relations, dim 0); assign one from Create.
  Model() = default;
  // A copy's tables are allocated with PrepareForFill (a served snapshot
  // copies the trainer's model on every publish).
  Model(const Model& other);
  Model& operator=(const Model& other);
  Model(Model&&) noexcept = default;
  Model& operator=(Model&&) noexcept = default;

  // A copy of `other`, as the copy constructor makes, whose entity table is
  // copied in blocks of rows: after_block(first_row, rows, copied) is called
  // on each block right after it is copied, while it is in cache (a
  // snapshot quantizes its compact table this way, robocse/scan.h), with
  // `copied` the copy's rows [first_row, first_row + rows).
  // With `reuse` (may be null), the entity table is copied into that
  // vector's memory when its capacity is enough (a retired copy's: its pages
  // are mapped already, so the copy faults and zeroes none), otherwise into
  // a fresh allocation with 1/16 room to grow; *reuse is left empty. With
  // `keep_equal_rows` too, *reuse holds an older copy's rows (its size a
  // multiple of dim) and must fit: a row equal to the old one, bit for bit,
  // is left as it is and not passed to after_block, which is called on each
  // run of other rows instead (a publish then re-quantizes only the rows
  // that changed since the retired copy).
  using RowBlockFn = std::function<void(size_t first_row, size_t rows, const float* copied)>;
  static Model CopyByBlocks(const Model& other, const RowBlockFn& after_block,
                            std::vector<float>* reuse = nullptr, bool keep_equal_rows = false);
  // Moves the entity table's memory out (for CopyByBlocks' `reuse`); the
  // model is left with no entities and must only be destroyed or assigned.
  std::vector<float> ReleaseEntityTable() && { return std::move(entities_); }

  // A model with `num_entities` x dim and `num_relations` x dim parameters,
  // each row drawn from N(0, init_scale^2) by a generator seeded from
  // (seed, table, row), so Create(n) and Create(m).Resize(n) agree.
  // InvalidArgument when ValidateModelOptions fails or the tables would
  // exceed 2^32 rows.
  static Result<Model> Create(const ModelOptions& options, size_t num_entities,
                              size_t num_relations, uint64_t seed);

  ModelKind kind() const { return options_.kind; }
  uint32_t dim() const { return options_.dim; }
  const ModelOptions& options() const { return options_; }
  size_t num_entities() const { return num_entities_; }
  size_t num_relations() const { return num_relations_; }
  // Number of leading real-diagonal coordinates: d/2 rounded up to keep the
  // complex part even for kAnalogy (100 of 200), d for kDistMult, 0 for kComplEx.
  uint32_t real_dims() const { return real_dims_; }

  // f(h, r, t) = v_h^T W_r v_t, computed as <q, v_t> with the tail query
  // vector q = v_h^T W_r and kernels::ServedDot. Every served score of a
  // triple is this float, bit for bit: ScoreTails, and without reciprocal
  // relations ScoreHead, ScoreHeads and ScoreRelations. REQUIRES: ids in range.
  float Score(const Triple& x) const;

  // out[e] = Score({h, r, e}) for every entity (one query vector q, then
  // <q, v_e> for each row). REQUIRES: h < num_entities(), r < num_relations().
  // out: size num_entities().
  void ScoreTails(EntityId h, RelationId r, float* out) const;
  // The score of head e in the query (?, r, t): Score({e, r, t}), or, with
  // reciprocal relations, f(t, r^-1, e) = <p, v_e> with the head query
  // vector p. REQUIRES: ids in range.
  float ScoreHead(const Triple& x) const;
  // out[e] = ScoreHead({e, r, t}) for every entity. out: size num_entities().
  void ScoreHeads(RelationId r, EntityId t, float* out) const;
  // The head query vector p of (?, r, t), so that ScoreHead({e, r, t}) =
  // <v_e, p> up to float rounding: W_r v_t, or v_t^T W_{r^-1} with
  // reciprocal relations. p: out, size dim().
  void HeadQueryVector(RelationId r, EntityId t, float* p) const;
  // The tail query vector q = v_h^T W_r of (h, r, ?). q: out, size dim().
  void TailQueryVector(EntityId h, RelationId r, float* q) const;
  // out[r] = Score({h, r, t}) for every relation. out: size num_relations().
  void ScoreRelations(EntityId h, EntityId t, float* out) const;

  // A model over existing tables (a decoded snapshot file): `entities` is
  // num_entities x dim, `relations` num_relations x dim, row-major.
  // InvalidArgument when the options are invalid or a size disagrees.
  // `inverse_relations` is num_relations x dim when options.reciprocal,
  // empty otherwise.
  static Result<Model> FromTables(const ModelOptions& options, size_t num_entities,
                                  size_t num_relations, std::vector<float> entities,
                                  std::vector<float> relations,
                                  std::vector<float> inverse_relations = {});

  // Grows the tables to at least the given counts (never shrinks); new rows
  // are drawn as in Create with `seed`. Invalidates row pointers.
  void Resize(size_t num_entities, size_t num_relations, uint64_t seed);

  // Row views, size dim(). Valid until the next Resize or assignment.
  // REQUIRES: id in range.
  float* entity(EntityId e) { return entities_.data() + size_t{e} * options_.dim; }
  const float* entity(EntityId e) const { return entities_.data() + size_t{e} * options_.dim; }
  float* relation(RelationId r) { return relations_.data() + size_t{r} * options_.dim; }
  const float* relation(RelationId r) const { return relations_.data() + size_t{r} * options_.dim; }
  // The inverse relation's row. REQUIRES: reciprocal(), r in range.
  float* inverse_relation(RelationId r) { return inverse_relations_.data() + size_t{r} * options_.dim; }
  const float* inverse_relation(RelationId r) const {
    return inverse_relations_.data() + size_t{r} * options_.dim;
  }
  bool reciprocal() const { return options_.reciprocal; }

  // Whole tables, row-major: num_entities() x dim() and num_relations() x dim().
  float* entity_table() { return entities_.data(); }
  const float* entity_table() const { return entities_.data(); }
  float* relation_table() { return relations_.data(); }
  const float* relation_table() const { return relations_.data(); }
  // num_relations() x dim(), row-major; empty unless reciprocal().
  float* inverse_relation_table() { return inverse_relations_.data(); }
  const float* inverse_relation_table() const { return inverse_relations_.data(); }

  // (|E| + |R|) * dim * 4, plus |R| * dim * 4 with reciprocal relations.
  size_t ParameterBytes() const {
    return (entities_.size() + relations_.size() + inverse_relations_.size()) * sizeof(float);
  }

  // Same kind, dim and bit-identical parameters.
  friend bool operator==(const Model& a, const Model& b);

 private:
  // Every member is named in the copy constructor (model.cc).
  ModelOptions options_{};
  uint32_t real_dims_ = 0;
  size_t num_entities_ = 0;
  size_t num_relations_ = 0;
  std::vector<float> entities_;   // num_entities_ x dim, row-major
  std::vector<float> relations_;  // num_relations_ x dim, row-major
  std::vector<float> inverse_relations_;  // num_relations_ x dim when reciprocal, else empty
};

// The vector math of one triple, on raw rows of size d with the layout
// described at the top. These are what the trainer's hot loop calls; they
// allocate nothing. `real_dims` is Model::real_dims().
namespace kernels {
// v_h^T W_r v_t.
float Score(const float* h, const float* r, const float* t, uint32_t dim, uint32_t real_dims);
// q = v_h^T W_r (so f = <q, v_t>); q: out, size dim.
void TailQuery(const float* h, const float* r, uint32_t dim, uint32_t real_dims, float* q);
// p = W_r v_t (so f = <v_h, p>); p: out, size dim.
void HeadQuery(const float* r, const float* t, uint32_t dim, uint32_t real_dims, float* p);
// g = df/dW_r as the d stored numbers (so f = <g, r>); g: out, size dim.
void RelationQuery(const float* h, const float* t, uint32_t dim, uint32_t real_dims, float* g);
// <a, b>.
float Dot(const float* a, const float* b, uint32_t dim);
// <q, row> summed in one fixed order (two running sums of 8 lanes, then a
// fixed pairwise reduction), whatever the caller: every served score of the same triple and
// model is the same float, bit for bit, from `score`, `query` or a batch.
float ServedDot(const float* q, const float* row, uint32_t dim);
// out[i] = ServedDot(q, rows + i * dim, dim) for i < n.
void ServedScores(const float* rows, size_t n, uint32_t dim, const float* q, float* out);
// Backward of TailQuery: given dq = dL/dq, adds dL/dh to dh and dL/dr to dr.
void TailQueryBackward(const float* h, const float* r, const float* dq, uint32_t dim,
                       uint32_t real_dims, float* dh, float* dr);
// Backward of HeadQuery: given dp = dL/dp, adds dL/dr to dr and dL/dt to dt.
void HeadQueryBackward(const float* r, const float* t, const float* dp, uint32_t dim,
                       uint32_t real_dims, float* dr, float* dt);
// One AdaGrad step on n parameters x with accumulator g2 and gradient
// g = scale * d + l2 * x:  g2 += g*g;  x -= lr * g / sqrt(g2 + eps).
// The inverse square root is the CPU's approximation refined by one Newton
// step (relative error ~1e-7 on the same machine, reproducible run to run;
// it may differ in the last bits between CPU vendors).
void AdaGradUpdate(float* x, float* g2, const float* d, float scale, float l2, float lr,
                   float eps, size_t n);
// Dense products on row-major matrices, for batched (1-vs-all) training.
// out (m x n) = A (m x k) * B^T, B being n x k.
void GemmNT(const float* a, const float* b, size_t m, size_t n, size_t k, float* out);
// out (m x n) = A^T * B, A being k x m and B k x n.
void GemmTN(const float* a, const float* b, size_t m, size_t n, size_t k, float* out);
// out (m x n) = A (m x k) * B (k x n).
void GemmNN(const float* a, const float* b, size_t m, size_t n, size_t k, float* out);
}  // namespace kernels

// How a model's raw scores become probabilities, fitted on observations
// held back from training (robocse/eval.h FitCalibration). Stored in the
// snapshot file; the defaults are the unfitted map.
// sigmoid(score): the probability the model gives the triple being true
// under the logistic loss -log sigmoid(y f) (the paper's recipe; models
// trained with 1-vs-all are better read through the calibrated
// probabilities below). Saturates cleanly at 0 and 1.
float Confidence(float score);

struct Calibration {
  // Completion queries (h, r, ?) and (?, r, t): the probability of entity e
  // is softmax(score / temperature) over every entity of the model.
  // Default: 1 (the training loss's own softmax).
  float temperature = 1.0f;
  // Relation queries (h, ?, t): softmax(score / relation_temperature) over
  // every relation. Default: 1.
  float relation_temperature = 1.0f;
  // The score op: the probability that a triple holds is
  // sigmoid(score_scale * score + score_bias) (Platt scaling). Default: 1, 0.
  float score_scale = 1.0f;
  float score_bias = 0.0f;
  // Held-out queries the temperatures were fitted on; 0: unfitted.
  uint64_t fitted_queries = 0;
  friend bool operator==(const Calibration&, const Calibration&) = default;
};

// log sum_i exp(scores[i] / temperature), computed stably (the maximum is
// subtracted first); -inf for n = 0. The probability of candidate i is then
// exp(scores[i] / temperature - LogSumExp(...)). scores: size n.
// REQUIRES: temperature > 0.
double LogSumExp(const float* scores, size_t n, float temperature);
// exp(score / temperature - log_normalizer), in [0, 1].
float SoftmaxProbability(float score, float temperature, double log_normalizer);
// sigmoid(scale * score + bias), in [0, 1].
float PlattProbability(float score, const Calibration& c);

struct ScoredId {
  uint32_t id;
  float score;
  friend bool operator==(const ScoredId&, const ScoredId&) = default;
};

// The k best of scores[0..n) (or fewer when fewer are left), best first, by
// partial selection (O(n + k log k)). Ties are broken by the smaller id so
// the order is total and reproducible. Ids for which exclude(id) is true are
// skipped; an empty `exclude` skips nothing. NaN scores rank last.
// scores: size n.
std::vector<ScoredId> TopK(const float* scores, size_t n, size_t k,
                           const std::function<bool(uint32_t)>& exclude = {});

}  // namespace robocse
