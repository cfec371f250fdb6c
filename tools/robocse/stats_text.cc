#include "robocse/stats_text.h"

#include <algorithm>
#include <cmath>
#include <cstdarg>
#include <cstdint>
#include <cstdio>
#include <optional>
#include <set>
#include <string_view>
#include <vector>

#include "robocse/protocol.h"

namespace robocse::cli {
namespace {

using nlohmann::json;

std::string Printf(const char* format, ...) __attribute__((format(printf, 1, 2)));
std::string Printf(const char* format, ...) {
  char buf[256];
  va_list args;
  va_start(args, format);
  std::vsnprintf(buf, sizeof(buf), format, args);
  va_end(args);
  return buf;
}

// 1234567 -> "1,234,567".
std::string Count(uint64_t n) {
  std::string digits = std::to_string(n), out;
  for (size_t i = 0; i < digits.size(); ++i) {
    if (i > 0 && (digits.size() - i) % 3 == 0) out += ',';
    out += digits[i];
  }
  return out;
}

// Per-second rates: two significant decimals below 10, whole numbers above 100.
std::string Rate(double r) {
  if (r <= 0) return "0";
  if (r < 10) return Printf("%.2f", r);
  if (r < 100) return Printf("%.1f", r);
  return Count(static_cast<uint64_t>(std::llround(r)));
}

// Seconds in the unit that suits them: 12 us, 1.25 ms, 340 ms, 2.50 s, 3m 07s, 5h 02m, 2d 04h.
std::string Duration(double s) {
  if (s <= 0) return "0 s";
  if (s < 1e-3) return Printf("%.0f us", s * 1e6);
  if (s < 1e-2) return Printf("%.2f ms", s * 1e3);
  if (s < 1e-1) return Printf("%.1f ms", s * 1e3);
  if (s < 1) return Printf("%.0f ms", s * 1e3);
  if (s < 60) return Printf("%.2f s", s);
  const auto whole = static_cast<uint64_t>(s);
  if (whole < 3600)
    return Printf("%llum %02llus", static_cast<unsigned long long>(whole / 60),
                  static_cast<unsigned long long>(whole % 60));
  if (whole < 86400)
    return Printf("%lluh %02llum", static_cast<unsigned long long>(whole / 3600),
                  static_cast<unsigned long long>(whole % 3600 / 60));
  return Printf("%llud %02lluh", static_cast<unsigned long long>(whole / 86400),
                static_cast<unsigned long long>(whole % 86400 / 3600));
}

// 1536 -> "1.5 KiB".
std::string Bytes(uint64_t b) {
  if (b < 1024) return std::to_string(b) + " B";
  const char* units[] = {"KiB", "MiB", "GiB", "TiB"};
  double v = static_cast<double>(b) / 1024;
  int u = 0;
  while (v >= 1024 && u < 3) {
    v /= 1024;
    ++u;
  }
  return Printf("%.1f %s", v, units[u]);
}

// Typed reads of one field: nullopt when the field is missing or of another type.
std::optional<uint64_t> U(const json& o, const char* key) {
  if (!o.is_object()) return std::nullopt;
  auto it = o.find(key);
  if (it == o.end() || !it->is_number_unsigned()) return std::nullopt;
  return it->get<uint64_t>();
}
std::optional<double> F(const json& o, const char* key) {
  if (!o.is_object()) return std::nullopt;
  auto it = o.find(key);
  if (it == o.end() || !it->is_number()) return std::nullopt;
  return it->get<double>();
}
std::optional<bool> B(const json& o, const char* key) {
  if (!o.is_object()) return std::nullopt;
  auto it = o.find(key);
  if (it == o.end() || !it->is_boolean()) return std::nullopt;
  return it->get<bool>();
}

template <typename T, typename Fn>
std::string Or(const std::optional<T>& v, Fn format) {
  return v ? format(*v) : std::string("?");
}
std::string CountOf(const json& o, const char* key) { return Or(U(o, key), Count); }
std::string DurationOf(const json& o, const char* key) { return Or(F(o, key), Duration); }
std::string RateOf(const json& o, const char* key) { return Or(F(o, key), Rate); }

// "label" padded to a column of 16, then the text.
void Line(std::string* out, std::string_view label, const std::string& text) {
  *out += label;
  *out += std::string(label.size() < 16 ? 16 - label.size() : 1, ' ');
  *out += text;
  *out += '\n';
}

// The fields of `o` outside `known`, as "key value" lines indented by
// `indent`; an object's fields go on lines of their own, indented further.
void Others(std::string* out, const json& o, const std::set<std::string>& known, const std::string& indent) {
  if (!o.is_object()) return;
  for (const auto& [key, value] : o.items()) {
    if (known.count(key)) continue;
    if (value.is_object()) {
      Line(out, indent + key, "");
      Others(out, value, {}, indent + "  ");
    } else {
      Line(out, indent + key, value.is_string() ? value.get<std::string>() : value.dump());
    }
  }
}

void Training(std::string* out, const json& t) {
  if (t.is_null()) {
    Line(out, "training", "off (robocsed --train false)");
    return;
  }
  const std::optional<bool> running = B(t, "running"), caught_up = B(t, "caught_up");
  std::string state = running ? (*running ? "running" : "stopped") : "?";
  if (caught_up) state += *caught_up ? ", caught up" : ", behind";
  Line(out, "training", state);
  Line(out, "  steps", CountOf(t, "steps") + " (" + RateOf(t, "steps_per_s") + "/s recently)");
  Line(out, "  SGD updates", CountOf(t, "sgd_updates") + " (" + RateOf(t, "updates_per_s") + "/s recently)");
  const std::optional<double> fresh = F(t, "fresh_fraction");
  Line(out, "  loss",
       Or(F(t, "loss"), [](double l) { return Printf("%.4f", l); }) + " recently, " +
           (fresh ? Printf("%.1f%%", *fresh * 100) : std::string("?")) + " of positives fresh");
  Line(out, "  trained",
       "through seq " + CountOf(t, "trained_through_seq") + ", served through seq " +
           CountOf(t, "served_through_seq"));
  Line(out, "  lag", CountOf(t, "lag_observations") + " observations, oldest " + DurationOf(t, "lag_s"));
  Line(out, "  ack to served",
       "p50 " + DurationOf(t, "ack_to_served_p50_s") + ", p99 " + DurationOf(t, "ack_to_served_p99_s"));
  Line(out, "  publishes",
       CountOf(t, "publishes") + " (backoffs " + CountOf(t, "backoffs") + ", errors " + CountOf(t, "errors") +
           ")");
  if (t.contains("catch_up_steps")) {
    Line(out, "  catch-up", CountOf(t, "catch_up_steps") + " steps of first passes only, behind the stream");
  }
  if (auto it = t.find("last_error"); it != t.end() && it->is_string() && !it->get<std::string>().empty()) {
    Line(out, "  last error", it->get<std::string>());
  }
  Others(out, t,
         {"running", "caught_up", "steps", "sgd_updates", "steps_per_s", "updates_per_s", "loss",
          "fresh_fraction", "trained_through_seq", "served_through_seq", "lag_observations", "lag_s",
          "ack_to_served_p50_s", "ack_to_served_p99_s", "publishes", "backoffs", "catch_up_steps", "errors",
          "last_error"},
         "  ");
}

void Ops(std::string* out, const json& ops) {
  if (!ops.is_object()) {
    Line(out, "ops", ops.dump());
    return;
  }
  // Protocol order first, then any op this tool does not know.
  std::vector<std::string> names;
  for (int i = 0; i < protocol::kOpCount; ++i) {
    std::string name(protocol::OpName(static_cast<protocol::Op>(i)));
    if (ops.contains(name)) names.push_back(name);
  }
  for (const auto& [key, value] : ops.items()) {
    if (std::find(names.begin(), names.end(), key) == names.end()) names.push_back(key);
  }
  const std::set<std::string> known = {"requests", "errors", "p50_ms", "p90_ms", "p99_ms"};
  std::set<std::string> extra;
  size_t width = 10;
  for (const auto& name : names) {
    width = std::max(width, name.size() + 2);
    if (!ops[name].is_object()) continue;
    for (const auto& [key, value] : ops[name].items()) {
      if (!known.count(key)) extra.insert(key);
    }
  }
  const int w = static_cast<int>(width);
  std::string header = Printf("%-*s%10s%10s%10s%10s%10s", w, "op", "requests", "errors", "p50", "p90", "p99");
  for (const auto& key : extra) header += Printf("  %s", key.c_str());
  *out += header + "\n";
  for (const auto& name : names) {
    const json& o = ops[name];
    const bool none = U(o, "requests").value_or(0) == 0;
    auto ms = [&](const char* key) {
      return none ? std::string("-") : Or(F(o, key), [](double v) { return Duration(v / 1000); });
    };
    std::string row = Printf("%-*s%10s%10s%10s%10s%10s", w, name.c_str(), CountOf(o, "requests").c_str(),
                             CountOf(o, "errors").c_str(), ms("p50_ms").c_str(), ms("p90_ms").c_str(),
                             ms("p99_ms").c_str());
    for (const auto& key : extra) row += "  " + (o.contains(key) ? o[key].dump() : std::string("-"));
    *out += row + "\n";
  }
}

}  // namespace

std::string StatsText(const json& s) {
  std::string out;
  Line(&out, "uptime", DurationOf(s, "uptime_s"));
  Line(&out, "store",
       CountOf(s, "observations") + " observations, " + CountOf(s, "unique_triples") + " unique triples, " +
           CountOf(s, "entities") + " entities, " + CountOf(s, "relations") + " relations");
  Line(&out, "ingest", RateOf(s, "ingest_per_s") + " observations/s (mean since start)");
  std::string snapshot;
  if (auto v = U(s, "version")) {
    snapshot = "v" + std::to_string(*v) + " latest, " + CountOf(s, "snapshots_retained") + " retained (" +
               Or(U(s, "model_bytes"), Bytes) + "); " + CountOf(s, "training_steps") + " training steps";
    if (auto loss = F(s, "training_loss")) snapshot += Printf(", loss %.4f", *loss);
  } else {
    snapshot = "none yet";
  }
  Line(&out, "snapshot", snapshot);
  Line(&out, "memory", Or(U(s, "rss_bytes"), Bytes) + " resident");
  if (s.contains("store_bytes") || s.contains("log_records")) {
    Line(&out, "disk", Or(U(s, "store_bytes"), Bytes) + " store, raw log of " + CountOf(s, "log_records") +
                           " observations (older ones folded into the counts)");
  }
  Line(&out, "requests", CountOf(s, "in_flight") + " in flight, " + CountOf(s, "workers") + " workers");
  if (s.contains("training")) Training(&out, s["training"]);
  Others(&out, s,
         {"entities", "relations", "observations", "unique_triples", "version", "snapshots_retained",
          "uptime_s", "ingest_per_s", "in_flight", "workers", "training_steps", "training_loss", "rss_bytes",
          "model_bytes", "store_bytes", "log_records", "training", "ops"},
         "");
  if (s.contains("ops")) {
    out += "\n";
    Ops(&out, s["ops"]);
  }
  return out;
}

}  // namespace robocse::cli
