// SPDX-License-Identifier: Apache-2.0
// Square-root UKF (paper SS III-C; square-root form after Van der Merwe and Wan, "The square-root
// unscented Kalman filter", ICASSP 2001).
#include "kse/sr_ukf.h"

#include <Eigen/Cholesky>
#include <Eigen/Eigenvalues>
#include <Eigen/QR>
#include <algorithm>
#include <cmath>
#include <limits>

#include "detail/filter_internal.h"
#include "detail/mat2.h"
#include "kse/errors.h"

namespace kse {

using detail::all_finite;
using detail::lower_from_qr_fixed;
using detail::residual;

namespace {

constexpr double kLog2Pi = 1.8378770664093454836;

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

void SigmaPointParams::check(int n, const char* name) const {
  KSE_CHECK(std::isfinite(alpha) && alpha > 0.0, name << ".alpha: must be > 0, got " << alpha);
  KSE_CHECK(std::isfinite(beta), name << ".beta: must be finite, got " << beta);
  KSE_CHECK(std::isfinite(kappa) && n + kappa > 0.0,
            name << ".kappa: must satisfy n + kappa > 0 (n = " << n << "), got kappa = " << kappa);
}

template <int N>
void BasicSquareRootUkf<N>::set_weights() {
  constexpr int kN = N;
  const auto& p = params_;
  p.check(kN);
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
  // Non-negative form (docs/design.md): P = sum_{i>=1} W_i D_i D_i^T + (beta - alpha^2) delta
  // delta^T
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
  noise.check();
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
    noise.check();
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
  x_(3) = -x_(3);
  x_(2) = wrap_angle(x_(2) + detail::kPi);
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
MeasurementPrediction BasicSquareRootUkf<N>::predicted_measurement() const {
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

template class BasicSquareRootUkf<5>;
template class BasicSquareRootUkf<7>;

}  // namespace kse
