// Clients that vanish mid-request: REQ and DEALER sockets closed before
// their replies (large observe batches, queries with k = 1000, pipelined
// bursts), a client process killed with SIGKILL mid-stream, and raw TCP
// peers that send garbage or half a ZMTP frame. The daemon must not crash,
// must drain every request it took (no worker left busy), must keep
// serving other clients on all its workers, must store every batch whole or
// not at all, and must stop cleanly (under ASan: without leaks).
#include <arpa/inet.h>
#include <netinet/in.h>
#include <sys/socket.h>

#include <catch2/catch.hpp>

#include "harness/chaos_harness.h"
#include "fault/fault_util.h"

using namespace robocse;
using namespace robocse::testing;
using chaos::Connection;
using chaos::Reply;

namespace {

constexpr const char* kChildCase = "fault vanishing client child";
constexpr int kChildFd = 3;
constexpr int kTimeoutMs = 30000;
constexpr int kGone = 4;  // REQ clients gone before the reply to their large batch

// A batch of `size` triples over a few long names (about 200 bytes each),
// so the message is large but the vocabulary small.
protocol::ObserveRequest BigBatch(const std::string& source, uint64_t n, size_t size) {
  const std::string pad(200, 'x');
  protocol::ObserveRequest b;
  for (size_t k = 0; k < size; ++k) {
    b.triples.push_back({"long" + pad + std::to_string((k + n) % 50), "rel" + std::to_string(k % 8),
                         "place" + pad + std::to_string(k % 30)});
  }
  b.source = source;
  b.batch_id = "b" + std::to_string(n);
  b.time = static_cast<double>(n);
  return b;
}

// The batch every source of this test sends as its n-th.
protocol::ObserveRequest Expected(const std::string& source, uint64_t n) {
  if (source.rfind("gone", 0) == 0) return BigBatch(source, n, 5000);
  if (source.rfind("pipe", 0) == 0 || source == "child") return BigBatch(source, n, 2000);
  return chaos::BatchFor(source, n, 40);
}

// A triple of the seed data, whose names every model of the test knows.
protocol::NamedTriple SeedTriple() { return Expected("seed", 0).triples[0]; }

protocol::QueryRequest BigQuery() {
  protocol::QueryRequest q;
  q.h = SeedTriple().h;
  q.r = SeedTriple().r;
  q.missing = protocol::Slot::kTail;
  q.k = 1000;
  return q;
}

std::string Encode(protocol::RequestBody body) {
  protocol::Request r;
  r.body = std::move(body);
  return protocol::EncodeRequest(r);
}

int PortOf(const std::string& endpoint) { return std::stoi(endpoint.substr(endpoint.rfind(':') + 1)); }

// Connects a plain TCP socket to 127.0.0.1:port, writes `bytes`, closes.
void RawTcp(int port, const std::string& bytes) {
  const int fd = ::socket(AF_INET, SOCK_STREAM, 0);
  REQUIRE(fd >= 0);
  sockaddr_in addr{};
  addr.sin_family = AF_INET;
  addr.sin_port = htons(static_cast<uint16_t>(port));
  addr.sin_addr.s_addr = htonl(INADDR_LOOPBACK);
  REQUIRE(::connect(fd, reinterpret_cast<sockaddr*>(&addr), sizeof addr) == 0);
  size_t done = 0;
  while (done < bytes.size()) {
    const ssize_t w = ::write(fd, bytes.data() + done, bytes.size() - done);
    if (w <= 0) break;
    done += static_cast<size_t>(w);
  }
  ::close(fd);
}

// A ZMTP 3.0 greeting of a NULL-mechanism client.
std::string ZmtpGreeting() {
  std::string g(64, '\0');
  g[0] = '\xFF';
  g[9] = '\x7F';
  g[10] = 3;
  g[11] = 0;
  std::memcpy(&g[12], "NULL", 4);
  return g;
}

// The READY command of a DEALER (ZMTP 3.0 NULL mechanism).
std::string ZmtpReadyDealer() {
  std::string body = std::string("\x05READY") + "\x0bSocket-Type" + std::string("\x00\x00\x00\x06", 4) + "DEALER";
  return std::string("\x04") + static_cast<char>(body.size()) + body;
}

// Asks stats until in_flight is 1 (only the stats request itself): every
// request the daemon took has been handled and no worker is left busy.
uint64_t WaitDrained(Connection& c) {
  const auto deadline = chaos::Clock::now() + std::chrono::milliseconds(kTimeoutMs);
  uint64_t in_flight = 0;
  while (chaos::Clock::now() < deadline) {
    Reply r;
    const std::string e = chaos::CallChecked(c, chaos::Req(protocol::StatsRequest{}), kTimeoutMs, &r);
    REQUIRE(e.empty());
    REQUIRE(r.ok);
    in_flight = r.U("in_flight").value_or(0);
    if (in_flight == 1) return in_flight;
    std::this_thread::sleep_for(std::chrono::milliseconds(20));
  }
  return in_flight;
}

}  // namespace

