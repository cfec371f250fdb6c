// Command-line flags over TrainOptions whose values come from a named
// recipe (--recipe) unless they are given: shared by `robocse train` and
// the paper experiments.
#pragma once

#include <CLI/CLI.hpp>
#include <functional>
#include <string>
#include <utility>
#include <vector>

#include "robocse/train.h"

namespace robocse::cli {

class RecipeFlags {
 public:
  // `target` is filled by the flags; it must outlive this object.
  explicit RecipeFlags(TrainOptions* target) : target_(target) {}

  // An option bound to the field of *target that `get` returns; when the
  // option is not given, Apply takes the field from the recipe. --help
  // shows the value *target holds when the option is added.
  template <typename Get>
  CLI::Option* Add(CLI::App& app, const std::string& name, Get get, const std::string& help) {
    CLI::Option* opt = app.add_option(name, get(*target_), help)->capture_default_str();
    from_recipe_.emplace_back(opt, [this, get](const TrainOptions& recipe) {
      TrainOptions copy = recipe;
      get(*target_) = get(copy);
    });
    return opt;
  }

  // Every field whose option was not given takes `recipe`'s value.
  void Apply(const TrainOptions& recipe) {
    for (auto& [option, take] : from_recipe_) {
      if (option->count() == 0) take(recipe);
    }
  }

 private:
  TrainOptions* const target_;
  std::vector<std::pair<CLI::Option*, std::function<void(const TrainOptions&)>>> from_recipe_;
};

}  // namespace robocse::cli
