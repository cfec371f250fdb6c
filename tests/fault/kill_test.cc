// kill -9 of the real robocsed while clients stream observations and
// queries: nothing acknowledged is lost, and the restarted daemon serves its
// newest persisted snapshot at once and resumes training from it
// (chaos_harness.h, RunKills). The long form is build/bin/daemon_chaos.
#include <catch2/catch.hpp>

#include "harness/chaos_harness.h"
#include "fault/fault_util.h"

using namespace robocse;
using namespace robocse::testing;

TEST_CASE("robocsed loses no acknowledged observation and serves its newest snapshot across kill -9") {
  TempDir dir;
  chaos::KillOptions o;
  o.daemon = kDaemon;
  o.dir = dir.path();
  o.kills = 4;
  o.writers = 3;
  o.queriers = 2;
  o.min_run_ms = 300;
  o.max_run_ms = 700;
  o.early_kill_fraction = 0.2;
  o.term_kill_fraction = 0.2;
  o.seed = FaultSeed("kill -9", 20261213);
  o.progress = [](const std::string& line) { UNSCOPED_INFO(line); };
  const chaos::KillReport r = chaos::RunKills(o);
  INFO(r.error);
  REQUIRE(r.ok);
  CHECK(r.kills == 4);
  CHECK(r.acked_batches > 0);
  CHECK(r.queries_answered > 0);
  // At least one restart found a persisted snapshot, served it at once and
  // resumed from it; every restart was checked against the store.
  CHECK(r.resumed_from_snapshot >= 1);
  CHECK(r.restarts_checked == r.kills - r.early_kills + 1);
  CHECK(r.final_exit_status == 0);
  CHECK(r.final_last_seq >= r.acked_observations);
}
