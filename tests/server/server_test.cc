// The server against a real store in a temp folder, over real sockets on
// an ephemeral loopback port.
#include "robocse/server.h"

#include <atomic>
#include <cmath>
#include <map>
#include <numeric>
#include <set>
#include <thread>

#include "server/test_util.h"

using namespace robocse;
using namespace robocse::testing;
using protocol::NamedTriple;
using protocol::Slot;

namespace {

// The top-k completions recomputed offline from a snapshot.
std::vector<std::pair<std::string, float>> Expected(const Snapshot& s, Slot missing, const std::string& a,
                                                    const std::string& b, size_t k) {
  const Model& m = s.model();
  std::vector<float> scores;
  const Vocabulary* names = &s.entities();
  if (missing == Slot::kTail) {
    scores.resize(s.entities().size());
    m.ScoreTails(*s.entities().Find(a), *s.relations().Find(b), scores.data());
  } else if (missing == Slot::kHead) {
    scores.resize(s.entities().size());
    m.ScoreHeads(*s.relations().Find(a), *s.entities().Find(b), scores.data());
  } else {
    scores.resize(s.relations().size());
    m.ScoreRelations(*s.entities().Find(a), *s.entities().Find(b), scores.data());
    names = &s.relations();
  }
  std::vector<std::pair<std::string, float>> out;
  for (const ScoredId& x : TopK(scores.data(), scores.size(), k)) out.emplace_back(names->Name(x.id), x.score);
  return out;
}

std::vector<std::pair<std::string, float>> ExpectedUnchecked(const Snapshot& s, const std::string& h,
                                                             const std::string& r, size_t k) {
  return Expected(s, Slot::kTail, h, r, k);
}

std::vector<std::pair<std::string, float>> Results(const Reply& r) {
  const auto* res = r.Get("results");
  REQUIRE(res);
  REQUIRE(res->type == msgpack::type::ARRAY);
  std::vector<std::pair<std::string, float>> out;
  for (uint32_t i = 0; i < res->via.array.size; ++i) {
    const auto& item = res->via.array.ptr[i];
    const float score = static_cast<float>(Reply::Find(item, "score")->via.f64);
    const float conf = static_cast<float>(Reply::Find(item, "confidence")->via.f64);
    CHECK(conf == Approx(1.0 / (1.0 + std::exp(-static_cast<double>(score)))).margin(1e-6));
    out.emplace_back(Reply::StrOf(Reply::Find(item, "name")), score);
  }
  return out;
}

// The sum of a query reply's probabilities.
double ProbabilityMass(const Reply& r) {
  const auto* res = r.Get("results");
  REQUIRE(res);
  double sum = 0;
  for (uint32_t i = 0; i < res->via.array.size; ++i) {
    sum += Reply::Find(res->via.array.ptr[i], "probability")->via.f64;
  }
  return sum;
}

// The same without Catch2 assertions (they are not thread-safe): nullopt
// for a reply that is not a well-formed query reply, or whose confidences
// are not the sigmoid of the scores.
struct QueryOutcome {
  uint64_t version = 0;
  std::vector<std::pair<std::string, float>> results;
};
std::optional<QueryOutcome> ParseQueryReply(const std::string& bytes) {
  msgpack::object_handle oh;
  try {
    oh = msgpack::unpack(bytes.data(), bytes.size());
  } catch (const std::exception&) {
    return std::nullopt;
  }
  const auto& root = oh.get();
  const auto* ok = Reply::Find(root, "ok");
  const auto* version = Reply::Find(root, "version");
  const auto* res = Reply::Find(root, "results");
  if (!ok || ok->type != msgpack::type::BOOLEAN || !ok->via.boolean) return std::nullopt;
  if (!version || version->type != msgpack::type::POSITIVE_INTEGER) return std::nullopt;
  if (!res || res->type != msgpack::type::ARRAY) return std::nullopt;
  QueryOutcome out;
  out.version = version->via.u64;
  for (uint32_t i = 0; i < res->via.array.size; ++i) {
    const auto& item = res->via.array.ptr[i];
    const auto* name = Reply::Find(item, "name");
    const auto* score = Reply::Find(item, "score");
    const auto* conf = Reply::Find(item, "confidence");
    if (!name || name->type != msgpack::type::STR || !score || !conf) return std::nullopt;
    const double want = 1.0 / (1.0 + std::exp(-score->via.f64));
    if (conf->type != msgpack::type::FLOAT32 || std::fabs(conf->via.f64 - want) > 1e-6) return std::nullopt;
    out.results.emplace_back(std::string(name->via.str.ptr, name->via.str.size), static_cast<float>(score->via.f64));
  }
  return out;
}

void ObserveHousehold(RawClient& c) {
  Reply r = c.Call(Req(Observation(Household(), "robot-1", "household-1")));
  REQUIRE(r.ok());
  CHECK(r.U("accepted") == Household().size());
}

}  // namespace

TEST_CASE("ping answers REQ clients and DEALER clients, with and without a delimiter") {
  Daemon d;
  Msg m;
  m.Map(2).S("op").S("ping").S("id").S("p-1");
  for (auto kind : {RawClient::Kind::kReq, RawClient::Kind::kDealer, RawClient::Kind::kDealerWithDelimiter}) {
    RawClient c(d.endpoint(), kind);
    Reply r = c.Call(m.str());
    CHECK(r.ok());
    CHECK(r.Str("id") == "p-1");
    CHECK(r.U("protocol") == 1);
    CHECK(r.Str("server") == kServerName);
    CHECK(r.Get("version")->type == msgpack::type::NIL);
  }
}

TEST_CASE("a DEALER client may pipeline requests and gets every reply with its id") {
  Daemon d;
  RawClient c(d.endpoint(), RawClient::Kind::kDealer);
  for (int i = 0; i < 50; ++i) {
    Msg m;
    m.Map(2).S("op").S("ping").S("id").U(static_cast<uint64_t>(i));
    c.Send(m.str());
  }
  std::set<uint64_t> ids;
  for (int i = 0; i < 50; ++i) {
    auto r = c.Recv();
    REQUIRE(r);
    ids.insert(Reply(*r).U("id"));
  }
  CHECK(ids.size() == 50);
}

