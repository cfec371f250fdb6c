// The daemon's fault harness, shared by the ctest cases of tests/fault/ (a
// few kills, a couple of seconds of load) and the long-form tool
// build/bin/daemon_chaos (many kills, minutes of load). It drives the real
// robocsed binary as a process on loopback ports over a real RocksDB store,
// with raw ZeroMQ clients that check every reply against protocol v1.
//
// RunKills(): clients stream observe batches and queries while the daemon is
// killed with SIGKILL at random moments (seeded): while it streams, while it
// starts, or while it stops after SIGTERM. After each kill the store
// is opened in this process and checked: Verify() holds, every batch in the
// log is whole, every acknowledged batch is there at its acknowledged seqs;
// after a clean stop the newest persisted snapshot is at least the newest
// version any client was served and trained through at least as far (after
// a kill it may be older: snapshots are served before they are persisted,
// Publisher::PublishServeFirst), and no version served before a kill is ever
// given to another snapshot after it. Then the daemon restarts
// on the same store and must serve that snapshot at once (ping and query,
// no training pass first), resume its trainer from it (its log says so),
// report every stored observation, and answer a batch that was in flight at
// the kill exactly once (duplicate if it had been stored, else stored now).
//
// RunSwaps(): many concurrent clients query while the online trainer
// publishes new snapshots and an admin client restores an exported one.
// Every reply must be a well-formed answer or a documented error; a reply's
// version is never below the newest version any client was served before
// the request was sent (so one client's versions never go backwards: a
// restore publishes latest + 1, schemas/protocol.md); two answers to the
// same query that name the same version are identical; a restored version
// answers exactly as the exported one did; a damaged file is refused with
// `corruption`.
//
// Thread-safety: RunKills() and RunSwaps() are not reentrant (they fork
// and wait); everything else is used from one thread at a time.
#pragma once

#include <fcntl.h>
#include <poll.h>
#include <signal.h>
#include <sys/types.h>
#include <sys/wait.h>
#include <unistd.h>

#include <algorithm>
#include <array>
#include <atomic>
#include <chrono>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstring>
#include <fstream>
#include <functional>
#include <map>
#include <memory>
#include <msgpack.hpp>
#include <mutex>
#include <optional>
#include <random>
#include <set>
#include <string>
#include <string_view>
#include <thread>
#include <vector>
#include <zmq.hpp>
#include <zmq_addon.hpp>

#include "harness/daemon_process.h"
#include "harness/raw_client.h"
#include "robocse/protocol.h"
#include "robocse/snapshot.h"
#include "robocse/store.h"

namespace robocse::chaos {

using Clock = std::chrono::steady_clock;

inline double SecondsSince(Clock::time_point t0) {
  return std::chrono::duration<double>(Clock::now() - t0).count();
}

inline std::string ReadWholeFile(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  return std::string(std::istreambuf_iterator<char>(in), {});
}

// The last `n` bytes of a file, for error messages.
inline std::string Tail(const std::string& path, size_t n = 1500) {
  std::string s = ReadWholeFile(path);
  return s.size() > n ? s.substr(s.size() - n) : s;
}

// ---- The daemon as a process --------------------------------------------------

using harness::DaemonProcess;

// The flags of a small, fast daemon: dimension 8, a short first pass,
// frequent publishes. `more` go last (and win).
inline std::vector<std::string> DaemonArgs(const std::string& db, const std::vector<std::string>& more = {}) {
  std::vector<std::string> a = {"--db", db, "--bind", "tcp://127.0.0.1:*", "--dim", "8", "--epochs", "3",
                                "--fresh-passes", "2", "--idle-epochs", "1", "--publish-every-seconds", "0.05",
                                "--workers", "4", "--log-level", "info"};
  a.insert(a.end(), more.begin(), more.end());
  return a;
}

// ---- Replies ----------------------------------------------------------------------

// Error codes the daemon may send (schemas/errors.md; `unavailable` is
// client-side only).
inline bool IsDaemonErrorCode(std::string_view code) {
  static const char* const kCodes[] = {"bad_request", "unknown_op",   "unknown_entity", "unknown_relation",
                                       "unknown_version", "too_large", "not_ready",      "unauthorized",
                                       "corruption",  "io_error",     "internal"};
  for (const char* c : kCodes) {
    if (code == c) return true;
  }
  return false;
}

// A decoded reply whose envelope was checked (ParseReply).
struct Reply {
  msgpack::object_handle handle;
  bool ok = false;
  std::string code, message;  // when !ok

  const msgpack::object& root() const { return handle.get(); }
  const msgpack::object* Get(std::string_view key) const { return Find(root(), key); }

