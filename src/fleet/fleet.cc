#include "robocse/fleet.h"

#include <nats/nats.h>
#include <spdlog/spdlog.h>
#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <cmath>
#include <condition_variable>
#include <cstdio>
#include <map>
#include <mutex>
#include <nlohmann/json.hpp>
#include <optional>
#include <thread>

#include "robocse/client.h"

namespace robocse {

namespace {

using Clock = std::chrono::steady_clock;
using json = nlohmann::json;

constexpr const char* kLeaseKey = "trainer";
constexpr const char* kReservedKey = "reserved";
constexpr const char* kLatestKey = "latest";
// Versions a trainer reserves at a time: one key-value round trip per this
// many publishes.
constexpr uint64_t kReserveBlock = 64;
// Stream results kept for the observes waiting on them.
constexpr size_t kRecentResults = 1 << 16;

int64_t Millis(double seconds) { return static_cast<int64_t>(std::llround(seconds * 1000.0)); }
int64_t Nanos(double seconds) { return static_cast<int64_t>(std::llround(seconds * 1e9)); }
double SecondsSince(Clock::time_point t) { return std::chrono::duration<double>(Clock::now() - t).count(); }

// The text of a NATS failure: the status, the JetStream error code when
// there is one, and the library's last error text.
std::string NatsText(natsStatus s, jsErrCode jerr = static_cast<jsErrCode>(0)) {
  std::string out = natsStatus_GetText(s);
  natsStatus last = NATS_OK;
  const char* detail = nats_GetLastError(&last);
  if (detail && *detail && std::string(detail) != out) out += std::string(" (") + detail + ")";
  if (jerr != 0) out += " [JetStream error " + std::to_string(static_cast<int>(jerr)) + "]";
  return out;
}

// A text that names the NATS servers, for messages.
std::string ServerList(const std::vector<std::string>& servers) {
  std::string out;
  for (const auto& s : servers) out += (out.empty() ? "" : ",") + s;
  return out;
}

}  // namespace

struct Fleet::Impl {
  FleetOptions o;
  Store* store = nullptr;
  Publisher* publisher = nullptr;
  Hooks hooks;

  natsOptions* nopts = nullptr;
  natsConnection* nc = nullptr;
  jsCtx* js = nullptr;
  kvStore* lease_kv = nullptr;
  kvStore* versions_kv = nullptr;
  natsSubscription* sub = nullptr;
  std::string durable;

  mutable std::mutex mu;
  std::condition_variable cv;  // applied progress; stopping
  bool stopping = false;                       // guarded by mu
  std::map<uint64_t, ObserveResult> recent;    // guarded by mu: stream seq -> what it stored
  uint64_t applied_seq = 0;                    // guarded by mu: every message up to it is in `recent` or skipped
  FleetStats st;                               // guarded by mu

  std::atomic<bool> is_trainer{false};
  // The lease thread's: the lease's revision and when it was last written.
  uint64_t lease_rev = 0;
  std::atomic<int64_t> lease_ok_ms{0};  // steady-clock ms of the last lease write

  std::mutex reserve_mu;       // serialises reservations
  uint64_t reserved = 0;       // guarded by reserve_mu: versions up to it are this trainer's
  uint64_t reserved_rev = 0;   // guarded by reserve_mu

  uint64_t announced = 0;      // follower thread: the newest version this node announced
  std::optional<uint64_t> cap;  // guarded by mu: ServeCap()
  Clock::time_point last_report{};  // follower thread: when this node last wrote its installed version
  uint64_t reported = 0;            // follower thread: the version it wrote
  Clock::time_point last_announce{};

  std::thread consumer_thread, lease_thread, follower_thread;

  ~Impl() { Close(); }

  static int64_t NowMs() {
    return std::chrono::duration_cast<std::chrono::milliseconds>(Clock::now().time_since_epoch()).count();
  }

  void Close() {
    if (sub) natsSubscription_Destroy(sub);
    sub = nullptr;
    if (lease_kv) kvStore_Destroy(lease_kv);
    lease_kv = nullptr;
    if (versions_kv) kvStore_Destroy(versions_kv);
    versions_kv = nullptr;
    if (js) jsCtx_Destroy(js);
    js = nullptr;
    if (nc) {
      natsConnection_Close(nc);
      natsConnection_Destroy(nc);
    }
    nc = nullptr;
    if (nopts) natsOptions_Destroy(nopts);
    nopts = nullptr;
    // The library's own threads and memory (a daemon runs one Fleet).
    nats_Close();
  }

  bool Stopping() const {
    std::lock_guard<std::mutex> l(mu);
    return stopping;
  }
  // Waits `seconds` or until Stop; true when stopping.
  bool Sleep(double seconds) {
    std::unique_lock<std::mutex> l(mu);
    return cv.wait_for(l, std::chrono::duration<double>(seconds), [this] { return stopping; });
  }
  void NoteError(const std::string& e) {
    std::lock_guard<std::mutex> l(mu);
    st.last_error = e;
  }

