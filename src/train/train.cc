// Offline training: epochs over a fixed set of triples, Hogwild workers,
// early stopping on validation filtered MRR.
#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cassert>
#include <memory>

#include "robocse/train.h"

namespace robocse {

namespace {

using Clock = std::chrono::steady_clock;

double Seconds(Clock::time_point a, Clock::time_point b) {
  return std::chrono::duration<double>(b - a).count();
}

std::string Duration(double s) {
  char buf[64];
  if (s < 60) {
    std::snprintf(buf, sizeof(buf), "%.0fs", s);
  } else if (s < 3600) {
    std::snprintf(buf, sizeof(buf), "%dm%02ds", int(s) / 60, int(s) % 60);
  } else {
    std::snprintf(buf, sizeof(buf), "%dh%02dm", int(s) / 3600, (int(s) % 3600) / 60);
  }
  return buf;
}

std::string Rate(double x) {
  char buf[32];
  if (x >= 1e6) {
    std::snprintf(buf, sizeof(buf), "%.2fM", x / 1e6);
  } else if (x >= 1e3) {
    std::snprintf(buf, sizeof(buf), "%.1fk", x / 1e3);
  } else {
    std::snprintf(buf, sizeof(buf), "%.0f", x);
  }
  return buf;
}

}  // namespace

ModelOptions DefaultRecipeModel() {
  ModelOptions m;
  m.kind = ModelKind::kAnalogy;
  m.dim = 200;
  m.init_scale = 0.05f;
  m.reciprocal = true;
  return m;
}

std::string_view TrainRecipeName(TrainRecipe recipe) {
  return recipe == TrainRecipe::kRoboCSE2019 ? "robocse2019" : "default";
}

Result<TrainRecipe> ParseTrainRecipe(std::string_view name) {
  if (name == "default") return TrainRecipe::kDefault;
  if (name == "robocse2019") return TrainRecipe::kRoboCSE2019;
  return Status::InvalidArgument("unknown recipe '" + std::string(name) +
                                 "' (expected default or robocse2019)");
}

TrainOptions RecipeOptions(TrainRecipe recipe) {
  TrainOptions o;
  if (recipe == TrainRecipe::kRoboCSE2019) {
    o.model = ModelOptions{};
    o.model.init_scale = 0.1f;
    o.model.reciprocal = false;
    o.sgd.mode = TrainMode::kNegativeSampling;
    o.sgd.negatives = 9;
    o.sgd.l2 = 1e-3f;
    o.sgd.n3 = 0;
    o.sgd.relation_softmax = 0;
    o.sgd.candidates = 0;
    o.epochs = 100;
    o.eval_every = 5;
    o.patience = 3;
  }
  return o;
}

void RecordSgdOptions(const SgdOptions& o, std::map<std::string, HyperValue>* record) {
  auto& hp = *record;
  hp["mode"] = std::string(TrainModeName(o.mode));
  hp["lr"] = o.learning_rate;
  hp["l2"] = o.l2;
  hp["n3"] = o.n3 < 0 ? -1.0 : o.n3;  // -1: chosen from the graph's size
  hp["relation_softmax"] = o.relation_softmax;
  hp["negatives"] = static_cast<double>(o.negatives);
  hp["corrupt_relations"] = o.corrupt_relations ? 1.0 : 0.0;
  hp["filter_negatives"] = o.filter_negatives ? 1.0 : 0.0;
  // -1: chosen from the graph's size.
  hp["candidates"] = o.candidates == kAutoCandidates ? -1.0 : static_cast<double>(o.candidates);
}

void RecordTrainOptions(const TrainOptions& o, const TrainResult* result,
                        std::map<std::string, HyperValue>* record) {
  RecordSgdOptions(o.sgd, record);
  auto& hp = *record;
  hp["reciprocal"] = o.model.reciprocal ? 1.0 : 0.0;
  hp["epochs"] = static_cast<double>(o.epochs);
  hp["batch_size"] = static_cast<double>(o.batch_size);
  hp["threads"] = static_cast<double>(o.threads);
  hp["seed"] = static_cast<double>(o.seed);
  hp["init_scale"] = o.model.init_scale;
  if (result) {
    hp["epochs_run"] = static_cast<double>(result->epochs_run);
    hp["best_epoch"] = static_cast<double>(result->best_epoch);
    if (result->best_valid_mrr >= 0) hp["valid_mrr"] = result->best_valid_mrr;
    hp["loss"] = result->loss;
  }
}

Status ValidateTrainOptions(const TrainOptions& o) {
  ROBOCSE_RETURN_IF_ERROR(ValidateModelOptions(o.model));
  if (o.epochs == 0) return Status::InvalidArgument("epochs must be >= 1");
  if (o.batch_size == 0) return Status::InvalidArgument("batch_size must be >= 1");
  if (o.threads == 0 || o.threads > 256) return Status::InvalidArgument("threads must be in [1, 256]");
  if (!(o.sgd.learning_rate > 0) || !std::isfinite(o.sgd.learning_rate)) {
    return Status::InvalidArgument("learning rate must be finite and > 0");
  }
  if (!(o.sgd.l2 >= 0) || !std::isfinite(o.sgd.l2)) {
    return Status::InvalidArgument("l2 must be finite and >= 0");
  }
  if (!(o.sgd.relation_softmax >= 0) || !std::isfinite(o.sgd.relation_softmax)) {
    return Status::InvalidArgument("relation_softmax must be finite and >= 0");
  }
  if (!std::isfinite(o.sgd.n3)) {
    return Status::InvalidArgument("n3 must be finite (negative: chosen from the graph's size)");
  }
  if (!(o.sgd.adagrad_eps > 0)) return Status::InvalidArgument("adagrad_eps must be > 0");
  if (o.sgd.negatives > 1000) return Status::InvalidArgument("negatives must be <= 1000");
  if (o.sgd.mode == TrainMode::kNegativeSampling && o.sgd.negatives == 0) {
    return Status::InvalidArgument("negative sampling needs negatives >= 1");
  }
  if (o.time_limit_seconds < 0) return Status::InvalidArgument("time limit must be >= 0");
  return Status::OK();
}

Result<TrainResult> TrainOffline(const std::vector<Triple>& train, const std::vector<Triple>& valid,
                                 const KnownTriples* known, size_t num_entities,
                                 size_t num_relations, const TrainOptions& options,
                                 const ProgressFn& progress) {
  ROBOCSE_RETURN_IF_ERROR(ValidateTrainOptions(options));
  ROBOCSE_ASSIGN_OR_RETURN(Model model,
                           Model::Create(options.model, num_entities, num_relations, options.seed));
  return TrainOfflineFrom(std::move(model), train, valid, known, num_entities, num_relations,
                          options, progress);
}

Result<TrainResult> TrainOfflineFrom(Model model, const std::vector<Triple>& train,
                                     const std::vector<Triple>& valid, const KnownTriples* known,
                                     size_t num_entities, size_t num_relations,
                                     const TrainOptions& options, const ProgressFn& progress) {
  ROBOCSE_RETURN_IF_ERROR(ValidateTrainOptions(options));
  if (train.empty()) return Status::InvalidArgument("no training triples");
  if (model.num_entities() > num_entities || model.num_relations() > num_relations) {
    return Status::InvalidArgument("the starting model has " + std::to_string(model.num_entities()) +
                                   " entities and " + std::to_string(model.num_relations()) +
                                   " relations, more than the " + std::to_string(num_entities) +
                                   " and " + std::to_string(num_relations) + " trained");
  }
  for (const auto* set : {&train, &valid}) {
    for (const Triple& x : *set) {
      if (x.h >= num_entities || x.t >= num_entities || x.r >= num_relations) {
        return Status::InvalidArgument("a triple's ids are outside the entity/relation counts");
      }
    }
  }
  model.Resize(num_entities, num_relations, options.seed);
  AdaGradState adagrad(model);
  TripleSetFilter filter;
  filter.Add(train);
  KnownTriples own_known;
  if (!valid.empty() && known == nullptr) {
    own_known.Add(train);
    own_known.Add(valid);
    known = &own_known;
  }

  const uint32_t threads = options.threads;
  EpochRunner runner(threads, options.seed, train.size());

  TrainResult result;
  bool have_best = false;
  uint32_t bad_evals = 0;
  uint64_t steps = 0;
  double last_loss = 0;
  const auto start = Clock::now();

  for (uint32_t epoch = 1; epoch <= options.epochs; ++epoch) {
    const auto epoch_start = Clock::now();
    ROBOCSE_ASSIGN_OR_RETURN(const StepStats total, runner.Epoch(train, options.batch_size, options.sgd, &filter,
                                                                 &model, &adagrad, "training"));
    steps += total.updates;
    const auto now = Clock::now();
    const double epoch_seconds = std::max(1e-9, Seconds(epoch_start, now));
    EpochProgress p;
    p.epoch = epoch;
    p.epochs = options.epochs;
    p.mean_loss = total.updates ? total.loss / static_cast<double>(total.updates) : 0;
    p.updates_per_second = static_cast<double>(total.updates) / epoch_seconds;
    p.triples_per_second = static_cast<double>(total.positives) / epoch_seconds;
    p.elapsed_seconds = Seconds(start, now);
    p.eta_seconds = p.elapsed_seconds / epoch * (options.epochs - epoch);
    if (!std::isfinite(p.mean_loss)) {
      return Status::Internal("training diverged (loss is not finite) at epoch " +
                              std::to_string(epoch) + "; lower the learning rate");
    }

    const bool last = epoch == options.epochs;
    const bool out_of_time =
        options.time_limit_seconds > 0 && p.elapsed_seconds >= options.time_limit_seconds;
    bool stop = out_of_time;
    if (!valid.empty() && options.eval_every > 0 &&
        (epoch % options.eval_every == 0 || last || out_of_time)) {
      RankingOptions ro;
      ro.relations = false;
      ro.max_triples = options.valid_max;
      ro.threads = threads;
      double mrr = EvaluateRanking(model, valid, *known, ro).overall.mrr();
      p.valid_mrr = mrr;
      if (!have_best || mrr > result.best_valid_mrr) {
        p.improved = true;
        have_best = true;
        bad_evals = 0;
        result.model = model;
        result.best_valid_mrr = mrr;
        result.best_epoch = epoch;
        result.training_steps = steps;
        result.loss = p.mean_loss;
      } else if (options.patience > 0 && ++bad_evals >= options.patience) {
        stop = true;
      }
    }
    result.epochs_run = epoch;
    last_loss = p.mean_loss;
    if (progress) progress(p);
    if (stop) break;
  }
  if (!have_best) {
    result.model = std::move(model);
    result.best_epoch = result.epochs_run;
    result.training_steps = steps;
    result.loss = last_loss;
  }
  result.seconds = Seconds(start, Clock::now());
  return result;
}

ProgressFn StderrProgress() {
  return [](const EpochProgress& p) {
    char valid[64] = "";
    if (p.valid_mrr >= 0) {
      std::snprintf(valid, sizeof(valid), " valid_mrr %.4f%s", p.valid_mrr, p.improved ? "*" : "");
    }
    std::fprintf(stderr, "epoch %u/%u loss %.4f %s upd/s %s triples/s%s elapsed %s ETA %s\n",
                 p.epoch, p.epochs, p.mean_loss, Rate(p.updates_per_second).c_str(),
                 Rate(p.triples_per_second).c_str(), valid, Duration(p.elapsed_seconds).c_str(),
                 Duration(p.eta_seconds).c_str());
  };
}


EpochRunner::EpochRunner(uint32_t threads, uint64_t seed, size_t num_triples)
    : order_(num_triples), shuffle_(seed ^ 0x5DEECE66Dull) {
  threads = std::max<uint32_t>(threads, 1);
  for (uint32_t w = 0; w < threads; ++w) {
    // Distinct streams per thread: base + thread index, mixed by the Rng's seeding.
    workers_.push_back(std::make_unique<SgdWorker>(seed * 0x9E3779B97F4A7C15ull + 1 + w));
  }
  for (size_t i = 0; i < order_.size(); ++i) order_[i] = static_cast<uint32_t>(i);
}

Result<StepStats> EpochRunner::Epoch(const std::vector<Triple>& triples, size_t batch_size, const SgdOptions& sgd,
                                     const TripleFilter* filter, Model* model, AdaGradState* adagrad,
                                     std::string_view what) {
  assert(triples.size() == order_.size());
  for (size_t i = order_.size(); i > 1; --i) {
    std::swap(order_[i - 1], order_[shuffle_.Uniform(static_cast<uint32_t>(i))]);
  }
  const uint32_t threads = this->threads();
  std::vector<StepStats> stats(threads);
  ROBOCSE_RETURN_IF_ERROR(RunWorkers(
      threads,
      [&](uint32_t w) {
        const size_t begin = order_.size() * w / threads;
        const size_t end = order_.size() * (w + 1) / threads;
        std::vector<Triple> batch;
        batch.reserve(batch_size);
        for (size_t i = begin; i < end; i += batch_size) {
          batch.clear();
          for (size_t j = i; j < std::min(end, i + batch_size); ++j) batch.push_back(triples[order_[j]]);
          const StepStats s = workers_[w]->Step(sgd, filter, batch.data(), batch.size(), model, adagrad);
          stats[w].loss += s.loss;
          stats[w].updates += s.updates;
          stats[w].positives += s.positives;
        }
      },
      what));
  StepStats total;
  for (const StepStats& s : stats) {
    total.loss += s.loss;
    total.updates += s.updates;
    total.positives += s.positives;
  }
  return total;
}

}  // namespace robocse
