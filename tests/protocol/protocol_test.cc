#include "robocse/protocol.h"

#include <msgpack.hpp>

#include <catch2/catch.hpp>
#include <fstream>
#include <random>

using namespace robocse;
using namespace robocse::protocol;

namespace {

// Builds a msgpack message with a packer, the way any client would.
struct Msg {
  msgpack::sbuffer buf;
  msgpack::packer<msgpack::sbuffer> pk{buf};
  Msg& Map(uint32_t n) { pk.pack_map(n); return *this; }
  Msg& Array(uint32_t n) { pk.pack_array(n); return *this; }
  Msg& S(std::string_view s) { pk.pack_str(static_cast<uint32_t>(s.size())); pk.pack_str_body(s.data(), static_cast<uint32_t>(s.size())); return *this; }
  Msg& U(uint64_t x) { pk.pack_uint64(x); return *this; }
  Msg& I(int64_t x) { pk.pack_int64(x); return *this; }
  Msg& B(bool b) { if (b) pk.pack_true(); else pk.pack_false(); return *this; }
  Msg& D(double d) { pk.pack_double(d); return *this; }
  Msg& Nil() { pk.pack_nil(); return *this; }
  Msg& Bin(std::string_view s) { pk.pack_bin(static_cast<uint32_t>(s.size())); pk.pack_bin_body(s.data(), static_cast<uint32_t>(s.size())); return *this; }
  Msg& Triple(std::string_view h, std::string_view r, std::string_view t) { return Array(3).S(h).S(r).S(t); }
  std::string str() const { return std::string(buf.data(), buf.size()); }
};

Status Decode(const std::string& bytes, Request* r, const DecodeLimits& limits = {}) {
  return DecodeRequest(bytes.data(), bytes.size(), limits, r);
}

msgpack::object_handle Parse(const std::string& bytes) { return msgpack::unpack(bytes.data(), bytes.size()); }

const msgpack::object* Get(const msgpack::object& map, std::string_view key) {
  REQUIRE(map.type == msgpack::type::MAP);
  for (uint32_t i = 0; i < map.via.map.size; ++i) {
    const auto& kv = map.via.map.ptr[i];
    if (kv.key.type == msgpack::type::STR && std::string_view(kv.key.via.str.ptr, kv.key.via.str.size) == key) {
      return &kv.val;
    }
  }
  return nullptr;
}

std::string StrOf(const msgpack::object* o) {
  REQUIRE(o != nullptr);
  REQUIRE(o->type == msgpack::type::STR);
  return std::string(o->via.str.ptr, o->via.str.size);
}

Request Req(RequestBody body, std::string id = {}) {
  Request r;
  r.id = std::move(id);
  r.body = std::move(body);
  return r;
}

std::vector<Request> OneOfEach() {
  ObserveRequest obs;
  obs.triples = {{"mug", "atLocation", "kitchen"}, {"mug", "hasMaterial", "ceramic"}};
  obs.env = "house-1";
  obs.source = "robot-7";
  obs.time = 1700000000.25;
  obs.batch_id = "b-42";
  QueryRequest q;
  q.h = "mug";
  q.r = "atLocation";
  q.missing = Slot::kTail;
  q.k = 5;
  q.version = 3;
  q.exclude_known = true;
  QueryRequest q2;
  q2.r = "atLocation";
  q2.t = "kitchen";
  q2.missing = Slot::kHead;
  QueryRequest q3;
  q3.h = "mug";
  q3.t = "kitchen";
  q3.missing = Slot::kRelation;
  q3.min_version = 12;
  ScoreRequest sc;
  sc.triples = {{"mug", "atLocation", "kitchen"}};
  sc.version = 2;
  sc.min_version = 1;
  ExportRequest ex;
  ex.version = 9;
  RestoreRequest rs;
  rs.data = std::string("RCSE\0\x01\xff", 7);
  Msg id_int;
  id_int.U(17);
  Msg id_str;
  id_str.S("req-1");
  return {Req(PingRequest{}), Req(obs, id_int.str()), Req(q, id_str.str()), Req(q2), Req(q3), Req(sc),
          Req(SnapshotsRequest{}), Req(ExportRequest{}), Req(ex), Req(rs), Req(StatsRequest{})};
}

}  // namespace