  Status Connect() {
    natsStatus s = natsOptions_Create(&nopts);
    std::vector<const char*> urls;
    for (const auto& u : o.servers) urls.push_back(u.c_str());
    if (s == NATS_OK) s = natsOptions_SetServers(nopts, urls.data(), static_cast<int>(urls.size()));
    if (s == NATS_OK) s = natsOptions_SetName(nopts, ("robocsed " + o.node).c_str());
    if (s == NATS_OK) s = natsOptions_SetMaxReconnect(nopts, -1);  // forever
    if (s == NATS_OK) s = natsOptions_SetReconnectWait(nopts, 250);
    if (s == NATS_OK) s = natsOptions_SetTimeout(nopts, 2000);
    if (s == NATS_OK) s = natsOptions_SetPingInterval(nopts, 1000);
    if (s == NATS_OK) s = natsOptions_SetMaxPingsOut(nopts, 2);
    if (s == NATS_OK && !o.user.empty()) s = natsOptions_SetUserInfo(nopts, o.user.c_str(), o.password.c_str());
    if (s == NATS_OK && !o.token.empty()) s = natsOptions_SetToken(nopts, o.token.c_str());
    if (s == NATS_OK && !o.creds_file.empty()) {
      s = natsOptions_SetUserCredentialsFromFiles(nopts, o.creds_file.c_str(), nullptr);
    }
    if (s == NATS_OK && !o.tls_ca_file.empty()) {
      s = natsOptions_SetSecure(nopts, true);
      if (s == NATS_OK) s = natsOptions_LoadCATrustedCertificates(nopts, o.tls_ca_file.c_str());
    }
    if (s != NATS_OK) return Status::InvalidArgument("NATS options: " + NatsText(s));
    s = natsConnection_Connect(&nc, nopts);
    if (s != NATS_OK) {
      return Status::Unavailable("cannot reach NATS at " + ServerList(o.servers) + ": " + NatsText(s));
    }
    jsOptions jo;
    jsOptions_Init(&jo);
    jo.Wait = Millis(o.publish_timeout_seconds);
    s = natsConnection_JetStream(&js, nc, &jo);
    if (s != NATS_OK) return Status::Unavailable("NATS JetStream: " + NatsText(s));
    return Status::OK();
  }

  Status EnsureStream() {
    jsStreamInfo* si = nullptr;
    jsErrCode jerr = static_cast<jsErrCode>(0);
    natsStatus s = js_GetStreamInfo(&si, js, o.stream.c_str(), nullptr, &jerr);
    if (s == NATS_OK) {
      const int64_t replicas = si->Config->Replicas;
      jsStreamInfo_Destroy(si);
      if (replicas != o.replicas) {
        spdlog::warn("fleet: stream {} has {} replicas, not the {} asked for; kept as it is", o.stream, replicas,
                     o.replicas);
      }
      return Status::OK();
    }
    if (s != NATS_NOT_FOUND && jerr != JSStreamNotFoundErr) {
      return Status::Unavailable("cannot read stream " + o.stream + ": " + NatsText(s, jerr) +
                                 " (is JetStream enabled on the NATS servers?)");
    }
    jsStreamConfig cfg;
    jsStreamConfig_Init(&cfg);
    const char* subjects[] = {o.subject.c_str()};
    cfg.Name = o.stream.c_str();
    cfg.Description = "robocse observations (docs/fleet.md)";
    cfg.Subjects = subjects;
    cfg.SubjectsLen = 1;
    cfg.Storage = js_FileStorage;
    cfg.Replicas = o.replicas;
    cfg.Retention = js_LimitsPolicy;
    cfg.Discard = js_DiscardNew;  // full: refuse new batches, never drop old ones
    cfg.MaxBytes = o.max_bytes;
    cfg.Duplicates = Nanos(o.duplicate_window_seconds);
    cfg.DenyDelete = true;
    cfg.DenyPurge = true;
    jerr = static_cast<jsErrCode>(0);
    s = js_AddStream(&si, js, &cfg, nullptr, &jerr);
    if (s == NATS_OK) {
      jsStreamInfo_Destroy(si);
      spdlog::info("fleet: created stream {} ({} replicas)", o.stream, o.replicas);
      return Status::OK();
    }
    // Another node may have made it meanwhile.
    si = nullptr;
    if (js_GetStreamInfo(&si, js, o.stream.c_str(), nullptr, nullptr) == NATS_OK) {
      jsStreamInfo_Destroy(si);
      return Status::OK();
    }
    std::string hint;
    if (jerr == JSStreamReplicasNotSupportedErr || jerr == JSInsufficientResourcesErr || jerr == JSClusterNoPeersErr) {
      hint = ": the NATS cluster cannot hold " + std::to_string(o.replicas) +
             " replicas (a single server takes --nats-replicas 1)";
    }
    return Status::Unavailable("cannot create stream " + o.stream + ": " + NatsText(s, jerr) + hint);
  }

