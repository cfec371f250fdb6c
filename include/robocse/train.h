// Training of a Model: the reusable SGD core (AdaGrad state, per-thread
// workers, filtered negative sampling, one step on a batch of positives) and
// offline training from triple files built on it.
//
// Loss. Negative sampling: for every positive (h, r, t) and each of
// `negatives` corruptions (head or tail replaced by a uniformly drawn
// entity, or the relation replaced when corrupt_relations is set; a
// corruption that is a known triple is redrawn, so a negative is known only
// when every corruption of its positive is), the logistic loss
// -log sigma(y f(h,r,t)) with y = +1 / -1, plus l2 * (|v_h|^2 + |W_r|^2 +
// |v_t|^2) / 2 for the rows the triple touches. Every triple's gradient step
// is applied at once (one "SGD update"), with AdaGrad:
//   G += g*g;  x -= lr * g / sqrt(G + eps).
// With reciprocal relations (ModelOptions::reciprocal) a head corruption
// (h', r, t) is scored as f(t, r^-1, h') and the positive is stepped in both
// directions, f(h, r, t) and f(t, r^-1, h).
// 1-vs-all: each positive gives a tail query (h, r, ?) and a head query
// (?, r, t) scored against every entity (with reciprocal relations the head
// query is the tail query (t, r^-1, ?)); softmax cross-entropy on the true
// answer, mean over a batch, with the same L2 on the batch's rows; the whole
// entity table gets the dense gradient of the batch. With relation_softmax
// > 0, each positive also gives a relation query (h, ?, t) scored against
// every relation, weighted by relation_softmax.
//
// Thread-safety: an SgdWorker belongs to one thread. Several workers may run
// SgdStep on the same Model and AdaGradState at once: rows are then read and
// written without locks (Hogwild; Recht et al. 2011). The races are benign
// for quality, deliberate, and confined to the trainer's own live Model,
// never to a Model held by a published Snapshot.
#pragma once

#include <cstddef>
#include <cstdint>
#include <functional>
#include <memory>
#include <optional>
#include <string>
#include <string_view>
#include <vector>

#include "robocse/eval.h"
#include "robocse/model.h"
#include "robocse/snapshot.h"
#include "robocse/status.h"
#include "robocse/triples.h"

namespace robocse {

// Says whether a triple is known to be true, so it is never used as a
// negative. Implementations must be safe for concurrent const calls.
class TripleFilter {
 public:
  virtual ~TripleFilter() = default;
  virtual bool IsKnown(const Triple& x) const = 0;
};

// A TripleFilter over an in-memory open-addressing hash set (one probe
// sequence in a flat array, so a lookup costs about one cache miss).
// Not synchronised: fill it first, then share it for concurrent lookups.
class TripleSetFilter : public TripleFilter {
 public:
  void Add(const Triple& x);
  void Add(const std::vector<Triple>& xs) {
    for (const auto& x : xs) Add(x);
  }
  bool IsKnown(const Triple& x) const override;
  size_t size() const { return count_; }

 private:
  void Grow();
  std::vector<Triple> slots_;  // kEmptySlot marks a free slot; size a power of two
  size_t count_ = 0;
};

// AdaGrad's accumulated squared gradients, one float per parameter, laid out
// as the model's tables. Grows with the model (new rows start at zero).
class AdaGradState {
 public:
  AdaGradState() = default;
  explicit AdaGradState(const Model& model) { Resize(model); }
  // Grows to the model's current table sizes.
  void Resize(const Model& model);
  float* entity(EntityId e) { return entities_.data() + size_t{e} * dim_; }
  float* relation(RelationId r) { return relations_.data() + size_t{r} * dim_; }
  // REQUIRES: the model has reciprocal relations.
  float* inverse_relation(RelationId r) { return inverse_relations_.data() + size_t{r} * dim_; }
  float* entity_table() { return entities_.data(); }
  size_t num_entities() const { return dim_ ? entities_.size() / dim_ : 0; }
  size_t num_relations() const { return dim_ ? relations_.size() / dim_ : 0; }

