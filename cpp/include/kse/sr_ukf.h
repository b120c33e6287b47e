// SPDX-License-Identifier: Apache-2.0
#pragma once
/// The paper's SPF (SS III-C): a square-root unscented Kalman filter on the CTRV state
/// s = [x, y, theta, v, theta_dot] (eq. 11), optionally with a time-correlated fix error, and
/// position measurements z = (x, y) + noise. Units: metres, seconds, radians; inertial frame.

#include <Eigen/Core>
#include <cstdint>
#include <functional>

#include "kse/ctrv.h"
#include "kse/gmm.h"

namespace kse {

/// Scaled sigma points (Van der Merwe): lambda = alpha^2 (n + kappa) - n, points at
/// x +- sqrt(n + lambda) S_i. Requires alpha > 0, n + kappa > 0, all finite.
struct SigmaPointParams {
  double alpha = 0.5;  ///< spread of the points
  double beta = 2.0;   ///< prior knowledge of the distribution (2 = Gaussian)
  double kappa = 0.0;  ///< secondary scaling
  /// Throws InvalidArgument naming the field ("<name>.alpha: must be > 0, got ...") unless the
  /// rules above hold for a state of n dimensions. The filters call it on the params they get.
  void check(int n = 5, const char* name = "sigma_points") const;
};

/// How often the square-root form needed a repair (each repair keeps the filter finite and SPD).
struct FilterCounters {
  std::int64_t posterior_repairs = 0;   ///< update met an exactly singular posterior: pivot lifted
  std::int64_t predict_recoveries = 0;  ///< negative-weight downdate (beta < alpha^2) failed
  std::int64_t numerical_resets = 0;    ///< a non-finite result was discarded (step skipped)
  FilterCounters& operator+=(const FilterCounters& o);
};

/// The position part of a state distribution: H s and H P H^T (without measurement noise).
struct MeasurementPrediction {
  Vec2 mean = Vec2::Zero();
  Mat2 cov = Mat2::Identity();
};

/// Result of a measurement update: innovation nu = z - H x, its covariance S = H P H^T + R, the
/// normalised innovation squared nu^T S^-1 nu and the log predictive likelihood log N(nu; 0, S).
struct UpdateInfo {
  Vec2 innovation = Vec2::Zero();
  Mat2 innovation_cov = Mat2::Identity();
  double nis = 0.0;
  double log_likelihood = 0.0;
};

/// State vectors and matrices of the filters: N = 5 is the CTRV state; N = 7 appends a
/// time-correlated fix error (see BasicSquareRootUkf).
template <int N>
using VecN = Eigen::Matrix<double, N, 1>;
template <int N>
using MatN = Eigen::Matrix<double, N, N>;

/// Square-root UKF: keeps x and a lower-triangular factor S with P = S S^T and positive diagonal
/// (the Cholesky factor). Predict: sigma points through f, then QR of the weighted deviations
/// and the process-noise factor, plus a rank-one update; measurement update: the array form
/// (four plane rotations; no downdate, so it cannot lose positivity). H = [I2 0] always.
///
/// N = 5: s = [x, y, theta, v, theta_dot] (eq. 11). N = 7: s = [m_x, m_y, theta, v, theta_dot,
/// b_x, b_y] with b a first-order Gauss-Markov fix error (inertial frame) and m = (x, y) + b the
/// position the fixes measure, so that the fixes still observe the first two states (H = [I 0])
/// and the whole update and reduction machinery carries over; the vehicle position is m - b.
template <int N>
class BasicSquareRootUkf {
  static_assert(N == 5 || N == 7, "kse filters have 5 (CTRV) or 7 (CTRV + fix error) states");

 public:
  using Vec = VecN<N>;
  using Mat = MatN<N>;
  /// Starts from N(state, cov); cov is factored once here. Throws InvalidArgument unless the
  /// input is finite, cov is SPD and params are valid.
  BasicSquareRootUkf(const Vec& state, const Mat& cov, const SigmaPointParams& params = {});

