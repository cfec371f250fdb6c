#include "loadgen/loadgen.h"

#include <sys/resource.h>

#include <algorithm>
#include <atomic>
#include <charconv>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <mutex>
#include <random>
#include <thread>
#include <zmq.hpp>
#include <zmq_addon.hpp>

#include "robocse/snapshot.h"
#include "robocse/triples.h"

namespace robocse::loadgen {
namespace {

using Clock = std::chrono::steady_clock;
using protocol::Op;

// The id every prebuilt request carries until the sender writes its own:
// a msgpack uint32, so it always takes 5 bytes.
const std::string kIdPlaceholder("\xce\x00\x00\x00\x00", 5);
// The key "id" followed by a uint32 marker: where the 4 id bytes start.
const std::string kIdKey("\xa2" "id" "\xce", 4);

// Offset of the 4 id bytes in an encoded message, or npos.
size_t FindIdBytes(std::string_view bytes) {
  const size_t pos = bytes.find(kIdKey);
  if (pos == std::string_view::npos || pos + kIdKey.size() + 4 > bytes.size()) return std::string_view::npos;
  return pos + kIdKey.size();
}

void PutBigEndian32(char* p, uint32_t v) {
  p[0] = static_cast<char>(v >> 24);
  p[1] = static_cast<char>(v >> 16);
  p[2] = static_cast<char>(v >> 8);
  p[3] = static_cast<char>(v);
}

double ProcessCpuSeconds() {
  rusage u{};
  getrusage(RUSAGE_SELF, &u);
  return static_cast<double>(u.ru_utime.tv_sec + u.ru_stime.tv_sec) +
         static_cast<double>(u.ru_utime.tv_usec + u.ru_stime.tv_usec) * 1e-6;
}

}  // namespace

std::string_view SocketKindName(SocketKind kind) { return kind == SocketKind::kReq ? "req" : "dealer"; }

// ---- Mix and names -------------------------------------------------------------

Result<std::vector<OpWeight>> ParseMix(std::string_view text) {
  std::vector<OpWeight> mix;
  size_t pos = 0;
  while (true) {
    const size_t comma = text.find(',', pos);
    const std::string_view item = text.substr(pos, comma == std::string_view::npos ? text.npos : comma - pos);
    if (item.empty()) {
      return Status::InvalidArgument("mix '" + std::string(text) + "': an empty item (expected op=weight,...)");
    }
    const size_t eq = item.find('=');
    const std::string_view name = item.substr(0, eq);
    std::optional<Op> op = protocol::OpFromName(name);
    if (!op) return Status::InvalidArgument("mix: '" + std::string(name) + "' is not an op of protocol v1");
    if (*op == Op::kExport || *op == Op::kRestore) {
      return Status::InvalidArgument("mix: " + std::string(name) +
                                     " is not a load op (ping, observe, query, score, snapshots, stats)");
    }
    double w = 1;
    if (eq != std::string_view::npos) {
      const std::string_view value = item.substr(eq + 1);
      auto [p, ec] = std::from_chars(value.data(), value.data() + value.size(), w);
      if (value.empty() || ec != std::errc() || p != value.data() + value.size() || !std::isfinite(w) || w < 0) {
        return Status::InvalidArgument("mix: the weight of " + std::string(name) + " must be a number >= 0, got '" +
                                       std::string(value) + "'");
      }
    }
    for (const OpWeight& o : mix) {
      if (o.op == *op) return Status::InvalidArgument("mix: " + std::string(name) + " is given twice");
    }
    mix.push_back({*op, w});
    if (comma == std::string_view::npos) break;
    pos = comma + 1;
  }
  bool any = false;
  for (const OpWeight& o : mix) any = any || o.weight > 0;
  if (!any) return Status::InvalidArgument("mix '" + std::string(text) + "': no op has a positive weight");
  return mix;
}

std::string MixToString(const std::vector<OpWeight>& mix) {
  std::string s;
  for (const OpWeight& o : mix) {
    if (!s.empty()) s += ',';
    char w[32];
    std::snprintf(w, sizeof(w), "%g", o.weight);
    s += std::string(protocol::OpName(o.op)) + "=" + w;
  }
  return s;
}

Result<Names> FetchNames(const ClientOptions& options) {
  ROBOCSE_ASSIGN_OR_RETURN(std::unique_ptr<Client> client, Client::Create(options));
  ROBOCSE_ASSIGN_OR_RETURN(protocol::ExportReply exported, client->Export(std::nullopt));
  Result<std::shared_ptr<const Snapshot>> snap = DecodeSnapshot(exported.data);
  if (!snap.ok()) return snap.status().WithContext("the exported snapshot " + std::to_string(exported.version));
  Names names;
  names.entities = (*snap)->entities().names();
  names.relations = (*snap)->relations().names();
  return names;
}

Result<Names> ReadNamesFile(const std::string& path) {
  Vocabulary entities, relations;
  ROBOCSE_ASSIGN_OR_RETURN(TripleFile file, ReadTripleFile(path, &entities, &relations, UnknownNames::kAdd));
  if (file.triples.empty()) return Status::InvalidArgument(path + " holds no triple");
  Names names;
  names.entities = entities.names();
  names.relations = relations.names();
  names.triples.reserve(file.triples.size());
  for (const Triple& t : file.triples) {
    names.triples.push_back({std::string(entities.Name(t.h)), std::string(relations.Name(t.r)), std::string(entities.Name(t.t))});
  }
  return names;
}

Names SyntheticNames(size_t entities, size_t relations) {
  Names names;
  char buf[32];
  names.entities.reserve(entities);
  for (size_t i = 0; i < entities; ++i) {
    std::snprintf(buf, sizeof(buf), "entity-%06zu", i);
    names.entities.emplace_back(buf);
  }
  names.relations.reserve(relations);
  for (size_t i = 0; i < relations; ++i) {
    std::snprintf(buf, sizeof(buf), "relation-%03zu", i);
    names.relations.emplace_back(buf);
  }
  return names;
}

// ---- Requests ----------------------------------------------------------------

Result<RequestPool> BuildRequestPool(const Names& names, const std::vector<OpWeight>& mix,
                                     const RequestOptions& options) {
  if (options.k == 0) return Status::InvalidArgument("k must be at least 1");
  if (options.score_batch == 0 || options.observe_batch == 0) {
    return Status::InvalidArgument("score and observe batches need at least one triple");
  }
  if (options.pool_size == 0) return Status::InvalidArgument("the request pool must not be empty");
  const bool have_triples = !names.triples.empty();
  const bool have_names = !names.entities.empty() && !names.relations.empty();
  std::mt19937_64 rng(options.seed);
  auto pick = [&rng](size_t n) { return static_cast<size_t>(rng() % n); };
  auto triple = [&]() -> protocol::NamedTriple {
    if (have_triples) return names.triples[pick(names.triples.size())];
    return {names.entities[pick(names.entities.size())], names.relations[pick(names.relations.size())],
            names.entities[pick(names.entities.size())]};
  };

  RequestPool pool;
  std::vector<OpWeight> positive;
  for (const OpWeight& o : mix) {
    if (o.weight > 0) positive.push_back(o);
  }
  pool.mix = MixToString(positive);
  double total = 0;
  for (const OpWeight& o : mix) total += o.weight > 0 ? o.weight : 0;
  double running = 0;
  for (const OpWeight& o : mix) {
    if (!(o.weight > 0)) continue;
    const bool needs_names = o.op == Op::kQuery || o.op == Op::kScore || o.op == Op::kObserve;
    if (needs_names && !have_triples && !have_names) {
      return Status::InvalidArgument(std::string(protocol::OpName(o.op)) +
                                     " requests need names: at least one entity and one relation, or triples");
    }
    running += o.weight;
    pool.ops.push_back(o.op);
    pool.cumulative.push_back(running / total);
    std::vector<EncodedRequest> built;
    built.reserve(options.pool_size);
    for (size_t i = 0; i < options.pool_size; ++i) {
      protocol::Request req;
      req.id = kIdPlaceholder;
      switch (o.op) {
        case Op::kPing: req.body = protocol::PingRequest{}; break;
        case Op::kSnapshots: req.body = protocol::SnapshotsRequest{}; break;
        case Op::kStats: req.body = protocol::StatsRequest{}; break;
        case Op::kQuery: {
          protocol::NamedTriple t = triple();
          protocol::QueryRequest q;
          q.h = t.h;
          q.r = t.r;
          q.t = t.t;
          q.missing = options.missing;
          switch (options.missing) {
            case protocol::Slot::kHead: q.h.reset(); break;
            case protocol::Slot::kRelation: q.r.reset(); break;
            case protocol::Slot::kTail: q.t.reset(); break;
          }
          q.k = options.k;
          req.body = std::move(q);
          break;
        }
        case Op::kScore: {
          protocol::ScoreRequest s;
          for (size_t j = 0; j < options.score_batch; ++j) s.triples.push_back(triple());
          req.body = std::move(s);
          break;
        }
        case Op::kObserve: {
          protocol::ObserveRequest b;
          for (size_t j = 0; j < options.observe_batch; ++j) b.triples.push_back(triple());
          b.env = options.observe_env;
          b.source = "robocse_load";
          req.body = std::move(b);
          break;
        }
        case Op::kExport:
        case Op::kRestore: return Status::InvalidArgument("export and restore are not load ops");
      }
      EncodedRequest e;
      e.bytes = protocol::EncodeRequest(req);
      e.id_offset = FindIdBytes(e.bytes);
      // EncodeRequest writes "op" then "id" first; the pattern cannot be
      // missed unless the encoding changed.
      if (e.id_offset == std::string::npos) return Status::Internal("the encoded request has no uint32 id");
      built.push_back(std::move(e));
    }
    pool.requests.push_back(std::move(built));
  }
  pool.cumulative.back() = 1.0;
  return pool;
}

// ---- The load ----------------------------------------------------------------

namespace {

// What a reply says, as far as the load generator cares.
struct ReplyInfo {
  bool parsed = false;     // a map with a boolean ok
  bool ok = false;
  bool has_id = false;
  uint64_t id = 0;
  std::string code;        // error.code of an error reply
};

ReplyInfo ParseReply(const char* data, size_t size) {
  ReplyInfo info;
  Result<protocol::ReplyHeader> h = protocol::DecodeReplyHeader(std::string_view(data, size));
  if (!h.ok()) return info;
  info.parsed = true;
  info.ok = h->ok;
  info.has_id = h->id.has_value();
  info.id = h->id.value_or(0);
  info.code = h->error_code;
  return info;
}

struct Pending {
  uint32_t id = 0;
  uint16_t op = 0;        // index into the pool's ops
  bool measured = false;
  Clock::time_point sent;
};

struct Conn {
  std::unique_ptr<zmq::socket_t> socket;
  std::vector<Pending> pending;
  uint32_t next_id = 1;
};

struct OpTally {
  std::vector<float> latency_us;
  uint64_t ok = 0;
  uint64_t errors = 0;
  std::map<std::string, uint64_t> codes;
  uint64_t replies = 0;
  uint64_t reply_bytes = 0;
};

// What every driver thread shares.
struct Shared {
  // Constant once the threads start.
  const LoadOptions* options = nullptr;
  const RequestPool* pool = nullptr;
  zmq::context_t* context = nullptr;
  Clock::time_point measure_start;
  Clock::time_point measure_end;  // time_point::max() without a time bound

