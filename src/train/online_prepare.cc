// The online trainer: the model it starts from, resumed from a snapshot or
// trained by a first pass over the log (robocse/online.h).
#include <cmath>
#include <variant>


#include "train/online_state.h"

namespace robocse {

// Reads what the log holds of [from, through] into *out, building the
// neighbour index. When retention has folded records of that range into
// the counts, every unique triple stands in for them once, first.
Status OnlineTrainer::State::ScanLog(Seq from, Seq through, std::vector<Triple>* out) {
  const Seq start = store->log_start_seq();
  if (start > from && from <= through) {
    for (const auto& [t, c] : store->UniqueTriples()) {
      index.Add(t);
      if (out) out->push_back(t);
    }
  }
  for (Seq s = std::max(from, start); s <= through;) {
    const size_t want = static_cast<size_t>(std::min<Seq>(opt.read_chunk, through - s + 1));
    ROBOCSE_RETURN_IF_ERROR(store->ReadLog(s, want, &records));
    if (records.empty()) return Status::Corruption("the log ends before seq " + std::to_string(s));
    for (const auto& rec : records) {
      if (rec.seq > through) return Status::OK();  // a fold moved the start past the range meanwhile
      index.Add(rec.triple);
      if (out) out->push_back(rec.triple);
    }
    s = records.back().seq + 1;
  }
  return Status::OK();
}

Status OnlineTrainer::State::Resume(const Snapshot& snap) {
  const Model& sm = snap.model();
  const Seq last = store->last_seq();
  trained_through = std::min<Seq>(snap.meta().trained_through_seq, last);
  next_read = trained_through + 1;
  base_training_steps = snap.meta().training_steps;
  if (auto it = snap.meta().hyperparameters.find("passes"); it != snap.meta().hyperparameters.end()) {
    if (const double* p = std::get_if<double>(&it->second); p && std::isfinite(*p) && *p >= 0) {
      base_passes = *p;
    }
  }
  calibration = snap.meta().calibration;
  next_version = snap.meta().version + 1;
  // Rows follow the store's ids; a snapshot row is carried over by name.
  entities = store->Entities();
  relations = store->Relations();
  ROBOCSE_ASSIGN_OR_RETURN(model, Model::Create(sm.options(), entities.size(), relations.size(),
                                                opt.seed * 0x2545F4914F6CDD1Dull));
  entity_trained.assign(entities.size(), 0);
  const uint32_t d = sm.dim();
  for (size_t i = 0; i < entities.size(); ++i) {
    auto id = snap.entities().Find(entities.Name(static_cast<uint32_t>(i)));
    if (!id) continue;
    std::copy_n(sm.entity(*id), d, model.entity(static_cast<EntityId>(i)));
    entity_trained[i] = 1;
  }
  for (size_t i = 0; i < relations.size(); ++i) {
    auto id = snap.relations().Find(relations.Name(static_cast<uint32_t>(i)));
    if (!id) continue;
    std::copy_n(sm.relation(*id), d, model.relation(static_cast<RelationId>(i)));
    if (sm.reciprocal()) {
      std::copy_n(sm.inverse_relation(*id), d, model.inverse_relation(static_cast<RelationId>(i)));
    }
  }
  adagrad.Resize(model);
  adagrad_mean_taken = false;
  auto fill = [&](const char* key, float* x, size_t n) {
    float v = 1.0f;
    auto it = snap.meta().hyperparameters.find(key);
    if (it != snap.meta().hyperparameters.end() && std::holds_alternative<double>(it->second)) {
      const double m = std::get<double>(it->second);
      if (std::isfinite(m) && m >= 0) v = static_cast<float>(m);
    }
    std::fill(x, x + n, v);
  };
  fill("adagrad_entity_mean", adagrad.entity_table(), adagrad.num_entities() * d);
  if (adagrad.num_relations() > 0) {
    fill("adagrad_relation_mean", adagrad.relation(0), adagrad.num_relations() * d);
    if (model.reciprocal()) {
      fill("adagrad_relation_mean", adagrad.inverse_relation(0), adagrad.num_relations() * d);
    }
  }
  // The neighbour index covers the history the snapshot was trained on.
  ROBOCSE_RETURN_IF_ERROR(ScanLog(1, trained_through, nullptr));
  {
    std::lock_guard<std::mutex> l(stats_mu);
    stats.trained_through_seq = trained_through;
    stats.read_through_seq = trained_through;
    stats.served_through_seq = trained_through;
    stats.served_version = snap.meta().version;
  }
  return Status::OK();
}

// The first full pass; `pace` (may be empty) runs after each epoch with
// its duration and returns false to stop early.
Status OnlineTrainer::State::InitialPass(const std::function<bool(double)>& pace) {
  const auto start = Clock::now();
  const Seq through = store->last_seq();
  std::vector<Triple> obs;
  obs.reserve(static_cast<size_t>(through));
  ROBOCSE_RETURN_IF_ERROR(ScanLog(1, through, &obs));
  entities = store->Entities();
  relations = store->Relations();
  const TrainOptions& in = opt.initial;
  ROBOCSE_ASSIGN_OR_RETURN(model,
                           Model::Create(in.model, entities.size(), relations.size(), in.seed));
  adagrad = AdaGradState(model);
  adagrad_mean_taken = false;
  entity_trained.assign(entities.size(), 0);
  for (const Triple& x : obs) entity_trained[x.h] = entity_trained[x.t] = 1;
  if (opt.replay_weighting == ReplayWeighting::kByUniqueTriple) {
    std::sort(obs.begin(), obs.end());
    obs.erase(std::unique(obs.begin(), obs.end()), obs.end());
  }
  EpochRunner runner(in.threads, in.seed, obs.size());
  uint64_t updates = 0;
  double last_loss = 0;
  for (uint32_t epoch = 0; epoch < in.epochs && !obs.empty(); ++epoch) {
    const auto epoch_start = Clock::now();
    ROBOCSE_ASSIGN_OR_RETURN(const StepStats total, runner.Epoch(obs, in.batch_size, in.sgd, &filter, &model,
                                                                 &adagrad, "initial training pass"));
    updates += total.updates;
    ++initial_epochs_run;
    last_loss = total.updates ? total.loss / static_cast<double>(total.updates) : 0;
    if (!std::isfinite(last_loss)) {
      return Status::Internal("initial training pass diverged (loss is not finite)");
    }
    const auto now = Clock::now();
    if (in.time_limit_seconds > 0 && Seconds(start, now) >= in.time_limit_seconds) break;
    if (pace && !pace(Seconds(epoch_start, now))) {
      return Status::NotReady("stopped during the initial training pass");
    }
  }
  trained_through = through;
  next_read = through + 1;
  updates_total += updates;
  changed = true;
  std::lock_guard<std::mutex> l(stats_mu);
  stats.initial_pass_done = true;
  stats.initial_pass_seconds = Seconds(start, Clock::now());
  stats.initial_pass_updates = updates;
  stats.loss = last_loss;
  stats.trained_through_seq = trained_through;
  stats.read_through_seq = through;
  return Status::OK();
}

Status OnlineTrainer::State::Prepare(const std::function<bool(double)>& pace) {
  if (prepared) return Status::OK();
  if (resume_from) {
    ROBOCSE_RETURN_IF_ERROR(Resume(*resume_from));
    resume_from.reset();
  } else if (store->last_seq() > 0) {
    ROBOCSE_RETURN_IF_ERROR(InitialPass(pace));
  } else {
    ROBOCSE_ASSIGN_OR_RETURN(model, Model::Create(opt.initial.model, 0, 0, opt.initial.seed));
    adagrad = AdaGradState(model);
    adagrad_mean_taken = false;
  }
  prepared = true;
  last_publish = Clock::now();
  std::lock_guard<std::mutex> l(stats_mu);
  stats.prepared = true;
  stats.entities = model.num_entities();
  stats.relations = model.num_relations();
  return Status::OK();
}

}  // namespace robocse