  /// CTRV predict over dt > 0 with process noise Q = ctrv_process_noise(theta, dt, noise). With
  /// N = 7 the fix error b is held (its own dynamics are predict_fix_error) and m = p + b.
  void predict(double dt, const CtrvNoise& noise);
  /// Generic predict: sigma points through f, additive noise with factor sqrt_q (N x m, m <= N,
  /// Q = sqrt_q sqrt_q^T). Index 2 is treated as an angle (wrapped) in every residual.
  void predict(const std::function<Vec(const Vec&)>& f,
               const Eigen::Ref<const Eigen::MatrixXd>& sqrt_q);
  /// N = 7 only: predict() and predict_fix_error(phi, b_cov) in one unscented step (the same
  /// result, one QR).
  void predict(double dt, const CtrvNoise& noise, double phi, const Mat2& b_cov);
  /// N = 7 only: the fix error's Gauss-Markov step b' = phi b + w, w ~ N(0, (1 - phi^2) B), and
  /// m' = m - (1 - phi) b + w (exact: linear, square-root form by one QR). phi in [0, 1], B SPD.
  void predict_fix_error(double phi, const Mat2& b_cov);

  /// Predicted measurement distribution N(H x, H P H^T) with H = [I2 0] (the verb of both
  /// filters; predict_measurement is its 0.2 name).
  [[nodiscard]] MeasurementPrediction predicted_measurement() const;
  [[nodiscard]] MeasurementPrediction predict_measurement() const {
    return predicted_measurement();
  }
  /// The innovation statistics of z under measurement noise R, without updating.
  [[nodiscard]] UpdateInfo innovation(const Vec2& z, const Mat2& R) const;
  /// Kalman update with z = H s + N(0, R). Throws InvalidArgument unless z finite, R SPD.
  UpdateInfo update(const Vec2& z, const Mat2& R);

  /// If v < 0, re-parametrises to the equivalent (-v, theta + pi) (same motion, same position
  /// distribution): x' = J x + pi e_theta, P' = J P J^T with J = diag(1, 1, 1, -1, 1, ...); the
  /// factor stays lower-triangular with positive diagonal (row and column 3 negated). `force`
  /// flips whatever the sign of v. Returns whether it flipped.
  bool canonicalize_speed(bool force = false);

  [[nodiscard]] const Vec& state() const { return x_; }
  /// Lower-triangular factor S (P = S S^T), positive diagonal.
  [[nodiscard]] const Mat& factor() const { return s_; }
  /// P = S S^T, exactly symmetric.
  [[nodiscard]] Mat cov() const;
  [[nodiscard]] const SigmaPointParams& params() const { return params_; }
  [[nodiscard]] const FilterCounters& counters() const { return counters_; }

  /// Builds a filter from a mean and an existing lower-triangular factor (no validation of SPD
  /// beyond a positive diagonal), e.g. a factor kept from another filter or a merge.
  [[nodiscard]] static BasicSquareRootUkf from_factor(const Vec& state, const Mat& factor,
                                                      const SigmaPointParams& params);

 private:
  BasicSquareRootUkf() = default;
  void set_weights();
  template <class F>
  void predict_impl(const F& f, const Eigen::Ref<const Eigen::MatrixXd>& sqrt_q);
  // Takes the new mean and factor if finite; otherwise keeps the old ones (counted).
  void commit(const Vec& x_new, const Mat& s_new);

  Vec x_ = Vec::Zero();
  Mat s_ = Mat::Identity();
  SigmaPointParams params_;
  double gamma_ = 1.0, w0m_ = 0.0, wi_ = 0.0, w0c_extra_ = 0.0;  // extra = beta - alpha^2
  FilterCounters counters_;
};

/// The paper's SPF on the CTRV state.
using SquareRootUkf = BasicSquareRootUkf<5>;
/// SPF on the CTRV state plus a time-correlated fix error (see BasicSquareRootUkf).
using CorrelatedSquareRootUkf = BasicSquareRootUkf<7>;

extern template class BasicSquareRootUkf<5>;
extern template class BasicSquareRootUkf<7>;

}  // namespace kse
