// The real robocsed binary as a child process, for the tests that run it.
#pragma once

#include <fcntl.h>
#include <poll.h>
#include <signal.h>
#include <sys/wait.h>
#include <unistd.h>

#include <catch2/catch.hpp>
#include <chrono>
#include <string>
#include <thread>
#include <vector>

namespace robocse::testing {

inline const std::string kDaemon = std::string(ROBOCSE_BIN_DIR) + "/robocsed";

// One robocsed process. Its stdout is read for the "listening on" line;
// its stderr (the log) goes to a file.
class DaemonProcess {
 public:
  DaemonProcess(const std::vector<std::string>& args, const std::string& log_path) {
    REQUIRE(access(kDaemon.c_str(), X_OK) == 0);
    int out[2];
    REQUIRE(pipe(out) == 0);
    pid_ = fork();
    REQUIRE(pid_ >= 0);
    if (pid_ == 0) {
      dup2(out[1], STDOUT_FILENO);
      int log = open(log_path.c_str(), O_WRONLY | O_CREAT | O_APPEND, 0644);
      if (log >= 0) dup2(log, STDERR_FILENO);
      close(out[0]);
      std::vector<char*> argv;
      argv.push_back(const_cast<char*>(kDaemon.c_str()));
      for (const auto& a : args) argv.push_back(const_cast<char*>(a.c_str()));
      argv.push_back(nullptr);
      execv(kDaemon.c_str(), argv.data());
      _exit(127);
    }
    close(out[1]);
    out_ = out[0];
  }

  ~DaemonProcess() {
    if (pid_ > 0) {
      kill(pid_, SIGKILL);
      waitpid(pid_, nullptr, 0);
    }
    if (out_ >= 0) close(out_);
  }

  // The endpoint from the "robocsed listening on ENDPOINT" line, or "" when
  // the process printed nothing within the timeout.
  std::string WaitForEndpoint(int timeout_ms = 20000) {
    std::string line;
    const auto deadline = std::chrono::steady_clock::now() + std::chrono::milliseconds(timeout_ms);
    while (std::chrono::steady_clock::now() < deadline) {
      pollfd p{out_, POLLIN, 0};
      if (poll(&p, 1, 100) <= 0) continue;
      char c;
      if (read(out_, &c, 1) != 1) return "";
      if (c == '\n') {
        const std::string prefix = "robocsed listening on ";
        if (line.rfind(prefix, 0) == 0) return line.substr(prefix.size());
        line.clear();
      } else {
        line += c;
      }
    }
    return "";
  }

  // Sends `sig` and returns the exit status, or -1 if it did not exit in time.
  int Signal(int sig, int timeout_ms = 20000) {
    kill(pid_, sig);
    return Wait(timeout_ms);
  }

  int Wait(int timeout_ms = 20000) {
    const auto deadline = std::chrono::steady_clock::now() + std::chrono::milliseconds(timeout_ms);
    while (std::chrono::steady_clock::now() < deadline) {
      int status = 0;
      pid_t r = waitpid(pid_, &status, WNOHANG);
      if (r == pid_) {
        pid_ = -1;
        return WIFEXITED(status) ? WEXITSTATUS(status) : 128 + WTERMSIG(status);
      }
      std::this_thread::sleep_for(std::chrono::milliseconds(20));
    }
    return -1;
  }

 private:
  pid_t pid_ = -1;
  int out_ = -1;
};

}  // namespace robocse::testing
