#include <unistd.h>

#include <catch2/catch.hpp>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <chrono>
#include <functional>
#include <limits>
#include <memory>
#include <msgpack.hpp>
#include <thread>
#include <vector>

#include "robocse/snapshot.h"
#include "model/compact_testing.h"
#include "snapshot/crc32c.h"
#include "temp_dir.h"

using namespace robocse;

namespace {

std::shared_ptr<const Snapshot> MakeSnapshot(uint64_t version = 3, ModelKind kind = ModelKind::kAnalogy) {
  Vocabulary e, r;
  for (const char* n : {"mug", "kitchen", "cup", "tasse \xC3\xA0 caf\xC3\xA9"}) e.Add(n);
  for (const char* n : {"atLocation", "hasMaterial"}) r.Add(n);
  ModelOptions o;
  o.kind = kind;
  o.dim = 6;
  auto m = Model::Create(o, e.size(), r.size(), 11);
  REQUIRE(m.ok());
  SnapshotMeta meta;
  meta.version = version;
  meta.created_unix_ms = 1765600000123;
  meta.trained_through_seq = 77;
  meta.training_steps = 123456;
  meta.hyperparameters["lr"] = 0.1;
  meta.hyperparameters["mode"] = std::string("negative");
  return std::make_shared<Snapshot>(meta, e, r, std::move(m).value());
}

void Rechecksum(std::string* bytes) {
  uint32_t c = Crc32c(bytes->data(), bytes->size() - 4);
  for (int i = 0; i < 4; ++i) (*bytes)[bytes->size() - 4 + i] = static_cast<char>((c >> (8 * i)) & 0xff);
}

}  // namespace

TEST_CASE("crc32c matches the standard check value", "[snapshot]") {
  CHECK(Crc32c("123456789", 9) == 0xE3069283u);
  CHECK(Crc32c("", 0) == 0u);
  // Incremental equals whole.
  CHECK(Crc32c("6789", 4, Crc32c("12345", 5)) == 0xE3069283u);
}

TEST_CASE("a snapshot round-trips through its encoding", "[snapshot]") {
  for (ModelKind k : {ModelKind::kAnalogy, ModelKind::kDistMult, ModelKind::kComplEx}) {
    auto s = MakeSnapshot(3, k);
    CHECK(s->meta().num_entities == 4);
    CHECK(s->meta().num_relations == 2);
    CHECK(s->meta().dim == 6);
    CHECK(s->MemoryBytes() >= s->model().ParameterBytes());
    std::string bytes = EncodeSnapshot(*s);
    auto d = DecodeSnapshot(bytes);
    REQUIRE(d.ok());
    const Snapshot& x = **d;
    CHECK(x.meta().version == 3);
    CHECK(x.meta().created_unix_ms == 1765600000123);
    CHECK(x.meta().trained_through_seq == 77);
    CHECK(x.meta().training_steps == 123456);
    CHECK(x.meta().kind == k);
    CHECK(x.meta().dim == 6);
    CHECK(x.meta().hyperparameters == s->meta().hyperparameters);
    CHECK(x.entities() == s->entities());
    CHECK(x.relations() == s->relations());
    CHECK(x.model() == s->model());
    CHECK(x.model().Score({0, 1, 2}) == s->model().Score({0, 1, 2}));
    CHECK(EncodeSnapshot(x) == bytes);
  }
}

TEST_CASE("a truncated snapshot is refused with a clear error", "[snapshot]") {
  std::string bytes = EncodeSnapshot(*MakeSnapshot());
  for (size_t len = 0; len < bytes.size(); ++len) {
    auto d = DecodeSnapshot(std::string_view(bytes).substr(0, len));
    REQUIRE(!d.ok());
    REQUIRE((d.status().code() == StatusCode::kCorruption ||
             d.status().code() == StatusCode::kInvalidArgument));
    REQUIRE(!d.status().message().empty());
  }
  auto d = DecodeSnapshot(std::string_view(bytes).substr(0, bytes.size() - 1));
  CHECK(d.status().message().find("checksum") != std::string::npos);
}

TEST_CASE("an altered snapshot is refused", "[snapshot]") {
  const std::string bytes = EncodeSnapshot(*MakeSnapshot());
  for (size_t pos = 0; pos < bytes.size(); ++pos) {
    std::string x = bytes;
    x[pos] ^= 0x10;
    auto d = DecodeSnapshot(x);
    REQUIRE(!d.ok());
  }
  std::string appended = bytes + "x";
  CHECK(!DecodeSnapshot(appended).ok());
}

