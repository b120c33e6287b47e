// SPDX-License-Identifier: Apache-2.0
// The evaluation of Table I, in one place: position_nees and evaluate_step (one step; the
// Tracker's rows call them too) and evaluate_track (a whole track against its ground truth:
// d_err, the credibility at the levels of Table I, paper's and exact, the ANEES, fix_error).
#include <Eigen/Cholesky>
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>

#include "kse/errors.h"
#include "kse/track.h"

namespace kse {

namespace {

constexpr double kNaN = std::numeric_limits<double>::quiet_NaN();
constexpr double kInf = std::numeric_limits<double>::infinity();

// The singular-P rule of position_nees: u the error component along an eigen-direction of
// eigenvalue lam; tol_l and tol_e the zero-variance and zero-error bounds.
double nees_term(double u, double lam, double tol_l, double tol_e) {
  if (lam > tol_l) return u * u / lam;
  return std::abs(u) <= tol_e ? 0.0 : kInf;
}

// The summaries of ev over the steps start..N-1 (NaN when start < 0: none initialised).
void summarise(TrackEvaluation& ev, Eigen::Index start) {
  if (start < 0) {
    ev.d_err = ev.anees = kNaN;
    ev.credibility.setConstant(kNaN);
    ev.credibility_exact.setConstant(kNaN);
    return;
  }
  const Eigen::Index m = ev.error.size() - start;
  ev.d_err = ev.error.tail(m).mean();
  ev.anees = ev.nees.tail(m).mean();
  for (int k = 0; k < 3; ++k) {
    ev.credibility(k) = static_cast<double>(ev.inside.col(k).tail(m).count()) / m;
    ev.credibility_exact(k) =
        static_cast<double>((ev.level_exact.tail(m).array() <= kCredibilityLevels[k]).count()) / m;
  }
}

}  // namespace

double position_nees(const Vec2& error, const Mat2& cov) {
  if (!error.allFinite() || !cov.allFinite()) return kNaN;
  Mat2 p = cov;
  if (p(0, 1) != p(1, 0)) p(0, 1) = p(1, 0) = 0.5 * (cov(0, 1) + cov(1, 0));
  // Eigenvalues l1 >= l2 in closed form (l2 = det / l1 keeps its relative accuracy).
  const double a = p(0, 0), b = p(1, 0), c = p(1, 1);
  const double m = 0.5 * (a + c), d = std::hypot(0.5 * (a - c), b);
  const double l1 = m + d;
  const double l2 = l1 > 0.0 ? (a * c - b * b) / l1 : m - d;
  const double tol_l = 1e-12 * std::max(l1, 0.0);
  if (l1 > 0.0 && l2 > tol_l) return error.dot(p.ldlt().solve(error));
  const double ang = 0.5 * std::atan2(2.0 * b, a - c);
  const double cs = std::cos(ang), sn = std::sin(ang);
  const double u1 = cs * error.x() + sn * error.y(), u2 = -sn * error.x() + cs * error.y();
  const double tol_e = 1e-9 * std::sqrt(std::max(l1, 0.0));
  return nees_term(u1, l1, tol_l, tol_e) + nees_term(u2, l2, tol_l, tol_e);
}

StepEvaluation evaluate_step(const Vec2& truth, const Vec2& estimate, const Mat2& cov,
                             const PositionDistribution& position) {
  StepEvaluation s;
  s.error = (truth - estimate).norm();
  if (position.mixture) {
    s.level = probability_level(*position.mixture, truth);
    s.level_exact = hpd_level(*position.mixture, truth);
  } else {
    s.level = s.level_exact = probability_level(position.gaussian, truth);
  }
  s.nees = position_nees(truth - estimate, cov);
  return s;
}

TrackEvaluation evaluate_track(
    const TrackResult& track,
    const Eigen::Ref<const Eigen::Matrix<double, Eigen::Dynamic, 2, Eigen::RowMajor>>& gt) {
  const Eigen::Index n = track.states.rows();
  const auto sz = static_cast<std::size_t>(n);
  KSE_CHECK(track.states.cols() == 5 && track.covs.size() == sz && track.initialized.size() == sz &&
                track.has_fix.size() == sz && track.position.size() == sz &&
                track.fixes.rows() == n,
            "track: must be a run_track result (its arrays of one length N)");
  KSE_CHECK(gt.rows() == n, "ground_truth: must have shape (N, 2) with N = "
                                << n << ", got " << gt.rows() << " rows");
  KSE_CHECK(gt.allFinite(), "ground_truth: must be finite");
  TrackEvaluation ev;
  ev.error = ev.level = ev.level_exact = ev.nees = Eigen::VectorXd::Zero(n);
  ev.inside = Eigen::Matrix<bool, Eigen::Dynamic, 3>::Constant(n, 3, false);
  Eigen::Index start = -1;
  double raw = 0.0;
  std::int64_t n_raw = 0;
  for (Eigen::Index i = 0; i < n; ++i) {
    const Vec2 g = gt.row(i).transpose();
    if (track.has_fix[i]) {
      raw += (g - track.fixes.row(i).transpose()).norm();
      ++n_raw;
    }
    if (!track.initialized[i]) continue;
    if (start < 0) start = i;
    const StepEvaluation s = evaluate_step(g, track.states.row(i).head<2>().transpose(),
                                           track.covs[i].topLeftCorner<2, 2>(), track.position[i]);
    ev.error(i) = s.error;
    ev.level(i) = s.level;
    ev.level_exact(i) = s.level_exact;
    ev.nees(i) = s.nees;
    for (int k = 0; k < 3; ++k) ev.inside(i, k) = s.level <= kCredibilityLevels[k];
  }
  if (n_raw > 0) ev.fix_error = raw / static_cast<double>(n_raw);
  summarise(ev, start);
  return ev;
}

}  // namespace kse
