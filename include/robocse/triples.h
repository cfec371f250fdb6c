// Triples, vocabularies and the tab-separated triple files every tool reads.
//
// A Vocabulary maps names to dense ids 0..size()-1 in order of first Add();
// ids never change once given. Names are validated by ValidateName().
//
// Thread-safety: a Vocabulary is not synchronised; concurrent const use is
// safe, any Add() needs external locking.
#pragma once

#include <array>
#include <cstddef>
#include <cstdint>
#include <functional>
#include <optional>
#include <string>
#include <string_view>
#include <unordered_map>
#include <vector>

#include "robocse/status.h"

namespace robocse {

using EntityId = uint32_t;
using RelationId = uint32_t;
using Seq = uint64_t;  // observation sequence number in the store, from 1

struct Triple {
  EntityId h = 0;
  RelationId r = 0;
  EntityId t = 0;
  friend bool operator==(const Triple&, const Triple&) = default;
  friend auto operator<=>(const Triple&, const Triple&) = default;
};

struct TripleHash {
  size_t operator()(const Triple& x) const noexcept {
    uint64_t k = (uint64_t{x.h} << 32) ^ (uint64_t{x.r} << 48) ^ x.t ^ (uint64_t{x.r} * 0x9E3779B97F4A7C15ull);
    k ^= k >> 33;
    k *= 0xff51afd7ed558ccdull;
    k ^= k >> 33;
    return static_cast<size_t>(k);
  }
};

// The longest name accepted, in bytes of UTF-8.
inline constexpr size_t kMaxNameBytes = 1024;

// OK when `name` is non-empty, at most kMaxNameBytes bytes, valid UTF-8
// (no overlong forms or surrogates), and holds no control character
// (U+0000..U+001F, U+007F..U+009F). Otherwise InvalidArgument saying why.
Status ValidateName(std::string_view name);

class Vocabulary {
 public:
  // Returns the id of `name`, adding it if new.
  // REQUIRES: ValidateName(name).ok()
  uint32_t Add(std::string_view name);
  // The id of `name`, or nullopt.
  std::optional<uint32_t> Find(std::string_view name) const;
  // REQUIRES: id < size(). The view lives until the next Add() (or the
  // Vocabulary's end).
  std::string_view Name(uint32_t id) const {
    return {bytes_.data() + offsets_[id], static_cast<size_t>(offsets_[id + 1] - offsets_[id])};
  }
  size_t size() const { return offsets_.size() - 1; }
  // A copy of every name, by id.
  std::vector<std::string> names() const;
  // Makes room for `names` more names of `bytes` bytes in all.
  void Reserve(size_t names, size_t bytes);
  // Gives back the memory reserved beyond the names held.
  void ShrinkToFit();
  // Bytes of memory held (names, their offsets and the index).
  size_t MemoryBytes() const {
    return bytes_.capacity() + offsets_.capacity() * sizeof(uint64_t) + slots_.capacity() * sizeof(uint32_t);
  }

  friend bool operator==(const Vocabulary& a, const Vocabulary& b) {
    return a.offsets_ == b.offsets_ && a.bytes_ == b.bytes_;
  }

 private:
  static constexpr uint32_t kEmptySlot = UINT32_MAX;
  void Rehash(size_t slots);
  // The names back to back, by id: name i is bytes_[offsets_[i],
  // offsets_[i + 1]). Each name is held once, in one allocation for all.
  std::string bytes_;
  std::vector<uint64_t> offsets_{0};
  // The index: an open-addressing table of ids (linear probing, a power of
  // two in size, at most half full) hashed by their names.
  std::vector<uint32_t> slots_;
};

// The names of x's head, relation and tail.
inline std::array<std::string, 3> TripleNames(const Triple& x, const Vocabulary& entities,
                                              const Vocabulary& relations) {
  return {std::string(entities.Name(x.h)), std::string(relations.Name(x.r)), std::string(entities.Name(x.t))};
}

// What ReadTripleFile does with a name not yet in a vocabulary.
enum class UnknownNames {
  kAdd,   // add it (training data)
  kSkip,  // drop the line and count it in TripleFile::skipped (test data)
  kFail,  // fail with UnknownEntity / UnknownRelation naming the line
};

struct TripleFile {
  std::vector<Triple> triples;   // one per line: repeated lines are repeated observations
  std::vector<std::string> envs; // the 4th column per triple when the file has one, else empty
  size_t skipped = 0;            // lines dropped under UnknownNames::kSkip
};

// Reads `head<TAB>relation<TAB>tail[<TAB>env]` lines (blank lines and lines
// starting with '#' are ignored; a trailing '\r' is dropped). When
// `counts_column` is true the 4th column is a positive observation count
// and the triple is repeated that many times instead.
// Fails with IOError when the file cannot be read, InvalidArgument naming
// the file and line for a malformed line or invalid name. On failure the
// vocabularies may hold names added from earlier lines.
Result<TripleFile> ReadTripleFile(const std::string& path, Vocabulary* entities,
                                  Vocabulary* relations, UnknownNames unknown,
                                  bool counts_column = false);

// Carries triples from the ids of one pair of vocabularies (entities,
// relations) to those of another by name: e.g. test triples read with a
// dataset's own vocabularies, into a snapshot's ids.
class TripleMapper {
 public:
  TripleMapper(const Vocabulary& from_entities, const Vocabulary& from_relations,
               const Vocabulary& to_entities, const Vocabulary& to_relations);
  // `x` in the target's ids, or nullopt when the target lacks one of its
  // names. REQUIRES: x's ids are within the source vocabularies.
  std::optional<Triple> Map(const Triple& x) const;
  // The target's id of source entity `e`, or nullopt.
  std::optional<EntityId> Entity(EntityId e) const;

 private:
  static constexpr uint32_t kMissing = UINT32_MAX;
  std::vector<uint32_t> entities_, relations_;  // by source id; kMissing where absent
};

}  // namespace robocse
