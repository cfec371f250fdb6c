// The durable observation store: one RocksDB database holding the
// vocabularies (entity, relation, environment and source name <-> dense id),
// the observation log by sequence number, counts per unique triple and per
// (environment, triple), the index of the persisted model snapshots, and
// metadata (schema version, next seq, trained-through seq); the snapshots'
// bytes are files of its snapshots/ folder. The on-disk layout is
// documented in schemas/storage.md.
//
// Ingest goes through one writer thread that group-commits: the batches of
// concurrent Observe() callers are gathered into one RocksDB WriteBatch,
// written with sync=true, and each caller returns only once its batch is
// durable. A batch is all or nothing: its new names, its log records, its
// counts and its dedup key are in the same WriteBatch.
//
// After a failed write (disk full, I/O error) the store latches the error:
// every waiting and every later Observe(), PutSnapshot(),
// SetTrainedThroughSeq() and DeleteSnapshot() fails with IOError until the
// store is destroyed and opened again. Reads keep serving the state as of
// the last durable write.
//
// Thread-safety: a Store is thread-safe; every method may be called from any
// thread at any time.
#pragma once

#include <array>
#include <cstddef>
#include <cstdint>
#include <functional>
#include <memory>
#include <optional>
#include <random>
#include <string>
#include <string_view>
#include <utility>
#include <vector>

#include "robocse/status.h"
#include "robocse/triples.h"

namespace rocksdb {
class Env;
}  // namespace rocksdb

namespace robocse {

// Environment and source ids are dense from 0 like entity ids; this value
// stands for "none" (an observation sent without env or without source).
inline constexpr uint32_t kNoEnv = 0xFFFFFFFFu;
inline constexpr uint32_t kNoSource = 0xFFFFFFFFu;

// The on-disk schema version this build writes. It also opens version 1
// (snapshots in a column family, no snapshot files); the first snapshot
// file it indexes raises the store to this version, so that an older build
// refuses the store rather than miss its snapshot files. A database with
// any other version is refused.
inline constexpr uint32_t kStoreSchemaVersion = 2;

// The part of a triple a completion query asks for.
enum class AnswerSlot : uint8_t { kHead, kRelation, kTail };

struct StoreOptions {
  // Create the database (and its column families) when `dir` holds none.
  // When false, opening a missing database fails with IOError.
  // Default: true.
  bool create_if_missing = true;

  // The RocksDB Env used for all file I/O; not owned, must outlive the
  // Store. Tests pass an Env built over a fault-injecting FileSystem
  // (rocksdb::NewCompositeEnv). nullptr means rocksdb::Env::Default().
  // Default: nullptr.
  rocksdb::Env* env = nullptr;

  // The most triples one Observe() batch may hold; a larger batch fails
  // with TooLarge and writes nothing.
  // Default: 100000.
  size_t max_batch_triples = 100000;

  // The writer stops adding waiting batches to a commit group once it holds
  // this many observations (a single larger batch is still one group).
  // Larger groups amortise the fsync over more callers; smaller ones bound
  // the latency of the first caller in a group.
  // Default: 200000.
  size_t max_group_triples = 200000;

  // Size of the RocksDB write buffer (memtable) per column family.
  // Default: 64 MiB (RocksDB's own default).
  size_t write_buffer_bytes = 64u << 20;

  // Run the checks of Store::Verify() at open (a full scan of the log);
  // a failure makes Open() fail with Corruption.
  // Default: false (Open checks only cheap invariants: dense vocabulary
  // ids, sum of counts == number of log records, next seq == last seq + 1).
  bool verify_on_open = false;

  // The deduplication window of ObserveBatch::batch_id: a (source,
  // batch_id) record is kept while its batch was stored less than
  // dedup_window_seconds ago and fewer than dedup_window_observations
  // observations were stored after it. Past either bound it is pruned (by a
  // background pass every dedup_prune_every_seconds, or PruneDedup()), and
  // the same batch sent again is stored again, as new observations.
  // 0 turns a bound off (both 0: records are kept forever). Records
  // written before records carried their time are pruned by the count
  // only. Default: a day, 100,000,000 observations, every 60 s.
  double dedup_window_seconds = 86400;
  uint64_t dedup_window_observations = 100000000;
  double dedup_prune_every_seconds = 60;
  // The dedup window's and the retention horizon's clock, milliseconds
  // since the Unix epoch; empty: the system clock. A seam for tests.
  std::function<int64_t()> clock_unix_ms;

