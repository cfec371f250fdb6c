// Calibration of a model's probabilities: fitting on held-out triples and
// the expected calibration error of the top-1 answer (robocse/eval.h).
#include <algorithm>
#include <cmath>
#include <exception>
#include <limits>
#include <mutex>
#include <random>
#include <thread>
#include <tuple>
#include <utility>
#include <vector>

#include "robocse/eval.h"

namespace robocse {

namespace {

constexpr int kBins = 15;

using Query = CalibrationSamples::Query;

constexpr size_t kExact = 256;
constexpr size_t kRestBins = 64;

Query Summarize(std::vector<float>& scores, float top, bool correct) {
  Query q;
  q.top = top;
  q.correct = correct;
  const size_t n = scores.size();
  const size_t m = std::min(n, kExact);
  std::nth_element(scores.begin(), scores.begin() + static_cast<std::ptrdiff_t>(m - 1), scores.end(),
                   std::greater<float>());
  q.best.assign(scores.begin(), scores.begin() + static_cast<std::ptrdiff_t>(m));
  if (n > m) {
    float lo = scores[m], hi = scores[m];
    for (size_t i = m; i < n; ++i) {
      lo = std::min(lo, scores[i]);
      hi = std::max(hi, scores[i]);
    }
    const float width = (hi - lo) / kRestBins;
    q.rest_centre.resize(kRestBins);
    q.rest_count.assign(kRestBins, 0.0f);
    for (size_t b = 0; b < kRestBins; ++b) q.rest_centre[b] = lo + (static_cast<float>(b) + 0.5f) * width;
    for (size_t i = m; i < n; ++i) {
      size_t b = width > 0 ? static_cast<size_t>((scores[i] - lo) / width) : 0;
      q.rest_count[std::min(b, kRestBins - 1)] += 1.0f;
    }
  }
  return q;
}

// log P(top-1) at temperature t.
double LogTopProbability(const Query& q, double t) {
  const double mx = q.top / t;
  double sum = 0;
  for (float s : q.best) sum += std::exp(s / t - mx);
  for (size_t b = 0; b < q.rest_centre.size(); ++b) {
    if (q.rest_count[b] > 0) sum += q.rest_count[b] * std::exp(q.rest_centre[b] / t - mx);
  }
  return -std::log(sum);
}

double LogLoss(const std::vector<Query>& qs, double t) {
  double loss = 0;
  for (const auto& q : qs) {
    const double lp = LogTopProbability(q, t);
    const double p = std::exp(lp);
    loss -= q.correct ? lp : std::log(std::max(1e-12, 1.0 - p));
  }
  return loss;
}

// The temperature minimising LogLoss: a grid over log2 t in [-10, 6], then a
// golden-section search in the best cell.
float FitTemperature(const std::vector<Query>& qs, float fallback) {
  if (qs.empty()) return fallback;
  double best = 0, best_loss = std::numeric_limits<double>::infinity();
  for (double e = -10; e <= 6.0001; e += 0.25) {
    const double loss = LogLoss(qs, std::exp2(e));
    if (loss < best_loss) {
      best_loss = loss;
      best = e;
    }
  }
  double a = best - 0.25, b = best + 0.25;
  const double g = (std::sqrt(5.0) - 1) / 2;
  double c = b - g * (b - a), d = a + g * (b - a);
  double fc = LogLoss(qs, std::exp2(c)), fd = LogLoss(qs, std::exp2(d));
  for (int i = 0; i < 24; ++i) {
    if (fc < fd) {
      b = d;
      d = c;
      fd = fc;
      c = b - g * (b - a);
      fc = LogLoss(qs, std::exp2(c));
    } else {
      a = c;
      c = d;
      fc = fd;
      d = a + g * (b - a);
      fd = LogLoss(qs, std::exp2(d));
    }
  }
  return static_cast<float>(std::exp2((a + b) / 2));
}

// Logistic regression p = sigmoid(a s + b) by Newton's method (a tiny ridge
// keeps it defined when the classes separate).
void FitPlatt(const std::vector<float>& scores, const std::vector<int>& labels, float* a_out,
              float* b_out) {
  double a = 1, b = 0;
  const double ridge = 1e-6 * static_cast<double>(scores.size());
  for (int iter = 0; iter < 50; ++iter) {
    double ga = ridge * a, gb = 0, haa = ridge, hab = 0, hbb = 1e-9;
    for (size_t i = 0; i < scores.size(); ++i) {
      const double s = scores[i];
      const double p = 1.0 / (1.0 + std::exp(-(a * s + b)));
      const double r = p - labels[i];
      const double w = std::max(p * (1 - p), 1e-12);
      ga += r * s;
      gb += r;
      haa += w * s * s;
      hab += w * s;
      hbb += w;
    }
    const double det = haa * hbb - hab * hab;
    if (!(std::fabs(det) > 0)) break;
    const double da = (hbb * ga - hab * gb) / det, db = (haa * gb - hab * ga) / det;
    a -= da;
    b -= db;
    if (std::fabs(da) + std::fabs(db) < 1e-9) break;
  }
  if (std::isfinite(a) && std::isfinite(b)) {
    *a_out = static_cast<float>(a);
    *b_out = static_cast<float>(b);
  }
}

uint32_t ArgMax(const float* s, size_t n) {
  uint32_t best = 0;
  for (size_t i = 1; i < n; ++i) {
    if (s[i] > s[best]) best = static_cast<uint32_t>(i);
  }
  return best;
}

// The filtered question of a held-out triple's query: every other known
// answer removed from `scores` (which shrinks), the held-out `answer` kept.
// Returns the top-1 score of what is left (the answer stays, so something
// is) and whether the top-1 is the answer.
template <typename Id>
std::pair<float, bool> FilterOthers(std::vector<float>* scores, uint32_t answer, const std::vector<Id>& others) {
  const float gone = -std::numeric_limits<float>::infinity();
  for (Id e : others) {
    if (e != answer && e < scores->size()) (*scores)[e] = gone;
  }
  const uint32_t top = ArgMax(scores->data(), scores->size());
  const std::pair<float, bool> out{(*scores)[top], top == answer};
  std::erase(*scores, gone);
  return out;
}

// CalibrationReport::ece_floor of `bins` (n queries in all).
double EceFloor(const std::vector<CalibrationBin>& bins, double n) {
  constexpr int kDraws = 2000;
  if (n <= 0) return 0;
  std::mt19937_64 rng(1);
  double sum = 0;
  for (int d = 0; d < kDraws; ++d) {
    double ece = 0;
    for (const CalibrationBin& b : bins) {
      if (b.count == 0) continue;
      std::binomial_distribution<uint64_t> draw(b.count, std::clamp(b.mean_probability, 0.0, 1.0));
      const double c = static_cast<double>(b.count);
      ece += c / n * std::fabs(static_cast<double>(draw(rng)) / c - b.mean_probability);
    }
    sum += ece;
  }
  return sum / kDraws;
}

}  // namespace

void CalibrationSamples::Push(std::vector<Query>* ring, size_t* next, Query q) {
  if (capacity_ == 0) return;
  if (ring->size() < capacity_) {
    ring->push_back(std::move(q));
  } else {
    (*ring)[*next] = std::move(q);
    *next = (*next + 1) % capacity_;
  }
}

void CalibrationSamples::AddEntityQuery(std::vector<float>* scores, float top, bool correct) {
  Push(&entity_, &entity_next_, Summarize(*scores, top, correct));
}

void CalibrationSamples::AddRelationQuery(std::vector<float>* scores, float top, bool correct) {
  Push(&relation_, &relation_next_, Summarize(*scores, top, correct));
}

void CalibrationSamples::AddTriple(float score, bool holds) {
  if (capacity_ == 0) return;
  if (triple_scores_.size() < 2 * capacity_) {
    triple_scores_.push_back(score);
    triple_labels_.push_back(holds ? 1 : 0);
  } else {
    triple_scores_[triple_next_] = score;
    triple_labels_[triple_next_] = holds ? 1 : 0;
    triple_next_ = (triple_next_ + 1) % (2 * capacity_);
  }
}

Calibration CalibrationSamples::Fit(const Calibration& start) const {
  Calibration c = start;
  if (entity_.empty()) return c;
  c.temperature = FitTemperature(entity_, start.temperature);
  c.relation_temperature = FitTemperature(relation_, start.relation_temperature);
  bool both = false;
  for (size_t i = 1; i < triple_labels_.size() && !both; ++i) both = triple_labels_[i] != triple_labels_[0];
  if (both) FitPlatt(triple_scores_, triple_labels_, &c.score_scale, &c.score_bias);
  c.fitted_queries = entity_.size();
  return c;
}

Calibration FitCalibration(const Model& model, const std::vector<Triple>& held_out,
                           const KnownTriples& known, const CalibrationFitOptions& options) {
  const size_t ne = model.num_entities(), nr = model.num_relations();
  if (held_out.empty() || ne == 0 || nr == 0) return Calibration{};
  Rng rng(options.seed);
  std::vector<Triple> sample = held_out;
  if (sample.size() > options.max_triples) {
    for (size_t i = 0; i < options.max_triples; ++i) {
      std::swap(sample[i], sample[i + rng.Uniform(static_cast<uint32_t>(sample.size() - i))]);
    }
    sample.resize(options.max_triples);
  }
  CalibrationSamples samples(2 * sample.size());
  std::vector<float> ent, rel;
  for (const Triple& x : sample) {
    // Each query asks the filtered question: which of the candidates not
    // already known is the held-out answer.
    ent.resize(ne);
    model.ScoreTails(x.h, x.r, ent.data());
    auto [top, correct] = FilterOthers(&ent, x.t, known.Tails(x.h, x.r));
    samples.AddEntityQuery(&ent, top, correct);
    ent.resize(ne);
    model.ScoreHeads(x.r, x.t, ent.data());
    std::tie(top, correct) = FilterOthers(&ent, x.h, known.Heads(x.r, x.t));
    samples.AddEntityQuery(&ent, top, correct);
    rel.resize(nr);
    model.ScoreRelations(x.h, x.t, rel.data());
    std::tie(top, correct) = FilterOthers(&rel, x.r, known.Relations(x.h, x.t));
    samples.AddRelationQuery(&rel, top, correct);
    samples.AddTriple(model.Score(x), true);
    Triple neg = x;
    for (int attempt = 0; attempt < 10; ++attempt) {
      neg = x;
      (rng.Next() & 1 ? neg.h : neg.t) = rng.Uniform(static_cast<uint32_t>(ne));
      if (!known.Contains(neg)) break;
    }
    if (!known.Contains(neg)) samples.AddTriple(model.Score(neg), false);
  }
  return samples.Fit();
}

Result<CalibrationReport> EvaluateCalibration(const Model& model, const Calibration& calibration,
                                      const std::vector<Triple>& test, const KnownTriples& known,
                                      uint32_t threads) {
  struct Tally {
    double count[kBins] = {}, prob[kBins] = {}, hits[kBins] = {};
    double fcount[kBins] = {}, fprob[kBins] = {}, fhits[kBins] = {};
  };
  const size_t ne = model.num_entities();
  const float t = calibration.temperature;
  threads = std::max<uint32_t>(1, threads);
  std::vector<Tally> tallies(threads);
  auto bin = [](double p) { return std::min(kBins - 1, static_cast<int>(p * kBins)); };
  const Status run = RunWorkers(threads, [&](uint32_t w) {
      Tally& tally = tallies[w];
      std::vector<float> s(ne);
      const size_t begin = test.size() * w / threads, end = test.size() * (w + 1) / threads;
      for (size_t i = begin; i < end; ++i) {
        const Triple& x = test[i];
        for (int side = 0; side < 2; ++side) {
          const bool tail = side == 0;
          if (tail) {
            model.ScoreTails(x.h, x.r, s.data());
          } else {
            model.ScoreHeads(x.r, x.t, s.data());
          }
          // Served: the top-1 over every entity, as a query reply gives it.
          const uint32_t top = ArgMax(s.data(), ne);
          const double lse = LogSumExp(s.data(), ne, t);
          const double p = SoftmaxProbability(s[top], t, lse);
          const Triple completed = tail ? Triple{x.h, x.r, top} : Triple{top, x.r, x.t};
          const int b = bin(p);
          tally.count[b] += 1;
          tally.prob[b] += p;
          tally.hits[b] += known.Contains(completed) ? 1 : 0;
          // Filtered: the other known answers removed.
          const uint32_t answer = tail ? x.t : x.h;
          const auto& others = tail ? known.Tails(x.h, x.r) : known.Heads(x.r, x.t);
          for (EntityId e : others) {
            if (e != answer && e < ne) s[e] = -std::numeric_limits<float>::infinity();
          }
          const uint32_t ftop = ArgMax(s.data(), ne);
          const double flse = LogSumExp(s.data(), ne, t);
          const double fp = SoftmaxProbability(s[ftop], t, flse);
          const int fb = bin(fp);
          tally.fcount[fb] += 1;
          tally.fprob[fb] += fp;
          tally.fhits[fb] += ftop == answer ? 1 : 0;
        }
      }
  }, "calibration");
  if (!run.ok()) return run;
  Tally all;
  for (const Tally& x : tallies) {
    for (int b = 0; b < kBins; ++b) {
      all.count[b] += x.count[b];
      all.prob[b] += x.prob[b];
      all.hits[b] += x.hits[b];
      all.fcount[b] += x.fcount[b];
      all.fprob[b] += x.fprob[b];
      all.fhits[b] += x.fhits[b];
    }
  }
  CalibrationReport r;
  double n = 0;
  for (int b = 0; b < kBins; ++b) n += all.count[b];
  r.queries = static_cast<uint64_t>(n);
  if (n == 0) return r;
  auto fill = [&](const double* count, const double* prob, const double* hits,
                  std::vector<CalibrationBin>* bins, double* ece, double* mean_p, double* acc) {
    double sp = 0, sh = 0;
    for (int b = 0; b < kBins; ++b) {
      CalibrationBin cb;
      cb.count = static_cast<uint64_t>(count[b]);
      if (count[b] > 0) {
        cb.mean_probability = prob[b] / count[b];
        cb.accuracy = hits[b] / count[b];
        *ece += count[b] / n * std::fabs(cb.accuracy - cb.mean_probability);
      }
      sp += prob[b];
      sh += hits[b];
      bins->push_back(cb);
    }
    *mean_p = sp / n;
    *acc = sh / n;
  };
  fill(all.count, all.prob, all.hits, &r.bins, &r.ece, &r.mean_probability, &r.accuracy);
  fill(all.fcount, all.fprob, all.fhits, &r.filtered_bins, &r.filtered_ece,
       &r.filtered_mean_probability, &r.filtered_accuracy);
  r.ece_floor = EceFloor(r.bins, n);
  r.filtered_ece_floor = EceFloor(r.filtered_bins, n);
  return r;
}

}  // namespace robocse
