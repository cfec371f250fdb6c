#include "robocse/store.h"

#include <rocksdb/db.h>

#include <catch2/catch.hpp>
#include <algorithm>
#include <atomic>
#include <chrono>
#include <filesystem>
#include <fstream>
#include <map>
#include <set>
#include <thread>

#include "store/encoding.h"
#include "store/weighted_sampler.h"
#include "store/test_util.h"

using namespace robocse;
using robocse::testing::MakeBatch;
using robocse::testing::Num;
using robocse::testing::TempDir;

namespace {

std::unique_ptr<Store> OpenOrDie(const std::string& dir, StoreOptions o = {}) {
  auto s = Store::Open(dir, o);
  INFO(s.status().ToString());
  REQUIRE(s.ok());
  return std::move(s).value();
}

Triple T(const Store& s, const std::string& h, const std::string& r, const std::string& t) {
  return Triple{s.FindEntity(h).value(), s.FindRelation(r).value(), s.FindEntity(t).value()};
}

std::vector<std::string> KnownAnswers(const Store& s, AnswerSlot missing, std::string_view a, std::string_view b) {
  std::vector<std::string> out;
  s.ForEachKnownAnswer(missing, a, b, [&](std::string_view name) { out.emplace_back(name); });
  return out;
}

}  // namespace

TEST_CASE("Store gives dense ids and seqs and keeps them across reopen") {
  TempDir tmp("store_basic");
  {
    auto s = OpenOrDie(tmp.db());
    CHECK(s->last_seq() == 0);
    CHECK(s->num_entities() == 0);
    auto r = s->Observe(MakeBatch({{"mug", "in", "kitchen"}, {"plate", "in", "kitchen"}, {"mug", "in", "kitchen"}},
                                  "house1", "robot-a", "", 1000));
    REQUIRE(r.ok());
    CHECK(r->accepted == 3);
    CHECK(r->first_seq == 1);
    CHECK(r->last_seq == 3);
    CHECK_FALSE(r->duplicate);
    CHECK(s->FindEntity("mug") == 0u);
    CHECK(s->FindEntity("kitchen") == 1u);
    CHECK(s->FindEntity("plate") == 2u);
    CHECK(s->FindRelation("in") == 0u);
    CHECK(s->FindEnv("house1") == 0u);
    CHECK_FALSE(s->FindEntity("spoon").has_value());
    CHECK(s->last_seq() == 3);
    CHECK(s->Count(T(*s, "mug", "in", "kitchen")) == 2);
    CHECK(s->Count(T(*s, "plate", "in", "kitchen")) == 1);
    CHECK(s->IsKnown(T(*s, "plate", "in", "kitchen")));
    CHECK_FALSE(s->IsKnown(T(*s, "kitchen", "in", "mug")));
    auto r2 = s->Observe(MakeBatch({{"spoon", "on", "table"}}));
    REQUIRE(r2.ok());
    CHECK(r2->first_seq == 4);
    CHECK(r2->last_seq == 4);
    CHECK(s->num_entities() == 5);
    CHECK(s->num_relations() == 2);
    CHECK(s->num_unique_triples() == 3);
    CHECK(s->Verify().ok());
  }
  auto s = OpenOrDie(tmp.db());
  CHECK(s->last_seq() == 4);
  CHECK(s->Entities().names() == std::vector<std::string>{"mug", "kitchen", "plate", "spoon", "table"});
  CHECK(s->Relations().names() == std::vector<std::string>{"in", "on"});
  CHECK(s->Envs().names() == std::vector<std::string>{"house1"});
  CHECK(s->Sources().names() == std::vector<std::string>{"robot-a"});
  CHECK(s->Count(T(*s, "mug", "in", "kitchen")) == 2);
  CHECK(s->num_unique_triples() == 3);
  auto r3 = s->Observe(MakeBatch({{"fork", "on", "table"}}));
  REQUIRE(r3.ok());
  CHECK(r3->first_seq == 5);
  CHECK(s->FindEntity("fork") == 5u);
  CHECK(s->Verify().ok());
  {
    // A prefix extended to the whole vocabulary, and an empty one.
    Vocabulary e, r;
    e.Add("mug");
    e.Add("kitchen");
    s->ExtendEntities(&e);
    s->ExtendRelations(&r);
    CHECK(e == s->Entities());
    CHECK(e.size() == 6);
    CHECK(e.Find("fork") == 5u);
    CHECK(r.names() == std::vector<std::string>{"in", "on"});
    s->ExtendEntities(&e);  // nothing new: unchanged
    CHECK(e.size() == 6);
  }

  std::vector<LoggedObservation> log;
  REQUIRE(s->ReadLog(1, 100, &log).ok());
  REQUIRE(log.size() == 5);
  CHECK(log[0].seq == 1);
  CHECK(log[0].triple == T(*s, "mug", "in", "kitchen"));
  CHECK(log[0].env == 0);
  CHECK(log[0].source == 0);
  CHECK(log[0].time_unix_ms == 1000);
  CHECK(log[3].env == kNoEnv);
  CHECK(log[3].source == kNoSource);
  CHECK(log[4].triple == T(*s, "fork", "on", "table"));
  REQUIRE(s->ReadLog(2, 2, &log).ok());
  REQUIRE(log.size() == 2);
  CHECK(log[0].seq == 2);
  CHECK(log[1].seq == 3);
  REQUIRE(s->ReadLog(6, 10, &log).ok());
  CHECK(log.empty());
  REQUIRE(s->ReadLog(0, 1, &log).ok());
  REQUIRE(log.size() == 1);
  CHECK(log[0].seq == 1);
}

