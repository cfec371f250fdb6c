// Replays inputs through a fuzz target's LLVMFuzzerTestOneInput without
// libFuzzer, so that the seed corpus and the kept regression inputs run as
// an ordinary test under any compiler (and under ASan/UBSan when the build
// has them).
//
//   fuzz_request_replay PATH...
//
// Each PATH is a file or a folder; a folder contributes its regular files
// (not those whose names start with '.', nor README files), in name order.
// Each input is copied into a buffer of exactly its size, so that a read
// past its end is caught by AddressSanitizer. A target that finds a broken
// promise aborts, which ends the replay. Exit status: 0 after replaying at
// least one input, 1 when the paths hold none, 2 when a path is missing or
// a file cannot be read.
#include <algorithm>
#include <cstdint>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <memory>
#include <string>
#include <system_error>
#include <vector>

extern "C" int LLVMFuzzerTestOneInput(const uint8_t* data, size_t size);

namespace fs = std::filesystem;

int main(int argc, char** argv) {
  std::vector<fs::path> inputs;
  for (int i = 1; i < argc; ++i) {
    const fs::path path = argv[i];
    std::error_code ec;
    if (fs::is_directory(path, ec)) {
      std::vector<fs::path> files;
      for (const auto& entry : fs::directory_iterator(path, ec)) {
        const std::string name = entry.path().filename().string();
        if (!entry.is_regular_file() || name.starts_with(".") || name.starts_with("README")) continue;
        files.push_back(entry.path());
      }
      if (ec) {
        std::fprintf(stderr, "cannot list %s: %s\n", argv[i], ec.message().c_str());
        return 2;
      }
      std::sort(files.begin(), files.end());
      inputs.insert(inputs.end(), files.begin(), files.end());
    } else if (fs::is_regular_file(path, ec)) {
      inputs.push_back(path);
    } else {
      std::fprintf(stderr, "no such file or folder: %s\n", argv[i]);
      return 2;
    }
  }
  for (const auto& path : inputs) {
    std::error_code ec;
    const uintmax_t size = fs::file_size(path, ec);
    std::ifstream in(path, std::ios::binary);
    // An empty input gets a one-byte allocation but size 0, as libFuzzer does.
    std::unique_ptr<char[]> buf(new char[ec || size == 0 ? 1 : size]);
    if (ec || !in.read(buf.get(), static_cast<std::streamsize>(size))) {
      std::fprintf(stderr, "cannot read %s\n", path.c_str());
      return 2;
    }
    std::fprintf(stderr, "replaying %s (%ju bytes)\n", path.c_str(), size);
    LLVMFuzzerTestOneInput(reinterpret_cast<const uint8_t*>(buf.get()), static_cast<size_t>(size));
  }
  std::printf("replayed %zu inputs\n", inputs.size());
  return inputs.empty() ? 1 : 0;
}
