// `robocse train`: trains a model offline from triple files and writes a
// snapshot file.
#include <chrono>
#include <functional>
#include <stdexcept>
#include <utility>
#include <vector>
#include <cstdio>
#include <memory>
#include <optional>
#include <string>

#include "robocse/command.h"
#include "robocse/recipe_flags.h"
#include "robocse/eval.h"
#include "robocse/snapshot.h"
#include "robocse/train.h"
#include "robocse/triples.h"

namespace {

using namespace robocse;

struct TrainArgs {
  std::string train, valid, out, init;
  std::vector<std::string> known;
  std::string recipe = "default";
  std::string kind = "analogy";
  std::string mode = std::string(TrainModeName(TrainOptions{}.sgd.mode));
  std::string candidates = "auto";
  bool counts = false;
  bool quiet = false;
  bool no_filter = false;
  bool no_reciprocal = false;
  TrainOptions options;
  CLI::Option* kind_option = nullptr;
  CLI::Option* dim_option = nullptr;
  CLI::Option* mode_option = nullptr;
  CLI::Option* candidates_option = nullptr;
  CLI::Option* epochs_option = nullptr;
  CLI::Option* batch_option = nullptr;
  CLI::Option* n3_option = nullptr;
  CLI::Option* eval_every_option = nullptr;
  std::unique_ptr<cli::RecipeFlags> flags;
};

int Fail(const Status& s) {
  std::fprintf(stderr, "robocse train: %s\n", s.ToString().c_str());
  return cli::kExitFailure;
}

int RunTrain(TrainArgs& a) {
  auto recipe = ParseTrainRecipe(a.recipe);
  if (!recipe.ok()) return Fail(recipe.status());
  const TrainOptions base = RecipeOptions(*recipe);
  a.flags->Apply(base);
  auto kind = ParseModelKind(a.kind);
  if (!kind.ok()) return Fail(kind.status());
  TrainOptions& o = a.options;
  o.sgd.mode = base.sgd.mode;
  if (a.mode_option->count() > 0) {
    auto mode = ParseTrainMode(a.mode);
    if (!mode.ok()) return Fail(mode.status());
    o.sgd.mode = *mode;
  }
  a.mode = std::string(TrainModeName(o.sgd.mode));
  o.sgd.candidates = base.sgd.candidates;
  if (a.candidates_option->count() > 0 && a.candidates != "auto") {
    try {
      size_t used = 0;
      const unsigned long c = std::stoul(a.candidates, &used);
      if (used != a.candidates.size() || c >= kAutoCandidates) throw std::invalid_argument("");
      o.sgd.candidates = static_cast<uint32_t>(c);
    } catch (const std::exception&) {
      return Fail(Status::InvalidArgument("--candidates takes auto or a count, not '" +
                                          a.candidates + "'"));
    }
  } else if (a.candidates_option->count() > 0) {
    o.sgd.candidates = kAutoCandidates;
  }
  o.model.kind = *kind;
  o.model.reciprocal = base.model.reciprocal && !a.no_reciprocal;
  o.sgd.filter_negatives = !a.no_filter;
  // Without validation there is no early stop: the default recipe's epoch
  // bound then becomes the 2019 recipe's fixed count.
  if (a.valid.empty() && a.epochs_option->count() == 0 && *recipe == TrainRecipe::kDefault) {
    o.epochs = RecipeOptions(TrainRecipe::kRoboCSE2019).epochs;
  }
  if (Status s = ValidateTrainOptions(o); !s.ok()) return Fail(s);

  // --init: the file's names keep their ids, and its model's kind,
  // dimension and init scale stand; names it lacks are added with fresh rows.
  Vocabulary entities, relations;
  std::optional<Model> start;  // the file's model; the rest of the file is not kept
  if (!a.init.empty()) {
    auto snap = ReadSnapshotFile(a.init);
    if (!snap.ok()) return Fail(snap.status());
    const Snapshot& file = **snap;
    const ModelOptions& m = file.model().options();
    if (a.kind_option->count() > 0 && *kind != m.kind) {
      return Fail(Status::InvalidArgument("--kind " + a.kind + " disagrees with " + a.init +
                                          ", a " + std::string(ModelKindName(m.kind)) + " model"));
    }
    if (a.dim_option->count() > 0 && o.model.dim != m.dim) {
      return Fail(Status::InvalidArgument("--dim " + std::to_string(o.model.dim) +
                                          " disagrees with " + a.init + ", d = " +
                                          std::to_string(m.dim)));
    }
    o.model = m;  // new names' rows are drawn with the file's init scale, recorded as such
    a.kind = std::string(ModelKindName(m.kind));
    entities = file.entities();
    relations = file.relations();
    start = file.model();
  }
  auto train = ReadTripleFile(a.train, &entities, &relations, UnknownNames::kAdd, a.counts);
  if (!train.ok()) return Fail(train.status());
  // The default recipe on a larger graph (robocse/train.h GraphSizeSettings).
  if (const GraphSizeSettings* g =
          *recipe == TrainRecipe::kDefault ? GraphSizeSettingsFor(entities.size()) : nullptr) {
    if (a.dim_option->count() == 0 && !start) o.model.dim = g->dim;
    if (a.batch_option->count() == 0) o.batch_size = g->batch_size;
    if (g->n3 && a.n3_option->count() == 0) o.sgd.n3 = *g->n3;
    if (g->eval_every && a.eval_every_option->count() == 0) o.eval_every = *g->eval_every;
  }
  std::vector<Triple> valid;
  size_t valid_skipped = 0;
  if (!a.valid.empty()) {
    auto v = ReadTripleFile(a.valid, &entities, &relations, UnknownNames::kSkip);
    if (!v.ok()) return Fail(v.status());
    valid = std::move(v->triples);
    valid_skipped = v->skipped;
  }
  if (!a.quiet) {
    const uint32_t c = ResolveCandidates(o.sgd.candidates, entities.size());
    const std::string scheme =
        o.sgd.mode == TrainMode::kNegativeSampling
            ? std::to_string(o.sgd.negatives) + " negatives"
            : (c == 0 ? std::string("every entity a candidate")
                      : std::to_string(c) + " sampled candidates");
    std::fprintf(stderr,
                 "robocse train: %zu training triples, %zu entities, %zu relations; %zu "
                 "validation triples (%zu skipped for unknown names); recipe %s: %s%s d=%u, %s "
                 "(%s), %u epochs at most, %u threads\n",
                 train->triples.size(), entities.size(), relations.size(), valid.size(),
                 valid_skipped, a.recipe.c_str(), a.kind.c_str(),
                 o.model.reciprocal ? " reciprocal" : "", o.model.dim, a.mode.c_str(),
                 scheme.c_str(), o.epochs, o.threads);
  }
  // Filtering for validation: train + valid + any --known files.
  KnownTriples known;
  known.Add(train->triples);
  known.Add(valid);
  for (const auto& f : a.known) {
    auto k = ReadTripleFile(f, &entities, &relations, UnknownNames::kSkip);
    if (!k.ok()) return Fail(k.status());
    known.Add(k->triples);
  }
  const ProgressFn progress = a.quiet ? ProgressFn{} : StderrProgress();
  auto result = start ? TrainOfflineFrom(std::move(*start), train->triples, valid, &known,
                                         entities.size(), relations.size(), o, progress)
                      : TrainOffline(train->triples, valid, &known, entities.size(),
                                     relations.size(), o, progress);
  if (!result.ok()) return Fail(result.status());

  SnapshotMeta meta;
  meta.created_unix_ms = std::chrono::duration_cast<std::chrono::milliseconds>(
                             std::chrono::system_clock::now().time_since_epoch())
                             .count();
  meta.training_steps = result->training_steps;
  auto& hp = meta.hyperparameters;
  RecordTrainOptions(o, &*result, &hp);
  hp["recipe"] = a.recipe;
  if (!valid.empty()) {
    // Probabilities calibrated on the validation triples, held out of training.
    meta.calibration = FitCalibration(result->model, valid, known);
  }
  hp["train_file"] = a.train;
  if (!a.init.empty()) hp["init_file"] = a.init;
  Snapshot snap(std::move(meta), std::move(entities), std::move(relations),
                std::move(result->model));
  if (Status s = WriteSnapshotFile(a.out, snap); !s.ok()) return Fail(s);
  if (!a.quiet) {
    std::fprintf(stderr,
                 "robocse train: wrote %s (%zu parameter bytes) after %u epochs in %.1fs; best "
                 "epoch %u, validation filtered MRR %.4f\n",
                 a.out.c_str(), snap.model().ParameterBytes(), result->epochs_run, result->seconds,
                 result->best_epoch, result->best_valid_mrr);
  }
  return cli::kExitOk;
}

cli::Command reg("train", "Train a model offline from triple files", [](CLI::App& app) {
  auto a = std::make_shared<TrainArgs>();
  a->flags = std::make_unique<cli::RecipeFlags>(&a->options);
  cli::RecipeFlags& f = *a->flags;
  TrainOptions& o = a->options;
  {
    const GraphSizeSettings& large = kLargeGraphSettings;
    const GraphSizeSettings& mid = kMidGraphSettings;
    char footer[480];
    std::snprintf(footer, sizeof footer,
                  "The defaults shown are the default recipe's. On a graph of more than %zu entities it "
                  "uses --dim %u --batch %u --n3 %g --eval-every %u instead, and on one of more than %zu "
                  "--dim %u --batch %u, each unless given.",
                  large.above_entities, large.dim, large.batch_size, static_cast<double>(*large.n3),
                  *large.eval_every, mid.above_entities, mid.dim, mid.batch_size);
    app.footer(footer);
  }
  app.add_option("--train", a->train, "Training triples (TSV head relation tail)")->required();
  app.add_option("--valid", a->valid,
                 "Validation triples: early stopping, and the calibration of probabilities");
  app.add_option("--known", a->known,
                 "More known triples to filter validation ranks with (repeatable; train and "
                 "valid always are)");
  app.add_option("--out", a->out, "Model (snapshot) file to write")->required();
  app.add_option("--init", a->init,
                 "Continue from this model (snapshot) file: its names, kind, dimension and init scale");
  app.add_option("--recipe", a->recipe,
                 "default (1-vs-all, N3, reciprocal relations, relation prediction, early "
                 "stopping) or robocse2019 (the RoboCSE paper's negative sampling); the flags "
                 "below override it, and their defaults shown are the default recipe's")
      ->capture_default_str();
  a->kind_option =
      app.add_option("--kind", a->kind, "analogy, distmult or complex")->capture_default_str();
  a->mode_option =
      app.add_option("--mode", a->mode, "negative (sampling) or 1vsall")->capture_default_str();
  app.add_flag("--no-reciprocal", a->no_reciprocal,
               "No inverse relations: head queries use W_r as tail queries do");
  a->dim_option = f.Add(app, "--dim", [](TrainOptions& t) -> auto& { return t.model.dim; },
                                  "Embedding dimension");
  f.Add(app, "--init-scale", [](TrainOptions& t) -> auto& { return t.model.init_scale; },
                  "Stddev of initial parameters");
  a->epochs_option = f.Add(app, "--epochs", [](TrainOptions& t) -> auto& { return t.epochs; },
      "Maximum passes over the training triples (without --valid: 100 unless given)");
  f.Add(app, "--negatives", [](TrainOptions& t) -> auto& { return t.sgd.negatives; },
                  "negative: negatives per positive");
  app.add_flag("--corrupt-relations", o.sgd.corrupt_relations, "Also corrupt relations");
  app.add_flag("--no-filter", a->no_filter, "Do not filter known triples out of the negatives");
  f.Add(app, "--lr", [](TrainOptions& t) -> auto& { return t.sgd.learning_rate; },
                  "AdaGrad learning rate");
  f.Add(app, "--l2", [](TrainOptions& t) -> auto& { return t.sgd.l2; }, "L2 weight");
  a->n3_option = f.Add(app, "--n3", [](TrainOptions& t) -> auto& { return t.sgd.n3; },
                  "1vsall: N3 regularizer weight (negative: 0.05 x min(1, entities / 16384))");
  f.Add(app, "--relation-softmax",
                  [](TrainOptions& t) -> auto& { return t.sgd.relation_softmax; },
                  "1vsall: weight of a relation query (h, ?, t) per positive beside the tail and "
                  "head queries");
  a->candidates_option = app.add_option(
      "--candidates", a->candidates,
      "1vsall: score against the batch's entities and this many sampled ones instead of all "
      "(0: all; auto: all up to 16384 entities, else 2048)")->capture_default_str();
  a->batch_option = f.Add(app, "--batch", [](TrainOptions& t) -> auto& { return t.batch_size; },
                  "Positives per step (1vsall batch)");
  app.add_option("--threads", o.threads, "Hogwild worker threads")->capture_default_str();
  app.add_option("--seed", o.seed, "Random seed")->capture_default_str();
  a->eval_every_option = f.Add(app, "--eval-every", [](TrainOptions& t) -> auto& { return t.eval_every; },
                  "Epochs between validations (0: never)");
  f.Add(app, "--patience", [](TrainOptions& t) -> auto& { return t.patience; },
                  "Validations without improvement before stopping");
  app.add_option("--valid-max", o.valid_max, "Validation triples used (0: all)")
      ->capture_default_str();
  app.add_option("--time-limit", o.time_limit_seconds, "Stop after this many seconds (0: none)")
      ->capture_default_str();
  app.add_flag("--counts", a->counts, "The training file's 4th column is an observation count");
  app.add_flag("--quiet", a->quiet, "No progress on stderr");
  return [a] { return RunTrain(*a); };
});

}  // namespace
