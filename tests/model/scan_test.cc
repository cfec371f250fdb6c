#include "robocse/scan.h"

#include <algorithm>
#include <atomic>
#include <catch2/catch.hpp>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstring>
#include <limits>
#include <random>
#include <thread>
#include <vector>

#include "model/compact_testing.h"
#include "robocse/model.h"

using namespace robocse;

namespace {

Model MakeModel(ModelKind kind, uint32_t dim, size_t ne, size_t nr, bool reciprocal, uint64_t seed) {
  ModelOptions o;
  o.kind = kind;
  o.dim = dim;
  o.init_scale = 0.5f;
  o.reciprocal = reciprocal;
  auto m = Model::Create(o, ne, nr, seed);
  REQUIRE(m.ok());
  return std::move(m).value();
}

// A query of random head, tail and relation (drawn in that order); the
// caller sets the side, k and any exclusion.
EntityQuery RandomQuery(std::mt19937_64* rng, size_t entities, size_t relations) {
  EntityQuery q;
  q.h = static_cast<EntityId>((*rng)() % entities);
  q.t = static_cast<EntityId>((*rng)() % entities);
  q.r = static_cast<RelationId>((*rng)() % relations);
  return q;
}

// Copies rows so that ties occur: every `every`-th row repeats an earlier
// one, and the first row is repeated `copies_of_first` times from the end.
void Duplicate(Model* m, size_t every, size_t copies_of_first, std::mt19937_64* rng) {
  const size_t n = m->num_entities();
  const uint32_t d = m->dim();
  for (size_t e = every; e < n; e += every) {
    const size_t from = (*rng)() % e;
    std::memcpy(m->entity(static_cast<EntityId>(e)), m->entity(static_cast<EntityId>(from)), d * sizeof(float));
  }
  for (size_t i = 0; i < copies_of_first && i + 1 < n; ++i) {
    std::memcpy(m->entity(static_cast<EntityId>(n - 1 - i)), m->entity(0), d * sizeof(float));
  }
}

// The full float32 scan, as the service computed it before the compact scan.
std::vector<ScoredId> FullTop(const Model& m, const EntityQuery& q, double* lse) {
  std::vector<float> s(m.num_entities());
  if (q.head) {
    m.ScoreHeads(q.r, q.t, s.data());
  } else {
    m.ScoreTails(q.h, q.r, s.data());
  }
  auto top = TopK(s.data(), s.size(), q.k, q.exclude);
  *lse = LogSumExp(s.data(), s.size(), q.temperature);
  return top;
}

bool SameBits(const std::vector<ScoredId>& a, const std::vector<ScoredId>& b) {
  if (a.size() != b.size()) return false;
  for (size_t i = 0; i < a.size(); ++i) {
    if (a[i].id != b[i].id) return false;
    if (std::memcmp(&a[i].score, &b[i].score, sizeof(float)) != 0) return false;
  }
  return true;
}

std::string Show(const std::vector<ScoredId>& v) {
  std::string s;
  for (const auto& x : v) { char b[64]; std::snprintf(b, sizeof b, "%u:%a ", x.id, x.score); s += b; }
  return s;
}

ScanOptions AlwaysCompact() {
  ScanOptions o;
  o.min_compact_rows = 8;
  o.max_k_fraction = 1;
  return o;
}

}  // namespace