TEST_CASE("before the first model, model ops answer not_ready and the others work") {
  Daemon d;
  RawClient c(d.endpoint());
  ObserveHousehold(c);
  Reply q = c.Call(Req(TailQuery("mug", "atLocation")));
  CHECK_FALSE(q.ok());
  CHECK(q.code() == "not_ready");
  CHECK_THAT(q.message(), Catch::Matchers::Contains("no model has been published yet"));
  protocol::ScoreRequest sc;
  sc.triples = {{"mug", "atLocation", "kitchen"}};
  CHECK(c.Call(Req(sc)).code() == "not_ready");
  CHECK(c.Call(Req(protocol::ExportRequest{})).code() == "not_ready");
  Reply snaps = c.Call(Req(protocol::SnapshotsRequest{}));
  CHECK(snaps.ok());
  CHECK(snaps.Get("latest")->type == msgpack::type::NIL);
  CHECK(snaps.Get("snapshots")->via.array.size == 0);
  Reply stats = c.Call(Req(protocol::StatsRequest{}));
  CHECK(stats.ok());
  CHECK(stats.U("observations") == Household().size());
}

TEST_CASE("observe stores a batch once, and a re-sent (source, batch_id) is acknowledged again") {
  Daemon d;
  RawClient c(d.endpoint());
  Reply first = c.Call(Req(Observation(Household(), "robot-1", "b-1")));
  REQUIRE(first.ok());
  CHECK(first.U("seq") == Household().size());
  CHECK_FALSE(first.Get("duplicate")->via.boolean);
  Reply again = c.Call(Req(Observation(Household(), "robot-1", "b-1")));
  REQUIRE(again.ok());
  CHECK(again.U("seq") == first.U("seq"));
  CHECK(again.U("accepted") == first.U("accepted"));
  CHECK(again.Get("duplicate")->via.boolean);
  CHECK(d.store().last_seq() == Household().size());
  // The same batch_id from another source is another batch.
  Reply other = c.Call(Req(Observation(Household(), "robot-2", "b-1")));
  REQUIRE(other.ok());
  CHECK_FALSE(other.Get("duplicate")->via.boolean);
  CHECK(d.store().last_seq() == 2 * Household().size());
  // Without batch_id nothing is deduplicated.
  REQUIRE(c.Call(Req(Observation({{"mug", "atLocation", "kitchen"}}))).ok());
  REQUIRE(c.Call(Req(Observation({{"mug", "atLocation", "kitchen"}}))).ok());
  CHECK(d.store().last_seq() == 2 * Household().size() + 2);
}

TEST_CASE("query answers all three sides, best first, exactly as the named version computes") {
  Daemon d;
  RawClient c(d.endpoint());
  ObserveHousehold(c);
  auto snap = MakeSnapshot(d.store(), 11);
  auto v = d.server().Publish(snap);
  REQUIRE(v.ok());
  CHECK(*v == 1);
  auto published = d.server().service()->Latest();

  Reply tail = c.Call(Req(TailQuery("mug", "atLocation", 3)));
  REQUIRE(tail.ok());
  CHECK(tail.U("version") == 1);
  CHECK(tail.Str("missing") == "t");
  CHECK(Results(tail) == Expected(*published, Slot::kTail, "mug", "atLocation", 3));
  CHECK(Results(tail).size() == 3);

  protocol::QueryRequest head;
  head.r = "atLocation";
  head.t = "kitchen";
  head.missing = Slot::kHead;
  head.k = 100;  // more than there are entities: all of them
  Reply hr = c.Call(Req(head));
  REQUIRE(hr.ok());
  CHECK(hr.Str("missing") == "h");
  CHECK(Results(hr) == Expected(*published, Slot::kHead, "atLocation", "kitchen", 100));
  CHECK(Results(hr).size() == d.store().num_entities());

  protocol::QueryRequest rel;
  rel.h = "mug";
  rel.t = "kitchen";
  rel.missing = Slot::kRelation;
  Reply rr = c.Call(Req(rel));
  REQUIRE(rr.ok());
  CHECK(Results(rr) == Expected(*published, Slot::kRelation, "mug", "kitchen", 10));
  CHECK(Results(rr).size() == 3);

  Reply ping = c.Call(Req(protocol::PingRequest{}));
  CHECK(ping.U("version") == 1);
}

TEST_CASE("exclude_known drops completions observed after the snapshot was made") {
  Daemon d;
  RawClient c(d.endpoint());
  ObserveHousehold(c);
  REQUIRE(d.server().Publish(MakeSnapshot(d.store(), 3)).ok());
  auto snap = d.server().service()->Latest();
  protocol::QueryRequest q = TailQuery("book", "atLocation", 100);
  auto all = Results(c.Call(Req(q)));
  REQUIRE(all.size() == snap->entities().size());
  // Observe (book atLocation X) for the best-ranked X, "a moment ago".
  const std::string best = all[0].first;
  REQUIRE(c.Call(Req(Observation({{"book", "atLocation", best}}))).ok());
  // Every candidate listed: the probabilities sum to 1 over all of them,
  // and with exclude_known over the candidates left.
  CHECK(ProbabilityMass(c.Call(Req(q))) == Approx(1.0).epsilon(1e-4));
  q.exclude_known = true;
  CHECK(ProbabilityMass(c.Call(Req(q))) == Approx(1.0).epsilon(1e-4));
  auto filtered = Results(c.Call(Req(q)));
  std::set<std::string> names;
  for (const auto& [n, s] : filtered) names.insert(n);
  CHECK(names.count(best) == 0);
  CHECK(names.count("shelf") == 0);  // observed before the snapshot
  CHECK(filtered.size() == all.size() - (best == "shelf" ? 1 : 2));
  // Without exclude_known the served snapshot is unchanged.
  q.exclude_known = false;
  CHECK(Results(c.Call(Req(q))) == all);
}

