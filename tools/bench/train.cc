// bench_train: SGD updates per second per thread (one update = one positive
// or negative triple's gradient step with its AdaGrad update), with 1 and 2
// Hogwild threads, at d = 200 by default, over a synthetic graph the size of
// WN18RR (or a real training file with --train).
#include <CLI/CLI.hpp>
#include <time.h>

#include <chrono>
#include <cstdio>
#include <memory>
#include <nlohmann/json.hpp>
#include <thread>
#include <vector>

#include "robocse/model.h"
#include "robocse/train.h"
#include "robocse/triples.h"

using namespace robocse;

int main(int argc, char** argv) {
  CLI::App app{"bench_train: SGD updates per second per thread"};
  uint32_t dim = 200, negatives = 9, max_threads = 2;
  size_t num_entities = 40943, num_relations = 11, num_triples = 86835;
  double seconds = 3.0;
  std::string kind_name = "analogy", train_file;
  bool json = false;
  app.add_option("--dim", dim, "Embedding dimension")->capture_default_str();
  app.add_option("--kind", kind_name, "analogy, distmult or complex")->capture_default_str();
  app.add_option("--negatives", negatives, "Negatives per positive")->capture_default_str();
  app.add_option("--entities", num_entities, "Synthetic graph: entities")->capture_default_str();
  app.add_option("--relations", num_relations, "Synthetic graph: relations")->capture_default_str();
  app.add_option("--triples", num_triples, "Synthetic graph: training triples")->capture_default_str();
  app.add_option("--train", train_file, "Use this training file instead of a synthetic graph");
  app.add_option("--seconds", seconds, "Measuring time per thread count")->capture_default_str();
  app.add_option("--max-threads", max_threads, "Measure 1..this many threads")->capture_default_str();
  app.add_flag("--json", json, "Print one JSON object");
  CLI11_PARSE(app, argc, argv);

  auto kind = ParseModelKind(kind_name);
  if (!kind.ok()) {
    std::fprintf(stderr, "bench_train: %s\n", kind.status().ToString().c_str());
    return 2;
  }
  std::vector<Triple> triples;
  if (!train_file.empty()) {
    Vocabulary e, r;
    auto f = ReadTripleFile(train_file, &e, &r, UnknownNames::kAdd);
    if (!f.ok()) {
      std::fprintf(stderr, "bench_train: %s\n", f.status().ToString().c_str());
      return 1;
    }
    triples = std::move(f->triples);
    num_entities = e.size();
    num_relations = r.size();
  } else {
    Rng rng(1);
    for (size_t i = 0; i < num_triples; ++i) {
      triples.push_back({rng.Uniform(static_cast<uint32_t>(num_entities)),
                         rng.Uniform(static_cast<uint32_t>(num_relations)),
                         rng.Uniform(static_cast<uint32_t>(num_entities))});
    }
  }
  TripleSetFilter filter;
  filter.Add(triples);
  ModelOptions mo;
  mo.kind = *kind;
  mo.dim = dim;
  auto model = Model::Create(mo, num_entities, num_relations, 1);
  if (!model.ok()) {
    std::fprintf(stderr, "bench_train: %s\n", model.status().ToString().c_str());
    return 2;
  }
  AdaGradState adagrad(*model);
  SgdOptions so;
  so.negatives = negatives;

  const unsigned cores = std::thread::hardware_concurrency();
  nlohmann::json out = {{"cores", cores}, {"dim", dim}, {"kind", kind_name},
                        {"negatives", negatives}, {"entities", num_entities},
                        {"relations", num_relations}, {"triples", triples.size()}};
  if (!json) {
    std::printf("bench_train: %s d=%u, %u negatives/positive, %zu entities, %zu relations, %zu "
                "triples; machine has %u cores\n",
                kind_name.c_str(), dim, negatives, num_entities, num_relations, triples.size(), cores);
  }
  for (uint32_t threads = 1; threads <= max_threads; ++threads) {
    std::vector<uint64_t> updates(threads, 0);
    std::vector<double> cpu_seconds(threads, 0);
    std::vector<std::thread> pool;
    const auto start = std::chrono::steady_clock::now();
    const auto deadline = start + std::chrono::duration<double>(seconds);
    for (uint32_t w = 0; w < threads; ++w) {
      pool.emplace_back([&, w] {
        SgdWorker worker(100 + w);
        timespec c0, c1;
        clock_gettime(CLOCK_THREAD_CPUTIME_ID, &c0);
        const size_t chunk = 64;
        size_t pos = (triples.size() * w / threads) / chunk * chunk;
        while (std::chrono::steady_clock::now() < deadline) {
          if (pos + chunk > triples.size()) pos = 0;
          StepStats s = worker.Step(so, &filter, triples.data() + pos, std::min(chunk, triples.size()), &*model, &adagrad);
          updates[w] += s.updates;
          pos += chunk;
        }
        clock_gettime(CLOCK_THREAD_CPUTIME_ID, &c1);
        cpu_seconds[w] = double(c1.tv_sec - c0.tv_sec) + 1e-9 * double(c1.tv_nsec - c0.tv_nsec);
      });
    }
    for (auto& t : pool) t.join();
    const double elapsed =
        std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
    uint64_t total = 0;
    double cpu = 0;
    for (uint32_t w = 0; w < threads; ++w) {
      total += updates[w];
      cpu += cpu_seconds[w];
    }
    const double per_thread = static_cast<double>(total) / elapsed / threads;
    // Per CPU-second of the workers: what a thread does when it has a core
    // to itself (the wall-clock figure drops when other processes compete).
    const double per_cpu_second = cpu > 0 ? static_cast<double>(total) / cpu : 0;
    out["threads_" + std::to_string(threads)] = {{"updates_per_second_per_thread", per_thread},
                                                 {"updates_per_second", per_thread * threads},
                                                 {"updates_per_cpu_second", per_cpu_second},
                                                 {"cpu_share", cpu / elapsed / threads}};
    if (!json) {
      std::printf("threads %u: %.3f M updates/s/thread (wall), %.3f M updates/s total, %.3f M "
                  "updates per CPU-second (the workers had %.0f%% of their cores)\n",
                  threads, per_thread / 1e6, per_thread * threads / 1e6, per_cpu_second / 1e6,
                  100 * cpu / elapsed / threads);
    }
  }
  if (json) std::printf("%s\n", out.dump().c_str());
  return 0;
}
