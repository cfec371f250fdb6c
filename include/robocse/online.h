// Online training: the trainer that follows a Store's observation log while
// the daemon serves, and publishes new snapshots as it learns.
//
// Every step mixes fresh observations with replayed old ones:
//   - fresh: observations read from the log (ReadLog, ascending seq). A new
//     observation gets its first pass before anything else ("first pass";
//     once every observation up to seq s had it, s is the trained-through
//     seq), then `fresh_passes - 1` further passes in later steps, drawn at
//     random from the pool of recent observations still owed passes;
//   - replay: `replay_ratio` positives per fresh one, drawn from the whole
//     history in the store (Store::SampleObservation or SampleUniqueTriple);
// and the positives of a step go through SgdWorker::Step with negatives
// filtered against every observed triple (Store::IsKnown), as offline
// training does. AdaGrad state is carried from step to step.
//
// New entities and relations grow the tables (and the AdaGrad state, new
// rows at zero) when their first observation is read. A new entity's vector
// starts as the mean of its relation-typed neighbours already trained: for
// an observation (e, r, t) the other known heads of (?, r, t), for (h, r, e)
// the other known tails of (h, r, ?); without such neighbours it starts
// along W_r v_t (resp. v_h^T W_r), the direction that scores the
// observation highest, scaled to the mean entity norm; without a trained
// partner at all, at random. Its first observations are trained in the same
// step, so it is answerable from the first snapshot published after it was
// read.
//
// Start-up: with a snapshot to resume from, the model continues from it and
// reads the log from its trained-through seq + 1 (entities are matched by
// name, so a snapshot restored from another daemon is also usable). Without
// one, when the store already holds observations, a full offline-quality
// pass (initial.epochs epochs over the whole log) runs before the first
// publish. The AdaGrad accumulators are not in the snapshot; on resume every
// accumulator starts at the per-table mean that the snapshot's
// hyperparameters record ("adagrad_entity_mean", "adagrad_relation_mean").
//
// Publishing: every publish_every_steps steps or publish_every_seconds
// seconds, or publish_fresh_seconds after the last publish when the model
// learnt an acknowledged observation no served snapshot holds, when the
// model changed, the trainer builds an immutable Snapshot
// (copies of the parameters and vocabularies) and hands it to the publish
// callback, which serves and persists it (Publisher::PublishServeFirst in
// robocse/publisher.h, through TrainerLink in robocse/trainer_link.h).
//
// Serving first: in the trainer thread (Start), each step is followed by a
// sleep that keeps the thread's duty cycle at cpu_share, and no step starts
// while the queue-depth callback reports at least backoff_queue_depth
// waiting requests (for at most max_backoff_ms at a time).
//
// Thread-safety: OnlineTrainer is thread-safe: Stats() and
// NoteAcknowledged() may be called from any thread at any time; Start(),
// Stop() and RunUntilCaughtUp() from one controlling thread.
#pragma once

#include <atomic>
#include <condition_variable>
#include <cstddef>
#include <cstdint>
#include <functional>
#include <memory>
#include <mutex>
#include <string>
#include <string_view>
#include <thread>

#include "robocse/eval.h"
#include "robocse/model.h"
#include "robocse/status.h"
#include "robocse/train.h"
#include "robocse/triples.h"

namespace robocse {

class Snapshot;
class Store;

// How replayed positives are drawn from the history.
enum class ReplayWeighting : uint8_t {
  kByObservation = 0,   // a triple with probability count / observations
  kByUniqueTriple = 1,  // every distinct triple equally
};
std::string_view ReplayWeightingName(ReplayWeighting w);  // "observation", "unique"
Result<ReplayWeighting> ParseReplayWeighting(std::string_view name);

// Epochs of the daemon's first pass over a store that has observations but
// no model (no validation set to stop it early).
inline constexpr uint32_t kInitialPassEpochs = 50;
TrainOptions DefaultInitialPass();
SgdOptions DefaultOnlineSgd();

struct OnlineTrainerOptions {
  // The first full pass (no model yet, data in the store) and the model
  // created for it: initial.model (kind, dim, init_scale), initial.sgd,
  // initial.epochs, initial.batch_size, initial.threads (Hogwild) and
  // initial.seed are used; its validation fields are not (the daemon has
  // no validation set: the pass runs all its epochs, or stops at
  // initial.time_limit_seconds). Default: the default recipe
  // (TrainOptions defaults: ANALOGY, d = 200, reciprocal relations,
  // 1-vs-all + N3 + relation prediction) for kInitialPassEpochs epochs,
  // 1 thread.
  TrainOptions initial = DefaultInitialPass();

