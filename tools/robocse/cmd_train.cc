// `robocse train`: trains a model offline from triple files and writes a
// snapshot file.
#include <chrono>
#include <cstdio>
#include <memory>
#include <optional>
#include <string>

#include "robocse/command.h"
#include "robocse/eval.h"
#include "robocse/snapshot.h"
#include "robocse/train.h"
#include "robocse/triples.h"

namespace {

using namespace robocse;

struct TrainArgs {
  std::string train, valid, out, init;
  std::vector<std::string> known;
  std::string kind = "analogy";
  std::string mode = "negative";
  bool counts = false;
  bool quiet = false;
  bool no_filter = false;
  TrainOptions options;
  CLI::Option* kind_option = nullptr;
  CLI::Option* dim_option = nullptr;
};

int Fail(const Status& s) {
  std::fprintf(stderr, "robocse train: %s\n", s.ToString().c_str());
  return cli::kExitFailure;
}

int RunTrain(TrainArgs& a) {
  auto kind = ParseModelKind(a.kind);
  if (!kind.ok()) return Fail(kind.status());
  auto mode = ParseTrainMode(a.mode);
  if (!mode.ok()) return Fail(mode.status());
  TrainOptions& o = a.options;
  o.model.kind = *kind;
  o.sgd.mode = *mode;
  o.sgd.filter_negatives = !a.no_filter;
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
  std::vector<Triple> valid;
  size_t valid_skipped = 0;
  if (!a.valid.empty()) {
    auto v = ReadTripleFile(a.valid, &entities, &relations, UnknownNames::kSkip);
    if (!v.ok()) return Fail(v.status());
    valid = std::move(v->triples);
    valid_skipped = v->skipped;
  }
  if (!a.quiet) {
    std::fprintf(stderr,
                 "robocse train: %zu training triples, %zu entities, %zu relations; %zu "
                 "validation triples (%zu skipped for unknown names); %s d=%u, %s, %u threads\n",
                 train->triples.size(), entities.size(), relations.size(), valid.size(),
                 valid_skipped, a.kind.c_str(), o.model.dim, a.mode.c_str(), o.threads);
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
  hp["mode"] = std::string(TrainModeName(o.sgd.mode));
  hp["lr"] = o.sgd.learning_rate;
  hp["l2"] = o.sgd.l2;
  hp["n3"] = o.sgd.n3;
  hp["relation_softmax"] = o.sgd.relation_softmax;
  hp["negatives"] = static_cast<double>(o.sgd.negatives);
  hp["corrupt_relations"] = o.sgd.corrupt_relations ? 1.0 : 0.0;
  hp["filter_negatives"] = o.sgd.filter_negatives ? 1.0 : 0.0;
  hp["epochs"] = static_cast<double>(o.epochs);
  hp["epochs_run"] = static_cast<double>(result->epochs_run);
  hp["best_epoch"] = static_cast<double>(result->best_epoch);
  hp["batch_size"] = static_cast<double>(o.batch_size);
  hp["candidates"] = static_cast<double>(o.sgd.candidates);
  hp["threads"] = static_cast<double>(o.threads);
  hp["seed"] = static_cast<double>(o.seed);
  hp["init_scale"] = o.model.init_scale;
  if (result->best_valid_mrr >= 0) hp["valid_mrr"] = result->best_valid_mrr;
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
  TrainOptions& o = a->options;
  app.add_option("--train", a->train, "Training triples (TSV head relation tail)")->required();
  app.add_option("--valid", a->valid, "Validation triples for early stopping");
  app.add_option("--known", a->known,
                 "More known triples to filter validation ranks with (repeatable; train and "
                 "valid always are)");
  app.add_option("--out", a->out, "Model (snapshot) file to write")->required();
  app.add_option("--init", a->init,
                 "Continue from this model (snapshot) file: its names, kind, dimension and init scale");
  a->kind_option =
      app.add_option("--kind", a->kind, "analogy, distmult or complex")->capture_default_str();
  app.add_option("--mode", a->mode, "negative (sampling) or 1vsall")->capture_default_str();
  a->dim_option = app.add_option("--dim", o.model.dim, "Embedding dimension")->capture_default_str();
  app.add_option("--init-scale", o.model.init_scale, "Stddev of initial parameters")
      ->capture_default_str();
  app.add_option("--epochs", o.epochs, "Maximum passes over the training triples")
      ->capture_default_str();
  app.add_option("--negatives", o.sgd.negatives, "Negatives per positive")->capture_default_str();
  app.add_flag("--corrupt-relations", o.sgd.corrupt_relations, "Also corrupt relations");
  app.add_flag("--no-filter", a->no_filter, "Do not filter known triples out of the negatives");
  app.add_option("--lr", o.sgd.learning_rate, "AdaGrad learning rate")->capture_default_str();
  app.add_option("--l2", o.sgd.l2, "L2 weight")->capture_default_str();
  app.add_option("--n3", o.sgd.n3, "1vsall: N3 regularizer weight")->capture_default_str();
  app.add_option("--relation-softmax", o.sgd.relation_softmax,
                 "1vsall: weight of a relation query (h, ?, t) per positive beside the tail and head queries")
      ->capture_default_str();
  app.add_option("--candidates", o.sgd.candidates,
                 "1vsall: score against the batch's entities and this many sampled ones instead "
                 "of all (0: all)")
      ->capture_default_str();
  app.add_option("--batch", o.batch_size, "Positives per step (1vsall batch)")
      ->capture_default_str();
  app.add_option("--threads", o.threads, "Hogwild worker threads")->capture_default_str();
  app.add_option("--seed", o.seed, "Random seed")->capture_default_str();
  app.add_option("--eval-every", o.eval_every, "Epochs between validations (0: never)")
      ->capture_default_str();
  app.add_option("--patience", o.patience, "Validations without improvement before stopping")
      ->capture_default_str();
  app.add_option("--valid-max", o.valid_max, "Validation triples used (0: all)")
      ->capture_default_str();
  app.add_option("--time-limit", o.time_limit_seconds, "Stop after this many seconds (0: none)")
      ->capture_default_str();
  app.add_flag("--counts", a->counts, "The training file's 4th column is an observation count");
  app.add_flag("--quiet", a->quiet, "No progress on stderr");
  return [a] { return RunTrain(*a); };
});

}  // namespace