TEST_CASE("score answers each triple from the named version") {
  Daemon d;
  RawClient c(d.endpoint());
  ObserveHousehold(c);
  REQUIRE(d.server().Publish(MakeSnapshot(d.store(), 5)).ok());
  auto snap = d.server().service()->Latest();
  protocol::ScoreRequest sc;
  sc.triples = {{"mug", "atLocation", "kitchen"}, {"knife", "hasAffordance", "sleep"}};
  Reply r = c.Call(Req(sc));
  REQUIRE(r.ok());
  CHECK(r.U("version") == 1);
  const auto* scores = r.Get("scores");
  REQUIRE(scores->via.array.size == 2);
  for (size_t i = 0; i < 2; ++i) {
    const auto& t = sc.triples[i];
    Triple x{*snap->entities().Find(t.h), *snap->relations().Find(t.r), *snap->entities().Find(t.t)};
    CHECK(static_cast<float>(scores->via.array.ptr[i].via.f64) == snap->model().Score(x));
  }
  CHECK(r.Get("confidences")->via.array.size == 2);
}

TEST_CASE("one triple, one version, one score: score and the three queries give the same float") {
  // d = 200 leaves a remainder beyond the scoring kernel's 16 running sums;
  // both kinds of model: with reciprocal relations a head query ranks by
  // f(t, r^-1, h), which the score op reports as head_scores.
  for (bool reciprocal : {false, true}) {
    DYNAMIC_SECTION("reciprocal " << reciprocal) {
      Daemon d;
      RawClient c(d.endpoint());
      ObserveHousehold(c);
      REQUIRE(d.server().Publish(MakeSnapshot(d.store(), 3, 200, reciprocal)).ok());
      const auto triples = Household();
      protocol::ScoreRequest sc;
      sc.triples = triples;
      Reply s = c.Call(Req(sc));
      REQUIRE(s.ok());
      const auto* scores = s.Get("scores");
      const auto* head_scores = s.Get("head_scores");
      REQUIRE(scores->via.array.size == triples.size());
      REQUIRE(head_scores->via.array.size == triples.size());
      size_t heads_differ = 0;
      for (size_t i = 0; i < triples.size(); ++i) {
        const auto& x = triples[i];
        const float score = static_cast<float>(scores->via.array.ptr[i].via.f64);
        const float head_score = static_cast<float>(head_scores->via.array.ptr[i].via.f64);
        auto find = [](const Reply& r, const std::string& name) {
          for (const auto& [n, v] : Results(r)) {
            if (n == name) return std::optional<float>(v);
          }
          return std::optional<float>();
        };
        protocol::QueryRequest tail = TailQuery(x.h, x.r, 100);
        protocol::QueryRequest head;
        head.r = x.r, head.t = x.t, head.missing = Slot::kHead, head.k = 100;
        protocol::QueryRequest rel;
        rel.h = x.h, rel.t = x.t, rel.missing = Slot::kRelation, rel.k = 100;
        const auto in_tail = find(c.Call(Req(tail)), x.t);
        const auto in_head = find(c.Call(Req(head)), x.h);
        const auto in_rel = find(c.Call(Req(rel)), x.r);
        REQUIRE(in_tail);
        REQUIRE(in_head);
        REQUIRE(in_rel);
        CHECK(*in_tail == score);  // bit for bit
        CHECK(*in_rel == score);
        CHECK(*in_head == head_score);
        // A score request of this triple alone gives the same floats too.
        protocol::ScoreRequest one;
        one.triples = {x};
        Reply alone = c.Call(Req(one));
        REQUIRE(alone.ok());
        CHECK(static_cast<float>(alone.Get("scores")->via.array.ptr[0].via.f64) == score);
        heads_differ += head_score != score;
      }
      if (reciprocal) {
        CHECK(heads_differ == triples.size());  // the inverse relation's own parameters
      } else {
        CHECK(heads_differ == 0);
      }
    }
  }
}

TEST_CASE("unknown names get unknown_entity and unknown_relation, saying whether they were observed") {
  Daemon d;
  RawClient c(d.endpoint());
  ObserveHousehold(c);
  REQUIRE(d.server().Publish(MakeSnapshot(d.store(), 5)).ok());
  Reply e = c.Call(Req(TailQuery("spaceship", "atLocation")));
  CHECK(e.code() == "unknown_entity");
  CHECK_THAT(e.message(), Catch::Matchers::Contains("never observed"));
  Reply r = c.Call(Req(TailQuery("mug", "orbits")));
  CHECK(r.code() == "unknown_relation");
  // Observed after the snapshot: known to the store, not to the model.
  REQUIRE(c.Call(Req(Observation({{"cup", "atLocation", "kitchen"}}))).ok());
  Reply later = c.Call(Req(TailQuery("cup", "atLocation")));
  CHECK(later.code() == "unknown_entity");
  CHECK_THAT(later.message(), Catch::Matchers::Contains("observed but not yet in model version 1"));
  protocol::ScoreRequest sc;
  sc.triples = {{"mug", "atLocation", "kitchen"}, {"mug", "atLocation", "mars"}};
  Reply s = c.Call(Req(sc));
  CHECK(s.code() == "unknown_entity");
  CHECK_THAT(s.message(), Catch::Matchers::Contains("score.triples[1]"));
}