  std::atomic<uint64_t> measured_sent{0};
  std::atomic<bool> count_reached{false};
  std::atomic<bool> failed{false};
  std::mutex mu;
  Status error;  // guarded by mu: the first failure of a thread
};

class Driver {
 public:
  Driver(Shared* shared, size_t first_client, size_t stride, uint64_t seed)
      : s_(*shared), rng_(seed), tallies_(shared->pool->ops.size()), next_request_(shared->pool->ops.size(), 0) {
    for (size_t c = first_client; c < s_.options->clients; c += stride) conns_.emplace_back();
    // Spread the clients over the pool so they do not all send the same request.
    for (size_t i = 0; i < next_request_.size(); ++i) next_request_[i] = first_client * 7919;
  }

  void Run() {
    try {
      for (Conn& c : conns_) Connect(c);
      Loop();
    } catch (const zmq::error_t& e) {
      std::lock_guard<std::mutex> lock(s_.mu);
      if (s_.error.ok()) s_.error = Status::Unavailable(std::string("load client: ") + e.what());
      s_.failed.store(true);
    }
    for (Conn& c : conns_) c.socket.reset();
  }

  std::vector<OpTally>& tallies() { return tallies_; }
  std::map<std::string, uint64_t>& stray_codes() { return stray_codes_; }
  Clock::time_point last_measured_reply() const { return last_measured_reply_; }

