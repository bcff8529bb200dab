// The firmware's encoders applied to a golden node -> gateway frame's fields: what both
// test runners (doctest on the host, the rv32 runner under QEMU) compare with the frame's
// bytes. No STL: the rv32 build has no C++ library.
#pragma once

#include <stddef.h>
#include <stdint.h>
#include <string.h>

#include "golden_vectors.h"
#include "x2node/messages.h"

namespace golden {

// Encodes v's fields into out (room for v.len bytes) and returns the size written, or 0
// for a gateway -> node message (those are decoded, not encoded).
inline size_t encode_node_frame(const NodeFrame& v, uint8_t* out) {
  if (v.kind == kData || v.kind == kDataCompact) {
    const bool compact = v.kind == kDataCompact;
    x2node::DataHeader h{};
    h.seq = static_cast<uint32_t>(v.f[0]);
    h.node_clock_us = v.f[1];
    // DATA: seq, clock, packet_count, dropped, uart, flags; DATA_COMPACT: no packet_count.
    const uint64_t* rest = compact ? v.f + 2 : v.f + 3;
    h.packet_count = compact ? 0 : static_cast<uint16_t>(v.f[2]);
    h.dropped_packets = static_cast<uint16_t>(rest[0]);
    h.uart_errors = static_cast<uint16_t>(rest[1]);
    h.flags = static_cast<uint8_t>(rest[2]);
    h.payload_len = static_cast<uint16_t>(v.payload_len);
    size_t head = x2node::protocol::kDataHeaderBytes;
    if (compact) {
      head = x2node::compact_header_bytes(h);
      x2node::encode_compact_data_header(out, h);
    } else {
      x2node::encode_data_header(out, h);
    }
    memcpy(out + head, v.payload, v.payload_len);
    return head + v.payload_len;
  }
  if (v.kind == kStatus) {
    x2node::Status s{};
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
    return x2node::encode_status(out, s);
  }
  if (v.kind == kHello) {
    return x2node::encode_hello(out, static_cast<uint32_t>(v.f[0]),
                                static_cast<uint32_t>(v.f[1]), static_cast<uint32_t>(v.f[2]));
  }
  return 0;
}

}  // namespace golden
