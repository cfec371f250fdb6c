// Helpers shared by the benchmarks that run the real robocsed binary
// (bench_freshness, bench_restart): starting it as a child process on a
// loopback port, reading the endpoint it bound, stopping it; reading the
// stats reply; percentiles; finding the shared datasets.
//
// Thread-safety: DaemonProcess is not thread-safe; the free functions are.
#pragma once

#include <fcntl.h>
#include <poll.h>
#include <signal.h>
#include <spawn.h>
#include <sys/wait.h>
#include <unistd.h>

#include <algorithm>
#include <cerrno>
#include <chrono>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <nlohmann/json.hpp>
#include <optional>
#include <string>
#include <thread>
#include <vector>

#include "robocse/client.h"
#include "robocse/status.h"

extern char** environ;

namespace robocse::bench {

using Clock = std::chrono::steady_clock;

inline double SecondsBetween(Clock::time_point a, Clock::time_point b) {
  return std::chrono::duration<double>(b - a).count();
}

// `t` plus `seconds`.
inline Clock::time_point Plus(Clock::time_point t, double seconds) {
  return t + std::chrono::duration_cast<Clock::duration>(std::chrono::duration<double>(seconds));
}

// The folder holding the running executable (build/bin), or "." when
// /proc/self/exe cannot be read.
inline std::string ExecutableDir() {
  std::error_code ec;
  const std::filesystem::path exe = std::filesystem::read_symlink("/proc/self/exe", ec);
  if (ec) return ".";
  return exe.parent_path().string();
}

// robocsed next to this executable.
inline std::string DefaultDaemonPath() { return ExecutableDir() + "/robocsed"; }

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

// The stats reply as JSON (msgpack maps with string keys become objects).
inline Result<nlohmann::json> StatsJson(Client& client) {
  Result<RawReply> raw = client.Stats();
  if (!raw.ok()) return raw.status();
  try {
    return nlohmann::json::from_msgpack(raw->bytes);
  } catch (const nlohmann::json::exception& e) {
    return Status::Internal(std::string("stats reply is not msgpack: ") + e.what());
  }
}

// A number from a JSON object, or `fallback` when absent, null or not a
// number.
inline double JsonNumber(const nlohmann::json& j, const char* key, double fallback = 0) {
  if (!j.is_object()) return fallback;
  auto it = j.find(key);
  if (it == j.end() || !it->is_number()) return fallback;
  return it->get<double>();
}

// The children started by DaemonProcess and not yet stopped; killed at
// exit() (a benchmark that fails exits without unwinding), so none is left
// running.
inline std::vector<pid_t>& LiveChildren() {
  static std::vector<pid_t> pids;
  return pids;
}
inline void KillLiveChildren() {
  for (pid_t p : LiveChildren()) ::kill(p, SIGKILL);
  LiveChildren().clear();
}

// One robocsed child process. Its stdout is read for the line
// "robocsed listening on ENDPOINT"; its stderr (the log) goes to a file.
// The destructor kills a child still running (SIGKILL) and reaps it.
class DaemonProcess {
 public:
  DaemonProcess() = default;
  DaemonProcess(const DaemonProcess&) = delete;
  DaemonProcess& operator=(const DaemonProcess&) = delete;
  ~DaemonProcess() {
    if (pid_ > 0) Stop(SIGKILL, 5.0);
    if (out_fd_ >= 0) ::close(out_fd_);
  }

