// One node's framing, ring and resend logic: the C++ twin of NodeUplink in
// server/lidar_ips/ingest/uplink.py, message for message and byte for byte.
//
// Each accepted X2 packet is stamped with the node clock at its first sample, packed into a
// DATA frame (closed when the next packet would not fit in max_frame_bytes, or once its
// first packet's arrival is flush_after_us old; a DATA_COMPACT frame, 8 bytes shorter, once
// a gateway's WELCOME said it speaks minor 1), kept in the ring until acknowledged, and
// sent at once while streaming. On each connection: HELLO, wait for WELCOME, then the ring
// is resent from resume_seq (RESENT flag on frames sent before) and new frames follow.
// The caller owns the socket and the clock (now_us: node clock, us since boot).
#pragma once

#include <stddef.h>
#include <stdint.h>

#include "x2node/framer.h"
#include "x2node/messages.h"
#include "x2node/protocol_constants.h"
#include "x2node/ring.h"

namespace x2node {

class MessageSink {
 public:
  // One complete protocol message, to go out as one binary WebSocket message.
  virtual void send(const uint8_t* data, size_t len) = 0;

 protected:
  ~MessageSink() = default;
};

class RingStartListener {
 public:
  // A ring-start packet (a new revolution) stamped at stamp_us: the motor PID's input.
  virtual void on_ring_start(uint64_t stamp_us) = 0;

 protected:
  ~RingStartListener() = default;
};

struct UplinkConfig {
  uint16_t max_frame_bytes = protocol::kDefaultMaxFrameBytes;  // until a WELCOME lowers it
  uint32_t flush_after_us = protocol::kDefaultFlushAfterUs;    // framing latency budget
  uint32_t ring_bytes = protocol::kDefaultRingBytes;           // encoded frames kept
  uint32_t sample_rate_hz = protocol::kX2SampleRateHz;
};

struct UplinkCounters {  // totals since boot (they go into STATUS)
  uint32_t frames = 0;
  uint32_t packets = 0;
  uint32_t frames_sent = 0;
  uint32_t frames_resent = 0;
  uint32_t acks = 0;
  uint32_t errors_received = 0;
  uint32_t connections = 0;
  uint32_t uart_errors = 0;
  uint32_t uart_overruns = 0;
  uint32_t bad_gateway_messages = 0;
  uint32_t streams = 1;  // boot_ids used (a new one when seq runs out)
};

struct UplinkBuffers {
  uint8_t* frame;  // config.max_frame_bytes bytes: the open frame
  uint8_t* ring;   // FrameRing::storage_bytes(ring_bytes, max_frame_bytes) bytes
  size_t ring_capacity;
};

// Statically allocated buffers for an Uplink with these sizes.
template <size_t RingBytes = protocol::kDefaultRingBytes,
          size_t MaxFrame = protocol::kDefaultMaxFrameBytes>
struct UplinkStorage {
  uint8_t frame[MaxFrame];
  uint8_t ring[FrameRing::storage_bytes(RingBytes, MaxFrame)];
  UplinkBuffers buffers() { return UplinkBuffers{frame, ring, sizeof ring}; }
};

class Uplink : private PacketSink {
 public:
  Uplink(uint32_t boot_id, const UplinkConfig& config, const UplinkBuffers& buffers);

  // X2 bytes off a UART, the last of them received at rx_end_us (the clock-stamp rule of
  // docs/protocol.md: t_header = rx_end - bytes_after_header * 87 us, minus LSN / 3000 s).
  void feed_received(const uint8_t* data, size_t len, uint64_t rx_end_us, MessageSink& out);
  // X2 bytes whose sample times are known (a capture): has_t: t_us is the time of the first
  // sample of the first packet starting in data; else continue by counting at 3000 Hz.
  void feed_samples(const uint8_t* data, size_t len, bool has_t, uint64_t t_us, uint64_t now_us,
                    MessageSink& out);
  void note_uart_errors(uint32_t errors, uint32_t overruns = 0);

  // The flush timer: close a frame whose first packet has waited flush_after_us.
  void poll(uint64_t now_us, MessageSink& out);
  // When poll() will close the open frame; false when none is open.
  bool flush_due(uint64_t& at_us) const;
  // Close the open frame now (the end of a finite source).
  void flush(MessageSink& out);

  // A socket opened: writes the HELLO (20 bytes) to send first; returns its size.
  size_t connect(uint8_t* hello);
  void disconnect() { state_ = State::kOffline; }
  // A gateway message: WELCOME starts streaming (the ring is resent), ACK frees.
  void on_message(const uint8_t* data, size_t len, uint64_t now_us, MessageSink& out);

