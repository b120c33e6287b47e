// SPDX-License-Identifier: Apache-2.0
#pragma once
// The online noise scale of the fixes (TrackConfig::noise_scale_window; docs/filters.md, "Noise
// scale"): a model trained in another domain states the right shape of a fix's error but often
// the wrong size (sigma 2-3x too small or too large). The runner multiplies every fix's noise
// covariance by s^2, s the maximum a-posteriori scale of the last W fixes' innovations:
//
//   s = argmax_{s in [lo, hi]}  sum_i log[(1 - eps) p_i(z_i; s) + eps u] - (ln s)^2 / (2 tau^2),
//   p_i(z; s) = sum_j sum_k a_ij w_ik N(z; mu_ij, P_ij + s^2 R_ik),
//
// with a_ij, mu_ij, P_ij the predicted measurement's components when fix i was offered (the SPF:
// one), w_ik, R_ik the fix's white noise mixture as the model gave it (inertial), eps = 1 % of
// fixes taken as outliers spread uniformly (density u) over a disc of 1 km radius, so that a
// wrong fix hundreds of metres off does not inflate the scale (the inlier/uniform-outlier
// likelihood of MLESAC, Torr & Zisserman, CVIU 2000), and a log-normal prior on s (tau = ln 2)
// that keeps s near 1 while few fixes are in. The maximum is found on a grid of ln s and refined
// by golden-section search (deterministic: the same samples give the same bits).
#include <Eigen/Core>
#include <algorithm>
#include <cmath>
#include <deque>
#include <vector>

#include "detail/mat2.h"
#include "kse/gmm.h"

namespace kse::detail {

// One fix as the noise-scale estimate keeps it.
struct ScaleSample {
  Vec2 z = Vec2::Zero();
  std::vector<double> a;  // the predicted measurement's weights
  std::vector<Vec2> mu;   // ... means
  std::vector<Mat2> p;    // ... covariances (without the fix's noise)
  std::vector<double> w;  // the fix's white noise weights
  std::vector<Mat2> r;    // ... covariances (inertial, unscaled)
};

inline constexpr double kScaleOutlierShare = 0.01;
inline constexpr double kScaleOutlierRadius = 1000.0;            // m
inline constexpr double kScalePriorSigma = 0.69314718055994531;  // ln 2, on ln s

// log[(1 - eps) p(z; s) + eps u] for s^2 = s2.
inline double scale_log_likelihood(const ScaleSample& q, double s2) {
  constexpr double kLog2Pi = 1.8378770664093453;
  double best = -std::numeric_limits<double>::infinity();
  std::vector<double> terms;
  terms.reserve(q.a.size() * q.w.size() + 1);
  for (std::size_t j = 0; j < q.a.size(); ++j) {
    const Vec2 d = q.z - q.mu[j];
    for (std::size_t k = 0; k < q.w.size(); ++k) {
      if (!(q.a[j] > 0.0) || !(q.w[k] > 0.0)) continue;
      const Mat2 c = q.p[j] + s2 * q.r[k];
      const double det = c(0, 0) * c(1, 1) - c(0, 1) * c(1, 0);
      if (!(det > 0.0)) continue;
      const double m =
          (c(1, 1) * d(0) * d(0) - 2.0 * c(0, 1) * d(0) * d(1) + c(0, 0) * d(1) * d(1)) / det;
      const double t = std::log(q.a[j] * q.w[k]) - kLog2Pi - 0.5 * std::log(det) - 0.5 * m;
      terms.push_back(t + std::log1p(-kScaleOutlierShare));
      best = std::max(best, terms.back());
    }
  }
  terms.push_back(std::log(kScaleOutlierShare) -
                  std::log(kPi * kScaleOutlierRadius * kScaleOutlierRadius));
  best = std::max(best, terms.back());
  double sum = 0.0;
  for (double t : terms) sum += std::exp(t - best);
  return best + std::log(sum);
}

// The objective of the MAP estimate at x = ln s.
inline double scale_objective(const std::deque<ScaleSample>& win, double x) {
  double f = -0.5 * (x / kScalePriorSigma) * (x / kScalePriorSigma);
  const double s2 = std::exp(2.0 * x);
  for (const ScaleSample& q : win) f += scale_log_likelihood(q, s2);
  return f;
}

// The MAP scale of the samples within [lo, hi] (1 where there are none): the best of 33 grid
// points in ln s, then 40 golden-section steps between its neighbours.
inline double estimate_noise_scale(const std::deque<ScaleSample>& win, double lo, double hi) {
  if (win.empty()) return std::clamp(1.0, lo, hi);
  const double a = std::log(lo), b = std::log(hi);
  constexpr int kGrid = 33;
  const double step = (b - a) / (kGrid - 1);
  int best = 0;
  double fbest = -std::numeric_limits<double>::infinity();
  for (int g = 0; g < kGrid; ++g) {
    const double f = scale_objective(win, a + step * g);
    if (f > fbest) {
      fbest = f;
      best = g;
    }
  }
  double l = a + step * std::max(best - 1, 0), h = a + step * std::min(best + 1, kGrid - 1);
  constexpr double kInvPhi = 0.61803398874989485;
  double x1 = h - kInvPhi * (h - l), x2 = l + kInvPhi * (h - l);
  double f1 = scale_objective(win, x1), f2 = scale_objective(win, x2);
  for (int it = 0; it < 40; ++it) {
    if (f1 >= f2) {
      h = x2;
      x2 = x1;
      f2 = f1;
      x1 = h - kInvPhi * (h - l);
      f1 = scale_objective(win, x1);
    } else {
      l = x1;
      x1 = x2;
      f1 = f2;
      x2 = l + kInvPhi * (h - l);
      f2 = scale_objective(win, x2);
    }
  }
  const double x = f1 >= f2 ? x1 : x2;
  // The grid point itself when the refinement found nothing better (a maximum at the bounds).
  return std::exp(std::max(f1, f2) >= fbest ? x : a + step * best);
}

}  // namespace kse::detail
