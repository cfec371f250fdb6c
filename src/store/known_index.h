#pragma once
// The store's index of known answers, read without locks.
//
// One writer (the store's, under its own locks) appends; any number of
// readers look up concurrently and take no lock. Nothing the writer has
// published ever moves or is freed while the index lives: names and answer
// ids sit in blocks that are only appended to, and a hash table that grows
// is replaced by a larger one while the old stays allocated (all the old
// tables together are smaller than the current one). A reader sees every
// entry published before its lookup began, and may or may not see one
// published during it.

#include <atomic>
#include <bit>
#include <cstdint>
#include <cstring>
#include <functional>
#include <memory>
#include <new>
#include <string_view>
#include <vector>

#include "robocse/store.h"
#include "robocse/triples.h"

namespace robocse::store {

// Names by dense id, 0..size()-1.
class NameDirectory {
 public:
  NameDirectory() = default;
  NameDirectory(const NameDirectory&) = delete;
  NameDirectory& operator=(const NameDirectory&) = delete;
  ~NameDirectory() {
    for (auto& s : segments_) delete[] s.load(std::memory_order_relaxed);
  }

  // Writer only: `name` gets id size().
  void Append(std::string_view name) {
    const uint32_t id = size_.load(std::memory_order_relaxed);
    const auto [seg, off] = Locate(id);
    std::string_view* s = segments_[seg].load(std::memory_order_relaxed);
    if (s == nullptr) {
      s = new std::string_view[SegmentSize(seg)];
      segments_[seg].store(s, std::memory_order_release);
    }
    s[off] = Keep(name);
    size_.store(id + 1, std::memory_order_release);
  }
  uint32_t size() const { return size_.load(std::memory_order_acquire); }
  // Any thread. REQUIRES: id < size().
  std::string_view Get(uint32_t id) const {
    const auto [seg, off] = Locate(id);
    return segments_[seg].load(std::memory_order_acquire)[off];
  }

 private:
  static constexpr uint32_t kFirst = 64;  // segment s holds kFirst << s names
  static constexpr int kSegments = 27;    // 64 * (2^27 - 1) > 2^32 ids
  static constexpr size_t kBlockBytes = 64 * 1024;
  static size_t SegmentSize(int seg) { return size_t{kFirst} << seg; }
  static std::pair<int, size_t> Locate(uint32_t id) {
    const uint64_t x = uint64_t{id} + kFirst;
    const int seg = std::bit_width(x) - std::bit_width(uint64_t{kFirst});
    return {seg, static_cast<size_t>(x - (uint64_t{kFirst} << seg))};
  }
  // A copy of `name` in memory that never moves.
  std::string_view Keep(std::string_view name) {
    if (name.size() > static_cast<size_t>(block_end_ - block_pos_)) {
      const size_t bytes = std::max(kBlockBytes, name.size());
      blocks_.push_back(std::make_unique<char[]>(bytes));
      block_pos_ = blocks_.back().get();
      block_end_ = block_pos_ + bytes;
    }
    std::memcpy(block_pos_, name.data(), name.size());
    std::string_view kept(block_pos_, name.size());
    block_pos_ += name.size();
    return kept;
  }

  std::atomic<std::string_view*> segments_[kSegments] = {};
  std::atomic<uint32_t> size_{0};
  // Writer only.
  std::vector<std::unique_ptr<char[]>> blocks_;
  char* block_pos_ = nullptr;
  char* block_end_ = nullptr;
};

// For each key (a, b) of two ids, the answer ids appended to it, in the
// order appended. Keys are found by a hash of the keys' names, which the
// caller computes with KeyHash, so that a reader needs names only.
class AnswerTable {
 public:
  static uint64_t KeyHash(std::string_view a, std::string_view b) {
    const uint64_t ha = std::hash<std::string_view>{}(a);
    const uint64_t hb = std::hash<std::string_view>{}(b);
    uint64_t x = ha ^ (hb + 0x9e3779b97f4a7c15ull + (ha << 6) + (ha >> 2));
    x ^= x >> 33;  // finaliser of MurmurHash3: the table uses the low bits
    x *= 0xff51afd7ed558ccdull;
    x ^= x >> 33;
    return x;
  }