TEST_CASE("Store refuses a batch with one bad name whole and writes nothing") {
  TempDir tmp("store_invalid");
  auto s = OpenOrDie(tmp.db());
  REQUIRE(s->Observe(MakeBatch({{"a", "r", "b"}})).ok());
  const std::vector<ObserveBatch> bad = {
      MakeBatch({{"new1", "r", "b"}, {"", "r", "b"}}),
      MakeBatch({{"new1", "r", "b"}, {std::string(kMaxNameBytes + 1, 'x'), "r", "b"}}),
      MakeBatch({{"new1", "r", "b"}, {"a", "bad\tname", "b"}}),
      MakeBatch({{"new1", "r", "b"}, {"a", "r", "nl\n"}}),
      MakeBatch({{"new1", "r", "b"}}, "env\x01"),
      MakeBatch({{"new1", "r", "b"}}, "", "\xff"),
      MakeBatch({{"new1", "r", "b"}}, "", "src", std::string("id\0", 3)),
      ObserveBatch{},
  };
  for (const auto& b : bad) {
    auto r = s->Observe(b);
    CHECK(r.status().code() == StatusCode::kInvalidArgument);
    CHECK_FALSE(r.status().message().empty());
  }
  auto r = s->Observe(MakeBatch({{"", "r", "b"}}));
  CHECK(r.status().message().find("triple 0 head") != std::string::npos);
  CHECK(s->last_seq() == 1);
  CHECK_FALSE(s->FindEntity("new1").has_value());
  CHECK(s->num_entities() == 2);
  CHECK(s->Envs().size() == 0);

  StoreOptions small;
  small.max_batch_triples = 2;
  s.reset();
  s = OpenOrDie(tmp.db(), small);
  CHECK(s->Observe(MakeBatch({{"a", "r", "b"}, {"a", "r", "b"}, {"a", "r", "b"}})).status().code() ==
        StatusCode::kTooLarge);
  CHECK(s->Observe(MakeBatch({{"a", "r", "b"}, {"a", "r", "b"}})).ok());
  CHECK(s->last_seq() == 3);
  CHECK(s->Verify().ok());
}

TEST_CASE("Store acknowledges a re-sent (source, batch_id) with its original seqs") {
  TempDir tmp("store_dedup");
  Seq first = 0, last = 0;
  {
    auto s = OpenOrDie(tmp.db());
    REQUIRE(s->Observe(MakeBatch({{"x", "r", "y"}})).ok());
    auto a = s->Observe(MakeBatch({{"a", "r", "b"}, {"b", "r", "c"}}, "", "robot", "batch-7"));
    REQUIRE(a.ok());
    CHECK_FALSE(a->duplicate);
    first = a->first_seq;
    last = a->last_seq;
    auto again = s->Observe(MakeBatch({{"a", "r", "b"}, {"b", "r", "c"}}, "", "robot", "batch-7"));
    REQUIRE(again.ok());
    CHECK(again->duplicate);
    CHECK(again->first_seq == first);
    CHECK(again->last_seq == last);
    CHECK(again->accepted == 2);
    CHECK(s->last_seq() == 3);
    // Same batch_id from another source is another batch.
    auto other = s->Observe(MakeBatch({{"a", "r", "b"}}, "", "robot2", "batch-7"));
    REQUIRE(other.ok());
    CHECK_FALSE(other->duplicate);
    CHECK(other->first_seq == 4);
    // Without batch_id there is no deduplication.
    REQUIRE(s->Observe(MakeBatch({{"a", "r", "b"}}, "", "robot")).ok());
    REQUIRE(s->Observe(MakeBatch({{"a", "r", "b"}}, "", "robot")).ok());
    CHECK(s->last_seq() == 6);
    CHECK(s->Count(T(*s, "a", "r", "b")) == 4);
    CHECK(s->Stats().duplicates == 1);
  }
  auto s = OpenOrDie(tmp.db());
  auto again = s->Observe(MakeBatch({{"a", "r", "b"}, {"b", "r", "c"}}, "", "robot", "batch-7"));
  REQUIRE(again.ok());
  CHECK(again->duplicate);
  CHECK(again->first_seq == first);
  CHECK(again->last_seq == last);
  CHECK(s->last_seq() == 6);
  CHECK(s->Verify().ok());
}

TEST_CASE("Store applies a replicated log's messages once: stream seqs, ObserveMany, FindBatch") {
  TempDir tmp("store_stream");
  {
    auto s = OpenOrDie(tmp.db());
    CHECK(s->stream_seq() == 0);
    std::vector<ObserveBatch> batches = {MakeBatch({{"a", "r", "b"}}, "", "robot", "m1"),
                                         MakeBatch({{"", "r", "b"}}, "", "robot", "m2"),  // refused
                                         MakeBatch({{"b", "r", "c"}, {"c", "r", "d"}}, "", "robot", "m3"),
                                         MakeBatch({{"a", "r", "b"}}, "", "robot", "m1")};  // a duplicate
    for (size_t i = 0; i < batches.size(); ++i) batches[i].stream_seq = 10 + i;
    auto results = s->ObserveMany(batches);
    REQUIRE(results.size() == 4);
    REQUIRE(results[0].ok());
    CHECK(results[0]->first_seq == 1);
    CHECK(results[1].status().code() == StatusCode::kInvalidArgument);
    REQUIRE(results[2].ok());
    CHECK(results[2]->first_seq == 2);
    CHECK(results[2]->last_seq == 3);
    REQUIRE(results[3].ok());
    CHECK(results[3]->duplicate);
    CHECK(results[3]->last_seq == 1);
    // The duplicate's message counts as applied; the refused one does not.
    CHECK(s->stream_seq() == 13);
    CHECK(s->last_seq() == 3);
    // A refused message is noted on its own; a lower seq changes nothing.
    REQUIRE(s->NoteStreamSeq(14).ok());
    REQUIRE(s->NoteStreamSeq(12).ok());
    CHECK(s->stream_seq() == 14);
    auto found = s->FindBatch("robot", "m3");
    REQUIRE(found.ok());
    REQUIRE(found->has_value());
    CHECK((*found)->first_seq == 2);
    CHECK((*found)->accepted == 2);
    CHECK((*found)->duplicate);
    auto none = s->FindBatch("robot", "m9");
    REQUIRE(none.ok());
    CHECK_FALSE(none->has_value());
    // A duplicate alone still moves the stream seq.
    ObserveBatch dup = MakeBatch({{"a", "r", "b"}}, "", "robot", "m1");
    dup.stream_seq = 15;
    REQUIRE(s->Observe(dup).ok());
    CHECK(s->stream_seq() == 15);
    CHECK(s->last_seq() == 3);
  }
  auto s = OpenOrDie(tmp.db());
  CHECK(s->stream_seq() == 15);  // durable
  CHECK(s->last_seq() == 3);
  CHECK(s->Verify().ok());
}

