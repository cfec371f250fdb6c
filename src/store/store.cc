#include "robocse/store.h"

#include <rocksdb/db.h>
#include <rocksdb/env.h>
#include <rocksdb/memtablerep.h>
#include <rocksdb/merge_operator.h>
#include <rocksdb/options.h>
#include <rocksdb/slice.h>
#include <rocksdb/write_batch.h>

#include <algorithm>
#include <atomic>
#include <chrono>
#include <condition_variable>
#include <cstring>
#include <deque>
#include <filesystem>
#include <map>
#include <mutex>
#include <optional>
#include <random>
#include <set>
#include <shared_mutex>
#include <thread>
#include <unordered_map>

#include "store/encoding.h"
#include "store/known_index.h"
#include "store/weighted_sampler.h"

namespace robocse {
namespace {

using store::GetBE32;
using store::GetBE64;

Status FromRocks(const rocksdb::Status& s, std::string_view what) {
  if (s.ok()) return Status::OK();
  std::string m = std::string(what) + ": " + s.ToString();
  if (s.IsCorruption()) return Status::Corruption(std::move(m));
  return Status::IOError(std::move(m));
}

// Adds little-endian uint64 counts; the counts column family's merge operator.
class CountAddOperator final : public rocksdb::AssociativeMergeOperator {
 public:
  bool Merge(const rocksdb::Slice&, const rocksdb::Slice* existing, const rocksdb::Slice& value,
             std::string* new_value, rocksdb::Logger*) const override {
    uint64_t a = 0;
    if (existing != nullptr) {
      if (existing->size() != 8) return false;
      a = store::GetLE64(existing->data());
    }
    if (value.size() != 8) return false;
    *new_value = store::EncodeLE64(a + store::GetLE64(value.data()));
    return true;
  }
  const char* Name() const override { return "robocse.CountAdd"; }
};

constexpr uint32_t kUnresolved = 0xFFFFFFFFu;

struct TripleEnvKey {
  uint32_t env;
  Triple triple;
  friend bool operator==(const TripleEnvKey&, const TripleEnvKey&) = default;
};
struct TripleEnvHash {
  size_t operator()(const TripleEnvKey& k) const noexcept {
    return TripleHash{}(k.triple) ^ (size_t{k.env} * 0x9E3779B97F4A7C15ull);
  }
};

Status ValidateBatch(const ObserveBatch& b, size_t max_triples) {
  if (b.triples.empty()) return Status::InvalidArgument("observe: the batch holds no triples");
  if (b.triples.size() > max_triples) {
    return Status::TooLarge("observe: the batch holds " + std::to_string(b.triples.size()) +
                            " triples, over the limit of " + std::to_string(max_triples));
  }
  if (!b.env.empty()) ROBOCSE_RETURN_IF_ERROR(ValidateName(b.env).WithContext("observe: env"));
  if (!b.source.empty()) ROBOCSE_RETURN_IF_ERROR(ValidateName(b.source).WithContext("observe: source"));
  if (!b.batch_id.empty()) ROBOCSE_RETURN_IF_ERROR(ValidateName(b.batch_id).WithContext("observe: batch_id"));
  static constexpr const char* kPart[3] = {"head", "relation", "tail"};
  for (size_t i = 0; i < b.triples.size(); ++i) {
    for (int j = 0; j < 3; ++j) {
      Status s = ValidateName(b.triples[i][j]);
      if (!s.ok()) {
        return s.WithContext("observe: triple " + std::to_string(i) + " " + kPart[j]);
      }
    }
  }
  return Status::OK();
}

class StoreImpl final : public Store {
 public:
  StoreImpl() = default;
  ~StoreImpl() override;

  Status Init(const std::string& dir, const StoreOptions& options);

  Result<ObserveResult> Observe(const ObserveBatch& batch) override;
  std::vector<Result<ObserveResult>> ObserveMany(const std::vector<ObserveBatch>& batches) override;

  std::optional<EntityId> FindEntity(std::string_view name) const override {
    std::shared_lock l(state_mu_);
    return entities_.Find(name);
  }
  std::optional<RelationId> FindRelation(std::string_view name) const override {
    std::shared_lock l(state_mu_);
    return relations_.Find(name);
  }
  std::optional<uint32_t> FindEnv(std::string_view name) const override {
    std::shared_lock l(state_mu_);
    return envs_.Find(name);
  }
  Vocabulary Entities() const override {
    std::shared_lock l(state_mu_);
    return entities_;
  }
  Vocabulary Relations() const override {
    std::shared_lock l(state_mu_);
    return relations_;
  }
  void ExtendEntities(Vocabulary* to) const override {
    std::shared_lock l(state_mu_);
    Extend(entities_, to);
  }
  void ExtendRelations(Vocabulary* to) const override {
    std::shared_lock l(state_mu_);
    Extend(relations_, to);
  }
  static void Extend(const Vocabulary& from, Vocabulary* to) {
    for (size_t i = to->size(); i < from.size(); ++i) to->Add(from.Name(static_cast<uint32_t>(i)));
  }
  Vocabulary Envs() const override {
    std::shared_lock l(state_mu_);
    return envs_;
  }
  Vocabulary Sources() const override {
    std::shared_lock l(state_mu_);
    return sources_;
  }
  size_t num_entities() const override {
    std::shared_lock l(state_mu_);
    return entities_.size();
  }
  size_t num_relations() const override {
    std::shared_lock l(state_mu_);
    return relations_.size();
  }
  Seq last_seq() const override {
    std::shared_lock l(state_mu_);
    return last_seq_;
  }
  Seq log_start_seq() const override {
    std::shared_lock l(state_mu_);
    return log_start_;
  }
  uint64_t stream_seq() const override {
    std::shared_lock l(state_mu_);
    return stream_seq_;
  }
  Status NoteStreamSeq(uint64_t seq) override;
  Result<std::optional<ObserveResult>> FindBatch(std::string_view source, std::string_view batch_id) const override;

  Status ReadLog(Seq from, size_t max, std::vector<LoggedObservation>* out) const override;

  bool IsKnown(const Triple& t) const override {
    std::shared_lock l(state_mu_);
    return unique_index_.count(t) != 0;
  }
  void ForEachKnownAnswer(AnswerSlot missing, std::string_view a, std::string_view b,
                          const std::function<void(std::string_view)>& fn) const override {
    known_.ForEach(missing, a, b, fn);  // lock-free
  }
  uint64_t Count(const Triple& t) const override {
    std::shared_lock l(state_mu_);
    auto it = unique_index_.find(t);
    return it == unique_index_.end() ? 0 : unique_[it->second].second;
  }
  std::vector<std::pair<Triple, uint64_t>> UniqueTriples() const override {
    std::shared_lock l(state_mu_);
    return unique_;
  }
  uint64_t num_unique_triples() const override {
    std::shared_lock l(state_mu_);
    return unique_.size();
  }
  Result<std::vector<Triple>> EnvTriples(std::string_view env) const override;
  Result<std::vector<std::pair<Triple, uint64_t>>> EnvTripleCounts(std::string_view env) const override;

  Triple SampleObservation(std::mt19937_64& rng) const override {
    std::shared_lock l(state_mu_);
    assert(sampler_.total() > 0);
    return unique_[sampler_.Sample(rng)].first;
  }
  Triple SampleUniqueTriple(std::mt19937_64& rng) const override {
    std::shared_lock l(state_mu_);
    assert(!unique_.empty());
    std::uniform_int_distribution<size_t> d(0, unique_.size() - 1);
    return unique_[d(rng)].first;
  }

  Status PutSnapshot(uint64_t version, std::string_view bytes, Seq trained_through) override;
  Result<std::string> GetSnapshot(uint64_t version) const override;
  Result<uint64_t> SnapshotSize(uint64_t version) const override;
  std::vector<uint64_t> SnapshotVersions() const override {
    std::shared_lock l(state_mu_);
    std::vector<uint64_t> out;
    out.reserve(snapshots_.size());
    for (const auto& [v, entry] : snapshots_) out.push_back(v);
    return out;
  }
  Status DeleteSnapshot(uint64_t version) override;
  Seq trained_through_seq() const override {
    std::shared_lock l(state_mu_);
    return trained_through_;
  }
  Status SetTrainedThroughSeq(Seq seq) override;
  uint64_t snapshot_version_floor() const override {
    std::shared_lock l(state_mu_);
    return version_floor_;
  }
  Status SetSnapshotVersionFloor(uint64_t version) override;

  StoreStats Stats() const override;
  Result<uint64_t> PruneDedup() override;
  Result<uint64_t> Fold(bool compact) override;
  Status Verify() const override;

 private:
  // One Observe() call waiting for the writer.
  struct Waiter {
    const ObserveBatch* batch = nullptr;
    // Ids of the batch's names as known when it was queued, resolved by the
    // caller's thread; kUnresolved for a name new at that moment.
    std::vector<std::array<uint32_t, 3>> ids;
    std::optional<Result<ObserveResult>> result;  // set by the writer before `done`
    bool done = false;                            // guarded by queue_mu_
    std::condition_variable cv;
  };

