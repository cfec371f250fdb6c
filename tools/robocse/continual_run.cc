#include "continual_run.h"

#include <unistd.h>

#include <algorithm>
#include <filesystem>

namespace robocse::cli {

TempStore::~TempStore() {
  store.reset();
  if (!keep && !dir.empty()) {
    std::error_code ec;
    std::filesystem::remove_all(dir, ec);
  }
}

Result<std::unique_ptr<TempStore>> MakeTempStore(std::string_view prefix, bool keep) {
  std::string tmpl =
      (std::filesystem::temp_directory_path() / ("robocse-" + std::string(prefix) + "-XXXXXX")).string();
  if (mkdtemp(tmpl.data()) == nullptr) return Status::IOError("cannot create a temporary folder " + tmpl);
  auto ts = std::make_unique<TempStore>();
  ts->dir = tmpl;
  ts->keep = keep;
  ROBOCSE_ASSIGN_OR_RETURN(ts->store, Store::Open(ts->dir + "/db", StoreOptions{}));
  return ts;
}

OnlineTrainer::PublishFn Publisher::Fn() {
  return [this](std::shared_ptr<const Snapshot> s) -> Result<uint64_t> {
    const uint64_t v = ++version;
    std::shared_ptr<const Snapshot> snap = s;
    if (s->meta().version != v) {
      SnapshotMeta meta = s->meta();
      meta.version = v;
      snap = std::make_shared<const Snapshot>(meta, s->entities(), s->relations(), s->model());
    }
    ROBOCSE_RETURN_IF_ERROR(store->PutSnapshot(v, EncodeSnapshot(*snap), snap->meta().trained_through_seq));
    latest = std::move(snap);
    return v;
  };
}

Status ObserveTriples(Store* store, const Vocabulary& entities, const Vocabulary& relations,
                      std::span<const Triple> triples, size_t batch_size, const std::string& batch_prefix) {
  ObserveBatch batch;
  batch.source = "experiment";
  size_t k = 0;
  for (size_t i = 0; i < triples.size(); i += batch_size) {
    batch.triples.clear();
    for (size_t j = i; j < std::min(triples.size(), i + batch_size); ++j) {
      const Triple& x = triples[j];
      batch.triples.push_back(TripleNames(x, entities, relations));
    }
    batch.batch_id = batch_prefix + "-b" + std::to_string(k++);
    ROBOCSE_ASSIGN_OR_RETURN(ObserveResult r, store->Observe(batch));
    (void)r;
  }
  return Status::OK();
}

std::vector<std::string> SplitComma(const std::string& s) {
  std::vector<std::string> out;
  size_t p = 0;
  while (p <= s.size()) {
    size_t q = s.find(',', p);
    if (q == std::string::npos) q = s.size();
    if (q > p) out.push_back(s.substr(p, q - p));
    p = q + 1;
  }
  return out;
}

}  // namespace robocse::cli
