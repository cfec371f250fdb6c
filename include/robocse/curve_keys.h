// CurveZMQ key files, shared by the daemon and its clients: the key pair
// file `robocse keygen` writes and the allowlists of client public keys.
#pragma once

#include <string>
#include <vector>

#include "robocse/status.h"

namespace robocse {

// A CurveZMQ key pair, each key in Z85 (40 characters).
struct CurveKeyPair {
  std::string public_key;
  std::string secret_key;
};

// Whether `key` is a well-formed Z85 CurveZMQ key (40 characters that
// decode to 32 bytes).
bool IsZ85Key(const std::string& key);

// Reads a key pair file written by `robocse keygen`: lines "public: KEY"
// and "secret: KEY", '#' comments. IOError when it cannot be read,
// InvalidArgument when it is malformed, the keys do not belong together,
// or the file is readable or writable by others (its mode must not grant
// any permission to "other"; chmod 600 it).
Result<CurveKeyPair> ReadCurveKeyPairFile(const std::string& path);

// Reads an allowlist: one Z85 public key per line; '#' starts a comment,
// blank lines are skipped. IOError when it cannot be read,
// InvalidArgument naming the line of a malformed key.
Result<std::vector<std::string>> ReadCurveKeyList(const std::string& path);

}  // namespace robocse
