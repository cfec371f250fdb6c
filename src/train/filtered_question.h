// The filtered question of a calibration probe (robocse/online.h).
#pragma once

#include <algorithm>
#include <cmath>
#include <cstddef>
#include <cstdint>
#include <limits>
#include <optional>
#include <utility>
#include <vector>

namespace robocse {

// The filtered question of a fresh observation's query (robocse/eval.h
// FitCalibration): `scores` are every candidate's, `answer` the observed
// one. The other candidates known to the store are removed among the 256
// best (the ones that hold the softmax's mass), and the top-1 of what is
// left is found walking down from the best to the first candidate the store
// does not know, or to the answer. Returns that top-1 score and whether it
// is the answer (a tie with the answer counts as it); nullopt, with the
// known among the 256 best removed all the same, when the walk meets more
// than kFilteredWalk known candidates below those 256 and above the answer
// (the question is then left out). The store is asked about at most
// 256 + kFilteredWalk candidates however badly the answer ranks.
inline constexpr size_t kFilteredChecked = 256;
inline constexpr size_t kFilteredWalk = 4096;

template <typename Known>
std::optional<std::pair<float, bool>> FilteredQuestion(std::vector<float>* scores, uint32_t answer, Known known) {
  std::vector<float>& s = *scores;
  const float at = s[answer];
  // NaN ranks last, as TopK ranks it.
  auto key = [&s](uint32_t e) { return std::isnan(s[e]) ? -std::numeric_limits<float>::infinity() : s[e]; };
  auto better = [&key](uint32_t a, uint32_t b) { return key(a) > key(b) || (key(a) == key(b) && a < b); };
  thread_local std::vector<uint32_t> order;
  order.clear();
  for (uint32_t e = 0; e < s.size(); ++e) {
    if (e != answer) order.push_back(e);
  }
  const auto checked = static_cast<std::ptrdiff_t>(std::min(kFilteredChecked, order.size()));
  std::partial_sort(order.begin(), order.begin() + checked, order.end(), better);
  // The lowest of the best, before the known among them are removed.
  const float cutoff = checked > 0 ? key(order[static_cast<size_t>(checked) - 1]) : at;
  const float gone = -std::numeric_limits<float>::infinity();
  bool found = false;  // an unknown candidate among the best
  float top = at;
  for (std::ptrdiff_t i = 0; i < checked; ++i) {
    const uint32_t e = order[static_cast<size_t>(i)];
    if (known(e)) {
      s[e] = gone;
    } else if (!found && !std::isnan(s[e])) {
      found = true;
      top = std::max(top, s[e]);
    }
  }
  bool decided = true;
  if (!found && checked < static_cast<std::ptrdiff_t>(order.size()) && cutoff > at) {
    // Every one of the best is known and the answer ranks below them: walk
    // on down, best first, to the first unknown candidate above the answer.
    const auto first = order.begin() + checked;
    const auto above = std::partition(first, order.end(), [&](uint32_t e) { return key(e) > at; });
    const auto walk = std::min<std::ptrdiff_t>(above - first, static_cast<std::ptrdiff_t>(kFilteredWalk));
    std::partial_sort(first, first + walk, above, better);
    decided = walk == above - first;  // all of them walked, unless one is unknown
    for (auto it = first; it != first + walk; ++it) {
      if (!known(*it)) {
        top = std::max(top, s[*it]);
        decided = true;
        break;
      }
    }
  }
  std::erase(s, gone);
  if (!decided) return std::nullopt;
  return std::pair<float, bool>{top, !(top > at)};
}

}  // namespace robocse
