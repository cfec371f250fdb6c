// robocsed as a child process in the server tests: harness::DaemonProcess
// (tools/harness/daemon_process.h) started and read with Catch2 checks.
#pragma once

#include <catch2/catch.hpp>
#include <memory>
#include <string>
#include <vector>

#include "harness/daemon_process.h"

namespace robocse::testing {

using harness::DaemonProcess;

inline const std::string kDaemon = std::string(ROBOCSE_BIN_DIR) + "/robocsed";

// robocsed started with `args`, its log appended to `log_path`.
inline std::unique_ptr<DaemonProcess> StartDaemon(const std::vector<std::string>& args, const std::string& log_path) {
  auto p = std::make_unique<DaemonProcess>();
  const Status s = p->Start(kDaemon, args, log_path);
  INFO(s.ToString());
  REQUIRE(s.ok());
  return p;
}

// The endpoint it listens on, or "" (the reason in the test's output) when
// it printed none within `timeout_s` seconds.
inline std::string WaitForEndpoint(DaemonProcess& p, double timeout_s = 20) {
  Result<std::string> ep = p.WaitListening(timeout_s);
  if (!ep.ok()) {
    UNSCOPED_INFO(ep.status().ToString());
    return "";
  }
  return *ep;
}

}  // namespace robocse::testing
