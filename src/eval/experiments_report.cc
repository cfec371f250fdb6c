// Markdown reports of the paper's experiments (robocse/experiments.h).
#include <cmath>
#include <cstdio>
#include <nlohmann/json.hpp>
#include <string>

#include "robocse/experiments.h"

namespace robocse {

namespace {

using json = nlohmann::json;

// Appends every piece (avoids GCC 12's false -Wrestrict on "x" + string chains).
template <typename... A>
void Add(std::string* o, const A&... a) {
  (o->append(a), ...);
}

std::string Fmt(const char* f, double x) {
  char buf[64];
  std::snprintf(buf, sizeof(buf), f, x);
  return buf;
}

std::string MeanStd(const json& s) {
  if (s["n"].get<size_t>() < 2) return Fmt("%.3f", s["mean"].get<double>());
  return Fmt("%.3f", s["mean"].get<double>()) + " ± " + Fmt("%.3f", s["std"].get<double>());
}

std::string P(double p) {
  if (p < 1e-4) return Fmt("%.1e", p);
  return Fmt("%.4f", p);
}

const char* kLabels[kNumMethods] = {"robocse", "frequency", "type chance", "random"};

void Header(const json& j, const std::string& command, std::string* out) {
  const json& d = j["data"];
  *out += "Command: `" + command + "`\n\n";
  *out += "Data: `" + d["name"].get<std::string>() + "` (layout " + d["layout"].get<std::string>() +
          "): " + std::to_string(d["entities"].get<size_t>()) + " entities, " +
          std::to_string(d["relations"].get<size_t>()) + " relations, " +
          std::to_string(d["distinct_triples"].get<size_t>()) + " distinct triples, " +
          std::to_string(d["observations"].get<uint64_t>()) + " observations (max count " +
          std::to_string(d["max_count"].get<uint64_t>()) + ").\n\n";
  for (const auto& n : d["notes"]) *out += "- " + n.get<std::string>() + "\n";
  *out += "\n";
  if (j.contains("settings")) {
    *out += "Settings:";
    for (auto& [k, v] : j["settings"].items()) Add(out, " ", k, "=", v.dump());
    *out += "\n\n";
  }
}

void Definitions(const json& j, std::string* out) {
  *out += "Definitions (ties included):\n\n";
  for (auto& [k, v] : j["definitions"].items()) *out += "- **" + k + "**: " + v.get<std::string>() + "\n";
  *out += "\n";
}

std::string TripleReport(const json& j, const std::string& command) {
  std::string out = "# Triple generalization: " + j["data"]["name"].get<std::string>() + "\n\n";
  Header(j, command, &out);
  out += "Protocol: " + j["protocol"].get<std::string>() + "; " + std::to_string(j["folds"].size()) +
         " fold(s) run.\n\n";
  Definitions(j, &out);
  out += "The paper's Word2Vec baseline is not run: it needs Google's pre-trained News vectors, "
         "which are not available here.\n\n";
  // Validation metrics (blind to the test triples), and the selection.
  out += "## Validation triples (the model scored on the test triples; blind to them)\n\n";
  if (j.contains("selection")) {
    out += "Per fold every setting was trained and scored on the fold's validation triples (G from "
           "the training observations and the validation triples' counts; the test triples play "
           "no part); the best mean MRR* over the three sides was kept.\n\n";
  }
  out += "| fold | setting | valid MRR* (?,r,t) | (h,?,t) | (h,r,?) | Hits@5* (?,r,t) | (h,r,?) | "
         "score | kept |\n| ---: | --- | ---: | ---: | ---: | ---: | ---: | ---: | --- |\n";
  auto vrow = [&out](size_t fold, const std::string& name, const json& v, bool kept) {
    out += "| " + std::to_string(fold) + " | " + (name.empty() ? "-" : name) + " |";
    for (const char* side : {"head", "relation", "tail"}) {
      Add(&out, " ", Fmt("%.3f", v["mrr"][side].get<double>()), " |");
    }
    for (const char* side : {"head", "tail"}) {
      Add(&out, " ", Fmt("%.3f", v["hits5"][side].get<double>()), " |");
    }
    Add(&out, " ", Fmt("%.3f", v["score"].get<double>()), " | ", kept ? "yes" : "", " |\n");
  };
  if (j.contains("selection")) {
    for (const json& f : j["selection"]) {
      const size_t chosen = f["chosen"].get<size_t>();
      for (size_t s = 0; s < f["settings"].size(); ++s) {
        vrow(f["fold"].get<size_t>(), f["settings"][s]["setting"].get<std::string>(),
             f["settings"][s], s == chosen);
      }
    }
  } else {
    for (size_t f = 0; f < j["folds"].size(); ++f) {
      if (j["folds"][f].contains("validation")) vrow(f, "", j["folds"][f]["validation"], true);
    }
  }
  out += "\n";
  for (int metric = 0; metric < 2; ++metric) {
    const char* key = metric == 0 ? "mrr" : "hits5";
    out += std::string("## ") + (metric == 0 ? "MRR*" : "Hits@5*") +
           " (mean ± sample std over folds)\n\n";
    out += "| relation | query | queries | mean G |";
    for (const char* l : kLabels) Add(&out, " ", l, " |");
    out += "\n| --- | --- | ---: | ---: |";
    for (size_t m = 0; m < kNumMethods; ++m) out += " ---: |";
    out += "\n";
    for (const json& g : j["groups"]) {
      out += "| " + g["relation"].get<std::string>() + " | " + g["side_name"].get<std::string>() +
             " | " + std::to_string(g["queries"].get<size_t>()) + " | " +
             Fmt("%.2f", g["mean_g"].get<double>()) + " |";
      for (size_t m = 0; m < kNumMethods; ++m) Add(&out, " ", MeanStd(g["methods"][kMethodNames[m]][key]), " |");
      out += "\n";
    }
    out += "\n";
  }
  out += "## Mann-Whitney U, robocse against each baseline (two-sided p)\n\n";
  out += "Fold level: the per-fold means of robocse against the baseline's; query level: per-query "
         "values pooled over folds, robocse against frequency.\n\n";
  out += "| relation | query | MRR* vs frequency | vs type chance | vs random | vs frequency, query level | "
         "Hits@5* vs frequency | vs type chance | vs random | vs frequency, query level |\n";
  out += "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |\n";
  auto cell = [&out](const json& t) {
    Add(&out, " ", P(t["p"].get<double>()), t["z"].get<double>() < 0 ? " (lower)" : "", " |");
  };
  for (const json& g : j["groups"]) {
    out += "| " + g["relation"].get<std::string>() + " | " + g["side_name"].get<std::string>() + " |";
    for (const char* key : {"mrr", "hits5"}) {
      for (size_t m = 1; m < kNumMethods; ++m) cell(g["mann_whitney"][kMethodNames[m]][key]);
      cell(g["mann_whitney_queries_vs_frequency"][key]);
    }
    out += "\n";
  }
  out += "\n(lower) marks a test where robocse's values are the smaller.\n\n";
  out += "## Does robocse beat each baseline? (all relations, per query side; mean over folds, "
         "and fold-level p < 0.05)\n\n";
  for (const json& g : j["groups"]) {
    if (g["relation"] != "all") continue;
    for (const char* key : {"mrr", "hits5"}) {
      const double mine = g["methods"]["robocse"][key]["mean"].get<double>();
      Add(&out, "- ", g["side_name"].get<std::string>(), " ", std::string(key) == "mrr" ? "MRR*" : "Hits@5*",
          " = ", Fmt("%.3f", mine), ":");
      for (size_t m = 1; m < kNumMethods; ++m) {
        const double other = g["methods"][kMethodNames[m]][key]["mean"].get<double>();
        const double p = g["mann_whitney"][kMethodNames[m]][key]["p"].get<double>();
        const char* verdict = std::abs(mine - other) < 1e-12 ? "ties with"
                              : mine > other ? (p < 0.05 ? "beats" : "above, not significant")
                                             : (p < 0.05 ? "LOSES to" : "below, not significant");
        Add(&out, " ", verdict, " ", kLabels[m], " (", Fmt("%.3f", other), ", p ", P(p), ");");
      }
      out += "\n";
    }
  }
  out += "\n";
  return out;
}

std::string EnvReport(const json& j, const std::string& command) {
  std::string out = "# Environment generalization: " + j["data"]["name"].get<std::string>() + "\n\n";
  Header(j, command, &out);
  out += "Room types:";
  for (const auto& t : j["room_types"]) Add(&out, " ", t.get<std::string>());
  out += "; " + std::to_string(j["rooms_per_type"].get<size_t>()) + " rooms per type (balanced), " +
         std::to_string(j["folds"].get<size_t>()) + " fold(s); per fold the training rooms are " +
         "added N per type. Test triples: the distinct triples observed in the fold's test rooms; " +
         "G: their counts in the test rooms; no candidate excluded.\n\n";
  Definitions(j, &out);
  for (int metric = 0; metric < 2; ++metric) {
    const char* key = metric == 0 ? "mrr" : "hits5";
    out += std::string("## ") + (metric == 0 ? "MRR*" : "Hits@5*") +
           " against training rooms per type (macro over relations; mean ± std over folds)\n\n";
    out += "| rooms/type | test triples unseen in training |";
    for (QuerySide s : kQuerySides) {
      Add(&out, " ", std::string(QuerySideName(s)), " robocse | frequency | p |");
    }
    out += "\n| ---: | ---: |";
    for (int i = 0; i < 3; ++i) out += " ---: | ---: | ---: |";
    out += "\n";
    for (const json& pt : j["trend"]) {
      out += "| " + std::to_string(pt["rooms"].get<uint32_t>()) + " | " +
             Fmt("%.3f", pt["test_triples_unseen_in_training"]["mean"].get<double>()) + " |";
      for (QuerySide s : kQuerySides) {
        const json& js = pt["sides"][std::string(QuerySideKey(s))];
        const json& t = js["macro"]["mann_whitney"]["frequency"][key];
        Add(&out, " ", MeanStd(js["macro"]["robocse"][key]), " | ", MeanStd(js["macro"]["frequency"][key]),
            " | ", P(t["p"].get<double>()), t["z"].get<double>() < 0 ? " (lower)" : "", " |");
      }
      out += "\n";
    }
    out += "\n";
  }
  out += "p: two-sided Mann-Whitney U of robocse's per-fold macro values against the frequency "
         "baseline's (exact without ties); (lower) marks robocse the smaller. results.json also "
         "holds the micro (all queries pooled) figures and query-level tests.\n\n";
  return out;
}

std::string MemoryReport(const json& j, const std::string& command) {
  std::string out = "# Memory: " + j["data"]["name"].get<std::string>() + "\n\n";
  Header(j, command, &out);
  Definitions(j, &out);
  out += "| model | entities | relations | d | paper formula (x8) | float32 formula (x4) | parameter "
         "bytes | measured heap (Model) | measured RSS (Model) | measured heap (Snapshot) |\n";
  out += "| --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |\n";
  for (const json& r : j["rows"]) {
    out += "| " + r["label"].get<std::string>() + " | " + std::to_string(r["entities"].get<size_t>()) +
           " | " + std::to_string(r["relations"].get<size_t>()) + " | " +
           std::to_string(r["dim"].get<uint32_t>()) + " | " +
           std::to_string(r["paper_formula_bytes"].get<size_t>()) + " | " +
           std::to_string(r["float32_formula_bytes"].get<size_t>()) + " | " +
           std::to_string(r["parameter_bytes"].get<size_t>()) + " | " +
           std::to_string(r["model_heap_bytes"].get<int64_t>()) + " | " +
           std::to_string(r["model_rss_bytes"].get<int64_t>()) + " | " +
           (r.contains("snapshot_heap_bytes") ? std::to_string(r["snapshot_heap_bytes"].get<int64_t>()) : "-") +
           " |\n";
  }
  out += "\n";
  return out;
}

}  // namespace

std::string ExperimentReportMarkdown(const std::string& results_json, const std::string& command) {
  const json j = json::parse(results_json, nullptr, false);
  if (j.is_discarded() || !j.contains("experiment")) return "(unreadable results)\n";
  const std::string e = j["experiment"].get<std::string>();
  if (e == "triple-generalization") return TripleReport(j, command);
  if (e == "environment-generalization") return EnvReport(j, command);
  if (e == "memory") return MemoryReport(j, command);
  return "(unknown experiment " + e + ")\n";
}

}  // namespace robocse
