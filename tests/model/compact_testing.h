// A check shared by the scan's and the snapshot's tests: two compact tables
// hold the same bytes and terms.
#pragma once

#include <catch2/catch.hpp>
#include <cstddef>
#include <cstring>

#include "robocse/scan.h"

namespace robocse::testing {

// Every byte the scan reads (the rows' tiles, the padding rows and the 64
// bytes past them) and every row's terms, padding rows included, are equal.
inline void CheckSameCompactTable(const CompactTable& got, const CompactTable& want) {
  REQUIRE(got.rows() == want.rows());
  REQUIRE(got.stride() == want.stride());
  REQUIRE(got.code_byte_count() == want.code_byte_count());
  CHECK(std::memcmp(got.code_bytes(), want.code_bytes(), want.code_byte_count()) == 0);
  size_t differing = 0;
  for (size_t e = 0; e < CompactTable::PaddedRows(want.rows()); ++e) {
    if (got.scales()[e] != want.scales()[e] || got.residuals()[e] != want.residuals()[e] ||
        got.norms()[e] != want.norms()[e]) {
      ++differing;
    }
  }
  CHECK(differing == 0);
}

}  // namespace robocse::testing
