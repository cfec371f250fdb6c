// Disk full and write errors: the writer reports IOError to every waiting
// caller, acknowledges nothing it did not persist, refuses later writes, and
// the database opens cleanly afterwards.
#include <catch2/catch.hpp>
#include <filesystem>
#include <thread>

#include "robocse/store.h"
#include "store/encoding.h"
#include "store/test_util.h"

using namespace robocse;
using robocse::testing::Fault;
using robocse::testing::FaultFileSystem;
using robocse::testing::MakeBatch;
using robocse::testing::Num;
using robocse::testing::TempDir;

namespace {

ObserveBatch NumberedBatch(int writer, int n) {
  ObserveBatch b;
  for (int k = 0; k < 4; ++k) {
    b.triples.push_back({Num("w", writer) + Num("_", n), "r", Num("e", k)});
  }
  b.source = Num("w", writer);
  b.batch_id = std::to_string(n);
  b.env = "env";
  return b;
}

void RunFault(Fault fault) {
  TempDir tmp("store_fault");
  auto fs = std::make_shared<FaultFileSystem>(rocksdb::FileSystem::Default());
  std::unique_ptr<rocksdb::Env> env = rocksdb::NewCompositeEnv(fs);
  StoreOptions o;
  o.env = env.get();
  std::vector<std::pair<ObserveBatch, ObserveResult>> acked;
  {
    auto opened = Store::Open(tmp.db(), o);
    REQUIRE(opened.ok());
    auto s = std::move(opened).value();
    for (int n = 0; n < 5; ++n) {
      auto b = NumberedBatch(0, n);
      auto r = s->Observe(b);
      REQUIRE(r.ok());
      acked.emplace_back(b, *r);
    }
    const Seq before = s->last_seq();
    fs->Arm(fault);

    // Several callers waiting at once: every one gets IOError.
    constexpr int kThreads = 6;
    std::vector<Status> got(kThreads);
    std::vector<std::thread> threads;
    for (int i = 0; i < kThreads; ++i) {
      threads.emplace_back([&, i] { got[i] = s->Observe(NumberedBatch(i + 1, 0)).status(); });
    }
    for (auto& t : threads) t.join();
    for (const Status& st : got) {
      INFO(st.ToString());
      CHECK(st.code() == StatusCode::kIOError);
    }
    CHECK(fs->failures() > 0);
    CHECK(s->last_seq() == before);

    // The error latches: with the disk healthy again, no later batch is
    // acknowledged by this Store (a failed WAL write may have lost data).
    fs->Arm(Fault::kNone);
    auto later = s->Observe(NumberedBatch(9, 0));
    CHECK(later.status().code() == StatusCode::kIOError);
    CHECK(later.status().message().find("reopen") != std::string::npos);
    CHECK(s->PutSnapshot(1, "x", 0).code() == StatusCode::kIOError);
    StoreStats st = s->Stats();
    CHECK(st.write_errors == 1);
    CHECK_FALSE(st.latched_error.empty());
    // Reads still serve the durable state.
    CHECK(s->last_seq() == before);
    CHECK(s->IsKnown(Triple{s->FindEntity("w0_0").value(), s->FindRelation("r").value(),
                            s->FindEntity("e0").value()}));
    CHECK_FALSE(s->FindEntity("w1_0").has_value());
  }

  // Reopen (default Env): clean, every acknowledged batch there, counts
  // equal the log.
  StoreOptions plain;
  plain.verify_on_open = true;
  auto reopened = Store::Open(tmp.db(), plain);
  INFO(reopened.status().ToString());
  REQUIRE(reopened.ok());
  auto s = std::move(reopened).value();
  CHECK(s->last_seq() >= acked.back().second.last_seq);
  CHECK(s->Verify().ok());
  for (const auto& [b, r] : acked) {
    auto again = s->Observe(b);
    REQUIRE(again.ok());
    CHECK(again->duplicate);
    CHECK(again->first_seq == r.first_seq);
    CHECK(again->last_seq == r.last_seq);
  }
  // And it takes new batches again.
  auto fresh = s->Observe(NumberedBatch(9, 1));
  REQUIRE(fresh.ok());
  CHECK(fresh->last_seq == s->last_seq());
  CHECK(s->Verify().ok());
}

}  // namespace

TEST_CASE("Store reports disk full to every waiting writer and reopens cleanly") { RunFault(Fault::kNoSpace); }

TEST_CASE("Store reports a failed WAL sync to every waiting writer and reopens cleanly") {
  RunFault(Fault::kSyncError);
}

TEST_CASE("Store open reports an I/O error from a failing disk") {
  TempDir tmp("store_fault_open");
  auto fs = std::make_shared<FaultFileSystem>(rocksdb::FileSystem::Default());
  std::unique_ptr<rocksdb::Env> env = rocksdb::NewCompositeEnv(fs);
  StoreOptions o;
  o.env = env.get();
  fs->Arm(Fault::kNoSpace);
  auto r = Store::Open(tmp.db(), o);
  CHECK(r.status().code() == StatusCode::kIOError);
  fs->Arm(Fault::kNone);
  auto ok = Store::Open(tmp.db(), o);
  INFO(ok.status().ToString());
  CHECK(ok.ok());
}