  Status Load();
  // One persisted snapshot, as the index names it.
  struct SnapshotEntry {
    uint64_t bytes = 0;
    uint64_t file_id = 0;
    bool in_file = false;  // false: a schema-1 entry, the bytes in snapshots_cf_
    friend bool operator==(const SnapshotEntry&, const SnapshotEntry&) = default;
  };
  std::string SnapshotPath(uint64_t version, uint64_t file_id) const {
    return snap_dir_ + "/" + store::SnapshotFileName(version, file_id);
  }
  std::optional<SnapshotEntry> FindSnapshot(uint64_t version) const {
    std::shared_lock l(state_mu_);
    auto it = snapshots_.find(version);
    if (it == snapshots_.end()) return std::nullopt;
    return it->second;
  }
  // read(entry) on the index entry of `version`; when it fails because the
  // entry was deleted or replaced meanwhile (its old file removed), again
  // on what the index names now. UnknownVersion when there is none.
  template <typename T, typename Read>
  Result<T> OnIndexedSnapshot(uint64_t version, Read read) const {
    std::optional<SnapshotEntry> e = FindSnapshot(version);
    for (;;) {
      if (!e) return Status::UnknownVersion("no snapshot version " + std::to_string(version));
      Result<T> got = read(*e);
      if (got.ok()) return got;
      std::optional<SnapshotEntry> now = FindSnapshot(version);
      if (now == e) return got;
      e = now;
    }
  }
  // Writes `bytes` to the file `path`, durably: a temp file synced, renamed
  // into place, the folder synced. On failure no file is left (as far as
  // the disk lets it be removed).
  Status WriteSnapshotFile(const std::string& path, std::string_view bytes);
  // Corruption unless the file of an indexed snapshot is there and of the
  // indexed size.
  Status CheckSnapshotFile(uint64_t version, const SnapshotEntry& e) const;
  // The bytes of an indexed snapshot.
  Result<std::string> ReadSnapshot(uint64_t version, const SnapshotEntry& e) const;
  // Removes from the snapshots folder what a crash can leave there: temp
  // files, and files that no index entry names.
  Status RemoveStraySnapshotFiles();
  bool DedupPassOn() const {
    return (options_.dedup_window_seconds > 0 || options_.dedup_window_observations > 0) &&
           options_.dedup_prune_every_seconds > 0;
  }
  bool RetentionPassOn() const {
    return (options_.retention_max_observations > 0 || options_.retention_max_age_seconds > 0) &&
           options_.retention_every_seconds > 0;
  }
  void WriterLoop();
  void PrunerLoop();
  int64_t NowUnixMs() const;
  void CommitGroup(const std::vector<Waiter*>& group);
  // Writes `wb` synced; on failure latches the error. REQUIRES: commit_mu_ held.
  Status WriteSynced(rocksdb::WriteBatch* wb, std::string_view what);
  Status LatchedError() const;

  // Constant after construction.
  std::string dir_;
  StoreOptions options_;
  std::unique_ptr<rocksdb::DB> db_;
  rocksdb::ColumnFamilyHandle* vocab_cf_ = nullptr;
  rocksdb::ColumnFamilyHandle* log_cf_ = nullptr;
  rocksdb::ColumnFamilyHandle* counts_cf_ = nullptr;
  rocksdb::ColumnFamilyHandle* snapshots_cf_ = nullptr;
  rocksdb::ColumnFamilyHandle* meta_cf_ = nullptr;
  rocksdb::ColumnFamilyHandle* dedup_cf_ = nullptr;
  std::vector<rocksdb::ColumnFamilyHandle*> handles_;
  rocksdb::Env* env_ = nullptr;  // the database's; snapshot files go through it too
  std::string snap_dir_;
  std::unique_ptr<rocksdb::Directory> snap_dir_handle_;
  // Serialises PutSnapshot and DeleteSnapshot, whole (taken before
  // commit_mu_): a file is written and the index switched to it by one
  // caller at a time.
  std::mutex snap_mu_;
  std::mt19937_64 file_ids_;  // guarded by snap_mu_
  std::thread writer_;
  std::thread pruner_;  // the dedup window's and retention's background passes (when a bound is on)

  // Serialises every write to the database and the in-memory update that
  // follows it, so that a holder sees the database and memory agree.
  mutable std::mutex commit_mu_;

  // Guarded by state_mu_ (written only while also holding commit_mu_, so
  // the writer reads them without state_mu_).
  mutable std::shared_mutex state_mu_;
  Vocabulary entities_, relations_, envs_, sources_;
  std::vector<std::pair<Triple, uint64_t>> unique_;
  std::unordered_map<Triple, uint32_t, TripleHash> unique_index_;
  // The known answers of each (h, r, ?), (?, r, t) and (h, ?, t), read
  // without state_mu_ (written under it, like the members above).
  store::KnownIndex known_;
  // Indexes a triple seen for the first time. REQUIRES: state_mu_ held
  // exclusively (or not yet shared).
  void AddUnique(const Triple& t, uint64_t count) {
    unique_index_.emplace(t, static_cast<uint32_t>(unique_.size()));
    unique_.emplace_back(t, count);
    known_.Add(t, entities_, relations_);
  }
  store::WeightedSampler sampler_;  // weights: unique_[i].second
  Seq last_seq_ = 0;
  Seq log_start_ = 1;  // retention has folded the records below it
  uint64_t stream_seq_ = 0;  // fleet mode: the replicated log's seq applied
  // Seq -> Unix ms of the commit group starting there, a mark at most every
  // retention_mark_seconds (meta "seq_time:"); the age horizon's clock.
  std::map<Seq, int64_t> seq_times_;
  int64_t last_mark_ms_ = 0;
  uint64_t folds_ = 0;
  Seq trained_through_ = 0;
  uint64_t version_floor_ = 0;
  std::map<uint64_t, SnapshotEntry> snapshots_;  // by version, as the index says
  uint32_t schema_on_disk_ = kStoreSchemaVersion;  // 1 until the first snapshot file is indexed
  Status latched_;
  // Stats since open.
  uint64_t commit_groups_ = 0, batches_committed_ = 0, duplicates_ = 0, observations_committed_ = 0,
           write_errors_ = 0;
  std::atomic<uint64_t> dedup_pruned_{0};

