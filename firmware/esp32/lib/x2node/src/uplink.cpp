#include "x2node/uplink.h"

#include <string.h>

#include "x2node/wire.h"

namespace x2node {

namespace p = protocol;

Uplink::Uplink(uint32_t boot_id, const UplinkConfig& config, const UplinkBuffers& buffers)
    : boot_id_(boot_id ? boot_id : 1),
      cfg_(config),
      frame_(buffers.frame),
      ring_(buffers.ring, buffers.ring_capacity, config.ring_bytes),
      max_frame_(config.max_frame_bytes) {}

// ------------------------------------------------------------------------- X2 bytes in

void Uplink::feed_received(const uint8_t* data, size_t len, uint64_t rx_end_us,
                           MessageSink& out) {
  out_ = &out;
  mode_ = Mode::kReceived;
  feed_now_us_ = rx_end_us;
  feed_piece(data, len);
  after_feed(rx_end_us);
}

void Uplink::feed_piece(const uint8_t* data, size_t len) {
  while (len > 0) {
    const size_t n = len < kMaxFeedBytes ? len : kMaxFeedBytes;
    feed_end_ = framer_.stream_offset() + n;
    stage_len_ = 0;
    framer_.feed(data, n, *this);
    for (size_t at = 0; at < stage_len_;) {
      const uint16_t back = get_u16(stage_ + at);
      const uint8_t* pk = stage_ + at + 2;
      const size_t size = protocol::kX2PacketHeaderBytes + 2u * pk[3];
      add(pk, size, feed_end_ - back);
      at += 2 + size;
    }
    data += n;
    len -= n;
  }
}

void Uplink::feed_samples(const uint8_t* data, size_t len, bool has_t, uint64_t t_us,
                          uint64_t now_us, MessageSink& out) {
  if (has_t) {
    if (rec_n_ == kMaxRecords) {  // records without packets of their own: keep the newest
      memmove(rec_offset_, rec_offset_ + 1, (kMaxRecords - 1) * sizeof rec_offset_[0]);
      memmove(rec_t_, rec_t_ + 1, (kMaxRecords - 1) * sizeof rec_t_[0]);
      --rec_n_;
    }
    rec_offset_[rec_n_] = framer_.stream_offset();
    rec_t_[rec_n_] = t_us;
    ++rec_n_;
  }
  out_ = &out;
  mode_ = Mode::kSamples;
  feed_now_us_ = now_us;
  feed_piece(data, len);
  after_feed(now_us);
}

// n samples at rate Hz in us, rounded half to even (Python's round()).
static uint64_t samples_us(uint64_t n, uint32_t rate) {
  const uint64_t num = n * 1000000u;
  uint64_t q = num / rate;
  const uint64_t r2 = 2 * (num % rate);
  if (r2 > rate || (r2 == rate && (q & 1))) ++q;
  return q;
}

void Uplink::on_packet(const Packet& pk) {
  // Staged until the framer has seen the whole piece (feed_piece).
  put_u16(stage_ + stage_len_, static_cast<uint16_t>(feed_end_ - pk.offset));
  memcpy(stage_ + stage_len_ + 2, pk.data, pk.size);
  stage_len_ += 2u + pk.size;
}

void Uplink::add(const uint8_t* data, size_t size, uint64_t offset) {
  const uint8_t lsn = data[3];
  const bool ring_start = (data[2] & 1) != 0;
  uint64_t stamp;
  if (mode_ == Mode::kReceived) {
    const uint64_t back = (feed_end_ - offset) * p::kX2ByteUs +
                          (ring_start ? 0 : lsn * 1000000u / cfg_.sample_rate_hz);
    stamp = feed_now_us_ > back ? feed_now_us_ - back : 0;
  } else {
    if (rec_n_ > 0 && rec_offset_[0] <= offset) {
      // The latest record at or before this packet anchors it.
      size_t i = 0;
      while (i + 1 < rec_n_ && rec_offset_[i + 1] <= offset) ++i;
      anchor_us_ = rec_t_[i];
      anchor_k_ = k_;
      memmove(rec_offset_, rec_offset_ + i + 1, (rec_n_ - i - 1) * sizeof rec_offset_[0]);
      memmove(rec_t_, rec_t_ + i + 1, (rec_n_ - i - 1) * sizeof rec_t_[0]);
      rec_n_ -= i + 1;
    }
    stamp = anchor_us_ + samples_us(k_ - anchor_k_, cfg_.sample_rate_hz);
    if (!ring_start) k_ += lsn;
  }
  if (ring_start && ring_listener_ != nullptr) ring_listener_->on_ring_start(stamp);
  const size_t limit = max_frame_ - p::kDataHeaderBytes;
  if (frame_packets_ > 0 && frame_bytes_ + size > limit) close();
  if (frame_packets_ == 0) {
    stamp_us_ = stamp;
    first_done_us_ = feed_now_us_;
  }
  memcpy(frame_ + p::kDataHeaderBytes + frame_bytes_, data, size);
  frame_bytes_ += size;
  ++frame_packets_;
  ++c_.packets;
}

void Uplink::after_feed(uint64_t now_us) {
  if (frame_packets_ > 0 && now_us >= first_done_us_ + cfg_.flush_after_us) close();
  out_ = nullptr;
}

void Uplink::note_uart_errors(uint32_t errors, uint32_t overruns) {
  c_.uart_errors += errors;
  c_.uart_overruns += overruns;
}

// ------------------------------------------------------------------------- frames

void Uplink::poll(uint64_t now_us, MessageSink& out) {
  if (frame_packets_ > 0 && now_us >= first_done_us_ + cfg_.flush_after_us) {
    out_ = &out;
    close();
    out_ = nullptr;
  }
}

bool Uplink::flush_due(uint64_t& at_us) const {
  if (frame_packets_ == 0) return false;
  at_us = first_done_us_ + cfg_.flush_after_us;
  return true;
}

void Uplink::flush(MessageSink& out) {
  if (frame_packets_ == 0) return;
  out_ = &out;
  close();
  out_ = nullptr;
}

void Uplink::new_stream() {
  // Sequence numbers never wrap (docs/protocol.md): a new boot_id starts a new stream. The
  // old stream's frames cannot be resent under the new id: they are dropped, counted.
  ring_.clear_counted();
  boot_id_ = boot_id_ * 1664525u + 1013904223u;
  if (boot_id_ == 0) boot_id_ = 1;
  next_seq_ = 0;
  ++c_.streams;
  state_ = State::kOffline;  // the glue sees !streaming and reconnects with a HELLO
}

void Uplink::close() {
  const uint32_t dropped = framer_.dropped_packets - dropped_reported_;
  const uint32_t uart = c_.uart_errors - uart_reported_;
  dropped_reported_ += dropped;
  uart_reported_ += uart;
  if (next_seq_ > p::kSeqMax) new_stream();
  DataHeader h{};
  h.seq = next_seq_;
  h.payload_len = static_cast<uint16_t>(frame_bytes_);
  h.packet_count = frame_packets_;
  h.node_clock_us = stamp_us_;
  h.dropped_packets = sat_u16(dropped);
  h.uart_errors = sat_u16(uart);
  h.flags = 0;
  // The payload sits after room for the 28-byte DATA header; a DATA_COMPACT header (20 or
  // 24 bytes) is written right before the payload instead, and the frame starts there.
  size_t start = 0;
  if (compact_ && stamp_us_ <= p::kU48Max) {
    start = p::kDataHeaderBytes - compact_header_bytes(h);
    encode_compact_data_header(frame_ + start, h);
  } else {
    encode_data_header(frame_, h);
  }
  ++next_seq_;
  const size_t len = p::kDataHeaderBytes - start + frame_bytes_;
  frame_packets_ = 0;
  frame_bytes_ = 0;
  ++c_.frames;
  if (!ring_.push(frame_ + start, len)) return;
  if (state_ == State::kStreaming && out_ != nullptr) {
    send_at(ring_.newest());
  }
}

void Uplink::send_at(size_t pos) {
  if (ring_.sent(pos)) {
    ring_.frame(pos)[p::data::kFlags] |= p::kDataFlagResent;
    ++c_.frames_resent;
  }
  ring_.mark_sent(pos);
  ++c_.frames_sent;
  out_->send(ring_.frame(pos), ring_.frame_len(pos));
}

// ------------------------------------------------------------------------- connection

size_t Uplink::connect(uint8_t* hello) {
  ++c_.connections;
  state_ = State::kHelloSent;
  return encode_hello(hello, boot_id_, oldest_seq(), next_seq_);
}

void Uplink::on_message(const uint8_t* data, size_t len, uint64_t now_us, MessageSink& out) {
  GatewayMessage m;
  if (decode_gateway_message(data, len, m) != 0) {
    ++c_.bad_gateway_messages;
    return;
  }
  if (m.type == GatewayType::kError) {
    ++c_.errors_received;
    last_error_code_ = m.code;
    last_error_seq_ = m.seq;
    return;
  }
  if (m.boot_id != boot_id_) {  // about another stream of ours
    ++c_.bad_gateway_messages;
    return;
  }
  if (m.type == GatewayType::kWelcome) {
    if (state_ != State::kHelloSent) {
      ++c_.bad_gateway_messages;
      return;
    }
    welcome_ = m;
    have_welcome_ = true;
    max_frame_ = cfg_.max_frame_bytes < m.max_frame_bytes ? cfg_.max_frame_bytes
                                                           : m.max_frame_bytes;
    ring_.free_below(m.seq);
    // Frames built for a larger limit than this gateway takes are dropped (counted), and
    // DATA_COMPACT frames when it speaks only 1.0 (it could not read them).
    ring_.drop_longer_than(m.max_frame_bytes);
    compact_ = m.minor >= 1;
    if (!compact_) ring_.drop_type(p::kTypeDataCompact);
    state_ = State::kStreaming;
    last_ack_us_ = now_us;
    out_ = &out;
    for (size_t pos = ring_.first(); pos != FrameRing::kEnd; pos = ring_.next(pos)) send_at(pos);
    out_ = nullptr;
    return;
  }
  ++c_.acks;
  last_ack_us_ = now_us;
  ring_.free_below(m.seq);
}

bool Uplink::ack_overdue(uint64_t now_us, uint64_t timeout_us) const {
  // Frames go out in seq order, so the sent ones are the oldest: looking at one is enough.
  return state_ == State::kStreaming && !ring_.empty() && ring_.sent(ring_.first()) &&
         now_us >= last_ack_us_ + timeout_us;
}

// ------------------------------------------------------------------------- status

size_t Uplink::status(uint8_t* out, Status s) const {
  s.uart_overruns = c_.uart_overruns;
  s.uart_errors = c_.uart_errors;
  s.dropped_packets = framer_.dropped_packets;
  s.ring_dropped_frames = ring_.dropped_frames();
  s.reconnects = c_.connections > 0 ? c_.connections - 1 : 0;
  s.ring_frames = sat_u16(static_cast<uint32_t>(ring_.frames()));
  return encode_status(out, s);
}

}  // namespace x2node
