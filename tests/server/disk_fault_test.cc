// A full disk under a serving daemon: observe answers io_error, nothing is
// acknowledged that was not persisted, queries keep being served, and the
// store reopens with every acknowledged observation.
#include <catch2/catch.hpp>

#include "server/test_util.h"
#include "store/fault_fs.h"

using namespace robocse;
using namespace robocse::testing;

TEST_CASE("a full disk makes observe answer io_error while queries keep being served") {
  TempDir dir;
  auto fs = std::make_shared<FaultFileSystem>(rocksdb::FileSystem::Default());
  std::unique_ptr<rocksdb::Env> env = rocksdb::NewCompositeEnv(fs);
  StoreOptions so;
  so.env = env.get();
  Seq acknowledged = 0;
  {
    auto store = Store::Open(dir.path() + "/db", so);
    REQUIRE(store.ok());
    ServerOptions o;
    o.bind = "tcp://127.0.0.1:*";
    auto server = Server::Start(o, store->get());
    REQUIRE(server.ok());
    RawClient c((*server)->endpoint());
    Reply ok = c.Call(Req(Observation(Household(), "robot", "b-1")));
    REQUIRE(ok.ok());
    acknowledged = ok.U("seq");
    REQUIRE((*server)->Publish(MakeSnapshot(**store, 1)).ok());

    fs->Arm(Fault::kNoSpace);
    Reply full = c.Call(Req(Observation({{"spoon", "atLocation", "drawer"}}, "robot", "b-2")));
    CHECK_FALSE(full.ok());
    CHECK(full.code() == "io_error");
    // The daemon keeps answering from the snapshot it has.
    Reply q = c.Call(Req(TailQuery("mug", "atLocation", 3)));
    CHECK(q.ok());
    // And keeps refusing writes: a failed WAL write may have lost data.
    Reply again = c.Call(Req(Observation({{"fork", "atLocation", "drawer"}}, "robot", "b-3")));
    CHECK(again.code() == "io_error");
    Reply stats = c.Call(Req(protocol::StatsRequest{}));
    REQUIRE(stats.ok());
    CHECK(stats.U("observations") == acknowledged);
    fs->Arm(Fault::kNone);
  }
  // Reopened on a healthy disk: every acknowledged observation, nothing else.
  auto store = Store::Open(dir.path() + "/db", StoreOptions{});
  REQUIRE(store.ok());
  CHECK((*store)->last_seq() == acknowledged);
  CHECK_FALSE((*store)->FindEntity("spoon").has_value());
  CHECK((*store)->Verify().ok());
}

// When space returns, the store that saw the failure stays latched (a failed
// WAL write may have lost data; store.h): observe keeps answering io_error
// until the daemon restarts. A restart on the healed disk serves the
// snapshot it had, stores the refused batch when the client re-sends it with
// its batch_id - exactly once, also after a failed sync that left the batch
// in the WAL - and publishes again without reusing a version. A restore or
// a publication tried on the full disk left nothing behind.
TEST_CASE("after a full disk or a failed sync, a restarted daemon stores the re-sent batch once and publishes again") {
  for (Fault fault : {Fault::kNoSpace, Fault::kSyncError}) {
    DYNAMIC_SECTION((fault == Fault::kNoSpace ? "disk full" : "failed WAL sync")) {
      TempDir dir;
      auto fs = std::make_shared<FaultFileSystem>(rocksdb::FileSystem::Default());
      std::unique_ptr<rocksdb::Env> env = rocksdb::NewCompositeEnv(fs);
      StoreOptions so;
      so.env = env.get();
      ServerOptions o;
      o.bind = "tcp://127.0.0.1:*";
      const std::vector<protocol::NamedTriple> refused = {{"spoon", "atLocation", "drawer"}};
      Seq acknowledged = 0;
      std::string exported;
      {
        auto store = Store::Open(dir.path() + "/db", so);
        REQUIRE(store.ok());
        auto server = Server::Start(o, store->get());
        REQUIRE(server.ok());
        RawClient c((*server)->endpoint());
        Reply ok = c.Call(Req(Observation(Household(), "robot", "b-1")));
        REQUIRE(ok.ok());
        acknowledged = ok.U("seq");
        REQUIRE((*server)->Publish(MakeSnapshot(**store, 1)).ok());
        Reply e = c.Call(Req(protocol::ExportRequest{}));
        REQUIRE(e.ok());
        exported.assign(e.Get("data")->via.bin.ptr, e.Get("data")->via.bin.size);

        fs->Arm(fault);
        CHECK(c.Call(Req(Observation(refused, "robot", "b-2"))).code() == "io_error");
        protocol::RestoreRequest restore;
        restore.data = exported;
        CHECK(c.Call(Req(restore)).code() == "io_error");
        CHECK((*server)->Publish(MakeSnapshot(**store, 2)).status().code() == StatusCode::kIOError);
        Reply q = c.Call(Req(TailQuery("mug", "atLocation", 3)));
        REQUIRE(q.ok());
        CHECK(q.U("version") == 1);

        // Space returns; this store stays latched until the daemon restarts.
        fs->Arm(Fault::kNone);
        Reply latched = c.Call(Req(Observation(refused, "robot", "b-2")));
        CHECK(latched.code() == "io_error");
        CHECK_THAT(latched.message(), Catch::Matchers::Contains("reopen"));
        Reply s = c.Call(Req(protocol::StatsRequest{}));
        REQUIRE(s.ok());
        CHECK(s.U("observations") == acknowledged);
      }
      // Restarted on the healed disk (the same Env).
      auto store = Store::Open(dir.path() + "/db", so);
      REQUIRE(store.ok());
      auto server = Server::Start(o, store->get());
      REQUIRE(server.ok());
      RawClient c((*server)->endpoint());
      Reply ping = c.Call(Req(protocol::PingRequest{}));
      REQUIRE(ping.ok());
      CHECK(ping.U("version") == 1);
      CHECK((*store)->SnapshotVersions() == std::vector<uint64_t>{1});
      Reply resent = c.Call(Req(Observation(refused, "robot", "b-2")));
      REQUIRE(resent.ok());
      CHECK(resent.U("seq") == acknowledged + 1);
      if (fault == Fault::kNoSpace) CHECK_FALSE(resent.Get("duplicate")->via.boolean);
      Reply again = c.Call(Req(Observation(refused, "robot", "b-2")));
      REQUIRE(again.ok());
      CHECK(again.Get("duplicate")->via.boolean);
      CHECK(again.U("seq") == acknowledged + 1);
      CHECK((*store)->last_seq() == acknowledged + 1);
      protocol::RestoreRequest restore;
      restore.data = exported;
      Reply restored = c.Call(Req(restore));
      REQUIRE(restored.ok());
      CHECK(restored.U("version") == 2);
      Reply q = c.Call(Req(TailQuery("mug", "atLocation", 3)));
      REQUIRE(q.ok());
      CHECK(q.U("version") == 2);
      CHECK((*store)->Verify().ok());
    }
  }
}