TEST_CASE("bad magic, format version and forged sizes are refused", "[snapshot]") {
  const std::string bytes = EncodeSnapshot(*MakeSnapshot());
  std::string magic = bytes;
  magic[0] = 'X';
  auto d = DecodeSnapshot(magic);
  CHECK(d.status().code() == StatusCode::kCorruption);
  CHECK(d.status().message().find("magic") != std::string::npos);

  std::string version = bytes;
  version[8] = 3;
  Rechecksum(&version);
  d = DecodeSnapshot(version);
  CHECK(d.status().code() == StatusCode::kInvalidArgument);
  CHECK(d.status().message().find("format version 3") != std::string::npos);

  // One bit flipped in the version field is an altered file: the checksum
  // is checked before any field is interpreted.
  for (int bit = 0; bit < 32; ++bit) {
    std::string flipped = bytes;
    flipped[8 + bit / 8] = static_cast<char>(flipped[8 + bit / 8] ^ (1 << (bit % 8)));
    d = DecodeSnapshot(flipped);
    CHECK(d.status().code() == StatusCode::kCorruption);
  }

  // A metadata length pointing past the end, with a valid checksum.
  std::string meta_len = bytes;
  meta_len[12] = '\xff';
  meta_len[13] = '\xff';
  meta_len[14] = '\xff';
  Rechecksum(&meta_len);
  CHECK(DecodeSnapshot(meta_len).status().code() == StatusCode::kCorruption);

  // Huge entity counts with a valid checksum are refused before allocation:
  // rebuild the file with a forged metadata count.
  auto s = MakeSnapshot();
  std::string good = EncodeSnapshot(*s);
  // Find the msgpack key "num_entities" followed by positive fixint 4 and
  // replace it by a uint64 would change the length; instead set the value
  // byte to the largest positive fixint (127).
  const std::string key = "num_entities";
  size_t at = good.find(key);
  REQUIRE(at != std::string::npos);
  REQUIRE(good[at + key.size()] == 4);
  good[at + key.size()] = 127;
  Rechecksum(&good);
  d = DecodeSnapshot(good);
  CHECK(d.status().code() == StatusCode::kCorruption);
  CHECK(d.status().message().find("do not fit") != std::string::npos);

  CHECK(DecodeSnapshot("").status().code() == StatusCode::kCorruption);
}

TEST_CASE("snapshot files are written atomically and read back", "[snapshot]") {
  const robocse::testing::TempDir tmp("snapshot");
  const std::string& dir = tmp.path();
  const std::string path = dir + "/model.rcse";
  auto s = MakeSnapshot();
  REQUIRE(WriteSnapshotFile(path, *s).ok());
  auto r = ReadSnapshotFile(path);
  REQUIRE(r.ok());
  CHECK((*r)->model() == s->model());
  // Overwrite with another version.
  REQUIRE(WriteSnapshotFile(path, *MakeSnapshot(9)).ok());
  CHECK((*ReadSnapshotFile(path))->meta().version == 9);
  int files = 0;
  for (auto& e : std::filesystem::directory_iterator(dir)) {
    (void)e;
    ++files;
  }
  CHECK(files == 1);  // no temporary left behind

  // A truncated file on disk names the path.
  {
    std::string bytes = EncodeSnapshot(*s);
    std::ofstream(path, std::ios::binary | std::ios::trunc).write(bytes.data(), 40);
  }
  r = ReadSnapshotFile(path);
  CHECK(r.status().code() == StatusCode::kCorruption);
  CHECK(r.status().message().find(path) != std::string::npos);
  CHECK(ReadSnapshotFile(dir + "/missing").status().code() == StatusCode::kIOError);
  CHECK(WriteSnapshotFile(dir + "/no/such/dir/x", *s).code() == StatusCode::kIOError);
}