TEST_CASE("pinned versions: retained ones answer, dropped and unknown ones are unknown_version") {
  ServerOptions o;
  o.service.publishing.retention.retain = 2;
  o.service.publishing.retention.retain_seconds = 0;  // the count alone
  Daemon d(o);
  RawClient c(d.endpoint());
  ObserveHousehold(c);
  std::map<uint64_t, std::shared_ptr<const Snapshot>> versions;
  for (uint64_t seed = 1; seed <= 3; ++seed) {
    auto v = d.server().Publish(MakeSnapshot(d.store(), seed));
    REQUIRE(v.ok());
    CHECK(*v == seed);
    versions[*v] = d.server().service()->Latest();
  }
  for (uint64_t v : {2, 3}) {
    protocol::QueryRequest q = TailQuery("mug", "atLocation", 5);
    q.version = v;
    Reply r = c.Call(Req(q));
    REQUIRE(r.ok());
    CHECK(r.U("version") == v);
    CHECK(Results(r) == Expected(*versions[v], Slot::kTail, "mug", "atLocation", 5));
  }
  protocol::QueryRequest q = TailQuery("mug", "atLocation");
  q.version = 1;
  Reply dropped = c.Call(Req(q));
  CHECK(dropped.code() == "unknown_version");
  CHECK_THAT(dropped.message(), Catch::Matchers::Contains("retained: 2, 3"));
  protocol::ExportRequest ex;
  ex.version = 99;
  CHECK(c.Call(Req(ex)).code() == "unknown_version");
  // The store keeps the same window.
  CHECK(d.store().SnapshotVersions() == std::vector<uint64_t>{2, 3});
  // min_version: the latest (3) answers when it is new enough, else not_ready.
  protocol::QueryRequest fresh = TailQuery("mug", "atLocation", 5);
  fresh.min_version = 3;
  Reply ok = c.Call(Req(fresh));
  REQUIRE(ok.ok());
  CHECK(ok.U("version") == 3);
  fresh.min_version = 4;
  Reply behind = c.Call(Req(fresh));
  CHECK(behind.code() == "not_ready");
  CHECK_THAT(behind.message(), Catch::Matchers::Contains("serves version 3, older than the request's min_version 4"));
  protocol::ScoreRequest sc;
  sc.triples = {{"mug", "atLocation", "kitchen"}};
  sc.min_version = 4;
  CHECK(c.Call(Req(sc)).code() == "not_ready");
  sc.min_version = 2;
  CHECK(c.Call(Req(sc)).ok());

  Reply snaps = c.Call(Req(protocol::SnapshotsRequest{}));
  REQUIRE(snaps.ok());
  CHECK(snaps.U("latest") == 3);
  const auto* list = snaps.Get("snapshots");
  REQUIRE(list->via.array.size == 2);
  const auto& s3 = list->via.array.ptr[1];
  CHECK(Reply::Find(s3, "version")->via.u64 == 3);
  CHECK(Reply::Find(s3, "trained_through_seq")->via.u64 == Household().size());
  CHECK(Reply::Find(s3, "entities")->via.u64 == d.store().num_entities());
  CHECK(Reply::Find(s3, "relations")->via.u64 == 3);
  CHECK(Reply::Find(s3, "dim")->via.u64 == 8);
  CHECK(Reply::Find(s3, "steps")->via.u64 == 300);
}

TEST_CASE("export returns the snapshot file; restore publishes it as latest + 1 and persists it") {
  Daemon d;
  RawClient c(d.endpoint());
  ObserveHousehold(c);
  REQUIRE(d.server().Publish(MakeSnapshot(d.store(), 1)).ok());
  REQUIRE(d.server().Publish(MakeSnapshot(d.store(), 2)).ok());
  protocol::ExportRequest ex;
  ex.version = 1;
  Reply e = c.Call(Req(ex));
  REQUIRE(e.ok());
  CHECK(e.U("version") == 1);
  const auto* data = e.Get("data");
  REQUIRE(data->type == msgpack::type::BIN);
  std::string file(data->via.bin.ptr, data->via.bin.size);
  auto decoded = DecodeSnapshot(file);
  REQUIRE(decoded.ok());
  CHECK((*decoded)->meta().version == 1);
  auto v1 = d.server().service()->registry().Get(1);
  REQUIRE(v1.ok());
  CHECK((*decoded)->model() == (*v1)->model());

  protocol::RestoreRequest rs;
  rs.data = file;
  Reply r = c.Call(Req(rs));
  REQUIRE(r.ok());
  CHECK(r.U("version") == 3);
  auto latest = d.server().service()->Latest();
  CHECK(latest->meta().version == 3);
  CHECK(latest->model() == (*v1)->model());
  auto stored = d.store().SnapshotVersions();
  CHECK(std::find(stored.begin(), stored.end(), 3) != stored.end());
  // Only the version is new: the creation time is the file's
  // (schemas/protocol.md, "export and restore").
  CHECK(latest->meta().created_unix_ms == (*v1)->meta().created_unix_ms);
  Reply snaps = c.Call(Req(protocol::SnapshotsRequest{}));
  REQUIRE(snaps.ok());
  const auto* list = snaps.Get("snapshots");
  REQUIRE(list->via.array.size == 3);
  const auto& restored = list->via.array.ptr[2];
  CHECK(Reply::Find(restored, "version")->via.u64 == 3);
  CHECK(Reply::Find(restored, "created_unix_ms")->via.u64 ==
        static_cast<uint64_t>((*v1)->meta().created_unix_ms));
  CHECK(Reply::Find(restored, "steps")->via.u64 == (*v1)->meta().training_steps);
  // Version 3 answers as version 1 did.
  protocol::QueryRequest q = TailQuery("mug", "atLocation", 5);
  Reply a = c.Call(Req(q));
  CHECK(a.U("version") == 3);
  CHECK(Results(a) == Expected(**v1, Slot::kTail, "mug", "atLocation", 5));
}

TEST_CASE("a truncated or bit-flipped snapshot file is refused and the served version is unchanged") {
  Daemon d;
  RawClient c(d.endpoint());
  ObserveHousehold(c);
  REQUIRE(d.server().Publish(MakeSnapshot(d.store(), 1)).ok());
  const std::string file = EncodeSnapshot(*d.server().service()->Latest());
  std::vector<std::string> bad;
  for (size_t n : {size_t{1}, size_t{8}, size_t{20}, file.size() / 2, file.size() - 1}) bad.push_back(file.substr(0, n));
  for (size_t pos : {size_t{0}, size_t{9}, size_t{17}, file.size() / 2, file.size() - 5, file.size() - 1}) {
    std::string f = file;
    f[pos] = static_cast<char>(f[pos] ^ 0x10);
    bad.push_back(f);
  }
  bad.push_back(file + "x");
  for (const std::string& f : bad) {
    protocol::RestoreRequest rs;
    rs.data = f;
    Reply r = c.Call(Req(rs));
    CHECK_FALSE(r.ok());
    const std::string code = r.code();
    CHECK((code == "corruption" || code == "bad_request"));
    CHECK_THAT(r.message(), Catch::Matchers::Contains("restore: the snapshot file is refused"));
  }
  protocol::RestoreRequest flipped;
  flipped.data = file;
  flipped.data[file.size() / 2] ^= 1;
  CHECK(c.Call(Req(flipped)).code() == "corruption");
  CHECK(d.server().service()->Latest()->meta().version == 1);
  CHECK(d.store().SnapshotVersions() == std::vector<uint64_t>{1});
  CHECK(c.Call(Req(TailQuery("mug", "atLocation"))).U("version") == 1);
}

