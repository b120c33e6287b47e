// SPDX-License-Identifier: Apache-2.0
// The normal and chi2 distributions and the 1-D mixture tail threshold (eqs. 12, 14):
// normal_quantile, chi2_cdf, chi2_quantile, tail_threshold and tail_threshold_batch, with their
// numerics (the inverse normal cdf, the regularized incomplete gamma, the tail root).
#include <algorithm>
#include <cmath>
#include <limits>
#include <string>
#include <utility>

#include "detail/gmm_common.h"
#include "kse/errors.h"
#include "kse/gmm.h"

namespace kse {
namespace {

using detail::gmm::check_weights;
using detail::gmm::kInf;
using detail::gmm::kSqrt1_2;
using detail::gmm::kSqrt2Pi;
using detail::gmm::norm_sf;
using detail::gmm::row_name;

// ---- normal distribution ------------------------------------------------------------------------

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

// ---- 1-D mixture tail threshold (eq. 14) --------------------------------------------------------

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

// ---- chi2 / regularized incomplete gamma --------------------------------------------------------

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

}  // namespace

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

// ---- chi2 ---------------------------------------------------------------------------------------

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

}  // namespace kse
