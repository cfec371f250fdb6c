// `robocse import --db DIR --tsv F [--env E]`: bulk import of a
// tab-separated triple file into the store, with progress on stderr.
//
// Lines are `head<TAB>relation<TAB>tail[<TAB>env]` (blank lines and '#'
// comments skipped, a trailing '\r' dropped); a 4th column overrides --env
// for its line. Each batch is sent with source --source and a batch_id made
// of the file's path and the batch's first line, so re-running an import
// (after a crash, or after fixing a bad line) stores nothing twice.
#include <chrono>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <memory>
#include <string>

#include "robocse/command.h"
#include "robocse/store.h"

namespace {

struct ImportOptions {
  std::string db;
  std::string tsv;
  std::string env;
  std::string source = "import";
  size_t batch = 10000;
};

std::string Hex64(uint64_t v) {
  char b[17];
  std::snprintf(b, sizeof b, "%016llx", static_cast<unsigned long long>(v));
  return b;
}

uint64_t Fnv1a(std::string_view s) {
  uint64_t h = 0xcbf29ce484222325ull;
  for (unsigned char c : s) h = (h ^ c) * 0x100000001b3ull;
  return h;
}

int RunImport(const ImportOptions& o) {
  using robocse::cli::kExitFailure;
  std::ifstream in(o.tsv, std::ios::binary);
  if (!in) {
    std::fprintf(stderr, "robocse import: cannot read %s\n", o.tsv.c_str());
    return kExitFailure;
  }
  if (!o.env.empty()) {
    if (auto s = robocse::ValidateName(o.env); !s.ok()) {
      std::fprintf(stderr, "robocse import: --env: %s\n", s.ToString().c_str());
      return robocse::cli::kExitUsage;
    }
  }
  std::error_code ec;
  const std::string abs = std::filesystem::absolute(o.tsv, ec).lexically_normal().string();
  const std::string id_prefix = Hex64(Fnv1a(abs)) + "#";
  auto opened = robocse::Store::Open(o.db, robocse::StoreOptions{});
  if (!opened.ok()) {
    std::fprintf(stderr, "robocse import: %s\n", opened.status().ToString().c_str());
    return kExitFailure;
  }
  auto store = std::move(opened).value();
  const auto t0 = std::chrono::steady_clock::now();
  auto last_report = t0;
  uint64_t lines = 0, stored = 0, duplicate = 0;
  robocse::ObserveBatch batch;
  size_t batch_first_line = 0;

  auto flush = [&]() -> bool {
    if (batch.triples.empty()) return true;
    batch.source = o.source;
    batch.batch_id = id_prefix + std::to_string(batch_first_line);
    auto r = store->Observe(batch);
    if (!r.ok()) {
      std::fprintf(stderr, "robocse import: %s: batch from line %zu: %s\n", o.tsv.c_str(), batch_first_line,
                   r.status().ToString().c_str());
      return false;
    }
    (r->duplicate ? duplicate : stored) += r->accepted;
    batch.triples.clear();
    return true;
  };

  std::string line;
  size_t line_no = 0;
  while (std::getline(in, line)) {
    ++line_no;
    if (!line.empty() && line.back() == '\r') line.pop_back();
    if (line.empty() || line[0] == '#') continue;
    std::string f[4];
    size_t n = 0, pos = 0;
    for (; n < 4; ++n) {
      size_t tab = line.find('\t', pos);
      f[n] = line.substr(pos, tab == std::string::npos ? std::string::npos : tab - pos);
      if (tab == std::string::npos) {
        ++n;
        break;
      }
      pos = tab + 1;
      if (n == 3) {
        n = 5;  // a 5th column
        break;
      }
    }
    if (n != 3 && n != 4) {
      std::fprintf(stderr, "robocse import: %s:%zu: expected 3 or 4 tab-separated columns\n", o.tsv.c_str(), line_no);
      flush();
      return kExitFailure;
    }
    for (size_t i = 0; i < n; ++i) {
      if (auto s = robocse::ValidateName(f[i]); !s.ok()) {
        std::fprintf(stderr, "robocse import: %s:%zu: column %zu: %s (lines before it were imported; "
                     "re-running after a fix stores nothing twice)\n",
                     o.tsv.c_str(), line_no, i + 1, s.message().c_str());
        flush();
        return kExitFailure;
      }
    }
    const std::string& env = n == 4 ? f[3] : o.env;
    if (!batch.triples.empty() && (env != batch.env || batch.triples.size() >= o.batch)) {
      if (!flush()) return kExitFailure;
    }
    if (batch.triples.empty()) {
      batch.env = env;
      batch_first_line = line_no;
    }
    batch.triples.push_back({std::move(f[0]), std::move(f[1]), std::move(f[2])});
    ++lines;
    const auto now = std::chrono::steady_clock::now();
    if (now - last_report > std::chrono::seconds(1)) {
      last_report = now;
      const double s = std::chrono::duration<double>(now - t0).count();
      std::fprintf(stderr, "import: %llu lines read, %llu observations stored (%.0f/s)\n",
                   static_cast<unsigned long long>(lines), static_cast<unsigned long long>(stored), stored / s);
    }
  }
  if (in.bad()) {
    std::fprintf(stderr, "robocse import: read error in %s\n", o.tsv.c_str());
    flush();
    return kExitFailure;
  }
  if (!flush()) return kExitFailure;
  const double s = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  std::fprintf(stderr, "import: %llu lines read, %llu observations stored in %.2f s\n",
               static_cast<unsigned long long>(lines), static_cast<unsigned long long>(stored), s);
  std::printf("imported %llu observations from %s (%llu already stored), store: %zu entities, %zu relations, "
              "last seq %llu\n",
              static_cast<unsigned long long>(stored), o.tsv.c_str(), static_cast<unsigned long long>(duplicate),
              store->num_entities(), store->num_relations(), static_cast<unsigned long long>(store->last_seq()));
  return robocse::cli::kExitOk;
}

robocse::cli::Command reg("import", "Bulk-import a tab-separated triple file into a store", [](CLI::App& app) {
  auto o = std::make_shared<ImportOptions>();
  app.add_option("--db", o->db, "Store directory (created when missing)")->required();
  app.add_option("--tsv", o->tsv, "Triple file: head<TAB>relation<TAB>tail[<TAB>env]")->required();
  app.add_option("--env", o->env, "Environment of lines without a 4th column");
  app.add_option("--source", o->source, "Source recorded with the observations")->capture_default_str();
  app.add_option("--batch", o->batch, "Triples per synced batch")->capture_default_str()->check(CLI::Range(1, 100000));
  return [o] { return RunImport(*o); };
});

}  // namespace
