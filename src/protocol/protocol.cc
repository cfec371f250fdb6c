#include "robocse/protocol.h"

#include <msgpack.hpp>

#include <algorithm>
#include <array>
#include <bit>
#include <cmath>
#include <new>

namespace robocse::protocol {
namespace {

using msgpack::object;

constexpr std::array<std::string_view, kOpCount> kOpNames = {
    "ping", "observe", "query", "score", "snapshots", "export", "restore", "stats"};

// Request maps never need more fields than this; a larger map is refused
// by the unpacker before it allocates.
constexpr size_t kMaxMapFields = 16;
// request map -> triples array -> triple array -> name: three containers.
constexpr size_t kMaxNesting = 3;

std::string_view TypeName(const object& o) {
  switch (o.type) {
    case msgpack::type::NIL: return "nil";
    case msgpack::type::BOOLEAN: return "a boolean";
    case msgpack::type::POSITIVE_INTEGER: return "a positive integer";
    case msgpack::type::NEGATIVE_INTEGER: return "a negative integer";
    case msgpack::type::FLOAT32:
    case msgpack::type::FLOAT64: return "a float";
    case msgpack::type::STR: return "a string";
    case msgpack::type::BIN: return "binary";
    case msgpack::type::ARRAY: return "an array";
    case msgpack::type::MAP: return "a map";
    case msgpack::type::EXT: return "an extension value";
  }
  return "an unknown type";
}

std::string Quoted(std::string_view s) {
  std::string out = "'";
  // A field or op name echoed from a request may hold any bytes, and the
  // message goes back as a msgpack str (and into log lines): a byte that
  // starts no valid UTF-8 character, or starts a control character, becomes
  // '?'. Cut after 64 bytes, at a character boundary.
  size_t i = 0;
  while (i < s.size() && i < 64) {
    const auto lead = static_cast<unsigned char>(s[i]);
    const size_t len = lead < 0x80 ? 1 : (lead & 0xE0) == 0xC0 ? 2 : (lead & 0xF0) == 0xE0 ? 3 : 4;
    if (ValidateName(s.substr(i, len)).ok()) {
      out += s.substr(i, len);
      i += len;
    } else {
      out += '?';
      ++i;
    }
  }
  if (i < s.size()) out += "...";
  out += "'";
  return out;
}

Status WrongType(std::string_view field, std::string_view want, const object& got) {
  return Status::InvalidArgument(std::string(field) + " must be " + std::string(want) + ", not " +
                                 std::string(TypeName(got)));
}

std::string_view View(const object& o) { return {o.via.str.ptr, o.via.str.size}; }

Status GetString(const object& o, std::string_view field, size_t max_bytes, std::string* out) {
  if (o.type != msgpack::type::STR) return WrongType(field, "a string", o);
  if (o.via.str.size > max_bytes) {
    return Status::InvalidArgument(std::string(field) + " is " + std::to_string(o.via.str.size) +
                                   " bytes, over the limit of " + std::to_string(max_bytes));
  }
  out->assign(o.via.str.ptr, o.via.str.size);
  return Status::OK();
}

Status GetName(const object& o, std::string_view field, std::string* out) {
  if (o.type != msgpack::type::STR) return WrongType(field, "a name (string)", o);
  Status s = ValidateName(View(o));
  if (!s.ok()) return s.WithContext(field);
  out->assign(o.via.str.ptr, o.via.str.size);
  return Status::OK();
}

Status GetUint(const object& o, std::string_view field, uint64_t* out) {
  if (o.type == msgpack::type::NEGATIVE_INTEGER) {
    return Status::InvalidArgument(std::string(field) + " must not be negative, got " +
                                   std::to_string(o.via.i64));
  }
  if (o.type != msgpack::type::POSITIVE_INTEGER) return WrongType(field, "a non-negative integer", o);
  *out = o.via.u64;
  return Status::OK();
}

Status GetBool(const object& o, std::string_view field, bool* out) {
  if (o.type != msgpack::type::BOOLEAN) return WrongType(field, "a boolean", o);
  *out = o.via.boolean;
  return Status::OK();
}

Status GetTriples(const object& o, std::string_view field, const DecodeLimits& limits,
                  std::vector<NamedTriple>* out) {
  if (o.type != msgpack::type::ARRAY) return WrongType(field, "an array of [h, r, t] triples", o);
  const auto& arr = o.via.array;
  if (arr.size == 0) return Status::InvalidArgument(std::string(field) + " is empty");
  if (arr.size > limits.max_batch_triples) {
    return Status::TooLarge(std::string(field) + " holds " + std::to_string(arr.size) +
                            " triples, over the limit of " + std::to_string(limits.max_batch_triples));
  }
  out->clear();
  out->reserve(arr.size);
  for (uint32_t i = 0; i < arr.size; ++i) {
    const object& x = arr.ptr[i];
    std::string where = std::string(field) + "[" + std::to_string(i) + "]";
    if (x.type != msgpack::type::ARRAY || x.via.array.size != 3) {
      if (x.type == msgpack::type::ARRAY) {
        return Status::InvalidArgument(where + " must be [h, r, t], not an array of " +
                                       std::to_string(x.via.array.size));
      }
      return WrongType(where, "an array [h, r, t]", x);
    }
    NamedTriple t;
    ROBOCSE_RETURN_IF_ERROR(GetName(x.via.array.ptr[0], where + " head", &t.h));
    ROBOCSE_RETURN_IF_ERROR(GetName(x.via.array.ptr[1], where + " relation", &t.r));
    ROBOCSE_RETURN_IF_ERROR(GetName(x.via.array.ptr[2], where + " tail", &t.t));
    out->push_back(std::move(t));
  }
  return Status::OK();
}

// The fields of a request map, each taken at most once; whatever is left
// at the end is an unknown field.
class Fields {
 public:
  Fields(std::string_view op, std::vector<std::pair<std::string_view, const object*>> entries)
      : op_(op), entries_(std::move(entries)), used_(entries_.size(), false) {}

