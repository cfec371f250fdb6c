// Fleet mode: several robocsed nodes over NATS JetStream (docs/fleet.md).
//
// The observation log is a JetStream stream, replicated on a quorum of
// NATS servers. A node's `observe` publishes the batch to it (message id
// from its (source, batch_id), so the stream's duplicate window drops a
// retry sent to any node) and acknowledges the client only after the
// stream's own acknowledgement and after applying it to its own store.
// Every node consumes the stream in order, through its durable consumer,
// into its RocksDB store; each message is applied once (the store records
// the stream sequence it applied in the same atomic write), so every
// node's store holds the same log.
//
// One node trains: it holds the trainer lease, a key in a JetStream
// key-value bucket whose entries expire after lease_seconds unless the
// holder rewrites them. Another node takes the lease when it lapses. The
// trainer reserves the versions it serves in the same bucket before
// serving them (so a new trainer never reuses one, whatever the old one
// served) and announces its newest version there; the other nodes
// (followers) fetch the announced snapshot's bytes from the trainer with
// the `export` op and serve them as the same version.
//
// Thread-safety: thread-safe. Its threads call the hooks; a hook must not
// call back into the Fleet.
#pragma once

#include <cstdint>
#include <functional>
#include <memory>
#include <string>
#include <vector>

#include "robocse/protocol.h"
#include "robocse/publisher.h"
#include "robocse/snapshot.h"
#include "robocse/status.h"
#include "robocse/store.h"

namespace robocse {

struct FleetOptions {
  // NATS servers, e.g. {"nats://10.0.0.1:4222", "nats://10.0.0.2:4222"}.
  // Required.
  std::vector<std::string> servers;
  // This node's name, unique in the fleet (its durable consumer is named
  // after it). Required.
  std::string node;
  // The ZeroMQ endpoint at which the other nodes reach this one (to fetch
  // the snapshots it announces as the trainer). Required.
  std::string advertise;
  // The stream, its subject and the key-value buckets' prefix.
  // Defaults: "ROBOCSE_OBS", "robocse.obs", "robocse".
  std::string stream = "ROBOCSE_OBS";
  std::string subject = "robocse.obs";
  std::string bucket_prefix = "robocse";
  // Copies of the stream and of the buckets: 3 on a cluster of three
  // servers or more (a batch is then on two servers before it is
  // acknowledged). Default: 3.
  int replicas = 3;
  // The stream's limit in bytes; beyond it new batches are refused (a
  // full log is an error to the robot, never a silent drop of old data).
  // Default: -1, none.
  int64_t max_bytes = -1;
  // JetStream's duplicate window: a batch retried with the same (source,
  // batch_id) within it is dropped by the stream. Default: 600 s.
  double duplicate_window_seconds = 600;
  // How long a trainer lease lives without a refresh (refreshed every
  // third of it). Default: 3 s.
  double lease_seconds = 3;
  // The longest an observe waits for the stream's acknowledgement, and
  // then for this node to apply it. Default: 5 s.
  double publish_timeout_seconds = 5;
  // Followers check the announced version this often. Default: 0.2 s.
  double poll_seconds = 0.2;
  // The trainer announces its newest version at most this often.
  // Default: 0.25 s.
  double announce_every_seconds = 0.25;
  // NATS authentication: user and password, a token, or a credentials
  // file (.creds, JWT + NKey); TLS with a CA file. Defaults: none.
  std::string user, password, token, creds_file, tls_ca_file;
  // CURVE keys for fetching snapshots from the trainer's ZeroMQ endpoint:
  // the fleet's server public key and this node's key pair (Z85). Empty:
  // plaintext.
  std::string curve_server_key, curve_public_key, curve_secret_key;
};

struct FleetStats {
  std::string node;
  bool trainer = false;        // holds the trainer lease
  std::string lease_holder;    // "" when nobody holds it
  uint64_t applied_stream_seq = 0;  // the store's stream_seq()
  uint64_t stream_last_seq = 0;     // as last seen from the stream
  uint64_t announced_version = 0;   // the newest version announced in the fleet
  uint64_t installed = 0;           // announced snapshots this node fetched and serves
  uint64_t takeovers = 0;           // times this node took the lease
  uint64_t skipped_messages = 0;    // stream messages that were no valid batch
  uint64_t publish_errors = 0;      // observes refused because the stream did not take them
  bool connected = false;
  std::string last_error;
};

class Fleet {
 public:
  struct Hooks {
    // The lease was taken (true) or lost (false). On true, before it: the
    // publisher's versions were raised above every version reserved in the
    // fleet.
    std::function<void(bool trainer)> role;
    // Observations up to this store seq were applied from the stream.
    std::function<void(Seq last_seq)> applied;
  };

  // Connects, creates the stream and the buckets when they do not exist,
  // starts the consumer, the lease and the follower threads. `store` and
  // `publisher` are not owned and must outlive the Fleet. Installs a
  // version guard on the publisher (Publisher::SetVersionGuard). Fails with
  // InvalidArgument for bad options, Unavailable when NATS cannot be
  // reached or the stream cannot be made (the message says why).
  static Result<std::unique_ptr<Fleet>> Start(const FleetOptions& options, Store* store, Publisher* publisher,
                                              Hooks hooks);
  // Stop().
  ~Fleet();
  Fleet(const Fleet&) = delete;
  Fleet& operator=(const Fleet&) = delete;

  // Publishes the batch to the stream and waits for its acknowledgement,
  // then for this node's store to apply it; the reply is the store's
  // figures for it. Unavailable when the stream does not take it (NATS
  // unreachable, no quorum, the stream full: the message says which) or
  // it is not applied here in time; the batch is then not acknowledged
  // (resend it with the same batch_id: it is stored once).
  Result<protocol::ObserveReply> Observe(const protocol::ObserveRequest& request);

  // Whether this node holds the trainer lease now.
  bool trainer() const;
  // On the trainer, the newest version a live follower serves (followers
  // write it to the versions bucket as they install); nullopt when this
  // node does not train or no follower reported lately (a lone node
  // serves its newest version).
  std::optional<uint64_t> ServeCap() const;
  FleetStats Stats() const;

  // Releases the lease (when held), stops the threads, closes NATS.
  void Stop();

  // The stream message id of a batch: "<bytes of source>:<source><batch_id>"
  // (unambiguous whatever the names hold); "" without a batch_id.
  static std::string MessageId(const std::string& source, const std::string& batch_id);

 private:
  struct Impl;
  explicit Fleet(std::unique_ptr<Impl> impl);
  std::unique_ptr<Impl> impl_;
};

}  // namespace robocse
