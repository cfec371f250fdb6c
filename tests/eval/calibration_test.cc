// FitCalibration on a trained model: the temperature is fitted on the
// filtered question (the held-out answer among the candidates not already
// known), so on its own held-out queries the filtered top-1 probability
// matches how often that top-1 is the held-out answer.
#include <catch2/catch.hpp>
#include <cmath>
#include <string>
#include <vector>

#include "robocse/eval.h"
#include "robocse/train.h"
#include "robocse/triples.h"

using namespace robocse;

TEST_CASE("calibration: a temperature fitted on held-out triples matches their filtered top-1 accuracy",
          "[eval]") {
  // robocse-thor-u is dense: most (h, r, ?) have several known answers, so
  // the unfiltered top-1 is a known true triple almost always while the
  // filtered one is the held-out answer about half the time. A temperature
  // fitted on the unfiltered question is far too sharp for the filtered one.
  const std::string dir = std::string(ROBOCSE_DATA_DIR) + "/robocse-thor-u";
  Vocabulary entities, relations;
  auto train = ReadTripleFile(dir + "/train.txt", &entities, &relations, UnknownNames::kAdd);
  REQUIRE(train.ok());
  auto valid = ReadTripleFile(dir + "/valid.txt", &entities, &relations, UnknownNames::kSkip);
  REQUIRE(valid.ok());
  KnownTriples known;
  known.Add(train->triples);
  known.Add(valid->triples);
  TrainOptions o = RecipeOptions(TrainRecipe::kDefault);
  o.epochs = 20;
  o.threads = 1;
  o.model.dim = 32;
  auto result = TrainOffline(train->triples, {}, nullptr, entities.size(), relations.size(), o);
  REQUIRE(result.ok());

  const Calibration c = FitCalibration(result->model, valid->triples, known);
  CHECK(c.fitted_queries == 2 * valid->triples.size());
  CHECK(c.temperature > 0);
  auto report = EvaluateCalibration(result->model, c, valid->triples, known);
  REQUIRE(report.ok());
  INFO("filtered mean p " << report->filtered_mean_probability << " accuracy " << report->filtered_accuracy
                          << " served accuracy " << report->accuracy << " T " << c.temperature);
  // The two questions differ on this graph (else the check below is empty).
  CHECK(report->accuracy - report->filtered_accuracy > 0.2);
  CHECK(std::fabs(report->filtered_mean_probability - report->filtered_accuracy) < 0.05);
  CHECK(report->filtered_ece < 0.12);

  // The sampling-noise floor: the mean absolute deviation of each bin's
  // binomial accuracy, about sqrt(2 / pi) sqrt(p (1 - p) / n_b) for bins
  // that are not tiny.
  double approx = 0;
  for (const CalibrationBin& b : report->filtered_bins) {
    const double p = b.mean_probability, nb = static_cast<double>(b.count);
    if (nb > 0) approx += nb / report->queries * std::sqrt(2 / M_PI) * std::sqrt(p * (1 - p) / nb);
  }
  INFO("floor " << report->filtered_ece_floor << " normal approximation " << approx);
  CHECK(report->filtered_ece_floor > 0);
  CHECK(report->filtered_ece_floor == Approx(approx).epsilon(0.3));
  CHECK(report->ece_floor > 0);
}
