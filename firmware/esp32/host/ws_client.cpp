#include "ws_client.h"

#include <errno.h>
#include <fcntl.h>
#include <netdb.h>
#include <netinet/in.h>
#include <netinet/tcp.h>
#include <poll.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <time.h>
#include <unistd.h>

bool ws_parse_url(const char* url, WsUrl& out) {
  memset(&out, 0, sizeof out);
  if (strncmp(url, "ws://", 5) != 0) return false;
  const char* h = url + 5;
  const char* slash = strchr(h, '/');
  const size_t hp = slash ? static_cast<size_t>(slash - h) : strlen(h);
  char hostport[sizeof out.host];
  if (hp == 0 || hp >= sizeof hostport) return false;
  memcpy(hostport, h, hp);
  hostport[hp] = 0;
  char* colon = strrchr(hostport, ':');
  if (colon) {
    *colon = 0;
    if (strlen(colon + 1) == 0 || strlen(colon + 1) >= sizeof out.port) return false;
    snprintf(out.port, sizeof out.port, "%s", colon + 1);
  } else {
    snprintf(out.port, sizeof out.port, "80");
  }
  snprintf(out.host, sizeof out.host, "%s", hostport);
  if (slash) {
    snprintf(out.prefix, sizeof out.prefix, "%s", slash);
    size_t n = strlen(out.prefix);
    while (n > 0 && out.prefix[n - 1] == '/') out.prefix[--n] = 0;
  }
  return out.host[0] != 0;
}

static void base64(const uint8_t* in, size_t n, char* out) {
  static const char* t = "ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
  size_t o = 0;
  for (size_t i = 0; i < n; i += 3) {
    uint32_t v = in[i] << 16;
    if (i + 1 < n) v |= in[i + 1] << 8;
    if (i + 2 < n) v |= in[i + 2];
    out[o++] = t[(v >> 18) & 63];
    out[o++] = t[(v >> 12) & 63];
    out[o++] = i + 1 < n ? t[(v >> 6) & 63] : '=';
    out[o++] = i + 2 < n ? t[v & 63] : '=';
  }
  out[o] = 0;
}

WsClient::Open WsClient::open(const WsUrl& url, const char* path, const char* token,
                              int timeout_ms, int& http_status) {
  http_status = 0;
  addrinfo hints{};
  hints.ai_family = AF_UNSPEC;
  hints.ai_socktype = SOCK_STREAM;
  addrinfo* res = nullptr;
  if (getaddrinfo(url.host, url.port, &hints, &res) != 0) return Open::kConnectFailed;
  int fd = -1;
  for (addrinfo* a = res; a && fd < 0; a = a->ai_next) {
    fd = socket(a->ai_family, a->ai_socktype | SOCK_CLOEXEC, a->ai_protocol);
    if (fd < 0) continue;
    if (connect(fd, a->ai_addr, a->ai_addrlen) != 0) {
      close(fd);
      fd = -1;
    }
  }
  freeaddrinfo(res);
  if (fd < 0) return Open::kConnectFailed;
  // Small frames leave at once instead of waiting for Nagle's timer (x2-protocol.md, 4.2.6).
  int one = 1;
  setsockopt(fd, IPPROTO_TCP, TCP_NODELAY, &one, sizeof one);
  fd_ = fd;
  len_ = 0;
  uint8_t key[16];
  for (auto& k : key) {
    mask_state_ = mask_state_ * 1664525u + 1013904223u + static_cast<uint32_t>(clock());
    k = static_cast<uint8_t>(mask_state_ >> 24);
  }
  char key64[32];
  base64(key, sizeof key, key64);
  char req[1024];
  const int n = snprintf(req, sizeof req,
                         "GET %s%s HTTP/1.1\r\nHost: %s:%s\r\nUpgrade: websocket\r\n"
                         "Connection: Upgrade\r\nSec-WebSocket-Key: %s\r\n"
                         "Sec-WebSocket-Version: 13\r\nAuthorization: Bearer %s\r\n"
                         "User-Agent: x2node-host/0.1\r\n\r\n",
                         url.prefix, path, url.host, url.port, key64, token);
  if (n <= 0 || static_cast<size_t>(n) >= sizeof req ||
      !write_all(reinterpret_cast<const uint8_t*>(req), static_cast<size_t>(n))) {
    abort();
    return Open::kConnectFailed;
  }
  // Read the answer's head; bytes after it (a first message) stay in buf_.
  for (;;) {
    pollfd p{fd_, POLLIN, 0};
    if (poll(&p, 1, timeout_ms) <= 0) break;
    const ssize_t r = recv(fd_, buf_ + len_, sizeof buf_ - len_ - 1, 0);
    if (r <= 0) break;
    len_ += static_cast<size_t>(r);
    buf_[len_] = 0;
    const char* end = strstr(reinterpret_cast<char*>(buf_), "\r\n\r\n");
    if (!end) {
      if (len_ >= sizeof buf_ - 1) break;
      continue;
    }
    int status = 0;
    if (sscanf(reinterpret_cast<char*>(buf_), "HTTP/1.%*d %d", &status) != 1) break;
    const size_t head = static_cast<size_t>(end + 4 - reinterpret_cast<char*>(buf_));
    memmove(buf_, buf_ + head, len_ - head);
    len_ -= head;
    if (status != 101) {
      http_status = status;
      abort();
      return Open::kHttpStatus;
    }
    return Open::kOk;
  }
  abort();
  return Open::kConnectFailed;
}

