#include "robocse/trainer_link.h"

#include <spdlog/spdlog.h>

namespace robocse {
namespace {

// The cumulative fields of OnlineStats (those counted since construction).
template <typename Fn>
void ForEachCounter(OnlineStats& a, const OnlineStats& b, Fn fn) {
  fn(a.steps, b.steps);
  fn(a.catch_up_steps, b.catch_up_steps);
  fn(a.sgd_updates, b.sgd_updates);
  fn(a.fresh_positives, b.fresh_positives);
  fn(a.first_pass_positives, b.first_pass_positives);
  fn(a.replay_positives, b.replay_positives);
  fn(a.consolidation_positives, b.consolidation_positives);
  fn(a.train_seconds, b.train_seconds);
  fn(a.publishes, b.publishes);
  fn(a.new_entities, b.new_entities);
  fn(a.neighbour_inits, b.neighbour_inits);
  fn(a.backoffs, b.backoffs);
  fn(a.throttled_seconds, b.throttled_seconds);
  fn(a.errors, b.errors);
}
void AddCounters(const OnlineStats& from, OnlineStats* to) {
  ForEachCounter(*to, from, [](auto& a, const auto& b) { a += b; });
}
void ZeroCounters(OnlineStats* t) {
  ForEachCounter(*t, *t, [](auto& a, const auto&) { a = {}; });
}

}  // namespace

TrainerLink::TrainerLink(OnlineTrainerOptions options, Store* store, Publisher* publisher,
                         OnlineTrainer::QueueDepthFn queue_depth)
    : options_(std::move(options)), store_(store), publisher_(publisher), queue_depth_(std::move(queue_depth)) {}

TrainerLink::~TrainerLink() { Stop(); }

Status TrainerLink::Start() {
  std::lock_guard<std::mutex> lock(mu_);
  return StartLocked(publisher_->Latest());
}

void TrainerLink::Stop() {
  std::lock_guard<std::mutex> lock(mu_);
  if (trainer_) trainer_->Stop();
}

void TrainerLink::NoteAcknowledged(Seq last_seq) {
  std::lock_guard<std::mutex> lock(mu_);
  if (trainer_) trainer_->NoteAcknowledged(last_seq);
}

void TrainerLink::BeforeRestore() {
  std::lock_guard<std::mutex> lock(mu_);
  if (!trainer_) return;
  // Stop without publishing: the restored model replaces this one (the
  // trainer would publish on stop, as it does at shutdown).
  discard_publishes_->store(true);
  paused_stats_ = trainer_->Stats();
  AddCounters(paused_stats_, &retired_);
  trainer_.reset();
  paused_stats_.running = false;
  restoring_ = true;
}

void TrainerLink::AfterRestore(std::shared_ptr<const Snapshot> published) {
  std::lock_guard<std::mutex> lock(mu_);
  if (!restoring_) return;
  restoring_ = false;
  Status s = StartLocked(published ? std::move(published) : publisher_->Latest());
  if (!s.ok()) spdlog::error("the trainer did not restart after the restore: {}", s.ToString());
}

OnlineStats TrainerLink::Totals() {
  std::lock_guard<std::mutex> lock(mu_);
  OnlineStats t = trainer_ ? trainer_->Stats() : paused_stats_;
  if (!trainer_) ZeroCounters(&t);  // paused_stats_'s counters are in retired_
  AddCounters(retired_, &t);
  return t;
}

Status TrainerLink::StartLocked(std::shared_ptr<const Snapshot> resume_from) {
  if (resume_from) {
    spdlog::info("training online from snapshot {} (trained through seq {})", resume_from->meta().version,
                 resume_from->meta().trained_through_seq);
  } else if (store_->last_seq() > 0) {
    spdlog::info("no model yet: a first training pass over {} observations ({} entities, {} relations)",
                 store_->last_seq(), store_->num_entities(), store_->num_relations());
  }
  // The first publication of each trainer, and one a minute after it, go to
  // the log at info level; the rest at debug.
  auto last_logged = std::make_shared<std::chrono::steady_clock::time_point>();
  discard_publishes_ = std::make_shared<std::atomic<bool>>(false);
  auto publish = [publisher = publisher_, last_logged,
                  discard = discard_publishes_](std::shared_ptr<const Snapshot> snap) -> Result<uint64_t> {
    if (discard->load()) return Status::NotReady("the trainer stopped for a restore; its model is not published");
    const size_t entities = snap->entities().size(), relations = snap->relations().size();
    const Seq through = snap->meta().trained_through_seq;
    Result<uint64_t> v = publisher->PublishServeFirst(std::move(snap));
    const auto now = std::chrono::steady_clock::now();
    if (v.ok() && (last_logged->time_since_epoch().count() == 0 || now - *last_logged > std::chrono::minutes(1))) {
      *last_logged = now;
      spdlog::info("published snapshot {} ({} entities, {} relations, trained through seq {})", *v, entities,
                   relations, through);
    }
    return v;
  };
  trainer_ = std::make_unique<OnlineTrainer>(store_, options_, publish, std::move(resume_from), queue_depth_);
  return trainer_->Start();
}

}  // namespace robocse
