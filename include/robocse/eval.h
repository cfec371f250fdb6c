// Evaluation: standard filtered link-prediction ranking (Bordes et al. 2013).
//
// For a test triple (h, r, t) and a query side:
//   tail  (h, r, ?): candidates are all entities, the answer is t;
//   head  (?, r, t): candidates are all entities, the answer is h;
//   relation (h, ?, t): candidates are all relations, the answer is r.
// Every other candidate that completes a known true triple (KnownTriples:
// usually train + valid + test) is removed before ranking ("filtered").
// With G candidates scoring strictly higher than the answer and E others
// scoring exactly the same, the rank is the mean of the optimistic and the
// pessimistic rank: 1 + G + E/2. MRR is the mean of 1/rank; Hits@k the
// fraction of queries with rank <= k.
//
// "overall" aggregates the head and tail queries (as the published marks on
// WN18RR, FB15k-237, UMLS and Kinship do); relation queries are reported on
// their own. "per relation" aggregates the head and tail queries of the test
// triples of each relation.
//
// Thread-safety: KnownTriples is immutable after its Add() calls; concurrent
// const use is safe. EvaluateRanking is reentrant.
#pragma once

#include <cstddef>
#include <cstdint>
#include <string>
#include <unordered_map>
#include <vector>

#include "robocse/model.h"
#include "robocse/triples.h"

namespace robocse {

// The true triples used for filtering, indexed by each query side.
class KnownTriples {
 public:
  void Add(const Triple& x);
  void Add(const std::vector<Triple>& xs) {
    for (const auto& x : xs) Add(x);
  }
  bool Contains(const Triple& x) const;
  size_t size() const { return size_; }

  // The distinct known tails of (h, r, ?), heads of (?, r, t), relations of
  // (h, ?, t); empty when none. Views live until the next Add().
  const std::vector<EntityId>& Tails(EntityId h, RelationId r) const;
  const std::vector<EntityId>& Heads(RelationId r, EntityId t) const;
  const std::vector<RelationId>& Relations(EntityId h, EntityId t) const;

 private:
  static uint64_t Key(uint32_t a, uint32_t b) { return (uint64_t{a} << 32) | b; }
  std::unordered_map<uint64_t, std::vector<EntityId>> tails_;      // (h, r)
  std::unordered_map<uint64_t, std::vector<EntityId>> heads_;      // (r, t)
  std::unordered_map<uint64_t, std::vector<RelationId>> relations_;  // (h, t)
  size_t size_ = 0;
};

// Aggregated ranks of one group of queries.
struct RankMetrics {
  uint64_t count = 0;     // queries
  double sum_rr = 0;      // sum of 1/rank
  double sum_rank = 0;    // sum of rank
  uint64_t hits1 = 0, hits3 = 0, hits10 = 0;

