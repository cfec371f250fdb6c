// The C++ client against real servers on loopback ports: one endpoint as
// before, and several (a fleet): failover on silence and on refusals, one
// (source, batch_id) on every attempt, and versions that never go back.
#include "robocse/client.h"

#include <atomic>
#include <chrono>
#include <mutex>
#include <thread>

#include "server/test_util.h"

using namespace robocse;
using namespace robocse::testing;

namespace {

using Clock = std::chrono::steady_clock;

double SecondsSince(Clock::time_point start) {
  return std::chrono::duration<double>(Clock::now() - start).count();
}

// A loopback endpoint nothing listens on: a port bound once and released.
std::string DeadEndpoint() {
  zmq::context_t ctx;
  zmq::socket_t s(ctx, zmq::socket_type::router);
  s.bind("tcp://127.0.0.1:*");
  return s.get(zmq::sockopt::last_endpoint);
}

std::unique_ptr<Client> MakeClient(const std::string& endpoints, int timeout_ms, int retries) {
  ClientOptions o;
  o.endpoint = endpoints;
  o.timeout_ms = timeout_ms;
  o.retries = retries;
  auto c = Client::Create(o);
  REQUIRE(c.ok());
  return std::move(*c);
}

protocol::ScoreRequest ScoreMug() {
  protocol::ScoreRequest s;
  s.triples = {{"mug", "atLocation", "kitchen"}};
  return s;
}

// A node of a fleet as the client sees it: a real Service over a real Store,
// served through a handler that records the requests and can refuse every
// observe (a node whose replicated log cannot take the batch) or hold back
// the reply of stored ones (a reply lost on the way).
class Node : public Handler {
 public:
  Node() {
    auto st = Store::Open(dir_.path(), StoreOptions{});
    REQUIRE(st.ok());
    store_ = std::move(*st);
    auto sv = Service::Open(store_.get(), ServiceOptions{});
    REQUIRE(sv.ok());
    service_ = std::move(*sv);
    ServerOptions o;
    o.bind = "tcp://127.0.0.1:*";
    auto s = Server::StartWithHandler(o, this);
    if (!s.ok()) FAIL(s.status().ToString());
    server_ = std::move(*s);
    endpoint_ = server_->endpoint();
  }
  ~Node() override { server_.reset(); }

  const std::string& endpoint() const { return endpoint_; }
  Store& store() { return *store_; }
  Result<uint64_t> Publish(uint64_t seed) { return service_->publisher()->Publish(MakeSnapshot(*store_, seed)); }

  // Observes answered `unavailable`, storing nothing.
  std::atomic<bool> refuse_observes{false};
  // The next this many observes are stored, then answered after hold_ms.
  std::atomic<int> held_observes{0};
  int hold_ms = 0;

  std::vector<protocol::ObserveRequest> observes() {
    std::lock_guard<std::mutex> l(mu_);
    return observes_;
  }
  std::vector<protocol::QueryRequest> queries() {
    std::lock_guard<std::mutex> l(mu_);
    return queries_;
  }
  std::vector<protocol::ScoreRequest> scores() {
    std::lock_guard<std::mutex> l(mu_);
    return scores_;
  }

  Result<protocol::PingReply> Ping(const protocol::PingRequest& r) override { return service_->Ping(r); }
  Result<protocol::ObserveReply> Observe(const protocol::ObserveRequest& r) override {
    {
      std::lock_guard<std::mutex> l(mu_);
      observes_.push_back(r);
    }
    if (refuse_observes) return Status::Unavailable("the replicated log cannot take the batch now");
    auto reply = service_->Observe(r);
    if (held_observes.fetch_sub(1) > 0) std::this_thread::sleep_for(std::chrono::milliseconds(hold_ms));
    return reply;
  }
  Result<protocol::QueryReply> Query(const protocol::QueryRequest& r) override {
    {
      std::lock_guard<std::mutex> l(mu_);
      queries_.push_back(r);
    }
    return service_->Query(r);
  }
  Result<protocol::ScoreReply> Score(const protocol::ScoreRequest& r) override {
    {
      std::lock_guard<std::mutex> l(mu_);
      scores_.push_back(r);
    }
    return service_->Score(r);
  }
  Result<protocol::SnapshotsReply> Snapshots(const protocol::SnapshotsRequest& r) override {
    return service_->Snapshots(r);
  }
  Result<protocol::ExportReply> Export(const protocol::ExportRequest& r) override { return service_->Export(r); }
  Result<protocol::RestoreReply> Restore(const protocol::RestoreRequest& r) override {
    return service_->Restore(r);
  }
  Result<protocol::StatsReply> Stats(const protocol::StatsRequest& r) override { return service_->Stats(r); }

