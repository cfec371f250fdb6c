#include "robocse/server.h"

#include <pthread.h>
#include <spdlog/spdlog.h>
#include <sys/stat.h>

#include <algorithm>
#include <array>
#include <atomic>
#include <chrono>
#include <cmath>
#include <cstring>
#include <deque>
#include <fstream>
#include <set>
#include <span>
#include <thread>
#include <vector>
#include <msgpack.hpp>
#include <zmq.hpp>
#include <zmq_addon.hpp>

#include "robocse/thread_priority.h"

namespace robocse {
namespace {

using Clock = std::chrono::steady_clock;
using protocol::Op;

// Log-scale latency buckets: bucket i holds latencies in
// [2^(i/4), 2^((i+1)/4)) microseconds, so percentiles are within 19%.
class LatencyHistogram {
 public:
  static constexpr int kBuckets = LatencyCounts::kBuckets;

  void Record(double us) {
    int i = us <= 1 ? 0 : static_cast<int>(std::floor(4 * std::log2(us)));
    if (i >= kBuckets) i = kBuckets - 1;
    buckets_[i].fetch_add(1, std::memory_order_relaxed);
    sum_ns_.fetch_add(static_cast<uint64_t>(us * 1000.0), std::memory_order_relaxed);
  }

  void Read(LatencyCounts* out) const {
    for (int i = 0; i < kBuckets; ++i) out->counts[i] = buckets_[i].load(std::memory_order_relaxed);
    out->sum_seconds = static_cast<double>(sum_ns_.load(std::memory_order_relaxed)) / 1e9;
  }

  // The upper bound of the bucket holding the p-quantile, in milliseconds;
  // 0 with no samples.
  double PercentileMs(double p) const {
    std::array<uint64_t, kBuckets> counts;
    uint64_t total = 0;
    for (int i = 0; i < kBuckets; ++i) total += counts[i] = buckets_[i].load(std::memory_order_relaxed);
    if (total == 0) return 0;
    const uint64_t rank = static_cast<uint64_t>(std::ceil(p * static_cast<double>(total)));
    uint64_t seen = 0;
    for (int i = 0; i < kBuckets; ++i) {
      seen += counts[i];
      if (seen >= rank && counts[i] > 0) return LatencyCounts::UpperBoundSeconds(i) * 1000.0;
    }
    return LatencyCounts::UpperBoundSeconds(kBuckets - 1) * 1000.0;
  }

