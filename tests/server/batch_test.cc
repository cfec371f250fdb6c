// Queries answered together (Handler::QueryBatch, the server's batches)
// against the same queries answered alone and against a full float32 scan,
// on a real store in a temp folder and a real server on loopback.
#include <sched.h>

#include <chrono>
#include <cstring>
#include <filesystem>
#include <fstream>
#include <map>
#include <random>
#include <thread>

#include "robocse/server.h"
#include "robocse/thread_priority.h"
#include "server/test_util.h"

using namespace robocse;
using namespace robocse::testing;
using protocol::Slot;

namespace {

constexpr size_t kEntities = 3000;  // above ScanOptions::min_compact_rows: the compact scan answers

std::string E(size_t i) { return "e" + std::to_string(i); }
std::string R(size_t i) { return "r" + std::to_string(i); }

// A store of kEntities entities and 4 relations, with hub entities that
// have many known completions (so exclude_known drops many candidates), and
// a snapshot over it whose entity rows repeat (so scores tie).
std::shared_ptr<const Snapshot> Fill(Store& store, std::mt19937_64& rng) {
  ObserveBatch batch;
  for (size_t i = 0; i < kEntities; ++i) batch.triples.push_back({E(i), R(i % 4), E((i * 7 + 1) % kEntities)});
  for (size_t j = 0; j < 400; ++j) batch.triples.push_back({E(0), R(0), E(rng() % kEntities)});
  for (size_t j = 0; j < 400; ++j) batch.triples.push_back({E(rng() % kEntities), R(1), E(5)});
  batch.time_unix_ms = 1700000000000;
  REQUIRE(store.Observe(batch).ok());
  ModelOptions mo;
  mo.dim = 24;
  mo.init_scale = 0.4f;
  Vocabulary entities = store.Entities();
  Vocabulary relations = store.Relations();
  Result<Model> m = Model::Create(mo, entities.size(), relations.size(), 17);
  REQUIRE(m.ok());
  for (size_t e = 9; e < entities.size(); e += 9) {
    std::memcpy(m->entity(static_cast<EntityId>(e)), m->entity(static_cast<EntityId>(rng() % e)), 24 * sizeof(float));
  }
  SnapshotMeta meta;
  meta.trained_through_seq = store.last_seq();
  return std::make_shared<const Snapshot>(meta, std::move(entities), std::move(relations), std::move(*m));
}

protocol::QueryRequest RandomQuery(std::mt19937_64& rng) {
  protocol::QueryRequest q;
  const int side = static_cast<int>(rng() % 5);
  // Hubs (e0 with r0, e5 with r1) half the time.
  const bool hub = rng() % 2 == 0;
  if (side < 2) {
    q.missing = Slot::kTail;
    q.h = hub ? E(0) : E(rng() % kEntities);
    q.r = hub ? R(0) : R(rng() % 4);
  } else if (side < 4) {
    q.missing = Slot::kHead;
    q.r = hub ? R(1) : R(rng() % 4);
    q.t = hub ? E(5) : E(rng() % kEntities);
  } else {
    q.missing = Slot::kRelation;
    q.h = E(rng() % kEntities);
    q.t = E(rng() % kEntities);
  }
  const uint32_t ks[] = {1, 5, 10, 50, 150};
  q.k = ks[rng() % 5];
  q.exclude_known = rng() % 2 == 0;
  return q;
}

// The answer of the full float32 scan, excluding what the store knows.
std::vector<std::pair<std::string, float>> FullScan(const Snapshot& s, const Store& store,
                                                    const protocol::QueryRequest& q) {
  const Model& m = s.model();
  std::vector<float> scores;
  const Vocabulary* names = &s.entities();
  std::function<bool(uint32_t)> exclude;
  if (q.missing == Slot::kTail) {
    scores.resize(s.entities().size());
    m.ScoreTails(*s.entities().Find(*q.h), *s.relations().Find(*q.r), scores.data());
    if (q.exclude_known) {
      exclude = [&](uint32_t id) {
        return store.IsKnown(Triple{*store.FindEntity(*q.h), *store.FindRelation(*q.r),
                                    *store.FindEntity(s.entities().Name(id))});
      };
    }
  } else if (q.missing == Slot::kHead) {
    scores.resize(s.entities().size());
    m.ScoreHeads(*s.relations().Find(*q.r), *s.entities().Find(*q.t), scores.data());
    if (q.exclude_known) {
      exclude = [&](uint32_t id) {
        return store.IsKnown(Triple{*store.FindEntity(s.entities().Name(id)), *store.FindRelation(*q.r),
                                    *store.FindEntity(*q.t)});
      };
    }
  } else {
    scores.resize(s.relations().size());
    m.ScoreRelations(*s.entities().Find(*q.h), *s.entities().Find(*q.t), scores.data());
    names = &s.relations();
    if (q.exclude_known) {
      exclude = [&](uint32_t id) {
        return store.IsKnown(Triple{*store.FindEntity(*q.h), *store.FindRelation(s.relations().Name(id)),
                                    *store.FindEntity(*q.t)});
      };
    }
  }
  std::vector<std::pair<std::string, float>> out;
  for (const ScoredId& x : TopK(scores.data(), scores.size(), q.k, exclude)) out.emplace_back(names->Name(x.id), x.score);
  return out;
}

// The msgpack encoding of a string id, as protocol::Request::id holds it.
std::string IdOf(int i) {
  msgpack::sbuffer buf;
  msgpack::pack(buf, std::to_string(i));
  return std::string(buf.data(), buf.size());
}

bool SameReply(const protocol::QueryReply& a, const protocol::QueryReply& b) {
  if (a.version != b.version || a.results.size() != b.results.size()) return false;
  for (size_t i = 0; i < a.results.size(); ++i) {
    const auto& x = a.results[i];
    const auto& y = b.results[i];
    if (x.name != y.name || std::memcmp(&x.score, &y.score, sizeof(float)) != 0 ||
        std::memcmp(&x.probability, &y.probability, sizeof(float)) != 0 ||
        std::memcmp(&x.confidence, &y.confidence, sizeof(float)) != 0) {
      return false;
    }
  }
  return true;
}

// The CPUs this process may run on (at least one).
std::vector<int> AllowedCpuList() {
  std::vector<int> cpus = AllowedCpus();
  REQUIRE(!cpus.empty());
  return cpus;
}

// Each thread of this process: its name and the CPUs it may run on, as
// /proc shows them ("0-1", "1").
std::vector<std::pair<std::string, std::string>> Threads() {
  std::vector<std::pair<std::string, std::string>> out;
  for (const auto& task : std::filesystem::directory_iterator("/proc/self/task")) {
    std::ifstream comm(task.path() / "comm");
    std::ifstream status(task.path() / "status");
    std::string name, line, cpus;
    std::getline(comm, name);
    while (std::getline(status, line)) {
      if (line.rfind("Cpus_allowed_list:", 0) == 0) cpus = line.substr(line.find_first_not_of(" \t", 18));
    }
    out.emplace_back(name, cpus);
  }
  return out;
}

}  // namespace

