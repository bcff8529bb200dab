// Encoders of the node -> gateway messages (DATA and DATA_COMPACT headers, STATUS, HELLO)
// and the decoder of the gateway -> node messages (WELCOME, ACK, ERROR) of node ingest
// protocol 1.1
// (docs/protocol.md). Same checks as decode_gateway_message in server/lidar_ips/protocol.py.
#pragma once

#include <stddef.h>
#include <stdint.h>

#include "x2node/protocol_constants.h"

namespace x2node {

struct DataHeader {
  uint32_t seq;
  uint16_t payload_len;
  uint16_t packet_count;
  uint64_t node_clock_us;
  uint16_t dropped_packets;
  uint16_t uart_errors;
  uint8_t flags;
};

// Writes the 28-byte DATA header to out (the payload follows it).
void encode_data_header(uint8_t* out, const DataHeader& h);

// The size of h's DATA_COMPACT header: 20 bytes, 24 when a counter is not zero.
size_t compact_header_bytes(const DataHeader& h);
// Writes h's DATA_COMPACT header (compact_header_bytes(h) bytes; packet_count is not part
// of it, node_clock_us must fit 48 bits) to out; the payload follows it.
void encode_compact_data_header(uint8_t* out, const DataHeader& h);

// Writes the 20-byte HELLO; returns its size.
size_t encode_hello(uint8_t* out, uint32_t boot_id, uint32_t oldest_seq, uint32_t next_seq);

struct Status {
  uint64_t node_clock_us;
  uint32_t uptime_s;
  uint32_t free_heap_bytes;
  uint32_t min_free_heap_bytes;
  uint32_t uart_overruns;
  uint32_t uart_errors;
  uint32_t dropped_packets;
  uint32_t ring_dropped_frames;
  uint32_t reconnects;
  uint16_t ring_frames;
  uint16_t scan_freq_centihz;    // 0 unknown
  uint16_t motor_duty_permille;  // 0xFFFF unknown
  int8_t rssi_dbm;               // 127 unknown
  uint8_t reset_reason;          // esp_reset_reason_t, 0 unknown
  const char* firmware_version;  // printable ASCII; cut to 24 bytes
};

// Writes the 80-byte STATUS; returns its size.
size_t encode_status(uint8_t* out, const Status& s);

enum class GatewayType : uint8_t { kWelcome, kAck, kError };

struct GatewayMessage {
  GatewayType type;
  uint8_t minor;
  uint8_t flags;
  uint32_t boot_id;            // WELCOME, ACK
  uint32_t seq;                // WELCOME resume_seq, ACK next_seq, ERROR seq
  uint16_t max_frame_bytes;    // WELCOME
  uint16_t ack_every_frames;   // WELCOME
  uint16_t ack_interval_ms;    // WELCOME
  uint16_t status_interval_s;  // WELCOME
  uint16_t code;               // ERROR
  uint16_t reason_len;         // ERROR
  const uint8_t* reason;       // ERROR: UTF-8, points into the decoded message
};

// Decodes one gateway -> node message; returns 0 and fills msg, or the ERROR code
// (protocol::kErrorBadMagic ...) naming what is wrong, as the gateway's decoder would.
uint16_t decode_gateway_message(const uint8_t* data, size_t len, GatewayMessage& msg);

// Strict UTF-8 (no overlongs, surrogates or code points above U+10FFFF), as Python decodes.
bool valid_utf8(const uint8_t* s, size_t len);

}  // namespace x2node
