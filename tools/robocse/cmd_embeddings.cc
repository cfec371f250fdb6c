// `robocse embeddings`: a snapshot's vectors as NumPy arrays (or TSV) with
// id-to-name files, in the layout DGL-KE and PyKEEN users load with NumPy,
// or as a PyTorch-BigGraph checkpoint (pbg.h).
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <memory>

#include "pbg.h"
#include "robocse/client.h"
#include "robocse/command.h"
#include "robocse/snapshot.h"

namespace robocse::cli {
namespace {

// A version 1.0 .npy file of a C-order float32 matrix (little-endian).
Status WriteNpy(const std::string& path, const float* data, size_t rows, size_t cols) {
  std::string header = "{'descr': '<f4', 'fortran_order': False, 'shape': (" + std::to_string(rows) + ", " +
                       std::to_string(cols) + "), }";
  // Magic (6) + version (2) + header length (2) + header, padded with
  // spaces and a newline to a multiple of 64 bytes.
  size_t total = 10 + header.size() + 1;
  header.append((64 - total % 64) % 64, ' ');
  header += '\n';
  std::ofstream f(path, std::ios::binary | std::ios::trunc);
  const char magic[8] = {'\x93', 'N', 'U', 'M', 'P', 'Y', 1, 0};
  f.write(magic, 8);
  const auto len = static_cast<uint16_t>(header.size());
  const char len_le[2] = {static_cast<char>(len & 0xff), static_cast<char>(len >> 8)};
  f.write(len_le, 2);
  f.write(header.data(), static_cast<std::streamsize>(header.size()));
  static_assert(std::endian::native == std::endian::little, "the .npy writer assumes a little-endian host");
  f.write(reinterpret_cast<const char*>(data), static_cast<std::streamsize>(rows * cols * sizeof(float)));
  f.flush();
  if (!f) return Status::IOError("cannot write " + path);
  return Status::OK();
}

Status WriteNames(const std::string& path, const Vocabulary& v) {
  std::ofstream f(path, std::ios::trunc);
  for (size_t i = 0; i < v.size(); ++i) f << i << '\t' << v.Name(static_cast<uint32_t>(i)) << '\n';
  f.flush();
  if (!f) return Status::IOError("cannot write " + path);
  return Status::OK();
}

Status WriteVectorsTsv(const std::string& path, const float* data, size_t rows, size_t cols) {
  std::ofstream f(path, std::ios::trunc);
  char buf[32];
  for (size_t i = 0; i < rows; ++i) {
    for (size_t j = 0; j < cols; ++j) {
      std::snprintf(buf, sizeof(buf), "%.9g", data[i * cols + j]);
      if (j) f << '\t';
      f << buf;
    }
    f << '\n';
  }
  f.flush();
  if (!f) return Status::IOError("cannot write " + path);
  return Status::OK();
}

struct EmbeddingsArgs {
  std::string model;
  std::string connect;
  std::optional<uint64_t> version;
  double timeout_s = 30;
  std::string server_key;
  std::string key_file;
  std::string out;
  std::string format = "npy";
};

Command reg("embeddings",
            "Write a model's entity and relation vectors as .npy (or TSV) files with id-to-name files, or as a "
            "PyTorch-BigGraph checkpoint",
            [](CLI::App& app) {
  auto a = std::make_shared<EmbeddingsArgs>();
  auto* model = app.add_option("--model", a->model, "a model or snapshot file");
  auto* connect = app.add_option("--connect", a->connect,
                                 "take the snapshot from this running daemon instead (several endpoints "
                                 "separated by commas: the next one is asked when one does not answer)");
  model->excludes(connect);
  app.add_option("--version", a->version, "with --connect: a retained snapshot version (default: the latest)");
  app.add_option("--timeout", a->timeout_s, "with --connect: seconds to wait for the export")->capture_default_str();
  auto* server_key = app.add_option("--server-key", a->server_key,
                                    "with --connect: the daemon's CURVE public key (Z85): connect with CurveZMQ");
  auto* key_file =
      app.add_option("--key-file", a->key_file, "with --server-key: this client's key pair file (robocse keygen)");
  server_key->needs(key_file);
  key_file->needs(server_key);
  app.add_option("--out", a->out, "the folder to write")->required();
  app.add_option("--format", a->format, "npy, tsv, or pbg (a PyTorch-BigGraph checkpoint folder, docs/interop.md)")
      ->capture_default_str()
      ->check(CLI::IsMember({"npy", "tsv", "pbg"}));
  return [a] {
    if (a->model.empty() == a->connect.empty()) {
      std::fprintf(stderr, "robocse embeddings: give --model FILE or --connect ENDPOINT\n");
      return kExitUsage;
    }
    std::shared_ptr<const Snapshot> snap;
    if (!a->model.empty()) {
      auto s = ReadSnapshotFile(a->model);
      if (!s.ok()) {
        std::fprintf(stderr, "robocse embeddings: %s\n", s.status().ToString().c_str());
        return kExitFailure;
      }
      snap = *s;
    } else {
      ClientOptions o;
      o.endpoint = a->connect;
      o.timeout_ms = static_cast<int>(a->timeout_s * 1000);
      if (!a->server_key.empty()) {
        o.curve_server_key = a->server_key;
        Status k = LoadClientKeyFile(a->key_file, &o);
        if (!k.ok()) {
          std::fprintf(stderr, "robocse embeddings: %s\n", k.ToString().c_str());
          return kExitFailure;
        }
      }
      auto client = Client::Create(o);
      if (!client.ok()) {
        std::fprintf(stderr, "robocse embeddings: %s\n", client.status().ToString().c_str());
        return kExitUsage;
      }
      auto r = (*client)->Export(a->version);
      if (!r.ok()) {
        std::fprintf(stderr, "robocse embeddings: %s\n", r.status().ToString().c_str());
        return r.status().code() == StatusCode::kUnavailable ? kExitUnavailable : kExitFailure;
      }
      auto s = DecodeSnapshot(r->data);
      if (!s.ok()) {
        std::fprintf(stderr, "robocse embeddings: %s\n", s.status().ToString().c_str());
        return kExitFailure;
      }
      snap = *s;
    }
    std::error_code ec;
    std::filesystem::create_directories(a->out, ec);
    if (ec) {
      std::fprintf(stderr, "robocse embeddings: cannot create %s: %s\n", a->out.c_str(), ec.message().c_str());
      return kExitFailure;
    }
    const Model& m = snap->model();
    const std::string dir = a->out + "/";
    Status s;
    if (a->format == "pbg") {
      s = pbg::WriteCheckpoint(*snap, a->out);
      if (!s.ok()) {
        std::fprintf(stderr, "robocse embeddings: %s\n", s.ToString().c_str());
        return kExitFailure;
      }
      std::printf("%zu entities and %zu relations of dimension %u (snapshot v%llu) written to %s as a "
                  "PyTorch-BigGraph checkpoint (operator %s%s)\n",
                  m.num_entities(), m.num_relations(), m.dim(),
                  static_cast<unsigned long long>(snap->meta().version), a->out.c_str(),
                  pbg::OperatorName(m.kind()),
                  m.reciprocal() ? ", dynamic relations: lhs W_r^T, rhs W_{r^-1}^T" : "");
      return kExitOk;
    }
    if (a->format == "npy") {
      s = WriteNpy(dir + "entities.npy", m.entity_table(), m.num_entities(), m.dim());
      if (s.ok()) s = WriteNpy(dir + "relations.npy", m.relation_table(), m.num_relations(), m.dim());
      if (s.ok() && m.reciprocal()) {
        s = WriteNpy(dir + "inverse_relations.npy", m.inverse_relation_table(), m.num_relations(), m.dim());
      }
    } else {
      s = WriteVectorsTsv(dir + "entities_vectors.tsv", m.entity_table(), m.num_entities(), m.dim());
      if (s.ok()) s = WriteVectorsTsv(dir + "relations_vectors.tsv", m.relation_table(), m.num_relations(), m.dim());
      if (s.ok() && m.reciprocal()) {
        s = WriteVectorsTsv(dir + "inverse_relations_vectors.tsv", m.inverse_relation_table(), m.num_relations(),
                            m.dim());
      }
    }
    if (s.ok()) s = WriteNames(dir + "entities.tsv", snap->entities());
    if (s.ok()) s = WriteNames(dir + "relations.tsv", snap->relations());
    if (s.ok()) {
      std::ofstream f(dir + "model.json", std::ios::trunc);
      f << "{\n  \"kind\": \"" << ModelKindName(m.kind()) << "\",\n  \"dim\": " << m.dim()
        << ",\n  \"real_dims\": " << m.real_dims() << ",\n  \"version\": " << snap->meta().version
        << ",\n  \"entities\": " << m.num_entities() << ",\n  \"relations\": " << m.num_relations()
        << ",\n  \"reciprocal\": " << (m.reciprocal() ? "true" : "false")
        << ",\n  \"score\": \"f(h,r,t) = sum_i<real_dims h_i r_i t_i + sum over complex pairs (a,b) at "
           "j=real_dims+2k: Re(conj(h_j + i h_j+1) (r_j + i r_j+1) (t_j + i t_j+1))\""
        << (m.reciprocal() ? ",\n  \"head_query\": \"(?, r, t) is scored f(t, r^-1, h), r^-1 being row r of "
                             "inverse_relations\""
                           : "")
        << "\n}\n";
      if (!f) s = Status::IOError("cannot write " + dir + "model.json");
    }
    if (!s.ok()) {
      std::fprintf(stderr, "robocse embeddings: %s\n", s.ToString().c_str());
      return kExitFailure;
    }
    std::printf("%zu entity and %zu relation vectors of dimension %u (snapshot v%llu) written to %s\n",
                m.num_entities(), m.num_relations(), m.dim(),
                static_cast<unsigned long long>(snap->meta().version), a->out.c_str());
    return kExitOk;
  };
});

}  // namespace
}  // namespace robocse::cli