  AnswerTable() { table_.store(NewTable(kInitialSlots), std::memory_order_relaxed); }
  AnswerTable(const AnswerTable&) = delete;
  AnswerTable& operator=(const AnswerTable&) = delete;
  ~AnswerTable() {
    for (List* l : lists_) {
      for (Chunk* c = l->first; c != nullptr;) {
        Chunk* next = c->next.load(std::memory_order_relaxed);
        c->~Chunk();
        ::operator delete(c);
        c = next;
      }
      delete l;
    }
    delete table_.load(std::memory_order_relaxed);
    for (Table* t : retired_) delete t;
  }

  // Writer only: appends `answer` to key (a, b), whose names hash to `hash`.
  void Add(uint32_t a, uint32_t b, uint64_t hash, uint32_t answer) {
    List* l = FindList(table_.load(std::memory_order_relaxed), hash, a, b);
    if (l == nullptr) {
      l = new List{hash, a, b, NewChunk(kFirstChunk), nullptr};
      l->last = l->first;
      lists_.push_back(l);
      Insert(l);
    }
    Chunk* c = l->last;
    uint32_t n = c->size.load(std::memory_order_relaxed);
    if (n == c->cap) {
      Chunk* fresh = NewChunk(std::min<uint32_t>(2 * c->cap, kMaxChunk));
      fresh->ids()[0] = answer;
      fresh->size.store(1, std::memory_order_relaxed);
      c->next.store(fresh, std::memory_order_release);
      l->last = fresh;
      return;
    }
    c->ids()[n] = answer;
    c->size.store(n + 1, std::memory_order_release);
  }

  // Any thread: calls fn(answer) for the answers of the key whose names
  // hash to `hash` and for which same_key(a, b) holds (it compares the
  // names of ids a and b with the caller's).
  template <class SameKey, class Fn>
  void ForEach(uint64_t hash, const SameKey& same_key, const Fn& fn) const {
    const Table* t = table_.load(std::memory_order_acquire);
    for (size_t i = hash & t->mask;; i = (i + 1) & t->mask) {
      const List* l = t->slots[i].load(std::memory_order_acquire);
      if (l == nullptr) return;
      if (l->hash != hash || !same_key(l->a, l->b)) continue;
      for (const Chunk* c = l->first; c != nullptr; c = c->next.load(std::memory_order_acquire)) {
        const uint32_t n = c->size.load(std::memory_order_acquire);
        for (uint32_t k = 0; k < n; ++k) fn(c->ids()[k]);
      }
      return;
    }
  }

 private:
  static constexpr size_t kInitialSlots = 64;
  static constexpr uint32_t kFirstChunk = 2;
  static constexpr uint32_t kMaxChunk = 4096;
  struct Chunk {
    std::atomic<uint32_t> size{0};
    uint32_t cap = 0;
    std::atomic<Chunk*> next{nullptr};
    uint32_t* ids() { return reinterpret_cast<uint32_t*>(this + 1); }
    const uint32_t* ids() const { return reinterpret_cast<const uint32_t*>(this + 1); }
  };
  static_assert(sizeof(Chunk) % alignof(uint32_t) == 0);
  struct List {
    uint64_t hash;
    uint32_t a, b;
    Chunk* first;  // constant once the list is published
    Chunk* last;   // writer only
  };
  struct Table {
    size_t mask;
    std::unique_ptr<std::atomic<List*>[]> slots;
  };

