// bench_snapshot_memory: the memory a served snapshot really takes, measured
// by the allocator (glibc mallinfo2: bytes in use in every arena plus
// mmapped chunks) and by the kernel (VmRSS), against the design's formula
// (|E| + |R|) x d x 4 bytes.
//
//   bench_snapshot_memory [--entities 117,15000,100000] [--relations 15]
//                         [--dim 200] [--name-bytes 20] [--retain 5] [--json]
//
// For each graph size, in this process, over a real Store in a temp folder
// and a real Service:
//   snapshot   a Snapshot built as the online trainer builds one (copies of
//              the live model and vocabularies), measured alone; its
//              parameters and its vocabularies are also measured apart;
//   publish    the growth of the process from before that snapshot was built
//              to after Service::Publish persisted and served it and the
//              trainer's reference was dropped (the registry holds it; the
//              store's memtable holds the persisted copy until it is
//              flushed), and the peak during the publish (VmHWM);
//   window     after --retain publishes, the growth per retained version;
//   decoded    a snapshot decoded from the bytes persisted in the store, as
//              a restarted daemon loads it (Publisher::Open).
// The ratio against the formula is the figure the design bounds (<= 1.35,
// the served snapshot including the compact copy of its entity table that
// queries scan first, robocse/scan.h).
// It also prints the mean time of one Service::Publish (encoding, the
// synced write into the store, the swap), which the trainer pays at every
// publish.
#include <malloc.h>
#include <unistd.h>

#include <spdlog/spdlog.h>

#include <CLI/CLI.hpp>
#include <chrono>
#include <cstdlib>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <memory>
#include <nlohmann/json.hpp>
#include <string>
#include <thread>
#include <vector>

#include "robocse/model.h"
#include "robocse/server.h"
#include "robocse/snapshot.h"
#include "robocse/store.h"
#include "robocse/triples.h"

