// Reconnect policy (back-off, jitter, close codes) and the motor PID on a simulated motor.
#include <doctest/doctest.h>
#include <math.h>

#include "test_util.h"
#include "x2node/link.h"
#include "x2node/motor.h"

using namespace x2node;

TEST_CASE("back-off doubles from 0.5 s to 30 s with +-25 % jitter") {
  Backoff b(123);
  const uint32_t base[] = {500, 1000, 2000, 4000, 8000, 16000, 30000, 30000, 30000};
  for (int round = 0; round < 200; ++round) {
    for (uint32_t f = 0; f < 9; ++f) {
      const uint32_t d = b.delay_ms(f);
      CHECK(d >= base[f] * 3 / 4);
      CHECK(d <= base[f] * 5 / 4);
    }
  }
  CHECK(b.delay_ms(1000000) <= 37500);
  // Jitter: nodes cut off together do not return together.
  Backoff x(1), y(2);
  int same = 0;
  for (int i = 0; i < 50; ++i) same += x.delay_ms(3) == y.delay_ms(3);
  CHECK(same < 5);
}

TEST_CASE("close codes: refusals wait 5 min, rate limiting 30 s, a stable normal close none") {
  static UplinkStorage<> store;
  Uplink up(1, UplinkConfig(), store.buffers());
  Link link(up, 5);
  Wire wire;
  Status st{};
  uint64_t now = 0;
  auto attempt = [&](LinkEnd how, uint16_t code, bool welcome, uint64_t lasted) {
    while (link.tick(now, wire, st) != Link::Action::kConnect) now = link.next_deadline_us(now);
    link.opened(now, wire);
    if (welcome) {
      uint8_t w[24] = {0x4C, 0x49, 1, 0, 0x81, 0, 24, 0, 1, 0, 0, 0, 0, 0, 0, 0, 0, 8, 16, 0, 250, 0, 10, 0};
      link.message(w, sizeof w, now, wire);
      REQUIRE(up.streaming());
    }
    now += lasted;
    link.ended(how, code, now);
    return link.last_delay_ms();
  };
  CHECK(attempt(LinkEnd::kClosed, 4401, false, 0) == 300000);
  CHECK(attempt(LinkEnd::kClosed, 4403, false, 0) == 300000);
  CHECK(attempt(LinkEnd::kHttpStatus, 403, false, 0) == 300000);
  CHECK(attempt(LinkEnd::kClosed, 4429, false, 0) == 30000);
  CHECK(attempt(LinkEnd::kHttpStatus, 429, false, 0) == 30000);
  CHECK(attempt(LinkEnd::kClosed, 1000, true, 2000000) == 0);
  const uint32_t d1 = attempt(LinkEnd::kConnectFailed, 0, false, 0);
  const uint32_t d2 = attempt(LinkEnd::kConnectFailed, 0, false, 0);
  const uint32_t d3 = attempt(LinkEnd::kClosed, 1011, false, 0);
  CHECK(d1 <= 625);
  CHECK(d2 >= 750);
  CHECK(d3 >= 1500);
  CHECK(attempt(LinkEnd::kClosed, 1001, true, 100) <= 625);  // a WELCOME resets
}

TEST_CASE("no WELCOME within 5 s or no ACK for 5 s drops the link") {
  static UplinkStorage<> store;
  Uplink up(1, UplinkConfig(), store.buffers());
  Link link(up, 5);
  Wire wire;
  Status st{};
  REQUIRE(link.tick(0, wire, st) == Link::Action::kConnect);
  link.opened(0, wire);
  CHECK(link.tick(4999999, wire, st) == Link::Action::kNone);
  CHECK(link.tick(5000000, wire, st) == Link::Action::kDrop);
  link.ended(LinkEnd::kDropped, 0, 5000000);
  uint64_t now = link.next_attempt_us();
  REQUIRE(link.tick(now, wire, st) == Link::Action::kConnect);
  link.opened(now, wire);
  uint8_t w[24] = {0x4C, 0x49, 1, 0, 0x81, 0, 24, 0, 1, 0, 0, 0, 0, 0, 0, 0, 0, 8, 16, 0, 250, 0, 10, 0};
  link.message(w, sizeof w, now, wire);
  wire.sent.clear();
  CHECK(link.tick(now, wire, st) == Link::Action::kNone);
  REQUIRE(wire.sent.size() == 1);  // a STATUS right after WELCOME
  CHECK(wire.sent[0][4] == 0x02);
  auto pk = make_packet(0, 8, 1);
  up.feed_received(pk.data(), pk.size(), now, wire);
  up.flush(wire);
  CHECK(link.tick(now + 4999999, wire, st) == Link::Action::kNone);
  CHECK(link.tick(now + 5000000, wire, st) == Link::Action::kDrop);
}

// A DC motor: speed relaxes toward gain * effective duty with a 0.3 s time constant.
static double simulate(bool motor_faster_with_duty, bool config_faster, double gain_hz) {
  MotorConfig cfg;
  cfg.more_duty_is_faster = config_faster;
  MotorPid pid(cfg);
  double speed = 0.0, angle = 0.0, t = 0.0;
  const double dt = 0.0005;
  Rng rng(3);
  for (int i = 0; i < 40000; ++i) {  // 20 s
    const double d = pid.duty_permille() / 1000.0;
    const double drive = motor_faster_with_duty ? d : 1.0 - d;
    speed += (gain_hz * drive - speed) * dt / 0.3;
    angle += speed * dt;
    t += dt;
    if (angle >= 1.0) {
      angle -= 1.0;
      const double jitter_us = static_cast<double>(rng.below(400)) - 200.0;  // stamp noise
      pid.on_ring_start(static_cast<uint64_t>(t * 1e6 + jitter_us));
    }
  }
  return pid.scan_freq_centihz() / 100.0;
}

TEST_CASE("the PID holds 6 Hz on a simulated motor, with either polarity") {
  CHECK(fabs(simulate(true, true, 10.0) - 6.0) < 0.1);
  CHECK(fabs(simulate(true, true, 16.0) - 6.0) < 0.1);
  CHECK(fabs(simulate(false, false, 10.0) - 6.0) < 0.1);
  // The wrong polarity runs away from the target: why it is configurable.
  CHECK(fabs(simulate(false, true, 10.0) - 6.0) > 1.0);
}