  // Hyperparameters of the online steps. Default: the default recipe's
  // loss (SgdOptions defaults: 1-vs-all, N3 0.05, relation prediction
  // 0.25, lr 0.1) with a sampled softmax over kAutoSampledCandidates
  // shared candidates (every entity on graphs that small), so a step costs
  // the same whatever the graph's size. TrainMode::kNegativeSampling is the
  // 2019 recipe's step.
  SgdOptions sgd = DefaultOnlineSgd();

  // Fresh positives per step, at most. Default: 256. Larger steps amortise
  // sampling; smaller ones publish fresher models under load.
  uint32_t batch_size = 256;

  // Fresh positives per step, at most, while observations stream in (catch
  // up on, catch_up_lag_seconds > 0, and an observation acknowledged within
  // the last second); at most batch_size. A shorter step lets a new
  // observation start its first pass, and a publish come, that much
  // sooner. The experiments' runners turn catch-up off, so their steps are
  // batch_size. Default: 128 (bench_freshness: docs/benchmarks.md).
  uint32_t streaming_batch_size = 128;

  // Steps that adapt to what is owed: a step takes 1/kOwedPerStep of the
  // observations still owed passes (backlog plus pool; for a consolidation
  // step, its remaining replay draws over 1 + replay_ratio), within
  // [min(min_batch_size, batch_size), batch_size]. A burst of a few hundred
  // observations on a trained model is then learnt in many small AdaGrad
  // steps, which learn it better for the same updates (robocse-thor-u by
  // relation, docs/continual.md); a model streamed from nothing learns
  // worse with them (its last observations in tiny steps). Default: 256,
  // with batch_size every step batch_size.
  uint32_t min_batch_size = 256;
  static constexpr size_t kOwedPerStep = 8;

  // Replayed positives per fresh one (stochastically rounded per step).
  // 0 is plain fine-tuning, which forgets. Default: 2 (docs/continual.md).
  double replay_ratio = 2.0;

  // Replay by observation (frequent triples more often) or by unique triple.
  // Default: kByObservation (the offline trainer's weighting).
  ReplayWeighting replay_weighting = ReplayWeighting::kByObservation;

  // Passes each fresh observation gets (its first plus fresh_passes - 1
  // later ones, at random among the recent observations still owed).
  // Default: 10 (on LKGE's growing graphs 10 and 20 passes reach the same
  // MRR within 0.001, and 10 costs under a third of retraining's updates:
  // docs/continual.md). More costs proportionally more.
  uint32_t fresh_passes = 10;

  // Consolidation: once no fresh observation is pending, replay-only steps
  // (batch_size x (1 + replay_ratio) replayed positives each) continue
  // until they have drawn idle_epochs x the history's size (observations,
  // or unique triples under kByUniqueTriple) positives since the last fresh
  // observation; then the trainer idles and the model stops changing.
  // Needs replay_ratio > 0. 0 disables. Default: 5.
  double idle_epochs = 5.0;

  // The most observations owed further passes; beyond it owed passes are
  // dropped at random (the observations remain in replay). Bounds memory
  // and the work owed after a burst. Default: 1,000,000.
  size_t max_pool = 1000000;

  // When the oldest acknowledged observation not yet trained on is older
  // than this, steps do first passes only (no replay, no further passes)
  // until the backlog is cleared, so freshness holds under a burst and a
  // steady stream: first passes come before owed passes and replay, which
  // get the time the stream leaves. 0 disables. Default: 0.01 s (with
  // 0.1 s, a step of owed passes and replay started while a batch arrived
  // and the batch then waited for it: bench_freshness, docs/benchmarks.md).
  double catch_up_lag_seconds = 0.01;

  // Sampled candidates of a catch-up step's softmax, when the steps sample
  // theirs (sgd.candidates, resolved for the model's size, above this):
  // a first pass then costs a fraction of a full step, so the trainer
  // clears a backlog several times faster, and the observations' later
  // passes (fresh_passes - 1) use the steps' own candidates. 0: the steps'
  // own. Ignored on graphs small enough for every entity to be a candidate.
  // Default: 512 (bench_freshness: docs/benchmarks.md).
  uint32_t catch_up_candidates = 512;

  // Publish after this many steps since the last publish (0: no step
  // cadence), or this many seconds (0: no time cadence), when the model
  // changed; the time cadence waits at least publish_spacing x the last
  // publish's own CPU time, as below. Default: 0 steps, 0.5 s.
  uint64_t publish_every_steps = 0;
  double publish_every_seconds = 0.5;
  // Sooner when the model has trained on an acknowledged observation that
  // no served snapshot holds yet: this many seconds after the last publish,
  // and at least publish_spacing x the last publish's own CPU time after it.
  // 0: fresh data waits for publish_every_seconds too. Default: 0.02 s (on
  // a large model the spacing rule sets the cadence).
  double publish_fresh_seconds = 0.02;

