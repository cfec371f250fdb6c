#include "robocse/publisher.h"

#include <spdlog/spdlog.h>

#include <algorithm>
#include <cassert>
#include <chrono>
#include <set>
#include <string>
#include <vector>

#include "robocse/thread_priority.h"

namespace robocse {
namespace {

std::shared_ptr<const Snapshot> WithVersion(const Snapshot& s, uint64_t version) {
  SnapshotMeta meta = s.meta();
  meta.version = version;
  return std::make_shared<const Snapshot>(meta, s.entities(), s.relations(), s.model());
}

// The index of the oldest persisted version of the retained window (the
// `retain` newest of `versions`, oldest first).
size_t WindowStart(const std::vector<uint64_t>& versions, size_t retain) {
  return versions.size() > retain ? versions.size() - retain : 0;
}

}  // namespace

Publisher::Publisher(Store* store, const PublisherOptions& options)
    : store_(store), options_(options), registry_(options.retention) {}

Publisher::~Publisher() {
  {
    std::unique_lock<std::mutex> lock(queue_mu_);
    stop_persister_ = true;
  }
  queue_cv_.notify_all();
  if (persister_.joinable()) persister_.join();
  // A clean stop gives back the versions reserved and never served.
  std::lock_guard<std::mutex> lock(publish_mu_);
  if (version_floor_ > max_version_) {
    Status s = store_->SetSnapshotVersionFloor(max_version_);
    if (!s.ok()) spdlog::warn("could not lower the snapshot version floor: {}", s.ToString());
  }
}

Result<std::unique_ptr<Publisher>> Publisher::Open(Store* store, const PublisherOptions& options) {
  std::unique_ptr<Publisher> p(new Publisher(store, options));
  std::vector<uint64_t> versions = store->SnapshotVersions();
  p->version_floor_ = store->snapshot_version_floor();
  p->max_version_ = p->version_floor_;
  if (versions.empty()) return p;
  p->max_version_ = std::max(versions.back(), p->version_floor_);
  p->max_persisted_ = versions.back();
  const size_t first = WindowStart(versions, p->registry_.retain());
  // The newest that decodes; the older ones wait for their first use.
  for (size_t i = versions.size(); i-- > first;) {
    const uint64_t v = versions[i];
    Result<std::string> bytes = store->GetSnapshot(v);
    if (!bytes.ok()) {
      if (bytes.status().code() == StatusCode::kIOError) {
        return bytes.status().WithContext("reading snapshot " + std::to_string(v));
      }
      spdlog::warn("snapshot {} is not served: {}", v, bytes.status().ToString());
      continue;
    }
    Result<std::shared_ptr<const Snapshot>> snap = DecodeSnapshot(*bytes);
    if (!snap.ok()) {
      spdlog::warn("stored snapshot {} is damaged and not served: {}", v, snap.status().ToString());
      continue;
    }
    std::shared_ptr<const Snapshot> s = std::move(snap).value();
    if (s->meta().version != v) s = WithVersion(*s, v);
    p->registry_.Publish(std::move(s));
    break;
  }
  if (auto latest = p->registry_.Latest()) {
    spdlog::info("serving snapshot {} ({} entities, {} relations, trained through seq {})",
                 latest->meta().version, latest->meta().num_entities, latest->meta().num_relations,
                 latest->meta().trained_through_seq);
  }
  return p;
}

Result<uint64_t> Publisher::Publish(std::shared_ptr<const Snapshot> snapshot) {
  assert(snapshot != nullptr);
  std::lock_guard<std::mutex> lock(publish_mu_);
  const uint64_t version = max_version_ + 1;
  if (version_guard_) ROBOCSE_RETURN_IF_ERROR(version_guard_(version));
  if (snapshot->meta().version != version) snapshot = WithVersion(*snapshot, version);
  ROBOCSE_RETURN_IF_ERROR(Persist(snapshot));
  max_version_ = version;
  registry_.Publish(snapshot);
  publishes_.fetch_add(1, std::memory_order_relaxed);
  spdlog::debug("published snapshot {} ({} entities, {} relations, trained through seq {})", version,
                snapshot->meta().num_entities, snapshot->meta().num_relations, snapshot->meta().trained_through_seq);
  return version;
}

Result<uint64_t> Publisher::PublishServeFirst(std::shared_ptr<const Snapshot> snapshot) {
  assert(snapshot != nullptr);
  {
    std::lock_guard<std::mutex> lock(publish_mu_);
    const uint64_t version = max_version_ + 1;
    if (version_guard_) ROBOCSE_RETURN_IF_ERROR(version_guard_(version));
    if (version > version_floor_) {
      const uint64_t floor = version + kVersionReserve - 1;
      ROBOCSE_RETURN_IF_ERROR(
          store_->SetSnapshotVersionFloor(floor).WithContext("reserving snapshot version " + std::to_string(version)));
      version_floor_ = floor;
    }
    if (snapshot->meta().version != version) snapshot = WithVersion(*snapshot, version);
    max_version_ = version;
    registry_.Publish(snapshot);
    publishes_.fetch_add(1, std::memory_order_relaxed);
  }
  {
    std::lock_guard<std::mutex> lock(queue_mu_);
    pending_ = snapshot;
    if (!persister_.joinable()) persister_ = std::thread([this] { PersisterLoop(); });
  }
  queue_cv_.notify_all();
  spdlog::debug("serving snapshot {} ({} entities, {} relations, trained through seq {}); persisting it",
                snapshot->meta().version, snapshot->meta().num_entities, snapshot->meta().num_relations,
                snapshot->meta().trained_through_seq);
  return snapshot->meta().version;
}

void Publisher::SetVersionGuard(std::function<Status(uint64_t)> guard) {
  std::lock_guard<std::mutex> lock(publish_mu_);
  version_guard_ = std::move(guard);
}

void Publisher::RaiseVersions(uint64_t version) {
  std::lock_guard<std::mutex> lock(publish_mu_);
  max_version_ = std::max(max_version_, version);
}

Status Publisher::Install(std::shared_ptr<const Snapshot> snapshot) {
  assert(snapshot != nullptr);
  std::lock_guard<std::mutex> lock(publish_mu_);
  const uint64_t version = snapshot->meta().version;
  if (version <= max_version_) {
    return Status::InvalidArgument("version " + std::to_string(version) + " is not above " +
                                   std::to_string(max_version_) + ", the newest published here");
  }
  if (version > version_floor_) {
    ROBOCSE_RETURN_IF_ERROR(store_->SetSnapshotVersionFloor(version).WithContext(
        "installing snapshot version " + std::to_string(version)));
    version_floor_ = version;
  }
  ROBOCSE_RETURN_IF_ERROR(Persist(snapshot));
  max_version_ = version;
  registry_.Publish(snapshot);
  publishes_.fetch_add(1, std::memory_order_relaxed);
  spdlog::info("serving snapshot {} from the fleet ({} entities, trained through seq {})", version,
               snapshot->meta().num_entities, snapshot->meta().trained_through_seq);
  return Status::OK();
}

Status Publisher::Persist(const std::shared_ptr<const Snapshot>& snapshot) {
  std::lock_guard<std::mutex> lock(persist_mu_);
  const uint64_t version = snapshot->meta().version;
  if (version <= max_persisted_) return Status::OK();  // a newer one is in the store
  const std::string bytes = EncodeSnapshot(*snapshot);
  const Seq through = std::min(snapshot->meta().trained_through_seq, store_->last_seq());
  ROBOCSE_RETURN_IF_ERROR(store_->PutSnapshot(version, bytes, through).WithContext(
      "persisting snapshot " + std::to_string(version)));
  max_persisted_ = version;
  // The store keeps the same window as the registry.
  std::vector<uint64_t> versions = store_->SnapshotVersions();
  const size_t first_kept = WindowStart(versions, registry_.retain());
  for (size_t i = 0; i < first_kept; ++i) {
    Status s = store_->DeleteSnapshot(versions[i]);
    if (!s.ok()) spdlog::warn("could not delete old snapshot {}: {}", versions[i], s.ToString());
  }
  return Status::OK();
}

void Publisher::PersisterLoop() {
  // Encoding and writing a snapshot is a burst of CPU that no reply waits
  // for: the thread yields to the query workers.
  LowerThreadPriority(10);
  std::unique_lock<std::mutex> lock(queue_mu_);
  const auto period = std::chrono::duration_cast<std::chrono::steady_clock::duration>(
      std::chrono::duration<double>(std::max(0.0, options_.persist_every_seconds)));
  std::optional<std::chrono::steady_clock::time_point> last_write;
  for (;;) {
    queue_cv_.wait(lock, [this] { return pending_ != nullptr || stop_persister_; });
    if (pending_ == nullptr) return;  // stopping, nothing left to write
    // The cadence: the newest version waits for the period to end, unless
    // a flush or the stop wants it now.
    if (last_write && period.count() > 0) {
      queue_cv_.wait_until(lock, *last_write + period, [this] { return stop_persister_ || flush_waiters_ > 0; });
    }
    std::shared_ptr<const Snapshot> snap = std::move(pending_);
    pending_.reset();
    writing_ = true;
    lock.unlock();
    last_write = std::chrono::steady_clock::now();
    Status s = Persist(snap);
    if (!s.ok()) {
      spdlog::error("snapshot {} is served but was not persisted: {}", snap->meta().version, s.ToString());
    }
    snap.reset();
    lock.lock();
    writing_ = false;
    if (!s.ok()) {
      ++persist_failures_;
      if (first_persist_error_.ok()) first_persist_error_ = s;
    }
    queue_cv_.notify_all();
  }
}

Status Publisher::FlushPersists() {
  std::unique_lock<std::mutex> lock(queue_mu_);
  ++flush_waiters_;
  queue_cv_.notify_all();
  queue_cv_.wait(lock, [this] { return pending_ == nullptr && !writing_; });
  --flush_waiters_;
  Status s = first_persist_error_;
  first_persist_error_ = Status::OK();
  return s;
}

uint64_t Publisher::persist_failures() const {
  std::lock_guard<std::mutex> lock(queue_mu_);
  return persist_failures_;
}

uint64_t Publisher::publishes() const { return publishes_.load(std::memory_order_relaxed); }

std::shared_ptr<const Snapshot> Publisher::Latest() const { return registry_.Latest(); }

Result<std::shared_ptr<const Snapshot>> Publisher::LoadStored(uint64_t v) const {
  std::lock_guard<std::mutex> lock(load_mu_);
  // Another request may have loaded it meanwhile.
  if (Result<std::shared_ptr<const Snapshot>> s = registry_.Get(v); s.ok()) return s;
  ROBOCSE_ASSIGN_OR_RETURN(std::string bytes, store_->GetSnapshot(v));
  Result<std::shared_ptr<const Snapshot>> snap = DecodeSnapshot(bytes);
  if (!snap.ok()) {
    spdlog::warn("stored snapshot {} is damaged and not served: {}", v, snap.status().ToString());
    return snap.status();
  }
  std::shared_ptr<const Snapshot> s = std::move(snap).value();
  if (s->meta().version != v) s = WithVersion(*s, v);
  spdlog::info("loaded stored snapshot {} on first use", v);
  registry_.Adopt(s);
  return s;
}

Result<std::shared_ptr<const Snapshot>> Publisher::Get(uint64_t version) const {
  Result<std::shared_ptr<const Snapshot>> s = registry_.Get(version);
  if (s.ok()) return s;
  // Persisted and older than the latest, but not in memory (after a
  // restart): read it back.
  std::shared_ptr<const Snapshot> latest = registry_.Latest();
  if (latest && version < latest->meta().version) {
    Result<std::shared_ptr<const Snapshot>> stored = LoadStored(version);
    if (stored.ok()) return stored;
    if (stored.status().code() == StatusCode::kIOError) return stored.status();
  }
  std::string retained;
  for (const auto& m : registry_.List()) {
    if (!retained.empty()) retained += ", ";
    retained += std::to_string(m.version);
  }
  return Status::UnknownVersion("version " + std::to_string(version) + " is not retained (retained: " +
                                (retained.empty() ? std::string("none") : retained) + ")");
}

Status Publisher::LoadWindow() const {
  std::shared_ptr<const Snapshot> latest = registry_.Latest();
  if (!latest) return Status::OK();
  const std::vector<uint64_t> versions = store_->SnapshotVersions();
  const size_t first = WindowStart(versions, registry_.retain());
  std::set<uint64_t> in_memory;
  for (const SnapshotMeta& m : registry_.List()) in_memory.insert(m.version);
  for (size_t i = first; i < versions.size(); ++i) {
    if (versions[i] >= latest->meta().version || in_memory.count(versions[i])) continue;
    Result<std::shared_ptr<const Snapshot>> s = LoadStored(versions[i]);
    if (!s.ok() && s.status().code() == StatusCode::kIOError) return s.status();
  }
  return Status::OK();
}

}  // namespace robocse