 private:
  uint32_t dim_ = 0;
  std::vector<float> entities_;
  std::vector<float> relations_;
  std::vector<float> inverse_relations_;  // empty unless the model is reciprocal
};

enum class TrainMode : uint8_t {
  kNegativeSampling = 0,  // logistic loss on each positive and its corruptions
  kOneVsAll = 1,          // softmax over all entities per query
};
std::string_view TrainModeName(TrainMode mode);  // "negative", "1vsall"
Result<TrainMode> ParseTrainMode(std::string_view name);

// SgdOptions::candidates: choose from the graph's size (ResolveCandidates).
inline constexpr uint32_t kAutoCandidates = UINT32_MAX;
// With kAutoCandidates, graphs of at most this many entities score every
// entity; larger ones a sampled softmax over kAutoSampledCandidates.
inline constexpr size_t kAutoFullSoftmaxEntities = 16384;
inline constexpr uint32_t kAutoSampledCandidates = 2048;
// SgdOptions::n3: choose from the graph's size (ResolveN3): kAutoN3Weight
// x min(1, |E| / kAutoFullSoftmaxEntities). Small dense graphs (UMLS,
// Kinship) learn best with almost none, large sparse ones need it.
inline constexpr float kAutoN3 = -1.0f;
inline constexpr float kAutoN3Weight = 0.05f;

// Hyperparameters of one SGD step (shared by offline and online training).
// The defaults are the default recipe (see TrainRecipe below): 1-vs-all,
// N3, the relation-prediction term; the model's reciprocal relations are
// in TrainOptions::model.
struct SgdOptions {
  // Loss and candidate scheme. Default: kOneVsAll (the 2019 recipe,
  // TrainRecipe::kRoboCSE2019, uses kNegativeSampling).
  TrainMode mode = TrainMode::kOneVsAll;
  // Negatives per positive (negative sampling). Default: 9 (RoboCSE).
  // More negatives: better ranking, proportionally slower epochs.
  uint32_t negatives = 9;
  // Also corrupt the relation: one negative in three replaces the relation
  // instead of an entity. Default: false (RoboCSE corrupted head and tail).
  bool corrupt_relations = false;
  // Redraw a corruption that is a known triple (see SampleNegative).
  // Default: true (RoboCSE found filtered sampling better).
  bool filter_negatives = true;
  // AdaGrad base learning rate. Default: 0.1 (Liu et al. 2017).
  float learning_rate = 0.1f;
  // L2 weight on the rows a triple touches. Default: 0 (the 2019 recipe:
  // 1e-3; with 1-vs-all, N3 takes its place).
  float l2 = 0.0f;
  // 1-vs-all only: weight of the N3 regularizer (Lacroix et al. 2018), the
  // sum of |x|^3 over the rows each positive touches, mean over the batch.
  // kAutoN3 (any negative value): chosen from the graph's size. Default:
  // kAutoN3. On the large graphs it is what keeps 1-vs-all from
  // overfitting (0.05-0.1 with l2 = 0).
  float n3 = kAutoN3;
  // 1-vs-all only: weight of a third query per positive, (h, ?, t) scored
  // against every relation (softmax cross-entropy on the true relation),
  // next to the tail and head queries of weight 1. 0 (or less): no relation
  // query, the head and tail queries only. Default: 0.25.
  float relation_softmax = 0.25f;
  // AdaGrad's epsilon in x -= lr g / sqrt(G + eps). Default: 1e-8.
  float adagrad_eps = 1e-8f;
  // 1-vs-all only: score each query against the batch's own entities and
  // this many more drawn uniformly per batch (a sampled softmax whose
  // candidates the batch shares), instead of against every entity. 0 or
  // >= |E|: all entities; kAutoCandidates: all entities up to
  // kAutoFullSoftmaxEntities, else kAutoSampledCandidates. Default:
  // kAutoCandidates. An epoch costs about (candidates + 2 x batch) / |E| of
  // a full one; the batch's own entities make frequent entities frequent
  // negatives, as in the full softmax.
  uint32_t candidates = kAutoCandidates;
};

// The sampled candidates a 1-vs-all step over `num_entities` entities uses:
// 0 for every entity, else the count (see SgdOptions::candidates).
uint32_t ResolveCandidates(uint32_t candidates, size_t num_entities);
// The N3 weight a step over `num_entities` entities uses (see SgdOptions::n3).
float ResolveN3(float n3, size_t num_entities);

// What one call to SgdStep did.
struct StepStats {
  double loss = 0;         // summed loss of every scored triple or query
  uint64_t updates = 0;    // triples (positive or negative) or queries stepped
  uint64_t positives = 0;  // positives consumed
};

// Per-thread scratch and RNG. Preallocated for a dimension and an entity
// count; SgdStep grows it when the model grew.
class SgdWorker {
 public:
  // `seed` seeds the worker's RNG (use base + thread index).
  explicit SgdWorker(uint64_t seed) : rng_(seed) {}
  Rng& rng() { return rng_; }

