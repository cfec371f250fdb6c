#include "common/thread_priority.h"

#include <sys/resource.h>
#include <sys/syscall.h>
#include <unistd.h>

#include <catch2/catch.hpp>
#include <chrono>
#include <optional>
#include <thread>

using namespace robocse;
using std::chrono::microseconds;

namespace {
int OwnNice() { return getpriority(PRIO_PROCESS, static_cast<id_t>(syscall(SYS_gettid))); }
}  // namespace

// Each case runs in a thread of its own, so the test binary's main thread
// keeps its priority and slice for the cases after it.
TEST_CASE("A thread's time slice is inherited by the threads it starts and kept when it lowers its priority") {
  std::thread([] {
    const std::optional<microseconds> before = ThreadTimeSlice();
    if (!SetThreadTimeSlice(microseconds{250}) || !before) {
      WARN("this kernel takes no time slice request; nothing to check");
      return;
    }
    const std::optional<microseconds> asked = ThreadTimeSlice();
    if (asked == before) {
      WARN("this kernel keeps its own slices (before Linux 6.12); nothing to check");
      return;
    }
    CHECK(asked == microseconds{250});
    const int nice = OwnNice();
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
    CHECK(OwnNice() == nice);  // the parent's own is its own
    // Zero asks for the kernel's default again, nice kept.
    CHECK(SetThreadTimeSlice(microseconds{0}));
    const std::optional<microseconds> reset = ThreadTimeSlice();
    CHECK(reset != microseconds{250});
    CHECK(reset.has_value());
    CHECK(OwnNice() == nice);
  }).join();
}