TEST_CASE("every request round-trips through EncodeRequest and DecodeRequest") {
  for (const Request& want : OneOfEach()) {
    INFO(OpName(want.op()));
    std::string bytes = EncodeRequest(want);
    Request got;
    Status s = Decode(bytes, &got);
    REQUIRE(s.ok());
    CHECK(got == want);
  }
}

TEST_CASE("op names map to ops and back") {
  for (int i = 0; i < kOpCount; ++i) {
    auto op = static_cast<Op>(i);
    REQUIRE(OpFromName(OpName(op)).has_value());
    CHECK(*OpFromName(OpName(op)) == op);
  }
  CHECK_FALSE(OpFromName("pong").has_value());
}

TEST_CASE("an integer batch_id is carried as its decimal text") {
  Msg m;
  m.Map(3).S("op").S("observe").S("triples").Array(1).Triple("a", "r", "b").S("batch_id").U(12345);
  Request r;
  REQUIRE(Decode(m.str(), &r).ok());
  CHECK(std::get<ObserveRequest>(r.body).batch_id == "12345");
}

TEST_CASE("a nil optional field counts as absent") {
  Msg m;
  m.Map(4).S("op").S("query").S("h").S("mug").S("r").S("atLocation").S("t").Nil();
  Request r;
  REQUIRE(Decode(m.str(), &r).ok());
  const auto& q = std::get<QueryRequest>(r.body);
  CHECK(q.missing == Slot::kTail);
  CHECK(q.k == 10);
  CHECK_FALSE(q.exclude_known);
}

