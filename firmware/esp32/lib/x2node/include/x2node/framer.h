// The X2 framer: whole, valid X2 scan packets out of a byte stream fed in any chunks.
// Same rules and counters as X2Framer in server/lidar_ips/ingest/uplink.py: hunt AA 55,
// LSN 1..40, check bits (bit 0 of FSA and LSA), checksum (XOR of all 16-bit words is 0);
// a rejected candidate is a dropped packet and the hunt resumes one byte after its AA.
// No heap: a candidate is held in a 90-byte buffer until it is complete.
#pragma once

#include <stddef.h>
#include <stdint.h>

#include "x2node/protocol_constants.h"

namespace x2node {

struct Packet {
  const uint8_t* data;  // valid only during the callback
  uint16_t size;        // 10 + 2 * lsn
  uint8_t lsn;
  bool ring_start;      // CT bit 0
  uint64_t offset;      // stream offset of its AA
};

class PacketSink {
 public:
  virtual void on_packet(const Packet& p) = 0;

 protected:
  ~PacketSink() = default;
};

class Framer {
 public:
  // Feed bytes; every valid packet completed by them goes to sink, in stream order.
  void feed(const uint8_t* data, size_t len, PacketSink& sink);
  // Stream offset just after the last byte fed.
  uint64_t stream_offset() const { return base_ + len_; }

  uint32_t dropped_packets = 0;  // candidates rejected: LSN, check bit or checksum
  uint64_t bytes_skipped = 0;    // bytes in no packet (garbage, A5 5A frames, rejected headers)
  uint32_t packets = 0;          // valid packets emitted

 private:
  void scan(PacketSink& sink);
  void drop_front(size_t n);
  size_t wanted() const;  // bytes the buffer needs before scan() can decide

  uint8_t buf_[protocol::kX2MaxPacketBytes] = {};
  size_t len_ = 0;
  uint64_t base_ = 0;  // stream offset of buf_[0]
};

// XOR of the packet's little-endian 16-bit words (0 for a valid packet).
uint16_t x2_xor_words(const uint8_t* packet, size_t size);

}  // namespace x2node