TEST_CASE("served top k equals a full float32 scan, and a batch answers each query as alone") {
  TempDir dir;
  auto store = Store::Open(dir.path(), StoreOptions{});
  REQUIRE(store.ok());
  std::mt19937_64 rng(23);
  auto snap = Fill(**store, rng);
  auto service = Service::Open(store->get(), ServiceOptions{});
  REQUIRE(service.ok());
  REQUIRE((*service)->publisher()->Publish(snap).ok());
  const std::shared_ptr<const Snapshot> served = (*service)->Latest();
  std::vector<protocol::QueryRequest> queries;
  for (int i = 0; i < 240; ++i) queries.push_back(RandomQuery(rng));
  std::vector<const protocol::QueryRequest*> ptrs;
  for (const auto& q : queries) ptrs.push_back(&q);
  const auto batch = (*service)->QueryBatch(ptrs);
  REQUIRE(batch.size() == queries.size());
  size_t excluded_some = 0;
  for (size_t i = 0; i < queries.size(); ++i) {
    const auto& q = queries[i];
    INFO("query " << i << " missing " << static_cast<int>(q.missing) << " k " << q.k << " exclude_known "
                  << q.exclude_known);
    auto alone = (*service)->Query(q);
    REQUIRE(alone.ok());
    REQUIRE(batch[i].ok());
    REQUIRE(SameReply(*batch[i], *alone));
    const auto want = FullScan(*served, **store, q);
    REQUIRE(alone->results.size() == want.size());
    for (size_t j = 0; j < want.size(); ++j) {
      REQUIRE(alone->results[j].name == want[j].first);
      REQUIRE(std::memcmp(&alone->results[j].score, &want[j].second, sizeof(float)) == 0);
    }
    if (q.exclude_known) {
      protocol::QueryRequest all = q;
      all.exclude_known = false;
      auto unfiltered = (*service)->Query(all);
      REQUIRE(unfiltered.ok());
      bool differs = unfiltered->results.size() != alone->results.size();
      for (size_t j = 0; !differs && j < alone->results.size(); ++j) {
        differs = unfiltered->results[j].name != alone->results[j].name;
      }
      excluded_some += differs;
    }
  }
  // The hubs' known completions do change answers.
  CHECK(excluded_some > 0);
  // An error in a batch is that query's alone.
  protocol::QueryRequest bad = queries[0];
  bad.h = "no-such-entity";
  bad.missing = Slot::kTail;
  bad.r = R(0);
  const protocol::QueryRequest* mixed[] = {&queries[1], &bad, &queries[2]};
  const auto m = (*service)->QueryBatch(mixed);
  CHECK(m[0].ok());
  CHECK(m[1].status().code() == StatusCode::kUnknownEntity);
  CHECK(m[2].ok());
}