namespace {

struct Bad {
  const char* what;
  std::string bytes;
  StatusCode code;
  const char* message_part;
};

std::vector<Bad> Battery() {
  std::vector<Bad> v;
  auto add = [&](const char* what, std::string bytes, StatusCode code, const char* part) {
    v.push_back({what, std::move(bytes), code, part});
  };
  add("empty", "", StatusCode::kInvalidArgument, "empty");
  add("not msgpack", std::string("\xc1\xc1\xc1", 3), StatusCode::kInvalidArgument, "not msgpack");
  // Text (or JSON) starts with a msgpack integer: it is not a map, whatever
  // follows, so it is not called trailing bytes.
  add("text", "hello world", StatusCode::kInvalidArgument, "not a map");
  add("json text", R"({"op": "ping"})", StatusCode::kInvalidArgument, "not a map");
  add("a string then more", std::string("\xa2op\x80", 4), StatusCode::kInvalidArgument,
      "starts with a string followed by 1 more bytes");
  {
    Msg m;
    m.Map(2).S("op").S("query").S("h");
    add("truncated", m.str(), StatusCode::kInvalidArgument, "truncated");
  }
  {
    Msg m;
    m.Map(1).S("op").S("ping");
    add("trailing bytes", m.str() + m.str(), StatusCode::kInvalidArgument, "trailing bytes");
  }
  {
    Msg m;
    m.Array(2).S("op").S("ping");
    add("array root", m.str(), StatusCode::kInvalidArgument, "not a map: a request must be a msgpack map");
  }
  {
    Msg m;
    m.Map(1).U(1).S("ping");
    add("integer key", m.str(), StatusCode::kInvalidArgument, "keys must be strings");
  }
  {
    Msg m;
    m.Map(1).S("k").U(3);
    add("missing op", m.str(), StatusCode::kInvalidArgument, "missing field 'op'");
  }
  {
    Msg m;
    m.Map(1).S("op").U(3);
    add("op not a string", m.str(), StatusCode::kInvalidArgument, "op must be a string");
  }
  {
    Msg m;
    m.Map(1).S("op").S("launch");
    add("unknown op", m.str(), StatusCode::kUnknownOp, "unknown op 'launch'");
  }
  {
    Msg m;
    m.Map(2).S("op").S("ping").S("op").S("ping");
    add("duplicate key", m.str(), StatusCode::kInvalidArgument, "appears twice");
  }
  {
    Msg m;
    m.Map(2).S("op").S("ping").S("verbose").B(true);
    add("unknown field", m.str(), StatusCode::kInvalidArgument, "ping: unknown field 'verbose'");
  }
  {
    Msg m;
    m.Map(1).S("op").S("observe");
    add("observe without triples", m.str(), StatusCode::kInvalidArgument, "missing field 'triples'");
  }
  {
    Msg m;
    m.Map(2).S("op").S("observe").S("triples").S("mug atLocation kitchen");
    add("triples a string", m.str(), StatusCode::kInvalidArgument, "observe.triples must be an array");
  }
  {
    Msg m;
    m.Map(2).S("op").S("observe").S("triples").Array(0);
    add("no triples", m.str(), StatusCode::kInvalidArgument, "is empty");
  }
  {
    Msg m;
    m.Map(2).S("op").S("observe").S("triples").Array(1).Array(2).S("a").S("b");
    add("triple of two", m.str(), StatusCode::kInvalidArgument, "observe.triples[0] must be [h, r, t]");
  }
  {
    Msg m;
    m.Map(2).S("op").S("observe").S("triples").Array(1).Array(3).S("a").U(5).S("b");
    add("relation a number", m.str(), StatusCode::kInvalidArgument, "observe.triples[0] relation must be a name");
  }
  {
    Msg m;
    m.Map(2).S("op").S("observe").S("triples").Array(1).Triple("a", "", "b");
    add("empty name", m.str(), StatusCode::kInvalidArgument, "name is empty");
  }
  {
    Msg m;
    m.Map(2).S("op").S("observe").S("triples").Array(1).Triple("a\nb", "r", "b");
    add("control character", m.str(), StatusCode::kInvalidArgument, "observe.triples[0] head");
  }
  {
    Msg m;
    m.Map(2).S("op").S("observe").S("triples").Array(1).Triple(std::string("\xff\xfe", 2), "r", "b");
    add("invalid UTF-8", m.str(), StatusCode::kInvalidArgument, "observe.triples[0] head");
  }
  {
    Msg m;
    m.Map(3).S("op").S("observe").S("triples").Array(1).Triple("a", "r", "b").S("batch_id").D(1.5);
    add("float batch_id", m.str(), StatusCode::kInvalidArgument, "observe.batch_id must be a string or");
  }
  {
    Msg m;
    m.Map(3).S("op").S("observe").S("triples").Array(1).Triple("a", "r", "b").S("time").S("now");
    add("time a string", m.str(), StatusCode::kInvalidArgument, "observe.time must be a number");
  }
  {
    Msg m;
    m.Map(2).S("op").S("query").S("h").S("mug");
    add("two missing slots", m.str(), StatusCode::kInvalidArgument, "2 are (r, t)");
  }
  {
    Msg m;
    m.Map(4).S("op").S("query").S("h").S("mug").S("r").S("atLocation").S("t").S("kitchen");
    add("no missing slot", m.str(), StatusCode::kInvalidArgument, "none is");
  }
  {
    Msg m;
    m.Map(1).S("op").S("query");
    add("three missing slots", m.str(), StatusCode::kInvalidArgument, "3 are (h, r, t)");
  }
  {
    Msg m;
    m.Map(4).S("op").S("query").S("h").S("mug").S("r").S("atLocation").S("k").U(0);
    add("k of 0", m.str(), StatusCode::kInvalidArgument, "query.k must be at least 1, got 0");
  }
  {
    Msg m;
    m.Map(4).S("op").S("query").S("h").S("mug").S("r").S("atLocation").S("k").U(1000000000);
    add("k of 10^9", m.str(), StatusCode::kTooLarge, "query.k is 1000000000, over the limit of 1000");
  }
  {
    Msg m;
    m.Map(4).S("op").S("query").S("h").S("mug").S("r").S("atLocation").S("k").I(-3);
    add("negative k", m.str(), StatusCode::kInvalidArgument, "query.k must not be negative");
  }
  {
    Msg m;
    m.Map(4).S("op").S("query").S("h").S("mug").S("r").S("atLocation").S("k").S("ten");
    add("k a string", m.str(), StatusCode::kInvalidArgument, "query.k must be a non-negative integer, not a string");
  }
  {
    Msg m;
    m.Map(4).S("op").S("query").S("h").S("mug").S("r").S("atLocation").S("exclude_known").U(1);
    add("exclude_known a number", m.str(), StatusCode::kInvalidArgument, "query.exclude_known must be a boolean");
  }
  {
    Msg m;
    m.Map(4).S("op").S("query").S("h").U(7).S("r").S("atLocation").S("k").U(3);
    add("head a number", m.str(), StatusCode::kInvalidArgument, "query.h (head) must be a name");
  }
  {
    Msg m;
    m.Map(2).S("op").S("export").S("version").S("latest");
    add("version a string", m.str(), StatusCode::kInvalidArgument, "export.version must be a non-negative integer");
  }
  {
    Msg m;
    m.Map(1).S("op").S("restore");
    add("restore without data", m.str(), StatusCode::kInvalidArgument, "missing field 'data'");
  }
  {
    Msg m;
    m.Map(2).S("op").S("restore").S("data").S("RCSE....");
    add("restore data a string", m.str(), StatusCode::kInvalidArgument, "restore.data must be binary");
  }
  {
    Msg m;
    m.Map(2).S("op").S("ping").S("id").Array(0);
    add("id an array", m.str(), StatusCode::kInvalidArgument, "id must be a string, number");
  }
  {
    Msg m;
    m.Map(2).S("op").S("ping").S("x").Array(1).Array(1).Array(1).Array(1).Array(0);
    add("deep nesting", m.str(), StatusCode::kInvalidArgument, "nested deeper than 3");
  }
  {
    std::string nest(200, '\x91');  // 200 nested one-element arrays
    add("very deep nesting", nest + "\xc0", StatusCode::kInvalidArgument, "nested deeper");
  }
  {
    // An array header claiming 2^32-1 elements in a 5-byte message: refused
    // before anything is allocated for it.
    add("lying array header", std::string("\xdd\xff\xff\xff\xff", 5), StatusCode::kInvalidArgument,
        "claims more elements");
  }
  {
    add("lying map header", std::string("\xdf\xff\xff\xff\xff", 5), StatusCode::kInvalidArgument,
        "claims more fields");
  }
  {
    add("lying string header", std::string("\xdb\x7f\xff\xff\xff", 5), StatusCode::kInvalidArgument,
        "truncated");
  }
  {
    add("extension value", std::string("\x81\xa2op\xd4\x01\x00", 7), StatusCode::kInvalidArgument,
        "extension types");
  }
  {
    Msg m;
    m.Map(2).S("op").S("ping").S("pad").S(std::string(5000, 'x'));
    add("long string", m.str(), StatusCode::kInvalidArgument, "string is longer than 4096");
  }
  {
    Msg m;
    m.Map(2).S("op").S("score").S("triples").Array(10001);
    for (int i = 0; i < 10001; ++i) m.Triple("a", "r", "b");
    add("too many triples", m.str(), StatusCode::kTooLarge, "more than 10000 elements");
  }
  return v;
}

}  // namespace

