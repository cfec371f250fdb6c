// A RocksDB FileSystem that fails writes on demand, for the disk-full and
// write-error tests of the store and of the daemon.
#pragma once

#include <rocksdb/env.h>
#include <rocksdb/file_system.h>

#include <atomic>
#include <memory>
#include <mutex>
#include <string>

namespace robocse::testing {

// What FaultFileSystem does to writes while armed.
enum class Fault { kNone, kNoSpace, kSyncError };

// Wraps a FileSystem; while a fault is armed, every Append to a writable
// file fails with NoSpace (disk full), or every Sync/Fsync fails with an
// IOError (the data may have reached the file but is not durable). Armed
// with a suffix, only the files whose names end with it fail (".log": the
// write-ahead log alone).
class FaultFileSystem : public rocksdb::FileSystemWrapper {
 public:
  explicit FaultFileSystem(std::shared_ptr<rocksdb::FileSystem> target)
      : rocksdb::FileSystemWrapper(std::move(target)) {}
  const char* Name() const override { return "FaultFileSystem"; }

  void Arm(Fault f, std::string only_suffix = "") {
    std::lock_guard<std::mutex> l(mu_);
    only_suffix_ = std::move(only_suffix);
    fault_.store(f);
  }
  int failures() const { return failures_.load(); }

  rocksdb::IOStatus NewWritableFile(const std::string& f, const rocksdb::FileOptions& o,
                                    std::unique_ptr<rocksdb::FSWritableFile>* r,
                                    rocksdb::IODebugContext* dbg) override {
    if (Faulted(f) == Fault::kNoSpace) {
      ++failures_;
      return rocksdb::IOStatus::NoSpace("injected: no space for " + f);
    }
    std::unique_ptr<rocksdb::FSWritableFile> inner;
    rocksdb::IOStatus s = target()->NewWritableFile(f, o, &inner, dbg);
    if (s.ok()) r->reset(new File(std::move(inner), this, f));
    return s;
  }

 private:
  class File : public rocksdb::FSWritableFileOwnerWrapper {
   public:
    File(std::unique_ptr<rocksdb::FSWritableFile> t, FaultFileSystem* fs, std::string name)
        : rocksdb::FSWritableFileOwnerWrapper(std::move(t)), fs_(fs), name_(std::move(name)) {}
    rocksdb::IOStatus Append(const rocksdb::Slice& d, const rocksdb::IOOptions& o,
                             rocksdb::IODebugContext* dbg) override {
      if (fs_->Faulted(name_) == Fault::kNoSpace) return fs_->Fail(true);
      return target()->Append(d, o, dbg);
    }
    rocksdb::IOStatus Append(const rocksdb::Slice& d, const rocksdb::IOOptions& o,
                             const rocksdb::DataVerificationInfo& v, rocksdb::IODebugContext* dbg) override {
      if (fs_->Faulted(name_) == Fault::kNoSpace) return fs_->Fail(true);
      return target()->Append(d, o, v, dbg);
    }
    rocksdb::IOStatus PositionedAppend(const rocksdb::Slice& d, uint64_t off, const rocksdb::IOOptions& o,
                                       rocksdb::IODebugContext* dbg) override {
      if (fs_->Faulted(name_) == Fault::kNoSpace) return fs_->Fail(true);
      return target()->PositionedAppend(d, off, o, dbg);
    }
    rocksdb::IOStatus Sync(const rocksdb::IOOptions& o, rocksdb::IODebugContext* dbg) override {
      if (fs_->Faulted(name_) != Fault::kNone) return fs_->Fail(false);
      return target()->Sync(o, dbg);
    }
    rocksdb::IOStatus Fsync(const rocksdb::IOOptions& o, rocksdb::IODebugContext* dbg) override {
      if (fs_->Faulted(name_) != Fault::kNone) return fs_->Fail(false);
      return target()->Fsync(o, dbg);
    }
    rocksdb::IOStatus RangeSync(uint64_t off, uint64_t n, const rocksdb::IOOptions& o,
                                rocksdb::IODebugContext* dbg) override {
      if (fs_->Faulted(name_) != Fault::kNone) return fs_->Fail(false);
      return target()->RangeSync(off, n, o, dbg);
    }

   private:
    FaultFileSystem* fs_;
    std::string name_;
  };

  // The fault armed for file `name`.
  Fault Faulted(const std::string& name) const {
    const Fault f = fault_.load();
    if (f == Fault::kNone) return f;
    std::lock_guard<std::mutex> l(mu_);
    if (only_suffix_.empty()) return fault_.load();
    const bool hit = name.size() >= only_suffix_.size() &&
                     name.compare(name.size() - only_suffix_.size(), only_suffix_.size(), only_suffix_) == 0;
    return hit ? fault_.load() : Fault::kNone;
  }

  rocksdb::IOStatus Fail(bool no_space) {
    ++failures_;
    return no_space ? rocksdb::IOStatus::NoSpace("injected: disk full")
                    : rocksdb::IOStatus::IOError("injected: sync failed");
  }

  std::atomic<Fault> fault_{Fault::kNone};
  mutable std::mutex mu_;
  std::string only_suffix_;  // guarded by mu_
  std::atomic<int> failures_{0};
};

}  // namespace robocse::testing