  // Retention of the raw log. The per-triple and per-(env, triple) counts
  // are kept forever; the log's records (28 bytes each) are kept while
  // they are among the newest retention_max_observations and were stored
  // less than retention_max_age_seconds ago. Past either bound a record is
  // folded: deleted from the log, which then starts at log_start_seq().
  // Nothing else changes: the counts already hold it, replay samples from
  // the counts, and seqs keep counting. A record is never folded while it
  // is above trained_through_seq() (a persisted model has not yet learnt
  // it). The background pass runs every retention_every_seconds (or
  // Fold()); it deletes the folded range in one synced write and then
  // compacts it away at RocksDB's low priority. 0 turns a bound off (both
  // 0: the log is kept whole). The age is the server's clock at the
  // commit, kept at a granularity of retention_mark_seconds.
  // Default: 20,000,000 observations (about 560 MB of records), 30 days,
  // every 60 s, marks a minute apart.
  uint64_t retention_max_observations = 20000000;
  double retention_max_age_seconds = 30 * 86400.0;
  double retention_every_seconds = 60;
  double retention_mark_seconds = 60;
};

// One observe request: triples of names, all observed in `env` by `source`.
struct ObserveBatch {
  std::vector<std::array<std::string, 3>> triples;  // [head, relation, tail]
  std::string env;        // may be empty: no environment
  std::string source;     // may be empty: no source
  std::string batch_id;   // may be empty: no deduplication
  int64_t time_unix_ms = 0;  // observation time, stored as given
  // Fleet mode: the replicated log's sequence of the message this batch
  // came in (docs/fleet.md); recorded in the same atomic write, also when
  // the batch is a duplicate, so stream_seq() says which messages are in.
  // 0: none.
  uint64_t stream_seq = 0;
};

struct ObserveResult {
  uint32_t accepted = 0;  // observations stored (== batch size)
  Seq first_seq = 0;      // seq of the first observation of the batch
  Seq last_seq = 0;       // seq of the last; last_seq - first_seq + 1 == accepted
  bool duplicate = false; // the (source, batch_id) was stored before; these
                          // are the original figures and nothing was written
};

struct LoggedObservation {
  Seq seq = 0;
  Triple triple;
  uint32_t env = kNoEnv;        // id in Envs(), or kNoEnv
  uint32_t source = kNoSource;  // id in Sources(), or kNoSource
  int64_t time_unix_ms = 0;
};

struct StoreStats {
  uint64_t observations = 0;    // == last_seq()
  uint64_t unique_triples = 0;
  uint64_t entities = 0;
  uint64_t relations = 0;
  uint64_t envs = 0;
  uint64_t sources = 0;
  uint64_t snapshots = 0;
  Seq last_seq = 0;
  Seq trained_through_seq = 0;
  uint32_t schema_version = kStoreSchemaVersion;
  uint64_t bytes_on_disk = 0;   // SST + WAL files, as RocksDB reports them, + the indexed snapshot files' sizes
  // Since this Store was opened:
  uint64_t commit_groups = 0;         // synced WriteBatches of observations
  uint64_t batches_committed = 0;     // Observe() batches stored (not duplicates)
  uint64_t duplicates = 0;            // Observe() batches answered as duplicates
  uint64_t observations_committed = 0;
  double avg_batches_per_group = 0;   // batches_committed / commit_groups
  double avg_observations_per_group = 0;
  uint64_t write_errors = 0;          // failed WriteBatches (0 or 1: the error latches)
  uint64_t dedup_pruned = 0;          // (source, batch_id) records pruned by the dedup window
  Seq log_start_seq = 1;              // the first seq the log holds; older ones are folded
  uint64_t log_records = 0;           // last_seq - log_start_seq + 1
  uint64_t folds = 0;                 // retention passes that folded records, since open
  std::string latched_error;          // empty, or the error every write now returns
};

class Store {
 public:
  // Opens (or, with create_if_missing, creates) the store in `dir`.
  // Fails with Corruption for an unknown schema version or a damaged
  // database, IOError when RocksDB cannot open it (missing database without
  // create_if_missing, locked by another process, unreadable files).
  static Result<std::unique_ptr<Store>> Open(const std::string& dir, const StoreOptions& options);

  Store() = default;
  Store(const Store&) = delete;
  Store& operator=(const Store&) = delete;
  // Stops the writer (callers still waiting get NotReady) and closes the
  // database.
  virtual ~Store() = default;

