// Snapshots: the immutable served model (parameters + vocabularies +
// metadata), the registry of retained versions, and the snapshot file
// format (schemas/snapshot.md).
//
// A Snapshot never changes after construction; it is shared as
// std::shared_ptr<const Snapshot> between the registry and the queries that
// read it, and it is safe to read from any number of threads.
#pragma once

#include <atomic>
#include <chrono>
#include <cstddef>
#include <cstdint>
#include <functional>
#include <map>
#include <memory>
#include <mutex>
#include <span>
#include <string>
#include <string_view>
#include <variant>
#include <vector>

#include "robocse/model.h"
#include "robocse/scan.h"
#include "robocse/status.h"
#include "robocse/triples.h"

namespace robocse {

// A hyperparameter value: a number or a string.
using HyperValue = std::variant<double, std::string>;

struct SnapshotMeta {
  // The snapshot's version; versions increase by one with each publication
  // of a daemon. 0 for a model trained offline and never published.
  uint64_t version = 0;
  // Creation time, milliseconds since the Unix epoch.
  int64_t created_unix_ms = 0;
  // Every observation with seq <= this had been trained on; 0 for none
  // (offline training from files).
  Seq trained_through_seq = 0;
  // SGD steps applied to these parameters since they were created.
  uint64_t training_steps = 0;
  // Must equal the model's kind and dim (checked by the Snapshot constructor).
  ModelKind kind = ModelKind::kAnalogy;
  uint32_t dim = 0;
  // Whether the model has reciprocal relations; set from the model by the
  // Snapshot constructor.
  bool reciprocal = false;
  // How raw scores become probabilities (robocse/model.h Calibration);
  // unfitted (temperature 1, identity Platt map) unless a trainer fitted it
  // on held-out observations.
  Calibration calibration;
  // The hyperparameters that produced the model ("lr", "l2", "negatives",
  // "mode", ...). Informational; at most kMaxHyperparameters entries.
  std::map<std::string, HyperValue> hyperparameters;
  // Not stored separately in the file: they derive from the vocabularies and
  // are filled in by the Snapshot constructor.
  uint64_t num_entities = 0;
  uint64_t num_relations = 0;
};

// Limits applied when decoding (a file beyond them is refused as TooLarge or
// Corruption before anything is allocated).
inline constexpr size_t kMaxSnapshotFileBytes = size_t{16} << 30;  // 16 GiB
inline constexpr size_t kMaxHyperparameters = 256;
inline constexpr size_t kMaxSnapshotRows = size_t{1} << 31;

// The slot a completion query asks for.
enum class Missing : uint8_t { kHead, kRelation, kTail };

// A completion query on one snapshot, in that snapshot's ids: (?, r, t),
// (h, ?, t) or (h, r, ?); the missing slot's field is ignored.
struct CompletionQuery {
  Missing missing = Missing::kTail;
  uint32_t h = 0, r = 0, t = 0;
  size_t k = 10;
  // Candidates (ids in this snapshot, ascending, distinct) left out of the
  // answers and out of their probabilities' normaliser; empty: none.
  std::vector<uint32_t> excluded;
};

// One answer of a completion query.
struct RankedAnswer {
  uint32_t id = 0;    // an entity or relation of the snapshot
  float score = 0;    // the model's raw score of the completed triple
  float confidence = 0;  // Confidence(score) (robocse/model.h)
  // The model's probability of this answer among the query's candidates
  // (every entity or relation of the snapshot but the excluded ones): a
  // softmax with the calibration's fitted temperature
  // (schemas/query.reply.json).
  float probability = 0;
};

// What the score op reports of one triple.
struct TripleScores {
  float score = 0;        // Model::Score
  float head_score = 0;   // Model::ScoreHead: the triple's score as a head query ranks it
  float confidence = 0;   // Confidence(score)
  float probability = 0;  // the calibrated probability that the triple holds (Platt)
};

class Snapshot {
 public:
  // REQUIRES: model.num_entities() == entities.size(), model.num_relations()
  // == relations.size(), meta.kind/dim agree with the model (or meta.dim is
  // 0, then kind and dim are taken from the model). Violations abort: they
  // are bugs of the caller, not input errors. meta.num_entities and
  // meta.num_relations are set from the vocabularies.
  Snapshot(SnapshotMeta meta, Vocabulary entities, Vocabulary relations, Model model);
  // The same with the compact table already built: `compact` must be
  // CompactTable::Build(model) (aborts when its size disagrees).
  Snapshot(SnapshotMeta meta, Vocabulary entities, Vocabulary relations, Model model, CompactTable compact);
  // A snapshot of a copy of `model` whose compact table is quantized while
  // the entity table is copied (one pass over the rows instead of two): what
  // a trainer publishing its live model calls.
  // Its tables are written into the memory of a retired snapshot that
  // CopyOf made, when one large enough is spare (pages mapped already: a
  // copy of a 100k x 200 table then zeroes no fresh page), and its own go
  // spare when it retires (the largest one retired is kept, one at a time).
  static std::shared_ptr<const Snapshot> CopyOf(SnapshotMeta meta, Vocabulary entities, Vocabulary relations,
                                                const Model& model);
  // Resident bytes of the spare tables CopyOf keeps (0 or one snapshot's
  // entity and compact tables).
  static size_t SpareTableBytes();

