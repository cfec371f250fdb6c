// The real robocsed learns while it serves: a dataset streamed through
// `observe` reaches the quality of offline training on the same triples,
// measured through `query` as a client sees it, and a new entity observed
// once is answerable from the next snapshot.
//
// Dataset: robocse-thor-u (AI2Thor household triples, the domain robocse
// serves): 1,580 training triples over 208 entities and 15 relations, so
// the daemon's online training and the offline baseline each take a second
// or two at the default d = 200 in a Release build, and one query reply
// holds every entity (208 completions). umls and kinship are 3x and 5x
// larger; nations has 14 entities, too few for the ranking to say much.
#include <signal.h>

#include <algorithm>
#include <cmath>
#include <future>
#include <string>
#include <thread>
#include <unordered_set>
#include <vector>

#include "robocse/eval.h"
#include "robocse/train.h"
#include "server/daemon_process.h"
#include "server/test_util.h"

using namespace robocse;
using namespace robocse::testing;

namespace {

const std::string kDataset = std::string(ROBOCSE_DATA_DIR) + "/robocse-thor-u";

// The daemon's model settings, its defaults (ANALOGY, d = 200, AdaGrad lr
// 0.1, L2 1e-3, 9 filtered negatives; online: the trainer's default
// passes, replay and consolidation), and
// the offline baseline's (the same model settings and seed).
#if defined(__SANITIZE_ADDRESS__)
// The sanitizer build runs the same flow at a smaller dimension: it checks
// the code paths, and trains several times slower.
constexpr uint32_t kDim = 64;
#else
constexpr uint32_t kDim = 200;
#endif
constexpr uint32_t kEpochs = 100;
constexpr uint64_t kSeed = 1;
constexpr size_t kObserveBatch = 100;
const std::vector<std::string> kTrainerFlags = {
    "--dim", std::to_string(kDim), "--epochs", std::to_string(kEpochs), "--seed", std::to_string(kSeed),
    // Serving alone on this machine: the trainer may use a whole core.
    "--cpu-share", "1", "--publish-every-seconds", "0.1"};

using Names = protocol::NamedTriple;

struct NamesHash {
  size_t operator()(const Names& x) const noexcept {
    std::hash<std::string> s;
    return s(x.h) * 0x9E3779B97F4A7C15ull ^ s(x.r) * 0xff51afd7ed558ccdull ^ s(x.t);
  }
};
using NameSet = std::unordered_set<Names, NamesHash>;

std::vector<Names> ReadNames(const std::string& file) {
  Vocabulary e, r;
  auto f = ReadTripleFile(kDataset + "/" + file, &e, &r, UnknownNames::kAdd);
  REQUIRE(f.ok());
  std::vector<Names> out;
  for (const Triple& x : f->triples) out.push_back({std::string(e.Name(x.h)), std::string(r.Name(x.r)), std::string(e.Name(x.t))});
  return out;
}

const msgpack::object& Field(const msgpack::object& map, std::string_view key) {
  const msgpack::object* o = Reply::Find(map, key);
  REQUIRE(o != nullptr);
  return *o;
}
uint64_t UInt(const msgpack::object& map, std::string_view key) {
  const msgpack::object& o = Field(map, key);
  REQUIRE(o.type == msgpack::type::POSITIVE_INTEGER);
  return o.via.u64;
}

// What the daemon's stats say about its trainer.
struct TrainerState {
  bool caught_up = false;
  uint64_t steps = 0, sgd_updates = 0, served_through = 0, lag = 0, errors = 0, version = 0;
};

TrainerState ReadTrainer(RawClient& c) {
  Reply r = c.Call(Req(protocol::StatsRequest{}));
  REQUIRE(r.ok());
  const msgpack::object& t = Field(r.root(), "training");
  REQUIRE(t.type == msgpack::type::MAP);
  TrainerState s;
  s.caught_up = Field(t, "caught_up").via.boolean;
  s.steps = UInt(t, "steps");
  s.sgd_updates = UInt(t, "sgd_updates");
  s.served_through = UInt(t, "served_through_seq");
  s.lag = UInt(t, "lag_observations");
  s.errors = UInt(t, "errors");
  const msgpack::object* v = r.Get("version");
  s.version = v && v->type == msgpack::type::POSITIVE_INTEGER ? v->via.u64 : 0;
  return s;
}

// Polls stats until the trainer has served every observation up to
// `last_seq`, has nothing left to do (caught_up: no backlog, no passes
// owed, consolidation done), and has neither stepped nor published for
// `quiet_seconds`, so the latest snapshot is the settled model.
std::optional<TrainerState> WaitSettled(RawClient& c, Seq last_seq, double quiet_seconds, double timeout_seconds) {
  using Clock = std::chrono::steady_clock;
  const auto deadline = Clock::now() + std::chrono::duration<double>(timeout_seconds);
  std::optional<Clock::time_point> quiet_since;
  TrainerState last;
  while (Clock::now() < deadline) {
    const TrainerState s = ReadTrainer(c);
    REQUIRE(s.errors == 0);
    const bool done = s.caught_up && s.served_through >= last_seq && s.lag == 0;
    if (done && quiet_since && s.steps == last.steps && s.version == last.version) {
      if (std::chrono::duration<double>(Clock::now() - *quiet_since).count() >= quiet_seconds) return s;
    } else {
      quiet_since = done ? std::optional<Clock::time_point>(Clock::now()) : std::nullopt;
    }
    last = s;
    std::this_thread::sleep_for(std::chrono::milliseconds(50));
  }
  return std::nullopt;
}

// One completion of a query reply.
struct Candidate {
  std::string name;
  double score = 0;
};

// Sends `q` and returns its results, best first.
std::vector<Candidate> QueryAll(RawClient& c, const protocol::QueryRequest& q, uint64_t* version = nullptr) {
  Reply r = c.Call(Req(q));
  if (!r.ok()) FAIL("query failed: " << r.code() << ": " << r.message());
  if (version) *version = r.U("version");
  const msgpack::object& results = Field(r.root(), "results");
  REQUIRE(results.type == msgpack::type::ARRAY);
  std::vector<Candidate> out;
  size_t malformed = 0;  // counted, not asserted one by one: a reply holds every entity
  for (uint32_t i = 0; i < results.via.array.size; ++i) {
    const msgpack::object& m = results.via.array.ptr[i];
    const msgpack::object* name = Reply::Find(m, "name");
    const msgpack::object* score = Reply::Find(m, "score");
    if (!name || name->type != msgpack::type::STR || !score ||
        (score->type != msgpack::type::FLOAT32 && score->type != msgpack::type::FLOAT64)) {
      ++malformed;
      continue;
    }
    out.push_back({std::string(name->via.str.ptr, name->via.str.size), score->via.f64});
  }
  REQUIRE(malformed == 0);
  return out;
}

// The filtered rank of `answer` among every candidate (DESIGN.md, Metrics):
// every other candidate that completes a known true triple is removed; with
// G remaining candidates scoring higher and E others scoring the same, the
// rank is 1 + G + E/2. REQUIRES: the answer is among the candidates.
template <typename IsKnown>
double FilteredRank(const std::vector<Candidate>& candidates, const std::string& answer, const IsKnown& is_known) {
  auto it = std::find_if(candidates.begin(), candidates.end(), [&](const Candidate& c) { return c.name == answer; });
  REQUIRE(it != candidates.end());
  const double s = it->score;
  uint64_t greater = 0, equal = 0;
  for (const Candidate& c : candidates) {
    if (c.name == answer || is_known(c.name)) continue;
    greater += c.score > s;
    equal += c.score == s;
  }
  return 1.0 + static_cast<double>(greater) + static_cast<double>(equal) / 2.0;
}

}  // namespace

