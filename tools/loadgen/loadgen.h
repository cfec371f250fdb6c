// The load generator's client code, shared by robocse_load and bench_query.
//
// Clients. RunLoad() opens `clients` ZeroMQ sockets (REQ: one request at a
// time; DEALER: up to `in_flight` requests outstanding, matched to replies
// by `id`) on a few driver threads, each polling its share of the sockets.
// The load is closed-loop: a client sends its next request as soon as a
// reply comes back. Requests are drawn from a RequestPool, prebuilt before
// the clock starts, so the measurement is the server's and the transport's
// work and not request building; each request carries a fresh id.
//
// Measurement. Latency is the time from just before a request is handed to
// ZeroMQ to the moment its reply has been received and parsed, on
// std::chrono::steady_clock. A warm-up phase (LoadOptions::warmup_seconds)
// runs the same load first and is not counted. Every reply is read: `ok`,
// `id`, and on failure `error.code`, which is counted per code; a request
// without a reply within the timeout counts as the code "timeout" (the
// socket is then reconnected, the Lazy Pirate way), a reply that is not a
// protocol v1 map as "malformed_reply", a reply whose id matches no request
// in flight as "unmatched_reply". Latency percentiles are over the
// successful replies; errors are never folded into them nor left out of
// the report.
//
// The floor. EchoServer is a bare ROUTER socket on its own ZeroMQ context
// and thread that answers every request at once with a fixed frame the size
// of a typical query reply (TypicalQueryReply), only copying the request's
// id into it. Driven by the same client code, it gives the round trip this
// machine allows with no work done: the floor robocsed is measured against.
//
// Thread-safety: RunLoad may be called from any thread; one EchoServer may
// be shared by any number of clients. The structs are values.
#pragma once

#include <cstddef>
#include <cstdint>
#include <functional>
#include <map>
#include <memory>
#include <string>
#include <string_view>
#include <vector>

#include <nlohmann/json.hpp>

#include "robocse/client.h"
#include "robocse/protocol.h"
#include "robocse/status.h"

