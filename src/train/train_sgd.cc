// The SGD core: one step of negative-sampling or 1-vs-all training.
#include <algorithm>
#include <cmath>
#include <limits>

#include <Eigen/Core>

#include "robocse/train.h"

namespace robocse {

namespace {

// log sigma(x) and sigma(x) on [-kMaxX, kMaxX], linearly interpolated; the
// hot loop computes one of each per triple.
constexpr int kTableSize = 4096;
constexpr float kMaxX = 16.0f;

struct SigmoidTables {
  float sigmoid[kTableSize + 2];
  float log_sigmoid[kTableSize + 2];
  SigmoidTables() {
    for (int i = 0; i <= kTableSize + 1; ++i) {
      double x = -kMaxX + 2.0 * kMaxX * i / kTableSize;
      sigmoid[i] = static_cast<float>(1.0 / (1.0 + std::exp(-x)));
      // log sigma(x) = -log(1 + e^-x), computed stably.
      log_sigmoid[i] = static_cast<float>(x < 0 ? x - std::log1p(std::exp(x)) : -std::log1p(std::exp(-x)));
    }
  }
};

const SigmoidTables& Tables() {
  static const SigmoidTables tables;
  return tables;
}

inline float Lookup(const float* table, float x) {
  float pos = (x + kMaxX) * (kTableSize / (2.0f * kMaxX));
  int i = static_cast<int>(pos);
  float frac = pos - static_cast<float>(i);
  return table[i] + frac * (table[i + 1] - table[i]);
}

inline float Sigmoid(const SigmoidTables& t, float x) {
  if (!(x > -kMaxX)) return 0.0f;  // NaN lands here too
  if (x >= kMaxX) return 1.0f;
  return Lookup(t.sigmoid, x);
}

inline float LogSigmoid(const SigmoidTables& t, float x) {
  if (!(x > -kMaxX)) return x;  // log sigma(x) ~ x there (and NaN stays NaN)
  if (x >= kMaxX) return 0.0f;
  return Lookup(t.log_sigmoid, x);
}

}  // namespace

std::string_view TrainModeName(TrainMode mode) {
  return mode == TrainMode::kOneVsAll ? "1vsall" : "negative";
}

Result<TrainMode> ParseTrainMode(std::string_view name) {
  if (name == "negative" || name == "negative_sampling" || name == "ns") {
    return TrainMode::kNegativeSampling;
  }
  if (name == "1vsall" || name == "1-vs-all" || name == "onevsall") return TrainMode::kOneVsAll;
  return Status::InvalidArgument("unknown training mode '" + std::string(name) +
                                 "' (expected negative or 1vsall)");
}

namespace {
// Ids are < 2^32 - 1 (Model::Create), so this triple never occurs.
constexpr Triple kEmptySlot{UINT32_MAX, UINT32_MAX, UINT32_MAX};
}  // namespace

void TripleSetFilter::Add(const Triple& x) {
  if (2 * (count_ + 1) > slots_.size()) Grow();
  const size_t mask = slots_.size() - 1;
  for (size_t i = TripleHash{}(x) & mask;; i = (i + 1) & mask) {
    if (slots_[i] == x) return;
    if (slots_[i] == kEmptySlot) {
      slots_[i] = x;
      ++count_;
      return;
    }
  }
}

bool TripleSetFilter::IsKnown(const Triple& x) const {
  if (slots_.empty()) return false;
  const size_t mask = slots_.size() - 1;
  for (size_t i = TripleHash{}(x) & mask;; i = (i + 1) & mask) {
    if (slots_[i] == x) return true;
    if (slots_[i] == kEmptySlot) return false;
  }
}

void TripleSetFilter::Grow() {
  std::vector<Triple> old = std::move(slots_);
  slots_.assign(old.empty() ? 16 : 2 * old.size(), kEmptySlot);
  count_ = 0;
  for (const Triple& x : old) {
    if (!(x == kEmptySlot)) Add(x);
  }
}

void AdaGradState::Resize(const Model& model) {
  dim_ = model.dim();
  entities_.resize(model.num_entities() * dim_, 0.0f);
  relations_.resize(model.num_relations() * dim_, 0.0f);
  if (model.reciprocal()) inverse_relations_.resize(model.num_relations() * dim_, 0.0f);
}

void SgdWorker::EnsureScratch(const Model& model, size_t batch) {
  const uint32_t d = model.dim();
  if (dim_ != d) {
    dim_ = d;
    dh_.assign(d, 0.0f);
    dr_.assign(d, 0.0f);
    dt_.assign(d, 0.0f);
  }
  if (batch > 0) {
    const size_t q = 2 * batch;
    if (queries_.size() < q * d) queries_.resize(q * d);
    if (dqueries_.size() < q * d) dqueries_.resize(q * d);
    if (scores_.size() < q * model.num_entities()) scores_.resize(q * model.num_entities());
    const size_t dense = (model.num_entities() + 2 * model.num_relations()) * d;
    if (dentities_.size() < dense) dentities_.resize(dense);
  }
}

namespace {
inline void PrefetchRow(const float* row, uint32_t dim) {
  const char* p = reinterpret_cast<const char*>(row);
  for (size_t off = 0; off < size_t{dim} * sizeof(float); off += 64) __builtin_prefetch(p + off, 1);
}
}  // namespace

void SgdWorker::Prefetch(const Triple& x, const Model& m, AdaGradState* g) {
  const uint32_t d = m.dim();
  PrefetchRow(m.entity(x.h), d);
  PrefetchRow(m.entity(x.t), d);
  PrefetchRow(g->entity(x.h), d);
  PrefetchRow(g->entity(x.t), d);
}

double SgdWorker::UpdateTriple(const SgdOptions& o, const Triple& x, float y, bool inverse,
                               Model* m, AdaGradState* g) {
  static const SigmoidTables& tables = Tables();
  const uint32_t d = m->dim(), rd = m->real_dims();
  // Hogwild: these rows may be written by other workers at the same time.
  // The inverse direction scores f(t, r^-1, h): the same math with the
  // entities swapped and the inverse relation's row.
  const EntityId head = inverse ? x.t : x.h, tail = inverse ? x.h : x.t;
  float* h = m->entity(head);
  float* r = inverse ? m->inverse_relation(x.r) : m->relation(x.r);
  float* gr = inverse ? g->inverse_relation(x.r) : g->relation(x.r);
  float* t = m->entity(tail);
  kernels::HeadQuery(r, t, d, rd, dh_.data());      // df/dh
  kernels::TailQuery(h, r, d, rd, dt_.data());      // df/dt
  kernels::RelationQuery(h, t, d, rd, dr_.data());  // df/dr
  const float f = kernels::Dot(h, dh_.data(), d);
  const float z = y * f;
  // d(-log sigma(z))/df = -y sigma(-z).
  const float scale = -y * Sigmoid(tables, -z);
  kernels::AdaGradUpdate(h, g->entity(head), dh_.data(), scale, o.l2, o.learning_rate,
                         o.adagrad_eps, d);
  kernels::AdaGradUpdate(t, g->entity(tail), dt_.data(), scale, o.l2, o.learning_rate,
                         o.adagrad_eps, d);
  kernels::AdaGradUpdate(r, gr, dr_.data(), scale, o.l2, o.learning_rate, o.adagrad_eps, d);
  return -static_cast<double>(LogSigmoid(tables, z));
}

Triple SgdWorker::SampleNegative(const SgdOptions& o, const TripleFilter* known,
                                 const Triple& pos, uint32_t ne, uint32_t nr) {
  Triple neg = pos;
  for (int attempt = 0; attempt < 10; ++attempt) {
    neg = pos;
    const uint64_t bits = rng_.Next();
    if (o.corrupt_relations && nr > 1 && (bits >> 32) % 3 == 0) {
      neg.r = rng_.Uniform(nr);
    } else if (bits & 1) {
      neg.h = rng_.Uniform(ne);
    } else {
      neg.t = rng_.Uniform(ne);
    }
    if (known == nullptr || !known->IsKnown(neg)) return neg;
  }
  // Rare (a densely known neighbourhood): scan the slots from a random
  // offset for any unknown corruption.
  const uint32_t start = rng_.Uniform(ne);
  for (int slot = 0; slot < 3; ++slot) {
    if (slot == 2 && !o.corrupt_relations) break;
    const uint32_t n = slot == 2 ? nr : ne;
    for (uint32_t i = 0; i < n; ++i) {
      Triple c = pos;
      const uint32_t id = (start + i) % n;
      (slot == 0 ? c.t : slot == 1 ? c.h : c.r) = id;
      if (!known->IsKnown(c)) return c;
    }
  }
  return neg;  // every corruption is known: the last draw
}

uint32_t ResolveCandidates(uint32_t candidates, size_t num_entities) {
  if (candidates == kAutoCandidates) {
    candidates = num_entities <= kAutoFullSoftmaxEntities ? 0 : kAutoSampledCandidates;
  }
  return candidates >= num_entities ? 0 : candidates;
}

float ResolveN3(float n3, size_t num_entities) {
  if (n3 >= 0) return n3;
  return kAutoN3Weight *
         static_cast<float>(std::min(1.0, static_cast<double>(num_entities) / kAutoFullSoftmaxEntities));
}

StepStats SgdWorker::Step(const SgdOptions& o, const TripleFilter* known, const Triple* positives,
                          size_t n, Model* m, AdaGradState* g) {
  if (o.mode == TrainMode::kOneVsAll) {
    if (ResolveCandidates(o.candidates, m->num_entities()) > 0) {
      EnsureScratch(*m, 0);
      return StepSampledSoftmax(o, positives, n, m, g);
    }
    EnsureScratch(*m, n);
    return StepOneVsAll(o, positives, n, m, g);
  }
  EnsureScratch(*m, 0);
  StepStats stats;
  const uint32_t ne = static_cast<uint32_t>(m->num_entities());
  const uint32_t nr = static_cast<uint32_t>(m->num_relations());
  const bool filter = o.filter_negatives && known != nullptr;
  const bool reciprocal = m->reciprocal();
  group_.resize(size_t{o.negatives} + 1);
  for (size_t i = 0; i < n; ++i) {
    const Triple& pos = positives[i];
    group_[0] = pos;
    for (uint32_t k = 1; k <= o.negatives; ++k) {
      group_[k] = SampleNegative(o, filter ? known : nullptr, pos, ne, nr);
    }
    for (size_t k = 0; k < group_.size(); ++k) {
      // The next triple's new rows are likely out of cache: fetch them while
      // this one computes.
      if (k + 1 < group_.size()) Prefetch(group_[k + 1], *m, g);
      const Triple& x = group_[k];
      if (k == 0 && reciprocal) {
        stats.loss += UpdateTriple(o, x, 1.0f, /*inverse=*/true, m, g);
        ++stats.updates;
      }
      // A corrupted head is a wrong answer of the head query, which the
      // inverse relation answers.
      const bool inverse = reciprocal && k > 0 && x.h != pos.h;
      stats.loss += UpdateTriple(o, x, k == 0 ? 1.0f : -1.0f, inverse, m, g);
    }
    stats.updates += 1 + o.negatives;
    ++stats.positives;
  }
  return stats;
}

namespace {
constexpr uint32_t kNoSlot = UINT32_MAX;

// dx += d/dx (2 l2 ||x||^2 + 2 n3 ||x||_3^3): the batch's regularizers
// for one row, counted once per query (two queries per positive).
inline void AddRegularizerGradient(const float* x, uint32_t d, float l2, float n3, float* dx) {
  for (uint32_t j = 0; j < d; ++j) dx[j] += 2 * l2 * x[j] + 6 * n3 * x[j] * std::fabs(x[j]);
}

// Softmax cross-entropy of row i of the (q x c) scores `S` whose answer is
// column `answer`, mean over q queries: the row becomes dL/dS; returns the
// row's loss. Vectorized (Eigen's packet exp): these loops touch as many
// scores as the GEMMs produce.
double SoftmaxRow(float* row, size_t c, uint32_t answer, float inv_q) {
  Eigen::Map<Eigen::ArrayXf> s(row, static_cast<Eigen::Index>(c));
  const float mx = s.maxCoeff();
  const float answer_logit = s[answer] - mx;
  s = (s - mx).exp();
  const double sum = static_cast<double>(s.sum());
  s *= static_cast<float>(inv_q / sum);
  s[answer] -= inv_q;
  // -log softmax(answer), from the logit so that a vanishing probability
  // stays finite.
  return std::log(sum) - static_cast<double>(answer_logit);
}
}  // namespace

StepStats SgdWorker::StepOneVsAll(const SgdOptions& o, const Triple* positives, size_t n, Model* m,
                                  AdaGradState* g) {
  StepStats stats;
  if (n == 0) return stats;
  const uint32_t d = m->dim(), rd = m->real_dims();
  const size_t ne = m->num_entities(), nr = m->num_relations();
  const size_t q = 2 * n;
  float* Q = queries_.data();
  float* S = scores_.data();
  float* dQ = dqueries_.data();
  float* dE = dentities_.data();
  float* dR = dE + ne * d;
  float* dRinv = dR + nr * d;  // the inverse relations' gradient (reciprocal only)
  const bool reciprocal = m->reciprocal();
  // Rows 0..n-1: tail queries q = v_h^T W_r; rows n..2n-1: head queries
  // W_r v_t (reciprocal: v_t^T W_{r^-1}).
  for (size_t i = 0; i < n; ++i) {
    const Triple& x = positives[i];
    m->TailQueryVector(x.h, x.r, Q + i * d);
    m->HeadQueryVector(x.r, x.t, Q + (n + i) * d);
  }
  kernels::GemmNT(Q, m->entity_table(), q, ne, d, S);
  // Softmax cross-entropy per query, mean over the batch: S becomes dL/dS.
  const float inv_q = 1.0f / static_cast<float>(q);
  for (size_t i = 0; i < q; ++i) {
    const uint32_t answer = i < n ? positives[i].t : positives[i - n].h;
    stats.loss += SoftmaxRow(S + i * ne, ne, answer, inv_q);
  }
  kernels::GemmTN(S, Q, ne, d, q, dE);                 // dL/dE through the candidates
  kernels::GemmNN(S, m->entity_table(), q, d, ne, dQ);  // dL/dQ
  std::fill(dR, dR + (reciprocal ? 2 : 1) * nr * d, 0.0f);
  const float l2 = o.l2 * inv_q, n3 = ResolveN3(o.n3, ne) * inv_q;
  for (size_t i = 0; i < n; ++i) {
    const Triple& x = positives[i];
    const float* h = m->entity(x.h);
    const float* r = m->relation(x.r);
    const float* t = m->entity(x.t);
    kernels::TailQueryBackward(h, r, dQ + i * d, d, rd, dE + size_t{x.h} * d, dR + size_t{x.r} * d);
    // The regularizers on the rows this positive touches (twice: one per query).
    AddRegularizerGradient(h, d, l2, n3, dE + size_t{x.h} * d);
    AddRegularizerGradient(t, d, l2, n3, dE + size_t{x.t} * d);
    if (reciprocal) {
      const float* ri = m->inverse_relation(x.r);
      kernels::TailQueryBackward(t, ri, dQ + (n + i) * d, d, rd, dE + size_t{x.t} * d,
                                 dRinv + size_t{x.r} * d);
      // One query each: the relation and its inverse get half the weight.
      AddRegularizerGradient(r, d, l2 / 2, n3 / 2, dR + size_t{x.r} * d);
      AddRegularizerGradient(ri, d, l2 / 2, n3 / 2, dRinv + size_t{x.r} * d);
    } else {
      kernels::HeadQueryBackward(r, t, dQ + (n + i) * d, d, rd, dR + size_t{x.r} * d,
                                 dE + size_t{x.t} * d);
      AddRegularizerGradient(r, d, l2, n3, dR + size_t{x.r} * d);
    }
  }
  if (o.relation_softmax > 0 && nr > 0) {
    stats.loss += RelationQueries(o, positives, n, *m, m->entity_table(), nullptr, inv_q, dE, dR);
  }
  // Hogwild: the dense update races with other workers' updates.
  kernels::AdaGradUpdate(m->entity_table(), g->entity_table(), dE, 1.0f, 0.0f, o.learning_rate,
                         o.adagrad_eps, ne * d);
  UpdateRelationTables(o, dR, m, g);
  stats.updates = q;
  stats.positives = n;
  return stats;
}

void SgdWorker::UpdateRelationTables(const SgdOptions& o, const float* dR, Model* m,
                                     AdaGradState* g) {
  const size_t nr = m->num_relations(), d = m->dim();
  if (nr == 0) return;
  // Hogwild: the dense updates race with other workers' updates.
  kernels::AdaGradUpdate(m->relation_table(), g->relation(0), dR, 1.0f, 0.0f, o.learning_rate,
                         o.adagrad_eps, nr * d);
  if (m->reciprocal()) {
    kernels::AdaGradUpdate(m->inverse_relation_table(), g->inverse_relation(0), dR + nr * d, 1.0f,
                           0.0f, o.learning_rate, o.adagrad_eps, nr * d);
  }
}

double SgdWorker::RelationQueries(const SgdOptions& o, const Triple* positives, size_t n,
                                  const Model& m, const float* rows, const uint32_t* slot,
                                  float inv_q, float* drows, float* dR) {
  const uint32_t d = m.dim(), rd = m.real_dims();
  const size_t nr = m.num_relations();
  if (rel_queries_.size() < n * d) rel_queries_.resize(n * d);
  if (rel_dqueries_.size() < n * d) rel_dqueries_.resize(n * d);
  if (rel_scores_.size() < n * nr) rel_scores_.resize(n * nr);
  if (rel_grad_.size() < nr * d) rel_grad_.resize(nr * d);
  if (rel_row_.size() < d) rel_row_.resize(d);
  auto row = [slot](EntityId e) { return size_t{slot ? slot[e] : e}; };
  float* Q = rel_queries_.data();
  float* S = rel_scores_.data();
  float* dQ = rel_dqueries_.data();
  // f(h, r', t) = <r', g(h, t)> for every relation r' (f is linear in W_r).
  for (size_t i = 0; i < n; ++i) {
    const Triple& x = positives[i];
    kernels::RelationQuery(rows + row(x.h) * d, rows + row(x.t) * d, d, rd, Q + i * d);
  }
  kernels::GemmNT(Q, m.relation_table(), n, nr, d, S);
  const float w = o.relation_softmax * inv_q;
  double loss = 0;
  for (size_t i = 0; i < n; ++i) loss += SoftmaxRow(S + i * nr, nr, positives[i].r, w);
  kernels::GemmTN(S, Q, nr, d, n, rel_grad_.data());  // dL/dR through the candidates
  for (size_t j = 0; j < nr * d; ++j) dR[j] += rel_grad_[j];
  kernels::GemmNN(S, m.relation_table(), n, d, nr, dQ);  // dL/dg
  // dL/dg = u is a relation-space vector and <u, g(h, t)> = f(h, u, t), so
  // dL/dh = HeadQuery(u, t) and dL/dt = TailQuery(h, u).
  float* tmp = rel_row_.data();
  for (size_t i = 0; i < n; ++i) {
    const Triple& x = positives[i];
    const float* h = rows + row(x.h) * d;
    const float* t = rows + row(x.t) * d;
    const float* u = dQ + i * d;
    kernels::HeadQuery(u, t, d, rd, tmp);
    float* dh = drows + row(x.h) * d;
    for (uint32_t j = 0; j < d; ++j) dh[j] += tmp[j];
    kernels::TailQuery(h, u, d, rd, tmp);
    float* dt = drows + row(x.t) * d;
    for (uint32_t j = 0; j < d; ++j) dt[j] += tmp[j];
  }
  return loss * o.relation_softmax;
}

StepStats SgdWorker::StepSampledSoftmax(const SgdOptions& o, const Triple* positives, size_t n,
                                        Model* m, AdaGradState* g) {
  StepStats stats;
  if (n == 0) return stats;
  const uint32_t d = m->dim(), rd = m->real_dims();
  const size_t ne = m->num_entities(), nr = m->num_relations();
  if (slot_of_.size() < ne) slot_of_.resize(ne, kNoSlot);
  candidates_.clear();
  auto add = [&](uint32_t e) {
    if (slot_of_[e] == kNoSlot) {
      slot_of_[e] = static_cast<uint32_t>(candidates_.size());
      candidates_.push_back(e);
    }
  };
  // Every head and tail of the batch is some query's answer.
  for (size_t i = 0; i < n; ++i) {
    add(positives[i].h);
    add(positives[i].t);
  }
  const uint32_t sampled = ResolveCandidates(o.candidates, ne);
  for (uint32_t k = 0; k < sampled; ++k) add(rng_.Uniform(static_cast<uint32_t>(ne)));
  const size_t c = candidates_.size(), q = 2 * n;
  if (candidate_rows_.size() < 2 * c * d) candidate_rows_.resize(2 * c * d);
  if (queries_.size() < q * d) queries_.resize(q * d);
  if (dqueries_.size() < q * d) dqueries_.resize(q * d);
  if (scores_.size() < q * c) scores_.resize(q * c);
  const bool reciprocal = m->reciprocal();
  if (dentities_.size() < 2 * nr * d) dentities_.resize(2 * nr * d);
  float* C = candidate_rows_.data();
  float* dC = C + c * d;
  float* Q = queries_.data();
  float* S = scores_.data();
  float* dQ = dqueries_.data();
  float* dR = dentities_.data();
  for (size_t j = 0; j < c; ++j) std::copy_n(m->entity(candidates_[j]), d, C + j * d);
  float* dRinv = dR + nr * d;
  for (size_t i = 0; i < n; ++i) {
    const Triple& x = positives[i];
    m->TailQueryVector(x.h, x.r, Q + i * d);
    m->HeadQueryVector(x.r, x.t, Q + (n + i) * d);
  }
  kernels::GemmNT(Q, C, q, c, d, S);
  const float inv_q = 1.0f / static_cast<float>(q);
  for (size_t i = 0; i < q; ++i) {
    const uint32_t answer = slot_of_[i < n ? positives[i].t : positives[i - n].h];
    stats.loss += SoftmaxRow(S + i * c, c, answer, inv_q);
  }
  kernels::GemmTN(S, Q, c, d, q, dC);  // dL/dC
  kernels::GemmNN(S, C, q, d, c, dQ);  // dL/dQ
  std::fill(dR, dR + (reciprocal ? 2 : 1) * nr * d, 0.0f);
  const float l2 = o.l2 * inv_q, n3 = ResolveN3(o.n3, ne) * inv_q;
  for (size_t i = 0; i < n; ++i) {
    const Triple& x = positives[i];
    float* dh = dC + size_t{slot_of_[x.h]} * d;
    float* dt = dC + size_t{slot_of_[x.t]} * d;
    float* dr = dR + size_t{x.r} * d;
    const float* h = C + size_t{slot_of_[x.h]} * d;
    const float* t = C + size_t{slot_of_[x.t]} * d;
    const float* r = m->relation(x.r);
    kernels::TailQueryBackward(h, r, dQ + i * d, d, rd, dh, dr);
    AddRegularizerGradient(h, d, l2, n3, dh);
    AddRegularizerGradient(t, d, l2, n3, dt);
    if (reciprocal) {
      const float* ri = m->inverse_relation(x.r);
      float* dri = dRinv + size_t{x.r} * d;
      kernels::TailQueryBackward(t, ri, dQ + (n + i) * d, d, rd, dt, dri);
      AddRegularizerGradient(r, d, l2 / 2, n3 / 2, dr);
      AddRegularizerGradient(ri, d, l2 / 2, n3 / 2, dri);
    } else {
      kernels::HeadQueryBackward(r, t, dQ + (n + i) * d, d, rd, dr, dt);
      AddRegularizerGradient(r, d, l2, n3, dr);
    }
  }
  if (o.relation_softmax > 0 && nr > 0) {
    stats.loss += RelationQueries(o, positives, n, *m, C, slot_of_.data(), inv_q, dC, dR);
  }
  // Hogwild: these row updates race with other workers' updates.
  for (size_t j = 0; j < c; ++j) {
    const uint32_t e = candidates_[j];
    kernels::AdaGradUpdate(m->entity(e), g->entity(e), dC + j * d, 1.0f, 0.0f, o.learning_rate,
                           o.adagrad_eps, d);
    slot_of_[e] = kNoSlot;
  }
  UpdateRelationTables(o, dR, m, g);
  stats.updates = q;
  stats.positives = n;
  return stats;
}

}  // namespace robocse
