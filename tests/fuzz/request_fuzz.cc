// Fuzz target: one request frame as robocsed receives it.
//
// Each input is the bytes of one ZeroMQ frame. It goes through
//   - protocol::DecodeRequest, the decoder and validator of protocol v1,
//     under the default DecodeLimits and under tight ones, and
//   - HandleRequest, what every server worker runs on a frame (decode, the
//     admin check, dispatch to a Handler, encode the reply or the error),
//     here with a Handler that answers from the request alone.
// Beyond the sanitizers it checks what protocol.h promises:
//   - a refused request gets InvalidArgument, TooLarge or UnknownOp with a
//     message that is valid UTF-8 (it goes back as a msgpack str);
//   - Request::id is empty or exactly one msgpack nil/bool/number/str;
//   - an accepted request satisfies every documented range, and
//     EncodeRequest of it decodes back to the same request;
//   - tighter limits accept only what the default limits accept, the same;
//   - every reply is one msgpack map {ok, id?, ...} echoing the id, whose
//     other strings are all valid UTF-8, and ok is false exactly when the
//     request failed; restore from a non-admin caller is unauthorized.
#include <cmath>
#include <cstddef>
#include <cstdint>
#include <optional>
#include <string>
#include <string_view>
#include <variant>

#include <msgpack.hpp>
#include <spdlog/spdlog.h>

#include "fuzz_check.h"
#include "robocse/protocol.h"
#include "robocse/server.h"

