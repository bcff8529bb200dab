// The connection policy around an Uplink: when to (re)connect, with back-off and jitter
// (docs/protocol.md, "Close codes"; node_client.py's Backoff with stop_on_refusal=False, as
// the firmware behaves), the WELCOME and ACK timeouts, and the STATUS timer. Pure: the glue
// owns the socket and calls in with the node clock; the same code runs on the ESP32 and in
// x2node-host.
#pragma once

#include <stddef.h>
#include <stdint.h>

#include "x2node/protocol_constants.h"
#include "x2node/uplink.h"

namespace x2node {

struct BackoffConfig {
  uint32_t min_ms = protocol::kReconnectMinMs;  // doubles per consecutive failure...
  uint32_t max_ms = protocol::kReconnectMaxMs;  // ...up to this
  uint32_t jitter_percent = protocol::kReconnectJitterPercent;  // each delay * (1 +- 25 %)
  uint32_t rate_limited_ms = 30000;  // after 4429 or HTTP 429
  uint32_t refused_ms = protocol::kReconnectSlowMs;  // after 4401/4403/4404/4426/4409, HTTP 401/403/404
  uint32_t stable_ms = 1000;  // a welcomed connection closed with 1000 after this: at once
};

// Back-off: delays after failed attempts, with jitter from a seeded xorshift32.
class Backoff {
 public:
  explicit Backoff(uint32_t seed, const BackoffConfig& cfg = BackoffConfig())
      : cfg_(cfg), rng_(seed ? seed : 0x9E3779B9u) {}
  // ms to wait after `failures` consecutive failed attempts (0 = the first).
  uint32_t delay_ms(uint32_t failures);
  const BackoffConfig& config() const { return cfg_; }

 private:
  uint32_t next_random();
  BackoffConfig cfg_;
  uint32_t rng_;
};

// Why the last connection ended, as the glue saw it.
enum class LinkEnd : uint8_t {
  kConnectFailed,  // TCP connect, DNS or WebSocket handshake failed (no HTTP status)
  kHttpStatus,     // the handshake was answered with a non-101 HTTP status
  kClosed,         // the socket closed (a close code, or 1006 for none)
  kDropped,        // we dropped it: no WELCOME in time, or no ACK (dead link)
};

class Link {
 public:
  enum class Action : uint8_t { kNone, kConnect, kDrop };

  Link(Uplink& up, uint32_t seed, const BackoffConfig& cfg = BackoffConfig());

  // What to do now: kConnect (open a socket, then call opened()), kDrop (abort the socket,
  // then call ended(kDropped)). Also sends STATUS when due and closes frames whose flush
  // time has come. status_fill supplies the platform readings for STATUS.
  Action tick(uint64_t now_us, MessageSink& out, Status platform);
  // The earliest time tick() has something to do (sleep until then, or until I/O).
  uint64_t next_deadline_us(uint64_t now_us) const;

  void opened(uint64_t now_us, MessageSink& out);  // socket open: sends HELLO
  void message(const uint8_t* data, size_t len, uint64_t now_us, MessageSink& out);
  // The connection (or attempt) ended; code: close code, or HTTP status for kHttpStatus.
  void ended(LinkEnd how, uint16_t code, uint64_t now_us);

  bool connected() const { return connected_; }
  uint32_t failures() const { return failures_; }
  uint64_t next_attempt_us() const { return next_attempt_us_; }
  uint32_t last_delay_ms() const { return last_delay_ms_; }
  uint32_t attempts() const { return attempts_; }
  uint64_t ack_timeout_us = protocol::kAckTimeoutMs * 1000ull;
  uint64_t welcome_timeout_us = protocol::kWelcomeTimeoutMs * 1000ull;

 private:
  Uplink& up_;
  Backoff backoff_;
  bool connected_ = false;
  bool connecting_ = false;
  bool welcomed_ = false;
  uint32_t failures_ = 0;
  uint32_t attempts_ = 0;
  uint32_t last_delay_ms_ = 0;
  uint64_t next_attempt_us_ = 0;
  uint64_t opened_us_ = 0;
  uint64_t next_status_us_ = 0;
  uint64_t status_interval_us_ = protocol::kDefaultStatusIntervalS * 1000000ull;
  uint8_t msg_[protocol::kStatusHeaderBytes];
};

}  // namespace x2node