  // Frames are outstanding on a streaming link and no ACK came for timeout_us.
  bool ack_overdue(uint64_t now_us, uint64_t timeout_us) const;

  // The STATUS from these counters and the platform's readings in s (the counter fields of
  // s are overwritten); returns its size (80).
  size_t status(uint8_t* out, Status s) const;

  void set_ring_start_listener(RingStartListener* l) { ring_listener_ = l; }

  bool streaming() const { return state_ == State::kStreaming; }
  bool hello_sent() const { return state_ == State::kHelloSent; }
  uint32_t boot_id() const { return boot_id_; }
  uint32_t next_seq() const { return next_seq_; }
  uint32_t oldest_seq() const { return ring_.empty() ? next_seq_ : ring_.oldest_seq(); }
  uint16_t max_frame_bytes() const { return max_frame_; }
  const FrameRing& ring() const { return ring_; }
  const Framer& framer() const { return framer_; }
  const UplinkCounters& counters() const { return c_; }
  bool has_welcome() const { return have_welcome_; }
  // New frames are DATA_COMPACT (the last WELCOME's minor was 1 or more).
  bool compact() const { return compact_; }
  const GatewayMessage& welcome() const { return welcome_; }
  uint16_t last_error_code() const { return last_error_code_; }
  uint32_t last_error_seq() const { return last_error_seq_; }

 private:
  enum class State : uint8_t { kOffline, kHelloSent, kStreaming };
  enum class Mode : uint8_t { kReceived, kSamples };
  static constexpr size_t kMaxRecords = 16;

 public:
  // Larger feeds are cut into pieces of this size: the packets of a piece are staged, and
  // framed once the framer has seen the whole piece, as the reference does (so a frame's
  // dropped_packets includes the rejections found later in the same piece).
  // Staging costs about 1.2 x this in RAM: the ESP32 build reads 1024 bytes at a time and
  // sets X2NODE_MAX_FEED_BYTES=1024.
#ifndef X2NODE_MAX_FEED_BYTES
#define X2NODE_MAX_FEED_BYTES 2048
#endif
  static constexpr size_t kMaxFeedBytes = X2NODE_MAX_FEED_BYTES;

 private:
  static constexpr size_t kStageBytes =
      kMaxFeedBytes + protocol::kX2MaxPacketBytes +
      2 * ((kMaxFeedBytes + protocol::kX2MaxPacketBytes) / protocol::kX2MinPacketBytes + 1);

  void on_packet(const Packet& p) override;
  void feed_piece(const uint8_t* data, size_t len);
  void add(const uint8_t* packet, size_t size, uint64_t offset);
  void after_feed(uint64_t now_us);
  void close();
  void send_at(size_t pos);
  void new_stream();

  uint32_t boot_id_;
  UplinkConfig cfg_;
  uint8_t* frame_;
  FrameRing ring_;
  Framer framer_;
  UplinkCounters c_;
  uint32_t next_seq_ = 0;
  uint16_t max_frame_;
  State state_ = State::kOffline;
  GatewayMessage welcome_{};
  bool have_welcome_ = false;
  bool compact_ = false;  // before any WELCOME: DATA, which every gateway takes
  uint16_t last_error_code_ = 0;
  uint32_t last_error_seq_ = protocol::kNoSeq;

  // The open frame.
  uint16_t frame_packets_ = 0;
  size_t frame_bytes_ = 0;  // payload bytes
  uint64_t stamp_us_ = 0;
  uint64_t first_done_us_ = 0;
  uint32_t dropped_reported_ = 0;
  uint32_t uart_reported_ = 0;
  uint64_t last_ack_us_ = 0;

  // The feed in progress.
  MessageSink* out_ = nullptr;
  RingStartListener* ring_listener_ = nullptr;
  Mode mode_ = Mode::kReceived;
  uint64_t feed_now_us_ = 0;
  uint64_t feed_end_ = 0;
  uint8_t stage_[kStageBytes];  // [u16 feed_end - offset][packet], back to back
  size_t stage_len_ = 0;

  // Sample-time anchoring (feed_samples): (stream offset, t_us) records, the .x2t rule.
  uint64_t rec_offset_[kMaxRecords] = {};
  uint64_t rec_t_[kMaxRecords] = {};
  size_t rec_n_ = 0;
  uint64_t anchor_us_ = 0;
  uint64_t anchor_k_ = 0;
  uint64_t k_ = 0;  // ordinary samples framed so far
};

}  // namespace x2node
