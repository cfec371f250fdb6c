// `robocse version`: what this build is.
#include <cstdio>

#include "robocse/command.h"

namespace {

robocse::cli::Command reg("version", "Print the tool's version and the protocol it speaks", [](CLI::App&) {
  return [] {
    std::printf("robocse 0.1.0 (protocol 1)\n");
    return robocse::cli::kExitOk;
  };
});

}  // namespace
