// Key and value encodings of the store's column families (schemas/storage.md).
// Keys are big-endian so that RocksDB's bytewise order is numeric order;
// values are explicit little-endian fixed-width integers.
#pragma once

#include <cstdint>
#include <cstdio>
#include <cstring>
#include <optional>
#include <string>
#include <string_view>

#include "robocse/triples.h"

namespace robocse::store {

// Column family names, frozen.
inline constexpr const char* kVocabCf = "vocab";
inline constexpr const char* kLogCf = "log";
inline constexpr const char* kCountsCf = "counts";
inline constexpr const char* kSnapshotsCf = "snapshots";
inline constexpr const char* kMetaCf = "meta";
inline constexpr const char* kDedupCf = "dedup";

// Vocabulary kinds: the first byte of a vocab key. Frozen.
inline constexpr char kEntityKind = 'e';
inline constexpr char kRelationKind = 'r';
inline constexpr char kEnvKind = 'v';
inline constexpr char kSourceKind = 's';

// Counts key prefixes. Frozen.
inline constexpr char kTripleCountPrefix = 't';
inline constexpr char kEnvTripleCountPrefix = 'v';

// Meta keys. Frozen.
inline constexpr std::string_view kMetaSchemaVersion = "schema_version";
inline constexpr std::string_view kMetaNextSeq = "next_seq";
inline constexpr std::string_view kMetaTrainedThrough = "trained_through_seq";
inline constexpr std::string_view kMetaVersionFloor = "snapshot_version_floor";
inline constexpr std::string_view kMetaSnapshotPrefix = "snapshot:";
// The first seq the log still holds (retention folds the records below it
// into the counts); absent means 1.
inline constexpr std::string_view kMetaLogStart = "log_start_seq";
// Fleet mode: the highest replicated-log sequence applied (LE64).
inline constexpr std::string_view kMetaStreamSeq = "stream_seq";
// "seq_time:" + seq (BE64) -> Unix ms (LE64) at which the commit group
// starting at that seq was stored: the clock of the age horizon.
inline constexpr std::string_view kMetaSeqTimePrefix = "seq_time:";

// Size of a log record value.
inline constexpr size_t kLogValueBytes = 28;
// Size of a dedup record value.
// A dedup record: first seq, last seq, accepted, and (since records carry
// it) the Unix ms when it was stored; older records lack the time.
inline constexpr size_t kDedupValueBytes = 20;
inline constexpr size_t kDedupValueTimedBytes = 28;
inline bool IsDedupValue(size_t size) { return size == kDedupValueBytes || size == kDedupValueTimedBytes; }

inline void PutBE32(std::string* dst, uint32_t v) {
  char b[4] = {static_cast<char>(v >> 24), static_cast<char>(v >> 16), static_cast<char>(v >> 8),
               static_cast<char>(v)};
  dst->append(b, 4);
}
inline void PutBE64(std::string* dst, uint64_t v) {
  PutBE32(dst, static_cast<uint32_t>(v >> 32));
  PutBE32(dst, static_cast<uint32_t>(v));
}
inline uint32_t GetBE32(const char* p) {
  const auto* u = reinterpret_cast<const unsigned char*>(p);
  return (uint32_t{u[0]} << 24) | (uint32_t{u[1]} << 16) | (uint32_t{u[2]} << 8) | uint32_t{u[3]};
}
inline uint64_t GetBE64(const char* p) { return (uint64_t{GetBE32(p)} << 32) | GetBE32(p + 4); }

inline void PutLE32(std::string* dst, uint32_t v) {
  char b[4];
  for (int i = 0; i < 4; ++i) b[i] = static_cast<char>(v >> (8 * i));
  dst->append(b, 4);
}
inline void PutLE64(std::string* dst, uint64_t v) {
  char b[8];
  for (int i = 0; i < 8; ++i) b[i] = static_cast<char>(v >> (8 * i));
  dst->append(b, 8);
}
inline uint32_t GetLE32(const char* p) {
  const auto* u = reinterpret_cast<const unsigned char*>(p);
  return uint32_t{u[0]} | (uint32_t{u[1]} << 8) | (uint32_t{u[2]} << 16) | (uint32_t{u[3]} << 24);
}
inline uint64_t GetLE64(const char* p) { return uint64_t{GetLE32(p)} | (uint64_t{GetLE32(p + 4)} << 32); }

inline std::string EncodeLE64(uint64_t v) {
  std::string s;
  PutLE64(&s, v);
  return s;
}
inline std::string EncodeLE32(uint32_t v) {
  std::string s;
  PutLE32(&s, v);
  return s;
}
// nullopt unless `v` is exactly 8 bytes.
inline std::optional<uint64_t> DecodeLE64(std::string_view v) {
  if (v.size() != 8) return std::nullopt;
  return GetLE64(v.data());
}
inline std::optional<uint32_t> DecodeLE32(std::string_view v) {
  if (v.size() != 4) return std::nullopt;
  return GetLE32(v.data());
}

// vocab: kind (1 byte) + id (BE32) -> name bytes.
inline std::string VocabKey(char kind, uint32_t id) {
  std::string k(1, kind);
  PutBE32(&k, id);
  return k;
}

// log: seq (BE64).
inline std::string LogKey(Seq seq) {
  std::string k;
  PutBE64(&k, seq);
  return k;
}

struct LogRecord {
  Triple triple;
  uint32_t env = 0;
  uint32_t source = 0;
  int64_t time_unix_ms = 0;
};

// log value: h, r, t, env, source (LE32 each), time_unix_ms (LE64, two's
// complement) = 28 bytes.
inline void EncodeLogValue(const LogRecord& r, std::string* dst) {
  dst->clear();
  PutLE32(dst, r.triple.h);
  PutLE32(dst, r.triple.r);
  PutLE32(dst, r.triple.t);
  PutLE32(dst, r.env);
  PutLE32(dst, r.source);
  PutLE64(dst, static_cast<uint64_t>(r.time_unix_ms));
}
inline bool DecodeLogValue(std::string_view v, LogRecord* r) {
  if (v.size() != kLogValueBytes) return false;
  const char* p = v.data();
  r->triple = Triple{GetLE32(p), GetLE32(p + 4), GetLE32(p + 8)};
  r->env = GetLE32(p + 12);
  r->source = GetLE32(p + 16);
  r->time_unix_ms = static_cast<int64_t>(GetLE64(p + 20));
  return true;
}

// counts: 't' + h + r + t (BE32 each) -> count (LE64);
//         'v' + env + h + r + t (BE32 each) -> count (LE64, merged by addition).
inline std::string TripleCountKey(const Triple& x) {
  std::string k(1, kTripleCountPrefix);
  PutBE32(&k, x.h);
  PutBE32(&k, x.r);
  PutBE32(&k, x.t);
  return k;
}
inline std::string EnvTripleCountPrefix(uint32_t env) {
  std::string k(1, kEnvTripleCountPrefix);
  PutBE32(&k, env);
  return k;
}
inline std::string EnvTripleCountKey(uint32_t env, const Triple& x) {
  std::string k = EnvTripleCountPrefix(env);
  PutBE32(&k, x.h);
  PutBE32(&k, x.r);
  PutBE32(&k, x.t);
  return k;
}
inline Triple DecodeTripleAt(const char* p) { return Triple{GetBE32(p), GetBE32(p + 4), GetBE32(p + 8)}; }

// meta index: "snapshot:" + version (BE64) -> byte size (LE64) + file id
// (LE64): the bytes are in the file SnapshotFileName(version, file id) of
// the store's snapshots/ folder. A value of the size alone (8 bytes) is an
// entry of a schema-1 store, whose bytes are in the snapshots column
// family, keyed version (BE64).
inline std::string SnapshotKey(uint64_t version) {
  std::string k;
  PutBE64(&k, version);
  return k;
}
inline constexpr const char* kSnapshotDir = "snapshots";
inline constexpr std::string_view kSnapshotFileSuffix = ".snap";
inline constexpr std::string_view kTempSuffix = ".tmp";
// "v" + version in 20 decimal digits + "-" + file id in 16 hex digits +
// ".snap": names sort by version; every write of a version has its own id.
inline std::string SnapshotFileName(uint64_t version, uint64_t file_id) {
  char name[1 + 20 + 1 + 16 + 1];
  std::snprintf(name, sizeof name, "v%020llu-%016llx", static_cast<unsigned long long>(version),
                static_cast<unsigned long long>(file_id));
  return name + std::string(kSnapshotFileSuffix);
}
struct SnapshotFileId {
  uint64_t version = 0, file_id = 0;
};
// The version and file id a snapshot file's name gives, or nullopt for
// another name.
inline std::optional<SnapshotFileId> ParseSnapshotFileName(std::string_view name) {
  if (name.size() != 1 + 20 + 1 + 16 + kSnapshotFileSuffix.size() || name[0] != 'v' || name[21] != '-' ||
      !name.ends_with(kSnapshotFileSuffix)) {
    return std::nullopt;
  }
  SnapshotFileId id;
  for (char c : name.substr(1, 20)) {
    if (c < '0' || c > '9') return std::nullopt;
    const uint64_t d = static_cast<uint64_t>(c - '0');
    if (id.version > (UINT64_MAX - d) / 10) return std::nullopt;
    id.version = id.version * 10 + d;
  }
  for (char c : name.substr(22, 16)) {
    uint64_t d;
    if (c >= '0' && c <= '9') {
      d = static_cast<uint64_t>(c - '0');
    } else if (c >= 'a' && c <= 'f') {
      d = static_cast<uint64_t>(c - 'a' + 10);
    } else {
      return std::nullopt;
    }
    id.file_id = (id.file_id << 4) | d;
  }
  return id;
}
inline std::string SnapshotIndexKey(uint64_t version) {
  std::string k(kMetaSnapshotPrefix);
  PutBE64(&k, version);
  return k;
}

inline std::string SeqTimeKey(Seq seq) {
  std::string k(kMetaSeqTimePrefix);
  PutBE64(&k, seq);
  return k;
}

// dedup: len(source) (BE32) + source + batch_id -> first_seq, last_seq
// (LE64 each), accepted (LE32) = 20 bytes.
inline std::string DedupKey(std::string_view source, std::string_view batch_id) {
  std::string k;
  PutBE32(&k, static_cast<uint32_t>(source.size()));
  k.append(source);
  k.append(batch_id);
  return k;
}
inline std::string EncodeDedupValue(Seq first, Seq last, uint32_t accepted, int64_t stored_unix_ms) {
  std::string v;
  PutLE64(&v, first);
  PutLE64(&v, last);
  PutLE32(&v, accepted);
  PutLE64(&v, static_cast<uint64_t>(stored_unix_ms));
  return v;
}

}  // namespace robocse::store
