// SPDX-License-Identifier: Apache-2.0
#include "kse/ctrv.h"

#include <cmath>

#include "detail/mat2.h"
#include "kse/errors.h"

namespace kse {

void CtrvNoise::check(const char* name) const {
  KSE_CHECK(std::isfinite(sigma_accel) && sigma_accel >= 0.0,
            field_path(name, "sigma_accel") << ": must be >= 0, got " << sigma_accel);
  KSE_CHECK(std::isfinite(sigma_yaw_accel) && sigma_yaw_accel >= 0.0,
            field_path(name, "sigma_yaw_accel") << ": must be >= 0, got " << sigma_yaw_accel);
  KSE_CHECK(yaw_rate_tau > 0.0, field_path(name, "yaw_rate_tau")
                                    << ": must be > 0 (inf = CTRV), got " << yaw_rate_tau);
}

double wrap_angle(double theta) {
  using detail::kPi;
  if (theta > -kPi && theta <= kPi) return theta;  // fast path: already wrapped
  double a = std::remainder(theta, 2.0 * kPi);     // in [-pi, pi]
  if (a <= -kPi) a += 2.0 * kPi;
  return a;
}

double sinc(double h) {
  if (std::abs(h) < 1e-4) return 1.0 - h * h / 6.0;  // next term h^4/120 < 1e-18
  return std::sin(h) / h;
}

Vec5 ctrv_transition(const Vec5& s, double dt) {
  KSE_CHECK(dt >= 0.0 && std::isfinite(dt), "dt: must be finite and >= 0, got " << dt);
  const double w = s(4) * dt;
  const double mid = s(2) + 0.5 * w;
  const double arc = s(3) * dt * sinc(0.5 * w);  // chord length of the arc
  Vec5 out = s;
  out(0) += arc * std::cos(mid);
  out(1) += arc * std::sin(mid);
  out(2) = wrap_angle(s(2) + w);
  return out;
}

Vec5 ctrv_transition(const Vec5& s, double dt, double tau) {
  if (std::isinf(tau)) return ctrv_transition(s, dt);
  // OU yaw rate: theta_dot(u) = e^(-u/tau) theta_dot. The total turn over dt is
  // tau (1 - e^(-dt/tau)) theta_dot; the position follows the constant-curvature arc with the
  // same total turn (exact as tau -> inf, second order in dt / tau otherwise).
  KSE_CHECK(dt >= 0.0 && std::isfinite(dt), "dt: must be finite and >= 0, got " << dt);
  if (dt == 0.0) {  // the limit turn_time / dt -> 1: no motion, the state itself
    Vec5 out = s;
    out(2) = wrap_angle(s(2));
    return out;
  }
  const double decay = std::exp(-dt / tau);
  const double turn_time = -tau * std::expm1(-dt / tau);  // tau (1 - e^(-dt/tau)), no cancellation
  Vec5 eff = s;
  eff(4) = s(4) * turn_time / dt;
  Vec5 out = ctrv_transition(eff, dt);
  out(4) = decay * s(4);
  return out;
}

Eigen::Matrix<double, 5, 2> ctrv_noise_factor(double heading, double dt, const CtrvNoise& noise) {
  KSE_CHECK(dt >= 0.0 && std::isfinite(dt), "dt: must be finite and >= 0, got " << dt);
  const double h2 = 0.5 * dt * dt;
  Eigen::Matrix<double, 5, 2> g = Eigen::Matrix<double, 5, 2>::Zero();
  g(0, 0) = h2 * std::cos(heading) * noise.sigma_accel;
  g(1, 0) = h2 * std::sin(heading) * noise.sigma_accel;
  g(3, 0) = dt * noise.sigma_accel;
  if (std::isinf(noise.yaw_rate_tau)) {
    g(2, 1) = h2 * noise.sigma_yaw_accel;
    g(4, 1) = dt * noise.sigma_yaw_accel;
  } else {
    // Constant angular acceleration a over dt into the OU yaw rate:
    // theta_dot gains tau (1 - e) a, theta gains tau (dt - tau (1 - e)) a, e = e^(-dt/tau).
    const double tau = noise.yaw_rate_tau;
    const double turn_time = -tau * std::expm1(-dt / tau);
    g(2, 1) = tau * (dt - turn_time) * noise.sigma_yaw_accel;
    g(4, 1) = turn_time * noise.sigma_yaw_accel;
  }
  return g;
}

Mat5 ctrv_process_noise(double heading, double dt, const CtrvNoise& noise) {
  KSE_CHECK(std::isfinite(heading), "heading: must be finite, got " << heading);
  noise.check("noise");
  const Eigen::Matrix<double, 5, 2> g = ctrv_noise_factor(heading, dt, noise);
  const Mat5 q = g * g.transpose();
  // dt^4 sigma^2 overflows near dt ~ 1e77 s: refuse rather than return inf * 0 = NaN entries.
  KSE_CHECK(q.allFinite(), "dt: too long for a finite process noise, got " << dt << " s");
  return q;
}

}  // namespace kse