  static const msgpack::object* Find(const msgpack::object& map, std::string_view key) {
    if (map.type != msgpack::type::MAP) return nullptr;
    for (uint32_t i = 0; i < map.via.map.size; ++i) {
      const auto& kv = map.via.map.ptr[i];
      if (kv.key.type == msgpack::type::STR && std::string_view(kv.key.via.str.ptr, kv.key.via.str.size) == key) {
        return &kv.val;
      }
    }
    return nullptr;
  }
  static std::optional<uint64_t> U(const msgpack::object* o) {
    if (!o || o->type != msgpack::type::POSITIVE_INTEGER) return std::nullopt;
    return o->via.u64;
  }
  static std::optional<std::string> S(const msgpack::object* o) {
    if (!o || o->type != msgpack::type::STR) return std::nullopt;
    return std::string(o->via.str.ptr, o->via.str.size);
  }
  std::optional<uint64_t> U(std::string_view key) const { return U(Get(key)); }
};

namespace internal {

// The keys of a map, or "" in *error when a key is not a string or repeats.
inline std::set<std::string> Keys(const msgpack::object& map, std::string* error) {
  std::set<std::string> keys;
  for (uint32_t i = 0; i < map.via.map.size; ++i) {
    const auto& k = map.via.map.ptr[i].key;
    if (k.type != msgpack::type::STR) {
      *error = "a reply key is not a string";
      return keys;
    }
    if (!keys.emplace(k.via.str.ptr, k.via.str.size).second) {
      *error = "reply key '" + std::string(k.via.str.ptr, k.via.str.size) + "' given twice";
      return keys;
    }
  }
  return keys;
}

inline std::string Join(const std::set<std::string>& s) {
  std::string out;
  for (const auto& k : s) out += (out.empty() ? "" : ",") + k;
  return out;
}

}  // namespace internal

// Parses the reply to the request with `id` and checks its envelope: one
// msgpack map and nothing after it, string keys given once, `ok` a boolean,
// `id` the request's id; a failure is exactly {ok, id, error: {code,
// message}} with a code of schemas/errors.md. Returns "" or what is wrong.
inline std::string ParseReply(const std::string& bytes, uint64_t id, Reply* out) {
  try {
    size_t offset = 0;
    out->handle = msgpack::unpack(bytes.data(), bytes.size(), offset);
    if (offset != bytes.size()) return "bytes after the reply map";
  } catch (const std::exception& e) {
    return std::string("the reply is not msgpack: ") + e.what();
  }
  const msgpack::object& m = out->root();
  if (m.type != msgpack::type::MAP) return "the reply is not a map";
  std::string error;
  const std::set<std::string> keys = internal::Keys(m, &error);
  if (!error.empty()) return error;
  const msgpack::object* ok = out->Get("ok");
  if (!ok || ok->type != msgpack::type::BOOLEAN) return "reply without a boolean 'ok'";
  out->ok = ok->via.boolean;
  if (Reply::U(out->Get("id")) != id) return "the reply's id is not the request's " + std::to_string(id);
  if (out->ok) return {};
  if (keys != std::set<std::string>{"ok", "id", "error"}) return "error reply with keys " + internal::Join(keys);
  const msgpack::object* e = out->Get("error");
  if (e->type != msgpack::type::MAP) return "'error' is not a map";
  const std::set<std::string> ekeys = internal::Keys(*e, &error);
  if (!error.empty()) return error;
  if (ekeys != std::set<std::string>{"code", "message"}) return "'error' has keys " + internal::Join(ekeys);
  auto code = Reply::S(Reply::Find(*e, "code"));
  auto message = Reply::S(Reply::Find(*e, "message"));
  if (!code || !message) return "error code or message is not a string";
  if (!IsDaemonErrorCode(*code)) return "undocumented error code '" + *code + "'";
  if (message->empty()) return "error '" + *code + "' without a message";
  out->code = *code;
  out->message = *message;
  return {};
}

struct Completion {
  std::string name;
  float score = 0;
  friend bool operator==(const Completion& a, const Completion& b) { return a.name == b.name && a.score == b.score; }
};

struct QueryAnswer {
  uint64_t version = 0;
  std::vector<Completion> results;
};

// Checks a successful query reply against the request: exactly the keys
// ok, id, version, missing, results; the version (the pinned one when
// pinned); the missing slot; at most k results, each exactly {name, score,
// confidence} with float32 score and confidence, confidence = sigmoid(score)
// in [0, 1], scores finite and best first, names distinct.
inline std::string CheckQueryReply(const Reply& r, const protocol::QueryRequest& q, QueryAnswer* out) {
  std::string error;
  const std::set<std::string> keys = internal::Keys(r.root(), &error);
  if (!error.empty()) return error;
  if (keys != std::set<std::string>{"ok", "id", "version", "missing", "results"}) {
    return "query reply with keys " + internal::Join(keys);
  }
  auto version = r.U("version");
  if (!version || *version == 0) return "query reply without a version >= 1";
  if (q.version && *version != *q.version) {
    return "pinned version " + std::to_string(*q.version) + " answered by " + std::to_string(*version);
  }
  if (Reply::S(r.Get("missing")) != std::string(protocol::SlotName(q.missing))) return "wrong 'missing'";
  const msgpack::object* res = r.Get("results");
  if (res->type != msgpack::type::ARRAY) return "'results' is not an array";
  if (res->via.array.size > q.k) return "more results than k";
  out->version = *version;
  out->results.clear();
  std::set<std::string> names;
  for (uint32_t i = 0; i < res->via.array.size; ++i) {
    const msgpack::object& c = res->via.array.ptr[i];
    if (c.type != msgpack::type::MAP) return "a result is not a map";
    const std::set<std::string> ck = internal::Keys(c, &error);
    if (!error.empty()) return error;
    if (ck != std::set<std::string>{"name", "score", "confidence", "probability"}) {
      return "a result has keys " + internal::Join(ck);
    }
    auto name = Reply::S(Reply::Find(c, "name"));
    const msgpack::object* score = Reply::Find(c, "score");
    const msgpack::object* conf = Reply::Find(c, "confidence");
    if (!name || name->empty()) return "a result without a name";
    if (score->type != msgpack::type::FLOAT32 || conf->type != msgpack::type::FLOAT32) {
      return "score or confidence is not a float32";
    }
    const float s = static_cast<float>(score->via.f64), p = static_cast<float>(conf->via.f64);
    if (!std::isfinite(s)) return "a score is not finite";
    if (!(p >= 0.0f && p <= 1.0f) || std::fabs(p - Confidence(s)) > 1e-6f) {
      return "confidence " + std::to_string(p) + " is not sigmoid(" + std::to_string(s) + ")";
    }
    if (!out->results.empty() && s > out->results.back().score) return "results are not best first";
    if (!names.insert(*name).second) return "result '" + *name + "' twice";
    out->results.push_back({*name, s});
  }
  return {};
}

// ---- A client connection ------------------------------------------------------

// One REQ or DEALER socket to the daemon. Call() sends a request under a
// fresh numeric id and waits for the reply carrying that id.
class Connection {
 public:
  enum class Kind { kReq, kDealer };
  enum class Outcome { kReply, kTimeout, kAborted };

  Connection(zmq::context_t* ctx, std::string endpoint, Kind kind, uint64_t first_id = 1)
      : client_(ctx, std::move(endpoint),
                kind == Kind::kReq ? harness::RawClient::Kind::kReq : harness::RawClient::Kind::kDealer),
        kind_(kind),
        next_id_(first_id) {}

  // A new socket (after a timeout a REQ socket cannot send again).
  void Reset() { client_.Reset(); }

  // Sends `request` with a fresh id (*id) and waits up to timeout_ms for
  // its reply (*reply: the single reply frame; a reply of more frames is
  // returned with *frames_ok false). Stops early, kAborted, once *abort is
  // set. After a timeout or an abort the socket is reset.
  Outcome Call(protocol::Request request, int timeout_ms, std::string* reply, uint64_t* id, bool* frames_ok,
               const std::atomic<bool>* abort = nullptr) {
    *id = next_id_++;
    msgpack::sbuffer idbuf;
    msgpack::pack(idbuf, *id);
    request.id.assign(idbuf.data(), idbuf.size());
    client_.Send(protocol::EncodeRequest(request));
    const auto deadline = Clock::now() + std::chrono::milliseconds(timeout_ms);
    while (true) {
      const auto left = std::chrono::duration_cast<std::chrono::milliseconds>(deadline - Clock::now()).count();
      std::optional<std::vector<std::string>> frames =
          left > 0 ? client_.RecvFrames(static_cast<int>(left), abort) : std::nullopt;
      if (!frames) {
        Reset();
        return abort && abort->load() ? Outcome::kAborted : Outcome::kTimeout;
      }
      if (frames->empty()) continue;
      *frames_ok = frames->size() == 1;
      *reply = frames->back();
      if (kind_ == Kind::kDealer) {
        // A late reply to an earlier request of this socket: not this one's.
        Reply r;
        if (ParseReply(*reply, *id, &r).find("the reply's id") == 0) {
          const auto got = Reply::U(r.Get("id"));
          if (got && *got < *id) continue;
        }
      }
      return Outcome::kReply;
    }
  }

  const std::string& endpoint() const { return client_.endpoint(); }

