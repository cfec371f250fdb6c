// The online trainer: follows the store's log, mixes fresh and replayed
// positives, grows the tables for new names and publishes snapshots.
#include <sys/resource.h>
#include <sys/syscall.h>
#include <unistd.h>

#include <algorithm>
#include <cassert>
#include <chrono>
#include <cmath>
#include <deque>
#include <random>
#include <thread>
#include <unordered_map>
#include <utility>
#include <variant>
#include <vector>

#include "robocse/online.h"
#include "robocse/snapshot.h"
#include "robocse/store.h"

namespace robocse {

namespace {

using Clock = std::chrono::steady_clock;

double Seconds(Clock::time_point a, Clock::time_point b) {
  return std::chrono::duration<double>(b - a).count();
}

int64_t NowUnixMs() {
  return std::chrono::duration_cast<std::chrono::milliseconds>(
             std::chrono::system_clock::now().time_since_epoch())
      .count();
}

// Negatives are filtered against every observed triple, as offline training
// filters against its training set.
class StoreFilter : public TripleFilter {
 public:
  explicit StoreFilter(const Store* store) : store_(store) {}
  bool IsKnown(const Triple& x) const override { return store_->IsKnown(x); }

 private:
  const Store* store_;
};

// A few relation-typed neighbours per (r, t) and per (h, r): enough to
// initialise a new entity, bounded so hubs cost nothing.
class NeighbourIndex {
 public:
  explicit NeighbourIndex(uint32_t cap) : cap_(cap) {}
  void Add(const Triple& x) {
    AddTo(&heads_[Key(x.r, x.t)], x.h);
    AddTo(&tails_[Key(x.h, x.r)], x.t);
  }
  const std::vector<EntityId>& Heads(RelationId r, EntityId t) const { return Get(heads_, Key(r, t)); }
  const std::vector<EntityId>& Tails(EntityId h, RelationId r) const { return Get(tails_, Key(h, r)); }

 private:
  using Map = std::unordered_map<uint64_t, std::vector<EntityId>>;
  static uint64_t Key(uint32_t a, uint32_t b) { return (uint64_t{a} << 32) | b; }
  void AddTo(std::vector<EntityId>* v, EntityId e) {
    if (v->size() >= cap_ || std::find(v->begin(), v->end(), e) != v->end()) return;
    v->push_back(e);
  }
  static const std::vector<EntityId>& Get(const Map& m, uint64_t key) {
    static const std::vector<EntityId> kEmpty;
    auto it = m.find(key);
    return it == m.end() ? kEmpty : it->second;
  }
  uint32_t cap_;
  Map heads_, tails_;
};

double TableMean(const float* x, size_t n) {
  if (n == 0) return 0;
  double s = 0;
  for (size_t i = 0; i < n; ++i) s += x[i];
  return s / static_cast<double>(n);
}

constexpr size_t kMaxAckMarks = 200000;
constexpr size_t kLagWindow = 4096;

}  // namespace

std::string_view ReplayWeightingName(ReplayWeighting w) {
  return w == ReplayWeighting::kByUniqueTriple ? "unique" : "observation";
}

Result<ReplayWeighting> ParseReplayWeighting(std::string_view name) {
  if (name == "observation" || name == "by_observation") return ReplayWeighting::kByObservation;
  if (name == "unique" || name == "unique_triple" || name == "by_unique_triple") {
    return ReplayWeighting::kByUniqueTriple;
  }
  return Status::InvalidArgument("unknown replay weighting '" + std::string(name) +
                                 "' (expected observation or unique)");
}

TrainOptions DefaultInitialPass() {
  TrainOptions o;
  o.epochs = kInitialPassEpochs;
  o.eval_every = 0;
  return o;
}

SgdOptions DefaultOnlineSgd() {
  SgdOptions o;
  o.candidates = kAutoSampledCandidates;
  return o;
}

Status ValidateOnlineTrainerOptions(const OnlineTrainerOptions& o) {
  ROBOCSE_RETURN_IF_ERROR(ValidateTrainOptions(o.initial).WithContext("initial pass"));
  TrainOptions online = o.initial;
  online.sgd = o.sgd;
  ROBOCSE_RETURN_IF_ERROR(ValidateTrainOptions(online).WithContext("online steps"));
  if (o.batch_size == 0) return Status::InvalidArgument("batch_size must be >= 1");
  if (!(o.replay_ratio >= 0) || !(o.replay_ratio <= 1000)) {
    return Status::InvalidArgument("replay_ratio must be in [0, 1000]");
  }
  if (o.fresh_passes == 0) return Status::InvalidArgument("fresh_passes must be >= 1");
  if (!(o.idle_epochs >= 0) || !(o.idle_epochs <= 1e6)) {
    return Status::InvalidArgument("idle_epochs must be in [0, 1e6]");
  }
  if (!(o.catch_up_lag_seconds >= 0)) return Status::InvalidArgument("catch_up_lag_seconds must be >= 0");
  if (!(o.publish_every_seconds >= 0)) {
    return Status::InvalidArgument("publish_every_seconds must be >= 0");
  }
  if (o.nice < 0 || o.nice > 19) return Status::InvalidArgument("nice must be in 0..19");
  if (!(o.calibration_probes_per_second >= 0) || !std::isfinite(o.calibration_probes_per_second)) {
    return Status::InvalidArgument("calibration_probes_per_second must be finite and >= 0");
  }
  if (!(o.cpu_share > 0) || !(o.cpu_share <= 1)) {
    return Status::InvalidArgument("cpu_share must be in (0, 1]");
  }
  if (o.read_chunk == 0) return Status::InvalidArgument("read_chunk must be >= 1");
  if (o.poll_interval_ms == 0) return Status::InvalidArgument("poll_interval_ms must be >= 1");
  return Status::OK();
}

// Prequential calibration: the probes kept, the fewest that give a fit,
// and how often it is refitted.
constexpr size_t kCalibrationWindow = 1024;
constexpr uint64_t kMinCalibrationProbes = 64;
constexpr double kCalibrationRefitSeconds = 10.0;

// ---- State: everything the training thread owns ----

struct OnlineTrainer::State {
  struct Pending {
    Seq seq;
    Triple x;
    // A held-out probe for the calibration: the triple's first observation,
    // between entities the model already knew (so not shaped by the new
    // rows' initialisation).
    bool probe = false;
  };
  struct Owed {
    Triple x;
    uint32_t passes;
  };
  struct AckMark {
    Seq seq;
    Clock::time_point when;
  };

