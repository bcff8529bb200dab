#include "x2node/framer.h"

#include <string.h>

namespace x2node {

using protocol::kX2MaxLsn;
using protocol::kX2PacketHeaderBytes;

uint16_t x2_xor_words(const uint8_t* packet, size_t size) {
  uint16_t x = 0;
  for (size_t i = 0; i + 1 < size; i += 2) x ^= static_cast<uint16_t>(packet[i] | (packet[i + 1] << 8));
  return x;
}

void Framer::drop_front(size_t n) {
  memmove(buf_, buf_ + n, len_ - n);
  len_ -= n;
  base_ += n;
}

size_t Framer::wanted() const {
  if (len_ < 2) return 2;
  if (len_ < kX2PacketHeaderBytes) return kX2PacketHeaderBytes;
  return kX2PacketHeaderBytes + 2u * buf_[3];  // header already validated by scan()
}

// Decide as much as the buffer allows; leaves it empty, or holding a candidate that starts
// with AA (55) and needs more bytes.
void Framer::scan(PacketSink& sink) {
  while (len_ > 0) {
    if (buf_[0] != 0xAA || (len_ >= 2 && buf_[1] != 0x55)) {
      ++bytes_skipped;
      drop_front(1);
      continue;
    }
    if (len_ < kX2PacketHeaderBytes) return;
    const uint8_t lsn = buf_[3];
    if (lsn < 1 || lsn > kX2MaxLsn || !(buf_[4] & 1) || !(buf_[6] & 1)) {
      ++dropped_packets;
      ++bytes_skipped;
      drop_front(1);
      continue;
    }
    const size_t size = kX2PacketHeaderBytes + 2u * lsn;
    if (len_ < size) return;
    if (x2_xor_words(buf_, size) != 0) {
      ++dropped_packets;
      ++bytes_skipped;
      drop_front(1);
      continue;
    }
    Packet p{buf_, static_cast<uint16_t>(size), lsn, (buf_[2] & 1) != 0, base_};
    ++packets;
    sink.on_packet(p);
    drop_front(size);
  }
}

void Framer::feed(const uint8_t* data, size_t len, PacketSink& sink) {
  while (len > 0) {
    if (len_ == 0) {
      // Fast path over garbage: nothing pending, jump to the next AA.
      const void* hit = memchr(data, 0xAA, len);
      const size_t skip = hit ? static_cast<size_t>(static_cast<const uint8_t*>(hit) - data) : len;
      bytes_skipped += skip;
      base_ += skip;
      data += skip;
      len -= skip;
      if (len == 0) break;
    }
    size_t take = wanted() - len_;
    if (take > len) take = len;
    memcpy(buf_ + len_, data, take);
    len_ += take;
    data += take;
    len -= take;
    scan(sink);
  }
}

}  // namespace x2node