TEST_CASE("Store refuses a snapshot it cannot write to a full disk or sync, changes nothing, and takes observations") {
  for (Fault fault : {Fault::kNoSpace, Fault::kSyncError}) {
    TempDir tmp("store_fault_snap");
    auto fs = std::make_shared<FaultFileSystem>(rocksdb::FileSystem::Default());
    std::unique_ptr<rocksdb::Env> env = rocksdb::NewCompositeEnv(fs);
    StoreOptions o;
    o.env = env.get();
    auto opened = Store::Open(tmp.db(), o);
    REQUIRE(opened.ok());
    auto s = std::move(opened).value();
    REQUIRE(s->Observe(NumberedBatch(0, 0)).ok());
    REQUIRE(s->PutSnapshot(1, "one", 1).ok());
    const Seq before = s->last_seq();
    fs->Arm(fault);
    const Status st = s->PutSnapshot(2, std::string(4096, 'x'), before);
    fs->Arm(Fault::kNone);
    INFO(st.ToString());
    CHECK(st.code() == StatusCode::kIOError);
    CHECK(st.message().find("persist snapshot 2") != std::string::npos);
    CHECK(fs->failures() > 0);
    // Nothing changed: the versions, the trained-through seq, the folder.
    CHECK(s->SnapshotVersions() == std::vector<uint64_t>{1});
    CHECK(s->trained_through_seq() == 1);
    auto files = [&] {
      std::vector<std::string> names;
      for (const auto& e : std::filesystem::directory_iterator(tmp.db() + "/" + store::kSnapshotDir)) {
        names.push_back(e.path().filename().string());
      }
      return names;
    };
    const std::vector<std::string> before_files = files();
    REQUIRE(before_files.size() == 1);
    CHECK(store::ParseSnapshotFileName(before_files[0])->version == 1);
    // Writing version 1 again fails the same way and keeps the old bytes.
    fs->Arm(fault);
    CHECK(s->PutSnapshot(1, "uno", 1).code() == StatusCode::kIOError);
    fs->Arm(Fault::kNone);
    CHECK(s->GetSnapshot(1).value() == "one");
    CHECK(files() == before_files);
    // The snapshot's file is not the log: the store keeps taking
    // observations and snapshots once the disk is healthy.
    CHECK(s->Stats().write_errors == 0);
    REQUIRE(s->Observe(NumberedBatch(0, 1)).ok());
    REQUIRE(s->PutSnapshot(2, "two", s->last_seq()).ok());
    CHECK(s->GetSnapshot(2).value() == "two");
    CHECK(s->Verify().ok());
  }
}

TEST_CASE(
    "a failed index write after a good snapshot file latches the store, and the next open keeps what its "
    "index names") {
  for (Fault fault : {Fault::kNoSpace, Fault::kSyncError}) {
    INFO((fault == Fault::kNoSpace ? "disk full" : "sync error") << " on the write-ahead log only");
    TempDir tmp("store_fault_index");
    auto fs = std::make_shared<FaultFileSystem>(rocksdb::FileSystem::Default());
    std::unique_ptr<rocksdb::Env> env = rocksdb::NewCompositeEnv(fs);
    StoreOptions o;
    o.env = env.get();
    const std::string two(4096, 'y');
    auto snapshot_files = [&] {
      size_t n = 0;
      for (const auto& e : std::filesystem::directory_iterator(tmp.db() + "/" + store::kSnapshotDir)) {
        n += store::ParseSnapshotFileName(e.path().filename().string()).has_value();
      }
      return n;
    };
    {
      auto opened = Store::Open(tmp.db(), o);
      REQUIRE(opened.ok());
      auto s = std::move(opened).value();
      REQUIRE(s->Observe(NumberedBatch(0, 0)).ok());
      REQUIRE(s->PutSnapshot(1, "one", 1).ok());
      fs->Arm(fault, ".log");
      const Status st = s->PutSnapshot(2, two, s->last_seq());
      fs->Arm(Fault::kNone);
      INFO(st.ToString());
      CHECK(st.code() == StatusCode::kIOError);
      CHECK(st.message().find("put snapshot") != std::string::npos);
      CHECK(fs->failures() > 0);
      // The file was written; the index the store serves from is as it was.
      CHECK(snapshot_files() == 2);
      CHECK(s->SnapshotVersions() == std::vector<uint64_t>{1});
      CHECK(s->GetSnapshot(1).value() == "one");
      CHECK(s->trained_through_seq() == 1);
      // Latched, as a failed log write is: later writes are refused.
      CHECK(s->Observe(NumberedBatch(0, 1)).status().code() == StatusCode::kIOError);
      CHECK(s->PutSnapshot(3, "three", 1).code() == StatusCode::kIOError);
    }
    // Reopened on a healthy disk: version 2 is there only if its index
    // write reached the log, and then whole; the folder holds exactly the
    // files the index names.
    auto reopened = Store::Open(tmp.db(), o);
    INFO(reopened.status().ToString());
    REQUIRE(reopened.ok());
    auto s = std::move(reopened).value();
    const std::vector<uint64_t> versions = s->SnapshotVersions();
    CHECK((versions == std::vector<uint64_t>{1} || versions == std::vector<uint64_t>{1, 2}));
    if (fault == Fault::kNoSpace) CHECK(versions == std::vector<uint64_t>{1});  // the append itself failed
    CHECK(s->GetSnapshot(1).value() == "one");
    if (versions.size() == 2) CHECK(s->GetSnapshot(2).value() == two);
    CHECK(snapshot_files() == versions.size());
    CHECK(s->Verify().ok());
    // And it takes writes again.
    REQUIRE(s->Observe(NumberedBatch(0, 2)).ok());
    REQUIRE(s->PutSnapshot(3, "three", s->last_seq()).ok());
    CHECK(s->GetSnapshot(3).value() == "three");
  }
}
