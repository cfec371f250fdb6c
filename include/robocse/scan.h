// Exact answers to entity queries from a compact scan of the entity table.
//
// A CompactTable is an 8-bit copy of a model's entity table: each row v_e
// is stored as codes c_e in [-127, 127] (kept offset by +128, as bytes)
// with one scale s_e (v_e ~ s_e c_e), beside two error terms,
// ||v_e - s_e c_e|| and ||v_e||: dim + 12 bytes a row (dim rounded up to
// 4), against 4 dim. The codes are laid out in tiles of 16 rows: a tile
// holds, for each group of 4 dimensions in turn, those 4 codes of each of
// its 16 rows (64 bytes), so that one 64-byte load holds a group of 16 rows
// and one multiply-add of it against 4 broadcast query codes adds to 16
// rows' dot products at once, with no sum across a register. A query vector
// q is quantized the same way (q ~ s_q c_q). The compact score
// s_q s_e <c_q, c_e> is then within
//   err_e = ||s_q c_q|| ||v_e - s_e c_e|| + ||q - s_q c_q|| ||v_e||
//           + (float rounding of both scores, bounded through ||v_e||)
// of the served float32 score <q, v_e> (Cauchy-Schwarz on the two
// quantization residuals). The bound is each row's own, so a table built
// for a snapshot holds for every row of it, and rows of a newer snapshot get
// their terms when its table is built.
//
// AnswerEntityQueries ranks with it exactly: with tau the k-th best lower
// bound (compact - err) among the rows `exclude` keeps (tracked during the
// scan, so it only rises), no row whose upper
// bound (compact + err) is below tau can be in the top k (k kept rows beat
// it strictly), so only the rows at or above tau are re-scored from float32
// by the same code as Model::ScoreTails / ScoreHeads, and the top k among
// them is the top k of the full scan: the same ids, order and scores, bit for
// bit, ties broken by the smaller id as TopK does.
//
// Thread-safety: a CompactTable is immutable after Build; concurrent const use
// is safe.
#pragma once

#include <cstddef>
#include <cstdint>
#include <functional>
#include <memory>
#include <span>
#include <vector>

#include "robocse/model.h"

namespace robocse {

class CompactTable {
 public:
  CompactTable() = default;
  // Quantizes the n x dim row-major table `rows`. A row holding a non-finite
  // value (or values so large that its norm overflows) gets an infinite error
  // term, so it is always re-scored.
  static CompactTable Build(const float* rows, size_t n, uint32_t dim);
  // The compact copy of a model's entity table.
  static CompactTable Build(const Model& model) {
    return Build(model.entity_table(), model.num_entities(), model.dim());
  }
  // The same table built in pieces: Start(n, dim), then FillRows for every
  // row exactly once, in any order (a table copied block by block is
  // quantized while each block is still in cache, see
  // Model::CopyByBlocks). A row not yet filled holds garbage.
  static CompactTable Start(size_t n, uint32_t dim);
  // The same in `reuse`'s memory when it is large enough (a retired
  // table's: its pages are mapped already), otherwise in a fresh
  // allocation (both overloads leave 1/16 room to grow, unmapped until a
  // later table reuses it); `reuse` is left empty. With
  // `keep_rows` (REQUIRES: reuse.Fits(n, dim)), reuse's rows below n keep
  // their codes and terms, as filled, and only the others need FillRows.
  static CompactTable Start(size_t n, uint32_t dim, CompactTable&& reuse, bool keep_rows = false);
  // Whether Start(n, dim, this) would reuse this table's memory.
  bool Fits(size_t n, uint32_t dim) const;
  // Quantizes rows [first, first + count) from `rows` (count x dim,
  // row-major). REQUIRES: first + count <= rows().
  void FillRows(size_t first, size_t count, const float* rows);

  size_t rows() const { return rows_; }
  uint32_t dim() const { return dim_; }
  // Code bytes per row: dim rounded up to a multiple of 4.
  uint32_t stride() const { return stride_; }
  // Rows in a tile, and a tile's bytes (16 x stride).
  static constexpr size_t kTileRows = 16;
  size_t tile_bytes() const { return kTileRows * stride_; }
  // Rows the table is laid out for: rows() rounded up to 64 (the scan's
  // block of four tiles). The rows past rows() have zero terms and codes
  // of 0 (bytes of 128); their scores are never read.
  static size_t PaddedRows(size_t n) { return (n + 63) / 64 * 64; }
  // Resident bytes: the codes and the per-row terms.
  size_t MemoryBytes() const { return BytesFor(rows_, dim_); }
  // What Build(rows, n, dim) takes.
  static size_t BytesFor(size_t n, uint32_t dim);