// Hidden ([.]): the client process the test below kills with SIGKILL. It
// streams large observe batches and k = 1000 queries on a DEALER socket
// without reading most replies, and says on fd 3 once it is streaming.
TEST_CASE("fault vanishing client child", "[.]") {
  const char* ep = std::getenv("ROBOCSE_FAULT_CHILD_ENDPOINT");
  if (ep == nullptr) return;
  zmq::context_t ctx(1);
  zmq::socket_t s(ctx, zmq::socket_type::dealer);
  s.set(zmq::sockopt::linger, 0);
  s.connect(ep);
  for (uint64_t n = 0;; ++n) {
    const std::string obs = Encode(Expected("child", n));
    s.send(zmq::buffer(obs.data(), obs.size()), zmq::send_flags::none);
    const std::string q = Encode(BigQuery());
    s.send(zmq::buffer(q.data(), q.size()), zmq::send_flags::none);
    if (n % 4 == 0) {
      zmq::message_t m;
      while (s.recv(m, zmq::recv_flags::dontwait)) {
      }
    }
    if (n == 3) {
      const char go = 'g';
      if (::write(kChildFd, &go, 1) != 1) ::_exit(3);
    }
  }
}

TEST_CASE("robocsed keeps serving every client on all its workers when others vanish mid-request") {
  TempDir dir;
  const std::string db = dir.path() + "/db";
  const std::string log = dir.path() + "/robocsed.log";
  constexpr int kWorkers = 4;
  chaos::DaemonProcess d;
  REQUIRE(d.Start(kDaemon, chaos::DaemonArgs(db, {"--workers", std::to_string(kWorkers)}), log).ok());
  Result<std::string> listening = d.WaitListening(kTimeoutMs / 1000.0);
  INFO(listening.status().ToString());
  REQUIRE(listening.ok());
  const std::string ep = *listening;
  zmq::context_t ctx(1);
  Connection admin(&ctx, ep, Connection::Kind::kReq, 1u << 30);
  uint64_t healthy_batches = 0;
  {
    // Seed data and a first model, so queries do real work.
    for (uint64_t n = 0; n < 5; ++n) {
      Reply r;
      REQUIRE(chaos::CallChecked(admin, chaos::Req(Expected("seed", n)), kTimeoutMs, &r).empty());
      REQUIRE(r.ok);
    }
    const auto deadline = chaos::Clock::now() + std::chrono::milliseconds(kTimeoutMs);
    const protocol::QueryRequest q = BigQuery();
    while (true) {
      Reply r;
      REQUIRE(chaos::CallChecked(admin, chaos::Req(q), kTimeoutMs, &r).empty());
      if (r.ok) break;
      REQUIRE(chaos::Clock::now() < deadline);
      std::this_thread::sleep_for(std::chrono::milliseconds(20));
    }
  }

  // REQ clients that send a 5000-triple batch (about 2 MB) and are gone
  // before the reply: the socket and its context close at once, with a
  // linger long enough for the request to leave.
  for (int i = 0; i < kGone; ++i) {
    zmq::context_t c(1);
    zmq::socket_t s(c, zmq::socket_type::req);
    s.set(zmq::sockopt::linger, 5000);
    s.connect(ep);
    const std::string obs = Encode(Expected("gone" + std::to_string(i), 0));
    s.send(zmq::buffer(obs.data(), obs.size()), zmq::send_flags::none);
    s.close();
    c.close();
  }
  // DEALER clients that pipeline queries with k = 1000, large scores and
  // observe batches, read a few replies or none, and close with linger 0
  // (some requests never leave).
  for (int i = 0; i < 6; ++i) {
    zmq::context_t c(1);
    zmq::socket_t s(c, zmq::socket_type::dealer);
    s.set(zmq::sockopt::linger, i % 2 ? 0 : 2000);
    s.connect(ep);
    for (uint64_t n = 0; n < 2; ++n) {
      const std::string obs = Encode(Expected("pipe" + std::to_string(i), n));
      s.send(zmq::buffer(obs.data(), obs.size()), zmq::send_flags::none);
    }
    for (int k = 0; k < 20; ++k) {
      const std::string q = Encode(BigQuery());
      s.send(zmq::buffer(q.data(), q.size()), zmq::send_flags::none);
    }
    protocol::ScoreRequest score;
    for (int k = 0; k < 5000; ++k) score.triples.push_back(SeedTriple());
    const std::string sc = Encode(score);
    s.send(zmq::buffer(sc.data(), sc.size()), zmq::send_flags::none);
    if (i % 4 == 3) {
      zmq::message_t m;
      zmq::pollitem_t item{s.handle(), 0, ZMQ_POLLIN, 0};
      zmq::poll(&item, 1, std::chrono::milliseconds(kTimeoutMs));
      REQUIRE(s.recv(m, zmq::recv_flags::dontwait).has_value());
    }
  }
  // Churn: 50 REQ clients each ask one k = 1000 query and leave.
  for (int i = 0; i < 50; ++i) {
    zmq::context_t c(1);
    zmq::socket_t s(c, zmq::socket_type::req);
    s.set(zmq::sockopt::linger, 1000);
    s.connect(ep);
    const std::string q = Encode(BigQuery());
    s.send(zmq::buffer(q.data(), q.size()), zmq::send_flags::none);
  }
  // Raw TCP peers: garbage, a greeting cut short, half a command, and a
  // DEALER handshake followed by half of a 1 MB frame.
  {
    const int port = PortOf(ep);
    std::mt19937_64 rng(FaultSeed("vanishing clients", 20261213));
    std::string garbage(4096, '\0');
    for (char& ch : garbage) ch = static_cast<char>(rng());
    RawTcp(port, garbage);
    RawTcp(port, "");
    RawTcp(port, ZmtpGreeting().substr(0, 20));
    RawTcp(port, ZmtpGreeting() + "\x04\x20READY");
    std::string frame = "\x02";
    for (int b = 7; b >= 0; --b) frame += static_cast<char>(((uint64_t{1} << 20) >> (8 * b)) & 0xFF);
    RawTcp(port, ZmtpGreeting() + ZmtpReadyDealer() + frame + garbage.substr(0, 1000));
  }
  // A client process killed with SIGKILL while it streams.
  {
    int fds[2];
    REQUIRE(::pipe(fds) == 0);
    ::fcntl(fds[0], F_SETFD, FD_CLOEXEC);
    std::vector<std::string> env_strings = {"ROBOCSE_FAULT_CHILD_ENDPOINT=" + ep};
    for (char** e = environ; *e != nullptr; ++e) env_strings.emplace_back(*e);
    std::vector<char*> envp;
    for (auto& s : env_strings) envp.push_back(s.data());
    envp.push_back(nullptr);
    std::vector<std::string> args = {"/proc/self/exe", kChildCase, "--out", "/dev/null"};
    std::vector<char*> argv;
    for (auto& s : args) argv.push_back(s.data());
    argv.push_back(nullptr);
    const pid_t pid = ::fork();
    REQUIRE(pid >= 0);
    if (pid == 0) {
      ::dup2(fds[1], kChildFd);
      ::execve(argv[0], argv.data(), envp.data());
      ::_exit(127);
    }
    ::close(fds[1]);
    pollfd p{fds[0], POLLIN, 0};
    REQUIRE(::poll(&p, 1, kTimeoutMs) == 1);
    char go = 0;
    CHECK(::read(fds[0], &go, 1) == 1);
    ::close(fds[0]);
    std::this_thread::sleep_for(std::chrono::milliseconds(100));
    ::kill(pid, SIGKILL);
    int status = 0;
    REQUIRE(::waitpid(pid, &status, 0) == pid);
    CHECK(WIFSIGNALED(status));
    CHECK(WTERMSIG(status) == SIGKILL);
  }

  // The daemon is alive and drains everything it took.
  REQUIRE(d.Running());
  CHECK(WaitDrained(admin) == 1);

  // Healthy clients, twice as many as workers, all at once: every request
  // is answered, and every worker is idle again afterwards.
  {
    chaos::FirstError errors;
    std::atomic<uint64_t> acked{0};
    std::vector<std::thread> threads;
    for (int i = 0; i < 2 * kWorkers; ++i) {
      threads.emplace_back([&, i] {
        try {
          Connection c(&ctx, ep, i % 2 ? Connection::Kind::kDealer : Connection::Kind::kReq);
          for (uint64_t n = 0; n < 10 && !errors.failed(); ++n) {
            Reply r;
            if (auto e = chaos::CallChecked(c, chaos::Req(Expected("ok" + std::to_string(i), n)), kTimeoutMs, &r);
                !e.empty() || !r.ok) {
              return errors.Set("observe: " + e + r.code);
            }
            acked.fetch_add(1);
            if (auto e = chaos::CallChecked(c, chaos::Req(BigQuery()), kTimeoutMs, &r); !e.empty()) {
              return errors.Set(e);
            }
            if (!r.ok) return errors.Set("query: " + r.code + ": " + r.message);
            if (auto e = chaos::CallChecked(c, chaos::Req(protocol::PingRequest{}), kTimeoutMs, &r);
                !e.empty() || !r.ok) {
              return errors.Set("ping: " + e + r.code);
            }
          }
        } catch (const std::exception& e) {
          errors.Set(e.what());
        }
      });
    }
    for (auto& t : threads) t.join();
    INFO(errors.get());
    REQUIRE_FALSE(errors.failed());
    healthy_batches = acked.load();
    CHECK(healthy_batches == 10 * 2 * kWorkers);
  }
  CHECK(WaitDrained(admin) == 1);
  Reply stats;
  REQUIRE(chaos::CallChecked(admin, chaos::Req(protocol::StatsRequest{}), kTimeoutMs, &stats).empty());
  REQUIRE(stats.ok);
  CHECK(stats.U("workers") == static_cast<uint64_t>(kWorkers));
  const uint64_t observations = stats.U("observations").value_or(0);

  REQUIRE(d.Running());
  CHECK(d.Signal(SIGTERM, kTimeoutMs / 1000.0) == 0);
  INFO(chaos::Tail(log));

  // Every batch in the log is whole; every acknowledged one is there.
  auto store = Store::Open(db, StoreOptions{});
  REQUIRE(store.ok());
  REQUIRE((*store)->Verify().ok());
  CHECK((*store)->last_seq() == observations);
  std::map<std::pair<std::string, uint64_t>, chaos::LoggedBatch> in_log;
  const std::string scan = chaos::ScanBatches(**store, Expected, &in_log);
  INFO(scan);
  REQUIRE(scan.empty());
  for (int i = 0; i < 2 * kWorkers; ++i) {
    for (uint64_t n = 0; n < 10; ++n) CHECK(in_log.count({"ok" + std::to_string(i), n}) == 1);
  }
  uint64_t vanished = 0;
  for (const auto& [key, b] : in_log) {
    if (key.first.rfind("gone", 0) == 0 || key.first.rfind("pipe", 0) == 0 || key.first == "child") ++vanished;
  }
  UNSCOPED_INFO(vanished << " batches of vanished clients were stored whole");
  // The REQ clients lingered until their batches had left: the daemon stored them.
  for (int i = 0; i < kGone; ++i) CHECK(in_log.count({"gone" + std::to_string(i), 0}) == 1);
}
