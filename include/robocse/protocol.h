// Protocol v1: the messages robocsed accepts and sends, their msgpack
// encoding, and the validation of everything that comes from a client.
// schemas/protocol.md is the wire definition; this header is its C++ form.
//
// One request is one msgpack map in one ZeroMQ frame; one reply likewise.
// DecodeRequest() never throws, never reads past the buffer, refuses any
// buffer that holds more (or less) than exactly one msgpack object, bounds
// every allocation the decoder makes by DecodeLimits, and checks every field
// (types, ranges, names, unknown fields) before a handler sees the request.
//
// Thread-safety: every function here is pure; the structs are values.
#pragma once

#include <cstddef>
#include <cstdint>
#include <optional>
#include <string>
#include <string_view>
#include <variant>
#include <vector>

#include "robocse/status.h"
#include "robocse/triples.h"

namespace robocse::protocol {

// The protocol version a ping reports.
inline constexpr int kProtocolVersion = 1;

// Bounds applied while decoding a request. Every limit is checked before the
// memory it guards is allocated.
struct DecodeLimits {
  // Largest request accepted, in bytes. A larger buffer gets too_large
  // (the server's ZMQ_MAXMSGSIZE drops such a message before it gets here).
  // Default: 64 MiB, room for a snapshot file of about 16M floats.
  size_t max_message_bytes = size_t{64} << 20;
  // Most triples in one observe or score request; more gets too_large.
  // Default: 10000. Larger batches lengthen the time one worker is busy.
  size_t max_batch_triples = 10000;
  // Largest k of a query. Default: 1000.
  uint32_t max_k = 1000;
  // Longest string anywhere in a request, in bytes (names are further held
  // to kMaxNameBytes). Default: 4096.
  size_t max_string_bytes = 4096;
};

// The longest id, source, env and batch_id string, in bytes.
inline constexpr size_t kMaxIdBytes = 256;

enum class Op { kPing, kObserve, kQuery, kScore, kSnapshots, kExport, kRestore, kStats };
inline constexpr int kOpCount = 8;

// "ping", "observe", ... The view is static.
std::string_view OpName(Op op);
// The Op named `name`, or nullopt.
std::optional<Op> OpFromName(std::string_view name);

// A triple as a client names it.
struct NamedTriple {
  std::string h, r, t;
  friend bool operator==(const NamedTriple&, const NamedTriple&) = default;
};

// Which slot of a query triple is to be completed.
enum class Slot { kHead, kRelation, kTail };
// "h", "r" or "t".
std::string_view SlotName(Slot slot);

struct PingRequest {
  friend bool operator==(const PingRequest&, const PingRequest&) = default;
};

struct ObserveRequest {
  std::vector<NamedTriple> triples;   // 1..max_batch_triples, names valid
  std::string env;                    // "" when not sent
  std::string source;                 // "" when not sent
  std::optional<double> time;         // client's clock, seconds since the Unix epoch
  // A client's id for this batch; a batch re-sent with the same
  // (source, batch_id) is acknowledged again, not stored twice. An integer
  // batch_id is carried as its decimal text, so 7 and "7" are the same id.
  std::optional<std::string> batch_id;
  friend bool operator==(const ObserveRequest&, const ObserveRequest&) = default;
};

struct QueryRequest {
  // Exactly one of h, r, t is nullopt: the slot `missing`.
  std::optional<std::string> h, r, t;
  Slot missing = Slot::kTail;
  uint32_t k = 10;                      // 1..max_k
  std::optional<uint64_t> version;      // a retained snapshot; nullopt: the latest
  bool exclude_known = false;           // drop completions already observed
  // Without `version`: answer from a snapshot of at least this version,
  // else not_ready (a fleet node behind the one that answered before).
  std::optional<uint64_t> min_version;
  friend bool operator==(const QueryRequest&, const QueryRequest&) = default;
};

struct ScoreRequest {
  std::vector<NamedTriple> triples;     // 1..max_batch_triples
  std::optional<uint64_t> version;
  std::optional<uint64_t> min_version;  // as QueryRequest::min_version
  friend bool operator==(const ScoreRequest&, const ScoreRequest&) = default;
};

struct SnapshotsRequest {
  friend bool operator==(const SnapshotsRequest&, const SnapshotsRequest&) = default;
};

struct ExportRequest {
  std::optional<uint64_t> version;
  friend bool operator==(const ExportRequest&, const ExportRequest&) = default;
};

struct RestoreRequest {
  std::string data;                     // a whole snapshot file, bytes
  friend bool operator==(const RestoreRequest&, const RestoreRequest&) = default;
};

struct StatsRequest {
  friend bool operator==(const StatsRequest&, const StatsRequest&) = default;
};

using RequestBody = std::variant<PingRequest, ObserveRequest, QueryRequest, ScoreRequest,
                                 SnapshotsRequest, ExportRequest, RestoreRequest, StatsRequest>;

struct Request {
  // The request's `id` exactly as its msgpack encoding came (a nil, bool,
  // number, or string of at most kMaxIdBytes), echoed verbatim into the
  // reply; empty when the request had none.
  std::string id;
  RequestBody body;
  Op op() const { return static_cast<Op>(body.index()); }
  friend bool operator==(const Request&, const Request&) = default;
};

// Decodes and validates one request from `data[0, size)`.
// On success fills *request and returns OK. On failure returns
// InvalidArgument (not msgpack, trailing bytes, wrong type, missing or
// unknown field, value out of range, invalid name), TooLarge (over a
// DecodeLimits bound) or UnknownOp, with a message naming the field; then
// request->id still holds the id when the request was a map with a valid
// id, so that the error reply can echo it. A buffer whose first value is
// not a map gets InvalidArgument "not a map: ..." (whatever follows it).
// When `op` is not null it is set to the op the request names as soon as
// that is read, so it holds the op even when a later field is refused, and
// nullopt when the request names no known op. Never throws.
Status DecodeRequest(const char* data, size_t size, const DecodeLimits& limits, Request* request,
                     std::optional<Op>* op = nullptr);

// The msgpack encoding of `request`, as a client sends it. Throws only
// std::bad_alloc. `request.id` must be empty or one encoded msgpack value.
std::string EncodeRequest(const Request& request);

// ---- Replies ---------------------------------------------------------------

struct PingReply {
  std::string server;                   // "robocsed <software version>"
  std::optional<uint64_t> version;      // latest snapshot version; nullopt before the first
};

struct ObserveReply {
  uint64_t accepted = 0;                // triples in the batch
  Seq seq = 0;                          // sequence number of the batch's last observation
  bool duplicate = false;               // the (source, batch_id) had been stored before
};

struct Completion {
  std::string name;
  float score = 0;                      // f(h, r, t) of the completed triple
  float confidence = 0;                 // sigmoid(score), kept for v1 clients
  float probability = 0;                // P(this answer | query), see schemas/query.reply.json
};

struct QueryReply {
  uint64_t version = 0;
  Slot missing = Slot::kTail;
  std::vector<Completion> results;      // best first, at most k
};

struct ScoreReply {
  uint64_t version = 0;
  std::vector<float> scores;            // one per requested triple, in order: the tail query's score
  std::vector<float> head_scores;       // the head query's score of each (differs only with reciprocal relations)
  std::vector<float> confidences;       // sigmoid(scores[i]), kept for v1 clients
  std::vector<float> probabilities;     // calibrated P(triple i holds), see schemas/score.reply.json
};

struct SnapshotInfo {
  uint64_t version = 0;
  int64_t created_unix_ms = 0;
  Seq trained_through_seq = 0;
  uint64_t entities = 0;
  uint64_t relations = 0;
  uint32_t dim = 0;
  uint64_t steps = 0;
  std::optional<double> loss;           // recent mean loss per update (online trainer)
  std::optional<double> passes;         // passes over the observations trained so far
  bool reciprocal = false;              // the model has inverse relations
  uint64_t calibration_queries = 0;     // held-out queries its probabilities were fitted on
};

struct SnapshotsReply {
  std::optional<uint64_t> latest;
  std::vector<SnapshotInfo> snapshots;  // oldest first
};

struct ExportReply {
  uint64_t version = 0;
  std::string data;                     // the snapshot file's bytes
};

struct RestoreReply {
  uint64_t version = 0;                 // the version the file was published as
};

// Per-op request counters and latency percentiles, over the daemon's life.
struct OpStats {
  Op op = Op::kPing;
  uint64_t requests = 0;
  uint64_t errors = 0;
  double p50_ms = 0, p90_ms = 0, p99_ms = 0;
};

// The online trainer's state, when one runs (robocse/online.h).
struct TrainingStats {
  bool running = false;                 // the trainer thread is alive
  bool caught_up = false;               // nothing pending: every observation trained and consolidated
  uint64_t steps = 0;                   // since the daemon started
  uint64_t sgd_updates = 0;
  double steps_per_s = 0;               // recent
  double updates_per_s = 0;             // recent
  double loss = 0;                      // recent mean loss per update
  double fresh_fraction = 0;            // fresh / (fresh + replayed) positives
  Seq trained_through_seq = 0;          // every observation up to it had its first pass
  Seq served_through_seq = 0;           // trained-through seq of the newest served snapshot
  uint64_t lag_observations = 0;        // newest acknowledged seq - served_through_seq
  double lag_s = 0;                     // age of the oldest acknowledged observation not yet served
  double ack_to_served_p50_s = 0;       // acknowledgement to the first snapshot trained on it
  double ack_to_served_p99_s = 0;
  uint64_t publishes = 0;
  uint64_t backoffs = 0;                // steps deferred for a deep request queue
  uint64_t catch_up_steps = 0;          // steps of first passes only, behind the stream (0 from older daemons)
  uint64_t errors = 0;
  std::string last_error;               // "" when none
};

// Fleet mode's state (robocse/fleet.h, docs/fleet.md), when it is on.
struct FleetStatsReply {
  std::string node;
  bool trainer = false;                 // this node holds the trainer lease
  std::string lease_holder;             // the node that holds it, as last seen; "" when none
  bool connected = false;               // to NATS
  uint64_t applied_stream_seq = 0;      // the replicated log's last message in this node's store
  uint64_t stream_last_seq = 0;         // the newest message this node published or saw acknowledged
  uint64_t announced_version = 0;       // the newest version announced in the fleet
  uint64_t installed = 0;               // announced snapshots this node fetched and serves
  uint64_t takeovers = 0;               // times this node took the trainer lease
  uint64_t skipped_messages = 0;        // messages of the log that were no valid batch
  uint64_t publish_errors = 0;          // observes the replicated log did not take
  std::string last_error;               // "" when none
};

struct StatsReply {
  uint64_t entities = 0;
  uint64_t relations = 0;
  uint64_t observations = 0;            // every observation stored (the last seq)
  uint64_t unique_triples = 0;
  std::optional<uint64_t> version;      // latest snapshot
  uint64_t snapshots_retained = 0;
  double uptime_s = 0;
  double ingest_per_s = 0;              // observations per second over the daemon's life
  uint64_t in_flight = 0;               // requests being handled or queued for a worker
  uint32_t workers = 0;
  uint64_t training_steps = 0;          // of the latest snapshot
  std::optional<double> training_loss;  // of the latest snapshot
  uint64_t rss_bytes = 0;               // resident memory of the process
  uint64_t model_bytes = 0;             // retained snapshots and the spare tables (Snapshot::SpareTableBytes)
  uint64_t store_bytes = 0;             // the store's files on disk (SST and WAL)
  uint64_t log_records = 0;             // observations the raw log holds (older ones are folded)
  std::optional<TrainingStats> training;  // nullopt when no trainer runs
  std::optional<FleetStatsReply> fleet;   // nullopt outside fleet mode
  // Per op, every reply to a request naming that op, refusals while
  // decoding its fields included.
  std::vector<OpStats> ops;
  // Replies to messages that named no known op (odd framing, not a map,
  // no op, an unknown op); every one is an error reply.
  uint64_t undecodable_requests = 0;
};

// The encodings of the replies. `id` is Request::id (possibly empty).
// Each returns one msgpack map with ok = true. They throw only std::bad_alloc.
std::string EncodePingReply(std::string_view id, const PingReply& reply);
std::string EncodeObserveReply(std::string_view id, const ObserveReply& reply);
std::string EncodeQueryReply(std::string_view id, const QueryReply& reply);
std::string EncodeScoreReply(std::string_view id, const ScoreReply& reply);
std::string EncodeSnapshotsReply(std::string_view id, const SnapshotsReply& reply);
std::string EncodeExportReply(std::string_view id, const ExportReply& reply);
std::string EncodeRestoreReply(std::string_view id, const RestoreReply& reply);
std::string EncodeStatsReply(std::string_view id, const StatsReply& reply);

// {ok: false, id?, error: {code: status.WireCode(), message: status.message()}}.
// REQUIRES: !status.ok()
std::string EncodeError(std::string_view id, const Status& status);

// The decodings of the replies, for clients (src/protocol/protocol_replies.cc).
// Each takes one whole reply frame; what a client must not trust is
// bounded: allocations are capped by the frame's size, and a reply that
// breaks schemas/*.reply.json is refused as Internal ("malformed reply from
// the daemon: ..."). Fields a newer daemon adds are ignored; fields an older
// one did not send keep their defaults.
//
// What every reply carries: ok, its id when it is an unsigned integer (the
// robocse clients' ids are), and an error reply's error.code
// ("malformed_reply" when it has none). Internal when the frame is not a
// msgpack map with a boolean ok.
struct ReplyHeader {
  bool ok = false;
  std::optional<uint64_t> id;
  std::string error_code;
};
Result<ReplyHeader> DecodeReplyHeader(std::string_view bytes);
// CheckReply: OK for {ok: true} whose id, when present, is the unsigned
// integer `expected_id`; for {ok: false} the Status of its error (code and
// message, as the daemon's Status was); Internal for anything else.
Status CheckReply(std::string_view bytes, uint64_t expected_id);
// The decoders REQUIRE a reply CheckReply accepted.
Result<PingReply> DecodePingReply(std::string_view bytes);
Result<ObserveReply> DecodeObserveReply(std::string_view bytes);
// `missing`: the request's slot (the reply does not repeat it).
Result<QueryReply> DecodeQueryReply(std::string_view bytes, Slot missing);
Result<ScoreReply> DecodeScoreReply(std::string_view bytes);
Result<SnapshotsReply> DecodeSnapshotsReply(std::string_view bytes);
Result<ExportReply> DecodeExportReply(std::string_view bytes);
Result<RestoreReply> DecodeRestoreReply(std::string_view bytes);
// Every field StatsReply holds; ops not known to this build are skipped.
Result<StatsReply> DecodeStatsReply(std::string_view bytes);

}  // namespace robocse::protocol
