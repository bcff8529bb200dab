#include "x2node/motor.h"

namespace x2node {

MotorPid::MotorPid(const MotorConfig& cfg) : cfg_(cfg), duty_(cfg.duty_start_permille) {}

bool MotorPid::on_ring_start(uint64_t t_us) {
  if (!have_last_ || t_us <= last_us_) {
    have_last_ = true;
    last_us_ = t_us;
    return false;
  }
  const uint64_t period = t_us - last_us_;
  if (period < cfg_.min_period_us) return false;  // keep last_us_: a spurious ring start
  last_us_ = t_us;
  if (period > cfg_.max_period_us) {
    freq_centihz_ = 0;
    have_error_ = false;
    return false;
  }
  freq_centihz_ = static_cast<uint16_t>((100000000ull + period / 2) / period);
  const int32_t error = static_cast<int32_t>(cfg_.target_centihz) - freq_centihz_;
  const int32_t span = cfg_.duty_max_permille - cfg_.duty_min_permille;
  // Anti-windup: the integral term alone never exceeds the duty range.
  integral_ += error;
  const int64_t ilimit = cfg_.ki_milli > 0 ? static_cast<int64_t>(span) * 1000 / cfg_.ki_milli : 0;
  if (integral_ > ilimit) integral_ = ilimit;
  if (integral_ < -ilimit) integral_ = -ilimit;
  const int32_t derivative = have_error_ ? error - last_error_ : 0;
  last_error_ = error;
  have_error_ = true;
  int64_t u = (static_cast<int64_t>(cfg_.kp_milli) * error + cfg_.ki_milli * integral_ +
               static_cast<int64_t>(cfg_.kd_milli) * derivative) /
              1000;
  if (!cfg_.more_duty_is_faster) u = -u;
  int64_t duty = static_cast<int64_t>(cfg_.duty_start_permille) + u;
  if (duty < cfg_.duty_min_permille) duty = cfg_.duty_min_permille;
  if (duty > cfg_.duty_max_permille) duty = cfg_.duty_max_permille;
  const bool changed = duty != duty_;
  duty_ = static_cast<uint16_t>(duty);
  return changed;
}

}  // namespace x2node
