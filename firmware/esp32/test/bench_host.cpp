// Prints the core's figures on this machine (benchmarks/firmware_framing.py runs it): CPU
// per X2 second of framing + encoding, bytes on the wire per second, framing latency and
// the RAM of the buffers. Not a test: figures, no assertions on speed.
#include <stdio.h>
#include <time.h>

#include "bench_scenario.h"

static uint8_t stream[60 * 7200];
static x2node::UplinkStorage<> storage;

int main() {
  const uint32_t seconds = 60;
  const size_t len = bench::make_stream(stream, sizeof stream, seconds);
  bench::Figures fig;
  timespec a, b;
  const int rounds = 20;
  clock_gettime(CLOCK_PROCESS_CPUTIME_ID, &a);
  for (int r = 0; r < rounds; ++r) {
    fig = bench::Figures();
    bench::run(stream, len, seconds, storage, fig);
  }
  clock_gettime(CLOCK_PROCESS_CPUTIME_ID, &b);
  const double cpu_s = (b.tv_sec - a.tv_sec) + (b.tv_nsec - a.tv_nsec) * 1e-9;
  const double per_x2_s_us = cpu_s / rounds / seconds * 1e6;
  const double ring_s = static_cast<double>(x2node::protocol::kDefaultRingBytes) /
                        (static_cast<double>(fig.data_bytes) / seconds);
  printf("x2 bytes per second        %.0f\n", static_cast<double>(fig.x2_bytes) / seconds);
  printf("cpu per X2 second (host)   %.1f us (framer + encoder + ring + link)\n", per_x2_s_us);
  printf("wire bytes per second      %.0f (target < 8000)\n",
         static_cast<double>(fig.wire_bytes) / seconds);
  printf("data frames per second     %.1f\n", static_cast<double>(fig.data_frames) / seconds);
  printf("framing latency max        %.1f ms (target < 20)\n", fig.max_latency_us / 1000.0);
  printf("buffer RAM                 %zu bytes (ring storage %zu + open frame %zu)\n",
         sizeof storage, sizeof storage.ring, sizeof storage.frame);
  printf("outage buffered            %.1f s (target >= 10 s in < 100 kB)\n", ring_s);
  printf("frames  flush_after_ms  wire_B/s  frames/s  latency_max_ms  outage_s\n");
  const uint32_t flushes[] = {10000, 15000, 18000, 20000, 25000, 30000};
  // 1.1: DATA_COMPACT frames (a 1.1 gateway); 1.0: DATA frames (a 1.0 gateway).
  const uint8_t minors[] = {1, 0};
  for (uint8_t minor : minors) {
    for (uint32_t f : flushes) {
      bench::Figures g;
      bench::run(stream, len, seconds, storage, g, f, minor);
      printf("%-6s  %14.0f  %8.0f  %8.1f  %14.1f  %8.1f\n", minor ? "1.1" : "1.0", f / 1000.0,
             static_cast<double>(g.wire_bytes) / seconds,
             static_cast<double>(g.data_frames) / seconds, g.max_latency_us / 1000.0,
             x2node::protocol::kDefaultRingBytes / (static_cast<double>(g.data_bytes) / seconds));
    }
  }
  {
    // The ESP32 build's ring (src/main.cpp): 84 KiB, so all buffers stay under 100 kB.
    static x2node::UplinkStorage<86016, 2048> esp;
    bench::Figures g;
    bench::run(stream, len, seconds, esp, g);
    // The Uplink's staging is ~1.2 x X2NODE_MAX_FEED_BYTES (1024 on the ESP32, 2048 here).
    const size_t staging = sizeof(x2node::Uplink) - 2048 * 6 / 5 + 1024 * 6 / 5;
    printf("esp32 build: ring + frame %zu bytes + Uplink ~%zu = ~%zu bytes, outage buffered "
           "%.1f s\n",
           sizeof esp, staging, sizeof esp + staging,
           86016.0 / (static_cast<double>(g.data_bytes) / seconds));
  }
  printf("core objects: Uplink %zu, Link %zu bytes\n", sizeof(x2node::Uplink),
         sizeof(x2node::Link));
  return 0;
}