TEST_CASE("the registry retains the last versions", "[snapshot]") {
  RetentionOptions count_only;
  count_only.retain = 2;
  count_only.retain_seconds = 0;
  SnapshotRegistry reg(count_only);
  CHECK(reg.Latest() == nullptr);
  CHECK(reg.Get(1).status().code() == StatusCode::kUnknownVersion);
  auto v1 = MakeSnapshot(1), v2 = MakeSnapshot(2), v3 = MakeSnapshot(3);
  reg.Publish(v1);
  reg.Publish(v2);
  CHECK(reg.Latest() == v2);
  CHECK(*reg.Get(1) == v1);
  reg.Publish(v3);
  CHECK(reg.Latest() == v3);
  CHECK(reg.Get(1).status().code() == StatusCode::kUnknownVersion);
  CHECK(*reg.Get(2) == v2);
  auto list = reg.List();
  REQUIRE(list.size() == 2);
  CHECK(list[0].version == 2);
  CHECK(list[1].version == 3);
  CHECK(v1.use_count() == 1);  // dropped by the registry, alive only here

  // Concurrent publishers and readers.
  count_only.retain = 3;
  SnapshotRegistry shared(count_only);
  std::thread writer([&] {
    for (uint64_t v = 10; v < 200; ++v) shared.Publish(MakeSnapshot(v));
  });
  uint64_t last = 0;
  for (int i = 0; i < 2000; ++i) {
    auto s = shared.Latest();
    if (s) {
      CHECK(s->meta().version >= last);
      last = s->meta().version;
    }
  }
  writer.join();
  CHECK(shared.Latest()->meta().version == 199);
  CHECK(shared.List().size() == 3);
}

namespace {

// A format 1 file as the previous writers made it (schemas/snapshot.md,
// version 1): no reciprocal flag, no calibration, two parameter tables.
std::string EncodeFormat1(const Snapshot& snap) {
  auto u32 = [](std::string* out, uint32_t v) {
    for (int i = 0; i < 4; ++i) out->push_back(static_cast<char>((v >> (8 * i)) & 0xff));
  };
  const Model& m = snap.model();
  msgpack::sbuffer meta;
  msgpack::packer<msgpack::sbuffer> pk(&meta);
  pk.pack_map(8);
  pk.pack(std::string("version"));
  pk.pack(uint64_t{snap.meta().version});
  pk.pack(std::string("created_unix_ms"));
  pk.pack(int64_t{snap.meta().created_unix_ms});
  pk.pack(std::string("kind"));
  pk.pack(uint64_t{static_cast<uint8_t>(m.kind())});
  pk.pack(std::string("dim"));
  pk.pack(uint64_t{m.dim()});
  pk.pack(std::string("init_scale"));
  pk.pack_double(m.options().init_scale);
  pk.pack(std::string("trained_through_seq"));
  pk.pack(uint64_t{snap.meta().trained_through_seq});
  pk.pack(std::string("num_entities"));
  pk.pack(uint64_t{m.num_entities()});
  pk.pack(std::string("num_relations"));
  pk.pack(uint64_t{m.num_relations()});
  std::string out = "RBCSESNP";
  u32(&out, 1);
  u32(&out, static_cast<uint32_t>(meta.size()));
  out.append(meta.data(), meta.size());
  for (const auto* v : {&snap.entities(), &snap.relations()}) {
    for (const auto& n : v->names()) {
      u32(&out, static_cast<uint32_t>(n.size()));
      out += n;
    }
  }
  out.append(reinterpret_cast<const char*>(m.entity_table()), m.num_entities() * m.dim() * 4);
  out.append(reinterpret_cast<const char*>(m.relation_table()), m.num_relations() * m.dim() * 4);
  u32(&out, Crc32c(out.data(), out.size()));
  return out;
}

// A clock the test moves by hand.
struct ManualClock {
  std::shared_ptr<std::chrono::steady_clock::time_point> now =
      std::make_shared<std::chrono::steady_clock::time_point>();
  void Advance(double seconds) {
    *now += std::chrono::duration_cast<std::chrono::steady_clock::duration>(std::chrono::duration<double>(seconds));
  }
  std::function<std::chrono::steady_clock::time_point()> Fn() const {
    return [n = now] { return *n; };
  }
};

std::vector<uint64_t> Versions(const SnapshotRegistry& reg) {
  std::vector<uint64_t> out;
  for (const auto& m : reg.List()) out.push_back(m.version);
  return out;
}

}  // namespace

