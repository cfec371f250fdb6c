// Fuzz target: a snapshot file as robocsed's restore, its start-up load of
// stored snapshots and `robocse eval --model` read it.
//
// Each input is the bytes of one file. It goes through DecodeSnapshot
// (restore and the daemon's start-up) and ReadSnapshotFile (the CLI's
// --model; here on a memory-backed file). When the input is refused only
// for its checksum, it is decoded once more with the checksum recomputed,
// so that mutations reach the metadata, vocabulary and parameter checks
// behind it. Beyond the sanitizers it checks what snapshot.h promises:
//   - a refused file gets Corruption, InvalidArgument or TooLarge, and
//     ReadSnapshotFile refuses it with the same code;
//   - an accepted snapshot is consistent: counts agree, names are valid and
//     distinct, parameters finite, model options valid (so rows added later
//     are finite), at most kMaxHyperparameters hyperparameters;
//   - EncodeSnapshot of it decodes to the same snapshot, and encoding that
//     again gives the same bytes.
#include <fcntl.h>
#include <sys/mman.h>
#include <unistd.h>

#include <cmath>
#include <cstddef>
#include <cstdint>
#include <cstring>
#include <string>
#include <string_view>

#include "fuzz_check.h"
#include "robocse/snapshot.h"
#include "snapshot/crc32c.h"

namespace robocse {
namespace {

bool SameSnapshot(const Snapshot& a, const Snapshot& b) {
  const SnapshotMeta& x = a.meta();
  const SnapshotMeta& y = b.meta();
  if (x.version != y.version || x.created_unix_ms != y.created_unix_ms ||
      x.trained_through_seq != y.trained_through_seq || x.training_steps != y.training_steps ||
      x.kind != y.kind || x.dim != y.dim || x.num_entities != y.num_entities ||
      x.num_relations != y.num_relations || x.hyperparameters.size() != y.hyperparameters.size()) {
    return false;
  }
  for (auto i = x.hyperparameters.begin(), j = y.hyperparameters.begin(); i != x.hyperparameters.end(); ++i, ++j) {
    if (i->first != j->first || i->second.index() != j->second.index()) return false;
    if (const double* d = std::get_if<double>(&i->second)) {
      // Compared as bits: NaN hyperparameters are informational and allowed.
      const double e = std::get<double>(j->second);
      if (std::memcmp(d, &e, sizeof e) != 0) return false;
    } else if (std::get<std::string>(i->second) != std::get<std::string>(j->second)) {
      return false;
    }
  }
  if (a.entities().names() != b.entities().names() || a.relations().names() != b.relations().names()) return false;
  const Model& m = a.model();
  const Model& n = b.model();
  if (m.options().init_scale != n.options().init_scale) return false;
  const size_t ef = m.num_entities() * m.dim(), rf = m.num_relations() * m.dim();
  // (An empty table may have no storage: memcmp must not see its null pointer.)
  return (ef == 0 || std::memcmp(m.entity_table(), n.entity_table(), ef * sizeof(float)) == 0) &&
         (rf == 0 || std::memcmp(m.relation_table(), n.relation_table(), rf * sizeof(float)) == 0);
}

void CheckAccepted(const Snapshot& s) {
  const SnapshotMeta& meta = s.meta();
  const Model& model = s.model();
  FUZZ_CHECK(ValidateModelOptions(model.options()).ok());
  FUZZ_CHECK(std::isfinite(model.options().init_scale) && model.options().init_scale >= 0);
  FUZZ_CHECK(meta.kind == model.kind() && meta.dim == model.dim());
  FUZZ_CHECK(meta.num_entities == s.entities().size() && meta.num_entities == model.num_entities());
  FUZZ_CHECK(meta.num_relations == s.relations().size() && meta.num_relations == model.num_relations());
  FUZZ_CHECK(meta.hyperparameters.size() <= kMaxHyperparameters);
  for (const Vocabulary* v : {&s.entities(), &s.relations()}) {
    for (uint32_t id = 0; id < v->size(); ++id) {
      FUZZ_CHECK(ValidateName(v->Name(id)).ok());
      FUZZ_CHECK(v->Find(v->Name(id)) == id);
    }
  }
  const size_t ef = model.num_entities() * model.dim(), rf = model.num_relations() * model.dim();
  for (size_t i = 0; i < ef; ++i) FUZZ_CHECK(std::isfinite(model.entity_table()[i]));
  for (size_t i = 0; i < rf; ++i) FUZZ_CHECK(std::isfinite(model.relation_table()[i]));

  const std::string encoded = EncodeSnapshot(s);
  auto again = DecodeSnapshot(encoded);
  FUZZ_CHECK(again.ok());
  FUZZ_CHECK(SameSnapshot(s, **again));
  FUZZ_CHECK(EncodeSnapshot(**again) == encoded);
}

bool Refusal(StatusCode c) {
  return c == StatusCode::kCorruption || c == StatusCode::kInvalidArgument || c == StatusCode::kTooLarge;
}

// DecodeSnapshot(bytes) with every check; returns its status.
Status DecodeAndCheck(std::string_view bytes) {
  auto snap = DecodeSnapshot(bytes);
  if (!snap.ok()) {
    FUZZ_CHECK(Refusal(snap.status().code()));
    FUZZ_CHECK(!snap.status().message().empty());
    return snap.status();
  }
  CheckAccepted(**snap);
  return Status::OK();
}

// A memory-backed file ReadSnapshotFile can open by path.
class MemFile {
 public:
  MemFile() : fd_(::memfd_create("robocse_snapshot_fuzz", MFD_CLOEXEC)) {
    FUZZ_CHECK(fd_ >= 0);
    path_ = "/proc/self/fd/" + std::to_string(fd_);
  }
  const std::string& Fill(std::string_view bytes) {
    FUZZ_CHECK(::ftruncate(fd_, 0) == 0);
    size_t done = 0;
    while (done < bytes.size()) {
      ssize_t w = ::pwrite(fd_, bytes.data() + done, bytes.size() - done, static_cast<off_t>(done));
      FUZZ_CHECK(w > 0);
      done += static_cast<size_t>(w);
    }
    return path_;
  }

 private:
  int fd_;
  std::string path_;
};

}  // namespace
}  // namespace robocse

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  using namespace robocse;
  const std::string_view bytes(reinterpret_cast<const char*>(data), size);
  const Status s = DecodeAndCheck(bytes);

  // The file path refuses or accepts the same bytes the same way.
  static MemFile file;
  auto from_file = ReadSnapshotFile(file.Fill(bytes));
  FUZZ_CHECK(from_file.status().code() == s.code());
  if (from_file.ok()) CheckAccepted(**from_file);

  // Past the checksum: the same bytes with a checksum that matches them.
  if (!s.ok() && size >= 20 && s.message().find("checksum mismatch") != std::string::npos) {
    std::string fixed(bytes);
    const uint32_t c = Crc32c(fixed.data(), fixed.size() - 4);
    for (int i = 0; i < 4; ++i) fixed[fixed.size() - 4 + i] = static_cast<char>((c >> (8 * i)) & 0xff);
    const Status f = DecodeAndCheck(fixed);
    FUZZ_CHECK(f.ok() || f.message().find("checksum mismatch") == std::string::npos);
  }
  return 0;
}
