// The online trainer's state (robocse/online.h), shared by its sources:
// online.cc (the thread, reading the log, the step), online_prepare.cc
// (resume, first pass), online_growth.cc (rows for new entities),
// online_publish.cc (calibration probes, snapshots, publishing).
// Everything here is owned by the thread that trains, except what the
// mutexes guard.
#pragma once

#include <algorithm>
#include <chrono>
#include <cstdint>
#include <deque>
#include <functional>
#include <future>
#include <memory>
#include <mutex>
#include <random>
#include <unordered_map>
#include <vector>

#include "robocse/online.h"
#include "robocse/snapshot.h"
#include "robocse/store.h"

namespace robocse {
namespace online_detail {

using Clock = std::chrono::steady_clock;

inline double Seconds(Clock::time_point a, Clock::time_point b) {
  return std::chrono::duration<double>(b - a).count();
}

inline int64_t NowUnixMs() {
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

// Every publish takes it over the AdaGrad table (a publish's metadata):
// eight running sums, which the compiler vectorises, instead of one chain
// of dependent adds (over a 14.5k x 200 table that chain was a fifth of
// a publish's CPU time in a profile of the trainer).
inline double TableMean(const float* x, size_t n) {
  if (n == 0) return 0;
  double acc[8] = {};
  size_t i = 0;
  for (; i + 8 <= n; i += 8) {
    for (size_t k = 0; k < 8; ++k) acc[k] += x[i + k];
  }
  double s = 0;
  for (; i < n; ++i) s += x[i];
  for (double a : acc) s += a;
  return s / static_cast<double>(n);
}

constexpr size_t kMaxAckMarks = 200000;
// A calibration probe scores the whole entity table twice, so probes come
// at most calibration_probes_per_second and at least 1 / kProbeShare x the
// last probe's own time apart: they take at most this share of the trainer.
constexpr double kProbeShare = 0.05;
constexpr double kMaxProbeDeferSeconds = 1.0;
constexpr double kMeanNormSeconds = 1.0;
constexpr double kAdaGradMeanSeconds = 10.0;
constexpr size_t kLagWindow = 4096;

// Prequential calibration: the probes kept, the fewest that give a fit,
// and how often it is refitted.
constexpr size_t kCalibrationWindow = 1024;
constexpr uint64_t kMinCalibrationProbes = 64;
constexpr double kCalibrationRefitSeconds = 10.0;
// Nice levels below the trainer's of a background refit.
constexpr int kCalibrationFitNiceIncrement = 5;

}  // namespace online_detail
using namespace online_detail;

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
  double last_publish_cost = 0;  // CPU seconds the last publish took, snapshot built and handed over
  uint64_t next_version = 0;

  // Prequential calibration (online.h): fresh observations scored before
  // their first pass.
  CalibrationSamples calibration_samples{kCalibrationWindow};
  Calibration calibration;
  // On the trainer thread (false in RunUntilCaughtUp, whose results must
  // not depend on timing): the calibration is refitted on a thread of its
  // own (a fit over the window costs up to a few hundred ms of CPU, which a
  // fresh observation would otherwise wait for), at most one in flight;
  // probes are deferred (below); the mean entity norm a new entity's row
  // may be scaled to is reused for kMeanNormSeconds.
  bool on_thread = false;
  std::future<Calibration> calibration_fit;
  size_t probes_at_fit = 0;
  uint64_t probes = 0;
  std::vector<float> probe_scores;
  Clock::time_point last_probe{}, last_fit{};
  double last_probe_cost = 0;  // seconds the last probe took
  // The trainer thread defers a probe off the path of the batch it comes
  // with: it scores the observation on the newest published snapshot
  // (which has not trained on it) once that batch is served, or after
  // kMaxProbeDeferSeconds. RunUntilCaughtUp probes in line, on the model.
  std::shared_ptr<const Snapshot> last_published;
  bool probe_deferred = false;
  Triple deferred_probe{};
  std::shared_ptr<const Snapshot> deferred_probe_on;
  Clock::time_point deferred_at{};
  Seq published_through = 0;
  double mean_norm = 0;  // MeanEntityNorm's last result, on the trainer thread
  Clock::time_point mean_norm_at{};
  bool mean_norm_taken = false;

  // The AdaGrad tables' means a snapshot records (resume fills the
  // accumulators with them), taken at most every kAdaGradMeanSeconds:
  // over a large table they cost a publish more than its metadata is worth.
  double adagrad_entity_mean = 0, adagrad_relation_mean = 0;
  Clock::time_point adagrad_mean_at{};
  bool adagrad_mean_taken = false;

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
  Clock::time_point last_ack{};  // of the newest mark
  std::vector<double> lag_ring;
  size_t lag_next = 0;

