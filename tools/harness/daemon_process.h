// The real robocsed binary as a child process, for the tests, benchmarks
// and crash tools that run it: started on the arguments given, its stdout
// read for the line "robocsed listening on ENDPOINT", its stderr (the log)
// appended to a file, signalled, waited for, killed. A child still running
// when its DaemonProcess is destroyed, or when the process exits (a
// benchmark that fails exits without unwinding), is killed with SIGKILL.
//
// Thread-safety: a DaemonProcess is used by one thread at a time.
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
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <mutex>
#include <string>
#include <thread>
#include <vector>

#include "robocse/status.h"

extern char** environ;

namespace robocse::harness {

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

class DaemonProcess {
 public:
  using Clock = std::chrono::steady_clock;

  DaemonProcess() = default;
  DaemonProcess(const DaemonProcess&) = delete;
  DaemonProcess& operator=(const DaemonProcess&) = delete;
  ~DaemonProcess() {
    Kill();
    if (out_fd_ >= 0) ::close(out_fd_);
  }

  // Starts `binary` with `args` (argv[1..]); its stderr is appended to
  // `log_path`. IOError when it cannot be started.
  Status Start(const std::string& binary, const std::vector<std::string>& args, const std::string& log_path) {
    if (pid_ > 0) return Status::NotReady("already started");
    if (::access(binary.c_str(), X_OK) != 0) return Status::IOError("cannot execute " + binary);
    int out[2];
    if (::pipe2(out, O_CLOEXEC) != 0) return Status::IOError(std::string("pipe: ") + std::strerror(errno));
    posix_spawn_file_actions_t fa;
    posix_spawn_file_actions_init(&fa);
    posix_spawn_file_actions_adddup2(&fa, out[1], STDOUT_FILENO);
    posix_spawn_file_actions_addopen(&fa, STDERR_FILENO, log_path.c_str(), O_WRONLY | O_CREAT | O_APPEND, 0644);
    std::vector<std::string> strings = {binary};
    strings.insert(strings.end(), args.begin(), args.end());
    std::vector<char*> argv;
    for (auto& s : strings) argv.push_back(s.data());
    argv.push_back(nullptr);
    pid_t pid = 0;
    const int rc = posix_spawn(&pid, binary.c_str(), &fa, nullptr, argv.data(), environ);
    posix_spawn_file_actions_destroy(&fa);
    ::close(out[1]);
    if (rc != 0) {
      ::close(out[0]);
      return Status::IOError("cannot start " + binary + ": " + std::strerror(rc));
    }
    pid_ = pid;
    out_fd_ = out[0];
    exit_status_ = -1;
    started_ = Clock::now();
    line_.clear();
    Live(+1, pid);
    return Status::OK();
  }

  // Waits up to `timeout_s` for the listening line and returns its
  // endpoint. Unavailable on timeout, IOError when the child ended first.
  Result<std::string> WaitListening(double timeout_s) {
    const std::string marker = "robocsed listening on ";
    const auto deadline = Clock::now() + std::chrono::duration_cast<Clock::duration>(
                                             std::chrono::duration<double>(timeout_s));
    while (true) {
      const size_t nl = line_.find('\n');
      if (nl != std::string::npos) {
        const std::string line = line_.substr(0, nl);
        line_.erase(0, nl + 1);
        if (line.rfind(marker, 0) == 0) return line.substr(marker.size());
        continue;
      }
      const double left = std::chrono::duration<double>(deadline - Clock::now()).count();
      if (left <= 0) return Status::Unavailable("robocsed did not report its endpoint in time");
      pollfd p{out_fd_, POLLIN, 0};
      const int n = ::poll(&p, 1, static_cast<int>(std::ceil(std::min(left, 0.1) * 1000)));
      if (n < 0 && errno == EINTR) continue;
      if (n <= 0) continue;
      char buf[512];
      const ssize_t got = ::read(out_fd_, buf, sizeof buf);
      if (got <= 0) {
        std::string why = "robocsed ended before it listened (see its log)";
        if (!Running()) why += "; exit status " + std::to_string(exit_status_);
        return Status::IOError(why);
      }
      line_.append(buf, static_cast<size_t>(got));
    }
  }

  // Whether the child is still running (reaps it when it has ended).
  bool Running() {
    if (pid_ <= 0) return false;
    int status = 0;
    if (::waitpid(pid_, &status, WNOHANG) == pid_) {
      Reaped(status);
      return false;
    }
    return true;
  }

  // Sends `sig` without waiting.
  void Send(int sig) {
    if (Running()) ::kill(pid_, sig);
  }

  // Waits up to `timeout_s` for the child to end: its exit status, or -1
  // when it is still running.
  int Wait(double timeout_s) {
    const auto deadline = Clock::now() + std::chrono::duration_cast<Clock::duration>(
                                             std::chrono::duration<double>(timeout_s));
    while (Running()) {
      if (Clock::now() >= deadline) return -1;
      std::this_thread::sleep_for(std::chrono::milliseconds(5));
    }
    return exit_status_;
  }

  // Sends `sig` and waits up to `timeout_s`: the exit status, or -1 when
  // it did not end in time (it is then killed). When it had already ended,
  // the status it ended with.
  int Signal(int sig, double timeout_s) {
    if (!Running()) return exit_status_;
    ::kill(pid_, sig);
    const int status = Wait(timeout_s);
    if (status == -1) Kill();
    return status;
  }

  // SIGKILL and reap. False when it had already ended by itself
  // (exit_status() then says how).
  bool Kill() {
    if (!Running()) return false;
    ::kill(pid_, SIGKILL);
    int status = 0;
    ::waitpid(pid_, &status, 0);
    Reaped(status);
    return true;
  }

  // The exit code, or 128 + the signal that ended it; -1 while running.
  int exit_status() const { return exit_status_; }
  pid_t pid() const { return pid_; }
  double seconds_running() const { return std::chrono::duration<double>(Clock::now() - started_).count(); }

 private:
  void Reaped(int status) {
    exit_status_ = WIFEXITED(status) ? WEXITSTATUS(status) : 128 + WTERMSIG(status);
    Live(-1, pid_);
    pid_ = -1;
  }

  // The children started and not yet reaped, killed at exit().
  static void Live(int change, pid_t pid) {
    static std::mutex mu;
    static std::vector<pid_t> pids;
    static const bool registered = std::atexit([] {
      std::lock_guard<std::mutex> l(mu);
      for (pid_t p : pids) ::kill(p, SIGKILL);
      pids.clear();
    }) == 0;
    (void)registered;
    std::lock_guard<std::mutex> l(mu);
    if (change > 0) {
      pids.push_back(pid);
    } else {
      pids.erase(std::remove(pids.begin(), pids.end(), pid), pids.end());
    }
  }

  pid_t pid_ = -1;
  int out_fd_ = -1;
  int exit_status_ = -1;
  Clock::time_point started_ = Clock::now();
  std::string line_;  // stdout read but not yet split into lines
};

}  // namespace robocse::harness