 private:
  harness::RawClient client_;
  Kind kind_;
  uint64_t next_id_;
};

// A Call() whose reply must arrive and be well-formed. Returns "" and fills
// *reply, "aborted", or what went wrong.
inline std::string CallChecked(Connection& c, const protocol::Request& req, int timeout_ms, Reply* reply,
                               const std::atomic<bool>* abort = nullptr) {
  std::string bytes;
  uint64_t id = 0;
  bool frames_ok = true;
  switch (c.Call(req, timeout_ms, &bytes, &id, &frames_ok, abort)) {
    case Connection::Outcome::kAborted: return "aborted";
    case Connection::Outcome::kTimeout:
      return std::string("no reply to ") + std::string(protocol::OpName(req.op())) + " within " +
             std::to_string(timeout_ms) + " ms";
    case Connection::Outcome::kReply: break;
  }
  if (!frames_ok) return "a reply of more than one frame";
  std::string e = ParseReply(bytes, id, reply);
  if (!e.empty()) return std::string(protocol::OpName(req.op())) + " reply malformed: " + e;
  return {};
}

inline protocol::Request Req(protocol::RequestBody body) {
  protocol::Request r;
  r.body = std::move(body);
  return r;
}

// ---- Deterministic observe batches ----------------------------------------------

inline uint64_t Mix(uint64_t x) {
  x += 0x9E3779B97F4A7C15ull;
  x = (x ^ (x >> 30)) * 0xBF58476D1CE4E5B9ull;
  x = (x ^ (x >> 27)) * 0x94D049BB133111EBull;
  return x ^ (x >> 31);
}

inline uint64_t HashName(std::string_view s) {
  uint64_t h = 1469598103934665603ull;
  for (char c : s) h = (h ^ static_cast<unsigned char>(c)) * 1099511628211ull;
  return h;
}

// Entity and relation names of the generated batches: obj0..obj199,
// place0..place39, rel0..rel7.
inline constexpr int kObjects = 200, kPlaces = 40, kRelations = 8;

// The n-th batch of `source`: a pure function of (source, n), of 1 to
// max_batch triples. Its time is n seconds, which names the batch in the log.
inline protocol::ObserveRequest BatchFor(const std::string& source, uint64_t n, int max_batch) {
  protocol::ObserveRequest b;
  const uint64_t h = Mix(HashName(source) ^ (n * 0x2545F4914F6CDD1Dull));
  const size_t size = 1 + h % static_cast<uint64_t>(max_batch);
  for (size_t k = 0; k < size; ++k) {
    const uint64_t x = Mix(h + k);
    const bool to_place = (x >> 60) % 2 == 0;
    b.triples.push_back({"obj" + std::to_string(x % kObjects), "rel" + std::to_string((x >> 20) % kRelations),
                         to_place ? "place" + std::to_string((x >> 40) % kPlaces)
                                  : "obj" + std::to_string((x >> 40) % kObjects)});
  }
  b.source = source;
  b.batch_id = "b" + std::to_string(n);
  b.time = static_cast<double>(n);
  return b;
}

struct LoggedBatch {
  Seq first = 0, last = 0;
};

// Groups the store's log into batches (contiguous records of one source and
// time) and checks each is whole and exactly `expected(source, n)` (n = the
// time in seconds). Fills *out with (source, n) -> seqs. Returns "" or what
// is wrong.
inline std::string ScanBatches(
    const Store& store, const std::function<protocol::ObserveRequest(const std::string&, uint64_t)>& expected,
    std::map<std::pair<std::string, uint64_t>, LoggedBatch>* out) {
  out->clear();
  const Vocabulary ents = store.Entities(), rels = store.Relations(), srcs = store.Sources();
  std::vector<LoggedObservation> group, chunk;
  auto check = [&]() -> std::string {
    if (group.empty()) return {};
    const LoggedObservation& g0 = group.front();
    if (g0.source == kNoSource || g0.source >= srcs.size()) return "a log record without a known source";
    const std::string src(srcs.Name(g0.source));
    if (g0.time_unix_ms < 0 || g0.time_unix_ms % 1000 != 0) return "a log record with an unexpected time";
    const uint64_t n = static_cast<uint64_t>(g0.time_unix_ms / 1000);
    const protocol::ObserveRequest b = expected(src, n);
    const std::string where = src + " batch " + std::to_string(n) + " at seq " + std::to_string(g0.seq);
    if (group.size() != b.triples.size()) {
      return "partial batch visible: " + where + " has " + std::to_string(group.size()) + " of " +
             std::to_string(b.triples.size()) + " records";
    }
    for (size_t k = 0; k < group.size(); ++k) {
      const auto& x = group[k];
      if (ents.Name(x.triple.h) != b.triples[k].h || rels.Name(x.triple.r) != b.triples[k].r ||
          ents.Name(x.triple.t) != b.triples[k].t) {
        return "wrong content in " + where;
      }
    }
    if (!out->emplace(std::make_pair(src, n), LoggedBatch{g0.seq, group.back().seq}).second) {
      return "batch stored twice in the log: " + where;
    }
    group.clear();
    return {};
  };
  for (Seq from = 1; from <= store.last_seq(); from += chunk.size()) {
    Status st = store.ReadLog(from, 65536, &chunk);
    if (!st.ok() || chunk.empty()) return "ReadLog: " + st.ToString();
    for (const auto& x : chunk) {
      if (!group.empty() && (x.source != group.front().source || x.time_unix_ms != group.front().time_unix_ms)) {
        if (std::string e = check(); !e.empty()) return e;
      }
      group.push_back(x);
    }
  }
  return check();
}

// The first error any thread reported; later ones are dropped.
class FirstError {
 public:
  void Set(const std::string& e) {
    std::lock_guard<std::mutex> l(mu_);
    if (error_.empty()) error_ = e;
    failed_.store(true);
  }
  bool failed() const { return failed_.load(); }
  std::string get() const {
    std::lock_guard<std::mutex> l(mu_);
    return error_;
  }

