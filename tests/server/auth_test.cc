// CurveZMQ on the front end: the ZAP handler admits only allowlisted client
// keys, only admin keys may restore, plaintext clients cannot reach a CURVE
// server, and robocsed refuses to start with CURVE but no allowlist.
#include <fcntl.h>
#include <poll.h>
#include <signal.h>
#include <sys/stat.h>
#include <sys/wait.h>
#include <unistd.h>

#include <fstream>
#include <thread>

#include "server/test_util.h"

using namespace robocse;
using namespace robocse::testing;

namespace {

CurveKeyPair NewKeys() {
  char pub[41], sec[41];
  REQUIRE(zmq_curve_keypair(pub, sec) == 0);
  return {pub, sec};
}

// A REQ client speaking CurveZMQ with its own key pair.
class CurveClient {
 public:
  CurveClient(const std::string& endpoint, const std::string& server_key, const CurveKeyPair& keys)
      : sock_(ctx_, zmq::socket_type::req) {
    sock_.set(zmq::sockopt::linger, 0);
    sock_.set(zmq::sockopt::curve_serverkey, server_key);
    sock_.set(zmq::sockopt::curve_publickey, keys.public_key);
    sock_.set(zmq::sockopt::curve_secretkey, keys.secret_key);
    sock_.connect(endpoint);
  }

  // The reply, or nullopt when none came within `timeout_ms`.
  std::optional<Reply> TryCall(const protocol::Request& req, int timeout_ms) {
    const std::string bytes = protocol::EncodeRequest(req);
    sock_.send(zmq::buffer(bytes.data(), bytes.size()), zmq::send_flags::none);
    zmq::pollitem_t item{sock_.handle(), 0, ZMQ_POLLIN, 0};
    zmq::poll(&item, 1, std::chrono::milliseconds(timeout_ms));
    if (!(item.revents & ZMQ_POLLIN)) return std::nullopt;
    zmq::message_t msg;
    REQUIRE(sock_.recv(msg, zmq::recv_flags::none));
    return Reply(msg.to_string());
  }
  Reply Call(const protocol::Request& req, int timeout_ms = 10000) {
    auto r = TryCall(req, timeout_ms);
    REQUIRE(r.has_value());
    return std::move(*r);
  }

 private:
  zmq::context_t ctx_;
  zmq::socket_t sock_;
};

// The keys of a CURVE test server: its own pair, one reader, one admin.
struct Keys {
  CurveKeyPair server = NewKeys();
  CurveKeyPair reader = NewKeys();
  CurveKeyPair admin = NewKeys();

  ServerOptions Options() const {
    ServerOptions o;
    CurveServerOptions c;
    c.keys = server;
    c.allowed_keys = {reader.public_key};
    c.admin_keys = {admin.public_key};
    o.curve = c;
    return o;
  }
};

std::string ExportLatest(CurveClient& c) {
  Reply e = c.Call(Req(protocol::ExportRequest{}));
  REQUIRE(e.ok());
  const auto* data = e.Get("data");
  REQUIRE(data);
  REQUIRE(data->type == msgpack::type::BIN);
  return std::string(data->via.bin.ptr, data->via.bin.size);
}

void WriteFile(const std::string& path, const std::string& text, mode_t mode) {
  {
    std::ofstream out(path);
    out << text;
  }
  REQUIRE(chmod(path.c_str(), mode) == 0);
}

}  // namespace

TEST_CASE("CURVE: an unknown key gets no reply and the server keeps serving admitted keys") {
  Keys k;
  Daemon d(k.Options());
  CurveClient stranger(d.endpoint(), k.server.public_key, NewKeys());
  CHECK_FALSE(stranger.TryCall(Req(protocol::PingRequest{}), 1000).has_value());
  CHECK(d.server().counters().requests == 0);  // it never reached a worker

  CurveClient reader(d.endpoint(), k.server.public_key, k.reader);
  Reply p = reader.Call(Req(protocol::PingRequest{}));
  CHECK(p.ok());
  CHECK(p.Str("server") == kServerName);
  CHECK(d.server().counters().requests == 1);
}

TEST_CASE("CURVE: a plaintext client, or one with the wrong server key, cannot reach the server") {
  Keys k;
  Daemon d(k.Options());
  RawClient plain(d.endpoint());
  plain.Send(protocol::EncodeRequest(Req(protocol::PingRequest{})));
  CHECK_FALSE(plain.Recv(1000).has_value());

  CurveClient wrong_server(d.endpoint(), NewKeys().public_key, k.reader);
  CHECK_FALSE(wrong_server.TryCall(Req(protocol::PingRequest{}), 1000).has_value());
  CHECK(d.server().counters().requests == 0);

  CurveClient reader(d.endpoint(), k.server.public_key, k.reader);
  CHECK(reader.Call(Req(protocol::PingRequest{})).ok());
}

