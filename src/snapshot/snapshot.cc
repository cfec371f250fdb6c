#include "robocse/snapshot.h"

#include <fcntl.h>
#include <sys/stat.h>
#include <unistd.h>

#include <algorithm>
#include <atomic>
#include <bit>
#include <cerrno>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <functional>
#include <limits>
#include <memory>
#include <mutex>
#include <msgpack.hpp>
#include <utility>

#include "snapshot/crc32c.h"

namespace robocse {

namespace {

constexpr char kMagic[8] = {'R', 'B', 'C', 'S', 'E', 'S', 'N', 'P'};
constexpr size_t kFixedHeaderBytes = 16;  // magic, format version, metadata length
constexpr size_t kChecksumBytes = 4;
constexpr size_t kMaxMetaBytes = size_t{1} << 20;

void PutU32(std::string* out, uint32_t v) {
  char b[4];
  for (int i = 0; i < 4; ++i) b[i] = static_cast<char>((v >> (8 * i)) & 0xff);
  out->append(b, 4);
}

uint32_t GetU32(const char* p) {
  uint32_t v = 0;
  for (int i = 0; i < 4; ++i) v |= uint32_t{static_cast<unsigned char>(p[i])} << (8 * i);
  return v;
}

void PutFloats(std::string* out, const float* data, size_t n) {
  if constexpr (std::endian::native == std::endian::little) {
    out->append(reinterpret_cast<const char*>(data), n * sizeof(float));
  } else {
    for (size_t i = 0; i < n; ++i) PutU32(out, std::bit_cast<uint32_t>(data[i]));
  }
}

void GetFloats(const char* p, size_t n, float* out) {
  if (n == 0) return;  // an empty table may have no storage: memcpy must not get its null pointer
  if constexpr (std::endian::native == std::endian::little) {
    std::memcpy(out, p, n * sizeof(float));
  } else {
    for (size_t i = 0; i < n; ++i) out[i] = std::bit_cast<float>(GetU32(p + 4 * i));
  }
}

void PutVocabulary(std::string* out, const Vocabulary& v) {
  for (uint32_t id = 0; id < v.size(); ++id) {
    const std::string_view name = v.Name(id);
    PutU32(out, static_cast<uint32_t>(name.size()));
    out->append(name);
  }
}

// Reads `count` length-prefixed names from bytes[*pos, end) into `vocab`.
Status GetVocabulary(std::string_view bytes, size_t* pos, size_t end, uint64_t count,
                     const char* what, Vocabulary* vocab) {
  vocab->Reserve(static_cast<size_t>(std::min<uint64_t>(count, (end - *pos) / 5)), 0);  // a name takes >= 5 bytes
  for (uint64_t i = 0; i < count; ++i) {
    if (end - *pos < 4) {
      return Status::Corruption(std::string(what) + " vocabulary truncated at name " +
                                std::to_string(i));
    }
    uint32_t len = GetU32(bytes.data() + *pos);
    *pos += 4;
    if (len > kMaxNameBytes || end - *pos < len) {
      return Status::Corruption(std::string(what) + " name " + std::to_string(i) +
                                " has a bad length " + std::to_string(len));
    }
    std::string_view name = bytes.substr(*pos, len);
    *pos += len;
    Status s = ValidateName(name);
    if (!s.ok()) {
      return Status::Corruption(std::string(what) + " name " + std::to_string(i) +
                                " is invalid: " + s.message());
    }
    if (vocab->Find(name)) {
      return Status::Corruption(std::string(what) + " name " + std::to_string(i) + " ('" +
                                std::string(name) + "') is a duplicate");
    }
    vocab->Add(name);
  }
  return Status::OK();
}

template <typename Packer>
void PackHyper(Packer& pk, const HyperValue& v) {
  if (const double* d = std::get_if<double>(&v)) {
    pk.pack_double(*d);
  } else {
    pk.pack(std::get<std::string>(v));
  }
}

Result<uint64_t> AsU64(const msgpack::object& o, const char* key) {
  if (o.type == msgpack::type::POSITIVE_INTEGER) return uint64_t{o.via.u64};
  return Status::Corruption(std::string("metadata '") + key + "' is not a non-negative integer");
}

Result<int64_t> AsI64(const msgpack::object& o, const char* key) {
  if (o.type == msgpack::type::POSITIVE_INTEGER && o.via.u64 <= uint64_t{INT64_MAX}) {
    return static_cast<int64_t>(o.via.u64);
  }
  if (o.type == msgpack::type::NEGATIVE_INTEGER) return int64_t{o.via.i64};
  return Status::Corruption(std::string("metadata '") + key + "' is not an integer");
}

Result<double> AsNumber(const msgpack::object& o, const char* key) {
  switch (o.type) {
    case msgpack::type::POSITIVE_INTEGER: return static_cast<double>(o.via.u64);
    case msgpack::type::NEGATIVE_INTEGER: return static_cast<double>(o.via.i64);
    case msgpack::type::FLOAT32:
    case msgpack::type::FLOAT64: return o.via.f64;
    default: break;
  }
  return Status::Corruption(std::string("metadata '") + key + "' is not a number");
}

struct DecodedMeta {
  SnapshotMeta meta;
  float init_scale = ModelOptions{}.init_scale;
  bool has[6] = {};  // version, created, kind, dim, num_entities, num_relations
};

Result<DecodedMeta> ParseMeta(const char* data, size_t len) {
  msgpack::object_handle oh;
  try {
    size_t off = 0;
    // Limits keep a hostile map from allocating much: at most the keys we
    // know plus the hyperparameters, no nesting below the hyperparameters.
    msgpack::unpack_limit limit(16, kMaxHyperparameters + 32, kMaxMetaBytes, 0, 0, 4);
    oh = msgpack::unpack(data, len, off, nullptr, nullptr, limit);
    if (off != len) return Status::Corruption("metadata has trailing bytes");
  } catch (const std::exception& e) {
    return Status::Corruption(std::string("metadata is not valid msgpack: ") + e.what());
  }
  const msgpack::object& root = oh.get();
  if (root.type != msgpack::type::MAP) return Status::Corruption("metadata is not a map");
  DecodedMeta d;
  SnapshotMeta& m = d.meta;
  for (uint32_t i = 0; i < root.via.map.size; ++i) {
    const auto& kv = root.via.map.ptr[i];
    if (kv.key.type != msgpack::type::STR) return Status::Corruption("metadata key is not a string");
    std::string key(kv.key.via.str.ptr, kv.key.via.str.size);
    const msgpack::object& v = kv.val;
    if (key == "version") {
      ROBOCSE_ASSIGN_OR_RETURN(m.version, AsU64(v, "version"));
      d.has[0] = true;
    } else if (key == "created_unix_ms") {
      ROBOCSE_ASSIGN_OR_RETURN(m.created_unix_ms, AsI64(v, "created_unix_ms"));
      d.has[1] = true;
    } else if (key == "kind") {
      ROBOCSE_ASSIGN_OR_RETURN(uint64_t k, AsU64(v, "kind"));
      if (k > uint64_t{static_cast<uint8_t>(ModelKind::kComplEx)}) {
        return Status::InvalidArgument("unsupported model kind " + std::to_string(k));
      }
      m.kind = static_cast<ModelKind>(k);
      d.has[2] = true;
    } else if (key == "dim") {
      ROBOCSE_ASSIGN_OR_RETURN(uint64_t dim, AsU64(v, "dim"));
      if (dim < 2 || dim > kMaxModelDim) {
        return Status::Corruption("dim " + std::to_string(dim) + " is out of range");
      }
      m.dim = static_cast<uint32_t>(dim);
      d.has[3] = true;
    } else if (key == "num_entities") {
      ROBOCSE_ASSIGN_OR_RETURN(m.num_entities, AsU64(v, "num_entities"));
      d.has[4] = true;
    } else if (key == "num_relations") {
      ROBOCSE_ASSIGN_OR_RETURN(m.num_relations, AsU64(v, "num_relations"));
      d.has[5] = true;
    } else if (key == "trained_through_seq") {
      ROBOCSE_ASSIGN_OR_RETURN(m.trained_through_seq, AsU64(v, "trained_through_seq"));
    } else if (key == "training_steps") {
      ROBOCSE_ASSIGN_OR_RETURN(m.training_steps, AsU64(v, "training_steps"));
    } else if (key == "init_scale") {
      ROBOCSE_ASSIGN_OR_RETURN(double s, AsNumber(v, "init_scale"));
      if (!(s >= 0.0) || !std::isfinite(s)) return Status::Corruption("init_scale is invalid");
      d.init_scale = static_cast<float>(s);
    } else if (key == "reciprocal") {
      if (v.type != msgpack::type::BOOLEAN) return Status::Corruption("metadata 'reciprocal' is not a bool");
      m.reciprocal = v.via.boolean;
    } else if (key == "calibration") {
      if (v.type != msgpack::type::MAP) return Status::Corruption("metadata 'calibration' is not a map");
      Calibration& c = m.calibration;
      for (uint32_t j = 0; j < v.via.map.size; ++j) {
        const auto& ck = v.via.map.ptr[j];
        if (ck.key.type != msgpack::type::STR) {
          return Status::Corruption("calibration key is not a string");
        }
        std::string name(ck.key.via.str.ptr, ck.key.via.str.size);
        if (name == "fitted_queries") {
          ROBOCSE_ASSIGN_OR_RETURN(c.fitted_queries, AsU64(ck.val, "calibration.fitted_queries"));
          continue;
        }
        ROBOCSE_ASSIGN_OR_RETURN(double x, AsNumber(ck.val, "calibration"));
        if (!std::isfinite(x)) return Status::Corruption("calibration '" + name + "' is not finite");
        const bool temperature = name == "temperature" || name == "relation_temperature";
        if (temperature && !(x > 0)) {
          return Status::Corruption("calibration '" + name + "' is not positive");
        }
        if (name == "temperature") c.temperature = static_cast<float>(x);
        if (name == "relation_temperature") c.relation_temperature = static_cast<float>(x);
        if (name == "score_scale") c.score_scale = static_cast<float>(x);
        if (name == "score_bias") c.score_bias = static_cast<float>(x);
      }
    } else if (key == "hyperparameters") {
      if (v.type != msgpack::type::MAP) {
        return Status::Corruption("metadata 'hyperparameters' is not a map");
      }
      for (uint32_t j = 0; j < v.via.map.size; ++j) {
        const auto& hk = v.via.map.ptr[j];
        if (hk.key.type != msgpack::type::STR) {
          return Status::Corruption("hyperparameter name is not a string");
        }
        std::string name(hk.key.via.str.ptr, hk.key.via.str.size);
        if (hk.val.type == msgpack::type::STR) {
          m.hyperparameters[name] = std::string(hk.val.via.str.ptr, hk.val.via.str.size);
        } else {
          ROBOCSE_ASSIGN_OR_RETURN(double x, AsNumber(hk.val, "hyperparameters"));
          m.hyperparameters[name] = x;
        }
      }
    }
    // Other keys are ignored: later writers may add informational fields.
  }
  static const char* kRequired[6] = {"version", "created_unix_ms", "kind",
                                     "dim",     "num_entities",    "num_relations"};
  for (int i = 0; i < 6; ++i) {
    if (!d.has[i]) return Status::Corruption(std::string("metadata lacks '") + kRequired[i] + "'");
  }
  return d;
}

}  // namespace

// ---- Snapshot ----

Snapshot::Snapshot(SnapshotMeta meta, Vocabulary entities, Vocabulary relations, Model model)
    : meta_(std::move(meta)),
      entities_(std::move(entities)),
      relations_(std::move(relations)),
      model_(std::move(model)) {
  entities_.ShrinkToFit();  // a vocabulary built by Add() holds up to twice its names' bytes
  relations_.ShrinkToFit();
  if (meta_.dim == 0) {
    meta_.dim = model_.dim();
    meta_.kind = model_.kind();
  }
  meta_.reciprocal = model_.reciprocal();
  if (model_.num_entities() != entities_.size() || model_.num_relations() != relations_.size() ||
      meta_.dim != model_.dim() || meta_.kind != model_.kind()) {
    std::fprintf(stderr,
                 "robocse: Snapshot built from a model (%zu entities, %zu relations, dim %u) that "
                 "disagrees with its vocabularies (%zu, %zu) or metadata (dim %u)\n",
                 model_.num_entities(), model_.num_relations(), model_.dim(), entities_.size(),
                 relations_.size(), meta_.dim);
    std::abort();
  }
  meta_.num_entities = entities_.size();
  meta_.num_relations = relations_.size();
}

Snapshot::Snapshot(SnapshotMeta meta, Vocabulary entities, Vocabulary relations, Model model, CompactTable compact)
    : Snapshot(std::move(meta), std::move(entities), std::move(relations), std::move(model)) {
  if (compact.rows() != model_.num_entities() || compact.dim() != model_.dim()) {
    std::fprintf(stderr, "robocse: Snapshot given a compact table of %zu x %u for a model of %zu x %u\n",
                 compact.rows(), compact.dim(), model_.num_entities(), model_.dim());
    std::abort();
  }
  std::call_once(compact_once_, [&] { compact_ = std::move(compact); });
}

namespace {

// The tables of the largest snapshot CopyOf made that has retired since the
// last CopyOf took them: the next copy writes into memory that is mapped
// already. Never destroyed (snapshots may retire during exit).
struct SpareTables {
  std::mutex mu;
  std::vector<float> entities;  // guarded by mu
  CompactTable compact;         // guarded by mu
};

SpareTables& Spare() {
  static SpareTables* spare = new SpareTables;
  return *spare;
}

}  // namespace

std::shared_ptr<const Snapshot> Snapshot::CopyOf(SnapshotMeta meta, Vocabulary entities, Vocabulary relations,
                                                 const Model& model) {
  std::vector<float> spare_entities;
  CompactTable spare_compact;
  {
    SpareTables& spare = Spare();
    std::lock_guard<std::mutex> l(spare.mu);
    spare_entities = std::exchange(spare.entities, {});
    spare_compact = std::exchange(spare.compact, CompactTable());
  }
  // Both spare tables are of one retired snapshot: when both fit, the rows
  // that have not changed since it keep their copy and their codes.
  const size_t n = model.num_entities();
  const uint32_t dim = model.dim();
  const bool keep = spare_compact.dim() == dim && spare_compact.Fits(n, dim) &&
                    spare_entities.size() == spare_compact.rows() * dim && spare_entities.capacity() >= n * dim;
  CompactTable compact = CompactTable::Start(n, dim, std::move(spare_compact), keep);
  auto quantize = [&compact](size_t first, size_t rows, const float* copied) {
    compact.FillRows(first, rows, copied);
  };
  Model copy = Model::CopyByBlocks(model, quantize, &spare_entities, keep);
  auto* snap = new Snapshot(std::move(meta), std::move(entities), std::move(relations), std::move(copy),
                            std::move(compact));
  return std::shared_ptr<const Snapshot>(snap, [](const Snapshot* retired) {
    // Made non-const by CopyOf's `new`; its tables move to the spare when
    // they are larger than the spare's, and it is deleted.
    Snapshot* s = const_cast<Snapshot*>(retired);
    std::vector<float> dropped_entities = std::move(s->model_).ReleaseEntityTable();
    CompactTable dropped_compact = std::move(s->compact_);
    {
      SpareTables& spare = Spare();
      std::lock_guard<std::mutex> l(spare.mu);
      if (dropped_entities.capacity() > spare.entities.capacity()) {
        std::swap(dropped_entities, spare.entities);
        std::swap(dropped_compact, spare.compact);
      }
    }
    delete s;  // and what the spare did not keep is freed outside the lock
  });
}

size_t Snapshot::SpareTableBytes() {
  SpareTables& spare = Spare();
  std::lock_guard<std::mutex> l(spare.mu);
  return spare.entities.size() * sizeof(float) + (spare.compact.dim() == 0 ? 0 : spare.compact.MemoryBytes());
}

size_t Snapshot::MemoryBytes() const {
  const size_t names = entities_.MemoryBytes() + relations_.MemoryBytes();
  // The compact table counts whether or not it is built yet: every served
  // snapshot has one (SnapshotRegistry::Publish builds it).
  const size_t compact = CompactTable::BytesFor(model_.num_entities(), model_.dim());
  return sizeof(*this) + model_.ParameterBytes() + names + compact;
}

const CompactTable& Snapshot::compact() const {
  std::call_once(compact_once_, [this] {
    compact_ = CompactTable::Build(model_);
  });
  return compact_;
}

// ---- Encoding ----

std::string EncodeSnapshot(const Snapshot& snap) {
  const SnapshotMeta& m = snap.meta();
  const Model& model = snap.model();
  msgpack::sbuffer meta;
  msgpack::packer<msgpack::sbuffer> pk(&meta);
  pk.pack_map(12);
  pk.pack(std::string("version"));
  pk.pack(uint64_t{m.version});
  pk.pack(std::string("created_unix_ms"));
  pk.pack(int64_t{m.created_unix_ms});
  pk.pack(std::string("kind"));
  pk.pack(uint64_t{static_cast<uint8_t>(m.kind)});
  pk.pack(std::string("dim"));
  pk.pack(uint64_t{m.dim});
  pk.pack(std::string("init_scale"));
  pk.pack_double(model.options().init_scale);
  pk.pack(std::string("trained_through_seq"));
  pk.pack(uint64_t{m.trained_through_seq});
  pk.pack(std::string("training_steps"));
  pk.pack(uint64_t{m.training_steps});
  pk.pack(std::string("num_entities"));
  pk.pack(uint64_t{m.num_entities});
  pk.pack(std::string("num_relations"));
  pk.pack(uint64_t{m.num_relations});
  pk.pack(std::string("reciprocal"));
  pk.pack(model.reciprocal());
  pk.pack(std::string("calibration"));
  pk.pack_map(5);
  pk.pack(std::string("temperature"));
  pk.pack_double(m.calibration.temperature);
  pk.pack(std::string("relation_temperature"));
  pk.pack_double(m.calibration.relation_temperature);
  pk.pack(std::string("score_scale"));
  pk.pack_double(m.calibration.score_scale);
  pk.pack(std::string("score_bias"));
  pk.pack_double(m.calibration.score_bias);
  pk.pack(std::string("fitted_queries"));
  pk.pack(uint64_t{m.calibration.fitted_queries});
  pk.pack(std::string("hyperparameters"));
  pk.pack_map(static_cast<uint32_t>(m.hyperparameters.size()));
  for (const auto& [k, v] : m.hyperparameters) {
    pk.pack(k);
    PackHyper(pk, v);
  }

  std::string out;
  out.reserve(kFixedHeaderBytes + meta.size() + model.ParameterBytes() + 64 +
              16 * (m.num_entities + m.num_relations));
  out.append(kMagic, sizeof(kMagic));
  PutU32(&out, kSnapshotFormatVersion);
  PutU32(&out, static_cast<uint32_t>(meta.size()));
  out.append(meta.data(), meta.size());
  PutVocabulary(&out, snap.entities());
  PutVocabulary(&out, snap.relations());
  PutFloats(&out, model.entity_table(), model.num_entities() * model.dim());
  PutFloats(&out, model.relation_table(), model.num_relations() * model.dim());
  if (model.reciprocal()) {
    PutFloats(&out, model.inverse_relation_table(), model.num_relations() * model.dim());
  }
  PutU32(&out, Crc32c(out.data(), out.size()));
  return out;
}

Result<std::shared_ptr<const Snapshot>> DecodeSnapshot(std::string_view bytes) {
  if (bytes.size() > kMaxSnapshotFileBytes) {
    return Status::TooLarge("snapshot of " + std::to_string(bytes.size()) +
                            " bytes exceeds the limit of " + std::to_string(kMaxSnapshotFileBytes));
  }
  if (bytes.size() < kFixedHeaderBytes + kChecksumBytes) {
    return Status::Corruption("snapshot truncated: " + std::to_string(bytes.size()) +
                              " bytes is shorter than the header");
  }
  if (std::memcmp(bytes.data(), kMagic, sizeof(kMagic)) != 0) {
    return Status::Corruption("not a robocse snapshot (bad magic)");
  }
  // The checksum first: an altered byte anywhere, the format version
  // included, is corruption, not a different format.
  const size_t body_end = bytes.size() - kChecksumBytes;
  uint32_t stored = GetU32(bytes.data() + body_end);
  uint32_t actual = Crc32c(bytes.data(), body_end);
  if (stored != actual) {
    char buf[96];
    std::snprintf(buf, sizeof(buf), "snapshot checksum mismatch (stored %08x, computed %08x)",
                  stored, actual);
    return Status::Corruption(std::string(buf) + ": the file is truncated or altered");
  }
  uint32_t format = GetU32(bytes.data() + 8);
  if (format < kOldestSnapshotFormatVersion || format > kSnapshotFormatVersion) {
    return Status::InvalidArgument("unsupported snapshot format version " + std::to_string(format) +
                                   " (this build reads " +
                                   std::to_string(kOldestSnapshotFormatVersion) + " to " +
                                   std::to_string(kSnapshotFormatVersion) + ")");
  }
  uint32_t meta_len = GetU32(bytes.data() + 12);
  if (meta_len > kMaxMetaBytes || meta_len > body_end - kFixedHeaderBytes) {
    return Status::Corruption("metadata length " + std::to_string(meta_len) + " is out of range");
  }
  ROBOCSE_ASSIGN_OR_RETURN(DecodedMeta dm, ParseMeta(bytes.data() + kFixedHeaderBytes, meta_len));
  SnapshotMeta& meta = dm.meta;
  if (format == 1 && (meta.reciprocal || meta.calibration.fitted_queries != 0)) {
    return Status::Corruption("a format 1 snapshot cannot hold reciprocal relations or a calibration");
  }
  if (meta.num_entities > kMaxSnapshotRows || meta.num_relations > kMaxSnapshotRows) {
    return Status::TooLarge("snapshot has too many entities or relations");
  }
  size_t pos = kFixedHeaderBytes + meta_len;
  // Each name takes at least 5 bytes (length + one byte) and each row dim * 4:
  // check that the counts fit in what is left before allocating anything.
  const uint64_t rows = meta.num_entities + meta.num_relations * (meta.reciprocal ? 2 : 1);
  const uint64_t param_bytes = rows * meta.dim * sizeof(float);
  if (rows * 5 + param_bytes > body_end - pos) {
    return Status::Corruption("snapshot truncated: " + std::to_string(meta.num_entities) +
                              " entities and " + std::to_string(meta.num_relations) +
                              " relations of dim " + std::to_string(meta.dim) +
                              " do not fit in the file");
  }
  const size_t vocab_end = body_end - param_bytes;
  Vocabulary entities, relations;
  ROBOCSE_RETURN_IF_ERROR(GetVocabulary(bytes, &pos, vocab_end, meta.num_entities, "entity",
                                        &entities));
  ROBOCSE_RETURN_IF_ERROR(GetVocabulary(bytes, &pos, vocab_end, meta.num_relations, "relation",
                                        &relations));
  if (pos != vocab_end) {
    return Status::Corruption("snapshot has " + std::to_string(vocab_end - pos) +
                              " unexpected bytes between the vocabularies and the parameters");
  }
  std::vector<float> et(meta.num_entities * meta.dim), rt(meta.num_relations * meta.dim);
  GetFloats(bytes.data() + pos, et.size(), et.data());
  pos += et.size() * sizeof(float);
  GetFloats(bytes.data() + pos, rt.size(), rt.data());
  pos += rt.size() * sizeof(float);
  std::vector<float> it(meta.reciprocal ? rt.size() : 0);
  GetFloats(bytes.data() + pos, it.size(), it.data());
  for (float x : et) {
    if (!std::isfinite(x)) return Status::Corruption("entity parameters hold a non-finite value");
  }
  for (const auto* table : {&rt, &it}) {
    for (float x : *table) {
      if (!std::isfinite(x)) return Status::Corruption("relation parameters hold a non-finite value");
    }
  }
  ModelOptions options;
  options.kind = meta.kind;
  options.dim = meta.dim;
  options.init_scale = dm.init_scale;
  options.reciprocal = meta.reciprocal;
  auto model = Model::FromTables(options, meta.num_entities, meta.num_relations, std::move(et),
                                 std::move(rt), std::move(it));
  if (!model.ok()) return Status::InvalidArgument(model.status().message());
  return std::shared_ptr<const Snapshot>(std::make_shared<Snapshot>(
      std::move(meta), std::move(entities), std::move(relations), std::move(model).value()));
}

// ---- Files ----

namespace {

std::string ErrnoMessage(const std::string& what, const std::string& path) {
  return what + " " + path + ": " + std::strerror(errno);
}

Status WriteAll(int fd, const char* data, size_t n, const std::string& path) {
  while (n > 0) {
    ssize_t w = ::write(fd, data, n);
    if (w < 0) {
      if (errno == EINTR) continue;
      return Status::IOError(ErrnoMessage("cannot write", path));
    }
    data += w;
    n -= static_cast<size_t>(w);
  }
  return Status::OK();
}

}  // namespace

Status WriteSnapshotFile(const std::string& path, const Snapshot& snapshot) {
  static std::atomic<uint64_t> counter{0};
  const std::string bytes = EncodeSnapshot(snapshot);
  const std::string tmp =
      path + ".tmp." + std::to_string(::getpid()) + "." + std::to_string(counter++);
  int fd = ::open(tmp.c_str(), O_WRONLY | O_CREAT | O_TRUNC | O_CLOEXEC, 0644);
  if (fd < 0) return Status::IOError(ErrnoMessage("cannot create", tmp));
  Status s = WriteAll(fd, bytes.data(), bytes.size(), tmp);
  if (s.ok() && ::fsync(fd) != 0) s = Status::IOError(ErrnoMessage("cannot fsync", tmp));
  if (::close(fd) != 0 && s.ok()) s = Status::IOError(ErrnoMessage("cannot close", tmp));
  if (s.ok() && ::rename(tmp.c_str(), path.c_str()) != 0) {
    s = Status::IOError(ErrnoMessage("cannot rename to", path));
  }
  if (!s.ok()) {
    ::unlink(tmp.c_str());
    return s;
  }
  // Make the rename itself durable.
  std::string dir = ".";
  if (auto slash = path.find_last_of('/'); slash != std::string::npos) {
    dir = slash == 0 ? "/" : path.substr(0, slash);
  }
  int dfd = ::open(dir.c_str(), O_RDONLY | O_DIRECTORY | O_CLOEXEC);
  if (dfd >= 0) {
    int rc = ::fsync(dfd);
    ::close(dfd);
    if (rc != 0) return Status::IOError(ErrnoMessage("cannot fsync folder", dir));
  }
  return Status::OK();
}

Result<std::shared_ptr<const Snapshot>> ReadSnapshotFile(const std::string& path) {
  int fd = ::open(path.c_str(), O_RDONLY | O_CLOEXEC);
  if (fd < 0) return Status::IOError(ErrnoMessage("cannot open", path));
  struct stat st;
  if (::fstat(fd, &st) != 0) {
    Status s = Status::IOError(ErrnoMessage("cannot stat", path));
    ::close(fd);
    return s;
  }
  if (static_cast<uint64_t>(st.st_size) > kMaxSnapshotFileBytes) {
    ::close(fd);
    return Status::TooLarge(path + ": snapshot file of " + std::to_string(st.st_size) +
                            " bytes exceeds the limit");
  }
  std::string bytes(static_cast<size_t>(st.st_size), '\0');
  size_t got = 0;
  while (got < bytes.size()) {
    ssize_t r = ::read(fd, bytes.data() + got, bytes.size() - got);
    if (r < 0) {
      if (errno == EINTR) continue;
      Status s = Status::IOError(ErrnoMessage("cannot read", path));
      ::close(fd);
      return s;
    }
    if (r == 0) break;
    got += static_cast<size_t>(r);
  }
  ::close(fd);
  bytes.resize(got);
  auto snap = DecodeSnapshot(bytes);
  if (!snap.ok()) return snap.status().WithContext(path);
  return snap;
}

// ---- Registry ----

namespace {
RetentionOptions Normalized(RetentionOptions o) {
  if (o.retain == 0) o.retain = 1;
  if (!(o.retain_seconds > 0)) o.retain_seconds = 0;  // NaN and negatives too
  return o;
}
}  // namespace

SnapshotRegistry::SnapshotRegistry(RetentionOptions options) : options_(Normalized(std::move(options))) {}

SnapshotRegistry::Clock::time_point SnapshotRegistry::Now() const {
  return options_.clock ? options_.clock() : Clock::now();
}

SnapshotRegistry::Entry SnapshotRegistry::MakeEntry(std::shared_ptr<const Snapshot> snapshot, const char* caller) const {
  if (!snapshot) {
    std::fprintf(stderr, "robocse: SnapshotRegistry::%s(nullptr)\n", caller);
    std::abort();
  }
  // The compact table is built here, by the publishing thread, so that no
  // query waits for it and the memory budget counts it.
  (void)snapshot->compact();
  const size_t bytes = snapshot->MemoryBytes();
  return Entry{std::move(snapshot), bytes, Now()};
}

void SnapshotRegistry::Publish(std::shared_ptr<const Snapshot> snapshot) {
  Entry entry = MakeEntry(std::move(snapshot), "Publish");
  const Clock::time_point now = entry.last_used;
  const size_t bytes = entry.bytes;
  std::vector<std::shared_ptr<const Snapshot>> dropped;  // released outside the lock
  std::lock_guard<std::mutex> lock(mu_);
  retained_.push_back(std::move(entry));
  bytes_ += bytes;
  PruneLocked(now, &dropped);
  latest_.store(retained_.back().snapshot);
}

void SnapshotRegistry::Adopt(std::shared_ptr<const Snapshot> snapshot) {
  Entry entry = MakeEntry(std::move(snapshot), "Adopt");
  const Clock::time_point now = entry.last_used;
  const uint64_t v = entry.snapshot->meta().version;
  std::vector<std::shared_ptr<const Snapshot>> dropped;
  std::lock_guard<std::mutex> lock(mu_);
  auto it = retained_.begin();
  while (it != retained_.end() && it->snapshot->meta().version < v) ++it;
  if (it != retained_.end() && it->snapshot->meta().version == v) return;
  if (it == retained_.end() && !retained_.empty()) return;  // newer than the latest: Publish's job
  bytes_ += entry.bytes;
  retained_.insert(it, std::move(entry));
  PruneLocked(now, &dropped);
  latest_.store(retained_.back().snapshot);
}

void SnapshotRegistry::PruneLocked(Clock::time_point now, std::vector<std::shared_ptr<const Snapshot>>* dropped) {
  // Entries before `first_kept` may go; the `retain` newest stay.
  const size_t first_kept = retained_.size() > options_.retain ? retained_.size() - options_.retain : 0;
  const auto horizon = std::chrono::duration<double>(options_.retain_seconds);
  auto drop = [&](size_t i) {
    bytes_ -= retained_[i].bytes;
    dropped->push_back(std::move(retained_[i].snapshot));
    retained_.erase(retained_.begin() + static_cast<std::ptrdiff_t>(i));
  };
  size_t candidates = first_kept;
  for (size_t i = 0; i < candidates;) {
    if (std::chrono::duration<double>(now - retained_[i].last_used) >= horizon) {
      drop(i);
      --candidates;
    } else {
      ++i;
    }
  }
  while (bytes_ > options_.max_bytes && candidates > 0) {
    size_t lru = 0;
    for (size_t i = 1; i < candidates; ++i) {
      if (retained_[i].last_used < retained_[lru].last_used) lru = i;
    }
    drop(lru);
    --candidates;
  }
}

std::shared_ptr<const Snapshot> SnapshotRegistry::Latest() const { return latest_.load(); }

Result<std::shared_ptr<const Snapshot>> SnapshotRegistry::Get(uint64_t version) const {
  const Clock::time_point now = Now();
  std::lock_guard<std::mutex> lock(mu_);
  for (auto it = retained_.rbegin(); it != retained_.rend(); ++it) {
    if (it->snapshot->meta().version == version) {
      if (now > it->last_used) it->last_used = now;
      return it->snapshot;
    }
  }
  return Status::UnknownVersion("snapshot version " + std::to_string(version) +
                                " is not retained");
}

std::vector<SnapshotMeta> SnapshotRegistry::List() const {
  std::lock_guard<std::mutex> lock(mu_);
  std::vector<SnapshotMeta> out;
  out.reserve(retained_.size());
  for (const auto& e : retained_) out.push_back(e.snapshot->meta());
  return out;
}

size_t SnapshotRegistry::MemoryBytes() const {
  std::lock_guard<std::mutex> lock(mu_);
  return bytes_;
}

namespace {

std::vector<RankedAnswer> Ranked(const std::vector<ScoredId>& top, float temperature, double log_normalizer) {
  std::vector<RankedAnswer> out;
  out.reserve(top.size());
  for (const ScoredId& s : top) {
    out.push_back({s.id, s.score, Confidence(s.score), SoftmaxProbability(s.score, temperature, log_normalizer)});
  }
  return out;
}

std::function<bool(uint32_t)> ExcludeFn(const std::vector<uint32_t>& excluded) {
  if (excluded.empty()) return {};
  return [&excluded](uint32_t id) { return std::binary_search(excluded.begin(), excluded.end(), id); };
}

// The log normaliser over the candidates left when `excluded` are removed
// from those `log_all` sums over: log(exp(log_all) - sum_e exp(score(e) /
// t)), where score(e) is each excluded candidate's exact score. When that
// difference is lost to rounding (the excluded hold all but ~1e-9 of the
// mass), the normaliser of the listed answers `top`, the least it can be.
double WithoutExcluded(double log_all, float t, const std::vector<uint32_t>& excluded,
                       const std::function<float(uint32_t)>& score, const std::vector<ScoredId>& top) {
  if (excluded.empty()) return log_all;
  double gone = 0;
  for (uint32_t e : excluded) gone += std::exp(static_cast<double>(score(e)) / t - log_all);
  if (gone < 1 - 1e-9) return log_all + std::log1p(-gone);
  if (top.empty()) return log_all;
  std::vector<float> listed;
  for (const ScoredId& s : top) listed.push_back(s.score);
  return LogSumExp(listed.data(), listed.size(), t);
}

}  // namespace

std::vector<std::vector<RankedAnswer>> Snapshot::Answer(std::span<const CompletionQuery* const> queries,
                                                        const ScanOptions& scan) const {
  std::vector<std::vector<RankedAnswer>> out(queries.size());
  const Calibration& cal = meta_.calibration;
  std::vector<EntityQuery> entity_queries;
  std::vector<size_t> members;
  for (size_t i = 0; i < queries.size(); ++i) {
    const CompletionQuery& q = *queries[i];
    if (q.missing == Missing::kRelation) {
      thread_local std::vector<float> scores;
      const size_t n = relations_.size();
      scores.resize(n);
      model_.ScoreRelations(q.h, q.t, scores.data());
      const std::vector<ScoredId> top = TopK(scores.data(), n, q.k, ExcludeFn(q.excluded));
      for (uint32_t e : q.excluded) {
        if (e < n) scores[e] = -std::numeric_limits<float>::infinity();
      }
      const double lse = top.empty() ? 0.0 : LogSumExp(scores.data(), n, cal.relation_temperature);
      out[i] = Ranked(top, cal.relation_temperature, lse);
      continue;
    }
    EntityQuery e;
    e.head = q.missing == Missing::kHead;
    e.h = q.h;
    e.r = q.r;
    e.t = q.t;
    e.k = q.k;
    e.exclude = ExcludeFn(q.excluded);
    e.temperature = cal.temperature;
    entity_queries.push_back(std::move(e));
    members.push_back(i);
  }
  if (!entity_queries.empty()) {
    std::vector<EntityAnswer> answers(entity_queries.size());
    AnswerEntityQueries(model_, compact(), entity_queries, answers, scan);
    for (size_t g = 0; g < members.size(); ++g) {
      const CompletionQuery& q = *queries[members[g]];
      // The scan's normaliser sums every entity; the excluded ones' exact
      // scores are taken back out.
      const auto score = [&](uint32_t id) {
        return q.missing == Missing::kHead ? model_.ScoreHead({id, q.r, q.t}) : model_.Score({q.h, q.r, id});
      };
      const double lse = WithoutExcluded(answers[g].log_normalizer, cal.temperature, q.excluded, score, answers[g].top);
      out[members[g]] = Ranked(answers[g].top, cal.temperature, lse);
    }
  }
  return out;
}

TripleScores Snapshot::ScoreTriple(const Triple& x) const {
  TripleScores s;
  // The same floats as the query op's, bit for bit.
  s.score = model_.Score(x);
  s.head_score = model_.ScoreHead(x);
  s.confidence = Confidence(s.score);
  s.probability = PlattProbability(s.score, meta_.calibration);
  return s;
}

}  // namespace robocse