TEST_CASE("stats reports counts, versions, memory and per-op latency") {
  Daemon d;
  RawClient c(d.endpoint());
  ObserveHousehold(c);
  REQUIRE(d.server().Publish(MakeSnapshot(d.store(), 1)).ok());
  for (int i = 0; i < 5; ++i) REQUIRE(c.Call(Req(TailQuery("mug", "atLocation"))).ok());
  CHECK_FALSE(c.Call(Req(TailQuery("nobody", "atLocation"))).ok());
  Reply s = c.Call(Req(protocol::StatsRequest{}));
  REQUIRE(s.ok());
  CHECK(s.U("observations") == Household().size());
  CHECK(s.U("unique_triples") == Household().size());
  CHECK(s.U("entities") == d.store().num_entities());
  CHECK(s.U("relations") == 3);
  CHECK(s.U("version") == 1);
  CHECK(s.U("snapshots_retained") == 1);
  CHECK(s.U("workers") == ServerOptions{}.workers);
  CHECK(s.U("rss_bytes") > 0);
  CHECK(s.U("model_bytes") > 0);
  const auto* ops = s.Get("ops");
  REQUIRE(ops);
  const auto* query = Reply::Find(*ops, "query");
  REQUIRE(query);
  CHECK(Reply::Find(*query, "requests")->via.u64 == 6);
  CHECK(Reply::Find(*query, "errors")->via.u64 == 1);
  CHECK(Reply::Find(*query, "p50_ms")->via.f64 > 0);
}

TEST_CASE("metrics() counts replies by op and error code, and each latency histogram holds every reply") {
  Daemon d;
  RawClient c(d.endpoint());
  ObserveHousehold(c);
  REQUIRE(d.server().Publish(MakeSnapshot(d.store(), 1)).ok());
  for (int i = 0; i < 3; ++i) REQUIRE(c.Call(Req(TailQuery("mug", "atLocation"))).ok());
  CHECK(c.Call(Req(TailQuery("nobody", "atLocation"))).code() == "unknown_entity");
  CHECK(c.Call(Req(protocol::ExportRequest{7})).code() == "unknown_version");
  CHECK(c.Call(std::string("\xc1")).code() == "bad_request");  // not msgpack
  Msg unknown;
  unknown.Map(1).S("op").S("frobnicate");
  CHECK(c.Call(unknown.str()).code() == "unknown_op");

  const ServerMetrics m = d.server().metrics();
  auto errors = [](const OpMetrics& o, StatusCode code) { return o.errors[static_cast<int>(code)]; };
  auto all_errors = [](const OpMetrics& o) { return std::accumulate(o.errors.begin(), o.errors.end(), uint64_t{0}); };
  const OpMetrics& query = m.ops[static_cast<int>(protocol::Op::kQuery)];
  CHECK(query.requests == 4);
  CHECK(errors(query, StatusCode::kUnknownEntity) == 1);
  CHECK(all_errors(query) == 1);
  const OpMetrics& exp = m.ops[static_cast<int>(protocol::Op::kExport)];
  CHECK(exp.requests == 1);
  CHECK(errors(exp, StatusCode::kUnknownVersion) == 1);
  CHECK(m.undecoded.requests == 2);
  CHECK(errors(m.undecoded, StatusCode::kInvalidArgument) == 1);
  CHECK(errors(m.undecoded, StatusCode::kUnknownOp) == 1);
  CHECK(all_errors(m.ops[static_cast<int>(protocol::Op::kObserve)]) == 0);
  for (const OpMetrics* o : {&query, &exp, &m.undecoded}) {
    CHECK(std::accumulate(o->latency.counts.begin(), o->latency.counts.end(), uint64_t{0}) == o->requests);
    CHECK(o->latency.sum_seconds > 0);
  }
  CHECK(LatencyCounts::UpperBoundSeconds(3) == 2e-6);  // four buckets per power of two microseconds
  CHECK(m.workers == ServerOptions{}.workers);

  // The stats op reads the same counters.
  Reply s = c.Call(Req(protocol::StatsRequest{}));
  const auto* q = Reply::Find(*s.Get("ops"), "query");
  REQUIRE(q);
  CHECK(Reply::Find(*q, "requests")->via.u64 == query.requests);
  CHECK(Reply::Find(*q, "errors")->via.u64 == all_errors(query));
  Result<protocol::StatsReply> direct = d.server().Stats();
  REQUIRE(direct.ok());
  CHECK(direct->observations == Household().size());
  CHECK(direct->version == 1);
}