 private:
  void Connect(Conn& c) {
    const LoadOptions& o = *s_.options;
    c.socket = std::make_unique<zmq::socket_t>(*s_.context, o.socket == SocketKind::kReq ? zmq::socket_type::req
                                                                                          : zmq::socket_type::dealer);
    c.socket->set(zmq::sockopt::linger, 0);
    c.socket->set(zmq::sockopt::sndhwm, o.hwm);
    c.socket->set(zmq::sockopt::rcvhwm, o.hwm);
    c.socket->connect(o.endpoint);
    c.pending.clear();
  }

  bool Sending(Clock::time_point now) const {
    return now < s_.measure_end && !s_.count_reached.load(std::memory_order_relaxed) &&
           !s_.failed.load(std::memory_order_relaxed);
  }

  // Sends one request on `c`; false when the count bound is reached or
  // the socket cannot take it now.
  bool Send(Conn& c, Clock::time_point now) {
    const bool measured = now >= s_.measure_start;
    if (measured && s_.options->requests > 0) {
      if (s_.measured_sent.fetch_add(1, std::memory_order_relaxed) >= s_.options->requests) {
        s_.count_reached.store(true, std::memory_order_relaxed);
        return false;
      }
    }
    const RequestPool& pool = *s_.pool;
    size_t op = 0;
    if (pool.ops.size() > 1) {
      const double u = std::uniform_real_distribution<double>(0.0, 1.0)(rng_);
      while (op + 1 < pool.cumulative.size() && u >= pool.cumulative[op]) ++op;
    }
    const auto& list = pool.requests[op];
    const EncodedRequest& r = list[next_request_[op]++ % list.size()];
    zmq::message_t msg(r.bytes.data(), r.bytes.size());
    const uint32_t id = c.next_id++;
    PutBigEndian32(static_cast<char*>(msg.data()) + r.id_offset, id);
    Pending p{id, static_cast<uint16_t>(op), measured, Clock::now()};
    if (!c.socket->send(msg, zmq::send_flags::dontwait)) {
      if (measured && s_.options->requests > 0) s_.measured_sent.fetch_sub(1, std::memory_order_relaxed);
      return false;
    }
    c.pending.push_back(p);
    return true;
  }

