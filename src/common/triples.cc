#include "robocse/triples.h"

#include <charconv>
#include <fstream>

namespace robocse {

Status ValidateName(std::string_view name) {
  if (name.empty()) return Status::InvalidArgument("name is empty");
  if (name.size() > kMaxNameBytes) {
    return Status::InvalidArgument("name is " + std::to_string(name.size()) + " bytes, over the limit of " +
                                   std::to_string(kMaxNameBytes));
  }
  const auto* p = reinterpret_cast<const unsigned char*>(name.data());
  const auto* end = p + name.size();
  while (p < end) {
    uint32_t cp;
    int len;
    if (*p < 0x80) {
      cp = *p;
      len = 1;
    } else if ((*p & 0xE0) == 0xC0) {
      cp = *p & 0x1F;
      len = 2;
    } else if ((*p & 0xF0) == 0xE0) {
      cp = *p & 0x0F;
      len = 3;
    } else if ((*p & 0xF8) == 0xF0) {
      cp = *p & 0x07;
      len = 4;
    } else {
      return Status::InvalidArgument("name is not valid UTF-8");
    }
    if (end - p < len) return Status::InvalidArgument("name is not valid UTF-8 (truncated sequence)");
    for (int i = 1; i < len; ++i) {
      if ((p[i] & 0xC0) != 0x80) return Status::InvalidArgument("name is not valid UTF-8");
      cp = (cp << 6) | (p[i] & 0x3F);
    }
    static constexpr uint32_t kMinForLen[5] = {0, 0, 0x80, 0x800, 0x10000};
    if (cp < kMinForLen[len] || cp > 0x10FFFF || (cp >= 0xD800 && cp <= 0xDFFF)) {
      return Status::InvalidArgument("name is not valid UTF-8");
    }
    if (cp < 0x20 || (cp >= 0x7F && cp <= 0x9F)) {
      return Status::InvalidArgument("name contains a control character");
    }
    p += len;
  }
  return Status::OK();
}

uint32_t Vocabulary::Add(std::string_view name) {
  if (auto id = Find(name)) return *id;
  if (2 * (size() + 1) > slots_.size()) Rehash(slots_.empty() ? 16 : 2 * slots_.size());
  const auto id = static_cast<uint32_t>(size());
  bytes_.append(name);
  offsets_.push_back(bytes_.size());
  const size_t mask = slots_.size() - 1;
  size_t i = std::hash<std::string_view>{}(name) & mask;
  while (slots_[i] != kEmptySlot) i = (i + 1) & mask;
  slots_[i] = id;
  return id;
}

std::optional<uint32_t> Vocabulary::Find(std::string_view name) const {
  if (slots_.empty()) return std::nullopt;
  const size_t mask = slots_.size() - 1;
  for (size_t i = std::hash<std::string_view>{}(name) & mask;; i = (i + 1) & mask) {
    const uint32_t id = slots_[i];
    if (id == kEmptySlot) return std::nullopt;
    if (Name(id) == name) return id;
  }
}

std::vector<std::string> Vocabulary::names() const {
  std::vector<std::string> out;
  out.reserve(size());
  for (uint32_t id = 0; id < size(); ++id) out.emplace_back(Name(id));
  return out;
}

void Vocabulary::Reserve(size_t names, size_t bytes) {
  bytes_.reserve(bytes_.size() + bytes);
  offsets_.reserve(offsets_.size() + names);
  size_t slots = slots_.empty() ? 16 : slots_.size();
  while (2 * (size() + names) > slots) slots *= 2;
  if (slots != slots_.size()) Rehash(slots);
}

void Vocabulary::ShrinkToFit() {
  bytes_.shrink_to_fit();
  offsets_.shrink_to_fit();
}

void Vocabulary::Rehash(size_t slots) {
  slots_.assign(slots, kEmptySlot);
  const size_t mask = slots - 1;
  for (uint32_t id = 0; id < size(); ++id) {
    size_t i = std::hash<std::string_view>{}(Name(id)) & mask;
    while (slots_[i] != kEmptySlot) i = (i + 1) & mask;
    slots_[i] = id;
  }
}

namespace {

// Splits on tabs into at most 5 fields; returns the field count.
size_t SplitTabs(std::string_view line, std::string_view* fields) {
  size_t n = 0;
  while (n < 5) {
    size_t tab = line.find('\t');
    fields[n++] = line.substr(0, tab);
    if (tab == std::string_view::npos) break;
    line.remove_prefix(tab + 1);
  }
  return n;
}

}  // namespace

Result<TripleFile> ReadTripleFile(const std::string& path, Vocabulary* entities, Vocabulary* relations,
                                  UnknownNames unknown, bool counts_column) {
  std::ifstream in(path, std::ios::binary);
  if (!in) return Status::IOError("cannot open " + path);
  TripleFile out;
  std::string line;
  size_t line_no = 0;
  bool has_env = false;
  auto where = [&] { return path + ":" + std::to_string(line_no); };
  while (std::getline(in, line)) {
    ++line_no;
    std::string_view v(line);
    if (!v.empty() && v.back() == '\r') v.remove_suffix(1);
    if (v.empty() || v.front() == '#') continue;
    std::string_view f[5];
    size_t n = SplitTabs(v, f);
    if (n < 3 || n > 4) {
      return Status::InvalidArgument(where() + ": expected 3 or 4 tab-separated fields, found " +
                                     std::to_string(n));
    }
    for (int i = 0; i < 3; ++i) {
      if (Status s = ValidateName(f[i]); !s.ok()) return s.WithContext(where());
    }
    uint64_t repeat = 1;
    bool line_env = false;
    if (n == 4) {
      if (counts_column) {
        auto [ptr, ec] = std::from_chars(f[3].data(), f[3].data() + f[3].size(), repeat);
        if (ec != std::errc() || ptr != f[3].data() + f[3].size() || repeat == 0 || repeat > (1u << 30)) {
          return Status::InvalidArgument(where() + ": the count column is not a positive integer");
        }
      } else {
        if (Status s = ValidateName(f[3]); !s.ok()) return s.WithContext(where() + ": env");
        line_env = true;
      }
    }
    if (line_no > 0 && !out.triples.empty() && line_env != has_env) {
      return Status::InvalidArgument(where() + ": some lines have an env column and some do not");
    }
    has_env = line_env;
    std::optional<uint32_t> h, r, t;
    if (unknown == UnknownNames::kAdd) {
      h = entities->Add(f[0]);
      r = relations->Add(f[1]);
      t = entities->Add(f[2]);
    } else {
      h = entities->Find(f[0]);
      r = relations->Find(f[1]);
      t = entities->Find(f[2]);
      if (!h || !r || !t) {
        if (unknown == UnknownNames::kSkip) {
          ++out.skipped;
          continue;
        }
        if (!r) return Status::UnknownRelation(where() + ": unknown relation '" + std::string(f[1]) + "'");
        return Status::UnknownEntity(where() + ": unknown entity '" + std::string(!h ? f[0] : f[2]) + "'");
      }
    }
    for (uint64_t i = 0; i < repeat; ++i) {
      out.triples.push_back({*h, *r, *t});
      if (line_env) out.envs.emplace_back(f[3]);
    }
  }
  if (in.bad()) return Status::IOError("read error in " + path);
  return out;
}

namespace {
std::vector<uint32_t> MapNames(const Vocabulary& from, const Vocabulary& to, uint32_t missing) {
  std::vector<uint32_t> out(from.size(), missing);
  for (size_t i = 0; i < out.size(); ++i) {
    if (auto id = to.Find(from.Name(static_cast<uint32_t>(i)))) out[i] = *id;
  }
  return out;
}
}  // namespace

TripleMapper::TripleMapper(const Vocabulary& from_entities, const Vocabulary& from_relations,
                           const Vocabulary& to_entities, const Vocabulary& to_relations)
    : entities_(MapNames(from_entities, to_entities, kMissing)),
      relations_(MapNames(from_relations, to_relations, kMissing)) {}

std::optional<Triple> TripleMapper::Map(const Triple& x) const {
  const uint32_t h = entities_[x.h], r = relations_[x.r], t = entities_[x.t];
  if (h == kMissing || r == kMissing || t == kMissing) return std::nullopt;
  return Triple{h, r, t};
}

std::optional<EntityId> TripleMapper::Entity(EntityId e) const {
  if (entities_[e] == kMissing) return std::nullopt;
  return entities_[e];
}

}  // namespace robocse
