// Publishing: how a model becomes the served version, and how served
// versions reach the store.
//
// A Publisher owns the SnapshotRegistry of a Store's served versions and
// everything that writes them: version numbers (never reused, even after
// a crash: the store's version floor), the serve-first swap the online
// trainer uses, the background persister with its cadence, and the
// retained window in the store. Readers (the query service) take
// snapshots from it and never write.
//
// Thread-safety: thread-safe. Publishers are serialised among themselves;
// readers never wait for them (a shared_ptr swap in the registry).
#pragma once

#include <atomic>
#include <condition_variable>
#include <cstdint>
#include <functional>
#include <memory>
#include <mutex>
#include <optional>
#include <thread>

#include "robocse/snapshot.h"
#include "robocse/status.h"
#include "robocse/store.h"

namespace robocse {

struct PublisherOptions {
  // Published versions kept for pinned requests: the `retain` newest in
  // memory and in the store (default 5), and in memory only, every version
  // published or pinned in the last retain_seconds (default 60), within
  // max_bytes (default 256 MiB). Each costs about (|E| + |R|) x dim x 4
  // bytes of memory.
  RetentionOptions retention;
  // Serve-first publishes (PublishServeFirst, the online trainer's) are
  // persisted at most once every persist_every_seconds: the first at once,
  // later ones when the period since the previous write is over, the
  // newest served version then being written and those it superseded
  // meanwhile served from memory only. This bounds the bytes written to one
  // snapshot (about (|E| + |R|) x dim x 4 bytes) per period. A restart
  // serves the newest persisted version and the trainer trains again on
  // what the log holds after it, so nothing acknowledged is lost; a crash
  // costs at most a period of training. FlushPersists (a clean stop) writes
  // the newest at once; Publish (restore, import) always writes before it
  // serves. 0: write each as soon as the previous write is done.
  // Default: 60.
  double persist_every_seconds = 60;
};

class Publisher {
 public:
  // Loads the newest snapshot persisted in `store` (the newest that
  // decodes: one that fails is skipped with a warning in the log and stays
  // in the store), so it is served at once, whatever the history's length;
  // the older persisted versions of the retained window are read back on
  // first use (Get, LoadWindow). `store` is not owned and must outlive the
  // Publisher. Fails only when a stored snapshot cannot be read at all
  // (IOError).
  static Result<std::unique_ptr<Publisher>> Open(Store* store, const PublisherOptions& options);
  // Stops the persister after its current write (a served version not yet
  // written stays unwritten: FlushPersists first for a clean stop) and
  // gives back the versions reserved but never served.
  ~Publisher();
  Publisher(const Publisher&) = delete;
  Publisher& operator=(const Publisher&) = delete;

  // Publishes `snapshot` as version latest + 1 (max of every version ever
  // persisted or published, plus one): persists it in the store with its
  // trained-through seq (clamped to the store's last seq), then swaps it in
  // as the latest, then deletes persisted versions beyond the retained
  // window. A snapshot whose meta().version differs is copied once with
  // the new version. Returns the version. On failure (IOError from the
  // store) nothing is published.
  // REQUIRES: snapshot != nullptr.
  Result<uint64_t> Publish(std::shared_ptr<const Snapshot> snapshot);

  // Serves `snapshot` at once as version latest + 1, as Publish does, and
  // persists it afterwards on the persister thread, so that the caller (the
  // online trainer) neither waits for the synced write nor delays the
  // newest model behind it. Persisting coalesces: when several served
  // versions wait, only the newest is written (the others are served from
  // memory while retained, and are not in the store). Before a version
  // beyond the store's snapshot_version_floor() is served the floor is
  // raised (one small synced write every kVersionReserve versions), so that
  // a version served and lost in a crash is never given to another
  // snapshot. Fails, serving nothing, only when raising the floor fails
  // (IOError). A failed persist is logged and counted (persist_failures());
  // the version stays served. The persister thread runs at nice + 10, below
  // the query workers. REQUIRES: snapshot != nullptr.
  Result<uint64_t> PublishServeFirst(std::shared_ptr<const Snapshot> snapshot);
  static constexpr uint64_t kVersionReserve = 16;

