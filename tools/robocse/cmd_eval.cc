// `robocse eval`: filtered ranking metrics of a model file on test triples.
#include <cstdio>
#include <fstream>
#include <nlohmann/json.hpp>
#include <memory>
#include <string>
#include <vector>

#include "robocse/command.h"
#include "robocse/eval.h"
#include "robocse/snapshot.h"
#include "robocse/triples.h"

namespace {

using namespace robocse;

struct EvalArgs {
  std::string model, test;
  std::vector<std::string> known;
  bool json = false;
  bool no_relations = false;
  bool calibration = false;
  std::string calibration_json;
  uint32_t threads = 1;
};

// The calibration figures as JSON: {"queries", "temperature", "ece",
// "mean_probability", "accuracy", "bins": [{"lo","hi","count",
// "mean_probability","accuracy"}], "filtered": {the same}}.
nlohmann::json CalibrationJson(const CalibrationReport& r, const Calibration& c) {
  auto bins = [](const std::vector<CalibrationBin>& b) {
    nlohmann::json out = nlohmann::json::array();
    for (size_t i = 0; i < b.size(); ++i) {
      out.push_back({{"lo", static_cast<double>(i) / b.size()},
                     {"hi", static_cast<double>(i + 1) / b.size()},
                     {"count", b[i].count},
                     {"mean_probability", b[i].mean_probability},
                     {"accuracy", b[i].accuracy}});
    }
    return out;
  };
  return {{"queries", r.queries},
          {"temperature", c.temperature},
          {"fitted_queries", c.fitted_queries},
          {"ece", r.ece},
          {"ece_floor", r.ece_floor},
          {"mean_probability", r.mean_probability},
          {"accuracy", r.accuracy},
          {"bins", bins(r.bins)},
          {"filtered",
           {{"ece", r.filtered_ece},
            {"ece_floor", r.filtered_ece_floor},
            {"mean_probability", r.filtered_mean_probability},
            {"accuracy", r.filtered_accuracy},
            {"bins", bins(r.filtered_bins)}}}};
}

int Fail(const Status& s) {
  std::fprintf(stderr, "robocse eval: %s\n", s.ToString().c_str());
  return cli::kExitFailure;
}

int RunEval(const EvalArgs& a) {
  auto snap = ReadSnapshotFile(a.model);
  if (!snap.ok()) return Fail(snap.status());
  const Snapshot& s = **snap;
  // Copies: names outside the model are skipped, never added.
  Vocabulary entities = s.entities(), relations = s.relations();
  auto test = ReadTripleFile(a.test, &entities, &relations, UnknownNames::kSkip);
  if (!test.ok()) return Fail(test.status());
  KnownTriples known;
  known.Add(test->triples);
  size_t known_skipped = 0;
  for (const auto& f : a.known) {
    auto k = ReadTripleFile(f, &entities, &relations, UnknownNames::kSkip);
    if (!k.ok()) return Fail(k.status());
    known.Add(k->triples);
    known_skipped += k->skipped;
  }
  if (a.calibration) {
    const Calibration& c = s.meta().calibration;
    auto report = EvaluateCalibration(s.model(), c, test->triples, known, a.threads);
    if (!report.ok()) return Fail(report.status());
    const CalibrationReport& r = *report;
    const nlohmann::json j = CalibrationJson(r, c);
    if (!a.calibration_json.empty()) {
      std::ofstream f(a.calibration_json);
      f << j.dump(2) << "\n";
      if (!f) return Fail(Status::IOError("cannot write " + a.calibration_json));
    }
    if (a.json) {
      std::printf("%s\n", j.dump().c_str());
    } else {
      std::printf("calibration of the top-1 answer's probability, %llu head and tail queries%s\n",
                  static_cast<unsigned long long>(r.queries),
                  c.fitted_queries ? "" : " (the model's calibration is unfitted: temperature 1)");
      std::printf("  temperature %.4f (fitted on %llu held-out queries)\n", c.temperature,
                  static_cast<unsigned long long>(c.fitted_queries));
      std::printf("  served   (top-1 over every entity, true when known):  ECE %.4f  mean p %.4f  accuracy %.4f\n",
                  r.ece, r.mean_probability, r.accuracy);
      std::printf("  filtered (other known answers removed, renormalised): ECE %.4f  mean p %.4f  accuracy %.4f\n",
                  r.filtered_ece, r.filtered_mean_probability, r.filtered_accuracy);
      std::printf("  sampling noise: exactly calibrated probabilities would show ECE %.4f (served), %.4f (filtered)\n"
                  "  on this many queries\n",
                  r.ece_floor, r.filtered_ece_floor);
      std::printf("  %-11s %8s %8s %8s %8s %8s %10s\n", "bin", "count", "mean p", "accuracy", "f.count", "f.mean p",
                  "f.accuracy");
      for (size_t i = 0; i < r.bins.size(); ++i) {
        const CalibrationBin &b = r.bins[i], &f = r.filtered_bins[i];
        std::printf("  %.3f-%.3f %8llu %8.4f %8.4f %8llu %8.4f %8.4f\n", static_cast<double>(i) / r.bins.size(),
                    static_cast<double>(i + 1) / r.bins.size(), static_cast<unsigned long long>(b.count),
                    b.mean_probability, b.accuracy, static_cast<unsigned long long>(f.count), f.mean_probability,
                    f.accuracy);
      }
    }
    return cli::kExitOk;
  }
  RankingOptions ro;
  ro.relations = !a.no_relations;
  ro.threads = a.threads;
  RankingReport report = EvaluateRanking(s.model(), test->triples, known, ro);
  std::fprintf(stderr,
               "robocse eval: %zu test triples ranked, %zu skipped for unknown names; %zu known "
               "triples for filtering (%zu known lines skipped)\n",
               test->triples.size(), test->skipped, known.size(), known_skipped);
  const std::string text = a.json ? RankingReportJson(report, relations.names(), test->skipped)
                                  : RankingReportText(report, relations.names(), test->skipped);
  std::printf("%s\n", text.c_str());
  return cli::kExitOk;
}

cli::Command reg("eval", "Filtered ranking metrics (MRR, Hits@1/3/10) of a model", [](CLI::App& app) {
  auto a = std::make_shared<EvalArgs>();
  app.add_option("--model", a->model, "Model (snapshot) file")->required();
  app.add_option("--test", a->test, "Test triples (TSV)")->required();
  app.add_option("--known", a->known,
                 "Known true triples used for filtering (repeatable; the test file is always "
                 "included)");
  app.add_flag("--json", a->json, "Print one JSON object");
  app.add_flag("--no-relations", a->no_relations, "Skip relation-prediction queries");
  app.add_option("--threads", a->threads, "Ranking threads")->capture_default_str();
  app.add_flag("--calibration", a->calibration,
               "Instead of ranking: the expected calibration error (15 bins) of the top-1 "
               "answer's probability, served and filtered");
  app.add_option("--calibration-json", a->calibration_json,
                 "With --calibration: also write the figures and bins to this JSON file "
                 "(tools/plot_reliability.py draws the diagram)");
  return [a] { return RunEval(*a); };
});

}  // namespace