  State(Store* s, const OnlineTrainerOptions& o, std::shared_ptr<const Snapshot> resume)
      : store(s),
        opt(o),
        resume_from(std::move(resume)),
        filter(s),
        index(std::max<uint32_t>(o.max_init_neighbours, 1)),
        worker(o.seed * 0x9E3779B97F4A7C15ull + 0x51u),
        rng(o.seed ^ 0xA0761D6478BD642Full),
        replay_rng(o.seed + 17) {}

  // Constant after construction.
  Store* const store;
  const OnlineTrainerOptions opt;

  // Owned by the thread that trains (see online.h).
  std::shared_ptr<const Snapshot> resume_from;
  bool prepared = false;
  Model model;
  AdaGradState adagrad;
  Vocabulary entities, relations;         // exactly the model's rows
  std::vector<uint8_t> entity_trained;    // row holds a trained (or initialised) vector
  StoreFilter filter;
  NeighbourIndex index;
  SgdWorker worker;
  Rng rng;
  std::mt19937_64 replay_rng;
  Seq next_read = 1;
  Seq trained_through = 0;
  std::deque<Pending> backlog;  // read, first pass pending
  std::vector<Owed> pool;       // owed further passes
  std::vector<Triple> batch;
  std::vector<LoggedObservation> records;
  uint64_t resize_count = 0;
  uint64_t consolidated = 0;  // replay-only positives since the last fresh observation
  uint64_t base_training_steps = 0;  // carried from the resumed snapshot
  double base_passes = 0;            // likewise (its "passes")
  double initial_epochs_run = 0;     // epochs of this process's initial pass
  uint64_t updates_total = 0;        // this process, initial pass included
  bool changed = false;
  bool changed_since_data = false;  // an online step ran since the model was prepared
  uint64_t steps_since_publish = 0;
  Clock::time_point last_publish = Clock::now();
  uint64_t next_version = 0;

  // Prequential calibration (online.h): fresh observations scored before
  // their first pass.
  CalibrationSamples calibration_samples{kCalibrationWindow};
  Calibration calibration;
  size_t probes_at_fit = 0;
  uint64_t probes = 0;
  std::vector<float> probe_scores;
  Clock::time_point last_probe{}, last_fit{};

  // Rate window.
  Clock::time_point window_start = Clock::now();
  uint64_t w_steps = 0, w_updates = 0, w_fresh = 0, w_replay = 0;
  double w_loss = 0;
  bool loss_window_closed = false;  // stats.loss has been a full window's mean

  mutable std::mutex stats_mu;
  OnlineStats stats;  // guarded by stats_mu

  std::mutex ack_mu;
  // Guarded by ack_mu: ascending seqs, each with the moment it was
  // acknowledged (or first seen); popped when served.
  std::deque<AckMark> acks;
  Seq ack_high = 0;
  std::vector<double> lag_ring;
  size_t lag_next = 0;

  void NoteAck(Seq seq, Clock::time_point when) {
    std::lock_guard<std::mutex> l(ack_mu);
    if (seq <= ack_high) return;
    ack_high = seq;
    acks.push_back({seq, when});
    if (acks.size() > kMaxAckMarks) acks.pop_front();
  }

  // When observation `seq` was acknowledged (or first seen), if known.
  bool AckTime(Seq seq, Clock::time_point* when) {
    std::lock_guard<std::mutex> l(ack_mu);
    auto it = std::lower_bound(acks.begin(), acks.end(), seq,
                               [](const AckMark& m, Seq s) { return m.seq < s; });
    if (it == acks.end()) return false;
    *when = it->when;
    return true;
  }