 private:
  std::array<std::atomic<uint64_t>, kBuckets> buckets_{};
  std::atomic<uint64_t> sum_ns_{0};
};

using CodeCounters = std::array<std::atomic<uint64_t>, kStatusCodeCount>;
static_assert(static_cast<int>(StatusCode::kUnavailable) + 1 == kStatusCodeCount);

struct OpCounters {
  std::atomic<uint64_t> requests{0};
  std::atomic<uint64_t> errors{0};
  LatencyHistogram latency;
  CodeCounters errors_by_code{};
};

// The error code of an error reply as protocol::EncodeError wrote it
// ({ok, id?, error: {code, message}}). The workers read it back for the
// per-code counters because error replies are encoded at many exits;
// kInternal when the reply holds no known code (which would be a bug).
StatusCode ErrorCodeOf(const std::string& reply) {
  auto str = [](const msgpack::object& o) { return std::string_view(o.via.str.ptr, o.via.str.size); };
  try {
    msgpack::object_handle oh = msgpack::unpack(reply.data(), reply.size());
    const msgpack::object& o = oh.get();
    if (o.type != msgpack::type::MAP) return StatusCode::kInternal;
    for (const auto& kv : o.via.map) {
      if (kv.key.type != msgpack::type::STR || str(kv.key) != "error") continue;
      if (kv.val.type != msgpack::type::MAP) break;
      for (const auto& e : kv.val.via.map) {
        if (e.key.type == msgpack::type::STR && str(e.key) == "code" &&
            e.val.type == msgpack::type::STR) {
          return Status::FromWireCode(str(e.val)).value_or(StatusCode::kInternal);
        }
      }
    }
  } catch (const std::exception&) {
  }
  return StatusCode::kInternal;
}

template <typename R>
std::string Reply(const std::string& id, Result<R> r, std::string (*encode)(std::string_view, const R&),
                  bool* failed) {
  if (!r.ok()) {
    *failed = true;
    return protocol::EncodeError(id, r.status());
  }
  *failed = false;
  return encode(id, *r);
}

std::string Dispatch(Handler& h, const protocol::Request& req, bool* failed) {
  using namespace protocol;
  switch (req.op()) {
    case Op::kPing: return Reply(req.id, h.Ping(std::get<PingRequest>(req.body)), EncodePingReply, failed);
    case Op::kObserve:
      return Reply(req.id, h.Observe(std::get<ObserveRequest>(req.body)), EncodeObserveReply, failed);
    case Op::kQuery: return Reply(req.id, h.Query(std::get<QueryRequest>(req.body)), EncodeQueryReply, failed);
    case Op::kScore: return Reply(req.id, h.Score(std::get<ScoreRequest>(req.body)), EncodeScoreReply, failed);
    case Op::kSnapshots:
      return Reply(req.id, h.Snapshots(std::get<SnapshotsRequest>(req.body)), EncodeSnapshotsReply, failed);
    case Op::kExport:
      return Reply(req.id, h.Export(std::get<ExportRequest>(req.body)), EncodeExportReply, failed);
    case Op::kRestore:
      return Reply(req.id, h.Restore(std::get<RestoreRequest>(req.body)), EncodeRestoreReply, failed);
    case Op::kStats: return Reply(req.id, h.Stats(std::get<StatsRequest>(req.body)), EncodeStatsReply, failed);
  }
  *failed = true;
  return EncodeError(req.id, Status::Internal("op without a handler"));
}

}  // namespace

double LatencyCounts::UpperBoundSeconds(int i) { return std::exp2((i + 1) / 4.0) / 1e6; }

bool IsAdminOp(protocol::Op op) { return op == protocol::Op::kRestore; }

namespace {

// The error a handler's exception becomes; call from a catch block.
Status ExceptionStatus(protocol::Op op) {
  try {
    throw;
  } catch (const std::bad_alloc&) {
    return Status::TooLarge("the request needs more memory than is available");
  } catch (const std::exception& e) {
    spdlog::error("{} request failed with an exception: {}", protocol::OpName(op), e.what());
    return Status::Internal(std::string("unexpected exception: ") + e.what());
  }
}

// The reply to a decoded request: the admin check, then the handler, its
// exceptions turned into error replies.
std::string HandleDecoded(Handler& handler, const protocol::Request& req, bool* failed, const Caller& caller) {
  if (IsAdminOp(req.op()) && !caller.admin) {
    spdlog::warn("refused {} from key {}: not an admin key", protocol::OpName(req.op()), caller.key);
    *failed = true;
    return protocol::EncodeError(req.id, Status::Unauthorized(std::string(protocol::OpName(req.op())) +
                                                                 " needs an admin key; this client's key " +
                                                                 caller.key + " is not in the admin allowlist"));
  }
  try {
    return Dispatch(handler, req, failed);
  } catch (const std::exception&) {
    *failed = true;
    return protocol::EncodeError(req.id, ExceptionStatus(req.op()));
  }
}

}  // namespace

std::string HandleRequest(Handler& handler, const char* data, size_t size, const protocol::DecodeLimits& limits,
                          std::optional<protocol::Op>* op, bool* failed, const Caller& caller) {
  protocol::Request req;
  Status s = protocol::DecodeRequest(data, size, limits, &req, op);
  if (!s.ok()) {
    *failed = true;
    return protocol::EncodeError(req.id, s);
  }
  return HandleDecoded(handler, req, failed, caller);
}

// ---- Server ------------------------------------------------------------------

namespace {

// One request on its way through the server: the client's frames as the
// front end received them, its caller, and (decoded by the front end when
// small) the request; then its reply.
struct Item {
  std::vector<zmq::message_t> frames;  // [peer routing id, client frames...]
  // EnvelopeEnd(frames): where the envelope ends and the request frame's
  // index (frames.size() when there is no single request frame).
  size_t env_end = 0, payload = 0;
  Caller caller;
  // Set by the front end for requests of at most front_decode_bytes: the
  // decode status, the request and its op.
  bool decoded = false;
  Status decode_status;
  protocol::Request request;
  std::optional<Op> op;
  // Handler::Work of the decoded request (nullopt: unknown).
  std::optional<uint64_t> work;
  // The reply, once handled.
  std::string reply;
  bool failed = true;
};

// What the front end hands a worker (by pointer over the inproc socket) and
// the worker hands back with the replies filled in.
struct Batch {
  std::vector<Item> items;
  bool queries = false;  // a batch of queries (counted against query_threads)
};

// The Batch a one-pointer message carries, or nullptr when the message is
// not one (a worker's "R").
Batch* BatchOf(const zmq::message_t& m) {
  if (m.size() != sizeof(Batch*)) return nullptr;
  Batch* batch = nullptr;
  std::memcpy(&batch, m.data(), sizeof(batch));
  return batch;
}

}  // namespace

struct Server::Impl : public Handler {
  // Constant after construction.
  ServerOptions options;
  protocol::DecodeLimits limits;
  std::unique_ptr<Service> own_service;
  Handler* handler = nullptr;
  std::string endpoint;
  const std::string backend_endpoint = "inproc://robocse-workers";
  // With CURVE: the admitted client keys and the admin keys, in Z85.
  std::set<std::string> allowed_keys;
  std::set<std::string> admin_keys;
  const Clock::time_point started = Clock::now();

  zmq::context_t ctx;
  // Owned by the front thread while it runs, then closed by Stop().
  zmq::socket_t frontend;
  zmq::socket_t backend;
  // With CURVE: the ZAP handler's socket, owned by the zap thread.
  zmq::socket_t zap;
  std::thread zap_thread;
  std::atomic<bool> zap_stop{false};
  std::thread front;
  std::vector<std::thread> workers;