  Status EnsureBucket(const std::string& bucket, double ttl_seconds, kvStore** kv) {
    natsStatus s = js_KeyValue(kv, js, bucket.c_str());
    if (s == NATS_OK) return Status::OK();
    if (s != NATS_NOT_FOUND) return Status::Unavailable("cannot open bucket " + bucket + ": " + NatsText(s));
    kvConfig cfg;
    kvConfig_Init(&cfg);
    cfg.Bucket = bucket.c_str();
    cfg.History = 1;
    cfg.Replicas = o.replicas;
    cfg.StorageType = js_FileStorage;
    if (ttl_seconds > 0) cfg.TTL = Nanos(ttl_seconds);
    s = js_CreateKeyValue(kv, js, &cfg);
    if (s == NATS_OK) return Status::OK();
    if (js_KeyValue(kv, js, bucket.c_str()) == NATS_OK) return Status::OK();
    return Status::Unavailable("cannot create bucket " + bucket + ": " + NatsText(s));
  }

  Status Subscribe() {
    const uint64_t applied = store->stream_seq();
    durable = "robocse-" + o.node;
    // A durable consumer resumes where its acknowledgements left off; the
    // store may be older (restored) or newer (acknowledgements lost in a
    // crash), so it is made again from what the store holds.
    jsErrCode jerr = static_cast<jsErrCode>(0);
    (void)js_DeleteConsumer(js, o.stream.c_str(), durable.c_str(), nullptr, &jerr);
    jsSubOptions so;
    jsSubOptions_Init(&so);
    so.Stream = o.stream.c_str();
    so.ManualAck = true;
    so.Config.Durable = durable.c_str();
    so.Config.AckPolicy = js_AckExplicit;
    so.Config.AckWait = Nanos(60);
    so.Config.MaxAckPending = 20000;
    if (applied > 0) {
      so.Config.DeliverPolicy = js_DeliverByStartSequence;
      so.Config.OptStartSeq = applied + 1;
    } else {
      so.Config.DeliverPolicy = js_DeliverAll;
    }
    jerr = static_cast<jsErrCode>(0);
    natsStatus s = js_PullSubscribe(&sub, js, o.subject.c_str(), durable.c_str(), nullptr, &so, &jerr);
    if (s != NATS_OK) return Status::Unavailable("cannot consume stream " + o.stream + ": " + NatsText(s, jerr));
    spdlog::info("fleet: node {} consumes {} from message {}", o.node, o.stream, applied + 1);
    return Status::OK();
  }

  // --- the consumer: the stream into the store, in order, once each ---

  struct Message {
    uint64_t seq = 0;
    int64_t time_ns = 0;
    natsMsg* msg = nullptr;
  };

  // Decodes a message into a batch; a message that is no observe batch
  // (a robot publishing something else) is refused the same on every node.
  static Status Decode(const Message& m, ObserveBatch* b) {
    protocol::Request req;
    protocol::DecodeLimits limits;
    const int size = natsMsg_GetDataLength(m.msg);
    ROBOCSE_RETURN_IF_ERROR(
        protocol::DecodeRequest(natsMsg_GetData(m.msg), static_cast<size_t>(std::max(size, 0)), limits, &req));
    if (req.op() != protocol::Op::kObserve) return Status::InvalidArgument("not an observe request");
    const auto& ob = std::get<protocol::ObserveRequest>(req.body);
    b->triples.reserve(ob.triples.size());
    for (const auto& t : ob.triples) b->triples.push_back({t.h, t.r, t.t});
    b->env = ob.env;
    b->source = ob.source;
    b->batch_id = ob.batch_id.value_or("");
    // Nodes fill in `time`; a robot publishing directly may not: the
    // stream's own timestamp is the same on every node.
    b->time_unix_ms = ob.time ? static_cast<int64_t>(std::llround(*ob.time * 1000.0)) : m.time_ns / 1000000;
    b->stream_seq = m.seq;
    return Status::OK();
  }

  static bool Retryable(StatusCode c) {
    return c == StatusCode::kIOError || c == StatusCode::kNotReady || c == StatusCode::kInternal ||
           c == StatusCode::kCorruption;
  }