 private:
  TempDir dir_;
  std::unique_ptr<Store> store_;
  std::unique_ptr<Service> service_;
  std::unique_ptr<Server> server_;
  std::string endpoint_;
  std::mutex mu_;
  std::vector<protocol::ObserveRequest> observes_;  // guarded by mu_
  std::vector<protocol::QueryRequest> queries_;     // guarded by mu_
  std::vector<protocol::ScoreRequest> scores_;      // guarded by mu_
};

}  // namespace

TEST_CASE("endpoint lists: commas separate, spaces around are dropped, empty entries are refused") {
  ClientOptions o;
  o.endpoint = "tcp://127.0.0.1:1";
  auto one = Client::Create(o);
  REQUIRE(one.ok());
  CHECK((*one)->endpoints() == std::vector<std::string>{"tcp://127.0.0.1:1"});
  CHECK((*one)->endpoint() == "tcp://127.0.0.1:1");
  o.endpoint = " tcp://127.0.0.1:1 ,tcp://127.0.0.1:2,\tipc:///tmp/x ";
  auto three = Client::Create(o);
  REQUIRE(three.ok());
  CHECK((*three)->endpoints() == std::vector<std::string>{"tcp://127.0.0.1:1", "tcp://127.0.0.1:2", "ipc:///tmp/x"});
  CHECK((*three)->endpoint() == "tcp://127.0.0.1:1");
  CHECK_FALSE((*three)->highest_version().has_value());
  for (const char* bad : {"", " ", ",", "tcp://127.0.0.1:1,", "tcp://127.0.0.1:1,,tcp://127.0.0.1:2", ", x"}) {
    o.endpoint = bad;
    auto c = Client::Create(o);
    INFO("endpoint '" << bad << "'");
    CHECK(c.status().code() == StatusCode::kInvalidArgument);
  }
}

TEST_CASE("one endpoint: no reply is Unavailable after retries + 1 attempts, with the message as before") {
  const std::string dead = DeadEndpoint();
  auto c = MakeClient(dead, 200, 1);
  const auto start = Clock::now();
  auto r = c->Ping();
  CHECK(SecondsSince(start) >= 0.39);
  REQUIRE(r.status().code() == StatusCode::kUnavailable);
  CHECK(r.status().message() == "no reply from " + dead + " after 2 attempts of 200 ms (is robocsed running?)");
  CHECK(c->endpoint() == dead);
}

TEST_CASE("failover: a dead endpoint first and a live daemon second: the call succeeds and stays there") {
  Daemon d;
  const std::string dead = DeadEndpoint();
  auto c = MakeClient(dead + "," + d.endpoint(), 1000, 0);
  const auto start = Clock::now();
  auto first = c->Ping();
  REQUIRE(first.ok());
  CHECK(SecondsSince(start) >= 0.99);  // the dead one had its attempt
  CHECK(c->endpoint() == d.endpoint());
  // Sticky: the next calls go straight to the daemon that answered.
  for (int i = 0; i < 3; ++i) {
    const auto again = Clock::now();
    REQUIRE(c->Ping().ok());
    CHECK(SecondsSince(again) < 0.9);
    CHECK(c->endpoint() == d.endpoint());
  }
}

TEST_CASE("failover: a client of two daemons keeps answering after the one it used stops") {
  Daemon a, b;
  const std::string ea = a.endpoint(), eb = b.endpoint();
  auto c = MakeClient(ea + "," + eb, 500, 0);
  REQUIRE(c->Ping().ok());
  CHECK(c->endpoint() == ea);
  auto ack_a = c->Observe(Observation(Household()));
  REQUIRE(ack_a.ok());
  CHECK(a.store().last_seq() == Household().size());
  CHECK(b.store().last_seq() == 0);

  a.Close();
  auto ack_b = c->Observe(Observation(Household()));
  REQUIRE(ack_b.ok());
  CHECK_FALSE(ack_b->duplicate);
  CHECK(c->endpoint() == eb);
  CHECK(b.store().last_seq() == Household().size());
  REQUIRE(c->Ping().ok());
  CHECK(c->endpoint() == eb);

  // Neither answers: Unavailable after one attempt per endpoint, naming both.
  b.Close();
  auto none = c->Ping();
  REQUIRE(none.status().code() == StatusCode::kUnavailable);
  CHECK(none.status().message() == "no reply from " + eb + ", " + ea + " after 2 attempts of 500 ms (is robocsed running?)");
}