TEST_CASE("a format 1 snapshot file still loads and answers as before", "[snapshot]") {
  auto old = MakeSnapshot(5);
  const std::string v1 = EncodeFormat1(*old);
  auto d = DecodeSnapshot(v1);
  REQUIRE(d.ok());
  const Snapshot& s = **d;
  CHECK(s.meta().version == 5);
  CHECK(!s.model().reciprocal());
  CHECK(!s.meta().reciprocal);
  // What it lacks: no inverse relations, an unfitted calibration.
  CHECK(s.meta().calibration == Calibration{});
  CHECK(s.model() == old->model());
  std::vector<float> a(4), b(4);
  for (RelationId r = 0; r < 2; ++r) {
    for (EntityId t = 0; t < 4; ++t) {
      s.model().ScoreHeads(r, t, a.data());
      old->model().ScoreHeads(r, t, b.data());
      CHECK(a == b);
      for (EntityId h = 0; h < 4; ++h) CHECK(s.model().ScoreHead({h, r, t}) == old->model().Score({h, r, t}));
    }
  }
  // Written again, it is a current-format file that decodes to the same model.
  auto again = DecodeSnapshot(EncodeSnapshot(s));
  REQUIRE(again.ok());
  CHECK((*again)->model() == old->model());
}

TEST_CASE("a reciprocal model and its calibration round-trip", "[snapshot]") {
  Vocabulary e, r;
  for (const char* n : {"mug", "kitchen", "cup"}) e.Add(n);
  for (const char* n : {"atLocation", "hasMaterial"}) r.Add(n);
  ModelOptions o;
  o.dim = 8;
  o.reciprocal = true;
  auto m = Model::Create(o, e.size(), r.size(), 5);
  REQUIRE(m.ok());
  SnapshotMeta meta;
  meta.version = 9;
  meta.calibration.temperature = 0.75f;
  meta.calibration.relation_temperature = 1.5f;
  meta.calibration.score_scale = 0.5f;
  meta.calibration.score_bias = -1.25f;
  meta.calibration.fitted_queries = 42;
  Snapshot snap(meta, e, r, std::move(m).value());
  CHECK(snap.meta().reciprocal);
  const std::string bytes = EncodeSnapshot(snap);
  auto d = DecodeSnapshot(bytes);
  REQUIRE(d.ok());
  CHECK((*d)->model().reciprocal());
  CHECK((*d)->model() == snap.model());
  CHECK((*d)->meta().calibration == meta.calibration);
  // The inverse table is part of the checked body: cutting it is refused.
  std::string cut = bytes.substr(0, bytes.size() - 4 - 8 * 4);
  Rechecksum(&cut);
  CHECK(DecodeSnapshot(cut).status().code() == StatusCode::kCorruption);
}

// With a count alone, a version pinned by a long scan left the registry
// after `retain` publishes (2.5 s at --retain 5 and 0.5 s publishes).
TEST_CASE("the registry keeps versions published or pinned within retain_seconds", "[snapshot]") {
  ManualClock clock;
  RetentionOptions o;
  o.retain = 2;
  o.retain_seconds = 10;
  o.clock = clock.Fn();
  SnapshotRegistry reg(o);
  for (uint64_t v = 1; v <= 5; ++v) {
    reg.Publish(MakeSnapshot(v));
    clock.Advance(1);
  }
  // Published within the last 10 s: all of them, though retain is 2.
  CHECK(Versions(reg) == std::vector<uint64_t>{1, 2, 3, 4, 5});
  // t = 5: a client pins version 2 and keeps using it.
  REQUIRE(reg.Get(2).ok());
  clock.Advance(6);  // t = 11
  reg.Publish(MakeSnapshot(6));
  // 1 is 11 s old and unused; 2 was used 6 s ago; 3 (t = 2) is 9 s old.
  CHECK(Versions(reg) == std::vector<uint64_t>{2, 3, 4, 5, 6});
  for (int i = 0; i < 5; ++i) {
    clock.Advance(4);
    REQUIRE(reg.Get(2).ok());
    reg.Publish(MakeSnapshot(7 + i));
  }
  // t = 31: 2 was used just now; 3 to 8 aged out; 10 and 11 are the
  // newest; 9 was published 8 s ago.
  CHECK(Versions(reg) == std::vector<uint64_t>{2, 9, 10, 11});
  clock.Advance(10.5);
  reg.Publish(MakeSnapshot(12));
  // Unused for 10 s: gone, pinned or not; the `retain` newest stay.
  CHECK(Versions(reg) == std::vector<uint64_t>{11, 12});
  CHECK(reg.Get(2).status().code() == StatusCode::kUnknownVersion);
  CHECK(reg.MemoryBytes() == 2 * MakeSnapshot(1)->MemoryBytes());

  // retain_seconds 0: the count alone.
  o.retain_seconds = 0;
  SnapshotRegistry count(o);
  for (uint64_t v = 1; v <= 4; ++v) count.Publish(MakeSnapshot(v));
  CHECK(Versions(count) == std::vector<uint64_t>{3, 4});
}

