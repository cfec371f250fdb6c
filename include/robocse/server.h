// The robocsed server: protocol v1 over ZeroMQ, and the service that answers
// it from the Store and the published snapshots.
//
// Sockets. One ROUTER front end bound on ServerOptions::bind (so REQ and
// DEALER clients both work), a pool of worker threads behind an inproc
// backend, and one front thread that moves messages between them. The
// backend is a ROUTER used as a load balancer: a request goes only to an
// idle worker, so a slow request (an fsync'd observe, a large restore)
// never holds up the queries queued behind it; while every worker is busy
// requests wait in the front end's queue (bounded by its high-water mark).
// A message over max_message_bytes makes ZeroMQ drop that connection
// (ZMQ_MAXMSGSIZE); every other request gets exactly one reply.
//
// Envelopes. A REQ client's message reaches a worker as [peer, "", request]
// and a DEALER client's as [peer, request] or [peer, "", request], each after
// one frame holding the caller's CURVE key (empty without CURVE), and with
// the routing ids libzmq generated for ROUTER-DEALER brokers after `peer`;
// the reply goes back with the very envelope the request came with.
// Anything else (no frame or several after the envelope) is answered with
// one bad_request frame after the envelope, which never holds a client
// frame but the delimiter (schemas/protocol.md, "Framing").
//
// Snapshots. The served model is an immutable Snapshot; the Publisher
// (robocse/publisher.h) persists it in the Store and swaps it in (a
// shared_ptr swap in the SnapshotRegistry), so queries never lock against
// a publisher and a query answers from one version from start to end, the
// version its reply names.
//
// Security. With ServerOptions::curve set, the front end is a CurveZMQ
// server: a ZAP 1.0 handler (RFC 27) on inproc://zeromq.zap.01 admits only
// the client public keys in curve.allowed_keys (and curve.admin_keys),
// denying every other key with status 400 before any request is read, and
// names the admitted client by its Z85 key (the ZAP User-Id). The front
// thread passes that key to the worker with the request, and only admin
// keys may run the admin op (restore); any other key gets unauthorized.
// Without curve, every client may run every op.
//
// Thread-safety: Server and Service are thread-safe. Handler
// implementations are called from every worker thread at once.
#pragma once

#include <array>
#include <atomic>
#include <condition_variable>
#include <cstddef>
#include <cstdint>
#include <functional>
#include <memory>
#include <mutex>
#include <optional>
#include <span>
#include <string>
#include <thread>
#include <vector>

#include "robocse/curve_keys.h"
#include "robocse/protocol.h"
#include "robocse/publisher.h"
#include "robocse/snapshot.h"
#include "robocse/status.h"
#include "robocse/triples.h"

