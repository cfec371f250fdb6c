#include <algorithm>
#include <atomic>
#include <cinttypes>
#include <cmath>
#include <cstdio>
#include <limits>
#include <nlohmann/json.hpp>
#include <stdexcept>

#include "robocse/eval.h"

namespace robocse {

namespace {
const std::vector<uint32_t> kEmpty;

void AddUnique(std::vector<uint32_t>* v, uint32_t x) {
  if (std::find(v->begin(), v->end(), x) == v->end()) v->push_back(x);
}
}  // namespace

// ---- KnownTriples ----

void KnownTriples::Add(const Triple& x) {
  auto& tails = tails_[Key(x.h, x.r)];
  if (std::find(tails.begin(), tails.end(), x.t) != tails.end()) return;
  tails.push_back(x.t);
  AddUnique(&heads_[Key(x.r, x.t)], x.h);
  AddUnique(&relations_[Key(x.h, x.t)], x.r);
  ++size_;
}

bool KnownTriples::Contains(const Triple& x) const {
  const auto& tails = Tails(x.h, x.r);
  return std::find(tails.begin(), tails.end(), x.t) != tails.end();
}

const std::vector<EntityId>& KnownTriples::Tails(EntityId h, RelationId r) const {
  auto it = tails_.find(Key(h, r));
  return it == tails_.end() ? kEmpty : it->second;
}
const std::vector<EntityId>& KnownTriples::Heads(RelationId r, EntityId t) const {
  auto it = heads_.find(Key(r, t));
  return it == heads_.end() ? kEmpty : it->second;
}
const std::vector<RelationId>& KnownTriples::Relations(EntityId h, EntityId t) const {
  auto it = relations_.find(Key(h, t));
  return it == relations_.end() ? kEmpty : it->second;
}

// ---- RankMetrics ----

void RankMetrics::AddRank(double rank) {
  ++count;
  sum_rr += 1.0 / rank;
  sum_rank += rank;
  hits1 += rank <= 1.0;
  hits3 += rank <= 3.0;
  hits10 += rank <= 10.0;
}

void RankMetrics::Merge(const RankMetrics& o) {
  count += o.count;
  sum_rr += o.sum_rr;
  sum_rank += o.sum_rank;
  hits1 += o.hits1;
  hits3 += o.hits3;
  hits10 += o.hits10;
}

double FilteredRank(const float* scores, size_t n, uint32_t answer,
                    const std::vector<uint32_t>& known) {
  const float s = scores[answer];
  // A NaN answer ranks last among the unfiltered candidates.
  if (std::isnan(s)) {
    size_t others = n - 1;
    for (uint32_t k : known) others -= (k != answer);
    return 1.0 + static_cast<double>(others);
  }
  size_t greater = 0, equal = 0;
  for (size_t i = 0; i < n; ++i) {
    greater += scores[i] > s;
    equal += scores[i] == s;
  }
  equal -= 1;  // the answer itself
  for (uint32_t k : known) {
    if (k == answer) continue;
    greater -= scores[k] > s;
    equal -= scores[k] == s;
  }
  return 1.0 + static_cast<double>(greater) + 0.5 * static_cast<double>(equal);
}

namespace {

// FilteredRank among the candidates, whose scores are the only ones not
// NaN: a NaN answer ranks last among the unfiltered candidates.
double CandidateRank(const float* scores, size_t n, uint32_t answer, const std::vector<uint32_t>& known,
                     const std::vector<uint8_t>* candidates, size_t num_candidates) {
  if (candidates == nullptr || !std::isnan(scores[answer])) return FilteredRank(scores, n, answer, known);
  size_t others = num_candidates - 1;
  for (uint32_t k : known) others -= (k != answer && (*candidates)[k]);
  return 1.0 + static_cast<double>(others);
}

}  // namespace

RankingReport EvaluateRanking(const Model& model, const std::vector<Triple>& test,
                              const KnownTriples& known, const RankingOptions& options) {
  const size_t num_candidates =
      options.candidates == nullptr
          ? model.num_entities()
          : static_cast<size_t>(std::count_if(options.candidates->begin(), options.candidates->end(),
                                              [](uint8_t c) { return c != 0; }));
  const size_t n = options.max_triples ? std::min(options.max_triples, test.size()) : test.size();
  const uint32_t threads = std::max<uint32_t>(1, std::min<uint32_t>(options.threads,
                                                                    static_cast<uint32_t>(n ? n : 1)));
  std::vector<RankingReport> parts(threads);
  auto work = [&](uint32_t w) {
    RankingReport& rep = parts[w];
    rep.per_relation.resize(model.num_relations());
    std::vector<float> ent(model.num_entities()), rel(model.num_relations());
    // A non-candidate scores NaN, which FilteredRank never counts as
    // greater than or equal to the answer's score.
    auto mask = [&] {
      if (options.candidates == nullptr) return;
      const std::vector<uint8_t>& c = *options.candidates;
      for (size_t e = 0; e < ent.size(); ++e) {
        if (!c[e]) ent[e] = std::numeric_limits<float>::quiet_NaN();
      }
    };
    for (size_t i = w; i < n; i += threads) {
      const Triple& x = test[i];
      if (options.tails) {
        model.ScoreTails(x.h, x.r, ent.data());
        mask();
        double rank = CandidateRank(ent.data(), ent.size(), x.t, known.Tails(x.h, x.r), options.candidates,
                                    num_candidates);
        rep.tail.AddRank(rank);
        rep.overall.AddRank(rank);
        rep.per_relation[x.r].AddRank(rank);
      }
      if (options.heads) {
        model.ScoreHeads(x.r, x.t, ent.data());
        mask();
        double rank = CandidateRank(ent.data(), ent.size(), x.h, known.Heads(x.r, x.t), options.candidates,
                                    num_candidates);
        rep.head.AddRank(rank);
        rep.overall.AddRank(rank);
        rep.per_relation[x.r].AddRank(rank);
      }
      if (options.relations) {
        model.ScoreRelations(x.h, x.t, rel.data());
        rep.relation.AddRank(FilteredRank(rel.data(), rel.size(), x.r, known.Relations(x.h, x.t)));
      }
      ++rep.triples;
    }
  };
  // A worker's failure (out of memory) reaches the caller as an exception,
  // with the worker's message, as it would with one thread.
  if (Status s = RunWorkers(threads, work, "ranking evaluation"); !s.ok()) throw std::runtime_error(s.message());
  RankingReport out = std::move(parts[0]);
  for (uint32_t w = 1; w < threads; ++w) {
    const RankingReport& p = parts[w];
    out.overall.Merge(p.overall);
    out.head.Merge(p.head);
    out.tail.Merge(p.tail);
    out.relation.Merge(p.relation);
    for (size_t r = 0; r < out.per_relation.size(); ++r) out.per_relation[r].Merge(p.per_relation[r]);
    out.triples += p.triples;
  }
  if (out.per_relation.empty()) out.per_relation.resize(model.num_relations());
  out.entities = num_candidates;
  return out;
}

RankMetrics OverallWithSkipped(const RankingReport& report, size_t skipped) {
  RankMetrics m = report.overall;
  const double last = static_cast<double>(std::max<size_t>(report.entities, 1));
  for (size_t i = 0; i < 2 * skipped; ++i) m.AddRank(last);
  return m;
}

namespace {

nlohmann::json MetricsJson(const RankMetrics& m) {
  return {{"mrr", m.mrr()},         {"hits1", m.hits_at1()},   {"hits3", m.hits_at3()},
          {"hits10", m.hits_at10()}, {"mean_rank", m.mean_rank()}, {"count", m.count}};
}

std::string RelationName(const std::vector<std::string>& names, size_t r) {
  return r < names.size() ? names[r] : std::to_string(r);
}

}  // namespace

std::string RankingReportJson(const RankingReport& report,
                              const std::vector<std::string>& relation_names, size_t skipped) {
  nlohmann::json j;
  j["overall"] = MetricsJson(report.overall);
  j["head"] = MetricsJson(report.head);
  j["tail"] = MetricsJson(report.tail);
  j["relation"] = MetricsJson(report.relation);
  nlohmann::json per = nlohmann::json::object();
  for (size_t r = 0; r < report.per_relation.size(); ++r) {
    if (report.per_relation[r].count == 0) continue;
    per[RelationName(relation_names, r)] = MetricsJson(report.per_relation[r]);
  }
  j["per_relation"] = std::move(per);
  j["triples"] = report.triples;
  j["skipped"] = skipped;
  // Skipped triples' queries as misses ranked last (see OverallWithSkipped).
  j["overall_all"] = MetricsJson(OverallWithSkipped(report, skipped));
  j["filtered"] = true;
  j["ties"] = "mean of optimistic and pessimistic rank";
  return j.dump();
}

std::string RankingReportText(const RankingReport& report,
                              const std::vector<std::string>& relation_names, size_t skipped) {
  std::string out;
  char line[512];
  std::snprintf(line, sizeof(line),
                "filtered ranking of %zu test triples (%zu skipped for unknown names); ties = mean "
                "of optimistic and pessimistic rank\n",
                report.triples, skipped);
  out += line;
  std::snprintf(line, sizeof(line), "%-28s %8s %8s %8s %8s %10s %8s\n", "", "MRR", "Hits@1",
                "Hits@3", "Hits@10", "MR", "queries");
  out += line;
  auto row = [&](const std::string& name, const RankMetrics& m) {
    std::snprintf(line, sizeof(line), "%-28.28s %8.4f %8.4f %8.4f %8.4f %10.2f %8" PRIu64 "\n",
                  name.c_str(), m.mrr(), m.hits_at1(), m.hits_at3(), m.hits_at10(), m.mean_rank(),
                  m.count);
    out += line;
  };
  row("overall (head+tail)", report.overall);
  if (skipped > 0) row("all (skipped = last rank)", OverallWithSkipped(report, skipped));
  row("head", report.head);
  row("tail", report.tail);
  row("relation", report.relation);
  for (size_t r = 0; r < report.per_relation.size(); ++r) {
    if (report.per_relation[r].count == 0) continue;
    row("  " + RelationName(relation_names, r), report.per_relation[r]);
  }
  return out;
}

}  // namespace robocse
