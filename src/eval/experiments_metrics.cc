// The starred metrics, counts, answer types and statistics of the paper's
// experiments (robocse/experiments.h).
#include <algorithm>
#include <cassert>
#include <cmath>
#include <numeric>

#include "robocse/experiments.h"

namespace robocse {

std::string_view QuerySideName(QuerySide side) {
  switch (side) {
    case QuerySide::kHead: return "(?,r,t)";
    case QuerySide::kRelation: return "(h,?,t)";
    case QuerySide::kTail: return "(h,r,?)";
  }
  return "?";
}

std::string_view QuerySideKey(QuerySide side) {
  switch (side) {
    case QuerySide::kHead: return "head";
    case QuerySide::kRelation: return "relation";
    case QuerySide::kTail: return "tail";
  }
  return "?";
}

// ---- TripleCounts ----

void TripleCounts::Add(const Triple& x, uint64_t n) {
  assert(n > 0);
  uint64_t& c = counts_[x];
  c += n;
  max_ = std::max(max_, c);
  tail_marginal_[Key(x.r, x.t)] += n;
  head_marginal_[Key(x.h, x.r)] += n;
  relation_marginal_[x.r] += n;
  total_ += n;
}

uint64_t TripleCounts::Count(const Triple& x) const {
  auto it = counts_.find(x);
  return it == counts_.end() ? 0 : it->second;
}

uint64_t TripleCounts::TailMarginal(RelationId r, EntityId t) const {
  auto it = tail_marginal_.find(Key(r, t));
  return it == tail_marginal_.end() ? 0 : it->second;
}

uint64_t TripleCounts::HeadMarginal(EntityId h, RelationId r) const {
  auto it = head_marginal_.find(Key(h, r));
  return it == head_marginal_.end() ? 0 : it->second;
}

uint64_t TripleCounts::RelationMarginal(RelationId r) const {
  auto it = relation_marginal_.find(r);
  return it == relation_marginal_.end() ? 0 : it->second;
}

std::vector<Triple> TripleCounts::Distinct() const {
  std::vector<Triple> out;
  out.reserve(counts_.size());
  for (const auto& [x, c] : counts_) out.push_back(x);
  std::sort(out.begin(), out.end());
  return out;
}

std::vector<Triple> TripleCounts::Observations() const {
  std::vector<Triple> out;
  out.reserve(total_);
  for (const Triple& x : Distinct()) out.insert(out.end(), Count(x), x);
  return out;
}

// ---- AnswerTypes ----

AnswerTypes::AnswerTypes(const std::vector<Triple>& distinct, size_t num_entities,
                         size_t num_relations)
    : range_(num_relations), domain_(num_relations) {
  (void)num_entities;
  for (const Triple& x : distinct) {
    range_[x.r].push_back(x.t);
    domain_[x.r].push_back(x.h);
  }
  for (auto* v : {&range_, &domain_}) {
    for (auto& ids : *v) {
      std::sort(ids.begin(), ids.end());
      ids.erase(std::unique(ids.begin(), ids.end()), ids.end());
    }
  }
}

std::vector<RelationId> AnswerTypes::RelationsFor(EntityId h, EntityId t) const {
  std::vector<RelationId> out;
  for (RelationId r = 0; r < range_.size(); ++r) {
    if (std::binary_search(domain_[r].begin(), domain_[r].end(), h) &&
        std::binary_search(range_[r].begin(), range_[r].end(), t)) {
      out.push_back(r);
    }
  }
  return out;
}

// ---- Ranks ----

double CompetitionRank(const double* keys, size_t n, uint32_t answer) {
  assert(answer < n);
  const double k = keys[answer];
  size_t greater = 0;
  for (size_t i = 0; i < n; ++i) greater += keys[i] > k;
  return 1.0 + static_cast<double>(greater);
}

double MeanTieRank(const float* scores, size_t n, uint32_t answer) {
  assert(answer < n);
  const float s = scores[answer];
  if (std::isnan(s)) return static_cast<double>(n);
  size_t greater = 0, equal = 0;
  for (size_t i = 0; i < n; ++i) {
    greater += scores[i] > s;
    equal += scores[i] == s;
  }
  return 1.0 + static_cast<double>(greater) + 0.5 * static_cast<double>(equal - 1);
}

StarExpectation ExpectedStarUniform(double g, size_t t) {
  assert(t >= 1);
  StarExpectation e;
  for (size_t i = 1; i <= t; ++i) {
    e.mrr += StarReciprocal(g, static_cast<double>(i));
    e.hits5 += StarHit(g, static_cast<double>(i));
  }
  e.mrr /= static_cast<double>(t);
  e.hits5 /= static_cast<double>(t);
  return e;
}

void StarValues::Append(const StarValues& o) {
  for (size_t m = 0; m < kNumMethods; ++m) {
    mrr[m].insert(mrr[m].end(), o.mrr[m].begin(), o.mrr[m].end());
    hits5[m].insert(hits5[m].end(), o.hits5[m].begin(), o.hits5[m].end());
  }
  g.insert(g.end(), o.g.begin(), o.g.end());
}

// ---- Statistics ----

Summary Summarize(const std::vector<double>& xs) {
  Summary s;
  s.n = xs.size();
  if (xs.empty()) return s;
  s.min = *std::min_element(xs.begin(), xs.end());
  s.max = *std::max_element(xs.begin(), xs.end());
  s.mean = std::accumulate(xs.begin(), xs.end(), 0.0) / static_cast<double>(xs.size());
  if (xs.size() >= 2) {
    double ss = 0;
    for (double x : xs) ss += (x - s.mean) * (x - s.mean);
    s.std = std::sqrt(ss / static_cast<double>(xs.size() - 1));
  }
  return s;
}

MannWhitney MannWhitneyU(const std::vector<double>& a, const std::vector<double>& b) {
  MannWhitney out;
  out.n1 = a.size();
  out.n2 = b.size();
  if (a.empty() || b.empty()) return out;
  const size_t n = a.size() + b.size();
  std::vector<std::pair<double, bool>> all;  // value, from a
  all.reserve(n);
  for (double x : a) all.emplace_back(x, true);
  for (double x : b) all.emplace_back(x, false);
  std::sort(all.begin(), all.end(),
            [](const auto& x, const auto& y) { return x.first < y.first; });
  double rank_sum_a = 0, tie_term = 0;
  for (size_t i = 0; i < n;) {
    size_t j = i;
    while (j < n && all[j].first == all[i].first) ++j;
    const double mid = 0.5 * static_cast<double>(i + 1 + j);  // mean of ranks i+1..j
    for (size_t k = i; k < j; ++k) {
      if (all[k].second) rank_sum_a += mid;
    }
    const double t = static_cast<double>(j - i);
    tie_term += t * t * t - t;
    i = j;
  }
  const double n1 = static_cast<double>(a.size()), n2 = static_cast<double>(b.size());
  const double nn = static_cast<double>(n);
  out.u = rank_sum_a - n1 * (n1 + 1) / 2;
  if (tie_term == 0 && a.size() <= 20 && b.size() <= 20) {
    // Exact: ways[i][j][u] = arrangements of i a's and j b's with U = u,
    // by the recurrence on whether the largest value is an a or a b.
    const size_t na = a.size(), nb = b.size(), umax = na * nb;
    std::vector<std::vector<std::vector<double>>> ways(
        na + 1, std::vector<std::vector<double>>(nb + 1, std::vector<double>(umax + 1, 0.0)));
    for (size_t i = 0; i <= na; ++i) {
      for (size_t j = 0; j <= nb; ++j) {
        if (i == 0 || j == 0) {
          ways[i][j][0] = 1;
          continue;
        }
        for (size_t u = 0; u <= i * j; ++u) {
          double w = ways[i][j - 1][u];
          if (u >= j) w += ways[i - 1][j][u - j];
          ways[i][j][u] = w;
        }
      }
    }
    double total = 0, le = 0, ge = 0;
    const size_t uobs = static_cast<size_t>(std::llround(out.u));
    for (size_t u = 0; u <= umax; ++u) {
      const double w = ways[na][nb][u];
      total += w;
      if (u <= uobs) le += w;
      if (u >= uobs) ge += w;
    }
    out.exact = true;
    out.p = std::min(1.0, 2 * std::min(le, ge) / total);
    const double mu0 = n1 * n2 / 2, var0 = n1 * n2 * (nn + 1) / 12;
    out.z = (out.u - mu0) / std::sqrt(var0);
    return out;
  }
  const double mu = n1 * n2 / 2;
  const double var = n1 * n2 / 12.0 * ((nn + 1) - tie_term / (nn * (nn - 1)));
  if (!(var > 0)) return out;
  const double d = out.u - mu;
  const double corrected = std::max(0.0, std::abs(d) - 0.5);
  out.z = std::copysign(corrected / std::sqrt(var), d);
  out.p = std::erfc(std::abs(out.z) / std::sqrt(2.0));
  return out;
}

}  // namespace robocse
