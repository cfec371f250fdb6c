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
// Several endpoints (a fleet of robocsed nodes serving the same versions).
// ClientOptions::endpoint may list several endpoints separated by commas
// (spaces around each are ignored; endpoints() returns the list). Requests
// go to one endpoint at a time, the first listed to begin with, and stay
// with the endpoint that last answered. An attempt that gets no reply in
// timeout_ms closes the socket, and the next attempt goes to the next
// endpoint of the list, round robin. A call makes max(retries + 1, number
// of endpoints) attempts in all, so every endpoint is tried at least once
// and the slowest failure takes that many timeouts; its Unavailable message
// lists the endpoints tried. With several endpoints, an observe, query or
// score answered `unavailable` (a node that cannot take the batch now) or
// `not_ready` (no model yet, shutting down, or older than min_version) also
// moves on to the next endpoint; once every endpoint has answered so, or
// the attempts are spent, the call returns the last such error, its message
// naming the endpoint that sent it. Observe sends the same (source,
// batch_id) on every attempt, so a batch that reaches two nodes is stored
// once (a fleet deduplicates by that pair). A single endpoint behaves as
// before: retries + 1 attempts, error replies returned as they come.
//
// Versions never go backwards. With several endpoints the client records
// the highest snapshot version a query or score reply came from
// (highest_version()) and sends it as min_version in every query and score
// that pins no version and sets no min_version itself; a node serving an
// older snapshot answers not_ready and the client asks the next one. With
// one endpoint nothing is added to the requests.
//
// CurveZMQ. With curve_server_key set, the connection is encrypted and
// authenticated with the client's own key pair; a daemon that does not
// admit the key never answers, so calls end Unavailable. Every endpoint of
// a list is contacted with the same server key.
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
  // The daemon's ROUTER endpoint, or several separated by commas
  // ("tcp://10.0.0.1:5555,tcp://10.0.0.2:5555"), tried in that order (see
  // "Several endpoints" above). An endpoint holding a comma cannot be
  // listed. Default: robocsed's default bind.
  std::string endpoint = "tcp://127.0.0.1:5555";
  // How long one attempt waits for its reply, in milliseconds.
  // Default: 5000. A restore of a large snapshot may need more.
  int timeout_ms = 5000;
  // Further attempts after a timeout. Default: 2 (three attempts in all;
  // with more endpoints than that, one attempt per endpoint).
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
  // InvalidArgument for an empty endpoint (or an empty entry of a list), a
  // timeout that is not positive or negative retries.
  static Result<std::unique_ptr<Client>> Create(const ClientOptions& options);
  ~Client();
  Client(const Client&) = delete;
  Client& operator=(const Client&) = delete;

  const ClientOptions& options() const { return options_; }
  // The endpoints of options().endpoint, in their order; never empty.
  const std::vector<std::string>& endpoints() const { return endpoints_; }
  // The endpoint the next request goes to: the one that answered last, or
  // the next after one that did not answer. The view lives as long as the
  // Client.
  const std::string& endpoint() const;
  // The highest snapshot version a query or score reply came from, which
  // query and score send as min_version; nullopt before the first such
  // reply, and always with a single endpoint.
  std::optional<uint64_t> highest_version() const;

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
  // Error replies and timeouts become a non-OK Status, endpoints are tried
  // and min_version is added as described above.
  Result<RawReply> Call(const protocol::Request& request);

 private:
  struct Impl;
  Client(const ClientOptions& options, std::vector<std::string> endpoints);

  // The attempts of one request over the endpoints (the header comment);
  // Call without recording the version of the reply.
  Result<RawReply> Exchange(protocol::Request request);
  // Raises highest_version() to `version` when there are several endpoints.
  void NoteVersion(uint64_t version);

  // Constant after construction.
  ClientOptions options_;
  std::vector<std::string> endpoints_;
  std::unique_ptr<Impl> impl_;
};

}  // namespace robocse