TEST_CASE("the compact scan's top k equals the full float32 scan's on random models with ties", "[scan]") {
  std::mt19937_64 rng(7);
  const ModelKind kinds[] = {ModelKind::kAnalogy, ModelKind::kDistMult, ModelKind::kComplEx};
  size_t checked = 0, compact_used = 0, rescored = 0, rows = 0;
  for (const ModelKind kind : kinds) {
    for (const bool reciprocal : {false, true}) {
      for (const uint32_t dim : {2u, 8u, 34u, 200u}) {
        for (const size_t n : {40ul, 700ul, 3000ul}) {
          Model m = MakeModel(kind, dim, n, 5, reciprocal, rng());
          Duplicate(&m, 5, n / 10, &rng);
          const CompactTable table = CompactTable::Build(m);
          REQUIRE(table.rows() == n);
          std::vector<EntityQuery> queries;
          for (int i = 0; i < 12; ++i) {
            EntityQuery q = RandomQuery(&rng, n, 5);
            q.head = i % 2 == 1;
            const size_t ks[] = {1, 3, 10, 40};
            q.k = ks[i % 4];
            q.temperature = i % 3 == 0 ? 0.5f : 1.0f;
            if (i % 3 == 2) {
              const uint64_t salt = rng();
              q.exclude = [salt](uint32_t id) { return (id * 2654435761u + salt) % 3 == 0; };
            }
            queries.push_back(q);
          }
          // Tie-heavy queries: the head is the row copied n / 10 times.
          EntityQuery tie;
          tie.h = 0;
          tie.r = 1;
          tie.k = 10;
          queries.push_back(tie);
          std::vector<EntityAnswer> answers(queries.size());
          AnswerEntityQueries(m, table, queries, answers, AlwaysCompact());
          for (size_t i = 0; i < queries.size(); ++i) {
            double lse = 0;
            const auto full = FullTop(m, queries[i], &lse);
            INFO("kind " << static_cast<int>(kind) << " reciprocal " << reciprocal << " dim " << dim << " n " << n
                         << " query " << i << " head " << queries[i].head << " k " << queries[i].k);
            INFO("compact " << Show(answers[i].top) << " full " << Show(full) << " rescored " << answers[i].rescored);
            REQUIRE(SameBits(answers[i].top, full));
            // The normalizer mixes exact and compact scores: close, not equal.
            REQUIRE(std::fabs(answers[i].log_normalizer - lse) <= 0.05 * std::max(1.0, std::fabs(lse)));
            ++checked;
            compact_used += answers[i].compact;
            rescored += answers[i].rescored;
            rows += n;
          }
        }
      }
    }
  }
  CHECK(compact_used == checked);
  // The point of the scan: most rows are never scored from float32.
  CHECK(static_cast<double>(rescored) < 0.25 * static_cast<double>(rows));
}

TEST_CASE("a batched answer equals the same query answered alone, bit for bit", "[scan]") {
  std::mt19937_64 rng(11);
  Model m = MakeModel(ModelKind::kAnalogy, 64, 2500, 4, true, 3);
  Duplicate(&m, 7, 30, &rng);
  const CompactTable table = CompactTable::Build(m);
  std::vector<EntityQuery> queries;
  for (int i = 0; i < 17; ++i) {
    EntityQuery q = RandomQuery(&rng, 2500, 4);
    q.head = i % 3 == 0;
    q.k = 1 + i % 12;
    if (i % 4 == 1) q.exclude = [](uint32_t id) { return id % 2 == 0; };
    queries.push_back(q);
  }
  // Batches of every size the scan groups queries by (four at a time, and
  // one, two or three left over).
  for (const size_t size : {size_t{2}, size_t{3}, size_t{6}, queries.size()}) {
    std::vector<EntityAnswer> batch(size);
    AnswerEntityQueries(m, table, std::span<const EntityQuery>(queries.data(), size), batch);
    for (size_t i = 0; i < size; ++i) {
      std::vector<EntityAnswer> alone(1);
      AnswerEntityQueries(m, table, std::span<const EntityQuery>(&queries[i], 1), alone);
      INFO("batch of " << size << ", query " << i << " batch " << Show(batch[i].top) << " alone "
                       << Show(alone[0].top));
      CHECK(batch[i].compact);
      REQUIRE(SameBits(batch[i].top, alone[0].top));
      REQUIRE(std::memcmp(&batch[i].log_normalizer, &alone[0].log_normalizer, sizeof(double)) == 0);
      REQUIRE(batch[i].rescored == alone[0].rescored);
    }
  }
}

