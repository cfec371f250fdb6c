#include "robocse/thread_priority.h"

#include <algorithm>
#include <cerrno>
#include <cstdint>
#include <cstring>

#if defined(__linux__)
#include <pthread.h>
#include <sched.h>
#include <sys/resource.h>
#include <sys/syscall.h>
#include <unistd.h>
#endif

namespace robocse {

#if defined(__linux__)
namespace {

// struct sched_attr of sched_setattr(2) (SCHED_ATTR_SIZE_VER0); glibc 2.36
// has no wrapper.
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
static_assert(sizeof(SchedAttr) == 48, "SCHED_ATTR_SIZE_VER0");

constexpr uint64_t kResetOnFork = 0x01;  // SCHED_FLAG_RESET_ON_FORK

pid_t ThreadId() { return static_cast<pid_t>(syscall(SYS_gettid)); }

// The calling thread's attributes, when it is of a fair (EEVDF) policy.
std::optional<SchedAttr> FairAttr() {
  SchedAttr attr;
  std::memset(&attr, 0, sizeof attr);
  if (syscall(SYS_sched_getattr, ThreadId(), &attr, static_cast<unsigned>(sizeof attr), 0u) != 0) return std::nullopt;
  const uint32_t policy = attr.sched_policy;
  if (policy != SCHED_OTHER && policy != SCHED_BATCH && policy != SCHED_IDLE) return std::nullopt;
  return attr;
}

}  // namespace

bool SetThreadTimeSlice(std::chrono::microseconds slice) {
  std::optional<SchedAttr> attr = FairAttr();
  if (!attr) return false;
  attr->size = sizeof(SchedAttr);
  attr->sched_flags &= kResetOnFork;
  attr->sched_priority = 0;
  // For the fair policies the kernel reads sched_runtime as the slice asked
  // for (clamped to 0.1-100 ms); 0 is its default.
  const int64_t us = std::clamp<int64_t>(slice.count(), 0, 100000);
  attr->sched_runtime = static_cast<uint64_t>(us) * 1000;
  attr->sched_deadline = 0;
  attr->sched_period = 0;
  return syscall(SYS_sched_setattr, ThreadId(), &*attr, 0u) == 0;
}

std::optional<std::chrono::microseconds> ThreadTimeSlice() {
  std::optional<SchedAttr> attr = FairAttr();
  if (!attr || attr->sched_runtime == 0) return std::nullopt;
  return std::chrono::microseconds{static_cast<int64_t>(attr->sched_runtime / 1000)};
}

void LowerThreadPriority(int increment) {
  if (increment <= 0) return;
  const auto tid = static_cast<id_t>(ThreadId());
  (void)setpriority(PRIO_PROCESS, tid, std::min(19, getpriority(PRIO_PROCESS, tid) + increment));
}

std::vector<int> AllowedCpus() {
  cpu_set_t set;
  CPU_ZERO(&set);
  std::vector<int> cpus;
  if (sched_getaffinity(0, sizeof(set), &set) != 0) return cpus;
  for (int c = 0; c < CPU_SETSIZE; ++c) {
    if (CPU_ISSET(c, &set)) cpus.push_back(c);
  }
  return cpus;
}

int PinThreadToCpu(int cpu) {
  if (cpu < 0 || cpu >= CPU_SETSIZE) return EINVAL;
  cpu_set_t set;
  CPU_ZERO(&set);
  CPU_SET(cpu, &set);
  return pthread_setaffinity_np(pthread_self(), sizeof(set), &set);
}

#else

bool SetThreadTimeSlice(std::chrono::microseconds) { return false; }
std::optional<std::chrono::microseconds> ThreadTimeSlice() { return std::nullopt; }
void LowerThreadPriority(int) {}
std::vector<int> AllowedCpus() { return {}; }
int PinThreadToCpu(int) { return ENOSYS; }

#endif

std::string CpuListString(const std::vector<int>& cpus) {
  std::string out;
  for (size_t i = 0; i < cpus.size();) {
    size_t j = i;
    while (j + 1 < cpus.size() && cpus[j + 1] == cpus[j] + 1) ++j;
    out += (out.empty() ? "" : ", ") + std::to_string(cpus[i]) + (j > i ? "-" + std::to_string(cpus[j]) : "");
    i = j + 1;
  }
  return out;
}

}  // namespace robocse