TEST_CASE("a battery of bad requests: each gets a clear error, nothing changes, the server keeps serving") {
  Daemon d;
  RawClient c(d.endpoint());
  ObserveHousehold(c);
  REQUIRE(d.server().Publish(MakeSnapshot(d.store(), 1)).ok());
  const Seq seq = d.store().last_seq();
  const size_t entities = d.store().num_entities();
  const size_t relations = d.store().num_relations();

  struct Case {
    const char* what;
    std::string bytes;
    const char* code;
  };
  std::vector<Case> cases;
  cases.push_back({"not msgpack", std::string("\xc1garbage", 8), "bad_request"});
  cases.push_back({"empty", "", "bad_request"});
  {
    Msg m;
    m.Map(2).S("op").S("observe").S("triples").Array(2).Triple("a", "b", "c");
    cases.push_back({"truncated", m.str(), "bad_request"});
  }
  {
    Msg m;
    m.Map(2).S("op").S("observe").S("triples").U(5);
    cases.push_back({"wrong type", m.str(), "bad_request"});
  }
  {
    Msg m;
    m.Map(1).S("op").S("observe");
    cases.push_back({"missing field", m.str(), "bad_request"});
  }
  {
    Msg m;
    m.Map(2).S("op").S("query").S("h").S("mug");
    cases.push_back({"two missing slots", m.str(), "bad_request"});
  }
  {
    Msg m;
    m.Map(1).S("op").S("explode");
    cases.push_back({"unknown op", m.str(), "unknown_op"});
  }
  {
    Msg m;
    m.Map(4).S("op").S("query").S("h").S("mug").S("r").S("atLocation").S("k").U(0);
    cases.push_back({"k of 0", m.str(), "bad_request"});
  }
  {
    Msg m;
    m.Map(4).S("op").S("query").S("h").S("mug").S("r").S("atLocation").S("k").U(1000000000);
    cases.push_back({"k of 10^9", m.str(), "too_large"});
  }
  {
    std::string nest(100, '\x91');
    cases.push_back({"deep nesting", nest + "\xc0", "bad_request"});
  }
  {
    Msg m;
    m.Map(2).S("op").S("observe").S("triples").Array(1).Triple("a", "", "c");
    cases.push_back({"invalid name in observe", m.str(), "bad_request"});
  }
  {
    Msg m;
    m.Map(2).S("op").S("observe").S("triples").Array(2).Triple("new-thing", "r", "c").Triple("x", "y", std::string(2000, 'z'));
    cases.push_back({"one bad triple in a batch", m.str(), "bad_request"});
  }
  {
    Msg m;
    m.Map(2).S("op").S("observe").S("triples").Array(10001);
    for (int i = 0; i < 10001; ++i) m.Triple("bulk", "r", std::to_string(i));
    cases.push_back({"too many triples", m.str(), "too_large"});
  }
  {
    Msg m;
    m.Map(3).S("op").S("query").S("h").S("zebra").S("r").S("atLocation");
    cases.push_back({"unknown entity", m.str(), "unknown_entity"});
  }
  {
    Msg m;
    m.Map(2).S("op").S("restore").S("data").Bin("not a snapshot file");
    cases.push_back({"restore garbage", m.str(), "corruption"});
  }
  for (const Case& k : cases) {
    INFO(k.what);
    Reply r = c.Call(k.bytes);
    CHECK_FALSE(r.ok());
    CHECK(r.code() == k.code);
    CHECK_FALSE(r.message().empty());
    CHECK(c.Call(Req(protocol::PingRequest{})).ok());
  }
  // A multi-frame request from a DEALER client.
  {
    RawClient dealer(d.endpoint(), RawClient::Kind::kDealer);
    Msg m;
    m.Map(1).S("op").S("ping");
    dealer.SendFrames({m.str(), m.str()});
    auto r = dealer.Recv();
    REQUIRE(r);
    Reply reply(*r);
    CHECK(reply.code() == "bad_request");
    CHECK_THAT(reply.message(), Catch::Matchers::Contains("exactly one frame"));
  }
  CHECK(d.store().last_seq() == seq);
  CHECK(d.store().num_entities() == entities);
  CHECK(d.store().num_relations() == relations);
  CHECK_FALSE(d.store().FindEntity("new-thing").has_value());
  CHECK(d.store().SnapshotVersions() == std::vector<uint64_t>{1});
  CHECK(d.server().service()->Latest()->meta().version == 1);
}

// A DEALER client that sent [map, ""] used to get [map, "", error]: the
// frames up to the empty one were taken for a routing envelope and sent
// back, so the client read its own request as the reply.
TEST_CASE("odd framing gets one error frame after the envelope and never the request's own bytes") {
  Daemon d;
  Msg m;
  m.Map(2).S("op").S("ping").S("id").S("framing-1");
  const std::string map = m.str();
  auto check_error = [&](const std::string& frame, const char* message_part) {
    CHECK(frame.find(map) == std::string::npos);
    Reply r(frame);
    CHECK_FALSE(r.ok());
    CHECK(r.code() == "bad_request");
    CHECK_THAT(r.message(), Catch::Matchers::Contains(message_part));
  };
  struct Case {
    const char* what;
    std::vector<std::string> frames;
    bool reply_delimited;  // the reply starts with the client's empty delimiter
    const char* message_part;
  };
  const std::vector<Case> cases = {
      {"map, then an empty frame", {map, ""}, false, "got 2 frames"},
      {"map, empty, map", {map, "", map}, false, "got 3 frames"},
      {"two maps", {map, map}, false, "got 2 frames"},
      {"one empty frame", {""}, false, "empty message"},
      {"delimiter, map, empty", {"", map, ""}, true, "got 2 frames"},
      {"delimiter, empty, map", {"", "", map}, true, "got 2 frames"},
      {"a zero-led frame, then map", {std::string("\0abcd", 5), map}, false, "got 2 frames"},
  };
  for (const Case& k : cases) {
    INFO(k.what);
    RawClient dealer(d.endpoint(), RawClient::Kind::kDealer);
    dealer.SendFrames(k.frames);
    auto frames = dealer.RecvFrames();
    REQUIRE(frames);
    REQUIRE(frames->size() == (k.reply_delimited ? 2u : 1u));
    if (k.reply_delimited) CHECK((*frames)[0].empty());
    check_error(frames->back(), k.message_part);
  }
  // A REQ client's multi-frame request: the reply keeps only REQ's own
  // delimiter, so the REQ socket accepts it.
  {
    RawClient req(d.endpoint(), RawClient::Kind::kReq);
    req.SendFrames({map, ""});
    auto frames = req.RecvFrames();
    REQUIRE(frames);
    REQUIRE(frames->size() == 1);
    check_error(frames->front(), "got 2 frames");
  }
  // Well-formed requests still get their reply, with each framing.
  for (auto kind : {RawClient::Kind::kReq, RawClient::Kind::kDealer, RawClient::Kind::kDealerWithDelimiter}) {
    RawClient c(d.endpoint(), kind);
    CHECK(c.Call(map).Str("id") == "framing-1");
  }
}

