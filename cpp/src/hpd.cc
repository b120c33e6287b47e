// SPDX-License-Identifier: Apache-2.0
// Exact highest-density-region (HPD) level of a point under a 2-D Gaussian mixture.
//
// Definition: for p(y) = sum_k w_k N(y; mu_k, S_k) and a point x with c = p(x),
//   level(x) = P_{Y~p}[p(Y) >= c] = sum_k w_k P_k,  P_k = P_{Y~N(mu_k, S_k)}[p(Y) >= c],
// the mass of the highest-density region whose boundary passes through x.
//
// Method (derived for this file; no code taken from elsewhere). The level does not change when y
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
#include <limits>
#include <vector>

#include "detail/gmm_internal.h"
#include "detail/mat2.h"
#include "kse/errors.h"
#include "kse/gmm.h"

namespace kse {
namespace {

constexpr double kInf = std::numeric_limits<double>::infinity();
constexpr double kLog2Pi = 1.83787706640934548356;  // ln(2 pi)
using detail::kPi;

// ---- adaptive Gauss-Kronrod quadrature (general means) -----------------------------------------

// The (7, 15) Gauss-Kronrod pair on [-1, 1]: Kronrod abscissae x[0] > ... > x[7] = 0 with weights
// kGk15W; the 7-point Gauss nodes are x[1], x[3], x[5], x[7] with weights kG7W.
constexpr double kGk15X[8] = {
    0.991455371120812639206854697526329, 0.949107912342758524526189684047851,
    0.864864423359769072789712788640926, 0.741531185599394439863864773280788,
    0.586087235467691130294144845693013, 0.405845151377397166906606412076961,
    0.207784955007898467600689403773245, 0.0};
constexpr double kGk15W[8] = {
    0.022935322010529224963732008058970, 0.063092092629978553290700663189204,
    0.104790010322250183839876322541518, 0.140653259715525918745189590510238,
    0.169004726639267902826583426598550, 0.190350578064785409913256402421014,
    0.204432940075298892414161999234649, 0.209482141084727828012999174891714};
constexpr double kG7W[4] = {
    0.129484966168869693270611432679082, 0.279705391489276667901467771423780,
    0.381830050505118944950369775488975, 0.417959183673469387755102040816327};

constexpr int kMaxBreaks = 64;        // initial panel ends at most
constexpr int kMaxDepth = 40;         // bisections of one initial panel at most
constexpr int kMaxEvals = 15 * 4000;  // integrand evaluations per integral at most (a safety cap)

// Integral of f over [breaks[0], breaks[nb - 1]] by adaptive Gauss-Kronrod quadrature: every
// panel between break points is halved until |K15 - G7| <= tol (absolute: square-root kinks,
// where |K15 - G7| ~ h^1.5, then need only ~log(1 / tol) bisections; the Kronrod result kept is
// much better than the estimate), depth-first, left to right (deterministic).
template <typename F>
double gk_integral(F& f, const double* breaks, int nb, double tol) {
  struct Panel {
    double lo, hi;
    int depth;
  };
  Panel stack[kMaxBreaks + kMaxDepth + 1];  // depth-first: at most one extra entry per level
  int top = 0;
  for (int i = nb - 2; i >= 0; --i)
    if (breaks[i + 1] > breaks[i]) stack[top++] = {breaks[i], breaks[i + 1], 0};
  double sum = 0.0;
  int evals = 0;
  while (top > 0) {
    const Panel p = stack[--top];
    const double c = 0.5 * (p.lo + p.hi), hw = 0.5 * (p.hi - p.lo);
    const double fc = f(c);
    double kron = kGk15W[7] * fc, gauss = kG7W[3] * fc;
    for (int i = 0; i < 7; ++i) {
      const double pair = f(c - hw * kGk15X[i]) + f(c + hw * kGk15X[i]);
      kron += kGk15W[i] * pair;
      if (i % 2 == 1) gauss += kG7W[i / 2] * pair;
    }
    evals += 15;
    const double err = std::abs(kron - gauss) * hw;
    if (err <= tol || p.depth >= kMaxDepth || evals >= kMaxEvals) {
      sum += kron * hw;
    } else {
      stack[top++] = {c, p.hi, p.depth + 1};
      stack[top++] = {p.lo, c, p.depth + 1};
    }
  }
  return sum;
}

// ---- components and densities ------------------------------------------------------------------

// One component of positive weight, in the units of the mixture scaled by its largest sigma.
struct Comp {
  double w = 1.0;
  double lam = 0.0;  // ln w - ln(2 pi) - ln det(S) / 2
  double mx = 0.0, my = 0.0;
  double l00 = 1.0, l10 = 0.0, l11 = 1.0;  // S = L L^T, L lower triangular
  // S = V diag(sl^2, ss^2) V^T with V the rotation by the long axis (ct, st), sl >= ss.
  double ct = 1.0, st = 0.0, sl = 1.0, ss = 1.0;
};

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

// |L^-1 u|^2, scaled by the larger coordinate so that neither overflow nor inf - inf occurs:
// inf when the true value overflows (or u is not finite), never NaN.
double whitened2(const Comp& c, double ux, double uy) {
  const double scale = std::max(std::abs(ux), std::abs(uy));
  if (scale == 0.0) return 0.0;
  if (!std::isfinite(scale)) return kInf;
  const double vx = ux / scale, vy = uy / scale;
  const double z0 = vx / c.l00;
  const double z1 = (vy - c.l10 * z0) / c.l11;
  return (z0 * z0 + z1 * z1) * scale * scale;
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

// ---- scratch ------------------------------------------------------------------------------------

// exp(-x / 2) is 0 in double beyond x = 1500: no radial mass there.
constexpr double kSMax = 1500.0;

// One component of the common-centre quadrature: its constants and its terms at one direction.
struct StarComp {
  double ct, st;            // long axis
  double kap, kap2, mu;     // sl / ss, its square, its square root (the shadow's anisotropy)
  double km1, k2m1, mum1;   // kap - 1, kap^2 - 1, mu - 1
  double isl2, sl2;         // 1 / sl^2, sl^2
  double h, eh;             // ln(w N(0; 0, S)) - ln c, exp(-h) (inf when that would overflow)
  double w, cw, sw;         // weight; tau weights of the component and of its shadow (0: none)
  double ca, sa;            // cos, sin alpha at the current direction
  double dd, idd, ie, iff;  // D, 1 / D, 1 / E, 1 / F (see rotate)
  double a, ia, t;          // q, 1 / q, the term exp(h - q s / 2) at the root
};

// A node of the common-centre quadrature (star_level).
struct StarNode {
  double theta, dtau, d2tau, s, ds;  // direction, tau', tau'', s, ds / dtheta
};

// Scratch of one mixture, reused by the rows of a batch.
struct Work {
  std::vector<Comp> comps;
  // General means (per component): h = ln(w N(mu; mu, S)) - ln c, the terms along a slice
  // (H, a, ctr; see line_intervals), its marginal weights (marg), half-widths and break points
  // (inner, outer, sig, pts), scratch (terms); the intervals (ivl).
  std::vector<double> h, H, a, ctr, marg, inner, outer, sig, pts, terms, ivl;
  std::vector<StarComp> star;  // common centre (star_level)
  std::vector<StarNode> nodes, next;

  void resize() {
    const std::size_t n = comps.size();
    for (auto* v : {&h, &H, &a, &ctr, &marg, &inner, &outer, &sig, &terms}) v->resize(n);
    pts.resize(6 * n);
    ivl.resize(6 * n + 2);  // at most one interval per break point
  }
};

// ---- common centre: one integral over the mixture's direction law ------------------------------

// Common centre (all components centred on the origin). Direction theta of Y, alpha_k = theta
// minus component k's long axis, kap_k = sl_k / ss_k: given Y from component k, tan psi_k =
// kap_k tan alpha_k has psi_k uniform (whitened polar angle), so theta has density
// psi_k' / pi on a half turn (period pi: the mixture is symmetric about its centre), with
//   psi_k'(theta) = kap_k / D_k,  D_k = cos^2 alpha_k + kap_k^2 sin^2 alpha_k,
// and the whitened radius^2 of the point at distance r along theta is r^2 q_k, q_k = D_k / sl_k^2.
// With s(theta) the squared boundary radius (the root of sum_k exp(h_k - q_k s / 2) = 1),
//   level = 1 / pi int_0^pi sum_k w_k psi_k' (1 - exp(-q_k s / 2)) dtheta
//         = 1 / pi int_0^pi G dtau,  G = sum_k w_k psi_k' m_k / tau',
// for any increasing tau with tau(theta + pi) = tau(theta) + pi. With tau = sum_k w_k psi_k
// (the quantile of the mixture's direction) G is the probability given the direction, in [0, 1],
// and the narrow angular peaks of elongated components are spread out; a "shadow" term per
// component with kap_k > kShadowKappa (the same axis, anisotropy sqrt(kap_k), the same weight)
// also spreads the directions just outside such a needle, where the other components' radial
// masses jump (the needle's reach extends the region). The tau weights are max(w_k, kTauFloor),
// normalised: a light component's core would otherwise get a tau-width ~w_k, too narrow for the
// nodes, while G there can reach sum_k w_k / c_k > 1 (it stays bounded). tau - theta = sum of c_j
// atan((kap_j - 1) sin alpha_j cos alpha_j / (cos^2 alpha_j + kap_j sin^2 alpha_j)) (the
// denominator is positive: no branch cuts). G is smooth and pi-periodic in tau: the periodic
// trapezoid rule converges exponentially; levels of 8, 16, 32, 64, ... nodes are nested (each
// level's nodes are the tau-midpoints of the last, found from Hermite guesses), and the quadrature
// stops when two levels agree to kStarTol, from 64 nodes on (coarser levels can agree by chance:
// their errors alternate in sign), or to kStarTolEarly at 32 nodes.
constexpr int kStarStart = 8;        // nodes of the first level
constexpr int kStarMaxNodes = 4096;  // nodes at most (then the last level is returned)
constexpr double kStarTol = 1e-6;    // two successive levels agree to this: the finer is returned
constexpr double kStarTolEarly = 1e-11;  // ... at 32 nodes
constexpr double kShadowKappa = 16.0;    // components more elongated than this get a shadow
constexpr double kTauFloor = 0.02;       // tau weight of a component at least (before normalising)

// exp(x) for |x| <= 0.1 by its Taylor series to x^8 (relative error < 3e-15), Horner form.
inline double exp_series(double x) {
  return 1.0 +
         x * (1.0 + x * (1.0 / 2 +
                         x * (1.0 / 6 +
                              x * (1.0 / 24 +
                                   x * (1.0 / 120 +
                                        x * (1.0 / 720 + x * (1.0 / 5040 + x * (1.0 / 40320))))))));
}

// The root s >= 0 of G(s) = ln sum_j exp(h_j - a_j s / 2), convex and decreasing, between lo =
// max_j 2 h_j / a_j (one term alone is 1 there: G >= 0) and hi = max_j 2 (h_j + ln n) / a_j
// (every term <= 1 / n: G <= 0); 0 when G(0) <= 0 (x at the mode, up to rounding). Halley
// steps from `guess` (-2 G' and 4 G'' are the responsibility-weighted mean and variance of a),
// Newton where Halley's denominator is small, bisection when a step leaves the bracket. On
// return c[j].t = exp(h_j - a_j s / 2), the terms at the root (they sum to 1; 0 beyond the
// point where every exp(-a_j s / 2) underflows).
template <int N>
double star_root(StarComp* c, int n_dyn, double log_n, double guess) {
  const int n = N > 0 ? N : n_dyn;  // N > 0: the loops unroll
  double lo = 0.0, hi = 0.0, ia_max = 0.0;
  for (int j = 0; j < n; ++j) {
    lo = std::max(lo, 2.0 * c[j].h * c[j].ia);
    hi = std::max(hi, 2.0 * (c[j].h + log_n) * c[j].ia);
    ia_max = std::max(ia_max, c[j].ia);
  }
  const double s_max = kSMax * ia_max;  // exp(-a_j s / 2) = 0 for all j beyond
  if (lo > s_max) {
    for (int j = 0; j < n; ++j) c[j].t = 0.0;
    return lo;
  }
  if (!(hi > 0.0)) {  // every term <= 1 / n at s = 0
    for (int j = 0; j < n; ++j) c[j].t = std::exp(c[j].h);
    return 0.0;
  }
  double s = std::clamp(guess, lo, hi);
  for (int it = 0; it < 100; ++it) {
    double m = -kInf;
    for (int j = 0; j < n; ++j) m = std::max(m, c[j].t = c[j].h - 0.5 * c[j].a * s);
    double sum = 0.0, sa = 0.0, saa = 0.0;
    for (int j = 0; j < n; ++j) {
      const double e = c[j].t = std::exp(c[j].t - m);
      sum += e;
      sa += e * c[j].a;
      saa += e * c[j].a * c[j].a;
    }
    const double g = m + std::log(sum);
    double sn = s;
    bool done = g == 0.0;
    if (!done) {
      if (g > 0.0) {
        lo = s;
      } else {
        hi = s;
      }
      const double inv_sum = 1.0 / sum;
      const double abar = sa * inv_sum;
      const double g1 = -0.5 * abar, g2 = 0.25 * std::max(saa * inv_sum - abar * abar, 0.0);
      const double den = 2.0 * g1 * g1 - g * g2;
      const bool halley = den > g1 * g1;
      sn = s + (halley ? -2.0 * g * g1 / den : -g / g1);
      // The relative error after a step d: ~(d / s)^3 for Halley, (d / s)^2 for Newton (times
      // powers of h = O(10)); it bounds the error of every m_k = 1 - exp(-a_k s / 2), whose
      // derivative in ln s is at most 1 / e. Near s = 0 (x at the mode) a d counts instead.
      const double step = std::abs(sn - s), scale = std::max(sn, 1e-10 / abar);
      if (!(sn >= lo && sn <= hi)) {
        sn = 0.5 * (lo + hi);
        done = hi - lo <= 1e-15 * hi;
      } else {
        done = step <= (halley ? 1e-2 : 1e-5) * scale || sn > s_max;
      }
    }
    // Accepted: the terms at sn from those at s, times exp(-x_j), x_j = a_j (sn - s) / 2.
    double x_max = 0.0;
    for (int j = 0; done && j < n; ++j) x_max = std::max(x_max, std::abs(0.5 * c[j].a * (sn - s)));
    if (done && x_max <= 0.1 && std::abs(g) <= 0.1) {
      // The usual case: exp(-x) and exp(g) by their Taylor series (errors below 3e-15 here),
      // then one more Newton step on H(s) = sum_j T_j(s) - 1 from these terms, without an
      // exponential: the terms at s are T_j = e_j exp(m), exp(m) = exp(g) / sum. The error left
      // is about the square of the Halley step's, itself ~(d / s)^3 <= 1e-6.
      {
        const double d = sn - s;
        double tsum = 0.0, tsa = 0.0, total = 0.0;
        for (int j = 0; j < n; ++j) {
          c[j].t *= exp_series(-0.5 * c[j].a * d);
          tsum += c[j].t;
          tsa += c[j].t * c[j].a;
        }
        const double em = exp_series(g) / sum;
        const double e = 2.0 * (em * tsum - 1.0) / (em * tsa);  // -H / H'
        sn += e;
        for (int j = 0; j < n; ++j) total += c[j].t *= 1.0 - 0.5 * c[j].a * e;
        const double inv = 1.0 / total;  // at the root they sum to 1
        for (int j = 0; j < n; ++j) c[j].t *= inv;
        return sn;
      }
    }
    if (done && (sn > s_max || (std::abs(sn - s) <= 1e-4 * sn) || hi - lo <= 1e-15 * hi)) {
      // Afresh at sn (large steps: the factors could overflow against an underflowed term).
      double mm = -kInf, total = 0.0;
      for (int j = 0; j < n; ++j) mm = std::max(mm, c[j].h - 0.5 * c[j].a * sn);
      for (int j = 0; j < n; ++j) total += c[j].t = std::exp(c[j].h - 0.5 * c[j].a * sn - mm);
      // total = 0 only past s_max, where every exp(-a_j s / 2) underflows anyway.
      const double inv = total > 0.0 ? 1.0 / total : 0.0;
      for (int j = 0; j < n; ++j) c[j].t *= inv;
      return sn;
    }
    s = sn;
  }
  return s;
}

// Per-component cos / sin of alpha_k and the reciprocals of D_k = c^2 + kap^2 s^2, E_k = c^2 +
// kap s^2 and (with_f, for tau itself) F_k = c^2 + mu s^2 for the direction (cs, sn).
template <int N>
void rotate(StarComp* c, int n_dyn, double cs, double sn, bool with_f) {
  const int n = N > 0 ? N : n_dyn;  // N > 0: the loops unroll
  for (int k = 0; k < n; ++k) {
    StarComp& ck = c[k];
    const double ca = cs * ck.ct + sn * ck.st, sa = sn * ck.ct - cs * ck.st;
    const double c2 = ca * ca, s2 = sa * sa;
    ck.ca = ca;
    ck.sa = sa;
    // One division for the three reciprocals (D, E, F lie in [1, kap^2]: no overflow).
    const double dd = c2 + ck.kap2 * s2, ee = c2 + ck.kap * s2;
    ck.dd = dd;
    if (with_f && ck.sw > 0.0) {
      const double ff = c2 + ck.mu * s2, x = 1.0 / (dd * ee * ff);
      ck.idd = ee * ff * x;
      ck.ie = dd * ff * x;
      ck.iff = dd * ee * x;
    } else {
      const double x = 1.0 / (dd * ee);
      ck.idd = ee * x;
      ck.ie = dd * x;
    }
  }
}

// tau(theta) - theta (after rotate): with tan psi = kap tan alpha, tan(psi - alpha) = (kap - 1)
// s c / (c^2 + kap s^2); the shadow's term likewise with mu.
template <int N>
double tau_offset(const StarComp* c, int n_dyn) {
  const int n = N > 0 ? N : n_dyn;  // N > 0: the loops unroll
  double t = 0.0;
  for (int k = 0; k < n; ++k) {
    const StarComp& ck = c[k];
    const double sc = ck.sa * ck.ca;
    t += ck.cw * std::atan(ck.km1 * sc * ck.ie);
    if (ck.sw > 0.0) t += ck.sw * std::atan(ck.mum1 * sc * ck.iff);
  }
  return t;
}

// tau'(theta) (after rotate); with d2 and lam2 non-null also tau'' and lam^2, the squared inverse
// length over which tau' changes (the third derivative of psi_k is ~2 (kap^2 - 1) / D_k times
// psi_k': ~2 kap^2 in the core of a needle, ~2 / alpha^2 outside it).
template <int N>
double tau_deriv(const StarComp* c, int n_dyn, double* d2, double* lam2) {
  const int n = N > 0 ? N : n_dyn;  // N > 0: the loops unroll
  double t1 = 0.0, t2 = 0.0, l2 = 0.0;
  for (int k = 0; k < n; ++k) {
    const StarComp& ck = c[k];
    const double sc2 = 2.0 * ck.sa * ck.ca;
    const double p1 = ck.cw * ck.kap * ck.idd;  // c_k psi_k'
    t1 += p1;
    if (d2 != nullptr) {
      const double r = ck.k2m1 * ck.idd;
      t2 -= p1 * r * sc2;
      l2 += p1 * (r + 1.0);
    }
    if (ck.sw > 0.0) {  // D of the shadow is c^2 + mu^2 s^2 = E
      const double m1 = ck.sw * ck.mu * ck.ie;
      t1 += m1;
      if (d2 != nullptr) {
        const double r = ck.km1 * ck.ie;
        t2 -= m1 * r * sc2;
        l2 += m1 * (r + 1.0);
      }
    }
  }
  if (d2 != nullptr) {
    *d2 = t2;
    *lam2 = l2 / t1;
  }
  return t1;
}

// Rotates the unit vector (c, sn) by a small angle d (|d| <= 1e-2: the Taylor series below are
// then exact to ~1e-18).
void turn(double d, double* c, double* sn) {
  const double d2 = d * d;
  const double cd = 1.0 - 0.5 * d2 * (1.0 - d2 / 12.0 * (1.0 - d2 / 30.0));
  const double sd = d * (1.0 - d2 / 6.0 * (1.0 - d2 / 20.0));
  const double c0 = *c;
  *c = c0 * cd - *sn * sd;
  *sn = *sn * cd + c0 * sd;
}

// theta in [lo, hi] with tau(theta) = target (tau(lo) <= target <= tau(hi)) by safeguarded Newton
// (the rule of rtsafe, Press et al., Numerical Recipes, 9.4: bisect when Newton leaves the bracket
// or does not halve the step, else it cycles between the flanks of a steep needle) from `guess`.
// The last step, with its second-order correction, is taken without a new evaluation of tau once
// the residual it leaves, ~tau''' |d|^3 / 6 <= tau' lam^2 |d|^3 / 3, is below 1e-11 (and lam |d|
// <= 1e-2, where these estimates hold). On return c's terms
// describe the direction returned, *dtau is tau' there and *d2tau tau'' at the last evaluation.
template <int N>
double solve_theta(StarComp* c, int n_dyn, double target, double lo, double hi, double guess,
                   double* dtau, double* d2tau) {
  const int n = N > 0 ? N : n_dyn;  // N > 0: the loops unroll
  double theta = std::clamp(guess, lo, hi);
  double cs = std::cos(theta), sn = std::sin(theta);
  double step_old = hi - lo;
  for (int it = 0; it < 200; ++it) {
    rotate<N>(c, n, cs, sn, true);
    const double f = theta + tau_offset<N>(c, n) - target;
    double d2 = 0.0, lam2 = 0.0;
    const double d1 = tau_deriv<N>(c, n, &d2, &lam2);
    if (f == 0.0) {
      *dtau = d1;
      *d2tau = d2;
      return theta;
    }
    if (f > 0.0) {
      hi = theta;
    } else {
      lo = theta;
    }
    double d = -f / d1;
    if (!(theta + d > lo && theta + d < hi) || 2.0 * std::abs(d) > step_old) {
      step_old = 0.5 * (hi - lo);
      theta = 0.5 * (lo + hi);
      cs = std::cos(theta);
      sn = std::sin(theta);
      if (hi - lo <= 1e-15) break;
      continue;
    }
    step_old = std::abs(d);
    const double ad = std::abs(d);
    const bool last = lam2 * ad * ad * ad * d1 <= 3e-11 && lam2 * ad * ad <= 1e-4;
    if (last) d -= 0.5 * d2 * d * d / d1;  // second order: the inverse function's curvature
    if (std::abs(d) <= 1e-2) {
      turn(d, &cs, &sn);
    } else {
      cs = std::cos(theta + d);
      sn = std::sin(theta + d);
    }
    theta += d;
    *d2tau = d2;  // at the last evaluation (only a guess for the next level: no need to update)
    if (last) break;
  }
  rotate<N>(c, n, cs, sn, false);
  *dtau = tau_deriv<N>(c, n, nullptr, nullptr);
  return theta;
}

// The integrand G at the direction prepared by solve_theta (tau' there: dtau), with the root s
// warm-started at s_guess; fills the node's s, ds / dtheta and tau'.
template <int N>
double star_g(StarComp* c, int n_dyn, double log_n, double wsum, double s_guess, double dtau,
              StarNode* node) {
  const int n = N > 0 ? N : n_dyn;  // N > 0: the loops unroll
  for (int k = 0; k < n; ++k) {
    c[k].a = c[k].dd * c[k].isl2;  // q_k
    c[k].ia = c[k].idd * c[k].sl2;
  }
  const double s = star_root<N>(c, n, log_n, s_guess);
  double num = 0.0, tq = 0.0, tdq = 0.0;
  for (int k = 0; k < n; ++k) {
    const StarComp& ck = c[k];
    // exp(-q_k s / 2) = T_k exp(-h_k), T_k = exp(h_k - q_k s / 2) from the root.
    const double x = ck.eh < kInf ? ck.t * ck.eh : std::exp(-0.5 * ck.a * s);
    num += ck.w * ck.kap * ck.idd * (1.0 - x);  // w_k psi_k' m_k
    tq += ck.t * ck.a;
    tdq += ck.t * ck.isl2 * 2.0 * ck.k2m1 * ck.sa * ck.ca;  // T_k q_k'
  }
  node->s = s;
  node->ds = tq > 0.0 ? -s * tdq / tq : 0.0;  // implicit differentiation of the root equation
  node->dtau = dtau;
  return num / (wsum * dtau);
}

template <int N>
double star_level_n(Work& w, double log_c) {
  const int n = static_cast<int>(w.comps.size());
  const double log_n = std::log(static_cast<double>(n));
  w.star.resize(n);
  StarComp* c = w.star.data();
  double wsum = 0.0, tsum = 0.0;
  for (int k = 0; k < n; ++k) {
    const Comp& ck = w.comps[k];
    StarComp& sk = c[k];
    wsum += ck.w;
    sk.ct = ck.ct;
    sk.st = ck.st;
    sk.h = ck.lam - log_c;
    sk.eh = sk.h > -600.0 ? std::exp(-sk.h) : kInf;  // inf: compute exp(-q s / 2) directly
    sk.kap = ck.sl / ck.ss;
    sk.kap2 = sk.kap * sk.kap;
    sk.mu = std::sqrt(sk.kap);
    sk.km1 = sk.kap - 1.0;
    sk.k2m1 = sk.kap2 - 1.0;
    sk.mum1 = sk.mu - 1.0;
    sk.sl2 = ck.sl * ck.sl;
    sk.isl2 = 1.0 / sk.sl2;
    sk.w = ck.w;
    sk.cw = std::max(ck.w, kTauFloor);
    sk.sw = sk.kap > kShadowKappa ? sk.cw : 0.0;
    tsum += sk.cw + sk.sw;
  }
  for (int k = 0; k < n; ++k) {
    c[k].cw /= tsum;
    c[k].sw /= tsum;
  }
  auto& nodes = w.nodes;
  auto& next = w.next;
  nodes.resize(kStarStart);
  // First level: theta_0 = 0, then sequentially tau_i = tau_0 + pi i / M.
  rotate<N>(c, n, 1.0, 0.0, true);
  const double tau0 = tau_offset<N>(c, n);
  double d2 = 0.0, lam2 = 0.0;
  double sum = star_g<N>(c, n, log_n, wsum, 0.0, tau_deriv<N>(c, n, &d2, &lam2), &nodes[0]);
  nodes[0].theta = 0.0;
  nodes[0].d2tau = d2;
  const double step = kPi / kStarStart;
  for (int i = 1; i < kStarStart; ++i) {
    const StarNode& p = nodes[i - 1];
    // Second-order guess: theta(tau) has derivatives 1 / tau' and -tau'' / tau'^3.
    const double u = step / p.dtau;
    const double guess = p.theta + u - 0.5 * p.d2tau * u * u / p.dtau;
    double dtau = 0.0, d2tau = 0.0;
    const double th = solve_theta<N>(c, n, tau0 + step * i, p.theta, kPi, guess, &dtau, &d2tau);
    sum += star_g<N>(c, n, log_n, wsum, p.s + p.ds * u, dtau, &nodes[i]);
    nodes[i].theta = th;
    nodes[i].d2tau = d2tau;
  }
  double level = sum / kStarStart;
  for (int m = kStarStart; 2 * m <= kStarMaxNodes; m *= 2) {
    // The tau-midpoints of the m nodes, from cubic Hermite guesses on the two neighbours.
    const double dt = kPi / m;
    next.resize(2 * m);
    double add = 0.0;
    for (int i = 0; i < m; ++i) {
      const StarNode& a = nodes[i];
      StarNode b = nodes[(i + 1) % m];
      if (i + 1 == m) b.theta += kPi;
      const double guess = 0.5 * (a.theta + b.theta) + 0.125 * dt * (1.0 / a.dtau - 1.0 / b.dtau);
      const double s_guess = 0.5 * (a.s + b.s) + 0.125 * dt * (a.ds / a.dtau - b.ds / b.dtau);
      StarNode& mid = next[2 * i + 1];
      double dtau = 0.0, d2tau = 0.0;
      const double th =
          solve_theta<N>(c, n, tau0 + dt * (i + 0.5), a.theta, b.theta, guess, &dtau, &d2tau);
      add += star_g<N>(c, n, log_n, wsum, std::max(s_guess, 0.0), dtau, &mid);
      mid.theta = th;
      mid.d2tau = d2tau;
      next[2 * i] = a;
    }
    const double finer = 0.5 * (level + add / m);
    const double diff = std::abs(finer - level);
    const bool done = diff <= (2 * m >= 64 ? kStarTol : 2 * m >= 32 ? kStarTolEarly : 0.0);
    level = finer;
    nodes.swap(next);
    if (done) break;
  }
  return level;
}

// star_level with the component loops unrolled for the usual sizes.
double star_level(Work& w, double log_c) {
  switch (w.comps.size()) {
    case 2:
      return star_level_n<2>(w, log_c);
    case 3:
      return star_level_n<3>(w, log_c);
    case 4:
      return star_level_n<4>(w, log_c);
    case 5:
      return star_level_n<5>(w, log_c);
    default:
      return star_level_n<0>(w, log_c);
  }
}

// ---- general means: vertical slices ------------------------------------------------------------

constexpr double kSliceTol = 1e-9;  // |K15 - G7| per panel (absolute)

// On a vertical line y1 = const every component is a Gaussian bump in y2 (below: y):
// ln(w_j N_j(y1, y)) - ln c = H_j - a_j (y - ctr_j)^2 / 2, with the terms in w.H, w.a, w.ctr.
// line_f: ln p - ln c at y, and its derivative in y.
double line_f(Work& w, int n, double y, double* deriv) {
  double* t = w.terms.data();
  double m = -kInf;
  for (int j = 0; j < n; ++j) {
    const double d = y - w.ctr[j];
    m = std::max(m, t[j] = w.H[j] - 0.5 * w.a[j] * d * d);
  }
  if (!(m > -kInf)) {
    *deriv = 0.0;
    return -kInf;
  }
  double sum = 0.0, dsum = 0.0;
  for (int j = 0; j < n; ++j) {
    const double ej = std::exp(t[j] - m);
    sum += ej;
    dsum -= ej * w.a[j] * (y - w.ctr[j]);
  }
  *deriv = dsum / sum;
  return m + std::log(sum);
}

// The boundary between lo and hi, where line_f changes sign (flo = line_f(lo)): safeguarded
// Newton (the rtsafe rule, see solve_theta) to ~1e-13 (1 + |y|) (the density along the line is at
// most 1 / (sqrt(2 pi) sigma_min): the mass error stays below ~1e-10 for sigma_min = 1e-3).
double line_root(Work& w, int n, double lo, double flo, double hi) {
  const bool lo_in = flo >= 0.0;
  double y = 0.5 * (lo + hi), step_old = hi - lo;
  for (int it = 0; it < 200; ++it) {
    double df = 0.0;
    const double fy = line_f(w, n, y, &df);
    if (fy == 0.0) return y;
    if ((fy > 0.0) == lo_in) {
      lo = y;
    } else {
      hi = y;
    }
    const double tol = 1e-13 * (1.0 + std::abs(y));
    if (hi - lo <= tol) break;
    const double next = y - fy / df;
    if (next > lo && next < hi && 2.0 * std::abs(next - y) <= step_old) {
      step_old = std::abs(next - y);
      y = next;
      if (step_old <= tol) return y;
    } else {
      step_old = 0.5 * (hi - lo);
      y = 0.5 * (lo + hi);
    }
  }
  return 0.5 * (lo + hi);
}

// An extremum of line_f in (lo, hi), where its derivative changes sign: bisection on the sign
// of the derivative (40 halvings: 1e-12 of the bracket, enough to tell the side there).
double line_extremum(Work& w, int n, double lo, double hi) {
  double dlo = 0.0;
  (void)line_f(w, n, lo, &dlo);
  for (int it = 0; it < 40; ++it) {
    const double mid = 0.5 * (lo + hi);
    double dm = 0.0;
    (void)line_f(w, n, mid, &dm);
    if ((dm > 0.0) == (dlo > 0.0)) {
      lo = mid;
    } else {
      hi = mid;
    }
  }
  return 0.5 * (lo + hi);
}

// The intervals of {y : p(y1, y) >= c} (the terms prepared in w), in increasing order, into
// w.ivl as (start, end) pairs; returns their number. With n components of positive weight,
// p >= c needs one term >= c / n and holds where one term >= c: the set contains the "inner"
// intervals |y - ctr_j| <= sqrt(2 H_j / a_j) and lies in the "outer" ones |y - ctr_j| <=
// sqrt(2 (H_j + ln n) / a_j): the side is known except on outer-minus-inner pieces. There the
// terms that matter (those above 1e-6 c / n somewhere on the piece: their "significance"
// intervals, which are further break points, cover it) set the scale: the piece is sampled at
// steps <= 1 / (2 sqrt(a_max)) (half the narrowest such width) and every change of sign is
// refined; where p has an extremum between two samples on the same side (its derivative changes
// sign) the extremum is located and checked too (a small region around a mode of the slice).
// (A narrow term just outside its outer interval can still dominate the sum: the outer
// intervals alone do not bound the scale of p there.)
constexpr double kLogSignificant = 13.815510557964274;  // ln 1e6

int line_intervals(Work& w, int n, double log_n) {
  const double* H = w.H.data();
  const double* a = w.a.data();
  const double* ctr = w.ctr.data();
  double* inner = w.inner.data();  // half-widths, -1 when the interval is empty
  double* outer = w.outer.data();
  double* sig = w.sig.data();
  double* pts = w.pts.data();
  int m = 0;
  for (int j = 0; j < n; ++j) {
    inner[j] = outer[j] = sig[j] = -1.0;
    if (!(H[j] + log_n + kLogSignificant > 0.0)) continue;
    sig[j] = std::sqrt(2.0 * (H[j] + log_n + kLogSignificant) / a[j]);
    pts[m++] = ctr[j] - sig[j];
    pts[m++] = ctr[j] + sig[j];
    if (!(H[j] + log_n > 0.0)) continue;
    outer[j] = std::sqrt(2.0 * (H[j] + log_n) / a[j]);
    pts[m++] = ctr[j] - outer[j];
    pts[m++] = ctr[j] + outer[j];
    if (H[j] > 0.0) {
      inner[j] = std::sqrt(2.0 * H[j] / a[j]);
      pts[m++] = ctr[j] - inner[j];
      pts[m++] = ctr[j] + inner[j];
    }
  }
  if (m == 0) return 0;
  std::sort(pts, pts + m);
  int count = 0;
  bool inside = false;  // left of every outer interval p < c
  double start = 0.0, prev_y = pts[0], prev_f = -1.0, prev_df = 0.0;
  bool prev_eval = false;
  auto flip = [&](double rho) {  // the side changes at rho
    if (!inside) {
      start = rho;
    } else {
      w.ivl[2 * count] = start;
      w.ivl[2 * count + 1] = rho;
      ++count;
    }
    inside = !inside;
  };
  auto visit = [&](double y, double f, double df, bool evaluated) {
    const bool in = f >= 0.0;
    const bool both = evaluated && prev_eval && y > prev_y;
    if (in != inside) {
      flip(both ? line_root(w, n, prev_y, prev_f, y) : y);
    } else if (both && (in ? prev_df < 0.0 && df > 0.0 : prev_df > 0.0 && df < 0.0)) {
      // The same side at both samples but an extremum of p between them (its derivative changes
      // sign): a small excursion to the other side would be missed. Locate the extremum.
      const double ye = line_extremum(w, n, prev_y, y);
      double de = 0.0;
      const double fe = line_f(w, n, ye, &de);
      if ((fe >= 0.0) != in) {
        flip(line_root(w, n, prev_y, prev_f, ye));
        flip(line_root(w, n, ye, fe, y));
      }
    }
    prev_y = y;
    prev_f = f;
    prev_df = df;
    prev_eval = evaluated;
  };
  for (int i = 0; i + 1 < m; ++i) {
    const double p = pts[i], q = pts[i + 1];
    if (!(q > p)) continue;
    const double mid = 0.5 * (p + q);
    bool in_inner = false, covered = false;
    double a_max = 0.0;
    for (int j = 0; j < n; ++j) {
      const double d = std::abs(mid - ctr[j]);
      in_inner = in_inner || d < inner[j];
      covered = covered || d < outer[j];
      if (d < sig[j]) a_max = std::max(a_max, a[j]);
    }
    if (in_inner || !covered) {  // the side is known on the whole segment
      const double f = in_inner ? 1.0 : -1.0;
      visit(p, f, 0.0, false);
      visit(q, f, 0.0, false);
      continue;
    }
    const int sub =
        static_cast<int>(std::clamp(std::ceil(2.0 * (q - p) * std::sqrt(a_max)), 1.0, 64.0));
    for (int s = 0; s <= sub; ++s) {
      const double y = s == sub ? q : p + (q - p) * s / sub;
      double df = 0.0;
      const double f = line_f(w, n, y, &df);
      visit(y, f, df, true);
    }
  }
  if (inside) {  // only by rounding at the last outer end
    w.ivl[2 * count] = start;
    w.ivl[2 * count + 1] = pts[m - 1];
    ++count;
  }
  return count;
}

// Break points at the modes of the mixture above the level: every connected part of {p >= c}
// holds a local mode, and a part around a mode that no component's own inner range covers can be
// narrower than the panels. The modes are the limits of the fixed-point ascent y <- (sum_k r_k
// P_k)^-1 sum_k r_k P_k mu_k (P_k = S_k^-1, r_k the responsibilities at y; each step increases
// p: Carreira-Perpinan, IEEE TPAMI 22, 2000) from every component mean. Near a mode m the part
// is about the ellipse (y - m)^T B (y - m) <= 2 (ln p(m) - ln c), B = -Hessian of ln p(m) =
// sum_k r_k (P_k - g_k g_k^T), g_k = P_k (mu_k - m): its y1-range and m_1 become break points.
void add_mode_breaks(Work& w, double log_c, double* breaks, int* nb) {
  const auto& comps = w.comps;
  const int n = static_cast<int>(comps.size());
  for (int start = 0; start < n && *nb + 3 <= kMaxBreaks; ++start) {
    double y0 = comps[start].mx, y1 = comps[start].my;
    double b00 = 0.0, b01 = 0.0, b11 = 0.0, log_p = -kInf;
    for (int it = 0; it < 500; ++it) {
      double tmax = -kInf;
      for (int k = 0; k < n; ++k) {
        const Comp& c = comps[k];
        w.terms[k] = c.lam - 0.5 * whitened2(c, y0 - c.mx, y1 - c.my);
        tmax = std::max(tmax, w.terms[k]);
      }
      double sum = 0.0;
      for (int k = 0; k < n; ++k) sum += w.terms[k] = std::exp(w.terms[k] - tmax);
      log_p = tmax + std::log(sum);
      double a00 = 0.0, a01 = 0.0, a11 = 0.0, v0 = 0.0, v1 = 0.0;
      b00 = b01 = b11 = 0.0;
      for (int k = 0; k < n; ++k) {
        const Comp& c = comps[k];
        const double r = w.terms[k] / sum;
        const double s00 = c.l00 * c.l00, s01 = c.l00 * c.l10, s11 = c.l10 * c.l10 + c.l11 * c.l11;
        const double idet = 1.0 / (s00 * s11 - s01 * s01);
        const double p00 = s11 * idet, p01 = -s01 * idet, p11 = s00 * idet;  // S_k^-1
        const double d0 = c.mx - y0, d1 = c.my - y1;
        const double g0 = p00 * d0 + p01 * d1, g1 = p01 * d0 + p11 * d1;
        a00 += r * p00;
        a01 += r * p01;
        a11 += r * p11;
        v0 += r * (p00 * c.mx + p01 * c.my);
        v1 += r * (p01 * c.mx + p11 * c.my);
        b00 += r * (p00 - g0 * g0);
        b01 += r * (p01 - g0 * g1);
        b11 += r * (p11 - g1 * g1);
      }
      const double adet = a00 * a11 - a01 * a01;
      const double n0 = (a11 * v0 - a01 * v1) / adet, n1 = (a00 * v1 - a01 * v0) / adet;
      const double step = std::hypot(n0 - y0, n1 - y1);
      y0 = n0;
      y1 = n1;
      if (!(step > 1e-12)) break;  // units: the largest sigma is 1
    }
    if (!(log_p >= log_c) || !std::isfinite(y0)) continue;
    breaks[(*nb)++] = y0;
    const double bdet = b00 * b11 - b01 * b01;
    if (b00 > 0.0 && bdet > 0.0) {
      const double e = std::sqrt(2.0 * (log_p - log_c) * b11 / bdet);  // (B^-1)_00 = b11 / det
      breaks[(*nb)++] = y0 - e;
      breaks[(*nb)++] = y0 + e;
    }
  }
}

// General means: level = int dy1 sum_k w_k int_{p(y1, .) >= c} N_k(y1, y) dy. On the slice,
// N_k(y1, y) = N(y1; mu_k1, l00_k^2) N(y; mu_k2 + l10_k u_k, l11_k^2), u_k = (y1 - mu_k1) /
// l00_k (S_k = L_k L_k^T): each component's mass over an interval is a difference of normal
// cdfs. The slice mass is smooth in y1 except where the boundary has a vertical tangent (a
// square-root kink) and vanishes outside the components' outer y1-ranges mu_k1 +- l00_k
// sqrt(2 (h_k + ln n)): those ranges (and the inner ones) are the initial panels of an adaptive
// Gauss-Kronrod quadrature, which refines towards the kinks.
double general_level(Work& w, double log_c) {
  const auto& comps = w.comps;
  const int n = static_cast<int>(comps.size());
  const double log_n = std::log(static_cast<double>(n));
  double breaks[kMaxBreaks];
  int nb = 0;
  for (int k = 0; k < n; ++k) w.h[k] = comps[k].lam - log_c;
  for (int k = 0; k < n && nb + 4 <= kMaxBreaks; ++k) {
    const Comp& c = comps[k];
    if (w.h[k] + log_n > 0.0) {
      const double r = c.l00 * std::sqrt(2.0 * (w.h[k] + log_n));
      breaks[nb++] = c.mx - r;
      breaks[nb++] = c.mx + r;
    }
    if (w.h[k] > 0.0) {
      const double r = c.l00 * std::sqrt(2.0 * w.h[k]);
      breaks[nb++] = c.mx - r;
      breaks[nb++] = c.mx + r;
    }
  }
  if (nb == 0) return 0.0;  // no term reaches c / n anywhere: the region is empty
  add_mode_breaks(w, log_c, breaks, &nb);
  std::sort(breaks, breaks + nb);
  constexpr double kInvSqrt2Pi = 0.39894228040143267794;
  constexpr double kSqrt1_2 = 0.70710678118654752440;
  auto slice = [&](double y1) {
    for (int k = 0; k < n; ++k) {
      const Comp& c = comps[k];
      const double u = (y1 - c.mx) / c.l00;
      w.H[k] = w.h[k] - 0.5 * u * u;
      w.ctr[k] = c.my + c.l10 * u;
      w.a[k] = 1.0 / (c.l11 * c.l11);
      w.marg[k] = c.w * kInvSqrt2Pi / c.l00 * std::exp(-0.5 * u * u);  // w_k N(y1; mu_k1, .)
    }

    const int count = line_intervals(w, n, log_n);
    double mass = 0.0;
    for (int i = 0; i < count; ++i) {
      const double lo = w.ivl[2 * i], hi = w.ivl[2 * i + 1];
      for (int k = 0; k < n; ++k) {
        if (w.marg[k] == 0.0) continue;
        const double sd = comps[k].l11;
        const double za = (lo - w.ctr[k]) / sd * kSqrt1_2, zb = (hi - w.ctr[k]) / sd * kSqrt1_2;
        // Phi(zb) - Phi(za) from the tail that keeps it accurate.
        const double d = za > 0.0 ? 0.5 * (std::erfc(za) - std::erfc(zb))
                                  : 0.5 * (std::erfc(-zb) - std::erfc(-za));
        mass += w.marg[k] * d;
      }
    }
    return mass;
  };
  double wsum = 0.0;
  for (const Comp& c : comps) wsum += c.w;
  return gk_integral(slice, breaks, nb, kSliceTol) / wsum;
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
    level = star_level(w, log_c);
  } else {
    level = general_level(w, log_c);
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
