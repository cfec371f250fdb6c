// Publisher::PublishServeFirst: a version is served before it is persisted,
// the persister writes the newest one, a version served and lost in a crash
// is never given to another snapshot, and a failed persist leaves the served
// version in place.
#include <catch2/catch.hpp>

#include <chrono>
#include <thread>

#include "server/test_util.h"
#include "store/fault_fs.h"

using namespace robocse;
using namespace robocse::testing;

namespace {

std::unique_ptr<Store> OpenStore(const std::string& path, const StoreOptions& o = {}) {
  auto s = Store::Open(path, o);
  REQUIRE(s.ok());
  return std::move(s).value();
}

std::unique_ptr<Publisher> OpenPublisher(Store* store) {
  auto s = Publisher::Open(store, PublisherOptions{});
  REQUIRE(s.ok());
  return std::move(s).value();
}

void ObserveHousehold(Store* store) {
  ObserveBatch b;
  b.source = "robot";
  for (const auto& t : Household()) b.triples.push_back({t.h, t.r, t.t});
  REQUIRE(store->Observe(b).ok());
}

}  // namespace

TEST_CASE("a snapshot published serve-first is served at once and persisted by the flush") {
  TempDir dir;
  auto store = OpenStore(dir.path() + "/db");
  ObserveHousehold(store.get());
  {
    auto svc = OpenPublisher(store.get());
    Result<uint64_t> v = svc->PublishServeFirst(MakeSnapshot(*store, 1));
    REQUIRE(v.ok());
    CHECK(*v == 1);
    REQUIRE(svc->Latest() != nullptr);
    CHECK(svc->Latest()->meta().version == 1);
    // The versions ahead are reserved in the store before any is served.
    CHECK(store->snapshot_version_floor() >= 1);
    REQUIRE(svc->FlushPersists().ok());
    CHECK(store->SnapshotVersions() == std::vector<uint64_t>{1});

    // Many publishes in a row: every one is served in turn, the newest is
    // persisted, and the store keeps the retained window only.
    for (uint64_t i = 2; i <= 40; ++i) {
      Result<uint64_t> vi = svc->PublishServeFirst(MakeSnapshot(*store, i));
      REQUIRE(vi.ok());
      CHECK(*vi == i);
      CHECK(svc->Latest()->meta().version == i);
    }
    REQUIRE(svc->FlushPersists().ok());
    const std::vector<uint64_t> stored = store->SnapshotVersions();
    REQUIRE_FALSE(stored.empty());
    CHECK(stored.back() == 40);
    CHECK(stored.size() <= 5);
    CHECK(store->snapshot_version_floor() >= 40);
    CHECK(svc->persist_failures() == 0);
  }
  // A clean stop gives the unused reservation back: the next version is 41.
  CHECK(store->snapshot_version_floor() == 40);
  auto svc = OpenPublisher(store.get());
  REQUIRE(svc->Latest() != nullptr);
  CHECK(svc->Latest()->meta().version == 40);
  Result<uint64_t> next = svc->Publish(MakeSnapshot(*store, 41));
  REQUIRE(next.ok());
  CHECK(*next == 41);
}

TEST_CASE("serve-first versions are persisted at most once a period, and a flush writes the newest at once") {
  TempDir dir;
  auto store = OpenStore(dir.path() + "/db");
  ObserveHousehold(store.get());
  auto wait_stored = [&](uint64_t version, double seconds) {
    const auto end = std::chrono::steady_clock::now() + std::chrono::duration<double>(seconds);
    while (std::chrono::steady_clock::now() < end) {
      const auto v = store->SnapshotVersions();
      if (!v.empty() && v.back() == version) return true;
      std::this_thread::sleep_for(std::chrono::milliseconds(5));
    }
    return false;
  };
  SECTION("a long period: the first at once, the rest at the flush") {
    PublisherOptions o;
    o.persist_every_seconds = 3600;
    auto svc = Publisher::Open(store.get(), o);
    REQUIRE(svc.ok());
    REQUIRE((*svc)->PublishServeFirst(MakeSnapshot(*store, 1)).ok());
    CHECK(wait_stored(1, 10));
    for (uint64_t i = 2; i <= 10; ++i) REQUIRE((*svc)->PublishServeFirst(MakeSnapshot(*store, i)).ok());
    // Served at once, not written: the period is not over.
    CHECK((*svc)->Latest()->meta().version == 10);
    CHECK_FALSE(wait_stored(10, 0.3));
    CHECK(store->SnapshotVersions() == std::vector<uint64_t>{1});
    REQUIRE((*svc)->FlushPersists().ok());
    CHECK(store->SnapshotVersions() == std::vector<uint64_t>{1, 10});
  }
  SECTION("a short period: the newest is written when it ends, without a flush") {
    PublisherOptions o;
    o.persist_every_seconds = 0.2;
    auto svc = Publisher::Open(store.get(), o);
    REQUIRE(svc.ok());
    REQUIRE((*svc)->PublishServeFirst(MakeSnapshot(*store, 1)).ok());
    CHECK(wait_stored(1, 10));
    for (uint64_t i = 2; i <= 6; ++i) REQUIRE((*svc)->PublishServeFirst(MakeSnapshot(*store, i)).ok());
    CHECK(wait_stored(6, 10));
    // Versions 2..5 were superseded while waiting: never written.
    CHECK(store->SnapshotVersions() == std::vector<uint64_t>{1, 6});
  }
}

