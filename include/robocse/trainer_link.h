// The online trainer of a running daemon, over its whole life: started on
// the newest served snapshot, told of every acknowledged batch, stopped and
// restarted around a restore (so it never publishes its own model over the
// restored one), and its figures summed over every trainer it ran.
//
// The trainer publishes downward, through the Publisher
// (robocse/publisher.h) with PublishServeFirst; the daemon calls the
// link's methods from the query service's hooks.
//
// Thread-safety: thread-safe.
#pragma once

#include <atomic>
#include <chrono>
#include <functional>
#include <memory>
#include <mutex>

#include "robocse/online.h"
#include "robocse/publisher.h"
#include "robocse/status.h"
#include "robocse/store.h"

namespace robocse {

class TrainerLink {
 public:
  // `store` and `publisher` are not owned and must outlive the link.
  // `queue_depth` (may be empty) reports the requests waiting for the
  // server, so the trainer backs off while they queue.
  TrainerLink(OnlineTrainerOptions options, Store* store, Publisher* publisher,
              OnlineTrainer::QueueDepthFn queue_depth = {});
  // Stop().
  ~TrainerLink();
  TrainerLink(const TrainerLink&) = delete;
  TrainerLink& operator=(const TrainerLink&) = delete;

  // Starts a trainer resuming from the publisher's latest snapshot (or a
  // first pass over the store, or waiting for observations).
  Status Start();
  // Stops the trainer; it publishes its model's last state first.
  void Stop();

  // An observe batch was acknowledged (durable), with its last seq.
  void NoteAcknowledged(Seq last_seq);
  // A restored snapshot is about to be published: the trainer stops without
  // publishing. Then AfterRestore with what was published (nullptr when
  // publishing failed): a new trainer resumes from it (or from the latest).
  void BeforeRestore();
  void AfterRestore(std::shared_ptr<const Snapshot> published);

  // The trainer's figures, its counters cumulative over every trainer this
  // link ran (a restore replaces the trainer).
  OnlineStats Totals();

 private:
  // REQUIRES: mu_ held.
  Status StartLocked(std::shared_ptr<const Snapshot> resume_from);

  const OnlineTrainerOptions options_;
  Store* const store_;
  Publisher* const publisher_;
  const OnlineTrainer::QueueDepthFn queue_depth_;
  std::mutex mu_;
  // Guarded by mu_.
  std::unique_ptr<OnlineTrainer> trainer_;
  OnlineStats paused_stats_;
  OnlineStats retired_;  // counters of the trainers replaced by restores
  bool restoring_ = false;
  // Set when the current trainer is stopped for a restore.
  std::shared_ptr<std::atomic<bool>> discard_publishes_ = std::make_shared<std::atomic<bool>>(false);
};

}  // namespace robocse