  void Fill(Conn& c, Clock::time_point now) {
    while (c.pending.size() < s_.options->in_flight && Sending(now)) {
      if (!Send(c, now)) break;
    }
  }

  void OnReply(Conn& c, const zmq::message_t& frame, Clock::time_point now) {
    const ReplyInfo info = ParseReply(static_cast<const char*>(frame.data()), frame.size());
    size_t index = c.pending.size();
    if (s_.options->socket == SocketKind::kReq) {
      // A REQ socket only ever delivers the reply to its one request.
      if (!c.pending.empty() && (!info.has_id || info.id == c.pending[0].id)) index = 0;
    } else if (info.has_id) {
      for (size_t i = 0; i < c.pending.size(); ++i) {
        if (c.pending[i].id == info.id) {
          index = i;
          break;
        }
      }
    }
    if (index == c.pending.size()) {
      ++stray_codes_[info.parsed ? "unmatched_reply" : "malformed_reply"];
      return;
    }
    const Pending p = c.pending[index];
    c.pending[index] = c.pending.back();
    c.pending.pop_back();
    if (!p.measured) return;
    OpTally& t = tallies_[p.op];
    ++t.replies;
    t.reply_bytes += frame.size();
    last_measured_reply_ = now;
    if (!info.parsed) {
      ++t.errors;
      ++t.codes["malformed_reply"];
    } else if (!info.ok) {
      ++t.errors;
      ++t.codes[info.code];
    } else {
      ++t.ok;
      t.latency_us.push_back(std::chrono::duration<float, std::micro>(now - p.sent).count());
    }
  }

