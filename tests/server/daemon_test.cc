// The real robocsed binary, run as a process: start-up, config file and
// flags, training on start, signals, restart.
#include <fcntl.h>
#include <poll.h>
#include <signal.h>
#include <sys/wait.h>
#include <unistd.h>

#include <fstream>
#include <thread>

#include "server/daemon_process.h"
#include "server/test_util.h"

using namespace robocse;
using namespace robocse::testing;

namespace {

std::vector<std::string> Args(const std::string& db, std::vector<std::string> more = {}) {
  std::vector<std::string> a = {"--db", db, "--bind", "tcp://127.0.0.1:*", "--dim", "8", "--epochs", "20",
                                "--log-level", "info"};
  a.insert(a.end(), more.begin(), more.end());
  return a;
}

// Queries until a model answers (the first training pass has finished).
std::optional<uint64_t> WaitForModel(RawClient& c, int timeout_ms = 30000) {
  const auto deadline = std::chrono::steady_clock::now() + std::chrono::milliseconds(timeout_ms);
  while (std::chrono::steady_clock::now() < deadline) {
    Reply r = c.Call(Req(TailQuery("mug", "atLocation", 3)));
    if (r.ok()) return r.U("version");
    REQUIRE(r.code() == "not_ready");
    std::this_thread::sleep_for(std::chrono::milliseconds(50));
  }
  return std::nullopt;
}

// Asks stats until the online trainer reports it has nothing left to do.
bool WaitCaughtUp(RawClient& c, int timeout_ms = 30000) {
  const auto deadline = std::chrono::steady_clock::now() + std::chrono::milliseconds(timeout_ms);
  while (std::chrono::steady_clock::now() < deadline) {
    Reply r = c.Call(Req(protocol::StatsRequest{}));
    REQUIRE(r.ok());
    const msgpack::object* t = r.Get("training");
    REQUIRE(t);
    REQUIRE(t->type == msgpack::type::MAP);
    const msgpack::object* caught_up = Reply::Find(*t, "caught_up");
    REQUIRE(caught_up);
    if (caught_up->via.boolean) return true;
    std::this_thread::sleep_for(std::chrono::milliseconds(50));
  }
  return false;
}

std::string ReadFile(const std::string& path) {
  std::ifstream in(path);
  return std::string(std::istreambuf_iterator<char>(in), {});
}

}  // namespace

TEST_CASE("robocsed trains on start, serves, stops cleanly on signals and serves its model again on restart") {
  TempDir dir;
  const std::string db = dir.path() + "/db";
  const std::string log = dir.path() + "/robocsed.log";
  {
    // Without the trainer, observations are stored and queries are not_ready.
    auto p = StartDaemon(Args(db, {"--train", "false"}), log);
    const std::string ep = WaitForEndpoint(*p);
    REQUIRE_FALSE(ep.empty());
    CHECK(ep.rfind("tcp://127.0.0.1:", 0) == 0);
    RawClient c(ep);
    CHECK(c.Call(Req(TailQuery("mug", "atLocation"))).code() == "not_ready");
    Reply o = c.Call(Req(Observation(Household(), "robot-1", "b-1")));
    REQUIRE(o.ok());
    CHECK(o.U("seq") == Household().size());
    CHECK(p->Signal(SIGTERM, 20) == 0);
  }
  uint64_t version = 0;
  std::string exported;
  {
    // Observations and no model: a first training pass, then served.
    auto p = StartDaemon(Args(db), log);
    const std::string ep = WaitForEndpoint(*p);
    REQUIRE_FALSE(ep.empty());
    RawClient c(ep);
    auto v = WaitForModel(c);
    REQUIRE(v.has_value());
    CHECK(*v == 1);
    // The acknowledged batch survived the restart, and is still deduplicated.
    Reply again = c.Call(Req(Observation(Household(), "robot-1", "b-1")));
    CHECK(again.Get("duplicate")->via.boolean);
    // Once the trainer is done (first pass, consolidation), the model stays put.
    REQUIRE(WaitCaughtUp(c));
    Reply q = c.Call(Req(TailQuery("mug", "atLocation", 3)));
    REQUIRE(q.ok());
    version = q.U("version");
    Reply e = c.Call(Req(protocol::ExportRequest{}));
    REQUIRE(e.ok());
    exported.assign(e.Get("data")->via.bin.ptr, e.Get("data")->via.bin.size);
    CHECK(p->Signal(SIGINT, 20) == 0);
  }
  {
    // Restart: the persisted model is served at once, without training.
    auto p = StartDaemon(Args(db), log);
    const std::string ep = WaitForEndpoint(*p);
    REQUIRE_FALSE(ep.empty());
    RawClient c(ep);
    Reply r = c.Call(Req(TailQuery("mug", "atLocation", 3)));
    REQUIRE(r.ok());
    CHECK(r.U("version") == version);
    Reply e = c.Call(Req(protocol::ExportRequest{}));
    REQUIRE(e.ok());
    CHECK(std::string(e.Get("data")->via.bin.ptr, e.Get("data")->via.bin.size) == exported);
    CHECK(p->Signal(SIGTERM, 20) == 0);
  }
  const std::string text = ReadFile(log);
  CHECK_THAT(text, Catch::Matchers::Contains("a first training pass over 12 observations"));
  CHECK_THAT(text, Catch::Matchers::Contains("training online from snapshot"));
  CHECK_THAT(text, Catch::Matchers::Contains("serving snapshot 1"));
  CHECK_THAT(text, Catch::Matchers::Contains("store closed"));
}

