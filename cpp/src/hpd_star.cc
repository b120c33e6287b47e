// SPDX-License-Identifier: Apache-2.0
// HPD level, common centre (all means equal, as in KSE-Net's rows): the region {p >= c} is
// star-shaped about the centre, the boundary radius on each ray is the root of a log-sum-exp
// equation (star_root), and the directions are integrated in the mixture's direction-quantile
// coordinate tau by the nested periodic trapezoid rule (star_level). The definition of the level
// and the sources of the formulas: hpd.cc.
#include <algorithm>
#include <cmath>
#include <vector>

#include "detail/hpd_internal.h"
#include "detail/mat2.h"

namespace kse::detail::hpd {
namespace {

using detail::kPi;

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

// star_root's last step in the usual case (every |a_j d| / 2 <= 0.1 and |g| <= 0.1 for the
// accepted step d = sn - s): the terms at sn from those at s (c[j].t = exp(h_j - a_j s / 2 - m),
// their sum `sum`), times exp(-a_j d / 2). exp(-x) and exp(g) by their Taylor series (errors
// below 3e-15 here), then one more Newton step on H(s) = sum_j T_j(s) - 1 from these terms,
// without an exponential: the terms at s are T_j = e_j exp(m), exp(m) = exp(g) / sum. The error
// left is about the square of the Halley step's, itself ~(d / s)^3 <= 1e-6. Returns the root.
template <int N>
double star_root_polish(StarComp* c, int n_dyn, double d, double sn, double g, double sum) {
  const int n = N > 0 ? N : n_dyn;  // N > 0: the loops unroll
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

// star_root's terms afresh at its root sn (after large steps, where the factors of
// star_root_polish could overflow against an underflowed term), normalised to sum 1.
template <int N>
void star_terms_at(StarComp* c, int n_dyn, double sn) {
  const int n = N > 0 ? N : n_dyn;  // N > 0: the loops unroll
  double mm = -kInf, total = 0.0;
  for (int j = 0; j < n; ++j) mm = std::max(mm, c[j].h - 0.5 * c[j].a * sn);
  for (int j = 0; j < n; ++j) total += c[j].t = std::exp(c[j].h - 0.5 * c[j].a * sn - mm);
  // total = 0 only past s_max, where every exp(-a_j s / 2) underflows anyway.
  const double inv = total > 0.0 ? 1.0 / total : 0.0;
  for (int j = 0; j < n; ++j) c[j].t *= inv;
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
      return star_root_polish<N>(c, n, sn - s, sn, g, sum);
    }
    if (done && (sn > s_max || (std::abs(sn - s) <= 1e-4 * sn) || hi - lo <= 1e-15 * hi)) {
      star_terms_at<N>(c, n, sn);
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

// The constants of the common-centre quadrature per component into w.star, the tau weights
// normalised (star_level explains them); returns the sum of the weights.
double star_setup(Work& w, double log_c) {
  const int n = static_cast<int>(w.comps.size());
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
  return wsum;
}

template <int N>
double star_level_n(Work& w, double log_c) {
  const int n = static_cast<int>(w.comps.size());
  const double log_n = std::log(static_cast<double>(n));
  const double wsum = star_setup(w, log_c);
  StarComp* c = w.star.data();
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

}  // namespace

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

}  // namespace kse::detail::hpd
