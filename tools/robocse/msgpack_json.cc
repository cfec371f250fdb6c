#include "robocse/msgpack_json.h"

#include <msgpack.hpp>
#include <stdexcept>

namespace robocse::cli {
namespace {

nlohmann::json Convert(const msgpack::object& o, int depth) {
  using msgpack::type::object_type;
  if (depth > 32) throw std::runtime_error("msgpack value nested too deeply");
  switch (o.type) {
    case object_type::NIL: return nullptr;
    case object_type::BOOLEAN: return o.via.boolean;
    case object_type::POSITIVE_INTEGER: return o.via.u64;
    case object_type::NEGATIVE_INTEGER: return o.via.i64;
    case object_type::FLOAT32:
    case object_type::FLOAT64: return o.via.f64;
    case object_type::STR: return std::string(o.via.str.ptr, o.via.str.size);
    case object_type::BIN: return {{"binary_bytes", o.via.bin.size}};
    case object_type::ARRAY: {
      auto a = nlohmann::json::array();
      for (uint32_t i = 0; i < o.via.array.size; ++i) a.push_back(Convert(o.via.array.ptr[i], depth + 1));
      return a;
    }
    case object_type::MAP: {
      auto m = nlohmann::json::object();
      for (uint32_t i = 0; i < o.via.map.size; ++i) {
        const auto& kv = o.via.map.ptr[i];
        std::string key = kv.key.type == object_type::STR ? std::string(kv.key.via.str.ptr, kv.key.via.str.size)
                                                          : Convert(kv.key, depth + 1).dump();
        m[key] = Convert(kv.val, depth + 1);
      }
      return m;
    }
    default: return nullptr;
  }
}

}  // namespace

nlohmann::json MsgpackToJson(std::string_view bytes) {
  msgpack::object_handle oh = msgpack::unpack(bytes.data(), bytes.size());
  return Convert(oh.get(), 0);
}

}  // namespace robocse::cli
