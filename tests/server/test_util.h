// Helpers of the server tests: a temp folder, a real store, a server on an
// ephemeral loopback port, raw ZeroMQ clients and msgpack reply readers.
#pragma once

#include <stdlib.h>

#include <catch2/catch.hpp>
#include <chrono>
#include <filesystem>
#include <memory>
#include <msgpack.hpp>
#include <optional>
#include <string>
#include <vector>
#include <zmq.hpp>
#include <zmq_addon.hpp>

#include "harness/raw_client.h"
#include "robocse/model.h"
#include "robocse/protocol.h"
#include "robocse/server.h"
#include "robocse/snapshot.h"
#include "robocse/store.h"

#include "temp_dir.h"

namespace robocse::testing {

// A msgpack message built with a packer, the way any client builds one.
struct Msg {
  msgpack::sbuffer buf;
  msgpack::packer<msgpack::sbuffer> pk{buf};
  Msg& Map(uint32_t n) { pk.pack_map(n); return *this; }
  Msg& Array(uint32_t n) { pk.pack_array(n); return *this; }
  Msg& S(std::string_view s) {
    pk.pack_str(static_cast<uint32_t>(s.size()));
    pk.pack_str_body(s.data(), static_cast<uint32_t>(s.size()));
    return *this;
  }
  Msg& U(uint64_t x) { pk.pack_uint64(x); return *this; }
  Msg& B(bool b) { if (b) pk.pack_true(); else pk.pack_false(); return *this; }
  Msg& Bin(std::string_view s) {
    pk.pack_bin(static_cast<uint32_t>(s.size()));
    pk.pack_bin_body(s.data(), static_cast<uint32_t>(s.size()));
    return *this;
  }
  Msg& Triple(std::string_view h, std::string_view r, std::string_view t) { return Array(3).S(h).S(r).S(t); }
  std::string str() const { return std::string(buf.data(), buf.size()); }
};

// A decoded reply map.
class Reply {
 public:
  explicit Reply(const std::string& bytes) : oh_(msgpack::unpack(bytes.data(), bytes.size())) {
    REQUIRE(oh_.get().type == msgpack::type::MAP);
  }
  const msgpack::object& root() const { return oh_.get(); }
  bool ok() const { return Get("ok")->via.boolean; }
  const msgpack::object* Get(std::string_view key) const { return Find(root(), key); }
  std::string Str(std::string_view key) const { return StrOf(Get(key)); }
  uint64_t U(std::string_view key) const {
    const auto* o = Get(key);
    REQUIRE(o);
    REQUIRE(o->type == msgpack::type::POSITIVE_INTEGER);
    return o->via.u64;
  }
  std::string code() const {
    const auto* e = Get("error");
    REQUIRE(e);
    return StrOf(Find(*e, "code"));
  }
  std::string message() const {
    const auto* e = Get("error");
    REQUIRE(e);
    return StrOf(Find(*e, "message"));
  }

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
  static std::string StrOf(const msgpack::object* o) {
    REQUIRE(o);
    REQUIRE(o->type == msgpack::type::STR);
    return std::string(o->via.str.ptr, o->via.str.size);
  }

 private:
  msgpack::object_handle oh_;
};

// A raw client (harness::RawClient, tools/harness/raw_client.h) on its own
// context, with Catch2 checks on what comes back.
class RawClient {
 public:
  using Kind = harness::RawClient::Kind;
  RawClient(const std::string& endpoint, Kind kind = Kind::kReq) : client_(&ctx_, endpoint, kind) {}

  void Send(const std::string& bytes) { client_.Send(bytes); }
  void SendFrames(const std::vector<std::string>& frames) { client_.SendFrames(frames); }

  // The reply's frames, or nullopt after `timeout_ms`.
  std::optional<std::vector<std::string>> RecvFrames(int timeout_ms = 5000) { return client_.RecvFrames(timeout_ms); }

  // The reply's frame after any delimiter, or nullopt after `timeout_ms`.
  std::optional<std::string> Recv(int timeout_ms = 5000) {
    auto frames = RecvFrames(timeout_ms);
    if (!frames) return std::nullopt;
    if (client_.kind() == Kind::kDealerWithDelimiter) {
      REQUIRE(frames->size() == 2);
      REQUIRE((*frames)[0].empty());
      return (*frames)[1];
    }
    REQUIRE(frames->size() == 1);
    return (*frames)[0];
  }

