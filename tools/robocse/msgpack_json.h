// Rendering of msgpack replies as JSON, for the tool's --json output.
#pragma once

#include <nlohmann/json.hpp>
#include <string_view>

namespace robocse::cli {

// The msgpack value in `bytes` as JSON: maps with string keys become
// objects, binary data becomes {"binary_bytes": size}. Throws
// std::runtime_error on bytes that are not one msgpack value.
nlohmann::json MsgpackToJson(std::string_view bytes);

}  // namespace robocse::cli