TEST_CASE("Store prunes (source, batch_id) records past the dedup window, by age and by count") {
  TempDir tmp("store_dedup_window");
  auto now_ms = std::make_shared<std::atomic<int64_t>>(1'700'000'000'000);
  StoreOptions o;
  o.clock_unix_ms = [now_ms] { return now_ms->load(); };
  o.dedup_prune_every_seconds = 0;  // no background pass: PruneDedup only
  auto batch = [](const std::string& id, int n) {
    ObserveBatch b = MakeBatch({}, "", "robot", id);
    for (int i = 0; i < n; ++i) b.triples.push_back({"e" + std::to_string(i), "r", "e" + std::to_string(i + 1)});
    return b;
  };
  SECTION("by age") {
    o.dedup_window_seconds = 10;
    o.dedup_window_observations = 0;
    auto s = OpenOrDie(tmp.db(), o);
    REQUIRE(s->Observe(batch("b1", 2)).ok());
    *now_ms += 5'000;
    REQUIRE(s->Observe(batch("b2", 2)).ok());
    *now_ms += 4'000;  // b1 is 9 s old: inside the window
    CHECK(s->PruneDedup().value() == 0);
    CHECK(s->Observe(batch("b1", 2))->duplicate);
    *now_ms += 2'000;  // b1 11 s, b2 6 s
    CHECK(s->PruneDedup().value() == 1);
    CHECK(s->Stats().dedup_pruned == 1);
    CHECK(s->Observe(batch("b2", 2))->duplicate);
    // Past the window the same batch is new observations.
    auto again = s->Observe(batch("b1", 2));
    REQUIRE(again.ok());
    CHECK_FALSE(again->duplicate);
    CHECK(again->first_seq == 5);
    CHECK(s->last_seq() == 6);
    CHECK(s->Verify().ok());
  }
  SECTION("by count") {
    o.dedup_window_seconds = 0;
    o.dedup_window_observations = 10;
    auto s = OpenOrDie(tmp.db(), o);
    for (int i = 1; i <= 5; ++i) REQUIRE(s->Observe(batch("b" + std::to_string(i), 3)).ok());
    // 15 observations: b1 (1-3) has 12 after it, b2 (4-6) 9, so only b1 goes.
    CHECK(s->PruneDedup().value() == 1);
    CHECK(s->Observe(batch("b2", 3))->duplicate);
    CHECK_FALSE(s->Observe(batch("b1", 3))->duplicate);
    CHECK(s->Verify().ok());
  }
  SECTION("no bound keeps every record") {
    o.dedup_window_seconds = 0;
    o.dedup_window_observations = 0;
    auto s = OpenOrDie(tmp.db(), o);
    REQUIRE(s->Observe(batch("b1", 2)).ok());
    *now_ms += 1'000'000'000;
    CHECK(s->PruneDedup().value() == 0);
    CHECK(s->Observe(batch("b1", 2))->duplicate);
  }
}

TEST_CASE("Store's background pass prunes the dedup window on its own") {
  TempDir tmp("store_dedup_pruner");
  StoreOptions o;
  o.dedup_window_seconds = 0;
  o.dedup_window_observations = 1;
  o.dedup_prune_every_seconds = 0.05;
  auto s = OpenOrDie(tmp.db(), o);
  REQUIRE(s->Observe(MakeBatch({{"a", "r", "b"}}, "", "robot", "old")).ok());
  REQUIRE(s->Observe(MakeBatch({{"a", "r", "c"}}, "", "robot", "new")).ok());
  for (int i = 0; i < 400 && s->Stats().dedup_pruned == 0; ++i) {
    std::this_thread::sleep_for(std::chrono::milliseconds(10));
  }
  CHECK(s->Stats().dedup_pruned == 1);
  CHECK_FALSE(s->Observe(MakeBatch({{"a", "r", "b"}}, "", "robot", "old"))->duplicate);
}