  void Drain(Conn& c) {
    std::vector<zmq::message_t> frames;
    // A REQ socket may only receive while its request is outstanding.
    while (s_.options->socket == SocketKind::kDealer || !c.pending.empty()) {
      frames.clear();
      if (!zmq::recv_multipart(*c.socket, std::back_inserter(frames), zmq::recv_flags::dontwait)) break;
      if (frames.empty()) continue;
      const Clock::time_point now = Clock::now();
      OnReply(c, frames.back(), now);
      Fill(c, now);
    }
  }

  void CheckTimeouts(Conn& c, Clock::time_point now) {
    const auto timeout = std::chrono::milliseconds(s_.options->timeout_ms);
    bool expired = false;
    for (const Pending& p : c.pending) expired = expired || now - p.sent > timeout;
    if (!expired) return;
    // Lazy Pirate: the socket may be stuck (REQ) or its peer gone; count
    // every request in flight on it and start over on a new connection.
    for (const Pending& p : c.pending) {
      if (!p.measured) continue;
      OpTally& t = tallies_[p.op];
      ++t.errors;
      ++t.codes["timeout"];
      last_measured_reply_ = now;
    }
    Connect(c);
  }

  void Loop() {
    std::vector<zmq::pollitem_t> items(conns_.size());
    while (true) {
      Clock::time_point now = Clock::now();
      const bool sending = Sending(now);
      bool any_pending = false;
      for (Conn& c : conns_) {
        if (sending) Fill(c, now);
        any_pending = any_pending || !c.pending.empty();
      }
      if (!sending && !any_pending) return;
      if (s_.failed.load(std::memory_order_relaxed)) return;
      for (size_t i = 0; i < conns_.size(); ++i) items[i] = {conns_[i].socket->handle(), 0, ZMQ_POLLIN, 0};
      auto wait = std::chrono::milliseconds(50);
      if (sending && s_.measure_end != Clock::time_point::max()) {
        wait = std::min(wait, std::chrono::ceil<std::chrono::milliseconds>(s_.measure_end - now) +
                                  std::chrono::milliseconds(1));
      }
      zmq::poll(items.data(), items.size(), std::max(wait, std::chrono::milliseconds(0)));
      for (size_t i = 0; i < conns_.size(); ++i) {
        if (items[i].revents & ZMQ_POLLIN) Drain(conns_[i]);
      }
      now = Clock::now();
      for (Conn& c : conns_) CheckTimeouts(c, now);
    }
  }

