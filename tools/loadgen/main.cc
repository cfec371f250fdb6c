// robocse_load: a closed-loop load generator for robocsed (protocol v1), and
// with --echo the bare ZeroMQ echo floor of this machine, driven by the same
// client code (tools/loadgen/loadgen.h).
//
//   robocse_load [--connect tcp://127.0.0.1:5555] [--clients 16] [--socket req|dealer]
//                [--in-flight 4] [--mix query=8,score=1,stats=1,observe=0]
//                [--names triples.tsv] [--requests N] [--seconds S] [--warmup S]
//                [--k 10] [--json]
//   robocse_load --echo [--echo-bind tcp://127.0.0.1:*] [--clients 16] ...
//
// Request bodies are built from the names the daemon serves (read from one
// export of its latest snapshot before the load starts) or, with --names,
// from the triples of a TSV file. Exit codes: 0 every request succeeded,
// 1 some failed (the report says which codes, and how often) or the load
// could not run, 2 bad arguments, 3 the daemon did not answer (the names
// could not be read, or every request timed out).
#include <CLI/CLI.hpp>
#include <cstdio>
#include <string>

#include "loadgen/loadgen.h"

namespace {

using namespace robocse;

constexpr int kExitOk = 0;
constexpr int kExitFailure = 1;
constexpr int kExitUsage = 2;
constexpr int kExitUnavailable = 3;

int Fail(const Status& s) {
  std::fprintf(stderr, "robocse_load: %s\n", s.ToString().c_str());
  return s.code() == StatusCode::kUnavailable ? kExitUnavailable : kExitFailure;
}

}  // namespace

