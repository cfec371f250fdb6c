// robocse: the command-line tool. Each subcommand lives in its own cmd_*.cc.
#include <algorithm>
#include <cstdio>
#include <map>

#include "robocse/command.h"

namespace robocse::cli {

std::vector<CommandInfo>& Commands() {
  static std::vector<CommandInfo> commands;
  return commands;
}

}  // namespace robocse::cli

int main(int argc, char** argv) {
  using namespace robocse::cli;
  CLI::App app{"robocse: train, evaluate and query robot common-sense embeddings"};
  app.require_subcommand(1);
  app.set_version_flag("--version", "robocse 0.1.0");

  auto commands = Commands();
  std::sort(commands.begin(), commands.end(),
            [](const CommandInfo& a, const CommandInfo& b) { return a.name < b.name; });
  std::map<CLI::App*, Runner> runners;
  for (auto& c : commands) {
    CLI::App* sub = app.add_subcommand(c.name, c.description);
    runners[sub] = c.setup(*sub);
  }
  try {
    app.parse(argc, argv);
  } catch (const CLI::ParseError& e) {
    int code = app.exit(e);
    return code == 0 ? kExitOk : kExitUsage;
  }
  for (auto& [sub, run] : runners) {
    if (sub->parsed()) {
      try {
        return run();
      } catch (const std::exception& e) {
        std::fprintf(stderr, "robocse %s: %s\n", sub->get_name().c_str(), e.what());
        return kExitFailure;
      }
    }
  }
  return kExitUsage;
}
