// A seconds-long run of one fold of triple generalization and of
// environment generalization, through the same path as
// `robocse experiment` (small d and epochs).
#include <unistd.h>

#include <catch2/catch.hpp>
#include <filesystem>
#include <fstream>
#include <nlohmann/json.hpp>

#include "robocse/experiments.h"
#include "robocse/train.h"
#include "temp_dir.h"

using namespace robocse;
using json = nlohmann::json;

namespace {

ModelTrainer SmallTrainer(int* calls) {
  return [calls](const std::vector<Triple>& train, const std::vector<Triple>& valid, size_t ne,
                 size_t nr, uint32_t run) -> Result<Model> {
    ++*calls;
    TrainOptions o;
    o.model.dim = 16;
    o.epochs = 3;
    o.eval_every = 0;
    o.seed = 1 + run;
    (void)valid;
    ROBOCSE_ASSIGN_OR_RETURN(TrainResult r, TrainOffline(train, {}, nullptr, ne, nr, o));
    return std::move(r.model);
  };
}

}  // namespace

TEST_CASE("triple generalization: one fold of robocse-thor-icra2019", "[paper][smoke]") {
  auto d = LoadExperimentData(std::string(ROBOCSE_DATA_DIR) + "/robocse-thor-icra2019");
  REQUIRE(d.ok());
  TripleGeneralizationOptions o;
  o.max_folds = 1;
  int calls = 0;
  auto text = RunTripleGeneralization(*d, o, SmallTrainer(&calls));
  REQUIRE(text.ok());
  CHECK(calls == 1);
  const json j = json::parse(*text);
  CHECK(j["experiment"] == "triple-generalization");
  CHECK(j["folds"].size() == 1);
  size_t all_groups = 0;
  for (const json& g : j["groups"]) {
    for (const char* m : {"robocse", "frequency", "type_chance", "random"}) {
      for (const char* k : {"mrr", "hits5"}) {
        const double x = g["methods"][m][k]["mean"].get<double>();
        CHECK(x >= 0.0);
        CHECK(x <= 1.0);
      }
    }
    CHECK(g["mean_g"].get<double>() >= 1.0);
    if (g["relation"] == "all") {
      ++all_groups;
      CHECK(g["queries"] == 35);
    }
  }
  CHECK(all_groups == 3);
  const std::string md = ExperimentReportMarkdown(*text, "robocse experiment triple-generalization");
  CHECK(md.find("Mann-Whitney") != std::string::npos);
  CHECK(md.find("Word2Vec") != std::string::npos);
}

TEST_CASE("environment generalization: one fold on a small room stream", "[paper][smoke]") {
  const robocse::testing::TempDir tmp("paper-eg");
  const std::string path = tmp.path() + "/obs.tsv";
  {
    std::ofstream f(path);
    const char* types[] = {"kitchen", "bathroom"};
    for (int h = 0; h < 10; ++h) {
      for (const char* t : types) {
        const std::string env = "house" + std::to_string(h) + "_" + t;
        const std::string obj = std::string(t) == "kitchen" ? "cup" : "towel";
        f << obj << "\tinRoom\t" << t << "\t" << env << "\n";
        f << obj << "\tatLocation\tshelf" << (h % 3) << "\t" << env << "\n";
        f << "plate\tinRoom\t" << t << "\t" << env << "\n";
      }
    }
  }
  auto d = LoadExperimentData(path);
  REQUIRE(d.ok());
  EnvironmentGeneralizationOptions o;
  o.max_folds = 1;
  o.rooms = {1, 4, 100};
  int calls = 0;
  auto text = RunEnvironmentGeneralization(*d, o, SmallTrainer(&calls));
  REQUIRE(text.ok());
  const json j = json::parse(*text);
  CHECK(calls == 2);  // 100 rooms per type are more than there are
  REQUIRE(j["trend"].size() == 2);
  CHECK(j["trend"][0]["rooms"] == 1);
  CHECK(j["trend"][1]["rooms"] == 4);
  const double unseen1 = j["trend"][0]["test_triples_unseen_in_training"]["mean"].get<double>();
  const double unseen4 = j["trend"][1]["test_triples_unseen_in_training"]["mean"].get<double>();
  CHECK(unseen4 <= unseen1);
  CHECK(ExperimentReportMarkdown(*text, "x").find("rooms/type") != std::string::npos);
}

TEST_CASE("memory: the measured heap of a model is its parameter bytes", "[paper]") {
  auto d = LoadExperimentData(std::string(ROBOCSE_DATA_DIR) + "/robocse-thor-icra2019");
  REQUIRE(d.ok());
  MemoryOptions o;
  o.dims = {100};
  o.scale_entities = {20000};
  auto text = RunMemory(*d, o);
  REQUIRE(text.ok());
  const json j = json::parse(*text);
  REQUIRE(j["rows"].size() == 2);
  const json& thor = j["rows"][0];
  CHECK(thor["paper_formula_bytes"] == 96000);  // the paper's 96 KB
  CHECK(thor["float32_formula_bytes"] == 48000);
  CHECK(thor["parameter_bytes"] == 48000);
#if !defined(__SANITIZE_ADDRESS__)
  if (AllocatedBytes() > 0) {  // glibc's allocator accounting is there
    for (const json& r : j["rows"]) {
      const int64_t heap = r["model_heap_bytes"].get<int64_t>();
      const int64_t params = r["parameter_bytes"].get<int64_t>();
      CHECK(heap >= params);
      CHECK(heap <= params + params / 100 + 4096);
    }
  }
#endif
}
