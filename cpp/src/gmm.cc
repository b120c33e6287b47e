// SPDX-License-Identifier: Apache-2.0
// Gaussian mixtures, their marginals and thresholds (eqs. 4, 8-9, 12-15), chi2 helpers.
#include "kse/gmm.h"

#include <Eigen/Cholesky>
#include <Eigen/LU>
#include <algorithm>
#include <cmath>
#include <cstddef>
#include <limits>
#include <random>
#include <string>
#include <utility>

#include "detail/gmm_internal.h"
#include "detail/mat2.h"
#include "kse/errors.h"

namespace kse {
namespace {

constexpr double kInf = std::numeric_limits<double>::infinity();
constexpr double kSqrt1_2 = 0.70710678118654752440;  // 1/sqrt(2)
constexpr double kSqrt2Pi = 2.50662827463100050242;  // sqrt(2 pi)
constexpr double kLog2Pi = 1.83787706640934548356;   // ln(2 pi)
using detail::kPi;

// ---- weights / covariance validation -----------------------------------------------------------

// Validates a weight vector given as a pointer + stride; `what` prefixes the message.
template <typename Get>
void check_weights(int k, Get w, const std::string& what) {
  KSE_CHECK(k >= 1, what << ": need at least one component, got " << k);
  double sum = 0.0;
  for (int i = 0; i < k; ++i) {
    const double wi = w(i);
    KSE_CHECK(std::isfinite(wi), what << ": weights must be finite, got w[" << i << "] = " << wi);
    KSE_CHECK(wi >= 0.0, what << ": weights must be >= 0, got w[" << i << "] = " << wi);
    sum += wi;
  }
  KSE_CHECK(std::abs(sum - 1.0) <= kWeightSumTol,
            what << ": weights must sum to 1 (within " << kWeightSumTol << "), got " << sum);
}

bool finite2(const Mat2& m) { return m.allFinite(); }

// True if the 2x2 matrix is symmetric (relative 1e-9) and positive definite.
bool spd2(const Mat2& c) {
  if (!finite2(c)) return false;
  const double scale = std::max(std::abs(c(0, 0)), std::abs(c(1, 1)));
  if (!(c(0, 0) > 0.0 && c(1, 1) > 0.0)) return false;
  if (std::abs(c(0, 1) - c(1, 0)) > 1e-9 * scale) return false;
  const double off = 0.5 * (c(0, 1) + c(1, 0));
  return c(0, 0) * c(1, 1) - off * off > 0.0;
}

void check_cov(const Mat2& c, const std::string& what) {
  KSE_CHECK(finite2(c), what << ": must be finite, got [[" << c(0, 0) << ", " << c(0, 1) << "], ["
                             << c(1, 0) << ", " << c(1, 1) << "]]");
  KSE_CHECK(spd2(c), what << ": must be symmetric positive definite, got [[" << c(0, 0) << ", "
                          << c(0, 1) << "], [" << c(1, 0) << ", " << c(1, 1) << "]]");
  // Variances beyond kSigmaMax^2 make the determinant overflow (every density would be 0).
  constexpr double kVarMax = detail::kSigmaMax * detail::kSigmaMax;
  KSE_CHECK(c(0, 0) <= kVarMax && c(1, 1) <= kVarMax,
            what << ": variances must be <= " << kVarMax << " m^2, got [[" << c(0, 0) << ", "
                 << c(0, 1) << "], [" << c(1, 0) << ", " << c(1, 1) << "]]");
}

Mat2 symmetrized(const Mat2& c) {
  Mat2 s = c;
  s(0, 1) = s(1, 0) = 0.5 * (c(0, 1) + c(1, 0));
  return s;
}

using detail::cov_from_row;

std::string row_name(const char* arg, Eigen::Index i) {
  std::ostringstream os;
  os << arg << "[" << i << "]";
  return os.str();
}

// ---- normal distribution
// -------------------------------------------------------------------------

// Upper tail Q(z) = P(Z > z) of the standard normal, accurate far into the tail.
inline double norm_sf(double z) { return 0.5 * std::erfc(z * kSqrt1_2); }

// First guess of Phi^-1(p): the rational approximation of P. J. Acklam, "An algorithm for
// computing the inverse normal cumulative distribution function" (2003; relative error
// < 1.15e-9), central region |p - 0.5| <= 0.47575 and two tail regions in q = sqrt(-2 ln p).
double acklam_quantile(double p) {
  static constexpr double a[6] = {-3.969683028665376e+01, 2.209460984245205e+02,
                                  -2.759285104469687e+02, 1.383577518672690e+02,
                                  -3.066479806614716e+01, 2.506628277459239e+00};
  static constexpr double b[5] = {-5.447609879822406e+01, 1.615858368580409e+02,
                                  -1.556989798598866e+02, 6.680131188771972e+01,
                                  -1.328068155288572e+01};
  static constexpr double c[6] = {-7.784894002430293e-03, -3.223964580411365e-01,
                                  -2.400758277161838e+00, -2.549732539343734e+00,
                                  4.374664141464968e+00,  2.938163982698783e+00};
  static constexpr double d[4] = {7.784695709041462e-03, 3.224671290700398e-01,
                                  2.445134137142996e+00, 3.754408661907416e+00};
  constexpr double p_low = 0.02425;
  if (p < p_low) {
    const double q = std::sqrt(-2.0 * std::log(p));
    return (((((c[0] * q + c[1]) * q + c[2]) * q + c[3]) * q + c[4]) * q + c[5]) /
           ((((d[0] * q + d[1]) * q + d[2]) * q + d[3]) * q + 1.0);
  }
  if (p > 1.0 - p_low) {
    const double q = std::sqrt(-2.0 * std::log1p(-p));
    return -(((((c[0] * q + c[1]) * q + c[2]) * q + c[3]) * q + c[4]) * q + c[5]) /
           ((((d[0] * q + d[1]) * q + d[2]) * q + d[3]) * q + 1.0);
  }
  const double q = p - 0.5;
  const double r = q * q;
  return (((((a[0] * r + a[1]) * r + a[2]) * r + a[3]) * r + a[4]) * r + a[5]) * q /
         (((((b[0] * r + b[1]) * r + b[2]) * r + b[3]) * r + b[4]) * r + 1.0);
}

// log Phi(z) for z <= -30 from the asymptotic series of Mills' ratio,
// Phi(z) = phi(z) / x (1 - 1/x^2 + 3/x^4 - 15/x^6 + ...), x = -z (Abramowitz & Stegun 26.2.12);
// seven terms leave a relative error below 1e-16 for x >= 30.
double log_lower_tail(double z) {
  const double x = -z, r = 1.0 / (x * x);
  const double series =
      1.0 + r * (-1.0 + r * (3.0 + r * (-15.0 + r * (105.0 + r * (-945.0 + r * 10395.0)))));
  return -0.5 * x * x - std::log(x * kSqrt2Pi) + std::log(series);
}

// Phi^-1(p) for p <= 0.5 (z <= 0), refined on the lower tail Phi(z) = Q(-z) so that tiny p keep
// full relative accuracy. Halley's method on Phi(z) - p (cubic convergence from the 1e-9 guess).
double lower_quantile(double p) {
  double z = acklam_quantile(p);
  if (p < std::numeric_limits<double>::min()) {
    // Denormal p: Phi(z) itself would be a denormal with few significant bits, so Newton runs
    // on log Phi(z) - log p, whose derivative phi / Phi stays of order |z|.
    const double log_p = std::log(p);
    for (int it = 0; it < 6; ++it) {
      const double lphi = log_lower_tail(z);
      const double slope = std::exp(-0.5 * z * z - std::log(kSqrt2Pi) - lphi);
      const double step = (lphi - log_p) / slope;
      z -= step;
      if (std::abs(step) <= 1e-16 * std::abs(z)) break;
    }
    return z;
  }
  for (int it = 0; it < 3; ++it) {
    const double e = norm_sf(-z) - p;
    const double u = e * kSqrt2Pi * std::exp(0.5 * z * z);  // e / phi(z)
    const double step = u / (1.0 + 0.5 * z * u);
    z -= step;
    if (std::abs(step) <= 1e-17 * std::abs(z)) break;
  }
  return z;
}

// ---- 1-D mixture tail threshold (eq. 14)
// ---------------------------------------------------------

// Weights below kNegligible * tail do not shape the bracket (their mass still enters sf).
constexpr double kNegligible = 1e-17;

// Solves sf(x) = tail for the mixture (w, m, s) of size k; z_tail = Phi^-1(1 - tail).
// g(x) = ln sf(x) - ln tail is solved by Halley's method (cubic convergence; g' and g'' come
// from the same exp/erfc terms) inside the bracket [min_k q_k, max_k q_k] of the per-component
// quantiles q_k = m_k + s_k z_tail: sf is a weighted mean of the component sfs, so sf >= tail at
// the smallest and <= tail at the largest. Steps that leave the bracket fall back to Newton,
// then to bisection. Start: the largest single-component lower bound m_k + s_k z(tail / w_k).
template <typename W, typename M, typename S>
double solve_tail(int k, W w, M m, S s, double tail, double z_tail) {
  double lo = kInf, hi = -kInf, s_min = kInf;
  double x = -kInf;
  for (int i = 0; i < k; ++i) {
    if (w(i) <= kNegligible * tail) continue;
    const double q = m(i) + s(i) * z_tail;
    lo = std::min(lo, q);
    hi = std::max(hi, q);
    s_min = std::min(s_min, s(i));
    // root >= m + s Phi^-1(1 - tail/w) since sf >= w sf_i (only when tail < w).
    if (w(i) > tail) x = std::max(x, m(i) - s(i) * acklam_quantile(tail / w(i)));
  }
  // Pad the bracket against rounding in z_tail and the dropped weights (<= 1e-17 tail each).
  const double pad = 1e-9 * (std::abs(lo) + std::abs(hi) + s_min);
  lo -= pad;
  hi += pad;
  if (!(x > lo && x < hi)) x = 0.5 * (lo + hi);
  const double log_tail = std::log(tail);
  const double tol_abs = 1e-15 * s_min;
  double dx_old = hi - lo, dx = dx_old;
  for (int it = 0; it < 300; ++it) {
    double sf = 0.0, pdf = 0.0, dpdf = 0.0;  // pdf and pdf' without the 1/sqrt(2 pi) factor
    for (int i = 0; i < k; ++i) {
      if (w(i) == 0.0) continue;
      const double z = (x - m(i)) / s(i);
      const double phi = w(i) * std::exp(-0.5 * z * z) / s(i);
      sf += w(i) * norm_sf(z);
      pdf += phi;
      dpdf -= phi * z / s(i);
    }
    const double g = sf > 0.0 ? std::log(sf) - log_tail : -kInf;
    if (g == 0.0) return x;
    if (g > 0.0) {
      lo = x;
    } else {
      hi = x;
    }
    const double scale = std::abs(x) + s_min;
    if (hi - lo <= 2e-16 * scale) return 0.5 * (lo + hi);
    const double h = pdf / (kSqrt2Pi * sf);               // hazard: g' = -h
    const double g2 = -(dpdf / (kSqrt2Pi * sf) + h * h);  // g''
    const double curv = std::abs(g2) / h;                 // |g'' / g'|
    // Halley (x - 2 g g' / (2 g'^2 - g g'')) while its correction to Newton is moderate.
    const bool halley = std::abs(g * g2) <= h * h;
    double step = halley ? 2.0 * g * h / (2.0 * h * h - g * g2) : g / h;
    const double xn = x + step;
    // rtsafe rule: bisect when the step leaves the bracket or does not shrink fast enough.
    if (!std::isfinite(step) || !(xn > lo && xn < hi) || std::abs(2.0 * step) > std::abs(dx_old)) {
      dx_old = dx;
      dx = 0.5 * (hi - lo);
      x = lo + dx;
      continue;
    }
    dx_old = dx;
    dx = step;
    // Remaining error after this step: ~ (curv + 1/s)^2 |step|^3 (Halley), curv step^2 (Newton).
    const double ad = std::abs(step);
    const double err = halley ? (curv + 1.0 / s_min) * (curv + 1.0 / s_min) * ad * ad * ad
                              : (curv + 1.0 / s_min) * ad * ad;
    x = xn;
    if (err <= 1e-16 * scale || ad <= 1e-16 * scale + tol_abs * 1e-1) return x;
  }
  return x;
}

// Phi^-1(1 - tail) for 0 < tail < 0.5, checked.
double upper_z(double tail) {
  KSE_CHECK(std::isfinite(tail) && tail > 0.0 && tail < 0.5,
            "tail: must satisfy 0 < tail < 0.5, got " << tail);
  return -lower_quantile(tail);
}

// ---- chi2 / regularized incomplete gamma
// ---------------------------------------------------------

// Regularized lower and upper incomplete gamma P(a, x), Q(a, x) for a > 0, x >= 0: the power
// series for x < a + 1 and the continued fraction (modified Lentz) otherwise (Abramowitz &
// Stegun 6.5.29 and 6.5.31). Returns the pair (P, Q), each to ~1e-15 relative.
std::pair<double, double> reg_gamma(double a, double x) {
  if (x <= 0.0) return {0.0, 1.0};
  if (std::isinf(x)) return {1.0, 0.0};
  const double log_front = a * std::log(x) - x - std::lgamma(a);
  if (x < a + 1.0) {
    double term = 1.0 / a, sum = term;
    for (int n = 1; n < 100000; ++n) {
      term *= x / (a + n);
      sum += term;
      if (std::abs(term) < std::abs(sum) * 1e-17) break;
    }
    const double p = sum * std::exp(log_front);
    return {p, 1.0 - p};
  }
  constexpr double tiny = 1e-300;
  double b = x + 1.0 - a, c = 1.0 / tiny, d = 1.0 / b, h = d;
  for (int n = 1; n < 100000; ++n) {
    const double an = -n * (n - a);
    b += 2.0;
    d = an * d + b;
    if (std::abs(d) < tiny) d = tiny;
    c = b + an / c;
    if (std::abs(c) < tiny) c = tiny;
    d = 1.0 / d;
    const double delta = d * c;
    h *= delta;
    if (std::abs(delta - 1.0) < 1e-16) break;
  }
  const double q = std::exp(log_front) * h;
  return {1.0 - q, q};
}

double chi2_logpdf(double x, int nu) {
  const double a = 0.5 * nu;
  return (a - 1.0) * std::log(x) - 0.5 * x - a * std::log(2.0) - std::lgamma(a);
}

void check_level(double level) {
  KSE_CHECK(std::isfinite(level) && level >= 0.0 && level < 1.0,
            "reject_level: must satisfy 0 <= reject_level < 1, got " << level);
}

// chi2_2 gate threshold at rejection level 1 - alpha (infinite for level 0: never reject).
double gate_threshold(double level) { return level == 0.0 ? kInf : chi2_quantile(1.0 - level, 2); }

using detail::mahalanobis2;

}  // namespace

namespace detail {

void check_covariance(const Mat2& c, const std::string& what) { check_cov(c, what); }

}  // namespace detail

// ---- Gmm1
// ----------------------------------------------------------------------------------------

Gmm1::Gmm1(std::vector<double> weights, std::vector<double> means, std::vector<double> sigmas)
    : weights_(std::move(weights)), means_(std::move(means)), sigmas_(std::move(sigmas)) {
  const int k = static_cast<int>(weights_.size());
  KSE_CHECK(means_.size() == weights_.size() && sigmas_.size() == weights_.size(),
            "weights, means, sigmas: sizes must agree, got "
                << weights_.size() << ", " << means_.size() << ", " << sigmas_.size());
  check_weights(
      k, [&](int i) { return weights_[i]; }, "weights");
  for (int i = 0; i < k; ++i) {
    KSE_CHECK(std::isfinite(means_[i]),
              "means: must be finite, got means[" << i << "] = " << means_[i]);
    KSE_CHECK(std::isfinite(sigmas_[i]) && sigmas_[i] > 0.0,
              "sigmas: must be finite and > 0, got sigmas[" << i << "] = " << sigmas_[i]);
  }
}

double Gmm1::pdf(double x) const {
  KSE_CHECK(!std::isnan(x), "x: must not be NaN");
  double p = 0.0;
  for (int i = 0; i < size(); ++i) {
    const double z = (x - means_[i]) / sigmas_[i];
    p += weights_[i] * std::exp(-0.5 * z * z) / (kSqrt2Pi * sigmas_[i]);
  }
  return p;
}

double Gmm1::cdf(double x) const {
  KSE_CHECK(!std::isnan(x), "x: must not be NaN");
  double c = 0.0;
  for (int i = 0; i < size(); ++i) c += weights_[i] * norm_sf((means_[i] - x) / sigmas_[i]);
  return std::min(c, 1.0);
}

double Gmm1::sf(double x) const {
  KSE_CHECK(!std::isnan(x), "x: must not be NaN");
  double c = 0.0;
  for (int i = 0; i < size(); ++i) c += weights_[i] * norm_sf((x - means_[i]) / sigmas_[i]);
  return std::min(c, 1.0);
}

double Gmm1::mean() const {
  double m = 0.0;
  for (int i = 0; i < size(); ++i) m += weights_[i] * means_[i];
  return m;
}

double Gmm1::variance() const {
  const double mu = mean();
  double v = 0.0;
  for (int i = 0; i < size(); ++i) {
    const double dm = means_[i] - mu;
    v += weights_[i] * (sigmas_[i] * sigmas_[i] + dm * dm);
  }
  return v;
}

double tail_threshold(const Gmm1& p, double tail) {
  const double z = upper_z(tail);
  const auto& w = p.weights();
  const auto& m = p.means();
  const auto& s = p.sigmas();
  return solve_tail(
      p.size(), [&](int i) { return w[i]; }, [&](int i) { return m[i]; },
      [&](int i) { return s[i]; }, tail, z);
}

double normal_quantile(double p) {
  KSE_CHECK(std::isfinite(p) && p > 0.0 && p < 1.0, "p: must satisfy 0 < p < 1, got " << p);
  return p <= 0.5 ? lower_quantile(p) : -lower_quantile(1.0 - p);
}

// ---- Gmm2
// ----------------------------------------------------------------------------------------

Gmm2::Gmm2(std::vector<double> weights, std::vector<Mat2> covs)
    : Gmm2(weights, std::vector<Vec2>(weights.size(), Vec2::Zero()), std::move(covs)) {}

Gmm2::Gmm2(std::vector<double> weights, std::vector<Vec2> means, std::vector<Mat2> covs)
    : weights_(std::move(weights)), means_(std::move(means)), covs_(std::move(covs)) {
  const int k = static_cast<int>(weights_.size());
  KSE_CHECK(means_.size() == weights_.size() && covs_.size() == weights_.size(),
            "weights, means, covs: sizes must agree, got "
                << weights_.size() << ", " << means_.size() << ", " << covs_.size());
  check_weights(
      k, [&](int i) { return weights_[i]; }, "weights");
  for (int i = 0; i < k; ++i) {
    KSE_CHECK(means_[i].allFinite(), "means: must be finite, got means["
                                         << i << "] = (" << means_[i].x() << ", " << means_[i].y()
                                         << ")");
    // The argument's name (a formatted string) is only built for a bad covariance.
    if (!spd2(covs_[i])) check_cov(covs_[i], row_name("covs", i));
    covs_[i] = symmetrized(covs_[i]);
  }
}

Gmm2 Gmm2::from_params(const Eigen::Ref<const Eigen::MatrixXd>& params) {
  KSE_CHECK(params.cols() == 4, "params: must have shape (K, 4) = (w, sigma_x, sigma_y, rho), got ("
                                    << params.rows() << ", " << params.cols() << ")");
  const int k = static_cast<int>(params.rows());
  double row[4];
  detail::check_mixture_rows(
      k,
      [&](int i) {
        for (int j = 0; j < 4; ++j) row[j] = params(i, j);
        return row;
      },
      "params", -1);
  std::vector<double> w(k);
  std::vector<Mat2> covs(k);
  for (int i = 0; i < k; ++i) {
    w[i] = params(i, 0);
    covs[i] = cov_from_row(params(i, 1), params(i, 2), params(i, 3));
  }
  return Gmm2(std::move(w), std::move(covs));
}

Gmm2 Gmm2::from_gaussian(const Gaussian2& g) { return Gmm2({1.0}, {g.mean}, {g.cov}); }

double Gmm2::log_pdf(const Vec2& x) const {
  KSE_CHECK(x.allFinite(), "x: must be finite, got (" << x.x() << ", " << x.y() << ")");
  // log-sum-exp in two passes (no allocation): the largest term, then the sum.
  auto term = [&](int i) {
    const Mat2& c = covs_[i];  // exactly symmetric (the constructor symmetrises)
    const double det = detail::det2_sym(c);
    const double q = mahalanobis2(x - means_[i], c, det);
    return std::log(weights_[i]) - kLog2Pi - 0.5 * std::log(det) - 0.5 * q;
  };
  double tmax = -kInf;
  for (int i = 0; i < size(); ++i)
    if (weights_[i] > 0.0) tmax = std::max(tmax, term(i));
  if (std::isinf(tmax)) return tmax;
  double s = 0.0;
  for (int i = 0; i < size(); ++i)
    if (weights_[i] > 0.0) s += std::exp(term(i) - tmax);
  return tmax + std::log(s);
}

Eigen::VectorXd Gmm2::log_pdf(const Eigen::Ref<const Eigen::MatrixXd>& x) const {
  KSE_CHECK(x.cols() == 2,
            "x: must have shape (N, 2), got (" << x.rows() << ", " << x.cols() << ")");
  KSE_CHECK(x.allFinite(), "x: must be finite");
  const int k = size();
  std::vector<double> lw(k), ldet(k), i00(k), i01(k), i11(k);
  for (int i = 0; i < k; ++i) {
    const Mat2& c = covs_[i];
    const double det = c(0, 0) * c(1, 1) - c(0, 1) * c(1, 0);
    lw[i] = weights_[i] > 0.0 ? std::log(weights_[i]) - kLog2Pi - 0.5 * std::log(det) : -kInf;
    i00[i] = c(1, 1) / det;
    i01[i] = -c(0, 1) / det;
    i11[i] = c(0, 0) / det;
  }
  Eigen::VectorXd out(x.rows());
  std::vector<double> t(k);
  for (Eigen::Index n = 0; n < x.rows(); ++n) {
    double tmax = -kInf;
    for (int i = 0; i < k; ++i) {
      if (std::isinf(lw[i])) {
        t[i] = -kInf;
        continue;
      }
      const double ux = x(n, 0) - means_[i].x(), uy = x(n, 1) - means_[i].y();
      t[i] = lw[i] - 0.5 * detail::safe_quadratic(ux, uy, [&](double a, double b) {
                       return i00[i] * a * a + 2.0 * i01[i] * a * b + i11[i] * b * b;
                     });
      tmax = std::max(tmax, t[i]);
    }
    if (std::isinf(tmax)) {  // every component's density underflows: log p = -inf
      out(n) = tmax;
      continue;
    }
    double s = 0.0;
    for (int i = 0; i < k; ++i) s += std::exp(t[i] - tmax);
    out(n) = tmax + std::log(s);
  }
  return out;
}

Eigen::MatrixXd Gmm2::sample(int n, std::uint64_t seed) const {
  KSE_CHECK(n >= 0, "n: must be >= 0, got " << n);
  // mt19937_64 is fully specified by the standard; the uniform and normal draws below are
  // written out (53-bit uniforms, Box-Muller) so the stream does not depend on the library.
  std::mt19937_64 gen(seed);
  auto uniform = [&]() { return static_cast<double>(gen() >> 11) * 0x1.0p-53; };  // [0, 1)
  const int k = size();
  std::vector<Mat2> chol(k);
  for (int i = 0; i < k; ++i) chol[i] = covs_[i].llt().matrixL();
  std::vector<double> cum(k);
  double acc = 0.0;
  for (int i = 0; i < k; ++i) cum[i] = (acc += weights_[i]);
  Eigen::MatrixXd out(n, 2);
  for (int r = 0; r < n; ++r) {
    const double u = uniform() * acc;
    int c = 0;
    while (c < k - 1 && (u >= cum[c] || weights_[c] == 0.0)) ++c;
    const double u1 = 1.0 - uniform();  // (0, 1]
    const double u2 = uniform();
    const double rad = std::sqrt(-2.0 * std::log(u1));
    const Vec2 z(rad * std::cos(2.0 * kPi * u2), rad * std::sin(2.0 * kPi * u2));
    out.row(r) = (means_[c] + chol[c] * z).transpose();
  }
  return out;
}

Gaussian2 Gmm2::condense() const {
  Gaussian2 g;
  g.mean.setZero();
  for (int i = 0; i < size(); ++i) g.mean += weights_[i] * means_[i];  // eq. (8) generalised
  g.cov.setZero();
  for (int i = 0; i < size(); ++i) {
    const Vec2 dm = means_[i] - g.mean;
    g.cov += weights_[i] * (covs_[i] + dm * dm.transpose());  // eq. (9) when dm = 0
  }
  g.cov = symmetrized(g.cov);
  return g;
}

Gmm2 Gmm2::transformed(const Mat2& R) const {
  KSE_CHECK(R.allFinite(), "R: must be finite");
  KSE_CHECK(R.determinant() != 0.0, "R: must be invertible, got determinant 0");
  std::vector<Vec2> m(size());
  std::vector<Mat2> c(size());
  for (int i = 0; i < size(); ++i) {
    m[i] = R * means_[i];
    c[i] = symmetrized(R * covs_[i] * R.transpose());
  }
  return Gmm2(weights_, std::move(m), std::move(c));
}

Gmm2 Gmm2::car_to_inertial(double heading) const { return transformed(inertial_from_car(heading)); }

Gmm2 Gmm2::shifted(const Vec2& offset) const {
  KSE_CHECK(offset.allFinite(), "offset: must be finite");
  std::vector<Vec2> m(means_);
  for (auto& mi : m) mi += offset;
  return Gmm2(weights_, std::move(m), covs_);
}

Gmm1 Gmm2::marginal(const Vec2& d) const {
  KSE_CHECK(d.allFinite(), "d: must be finite");
  const double norm = d.norm();
  KSE_CHECK(std::abs(norm - 1.0) <= 1e-9,
            "d: must be a unit vector (|d| = 1 within 1e-9), got |d| = " << norm);
  Vec2 mu_bar = Vec2::Zero();
  for (int i = 0; i < size(); ++i) mu_bar += weights_[i] * means_[i];
  std::vector<double> m(size()), s(size());
  for (int i = 0; i < size(); ++i) {
    m[i] = d.dot(means_[i] - mu_bar);  // eq. (13)
    s[i] = std::sqrt(d.dot(covs_[i] * d));
  }
  return Gmm1(weights_, std::move(m), std::move(s));
}

Mat2 inertial_from_car(double heading) {
  KSE_CHECK(std::isfinite(heading), "heading: must be finite, got " << heading);
  return detail::rotation_inertial_from_car(heading);
}

// ---- probability levels
// ----------------------------------------------------------------------------

double probability_level(const Gaussian2& g, const Vec2& e) {
  KSE_CHECK(g.mean.allFinite(), "g.mean: must be finite");
  check_cov(g.cov, "g.cov");
  KSE_CHECK(e.allFinite(), "e: must be finite, got (" << e.x() << ", " << e.y() << ")");
  const Vec2 u = e - g.mean;
  const double d2 = mahalanobis2(u, symmetrized(g.cov));
  return -std::expm1(-0.5 * d2);  // chi2_2 cdf
}

double probability_level(const Gmm2& g, const Vec2& e) {
  KSE_CHECK(e.allFinite(), "e: must be finite, got (" << e.x() << ", " << e.y() << ")");
  Vec2 mu_bar = Vec2::Zero();
  for (int i = 0; i < g.size(); ++i) mu_bar += g.weights()[i] * g.means()[i];
  const Vec2 u = e - mu_bar;
  const double r = detail::safe_norm(u);
  if (r == 0.0) return 0.0;
  if (std::isinf(r)) return 1.0;  // farther than any finite region
  const Gmm1 pd = g.marginal(u / r);
  // 1 - 2 sf(r) = sum_k w_k erf((r - m_k) / (s_k sqrt 2)): no cancellation for small r.
  double level = 0.0;
  for (int i = 0; i < pd.size(); ++i)
    level += pd.weights()[i] * std::erf((r - pd.means()[i]) / pd.sigmas()[i] * kSqrt1_2);
  return std::clamp(level, 0.0, 1.0);
}

// ---- chi2
// --------------------------------------------------------------------------------------------

double chi2_cdf(double x, int nu) {
  KSE_CHECK(nu >= 1, "nu: must be >= 1, got " << nu);
  KSE_CHECK(!std::isnan(x), "x: must not be NaN");
  if (x <= 0.0) return 0.0;
  if (nu == 2) return -std::expm1(-0.5 * x);
  return reg_gamma(0.5 * nu, 0.5 * x).first;
}

double chi2_quantile(double p, int nu) {
  KSE_CHECK(nu >= 1, "nu: must be >= 1, got " << nu);
  KSE_CHECK(std::isfinite(p) && p >= 0.0 && p < 1.0, "p: must satisfy 0 <= p < 1, got " << p);
  if (p == 0.0) return 0.0;
  if (nu == 2) return -2.0 * std::log1p(-p);  // eq. (12) with nu = 2
  const double a = 0.5 * nu;
  // Wilson-Hilferty first guess, then safeguarded Newton on ln P - ln p (p < 0.5) or
  // ln Q - ln(1 - p) (p >= 0.5) inside a bracket [lo, hi] with P(lo) < p <= P(hi).
  const double z = normal_quantile(p);
  const double h = 2.0 / (9.0 * nu);
  double x = nu * std::pow(std::max(1.0 - h + z * std::sqrt(h), 0.05), 3.0);
  const bool lower = p < 0.5;
  const double target = lower ? std::log(p) : std::log1p(-p);
  auto g = [&](double xx) {
    const auto [pp, qq] = reg_gamma(a, 0.5 * xx);
    return lower ? std::log(pp) - target : target - std::log(qq);  // increasing in x
  };
  double lo = 0.0, hi = std::max(x, 1.0);
  for (int it = 0; g(hi) < 0.0 && it < 2000; ++it) hi *= 2.0;
  for (int it = 0; it < 300; ++it) {
    const auto [pp, qq] = reg_gamma(a, 0.5 * x);
    const double gx = lower ? std::log(pp) - target : target - std::log(qq);
    if (gx == 0.0) return x;
    if (gx > 0.0) {
      hi = x;
    } else {
      lo = x;
    }
    const double dens = std::exp(chi2_logpdf(x, nu));
    const double slope = dens / (lower ? pp : qq);  // d g / dx
    double xn = x - gx / slope;
    if (!(xn > lo && xn < hi)) xn = 0.5 * (lo + hi);
    const double dx = std::abs(xn - x);
    x = xn;
    if (dx <= 1e-15 * x || hi - lo <= 4e-16 * x) break;
  }
  return x;
}

// ---- gating
// ----------------------------------------------------------------------------------------

Chi2GateResult chi2_gate(const Vec2& innovation, const Mat2& S, double reject_level) {
  KSE_CHECK(innovation.allFinite(), "innovation: must be finite");
  check_cov(S, "S");
  check_level(reject_level);
  Chi2GateResult r;
  r.d2 = mahalanobis2(innovation, symmetrized(S));
  r.threshold = gate_threshold(reject_level);
  r.reject = r.d2 > r.threshold;  // eq. (12)
  return r;
}

GmGateResult gm_gate(const Vec2& innovation, const Gmm2& measurement, const Gmm2& predicted,
                     double reject_level) {
  KSE_CHECK(innovation.allFinite(), "innovation: must be finite");
  check_level(reject_level);
  GmGateResult r;
  r.distance = detail::safe_norm(innovation);
  if (r.distance == 0.0) return r;  // the direction is undefined: accept
  if (reject_level == 0.0) {
    r.beta_meas = r.beta_pred = kInf;
    return r;
  }
  // The direction from the scaled innovation, so that it is a unit vector even where the
  // distance overflows (an innovation near the largest double: rejected below).
  const double big = innovation.cwiseAbs().maxCoeff();
  const Vec2 v = innovation / big;
  const Vec2 d = std::isinf(r.distance) ? Vec2(v / v.norm()) : Vec2(innovation / r.distance);
  const double tail = 0.5 * reject_level;  // (1 - alpha) / 2, eq. (14)
  r.beta_meas = tail_threshold(measurement.marginal(d), tail);
  r.beta_pred = tail_threshold(predicted.marginal(d), tail);
  r.reject = r.distance > r.beta_meas + r.beta_pred;  // eq. (15)
  return r;
}

GmGateResult gm_gate(const Vec2& innovation, const Gmm2& measurement, const Gaussian2& predicted,
                     double reject_level) {
  return gm_gate(innovation, measurement, Gmm2::from_gaussian(predicted), reject_level);
}

Chi2GateResult mixture_chi2_gate(const Vec2& innovation, const Gmm2& measurement,
                                 const Gmm2& predicted, double reject_level) {
  KSE_CHECK(innovation.allFinite(), "innovation: must be finite");
  check_level(reject_level);
  Vec2 pbar = Vec2::Zero(), mbar = Vec2::Zero();
  for (int j = 0; j < predicted.size(); ++j) pbar += predicted.weights()[j] * predicted.means()[j];
  for (int k = 0; k < measurement.size(); ++k)
    mbar += measurement.weights()[k] * measurement.means()[k];
  Chi2GateResult r;
  r.d2 = kInf;
  for (int j = 0; j < predicted.size(); ++j) {
    if (!(predicted.weights()[j] > 0.0)) continue;
    for (int k = 0; k < measurement.size(); ++k) {
      if (!(measurement.weights()[k] > 0.0)) continue;
      // Residual of z about the pair's mean, z = innovation + pbar + mbar.
      const Vec2 u = innovation - (predicted.means()[j] - pbar) - (measurement.means()[k] - mbar);
      // Both covariances are SPD and symmetric (validated by Gmm2).
      r.d2 = std::min(r.d2, mahalanobis2(u, predicted.covs()[j] + measurement.covs()[k]));
    }
  }
  r.threshold = gate_threshold(reject_level);
  r.reject = r.d2 > r.threshold;
  return r;
}

Chi2GateResult mixture_chi2_gate(const Vec2& innovation, const Gmm2& measurement,
                                 const Gaussian2& predicted, double reject_level) {
  return mixture_chi2_gate(innovation, measurement, Gmm2::from_gaussian(predicted), reject_level);
}

// ---- batched
// -----------------------------------------------------------------------------------------

namespace {

void check_params_row(const Eigen::Ref<const RowMatrixXd>& params, Eigen::Index n, int k) {
  const double* row = params.row(n).data();
  detail::check_mixture_rows(
      k, [row](int i) { return row + 4 * i; }, "params", n);
}

}  // namespace

namespace detail {

// Checks params is (N, 4K) and errors/x (N, 2); returns K.
int check_params_shape(const Eigen::Ref<const RowMatrixXd>& params) {
  KSE_CHECK(params.cols() >= 4 && params.cols() % 4 == 0,
            "params: must have shape (N, K, 4) (or (N, 4K)), got " << params.cols()
                                                                   << " columns per row");
  return static_cast<int>(params.cols() / 4);
}

void check_points(const Eigen::Ref<const RowMatrixXd>& x, Eigen::Index n, const char* name) {
  KSE_CHECK(x.cols() == 2 && x.rows() == n, name << ": must have shape (" << n << ", 2), got ("
                                                 << x.rows() << ", " << x.cols() << ")");
  for (Eigen::Index i = 0; i < n; ++i)
    KSE_CHECK(std::isfinite(x(i, 0)) && std::isfinite(x(i, 1)),
              name << "[" << i << "]: must be finite, got (" << x(i, 0) << ", " << x(i, 1) << ")");
}

void check_all_params(const Eigen::Ref<const RowMatrixXd>& params, int k) {
  for (Eigen::Index n = 0; n < params.rows(); ++n) check_params_row(params, n, k);
}

}  // namespace detail

namespace {

using detail::check_all_params;
using detail::check_params_shape;
using detail::check_points;

// Condensed covariance (eq. 9) of one row: (c00, c01, c11).
inline void condense_row(const double* row, int k, double* c00, double* c01, double* c11) {
  double a = 0.0, b = 0.0, c = 0.0;
  for (int i = 0; i < k; ++i) {
    const double w = row[4 * i], sx = row[4 * i + 1], sy = row[4 * i + 2], rho = row[4 * i + 3];
    a += w * sx * sx;
    b += w * rho * sx * sy;
    c += w * sy * sy;
  }
  *c00 = a;
  *c01 = b;
  *c11 = c;
}

}  // namespace

Eigen::VectorXd tail_threshold_batch(const Eigen::Ref<const RowMatrixXd>& weights,
                                     const Eigen::Ref<const RowMatrixXd>& means,
                                     const Eigen::Ref<const RowMatrixXd>& sigmas, double tail) {
  const Eigen::Index n = weights.rows();
  const int k = static_cast<int>(weights.cols());
  KSE_CHECK(means.rows() == n && means.cols() == k && sigmas.rows() == n && sigmas.cols() == k,
            "weights, means, sigmas: shapes must agree, got ("
                << n << ", " << k << "), (" << means.rows() << ", " << means.cols() << "), ("
                << sigmas.rows() << ", " << sigmas.cols() << ")");
  const double z = upper_z(tail);
  for (Eigen::Index r = 0; r < n; ++r) {
    // Fast test first; the message (and its string) is only built for a bad row.
    double sum = 0.0;
    bool ok = k >= 1;
    for (int i = 0; i < k; ++i) {
      ok = ok && weights(r, i) >= 0.0 && weights(r, i) <= 1.0 + kWeightSumTol;
      sum += weights(r, i);
    }
    if (!ok || !(std::abs(sum - 1.0) <= kWeightSumTol))
      check_weights(
          k, [&](int i) { return weights(r, i); }, row_name("weights", r));
    for (int i = 0; i < k; ++i) {
      KSE_CHECK(std::isfinite(means(r, i)), "means[" << r << "]: must be finite, got means[" << r
                                                     << ", " << i << "] = " << means(r, i));
      KSE_CHECK(std::isfinite(sigmas(r, i)) && sigmas(r, i) > 0.0,
                "sigmas[" << r << "]: must be finite and > 0, got sigmas[" << r << ", " << i
                          << "] = " << sigmas(r, i));
    }
  }
  Eigen::VectorXd out(n);
  for (Eigen::Index r = 0; r < n; ++r) {
    const double* w = weights.row(r).data();
    const double* m = means.row(r).data();
    const double* s = sigmas.row(r).data();
    out(r) = solve_tail(
        k, [w](int i) { return w[i]; }, [m](int i) { return m[i]; }, [s](int i) { return s[i]; },
        tail, z);
  }
  return out;
}

Eigen::VectorXd probability_level_batch(const Eigen::Ref<const RowMatrixXd>& params,
                                        const Eigen::Ref<const RowMatrixXd>& errors) {
  const int k = check_params_shape(params);
  const Eigen::Index n = params.rows();
  check_points(errors, n, "errors");
  check_all_params(params, k);
  Eigen::VectorXd out(n);
  for (Eigen::Index r = 0; r < n; ++r) {
    const double ex = errors(r, 0), ey = errors(r, 1);
    const double len = std::hypot(ex, ey);
    if (len == 0.0) {
      out(r) = 0.0;
      continue;
    }
    const double dx = ex / len, dy = ey / len;
    const double* row = params.row(r).data();
    double level = 0.0;
    for (int i = 0; i < k; ++i) {
      const double w = row[4 * i], sx = row[4 * i + 1], sy = row[4 * i + 2], rho = row[4 * i + 3];
      // eq. (13) with zero means: sigma_d^2 = d^T R_k d.
      const double var = sx * sx * dx * dx + 2.0 * rho * sx * sy * dx * dy + sy * sy * dy * dy;
      level += w * std::erf(len / std::sqrt(var) * kSqrt1_2);
    }
    out(r) = std::clamp(level, 0.0, 1.0);
  }
  return out;
}

RowMatrixXd condense_batch(const Eigen::Ref<const RowMatrixXd>& params) {
  const int k = check_params_shape(params);
  check_all_params(params, k);
  RowMatrixXd out(params.rows(), 4);
  for (Eigen::Index r = 0; r < params.rows(); ++r) {
    double a, b, c;
    condense_row(params.row(r).data(), k, &a, &b, &c);
    out(r, 0) = a;
    out(r, 1) = b;
    out(r, 2) = b;
    out(r, 3) = c;
  }
  return out;
}

RowMatrixXd covs_from_params_batch(const Eigen::Ref<const RowMatrixXd>& params) {
  const int k = check_params_shape(params);
  check_all_params(params, k);
  RowMatrixXd out(params.rows(), 4 * k);
  for (Eigen::Index r = 0; r < params.rows(); ++r) {
    const double* row = params.row(r).data();
    for (int i = 0; i < k; ++i) {
      const Mat2 c = cov_from_row(row[4 * i + 1], row[4 * i + 2], row[4 * i + 3]);
      out(r, 4 * i) = c(0, 0);
      out(r, 4 * i + 1) = out(r, 4 * i + 2) = c(0, 1);
      out(r, 4 * i + 3) = c(1, 1);
    }
  }
  return out;
}

Eigen::VectorXd mahalanobis2_batch(const Eigen::Ref<const RowMatrixXd>& params,
                                   const Eigen::Ref<const RowMatrixXd>& errors) {
  const int k = check_params_shape(params);
  const Eigen::Index n = params.rows();
  check_points(errors, n, "errors");
  check_all_params(params, k);
  Eigen::VectorXd out(n);
  for (Eigen::Index r = 0; r < n; ++r) {
    double a, b, c;
    condense_row(params.row(r).data(), k, &a, &b, &c);
    Mat2 cov;
    cov << a, b, b, c;
    out(r) = mahalanobis2(Vec2(errors(r, 0), errors(r, 1)), cov);  // eq. (17)
  }
  return out;
}

Eigen::VectorXd log_pdf_batch(const Eigen::Ref<const RowMatrixXd>& params,
                              const Eigen::Ref<const RowMatrixXd>& x) {
  const int k = check_params_shape(params);
  const Eigen::Index n = params.rows();
  check_points(x, n, "x");
  check_all_params(params, k);
  Eigen::VectorXd out(n);
  std::vector<double> t(k);
  for (Eigen::Index r = 0; r < n; ++r) {
    const double* row = params.row(r).data();
    const double ux = x(r, 0), uy = x(r, 1);
    double tmax = -kInf;
    for (int i = 0; i < k; ++i) {
      const double w = row[4 * i], sx = row[4 * i + 1], sy = row[4 * i + 2], rho = row[4 * i + 3];
      if (w == 0.0) {
        t[i] = -kInf;
        continue;
      }
      const double om = (1.0 - rho) * (1.0 + rho);
      const double q = detail::safe_quadratic(ux / sx, uy / sy, [&](double zx, double zy) {
        return (zx * zx - 2.0 * rho * zx * zy + zy * zy) / om;
      });
      t[i] = std::log(w) - kLog2Pi - std::log(sx * sy) - 0.5 * std::log(om) - 0.5 * q;
      tmax = std::max(tmax, t[i]);
    }
    if (std::isinf(tmax)) {  // every component's density underflows: log p = -inf
      out(r) = tmax;
      continue;
    }
    double s = 0.0;
    for (int i = 0; i < k; ++i) s += std::exp(t[i] - tmax);
    out(r) = tmax + std::log(s);
  }
  return out;
}

RowMatrixXd car_to_inertial_batch(const Eigen::Ref<const RowMatrixXd>& covs,
                                  const Eigen::Ref<const Eigen::VectorXd>& headings) {
  const Eigen::Index n = covs.rows();
  KSE_CHECK(covs.cols() == 4,
            "covs: must have shape (N, 2, 2), got " << covs.cols() << " entries per row");
  KSE_CHECK(headings.size() == n,
            "headings: must have shape (" << n << ",), got (" << headings.size() << ",)");
  RowMatrixXd out(n, 4);
  for (Eigen::Index r = 0; r < n; ++r) {
    Mat2 c;
    c << covs(r, 0), covs(r, 1), covs(r, 2), covs(r, 3);
    check_cov(c, row_name("covs", r));
    KSE_CHECK(std::isfinite(headings(r)),
              "headings[" << r << "]: must be finite, got " << headings(r));
    const Mat2 m = inertial_from_car(headings(r));
    const Mat2 o = symmetrized(m * symmetrized(c) * m.transpose());
    out(r, 0) = o(0, 0);
    out(r, 1) = o(0, 1);
    out(r, 2) = o(1, 0);
    out(r, 3) = o(1, 1);
  }
  return out;
}

}  // namespace kse
