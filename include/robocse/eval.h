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

}  // namespace robocse