namespace robocse::loadgen {

enum class SocketKind { kReq, kDealer };

// "req" or "dealer".
std::string_view SocketKindName(SocketKind kind);

// One op of a load mix and its relative weight (>= 0).
struct OpWeight {
  protocol::Op op = protocol::Op::kQuery;
  double weight = 0;
};

// Parses "query=8,score=1,stats=1,observe=0": ops by their protocol names
// (ping, observe, query, score, snapshots, stats; export and restore are
// not load ops), each with a finite weight >= 0, at least one positive, no
// op twice. InvalidArgument saying what is wrong otherwise.
Result<std::vector<OpWeight>> ParseMix(std::string_view text);

// "query=8,score=1": the inverse of ParseMix.
std::string MixToString(const std::vector<OpWeight>& mix);

// The names requests are built from.
struct Names {
  std::vector<std::string> entities;
  std::vector<std::string> relations;
  // Known triples. When not empty, queries and scores are built from them
  // (a query completes one slot of a known triple); otherwise from random
  // combinations of `entities` and `relations`.
  std::vector<protocol::NamedTriple> triples;
};

// The vocabularies of the daemon's latest snapshot, read from one `export`
// request (the whole snapshot file travels once, before any load). Fails
// as Client::Export does (Unavailable without a reply, NotReady before the
// first model), or Corruption when the file does not decode.
Result<Names> FetchNames(const ClientOptions& options);

// The triples of a tab-separated file of lines "h r t [env]" (the format
// of `robocse observe --tsv` and the training files), with their entity
// and relation names. IOError when the file cannot be read,
// InvalidArgument for a malformed line or an empty file.
Result<Names> ReadNamesFile(const std::string& path);

// `entities` names "entity-000000", "entity-000001", ... and `relations`
// names "relation-000", ...: what bench_query's models are built with.
Names SyntheticNames(size_t entities, size_t relations);

struct RequestOptions {
  // k of every query. Default: 10 (the protocol's default).
  uint32_t k = 10;
  // The slot a query leaves out. Default: the tail, (h, r, ?).
  protocol::Slot missing = protocol::Slot::kTail;
  // Triples per score request and per observe batch. Default: 1.
  size_t score_batch = 1;
  size_t observe_batch = 1;
  // The env of observe batches. Default: "loadgen".
  std::string observe_env = "loadgen";
  // Distinct requests prebuilt per op, cycled through. Default: 4096.
  size_t pool_size = 4096;
  // Seeds the choice of names. Default: 1.
  uint64_t seed = 1;
};

// Requests ready to send. Each is encoded once, with a 4-byte id (a msgpack
// uint32) at `id_offset` that the sender overwrites.
struct EncodedRequest {
  std::string bytes;
  size_t id_offset = 0;
};

struct RequestPool {
  // The mix the pool was built for, as MixToString writes it (ops with a
  // positive weight only).
  std::string mix;
  // The ops with a positive weight, in mix order.
  std::vector<protocol::Op> ops;
  // Cumulative normalised weights, one per op; the last is 1.
  std::vector<double> cumulative;
  // requests[i]: the prebuilt requests of ops[i].
  std::vector<std::vector<EncodedRequest>> requests;
};

// Builds `options.pool_size` requests per op of `mix` with a positive
// weight. InvalidArgument when an op needs names `names` lacks (query and
// score need an entity and a relation, or triples) or an option is out of
// range (k == 0, an empty batch, pool_size == 0).
Result<RequestPool> BuildRequestPool(const Names& names, const std::vector<OpWeight>& mix,
                                     const RequestOptions& options);

struct LoadOptions {
  // The endpoint every client connects to. Default: robocsed's default bind.
  std::string endpoint = "tcp://127.0.0.1:5555";
  // Concurrent clients, each its own socket (and TCP connection).
  // Default: 1.
  uint32_t clients = 1;
  // REQ (strict request-reply) or DEALER (pipelined). Default: REQ.
  SocketKind socket = SocketKind::kReq;
  // Requests outstanding per DEALER client; must be 1 with REQ. Default: 1.
  uint32_t in_flight = 1;
  // Requests sent in the measured phase, over all clients; 0 for no count
  // bound. Default: 0.
  uint64_t requests = 0;
  // Length of the measured phase; 0 for no time bound. The phase ends at
  // whichever bound is reached first (at least one must be set), then the
  // replies still outstanding are awaited. Default: 10.
  double seconds = 10;
  // Seconds of the same load before the measured phase, not counted.
  // Default: 0.
  double warmup_seconds = 0;
  // A request without a reply after this long counts as "timeout" and its
  // socket is reconnected. Default: 5000.
  int timeout_ms = 5000;
  // Driver threads (clients are dealt to them round robin); at most
  // `clients`. One thread polling many sockets costs the machine less than
  // a thread per client, which matters when the load generator shares the
  // CPU with the server. Default: 1.
  uint32_t threads = 1;
  // ZMQ_SNDHWM / ZMQ_RCVHWM of the client sockets. Default: 1000.
  int hwm = 1000;
  // Called on the calling thread when the measured phase starts and once
  // its last reply is in (e.g. to read the server's CPU time around it).
  // Default: none.
  std::function<void()> measure_started;
  std::function<void()> measure_ended;
};

// Latency over a set of replies, in microseconds; all 0 when count == 0.
struct LatencySummary {
  uint64_t count = 0;
  double mean_us = 0, p50_us = 0, p90_us = 0, p99_us = 0, max_us = 0;
};

struct OpReport {
  std::string op;                                // "query", ..., or "all"
  uint64_t requests = 0;                         // measured requests that ended (ok + errors)
  uint64_t ok = 0;
  uint64_t errors = 0;
  std::map<std::string, uint64_t> error_codes;   // per wire code, "timeout", "malformed_reply", ...
  double throughput_rps = 0;                     // ok replies per second of the measured phase
  double reply_bytes_mean = 0;                   // mean size of the replies received
  LatencySummary latency;                        // over the ok replies
};

struct LoadReport {
  std::string endpoint;
  SocketKind socket = SocketKind::kReq;
  uint32_t clients = 0;
  uint32_t in_flight = 0;
  uint32_t threads = 0;
  std::string mix;                               // RequestPool::mix
  double elapsed_s = 0;                          // measured phase, up to its last reply
  double process_cpu_s = 0;                      // CPU time of this process in the measured phase
  OpReport overall;                              // op "all"
  std::vector<OpReport> ops;                     // one per op of the pool, in mix order
};

// Runs the load described by `options` with requests drawn from `pool`
// (by weight, then round robin within an op). Returns the report; error
// replies and timeouts are in it, never a failure of RunLoad. Fails with
// InvalidArgument for unusable options (0 clients, no bound, in_flight != 1
// with REQ, an empty pool) and Unavailable when a socket cannot be set up
// (a malformed endpoint).
Result<LoadReport> RunLoad(const LoadOptions& options, const RequestPool& pool);

// The report as one JSON object: endpoint, socket, clients, in_flight,
// threads, mix, elapsed_s, client_cpu_s (process_cpu_s), and the fields of `overall` (requests, ok,
// errors, error_codes, throughput_rps, reply_bytes_mean, latency_us:
// {count, mean, p50, p90, p99, max}) at the top level, with per-op objects
// of the same fields under "ops".
nlohmann::json ReportToJson(const LoadReport& report);

// A few lines of text: a header, one row per op and "all", the error codes.
std::string ReportToText(const LoadReport& report);

// The reply robocsed sends to a query of `k` completions over `names`
// (EncodeQueryReply with the names of the first k entities and a uint32
// id): the frame EchoServer answers with.
std::string TypicalQueryReply(const Names& names, uint32_t k);

struct EchoOptions {
  // Where the ROUTER socket binds; "tcp://127.0.0.1:*" picks a free port.
  // Default: a free loopback port.
  std::string bind = "tcp://127.0.0.1:*";
  // The frame every request is answered with; a uint32 `id` in it (as
  // TypicalQueryReply writes) is overwritten with the request's.
  // REQUIRES: not empty.
  std::string reply;
  // ZMQ_SNDHWM / ZMQ_RCVHWM. Default: 1000, as robocsed's.
  int hwm = 1000;
};

// A bare ROUTER echo server on its own context and thread.
class EchoServer {
 public:
  // Binds and starts answering. IOError when the endpoint cannot be bound.
  static Result<std::unique_ptr<EchoServer>> Start(const EchoOptions& options);
  // Stops the thread and closes the socket.
  ~EchoServer();
  EchoServer(const EchoServer&) = delete;
  EchoServer& operator=(const EchoServer&) = delete;

  // The endpoint actually bound, e.g. tcp://127.0.0.1:40123.
  const std::string& endpoint() const;
  // Requests answered so far.
  uint64_t answered() const;

 private:
  struct Impl;
  explicit EchoServer(std::unique_ptr<Impl> impl);
  std::unique_ptr<Impl> impl_;
};

}  // namespace robocse::loadgen
