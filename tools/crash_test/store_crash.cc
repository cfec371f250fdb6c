// store_crash: the long form of the store's crash test. Streams batches from
// several writer threads in a child process, kills it with SIGKILL at random
// moments, and after each kill checks that every acknowledged observation is
// in the store, counts equal the log, and no partial batch is visible
// (tools/harness/crash_harness.h).
//
//   store_crash [--kills 50] [--writers 4] [--dir DIR] [--seed 1]
//               [--min-ms 20] [--max-ms 400] [--max-batch 40]
//               [--retention N] [--json]
//
// With --retention N the child folds its log to the newest N records every
// 10 ms, so kills land in retention passes and the compactions after them;
// after each kill every count is checked against the batches stored.
//
// Exit code 0 when every check held, 1 otherwise.
#include <CLI/CLI.hpp>
#include <cstdio>
#include <filesystem>
#include <nlohmann/json.hpp>
#include <string>

#include "harness/crash_harness.h"

int main(int argc, char** argv) {
  if (argc == 2 && std::string(argv[1]) == "--child") return robocse::crash::RunChild();

  CLI::App app("Kill -9 a process writing to the store, again and again, and check the store after each kill");
  robocse::crash::Options o;
  o.kills = 50;
  o.max_run_ms = 400;
  std::string dir;
  bool json = false, keep = false;
  app.add_option("--kills", o.kills, "Children to kill")->check(CLI::PositiveNumber);
  app.add_option("--writers", o.writers, "Writer threads per child")->check(CLI::PositiveNumber);
  app.add_option("--dir", dir, "Database directory (default: a fresh temporary one, removed afterwards)");
  app.add_option("--seed", o.seed, "Seed of the kill delays");
  app.add_option("--min-ms", o.min_run_ms, "Shortest run before a kill")->check(CLI::NonNegativeNumber);
  app.add_option("--max-ms", o.max_run_ms, "Longest run before a kill")->check(CLI::PositiveNumber);
  app.add_option("--max-batch", o.max_batch, "Largest batch, in triples")->check(CLI::PositiveNumber);
  app.add_option("--retention", o.retention_observations,
                 "Fold the log to the newest N records every 10 ms in the child (0: no folding)");
  app.add_flag("--keep", keep, "Keep the temporary database");
  app.add_flag("--json", json, "Print the result as JSON");
  CLI11_PARSE(app, argc, argv);
  if (o.max_run_ms < o.min_run_ms) {
    std::fprintf(stderr, "store_crash: --max-ms must be at least --min-ms\n");
    return 2;
  }
  const bool temp = dir.empty();
  if (temp) {
    dir = (std::filesystem::temp_directory_path() / ("robocse_store_crash_" + std::to_string(::getpid()))).string();
    std::filesystem::remove_all(dir);
  }
  o.dir = dir;
  o.child_argv = {"/proc/self/exe", "--child"};
  o.progress = [](const std::string& line) { std::fprintf(stderr, "%s\n", line.c_str()); };
  const robocse::crash::Report r = robocse::crash::Run(o);
  if (temp && !keep) std::filesystem::remove_all(dir);
  if (json) {
    nlohmann::json j = {{"ok", r.ok},
                        {"error", r.error},
                        {"kills", r.kills},
                        {"kills_before_open", r.kills_before_open},
                        {"writers", o.writers},
                        {"acked_batches", r.acked_batches},
                        {"acked_observations", r.acked_observations},
                        {"duplicate_acks", r.duplicate_acks},
                        {"unacked_but_stored", r.unacked_but_stored},
                        {"final_last_seq", r.final_last_seq},
                        {"final_log_start_seq", r.final_log_start_seq},
                        {"folded_acked_batches", r.folded_acked_batches},
                        {"seconds", r.seconds}};
    std::printf("%s\n", j.dump(2).c_str());
  } else {
    std::printf("%s: %d kills (%d before the store was open), %d writers, %llu acknowledged batches "
                "(%llu observations) all present and whole, %llu re-sent batches acknowledged with their "
                "original seqs, %llu stored batches whose ack was lost to the kill, log %llu observations "
                "(from seq %llu; %llu acknowledged batches folded into the counts), %.1f s\n",
                r.ok ? "PASS" : "FAIL", r.kills, r.kills_before_open, o.writers,
                static_cast<unsigned long long>(r.acked_batches), static_cast<unsigned long long>(r.acked_observations),
                static_cast<unsigned long long>(r.duplicate_acks), static_cast<unsigned long long>(r.unacked_but_stored),
                static_cast<unsigned long long>(r.final_last_seq),
                static_cast<unsigned long long>(r.final_log_start_seq),
                static_cast<unsigned long long>(r.folded_acked_batches), r.seconds);
    if (!r.ok) std::printf("error: %s\n", r.error.c_str());
  }
  return r.ok ? 0 : 1;
}