  // Stores the batch: new names get the next ids, each triple one seq, in
  // order. Returns only after the batch is durable (WAL synced).
  // A batch whose (source, batch_id) was stored before (batch_id non-empty)
  // returns the original result with duplicate = true and writes nothing.
  // Fails, writing nothing, with InvalidArgument for an empty batch or any
  // invalid name (ValidateName; env, source and batch_id too when non-empty),
  // TooLarge over max_batch_triples, IOError when the write failed or an
  // earlier write failed (see the top of this file), NotReady while the
  // store is closing.
  virtual Result<ObserveResult> Observe(const ObserveBatch& batch) = 0;
  // Observe for each batch in their order, queued together so that they
  // commit in as few synced writes as the group limits allow; one result
  // per batch, in order, each what Observe would have returned.
  virtual std::vector<Result<ObserveResult>> ObserveMany(const std::vector<ObserveBatch>& batches) = 0;

  // Ids of known names, or nullopt. Consistent with last_seq().
  virtual std::optional<EntityId> FindEntity(std::string_view name) const = 0;
  virtual std::optional<RelationId> FindRelation(std::string_view name) const = 0;
  virtual std::optional<uint32_t> FindEnv(std::string_view name) const = 0;

  // Copies of the vocabularies, consistent with last_seq() at the moment of
  // the call (every id in the log up to that seq is in them).
  virtual Vocabulary Entities() const = 0;
  virtual Vocabulary Relations() const = 0;
  virtual Vocabulary Envs() const = 0;
  // Adds to *to the entity (relation) names of ids to->size() and up, so
  // that a copy of a prefix of the vocabulary becomes a copy of all of it,
  // consistent with last_seq() as above, without copying the names it
  // holds. REQUIRES: *to holds the first to->size() names, by id.
  virtual void ExtendEntities(Vocabulary* to) const = 0;
  virtual void ExtendRelations(Vocabulary* to) const = 0;
  virtual Vocabulary Sources() const = 0;
  virtual size_t num_entities() const = 0;
  virtual size_t num_relations() const = 0;

  // The seq of the newest durable observation; 0 when nothing was stored.
  // Seqs are dense: the log holds exactly log_start_seq()..last_seq().
  virtual Seq last_seq() const = 0;
  // The first seq the log holds: 1, or one past the records retention
  // folded into the counts (StoreOptions::retention_*). Never decreases.
  virtual Seq log_start_seq() const = 0;

  // Fleet mode: the highest ObserveBatch::stream_seq (or NoteStreamSeq)
  // durably applied; 0 when none. Never decreases.
  virtual uint64_t stream_seq() const = 0;
  // Records `seq` as applied with no observation (a message of the
  // replicated log that is not a valid batch, skipped the same way on
  // every node). A synced write; a seq not above stream_seq() writes
  // nothing. Fails with IOError as Observe.
  virtual Status NoteStreamSeq(uint64_t seq) = 0;

  // The figures a batch with this (source, batch_id) was stored with, as a
  // duplicate's reply gives them (duplicate: true); nullopt when the dedup
  // window holds no such batch. IOError or Corruption when it cannot be
  // read.
  virtual Result<std::optional<ObserveResult>> FindBatch(std::string_view source,
                                                         std::string_view batch_id) const = 0;

  // Replaces *out with the observations with seq >= max(from,
  // log_start_seq()), ascending, at most `max` of them, none beyond
  // last_seq(): a read below the log's start begins at its start (the
  // first record's seq says where). Empty when from > last_seq().
  // Fails with IOError or Corruption when a record cannot be read.
  virtual Status ReadLog(Seq from, size_t max, std::vector<LoggedObservation>* out) const = 0;

  // Whether the triple was ever observed (in memory; includes every
  // acknowledged batch).
  virtual bool IsKnown(const Triple& triple) const = 0;
  // Calls fn(name) for every known answer of a completion query with one
  // part missing, whose two given parts are named a and b: the distinct
  // tails of (a, b, ?) for kTail, heads of (?, a, b) for kHead, relations
  // of (a, ?, b) for kRelation, in the order first observed; no call when
  // there are none or a name is unknown. Takes none of the store's locks
  // (the index is append-only and read lock-free): every triple of an
  // Observe that has returned is seen, one being committed meanwhile may
  // or may not be. fn must not call into the store's writing methods.
  virtual void ForEachKnownAnswer(AnswerSlot missing, std::string_view a, std::string_view b,
                                  const std::function<void(std::string_view)>& fn) const = 0;
  // Times the triple was observed; 0 for an unknown triple.
  virtual uint64_t Count(const Triple& triple) const = 0;
  // Every observed triple once, with its count. The order is fixed while
  // the store is open: ascending by (h, r, t) as loaded at Open, then the
  // triples first observed since, in the order they were first observed.
  virtual std::vector<std::pair<Triple, uint64_t>> UniqueTriples() const = 0;
  virtual uint64_t num_unique_triples() const = 0;