  void AddRank(double rank);
  void Merge(const RankMetrics& o);
  double mrr() const { return count ? sum_rr / count : 0.0; }
  double mean_rank() const { return count ? sum_rank / count : 0.0; }
  double hits_at1() const { return count ? double(hits1) / count : 0.0; }
  double hits_at3() const { return count ? double(hits3) / count : 0.0; }
  double hits_at10() const { return count ? double(hits10) / count : 0.0; }
};

struct RankingOptions {
  // Which query sides to rank. Default: all three.
  bool heads = true;
  bool tails = true;
  bool relations = true;
  // Rank only the first max_triples test triples (0: all). Used by early
  // stopping on a large validation set. Default: 0.
  size_t max_triples = 0;
  // Worker threads (each with its own score buffer). Default: 1.
  uint32_t threads = 1;
  // Head and tail queries rank the answer only among the entities e with
  // (*candidates)[e] != 0 (nullptr: every entity); `entities` of the report
  // is then their count. A test triple whose answer is not a candidate is
  // the caller's to leave out. REQUIRES: size() == the model's entities.
  // Default: nullptr.
  const std::vector<uint8_t>* candidates = nullptr;
};

struct RankingReport {
  RankMetrics overall;   // head + tail queries
  RankMetrics head;
  RankMetrics tail;
  RankMetrics relation;
  std::vector<RankMetrics> per_relation;  // indexed by RelationId, head + tail queries
  size_t triples = 0;    // test triples ranked
  size_t entities = 0;   // candidates of a head or tail query
};

// `overall` with `skipped` more test triples, each of whose head and tail
// queries counts as a miss ranked last (rank = entities): the figure over
// the whole test file, comparable with evaluations that keep triples
// naming entities the model never trained on (published WN18RR and
// FB15k-237 results do).
RankMetrics OverallWithSkipped(const RankingReport& report, size_t skipped);

// The filtered rank of `answer` among scores[0..n) after removing the ids in
// `known` other than `answer` (ties: 1 + greater + equal/2).
// scores: size n. REQUIRES: answer < n, every id in known < n.
double FilteredRank(const float* scores, size_t n, uint32_t answer,
                    const std::vector<uint32_t>& known);

// Ranks every test triple on the selected sides against `model`, filtered by
// `known` (which should contain the test triples themselves).
// REQUIRES: every id in `test` is within the model's tables.
RankingReport EvaluateRanking(const Model& model, const std::vector<Triple>& test,
                              const KnownTriples& known, const RankingOptions& options = {});

// The report as JSON text: {"overall": {"mrr","hits1","hits3","hits10",
// "mean_rank","count"}, "head": {...}, "tail": {...}, "relation": {...},
// "per_relation": {"<name>": {...}}, "triples": n, "skipped": skipped,
// "ties": "mean of optimistic and pessimistic rank"}.
// relation_names: size >= per_relation.size().
std::string RankingReportJson(const RankingReport& report,
                              const std::vector<std::string>& relation_names, size_t skipped);
// A human-readable table of the same figures.
std::string RankingReportText(const RankingReport& report,
                              const std::vector<std::string>& relation_names, size_t skipped);

// ---- Calibration (src/eval/eval_calibration.cc) ----
//
// A completion query's answers carry softmax(score / T) over every entity
// (Calibration::temperature; relation queries their own temperature), and
// the score op sigmoid(a score + b) (Platt scaling). Both are fitted on
// held-out triples, never on what the model was trained on:
//   - T minimises the log loss of the top-1 answer's probability against
//     whether that answer is the held-out one, over the head and tail
//     queries of the held-out triples asked as filtered questions: every
//     other known answer (of `known`) removed from the candidates, the
//     softmax over those left. That is the question an `exclude_known`
//     query asks, and the one the filtered ECE below measures. A
//     one-dimensional search over log T on a grid, then refined. Relation
//     queries the same with their own temperature;
//   - a and b are the logistic regression of the held-out triples (label 1)
//     and as many corruptions of them (head or tail replaced by a uniformly
//     drawn entity, the corruption not in `known`; label 0), by Newton's
//     method. So the score op's probability is that of a triple drawn half
//     from true triples and half from random corruptions of them.

struct CalibrationFitOptions {
  // Held-out triples used at most (a uniform sample beyond). Default: 2000.
  size_t max_triples = 2000;
  // Seeds the sample and the corruptions. Default: 1.
  uint64_t seed = 1;
};

// Held-out evidence for a calibration, gathered query by query and fitted
// at once: the online trainer feeds it each fresh observation before
// training on it (prequential: the model has not seen it yet), offline
// training its validation triples. Keeps the most recent `capacity`
// queries of each kind. Not thread-safe.
class CalibrationSamples {
 public:
  explicit CalibrationSamples(size_t capacity = 4096) : capacity_(capacity) {}
  // One entity (or relation) query: every candidate's score (reordered in
  // place; the candidates of the filtered question, other known answers
  // removed), the top-1 candidate's score, and whether it is the held-out
  // answer. scores: size >= 1.
  void AddEntityQuery(std::vector<float>* scores, float top, bool correct);
  void AddRelationQuery(std::vector<float>* scores, float top, bool correct);
  // The score op's evidence: a held-out triple's score (true = 1) or a
  // corruption's (0).
  void AddTriple(float score, bool holds);
  size_t entity_queries() const { return entity_.size(); }
  // The fit (see above); unfitted parts keep the defaults of `start`.
  Calibration Fit(const Calibration& start = {}) const;

  struct Query {
    float top = 0;
    bool correct = false;
    std::vector<float> best;         // the highest scores, exactly
    std::vector<float> rest_centre;  // the others as a histogram: bin centres
    std::vector<float> rest_count;   // and counts
  };

 private:
  void Push(std::vector<Query>* ring, size_t* next, Query q);
  size_t capacity_;
  std::vector<Query> entity_, relation_;
  size_t entity_next_ = 0, relation_next_ = 0;
  std::vector<float> triple_scores_;
  std::vector<int> triple_labels_;
  size_t triple_next_ = 0;
};

// Fits the calibration of `model` on `held_out` (ids within the model),
// with `known` the triples known to be true (held-out ones included).
// An empty `held_out` gives the unfitted Calibration{}.
Calibration FitCalibration(const Model& model, const std::vector<Triple>& held_out,
                           const KnownTriples& known, const CalibrationFitOptions& options = {});

// Expected calibration error of the top-1 answer of every head and tail
// query of `test`, in 15 equal-width bins of [0, 1], two ways:
//   - "served": the top-1 over every entity with the probability a query
//     reply gives it; correct when the completed triple is in `known`;
//   - "filtered": the top-1 among the entities left after removing every
//     other known answer (the filtered ranking setting), its probability
//     renormalised over those; correct when it is the test triple's answer.
struct CalibrationBin {
  uint64_t count = 0;
  double mean_probability = 0;  // of the answers in the bin
  double accuracy = 0;          // fraction of them that are true
};
struct CalibrationReport {
  uint64_t queries = 0;
  double ece = 0;           // served
  double filtered_ece = 0;  // filtered
  double mean_probability = 0, accuracy = 0;                    // served, overall
  double filtered_mean_probability = 0, filtered_accuracy = 0;  // filtered, overall
  std::vector<CalibrationBin> bins, filtered_bins;              // 15 each
  // The ECE that exactly calibrated probabilities would show on this many
  // queries, from sampling noise alone: the mean over 2,000 draws (fixed
  // seed) of the ECE of outcomes drawn true with each bin's mean
  // probability, bin counts as measured. A measured ECE near it is within
  // what the test set can resolve.
  double ece_floor = 0, filtered_ece_floor = 0;
};
// Internal if a worker thread failed.
Result<CalibrationReport> EvaluateCalibration(const Model& model, const Calibration& calibration,
                                              const std::vector<Triple>& test,
                                              const KnownTriples& known, uint32_t threads = 1);

}  // namespace robocse