  // A publish copies the whole model (about 10 ms of CPU at 14.5k
  // entities, d = 200; 20 ms at 60k), so no publish comes sooner than this
  // many times the last one's CPU time after it: publishing then takes at
  // most 1 / (1 + publish_spacing) of the trainer. Smaller serves
  // acknowledged observations sooner and leaves the trainer less time to
  // learn. 0: no such floor. Default: 2 (bench_freshness on the 14.5k-entity
  // graph: ack -> served p99 0.16 s against 0.19-0.26 s with 4;
  // docs/benchmarks.md).
  double publish_spacing = 2.0;

  // Publish (when changed) at Stop(), so a restart resumes from the newest
  // state. Default: true.
  bool publish_on_stop = true;

  // Trainer thread: fraction of wall time spent stepping, in (0, 1]; after
  // a step of t seconds it sleeps t (1 - cpu_share) / cpu_share. Ignored by
  // RunUntilCaughtUp. Default: 1 (no pacing sleeps). At `nice` 10 the
  // query workers already get the larger share of the cores; a duty cycle
  // below 1 makes the trainer sleep and wake thousands of times a second,
  // and a thread waking from a sleep is credited by the scheduler and
  // preempts the workers: bench_freshness measured query p99
  // under streaming at 4 ms with 0.5 against 1.6 ms with 1 (idle: 2 ms).
  // Below 1 it caps the trainer's CPU use on a machine shared with other
  // work.
  double cpu_share = 1.0;

  // Trainer thread (and the threads of its initial pass): the nice value
  // it runs at, 0..19 (Linux: per thread). The query workers then get the
  // larger share of the cores while both are busy, and the trainer the
  // cores serving leaves idle (that a worker that wakes gets a core soon
  // is the time slice of robocse/thread_priority.h). 0 keeps the process's
  // own priority. Ignored by RunUntilCaughtUp. Default: 10.
  int nice = 10;

  // Trainer thread: no step starts while queue_depth() >= this (0: never
  // back off); it sleeps backoff_sleep_ms and asks again, for at most
  // max_backoff_ms in a row, then does one step anyway so training never
  // stops entirely. Default: 4 requests, 2 ms, 250 ms.
  size_t backoff_queue_depth = 4;
  uint32_t backoff_sleep_ms = 2;
  uint32_t max_backoff_ms = 250;

  // Trainer thread: how often the log is polled for new observations when
  // idle (NoteAcknowledged wakes it at once). Default: 10 ms.
  uint32_t poll_interval_ms = 10;

  // Log records read per ReadLog call. Default: 65536.
  size_t read_chunk = 65536;

  // Calibration of the published probabilities (robocse/eval.h
  // CalibrationSamples): at most this many fresh observations a second are
  // scored on a model that has not trained on them (a head, a tail and a
  // relation query, and the triple against one corruption): by
  // RunUntilCaughtUp on its model before their first pass; by the trainer
  // thread on the newest snapshot it had published when their step began,
  // once their batch is served (or a second later), so that a probe's two
  // scans of the table are not in a fresh batch's way. The most recent
  // 1,024 are kept, and
  // the temperatures and the score op's Platt map refitted from them every
  // 10 s once 64 have come in (by the trainer thread on a thread of its
  // own, below the trainer's priority: a fit costs up to 0.3 s of CPU, and
  // a fresh observation would wait for it; the next publish after it ends
  // takes its result, the publish at Stop waits for it; RunUntilCaughtUp
  // refits in line); the initial pass's model and a model that
  // has seen none keep the calibration they had (unfitted at first). A
  // probe is a triple's first observation between entities the model
  // already knew. Each costs two scans of the entity table, so probes also
  // come at least 20x the last one's own time apart (at most 5 % of the
  // trainer: on a large table, fewer than this rate). 0 turns probing off.
  // Default: 20.
  double calibration_probes_per_second = 20.0;

  // Neighbours averaged to initialise a new entity. Default: 32.
  uint32_t max_init_neighbours = 32;

  // Seeds replay sampling, the new rows and the SGD worker. Default: 1.
  uint64_t seed = 1;
};

// OK when the options are usable, else InvalidArgument saying why.
Status ValidateOnlineTrainerOptions(const OnlineTrainerOptions& options);

// Ack-to-served latency percentiles over the most recent samples.
struct LagPercentiles {
  uint64_t samples = 0;  // in the window
  double p50_seconds = 0, p99_seconds = 0, max_seconds = 0;
};

struct OnlineStats {
  bool running = false;             // the trainer thread is alive
  bool prepared = false;            // the model is ready (resumed, first pass done, or empty store)
  bool initial_pass_done = false;   // a full pass ran (this process)
  double initial_pass_seconds = 0;
  uint64_t initial_pass_updates = 0;