TEST_CASE("rows with non-finite values are always re-scored, so they rank as in the full scan", "[scan]") {
  Model m = MakeModel(ModelKind::kAnalogy, 16, 600, 2, false, 5);
  const float inf = std::numeric_limits<float>::infinity();
  m.entity(3)[0] = std::numeric_limits<float>::quiet_NaN();
  m.entity(9)[4] = inf;
  m.entity(10)[5] = -inf;
  const CompactTable table = CompactTable::Build(m);
  CHECK(std::isinf(table.row(3).residual));
  CHECK(std::isinf(table.row(9).norm));
  CHECK(std::isfinite(table.row(4).residual));
  for (const bool head : {false, true}) {
    for (const EntityId known : {EntityId{1}, EntityId{9}}) {
      EntityQuery q;
      q.head = head;
      q.h = known;
      q.t = known;
      q.r = 1;
      q.k = 20;
      std::vector<EntityAnswer> a(1);
      AnswerEntityQueries(m, table, std::span<const EntityQuery>(&q, 1), a, AlwaysCompact());
      double lse = 0;
      const auto full = FullTop(m, q, &lse);
      INFO("head " << head << " known " << known);
      REQUIRE(SameBits(a[0].top, full));
    }
  }
}

TEST_CASE("a query of a zero vector ties every row and keeps the smallest ids", "[scan]") {
  Model m = MakeModel(ModelKind::kDistMult, 32, 900, 2, false, 9);
  std::fill(m.entity(0), m.entity(0) + 32, 0.0f);
  const CompactTable table = CompactTable::Build(m);
  EntityQuery q;
  q.h = 0;
  q.r = 0;
  q.k = 5;
  q.exclude = [](uint32_t id) { return id == 1 || id == 3; };
  std::vector<EntityAnswer> a(1);
  AnswerEntityQueries(m, table, std::span<const EntityQuery>(&q, 1), a, AlwaysCompact());
  REQUIRE(a[0].top.size() == 5);
  const uint32_t want[] = {0, 2, 4, 5, 6};
  for (size_t i = 0; i < 5; ++i) {
    CHECK(a[0].top[i].id == want[i]);
    CHECK(a[0].top[i].score == 0.0f);
  }
}

TEST_CASE("small tables and large k are scored whole; the compact table costs about a quarter of the floats",
          "[scan]") {
  Model m = MakeModel(ModelKind::kAnalogy, 200, 3000, 3, false, 1);
  const CompactTable table = CompactTable::Build(m);
  // 200 code bytes and 12 bytes of terms per row (rows padded to 64).
  CHECK(table.stride() == 200);
  CHECK(CompactTable::PaddedRows(3000) == 3008);
  CHECK(table.MemoryBytes() == 3008 * (200 + 12) + 64);
  EntityQuery q;
  q.h = 4;
  q.r = 2;
  q.k = 10;
  std::vector<EntityAnswer> a(1);
  AnswerEntityQueries(m, table, std::span<const EntityQuery>(&q, 1), a);  // defaults: compact at 3000 rows
  CHECK(a[0].compact);
  CHECK(a[0].rescored < 300);
  q.k = 1000;  // above rows / 16
  AnswerEntityQueries(m, table, std::span<const EntityQuery>(&q, 1), a);
  CHECK_FALSE(a[0].compact);
  CHECK(a[0].rescored == 3000);
  double lse = 0;
  CHECK(SameBits(a[0].top, FullTop(m, q, &lse)));
  CHECK(a[0].log_normalizer == lse);
  // A table that is not the model's (a different row count) is never used.
  const CompactTable other = CompactTable::Build(m.entity_table(), 2999, 200);
  q.k = 10;
  AnswerEntityQueries(m, other, std::span<const EntityQuery>(&q, 1), a);
  CHECK_FALSE(a[0].compact);
}

