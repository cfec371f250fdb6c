// Status and Result<T>: the error type every part returns across its public
// boundary. Each code maps one to one onto a protocol v1 wire error code
// (schemas/errors.md); WireCode() gives that string.
//
// Thread-safety: Status and Result are values; distinct objects may be used
// from different threads freely, one object is not synchronised.
#pragma once

#include <cassert>
#include <cstdint>
#include <functional>
#include <optional>
#include <string>
#include <string_view>
#include <utility>
#include <variant>

namespace robocse {

// Frozen values: they are persisted in logs and mapped onto the wire.
enum class StatusCode : int {
  kOk = 0,
  kInvalidArgument = 1,  // bad_request: malformed or out-of-range input
  kUnknownOp = 2,        // unknown_op
  kUnknownEntity = 3,    // unknown_entity
  kUnknownRelation = 4,  // unknown_relation
  kUnknownVersion = 5,   // unknown_version
  kTooLarge = 6,         // too_large: a message, batch or file over a limit
  kNotReady = 7,         // not_ready: no model published yet, or shutting down
  kUnauthorized = 8,     // unauthorized
  kCorruption = 9,       // corruption: a damaged file or database record
  kIOError = 10,         // io_error: the disk refused a read or write
  kInternal = 11,        // internal: a bug; the request changed nothing
  kUnavailable = 12,     // unavailable: no reply from the daemon (client side only)
};

class [[nodiscard]] Status {
 public:
  // An OK status.
  Status() = default;
  Status(StatusCode code, std::string message) : code_(code), message_(std::move(message)) {}

  static Status OK() { return Status(); }
  static Status InvalidArgument(std::string m) { return {StatusCode::kInvalidArgument, std::move(m)}; }
  static Status UnknownOp(std::string m) { return {StatusCode::kUnknownOp, std::move(m)}; }
  static Status UnknownEntity(std::string m) { return {StatusCode::kUnknownEntity, std::move(m)}; }
  static Status UnknownRelation(std::string m) { return {StatusCode::kUnknownRelation, std::move(m)}; }
  static Status UnknownVersion(std::string m) { return {StatusCode::kUnknownVersion, std::move(m)}; }
  static Status TooLarge(std::string m) { return {StatusCode::kTooLarge, std::move(m)}; }
  static Status NotReady(std::string m) { return {StatusCode::kNotReady, std::move(m)}; }
  static Status Unauthorized(std::string m) { return {StatusCode::kUnauthorized, std::move(m)}; }
  static Status Corruption(std::string m) { return {StatusCode::kCorruption, std::move(m)}; }
  static Status IOError(std::string m) { return {StatusCode::kIOError, std::move(m)}; }
  static Status Internal(std::string m) { return {StatusCode::kInternal, std::move(m)}; }
  static Status Unavailable(std::string m) { return {StatusCode::kUnavailable, std::move(m)}; }

  bool ok() const { return code_ == StatusCode::kOk; }
  StatusCode code() const { return code_; }
  const std::string& message() const { return message_; }

  // The protocol v1 error code ("bad_request", ...); "ok" for an OK status.
  std::string_view WireCode() const { return WireCodeOf(code_); }
  static std::string_view WireCodeOf(StatusCode code);
  // The inverse of WireCodeOf; nullopt for a string that names no code.
  static std::optional<StatusCode> FromWireCode(std::string_view wire);

  // "bad_request: <message>", or "ok".
  std::string ToString() const;

  // Returns a copy with "context: " put before the message; OK stays OK.
  Status WithContext(std::string_view context) const;

  friend bool operator==(const Status& a, const Status& b) { return a.code_ == b.code_; }

 private:
  StatusCode code_ = StatusCode::kOk;
  std::string message_;
};

// Either a value or a non-OK Status.
template <typename T>
class [[nodiscard]] Result {
 public:
  Result(T value) : v_(std::move(value)) {}  // NOLINT: implicit by design
  Result(Status status) : v_(std::move(status)) {  // NOLINT
    assert(!std::get<Status>(v_).ok() && "Result built from an OK Status");
  }

  bool ok() const { return std::holds_alternative<T>(v_); }
  // OK when a value is held.
  Status status() const { return ok() ? Status::OK() : std::get<Status>(v_); }

  // REQUIRES: ok().
  T& value() & { assert(ok()); return std::get<T>(v_); }
  const T& value() const& { assert(ok()); return std::get<T>(v_); }
  T&& value() && { assert(ok()); return std::get<T>(std::move(v_)); }
  T* operator->() { return &value(); }
  const T* operator->() const { return &value(); }
  T& operator*() & { return value(); }
  const T& operator*() const& { return value(); }

 private:
  std::variant<T, Status> v_;
};

// Runs fn(0) .. fn(threads - 1), each on its own thread (on the calling
// thread when threads is 1), and joins them. An exception thrown by a
// worker never ends the process: the first one is kept, with its message,
// and returned as Internal after the join ("<what>: a worker failed: ...").
Status RunWorkers(uint32_t threads, const std::function<void(uint32_t)>& fn, std::string_view what);

}  // namespace robocse

// Returns early from the enclosing function with a non-OK Status.
#define ROBOCSE_RETURN_IF_ERROR(expr)           \
  do {                                          \
    ::robocse::Status robocse_status_ = (expr); \
    if (!robocse_status_.ok()) return robocse_status_; \
  } while (0)

#define ROBOCSE_CONCAT_INNER_(a, b) a##b
#define ROBOCSE_CONCAT_(a, b) ROBOCSE_CONCAT_INNER_(a, b)
// ROBOCSE_ASSIGN_OR_RETURN(auto x, MakeX()); returns the Status on failure.
#define ROBOCSE_ASSIGN_OR_RETURN(lhs, expr) \
  ROBOCSE_ASSIGN_OR_RETURN_IMPL_(ROBOCSE_CONCAT_(robocse_result_, __LINE__), lhs, expr)
#define ROBOCSE_ASSIGN_OR_RETURN_IMPL_(tmp, lhs, expr) \
  auto tmp = (expr);                                   \
  if (!tmp.ok()) return tmp.status();                  \
  lhs = std::move(tmp).value()