  // Applies the messages above the store's stream seq, in order, committed
  // together; an error is the store's (I/O), to retry.
  Status Apply(const std::vector<Message>& messages) {
    const uint64_t applied = store->stream_seq();
    std::vector<ObserveBatch> batches;
    std::vector<uint64_t> seqs;
    uint64_t skipped_max = 0, skipped = 0;
    uint64_t next = applied + 1;
    for (const Message& m : messages) {
      if (m.seq < next) continue;
      if (m.seq > next) break;  // never past a gap
      ++next;
      ObserveBatch b;
      if (Status d = Decode(m, &b); !d.ok()) {
        spdlog::warn("fleet: message {} of {} is not a valid observe batch, skipped: {}", m.seq, o.stream,
                     d.ToString());
        skipped_max = std::max(skipped_max, m.seq);
        ++skipped;
        continue;
      }
      batches.push_back(std::move(b));
      seqs.push_back(m.seq);
    }
    std::vector<Result<ObserveResult>> results = store->ObserveMany(batches);
    Seq last = 0;
    Status failed;
    {
      std::lock_guard<std::mutex> l(mu);
      for (size_t i = 0; i < results.size(); ++i) {
        if (results[i].ok()) {
          recent[seqs[i]] = *results[i];
          if (!results[i]->duplicate) last = std::max(last, results[i]->last_seq);
        } else if (Retryable(results[i].status().code())) {
          if (failed.ok()) failed = results[i].status();
        } else {
          // The batch itself is refused (a name too long, ...): the same on
          // every node.
          spdlog::warn("fleet: message {} of {} is refused by the store, skipped: {}", seqs[i], o.stream,
                       results[i].status().ToString());
          skipped_max = std::max(skipped_max, seqs[i]);
          ++skipped;
        }
      }
      while (recent.size() > kRecentResults) recent.erase(recent.begin());
      st.skipped_messages += skipped;
    }
    if (failed.ok() && skipped_max > 0) failed = store->NoteStreamSeq(skipped_max);
    {
      std::lock_guard<std::mutex> l(mu);
      applied_seq = std::max(applied_seq, store->stream_seq());
    }
    cv.notify_all();
    if (last > 0 && hooks.applied) hooks.applied(last);
    return failed;
  }

  void ConsumerLoop() {
    std::vector<Message> messages;
    while (!Stopping()) {
      natsMsgList list{};
      jsErrCode jerr = static_cast<jsErrCode>(0);
      natsStatus s = natsSubscription_Fetch(&list, sub, 512, 500, &jerr);
      if (s == NATS_TIMEOUT) continue;
      if (s != NATS_OK) {
        NoteError("consuming " + o.stream + ": " + NatsText(s, jerr));
        if (Sleep(0.2)) return;
        continue;
      }
      messages.clear();
      for (int i = 0; i < list.Count; ++i) {
        jsMsgMetaData* meta = nullptr;
        if (natsMsg_GetMetaData(&meta, list.Msgs[i]) != NATS_OK) continue;
        messages.push_back({meta->Sequence.Stream, meta->Timestamp, list.Msgs[i]});
        jsMsgMetaData_Destroy(meta);
      }
      // Usually delivered in stream order; a redelivery may repeat an older
      // one, and after a NATS server's loss one may come late. The stream's
      // seqs are dense (no deletes, discard new), and every store must
      // apply them in order: a gap is filled by reading the missing
      // messages by seq before anything after it is applied.
      std::sort(messages.begin(), messages.end(), [](const Message& a, const Message& b) { return a.seq < b.seq; });
      std::vector<natsMsg*> read_by_seq;
      std::vector<Message> ordered;
      bool gap = true;
      for (int attempt = 0; gap && !Stopping(); ++attempt) {
        if (attempt > 0 && Sleep(0.5)) break;
        for (natsMsg* g : read_by_seq) natsMsg_Destroy(g);
        read_by_seq.clear();
        ordered.clear();
        gap = false;
        uint64_t expect = store->stream_seq() + 1;
        for (const Message& m : messages) {
          while (!gap && expect < m.seq) {
            natsMsg* g = nullptr;
            jsErrCode gerr = static_cast<jsErrCode>(0);
            natsStatus gs = js_GetMsg(&g, js, o.stream.c_str(), expect, nullptr, &gerr);
            if (gs != NATS_OK) {
              NoteError("reading message " + std::to_string(expect) + " of " + o.stream + ": " + NatsText(gs, gerr));
              gap = true;  // apply nothing past it; read it again shortly
              break;
            }
            read_by_seq.push_back(g);
            ordered.push_back({expect, natsMsg_GetTime(g), g});
            ++expect;
          }
          if (gap) break;
          if (m.seq >= expect) {
            ordered.push_back(m);
            expect = m.seq + 1;
          }
        }
      }
      if (gap) {  // stopping
        for (natsMsg* g : read_by_seq) natsMsg_Destroy(g);
        natsMsgList_Destroy(&list);
        return;
      }
      for (;;) {
        Status a = Apply(ordered);
        if (a.ok()) break;
        spdlog::error("fleet: cannot apply messages to the store: {}; retrying", a.ToString());
        NoteError("applying messages: " + a.ToString());
        if (Sleep(1.0)) {
          natsMsgList_Destroy(&list);
          return;
        }
      }
      for (const Message& m : messages) (void)natsMsg_Ack(m.msg, nullptr);
      for (natsMsg* g : read_by_seq) natsMsg_Destroy(g);
      natsMsgList_Destroy(&list);
    }
  }

  // --- the lease and the versions ---

  bool LeaseFresh() const {
    return is_trainer.load() && NowMs() - lease_ok_ms.load() < Millis(o.lease_seconds);
  }

