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

constexpr int kN = 5;
constexpr double kLog2Pi = 1.8378770664093454836;

bool all_finite(const Vec5& x, const Mat5& s) { return x.allFinite() && s.allFinite(); }

// Residual a - b with the angle (index 2) wrapped.
Vec5 residual(const Vec5& a, const Vec5& b) {
  Vec5 d = a - b;
  d(2) = wrap_angle(d(2));
  return d;
}

// Lower-triangular L (diag >= 0) with L L^T = rows^T rows: Householder QR written out for a
// fixed row count (Eigen's HouseholderQR works on dynamic blocks, which dominate at this size);
// Golub & Van Loan, Matrix Computations, alg. 5.1.1 and 5.2.1. Non-finite input falls back to
// Eigen's implementation.
template <int Rows>
Mat5 lower_from_qr_fixed(const Eigen::Matrix<double, Rows, 5>& rows) {
  Eigen::Matrix<double, Rows, 5> a = rows;
  for (int k = 0; k < kN; ++k) {
    double sigma = 0.0;
    for (int i = k + 1; i < Rows; ++i) sigma += a(i, k) * a(i, k);
    const double x0 = a(k, k);
    if (sigma == 0.0) continue;  // column already reduced (its sign is fixed below)
    const double norm = std::sqrt(x0 * x0 + sigma);
    if (!std::isfinite(norm)) {
      Eigen::HouseholderQR<Eigen::Matrix<double, Rows, 5>> qr(rows);
      Mat5 r = qr.matrixQR().template topRows<5>().template triangularView<Eigen::Upper>();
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
  Mat5 r = a.template topRows<5>().template triangularView<Eigen::Upper>();
  for (int k = 0; k < kN; ++k) {
    if (r(k, k) < 0.0) r.row(k) = -r.row(k);
  }
  return r.transpose();
}

}  // namespace

namespace detail {

bool rank1_inplace(Mat5& out, Vec5& x, double sign);

bool chol_rank1(Mat5& L, Vec5 x, double sign) {
  // Classic rank-one Cholesky modification, column by column. A downdate works on a copy so that
  // a failure leaves L unchanged; an update can only fail on non-finite input.
  if (sign > 0.0) return rank1_inplace(L, x, 1.0);
  Mat5 out = L;
  if (!rank1_inplace(out, x, -1.0)) return false;
  L = out;
  return true;
}

bool rank1_inplace(Mat5& out, Vec5& x, double sign) {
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

Mat5 lower_from_qr(const Eigen::Ref<const Eigen::Matrix<double, Eigen::Dynamic, 5>>& rows) {
  // rows (m x 5), m >= 5: returns lower-triangular L with L L^T = rows^T rows, diag >= 0.
  Eigen::HouseholderQR<Eigen::Matrix<double, Eigen::Dynamic, 5, 0, 32, 5>> qr(rows);
  Mat5 r = qr.matrixQR().topRows<5>().triangularView<Eigen::Upper>();
  for (int k = 0; k < kN; ++k) {
    if (r(k, k) < 0.0) r.row(k) = -r.row(k);
  }
  return r.transpose();
}

Mat5 factor_psd(const Mat5& p) {
  // Cholesky when possible; otherwise eigenvalues clamped to a small positive floor.
  const Mat5 sym = 0.5 * (p + p.transpose());
  Eigen::LLT<Mat5> llt(sym);
  if (llt.info() == Eigen::Success && llt.matrixL().toDenseMatrix().diagonal().minCoeff() > 0.0) {
    return llt.matrixL();
  }
  Eigen::SelfAdjointEigenSolver<Mat5> es(sym);
  Vec5 ev = es.eigenvalues();
  const double floor = std::max(ev.cwiseAbs().maxCoeff(), 1e-300) * 1e-14;
  for (int i = 0; i < kN; ++i) ev(i) = std::max(ev(i), floor);
  const Mat5 a = es.eigenvectors() * ev.cwiseSqrt().asDiagonal();  // A A^T = repaired P
  return lower_from_qr(a.transpose());
}

}  // namespace detail

FilterCounters& FilterCounters::operator+=(const FilterCounters& o) {
  posterior_repairs += o.posterior_repairs;
  predict_recoveries += o.predict_recoveries;
  numerical_resets += o.numerical_resets;
  return *this;
}

// ---- SquareRootUkf ----------------------------------------------------------------------------

void SquareRootUkf::set_weights() {
  const auto& p = params_;
  KSE_CHECK(std::isfinite(p.alpha) && p.alpha > 0.0,
            "sigma_points.alpha: must be > 0, got " << p.alpha);
  KSE_CHECK(std::isfinite(p.beta), "sigma_points.beta: must be finite, got " << p.beta);
  KSE_CHECK(std::isfinite(p.kappa) && kN + p.kappa > 0.0,
            "sigma_points.kappa: n + kappa must be > 0 (n = 5), got kappa = " << p.kappa);
  const double lambda = p.alpha * p.alpha * (kN + p.kappa) - kN;
  gamma_ = std::sqrt(kN + lambda);
  w0m_ = lambda / (kN + lambda);
  wi_ = 1.0 / (2.0 * (kN + lambda));
  w0c_extra_ = p.beta - p.alpha * p.alpha;
}

SquareRootUkf::SquareRootUkf(const Vec5& state, const Mat5& cov, const SigmaPointParams& params)
    : params_(params) {
  set_weights();
  KSE_CHECK(state.allFinite(), "state: must be finite");
  KSE_CHECK(cov.allFinite(), "cov: must be finite");
  KSE_CHECK((cov - cov.transpose()).cwiseAbs().maxCoeff() <=
                1e-9 * std::max(1.0, cov.cwiseAbs().maxCoeff()),
            "cov: must be symmetric");
  Eigen::LLT<Mat5> llt(cov);
  KSE_CHECK(llt.info() == Eigen::Success, "cov: must be positive definite");
  s_ = llt.matrixL();
  KSE_CHECK(s_.diagonal().minCoeff() > 0.0 && s_.allFinite(), "cov: must be positive definite");
  x_ = state;
  x_(2) = wrap_angle(x_(2));
}

SquareRootUkf SquareRootUkf::from_factor(const Vec5& state, const Mat5& factor,
                                         const SigmaPointParams& params) {
  SquareRootUkf f;
  f.params_ = params;
  f.set_weights();
  f.x_ = state;
  f.x_(2) = wrap_angle(f.x_(2));
  f.s_ = factor.triangularView<Eigen::Lower>();
  return f;
}

template <class F>
void SquareRootUkf::predict_impl(const F& f, const Eigen::Ref<const Eigen::MatrixXd>& sqrt_q) {
  const int m = static_cast<int>(sqrt_q.cols());
  // Sigma points chi_0 = x, chi_{i} = x + gamma S_i, chi_{i+n} = x - gamma S_i; propagate.
  const Vec5 y0 = f(x_);
  Eigen::Matrix<double, 5, 2 * kN> d;  // residuals Y_i - Y_0, i >= 1
  for (int i = 0; i < kN; ++i) {
    d.col(i) = residual(f(x_ + gamma_ * s_.col(i)), y0);
    d.col(i + kN) = residual(f(x_ - gamma_ * s_.col(i)), y0);
  }
  // Mean: ybar = Y_0 + sum_{i>=1} W_i (Y_i - Y_0) (sum of weights is 1).
  const Vec5 delta = wi_ * d.rowwise().sum();
  // Non-negative form (DESIGN.md): P = sum_{i>=1} W_i D_i D_i^T + (beta - alpha^2) delta delta^T
  // + Q, exact for any beta; QR of the positive part, then a rank-one update or downdate.
  Mat5 s_new;
  if (m == 2) {  // CTRV: fixed-size QR
    Eigen::Matrix<double, 2 * kN + 2, 5> rows;
    rows.topRows<2 * kN>() = std::sqrt(wi_) * d.transpose();
    rows.bottomRows<2>() = sqrt_q.transpose();
    s_new = lower_from_qr_fixed(rows);
  } else {
    Eigen::Matrix<double, Eigen::Dynamic, 5, 0, 32, 5> rows(2 * kN + m, 5);
    rows.topRows(2 * kN) = std::sqrt(wi_) * d.transpose();
    rows.bottomRows(m) = sqrt_q.transpose();
    s_new = detail::lower_from_qr(rows);
  }
  if (w0c_extra_ != 0.0) {
    const Vec5 u = std::sqrt(std::abs(w0c_extra_)) * delta;
    if (!detail::chol_rank1(s_new, u, w0c_extra_ > 0.0 ? 1.0 : -1.0)) {
      // Recovery: form P explicitly, clamp its spectrum and refactor (counted).
      ++counters_.predict_recoveries;
      s_new =
          detail::factor_psd(s_new * s_new.transpose() + w0c_extra_ * delta * delta.transpose());
    }
  }
  Vec5 x_new = y0 + delta;
  x_new(2) = wrap_angle(x_new(2));
  if (!all_finite(x_new, s_new)) {
    ++counters_.numerical_resets;
    return;
  }
  x_ = x_new;
  s_ = s_new;
}

void SquareRootUkf::predict(double dt, const CtrvNoise& noise) {
  KSE_CHECK(std::isfinite(dt) && dt > 0.0, "dt: must be > 0, got " << dt);
  const Eigen::Matrix<double, 5, 2> g = ctrv_noise_factor(x_(2), dt, noise);
  const double tau = noise.yaw_rate_tau;
  predict_impl([dt, tau](const Vec5& s) { return ctrv_transition(s, dt, tau); }, g);
}

bool SquareRootUkf::canonicalize_speed() {
  if (!(x_(3) < 0.0)) return false;
  constexpr double kPi = 3.14159265358979323846;
  x_(3) = -x_(3);
  x_(2) = wrap_angle(x_(2) + kPi);
  // S' = J S D with D = J: row 3 and column 3 negated (s33 keeps its sign), still lower.
  s_.row(3) *= -1.0;
  s_.col(3) *= -1.0;
  return true;
}

void SquareRootUkf::predict(const std::function<Vec5(const Vec5&)>& f,
                            const Eigen::Ref<const Eigen::MatrixXd>& sqrt_q) {
  KSE_CHECK(
      sqrt_q.rows() == kN && sqrt_q.cols() >= 1 && sqrt_q.cols() <= kN,
      "sqrt_q: must be 5 x m with 1 <= m <= 5, got " << sqrt_q.rows() << " x " << sqrt_q.cols());
  KSE_CHECK(sqrt_q.allFinite(), "sqrt_q: must be finite");
  predict_impl(f, sqrt_q);
}

Mat5 SquareRootUkf::cov() const {
  const Mat5 p = s_ * s_.transpose();
  return 0.5 * (p + p.transpose());
}

MeasurementPrediction SquareRootUkf::predict_measurement() const {
  // h(s) = (x, y) is linear: the sigma-point statistics (points redrawn from the predicted
  // factor) equal H x and H S S^T H^T exactly, and H S = [S_00 0] for lower-triangular S.
  MeasurementPrediction mp;
  mp.mean = x_.head<2>();
  const Mat2 s00 = s_.topLeftCorner<2, 2>();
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
UpdateInfo innovation_moments(const Vec5& x, const Mat5& s, const Vec2& z, const Mat2& R) {
  check_noise(R);
  KSE_CHECK(z.allFinite(), "z: must be finite");
  UpdateInfo info;
  const Mat2 s00 = s.topLeftCorner<2, 2>();
  info.innovation = z - x.head<2>();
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

UpdateInfo SquareRootUkf::innovation(const Vec2& z, const Mat2& R) const {
  UpdateInfo info = innovation_moments(x_, s_, z, R);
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

UpdateInfo SquareRootUkf::update(const Vec2& z, const Mat2& R) {
  UpdateInfo info = innovation_moments(x_, s_, z, R);
  const Mat2 s00 = s_.topLeftCorner<2, 2>();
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
  Eigen::Matrix<double, 7, 4> m = Eigen::Matrix<double, 7, 4>::Zero();
  m.block<2, 2>(0, 0) = lr;
  m.block<2, 2>(0, 2) = s00;
  m.block<5, 2>(2, 2) = s_.leftCols<2>();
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
  Vec5 x_new = x_ + m.block<5, 2>(2, 0) * w;
  x_new(2) = wrap_angle(x_new(2));
  Mat5 s_new = s_;
  s_new.leftCols<2>() = m.block<5, 2>(2, 2);
  if (s_new(1, 1) < 0.0) s_new.col(1) = -s_new.col(1);
  // A zero pivot (an exactly singular posterior, e.g. a prior with no spread in x) is lifted to
  // keep the factor SPD (counted).
  const double floor = std::max(s_new.cwiseAbs().maxCoeff(), 1e-300) * 1e-15;
  if (s_new(0, 0) < floor || s_new(1, 1) < floor) {
    ++counters_.posterior_repairs;
    s_new(0, 0) = std::max(s_new(0, 0), floor);
    s_new(1, 1) = std::max(s_new(1, 1), floor);
  }
  if (!(l00 > 0.0 && l11 > 0.0) || !all_finite(x_new, s_new) || !std::isfinite(info.nis)) {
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
double log_det_factor(const Mat5& s) {
  const double prod = s.diagonal().prod();
  if (prod > 1e-280 && prod < 1e280) return 2.0 * std::log(prod);
  return 2.0 * s.diagonal().array().log().sum();
}

}  // namespace

GaussianSumFilter::GaussianSumFilter(const Vec5& state, const Mat5& cov,
                                     const SigmaPointParams& params, const GsfOptions& options)
    : params_(params), options_(options) {
  check_gsf_options(options);
  bank_.push_back(GsfComponent{1.0, SquareRootUkf(state, cov, params)});
}

void GaussianSumFilter::predict(double dt, const CtrvNoise& noise) {
  for (auto& c : bank_) {
    const FilterCounters before = c.filter.counters();
    c.filter.predict(dt, noise);
    add_delta(retired_, c.filter.counters(), before);
  }
}

int GaussianSumFilter::canonicalize_speed() {
  int flipped = 0;
  for (auto& c : bank_) flipped += c.filter.canonicalize_speed() ? 1 : 0;
  return flipped;
}

Gmm2 GaussianSumFilter::predicted_measurement() const {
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

double GaussianSumFilter::update(const Vec2& z, const Gmm2& noise) {
  return update_impl(z, noise.weights(), &noise.means(), noise.covs());
}

double GaussianSumFilter::update(const Vec2& z, const std::vector<double>& weights,
                                 const std::vector<Mat2>& covs) {
  KSE_CHECK(weights.size() == covs.size() && !weights.empty(),
            "noise: weights and covs must be non-empty and of equal size");
  return update_impl(z, weights, nullptr, covs);
}

double GaussianSumFilter::update_impl(const Vec2& z, const std::vector<double>& weights,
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
    const GsfComponent& c = bank_[ci];
    const double log_wc = std::log(c.weight);
    for (int k = 0; k < kn; ++k) {
      const double wk = weights[k];
      if (!(wk > 0.0)) continue;
      GsfComponent cand = c;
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

void GaussianSumFilter::reduce() {
  // 1. Prune: drop normalised weights below prune_weight (the heaviest always survives).
  const auto heaviest = std::max_element(
      bank_.begin(), bank_.end(),
      [](const GsfComponent& a, const GsfComponent& b) { return a.weight < b.weight; });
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

void GaussianSumFilter::merge_to_cap(int n, int cap) {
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
  auto cache = [&](int i, const Mat5& p) {
    const Mat5& s = bank_[i].filter.factor();
    p_[i] = p;
    ld_[i] = log_det_factor(s);
    ld2_[i] = 2.0 * std::log(s(0, 0) * s(1, 1));
  };
  for (int i = 0; i < n; ++i) {
    const Mat5& s = bank_[i].filter.factor();
    cache(i, s * s.transpose());
  }
  const bool salmond = options_.merge == MergeCriterion::kSalmond;
  Mat5 l_tot = Mat5::Identity();
  if (salmond) {  // the bank covariance is invariant under moment-matching merges
    Eigen::LLT<Mat5> llt(cov());
    if (llt.info() == Eigen::Success) l_tot = llt.matrixL();
  }
  constexpr double kPi = 3.14159265358979323846;
  const double neg_inf = -std::numeric_limits<double>::infinity();
  // Exact cost of the pair (5-D Runnalls, or Salmond).
  auto full_cost = [&](int i, int j) {
    const double wi = bank_[i].weight, wj = bank_[j].weight, w = wi + wj;
    const Vec5 d = residual(bank_[i].filter.state(), bank_[j].filter.state());
    if (salmond) {
      return (wi * wj / w) * l_tot.triangularView<Eigen::Lower>().solve(d).squaredNorm();
    }
    const double a = wi / w, b = wj / w, ab = a * b;
    const Mat5& pi = p_[i];
    const Mat5& pj = p_[j];
    double m[kN][kN];
    for (int col = 0; col < kN; ++col) {
      for (int r = col; r < kN; ++r)
        m[r][col] = a * pi(r, col) + b * pj(r, col) + ab * d(r) * d(col);
    }
    const double ldij = log_det_spd_lower(m);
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
    const Vec5& xi = bank_[i].filter.state();
    const Vec5& xj = bank_[j].filter.state();
    const double dx = xi(0) - xj(0), dy = xi(1) - xj(1);
    const Mat5& pi = p_[i];
    const Mat5& pj = p_[j];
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
    GsfComponent& a = bank_[bi];
    const GsfComponent& b = bank_[bj];
    const double wi = a.weight, wj = b.weight, w = wi + wj;
    const Vec5 d = residual(a.filter.state(), b.filter.state());
    Vec5 mean = a.filter.state() - (wj / w) * d;
    mean(2) = wrap_angle(mean(2));
    // The merged component is new: its factor is the Cholesky factor of its moment-matched
    // covariance (wi P_i + wj P_j) / w + (wi wj / w^2) d d^T; if that fails numerically, a QR
    // of the stacked factors [sqrt(wi/w) S_i, sqrt(wj/w) S_j, sqrt(wi wj)/w d].
    const Mat5 pm = (wi / w) * p_[bi] + (wj / w) * p_[bj] + (wi * wj / (w * w)) * d * d.transpose();
    Eigen::LLT<Mat5> llt(pm);
    Mat5 s = llt.matrixL();
    const bool ok = llt.info() == Eigen::Success && s.allFinite() && s.diagonal().minCoeff() > 0;
    if (!ok) {
      Eigen::Matrix<double, 11, 5> rows;
      rows.topRows<5>() = std::sqrt(wi / w) * a.filter.factor().transpose();
      rows.middleRows<5>(5) = std::sqrt(wj / w) * b.filter.factor().transpose();
      rows.row(10) = (std::sqrt(wi * wj) / w) * d.transpose();
      s = lower_from_qr_fixed(rows);
    }
    const double floor = std::max(s.cwiseAbs().maxCoeff(), 1e-300) * 1e-15;
    bool lifted = false;
    for (int k = 0; k < kN; ++k) {
      if (s(k, k) < floor) {
        s(k, k) = floor;
        lifted = true;
      }
    }
    a.filter.x_ = mean;
    a.filter.s_ = s;
    a.weight = w;
    if (parent_[bi] != parent_[bj]) parent_[bi] = -1;
    live_.erase(std::find(live_.begin(), live_.end(), bj));
    ++merges_;
    if (static_cast<int>(live_.size()) <= cap) break;  // the last merge needs no new costs
    cache(bi, ok && !lifted ? pm : Mat5(s * s.transpose()));
    for (const int j : live_) {
      if (j != bi) set_cost(std::min(bi, j), std::max(bi, j));
    }
  }
  for (size_t out = 0; out < live_.size(); ++out) {
    if (static_cast<int>(out) != live_[out]) bank_[out] = std::move(bank_[live_[out]]);
  }
  bank_.erase(bank_.begin() + static_cast<std::ptrdiff_t>(live_.size()), bank_.end());
}

Vec5 GaussianSumFilter::mean() const {
  if (bank_.size() == 1) return bank_[0].filter.state();
  const auto ref = std::max_element(
      bank_.begin(), bank_.end(),
      [](const GsfComponent& a, const GsfComponent& b) { return a.weight < b.weight; });
  const Vec5& x0 = ref->filter.state();
  Vec5 acc = Vec5::Zero();
  for (const auto& c : bank_) acc += c.weight * residual(c.filter.state(), x0);
  Vec5 m = x0 + acc;
  m(2) = wrap_angle(m(2));
  return m;
}

Mat5 GaussianSumFilter::cov() const {
  Vec5 m;
  Mat5 p;
  moments(m, p);
  return p;
}

void GaussianSumFilter::moments(Vec5& mean_out, Mat5& cov_out) const {
  mean_out = mean();
  if (bank_.size() == 1) {
    cov_out = bank_[0].filter.cov();
    return;
  }
  Mat5 p = Mat5::Zero();
  for (const auto& c : bank_) {
    const Vec5 d = residual(c.filter.state(), mean_out);
    const Mat5& s = c.filter.factor();
    p.noalias() += c.weight * (s * s.transpose());
    p.noalias() += c.weight * (d * d.transpose());
  }
  cov_out = 0.5 * (p + p.transpose());
}

Gaussian2 GaussianSumFilter::position_condensed() const {
  Gaussian2 g;
  g.mean.setZero();
  for (const auto& c : bank_) g.mean += c.weight * c.filter.state().head<2>();
  double a = 0.0, b = 0.0, e = 0.0;
  for (const auto& c : bank_) {
    const Mat5& s = c.filter.factor();  // H P H^T = S00 S00^T
    const double dx = c.filter.state()(0) - g.mean(0), dy = c.filter.state()(1) - g.mean(1);
    a += c.weight * (s(0, 0) * s(0, 0) + dx * dx);
    b += c.weight * (s(1, 0) * s(0, 0) + dx * dy);
    e += c.weight * (s(1, 0) * s(1, 0) + s(1, 1) * s(1, 1) + dy * dy);
  }
  g.cov << a, b, b, e;
  return g;
}

FilterCounters GaussianSumFilter::counters() const { return retired_; }

}  // namespace kse