TEST_CASE("queries from many clients at once are answered in batches with the bytes each gets alone") {
  ServerOptions o;
  o.workers = 2;
  // Batches answered by the front end's thread (the default here: one
  // thread scans at a time), by the workers, by the workers beside a
  // pinned front end, and by a front end that polls before it sleeps.
  const int mode = GENERATE(0, 1, 2, 3);
  o.front_scan = mode != 1;
  if (mode == 2) o.serving_cpu = AllowedCpuList().back();
  if (mode == 3) o.poll_us = 500;
  INFO("front_scan " << o.front_scan << ", serving_cpu " << o.serving_cpu << ", poll_us " << o.poll_us);
  Daemon d(o);
  std::mt19937_64 rng(31);
  auto snap = Fill(d.store(), rng);
  REQUIRE(d.server().Publish(snap).ok());
  std::vector<protocol::QueryRequest> queries;
  for (int i = 0; i < 400; ++i) queries.push_back(RandomQuery(rng));
  // 8 DEALER clients with 50 queries each in flight.
  std::map<std::string, std::string> together;
  std::mutex mu;
  std::vector<std::thread> threads;
  for (int c = 0; c < 8; ++c) {
    threads.emplace_back([&, c] {
      RawClient client(d.endpoint(), RawClient::Kind::kDealer);
      for (int i = c; i < 400; i += 8) {
        protocol::Request req = Req(queries[i]);
        req.id = IdOf(i);
        client.Send(protocol::EncodeRequest(req));
      }
      for (int i = c; i < 400; i += 8) {
        auto r = client.Recv(20000);
        if (!r) break;
        std::lock_guard<std::mutex> l(mu);
        together[Reply(*r).Str("id")] = *r;
      }
    });
  }
  for (auto& t : threads) t.join();
  REQUIRE(together.size() == 400);
  CHECK(d.server().counters().batched_queries > 0);
  if (mode == 0 || mode == 3) {
    CHECK(d.server().counters().front_scanned_queries > 0);
  } else {
    CHECK(d.server().counters().front_scanned_queries == 0);
  }
  RawClient alone(d.endpoint());
  for (int i = 0; i < 400; ++i) {
    protocol::Request req = Req(queries[i]);
    req.id = IdOf(i);
    alone.Send(protocol::EncodeRequest(req));
    auto r = alone.Recv(10000);
    REQUIRE(r);
    INFO("query " << i);
    REQUIRE(Reply(*r).ok());
    REQUIRE(*r == together[std::to_string(i)]);
  }
}

