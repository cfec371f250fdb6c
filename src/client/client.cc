#include "robocse/client.h"

#include <fcntl.h>
#include <sys/stat.h>
#include <unistd.h>

#include <algorithm>
#include <cerrno>
#include <chrono>
#include <cmath>
#include <cstring>
#include <fstream>
#include <msgpack.hpp>
#include <random>
#include <zmq.hpp>

namespace robocse {

using msgpack::object;
namespace type = msgpack::type;

namespace {

// Limits on what a reply of `bytes` bytes may hold: generous (an export
// carries a whole snapshot file), but bounded so a hostile peer cannot make
// us allocate without end. Every element of an array or map takes at least
// one byte, so a count above the bytes of the reply is a lie; capping the
// limits there keeps what the unpacker allocates up front proportional to
// the reply.
msgpack::unpack_limit ReplyLimits(size_t bytes) {
  return msgpack::unpack_limit(/*array=*/std::min<size_t>(size_t{1} << 26, bytes),
                               /*map=*/std::min<size_t>(size_t{1} << 16, bytes / 2), /*str=*/1u << 20,
                               /*bin=*/0xffffffffu, /*ext=*/0, /*depth=*/16);
}

// The value under `key` in map `m`, or nullptr.
const object* Field(const object& m, std::string_view key) {
  if (m.type != type::MAP) return nullptr;
  for (uint32_t i = 0; i < m.via.map.size; ++i) {
    const auto& kv = m.via.map.ptr[i];
    if (kv.key.type == type::STR && std::string_view(kv.key.via.str.ptr, kv.key.via.str.size) == key) {
      return &kv.val;
    }
  }
  return nullptr;
}

Status Malformed(std::string_view what) {
  return Status::Internal("malformed reply from the daemon: " + std::string(what));
}

Status GetUint(const object& m, std::string_view key, uint64_t* out) {
  const object* v = Field(m, key);
  if (!v || v->type != type::POSITIVE_INTEGER) return Malformed(std::string(key) + " is not an unsigned integer");
  *out = v->via.u64;
  return Status::OK();
}

Status GetOptUint(const object& m, std::string_view key, std::optional<uint64_t>* out) {
  const object* v = Field(m, key);
  if (!v || v->type == type::NIL) {
    out->reset();
    return Status::OK();
  }
  if (v->type != type::POSITIVE_INTEGER) return Malformed(std::string(key) + " is not an unsigned integer");
  *out = v->via.u64;
  return Status::OK();
}

bool AsDouble(const object& v, double* out) {
  switch (v.type) {
    case type::FLOAT32:
    case type::FLOAT64: *out = v.via.f64; return true;
    case type::POSITIVE_INTEGER: *out = static_cast<double>(v.via.u64); return true;
    case type::NEGATIVE_INTEGER: *out = static_cast<double>(v.via.i64); return true;
    default: return false;
  }
}

Status GetString(const object& m, std::string_view key, std::string* out) {
  const object* v = Field(m, key);
  if (!v || v->type != type::STR) return Malformed(std::string(key) + " is not a string");
  out->assign(v->via.str.ptr, v->via.str.size);
  return Status::OK();
}

std::string DefaultSource() {
  char host[256] = {};
  if (gethostname(host, sizeof(host) - 1) != 0) host[0] = '\0';
  return std::string(host[0] ? host : "client") + "-" + std::to_string(getpid());
}

// Waits up to `timeout_ms` for `item`'s socket to become readable. A signal
// delivered while waiting (EINTR) does not end the wait early: it goes on
// until the deadline, so a caller's signal handler never reads as a daemon
// that did not answer.
void PollFor(zmq::pollitem_t* item, int timeout_ms) {
  const auto deadline = std::chrono::steady_clock::now() + std::chrono::milliseconds(timeout_ms);
  while (true) {
    const auto left =
        std::chrono::duration_cast<std::chrono::milliseconds>(deadline - std::chrono::steady_clock::now());
    try {
      zmq::poll(item, 1, std::max(left, std::chrono::milliseconds(0)));
      return;
    } catch (const zmq::error_t& e) {
      if (e.num() != EINTR) throw;
    }
  }
}

}  // namespace

Status LoadClientKeyFile(const std::string& path, ClientOptions* options) {
  ROBOCSE_ASSIGN_OR_RETURN(CurveKeyPair keys, ReadCurveKeyPairFile(path));
  options->curve_public_key = keys.public_key;
  options->curve_secret_key = keys.secret_key;
  return Status::OK();
}

Result<std::string> WriteNewKeyFile(const std::string& path, bool overwrite) {
  char public_key[41], secret_key[41];
  if (zmq_curve_keypair(public_key, secret_key) != 0) {
    return Status::Internal(std::string("cannot make a CURVE key pair: ") + zmq_strerror(zmq_errno()));
  }
  const int flags = O_WRONLY | O_CREAT | (overwrite ? O_TRUNC : O_EXCL);
  const int fd = open(path.c_str(), flags, 0600);
  if (fd < 0) {
    if (errno == EEXIST) return Status::InvalidArgument(path + " exists; keep it or pass --force to replace it");
    return Status::IOError("cannot create " + path + ": " + std::strerror(errno));
  }
  // An overwritten file keeps its mode; make it private before writing.
  if (fchmod(fd, 0600) != 0) {
    const int e = errno;
    close(fd);
    return Status::IOError("cannot chmod " + path + ": " + std::strerror(e));
  }
  const std::string text = std::string("# robocse CURVE key pair (Z85). Keep this file private;\n") +
                           "# share only the public key.\npublic: " + public_key + "\nsecret: " + secret_key + "\n";
  size_t done = 0;
  while (done < text.size()) {
    const ssize_t w = write(fd, text.data() + done, text.size() - done);
    if (w < 0 && errno == EINTR) continue;
    if (w <= 0) {
      const int e = errno;
      close(fd);
      return Status::IOError("cannot write " + path + ": " + std::strerror(e));
    }
    done += static_cast<size_t>(w);
  }
  if (fsync(fd) != 0 || close(fd) != 0) return Status::IOError("cannot write " + path + ": " + std::strerror(errno));
  return std::string(public_key);
}

struct Client::Impl {
  zmq::context_t context{1};
  std::unique_ptr<zmq::socket_t> socket;
  uint64_t next_id = 1;
  std::string batch_prefix;
  uint64_t next_batch = 1;

