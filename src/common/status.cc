#include "robocse/status.h"

#include <algorithm>
#include <array>
#include <exception>
#include <mutex>
#include <thread>
#include <vector>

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

Status RunWorkers(uint32_t threads, const std::function<void(uint32_t)>& fn, std::string_view what) {
  threads = std::max<uint32_t>(threads, 1);
  std::string error;
  std::mutex error_mu;
  auto run = [&](uint32_t w) {
    try {
      fn(w);
    } catch (const std::exception& e) {
      std::lock_guard<std::mutex> l(error_mu);
      if (error.empty()) error = e.what()[0] ? e.what() : "unknown error";
    } catch (...) {
      std::lock_guard<std::mutex> l(error_mu);
      if (error.empty()) error = "unknown error";
    }
  };
  if (threads == 1) {
    run(0);
  } else {
    std::vector<std::thread> pool;
    pool.reserve(threads);
    for (uint32_t w = 0; w < threads; ++w) pool.emplace_back(run, w);
    for (auto& t : pool) t.join();
  }
  if (!error.empty()) return Status::Internal(std::string(what) + ": a worker failed: " + error);
  return Status::OK();
}

}  // namespace robocse
