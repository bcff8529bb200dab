// The X2 motor-speed controller: a PID on the measured revolution period, driving the M_CTR
// PWM duty. The period is measured between ring-start packets (CT bit 0) by their node-clock
// stamps, which is more robust than the X2's own coarse frequency bits. Polarity is
// configurable because the datasheet revisions disagree on whether more duty means faster
// (research note x2-protocol.md, section 1.11); determine it at bring-up.
// Fixed point only (no FPU on the ESP32-C3): gains in 1/1000, duty in per mille.
#pragma once

#include <stdint.h>

namespace x2node {

struct MotorConfig {
  uint32_t target_centihz = 600;   // 6.00 Hz
  int32_t kp_milli = 400;          // per mille of duty per centi-Hz of error, / 1000
  int32_t ki_milli = 150;          // per revolution
  int32_t kd_milli = 0;
  uint16_t duty_min_permille = 0;
  uint16_t duty_max_permille = 1000;
  uint16_t duty_start_permille = 500;
  bool more_duty_is_faster = true;  // polarity
  uint32_t min_period_us = 50000;   // > 20 Hz: a spurious ring start, ignored
  uint32_t max_period_us = 1000000; // < 1 Hz: stalled or a lost ring start, restart the measure
};

class MotorPid {
 public:
  explicit MotorPid(const MotorConfig& cfg = MotorConfig());
  // A ring-start packet stamped at t_us; returns true when the duty changed.
  bool on_ring_start(uint64_t t_us);
  uint16_t duty_permille() const { return duty_; }
  uint16_t scan_freq_centihz() const { return freq_centihz_; }  // 0 unknown
  const MotorConfig& config() const { return cfg_; }

 private:
  MotorConfig cfg_;
  uint64_t last_us_ = 0;
  bool have_last_ = false;
  int64_t integral_ = 0;  // centi-Hz x revolutions
  int32_t last_error_ = 0;
  bool have_error_ = false;
  uint16_t duty_;
  uint16_t freq_centihz_ = 0;
};

}  // namespace x2node
