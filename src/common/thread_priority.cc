#include "common/thread_priority.h"

#include <algorithm>
#include <cerrno>
#include <cstdint>
#include <cstring>

#if defined(__linux__)
#include <sys/resource.h>
#include <sys/syscall.h>
#include <unistd.h>
#endif

namespace robocse {

#if defined(__linux__)
namespace {

// struct sched_attr of sched_setattr(2); glibc 2.36 has no wrapper.
struct SchedAttr {
  uint32_t size;
  uint32_t sched_policy;
  uint64_t sched_flags;
  int32_t sched_nice;
  uint32_t sched_priority;
  uint64_t sched_runtime;
  uint64_t sched_deadline;
  uint64_t sched_period;
};

pid_t ThreadId() { return static_cast<pid_t>(syscall(SYS_gettid)); }

}  // namespace

bool SetThreadTimeSlice(std::chrono::microseconds slice) {
  const pid_t tid = ThreadId();
  errno = 0;
  const int nice = getpriority(PRIO_PROCESS, static_cast<id_t>(tid));
  if (nice == -1 && errno != 0) return false;
  SchedAttr attr;
  std::memset(&attr, 0, sizeof attr);
  attr.size = sizeof attr;
  attr.sched_policy = 0;  // SCHED_OTHER
  attr.sched_nice = nice;
  // For SCHED_OTHER the kernel reads sched_runtime as the slice asked for
  // (clamped to 0.1-100 ms); 0 is its default.
  attr.sched_runtime = static_cast<uint64_t>(std::max<int64_t>(0, slice.count())) * 1000;
  return syscall(SYS_sched_setattr, tid, &attr, 0u) == 0;
}

std::optional<std::chrono::microseconds> ThreadTimeSlice() {
  SchedAttr attr;
  std::memset(&attr, 0, sizeof attr);
  if (syscall(SYS_sched_getattr, ThreadId(), &attr, static_cast<unsigned>(sizeof attr), 0u) != 0) return std::nullopt;
  if (attr.sched_runtime == 0) return std::nullopt;
  return std::chrono::microseconds{static_cast<int64_t>(attr.sched_runtime / 1000)};
}

void LowerThreadPriority(int increment) {
  const auto tid = static_cast<id_t>(ThreadId());
  if (increment > 0) (void)setpriority(PRIO_PROCESS, tid, std::min(19, getpriority(PRIO_PROCESS, tid) + increment));
}

#else

bool SetThreadTimeSlice(std::chrono::microseconds) { return false; }
std::optional<std::chrono::microseconds> ThreadTimeSlice() { return std::nullopt; }
void LowerThreadPriority(int) {}

#endif

}  // namespace robocse
