// The filtered question of a calibration probe (robocse/online.h).
#pragma once

#include <algorithm>
#include <cmath>
#include <cstddef>
#include <cstdint>
#include <limits>
#include <utility>
#include <vector>

namespace robocse {

// The filtered question of a fresh observation's query (robocse/eval.h
// FitCalibration): `scores` are every candidate's, `answer` the observed
// one. The other candidates known to the store are removed among the 256
// best (the ones that hold the softmax's mass), and the top-1 of what is
// left is found walking down from the best to the first candidate the store
// does not know, or to the answer: the store is asked about a bounded number
// of candidates however badly the answer ranks. Returns that top-1 score and
// whether it is the answer (a tie with the answer counts as it).
template <typename Known>
std::pair<float, bool> FilteredQuestion(std::vector<float>* scores, uint32_t answer, Known known) {
  constexpr size_t kChecked = 256;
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
  const size_t checked = std::min(kChecked, order.size());
  std::partial_sort(order.begin(), order.begin() + static_cast<std::ptrdiff_t>(checked), order.end(), better);
  const float gone = -std::numeric_limits<float>::infinity();
  bool found = false;  // an unknown candidate above the answer
  float top = at;
  for (size_t i = 0; i < checked; ++i) {
    const uint32_t e = order[i];
    if (known(e)) {
      s[e] = gone;
    } else if (!found && !std::isnan(s[e])) {
      found = true;
      top = std::max(top, s[e]);
    }
  }
  if (!found && checked < order.size() && key(order[checked - 1]) > at) {
    // Every one of the best is known and the answer ranks below them: walk
    // on down, best first, to the first unknown candidate above the answer.
    auto rest = std::partition(order.begin() + static_cast<std::ptrdiff_t>(checked), order.end(),
                               [&](uint32_t e) { return key(e) > at; });
    std::sort(order.begin() + static_cast<std::ptrdiff_t>(checked), rest, better);
    for (auto it = order.begin() + static_cast<std::ptrdiff_t>(checked); it != rest; ++it) {
      if (!known(*it)) {
        top = std::max(top, s[*it]);
        break;
      }
    }
  }
  std::erase(s, gone);
  return {top, !(top > at)};
}

}  // namespace robocse