int main(int argc, char** argv) {
  CLI::App app{"robocse_load: closed-loop load on robocsed (or, with --echo, on a bare ZeroMQ echo server) with "
               "throughput and latency percentiles"};
  loadgen::LoadOptions load;
  loadgen::RequestOptions req;
  std::string socket = "req", mix_text = "query=8,score=1,stats=1,observe=0", names_file, slot = "t";
  std::string echo_bind = "tcp://127.0.0.1:*";
  bool json = false, echo = false;
  app.add_option("--connect", load.endpoint, "The daemon's endpoint")->capture_default_str();
  app.add_option("--clients", load.clients, "Concurrent clients (one socket each)")
      ->capture_default_str()
      ->check(CLI::Range(1, 10000));
  app.add_option("--socket", socket, "req (one request at a time) or dealer (pipelined)")
      ->capture_default_str()
      ->check(CLI::IsMember({"req", "dealer"}));
  app.add_option("--in-flight", load.in_flight, "Requests outstanding per DEALER client")
      ->capture_default_str()
      ->check(CLI::Range(1, 100000));
  app.add_option("--mix", mix_text, "Ops by weight (ping, observe, query, score, snapshots, stats)")
      ->capture_default_str();
  app.add_option("--names", names_file, "Build requests from this triples TSV (h r t [env]) instead of the "
                                        "daemon's names");
  auto* requests = app.add_option("--requests", load.requests, "Requests to measure, over all clients");
  auto* seconds = app.add_option("--seconds", load.seconds,
                                 "Seconds to measure (default 10, or no time bound with --requests); whichever "
                                 "bound comes first ends the run")
                      ->check(CLI::NonNegativeNumber);
  app.add_option("--warmup", load.warmup_seconds, "Seconds of load before measuring")
      ->capture_default_str()
      ->check(CLI::NonNegativeNumber);
  app.add_option("--k", req.k, "k of every query")->capture_default_str()->check(CLI::Range(1, 1000000));
  app.add_option("--slot", slot, "The slot queries leave out: h, r or t")
      ->capture_default_str()
      ->check(CLI::IsMember({"h", "r", "t"}));
  app.add_option("--score-batch", req.score_batch, "Triples per score request")
      ->capture_default_str()
      ->check(CLI::Range(1, 1000000));
  app.add_option("--observe-batch", req.observe_batch, "Triples per observe batch")
      ->capture_default_str()
      ->check(CLI::Range(1, 1000000));
  app.add_option("--threads", load.threads, "Client driver threads (clients are shared among them)")
      ->capture_default_str()
      ->check(CLI::Range(1, 1024));
  app.add_option("--timeout-ms", load.timeout_ms, "A request without a reply after this long counts as a timeout")
      ->capture_default_str()
      ->check(CLI::Range(1, 3600000));
  app.add_option("--seed", req.seed, "Seeds the choice of names")->capture_default_str();
  app.add_flag("--echo", echo,
               "Start a bare ZeroMQ ROUTER echo server in this process (replies the size of a typical query reply) "
               "and load it instead of a daemon: the floor of this machine");
  app.add_option("--echo-bind", echo_bind, "Where the echo server binds (--echo)")->capture_default_str();
  app.add_flag("--json", json, "Print one JSON object");
  try {
    app.parse(argc, argv);
  } catch (const CLI::ParseError& e) {
    return app.exit(e) == 0 ? kExitOk : kExitUsage;
  }

  load.socket = socket == "req" ? loadgen::SocketKind::kReq : loadgen::SocketKind::kDealer;
  if (load.socket == loadgen::SocketKind::kReq && load.in_flight != 1) {
    std::fprintf(stderr, "robocse_load: --in-flight needs --socket dealer (a REQ socket has one request in flight)\n");
    return kExitUsage;
  }
  if (seconds->count() == 0) load.seconds = requests->count() > 0 ? 0 : 10;
  if (load.requests == 0 && !(load.seconds > 0)) {
    std::fprintf(stderr, "robocse_load: give --requests N or --seconds S (> 0)\n");
    return kExitUsage;
  }
  req.missing = slot == "h" ? protocol::Slot::kHead : slot == "r" ? protocol::Slot::kRelation : protocol::Slot::kTail;
  // The echo server answers every op alike, with a query reply; by default
  // it is loaded with queries only.
  if (echo && app.get_option("--mix")->count() == 0) mix_text = "query=1";
  Result<std::vector<loadgen::OpWeight>> mix = loadgen::ParseMix(mix_text);
  if (!mix.ok()) {
    std::fprintf(stderr, "robocse_load: %s\n", mix.status().message().c_str());
    return kExitUsage;
  }

  bool needs_names = false;
  for (const auto& o : *mix) {
    needs_names = needs_names || (o.weight > 0 && (o.op == protocol::Op::kQuery || o.op == protocol::Op::kScore ||
                                                   o.op == protocol::Op::kObserve));
  }
  loadgen::Names names;
  if (!names_file.empty()) {
    Result<loadgen::Names> r = loadgen::ReadNamesFile(names_file);
    if (!r.ok()) return Fail(r.status());
    names = std::move(r).value();
  } else if (echo) {
    names = loadgen::SyntheticNames(15000, 100);
  } else if (needs_names) {
    ClientOptions co;
    co.endpoint = load.endpoint;
    co.timeout_ms = load.timeout_ms;
    co.retries = 0;
    Result<loadgen::Names> r = loadgen::FetchNames(co);
    if (!r.ok()) return Fail(r.status().WithContext("reading the daemon's names (export)"));
    names = std::move(r).value();
  }

  std::unique_ptr<loadgen::EchoServer> server;
  if (echo) {
    loadgen::EchoOptions eo;
    eo.bind = echo_bind;
    eo.reply = loadgen::TypicalQueryReply(names, req.k);
    Result<std::unique_ptr<loadgen::EchoServer>> s = loadgen::EchoServer::Start(eo);
    if (!s.ok()) return Fail(s.status());
    server = std::move(s).value();
    load.endpoint = server->endpoint();
    if (!json) {
      std::printf("echo server on %s, replying %zu bytes (a query reply of k=%u)\n", load.endpoint.c_str(),
                  eo.reply.size(), req.k);
    }
  }

  Result<loadgen::RequestPool> pool = loadgen::BuildRequestPool(names, *mix, req);
  if (!pool.ok()) return Fail(pool.status());
  Result<loadgen::LoadReport> report = loadgen::RunLoad(load, *pool);
  if (!report.ok()) return Fail(report.status());
  server.reset();

  if (json) {
    nlohmann::json j = loadgen::ReportToJson(*report);
    j["echo"] = echo;
    std::printf("%s\n", j.dump(2).c_str());
  } else {
    std::printf("%s", loadgen::ReportToText(*report).c_str());
  }
  const auto& codes = report->overall.error_codes;
  if (report->overall.ok == 0 && codes.size() == 1 && codes.count("timeout")) {
    std::fprintf(stderr, "robocse_load: no reply from %s within %d ms\n", load.endpoint.c_str(), load.timeout_ms);
    return kExitUnavailable;
  }
  if (report->overall.errors > 0) {
    std::fprintf(stderr, "robocse_load: %llu of %llu requests failed\n",
                 static_cast<unsigned long long>(report->overall.errors),
                 static_cast<unsigned long long>(report->overall.requests));
    return kExitFailure;
  }
  if (report->overall.ok == 0) {
    std::fprintf(stderr, "robocse_load: no request was answered\n");
    return kExitFailure;
  }
  return kExitOk;
}