namespace robocse {

class Store;

// The software version a ping reports.
inline constexpr const char* kServerName = "robocsed 0.1.0";

// Answers the decoded requests of protocol v1, one method per op. Each
// returns its reply, or a non-OK Status that becomes the error reply.
// A method must not change anything when it fails.
class Handler {
 public:
  virtual ~Handler() = default;
  virtual Result<protocol::PingReply> Ping(const protocol::PingRequest& request) = 0;
  virtual Result<protocol::ObserveReply> Observe(const protocol::ObserveRequest& request) = 0;
  virtual Result<protocol::QueryReply> Query(const protocol::QueryRequest& request) = 0;
  // Several queries at once, one result per request in their order, each
  // the one Query(request) gives alone. The server calls it with the queries
  // a worker takes off its queue together. The default calls Query for each.
  virtual std::vector<Result<protocol::QueryReply>> QueryBatch(
      std::span<const protocol::QueryRequest* const> requests) {
    std::vector<Result<protocol::QueryReply>> out;
    out.reserve(requests.size());
    for (const auto* r : requests) out.push_back(Query(*r));
    return out;
  }
  virtual Result<protocol::ScoreReply> Score(const protocol::ScoreRequest& request) = 0;
  virtual Result<protocol::SnapshotsReply> Snapshots(const protocol::SnapshotsRequest& request) = 0;
  virtual Result<protocol::ExportReply> Export(const protocol::ExportRequest& request) = 0;
  virtual Result<protocol::RestoreReply> Restore(const protocol::RestoreRequest& request) = 0;
  // The Server fills in the fields it knows (in_flight, workers, ops, uptime).
  virtual Result<protocol::StatsReply> Stats(const protocol::StatsRequest& request) = 0;
  // The multiply-adds answering `request` takes, when that is known and the
  // answer waits for no I/O and no lock held across I/O; nullopt otherwise.
  // The server answers requests of little work on its front end's thread,
  // with no hand-off (ServerOptions::inline_work). The default: nullopt
  // (every request goes to a worker).
  virtual std::optional<uint64_t> Work(const protocol::Request&) const { return std::nullopt; }
};

// Who sent a request, as the front end authenticated it.
struct Caller {
  // The client's CURVE public key in Z85 (40 characters), or "" when the
  // server runs without CURVE.
  std::string key;
  // Whether the caller may run admin ops (IsAdminOp). Default: true, as
  // without CURVE.
  bool admin = true;
};

// Whether `op` changes the served state on an operator's behalf and so
// needs an admin caller: restore.
bool IsAdminOp(protocol::Op op);

// Decodes `data[0, size)`, calls the handler's method for its op and returns
// the encoded reply: the op's reply, or the error reply (with the request's
// id when it had a readable one). An admin op from a caller that is not an
// admin is answered unauthorized without calling the handler. A handler
// that throws gets an internal error reply. Never throws anything but
// std::bad_alloc. Sets *op to the op the request names, also when a later
// field is refused (nullopt when it names no known op: not a map, no op,
// an unknown op), and *failed to whether the reply is an error.
std::string HandleRequest(Handler& handler, const char* data, size_t size,
                          const protocol::DecodeLimits& limits, std::optional<protocol::Op>* op,
                          bool* failed, const Caller& caller = {});

// CurveZMQ on the front end (ServerOptions::curve).
struct CurveServerOptions {
  // The server's key pair (robocse keygen). Clients name public_key as
  // the server key. Required.
  CurveKeyPair keys;
  // Client public keys (Z85) admitted; every other key is denied by the
  // ZAP handler. Must not be empty together with admin_keys: a CURVE
  // server that admits nobody is refused.
  std::vector<std::string> allowed_keys;
  // Client public keys (Z85) that may also run admin ops (restore); they
  // are admitted whether or not allowed_keys lists them. Default: none.
  std::vector<std::string> admin_keys;
};

// What the daemon's other parts (the online trainer) hear from the
// Service. Every member may be empty. They are called on worker threads.
struct ServiceHooks {
  // After an observe batch was acknowledged (durable), with its last seq.
  std::function<void(Seq last_seq)> observed;
  // Fleet mode (robocse/fleet.h): observe goes here instead of the store
  // (the replicated log, which applies it to the store); `observed` is then
  // not called.
  std::function<Result<protocol::ObserveReply>(const protocol::ObserveRequest&)> observe;
  // Fleet mode: queries and scores that pin no version are answered from
  // no version above this one or the request's min_version, whichever is
  // higher (the newest a follower already serves, so that no client sees a
  // version that dies with this node); nullopt: no cap. A capped version
  // no longer retained falls back to the latest.
  std::function<std::optional<uint64_t>()> serve_cap;
  // Around the publication of a restored snapshot: `before_restore` once
  // the file was validated, `after_restore` with what was published (or
  // nullptr when publishing failed). Restores are serialised.
  std::function<void()> before_restore;
  std::function<void(std::shared_ptr<const Snapshot> published)> after_restore;
  // Fills in stats fields the Service does not own (reply->training).
  std::function<void(protocol::StatsReply* reply)> stats;
};

struct ServiceOptions {
  // The versions served and how they reach the store (robocse/publisher.h).
  PublisherOptions publishing;
  // What ping reports as `server`. Default: kServerName.
  std::string server_name = kServerName;
  // When entity queries are answered from the compact scan
  // (robocse/scan.h); the answers are the same either way.
  ScanOptions scan;
  // On a machine of 2 cores or more (and scan.helper null), the Service
  // starts a ScanHelper thread (robocse/scan.h) that takes part of a lone
  // large scan, so one query on a large table is read with two cores.
  // Default: true.
  bool scan_helper = true;
};

// The ops of protocol v1 over a Store and a SnapshotRegistry.
class Service : public Handler {
 public:
  // Opens the Publisher of `store`'s served versions (Publisher::Open:
  // the newest persisted snapshot is served at once, older ones are read
  // back on first use) and answers from it. `store` is not owned and must
  // outlive the Service. Fails as Publisher::Open.
  static Result<std::unique_ptr<Service>> Open(Store* store, const ServiceOptions& options);
  ~Service() override;

