// The robocse tool's subcommands register themselves here, one file each
// (cmd_*.cc), so main.cc never lists them.
//
//   static robocse::cli::Command reg("train", "Train a model offline", [](CLI::App& app) {
//     auto opts = std::make_shared<Options>();
//     app.add_option("--train", opts->train, "...")->required();
//     return [opts] { return RunTrain(*opts); };   // returns the exit code
//   });
#pragma once

#include <CLI/CLI.hpp>
#include <functional>
#include <string>
#include <vector>

namespace robocse::cli {

// Exit codes of the robocse tool (README, "Exit codes").
inline constexpr int kExitOk = 0;
inline constexpr int kExitFailure = 1;      // the operation failed; stderr says why
inline constexpr int kExitUsage = 2;        // bad arguments; stderr shows usage
inline constexpr int kExitUnavailable = 3;  // the daemon did not answer within the timeout

using Runner = std::function<int()>;
using Setup = std::function<Runner(CLI::App&)>;

struct CommandInfo {
  std::string name;
  std::string description;
  Setup setup;
};

// All registered subcommands, in registration order.
std::vector<CommandInfo>& Commands();

struct Command {
  Command(std::string name, std::string description, Setup setup) {
    Commands().push_back({std::move(name), std::move(description), std::move(setup)});
  }
};

}  // namespace robocse::cli