  // The reserved ceiling and its revision (0, 0 when none).
  Status ReadReserved(uint64_t* value, uint64_t* rev) {
    kvEntry* e = nullptr;
    natsStatus s = kvStore_Get(&e, versions_kv, kReservedKey);
    if (s == NATS_NOT_FOUND) {
      *value = 0;
      *rev = 0;
      return Status::OK();
    }
    if (s != NATS_OK) return Status::Unavailable("reading the reserved versions: " + NatsText(s));
    *value = std::strtoull(kvEntry_ValueString(e), nullptr, 10);
    *rev = kvEntry_Revision(e);
    kvEntry_Destroy(e);
    return Status::OK();
  }

  // The version guard: `v` may be served by this node.
  Status Reserve(uint64_t v) {
    if (!is_trainer.load()) {
      std::string holder;
      {
        std::lock_guard<std::mutex> l(mu);
        holder = st.lease_holder;
      }
      return Status::NotReady("this node does not hold the fleet's trainer lease" +
                              (holder.empty() ? std::string() : " (node " + holder + " does)") +
                              ": only the trainer publishes new versions");
    }
    if (!LeaseFresh()) return Status::Unavailable("the trainer lease could not be refreshed in time");
    std::lock_guard<std::mutex> l(reserve_mu);
    if (v <= reserved) return Status::OK();
    const uint64_t ceiling = v + kReserveBlock - 1;
    const std::string text = std::to_string(ceiling);
    uint64_t rev = 0;
    natsStatus s = reserved_rev == 0 ? kvStore_CreateString(&rev, versions_kv, kReservedKey, text.c_str())
                                     : kvStore_UpdateString(&rev, versions_kv, kReservedKey, text.c_str(), reserved_rev);
    if (s != NATS_OK) {
      return Status::Unavailable("cannot reserve snapshot versions up to " + text + ": " + NatsText(s) +
                                 " (another node may have taken the trainer lease)");
    }
    reserved = ceiling;
    reserved_rev = rev;
    return Status::OK();
  }

  void StepDown(const std::string& why) {
    if (!is_trainer.exchange(false)) return;
    spdlog::warn("fleet: node {} gives up the trainer lease: {}", o.node, why);
    if (hooks.role) hooks.role(false);
  }

  void TryTake() {
    uint64_t rev = 0;
    natsStatus s = kvStore_CreateString(&rev, lease_kv, kLeaseKey, o.node.c_str());
    if (s != NATS_OK) {
      kvEntry* e = nullptr;
      std::string holder;
      if (kvStore_Get(&e, lease_kv, kLeaseKey) == NATS_OK) {
        holder = kvEntry_ValueString(e);
        kvEntry_Destroy(e);
      }
      std::lock_guard<std::mutex> l(mu);
      st.lease_holder = holder;
      return;
    }
    lease_rev = rev;
    lease_ok_ms = NowMs();
    uint64_t value = 0, vrev = 0;
    if (Status r = ReadReserved(&value, &vrev); !r.ok()) {
      // Without the reservation the versions are unknown: give it back.
      spdlog::warn("fleet: took the trainer lease but {}; releasing it", r.message());
      (void)kvStore_Delete(lease_kv, kLeaseKey);
      return;
    }
    {
      std::lock_guard<std::mutex> l(reserve_mu);
      reserved = value;
      reserved_rev = vrev;
    }
    // Every version any trainer may have served is at most `value`.
    publisher->RaiseVersions(value);
    is_trainer = true;
    {
      std::lock_guard<std::mutex> l(mu);
      st.lease_holder = o.node;
      ++st.takeovers;
    }
    spdlog::info("fleet: node {} holds the trainer lease; versions from {}", o.node, value + 1);
    if (hooks.role) hooks.role(true);
  }

  void Refresh() {
    uint64_t rev = 0;
    natsStatus s = kvStore_UpdateString(&rev, lease_kv, kLeaseKey, o.node.c_str(), lease_rev);
    if (s == NATS_OK) {
      lease_rev = rev;
      lease_ok_ms = NowMs();
      return;
    }
    // A wrong revision means the lease lapsed and another node (or none)
    // holds it now; any other failure is NATS out of reach, which lets
    // the lease lapse after lease_seconds.
    const bool lost = NowMs() - lease_ok_ms.load() >= Millis(o.lease_seconds);
    if (lost || s == NATS_ERR) StepDown("refreshing it failed: " + NatsText(s));
  }

  void LeaseLoop() {
    while (!Stopping()) {
      if (is_trainer.load()) {
        Refresh();
      } else {
        TryTake();
      }
      if (Sleep(o.lease_seconds / 3)) break;
    }
    if (is_trainer.load()) {
      // The trainer stops (publishing its last state) while the lease and
      // its versions are still this node's; then the lease is given back.
      spdlog::info("fleet: node {} stops training and gives back the trainer lease", o.node);
      if (hooks.role) hooks.role(false);
      is_trainer = false;
      (void)kvStore_Delete(lease_kv, kLeaseKey);
    }
  }

