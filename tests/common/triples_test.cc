#include "robocse/triples.h"

#include <catch2/catch.hpp>
#include <cstdio>
#include <filesystem>
#include <fstream>

using namespace robocse;

namespace {
std::string WriteTemp(const std::string& name, const std::string& text) {
  auto path = std::filesystem::temp_directory_path() / ("robocse_triples_test_" + name);
  std::ofstream(path, std::ios::binary) << text;
  return path.string();
}
}  // namespace

TEST_CASE("ValidateName accepts UTF-8 names and refuses bad ones") {
  CHECK(ValidateName("mug").ok());
  CHECK(ValidateName("mug.n.01").ok());
  CHECK(ValidateName("Küche").ok());
  CHECK(ValidateName("台所").ok());
  CHECK(ValidateName(std::string(kMaxNameBytes, 'a')).ok());
  CHECK(ValidateName("").code() == StatusCode::kInvalidArgument);
  CHECK(ValidateName(std::string(kMaxNameBytes + 1, 'a')).code() == StatusCode::kInvalidArgument);
  CHECK_FALSE(ValidateName("tab\there").ok());
  CHECK_FALSE(ValidateName("new\nline").ok());
  CHECK_FALSE(ValidateName(std::string("nul\0x", 5)).ok());
  CHECK_FALSE(ValidateName("\x7f").ok());
  CHECK_FALSE(ValidateName("\xc2\x85").ok());          // U+0085, a C1 control
  CHECK_FALSE(ValidateName("\xff").ok());              // not UTF-8
  CHECK_FALSE(ValidateName("\xc0\xaf").ok());          // overlong '/'
  CHECK_FALSE(ValidateName("\xed\xa0\x80").ok());      // surrogate
  CHECK_FALSE(ValidateName("\xe6\x97").ok());          // truncated
}

TEST_CASE("Vocabulary gives dense stable ids in order of first use") {
  Vocabulary v;
  CHECK(v.Add("mug") == 0);
  CHECK(v.Add("kitchen") == 1);
  CHECK(v.Add("mug") == 0);
  CHECK(v.size() == 2);
  CHECK(v.Name(1) == "kitchen");
  CHECK(v.Find("kitchen") == 1u);
  CHECK_FALSE(v.Find("bathroom").has_value());
}

TEST_CASE("ReadTripleFile keeps repeated lines as repeated observations") {
  auto path = WriteTemp("repeat.tsv", "mug\tatLocation\tkitchen\r\n# a comment\n\nmug\tatLocation\tkitchen\n"
                                      "towel\tatLocation\tbathroom\n");
  Vocabulary e, r;
  auto f = ReadTripleFile(path, &e, &r, UnknownNames::kAdd);
  REQUIRE(f.ok());
  REQUIRE(f->triples.size() == 3);
  CHECK(f->triples[0] == f->triples[1]);
  CHECK(e.size() == 4);
  CHECK(r.size() == 1);
  CHECK(f->envs.empty());
}

TEST_CASE("ReadTripleFile reads an env column or a count column") {
  auto envs = WriteTemp("env.tsv", "mug\tatLocation\tkitchen\tkitchen_1\nmug\tatLocation\tsink\tkitchen_2\n");
  Vocabulary e, r;
  auto f = ReadTripleFile(envs, &e, &r, UnknownNames::kAdd);
  REQUIRE(f.ok());
  REQUIRE(f->envs.size() == 2);
  CHECK(f->envs[1] == "kitchen_2");

  auto counts = WriteTemp("counts.tsv", "mug\tatLocation\tkitchen\t3\n");
  Vocabulary e2, r2;
  auto c = ReadTripleFile(counts, &e2, &r2, UnknownNames::kAdd, /*counts_column=*/true);
  REQUIRE(c.ok());
  CHECK(c->triples.size() == 3);
  auto bad = WriteTemp("badcounts.tsv", "mug\tatLocation\tkitchen\t0\n");
  CHECK(ReadTripleFile(bad, &e2, &r2, UnknownNames::kAdd, true).status().code() == StatusCode::kInvalidArgument);
}

TEST_CASE("ReadTripleFile names the file and line of a malformed line") {
  auto path = WriteTemp("bad.tsv", "mug\tatLocation\tkitchen\nmug atLocation kitchen\n");
  Vocabulary e, r;
  auto f = ReadTripleFile(path, &e, &r, UnknownNames::kAdd);
  REQUIRE_FALSE(f.ok());
  CHECK(f.status().code() == StatusCode::kInvalidArgument);
  CHECK(f.status().message().find(":2:") != std::string::npos);
  CHECK(ReadTripleFile("/nonexistent/file.tsv", &e, &r, UnknownNames::kAdd).status().code() ==
        StatusCode::kIOError);
}

