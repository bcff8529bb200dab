// The X2 framer on the golden vectors, on random streams with garbage and corrupt packets,
// and fed byte at a time versus in bulk.
#include <doctest/doctest.h>
#include <stdlib.h>
#include <string.h>

#include <vector>

#include "golden_vectors.h"
#include "test_util.h"
#include "x2node/framer.h"

using namespace x2node;

TEST_CASE("the framer finds exactly the golden vectors' packets and counts the rejections") {
  for (const auto& v : golden::kX2Vectors) {
    CAPTURE(v.name);
    Framer f;
    Collect got;
    f.feed(v.bytes, v.len, got);
    REQUIRE(got.packets.size() == v.n_packets);
    for (size_t i = 0; i < v.n_packets; ++i) {
      CHECK(got.packets[i].offset == v.packets[i].offset);
      CHECK(got.packets[i].lsn == v.packets[i].lsn);
      CHECK(got.packets[i].ring_start == v.packets[i].ring_start);
      CHECK(got.packets[i].bytes.size() == 10u + 2u * v.packets[i].lsn);
      CHECK(memcmp(got.packets[i].bytes.data(), v.bytes + v.packets[i].offset,
                   got.packets[i].bytes.size()) == 0);
    }
    CHECK(f.dropped_packets == v.dropped);
    CHECK(f.stream_offset() == v.len);
  }
}

TEST_CASE("byte-at-a-time, random chunks and bulk feeding give identical output") {
  Rng rng(12345);
  for (int round = 0; round < 40; ++round) {
    std::vector<uint8_t> stream = random_x2_stream(rng, 80);
    Framer bulk;
    Collect a;
    bulk.feed(stream.data(), stream.size(), a);
    Framer single;
    Collect b;
    for (uint8_t byte : stream) single.feed(&byte, 1, b);
    Framer chunked;
    Collect c;
    for (size_t at = 0; at < stream.size();) {
      size_t n = 1 + rng.below(300);
      if (n > stream.size() - at) n = stream.size() - at;
      chunked.feed(stream.data() + at, n, c);
      at += n;
    }
    REQUIRE(a.packets.size() > 40);
    CHECK(a == b);
    CHECK(a == c);
    CHECK(bulk.dropped_packets == single.dropped_packets);
    CHECK(bulk.dropped_packets == chunked.dropped_packets);
    CHECK(bulk.bytes_skipped == single.bytes_skipped);
    CHECK(bulk.dropped_packets >= 1);
  }
}

TEST_CASE("every packet out of random garbage and corruption is whole, valid and in order") {
  Rng rng(777);
  std::vector<uint8_t> junk(200000);
  for (auto& b : junk) b = static_cast<uint8_t>(rng.below(4) == 0 ? 0xAA : rng.below(256));
  for (size_t i = 0; i + 1 < junk.size(); i += 97) junk[i + 1] = 0x55;  // many false headers
  Framer f;
  Collect got;
  f.feed(junk.data(), junk.size(), got);
  uint64_t last_end = 0;
  for (const auto& p : got.packets) {
    CHECK(p.offset >= last_end);
    CHECK(x2_xor_words(p.bytes.data(), p.bytes.size()) == 0);
    CHECK((p.bytes[4] & 1) == 1);
    CHECK((p.bytes[6] & 1) == 1);
    CHECK(memcmp(p.bytes.data(), junk.data() + p.offset, p.bytes.size()) == 0);
    last_end = p.offset + p.bytes.size();
  }
  CHECK(f.dropped_packets > 100);
}

TEST_CASE("a corrupt packet is dropped and the next good one is found") {
  std::vector<uint8_t> good = make_packet(0, 8, 100);
  std::vector<uint8_t> bad = good;
  bad[15] ^= 0x01;
  std::vector<uint8_t> s = bad;
  s.insert(s.end(), good.begin(), good.end());
  Framer f;
  Collect got;
  f.feed(s.data(), s.size(), got);
  REQUIRE(got.packets.size() == 1);
  CHECK(got.packets[0].offset == bad.size());
  CHECK(f.dropped_packets == 1);
}
