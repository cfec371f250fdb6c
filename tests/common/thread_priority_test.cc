#include "robocse/thread_priority.h"

#include <sched.h>
#include <sys/resource.h>
#include <sys/syscall.h>
#include <unistd.h>

#include <algorithm>
#include <catch2/catch.hpp>
#include <cerrno>
#include <chrono>
#include <optional>
#include <thread>
#include <vector>

using namespace robocse;
using std::chrono::microseconds;

namespace {
int OwnNice() { return getpriority(PRIO_PROCESS, static_cast<id_t>(syscall(SYS_gettid))); }
}  // namespace

// Runs in a thread of its own, so the test binary's main thread keeps its
// priority and slice for the cases after it.
TEST_CASE("A thread's time slice is inherited by the threads it starts and kept when it lowers its priority") {
  std::thread([] {
    // A nice value of its own first, so that a slice request that reset it
    // would show.
    LowerThreadPriority(2);
    const int nice = OwnNice();
    const std::optional<microseconds> before = ThreadTimeSlice();
    if (!before) {
      WARN("this kernel reports no time slice (before Linux 6.12); nothing to check");
      return;
    }
    if (!SetThreadTimeSlice(microseconds{250})) {
      WARN("this system refuses time slice requests (seccomp or permissions); nothing to check");
      return;
    }
    // A kernel that reports slices takes requests for them (both came in
    // Linux 6.12).
    REQUIRE(ThreadTimeSlice() == microseconds{250});
    CHECK(OwnNice() == nice);
    std::optional<microseconds> child, lowered;
    int child_nice = 0, lowered_nice = 0;
    std::thread([&] {
      child = ThreadTimeSlice();
      child_nice = OwnNice();
      LowerThreadPriority(3);
      lowered = ThreadTimeSlice();
      lowered_nice = OwnNice();
    }).join();
    CHECK(child == microseconds{250});
    CHECK(child_nice == nice);
    CHECK(lowered == microseconds{250});
    CHECK(lowered_nice == std::min(19, nice + 3));
    CHECK(OwnNice() == nice);  // the child's nice is its own
    // Out of the kernel's range: clamped.
    CHECK(SetThreadTimeSlice(microseconds{5}));
    CHECK(ThreadTimeSlice() == microseconds{100});
    // Zero asks for the kernel's default again, nice kept.
    CHECK(SetThreadTimeSlice(microseconds{0}));
    const std::optional<microseconds> reset = ThreadTimeSlice();
    CHECK(reset.has_value());
    CHECK(reset != microseconds{100});
    CHECK(OwnNice() == nice);
  }).join();
}

TEST_CASE("the CPUs this process may use, as ranges, and a thread pinned to one of them") {
  CHECK(CpuListString({}).empty());
  CHECK(CpuListString({3}) == "3");
  CHECK(CpuListString({0, 1, 2, 5, 7, 8}) == "0-2, 5, 7-8");
  const std::vector<int> cpus = AllowedCpus();
  REQUIRE(!cpus.empty());
  CHECK(std::is_sorted(cpus.begin(), cpus.end()));
  std::thread([&] {
    REQUIRE(PinThreadToCpu(cpus.back()) == 0);
    CHECK(sched_getcpu() == cpus.back());
  }).join();
  CHECK(PinThreadToCpu(-1) == EINVAL);
  // The pinned thread's affinity was its own.
  CHECK(AllowedCpus() == cpus);
}
