// Loading of the experiments' datasets and the paper's fold protocols
// (robocse/experiments.h).
#include <algorithm>
#include <filesystem>
#include <fstream>
#include <map>
#include <set>
#include <unordered_set>

#include "robocse/experiments.h"

namespace robocse {

namespace {

namespace fs = std::filesystem;

bool IsFile(const fs::path& p) {
  std::error_code ec;
  return fs::is_regular_file(p, ec);
}

// One name per line (entities.txt, relations.txt), added in file order.
Status ReadNames(const fs::path& path, Vocabulary* vocab) {
  std::ifstream in(path);
  if (!in) return Status::IOError("cannot read " + path.string());
  std::string line;
  size_t lineno = 0;
  while (std::getline(in, line)) {
    ++lineno;
    if (!line.empty() && line.back() == '\r') line.pop_back();
    if (line.empty() || line[0] == '#') continue;
    if (Status s = ValidateName(line); !s.ok()) {
      return s.WithContext(path.string() + ":" + std::to_string(lineno));
    }
    vocab->Add(line);
  }
  return Status::OK();
}

std::vector<Triple> DistinctInOrder(const std::vector<Triple>& xs) {
  std::unordered_set<Triple, TripleHash> seen;
  std::vector<Triple> out;
  for (const Triple& x : xs) {
    if (seen.insert(x).second) out.push_back(x);
  }
  return out;
}

Result<std::vector<Triple>> Read(const fs::path& path, ExperimentData* d, bool counts_column) {
  ROBOCSE_ASSIGN_OR_RETURN(TripleFile f, ReadTripleFile(path.string(), &d->entities, &d->relations,
                                                        UnknownNames::kAdd, counts_column));
  return std::move(f.triples);
}

// Held-out triples must not be training triples.
Status CheckDisjoint(const Fold& f, const std::string& where) {
  std::unordered_set<Triple, TripleHash> train(f.train.begin(), f.train.end());
  for (const auto* set : {&f.valid, &f.test}) {
    for (const Triple& x : *set) {
      if (train.count(x)) {
        return Status::InvalidArgument(where + ": a held-out triple is also a training triple");
      }
    }
  }
  return Status::OK();
}

Status LoadFolds(const fs::path& dir, ExperimentData* d) {
  d->layout = "folds";
  if (IsFile(dir / "entities.txt")) ROBOCSE_RETURN_IF_ERROR(ReadNames(dir / "entities.txt", &d->entities));
  if (IsFile(dir / "relations.txt")) ROBOCSE_RETURN_IF_ERROR(ReadNames(dir / "relations.txt", &d->relations));
  if (!IsFile(dir / "gt.txt")) return Status::IOError(dir.string() + ": fold layout without gt.txt");
  ROBOCSE_ASSIGN_OR_RETURN(std::vector<Triple> gt, Read(dir / "gt.txt", d, false));
  d->counts.Add(gt);
  d->has_counts = d->counts.max_count() > 1;
  d->notes.push_back("counts: every line of gt.txt is one observation (" +
                     std::to_string(d->counts.total()) + " observations of " +
                     std::to_string(d->counts.distinct()) + " distinct triples)");
  for (int k = 0;; ++k) {
    const fs::path fd = dir / ("fold_" + std::to_string(k));
    if (!IsFile(fd / "train.txt")) break;
    Fold f;
    ROBOCSE_ASSIGN_OR_RETURN(f.train, Read(fd / "train.txt", d, false));
    ROBOCSE_ASSIGN_OR_RETURN(std::vector<Triple> v, Read(fd / "valid.txt", d, false));
    ROBOCSE_ASSIGN_OR_RETURN(std::vector<Triple> t, Read(fd / "test.txt", d, false));
    f.valid = DistinctInOrder(v);
    f.test = DistinctInOrder(t);
    ROBOCSE_RETURN_IF_ERROR(CheckDisjoint(f, fd.string()));
    d->folds.push_back(std::move(f));
  }
  if (d->folds.empty()) return Status::IOError(dir.string() + ": no fold_0/train.txt");
  d->notes.push_back(std::to_string(d->folds.size()) +
                     " published folds: training = every observation of the fold's training "
                     "triples, valid/test = distinct held-out triples");
  return Status::OK();
}

Status LoadSplit(const fs::path& dir, ExperimentData* d) {
  Fold f;
  if (IsFile(dir / "gt_counts.txt")) {
    d->layout = "split+counts";
    ROBOCSE_ASSIGN_OR_RETURN(std::vector<Triple> gt, Read(dir / "gt_counts.txt", d, true));
    d->counts.Add(gt);
    d->has_counts = true;
    d->notes.push_back("counts: gt_counts.txt (4th column) for every triple of the whole data");
    if (IsFile(dir / "train_counts.txt")) {
      ROBOCSE_ASSIGN_OR_RETURN(f.train, Read(dir / "train_counts.txt", d, true));
      d->notes.push_back("training observations: train_counts.txt, each triple repeated by its count");
    } else {
      ROBOCSE_ASSIGN_OR_RETURN(std::vector<Triple> tr, Read(dir / "train.txt", d, false));
      for (const Triple& x : DistinctInOrder(tr)) f.train.insert(f.train.end(), d->counts.Count(x), x);
      d->notes.push_back("training observations: train.txt repeated by the gt_counts.txt counts");
    }
  } else {
    d->layout = "split";
    ROBOCSE_ASSIGN_OR_RETURN(f.train, Read(dir / "train.txt", d, false));
  }
  ROBOCSE_ASSIGN_OR_RETURN(std::vector<Triple> v, Read(dir / "valid.txt", d, false));
  ROBOCSE_ASSIGN_OR_RETURN(std::vector<Triple> t, Read(dir / "test.txt", d, false));
  f.valid = DistinctInOrder(v);
  f.test = DistinctInOrder(t);
  if (d->layout == "split") {
    if (IsFile(dir / "gt.txt")) {
      ROBOCSE_ASSIGN_OR_RETURN(std::vector<Triple> gt, Read(dir / "gt.txt", d, false));
      d->counts.Add(gt);
      d->notes.push_back("counts: every line of gt.txt is one observation");
    } else {
      d->counts.Add(f.train);
      d->counts.Add(f.valid);
      d->counts.Add(f.test);
      d->notes.push_back("counts: train + valid + test lines");
    }
    // Held-out triples absent from gt.txt still occurred once.
    for (const auto* set : {&f.valid, &f.test}) {
      for (const Triple& x : *set) {
        if (d->counts.Count(x) == 0) d->counts.Add(x);
      }
    }
    d->has_counts = d->counts.max_count() > 1;
    if (!d->has_counts) {
      d->notes.push_back("every triple occurs once: no observation counts, so G = 1 for every "
                         "query and MRR*/Hits@5* reduce to MRR/Hits@5 filtered by training triples");
    }
  }
  ROBOCSE_RETURN_IF_ERROR(CheckDisjoint(f, dir.string()));
  d->folds.push_back(std::move(f));
  d->notes.push_back("one published split (train/valid/test)");
  return Status::OK();
}

Status LoadEnvFile(const fs::path& file, ExperimentData* d) {
  d->layout = "env";
  ROBOCSE_ASSIGN_OR_RETURN(TripleFile f, ReadTripleFile(file.string(), &d->entities, &d->relations,
                                                        UnknownNames::kAdd));
  if (f.envs.size() != f.triples.size()) {
    return Status::InvalidArgument(file.string() + ": needs a 4th column (env) on every line");
  }
  std::map<std::string, uint32_t> ids;
  for (const std::string& e : f.envs) ids.emplace(e, 0);
  for (auto& [name, id] : ids) {
    id = static_cast<uint32_t>(d->env_names.size());
    d->env_names.push_back(name);
  }
  d->observations = std::move(f.triples);
  d->observation_env.reserve(f.envs.size());
  for (const std::string& e : f.envs) d->observation_env.push_back(ids[e]);
  d->counts.Add(d->observations);
  d->has_counts = d->counts.max_count() > 1;
  d->notes.push_back("env layout: " + std::to_string(d->observations.size()) + " observations in " +
                     std::to_string(d->env_names.size()) + " environments");
  return Status::OK();
}

}  // namespace

Result<ExperimentData> LoadExperimentData(const std::string& path) {
  ExperimentData d;
  const fs::path p(path);
  std::error_code ec;
  d.name = p.filename().string();
  if (d.name.empty()) d.name = p.parent_path().filename().string();
  if (fs::is_regular_file(p, ec)) {
    ROBOCSE_RETURN_IF_ERROR(LoadEnvFile(p, &d));
  } else if (fs::is_directory(p, ec)) {
    if (IsFile(p / "fold_0" / "train.txt")) {
      ROBOCSE_RETURN_IF_ERROR(LoadFolds(p, &d));
    } else if (IsFile(p / "train.txt")) {
      ROBOCSE_RETURN_IF_ERROR(LoadSplit(p, &d));
    } else {
      return Status::IOError(path + ": neither fold_0/ nor train.txt");
    }
  } else {
    return Status::IOError(path + ": no such file or folder");
  }
  if (d.entities.size() == 0 || d.relations.size() == 0) {
    return Status::InvalidArgument(path + ": no triples");
  }
  return d;
}

std::vector<Fold> MakeTripleFolds(const TripleCounts& all, uint32_t k, uint64_t seed) {
  std::vector<Triple> u = all.Distinct();
  Rng rng(seed);
  for (size_t i = u.size(); i > 1; --i) {
    std::swap(u[i - 1], u[rng.Uniform(static_cast<uint32_t>(i))]);
  }
  std::vector<size_t> part(u.size());
  for (size_t i = 0; i < u.size(); ++i) part[i] = i * k / u.size();  // k equal parts
  std::vector<Fold> folds(k);
  for (uint32_t f = 0; f < k; ++f) {
    std::vector<Triple> held;
    for (size_t i = 0; i < u.size(); ++i) {
      if (part[i] == f) {
        held.push_back(u[i]);
      } else {
        folds[f].train.insert(folds[f].train.end(), all.Count(u[i]), u[i]);
      }
    }
    const size_t half = held.size() / 2;
    folds[f].valid.assign(held.begin(), held.begin() + static_cast<std::ptrdiff_t>(half));
    folds[f].test.assign(held.begin() + static_cast<std::ptrdiff_t>(half), held.end());
  }
  return folds;
}

std::string RoomTypeOf(std::string_view env) {
  const size_t pos = env.rfind('_');
  return std::string(pos == std::string_view::npos ? env : env.substr(pos + 1));
}

Result<EnvSplit> MakeEnvFolds(const ExperimentData& data, uint32_t k, uint64_t seed) {
  if (data.env_names.empty()) return Status::InvalidArgument("the data carries no env ids");
  if (k < 2) return Status::InvalidArgument("environment generalization needs >= 2 folds");
  EnvSplit s;
  std::map<std::string, std::vector<uint32_t>> by_type;
  for (uint32_t e = 0; e < data.env_names.size(); ++e) by_type[RoomTypeOf(data.env_names[e])].push_back(e);
  s.env_type.assign(data.env_names.size(), 0);
  s.rooms_per_type = SIZE_MAX;
  std::vector<std::vector<uint32_t>> rooms;
  for (auto& [type, envs] : by_type) {
    const uint32_t ti = static_cast<uint32_t>(s.types.size());
    s.types.push_back(type);
    for (uint32_t e : envs) s.env_type[e] = ti;
    Rng rng(seed * 1000003 + ti);
    for (size_t i = envs.size(); i > 1; --i) std::swap(envs[i - 1], envs[rng.Uniform(static_cast<uint32_t>(i))]);
    s.rooms_per_type = std::min(s.rooms_per_type, envs.size());
    rooms.push_back(envs);
  }
  if (s.rooms_per_type < 2 * size_t{k}) {
    return Status::InvalidArgument("every room type needs at least " + std::to_string(2 * k) +
                                   " rooms for " + std::to_string(k) + " folds; the fewest is " +
                                   std::to_string(s.rooms_per_type));
  }
  for (auto& envs : rooms) envs.resize(s.rooms_per_type);  // balanced over room types
  const size_t m = s.rooms_per_type;
  s.folds.resize(k);
  for (uint32_t f = 0; f < k; ++f) {
    EnvFold& fold = s.folds[f];
    fold.train.resize(rooms.size());
    for (size_t ti = 0; ti < rooms.size(); ++ti) {
      std::vector<uint32_t> held;
      for (size_t i = 0; i < m; ++i) {
        if (i * k / m == f) {
          held.push_back(rooms[ti][i]);
        } else {
          fold.train[ti].push_back(rooms[ti][i]);
        }
      }
      const size_t half = held.size() / 2;
      fold.valid.insert(fold.valid.end(), held.begin(), held.begin() + static_cast<std::ptrdiff_t>(half));
      fold.test.insert(fold.test.end(), held.begin() + static_cast<std::ptrdiff_t>(half), held.end());
    }
  }
  return s;
}

}  // namespace robocse
