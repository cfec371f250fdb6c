// Thread scheduling: which of the daemon's threads the kernel runs first
// when the cores are busy.
#pragma once

#include <chrono>
#include <optional>
#include <string>
#include <vector>

namespace robocse {

// Asks the kernel for time slices of `slice` (clamped to 0.1-100 ms) for
// the calling thread and the threads it starts afterwards (they inherit
// it); zero asks for the kernel's default again. Linux 6.12 and later
// (EEVDF with custom slices): a thread runs until its slice is used up
// before a thread that wakes with the same slice takes its core, about
// 1.4 ms with the default slice on 2 cores; when every thread asks for a
// short slice the running one has usually used its slice up, and one that
// wakes takes the core at once (at worst at the next scheduler tick). The
// policy (SCHED_OTHER, SCHED_BATCH or SCHED_IDLE), the nice value and the
// reset-on-fork flag are kept. Returns false, changing nothing, for a
// thread of another policy or when the kernel refuses the request (errno
// says why); kernels before 6.12 accept it and keep their own slices
// (ThreadTimeSlice() then reports none).
bool SetThreadTimeSlice(std::chrono::microseconds slice);

// The calling thread's time slice as the kernel reports it (Linux 6.12 and
// later: the one asked for, or the kernel's default); nullopt where the
// kernel reports none or the thread is not of a policy above.
std::optional<std::chrono::microseconds> ThreadTimeSlice();

// Lowers the calling thread's priority by `increment` nice levels (Linux:
// nice is per thread, and inherited by the threads it starts; at most 19):
// a background thread (the trainer, the snapshot persister) gets a smaller
// share of the cores than the query workers. Its time slice is kept.
// Lowering one's own priority is always permitted; a failure leaves the
// thread as it was. 0 or less: nothing.
void LowerThreadPriority(int increment);

// The CPUs the calling thread may run on (sched_getaffinity: the
// process's, unless the thread was pinned), ascending; empty where the
// kernel does not say.
std::vector<int> AllowedCpus();

// `cpus` as a list of ranges: "0-3", "0, 2".
std::string CpuListString(const std::vector<int>& cpus);

// Holds the calling thread to `cpu`. 0 on success, else the error number.
int PinThreadToCpu(int cpu);

}  // namespace robocse