TEST_CASE("CURVE: a reader key may observe, query and export but gets unauthorized on restore") {
  Keys k;
  Daemon d(k.Options());
  CurveClient reader(d.endpoint(), k.server.public_key, k.reader);
  Reply o = reader.Call(Req(Observation(Household(), "robot-1", "b1")));
  REQUIRE(o.ok());
  CHECK(o.U("accepted") == Household().size());
  REQUIRE(d.server().Publish(MakeSnapshot(d.store(), 1)).ok());

  Reply q = reader.Call(Req(TailQuery("mug", "atLocation", 3)));
  REQUIRE(q.ok());
  CHECK(q.U("version") == 1);
  CHECK(reader.Call(Req(protocol::SnapshotsRequest{})).ok());
  CHECK(reader.Call(Req(protocol::StatsRequest{})).ok());
  const std::string file = ExportLatest(reader);

  Reply r = reader.Call(Req(protocol::RestoreRequest{file}));
  CHECK_FALSE(r.ok());
  CHECK(r.code() == "unauthorized");
  CHECK_THAT(r.message(), Catch::Contains(k.reader.public_key));
  CHECK(d.server().service()->Latest()->meta().version == 1);
  auto stored = d.store().SnapshotVersions();
  CHECK(stored == std::vector<uint64_t>{1});
}

TEST_CASE("CURVE: an admin key may restore, and is admitted without being in allowed_keys") {
  Keys k;
  Daemon d(k.Options());
  CurveClient reader(d.endpoint(), k.server.public_key, k.reader);
  REQUIRE(reader.Call(Req(Observation(Household(), "robot-1", "b1"))).ok());
  REQUIRE(d.server().Publish(MakeSnapshot(d.store(), 1)).ok());

  CurveClient admin(d.endpoint(), k.server.public_key, k.admin);
  const std::string file = ExportLatest(admin);
  Reply r = admin.Call(Req(protocol::RestoreRequest{file}));
  REQUIRE(r.ok());
  CHECK(r.U("version") == 2);
  CHECK(d.server().service()->Latest()->meta().version == 2);
  // Observe stays open to every admitted key, admins included.
  CHECK(admin.Call(Req(Observation({{"cup", "atLocation", "kitchen"}}, "console", "a1"))).ok());
}

TEST_CASE("without CURVE every client may restore, as before") {
  Daemon d;
  RawClient c(d.endpoint());
  REQUIRE(c.Call(Req(Observation(Household(), "robot-1", "b1"))).ok());
  REQUIRE(d.server().Publish(MakeSnapshot(d.store(), 1)).ok());
  Reply e = c.Call(Req(protocol::ExportRequest{}));
  REQUIRE(e.ok());
  const auto* data = e.Get("data");
  Reply r = c.Call(Req(protocol::RestoreRequest{std::string(data->via.bin.ptr, data->via.bin.size)}));
  CHECK(r.ok());
}

TEST_CASE("HandleRequest answers an admin op from a non-admin caller unauthorized") {
  CHECK(IsAdminOp(protocol::Op::kRestore));
  CHECK_FALSE(IsAdminOp(protocol::Op::kObserve));
  CHECK_FALSE(IsAdminOp(protocol::Op::kQuery));
  TempDir dir;
  auto store = Store::Open(dir.path(), StoreOptions{});
  REQUIRE(store.ok());
  auto service = Service::Open(store->get(), ServiceOptions{});
  REQUIRE(service.ok());
  const std::string req = protocol::EncodeRequest(Req(protocol::RestoreRequest{"not a snapshot"}));
  Caller reader{"some-key", false};
  std::optional<protocol::Op> op;
  bool failed = false;
  Reply r(HandleRequest(**service, req.data(), req.size(), protocol::DecodeLimits{}, &op, &failed, reader));
  CHECK(failed);
  CHECK(op == protocol::Op::kRestore);
  CHECK(r.code() == "unauthorized");
  // An admin gets past the check to the handler, which refuses the bytes.
  Reply a(HandleRequest(**service, req.data(), req.size(), protocol::DecodeLimits{}, &op, &failed, Caller{}));
  CHECK(a.code() != "unauthorized");
}