TEST_CASE("a REQ client behind a ROUTER-DEALER broker gets its reply through the broker") {
  Daemon d;
  zmq::context_t ctx;
  zmq::socket_t front(ctx, zmq::socket_type::router), back(ctx, zmq::socket_type::dealer);
  front.set(zmq::sockopt::linger, 0);
  back.set(zmq::sockopt::linger, 0);
  front.bind("tcp://127.0.0.1:*");
  const std::string broker = front.get(zmq::sockopt::last_endpoint);
  back.connect(d.endpoint());
  std::atomic<bool> stop{false};
  std::thread relay([&] {
    std::vector<zmq::message_t> msg;
    while (!stop.load()) {
      zmq::pollitem_t items[2] = {{front.handle(), 0, ZMQ_POLLIN, 0}, {back.handle(), 0, ZMQ_POLLIN, 0}};
      zmq::poll(items, 2, std::chrono::milliseconds(20));
      for (int i = 0; i < 2; ++i) {
        if (!(items[i].revents & ZMQ_POLLIN)) continue;
        msg.clear();
        (void)zmq::recv_multipart(i == 0 ? front : back, std::back_inserter(msg));
        (void)zmq::send_multipart(i == 0 ? back : front, msg);
      }
    }
  });
  {
    RawClient c(broker, RawClient::Kind::kReq);
    Msg m;
    m.Map(2).S("op").S("ping").S("id").S("via-broker");
    Reply r = c.Call(m.str());
    CHECK(r.ok());
    CHECK(r.Str("id") == "via-broker");
    // Odd framing through the broker is answered through it too.
    c.SendFrames({m.str(), ""});
    auto frames = c.RecvFrames();
    REQUIRE(frames);
    REQUIRE(frames->size() == 1);
    CHECK(Reply(frames->front()).code() == "bad_request");
  }
  stop.store(true);
  relay.join();
}

// Requests refused while their fields were decoded used to be counted
// nowhere in stats.ops: 83 bad observes left ops.observe.requests at 0.
TEST_CASE("stats.ops counts requests refused while decoding under their op, undecodable ones apart") {
  Daemon d;
  RawClient c(d.endpoint());
  auto bad = [&](const std::string& bytes) { CHECK_FALSE(c.Call(bytes).ok()); };
  for (int i = 0; i < 3; ++i) {
    Msg m;
    m.Map(2).S("op").S("observe").S("triples").Array(1).Triple("", "r", "t");
    bad(m.str());
  }
  for (int i = 0; i < 2; ++i) {
    Msg m;
    m.Map(4).S("op").S("query").S("h").S("mug").S("r").S("atLocation").S("k").U(0);
    bad(m.str());
  }
  {
    Msg m;
    m.Map(1).S("op").S("restore");
    bad(m.str());
  }
  // Nothing says which op these are.
  bad("hello world");
  bad(std::string("\x91\x01", 2));
  {
    Msg m;
    m.Map(1).S("op").S("explode");
    bad(m.str());
  }
  {
    Msg m;
    m.Map(1).S("x").U(1);
    bad(m.str());
  }
  {
    RawClient dealer(d.endpoint(), RawClient::Kind::kDealer);
    Msg m;
    m.Map(1).S("op").S("ping");
    dealer.SendFrames({m.str(), ""});
    REQUIRE(dealer.RecvFrames());
  }
  Reply s = c.Call(Req(protocol::StatsRequest{}));
  REQUIRE(s.ok());
  const auto* ops = s.Get("ops");
  REQUIRE(ops);
  auto count = [&](const char* op, const char* field) {
    const auto* o = Reply::Find(*ops, op);
    REQUIRE(o);
    const auto* v = Reply::Find(*o, field);
    REQUIRE(v);
    return v->via.u64;
  };
  CHECK(count("observe", "requests") == 3);
  CHECK(count("observe", "errors") == 3);
  CHECK(count("query", "requests") == 2);
  CHECK(count("query", "errors") == 2);
  CHECK(count("restore", "requests") == 1);
  CHECK(count("restore", "errors") == 1);
  CHECK(count("ping", "requests") == 0);
  CHECK(s.U("undecodable_requests") == 5);
  // Every reply is counted once: 11 errors, then the stats request.
  const ServerCounters sc = d.server().counters();
  CHECK(sc.requests == 12);
  CHECK(sc.errors == 11);
}

TEST_CASE("a message over max_message_bytes drops the connection and the server keeps serving") {
  ServerOptions o;
  o.max_message_bytes = size_t{1} << 20;
  Daemon d(o);
  {
    RawClient big(d.endpoint(), RawClient::Kind::kDealer);
    std::string huge(size_t{100} << 20, 'x');  // 100 MB
    big.Send(huge);
    CHECK_FALSE(big.Recv(1000).has_value());
  }
  RawClient c(d.endpoint());
  CHECK(c.Call(Req(protocol::PingRequest{})).ok());
  CHECK(d.store().last_seq() == 0);
}

TEST_CASE("on restart the newest persisted snapshot is served at once") {
  Daemon d;
  std::shared_ptr<const Snapshot> before;
  {
    RawClient c(d.endpoint());
    ObserveHousehold(c);
    REQUIRE(d.server().Publish(MakeSnapshot(d.store(), 1)).ok());
    REQUIRE(d.server().Publish(MakeSnapshot(d.store(), 2)).ok());
    before = d.server().service()->Latest();
  }
  d.Restart();
  RawClient c(d.endpoint());
  Reply r = c.Call(Req(TailQuery("mug", "atLocation", 4)));
  REQUIRE(r.ok());
  CHECK(r.U("version") == 2);
  CHECK(Results(r) == Expected(*before, Slot::kTail, "mug", "atLocation", 4));
  protocol::QueryRequest pinned = TailQuery("mug", "atLocation", 4);
  pinned.version = 1;
  CHECK(c.Call(Req(pinned)).ok());
  // The next version continues from the persisted ones.
  auto v = d.server().Publish(MakeSnapshot(d.store(), 3));
  REQUIRE(v.ok());
  CHECK(*v == 3);
}

