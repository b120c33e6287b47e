// SPDX-License-Identifier: Apache-2.0
// run_track's evaluation of Table I: per step the error, the probability levels and the NEES of
// the reported position against the ground truth; over the run d_err, the credibility at the
// levels of Table I (paper's and exact) and the ANEES.
#include <Eigen/Cholesky>

#include "detail/track_internal.h"

namespace kse::detail {

void evaluate_step(TrackResult& res, Eigen::Index i, const Vec2& g, const Vec2& est, const Mat2& pc,
                   double level, double level_exact) {
  res.error(i) = (g - est).norm();
  res.level(i) = level;
  res.level_exact(i) = level_exact;
  const Vec2 e = g - est;
  res.nees(i) = e.dot(pc.ldlt().solve(e));
  for (int k = 0; k < 3; ++k) res.inside(i, k) = res.level(i) <= kCredibilityLevels[k];
}

void summarise(TrackResult& res, Eigen::Index start) {
  const Eigen::Index m = res.error.size() - start;
  res.d_err = res.error.tail(m).mean();
  res.anees = res.nees.tail(m).mean();
  for (int k = 0; k < 3; ++k) {
    res.credibility(k) = static_cast<double>(res.inside.col(k).tail(m).count()) / m;
    res.credibility_exact(k) =
        static_cast<double>((res.level_exact.tail(m).array() <= kCredibilityLevels[k]).count()) / m;
  }
}

}  // namespace kse::detail