TEST_CASE("Store folds log records past the retention horizon into the counts, by count and by age") {
  TempDir tmp("store_retention");
  auto now_ms = std::make_shared<std::atomic<int64_t>>(1'700'000'000'000);
  StoreOptions o;
  o.clock_unix_ms = [now_ms] { return now_ms->load(); };
  o.retention_every_seconds = 0;  // no background pass: Fold only
  o.retention_mark_seconds = 1;
  // Observations of two triples, alternating; pairs of them in env "kitchen".
  auto batch = [](int i) {
    return MakeBatch({{"mug", "atLocation", i % 2 ? "kitchen" : "sink"}}, i % 4 < 2 ? "kitchen" : "");
  };
  SECTION("by count, never past the trained-through seq") {
    o.retention_max_observations = 4;
    o.retention_max_age_seconds = 0;
    {
      auto s = OpenOrDie(tmp.db(), o);
      for (int i = 0; i < 10; ++i) REQUIRE(s->Observe(batch(i)).ok());
      CHECK(s->Fold().value() == 0);  // nothing trained yet: everything stays
      CHECK(s->log_start_seq() == 1);
      REQUIRE(s->SetTrainedThroughSeq(3).ok());
      CHECK(s->Fold().value() == 3);
      CHECK(s->log_start_seq() == 4);
      REQUIRE(s->SetTrainedThroughSeq(10).ok());
      CHECK(s->Fold().value() == 3);  // the 4 newest stay
      CHECK(s->Fold().value() == 0);
      CHECK(s->log_start_seq() == 7);
      const StoreStats st = s->Stats();
      CHECK(st.log_start_seq == 7);
      CHECK(st.log_records == 4);
      CHECK(st.folds == 2);
      CHECK(st.observations == 10);
      // The counts keep every observation; replay samples from them.
      CHECK(s->Count(T(*s, "mug", "atLocation", "kitchen")) == 5);
      CHECK(s->Count(T(*s, "mug", "atLocation", "sink")) == 5);
      auto env = s->EnvTripleCounts("kitchen");
      REQUIRE(env.ok());
      uint64_t in_env = 0;
      for (const auto& [t, c] : *env) in_env += c;
      CHECK(in_env == 6);  // i % 4 < 2: i = 0, 1, 4, 5, 8, 9
      // A read below the start begins at the start.
      std::vector<LoggedObservation> log;
      REQUIRE(s->ReadLog(1, 100, &log).ok());
      REQUIRE(log.size() == 4);
      CHECK(log.front().seq == 7);
      REQUIRE(s->ReadLog(8, 2, &log).ok());
      REQUIRE(log.size() == 2);
      CHECK(log.front().seq == 8);
      CHECK(s->Verify().ok());
      // New observations keep their dense seqs.
      auto r = s->Observe(batch(10));
      REQUIRE(r.ok());
      CHECK(r->first_seq == 11);
    }
    // The start and the counts survive a reopen, and Verify still holds.
    o.verify_on_open = true;
    auto s = OpenOrDie(tmp.db(), o);
    CHECK(s->log_start_seq() == 7);
    CHECK(s->last_seq() == 11);
    CHECK(s->Count(T(*s, "mug", "atLocation", "sink")) == 6);
    CHECK(s->Verify().ok());
  }
  SECTION("by age: a record goes once a commit after it is older than the horizon") {
    o.retention_max_observations = 0;
    o.retention_max_age_seconds = 10;
    auto s = OpenOrDie(tmp.db(), o);
    for (int i = 0; i < 3; ++i) REQUIRE(s->Observe(batch(i)).ok());  // seqs 1-3 at t0
    *now_ms += 5'000;
    for (int i = 3; i < 6; ++i) REQUIRE(s->Observe(batch(i)).ok());  // 4-6 at t0 + 5 s
    REQUIRE(s->SetTrainedThroughSeq(6).ok());
    *now_ms += 10'000;  // t0 + 15 s: the commit at seq 4 is 10 s old, not more
    CHECK(s->Fold().value() == 0);
    *now_ms += 1'000;  // it is 11 s old: every record before it is too
    CHECK(s->Fold().value() == 3);
    CHECK(s->log_start_seq() == 4);
    *now_ms += 100'000;  // no commit after 4-6 to date them: they stay
    CHECK(s->Fold().value() == 0);
    REQUIRE(s->Observe(batch(6)).ok());  // seq 7
    REQUIRE(s->SetTrainedThroughSeq(7).ok());
    *now_ms += 11'000;
    CHECK(s->Fold().value() == 3);
    CHECK(s->log_start_seq() == 7);
    CHECK(s->Verify().ok());
  }
  SECTION("a folded log reopens and folds no further once the bounds are off") {
    o.retention_max_observations = 1;
    o.retention_max_age_seconds = 0;
    {
      auto s = OpenOrDie(tmp.db(), o);
      for (int i = 0; i < 4; ++i) REQUIRE(s->Observe(batch(i)).ok());
      REQUIRE(s->SetTrainedThroughSeq(4).ok());
      CHECK(s->Fold().value() == 3);
      o.retention_max_observations = 0;
    }
    {
      auto s = OpenOrDie(tmp.db(), o);
      CHECK(s->log_start_seq() == 4);
      CHECK(s->Fold().value() == 0);
      CHECK(s->Verify().ok());
    }
  }
}

TEST_CASE("Store's background pass folds the log on its own and compacts the range away") {
  TempDir tmp("store_retention_pass");
  StoreOptions o;
  o.retention_max_observations = 1000;
  o.retention_max_age_seconds = 0;
  o.retention_every_seconds = 0.05;
  auto s = OpenOrDie(tmp.db(), o);
  for (int b = 0; b < 20; ++b) {
    ObserveBatch batch;
    for (int i = 0; i < 500; ++i) batch.triples.push_back({Num("e", i), "r", Num("e", (i * 7 + b) % 500)});
    REQUIRE(s->Observe(batch).ok());
  }
  REQUIRE(s->SetTrainedThroughSeq(s->last_seq()).ok());
  for (int i = 0; i < 400 && s->log_start_seq() == 1; ++i) std::this_thread::sleep_for(std::chrono::milliseconds(10));
  CHECK(s->log_start_seq() == 9001);
  CHECK(s->Stats().log_records == 1000);
  CHECK(s->Verify().ok());
}

