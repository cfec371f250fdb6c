// `robocse inspect --db DIR [--json] [--verify]`: what a store holds -
// counts, seqs, schema version, snapshots - read without changing it.
// Exits 1 when --verify finds a fault or a snapshot's file is missing or
// damaged.
#include <cstdio>
#include <memory>
#include <nlohmann/json.hpp>
#include <string>

#include "robocse/command.h"
#include "robocse/store.h"

namespace {

struct InspectOptions {
  std::string db;
  bool json = false;
  bool verify = false;
};

int RunInspect(const InspectOptions& o) {
  robocse::StoreOptions so;
  so.create_if_missing = false;
  auto opened = robocse::Store::Open(o.db, so);
  if (!opened.ok()) {
    std::fprintf(stderr, "robocse inspect: %s%s\n", opened.status().ToString().c_str(),
                 opened.status().message().find("lock") != std::string::npos
                     ? " (is a daemon running on this store? ask it with `robocse stats`)"
                     : "");
    return robocse::cli::kExitFailure;
  }
  auto store = std::move(opened).value();
  const robocse::StoreStats st = store->Stats();
  robocse::Status verified;
  if (o.verify) verified = store->Verify();
  // Each snapshot's size from the index, checked against its file without
  // reading it; one that cannot be read is named with its error.
  nlohmann::json snaps = nlohmann::json::array();
  bool snapshots_ok = true;
  for (uint64_t v : store->SnapshotVersions()) {
    const robocse::Result<uint64_t> size = store->SnapshotSize(v);
    nlohmann::json s = {{"version", v}};
    if (size.ok()) {
      s["bytes"] = *size;
    } else {
      s["error"] = size.status().ToString();
      snapshots_ok = false;
    }
    snaps.push_back(std::move(s));
  }
  nlohmann::json envs = nlohmann::json::array();
  const robocse::Vocabulary env_names = store->Envs(), source_names = store->Sources();
  for (const std::string& e : env_names.names()) {
    auto t = store->EnvTriples(e);
    envs.push_back({{"name", e}, {"unique_triples", t.ok() ? t->size() : 0}});
  }
  if (o.json) {
    nlohmann::json j = {{"db", o.db},
                        {"schema_version", st.schema_version},
                        {"last_seq", st.last_seq},
                        {"trained_through_seq", st.trained_through_seq},
                        {"observations", st.observations},
                        {"unique_triples", st.unique_triples},
                        {"entities", st.entities},
                        {"relations", st.relations},
                        {"envs", envs},
                        {"sources", source_names.names()},
                        {"bytes_on_disk", st.bytes_on_disk},
                        {"snapshots", snaps}};
    if (o.verify) j["verify"] = verified.ok() ? "ok" : verified.ToString();
    std::printf("%s\n", j.dump(2).c_str());
  } else {
    std::printf("store            %s\n", o.db.c_str());
    std::printf("schema version   %u\n", st.schema_version);
    std::printf("last seq         %llu\n", static_cast<unsigned long long>(st.last_seq));
    std::printf("trained through  %llu\n", static_cast<unsigned long long>(st.trained_through_seq));
    std::printf("observations     %llu\n", static_cast<unsigned long long>(st.observations));
    std::printf("unique triples   %llu\n", static_cast<unsigned long long>(st.unique_triples));
    std::printf("entities         %llu\n", static_cast<unsigned long long>(st.entities));
    std::printf("relations        %llu\n", static_cast<unsigned long long>(st.relations));
    std::printf("envs             %llu\n", static_cast<unsigned long long>(st.envs));
    for (const auto& e : envs) {
      std::printf("  %-30s %llu unique triples\n", e["name"].get<std::string>().c_str(),
                  e["unique_triples"].get<unsigned long long>());
    }
    std::printf("sources          %llu\n", static_cast<unsigned long long>(st.sources));
    std::printf("bytes on disk    %llu\n", static_cast<unsigned long long>(st.bytes_on_disk));
    std::printf("snapshots        %zu\n", snaps.size());
    for (const auto& s : snaps) {
      if (s.contains("error")) {
        std::printf("  version %-10llu %s\n", s["version"].get<unsigned long long>(),
                    s["error"].get<std::string>().c_str());
      } else {
        std::printf("  version %-10llu %llu bytes\n", s["version"].get<unsigned long long>(),
                    s["bytes"].get<unsigned long long>());
      }
    }
    if (o.verify) std::printf("verify           %s\n", verified.ok() ? "ok" : verified.ToString().c_str());
  }
  return verified.ok() && snapshots_ok ? robocse::cli::kExitOk : robocse::cli::kExitFailure;
}

robocse::cli::Command reg("inspect", "Show what a store holds: counts, seqs, schema version, snapshots",
                          [](CLI::App& app) {
                            auto o = std::make_shared<InspectOptions>();
                            app.add_option("--db", o->db, "Store directory")->required();
                            app.add_flag("--json", o->json, "Print JSON");
                            app.add_flag("--verify", o->verify,
                                         "Also recount the whole log and check it against the counts");
                            return [o] { return RunInspect(*o); };
                          });

}  // namespace