  // The value of `key`, or nullptr when absent. A nil value counts as absent.
  const object* Take(std::string_view key) {
    for (size_t i = 0; i < entries_.size(); ++i) {
      if (entries_[i].first == key) {
        used_[i] = true;
        return entries_[i].second->type == msgpack::type::NIL ? nullptr : entries_[i].second;
      }
    }
    return nullptr;
  }

  std::string Name(std::string_view key) const { return std::string(op_) + "." + std::string(key); }

  Status CheckAllUsed() const {
    for (size_t i = 0; i < entries_.size(); ++i) {
      if (!used_[i]) {
        return Status::InvalidArgument(std::string(op_) + ": unknown field " + Quoted(entries_[i].first));
      }
    }
    return Status::OK();
  }

 private:
  std::string_view op_;
  std::vector<std::pair<std::string_view, const object*>> entries_;
  std::vector<bool> used_;
};

Status OptionalVersion(Fields& f, std::optional<uint64_t>* version, const char* key = "version") {
  if (const object* v = f.Take(key)) {
    uint64_t x = 0;
    ROBOCSE_RETURN_IF_ERROR(GetUint(*v, f.Name(key), &x));
    *version = x;
  }
  return Status::OK();
}

Status DecodeObserve(Fields& f, const DecodeLimits& limits, ObserveRequest* r) {
  const object* triples = f.Take("triples");
  if (!triples) return Status::InvalidArgument("observe: missing field 'triples'");
  ROBOCSE_RETURN_IF_ERROR(GetTriples(*triples, f.Name("triples"), limits, &r->triples));
  if (const object* v = f.Take("env")) {
    ROBOCSE_RETURN_IF_ERROR(GetString(*v, f.Name("env"), kMaxIdBytes, &r->env));
    if (!r->env.empty()) ROBOCSE_RETURN_IF_ERROR(ValidateName(r->env).WithContext(f.Name("env")));
  }
  if (const object* v = f.Take("source")) {
    ROBOCSE_RETURN_IF_ERROR(GetString(*v, f.Name("source"), kMaxIdBytes, &r->source));
    if (!r->source.empty()) ROBOCSE_RETURN_IF_ERROR(ValidateName(r->source).WithContext(f.Name("source")));
  }
  if (const object* v = f.Take("time")) {
    double t = 0;
    if (v->type == msgpack::type::POSITIVE_INTEGER) {
      t = static_cast<double>(v->via.u64);
    } else if (v->type == msgpack::type::NEGATIVE_INTEGER) {
      t = static_cast<double>(v->via.i64);
    } else if (v->type == msgpack::type::FLOAT32 || v->type == msgpack::type::FLOAT64) {
      t = v->via.f64;
    } else {
      return WrongType(f.Name("time"), "a number (seconds since the Unix epoch)", *v);
    }
    if (!std::isfinite(t) || std::fabs(t) > 1e12) {
      return Status::InvalidArgument("observe.time must be seconds since the Unix epoch, within 1e12 of it");
    }
    r->time = t;
  }
  if (const object* v = f.Take("batch_id")) {
    if (v->type == msgpack::type::POSITIVE_INTEGER) {
      r->batch_id = std::to_string(v->via.u64);
    } else if (v->type == msgpack::type::STR) {
      std::string id;
      ROBOCSE_RETURN_IF_ERROR(GetString(*v, f.Name("batch_id"), kMaxIdBytes, &id));
      if (id.empty()) return Status::InvalidArgument("observe.batch_id is empty");
      r->batch_id = std::move(id);
    } else {
      return WrongType(f.Name("batch_id"), "a string or a non-negative integer", *v);
    }
  }
  return Status::OK();
}

Status DecodeQuery(Fields& f, const DecodeLimits& limits, QueryRequest* r) {
  std::optional<std::string>* slots[3] = {&r->h, &r->r, &r->t};
  const char* keys[3] = {"h", "r", "t"};
  const char* what[3] = {"head", "relation", "tail"};
  std::string missing;
  int n_missing = 0;
  for (int i = 0; i < 3; ++i) {
    if (const object* v = f.Take(keys[i])) {
      std::string name;
      ROBOCSE_RETURN_IF_ERROR(GetName(*v, f.Name(keys[i]) + " (" + what[i] + ")", &name));
      *slots[i] = std::move(name);
    } else {
      ++n_missing;
      if (!missing.empty()) missing += ", ";
      missing += keys[i];
      r->missing = static_cast<Slot>(i);
    }
  }
  if (n_missing != 1) {
    return Status::InvalidArgument("query: exactly one of h, r, t must be missing (the slot to complete); " +
                                   (n_missing == 0 ? std::string("none is")
                                                   : std::to_string(n_missing) + " are (" + missing + ")"));
  }
  if (const object* v = f.Take("k")) {
    uint64_t k = 0;
    ROBOCSE_RETURN_IF_ERROR(GetUint(*v, f.Name("k"), &k));
    if (k < 1) return Status::InvalidArgument("query.k must be at least 1, got 0");
    if (k > limits.max_k) {
      return Status::TooLarge("query.k is " + std::to_string(k) + ", over the limit of " +
                              std::to_string(limits.max_k));
    }
    r->k = static_cast<uint32_t>(k);
  }
  ROBOCSE_RETURN_IF_ERROR(OptionalVersion(f, &r->version));
  ROBOCSE_RETURN_IF_ERROR(OptionalVersion(f, &r->min_version, "min_version"));
  if (const object* v = f.Take("exclude_known")) {
    ROBOCSE_RETURN_IF_ERROR(GetBool(*v, f.Name("exclude_known"), &r->exclude_known));
  }
  return Status::OK();
}

Status DecodeScore(Fields& f, const DecodeLimits& limits, ScoreRequest* r) {
  const object* triples = f.Take("triples");
  if (!triples) return Status::InvalidArgument("score: missing field 'triples'");
  ROBOCSE_RETURN_IF_ERROR(GetTriples(*triples, f.Name("triples"), limits, &r->triples));
  ROBOCSE_RETURN_IF_ERROR(OptionalVersion(f, &r->version));
  return OptionalVersion(f, &r->min_version, "min_version");
}

Status DecodeRestore(Fields& f, RestoreRequest* r) {
  const object* data = f.Take("data");
  if (!data) return Status::InvalidArgument("restore: missing field 'data' (a snapshot file as binary)");
  if (data->type != msgpack::type::BIN) return WrongType(f.Name("data"), "binary (a snapshot file)", *data);
  if (data->via.bin.size == 0) return Status::InvalidArgument("restore.data is empty");
  r->data.assign(data->via.bin.ptr, data->via.bin.size);
  return Status::OK();
}

Status Unpack(const char* data, size_t size, const DecodeLimits& limits, msgpack::object_handle* oh) {
  if (size == 0) return Status::InvalidArgument("empty message; a request is one msgpack map");
  if (size > limits.max_message_bytes) {
    return Status::TooLarge("request is " + std::to_string(size) + " bytes, over the limit of " +
                            std::to_string(limits.max_message_bytes));
  }
  // Every element of an array or map takes at least one byte, so a count
  // above the bytes in the message is a lie; capping the limits there keeps
  // what the unpacker allocates up front proportional to the message.
  const size_t array_cap = std::max<size_t>(limits.max_batch_triples, 3);
  const bool array_capped_by_size = size < array_cap;
  const size_t map_cap = std::min(kMaxMapFields, size / 2);
  msgpack::unpack_limit lim(std::min(array_cap, size), map_cap, limits.max_string_bytes,
                            limits.max_message_bytes, /*ext=*/0, kMaxNesting);
  size_t off = 0;
  try {
    *oh = msgpack::unpack(data, size, off, nullptr, nullptr, lim);
  } catch (const msgpack::insufficient_bytes&) {
    return Status::InvalidArgument("truncated msgpack: the message ends inside a value");
  } catch (const msgpack::array_size_overflow&) {
    if (array_capped_by_size) {
      return Status::InvalidArgument("malformed msgpack: an array claims more elements than the message holds");
    }
    return Status::TooLarge("an array holds more than " + std::to_string(array_cap) +
                            " elements (the limit of triples per batch)");
  } catch (const msgpack::map_size_overflow&) {
    if (map_cap < kMaxMapFields) {
      return Status::InvalidArgument("malformed msgpack: a map claims more fields than the message holds");
    }
    return Status::InvalidArgument("a map holds more than " + std::to_string(kMaxMapFields) + " fields");
  } catch (const msgpack::str_size_overflow&) {
    return Status::InvalidArgument("a string is longer than " + std::to_string(limits.max_string_bytes) +
                                   " bytes");
  } catch (const msgpack::bin_size_overflow&) {
    return Status::TooLarge("a binary value is longer than " + std::to_string(limits.max_message_bytes) +
                            " bytes");
  } catch (const msgpack::ext_size_overflow&) {
    return Status::InvalidArgument("msgpack extension types are not accepted");
  } catch (const msgpack::depth_size_overflow&) {
    return Status::InvalidArgument("values nested deeper than " + std::to_string(kMaxNesting) +
                                   " levels (request map, triples array, triple)");
  } catch (const msgpack::parse_error&) {
    return Status::InvalidArgument("not msgpack: the message holds a byte that starts no msgpack value");
  } catch (const std::bad_alloc&) {
    return Status::TooLarge("request needs more memory than the server can give it");
  } catch (const std::exception& e) {
    return Status::InvalidArgument(std::string("malformed msgpack: ") + e.what());
  }
  if (oh->get().type != msgpack::type::MAP) {
    // Said before any complaint about what follows: a frame that starts
    // with some other value (JSON text starts with an integer) is not a
    // request map, whatever comes after it.
    return Status::InvalidArgument("not a map: a request must be a msgpack map; this message starts with " +
                                   std::string(TypeName(oh->get())) +
                                   (off != size ? " followed by " + std::to_string(size - off) + " more bytes"
                                                : std::string()));
  }
  if (off != size) {
    return Status::InvalidArgument("trailing bytes: " + std::to_string(size - off) +
                                   " bytes follow the request map; a request is exactly one msgpack map");
  }
  return Status::OK();
}

Status DecodeChecked(const char* data, size_t size, const DecodeLimits& limits, Request* request,
                     std::optional<Op>* named_op) {
  request->id.clear();
  msgpack::object_handle oh;
  ROBOCSE_RETURN_IF_ERROR(Unpack(data, size, limits, &oh));
  const object& root = oh.get();  // a map (Unpack)

  std::vector<std::pair<std::string_view, const object*>> entries;
  entries.reserve(root.via.map.size);
  const object* id = nullptr;
  const object* op = nullptr;
  for (uint32_t i = 0; i < root.via.map.size; ++i) {
    const auto& kv = root.via.map.ptr[i];
    if (kv.key.type != msgpack::type::STR) return WrongType("a request's keys", "strings", kv.key);
    std::string_view key = View(kv.key);
    for (const auto& e : entries) {
      if (e.first == key) return Status::InvalidArgument("field " + Quoted(key) + " appears twice");
    }
    if (key == "id") id = &kv.val;
    if (key == "op") op = &kv.val;
    entries.emplace_back(key, &kv.val);
  }

  if (id) {
    switch (id->type) {
      case msgpack::type::NIL:
      case msgpack::type::BOOLEAN:
      case msgpack::type::POSITIVE_INTEGER:
      case msgpack::type::NEGATIVE_INTEGER:
      case msgpack::type::FLOAT32:
      case msgpack::type::FLOAT64:
        break;
      case msgpack::type::STR:
        if (id->via.str.size > kMaxIdBytes) {
          return Status::InvalidArgument("id is " + std::to_string(id->via.str.size) +
                                         " bytes, over the limit of " + std::to_string(kMaxIdBytes));
        }
        break;
      default:
        return WrongType("id", "a string, number, boolean or nil", *id);
    }
    msgpack::sbuffer buf;
    msgpack::pack(buf, *id);
    request->id.assign(buf.data(), buf.size());
  }

  if (!op) return Status::InvalidArgument("missing field 'op'");
  if (op->type != msgpack::type::STR) return WrongType("op", "a string", *op);
  std::optional<Op> which = OpFromName(View(*op));
  if (!which) {
    return Status::UnknownOp("unknown op " + Quoted(View(*op)) +
                             "; protocol v1 has ping, observe, query, score, snapshots, export, restore, stats");
  }

  if (named_op) *named_op = *which;

  // Drop id and op from the fields an op reads.
  std::erase_if(entries, [](const auto& e) { return e.first == "id" || e.first == "op"; });
  Fields f(OpName(*which), std::move(entries));
  switch (*which) {
    case Op::kPing: request->body = PingRequest{}; break;
    case Op::kObserve: {
      ObserveRequest r;
      ROBOCSE_RETURN_IF_ERROR(DecodeObserve(f, limits, &r));
      request->body = std::move(r);
      break;
    }
    case Op::kQuery: {
      QueryRequest r;
      ROBOCSE_RETURN_IF_ERROR(DecodeQuery(f, limits, &r));
      request->body = std::move(r);
      break;
    }
    case Op::kScore: {
      ScoreRequest r;
      ROBOCSE_RETURN_IF_ERROR(DecodeScore(f, limits, &r));
      request->body = std::move(r);
      break;
    }
    case Op::kSnapshots: request->body = SnapshotsRequest{}; break;
    case Op::kExport: {
      ExportRequest r;
      ROBOCSE_RETURN_IF_ERROR(OptionalVersion(f, &r.version));
      request->body = r;
      break;
    }
    case Op::kRestore: {
      RestoreRequest r;
      ROBOCSE_RETURN_IF_ERROR(DecodeRestore(f, &r));
      request->body = std::move(r);
      break;
    }
    case Op::kStats: request->body = StatsRequest{}; break;
  }
  return f.CheckAllUsed();
}

// ---- Encoding --------------------------------------------------------------

// A msgpack output stream appending to a std::string.
struct StringStream {
  std::string out;
  void write(const char* p, size_t n) { out.append(p, n); }
};

class Writer {
 public:
  Writer() : pk_(stream_) {}

