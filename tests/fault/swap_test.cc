// Snapshot swaps under 64 concurrent clients: the online trainer publishes
// and an admin restores an exported snapshot while every client queries;
// every reply is a well-formed answer from one version or a documented
// error, versions never go backwards, and a restored version answers as the
// exported one did (chaos_harness.h, RunSwaps).
#include <catch2/catch.hpp>

#include "harness/chaos_harness.h"
#include "fault/fault_util.h"

using namespace robocse;
using namespace robocse::testing;

TEST_CASE("64 clients querying through snapshot publishes and restores get valid answers from one version each") {
  TempDir dir;
  chaos::SwapOptions o;
  o.daemon = kDaemon;
  o.dir = dir.path();
  o.clients = 64;
  o.seconds = 2.0;
  o.restores = 2;
  o.seed = FaultSeed("snapshot swaps", 20261213);
  const chaos::SwapReport r = chaos::RunSwaps(o);
  INFO(r.error);
  REQUIRE(r.ok);
  CHECK(r.answers > 0);
  CHECK(r.versions_seen >= 3);
  REQUIRE(r.restores.size() == 2);
  for (const auto& [exported, restored] : r.restores) CHECK(restored > exported);
  CHECK(r.corrupt_refused == 4);
  CHECK(r.max_in_flight <= 4);
  CHECK(r.exit_status == 0);
  UNSCOPED_INFO(r.replies << " replies, " << r.same_version_checks << " same-version comparisons, "
                          << r.restore_probe_checks << " restored-probe comparisons");
}
