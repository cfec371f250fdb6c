// `robocse experiment NAME ...`: the experiments register themselves here,
// one file each, and cmd_experiment.cc turns each into a CLI11 subcommand of
// `experiment` (so `robocse experiment NAME --help` documents its flags).
//
//   static robocse::cli::RegisterExperiment reg("continual", "Continual learning ...",
//       [](CLI::App& app) {
//         auto a = std::make_shared<Args>();
//         app.add_option("--data", a->data, "...")->required();
//         return [a] { return RunContinual(*a); };   // returns the exit code
//       });
//
// `setup` receives the experiment's own subcommand (named NAME) and returns
// the runner called when that subcommand was given.
#pragma once

#include <string>
#include <vector>

#include "robocse/command.h"

namespace robocse::cli {

// All registered experiments, in registration order.
std::vector<CommandInfo>& Experiments();

struct RegisterExperiment {
  RegisterExperiment(std::string name, std::string description, Setup setup) {
    Experiments().push_back({std::move(name), std::move(description), std::move(setup)});
  }
};

}  // namespace robocse::cli