TEST_CASE("the registry's memory budget drops the least recently used extra versions first", "[snapshot]") {
  const size_t one = MakeSnapshot(1)->MemoryBytes();
  ManualClock clock;
  RetentionOptions o;
  o.retain = 1;
  o.retain_seconds = 60;
  o.max_bytes = 3 * one;  // room for three versions
  o.clock = clock.Fn();
  SnapshotRegistry reg(o);
  for (uint64_t v = 1; v <= 3; ++v) {
    reg.Publish(MakeSnapshot(v));
    clock.Advance(1);
  }
  REQUIRE(reg.Get(1).ok());  // 1 is now the most recently used
  clock.Advance(1);
  reg.Publish(MakeSnapshot(4));
  // Over budget by one: 2 is the least recently used.
  CHECK(Versions(reg) == std::vector<uint64_t>{1, 3, 4});
  CHECK(reg.MemoryBytes() == 3 * one);
  reg.Publish(MakeSnapshot(5));
  CHECK(Versions(reg) == std::vector<uint64_t>{1, 4, 5});

  // A budget below one snapshot: the newest is kept all the same.
  o.max_bytes = 0;
  SnapshotRegistry tiny(o);
  tiny.Publish(MakeSnapshot(1));
  tiny.Publish(MakeSnapshot(2));
  CHECK(Versions(tiny) == std::vector<uint64_t>{2});
  CHECK(tiny.Latest()->meta().version == 2);
}