TEST_CASE("a serving CPU holds the front end and ZeroMQ's I/O thread, and an unusable one is refused") {
  const std::vector<int> cpus = AllowedCpuList();
  const int cpu = cpus.back();
  auto pinned_to = [](const std::string& prefix, const std::string& cpu_list) {
    size_t n = 0;
    for (const auto& [name, list] : Threads()) n += name.rfind(prefix, 0) == 0 && list == cpu_list;
    return n;
  };
  auto named = [](const std::string& prefix) {
    size_t n = 0;
    for (const auto& [name, list] : Threads()) n += name.rfind(prefix, 0) == 0;
    return n;
  };
  {
    ServerOptions o;
    o.workers = 2;
    o.serving_cpu = cpu;
    Daemon d(o);
    std::mt19937_64 rng(5);
    REQUIRE(d.server().Publish(Fill(d.store(), rng)).ok());
    RawClient client(d.endpoint());
    protocol::Request req = Req(RandomQuery(rng));
    client.Send(protocol::EncodeRequest(req));
    auto r = client.Recv(10000);
    REQUIRE(r);
    CHECK(Reply(*r).ok());
    // The front end names its thread at once; it is pinned by now, having
    // answered.
    REQUIRE(named("rcse-front") == 1);
    CHECK(pinned_to("rcse-front", std::to_string(cpu)) == 1);
    CHECK(pinned_to("ZMQbg/IO", std::to_string(cpu)) >= 1);
    if (cpus.size() > 1) {
      // The workers are not pinned.
      CHECK(named("rcse-worker") == 2);
      CHECK(pinned_to("rcse-worker", std::to_string(cpu)) == 0);
    }
  }
  if (cpus.size() > 1) {
    // Unpinned, nothing of the server's is held to one CPU.
    Daemon d;
    RawClient client(d.endpoint());
    client.Send(protocol::EncodeRequest(Req(protocol::PingRequest{})));
    REQUIRE(client.Recv(10000));
    CHECK(named("rcse-front") == 1);
    CHECK(pinned_to("rcse-front", std::to_string(cpu)) == 0);
    CHECK(pinned_to("ZMQbg/IO", std::to_string(cpu)) == 0);
  }
  // A CPU outside this process's set, and one past any set, are refused
  // before anything starts.
  TempDir dir;
  auto store = Store::Open(dir.path(), StoreOptions{});
  REQUIRE(store.ok());
  for (int bad : {cpus.back() + 1, CPU_SETSIZE}) {
    ServerOptions o;
    o.bind = "tcp://127.0.0.1:*";
    o.serving_cpu = bad;
    auto sv = Server::Start(o, store->get());
    REQUIRE_FALSE(sv.ok());
    CHECK(sv.status().code() == StatusCode::kInvalidArgument);
    CHECK_THAT(sv.status().message(), Catch::Contains("serving CPU " + std::to_string(bad)) &&
                                          Catch::Contains("is not one this process may run on (CPUs "));
  }
}

TEST_CASE("a front end that polls before it sleeps answers each request as it arrives, not after its poll") {
  ServerOptions o;
  // A poll far longer than a reply takes: a request must be answered when
  // it arrives during the poll, not when the poll ends.
  o.poll_us = 50000;
  Daemon d(o);
  RawClient client(d.endpoint());
  const auto start = std::chrono::steady_clock::now();
  for (int i = 0; i < 40; ++i) {
    protocol::Request req = Req(protocol::PingRequest{});
    req.id = IdOf(i);
    client.Send(protocol::EncodeRequest(req));
    auto r = client.Recv(10000);
    REQUIRE(r);
    CHECK(Reply(*r).Str("id") == std::to_string(i));
  }
  // 40 polls run out would take 2 s.
  CHECK(std::chrono::steady_clock::now() - start < std::chrono::seconds(1));
}