  Writer& Str(std::string_view s) {
    pk_.pack_str(static_cast<uint32_t>(s.size()));
    pk_.pack_str_body(s.data(), static_cast<uint32_t>(s.size()));
    return *this;
  }
  Writer& Bin(std::string_view s) {
    pk_.pack_bin(static_cast<uint32_t>(s.size()));
    pk_.pack_bin_body(s.data(), static_cast<uint32_t>(s.size()));
    return *this;
  }
  Writer& Uint(uint64_t x) { pk_.pack_uint64(x); return *this; }
  Writer& Int(int64_t x) { pk_.pack_int64(x); return *this; }
  // msgpack-c's pack_float/pack_double write integral values as integers;
  // the schemas promise floats, so the bytes are written here.
  Writer& Float(float x) {
    const uint32_t bits = std::bit_cast<uint32_t>(x);
    char b[5] = {static_cast<char>(0xca)};
    for (int i = 0; i < 4; ++i) b[1 + i] = static_cast<char>(bits >> (24 - 8 * i));
    stream_.write(b, sizeof b);
    return *this;
  }
  Writer& Double(double x) {
    const uint64_t bits = std::bit_cast<uint64_t>(x);
    char b[9] = {static_cast<char>(0xcb)};
    for (int i = 0; i < 8; ++i) b[1 + i] = static_cast<char>(bits >> (56 - 8 * i));
    stream_.write(b, sizeof b);
    return *this;
  }
  Writer& Bool(bool b) { if (b) pk_.pack_true(); else pk_.pack_false(); return *this; }
  Writer& Nil() { pk_.pack_nil(); return *this; }
  Writer& Map(size_t n) { pk_.pack_map(static_cast<uint32_t>(n)); return *this; }
  Writer& Array(size_t n) { pk_.pack_array(static_cast<uint32_t>(n)); return *this; }
  Writer& Raw(std::string_view encoded) { stream_.write(encoded.data(), encoded.size()); return *this; }
  Writer& OptUint(const std::optional<uint64_t>& x) { return x ? Uint(*x) : Nil(); }
  Writer& OptDouble(const std::optional<double>& x) { return x ? Double(*x) : Nil(); }