  // The distinct triples observed in `env`, ascending by (h, r, t); empty
  // for an unknown env. Fails with IOError or Corruption on a read error.
  virtual Result<std::vector<Triple>> EnvTriples(std::string_view env) const = 0;
  // The same with per-env counts.
  virtual Result<std::vector<std::pair<Triple, uint64_t>>> EnvTripleCounts(std::string_view env) const = 0;

  // Replay sampling with the caller's RNG, O(log n): uniform over all
  // observations (a triple with probability count/last_seq()), or uniform
  // over the unique triples.
  // REQUIRES: last_seq() > 0.
  virtual Triple SampleObservation(std::mt19937_64& rng) const = 0;
  virtual Triple SampleUniqueTriple(std::mt19937_64& rng) const = 0;

  // Stores snapshot `version` (opaque bytes, replacing one of the same
  // version) and sets trained_through_seq() to `trained_through`. The
  // bytes go to a new file of the store's snapshots/ folder, synced,
  // outside the write-ahead log and the commit lock, so that observations
  // keep committing meanwhile; then one small synced write indexes it and
  // sets the seq, and the version's previous file, if any, is deleted. A
  // crash in between leaves the index and the previous file as they were.
  // Fails with InvalidArgument when trained_through > last_seq(), IOError
  // on a write error: when the file could not be written or synced, it is
  // removed, nothing changes and the error does not latch; a failed index
  // write latches, as a failed log write does.
  virtual Status PutSnapshot(uint64_t version, std::string_view bytes, Seq trained_through) = 0;
  // The bytes of snapshot `version`; UnknownVersion when absent, IOError on
  // a read error, Corruption when its file is missing or not of the size
  // indexed. (A store written before snapshot files keeps the bytes in a
  // column family; they are read from there until deleted or written again.)
  virtual Result<std::string> GetSnapshot(uint64_t version) const = 0;
  // The size in bytes of snapshot `version`, without reading it: the
  // indexed size, checked against its file's (Corruption when the file is
  // missing or not of that size, as GetSnapshot would say); UnknownVersion
  // when absent.
  virtual Result<uint64_t> SnapshotSize(uint64_t version) const = 0;
  // The stored versions, ascending.
  virtual std::vector<uint64_t> SnapshotVersions() const = 0;
  // Removes snapshot `version` (the index entry synced, then its file);
  // UnknownVersion when absent.
  virtual Status DeleteSnapshot(uint64_t version) = 0;

  // The version floor: no version at or below it may be given to a new
  // snapshot, stored or not. A publisher that serves versions before they
  // are persisted records the highest version it may serve here first, so
  // that a version served and then lost in a crash is never reused. 0 at
  // first. SetSnapshotVersionFloor writes it (synced; IOError on a write
  // error).
  virtual uint64_t snapshot_version_floor() const = 0;
  virtual Status SetSnapshotVersionFloor(uint64_t version) = 0;

  // The newest seq a persisted model was trained through; 0 at first.
  virtual Seq trained_through_seq() const = 0;
  // Sets it (synced). Fails with InvalidArgument when seq > last_seq().
  virtual Status SetTrainedThroughSeq(Seq seq) = 0;

  virtual StoreStats Stats() const = 0;

  // Deletes the (source, batch_id) records outside the dedup window
  // (StoreOptions::dedup_window_*) now and returns how many. Runs beside
  // Observe; a batch whose record is pruned while it is being retried is
  // stored again. IOError when the deletes cannot be written.
  virtual Result<uint64_t> PruneDedup() = 0;

  // Folds the log records past the retention horizon now (see
  // StoreOptions::retention_*) and returns how many; the background pass
  // calls it. Crash-safe: the range delete and the new log start are one
  // synced write, and the counts are not touched. With `compact`, compacts
  // the folded range away afterwards. IOError when the write fails.
  virtual Result<uint64_t> Fold(bool compact = true) = 0;

  // Full consistency check: the log is exactly log_start_seq()..last_seq()
  // with ids inside the vocabularies; the per-triple counts sum to
  // last_seq() and equal what memory holds; each per-triple and per-(env,
  // triple) count is at least its recount in the log (exactly it when
  // nothing was folded), and the (env, triple) counts of a triple sum to at
  // most its count; the metadata matches. OK, or Corruption saying what
  // differs. Reads the whole log: O(records held).
  virtual Status Verify() const = 0;
};

}  // namespace robocse
