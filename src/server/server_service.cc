#include <spdlog/spdlog.h>
#include <unistd.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <fstream>
#include <functional>
#include <optional>
#include <thread>

#include "robocse/server.h"
#include "robocse/snapshot.h"
#include "robocse/store.h"

namespace robocse {
namespace {

using protocol::Slot;

int64_t NowUnixMs() {
  return std::chrono::duration_cast<std::chrono::milliseconds>(
             std::chrono::system_clock::now().time_since_epoch())
      .count();
}

std::string Q(std::string_view s) {
  std::string q;
  q.reserve(s.size() + 2);
  q += '\'';
  q += s;
  q += '\'';
  return q;
}

uint64_t ResidentBytes() {
  std::ifstream in("/proc/self/statm");
  uint64_t pages_total = 0, pages_resident = 0;
  if (!(in >> pages_total >> pages_resident)) return 0;
  return pages_resident * static_cast<uint64_t>(sysconf(_SC_PAGESIZE));
}

std::unique_ptr<ScanHelper> MakeScanHelper(const ServiceOptions& o) {
  if (!o.scan_helper || o.scan.helper != nullptr || std::thread::hardware_concurrency() < 2) return nullptr;
  return std::make_unique<ScanHelper>();
}

ScanOptions WithHelper(ScanOptions scan, ScanHelper* helper) {
  if (helper != nullptr) scan.helper = helper;
  return scan;
}

}  // namespace

Service::Service(Store* store, const ServiceOptions& options, std::unique_ptr<Publisher> publisher)
    : store_(store),
      options_(options),
      scan_helper_(MakeScanHelper(options)),
      scan_(WithHelper(options.scan, scan_helper_.get())),
      publisher_(std::move(publisher)),
      started_unix_ms_(NowUnixMs()),
      hooks_(std::make_shared<const ServiceHooks>()) {}

Service::~Service() = default;

Result<std::unique_ptr<Service>> Service::Open(Store* store, const ServiceOptions& options) {
  ROBOCSE_ASSIGN_OR_RETURN(std::unique_ptr<Publisher> publisher, Publisher::Open(store, options.publishing));
  return std::unique_ptr<Service>(new Service(store, options, std::move(publisher)));
}

std::shared_ptr<const Snapshot> Service::Latest() const { return publisher_->Latest(); }

std::optional<uint64_t> Service::ServeCap() const {
  auto hooks = Hooks();
  return hooks->serve_cap ? hooks->serve_cap() : std::nullopt;
}

Result<std::shared_ptr<const Snapshot>> Service::Resolve(const std::optional<uint64_t>& version,
                                                         const std::optional<uint64_t>& min_version,
                                                         const std::optional<uint64_t>& cap) const {
  if (version) return publisher_->Get(*version);
  std::shared_ptr<const Snapshot> latest = publisher_->Latest();
  if (!latest) {
    return Status::NotReady("no model has been published yet (" + std::to_string(store_->last_seq()) +
                            " observations stored); the first is published after the trainer's first step over "
                            "them (or its full first pass, when the daemon started with stored observations): "
                            "retry shortly");
  }
  if (cap) {
    // Never below what the client was already answered with: that version
    // is no news to it (a follower that became the trainer holds versions
    // the other followers may not).
    const uint64_t served = std::max(*cap, min_version.value_or(0));
    if (served < latest->meta().version) {
      if (auto capped = publisher_->Get(served); capped.ok()) latest = *capped;
    }
  }
  if (min_version && latest->meta().version < *min_version) {
    return Status::NotReady("this daemon serves version " + std::to_string(latest->meta().version) +
                            ", older than the request's min_version " + std::to_string(*min_version) +
                            ": ask another node or retry shortly");
  }
  return latest;
}

namespace {

// Resolves a name in a snapshot's vocabulary, saying why when it fails.
Result<uint32_t> Lookup(const Snapshot& snap, const Store& store, const std::string& name, bool relation,
                        std::string_view where) {
  const Vocabulary& vocab = relation ? snap.relations() : snap.entities();
  if (auto id = vocab.Find(name)) return *id;
  const bool observed = relation ? store.FindRelation(name).has_value() : store.FindEntity(name).has_value();
  std::string msg = std::string(where) + ": " + (relation ? "relation " : "entity ") + Q(name) + " is ";
  msg += observed ? "observed but not yet in model version " + std::to_string(snap.meta().version) +
                        "; it is answerable once a snapshot trained on it is published"
                  : "unknown to model version " + std::to_string(snap.meta().version) + " and never observed";
  return relation ? Status::UnknownRelation(msg) : Status::UnknownEntity(msg);
}

}  // namespace

Result<protocol::PingReply> Service::Ping(const protocol::PingRequest&) {
  protocol::PingReply r;
  r.server = options_.server_name;
  if (auto latest = publisher_->Latest()) r.version = latest->meta().version;
  return r;
}

Result<protocol::ObserveReply> Service::Observe(const protocol::ObserveRequest& req) {
  if (auto hooks = Hooks(); hooks->observe) return hooks->observe(req);
  ObserveBatch batch;
  batch.triples.reserve(req.triples.size());
  for (const auto& t : req.triples) batch.triples.push_back({t.h, t.r, t.t});
  batch.env = req.env;
  batch.source = req.source;
  batch.batch_id = req.batch_id.value_or("");
  batch.time_unix_ms = req.time ? static_cast<int64_t>(std::llround(*req.time * 1000.0)) : NowUnixMs();
  ROBOCSE_ASSIGN_OR_RETURN(ObserveResult res, store_->Observe(batch));
  protocol::ObserveReply r;
  r.accepted = res.accepted;
  r.seq = res.last_seq;
  r.duplicate = res.duplicate;
  if (!res.duplicate) {
    if (auto hooks = Hooks(); hooks->observed) hooks->observed(res.last_seq);
  }
  return r;
}

std::optional<uint64_t> Service::Work(const protocol::Request& request) const {
  switch (request.op()) {
    case protocol::Op::kPing: return 0;
    case protocol::Op::kQuery: {
      const auto& q = std::get<protocol::QueryRequest>(request.body);
      std::shared_ptr<const Snapshot> latest = publisher_->Latest();
      if (!latest) return 0;  // answered not_ready
      const uint64_t candidates =
          q.missing == Slot::kRelation ? latest->relations().size() : latest->entities().size();
      return candidates * latest->meta().dim;
    }
    case protocol::Op::kScore: {
      const auto& q = std::get<protocol::ScoreRequest>(request.body);
      std::shared_ptr<const Snapshot> latest = publisher_->Latest();
      if (!latest) return 0;
      return 2 * q.triples.size() * latest->meta().dim;
    }
    default: return std::nullopt;
  }
}

Result<protocol::QueryReply> Service::Query(const protocol::QueryRequest& q) {
  const protocol::QueryRequest* one[] = {&q};
  return std::move(QueryBatch(one)[0]);
}

std::vector<Result<protocol::QueryReply>> Service::QueryBatch(
    std::span<const protocol::QueryRequest* const> requests) {
  // Each request is resolved and checked alone; the queries on the same
  // snapshot are then answered together (Snapshot::Answer: one pass over its
  // compact table for the entity queries), each answer the one it gets
  // alone.
  struct Pending {
    std::shared_ptr<const Snapshot> snap;
    CompletionQuery query;
  };
  std::vector<std::optional<Result<protocol::QueryReply>>> out(requests.size());
  std::vector<std::optional<Pending>> pending(requests.size());
  const std::optional<uint64_t> cap = ServeCap();  // once for the batch
  for (size_t i = 0; i < requests.size(); ++i) {
    const protocol::QueryRequest& q = *requests[i];
    auto prepared = [&]() -> Status {
      ROBOCSE_ASSIGN_OR_RETURN(std::shared_ptr<const Snapshot> snap, Resolve(q.version, q.min_version, cap));
      Pending p;
      CompletionQuery& c = p.query;
      c.k = q.k;
      switch (q.missing) {
        case Slot::kRelation: {
          c.missing = Missing::kRelation;
          ROBOCSE_ASSIGN_OR_RETURN(c.h, Lookup(*snap, *store_, *q.h, false, "query.h"));
          ROBOCSE_ASSIGN_OR_RETURN(c.t, Lookup(*snap, *store_, *q.t, false, "query.t"));
          break;
        }
        case Slot::kHead: {
          c.missing = Missing::kHead;
          ROBOCSE_ASSIGN_OR_RETURN(c.r, Lookup(*snap, *store_, *q.r, true, "query.r"));
          ROBOCSE_ASSIGN_OR_RETURN(c.t, Lookup(*snap, *store_, *q.t, false, "query.t"));
          break;
        }
        case Slot::kTail: {
          c.missing = Missing::kTail;
          ROBOCSE_ASSIGN_OR_RETURN(c.h, Lookup(*snap, *store_, *q.h, false, "query.h"));
          ROBOCSE_ASSIGN_OR_RETURN(c.r, Lookup(*snap, *store_, *q.r, true, "query.r"));
          break;
        }
      }
      p.snap = std::move(snap);
      pending[i] = std::move(p);
      return Status::OK();
    }();
    if (!prepared.ok()) out[i] = prepared;
  }
  // With exclude_known, a candidate is dropped when the completed triple
  // is known to the store, which includes every acknowledged observe (the
  // snapshot may be older). The store's index is read by name without its
  // locks, and its answers found in the query's snapshot by name, since a
  // restored snapshot may number its vocabulary differently; answers
  // observed after the snapshot was made are not among its candidates.
  for (size_t i = 0; i < requests.size(); ++i) {
    if (!pending[i] || !requests[i]->exclude_known) continue;
    const protocol::QueryRequest& q = *requests[i];
    Pending& p = *pending[i];
    const Snapshot& snap = *p.snap;
    std::vector<uint32_t>& excluded = p.query.excluded;
    const Vocabulary& names = p.query.missing == Missing::kRelation ? snap.relations() : snap.entities();
    const auto add = [&](std::string_view name) {
      if (auto id = names.Find(name)) excluded.push_back(*id);
    };
    switch (p.query.missing) {
      case Missing::kRelation: store_->ForEachKnownAnswer(AnswerSlot::kRelation, *q.h, *q.t, add); break;
      case Missing::kHead: store_->ForEachKnownAnswer(AnswerSlot::kHead, *q.r, *q.t, add); break;
      case Missing::kTail: store_->ForEachKnownAnswer(AnswerSlot::kTail, *q.h, *q.r, add); break;
    }
    std::sort(excluded.begin(), excluded.end());
    excluded.erase(std::unique(excluded.begin(), excluded.end()), excluded.end());
  }
  // Groups by snapshot, in request order.
  std::vector<bool> done(requests.size(), false);
  std::vector<const CompletionQuery*> group;
  std::vector<size_t> members;
  for (size_t i = 0; i < requests.size(); ++i) {
    if (!pending[i] || done[i]) continue;
    const Snapshot& snap = *pending[i]->snap;
    group.clear();
    members.clear();
    for (size_t j = i; j < requests.size(); ++j) {
      if (pending[j] && !done[j] && pending[j]->snap.get() == &snap) {
        group.push_back(&pending[j]->query);
        members.push_back(j);
        done[j] = true;
      }
    }
    const std::vector<std::vector<RankedAnswer>> answers = snap.Answer(group, scan_);
    for (size_t g = 0; g < members.size(); ++g) {
      const protocol::QueryRequest& q = *requests[members[g]];
      protocol::QueryReply reply;
      reply.version = snap.meta().version;
      reply.missing = q.missing;
      const Vocabulary& names = q.missing == Slot::kRelation ? snap.relations() : snap.entities();
      reply.results.reserve(answers[g].size());
      for (const RankedAnswer& a : answers[g]) {
        reply.results.push_back({std::string(names.Name(a.id)), a.score, a.confidence, a.probability});
      }
      out[members[g]] = std::move(reply);
    }
  }
  std::vector<Result<protocol::QueryReply>> results;
  results.reserve(out.size());
  for (auto& r : out) results.push_back(std::move(*r));
  return results;
}

Result<protocol::ScoreReply> Service::Score(const protocol::ScoreRequest& req) {
  ROBOCSE_ASSIGN_OR_RETURN(std::shared_ptr<const Snapshot> snap, Resolve(req.version, req.min_version, ServeCap()));
  protocol::ScoreReply reply;
  reply.version = snap->meta().version;
  reply.scores.reserve(req.triples.size());
  reply.head_scores.reserve(req.triples.size());
  reply.confidences.reserve(req.triples.size());
  reply.probabilities.reserve(req.triples.size());
  for (size_t i = 0; i < req.triples.size(); ++i) {
    const auto& t = req.triples[i];
    const std::string where = "score.triples[" + std::to_string(i) + "]";
    ROBOCSE_ASSIGN_OR_RETURN(uint32_t h, Lookup(*snap, *store_, t.h, false, where));
    ROBOCSE_ASSIGN_OR_RETURN(uint32_t r, Lookup(*snap, *store_, t.r, true, where));
    ROBOCSE_ASSIGN_OR_RETURN(uint32_t tt, Lookup(*snap, *store_, t.t, false, where));
    const TripleScores s = snap->ScoreTriple(Triple{h, r, tt});
    reply.scores.push_back(s.score);
    reply.head_scores.push_back(s.head_score);
    reply.confidences.push_back(s.confidence);
    reply.probabilities.push_back(s.probability);
  }
  return reply;
}

Result<protocol::SnapshotsReply> Service::Snapshots(const protocol::SnapshotsRequest&) {
  // The persisted versions of the retained window that are not in memory
  // yet (after a restart) are read back, so the list is the same as before
  // the restart.
  ROBOCSE_RETURN_IF_ERROR(publisher_->LoadWindow());
  protocol::SnapshotsReply reply;
  if (auto latest = publisher_->Latest()) reply.latest = latest->meta().version;
  for (const SnapshotMeta& m : publisher_->registry().List()) {
    protocol::SnapshotInfo info;
    info.version = m.version;
    info.created_unix_ms = m.created_unix_ms;
    info.trained_through_seq = m.trained_through_seq;
    info.entities = m.num_entities;
    info.relations = m.num_relations;
    info.dim = m.dim;
    info.steps = m.training_steps;
    if (auto it = m.hyperparameters.find("loss"); it != m.hyperparameters.end()) {
      if (const double* d = std::get_if<double>(&it->second)) info.loss = *d;
    }
    if (auto it = m.hyperparameters.find("passes"); it != m.hyperparameters.end()) {
      if (const double* d = std::get_if<double>(&it->second)) info.passes = *d;
    }
    info.reciprocal = m.reciprocal;
    info.calibration_queries = m.calibration.fitted_queries;
    reply.snapshots.push_back(info);
  }
  return reply;
}

Result<protocol::ExportReply> Service::Export(const protocol::ExportRequest& req) {
  ROBOCSE_ASSIGN_OR_RETURN(std::shared_ptr<const Snapshot> snap, Resolve(req.version));
  protocol::ExportReply reply;
  reply.version = snap->meta().version;
  reply.data = EncodeSnapshot(*snap);
  return reply;
}

Result<protocol::RestoreReply> Service::Restore(const protocol::RestoreRequest& req) {
  // DecodeSnapshot checks the whole file (sizes, checksum, names) before
  // anything is published or persisted.
  Result<std::shared_ptr<const Snapshot>> snap = DecodeSnapshot(req.data);
  if (!snap.ok()) return snap.status().WithContext("restore: the snapshot file is refused");
  std::lock_guard<std::mutex> lock(restore_mu_);
  auto hooks = Hooks();
  // The trainer pauses while the restored model goes in, then resumes from it
  // (so it never publishes its own model over the restored one).
  if (hooks->before_restore) hooks->before_restore();
  Result<uint64_t> version = publisher_->Publish(std::move(snap).value());
  if (hooks->after_restore) hooks->after_restore(version.ok() ? Latest() : nullptr);
  if (!version.ok()) return version.status();
  return protocol::RestoreReply{*version};
}

Result<protocol::StatsReply> Service::Stats(const protocol::StatsRequest&) {
  const StoreStats s = store_->Stats();
  protocol::StatsReply r;
  r.entities = s.entities;
  r.relations = s.relations;
  r.observations = s.observations;
  r.unique_triples = s.unique_triples;
  const double uptime_s = static_cast<double>(NowUnixMs() - started_unix_ms_) / 1000.0;
  r.uptime_s = uptime_s;
  r.ingest_per_s = uptime_s > 0 ? static_cast<double>(s.observations_committed) / uptime_s : 0;
  const std::vector<SnapshotMeta> retained = publisher_->registry().List();
  r.snapshots_retained = retained.size();
  r.model_bytes = publisher_->registry().MemoryBytes() + Snapshot::SpareTableBytes();
  if (auto latest = publisher_->Latest()) {
    r.version = latest->meta().version;
    r.training_steps = latest->meta().training_steps;
    if (auto it = latest->meta().hyperparameters.find("loss"); it != latest->meta().hyperparameters.end()) {
      if (const double* d = std::get_if<double>(&it->second)) r.training_loss = *d;
    }
  }
  r.rss_bytes = ResidentBytes();
  r.store_bytes = s.bytes_on_disk;
  r.log_records = s.log_records;
  if (auto hooks = Hooks(); hooks->stats) hooks->stats(&r);
  return r;
}

void Service::SetHooks(ServiceHooks hooks) {
  auto h = std::make_shared<const ServiceHooks>(std::move(hooks));
  std::lock_guard<std::mutex> lock(hooks_mu_);
  hooks_ = std::move(h);
}

std::shared_ptr<const ServiceHooks> Service::Hooks() const {
  std::lock_guard<std::mutex> lock(hooks_mu_);
  return hooks_;
}

}  // namespace robocse
