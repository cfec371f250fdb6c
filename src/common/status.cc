#include "robocse/status.h"

#include <array>

namespace robocse {
namespace {

constexpr std::array<std::string_view, 13> kWireCodes = {
    "ok",           "bad_request", "unknown_op",   "unknown_entity",
    "unknown_relation", "unknown_version", "too_large", "not_ready",
    "unauthorized", "corruption",  "io_error",     "internal",
    "unavailable",
};

}  // namespace

std::string_view Status::WireCodeOf(StatusCode code) {
  auto i = static_cast<size_t>(code);
  return i < kWireCodes.size() ? kWireCodes[i] : std::string_view("internal");
}

std::optional<StatusCode> Status::FromWireCode(std::string_view wire) {
  for (size_t i = 0; i < kWireCodes.size(); ++i) {
    if (kWireCodes[i] == wire) return static_cast<StatusCode>(i);
  }
  return std::nullopt;
}

std::string Status::ToString() const {
  if (ok()) return "ok";
  std::string s(WireCode());
  s += ": ";
  s += message_;
  return s;
}

Status Status::WithContext(std::string_view context) const {
  if (ok()) return *this;
  std::string m(context);
  m += ": ";
  m += message_;
  return Status(code_, std::move(m));
}

}  // namespace robocse