TEST_CASE("every bad request gets a clear error, and the decoder never throws") {
  for (const Bad& b : Battery()) {
    INFO(b.what);
    Request r;
    Status s;
    REQUIRE_NOTHROW(s = Decode(b.bytes, &r));
    CHECK(s.code() == b.code);
    CHECK_THAT(s.message(), Catch::Matchers::Contains(b.message_part));
  }
}

TEST_CASE("the op a request names is reported even when a later field is refused") {
  auto op_of = [](const std::string& bytes) {
    Request r;
    std::optional<Op> op = Op::kStats;  // overwritten either way
    (void)DecodeRequest(bytes.data(), bytes.size(), DecodeLimits{}, &r, &op);
    return op;
  };
  Msg observe;
  observe.Map(2).S("op").S("observe").S("triples").Array(1).Array(3).S("").S("r").S("t");
  CHECK(op_of(observe.str()) == Op::kObserve);
  Msg query;
  query.Map(4).S("op").S("query").S("h").S("mug").S("r").S("atLocation").S("k").U(0);
  CHECK(op_of(query.str()) == Op::kQuery);
  Msg restore;
  restore.Map(1).S("op").S("restore");
  CHECK(op_of(restore.str()) == Op::kRestore);
  Msg ping;
  ping.Map(1).S("op").S("ping");
  CHECK(op_of(ping.str()) == Op::kPing);
  Msg unknown;
  unknown.Map(1).S("op").S("launch");
  CHECK(op_of(unknown.str()) == std::nullopt);
  CHECK(op_of("hello") == std::nullopt);
  CHECK(op_of("") == std::nullopt);
}

TEST_CASE("a request over max_message_bytes is too_large") {
  DecodeLimits limits;
  limits.max_message_bytes = 100;
  Msg m;
  m.Map(2).S("op").S("restore").S("data").Bin(std::string(200, 'x'));
  Request r;
  Status s = Decode(m.str(), &r, limits);
  CHECK(s.code() == StatusCode::kTooLarge);
}