TEST_CASE("ReadTripleFile skips or refuses unknown names in test data") {
  Vocabulary e, r;
  e.Add("mug");
  e.Add("kitchen");
  r.Add("atLocation");
  auto path = WriteTemp("unknown.tsv", "mug\tatLocation\tkitchen\nspoon\tatLocation\tkitchen\nmug\tonTop\tkitchen\n");
  auto skip = ReadTripleFile(path, &e, &r, UnknownNames::kSkip);
  REQUIRE(skip.ok());
  CHECK(skip->triples.size() == 1);
  CHECK(skip->skipped == 2);
  CHECK(e.size() == 2);
  auto fail = ReadTripleFile(path, &e, &r, UnknownNames::kFail);
  CHECK(fail.status().code() == StatusCode::kUnknownEntity);
}

TEST_CASE("Vocabulary finds every name through rehashes, and copies keep the index") {
  Vocabulary v;
  for (int i = 0; i < 20000; ++i) CHECK(v.Add("name_" + std::to_string(i)) == static_cast<uint32_t>(i));
  CHECK(v.size() == 20000);
  CHECK(v.Add("name_123") == 123u);  // not added twice
  CHECK(v.size() == 20000);
  const Vocabulary copy = v;
  for (int i = 0; i < 20000; i += 7) {
    const std::string name = "name_" + std::to_string(i);
    REQUIRE(v.Find(name).has_value());
    CHECK(*v.Find(name) == static_cast<uint32_t>(i));
    CHECK(*copy.Find(name) == static_cast<uint32_t>(i));
  }
  CHECK(!v.Find("name_20000").has_value());
  CHECK(!v.Find("").has_value());
  CHECK(copy == v);
}

TEST_CASE("Vocabulary keeps its names back to back: names, reserve and shrink change no answer") {
  Vocabulary v;
  v.Reserve(3, 64);
  for (const char* n : {"mug", "a fairly long name of forty-one bytes....", "\xc3\xa9t\xc3\xa9"}) v.Add(n);
  CHECK(v.Name(0) == "mug");
  CHECK(v.Name(1) == "a fairly long name of forty-one bytes....");
  CHECK(v.Name(2) == "\xc3\xa9t\xc3\xa9");
  CHECK(v.names() == std::vector<std::string>{"mug", "a fairly long name of forty-one bytes....", "\xc3\xa9t\xc3\xa9"});
  CHECK(v.Add(v.Name(1)) == 1u);  // a name of its own is found, not added
  Vocabulary w = v;
  w.ShrinkToFit();
  CHECK(w == v);
  CHECK(w.MemoryBytes() <= v.MemoryBytes());
  CHECK(*w.Find("mug") == 0u);
  Vocabulary x;
  x.Add("mug");
  x.Add("a fairly long name of forty-one bytes...");  // one byte shorter: not equal
  x.Add(".\xc3\xa9t\xc3\xa9");
  CHECK_FALSE(x == v);
}

TEST_CASE("TripleMapper carries triples to another vocabulary by name, and refuses what it lacks") {
  Vocabulary fe, fr, te, tr;
  for (const char* n : {"mug", "kitchen", "towel"}) fe.Add(n);
  fr.Add("atLocation");
  fr.Add("hasMaterial");
  for (const char* n : {"towel", "bathroom", "kitchen", "mug"}) te.Add(n);
  tr.Add("hasMaterial");
  tr.Add("atLocation");
  const TripleMapper m(fe, fr, te, tr);
  const auto y = m.Map({0, 0, 1});  // mug atLocation kitchen
  REQUIRE(y.has_value());
  CHECK(y->h == 3);
  CHECK(y->r == 1);
  CHECK(y->t == 2);
  CHECK(m.Entity(2) == std::optional<EntityId>{0});
  Vocabulary small;
  small.Add("mug");
  const TripleMapper partial(fe, fr, small, tr);
  CHECK_FALSE(partial.Map({0, 0, 1}).has_value());  // no kitchen
  CHECK_FALSE(partial.Entity(1).has_value());
  CHECK(partial.Entity(0) == std::optional<EntityId>{0});
}