  Shared& s_;
  std::mt19937_64 rng_;
  std::vector<Conn> conns_;
  std::vector<OpTally> tallies_;
  std::vector<size_t> next_request_;
  std::map<std::string, uint64_t> stray_codes_;
  Clock::time_point last_measured_reply_{};
};

LatencySummary Summarise(std::vector<float>& us) {
  LatencySummary s;
  s.count = us.size();
  if (us.empty()) return s;
  std::sort(us.begin(), us.end());
  double sum = 0;
  for (float v : us) sum += v;
  s.mean_us = sum / static_cast<double>(us.size());
  auto rank = [&us](double p) {
    size_t i = static_cast<size_t>(std::ceil(p * static_cast<double>(us.size())));
    return static_cast<double>(us[std::clamp<size_t>(i, 1, us.size()) - 1]);
  };
  s.p50_us = rank(0.50);
  s.p90_us = rank(0.90);
  s.p99_us = rank(0.99);
  s.max_us = us.back();
  return s;
}

void Finish(OpReport* r, std::vector<float>& latency, uint64_t replies, uint64_t reply_bytes, double elapsed_s) {
  r->requests = r->ok + r->errors;
  r->throughput_rps = elapsed_s > 0 ? static_cast<double>(r->ok) / elapsed_s : 0;
  r->reply_bytes_mean = replies > 0 ? static_cast<double>(reply_bytes) / static_cast<double>(replies) : 0;
  r->latency = Summarise(latency);
}

}  // namespace

Result<LoadReport> RunLoad(const LoadOptions& options, const RequestPool& pool) {
  if (options.clients == 0) return Status::InvalidArgument("a load needs at least one client");
  if (options.requests == 0 && !(options.seconds > 0)) {
    return Status::InvalidArgument("a load needs a bound: a request count or a number of seconds");
  }
  if (options.in_flight == 0) return Status::InvalidArgument("in_flight must be at least 1");
  if (options.socket == SocketKind::kReq && options.in_flight != 1) {
    return Status::InvalidArgument("a REQ socket has one request in flight; use DEALER for more");
  }
  if (options.timeout_ms <= 0) return Status::InvalidArgument("the timeout must be positive");
  if (!(options.warmup_seconds >= 0) || options.seconds < 0) {
    return Status::InvalidArgument("seconds and warm-up seconds must not be negative");
  }
  if (pool.ops.empty()) return Status::InvalidArgument("the request pool is empty");
  for (const auto& list : pool.requests) {
    if (list.empty()) return Status::InvalidArgument("the request pool has an op without requests");
  }
  const uint32_t threads = std::clamp<uint32_t>(options.threads, 1, options.clients);

  zmq::context_t context(1);
  Shared shared;
  shared.options = &options;
  shared.pool = &pool;
  shared.context = &context;
  const Clock::time_point start = Clock::now();
  shared.measure_start = start + std::chrono::duration_cast<Clock::duration>(
                                     std::chrono::duration<double>(options.warmup_seconds));
  shared.measure_end = options.seconds > 0
                           ? shared.measure_start + std::chrono::duration_cast<Clock::duration>(
                                                        std::chrono::duration<double>(options.seconds))
                           : Clock::time_point::max();

  std::vector<std::unique_ptr<Driver>> drivers;
  for (uint32_t i = 0; i < threads; ++i) drivers.push_back(std::make_unique<Driver>(&shared, i, threads, 1000 + i));
  std::vector<std::thread> workers;
  for (auto& d : drivers) workers.emplace_back([&d] { d->Run(); });
  std::this_thread::sleep_until(shared.measure_start);
  if (options.measure_started) options.measure_started();
  const double cpu0 = ProcessCpuSeconds();
  for (auto& t : workers) t.join();
  const double cpu1 = ProcessCpuSeconds();
  if (options.measure_ended) options.measure_ended();
  context.close();
  if (shared.failed.load()) return shared.error;

  LoadReport report;
  report.endpoint = options.endpoint;
  report.socket = options.socket;
  report.clients = options.clients;
  report.in_flight = options.in_flight;
  report.threads = threads;
  report.process_cpu_s = cpu1 - cpu0;
  report.mix = pool.mix;
  Clock::time_point last = shared.measure_start;
  for (auto& d : drivers) last = std::max(last, d->last_measured_reply());
  report.elapsed_s = std::chrono::duration<double>(last - shared.measure_start).count();

  report.overall.op = "all";
  std::vector<float> all_latency;
  uint64_t all_replies = 0, all_bytes = 0;
  for (size_t op = 0; op < pool.ops.size(); ++op) {
    OpReport r;
    r.op = std::string(protocol::OpName(pool.ops[op]));
    std::vector<float> latency;
    uint64_t replies = 0, bytes = 0;
    for (auto& d : drivers) {
      OpTally& t = d->tallies()[op];
      r.ok += t.ok;
      r.errors += t.errors;
      for (const auto& [code, n] : t.codes) r.error_codes[code] += n;
      latency.insert(latency.end(), t.latency_us.begin(), t.latency_us.end());
      replies += t.replies;
      bytes += t.reply_bytes;
    }
    report.overall.ok += r.ok;
    report.overall.errors += r.errors;
    for (const auto& [code, n] : r.error_codes) report.overall.error_codes[code] += n;
    all_latency.insert(all_latency.end(), latency.begin(), latency.end());
    all_replies += replies;
    all_bytes += bytes;
    Finish(&r, latency, replies, bytes, report.elapsed_s);
    report.ops.push_back(std::move(r));
  }
  // Replies that match no request belong to no op; they are errors all the same.
  for (auto& d : drivers) {
    for (const auto& [code, n] : d->stray_codes()) {
      report.overall.error_codes[code] += n;
      report.overall.errors += n;
    }
  }
  Finish(&report.overall, all_latency, all_replies, all_bytes, report.elapsed_s);
  return report;
}

// ---- Reports -------------------------------------------------------------------

namespace {

nlohmann::json OpJson(const OpReport& r) {
  nlohmann::json j;
  j["requests"] = r.requests;
  j["ok"] = r.ok;
  j["errors"] = r.errors;
  j["error_codes"] = nlohmann::json::object();
  for (const auto& [code, n] : r.error_codes) j["error_codes"][code] = n;
  j["throughput_rps"] = r.throughput_rps;
  j["reply_bytes_mean"] = r.reply_bytes_mean;
  j["latency_us"] = {{"count", r.latency.count}, {"mean", r.latency.mean_us}, {"p50", r.latency.p50_us},
                     {"p90", r.latency.p90_us},  {"p99", r.latency.p99_us},   {"max", r.latency.max_us}};
  return j;
}

}  // namespace

nlohmann::json ReportToJson(const LoadReport& report) {
  nlohmann::json j = OpJson(report.overall);
  j["endpoint"] = report.endpoint;
  j["socket"] = std::string(SocketKindName(report.socket));
  j["clients"] = report.clients;
  j["in_flight"] = report.in_flight;
  j["threads"] = report.threads;
  j["mix"] = report.mix;
  j["elapsed_s"] = report.elapsed_s;
  j["client_cpu_s"] = report.process_cpu_s;
  j["ops"] = nlohmann::json::object();
  for (const OpReport& r : report.ops) j["ops"][r.op] = OpJson(r);
  return j;
}

std::string ReportToText(const LoadReport& report) {
  std::string out;
  char line[256];
  std::snprintf(line, sizeof(line), "%u %s client%s (%u in flight each, %u thread%s) -> %s, mix %s\n",
                report.clients, std::string(SocketKindName(report.socket)).c_str(), report.clients == 1 ? "" : "s",
                report.in_flight, report.threads, report.threads == 1 ? "" : "s", report.endpoint.c_str(),
                report.mix.c_str());
  out += line;
  std::snprintf(line, sizeof(line), "%.2f s measured, %llu requests, %llu ok, %llu errors, client CPU %.2f s\n",
                report.elapsed_s, static_cast<unsigned long long>(report.overall.requests),
                static_cast<unsigned long long>(report.overall.ok),
                static_cast<unsigned long long>(report.overall.errors), report.process_cpu_s);
  out += line;
  std::snprintf(line, sizeof(line), "%-10s %10s %8s %12s %9s %9s %9s %9s %9s\n", "op", "requests", "errors",
                "ok/s", "p50_us", "p90_us", "p99_us", "max_us", "bytes");
  out += line;
  auto row = [&](const OpReport& r) {
    std::snprintf(line, sizeof(line), "%-10s %10llu %8llu %12.1f %9.1f %9.1f %9.1f %9.1f %9.0f\n", r.op.c_str(),
                  static_cast<unsigned long long>(r.requests), static_cast<unsigned long long>(r.errors),
                  r.throughput_rps, r.latency.p50_us, r.latency.p90_us, r.latency.p99_us, r.latency.max_us,
                  r.reply_bytes_mean);
    out += line;
  };
  for (const OpReport& r : report.ops) row(r);
  if (report.ops.size() != 1 || report.overall.errors != report.ops[0].errors) row(report.overall);
  if (!report.overall.error_codes.empty()) {
    out += "errors by code:";
    for (const auto& [code, n] : report.overall.error_codes) {
      out += " " + code + "=" + std::to_string(n);
    }
    out += "\n";
  }
  return out;
}

// ---- The echo floor ------------------------------------------------------------

std::string TypicalQueryReply(const Names& names, uint32_t k) {
  protocol::QueryReply reply;
  reply.version = 1;
  reply.missing = protocol::Slot::kTail;
  const size_t n = std::min<size_t>(k, names.entities.size());
  for (size_t i = 0; i < n; ++i) {
    // Scores of a trained model's top answers: a few units, decreasing.
    const float score = 8.0f - 0.37f * static_cast<float>(i);
    reply.results.push_back({names.entities[i], score, Confidence(score), 0.0f});
  }
  return protocol::EncodeQueryReply(kIdPlaceholder, reply);
}

struct EchoServer::Impl {
  // Constant after Start.
  std::string endpoint;
  std::string reply;
  size_t id_offset = std::string::npos;

