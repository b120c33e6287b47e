// SPDX-License-Identifier: Apache-2.0
// Square-root UKF and Gaussian-sum filter (paper SS III-C; square-root form after Van der Merwe
// and Wan, "The square-root unscented Kalman filter", ICASSP 2001).
#include "kse/filter.h"

#include <Eigen/Cholesky>
#include <Eigen/Eigenvalues>
#include <Eigen/QR>
#include <algorithm>
#include <cmath>
#include <limits>

#include "kse/errors.h"
#include "kse/filter_internal.h"

namespace kse {

namespace {

constexpr double kLog2Pi = 1.8378770664093454836;

template <int N>
bool all_finite(const VecN<N>& x, const MatN<N>& s) {
  return x.allFinite() && s.allFinite();
}

// Residual a - b with the angle (index 2) wrapped.
template <int N>
VecN<N> residual(const VecN<N>& a, const VecN<N>& b) {
  VecN<N> d = a - b;
  d(2) = wrap_angle(d(2));
  return d;
}

// Lower-triangular L (diag >= 0) with L L^T = rows^T rows: Householder QR written out for a
// fixed row count (Eigen's HouseholderQR works on dynamic blocks, which dominate at this size);
// Golub & Van Loan, Matrix Computations, alg. 5.1.1 and 5.2.1. Non-finite input falls back to
// Eigen's implementation.
template <int Rows, int kN>
MatN<kN> lower_from_qr_fixed(const Eigen::Matrix<double, Rows, kN>& rows) {
  Eigen::Matrix<double, Rows, kN> a = rows;
  for (int k = 0; k < kN; ++k) {
    double sigma = 0.0;
    for (int i = k + 1; i < Rows; ++i) sigma += a(i, k) * a(i, k);
    const double x0 = a(k, k);
    if (sigma == 0.0) continue;  // column already reduced (its sign is fixed below)
    const double norm = std::sqrt(x0 * x0 + sigma);
    if (!std::isfinite(norm)) {
      Eigen::HouseholderQR<Eigen::Matrix<double, Rows, kN>> qr(rows);
      MatN<kN> r = qr.matrixQR().template topRows<kN>().template triangularView<Eigen::Upper>();
      for (int j = 0; j < kN; ++j) {
        if (r(j, j) < 0.0) r.row(j) = -r.row(j);
      }
      return r.transpose();
    }
    // H = I - tau v v^T with v = [1, x_1 / (x0 - beta), ...] maps x to beta e_1.
    const double beta = x0 > 0.0 ? -norm : norm;
    const double tau = (beta - x0) / beta;
    const double inv = 1.0 / (x0 - beta);
    for (int i = k + 1; i < Rows; ++i) a(i, k) *= inv;
    for (int j = k + 1; j < kN; ++j) {
      double t = a(k, j);
      for (int i = k + 1; i < Rows; ++i) t += a(i, k) * a(i, j);
      t *= tau;
      a(k, j) -= t;
      for (int i = k + 1; i < Rows; ++i) a(i, j) -= t * a(i, k);
    }
    a(k, k) = beta;
  }
  MatN<kN> r = a.template topRows<kN>().template triangularView<Eigen::Upper>();
  for (int k = 0; k < kN; ++k) {
    if (r(k, k) < 0.0) r.row(k) = -r.row(k);
  }
  return r.transpose();
}

}  // namespace

namespace detail {

template <int kN>
bool rank1_inplace(MatN<kN>& out, VecN<kN>& x, double sign) {
  for (int k = 0; k < kN; ++k) {
    const double lkk = out(k, k);
    const double r2 = lkk * lkk + sign * x(k) * x(k);
    if (!(r2 > 0.0) || !(r2 < std::numeric_limits<double>::infinity())) return false;
    const double r = std::sqrt(r2);
    const double inv_l = 1.0 / lkk;
    const double c = r * inv_l, sn = x(k) * inv_l, inv_c = lkk / r;
    out(k, k) = r;
    for (int i = k + 1; i < kN; ++i) {
      const double lik = (out(i, k) + sign * sn * x(i)) * inv_c;
      out(i, k) = lik;
      x(i) = c * x(i) - sn * lik;
    }
  }
  return out.allFinite();
}

template <int kN>
bool chol_rank1_n(MatN<kN>& L, VecN<kN> x, double sign) {
  // Classic rank-one Cholesky modification, column by column. A downdate works on a copy so that
  // a failure leaves L unchanged; an update can only fail on non-finite input.
  if (sign > 0.0) return rank1_inplace<kN>(L, x, 1.0);
  MatN<kN> out = L;
  if (!rank1_inplace<kN>(out, x, -1.0)) return false;
  L = out;
  return true;
}

bool chol_rank1(Mat5& L, Vec5 x, double sign) { return chol_rank1_n<5>(L, x, sign); }

template <int kN>
MatN<kN> lower_from_qr_n(const Eigen::Ref<const Eigen::Matrix<double, Eigen::Dynamic, kN>>& rows) {
  // rows (m x N), m >= N: returns lower-triangular L with L L^T = rows^T rows, diag >= 0.
  Eigen::HouseholderQR<Eigen::Matrix<double, Eigen::Dynamic, kN, 0, 32, kN>> qr(rows);
  MatN<kN> r = qr.matrixQR().template topRows<kN>().template triangularView<Eigen::Upper>();
  for (int k = 0; k < kN; ++k) {
    if (r(k, k) < 0.0) r.row(k) = -r.row(k);
  }
  return r.transpose();
}

Mat5 lower_from_qr(const Eigen::Ref<const Eigen::Matrix<double, Eigen::Dynamic, 5>>& rows) {
  return lower_from_qr_n<5>(rows);
}

template <int kN>
MatN<kN> factor_psd_n(const MatN<kN>& p) {
  // Cholesky when possible; otherwise eigenvalues clamped to a small positive floor.
  const MatN<kN> sym = 0.5 * (p + p.transpose());
  Eigen::LLT<MatN<kN>> llt(sym);
  if (llt.info() == Eigen::Success && llt.matrixL().toDenseMatrix().diagonal().minCoeff() > 0.0) {
    return llt.matrixL();
  }
  Eigen::SelfAdjointEigenSolver<MatN<kN>> es(sym);
  VecN<kN> ev = es.eigenvalues();
  const double floor = std::max(ev.cwiseAbs().maxCoeff(), 1e-300) * 1e-14;
  for (int i = 0; i < kN; ++i) ev(i) = std::max(ev(i), floor);
  const MatN<kN> a = es.eigenvectors() * ev.cwiseSqrt().asDiagonal();  // A A^T = repaired P
  return lower_from_qr_n<kN>(a.transpose());
}

Mat5 factor_psd(const Mat5& p) { return factor_psd_n<5>(p); }

}  // namespace detail

FilterCounters& FilterCounters::operator+=(const FilterCounters& o) {
  posterior_repairs += o.posterior_repairs;
  predict_recoveries += o.predict_recoveries;
  numerical_resets += o.numerical_resets;
  return *this;
}

// ---- SquareRootUkf ----------------------------------------------------------------------------

template <int N>
void BasicSquareRootUkf<N>::set_weights() {
  constexpr int kN = N;
  const auto& p = params_;
  KSE_CHECK(std::isfinite(p.alpha) && p.alpha > 0.0,
            "sigma_points.alpha: must be > 0, got " << p.alpha);
  KSE_CHECK(std::isfinite(p.beta), "sigma_points.beta: must be finite, got " << p.beta);
  KSE_CHECK(
      std::isfinite(p.kappa) && kN + p.kappa > 0.0,
      "sigma_points.kappa: n + kappa must be > 0 (n = " << kN << "), got kappa = " << p.kappa);
  const double lambda = p.alpha * p.alpha * (kN + p.kappa) - kN;
  gamma_ = std::sqrt(kN + lambda);
  w0m_ = lambda / (kN + lambda);
  wi_ = 1.0 / (2.0 * (kN + lambda));
  w0c_extra_ = p.beta - p.alpha * p.alpha;
}

template <int N>
BasicSquareRootUkf<N>::BasicSquareRootUkf(const Vec& state, const Mat& cov,
                                          const SigmaPointParams& params)
    : params_(params) {
  set_weights();
  KSE_CHECK(state.allFinite(), "state: must be finite");
  KSE_CHECK(cov.allFinite(), "cov: must be finite");
  KSE_CHECK((cov - cov.transpose()).cwiseAbs().maxCoeff() <=
                1e-9 * std::max(1.0, cov.cwiseAbs().maxCoeff()),
            "cov: must be symmetric");
  Eigen::LLT<Mat> llt(cov);
  KSE_CHECK(llt.info() == Eigen::Success, "cov: must be positive definite");
  s_ = llt.matrixL();
  KSE_CHECK(s_.diagonal().minCoeff() > 0.0 && s_.allFinite(), "cov: must be positive definite");
  x_ = state;
  x_(2) = wrap_angle(x_(2));
}

template <int N>
BasicSquareRootUkf<N> BasicSquareRootUkf<N>::from_factor(const Vec& state, const Mat& factor,
                                                         const SigmaPointParams& params) {
  BasicSquareRootUkf f;
  f.params_ = params;
  f.set_weights();
  f.x_ = state;
  f.x_(2) = wrap_angle(f.x_(2));
  f.s_ = factor.template triangularView<Eigen::Lower>();
  return f;
}

template <int N>
template <class F>
void BasicSquareRootUkf<N>::predict_impl(const F& f,
                                         const Eigen::Ref<const Eigen::MatrixXd>& sqrt_q) {
  constexpr int kN = N;
  const int m = static_cast<int>(sqrt_q.cols());
  // Sigma points chi_0 = x, chi_{i} = x + gamma S_i, chi_{i+n} = x - gamma S_i; propagate.
  const Vec y0 = f(x_);
  Eigen::Matrix<double, kN, 2 * kN> d;  // residuals Y_i - Y_0, i >= 1
  for (int i = 0; i < kN; ++i) {
    d.col(i) = residual<kN>(f(Vec(x_ + gamma_ * s_.col(i))), y0);
    d.col(i + kN) = residual<kN>(f(Vec(x_ - gamma_ * s_.col(i))), y0);
  }
  // Mean: ybar = Y_0 + sum_{i>=1} W_i (Y_i - Y_0) (sum of weights is 1).
  const Vec delta = wi_ * d.rowwise().sum();
  // Non-negative form (DESIGN.md): P = sum_{i>=1} W_i D_i D_i^T + (beta - alpha^2) delta delta^T
  // + Q, exact for any beta; QR of the positive part, then a rank-one update or downdate.
  Mat s_new;
  if (m == 2) {  // CTRV: fixed-size QR
    Eigen::Matrix<double, 2 * kN + 2, kN> rows;
    rows.template topRows<2 * kN>() = std::sqrt(wi_) * d.transpose();
    rows.template bottomRows<2>() = sqrt_q.transpose();
    s_new = lower_from_qr_fixed<2 * kN + 2, kN>(rows);
  } else if (m == 4) {  // CTRV + the fix error's noise: fixed-size QR
    Eigen::Matrix<double, 2 * kN + 4, kN> rows;
    rows.template topRows<2 * kN>() = std::sqrt(wi_) * d.transpose();
    rows.template bottomRows<4>() = sqrt_q.transpose();
    s_new = lower_from_qr_fixed<2 * kN + 4, kN>(rows);
  } else {
    Eigen::Matrix<double, Eigen::Dynamic, kN, 0, 32, kN> rows(2 * kN + m, kN);
    rows.topRows(2 * kN) = std::sqrt(wi_) * d.transpose();
    rows.bottomRows(m) = sqrt_q.transpose();
    s_new = detail::lower_from_qr_n<kN>(rows);
  }
  if (w0c_extra_ != 0.0) {
    const Vec u = std::sqrt(std::abs(w0c_extra_)) * delta;
    if (!detail::chol_rank1_n<kN>(s_new, u, w0c_extra_ > 0.0 ? 1.0 : -1.0)) {
      // Recovery: form P explicitly, clamp its spectrum and refactor (counted).
      ++counters_.predict_recoveries;
      s_new = detail::factor_psd_n<kN>(s_new * s_new.transpose() +
                                       w0c_extra_ * delta * delta.transpose());
    }
  }
  Vec x_new = y0 + delta;
  x_new(2) = wrap_angle(x_new(2));
  commit(x_new, s_new);
}

template <int N>
void BasicSquareRootUkf<N>::predict(double dt, const CtrvNoise& noise) {
  KSE_CHECK(std::isfinite(dt) && dt > 0.0, "dt: must be > 0, got " << dt);
  const Eigen::Matrix<double, 5, 2> g = ctrv_noise_factor(x_(2), dt, noise);
  const double tau = noise.yaw_rate_tau;
  if constexpr (N == 5) {
    predict_impl([dt, tau](const Vec5& s) { return ctrv_transition(s, dt, tau); }, g);
  } else {
    // s = [m, theta, v, theta_dot, b]: the vehicle p = m - b moves, b is held, m' = p' + b. The
    // process noise drives p (so m) and (theta, v, theta_dot), not b.
    Eigen::Matrix<double, N, 2> g7 = Eigen::Matrix<double, N, 2>::Zero();
    g7.template topRows<5>() = g;
    predict_impl(
        [dt, tau](const Vec& s) {
          Vec5 v = s.template head<5>();
          v.template head<2>() -= s.template tail<2>();
          const Vec5 v1 = ctrv_transition(v, dt, tau);
          Vec out;
          out.template head<5>() = v1;
          out.template head<2>() += s.template tail<2>();
          out.template tail<2>() = s.template tail<2>();
          return out;
        },
        g7);
  }
}

namespace {

// Lower factor of (1 - phi^2) B, the fix error's Gauss-Markov noise over one step; checks phi
// and B.
Mat2 fix_error_noise_factor(double phi, const Mat2& b_cov) {
  KSE_CHECK(std::isfinite(phi) && phi >= 0.0 && phi <= 1.0, "phi: must lie in [0, 1], got " << phi);
  KSE_CHECK(b_cov.allFinite() && b_cov(0, 0) > 0.0 && b_cov(1, 1) > 0.0 &&
                b_cov(0, 0) * b_cov(1, 1) - b_cov(0, 1) * b_cov(1, 0) > 0.0,
            "b_cov: must be symmetric positive definite");
  Mat2 l = Mat2::Zero();
  l(0, 0) = std::sqrt(b_cov(0, 0));
  l(1, 0) = 0.5 * (b_cov(1, 0) + b_cov(0, 1)) / l(0, 0);
  l(1, 1) = std::sqrt(std::max(b_cov(1, 1) - l(1, 0) * l(1, 0), 0.0));
  return std::sqrt(std::max(0.0, 1.0 - phi * phi)) * l;
}

}  // namespace

template <int N>
void BasicSquareRootUkf<N>::predict(double dt, const CtrvNoise& noise, double phi,
                                    const Mat2& b_cov) {
  if constexpr (N != 7) {
    KSE_CHECK(false, "predict: the filter has no fix-error state");
  } else {
    KSE_CHECK(std::isfinite(dt) && dt > 0.0, "dt: must be > 0, got " << dt);
    const Mat2 lb = fix_error_noise_factor(phi, b_cov);
    // One unscented step for both: p = m - b moves by CTRV, b' = phi b + u, m' = p' + b'; the
    // noise factor has the CTRV columns on (p, theta, v, theta_dot) and u on m and b. Exact for
    // the linear fix-error part (the sigma points carry its first two moments exactly).
    Eigen::Matrix<double, N, 4> g = Eigen::Matrix<double, N, 4>::Zero();
    g.template topLeftCorner<5, 2>() = ctrv_noise_factor(x_(2), dt, noise);
    g.template block<2, 2>(0, 2) = lb;
    g.template block<2, 2>(5, 2) = lb;
    const double tau = noise.yaw_rate_tau;
    predict_impl(
        [dt, tau, phi](const Vec& s) {
          Vec5 v = s.template head<5>();
          v.template head<2>() -= s.template tail<2>();
          Vec out;
          out.template head<5>() = ctrv_transition(v, dt, tau);
          out.template tail<2>() = phi * s.template tail<2>();
          out.template head<2>() += out.template tail<2>();
          return out;
        },
        g);
  }
}

template <int N>
void BasicSquareRootUkf<N>::predict_fix_error(double phi, const Mat2& b_cov) {
  if constexpr (N != 7) {
    KSE_CHECK(false, "predict_fix_error: the filter has no fix-error state");
  } else {
    const Mat2 lb = fix_error_noise_factor(phi, b_cov);
    // x' = A x + G w: m' = m - (1 - phi) b + w, b' = phi b + w, Var(w) = (1 - phi^2) B.
    Mat a = Mat::Identity();
    a(0, 5) = a(1, 6) = -(1.0 - phi);
    a(5, 5) = a(6, 6) = phi;
    Eigen::Matrix<double, N, 2> g = Eigen::Matrix<double, N, 2>::Zero();
    g.template topRows<2>() = lb;
    g.template bottomRows<2>() = lb;
    Eigen::Matrix<double, N + 2, N> rows;
    rows.template topRows<N>() = (a * s_).transpose();
    rows.template bottomRows<2>() = g.transpose();
    commit(a * x_, lower_from_qr_fixed<N + 2, N>(rows));
  }
}

template <int N>
void BasicSquareRootUkf<N>::commit(const Vec& x_new, const Mat& s_new) {
  if (!all_finite<N>(x_new, s_new)) {
    ++counters_.numerical_resets;
    return;
  }
  x_ = x_new;
  s_ = s_new;
}

template <int N>
bool BasicSquareRootUkf<N>::canonicalize_speed(bool force) {
  if (!force && !(x_(3) < 0.0)) return false;
  constexpr double kPi = 3.14159265358979323846;
  x_(3) = -x_(3);
  x_(2) = wrap_angle(x_(2) + kPi);
  // S' = J S D with D = J: row 3 and column 3 negated (s33 keeps its sign), still lower.
  s_.row(3) *= -1.0;
  s_.col(3) *= -1.0;
  return true;
}

template <int N>
void BasicSquareRootUkf<N>::predict(const std::function<Vec(const Vec&)>& f,
                                    const Eigen::Ref<const Eigen::MatrixXd>& sqrt_q) {
  KSE_CHECK(sqrt_q.rows() == N && sqrt_q.cols() >= 1 && sqrt_q.cols() <= N,
            "sqrt_q: must be " << N << " x m with 1 <= m <= " << N << ", got " << sqrt_q.rows()
                               << " x " << sqrt_q.cols());
  KSE_CHECK(sqrt_q.allFinite(), "sqrt_q: must be finite");
  predict_impl(f, sqrt_q);
}

template <int N>
typename BasicSquareRootUkf<N>::Mat BasicSquareRootUkf<N>::cov() const {
  const Mat p = s_ * s_.transpose();
  return 0.5 * (p + p.transpose());
}

template <int N>
MeasurementPrediction BasicSquareRootUkf<N>::predict_measurement() const {
  // h(s) = (x, y) is linear: the sigma-point statistics (points redrawn from the predicted
  // factor) equal H x and H S S^T H^T exactly, and H S = [S_00 0] for lower-triangular S.
  MeasurementPrediction mp;
  mp.mean = x_.template head<2>();
  const Mat2 s00 = s_.template topLeftCorner<2, 2>();
  mp.cov = s00 * s00.transpose();
  mp.cov(0, 1) = mp.cov(1, 0);
  return mp;
}

namespace {

void check_noise(const Mat2& r) {
  KSE_CHECK(r.allFinite(), "R: must be finite");
  KSE_CHECK(std::abs(r(0, 1) - r(1, 0)) <= 1e-12 * std::max(1.0, r.cwiseAbs().maxCoeff()),
            "R: must be symmetric");
  KSE_CHECK(r(0, 0) > 0.0 && r(1, 1) > 0.0 && r(0, 0) * r(1, 1) - r(0, 1) * r(1, 0) > 0.0,
            "R: must be positive definite");
}

// Lower Cholesky factor of a 2x2 SPD matrix (closed form); false if not SPD.
bool chol2(const Mat2& a, Mat2& l) {
  if (!(a(0, 0) > 0.0)) return false;
  const double l00 = std::sqrt(a(0, 0));
  const double l10 = a(1, 0) / l00;
  const double r = a(1, 1) - l10 * l10;
  if (!(r > 0.0)) return false;
  l << l00, 0.0, l10, std::sqrt(r);
  return true;
}

// Validates z and R; the innovation z - H x and its covariance H P H^T + R (H S = [S00 0]).
template <int N>
UpdateInfo innovation_moments(const VecN<N>& x, const MatN<N>& s, const Vec2& z, const Mat2& R) {
  check_noise(R);
  KSE_CHECK(z.allFinite(), "z: must be finite");
  UpdateInfo info;
  const Mat2 s00 = s.template topLeftCorner<2, 2>();
  info.innovation = z - x.template head<2>();
  info.innovation_cov = s00 * s00.transpose() + R;
  return info;
}

// A measurement the filter cannot use (numerically): infinite NIS, zero likelihood.
UpdateInfo& mark_unusable(UpdateInfo& info) {
  info.nis = std::numeric_limits<double>::infinity();
  info.log_likelihood = -std::numeric_limits<double>::infinity();
  return info;
}

}  // namespace

template <int N>
UpdateInfo BasicSquareRootUkf<N>::innovation(const Vec2& z, const Mat2& R) const {
  UpdateInfo info = innovation_moments<N>(x_, s_, z, R);
  Mat2 lz;
  if (!chol2(info.innovation_cov, lz)) return mark_unusable(info);
  const Vec2 w = lz.triangularView<Eigen::Lower>().solve(info.innovation);
  info.nis = w.squaredNorm();
  info.log_likelihood = -kLog2Pi - std::log(lz(0, 0) * lz(1, 1)) - 0.5 * info.nis;
  return info;
}

namespace {

// Plane rotation of columns a and b of m that zeroes m(row, b) and leaves m(row, a) >= 0.
template <class M>
void givens_cols(M& m, int row, int a, int b) {
  const double p = m(row, a), q = m(row, b);
  if (q == 0.0 && p >= 0.0) return;
  double r = std::sqrt(p * p + q * q);
  if (!(r > 1e-150 && r < 1e150)) r = std::hypot(p, q);  // no over/underflow of the squares
  const double c = p / r, s = q / r;
  for (int i = 0; i < M::RowsAtCompileTime; ++i) {
    const double u = m(i, a), v = m(i, b);
    m(i, a) = c * u + s * v;
    m(i, b) = c * v - s * u;
  }
  m(row, b) = 0.0;
}

}  // namespace

template <int N>
UpdateInfo BasicSquareRootUkf<N>::update(const Vec2& z, const Mat2& R) {
  UpdateInfo info = innovation_moments<N>(x_, s_, z, R);
  const Mat2 s00 = s_.template topLeftCorner<2, 2>();
  Mat2 lr;
  if (!chol2(R, lr)) {
    ++counters_.numerical_resets;
    return mark_unusable(info);
  }
  // Array form with H = [I 0]: the LQ factorisation of the pre-array
  //   [[Lr, H S], [0, S]] = [[Lz, 0], [Kbar, S+]] Q
  // (Lz Lz^T = H P H^T + R, Kbar = P H^T Lz^-T, S+ S+^T = P - Kbar Kbar^T). H S = [S00 0] for
  // lower-triangular S, so only four columns take part: those of Lr and the first two of S. The
  // other three columns of S are [0; S11] and are untouched, i.e. the posterior keeps the
  // conditional factor of (theta, v, theta_dot) given (x, y). Four plane rotations of 7-vectors
  // replace two rank-one downdates and cannot lose positivity (no subtraction of squares).
  Eigen::Matrix<double, N + 2, 4> m = Eigen::Matrix<double, N + 2, 4>::Zero();
  m.template block<2, 2>(0, 0) = lr;
  m.template block<2, 2>(0, 2) = s00;
  m.template block<N, 2>(2, 2) = s_.template leftCols<2>();
  givens_cols(m, 0, 0, 2);  // row 0 -> [Lz00 0 0 0]
  givens_cols(m, 1, 1, 2);  // row 1 -> [Lz10 Lz11 0 0]
  givens_cols(m, 1, 1, 3);
  givens_cols(m, 2, 2, 3);  // first state row of the posterior factor -> [t00 0]
  const double l00 = m(0, 0), l10 = m(1, 0), l11 = m(1, 1);
  // Whitened innovation w = Lz^-1 nu: NIS = |w|^2 and x+ = x + K nu = x + Kbar w.
  const Vec2 w(info.innovation(0) / l00,
               (info.innovation(1) - l10 * info.innovation(0) / l00) / l11);
  info.nis = w.squaredNorm();
  info.log_likelihood = -kLog2Pi - std::log(l00 * l11) - 0.5 * info.nis;
  Vec x_new = x_ + m.template block<N, 2>(2, 0) * w;
  x_new(2) = wrap_angle(x_new(2));
  Mat s_new = s_;
  s_new.template leftCols<2>() = m.template block<N, 2>(2, 2);
  if (s_new(1, 1) < 0.0) s_new.col(1) = -s_new.col(1);
  // A zero pivot (an exactly singular posterior, e.g. a prior with no spread in x) is lifted to
  // keep the factor SPD (counted).
  const double floor = std::max(s_new.cwiseAbs().maxCoeff(), 1e-300) * 1e-15;
  if (s_new(0, 0) < floor || s_new(1, 1) < floor) {
    ++counters_.posterior_repairs;
    s_new(0, 0) = std::max(s_new(0, 0), floor);
    s_new(1, 1) = std::max(s_new(1, 1), floor);
  }
  if (!(l00 > 0.0 && l11 > 0.0) || !all_finite<N>(x_new, s_new) || !std::isfinite(info.nis)) {
    ++counters_.numerical_resets;
    return info;
  }
  x_ = x_new;
  s_ = s_new;
  return info;
}

// ---- GaussianSumFilter ------------------------------------------------------------------------

namespace {

void check_gsf_options(const GsfOptions& o) {
  KSE_CHECK(o.max_components >= 1, "gsf.max_components: must be >= 1, got " << o.max_components);
  KSE_CHECK(std::isfinite(o.prune_weight) && o.prune_weight >= 0.0 && o.prune_weight < 1.0,
            "gsf.prune_weight: must lie in [0, 1), got " << o.prune_weight);
}

void add_delta(FilterCounters& acc, const FilterCounters& after, const FilterCounters& before) {
  acc.posterior_repairs += after.posterior_repairs - before.posterior_repairs;
  acc.predict_recoveries += after.predict_recoveries - before.predict_recoveries;
  acc.numerical_resets += after.numerical_resets - before.numerical_resets;
}

// log det(S S^T) = 2 log prod diag(S): one log instead of five (the product of five pivots of a
// factor stays far inside double range except in degenerate cases, handled by the fallback).
template <int N>
double log_det_factor(const MatN<N>& s) {
  const double prod = s.diagonal().prod();
  if (prod > 1e-280 && prod < 1e280) return 2.0 * std::log(prod);
  return 2.0 * s.diagonal().array().log().sum();
}

}  // namespace

template <int N>
BasicGaussianSumFilter<N>::BasicGaussianSumFilter(const Vec& state, const Mat& cov,
                                                  const SigmaPointParams& params,
                                                  const GsfOptions& options)
    : params_(params), options_(options) {
  check_gsf_options(options);
  bank_.push_back(Component{1.0, BasicSquareRootUkf<N>(state, cov, params)});
}

template <int N>
void BasicGaussianSumFilter<N>::predict(double dt, const CtrvNoise& noise) {
  for (auto& c : bank_) {
    const FilterCounters before = c.filter.counters();
    c.filter.predict(dt, noise);
    add_delta(retired_, c.filter.counters(), before);
  }
}

template <int N>
void BasicGaussianSumFilter<N>::predict(double dt, const CtrvNoise& noise, double phi,
                                        const Mat2& b_cov) {
  for (auto& c : bank_) {
    const FilterCounters before = c.filter.counters();
    c.filter.predict(dt, noise, phi, b_cov);
    add_delta(retired_, c.filter.counters(), before);
  }
}

template <int N>
void BasicGaussianSumFilter<N>::predict_fix_error(double phi, const Mat2& b_cov) {
  for (auto& c : bank_) {
    const FilterCounters before = c.filter.counters();
    c.filter.predict_fix_error(phi, b_cov);
    add_delta(retired_, c.filter.counters(), before);
  }
}

template <int N>
void BasicGaussianSumFilter<N>::restore_components(const std::vector<Component>& bank) {
  KSE_CHECK(!bank.empty(), "bank: must not be empty");
  bank_ = bank;  // same size class as before: no allocation in the runner's undo
}

template <int N>
bool BasicGaussianSumFilter<N>::canonicalize_speed() {
  if (!(mean()(3) < 0.0)) return false;
  for (auto& c : bank_) c.filter.canonicalize_speed(true);
  return true;
}

template <int N>
Gmm2 BasicGaussianSumFilter<N>::predicted_measurement() const {
  std::vector<double> w;
  std::vector<Vec2> means;
  std::vector<Mat2> covs;
  w.reserve(bank_.size());
  means.reserve(bank_.size());
  covs.reserve(bank_.size());
  for (const auto& c : bank_) {
    const MeasurementPrediction mp = c.filter.predict_measurement();
    w.push_back(c.weight);
    means.push_back(mp.mean);
    covs.push_back(mp.cov);
  }
  return Gmm2(std::move(w), std::move(means), std::move(covs));
}

template <int N>
double BasicGaussianSumFilter<N>::update(const Vec2& z, const Gmm2& noise) {
  return update_impl(z, noise.weights(), &noise.means(), noise.covs());
}

template <int N>
double BasicGaussianSumFilter<N>::update(const Vec2& z, const std::vector<double>& weights,
                                         const std::vector<Mat2>& covs) {
  KSE_CHECK(weights.size() == covs.size() && !weights.empty(),
            "noise: weights and covs must be non-empty and of equal size");
  return update_impl(z, weights, nullptr, covs);
}

template <int N>
double BasicGaussianSumFilter<N>::update_impl(const Vec2& z, const std::vector<double>& weights,
                                              const std::vector<Vec2>* means,
                                              const std::vector<Mat2>& covs) {
  KSE_CHECK(z.allFinite(), "z: must be finite");
  scratch_.clear();
  logw_.clear();
  parent_.clear();
  std::vector<double>& logw = logw_;
  const int kn = static_cast<int>(weights.size());
  log_noise_w_.resize(kn);
  for (int k = 0; k < kn; ++k) log_noise_w_[k] = weights[k] > 0.0 ? std::log(weights[k]) : 0.0;
  for (int ci = 0; ci < static_cast<int>(bank_.size()); ++ci) {
    const Component& c = bank_[ci];
    const double log_wc = std::log(c.weight);
    for (int k = 0; k < kn; ++k) {
      const double wk = weights[k];
      if (!(wk > 0.0)) continue;
      Component cand = c;
      const FilterCounters before = cand.filter.counters();
      const UpdateInfo info = cand.filter.update(means ? Vec2(z - (*means)[k]) : z, covs[k]);
      add_delta(retired_, cand.filter.counters(), before);
      const double lw = log_wc + log_noise_w_[k] + info.log_likelihood;
      if (!std::isfinite(lw)) continue;
      logw.push_back(lw);
      parent_.push_back(ci);
      scratch_.push_back(std::move(cand));
    }
  }
  if (scratch_.empty()) {  // every pair had zero likelihood: keep the prior bank (counted)
    ++retired_.numerical_resets;
    return -std::numeric_limits<double>::infinity();
  }
  const double mx = *std::max_element(logw.begin(), logw.end());
  double sum = 0.0;
  for (double lw : logw) sum += std::exp(lw - mx);
  const double log_total = mx + std::log(sum);
  for (size_t i = 0; i < scratch_.size(); ++i) scratch_[i].weight = std::exp(logw[i] - log_total);
  bank_.swap(scratch_);
  reduce();
  return log_total;
}

namespace {

// log det of a (symmetric positive definite) 5x5 given by its lower triangle, by symmetric
// elimination (the product of the LDL^T pivots: no square roots); NaN when a pivot is not
// positive or the product leaves the safe range.
template <int kN>
double log_det_spd_lower(double a[kN][kN]) {
  double prod = 1.0;
  for (int k = 0; k < kN; ++k) {
    const double piv = a[k][k];
    if (!(piv > 0.0)) return std::numeric_limits<double>::quiet_NaN();
    prod *= piv;
    const double inv = 1.0 / piv;
    for (int j = k + 1; j < kN; ++j) {
      const double f = a[j][k] * inv;
      for (int i = j; i < kN; ++i) a[i][j] -= f * a[i][k];
    }
  }
  if (prod > 1e-280 && prod < 1e280) return std::log(prod);
  return std::numeric_limits<double>::quiet_NaN();
}

}  // namespace

template <int N>
void BasicGaussianSumFilter<N>::reduce() {
  // 1. Prune: drop normalised weights below prune_weight (the heaviest always survives).
  const auto heaviest =
      std::max_element(bank_.begin(), bank_.end(),
                       [](const Component& a, const Component& b) { return a.weight < b.weight; });
  const double wmax = heaviest->weight;
  size_t kept = 0;
  for (size_t i = 0; i < bank_.size(); ++i) {
    if (bank_[i].weight >= options_.prune_weight || bank_[i].weight == wmax) {
      if (kept != i) {
        bank_[kept] = std::move(bank_[i]);
        parent_[kept] = parent_[i];
      }
      ++kept;
    } else {
      ++prunes_;
    }
  }
  bank_.erase(bank_.begin() + static_cast<std::ptrdiff_t>(kept), bank_.end());
  const int cap = options_.max_components;
  const int n = static_cast<int>(bank_.size());
  if (n > cap) merge_to_cap(n, cap);
  double total = 0.0;
  for (const auto& comp : bank_) total += comp.weight;
  for (auto& comp : bank_) comp.weight /= total;
}

template <int N>
void BasicGaussianSumFilter<N>::merge_to_cap(int n, int cap) {
  // Greedy pairwise merging: the cheapest pair by the dissimilarity below is replaced by its
  // moment-matched merge until the cap holds; only the costs of the merged component are
  // recomputed after a merge.
  //
  // Runnalls (2007): B(i,j) = 0.5 [(wi + wj) log det P_ij - wi log det P_i - wj log det P_j],
  // P_ij = a P_i + b P_j + a b d d^T (a = wi/w, b = wj/w, d the mean difference). Siblings -
  // components updated from the same prior component with different noise components - share
  // the factor block of (theta, v, theta_dot) given (x, y) (the update with H = [I 0] leaves it
  // untouched), and their mean differences lie in the same conditional direction; the 5-D
  // log-dets then differ from the (x, y) log-dets by one common term, which cancels in B
  // (w = wi + wj). Their cost is the 2-D formula on the position blocks, exactly; a merge of
  // two siblings is again a sibling of the same family.
  // Salmond (1990): (wi wj / (wi + wj)) d^T P^-1 d with P the bank covariance.
  p_.resize(n);
  ld_.resize(n);
  ld2_.resize(n);
  // Covariance and log-dets (5-D and of the position block) of component i, P = S S^T.
  auto cache = [&](int i, const Mat& p) {
    const Mat& s = bank_[i].filter.factor();
    p_[i] = p;
    ld_[i] = log_det_factor(s);
    ld2_[i] = 2.0 * std::log(s(0, 0) * s(1, 1));
  };
  for (int i = 0; i < n; ++i) {
    const Mat& s = bank_[i].filter.factor();
    cache(i, s * s.transpose());
  }
  const bool salmond = options_.merge == MergeCriterion::kSalmond;
  Mat l_tot = Mat::Identity();
  if (salmond) {  // the bank covariance is invariant under moment-matching merges
    Eigen::LLT<Mat> llt(cov());
    if (llt.info() == Eigen::Success) l_tot = llt.matrixL();
  }
  constexpr double kPi = 3.14159265358979323846;
  const double neg_inf = -std::numeric_limits<double>::infinity();
  // Exact cost of the pair (5-D Runnalls, or Salmond).
  auto full_cost = [&](int i, int j) {
    const double wi = bank_[i].weight, wj = bank_[j].weight, w = wi + wj;
    const Vec d = residual<N>(bank_[i].filter.state(), bank_[j].filter.state());
    if (salmond) {
      return (wi * wj / w) * l_tot.template triangularView<Eigen::Lower>().solve(d).squaredNorm();
    }
    const double a = wi / w, b = wj / w, ab = a * b;
    const Mat& pi = p_[i];
    const Mat& pj = p_[j];
    double m[N][N];
    for (int col = 0; col < N; ++col) {
      for (int r = col; r < N; ++r)
        m[r][col] = a * pi(r, col) + b * pj(r, col) + ab * d(r) * d(col);
    }
    const double ldij = log_det_spd_lower<N>(m);
    if (!std::isfinite(ldij)) return 0.0;  // degenerate pair: merge it first
    return 0.5 * (w * ldij - wi * ld_[i] - wj * ld_[j]);
  };
  // Runnalls on the position blocks only: the exact cost for siblings, and a lower bound for
  // any pair: log det P = log det P_aa + log det(P / P_aa) (Schur complement), the Schur
  // complement is matrix-concave and monotone in P, and log det is concave, so the
  // (theta, v, theta_dot | x, y) part of B(i,j) is >= 0. Returns false when not finite.
  auto position_cost = [&](int i, int j, double& out) {
    const double wi = bank_[i].weight, wj = bank_[j].weight, w = wi + wj;
    const double a = wi / w, b = wj / w, ab = a * b;
    const Vec& xi = bank_[i].filter.state();
    const Vec& xj = bank_[j].filter.state();
    const double dx = xi(0) - xj(0), dy = xi(1) - xj(1);
    const Mat& pi = p_[i];
    const Mat& pj = p_[j];
    const double m00 = a * pi(0, 0) + b * pj(0, 0) + ab * dx * dx;
    const double m10 = a * pi(1, 0) + b * pj(1, 0) + ab * dy * dx;
    const double m11 = a * pi(1, 1) + b * pj(1, 1) + ab * dy * dy;
    const double det = m00 * m11 - m10 * m10;
    if (!(det > 0.0)) return false;
    out = 0.5 * (w * std::log(det) - wi * ld2_[i] - wj * ld2_[j]);
    return std::isfinite(out);
  };
  // Pair value: exact cost (exact_ = 1) or a lower bound, evaluated exactly only when it is the
  // smallest value left (lazy greedy: the same choice as evaluating every cost).
  auto set_cost = [&](int i, int j) {
    const size_t at = static_cast<size_t>(i) * n + j;
    double v = 0.0;
    if (!salmond && position_cost(i, j, v)) {
      const double raw_dtheta = bank_[i].filter.state()(2) - bank_[j].filter.state()(2);
      const bool sibling =
          parent_[i] >= 0 && parent_[i] == parent_[j] && raw_dtheta > -kPi && raw_dtheta <= kPi;
      cost_[at] = v;
      exact_[at] = sibling ? 1 : 0;
    } else if (!salmond) {
      cost_[at] = neg_inf;
      exact_[at] = 0;
    } else {
      cost_[at] = full_cost(i, j);
      exact_[at] = 1;
    }
  };
  cost_.assign(static_cast<size_t>(n) * n, 0.0);
  exact_.assign(static_cast<size_t>(n) * n, 0);
  const std::vector<double>& c = cost_;
  for (int i = 0; i < n; ++i)
    for (int j = i + 1; j < n; ++j) set_cost(i, j);
  live_.resize(n);  // indices of the components still in the bank, ascending
  for (int i = 0; i < n; ++i) live_[i] = i;
  while (static_cast<int>(live_.size()) > cap) {
    int bi, bj;
    for (;;) {
      bi = bj = -1;
      double best = std::numeric_limits<double>::infinity();
      const int nl = static_cast<int>(live_.size());
      for (int u = 0; u < nl; ++u) {
        const int i = live_[u];
        const double* row = &c[static_cast<size_t>(i) * n];
        for (int v = u + 1; v < nl; ++v) {
          const int j = live_[v];
          if (bi < 0 || row[j] < best) {
            best = row[j];
            bi = i;
            bj = j;
          }
        }
      }
      const size_t at = static_cast<size_t>(bi) * n + bj;
      if (exact_[at]) break;
      cost_[at] = full_cost(bi, bj);
      exact_[at] = 1;
    }
    // Merge bj into bi by moment matching.
    Component& a = bank_[bi];
    const Component& b = bank_[bj];
    const double wi = a.weight, wj = b.weight, w = wi + wj;
    const Vec d = residual<N>(a.filter.state(), b.filter.state());
    Vec mean = a.filter.state() - (wj / w) * d;
    mean(2) = wrap_angle(mean(2));
    // The merged component is new: its factor is the Cholesky factor of its moment-matched
    // covariance (wi P_i + wj P_j) / w + (wi wj / w^2) d d^T; if that fails numerically, a QR
    // of the stacked factors [sqrt(wi/w) S_i, sqrt(wj/w) S_j, sqrt(wi wj)/w d].
    const Mat pm = (wi / w) * p_[bi] + (wj / w) * p_[bj] + (wi * wj / (w * w)) * d * d.transpose();
    Eigen::LLT<Mat> llt(pm);
    Mat s = llt.matrixL();
    const bool ok = llt.info() == Eigen::Success && s.allFinite() && s.diagonal().minCoeff() > 0;
    if (!ok) {
      Eigen::Matrix<double, 2 * N + 1, N> rows;
      rows.template topRows<N>() = std::sqrt(wi / w) * a.filter.factor().transpose();
      rows.template middleRows<N>(N) = std::sqrt(wj / w) * b.filter.factor().transpose();
      rows.row(2 * N) = (std::sqrt(wi * wj) / w) * d.transpose();
      s = lower_from_qr_fixed<2 * N + 1, N>(rows);
    }
    const double floor = std::max(s.cwiseAbs().maxCoeff(), 1e-300) * 1e-15;
    bool lifted = false;
    for (int k = 0; k < N; ++k) {
      if (s(k, k) < floor) {
        s(k, k) = floor;
        lifted = true;
      }
    }
    a.filter = BasicSquareRootUkf<N>::from_factor(mean, s, params_);
    a.weight = w;
    if (parent_[bi] != parent_[bj]) parent_[bi] = -1;
    live_.erase(std::find(live_.begin(), live_.end(), bj));
    ++merges_;
    if (static_cast<int>(live_.size()) <= cap) break;  // the last merge needs no new costs
    cache(bi, ok && !lifted ? pm : Mat(s * s.transpose()));
    for (const int j : live_) {
      if (j != bi) set_cost(std::min(bi, j), std::max(bi, j));
    }
  }
  for (size_t out = 0; out < live_.size(); ++out) {
    if (static_cast<int>(out) != live_[out]) bank_[out] = std::move(bank_[live_[out]]);
  }
  bank_.erase(bank_.begin() + static_cast<std::ptrdiff_t>(live_.size()), bank_.end());
}

template <int N>
typename BasicGaussianSumFilter<N>::Vec BasicGaussianSumFilter<N>::mean() const {
  if (bank_.size() == 1) return bank_[0].filter.state();
  const auto ref =
      std::max_element(bank_.begin(), bank_.end(),
                       [](const Component& a, const Component& b) { return a.weight < b.weight; });
  const Vec& x0 = ref->filter.state();
  Vec acc = Vec::Zero();
  for (const auto& c : bank_) acc += c.weight * residual<N>(c.filter.state(), x0);
  Vec m = x0 + acc;
  m(2) = wrap_angle(m(2));
  return m;
}

template <int N>
typename BasicGaussianSumFilter<N>::Mat BasicGaussianSumFilter<N>::cov() const {
  Vec m;
  Mat p;
  moments(m, p);
  return p;
}

template <int N>
void BasicGaussianSumFilter<N>::moments(Vec& mean_out, Mat& cov_out) const {
  mean_out = mean();
  if (bank_.size() == 1) {
    cov_out = bank_[0].filter.cov();
    return;
  }
  Mat p = Mat::Zero();
  for (const auto& c : bank_) {
    const Vec d = residual<N>(c.filter.state(), mean_out);
    const Mat& s = c.filter.factor();
    p.noalias() += c.weight * (s * s.transpose());
    p.noalias() += c.weight * (d * d.transpose());
  }
  cov_out = 0.5 * (p + p.transpose());
}

template <int N>
Gaussian2 BasicGaussianSumFilter<N>::position_condensed() const {
  Gaussian2 g;
  g.mean.setZero();
  for (const auto& c : bank_) g.mean += c.weight * c.filter.state().template head<2>();
  double a = 0.0, b = 0.0, e = 0.0;
  for (const auto& c : bank_) {
    const Mat& s = c.filter.factor();  // H P H^T = S00 S00^T
    const double dx = c.filter.state()(0) - g.mean(0), dy = c.filter.state()(1) - g.mean(1);
    a += c.weight * (s(0, 0) * s(0, 0) + dx * dx);
    b += c.weight * (s(1, 0) * s(0, 0) + dx * dy);
    e += c.weight * (s(1, 0) * s(1, 0) + s(1, 1) * s(1, 1) + dy * dy);
  }
  g.cov << a, b, b, e;
  return g;
}

template <int N>
FilterCounters BasicGaussianSumFilter<N>::counters() const {
  return retired_;
}

template class BasicSquareRootUkf<5>;
template class BasicSquareRootUkf<7>;
template class BasicGaussianSumFilter<5>;
template class BasicGaussianSumFilter<7>;

}  // namespace kse