  // --- announcements: the trainer's newest version; followers install it ---

  struct Announcement {
    uint64_t version = 0;
    std::string node, endpoint, server_key;
    uint64_t revision = 0;
  };

  Result<std::optional<Announcement>> ReadLatest() {
    kvEntry* e = nullptr;
    natsStatus s = kvStore_Get(&e, versions_kv, kLatestKey);
    if (s == NATS_NOT_FOUND) return std::optional<Announcement>();
    if (s != NATS_OK) return Status::Unavailable("reading the announced version: " + NatsText(s));
    Announcement a;
    a.revision = kvEntry_Revision(e);
    json j = json::parse(std::string(static_cast<const char*>(kvEntry_Value(e)), kvEntry_ValueLen(e)), nullptr,
                         false);
    kvEntry_Destroy(e);
    if (j.is_discarded() || !j.is_object() || !j.contains("version") || !j["version"].is_number_unsigned()) {
      return Status::Corruption("the announced version is not a robocse announcement");
    }
    a.version = j["version"].get<uint64_t>();
    a.node = j.value("node", "");
    a.endpoint = j.value("endpoint", "");
    a.server_key = j.value("curve_server_key", "");
    return std::optional<Announcement>(a);
  }

  void Announce() {
    std::shared_ptr<const Snapshot> latest = publisher->Latest();
    if (!latest || latest->meta().version <= announced) return;
    if (SecondsSince(last_announce) < o.announce_every_seconds) return;
    auto current = ReadLatest();
    if (!current.ok()) {
      NoteError(current.status().message());
      return;
    }
    const uint64_t v = latest->meta().version;
    if (*current && (*current)->version >= v) {
      announced = v;
      return;
    }
    json j = {{"version", v},
              {"node", o.node},
              {"endpoint", o.advertise},
              {"curve_server_key", o.curve_server_key},
              {"trained_through_seq", latest->meta().trained_through_seq}};
    const std::string text = j.dump();
    uint64_t rev = 0;
    natsStatus s = *current ? kvStore_Update(&rev, versions_kv, kLatestKey, text.data(), static_cast<int>(text.size()),
                                             (*current)->revision)
                            : kvStore_Create(&rev, versions_kv, kLatestKey, text.data(), static_cast<int>(text.size()));
    if (s != NATS_OK) {
      NoteError("announcing version " + std::to_string(v) + ": " + NatsText(s));
      return;
    }
    announced = v;
    last_announce = Clock::now();
    std::lock_guard<std::mutex> l(mu);
    st.announced_version = v;
  }

  Status Install(const Announcement& a) {
    if (a.endpoint.empty()) return Status::InvalidArgument("the announcement names no endpoint");
    ClientOptions co;
    co.endpoint = a.endpoint;
    co.timeout_ms = 30000;
    co.retries = 0;
    if (!o.curve_public_key.empty()) {
      co.curve_server_key = a.server_key.empty() ? o.curve_server_key : a.server_key;
      co.curve_public_key = o.curve_public_key;
      co.curve_secret_key = o.curve_secret_key;
    }
    ROBOCSE_ASSIGN_OR_RETURN(std::unique_ptr<Client> client, Client::Create(co));
    ROBOCSE_ASSIGN_OR_RETURN(protocol::ExportReply reply, client->Export(a.version));
    ROBOCSE_ASSIGN_OR_RETURN(std::shared_ptr<const Snapshot> snap, DecodeSnapshot(reply.data));
    if (snap->meta().version != a.version) {
      return Status::Corruption("node " + a.node + " sent version " + std::to_string(snap->meta().version) +
                                " for version " + std::to_string(a.version));
    }
    // A version is the same bytes on every node.
    if (EncodeSnapshot(*snap) != reply.data) {
      return Status::Corruption("version " + std::to_string(a.version) + " does not encode to the bytes received");
    }
    ROBOCSE_RETURN_IF_ERROR(publisher->Install(std::move(snap)));
    std::lock_guard<std::mutex> l(mu);
    ++st.installed;
    return Status::OK();
  }

  // Followers' "installed.NODE" keys: "VERSION UNIX_MS", rewritten every
  // second; the trainer caps what it serves at the newest fresh one.
  void ReportInstalled() {
    std::shared_ptr<const Snapshot> latest = publisher->Latest();
    if (!latest || (latest->meta().version == reported && SecondsSince(last_report) < 1.0)) return;
    const int64_t now = std::chrono::duration_cast<std::chrono::milliseconds>(
                            std::chrono::system_clock::now().time_since_epoch())
                            .count();
    const std::string text = std::to_string(latest->meta().version) + " " + std::to_string(now);
    uint64_t rev = 0;
    if (kvStore_PutString(&rev, versions_kv, ("installed." + o.node).c_str(), text.c_str()) == NATS_OK) {
      last_report = Clock::now();
      reported = latest->meta().version;
    }
  }