  void NoteAck(Seq seq, Clock::time_point when) {
    std::lock_guard<std::mutex> l(ack_mu);
    if (seq <= ack_high) return;
    ack_high = seq;
    last_ack = when;
    acks.push_back({seq, when});
    if (acks.size() > kMaxAckMarks) acks.pop_front();
  }

  // Observations are streaming in: catch-up is on and one was acknowledged
  // (or first seen) within the last second.
  bool Streaming(Clock::time_point now) {
    if (opt.catch_up_lag_seconds <= 0) return false;
    std::lock_guard<std::mutex> l(ack_mu);
    return ack_high > 0 && now - last_ack < std::chrono::seconds(1);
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
    // The store's vocabularies cover every id of its log up to last_seq();
    // only the names past the mirror's are copied.
    store->ExtendEntities(&entities);
    store->ExtendRelations(&relations);
    GrowTo(entities.size(), relations.size());
  }

  // The mean norm of the trained rows (on the trainer thread, at most
  // kMeanNormSeconds old: a scan of the whole table per batch of new names
  // would be in that batch's way).
  double MeanEntityNorm();

  // Initialises the rows of the entities first seen in `xs` (see online.h).
  void InitNewEntities(const std::vector<Triple>& xs);

  // Reads what the log holds of [from, through] into *out, building the
  // neighbour index; the unique triples stand in once for folded records.
  Status ScanLog(Seq from, Seq through, std::vector<Triple>* out);

  Status Resume(const Snapshot& snap);

  // The first full pass; `pace` (may be empty) runs after each epoch with
  // its duration and returns false to stop early.
  Status InitialPass(const std::function<bool(double)>& pace);

  Status Prepare(const std::function<bool(double)>& pace);

  // Reads one chunk of new log records into the backlog.
  Status ReadNew();

  // Replay-only positives still to draw before the trainer idles.
  double ConsolidationOwed() const {
    if (opt.idle_epochs <= 0 || opt.replay_ratio <= 0 || !changed_since_data) return 0;
    const double history = opt.replay_weighting == ReplayWeighting::kByUniqueTriple
                               ? static_cast<double>(store->num_unique_triples())
                               : static_cast<double>(store->last_seq());
    return std::max(0.0, opt.idle_epochs * history - static_cast<double>(consolidated));
  }
  bool ConsolidationDue() const { return ConsolidationOwed() > 0; }
  // Fresh positives of the next step (OnlineTrainerOptions::min_batch_size).
  size_t StepSize(bool catch_up, bool streaming) const;
  bool Idle() const { return backlog.empty() && pool.empty() && !ConsolidationDue(); }
  bool CaughtUp() const { return Idle() && next_read > store->last_seq(); }

  // One step; *worked is false when nothing was pending.
  Status Step(bool* worked);
  // What a step's batch holds: `first` first passes (through seq
  // first_through), `fresh` positives of recent observations in all (first
  // and further passes), `replay` replayed ones; consolidating: replay only.
  struct Mix {
    size_t first = 0, fresh = 0, replay = 0;
    Seq first_through = 0;
    bool consolidating = false;
    bool catch_up = false;  // first passes only (catch_up_lag_seconds)
  };
  // Fills `batch` for one step: first passes, owed passes, replay, shuffled.
  Mix MixBatch(Clock::time_point start);
  // The step's loss: opt.sgd, with catch_up_candidates for a catch-up
  // step whose candidates are sampled.
  SgdOptions StepSgd(const Mix& mix) const;
  // The step's figures into the rate window and the stats.
  void RecordStep(const StepStats& s, const Mix& mix, Clock::time_point start, Clock::time_point end);

  // Scores a fresh observation the model has not trained on yet: its head
  // and tail queries, its relation query, it and one corruption of it.
  void Probe(const Triple& x, const Model& on);
  // Runs a deferred probe once no trained observation waits to be served
  // (or it has waited kMaxProbeDeferSeconds).
  void MaybeRunDeferredProbe();

  // Refits the calibration when enough new probes came in (at most every
  // kCalibrationRefitSeconds); in the background with on_thread,
  // its result taken by the first call after it is ready (or, with `wait`
  // or without on_thread, waited for, and the refit then made in
  // line).
  void MaybeRefitCalibration(bool wait);

  std::shared_ptr<const Snapshot> BuildSnapshot(bool final);

  // Publishes when due (or, with `force`, whenever the model changed).
  Status MaybePublish(const PublishFn& publish, bool force);
};

}  // namespace robocse
