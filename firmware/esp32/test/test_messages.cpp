// The encoder produces the gateway's golden frames byte for byte; the decoder reads the
// golden gateway messages and refuses every invalid one with the gateway's error code.
#include <doctest/doctest.h>
#include <string.h>

#include <vector>

#include "golden_vectors.h"
#include "x2node/messages.h"

using namespace x2node;

TEST_CASE("encoding the golden frames' fields gives their bytes exactly") {
  int encoded = 0;
  for (const auto& v : golden::kNodeFrames) {
    CAPTURE(v.name);
    std::vector<uint8_t> out(v.len + 64, 0xEE);
    size_t n = 0;
    if (v.kind == golden::kData) {
      DataHeader h{};
      h.seq = static_cast<uint32_t>(v.f[0]);
      h.node_clock_us = v.f[1];
      h.packet_count = static_cast<uint16_t>(v.f[2]);
      h.dropped_packets = static_cast<uint16_t>(v.f[3]);
      h.uart_errors = static_cast<uint16_t>(v.f[4]);
      h.flags = static_cast<uint8_t>(v.f[5]);
      h.payload_len = static_cast<uint16_t>(v.payload_len);
      encode_data_header(out.data(), h);
      memcpy(out.data() + 28, v.payload, v.payload_len);
      n = 28 + v.payload_len;
    } else if (v.kind == golden::kDataCompact) {
      DataHeader h{};
      h.seq = static_cast<uint32_t>(v.f[0]);
      h.node_clock_us = v.f[1];
      h.dropped_packets = static_cast<uint16_t>(v.f[2]);
      h.uart_errors = static_cast<uint16_t>(v.f[3]);
      h.flags = static_cast<uint8_t>(v.f[4]);
      h.payload_len = static_cast<uint16_t>(v.payload_len);
      const size_t head = compact_header_bytes(h);
      encode_compact_data_header(out.data(), h);
      memcpy(out.data() + head, v.payload, v.payload_len);
      n = head + v.payload_len;
    } else if (v.kind == golden::kStatus) {
      Status s{};
      s.node_clock_us = v.f[0];
      s.uptime_s = static_cast<uint32_t>(v.f[1]);
      s.free_heap_bytes = static_cast<uint32_t>(v.f[2]);
      s.min_free_heap_bytes = static_cast<uint32_t>(v.f[3]);
      s.uart_overruns = static_cast<uint32_t>(v.f[4]);
      s.uart_errors = static_cast<uint32_t>(v.f[5]);
      s.dropped_packets = static_cast<uint32_t>(v.f[6]);
      s.ring_dropped_frames = static_cast<uint32_t>(v.f[7]);
      s.reconnects = static_cast<uint32_t>(v.f[8]);
      s.ring_frames = static_cast<uint16_t>(v.f[9]);
      s.scan_freq_centihz = static_cast<uint16_t>(v.f[10]);
      s.motor_duty_permille = static_cast<uint16_t>(v.f[11]);
      s.rssi_dbm = static_cast<int8_t>(v.f[12] & 0xFF);
      s.reset_reason = static_cast<uint8_t>(v.f[13]);
      s.firmware_version = v.text;
      n = encode_status(out.data(), s);
    } else if (v.kind == golden::kHello) {
      n = encode_hello(out.data(), static_cast<uint32_t>(v.f[0]), static_cast<uint32_t>(v.f[1]),
                       static_cast<uint32_t>(v.f[2]));
    } else {
      continue;  // gateway -> node: decoded below
    }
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