  // Guarded by queue_mu_.
  std::mutex queue_mu_;
  std::condition_variable queue_cv_;
  std::condition_variable pruner_cv_;  // wakes the pruner to stop
  std::deque<Waiter*> queue_;
  bool stopping_ = false;
};

StoreImpl::~StoreImpl() {
  {
    std::lock_guard l(queue_mu_);
    stopping_ = true;
  }
  queue_cv_.notify_all();
  pruner_cv_.notify_all();
  // A retention pass compacting a folded range stops at once.
  if (db_ != nullptr) db_->DisableManualCompaction();
  if (writer_.joinable()) writer_.join();
  if (pruner_.joinable()) pruner_.join();
  if (db_ != nullptr) {
    for (auto* h : handles_) db_->DestroyColumnFamilyHandle(h).PermitUncheckedError();
    db_->Close().PermitUncheckedError();
  }
}

Status StoreImpl::Init(const std::string& dir, const StoreOptions& options) {
  dir_ = dir;
  options_ = options;
  rocksdb::DBOptions dbo;
  dbo.create_if_missing = options.create_if_missing;
  dbo.create_missing_column_families = options.create_if_missing;
  dbo.manual_wal_flush = false;  // every synced write reaches the WAL file itself
  dbo.max_background_jobs = 2;
  dbo.keep_log_file_num = 5;
  // A write-ahead-log file is deleted only once every column family with
  // writes in it has flushed them; the quiet ones (vocabulary, snapshots,
  // meta) would keep the busy log's files alive without a bound. Past it,
  // RocksDB flushes the column families holding the oldest file.
  dbo.max_total_wal_size = uint64_t{64} << 20;
  // One writer thread commits observations, so nothing is lost by inserting
  // into memtables from one thread; it lets the counts use a vector memtable.
  dbo.allow_concurrent_memtable_write = false;
  if (options.env != nullptr) dbo.env = options.env;

  rocksdb::ColumnFamilyOptions cfo;
  cfo.write_buffer_size = options.write_buffer_bytes;
  rocksdb::ColumnFamilyOptions counts_cfo = cfo;
  counts_cfo.merge_operator = std::make_shared<CountAddOperator>();
  // Count keys arrive in random order, two per observation, and are read
  // back only by whole-range scans (open, EnvTriples, Verify): an unsorted
  // vector memtable makes each insert O(1) and sorts once per scan or flush.
  counts_cfo.memtable_factory = std::make_shared<rocksdb::VectorRepFactory>();
  // The log takes range deletes (retention), so it must not use
  // memtable_insert_with_hint_prefix_extractor: before RocksDB 9.2 its
  // hints are shared between the point and range-delete memtables and a
  // DeleteRange corrupts the skiplist (facebook/rocksdb#5118, #12558).
  rocksdb::ColumnFamilyOptions log_cfo = cfo;

  std::vector<rocksdb::ColumnFamilyDescriptor> cfs = {
      {rocksdb::kDefaultColumnFamilyName, cfo}, {store::kVocabCf, cfo},   {store::kLogCf, log_cfo},
      {store::kCountsCf, counts_cfo},           {store::kSnapshotsCf, cfo}, {store::kMetaCf, cfo},
      {store::kDedupCf, cfo}};
  rocksdb::DB* raw = nullptr;
  rocksdb::Status s = rocksdb::DB::Open(dbo, dir, cfs, &handles_, &raw);
  if (!s.ok()) return FromRocks(s, "open store " + dir);
  db_.reset(raw);
  vocab_cf_ = handles_[1];
  log_cf_ = handles_[2];
  counts_cf_ = handles_[3];
  snapshots_cf_ = handles_[4];
  meta_cf_ = handles_[5];
  dedup_cf_ = handles_[6];

  env_ = dbo.env != nullptr ? dbo.env : rocksdb::Env::Default();
  snap_dir_ = dir + "/" + store::kSnapshotDir;
  ROBOCSE_RETURN_IF_ERROR(FromRocks(env_->CreateDirIfMissing(snap_dir_), "create " + snap_dir_));
  {
    // The folder's own entry is durable before any index entry names a file in it.
    std::unique_ptr<rocksdb::Directory> parent;
    ROBOCSE_RETURN_IF_ERROR(FromRocks(env_->NewDirectory(dir, &parent), "open " + dir));
    ROBOCSE_RETURN_IF_ERROR(FromRocks(parent->Fsync(), "sync " + dir));
  }
  ROBOCSE_RETURN_IF_ERROR(FromRocks(env_->NewDirectory(snap_dir_, &snap_dir_handle_), "open " + snap_dir_));
  file_ids_.seed(std::random_device{}() ^
                 static_cast<uint64_t>(std::chrono::steady_clock::now().time_since_epoch().count()));
  ROBOCSE_RETURN_IF_ERROR(Load().WithContext("open store " + dir));
  if (options.verify_on_open) ROBOCSE_RETURN_IF_ERROR(Verify().WithContext("open store " + dir));
  writer_ = std::thread([this] { WriterLoop(); });
  if (DedupPassOn() || RetentionPassOn()) pruner_ = std::thread([this] { PrunerLoop(); });
  return Status::OK();
}

bool CfIsEmpty(rocksdb::DB* db, rocksdb::ColumnFamilyHandle* cf) {
  std::unique_ptr<rocksdb::Iterator> it(db->NewIterator(rocksdb::ReadOptions(), cf));
  it->SeekToFirst();
  return !it->Valid();
}

Status StoreImpl::Load() {
  rocksdb::ReadOptions ro;
  std::string v;
  rocksdb::Status s = db_->Get(ro, meta_cf_, store::kMetaSchemaVersion, &v);
  if (s.IsNotFound()) {
    for (auto* cf : {vocab_cf_, log_cf_, counts_cf_, snapshots_cf_, meta_cf_, dedup_cf_}) {
      if (!CfIsEmpty(db_.get(), cf)) {
        return Status::Corruption("the database holds data but no schema version");
      }
    }
    rocksdb::WriteBatch wb;
    wb.Put(meta_cf_, store::kMetaSchemaVersion, store::EncodeLE32(kStoreSchemaVersion));
    wb.Put(meta_cf_, store::kMetaNextSeq, store::EncodeLE64(1));
    wb.Put(meta_cf_, store::kMetaTrainedThrough, store::EncodeLE64(0));
    rocksdb::WriteOptions wo;
    wo.sync = true;
    return FromRocks(db_->Write(wo, &wb), "write schema version");
  }
  ROBOCSE_RETURN_IF_ERROR(FromRocks(s, "read schema version"));
  auto version = store::DecodeLE32(v);
  if (!version) return Status::Corruption("the schema version record is not 4 bytes");
  if (*version != kStoreSchemaVersion && *version != 1) {
    return Status::Corruption("unknown schema version " + std::to_string(*version) + " (this build reads 1 to " +
                              std::to_string(kStoreSchemaVersion) + ")");
  }
  // Version 1 reads as it is (its snapshots stay in their column family
  // until deleted); the first snapshot file indexed raises it.
  schema_on_disk_ = *version;

  // Vocabularies: ids must be dense from 0 per kind.
  {
    std::unique_ptr<rocksdb::Iterator> it(db_->NewIterator(ro, vocab_cf_));
    for (it->SeekToFirst(); it->Valid(); it->Next()) {
      rocksdb::Slice k = it->key();
      if (k.size() != 5) return Status::Corruption("vocab key of " + std::to_string(k.size()) + " bytes");
      Vocabulary* voc = nullptr;
      switch (k[0]) {
        case store::kEntityKind: voc = &entities_; break;
        case store::kRelationKind: voc = &relations_; break;
        case store::kEnvKind: voc = &envs_; break;
        case store::kSourceKind: voc = &sources_; break;
        default: return Status::Corruption("vocab key of unknown kind");
      }
      const uint32_t id = GetBE32(k.data() + 1);
      if (id != voc->size()) {
        return Status::Corruption(std::string("vocab kind '") + k[0] + "': id " + std::to_string(id) +
                                  " where " + std::to_string(voc->size()) + " was expected (ids not dense)");
      }
      std::string_view name(it->value().data(), it->value().size());
      ROBOCSE_RETURN_IF_ERROR(ValidateName(name).WithContext("vocab id " + std::to_string(id)));
      if (voc->Find(name)) return Status::Corruption("vocab name given two ids: " + std::string(name));
      voc->Add(name);
    }
    ROBOCSE_RETURN_IF_ERROR(FromRocks(it->status(), "read vocabularies"));
  }

  // Per-triple counts.
  {
    std::vector<uint64_t> weights;
    std::unique_ptr<rocksdb::Iterator> it(db_->NewIterator(ro, counts_cf_));
    const std::string prefix(1, store::kTripleCountPrefix);
    for (it->Seek(prefix); it->Valid() && it->key().starts_with(prefix); it->Next()) {
      if (it->key().size() != 13) return Status::Corruption("triple count key of wrong size");
      auto c = store::DecodeLE64(std::string_view(it->value().data(), it->value().size()));
      if (!c || *c == 0) return Status::Corruption("triple count value damaged");
      const Triple t = store::DecodeTripleAt(it->key().data() + 1);
      if (t.h >= entities_.size() || t.t >= entities_.size() || t.r >= relations_.size()) {
        return Status::Corruption("a counted triple names an id outside the vocabulary");
      }
      AddUnique(t, *c);
      weights.push_back(*c);
    }
    ROBOCSE_RETURN_IF_ERROR(FromRocks(it->status(), "read counts"));
    sampler_.Assign(weights);
  }

  // Last seq and the log's start, and the log's ends that must agree.
  s = db_->Get(ro, meta_cf_, store::kMetaLogStart, &v);
  if (!s.IsNotFound()) {
    ROBOCSE_RETURN_IF_ERROR(FromRocks(s, "read log start"));
    auto start = store::DecodeLE64(v);
    if (!start || *start < 1) return Status::Corruption("log start record damaged");
    log_start_ = *start;
  }
  s = db_->Get(ro, meta_cf_, store::kMetaStreamSeq, &v);
  if (!s.IsNotFound()) {
    ROBOCSE_RETURN_IF_ERROR(FromRocks(s, "read stream seq"));
    auto applied = store::DecodeLE64(v);
    if (!applied) return Status::Corruption("stream seq record damaged");
    stream_seq_ = *applied;
  }
  s = db_->Get(ro, meta_cf_, store::kMetaNextSeq, &v);
  ROBOCSE_RETURN_IF_ERROR(FromRocks(s, "read next seq"));
  auto next = store::DecodeLE64(v);
  if (!next || *next < 1 || *next < log_start_) return Status::Corruption("next seq record damaged");
  last_seq_ = *next - 1;
  {
    std::unique_ptr<rocksdb::Iterator> it(db_->NewIterator(ro, log_cf_));
    it->SeekToLast();
    ROBOCSE_RETURN_IF_ERROR(FromRocks(it->status(), "read log"));
    const bool empty = !it->Valid();
    if (!empty && it->key().size() != 8) return Status::Corruption("log key of wrong size");
    const Seq last_key = empty ? 0 : GetBE64(it->key().data());
    it->SeekToFirst();
    ROBOCSE_RETURN_IF_ERROR(FromRocks(it->status(), "read log"));
    if (!empty && (!it->Valid() || it->key().size() != 8)) return Status::Corruption("log key of wrong size");
    const Seq first_key = empty ? 0 : GetBE64(it->key().data());
    if (empty ? log_start_ != last_seq_ + 1 : (last_key != last_seq_ || first_key != log_start_)) {
      return Status::Corruption("next seq and log start records (" + std::to_string(last_seq_ + 1) + ", " +
                                std::to_string(log_start_) + ") disagree with the log's ends (" +
                                (empty ? std::string("empty") : std::to_string(first_key) + ".." +
                                                                    std::to_string(last_key)) + ")");
    }
  }
  if (sampler_.total() != last_seq_) {
    return Status::Corruption("counts sum to " + std::to_string(sampler_.total()) + " but the log holds " +
                              std::to_string(last_seq_) + " observations");
  }
  s = db_->Get(ro, meta_cf_, store::kMetaTrainedThrough, &v);
  ROBOCSE_RETURN_IF_ERROR(FromRocks(s, "read trained-through seq"));
  auto tt = store::DecodeLE64(v);
  if (!tt || *tt > last_seq_) return Status::Corruption("trained-through seq record damaged");
  trained_through_ = *tt;
  s = db_->Get(ro, meta_cf_, store::kMetaVersionFloor, &v);
  if (!s.IsNotFound()) {
    ROBOCSE_RETURN_IF_ERROR(FromRocks(s, "read snapshot version floor"));
    auto floor = store::DecodeLE64(v);
    if (!floor) return Status::Corruption("snapshot version floor record damaged");
    version_floor_ = *floor;
  }

  {
    std::unique_ptr<rocksdb::Iterator> it(db_->NewIterator(ro, meta_cf_));
    const std::string_view prefix = store::kMetaSnapshotPrefix;
    for (it->Seek(rocksdb::Slice(prefix.data(), prefix.size()));
         it->Valid() && it->key().starts_with(rocksdb::Slice(prefix.data(), prefix.size())); it->Next()) {
      if (it->key().size() != prefix.size() + 8) return Status::Corruption("snapshot index key of wrong size");
      const std::string_view value(it->value().data(), it->value().size());
      SnapshotEntry e;
      if (value.size() == 16) {
        e.bytes = store::GetLE64(value.data());
        e.file_id = store::GetLE64(value.data() + 8);
        e.in_file = true;
      } else if (value.size() == 8) {
        e.bytes = store::GetLE64(value.data());
      } else {
        return Status::Corruption("snapshot index record damaged");
      }
      snapshots_[GetBE64(it->key().data() + prefix.size())] = e;
    }
    ROBOCSE_RETURN_IF_ERROR(FromRocks(it->status(), "read snapshot index"));
  }
  ROBOCSE_RETURN_IF_ERROR(RemoveStraySnapshotFiles());
  {
    std::unique_ptr<rocksdb::Iterator> it(db_->NewIterator(ro, meta_cf_));
    const std::string_view prefix = store::kMetaSeqTimePrefix;
    const rocksdb::Slice p(prefix.data(), prefix.size());
    for (it->Seek(p); it->Valid() && it->key().starts_with(p); it->Next()) {
      auto ms = store::DecodeLE64(std::string_view(it->value().data(), it->value().size()));
      if (it->key().size() != prefix.size() + 8 || !ms) return Status::Corruption("seq time mark damaged");
      seq_times_[GetBE64(it->key().data() + prefix.size())] = static_cast<int64_t>(*ms);
    }
    ROBOCSE_RETURN_IF_ERROR(FromRocks(it->status(), "read seq time marks"));
    if (!seq_times_.empty()) last_mark_ms_ = seq_times_.rbegin()->second;
  }
  return Status::OK();
}

Status StoreImpl::LatchedError() const {
  if (latched_.ok()) return latched_;
  return Status::IOError("the store refuses writes after an earlier write error (reopen it): " +
                         latched_.message());
}

std::vector<Result<ObserveResult>> StoreImpl::ObserveMany(const std::vector<ObserveBatch>& batches) {
  std::vector<std::optional<Result<ObserveResult>>> early(batches.size());
  std::vector<std::unique_ptr<Waiter>> waiters(batches.size());
  {
    std::shared_lock l(state_mu_);
    for (size_t b = 0; b < batches.size(); ++b) {
      if (Status v = ValidateBatch(batches[b], options_.max_batch_triples); !v.ok()) {
        early[b].emplace(v);
        continue;
      }
      auto w = std::make_unique<Waiter>();
      w->batch = &batches[b];
      w->ids.resize(batches[b].triples.size());
      for (size_t i = 0; i < batches[b].triples.size(); ++i) {
        const auto& x = batches[b].triples[i];
        w->ids[i] = {entities_.Find(x[0]).value_or(kUnresolved), relations_.Find(x[1]).value_or(kUnresolved),
                     entities_.Find(x[2]).value_or(kUnresolved)};
      }
      waiters[b] = std::move(w);
    }
  }
  {
    std::unique_lock l(queue_mu_);
    if (stopping_) {
      for (size_t b = 0; b < batches.size(); ++b) {
        if (!early[b]) early[b].emplace(Status::NotReady("the store is closing"));
      }
    } else {
      const bool was_empty = queue_.empty();
      for (auto& w : waiters) {
        if (w) queue_.push_back(w.get());
      }
      if (was_empty && !queue_.empty()) queue_cv_.notify_one();
      for (auto& w : waiters) {
        if (w) w->cv.wait(l, [&] { return w->done; });
      }
    }
  }
  std::vector<Result<ObserveResult>> out;
  out.reserve(batches.size());
  for (size_t b = 0; b < batches.size(); ++b) {
    out.push_back(early[b] ? std::move(*early[b]) : std::move(*waiters[b]->result));
  }
  return out;
}

Result<ObserveResult> StoreImpl::Observe(const ObserveBatch& batch) {
  ROBOCSE_RETURN_IF_ERROR(ValidateBatch(batch, options_.max_batch_triples));
  Waiter w;
  w.batch = &batch;
  // Name lookups run here, in parallel across callers; ids never change,
  // so they stay right however long the batch waits.
  w.ids.resize(batch.triples.size());
  {
    std::shared_lock l(state_mu_);
    for (size_t i = 0; i < batch.triples.size(); ++i) {
      const auto& x = batch.triples[i];
      w.ids[i] = {entities_.Find(x[0]).value_or(kUnresolved), relations_.Find(x[1]).value_or(kUnresolved),
                  entities_.Find(x[2]).value_or(kUnresolved)};
    }
  }
  std::unique_lock l(queue_mu_);
  if (stopping_) return Status::NotReady("the store is closing");
  queue_.push_back(&w);
  if (queue_.size() == 1) queue_cv_.notify_one();
  w.cv.wait(l, [&] { return w.done; });
  return std::move(*w.result);
}

int64_t StoreImpl::NowUnixMs() const {
  if (options_.clock_unix_ms) return options_.clock_unix_ms();
  return std::chrono::duration_cast<std::chrono::milliseconds>(std::chrono::system_clock::now().time_since_epoch())
      .count();
}

void StoreImpl::PrunerLoop() {
  using Clock = std::chrono::steady_clock;
  auto period = [](double seconds) {
    return std::chrono::duration_cast<Clock::duration>(std::chrono::duration<double>(seconds));
  };
  const bool dedup = DedupPassOn(), retention = RetentionPassOn();
  const auto dedup_period = period(options_.dedup_prune_every_seconds);
  const auto retention_period = period(options_.retention_every_seconds);
  auto next_dedup = Clock::now() + dedup_period, next_fold = Clock::now() + retention_period;
  std::unique_lock l(queue_mu_);
  for (;;) {
    const auto wake = dedup && retention ? std::min(next_dedup, next_fold) : dedup ? next_dedup : next_fold;
    if (pruner_cv_.wait_until(l, wake, [this] { return stopping_; })) return;
    l.unlock();
    // A failed pass is tried again at the next period; the records stay.
    const auto now = Clock::now();
    if (dedup && now >= next_dedup) {
      (void)PruneDedup();
      next_dedup = now + dedup_period;
    }
    if (retention && now >= next_fold) {
      (void)Fold(true);
      next_fold = Clock::now() + retention_period;
    }
    l.lock();
  }
}

Result<uint64_t> StoreImpl::Fold(bool compact) {
  const int64_t now_ms = NowUnixMs();
  Seq from, through;
  {
    std::lock_guard commit(commit_mu_);
    // Members written under commit_mu_ only: read here without state_mu_.
    Seq target = 0;
    if (options_.retention_max_observations > 0 && last_seq_ > options_.retention_max_observations) {
      target = last_seq_ - options_.retention_max_observations;
    }
    if (options_.retention_max_age_seconds > 0) {
      const int64_t oldest_ms = now_ms - static_cast<int64_t>(options_.retention_max_age_seconds * 1000.0);
      // The newest mark stored before the horizon: every record below its
      // seq was stored before it.
      for (auto it = seq_times_.begin(); it != seq_times_.end() && it->second < oldest_ms; ++it) {
        target = std::max<Seq>(target, it->first - 1);
      }
    }
    target = std::min(target, trained_through_);
    if (target < log_start_) return uint64_t{0};
    from = log_start_;
    through = target;
    rocksdb::WriteBatch wb;
    wb.DeleteRange(log_cf_, store::LogKey(from), store::LogKey(through + 1));
    wb.Put(meta_cf_, store::kMetaLogStart, store::EncodeLE64(through + 1));
    // Marks below the new start are no longer needed; the newest of them
    // is kept so the age of the records after it stays known.
    auto keep = seq_times_.upper_bound(through + 1);
    if (keep != seq_times_.begin()) --keep;
    for (auto it = seq_times_.begin(); it != keep; ++it) wb.Delete(meta_cf_, store::SeqTimeKey(it->first));
    {
      // Readers clamp to the new start before the range goes, so none of
      // them looks for a record being deleted.
      std::unique_lock l(state_mu_);
      log_start_ = through + 1;
    }
    ROBOCSE_RETURN_IF_ERROR(WriteSynced(&wb, "fold the log"));
    std::unique_lock l(state_mu_);
    seq_times_.erase(seq_times_.begin(), keep);
    ++folds_;
  }
  if (compact) {
    const std::string lo = store::LogKey(from), hi = store::LogKey(through + 1);
    rocksdb::Slice b(lo), e(hi);
    rocksdb::CompactRangeOptions co;
    co.exclusive_manual_compaction = false;
    co.bottommost_level_compaction = rocksdb::BottommostLevelCompaction::kForceOptimized;
    // A failed compaction leaves tombstones that later compactions drop.
    db_->CompactRange(co, log_cf_, &b, &e).PermitUncheckedError();
  }
  return uint64_t{through - from + 1};
}

Result<uint64_t> StoreImpl::PruneDedup() {
  const bool by_time = options_.dedup_window_seconds > 0;
  const uint64_t window = options_.dedup_window_observations;
  if (!by_time && window == 0) return uint64_t{0};
  const int64_t oldest_ms = NowUnixMs() - static_cast<int64_t>(options_.dedup_window_seconds * 1000.0);
  Seq last;
  {
    std::shared_lock l(state_mu_);
    last = last_seq_;
  }
  // A record expires once `window` or more observations came after its
  // batch's last one.
  const bool by_count = window > 0 && last >= window;
  const Seq newest_expired = by_count ? last - window : 0;
  uint64_t pruned = 0;
  rocksdb::WriteBatch wb;
  auto flush = [&]() -> Status {
    if (wb.Count() == 0) return Status::OK();
    rocksdb::WriteOptions wo;
    wo.sync = true;
    ROBOCSE_RETURN_IF_ERROR(FromRocks(db_->Write(wo, &wb), "prune dedup records"));
    pruned += wb.Count();
    wb.Clear();
    return Status::OK();
  };
  std::unique_ptr<rocksdb::Iterator> it(db_->NewIterator(rocksdb::ReadOptions(), dedup_cf_));
  for (it->SeekToFirst(); it->Valid(); it->Next()) {
    const rocksdb::Slice v = it->value();
    if (!store::IsDedupValue(v.size())) continue;  // Verify reports it
    const Seq batch_last = store::GetLE64(v.data() + 8);
    const bool timed = v.size() == store::kDedupValueTimedBytes;
    const int64_t stored_ms = timed ? static_cast<int64_t>(store::GetLE64(v.data() + 20)) : 0;
    const bool expired = (by_count && batch_last <= newest_expired) || (by_time && timed && stored_ms < oldest_ms);
    if (!expired) continue;
    wb.Delete(dedup_cf_, it->key());
    if (wb.Count() >= 4096) ROBOCSE_RETURN_IF_ERROR(flush());
  }
  ROBOCSE_RETURN_IF_ERROR(FromRocks(it->status(), "prune dedup records: read"));
  ROBOCSE_RETURN_IF_ERROR(flush());
  dedup_pruned_.fetch_add(pruned, std::memory_order_relaxed);
  return pruned;
}

void StoreImpl::WriterLoop() {
  std::vector<Waiter*> group;
  for (;;) {
    group.clear();
    {
      std::unique_lock l(queue_mu_);
      queue_cv_.wait(l, [&] { return stopping_ || !queue_.empty(); });
      if (stopping_) {
        for (Waiter* w : queue_) {
          w->result.emplace(Status::NotReady("the store is closing"));
          w->done = true;
          w->cv.notify_one();
        }
        queue_.clear();
        return;
      }
      size_t n = 0;
      while (!queue_.empty()) {
        const size_t k = queue_.front()->batch->triples.size();
        if (!group.empty() && n + k > options_.max_group_triples) break;
        n += k;
        group.push_back(queue_.front());
        queue_.pop_front();
      }
    }
    CommitGroup(group);
    {
      std::lock_guard l(queue_mu_);
      for (Waiter* w : group) {
        w->done = true;
        w->cv.notify_one();
      }
    }
  }
}

Result<std::optional<ObserveResult>> StoreImpl::FindBatch(std::string_view source,
                                                         std::string_view batch_id) const {
  std::string v;
  rocksdb::Status s = db_->Get(rocksdb::ReadOptions(), dedup_cf_, store::DedupKey(source, batch_id), &v);
  if (s.IsNotFound()) return std::optional<ObserveResult>();
  ROBOCSE_RETURN_IF_ERROR(FromRocks(s, "read dedup record"));
  if (!store::IsDedupValue(v.size())) return Status::Corruption("dedup record damaged");
  ObserveResult r;
  r.first_seq = store::GetLE64(v.data());
  r.last_seq = store::GetLE64(v.data() + 8);
  r.accepted = store::GetLE32(v.data() + 16);
  r.duplicate = true;
  return std::optional<ObserveResult>(r);
}

Status StoreImpl::NoteStreamSeq(uint64_t seq) {
  // Through the writer's queue would order it with Observe; its one caller
  // (the fleet's consumer) calls both from one thread, in stream order.
  if (seq <= stream_seq()) return Status::OK();
  rocksdb::WriteBatch wb;
  wb.Put(meta_cf_, store::kMetaStreamSeq, store::EncodeLE64(seq));
  ROBOCSE_RETURN_IF_ERROR(WriteSynced(&wb, "note the replicated log's seq"));
  std::unique_lock l(state_mu_);
  stream_seq_ = std::max(stream_seq_, seq);
  return Status::OK();
}

Status StoreImpl::WriteSynced(rocksdb::WriteBatch* wb, std::string_view what) {
  {
    std::shared_lock l(state_mu_);
    if (!latched_.ok()) return LatchedError();
  }
  rocksdb::WriteOptions wo;
  wo.sync = true;
  rocksdb::Status s = db_->Write(wo, wb);
  if (s.ok()) return Status::OK();
  Status err = Status::IOError(std::string(what) + ": " + s.ToString());
  std::unique_lock l(state_mu_);
  latched_ = err;
  ++write_errors_;
  return err;
}

// Resolves names to ids for one commit group: known names from the store's
// vocabulary, new ones numbered after it in order of first appearance.
class GroupNames {
 public:
  explicit GroupNames(const Vocabulary* base) : base_(base) {}
  uint32_t Id(const std::string& name) {
    if (auto id = base_->Find(name)) return *id;
    auto [it, inserted] = added_.try_emplace(name, static_cast<uint32_t>(base_->size() + order_.size()));
    if (inserted) order_.push_back(&it->first);
    return it->second;
  }
  // New names in id order.
  const std::vector<const std::string*>& added() const { return order_; }