TEST_CASE("a snapshot answers completion queries with the model's scores, its exclusions and probabilities",
          "[snapshot]") {
  // Large enough for the compact scan (ScanOptions' min_compact_rows).
  Vocabulary e, r;
  for (int i = 0; i < 3000; ++i) e.Add("e" + std::to_string(i));
  for (int i = 0; i < 7; ++i) r.Add("r" + std::to_string(i));
  ModelOptions o;
  o.dim = 16;
  o.reciprocal = true;
  auto m = Model::Create(o, e.size(), r.size(), 21);
  REQUIRE(m.ok());
  SnapshotMeta meta;
  meta.calibration.temperature = 0.5f;
  meta.calibration.relation_temperature = 2.0f;
  meta.calibration.score_scale = 0.5f;
  meta.calibration.score_bias = -1.0f;
  const Snapshot snap(meta, e, r, std::move(m).value());
  const Model& model = snap.model();

  std::vector<CompletionQuery> queries(5);
  queries[0].missing = Missing::kTail;
  queries[0].h = 5;
  queries[0].r = 2;
  queries[0].k = 7;
  for (uint32_t id = 0; id < model.num_entities(); id += 3) queries[0].excluded.push_back(id);
  queries[1].missing = Missing::kHead;
  queries[1].r = 1;
  queries[1].t = 40;
  queries[1].k = 5;
  queries[2].missing = Missing::kRelation;
  queries[2].h = 5;
  queries[2].t = 40;
  queries[2].k = 3;
  // Every candidate left listed: their probabilities sum to 1 (the excluded
  // ones are out of the normaliser).
  queries[3] = queries[0];
  queries[3].k = model.num_entities();
  queries[4] = queries[2];
  queries[4].excluded = {0, 2};
  queries[4].k = model.num_relations();
  std::vector<const CompletionQuery*> ptrs;
  for (const auto& q : queries) ptrs.push_back(&q);
  const auto answers = snap.Answer(ptrs);
  REQUIRE(answers.size() == 5);

  // Each answer is the full float32 scan's, ranked as TopK ranks it.
  std::vector<float> scores(model.num_entities());
  model.ScoreTails(5, 2, scores.data());
  std::vector<ScoredId> top =
      TopK(scores.data(), scores.size(), 7, [](uint32_t id) { return id % 3 == 0; });
  std::vector<float> kept = scores;
  for (uint32_t id : queries[0].excluded) kept[id] = -std::numeric_limits<float>::infinity();
  const double kept_lse = LogSumExp(kept.data(), kept.size(), 0.5f);
  REQUIRE(answers[0].size() == top.size());
  double tail_mass = 0;
  for (size_t i = 0; i < top.size(); ++i) {
    CHECK(answers[0][i].id == top[i].id);
    CHECK(answers[0][i].id % 3 != 0);
    CHECK(answers[0][i].score == top[i].score);
    CHECK(answers[0][i].confidence == Confidence(top[i].score));
    CHECK(answers[0][i].probability > 0);
    CHECK(answers[0][i].probability == Approx(SoftmaxProbability(top[i].score, 0.5f, kept_lse)).epsilon(1e-4));
    if (i > 0) CHECK(answers[0][i].probability <= answers[0][i - 1].probability);
    tail_mass += answers[0][i].probability;
  }
  CHECK(tail_mass <= 1.0 + 1e-5);
  double all_mass = 0;
  REQUIRE(answers[3].size() == model.num_entities() - queries[0].excluded.size());
  for (const RankedAnswer& a : answers[3]) all_mass += a.probability;
  CHECK(all_mass == Approx(1.0).epsilon(1e-4));
  double rel_kept_mass = 0;
  REQUIRE(answers[4].size() == model.num_relations() - 2);
  for (const RankedAnswer& a : answers[4]) {
    CHECK(a.id != 0);
    CHECK(a.id != 2);
    rel_kept_mass += a.probability;
  }
  CHECK(rel_kept_mass == Approx(1.0).epsilon(1e-5));
  model.ScoreHeads(1, 40, scores.data());
  top = TopK(scores.data(), scores.size(), 5);
  REQUIRE(answers[1].size() == top.size());
  for (size_t i = 0; i < top.size(); ++i) CHECK(answers[1][i].id == top[i].id);
  // Relations: every one scored, probabilities over all of them sum to 1.
  std::vector<float> rel(model.num_relations());
  model.ScoreRelations(5, 40, rel.data());
  top = TopK(rel.data(), rel.size(), 7);
  const double lse = LogSumExp(rel.data(), rel.size(), 2.0f);
  double rel_mass = 0;
  for (const ScoredId& s : top) rel_mass += SoftmaxProbability(s.score, 2.0f, lse);
  CHECK(rel_mass == Approx(1.0).epsilon(1e-5));
  REQUIRE(answers[2].size() == 3);
  for (size_t i = 0; i < 3; ++i) {
    CHECK(answers[2][i].id == top[i].id);
    CHECK(answers[2][i].probability == SoftmaxProbability(top[i].score, 2.0f, lse));
  }

  // The score op's figures.
  const TripleScores ts = snap.ScoreTriple(Triple{5, 2, 9});
  CHECK(ts.score == model.Score(Triple{5, 2, 9}));
  CHECK(ts.head_score == model.ScoreHead(Triple{5, 2, 9}));
  CHECK(ts.confidence == Confidence(ts.score));
  CHECK(ts.probability == PlattProbability(ts.score, meta.calibration));
}