  // One SGD pass over `positives` (each id within the model). Negative
  // sampling: each positive, then each of its negatives, is one update.
  // 1-vs-all: the positives form one batch of 2 * n queries.
  // `known` may be nullptr (no filtering). Returns what was done.
  StepStats Step(const SgdOptions& options, const TripleFilter* known, const Triple* positives,
                 size_t n, Model* model, AdaGradState* adagrad);

  // One corruption of `positive` as Step draws it: head or tail (or, with
  // corrupt_relations, one time in three the relation) replaced by a uniform
  // id, redrawn up to 10 times while `known` (may be nullptr) says it is
  // known, then found by a scan of the slots; known only when every
  // corruption is. REQUIRES: num_entities > 0, num_relations > 0.
  Triple SampleNegative(const SgdOptions& options, const TripleFilter* known,
                        const Triple& positive, uint32_t num_entities, uint32_t num_relations);

 private:
  void EnsureScratch(const Model& model, size_t batch);
  void Prefetch(const Triple& x, const Model& m, AdaGradState* g);
  double UpdateTriple(const SgdOptions& o, const Triple& x, float y, bool inverse, Model* m,
                      AdaGradState* g);
  StepStats StepOneVsAll(const SgdOptions& o, const Triple* positives, size_t n, Model* m,
                         AdaGradState* g);
  StepStats StepSampledSoftmax(const SgdOptions& o, const Triple* positives, size_t n, Model* m,
                               AdaGradState* g);
  // AdaGrad on the relation table with gradient dR (|R| x d) and, with
  // reciprocal relations, on the inverse table with dR + |R| x d.
  void UpdateRelationTables(const SgdOptions& o, const float* dR, Model* m, AdaGradState* g);
  // The relation queries of a 1-vs-all batch: entity rows are read from
  // `rows` (row slot[e], or e when slot is nullptr) and their gradients
  // added to `drows` at the same slots; the relations' gradient is added to
  // dR. Each query's softmax gradient is scaled by o.relation_softmax *
  // inv_q. Returns the queries' summed loss times o.relation_softmax.
  double RelationQueries(const SgdOptions& o, const Triple* positives, size_t n, const Model& m,
                         const float* rows, const uint32_t* slot, float inv_q, float* drows,
                         float* dR);

  Rng rng_;
  uint32_t dim_ = 0;
  // Triple step: df/dh, df/dr, df/dt.
  std::vector<float> dh_, dr_, dt_;
  // Negative sampling: the positive and its negatives of one step.
  std::vector<Triple> group_;
  // 1-vs-all: queries (2n x d), scores (2n x |E|), query gradients, entity
  // gradient (|E| x d).
  std::vector<float> queries_, scores_, dqueries_, dentities_;
  // Sampled softmax: the candidates' entity ids, each entity's slot among
  // them (kNoSlot when not a candidate), their rows gathered (c x d).
  std::vector<uint32_t> candidates_, slot_of_;
  std::vector<float> candidate_rows_;
  // Relation queries: queries (n x d), scores (n x |R|), query gradients
  // (n x d), the relations' gradient (|R| x d) and one row of scratch.
  std::vector<float> rel_queries_, rel_scores_, rel_dqueries_, rel_grad_, rel_row_;
};

// The epochs of one Hogwild training run over a fixed list of triples:
// one SgdWorker per thread and the shuffled order of the triples. Each
// epoch shuffles the order, splits it into one contiguous range per worker
// and steps each range in batches of batch_size on its own thread; the
// workers update the model and AdaGrad state together without locks
// (Hogwild). With one thread and a fixed seed the run is bit-identical from
// one time to the next. Offline training and the online trainer's first
// pass both run their epochs through it.
class EpochRunner {
 public:
  // Worker w's RNG is seeded from `seed` and w, the shuffle from `seed`.
  EpochRunner(uint32_t threads, uint64_t seed, size_t num_triples);

