// bench_ingest: acknowledged observations per second through Store::Observe
// (each caller returns only once its batch is WAL-synced) for batch sizes and
// numbers of concurrent writers, beside RocksDB's own db_bench with --sync=1
// at the same batch sizes and thread counts, run in the same invocation on
// the same disk.
//
//   bench_ingest [--seconds 3] [--batches 1,100,1000] [--writers 1,8]
//                [--dir DIR] [--db-bench /usr/bin/db_bench | --no-db-bench] [--json]
//
// db_bench's fillrandom counts one op per key written; one observation is
// compared with one key (db_bench writes 16-byte keys and 100-byte values; a
// stored observation is a 28-byte log record plus its counts).
#include <CLI/CLI.hpp>
#include <atomic>
#include <chrono>
#include <cstdio>
#include <filesystem>
#include <nlohmann/json.hpp>
#include <random>
#include <regex>
#include <string>
#include <thread>
#include <unistd.h>
#include <vector>

#include "robocse/store.h"

namespace {

struct Row {
  size_t batch = 0;
  int writers = 0;
  double store_obs_per_s = 0;
  double avg_batches_per_group = 0;
  double db_bench_ops_per_s = -1;  // -1: not run
};

double RunStore(const std::string& dir, size_t batch, int writers, double seconds, double* batches_per_group) {
  std::filesystem::remove_all(dir);
  auto opened = robocse::Store::Open(dir, robocse::StoreOptions{});
  if (!opened.ok()) {
    std::fprintf(stderr, "bench_ingest: %s\n", opened.status().ToString().c_str());
    std::exit(1);
  }
  auto store = std::move(opened).value();
  // Prebuilt batches, reused round robin, so that the measurement is the
  // store's work and not string building.
  std::vector<std::vector<robocse::ObserveBatch>> batches(writers);
  for (int w = 0; w < writers; ++w) {
    std::mt19937_64 rng(1000 + w);
    for (int k = 0; k < 16; ++k) {
      robocse::ObserveBatch b;
      b.env = std::string("bench-env-").append(std::to_string(w % 4));
      b.source = std::string("bench-writer-").append(std::to_string(w));
      for (size_t i = 0; i < batch; ++i) {
        b.triples.push_back({std::string("entity-").append(std::to_string(rng() % 20000)), std::string("relation-").append(std::to_string(rng() % 40)),
                             std::string("entity-").append(std::to_string(rng() % 20000))});
      }
      batches[w].push_back(std::move(b));
    }
  }
  std::atomic<bool> stop{false};
  std::atomic<uint64_t> acked{0};
  std::vector<std::thread> threads;
  const auto t0 = std::chrono::steady_clock::now();
  for (int w = 0; w < writers; ++w) {
    threads.emplace_back([&, w] {
      uint64_t mine = 0;
      for (size_t k = 0; !stop.load(std::memory_order_relaxed); ++k) {
        auto r = store->Observe(batches[w][k % batches[w].size()]);
        if (!r.ok()) {
          std::fprintf(stderr, "bench_ingest: %s\n", r.status().ToString().c_str());
          std::exit(1);
        }
        mine += r->accepted;
      }
      acked += mine;
    });
  }
  std::this_thread::sleep_for(std::chrono::duration<double>(seconds));
  stop = true;
  for (auto& t : threads) t.join();
  const double elapsed = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  *batches_per_group = store->Stats().avg_batches_per_group;
  store.reset();
  std::filesystem::remove_all(dir);
  return static_cast<double>(acked.load()) / elapsed;
}

// Runs db_bench fillrandom with --sync=1; returns its ops/sec, or -1.
double RunDbBench(const std::string& bin, const std::string& dir, size_t batch, int threads, double seconds) {
  std::filesystem::remove_all(dir);
  const std::string cmd = bin + std::string(" --benchmarks=fillrandom --sync=1 --batch_size=").append(std::to_string(batch)) +
                          std::string(" --threads=").append(std::to_string(threads)) +
                          std::string(" --duration=").append(std::to_string(static_cast<int>(seconds + 0.5))) +
                          " --num=1000000000 --db=" + dir + " 2>&1";
  std::fprintf(stderr, "  $ %s\n", cmd.c_str());
  FILE* p = ::popen(cmd.c_str(), "r");
  if (p == nullptr) return -1;
  std::string out;
  char buf[4096];
  while (size_t n = std::fread(buf, 1, sizeof buf, p)) out.append(buf, n);
  ::pclose(p);
  std::filesystem::remove_all(dir);
  std::smatch m;
  static const std::regex re(R"(fillrandom\s*:\s*[0-9.]+ micros/op\s+([0-9]+) ops/sec)");
  if (!std::regex_search(out, m, re)) {
    std::fprintf(stderr, "bench_ingest: could not read db_bench's output:\n%s\n", out.c_str());
    return -1;
  }
  return std::stod(m[1].str());
}

}  // namespace