TEST_CASE("the id is kept for the error reply when the request fails after it") {
  Msg m;
  m.Map(2).S("id").S("abc").S("op").S("launch");
  Request r;
  Status s = Decode(m.str(), &r);
  REQUIRE(s.code() == StatusCode::kUnknownOp);
  REQUIRE_FALSE(r.id.empty());
  std::string reply = EncodeError(r.id, s);
  auto oh = Parse(reply);
  const auto& o = oh.get();
  CHECK(Get(o, "ok")->via.boolean == false);
  CHECK(StrOf(Get(o, "id")) == "abc");
  const auto* err = Get(o, "error");
  REQUIRE(err);
  CHECK(StrOf(Get(*err, "code")) == "unknown_op");
  CHECK_THAT(StrOf(Get(*err, "message")), Catch::Matchers::Contains("launch"));
}

TEST_CASE("truncations and bit flips of valid requests never throw and never crash") {
  std::mt19937 rng(7);
  for (const Request& want : OneOfEach()) {
    std::string bytes = EncodeRequest(want);
    for (size_t n = 0; n < bytes.size(); ++n) {
      Request r;
      Status s = Decode(bytes.substr(0, n), &r);
      CHECK_FALSE(s.ok());
    }
    for (int i = 0; i < 300; ++i) {
      std::string flipped = bytes;
      size_t pos = rng() % flipped.size();
      flipped[pos] = static_cast<char>(flipped[pos] ^ (1 << (rng() % 8)));
      Request r;
      REQUIRE_NOTHROW((void)Decode(flipped, &r));
    }
  }
  for (int i = 0; i < 2000; ++i) {
    std::string noise(rng() % 64, '\0');
    for (char& c : noise) c = static_cast<char>(rng());
    Request r;
    REQUIRE_NOTHROW((void)Decode(noise, &r));
  }
}

TEST_CASE("replies encode every documented field") {
  Msg idm;
  idm.U(5);
  std::string id = idm.str();
  {
    auto oh = Parse(EncodePingReply(id, {"robocsed 0.1.0", std::nullopt}));
    const auto& o = oh.get();
    CHECK(Get(o, "ok")->via.boolean);
    CHECK(Get(o, "id")->via.u64 == 5);
    CHECK(Get(o, "protocol")->via.u64 == 1);
    CHECK(StrOf(Get(o, "server")) == "robocsed 0.1.0");
    CHECK(Get(o, "version")->type == msgpack::type::NIL);
  }
  {
    QueryReply q;
    q.version = 4;
    q.missing = Slot::kHead;
    q.results = {{"mug", 2.5f, 0.9241418f, 0.875f}, {"cup", -1.0f, 0.2689414f, 0.0625f}};
    auto oh = Parse(EncodeQueryReply({}, q));
    const auto& o = oh.get();
    CHECK(Get(o, "id") == nullptr);
    CHECK(Get(o, "version")->via.u64 == 4);
    CHECK(StrOf(Get(o, "missing")) == "h");
    const auto* res = Get(o, "results");
    REQUIRE(res->via.array.size == 2);
    CHECK(StrOf(Get(res->via.array.ptr[0], "name")) == "mug");
    CHECK(Get(res->via.array.ptr[0], "score")->via.f64 == Approx(2.5));
    CHECK(Get(res->via.array.ptr[1], "confidence")->via.f64 == Approx(1.0 / (1.0 + std::exp(1.0))));
  }
  {
    ExportReply e;
    e.version = 2;
    e.data = std::string("\0\1\2", 3);
    auto oh = Parse(EncodeExportReply(id, e));
    const auto* d = Get(oh.get(), "data");
    REQUIRE(d->type == msgpack::type::BIN);
    CHECK(std::string(d->via.bin.ptr, d->via.bin.size) == e.data);
  }
  {
    StatsReply s;
    s.ops.push_back({Op::kQuery, 10, 1, 0.1, 0.2, 0.3});
    auto oh = Parse(EncodeStatsReply({}, s));
    const auto* ops = Get(oh.get(), "ops");
    REQUIRE(ops);
    CHECK(Get(*Get(*ops, "query"), "requests")->via.u64 == 10);
  }
}

