// Helpers shared by the store tests: temporary directories, batch builders,
// and (store/fault_fs.h) a RocksDB FileSystem that fails writes on demand.
#pragma once

#include <atomic>
#include <filesystem>
#include <memory>
#include <random>
#include <string>
#include <string_view>
#include <unistd.h>

#include "robocse/store.h"
#include "store/fault_fs.h"

#include "temp_dir.h"

namespace robocse::testing {

// prefix followed by the decimal digits of n ("e" + std::to_string(n) trips
// a false -Wrestrict in g++ 12).
inline std::string Num(std::string_view prefix, long long n) {
  std::string s(prefix);
  s.append(std::to_string(n));
  return s;
}

inline ObserveBatch MakeBatch(std::initializer_list<std::array<std::string, 3>> triples, std::string env = "",
                              std::string source = "", std::string batch_id = "", int64_t time = 0) {
  ObserveBatch b;
  b.triples.assign(triples.begin(), triples.end());
  b.env = std::move(env);
  b.source = std::move(source);
  b.batch_id = std::move(batch_id);
  b.time_unix_ms = time;
  return b;
}

}  // namespace robocse::testing