TEST_CASE("Server refuses CURVE options that would admit nobody or hold bad keys") {
  Keys k;
  TempDir dir;
  auto store = Store::Open(dir.path(), StoreOptions{});
  REQUIRE(store.ok());
  ServerOptions o = k.Options();
  o.bind = "tcp://127.0.0.1:*";
  o.curve->allowed_keys.clear();
  o.curve->admin_keys.clear();
  auto s = Server::Start(o, store->get());
  REQUIRE_FALSE(s.ok());
  CHECK(s.status().code() == StatusCode::kInvalidArgument);

  o = k.Options();
  o.bind = "tcp://127.0.0.1:*";
  o.curve->keys.public_key = k.reader.public_key;  // not the secret key's
  CHECK(Server::Start(o, store->get()).status().code() == StatusCode::kInvalidArgument);

  o = k.Options();
  o.bind = "tcp://127.0.0.1:*";
  o.curve->allowed_keys.push_back("too short");
  CHECK(Server::Start(o, store->get()).status().code() == StatusCode::kInvalidArgument);
}

TEST_CASE("key files: a keygen pair is read back, a world-readable one is refused, lists skip comments") {
  TempDir dir;
  CurveKeyPair keys = NewKeys();
  const std::string pair = dir.path() + "/server.key";
  WriteFile(pair, "# a key pair\npublic: " + keys.public_key + "\nsecret: " + keys.secret_key + "\n", 0600);
  auto read = ReadCurveKeyPairFile(pair);
  REQUIRE(read.ok());
  CHECK(read->public_key == keys.public_key);
  CHECK(read->secret_key == keys.secret_key);

  REQUIRE(chmod(pair.c_str(), 0644) == 0);
  auto open = ReadCurveKeyPairFile(pair);
  REQUIRE_FALSE(open.ok());
  CHECK_THAT(open.status().message(), Catch::Contains("chmod 600"));

  const std::string mismatched = dir.path() + "/bad.key";
  WriteFile(mismatched, "public: " + NewKeys().public_key + "\nsecret: " + keys.secret_key + "\n", 0600);
  CHECK(ReadCurveKeyPairFile(mismatched).status().code() == StatusCode::kInvalidArgument);
  CHECK(ReadCurveKeyPairFile(dir.path() + "/missing.key").status().code() == StatusCode::kIOError);

  // Z85 keys may hold '#': a comment starts a line or follows a blank.
  std::string hashed;
  for (int i = 0; i < 1000 && hashed.find('#') == std::string::npos; ++i) hashed = NewKeys().public_key;
  REQUIRE(hashed.find('#') != std::string::npos);
  const std::string list = dir.path() + "/allow.txt";
  WriteFile(list, "# robots\n\n" + keys.public_key + "  # robot 1\n  " + hashed + "\n", 0644);
  auto l = ReadCurveKeyList(list);
  REQUIRE(l.ok());
  CHECK(*l == std::vector<std::string>{keys.public_key, hashed});
  WriteFile(list, keys.public_key + "\nnot-a-key\n", 0644);
  auto bad = ReadCurveKeyList(list);
  REQUIRE_FALSE(bad.ok());
  CHECK_THAT(bad.status().message(), Catch::Contains("line 2"));
}

namespace {

const std::string kDaemon = std::string(ROBOCSE_BIN_DIR) + "/robocsed";

// Runs robocsed with `args`; its stdout is readable from *out_fd, its
// stderr goes to `log`. Returns the pid.
pid_t Spawn(const std::vector<std::string>& args, const std::string& log, int* out_fd) {
  REQUIRE(access(kDaemon.c_str(), X_OK) == 0);
  int out[2];
  REQUIRE(pipe(out) == 0);
  pid_t pid = fork();
  REQUIRE(pid >= 0);
  if (pid == 0) {
    dup2(out[1], STDOUT_FILENO);
    int fd = open(log.c_str(), O_WRONLY | O_CREAT | O_TRUNC, 0644);
    if (fd >= 0) dup2(fd, STDERR_FILENO);
    close(out[0]);
    std::vector<char*> argv{const_cast<char*>(kDaemon.c_str())};
    for (const auto& a : args) argv.push_back(const_cast<char*>(a.c_str()));
    argv.push_back(nullptr);
    execv(kDaemon.c_str(), argv.data());
    _exit(127);
  }
  close(out[1]);
  *out_fd = out[0];
  return pid;
}

// The exit status of `pid`, or -1 (after killing it) when it runs past the timeout.
int WaitExit(pid_t pid, int timeout_ms) {
  const auto deadline = std::chrono::steady_clock::now() + std::chrono::milliseconds(timeout_ms);
  while (std::chrono::steady_clock::now() < deadline) {
    int status = 0;
    if (waitpid(pid, &status, WNOHANG) == pid) return WIFEXITED(status) ? WEXITSTATUS(status) : -1;
    std::this_thread::sleep_for(std::chrono::milliseconds(20));
  }
  kill(pid, SIGKILL);
  waitpid(pid, nullptr, 0);
  return -1;
}

std::string ReadAll(const std::string& path) {
  std::ifstream in(path);
  return std::string(std::istreambuf_iterator<char>(in), {});
}

// The endpoint of the "robocsed listening on ENDPOINT" line, or "".
std::string WaitForEndpoint(int fd, int timeout_ms) {
  std::string line;
  const auto deadline = std::chrono::steady_clock::now() + std::chrono::milliseconds(timeout_ms);
  while (std::chrono::steady_clock::now() < deadline) {
    pollfd p{fd, POLLIN, 0};
    if (poll(&p, 1, 100) <= 0) continue;
    char c;
    if (read(fd, &c, 1) != 1) return "";
    if (c != '\n') {
      line += c;
      continue;
    }
    const std::string prefix = "robocsed listening on ";
    if (line.rfind(prefix, 0) == 0) return line.substr(prefix.size());
    line.clear();
  }
  return "";
}

}  // namespace

