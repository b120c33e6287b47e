// SPDX-License-Identifier: Apache-2.0
// HPD level, general means: vertical slices y1 = const, on each the intervals of {p >= c}
// (line_intervals, with its root finding line_root / line_extremum), each component's mass over
// them a difference of normal cdfs, the slices integrated by adaptive Gauss-Kronrod quadrature
// (gk_integral) from break points at the components' ranges and the mixture's modes
// (general_level). The definition of the level and the sources of the formulas: hpd.cc.
#include <algorithm>
#include <cmath>
#include <vector>

#include "detail/hpd_internal.h"

namespace kse::detail::hpd {
namespace {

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

// line_intervals' break points: the significance, outer and inner intervals of every term
// (half-widths into w.sig, w.outer, w.inner, -1 when empty; their ends into w.pts, unsorted);
// returns the number of ends.
int interval_breaks(Work& w, int n, double log_n) {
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
  return m;
}

// What the terms say at y = mid (the middle of a segment between break points): whether it lies
// in an inner interval (*in_inner: p >= c) or in an outer one (*covered: else p < c); returns the
// largest a_j of the terms significant there (0: none).
double segment_scale(const Work& w, int n, double mid, bool* in_inner, bool* covered) {
  const double* a = w.a.data();
  const double* ctr = w.ctr.data();
  const double* inner = w.inner.data();
  const double* outer = w.outer.data();
  const double* sig = w.sig.data();
  double a_max = 0.0;
  for (int j = 0; j < n; ++j) {
    const double d = std::abs(mid - ctr[j]);
    *in_inner = *in_inner || d < inner[j];
    *covered = *covered || d < outer[j];
    if (d < sig[j]) a_max = std::max(a_max, a[j]);
  }
  return a_max;
}

int line_intervals(Work& w, int n, double log_n) {
  const int m = interval_breaks(w, n, log_n);
  double* pts = w.pts.data();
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
    const double a_max = segment_scale(w, n, mid, &in_inner, &covered);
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

}  // namespace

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

}  // namespace kse::detail::hpd