  const SnapshotMeta& meta() const { return meta_; }
  const Vocabulary& entities() const { return entities_; }
  const Vocabulary& relations() const { return relations_; }
  const Model& model() const { return model_; }
  // The compact copy of the entity table that entity queries scan first
  // (robocse/scan.h), built on the first call (thread-safe; later calls
  // return the same table). A daemon builds it before it serves the
  // snapshot, so no query waits for it.
  const CompactTable& compact() const;

  // The ranking recipe of the query op for `queries`, all on this
  // snapshot (ids within its vocabularies): every candidate scored, the
  // excluded ones dropped, the top k by score (ties to the smaller id, NaN
  // last), each with its confidence and probability. Entity queries are
  // answered together in one pass over the compact table, each exactly as
  // the full float32 scan answers it (robocse/scan.h); relation queries
  // score every relation.
  std::vector<std::vector<RankedAnswer>> Answer(std::span<const CompletionQuery* const> queries,
                                                const ScanOptions& scan = {}) const;
  // The score op's figures for `x` (ids within the vocabularies).
  TripleScores ScoreTriple(const Triple& x) const;

  // Approximate resident size when served: the parameters, the
  // vocabularies' names and index overhead, and the compact table (counted
  // before it is built too).
  size_t MemoryBytes() const;