int main(int argc, char** argv) {
  CLI::App app("Acknowledged (synced) observations per second through the store, beside db_bench --sync=1");
  double seconds = 3;
  std::vector<long> batches = {1, 100, 1000}, writers = {1, 8};
  std::string dir, db_bench = "/usr/bin/db_bench";
  bool no_db_bench = false, json = false;
  app.add_option("--seconds", seconds, "Seconds per configuration")->check(CLI::PositiveNumber);
  app.add_option("--batches", batches, "Batch sizes, comma separated")->delimiter(',')->capture_default_str();
  app.add_option("--writers", writers, "Concurrent writers, comma separated")->delimiter(',')->capture_default_str();
  app.add_option("--dir", dir, "Scratch directory on the disk to measure (default: the temp folder)");
  app.add_option("--db-bench", db_bench, "The db_bench binary (Debian rocksdb-tools)");
  app.add_flag("--no-db-bench", no_db_bench, "Skip db_bench");
  app.add_flag("--json", json, "Print JSON");
  CLI11_PARSE(app, argc, argv);
  if (dir.empty()) {
    dir = (std::filesystem::temp_directory_path() / (std::string("robocse_bench_ingest_").append(std::to_string(::getpid())))).string();
  }
  std::filesystem::create_directories(dir);
  if (!no_db_bench && !std::filesystem::exists(db_bench)) {
    std::fprintf(stderr, "bench_ingest: %s not found; pass --db-bench or --no-db-bench\n", db_bench.c_str());
    return 1;
  }
  std::vector<Row> rows;
  for (long w : writers) {
    for (long b : batches) {
      Row r;
      r.batch = static_cast<size_t>(b);
      r.writers = static_cast<int>(w);
      std::fprintf(stderr, "batch %zu, %d writer(s)\n", r.batch, r.writers);
      r.store_obs_per_s = RunStore(dir + "/store", r.batch, r.writers, seconds, &r.avg_batches_per_group);
      if (!no_db_bench) r.db_bench_ops_per_s = RunDbBench(db_bench, dir + "/db_bench", r.batch, r.writers, seconds);
      rows.push_back(r);
    }
  }
  std::filesystem::remove_all(dir);
  if (json) {
    nlohmann::json j = nlohmann::json::array();
    for (const Row& r : rows) {
      j.push_back({{"batch", r.batch},
                   {"writers", r.writers},
                   {"store_obs_per_s", r.store_obs_per_s},
                   {"avg_batches_per_group", r.avg_batches_per_group},
                   {"db_bench_sync_ops_per_s", r.db_bench_ops_per_s},
                   {"ratio", r.db_bench_ops_per_s > 0 ? r.store_obs_per_s / r.db_bench_ops_per_s : 0.0}});
    }
    std::printf("%s\n", j.dump(2).c_str());
    return 0;
  }
  std::printf("%6s %8s %16s %14s %20s %7s\n", "batch", "writers", "store obs/s", "batches/group",
              "db_bench sync ops/s", "ratio");
  for (const Row& r : rows) {
    if (r.db_bench_ops_per_s > 0) {
      std::printf("%6zu %8d %16.0f %14.2f %20.0f %7.2f\n", r.batch, r.writers, r.store_obs_per_s,
                  r.avg_batches_per_group, r.db_bench_ops_per_s, r.store_obs_per_s / r.db_bench_ops_per_s);
    } else {
      std::printf("%6zu %8d %16.0f %14.2f %20s %7s\n", r.batch, r.writers, r.store_obs_per_s,
                  r.avg_batches_per_group, "-", "-");
    }
  }
  return 0;
}