TEST_CASE("Store group-commits concurrent writers and gives each a disjoint seq range") {
  TempDir tmp("store_group");
  auto s = OpenOrDie(tmp.db());
  constexpr int kThreads = 8, kBatches = 40, kSize = 5;
  std::vector<std::vector<ObserveResult>> results(kThreads);
  std::vector<std::thread> threads;
  for (int i = 0; i < kThreads; ++i) {
    threads.emplace_back([&, i] {
      for (int b = 0; b < kBatches; ++b) {
        ObserveBatch batch;
        for (int k = 0; k < kSize; ++k) {
          batch.triples.push_back({Num("e", i * 1000 + b), Num("r", k % 3),
                                   Num("e", b % 7)});
        }
        batch.env = Num("env", i % 2);
        batch.source = Num("t", i);
        batch.batch_id = std::to_string(b);
        auto r = s->Observe(batch);
        if (r.ok()) results[i].push_back(*r);
        // The acknowledged triples are known at once.
        if (r.ok() && !s->IsKnown(Triple{s->FindEntity(batch.triples[0][0]).value(),
                                         s->FindRelation(batch.triples[0][1]).value(),
                                         s->FindEntity(batch.triples[0][2]).value()})) {
          results[i].clear();
          return;
        }
      }
    });
  }
  for (auto& t : threads) t.join();
  std::set<Seq> seen;
  for (const auto& v : results) {
    REQUIRE(v.size() == kBatches);
    for (const auto& r : v) {
      CHECK(r.accepted == kSize);
      CHECK(r.last_seq - r.first_seq + 1 == kSize);
      for (Seq q = r.first_seq; q <= r.last_seq; ++q) CHECK(seen.insert(q).second);
    }
  }
  CHECK(seen.size() == kThreads * kBatches * kSize);
  CHECK(*seen.rbegin() == s->last_seq());
  StoreStats st = s->Stats();
  CHECK(st.batches_committed == kThreads * kBatches);
  CHECK(st.commit_groups <= st.batches_committed);
  CHECK(st.commit_groups > 0);
  CHECK(st.avg_batches_per_group >= 1.0);
  CHECK(st.bytes_on_disk > 0);
  CHECK(st.observations == s->last_seq());
  // Each batch's records are contiguous and carry its source.
  std::vector<LoggedObservation> log;
  REQUIRE(s->ReadLog(1, 1 << 20, &log).ok());
  REQUIRE(log.size() == seen.size());
  for (const auto& v : results) {
    for (const auto& r : v) {
      for (Seq q = r.first_seq; q <= r.last_seq; ++q) CHECK(log[q - 1].source == log[r.first_seq - 1].source);
    }
  }
  CHECK(s->Verify().ok());
}

TEST_CASE("Store counts per env and lists the triples of an env") {
  TempDir tmp("store_env");
  auto s = OpenOrDie(tmp.db());
  REQUIRE(s->Observe(MakeBatch({{"mug", "in", "kitchen"}, {"mug", "in", "kitchen"}}, "house1")).ok());
  REQUIRE(s->Observe(MakeBatch({{"mug", "in", "sink"}, {"mug", "in", "kitchen"}}, "house2")).ok());
  REQUIRE(s->Observe(MakeBatch({{"plate", "in", "kitchen"}})).ok());
  auto h1 = s->EnvTripleCounts("house1");
  REQUIRE(h1.ok());
  REQUIRE(h1->size() == 1);
  CHECK((*h1)[0].first == T(*s, "mug", "in", "kitchen"));
  CHECK((*h1)[0].second == 2);
  auto h2 = s->EnvTriples("house2");
  REQUIRE(h2.ok());
  CHECK(*h2 == std::vector<Triple>{T(*s, "mug", "in", "kitchen"), T(*s, "mug", "in", "sink")});
  auto none = s->EnvTriples("garage");
  REQUIRE(none.ok());
  CHECK(none->empty());
  CHECK(s->Count(T(*s, "mug", "in", "kitchen")) == 3);
  auto all = s->UniqueTriples();
  CHECK(all.size() == 3);
  uint64_t sum = 0;
  for (const auto& [t, c] : all) sum += c;
  CHECK(sum == s->last_seq());
}

TEST_CASE("Store lists the known answers of each completion query, also after reopen") {
  TempDir tmp("store_known");
  using Names = std::vector<std::string>;
  auto check = [](const Store& s) {
    CHECK(KnownAnswers(s, AnswerSlot::kTail, "mug", "in") == Names{"kitchen", "sink"});
    CHECK(KnownAnswers(s, AnswerSlot::kHead, "in", "kitchen") == Names{"mug", "plate"});
    CHECK(KnownAnswers(s, AnswerSlot::kRelation, "mug", "kitchen") == Names{"in", "near"});
    CHECK(KnownAnswers(s, AnswerSlot::kTail, "plate", "near").empty());
    CHECK(KnownAnswers(s, AnswerSlot::kTail, "kitchen", "mug").empty());  // parts swapped
    CHECK(KnownAnswers(s, AnswerSlot::kTail, "nothing", "in").empty());
  };
  {
    auto s = OpenOrDie(tmp.db());
    REQUIRE(s->Observe(MakeBatch({{"mug", "in", "kitchen"}, {"mug", "in", "kitchen"}, {"mug", "near", "kitchen"}})).ok());
    REQUIRE(s->Observe(MakeBatch({{"mug", "in", "sink"}, {"plate", "in", "kitchen"}, {"mug", "in", "sink"}})).ok());
    check(*s);
  }
  auto s = OpenOrDie(tmp.db());
  check(*s);
}

TEST_CASE("Store's known answers are read without its locks while a writer commits") {
  // Readers run against a writer that keeps adding keys (so the index's
  // table grows under them) and answers to one hub (so its list spans many
  // blocks). Every triple of a returned Observe must be seen by a read that
  // starts after it, and every name read must be one that was observed.
  TempDir tmp("store_known_lockfree");
  auto s = OpenOrDie(tmp.db());
  constexpr int kBatches = 300, kPerBatch = 20;
  std::atomic<int> acknowledged{0};  // batches whose Observe returned
  std::atomic<bool> stop{false};
  std::atomic<long> bad{0}, reads{0};
  auto reader = [&] {
    while (!stop.load()) {
      const int done = acknowledged.load(std::memory_order_acquire);
      if (done == 0) continue;
      // Batches are indexed in order (within one batch in any order), so
      // the first done * kPerBatch answers are the acknowledged batches'.
      const std::vector<std::string> hub = KnownAnswers(*s, AnswerSlot::kTail, "hub", "has");
      const size_t expected = static_cast<size_t>(done * kPerBatch);
      std::set<std::string> first(hub.begin(), hub.begin() + std::min(hub.size(), expected));
      for (size_t i = 0; i < expected; ++i) bad += first.count(Num("thing", static_cast<long long>(i))) != 1;
      for (const std::string& name : hub) bad += name.rfind("thing", 0) != 0;
      const int b = done - 1;  // a key of the last acknowledged batch
      std::vector<std::string> room;
      for (int i = 0; i < kPerBatch; ++i) room.push_back(Num("thing", b * kPerBatch + i));
      std::vector<std::string> got = KnownAnswers(*s, AnswerSlot::kHead, "in", Num("room", b));
      std::sort(got.begin(), got.end());
      std::sort(room.begin(), room.end());
      if (got != room) ++bad;
      ++reads;
    }
  };
  std::thread r1(reader), r2(reader);
  for (int b = 0; b < kBatches; ++b) {
    ObserveBatch batch;
    for (int i = 0; i < kPerBatch; ++i) {
      const std::string thing = Num("thing", b * kPerBatch + i);
      batch.triples.push_back({"hub", "has", thing});
      batch.triples.push_back({thing, "in", Num("room", b)});
    }
    REQUIRE(s->Observe(batch).ok());
    acknowledged.store(b + 1, std::memory_order_release);
  }
  stop = true;
  r1.join();
  r2.join();
  CHECK(bad.load() == 0);
  CHECK(reads.load() > 0);
  CHECK(KnownAnswers(*s, AnswerSlot::kTail, "hub", "has").size() == size_t{kBatches * kPerBatch});
  CHECK(KnownAnswers(*s, AnswerSlot::kRelation, "thing7", "room0") == std::vector<std::string>{"in"});
}