TEST_CASE("robocsed fed thor-u through observe reaches 0.95 of offline filtered MRR through query, and "
          "answers for a new entity from the next snapshot",
          "[daemon][online]") {
  const auto train = ReadNames("train.txt");
  const auto valid = ReadNames("valid.txt");
  const auto test = ReadNames("test.txt");
  Vocabulary entities, relations;  // the names the model learns: train's
  for (const auto& x : train) entities.Add(x.h), relations.Add(x.r), entities.Add(x.t);
  NameSet known;  // the filter: train + valid + test
  for (const auto* split : {&train, &valid, &test}) known.insert(split->begin(), split->end());

  // ---- Offline: `robocse train --train train.txt` with the daemon's model
  // settings (then `robocse eval`, below). It sees what the daemon sees,
  // train.txt, and so no validation split to stop early on: it runs its 100
  // epochs. (bench_stream_mrr also measures against early stopping on
  // valid.txt.) It trains on a thread of its own while the daemon learns. ----
  auto ids = [&](const std::vector<Names>& xs, std::vector<Triple>* out) {
    for (const auto& x : xs) {
      auto h = entities.Find(x.h), r = relations.Find(x.r), t = entities.Find(x.t);
      if (h && r && t) out->push_back({*h, *r, *t});
    }
  };
  std::vector<Triple> train_ids;
  ids(train, &train_ids);
  TrainOptions to;
  to.model.dim = kDim;
  to.epochs = kEpochs;
  to.seed = kSeed;
  std::shared_future<Result<TrainResult>> offline =
      std::async(std::launch::async, [&train_ids, &to, ne = entities.size(), nr = relations.size()] {
        return TrainOffline(train_ids, {}, nullptr, ne, nr, to);
      }).share();

  TempDir dir;
  std::vector<std::string> args = {"--db", dir.path() + "/db", "--bind", "tcp://127.0.0.1:*", "--log-level",
                                   "info"};
  args.insert(args.end(), kTrainerFlags.begin(), kTrainerFlags.end());
  auto daemon = StartDaemon(args, dir.path() + "/robocsed.log");
  const std::string endpoint = WaitForEndpoint(*daemon);
  REQUIRE_FALSE(endpoint.empty());
  RawClient c(endpoint);

  // ---- Stream the training triples in batches, as robots would ----
  const auto t0 = std::chrono::steady_clock::now();
  Seq last_seq = 0;
  for (size_t i = 0; i < train.size(); i += kObserveBatch) {
    std::vector<Names> batch(train.begin() + static_cast<long>(i),
                             train.begin() + static_cast<long>(std::min(train.size(), i + kObserveBatch)));
    Reply r = c.Call(Req(Observation(std::move(batch), "streaming-test", std::to_string(i))));
    REQUIRE(r.ok());
    last_seq = r.U("seq");
    // Serving while it learns: a query mid-stream is answered from a
    // snapshot already published, or not_ready before the first one.
    Reply q = c.Call(Req(TailQuery(train.front().h, train.front().r, 3)));
    if (!q.ok()) CHECK(q.code() == "not_ready");
  }
  CHECK(last_seq == train.size());
  // The bound only catches a trainer that never settles: about 20 s here in
  // a Release build, several times that under the sanitizers.
  const std::optional<TrainerState> settled = WaitSettled(c, last_seq, 0.5, 900);
  REQUIRE(settled.has_value());
  CHECK(settled->version >= 2);  // snapshots were published as it learned, not once at the end
  const double train_seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();

  // ---- Filtered MRR of the served model, through query ----
  RankMetrics streamed;
  std::vector<double> reciprocal_ranks;  // for the sampling error of the streamed MRR
  auto add_rank = [&](double rank) {
    streamed.AddRank(rank);
    reciprocal_ranks.push_back(1.0 / rank);
  };
  size_t skipped = 0;
  for (const auto& x : test) {
    if (!entities.Find(x.h) || !entities.Find(x.t) || !relations.Find(x.r)) {
      ++skipped;  // a name never observed: the offline model skips it too
      continue;
    }
    protocol::QueryRequest tail;
    tail.h = x.h, tail.r = x.r, tail.missing = protocol::Slot::kTail;
    tail.k = static_cast<uint32_t>(entities.size());
    tail.version = settled->version;
    const auto tails = QueryAll(c, tail);
    REQUIRE(tails.size() == entities.size());
    add_rank(FilteredRank(tails, x.t, [&](const std::string& e) { return known.count({x.h, x.r, e}) > 0; }));

    protocol::QueryRequest head;
    head.r = x.r, head.t = x.t, head.missing = protocol::Slot::kHead;
    head.k = static_cast<uint32_t>(entities.size());
    head.version = settled->version;
    const auto heads = QueryAll(c, head);
    REQUIRE(heads.size() == entities.size());
    add_rank(FilteredRank(heads, x.h, [&](const std::string& e) { return known.count({e, x.r, x.t}) > 0; }));
  }
  CHECK(skipped == 2);  // thor-u: 2 test triples name an entity absent from train

  // ---- The offline baseline, evaluated on the same test triples and filter ----
  REQUIRE(offline.get().ok());
  const TrainResult& off = *offline.get();
  CHECK(off.epochs_run == kEpochs);
  std::vector<Triple> valid_ids, test_ids;
  ids(valid, &valid_ids);
  ids(test, &test_ids);
  KnownTriples all;
  all.Add(train_ids);
  all.Add(valid_ids);
  all.Add(test_ids);
  RankingOptions ro;
  ro.relations = false;
  const RankingReport report = EvaluateRanking(off.model, test_ids, all, ro);

  INFO("streamed MRR " << streamed.mrr() << " over " << streamed.count << " queries; offline MRR "
                       << report.overall.mrr() << " over " << report.overall.count << " queries");
  WARN("streamed (daemon, " << settled->sgd_updates << " updates, " << train_seconds << " s) MRR "
                            << streamed.mrr() << ", offline (" << off.training_steps << " updates, "
                            << off.epochs_run << " epochs, " << off.seconds << " s) MRR "
                            << report.overall.mrr() << ", ratio " << streamed.mrr() / report.overall.mrr());
  CHECK(streamed.count == report.overall.count);
  CHECK(report.overall.mrr() > 0.25);  // random is about 0.03
  // Within sampling noise of 0.95 of offline: on 380 test queries two
  // models of the same quality differ by a few hundredths of MRR (the
  // streamed one, whose steps follow the stream's timing, ranged 0.92 to
  // 1.01 of the offline one over repeated runs), so the bound allows two
  // standard errors of the streamed MRR (about 0.04 here). A trainer that
  // learns much less falls far below it (random is about 0.03).
  double var = 0;
  for (double rr : reciprocal_ranks) var += (rr - streamed.mrr()) * (rr - streamed.mrr());
  const double standard_error = std::sqrt(var / static_cast<double>(reciprocal_ranks.size() - 1) /
                                          static_cast<double>(reciprocal_ranks.size()));
  INFO("standard error of the streamed MRR " << standard_error);
  CHECK(standard_error < 0.05);
  CHECK(streamed.mrr() + 2 * standard_error >= 0.95 * report.overall.mrr());

  // ---- A brand-new entity observed once is in the next snapshot ----
  // Like the test triples' objects: an object in a known location.
  const Names like = train.front();
  const std::string fresh = "StreamingTestMug.o";
  REQUIRE_FALSE(entities.Find(fresh).has_value());
  protocol::QueryRequest q;
  q.h = fresh, q.r = like.r, q.missing = protocol::Slot::kTail, q.k = 5;
  CHECK(c.Call(Req(q)).code() == "unknown_entity");
  Reply o = c.Call(Req(Observation({{fresh, like.r, like.t}}, "streaming-test", "new-entity")));
  REQUIRE(o.ok());
  const Seq new_seq = o.U("seq");
  CHECK(new_seq == last_seq + 1);
  std::optional<uint64_t> answered_version;
  const auto answer_deadline = std::chrono::steady_clock::now() + std::chrono::seconds(120);
  while (!answered_version && std::chrono::steady_clock::now() < answer_deadline) {
    Reply r = c.Call(Req(q));
    if (r.ok()) {
      answered_version = r.U("version");
    } else {
      REQUIRE(r.code() == "unknown_entity");  // not yet in a snapshot; never another error
      std::this_thread::sleep_for(std::chrono::milliseconds(20));
    }
  }
  REQUIRE(answered_version.has_value());
  CHECK(*answered_version > settled->version);
  // The snapshot that answers is trained through the observation.
  Reply snaps = c.Call(Req(protocol::SnapshotsRequest{}));
  REQUIRE(snaps.ok());
  const msgpack::object& list = Field(snaps.root(), "snapshots");
  REQUIRE(list.type == msgpack::type::ARRAY);
  bool covered = false;
  for (uint32_t i = 0; i < list.via.array.size; ++i) {
    const msgpack::object& s = list.via.array.ptr[i];
    if (UInt(s, "version") == *answered_version) {
      covered = UInt(s, "trained_through_seq") >= new_seq && UInt(s, "entities") == entities.size() + 1;
    }
  }
  CHECK(covered);
  // A sane ranked list: k distinct known names, best first, finite scores,
  // confidences in [0, 1]; and the observed tail among the best tenth of
  // (h, r, ?) once the other known tails are filtered out.
  protocol::QueryRequest all_tails = q;
  all_tails.k = static_cast<uint32_t>(entities.size() + 1);
  all_tails.version = *answered_version;
  const auto ranked = QueryAll(c, all_tails);
  REQUIRE(ranked.size() == entities.size() + 1);
  std::unordered_set<std::string> seen;
  size_t not_finite = 0, out_of_order = 0, repeated = 0, strangers = 0;
  for (size_t i = 0; i < ranked.size(); ++i) {
    not_finite += !std::isfinite(ranked[i].score);
    out_of_order += i > 0 && ranked[i - 1].score < ranked[i].score;
    repeated += !seen.insert(ranked[i].name).second;
    strangers += !entities.Find(ranked[i].name).has_value() && ranked[i].name != fresh;
  }
  CHECK(not_finite == 0);
  CHECK(out_of_order == 0);
  CHECK(repeated == 0);
  CHECK(strangers == 0);
  const double rank = FilteredRank(ranked, like.t, [&](const std::string& e) { return known.count({fresh, like.r, e}) > 0; });
  INFO("filtered rank of the observed tail " << like.t << " for the new entity: " << rank);
  WARN("new entity answerable from version " << *answered_version << "; its observed tail ranks " << rank);
  CHECK(rank <= static_cast<double>(entities.size()) / 10.0);
  Reply top = c.Call(Req(q));
  REQUIRE(top.ok());
  const msgpack::object& results = Field(top.root(), "results");
  REQUIRE(results.via.array.size == 5);
  for (uint32_t i = 0; i < results.via.array.size; ++i) {
    const double conf = Field(results.via.array.ptr[i], "confidence").via.f64;
    CHECK(conf >= 0.0);
    CHECK(conf <= 1.0);
  }
  CHECK(daemon->Signal(SIGTERM, 30) == 0);
}