  void ReadCap() {
    kvKeysList keys{};
    std::optional<uint64_t> best;
    kvWatchOptions wo;
    kvWatchOptions_Init(&wo);
    wo.Timeout = 1000;
    if (kvStore_Keys(&keys, versions_kv, &wo) == NATS_OK) {
      const int64_t now = std::chrono::duration_cast<std::chrono::milliseconds>(
                              std::chrono::system_clock::now().time_since_epoch())
                              .count();
      for (int i = 0; i < keys.Count; ++i) {
        const std::string key = keys.Keys[i];
        if (key.rfind("installed.", 0) != 0 || key == "installed." + o.node) continue;
        kvEntry* e = nullptr;
        if (kvStore_Get(&e, versions_kv, key.c_str()) != NATS_OK) continue;
        unsigned long long v = 0;
        long long at = 0;
        if (std::sscanf(kvEntry_ValueString(e), "%llu %lld", &v, &at) == 2 && now - at < Millis(3 * o.lease_seconds)) {
          best = std::max<uint64_t>(best.value_or(0), v);
        }
        kvEntry_Destroy(e);
      }
      kvKeysList_Destroy(&keys);
    }
    std::lock_guard<std::mutex> l(mu);
    cap = best;
  }

  void FollowerLoop() {
    while (!Sleep(o.poll_seconds)) {
      if (is_trainer.load()) {
        Announce();
        ReadCap();
        continue;
      }
      {
        std::lock_guard<std::mutex> l(mu);
        cap.reset();
      }
      ReportInstalled();
      auto a = ReadLatest();
      if (!a.ok()) {
        NoteError(a.status().message());
        continue;
      }
      if (!*a) continue;
      {
        std::lock_guard<std::mutex> l(mu);
        st.announced_version = std::max(st.announced_version, (*a)->version);
      }
      std::shared_ptr<const Snapshot> latest = publisher->Latest();
      if ((latest && latest->meta().version >= (*a)->version) || (*a)->node == o.node) continue;
      if (Status s = Install(**a); !s.ok()) {
        // A version the trainer no longer retains is followed by a newer one.
        NoteError("installing version " + std::to_string((*a)->version) + " from " + (*a)->node + ": " + s.ToString());
        spdlog::warn("fleet: cannot install version {} from node {}: {}", (*a)->version, (*a)->node, s.ToString());
      }
    }
  }
};

std::string Fleet::MessageId(const std::string& source, const std::string& batch_id) {
  if (batch_id.empty()) return "";
  return std::to_string(source.size()) + ":" + source + batch_id;
}

Fleet::Fleet(std::unique_ptr<Impl> impl) : impl_(std::move(impl)) {}

Fleet::~Fleet() { Stop(); }

Result<std::unique_ptr<Fleet>> Fleet::Start(const FleetOptions& options, Store* store, Publisher* publisher,
                                            Hooks hooks) {
  if (options.servers.empty()) return Status::InvalidArgument("fleet mode needs at least one NATS server");
  if (options.node.empty()) return Status::InvalidArgument("fleet mode needs a node name");
  for (char c : options.node) {
    if (!std::isalnum(static_cast<unsigned char>(c)) && c != '-' && c != '_') {
      return Status::InvalidArgument("the node name '" + options.node +
                                     "' may hold only letters, digits, '-' and '_'");
    }
  }
  if (options.advertise.empty() || options.advertise.find('*') != std::string::npos) {
    return Status::InvalidArgument("fleet mode needs the endpoint other nodes reach this one at (--advertise)");
  }
  if (options.replicas < 1 || options.replicas > 5) return Status::InvalidArgument("replicas must be in 1..5");
  if (!(options.lease_seconds >= 0.5)) return Status::InvalidArgument("the lease must last at least 0.5 s");
  if (!(options.publish_timeout_seconds > 0)) return Status::InvalidArgument("the publish timeout must be positive");
  auto impl = std::make_unique<Impl>();
  impl->o = options;
  impl->store = store;
  impl->publisher = publisher;
  impl->hooks = std::move(hooks);
  impl->st.node = options.node;
  impl->applied_seq = store->stream_seq();
  ROBOCSE_RETURN_IF_ERROR(impl->Connect());
  ROBOCSE_RETURN_IF_ERROR(impl->EnsureStream());
  ROBOCSE_RETURN_IF_ERROR(
      impl->EnsureBucket(options.bucket_prefix + "_lease", options.lease_seconds, &impl->lease_kv));
  ROBOCSE_RETURN_IF_ERROR(impl->EnsureBucket(options.bucket_prefix + "_versions", 0, &impl->versions_kv));
  ROBOCSE_RETURN_IF_ERROR(impl->Subscribe());
  Impl* p = impl.get();
  publisher->SetVersionGuard([p](uint64_t v) { return p->Reserve(v); });
  impl->consumer_thread = std::thread([p] { p->ConsumerLoop(); });
  impl->lease_thread = std::thread([p] { p->LeaseLoop(); });
  impl->follower_thread = std::thread([p] { p->FollowerLoop(); });
  return std::unique_ptr<Fleet>(new Fleet(std::move(impl)));
}

void Fleet::Stop() {
  if (!impl_) return;
  {
    std::lock_guard<std::mutex> l(impl_->mu);
    if (impl_->stopping) return;
    impl_->stopping = true;
  }
  impl_->cv.notify_all();
  for (std::thread* t : {&impl_->consumer_thread, &impl_->lease_thread, &impl_->follower_thread}) {
    if (t->joinable()) t->join();
  }
  impl_->publisher->SetVersionGuard([](uint64_t) { return Status::NotReady("the fleet connection is closed"); });
  impl_->Close();
}

bool Fleet::trainer() const { return impl_->is_trainer.load(); }

std::optional<uint64_t> Fleet::ServeCap() const {
  if (!impl_->is_trainer.load()) return std::nullopt;
  std::lock_guard<std::mutex> l(impl_->mu);
  return impl_->cap;
}

FleetStats Fleet::Stats() const {
  FleetStats s;
  {
    std::lock_guard<std::mutex> l(impl_->mu);
    s = impl_->st;
  }
  s.trainer = impl_->is_trainer.load();
  s.applied_stream_seq = impl_->store->stream_seq();
  s.connected = impl_->nc && natsConnection_Status(impl_->nc) == NATS_CONN_STATUS_CONNECTED;
  return s;
}

Result<protocol::ObserveReply> Fleet::Observe(const protocol::ObserveRequest& request) {
  Impl& m = *impl_;
  protocol::ObserveRequest req = request;
  if (!req.time) {
    req.time = std::chrono::duration<double>(std::chrono::system_clock::now().time_since_epoch()).count();
  }
  const std::string payload = protocol::EncodeRequest(protocol::Request{{}, req});
  const std::string id = MessageId(req.source, req.batch_id.value_or(""));
  jsPubOptions po;
  jsPubOptions_Init(&po);
  po.MaxWait = Millis(m.o.publish_timeout_seconds);
  po.ExpectStream = m.o.stream.c_str();
  if (!id.empty()) po.MsgId = id.c_str();
  jsPubAck* ack = nullptr;
  jsErrCode jerr = static_cast<jsErrCode>(0);
  natsStatus s = js_Publish(&ack, m.js, m.o.subject.c_str(), payload.data(), static_cast<int>(payload.size()), &po,
                            &jerr);
  if (s != NATS_OK) {
    std::string why;
    if (jerr == JSStreamStoreFailedErr || jerr == JSStreamMessageExceedsMaximumErr) {
      why = "the replicated log refused it (full, or over its limits): " + NatsText(s, jerr);
    } else if (s == NATS_TIMEOUT || s == NATS_NO_RESPONDERS) {
      why = "the replicated log did not acknowledge it within " + std::to_string(m.o.publish_timeout_seconds) +
            " s (NATS out of reach or without a quorum): " + NatsText(s, jerr);
    } else {
      why = "the replicated log did not take it: " + NatsText(s, jerr);
    }
    {
      std::lock_guard<std::mutex> l(m.mu);
      ++m.st.publish_errors;
      m.st.last_error = why;
    }
    return Status::Unavailable("observe: " + why + "; nothing was acknowledged: resend the batch with the same "
                               "batch_id (it is stored once)");
  }
  const uint64_t seq = ack->Sequence;
  const bool duplicate = ack->Duplicate;
  jsPubAck_Destroy(ack);
  {
    std::lock_guard<std::mutex> l(m.mu);
    m.st.stream_last_seq = std::max(m.st.stream_last_seq, seq);
  }
  std::optional<ObserveResult> result;
  {
    std::unique_lock<std::mutex> l(m.mu);
    const bool applied = m.cv.wait_for(l, std::chrono::duration<double>(m.o.publish_timeout_seconds), [&] {
      return m.stopping || m.applied_seq >= seq;
    });
    if (!applied || m.applied_seq < seq) {
      return Status::Unavailable("observe: the batch is in the replicated log (message " + std::to_string(seq) +
                                 ") but this node has not applied it yet; resend it with the same batch_id to "
                                 "learn its seq");
    }
    if (auto it = m.recent.find(seq); it != m.recent.end()) result = it->second;
  }
  if (!result && req.batch_id) {
    Result<std::optional<ObserveResult>> found = m.store->FindBatch(req.source, *req.batch_id);
    if (!found.ok()) return found.status();
    result = *found;
  }
  if (!result) {
    // Applied, but skipped as invalid, or its figures are gone.
    return Status::InvalidArgument("observe: the replicated log's message " + std::to_string(seq) +
                                   " was not stored as a batch (see the daemon's log)");
  }
  protocol::ObserveReply r;
  r.accepted = result->accepted;
  r.seq = result->last_seq;
  r.duplicate = duplicate || result->duplicate;
  return r;
}

}  // namespace robocse
