// x2node-trace: runs a scripted scenario through the core's Uplink and prints every message
// it sends, in hex, one per line; tests/firmware/test_uplink_twin.py runs the same script
// through the Python reference (NodeUplink) and compares: the two must agree byte for byte.
//
// stdin: first line "RING_BYTES MAX_FRAME_BYTES FLUSH_AFTER_US BOOT_ID", then one op a line:
//   R HEX RX_END_US | S HEX T_US|- NOW_US | P NOW_US | F | C | D | M HEX NOW_US |
//   U ERRORS OVERRUNS | T NOW_US      (HEX "-" is empty)
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "x2node/uplink.h"

namespace {

uint8_t g_ring[1 << 20];
uint8_t g_frame[8192];
char g_line[1 << 18];
uint8_t g_bytes[1 << 17];

struct Print final : x2node::MessageSink {
  void send(const uint8_t* d, size_t n) override {
    for (size_t i = 0; i < n; ++i) printf("%02x", d[i]);
    printf("\n");
  }
};

size_t unhex(const char* s) {
  if (!strcmp(s, "-")) return 0;
  size_t n = 0;
  for (; s[0] && s[1]; s += 2) {
    char b[3] = {s[0], s[1], 0};
    g_bytes[n++] = static_cast<uint8_t>(strtoul(b, nullptr, 16));
  }
  return n;
}

}  // namespace

int main() {
  unsigned long ring_bytes, max_frame, flush, boot;
  if (!fgets(g_line, sizeof g_line, stdin) ||
      sscanf(g_line, "%lu %lu %lu %lu", &ring_bytes, &max_frame, &flush, &boot) != 4) {
    return 2;
  }
  x2node::UplinkConfig cfg;
  cfg.ring_bytes = static_cast<uint32_t>(ring_bytes);
  cfg.max_frame_bytes = static_cast<uint16_t>(max_frame);
  cfg.flush_after_us = static_cast<uint32_t>(flush);
  const size_t need = x2node::FrameRing::storage_bytes(ring_bytes, max_frame);
  if (need > sizeof g_ring) return 2;
  x2node::Uplink up(static_cast<uint32_t>(boot), cfg, {g_frame, g_ring, need});
  Print out;
  static char hex[sizeof g_line];
  static char arg2[64], arg3[64];
  while (fgets(g_line, sizeof g_line, stdin)) {
    const char op = g_line[0];
    unsigned long long a = 0, b = 0;
    if (op == 'R') {
      sscanf(g_line + 2, "%s %llu", hex, &a);
      up.feed_received(g_bytes, unhex(hex), a, out);
    } else if (op == 'S') {
      sscanf(g_line + 2, "%s %s %s", hex, arg2, arg3);
      const bool has_t = strcmp(arg2, "-") != 0;
      up.feed_samples(g_bytes, unhex(hex), has_t, has_t ? strtoull(arg2, nullptr, 10) : 0,
                      strtoull(arg3, nullptr, 10), out);
    } else if (op == 'P') {
      sscanf(g_line + 2, "%llu", &a);
      up.poll(a, out);
    } else if (op == 'F') {
      up.flush(out);
    } else if (op == 'C') {
      uint8_t hello[20];
      out.send(hello, up.connect(hello));
    } else if (op == 'D') {
      up.disconnect();
    } else if (op == 'M') {
      sscanf(g_line + 2, "%s %llu", hex, &a);
      const size_t n = unhex(hex);
      up.on_message(g_bytes, n, a, out);
    } else if (op == 'U') {
      sscanf(g_line + 2, "%llu %llu", &a, &b);
      up.note_uart_errors(static_cast<uint32_t>(a), static_cast<uint32_t>(b));
    } else if (op == 'T') {
      sscanf(g_line + 2, "%llu", &a);
      x2node::Status s{};
      s.node_clock_us = a;
      s.uptime_s = static_cast<uint32_t>(a / 1000000u);
      s.motor_duty_permille = 0xFFFF;
      s.rssi_dbm = 127;
      s.firmware_version = "trace";
      uint8_t st[80];
      out.send(st, up.status(st, s));
    }
  }
  return 0;
}
