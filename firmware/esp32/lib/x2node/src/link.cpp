#include "x2node/link.h"

namespace x2node {

namespace p = protocol;

uint32_t Backoff::next_random() {
  uint32_t x = rng_;
  x ^= x << 13;
  x ^= x >> 17;
  x ^= x << 5;
  rng_ = x;
  return x;
}

uint32_t Backoff::delay_ms(uint32_t failures) {
  uint64_t base = cfg_.min_ms;
  for (uint32_t i = 0; i < failures && base < cfg_.max_ms; ++i) base *= 2;
  if (base > cfg_.max_ms) base = cfg_.max_ms;
  // Uniform in [-jitter, +jitter] percent, in 1/1000 steps of the range.
  const int64_t span = static_cast<int64_t>(cfg_.jitter_percent) * 20;  // per mille x 2
  const int64_t r = static_cast<int64_t>(next_random() % (span + 1)) - span / 2;  // per mille
  const int64_t d = static_cast<int64_t>(base) + static_cast<int64_t>(base) * r / 1000;
  return d < 0 ? 0 : static_cast<uint32_t>(d);
}

Link::Link(Uplink& up, uint32_t seed, const BackoffConfig& cfg) : up_(up), backoff_(seed, cfg) {}

Link::Action Link::tick(uint64_t now_us, MessageSink& out, Status platform) {
  up_.poll(now_us, out);
  if (!connected_) {
    if (!connecting_ && now_us >= next_attempt_us_) {
      connecting_ = true;
      ++attempts_;
      return Action::kConnect;
    }
    return Action::kNone;
  }
  if (!up_.streaming()) {
    // No WELCOME in time (or the stream ran out of seq numbers): a new connection says HELLO.
    if (!up_.hello_sent() || now_us >= opened_us_ + welcome_timeout_us) return Action::kDrop;
    return Action::kNone;
  }
  if (up_.ack_overdue(now_us, ack_timeout_us)) return Action::kDrop;  // TCP may not notice
  if (now_us >= next_status_us_) {
    next_status_us_ = now_us + status_interval_us_;
    platform.node_clock_us = now_us;
    out.send(msg_, up_.status(msg_, platform));
  }
  return Action::kNone;
}

uint64_t Link::next_deadline_us(uint64_t now_us) const {
  uint64_t t = now_us + 1000000;  // the dead-link check
  uint64_t due;
  if (up_.flush_due(due) && due < t) t = due;
  if (!connected_) {
    if (!connecting_ && next_attempt_us_ < t) t = next_attempt_us_;
  } else if (!up_.streaming()) {
    if (opened_us_ + welcome_timeout_us < t) t = opened_us_ + welcome_timeout_us;
  } else if (next_status_us_ < t) {
    t = next_status_us_;
  }
  return t < now_us ? now_us : t;
}

void Link::opened(uint64_t now_us, MessageSink& out) {
  connecting_ = false;
  connected_ = true;
  welcomed_ = false;
  opened_us_ = now_us;
  uint8_t hello[p::kHelloHeaderBytes];
  out.send(hello, up_.connect(hello));
}

void Link::message(const uint8_t* data, size_t len, uint64_t now_us, MessageSink& out) {
  const bool was = up_.streaming();
  up_.on_message(data, len, now_us, out);
  if (up_.streaming() && !was) {
    welcomed_ = true;
    failures_ = 0;
    status_interval_us_ = up_.welcome().status_interval_s * 1000000ull;
    next_status_us_ = now_us;  // a STATUS right after the resend
  }
}

void Link::ended(LinkEnd how, uint16_t code, uint64_t now_us) {
  const bool welcomed = welcomed_;
  const uint64_t lasted_us = connected_ ? now_us - opened_us_ : 0;
  up_.disconnect();
  connected_ = false;
  connecting_ = false;
  welcomed_ = false;
  if (welcomed) failures_ = 0;
  const BackoffConfig& c = backoff_.config();
  uint32_t delay = 0;
  bool backoff = false;
  if (how == LinkEnd::kHttpStatus) {
    if (code == 401 || code == 403 || code == 404) {
      delay = c.refused_ms;
    } else if (code == 429) {
      delay = c.rate_limited_ms;
    } else {
      backoff = true;
    }
  } else if (how == LinkEnd::kClosed &&
             (code == p::kCloseUnauthorized || code == p::kCloseForbidden ||
              code == p::kCloseUnknownNode || code == p::kCloseVersionMismatch ||
              code == p::kCloseReplaced)) {
    delay = c.refused_ms;  // only a person can fix these: do not hammer the gateway
  } else if (how == LinkEnd::kClosed && code == p::kCloseRateLimited) {
    delay = c.rate_limited_ms;
  } else if (how == LinkEnd::kClosed && code == p::kCloseNormal && welcomed &&
             lasted_us >= c.stable_ms * 1000ull) {
    delay = 0;
  } else {
    backoff = true;
  }
  if (backoff) {
    delay = backoff_.delay_ms(failures_);
    ++failures_;
  }
  last_delay_ms_ = delay;
  next_attempt_us_ = now_us + delay * 1000ull;
}

}  // namespace x2node
