// `robocse import-model`: a model trained elsewhere as a robocse snapshot
// file that robocsed can restore and keep training.
#include <cstdio>
#include <memory>

#include "pbg.h"
#include "robocse/command.h"
#include "robocse/snapshot.h"

namespace robocse::cli {
namespace {

struct ImportModelArgs {
  std::string pbg;
  std::string out;
};

Command reg(
    "import-model", "Convert a PyTorch-BigGraph checkpoint into a robocse snapshot file", [](CLI::App& app) {
      auto a = std::make_shared<ImportModelArgs>();
      app.add_option("--pbg", a->pbg,
                     "a PyTorch-BigGraph checkpoint folder (checkpoint_version.txt, config.json, *.h5)")
          ->required();
      app.add_option("--out", a->out, "the snapshot file to write (robocse restore FILE)")->required();
      return [a] {
        // Everything is read and checked first; the file is written only then,
        // atomically, so a refused checkpoint leaves nothing behind.
        auto snap = pbg::ReadCheckpoint(a->pbg);
        if (!snap.ok()) {
          std::fprintf(stderr, "robocse import-model: %s\n", snap.status().ToString().c_str());
          return kExitFailure;
        }
        if (Status s = WriteSnapshotFile(a->out, **snap); !s.ok()) {
          std::fprintf(stderr, "robocse import-model: %s\n", s.ToString().c_str());
          return kExitFailure;
        }
        const Model& m = (*snap)->model();
        std::printf("%zu entities and %zu relations of dimension %u written to %s (kind %s%s)\n",
                    m.num_entities(), m.num_relations(), m.dim(), a->out.c_str(),
                    std::string(ModelKindName(m.kind())).c_str(),
                    m.reciprocal() ? ", reciprocal relations" : "");
        return kExitOk;
      };
    });

}  // namespace
}  // namespace robocse::cli