TEST_CASE("Store samples observations by count and unique triples uniformly") {
  TempDir tmp("store_sample");
  auto s = OpenOrDie(tmp.db());
  ObserveBatch b;
  for (int i = 0; i < 90; ++i) b.triples.push_back({"a", "r", "b"});
  for (int i = 0; i < 10; ++i) b.triples.push_back({"c", "r", "d"});
  REQUIRE(s->Observe(b).ok());
  const Triple ab = T(*s, "a", "r", "b");
  std::mt19937_64 rng(7);
  int n_ab = 0;
  constexpr int kDraws = 20000;
  for (int i = 0; i < kDraws; ++i) n_ab += s->SampleObservation(rng) == ab;
  CHECK(n_ab > kDraws * 0.87);
  CHECK(n_ab < kDraws * 0.93);
  n_ab = 0;
  for (int i = 0; i < kDraws; ++i) n_ab += s->SampleUniqueTriple(rng) == ab;
  CHECK(n_ab > kDraws * 0.47);
  CHECK(n_ab < kDraws * 0.53);
}

TEST_CASE("WeightedSampler finds the element a unit of weight falls in, growing by appends") {
  store::WeightedSampler w;
  std::vector<uint64_t> ref;
  std::mt19937_64 rng(1);
  for (int i = 0; i < 300; ++i) {
    const uint64_t x = rng() % 5;
    w.Append(x);
    ref.push_back(x);
    if (i % 3 == 0) {
      const size_t j = rng() % ref.size();
      w.Add(j, 2);
      ref[j] += 2;
    }
  }
  store::WeightedSampler built;
  built.Assign(ref);
  uint64_t u = 0;
  for (size_t i = 0; i < ref.size(); ++i) {
    for (uint64_t k = 0; k < ref[i]; ++k, ++u) {
      REQUIRE(w.Find(u) == i);
      REQUIRE(built.Find(u) == i);
    }
  }
  CHECK(w.total() == u);
  CHECK(built.total() == u);
}

TEST_CASE("Store persists snapshots and the trained-through seq") {
  TempDir tmp("store_snap");
  {
    auto s = OpenOrDie(tmp.db());
    CHECK(s->SnapshotVersions().empty());
    CHECK(s->GetSnapshot(1).status().code() == StatusCode::kUnknownVersion);
    REQUIRE(s->Observe(MakeBatch({{"a", "r", "b"}, {"a", "r", "c"}})).ok());
    CHECK(s->PutSnapshot(1, "one", 3).code() == StatusCode::kInvalidArgument);
    REQUIRE(s->PutSnapshot(1, "one", 1).ok());
    std::string big(1 << 20, '\0');
    for (size_t i = 0; i < big.size(); ++i) big[i] = static_cast<char>(i * 31);
    REQUIRE(s->PutSnapshot(2, big, 2).ok());
    REQUIRE(s->PutSnapshot(10, std::string("\0\1\2", 3), 2).ok());
    CHECK(s->trained_through_seq() == 2);
    CHECK(s->SnapshotVersions() == std::vector<uint64_t>{1, 2, 10});
    REQUIRE(s->DeleteSnapshot(1).ok());
    CHECK(s->DeleteSnapshot(1).code() == StatusCode::kUnknownVersion);
    CHECK(*s->GetSnapshot(2) == big);
    REQUIRE(s->SetTrainedThroughSeq(1).ok());
    CHECK(s->SetTrainedThroughSeq(99).code() == StatusCode::kInvalidArgument);
  }
  auto s = OpenOrDie(tmp.db());
  CHECK(s->SnapshotVersions() == std::vector<uint64_t>{2, 10});
  CHECK(s->GetSnapshot(10).value() == std::string("\0\1\2", 3));
  CHECK(s->GetSnapshot(2)->size() == (1u << 20));
  CHECK(s->GetSnapshot(1).status().code() == StatusCode::kUnknownVersion);
  CHECK(s->trained_through_seq() == 1);
  CHECK(s->Stats().snapshots == 2);
}