  // Starts `path` with `args` (argv[1..]); stderr is appended to
  // `log_path`. IOError when it cannot be started.
  Status Start(const std::string& path, const std::vector<std::string>& args, const std::string& log_path) {
    if (pid_ > 0) return Status::NotReady("already started");
    int out[2];
    if (::pipe2(out, O_CLOEXEC) != 0) return Status::IOError(std::string("pipe: ") + std::strerror(errno));
    posix_spawn_file_actions_t fa;
    posix_spawn_file_actions_init(&fa);
    posix_spawn_file_actions_adddup2(&fa, out[1], STDOUT_FILENO);
    posix_spawn_file_actions_addclose(&fa, out[0]);
    posix_spawn_file_actions_addclose(&fa, out[1]);
    posix_spawn_file_actions_addopen(&fa, STDERR_FILENO, log_path.c_str(), O_WRONLY | O_CREAT | O_APPEND, 0644);
    std::vector<std::string> argv_s;
    argv_s.push_back(path);
    argv_s.insert(argv_s.end(), args.begin(), args.end());
    std::vector<char*> argv;
    for (auto& a : argv_s) argv.push_back(a.data());
    argv.push_back(nullptr);
    pid_t pid = 0;
    const int rc = posix_spawn(&pid, path.c_str(), &fa, nullptr, argv.data(), environ);
    posix_spawn_file_actions_destroy(&fa);
    ::close(out[1]);
    if (rc != 0) {
      ::close(out[0]);
      return Status::IOError("cannot start " + path + ": " + std::strerror(rc));
    }
    pid_ = pid;
    out_fd_ = out[0];
    // The list first, then the handler: exit() runs the handler before it
    // destroys the list.
    LiveChildren().push_back(pid);
    static const bool registered = std::atexit(KillLiveChildren) == 0;
    (void)registered;
    line_.clear();
    return Status::OK();
  }

  // Waits up to `timeout_s` for the listening line and returns the
  // endpoint. Unavailable on timeout, IOError when the child exited.
  Result<std::string> WaitListening(double timeout_s) {
    const std::string marker = "robocsed listening on ";
    const auto deadline = Plus(Clock::now(), timeout_s);
    while (true) {
      const size_t nl = line_.find('\n');
      if (nl != std::string::npos) {
        const std::string line = line_.substr(0, nl);
        line_.erase(0, nl + 1);
        if (line.rfind(marker, 0) == 0) return line.substr(marker.size());
        continue;
      }
      const double left = SecondsBetween(Clock::now(), deadline);
      if (left <= 0) return Status::Unavailable("robocsed did not report its endpoint in time");
      pollfd p{out_fd_, POLLIN, 0};
      const int n = ::poll(&p, 1, static_cast<int>(std::ceil(left * 1000)));
      if (n < 0 && errno == EINTR) continue;
      if (n <= 0) continue;
      char buf[512];
      const ssize_t got = ::read(out_fd_, buf, sizeof buf);
      if (got <= 0) return Status::IOError("robocsed exited before it listened (see its log)");
      line_.append(buf, static_cast<size_t>(got));
    }
  }

  // Sends `sig` and waits up to `timeout_s` for the exit, then SIGKILLs.
  // Returns the exit status as waitpid reports it, or -1 when not running.
  int Stop(int sig, double timeout_s) {
    if (pid_ <= 0) return -1;
    ::kill(pid_, sig);
    const auto deadline = Plus(Clock::now(), timeout_s);
    int status = 0;
    while (true) {
      const pid_t r = ::waitpid(pid_, &status, WNOHANG);
      if (r == pid_) break;
      if (r < 0 && errno != EINTR) {
        status = -1;
        break;
      }
      if (Clock::now() >= deadline) {
        ::kill(pid_, SIGKILL);
        ::waitpid(pid_, &status, 0);
        break;
      }
      std::this_thread::sleep_for(std::chrono::milliseconds(5));
    }
    Forget();
    if (out_fd_ >= 0) {
      ::close(out_fd_);
      out_fd_ = -1;
    }
    return status;
  }

  // Whether the child is still running (reaps it when it has exited).
  bool Running() {
    if (pid_ <= 0) return false;
    int status = 0;
    if (::waitpid(pid_, &status, WNOHANG) == pid_) {
      Forget();
      return false;
    }
    return true;
  }

  pid_t pid() const { return pid_; }

 private:
  // The child is gone: no longer ours to kill.
  void Forget() {
    auto& live = LiveChildren();
    live.erase(std::remove(live.begin(), live.end(), pid_), live.end());
    pid_ = -1;
  }

  pid_t pid_ = -1;
  int out_fd_ = -1;
  std::string line_;  // stdout read but not yet split into lines
};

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
