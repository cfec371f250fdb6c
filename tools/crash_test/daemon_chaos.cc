// daemon_chaos: the long form of the daemon's fault tests
// (tools/harness/chaos_harness.h), against the real robocsed binary.
//
//   kill: clients stream observations and queries while robocsed is killed
//         with SIGKILL at random moments; after each kill the store is
//         checked (every acknowledged batch whole at its seqs, the newest
//         persisted snapshot at least the newest served) and the restarted
//         daemon must serve that snapshot at once and resume training from it.
//   swap: many concurrent clients query while the online trainer publishes
//         and an admin restores exported snapshots; every reply must be a
//         valid answer of one version or a documented error, versions never
//         go backwards, a restored version answers as the exported one.
//
//   daemon_chaos [--mode both|kill|swap] [--kills 50] [--kill-seconds 0]
//                [--swap-seconds 30] [--swap-rounds 1] [--clients 64]
//                [--restores 0] [--seed S] [--daemon PATH] [--dir DIR]
//                [--keep] [--json]
//
// Exit code 0 when every check held, 1 when one failed, 2 for bad arguments.
#include <unistd.h>

#include <CLI/CLI.hpp>
#include <chrono>
#include <cstdio>
#include <filesystem>
#include <nlohmann/json.hpp>
#include <string>

#include "harness/chaos_harness.h"

namespace {

namespace chaos = robocse::chaos;

std::string SelfDir() {
  std::error_code ec;
  const auto exe = std::filesystem::read_symlink("/proc/self/exe", ec);
  return ec ? std::string(".") : exe.parent_path().string();
}

void Line(const std::string& s) {
  std::fprintf(stderr, "%s\n", s.c_str());
  std::fflush(stderr);
}

}  // namespace

