// SPDX-License-Identifier: Apache-2.0
#pragma once
/// Constant turn rate and velocity (CTRV) motion of the state s = [x, y, theta, v, theta_dot]
/// (eq. 11). Units: metres, seconds, radians; theta counter-clockwise from east (docs/design.md).
/// The process noise is white acceleration in v and in theta_dot, held constant over dt.

#include <Eigen/Core>
#include <limits>

namespace kse {

using Vec5 = Eigen::Matrix<double, 5, 1>;
using Mat5 = Eigen::Matrix<double, 5, 5>;

/// Process model of the CTRV filter: standard deviations of the (piecewise constant) linear
/// acceleration [m/s^2] and angular acceleration [rad/s^2] (both >= 0, finite), and the
/// correlation time of the yaw rate: inf = the paper's CTRV (theta_dot a random walk); finite =
/// Ornstein-Uhlenbeck, d theta_dot = -theta_dot / tau dt + a dt (mean-reverting, bounded).
struct CtrvNoise {
  double sigma_accel = 2.0;      ///< m/s^2, drives v (and x, y through 0.5 a dt^2)
  double sigma_yaw_accel = 0.2;  ///< rad/s^2, drives theta_dot (and theta through 0.5 a dt^2)
  double yaw_rate_tau = std::numeric_limits<double>::infinity();  ///< s, > 0; inf = CTRV
  /// Throws kse::InvalidArgument naming the field ("<name>.yaw_rate_tau: must be > 0 ..., got
  /// -1") unless the rules above hold. The filters' predict calls it.
  void check(const char* name = "noise") const;
};

/// theta wrapped to (-pi, pi].
[[nodiscard]] double wrap_angle(double theta);

/// sin(h) / h, accurate (and exactly 1) near h = 0.
[[nodiscard]] double sinc(double h);

/// CTRV transition over dt: x += v dt cos(theta + w/2) sinc(w/2), y likewise with sin, where
/// w = theta_dot dt; this is the exact arc, and the straight line exactly when theta_dot = 0.
/// theta is returned wrapped. dt may be any finite value (the caller checks dt > 0).
[[nodiscard]] Vec5 ctrv_transition(const Vec5& s, double dt);

/// The same with an Ornstein-Uhlenbeck yaw rate of correlation time tau (> 0; inf = the CTRV
/// above, bit for bit): theta_dot' = e^(-dt/tau) theta_dot, heading change
/// tau (1 - e^(-dt/tau)) theta_dot, position along the constant-curvature arc of that turn.
[[nodiscard]] Vec5 ctrv_transition(const Vec5& s, double dt, double tau);

/// Square root G (5x2) of the process noise, Q = G G^T: G = [0.5 dt^2 cos(th) sa, 0;
/// 0.5 dt^2 sin(th) sa, 0; 0, 0.5 dt^2 sw; dt sa, 0; 0, dt sw] with th the current heading.
/// With a finite yaw_rate_tau the yaw column is the response of the OU yaw rate to a constant
/// angular acceleration over dt: (dt - tau (1 - e)) tau sw for theta, tau (1 - e) sw for
/// theta_dot (e = e^(-dt/tau)); both tend to 0.5 dt^2 sw and dt sw as tau -> inf.
[[nodiscard]] Eigen::Matrix<double, 5, 2> ctrv_noise_factor(double heading, double dt,
                                                            const CtrvNoise& noise);

/// Q = G G^T of ctrv_noise_factor.
[[nodiscard]] Mat5 ctrv_process_noise(double heading, double dt, const CtrvNoise& noise);

}  // namespace kse
