// `robocse experiment NAME --data DIR --out DIR [--json]`: the paper's
// experiments (triple-generalization, environment-generalization, memory)
// and the dispatch of every experiment registered in experiment.h.
//
// Each run writes DIR/results.json and DIR/report.md; tools/plot_paper.py
// draws the figures from results.json.
#include <chrono>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <map>
#include <memory>
#include <nlohmann/json.hpp>
#include <sstream>
#include <string>
#include <vector>

#include "robocse/command.h"
#include "robocse/recipe_flags.h"
#include "robocse/eval.h"
#include "robocse/experiment.h"
#include "robocse/experiments.h"
#include "robocse/snapshot.h"
#include "robocse/train.h"

namespace robocse::cli {

std::vector<CommandInfo>& Experiments() {
  static std::vector<CommandInfo> experiments;
  return experiments;
}

}  // namespace robocse::cli

namespace {

using namespace robocse;
using json = nlohmann::json;

// Flags every paper experiment shares.
struct PaperArgs {
  std::string name;
  std::string data, out;
  bool json_out = false;
  bool quiet = false;
  TrainOptions train = RecipeOptions(TrainRecipe::kRoboCSE2019);
  // The paper's recipe by default; flags given override the recipe's values.
  std::string recipe = "robocse2019";
  std::unique_ptr<cli::RecipeFlags> flags;
  CLI::Option* mode_option = nullptr;
  CLI::Option* dim_option = nullptr;
  std::string mode = "negative";
  // triple-generalization
  TripleGeneralizationOptions tg;
  // --grid KEY=V1,V2,...: settings selected per fold on validation data.
  std::vector<std::string> grid;
  // environment-generalization
  EnvironmentGeneralizationOptions eg;
  // memory
  MemoryOptions memory;
};

int Fail(const std::string& name, const Status& s) {
  std::fprintf(stderr, "robocse experiment %s: %s\n", name.c_str(), s.ToString().c_str());
  return cli::kExitFailure;
}

// The command line of this process, for the report.
std::string CommandLine() {
  std::ifstream in("/proc/self/cmdline", std::ios::binary);
  std::string all((std::istreambuf_iterator<char>(in)), std::istreambuf_iterator<char>());
  std::string out;
  bool first = true;
  size_t start = 0;
  for (size_t i = 0; i <= all.size(); ++i) {
    if (i == all.size() || all[i] == '\0') {
      if (i > start) {
        std::string arg = all.substr(start, i - start);
        if (first) {
          arg = std::filesystem::path(arg).filename().string();
          first = false;
        }
        out += (out.empty() ? "" : " ") + arg;
      }
      start = i + 1;
    }
  }
  return out;
}

json SettingsJson(const PaperArgs& a) {
  const TrainOptions& o = a.train;
  return {{"model", std::string(ModelKindName(o.model.kind))},
          {"dim", o.model.dim},
          {"init_scale", o.model.init_scale},
          {"mode", std::string(TrainModeName(o.sgd.mode))},
          {"negatives", o.sgd.negatives},
          {"corrupt_relations", o.sgd.corrupt_relations},
          {"filter_negatives", o.sgd.filter_negatives},
          {"lr", o.sgd.learning_rate},
          {"l2", o.sgd.l2},
          {"n3", o.sgd.n3},
          {"relation_softmax", o.sgd.relation_softmax},
          {"recipe", a.recipe},
          {"reciprocal", o.model.reciprocal},
          {"epochs", o.epochs},
          {"batch", o.batch_size},
          {"eval_every", o.eval_every},
          {"patience", o.patience},
          {"threads", o.threads},
          {"seed", o.seed}};
}

// Trains with TrainOffline, early stopping on `valid` filtered by train +
// valid; seed = base seed + run. Records each run's facts in `runs`.
ModelTrainer MakeTrainer(const PaperArgs& a, json* runs, const TrainOptions& base = {},
                         const std::string& setting = "") {
  const bool own = !setting.empty();
  return [&a, runs, base, own, setting](const std::vector<Triple>& train,
                                        const std::vector<Triple>& valid, size_t ne, size_t nr,
                                        uint32_t run) -> Result<Model> {
    TrainOptions o = own ? base : a.train;
    o.seed = o.seed + run;
    KnownTriples known;
    known.Add(train);
    known.Add(valid);
    ROBOCSE_ASSIGN_OR_RETURN(TrainResult r, TrainOffline(train, valid, valid.empty() ? nullptr : &known,
                                                         ne, nr, o));
    runs->push_back({{"run", run},
                     {"setting", setting},
                     {"train_observations", train.size()},
                     {"epochs_run", r.epochs_run},
                     {"best_epoch", r.best_epoch},
                     {"best_valid_mrr", r.best_valid_mrr},
                     {"seconds", r.seconds}});
    if (!a.quiet) {
      std::fprintf(stderr,
                   "robocse experiment %s: run %u%s%s: %zu observations, %u epochs (best %u, "
                   "valid MRR %.3f) in %.1fs\n",
                   a.name.c_str(), run, own ? " " : "", setting.c_str(), train.size(), r.epochs_run,
                   r.best_epoch, r.best_valid_mrr, r.seconds);
    }
    return std::move(r.model);
  };
}

// The settings of --select-on-valid: the product of every --grid
// KEY=V1,V2,... over the base options, each named "KEY=V ..." in the order
// the grids were given.
Result<std::vector<std::pair<std::string, TrainOptions>>> ExpandGrid(
    const TrainOptions& base, const std::vector<std::string>& grids) {
  std::vector<std::pair<std::string, TrainOptions>> out = {{"", base}};
  for (const std::string& g : grids) {
    const size_t eq = g.find('=');
    if (eq == std::string::npos || eq == 0 || eq + 1 == g.size()) {
      return Status::InvalidArgument("--grid wants KEY=V1,V2,... (got '" + g + "')");
    }
    const std::string key = g.substr(0, eq);
    std::vector<std::string> values;
    std::stringstream ss(g.substr(eq + 1));
    for (std::string v; std::getline(ss, v, ',');) {
      if (!v.empty()) values.push_back(v);
    }
    std::vector<std::pair<std::string, TrainOptions>> next;
    for (const auto& [name, o] : out) {
      for (const std::string& v : values) {
        TrainOptions x = o;
        try {
          if (key == "mode") {
            ROBOCSE_ASSIGN_OR_RETURN(x.sgd.mode, ParseTrainMode(v));
          } else if (key == "l2") {
            x.sgd.l2 = std::stof(v);
          } else if (key == "n3") {
            x.sgd.n3 = std::stof(v);
          } else if (key == "lr") {
            x.sgd.learning_rate = std::stof(v);
          } else if (key == "relation-softmax") {
            x.sgd.relation_softmax = std::stof(v);
          } else if (key == "dim") {
            x.model.dim = static_cast<uint32_t>(std::stoul(v));
          } else if (key == "epochs") {
            x.epochs = static_cast<uint32_t>(std::stoul(v));
          } else if (key == "negatives") {
            x.sgd.negatives = static_cast<uint32_t>(std::stoul(v));
          } else if (key == "init-scale") {
            x.model.init_scale = std::stof(v);
          } else {
            return Status::InvalidArgument("--grid: unknown key '" + key +
                                           "' (mode, l2, n3, lr, relation-softmax, dim, epochs, "
                                           "negatives, init-scale)");
          }
        } catch (const std::exception&) {
          return Status::InvalidArgument("--grid " + key + ": bad value '" + v + "'");
        }
        next.emplace_back(name + (name.empty() ? "" : " ") + key + "=" + v, x);
      }
    }
    if (next.empty()) return Status::InvalidArgument("--grid " + key + ": no value");
    out = std::move(next);
  }
  return out;
}

int Finish(const PaperArgs& a, const std::string& results, const json& runs, double seconds) {
  json j = json::parse(results);
  j["command"] = CommandLine();
  if (a.name != "memory") {
    j["settings"] = SettingsJson(a);
    j["runs"] = runs;
  }
  j["seconds"] = seconds;
  const std::string text = j.dump(2);
  const std::string report = ExperimentReportMarkdown(j.dump(), j["command"].get<std::string>());
  std::error_code ec;
  std::filesystem::create_directories(a.out, ec);
  for (const auto& [file, body] : {std::pair{std::string("results.json"), text + "\n"},
                                   std::pair{std::string("report.md"), report}}) {
    const std::string path = a.out + "/" + file;
    std::ofstream f(path);
    f << body;
    if (!f) return Fail(a.name, Status::IOError("cannot write " + path));
  }
  std::printf("%s", a.json_out ? (text + "\n").c_str() : report.c_str());
  if (!a.quiet) std::fprintf(stderr, "robocse experiment %s: wrote %s/results.json and report.md\n",
                             a.name.c_str(), a.out.c_str());
  return cli::kExitOk;
}

int RunPaper(PaperArgs& a) {
  const auto t0 = std::chrono::steady_clock::now();
  if (a.name != "memory") {
    auto recipe = ParseTrainRecipe(a.recipe);
    if (!recipe.ok()) return Fail(a.name, recipe.status());
    TrainOptions base = RecipeOptions(*recipe);
    base.model.dim = 100;  // the paper's d, whichever the recipe
    a.flags->Apply(base);
    a.train.model.reciprocal = base.model.reciprocal;
    a.train.sgd.candidates = base.sgd.candidates;
    a.train.sgd.mode = base.sgd.mode;
    if (a.mode_option->count() > 0) {
      auto mode = ParseTrainMode(a.mode);
      if (!mode.ok()) return Fail(a.name, mode.status());
      a.train.sgd.mode = *mode;
    }
  }
  if (Status s = ValidateTrainOptions(a.train); !s.ok()) return Fail(a.name, s);
  auto data = LoadExperimentData(a.data);
  if (!data.ok()) return Fail(a.name, data.status());
  json runs = json::array();
  Result<std::string> results = Status::Internal("unknown experiment");
  if (a.name == "triple-generalization") {
    if (data->layout == "env") {
      return Fail(a.name, Status::InvalidArgument(a.data + " is env data; give a dataset folder"));
    }
    if (a.grid.empty()) {
      results = RunTripleGeneralization(*data, a.tg, MakeTrainer(a, &runs));
    } else {
      auto grid = ExpandGrid(a.train, a.grid);
      if (!grid.ok()) return Fail(a.name, grid.status());
      std::vector<NamedTrainer> settings;
      for (const auto& [name, options] : *grid) {
        if (Status s = ValidateTrainOptions(options); !s.ok()) {
          return Fail(a.name, Status::InvalidArgument(name + ": " + s.ToString()));
        }
        settings.push_back({name, MakeTrainer(a, &runs, options, name)});
      }
      results = RunTripleGeneralization(*data, a.tg, settings);
    }
  } else if (a.name == "environment-generalization") {
    if (data->layout != "env") {
      return Fail(a.name, Status::InvalidArgument(
                              a.data + " carries no environment ids; give a TSV file with a 4th "
                              "column (env), e.g. from examples/household/simulate.py"));
    }
    results = RunEnvironmentGeneralization(*data, a.eg, MakeTrainer(a, &runs));
  } else if (a.name == "memory") {
    a.memory.hold_snapshot = [](const ExperimentData& d, const Model& m) -> std::shared_ptr<const void> {
      std::string bytes;
      {
        Snapshot s(SnapshotMeta{}, d.entities, d.relations, m);
        bytes = EncodeSnapshot(s);
      }
      auto decoded = DecodeSnapshot(bytes);
      if (!decoded.ok()) return nullptr;
      return *decoded;
    };
    results = RunMemory(*data, a.memory);
  }
  if (!results.ok()) return Fail(a.name, results.status());
  const double secs =
      std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  return Finish(a, *results, runs, secs);
}

// Adds the flags of the paper experiment `name` to `app`.
cli::Runner SetupPaper(const std::string& name, CLI::App& app) {
  auto a = std::make_shared<PaperArgs>();
  a->name = name;
  TrainOptions& o = a->train;
  o.model.dim = 100;  // the paper's d ((117 + 3) x d x 8 = 96 KB)
  a->flags = std::make_unique<cli::RecipeFlags>(&o);
  cli::RecipeFlags& f = *a->flags;
  app.add_option("--data", a->data,
                 name == "environment-generalization"
                     ? "TSV of head, relation, tail, env (room type = text after the last '_')"
                     : "Dataset folder (fold_k/ + gt.txt, or train/valid/test [+ *_counts.txt])")
      ->required();
  app.add_option("--out", a->out, "Folder for results.json and report.md")->required();
  app.add_flag("--json", a->json_out, "Print results.json on stdout instead of the report");
  app.add_flag("--quiet", a->quiet, "No progress on stderr");
  if (name == "memory") {
    app.add_option("--dims", a->memory.dims, "Dimensions measured")->delimiter(',')->capture_default_str();
    app.add_option("--scale-entities", a->memory.scale_entities, "Synthetic entity counts measured")
        ->delimiter(',')->capture_default_str();
  } else {
    app.add_option("--recipe", a->recipe,
                   "robocse2019 (the paper's negative sampling) or default (robocse train's: "
                   "1-vs-all, N3, reciprocal relations, relation prediction); the flags below "
                   "override it, their defaults shown are the paper's")
        ->capture_default_str();
    f.Add(app, "--dim", [](TrainOptions& t) -> auto& { return t.model.dim; },
          "Embedding dimension (the paper: 100)");
    f.Add(app, "--epochs", [](TrainOptions& t) -> auto& { return t.epochs; }, "Maximum epochs per run");
    a->mode_option = app.add_option("--mode", a->mode,
                                    "negative (sampling, RoboCSE) or 1vsall (softmax over every "
                                    "entity per query); default: the recipe's")
                         ->capture_default_str();
    f.Add(app, "--n3", [](TrainOptions& t) -> auto& { return t.sgd.n3; }, "1vsall: N3 regularizer weight");
    f.Add(app, "--relation-softmax", [](TrainOptions& t) -> auto& { return t.sgd.relation_softmax; },
          "1vsall: weight of a third, (h,?,t) query per positive scored against every relation (0: off)");
    f.Add(app, "--negatives", [](TrainOptions& t) -> auto& { return t.sgd.negatives; },
          "Filtered negatives per positive");
    f.Add(app, "--lr", [](TrainOptions& t) -> auto& { return t.sgd.learning_rate; }, "AdaGrad learning rate");
    app.add_flag("--corrupt-relations", o.sgd.corrupt_relations,
                 "Also corrupt relations (one negative in three)");
    f.Add(app, "--init-scale", [](TrainOptions& t) -> auto& { return t.model.init_scale; },
          "Stddev of initial parameters");
    f.Add(app, "--l2", [](TrainOptions& t) -> auto& { return t.sgd.l2; }, "L2 weight");
    f.Add(app, "--batch", [](TrainOptions& t) -> auto& { return t.batch_size; }, "Positives per step");
    f.Add(app, "--eval-every", [](TrainOptions& t) -> auto& { return t.eval_every; },
          "Epochs between validations (0: never)");
    f.Add(app, "--patience", [](TrainOptions& t) -> auto& { return t.patience; },
          "Validations without improvement before stopping");
    app.add_option("--threads", o.threads, "Hogwild training threads")->capture_default_str();
    app.add_option("--seed", o.seed, "Base seed (run k uses seed + k)")->capture_default_str();
    app.add_option("--max-folds", name == "triple-generalization" ? a->tg.max_folds : a->eg.max_folds,
                   "Run only the first N folds (0: all)")->capture_default_str();
  }
  if (name == "triple-generalization") {
    app.add_option("--folds", a->tg.folds, "'published' or a number k of folds made from the whole data")
        ->capture_default_str();
    app.add_option("--fold-seed", a->tg.fold_seed, "Seed of the made folds")->capture_default_str();
    app.add_option("--grid", a->grid,
                   "KEY=V1,V2,... (repeatable; keys: mode, l2, n3, lr, relation-softmax, dim, "
                   "epochs, negatives, init-scale): train every combination over the other flags "
                   "per fold and keep the one with the best mean MRR* on the fold's validation "
                   "triples (the test triples play no part in the choice)");
  }
  if (name == "environment-generalization") {
    app.add_option("--rooms", a->eg.rooms, "Training rooms per type, the trend's x values")
        ->delimiter(',')->capture_default_str();
    app.add_option("--folds", a->eg.folds, "Folds over rooms")->capture_default_str();
    app.add_option("--fold-seed", a->eg.seed, "Seed of the room shuffles")->capture_default_str();
  }
  return [a] { return RunPaper(*a); };
}

cli::RegisterExperiment reg_tg(
    "triple-generalization",
    "The paper's 5-fold triple generalization: MRR*/Hits@5* per relation and query side against "
    "frequency, type-specific chance and random",
    [](CLI::App& app) { return SetupPaper("triple-generalization", app); });
cli::RegisterExperiment reg_eg(
    "environment-generalization",
    "The paper's environment generalization: MRR*/Hits@5* against training rooms per type, robocse "
    "vs frequency",
    [](CLI::App& app) { return SetupPaper("environment-generalization", app); });
cli::RegisterExperiment reg_mem(
    "memory", "Measured bytes of a model and a snapshot against (|E|+|R|) x d x 8",
    [](CLI::App& app) { return SetupPaper("memory", app); });

cli::Command reg("experiment", "Run an experiment protocol (robocse experiment NAME --help)",
                 [](CLI::App& app) -> cli::Runner {
                   app.require_subcommand(1);
                   auto runners = std::make_shared<std::vector<std::pair<CLI::App*, cli::Runner>>>();
                   for (auto& e : cli::Experiments()) {
                     CLI::App* sub = app.add_subcommand(e.name, e.description);
                     runners->emplace_back(sub, e.setup(*sub));
                   }
                   return [runners]() -> int {
                     for (auto& [sub, run] : *runners) {
                       if (sub->parsed()) return run();
                     }
                     return cli::kExitUsage;
                   };
                 });

}  // namespace