int main(int argc, char** argv) {
  CLI::App app("Kill -9 robocsed again and again while clients stream, and swap snapshots under load; check "
               "every reply and the store after each kill");
  std::string mode = "both", daemon = SelfDir() + "/robocsed", dir;
  chaos::KillOptions ko;
  ko.kills = 50;
  ko.max_run_ms = 1500;
  chaos::SwapOptions so;
  so.seconds = 30;
  int swap_rounds = 1;
  int restores = 0;
  uint64_t seed = static_cast<uint64_t>(std::chrono::system_clock::now().time_since_epoch().count());
  bool keep = false, json = false;
  app.add_option("--mode", mode, "Which checks to run")->check(CLI::IsMember({"both", "kill", "swap"}))
      ->capture_default_str();
  app.add_option("--kills", ko.kills, "Kills of robocsed")->check(CLI::NonNegativeNumber)->capture_default_str();
  app.add_option("--kill-seconds", ko.max_seconds, "Start no kill after this many seconds (0: no limit)")
      ->check(CLI::NonNegativeNumber);
  app.add_option("--writers", ko.writers, "Observe streams during the kills")->check(CLI::PositiveNumber)
      ->capture_default_str();
  app.add_option("--queriers", ko.queriers, "Query streams during the kills")->check(CLI::NonNegativeNumber)
      ->capture_default_str();
  app.add_option("--min-ms", ko.min_run_ms, "Shortest streaming before a kill")->check(CLI::NonNegativeNumber)
      ->capture_default_str();
  app.add_option("--max-ms", ko.max_run_ms, "Longest streaming before a kill")->check(CLI::PositiveNumber)
      ->capture_default_str();
  app.add_option("--early-fraction", ko.early_kill_fraction, "Fraction of kills during start-up")
      ->check(CLI::Range(0.0, 1.0))->capture_default_str();
  app.add_option("--term-fraction", ko.term_kill_fraction,
                 "Fraction of kills during a graceful stop (SIGTERM, then SIGKILL)")
      ->check(CLI::Range(0.0, 1.0))->capture_default_str();
  app.add_option("--swap-seconds", so.seconds, "Seconds of load per swap round")->check(CLI::PositiveNumber)
      ->capture_default_str();
  app.add_option("--swap-rounds", swap_rounds, "Swap rounds, each on a fresh daemon")->check(CLI::PositiveNumber)
      ->capture_default_str();
  app.add_option("--clients", so.clients, "Concurrent query clients in a swap round")->check(CLI::PositiveNumber)
      ->capture_default_str();
  app.add_option("--restores", restores, "Restores per swap round (0: one per 3 seconds of load, at least 2)")
      ->check(CLI::NonNegativeNumber);
  app.add_option("--seed", seed, "Seed of the kill moments and the clients' choices (default: the clock)");
  app.add_option("--daemon", daemon, "The robocsed binary")->capture_default_str();
  app.add_option("--dir", dir, "Working folder (default: a fresh temporary one, removed afterwards)");
  app.add_flag("--keep", keep, "Keep the working folder (stores and daemon logs)");
  app.add_flag("--json", json, "Print the result as JSON");
  CLI11_PARSE(app, argc, argv);
  if (ko.early_kill_fraction + ko.term_kill_fraction > 1.0) {
    std::fprintf(stderr, "daemon_chaos: --early-fraction plus --term-fraction must not exceed 1\n");
    return 2;
  }
  if (ko.max_run_ms < ko.min_run_ms) {
    std::fprintf(stderr, "daemon_chaos: --max-ms must be at least --min-ms\n");
    return 2;
  }
  const bool temp = dir.empty();
  if (temp) {
    dir = (std::filesystem::temp_directory_path() / ("robocse_daemon_chaos_" + std::to_string(::getpid()))).string();
    std::filesystem::remove_all(dir);
  }
  std::filesystem::create_directories(dir);
  Line("daemon_chaos: seed " + std::to_string(seed) + ", working in " + dir);

  bool ok = true;
  nlohmann::json out = {{"seed", seed}};
  if (mode != "swap") {
    ko.daemon = daemon;
    ko.dir = dir + "/kill";
    std::filesystem::create_directories(ko.dir);
    ko.seed = seed;
    ko.progress = Line;
    const chaos::KillReport r = chaos::RunKills(ko);
    ok = ok && r.ok;
    out["kill"] = {{"ok", r.ok},
                   {"error", r.error},
                   {"kills", r.kills},
                   {"early_kills", r.early_kills},
                   {"term_kills", r.term_kills},
                   {"term_clean_exits", r.term_clean_exits},
                   {"restarts_checked", r.restarts_checked},
                   {"resumed_from_snapshot", r.resumed_from_snapshot},
                   {"first_passes", r.first_passes},
                   {"acked_batches", r.acked_batches},
                   {"acked_observations", r.acked_observations},
                   {"resent_in_flight", r.resent_in_flight},
                   {"resent_duplicates", r.resent_duplicates},
                   {"queries_answered", r.queries_answered},
                   {"query_errors", r.query_errors},
                   {"max_version", r.max_version},
                   {"final_last_seq", r.final_last_seq},
                   {"final_exit_status", r.final_exit_status},
                   {"seconds", r.seconds}};
    if (!json) {
      std::printf(
          "kill: %s: %d kills (%d during start-up, %d during a graceful stop, %d of which had already exited 0); "
          "%d restarts checked, %d served their newest persisted snapshot at once and resumed training from it, %d "
          "ran a first pass (no snapshot yet); %llu acknowledged batches (%llu observations) all whole at their "
          "acknowledged seqs; %llu batches in flight at a kill re-sent, %llu of them had been stored and were "
          "acknowledged as duplicates with their stored seqs; %llu queries answered (%llu documented errors); "
          "newest version %llu; log %llu observations; final SIGTERM exit %d; %.1f s\n",
          r.ok ? "PASS" : "FAIL", r.kills, r.early_kills, r.term_kills, r.term_clean_exits, r.restarts_checked,
          r.resumed_from_snapshot, r.first_passes,
          static_cast<unsigned long long>(r.acked_batches), static_cast<unsigned long long>(r.acked_observations),
          static_cast<unsigned long long>(r.resent_in_flight), static_cast<unsigned long long>(r.resent_duplicates),
          static_cast<unsigned long long>(r.queries_answered),
          static_cast<unsigned long long>(r.query_errors), static_cast<unsigned long long>(r.max_version),
          static_cast<unsigned long long>(r.final_last_seq), r.final_exit_status, r.seconds);
      if (!r.ok) std::printf("kill: error: %s\n", r.error.c_str());
    }
  }
  if (mode != "kill" && ok) {
    nlohmann::json rounds = nlohmann::json::array();
    for (int round = 0; round < swap_rounds && ok; ++round) {
      so.daemon = daemon;
      so.dir = dir + "/swap-" + std::to_string(round);
      std::filesystem::create_directories(so.dir);
      so.seed = seed + static_cast<uint64_t>(round);
      so.restores = restores > 0 ? restores : std::max(2, static_cast<int>(so.seconds / 3));
      so.progress = Line;
      const chaos::SwapReport r = chaos::RunSwaps(so);
      ok = ok && r.ok;
      nlohmann::json codes = nlohmann::json::object();
      for (const auto& [code, n] : r.errors_by_code) codes[code] = n;
      nlohmann::json restored = nlohmann::json::array();
      for (const auto& [from, to] : r.restores) restored.push_back({{"exported", from}, {"restored_as", to}});
      rounds.push_back({{"ok", r.ok},
                        {"error", r.error},
                        {"clients", so.clients},
                        {"replies", r.replies},
                        {"answers", r.answers},
                        {"pinned_answers", r.pinned_answers},
                        {"documented_errors", codes},
                        {"versions_seen", r.versions_seen},
                        {"first_version", r.first_version},
                        {"last_version", r.last_version},
                        {"same_version_checks", r.same_version_checks},
                        {"restores", restored},
                        {"restore_probe_checks", r.restore_probe_checks},
                        {"corrupt_refused", r.corrupt_refused},
                        {"observed_batches", r.observed_batches},
                        {"max_in_flight", r.max_in_flight},
                        {"exit_status", r.exit_status},
                        {"queries_per_second", r.queries_per_second},
                        {"seconds", r.seconds}});
      if (!json) {
        uint64_t unknown_version = 0;
        for (const auto& [code, n] : r.errors_by_code) unknown_version += n;
        std::printf(
            "swap %d: %s: %d clients, %llu replies (%.0f/s), all well-formed: %llu answers (%llu pinned), %llu "
            "documented errors (unknown_version of pinned queries); %llu versions answered (%llu..%llu), never "
            "below the newest already served; %llu answers compared with an earlier one of the same query and "
            "version, all identical; %zu restores, each above every version served before it, %llu pinned probes "
            "of a restored version identical to the exported one; %d damaged files refused with corruption; %llu "
            "batches observed meanwhile, all in the store; stats.in_flight at most %llu; SIGTERM exit %d; %.1f s\n",
            round, r.ok ? "PASS" : "FAIL", so.clients, static_cast<unsigned long long>(r.replies),
            r.queries_per_second, static_cast<unsigned long long>(r.answers),
            static_cast<unsigned long long>(r.pinned_answers), static_cast<unsigned long long>(unknown_version),
            static_cast<unsigned long long>(r.versions_seen), static_cast<unsigned long long>(r.first_version),
            static_cast<unsigned long long>(r.last_version), static_cast<unsigned long long>(r.same_version_checks),
            r.restores.size(), static_cast<unsigned long long>(r.restore_probe_checks), r.corrupt_refused,
            static_cast<unsigned long long>(r.observed_batches), static_cast<unsigned long long>(r.max_in_flight),
            r.exit_status, r.seconds);
        if (!r.ok) std::printf("swap %d: error: %s\n", round, r.error.c_str());
      }
    }
    out["swap"] = rounds;
  }
  out["ok"] = ok;
  if (json) std::printf("%s\n", out.dump(2).c_str());
  if (temp && !keep && ok) std::filesystem::remove_all(dir);
  if (!ok) std::fprintf(stderr, "daemon_chaos: the working folder %s is kept for inspection\n", dir.c_str());
  return ok ? 0 : 1;
}
