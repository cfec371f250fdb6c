// The stats reply as a person reads it: `robocse stats` without --json.
#pragma once

#include <nlohmann/json.hpp>
#include <string>

namespace robocse::cli {

// `stats` (the reply of schemas/stats.reply.json as JSON, without ok and
// id) as text: one line per subject with units and rounded figures, then
// the per-op table (op, requests, errors, p50, p90, p99). Fields the
// renderer does not know (a newer daemon's) are listed at the end as they
// are, so nothing in the reply is hidden. Never throws on a missing field
// or one of an unexpected type; it is shown as "?".
std::string StatsText(const nlohmann::json& stats);

}  // namespace robocse::cli