TEST_CASE("failover: a batch whose reply was lost is resent with the same batch_id and stored once") {
  Node node;
  node.held_observes = 1;
  node.hold_ms = 1500;
  const std::string dead = DeadEndpoint();
  // Three attempts: the node (stored, reply late), the dead endpoint, the node again.
  auto c = MakeClient(node.endpoint() + "," + dead, 500, 2);
  auto ack = c->Observe(Observation(Household()));
  REQUIRE(ack.ok());
  CHECK(ack->duplicate);
  CHECK(ack->accepted == Household().size());
  CHECK(ack->seq == Household().size());
  CHECK(node.store().last_seq() == Household().size());
  auto seen = node.observes();
  REQUIRE(seen.size() == 2);
  CHECK(seen[0].batch_id.has_value());
  CHECK(seen[0].source == seen[1].source);
  CHECK(seen[0].batch_id == seen[1].batch_id);
  CHECK(c->endpoint() == node.endpoint());
}

TEST_CASE("failover: an observe answered unavailable goes on to the next node with the same (source, batch_id)") {
  Node refusing;
  refusing.refuse_observes = true;
  Daemon live;
  auto c = MakeClient(refusing.endpoint() + "," + live.endpoint(), 2000, 2);
  auto ack = c->Observe(Observation(Household()));
  REQUIRE(ack.ok());
  CHECK_FALSE(ack->duplicate);
  CHECK(c->endpoint() == live.endpoint());
  CHECK(refusing.store().last_seq() == 0);
  CHECK(live.store().last_seq() == Household().size());
  auto seen = refusing.observes();
  REQUIRE(seen.size() == 1);
  REQUIRE(seen[0].batch_id.has_value());
  // The live node stored exactly the pair the refusing node was offered.
  RawClient raw(live.endpoint());
  Reply again = raw.Call(Req(Observation(Household(), seen[0].source, seen[0].batch_id)));
  REQUIRE(again.ok());
  CHECK(again.Get("duplicate")->via.boolean);
  CHECK(live.store().last_seq() == Household().size());
}

TEST_CASE("failover: when every node refuses, the last refusal comes back after one attempt per node") {
  Node n1, n2;
  n1.refuse_observes = true;
  n2.refuse_observes = true;
  auto c = MakeClient(n1.endpoint() + "," + n2.endpoint(), 2000, 2);
  auto ack = c->Observe(Observation(Household()));
  REQUIRE(ack.status().code() == StatusCode::kUnavailable);
  CHECK(ack.status().message() == "the replicated log cannot take the batch now (from " + n2.endpoint() + ")");
  CHECK(n1.observes().size() == 1);
  CHECK(n2.observes().size() == 1);

  // One endpoint: the error reply is returned as it came, with no retry.
  auto single = MakeClient(n1.endpoint(), 2000, 2);
  auto one = single->Observe(Observation(Household()));
  REQUIRE(one.status().code() == StatusCode::kUnavailable);
  CHECK(one.status().message() == "the replicated log cannot take the batch now");
  CHECK(n1.observes().size() == 2);
}

TEST_CASE("min_version: sent only with several endpoints, only when no version is pinned or given") {
  Node node;
  {
    auto seed = MakeClient(node.endpoint(), 5000, 0);
    REQUIRE(seed->Observe(Observation(Household())).ok());
  }
  for (uint64_t s = 1; s <= 2; ++s) REQUIRE(node.Publish(s).ok());

  auto single = MakeClient(node.endpoint(), 5000, 0);
  for (int i = 0; i < 2; ++i) {
    auto q = single->Query(TailQuery("mug", "atLocation", 3));
    REQUIRE(q.ok());
    CHECK(q->version == 2);
    REQUIRE(single->Score(ScoreMug()).ok());
  }
  CHECK_FALSE(single->highest_version().has_value());
  for (const auto& q : node.queries()) CHECK_FALSE(q.min_version.has_value());
  for (const auto& s : node.scores()) CHECK_FALSE(s.min_version.has_value());

  // The node listed first, a dead one second.
  auto fleet = MakeClient(node.endpoint() + "," + DeadEndpoint(), 5000, 0);
  size_t before = node.queries().size();
  auto q1 = fleet->Query(TailQuery("mug", "atLocation", 3));
  REQUIRE(q1.ok());
  CHECK(fleet->highest_version() == std::optional<uint64_t>(2));
  REQUIRE(fleet->Query(TailQuery("mug", "atLocation", 3)).ok());
  protocol::QueryRequest pinned = TailQuery("mug", "atLocation", 3);
  pinned.version = 1;
  auto old = fleet->Query(pinned);
  REQUIRE(old.ok());
  CHECK(old->version == 1);  // a pinned version is what the caller asked for
  CHECK(fleet->highest_version() == std::optional<uint64_t>(2));
  protocol::QueryRequest own = TailQuery("mug", "atLocation", 3);
  own.min_version = 1;
  REQUIRE(fleet->Query(own).ok());
  auto qs = node.queries();
  REQUIRE(qs.size() == before + 4);
  CHECK_FALSE(qs[before].min_version.has_value());              // nothing seen yet
  CHECK(qs[before + 1].min_version == std::optional<uint64_t>(2));
  CHECK_FALSE(qs[before + 2].min_version.has_value());          // pinned
  CHECK(qs[before + 3].min_version == std::optional<uint64_t>(1));  // the caller's own

  // Score, and the raw Call, record and send it too.
  REQUIRE(node.Publish(3).ok());
  auto raw = fleet->Call({{}, ScoreMug()});
  REQUIRE(raw.ok());
  CHECK(fleet->highest_version() == std::optional<uint64_t>(3));
  REQUIRE(fleet->Score(ScoreMug()).ok());
  auto ss = node.scores();
  REQUIRE(ss.size() >= 2);
  CHECK(ss[ss.size() - 2].min_version == std::optional<uint64_t>(2));
  CHECK(ss.back().min_version == std::optional<uint64_t>(3));
}

