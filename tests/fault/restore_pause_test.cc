// A restore while the online trainer holds unpublished changes: the trainer
// pauses for the restore and resumes from the restored model, so the restore
// publishes exactly one version, latest + 1 (schemas/protocol.md), and the
// trainer's own model is never published over or before it.
#include <catch2/catch.hpp>

#include "harness/chaos_harness.h"
#include "fault/fault_util.h"
#include "robocse/model.h"

using namespace robocse;
using namespace robocse::testing;
using chaos::Connection;
using chaos::Reply;

namespace {

constexpr int kTimeoutMs = 30000;

// A snapshot file of a random model over the names the batches use.
std::string SnapshotFile() {
  Vocabulary entities, relations;
  for (int i = 0; i < chaos::kObjects; ++i) entities.Add("obj" + std::to_string(i));
  for (int i = 0; i < chaos::kPlaces; ++i) entities.Add("place" + std::to_string(i));
  for (int i = 0; i < chaos::kRelations; ++i) relations.Add("rel" + std::to_string(i));
  ModelOptions mo;
  mo.dim = 8;
  Result<Model> m = Model::Create(mo, entities.size(), relations.size(), 7);
  REQUIRE(m.ok());
  SnapshotMeta meta;
  meta.created_unix_ms = 1700000000000;
  return EncodeSnapshot(Snapshot(meta, std::move(entities), std::move(relations), std::move(*m)));
}

}  // namespace

TEST_CASE("a restore publishes one version and the trainer's unpublished model is not published with it") {
  TempDir dir;
  const std::string log = dir.path() + "/robocsed.log";
  chaos::DaemonProcess d;
  // The trainer trains on every observation but publishes only when it stops.
  REQUIRE(d.Start(kDaemon, chaos::DaemonArgs(dir.path() + "/db", {"--publish-every-seconds", "3600", "--publish-fresh-seconds", "0"}), log).ok());
  Result<std::string> listening = d.WaitListening(kTimeoutMs / 1000.0);
  INFO(listening.status().ToString());
  REQUIRE(listening.ok());
  const std::string ep = *listening;
  zmq::context_t ctx(1);
  Connection c(&ctx, ep, Connection::Kind::kReq);
  Reply r;
  for (uint64_t n = 0; n < 5; ++n) {
    REQUIRE(chaos::CallChecked(c, chaos::Req(chaos::BatchFor("robot", n, 40)), kTimeoutMs, &r).empty());
    REQUIRE(r.ok);
  }
  // Until the trainer has stepped on them: its model changed, unpublished.
  const auto deadline = chaos::Clock::now() + std::chrono::milliseconds(kTimeoutMs);
  while (true) {
    REQUIRE(chaos::CallChecked(c, chaos::Req(protocol::StatsRequest{}), kTimeoutMs, &r).empty());
    const msgpack::object* t = r.Get("training");
    REQUIRE(t != nullptr);
    if (Reply::U(Reply::Find(*t, "steps")).value_or(0) > 0) break;
    REQUIRE(chaos::Clock::now() < deadline);
    std::this_thread::sleep_for(std::chrono::milliseconds(20));
  }
  REQUIRE(chaos::CallChecked(c, chaos::Req(protocol::PingRequest{}), kTimeoutMs, &r).empty());
  REQUIRE(r.Get("version")->type == msgpack::type::NIL);

  protocol::RestoreRequest restore;
  restore.data = SnapshotFile();
  REQUIRE(chaos::CallChecked(c, chaos::Req(restore), kTimeoutMs, &r).empty());
  INFO(chaos::Tail(log));
  REQUIRE(r.ok);
  const uint64_t restored = r.U("version").value_or(0);
  CHECK(restored == 1);
  REQUIRE(chaos::CallChecked(c, chaos::Req(protocol::SnapshotsRequest{}), kTimeoutMs, &r).empty());
  REQUIRE(r.ok);
  const msgpack::object* list = r.Get("snapshots");
  REQUIRE(list->type == msgpack::type::ARRAY);
  std::vector<uint64_t> versions;
  for (uint32_t i = 0; i < list->via.array.size; ++i) {
    versions.push_back(Reply::U(Reply::Find(list->via.array.ptr[i], "version")).value_or(0));
  }
  CHECK(versions == std::vector<uint64_t>{restored});
  CHECK(r.U("latest") == restored);
  CHECK(d.Signal(SIGTERM, kTimeoutMs / 1000.0) == 0);
}
