// The RoboCSE paper's experiments (Daruna et al., ICRA 2019, sections IV-V):
// the count-based metrics MRR* and Hits@5*, the baselines, the fold
// protocols of triple generalization and environment generalization, the
// measured memory of a model, and their reports.
//
// MRR* and Hits@5*. For a test triple (h, r, t) and a query side
//   tail (h, r, ?), head (?, r, t), relation (h, ?, t),
// the candidates are every entity (relation) except those whose completed
// triple is in an excluded set (the fold's training triples in triple
// generalization; nothing in environment generalization). The answer is
// never excluded.
//   G, the ground-truth rank: 1 + the number of candidates whose completed
//     triple was observed strictly more often than the answer's in the
//     reference counts (ties share the best place: competition ranking).
//   I, the inferred rank: 1 + the candidates the method scores strictly
//     higher + half of those it scores exactly the same (the mean of the
//     optimistic and the pessimistic rank).
//   Hits@5* = mean(|G - I| < 5),  MRR* = mean(1 / (|G - I| + 1)).
// When every count is 1 (no observation counts), G = 1 for every query, so
// MRR* is the MRR and Hits@5* the Hits@5 of the ranking filtered by the
// excluded set only.
//
// Baselines (each ranks the same candidates):
//   frequency  candidates ordered by the training count of the completed
//              triple, ties broken by the training count of the completion
//              in its role (tails of r, heads of r, or relation r overall);
//              remaining ties share the mean rank. "The most-observed
//              completion in training".
//   type_chance the expected metric of a uniformly random order of the
//              candidates of the answer's type placed above every other
//              candidate (the paper's upper bound for description-logic
//              systems). Types: the range of r (entities seen as its tails
//              anywhere in the data) for (h, r, ?), its domain (heads) for
//              (?, r, t), and for (h, ?, t) the relations whose domain holds
//              h and whose range holds t.
//   random     the expected metric of a uniformly random order of all
//              candidates.
// Chance baselines are exact expectations per query, not samples.
//
// Thread-safety: the functions are reentrant; the classes are values with
// no internal synchronisation (concurrent const use is safe).
#pragma once

#include <array>
#include <cmath>
#include <cstddef>
#include <cstdint>
#include <functional>
#include <memory>
#include <string>
#include <string_view>
#include <unordered_map>
#include <vector>

#include "robocse/eval.h"
#include "robocse/model.h"
#include "robocse/status.h"
#include "robocse/triples.h"

namespace robocse {

// ---- Counts, types, metrics ----

enum class QuerySide : uint8_t {
  kHead = 0,      // (?, r, t)
  kRelation = 1,  // (h, ?, t)
  kTail = 2,      // (h, r, ?)
};
inline constexpr QuerySide kQuerySides[3] = {QuerySide::kHead, QuerySide::kRelation,
                                             QuerySide::kTail};
// "(?,r,t)", "(h,?,t)", "(h,r,?)".
std::string_view QuerySideName(QuerySide side);
// "head", "relation", "tail" (used as JSON keys).
std::string_view QuerySideKey(QuerySide side);

// Observation counts of distinct triples, with the marginal counts the
// frequency baseline backs off to.
class TripleCounts {
 public:
  // Adds n observations of x. REQUIRES: n > 0.
  void Add(const Triple& x, uint64_t n = 1);
  void Add(const std::vector<Triple>& observations) {
    for (const Triple& x : observations) Add(x);
  }
  // 0 for a triple never observed.
  uint64_t Count(const Triple& x) const;
  // Observations of (., r, t) / (h, r, .) / (., r, .).
  uint64_t TailMarginal(RelationId r, EntityId t) const;
  uint64_t HeadMarginal(EntityId h, RelationId r) const;
  uint64_t RelationMarginal(RelationId r) const;
  // The distinct triples, sorted.
  std::vector<Triple> Distinct() const;
  size_t distinct() const { return counts_.size(); }
  uint64_t total() const { return total_; }
  uint64_t max_count() const { return max_; }
  // Each distinct triple repeated Count() times, sorted (training observations).
  std::vector<Triple> Observations() const;

