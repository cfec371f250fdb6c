// The online trainer: calibration probes, snapshots of the model and
// publishing them (robocse/online.h).
#include <algorithm>
#include <cassert>
#include <cmath>
#include <ctime>
#include <limits>
#include <system_error>

#include "robocse/thread_priority.h"
#include "train/filtered_question.h"
#include "train/online_state.h"

namespace robocse {

// Scores a fresh observation on a model that has not trained on it yet
// (the trainer's, or a published snapshot's): its head and tail queries
// and its relation query as filtered questions, it and one corruption of
// it.
void OnlineTrainer::State::Probe(const Triple& x, const Model& m) {
  const size_t ne = m.num_entities(), nr = m.num_relations();
  probe_scores.resize(ne);
  m.ScoreTails(x.h, x.r, probe_scores.data());
  auto q = FilteredQuestion(&probe_scores, x.t, [&](uint32_t e) { return store->IsKnown({x.h, x.r, e}); });
  if (q) calibration_samples.AddEntityQuery(&probe_scores, q->first, q->second);
  probe_scores.resize(ne);
  m.ScoreHeads(x.r, x.t, probe_scores.data());
  q = FilteredQuestion(&probe_scores, x.h, [&](uint32_t e) { return store->IsKnown({e, x.r, x.t}); });
  if (q) calibration_samples.AddEntityQuery(&probe_scores, q->first, q->second);
  probe_scores.resize(nr);
  m.ScoreRelations(x.h, x.t, probe_scores.data());
  q = FilteredQuestion(&probe_scores, x.r, [&](uint32_t r) { return store->IsKnown({x.h, r, x.t}); });
  if (q) calibration_samples.AddRelationQuery(&probe_scores, q->first, q->second);
  calibration_samples.AddTriple(m.Score(x), true);
  Triple neg = x;
  (rng.Next() & 1 ? neg.h : neg.t) = rng.Uniform(static_cast<uint32_t>(ne));
  if (!store->IsKnown(neg)) calibration_samples.AddTriple(m.Score(neg), false);
  ++probes;
}

void OnlineTrainer::State::MaybeRunDeferredProbe() {
  if (!probe_deferred) return;
  const auto now = Clock::now();
  if ((!backlog.empty() || published_through < trained_through) &&
      Seconds(deferred_at, now) < kMaxProbeDeferSeconds) {
    return;
  }
  Probe(deferred_probe, deferred_probe_on->model());
  last_probe_cost = Seconds(now, Clock::now());
  probe_deferred = false;
  deferred_probe_on.reset();
}

// Refits the calibration when enough new probes came in (at most every
// kCalibrationRefitSeconds).
void OnlineTrainer::State::MaybeRefitCalibration(bool wait) {
  // Without on_thread (RunUntilCaughtUp) a fit left in flight by
  // the trainer thread is waited for too: the result must not depend on
  // timing.
  wait = wait || !on_thread;
  if (calibration_fit.valid()) {
    if (!wait && calibration_fit.wait_for(std::chrono::seconds(0)) != std::future_status::ready) return;
    calibration = calibration_fit.get();
  }
  if (probes < kMinCalibrationProbes || probes == probes_at_fit) return;
  const auto now = Clock::now();
  if (probes_at_fit > 0 && Seconds(last_fit, now) < kCalibrationRefitSeconds) return;
  probes_at_fit = probes;
  last_fit = now;
  if (!wait) {
    try {
      // Below the trainer: the fit has no deadline, a fresh observation has.
      calibration_fit = std::async(std::launch::async, [samples = calibration_samples, start = calibration] {
        LowerThreadPriority(kCalibrationFitNiceIncrement);
        return samples.Fit(start);
      });
      return;
    } catch (const std::system_error&) {
      // No thread to be had: fit in line.
    }
  }
  calibration = calibration_samples.Fit(calibration);
}

std::shared_ptr<const Snapshot> OnlineTrainer::State::BuildSnapshot(bool final) {
  SnapshotMeta meta;
  meta.version = next_version;
  meta.created_unix_ms = NowUnixMs();
  meta.trained_through_seq = trained_through;
  meta.training_steps = base_training_steps + updates_total;
  MaybeRefitCalibration(final);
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
  hp["min_batch_size"] = static_cast<double>(opt.min_batch_size);
  hp["replay_ratio"] = opt.replay_ratio;
  hp["replay_weighting"] = std::string(ReplayWeightingName(opt.replay_weighting));
  hp["fresh_passes"] = static_cast<double>(opt.fresh_passes);
  hp["initial_epochs"] = static_cast<double>(opt.initial.epochs);
  hp["seed"] = static_cast<double>(opt.seed);
  hp["init_scale"] = model.options().init_scale;
  const uint32_t d = model.dim();
  if (!adagrad_mean_taken || Seconds(adagrad_mean_at, Clock::now()) >= kAdaGradMeanSeconds) {
    AdaGradState& g = adagrad;
    adagrad_entity_mean = TableMean(g.entity_table(), g.num_entities() * d);
    adagrad_relation_mean = g.num_relations() ? TableMean(g.relation(0), g.num_relations() * d) : 0.0;
    adagrad_mean_at = Clock::now();
    adagrad_mean_taken = true;
  }
  hp["adagrad_entity_mean"] = adagrad_entity_mean;
  hp["adagrad_relation_mean"] = adagrad_relation_mean;
  // The mirror always has exactly the model's rows (CoverIds, Resume, InitialPass).
  assert(entities.size() == model.num_entities() && relations.size() == model.num_relations());
  return Snapshot::CopyOf(std::move(meta), entities, relations, model);
}

namespace {
// CPU seconds of the calling thread: what a publish takes from the trainer
// (a publish preempted by the query workers waits, and costs it nothing).
double ThreadCpuSeconds() {
  timespec ts{};
  if (clock_gettime(CLOCK_THREAD_CPUTIME_ID, &ts) != 0) return 0;
  return static_cast<double>(ts.tv_sec) + 1e-9 * static_cast<double>(ts.tv_nsec);
}
}  // namespace

// Publishes when due (or, with `force`, whenever the model changed).
Status OnlineTrainer::State::MaybePublish(const PublishFn& publish, bool force) {
  if (!changed || !prepared) return Status::OK();
  const auto now = Clock::now();
  const double since = Seconds(last_publish, now);
  // A publish copies the whole model, so on a large one neither cadence
  // comes sooner than publish_spacing x the last publish's own CPU time.
  const double spacing = opt.publish_spacing * last_publish_cost;
  bool due = force || (opt.publish_every_steps > 0 && steps_since_publish >= opt.publish_every_steps) ||
             (opt.publish_every_seconds > 0 && since >= std::max(opt.publish_every_seconds, spacing));
  if (!due && opt.publish_fresh_seconds > 0 &&
      since >= std::max(opt.publish_fresh_seconds, spacing)) {
    // An acknowledged observation the model has learnt waits to be served.
    std::lock_guard<std::mutex> l(ack_mu);
    due = !acks.empty() && acks.front().seq <= trained_through;
  }
  if (!due) return Status::OK();
  last_publish = now;
  const double cpu_start = ThreadCpuSeconds();
  std::shared_ptr<const Snapshot> snap = BuildSnapshot(force);
  const Seq through = trained_through;
  Result<uint64_t> version = publish ? publish(snap) : Result<uint64_t>(next_version);
  const auto done = Clock::now();
  last_publish_cost = ThreadCpuSeconds() - cpu_start;
  if (!version.ok()) return version.status().WithContext("publish");
  changed = false;
  steps_since_publish = 0;
  next_version = *version + 1;
  published_through = through;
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
  {
    std::lock_guard<std::mutex> l(stats_mu);
    ++stats.publishes;
    stats.last_publish_seconds = Seconds(now, done);
    stats.served_through_seq = through;
    stats.served_version = *version;
    stats.lag_seconds = oldest_unserved;
  }
  // For the deferred probes. What the previous one frees (it goes to the
  // spare tables) is freed once this one is served.
  if (on_thread) last_published = std::move(snap);
  return Status::OK();
}

}  // namespace robocse