TEST_CASE("after a crash, versions that were served but not persisted are not reused") {
  TempDir dir;
  {
    auto store = OpenStore(dir.path() + "/db");
    ObserveHousehold(store.get());
    auto svc = OpenPublisher(store.get());
    REQUIRE(svc->Publish(MakeSnapshot(*store, 1)).ok());
    // What a crashed daemon leaves: versions up to 9 reserved (and maybe
    // served), only version 1 persisted.
    REQUIRE(store->SetSnapshotVersionFloor(9).ok());
  }
  auto store = OpenStore(dir.path() + "/db");
  CHECK(store->snapshot_version_floor() == 9);
  {
    auto svc = OpenPublisher(store.get());
    REQUIRE(svc->Latest() != nullptr);
    CHECK(svc->Latest()->meta().version == 1);  // the newest persisted
    Result<uint64_t> v = svc->PublishServeFirst(MakeSnapshot(*store, 2));
    REQUIRE(v.ok());
    CHECK(*v == 10);
    REQUIRE(svc->FlushPersists().ok());
    CHECK(store->SnapshotVersions() == std::vector<uint64_t>{1, 10});
    Result<uint64_t> r = svc->Publish(MakeSnapshot(*store, 3));
    REQUIRE(r.ok());
    CHECK(*r == 11);
  }
}

TEST_CASE("a serve-first snapshot whose persist fails stays served, and the failure is reported") {
  TempDir dir;
  auto fs = std::make_shared<FaultFileSystem>(rocksdb::FileSystem::Default());
  std::unique_ptr<rocksdb::Env> env = rocksdb::NewCompositeEnv(fs);
  StoreOptions so;
  so.env = env.get();
  auto store = OpenStore(dir.path() + "/db", so);
  ObserveHousehold(store.get());
  auto svc = OpenPublisher(store.get());
  // Version 1 reserves the floor through 16, so version 2 needs no write
  // before it is served.
  REQUIRE(svc->PublishServeFirst(MakeSnapshot(*store, 1)).ok());
  REQUIRE(svc->FlushPersists().ok());
  fs->Arm(Fault::kNoSpace);
  Result<uint64_t> v = svc->PublishServeFirst(MakeSnapshot(*store, 2));
  REQUIRE(v.ok());
  CHECK(*v == 2);
  CHECK(svc->Latest()->meta().version == 2);
  Status flushed = svc->FlushPersists();
  CHECK(flushed.code() == StatusCode::kIOError);
  CHECK(svc->persist_failures() == 1);
  CHECK(store->SnapshotVersions() == std::vector<uint64_t>{1});
  CHECK(svc->FlushPersists().ok());  // reported once
  fs->Arm(Fault::kNone);
}

