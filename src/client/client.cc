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
      ROBOCSE_RETURN_IF_ERROR(protocol::CheckReply(raw.bytes, id));
      return raw;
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
  ROBOCSE_ASSIGN_OR_RETURN(RawReply raw, Call({{}, query}));
  return protocol::DecodeQueryReply(raw.bytes, query.missing);
}

Result<protocol::ScoreReply> Client::Score(const protocol::ScoreRequest& request) {
  ROBOCSE_ASSIGN_OR_RETURN(RawReply raw, Call({{}, request}));
  return protocol::DecodeScoreReply(raw.bytes);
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
