// `robocse eval`: filtered ranking metrics of a model file on test triples.
#include <cstdio>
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
  uint32_t threads = 1;
};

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
  return [a] { return RunEval(*a); };
});

}  // namespace