  // Sends and waits for the reply; fails the test on a timeout.
  Reply Call(const std::string& bytes, int timeout_ms = 10000) {
    Send(bytes);
    auto r = Recv(timeout_ms);
    REQUIRE(r.has_value());
    return Reply(*r);
  }
  Reply Call(const protocol::Request& req, int timeout_ms = 10000) {
    return Call(protocol::EncodeRequest(req), timeout_ms);
  }

 private:
  zmq::context_t ctx_;
  harness::RawClient client_;
};

inline protocol::Request Req(protocol::RequestBody body) {
  protocol::Request r;
  r.body = std::move(body);
  return r;
}

inline protocol::QueryRequest TailQuery(std::string h, std::string r, uint32_t k = 10) {
  protocol::QueryRequest q;
  q.h = std::move(h);
  q.r = std::move(r);
  q.missing = protocol::Slot::kTail;
  q.k = k;
  return q;
}

inline protocol::ObserveRequest Observation(std::vector<protocol::NamedTriple> triples, std::string source = {},
                                            std::optional<std::string> batch_id = {}) {
  protocol::ObserveRequest o;
  o.triples = std::move(triples);
  o.source = std::move(source);
  o.batch_id = std::move(batch_id);
  return o;
}

// A household of triples to observe.
inline std::vector<protocol::NamedTriple> Household() {
  return {{"mug", "atLocation", "kitchen"},     {"mug", "hasMaterial", "ceramic"},
          {"mug", "hasAffordance", "fill"},     {"plate", "atLocation", "kitchen"},
          {"plate", "hasMaterial", "ceramic"},  {"book", "atLocation", "shelf"},
          {"book", "hasMaterial", "paper"},     {"pillow", "atLocation", "bedroom"},
          {"pillow", "hasAffordance", "sleep"}, {"knife", "hasAffordance", "cut"},
          {"knife", "atLocation", "kitchen"},   {"knife", "hasMaterial", "metal"}};
}

// A snapshot of a randomly initialised model over the store's current
// vocabularies (dimension 8), trained through the store's last seq.
inline std::shared_ptr<const Snapshot> MakeSnapshot(const Store& store, uint64_t seed, uint32_t dim = 8,
                                                   bool reciprocal = false) {
  ModelOptions mo;
  mo.dim = dim;
  mo.init_scale = 1.0f;
  mo.reciprocal = reciprocal;
  Vocabulary entities = store.Entities();
  Vocabulary relations = store.Relations();
  Result<Model> m = Model::Create(mo, entities.size(), relations.size(), seed);
  REQUIRE(m.ok());
  SnapshotMeta meta;
  meta.created_unix_ms = 1700000000000 + static_cast<int64_t>(seed);
  meta.trained_through_seq = store.last_seq();
  meta.training_steps = seed * 100;
  return std::make_shared<const Snapshot>(meta, std::move(entities), std::move(relations), std::move(*m));
}

// A store in a temp folder with a server over it on an ephemeral port.
class Daemon {
 public:
  explicit Daemon(ServerOptions options = {}) : options_(std::move(options)) {
    options_.bind = "tcp://127.0.0.1:*";
    Open();
  }
  ~Daemon() { Close(); }

  void Open() {
    auto st = Store::Open(dir_.path(), StoreOptions{});
    REQUIRE(st.ok());
    store_ = std::move(*st);
    auto sv = Server::Start(options_, store_.get());
    if (!sv.ok()) FAIL(sv.status().ToString());
    server_ = std::move(*sv);
  }
  void Close() {
    server_.reset();
    store_.reset();
  }
  void Restart() {
    Close();
    Open();
  }

  Store& store() { return *store_; }
  Server& server() { return *server_; }
  const std::string& endpoint() const { return server_->endpoint(); }

 private:
  TempDir dir_;
  ServerOptions options_;
  std::unique_ptr<Store> store_;
  std::unique_ptr<Server> server_;
};

}  // namespace robocse::testing