TEST_CASE("each compact row's residual and norm bound its real ones, for tiny, huge and zero rows too", "[scan]") {
  for (const uint32_t dim : {3u, 8u, 34u, 200u}) {
    Model m = MakeModel(ModelKind::kDistMult, dim, 64, 1, false, dim);
    std::mt19937_64 rng(dim);
    std::normal_distribution<float> g(0.0f, 1.0f);
    const float scales[] = {1.0f, 1e-35f, 1e-20f, 3e28f, 0.0f, 1e-3f, 1e-37f};
    for (size_t e = 0; e < 64; ++e) {
      const float s = scales[e % 7];
      for (uint32_t i = 0; i < dim; ++i) m.entity(static_cast<EntityId>(e))[i] = s * g(rng);
    }
    m.entity(63)[dim - 1] = std::numeric_limits<float>::quiet_NaN();  // in the tail of a row of 34 or 3
    const CompactTable t = CompactTable::Build(m);
    for (size_t e = 0; e < 64; ++e) {
      INFO("dim " << dim << " row " << e);
      const float* v = m.entity(static_cast<EntityId>(e));
      const CompactTable::Row row = t.row(e);
      if (e == 63) {
        CHECK(std::isinf(row.residual));
        continue;
      }
      long double residual2 = 0, norm2 = 0;
      for (uint32_t i = 0; i < dim; ++i) {
        const int code = static_cast<int>(t.code(e, i)) - 128;
        CHECK(code >= -127);
        CHECK(code <= 127);
        const long double r = static_cast<long double>(v[i]) - static_cast<long double>(row.scale) * code;
        residual2 += r * r;
        norm2 += static_cast<long double>(v[i]) * v[i];
      }
      CHECK(std::sqrt(residual2) <= static_cast<long double>(row.residual));
      CHECK(std::sqrt(norm2) <= static_cast<long double>(row.norm));
      // The codes carry the row: the residual is a small part of the norm
      // (rows under about 1e-36 are coded as zeros).
      if (norm2 > 1e-70L) CHECK(static_cast<long double>(row.residual) <= 0.05L * std::sqrt(norm2) + 1e-37L);
    }
  }
}

TEST_CASE("a compact table filled in blocks, in any order, equals one built whole", "[scan]") {
  for (const uint32_t dim : {6u, 34u, 200u}) {
    INFO("dim " << dim);
    Model m = MakeModel(ModelKind::kAnalogy, dim, 1000, 3, false, dim);
    m.entity(500)[dim / 2] = std::numeric_limits<float>::quiet_NaN();  // its codes are 0 whatever was there
    const CompactTable whole = CompactTable::Build(m);
    CompactTable pieces = CompactTable::Start(m.num_entities(), dim);
    // Blocks of 37 rows, last block first.
    std::vector<size_t> firsts;
    for (size_t first = 0; first < m.num_entities(); first += 37) firsts.push_back(first);
    for (auto it = firsts.rbegin(); it != firsts.rend(); ++it) {
      const size_t rows = std::min<size_t>(37, m.num_entities() - *it);
      pieces.FillRows(*it, rows, m.entity(static_cast<EntityId>(*it)));
    }
    testing::CheckSameCompactTable(pieces, whole);
    // The memory of a larger table reused with its first rows kept: 990
    // rows end inside a tile, whose lanes past them are reset.
    CompactTable shrunk = CompactTable::Start(990, dim, std::move(pieces), true);
    testing::CheckSameCompactTable(shrunk, CompactTable::Build(m.entity_table(), 990, dim));
  }
}

TEST_CASE("a model copied by blocks equals its copy and shows every row once", "[scan]") {
  Model m = MakeModel(ModelKind::kAnalogy, 200, 1000, 4, true, 5);
  std::vector<int> seen(m.num_entities(), 0);
  Model copy = Model::CopyByBlocks(m, [&](size_t first, size_t rows, const float* copied) {
    for (size_t i = 0; i < rows; ++i) {
      ++seen[first + i];
      // The block handed over is the copy's, already filled.
      CHECK(std::memcmp(copied + i * m.dim(), m.entity(static_cast<EntityId>(first + i)), m.dim() * sizeof(float)) == 0);
    }
  });
  CHECK(copy == m);
  CHECK(copy.reciprocal());
  CHECK(std::memcmp(copy.inverse_relation_table(), m.inverse_relation_table(), m.num_relations() * m.dim() * sizeof(float)) == 0);
  for (int s : seen) REQUIRE(s == 1);
}