 private:
  // Constant after construction (until a CopyOf snapshot's deleter moves
  // model_'s entity table and compact_ to the spare, just before it is
  // deleted).
  SnapshotMeta meta_;
  Vocabulary entities_;
  Vocabulary relations_;
  Model model_;
  // Built once by compact().
  mutable std::once_flag compact_once_;
  mutable CompactTable compact_;
};

// The snapshot file format version written. Version 1 files (no inverse
// relation table, no calibration) are still read: their models are not
// reciprocal and their calibration is unfitted.
inline constexpr uint32_t kSnapshotFormatVersion = 2;
inline constexpr uint32_t kOldestSnapshotFormatVersion = 1;

// The whole snapshot file as bytes (schemas/snapshot.md).
std::string EncodeSnapshot(const Snapshot& snapshot);

// Parses and validates a whole snapshot file: magic, format version, sizes
// (checked against the bytes present before anything is allocated), the
// checksum, the metadata, the vocabularies (valid, distinct names). Returns
// Corruption for damaged or truncated bytes, InvalidArgument for a file of
// an unsupported format version or kind, TooLarge past the limits above;
// the message says what is wrong and where.
Result<std::shared_ptr<const Snapshot>> DecodeSnapshot(std::string_view bytes);

// Writes EncodeSnapshot(snapshot) to `path` atomically: a temporary file in
// the same folder, fsync, rename over `path`, fsync of the folder. IOError
// on failure, leaving any earlier file at `path` untouched.
Status WriteSnapshotFile(const std::string& path, const Snapshot& snapshot);

// Reads and decodes a file written by WriteSnapshotFile. IOError when it
// cannot be read, TooLarge past kMaxSnapshotFileBytes, otherwise as
// DecodeSnapshot (messages are prefixed with the path).
Result<std::shared_ptr<const Snapshot>> ReadSnapshotFile(const std::string& path);

// Which published versions a SnapshotRegistry keeps, so that a client
// that pins a version (query/score/export `version`) for a long scan keeps
// it while the trainer publishes newer ones.
struct RetentionOptions {
  // The newest versions always retained, whatever their age and size (at
  // least 1; 0 counts as 1). Default: 5.
  size_t retain = 5;
  // Besides those, every version published or looked up by Get() (a pinned
  // request) within the last retain_seconds stays retained, so a version
  // in use is kept as long as it keeps being used. 0 keeps only the
  // `retain` newest. Default: 60. Publishing every 0.5 s, that is up to
  // 120 more versions, each about (|E| + |R|) x dim x 4 bytes: bounded by
  // max_bytes.
  double retain_seconds = 60;
  // The memory budget of the retained versions (Snapshot::MemoryBytes
  // summed). While the total is over it, the versions kept only by
  // retain_seconds are dropped, least recently used (published or looked
  // up) first; the `retain` newest are kept even beyond it. Default:
  // 256 MiB.
  size_t max_bytes = size_t{256} << 20;
  // The clock that ages versions; empty: std::chrono::steady_clock::now.
  // A seam for tests.
  std::function<std::chrono::steady_clock::time_point()> clock;
};

// The published versions of a daemon's model. Versions leave the registry
// only when a newer one is published (readers holding one keep it alive).
// Thread-safe.
class SnapshotRegistry {
 public:
  explicit SnapshotRegistry(RetentionOptions options = {});

  // Makes `snapshot` the latest, then drops the versions `options` no
  // longer retains. REQUIRES: snapshot != nullptr.
  void Publish(std::shared_ptr<const Snapshot> snapshot);
  // Adds an older version (one read back from the store on first use)
  // without changing the latest: it takes its place in version order and
  // counts as used now. A version already retained is left as it is.
  // REQUIRES: snapshot != nullptr.
  void Adopt(std::shared_ptr<const Snapshot> snapshot);
  // The latest published snapshot, or nullptr before the first Publish.
  // Takes no lock that Publish holds: a query never waits for a publish.
  std::shared_ptr<const Snapshot> Latest() const;
  // The retained snapshot with meta().version == version, else
  // UnknownVersion. A hit counts as a use: the version stays retained for
  // retain_seconds more.
  Result<std::shared_ptr<const Snapshot>> Get(uint64_t version) const;
  // Metadata of the retained versions, oldest first.
  std::vector<SnapshotMeta> List() const;
  // Snapshot::MemoryBytes() of the retained versions, summed (not a use).
  size_t MemoryBytes() const;
  // The count always retained (options.retain, at least 1).
  size_t retain() const { return options_.retain; }

 private:
  using Clock = std::chrono::steady_clock;
  struct Entry {
    std::shared_ptr<const Snapshot> snapshot;
    size_t bytes = 0;                 // snapshot->MemoryBytes()
    Clock::time_point last_used;      // published or last looked up
  };
  Clock::time_point Now() const;
  // The entry of a snapshot about to be retained: its compact table built,
  // its bytes counted, used now. Aborts on nullptr (naming `caller`).
  Entry MakeEntry(std::shared_ptr<const Snapshot> snapshot, const char* caller) const;
  // Drops what options_ no longer retains into *dropped (released by the
  // caller outside the lock). REQUIRES: mu_ held.
  void PruneLocked(Clock::time_point now, std::vector<std::shared_ptr<const Snapshot>>* dropped);

  // Constant after construction.
  const RetentionOptions options_;
  mutable std::mutex mu_;
  // Guarded by mu_: oldest first, and their bytes summed.
  mutable std::vector<Entry> retained_;
  size_t bytes_ = 0;
  // retained_.back().snapshot (nullptr when empty), stored under mu_ after
  // every change and read without it.
  std::atomic<std::shared_ptr<const Snapshot>> latest_;
};

}  // namespace robocse
