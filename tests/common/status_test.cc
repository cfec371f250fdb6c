#include "robocse/status.h"

#include <catch2/catch.hpp>
#include <set>

using robocse::Result;
using robocse::Status;
using robocse::StatusCode;

TEST_CASE("every status code has its own wire code, and the mapping inverts") {
  std::set<std::string_view> seen;
  for (int c = 0; c <= static_cast<int>(StatusCode::kUnavailable); ++c) {
    auto code = static_cast<StatusCode>(c);
    std::string_view wire = Status::WireCodeOf(code);
    CHECK(seen.insert(wire).second);
    auto back = Status::FromWireCode(wire);
    REQUIRE(back.has_value());
    CHECK(*back == code);
  }
  CHECK(seen.size() == 13);
  CHECK_FALSE(Status::FromWireCode("no_such_code").has_value());
}

TEST_CASE("the protocol's error codes are the status codes' wire codes") {
  CHECK(Status::InvalidArgument("x").WireCode() == "bad_request");
  CHECK(Status::UnknownOp("x").WireCode() == "unknown_op");
  CHECK(Status::UnknownEntity("x").WireCode() == "unknown_entity");
  CHECK(Status::UnknownRelation("x").WireCode() == "unknown_relation");
  CHECK(Status::UnknownVersion("x").WireCode() == "unknown_version");
  CHECK(Status::TooLarge("x").WireCode() == "too_large");
  CHECK(Status::NotReady("x").WireCode() == "not_ready");
  CHECK(Status::Unauthorized("x").WireCode() == "unauthorized");
  CHECK(Status::Corruption("x").WireCode() == "corruption");
  CHECK(Status::IOError("x").WireCode() == "io_error");
  CHECK(Status::Internal("x").WireCode() == "internal");
  CHECK(Status::Unavailable("x").WireCode() == "unavailable");
}

TEST_CASE("WithContext prefixes the message and keeps the code") {
  Status s = Status::IOError("disk full").WithContext("writing batch");
  CHECK(s.code() == StatusCode::kIOError);
  CHECK(s.message() == "writing batch: disk full");
  CHECK(s.ToString() == "io_error: writing batch: disk full");
  CHECK(Status::OK().WithContext("x").ok());
}

namespace {
Result<int> Half(int x) {
  if (x % 2) return Status::InvalidArgument("odd");
  return x / 2;
}
Result<int> Quarter(int x) {
  ROBOCSE_ASSIGN_OR_RETURN(int h, Half(x));
  return Half(h);
}
}  // namespace

TEST_CASE("Result carries a value or the first error") {
  auto q = Quarter(8);
  REQUIRE(q.ok());
  CHECK(*q == 2);
  auto bad = Quarter(6);
  REQUIRE_FALSE(bad.ok());
  CHECK(bad.status().code() == StatusCode::kInvalidArgument);
  CHECK(bad.status().message() == "odd");
}