  void RecordError(const Status& s) {
    std::lock_guard<std::mutex> l(stats_mu);
    ++stats.errors;
    stats.last_error = s.ToString();
  }

  void GrowTo(size_t ne, size_t nr) {
    if (ne <= model.num_entities() && nr <= model.num_relations()) return;
    const size_t before = model.num_entities();
    model.Resize(ne, nr, opt.seed * 0x2545F4914F6CDD1Dull + (++resize_count));
    adagrad.Resize(model);
    entity_trained.resize(model.num_entities(), 0);
    std::lock_guard<std::mutex> l(stats_mu);
    stats.new_entities += model.num_entities() - before;
  }

  // Refreshes the vocabulary mirror from the store so it covers ids up to
  // the given ones, and grows the model to match.
  void CoverIds(EntityId max_entity, RelationId max_relation) {
    if (max_entity < entities.size() && max_relation < relations.size()) return;
    // The store's vocabularies cover every id of its log up to last_seq().
    Vocabulary e = store->Entities();
    Vocabulary r = store->Relations();
    for (size_t i = entities.size(); i < e.size(); ++i) entities.Add(e.Name(static_cast<uint32_t>(i)));
    for (size_t i = relations.size(); i < r.size(); ++i) relations.Add(r.Name(static_cast<uint32_t>(i)));
    GrowTo(entities.size(), relations.size());
  }

  double MeanEntityNorm() const {
    double s = 0;
    size_t n = 0;
    for (size_t e = 0; e < model.num_entities(); ++e) {
      if (!entity_trained[e]) continue;
      const float* v = model.entity(static_cast<EntityId>(e));
      s += std::sqrt(kernels::Dot(v, v, model.dim()));
      ++n;
    }
    return n ? s / static_cast<double>(n) : 0.0;
  }

