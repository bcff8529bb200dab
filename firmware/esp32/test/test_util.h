// Helpers shared by the host tests: a seeded RNG, X2 packet builders, collecting sinks.
#pragma once

#include <stdint.h>
#include <string.h>

#include <string>
#include <vector>

#include "x2node/framer.h"
#include "x2node/uplink.h"

struct Rng {  // xorshift64*: seeded, the same sequence on every run
  explicit Rng(uint64_t seed) : s(seed ? seed : 1) {}
  uint64_t next() {
    s ^= s >> 12;
    s ^= s << 25;
    s ^= s >> 27;
    return s * 2685821657736338717ull;
  }
  uint32_t below(uint32_t n) { return static_cast<uint32_t>(next() % n); }
  uint64_t s;
};

// An X2 scan packet (ct, lsn samples) with valid check bits and checksum.
inline std::vector<uint8_t> make_packet(uint8_t ct, uint8_t lsn, uint16_t sample_base) {
  std::vector<uint8_t> p(10 + 2 * lsn);
  p[0] = 0xAA;
  p[1] = 0x55;
  p[2] = ct;
  p[3] = lsn;
  p[4] = 0x81;
  p[5] = 0x14;
  p[6] = 0x41;
  p[7] = 0x16;
  for (int i = 0; i < lsn; ++i) {
    const uint16_t w = static_cast<uint16_t>(sample_base + 40 * i);
    p[10 + 2 * i] = static_cast<uint8_t>(w);
    p[11 + 2 * i] = static_cast<uint8_t>(w >> 8);
  }
  p[8] = p[9] = 0;
  const uint16_t cs = x2node::x2_xor_words(p.data(), p.size());
  p[8] = static_cast<uint8_t>(cs);
  p[9] = static_cast<uint8_t>(cs >> 8);
  return p;
}

// Packets with garbage, corrupt packets, ring starts and A5 5A info frames between them.
inline std::vector<uint8_t> random_x2_stream(Rng& rng, int packets) {
  std::vector<uint8_t> out = {0xA5, 0x5A, 0x14, 0x00, 0x00, 0x00, 0x04, 0x00, 0xAA};
  for (int i = 0; i < packets; ++i) {
    if (i % 20 == 0) {
      auto r = make_packet(0x79, 1, 0);
      out.insert(out.end(), r.begin(), r.end());
    }
    auto p = make_packet(0, static_cast<uint8_t>(1 + rng.below(40)),
                         static_cast<uint16_t>(rng.below(30000)));
    if (i % 17 == 5) p[p.size() - 1] ^= 0x10;  // checksum mismatch
    if (i % 23 == 7) p[4] &= 0xFE;               // check bit
    out.insert(out.end(), p.begin(), p.end());
    if (i % 11 == 3) {
      for (int k = 0; k < 7; ++k) out.push_back(static_cast<uint8_t>(rng.below(256)));
    }
  }
  return out;
}

struct GotPacket {
  std::vector<uint8_t> bytes;
  uint64_t offset;
  uint8_t lsn;
  bool ring_start;
  bool operator==(const GotPacket& o) const {
    return bytes == o.bytes && offset == o.offset && lsn == o.lsn && ring_start == o.ring_start;
  }
};

struct Collect final : x2node::PacketSink {
  std::vector<GotPacket> packets;
  void on_packet(const x2node::Packet& p) override {
    packets.push_back({std::vector<uint8_t>(p.data, p.data + p.size), p.offset, p.lsn, p.ring_start});
  }
  bool operator==(const Collect& o) const { return packets == o.packets; }
};

struct Wire final : x2node::MessageSink {  // what went out, message by message
  std::vector<std::vector<uint8_t>> sent;
  void send(const uint8_t* d, size_t n) override { sent.emplace_back(d, d + n); }
};
