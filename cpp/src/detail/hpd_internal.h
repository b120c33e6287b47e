// SPDX-License-Identifier: Apache-2.0
#pragma once
// Private to the HPD level (hpd.cc, hpd_star.cc, hpd_slice.cc; not installed): a mixture's
// components in the units of its largest sigma (Comp), the scratch of one mixture (Work) and the
// two quadratures that hpd.cc's level_of chooses between: star_level (all means equal) and
// general_level (general means).

#include <algorithm>
#include <cmath>
#include <cstddef>
#include <limits>
#include <vector>

namespace kse::detail::hpd {

inline constexpr double kInf = std::numeric_limits<double>::infinity();

// exp(-x / 2) is 0 in double beyond x = 1500: no radial mass there.
inline constexpr double kSMax = 1500.0;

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

// |L^-1 u|^2, scaled by the larger coordinate so that neither overflow nor inf - inf occurs:
// inf when the true value overflows (or u is not finite), never NaN.
inline double whitened2(const Comp& c, double ux, double uy) {
  const double scale = std::max(std::abs(ux), std::abs(uy));
  if (scale == 0.0) return 0.0;
  if (!std::isfinite(scale)) return kInf;
  const double vx = ux / scale, vy = uy / scale;
  const double z0 = vx / c.l00;
  const double z1 = (vy - c.l10 * z0) / c.l11;
  return (z0 * z0 + z1 * z1) * scale * scale;
}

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

// The level of the density ln c = log_c under w.comps (at least two components, all centred on
// the origin; w.resize() done): the common-centre quadrature (hpd_star.cc).
double star_level(Work& w, double log_c);

// The same for general means: vertical slices (hpd_slice.cc).
double general_level(Work& w, double log_c);

}  // namespace kse::detail::hpd
