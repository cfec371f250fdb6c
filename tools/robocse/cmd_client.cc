// The subcommands that talk to a running robocsed: ping, observe, query,
// score, snapshots, export, restore, stats. All share --connect (one
// endpoint or a comma-separated list, include/robocse/client.h), --timeout,
// --retries, --json, the CURVE options --server-key and --key-file, and the
// exit codes of command.h.
#include <chrono>
#include <cmath>
#include <cstdio>
#include <fstream>
#include <iostream>
#include <iterator>
#include <memory>
#include <sstream>

#include "robocse/client.h"
#include "robocse/command.h"
#include "robocse/msgpack_json.h"
#include "robocse/stats_text.h"

namespace robocse::cli {
namespace {

struct Connection {
  std::string endpoint = "tcp://127.0.0.1:5555";
  double timeout_s = 5.0;
  int retries = 2;
  bool json = false;
  std::string server_key;
  std::string key_file;
};

void AddConnectionOptions(CLI::App& app, Connection* c) {
  app.add_option("--connect", c->endpoint,
                 "the daemon's endpoint, or several separated by commas (a fleet: a request goes on to the "
                 "next when one does not answer)")
      ->capture_default_str();
  app.add_option("--timeout", c->timeout_s, "seconds to wait for each attempt's reply")
      ->capture_default_str()
      ->check(CLI::PositiveNumber);
  app.add_option("--retries", c->retries, "attempts after a timeout (reconnecting each time)")
      ->capture_default_str()
      ->check(CLI::NonNegativeNumber);
  app.add_flag("--json", c->json, "print the reply as one JSON object");
  auto* server_key =
      app.add_option("--server-key", c->server_key, "the daemon's CURVE public key (Z85): connect with CurveZMQ");
  auto* key_file = app.add_option("--key-file", c->key_file, "with --server-key: this client's key pair file "
                                                             "(robocse keygen)");
  server_key->needs(key_file);
  key_file->needs(server_key);
}

std::unique_ptr<Client> Connect(const Connection& c) {
  ClientOptions o;
  o.endpoint = c.endpoint;
  o.timeout_ms = static_cast<int>(std::lround(c.timeout_s * 1000));
  o.retries = c.retries;
  if (!c.server_key.empty()) {
    o.curve_server_key = c.server_key;
    Status s = LoadClientKeyFile(c.key_file, &o);
    if (!s.ok()) throw std::runtime_error(s.ToString());
  }
  auto client = Client::Create(o);
  if (!client.ok()) throw std::runtime_error(client.status().ToString());
  return std::move(client).value();
}

// Prints a failed call's status and returns the exit code for it.
int Fail(const char* command, const Status& s) {
  std::fprintf(stderr, "robocse %s: %s\n", command, s.ToString().c_str());
  return s.code() == StatusCode::kUnavailable ? kExitUnavailable : kExitFailure;
}

void PrintJson(const RawReply& raw) { std::cout << MsgpackToJson(raw.bytes).dump(2) << "\n"; }

// Names given on the command line as h r t [h r t ...].
Result<std::vector<protocol::NamedTriple>> TriplesFromArgs(const std::vector<std::string>& words) {
  if (words.empty() || words.size() % 3 != 0) {
    return Status::InvalidArgument("give triples as HEAD RELATION TAIL [HEAD RELATION TAIL ...] (" +
                                   std::to_string(words.size()) + " words given)");
  }
  std::vector<protocol::NamedTriple> out;
  for (size_t i = 0; i < words.size(); i += 3) out.push_back({words[i], words[i + 1], words[i + 2]});
  return out;
}

std::string FormatMs(int64_t unix_ms) {
  std::time_t t = static_cast<std::time_t>(unix_ms / 1000);
  char buf[32];
  std::tm tm{};
  gmtime_r(&t, &tm);
  std::strftime(buf, sizeof(buf), "%Y-%m-%d %H:%M:%SZ", &tm);
  return buf;
}

// ---- ping --------------------------------------------------------------

Command ping("ping", "Check that the daemon answers; print its version and latest snapshot", [](CLI::App& app) {
  auto c = std::make_shared<Connection>();
  AddConnectionOptions(app, c.get());
  return [c] {
    auto client = Connect(*c);
    auto start = std::chrono::steady_clock::now();
    if (c->json) {
      auto raw = client->Call({{}, protocol::PingRequest{}});
      if (!raw.ok()) return Fail("ping", raw.status());
      PrintJson(*raw);
      return kExitOk;
    }
    auto r = client->Ping();
    if (!r.ok()) return Fail("ping", r.status());
    double ms = std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - start).count();
    std::printf("%s at %s: protocol 1, %s, %.2f ms\n", r->server.c_str(), client->endpoint().c_str(),
                r->version ? ("snapshot v" + std::to_string(*r->version)).c_str() : "no snapshot yet", ms);
    return kExitOk;
  };
});

// ---- observe -----------------------------------------------------------

struct ObserveArgs {
  Connection c;
  std::vector<std::string> words;
  std::string tsv;
  std::string env;
  size_t batch = 1000;
  bool quiet = false;
};

Command observe("observe", "Store observations: triples as arguments, or a TSV file ('-' for stdin)",
                [](CLI::App& app) {
  auto a = std::make_shared<ObserveArgs>();
  AddConnectionOptions(app, &a->c);
  app.add_option("triples", a->words, "HEAD RELATION TAIL [HEAD RELATION TAIL ...]");
  app.add_option("--tsv", a->tsv, "read head<TAB>relation<TAB>tail[<TAB>env] lines from this file ('-': stdin)");
  app.add_option("--env", a->env, "the environment (room) the observations come from");
  app.add_option("--batch", a->batch, "observations per request")->capture_default_str()->check(CLI::Range(1, 10000));
  app.add_flag("--quiet", a->quiet, "no progress on stderr");
  return [a] {
    struct Line {
      protocol::NamedTriple t;
      std::string env;
    };
    std::vector<Line> lines;
    if (!a->tsv.empty() && !a->words.empty()) {
      std::fprintf(stderr, "robocse observe: give triples as arguments or --tsv, not both\n");
      return kExitUsage;
    }
    if (a->tsv.empty()) {
      auto t = TriplesFromArgs(a->words);
      if (!t.ok()) {
        std::fprintf(stderr, "robocse observe: %s\n", t.status().message().c_str());
        return kExitUsage;
      }
      for (auto& x : *t) lines.push_back({x, a->env});
    } else {
      std::ifstream file;
      std::istream* in = &std::cin;
      if (a->tsv != "-") {
        file.open(a->tsv);
        if (!file) return Fail("observe", Status::IOError("cannot open " + a->tsv));
        in = &file;
      }
      std::string line;
      size_t n = 0;
      while (std::getline(*in, line)) {
        ++n;
        if (!line.empty() && line.back() == '\r') line.pop_back();
        if (line.empty() || line[0] == '#') continue;
        std::vector<std::string> f;
        std::stringstream ss(line);
        for (std::string x; std::getline(ss, x, '\t');) f.push_back(x);
        if (f.size() != 3 && f.size() != 4) {
          return Fail("observe", Status::InvalidArgument(a->tsv + ":" + std::to_string(n) +
                                                         ": expected 3 or 4 tab-separated fields"));
        }
        lines.push_back({{f[0], f[1], f[2]}, f.size() == 4 ? f[3] : a->env});
      }
    }
    auto client = Connect(a->c);
    uint64_t sent = 0, last_seq = 0, duplicates = 0;
    auto start = std::chrono::steady_clock::now();
    for (size_t i = 0; i < lines.size();) {
      protocol::ObserveRequest req;
      req.env = lines[i].env;
      // A batch holds one env; a change of env starts a new batch.
      while (i < lines.size() && req.triples.size() < a->batch && lines[i].env == req.env) {
        req.triples.push_back(lines[i++].t);
      }
      auto r = client->Observe(std::move(req));
      if (!r.ok()) {
        std::fprintf(stderr, "robocse observe: %llu observations acknowledged before the failure\n",
                     static_cast<unsigned long long>(sent));
        return Fail("observe", r.status());
      }
      sent += r->accepted;
      last_seq = r->seq;
      duplicates += r->duplicate;
      if (!a->quiet && lines.size() > a->batch) {
        double s = std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
        std::fprintf(stderr, "\rrobocse observe: %llu / %zu acknowledged (%.0f/s)", static_cast<unsigned long long>(sent),
                     lines.size(), sent / std::max(s, 1e-9));
      }
    }
    if (!a->quiet && lines.size() > a->batch) std::fprintf(stderr, "\n");
    if (a->c.json) {
      std::cout << nlohmann::json{{"accepted", sent}, {"seq", last_seq}, {"duplicate_batches", duplicates}}.dump(2)
                << "\n";
    } else {
      std::printf("%llu observations acknowledged, last seq %llu\n", static_cast<unsigned long long>(sent),
                  static_cast<unsigned long long>(last_seq));
    }
    return kExitOk;
  };
});

// ---- query -------------------------------------------------------------

struct QueryArgs {
  Connection c;
  std::vector<std::string> slots;
  uint32_t k = 10;
  std::optional<uint64_t> version;
  bool exclude_known = false;
};

Command query("query", "Rank completions of a triple with one slot '?': e.g. 'mug hasAffordance ?'",
              [](CLI::App& app) {
  auto a = std::make_shared<QueryArgs>();
  AddConnectionOptions(app, &a->c);
  app.add_option("triple", a->slots, "HEAD RELATION TAIL with exactly one of them '?' (or '_')")
      ->required()
      ->expected(3);
  app.add_option("-k", a->k, "how many completions")->capture_default_str()->check(CLI::Range(1, 1000));
  app.add_option("--version", a->version, "a retained snapshot version (default: the latest)");
  app.add_flag("--exclude-known", a->exclude_known, "drop completions already observed");
  return [a] {
    protocol::QueryRequest q;
    std::optional<std::string>* slot[3] = {&q.h, &q.r, &q.t};
    int missing = 0;
    for (int i = 0; i < 3; ++i) {
      if (a->slots[i] == "?" || a->slots[i] == "_") {
        ++missing;
        q.missing = i == 0 ? protocol::Slot::kHead : i == 1 ? protocol::Slot::kRelation : protocol::Slot::kTail;
      } else {
        *slot[i] = a->slots[i];
      }
    }
    if (missing != 1) {
      std::fprintf(stderr, "robocse query: exactly one of HEAD RELATION TAIL must be '?' (%d are)\n", missing);
      return kExitUsage;
    }
    q.k = a->k;
    q.version = a->version;
    q.exclude_known = a->exclude_known;
    auto client = Connect(a->c);
    if (a->c.json) {
      auto raw = client->Call({{}, q});
      if (!raw.ok()) return Fail("query", raw.status());
      PrintJson(*raw);
      return kExitOk;
    }
    auto r = client->Query(q);
    if (!r.ok()) return Fail("query", r.status());
    std::printf("%s %s %s   (snapshot v%llu)\n", q.h ? q.h->c_str() : "?", q.r ? q.r->c_str() : "?",
                q.t ? q.t->c_str() : "?", static_cast<unsigned long long>(r->version));
    std::printf("%4s  %-32s %10s %11s\n", "rank", "name", "score", "probability");
    int rank = 0;
    for (const auto& x : r->results) {
      std::printf("%4d  %-32s %10.3f %11.3f\n", ++rank, x.name.c_str(), x.score, x.probability);
    }
    if (r->results.empty()) std::printf("(no completions)\n");
    return kExitOk;
  };
});

// ---- score -------------------------------------------------------------

struct ScoreArgs {
  Connection c;
  std::vector<std::string> words;
  std::optional<uint64_t> version;
};

Command score("score", "Score whole triples: HEAD RELATION TAIL [...]", [](CLI::App& app) {
  auto a = std::make_shared<ScoreArgs>();
  AddConnectionOptions(app, &a->c);
  app.add_option("triples", a->words, "HEAD RELATION TAIL [HEAD RELATION TAIL ...]")->required();
  app.add_option("--version", a->version, "a retained snapshot version (default: the latest)");
  return [a] {
    auto t = TriplesFromArgs(a->words);
    if (!t.ok()) {
      std::fprintf(stderr, "robocse score: %s\n", t.status().message().c_str());
      return kExitUsage;
    }
    protocol::ScoreRequest req{*t, a->version, std::nullopt};
    auto client = Connect(a->c);
    if (a->c.json) {
      auto raw = client->Call({{}, req});
      if (!raw.ok()) return Fail("score", raw.status());
      PrintJson(*raw);
      return kExitOk;
    }
    auto r = client->Score(req);
    if (!r.ok()) return Fail("score", r.status());
    std::printf("snapshot v%llu\n%-48s %10s %11s\n", static_cast<unsigned long long>(r->version), "triple", "score",
                "probability");
    for (size_t i = 0; i < t->size(); ++i) {
      const auto& x = (*t)[i];
      std::string name = x.h + " " + x.r + " " + x.t;
      std::printf("%-48s %10.3f %11.3f\n", name.c_str(), i < r->scores.size() ? r->scores[i] : NAN,
                  i < r->probabilities.size() ? r->probabilities[i] : NAN);
    }
    return kExitOk;
  };
});

// ---- snapshots ---------------------------------------------------------

Command snapshots("snapshots", "List the retained snapshot versions", [](CLI::App& app) {
  auto c = std::make_shared<Connection>();
  AddConnectionOptions(app, c.get());
  return [c] {
    auto client = Connect(*c);
    if (c->json) {
      auto raw = client->Call({{}, protocol::SnapshotsRequest{}});
      if (!raw.ok()) return Fail("snapshots", raw.status());
      PrintJson(*raw);
      return kExitOk;
    }
    auto r = client->Snapshots();
    if (!r.ok()) return Fail("snapshots", r.status());
    std::printf("%8s  %-20s  %12s  %9s  %9s  %5s  %12s\n", "version", "created (UTC)", "trained seq", "entities",
                "relations", "dim", "steps");
    for (const auto& s : r->snapshots) {
      std::printf("%8llu  %-20s  %12llu  %9llu  %9llu  %5u  %12llu%s\n", static_cast<unsigned long long>(s.version),
                  FormatMs(s.created_unix_ms).c_str(), static_cast<unsigned long long>(s.trained_through_seq),
                  static_cast<unsigned long long>(s.entities), static_cast<unsigned long long>(s.relations), s.dim,
                  static_cast<unsigned long long>(s.steps), r->latest == s.version ? "  (latest)" : "");
    }
    if (r->snapshots.empty()) std::printf("(no snapshot yet)\n");
    return kExitOk;
  };
});

// ---- export / restore --------------------------------------------------

struct ExportArgs {
  Connection c;
  std::string out;
  std::optional<uint64_t> version;
};

Command export_cmd("export", "Save a snapshot to a file (loadable by 'robocse eval --model' and 'restore')",
                   [](CLI::App& app) {
  auto a = std::make_shared<ExportArgs>();
  AddConnectionOptions(app, &a->c);
  app.add_option("-o,--out", a->out, "the file to write")->required();
  app.add_option("--version", a->version, "a retained snapshot version (default: the latest)");
  return [a] {
    auto client = Connect(a->c);
    auto r = client->Export(a->version);
    if (!r.ok()) return Fail("export", r.status());
    std::string tmp = a->out + ".tmp";
    {
      std::ofstream f(tmp, std::ios::binary | std::ios::trunc);
      f.write(r->data.data(), static_cast<std::streamsize>(r->data.size()));
      f.flush();
      if (!f) return Fail("export", Status::IOError("cannot write " + tmp));
    }
    if (std::rename(tmp.c_str(), a->out.c_str()) != 0) return Fail("export", Status::IOError("cannot rename " + tmp));
    if (a->c.json) {
      std::cout << nlohmann::json{{"version", r->version}, {"bytes", r->data.size()}, {"file", a->out}}.dump(2) << "\n";
    } else {
      std::printf("snapshot v%llu written to %s (%zu bytes)\n", static_cast<unsigned long long>(r->version),
                  a->out.c_str(), r->data.size());
    }
    return kExitOk;
  };
});

struct RestoreArgs {
  Connection c;
  std::string file;
};

Command restore("restore", "Publish a snapshot file on the daemon as a new version", [](CLI::App& app) {
  auto a = std::make_shared<RestoreArgs>();
  AddConnectionOptions(app, &a->c);
  app.add_option("file", a->file, "a snapshot file (from 'export' or 'train --out')")->required();
  return [a] {
    std::ifstream f(a->file, std::ios::binary);
    if (!f) return Fail("restore", Status::IOError("cannot open " + a->file));
    std::string data((std::istreambuf_iterator<char>(f)), std::istreambuf_iterator<char>());
    auto client = Connect(a->c);
    auto r = client->Restore(std::move(data));
    if (!r.ok()) return Fail("restore", r.status());
    if (a->c.json) {
      std::cout << nlohmann::json{{"version", r->version}}.dump(2) << "\n";
    } else {
      std::printf("%s published as snapshot v%llu\n", a->file.c_str(), static_cast<unsigned long long>(r->version));
    }
    return kExitOk;
  };
});

// ---- stats -------------------------------------------------------------

Command stats("stats", "Show the daemon's counters, rates and latencies", [](CLI::App& app) {
  auto c = std::make_shared<Connection>();
  AddConnectionOptions(app, c.get());
  return [c] {
    auto client = Connect(*c);
    auto raw = client->Stats();
    if (!raw.ok()) return Fail("stats", raw.status());
    nlohmann::json j = MsgpackToJson(raw->bytes);
    j.erase("ok");
    j.erase("id");
    if (c->json) {
      std::cout << j.dump(2) << "\n";
      return kExitOk;
    }
    std::cout << StatsText(j);
    return kExitOk;
  };
});

}  // namespace
}  // namespace robocse::cli