  zmq::context_t context{1};
  zmq::socket_t socket;  // owned by the thread while it runs
  std::thread thread;
  std::atomic<bool> stop{false};
  std::atomic<uint64_t> answered{0};

  void Loop() {
    std::vector<zmq::message_t> frames;
    std::vector<zmq::message_t> out;
    try {
      while (!stop.load(std::memory_order_relaxed)) {
        zmq::pollitem_t item{socket.handle(), 0, ZMQ_POLLIN, 0};
        zmq::poll(&item, 1, std::chrono::milliseconds(100));
        if (!(item.revents & ZMQ_POLLIN)) continue;
        while (true) {
          frames.clear();
          if (!zmq::recv_multipart(socket, std::back_inserter(frames), zmq::recv_flags::dontwait)) break;
          if (frames.size() < 2) continue;
          // [peer, ("",) request]: the reply keeps every frame before the request.
          const zmq::message_t& request = frames.back();
          zmq::message_t answer(reply.data(), reply.size());
          if (id_offset != std::string::npos) {
            const size_t at = FindIdBytes(std::string_view(static_cast<const char*>(request.data()), request.size()));
            if (at != std::string::npos) {
              std::memcpy(static_cast<char*>(answer.data()) + id_offset, static_cast<const char*>(request.data()) + at,
                          4);
            }
          }
          out.clear();
          for (size_t i = 0; i + 1 < frames.size(); ++i) out.push_back(std::move(frames[i]));
          out.push_back(std::move(answer));
          (void)zmq::send_multipart(socket, out, zmq::send_flags::dontwait);
          answered.fetch_add(1, std::memory_order_relaxed);
        }
      }
    } catch (const zmq::error_t&) {
      // The context was closed under us: the server is stopping.
    }
    socket.close();
  }
};

EchoServer::EchoServer(std::unique_ptr<Impl> impl) : impl_(std::move(impl)) {}

EchoServer::~EchoServer() {
  impl_->stop.store(true);
  if (impl_->thread.joinable()) impl_->thread.join();
  impl_->context.close();
}

Result<std::unique_ptr<EchoServer>> EchoServer::Start(const EchoOptions& options) {
  assert(!options.reply.empty());
  auto impl = std::make_unique<Impl>();
  impl->reply = options.reply;
  impl->id_offset = FindIdBytes(impl->reply);
  try {
    impl->socket = zmq::socket_t(impl->context, zmq::socket_type::router);
    impl->socket.set(zmq::sockopt::sndhwm, options.hwm);
    impl->socket.set(zmq::sockopt::rcvhwm, options.hwm);
    impl->socket.set(zmq::sockopt::linger, 0);
    impl->socket.bind(options.bind);
    impl->endpoint = impl->socket.get(zmq::sockopt::last_endpoint);
  } catch (const zmq::error_t& e) {
    return Status::IOError("echo server: cannot bind " + options.bind + ": " + e.what());
  }
  Impl* p = impl.get();
  p->thread = std::thread([p] { p->Loop(); });
  return std::unique_ptr<EchoServer>(new EchoServer(std::move(impl)));
}

const std::string& EchoServer::endpoint() const { return impl_->endpoint; }

uint64_t EchoServer::answered() const { return impl_->answered.load(); }

}  // namespace robocse::loadgen
