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
#include <optional>
#include <random>
#include <string>
#include <variant>
#include <vector>
#include <zmq.hpp>

namespace robocse {

namespace {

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

// The endpoints of a comma-separated list, spaces around each dropped.
// InvalidArgument for an empty list or an empty entry.
Result<std::vector<std::string>> SplitEndpoints(const std::string& list) {
  std::vector<std::string> out;
  size_t begin = 0;
  while (true) {
    const size_t end = std::min(list.find(',', begin), list.size());
    const size_t first = list.find_first_not_of(" \t", begin);
    std::string item;
    if (first != std::string::npos && first < end) {
      const size_t last = list.find_last_not_of(" \t", end - 1);
      item = list.substr(first, last + 1 - first);
    }
    if (item.empty()) {
      return Status::InvalidArgument(list.find_first_not_of(" \t,") == std::string::npos
                                         ? std::string("the endpoint is empty")
                                         : "the endpoint list '" + list + "' has an empty entry");
    }
    out.push_back(std::move(item));
    if (end == list.size()) return out;
    begin = end + 1;
  }
}

std::string JoinEndpoints(const std::vector<std::string>& endpoints) {
  std::string out;
  for (const std::string& e : endpoints) out += (out.empty() ? "" : ", ") + e;
  return out;
}

// The error replies that, with several endpoints, send an observe, query or
// score on to the next node: a node that cannot take a batch now, and one
// that has no model yet, is shutting down, or is behind min_version.
bool FailsOver(protocol::Op op, StatusCode code) {
  const bool op_fails_over =
      op == protocol::Op::kObserve || op == protocol::Op::kQuery || op == protocol::Op::kScore;
  return op_fails_over && (code == StatusCode::kUnavailable || code == StatusCode::kNotReady);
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
  // Connected to endpoints_[current] when not null.
  std::unique_ptr<zmq::socket_t> socket;
  size_t current = 0;
  std::optional<uint64_t> highest_version;
  uint64_t next_id = 1;
  std::string batch_prefix;
  uint64_t next_batch = 1;

  void Connect(const ClientOptions& o, const std::string& endpoint) {
    socket = std::make_unique<zmq::socket_t>(context, zmq::socket_type::req);
    socket->set(zmq::sockopt::linger, 0);
    if (!o.curve_server_key.empty()) {
      socket->set(zmq::sockopt::curve_serverkey, o.curve_server_key);
      socket->set(zmq::sockopt::curve_publickey, o.curve_public_key);
      socket->set(zmq::sockopt::curve_secretkey, o.curve_secret_key);
    }
    socket->connect(endpoint);
  }

  // Drops the socket and makes the next endpoint current (the same one
  // when there is only one).
  void MoveOn(size_t endpoints) {
    socket.reset();
    current = (current + 1) % endpoints;
  }
};

Result<std::unique_ptr<Client>> Client::Create(const ClientOptions& options) {
  ROBOCSE_ASSIGN_OR_RETURN(std::vector<std::string> endpoints, SplitEndpoints(options.endpoint));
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
  return std::unique_ptr<Client>(new Client(options, std::move(endpoints)));
}

Client::Client(const ClientOptions& options, std::vector<std::string> endpoints)
    : options_(options), endpoints_(std::move(endpoints)), impl_(std::make_unique<Impl>()) {
  if (options_.source.empty()) options_.source = DefaultSource();
  std::random_device rd;
  std::mt19937_64 rng((uint64_t{rd()} << 32) ^ rd() ^
                      static_cast<uint64_t>(std::chrono::steady_clock::now().time_since_epoch().count()));
  char prefix[17];
  std::snprintf(prefix, sizeof(prefix), "%016llx", static_cast<unsigned long long>(rng()));
  impl_->batch_prefix = prefix;
}

Client::~Client() = default;

const std::string& Client::endpoint() const { return endpoints_[impl_->current]; }

std::optional<uint64_t> Client::highest_version() const { return impl_->highest_version; }

void Client::NoteVersion(uint64_t version) {
  if (endpoints_.size() < 2) return;
  impl_->highest_version = std::max(impl_->highest_version.value_or(0), version);
}

Result<RawReply> Client::Exchange(protocol::Request request) {
  const size_t n = endpoints_.size();
  const bool fleet = n > 1;
  if (fleet && impl_->highest_version) {
    auto raise = [&](auto* r) {
      if (r && !r->version && !r->min_version) r->min_version = impl_->highest_version;
    };
    raise(std::get_if<protocol::QueryRequest>(&request.body));
    raise(std::get_if<protocol::ScoreRequest>(&request.body));
  }
  uint64_t id = impl_->next_id++;
  msgpack::sbuffer id_buf;
  msgpack::pack(id_buf, id);
  request.id.assign(id_buf.data(), id_buf.size());
  // One payload for every attempt: an observe keeps its (source, batch_id).
  const std::string payload = protocol::EncodeRequest(request);

  const size_t attempts = std::max(static_cast<size_t>(options_.retries) + 1, n);
  std::vector<std::string> tried;       // in the order first tried
  std::vector<std::string> silent;      // tried and never answered
  std::vector<bool> refused(n, false);  // answered an error that fails over
  size_t refusals = 0;
  std::optional<Status> last_refusal;
  std::string unreachable;  // "; cannot reach E: why" per failed connect
  auto note = [](std::vector<std::string>* list, const std::string& e) {
    if (std::find(list->begin(), list->end(), e) == list->end()) list->push_back(e);
  };
  for (size_t attempt = 0; attempt < attempts; ++attempt) {
    const std::string& endpoint = endpoints_[impl_->current];
    note(&tried, endpoint);
    zmq::message_t msg;
    try {
      if (!impl_->socket) impl_->Connect(options_, endpoint);
      impl_->socket->send(zmq::buffer(payload), zmq::send_flags::none);
      zmq::pollitem_t item{impl_->socket->handle(), 0, ZMQ_POLLIN, 0};
      PollFor(&item, options_.timeout_ms);
      // Lazy Pirate: a REQ socket that lost its reply is stuck; start over,
      // on the next endpoint when there are several.
      if (!(item.revents & ZMQ_POLLIN) || !impl_->socket->recv(msg, zmq::recv_flags::none)) {
        note(&silent, endpoint);
        impl_->MoveOn(n);
        continue;
      }
    } catch (const zmq::error_t& e) {
      if (!fleet) {
        impl_->socket.reset();
        return Status::Unavailable("cannot reach " + endpoint + ": " + e.what());
      }
      if (std::find(silent.begin(), silent.end(), endpoint) == silent.end()) {
        unreachable += "; cannot reach " + endpoint + ": " + e.what();
      }
      note(&silent, endpoint);
      impl_->MoveOn(n);
      continue;
    }
    silent.erase(std::remove(silent.begin(), silent.end(), endpoint), silent.end());
    RawReply raw{std::string(static_cast<const char*>(msg.data()), msg.size())};
    Status s = protocol::CheckReply(raw.bytes, id);
    if (s.ok()) return raw;
    if (!fleet || !FailsOver(request.op(), s.code())) return s;
    last_refusal = Status(s.code(), s.message() + " (from " + endpoint + ")");
    if (!refused[impl_->current]) {
      refused[impl_->current] = true;
      ++refusals;
    }
    impl_->MoveOn(n);
    if (refusals == n) break;
  }
  if (last_refusal) {
    if (silent.empty()) return *last_refusal;
    return Status(last_refusal->code(), last_refusal->message() + "; no reply from " + JoinEndpoints(silent));
  }
  return Status::Unavailable(
      "no reply from " + JoinEndpoints(tried) + " after " + std::to_string(attempts) +
      (attempts == 1 ? " attempt" : " attempts") + " of " + std::to_string(options_.timeout_ms) +
      " ms (is robocsed running?" +
      (options_.curve_server_key.empty()
           ? std::string(")")
           : std::string(" Does it admit this client's key and is the server key right?)")) +
      unreachable);
}

Result<RawReply> Client::Call(const protocol::Request& request) {
  ROBOCSE_ASSIGN_OR_RETURN(RawReply raw, Exchange(request));
  if (endpoints_.size() > 1) {
    if (const auto* q = std::get_if<protocol::QueryRequest>(&request.body)) {
      if (auto r = protocol::DecodeQueryReply(raw.bytes, q->missing); r.ok()) NoteVersion(r->version);
    } else if (std::holds_alternative<protocol::ScoreRequest>(request.body)) {
      if (auto r = protocol::DecodeScoreReply(raw.bytes); r.ok()) NoteVersion(r->version);
    }
  }
  return raw;
}

Result<protocol::PingReply> Client::Ping() {
  ROBOCSE_ASSIGN_OR_RETURN(RawReply raw, Call({{}, protocol::PingRequest{}}));
  return protocol::DecodePingReply(raw.bytes);
}

Result<protocol::ObserveReply> Client::Observe(protocol::ObserveRequest batch) {
  if (batch.source.empty()) batch.source = options_.source;
  if (!batch.batch_id) batch.batch_id = impl_->batch_prefix + "-" + std::to_string(impl_->next_batch++);
  ROBOCSE_ASSIGN_OR_RETURN(RawReply raw, Call({{}, std::move(batch)}));
  return protocol::DecodeObserveReply(raw.bytes);
}

Result<protocol::QueryReply> Client::Query(const protocol::QueryRequest& query) {
  ROBOCSE_ASSIGN_OR_RETURN(RawReply raw, Exchange({{}, query}));
  ROBOCSE_ASSIGN_OR_RETURN(protocol::QueryReply reply, protocol::DecodeQueryReply(raw.bytes, query.missing));
  NoteVersion(reply.version);
  return reply;
}

Result<protocol::ScoreReply> Client::Score(const protocol::ScoreRequest& request) {
  ROBOCSE_ASSIGN_OR_RETURN(RawReply raw, Exchange({{}, request}));
  ROBOCSE_ASSIGN_OR_RETURN(protocol::ScoreReply reply, protocol::DecodeScoreReply(raw.bytes));
  NoteVersion(reply.version);
  return reply;
}

Result<protocol::SnapshotsReply> Client::Snapshots() {
  ROBOCSE_ASSIGN_OR_RETURN(RawReply raw, Call({{}, protocol::SnapshotsRequest{}}));
  return protocol::DecodeSnapshotsReply(raw.bytes);
}

Result<protocol::ExportReply> Client::Export(std::optional<uint64_t> version) {
  ROBOCSE_ASSIGN_OR_RETURN(RawReply raw, Call({{}, protocol::ExportRequest{version}}));
  return protocol::DecodeExportReply(raw.bytes);
}

Result<protocol::RestoreReply> Client::Restore(std::string data) {
  ROBOCSE_ASSIGN_OR_RETURN(RawReply raw, Call({{}, protocol::RestoreRequest{std::move(data)}}));
  return protocol::DecodeRestoreReply(raw.bytes);
}

Result<RawReply> Client::Stats() { return Call({{}, protocol::StatsRequest{}}); }

}  // namespace robocse
