// The framing benchmark shared by the host bench (x2node_bench) and the rv32 runner: one
// node's X2 stream at 6 Hz (3000 samples/s: a ring start and 12.5 40-sample packets per
// revolution) in real time: the X2 sends a packet at line rate (87 us a byte) once its
// samples are taken (40 samples: every 13.3 ms), and the UART driver hands each burst over
// on its RX timeout; the core frames and encodes while streaming. An event loop serves the
// bursts and the flush deadline in time order, as the glue does.
// No STL: the rv32 build has no C++ library.
#pragma once

#include <stdint.h>
#include <string.h>

#include "x2node/framer.h"
#include "x2node/link.h"
#include "x2node/uplink.h"
#include "x2node/wire.h"

namespace bench {

struct Figures {
  uint64_t x2_bytes = 0;
  uint64_t x2_seconds = 0;
  uint64_t messages = 0;
  uint64_t wire_bytes = 0;  // protocol bytes + WebSocket client framing (2 + 4 mask [+ 2])
  uint64_t data_frames = 0;
  uint64_t max_latency_us = 0;  // a frame's first packet's last byte -> the frame sent
  uint64_t data_bytes = 0;  // encoded DATA frames: what the ring fills with during an outage
};

struct CountingSink final : x2node::MessageSink {
  Figures* fig;
  void send(const uint8_t* d, size_t n) override {
    ++fig->messages;
    fig->wire_bytes += n + (n < 126 ? 6 : 8);
    if (d[4] == x2node::protocol::kTypeData || d[4] == x2node::protocol::kTypeDataCompact) {
      ++fig->data_frames;
      fig->data_bytes += n;
    }
  }
};

// Writes an X2 packet with valid check bits and checksum; returns its size.
inline size_t put_packet(uint8_t* p, uint8_t ct, uint8_t lsn, uint16_t fsa, uint32_t seed) {
  p[0] = 0xAA;
  p[1] = 0x55;
  p[2] = ct;
  p[3] = lsn;
  p[4] = static_cast<uint8_t>(fsa | 1);
  p[5] = static_cast<uint8_t>(fsa >> 8);
  p[6] = static_cast<uint8_t>((fsa + 64) | 1);
  p[7] = static_cast<uint8_t>((fsa + 64) >> 8);
  p[8] = p[9] = 0;
  for (int i = 0; i < lsn; ++i) {
    seed = seed * 1103515245u + 12345u;
    const uint16_t w = static_cast<uint16_t>(400 + ((seed >> 16) % 16000));
    p[10 + 2 * i] = static_cast<uint8_t>(w);
    p[11 + 2 * i] = static_cast<uint8_t>(w >> 8);
  }
  const size_t size = 10u + 2u * lsn;
  const uint16_t cs = x2node::x2_xor_words(p, size);
  p[8] = static_cast<uint8_t>(cs);
  p[9] = static_cast<uint8_t>(cs >> 8);
  return size;
}

// Fills buf with `seconds` of X2 output at 6 Hz; returns the bytes written.
inline size_t make_stream(uint8_t* buf, size_t cap, uint32_t seconds) {
  size_t n = 0;
  uint32_t samples_left = 0;
  for (uint32_t rev = 0; rev < seconds * 6; ++rev) {
    if (n + 12 > cap) break;
    n += put_packet(buf + n, 0x79, 1, 0, rev);  // ring start, 6.0 Hz in the CT bits
    samples_left += 500;
    while (samples_left > 0 && n + 90 <= cap) {
      const uint8_t lsn = samples_left >= 40 ? 40 : static_cast<uint8_t>(samples_left);
      n += put_packet(buf + n, 0, lsn, static_cast<uint16_t>(rev * 7), rev * 1000 + samples_left);
      samples_left -= lsn;
    }
  }
  return n;
}

// Runs the stream through an Uplink that is streaming; fills fig.
template <class Storage>
inline void run(const uint8_t* stream, size_t len, uint32_t seconds, Storage& storage, Figures& fig,
                uint32_t flush_after_us = x2node::protocol::kDefaultFlushAfterUs,
                uint8_t gateway_minor = x2node::protocol::kVersionMinor) {
  x2node::UplinkConfig cfg;
  cfg.flush_after_us = flush_after_us;
  x2node::Uplink up(0x12345678u, cfg, storage.buffers());
  x2node::Link link(up, 1);
  CountingSink sink;
  sink.fig = &fig;
  x2node::Status platform{};
  platform.firmware_version = "bench";
  uint64_t now = 1000000;
  link.tick(now, sink, platform);
  link.opened(now, sink);
  // gateway_minor 1: DATA_COMPACT frames; 0: a 1.0 gateway, DATA frames
  uint8_t welcome[24] = {0x4C, 0x49, 1, gateway_minor, 0x81, 0, 24, 0, 0x78, 0x56, 0x34, 0x12,
                         0, 0, 0, 0, 0x00, 0x08, 16, 0, 250, 0, 10, 0};
  link.message(welcome, sizeof welcome, now, sink);
  const uint64_t byte_us = x2node::protocol::kX2ByteUs;
  size_t at = 0;
  uint64_t samples = 0;  // taken so far: the X2's clock
  const uint64_t t0 = now;
  // A burst: the next packet, with a ring start right before it (it carries no samples).
  size_t chunk = 0;
  uint64_t next_chunk_us = 0;
  auto next_burst = [&]() {
    size_t n = 0;
    uint32_t lsn = 0;
    while (at + n < len) {
      const size_t size = 10u + 2u * stream[at + n + 3];
      const bool ring = stream[at + n + 2] & 1;
      n += size;
      if (!ring) {
        lsn = stream[at + n - size + 3];
        break;
      }
    }
    samples += lsn;
    chunk = n;
    next_chunk_us = t0 + samples * 1000000 / 3000 + n * byte_us;
  };
  next_burst();
  uint64_t ack_sent = 0;
  while (at < len) {
    uint64_t due = 0;
    const bool open = up.flush_due(due);
    const uint64_t first_done = open ? due - cfg.flush_after_us : 0;
    const uint64_t frames_before = fig.data_frames;
    if (open && due < next_chunk_us) {
      now = due;
      up.poll(now, sink);
    } else {
      now = next_chunk_us;
      up.feed_received(stream + at, chunk, now, sink);
      at += chunk;
      if (at < len) next_burst();
    }
    if (open && fig.data_frames != frames_before && now - first_done > fig.max_latency_us) {
      fig.max_latency_us = now - first_done;
    }
    link.tick(now, sink, platform);
    if (fig.data_frames >= ack_sent + 16) {  // the gateway acknowledges every 16 frames
      ack_sent = fig.data_frames;
      uint8_t ack[16] = {0x4C, 0x49, 1, 0, 0x82, 0, 16, 0, 0x78, 0x56, 0x34, 0x12, 0, 0, 0, 0};
      x2node::put_u32(ack + 12, up.next_seq());
      link.message(ack, sizeof ack, now, sink);
    }
  }
  up.flush(sink);
  fig.x2_bytes = len;
  fig.x2_seconds = seconds;
}

}  // namespace bench