namespace {

using namespace robocse;

FILE* g_text = stdout;

void Fail(const std::string& what) {
  std::fprintf(stderr, "bench_snapshot_memory: %s\n", what.c_str());
  std::exit(1);
}

// Heap bytes in use: small and large chunks in every arena plus mmapped
// chunks, after returning free memory to the system so that the figure is
// what stays allocated.
int64_t HeapInUse() {
  ::malloc_trim(0);
  const struct mallinfo2 mi = ::mallinfo2();
  return static_cast<int64_t>(mi.uordblks + mi.hblkhd);
}

// HeapInUse() once it stops changing (RocksDB flushes memtables in the
// background after a publish): sampled every 50 ms until two samples agree
// within 64 KiB, for at most 5 s.
int64_t SettledHeapInUse() {
  int64_t last = HeapInUse();
  for (int i = 0; i < 100; ++i) {
    std::this_thread::sleep_for(std::chrono::milliseconds(50));
    const int64_t now = HeapInUse();
    if (std::llabs(now - last) < (64 << 10)) return now;
    last = now;
  }
  return last;
}

// VmRSS and VmHWM of this process, in bytes.
void SelfMemory(int64_t* rss, int64_t* hwm) {
  *rss = *hwm = 0;
  std::ifstream in("/proc/self/status");
  std::string line;
  while (std::getline(in, line)) {
    long long kb = 0;
    if (std::sscanf(line.c_str(), "VmRSS: %lld kB", &kb) == 1) *rss = kb * 1024;
    if (std::sscanf(line.c_str(), "VmHWM: %lld kB", &kb) == 1) *hwm = kb * 1024;
  }
}

// Resets VmHWM to the current RSS (Linux >= 4.0); false when refused.
bool ResetPeak() {
  std::ofstream out("/proc/self/clear_refs");
  out << "5";
  return static_cast<bool>(out.flush());
}

std::string Name(const char* prefix, size_t i, size_t bytes) {
  std::string s = std::string(prefix) + std::to_string(i);
  if (s.size() < bytes) s.append(bytes - s.size(), 'x');
  return s;
}

struct Row {
  size_t entities = 0, relations = 0;
  uint32_t dim = 0;
  int64_t formula = 0;
  int64_t params = 0, vocab = 0, snapshot = 0, snapshot_rss = 0;
  int64_t memory_bytes_estimate = 0;  // Snapshot::MemoryBytes()
  int64_t publish_growth = 0, publish_rss_growth = 0, publish_peak = 0;
  int64_t window_per_version = 0;
  int64_t decoded = 0;
  int64_t file_bytes = 0;
  size_t retain = 0;
  size_t name_bytes = 0;
  double publish_s = 0;  // mean time of one Service::Publish (encode, synced write, swap)
};

Row Measure(size_t ne, size_t nr, uint32_t dim, size_t name_bytes, size_t retain, const std::string& dir) {
  Row row;
  row.entities = ne;
  row.relations = nr;
  row.dim = dim;
  row.retain = retain;
  row.name_bytes = name_bytes;
  row.formula = static_cast<int64_t>((ne + nr) * dim * 4);

  std::filesystem::remove_all(dir);
  Result<std::unique_ptr<Store>> store = Store::Open(dir, StoreOptions{});
  if (!store.ok()) Fail(store.status().ToString());
  ServiceOptions so;
  so.publishing.retention.retain = retain;
  Result<std::unique_ptr<Service>> service = Service::Open(store->get(), so);
  if (!service.ok()) Fail(service.status().ToString());

  // The trainer's live state: not part of any snapshot.
  Vocabulary entities, relations;
  for (size_t i = 0; i < ne; ++i) entities.Add(Name("e", i, name_bytes));
  for (size_t i = 0; i < nr; ++i) relations.Add(Name("r", i, name_bytes));
  ModelOptions mo;
  mo.dim = dim;
  Result<Model> live = Model::Create(mo, ne, nr, 1);
  if (!live.ok()) Fail(live.status().ToString());

  uint64_t version = 0;
  auto build = [&] {
    SnapshotMeta meta;
    meta.version = ++version;  // what Service::Publish will give it: no re-copy there
    meta.created_unix_ms = 1;
    meta.hyperparameters["trainer"] = std::string("online");
    meta.hyperparameters["lr"] = 0.1;
    return std::make_shared<const Snapshot>(std::move(meta), entities, relations, *live);
  };

  // Parameters and vocabularies apart, then one Snapshot, then one decoded
  // from its file bytes: all before anything is published, so that no
  // RocksDB flush runs in the background meanwhile.
  {
    const int64_t before = HeapInUse();
    auto copy = std::make_unique<Model>(*live);
    row.params = HeapInUse() - before;
  }
  {
    const int64_t before = HeapInUse();
    auto e = std::make_unique<Vocabulary>(entities);
    auto r = std::make_unique<Vocabulary>(relations);
    row.vocab = HeapInUse() - before;
  }
  {
    int64_t rss0 = 0, rss1 = 0, hwm = 0;
    const int64_t before = HeapInUse();
    SelfMemory(&rss0, &hwm);
    std::shared_ptr<const Snapshot> snap = build();
    // As served: with the compact table queries scan (robocse/scan.h),
    // which publishing builds.
    (void)snap->compact();
    row.snapshot = HeapInUse() - before;
    SelfMemory(&rss1, &hwm);
    row.snapshot_rss = rss1 - rss0;
    row.memory_bytes_estimate = static_cast<int64_t>(snap->MemoryBytes());
    std::string bytes = EncodeSnapshot(*snap);
    row.file_bytes = static_cast<int64_t>(bytes.size());
    snap.reset();
    const int64_t with_bytes = HeapInUse();
    Result<std::shared_ptr<const Snapshot>> d = DecodeSnapshot(bytes);
    if (!d.ok()) Fail(d.status().ToString());
    row.decoded = HeapInUse() - with_bytes;
  }
  version = 0;

  // Publication: from before the snapshot is built to after the Service
  // persisted and served it and the trainer dropped its reference.
  const int64_t h0 = SettledHeapInUse();
  int64_t rss0 = 0, hwm = 0;
  SelfMemory(&rss0, &hwm);
  std::shared_ptr<const Snapshot> snap = build();
  const bool peak_ok = ResetPeak();
  int64_t rss_before_publish = 0;
  SelfMemory(&rss_before_publish, &hwm);
  auto tp = std::chrono::steady_clock::now();
  Result<uint64_t> v = (*service)->publisher()->Publish(snap);
  if (!v.ok()) Fail(v.status().ToString());
  double publish_total = std::chrono::duration<double>(std::chrono::steady_clock::now() - tp).count();
  snap.reset();
  int64_t rss_after = 0, hwm_publish = 0;
  SelfMemory(&rss_after, &hwm_publish);
  row.publish_peak = peak_ok ? hwm_publish - rss_before_publish : -1;
  row.publish_growth = SettledHeapInUse() - h0;
  SelfMemory(&rss_after, &hwm);
  row.publish_rss_growth = rss_after - rss0;

  // The retained window: `retain` versions in all.
  for (size_t i = 1; i < retain; ++i) {
    std::shared_ptr<const Snapshot> next = build();
    tp = std::chrono::steady_clock::now();
    Result<uint64_t> vi = (*service)->publisher()->Publish(std::move(next));
    if (!vi.ok()) Fail(vi.status().ToString());
    publish_total += std::chrono::duration<double>(std::chrono::steady_clock::now() - tp).count();
  }
  row.publish_s = publish_total / static_cast<double>(retain);
  row.window_per_version = (SettledHeapInUse() - h0) / static_cast<int64_t>(retain);
  service->reset();
  store->reset();
  std::filesystem::remove_all(dir);
  return row;
}

double Ratio(int64_t a, int64_t b) { return b > 0 ? static_cast<double>(a) / static_cast<double>(b) : 0; }

}  // namespace