namespace robocse {
namespace {

using namespace protocol;
using fuzz::IsUtf8;

// Answers every op from the request itself, so that the reply encoders run
// on whatever the decoder let through. Score fails for a pinned version, to
// send a handler's error through the same path.
class EchoHandler : public Handler {
 public:
  Result<PingReply> Ping(const PingRequest&) override { return PingReply{kServerName, std::nullopt}; }
  Result<ObserveReply> Observe(const ObserveRequest& r) override {
    return ObserveReply{r.triples.size(), 1000 + r.triples.size(), r.batch_id.has_value()};
  }
  Result<QueryReply> Query(const QueryRequest& r) override {
    QueryReply reply;
    reply.version = r.version.value_or(1);
    reply.missing = r.missing;
    for (const auto* name : {&r.h, &r.r, &r.t}) {
      if (*name && reply.results.size() < r.k) reply.results.push_back({**name, 1.5f, Confidence(1.5f), 0.5f});
    }
    return reply;
  }
  Result<ScoreReply> Score(const ScoreRequest& r) override {
    if (r.version) return Status::UnknownVersion("snapshot version " + std::to_string(*r.version) + " is not retained");
    ScoreReply reply;
    for (size_t i = 0; i < r.triples.size(); ++i) {
      reply.scores.push_back(static_cast<float>(i) - 2.0f);
      reply.confidences.push_back(Confidence(reply.scores.back()));
    }
    return reply;
  }
  Result<SnapshotsReply> Snapshots(const SnapshotsRequest&) override {
    SnapshotsReply reply;
    reply.latest = 3;
    reply.snapshots.push_back({3, 1765600000123, 77, 4, 2, 6, 1234, 0.25, 3.5, true, 64});
    return reply;
  }
  Result<ExportReply> Export(const ExportRequest& r) override {
    return ExportReply{r.version.value_or(3), std::string("RBCSESNP\x01\0\0\0", 12)};
  }
  Result<RestoreReply> Restore(const RestoreRequest& r) override { return RestoreReply{r.data.size()}; }
  Result<StatsReply> Stats(const StatsRequest&) override {
    StatsReply reply;
    reply.entities = 4;
    reply.training = TrainingStats{};
    reply.training->last_error = "none";
    reply.ops.push_back({Op::kQuery, 10, 1, 0.1, 0.2, 0.3});
    return reply;
  }
};

const DecodeLimits kDefaultLimits{};
const DecodeLimits kTightLimits{/*max_message_bytes=*/512, /*max_batch_triples=*/2, /*max_k=*/3,
                                /*max_string_bytes=*/16};

bool AllStringsUtf8(const msgpack::object& o) {
  switch (o.type) {
    case msgpack::type::STR: return IsUtf8({o.via.str.ptr, o.via.str.size});
    case msgpack::type::ARRAY:
      for (uint32_t i = 0; i < o.via.array.size; ++i) {
        if (!AllStringsUtf8(o.via.array.ptr[i])) return false;
      }
      return true;
    case msgpack::type::MAP:
      for (uint32_t i = 0; i < o.via.map.size; ++i) {
        if (!AllStringsUtf8(o.via.map.ptr[i].key) || !AllStringsUtf8(o.via.map.ptr[i].val)) return false;
      }
      return true;
    default: return true;
  }
}

const msgpack::object* Field(const msgpack::object& m, std::string_view key) {
  for (uint32_t i = 0; i < m.via.map.size; ++i) {
    const auto& kv = m.via.map.ptr[i];
    if (kv.key.type == msgpack::type::STR && std::string_view(kv.key.via.str.ptr, kv.key.via.str.size) == key) {
      return &kv.val;
    }
  }
  return nullptr;
}

// `id` is empty or the encoding of exactly one id value.
void CheckId(const std::string& id) {
  if (id.empty()) return;
  size_t off = 0;
  msgpack::object_handle oh = msgpack::unpack(id.data(), id.size(), off);
  FUZZ_CHECK(off == id.size());
  const auto t = oh.get().type;
  FUZZ_CHECK(t == msgpack::type::NIL || t == msgpack::type::BOOLEAN || t == msgpack::type::POSITIVE_INTEGER ||
             t == msgpack::type::NEGATIVE_INTEGER || t == msgpack::type::FLOAT32 ||
             t == msgpack::type::FLOAT64 || t == msgpack::type::STR);
  if (t == msgpack::type::STR) FUZZ_CHECK(oh.get().via.str.size <= kMaxIdBytes);
}

// A reply as a client reads it: one map, ok, the id echoed, text valid.
void CheckReply(const std::string& reply, const std::string& id, bool failed) {
  size_t off = 0;
  msgpack::object_handle oh = msgpack::unpack(reply.data(), reply.size(), off);
  FUZZ_CHECK(off == reply.size());
  const msgpack::object& m = oh.get();
  FUZZ_CHECK(m.type == msgpack::type::MAP);
  // Every text the server writes is valid UTF-8; the id is the client's own
  // value, echoed byte for byte whatever it holds.
  for (uint32_t i = 0; i < m.via.map.size; ++i) {
    const auto& kv = m.via.map.ptr[i];
    FUZZ_CHECK(AllStringsUtf8(kv.key));
    const bool is_id = kv.key.type == msgpack::type::STR && std::string_view(kv.key.via.str.ptr, kv.key.via.str.size) == "id";
    if (!is_id) FUZZ_CHECK(AllStringsUtf8(kv.val));
  }
  const msgpack::object* ok = Field(m, "ok");
  FUZZ_CHECK(ok && ok->type == msgpack::type::BOOLEAN && ok->via.boolean == !failed);
  const msgpack::object* rid = Field(m, "id");
  FUZZ_CHECK((rid != nullptr) == !id.empty());
  if (rid) {
    msgpack::sbuffer buf;
    msgpack::pack(buf, *rid);
    FUZZ_CHECK(std::string_view(buf.data(), buf.size()) == id);
  }
  if (failed) {
    const msgpack::object* err = Field(m, "error");
    FUZZ_CHECK(err && err->type == msgpack::type::MAP);
    const msgpack::object* code = Field(*err, "code");
    const msgpack::object* message = Field(*err, "message");
    FUZZ_CHECK(code && code->type == msgpack::type::STR && message && message->type == msgpack::type::STR);
    FUZZ_CHECK(Status::FromWireCode({code->via.str.ptr, code->via.str.size}).has_value());
  }
}

void CheckTriples(const std::vector<NamedTriple>& triples, const DecodeLimits& limits) {
  FUZZ_CHECK(!triples.empty() && triples.size() <= limits.max_batch_triples);
  for (const auto& t : triples) {
    FUZZ_CHECK(ValidateName(t.h).ok() && ValidateName(t.r).ok() && ValidateName(t.t).ok());
  }
}

// The ranges protocol.h documents for an accepted request.
void CheckAccepted(const Request& req, const DecodeLimits& limits) {
  if (const auto* o = std::get_if<ObserveRequest>(&req.body)) {
    CheckTriples(o->triples, limits);
    FUZZ_CHECK(o->env.empty() || ValidateName(o->env).ok());
    FUZZ_CHECK(o->source.empty() || ValidateName(o->source).ok());
    FUZZ_CHECK(o->env.size() <= kMaxIdBytes && o->source.size() <= kMaxIdBytes);
    if (o->batch_id) FUZZ_CHECK(!o->batch_id->empty() && o->batch_id->size() <= kMaxIdBytes);
    if (o->time) FUZZ_CHECK(std::isfinite(*o->time) && std::fabs(*o->time) <= 1e12);
  } else if (const auto* q = std::get_if<QueryRequest>(&req.body)) {
    const std::optional<std::string>* slots[3] = {&q->h, &q->r, &q->t};
    int missing = 0;
    for (int i = 0; i < 3; ++i) {
      if (!*slots[i]) {
        ++missing;
        FUZZ_CHECK(q->missing == static_cast<Slot>(i));
      } else {
        FUZZ_CHECK(ValidateName(**slots[i]).ok());
      }
    }
    FUZZ_CHECK(missing == 1);
    FUZZ_CHECK(q->k >= 1 && q->k <= limits.max_k);
  } else if (const auto* s = std::get_if<ScoreRequest>(&req.body)) {
    CheckTriples(s->triples, limits);
  } else if (const auto* r = std::get_if<RestoreRequest>(&req.body)) {
    FUZZ_CHECK(!r->data.empty());
  }
}

// Decodes under `limits` and checks everything that holds for any outcome.
Status DecodeAndCheck(const char* data, size_t size, const DecodeLimits& limits, Request* req) {
  Status s = DecodeRequest(data, size, limits, req);
  CheckId(req->id);
  if (s.ok()) {
    CheckAccepted(*req, limits);
  } else {
    FUZZ_CHECK(s.code() == StatusCode::kInvalidArgument || s.code() == StatusCode::kTooLarge ||
               s.code() == StatusCode::kUnknownOp);
    FUZZ_CHECK(!s.message().empty());
    FUZZ_CHECK(IsUtf8(s.message()));
    CheckReply(EncodeError(req->id, s), req->id, /*failed=*/true);
  }
  return s;
}

}  // namespace
}  // namespace robocse

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  using namespace robocse;
  using namespace robocse::protocol;
  static const bool quiet = [] {
    spdlog::set_level(spdlog::level::off);
    return true;
  }();
  (void)quiet;
  const char* bytes = reinterpret_cast<const char*>(data);

  Request req;
  const Status s = DecodeAndCheck(bytes, size, kDefaultLimits, &req);
  if (s.ok()) {
    // What a client encodes from the decoded request decodes to it again.
    const std::string again = EncodeRequest(req);
    Request req2;
    FUZZ_CHECK(DecodeRequest(again.data(), again.size(), kDefaultLimits, &req2).ok());
    FUZZ_CHECK(req2 == req);
  }

  // Tighter limits refuse more and accept nothing new.
  Request tight;
  const Status ts = DecodeAndCheck(bytes, size, kTightLimits, &tight);
  if (ts.ok()) FUZZ_CHECK(s.ok() && tight == req);
  // Refused at the same step or later, so an id read under them is the same.
  if (!tight.id.empty()) FUZZ_CHECK(tight.id == req.id);

  // The server's path for one frame.
  EchoHandler handler;
  std::optional<Op> op;
  bool failed = false;
  const std::string reply = HandleRequest(handler, bytes, size, kDefaultLimits, &op, &failed, Caller{"", true});
  FUZZ_CHECK(failed == (!s.ok() || (s.ok() && req.op() == Op::kScore && std::get<ScoreRequest>(req.body).version)));
  // The op is reported once it is read, also when a later field is
  // refused (stats count the request under it); a request that names no
  // known op never decodes.
  Request named_req;
  std::optional<Op> named;
  (void)DecodeRequest(bytes, size, kDefaultLimits, &named_req, &named);
  FUZZ_CHECK(op == named);
  if (s.ok()) FUZZ_CHECK(op.has_value() && *op == req.op());
  if (!named) FUZZ_CHECK(!s.ok());
  CheckReply(reply, req.id, failed);

  if (s.ok() && IsAdminOp(req.op())) {
    std::optional<Op> op2;
    bool failed2 = false;
    const std::string refused =
        HandleRequest(handler, bytes, size, kDefaultLimits, &op2, &failed2, Caller{std::string(40, 'k'), false});
    FUZZ_CHECK(failed2);
    CheckReply(refused, req.id, true);
  }
  return 0;
}
