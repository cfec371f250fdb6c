// The online trainer: follows the store's log, mixes fresh and replayed
// positives, grows the tables for new names and publishes snapshots.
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
#include "robocse/thread_priority.h"
#include "train/online_state.h"

namespace robocse {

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
  if (o.streaming_batch_size == 0) return Status::InvalidArgument("streaming_batch_size must be >= 1");
  if (o.min_batch_size == 0) return Status::InvalidArgument("min_batch_size must be >= 1");
  if (!(o.replay_ratio >= 0) || !(o.replay_ratio <= 1000)) {
    return Status::InvalidArgument("replay_ratio must be in [0, 1000]");
  }
  if (o.fresh_passes == 0) return Status::InvalidArgument("fresh_passes must be >= 1");
  if (!(o.idle_epochs >= 0) || !(o.idle_epochs <= 1e6)) {
    return Status::InvalidArgument("idle_epochs must be in [0, 1e6]");
  }
  if (!(o.catch_up_lag_seconds >= 0)) return Status::InvalidArgument("catch_up_lag_seconds must be >= 0");
  if (o.catch_up_candidates == kAutoCandidates) {
    return Status::InvalidArgument("catch_up_candidates must be a count (0: the steps' own)");
  }
  if (!(o.publish_every_seconds >= 0)) {
    return Status::InvalidArgument("publish_every_seconds must be >= 0");
  }
  if (!(o.publish_fresh_seconds >= 0)) return Status::InvalidArgument("publish_fresh_seconds must be >= 0");
  if (!(o.publish_spacing >= 0) || !std::isfinite(o.publish_spacing)) {
    return Status::InvalidArgument("publish_spacing must be a finite number >= 0");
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


// Reads one chunk of new log records into the backlog.
Status OnlineTrainer::State::ReadNew() {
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

// One step; *worked is false when nothing was pending.
Status OnlineTrainer::State::Step(bool* worked) {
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
  const Mix mix = MixBatch(start);
  if (batch.empty()) return Status::OK();
  const StepStats s = worker.Step(StepSgd(mix), &filter, batch.data(), batch.size(), &model, &adagrad);
  if (mix.first > 0) trained_through = mix.first_through;
  if (mix.consolidating) {
    consolidated += mix.replay;
  } else {
    changed_since_data = true;
  }
  updates_total += s.updates;
  changed = true;
  ++steps_since_publish;
  *worked = true;
  RecordStep(s, mix, start, Clock::now());
  if (!std::isfinite(s.loss)) {
    return Status::Internal("online training diverged (loss is not finite); lower the learning rate");
  }
  return Status::OK();
}

SgdOptions OnlineTrainer::State::StepSgd(const Mix& mix) const {
  SgdOptions o = opt.sgd;
  if (mix.catch_up && opt.catch_up_candidates > 0 && o.mode == TrainMode::kOneVsAll) {
    const uint32_t own = ResolveCandidates(o.candidates, model.num_entities());
    if (own > opt.catch_up_candidates) o.candidates = opt.catch_up_candidates;
  }
  return o;
}

size_t OnlineTrainer::State::StepSize(bool catch_up, bool streaming) const {
  const size_t hi = streaming ? std::min(opt.batch_size, opt.streaming_batch_size) : opt.batch_size;
  const size_t lo = std::min<size_t>(opt.min_batch_size, hi);
  if (catch_up || lo == hi) return hi;
  double owed = static_cast<double>(backlog.size() + pool.size());
  if (owed == 0) owed = ConsolidationOwed() / (1.0 + opt.replay_ratio);
  const double per_step = owed / static_cast<double>(OnlineTrainerOptions::kOwedPerStep);
  return per_step >= static_cast<double>(hi) ? hi : std::max(lo, static_cast<size_t>(per_step));
}

OnlineTrainer::State::Mix OnlineTrainer::State::MixBatch(Clock::time_point start) {
  Mix mix;
  bool catch_up = false;
  if (opt.catch_up_lag_seconds > 0 && !backlog.empty()) {
    Clock::time_point acked;
    if (AckTime(backlog.front().seq, &acked)) {
      catch_up = Seconds(acked, start) > opt.catch_up_lag_seconds;
    }
  }
  mix.catch_up = catch_up;
  const size_t step = StepSize(catch_up, Streaming(start));
  // First passes of the oldest fresh observations.
  batch.clear();
  const Triple* probe = nullptr;
  Triple probe_triple;
  while (!backlog.empty() && batch.size() < step) {
    if (backlog.front().probe && probe == nullptr) {
      probe_triple = backlog.front().x;
      probe = &probe_triple;
    }
    batch.push_back(backlog.front().x);
    mix.first_through = backlog.front().seq;
    backlog.pop_front();
    ++mix.first;
  }
  if (probe && opt.calibration_probes_per_second > 0 &&
      Seconds(last_probe, start) >=
          std::max(1.0 / opt.calibration_probes_per_second, last_probe_cost / kProbeShare)) {
    last_probe = start;
    const Model* served = last_published ? &last_published->model() : nullptr;
    if (on_thread && !probe_deferred && served && probe->h < served->num_entities() &&
        probe->t < served->num_entities() && probe->r < served->num_relations()) {
      // The served snapshot has not trained on it either (its seq is past
      // what that snapshot was trained through).
      probe_deferred = true;
      deferred_probe = *probe;
      deferred_probe_on = last_published;
      deferred_at = start;
    } else if (!on_thread) {
      const auto probe_start = Clock::now();
      Probe(*probe, model);
      last_probe_cost = Seconds(probe_start, Clock::now());
    }
  }
  // Further passes owed to recent observations.
  if (!catch_up) {
    while (!pool.empty() && batch.size() < step) {
      const size_t i = rng.Uniform(static_cast<uint32_t>(pool.size()));
      batch.push_back(pool[i].x);
      if (--pool[i].passes == 0) {
        pool[i] = pool.back();
        pool.pop_back();
      }
    }
  }
  if (opt.fresh_passes > 1) {
    for (size_t i = 0; i < mix.first; ++i) pool.push_back({batch[i], opt.fresh_passes - 1});
    while (pool.size() > opt.max_pool) {
      const size_t i = rng.Uniform(static_cast<uint32_t>(pool.size()));
      pool[i] = pool.back();
      pool.pop_back();
    }
  }
  // Replay of the history, or a replay-only consolidation step.
  mix.fresh = batch.size();
  mix.consolidating = mix.fresh == 0;
  if (!catch_up && opt.replay_ratio > 0 && store->last_seq() > 0) {
    const double want = mix.consolidating ? static_cast<double>(step) * (1.0 + opt.replay_ratio)
                                          : opt.replay_ratio * static_cast<double>(mix.fresh);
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
          ++mix.replay;
          break;
        }
      }
    }
  }
  for (size_t i = batch.size(); i > 1; --i) {
    std::swap(batch[i - 1], batch[rng.Uniform(static_cast<uint32_t>(i))]);
  }
  return mix;
}