bool WsClient::write_all(const uint8_t* d, size_t n) {
  while (n > 0) {
    const ssize_t w = send(fd_, d, n, MSG_NOSIGNAL);
    if (w < 0 && errno == EINTR) continue;
    if (w <= 0) return false;
    d += w;
    n -= static_cast<size_t>(w);
  }
  return true;
}

bool WsClient::send_frame(uint8_t opcode, const uint8_t* data, size_t len) {
  if (fd_ < 0) return false;
  uint8_t frame[16384 + 16];
  if (len > 16384) return false;
  size_t at = 0;
  frame[at++] = static_cast<uint8_t>(0x80 | opcode);  // FIN, one frame per message
  if (len < 126) {
    frame[at++] = static_cast<uint8_t>(0x80 | len);
  } else {
    frame[at++] = 0x80 | 126;
    frame[at++] = static_cast<uint8_t>(len >> 8);
    frame[at++] = static_cast<uint8_t>(len);
  }
  // Clients mask every frame (RFC 6455, 5.3).
  mask_state_ ^= mask_state_ << 13;
  mask_state_ ^= mask_state_ >> 17;
  mask_state_ ^= mask_state_ << 5;
  uint8_t mask[4];
  memcpy(mask, &mask_state_, 4);
  memcpy(frame + at, mask, 4);
  at += 4;
  for (size_t i = 0; i < len; ++i) frame[at + i] = data[i] ^ mask[i & 3];
  return write_all(frame, at + len);
}

bool WsClient::send_binary(const uint8_t* data, size_t len) { return send_frame(0x2, data, len); }

void WsClient::send_close(uint16_t code) {
  const uint8_t body[2] = {static_cast<uint8_t>(code >> 8), static_cast<uint8_t>(code)};
  send_frame(0x8, body, 2);
}

void WsClient::abort() {
  if (fd_ >= 0) close(fd_);
  fd_ = -1;
  len_ = 0;
  eof_ = false;
}

bool WsClient::pump(uint16_t& close_code) {
  if (fd_ < 0) {
    close_code = 1006;
    return false;
  }
  for (;;) {
    const ssize_t r = recv(fd_, buf_ + len_, sizeof buf_ - len_, MSG_DONTWAIT);
    if (r > 0) {
      len_ += static_cast<size_t>(r);
      if (len_ == sizeof buf_) return true;
      continue;
    }
    if (r < 0 && (errno == EAGAIN || errno == EWOULDBLOCK)) return true;
    if (r < 0 && errno == EINTR) continue;
    // EOF or error: parse what arrived first; the caller sees the end next time.
    if (len_ > 0) {
      eof_ = true;
      return true;
    }
    close_code = 1006;
    abort();
    return false;
  }
}