  // One epoch over `triples` (num_triples of them, ids within `model`).
  // Returns what the workers did, summed, or Internal with the first
  // worker's error message ("<what>: a worker failed: ...").
  Result<StepStats> Epoch(const std::vector<Triple>& triples, size_t batch_size, const SgdOptions& sgd,
                          const TripleFilter* filter, Model* model, AdaGradState* adagrad,
                          std::string_view what);
  uint32_t threads() const { return static_cast<uint32_t>(workers_.size()); }

 private:
  std::vector<std::unique_ptr<SgdWorker>> workers_;
  std::vector<uint32_t> order_;
  Rng shuffle_;
};

// Progress of offline training, reported after each epoch.
struct EpochProgress {
  uint32_t epoch = 0;          // 1-based
  uint32_t epochs = 0;         // planned
  double mean_loss = 0;        // per update
  double updates_per_second = 0;
  double triples_per_second = 0;  // positives per second
  double elapsed_seconds = 0;
  double eta_seconds = 0;      // at the current pace, for the planned epochs
  double valid_mrr = -1;       // filtered MRR on validation if evaluated this epoch, else -1
  bool improved = false;
};

// The default recipe's model: ANALOGY, d = 200, reciprocal relations,
// parameters drawn from N(0, 0.05^2).
ModelOptions DefaultRecipeModel();

// The defaults of TrainOptions are the default recipe (kDefault):
// 1-vs-all with every entity as a candidate on graphs of up to
// kAutoFullSoftmaxEntities entities and a sampled softmax above, N3 0.05,
// reciprocal relations, the relation-prediction term (0.25), AdaGrad lr
// 0.1, up to 1000 epochs with early stopping on validation (every 2
// epochs, patience 4) when a validation set is given. kRoboCSE2019 is the
// RoboCSE paper's recipe (Liu et al. 2017's settings): negative sampling
// with 9 filtered negatives, L2 1e-3, init 0.1, no reciprocal relations,
// 100 epochs, validation every 5 with patience 3.
enum class TrainRecipe : uint8_t { kDefault = 0, kRoboCSE2019 = 1 };
std::string_view TrainRecipeName(TrainRecipe recipe);  // "default", "robocse2019"
Result<TrainRecipe> ParseTrainRecipe(std::string_view name);

struct TrainOptions {
  // Model kind, dimension and initialisation. Default: DefaultRecipeModel().
  ModelOptions model = DefaultRecipeModel();
  // The step's hyperparameters. Default: SgdOptions defaults.
  SgdOptions sgd;
  // Passes over the training triples (an upper bound when validating).
  // Default: 1000.
  uint32_t epochs = 1000;
  // Positives per SgdStep call (and per 1-vs-all batch). Default: 128.
  uint32_t batch_size = 128;
  // Hogwild worker threads. 1 is bit-identical across runs with a fixed
  // seed; more are faster and, by design, not bit-reproducible.
  // Default: 1.
  uint32_t threads = 1;
  // Seeds the initial parameters, the shuffles and the workers. Default: 1.
  uint64_t seed = 1;
  // Evaluate filtered MRR (head + tail) on the validation triples every this
  // many epochs (0: never); the best model seen is returned. Default: 2.
  uint32_t eval_every = 2;
  // Stop after this many evaluations without improvement (0: never stop
  // early). Default: 4.
  uint32_t patience = 4;
  // Validation triples used for early stopping (0: all). Default: 0.
  size_t valid_max = 0;
  // Stop after this many seconds of training (0: no limit). Default: 0.
  double time_limit_seconds = 0;
};

// The options of a recipe (every other field at its TrainOptions default).
TrainOptions RecipeOptions(TrainRecipe recipe);

// What the default recipe changes on a graph of more than
// `above_entities` entities. `robocse train` applies each of them that is
// not given as a flag; robocsed's first pass keeps its --dim, fixed before
// its vocabulary grows.
struct GraphSizeSettings {
  size_t above_entities = 0;
  uint32_t dim = 0;
  uint32_t batch_size = 0;
  std::optional<float> n3;             // nullopt: the recipe's own
  std::optional<uint32_t> eval_every;  // nullopt: the recipe's own
};

// Graphs of more than kAutoFullSoftmaxEntities entities, where 1-vs-all
// samples its candidates: d = 800, batches of 256, N3 0.1, validation every
// 4 epochs (patience 4: 16 epochs without a better validation MRR). Such
// graphs (WN18RR: 40,559 entities, 2.1 triples an entity) are sparse and
// gain from the capacity (docs/accuracy.md: test MRR 0.4377 at d = 200,
// 0.4649 at d = 800), and an epoch costs what a sampled softmax costs, so
// the run stays within the hour on 2 cores.
inline constexpr GraphSizeSettings kLargeGraphSettings{kAutoFullSoftmaxEntities, 800, 256, 0.1f, 4u};

// Graphs of more than 8,192 entities and at most kAutoFullSoftmaxEntities,
// where 1-vs-all scores every entity: d = 400 and batches of 256. FB15k-237
// (14,505 entities) reached test MRR 0.3389 at d = 400 against 0.3191 at
// d = 200 (docs/accuracy.md); d = 800 with every entity a candidate would
// cost twice that, about 3 minutes an epoch on 2 cores.
inline constexpr GraphSizeSettings kMidGraphSettings{8192, 400, 256, std::nullopt, std::nullopt};

// The settings of the largest class `num_entities` is above (large, then
// mid), or nullptr for a smaller graph.
inline const GraphSizeSettings* GraphSizeSettingsFor(size_t num_entities) {
  for (const GraphSizeSettings* s : {&kLargeGraphSettings, &kMidGraphSettings}) {
    if (num_entities > s->above_entities) return s;
  }
  return nullptr;
}

// OK when the options are usable, else InvalidArgument saying why.
Status ValidateTrainOptions(const TrainOptions& options);

struct TrainResult {
  Model model;            // the best model (by validation MRR when validated)
  uint64_t training_steps = 0;  // updates applied to reach `model`
  uint32_t epochs_run = 0;
  uint32_t best_epoch = 0;
  double best_valid_mrr = -1;   // -1 when never validated
  double seconds = 0;
  double loss = 0;              // mean loss per update of the best model's epoch (the last unvalidated)
};

using ProgressFn = std::function<void(const EpochProgress&)>;

// Trains a model on `train` (repeated triples are repeated observations and
// weigh accordingly) over `num_entities` x `num_relations` ids, with early
// stopping on `valid` (may be empty) filtered by `known` (train + valid; may
// be nullptr when valid is empty). Negatives are filtered against the
// distinct training triples. `progress` (may be empty) is called after each
// epoch on the calling thread. InvalidArgument for bad options or ids out of
// range; Internal if a worker failed.
Result<TrainResult> TrainOffline(const std::vector<Triple>& train, const std::vector<Triple>& valid,
                                 const KnownTriples* known, size_t num_entities,
                                 size_t num_relations, const TrainOptions& options,
                                 const ProgressFn& progress = {});

// As TrainOffline, but continues from `start` (a trained model, grown to
// the given counts) instead of fresh parameters: its kind and dimension
// stand, options.model's are not used. The AdaGrad state starts afresh.
// InvalidArgument as TrainOffline, or when `start` holds more entities or
// relations than the counts.
Result<TrainResult> TrainOfflineFrom(Model start, const std::vector<Triple>& train,
                                     const std::vector<Triple>& valid, const KnownTriples* known,
                                     size_t num_entities, size_t num_relations,
                                     const TrainOptions& options, const ProgressFn& progress = {});

// Writes the settings of `options` into a snapshot's hyperparameter record
// (the model's kind and dimension are in the snapshot itself): "mode", "lr",
// "l2", "n3", "relation_softmax", "negatives", "candidates", "reciprocal",
// "epochs", "batch_size", ... and, when `result` is given, "epochs_run",
// "best_epoch" and "valid_mrr". One home for the record that `robocse
// train`, the experiments and the online trainer write.
void RecordTrainOptions(const TrainOptions& options, const TrainResult* result,
                        std::map<std::string, HyperValue>* record);
// The step's settings alone (the online trainer's steps).
void RecordSgdOptions(const SgdOptions& sgd, std::map<std::string, HyperValue>* record);

// A ProgressFn printing "epoch 3/100 loss 0.2134 1.23M upd/s 123k triples/s
// valid_mrr 0.512* ETA 1m20s" lines to stderr.
ProgressFn StderrProgress();

}  // namespace robocse
