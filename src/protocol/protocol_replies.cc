// Reply decoding: the client's half of protocol v1 (robocse/protocol.h).
#include <algorithm>
#include <cmath>
#include <msgpack.hpp>
#include <string>

#include "robocse/protocol.h"

namespace robocse::protocol {
namespace {

using msgpack::object;
namespace type = msgpack::type;

// Limits on what a reply of `bytes` bytes may hold: generous (an export
// carries a whole snapshot file), but bounded so a hostile peer cannot make
// us allocate without end. Every element of an array or map takes at least
// one byte, so a count above the bytes of the reply is a lie; capping the
// limits there keeps what the unpacker allocates up front proportional to
// the reply.
msgpack::unpack_limit ReplyLimits(size_t bytes) {
  return msgpack::unpack_limit(/*array=*/std::min<size_t>(size_t{1} << 26, bytes),
                               /*map=*/std::min<size_t>(size_t{1} << 16, bytes / 2), /*str=*/1u << 20,
                               /*bin=*/0xffffffffu, /*ext=*/0, /*depth=*/16);
}

Status Malformed(std::string_view what) {
  return Status::Internal("malformed reply from the daemon: " + std::string(what));
}

// The reply unpacked; Internal when it is not msgpack.
Result<msgpack::object_handle> Unpack(std::string_view bytes) {
  try {
    return msgpack::unpack(bytes.data(), bytes.size(), nullptr, nullptr, ReplyLimits(bytes.size()));
  } catch (const std::exception& e) {
    return Malformed(std::string("not msgpack: ") + e.what());
  }
}

// The value under `key` in map `m`, or nullptr.
const object* Field(const object& m, std::string_view key) {
  if (m.type != type::MAP) return nullptr;
  for (uint32_t i = 0; i < m.via.map.size; ++i) {
    const auto& kv = m.via.map.ptr[i];
    if (kv.key.type == type::STR && std::string_view(kv.key.via.str.ptr, kv.key.via.str.size) == key) {
      return &kv.val;
    }
  }
  return nullptr;
}

Status GetUint(const object& m, std::string_view key, uint64_t* out) {
  const object* v = Field(m, key);
  if (!v || v->type != type::POSITIVE_INTEGER) return Malformed(std::string(key) + " is not an unsigned integer");
  *out = v->via.u64;
  return Status::OK();
}

Status GetOptUint(const object& m, std::string_view key, std::optional<uint64_t>* out) {
  const object* v = Field(m, key);
  if (!v || v->type == type::NIL) {
    out->reset();
    return Status::OK();
  }
  if (v->type != type::POSITIVE_INTEGER) return Malformed(std::string(key) + " is not an unsigned integer");
  *out = v->via.u64;
  return Status::OK();
}

bool AsDouble(const object& v, double* out) {
  switch (v.type) {
    case type::FLOAT32:
    case type::FLOAT64: *out = v.via.f64; return true;
    case type::POSITIVE_INTEGER: *out = static_cast<double>(v.via.u64); return true;
    case type::NEGATIVE_INTEGER: *out = static_cast<double>(v.via.i64); return true;
    default: return false;
  }
}

Status GetString(const object& m, std::string_view key, std::string* out) {
  const object* v = Field(m, key);
  if (!v || v->type != type::STR) return Malformed(std::string(key) + " is not a string");
  out->assign(v->via.str.ptr, v->via.str.size);
  return Status::OK();
}

// A number field: unsigned integers as they are, floats rounded toward
// zero; Internal for anything else.
Status GetCount(const object& m, std::string_view key, uint64_t* out) {
  const object* v = Field(m, key);
  double d = 0;
  if (v && v->type == type::POSITIVE_INTEGER) {
    *out = v->via.u64;
  } else if (v && AsDouble(*v, &d) && d >= 0 && d < 1.8e19) {
    *out = static_cast<uint64_t>(d);
  } else {
    return Malformed(std::string(key) + " is not a count");
  }
  return Status::OK();
}

Status GetDouble(const object& m, std::string_view key, double* out) {
  const object* v = Field(m, key);
  if (!v || !AsDouble(*v, out)) return Malformed(std::string(key) + " is not a number");
  return Status::OK();
}

Status GetBool(const object& m, std::string_view key, bool* out) {
  const object* v = Field(m, key);
  if (!v || v->type != type::BOOLEAN) return Malformed(std::string(key) + " is not a boolean");
  *out = v->via.boolean;
  return Status::OK();
}

}  // namespace

Result<ReplyHeader> DecodeReplyHeader(std::string_view bytes) {
  ROBOCSE_ASSIGN_OR_RETURN(msgpack::object_handle oh, Unpack(bytes));
  const object& m = oh.get();
  if (m.type != type::MAP) return Malformed("not a map");
  const object* ok = Field(m, "ok");
  if (!ok || ok->type != type::BOOLEAN) return Malformed("no ok field");
  ReplyHeader h;
  h.ok = ok->via.boolean;
  if (const object* id = Field(m, "id"); id && id->type == type::POSITIVE_INTEGER) h.id = id->via.u64;
  if (!h.ok) {
    const object* err = Field(m, "error");
    const object* code = err ? Field(*err, "code") : nullptr;
    h.error_code = code && code->type == type::STR ? std::string(code->via.str.ptr, code->via.str.size)
                                                   : std::string("malformed_reply");
  }
  return h;
}

Status CheckReply(std::string_view bytes, uint64_t expected_id) {
  ROBOCSE_ASSIGN_OR_RETURN(msgpack::object_handle oh, Unpack(bytes));
  const object& m = oh.get();
  if (m.type != type::MAP) return Malformed("not a map");
  const object* rid = Field(m, "id");
  if (rid && !(rid->type == type::POSITIVE_INTEGER && rid->via.u64 == expected_id)) {
    return Malformed("the reply's id does not match the request's");
  }
  const object* ok = Field(m, "ok");
  if (!ok || ok->type != type::BOOLEAN) return Malformed("no ok field");
  if (ok->via.boolean) return Status::OK();
  const object* err = Field(m, "error");
  std::string code, message;
  if (!err || !GetString(*err, "code", &code).ok() || !GetString(*err, "message", &message).ok()) {
    return Malformed("an error reply without error.code and error.message");
  }
  auto sc = Status::FromWireCode(code);
  if (!sc || *sc == StatusCode::kOk) return Status::Internal("unknown error code '" + code + "': " + message);
  return Status(*sc, message);
}

Result<PingReply> DecodePingReply(std::string_view bytes) {
  ROBOCSE_ASSIGN_OR_RETURN(msgpack::object_handle oh, Unpack(bytes));
  PingReply r;
  ROBOCSE_RETURN_IF_ERROR(GetString(oh.get(), "server", &r.server));
  ROBOCSE_RETURN_IF_ERROR(GetOptUint(oh.get(), "version", &r.version));
  return r;
}

Result<ObserveReply> DecodeObserveReply(std::string_view bytes) {
  ROBOCSE_ASSIGN_OR_RETURN(msgpack::object_handle oh, Unpack(bytes));
  ObserveReply r;
  ROBOCSE_RETURN_IF_ERROR(GetUint(oh.get(), "accepted", &r.accepted));
  ROBOCSE_RETURN_IF_ERROR(GetUint(oh.get(), "seq", &r.seq));
  if (const object* d = Field(oh.get(), "duplicate"); d && d->type == type::BOOLEAN) r.duplicate = d->via.boolean;
  return r;
}

Result<QueryReply> DecodeQueryReply(std::string_view bytes, Slot missing) {
  ROBOCSE_ASSIGN_OR_RETURN(msgpack::object_handle oh, Unpack(bytes));
  const object& m = oh.get();
  QueryReply r;
  r.missing = missing;
  ROBOCSE_RETURN_IF_ERROR(GetUint(m, "version", &r.version));
  const object* results = Field(m, "results");
  if (!results || results->type != type::ARRAY) return Malformed("results is not an array");
  for (uint32_t i = 0; i < results->via.array.size; ++i) {
    const object& x = results->via.array.ptr[i];
    Completion c;
    double score = 0, confidence = 0;
    ROBOCSE_RETURN_IF_ERROR(GetString(x, "name", &c.name));
    const object* s = Field(x, "score");
    const object* p = Field(x, "confidence");
    if (!s || !AsDouble(*s, &score) || !p || !AsDouble(*p, &confidence)) return Malformed("a result's score");
    c.score = static_cast<float>(score);
    c.confidence = static_cast<float>(confidence);
    // Daemons before calibrated probabilities did not send one.
    if (const object* q = Field(x, "probability")) {
      double probability = 0;
      if (!AsDouble(*q, &probability)) return Malformed("a result's probability");
      c.probability = static_cast<float>(probability);
    }
    r.results.push_back(std::move(c));
  }
  return r;
}

Result<ScoreReply> DecodeScoreReply(std::string_view bytes) {
  ROBOCSE_ASSIGN_OR_RETURN(msgpack::object_handle oh, Unpack(bytes));
  const object& m = oh.get();
  ScoreReply r;
  ROBOCSE_RETURN_IF_ERROR(GetUint(m, "version", &r.version));
  for (auto [key, out] : {std::pair{"scores", &r.scores}, std::pair{"head_scores", &r.head_scores},
                          std::pair{"confidences", &r.confidences},
                          std::pair{"probabilities", &r.probabilities}}) {
    const object* a = Field(m, key);
    if (!a) continue;
    if (a->type != type::ARRAY) return Malformed(std::string(key) + " is not an array");
    for (uint32_t i = 0; i < a->via.array.size; ++i) {
      double d;
      if (!AsDouble(a->via.array.ptr[i], &d)) return Malformed(std::string(key) + " holds a non-number");
      out->push_back(static_cast<float>(d));
    }
  }
  return r;
}

Result<SnapshotsReply> DecodeSnapshotsReply(std::string_view bytes) {
  ROBOCSE_ASSIGN_OR_RETURN(msgpack::object_handle oh, Unpack(bytes));
  const object& m = oh.get();
  SnapshotsReply r;
  ROBOCSE_RETURN_IF_ERROR(GetOptUint(m, "latest", &r.latest));
  const object* list = Field(m, "snapshots");
  if (!list || list->type != type::ARRAY) return Malformed("snapshots is not an array");
  for (uint32_t i = 0; i < list->via.array.size; ++i) {
    const object& x = list->via.array.ptr[i];
    SnapshotInfo s;
    uint64_t dim = 0;
    ROBOCSE_RETURN_IF_ERROR(GetUint(x, "version", &s.version));
    ROBOCSE_RETURN_IF_ERROR(GetUint(x, "trained_through_seq", &s.trained_through_seq));
    ROBOCSE_RETURN_IF_ERROR(GetUint(x, "entities", &s.entities));
    ROBOCSE_RETURN_IF_ERROR(GetUint(x, "relations", &s.relations));
    ROBOCSE_RETURN_IF_ERROR(GetUint(x, "dim", &dim));
    s.dim = static_cast<uint32_t>(dim);
    ROBOCSE_RETURN_IF_ERROR(GetUint(x, "steps", &s.steps));
    double d;
    // (Out of the range of int64, or NaN, the conversion would be undefined.)
    if (const object* c = Field(x, "created_unix_ms"); c && AsDouble(*c, &d) && std::fabs(d) < 9.2e18) {
      s.created_unix_ms = static_cast<int64_t>(d);
    }
    if (const object* l = Field(x, "loss"); l && AsDouble(*l, &d)) s.loss = d;
    if (const object* p = Field(x, "passes"); p && AsDouble(*p, &d)) s.passes = d;
    if (const object* b = Field(x, "reciprocal"); b && b->type == type::BOOLEAN) s.reciprocal = b->via.boolean;
    if (const object* q = Field(x, "calibration_queries"); q && AsDouble(*q, &d) && d >= 0 && d < 1.8e19) {
      s.calibration_queries = static_cast<uint64_t>(d);
    }
    r.snapshots.push_back(s);
  }
  return r;
}

Result<ExportReply> DecodeExportReply(std::string_view bytes) {
  ROBOCSE_ASSIGN_OR_RETURN(msgpack::object_handle oh, Unpack(bytes));
  ExportReply r;
  ROBOCSE_RETURN_IF_ERROR(GetUint(oh.get(), "version", &r.version));
  const object* data = Field(oh.get(), "data");
  if (!data || data->type != type::BIN) return Malformed("data is not binary");
  r.data.assign(data->via.bin.ptr, data->via.bin.size);
  return r;
}

Result<RestoreReply> DecodeRestoreReply(std::string_view bytes) {
  ROBOCSE_ASSIGN_OR_RETURN(msgpack::object_handle oh, Unpack(bytes));
  RestoreReply r;
  ROBOCSE_RETURN_IF_ERROR(GetUint(oh.get(), "version", &r.version));
  return r;
}

Result<StatsReply> DecodeStatsReply(std::string_view bytes) {
  ROBOCSE_ASSIGN_OR_RETURN(msgpack::object_handle oh, Unpack(bytes));
  const object& m = oh.get();
  StatsReply r;
  uint64_t workers = 0;
  for (auto [key, out] : {std::pair{"entities", &r.entities}, std::pair{"relations", &r.relations},
                          std::pair{"observations", &r.observations}, std::pair{"unique_triples", &r.unique_triples},
                          std::pair{"snapshots_retained", &r.snapshots_retained}, std::pair{"in_flight", &r.in_flight},
                          std::pair{"workers", &workers}, std::pair{"training_steps", &r.training_steps},
                          std::pair{"rss_bytes", &r.rss_bytes}, std::pair{"model_bytes", &r.model_bytes},
                          std::pair{"undecodable_requests", &r.undecodable_requests}}) {
    ROBOCSE_RETURN_IF_ERROR(GetCount(m, key, out));
  }
  r.workers = static_cast<uint32_t>(workers);
  // Added after the first daemons: absent from theirs.
  for (auto [key, out] : {std::pair{"store_bytes", &r.store_bytes}, std::pair{"log_records", &r.log_records}}) {
    if (Field(m, key) != nullptr) ROBOCSE_RETURN_IF_ERROR(GetCount(m, key, out));
  }
  ROBOCSE_RETURN_IF_ERROR(GetOptUint(m, "version", &r.version));
  ROBOCSE_RETURN_IF_ERROR(GetDouble(m, "uptime_s", &r.uptime_s));
  ROBOCSE_RETURN_IF_ERROR(GetDouble(m, "ingest_per_s", &r.ingest_per_s));
  double d = 0;
  if (const object* l = Field(m, "training_loss"); l && AsDouble(*l, &d)) r.training_loss = d;
  if (const object* t = Field(m, "training"); t && t->type == type::MAP) {
    TrainingStats ts;
    ROBOCSE_RETURN_IF_ERROR(GetBool(*t, "running", &ts.running));
    ROBOCSE_RETURN_IF_ERROR(GetBool(*t, "caught_up", &ts.caught_up));
    for (auto [key, out] : {std::pair{"steps", &ts.steps}, std::pair{"sgd_updates", &ts.sgd_updates},
                            std::pair{"trained_through_seq", &ts.trained_through_seq},
                            std::pair{"served_through_seq", &ts.served_through_seq},
                            std::pair{"lag_observations", &ts.lag_observations},
                            std::pair{"publishes", &ts.publishes}, std::pair{"backoffs", &ts.backoffs},
                            std::pair{"errors", &ts.errors}}) {
      ROBOCSE_RETURN_IF_ERROR(GetCount(*t, key, out));
    }
    for (auto [key, out] : {std::pair{"steps_per_s", &ts.steps_per_s}, std::pair{"updates_per_s", &ts.updates_per_s},
                            std::pair{"loss", &ts.loss}, std::pair{"fresh_fraction", &ts.fresh_fraction},
                            std::pair{"lag_s", &ts.lag_s}, std::pair{"ack_to_served_p50_s", &ts.ack_to_served_p50_s},
                            std::pair{"ack_to_served_p99_s", &ts.ack_to_served_p99_s}}) {
      ROBOCSE_RETURN_IF_ERROR(GetDouble(*t, key, out));
    }
    // Newer than the other fields: absent from older daemons' replies.
    if (Field(*t, "catch_up_steps") != nullptr) {
      ROBOCSE_RETURN_IF_ERROR(GetCount(*t, "catch_up_steps", &ts.catch_up_steps));
    }
    ROBOCSE_RETURN_IF_ERROR(GetString(*t, "last_error", &ts.last_error));
    r.training = std::move(ts);
  }
  if (const object* f = Field(m, "fleet"); f && f->type == type::MAP) {
    FleetStatsReply fs;
    ROBOCSE_RETURN_IF_ERROR(GetString(*f, "node", &fs.node));
    ROBOCSE_RETURN_IF_ERROR(GetBool(*f, "trainer", &fs.trainer));
    ROBOCSE_RETURN_IF_ERROR(GetString(*f, "lease_holder", &fs.lease_holder));
    ROBOCSE_RETURN_IF_ERROR(GetBool(*f, "connected", &fs.connected));
    for (auto [key, out] : {std::pair{"applied_stream_seq", &fs.applied_stream_seq},
                            std::pair{"stream_last_seq", &fs.stream_last_seq},
                            std::pair{"announced_version", &fs.announced_version},
                            std::pair{"installed", &fs.installed}, std::pair{"takeovers", &fs.takeovers},
                            std::pair{"skipped_messages", &fs.skipped_messages},
                            std::pair{"publish_errors", &fs.publish_errors}}) {
      ROBOCSE_RETURN_IF_ERROR(GetCount(*f, key, out));
    }
    ROBOCSE_RETURN_IF_ERROR(GetString(*f, "last_error", &fs.last_error));
    r.fleet = std::move(fs);
  }
  const object* ops = Field(m, "ops");
  if (!ops || ops->type != type::MAP) return Malformed("ops is not a map");
  for (uint32_t i = 0; i < ops->via.map.size; ++i) {
    const auto& kv = ops->via.map.ptr[i];
    if (kv.key.type != type::STR) return Malformed("an ops key is not a string");
    const std::optional<Op> op = OpFromName(std::string_view(kv.key.via.str.ptr, kv.key.via.str.size));
    if (!op) continue;
    OpStats o;
    o.op = *op;
    ROBOCSE_RETURN_IF_ERROR(GetCount(kv.val, "requests", &o.requests));
    ROBOCSE_RETURN_IF_ERROR(GetCount(kv.val, "errors", &o.errors));
    ROBOCSE_RETURN_IF_ERROR(GetDouble(kv.val, "p50_ms", &o.p50_ms));
    ROBOCSE_RETURN_IF_ERROR(GetDouble(kv.val, "p90_ms", &o.p90_ms));
    ROBOCSE_RETURN_IF_ERROR(GetDouble(kv.val, "p99_ms", &o.p99_ms));
    r.ops.push_back(o);
  }
  return r;
}

}  // namespace robocse::protocol
