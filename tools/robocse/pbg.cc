// PBG checkpoints (pbg.h). The names of files, groups, datasets and
// attributes follow torchbiggraph/checkpoint_storage.py,
// checkpoint_manager.py (MODEL_STATE_DICT_MAPPINGS) and graph_storages.py.
#include "pbg.h"

#include <hdf5.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <filesystem>
#include <fstream>
#include <nlohmann/json.hpp>
#include <set>
#include <utility>
#include <vector>

namespace robocse::cli::pbg {
namespace {

namespace fs = std::filesystem;
using Json = nlohmann::ordered_json;

// Limits of what is read before anything is allocated from it.
constexpr uintmax_t kMaxConfigBytes = uintmax_t{16} << 20;
constexpr uintmax_t kMaxNamesBytes = uintmax_t{4} << 30;
constexpr size_t kMaxModelDatasets = 64;  // beyond the ones expected

const char* const kFormatVersionAttr = "format_version";
const char* const kStateDictKeyAttr = "state_dict_key";
const char* const kConfigJsonAttr = "config/json";
const char* const kEmbeddingsDataset = "embeddings";
const char* const kModelGroup = "model";
// Dynamic relations (robocse's reciprocal relations): the config's single
// relation entry as robocse names it, and the files of the relations' names
// and count (in entity_path; robocse writes the checkpoint folder there).
const char* const kDynamicRelationEntry = "all_edges";
const char* const kDynamicNamesFile = "dynamic_rel_names.json";
const char* const kDynamicCountFile = "dynamic_rel_count.txt";

std::string EmbeddingsFile(const std::string& type, int version) {
  return "embeddings_" + type + "_0.v" + std::to_string(version) + ".h5";
}
std::string ModelFile(int version) { return "model.v" + std::to_string(version) + ".h5"; }
std::string NamesFile(const std::string& type) { return "entity_names_" + type + "_0.json"; }
std::string CountFile(const std::string& type) { return "entity_count_" + type + "_0.txt"; }
// The public name of an operator parameter in model.vN.h5 and its private
// (state dict) name, stored as the dataset's "state_dict_key" attribute.
std::string OperatorDataset(size_t relation, const char* side, const std::string& param) {
  return "relations/" + std::to_string(relation) + "/operator/" + side + "/" + param;
}
std::string OperatorStateKey(size_t relation, const char* side, const std::string& param) {
  return std::string(side) + "_operators." + std::to_string(relation) + "." + param;
}
std::string GlobalEmbeddingDataset(const std::string& type) {
  return "entities/" + type + "/global_embedding";
}

// ---- HDF5 handles and errors ----

class Hid {
 public:
  using Closer = herr_t (*)(hid_t);
  Hid() = default;
  Hid(hid_t id, Closer close) : id_(id), close_(close) {}
  Hid(Hid&& o) noexcept : id_(std::exchange(o.id_, -1)), close_(o.close_) {}
  Hid& operator=(Hid&& o) noexcept {
    if (this != &o) {
      Reset();
      id_ = std::exchange(o.id_, -1);
      close_ = o.close_;
    }
    return *this;
  }
  Hid(const Hid&) = delete;
  Hid& operator=(const Hid&) = delete;
  ~Hid() { Reset(); }
  hid_t get() const { return id_; }
  bool ok() const { return id_ >= 0; }
  // Closes now and reports whether the close succeeded (a file's data is
  // flushed on close).
  bool Close() {
    const bool ok = id_ < 0 || close_(id_) >= 0;
    id_ = -1;
    return ok;
  }

