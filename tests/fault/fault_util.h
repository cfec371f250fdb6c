// Helpers of the fault tests: a temp folder, the robocsed binary, the seed.
#pragma once

#include <stdlib.h>

#include <catch2/catch.hpp>
#include <chrono>
#include <cstdint>
#include <cstdio>
#include <filesystem>
#include <string>

#include "temp_dir.h"

namespace robocse::testing {

inline const std::string kDaemon = std::string(ROBOCSE_BIN_DIR) + "/robocsed";

// The seed of a test's random choices: ROBOCSE_FAULT_SEED when set (to
// replay a run), else `fallback`. Printed, so a failing run can be replayed.
inline uint64_t FaultSeed(const char* test, uint64_t fallback) {
  const char* env = std::getenv("ROBOCSE_FAULT_SEED");
  const uint64_t seed = env != nullptr ? std::strtoull(env, nullptr, 10) : fallback;
  std::printf("%s: seed %llu (set ROBOCSE_FAULT_SEED to replay)\n", test, static_cast<unsigned long long>(seed));
  std::fflush(stdout);
  return seed;
}

}  // namespace robocse::testing