TEST_CASE("a scan split with a helper thread answers as the unsplit scan, bit for bit", "[scan]") {
  std::mt19937_64 rng(23);
  Model m = MakeModel(ModelKind::kAnalogy, 40, 3001, 3, true, 8);
  Duplicate(&m, 5, 40, &rng);  // ties across the two halves
  const CompactTable table = CompactTable::Build(m);
  ScanHelper helper;
  ScanOptions split;
  split.helper = &helper;
  split.min_split_rows = 256;
  split.max_split_queries = 64;
  std::vector<EntityQuery> queries;
  for (int i = 0; i < 40; ++i) {
    EntityQuery q = RandomQuery(&rng, 3001, 3);
    q.head = i % 2 == 0;
    q.k = 1 + static_cast<size_t>(i % 20);
    queries.push_back(q);
  }
  // Alone and as one batch.
  for (size_t i = 0; i <= queries.size(); ++i) {
    std::span<const EntityQuery> qs = i < queries.size() ? std::span<const EntityQuery>(&queries[i], 1)
                                                          : std::span<const EntityQuery>(queries);
    std::vector<EntityAnswer> plain(qs.size()), helped(qs.size());
    AnswerEntityQueries(m, table, qs, plain);
    const uint64_t before = helper.helped();
    AnswerEntityQueries(m, table, qs, helped, split);
    CHECK(helper.helped() == before + 1);
    for (size_t j = 0; j < qs.size(); ++j) {
      INFO("query " << (i < queries.size() ? i : j) << " plain " << Show(plain[j].top) << " split " << Show(helped[j].top));
      REQUIRE(helped[j].compact);
      REQUIRE(SameBits(helped[j].top, plain[j].top));
      REQUIRE(std::memcmp(&helped[j].log_normalizer, &plain[j].log_normalizer, sizeof(double)) == 0);
      REQUIRE(helped[j].rescored == plain[j].rescored);
    }
  }
  // A query with an exclusion is never split (`exclude` is the caller's
  // thread's), and answers as before.
  EntityQuery q = queries[3];
  q.exclude = [](uint32_t id) { return id % 3 == 0; };
  std::vector<EntityAnswer> plain(1), helped(1);
  AnswerEntityQueries(m, table, std::span<const EntityQuery>(&q, 1), plain);
  const uint64_t before = helper.helped();
  AnswerEntityQueries(m, table, std::span<const EntityQuery>(&q, 1), helped, split);
  CHECK(helper.helped() == before);
  CHECK(SameBits(helped[0].top, plain[0].top));
}

TEST_CASE("a scan helper splits only a lone scan", "[scan]") {
  ScanHelper helper;
  std::atomic<int> ran{0};
  helper.Enter();
  helper.Enter();  // two scans under way: no help
  CHECK_FALSE(helper.TryStart([&] { ++ran; }));
  helper.Leave();
  // Alone again, but scans overlapped just now: none is split for 0.1 s.
  CHECK_FALSE(helper.TryStart([&] { ++ran; }));
  std::this_thread::sleep_for(std::chrono::milliseconds(150));
  std::atomic<bool> begun{false}, release{false};
  REQUIRE(helper.TryStart([&] {
    begun = true;
    while (!release) std::this_thread::yield();
    ++ran;
  }));
  CHECK_FALSE(helper.TryStart([&] { ++ran; }));  // busy with the first
  while (!begun) std::this_thread::yield();
  release = true;
  helper.Wait();  // begun: waits for it to end
  CHECK(ran == 1);
  CHECK(helper.helped() == 1);
  helper.Leave();
  // After Wait the task has ended or was withdrawn (not begun yet): it
  // never runs later.
  helper.Enter();
  std::this_thread::sleep_for(std::chrono::milliseconds(150));
  begun = false;
  REQUIRE(helper.TryStart([&] {
    begun = true;
    ++ran;
  }));
  helper.Wait();
  helper.Leave();
  CHECK(ran == (begun ? 2 : 1));  // either it began before Wait (and ran) or it never runs
  std::this_thread::sleep_for(std::chrono::milliseconds(50));
  CHECK(ran == (begun ? 2 : 1));
  CHECK(helper.helped() == 2);
}