TEST_CASE("every reply round-trips through its encoder and the client's decoder") {
  Msg idm;
  idm.U(42);
  const std::string id = idm.str();
  {
    const std::string bytes = EncodePingReply(id, {"robocsed 0.1.0", 7});
    REQUIRE(CheckReply(bytes, 42).ok());
    CHECK(CheckReply(bytes, 43).code() == StatusCode::kInternal);  // not this request's reply
    auto r = DecodePingReply(bytes);
    REQUIRE(r.ok());
    CHECK(r->server == "robocsed 0.1.0");
    CHECK(r->version == std::optional<uint64_t>(7));
  }
  {
    ObserveReply o{3, 99, true};
    auto r = DecodeObserveReply(EncodeObserveReply(id, o));
    REQUIRE(r.ok());
    CHECK(r->accepted == 3);
    CHECK(r->seq == 99);
    CHECK(r->duplicate);
  }
  {
    QueryReply q;
    q.version = 4;
    q.missing = Slot::kTail;
    q.results = {{"mug", 2.5f, 0.9241418f, 0.875f}, {"cup", -1.0f, 0.2689414f, 0.0625f}};
    auto r = DecodeQueryReply(EncodeQueryReply({}, q), Slot::kTail);
    REQUIRE(r.ok());
    CHECK(r->version == 4);
    REQUIRE(r->results.size() == 2);
    for (size_t i = 0; i < 2; ++i) {
      CHECK(r->results[i].name == q.results[i].name);
      CHECK(r->results[i].score == q.results[i].score);
      CHECK(r->results[i].confidence == q.results[i].confidence);
      CHECK(r->results[i].probability == q.results[i].probability);
    }
  }
  {
    ScoreReply sc{6, {1.0f, -3.5f}, {0.5f, -2.0f}, {0.73f, 0.03f}, {0.6f, 0.01f}};
    auto r = DecodeScoreReply(EncodeScoreReply(id, sc));
    REQUIRE(r.ok());
    CHECK(r->version == 6);
    CHECK(r->scores == sc.scores);
    CHECK(r->head_scores == sc.head_scores);
    CHECK(r->confidences == sc.confidences);
    CHECK(r->probabilities == sc.probabilities);
  }
  {
    SnapshotsReply sn;
    sn.latest = 8;
    SnapshotInfo info;
    info.version = 8;
    info.created_unix_ms = 1765600000123;
    info.trained_through_seq = 77;
    info.entities = 10;
    info.relations = 3;
    info.dim = 16;
    info.steps = 1234;
    info.loss = 0.5;
    info.passes = 2.25;
    info.reciprocal = true;
    info.calibration_queries = 40;
    sn.snapshots = {info};
    auto r = DecodeSnapshotsReply(EncodeSnapshotsReply(id, sn));
    REQUIRE(r.ok());
    CHECK(r->latest == std::optional<uint64_t>(8));
    REQUIRE(r->snapshots.size() == 1);
    const SnapshotInfo& d = r->snapshots[0];
    CHECK(d.version == 8);
    CHECK(d.created_unix_ms == info.created_unix_ms);
    CHECK(d.trained_through_seq == 77);
    CHECK(d.entities == 10);
    CHECK(d.relations == 3);
    CHECK(d.dim == 16);
    CHECK(d.steps == 1234);
    CHECK(d.loss == std::optional<double>(0.5));
    CHECK(d.passes == std::optional<double>(2.25));
    CHECK(d.reciprocal);
    CHECK(d.calibration_queries == 40);
  }
  {
    ExportReply e{2, std::string("\0\1\2", 3)};
    auto r = DecodeExportReply(EncodeExportReply(id, e));
    REQUIRE(r.ok());
    CHECK(r->version == 2);
    CHECK(r->data == e.data);
    auto rr = DecodeRestoreReply(EncodeRestoreReply(id, RestoreReply{9}));
    REQUIRE(rr.ok());
    CHECK(rr->version == 9);
  }
  {
    StatsReply st;
    st.entities = 10;
    st.relations = 3;
    st.observations = 500;
    st.unique_triples = 400;
    st.version = 12;
    st.snapshots_retained = 2;
    st.uptime_s = 3.5;
    st.ingest_per_s = 142.5;
    st.in_flight = 1;
    st.workers = 4;
    st.training_steps = 99;
    st.training_loss = 0.25;
    st.rss_bytes = 1 << 20;
    st.model_bytes = 4096;
    st.store_bytes = 1 << 20;
    st.log_records = 77;
    TrainingStats t;
    t.running = true;
    t.steps = 7;
    t.sgd_updates = 70;
    t.loss = 0.5;
    t.served_through_seq = 480;
    t.ack_to_served_p99_s = 0.4;
    t.catch_up_steps = 5;
    t.last_error = "none really";
    st.training = t;
    st.ops.push_back({Op::kQuery, 10, 1, 0.1, 0.2, 0.3});
    st.undecodable_requests = 2;
    auto r = DecodeStatsReply(EncodeStatsReply(id, st));
    REQUIRE(r.ok());
    CHECK(r->entities == 10);
    CHECK(r->observations == 500);
    CHECK(r->version == std::optional<uint64_t>(12));
    CHECK(r->uptime_s == 3.5);
    CHECK(r->workers == 4);
    CHECK(r->training_loss == std::optional<double>(0.25));
    CHECK(r->model_bytes == 4096);
    CHECK(r->store_bytes == (1 << 20));
    CHECK(r->log_records == 77);
    REQUIRE(r->training.has_value());
    CHECK(r->training->running);
    CHECK(r->training->sgd_updates == 70);
    CHECK(r->training->served_through_seq == 480);
    CHECK(r->training->ack_to_served_p99_s == 0.4);
    CHECK(r->training->catch_up_steps == 5);
    CHECK(r->training->last_error == "none really");
    REQUIRE(r->ops.size() == 1);
    CHECK(r->ops[0].op == Op::kQuery);
    CHECK(r->ops[0].requests == 10);
    CHECK(r->ops[0].p99_ms == 0.3);
    CHECK(r->undecodable_requests == 2);
    st.training.reset();
    r = DecodeStatsReply(EncodeStatsReply(id, st));
    REQUIRE(r.ok());
    CHECK_FALSE(r->training.has_value());
  }
  // The header every reply carries, as the load generator reads it.
  auto h = DecodeReplyHeader(EncodePingReply(id, {"x", std::nullopt}));
  REQUIRE(h.ok());
  CHECK(h->ok);
  CHECK(h->id == std::optional<uint64_t>(42));
  h = DecodeReplyHeader(EncodeError({}, Status::TooLarge("big")));
  REQUIRE(h.ok());
  CHECK_FALSE(h->ok);
  CHECK_FALSE(h->id.has_value());
  CHECK(h->error_code == "too_large");
  CHECK(DecodeReplyHeader("\x80").status().code() == StatusCode::kInternal);
  // An error reply becomes the daemon's Status; anything else is refused.
  const Status err = CheckReply(EncodeError(id, Status::UnknownEntity("entity 'x' is unknown")), 42);
  CHECK(err.code() == StatusCode::kUnknownEntity);
  CHECK(err.message() == "entity 'x' is unknown");
  CHECK(CheckReply("\xc1", 42).code() == StatusCode::kInternal);
  CHECK(CheckReply(std::string("\x91\x01", 2), 42).code() == StatusCode::kInternal);
  CHECK(DecodePingReply(EncodeObserveReply(id, {})).status().code() == StatusCode::kInternal);
}

