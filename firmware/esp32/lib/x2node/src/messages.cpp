#include "x2node/messages.h"

#include <string.h>

#include "x2node/wire.h"

namespace x2node {

namespace p = protocol;

static void put_common(uint8_t* out, uint8_t type, uint8_t flags, uint16_t header_len) {
  out[0] = p::kMagic0;
  out[1] = p::kMagic1;
  out[2] = p::kVersionMajor;
  out[3] = p::kVersionMinor;
  out[4] = type;
  out[5] = flags;
  put_u16(out + 6, header_len);
}

void encode_data_header(uint8_t* out, const DataHeader& h) {
  put_common(out, p::kTypeData, h.flags, p::kDataHeaderBytes);
  put_u32(out + p::data::kSeq, h.seq);
  put_u16(out + p::data::kPayloadLen, h.payload_len);
  put_u16(out + p::data::kPacketCount, h.packet_count);
  put_u64(out + p::data::kNodeClockUs, h.node_clock_us);
  put_u16(out + p::data::kDroppedPackets, h.dropped_packets);
  put_u16(out + p::data::kUartErrors, h.uart_errors);
}

size_t compact_header_bytes(const DataHeader& h) {
  const bool counters = h.dropped_packets != 0 || h.uart_errors != 0;
  return p::kDataCompactHeaderBytes + (counters ? p::kCompactCountersBytes : 0);
}

void encode_compact_data_header(uint8_t* out, const DataHeader& h) {
  namespace f = p::data_compact;
  const size_t len = compact_header_bytes(h);
  const bool counters = len != p::kDataCompactHeaderBytes;
  const uint8_t flags = static_cast<uint8_t>(h.flags | (counters ? p::kDataFlagCounters : 0));
  put_common(out, p::kTypeDataCompact, flags, static_cast<uint16_t>(len));
  put_u32(out + f::kSeq, h.seq);
  put_u16(out + f::kPayloadLen, h.payload_len);
  put_u32(out + f::kNodeClockLo, static_cast<uint32_t>(h.node_clock_us));
  put_u16(out + f::kNodeClockHi, static_cast<uint16_t>(h.node_clock_us >> 32));
  if (counters) {
    put_u16(out + f::kDroppedPackets, h.dropped_packets);
    put_u16(out + f::kUartErrors, h.uart_errors);
  }
}

size_t encode_hello(uint8_t* out, uint32_t boot_id, uint32_t oldest_seq, uint32_t next_seq) {
  put_common(out, p::kTypeHello, 0, p::kHelloHeaderBytes);
  put_u32(out + p::hello::kBootId, boot_id);
  put_u32(out + p::hello::kOldestSeq, oldest_seq);
  put_u32(out + p::hello::kNextSeq, next_seq);
  return p::kHelloHeaderBytes;
}

size_t encode_status(uint8_t* out, const Status& s) {
  namespace f = p::status;
  put_common(out, p::kTypeStatus, 0, p::kStatusHeaderBytes);
  put_u64(out + f::kNodeClockUs, s.node_clock_us);
  put_u32(out + f::kUptimeS, s.uptime_s);
  put_u32(out + f::kFreeHeapBytes, s.free_heap_bytes);
  put_u32(out + f::kMinFreeHeapBytes, s.min_free_heap_bytes);
  put_u32(out + f::kUartOverruns, s.uart_overruns);
  put_u32(out + f::kUartErrors, s.uart_errors);
  put_u32(out + f::kDroppedPackets, s.dropped_packets);
  put_u32(out + f::kRingDroppedFrames, s.ring_dropped_frames);
  put_u32(out + f::kReconnects, s.reconnects);
  put_u16(out + f::kRingFrames, s.ring_frames);
  put_u16(out + f::kScanFreqCentihz, s.scan_freq_centihz);
  put_u16(out + f::kMotorDutyPermille, s.motor_duty_permille);
  out[f::kRssiDbm] = static_cast<uint8_t>(s.rssi_dbm);
  out[f::kResetReason] = s.reset_reason;
  uint8_t* v = out + f::kFirmwareVersion;
  memset(v, 0, p::kFirmwareVersionBytes);
  // Only printable ASCII goes out: the gateway refuses anything else.
  for (size_t i = 0; s.firmware_version && i < p::kFirmwareVersionBytes; ++i) {
    const char c = s.firmware_version[i];
    if (c == 0) break;
    v[i] = (c >= 0x20 && c <= 0x7E) ? static_cast<uint8_t>(c) : '?';
  }
  return p::kStatusHeaderBytes;
}

bool valid_utf8(const uint8_t* s, size_t len) {
  size_t i = 0;
  while (i < len) {
    const uint8_t c = s[i];
    if (c < 0x80) {
      ++i;
      continue;
    }
    size_t n;
    uint32_t cp;
    uint32_t min;
    if ((c & 0xE0) == 0xC0) {
      n = 1, cp = c & 0x1F, min = 0x80;
    } else if ((c & 0xF0) == 0xE0) {
      n = 2, cp = c & 0x0F, min = 0x800;
    } else if ((c & 0xF8) == 0xF0) {
      n = 3, cp = c & 0x07, min = 0x10000;
    } else {
      return false;
    }
    if (i + n >= len) return false;  // cut short
    for (size_t k = 1; k <= n; ++k) {
      if ((s[i + k] & 0xC0) != 0x80) return false;
      cp = (cp << 6) | (s[i + k] & 0x3F);
    }
    if (cp < min || cp > 0x10FFFF || (cp >= 0xD800 && cp <= 0xDFFF)) return false;
    i += n + 1;
  }
  return true;
}

uint16_t decode_gateway_message(const uint8_t* d, size_t len, GatewayMessage& m) {
  memset(&m, 0, sizeof m);
  if (len > p::kMaxFrameBytes) return p::kErrorTooLarge;
  // Magic first: a prefix of "LI" that is too short is truncated, anything else is bad magic.
  if ((len >= 1 && d[0] != p::kMagic0) || (len >= 2 && d[1] != p::kMagic1)) return p::kErrorBadMagic;
  if (len < p::kCommonHeaderBytes) return p::kErrorTruncated;
  if (d[2] != p::kVersionMajor) return p::kErrorBadVersion;
  const uint8_t minor = d[3];
  const uint8_t type = d[4];
  const uint8_t flags = d[5];
  const uint16_t header_len = get_u16(d + 6);
  size_t want;
  if (type == p::kTypeWelcome) {
    want = p::kWelcomeHeaderBytes;
    m.type = GatewayType::kWelcome;
  } else if (type == p::kTypeAck) {
    want = p::kAckHeaderBytes;
    m.type = GatewayType::kAck;
  } else if (type == p::kTypeError) {
    want = p::kErrorHeaderBytes;
    m.type = GatewayType::kError;
  } else {
    return p::kErrorBadField;  // unknown type, or a node -> gateway type
  }
  if (minor <= p::kVersionMinor && header_len != want) return p::kErrorLengthMismatch;
  if (header_len < want) return p::kErrorLengthMismatch;
  if (len < header_len) return p::kErrorTruncated;
  const size_t rest = len - header_len;
  // Flags: none defined for these types; a newer minor may define some.
  if (minor <= p::kVersionMinor && flags != 0) return p::kErrorBadField;
  m.minor = minor;
  m.flags = flags;
  if (m.type == GatewayType::kError) {
    m.code = get_u16(d + p::error::kCode);
    m.reason_len = get_u16(d + p::error::kReasonLen);
    m.seq = get_u32(d + p::error::kSeq);
    if (rest < m.reason_len) return p::kErrorTruncated;
    if (rest > m.reason_len) return p::kErrorLengthMismatch;
    m.reason = d + header_len;
    if (!valid_utf8(m.reason, m.reason_len)) return p::kErrorBadField;
    if (m.reason_len > p::kMaxErrorReasonBytes) return p::kErrorBadField;
    return 0;
  }
  if (rest > 0) return p::kErrorLengthMismatch;
  if (m.type == GatewayType::kAck) {
    m.boot_id = get_u32(d + p::ack::kBootId);
    m.seq = get_u32(d + p::ack::kNextSeq);
  } else {
    m.boot_id = get_u32(d + p::welcome::kBootId);
    m.seq = get_u32(d + p::welcome::kResumeSeq);
    m.max_frame_bytes = get_u16(d + p::welcome::kMaxFrameBytes);
    m.ack_every_frames = get_u16(d + p::welcome::kAckEveryFrames);
    m.ack_interval_ms = get_u16(d + p::welcome::kAckIntervalMs);
    m.status_interval_s = get_u16(d + p::welcome::kStatusIntervalS);
    if (m.max_frame_bytes < p::kMinMaxFrameBytes || m.max_frame_bytes > p::kMaxFrameBytes) {
      return p::kErrorBadField;
    }
    if (m.ack_every_frames == 0 || m.ack_interval_ms == 0 || m.status_interval_s == 0) {
      return p::kErrorBadField;
    }
  }
  if (m.boot_id == 0) return p::kErrorBadField;
  return 0;
}

}  // namespace x2node
