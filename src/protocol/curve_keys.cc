// CurveZMQ key files: parsing and checks (include/robocse/curve_keys.h).
#include "robocse/curve_keys.h"

#include <sys/stat.h>
#include <zmq.h>

#include <cstdint>
#include <fstream>

namespace robocse {

bool IsZ85Key(const std::string& key) {
  uint8_t bin[32];
  return key.size() == 40 && zmq_z85_decode(bin, key.c_str()) != nullptr;
}

namespace {

// A line's first word, or "" for a blank or comment line. Z85 keys hold
// '#', so a comment starts only a line or a word: "KEY  # robot 7".
std::string FirstWord(const std::string& line, size_t from = 0) {
  const char* blanks = " \t\r\n";
  const size_t b = line.find_first_not_of(blanks, from);
  if (b == std::string::npos || line[b] == '#') return {};
  const size_t e = line.find_first_of(blanks, b);
  return line.substr(b, e == std::string::npos ? std::string::npos : e - b);
}

}  // namespace

Result<CurveKeyPair> ReadCurveKeyPairFile(const std::string& path) {
  struct stat st;
  if (stat(path.c_str(), &st) != 0) return Status::IOError("cannot read key file " + path);
  if (st.st_mode & S_IRWXO) {
    return Status::InvalidArgument("key file " + path +
                                   " holds a secret key but others may access it; run: chmod 600 " + path);
  }
  std::ifstream in(path);
  if (!in) return Status::IOError("cannot read key file " + path);
  CurveKeyPair keys;
  std::string line;
  size_t n = 0;
  while (std::getline(in, line)) {
    ++n;
    if (FirstWord(line).empty()) continue;
    const size_t colon = line.find(':');
    const std::string name = colon == std::string::npos ? "" : FirstWord(line.substr(0, colon));
    const std::string value = colon == std::string::npos ? "" : FirstWord(line, colon + 1);
    std::string* out = name == "public" ? &keys.public_key : name == "secret" ? &keys.secret_key : nullptr;
    if (!out || !IsZ85Key(value)) {
      return Status::InvalidArgument("key file " + path + " line " + std::to_string(n) +
                                     ": expected 'public: KEY' or 'secret: KEY' with a 40-character Z85 key");
    }
    *out = value;
  }
  if (keys.secret_key.empty()) return Status::InvalidArgument("key file " + path + " has no 'secret:' line");
  char derived[41];
  if (zmq_curve_public(derived, keys.secret_key.c_str()) != 0) {
    return Status::InvalidArgument("key file " + path + ": cannot derive the public key (libzmq without CURVE?)");
  }
  if (keys.public_key.empty()) keys.public_key = derived;
  if (keys.public_key != derived) {
    return Status::InvalidArgument("key file " + path + ": the public key does not belong to the secret key");
  }
  return keys;
}

Result<std::vector<std::string>> ReadCurveKeyList(const std::string& path) {
  std::ifstream in(path);
  if (!in) return Status::IOError("cannot read key list " + path);
  std::vector<std::string> keys;
  std::string line;
  size_t n = 0;
  while (std::getline(in, line)) {
    ++n;
    line = FirstWord(line);
    if (line.empty()) continue;
    if (!IsZ85Key(line)) {
      return Status::InvalidArgument("key list " + path + " line " + std::to_string(n) +
                                     ": not a 40-character Z85 public key");
    }
    keys.push_back(line);
  }
  return keys;
}

}  // namespace robocse