  std::mutex stop_mu;
  bool stopped = false;  // guarded by stop_mu
  std::atomic<bool> stopping{false};
  std::atomic<bool> workers_stop{false};
  std::atomic<int64_t> drain_deadline_ns{0};
  std::atomic<uint64_t> in_flight{0};
  std::atomic<uint64_t> rejected{0};
  std::atomic<uint64_t> batched_queries{0};
  std::atomic<uint64_t> front_scanned_queries{0};
  std::array<OpCounters, protocol::kOpCount> ops;
  std::atomic<uint64_t> undecoded_requests{0};
  std::atomic<uint64_t> undecoded_errors{0};
  CodeCounters undecoded_errors_by_code{};
  LatencyHistogram undecoded_latency;

  void FrontLoop();
  void ZapLoop();
  void WorkerLoop(uint32_t index);
  void Reject(std::vector<zmq::message_t>& frames);
  // Handles items (queries among them answered together by QueryBatch),
  // filling in each reply and the per-op counters.
  void Handle(std::span<Item> items);
  // Sends an item's reply to its client on the front end.
  void SendReply(Item& item);

  // Handler: forwards to `handler`, adding the server's own figures to stats.
  Result<protocol::PingReply> Ping(const protocol::PingRequest& r) override { return handler->Ping(r); }
  Result<protocol::ObserveReply> Observe(const protocol::ObserveRequest& r) override { return handler->Observe(r); }
  Result<protocol::QueryReply> Query(const protocol::QueryRequest& r) override { return handler->Query(r); }
  std::vector<Result<protocol::QueryReply>> QueryBatch(std::span<const protocol::QueryRequest* const> r) override {
    return handler->QueryBatch(r);
  }
  std::optional<uint64_t> Work(const protocol::Request& r) const override { return handler->Work(r); }
  Result<protocol::ScoreReply> Score(const protocol::ScoreRequest& r) override { return handler->Score(r); }
  Result<protocol::SnapshotsReply> Snapshots(const protocol::SnapshotsRequest& r) override {
    return handler->Snapshots(r);
  }
  Result<protocol::ExportReply> Export(const protocol::ExportRequest& r) override { return handler->Export(r); }
  Result<protocol::RestoreReply> Restore(const protocol::RestoreRequest& r) override { return handler->Restore(r); }
  Result<protocol::StatsReply> Stats(const protocol::StatsRequest& r) override {
    ROBOCSE_ASSIGN_OR_RETURN(protocol::StatsReply s, handler->Stats(r));
    s.in_flight = in_flight.load();
    s.workers = options.workers;
    s.uptime_s = std::chrono::duration<double>(Clock::now() - started).count();
    s.ops.clear();
    for (int i = 0; i < protocol::kOpCount; ++i) {
      protocol::OpStats o;
      o.op = static_cast<Op>(i);
      o.requests = ops[i].requests.load();
      o.errors = ops[i].errors.load();
      o.p50_ms = ops[i].latency.PercentileMs(0.50);
      o.p90_ms = ops[i].latency.PercentileMs(0.90);
      o.p99_ms = ops[i].latency.PercentileMs(0.99);
      s.ops.push_back(o);
    }
    s.undecodable_requests = undecoded_requests.load();
    return s;
  }
};

namespace {

void SetCommon(zmq::socket_t& s, const ServerOptions& o) {
  s.set(zmq::sockopt::sndhwm, o.send_hwm);
  s.set(zmq::sockopt::rcvhwm, o.receive_hwm);
  s.set(zmq::sockopt::linger, 0);
}

// The reply envelope of a message as a worker receives it, [peer, client
// frames...] (schemas/protocol.md, "Framing"): the peer's routing id, then
// any routing ids ZeroMQ generated for brokers in between (ROUTER-DEALER
// proxies: 1..255 bytes starting with a zero byte, which no msgpack map
// does), then an empty delimiter, when such a delimiter is followed by at
// least one frame (REQ clients and DEALER clients that imitate them);
// otherwise just the peer's routing id (a bare DEALER client). *payload is
// set to the index of the request frame when exactly one frame follows the
// envelope, else to frames.size(). The envelope never holds a frame that
// could be a request, so an error reply to odd framing never sends the
// client's request back to it. REQUIRES: !frames.empty().
size_t EnvelopeEnd(const std::vector<zmq::message_t>& frames, size_t* payload) {
  const size_t n = frames.size();
  size_t i = 1;
  while (i < n && frames[i].size() > 0 && frames[i].size() <= 255 &&
         static_cast<const unsigned char*>(frames[i].data())[0] == 0) {
    ++i;
  }
  if (i + 1 < n && frames[i].size() == 0) {
    *payload = i + 2 == n ? i + 1 : n;
    return i + 1;
  }
  *payload = n == 2 ? 1 : n;
  return 1;
}

}  // namespace

void Server::Impl::Reject(std::vector<zmq::message_t>& frames) {
  // Answered by the front thread itself while stopping: not_ready, with
  // the request's id when it has one.
  size_t payload = 0;
  const size_t env_end = EnvelopeEnd(frames, &payload);
  std::string id;
  if (payload < frames.size()) {
    protocol::Request req;
    (void)protocol::DecodeRequest(static_cast<const char*>(frames[payload].data()), frames[payload].size(),
                                  limits, &req);
    id = req.id;
  }
  std::string reply = protocol::EncodeError(id, Status::NotReady("the daemon is shutting down"));
  std::vector<zmq::message_t> out;
  for (size_t i = 0; i < env_end; ++i) out.emplace_back(frames[i].data(), frames[i].size());
  out.emplace_back(reply.data(), reply.size());
  (void)zmq::send_multipart(frontend, out, zmq::send_flags::dontwait);
  rejected.fetch_add(1);
}

namespace {
// A hint to the CPU that this thread is polling in a loop.
inline void CpuRelax() {
#if defined(__x86_64__) || defined(__i386__)
  __builtin_ia32_pause();
#elif defined(__aarch64__)
  asm volatile("yield");
#endif
}

// Whether another message is ready to be read on `s`.
bool PendingInput(zmq::socket_t& s) { return (s.get(zmq::sockopt::events) & ZMQ_POLLIN) != 0; }
}  // namespace

void Server::Impl::FrontLoop() {
  pthread_setname_np(pthread_self(), "rcse-front");
  if (options.serving_cpu >= 0) {
    if (const int e = PinThreadToCpu(options.serving_cpu); e != 0) {
      spdlog::warn("the front end stays unpinned: pthread_setaffinity_np(CPU {}): {}", options.serving_cpu,
                   std::strerror(e));
    }
  }
  // Identities of idle workers, in the order they became idle. Requests wait in `queries`
  // and `others` while no worker is idle; past max_waiting they stay queued
  // in ZeroMQ instead (the front end stops reading), so a flood is bounded.
  std::deque<std::string> idle;
  std::deque<Item> queries, others;
  const size_t max_waiting = size_t{options.workers} * std::max<uint32_t>(options.max_batch, 1) * 2;
  // At most query_threads workers scan at once: the queries that arrive
  // meanwhile wait and form the next batch (a dynamic batcher with no
  // timeout), instead of spreading over more threads than cores.
  // Automatic: every core scans when each query's scan is long enough to
  // dwarf the front end's per-request work it takes CPU from; otherwise one
  // core is left to the front end and ZeroMQ's I/O thread.
  const size_t cores = std::max<size_t>(1, std::thread::hardware_concurrency());
  auto query_threads = [&](const Item& next) -> size_t {
    if (options.query_threads > 0) return options.query_threads;
    if (next.work && *next.work >= options.parallel_scan_work) return cores;
    return std::max<size_t>(1, cores - 1);
  };
  size_t scanning = 0;
  std::vector<zmq::message_t> frames;
  // The front end answers a batch of queries itself when one thread scans
  // at a time (ServerOptions::front_scan).
  auto front_scans = [&](const Item& next) {
    return options.front_scan && options.serving_cpu < 0 && scanning == 0 && query_threads(next) == 1 &&
           next.work && *next.work < options.parallel_scan_work;
  };
  // The next batch of waiting queries, up to max_batch.
  auto take_queries = [&](std::vector<Item>* batch) {
    const size_t take = std::min<size_t>(queries.size(), std::max<uint32_t>(options.max_batch, 1));
    for (size_t i = 0; i < take; ++i) {
      batch->push_back(std::move(queries.front()));
      queries.pop_front();
    }
  };
  std::vector<Item> front_batch;
  // Hands waiting requests to idle workers: any other op alone, queries
  // together, up to max_batch a batch; then answers the queries the front
  // end scans itself, every batch of them, so that none waits for the next
  // poll.
  auto dispatch = [&] {
    while (!idle.empty() && (!others.empty() || (!queries.empty() && !front_scans(queries.front()) &&
                                                 scanning < query_threads(queries.front())))) {
      auto batch = std::make_unique<Batch>();
      if (!others.empty()) {
        batch->items.push_back(std::move(others.front()));
        others.pop_front();
      } else {
        take_queries(&batch->items);
        batch->queries = true;
        ++scanning;
      }
      // The worker idle the shortest time: its caches and scratch buffers
      // are the warmest.
      Batch* raw = batch.release();
      std::array<zmq::message_t, 2> out;
      out[0] = zmq::message_t(idle.back().data(), idle.back().size());
      out[1] = zmq::message_t(&raw, sizeof(raw));
      idle.pop_back();
      (void)zmq::send_multipart(backend, out);
    }
    while (!queries.empty() && front_scans(queries.front())) {
      front_batch.clear();
      take_queries(&front_batch);
      Handle(front_batch);
      front_scanned_queries.fetch_add(front_batch.size(), std::memory_order_relaxed);
      for (Item& item : front_batch) SendReply(item);
      in_flight.fetch_sub(front_batch.size());
    }
  };
  try {
    while (true) {
      const bool is_stopping = stopping.load();
      if (is_stopping) {
        if (in_flight.load() == 0) break;
        if (Clock::now().time_since_epoch().count() > drain_deadline_ns.load()) {
          spdlog::warn("stopping with {} requests still in flight after the drain timeout", in_flight.load());
          break;
        }
      }
      zmq::pollitem_t items[2] = {{backend.handle(), 0, ZMQ_POLLIN, 0}, {frontend.handle(), 0, ZMQ_POLLIN, 0}};
      const size_t n = (queries.size() + others.size() < max_waiting || is_stopping) ? 2 : 1;
      // With poll_us, the front end polls before it sleeps: a request that
      // arrives meanwhile finds it running, with no thread to wake.
      bool ready = false;
      if (options.poll_us > 0 && !is_stopping) {
        const auto until = Clock::now() + std::chrono::microseconds(options.poll_us);
        do {
          ready = zmq::poll(items, n, std::chrono::milliseconds(0)) > 0;
          if (!ready) CpuRelax();
        } while (!ready && Clock::now() < until);
      }
      if (!ready) zmq::poll(items, n, std::chrono::milliseconds(is_stopping ? 10 : 100));

      if (items[0].revents & ZMQ_POLLIN) {
        // Every message a worker has sent: "R" when it starts, then its
        // batches back with their replies.
        while (true) {
          frames.clear();
          if (!zmq::recv_multipart(backend, std::back_inserter(frames), zmq::recv_flags::dontwait)) break;
          if (frames.size() != 2) continue;
          idle.emplace_back(static_cast<const char*>(frames[0].data()), frames[0].size());
          if (std::unique_ptr<Batch> batch{BatchOf(frames[1])}) {
            if (batch->queries) --scanning;
            for (Item& item : batch->items) SendReply(item);
            in_flight.fetch_sub(batch->items.size());
          }
        }
      }
      if (n == 2 && (items[1].revents & ZMQ_POLLIN)) {
        // What has arrived, a bounded number at a time so that replies keep
        // flowing under a flood.
        for (int taken = 0; taken < 256 && queries.size() + others.size() < max_waiting; ++taken) {
          frames.clear();
          if (!zmq::recv_multipart(frontend, std::back_inserter(frames), zmq::recv_flags::dontwait)) break;
          if (frames.empty()) continue;
          if (is_stopping) {
            Reject(frames);
            continue;
          }
          Item item;
          // The caller's key is the ZAP User-Id of the connection (empty
          // without CURVE).
          if (options.curve) {
            try {
              item.caller.key = frames.back().gets("User-Id");
            } catch (const zmq::error_t&) {
              item.caller.key.clear();
            }
          }
          item.caller.admin = !options.curve || admin_keys.count(item.caller.key) > 0;
          item.frames = std::move(frames);
          frames.clear();
          item.env_end = EnvelopeEnd(item.frames, &item.payload);
          const size_t payload = item.payload;
          if (payload < item.frames.size() && item.frames[payload].size() <= options.front_decode_bytes) {
            item.decoded = true;
            item.decode_status = protocol::DecodeRequest(static_cast<const char*>(item.frames[payload].data()),
                                                         item.frames[payload].size(), limits, &item.request,
                                                         &item.op);
            // Undecodable requests and those of little work are answered
            // here (ServerOptions::inline_work, idle_inline_work).
            item.work = item.decode_status.ok() ? handler->Work(item.request) : std::optional<uint64_t>(0);
            const std::optional<uint64_t>& work = item.work;
            const bool alone = queries.empty() && others.empty() && idle.size() == options.workers &&
                               !PendingInput(frontend);
            if (work && (*work <= options.inline_work || (alone && *work <= options.idle_inline_work))) {
              Handle(std::span<Item>(&item, 1));
              SendReply(item);
              continue;
            }
          }
          in_flight.fetch_add(1);
          if (item.decoded && item.request.op() == Op::kQuery) {
            queries.push_back(std::move(item));
          } else {
            others.push_back(std::move(item));
          }
        }
      }
      dispatch();
    }
  } catch (const zmq::error_t& e) {
    spdlog::error("server front loop stopped: {}", e.what());
  }
}

void Server::Impl::SendReply(Item& item) {
  std::vector<zmq::message_t> out;
  out.reserve(item.env_end + 1);
  for (size_t i = 0; i < item.env_end; ++i) out.push_back(std::move(item.frames[i]));
  out.emplace_back(item.reply.data(), item.reply.size());
  (void)zmq::send_multipart(frontend, out, zmq::send_flags::dontwait);
}

void Server::Impl::Handle(std::span<Item> items) {
  auto record = [this](Item& item, Clock::time_point t0) {
    const double us = std::chrono::duration<double, std::micro>(Clock::now() - t0).count();
    if (item.op) {
      auto& c = ops[static_cast<int>(*item.op)];
      c.requests.fetch_add(1, std::memory_order_relaxed);
      if (item.failed) c.errors.fetch_add(1, std::memory_order_relaxed);
      c.latency.Record(us);
    } else {
      undecoded_requests.fetch_add(1, std::memory_order_relaxed);
      undecoded_errors.fetch_add(1, std::memory_order_relaxed);
      undecoded_latency.Record(us);
    }
    // For metrics(): errors by code.
    if (item.failed) {
      CodeCounters& codes = item.op ? ops[static_cast<int>(*item.op)].errors_by_code : undecoded_errors_by_code;
      codes[static_cast<int>(ErrorCodeOf(item.reply))].fetch_add(1, std::memory_order_relaxed);
    }
  };
  std::vector<size_t> batched;
  for (size_t i = 0; i < items.size(); ++i) {
    Item& item = items[i];
    const auto t0 = Clock::now();
    const size_t payload = item.payload;
    if (payload >= item.frames.size()) {
      item.op.reset();
      item.failed = true;
      item.reply = protocol::EncodeError(
          {}, Status::InvalidArgument("a request is exactly one frame holding one msgpack map, after an "
                                      "optional empty delimiter frame; got " +
                                      std::to_string(item.frames.size() - item.env_end) + " frames"));
    } else if (!item.decoded) {
      item.reply = HandleRequest(*this, static_cast<const char*>(item.frames[payload].data()),
                                 item.frames[payload].size(), limits, &item.op, &item.failed, item.caller);
    } else if (!item.decode_status.ok()) {
      item.failed = true;
      item.reply = protocol::EncodeError(item.request.id, item.decode_status);
    } else if (item.request.op() == Op::kQuery) {
      batched.push_back(i);
      continue;
    } else {
      item.reply = HandleDecoded(*this, item.request, &item.failed, item.caller);
    }
    record(item, t0);
  }
  if (batched.empty()) return;
  if (batched.size() > 1) batched_queries.fetch_add(batched.size(), std::memory_order_relaxed);
  const auto t0 = Clock::now();
  std::vector<const protocol::QueryRequest*> requests;
  requests.reserve(batched.size());
  for (size_t i : batched) requests.push_back(&std::get<protocol::QueryRequest>(items[i].request.body));
  std::vector<Result<protocol::QueryReply>> results;
  Status thrown;
  try {
    results = QueryBatch(requests);
  } catch (const std::exception&) {
    thrown = ExceptionStatus(Op::kQuery);
  }
  for (size_t j = 0; j < batched.size(); ++j) {
    Item& item = items[batched[j]];
    if (!thrown.ok() || j >= results.size()) {
      item.failed = true;
      item.reply = protocol::EncodeError(item.request.id, thrown.ok() ? Status::Internal("no reply") : thrown);
    } else if (!results[j].ok()) {
      item.failed = true;
      item.reply = protocol::EncodeError(item.request.id, results[j].status());
    } else {
      item.failed = false;
      item.reply = protocol::EncodeQueryReply(item.request.id, *results[j]);
    }
    record(item, t0);
  }
}

void Server::Impl::ZapLoop() {
  // ZAP 1.0 (RFC 27): a request is [version, request id, domain, address,
  // routing id, mechanism, credentials...], the reply [version, request id,
  // status code, status text, user id, metadata].
  std::vector<zmq::message_t> frames;
  try {
    while (!zap_stop.load()) {
      zmq::pollitem_t item{zap.handle(), 0, ZMQ_POLLIN, 0};
      zmq::poll(&item, 1, std::chrono::milliseconds(100));
      if (!(item.revents & ZMQ_POLLIN)) continue;
      frames.clear();
      if (!zmq::recv_multipart(zap, std::back_inserter(frames))) continue;
      std::string version = frames.size() > 0 ? frames[0].to_string() : "";
      std::string request_id = frames.size() > 1 ? frames[1].to_string() : "";
      std::string address = frames.size() > 3 ? frames[3].to_string() : "";
      std::string mechanism = frames.size() > 5 ? frames[5].to_string() : "";
      std::string code = "400", text, user;
      if (version != "1.0" || frames.size() < 6) {
        text = "malformed ZAP request";
      } else if (mechanism != "CURVE" || frames.size() != 7 || frames[6].size() != 32) {
        text = "only CURVE clients are admitted";
      } else {
        char z85[41];
        zmq_z85_encode(z85, static_cast<const uint8_t*>(frames[6].data()), 32);
        const std::string key = z85;
        if (allowed_keys.count(key) || admin_keys.count(key)) {
          code = "200";
          text = "OK";
          user = key;
        } else {
          text = "unknown client key";
          spdlog::warn("denied a CURVE client from {} with a key not in the allowlist: {}", address, key);
        }
      }
      std::array<zmq::message_t, 6> reply;
      reply[0] = zmq::message_t(std::string("1.0"));
      reply[1] = zmq::message_t(request_id);
      reply[2] = zmq::message_t(code);
      reply[3] = zmq::message_t(text);
      reply[4] = zmq::message_t(user);
      reply[5] = zmq::message_t();
      (void)zmq::send_multipart(zap, reply);
    }
  } catch (const zmq::error_t& e) {
    if (e.num() != ETERM) spdlog::error("server ZAP handler stopped: {}", e.what());
  }
  zap.close();
}

void Server::Impl::WorkerLoop(uint32_t index) {
  pthread_setname_np(pthread_self(), ("rcse-worker-" + std::to_string(index)).substr(0, 15).c_str());
  try {
    zmq::socket_t sock(ctx, zmq::socket_type::dealer);
    SetCommon(sock, options);
    sock.connect(backend_endpoint);
    sock.send(zmq::str_buffer("R"), zmq::send_flags::none);
    zmq::message_t msg;
    while (!workers_stop.load()) {
      zmq::pollitem_t item{sock.handle(), 0, ZMQ_POLLIN, 0};
      zmq::poll(&item, 1, std::chrono::milliseconds(100));
      if (!(item.revents & ZMQ_POLLIN)) continue;
      if (!sock.recv(msg, zmq::recv_flags::dontwait)) continue;
      Batch* batch = BatchOf(msg);
      if (batch == nullptr) continue;
      Handle(batch->items);
      (void)sock.send(zmq::message_t(&batch, sizeof(batch)), zmq::send_flags::none);
    }
    // Batches handed over after the front end stopped waiting for them.
    while (sock.recv(msg, zmq::recv_flags::dontwait)) delete BatchOf(msg);
  } catch (const zmq::error_t& e) {
    if (e.num() != ETERM) spdlog::error("server worker {} stopped: {}", index, e.what());
  }
}

Server::Server(std::unique_ptr<Impl> impl) : impl_(std::move(impl)) {}

Server::~Server() { Stop(); }

const std::string& Server::endpoint() const { return impl_->endpoint; }

Service* Server::service() const { return impl_->own_service.get(); }

Result<uint64_t> Server::Publish(std::shared_ptr<const Snapshot> snapshot) {
  assert(impl_->own_service != nullptr);
  return impl_->own_service->publisher()->Publish(std::move(snapshot));
}

ServerCounters Server::counters() const {
  ServerCounters c;
  for (const auto& o : impl_->ops) {
    c.requests += o.requests.load();
    c.errors += o.errors.load();
  }
  c.requests += impl_->undecoded_requests.load();
  c.errors += impl_->undecoded_errors.load();
  c.in_flight = impl_->in_flight.load();
  c.rejected_while_stopping = impl_->rejected.load();
  c.batched_queries = impl_->batched_queries.load();
  c.front_scanned_queries = impl_->front_scanned_queries.load();
  return c;
}

ServerMetrics Server::metrics() const {
  ServerMetrics m;
  auto read_codes = [](const CodeCounters& from, std::array<uint64_t, kStatusCodeCount>* to) {
    for (int i = 0; i < kStatusCodeCount; ++i) (*to)[i] = from[i].load(std::memory_order_relaxed);
  };
  for (int i = 0; i < protocol::kOpCount; ++i) {
    const OpCounters& o = impl_->ops[i];
    m.ops[i].requests = o.requests.load();
    read_codes(o.errors_by_code, &m.ops[i].errors);
    o.latency.Read(&m.ops[i].latency);
  }
  m.undecoded.requests = impl_->undecoded_requests.load();
  read_codes(impl_->undecoded_errors_by_code, &m.undecoded.errors);
  impl_->undecoded_latency.Read(&m.undecoded.latency);
  m.in_flight = impl_->in_flight.load();
  m.workers = impl_->options.workers;
  return m;
}

Result<protocol::StatsReply> Server::Stats() { return impl_->Stats(protocol::StatsRequest{}); }

void Server::Stop() {
  std::lock_guard<std::mutex> lock(impl_->stop_mu);
  if (impl_->stopped) return;
  impl_->stopped = true;
  const auto deadline = Clock::now() + std::chrono::milliseconds(impl_->options.drain_timeout_ms);
  impl_->drain_deadline_ns.store(deadline.time_since_epoch().count());
  impl_->stopping.store(true);
  if (impl_->front.joinable()) impl_->front.join();
  impl_->workers_stop.store(true);
  for (auto& w : impl_->workers) {
    if (w.joinable()) w.join();
  }
  // Batches the workers handed back after the front end stopped.
  std::vector<zmq::message_t> frames;
  while (zmq::recv_multipart(impl_->backend, std::back_inserter(frames), zmq::recv_flags::dontwait)) {
    if (frames.size() == 2) delete BatchOf(frames[1]);
    frames.clear();
  }
  impl_->frontend.set(zmq::sockopt::linger, impl_->options.linger_ms);
  impl_->frontend.close();
  impl_->backend.close();
  impl_->zap_stop.store(true);
  if (impl_->zap_thread.joinable()) impl_->zap_thread.join();
  impl_->ctx.close();
}

Result<std::unique_ptr<Server>> Server::Start(const ServerOptions& options, Store* store) {
  ROBOCSE_ASSIGN_OR_RETURN(std::unique_ptr<Service> service, Service::Open(store, options.service));
  Handler* h = service.get();
  auto server = StartWithHandler(options, h);
  if (!server.ok()) return server.status();
  (*server)->impl_->own_service = std::move(service);
  return server;
}

Result<std::unique_ptr<Server>> Server::StartWithHandler(const ServerOptions& options, Handler* handler) {
  if (options.workers == 0 || options.workers > 256) {
    return Status::InvalidArgument("workers must be between 1 and 256, got " + std::to_string(options.workers));
  }
  if (options.send_hwm < 0 || options.receive_hwm < 0) {
    return Status::InvalidArgument("high-water marks must not be negative");
  }
  if (options.max_message_bytes < 1024 || options.max_message_bytes > (size_t{1} << 32)) {
    return Status::InvalidArgument("max_message_bytes must be between 1 KiB and 4 GiB");
  }
  if (options.curve) {
    const CurveServerOptions& c = *options.curve;
    if (!IsZ85Key(c.keys.secret_key) || !IsZ85Key(c.keys.public_key)) {
      return Status::InvalidArgument("the server's CURVE key pair must be two 40-character Z85 keys");
    }
    char derived[41];
    if (zmq_curve_public(derived, c.keys.secret_key.c_str()) != 0 || c.keys.public_key != derived) {
      return Status::InvalidArgument("the server's CURVE public key does not belong to its secret key");
    }
    if (c.allowed_keys.empty() && c.admin_keys.empty()) {
      return Status::InvalidArgument("CURVE is on but no client key is allowed: the server would admit nobody");
    }
    for (const auto* list : {&c.allowed_keys, &c.admin_keys}) {
      for (const auto& k : *list) {
        if (!IsZ85Key(k)) return Status::InvalidArgument("not a 40-character Z85 client key: '" + k + "'");
      }
    }
    if (!zmq_has("curve")) return Status::InvalidArgument("this libzmq was built without CURVE support");
  }
  if (options.serving_cpu >= 0) {
    const std::vector<int> cpus = AllowedCpus();
    if (std::find(cpus.begin(), cpus.end(), options.serving_cpu) == cpus.end()) {
      return Status::InvalidArgument("serving CPU " + std::to_string(options.serving_cpu) +
                                     " is not one this process may run on (CPUs " + CpuListString(cpus) +
                                     ")");
    }
  }
  auto impl = std::make_unique<Impl>();
  impl->options = options;
  // Before the first socket, which starts the I/O thread.
  if (options.serving_cpu >= 0) impl->ctx.set(zmq::ctxopt::thread_affinity_cpu_add, options.serving_cpu);
  if (options.curve) {
    impl->allowed_keys.insert(options.curve->allowed_keys.begin(), options.curve->allowed_keys.end());
    impl->admin_keys.insert(options.curve->admin_keys.begin(), options.curve->admin_keys.end());
  }
  impl->limits = options.limits;
  impl->limits.max_message_bytes = options.max_message_bytes;
  impl->handler = handler;
  try {
    if (options.curve) {
      // The ZAP handler is bound before the front end, so no connection is
      // ever accepted without it.
      impl->zap = zmq::socket_t(impl->ctx, zmq::socket_type::rep);
      impl->zap.set(zmq::sockopt::linger, 0);
      impl->zap.bind("inproc://zeromq.zap.01");
    }
    impl->frontend = zmq::socket_t(impl->ctx, zmq::socket_type::router);
    SetCommon(impl->frontend, options);
    if (options.curve) {
      impl->frontend.set(zmq::sockopt::zap_domain, "robocse");
      impl->frontend.set(zmq::sockopt::curve_server, true);
      impl->frontend.set(zmq::sockopt::curve_secretkey, options.curve->keys.secret_key);
    }
    impl->frontend.set(zmq::sockopt::maxmsgsize, static_cast<int64_t>(options.max_message_bytes));
    impl->frontend.bind(options.bind);
    impl->endpoint = impl->frontend.get(zmq::sockopt::last_endpoint);
    impl->backend = zmq::socket_t(impl->ctx, zmq::socket_type::router);
    SetCommon(impl->backend, options);
    impl->backend.bind(impl->backend_endpoint);
  } catch (const zmq::error_t& e) {
    return Status::IOError("cannot bind " + options.bind + ": " + e.what());
  }
  Impl* p = impl.get();
  if (options.curve) p->zap_thread = std::thread([p] { p->ZapLoop(); });
  for (uint32_t i = 0; i < options.workers; ++i) p->workers.emplace_back([p, i] { p->WorkerLoop(i); });
  p->front = std::thread([p] { p->FrontLoop(); });
  spdlog::info("serving protocol v1 on {} with {} workers{}", p->endpoint, options.workers,
               options.curve ? fmt::format(" (CURVE: {} client keys, {} admin keys)", p->allowed_keys.size(),
                                           p->admin_keys.size())
                             : std::string(" (plaintext, no authentication)"));
  return std::unique_ptr<Server>(new Server(std::move(impl)));
}

}  // namespace robocse
