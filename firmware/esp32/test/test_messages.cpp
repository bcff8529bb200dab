// The encoder produces the gateway's golden frames byte for byte; the decoder reads the
// golden gateway messages and refuses every invalid one with the gateway's error code.
#include <doctest/doctest.h>
#include <string.h>

#include <vector>

#include "golden_encode.h"
#include "golden_vectors.h"
#include "x2node/messages.h"

using namespace x2node;

TEST_CASE("encoding the golden frames' fields gives their bytes exactly") {
  int encoded = 0;
  for (const auto& v : golden::kNodeFrames) {
    CAPTURE(v.name);
    std::vector<uint8_t> out(v.len + 64, 0xEE);
    const size_t n = golden::encode_node_frame(v, out.data());
    if (n == 0) continue;  // gateway -> node: decoded below
    ++encoded;
    REQUIRE(n == v.len);
    CHECK(memcmp(out.data(), v.bytes, n) == 0);
    CHECK(out[n] == 0xEE);  // nothing written past the message
  }
  CHECK(encoded >= 10);
}

TEST_CASE("the golden gateway messages decode to their fields") {
  int decoded = 0;
  for (const auto& v : golden::kNodeFrames) {
    if (v.kind != golden::kWelcome && v.kind != golden::kAck && v.kind != golden::kError) continue;
    CAPTURE(v.name);
    GatewayMessage m;
    REQUIRE(decode_gateway_message(v.bytes, v.len, m) == 0);
    ++decoded;
    if (v.kind == golden::kWelcome) {
      CHECK(m.type == GatewayType::kWelcome);
      CHECK(m.boot_id == v.f[0]);
      CHECK(m.seq == v.f[1]);
      CHECK(m.max_frame_bytes == v.f[2]);
      CHECK(m.ack_every_frames == v.f[3]);
      CHECK(m.ack_interval_ms == v.f[4]);
      CHECK(m.status_interval_s == v.f[5]);
    } else if (v.kind == golden::kAck) {
      CHECK(m.type == GatewayType::kAck);
      CHECK(m.boot_id == v.f[0]);
      CHECK(m.seq == v.f[1]);
    } else {
      CHECK(m.type == GatewayType::kError);
      CHECK(m.code == v.f[0]);
      CHECK(m.seq == v.f[1]);
      REQUIRE(m.reason_len == strlen(v.text));
      CHECK(memcmp(m.reason, v.text, m.reason_len) == 0);
    }
  }
  CHECK(decoded == 4);  // WELCOME (1.1 and 1.0), ACK, ERROR
}

TEST_CASE("every invalid golden gateway message is refused with the gateway's code") {
  for (const auto& v : golden::kBadGatewayFrames) {
    CAPTURE(v.name);
    GatewayMessage m;
    CHECK(decode_gateway_message(v.bytes, v.len, m) == v.code);
  }
  // Node -> gateway frames are not gateway messages.
  for (const auto& v : golden::kNodeFrames) {
    if (v.kind != golden::kData && v.kind != golden::kDataCompact && v.kind != golden::kStatus &&
        v.kind != golden::kHello)
      continue;
    GatewayMessage m;
    CHECK(decode_gateway_message(v.bytes, v.len, m) == protocol::kErrorBadField);
  }
}

TEST_CASE("no prefix of a gateway message decodes and none reads past its end") {
  for (const auto& v : golden::kNodeFrames) {
    if (v.kind != golden::kWelcome && v.kind != golden::kAck && v.kind != golden::kError) continue;
    for (size_t n = 0; n < v.len; ++n) {
      std::vector<uint8_t> cut(v.bytes, v.bytes + n);  // exact size: ASan sees any overread
      GatewayMessage m;
      CHECK(decode_gateway_message(cut.data(), cut.size(), m) != 0);
    }
  }
}

TEST_CASE("UTF-8 is checked as strictly as Python decodes it") {
  const uint8_t ok[] = {'a', 0xC3, 0xA9, 0xE2, 0x82, 0xAC, 0xF0, 0x9F, 0x98, 0x80};
  CHECK(valid_utf8(ok, sizeof ok));
  const uint8_t overlong[] = {0xC0, 0x80};
  const uint8_t surrogate[] = {0xED, 0xA0, 0x80};
  const uint8_t cut[] = {0xE2, 0x82};
  const uint8_t high[] = {0xF4, 0x90, 0x80, 0x80};
  CHECK_FALSE(valid_utf8(overlong, sizeof overlong));
  CHECK_FALSE(valid_utf8(surrogate, sizeof surrogate));
  CHECK_FALSE(valid_utf8(cut, sizeof cut));
  CHECK_FALSE(valid_utf8(high, sizeof high));
}
