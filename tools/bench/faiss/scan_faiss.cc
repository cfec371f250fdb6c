// bench_scan_faiss: the entity scan robocsed runs (robocse/scan.h: an exact
// top-k from an 8-bit scan with error bounds) beside faiss on the same
// table and queries, one thread, in this process.
//
//   bench_scan_faiss [--entities 15000,100000] [--dim 200] [--k 10] [--seconds 1]
//
// faiss (Debian's libfaiss-dev) has no error bound for its quantized
// indexes, so only IndexFlatIP could give exact answers, and its float
// sums differ in the last bits from the served scores; it is timed here as
// the alternative the scan was weighed against. Built only when faiss is
// installed (apt-get install libfaiss-dev).
#include <faiss/IndexFlat.h>
#include <faiss/IndexScalarQuantizer.h>

#include <CLI/CLI.hpp>
#include <algorithm>
#include <chrono>
#include <cstdio>
#include <random>
#include <span>
#include <vector>

#include "robocse/model.h"
#include "robocse/scan.h"

namespace {

using namespace robocse;
using Clock = std::chrono::steady_clock;

// The best per-query time of fn over many runs within `seconds`.
template <typename F>
double BestUs(double seconds, size_t queries, F&& fn) {
  double best = 1e30;
  const auto deadline = Clock::now() + std::chrono::duration_cast<Clock::duration>(std::chrono::duration<double>(seconds));
  for (int i = 0; i < 3 || Clock::now() < deadline; ++i) {
    const auto t0 = Clock::now();
    fn();
    best = std::min(best, std::chrono::duration<double, std::micro>(Clock::now() - t0).count() / queries);
  }
  return best;
}

}  // namespace

int main(int argc, char** argv) {
  CLI::App app("robocsed's compact scan beside faiss, one thread");
  std::vector<long> sizes = {15000, 100000};
  uint32_t dim = 200, k = 10;
  double seconds = 1;
  app.add_option("--entities", sizes, "Entity counts")->delimiter(',')->capture_default_str();
  app.add_option("--dim", dim, "Dimension")->capture_default_str();
  app.add_option("--k", k, "Answers a query")->capture_default_str();
  app.add_option("--seconds", seconds, "Time per figure")->capture_default_str();
  CLI11_PARSE(app, argc, argv);
  faiss::ScalarQuantizer::QuantizerType sq8 = faiss::ScalarQuantizer::QT_8bit;
  std::printf("one thread, d = %u, k = %u, per query (us, best of many)\n", dim, k);
  std::printf("%9s %6s %12s %12s %12s\n", "entities", "batch", "robocse", "faiss_flat", "faiss_sq8");
  for (long n : sizes) {
    ModelOptions mo;
    mo.dim = dim;
    mo.init_scale = 0.1f;
    Result<Model> m = Model::Create(mo, static_cast<size_t>(n), 100, 1);
    if (!m.ok()) return 1;
    const CompactTable table = CompactTable::Build(*m);
    faiss::IndexFlatIP flat(static_cast<int>(dim));
    flat.add(n, m->entity_table());
    faiss::IndexScalarQuantizer sq(static_cast<int>(dim), sq8, faiss::METRIC_INNER_PRODUCT);
    sq.train(n, m->entity_table());
    sq.add(n, m->entity_table());
    std::mt19937_64 rng(3);
    for (size_t batch : {size_t{1}, size_t{16}}) {
      std::vector<EntityQuery> qs(batch);
      std::vector<EntityAnswer> answers(batch);
      std::vector<float> vectors(batch * dim);
      for (size_t i = 0; i < batch; ++i) {
        qs[i].h = static_cast<EntityId>(rng() % static_cast<uint64_t>(n));
        qs[i].r = static_cast<RelationId>(rng() % 100);
        qs[i].k = k;
        m->TailQueryVector(qs[i].h, qs[i].r, vectors.data() + i * dim);
      }
      std::vector<float> distances(batch * k);
      std::vector<faiss::Index::idx_t> labels(batch * k);
      const double ours = BestUs(seconds, batch, [&] { AnswerEntityQueries(*m, table, qs, answers); });
      const double f = BestUs(seconds, batch, [&] {
        flat.search(static_cast<faiss::Index::idx_t>(batch), vectors.data(), k, distances.data(), labels.data());
      });
      const double s = BestUs(seconds, batch, [&] {
        sq.search(static_cast<faiss::Index::idx_t>(batch), vectors.data(), k, distances.data(), labels.data());
      });
      std::printf("%9ld %6zu %12.1f %12.1f %12.1f\n", n, batch, ours, f, s);
    }
  }
  return 0;
}