 private:
  static uint64_t Key(uint32_t a, uint32_t b) { return (uint64_t{a} << 32) | b; }
  std::unordered_map<Triple, uint64_t, TripleHash> counts_;
  std::unordered_map<uint64_t, uint64_t> tail_marginal_;  // (r, t)
  std::unordered_map<uint64_t, uint64_t> head_marginal_;  // (h, r)
  std::unordered_map<uint32_t, uint64_t> relation_marginal_;
  uint64_t total_ = 0;
  uint64_t max_ = 0;
};

// Answer types derived from the triples that occur in the data (see the top
// of this file). Sorted id lists.
class AnswerTypes {
 public:
  AnswerTypes() = default;
  AnswerTypes(const std::vector<Triple>& distinct, size_t num_entities, size_t num_relations);
  // Entities seen as tails / heads of r.
  const std::vector<EntityId>& Range(RelationId r) const { return range_[r]; }
  const std::vector<EntityId>& Domain(RelationId r) const { return domain_[r]; }
  // Relations whose domain holds h and whose range holds t.
  std::vector<RelationId> RelationsFor(EntityId h, EntityId t) const;
  size_t num_relations() const { return range_.size(); }

 private:
  std::vector<std::vector<EntityId>> range_, domain_;
};

// 1 + |{i : keys[i] > keys[answer]}| (ties share the best place).
// keys: size n. REQUIRES: answer < n.
double CompetitionRank(const double* keys, size_t n, uint32_t answer);
// 1 + |{i : s[i] > s[answer]}| + |{i != answer : s[i] == s[answer]}| / 2.
// A NaN answer ranks last. scores: size n. REQUIRES: answer < n.
double MeanTieRank(const float* scores, size_t n, uint32_t answer);

// Per-query values of the starred metrics.
inline double StarReciprocal(double g, double i) { return 1.0 / (std::abs(g - i) + 1.0); }
inline double StarHit(double g, double i) { return std::abs(g - i) < 5.0 ? 1.0 : 0.0; }

// The expected MRR* and Hits@5* when I is uniform on {1..t}.
struct StarExpectation {
  double mrr = 0;
  double hits5 = 0;
};
// REQUIRES: t >= 1.
StarExpectation ExpectedStarUniform(double g, size_t t);

// ---- Statistics ----

struct Summary {
  size_t n = 0;
  double mean = 0;
  double std = 0;  // sample standard deviation (n - 1); 0 when n < 2
  double min = 0;
  double max = 0;
};
Summary Summarize(const std::vector<double>& xs);

struct MannWhitney {
  double u = 0;       // U of the first sample
  double z = 0;       // standardised U (sign: > 0 when the first sample is larger)
  double p = 1;       // two-sided
  bool exact = false; // p from the exact distribution of U
  size_t n1 = 0, n2 = 0;
};
// Two-sided two-sample Mann-Whitney U test: exact when there are no ties
// and both samples have at most 20 values, otherwise the normal
// approximation with tie and continuity correction. p = 1 when either
// sample is empty or every value is tied.
MannWhitney MannWhitneyU(const std::vector<double>& a, const std::vector<double>& b);

// ---- Data ----

// One fold: training observations (repeated triples are repeated
// observations) and distinct held-out triples.
struct Fold {
  std::vector<Triple> train;
  std::vector<Triple> valid;
  std::vector<Triple> test;
};

struct ExperimentData {
  std::string name;    // the folder's (or file's) base name
  std::string layout;  // "folds", "split", "split+counts" or "env"
  Vocabulary entities, relations;
  // Observations of every triple in the whole data (the reference of G).
  TripleCounts counts;
  // False when the data carries no counts (every triple occurs once).
  bool has_counts = false;
  // The published folds (5 for robocse-thor-icra2019, 1 for a
  // train/valid/test split); empty for "env".
  std::vector<Fold> folds;
  // "env" layout: every observation and the index of its env in env_names.
  std::vector<Triple> observations;
  std::vector<uint32_t> observation_env;
  std::vector<std::string> env_names;
  std::vector<std::string> notes;  // what the loader did, for the report
};

// Loads an experiment's data. `path` is either
//   - a folder with fold_0..fold_K/{train,valid,test}.txt and gt.txt (every
//     observation a line) and optionally entities.txt and relations.txt
//     (the vocabulary, so names that never occur still count);
//   - a folder with train.txt, valid.txt, test.txt and optionally gt.txt
//     and gt_counts.txt / train_counts.txt (4th column: count). With
//     gt_counts.txt the counts come from it and training observations from
//     train_counts.txt; otherwise every triple counts once;
//   - a TSV file head, relation, tail, env ("env" layout).
// IOError when nothing readable is there; InvalidArgument for malformed
// files or held-out triples that are also training triples.
Result<ExperimentData> LoadExperimentData(const std::string& path);

// The paper's triple-generalization folds: the distinct triples of `all`
// shuffled by `seed` and cut into k equal parts; part f is halved into valid
// and test, and the training observations are every observation (Count()
// copies) of the other triples. REQUIRES: k >= 2, all.distinct() >= 2 * k.
std::vector<Fold> MakeTripleFolds(const TripleCounts& all, uint32_t k, uint64_t seed);

// Rooms grouped for environment generalization.
struct EnvFold {
  // Per room type (sorted names in EnvSplit::types), training rooms in the
  // order they are added as N grows, and the held-out rooms.
  std::vector<std::vector<uint32_t>> train;  // [type][i]: env index
  std::vector<uint32_t> valid;
  std::vector<uint32_t> test;
};
struct EnvSplit {
  std::vector<std::string> types;       // room types, sorted
  std::vector<uint32_t> env_type;       // per env: index into types
  std::vector<EnvFold> folds;
  size_t rooms_per_type = 0;            // balanced: the fewest rooms of any type
};
// The room type of an env id: the text after its last '_'
// ("house3_kitchen" -> "kitchen"), or the whole id when it has none.
std::string RoomTypeOf(std::string_view env);
// The paper's environment-generalization folds: per room type, rooms
// (atomic units) shuffled by `seed`, balanced to the same number per type,
// cut into k parts; part f is halved into valid and test, the rest trains.
// InvalidArgument when a type has fewer than k rooms.
Result<EnvSplit> MakeEnvFolds(const ExperimentData& data, uint32_t k, uint64_t seed);

// ---- Experiments ----

// Trains a model for one run on `train` (observations) with early stopping
// on `valid`, over the data's full vocabularies. `run` numbers the runs of
// an experiment from 0 (callers derive seeds from it).
using ModelTrainer = std::function<Result<Model>(const std::vector<Triple>& train,
                                                 const std::vector<Triple>& valid,
                                                 size_t num_entities, size_t num_relations,
                                                 uint32_t run)>;

inline constexpr const char* kMethodNames[4] = {"robocse", "frequency", "type_chance", "random"};
inline constexpr size_t kNumMethods = 4;

// Per-query values of one group of queries for every method.
struct StarValues {
  std::vector<double> mrr[kNumMethods];
  std::vector<double> hits5[kNumMethods];
  std::vector<double> g;  // ground-truth ranks
  void Append(const StarValues& o);
  size_t size() const { return g.size(); }
};

// The queries of one run: indexed [relation][side].
struct StarRun {
  std::vector<std::array<StarValues, 3>> groups;
};

// Scores the starred metrics of `test` for the model and every baseline.
//   exclude: completed triples removed from the candidates (may be empty).
//   reference: counts that define G.
//   train_counts: the frequency baseline's counts.
//   types: the answer types of type_chance.
StarRun EvaluateStar(const Model& model, const std::vector<Triple>& test,
                     const KnownTriples& exclude, const TripleCounts& reference,
                     const TripleCounts& train_counts, const AnswerTypes& types);

struct TripleGeneralizationOptions {
  // "published" uses the data's folds; a number k makes k folds with
  // MakeTripleFolds from the whole data. Default: "published".
  std::string folds = "published";
  // Seeds MakeTripleFolds. Default: 1.
  uint64_t fold_seed = 1;
  // Run only the first max_folds folds (0: all). Default: 0.
  uint32_t max_folds = 0;
};

// The starred metrics of a model on a fold's validation triples, blind to
// the fold's test triples: candidates exclude the fold's training triples;
// G comes from the training observations plus the validation triples'
// counts in `counts` (so every test triple counts 0); the relations are
// pooled per side. `score` is the mean of the three sides' MRR*, what the
// selection below maximises.
struct ValidationStar {
  double mrr[3] = {0, 0, 0};    // indexed by QuerySide
  double hits5[3] = {0, 0, 0};
  size_t queries = 0;           // per side
  double score = 0;
};
ValidationStar EvaluateValidationStar(const Model& model, const Fold& fold,
                                      const TripleCounts& counts);

// One training setting of a selection on validation data.
struct NamedTrainer {
  std::string name;  // how the report names it, e.g. "mode=1vsall l2=0.01"
  ModelTrainer trainer;
};

// Runs triple generalization: per fold, trains with `trainer` and scores
// the fold's test triples (candidates exclude the fold's training triples;
// G from the whole data's counts). Returns the results as JSON text (the
// layout is documented in docs/paper.md) or the first error.
Result<std::string> RunTripleGeneralization(const ExperimentData& data,
                                            const TripleGeneralizationOptions& options,
                                            const ModelTrainer& trainer);

// The same with a selection on validation data: per fold, every setting is
// trained (run index = the fold's, so settings share seeds) and scored by
// EvaluateValidationStar; the model with the highest score (the first on a
// tie) is the one scored on the fold's test triples. The test triples play
// no part in the choice. The JSON adds "selection" (per fold, every
// setting's validation metrics and the chosen one). InvalidArgument when
// `settings` is empty.
Result<std::string> RunTripleGeneralization(const ExperimentData& data,
                                            const TripleGeneralizationOptions& options,
                                            const std::vector<NamedTrainer>& settings);

struct EnvironmentGeneralizationOptions {
  // Training rooms per room type (values above the available are dropped).
  // Default: 1, 2, 3, 5, 9, 15, 24.
  std::vector<uint32_t> rooms = {1, 2, 3, 5, 9, 15, 24};
  // Folds. Default: 5 (the paper).
  uint32_t folds = 5;
  // Seeds the room shuffles. Default: 1.
  uint64_t seed = 1;
  // Run only the first max_folds folds (0: all). Default: 0.
  uint32_t max_folds = 0;
};

// Runs environment generalization on "env" data: per fold and per N,
// trains on the observations of N training rooms of each type and scores
// the distinct triples of the fold's test rooms (no candidate excluded; G
// from the test rooms' counts), robocse against the frequency baseline.
Result<std::string> RunEnvironmentGeneralization(const ExperimentData& data,
                                                 const EnvironmentGeneralizationOptions& options,
                                                 const ModelTrainer& trainer);

// Heap bytes in use by this process as the allocator accounts them
// (glibc mallinfo2: arena bytes in use + mmapped bytes), and the resident
// set size from /proc/self/statm. 0 when unavailable.
size_t AllocatedBytes();
size_t ResidentBytes();

struct MemoryOptions {
  // Dimensions measured. Default: 100 (the paper's, from its 96 KB for
  // 117 + 3 rows at 8 bytes) and 200 (the project's default).
  std::vector<uint32_t> dims = {100, 200};
  // Synthetic entity counts measured for the scaling rows. Default:
  // 1,000, 10,000, 100,000 (with the data's relation count).
  std::vector<size_t> scale_entities = {1000, 10000, 100000};
  // Builds what a daemon serves from a model (a decoded Snapshot holding
  // the data's vocabularies) and returns it; its bytes are measured while
  // it is held. Empty: only the bare Model is measured.
  std::function<std::shared_ptr<const void>(const ExperimentData&, const Model&)> hold_snapshot;
};

// Measures the bytes a Model and a decoded Snapshot hold for the data's
// vocabulary sizes, against (|E| + |R|) x d x 8 (the paper) and x 4 (ours).
Result<std::string> RunMemory(const ExperimentData& data, const MemoryOptions& options);

// A Markdown report of the JSON text returned by one of the Run* functions
// above; `command` is the command line that produced it.
std::string ExperimentReportMarkdown(const std::string& results_json, const std::string& command);

}  // namespace robocse