TEST_CASE("robocsed refuses to start with CURVE and no allowlist, or with a world-readable key file") {
  TempDir dir;
  CurveKeyPair keys = NewKeys();
  const std::string key_file = dir.path() + "/server.key";
  WriteFile(key_file, "public: " + keys.public_key + "\nsecret: " + keys.secret_key + "\n", 0600);
  const std::string log = dir.path() + "/log";
  const std::vector<std::string> base = {"--db", dir.path() + "/db", "--bind", "tcp://127.0.0.1:*", "--train",
                                         "false", "--curve-secret-key-file", key_file};
  int out = -1;
  pid_t pid = Spawn(base, log, &out);
  CHECK(WaitExit(pid, 10000) == 2);
  CHECK_THAT(ReadAll(log), Catch::Contains("no allowlist"));
  close(out);

  // An allowlist with no key in it admits nobody either.
  const std::string empty = dir.path() + "/empty.txt";
  WriteFile(empty, "# nobody yet\n", 0644);
  auto args = base;
  args.insert(args.end(), {"--allow-keys", empty});
  pid = Spawn(args, log, &out);
  CHECK(WaitExit(pid, 10000) == 2);
  CHECK_THAT(ReadAll(log), Catch::Contains("admit nobody"));
  close(out);

  const std::string allow = dir.path() + "/allow.txt";
  WriteFile(allow, NewKeys().public_key + "\n", 0644);
  REQUIRE(chmod(key_file.c_str(), 0604) == 0);
  args = base;
  args.insert(args.end(), {"--allow-keys", allow});
  pid = Spawn(args, log, &out);
  CHECK(WaitExit(pid, 10000) == 2);
  CHECK_THAT(ReadAll(log), Catch::Contains("chmod 600"));
  close(out);
}

TEST_CASE("robocsed with CURVE answers an allowlisted key and refuses restore to a non-admin key") {
  TempDir dir;
  CurveKeyPair server = NewKeys(), robot = NewKeys();
  const std::string key_file = dir.path() + "/server.key";
  WriteFile(key_file, "public: " + server.public_key + "\nsecret: " + server.secret_key + "\n", 0600);
  const std::string allow = dir.path() + "/allow.txt";
  WriteFile(allow, "# robots\n" + robot.public_key + "  # robot 1\n", 0644);
  int out = -1;
  pid_t pid = Spawn({"--db", dir.path() + "/db", "--bind", "tcp://127.0.0.1:*", "--train", "false",
                     "--curve-secret-key-file", key_file, "--allow-keys", allow},
                    dir.path() + "/log", &out);
  const std::string endpoint = WaitForEndpoint(out, 20000);
  REQUIRE_FALSE(endpoint.empty());
  {
    CurveClient c(endpoint, server.public_key, robot);
    CHECK(c.Call(Req(protocol::PingRequest{})).ok());
    Reply r = c.Call(Req(protocol::RestoreRequest{"x"}));
    CHECK(r.code() == "unauthorized");
    CurveClient stranger(endpoint, server.public_key, NewKeys());
    CHECK_FALSE(stranger.TryCall(Req(protocol::PingRequest{}), 1000).has_value());
  }
  kill(pid, SIGTERM);
  CHECK(WaitExit(pid, 20000) == 0);
  close(out);
  CHECK_THAT(ReadAll(dir.path() + "/log"), Catch::Contains("denied a CURVE client"));
}
