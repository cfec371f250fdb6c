// The online trainer: rows for entities seen for the first time (robocse/online.h).
#include <cmath>
#include <unordered_map>


#include "train/online_state.h"

namespace robocse {

double OnlineTrainer::State::MeanEntityNorm() {
  const auto now = Clock::now();
  if (on_thread && mean_norm_taken && Seconds(mean_norm_at, now) < kMeanNormSeconds) return mean_norm;
  double s = 0;
  size_t n = 0;
  for (size_t e = 0; e < model.num_entities(); ++e) {
    if (!entity_trained[e]) continue;
    const float* v = model.entity(static_cast<EntityId>(e));
    s += std::sqrt(kernels::Dot(v, v, model.dim()));
    ++n;
  }
  mean_norm = n ? s / static_cast<double>(n) : 0.0;
  mean_norm_at = now;
  mean_norm_taken = true;
  return mean_norm;
}

// Initialises the rows of the entities first seen in `xs` (see online.h).
void OnlineTrainer::State::InitNewEntities(const std::vector<Triple>& xs) {
  std::unordered_map<EntityId, std::vector<Triple>> fresh;
  for (const Triple& x : xs) {
    if (!entity_trained[x.h]) fresh[x.h].push_back(x);
    if (!entity_trained[x.t] && x.t != x.h) fresh[x.t].push_back(x);
  }
  if (fresh.empty()) return;
  const uint32_t d = model.dim();
  std::vector<float> acc(d), dir(d), q(d);
  double mean_norm = -1;
  uint64_t from_neighbours = 0;
  for (auto& [e, triples] : fresh) {
    std::fill(acc.begin(), acc.end(), 0.0f);
    std::fill(dir.begin(), dir.end(), 0.0f);
    size_t n = 0, ndir = 0;
    for (const Triple& x : triples) {
      const bool as_head = x.h == e;
      const auto& cands = as_head ? index.Heads(x.r, x.t) : index.Tails(x.h, x.r);
      for (EntityId c : cands) {
        if (c == e || !entity_trained[c] || n >= opt.max_init_neighbours) continue;
        const float* v = model.entity(c);
        for (uint32_t j = 0; j < d; ++j) acc[j] += v[j];
        ++n;
      }
      const EntityId partner = as_head ? x.t : x.h;
      if (partner != e && entity_trained[partner]) {
        if (as_head) {
          model.HeadQueryVector(x.r, partner, q.data());
        } else {
          model.TailQueryVector(partner, x.r, q.data());
        }
        const float norm = std::sqrt(kernels::Dot(q.data(), q.data(), d));
        if (norm > 0) {
          for (uint32_t j = 0; j < d; ++j) dir[j] += q[j] / norm;
          ++ndir;
        }
      }
    }
    float* row = model.entity(e);
    if (n > 0) {
      for (uint32_t j = 0; j < d; ++j) row[j] = acc[j] / static_cast<float>(n);
      ++from_neighbours;
    } else if (ndir > 0) {
      if (mean_norm < 0) mean_norm = MeanEntityNorm();
      const float norm = std::sqrt(kernels::Dot(dir.data(), dir.data(), d));
      if (mean_norm > 0 && norm > 0) {
        const float scale = static_cast<float>(mean_norm) / norm;
        for (uint32_t j = 0; j < d; ++j) row[j] = dir[j] * scale;
        ++from_neighbours;
      }
    }
  }
  for (auto& kv : fresh) entity_trained[kv.first] = 1;
  std::lock_guard<std::mutex> l(stats_mu);
  stats.neighbour_inits += from_neighbours;
}

}  // namespace robocse
