// The online trainer against a real Store in a temporary folder.
#include <unistd.h>

#include <array>
#include <atomic>
#include <catch2/catch.hpp>
#include <chrono>
#include <cmath>
#include <filesystem>
#include <limits>
#include <map>
#include <memory>
#include <mutex>
#include <random>
#include <set>
#include <string>
#include <thread>
#include <vector>

#include "robocse/eval.h"
#include "robocse/online.h"
#include "robocse/snapshot.h"
#include "robocse/store.h"
#include "robocse/train.h"

#include "temp_dir.h"
#include "train/filtered_question.h"

namespace {

using namespace robocse;
using robocse::testing::TempDir;
using Names = std::array<std::string, 3>;

std::unique_ptr<Store> OpenStore(const TempDir& dir) {
  auto s = Store::Open(dir.db(), StoreOptions{});
  REQUIRE(s.ok());
  return std::move(*s);
}

// A dataset file as name triples.
std::vector<Names> ReadNames(const std::string& file) {
  Vocabulary e, r;
  auto f = ReadTripleFile(std::string(ROBOCSE_DATA_DIR) + "/" + file, &e, &r, UnknownNames::kAdd);
  REQUIRE(f.ok());
  std::vector<Names> out;
  for (const Triple& x : f->triples) out.push_back(TripleNames(x, e, r));
  return out;
}

Seq Observe(Store* store, const std::vector<Names>& triples, size_t begin, size_t end) {
  ObserveBatch b;
  b.triples.assign(triples.begin() + static_cast<long>(begin), triples.begin() + static_cast<long>(end));
  auto r = store->Observe(b);
  REQUIRE(r.ok());
  return r->last_seq;
}

// Filtered MRR (head + tail) of a model over `entities`/`relations` on
// `test`, filtered by `known`; name triples outside the vocabularies skipped.
double Mrr(const Model& model, const Vocabulary& entities, const Vocabulary& relations,
           const std::vector<Names>& test, const std::vector<Names>& known_names) {
  auto map = [&](const Names& n, Triple* x) {
    auto h = entities.Find(n[0]), r = relations.Find(n[1]), t = entities.Find(n[2]);
    if (!h || !r || !t) return false;
    *x = {*h, *r, *t};
    return true;
  };
  KnownTriples known;
  std::vector<Triple> ids;
  Triple x;
  for (const auto& n : known_names) {
    if (map(n, &x)) known.Add(x);
  }
  for (const auto& n : test) {
    if (map(n, &x)) ids.push_back(x);
  }
  RankingOptions ro;
  ro.relations = false;
  return EvaluateRanking(model, ids, known, ro).overall.mrr();
}

// Publishing as the daemon does: persist in the store, then serve.
struct Published {
  Store* store = nullptr;
  std::mutex mu;
  std::shared_ptr<const Snapshot> latest;
  std::vector<uint64_t> handed_versions;  // meta().version of what the trainer handed over
  uint64_t version = 0;
  int calls = 0;
  OnlineTrainer::PublishFn Fn() {
    return [this](std::shared_ptr<const Snapshot> s) -> Result<uint64_t> {
      std::lock_guard<std::mutex> l(mu);
      handed_versions.push_back(s->meta().version);
      const uint64_t v = ++version;
      SnapshotMeta meta = s->meta();
      meta.version = v;
      auto snap = std::make_shared<const Snapshot>(meta, s->entities(), s->relations(), s->model());
      ROBOCSE_RETURN_IF_ERROR(store->PutSnapshot(v, EncodeSnapshot(*snap), meta.trained_through_seq));
      latest = std::move(snap);
      ++calls;
      return v;
    };
  }
  std::shared_ptr<const Snapshot> Latest() {
    std::lock_guard<std::mutex> l(mu);
    return latest;
  }
};

// SGD updates per positive: two queries with 1-vs-all, the positive and
// its negatives with negative sampling (and the positive's inverse
// direction with reciprocal relations).
uint64_t UpdatesPerPositive(const SgdOptions& o, bool reciprocal) {
  if (o.mode == TrainMode::kOneVsAll) return 2;
  return 1 + o.negatives + (reciprocal ? 1 : 0);
}

OnlineTrainerOptions SmallOptions() {
  OnlineTrainerOptions o;
  o.initial.model.dim = 32;
  o.initial.epochs = 40;
  o.initial.batch_size = 128;
  o.batch_size = 128;
  o.publish_every_seconds = 0;
  o.publish_fresh_seconds = 0;
  o.cpu_share = 1.0;
  return o;
}

// How long a test waits for what it expects before it fails: a bound on a
// trainer that is stuck, far above what a sanitizer build on a loaded
// machine needs, never a speed target.
constexpr double kPatience = 240;

template <typename Pred>
bool WaitFor(Pred pred, double seconds) {
  const auto deadline = std::chrono::steady_clock::now() + std::chrono::duration<double>(seconds);
  while (std::chrono::steady_clock::now() < deadline) {
    if (pred()) return true;
    std::this_thread::sleep_for(std::chrono::milliseconds(5));
  }
  return pred();
}

TEST_CASE("online: first start with data and no model trains a full pass before the first publish",
          "[online]") {
  TempDir dir;
  auto store = OpenStore(dir);
  const auto train = ReadNames("robocse-thor-u/train.txt");
  Observe(store.get(), train, 0, 800);
  Observe(store.get(), train, 800, train.size());
  Published pub;
  pub.store = store.get();
  OnlineTrainerOptions o = SmallOptions();
  OnlineTrainer trainer(store.get(), o, pub.Fn());
  REQUIRE(trainer.RunUntilCaughtUp().ok());
  const OnlineStats st = trainer.Stats();
  CHECK(st.initial_pass_done);
  CHECK(st.initial_pass_updates ==
        uint64_t{o.initial.epochs} * train.size() * UpdatesPerPositive(o.initial.sgd, o.initial.model.reciprocal));
  CHECK(st.steps == 0);  // nothing arrived after the pass
  REQUIRE(pub.calls == 1);
  auto snap = pub.Latest();
  CHECK(snap->meta().trained_through_seq == store->last_seq());
  CHECK(snap->meta().training_steps == st.initial_pass_updates);
  CHECK(snap->entities() == store->Entities());
  CHECK(store->trained_through_seq() == store->last_seq());
  const double mrr = Mrr(snap->model(), snap->entities(), snap->relations(),
                         ReadNames("robocse-thor-u/test.txt"), ReadNames("robocse-thor-u/gt.txt"));
  CHECK(mrr > 0.25);  // random is about 0.03
}

TEST_CASE("online: streaming observations reaches offline quality on the same data", "[online]") {
  TempDir dir;
  auto store = OpenStore(dir);
  const auto train = ReadNames("robocse-thor-u/train.txt");
  const auto test = ReadNames("robocse-thor-u/test.txt");
  const auto gt = ReadNames("robocse-thor-u/gt.txt");
  Published pub;
  pub.store = store.get();
  OnlineTrainerOptions o = SmallOptions();
  o.publish_every_seconds = 0.05;
  // Streaming from an empty store (no initial pass): fewer passes per fresh
  // observation and more replay than the defaults overfit thor-u less.
  o.fresh_passes = 10;
  o.replay_ratio = 4;
  o.idle_epochs = 0;
  OnlineTrainer trainer(store.get(), o, pub.Fn());
  REQUIRE(trainer.Start().ok());
  for (size_t i = 0; i < train.size(); i += 100) {
    trainer.NoteAcknowledged(Observe(store.get(), train, i, std::min(train.size(), i + 100)));
  }
  REQUIRE(WaitFor(
      [&] {
        OnlineStats s = trainer.Stats();
        return s.served_through_seq == store->last_seq() && s.caught_up && s.lag_observations == 0;
      },
      kPatience));
  trainer.Stop();
  const OnlineStats st = trainer.Stats();
  CHECK_FALSE(st.running);
  CHECK(st.errors == 0);
  CHECK_FALSE(st.initial_pass_done);  // the store was empty at start
  CHECK(st.first_pass_positives == train.size());
  CHECK(st.fresh_positives == train.size() * o.fresh_passes);
  CHECK(st.ack_to_served.samples >= 1);
  CHECK(st.ack_to_served.p99_seconds > 0);
  CHECK(st.ack_to_served.p99_seconds <= st.ack_to_served.max_seconds);
  auto snap = pub.Latest();
  const double online = Mrr(snap->model(), snap->entities(), snap->relations(), test, gt);

  // Offline training on the same triples, same model size and epochs.
  Vocabulary e, r;
  std::vector<Triple> ids;
  for (const auto& n : train) ids.push_back({e.Add(n[0]), r.Add(n[1]), e.Add(n[2])});
  TrainOptions to = o.initial;
  auto off = TrainOffline(ids, {}, nullptr, e.size(), r.size(), to);
  REQUIRE(off.ok());
  const double offline = Mrr(off->model, e, r, test, gt);
  INFO("online MRR " << online << " offline MRR " << offline);
  WARN("streamed online MRR " << online << ", offline MRR " << offline);
  // The interleaving of ingest and steps varies with the machine's load:
  // measured 0.87..1.03 x offline over 20 runs with both cores busy (0.92..
  // 1.01 on an idle machine), so the bound is 0.85.
  CHECK(online >= 0.85 * offline);
}

TEST_CASE("online: a new entity observed once is in the next snapshot and answerable", "[online]") {
  TempDir dir;
  auto store = OpenStore(dir);
  const auto train = ReadNames("robocse-thor-u/train.txt");
  Observe(store.get(), train, 0, train.size());
  Published pub;
  pub.store = store.get();
  OnlineTrainerOptions o = SmallOptions();
  o.publish_every_seconds = 0.02;
  OnlineTrainer trainer(store.get(), o, pub.Fn());
  REQUIRE(trainer.Start().ok());
  REQUIRE(WaitFor([&] { return pub.Latest() != nullptr; }, kPatience));
  const uint64_t before = pub.Latest()->meta().version;
  CHECK_FALSE(pub.Latest()->entities().Find("SpaceMug.o").has_value());

  // Pick a (relation, tail) with many known heads: the new object's neighbours.
  std::map<std::pair<std::string, std::string>, int> heads;
  for (const auto& n : train) ++heads[{n[1], n[2]}];
  auto best = std::max_element(heads.begin(), heads.end(),
                               [](const auto& a, const auto& b) { return a.second < b.second; });
  const std::string rel = best->first.first, tail = best->first.second;
  ObserveBatch b;
  b.triples.push_back({"SpaceMug.o", rel, tail});
  auto r = store->Observe(b);
  REQUIRE(r.ok());
  trainer.NoteAcknowledged(r->last_seq);
  // The first snapshot whose trained-through covers the observation has it.
  REQUIRE(WaitFor([&] { return trainer.Stats().served_through_seq >= r->last_seq; }, kPatience));
  auto snap = pub.Latest();
  CHECK(snap->meta().version > before);
  auto id = snap->entities().Find("SpaceMug.o");
  REQUIRE(id.has_value());
  CHECK(snap->model().num_entities() == snap->entities().size());
  CHECK(trainer.Stats().neighbour_inits >= 1);
  // Answerable: for (?, rel, tail), with the other known heads filtered out,
  // the new object ranks in the top tenth.
  const auto rid = *snap->relations().Find(rel);
  const auto tid = *snap->entities().Find(tail);
  std::vector<float> scores(snap->model().num_entities());
  snap->model().ScoreHeads(rid, tid, scores.data());
  auto top = TopK(scores.data(), scores.size(), scores.size() / 10, [&](uint32_t e) {
    return e != *id && store->IsKnown({e, rid, tid});
  });
  bool found = false;
  for (const auto& s : top) found |= s.id == *id;
  CHECK(found);
  trainer.Stop();
  trainer.Stop();  // idempotent
}

TEST_CASE("online: restart resumes from the newest persisted snapshot and its seq", "[online]") {
  TempDir dir;
  const auto train = ReadNames("robocse-thor-u/train.txt");
  uint64_t version = 0, steps = 0;
  Seq through = 0;
  {
    auto store = OpenStore(dir);
    Observe(store.get(), train, 0, 1000);
    Published pub;
    pub.store = store.get();
    OnlineTrainer trainer(store.get(), SmallOptions(), pub.Fn());
    REQUIRE(trainer.RunUntilCaughtUp().ok());
    Observe(store.get(), train, 1000, 1200);
    REQUIRE(trainer.RunUntilCaughtUp().ok());
    version = pub.Latest()->meta().version;
    steps = pub.Latest()->meta().training_steps;
    through = pub.Latest()->meta().trained_through_seq;
    CHECK(through == 1200);
    CHECK(pub.handed_versions.back() == version);  // the trainer numbers on from the callback
  }
  auto store = OpenStore(dir);
  CHECK(store->trained_through_seq() == through);
  auto versions = store->SnapshotVersions();
  REQUIRE(!versions.empty());
  REQUIRE(versions.back() == version);
  auto bytes = store->GetSnapshot(versions.back());
  REQUIRE(bytes.ok());
  auto snap = DecodeSnapshot(*bytes);
  REQUIRE(snap.ok());
  Observe(store.get(), train, 1200, 1250);
  Published pub;
  pub.store = store.get();
  pub.version = version;
  OnlineTrainer trainer(store.get(), SmallOptions(), pub.Fn(), *snap);
  REQUIRE(trainer.RunUntilCaughtUp().ok());
  const OnlineStats st = trainer.Stats();
  CHECK_FALSE(st.initial_pass_done);
  CHECK(st.first_pass_positives == 50);  // only what came after the snapshot
  CHECK(st.trained_through_seq == 1250);
  REQUIRE(pub.calls == 1);
  CHECK(pub.handed_versions.back() == version + 1);
  CHECK(pub.Latest()->meta().training_steps == steps + st.sgd_updates);
  // The resumed model keeps what it knew: its rows for old entities start
  // from the snapshot's (same ids, same names).
  CHECK(pub.Latest()->entities().Name(0) == (*snap)->entities().Name(0));
}

TEST_CASE("online: a folded log - resume reads from the log's start, a first pass takes the counts",
          "[online]") {
  TempDir dir;
  const auto train = ReadNames("robocse-thor-u/train.txt");
  StoreOptions so;
  so.retention_every_seconds = 0;  // Fold() by hand
  so.retention_max_age_seconds = 0;
  so.retention_max_observations = 100;
  std::shared_ptr<const Snapshot> snap;
  {
    auto opened = Store::Open(dir.db(), so);
    REQUIRE(opened.ok());
    auto store = std::move(*opened);
    Observe(store.get(), train, 0, 1000);
    Published pub;
    pub.store = store.get();
    OnlineTrainer trainer(store.get(), SmallOptions(), pub.Fn());
    REQUIRE(trainer.RunUntilCaughtUp().ok());
    snap = pub.Latest();
    REQUIRE(snap->meta().trained_through_seq == 1000);
    // Observations the snapshot has not learnt, folded past it (as after a
    // restore of an older snapshot).
    Observe(store.get(), train, 1000, 1200);
    REQUIRE(store->SetTrainedThroughSeq(1200).ok());
    REQUIRE(store->Fold().value() == 1100);
    REQUIRE(store->log_start_seq() == 1101);
  }
  auto opened = Store::Open(dir.db(), so);
  REQUIRE(opened.ok());
  auto store = std::move(*opened);
  SECTION("resume from a snapshot older than the log's start") {
    Published pub;
    pub.store = store.get();
    pub.version = snap->meta().version;
    OnlineTrainer trainer(store.get(), SmallOptions(), pub.Fn(), snap);
    REQUIRE(trainer.RunUntilCaughtUp().ok());
    const OnlineStats st = trainer.Stats();
    CHECK_FALSE(st.initial_pass_done);
    CHECK(st.first_pass_positives == 100);  // what the log still holds after the snapshot
    CHECK(st.trained_through_seq == 1200);
    REQUIRE(pub.Latest() != nullptr);
    CHECK(pub.Latest()->entities().size() == store->num_entities());
  }
  SECTION("a first pass with no model trains on every unique triple") {
    Published pub;
    pub.store = store.get();
    OnlineTrainer trainer(store.get(), SmallOptions(), pub.Fn());
    REQUIRE(trainer.RunUntilCaughtUp().ok());
    const OnlineStats st = trainer.Stats();
    CHECK(st.initial_pass_done);
    CHECK(st.trained_through_seq == 1200);
    REQUIRE(pub.Latest() != nullptr);
    CHECK(pub.Latest()->entities().size() == store->num_entities());
    // It learnt the folded triples: they rank above random on average.
    const std::vector<Names> folded(train.begin(), train.begin() + 200);
    CHECK(Mrr(pub.Latest()->model(), pub.Latest()->entities(), pub.Latest()->relations(), folded,
              std::vector<Names>(train.begin(), train.begin() + 1200)) > 0.2);
  }
}

TEST_CASE("online: replay mix follows the ratio and the weighting", "[online]") {
  const auto train = ReadNames("robocse-thor-u/train.txt");
  for (auto weighting : {ReplayWeighting::kByObservation, ReplayWeighting::kByUniqueTriple}) {
    for (double ratio : {0.0, 2.0}) {
      TempDir dir;
      auto store = OpenStore(dir);
      OnlineTrainerOptions o = SmallOptions();
      o.replay_ratio = ratio;
      o.replay_weighting = weighting;
      o.fresh_passes = 3;
      // The mix, not freshness under a burst: a slow (sanitizer) build must
      // not switch to first passes only.
      o.catch_up_lag_seconds = 0;
      Published pub;
      pub.store = store.get();
      OnlineTrainer trainer(store.get(), o, pub.Fn());
      REQUIRE(trainer.RunUntilCaughtUp().ok());  // prepared on an empty store: no initial pass
      CHECK(pub.calls == 0);
      Observe(store.get(), train, 0, 600);
      Observe(store.get(), train, 0, 100);  // repeated observations
      REQUIRE(trainer.RunUntilCaughtUp().ok());
      const OnlineStats st = trainer.Stats();
      CHECK(st.first_pass_positives == 700);
      CHECK(st.fresh_positives == 2100);
      if (ratio == 0) {
        CHECK(st.replay_positives == 0);
      } else {
        const double mixed = static_cast<double>(st.replay_positives - st.consolidation_positives);
        CHECK(mixed > 2100 * 2 * 0.95);
        CHECK(mixed < 2100 * 2 * 1.05);
        // Then consolidation: idle_epochs x the history, in whole steps.
        const double history = weighting == ReplayWeighting::kByUniqueTriple
                                   ? static_cast<double>(store->num_unique_triples())
                                   : static_cast<double>(store->last_seq());
        CHECK(st.consolidation_positives >= o.idle_epochs * history);
        CHECK(st.consolidation_positives < o.idle_epochs * history + 4 * o.batch_size * (1 + ratio));
      }
      CHECK(st.sgd_updates == (st.fresh_positives + st.replay_positives) *
                                 UpdatesPerPositive(o.sgd, o.initial.model.reciprocal));
    }
  }
}

TEST_CASE("online: a small burst is learnt in small steps, a large one in full steps", "[online]") {
  const auto train = ReadNames("robocse-thor-u/train.txt");
  // Steps to learn `n` observations with every step at batch_size
  // (min_batch_size = batch_size) or adapting down to 16.
  auto steps = [&](size_t n, uint32_t min_batch) {
    TempDir dir;
    auto store = OpenStore(dir);
    OnlineTrainerOptions o = SmallOptions();
    o.min_batch_size = min_batch;
    o.fresh_passes = 4;
    o.replay_ratio = 0;
    o.idle_epochs = 0;
    o.catch_up_lag_seconds = 0;
    Published pub;
    pub.store = store.get();
    OnlineTrainer trainer(store.get(), o, pub.Fn());
    REQUIRE(trainer.RunUntilCaughtUp().ok());
    for (size_t done = 0; done < n;) {
      const size_t k = std::min(n - done, train.size());
      Observe(store.get(), train, 0, k);
      done += k;
    }
    REQUIRE(trainer.RunUntilCaughtUp().ok());
    const OnlineStats st = trainer.Stats();
    CHECK(st.fresh_positives == 4 * n);  // the same passes either way
    return st.steps;
  };
  const uint64_t small_fixed = steps(200, 128), small_adaptive = steps(200, 16);
  INFO("200 observations: " << small_fixed << " steps of 128, " << small_adaptive << " adaptive");
  CHECK(small_fixed <= 800 / 128 + 2);
  CHECK(small_adaptive >= 3 * small_fixed);
  const uint64_t large_fixed = steps(6000, 128), large_adaptive = steps(6000, 16);
  INFO("6000 observations: " << large_fixed << " steps of 128, " << large_adaptive << " adaptive");
  CHECK(large_adaptive <= 2 * large_fixed);
}

TEST_CASE("online: behind an acknowledged stream, steps do first passes only, in streaming-sized steps",
          "[online]") {
  const auto train = ReadNames("robocse-thor-u/train.txt");
  // catch_up_lag = 0 (as the experiments run) against a lag that every
  // acknowledged observation exceeds at once; sampled candidates above
  // catch_up_candidates, so the catch-up steps use the smaller softmax.
  auto run = [&](double catch_up_lag) {
    TempDir dir;
    auto store = OpenStore(dir);
    Observe(store.get(), train, 0, 400);
    OnlineTrainerOptions o = SmallOptions();
    o.initial.epochs = 2;
    o.sgd.candidates = 64;
    o.catch_up_candidates = 16;
    o.streaming_batch_size = 32;
    o.fresh_passes = 3;
    o.catch_up_lag_seconds = catch_up_lag;
    Published pub;
    pub.store = store.get();
    OnlineTrainer trainer(store.get(), o, pub.Fn());
    REQUIRE(trainer.RunUntilCaughtUp().ok());
    const OnlineStats before = trainer.Stats();
    const Seq last = Observe(store.get(), train, 400, 700);
    trainer.NoteAcknowledged(last);
    std::this_thread::sleep_for(std::chrono::milliseconds(2));
    REQUIRE(trainer.RunUntilCaughtUp().ok());
    OnlineStats st = trainer.Stats();
    st.steps -= before.steps;
    st.catch_up_steps -= before.catch_up_steps;
    st.first_pass_positives -= before.first_pass_positives;
    st.fresh_positives -= before.fresh_positives;
    CHECK(st.first_pass_positives == 300);
    CHECK(st.fresh_positives == 900);
    CHECK(std::isfinite(st.loss));
    return st;
  };
  const OnlineStats off = run(0);
  CHECK(off.catch_up_steps == 0);
  const OnlineStats on = run(1e-6);
  // 300 first passes in steps of at most 32, before any owed pass.
  CHECK(on.catch_up_steps == (300 + 31) / 32);
  CHECK(on.steps > off.steps);
}

TEST_CASE("online: the trainer backs off while the query queue is deep", "[online]") {
  TempDir dir;
  auto store = OpenStore(dir);
  const auto train = ReadNames("robocse-thor-u/train.txt");
  std::atomic<size_t> depth{100};
  OnlineTrainerOptions o = SmallOptions();
  o.backoff_queue_depth = 4;
  o.max_backoff_ms = 1000000;
  Published pub;
  pub.store = store.get();
  OnlineTrainer trainer(store.get(), o, pub.Fn(), nullptr, [&] { return depth.load(); });
  REQUIRE(trainer.Start().ok());
  REQUIRE(WaitFor([&] { return trainer.Stats().prepared; }, kPatience));
  Observe(store.get(), train, 0, 300);
  std::this_thread::sleep_for(std::chrono::milliseconds(200));
  OnlineStats st = trainer.Stats();
  CHECK(st.steps == 0);
  CHECK(st.backoffs > 10);
  depth = 0;
  REQUIRE(WaitFor([&] { return trainer.Stats().trained_through_seq == 300; }, kPatience));
  CHECK(trainer.Stats().steps > 0);
}

TEST_CASE("online: cpu_share bounds the trainer's duty cycle", "[online]") {
  TempDir dir;
  auto store = OpenStore(dir);
  const auto train = ReadNames("robocse-thor-u/train.txt");
  OnlineTrainerOptions o = SmallOptions();
  o.cpu_share = 0.25;
  o.fresh_passes = 1000;  // more work than the test waits for
  o.catch_up_lag_seconds = 0;
  Published pub;
  pub.store = store.get();
  OnlineTrainer trainer(store.get(), o, pub.Fn());
  REQUIRE(trainer.Start().ok());
  REQUIRE(WaitFor([&] { return trainer.Stats().prepared; }, kPatience));
  Observe(store.get(), train, 0, train.size());
  REQUIRE(WaitFor([&] { return trainer.Stats().steps >= 20; }, kPatience));
  trainer.Stop();
  const OnlineStats st = trainer.Stats();
  // Each step of t seconds is followed by 3t of sleep.
  CHECK(st.throttled_seconds >= 2.5 * st.train_seconds);
  CHECK(st.throttled_seconds <= 5.0 * st.train_seconds);  // sleeps overshoot a little
  CHECK(st.updates_per_second > 0);
  CHECK(st.fresh_fraction == Approx(1.0 / 3.0).margin(0.05));
  CHECK(st.loss > 0);
}

TEST_CASE("online: an acknowledged observation the model learnt is published without waiting for the cadence",
          "[online]") {
  const auto train = ReadNames("robocse-thor-u/train.txt");
  for (double fresh : {0.05, 0.0}) {
    INFO("publish_fresh_seconds " << fresh);
    TempDir dir;
    auto store = OpenStore(dir);
    Observe(store.get(), train, 0, train.size() - 10);
    Published pub;
    pub.store = store.get();
    OnlineTrainerOptions o = SmallOptions();
    o.publish_every_seconds = 1e6;  // the time cadence never comes
    o.publish_fresh_seconds = fresh;
    OnlineTrainer trainer(store.get(), o, pub.Fn());
    REQUIRE(trainer.Start().ok());
    REQUIRE(WaitFor([&] { return trainer.Stats().initial_pass_done; }, kPatience));
    const int calls = pub.calls;  // no publish is due yet
    CHECK(calls == 0);
    const Seq seq = Observe(store.get(), train, train.size() - 10, train.size());
    trainer.NoteAcknowledged(seq);
    REQUIRE(WaitFor([&] { return trainer.Stats().trained_through_seq >= seq; }, kPatience));
    if (fresh > 0) {
      REQUIRE(WaitFor([&] { return trainer.Stats().served_through_seq >= seq; }, kPatience));
      CHECK(pub.Latest()->meta().trained_through_seq >= seq);
      CHECK(pub.calls > calls);
    } else {
      // Nothing else publishes before Stop.
      std::this_thread::sleep_for(std::chrono::milliseconds(300));
      CHECK(trainer.Stats().served_through_seq < seq);
      CHECK(pub.calls == calls);
    }
    trainer.Stop();
    CHECK(trainer.Stats().served_through_seq >= seq);  // publish_on_stop
  }
}

TEST_CASE("online: the calibration is refitted from the probes, in line and on the trainer thread",
          "[online][calibration]") {
  const auto train = ReadNames("robocse-thor-u/train.txt");
  // New triples between trained entities: each batch's first is probed
  // before its first pass (probes at most one a step, and spaced by their
  // cost, so not every batch has one).
  std::vector<std::string> names[2];
  for (const Names& n : train) {
    names[0].push_back(n[0]);
    names[0].push_back(n[2]);
    names[1].push_back(n[1]);
  }
  const std::set<Names> seen(train.begin(), train.end());
  std::mt19937 gen(3);
  std::vector<Names> held;
  while (held.size() < 20000) {
    Names n{names[0][gen() % names[0].size()], names[1][gen() % names[1].size()],
            names[0][gen() % names[0].size()]};
    if (!seen.count(n)) held.push_back(n);
  }
  constexpr uint64_t kMinProbes = 64;  // a fit's fewest (src/train/online_state.h)
  for (bool thread : {false, true}) {
    INFO((thread ? "trainer thread (the refit in the background)" : "RunUntilCaughtUp (in line)"));
    TempDir dir;
    auto store = OpenStore(dir);
    Observe(store.get(), train, 0, train.size());
    OnlineTrainerOptions o = SmallOptions();
    o.initial.epochs = 5;
    o.idle_epochs = 0;
    o.calibration_probes_per_second = 1e6;
    o.publish_fresh_seconds = 0.001;
    Published pub;
    pub.store = store.get();
    OnlineTrainer trainer(store.get(), o, pub.Fn());
    auto fitted = [&] {
      auto s = pub.Latest();
      return s != nullptr && s->meta().calibration.fitted_queries > 0;
    };
    if (thread) {
      REQUIRE(trainer.Start().ok());
      REQUIRE(WaitFor([&] { return trainer.Stats().initial_pass_done; }, kPatience));
    } else {
      REQUIRE(trainer.RunUntilCaughtUp().ok());
    }
    CHECK_FALSE(fitted());
    size_t batches = 0;
    for (size_t i = 0; i + 2 <= held.size() && !fitted(); i += 2, ++batches) {
      const Seq seq = Observe(store.get(), held, i, i + 2);
      if (thread) {
        trainer.NoteAcknowledged(seq);
        REQUIRE(WaitFor([&] { return trainer.Stats().served_through_seq >= seq; }, kPatience));
      } else {
        REQUIRE(trainer.RunUntilCaughtUp().ok());
      }
    }
    INFO("batches " << batches);
    REQUIRE(fitted());
    const Calibration c = pub.Latest()->meta().calibration;
    CHECK(c.fitted_queries >= kMinProbes);  // two queries a probe
    CHECK(c.temperature != Calibration{}.temperature);
    CHECK(std::isfinite(c.temperature));
    CHECK(c.temperature > 0);
    if (thread) {
      // A fit still running at Stop is waited for: the last snapshot has
      // the calibration of every probe before it.
      trainer.Stop();
      CHECK(pub.Latest()->meta().calibration.fitted_queries >= c.fitted_queries);
    } else {
      CHECK(batches >= kMinProbes);  // at most one probe a batch
    }
  }
}

TEST_CASE("online: bad options are refused and Start is single", "[online]") {
  TempDir dir;
  auto store = OpenStore(dir);
  auto bad = [&](auto edit) {
    OnlineTrainerOptions o = SmallOptions();
    edit(o);
    OnlineTrainer t(store.get(), o, {});
    CHECK(t.Start().code() == StatusCode::kInvalidArgument);
    CHECK(t.RunUntilCaughtUp().code() == StatusCode::kInvalidArgument);
  };
  bad([](OnlineTrainerOptions& o) { o.cpu_share = 0; });
  bad([](OnlineTrainerOptions& o) { o.cpu_share = 1.5; });
  bad([](OnlineTrainerOptions& o) { o.fresh_passes = 0; });
  bad([](OnlineTrainerOptions& o) { o.replay_ratio = -1; });
  bad([](OnlineTrainerOptions& o) { o.publish_fresh_seconds = -1; });
  bad([](OnlineTrainerOptions& o) { o.publish_spacing = -1; });
  bad([](OnlineTrainerOptions& o) { o.publish_spacing = std::numeric_limits<double>::infinity(); });
  bad([](OnlineTrainerOptions& o) { o.batch_size = 0; });
  bad([](OnlineTrainerOptions& o) { o.min_batch_size = 0; });
  bad([](OnlineTrainerOptions& o) { o.streaming_batch_size = 0; });
  bad([](OnlineTrainerOptions& o) { o.catch_up_candidates = kAutoCandidates; });
  bad([](OnlineTrainerOptions& o) { o.sgd.learning_rate = 0; });
  bad([](OnlineTrainerOptions& o) { o.initial.model.dim = 3; });
  CHECK(ParseReplayWeighting("unique").value() == ReplayWeighting::kByUniqueTriple);
  CHECK(ParseReplayWeighting("observation").value() == ReplayWeighting::kByObservation);
  CHECK_FALSE(ParseReplayWeighting("sometimes").ok());

  OnlineTrainer t(store.get(), SmallOptions(), {});
  REQUIRE(t.Start().ok());
  CHECK(t.Start().code() == StatusCode::kNotReady);
  CHECK(t.RunUntilCaughtUp().code() == StatusCode::kNotReady);
  CHECK(t.Stats().running);
  t.Stop();
  t.Stop();
  CHECK_FALSE(t.Stats().running);
}

}  // namespace