  static Chunk* NewChunk(uint32_t cap) {
    void* p = ::operator new(sizeof(Chunk) + size_t{cap} * sizeof(uint32_t));
    Chunk* c = new (p) Chunk;
    c->cap = cap;
    return c;
  }
  static Table* NewTable(size_t slots) {
    auto* t = new Table{slots - 1, std::make_unique<std::atomic<List*>[]>(slots)};
    for (size_t i = 0; i < slots; ++i) t->slots[i].store(nullptr, std::memory_order_relaxed);
    return t;
  }
  static List* FindList(const Table* t, uint64_t hash, uint32_t a, uint32_t b) {
    for (size_t i = hash & t->mask;; i = (i + 1) & t->mask) {
      List* l = t->slots[i].load(std::memory_order_relaxed);
      if (l == nullptr) return nullptr;
      if (l->hash == hash && l->a == a && l->b == b) return l;
    }
  }
  static void Place(Table* t, List* l) {
    size_t i = l->hash & t->mask;
    while (t->slots[i].load(std::memory_order_relaxed) != nullptr) i = (i + 1) & t->mask;
    t->slots[i].store(l, std::memory_order_release);
  }
  // Writer only: publishes a new key, growing the table to keep it at most
  // half full.
  void Insert(List* l) {
    Table* t = table_.load(std::memory_order_relaxed);
    if (2 * lists_.size() > t->mask + 1) {
      Table* bigger = NewTable(2 * (t->mask + 1));
      for (List* old : lists_) Place(bigger, old);  // includes l
      table_.store(bigger, std::memory_order_release);
      retired_.push_back(t);  // a reader may still be probing it
      return;
    }
    Place(t, l);
  }

  std::atomic<Table*> table_;
  // Writer only.
  std::vector<List*> lists_;
  std::vector<Table*> retired_;
};

// The known answers of the three completion queries of every observed
// triple: the tails of (h, r, ?), the heads of (?, r, t) and the relations
// of (h, ?, t), each in the order first observed.
class KnownIndex {
 public:
  // Writer only: indexes a triple observed for the first time, whose names
  // are in `entities` and `relations`.
  void Add(const Triple& t, const Vocabulary& entities, const Vocabulary& relations) {
    while (entities_.size() <= std::max(t.h, t.t)) entities_.Append(entities.Name(entities_.size()));
    while (relations_.size() <= t.r) relations_.Append(relations.Name(relations_.size()));
    const std::string_view h = entities_.Get(t.h), r = relations_.Get(t.r), tt = entities_.Get(t.t);
    tails_.Add(t.h, t.r, AnswerTable::KeyHash(h, r), t.t);
    heads_.Add(t.r, t.t, AnswerTable::KeyHash(r, tt), t.h);
    relations_of_.Add(t.h, t.t, AnswerTable::KeyHash(h, tt), t.r);
  }

  // Any thread, no lock: calls fn with the name of each known answer of
  // the query whose two given parts are named a and b (h and r for a
  // missing tail, r and t for a missing head, h and t for a missing
  // relation).
  template <class Fn>
  void ForEach(AnswerSlot missing, std::string_view a, std::string_view b, const Fn& fn) const {
    const NameDirectory& da = missing == AnswerSlot::kHead ? relations_ : entities_;
    const NameDirectory& db = missing == AnswerSlot::kTail ? relations_ : entities_;
    const NameDirectory& answers = missing == AnswerSlot::kRelation ? relations_ : entities_;
    const AnswerTable& table = missing == AnswerSlot::kTail   ? tails_
                               : missing == AnswerSlot::kHead ? heads_
                                                              : relations_of_;
    table.ForEach(
        AnswerTable::KeyHash(a, b), [&](uint32_t ia, uint32_t ib) { return da.Get(ia) == a && db.Get(ib) == b; },
        [&](uint32_t answer) { fn(answers.Get(answer)); });
  }

 private:
  NameDirectory entities_, relations_;
  AnswerTable tails_, heads_, relations_of_;
};

}  // namespace robocse::store
