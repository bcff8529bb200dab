// The ring of unacknowledged DATA frames: a byte ring of whole encoded frames in caller-owned
// storage (no heap). Its logical size (the sum of the frames' encoded sizes) is held at most
// ring_bytes by dropping the OLDEST frame, acknowledged or not, and counting it: during a
// Wi-Fi outage the freshest data survives (docs/protocol.md, "Sequence, acks and resend").
// Each frame is stored as one state byte followed by the frame (DATA or DATA_COMPACT: its
// length is header_len + payload_len, at the same offsets in both); frames never wrap
// around the end of the storage, so each can be sent from one contiguous span.
#pragma once

#include <stddef.h>
#include <stdint.h>

namespace x2node {

class FrameRing {
 public:
  // Storage that always holds ring_bytes of frames of at most max_frame bytes each (state
  // bytes and the unusable tail before a wrap included).
  // (The smallest frame, a DATA_COMPACT of one 12-byte packet, is 32 bytes: at most
  // ring_bytes / 32 state bytes.)
  static constexpr size_t storage_bytes(size_t ring_bytes, size_t max_frame) {
    return ring_bytes + ring_bytes / 32 + 1 + max_frame + 1;
  }

  FrameRing(uint8_t* storage, size_t capacity, size_t ring_bytes);

  // Stores a copy of frame (an encoded DATA frame); drops the oldest frames to make room.
  // Returns false when the frame itself cannot be kept (larger than ring_bytes: dropped).
  bool push(const uint8_t* frame, size_t len);
  // Frees every frame with seq < seq (an ACK or WELCOME). Not counted as dropped.
  void free_below(uint32_t seq);
  // Drops (and counts) every frame longer than max_len (a WELCOME lowered the limit).
  void drop_longer_than(size_t max_len);
  // Drops (and counts) every frame of message type `type` (DATA_COMPACT for a 1.0 gateway).
  void drop_type(uint8_t type);
  void clear_counted();

  size_t frames() const { return live_; }
  size_t bytes() const { return total_; }  // logical size
  uint32_t dropped_frames() const { return dropped_; }
  bool empty() const { return live_ == 0; }
  uint32_t oldest_seq() const;  // undefined when empty

  // Iteration over live frames, oldest first: pos = first(); pos != kEnd; pos = next(pos).
  static constexpr size_t kEnd = static_cast<size_t>(-1);
  size_t first() const;
  size_t next(size_t pos) const;
  uint8_t* frame(size_t pos) { return buf_ + pos + 1; }
  const uint8_t* frame(size_t pos) const { return buf_ + pos + 1; }
  size_t frame_len(size_t pos) const;
  uint32_t seq(size_t pos) const;
  bool sent(size_t pos) const { return (buf_[pos] & kSent) != 0; }
  void mark_sent(size_t pos) { buf_[pos] |= kSent; }
  size_t sent_frames() const;
  // The frame push() just stored.
  size_t newest() const { return newest_; }

 private:
  static constexpr uint8_t kSent = 1;
  static constexpr uint8_t kDead = 2;
  size_t advance(size_t pos) const;  // next record, live or dead
  void pop_head();       // the oldest live record, and dead ones right behind it
  void pop_dead_head();  // dead records at the head
  void pop_record();
  void drop_oldest();
  bool place(size_t n, size_t& at);

  uint8_t* buf_;
  size_t cap_;
  size_t ring_bytes_;
  size_t head_ = 0;
  size_t tail_ = 0;
  size_t wrap_end_ = 0;  // when wrapped_: end of the older data, before the wrap to 0
  bool wrapped_ = false;
  size_t newest_ = 0;
  size_t records_ = 0;  // stored, live or dead
  size_t live_ = 0;
  size_t total_ = 0;
  uint32_t dropped_ = 0;
};

}  // namespace x2node