  // Cumulative, since construction (the initial pass excluded).
  uint64_t steps = 0;
  uint64_t catch_up_steps = 0;      // of them, first passes only (catch_up_lag_seconds)
  uint64_t sgd_updates = 0;         // triples (positive or negative) stepped
  uint64_t fresh_positives = 0;     // first passes + further passes
  uint64_t first_pass_positives = 0;
  uint64_t replay_positives = 0;   // consolidation included
  uint64_t consolidation_positives = 0;
  double train_seconds = 0;         // wall time inside steps
  // Recent (exponentially smoothed over about 2 s of steps).
  double steps_per_second = 0;
  double updates_per_second = 0;
  double loss = 0;                  // mean loss per update
  double fresh_fraction = 0;        // fresh / (fresh + replay) positives

  Seq last_seq = 0;                 // the store's newest acknowledged seq
  Seq read_through_seq = 0;         // newest seq read from the log
  Seq trained_through_seq = 0;      // every seq <= this had its first pass
  Seq served_through_seq = 0;       // trained-through seq of the newest publish
  uint64_t served_version = 0;      // version the publish callback returned
  uint64_t lag_observations = 0;    // last_seq - served_through_seq
  double lag_seconds = 0;           // age of the oldest acknowledged observation not yet served
  LagPercentiles ack_to_served;     // per acknowledgement, over the last 4096

  uint64_t publishes = 0;
  double last_publish_seconds = 0;  // time the last publish callback took
  uint64_t entities = 0, relations = 0;  // rows of the live model
  uint64_t new_entities = 0;        // rows added online
  uint64_t neighbour_inits = 0;     // of them, initialised from neighbours
  bool caught_up = false;           // nothing pending: no backlog, no owed passes, consolidated
  uint64_t pool = 0;                // observations still owed further passes
  uint64_t backlog = 0;             // observations read, first pass pending
  uint64_t backoffs = 0;            // sleeps for a deep query queue
  double throttled_seconds = 0;     // slept for cpu_share
  uint64_t errors = 0;
  std::string last_error;           // empty when none
};

class OnlineTrainer {
 public:
  using PublishFn = std::function<Result<uint64_t>(std::shared_ptr<const Snapshot>)>;
  using QueueDepthFn = std::function<size_t()>;

  // `store` is not owned and must outlive the trainer. `publish` persists
  // and serves a snapshot and returns its version (Publisher); it is
  // called on the trainer's thread (or RunUntilCaughtUp's caller).
  // `resume_from` (may be null): the newest served snapshot. `queue_depth`
  // (may be empty): the requests waiting to be served.
  // Nothing runs until Start() or RunUntilCaughtUp().
  OnlineTrainer(Store* store, OnlineTrainerOptions options, PublishFn publish,
                std::shared_ptr<const Snapshot> resume_from = nullptr,
                QueueDepthFn queue_depth = {});
  OnlineTrainer(const OnlineTrainer&) = delete;
  OnlineTrainer& operator=(const OnlineTrainer&) = delete;
  // Stop().
  ~OnlineTrainer();

  // Validates the options, then starts the trainer thread, which prepares
  // the model (resume or initial pass) and then follows the log until
  // Stop(). InvalidArgument for bad options, NotReady when already started.
  // Errors inside the thread (a log read, a publish) are counted in Stats()
  // and retried; they never end the process.
  Status Start();

  // Stops the thread and joins it, publishing first when publish_on_stop
  // and the model changed since the last publish. Idempotent.
  void Stop();

  // On the calling thread, without pacing: prepares the model if not yet
  // done, trains until every observation up to the store's last_seq() (as
  // of each check) had all its passes, then publishes when the model
  // changed. `max_steps` bounds the steps (0: no bound). Returns the first
  // error (log read, publish, bad options). REQUIRES: not Start()ed.
  Status RunUntilCaughtUp(uint64_t max_steps = 0);

  // Tells the trainer that observations up to `seq` were acknowledged now;
  // the ack-to-served lag is measured from this moment (otherwise from the
  // moment the trainer first saw them in the store), and the trainer wakes.
  void NoteAcknowledged(Seq seq);

  OnlineStats Stats() const;

  const OnlineTrainerOptions& options() const { return options_; }

 private:
  struct State;
  void ThreadMain();

  // Constant after construction.
  Store* const store_;
  const OnlineTrainerOptions options_;
  const PublishFn publish_;
  const QueueDepthFn queue_depth_;

  // The model, optimizer and pools; used by one thread at a time (the
  // trainer thread, or the caller of RunUntilCaughtUp).
  std::unique_ptr<State> state_;

  std::mutex thread_mu_;  // Start / Stop
  std::thread thread_;
  std::atomic<bool> stop_{false};
  std::mutex wake_mu_;
  std::condition_variable wake_cv_;
  bool wake_ = false;  // guarded by wake_mu_: NoteAcknowledged since the last idle wait
};

}  // namespace robocse