TEST_CASE("a probe's filtered question equals the brute-force one and asks the store about a bounded number",
          "[online][calibration]") {
  std::mt19937 gen(7);
  for (int trial = 0; trial < 300; ++trial) {
    const size_t n = trial % 3 == 0 ? 1 + gen() % 40 : 300 + gen() % 3000;
    std::vector<float> scores(n);
    // Few distinct values, so that ties with the answer occur.
    for (float& x : scores) x = static_cast<float>(static_cast<int>(gen() % 50) - 25) * 0.5f;
    const uint32_t answer = static_cast<uint32_t>(gen() % n);
    // Known sets from none to nearly all, and all.
    const unsigned known_per_mille = trial % 5 == 4 ? 1000 : static_cast<unsigned>(gen() % 1000);
    std::vector<char> known(n);
    for (size_t e = 0; e < n; ++e) known[e] = gen() % 1000 < known_per_mille;
    known[answer] = 0;
    std::vector<float> s = scores;
    auto q = FilteredQuestion(&s, answer, [&](uint32_t e) { return known[e] != 0; });
    // Fewer candidates than the walk's bound: always decided.
    REQUIRE(q.has_value());
    float want_top = scores[answer];
    for (size_t e = 0; e < n; ++e) {
      if (e != answer && !known[e]) want_top = std::max(want_top, scores[e]);
    }
    INFO("trial " << trial << " n " << n);
    CHECK(q->first == want_top);
    CHECK(q->second == !(want_top > scores[answer]));
    // The known candidates removed are among the 256 best; the answer stays.
    CHECK(n - s.size() <= 256);
    CHECK(std::count(s.begin(), s.end(), scores[answer]) >= 1);
  }
  // Candidate e scores e; `ask` counts the store's questions.
  auto ramp = [](size_t n) {
    std::vector<float> v(n);
    for (size_t e = 0; e < n; ++e) v[e] = static_cast<float>(e);
    return v;
  };
  size_t asked = 0;
  auto ask = [&asked](std::vector<float>* s, uint32_t answer, auto known) {
    asked = 0;
    return FilteredQuestion(s, answer, [&](uint32_t e) {
      ++asked;
      return known(e);
    });
  };
  // The answer ranked last among 100,000 candidates the store does not know:
  // the 256 best are asked about, not the 99,999 above the answer.
  std::vector<float> s = ramp(100000);
  auto q = ask(&s, 0, [](uint32_t) { return false; });
  REQUIRE(q.has_value());
  CHECK(q->first == 99999.0f);
  CHECK_FALSE(q->second);
  CHECK(asked == 256);
  CHECK(s.size() == 100000);
  // The store knows the 300 best of 1,000: the walk goes on past the 256
  // best to the first unknown one, 699, which beats the answer.
  s = ramp(1000);
  q = ask(&s, 0, [](uint32_t e) { return e >= 700; });
  REQUIRE(q.has_value());
  CHECK(q->first == 699.0f);
  CHECK_FALSE(q->second);
  CHECK(asked == 256 + 45);  // the 256 best, then 743 down to 699
  CHECK(s.size() == 1000 - 256);
  // It knows every one above the answer: a tie with the answer is no loss.
  s = ramp(1000);
  q = ask(&s, 500, [](uint32_t e) { return e > 500; });
  REQUIRE(q.has_value());
  CHECK(q->first == 500.0f);
  CHECK(q->second);
  // More known ones below the best than the walk's bound: left out, having
  // asked about no more than the bound.
  s = ramp(20000);
  q = ask(&s, 0, [](uint32_t e) { return e >= 10000; });
  CHECK_FALSE(q.has_value());
  CHECK(asked == kFilteredChecked + kFilteredWalk);
}
