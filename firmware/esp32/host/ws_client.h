// A minimal WebSocket client (RFC 6455), just what a node needs: the upgrade with an
// Authorization header, masked binary messages out, unmasked messages in (binary, close,
// ping answered with pong), TCP_NODELAY. Blocking sends; reads are driven by poll().
#pragma once

#include <stddef.h>
#include <stdint.h>

struct WsUrl {
  char host[256];
  char port[8];
  char prefix[256];  // a path prefix (behind a reverse proxy), without the trailing slash
};

// Parses ws://HOST[:PORT][/PREFIX]; false when malformed (wss:// is not supported here).
bool ws_parse_url(const char* url, WsUrl& out);

class WsClient {
 public:
  enum class Open { kOk, kConnectFailed, kHttpStatus };
  // Connects and upgrades; on kHttpStatus, http_status holds the answer's status code.
  Open open(const WsUrl& url, const char* path, const char* token, int timeout_ms,
            int& http_status);
  bool send_binary(const uint8_t* data, size_t len);
  void send_close(uint16_t code);
  void abort();  // drop the socket without a close handshake
  int fd() const { return fd_; }
  bool is_open() const { return fd_ >= 0; }

  // Reads what is available. Calls on_message for each whole binary message; returns false
  // when the connection ended (close_code: the peer's close code, or 1006 for none).
  template <class F>
  bool read_available(F&& on_message, uint16_t& close_code);

 private:
  bool pump(uint16_t& close_code);  // reads into buf_; false on EOF/error
  bool write_all(const uint8_t* d, size_t n);
  bool send_frame(uint8_t opcode, const uint8_t* data, size_t len);
  int fd_ = -1;
  uint8_t buf_[16384 + 16];
  size_t len_ = 0;
  bool eof_ = false;
  uint32_t mask_state_ = 0x9E3779B9u;
};

#include "ws_client_inl.h"
