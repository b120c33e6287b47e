// SPDX-License-Identifier: Apache-2.0
// Exact highest-density-region (HPD) level of a point under a 2-D Gaussian mixture.
//
// Definition: for p(y) = sum_k w_k N(y; mu_k, S_k) and a point x with c = p(x),
//   level(x) = P_{Y~p}[p(Y) >= c] = sum_k w_k P_k,  P_k = P_{Y~N(mu_k, S_k)}[p(Y) >= c],
// the mass of the highest-density region whose boundary passes through x.
//
// Method (derived for these files; no code taken from elsewhere). The level does not change when y
// is scaled or shifted, so the mixture is first expressed in units of its largest sigma.
// * One component: 1 - exp(-d^2 / 2), d^2 the Mahalanobis distance (the chi2_2 cdf).
// * Common centre (all means equal, as in KSE-Net's rows): every component density decreases
//   along a ray from the centre, so {p >= c} is star-shaped, and the ray in direction theta
//   leaves it at the squared radius s(theta), the root of sum_k exp(h_k - q_k(theta) s / 2) = 1
//   (h_k = ln(w_k N_k(centre)) - ln c, q_k = e^T S_k^-1 e). Given the direction the radial law of
//   component k is Rayleigh in the whitened radius, so its mass inside is 1 - exp(-q_k s / 2)
//   exactly; the directions are integrated in the mixture's own direction-quantile coordinate
//   (star_level explains why that integrand is smooth) by the nested periodic trapezoid rule.
// * General means: vertical slices y1 = const (each component a Gaussian bump in y2 there, its
//   mass over an interval a difference of normal cdfs), the intervals of {p >= c} on a slice
//   bracketed by each component's inner and outer intervals, the slices integrated by adaptive
//   Gauss-Kronrod quadrature (line_intervals, general_level).
// Everything is deterministic: no random numbers, fixed node orders.
// Files: this one holds the public calls (hpd_level, hpd_level_batch), the components and their
// density and the choice of method (level_of); hpd_star.cc the common-centre quadrature,
// hpd_slice.cc the general-means one; detail/hpd_internal.h what they share.
// Sources of the formulas: the polar form of the standard bivariate normal (the radius of
// N(0, I_2) is Rayleigh and independent of the uniform angle: Box & Muller, Ann. Math. Statist.
// 29, 1958); the trapezoid rule's exponential convergence for periodic analytic integrands
// (Trefethen & Weideman, SIAM Review 56, 2014); the Gauss-Kronrod rule (Kronrod 1965), abscissae
// and weights as tabulated in Piessens et al., QUADPACK (Springer 1983, routine qk15), checked
// here to integrate x^d exactly on [-1, 1] for d <= 23; safeguarded Newton (rtsafe) after
// Press et al., Numerical Recipes (3rd ed., 2007, section 9.4).
#include <algorithm>
#include <cmath>
#include <cstddef>
#include <vector>

#include "detail/gmm_internal.h"
#include "detail/hpd_internal.h"
#include "detail/mat2.h"
#include "kse/errors.h"
#include "kse/gmm.h"