  // Where new versions go in: the online trainer publishes through it, and
  // the restore op. Never null.
  Publisher* publisher() const { return publisher_.get(); }

  // Replaces the hooks. Thread-safe; a request in progress finishes with
  // the hooks it started with.
  void SetHooks(ServiceHooks hooks);

  // The latest published snapshot, or nullptr before the first.
  std::shared_ptr<const Snapshot> Latest() const;
  const SnapshotRegistry& registry() const { return publisher_->registry(); }
  Store* store() const { return store_; }

  Result<protocol::PingReply> Ping(const protocol::PingRequest& request) override;
  Result<protocol::ObserveReply> Observe(const protocol::ObserveRequest& request) override;
  Result<protocol::QueryReply> Query(const protocol::QueryRequest& request) override;
  std::vector<Result<protocol::QueryReply>> QueryBatch(
      std::span<const protocol::QueryRequest* const> requests) override;
  // Ping: 0; a query: its candidates x dim on the latest snapshot; score:
  // 2 x triples x dim; nullopt for the other ops.
  std::optional<uint64_t> Work(const protocol::Request& request) const override;
  Result<protocol::ScoreReply> Score(const protocol::ScoreRequest& request) override;
  Result<protocol::SnapshotsReply> Snapshots(const protocol::SnapshotsRequest& request) override;
  Result<protocol::ExportReply> Export(const protocol::ExportRequest& request) override;
  Result<protocol::RestoreReply> Restore(const protocol::RestoreRequest& request) override;
  Result<protocol::StatsReply> Stats(const protocol::StatsRequest& request) override;

 private:
  Service(Store* store, const ServiceOptions& options, std::unique_ptr<Publisher> publisher);
  // The snapshot a request asks for: the pinned version or the latest,
  // capped at max(cap, min_version) (ServiceHooks::serve_cap), not older
  // than min_version (NotReady). A pinned version persisted but not in
  // memory is read back from the store.
  Result<std::shared_ptr<const Snapshot>> Resolve(const std::optional<uint64_t>& version,
                                                  const std::optional<uint64_t>& min_version = std::nullopt,
                                                  const std::optional<uint64_t>& cap = std::nullopt) const;
  // The hooks' serve_cap, nullopt without one.
  std::optional<uint64_t> ServeCap() const;

  // Constant after construction.
  Store* const store_;
  const ServiceOptions options_;
  const std::unique_ptr<ScanHelper> scan_helper_;  // null: none
  const ScanOptions scan_;                         // options_.scan, with scan_helper_
  const std::unique_ptr<Publisher> publisher_;
  const int64_t started_unix_ms_;

  std::shared_ptr<const ServiceHooks> Hooks() const;

