// A Fenwick (binary indexed) tree over non-negative integer weights that can
// grow by appending, used to draw an index with probability weight/total in
// O(log n).
//
// Thread-safety: not synchronised; concurrent const use is safe.
#pragma once

#include <cassert>
#include <cstddef>
#include <cstdint>
#include <random>
#include <vector>

namespace robocse::store {

class WeightedSampler {
 public:
  size_t size() const { return tree_.size() - 1; }
  uint64_t total() const { return total_; }

  // Appends an element of weight w: index size()-1 afterwards.
  void Append(uint64_t w) {
    const size_t i = tree_.size();  // 1-based index of the new element
    const size_t low = i & (~i + 1);
    // tree_[i] covers (i - low, i]: w plus the elements (i - low, i - 1].
    tree_.push_back(w + Prefix(i - 1) - Prefix(i - low));
    total_ += w;
  }

  // Adds delta to the weight of element `index`.
  // REQUIRES: index < size()
  void Add(size_t index, uint64_t delta) {
    assert(index < size());
    for (size_t i = index + 1; i < tree_.size(); i += i & (~i + 1)) tree_[i] += delta;
    total_ += delta;
  }

  // Builds the tree over `weights` in O(n), replacing the contents.
  void Assign(const std::vector<uint64_t>& weights) {
    tree_.assign(weights.size() + 1, 0);
    total_ = 0;
    for (size_t i = 1; i < tree_.size(); ++i) {
      tree_[i] += weights[i - 1];
      total_ += weights[i - 1];
      const size_t j = i + (i & (~i + 1));
      if (j < tree_.size()) tree_[j] += tree_[i];
    }
  }

  // The element u falls in, where u counts weight from the first element.
  // REQUIRES: u < total()
  size_t Find(uint64_t u) const {
    assert(u < total_);
    size_t pos = 0;
    size_t step = 1;
    while (step * 2 <= size()) step *= 2;
    for (; step > 0; step /= 2) {
      if (pos + step <= size() && tree_[pos + step] <= u) {
        pos += step;
        u -= tree_[pos];
      }
    }
    return pos;  // 0-based index of the element
  }

  // REQUIRES: total() > 0
  size_t Sample(std::mt19937_64& rng) const {
    std::uniform_int_distribution<uint64_t> d(0, total_ - 1);
    return Find(d(rng));
  }

 private:
  // Sum of the first i elements.
  uint64_t Prefix(size_t i) const {
    uint64_t s = 0;
    for (; i > 0; i -= i & (~i + 1)) s += tree_[i];
    return s;
  }

  std::vector<uint64_t> tree_ = std::vector<uint64_t>(1, 0);  // 1-based
  uint64_t total_ = 0;
};

}  // namespace robocse::store
