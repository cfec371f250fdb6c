// PyTorch-BigGraph (PBG) checkpoints: robocse's models written as, and read
// from, the checkpoint folder PBG's trainer writes (docs/interop.md).
//
// A checkpoint of version N is a folder holding
//   checkpoint_version.txt               "N\n"
//   config.json                          PBG's ConfigSchema as JSON
//   embeddings_<type>_<part>.vN.h5       dataset "embeddings", float32 rows x d
//   model.vN.h5                          group "model": the relation operators,
//                                        "relations/<i>/operator/rhs/<param>"
//   entity_names_<type>_<part>.json      the entity names, row order (PBG's
//                                        importers write it in entity_path)
// PBG scores an edge (h, r, t) as comparator(e_h, op_r(e_t)). With the
// `dot` comparator and no bias or max_norm, robocse's kinds map exactly
// (a global embedding is added to every entity row, as PBG does):
//   ANALOGY  -> `linear`, linear_transformation = W_r as a dense d x d matrix
//   DistMult -> `diagonal`, diagonal = r
//   ComplEx  -> `complex_diagonal`, real/imag = (a_k)/(b_k); entity vectors
//               go from robocse's interleaved (re, im) pairs to PBG's real
//               half then imaginary half.
// A model with reciprocal relations is PBG's dynamic relations: a tail
// query through lhs_op_r = W_r^T, a head query through rhs_op_r =
// W_{r^-1}^T (docs/interop.md).
//
// Not thread-safe (the HDF5 library is built without thread-safety).
#pragma once

#include <memory>
#include <string>

#include "robocse/snapshot.h"
#include "robocse/status.h"

namespace robocse::cli::pbg {

// The entity type robocse writes, in one partition (it reads any single,
// unpartitioned entity type).
inline constexpr const char* kEntityType = "entity";
// The checkpoint version written by WriteCheckpoint.
inline constexpr int kWrittenVersion = 1;
// PBG's "format_version" attribute of its HDF5 files (checkpoint_storage.py).
inline constexpr int kFormatVersion = 1;

// The PBG operator `kind` is written as: "linear", "diagonal" or
// "complex_diagonal".
const char* OperatorName(ModelKind kind);

// Writes `snapshot` as a PBG checkpoint of version kWrittenVersion into the
// existing folder `dir` (replacing the files of the same names;
// checkpoint_version.txt is written last, as PBG commits a checkpoint).
// IOError naming the file when one cannot be written.
Status WriteCheckpoint(const Snapshot& snapshot, const std::string& dir);

// Reads the PBG checkpoint in `dir` as a snapshot (version 0, never trained
// by robocse). The entity names are read from `dir`, or else from the
// config's entity_path. Everything read is validated before the tables are
// allocated: shapes, counts, names (valid, distinct, as many as rows),
// finite values. Dynamic relations give a model with reciprocal relations. A `linear` checkpoint becomes the first of DistMult,
// ANALOGY, ComplEx whose block structure every matrix has exactly. InvalidArgument naming the unsupported
// thing for a checkpoint robocse cannot represent exactly (another comparator, bias, max_norm, several
// entity types or partitions, an operator other than linear/diagonal/complex_diagonal, a
// linear operator without the block structure of a robocse kind), Corruption for damaged or inconsistent
// files, IOError for files that cannot be read.
Result<std::shared_ptr<const Snapshot>> ReadCheckpoint(const std::string& dir);

}  // namespace robocse::cli::pbg