namespace {

// Runs `fn(db, handle of column family `cf`)` on the store's database
// opened with RocksDB alone (the store closed).
template <typename Fn>
void WithRawColumnFamily(const std::string& dir, const char* cf, Fn fn) {
  rocksdb::DBOptions o;
  std::vector<rocksdb::ColumnFamilyDescriptor> cfs;
  std::vector<std::string> names;
  REQUIRE(rocksdb::DB::ListColumnFamilies(o, dir, &names).ok());
  for (const auto& n : names) cfs.emplace_back(n, rocksdb::ColumnFamilyOptions());
  std::vector<rocksdb::ColumnFamilyHandle*> hs;
  rocksdb::DB* db = nullptr;
  REQUIRE(rocksdb::DB::Open(o, dir, cfs, &hs, &db).ok());
  rocksdb::ColumnFamilyHandle* h = nullptr;
  for (size_t i = 0; i < names.size(); ++i) {
    if (names[i] == cf) h = hs[i];
  }
  REQUIRE(h != nullptr);
  fn(db, h);
  for (auto* x : hs) REQUIRE(db->DestroyColumnFamilyHandle(x).ok());
  delete db;
}

// The files of version `v` in the store's snapshots folder.
std::vector<std::string> SnapshotFiles(const TempDir& tmp, uint64_t v) {
  std::vector<std::string> out;
  for (const auto& e : std::filesystem::directory_iterator(tmp.db() + "/" + store::kSnapshotDir)) {
    auto id = store::ParseSnapshotFileName(e.path().filename().string());
    if (id && id->version == v) out.push_back(e.path().string());
  }
  return out;
}
// The one file of version `v`.
std::string SnapshotFile(const TempDir& tmp, uint64_t v) {
  std::vector<std::string> files = SnapshotFiles(tmp, v);
  REQUIRE(files.size() == 1);
  return files[0];
}

}  // namespace

TEST_CASE("Snapshot file names round-trip their version and file id and refuse other names") {
  for (uint64_t v : {uint64_t{0}, uint64_t{42}, UINT64_MAX}) {
    for (uint64_t id : {uint64_t{0}, uint64_t{0x9f3c0a1b22d4e5f6}, UINT64_MAX}) {
      const std::string name = store::SnapshotFileName(v, id);
      auto parsed = store::ParseSnapshotFileName(name);
      REQUIRE(parsed.has_value());
      CHECK(parsed->version == v);
      CHECK(parsed->file_id == id);
    }
  }
  CHECK(store::SnapshotFileName(42, 0x9f3c0a1b22d4e5f6) == "v00000000000000000042-9f3c0a1b22d4e5f6.snap");
  const std::string good = store::SnapshotFileName(42, 0xab);
  const std::vector<std::string> bad_names = {
      good + ".tmp", "notes.txt", good.substr(1),
      "v00000000000000000042_00000000000000ab.snap",  // separator
      "v00000000000000000042-00000000000000AB.snap",  // upper-case hex
      "v0000000000000000004x-00000000000000ab.snap",  // not a digit
      "v99999999999999999999-00000000000000ab.snap"};  // over 2^64
  for (const std::string& bad : bad_names) {
    INFO(bad);
    CHECK_FALSE(store::ParseSnapshotFileName(bad).has_value());
  }
}

TEST_CASE("Store keeps each snapshot in a file of its own and removes what a crash leaves beside them") {
  TempDir tmp("store_snapfiles");
  const std::string dir = tmp.db() + "/" + store::kSnapshotDir;
  {
    auto s = OpenOrDie(tmp.db());
    REQUIRE(s->Observe(MakeBatch({{"a", "r", "b"}})).ok());
    REQUIRE(s->PutSnapshot(3, "three", 1).ok());
    REQUIRE(s->PutSnapshot(4, "four?", 1).ok());
    CHECK(std::filesystem::file_size(SnapshotFile(tmp, 3)) == 5);
    const std::string three = SnapshotFile(tmp, 3);
    REQUIRE(s->DeleteSnapshot(3).ok());
    CHECK_FALSE(std::filesystem::exists(three));
    CHECK(SnapshotFiles(tmp, 3).empty());
    // A version written again gets a file of its own; the old one goes
    // once the index names the new one.
    const std::string first = SnapshotFile(tmp, 4);
    const uint64_t disk_before = s->Stats().bytes_on_disk;
    const std::string big(1 << 16, 'b');
    REQUIRE(s->PutSnapshot(4, big, 1).ok());
    CHECK(SnapshotFile(tmp, 4) != first);
    CHECK(s->GetSnapshot(4).value() == big);
    // bytes_on_disk counts the snapshot files: 64 KiB in place of 5 bytes.
    CHECK(s->Stats().bytes_on_disk >= disk_before + big.size() - 5);
    REQUIRE(s->PutSnapshot(4, "four!", 1).ok());
    CHECK(s->GetSnapshot(4).value() == "four!");
    // Its size without reading it.
    CHECK(s->SnapshotSize(4).value() == 5);
    CHECK(s->SnapshotSize(3).status().code() == StatusCode::kUnknownVersion);
  }
  // What a crash can leave: a temp file of a write under way, the file of
  // a version whose index entry was never written; and a file of another
  // name, which is not the store's to remove.
  auto write = [](const std::string& path, std::string_view bytes) {
    std::ofstream(path, std::ios::binary) << bytes;
  };
  const std::string four = SnapshotFile(tmp, 4);
  write(dir + "/" + store::SnapshotFileName(9, 1) + ".tmp", "half");
  write(dir + "/" + store::SnapshotFileName(7, 2), "never indexed");
  write(dir + "/" + store::SnapshotFileName(4, 3), "a replaced copy");
  write(dir + "/notes.txt", "an operator's");
  {
    auto s = OpenOrDie(tmp.db());
    CHECK(s->SnapshotVersions() == std::vector<uint64_t>{4});
    CHECK(s->GetSnapshot(4).value() == "four!");
    CHECK(s->GetSnapshot(7).status().code() == StatusCode::kUnknownVersion);
    CHECK(SnapshotFiles(tmp, 7).empty());
    CHECK(SnapshotFiles(tmp, 4) == std::vector<std::string>{four});
    CHECK_FALSE(std::filesystem::exists(dir + "/" + store::SnapshotFileName(9, 1) + ".tmp"));
    CHECK(std::filesystem::exists(dir + "/notes.txt"));
    CHECK(s->Verify().ok());
  }
  // A damaged file is reported, not served as it is.
  std::filesystem::resize_file(four, 2);
  {
    auto s = OpenOrDie(tmp.db());
    auto got = s->GetSnapshot(4);
    CHECK(got.status().code() == StatusCode::kCorruption);
    CHECK(got.status().message().find("holds 2 bytes; the index says 5") != std::string::npos);
    CHECK(s->SnapshotSize(4).status().ToString() == got.status().ToString());
    CHECK(s->Verify().code() == StatusCode::kCorruption);
  }
  std::filesystem::remove(four);
  auto s = OpenOrDie(tmp.db());
  CHECK(s->GetSnapshot(4).status().message().find("is missing") != std::string::npos);
  CHECK(s->SnapshotSize(4).status().message().find("is missing") != std::string::npos);
  CHECK(s->Verify().message().find("has no file") != std::string::npos);
  // Deleting it clears the index; the store is whole again.
  REQUIRE(s->DeleteSnapshot(4).ok());
  CHECK(s->Verify().ok());
}