namespace kse {
namespace {

using detail::hpd::Comp;
using detail::hpd::kInf;
using detail::hpd::kSMax;
using detail::hpd::whitened2;
using detail::hpd::Work;
constexpr double kLog2Pi = 1.83787706640934548356;  // ln(2 pi)

// From the covariance entries (c00, c01, c11) and det = c00 c11 - c01^2 (the caller may have it
// to better accuracy).
Comp make_comp(double w, double mx, double my, double c00, double c01, double c11, double det) {
  Comp c;
  c.w = w;
  c.lam = std::log(w) - kLog2Pi - 0.5 * std::log(det);
  c.mx = mx;
  c.my = my;
  c.l00 = std::sqrt(c00);
  c.l10 = c01 / c.l00;
  c.l11 = std::sqrt(det / c00);
  const double big = 0.5 * (c00 + c11) + std::hypot(0.5 * (c00 - c11), c01);
  const double th = 0.5 * std::atan2(2.0 * c01, c00 - c11);
  c.ct = std::cos(th);
  c.st = std::sin(th);
  c.sl = std::sqrt(big);
  c.ss = std::sqrt(det / big);
  return c;
}

// ln p(x, y) by log-sum-exp; -inf when every term underflows.
double log_density(const std::vector<Comp>& comps, double x, double y) {
  double tmax = -kInf;
  for (const Comp& c : comps) tmax = std::max(tmax, c.lam - 0.5 * whitened2(c, x - c.mx, y - c.my));
  if (!(tmax > -kInf)) return -kInf;
  double s = 0.0;
  for (const Comp& c : comps) s += std::exp(c.lam - 0.5 * whitened2(c, x - c.mx, y - c.my) - tmax);
  return tmax + std::log(s);
}

// HPD level of (x, y) under w.comps (all of positive weight).
double level_of(Work& w, double x, double y) {
  const auto& comps = w.comps;
  const int n = static_cast<int>(comps.size());
  const double log_c = log_density(comps, x, y);
  if (!(log_c > -kInf)) return 1.0;  // p(x) underflows: all the mass lies above
  if (n == 1) return -std::expm1(-0.5 * whitened2(comps[0], x - comps[0].mx, y - comps[0].my));
  // {p >= c} contains {w_k N_k >= c}, component k's ellipse of Mahalanobis radius^2 2 h_k,
  // h_k = ln(w_k N_k(mu_k)) - ln c: once every h_k > 750 each holds 1 - exp(-750) = 1 of its
  // component (far points: exactly 1 rather than 1 minus the quadrature error).
  double h_min = kInf;
  for (const Comp& c : comps) h_min = std::min(h_min, c.lam - log_c);
  if (h_min > 0.5 * kSMax) return 1.0;
  bool common = true;
  for (const Comp& c : comps) common = common && c.mx == comps[0].mx && c.my == comps[0].my;
  w.resize();
  double level;
  if (common) {
    level = detail::hpd::star_level(w, log_c);
  } else {
    level = detail::hpd::general_level(w, log_c);
  }
  KSE_NUMERIC_CHECK(!std::isnan(level), "hpd_level: the quadrature produced NaN");
  return std::clamp(level, 0.0, 1.0);
}

void check_x(const Vec2& x) {
  KSE_CHECK(x.allFinite(), "x: must be finite, got (" << x.x() << ", " << x.y() << ")");
}

}  // namespace

double hpd_level(const Gaussian2& g, const Vec2& x) {
  KSE_CHECK(g.mean.allFinite(),
            "g.mean: must be finite, got (" << g.mean.x() << ", " << g.mean.y() << ")");
  detail::check_covariance(g.cov, "g.cov");
  check_x(x);
  const double c00 = g.cov(0, 0), c01 = 0.5 * (g.cov(0, 1) + g.cov(1, 0)), c11 = g.cov(1, 1);
  const Comp c = make_comp(1.0, 0.0, 0.0, c00, c01, c11, c00 * c11 - c01 * c01);
  return -std::expm1(-0.5 * whitened2(c, x.x() - g.mean.x(), x.y() - g.mean.y()));  // chi2_2 cdf
}

double hpd_level(const Gmm2& g, const Vec2& x) {
  check_x(x);
  // The level does not change when y is scaled: work in units of the largest sigma.
  double var = 0.0;
  for (int i = 0; i < g.size(); ++i)
    if (g.weights()[i] > 0.0) var = std::max({var, g.covs()[i](0, 0), g.covs()[i](1, 1)});
  const double unit = std::sqrt(var), v = 1.0 / var;
  Work w;
  // The common centre (if any) moves to the origin: a mean equal for all components is exact.
  Vec2 origin = Vec2::Zero();
  for (int i = 0; i < g.size(); ++i)
    if (g.weights()[i] > 0.0) origin = g.means()[i];
  for (int i = 0; i < g.size(); ++i) {
    if (!(g.weights()[i] > 0.0)) continue;
    const Mat2& s = g.covs()[i];  // symmetric positive definite (Gmm2 validated it)
    const double c00 = s(0, 0) * v, c01 = s(0, 1) * v, c11 = s(1, 1) * v;
    const Vec2 m = (g.means()[i] - origin) / unit;
    w.comps.push_back(
        make_comp(g.weights()[i], m.x(), m.y(), c00, c01, c11, c00 * c11 - c01 * c01));
  }
  return level_of(w, (x.x() - origin.x()) / unit, (x.y() - origin.y()) / unit);
}

Eigen::VectorXd hpd_level_batch(const Eigen::Ref<const RowMatrixXd>& params,
                                const Eigen::Ref<const RowMatrixXd>& errors) {
  const int k = detail::check_params_shape(params);
  const Eigen::Index n = params.rows();
  detail::check_points(errors, n, "errors");
  detail::check_all_params(params, k);
  Eigen::VectorXd out(n);
  Work w;
  for (Eigen::Index r = 0; r < n; ++r) {
    const double* row = params.row(r).data();
    double unit = 0.0;  // the largest sigma: the level does not change when y is scaled
    for (int i = 0; i < k; ++i)
      if (row[4 * i] > 0.0) unit = std::max({unit, row[4 * i + 1], row[4 * i + 2]});
    w.comps.clear();
    for (int i = 0; i < k; ++i) {
      const double wi = row[4 * i], rho = row[4 * i + 3];
      if (!(wi > 0.0)) continue;
      const double sx = row[4 * i + 1] / unit, sy = row[4 * i + 2] / unit;
      const Mat2 rk = detail::cov_from_row(sx, sy, rho);  // R_k of eq. (4)
      const double det = sx * sx * sy * sy * ((1.0 - rho) * (1.0 + rho));
      w.comps.push_back(make_comp(wi, 0.0, 0.0, rk(0, 0), rk(0, 1), rk(1, 1), det));
    }
    out(r) = level_of(w, errors(r, 0) / unit, errors(r, 1) / unit);
  }
  return out;
}

}  // namespace kse