TEST_CASE("robocsed learns a new entity while serving and answers for it in a later snapshot") {
  TempDir dir;
  const std::string db = dir.path() + "/db";
  auto p = StartDaemon(Args(db, {"--publish-every-seconds", "0.1"}), dir.path() + "/log");
  const std::string ep = WaitForEndpoint(*p);
  REQUIRE_FALSE(ep.empty());
  RawClient c(ep);
  REQUIRE(c.Call(Req(Observation(Household()))).ok());
  auto v1 = WaitForModel(c);
  REQUIRE(v1.has_value());
  REQUIRE(c.Call(Req(Observation({{"cup", "atLocation", "kitchen"}}))).ok());
  bool answered = false;
  for (int i = 0; i < 300 && !answered; ++i) {
    Reply r = c.Call(Req(TailQuery("cup", "atLocation", 3)));
    answered = r.ok();
    if (!answered) {
      REQUIRE(r.code() == "unknown_entity");
      std::this_thread::sleep_for(std::chrono::milliseconds(50));
    } else {
      CHECK(r.U("version") > *v1);
    }
  }
  CHECK(answered);
  CHECK(p->Signal(SIGTERM, 20) == 0);
}

TEST_CASE("robocsed reads a JSON config file and command-line flags override it") {
  TempDir dir;
  const std::string config = dir.path() + "/robocsed.json";
  {
    std::ofstream out(config);
    out << R"({"db": ")" << dir.path() << R"(/db", "bind": "tcp://127.0.0.1:*", "workers": 2, "retain": 3,
             "train": false, "dim": 8, "max_k": 50})";
  }
  auto p = StartDaemon({"--config", config, "--workers", "3"}, dir.path() + "/log");
  const std::string ep = WaitForEndpoint(*p);
  REQUIRE_FALSE(ep.empty());
  RawClient c(ep);
  Reply s = c.Call(Req(protocol::StatsRequest{}));
  REQUIRE(s.ok());
  CHECK(s.U("workers") == 3);
  // max_k came from the file.
  Msg m;
  m.Map(4).S("op").S("query").S("h").S("mug").S("r").S("atLocation").S("k").U(51);
  Reply big = c.Call(m.str());
  CHECK(big.code() == "too_large");
  CHECK_THAT(big.message(), Catch::Matchers::Contains("limit of 50"));
  // train false: observations alone publish nothing.
  REQUIRE(c.Call(Req(Observation(Household()))).ok());
  CHECK(p->Signal(SIGTERM, 20) == 0);
  auto again = StartDaemon({"--config", config}, dir.path() + "/log");
  const std::string ep2 = WaitForEndpoint(*again);
  REQUIRE_FALSE(ep2.empty());
  RawClient c2(ep2);
  std::this_thread::sleep_for(std::chrono::milliseconds(300));
  CHECK(c2.Call(Req(TailQuery("mug", "atLocation"))).code() == "not_ready");
  CHECK(again->Signal(SIGTERM, 20) == 0);
}

TEST_CASE("robocsed refuses a bad config file and bad flags with a usage exit code") {
  TempDir dir;
  const std::string config = dir.path() + "/bad.json";
  {
    std::ofstream out(config);
    out << R"({"no_such_option": 1})";
  }
  {
    auto p = StartDaemon({"--config", config}, dir.path() + "/log");
    CHECK(p->Wait(20) == 2);
  }
  {
    auto p = StartDaemon({"--workers", "0", "--db", dir.path() + "/db"}, dir.path() + "/log");
    CHECK(p->Wait(20) == 2);
  }
  {
    auto p = StartDaemon({"--config", dir.path() + "/missing.json"}, dir.path() + "/log");
    CHECK(p->Wait(20) == 1);
  }
  CHECK_THAT(ReadFile(dir.path() + "/log"), Catch::Matchers::Contains("unknown key 'no_such_option'"));
}