  // Fleet mode (robocse/fleet.h). `guard` is called with every version
  // about to be published (Publish, PublishServeFirst), under the publish
  // lock; when it fails, nothing is published and the call fails with its
  // Status. Empty: none (the default).
  void SetVersionGuard(std::function<Status(uint64_t version)> guard);
  // Later publishes get versions above `version`.
  void RaiseVersions(uint64_t version);
  // Serves `snapshot` as its own meta().version (another node's, fetched),
  // persisting it first as Publish does. InvalidArgument when that version
  // is not above every version published here; IOError as Publish.
  // REQUIRES: snapshot != nullptr.
  Status Install(std::shared_ptr<const Snapshot> snapshot);

  // Blocks until every snapshot handed to PublishServeFirst before the call
  // was persisted (or superseded by a newer one that was), without waiting
  // for persist_every_seconds. Returns the first persist error since the
  // previous Flush, OK if none.
  Status FlushPersists();
  // Persists that failed since Open.
  uint64_t persist_failures() const;
  // Snapshots published (Publish and PublishServeFirst) since Open.
  uint64_t publishes() const;

  // The latest published snapshot, or nullptr before the first.
  std::shared_ptr<const Snapshot> Latest() const;
  // Version `version` if retained in memory, else read back from the store
  // when it is persisted and older than the latest (after a restart);
  // UnknownVersion naming the retained versions otherwise, IOError when the
  // store cannot be read.
  Result<std::shared_ptr<const Snapshot>> Get(uint64_t version) const;
  // Reads back every persisted version of the retained window not in
  // memory, so the registry lists what it listed before a restart. Fails
  // only with IOError (a damaged version is skipped, as in Open).
  Status LoadWindow() const;
  const SnapshotRegistry& registry() const { return registry_; }
  Store* store() const { return store_; }

 private:
  Publisher(Store* store, const PublisherOptions& options);
  // Reads persisted version v back into the registry (as an older version);
  // NotFound when the store does not hold it, Corruption when it does not
  // decode. Takes load_mu_.
  Result<std::shared_ptr<const Snapshot>> LoadStored(uint64_t v) const;
  // Writes `snapshot` (version v = meta().version) into the store and
  // deletes persisted versions beyond the retained window. A version older
  // than one already persisted is skipped. Takes persist_mu_.
  Status Persist(const std::shared_ptr<const Snapshot>& snapshot);
  void PersisterLoop();

  // Constant after construction.
  Store* const store_;
  const PublisherOptions options_;

  mutable SnapshotRegistry registry_;
  mutable std::mutex load_mu_;  // serialises LoadStored

  std::mutex publish_mu_;
  // Guarded by publish_mu_: the highest version ever persisted or published,
  // and the store's version floor as last written.
  uint64_t max_version_ = 0;
  uint64_t version_floor_ = 0;
  std::function<Status(uint64_t)> version_guard_;

  std::atomic<uint64_t> publishes_{0};

  std::mutex persist_mu_;       // serialises snapshot writes and pruning
  uint64_t max_persisted_ = 0;  // guarded by persist_mu_

  // The persister (started by the first PublishServeFirst).
  mutable std::mutex queue_mu_;
  std::condition_variable queue_cv_;
  std::shared_ptr<const Snapshot> pending_;  // guarded by queue_mu_: newest not yet written
  bool writing_ = false;                     // guarded by queue_mu_
  bool stop_persister_ = false;              // guarded by queue_mu_
  uint32_t flush_waiters_ = 0;               // guarded by queue_mu_: FlushPersists in progress
  uint64_t persist_failures_ = 0;            // guarded by queue_mu_
  Status first_persist_error_;               // guarded by queue_mu_; since the last Flush
  std::thread persister_;
};

}  // namespace robocse
