// The small form of the crash test: real child processes killed with
// SIGKILL while several writers stream (see crash_harness.h). The child is
// this same test binary, re-executed on the hidden test case below.
#include <catch2/catch.hpp>

#include "harness/crash_harness.h"
#include "store/test_util.h"

using namespace robocse;

namespace {
constexpr const char* kChildCase = "store crash test child";
}  // namespace

// Hidden ([.]): run only by name, by the parent below.
TEST_CASE("store crash test child", "[.]") {
  if (std::getenv("ROBOCSE_CRASH_DIR") == nullptr) return;
  std::fflush(stdout);
  ::_exit(crash::RunChild());
}

TEST_CASE("Store keeps every acknowledged batch whole across kill -9 of its process") {
  robocse::testing::TempDir tmp("store_crash");
  crash::Options o;
  o.dir = tmp.db();
  o.child_argv = {"/proc/self/exe", kChildCase, "--out", "/dev/null"};
  o.progress = [](const std::string& line) { UNSCOPED_INFO(line); };
  o.kills = 6;
  o.writers = 3;
  o.min_run_ms = 50;
  o.max_run_ms = 200;
  o.seed = 42;
  crash::Report r = crash::Run(o);
  INFO(r.error);
  REQUIRE(r.ok);
  CHECK(r.kills == 6);
  CHECK(r.acked_batches > 0);
  CHECK(r.final_last_seq >= r.acked_observations);
}