void OnlineTrainer::State::RecordStep(const StepStats& s, const Mix& mix, Clock::time_point start,
                                      Clock::time_point end) {
  const double dt = Seconds(start, end);
  ++w_steps;
  w_updates += s.updates;
  w_loss += s.loss;
  w_fresh += mix.fresh;
  w_replay += mix.replay;
  std::lock_guard<std::mutex> l(stats_mu);
  ++stats.steps;
  if (mix.catch_up) ++stats.catch_up_steps;
  stats.sgd_updates += s.updates;
  stats.fresh_positives += mix.fresh;
  stats.first_pass_positives += mix.first;
  stats.replay_positives += mix.replay;
  if (mix.consolidating) stats.consolidation_positives += mix.replay;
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
}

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
  std::vector<double> lags;
  {
    // Only copies under the lock: NoteAck (on an observe reply's path) and
    // publishes wait for it.
    std::lock_guard<std::mutex> l(state_->ack_mu);
    // Oldest acknowledged observation not yet served, as of now.
    s.lag_seconds = state_->acks.empty() ? 0 : Seconds(state_->acks.front().when, Clock::now());
    lags = state_->lag_ring;
  }
  s.ack_to_served.samples = lags.size();
  if (!lags.empty()) {
    std::sort(lags.begin(), lags.end());
    auto at = [&](double q) {
      size_t i = static_cast<size_t>(std::ceil(q * static_cast<double>(lags.size())));
      return lags[std::min(lags.size() - 1, i == 0 ? 0 : i - 1)];
    };
    s.ack_to_served.p50_seconds = at(0.50);
    s.ack_to_served.p99_seconds = at(0.99);
    s.ack_to_served.max_seconds = lags.back();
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
  st.on_thread = false;
  st.probe_deferred = false;
  st.deferred_probe_on.reset();
  st.last_published.reset();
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
  // This thread and those it starts yield to the query workers.
  LowerThreadPriority(options_.nice);
  st.on_thread = true;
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
    st.MaybeRunDeferredProbe();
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