 private:
  const Vocabulary* base_;
  std::unordered_map<std::string, uint32_t> added_;
  std::vector<const std::string*> order_;
};

void StoreImpl::CommitGroup(const std::vector<Waiter*>& group) {
  std::lock_guard commit(commit_mu_);
  {
    std::shared_lock l(state_mu_);
    if (!latched_.ok()) {
      for (Waiter* w : group) w->result.emplace(LatchedError());
      return;
    }
  }
  // state_ members are only written under commit_mu_, which this thread
  // holds: reading them here needs no state_mu_.
  GroupNames ents(&entities_), rels(&relations_), envs(&envs_), srcs(&sources_);
  struct Delta {
    uint64_t add = 0;
    uint32_t index = kUnresolved;  // in unique_, or kUnresolved for a new triple
  };
  using DeltaMap = std::unordered_map<Triple, Delta, TripleHash>;
  DeltaMap deltas;
  std::vector<DeltaMap::value_type*> new_triples;  // first-seen order; map nodes are stable
  std::unordered_map<TripleEnvKey, uint64_t, TripleEnvHash> env_deltas;
  std::unordered_map<std::string, ObserveResult> dedup_in_group;
  std::vector<size_t> stored;  // indices in `group` that write records
  size_t n_obs = 0;
  for (const Waiter* w : group) n_obs += w->batch->triples.size();
  rocksdb::WriteBatch wb(n_obs * 96 + 256);
  Seq seq = last_seq_ + 1;
  deltas.reserve(n_obs);
  std::string key, value;
  key.reserve(8);
  value.reserve(store::kLogValueBytes);
  store::LogRecord rec;
  const int64_t now_ms = NowUnixMs();

  for (size_t gi = 0; gi < group.size(); ++gi) {
    Waiter* w = group[gi];
    const ObserveBatch& b = *w->batch;
    std::string dkey;
    if (!b.batch_id.empty()) {
      dkey = store::DedupKey(b.source, b.batch_id);
      if (auto it = dedup_in_group.find(dkey); it != dedup_in_group.end()) {
        ObserveResult r = it->second;
        r.duplicate = true;
        w->result.emplace(r);
        continue;
      }
      std::string old;
      rocksdb::Status s = db_->Get(rocksdb::ReadOptions(), dedup_cf_, dkey, &old);
      if (s.ok()) {
        if (!store::IsDedupValue(old.size())) {
          w->result.emplace(Status::Corruption("observe: dedup record damaged"));
          continue;
        }
        ObserveResult r;
        r.first_seq = store::GetLE64(old.data());
        r.last_seq = store::GetLE64(old.data() + 8);
        r.accepted = store::GetLE32(old.data() + 16);
        r.duplicate = true;
        w->result.emplace(r);
        continue;
      }
      if (!s.IsNotFound()) {
        w->result.emplace(FromRocks(s, "observe: read dedup record"));
        continue;
      }
    }
    rec.env = b.env.empty() ? kNoEnv : envs.Id(b.env);
    rec.source = b.source.empty() ? kNoSource : srcs.Id(b.source);
    rec.time_unix_ms = b.time_unix_ms;
    ObserveResult r;
    r.first_seq = seq;
    for (size_t i = 0; i < b.triples.size(); ++i) {
      const auto& x = b.triples[i];
      const auto& id = w->ids[i];
      rec.triple = Triple{id[0] != kUnresolved ? id[0] : ents.Id(x[0]), id[1] != kUnresolved ? id[1] : rels.Id(x[1]),
                          id[2] != kUnresolved ? id[2] : ents.Id(x[2])};
      key.clear();
      store::PutBE64(&key, seq++);
      store::EncodeLogValue(rec, &value);
      wb.Put(log_cf_, key, value);
      auto [it, inserted] = deltas.try_emplace(rec.triple);
      if (inserted) {
        auto u = unique_index_.find(rec.triple);
        if (u == unique_index_.end()) {
          new_triples.push_back(&*it);
        } else {
          it->second.index = u->second;
        }
      }
      ++it->second.add;
      if (rec.env != kNoEnv) ++env_deltas[TripleEnvKey{rec.env, rec.triple}];
    }
    r.last_seq = seq - 1;
    r.accepted = static_cast<uint32_t>(b.triples.size());
    r.duplicate = false;
    if (!dkey.empty()) {
      wb.Put(dedup_cf_, dkey, store::EncodeDedupValue(r.first_seq, r.last_seq, r.accepted, now_ms));
      dedup_in_group.emplace(std::move(dkey), r);
    }
    w->result.emplace(r);
    stored.push_back(gi);
  }

  // The replicated log's seq of the group's batches (duplicates included).
  uint64_t group_stream = 0;
  for (const Waiter* w : group) {
    if (w->result->ok()) group_stream = std::max(group_stream, w->batch->stream_seq);
  }
  const bool stream_moves = group_stream > stream_seq_;
  if (stream_moves) wb.Put(meta_cf_, store::kMetaStreamSeq, store::EncodeLE64(group_stream));

  if (stored.empty()) {  // only duplicates and refusals: nothing to write but the stream seq
    if (stream_moves) {
      if (Status ws = WriteSynced(&wb, "observe: synced write"); !ws.ok()) {
        for (Waiter* w : group) w->result.emplace(ws);
        return;
      }
    }
    std::unique_lock l(state_mu_);
    if (stream_moves) stream_seq_ = group_stream;
    for (Waiter* w : group) duplicates_ += w->result->ok() ? 1 : 0;
    return;
  }

  auto put_names = [&](const GroupNames& g, char kind, const Vocabulary& base) {
    for (size_t i = 0; i < g.added().size(); ++i) {
      wb.Put(vocab_cf_, store::VocabKey(kind, static_cast<uint32_t>(base.size() + i)), *g.added()[i]);
    }
  };
  put_names(ents, store::kEntityKind, entities_);
  put_names(rels, store::kRelationKind, relations_);
  put_names(envs, store::kEnvKind, envs_);
  put_names(srcs, store::kSourceKind, sources_);
  for (const auto& [t, d] : deltas) {
    const uint64_t total = (d.index == kUnresolved ? 0 : unique_[d.index].second) + d.add;
    wb.Put(counts_cf_, store::TripleCountKey(t), store::EncodeLE64(total));
  }
  for (const auto& [k, d] : env_deltas) {
    wb.Merge(counts_cf_, store::EnvTripleCountKey(k.env, k.triple), store::EncodeLE64(d));
  }
  wb.Put(meta_cf_, store::kMetaNextSeq, store::EncodeLE64(seq));
  const Seq group_first = last_seq_ + 1;
  const bool mark = options_.retention_max_age_seconds > 0 &&
                    (seq_times_.empty() ||
                     now_ms - last_mark_ms_ >= static_cast<int64_t>(options_.retention_mark_seconds * 1000.0));
  if (mark) wb.Put(meta_cf_, store::SeqTimeKey(group_first), store::EncodeLE64(static_cast<uint64_t>(now_ms)));

  Status ws = WriteSynced(&wb, "observe: synced write");
  if (!ws.ok()) {
    // Nothing of this group is acknowledged; duplicates of batches from this
    // same group are not durable either.
    for (Waiter* w : group) w->result.emplace(ws);
    return;
  }

  std::unique_lock l(state_mu_);
  for (const std::string* n : ents.added()) entities_.Add(*n);
  for (const std::string* n : rels.added()) relations_.Add(*n);
  for (const std::string* n : envs.added()) envs_.Add(*n);
  for (const std::string* n : srcs.added()) sources_.Add(*n);
  for (const auto& [t, d] : deltas) {
    if (d.index == kUnresolved) continue;
    unique_[d.index].second += d.add;
    sampler_.Add(d.index, d.add);
  }
  for (const auto* n : new_triples) {
    AddUnique(n->first, n->second.add);
    sampler_.Append(n->second.add);
  }
  last_seq_ = seq - 1;
  if (stream_moves) stream_seq_ = group_stream;
  if (mark) {
    seq_times_[group_first] = now_ms;
    last_mark_ms_ = now_ms;
  }
  ++commit_groups_;
  batches_committed_ += stored.size();
  for (Waiter* w : group) duplicates_ += (w->result->ok() && w->result->value().duplicate) ? 1 : 0;
  observations_committed_ += last_seq_ + 1 - group[stored.front()]->result->value().first_seq;
}

Status StoreImpl::ReadLog(Seq from, size_t max, std::vector<LoggedObservation>* out) const {
  out->clear();
  std::unique_ptr<rocksdb::Iterator> it;
  rocksdb::ReadOptions ro;
  std::string lo, hi;
  rocksdb::Slice upper;
  Seq from_held, end;  // inclusive
  {
    // The iterator is made under the lock, so a fold (which raises the
    // start under it before deleting) cannot take records from under it.
    std::shared_lock l(state_mu_);
    const Seq last = last_seq_;
    from_held = std::max(from, log_start_);
    if (from_held > last || max == 0) return Status::OK();
    end = std::min<Seq>(last, from_held + std::min<Seq>(max, last) - 1);
    lo = store::LogKey(from_held);
    hi = store::LogKey(end + 1);
    upper = rocksdb::Slice(hi);
    ro.iterate_upper_bound = &upper;
    it.reset(db_->NewIterator(ro, log_cf_));
  }
  out->reserve(end - from_held + 1);
  Seq expect = from_held;
  store::LogRecord rec;
  for (it->Seek(lo); it->Valid(); it->Next()) {
    if (it->key().size() != 8 || GetBE64(it->key().data()) != expect ||
        !store::DecodeLogValue(std::string_view(it->value().data(), it->value().size()), &rec)) {
      out->clear();
      return Status::Corruption("log record at seq " + std::to_string(expect) + " missing or damaged");
    }
    out->push_back(LoggedObservation{expect, rec.triple, rec.env, rec.source, rec.time_unix_ms});
    ++expect;
  }
  Status s = FromRocks(it->status(), "read log");
  if (!s.ok()) {
    out->clear();
    return s;
  }
  if (expect != end + 1) {
    out->clear();
    return Status::Corruption("log record at seq " + std::to_string(expect) + " missing");
  }
  return Status::OK();
}

Result<std::vector<std::pair<Triple, uint64_t>>> StoreImpl::EnvTripleCounts(std::string_view env) const {
  std::optional<uint32_t> id = FindEnv(env);
  std::vector<std::pair<Triple, uint64_t>> out;
  if (!id) return out;
  const std::string prefix = store::EnvTripleCountPrefix(*id);
  std::string hi = store::EnvTripleCountPrefix(*id + 1);
  rocksdb::Slice upper(hi);
  rocksdb::ReadOptions ro;
  ro.iterate_upper_bound = &upper;
  std::unique_ptr<rocksdb::Iterator> it(db_->NewIterator(ro, counts_cf_));
  for (it->Seek(prefix); it->Valid(); it->Next()) {
    auto c = store::DecodeLE64(std::string_view(it->value().data(), it->value().size()));
    if (it->key().size() != 17 || !c) return Status::Corruption("env count record damaged");
    out.emplace_back(store::DecodeTripleAt(it->key().data() + 5), *c);
  }
  ROBOCSE_RETURN_IF_ERROR(FromRocks(it->status(), "read env counts"));
  return out;
}

Result<std::vector<Triple>> StoreImpl::EnvTriples(std::string_view env) const {
  ROBOCSE_ASSIGN_OR_RETURN(auto counts, EnvTripleCounts(env));
  std::vector<Triple> out;
  out.reserve(counts.size());
  for (const auto& [t, c] : counts) out.push_back(t);
  return out;
}

Status StoreImpl::WriteSnapshotFile(const std::string& path, std::string_view bytes) {
  const std::string tmp = path + std::string(store::kTempSuffix);
  // WriteStringToFile removes the file when a write or the sync fails.
  ROBOCSE_RETURN_IF_ERROR(FromRocks(
      rocksdb::WriteStringToFile(env_, rocksdb::Slice(bytes.data(), bytes.size()), tmp, /*should_sync=*/true),
      "write " + tmp));
  rocksdb::Status s = env_->RenameFile(tmp, path);
  if (!s.ok()) {
    env_->DeleteFile(tmp).PermitUncheckedError();
    return FromRocks(s, "rename " + tmp);
  }
  s = snap_dir_handle_->Fsync();
  if (!s.ok()) {
    env_->DeleteFile(path).PermitUncheckedError();
    return FromRocks(s, "sync " + snap_dir_);
  }
  return Status::OK();
}

Status StoreImpl::CheckSnapshotFile(uint64_t version, const SnapshotEntry& e) const {
  const std::string path = SnapshotPath(version, e.file_id);
  uint64_t size = 0;
  rocksdb::Status st = env_->GetFileSize(path, &size);
  if (st.IsNotFound() || st.IsPathNotFound()) {
    return Status::Corruption("snapshot " + std::to_string(version) + " is indexed but has no file " + path +
                              ": it is missing");
  }
  ROBOCSE_RETURN_IF_ERROR(FromRocks(st, "read snapshot file " + path));
  if (size != e.bytes) {
    return Status::Corruption("snapshot file " + path + " holds " + std::to_string(size) + " bytes; the index says " +
                              std::to_string(e.bytes));
  }
  return Status::OK();
}

Result<std::string> StoreImpl::ReadSnapshot(uint64_t version, const SnapshotEntry& e) const {
  std::string out;
  if (!e.in_file) {
    // A schema-1 store keeps the bytes in its column family.
    rocksdb::Status g = db_->Get(rocksdb::ReadOptions(), snapshots_cf_, store::SnapshotKey(version), &out);
    if (g.IsNotFound()) return Status::Corruption("snapshot " + std::to_string(version) + " is indexed but not stored");
    ROBOCSE_RETURN_IF_ERROR(FromRocks(g, "read snapshot " + std::to_string(version)));
  } else {
    ROBOCSE_RETURN_IF_ERROR(CheckSnapshotFile(version, e));
    const std::string path = SnapshotPath(version, e.file_id);
    const uint64_t size = e.bytes;
    std::unique_ptr<rocksdb::SequentialFile> f;
    ROBOCSE_RETURN_IF_ERROR(FromRocks(env_->NewSequentialFile(path, &f, rocksdb::EnvOptions()), "open " + path));
    out.resize(size);
    size_t got = 0;
    while (got < size) {
      rocksdb::Slice r;
      ROBOCSE_RETURN_IF_ERROR(FromRocks(f->Read(size - got, &r, out.data() + got), "read " + path));
      if (r.empty()) return Status::Corruption("snapshot file " + path + " ends at byte " + std::to_string(got));
      if (r.data() != out.data() + got) std::memcpy(out.data() + got, r.data(), r.size());
      got += r.size();
    }
  }
  if (out.size() != e.bytes) {
    return Status::Corruption("snapshot " + std::to_string(version) + " holds " + std::to_string(out.size()) +
                              " bytes; the index says " + std::to_string(e.bytes));
  }
  return out;
}

Status StoreImpl::RemoveStraySnapshotFiles() {
  std::vector<std::string> names;
  ROBOCSE_RETURN_IF_ERROR(FromRocks(env_->GetChildren(snap_dir_, &names), "list " + snap_dir_));
  for (const std::string& name : names) {
    bool stray = name.ends_with(store::kTempSuffix);
    if (const std::optional<store::SnapshotFileId> id = store::ParseSnapshotFileName(name)) {
      auto it = snapshots_.find(id->version);
      stray = it == snapshots_.end() || !it->second.in_file || it->second.file_id != id->file_id;
    }
    if (stray) {
      ROBOCSE_RETURN_IF_ERROR(FromRocks(env_->DeleteFile(snap_dir_ + "/" + name), "remove stray " + name));
    }
  }
  return Status::OK();
}

Status StoreImpl::PutSnapshot(uint64_t version, std::string_view bytes, Seq trained_through) {
  std::lock_guard snap(snap_mu_);
  {
    std::shared_lock l(state_mu_);
    if (!latched_.ok()) return LatchedError();
    if (trained_through > last_seq_) {
      return Status::InvalidArgument("snapshot trained through seq " + std::to_string(trained_through) +
                                     " beyond the last seq " + std::to_string(last_seq_));
    }
  }
  // The bytes go to a file of their own, outside the write-ahead log and
  // the commit lock: observations keep committing while a large snapshot
  // is written. Only the small index entry that names it is a log write.
  // A new file for every write, so that a version replaced keeps its old
  // file until the index names the new one; a crash before that leaves a
  // file that the next open removes.
  const std::optional<SnapshotEntry> old = FindSnapshot(version);
  SnapshotEntry e;
  e.bytes = bytes.size();
  e.in_file = true;
  do {
    e.file_id = file_ids_();
  } while (old && old->in_file && old->file_id == e.file_id);
  const std::string path = SnapshotPath(version, e.file_id);
  ROBOCSE_RETURN_IF_ERROR(WriteSnapshotFile(path, bytes).WithContext("persist snapshot " + std::to_string(version)));
  {
    std::lock_guard commit(commit_mu_);
    rocksdb::WriteBatch wb;
    std::string index = store::EncodeLE64(e.bytes);
    index += store::EncodeLE64(e.file_id);
    wb.Delete(snapshots_cf_, store::SnapshotKey(version));  // a schema-1 copy
    wb.Put(meta_cf_, store::SnapshotIndexKey(version), index);
    wb.Put(meta_cf_, store::kMetaTrainedThrough, store::EncodeLE64(trained_through));
    if (schema_on_disk_ != kStoreSchemaVersion) {
      wb.Put(meta_cf_, store::kMetaSchemaVersion, store::EncodeLE32(kStoreSchemaVersion));
    }
    // On failure the file stays: the write may yet be in the log, and the
    // store is latched; the next open keeps the file or removes it, as
    // the index it finds says.
    ROBOCSE_RETURN_IF_ERROR(WriteSynced(&wb, "put snapshot"));
    std::unique_lock l(state_mu_);
    snapshots_[version] = e;
    trained_through_ = trained_through;
    schema_on_disk_ = kStoreSchemaVersion;
  }
  if (old && old->in_file) env_->DeleteFile(SnapshotPath(version, old->file_id)).PermitUncheckedError();
  return Status::OK();
}

Result<std::string> StoreImpl::GetSnapshot(uint64_t version) const {
  return OnIndexedSnapshot<std::string>(version,
                                        [&](const SnapshotEntry& e) { return ReadSnapshot(version, e); });
}

Result<uint64_t> StoreImpl::SnapshotSize(uint64_t version) const {
  return OnIndexedSnapshot<uint64_t>(version, [&](const SnapshotEntry& e) -> Result<uint64_t> {
    if (e.in_file) ROBOCSE_RETURN_IF_ERROR(CheckSnapshotFile(version, e));
    return e.bytes;
  });
}

Status StoreImpl::DeleteSnapshot(uint64_t version) {
  std::lock_guard snap(snap_mu_);
  SnapshotEntry e;
  {
    std::lock_guard commit(commit_mu_);
    auto it = snapshots_.find(version);
    if (it == snapshots_.end()) {
      return Status::UnknownVersion("no snapshot version " + std::to_string(version));
    }
    e = it->second;
    rocksdb::WriteBatch wb;
    wb.Delete(snapshots_cf_, store::SnapshotKey(version));
    wb.Delete(meta_cf_, store::SnapshotIndexKey(version));
    ROBOCSE_RETURN_IF_ERROR(WriteSynced(&wb, "delete snapshot"));
    std::unique_lock l(state_mu_);
    snapshots_.erase(version);
  }
  // Unindexed now; a file left by a failed removal goes at the next open.
  if (e.in_file) env_->DeleteFile(SnapshotPath(version, e.file_id)).PermitUncheckedError();
  return Status::OK();
}

Status StoreImpl::SetTrainedThroughSeq(Seq seq) {
  std::lock_guard commit(commit_mu_);
  if (seq > last_seq_) {
    return Status::InvalidArgument("trained-through seq " + std::to_string(seq) + " beyond the last seq " +
                                   std::to_string(last_seq_));
  }
  rocksdb::WriteBatch wb;
  wb.Put(meta_cf_, store::kMetaTrainedThrough, store::EncodeLE64(seq));
  ROBOCSE_RETURN_IF_ERROR(WriteSynced(&wb, "set trained-through seq"));
  std::unique_lock l(state_mu_);
  trained_through_ = seq;
  return Status::OK();
}

Status StoreImpl::SetSnapshotVersionFloor(uint64_t version) {
  std::lock_guard commit(commit_mu_);
  rocksdb::WriteBatch wb;
  wb.Put(meta_cf_, store::kMetaVersionFloor, store::EncodeLE64(version));
  ROBOCSE_RETURN_IF_ERROR(WriteSynced(&wb, "set snapshot version floor"));
  std::unique_lock l(state_mu_);
  version_floor_ = version;
  return Status::OK();
}

StoreStats StoreImpl::Stats() const {
  StoreStats st;
  {
    std::shared_lock l(state_mu_);
    st.observations = last_seq_;
    st.unique_triples = unique_.size();
    st.entities = entities_.size();
    st.relations = relations_.size();
    st.envs = envs_.size();
    st.sources = sources_.size();
    st.snapshots = snapshots_.size();
    for (const auto& [v, e] : snapshots_) {
      if (e.in_file) st.bytes_on_disk += e.bytes;  // the SST and WAL files are added below
    }
    st.schema_version = schema_on_disk_;
    st.last_seq = last_seq_;
    st.trained_through_seq = trained_through_;
    st.commit_groups = commit_groups_;
    st.batches_committed = batches_committed_;
    st.duplicates = duplicates_;
    st.observations_committed = observations_committed_;
    st.write_errors = write_errors_;
    st.dedup_pruned = dedup_pruned_.load(std::memory_order_relaxed);
    st.log_start_seq = log_start_;
    st.log_records = last_seq_ + 1 - log_start_;
    st.folds = folds_;
    st.latched_error = latched_.ok() ? std::string() : latched_.ToString();
  }
  if (st.commit_groups > 0) {
    st.avg_batches_per_group = static_cast<double>(st.batches_committed) / static_cast<double>(st.commit_groups);
    st.avg_observations_per_group =
        static_cast<double>(st.observations_committed) / static_cast<double>(st.commit_groups);
  }
  uint64_t sst = 0;
  for (auto* h : handles_) {
    uint64_t v = 0;
    if (db_->GetIntProperty(h, rocksdb::DB::Properties::kTotalSstFilesSize, &v)) sst += v;
  }
  uint64_t wal = 0;
  rocksdb::VectorLogPtr files;
  if (db_->GetSortedWalFiles(files).ok()) {
    for (const auto& f : files) wal += f->SizeFileBytes();
  }
  st.bytes_on_disk += sst + wal;
  return st;
}

Status StoreImpl::Verify() const {
  // Holding commit_mu_ keeps the writer out: memory and database agree.
  std::lock_guard commit(commit_mu_);
  rocksdb::ReadOptions ro;
  const Seq last = last_seq_;
  std::unordered_map<Triple, uint64_t, TripleHash> counts;
  std::map<std::pair<uint32_t, Triple>, uint64_t> env_counts;
  {
    std::unique_ptr<rocksdb::Iterator> it(db_->NewIterator(ro, log_cf_));
    Seq expect = log_start_;
    store::LogRecord rec;
    for (it->SeekToFirst(); it->Valid(); it->Next(), ++expect) {
      if (it->key().size() != 8 || GetBE64(it->key().data()) != expect) {
        return Status::Corruption("log: seq " + std::to_string(expect) + " missing");
      }
      if (!store::DecodeLogValue(std::string_view(it->value().data(), it->value().size()), &rec)) {
        return Status::Corruption("log: record " + std::to_string(expect) + " damaged");
      }
      const Triple& t = rec.triple;
      if (t.h >= entities_.size() || t.t >= entities_.size() || t.r >= relations_.size() ||
          (rec.env != kNoEnv && rec.env >= envs_.size()) ||
          (rec.source != kNoSource && rec.source >= sources_.size())) {
        return Status::Corruption("log: record " + std::to_string(expect) + " names an id outside the vocabulary");
      }
      ++counts[t];
      if (rec.env != kNoEnv) ++env_counts[{rec.env, t}];
    }
    ROBOCSE_RETURN_IF_ERROR(FromRocks(it->status(), "verify: read log"));
    if (expect - 1 != last) {
      return Status::Corruption("log holds seqs " + std::to_string(log_start_) + ".." + std::to_string(expect - 1) +
                                ", last seq is " + std::to_string(last));
    }
  }
  // Below the horizon the counts equal the log's recount; once records are
  // folded, each count is at least what the log still holds, and the
  // per-triple counts still sum to every observation ever stored.
  const bool whole = log_start_ == 1;
  auto agrees = [whole](uint64_t stored, uint64_t recount) { return whole ? stored == recount : stored >= recount; };
  std::unordered_map<Triple, uint64_t, TripleHash> stored_counts;
  std::unordered_map<Triple, uint64_t, TripleHash> env_sums;
  {
    std::unique_ptr<rocksdb::Iterator> it(db_->NewIterator(ro, counts_cf_));
    size_t n_env_logged = 0;
    uint64_t sum = 0;
    for (it->SeekToFirst(); it->Valid(); it->Next()) {
      auto c = store::DecodeLE64(std::string_view(it->value().data(), it->value().size()));
      if (!c || *c == 0) return Status::Corruption("counts: value damaged");
      const rocksdb::Slice k = it->key();
      if (k.size() == 13 && k[0] == store::kTripleCountPrefix) {
        const Triple t = store::DecodeTripleAt(k.data() + 1);
        auto f = counts.find(t);
        if (!agrees(*c, f == counts.end() ? 0 : f->second)) {
          return Status::Corruption("counts: a triple count differs from the log");
        }
        stored_counts.emplace(t, *c);
        sum += *c;
      } else if (k.size() == 17 && k[0] == store::kEnvTripleCountPrefix) {
        const Triple t = store::DecodeTripleAt(k.data() + 5);
        auto f = env_counts.find({GetBE32(k.data() + 1), t});
        if (!agrees(*c, f == env_counts.end() ? 0 : f->second)) {
          return Status::Corruption("counts: an (env, triple) count differs from the log");
        }
        if (f != env_counts.end()) ++n_env_logged;
        env_sums[t] += *c;
      } else {
        return Status::Corruption("counts: key damaged");
      }
    }
    ROBOCSE_RETURN_IF_ERROR(FromRocks(it->status(), "verify: read counts"));
    for (const auto& [t, c] : counts) {
      if (stored_counts.count(t) == 0) return Status::Corruption("counts: a triple of the log is not counted");
    }
    if (n_env_logged != env_counts.size()) {
      return Status::Corruption("counts: an (env, triple) of the log is not counted");
    }
    for (const auto& [t, c] : env_sums) {
      auto f = stored_counts.find(t);
      if (f == stored_counts.end() || c > f->second) {
        return Status::Corruption("counts: the (env, triple) counts of a triple exceed its count");
      }
    }
    if (sum != last) {
      return Status::Corruption("counts: triple counts sum to " + std::to_string(sum) + ", last seq is " +
                                std::to_string(last));
    }
  }
  if (stored_counts.size() != unique_.size()) {
    return Status::Corruption("in-memory unique triples differ from the counts");
  }
  for (const auto& [t, c] : unique_) {
    auto it = stored_counts.find(t);
    if (it == stored_counts.end() || it->second != c) {
      return Status::Corruption("in-memory count differs from the counts");
    }
  }
  if (sampler_.total() != last) return Status::Corruption("sampler weights differ from the counts");
  {
    std::string v;
    ROBOCSE_RETURN_IF_ERROR(FromRocks(db_->Get(ro, meta_cf_, store::kMetaNextSeq, &v), "verify: next seq"));
    if (store::DecodeLE64(v) != last + 1) return Status::Corruption("meta: next seq differs from the log");
    rocksdb::Status s = db_->Get(ro, meta_cf_, store::kMetaLogStart, &v);
    if (!s.IsNotFound()) {
      ROBOCSE_RETURN_IF_ERROR(FromRocks(s, "verify: log start"));
      if (store::DecodeLE64(v) != log_start_) return Status::Corruption("meta: log start differs from memory");
    } else if (log_start_ != 1) {
      return Status::Corruption("meta: log start missing");
    }
  }
  {
    std::unique_ptr<rocksdb::Iterator> it(db_->NewIterator(ro, dedup_cf_));
    for (it->SeekToFirst(); it->Valid(); it->Next()) {
      const rocksdb::Slice v = it->value();
      if (!store::IsDedupValue(v.size())) return Status::Corruption("dedup: value damaged");
      const Seq a = store::GetLE64(v.data()), b = store::GetLE64(v.data() + 8);
      const uint32_t n = store::GetLE32(v.data() + 16);
      if (a < 1 || b > last || a > b || b - a + 1 != n) return Status::Corruption("dedup: range outside the log");
    }
    ROBOCSE_RETURN_IF_ERROR(FromRocks(it->status(), "verify: read dedup"));
  }
  // Every indexed snapshot has its file, of the indexed size (or, in a
  // schema-1 store, its column-family entry of that size, read whole).
  for (const auto& [version, e] : snapshots_) {
    ROBOCSE_RETURN_IF_ERROR(e.in_file ? CheckSnapshotFile(version, e) : ReadSnapshot(version, e).status());
  }
  return Status::OK();
}

}  // namespace

Result<std::unique_ptr<Store>> Store::Open(const std::string& dir, const StoreOptions& options) {
  auto s = std::make_unique<StoreImpl>();
  ROBOCSE_RETURN_IF_ERROR(s->Init(dir, options));
  return std::unique_ptr<Store>(std::move(s));
}

}  // namespace robocse
