// SPDX-License-Identifier: Apache-2.0
// run_track's evaluation of Table I over the run: d_err, the credibility at the levels of Table I
// (paper's and exact) and the ANEES (the Tracker evaluates each step, tracker.cc).
#include <Eigen/Cholesky>

#include "detail/track_internal.h"

namespace kse::detail {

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