TEST_CASE("a stats reply of a daemon without catch_up_steps still decodes to 0 catch-up steps") {
  StatsReply st;
  TrainingStats t;
  t.steps = 3;
  t.catch_up_steps = 2;
  st.training = t;
  const std::string bytes = EncodeStatsReply(std::string("\x01", 1), st);
  // The same reply with the training map's catch_up_steps left out.
  msgpack::object_handle h = msgpack::unpack(bytes.data(), bytes.size());
  const msgpack::object& top = h.get();
  REQUIRE(top.type == msgpack::type::MAP);
  msgpack::sbuffer out;
  msgpack::packer<msgpack::sbuffer> pk(&out);
  pk.pack_map(top.via.map.size);
  bool removed = false;
  for (uint32_t i = 0; i < top.via.map.size; ++i) {
    const msgpack::object_kv& kv = top.via.map.ptr[i];
    pk.pack(kv.key);
    if (kv.key.as<std::string>() != "training" || kv.val.type != msgpack::type::MAP) {
      pk.pack(kv.val);
      continue;
    }
    const msgpack::object_map& tm = kv.val.via.map;
    pk.pack_map(tm.size - 1);
    for (uint32_t j = 0; j < tm.size; ++j) {
      if (tm.ptr[j].key.as<std::string>() == "catch_up_steps") {
        removed = true;
        continue;
      }
      pk.pack(tm.ptr[j].key);
      pk.pack(tm.ptr[j].val);
    }
  }
  REQUIRE(removed);
  auto r = DecodeStatsReply(std::string(out.data(), out.size()));
  REQUIRE(r.ok());
  REQUIRE(r->training.has_value());
  CHECK(r->training->steps == 3);
  CHECK(r->training->catch_up_steps == 0);
  // And with it, the figure.
  auto full = DecodeStatsReply(bytes);
  REQUIRE(full.ok());
  CHECK(full->training->catch_up_steps == 2);
}

