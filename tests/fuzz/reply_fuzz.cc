// Fuzz target: one reply frame as the C++ client (robocse::Client, which
// the robocse tool is built on) reads it from a daemon.
//
// The first byte of an input picks the call (its value mod 8: ping,
// observe, query, score, snapshots, export, restore, stats); the rest is the
// reply frame. A stand-in daemon in this process, a REP socket on
// 127.0.0.1, answers the client's request with exactly those bytes, so the
// reply goes through the client's whole path: Client::Call's checks (msgpack,
// a map, the id, ok, an error's code and message) and the call's own
// decoding of the fields. Beyond the sanitizers it checks that the client
// never reports the daemon unreachable (it always answers), not even when a
// signal interrupts its wait (checked once at start-up), and that an error
// reply becomes a non-OK status of a real code.
#include <pthread.h>
#include <signal.h>

#include <chrono>
#include <cstddef>
#include <cstdint>
#include <memory>
#include <mutex>
#include <optional>
#include <string>
#include <thread>

#include <zmq.hpp>

#include "fuzz_check.h"
#include "robocse/client.h"

namespace robocse {
namespace {

// Caught by a handler that does nothing (not SIGUSR1/2: libFuzzer's own).
const int kInterruptSignal = SIGRTMIN + 3;

// A daemon that answers every request with the reply it was last given.
class FakeDaemon {
 public:
  FakeDaemon() : socket_(context_, zmq::socket_type::rep) {
    socket_.set(zmq::sockopt::linger, 0);
    socket_.bind("tcp://127.0.0.1:*");
    endpoint_ = socket_.get(zmq::sockopt::last_endpoint);
    std::thread([this] { Serve(); }).detach();
  }
  const std::string& endpoint() const { return endpoint_; }
  void SetReply(std::string reply) {
    std::lock_guard<std::mutex> lock(mu_);
    reply_ = std::move(reply);
  }
  // Before answering the next request, interrupts `thread` with a signal
  // while it waits for the reply.
  void InterruptNext(pthread_t thread) {
    std::lock_guard<std::mutex> lock(mu_);
    interrupt_ = thread;
  }

 private:
  void Serve() {
    while (true) {
      zmq::message_t request;
      if (!socket_.recv(request, zmq::recv_flags::none)) continue;
      std::string reply;
      std::optional<pthread_t> interrupt;
      {
        std::lock_guard<std::mutex> lock(mu_);
        reply = reply_;
        std::swap(interrupt, interrupt_);
      }
      if (interrupt) {
        std::this_thread::sleep_for(std::chrono::milliseconds(50));
        pthread_kill(*interrupt, kInterruptSignal);
        std::this_thread::sleep_for(std::chrono::milliseconds(50));
      }
      (void)socket_.send(zmq::buffer(reply), zmq::send_flags::none);
    }
  }

  zmq::context_t context_{1};
  zmq::socket_t socket_;
  std::string endpoint_;
  std::mutex mu_;
  std::string reply_;                     // guarded by mu_
  std::optional<pthread_t> interrupt_;    // guarded by mu_
};

// Lives for the whole process (its thread never ends), reachable, so not a leak.
FakeDaemon* Daemon() {
  static FakeDaemon* daemon = new FakeDaemon;
  return daemon;
}

Client* TheClient() {
  static Client* client = [] {
    ClientOptions o;
    o.endpoint = Daemon()->endpoint();
    o.timeout_ms = 30000;
    o.retries = 0;
    o.source = "fuzz";
    auto c = Client::Create(o);
    FUZZ_CHECK(c.ok());
    // A signal that a handler catches while the client waits for its reply
    // (libFuzzer's own timer does this) interrupts the wait with EINTR; the
    // call must go on waiting, not report the daemon unreachable.
    struct sigaction sa = {};
    sa.sa_handler = [](int) {};
    sigemptyset(&sa.sa_mask);
    FUZZ_CHECK(sigaction(kInterruptSignal, &sa, nullptr) == 0);
    Daemon()->SetReply(protocol::EncodePingReply("", {"robocsed", 1}));
    Daemon()->InterruptNext(pthread_self());
    auto ping = (*c)->Ping();
    if (!ping.ok()) std::fprintf(stderr, "%s\n", ping.status().ToString().c_str());
    FUZZ_CHECK(ping.ok() && ping->server == "robocsed");
    return std::move(c).value().release();
  }();
  return client;
}

void CheckStatus(const Status& s) {
  if (s.ok()) return;
  if (s.code() == StatusCode::kUnavailable) std::fprintf(stderr, "%s\n", s.ToString().c_str());
  FUZZ_CHECK(s.code() != StatusCode::kUnavailable);
  FUZZ_CHECK(s.code() != StatusCode::kOk);
}

}  // namespace
}  // namespace robocse

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size) {
  using namespace robocse;
  using namespace robocse::protocol;
  if (size == 0) return 0;
  Client* client = TheClient();
  Daemon()->SetReply(std::string(reinterpret_cast<const char*>(data) + 1, size - 1));
  switch (data[0] % 8) {
    case 0: CheckStatus(client->Ping().status()); break;
    case 1: {
      ObserveRequest batch;
      batch.triples = {{"mug", "atLocation", "kitchen"}};
      CheckStatus(client->Observe(batch).status());
      break;
    }
    case 2: {
      QueryRequest q;
      q.h = "mug";
      q.r = "atLocation";
      q.missing = Slot::kTail;
      auto r = client->Query(q);
      CheckStatus(r.status());
      if (r.ok()) FUZZ_CHECK(r->missing == Slot::kTail);
      break;
    }
    case 3: {
      ScoreRequest s;
      s.triples = {{"mug", "atLocation", "kitchen"}, {"cup", "atLocation", "kitchen"}};
      CheckStatus(client->Score(s).status());
      break;
    }
    case 4: CheckStatus(client->Snapshots().status()); break;
    case 5: CheckStatus(client->Export(std::nullopt).status()); break;
    case 6: CheckStatus(client->Restore("RBCSESNP").status()); break;
    case 7: {
      auto r = client->Stats();
      CheckStatus(r.status());
      if (r.ok()) FUZZ_CHECK(r->bytes == std::string_view(reinterpret_cast<const char*>(data) + 1, size - 1));
      break;
    }
  }
  return 0;
}
