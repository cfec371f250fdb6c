// What the continual-learning experiments (`robocse experiment continual`,
// `robocse experiment lkge`) share: a real Store in a temporary folder,
// observations written into it through Store::Observe, and publishing as
// the daemon does it (every snapshot encoded and persisted in the store),
// so that an OnlineTrainer driven by RunUntilCaughtUp runs the daemon's own
// code path.
#pragma once

#include <chrono>
#include <cmath>
#include <cstdint>
#include <memory>
#include <span>
#include <string>
#include <string_view>
#include <vector>

#include "robocse/online.h"
#include "robocse/snapshot.h"
#include "robocse/status.h"
#include "robocse/store.h"
#include "robocse/triples.h"

namespace robocse::cli {

// A store in a fresh temporary folder, removed with it unless kept.
struct TempStore {
  std::string dir;
  std::unique_ptr<Store> store;
  bool keep = false;
  ~TempStore();
};

// `prefix` names the folder (robocse-PREFIX-XXXXXX in the temp directory).
Result<std::unique_ptr<TempStore>> MakeTempStore(std::string_view prefix, bool keep);

// Publishing as the daemon does it: the snapshot gets the next version, is
// encoded and persisted with Store::PutSnapshot, then kept as `latest`.
struct Publisher {
  Store* store = nullptr;
  std::shared_ptr<const Snapshot> latest;
  uint64_t version = 0;
  OnlineTrainer::PublishFn Fn();
};

// Observes `triples` (ids of `entities` and `relations`) by name in batches
// of `batch_size`, with batch ids PREFIX-b0, PREFIX-b1, ...
Status ObserveTriples(Store* store, const Vocabulary& entities, const Vocabulary& relations,
                      std::span<const Triple> triples, size_t batch_size, const std::string& batch_prefix);

// SGD updates and seconds inside SGD a trainer has spent, its initial pass
// included.
inline uint64_t UpdatesOf(const OnlineStats& s) { return s.initial_pass_updates + s.sgd_updates; }
inline double TrainSecondsOf(const OnlineStats& s) { return s.initial_pass_seconds + s.train_seconds; }

// Passes per fresh observation of the finetune method: `override` when
// given, else the replay method's passes per fresh observation counted
// with its replayed ones (fresh_passes x (1 + replay_ratio)), so both
// spend the same compute per new triple.
inline uint32_t FinetunePasses(const OnlineTrainerOptions& o, uint32_t override) {
  return override > 0 ? override : static_cast<uint32_t>(std::lround(o.fresh_passes * (1.0 + o.replay_ratio)));
}

// The non-empty comma-separated items of `s`, in order.
std::vector<std::string> SplitComma(const std::string& s);

inline double Seconds(std::chrono::steady_clock::time_point a, std::chrono::steady_clock::time_point b) {
  return std::chrono::duration<double>(b - a).count();
}

}  // namespace robocse::cli
