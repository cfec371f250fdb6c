// Thread scheduling: which of the daemon's threads the kernel runs first
// when the cores are busy.
#pragma once

#include <chrono>
#include <optional>

namespace robocse {

// Asks the kernel for time slices of `slice` for the calling thread and the
// threads it starts afterwards (they inherit it); zero asks for the
// kernel's default again. Linux 6.12 and later (EEVDF with custom slices):
// a thread that wakes with a shorter slice than the one running takes the
// core at once, where with equal slices it can wait for the running
// thread's slice to end (1.4 ms on 2 cores). The thread's nice value is
// kept. Returns false where the kernel does not take the request (other
// systems; older kernels accept it and keep their own slices).
bool SetThreadTimeSlice(std::chrono::microseconds slice);

// The calling thread's time slice as the kernel reports it (Linux 6.12 and
// later: the one asked for, or the kernel's default); nullopt where the
// kernel reports none.
std::optional<std::chrono::microseconds> ThreadTimeSlice();

// Lowers the calling thread's priority by `increment` nice levels (Linux:
// nice is per thread, and inherited by the threads it starts): a
// background thread (the trainer, the snapshot persister) yields its core
// to the query workers. Lowering one's own priority is always permitted; a
// failure leaves the thread as it was.
void LowerThreadPriority(int increment);

}  // namespace robocse