TEST_CASE("swap under load: every reply is consistent with the version it names") {
  ServerOptions o;
  o.service.publishing.retention.retain = 3;
  Daemon d(o);
  {
    RawClient c(d.endpoint());
    ObserveHousehold(c);
  }
  std::mutex mu;
  std::map<uint64_t, std::shared_ptr<const Snapshot>> published;  // guarded by mu
  auto publish = [&](uint64_t seed) {
    auto snap = MakeSnapshot(d.store(), seed);
    std::lock_guard<std::mutex> lock(mu);
    auto v = d.server().Publish(snap);
    REQUIRE(v.ok());
    published[*v] = d.server().service()->registry().Get(*v).value();
  };
  publish(1);

  std::atomic<bool> done{false};
  std::atomic<int> checked{0};
  std::atomic<int> mismatches{0};
  std::vector<std::thread> clients;
  for (int t = 0; t < 3; ++t) {
    clients.emplace_back([&, t] {
      RawClient c(d.endpoint(), t == 1 ? RawClient::Kind::kDealer : RawClient::Kind::kReq);
      const std::vector<std::pair<std::string, std::string>> qs = {
          {"mug", "atLocation"}, {"knife", "hasMaterial"}, {"book", "hasAffordance"}};
      int i = 0;
      while (!done.load()) {
        const auto& [h, r] = qs[static_cast<size_t>(i++) % qs.size()];
        c.Send(protocol::EncodeRequest(Req(TailQuery(h, r, 5))));
        auto frames = c.RecvFrames(10000);
        if (!frames || frames->size() != 1) {
          mismatches.fetch_add(1);
          return;
        }
        auto reply = ParseQueryReply((*frames)[0]);
        if (!reply) {
          mismatches.fetch_add(1);
          continue;
        }
        std::shared_ptr<const Snapshot> snap;
        {
          std::lock_guard<std::mutex> lock(mu);
          auto it = published.find(reply->version);
          if (it != published.end()) snap = it->second;
        }
        if (!snap || reply->results != ExpectedUnchecked(*snap, h, r, 5)) mismatches.fetch_add(1);
        checked.fetch_add(1);
      }
    });
  }
  for (uint64_t seed = 2; seed <= 30; ++seed) {
    publish(seed);
    std::this_thread::sleep_for(std::chrono::milliseconds(10));
  }
  done.store(true);
  for (auto& t : clients) t.join();
  CHECK(mismatches.load() == 0);
  CHECK(checked.load() > 30);
  CHECK(d.server().service()->Latest()->meta().version == 30);
}

namespace {

// A handler whose ops block until released, or throw.
class SlowHandler : public Handler {
 public:
  std::atomic<bool> release{false};
  std::atomic<int> entered{0};
  Result<protocol::PingReply> Ping(const protocol::PingRequest&) override {
    entered.fetch_add(1);
    while (!release.load()) std::this_thread::sleep_for(std::chrono::milliseconds(5));
    return protocol::PingReply{"slow", 7};
  }
  Result<protocol::ObserveReply> Observe(const protocol::ObserveRequest&) override {
    throw std::runtime_error("handler bug");
  }
  Result<protocol::QueryReply> Query(const protocol::QueryRequest&) override { return Status::NotReady("x"); }
  Result<protocol::ScoreReply> Score(const protocol::ScoreRequest&) override { return Status::NotReady("x"); }
  Result<protocol::SnapshotsReply> Snapshots(const protocol::SnapshotsRequest&) override {
    return protocol::SnapshotsReply{};
  }
  Result<protocol::ExportReply> Export(const protocol::ExportRequest&) override { return Status::NotReady("x"); }
  Result<protocol::RestoreReply> Restore(const protocol::RestoreRequest&) override {
    return Status::NotReady("x");
  }
  Result<protocol::StatsReply> Stats(const protocol::StatsRequest&) override { return protocol::StatsReply{}; }
};

}  // namespace

TEST_CASE("a handler that throws gets an internal error reply and the server keeps serving") {
  SlowHandler h;
  h.release = true;
  ServerOptions o;
  o.bind = "tcp://127.0.0.1:*";
  auto s = Server::StartWithHandler(o, &h);
  REQUIRE(s.ok());
  RawClient c((*s)->endpoint());
  Reply r = c.Call(Req(Observation({{"a", "b", "c"}})));
  CHECK(r.code() == "internal");
  CHECK_THAT(r.message(), Catch::Matchers::Contains("handler bug"));
  CHECK(c.Call(Req(protocol::PingRequest{})).ok());
}

TEST_CASE("Stop finishes the requests in flight and answers new ones not_ready") {
  SlowHandler h;
  ServerOptions o;
  o.bind = "tcp://127.0.0.1:*";
  o.workers = 2;
  auto s = Server::StartWithHandler(o, &h);
  REQUIRE(s.ok());
  Server& server = **s;
  RawClient slow(server.endpoint());
  slow.Send(protocol::EncodeRequest(Req(protocol::PingRequest{})));
  while (h.entered.load() == 0) std::this_thread::sleep_for(std::chrono::milliseconds(2));
  std::thread stopper([&] { server.Stop(); });
  std::this_thread::sleep_for(std::chrono::milliseconds(100));
  // A request arriving while stopping is answered, not dropped.
  RawClient late(server.endpoint());
  Reply lr = late.Call(Req(protocol::SnapshotsRequest{}));
  CHECK(lr.code() == "not_ready");
  CHECK_THAT(lr.message(), Catch::Matchers::Contains("shutting down"));
  h.release = true;
  auto r = slow.Recv(5000);
  REQUIRE(r);
  CHECK(Reply(*r).ok());
  stopper.join();
  CHECK(server.counters().in_flight == 0);
  CHECK(server.counters().rejected_while_stopping >= 1);
}

TEST_CASE("Start refuses unusable options and an endpoint in use") {
  SlowHandler h;
  ServerOptions o;
  o.bind = "tcp://127.0.0.1:*";
  o.workers = 0;
  CHECK(Server::StartWithHandler(o, &h).status().code() == StatusCode::kInvalidArgument);
  o.workers = 1;
  auto first = Server::StartWithHandler(o, &h);
  REQUIRE(first.ok());
  o.bind = (*first)->endpoint();
  auto second = Server::StartWithHandler(o, &h);
  CHECK(second.status().code() == StatusCode::kIOError);
  o.bind = "not-an-endpoint";
  CHECK(Server::StartWithHandler(o, &h).status().code() == StatusCode::kIOError);
}
