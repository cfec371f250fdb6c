// The small form of the crash test: real child processes killed with
// SIGKILL while several writers stream (see crash_harness.h). The child is
// this same test binary, re-executed on the hidden test case below.
#include <catch2/catch.hpp>

#include "harness/crash_harness.h"
#include "store/test_util.h"

using namespace robocse;

namespace {
constexpr const char* kChildCase = "store crash test child";

// Six kills of three writers, run on this binary's hidden child case.
crash::Options SmallRun(const robocse::testing::TempDir& tmp, uint64_t seed, int max_run_ms) {
  crash::Options o;
  o.dir = tmp.db();
  o.child_argv = {"/proc/self/exe", kChildCase, "--out", "/dev/null"};
  o.progress = [](const std::string& line) { UNSCOPED_INFO(line); };
  o.kills = 6;
  o.writers = 3;
  o.min_run_ms = 50;
  o.max_run_ms = max_run_ms;
  o.seed = seed;
  return o;
}
}  // namespace

// Hidden ([.]): run only by name, by the parent below.
TEST_CASE("store crash test child", "[.]") {
  if (std::getenv("ROBOCSE_CRASH_DIR") == nullptr) return;
  std::fflush(stdout);
  ::_exit(crash::RunChild());
}

TEST_CASE("Store keeps every acknowledged batch whole across kill -9 of its process") {
  robocse::testing::TempDir tmp("store_crash");
  const crash::Options o = SmallRun(tmp, 42, 200);
  crash::Report r = crash::Run(o);
  INFO(r.error);
  REQUIRE(r.ok);
  CHECK(r.kills == 6);
  CHECK(r.acked_batches > 0);
  CHECK(r.final_last_seq >= r.acked_observations);
}

TEST_CASE("Store loses and doubles no count across kill -9 while retention folds and compacts the log") {
  robocse::testing::TempDir tmp("store_crash_fold");
  crash::Options o = SmallRun(tmp, 7, 250);
  o.retention_observations = 500;
  crash::Report r = crash::Run(o);
  INFO(r.error);
  REQUIRE(r.ok);
  CHECK(r.kills == 6);
  CHECK(r.final_log_start_seq > 1);      // the child did fold
  CHECK(r.folded_acked_batches > 0);     // acknowledged batches were checked through the counts
  CHECK(r.final_last_seq == r.acked_observations);
}