TEST_CASE("Store opens a schema-1 store and reads, replaces and deletes the snapshots it holds in a column family") {
  TempDir tmp("store_snaplegacy");
  { auto s = OpenOrDie(tmp.db()); REQUIRE(s->Observe(MakeBatch({{"a", "r", "b"}})).ok()); }
  const std::string old_bytes(1000, 'o');
  WithRawColumnFamily(tmp.db(), store::kSnapshotsCf, [&](rocksdb::DB* db, rocksdb::ColumnFamilyHandle* h) {
    REQUIRE(db->Put(rocksdb::WriteOptions(), h, store::SnapshotKey(5), old_bytes).ok());
    REQUIRE(db->Put(rocksdb::WriteOptions(), h, store::SnapshotKey(6), "six").ok());
  });
  WithRawColumnFamily(tmp.db(), store::kMetaCf, [&](rocksdb::DB* db, rocksdb::ColumnFamilyHandle* h) {
    REQUIRE(db->Put(rocksdb::WriteOptions(), h, store::SnapshotIndexKey(5), store::EncodeLE64(old_bytes.size())).ok());
    REQUIRE(db->Put(rocksdb::WriteOptions(), h, store::SnapshotIndexKey(6), store::EncodeLE64(3)).ok());
    REQUIRE(db->Put(rocksdb::WriteOptions(), h, store::kMetaSchemaVersion, store::EncodeLE32(1)).ok());
  });
  {
    // Opened, a schema-1 store stays schema 1 (an older build still opens it).
    auto s = OpenOrDie(tmp.db());
    CHECK(s->Stats().schema_version == 1);
    CHECK(s->SnapshotVersions() == std::vector<uint64_t>{5, 6});
    CHECK(s->GetSnapshot(5).value() == old_bytes);
    CHECK(s->SnapshotSize(5).value() == old_bytes.size());  // from the index of a schema-1 entry
    CHECK(s->Verify().ok());
    REQUIRE(s->DeleteSnapshot(5).ok());
    REQUIRE(s->PutSnapshot(6, "six, in a file", 1).ok());
    CHECK(s->GetSnapshot(6).value() == "six, in a file");
  }
  // Neither is left in the column family.
  WithRawColumnFamily(tmp.db(), store::kSnapshotsCf, [&](rocksdb::DB* db, rocksdb::ColumnFamilyHandle* h) {
    std::string v;
    CHECK(db->Get(rocksdb::ReadOptions(), h, store::SnapshotKey(5), &v).IsNotFound());
    CHECK(db->Get(rocksdb::ReadOptions(), h, store::SnapshotKey(6), &v).IsNotFound());
  });
  // Once a snapshot file is indexed, the store is of this build's schema
  // version: an older build, which would miss the files, refuses it.
  WithRawColumnFamily(tmp.db(), store::kMetaCf, [&](rocksdb::DB* db, rocksdb::ColumnFamilyHandle* h) {
    std::string v;
    REQUIRE(db->Get(rocksdb::ReadOptions(), h, store::kMetaSchemaVersion, &v).ok());
    CHECK(store::DecodeLE32(v) == kStoreSchemaVersion);
  });
  auto s = OpenOrDie(tmp.db());
  CHECK(s->SnapshotVersions() == std::vector<uint64_t>{6});
  CHECK(s->GetSnapshot(6).value() == "six, in a file");
}

TEST_CASE("Store refuses an unknown schema version at open") {
  TempDir tmp("store_schema");
  { auto s = OpenOrDie(tmp.db()); }
  {
    rocksdb::DBOptions o;
    std::vector<rocksdb::ColumnFamilyDescriptor> cfs;
    std::vector<std::string> names;
    REQUIRE(rocksdb::DB::ListColumnFamilies(o, tmp.db(), &names).ok());
    for (const auto& n : names) cfs.emplace_back(n, rocksdb::ColumnFamilyOptions());
    std::vector<rocksdb::ColumnFamilyHandle*> hs;
    rocksdb::DB* db = nullptr;
    REQUIRE(rocksdb::DB::Open(o, tmp.db(), cfs, &hs, &db).ok());
    rocksdb::ColumnFamilyHandle* meta = nullptr;
    for (size_t i = 0; i < names.size(); ++i) {
      if (names[i] == store::kMetaCf) meta = hs[i];
    }
    REQUIRE(meta != nullptr);
    REQUIRE(db->Put(rocksdb::WriteOptions(), meta, store::kMetaSchemaVersion, store::EncodeLE32(3)).ok());
    for (auto* h : hs) REQUIRE(db->DestroyColumnFamilyHandle(h).ok());
    delete db;
  }
  auto r = Store::Open(tmp.db(), {});
  CHECK(r.status().code() == StatusCode::kCorruption);
  CHECK(r.status().message().find("unknown schema version 3") != std::string::npos);
}

TEST_CASE("Store open fails cleanly on a missing database without create_if_missing") {
  TempDir tmp("store_missing");
  StoreOptions o;
  o.create_if_missing = false;
  auto r = Store::Open(tmp.db(), o);
  CHECK(r.status().code() == StatusCode::kIOError);
  // A second Open of a database already open is refused by its lock.
  auto s = OpenOrDie(tmp.db());
  auto again = Store::Open(tmp.db(), {});
  CHECK(again.status().code() == StatusCode::kIOError);
}
