// robocse keygen: a new CurveZMQ key pair for robocsed (--curve-secret-key-file)
// or for a client (--key-file), in a file only its owner may read.
#include <cstdio>
#include <memory>
#include <string>

#include "robocse/client.h"
#include "robocse/command.h"

namespace robocse::cli {
namespace {

struct KeygenArgs {
  std::string out;
  bool force = false;
};

Command keygen("keygen", "Write a new CurveZMQ key pair (mode 600) and print its public key", [](CLI::App& app) {
  auto a = std::make_shared<KeygenArgs>();
  app.add_option("--out", a->out, "the key pair file to write")->required();
  app.add_flag("--force", a->force, "replace an existing file");
  return [a] {
    Result<std::string> public_key = WriteNewKeyFile(a->out, a->force);
    if (!public_key.ok()) {
      std::fprintf(stderr, "robocse keygen: %s\n", public_key.status().ToString().c_str());
      return public_key.status().code() == StatusCode::kInvalidArgument ? kExitUsage : kExitFailure;
    }
    // The public key alone on stdout, so scripts can capture it.
    std::printf("%s\n", public_key->c_str());
    std::fprintf(stderr, "robocse keygen: wrote %s (mode 600); share only the public key above\n", a->out.c_str());
    return kExitOk;
  };
});

}  // namespace
}  // namespace robocse::cli
