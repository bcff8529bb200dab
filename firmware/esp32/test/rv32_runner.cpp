// The core's framer, encoder, decoder and ring tests for rv32imc (the ESP32-C3's instruction
// set), run under qemu-system-riscv32 with semihosting: no C++ library, no test framework,
// the golden vectors compiled in from tests/vectors/. Exits with the number of failures.
// Also counts the instructions the core spends per X2 second (rdinstret; QEMU runs with
// -icount so the count is exact).
#include <stdio.h>
#include <string.h>

#include "bench_scenario.h"
#include "golden_encode.h"
#include "golden_vectors.h"
#include "x2node/framer.h"
#include "x2node/messages.h"
#include "x2node/ring.h"
#include "x2node/uplink.h"
#include "x2node/wire.h"

static int failures = 0;
static int checks = 0;
#define CHECK(cond)                                                     \
  do {                                                                  \
    ++checks;                                                           \
    if (!(cond)) {                                                      \
      ++failures;                                                       \
      printf("FAIL %s:%d: %s (%s)\n", __FILE__, __LINE__, #cond, what); \
    }                                                                   \
  } while (0)

struct Packets final : x2node::PacketSink {
  uint32_t offsets[64];
  uint8_t lsns[64];
  bool rings[64];
  size_t n = 0;
  void on_packet(const x2node::Packet& p) override {
    if (n < 64) {
      offsets[n] = static_cast<uint32_t>(p.offset);
      lsns[n] = p.lsn;
      rings[n] = p.ring_start;
    }
    ++n;
  }
};

static void test_framer() {
  for (const auto& v : golden::kX2Vectors) {
    const char* what = v.name;
    for (int mode = 0; mode < 2; ++mode) {  // bulk, then byte at a time
      x2node::Framer f;
      Packets got;
      if (mode == 0) {
        f.feed(v.bytes, v.len, got);
      } else {
        for (size_t i = 0; i < v.len; ++i) f.feed(v.bytes + i, 1, got);
      }
      CHECK(got.n == v.n_packets);
      for (size_t i = 0; i < v.n_packets && i < got.n; ++i) {
        CHECK(got.offsets[i] == v.packets[i].offset);
        CHECK(got.lsns[i] == v.packets[i].lsn);
        CHECK(got.rings[i] == v.packets[i].ring_start);
      }
      CHECK(f.dropped_packets == v.dropped);
    }
  }
}

static void test_encoder() {
  static uint8_t out[2100];
  for (const auto& v : golden::kNodeFrames) {
    const char* what = v.name;
    const size_t n = golden::encode_node_frame(v, out);
    if (n == 0) {
      x2node::GatewayMessage m;
      CHECK(x2node::decode_gateway_message(v.bytes, v.len, m) == 0);
      continue;
    }
    CHECK(n == v.len && memcmp(out, v.bytes, n) == 0);
  }
  for (const auto& v : golden::kBadGatewayFrames) {
    const char* what = v.name;
    x2node::GatewayMessage m;
    CHECK(x2node::decode_gateway_message(v.bytes, v.len, m) == v.code);
  }
}

struct Count final : x2node::MessageSink {
  uint32_t messages = 0;
  uint32_t last_seq = 0;
  void send(const uint8_t* d, size_t) override {
    ++messages;
    if (d[4] == x2node::protocol::kTypeData || d[4] == x2node::protocol::kTypeDataCompact)
      last_seq = x2node::get_u32(d + 8);
  }
};

static x2node::UplinkStorage<8192, 2048> small;

static void test_ring_and_resend() {
  const char* what = "ring";
  x2node::UplinkConfig cfg;
  cfg.ring_bytes = 8192;
  x2node::Uplink up(77, cfg, small.buffers());
  Count out;
  uint8_t pk[90];
  const size_t n = bench::put_packet(pk, 0, 40, 0, 1);
  for (uint64_t i = 0; i < 500; ++i) up.feed_received(pk, n, i * 16000, out);
  up.flush(out);
  CHECK(out.messages == 0);
  CHECK(up.ring().bytes() <= 8192);
  CHECK(up.ring().dropped_frames() + up.ring().frames() == up.counters().frames);
  uint8_t hello[20];
  CHECK(up.connect(hello) == 20);
  CHECK(x2node::get_u32(hello + 12) == up.oldest_seq());
  uint8_t welcome[24] = {0x4C, 0x49, 1, 0, 0x81, 0, 24, 0, 77, 0, 0, 0, 0, 0, 0, 0, 0, 8, 16, 0, 250, 0, 10, 0};
  x2node::put_u32(welcome + 12, up.oldest_seq() + 3);
  const size_t expect = up.ring().frames() - 3;
  up.on_message(welcome, sizeof welcome, 9000000, out);
  CHECK(up.streaming());
  CHECK(out.messages == expect);
  CHECK(out.last_seq == up.next_seq() - 1);
  uint8_t ack[16] = {0x4C, 0x49, 1, 0, 0x82, 0, 16, 0, 77, 0, 0, 0, 0, 0, 0, 0};
  x2node::put_u32(ack + 12, up.next_seq());
  up.on_message(ack, sizeof ack, 9000001, out);
  CHECK(up.ring().empty());
}

static uint64_t instret() {
  uint32_t hi, lo, hi2;
  do {
    asm volatile("rdinstreth %0" : "=r"(hi));
    asm volatile("rdinstret %0" : "=r"(lo));
    asm volatile("rdinstreth %0" : "=r"(hi2));
  } while (hi != hi2);
  return (static_cast<uint64_t>(hi) << 32) | lo;
}

static uint8_t stream[10 * 7200];
static x2node::UplinkStorage<> storage;

static void bench_instructions() {
  const uint32_t seconds = 10;
  const size_t len = bench::make_stream(stream, sizeof stream, seconds);
  bench::Figures fig;
  const uint64_t a = instret();
  bench::run(stream, len, seconds, storage, fig);
  const uint64_t b = instret();
  const uint64_t per_s = (b - a) / seconds;
  printf("rv32imc: %lu instructions per X2 second (framer + encoder + ring + link), "
         "%lu X2 bytes/s; at 160 MHz and 1 instruction/cycle: %lu us CPU per X2 second\n",
         static_cast<unsigned long>(per_s), static_cast<unsigned long>(len / seconds),
         static_cast<unsigned long>(per_s / 160));
  printf("rv32imc: wire %lu B/s, max framing latency %lu us\n",
         static_cast<unsigned long>(fig.wire_bytes / seconds),
         static_cast<unsigned long>(fig.max_latency_us));
}

int main() {
  test_framer();
  test_encoder();
  test_ring_and_resend();
  bench_instructions();
  printf("rv32imc: %d checks, %d failures\n", checks, failures);
  return failures;
}
