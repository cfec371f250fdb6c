// The data loaders and fold protocols of the paper's experiments: held-out
// triples never reach training, rooms never straddle train and test.
#include <unistd.h>

#include <catch2/catch.hpp>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <set>
#include <unordered_set>

#include "robocse/experiments.h"
#include "temp_dir.h"

using namespace robocse;

namespace {

const std::string kData = ROBOCSE_DATA_DIR;

std::set<Triple> Set(const std::vector<Triple>& xs) { return {xs.begin(), xs.end()}; }

void CheckHeldOut(const Fold& f) {
  const std::set<Triple> train = Set(f.train);
  for (const Triple& x : f.valid) CHECK(train.count(x) == 0);
  for (const Triple& x : f.test) CHECK(train.count(x) == 0);
  const std::set<Triple> valid = Set(f.valid);
  for (const Triple& x : f.test) CHECK(valid.count(x) == 0);
}

}  // namespace

TEST_CASE("robocse-thor-icra2019 loads its published folds", "[paper]") {
  auto d = LoadExperimentData(kData + "/robocse-thor-icra2019");
  REQUIRE(d.ok());
  CHECK(d->layout == "folds");
  CHECK(d->entities.size() == 117);  // entities.txt, 16 of them never observed
  CHECK(d->relations.size() == 3);
  CHECK(d->counts.total() == 14759);
  CHECK(d->counts.distinct() == 352);
  CHECK(d->has_counts);
  REQUIRE(d->folds.size() == 5);
  const size_t train_sizes[] = {11487, 11387, 12459, 11957, 11863};
  for (size_t k = 0; k < 5; ++k) {
    const Fold& f = d->folds[k];
    CHECK(f.train.size() == train_sizes[k]);
    CHECK(Set(f.train).size() == 282);
    CHECK(f.valid.size() == 35);
    CHECK(f.test.size() == 35);
    CheckHeldOut(f);
  }
}

TEST_CASE("made triple folds keep every held-out triple out of training", "[paper]") {
  auto d = LoadExperimentData(kData + "/robocse-thor-icra2019");
  REQUIRE(d.ok());
  const std::vector<Fold> folds = MakeTripleFolds(d->counts, 5, 7);
  REQUIRE(folds.size() == 5);
  std::set<Triple> all_held;
  for (const Fold& f : folds) {
    CheckHeldOut(f);
    // Training holds every observation of the other triples.
    CHECK(f.train.size() + [&] {
      uint64_t n = 0;
      for (const auto* s : {&f.valid, &f.test}) {
        for (const Triple& x : *s) n += d->counts.Count(x);
      }
      return n;
    }() == d->counts.total());
    CHECK(f.valid.size() + f.test.size() >= 70);
    CHECK(f.valid.size() + f.test.size() <= 71);
    for (const auto* s : {&f.valid, &f.test}) {
      for (const Triple& x : *s) CHECK(all_held.insert(x).second);  // parts are disjoint
    }
  }
  CHECK(all_held.size() == 352);  // and cover every distinct triple
  // Deterministic for a seed.
  CHECK(MakeTripleFolds(d->counts, 5, 7)[2].test == folds[2].test);
}

TEST_CASE("robocse-thor-u and robocse-vhplus layouts", "[paper]") {
  auto u = LoadExperimentData(kData + "/robocse-thor-u");
  REQUIRE(u.ok());
  CHECK(u->layout == "split");
  CHECK_FALSE(u->has_counts);  // every triple once
  CHECK(u->counts.distinct() == 1964);
  REQUIRE(u->folds.size() == 1);
  CHECK(u->folds[0].train.size() == 1580);
  CHECK(u->folds[0].test.size() == 192);
  CheckHeldOut(u->folds[0]);

  auto v = LoadExperimentData(kData + "/robocse-vhplus");
  REQUIRE(v.ok());
  CHECK(v->layout == "split+counts");
  CHECK(v->has_counts);
  CHECK(v->counts.total() == 350895);
  CHECK(v->counts.distinct() == 4240);
  CHECK(v->counts.max_count() == 9942);
  REQUIRE(v->folds.size() == 1);
  CHECK(v->folds[0].train.size() == 282852);
  CHECK(v->folds[0].test.size() == 419);
  CheckHeldOut(v->folds[0]);
}

TEST_CASE("environment folds keep rooms whole and balanced", "[paper]") {
  const robocse::testing::TempDir tmp("paper-env");
  const std::string path = tmp.path() + "/obs.tsv";
  {
    std::ofstream f(path);
    // 12 kitchens and 10 bathrooms; each room sees its own object.
    for (int h = 0; h < 12; ++h) {
      f << "cup" << h << "\tinRoom\tkitchen\thouse" << h << "_kitchen\n";
      f << "cup\tinRoom\tkitchen\thouse" << h << "_kitchen\n";
      if (h < 10) f << "towel\tinRoom\tbathroom\thouse" << h << "_bathroom\n";
    }
  }
  auto d = LoadExperimentData(path);
  REQUIRE(d.ok());
  CHECK(d->layout == "env");
  CHECK(d->env_names.size() == 22);
  CHECK(RoomTypeOf("house3_living_room") == "room");
  CHECK(RoomTypeOf("house3_kitchen") == "kitchen");
  auto s = MakeEnvFolds(*d, 5, 3);
  REQUIRE(s.ok());
  CHECK(s->types == std::vector<std::string>{"bathroom", "kitchen"});
  CHECK(s->rooms_per_type == 10);  // balanced to the smaller type
  std::set<uint32_t> tested;
  for (const EnvFold& f : s->folds) {
    std::set<uint32_t> train;
    for (size_t t = 0; t < f.train.size(); ++t) {
      CHECK(f.train[t].size() == 8);
      for (uint32_t e : f.train[t]) {
        CHECK(s->env_type[e] == t);
        train.insert(e);
      }
    }
    CHECK(f.valid.size() == 2);  // one room of each type
    CHECK(f.test.size() == 2);
    for (uint32_t e : f.test) {
      CHECK(train.count(e) == 0);
      CHECK(tested.insert(e).second);  // each room is tested in one fold
    }
    for (uint32_t e : f.valid) CHECK(train.count(e) == 0);
  }
  CHECK_FALSE(MakeEnvFolds(*d, 6, 3).ok());  // 10 rooms cannot make 6 folds of >= 2
}