TEST_CASE("a restart serves the newest snapshot at once and reads older persisted ones back on first use") {
  TempDir dir;
  std::vector<uint64_t> published;
  {
    auto store = Store::Open(dir.path(), StoreOptions{});
    REQUIRE(store.ok());
    ObserveBatch b;
    for (const auto& t : Household()) b.triples.push_back({t.h, t.r, t.t});
    REQUIRE((*store)->Observe(b).ok());
    auto service = Service::Open(store->get(), ServiceOptions{});
    REQUIRE(service.ok());
    for (uint64_t seed = 1; seed <= 4; ++seed) {
      auto v = (*service)->publisher()->Publish(MakeSnapshot(**store, seed));
      REQUIRE(v.ok());
      published.push_back(*v);
    }
  }
  auto store = Store::Open(dir.path(), StoreOptions{});
  REQUIRE(store.ok());
  auto service = Service::Open(store->get(), ServiceOptions{});
  REQUIRE(service.ok());
  const auto latest = (*service)->Latest();
  REQUIRE(latest != nullptr);
  CHECK(latest->meta().version == published.back());
  // Only the newest is in memory.
  auto stats = (*service)->Stats(protocol::StatsRequest{});
  REQUIRE(stats.ok());
  CHECK(stats->model_bytes == latest->MemoryBytes() + Snapshot::SpareTableBytes());
  // A pinned query of an older version reads it back and answers from it.
  protocol::QueryRequest q = TailQuery("mug", "atLocation", 3);
  q.version = published[1];
  auto r = (*service)->Query(q);
  REQUIRE(r.ok());
  CHECK(r->version == published[1]);
  stats = (*service)->Stats(protocol::StatsRequest{});
  REQUIRE(stats.ok());
  CHECK(stats->model_bytes == 2 * latest->MemoryBytes() + Snapshot::SpareTableBytes());
  // The same answer as a fresh decode of what the store holds.
  auto bytes = (*store)->GetSnapshot(published[1]);
  REQUIRE(bytes.ok());
  auto decoded = DecodeSnapshot(*bytes);
  REQUIRE(decoded.ok());
  CHECK(r->results.front().score ==
        (*decoded)->model().Score(Triple{*(*decoded)->entities().Find("mug"), *(*decoded)->relations().Find("atLocation"),
                                         *(*decoded)->entities().Find(r->results.front().name)}));
  // `snapshots` lists every persisted version again.
  auto list = (*service)->Snapshots(protocol::SnapshotsRequest{});
  REQUIRE(list.ok());
  std::vector<uint64_t> listed;
  for (const auto& s : list->snapshots) listed.push_back(s.version);
  CHECK(listed == published);
  // A version the store never held is still unknown_version.
  q.version = published.back() + 10;
  CHECK((*service)->Query(q).status().code() == StatusCode::kUnknownVersion);
  q.version = 0;
  CHECK((*service)->Query(q).status().code() == StatusCode::kUnknownVersion);
}

TEST_CASE("fleet seams: a version guard refuses publishes, RaiseVersions skips versions, Install keeps a version") {
  TempDir dir;
  auto store = OpenStore(dir.path() + "/db");
  ObserveHousehold(store.get());
  auto pub = OpenPublisher(store.get());
  std::vector<uint64_t> asked;
  bool allow = false;
  pub->SetVersionGuard([&](uint64_t v) {
    asked.push_back(v);
    return allow ? Status::OK() : Status::NotReady("not the trainer");
  });
  // Refused: nothing served, nothing persisted, and the version not used.
  CHECK(pub->PublishServeFirst(MakeSnapshot(*store, 1)).status().code() == StatusCode::kNotReady);
  CHECK(pub->Publish(MakeSnapshot(*store, 1)).status().code() == StatusCode::kNotReady);
  CHECK(pub->Latest() == nullptr);
  CHECK(store->SnapshotVersions().empty());
  allow = true;
  pub->RaiseVersions(64);
  Result<uint64_t> v = pub->PublishServeFirst(MakeSnapshot(*store, 2));
  REQUIRE(v.ok());
  CHECK(*v == 65);
  CHECK(asked == std::vector<uint64_t>{1, 1, 65});
  // Another node's version, served as itself: above the newest only.
  SnapshotMeta meta = MakeSnapshot(*store, 3)->meta();
  auto theirs = MakeSnapshot(*store, 3);
  meta.version = 70;
  auto at70 = std::make_shared<const Snapshot>(meta, theirs->entities(), theirs->relations(), theirs->model());
  REQUIRE(pub->Install(at70).ok());
  CHECK(pub->Latest()->meta().version == 70);
  CHECK(EncodeSnapshot(*pub->Latest()) == EncodeSnapshot(*at70));
  const auto stored = store->SnapshotVersions();
  CHECK(std::find(stored.begin(), stored.end(), 70) != stored.end());
  CHECK(pub->Install(at70).code() == StatusCode::kInvalidArgument);  // not above 70
  meta.version = 69;
  CHECK(pub->Install(std::make_shared<const Snapshot>(meta, theirs->entities(), theirs->relations(),
                                                      theirs->model()))
            .code() == StatusCode::kInvalidArgument);
  // Later publishes go above the installed version.
  Result<uint64_t> next = pub->Publish(MakeSnapshot(*store, 4));
  REQUIRE(next.ok());
  CHECK(*next == 71);
}
