// The store's crash test, shared by the ctest case (a few kills) and the
// long-form tool build/bin/store_crash (50 kills and more).
//
// Run() starts a child process (by exec, so the child is a fresh process
// with its own RocksDB threads) that opens the store and streams
// deterministic batches from several writer threads, reporting each
// acknowledgement through a pipe. At a random moment the child is killed
// with SIGKILL. The parent then opens the store itself and checks:
//  - the store opens, and Verify() holds (counts equal a recount of the log,
//    seqs dense, metadata consistent);
//  - every batch is whole in the log: the records of one (writer, n) are
//    contiguous and are exactly that batch's triples, env and source - no
//    partial batch is visible;
//  - every acknowledged batch is there with its acknowledged seq range, and
//    no batch is stored twice (the next child re-sends batches that were in
//    flight at the kill, with the same batch_id, and must get their original
//    seqs back).
//
// With Options::retention_observations, the child also folds the log (a
// retention horizon of that many records, a pass every 10 ms, the
// trained-through seq kept at the newest seq), so kills land in folds and
// in the compactions after them. The checks then take the log from its
// start: an acknowledged batch below it is folded, one across it is a whole
// suffix; and after each kill the parent re-sends each writer's next batch
// (the one in flight at the kill, if any) so that every stored batch is
// known, and checks that every per-triple and per-(env, triple) count is
// exactly what those batches hold: nothing lost or counted twice.
//
// Thread-safety: Run() is not reentrant (it forks and waits).
#pragma once

#include <fcntl.h>
#include <poll.h>
#include <signal.h>
#include <sys/types.h>
#include <sys/wait.h>
#include <unistd.h>

#include <algorithm>
#include <array>
#include <chrono>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <functional>
#include <map>
#include <random>
#include <string>
#include <thread>
#include <vector>

#include "robocse/store.h"

