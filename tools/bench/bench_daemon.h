// Helpers shared by the benchmarks that run the real robocsed binary
// (bench_freshness, bench_restart, ...): the child process itself
// (harness::DaemonProcess, tools/harness/daemon_process.h); reading the
// stats reply; percentiles; a process's memory and CPU; finding the shared
// datasets.
//
// Thread-safety: the free functions are thread-safe.
#pragma once

#include <signal.h>
#include <unistd.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <memory>
#include <random>
#include <string>
#include <vector>

#include "harness/daemon_process.h"
#include "robocse/client.h"
#include "robocse/protocol.h"
#include "robocse/status.h"
#include "robocse/triples.h"

namespace robocse::bench {

using Clock = std::chrono::steady_clock;

inline double SecondsBetween(Clock::time_point a, Clock::time_point b) {
  return std::chrono::duration<double>(b - a).count();
}

// `t` plus `seconds`.
inline Clock::time_point Plus(Clock::time_point t, double seconds) {
  return t + std::chrono::duration_cast<Clock::duration>(std::chrono::duration<double>(seconds));
}

using harness::DaemonProcess;
using harness::DefaultDaemonPath;
using harness::ExecutableDir;

// The shared dataset file `relative` (e.g. "robocse-thor-u/train.txt"):
// ../shared/data from the working directory (the project's root), then the
// data folder the build was configured with; "" when neither has it.
inline std::string FindDataFile(const std::string& relative) {
  std::vector<std::string> roots = {"../shared/data"};
#ifdef ROBOCSE_DATA_DIR
  roots.push_back(ROBOCSE_DATA_DIR);
#endif
  for (const auto& root : roots) {
    const std::filesystem::path p = std::filesystem::path(root) / relative;
    if (std::filesystem::exists(p)) return p.string();
  }
  return "";
}

// The q-quantile (0..1) of `v` by nearest rank; 0 for an empty vector.
// Sorts v.
inline double Percentile(std::vector<double>& v, double q) {
  if (v.empty()) return 0;
  std::sort(v.begin(), v.end());
  size_t i = static_cast<size_t>(std::ceil(q * static_cast<double>(v.size())));
  i = std::min(v.size() - 1, i == 0 ? 0 : i - 1);
  return v[i];
}

// Bytes of the regular files under `dir` (what `du --apparent-size` counts).
inline uint64_t DirectoryBytes(const std::string& dir) {
  uint64_t total = 0;
  std::error_code ec;
  for (auto it = std::filesystem::recursive_directory_iterator(dir, ec);
       !ec && it != std::filesystem::recursive_directory_iterator(); it.increment(ec)) {
    if (it->is_regular_file(ec)) total += it->file_size(ec);
  }
  return total;
}

// x's names, as an observe request carries them.
inline protocol::NamedTriple NamedOf(const Triple& x, const Vocabulary& entities, const Vocabulary& relations) {
  auto [h, r, t] = TripleNames(x, entities, relations);
  return {std::move(h), std::move(r), std::move(t)};
}

// The first `limit` triples of a triple file, by name; on failure prints
// "PROGRAM: error" and exits 1.
inline std::vector<protocol::NamedTriple> ReadNamedTriplesOrExit(const char* program, const std::string& path,
                                                                 size_t limit = SIZE_MAX) {
  Vocabulary e, r;
  Result<TripleFile> f = ReadTripleFile(path, &e, &r, UnknownNames::kAdd);
  if (!f.ok()) {
    std::fprintf(stderr, "%s: %s\n", program, f.status().ToString().c_str());
    std::exit(1);
  }
  std::vector<protocol::NamedTriple> out;
  out.reserve(std::min(limit, f->triples.size()));
  for (const Triple& x : f->triples) {
    if (out.size() == limit) break;
    out.push_back(NamedOf(x, e, r));
  }
  return out;
}

// A client of `endpoint`; on failure prints "PROGRAM: error" and exits 1.
inline std::unique_ptr<Client> ConnectOrExit(const char* program, const std::string& endpoint, int timeout_ms,
                                             int retries) {
  ClientOptions o;
  o.endpoint = endpoint;
  o.timeout_ms = timeout_ms;
  o.retries = retries;
  Result<std::unique_ptr<Client>> c = Client::Create(o);
  if (!c.ok()) {
    std::fprintf(stderr, "%s: %s\n", program, c.status().ToString().c_str());
    std::exit(1);
  }
  return std::move(c).value();
}

// The completion query of a known triple: (h, r, ?) or (?, r, t), each
// with probability 1/2 from `rng`.
inline protocol::QueryRequest CompletionQueryOf(const protocol::NamedTriple& x, uint32_t k, std::mt19937_64& rng) {
  protocol::QueryRequest q;
  q.k = k;
  q.r = x.r;
  if (rng() & 1) {
    q.h = x.h;
    q.missing = protocol::Slot::kTail;
  } else {
    q.t = x.t;
    q.missing = protocol::Slot::kHead;
  }
  return q;
}

// The stats reply, decoded (protocol::DecodeStatsReply).
inline Result<protocol::StatsReply> Stats(Client& client) {
  Result<RawReply> raw = client.Stats();
  if (!raw.ok()) return raw.status();
  return protocol::DecodeStatsReply(raw->bytes);
}

// Resident and peak resident bytes of process `pid` (VmRSS, VmHWM of
// /proc/PID/status); 0 when unreadable.
inline void ProcessMemory(pid_t pid, uint64_t* rss, uint64_t* hwm) {
  *rss = *hwm = 0;
  FILE* f = std::fopen(("/proc/" + std::to_string(pid) + "/status").c_str(), "r");
  if (!f) return;
  char line[256];
  while (std::fgets(line, sizeof line, f)) {
    unsigned long long kb = 0;
    if (std::sscanf(line, "VmRSS: %llu kB", &kb) == 1) *rss = kb * 1024;
    if (std::sscanf(line, "VmHWM: %llu kB", &kb) == 1) *hwm = kb * 1024;
  }
  std::fclose(f);
}

// Bytes process `pid` caused to be written to storage (write_bytes of
// /proc/PID/io); 0 when unreadable.
inline uint64_t WrittenBytes(pid_t pid) {
  FILE* f = std::fopen(("/proc/" + std::to_string(pid) + "/io").c_str(), "r");
  if (!f) return 0;
  char line[256];
  unsigned long long v = 0;
  while (std::fgets(line, sizeof line, f)) {
    if (std::sscanf(line, "write_bytes: %llu", &v) == 1) break;
  }
  std::fclose(f);
  return v;
}

// CPU seconds (user + system, every thread) process `pid` has used, from
// /proc/PID/stat; -1 when unreadable.
inline double ProcessCpuSeconds(pid_t pid) {
  FILE* f = std::fopen(("/proc/" + std::to_string(pid) + "/stat").c_str(), "r");
  if (!f) return -1;
  char buf[1024];
  const size_t n = std::fread(buf, 1, sizeof buf - 1, f);
  std::fclose(f);
  buf[n] = '\0';
  // Fields after the command name, which is in parentheses and may hold spaces.
  const char* p = std::strrchr(buf, ')');
  if (!p) return -1;
  unsigned long long utime = 0, stime = 0;
  // state ppid pgrp session tty tpgid flags minflt cminflt majflt cmajflt utime stime
  if (std::sscanf(p + 2, "%*c %*d %*d %*d %*d %*d %*u %*u %*u %*u %*u %llu %llu", &utime, &stime) != 2) return -1;
  return static_cast<double>(utime + stime) / static_cast<double>(::sysconf(_SC_CLK_TCK));
}

}  // namespace robocse::bench