 private:
  mutable std::mutex mu_;
  std::string error_;
  std::atomic<bool> failed_{false};
};

// Raises *x to at least v.
inline void RaiseTo(std::atomic<uint64_t>* x, uint64_t v) {
  uint64_t cur = x->load();
  while (cur < v && !x->compare_exchange_weak(cur, v)) {
  }
}

// ---- RunKills -------------------------------------------------------------------
//
// A kill lands at a random moment of streaming, or (early_kill_fraction)
// during start-up, or (term_kill_fraction) while the daemon stops after
// SIGTERM: then requests are answered not_ready, and a batch answered so
// counts as in flight (the log says whether it was stored).

struct KillOptions {
  std::string daemon;                   // the robocsed binary
  std::string dir;                      // working folder: db/ and the logs; must exist
  std::vector<std::string> extra_args;  // more robocsed flags
  int kills = 4;                        // at most this many kills,
  double max_seconds = 0;               //   and none started after this long (0: no limit)
  int writers = 3;                      // observe streams
  int queriers = 2;                     // query streams (they also ask `snapshots`)
  int max_batch = 40;
  int min_run_ms = 150;                 // streaming time before a kill: uniform in
  int max_run_ms = 600;                 //   [min_run_ms, max_run_ms]
  double early_kill_fraction = 0.2;     // kills at a random moment of start-up instead,
  int max_early_ms = 150;               //   up to max_early_ms after exec
  double term_kill_fraction = 0.2;      // kills during a graceful stop instead: SIGTERM,
  int max_term_ms = 60;                 //   then SIGKILL up to max_term_ms later
  int timeout_ms = 20000;               // the longest a reply may take
  uint64_t seed = 1;
  std::function<void(const std::string&)> progress;  // one line per kill; may be empty
};

struct KillReport {
  bool ok = false;
  std::string error;                // the first failed check
  int kills = 0;
  int early_kills = 0;              // during start-up
  int term_kills = 0;               // during a graceful stop (SIGTERM, then SIGKILL)
  int term_clean_exits = 0;         //   of which had already exited 0 before the SIGKILL
  int restarts_checked = 0;         // restarts whose served snapshot was checked
  int resumed_from_snapshot = 0;    // of them, served a persisted snapshot at once and resumed training from it
  int first_passes = 0;             // restarts with observations but no snapshot (a first pass is right)
  uint64_t acked_batches = 0;       // distinct acknowledged batches, all found whole at their seqs
  uint64_t acked_observations = 0;
  uint64_t resent_in_flight = 0;    // batches in flight at a kill, re-sent after the restart
  uint64_t resent_duplicates = 0;   //   of which had been stored although the kill took their reply
                                    //   (acknowledged as duplicates, with the seqs the log holds)
  uint64_t queries_answered = 0;
  uint64_t query_errors = 0;        // documented errors (unknown_entity before a model knows a name, ...)
  uint64_t max_version = 0;         // newest version served
  Seq final_last_seq = 0;
  int final_exit_status = -1;       // of the last daemon, stopped with SIGTERM
  double seconds = 0;
};

namespace internal {

struct WriterLedger {
  uint64_t next = 0;                       // next batch number to send
  std::optional<uint64_t> in_flight;       // sent, no reply before the kill
  std::optional<LoggedBatch> in_flight_stored;  // where the log holds it, if it does
  std::map<uint64_t, LoggedBatch> acked;
};

// What the restarted daemon must serve: the newest persisted snapshot.
struct Persisted {
  uint64_t version = 0;  // 0: none
  Seq trained_through = 0;
  Seq last_seq = 0;
  std::string probe_h, probe_r;  // names the snapshot knows
};

// Checks a daemon just restarted on the store against what was persisted
// there (`persisted`): it serves that snapshot at once (ping, query,
// snapshots), reports every stored observation, and resumes its trainer
// from it (or runs a first pass when there was none). Counts into *rep.
// Returns "" or what is wrong.
inline std::string CheckRestart(const KillOptions& o, const Persisted& persisted, zmq::context_t& ctx,
                                const std::string& ep, const std::string& log, KillReport* rep) {
  Connection c(&ctx, ep, Connection::Kind::kReq, 1u << 30);
  Reply r;
  if (std::string e = CallChecked(c, Req(protocol::PingRequest{}), o.timeout_ms, &r); !e.empty()) return e;
  if (!r.ok) return "ping failed: " + r.code;
  // Publisher::Open loads the newest persisted snapshot, and logs it, before
  // the socket is bound: it is served from the first request. (A newer
  // version may already be out when the resumed trainer published.)
  const std::optional<uint64_t> v = r.U("version");
  const std::string start_log = ReadWholeFile(log);
  if (persisted.version == 0) {
    if (start_log.find("serving snapshot ") != std::string::npos) {
      return "the daemon serves a snapshot at start although none was persisted";
    }
  } else {
    if (!v || *v < persisted.version) {
      return "the restarted daemon serves version " + (v ? std::to_string(*v) : std::string("none")) +
             ", older than the newest persisted " + std::to_string(persisted.version);
    }
    if (start_log.find("serving snapshot " + std::to_string(persisted.version) + " (") == std::string::npos) {
      return "the daemon did not load the newest persisted snapshot " + std::to_string(persisted.version) +
             " at start; its log:\n" + start_log;
    }
  }
  if (std::string e = CallChecked(c, Req(protocol::StatsRequest{}), o.timeout_ms, &r); !e.empty()) return e;
  if (!r.ok) return "stats failed: " + r.code;
  if (r.U("observations") != persisted.last_seq) {
    return "stats reports " + std::to_string(r.U("observations").value_or(0)) + " observations, the store holds " +
           std::to_string(persisted.last_seq);
  }
  if (persisted.version != 0) {
    // Served at once: a query answers from the persisted snapshot (or a newer one).
    protocol::QueryRequest q;
    q.h = persisted.probe_h;
    q.r = persisted.probe_r;
    q.missing = protocol::Slot::kTail;
    q.k = 5;
    if (std::string e = CallChecked(c, Req(q), o.timeout_ms, &r); !e.empty()) return e;
    if (!r.ok) return "a query of known names after the restart failed: " + r.code + ": " + r.message;
    QueryAnswer a;
    if (std::string e = CheckQueryReply(r, q, &a); !e.empty()) return e;
    if (a.version < persisted.version) return "a query after the restart answered from an older version";
    if (std::string e = CallChecked(c, Req(protocol::SnapshotsRequest{}), o.timeout_ms, &r); !e.empty()) return e;
    bool found = false;
    const msgpack::object* list = r.Get("snapshots");
    for (uint32_t i = 0; list && list->type == msgpack::type::ARRAY && i < list->via.array.size; ++i) {
      const msgpack::object& s = list->via.array.ptr[i];
      if (Reply::U(Reply::Find(s, "version")) != persisted.version) continue;
      found = true;
      if (Reply::U(Reply::Find(s, "trained_through_seq")) != persisted.trained_through) {
        return "snapshots reports another trained-through seq for the persisted version";
      }
    }
    if (!found) return "snapshots does not list the persisted version " + std::to_string(persisted.version);
  }
  // The trainer resumes from the served snapshot rather than training anew.
  const std::string resumed = "training online from snapshot " + std::to_string(persisted.version) +
                              " (trained through seq " + std::to_string(persisted.trained_through) + ")";
  const std::string first_pass = "a first training pass over " + std::to_string(persisted.last_seq);
  const auto deadline = Clock::now() + std::chrono::milliseconds(o.timeout_ms);
  while (true) {
    const std::string text = ReadWholeFile(log);
    if (persisted.version != 0) {
      if (text.find("a first training pass") != std::string::npos) {
        return "the daemon trained from scratch although snapshot " + std::to_string(persisted.version) +
               " was persisted";
      }
      if (text.find(resumed) != std::string::npos) {
        ++rep->resumed_from_snapshot;
        break;
      }
    } else if (persisted.last_seq == 0 || text.find(first_pass) != std::string::npos) {
      if (persisted.last_seq > 0) ++rep->first_passes;
      break;
    }
    if (Clock::now() > deadline) {
      return "the log never said '" + (persisted.version ? resumed : first_pass) + "'; its end:\n" + Tail(log);
    }
    std::this_thread::sleep_for(std::chrono::milliseconds(20));
  }
  ++rep->restarts_checked;
  return {};
}

}  // namespace internal

inline KillReport RunKills(const KillOptions& o) {
  using internal::Persisted;
  using internal::WriterLedger;
  KillReport rep;
  const auto t0 = Clock::now();
  std::mt19937_64 rng(o.seed);
  const std::string db = o.dir + "/db";
  std::vector<WriterLedger> ledgers(static_cast<size_t>(o.writers));
  auto source = [](int w) { return "w" + std::to_string(w); };
  auto expected = [&](const std::string& src, uint64_t n) { return BatchFor(src, n, o.max_batch); };
  Persisted persisted;
  std::atomic<uint64_t> max_version_seen{0};  // newest version in any reply, over every daemon
  // Versions in (persisted.version, no_reuse_through] were served before a
  // kill and lost with it: no later reply may name one.
  uint64_t no_reuse_through = 0;
  // Trained-through seq of the newest version `snapshots` named, by the
  // daemon of this epoch: after a kill -9 the next one resumes from the
  // newest persisted snapshot, which may be trained through less (the
  // trainer persists at most once a period), but what a daemon served it
  // persists at a clean stop.
  std::atomic<uint64_t> max_through_seen{0};
  std::atomic<uint64_t> queries_answered{0}, query_errors{0};

  auto fail = [&](std::string e) {
    rep.ok = false;
    rep.error = std::move(e);
    rep.max_version = max_version_seen.load();
    rep.queries_answered = queries_answered.load();
    rep.query_errors = query_errors.load();
    rep.seconds = SecondsSince(t0);
    return rep;
  };

  // One epoch per kill, then a last one stopped with SIGTERM.
  for (int epoch = 0;; ++epoch) {
    const bool last = epoch >= o.kills || (o.max_seconds > 0 && SecondsSince(t0) >= o.max_seconds);
    const std::string log = o.dir + "/robocsed-" + std::to_string(epoch) + ".log";
    DaemonProcess d;
    max_through_seen = 0;
    if (Status e = d.Start(o.daemon, DaemonArgs(db, o.extra_args), log); !e.ok()) return fail(e.ToString());
    const double dice = std::uniform_real_distribution<double>(0, 1)(rng);
    const bool early = !last && dice < o.early_kill_fraction;
    const bool term = !last && !early && dice < o.early_kill_fraction + o.term_kill_fraction;
    const int early_ms = static_cast<int>(rng() % static_cast<uint64_t>(o.max_early_ms + 1));
    const int term_ms = static_cast<int>(rng() % static_cast<uint64_t>(o.max_term_ms + 1));
    const int run_ms = o.min_run_ms + static_cast<int>(rng() % static_cast<uint64_t>(o.max_run_ms - o.min_run_ms + 1));
    const uint64_t stream_seed = rng();
    uint64_t acks_this_epoch = 0;
    std::atomic<uint64_t> resent{0}, resent_dup{0};
    std::string what;
    bool clean_stop = false;  // the daemon exited 0 on SIGTERM (it flushed its snapshot)
    if (early) {
      std::this_thread::sleep_for(std::chrono::milliseconds(early_ms));
      if (!d.Kill()) {
        return fail("robocsed ended by itself (status " + std::to_string(d.exit_status()) + ") during start-up:\n" +
                    Tail(log));
      }
      ++rep.early_kills;
      what = "during start-up, " + std::to_string(early_ms) + " ms after exec";
    } else {
      Result<std::string> listening = d.WaitListening(o.timeout_ms / 1000.0);
      if (!listening.ok()) {
        return fail("robocsed did not start (epoch " + std::to_string(epoch) + "): " + listening.status().ToString() +
                    "\n" + Tail(log));
      }
      const std::string ep = *listening;
      zmq::context_t ctx(1);
      if (std::string e = internal::CheckRestart(o, persisted, ctx, ep, log, &rep); !e.empty()) {
        if (!d.Running()) e += " (robocsed ended with status " + std::to_string(d.exit_status()) + ")";
        return fail("restart " + std::to_string(epoch) + ": " + e + "; the log's end:\n" + Tail(log));
      }
      FirstError errors;
      std::atomic<bool> stop{false};
      std::atomic<bool> stopping{false};  // SIGTERM sent: not_ready is a right answer
      std::atomic<uint64_t> acks{0};
      std::vector<std::thread> threads;
      // Each ledger is used by its writer thread only.
      for (int w = 0; w < o.writers; ++w) {
        threads.emplace_back([&, w] {
          try {
            WriterLedger& L = ledgers[static_cast<size_t>(w)];
            Connection c(&ctx, ep, Connection::Kind::kReq);
            // `next` advances only on an ack, so a batch in flight at the
            // last kill is batch `next`: it goes first, with its batch_id.
            const std::optional<uint64_t> resend = L.in_flight;
            const std::optional<LoggedBatch> resend_stored = L.in_flight_stored;
            while (!stop.load() && !errors.failed()) {
              const uint64_t n = L.next;
              const protocol::ObserveRequest b = BatchFor(source(w), n, o.max_batch);
              L.in_flight = n;
              Reply r;
              std::string e = CallChecked(c, Req(b), o.timeout_ms, &r, &stop);
              if (e == "aborted") return;
              if (!e.empty()) return errors.Set(source(w) + ": " + e);
              // A stopping daemon answers not_ready; the batch stays in flight.
              if (!r.ok && r.code == "not_ready" && stopping.load()) return;
              if (!r.ok) return errors.Set(source(w) + ": observe failed: " + r.code + ": " + r.message);
              const auto accepted = r.U("accepted"), seq = r.U("seq");
              const msgpack::object* dup = r.Get("duplicate");
              if (!accepted || !seq || !dup || dup->type != msgpack::type::BOOLEAN || *accepted != b.triples.size() ||
                  *seq < *accepted) {
                return errors.Set(source(w) + ": malformed observe reply");
              }
              const LoggedBatch got{*seq - *accepted + 1, *seq};
              const bool duplicate = dup->via.boolean;
              if (resend && n == *resend) {
                resent.fetch_add(1);
                if (duplicate) resent_dup.fetch_add(1);
                if (duplicate != resend_stored.has_value()) {
                  return errors.Set(source(w) + ": batch " + std::to_string(n) + ", in flight at the kill, was " +
                                    (resend_stored ? "stored" : "not stored") + " but its re-send is acknowledged " +
                                    (duplicate ? "as a duplicate" : "as new"));
                }
                if (resend_stored && (resend_stored->first != got.first || resend_stored->last != got.last)) {
                  return errors.Set(source(w) + ": batch " + std::to_string(n) +
                                    " re-sent after the kill is acknowledged with other seqs than the log holds");
                }
              } else if (duplicate) {
                return errors.Set(source(w) + ": new batch " + std::to_string(n) + " acknowledged as a duplicate");
              }
              L.acked[n] = got;
              L.in_flight.reset();
              L.in_flight_stored.reset();
              L.next = n + 1;
              acks.fetch_add(1);
            }
          } catch (const std::exception& e) {
            errors.Set(std::string("writer: ") + e.what());
          }
        });
      }
      for (int qi = 0; qi < o.queriers; ++qi) {
        threads.emplace_back([&, qi] {
          try {
            std::mt19937_64 qrng(stream_seed + static_cast<uint64_t>(qi));
            Connection c(&ctx, ep, qi % 2 ? Connection::Kind::kDealer : Connection::Kind::kReq);
            uint64_t mine = persisted.version;  // this client's newest version
            for (uint64_t i = 0; !stop.load() && !errors.failed(); ++i) {
              Reply r;
              if (i % 8 == 7) {
                std::string e = CallChecked(c, Req(protocol::SnapshotsRequest{}), o.timeout_ms, &r, &stop);
                if (e == "aborted") return;
                if (!e.empty()) return errors.Set(e);
                if (!r.ok && r.code == "not_ready" && stopping.load()) return;
                if (!r.ok) return errors.Set("snapshots failed: " + r.code);
                const auto latest = r.U("latest");
                const msgpack::object* list = r.Get("snapshots");
                if (!list || list->type != msgpack::type::ARRAY) return errors.Set("snapshots: no list");
                for (uint32_t k = 0; k < list->via.array.size; ++k) {
                  const msgpack::object& s = list->via.array.ptr[k];
                  if (latest && Reply::U(Reply::Find(s, "version")) == latest) {
                    const auto through = Reply::U(Reply::Find(s, "trained_through_seq"));
                    if (!through) return errors.Set("snapshots: no trained_through_seq");
                    RaiseTo(&max_through_seen, *through);
                  }
                }
                if (latest) {
                  if (*latest < mine) return errors.Set("snapshots names an older latest version");
                  mine = *latest;
                  RaiseTo(&max_version_seen, *latest);
                }
                continue;
              }
              protocol::QueryRequest q;
              q.h = "obj" + std::to_string(qrng() % kObjects);
              q.r = "rel" + std::to_string(qrng() % kRelations);
              q.missing = protocol::Slot::kTail;
              q.k = 1 + static_cast<uint32_t>(qrng() % 50);
              std::string e = CallChecked(c, Req(q), o.timeout_ms, &r, &stop);
              if (e == "aborted") return;
              if (!e.empty()) return errors.Set(e);
              if (!r.ok) {
                if (r.code != "unknown_entity" && r.code != "unknown_relation" && r.code != "not_ready") {
                  return errors.Set("query failed: " + r.code + ": " + r.message);
                }
                if (r.code == "not_ready" && stopping.load()) return;
                if (r.code == "not_ready" && mine > 0) return errors.Set("not_ready after a model was served");
                query_errors.fetch_add(1);
                continue;
              }
              QueryAnswer a;
              if (std::string ce = CheckQueryReply(r, q, &a); !ce.empty()) return errors.Set(ce);
              if (a.version < mine) {
                return errors.Set("versions went backwards: " + std::to_string(mine) + " then " +
                                  std::to_string(a.version));
              }
              if (a.version > persisted.version && a.version <= no_reuse_through) {
                return errors.Set("version " + std::to_string(a.version) +
                                  " was served before the kill and is given to another snapshot after it");
              }
              mine = a.version;
              RaiseTo(&max_version_seen, a.version);
              queries_answered.fetch_add(1);
            }
          } catch (const std::exception& e) {
            errors.Set(std::string("querier: ") + e.what());
          }
        });
      }
      if (last) {
        std::this_thread::sleep_for(std::chrono::milliseconds(run_ms));
        stop.store(true);
        for (auto& t : threads) t.join();
        if (errors.failed()) return fail("last epoch: " + errors.get());
        rep.final_exit_status = d.Signal(SIGTERM, o.timeout_ms / 1000.0);
        if (rep.final_exit_status != 0) {
          return fail("robocsed did not stop cleanly on SIGTERM (status " + std::to_string(rep.final_exit_status) +
                      "):\n" + Tail(log));
        }
        what = "stopped with SIGTERM after " + std::to_string(run_ms) + " ms";
        clean_stop = true;
      } else {
        // Kill while the streams run; the deadline sleep also watches for errors.
        const auto kill_at = Clock::now() + std::chrono::milliseconds(run_ms);
        while (Clock::now() < kill_at && !errors.failed()) std::this_thread::sleep_for(std::chrono::milliseconds(5));
        if (term) {
          if (!d.Running()) {
            return fail("robocsed ended by itself (status " + std::to_string(d.exit_status()) + "):\n" + Tail(log));
          }
          stopping.store(true);
          d.Send(SIGTERM);
          std::this_thread::sleep_for(std::chrono::milliseconds(term_ms));
        }
        const bool was_running = d.Kill();
        stop.store(true);
        for (auto& t : threads) t.join();
        if (errors.failed()) return fail("epoch " + std::to_string(epoch) + ": " + errors.get());
        if (term) {
          ++rep.term_kills;
          if (!was_running && d.exit_status() != 0) {
            return fail("robocsed ended with status " + std::to_string(d.exit_status()) + " after SIGTERM:\n" +
                        Tail(log));
          }
          if (!was_running) ++rep.term_clean_exits;
          clean_stop = !was_running;
          what = "after " + std::to_string(run_ms) + " ms of streaming, " + std::to_string(term_ms) +
                 " ms after SIGTERM" + (was_running ? "" : " (it had already exited 0)");
        } else {
          if (!was_running) {
            return fail("robocsed ended by itself (status " + std::to_string(d.exit_status()) + "):\n" + Tail(log));
          }
          what = "after " + std::to_string(run_ms) + " ms of streaming";
        }
      }
      acks_this_epoch = acks.load();
    }
    if (!last) ++rep.kills;

    // The daemon is dead: check the store here.
    auto so = Store::Open(db, StoreOptions{});
    if (!so.ok()) return fail("reopening the store after epoch " + std::to_string(epoch) + ": " + so.status().ToString());
    std::unique_ptr<Store> s = std::move(so).value();
    if (Status v = s->Verify(); !v.ok()) return fail("Verify after epoch " + std::to_string(epoch) + ": " + v.ToString());
    std::map<std::pair<std::string, uint64_t>, LoggedBatch> in_log;
    if (std::string e = ScanBatches(*s, expected, &in_log); !e.empty()) {
      return fail("after epoch " + std::to_string(epoch) + ": " + e);
    }
    rep.acked_batches = rep.acked_observations = 0;
    uint64_t unacked_now = 0;
    for (int w = 0; w < o.writers; ++w) {
      WriterLedger& L = ledgers[static_cast<size_t>(w)];
      uint64_t stored_of_w = 0;
      for (const auto& [key, b] : in_log) {
        if (key.first != source(w)) continue;
        ++stored_of_w;
        if (key.second >= L.next && key.second != L.in_flight.value_or(UINT64_MAX)) {
          return fail(source(w) + " batch " + std::to_string(key.second) + " is in the log but was never sent");
        }
      }
      for (const auto& [n, a] : L.acked) {
        auto it = in_log.find({source(w), n});
        if (it == in_log.end()) {
          return fail("acknowledged batch lost: " + source(w) + " batch " + std::to_string(n) + " (seqs " +
                      std::to_string(a.first) + ".." + std::to_string(a.last) + ")");
        }
        if (it->second.first != a.first || it->second.last != a.last) {
          return fail("acknowledged batch at other seqs: " + source(w) + " batch " + std::to_string(n));
        }
        ++rep.acked_batches;
        rep.acked_observations += a.last - a.first + 1;
      }
      unacked_now += stored_of_w - L.acked.size();
      L.in_flight_stored.reset();
      if (L.in_flight) {
        auto it = in_log.find({source(w), *L.in_flight});
        if (it != in_log.end()) L.in_flight_stored = it->second;
      }
    }
    rep.resent_in_flight += resent.load();
    rep.resent_duplicates += resent_dup.load();
    // The newest persisted snapshot: at least what clients were served.
    const std::vector<uint64_t> versions = s->SnapshotVersions();
    Persisted p;
    p.last_seq = s->last_seq();
    if (!versions.empty()) {
      p.version = versions.back();
      Result<std::string> bytes = s->GetSnapshot(p.version);
      if (!bytes.ok()) return fail("reading persisted snapshot: " + bytes.status().ToString());
      auto snap = DecodeSnapshot(*bytes);
      if (!snap.ok()) return fail("persisted snapshot " + std::to_string(p.version) + " does not decode: " +
                                  snap.status().ToString());
      p.trained_through = (*snap)->meta().trained_through_seq;
      if ((*snap)->entities().size() == 0 || (*snap)->relations().size() == 0) {
        return fail("persisted snapshot " + std::to_string(p.version) + " is empty");
      }
      p.probe_h = (*snap)->entities().Name(0);
      p.probe_r = (*snap)->relations().Name(0);
    }
    if (clean_stop && p.version < max_version_seen.load()) {
      return fail("after epoch " + std::to_string(epoch) + ": version " + std::to_string(max_version_seen.load()) +
                  " was served but the newest persisted is " + std::to_string(p.version));
    }
    if (clean_stop && p.trained_through < max_through_seen.load()) {
      return fail("after epoch " + std::to_string(epoch) + ": a served snapshot was trained through seq " +
                  std::to_string(max_through_seen.load()) + " but the newest persisted only through " +
                  std::to_string(p.trained_through));
    }
    if (p.version < persisted.version) return fail("the newest persisted version went backwards");
    persisted = p;
    no_reuse_through = std::max(no_reuse_through, max_version_seen.load());
    rep.final_last_seq = s->last_seq();
    s.reset();
    if (o.progress) {
      o.progress((last ? std::string("final run ") : "kill " + std::to_string(epoch + 1) + " ") +
                 what + ": " + std::to_string(acks_this_epoch) + " acks; store verified: " +
                 std::to_string(rep.acked_batches) + " acknowledged batches whole at their seqs, " +
                 std::to_string(unacked_now) + " stored without ack, log " +
                 std::to_string(rep.final_last_seq) + "; newest persisted snapshot " +
                 (p.version ? std::to_string(p.version) + " (trained through " + std::to_string(p.trained_through) + ")"
                            : std::string("none")) +
                 ", newest served " + std::to_string(max_version_seen.load()));
    }
    if (last) break;
  }
  rep.ok = true;
  rep.max_version = max_version_seen.load();
  rep.queries_answered = queries_answered.load();
  rep.query_errors = query_errors.load();
  rep.seconds = SecondsSince(t0);
  return rep;
}

// ---- RunSwaps -------------------------------------------------------------------

struct SwapOptions {
  std::string daemon;                   // the robocsed binary
  std::string dir;                      // working folder: db/ and the log; must exist
  std::vector<std::string> extra_args;  // more robocsed flags
  int clients = 64;                     // concurrent query clients (half REQ, half DEALER)
  double seconds = 2.0;                 // of load
  int restores = 2;                     // restores of an exported snapshot during the load
  int workers = 4;                      // robocsed --workers
  int timeout_ms = 30000;               // the longest a reply may take
  uint64_t seed = 1;
  std::function<void(const std::string&)> progress;  // may be empty
};

struct SwapReport {
  bool ok = false;
  std::string error;
  uint64_t replies = 0;                 // to the query clients
  uint64_t answers = 0;                 // ok query replies, all well-formed
  uint64_t pinned_answers = 0;          // of them, to a pinned version
  std::map<std::string, uint64_t> errors_by_code;  // documented errors the query clients got
  uint64_t versions_seen = 0;           // distinct versions that answered
  uint64_t first_version = 0, last_version = 0;
  uint64_t same_version_checks = 0;     // answers compared with an earlier one of the same query and version
  std::vector<std::pair<uint64_t, uint64_t>> restores;  // (exported version, restored as)
  uint64_t restore_probe_checks = 0;    // probes of a restored version identical to the exported one
  int corrupt_refused = 0;              // damaged files refused with `corruption`
  uint64_t observed_batches = 0;        // acknowledged during the load
  uint64_t max_in_flight = 0;           // stats.in_flight seen during the load (at most workers)
  int exit_status = -1;                 // of robocsed after SIGTERM
  double seconds = 0;
  double queries_per_second = 0;
};

namespace internal {

// Seeds a fresh daemon with observations and fills *probes with queries
// over their names, then waits until a model answers every probe. Returns
// "" or what went wrong.
template <typename Expected>
std::string SeedForSwaps(const SwapOptions& o, zmq::context_t& ctx, const std::string& ep, const std::string& log,
                         const Expected& expected, std::vector<protocol::QueryRequest>* probes) {
  constexpr int kSeedBatches = 12;
  Connection c(&ctx, ep, Connection::Kind::kReq, 1u << 30);
  for (int n = 0; n < kSeedBatches; ++n) {
    Reply r;
    if (std::string e = CallChecked(c, Req(expected("seed", n)), o.timeout_ms, &r); !e.empty()) return e;
    if (!r.ok) return "seed observe failed: " + r.code;
  }
  const protocol::ObserveRequest first = expected("seed", 0);
  const uint32_t ks[] = {1, 10, 100, 1000};
  for (size_t i = 0; i < 12; ++i) {
    const auto& t = first.triples[i % first.triples.size()];
    protocol::QueryRequest q;
    q.k = ks[i % 4];
    if (i % 3 == 0) {
      q.h = t.h, q.r = t.r, q.missing = protocol::Slot::kTail;
    } else if (i % 3 == 1) {
      q.r = t.r, q.t = t.t, q.missing = protocol::Slot::kHead;
    } else {
      q.h = t.h, q.t = t.t, q.missing = protocol::Slot::kRelation;
    }
    probes->push_back(q);
  }
  // Until a model answers every probe.
  const auto deadline = Clock::now() + std::chrono::milliseconds(o.timeout_ms);
  for (size_t i = 0; i < probes->size();) {
    Reply r;
    if (std::string e = CallChecked(c, Req((*probes)[i]), o.timeout_ms, &r); !e.empty()) return e;
    if (r.ok) {
      ++i;
      continue;
    }
    if (r.code != "not_ready" && r.code != "unknown_entity" && r.code != "unknown_relation") {
      return "probe failed: " + r.code + ": " + r.message;
    }
    if (Clock::now() > deadline) return "no model answered the probes in time:\n" + Tail(log);
    std::this_thread::sleep_for(std::chrono::milliseconds(20));
  }
  return {};
}

}  // namespace internal

inline SwapReport RunSwaps(const SwapOptions& o) {
  SwapReport rep;
  const auto t0 = Clock::now();
  const std::string db = o.dir + "/db";
  const std::string log = o.dir + "/robocsed.log";
  auto fail = [&](std::string e) {
    rep.ok = false;
    rep.error = std::move(e);
    rep.seconds = SecondsSince(t0);
    return rep;
  };
  constexpr int kSeedBatch = 40, kLiveBatch = 20;
  auto expected = [](const std::string& src, uint64_t n) {
    return BatchFor(src, n, src == "seed" ? kSeedBatch : kLiveBatch);
  };

  DaemonProcess d;
  std::vector<std::string> more = {"--backoff-queue-depth", "0", "--workers", std::to_string(o.workers)};
  more.insert(more.end(), o.extra_args.begin(), o.extra_args.end());
  if (Status e = d.Start(o.daemon, DaemonArgs(db, more), log); !e.ok()) return fail(e.ToString());
  Result<std::string> listening = d.WaitListening(o.timeout_ms / 1000.0);
  if (!listening.ok()) return fail("robocsed did not start: " + listening.status().ToString() + "\n" + Tail(log));
  const std::string ep = *listening;
  zmq::context_t ctx(2);

  // Seed data, and probes over its names: (h, r, ?), (?, r, t), (h, ?, t).
  std::vector<protocol::QueryRequest> probes;
  if (std::string e = internal::SeedForSwaps(o, ctx, ep, log, expected, &probes); !e.empty()) return fail(e);

  FirstError errors;
  std::atomic<bool> stop{false};
  std::atomic<uint64_t> served_floor{0};  // newest version in any completed reply
  std::atomic<uint64_t> replies{0}, answers{0}, pinned_answers{0}, same_checks{0}, observed{0}, max_in_flight{0};
  std::mutex mu;  // guards the maps below
  std::map<std::pair<size_t, uint64_t>, std::vector<Completion>> by_version;  // (probe, version) -> answer
  std::map<std::string, uint64_t> error_codes;
  std::set<uint64_t> versions;

  // Records an answer; an earlier one of the same probe and version must be identical.
  auto record = [&](size_t probe, const QueryAnswer& a) -> std::string {
    std::lock_guard<std::mutex> l(mu);
    versions.insert(a.version);
    auto [it, inserted] = by_version.emplace(std::make_pair(probe, a.version), a.results);
    if (inserted) return {};
    same_checks.fetch_add(1);
    if (it->second != a.results) {
      return "two answers of version " + std::to_string(a.version) + " to probe " + std::to_string(probe) + " differ";
    }
    return {};
  };

  const auto load_start = Clock::now();
  const auto deadline = load_start + std::chrono::milliseconds(static_cast<int64_t>(o.seconds * 1000));
  std::vector<std::thread> threads;
  for (int i = 0; i < o.clients; ++i) {
    threads.emplace_back([&, i] {
      try {
        std::mt19937_64 rng(o.seed * 1000003 + static_cast<uint64_t>(i));
        Connection c(&ctx, ep, i % 2 ? Connection::Kind::kDealer : Connection::Kind::kReq);
        uint64_t mine = 0;                 // newest version this client was served
        std::vector<uint64_t> seen;        // versions it was served, for pinning
        while (Clock::now() < deadline && !errors.failed()) {
          const size_t p = rng() % probes.size();
          protocol::QueryRequest q = probes[p];
          if (!seen.empty() && rng() % 8 == 0) q.version = seen[rng() % seen.size()];
          const uint64_t before = served_floor.load();
          Reply r;
          if (std::string e = CallChecked(c, Req(q), o.timeout_ms, &r); !e.empty()) return errors.Set(e);
          replies.fetch_add(1);
          if (!r.ok) {
            // A pinned version may have left the retained window; nothing else may fail.
            if (!(q.version && r.code == "unknown_version")) {
              return errors.Set("query failed: " + r.code + ": " + r.message);
            }
            std::lock_guard<std::mutex> l(mu);
            ++error_codes[r.code];
            continue;
          }
          QueryAnswer a;
          if (std::string e = CheckQueryReply(r, q, &a); !e.empty()) return errors.Set(e);
          if (!q.version) {
            if (a.version < before) {
              return errors.Set("version " + std::to_string(a.version) + " answered after version " +
                                std::to_string(before) + " had been served");
            }
            if (a.version < mine) {
              return errors.Set("one client's versions went backwards: " + std::to_string(mine) + " then " +
                                std::to_string(a.version));
            }
            mine = a.version;
            if (seen.empty() || seen.back() != a.version) seen.push_back(a.version);
            if (seen.size() > 8) seen.erase(seen.begin());
          } else {
            pinned_answers.fetch_add(1);
          }
          RaiseTo(&served_floor, a.version);
          answers.fetch_add(1);
          if (std::string e = record(p, a); !e.empty()) return errors.Set(e);
        }
      } catch (const std::exception& e) {
        errors.Set(std::string("query client: ") + e.what());
      }
    });
  }
  // New observations keep the trainer publishing.
  threads.emplace_back([&] {
    try {
      Connection c(&ctx, ep, Connection::Kind::kReq, 1u << 29);
      for (uint64_t n = 0; Clock::now() < deadline && !errors.failed(); ++n) {
        Reply r;
        if (std::string e = CallChecked(c, Req(expected("live", n)), o.timeout_ms, &r); !e.empty()) {
          return errors.Set(e);
        }
        if (!r.ok) return errors.Set("observe failed: " + r.code + ": " + r.message);
        observed.fetch_add(1);
        std::this_thread::sleep_for(std::chrono::milliseconds(10));
      }
    } catch (const std::exception& e) {
      errors.Set(std::string("writer: ") + e.what());
    }
  });
  // Stats: at most `workers` requests are ever handed to workers.
  threads.emplace_back([&] {
    try {
      Connection c(&ctx, ep, Connection::Kind::kReq, 1u << 28);
      while (Clock::now() < deadline && !errors.failed()) {
        Reply r;
        if (std::string e = CallChecked(c, Req(protocol::StatsRequest{}), o.timeout_ms, &r); !e.empty()) {
          return errors.Set(e);
        }
        if (!r.ok) return errors.Set("stats failed: " + r.code);
        const auto in_flight = r.U("in_flight");
        if (!in_flight || *in_flight > static_cast<uint64_t>(o.workers)) {
          return errors.Set("stats.in_flight " + std::to_string(in_flight.value_or(0)) + " exceeds the workers");
        }
        RaiseTo(&max_in_flight, *in_flight);
        std::this_thread::sleep_for(std::chrono::milliseconds(50));
      }
    } catch (const std::exception& e) {
      errors.Set(std::string("stats: ") + e.what());
    }
  });
  // The admin: export, damaged restores (refused), then the restore.
  std::vector<std::pair<uint64_t, uint64_t>> restores;
  std::atomic<uint64_t> restore_checks{0};
  std::atomic<int> corrupt_refused{0};
  threads.emplace_back([&] {
    try {
      Connection c(&ctx, ep, Connection::Kind::kDealer, 1u << 27);
      std::mt19937_64 rng(o.seed ^ 0xAD);
      const double span = o.seconds / (o.restores + 1);
      for (int k = 0; k < o.restores && !errors.failed(); ++k) {
        // Export somewhere in the first half of this restore's slot.
        const double at = span * k + span * 0.5 * std::uniform_real_distribution<double>(0, 1)(rng);
        std::this_thread::sleep_until(load_start + std::chrono::milliseconds(static_cast<int64_t>(at * 1000)));
        Reply r;
        if (std::string e = CallChecked(c, Req(protocol::ExportRequest{}), o.timeout_ms, &r); !e.empty()) {
          return errors.Set(e);
        }
        if (!r.ok) return errors.Set("export failed: " + r.code);
        const auto exported = r.U("version");
        const msgpack::object* bin = r.Get("data");
        if (!exported || !bin || bin->type != msgpack::type::BIN) return errors.Set("malformed export reply");
        const std::string data(bin->via.bin.ptr, bin->via.bin.size);
        auto snap = DecodeSnapshot(data);
        if (!snap.ok()) return errors.Set("the exported file does not decode: " + snap.status().ToString());
        if ((*snap)->meta().version != *exported) return errors.Set("the exported file names another version");
        // The exported version's answers, asked pinned.
        std::map<size_t, std::vector<Completion>> before;
        for (size_t p = 0; p < probes.size(); ++p) {
          protocol::QueryRequest q = probes[p];
          q.version = *exported;
          if (std::string e = CallChecked(c, Req(q), o.timeout_ms, &r); !e.empty()) return errors.Set(e);
          if (!r.ok) {
            if (r.code != "unknown_version") return errors.Set("pinned probe failed: " + r.code);
            continue;
          }
          QueryAnswer a;
          if (std::string e = CheckQueryReply(r, q, &a); !e.empty()) return errors.Set(e);
          if (std::string e = record(p, a); !e.empty()) return errors.Set(e);
          before[p] = a.results;
        }
        // Let the trainer move on, then offer a damaged and a truncated copy.
        std::this_thread::sleep_for(std::chrono::milliseconds(static_cast<int64_t>(span * 250)));
        std::string damaged = data;
        damaged[damaged.size() - 8] ^= 0x40;
        for (const std::string& bad : {damaged, data.substr(0, data.size() - 1)}) {
          protocol::RestoreRequest rr;
          rr.data = bad;
          if (std::string e = CallChecked(c, Req(rr), o.timeout_ms, &r); !e.empty()) return errors.Set(e);
          if (r.ok || r.code != "corruption") {
            return errors.Set("a damaged snapshot file was not refused with corruption (" +
                              (r.ok ? std::string("ok") : r.code) + ")");
          }
          corrupt_refused.fetch_add(1);
        }
        protocol::RestoreRequest rr;
        rr.data = data;
        const uint64_t latest_before = served_floor.load();
        if (std::string e = CallChecked(c, Req(rr), o.timeout_ms, &r); !e.empty()) return errors.Set(e);
        if (!r.ok) return errors.Set("restore failed: " + r.code + ": " + r.message);
        const auto restored = r.U("version");
        if (!restored || *restored <= latest_before) {
          return errors.Set("restore published version " + std::to_string(restored.value_or(0)) +
                            ", not above the newest served " + std::to_string(latest_before));
        }
        RaiseTo(&served_floor, *restored);
        {
          std::lock_guard<std::mutex> l(mu);
          restores.emplace_back(*exported, *restored);
        }
        // The restored version answers exactly as the exported one did.
        for (const auto& [p, results] : before) {
          protocol::QueryRequest q = probes[p];
          q.version = *restored;
          if (std::string e = CallChecked(c, Req(q), o.timeout_ms, &r); !e.empty()) return errors.Set(e);
          if (!r.ok) {
            if (r.code != "unknown_version") return errors.Set("pinned probe failed: " + r.code);
            continue;
          }
          QueryAnswer a;
          if (std::string e = CheckQueryReply(r, q, &a); !e.empty()) return errors.Set(e);
          if (std::string e = record(p, a); !e.empty()) return errors.Set(e);
          if (a.results != results) {
            return errors.Set("restored version " + std::to_string(*restored) + " answers probe " + std::to_string(p) +
                              " otherwise than the exported version " + std::to_string(*exported));
          }
          restore_checks.fetch_add(1);
        }
      }
    } catch (const std::exception& e) {
      errors.Set(std::string("admin: ") + e.what());
    }
  });
  for (auto& t : threads) t.join();
  const double load_seconds = SecondsSince(load_start);
  if (errors.failed()) return fail(errors.get());
  if (!d.Running()) return fail("robocsed ended (status " + std::to_string(d.exit_status()) + "):\n" + Tail(log));

  rep.replies = replies.load();
  rep.answers = answers.load();
  rep.pinned_answers = pinned_answers.load();
  rep.errors_by_code = error_codes;
  rep.versions_seen = versions.size();
  rep.first_version = versions.empty() ? 0 : *versions.begin();
  rep.last_version = versions.empty() ? 0 : *versions.rbegin();
  rep.same_version_checks = same_checks.load();
  rep.restores = restores;
  rep.restore_probe_checks = restore_checks.load();
  rep.corrupt_refused = corrupt_refused.load();
  rep.observed_batches = observed.load();
  rep.max_in_flight = max_in_flight.load();
  rep.queries_per_second = load_seconds > 0 ? static_cast<double>(rep.replies) / load_seconds : 0;
  if (static_cast<int>(restores.size()) != o.restores) return fail("not every restore ran");
  if (rep.versions_seen < 3) return fail("fewer than 3 versions answered: no snapshot swap happened under the load");

  // Quiet: every worker idle again (the stats request itself is the one in flight).
  {
    Connection c(&ctx, ep, Connection::Kind::kReq, 1u << 26);
    Reply r;
    if (std::string e = CallChecked(c, Req(protocol::StatsRequest{}), o.timeout_ms, &r); !e.empty()) return fail(e);
    if (!r.ok || r.U("in_flight") != 1u) {
      return fail("with no client left, stats.in_flight is " + std::to_string(r.U("in_flight").value_or(0)));
    }
  }
  rep.exit_status = d.Signal(SIGTERM, o.timeout_ms / 1000.0);
  if (rep.exit_status != 0) {
    return fail("robocsed did not stop cleanly on SIGTERM (status " + std::to_string(rep.exit_status) + "):\n" +
                Tail(log));
  }
  // Every batch whole; every acknowledged one there.
  auto so = Store::Open(db, StoreOptions{});
  if (!so.ok()) return fail("reopening the store: " + so.status().ToString());
  if (Status v = (*so)->Verify(); !v.ok()) return fail("Verify: " + v.ToString());
  std::map<std::pair<std::string, uint64_t>, LoggedBatch> in_log;
  if (std::string e = ScanBatches(**so, expected, &in_log); !e.empty()) return fail(e);
  for (uint64_t n = 0; n < rep.observed_batches; ++n) {
    if (!in_log.count({"live", n})) return fail("acknowledged batch live " + std::to_string(n) + " lost");
  }
  rep.ok = true;
  rep.seconds = SecondsSince(t0);
  if (o.progress) {
    o.progress(std::to_string(o.clients) + " clients, " + std::to_string(rep.replies) + " replies in " +
               std::to_string(load_seconds) + " s: versions " + std::to_string(rep.first_version) + ".." +
               std::to_string(rep.last_version) + " (" + std::to_string(rep.versions_seen) + " answered), " +
               std::to_string(rep.restores.size()) + " restores");
  }
  return rep;
}

}  // namespace robocse::chaos
