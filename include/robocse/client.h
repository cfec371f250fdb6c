// The C++ client of robocsed (protocol v1, schemas/protocol.md): one method
// per op. The robocse command-line tool is built on it.
//
// Every call waits at most ClientOptions::timeout_ms for a reply. With no
// reply it retries the Lazy Pirate way: close the socket, reconnect, send
// again, up to `retries` more times; then it returns Unavailable. An error
// reply becomes the Status of its code (schemas/errors.md). Observe always
// sends a (source, batch_id) pair, generated when the caller gives none, so
// a retried batch is acknowledged again by the daemon, never stored twice.
//
// CurveZMQ. With curve_server_key set, the connection is encrypted and
// authenticated with the client's own key pair; a daemon that does not
// admit the key never answers, so calls end Unavailable.
//
// Thread-safety: a Client is not thread-safe; use one per thread.
#pragma once

#include <cstdint>
#include <memory>
#include <optional>
#include <string>
#include <vector>

#include "robocse/curve_keys.h"
#include "robocse/protocol.h"
#include "robocse/status.h"

namespace robocse {

struct ClientOptions {
  // The daemon's ROUTER endpoint. Default: robocsed's default bind.
  std::string endpoint = "tcp://127.0.0.1:5555";
  // How long one attempt waits for its reply, in milliseconds.
  // Default: 5000. A restore of a large snapshot may need more.
  int timeout_ms = 5000;
  // Further attempts after a timeout. Default: 2 (three attempts in all).
  int retries = 2;
  // The `source` sent with observe batches that name none.
  // Default: "" = "<hostname>-<pid>".
  std::string source;
  // The daemon's CURVE public key (Z85, 40 characters), printed by
  // `robocse keygen` for its key file. Default: "" = plaintext.
  std::string curve_server_key;
  // This client's key pair (Z85), e.g. from LoadClientKeyFile. Required
  // with curve_server_key, ignored without. Default: "".
  std::string curve_public_key;
  std::string curve_secret_key;
};

// Reads a key pair file written by `robocse keygen` ("public: KEY" and
// "secret: KEY" lines, '#' comments) into options->curve_public_key and
// curve_secret_key. IOError when it cannot be read; InvalidArgument when it
// is malformed, its keys do not belong together, or others may access it.
Status LoadClientKeyFile(const std::string& path, ClientOptions* options);

// Writes a new CURVE key pair (zmq_curve_keypair) to `path`, mode 0600, in
// the format LoadClientKeyFile reads, and returns its public key (Z85).
// An existing file is kept and refused with InvalidArgument unless
// `overwrite`; IOError when it cannot be written.
Result<std::string> WriteNewKeyFile(const std::string& path, bool overwrite);

// A decoded reply whose fields the caller reads generically (stats).
struct RawReply {
  std::string bytes;  // the whole msgpack reply map
};

class Client {
 public:
  // Creates a client; connects lazily on the first call (ZeroMQ connects in
  // the background, so a missing daemon shows as Unavailable on a call).
  // InvalidArgument for an empty endpoint or a negative timeout.
  static Result<std::unique_ptr<Client>> Create(const ClientOptions& options);
  ~Client();
  Client(const Client&) = delete;
  Client& operator=(const Client&) = delete;

  const ClientOptions& options() const { return options_; }

  Result<protocol::PingReply> Ping();
  // Fills batch.source and batch.batch_id when empty.
  Result<protocol::ObserveReply> Observe(protocol::ObserveRequest batch);
  Result<protocol::QueryReply> Query(const protocol::QueryRequest& query);
  Result<protocol::ScoreReply> Score(const protocol::ScoreRequest& request);
  Result<protocol::SnapshotsReply> Snapshots();
  Result<protocol::ExportReply> Export(std::optional<uint64_t> version);
  Result<protocol::RestoreReply> Restore(std::string data);
  // The stats reply map, undecoded: its fields grow with the daemon.
  Result<RawReply> Stats();

  // Sends one request and returns its reply map (ok: true) undecoded.
  // Error replies and timeouts become a non-OK Status as described above.
  Result<RawReply> Call(const protocol::Request& request);

 private:
  struct Impl;
  explicit Client(const ClientOptions& options);

  // Constant after construction.
  ClientOptions options_;
  std::unique_ptr<Impl> impl_;
};

}  // namespace robocse