int main(int argc, char** argv) {
  CLI::App app("Measured memory of a served snapshot against (|E|+|R|) x d x 4 bytes");
  std::vector<long> entity_counts = {117, 15000, 100000}, name_lengths = {12, 24};
  std::string dir;
  size_t relations = 15, retain = 5;
  uint32_t dim = 200;
  bool json = false;
  app.add_option("--entities", entity_counts, "Entity counts, comma separated")->delimiter(',')->capture_default_str();
  app.add_option("--relations", relations, "Relations")->check(CLI::Range(1, 100000))->capture_default_str();
  app.add_option("--dim", dim, "Embedding dimension d")->check(CLI::Range(2, 8192))->capture_default_str();
  app.add_option("--name-bytes", name_lengths,
                 "Lengths of the entity and relation names, comma separated, one table row each (the shared "
                 "datasets' entity names average 8-18 bytes)")
      ->delimiter(',')
      ->capture_default_str();
  app.add_option("--retain", retain, "Versions the Service retains (the daemon's --retain)")
      ->check(CLI::Range(1, 100))
      ->capture_default_str();
  app.add_option("--dir", dir, "Scratch folder for the store (default: the temp folder)");
  app.add_flag("--json", json, "Print one JSON object on stdout (the text goes to stderr)");
  CLI11_PARSE(app, argc, argv);
  if (json) g_text = stderr;
  // The Service logs to stdout; keep stdout for the results.
  spdlog::set_level(spdlog::level::warn);
  if (dim % 2 != 0) Fail("--dim must be even for ANALOGY");
  if (dir.empty()) {
    dir = (std::filesystem::temp_directory_path() / ("robocse_bench_snapshot_memory_" + std::to_string(::getpid())))
              .string();
  }

  std::vector<Row> rows;
  for (long nb : name_lengths) {
    if (nb <= 0 || nb > 1024) Fail("name lengths must be in 1..1024");
    for (long n : entity_counts) {
      if (n <= 0) Fail("entity counts must be positive");
      std::fprintf(stderr, "measuring %ld entities, %zu relations, d = %u, names of %ld bytes\n", n, relations, dim, nb);
      rows.push_back(Measure(static_cast<size_t>(n), relations, dim, static_cast<size_t>(nb), retain, dir));
    }
  }

  FILE* f = g_text;
  std::fprintf(f, "bench_snapshot_memory: d = %u, %zu relations, heap = mallinfo2 uordblks + hblkhd, bytes\n", dim,
               relations);
  std::fprintf(f, "%5s %9s %12s | %12s %12s %12s %7s | %12s %7s | %12s %7s %12s | %12s %7s | %12s %7s\n", "name", "entities",
               "formula", "params", "vocab", "snapshot", "ratio", "snap rss", "ratio", "publish", "ratio", "peak",
               "per version", "ratio", "decoded", "ratio");
  for (const Row& r : rows) {
    std::fprintf(f, "%5zu %9zu %12lld | %12lld %12lld %12lld %7.3f | %12lld %7.3f | %12lld %7.3f %12lld | %12lld %7.3f | %12lld %7.3f\n",
                 r.name_bytes, r.entities, static_cast<long long>(r.formula), static_cast<long long>(r.params),
                 static_cast<long long>(r.vocab), static_cast<long long>(r.snapshot), Ratio(r.snapshot, r.formula),
                 static_cast<long long>(r.snapshot_rss), Ratio(r.snapshot_rss, r.formula),
                 static_cast<long long>(r.publish_growth), Ratio(r.publish_growth, r.formula),
                 static_cast<long long>(r.publish_peak), static_cast<long long>(r.window_per_version),
                 Ratio(r.window_per_version, r.formula), static_cast<long long>(r.decoded), Ratio(r.decoded, r.formula));
  }
  std::fprintf(f, "columns: name = bytes per name; params = a copy of the model; vocab = copies of both vocabularies; snapshot = one Snapshot as\n"
                  "  the trainer builds it (heap; snap rss = the same by VmRSS); publish = growth from before building it to\n"
                  "  after Service::Publish (registry + store memtable); peak = VmHWM during Publish above the RSS before it;\n"
                  "  per version = growth with %zu versions retained / %zu; decoded = one snapshot decoded from the store.\n",
               retain, retain);
  bool met = true;
  for (const Row& r : rows) {
    std::fprintf(f, "  %zu entities, names of %zu bytes: one Service::Publish takes %.1f ms (encode, synced write of %lld bytes, swap)\n",
                 r.entities, r.name_bytes, r.publish_s * 1000, static_cast<long long>(r.file_bytes));
  }
  for (const Row& r : rows) {
    const double ratio = Ratio(r.snapshot, r.formula);
    met = met && ratio <= 1.35;
    std::fprintf(f, "  %zu entities, names of %zu bytes: snapshot / formula = %.3f [target <= 1.35: %s]; daemon's model_bytes estimate %lld (%.3f of measured)\n",
                 r.entities, r.name_bytes, ratio, ratio <= 1.35 ? "met" : "MISSED", static_cast<long long>(r.memory_bytes_estimate),
                 Ratio(r.memory_bytes_estimate, r.snapshot));
  }
  if (json) {
    nlohmann::json j = {{"bench", "snapshot_memory"}, {"dim", dim}, {"relations", relations},
                        {"retain", retain}, {"met", met}};
    nlohmann::json arr = nlohmann::json::array();
    for (const Row& r : rows) {
      arr.push_back({{"entities", r.entities},
                     {"name_bytes", r.name_bytes},
                     {"relations", r.relations},
                     {"formula_bytes", r.formula},
                     {"params_bytes", r.params},
                     {"vocab_bytes", r.vocab},
                     {"snapshot_bytes", r.snapshot},
                     {"snapshot_ratio", Ratio(r.snapshot, r.formula)},
                     {"snapshot_rss_bytes", r.snapshot_rss},
                     {"snapshot_rss_ratio", Ratio(r.snapshot_rss, r.formula)},
                     {"memory_bytes_estimate", r.memory_bytes_estimate},
                     {"publish_growth_bytes", r.publish_growth},
                     {"publish_ratio", Ratio(r.publish_growth, r.formula)},
                     {"publish_rss_growth_bytes", r.publish_rss_growth},
                     {"publish_peak_bytes", r.publish_peak},
                     {"window_bytes_per_version", r.window_per_version},
                     {"window_ratio", Ratio(r.window_per_version, r.formula)},
                     {"decoded_bytes", r.decoded},
                     {"decoded_ratio", Ratio(r.decoded, r.formula)},
                     {"file_bytes", r.file_bytes},
                     {"publish_s", r.publish_s}});
    }
    j["rows"] = arr;
    std::printf("%s\n", j.dump(2).c_str());
  }
  return 0;
}