  // Initialises the rows of the entities first seen in `xs` (see online.h).
  void InitNewEntities(const std::vector<Triple>& xs) {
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

  // Reads all of the log in [from, through] into *out, building the
  // neighbour index.
  Status ScanLog(Seq from, Seq through, std::vector<Triple>* out) {
    for (Seq s = from; s <= through;) {
      const size_t want = static_cast<size_t>(std::min<Seq>(opt.read_chunk, through - s + 1));
      ROBOCSE_RETURN_IF_ERROR(store->ReadLog(s, want, &records));
      if (records.empty()) return Status::Corruption("the log ends before seq " + std::to_string(s));
      for (const auto& rec : records) {
        index.Add(rec.triple);
        if (out) out->push_back(rec.triple);
      }
      s = records.back().seq + 1;
    }
    return Status::OK();
  }

  Status Resume(const Snapshot& snap) {
    const Model& sm = snap.model();
    const Seq last = store->last_seq();
    trained_through = std::min<Seq>(snap.meta().trained_through_seq, last);
    next_read = trained_through + 1;
    base_training_steps = snap.meta().training_steps;
    if (auto it = snap.meta().hyperparameters.find("passes"); it != snap.meta().hyperparameters.end()) {
      if (const double* p = std::get_if<double>(&it->second); p && std::isfinite(*p) && *p >= 0) {
        base_passes = *p;
      }
    }
    calibration = snap.meta().calibration;
    next_version = snap.meta().version + 1;
    // Rows follow the store's ids; a snapshot row is carried over by name.
    entities = store->Entities();
    relations = store->Relations();
    ROBOCSE_ASSIGN_OR_RETURN(model, Model::Create(sm.options(), entities.size(), relations.size(),
                                                  opt.seed * 0x2545F4914F6CDD1Dull));
    entity_trained.assign(entities.size(), 0);
    const uint32_t d = sm.dim();
    for (size_t i = 0; i < entities.size(); ++i) {
      auto id = snap.entities().Find(entities.Name(static_cast<uint32_t>(i)));
      if (!id) continue;
      std::copy_n(sm.entity(*id), d, model.entity(static_cast<EntityId>(i)));
      entity_trained[i] = 1;
    }
    for (size_t i = 0; i < relations.size(); ++i) {
      auto id = snap.relations().Find(relations.Name(static_cast<uint32_t>(i)));
      if (!id) continue;
      std::copy_n(sm.relation(*id), d, model.relation(static_cast<RelationId>(i)));
      if (sm.reciprocal()) {
        std::copy_n(sm.inverse_relation(*id), d, model.inverse_relation(static_cast<RelationId>(i)));
      }
    }
    adagrad.Resize(model);
    auto fill = [&](const char* key, float* x, size_t n) {
      float v = 1.0f;
      auto it = snap.meta().hyperparameters.find(key);
      if (it != snap.meta().hyperparameters.end() && std::holds_alternative<double>(it->second)) {
        const double m = std::get<double>(it->second);
        if (std::isfinite(m) && m >= 0) v = static_cast<float>(m);
      }
      std::fill(x, x + n, v);
    };
    fill("adagrad_entity_mean", adagrad.entity_table(), adagrad.num_entities() * d);
    if (adagrad.num_relations() > 0) {
      fill("adagrad_relation_mean", adagrad.relation(0), adagrad.num_relations() * d);
      if (model.reciprocal()) {
        fill("adagrad_relation_mean", adagrad.inverse_relation(0), adagrad.num_relations() * d);
      }
    }
    // The neighbour index covers the history the snapshot was trained on.
    ROBOCSE_RETURN_IF_ERROR(ScanLog(1, trained_through, nullptr));
    {
      std::lock_guard<std::mutex> l(stats_mu);
      stats.trained_through_seq = trained_through;
      stats.read_through_seq = trained_through;
      stats.served_through_seq = trained_through;
      stats.served_version = snap.meta().version;
    }
    return Status::OK();
  }

  // The first full pass; `pace` (may be empty) runs after each epoch with
  // its duration and returns false to stop early.
  Status InitialPass(const std::function<bool(double)>& pace) {
    const auto start = Clock::now();
    const Seq through = store->last_seq();
    std::vector<Triple> obs;
    obs.reserve(static_cast<size_t>(through));
    ROBOCSE_RETURN_IF_ERROR(ScanLog(1, through, &obs));
    entities = store->Entities();
    relations = store->Relations();
    const TrainOptions& in = opt.initial;
    ROBOCSE_ASSIGN_OR_RETURN(model,
                             Model::Create(in.model, entities.size(), relations.size(), in.seed));
    adagrad = AdaGradState(model);
    entity_trained.assign(entities.size(), 0);
    for (const Triple& x : obs) entity_trained[x.h] = entity_trained[x.t] = 1;
    if (opt.replay_weighting == ReplayWeighting::kByUniqueTriple) {
      std::sort(obs.begin(), obs.end());
      obs.erase(std::unique(obs.begin(), obs.end()), obs.end());
    }
    EpochRunner runner(in.threads, in.seed, obs.size());
    uint64_t updates = 0;
    double last_loss = 0;
    for (uint32_t epoch = 0; epoch < in.epochs && !obs.empty(); ++epoch) {
      const auto epoch_start = Clock::now();
      ROBOCSE_ASSIGN_OR_RETURN(const StepStats total, runner.Epoch(obs, in.batch_size, in.sgd, &filter, &model,
                                                                   &adagrad, "initial training pass"));
      updates += total.updates;
      ++initial_epochs_run;
      last_loss = total.updates ? total.loss / static_cast<double>(total.updates) : 0;
      if (!std::isfinite(last_loss)) {
        return Status::Internal("initial training pass diverged (loss is not finite)");
      }
      const auto now = Clock::now();
      if (in.time_limit_seconds > 0 && Seconds(start, now) >= in.time_limit_seconds) break;
      if (pace && !pace(Seconds(epoch_start, now))) {
        return Status::NotReady("stopped during the initial training pass");
      }
    }
    trained_through = through;
    next_read = through + 1;
    updates_total += updates;
    changed = true;
    std::lock_guard<std::mutex> l(stats_mu);
    stats.initial_pass_done = true;
    stats.initial_pass_seconds = Seconds(start, Clock::now());
    stats.initial_pass_updates = updates;
    stats.loss = last_loss;
    stats.trained_through_seq = trained_through;
    stats.read_through_seq = through;
    return Status::OK();
  }

  Status Prepare(const std::function<bool(double)>& pace) {
    if (prepared) return Status::OK();
    if (resume_from) {
      ROBOCSE_RETURN_IF_ERROR(Resume(*resume_from));
      resume_from.reset();
    } else if (store->last_seq() > 0) {
      ROBOCSE_RETURN_IF_ERROR(InitialPass(pace));
    } else {
      ROBOCSE_ASSIGN_OR_RETURN(model, Model::Create(opt.initial.model, 0, 0, opt.initial.seed));
      adagrad = AdaGradState(model);
    }
    prepared = true;
    last_publish = Clock::now();
    std::lock_guard<std::mutex> l(stats_mu);
    stats.prepared = true;
    stats.entities = model.num_entities();
    stats.relations = model.num_relations();
    return Status::OK();
  }

  // Reads one chunk of new log records into the backlog.
  Status ReadNew() {
    const Seq last = store->last_seq();
    NoteAck(last, Clock::now());  // first seen now, unless acknowledged earlier
    if (next_read > last) return Status::OK();
    ROBOCSE_RETURN_IF_ERROR(store->ReadLog(next_read, opt.read_chunk, &records));
    if (records.empty()) {
      return Status::Corruption("the log holds no record at seq " + std::to_string(next_read) +
                                " below last seq " + std::to_string(last));
    }
    EntityId max_e = 0;
    RelationId max_r = 0;
    for (const auto& rec : records) {
      max_e = std::max({max_e, rec.triple.h, rec.triple.t});
      max_r = std::max(max_r, rec.triple.r);
    }
    CoverIds(max_e, max_r);
    if (max_e >= model.num_entities() || max_r >= model.num_relations()) {
      return Status::Corruption("a log record names an id outside the store's vocabulary");
    }
    batch.clear();
    for (const auto& rec : records) {
      const Triple& x = rec.triple;
      const bool probe = entity_trained[x.h] && entity_trained[x.t] && store->Count(x) == 1;
      index.Add(x);
      backlog.push_back({rec.seq, x, probe});
      batch.push_back(x);
    }
    InitNewEntities(batch);
    next_read = records.back().seq + 1;
    consolidated = 0;
    std::lock_guard<std::mutex> l(stats_mu);
    stats.read_through_seq = next_read - 1;
    stats.entities = model.num_entities();
    stats.relations = model.num_relations();
    return Status::OK();
  }

  bool ConsolidationDue() const {
    if (opt.idle_epochs <= 0 || opt.replay_ratio <= 0 || !changed_since_data) return false;
    const double history = opt.replay_weighting == ReplayWeighting::kByUniqueTriple
                               ? static_cast<double>(store->num_unique_triples())
                               : static_cast<double>(store->last_seq());
    return static_cast<double>(consolidated) < opt.idle_epochs * history;
  }
  bool Idle() const { return backlog.empty() && pool.empty() && !ConsolidationDue(); }
  bool CaughtUp() const { return Idle() && next_read > store->last_seq(); }

  // One step; *worked is false when nothing was pending.
  Status Step(bool* worked) {
    *worked = false;
    ROBOCSE_RETURN_IF_ERROR(ReadNew());
    if (Idle()) {
      std::lock_guard<std::mutex> l(stats_mu);
      stats.caught_up = true;
      stats.pool = 0;
      stats.backlog = 0;
      return Status::OK();
    }
    const auto start = Clock::now();
    bool catch_up = false;
    if (opt.catch_up_lag_seconds > 0 && !backlog.empty()) {
      Clock::time_point acked;
      if (AckTime(backlog.front().seq, &acked)) {
        catch_up = Seconds(acked, start) > opt.catch_up_lag_seconds;
      }
    }
    batch.clear();
    size_t first = 0;
    Seq first_through = 0;
    const Triple* probe = nullptr;
    Triple probe_triple;
    while (!backlog.empty() && batch.size() < opt.batch_size) {
      if (backlog.front().probe && probe == nullptr) {
        probe_triple = backlog.front().x;
        probe = &probe_triple;
      }
      batch.push_back(backlog.front().x);
      first_through = backlog.front().seq;
      backlog.pop_front();
      ++first;
    }
    if (probe && opt.calibration_probes_per_second > 0 &&
        Seconds(last_probe, start) >= 1.0 / opt.calibration_probes_per_second) {
      last_probe = start;
      Probe(*probe);
    }
    if (!catch_up) {
      while (!pool.empty() && batch.size() < opt.batch_size) {
        const size_t i = rng.Uniform(static_cast<uint32_t>(pool.size()));
        batch.push_back(pool[i].x);
        if (--pool[i].passes == 0) {
          pool[i] = pool.back();
          pool.pop_back();
        }
      }
    }
    if (opt.fresh_passes > 1) {
      for (size_t i = 0; i < first; ++i) pool.push_back({batch[i], opt.fresh_passes - 1});
      while (pool.size() > opt.max_pool) {
        const size_t i = rng.Uniform(static_cast<uint32_t>(pool.size()));
        pool[i] = pool.back();
        pool.pop_back();
      }
    }
    const size_t fresh = batch.size();
    const bool consolidating = fresh == 0;
    size_t replay = 0;
    if (!catch_up && opt.replay_ratio > 0 && store->last_seq() > 0) {
      const double want = consolidating
                              ? static_cast<double>(opt.batch_size) * (1.0 + opt.replay_ratio)
                              : opt.replay_ratio * static_cast<double>(fresh);
      size_t n = static_cast<size_t>(want);
      if (rng.UniformFloat() < want - static_cast<double>(n)) ++n;
      const size_t ne = model.num_entities(), nr = model.num_relations();
      for (size_t k = 0; k < n; ++k) {
        // A draw beyond the model's rows is an observation not read yet: it
        // will come as fresh; draw again.
        for (int attempt = 0; attempt < 4; ++attempt) {
          const Triple x = opt.replay_weighting == ReplayWeighting::kByUniqueTriple
                               ? store->SampleUniqueTriple(replay_rng)
                               : store->SampleObservation(replay_rng);
          if (x.h < ne && x.t < ne && x.r < nr) {
            batch.push_back(x);
            ++replay;
            break;
          }
        }
      }
    }
    for (size_t i = batch.size(); i > 1; --i) {
      std::swap(batch[i - 1], batch[rng.Uniform(static_cast<uint32_t>(i))]);
    }
    if (batch.empty()) return Status::OK();
    const StepStats s = worker.Step(opt.sgd, &filter, batch.data(), batch.size(), &model, &adagrad);
    if (first > 0) trained_through = first_through;
    if (consolidating) {
      consolidated += replay;
    } else {
      changed_since_data = true;
    }
    updates_total += s.updates;
    changed = true;
    ++steps_since_publish;
    *worked = true;
    const auto end = Clock::now();
    const double dt = Seconds(start, end);
    ++w_steps;
    w_updates += s.updates;
    w_loss += s.loss;
    w_fresh += fresh;
    w_replay += replay;
    std::lock_guard<std::mutex> l(stats_mu);
    ++stats.steps;
    stats.sgd_updates += s.updates;
    stats.fresh_positives += fresh;
    stats.first_pass_positives += first;
    stats.replay_positives += replay;
    if (consolidating) stats.consolidation_positives += replay;
    stats.train_seconds += dt;
    stats.trained_through_seq = trained_through;
    stats.pool = pool.size();
    stats.backlog = backlog.size();
    stats.caught_up = false;
    const double window = Seconds(window_start, end);
    if (window >= 1.0 || (stats.steps_per_second == 0 && window >= 0.05)) {
      stats.steps_per_second = static_cast<double>(w_steps) / std::max(window, 1e-9);
      stats.updates_per_second = static_cast<double>(w_updates) / std::max(window, 1e-9);
      stats.loss = w_updates ? w_loss / static_cast<double>(w_updates) : 0;
      stats.fresh_fraction =
          (w_fresh + w_replay) ? static_cast<double>(w_fresh) / static_cast<double>(w_fresh + w_replay) : 0;
      if (window >= 1.0) {
        window_start = end;
        w_steps = w_updates = w_fresh = w_replay = 0;
        w_loss = 0;
        loss_window_closed = true;
      }
    } else if (!loss_window_closed && w_updates > 0) {
      // Before the first window closes, the mean over the steps so far, so
      // that an early snapshot reports the loss it was trained with.
      stats.loss = w_loss / static_cast<double>(w_updates);
    }
    if (!std::isfinite(s.loss)) {
      return Status::Internal("online training diverged (loss is not finite); lower the learning rate");
    }
    return Status::OK();
  }

  // Scores a fresh observation the model has not trained on yet: its head
  // and tail queries, its relation query, it and one corruption of it.
  void Probe(const Triple& x) {
    const size_t ne = model.num_entities(), nr = model.num_relations();
    auto top = [&](size_t n) {
      uint32_t best = 0;
      for (size_t i = 1; i < n; ++i) {
        if (probe_scores[i] > probe_scores[best]) best = static_cast<uint32_t>(i);
      }
      return best;
    };
    probe_scores.resize(ne);
    model.ScoreTails(x.h, x.r, probe_scores.data());
    uint32_t t = top(ne);
    calibration_samples.AddEntityQuery(&probe_scores, probe_scores[t], store->IsKnown({x.h, x.r, t}));
    probe_scores.resize(ne);
    model.ScoreHeads(x.r, x.t, probe_scores.data());
    t = top(ne);
    calibration_samples.AddEntityQuery(&probe_scores, probe_scores[t], store->IsKnown({t, x.r, x.t}));
    probe_scores.resize(nr);
    model.ScoreRelations(x.h, x.t, probe_scores.data());
    t = top(nr);
    calibration_samples.AddRelationQuery(&probe_scores, probe_scores[t], store->IsKnown({x.h, t, x.t}));
    calibration_samples.AddTriple(model.Score(x), true);
    Triple neg = x;
    (rng.Next() & 1 ? neg.h : neg.t) = rng.Uniform(static_cast<uint32_t>(ne));
    if (!store->IsKnown(neg)) calibration_samples.AddTriple(model.Score(neg), false);
    ++probes;
  }

  // Refits the calibration when enough new probes came in (at most every
  // kCalibrationRefitSeconds).
  void MaybeRefitCalibration() {
    if (probes < kMinCalibrationProbes || probes == probes_at_fit) return;
    const auto now = Clock::now();
    if (probes_at_fit > 0 && Seconds(last_fit, now) < kCalibrationRefitSeconds) return;
    calibration = calibration_samples.Fit(calibration);
    probes_at_fit = probes;
    last_fit = now;
  }

  std::shared_ptr<const Snapshot> BuildSnapshot() {
    SnapshotMeta meta;
    meta.version = next_version;
    meta.created_unix_ms = NowUnixMs();
    meta.trained_through_seq = trained_through;
    meta.training_steps = base_training_steps + updates_total;
    MaybeRefitCalibration();
    meta.calibration = calibration;
    auto& hp = meta.hyperparameters;
    hp["trainer"] = std::string("online");
    {
      std::lock_guard<std::mutex> l(stats_mu);
      if (stats.steps > 0) hp["loss"] = stats.loss;
      // Passes over the observations: the initial pass's epochs, then every
      // online positive (fresh or replayed) as a fraction of the history.
      const double history = static_cast<double>(std::max<Seq>(trained_through, 1));
      hp["passes"] = base_passes + initial_epochs_run +
                     static_cast<double>(stats.fresh_positives + stats.replay_positives) / history;
    }
    RecordSgdOptions(opt.sgd, &hp);
    hp["reciprocal"] = model.reciprocal() ? 1.0 : 0.0;
    hp["batch_size"] = static_cast<double>(opt.batch_size);
    hp["replay_ratio"] = opt.replay_ratio;
    hp["replay_weighting"] = std::string(ReplayWeightingName(opt.replay_weighting));
    hp["fresh_passes"] = static_cast<double>(opt.fresh_passes);
    hp["initial_epochs"] = static_cast<double>(opt.initial.epochs);
    hp["seed"] = static_cast<double>(opt.seed);
    hp["init_scale"] = model.options().init_scale;
    const uint32_t d = model.dim();
    AdaGradState& g = adagrad;
    hp["adagrad_entity_mean"] = TableMean(g.entity_table(), g.num_entities() * d);
    hp["adagrad_relation_mean"] =
        g.num_relations() ? TableMean(g.relation(0), g.num_relations() * d) : 0.0;
    // The mirror always has exactly the model's rows (CoverIds, Resume, InitialPass).
    assert(entities.size() == model.num_entities() && relations.size() == model.num_relations());
    return std::make_shared<const Snapshot>(std::move(meta), entities, relations, model);
  }

  // Publishes when due (or, with `force`, whenever the model changed).
  Status MaybePublish(const PublishFn& publish, bool force) {
    if (!changed || !prepared) return Status::OK();
    const auto now = Clock::now();
    const bool due = force ||
                     (opt.publish_every_steps > 0 && steps_since_publish >= opt.publish_every_steps) ||
                     (opt.publish_every_seconds > 0 &&
                      Seconds(last_publish, now) >= opt.publish_every_seconds);
    if (!due) return Status::OK();
    last_publish = now;
    std::shared_ptr<const Snapshot> snap = BuildSnapshot();
    const Seq through = trained_through;
    Result<uint64_t> version = publish ? publish(snap) : Result<uint64_t>(next_version);
    const auto done = Clock::now();
    if (!version.ok()) return version.status().WithContext("publish");
    changed = false;
    steps_since_publish = 0;
    next_version = *version + 1;
    std::vector<double> lags;
    double oldest_unserved = 0;
    {
      std::lock_guard<std::mutex> l(ack_mu);
      while (!acks.empty() && acks.front().seq <= through) {
        lags.push_back(Seconds(acks.front().when, done));
        acks.pop_front();
      }
      if (!acks.empty()) oldest_unserved = Seconds(acks.front().when, done);
      for (double x : lags) {
        if (lag_ring.size() < kLagWindow) {
          lag_ring.push_back(x);
        } else {
          lag_ring[lag_next] = x;
        }
        lag_next = (lag_next + 1) % kLagWindow;
      }
    }
    std::lock_guard<std::mutex> l(stats_mu);
    ++stats.publishes;
    stats.last_publish_seconds = Seconds(now, done);
    stats.served_through_seq = through;
    stats.served_version = *version;
    stats.lag_seconds = oldest_unserved;
    return Status::OK();
  }
};

// ---- OnlineTrainer ----

OnlineTrainer::OnlineTrainer(Store* store, OnlineTrainerOptions options, PublishFn publish,
                             std::shared_ptr<const Snapshot> resume_from, QueueDepthFn queue_depth)
    : store_(store),
      options_(std::move(options)),
      publish_(std::move(publish)),
      queue_depth_(std::move(queue_depth)),
      state_(std::make_unique<State>(store, options_, std::move(resume_from))) {}

OnlineTrainer::~OnlineTrainer() { Stop(); }

Status OnlineTrainer::Start() {
  ROBOCSE_RETURN_IF_ERROR(ValidateOnlineTrainerOptions(options_));
  std::lock_guard<std::mutex> l(thread_mu_);
  if (thread_.joinable()) return Status::NotReady("the online trainer is already running");
  stop_ = false;
  // An empty store is decided here, not when the thread gets to it: what is
  // observed after Start() is streamed, never trained in an initial pass.
  if (!state_->prepared && !state_->resume_from && store_->last_seq() == 0) {
    ROBOCSE_RETURN_IF_ERROR(state_->Prepare(nullptr));
  }
  {
    std::lock_guard<std::mutex> sl(state_->stats_mu);
    state_->stats.running = true;
  }
  thread_ = std::thread([this] { ThreadMain(); });
  return Status::OK();
}

void OnlineTrainer::Stop() {
  std::lock_guard<std::mutex> l(thread_mu_);
  if (!thread_.joinable()) return;
  {
    std::lock_guard<std::mutex> wl(wake_mu_);
    stop_ = true;
  }
  wake_cv_.notify_all();
  thread_.join();
}

void OnlineTrainer::NoteAcknowledged(Seq seq) {
  state_->NoteAck(seq, Clock::now());
  {
    std::lock_guard<std::mutex> l(wake_mu_);
    wake_ = true;
  }
  wake_cv_.notify_all();
}

OnlineStats OnlineTrainer::Stats() const {
  OnlineStats s;
  {
    std::lock_guard<std::mutex> l(state_->stats_mu);
    s = state_->stats;
  }
  s.last_seq = store_->last_seq();
  s.lag_observations = s.last_seq > s.served_through_seq ? s.last_seq - s.served_through_seq : 0;
  {
    std::lock_guard<std::mutex> l(state_->ack_mu);
    // Oldest acknowledged observation not yet served, as of now.
    s.lag_seconds = state_->acks.empty() ? 0 : Seconds(state_->acks.front().when, Clock::now());
    std::vector<double> lags = state_->lag_ring;
    s.ack_to_served.samples = lags.size();
    if (!lags.empty()) {
      std::sort(lags.begin(), lags.end());
      auto at = [&](double q) {
        size_t i = static_cast<size_t>(std::ceil(q * static_cast<double>(lags.size()))) ;
        return lags[std::min(lags.size() - 1, i == 0 ? 0 : i - 1)];
      };
      s.ack_to_served.p50_seconds = at(0.50);
      s.ack_to_served.p99_seconds = at(0.99);
      s.ack_to_served.max_seconds = lags.back();
    }
  }
  return s;
}

Status OnlineTrainer::RunUntilCaughtUp(uint64_t max_steps) {
  ROBOCSE_RETURN_IF_ERROR(ValidateOnlineTrainerOptions(options_));
  {
    std::lock_guard<std::mutex> l(thread_mu_);
    if (thread_.joinable()) return Status::NotReady("the online trainer thread is running");
  }
  State& st = *state_;
  ROBOCSE_RETURN_IF_ERROR(st.Prepare({}));
  uint64_t steps = 0;
  while (max_steps == 0 || steps < max_steps) {
    bool worked = false;
    ROBOCSE_RETURN_IF_ERROR(st.Step(&worked));
    if (!worked) {
      if (st.CaughtUp()) break;
      continue;  // more of the log to read
    }
    ++steps;
    ROBOCSE_RETURN_IF_ERROR(st.MaybePublish(publish_, false));
  }
  return st.MaybePublish(publish_, true);
}

void OnlineTrainer::ThreadMain() {
  State& st = *state_;
  if (options_.nice > 0) {
    // On Linux the nice value is per thread: this one and those it starts.
    const pid_t tid = static_cast<pid_t>(syscall(SYS_gettid));
    const int base = getpriority(PRIO_PROCESS, static_cast<id_t>(tid));
    // Lowering one's own priority is always permitted; a failure only
    // leaves the thread at the process's priority.
    (void)setpriority(PRIO_PROCESS, static_cast<id_t>(tid), std::min(19, base + options_.nice));
  }
  const double share = options_.cpu_share;
  // Pacing sleeps end only at Stop(); idle waits also at NoteAcknowledged().
  auto sleep_for = [this](double seconds) {
    std::unique_lock<std::mutex> l(wake_mu_);
    wake_cv_.wait_for(l, std::chrono::duration<double>(seconds), [this] { return stop_.load(); });
  };
  auto idle_wait = [this](double seconds) {
    std::unique_lock<std::mutex> l(wake_mu_);
    wake_cv_.wait_for(l, std::chrono::duration<double>(seconds),
                      [this] { return stop_.load() || wake_; });
    wake_ = false;
  };
  auto throttle = [&](double busy) {
    if (share >= 1.0 || busy <= 0) return;
    const double idle = busy * (1.0 - share) / share;
    sleep_for(idle);
    std::lock_guard<std::mutex> l(st.stats_mu);
    st.stats.throttled_seconds += idle;
  };
  const double poll = options_.poll_interval_ms / 1000.0;
  while (!stop_) {
    Status s = st.Prepare([&](double epoch_seconds) {
      throttle(epoch_seconds);
      return !stop_.load();
    });
    if (s.ok()) break;
    st.RecordError(s);
    sleep_for(std::max(poll, 1.0));
  }
  double backoff_streak = 0;
  while (!stop_) {
    if (queue_depth_ && options_.backoff_queue_depth > 0 &&
        queue_depth_() >= options_.backoff_queue_depth &&
        backoff_streak * 1000.0 < options_.max_backoff_ms) {
      const double b = options_.backoff_sleep_ms / 1000.0;
      sleep_for(b);
      backoff_streak += b;
      std::lock_guard<std::mutex> l(st.stats_mu);
      ++st.stats.backoffs;
      continue;
    }
    backoff_streak = 0;
    const auto t0 = Clock::now();
    bool worked = false;
    Status s = st.Step(&worked);
    const double busy = Seconds(t0, Clock::now());
    if (!s.ok()) {
      st.RecordError(s);
      sleep_for(poll);
      continue;
    }
    s = st.MaybePublish(publish_, false);
    if (!s.ok()) st.RecordError(s);
    if (worked) {
      throttle(busy);
    } else {
      idle_wait(poll);
    }
  }
  if (options_.publish_on_stop && st.prepared) {
    Status s = st.MaybePublish(publish_, true);
    if (!s.ok()) st.RecordError(s);
  }
  std::lock_guard<std::mutex> l(st.stats_mu);
  st.stats.running = false;
}

}  // namespace robocse
