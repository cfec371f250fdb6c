// A measurement, not a test (hidden: run with `robocse_server_tests
// "[.bench]"`): requests per second by worker count, for queries (CPU) and
// for single-triple observes (each waits for a WAL fsync, shared by
// concurrent observes). schemas/config.md quotes its figures.
#include <atomic>
#include <cstdio>
#include <thread>

#include "server/test_util.h"

using namespace robocse;
using namespace robocse::testing;

namespace {

double Rate(const std::string& endpoint, int clients, double seconds,
            const std::function<std::string(int client, int i)>& request) {
  std::atomic<bool> done{false};
  std::atomic<uint64_t> replies{0};
  std::vector<std::thread> threads;
  for (int t = 0; t < clients; ++t) {
    threads.emplace_back([&, t] {
      RawClient c(endpoint, RawClient::Kind::kDealer);
      for (int i = 0; !done.load(); ++i) {
        c.Send(request(t, i));
        auto r = c.RecvFrames(10000);
        if (!r) return;
        replies.fetch_add(1);
      }
    });
  }
  std::this_thread::sleep_for(std::chrono::duration<double>(seconds));
  done.store(true);
  for (auto& t : threads) t.join();
  return static_cast<double>(replies.load()) / seconds;
}

}  // namespace

TEST_CASE("throughput by worker count", "[.bench]") {
  for (uint32_t workers : {1u, 2u, 4u, 8u}) {
    ServerOptions o;
    o.workers = workers;
    Daemon d(o);
    {
      // 2000 entities, 20 relations, dimension 200: the paper's size class.
      protocol::ObserveRequest obs;
      for (int i = 0; i < 2000; ++i) {
        obs.triples.push_back({"e" + std::to_string(i), "r" + std::to_string(i % 20), "e" + std::to_string((i * 7) % 2000)});
      }
      RawClient c(d.endpoint());
      REQUIRE(c.Call(Req(obs)).ok());
      ModelOptions mo;
      mo.dim = 200;
      auto m = Model::Create(mo, d.store().num_entities(), d.store().num_relations(), 1);
      REQUIRE(m.ok());
      SnapshotMeta meta;
      meta.trained_through_seq = d.store().last_seq();
      REQUIRE(d.server()
                  .Publish(std::make_shared<const Snapshot>(meta, d.store().Entities(), d.store().Relations(),
                                                            std::move(*m)))
                  .ok());
    }
    const double queries = Rate(d.endpoint(), 4, 1.5, [](int t, int i) {
      return protocol::EncodeRequest(
          Req(TailQuery("e" + std::to_string((t * 131 + i) % 2000), "r" + std::to_string(i % 20), 10)));
    });
    const double observes = Rate(d.endpoint(), 8, 1.5, [](int t, int i) {
      return protocol::EncodeRequest(
          Req(Observation({{"e" + std::to_string(i % 2000), "r" + std::to_string(t), "e" + std::to_string(t)}})));
    });
    std::printf("workers %u: %.0f queries/s (4 clients), %.0f observes/s (8 clients, 1 triple each)\n", workers,
                queries, observes);
  }
}
