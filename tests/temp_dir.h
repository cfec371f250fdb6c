// A fresh folder under the system temp folder for one test, removed with
// everything in it on destruction. Shared by every test binary.
#pragma once

#include <stdlib.h>

#include <filesystem>
#include <stdexcept>
#include <string>
#include <string_view>
#include <system_error>

namespace robocse::testing {

class TempDir {
 public:
  // The folder is named robocse-<tag>-XXXXXX (mkdtemp), so concurrent tests
  // never share one. Throws std::runtime_error when it cannot be made.
  explicit TempDir(std::string_view tag = "test") {
    std::string tmpl =
        (std::filesystem::temp_directory_path() / ("robocse-" + std::string(tag) + "-XXXXXX")).string();
    if (mkdtemp(tmpl.data()) == nullptr) throw std::runtime_error("cannot make a temporary folder " + tmpl);
    path_ = tmpl;
  }
  ~TempDir() {
    std::error_code ec;
    std::filesystem::remove_all(path_, ec);
  }
  TempDir(const TempDir&) = delete;
  TempDir& operator=(const TempDir&) = delete;

  const std::string& path() const { return path_; }
  // Where a test's store lives (created by the store itself).
  std::string db() const { return path_ + "/db"; }

 private:
  std::string path_;
};

}  // namespace robocse::testing