  void Connect(const ClientOptions& o) {
    socket = std::make_unique<zmq::socket_t>(context, zmq::socket_type::req);
    socket->set(zmq::sockopt::linger, 0);
    if (!o.curve_server_key.empty()) {
      socket->set(zmq::sockopt::curve_serverkey, o.curve_server_key);
      socket->set(zmq::sockopt::curve_publickey, o.curve_public_key);
      socket->set(zmq::sockopt::curve_secretkey, o.curve_secret_key);
    }
    socket->connect(o.endpoint);
  }
};

Result<std::unique_ptr<Client>> Client::Create(const ClientOptions& options) {
  if (options.endpoint.empty()) return Status::InvalidArgument("the endpoint is empty");
  if (options.timeout_ms <= 0) return Status::InvalidArgument("the timeout must be positive");
  if (options.retries < 0) return Status::InvalidArgument("retries must not be negative");
  if (!options.curve_server_key.empty()) {
    if (!IsZ85Key(options.curve_server_key)) {
      return Status::InvalidArgument("the server key must be a 40-character Z85 CURVE public key");
    }
    if (!IsZ85Key(options.curve_public_key) || !IsZ85Key(options.curve_secret_key)) {
      return Status::InvalidArgument("a CURVE connection needs this client's key pair (robocse keygen; --key-file)");
    }
  }
  return std::unique_ptr<Client>(new Client(options));
}

Client::Client(const ClientOptions& options) : options_(options), impl_(std::make_unique<Impl>()) {
  if (options_.source.empty()) options_.source = DefaultSource();
  std::random_device rd;
  std::mt19937_64 rng((uint64_t{rd()} << 32) ^ rd() ^
                      static_cast<uint64_t>(std::chrono::steady_clock::now().time_since_epoch().count()));
  char prefix[17];
  std::snprintf(prefix, sizeof(prefix), "%016llx", static_cast<unsigned long long>(rng()));
  impl_->batch_prefix = prefix;
}

Client::~Client() = default;

Result<RawReply> Client::Call(const protocol::Request& request_in) {
  protocol::Request request = request_in;
  uint64_t id = impl_->next_id++;
  msgpack::sbuffer id_buf;
  msgpack::pack(id_buf, id);
  request.id.assign(id_buf.data(), id_buf.size());
  const std::string payload = protocol::EncodeRequest(request);

  const int attempts = options_.retries + 1;
  try {
    for (int attempt = 0; attempt < attempts; ++attempt) {
      if (!impl_->socket) impl_->Connect(options_);
      impl_->socket->send(zmq::buffer(payload), zmq::send_flags::none);
      zmq::pollitem_t item{impl_->socket->handle(), 0, ZMQ_POLLIN, 0};
      PollFor(&item, options_.timeout_ms);
      if (!(item.revents & ZMQ_POLLIN)) {
        // Lazy Pirate: a REQ socket that lost its reply is stuck; start over.
        impl_->socket.reset();
        continue;
      }
      zmq::message_t msg;
      if (!impl_->socket->recv(msg, zmq::recv_flags::none)) {
        impl_->socket.reset();
        continue;
      }
      RawReply raw{std::string(static_cast<const char*>(msg.data()), msg.size())};
      msgpack::object_handle oh;
      try {
        oh = msgpack::unpack(raw.bytes.data(), raw.bytes.size(), nullptr, nullptr, ReplyLimits(raw.bytes.size()));
      } catch (const std::exception& e) {
        return Malformed(std::string("not msgpack: ") + e.what());
      }
      const object& m = oh.get();
      if (m.type != type::MAP) return Malformed("not a map");
      const object* rid = Field(m, "id");
      if (rid && !(rid->type == type::POSITIVE_INTEGER && rid->via.u64 == id)) {
        return Malformed("the reply's id does not match the request's");
      }
      const object* ok = Field(m, "ok");
      if (!ok || ok->type != type::BOOLEAN) return Malformed("no ok field");
      if (ok->via.boolean) return raw;
      const object* err = Field(m, "error");
      std::string code, message;
      if (!err || !GetString(*err, "code", &code).ok() || !GetString(*err, "message", &message).ok()) {
        return Malformed("an error reply without error.code and error.message");
      }
      auto sc = Status::FromWireCode(code);
      if (!sc || *sc == StatusCode::kOk) return Status::Internal("unknown error code '" + code + "': " + message);
      return Status(*sc, message);
    }
  } catch (const zmq::error_t& e) {
    impl_->socket.reset();
    return Status::Unavailable("cannot reach " + options_.endpoint + ": " + e.what());
  }
  return Status::Unavailable("no reply from " + options_.endpoint + " after " + std::to_string(attempts) +
                             (attempts == 1 ? " attempt" : " attempts") + " of " +
                             std::to_string(options_.timeout_ms) + " ms (is robocsed running?" +
                             (options_.curve_server_key.empty()
                                  ? std::string(")")
                                  : std::string(" Does it admit this client's key and is the server key right?)")));
}

namespace {

// Unpacks a reply Call() already checked.
msgpack::object_handle Unpack(const RawReply& raw) {
  return msgpack::unpack(raw.bytes.data(), raw.bytes.size(), nullptr, nullptr, ReplyLimits(raw.bytes.size()));
}

}  // namespace

Result<protocol::PingReply> Client::Ping() {
  ROBOCSE_ASSIGN_OR_RETURN(RawReply raw, Call({{}, protocol::PingRequest{}}));
  auto oh = Unpack(raw);
  protocol::PingReply r;
  ROBOCSE_RETURN_IF_ERROR(GetString(oh.get(), "server", &r.server));
  ROBOCSE_RETURN_IF_ERROR(GetOptUint(oh.get(), "version", &r.version));
  return r;
}

Result<protocol::ObserveReply> Client::Observe(protocol::ObserveRequest batch) {
  if (batch.source.empty()) batch.source = options_.source;
  if (!batch.batch_id) batch.batch_id = impl_->batch_prefix + "-" + std::to_string(impl_->next_batch++);
  ROBOCSE_ASSIGN_OR_RETURN(RawReply raw, Call({{}, std::move(batch)}));
  auto oh = Unpack(raw);
  protocol::ObserveReply r;
  ROBOCSE_RETURN_IF_ERROR(GetUint(oh.get(), "accepted", &r.accepted));
  ROBOCSE_RETURN_IF_ERROR(GetUint(oh.get(), "seq", &r.seq));
  if (const object* d = Field(oh.get(), "duplicate"); d && d->type == type::BOOLEAN) r.duplicate = d->via.boolean;
  return r;
}

Result<protocol::QueryReply> Client::Query(const protocol::QueryRequest& query) {
  ROBOCSE_ASSIGN_OR_RETURN(RawReply raw, Call({{}, query}));
  auto oh = Unpack(raw);
  const object& m = oh.get();
  protocol::QueryReply r;
  r.missing = query.missing;
  ROBOCSE_RETURN_IF_ERROR(GetUint(m, "version", &r.version));
  const object* results = Field(m, "results");
  if (!results || results->type != type::ARRAY) return Malformed("results is not an array");
  for (uint32_t i = 0; i < results->via.array.size; ++i) {
    const object& x = results->via.array.ptr[i];
    protocol::Completion c;
    double score = 0, confidence = 0;
    ROBOCSE_RETURN_IF_ERROR(GetString(x, "name", &c.name));
    const object* s = Field(x, "score");
    const object* p = Field(x, "confidence");
    if (!s || !AsDouble(*s, &score) || !p || !AsDouble(*p, &confidence)) return Malformed("a result's score");
    c.score = static_cast<float>(score);
    c.confidence = static_cast<float>(confidence);
    // Daemons before calibrated probabilities did not send one.
    if (const object* q = Field(x, "probability")) {
      double probability = 0;
      if (!AsDouble(*q, &probability)) return Malformed("a result's probability");
      c.probability = static_cast<float>(probability);
    }
    r.results.push_back(std::move(c));
  }
  return r;
}

Result<protocol::ScoreReply> Client::Score(const protocol::ScoreRequest& request) {
  ROBOCSE_ASSIGN_OR_RETURN(RawReply raw, Call({{}, request}));
  auto oh = Unpack(raw);
  const object& m = oh.get();
  protocol::ScoreReply r;
  ROBOCSE_RETURN_IF_ERROR(GetUint(m, "version", &r.version));
  for (auto [key, out] : {std::pair{"scores", &r.scores}, std::pair{"head_scores", &r.head_scores},
                          std::pair{"confidences", &r.confidences},
                          std::pair{"probabilities", &r.probabilities}}) {
    const object* a = Field(m, key);
    if (!a) continue;
    if (a->type != type::ARRAY) return Malformed(std::string(key) + " is not an array");
    for (uint32_t i = 0; i < a->via.array.size; ++i) {
      double d;
      if (!AsDouble(a->via.array.ptr[i], &d)) return Malformed(std::string(key) + " holds a non-number");
      out->push_back(static_cast<float>(d));
    }
  }
  return r;
}

Result<protocol::SnapshotsReply> Client::Snapshots() {
  ROBOCSE_ASSIGN_OR_RETURN(RawReply raw, Call({{}, protocol::SnapshotsRequest{}}));
  auto oh = Unpack(raw);
  const object& m = oh.get();
  protocol::SnapshotsReply r;
  ROBOCSE_RETURN_IF_ERROR(GetOptUint(m, "latest", &r.latest));
  const object* list = Field(m, "snapshots");
  if (!list || list->type != type::ARRAY) return Malformed("snapshots is not an array");
  for (uint32_t i = 0; i < list->via.array.size; ++i) {
    const object& x = list->via.array.ptr[i];
    protocol::SnapshotInfo s;
    uint64_t dim = 0;
    ROBOCSE_RETURN_IF_ERROR(GetUint(x, "version", &s.version));
    ROBOCSE_RETURN_IF_ERROR(GetUint(x, "trained_through_seq", &s.trained_through_seq));
    ROBOCSE_RETURN_IF_ERROR(GetUint(x, "entities", &s.entities));
    ROBOCSE_RETURN_IF_ERROR(GetUint(x, "relations", &s.relations));
    ROBOCSE_RETURN_IF_ERROR(GetUint(x, "dim", &dim));
    s.dim = static_cast<uint32_t>(dim);
    ROBOCSE_RETURN_IF_ERROR(GetUint(x, "steps", &s.steps));
    double d;
    // (Out of the range of int64, or NaN, the conversion would be undefined.)
    if (const object* c = Field(x, "created_unix_ms"); c && AsDouble(*c, &d) && std::fabs(d) < 9.2e18) {
      s.created_unix_ms = static_cast<int64_t>(d);
    }
    if (const object* l = Field(x, "loss"); l && AsDouble(*l, &d)) s.loss = d;
    if (const object* p = Field(x, "passes"); p && AsDouble(*p, &d)) s.passes = d;
    if (const object* b = Field(x, "reciprocal"); b && b->type == type::BOOLEAN) s.reciprocal = b->via.boolean;
    if (const object* q = Field(x, "calibration_queries"); q && AsDouble(*q, &d) && d >= 0 && d < 1.8e19) {
      s.calibration_queries = static_cast<uint64_t>(d);
    }
    r.snapshots.push_back(s);
  }
  return r;
}

Result<protocol::ExportReply> Client::Export(std::optional<uint64_t> version) {
  ROBOCSE_ASSIGN_OR_RETURN(RawReply raw, Call({{}, protocol::ExportRequest{version}}));
  auto oh = Unpack(raw);
  protocol::ExportReply r;
  ROBOCSE_RETURN_IF_ERROR(GetUint(oh.get(), "version", &r.version));
  const object* data = Field(oh.get(), "data");
  if (!data || data->type != type::BIN) return Malformed("data is not binary");
  r.data.assign(data->via.bin.ptr, data->via.bin.size);
  return r;
}

Result<protocol::RestoreReply> Client::Restore(std::string data) {
  ROBOCSE_ASSIGN_OR_RETURN(RawReply raw, Call({{}, protocol::RestoreRequest{std::move(data)}}));
  auto oh = Unpack(raw);
  protocol::RestoreReply r;
  ROBOCSE_RETURN_IF_ERROR(GetUint(oh.get(), "version", &r.version));
  return r;
}

Result<RawReply> Client::Stats() { return Call({{}, protocol::StatsRequest{}}); }

}  // namespace robocse