namespace robocse::crash {

struct Options {
  std::string dir;                      // the database; created by the first child
  std::vector<std::string> child_argv;  // runs RunChild() in a new process (exec'd)
  int kills = 5;                        // children killed with SIGKILL
  int writers = 4;                      // writer threads in each child
  int max_batch = 40;                   // batch sizes are 1..max_batch
  int min_run_ms = 20;                  // a child is killed after a uniform
  int max_run_ms = 250;                 //   delay in [min_run_ms, max_run_ms], counted
                                        //   from the child's store being open, or (for
  double kill_from_start = 0.2;         //   this fraction of kills) from its start, so
                                        //   that some kills land while the store opens
  uint64_t seed = 1;
  uint64_t retention_observations = 0;  // > 0: the child folds the log to this horizon
  std::function<void(const std::string&)> progress;  // one line per kill; may be empty
};

struct Report {
  bool ok = false;
  std::string error;                // the first failed check
  int kills = 0;                    // children killed
  int kills_before_open = 0;        // of which before the child's store was open
  uint64_t acked_batches = 0;       // distinct batches acknowledged over all children
  uint64_t acked_observations = 0;
  uint64_t duplicate_acks = 0;      // re-sent batches acknowledged with their original seqs
  uint64_t unacked_but_stored = 0;  // batches found in the log whose ack never arrived
  Seq final_last_seq = 0;
  Seq final_log_start_seq = 1;      // with retention: where the log starts after the last kill
  uint64_t folded_acked_batches = 0;  // acknowledged batches found folded (below the log's start)
  double seconds = 0;
};

// The batch writer `w` sends as its n-th: a pure function of (w, n).
inline ObserveBatch BatchFor(int w, uint64_t n, int max_batch) {
  auto mix = [](uint64_t x) {
    x += 0x9E3779B97F4A7C15ull;
    x = (x ^ (x >> 30)) * 0xBF58476D1CE4E5B9ull;
    x = (x ^ (x >> 27)) * 0x94D049BB133111EBull;
    return x ^ (x >> 31);
  };
  auto num = [](const char* p, uint64_t v) {
    std::string s(p);
    s.append(std::to_string(v));
    return s;
  };
  const uint64_t h = mix((uint64_t(w) << 40) ^ n);
  ObserveBatch b;
  const size_t size = 1 + h % uint64_t(max_batch);
  for (size_t k = 0; k < size; ++k) {
    const uint64_t x = mix(h + k);
    b.triples.push_back({num("e", x % 3000), num("r", (x >> 20) % 12), num("e", (x >> 40) % 3000)});
  }
  b.env = num("env", uint64_t(w % 3));
  b.source = num("writer", uint64_t(w));
  b.batch_id = num("b", n);
  b.time_unix_ms = static_cast<int64_t>(n);
  return b;
}

namespace internal {

inline constexpr uint32_t kAckMagic = 0xAC4ED001u;
inline constexpr uint32_t kOpenMagic = 0x0FE4ED01u;
inline constexpr int kAckFd = 3;

struct Record {  // written whole to the pipe (< PIPE_BUF, so atomic)
  uint32_t magic = 0;
  uint32_t writer = 0;
  uint64_t n = 0;
  uint64_t first = 0;
  uint64_t last = 0;
  uint32_t accepted = 0;
  uint32_t duplicate = 0;
};

inline void WriteRecord(const Record& r) {
  const char* p = reinterpret_cast<const char*>(&r);
  size_t left = sizeof r;
  while (left > 0) {
    ssize_t k = ::write(kAckFd, p, left);
    if (k < 0) {
      if (errno == EINTR) continue;
      ::_exit(4);
    }
    p += k;
    left -= size_t(k);
  }
}

inline std::string Env(const char* name) {
  const char* v = std::getenv(name);
  return v == nullptr ? std::string() : std::string(v);
}

}  // namespace internal

// The child's side: reads its parameters from ROBOCSE_CRASH_* environment
// variables, opens the store and writes until killed. Returns (an exit
// code) only on an error, which the parent reports as a failure.
inline int RunChild() {
  using namespace internal;
  const std::string dir = Env("ROBOCSE_CRASH_DIR");
  const int writers = std::atoi(Env("ROBOCSE_CRASH_WRITERS").c_str());
  const int max_batch = std::atoi(Env("ROBOCSE_CRASH_MAX_BATCH").c_str());
  std::vector<uint64_t> start;
  {
    const std::string s = Env("ROBOCSE_CRASH_START");
    size_t pos = 0;
    while (pos < s.size()) {
      size_t comma = s.find(',', pos);
      if (comma == std::string::npos) comma = s.size();
      start.push_back(std::strtoull(s.substr(pos, comma - pos).c_str(), nullptr, 10));
      pos = comma + 1;
    }
  }
  if (dir.empty() || writers <= 0 || max_batch <= 0 || start.size() != size_t(writers)) {
    std::fprintf(stderr, "crash child: bad parameters\n");
    return 2;
  }
  const uint64_t retention = std::strtoull(Env("ROBOCSE_CRASH_RETENTION").c_str(), nullptr, 10);
  StoreOptions so;
  if (retention > 0) {
    so.retention_max_observations = retention;
    so.retention_max_age_seconds = 0;
    so.retention_every_seconds = 0.01;
  }
  auto opened = Store::Open(dir, so);
  if (!opened.ok()) {
    std::fprintf(stderr, "crash child: open: %s\n", opened.status().ToString().c_str());
    return 3;
  }
  std::unique_ptr<Store> store = std::move(opened).value();
  std::thread trainer;
  if (retention > 0) {
    // Stands in for the trainer: retention folds only what is trained.
    trainer = std::thread([&] {
      for (;;) {
        if (Status st = store->SetTrainedThroughSeq(store->last_seq()); !st.ok()) {
          std::fprintf(stderr, "crash child: set trained-through: %s\n", st.ToString().c_str());
          ::_exit(7);
        }
        std::this_thread::sleep_for(std::chrono::milliseconds(3));
      }
    });
  }
  Record open_rec;
  open_rec.magic = kOpenMagic;
  WriteRecord(open_rec);
  std::vector<std::thread> threads;
  for (int w = 0; w < writers; ++w) {
    threads.emplace_back([&, w] {
      for (uint64_t n = start[w];; ++n) {
        const ObserveBatch b = BatchFor(w, n, max_batch);
        auto r = store->Observe(b);
        if (!r.ok()) {
          std::fprintf(stderr, "crash child: observe: %s\n", r.status().ToString().c_str());
          ::_exit(5);
        }
        Record rec;
        rec.magic = kAckMagic;
        rec.writer = uint32_t(w);
        rec.n = n;
        rec.first = r->first_seq;
        rec.last = r->last_seq;
        rec.accepted = r->accepted;
        rec.duplicate = r->duplicate ? 1 : 0;
        WriteRecord(rec);
      }
    });
  }
  for (auto& t : threads) t.join();
  return 6;  // not reached: the writers run until the process is killed
}

namespace internal {

struct Ack {
  Seq first = 0, last = 0;
  uint32_t accepted = 0;
};

// Spawns the child, lets it run `run_ms`, kills it and collects its records.
// Returns an error message, or empty.
inline std::string RunOneChild(const Options& o, const std::vector<uint64_t>& start, int run_ms,
                               bool from_start, std::vector<Record>* records) {
  std::string start_s;
  for (size_t i = 0; i < start.size(); ++i) {
    if (i) start_s += ',';
    start_s += std::to_string(start[i]);
  }
  std::vector<std::string> env_strings = {
      "ROBOCSE_CRASH_DIR=" + o.dir, std::string("ROBOCSE_CRASH_WRITERS=").append(std::to_string(o.writers)),
      std::string("ROBOCSE_CRASH_MAX_BATCH=").append(std::to_string(o.max_batch)), "ROBOCSE_CRASH_START=" + start_s,
      std::string("ROBOCSE_CRASH_RETENTION=").append(std::to_string(o.retention_observations))};
  for (char** e = environ; *e != nullptr; ++e) {
    if (std::strncmp(*e, "ROBOCSE_CRASH_", 14) != 0) env_strings.emplace_back(*e);
  }
  std::vector<char*> envp, argv;
  for (auto& s : env_strings) envp.push_back(s.data());
  envp.push_back(nullptr);
  std::vector<std::string> args = o.child_argv;
  for (auto& s : args) argv.push_back(s.data());
  argv.push_back(nullptr);

  int fds[2];
  if (::pipe(fds) != 0) return "pipe: " + std::string(std::strerror(errno));
  ::fcntl(fds[0], F_SETFD, FD_CLOEXEC);
  const pid_t pid = ::fork();
  if (pid < 0) return "fork: " + std::string(std::strerror(errno));
  if (pid == 0) {
    if (fds[1] != kAckFd) {
      ::dup2(fds[1], kAckFd);
      ::close(fds[1]);
    }
    ::execve(argv[0], argv.data(), envp.data());
    ::_exit(127);
  }
  ::close(fds[1]);
  // Until the store is open the deadline is a safety net only.
  auto deadline = std::chrono::steady_clock::now() + std::chrono::milliseconds(from_start ? run_ms : 60000);
  bool timing_from_open = !from_start;
  std::string buf;
  bool killed = false, eof = false;
  while (!eof) {
    int timeout = -1;
    if (!killed) {
      auto left = std::chrono::duration_cast<std::chrono::milliseconds>(deadline - std::chrono::steady_clock::now());
      if (left.count() <= 0) {
        ::kill(pid, SIGKILL);
        killed = true;
        if (timing_from_open) {
          ::waitpid(pid, nullptr, 0);
          ::close(fds[0]);
          return "the child did not open the store within 60 s";
        }
      } else {
        timeout = int(left.count());
      }
    }
    pollfd p{fds[0], POLLIN, 0};
    int pr = ::poll(&p, 1, timeout);
    if (pr < 0 && errno != EINTR) break;
    if (pr <= 0) continue;
    char tmp[1 << 14];
    ssize_t k = ::read(fds[0], tmp, sizeof tmp);
    if (k < 0 && errno == EINTR) continue;
    if (k <= 0) {
      eof = true;
      break;
    }
    buf.append(tmp, size_t(k));
    if (timing_from_open && buf.size() >= sizeof(Record)) {
      Record first;
      std::memcpy(&first, buf.data(), sizeof first);
      if (first.magic == kOpenMagic) {
        timing_from_open = false;
        deadline = std::chrono::steady_clock::now() + std::chrono::milliseconds(run_ms);
      }
    }
  }
  ::close(fds[0]);
  int status = 0;
  ::waitpid(pid, &status, 0);
  if (!killed || !WIFSIGNALED(status) || WTERMSIG(status) != SIGKILL) {
    return std::string("the child ended by itself (status ").append(std::to_string(status)) + ") before it was killed";
  }
  const size_t n = buf.size() / sizeof(Record);
  records->resize(n);
  if (n > 0) std::memcpy(records->data(), buf.data(), n * sizeof(Record));
  return {};
}

}  // namespace internal

inline Report Run(const Options& o) {
  using namespace internal;
  Report rep;
  const auto t0 = std::chrono::steady_clock::now();
  std::mt19937_64 rng(o.seed);
  std::vector<std::map<uint64_t, Ack>> acked(size_t(o.writers));
  auto fail = [&](std::string e) {
    rep.ok = false;
    rep.error = std::move(e);
    rep.seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
    return rep;
  };
  for (int kill_no = 0; kill_no < o.kills; ++kill_no) {
    std::vector<uint64_t> start(size_t(o.writers), 0);
    for (int w = 0; w < o.writers; ++w) start[w] = acked[w].empty() ? 0 : acked[w].rbegin()->first + 1;
    const int run_ms = o.min_run_ms + int(rng() % uint64_t(o.max_run_ms - o.min_run_ms + 1));
    const bool from_start = std::uniform_real_distribution<double>(0, 1)(rng) < o.kill_from_start;
    std::vector<Record> records;
    if (std::string e = RunOneChild(o, start, run_ms, from_start, &records); !e.empty()) return fail(std::string("kill ").append(std::to_string(kill_no)) + ": " + e);
    ++rep.kills;
    bool opened = false;
    uint64_t acks_this_run = 0;
    for (const Record& r : records) {
      if (r.magic == kOpenMagic) {
        opened = true;
        continue;
      }
      if (r.magic != kAckMagic || r.writer >= uint32_t(o.writers)) return fail("damaged record from the child");
      ++acks_this_run;
      const ObserveBatch b = BatchFor(int(r.writer), r.n, o.max_batch);
      if (r.accepted != b.triples.size() || r.last - r.first + 1 != r.accepted) {
        return fail(std::string("ack with a wrong size for writer ").append(std::to_string(r.writer)) + std::string(" batch ").append(std::to_string(r.n)));
      }
      auto& m = acked[r.writer];
      auto it = m.find(r.n);
      if (it != m.end()) {
        if (!r.duplicate) return fail(std::string("batch stored twice: writer ").append(std::to_string(r.writer)) + std::string(" batch ").append(std::to_string(r.n)));
        if (it->second.first != r.first || it->second.last != r.last) {
          return fail("duplicate ack with other seqs than the original");
        }
      } else {
        m[r.n] = Ack{r.first, r.last, r.accepted};
      }
      if (r.duplicate) ++rep.duplicate_acks;
    }
    if (!opened) ++rep.kills_before_open;

    // Verify in this process, the child being dead. No fold runs here.
    StoreOptions po;
    po.retention_max_observations = 0;
    po.retention_max_age_seconds = 0;
    auto so = Store::Open(o.dir, po);
    if (!so.ok()) return fail(std::string("reopen after kill ").append(std::to_string(kill_no)) + ": " + so.status().ToString());
    std::unique_ptr<Store> s = std::move(so).value();
    if (Status v = s->Verify(); !v.ok()) return fail(std::string("Verify after kill ").append(std::to_string(kill_no)) + ": " + v.ToString());
    const bool folding = o.retention_observations > 0;
    if (folding) {
      // Each writer had at most its next batch in flight at the kill: send
      // it again (same batch_id), so that every stored batch is known.
      for (int w = 0; w < o.writers; ++w) {
        const uint64_t n = acked[w].empty() ? start[w] : std::max(start[w], acked[w].rbegin()->first + 1);
        auto r = s->Observe(BatchFor(w, n, o.max_batch));
        if (!r.ok()) return fail("re-send after kill: " + r.status().ToString());
        auto [it, inserted] = acked[w].emplace(n, Ack{r->first_seq, r->last_seq, r->accepted});
        if (!inserted) return fail("re-send of an acknowledged batch");
        if (r->duplicate) ++rep.duplicate_acks;
      }
    }
    const Seq log_start = s->log_start_seq();
    const Vocabulary ents = s->Entities(), rels = s->Relations(), envs = s->Envs(), srcs = s->Sources();
    std::vector<std::map<uint64_t, Ack>> in_log(size_t(o.writers));
    std::vector<LoggedObservation> chunk;
    std::vector<LoggedObservation> group;
    // The first group of a folded log may be the tail of a batch.
    auto check_group = [&]() -> std::string {
      if (group.empty()) return {};
      const bool may_be_tail = group.front().seq == log_start && log_start > 1;
      const auto& g0 = group.front();
      if (g0.source == kNoSource || g0.source >= srcs.size()) return "log record without a known source";
      const std::string src(srcs.Name(g0.source));
      const int w = std::atoi(src.c_str() + 6);  // "writer<w>"
      const uint64_t n = uint64_t(g0.time_unix_ms);
      const ObserveBatch b = BatchFor(w, n, o.max_batch);
      const std::string where = std::string("writer ").append(std::to_string(w)) + std::string(" batch ").append(std::to_string(n)) + " at seq " +
                                std::to_string(g0.seq);
      if (b.source != src || w >= o.writers) return "unexpected source " + src;
      if (group.size() != b.triples.size() && !(may_be_tail && group.size() < b.triples.size())) {
        return "partial batch visible: " + where + std::string(" has ").append(std::to_string(group.size())) + " of " +
               std::to_string(b.triples.size()) + " records";
      }
      const size_t skip = b.triples.size() - group.size();  // records folded away
      for (size_t k = 0; k < group.size(); ++k) {
        const auto& x = group[k];
        const auto& want = b.triples[skip + k];
        if (ents.Name(x.triple.h) != want[0] || rels.Name(x.triple.r) != want[1] ||
            ents.Name(x.triple.t) != want[2] || x.env == kNoEnv || envs.Name(x.env) != b.env) {
          return "wrong content in " + where;
        }
      }
      if (!in_log[w].emplace(n, Ack{g0.seq - skip, group.back().seq, uint32_t(b.triples.size())}).second) {
        return "batch stored twice in the log: " + where;
      }
      group.clear();
      return {};
    };
    for (Seq from = log_start; from <= s->last_seq(); from += chunk.size()) {
      if (Status st = s->ReadLog(from, 65536, &chunk); !st.ok() || chunk.empty()) {
        return fail("ReadLog: " + st.ToString());
      }
      for (const auto& x : chunk) {
        if (!group.empty() && (x.source != group.front().source || x.time_unix_ms != group.front().time_unix_ms)) {
          if (std::string e = check_group(); !e.empty()) return fail(std::string("after kill ").append(std::to_string(kill_no)) + ": " + e);
        }
        group.push_back(x);
      }
    }
    if (std::string e = check_group(); !e.empty()) return fail(std::string("after kill ").append(std::to_string(kill_no)) + ": " + e);
    rep.acked_batches = 0;
    rep.acked_observations = 0;
    rep.unacked_but_stored = 0;
    rep.folded_acked_batches = 0;
    for (int w = 0; w < o.writers; ++w) {
      for (const auto& [n, a] : acked[w]) {
        auto it = in_log[w].find(n);
        if (a.last < log_start) {  // folded: the counts below hold it
          if (it != in_log[w].end()) return fail("a folded batch is still in the log");
          ++rep.acked_batches;
          ++rep.folded_acked_batches;
          rep.acked_observations += a.accepted;
          continue;
        }
        if (it == in_log[w].end()) {
          return fail(std::string("acknowledged batch lost: writer ").append(std::to_string(w)) + std::string(" batch ").append(std::to_string(n)));
        }
        if (it->second.first != a.first || it->second.last != a.last) {
          return fail(std::string("acknowledged batch at other seqs: writer ").append(std::to_string(w)) + std::string(" batch ").append(std::to_string(n)));
        }
        ++rep.acked_batches;
        rep.acked_observations += a.accepted;
      }
      rep.unacked_but_stored += in_log[w].size() - (acked[w].size() - size_t(std::count_if(
          acked[w].begin(), acked[w].end(), [&](const auto& kv) { return kv.second.last < log_start; })));
    }
    if (folding) {
      // Every stored batch is acknowledged now: the counts must be exactly
      // theirs, however many records were folded.
      if (rep.acked_observations != s->last_seq()) {
        return fail("acknowledged batches hold " + std::to_string(rep.acked_observations) +
                    " observations, the store " + std::to_string(s->last_seq()));
      }
      std::map<std::array<std::string, 3>, uint64_t> want;
      std::map<std::pair<std::string, std::array<std::string, 3>>, uint64_t> want_env;
      for (int w = 0; w < o.writers; ++w) {
        for (const auto& [n, a] : acked[w]) {
          const ObserveBatch b = BatchFor(w, n, o.max_batch);
          for (const auto& x : b.triples) {
            ++want[x];
            ++want_env[{b.env, x}];
          }
        }
      }
      if (s->num_unique_triples() != want.size()) return fail("the store counts another set of triples");
      for (const auto& [x, c] : want) {
        const auto h = ents.Find(x[0]), r = rels.Find(x[1]), t = ents.Find(x[2]);
        if (!h || !r || !t || s->Count(Triple{*h, *r, *t}) != c) {
          return fail(std::string("after kill ").append(std::to_string(kill_no)) + ": the count of (" + x[0] + ", " +
                      x[1] + ", " + x[2] + ") is not " + std::to_string(c));
        }
      }
      size_t env_entries = 0;
      for (size_t e = 0; e < envs.size(); ++e) {
        auto counts = s->EnvTripleCounts(envs.Name(uint32_t(e)));
        if (!counts.ok()) return fail("EnvTripleCounts: " + counts.status().ToString());
        for (const auto& [t, c] : *counts) {
          auto it = want_env.find({std::string(envs.Name(uint32_t(e))), TripleNames(t, ents, rels)});
          if (it == want_env.end() || it->second != c) return fail("an (env, triple) count is lost or doubled");
          ++env_entries;
        }
      }
      if (env_entries != want_env.size()) return fail("an (env, triple) count is missing");
    }
    rep.final_last_seq = s->last_seq();
    rep.final_log_start_seq = log_start;
    if (o.progress) {
      o.progress(std::string("kill ").append(std::to_string(kill_no + 1)) + std::string("/").append(std::to_string(o.kills)) + " after " +
                 std::to_string(run_ms) + " ms from " + (from_start ? "start" : "open") +
                 (opened ? "" : " (before open)") + ": " +
                 std::to_string(acks_this_run) + std::string(" acks, log ").append(std::to_string(rep.final_last_seq)) +
                 " observations" + (folding ? " (from seq " + std::to_string(log_start) + ")" : std::string()) +
                 ", verified");
    }
  }
  rep.ok = true;
  rep.seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  return rep;
}

}  // namespace robocse::crash
