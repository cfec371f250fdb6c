// Writes the seed corpora of the fuzz targets (tests/fuzz/corpus/):
//   request/   every op of protocol v1 as a client encodes it (EncodeRequest),
//              then malformed frames, each refused for one reason;
//   snapshot/  small snapshot files made by EncodeSnapshot, then damaged
//              copies (truncated, altered, with and without a checksum that
//              matches the alteration);
//   reply/     replies of every op as the daemon encodes them, each after
//              the byte that picks the client call, then malformed ones.
//
//   fuzz_make_corpus OUT_DIR      (OUT_DIR/request, snapshot and reply)
//
// The output is deterministic; the checked-in corpus is this program's.
#include <cstdint>
#include <cstdio>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <limits>
#include <string>

#include <msgpack.hpp>

#include "robocse/protocol.h"
#include "robocse/snapshot.h"
#include "snapshot/crc32c.h"

using namespace robocse;
using namespace robocse::protocol;
namespace fs = std::filesystem;

namespace {

fs::path g_dir;

void Write(const std::string& name, const std::string& bytes) {
  std::ofstream out(g_dir / name, std::ios::binary | std::ios::trunc);
  out.write(bytes.data(), static_cast<std::streamsize>(bytes.size()));
  if (!out) {
    std::fprintf(stderr, "cannot write %s\n", (g_dir / name).c_str());
    std::exit(1);
  }
}

std::string PackedId(const auto& v) {
  msgpack::sbuffer b;
  msgpack::pack(b, v);
  return std::string(b.data(), b.size());
}

// A hand-made frame: the packer writes whatever the test needs.
struct Frame {
  msgpack::sbuffer buf;
  msgpack::packer<msgpack::sbuffer> pk{&buf};
  Frame& S(std::string_view s) {
    pk.pack_str(static_cast<uint32_t>(s.size()));
    pk.pack_str_body(s.data(), static_cast<uint32_t>(s.size()));
    return *this;
  }
  Frame& Raw(std::string_view s) {
    buf.write(s.data(), s.size());
    return *this;
  }
  std::string Bytes() const { return std::string(buf.data(), buf.size()); }
};

std::shared_ptr<const Snapshot> MakeSnapshot(ModelKind kind, uint32_t dim, std::vector<std::string> entities,
                                             std::vector<std::string> relations, uint64_t version) {
  Vocabulary e, r;
  for (const auto& n : entities) e.Add(n);
  for (const auto& n : relations) r.Add(n);
  ModelOptions o;
  o.kind = kind;
  o.dim = dim;
  auto m = Model::Create(o, e.size(), r.size(), 7 + version);
  if (!m.ok()) {
    std::fprintf(stderr, "%s\n", m.status().ToString().c_str());
    std::exit(1);
  }
  SnapshotMeta meta;
  meta.version = version;
  meta.created_unix_ms = 1765600000000 + static_cast<int64_t>(version);
  meta.trained_through_seq = 10 * version;
  meta.training_steps = 100 * version;
  if (version % 2 == 1) {
    meta.hyperparameters["lr"] = 0.05;
    meta.hyperparameters["mode"] = std::string("negative");
  }
  return std::make_shared<Snapshot>(meta, e, r, std::move(m).value());
}

void Rechecksum(std::string* bytes) {
  const uint32_t c = Crc32c(bytes->data(), bytes->size() - 4);
  for (int i = 0; i < 4; ++i) (*bytes)[bytes->size() - 4 + i] = static_cast<char>((c >> (8 * i)) & 0xff);
}

void Requests(const std::string& small_snapshot) {
  Write("valid_ping", EncodeRequest({{}, PingRequest{}}));
  Write("valid_ping_id_str", EncodeRequest({PackedId(std::string("req-1")), PingRequest{}}));
  Write("valid_ping_id_int", EncodeRequest({PackedId(uint64_t{7}), PingRequest{}}));
  Write("valid_ping_id_neg_float", EncodeRequest({PackedId(-2.5), PingRequest{}}));

  ObserveRequest one;
  one.triples = {{"mug", "atLocation", "kitchen"}};
  Write("valid_observe_one", EncodeRequest({PackedId(uint64_t{1}), one}));
  ObserveRequest full;
  full.triples = {{"mug", "atLocation", "kitchen"},
                  {"cup", "hasMaterial", "ceramic"},
                  {"tasse \xC3\xA0 caf\xC3\xA9", "atLocation", "cupboard"}};
  full.env = "apartment-3";
  full.source = "robot-7";
  full.time = 1765600000.25;
  full.batch_id = "b-0001";
  Write("valid_observe_full", EncodeRequest({PackedId(std::string("o-2")), full}));

  QueryRequest tail;
  tail.h = "mug";
  tail.r = "atLocation";
  tail.missing = Slot::kTail;
  tail.k = 5;
  Write("valid_query_tail", EncodeRequest({PackedId(uint64_t{3}), tail}));
  QueryRequest head;
  head.r = "atLocation";
  head.t = "kitchen";
  head.missing = Slot::kHead;
  head.version = 2;
  head.exclude_known = true;
  Write("valid_query_head", EncodeRequest({{}, head}));
  QueryRequest rel;
  rel.h = "mug";
  rel.t = "kitchen";
  rel.missing = Slot::kRelation;
  rel.k = 1000;
  Write("valid_query_relation", EncodeRequest({{}, rel}));

  ScoreRequest score;
  score.triples = {{"mug", "atLocation", "kitchen"}, {"cup", "atLocation", "kitchen"}};
  Write("valid_score", EncodeRequest({PackedId(uint64_t{4}), score}));
  score.version = 3;
  Write("valid_score_version", EncodeRequest({{}, score}));

  Write("valid_snapshots", EncodeRequest({PackedId(true), SnapshotsRequest{}}));
  Write("valid_export", EncodeRequest({{}, ExportRequest{}}));
  Write("valid_export_version", EncodeRequest({PackedId(uint64_t{5}), ExportRequest{3}}));
  Write("valid_restore", EncodeRequest({PackedId(uint64_t{6}), RestoreRequest{small_snapshot}}));
  Write("valid_stats", EncodeRequest({{}, StatsRequest{}}));

  // Accepted, in forms EncodeRequest does not write.
  {
    Frame f;  // an integer batch_id, an integer time, nil for an absent field
    f.pk.pack_map(6);
    f.S("op").S("observe").S("batch_id").pk.pack_uint64(42);
    f.S("time").pk.pack_int64(-5);
    f.S("env").pk.pack_nil();
    f.S("source").S("");
    f.S("triples").pk.pack_array(1);
    f.pk.pack_array(3);
    f.S("a").S("b").S("c");
    Write("valid_observe_int_batch_id", f.Bytes());
  }

  // Refused.
  Write("bad_empty", "");
  Write("bad_not_a_map", Frame().S("ping").Bytes());
  {
    std::string full_bytes = EncodeRequest({{}, full});
    Write("bad_truncated", full_bytes.substr(0, full_bytes.size() / 2));
    Write("bad_trailing_byte", EncodeRequest({{}, PingRequest{}}) + std::string(1, '\xc0'));
  }
  {
    Frame f;
    f.pk.pack_map(2);
    f.S("op").S("forget").S("id").pk.pack_uint64(9);
    Write("bad_unknown_op", f.Bytes());
  }
  {
    Frame f;
    f.pk.pack_map(4);
    f.S("op").S("query").S("h").S("mug").S("r").S("atLocation").S("exclude_know").pk.pack_true();
    Write("bad_unknown_field", f.Bytes());
  }
  {
    Frame f;
    f.pk.pack_map(3);
    f.S("op").S("ping").S("id").pk.pack_uint64(1);
    f.S("id").pk.pack_uint64(2);
    Write("bad_duplicate_key", f.Bytes());
  }
  {
    Frame f;
    f.pk.pack_map(2);
    f.S("op").S("observe").S("triples").pk.pack_array(1);
    f.pk.pack_array(2);
    f.S("mug").S("atLocation");
    Write("bad_short_triple", f.Bytes());
  }
  for (auto [name, bad] : {std::pair{"bad_name_utf8", std::string_view("mu\xff")},
                           std::pair{"bad_name_control", std::string_view("mu\x07g")},
                           std::pair{"bad_name_empty", std::string_view("")}}) {
    Frame f;
    f.pk.pack_map(2);
    f.S("op").S("score").S("triples").pk.pack_array(1);
    f.pk.pack_array(3);
    f.S("mug").S("atLocation").S(bad);
    Write(name, f.Bytes());
  }
  {
    Frame f;
    f.pk.pack_map(2);
    f.S("op").S("query").S("h").S("mug");
    Write("bad_query_two_missing", f.Bytes());
  }
  for (auto [name, k] : {std::pair{"bad_query_k_zero", uint64_t{0}}, std::pair{"bad_query_k_large", uint64_t{1} << 40}}) {
    Frame f;
    f.pk.pack_map(4);
    f.S("op").S("query").S("h").S("mug").S("r").S("atLocation").S("k").pk.pack_uint64(k);
    Write(name, f.Bytes());
  }
  {
    Frame f;
    f.pk.pack_map(2);
    f.S("op").S("observe").S("triples").pk.pack_array(1);
    f.pk.pack_array(1);
    f.pk.pack_array(1);
    f.S("deep");
    Write("bad_too_deep", f.Bytes());
  }
  {
    Frame f;  // array32 claiming 2^32 - 1 elements, holding none
    f.pk.pack_map(2);
    f.S("op").S("observe").S("triples").Raw(std::string("\xdd\xff\xff\xff\xff", 5));
    Write("bad_array_claims_4g", f.Bytes());
  }
  Write("bad_map_claims_64k", std::string("\xde\xff\xff\xa2op", 6));
  Write("bad_str_claims_4g", std::string("\x81\xa2op\xdb\xff\xff\xff\xffping", 12));
  {
    Frame f;
    f.pk.pack_map(2);
    f.S("op").S("ping").S("id").Raw(std::string("\xd4\x01\x00", 3));  // fixext1
    Write("bad_ext", f.Bytes());
  }
  {
    Frame f;
    f.pk.pack_map(2);
    f.S("op").S("ping").S("id").pk.pack_map(0);
    Write("bad_id_map", f.Bytes());
  }
  {
    Frame f;
    f.pk.pack_map(3);
    f.S("op").S("observe").S("time").pk.pack_double(std::numeric_limits<double>::quiet_NaN());
    f.S("triples").pk.pack_array(1);
    f.pk.pack_array(3);
    f.S("a").S("b").S("c");
    Write("bad_time_nan", f.Bytes());
  }
  {
    Frame f;
    f.pk.pack_map(2);
    f.S("op").S("export").S("version").pk.pack_int64(-1);
    Write("bad_version_negative", f.Bytes());
  }
  {
    Frame f;
    f.pk.pack_map(2);
    f.S("op").S("restore").S("data").S("RBCSESNP");
    Write("bad_restore_str", f.Bytes());
  }
  {
    Frame f;
    f.pk.pack_map(1);
    f.S("op").pk.pack_uint64(1);
    Write("bad_op_not_str", f.Bytes());
  }
}

// A reply frame for fuzz_reply: the byte that picks the client call, then the frame.
void Reply(const std::string& name, Op op, const std::string& frame) {
  Write(name, std::string(1, static_cast<char>(op)) + frame);
}

void Replies() {
  Reply("valid_ping", Op::kPing, EncodePingReply("", {"robocsed 0.1.0", 4}));
  Reply("valid_ping_no_version", Op::kPing, EncodePingReply("", {"robocsed 0.1.0", std::nullopt}));
  Reply("valid_observe", Op::kObserve, EncodeObserveReply("", {1, 77, false}));
  QueryReply q;
  q.version = 4;
  q.results = {{"kitchen", 2.5f, Confidence(2.5f), 0.9f}, {"cupboard", -0.5f, Confidence(-0.5f), 0.02f}};
  Reply("valid_query", Op::kQuery, EncodeQueryReply("", q));
  Reply("valid_score", Op::kScore, EncodeScoreReply("", {4, {1.0f, -3.0f}, {Confidence(1.0f), Confidence(-3.0f)}, {0.75f, 0.05f}}));
  SnapshotsReply snaps;
  snaps.latest = 4;
  snaps.snapshots = {{3, 1765600000123, 70, 4, 2, 6, 1000, 0.5, 12.5, true, 256}, {4, 1765600000999, 77, 5, 2, 6, 1200, std::nullopt, std::nullopt, false, 0}};
  Reply("valid_snapshots", Op::kSnapshots, EncodeSnapshotsReply("", snaps));
  Reply("valid_export", Op::kExport, EncodeExportReply("", {4, "RBCSESNP"}));
  Reply("valid_restore", Op::kRestore, EncodeRestoreReply("", {5}));
  StatsReply stats;
  stats.training = TrainingStats{};
  stats.ops = {{Op::kQuery, 10, 1, 0.1, 0.2, 0.3}};
  Reply("valid_stats", Op::kStats, EncodeStatsReply("", stats));
  Reply("error_unknown_entity", Op::kQuery, EncodeError("", Status::UnknownEntity("entity 'mug' is unknown")));
  Reply("error_with_id", Op::kScore, EncodeError(PackedId(uint64_t{1}), Status::NotReady("no model yet")));

  Reply("bad_empty", Op::kPing, "");
  Reply("bad_not_a_map", Op::kPing, PackedId(std::string("ok")));
  Reply("bad_id_mismatch", Op::kPing, EncodePingReply(PackedId(std::string("x")), {"robocsed 0.1.0", 1}));
  {
    Frame f;  // an error reply with an unknown code
    f.pk.pack_map(2);
    f.S("ok").pk.pack_false();
    f.S("error").pk.pack_map(2);
    f.S("code").S("melted").S("message").S("?");
    Reply("bad_error_code", Op::kStats, f.Bytes());
  }
  {
    Frame f;  // created_unix_ms far out of the range of int64
    f.pk.pack_map(3);
    f.S("ok").pk.pack_true();
    f.S("latest").pk.pack_nil();
    f.S("snapshots").pk.pack_array(1);
    f.pk.pack_map(7);
    for (const char* k : {"version", "trained_through_seq", "entities", "relations", "dim", "steps"}) {
      f.S(k).pk.pack_uint64(1);
    }
    f.S("created_unix_ms").pk.pack_double(1e300);
    Reply("bad_created_out_of_range", Op::kSnapshots, f.Bytes());
  }
  {
    Frame f;  // results claiming 2^26 elements, holding none
    f.pk.pack_map(3);
    f.S("ok").pk.pack_true();
    f.S("version").pk.pack_uint64(1);
    f.S("results").Raw(std::string("\xdd\x04\x00\x00\x00", 5));
    Reply("bad_results_claim_64m", Op::kQuery, f.Bytes());
  }
}

void Snapshots() {
  const auto analogy = MakeSnapshot(ModelKind::kAnalogy, 4, {"mug", "kitchen", "cup"}, {"atLocation", "hasMaterial"}, 3);
  const auto distmult = MakeSnapshot(ModelKind::kDistMult, 3, {"aa", "ab"}, {"r"}, 4);
  const auto complex = MakeSnapshot(ModelKind::kComplEx, 2, {"tasse \xC3\xA0 caf\xC3\xA9"}, {"\xE2\x86\x92"}, 5);
  const auto empty = MakeSnapshot(ModelKind::kAnalogy, 2, {}, {}, 0);
  const std::string a = EncodeSnapshot(*analogy);
  const std::string d = EncodeSnapshot(*distmult);
  Write("valid_analogy_d4", a);
  Write("valid_distmult_d3", d);
  Write("valid_complex_d2", EncodeSnapshot(*complex));
  Write("valid_empty", EncodeSnapshot(*empty));

  Write("bad_short", a.substr(0, 10));
  Write("bad_truncated_header", a.substr(0, 20));
  Write("bad_truncated_half", a.substr(0, a.size() / 2));
  {
    std::string x = a.substr(0, a.size() - 9);  // tables cut short, checksum matching
    x.append(4, '\0');
    Rechecksum(&x);
    Write("bad_truncated_tables_rechecksummed", x);
  }
  {
    std::string x = a;
    x.back() ^= 0x01;
    Write("bad_checksum", x);
  }
  {
    std::string x = a;
    x[0] = 'X';
    Rechecksum(&x);
    Write("bad_magic", x);
  }
  {
    std::string x = a;
    x[8] = 2;
    Rechecksum(&x);
    Write("bad_format_version", x);
  }
  {
    std::string x = a;
    x[12] = '\xff';
    x[13] = '\xff';
    Rechecksum(&x);
    Write("bad_meta_length", x);
  }
  {
    std::string x = a;  // the first entity parameter becomes NaN
    const size_t first_param = x.size() - 4 - (3 + 2) * 4 * sizeof(float);
    const uint32_t nan = 0x7fc00000u;
    std::memcpy(&x[first_param], &nan, 4);
    Rechecksum(&x);
    Write("bad_nan_parameter", x);
  }
  {
    std::string x = d;  // "ab" becomes "aa": a duplicate entity
    const size_t at = x.find("ab");
    x[at + 1] = 'a';
    Rechecksum(&x);
    Write("bad_duplicate_name", x);
  }
  {
    std::string x = d;  // the byte after the metadata: a name length of 2^24 + 2
    const uint32_t meta_len = static_cast<uint8_t>(x[12]) | static_cast<uint8_t>(x[13]) << 8;
    x[16 + meta_len + 3] = 1;
    Rechecksum(&x);
    Write("bad_name_length", x);
  }
  {
    std::string x = d;  // one byte too many between vocabularies and tables
    x.insert(x.size() - 4 - (2 + 1) * 3 * sizeof(float), 1, '\0');
    Rechecksum(&x);
    Write("bad_extra_byte", x);
  }
}

}  // namespace

int main(int argc, char** argv) {
  if (argc != 2) {
    std::fprintf(stderr, "usage: %s OUT_DIR\n", argv[0]);
    return 2;
  }
  const fs::path out = argv[1];
  fs::create_directories(out / "request");
  fs::create_directories(out / "snapshot");
  fs::create_directories(out / "reply");
  const auto small = MakeSnapshot(ModelKind::kDistMult, 2, {"mug", "kitchen"}, {"atLocation"}, 1);
  g_dir = out / "request";
  Requests(EncodeSnapshot(*small));
  g_dir = out / "snapshot";
  Snapshots();
  g_dir = out / "reply";
  Replies();
  std::printf("wrote the corpora under %s\n", out.c_str());
  return 0;
}
