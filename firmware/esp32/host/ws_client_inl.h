#pragma once
// WsClient::read_available: parse whole frames out of buf_.
#include <string.h>

template <class F>
bool WsClient::read_available(F&& on_message, uint16_t& close_code) {
  if (!pump(close_code)) return false;
  for (;;) {
    if (len_ < 2) break;
    const uint8_t op = buf_[0] & 0x0F;
    const bool masked = (buf_[1] & 0x80) != 0;
    uint64_t n = buf_[1] & 0x7F;
    size_t at = 2;
    if (n == 126) {
      if (len_ < 4) break;
      n = (static_cast<uint64_t>(buf_[2]) << 8) | buf_[3];
      at = 4;
    } else if (n == 127) {
      if (len_ < 10) break;
      n = 0;
      for (int i = 0; i < 8; ++i) n = (n << 8) | buf_[2 + i];
      at = 10;
    }
    if (masked) at += 4;  // servers must not mask; tolerate it
    if (n > sizeof buf_ - 16) {  // over any protocol message: refuse
      send_close(1009);
      abort();
      close_code = 1009;
      return false;
    }
    if (len_ < at + n) break;
    uint8_t* payload = buf_ + at;
    if (masked) {
      for (uint64_t i = 0; i < n; ++i) payload[i] ^= buf_[at - 4 + (i & 3)];
    }
    const size_t size = static_cast<size_t>(n);
    if (op == 0x2) {
      on_message(payload, size);
    } else if (op == 0x8) {
      close_code = size >= 2 ? static_cast<uint16_t>((payload[0] << 8) | payload[1]) : 1005;
      send_close(close_code == 1005 ? 1000 : close_code);
      abort();
      return false;
    } else if (op == 0x9) {
      send_frame(0xA, payload, size);
    }
    // Text (0x1) is not part of the protocol; pong (0xA) needs nothing. Fragmented
    // messages are never sent by the gateway (one message, one frame).
    memmove(buf_, buf_ + at + size, len_ - at - size);
    len_ -= at + size;
  }
  if (eof_) {  // the peer went away mid-frame or without a close frame
    close_code = 1006;
    abort();
    return false;
  }
  return true;
}