 private:
  void Reset() {
    if (id_ >= 0) close_(id_);
    id_ = -1;
  }
  hid_t id_ = -1;
  Closer close_ = nullptr;
};

// The innermost message of HDF5's error stack (the most specific one), or
// "" when it is empty; the library's own printing is turned off.
std::string H5Reason() {
  std::string reason;
  H5Ewalk2(
      H5E_DEFAULT, H5E_WALK_DOWNWARD,
      [](unsigned, const H5E_error2_t* e, void* data) -> herr_t {
        if (e->desc != nullptr && e->desc[0] != '\0') *static_cast<std::string*>(data) = e->desc;
        return 0;
      },
      &reason);
  H5Eclear2(H5E_DEFAULT);
  return reason.empty() ? "" : " (" + reason + ")";
}

void QuietHdf5() { H5Eset_auto2(H5E_DEFAULT, nullptr, nullptr); }

// ---- writing ----

Status WriteTextFile(const fs::path& path, const std::string& text) {
  std::ofstream f(path, std::ios::binary | std::ios::trunc);
  f.write(text.data(), static_cast<std::streamsize>(text.size()));
  f.flush();
  if (!f) return Status::IOError("cannot write " + path.string());
  return Status::OK();
}

Status WriteStringAttr(hid_t obj, const char* name, const std::string& value, const std::string& file) {
  // A variable-length UTF-8 string, as h5py stores a Python str.
  Hid type(H5Tcopy(H5T_C_S1), H5Tclose);
  Hid space(H5Screate(H5S_SCALAR), H5Sclose);
  if (!type.ok() || H5Tset_size(type.get(), H5T_VARIABLE) < 0 || H5Tset_cset(type.get(), H5T_CSET_UTF8) < 0 ||
      !space.ok()) {
    return Status::IOError("cannot write attribute " + std::string(name) + " of " + file + H5Reason());
  }
  Hid attr(H5Acreate2(obj, name, type.get(), space.get(), H5P_DEFAULT, H5P_DEFAULT), H5Aclose);
  const char* p = value.c_str();
  if (!attr.ok() || H5Awrite(attr.get(), type.get(), &p) < 0) {
    return Status::IOError("cannot write attribute " + std::string(name) + " of " + file + H5Reason());
  }
  return Status::OK();
}

Status WriteIntAttr(hid_t obj, const char* name, int64_t value, const std::string& file) {
  Hid space(H5Screate(H5S_SCALAR), H5Sclose);
  Hid attr(space.ok() ? H5Acreate2(obj, name, H5T_STD_I64LE, space.get(), H5P_DEFAULT, H5P_DEFAULT) : -1,
           H5Aclose);
  if (!attr.ok() || H5Awrite(attr.get(), H5T_NATIVE_INT64, &value) < 0) {
    return Status::IOError("cannot write attribute " + std::string(name) + " of " + file + H5Reason());
  }
  return Status::OK();
}

// A little-endian float32 dataset at `name` (intermediate groups created),
// with a "state_dict_key" attribute when `state_key` is not empty.
Status WriteFloatDataset(hid_t loc, const std::string& name, const float* data, std::vector<hsize_t> dims,
                         const std::string& state_key, const std::string& file) {
  auto fail = [&] { return Status::IOError("cannot write dataset " + name + " of " + file + H5Reason()); };
  Hid lcpl(H5Pcreate(H5P_LINK_CREATE), H5Pclose);
  if (!lcpl.ok() || H5Pset_create_intermediate_group(lcpl.get(), 1) < 0) return fail();
  Hid space(H5Screate_simple(static_cast<int>(dims.size()), dims.data(), nullptr), H5Sclose);
  if (!space.ok()) return fail();
  Hid ds(H5Dcreate2(loc, name.c_str(), H5T_IEEE_F32LE, space.get(), lcpl.get(), H5P_DEFAULT, H5P_DEFAULT),
         H5Dclose);
  if (!ds.ok()) return fail();
  size_t n = 1;
  for (hsize_t d : dims) n *= d;
  if (n > 0 && H5Dwrite(ds.get(), H5T_NATIVE_FLOAT, H5S_ALL, H5S_ALL, H5P_DEFAULT, data) < 0) return fail();
  if (!state_key.empty())
    ROBOCSE_RETURN_IF_ERROR(WriteStringAttr(ds.get(), kStateDictKeyAttr, state_key, file));
  return Status::OK();
}

// Creates `path` (truncating it) with PBG's root attributes, runs `body` on
// it and closes it.
template <typename Body>
Status WriteH5File(const fs::path& path, const std::string& config_json, Body body) {
  const std::string file = path.string();
  Hid f(H5Fcreate(file.c_str(), H5F_ACC_TRUNC, H5P_DEFAULT, H5P_DEFAULT), H5Fclose);
  if (!f.ok()) return Status::IOError("cannot create " + file + H5Reason());
  ROBOCSE_RETURN_IF_ERROR(WriteIntAttr(f.get(), kFormatVersionAttr, kFormatVersion, file));
  ROBOCSE_RETURN_IF_ERROR(WriteStringAttr(f.get(), kConfigJsonAttr, config_json, file));
  ROBOCSE_RETURN_IF_ERROR(body(f.get()));
  if (!f.Close()) return Status::IOError("cannot write " + file + H5Reason());
  return Status::OK();
}

// W_r of the relation row `r` as the dense row-major d x d matrix A with
// f(h, r, t) = e_h^T A e_t: the real diagonal, then the 2x2 blocks
// [[a, -b], [b, a]]. a: out, size d * d.
void DenseOperator(const float* r, uint32_t d, uint32_t real_dims, float* a) {
  std::fill(a, a + size_t{d} * d, 0.0f);
  for (uint32_t i = 0; i < real_dims; ++i) a[size_t{i} * d + i] = r[i];
  for (uint32_t j = real_dims; j + 1 < d; j += 2) {
    a[size_t{j} * d + j] = r[j];
    a[size_t{j} * d + j + 1] = -r[j + 1];
    a[size_t{j + 1} * d + j] = r[j + 1];
    a[size_t{j + 1} * d + j + 1] = r[j];
  }
}

// The parameters of the PBG operator of one robocse relation row `r`, in
// the order of OperatorParams(kind): op(v) = W_r v, or with `transpose`
// op(v) = W_r^T v (the dense transpose; for ComplEx the conjugate, imag
// negated; DistMult's diagonal is its own transpose).
std::vector<std::vector<float>> OperatorValues(ModelKind kind, const float* r, uint32_t d, uint32_t real_dims,
                                               bool transpose) {
  const uint32_t half = d / 2;
  switch (kind) {
    case ModelKind::kAnalogy: {
      std::vector<float> a(size_t{d} * d);
      DenseOperator(r, d, real_dims, a.data());
      if (transpose) {
        for (uint32_t i = 0; i < d; ++i)
          for (uint32_t j = i + 1; j < d; ++j) std::swap(a[size_t{i} * d + j], a[size_t{j} * d + i]);
      }
      return {std::move(a)};
    }
    case ModelKind::kDistMult:
      return {std::vector<float>(r, r + d)};
    case ModelKind::kComplEx: {
      std::vector<float> re(half), im(half);
      for (uint32_t k = 0; k < half; ++k) {
        re[k] = r[2 * k];
        im[k] = transpose ? -r[2 * k + 1] : r[2 * k + 1];
      }
      return {std::move(re), std::move(im)};
    }
  }
  return {};
}

// The parameter names of the operator of `kind` and their shapes for one
// relation; `dynamic`: PBG's dynamic operators, whose parameters hold every
// relation along a leading dimension under plural names.
std::vector<std::pair<std::string, std::vector<hsize_t>>> OperatorParams(ModelKind kind, uint32_t d,
                                                                         bool dynamic) {
  switch (kind) {
    case ModelKind::kAnalogy:
      return {{dynamic ? "linear_transformations" : "linear_transformation", {d, d}}};
    case ModelKind::kDistMult:
      return {{dynamic ? "diagonals" : "diagonal", {d}}};
    case ModelKind::kComplEx:
      return {{"real", {d / 2}}, {"imag", {d / 2}}};
  }
  return {};
}

// Writes the operators of one side into the "model" group: without dynamic
// relations, "relations/<i>/operator/<side>/<param>" per relation; with
// them, "relations/0/operator/<side>/<params>" holding every relation.
// `table` holds the relation rows (num_relations x d); `transpose` as in
// OperatorValues.
Status WriteOperators(hid_t group, const char* side, const Model& m, const float* table, bool dynamic,
                      bool transpose, const std::string& file) {
  const uint32_t d = m.dim();
  const size_t n = m.num_relations();
  const auto params = OperatorParams(m.kind(), d, dynamic);
  std::vector<std::vector<float>> stacked(params.size());
  for (size_t i = 0; i < n; ++i) {
    auto values = OperatorValues(m.kind(), table + i * d, d, m.real_dims(), transpose);
    for (size_t p = 0; p < params.size(); ++p) {
      if (dynamic) {
        stacked[p].insert(stacked[p].end(), values[p].begin(), values[p].end());
        continue;
      }
      ROBOCSE_RETURN_IF_ERROR(WriteFloatDataset(group, OperatorDataset(i, side, params[p].first),
                                                values[p].data(), params[p].second,
                                                OperatorStateKey(i, side, params[p].first), file));
    }
  }
  if (!dynamic) return Status::OK();
  for (size_t p = 0; p < params.size(); ++p) {
    std::vector<hsize_t> dims = params[p].second;
    dims.insert(dims.begin(), static_cast<hsize_t>(n));
    ROBOCSE_RETURN_IF_ERROR(WriteFloatDataset(group, OperatorDataset(0, side, params[p].first),
                                              stacked[p].data(), dims,
                                              OperatorStateKey(0, side, params[p].first), file));
  }
  return Status::OK();
}

// JSON as Python's json.dump writes it (\uXXXX escapes), so PBG reads it
// whatever the locale's encoding.
constexpr bool kEnsureAscii = true;

// The float as the double of its shortest decimal form (0.1f -> 0.1, not
// 0.10000000149011612).
double ShortestDecimal(float x) {
  char buf[32];
  for (int digits = 1; digits <= 9; ++digits) {
    std::snprintf(buf, sizeof(buf), "%.*g", digits, static_cast<double>(x));
    if (std::strtof(buf, nullptr) == x) break;
  }
  return std::strtod(buf, nullptr);
}

Json ConfigJson(const Snapshot& snap, const std::string& dir) {
  const Model& m = snap.model();
  Json relations = Json::array();
  auto relation = [&](const std::string& name) {
    return Json{{"name", name},      {"lhs", kEntityType},
                {"rhs", kEntityType}, {"weight", 1.0},
                {"operator", OperatorName(m.kind())}, {"all_negs", false}};
  };
  // Reciprocal relations are PBG's dynamic relations: one entry for all of
  // them, their names and count in dynamic_rel_names.json and
  // dynamic_rel_count.txt.
  if (m.reciprocal()) {
    relations.push_back(relation(kDynamicRelationEntry));
  } else {
    for (const std::string& name : snap.relations().names()) relations.push_back(relation(name));
  }
  // Only fields of PBG's ConfigSchema (it refuses unknown keys); the ones
  // whose PBG default would change the scores are set explicitly.
  Json c;
  c["entities"] = {{kEntityType, {{"num_partitions", 1}, {"featurized", false}, {"dimension", nullptr}}}};
  c["relations"] = std::move(relations);
  c["dimension"] = m.dim();
  c["init_scale"] = m.options().init_scale > 0 ? ShortestDecimal(m.options().init_scale) : 1e-3;
  c["max_norm"] = nullptr;
  c["global_emb"] = false;
  c["comparator"] = "dot";
  c["bias"] = false;
  c["loss_fn"] = "logistic";
  c["entity_path"] = dir;
  c["edge_paths"] = Json::array();
  c["checkpoint_path"] = dir;
  c["dynamic_relations"] = m.reciprocal();
  return c;
}

// ---- reading ----

Result<std::string> ReadWholeFile(const fs::path& path, uintmax_t max_bytes) {
  std::error_code ec;
  const uintmax_t size = fs::file_size(path, ec);
  if (ec) return Status::IOError("cannot read " + path.string() + ": " + ec.message());
  if (size > max_bytes) {
    return Status::TooLarge(path.string() + " is " + std::to_string(size) + " bytes, more than the " +
                            std::to_string(max_bytes) + " read");
  }
  std::string text(static_cast<size_t>(size), '\0');
  std::ifstream f(path, std::ios::binary);
  f.read(text.data(), static_cast<std::streamsize>(size));
  if (!f || f.gcount() != static_cast<std::streamsize>(size))
    return Status::IOError("cannot read " + path.string());
  return text;
}

Result<int> ReadVersion(const fs::path& dir) {
  const fs::path path = dir / "checkpoint_version.txt";
  auto text = ReadWholeFile(path, 64);
  if (!text.ok()) return text.status();
  std::string s = *text;
  while (!s.empty() && (s.back() == '\n' || s.back() == '\r' || s.back() == ' ')) s.pop_back();
  if (s.empty() || s.size() > 9 || s.find_first_not_of("0123456789") != std::string::npos) {
    return Status::Corruption(path.string() + " does not hold a checkpoint version number");
  }
  const int v = std::stoi(s);
  if (v == 0) return Status::InvalidArgument(path.string() + " says 0: the folder holds no checkpoint yet");
  return v;
}

// config.json's value of `key`, or `fallback` (PBG's default) when absent.
// Corruption when present with another JSON type.
Result<bool> GetBool(const Json& c, const char* key, bool fallback) {
  auto it = c.find(key);
  if (it == c.end()) return fallback;
  if (!it->is_boolean())
    return Status::Corruption(std::string("config.json: '") + key + "' is not a boolean");
  return it->get<bool>();
}
Result<std::string> GetString(const Json& c, const char* key, const char* fallback,
                              const std::string& where) {
  auto it = c.find(key);
  if (it == c.end()) {
    if (fallback != nullptr) return std::string(fallback);
    return Status::Corruption("config.json: " + where + " has no '" + key + "'");
  }
  if (!it->is_string())
    return Status::Corruption("config.json: " + where + "'s '" + key + "' is not a string");
  return it->get<std::string>();
}

// What robocse keeps of a PBG config, all validated.
struct Config {
  std::string entity_type;
  uint32_t dim = 0;
  std::string op;  // linear, diagonal or complex_diagonal, the same for every relation
  bool global_emb = false;
  float init_scale = 1e-3f;
  std::string entity_path;
  // Dynamic relations: a left-hand and a right-hand operator per relation,
  // the relations named by dynamic_rel_names.json (read by ReadCheckpoint).
  bool dynamic = false;
  Vocabulary relations;
};

Result<Config> ParseConfig(const std::string& text) {
  Json c = Json::parse(text, nullptr, /*allow_exceptions=*/false);
  if (c.is_discarded() || !c.is_object()) return Status::Corruption("config.json is not a JSON object");
  Config out;

  auto dim = c.find("dimension");
  if (dim == c.end() || !dim->is_number_integer()) {
    return Status::Corruption("config.json: 'dimension' is missing or not an integer");
  }
  const int64_t d = dim->get<int64_t>();
  if (d < 2 || d > kMaxModelDim) {
    return Status::InvalidArgument("config.json: dimension " + std::to_string(d) +
                                   " is outside robocse's range [2, " + std::to_string(kMaxModelDim) + "]");
  }
  out.dim = static_cast<uint32_t>(d);

  auto ents = c.find("entities");
  if (ents == c.end() || !ents->is_object() || ents->empty()) {
    return Status::Corruption("config.json: 'entities' is missing or not a non-empty object");
  }
  if (ents->size() != 1) {
    std::string types;
    for (auto it = ents->begin(); it != ents->end(); ++it) types += (types.empty() ? "" : ", ") + it.key();
    return Status::InvalidArgument("config.json has " + std::to_string(ents->size()) + " entity types (" +
                                   types + "); robocse reads checkpoints with a single entity type");
  }
  out.entity_type = ents->begin().key();
  const Json& ent = ents->begin().value();
  const std::string where = "entity type '" + out.entity_type + "'";
  if (out.entity_type.empty() || out.entity_type.size() > 200 ||
      out.entity_type.find_first_of("/\\") != std::string::npos || out.entity_type == "." ||
      out.entity_type == "..") {
    return Status::Corruption("config.json: the entity type name '" + out.entity_type +
                              "' cannot name a file");
  }
  if (!ent.is_object()) return Status::Corruption("config.json: " + where + " is not an object");
  auto parts = ent.find("num_partitions");
  if (parts == ent.end() || !parts->is_number_integer()) {
    return Status::Corruption("config.json: " + where + " has no integer 'num_partitions'");
  }
  if (parts->get<int64_t>() != 1) {
    return Status::InvalidArgument("config.json: " + where + " has " + parts->dump() +
                                   " partitions; robocse reads unpartitioned checkpoints (num_partitions 1)");
  }
  ROBOCSE_ASSIGN_OR_RETURN(bool featurized, GetBool(ent, "featurized", false));
  if (featurized)
    return Status::InvalidArgument("config.json: " + where +
                                   " is featurized, which robocse does not support");
  if (auto ed = ent.find("dimension"); ed != ent.end() && !ed->is_null()) {
    if (!ed->is_number_integer() || ed->get<int64_t>() != d) {
      return Status::InvalidArgument("config.json: " + where + " overrides the dimension with " + ed->dump() +
                                     "; robocse needs one dimension for all entities");
    }
  }

  ROBOCSE_ASSIGN_OR_RETURN(std::string comparator, GetString(c, "comparator", "cos", "the config"));
  if (comparator != "dot") {
    return Status::InvalidArgument("config.json: comparator '" + comparator +
                                   "' is not supported; robocse's scores are PBG's 'dot' comparator");
  }
  ROBOCSE_ASSIGN_OR_RETURN(bool bias, GetBool(c, "bias", false));
  if (bias) return Status::InvalidArgument("config.json: 'bias' is true; robocse has no bias coordinate");
  if (auto mn = c.find("max_norm"); mn != c.end() && !mn->is_null()) {
    return Status::InvalidArgument("config.json: 'max_norm' is " + mn->dump() +
                                   "; PBG rescales rows above it when it looks them up, robocse does not");
  }
  ROBOCSE_ASSIGN_OR_RETURN(out.dynamic, GetBool(c, "dynamic_relations", false));
  ROBOCSE_ASSIGN_OR_RETURN(out.global_emb, GetBool(c, "global_emb", true));
  if (auto is = c.find("init_scale"); is != c.end()) {
    if (!is->is_number() || !std::isfinite(is->get<double>()) || is->get<double>() <= 0) {
      return Status::Corruption("config.json: 'init_scale' is not a positive number");
    }
    out.init_scale = static_cast<float>(is->get<double>());
  }
  if (auto ep = c.find("entity_path"); ep != c.end() && ep->is_string())
    out.entity_path = ep->get<std::string>();

  auto rels = c.find("relations");
  if (rels == c.end() || !rels->is_array() || rels->empty()) {
    return Status::Corruption("config.json: 'relations' is missing or not a non-empty list");
  }
  if (rels->size() > kMaxSnapshotRows) return Status::TooLarge("config.json lists too many relations");
  if (out.dynamic && rels->size() != 1) {
    return Status::Corruption("config.json: 'dynamic_relations' is true but 'relations' has " +
                              std::to_string(rels->size()) + " entries; PBG needs exactly one");
  }
  for (size_t i = 0; i < rels->size(); ++i) {
    const Json& r = (*rels)[i];
    const std::string at = "relation #" + std::to_string(i);
    if (!r.is_object()) return Status::Corruption("config.json: " + at + " is not an object");
    ROBOCSE_ASSIGN_OR_RETURN(std::string name, GetString(r, "name", nullptr, at));
    // With dynamic relations the one entry is a template, not a relation.
    if (!out.dynamic) {
      if (Status s = ValidateName(name); !s.ok()) {
        return Status::InvalidArgument("config.json: the name of " + at +
                                       " is not a valid robocse name: " + s.message());
      }
    }
    if (out.relations.Find(name)) {
      return Status::InvalidArgument("config.json: relation name '" + name + "' is used twice (#" +
                                     std::to_string(*out.relations.Find(name)) + " and #" +
                                     std::to_string(i) + ")");
    }
    const std::string rel = "relation '" + name + "' (#" + std::to_string(i) + ")";
    ROBOCSE_ASSIGN_OR_RETURN(std::string lhs, GetString(r, "lhs", nullptr, rel));
    ROBOCSE_ASSIGN_OR_RETURN(std::string rhs, GetString(r, "rhs", nullptr, rel));
    if (lhs != out.entity_type || rhs != out.entity_type) {
      return Status::Corruption("config.json: " + rel + " joins entity types '" + lhs + "' and '" + rhs +
                                "', not the declared '" + out.entity_type + "'");
    }
    ROBOCSE_ASSIGN_OR_RETURN(std::string op, GetString(r, "operator", "none", rel));
    if (op != "linear" && op != "diagonal" && op != "complex_diagonal") {
      return Status::InvalidArgument("config.json: " + rel + " uses operator '" + op +
                                     "', which no robocse model represents (supported: linear with the block "
                                     "structure of a robocse kind, diagonal, complex_diagonal)");
    }
    if (i == 0) {
      out.op = op;
    } else if (op != out.op) {
      return Status::InvalidArgument("config.json: " + rel + " uses operator '" + op +
                                     "' but relation #0 uses '" + out.op +
                                     "'; robocse needs one operator for every relation");
    }
    if (!out.dynamic) out.relations.Add(name);
  }
  if (out.op == "complex_diagonal" && out.dim % 2 != 0) {
    return Status::Corruption("config.json: complex_diagonal needs an even dimension, not " +
                              std::to_string(d));
  }
  return out;
}

Result<Vocabulary> ReadNames(const fs::path& path) {
  ROBOCSE_ASSIGN_OR_RETURN(std::string text, ReadWholeFile(path, kMaxNamesBytes));
  Json j = Json::parse(text, nullptr, /*allow_exceptions=*/false);
  text = {};
  if (j.is_discarded() || !j.is_array())
    return Status::Corruption(path.string() + " is not a JSON list of names");
  if (j.size() > kMaxSnapshotRows) return Status::TooLarge(path.string() + " holds too many names");
  Vocabulary v;
  for (size_t i = 0; i < j.size(); ++i) {
    if (!j[i].is_string())
      return Status::Corruption(path.string() + ": entry " + std::to_string(i) + " is not a string");
    const std::string& name = j[i].get_ref<const std::string&>();
    if (Status s = ValidateName(name); !s.ok()) {
      return Status::InvalidArgument(path.string() + ": entry " + std::to_string(i) +
                                     " is not a valid robocse name: " + s.message());
    }
    if (auto prev = v.Find(name)) {
      return Status::InvalidArgument(path.string() + ": name '" + name + "' appears twice (entries " +
                                     std::to_string(*prev) + " and " + std::to_string(i) + ")");
    }
    v.Add(name);
  }
  return v;
}

Result<Hid> OpenH5(const fs::path& path) {
  std::error_code ec;
  if (!fs::is_regular_file(path, ec))
    return Status::IOError("cannot read " + path.string() + ": no such file");
  const std::string file = path.string();
  if (H5Fis_hdf5(file.c_str()) <= 0) {
    H5Eclear2(H5E_DEFAULT);
    return Status::Corruption(file + " is not an HDF5 file");
  }
  Hid f(H5Fopen(file.c_str(), H5F_ACC_RDONLY, H5P_DEFAULT), H5Fclose);
  if (!f.ok()) return Status::Corruption("cannot open " + file + H5Reason());
  // PBG refuses a file without its format version (checkpoint_storage.py).
  const htri_t has = H5Aexists(f.get(), kFormatVersionAttr);
  if (has <= 0)
    return Status::Corruption(file + " has no '" + kFormatVersionAttr + "' attribute" + H5Reason());
  Hid attr(H5Aopen(f.get(), kFormatVersionAttr, H5P_DEFAULT), H5Aclose);
  Hid type(attr.ok() ? H5Aget_type(attr.get()) : -1, H5Tclose);
  Hid space(attr.ok() ? H5Aget_space(attr.get()) : -1, H5Sclose);
  int64_t version = 0;
  if (!type.ok() || !space.ok() || H5Tget_class(type.get()) != H5T_INTEGER ||
      H5Sget_simple_extent_npoints(space.get()) != 1 || H5Aread(attr.get(), H5T_NATIVE_INT64, &version) < 0) {
    return Status::Corruption(file + ": '" + kFormatVersionAttr + "' is not an integer" + H5Reason());
  }
  if (version != kFormatVersion) {
    return Status::InvalidArgument(file + " has format_version " + std::to_string(version) +
                                   "; robocse reads " + std::to_string(kFormatVersion));
  }
  return f;
}

// Opens the dataset `name` of `loc`, which must hold 32-bit floats; its
// shape goes to `dims`.
Result<Hid> OpenFloatDataset(hid_t loc, const std::string& name, const std::string& file,
                             std::vector<hsize_t>* dims) {
  Hid ds(H5Dopen2(loc, name.c_str(), H5P_DEFAULT), H5Dclose);
  if (!ds.ok()) return Status::Corruption(file + ": cannot open dataset " + name + H5Reason());
  Hid type(H5Dget_type(ds.get()), H5Tclose);
  if (!type.ok() || H5Tget_class(type.get()) != H5T_FLOAT || H5Tget_size(type.get()) != 4) {
    return Status::Corruption(file + ": dataset " + name + " does not hold float32 values");
  }
  Hid space(H5Dget_space(ds.get()), H5Sclose);
  const int rank = space.ok() ? H5Sget_simple_extent_ndims(space.get()) : -1;
  if (rank < 0 || rank > 3)
    return Status::Corruption(file + ": dataset " + name + " has an unexpected shape");
  dims->assign(static_cast<size_t>(rank), 0);
  if (H5Sget_simple_extent_dims(space.get(), dims->data(), nullptr) < 0) {
    return Status::Corruption(file + ": dataset " + name + " has an unreadable shape" + H5Reason());
  }
  return ds;
}

std::string ShapeString(const std::vector<hsize_t>& dims) {
  std::string s = "(";
  for (size_t i = 0; i < dims.size(); ++i) s += (i ? ", " : "") + std::to_string(dims[i]);
  return s + (dims.size() == 1 ? ",)" : ")");
}

// Reads n floats of an open dataset into out and checks they are finite.
Status ReadFloats(hid_t ds, float* out, size_t n, const std::string& name, const std::string& file) {
  if (n > 0 && H5Dread(ds, H5T_NATIVE_FLOAT, H5S_ALL, H5S_ALL, H5P_DEFAULT, out) < 0) {
    return Status::Corruption(file + ": cannot read dataset " + name + H5Reason());
  }
  for (size_t i = 0; i < n; ++i) {
    if (!std::isfinite(out[i])) {
      return Status::Corruption(file + ": dataset " + name + " holds a non-finite value at flat index " +
                                std::to_string(i));
    }
  }
  return Status::OK();
}

// Reads the dataset `name`, which must have exactly the shape `want`.
Status ReadExact(hid_t loc, const std::string& name, const std::vector<hsize_t>& want,
                 const std::string& file, float* out) {
  std::vector<hsize_t> dims;
  ROBOCSE_ASSIGN_OR_RETURN(Hid ds, OpenFloatDataset(loc, name, file, &dims));
  if (dims != want) {
    return Status::Corruption(file + ": dataset " + name + " has shape " + ShapeString(dims) + ", expected " +
                              ShapeString(want));
  }
  size_t n = 1;
  for (hsize_t d : want) n *= d;
  return ReadFloats(ds.get(), out, n, name, file);
}

// Every dataset (and named datatype) below `group`, as paths relative to it.
Status ListDatasets(hid_t group, const std::string& prefix, int depth, size_t limit, const std::string& file,
                    std::vector<std::string>* out) {
  if (depth > 8) return Status::Corruption(file + ": groups nest deeper than a PBG checkpoint's");
  H5G_info_t info;
  if (H5Gget_info(group, &info) < 0)
    return Status::Corruption(file + ": cannot list group " + prefix + H5Reason());
  for (hsize_t i = 0; i < info.nlinks; ++i) {
    const ssize_t len =
        H5Lget_name_by_idx(group, ".", H5_INDEX_NAME, H5_ITER_INC, i, nullptr, 0, H5P_DEFAULT);
    if (len <= 0 || len > 4096)
      return Status::Corruption(file + ": unreadable link name in " + prefix + H5Reason());
    std::string name(static_cast<size_t>(len), '\0');
    H5Lget_name_by_idx(group, ".", H5_INDEX_NAME, H5_ITER_INC, i, name.data(), static_cast<size_t>(len) + 1,
                       H5P_DEFAULT);
    const std::string path = prefix + name;
    Hid obj(H5Oopen(group, name.c_str(), H5P_DEFAULT), H5Oclose);
    if (!obj.ok()) return Status::Corruption(file + ": cannot open " + path + H5Reason());
    if (H5Iget_type(obj.get()) == H5I_GROUP) {
      ROBOCSE_RETURN_IF_ERROR(ListDatasets(obj.get(), path + "/", depth + 1, limit, file, out));
    } else {
      out->push_back(path);
      if (out->size() > limit)
        return Status::Corruption(file + ": more datasets than a PBG model file holds");
    }
  }
  return Status::OK();
}

// The d stored numbers of a robocse relation of `real_dims` real
// coordinates whose W_r is the dense d x d matrix `a`, or InvalidArgument
// saying which entry breaks the block structure. row: out, size d.
Status RowFromDense(const float* a, uint32_t d, uint32_t real_dims, float* row) {
  auto at = [&](uint32_t i, uint32_t j) { return a[size_t{i} * d + j]; };
  auto entry = [&](uint32_t i, uint32_t j) {
    char buf[96];
    std::snprintf(buf, sizeof(buf), "entry (%u, %u) = %.9g", i, j, static_cast<double>(at(i, j)));
    return std::string(buf);
  };
  for (uint32_t i = 0; i < real_dims; ++i) row[i] = at(i, i);
  for (uint32_t j = real_dims; j + 1 < d; j += 2) {
    if (at(j, j) != at(j + 1, j + 1) || at(j, j + 1) != -at(j + 1, j)) {
      return Status::InvalidArgument("the 2x2 block at (" + std::to_string(j) + ", " + std::to_string(j) +
                                     ") is not of the form [[a, -b], [b, a]]: " + entry(j, j) + ", " +
                                     entry(j, j + 1) + ", " + entry(j + 1, j) + ", " + entry(j + 1, j + 1));
    }
    row[j] = at(j, j);
    row[j + 1] = at(j + 1, j);
  }
  for (uint32_t i = 0; i < d; ++i) {
    // Columns inside row i's block: i itself when real, else its pair.
    const uint32_t lo = i < real_dims ? i : real_dims + ((i - real_dims) & ~uint32_t{1});
    const uint32_t hi = i < real_dims ? i : lo + 1;
    for (uint32_t j = 0; j < d; ++j) {
      if ((j < lo || j > hi) && at(i, j) != 0.0f) {
        return Status::InvalidArgument(entry(i, j) + " lies outside the block-diagonal structure");
      }
    }
  }
  return Status::OK();
}

// The d stored numbers of a relation from the values of its PBG operator
// (OperatorValues of `param_kind`; `transposed`: of W_r^T), for a robocse
// kind of `real_dims` real coordinates; InvalidArgument when a linear
// operator lacks that kind's block structure. row: out, size d.
Status RowFromValues(ModelKind param_kind, const std::vector<std::vector<float>>& values, uint32_t d,
                     uint32_t real_dims, bool transposed, float* row) {
  switch (param_kind) {
    case ModelKind::kAnalogy: {
      if (!transposed) return RowFromDense(values[0].data(), d, real_dims, row);
      std::vector<float> a = values[0];
      for (uint32_t i = 0; i < d; ++i)
        for (uint32_t j = i + 1; j < d; ++j) std::swap(a[size_t{i} * d + j], a[size_t{j} * d + i]);
      return RowFromDense(a.data(), d, real_dims, row);
    }
    case ModelKind::kDistMult:
      std::copy(values[0].begin(), values[0].end(), row);
      return Status::OK();
    case ModelKind::kComplEx:
      for (uint32_t k = 0; k < d / 2; ++k) {
        row[2 * k] = values[0][k];
        row[2 * k + 1] = transposed ? -values[1][k] : values[1][k];
      }
      return Status::OK();
  }
  return Status::OK();
}

// Model::real_dims() of a kind and dimension. REQUIRES: valid options.
uint32_t RealDimsOf(ModelKind kind, uint32_t dim) {
  ModelOptions o;
  o.kind = kind;
  o.dim = dim;
  auto m = Model::Create(o, 0, 0, 0);
  return m.ok() ? m->real_dims() : 0;
}

}  // namespace

const char* OperatorName(ModelKind kind) {
  switch (kind) {
    case ModelKind::kAnalogy:
      return "linear";
    case ModelKind::kDistMult:
      return "diagonal";
    case ModelKind::kComplEx:
      return "complex_diagonal";
  }
  return "linear";
}

Status WriteCheckpoint(const Snapshot& snap, const std::string& out_dir) {
  QuietHdf5();
  std::error_code ec;
  const fs::path dir = fs::absolute(out_dir, ec);
  if (ec) return Status::IOError("cannot resolve " + out_dir + ": " + ec.message());
  const Model& m = snap.model();
  const uint32_t d = m.dim();
  const std::string type = kEntityType;
  const std::string config = ConfigJson(snap, dir.string()).dump(4, ' ', kEnsureAscii);

  // Entity rows in PBG's layout: ComplEx moves from interleaved (re, im)
  // pairs to the real half then the imaginary half.
  std::vector<float> permuted;
  const float* entities = m.entity_table();
  if (m.kind() == ModelKind::kComplEx) {
    permuted.resize(m.num_entities() * d);
    const uint32_t half = d / 2;
    for (size_t e = 0; e < m.num_entities(); ++e) {
      const float* src = m.entity(static_cast<EntityId>(e));
      float* dst = permuted.data() + e * d;
      for (uint32_t k = 0; k < half; ++k) {
        dst[k] = src[2 * k];
        dst[half + k] = src[2 * k + 1];
      }
    }
    entities = permuted.data();
  }
  const fs::path emb_path = dir / EmbeddingsFile(type, kWrittenVersion);
  ROBOCSE_RETURN_IF_ERROR(WriteH5File(emb_path, config, [&](hid_t f) {
    return WriteFloatDataset(f, kEmbeddingsDataset, entities, {m.num_entities(), d}, "", emb_path.string());
  }));

  const fs::path model_path = dir / ModelFile(kWrittenVersion);
  ROBOCSE_RETURN_IF_ERROR(WriteH5File(model_path, config, [&](hid_t f) -> Status {
    // h5py's track_order=True, as PBG creates the group.
    Hid gcpl(H5Pcreate(H5P_GROUP_CREATE), H5Pclose);
    if (!gcpl.ok() ||
        H5Pset_link_creation_order(gcpl.get(), H5P_CRT_ORDER_TRACKED | H5P_CRT_ORDER_INDEXED) < 0) {
      return Status::IOError("cannot write " + model_path.string() + H5Reason());
    }
    Hid g(H5Gcreate2(f, kModelGroup, H5P_DEFAULT, gcpl.get(), H5P_DEFAULT), H5Gclose);
    if (!g.ok()) return Status::IOError("cannot write " + model_path.string() + H5Reason());
    if (!m.reciprocal()) {
      return WriteOperators(g.get(), "rhs", m, m.relation_table(), false, false, model_path.string());
    }
    // PBG's dynamic relations score a tail query (h, r, ?) as
    // dot(lhs_op_r(e_h), e_t) and a head query (?, r, t) as
    // dot(e_h, rhs_op_r(e_t)): lhs_op_r = W_r^T, rhs_op_r = W_{r^-1}^T.
    ROBOCSE_RETURN_IF_ERROR(
        WriteOperators(g.get(), "lhs", m, m.relation_table(), true, true, model_path.string()));
    return WriteOperators(g.get(), "rhs", m, m.inverse_relation_table(), true, true, model_path.string());
  }));

  ROBOCSE_RETURN_IF_ERROR(
      WriteTextFile(dir / NamesFile(type), Json(snap.entities().names()).dump(4, ' ', kEnsureAscii) + "\n"));
  ROBOCSE_RETURN_IF_ERROR(WriteTextFile(dir / CountFile(type), std::to_string(m.num_entities()) + "\n"));
  ROBOCSE_RETURN_IF_ERROR(WriteTextFile(dir / kDynamicNamesFile,
                                        Json(snap.relations().names()).dump(4, ' ', kEnsureAscii) + "\n"));
  if (m.reciprocal()) {
    ROBOCSE_RETURN_IF_ERROR(
        WriteTextFile(dir / kDynamicCountFile, std::to_string(m.num_relations()) + "\n"));
  }
  ROBOCSE_RETURN_IF_ERROR(WriteTextFile(dir / "config.json", config + "\n"));
  return WriteTextFile(dir / "checkpoint_version.txt", std::to_string(kWrittenVersion) + "\n");
}

Result<std::shared_ptr<const Snapshot>> ReadCheckpoint(const std::string& dir_name) {
  QuietHdf5();
  const fs::path dir = dir_name;
  ROBOCSE_ASSIGN_OR_RETURN(const int version, ReadVersion(dir));
  ROBOCSE_ASSIGN_OR_RETURN(std::string config_text, ReadWholeFile(dir / "config.json", kMaxConfigBytes));
  ROBOCSE_ASSIGN_OR_RETURN(Config cfg, ParseConfig(config_text));
  const uint32_t d = cfg.dim;

  // Names: beside the checkpoint, or where PBG's importer put them.
  std::error_code ec;
  auto locate = [&](const std::string& file) -> Result<fs::path> {
    fs::path path = dir / file;
    if (!fs::exists(path, ec) && !cfg.entity_path.empty()) {
      const fs::path alt = fs::path(cfg.entity_path) / file;
      if (fs::exists(alt, ec)) path = alt;
    }
    if (!fs::exists(path, ec)) {
      return Status::IOError("no " + file + " in " + dir.string() +
                             (cfg.entity_path.empty() ? "" : " or in the config's entity_path " + cfg.entity_path));
    }
    return path;
  };
  ROBOCSE_ASSIGN_OR_RETURN(fs::path names_path, locate(NamesFile(cfg.entity_type)));
  ROBOCSE_ASSIGN_OR_RETURN(Vocabulary entities, ReadNames(names_path));
  if (cfg.dynamic) {
    // The relations of dynamic relations are named in their own file, and
    // PBG reads their number from dynamic_rel_count.txt.
    ROBOCSE_ASSIGN_OR_RETURN(fs::path rel_names, locate(kDynamicNamesFile));
    ROBOCSE_ASSIGN_OR_RETURN(cfg.relations, ReadNames(rel_names));
    if (cfg.relations.size() == 0) return Status::Corruption(rel_names.string() + " names no relation");
    if (auto count_path = locate(kDynamicCountFile); count_path.ok()) {
      ROBOCSE_ASSIGN_OR_RETURN(std::string count, ReadWholeFile(*count_path, 64));
      if (std::strtoull(count.c_str(), nullptr, 10) != cfg.relations.size()) {
        return Status::Corruption(count_path->string() + " says " + count.substr(0, count.find('\n')) +
                                  " relations but " + rel_names.string() + " names " +
                                  std::to_string(cfg.relations.size()));
      }
    }
  }
  const size_t num_relations = cfg.relations.size();

  // Entity embeddings: shape checked against the names before reading.
  const fs::path emb_path = dir / EmbeddingsFile(cfg.entity_type, version);
  const std::string emb_file = emb_path.string();
  ROBOCSE_ASSIGN_OR_RETURN(Hid emb_h5, OpenH5(emb_path));
  std::vector<hsize_t> dims;
  ROBOCSE_ASSIGN_OR_RETURN(Hid emb_ds, OpenFloatDataset(emb_h5.get(), kEmbeddingsDataset, emb_file, &dims));
  if (dims.size() != 2 || dims[1] != d) {
    return Status::Corruption(emb_file + ": dataset embeddings has shape " + ShapeString(dims) +
                              ", expected (" + std::to_string(entities.size()) + ", " + std::to_string(d) +
                              ")");
  }
  if (dims[0] != entities.size()) {
    return Status::Corruption(emb_file + " holds " + std::to_string(dims[0]) + " rows but " +
                              names_path.string() + " names " + std::to_string(entities.size()) +
                              " entities");
  }
  const size_t num_entities = entities.size();
  if (num_entities == 0) return Status::InvalidArgument(emb_file + " holds no entities");

  // The model file: every dataset it holds must be one robocse reads, so
  // nothing that changes PBG's scores is dropped silently.
  const fs::path model_path = dir / ModelFile(version);
  const std::string model_file = model_path.string();
  ROBOCSE_ASSIGN_OR_RETURN(Hid model_h5, OpenH5(model_path));
  if (H5Lexists(model_h5.get(), kModelGroup, H5P_DEFAULT) <= 0) {
    return Status::Corruption(model_file + " has no '" + kModelGroup + "' group" + H5Reason());
  }
  Hid group(H5Gopen2(model_h5.get(), kModelGroup, H5P_DEFAULT), H5Gclose);
  if (!group.ok())
    return Status::Corruption(model_file + ": '" + kModelGroup + "' is not a group" + H5Reason());
  // The operator's kind of parameters: `linear` may be any robocse kind.
  const ModelKind param_kind = cfg.op == "linear"     ? ModelKind::kAnalogy
                               : cfg.op == "diagonal" ? ModelKind::kDistMult
                                                      : ModelKind::kComplEx;
  const auto params = OperatorParams(param_kind, d, cfg.dynamic);
  // Dynamic relations: a left-hand and a right-hand operator each
  // (docs/interop.md), else the right-hand one.
  const std::vector<const char*> sides =
      cfg.dynamic ? std::vector<const char*>{"lhs", "rhs"} : std::vector<const char*>{"rhs"};
  std::set<std::string> expected;
  for (const char* side : sides) {
    for (size_t i = 0; i < (cfg.dynamic ? 1 : num_relations); ++i) {
      for (const auto& p : params) expected.insert(OperatorDataset(i, side, p.first));
    }
  }
  if (cfg.global_emb) expected.insert(GlobalEmbeddingDataset(cfg.entity_type));
  std::vector<std::string> found;
  ROBOCSE_RETURN_IF_ERROR(
      ListDatasets(group.get(), "", 0, expected.size() + kMaxModelDatasets, model_file, &found));
  for (const std::string& name : found) {
    if (!expected.count(name)) {
      return Status::InvalidArgument(model_file + " holds model/" + name +
                                     ", which the config does not explain and robocse does not read");
    }
  }
  if (found.size() != expected.size()) {
    const std::set<std::string> have(found.begin(), found.end());
    for (const std::string& name : expected) {
      if (!have.count(name)) return Status::Corruption(model_file + " has no dataset model/" + name);
    }
  }

  // Each side's operator values, per relation and parameter.
  std::vector<std::vector<std::vector<float>>> values[2];
  for (size_t s = 0; s < sides.size(); ++s) {
    values[s].assign(num_relations, std::vector<std::vector<float>>(params.size()));
    for (size_t p = 0; p < params.size(); ++p) {
      size_t per = 1;
      for (hsize_t x : params[p].second) per *= x;
      if (!cfg.dynamic) {
        for (size_t i = 0; i < num_relations; ++i) {
          values[s][i][p].resize(per);
          ROBOCSE_RETURN_IF_ERROR(ReadExact(group.get(), OperatorDataset(i, sides[s], params[p].first),
                                            params[p].second, model_file, values[s][i][p].data()));
        }
        continue;
      }
      std::vector<hsize_t> dims = params[p].second;
      dims.insert(dims.begin(), static_cast<hsize_t>(num_relations));
      std::vector<float> all(per * num_relations);
      ROBOCSE_RETURN_IF_ERROR(
          ReadExact(group.get(), OperatorDataset(0, sides[s], params[p].first), dims, model_file, all.data()));
      for (size_t i = 0; i < num_relations; ++i) {
        values[s][i][p].assign(all.begin() + static_cast<long>(i * per),
                               all.begin() + static_cast<long>((i + 1) * per));
      }
    }
  }

  // Relation rows. A linear operator becomes the first kind, in the order
  // DistMult, ANALOGY, ComplEx, whose block structure every relation (of
  // every side) has. Dynamic operators are the transposes (docs/interop.md):
  // lhs = W_r^T, rhs = W_{r^-1}^T.
  const ModelKind kinds[] = {ModelKind::kDistMult, ModelKind::kAnalogy, ModelKind::kComplEx};
  std::vector<ModelKind> candidates;
  if (cfg.op == "linear") {
    candidates.assign(std::begin(kinds), std::end(kinds));
  } else {
    candidates = {param_kind};
  }
  ModelKind kind = param_kind;
  std::vector<float> tables[2];
  std::string misfits;
  bool fitted = false;
  for (ModelKind k : candidates) {
    ModelOptions o;
    o.kind = k;
    o.dim = d;
    Status valid = ValidateModelOptions(o);
    if (!valid.ok()) {
      misfits += (misfits.empty() ? "" : "; ") + std::string(ModelKindName(k)) + ": " + valid.message();
      continue;
    }
    const uint32_t rd = RealDimsOf(k, d);
    Status fit = Status::OK();
    for (size_t s = 0; s < sides.size() && fit.ok(); ++s) {
      tables[s].assign(num_relations * d, 0.0f);
      for (size_t i = 0; i < num_relations && fit.ok(); ++i) {
        fit = RowFromValues(param_kind, values[s][i], d, rd, cfg.dynamic, tables[s].data() + i * d);
        if (!fit.ok()) {
          fit = Status::InvalidArgument(std::string(ModelKindName(k)) + ": " +
                                        (cfg.dynamic ? std::string(sides[s]) + " operator of " : "") +
                                        "relation '" + std::string(cfg.relations.Name(static_cast<uint32_t>(i))) + "' (#" +
                                        std::to_string(i) + "): " + fit.message());
        }
      }
    }
    if (fit.ok()) {
      kind = k;
      fitted = true;
      break;
    }
    misfits += (misfits.empty() ? "" : "; ") + fit.message();
  }
  if (!fitted) {
    return Status::InvalidArgument(model_file +
                                   ": the linear operators lack the block structure of every robocse kind, "
                                   "so they cannot be imported exactly; " +
                                   misfits);
  }
  std::vector<float> relations = std::move(tables[0]);
  std::vector<float> inverse_relations = cfg.dynamic ? std::move(tables[1]) : std::vector<float>{};
  std::vector<float> global(cfg.global_emb ? d : 0);
  if (cfg.global_emb) {
    ROBOCSE_RETURN_IF_ERROR(
        ReadExact(group.get(), GlobalEmbeddingDataset(cfg.entity_type), {d}, model_file, global.data()));
  }

  // Everything is consistent: read the entity table.
  std::vector<float> table(num_entities * d);
  ROBOCSE_RETURN_IF_ERROR(ReadFloats(emb_ds.get(), table.data(), table.size(), kEmbeddingsDataset, emb_file));
  if (cfg.global_emb) {
    // PBG adds the type's global embedding to every row before the operator.
    for (size_t e = 0; e < num_entities; ++e) {
      float* row = table.data() + e * d;
      for (uint32_t j = 0; j < d; ++j) row[j] += global[j];
    }
    for (size_t i = 0; i < table.size(); ++i) {
      if (!std::isfinite(table[i])) {
        return Status::Corruption(emb_file + ": row " + std::to_string(i / d) +
                                  " plus the global embedding is not finite");
      }
    }
  }
  if (kind == ModelKind::kComplEx && cfg.op == "complex_diagonal") {
    // PBG's real half then imaginary half -> robocse's (re, im) pairs.
    const uint32_t half = d / 2;
    std::vector<float> row(d);
    for (size_t e = 0; e < num_entities; ++e) {
      float* r = table.data() + e * d;
      for (uint32_t k = 0; k < half; ++k) {
        row[2 * k] = r[k];
        row[2 * k + 1] = r[half + k];
      }
      std::copy(row.begin(), row.end(), r);
    }
  }

  ModelOptions options;
  options.kind = kind;
  options.dim = d;
  options.init_scale = cfg.init_scale;
  options.reciprocal = cfg.dynamic;
  ROBOCSE_ASSIGN_OR_RETURN(Model model, Model::FromTables(options, num_entities, num_relations,
                                                          std::move(table), std::move(relations),
                                                          std::move(inverse_relations)));
  SnapshotMeta meta;
  meta.created_unix_ms = std::chrono::duration_cast<std::chrono::milliseconds>(
                             std::chrono::system_clock::now().time_since_epoch())
                             .count();
  auto& hp = meta.hyperparameters;
  hp["origin"] = std::string("pbg");
  hp["pbg_checkpoint"] = fs::absolute(dir, ec).string();
  hp["pbg_version"] = static_cast<double>(version);
  hp["pbg_operator"] = cfg.op;
  hp["pbg_global_emb"] = cfg.global_emb ? 1.0 : 0.0;
  hp["init_scale"] = static_cast<double>(cfg.init_scale);
  return std::make_shared<const Snapshot>(std::move(meta), std::move(entities), std::move(cfg.relations),
                                          std::move(model));
}

}  // namespace robocse::cli::pbg