TEST_CASE("a snapshot copied with its compact table answers as one built the plain way", "[snapshot]") {
  Vocabulary e, r;
  for (int i = 0; i < 3000; ++i) e.Add("e" + std::to_string(i));
  for (const char* n : {"atLocation", "hasMaterial"}) r.Add(n);
  ModelOptions o;
  o.dim = 40;
  o.reciprocal = true;
  auto m = Model::Create(o, e.size(), r.size(), 3);
  REQUIRE(m.ok());
  SnapshotMeta meta;
  meta.version = 9;
  auto plain = std::make_shared<const Snapshot>(meta, e, r, *m);
  auto copied = Snapshot::CopyOf(meta, e, r, *m);
  CHECK(copied->model() == plain->model());
  CHECK(copied->meta().num_entities == 3000);
  const CompactTable& a = plain->compact();
  const CompactTable& b = copied->compact();
  REQUIRE(a.rows() == b.rows());
  CHECK(std::memcmp(a.code_bytes(), b.code_bytes(), a.code_byte_count()) == 0);
  for (size_t i = 0; i < a.rows(); ++i) REQUIRE(a.row(i).residual == b.row(i).residual);
  // The same answers, head and tail queries, on the compact path (3,000 rows).
  for (uint32_t h = 0; h < 50; ++h) {
    CompletionQuery tail{Missing::kTail, h, h % 2, 0, 10, {}};
    CompletionQuery head{Missing::kHead, 0, h % 2, h, 10, {}};
    const CompletionQuery* qs[] = {&tail, &head};
    const auto x = plain->Answer(qs), y = copied->Answer(qs);
    REQUIRE(x.size() == 2);
    for (size_t q = 0; q < 2; ++q) {
      REQUIRE(x[q].size() == y[q].size());
      for (size_t k = 0; k < x[q].size(); ++k) {
        CHECK(x[q][k].id == y[q][k].id);
        CHECK(x[q][k].score == y[q][k].score);
        CHECK(x[q][k].probability == y[q][k].probability);
      }
    }
  }
}

TEST_CASE("a snapshot copied into a retired one's memory equals a fresh copy", "[snapshot]") {
  auto vocab = [](int n) {
    Vocabulary v;
    for (int i = 0; i < n; ++i) v.Add("e" + std::to_string(i));
    return v;
  };
  Vocabulary r;
  r.Add("atLocation");
  ModelOptions o;
  o.dim = 40;
  o.reciprocal = true;
  auto check_copy = [&](const std::shared_ptr<const Snapshot>& copy, const Model& model) {
    CHECK(copy->model() == model);
    testing::CheckSameCompactTable(copy->compact(), CompactTable::Build(model));
  };
  auto make_model = [&](size_t n, uint64_t seed) {
    auto m = Model::Create(o, n, 1, seed);
    REQUIRE(m.ok());
    return std::move(m).value();
  };
  SnapshotMeta meta;
  meta.version = 1;
  const Model first = make_model(3000, 3);
  auto copy = Snapshot::CopyOf(meta, vocab(3000), r, first);
  check_copy(copy, first);
  const float* memory = copy->model().entity_table();
  copy.reset();
  CHECK(Snapshot::SpareTableBytes() >= 3000 * 40 * sizeof(float));
  // A smaller model fits the retired memory: copied into it, with nothing of
  // the old rows left.
  const Model second = make_model(2800, 4);
  copy = Snapshot::CopyOf(meta, vocab(2800), r, second);
  CHECK(copy->model().entity_table() == memory);
  CHECK(Snapshot::SpareTableBytes() == 0);
  check_copy(copy, second);
  // A larger one gets fresh memory, and the same copy.
  const Model third = make_model(3500, 5);
  auto copy3 = Snapshot::CopyOf(meta, vocab(3500), r, third);
  check_copy(copy3, third);
  const float* memory3 = copy3->model().entity_table();
  // The spare keeps the larger of two retired tables.
  copy.reset();
  copy3.reset();
  CHECK(Snapshot::SpareTableBytes() >= 3500 * 40 * sizeof(float));
  // The same model with a few rows changed and 100 more: the unchanged rows
  // keep the retired copy and its codes, and the copy is still exact.
  Model fourth = third;
  fourth.Resize(3600, 1, 6);
  for (EntityId e : {0u, 1u, 63u, 64u, 1000u, 3499u}) fourth.entity(e)[e % 40] += 0.25f;
  // And a run of changed rows longer than one 64 KiB block (410 rows here).
  for (EntityId e = 1500; e < 2400; ++e) fourth.entity(e)[0] -= 0.5f;
  copy = Snapshot::CopyOf(meta, vocab(3600), r, fourth);
  CHECK(copy->model().entity_table() == memory3);
  check_copy(copy, fourth);
  // A smaller model whose rows are the first 3,000 of that one, one changed:
  // rows kept below its size, the rest of the old table padding.
  Model fifth = make_model(3000, 7);
  std::copy_n(fourth.entity(0), 3000 * 40, fifth.entity(0));
  fifth.entity(2999)[1] += 1.0f;
  copy.reset();  // the spare is now fourth's copy
  copy = Snapshot::CopyOf(meta, vocab(3000), r, fifth);
  CHECK(copy->model().entity_table() == memory3);
  check_copy(copy, fifth);
}
