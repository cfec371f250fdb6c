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