  // The opening of a successful reply: {ok: true, id?, ...n more fields}.
  Writer& ReplyHead(std::string_view id, size_t n_fields) {
    Map(n_fields + 1 + (id.empty() ? 0 : 1));
    Str("ok").Bool(true);
    if (!id.empty()) Str("id").Raw(id);
    return *this;
  }

  std::string Take() { return std::move(stream_.out); }

 private:
  StringStream stream_;
  msgpack::packer<StringStream> pk_;
};

void WriteTriples(Writer& w, const std::vector<NamedTriple>& triples) {
  w.Array(triples.size());
  for (const auto& t : triples) w.Array(3).Str(t.h).Str(t.r).Str(t.t);
}

}  // namespace

std::string_view OpName(Op op) {
  auto i = static_cast<size_t>(op);
  return i < kOpNames.size() ? kOpNames[i] : std::string_view("unknown");
}

std::optional<Op> OpFromName(std::string_view name) {
  for (size_t i = 0; i < kOpNames.size(); ++i) {
    if (kOpNames[i] == name) return static_cast<Op>(i);
  }
  return std::nullopt;
}

std::string_view SlotName(Slot slot) {
  switch (slot) {
    case Slot::kHead: return "h";
    case Slot::kRelation: return "r";
    case Slot::kTail: return "t";
  }
  return "?";
}

Status DecodeRequest(const char* data, size_t size, const DecodeLimits& limits, Request* request,
                     std::optional<Op>* op) {
  if (op) op->reset();
  // Everything inside is written not to throw; this is the last line that
  // keeps a decoder surprise from becoming a crash.
  try {
    return DecodeChecked(data, size, limits, request, op);
  } catch (const std::bad_alloc&) {
    return Status::TooLarge("request needs more memory than the server can give it");
  } catch (const std::exception& e) {
    return Status::InvalidArgument(std::string("malformed request: ") + e.what());
  }
}

std::string EncodeRequest(const Request& request) {
  Writer w;
  size_t n = 1 + (request.id.empty() ? 0 : 1);
  std::visit(
      [&](const auto& b) {
        using T = std::decay_t<decltype(b)>;
        if constexpr (std::is_same_v<T, ObserveRequest>) {
          n += 1 + !b.env.empty() + !b.source.empty() + b.time.has_value() + b.batch_id.has_value();
        } else if constexpr (std::is_same_v<T, QueryRequest>) {
          n += b.h.has_value() + b.r.has_value() + b.t.has_value() + 2 + b.version.has_value() +
               b.min_version.has_value();
        } else if constexpr (std::is_same_v<T, ScoreRequest>) {
          n += 1 + b.version.has_value() + b.min_version.has_value();
        } else if constexpr (std::is_same_v<T, ExportRequest>) {
          n += b.version.has_value();
        } else if constexpr (std::is_same_v<T, RestoreRequest>) {
          n += 1;
        }
      },
      request.body);
  w.Map(n);
  w.Str("op").Str(OpName(request.op()));
  if (!request.id.empty()) w.Str("id").Raw(request.id);
  std::visit(
      [&](const auto& b) {
        using T = std::decay_t<decltype(b)>;
        if constexpr (std::is_same_v<T, ObserveRequest>) {
          w.Str("triples");
          WriteTriples(w, b.triples);
          if (!b.env.empty()) w.Str("env").Str(b.env);
          if (!b.source.empty()) w.Str("source").Str(b.source);
          if (b.time) w.Str("time").Double(*b.time);
          if (b.batch_id) w.Str("batch_id").Str(*b.batch_id);
        } else if constexpr (std::is_same_v<T, QueryRequest>) {
          if (b.h) w.Str("h").Str(*b.h);
          if (b.r) w.Str("r").Str(*b.r);
          if (b.t) w.Str("t").Str(*b.t);
          w.Str("k").Uint(b.k);
          w.Str("exclude_known").Bool(b.exclude_known);
          if (b.version) w.Str("version").Uint(*b.version);
          if (b.min_version) w.Str("min_version").Uint(*b.min_version);
        } else if constexpr (std::is_same_v<T, ScoreRequest>) {
          w.Str("triples");
          WriteTriples(w, b.triples);
          if (b.version) w.Str("version").Uint(*b.version);
          if (b.min_version) w.Str("min_version").Uint(*b.min_version);
        } else if constexpr (std::is_same_v<T, ExportRequest>) {
          if (b.version) w.Str("version").Uint(*b.version);
        } else if constexpr (std::is_same_v<T, RestoreRequest>) {
          w.Str("data").Bin(b.data);
        }
      },
      request.body);
  return w.Take();
}

std::string EncodePingReply(std::string_view id, const PingReply& reply) {
  Writer w;
  w.ReplyHead(id, 3);
  w.Str("protocol").Uint(kProtocolVersion);
  w.Str("server").Str(reply.server);
  w.Str("version").OptUint(reply.version);
  return w.Take();
}

std::string EncodeObserveReply(std::string_view id, const ObserveReply& reply) {
  Writer w;
  w.ReplyHead(id, 3);
  w.Str("accepted").Uint(reply.accepted);
  w.Str("seq").Uint(reply.seq);
  w.Str("duplicate").Bool(reply.duplicate);
  return w.Take();
}

std::string EncodeQueryReply(std::string_view id, const QueryReply& reply) {
  Writer w;
  w.ReplyHead(id, 3);
  w.Str("version").Uint(reply.version);
  w.Str("missing").Str(SlotName(reply.missing));
  w.Str("results").Array(reply.results.size());
  for (const auto& c : reply.results) {
    w.Map(4).Str("name").Str(c.name).Str("score").Float(c.score).Str("confidence").Float(c.confidence);
    w.Str("probability").Float(c.probability);
  }
  return w.Take();
}

std::string EncodeScoreReply(std::string_view id, const ScoreReply& reply) {
  Writer w;
  w.ReplyHead(id, 5);
  w.Str("version").Uint(reply.version);
  w.Str("scores").Array(reply.scores.size());
  for (float s : reply.scores) w.Float(s);
  w.Str("head_scores").Array(reply.head_scores.size());
  for (float s : reply.head_scores) w.Float(s);
  w.Str("confidences").Array(reply.confidences.size());
  for (float c : reply.confidences) w.Float(c);
  w.Str("probabilities").Array(reply.probabilities.size());
  for (float p : reply.probabilities) w.Float(p);
  return w.Take();
}

std::string EncodeSnapshotsReply(std::string_view id, const SnapshotsReply& reply) {
  Writer w;
  w.ReplyHead(id, 2);
  w.Str("latest").OptUint(reply.latest);
  w.Str("snapshots").Array(reply.snapshots.size());
  for (const auto& s : reply.snapshots) {
    w.Map(11);
    w.Str("version").Uint(s.version);
    w.Str("created_unix_ms").Int(s.created_unix_ms);
    w.Str("trained_through_seq").Uint(s.trained_through_seq);
    w.Str("entities").Uint(s.entities);
    w.Str("relations").Uint(s.relations);
    w.Str("dim").Uint(s.dim);
    w.Str("steps").Uint(s.steps);
    w.Str("loss").OptDouble(s.loss);
    w.Str("passes").OptDouble(s.passes);
    w.Str("reciprocal").Bool(s.reciprocal);
    w.Str("calibration_queries").Uint(s.calibration_queries);
  }
  return w.Take();
}

std::string EncodeExportReply(std::string_view id, const ExportReply& reply) {
  Writer w;
  w.ReplyHead(id, 2);
  w.Str("version").Uint(reply.version);
  w.Str("data").Bin(reply.data);
  return w.Take();
}

std::string EncodeRestoreReply(std::string_view id, const RestoreReply& reply) {
  Writer w;
  w.ReplyHead(id, 1);
  w.Str("version").Uint(reply.version);
  return w.Take();
}

std::string EncodeStatsReply(std::string_view id, const StatsReply& r) {
  Writer w;
  w.ReplyHead(id, 20);
  w.Str("entities").Uint(r.entities);
  w.Str("relations").Uint(r.relations);
  w.Str("observations").Uint(r.observations);
  w.Str("unique_triples").Uint(r.unique_triples);
  w.Str("version").OptUint(r.version);
  w.Str("snapshots_retained").Uint(r.snapshots_retained);
  w.Str("uptime_s").Double(r.uptime_s);
  w.Str("ingest_per_s").Double(r.ingest_per_s);
  w.Str("in_flight").Uint(r.in_flight);
  w.Str("workers").Uint(r.workers);
  w.Str("training_steps").Uint(r.training_steps);
  w.Str("training_loss").OptDouble(r.training_loss);
  w.Str("rss_bytes").Uint(r.rss_bytes);
  w.Str("model_bytes").Uint(r.model_bytes);
  w.Str("store_bytes").Uint(r.store_bytes);
  w.Str("log_records").Uint(r.log_records);
  w.Str("training");
  if (!r.training) {
    w.Nil();
  } else {
    const TrainingStats& t = *r.training;
    w.Map(19);
    w.Str("running").Bool(t.running);
    w.Str("caught_up").Bool(t.caught_up);
    w.Str("steps").Uint(t.steps);
    w.Str("sgd_updates").Uint(t.sgd_updates);
    w.Str("steps_per_s").Double(t.steps_per_s);
    w.Str("updates_per_s").Double(t.updates_per_s);
    w.Str("loss").Double(t.loss);
    w.Str("fresh_fraction").Double(t.fresh_fraction);
    w.Str("trained_through_seq").Uint(t.trained_through_seq);
    w.Str("served_through_seq").Uint(t.served_through_seq);
    w.Str("lag_observations").Uint(t.lag_observations);
    w.Str("lag_s").Double(t.lag_s);
    w.Str("ack_to_served_p50_s").Double(t.ack_to_served_p50_s);
    w.Str("ack_to_served_p99_s").Double(t.ack_to_served_p99_s);
    w.Str("publishes").Uint(t.publishes);
    w.Str("backoffs").Uint(t.backoffs);
    w.Str("catch_up_steps").Uint(t.catch_up_steps);
    w.Str("errors").Uint(t.errors);
    w.Str("last_error").Str(t.last_error);
  }
  w.Str("fleet");
  if (!r.fleet) {
    w.Nil();
  } else {
    const FleetStatsReply& f = *r.fleet;
    w.Map(12);
    w.Str("node").Str(f.node);
    w.Str("trainer").Bool(f.trainer);
    w.Str("lease_holder").Str(f.lease_holder);
    w.Str("connected").Bool(f.connected);
    w.Str("applied_stream_seq").Uint(f.applied_stream_seq);
    w.Str("stream_last_seq").Uint(f.stream_last_seq);
    w.Str("announced_version").Uint(f.announced_version);
    w.Str("installed").Uint(f.installed);
    w.Str("takeovers").Uint(f.takeovers);
    w.Str("skipped_messages").Uint(f.skipped_messages);
    w.Str("publish_errors").Uint(f.publish_errors);
    w.Str("last_error").Str(f.last_error);
  }
  w.Str("ops").Map(r.ops.size());
  for (const auto& o : r.ops) {
    w.Str(OpName(o.op)).Map(5);
    w.Str("requests").Uint(o.requests);
    w.Str("errors").Uint(o.errors);
    w.Str("p50_ms").Double(o.p50_ms);
    w.Str("p90_ms").Double(o.p90_ms);
    w.Str("p99_ms").Double(o.p99_ms);
  }
  w.Str("undecodable_requests").Uint(r.undecodable_requests);
  return w.Take();
}

std::string EncodeError(std::string_view id, const Status& status) {
  assert(!status.ok());
  Writer w;
  w.Map(2 + (id.empty() ? 0 : 1));
  w.Str("ok").Bool(false);
  if (!id.empty()) w.Str("id").Raw(id);
  w.Str("error").Map(2).Str("code").Str(status.WireCode()).Str("message").Str(status.message());
  return w.Take();
}

}  // namespace robocse::protocol
