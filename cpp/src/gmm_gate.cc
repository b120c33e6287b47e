// SPDX-License-Identifier: Apache-2.0
// The gates (eqs. 12, 14-15): chi2_gate, gm_gate and mixture_chi2_gate, against a Gaussian or a
// mixture prediction.
#include <algorithm>
#include <cmath>

#include "detail/gmm_common.h"
#include "detail/gmm_internal.h"
#include "detail/mat2.h"
#include "kse/errors.h"
#include "kse/gmm.h"

namespace kse {
namespace {

using detail::mahalanobis2;
using detail::gmm::kInf;
using detail::gmm::symmetrized;

void check_level(double level) {
  KSE_CHECK(std::isfinite(level) && level >= 0.0 && level < 1.0,
            "reject_level: must satisfy 0 <= reject_level < 1, got " << level);
}

// chi2_2 gate threshold at rejection level 1 - alpha (infinite for level 0: never reject).
double gate_threshold(double level) { return level == 0.0 ? kInf : chi2_quantile(1.0 - level, 2); }

}  // namespace

// ---- gating -------------------------------------------------------------------------------------

Chi2GateResult chi2_gate(const Vec2& innovation, const Mat2& S, double reject_level) {
  KSE_CHECK(innovation.allFinite(), "innovation: must be finite");
  detail::check_covariance(S, "S");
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

}  // namespace kse