  // Per-row terms (exposed for the scan and for tests).
  struct Row {
    float scale = 0;      // s_e
    float residual = 0;   // ||v_e - s_e c_e||, rounded up; +inf for a non-finite row
    float norm = 0;       // ||v_e||, rounded up; +inf for a non-finite row
  };
  // Where code i of row `row` sits among code_bytes(): in the row's tile,
  // group i / 4, the row's 4 bytes of it, byte i % 4.
  size_t code_offset(size_t row, uint32_t i) const {
    return row / kTileRows * tile_bytes() + row % kTileRows * 4 + size_t{i / 4} * 64 + i % 4;
  }
  // Code i of row `row`, plus 128 (REQUIRES: i < stride(); codes past dim,
  // and those of a non-finite row, are 128).
  uint8_t code(size_t row, uint32_t i) const { return codes_.get()[code_offset(row, i)]; }
  // The tile holding row `row` (a multiple of 16): 64-byte aligned, its
  // groups of 64 bytes in turn.
  const uint8_t* tile(size_t row) const { return codes_.get() + row / kTileRows * tile_bytes(); }
  // Every code byte the scan reads: PaddedRows(rows()) rows, then 64 bytes.
  const uint8_t* code_bytes() const { return codes_.get(); }
  size_t code_byte_count() const { return PaddedRows(rows_) * stride_ + 64; }
  Row row(size_t i) const { return Row{scales_[i], residuals_[i], norms_[i]}; }
  // The terms of every row, one array each (the scan reads them a tile at
  // a time).
  const float* scales() const { return scales_.data(); }
  const float* residuals() const { return residuals_.data(); }
  const float* norms() const { return norms_.data(); }

 private:
  struct Free {
    void operator()(uint8_t* p) const;
  };
  size_t rows_ = 0;
  uint32_t dim_ = 0;
  uint32_t stride_ = 0;
  std::unique_ptr<uint8_t[], Free> codes_;  // code_byte_count() bytes in tiles, 64-byte aligned
  size_t codes_capacity_ = 0;               // bytes allocated at codes_ (at least the above)
  // PaddedRows(rows_) entries each (the padding rows' terms are zero).
  std::vector<float> scales_;
  std::vector<float> residuals_;
  std::vector<float> norms_;
};

// A completion query over every entity: (h, r, ?) or (?, r, t).
struct EntityQuery {
  // true: (?, r, t), answered as Model::ScoreHeads scores; false: (h, r, ?),
  // as Model::ScoreTails.
  bool head = false;
  EntityId h = 0;  // the known head of a tail query
  RelationId r = 0;
  EntityId t = 0;  // the known tail of a head query
  size_t k = 10;
  // Rows to leave out of the top k, as TopK's `exclude` (empty: none). It
  // may be called from the calling thread only.
  std::function<bool(uint32_t)> exclude;
  // The softmax temperature of log_normalizer. REQUIRES: > 0.
  float temperature = 1.0f;
};

struct EntityAnswer {
  // TopK(scores, n, k, exclude) of the full float32 scores, bit for bit.
  std::vector<ScoredId> top;
  // log sum_e exp(score_e / temperature) over every entity, excluded ones
  // included: the exact scores of the re-scored rows and the compact scores
  // of the others (within err_e of theirs, so within max err_e / temperature
  // of the full scan's figure); the exact figure when the whole table was
  // scored.
  double log_normalizer = 0;
  // Rows scored from float32 (all of them when the compact scan was not used).
  size_t rescored = 0;
  // Whether the compact scan was used.
  bool compact = false;
};

// A thread that takes part of a lone large scan: while one
// AnswerEntityQueries call is scanning (and no other), it and this thread
// claim the table's rows in chunks, so a lone query on a large table reads
// the table with two cores. When scans overlap, each
// runs alone on its own thread (the cores are busy already), and none is
// split for 0.1 s after two overlapped. Thread-safe.
class ScanHelper {
 public:
  ScanHelper();
  // Waits for a task under way, then stops the thread.
  ~ScanHelper();
  ScanHelper(const ScanHelper&) = delete;
  ScanHelper& operator=(const ScanHelper&) = delete;

  // For AnswerEntityQueries: a scan is under way between Enter and Leave.
  void Enter();
  void Leave();
  // Hands `task` to the helper thread when the caller's scan is the only one
  // under way and the thread is idle, and returns true; false otherwise (the
  // caller does the work itself). After true, the caller must Wait().
  bool TryStart(std::function<void()> task);
  // Waits for the task that TryStart handed over to end; a task the thread
  // has not begun yet is withdrawn instead and never runs (so `task` should
  // share its work with the caller, as the scan's chunks are).
  void Wait();
  // Tasks handed over so far (begun or withdrawn).
  uint64_t helped() const;

 private:
  struct State;
  std::unique_ptr<State> state_;
};

struct ScanOptions {
  // Tables with fewer rows are scored whole from float32 (the compact scan
  // gains nothing there). Default: 2048.
  size_t min_compact_rows = 2048;
  // Queries with k above rows / this are scored whole. Default: 16.
  size_t max_k_fraction = 16;
  // Takes chunks of the rows of a lone scan of at least min_split_rows rows,
  // of at most max_split_queries compact queries (a larger batch means other
  // queries are waiting, and the cores are busy), in which no query has an
  // `exclude` (it may only be called from the calling thread); the answers
  // are the same either way, bit for bit. Null: none. Defaults: null,
  // 32,768 rows, 1 query.
  ScanHelper* helper = nullptr;
  size_t min_split_rows = 32768;
  size_t max_split_queries = 1;
};

// Answers `queries` against `model` (out: one answer per query, same order),
// scanning `table` once for all of them in blocks of rows. `table` must be
// CompactTable::Build(model) (or have no rows: then every query is scored
// whole). Each answer equals the one the query gets alone. REQUIRES: ids in
// range, out.size() == queries.size().
void AnswerEntityQueries(const Model& model, const CompactTable& table, std::span<const EntityQuery> queries,
                         std::span<EntityAnswer> out, const ScanOptions& options = {});

}  // namespace robocse
