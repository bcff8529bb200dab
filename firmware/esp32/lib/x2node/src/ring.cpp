#include "x2node/ring.h"

#include <string.h>

#include "x2node/protocol_constants.h"
#include "x2node/wire.h"

namespace x2node {

namespace p = protocol;

FrameRing::FrameRing(uint8_t* storage, size_t capacity, size_t ring_bytes)
    : buf_(storage), cap_(capacity), ring_bytes_(ring_bytes) {}

static_assert(p::data::kPayloadLen == p::data_compact::kPayloadLen, "one offset for both");
static_assert(p::data::kSeq == p::data_compact::kSeq, "one offset for both");

size_t FrameRing::frame_len(size_t pos) const {
  const uint8_t* f = buf_ + pos + 1;
  return get_u16(f + p::data::kHeaderLen) + get_u16(f + p::data::kPayloadLen);
}

uint32_t FrameRing::seq(size_t pos) const { return get_u32(buf_ + pos + 1 + p::data::kSeq); }

size_t FrameRing::advance(size_t pos) const {
  pos += 1 + frame_len(pos);
  if (wrapped_ && pos == wrap_end_) pos = 0;
  return pos;
}

size_t FrameRing::first() const {
  if (live_ == 0) return kEnd;
  size_t pos = head_;
  while (buf_[pos] & kDead) pos = advance(pos);
  return pos;
}

size_t FrameRing::next(size_t pos) const {
  for (;;) {
    pos = advance(pos);
    if (pos == tail_) return kEnd;  // one past the newest record
    if (!(buf_[pos] & kDead)) return pos;
  }
}

uint32_t FrameRing::oldest_seq() const { return seq(first()); }

size_t FrameRing::sent_frames() const {
  size_t n = 0;
  for (size_t pos = first(); pos != kEnd; pos = next(pos)) n += sent(pos) ? 1 : 0;
  return n;
}

void FrameRing::pop_record() {
  --records_;
  if (records_ == 0) {
    head_ = tail_ = 0;
    wrapped_ = false;
    return;
  }
  head_ = advance(head_);
  if (head_ == 0) wrapped_ = false;  // only the wrapped part is left
}

void FrameRing::pop_head() {
  --live_;
  total_ -= frame_len(head_);
  pop_record();
  pop_dead_head();
}

void FrameRing::pop_dead_head() {
  while (records_ > 0 && (buf_[head_] & kDead)) pop_record();
}

void FrameRing::drop_oldest() {
  ++dropped_;
  pop_head();
}

bool FrameRing::place(size_t n, size_t& at) {
  if (records_ == 0) {
    head_ = tail_ = 0;
    wrapped_ = false;
    at = 0;
    return n <= cap_;
  }
  if (!wrapped_) {  // data is [head_, tail_)
    if (n <= cap_ - tail_) {
      at = tail_;
      return true;
    }
    if (n <= head_) {
      wrapped_ = true;
      wrap_end_ = tail_;
      at = 0;
      return true;
    }
    return false;
  }
  if (n <= head_ - tail_) {  // wrapped: data is [head_, wrap_end_) and [0, tail_)
    at = tail_;
    return true;
  }
  return false;
}

bool FrameRing::push(const uint8_t* frame, size_t len) {
  if (len > ring_bytes_ || len + 1 > cap_) {
    // As the reference: appended, then dropped with everything older.
    while (live_ > 0) drop_oldest();
    ++dropped_;
    return false;
  }
  while (live_ > 0 && total_ + len > ring_bytes_) drop_oldest();
  size_t at = 0;
  // Undersized storage (or dead records) can need more room than the logical limit gives.
  while (!place(1 + len, at)) drop_oldest();
  buf_[at] = 0;
  memcpy(buf_ + at + 1, frame, len);
  tail_ = at + 1 + len;
  newest_ = at;
  ++records_;
  ++live_;
  total_ += len;
  return true;
}

void FrameRing::free_below(uint32_t seq_limit) {
  while (live_ > 0 && seq(first()) < seq_limit) {
    // first() is head_ (dead records never sit at the head).
    pop_head();
  }
}

void FrameRing::drop_longer_than(size_t max_len) {
  for (size_t pos = first(); pos != kEnd; pos = next(pos)) {
    const size_t len = frame_len(pos);
    if (len > max_len) {
      buf_[pos] |= kDead;
      --live_;
      total_ -= len;
      ++dropped_;
    }
  }
  pop_dead_head();
}

void FrameRing::drop_type(uint8_t type) {
  for (size_t pos = first(); pos != kEnd; pos = next(pos)) {
    if (frame(pos)[p::data::kType] == type) {
      buf_[pos] |= kDead;
      --live_;
      total_ -= frame_len(pos);
      ++dropped_;
    }
  }
  pop_dead_head();
}

void FrameRing::clear_counted() {
  while (live_ > 0) drop_oldest();
}

}  // namespace x2node