TEST_CASE("min_version: a client answered from version 3 never gets version 1 from a node behind") {
  Daemon a, b;
  const std::string ea = a.endpoint(), eb = b.endpoint();
  {
    auto ca = MakeClient(ea, 5000, 0), cb = MakeClient(eb, 5000, 0);
    REQUIRE(ca->Observe(Observation(Household())).ok());
    REQUIRE(cb->Observe(Observation(Household())).ok());
  }
  for (uint64_t s = 1; s <= 3; ++s) REQUIRE(a.server().Publish(MakeSnapshot(a.store(), s)).ok());
  REQUIRE(b.server().Publish(MakeSnapshot(b.store(), 1)).ok());

  auto c = MakeClient(ea + "," + eb, 500, 0);
  auto q = c->Query(TailQuery("mug", "atLocation", 3));
  REQUIRE(q.ok());
  CHECK(q->version == 3);
  CHECK(c->endpoint() == ea);
  CHECK(c->highest_version() == std::optional<uint64_t>(3));

  a.Close();
  auto behind = c->Query(TailQuery("mug", "atLocation", 3));
  REQUIRE_FALSE(behind.ok());
  CHECK(behind.status().code() == StatusCode::kNotReady);
  CHECK_THAT(behind.status().message(),
             Catch::Matchers::Contains("serves version 1, older than the request's min_version 3") &&
                 Catch::Matchers::Contains("(from " + eb + "); no reply from " + ea));
  auto score = c->Score(ScoreMug());
  REQUIRE_FALSE(score.ok());
  CHECK(score.status().code() == StatusCode::kNotReady);

  // Once B serves version 3 it answers.
  for (uint64_t s = 2; s <= 3; ++s) REQUIRE(b.server().Publish(MakeSnapshot(b.store(), s)).ok());
  auto caught_up = c->Query(TailQuery("mug", "atLocation", 3));
  REQUIRE(caught_up.ok());
  CHECK(caught_up->version == 3);
  CHECK(c->endpoint() == eb);
  auto scored = c->Score(ScoreMug());
  REQUIRE(scored.ok());
  CHECK(scored->version == 3);
}

TEST_CASE("min_version: a node behind is skipped for one that serves a new enough version") {
  Daemon a, b;
  {
    auto ca = MakeClient(a.endpoint(), 5000, 0), cb = MakeClient(b.endpoint(), 5000, 0);
    REQUIRE(ca->Observe(Observation(Household())).ok());
    REQUIRE(cb->Observe(Observation(Household())).ok());
  }
  REQUIRE(a.server().Publish(MakeSnapshot(a.store(), 1)).ok());
  for (uint64_t s = 1; s <= 3; ++s) REQUIRE(b.server().Publish(MakeSnapshot(b.store(), s)).ok());
  auto from_a = MakeClient(a.endpoint() + "," + b.endpoint(), 5000, 0);
  auto first = from_a->Query(TailQuery("mug", "atLocation", 3));
  REQUIRE(first.ok());
  CHECK(first->version == 1);
  CHECK(from_a->endpoint() == a.endpoint());
  // A answers while it is not behind what the client has seen (1).
  REQUIRE(from_a->Query(TailQuery("mug", "atLocation", 3)).ok());
  CHECK(from_a->endpoint() == a.endpoint());
  // A floor A cannot meet: A answers not_ready and B answers.
  protocol::QueryRequest at_b = TailQuery("mug", "atLocation", 3);
  at_b.min_version = 3;
  auto raised = from_a->Query(at_b);
  REQUIRE(raised.ok());
  CHECK(raised->version == 3);
  CHECK(from_a->endpoint() == b.endpoint());
  CHECK(from_a->highest_version() == std::optional<uint64_t>(3));
  // It stays with B, and the floor of 3 keeps it from A's version 1.
  auto next = from_a->Query(TailQuery("mug", "atLocation", 3));
  REQUIRE(next.ok());
  CHECK(next->version == 3);
  CHECK(from_a->endpoint() == b.endpoint());
}