  mutable std::mutex hooks_mu_;
  std::shared_ptr<const ServiceHooks> hooks_;  // guarded by hooks_mu_; never null
  std::mutex restore_mu_;                      // serialises Restore
};

struct ServerOptions {
  // The ZeroMQ endpoint of the ROUTER front end. "tcp://127.0.0.1:*" binds
  // an ephemeral port (read it back from Server::endpoint()).
  // Default: loopback only, port 5555.
  std::string bind = "tcp://127.0.0.1:5555";
  // Worker threads. Queries are CPU-bound; observes mostly wait for the
  // WAL fsync, and concurrent observes share one fsync (group commit), so
  // a few more workers than cores help ingest. Default: 4 (measured best
  // on 2 cores, see schemas/config.md).
  uint32_t workers = 4;
  // Queries waiting when a worker is free are handed to it together, up to
  // this many, and answered in one pass over the snapshot's entity table
  // (Handler::QueryBatch); a query waits for no other to arrive. 1: one at
  // a time. Default: 32.
  uint32_t max_batch = 32;
  // At most this many workers answer queries at once; queries arriving
  // meanwhile wait and are answered together next. 0: automatic: every
  // core for queries of at least parallel_scan_work multiply-adds (a scan
  // long enough to dwarf the front end's work per request), one fewer than
  // the cores (at least 1) for smaller ones, leaving the front end and
  // ZeroMQ's I/O thread a core. Defaults: 0; 8,388,608 (about 40,000
  // entities at d = 200).
  uint32_t query_threads = 0;
  uint64_t parallel_scan_work = uint64_t{1} << 23;
  // When one thread scans at a time (query_threads 1, or automatic and
  // queries below parallel_scan_work), the front end's thread answers each
  // batch of queries itself instead of handing it to a worker: no thread
  // wakes to take the batch or to take its replies back, and the front end
  // sleeps less, since the queries that arrive during a scan wait in
  // ZeroMQ's queues for the next batch. Other requests still go to the
  // workers; a request that needs the front end (a ping, a small query)
  // waits for the batch under way. Default: true.
  bool front_scan = true;
  // Pins the front end's thread and ZeroMQ's I/O thread to this CPU (-1:
  // not pinned). The two wake each other for every request; on one CPU a
  // wake-up is a local switch, across CPUs it is an interrupt to another
  // CPU, which virtual machines make costly. Workers, the trainer and the
  // scan helper stay unpinned, and batches of queries go to the workers
  // (front_scan is off), so the scans run beside the pinned pair. Start()
  // refuses a CPU this process may not run on. Default: -1.
  int serving_cpu = -1;
  // When the front end has nothing left to do, it polls its sockets for
  // this many microseconds before it sleeps (0: it sleeps at once). A
  // request arriving meanwhile finds it running: no thread wakes, which
  // saves a client that sends its next request soon after a reply the
  // wake-up's latency, at the cost of the CPU spent polling (up to
  // poll_us after each reply when requests come further apart). Default: 0.
  uint32_t poll_us = 0;
  // Requests of at most this many bytes are decoded by the front end's
  // thread, which answers some itself, with no hand-off to a worker (two
  // thread wake-ups saved): those of at most inline_work multiply-adds
  // (Handler::Work: ping, queries and scores on small snapshots) always,
  // and those of at most idle_inline_work when nothing else waits and every
  // worker is idle (a lone client's query). Larger requests (an observe of
  // many triples) are decoded by a worker. front_decode_bytes 0: every
  // request goes to a worker. Defaults: 4096 bytes; 65,536 multiply-adds
  // (300 entities at d = 200, a few microseconds); 4,194,304 (20,000
  // entities at d = 200, under 100 microseconds with the compact scan).
  size_t front_decode_bytes = 4096;
  uint64_t inline_work = 65536;
  uint64_t idle_inline_work = uint64_t{1} << 22;
  // ZMQ_SNDHWM and ZMQ_RCVHWM of every socket, in messages. Beyond it the
  // front end stops reading (clients see backpressure) and replies to
  // vanished peers are dropped. Default: 1000.
  int send_hwm = 1000;
  int receive_hwm = 1000;
  // The largest request, in bytes: ZMQ_MAXMSGSIZE of the front end (a
  // larger message drops the connection) and limits.max_message_bytes.
  // Default: 64 MiB.
  size_t max_message_bytes = size_t{64} << 20;
  // Decoding bounds (max_message_bytes above overrides its own field).
  protocol::DecodeLimits limits;
  // The built-in Service's options (Server::Start): publishing, the
  // retained versions, the compact scan. Default: ServiceOptions' defaults.
  ServiceOptions service;
  // Stop(): how long requests in flight may take to finish, and then how
  // long their replies may take to be sent. Default: 5000 ms and 1000 ms.
  int drain_timeout_ms = 5000;
  int linger_ms = 1000;
  // CurveZMQ encryption and client authentication (see "Security" above).
  // Default: none (plaintext; every client may run every op), which is
  // safe only on a loopback or otherwise trusted bind.
  std::optional<CurveServerOptions> curve;
};

// Per-op counters and latency percentiles (of the handling, from its start
// by the front end or a worker to the reply; a batched query's from the
// start of its batch), kept by the Server.
struct ServerCounters {
  uint64_t requests = 0;     // replied to
  uint64_t errors = 0;       // replied to with an error
  uint64_t in_flight = 0;    // received, not yet replied to
  uint64_t rejected_while_stopping = 0;
  // Queries answered in a batch of two or more (ServerOptions::max_batch).
  uint64_t batched_queries = 0;
  // Queries answered by the front end's own thread in a batch (ServerOptions::front_scan).
  uint64_t front_scanned_queries = 0;
};

// Number of StatusCode values (kOk .. kUnavailable), the size of the
// per-code arrays below.
inline constexpr int kStatusCodeCount = 13;

// A latency histogram as the Server keeps it: counts[i] requests took at
// most UpperBoundSeconds(i) and more than UpperBoundSeconds(i - 1); the
// bounds are 2^((i + 1) / 4) microseconds, and the last bucket also holds
// everything slower.
struct LatencyCounts {
  static constexpr int kBuckets = 100;  // up to 2^25 us = 33.6 s
  static double UpperBoundSeconds(int i);
  std::array<uint64_t, kBuckets> counts{};
  double sum_seconds = 0;  // of every latency recorded
};

// Cumulative figures of one op since Start, for monitoring.
struct OpMetrics {
  uint64_t requests = 0;  // replied to
  // Error replies by code: errors[static_cast<int>(StatusCode)].
  std::array<uint64_t, kStatusCodeCount> errors{};
  // From the start of its handling (front end or worker) to its reply.
  LatencyCounts latency;
};

// What a monitoring endpoint reads from a Server (robocsed's Prometheus
// endpoint, schemas/metrics.md). Every count only grows while the Server
// runs.
struct ServerMetrics {
  std::array<OpMetrics, protocol::kOpCount> ops;  // indexed by protocol::Op
  OpMetrics undecoded;                            // requests whose op could not be read
  uint64_t in_flight = 0;
  uint32_t workers = 0;
};

class Server {
 public:
  // Opens a Service over `store` (not owned, must outlive the Server) and
  // serves it. Fails as Service::Open, or with IOError when the endpoint
  // cannot be bound (in use, bad address), InvalidArgument for unusable
  // options (0 workers, a negative hwm, a malformed CURVE key, CURVE with
  // no client key allowed).
  static Result<std::unique_ptr<Server>> Start(const ServerOptions& options, Store* store);
  // Serves `handler` (not owned, must outlive the Server): for tests and
  // other back ends. service() is then nullptr.
  static Result<std::unique_ptr<Server>> StartWithHandler(const ServerOptions& options, Handler* handler);

  Server(const Server&) = delete;
  Server& operator=(const Server&) = delete;
  // Stop(), if not yet done.
  ~Server();

  // The endpoint actually bound (ZMQ_LAST_ENDPOINT), e.g. tcp://127.0.0.1:41235.
  const std::string& endpoint() const;

  // Stops serving: new requests are answered not_ready, requests in flight
  // finish (up to drain_timeout_ms) and their replies are sent, then the
  // threads are joined and the sockets closed. Idempotent.
  void Stop();

  // The built-in Service (Start), or nullptr (StartWithHandler).
  Service* service() const;
  // Publisher::Publish through the built-in Service's Publisher.
  // REQUIRES: service() != nullptr.
  Result<uint64_t> Publish(std::shared_ptr<const Snapshot> snapshot);

  ServerCounters counters() const;
  ServerMetrics metrics() const;
  // The reply the stats op gives, without a round trip through the socket.
  Result<protocol::StatsReply> Stats();

 private:
  struct Impl;
  explicit Server(std::unique_ptr<Impl> impl);
  std::unique_ptr<Impl> impl_;
};

}  // namespace robocse