TEST_CASE("scores and confidences are always floats on the wire, even when integral") {
  QueryReply q;
  q.results = {{"a", 2.0f, 1.0f}, {"b", -3.0f, 0.0f}};
  auto oh = Parse(EncodeQueryReply({}, q));
  const auto* res = Get(oh.get(), "results");
  for (uint32_t i = 0; i < 2; ++i) {
    CHECK(Get(res->via.array.ptr[i], "score")->type == msgpack::type::FLOAT32);
    CHECK(Get(res->via.array.ptr[i], "confidence")->type == msgpack::type::FLOAT32);
  }
  CHECK(Get(res->via.array.ptr[0], "confidence")->via.f64 == 1.0);
  CHECK(Get(res->via.array.ptr[1], "score")->via.f64 == -3.0);
  StatsReply s;
  s.uptime_s = 5.0;
  auto so = Parse(EncodeStatsReply({}, s));
  CHECK(Get(so.get(), "uptime_s")->type == msgpack::type::FLOAT64);
  CHECK(Get(so.get(), "uptime_s")->via.f64 == 5.0);
}

namespace {

std::string SchemaText(const std::string& file) {
  std::ifstream in(std::string(ROBOCSE_SOURCE_DIR) + "/schemas/" + file);
  REQUIRE(in.good());
  return std::string(std::istreambuf_iterator<char>(in), {});
}

// Every key of an encoded reply map is named in its JSON Schema.
void CheckKeysDocumented(const std::string& encoded, const std::string& schema_file) {
  INFO(schema_file);
  const std::string schema = SchemaText(schema_file);
  auto oh = Parse(encoded);
  const auto& o = oh.get();
  REQUIRE(o.type == msgpack::type::MAP);
  for (uint32_t i = 0; i < o.via.map.size; ++i) {
    const auto& k = o.via.map.ptr[i].key;
    const std::string key(k.via.str.ptr, k.via.str.size);
    CHECK_THAT(schema, Catch::Matchers::Contains("\"" + key + "\""));
  }
}

}  // namespace

TEST_CASE("every op has a request and a reply schema naming every field the encoder writes") {
  Msg idm;
  idm.S("x");
  const std::string id = idm.str();
  for (int i = 0; i < kOpCount; ++i) {
    const std::string op(OpName(static_cast<Op>(i)));
    CHECK_THAT(SchemaText(op + ".request.json"), Catch::Matchers::Contains("\"const\": \"" + op + "\""));
  }
  for (const Request& r : OneOfEach()) {
    const std::string bytes = EncodeRequest(r);
    CheckKeysDocumented(bytes, std::string(OpName(r.op())) + ".request.json");
  }
  CheckKeysDocumented(EncodePingReply(id, {}), "ping.reply.json");
  CheckKeysDocumented(EncodeObserveReply(id, {}), "observe.reply.json");
  QueryReply q;
  q.results = {{"a", 1, 0.5f}};
  CheckKeysDocumented(EncodeQueryReply(id, q), "query.reply.json");
  CheckKeysDocumented(EncodeScoreReply(id, {}), "score.reply.json");
  SnapshotsReply s;
  s.snapshots.resize(1);
  CheckKeysDocumented(EncodeSnapshotsReply(id, s), "snapshots.reply.json");
  CheckKeysDocumented(EncodeExportReply(id, {}), "export.reply.json");
  CheckKeysDocumented(EncodeRestoreReply(id, {}), "restore.reply.json");
  CheckKeysDocumented(EncodeStatsReply(id, {}), "stats.reply.json");
  CheckKeysDocumented(EncodeError(id, Status::NotReady("x")), "error.reply.json");
  const std::string errors = SchemaText("error.reply.json");
  for (int c = 1; c <= static_cast<int>(StatusCode::kInternal); ++c) {
    CHECK_THAT(errors, Catch::Matchers::Contains(
                           "\"" + std::string(Status::WireCodeOf(static_cast<StatusCode>(c))) + "\""));
  }
}
