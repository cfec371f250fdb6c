// TrainerLink over a real Store and Publisher: the trainer publishes
// through the Publisher, hears of acknowledged batches, stops for a
// restore without publishing over the restored model, resumes from it, and
// its counters add up over every trainer it ran.
#include <catch2/catch.hpp>

#include <chrono>
#include <memory>
#include <string>
#include <thread>
#include <vector>

#include "robocse/publisher.h"
#include "robocse/store.h"
#include "robocse/trainer_link.h"

#include "temp_dir.h"

namespace {

using namespace robocse;
using robocse::testing::TempDir;

constexpr double kPatience = 240;  // a bound on a stuck trainer, not a speed target

template <typename Pred>
bool WaitFor(Pred pred, double seconds = kPatience) {
  const auto deadline = std::chrono::steady_clock::now() + std::chrono::duration<double>(seconds);
  while (std::chrono::steady_clock::now() < deadline) {
    if (pred()) return true;
    std::this_thread::sleep_for(std::chrono::milliseconds(5));
  }
  return pred();
}

Seq ObserveFile(Store* store, const std::string& file, size_t max_lines) {
  Vocabulary e, r;
  auto f = ReadTripleFile(std::string(ROBOCSE_DATA_DIR) + "/" + file, &e, &r, UnknownNames::kAdd);
  REQUIRE(f.ok());
  ObserveBatch b;
  b.source = "robot";
  for (const Triple& x : f->triples) {
    if (b.triples.size() == max_lines) break;
    b.triples.push_back(TripleNames(x, e, r));
  }
  auto o = store->Observe(b);
  REQUIRE(o.ok());
  return o->last_seq;
}

OnlineTrainerOptions SmallOptions() {
  OnlineTrainerOptions o;
  o.initial.model.dim = 16;
  o.initial.epochs = 5;
  o.batch_size = 64;
  o.publish_every_seconds = 0.02;
  o.cpu_share = 1.0;
  return o;
}

}  // namespace

TEST_CASE("trainer link: trains, publishes through the publisher, and hands over around a restore",
          "[online]") {
  TempDir dir;
  auto store = Store::Open(dir.db(), StoreOptions{});
  REQUIRE(store.ok());
  auto publisher = Publisher::Open(store->get(), PublisherOptions{});
  REQUIRE(publisher.ok());
  Publisher* pub = publisher->get();
  const Seq first = ObserveFile(store->get(), "robocse-thor-u/train.txt", 600);

  TrainerLink link(SmallOptions(), store->get(), pub);
  REQUIRE(link.Start().ok());
  // The first pass is published through the publisher, serve-first.
  REQUIRE(WaitFor([&] { return pub->Latest() != nullptr; }));
  CHECK(pub->Latest()->meta().trained_through_seq == first);

  // An acknowledged batch reaches a served version.
  const Seq second = ObserveFile(store->get(), "robocse-thor-u/test.txt", 200);
  link.NoteAcknowledged(second);
  REQUIRE(WaitFor([&] { return pub->Latest()->meta().trained_through_seq >= second; }));
  // The trainer counts a publish once the Publisher has returned.
  REQUIRE(WaitFor([&] { return link.Totals().publishes >= 2; }));
  const OnlineStats before = link.Totals();
  CHECK(before.running);
  CHECK(before.publishes >= 2);
  CHECK(before.sgd_updates > 0);

  // A restore: the trainer stops without publishing; the restored model is
  // the one served; a new trainer resumes from it.
  link.BeforeRestore();
  const uint64_t publishes_paused = pub->publishes();
  std::shared_ptr<const Snapshot> restored_from = pub->Latest();
  SnapshotMeta meta = restored_from->meta();
  meta.training_steps = 12345;
  auto restored = std::make_shared<const Snapshot>(meta, restored_from->entities(), restored_from->relations(),
                                                   restored_from->model());
  Result<uint64_t> v = pub->Publish(restored);
  REQUIRE(v.ok());
  std::this_thread::sleep_for(std::chrono::milliseconds(50));
  CHECK(pub->publishes() == publishes_paused + 1);  // nothing from the stopped trainer
  CHECK(pub->Latest()->meta().version == *v);
  CHECK(link.Totals().running == false);
  link.AfterRestore(pub->Latest());

  const Seq third = ObserveFile(store->get(), "robocse-thor-u/valid.txt", 100);
  link.NoteAcknowledged(third);
  REQUIRE(WaitFor([&] { return pub->Latest()->meta().trained_through_seq >= third; }));
  // The new trainer started from the restored model (its step count).
  CHECK(pub->Latest()->meta().training_steps > 12345);
  REQUIRE(WaitFor([&] { return link.Totals().publishes > before.publishes; }));
  const OnlineStats after = link.Totals();
  CHECK(after.running);
  // Counters cover both trainers.
  CHECK(after.sgd_updates > before.sgd_updates);
  CHECK(after.publishes > before.publishes);
  link.Stop();
  CHECK_FALSE(link.Totals().running);
  REQUIRE(pub->FlushPersists().ok());
  CHECK(store->get()->SnapshotVersions().back() == pub->Latest()->meta().version);
}
