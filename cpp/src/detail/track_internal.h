// SPDX-License-Identifier: Apache-2.0
#pragma once
// The pieces of run_track (private to libkse): the step noise in the inertial frame, the
// initialisation from the fixes (track_init.cc).
#include <Eigen/Core>
#include <cstdint>
#include <vector>

#include "detail/track_filter.h"
#include "kse/track.h"

namespace kse::detail {

using RowsX2 = Eigen::Matrix<double, Eigen::Dynamic, 2, Eigen::RowMajor>;
using RowsX4 = Eigen::Matrix<double, Eigen::Dynamic, 4, Eigen::RowMajor>;

// The noise mixture of step i, renormalised and rotated to inertial with heading; share of the
// dominant component's covariance goes to the correlated part, the rest stays white.
void fill_noise(const Eigen::Ref<const RowsX4>& mix, int i, int k_count, double heading,
                double share, StepNoise& out);
// fill_noise with the correlated part's size bounded by max_sigma (per axis, m).
void fill_noise(const Eigen::Ref<const RowsX4>& mix, int i, int k_count, double heading,
                double share, double max_sigma, StepNoise& out);

// diag of the init_sigma_* squared.
[[nodiscard]] Mat5 default_cov(const TrackConfig& c);

// A (re)start of the filter found in the fixes.
struct Start {
  Eigen::Index index = -1;  // -1: no fix at or after the search start
  Vec5 state = Vec5::Zero();
  Mat5 cov = Mat5::Identity();
  // The line fit p + (t - t_ref) vel over the fixes fit_from..index (fit_from = -1: none); the
  // bridge between fit_from and index reports it (not a filter posterior).
  Eigen::Index fit_from = -1;
  double t_ref = 0.0;
  Vec2 p = Vec2::Zero(), vel = Vec2::Zero();
  Mat2 cpp = Mat2::Zero(), cpv = Mat2::Zero(), cvv = Mat2::Zero();

  // State and covariance of the fit at time tt: position p + tau vel with its exact covariance;
  // heading, speed, yaw rate and their covariance as at the start (position uncorrelated).
  void bridge(double tt, Vec5& s, Mat5& c) const;
};

// The fixes and mixtures of one traversal (run_track's inputs, validated).
struct TrackInputs {
  const Eigen::Ref<const Eigen::VectorXd>& t;
  const Eigen::Ref<const RowsX2>& fixes;
  const Eigen::Ref<const RowsX4>& mix;
  int k_count;
  const std::vector<std::uint8_t>& has_fix;
};

// Initialisation from the fixes at or after `from` (TrackConfig): an anchor a with a partner b
// at least the baseline away within init_window; the covariance of (z_a, heading, speed) is the
// linearised propagation of the two fixes' noise, plus the model's change over t_b - t_a:
// the chord's heading is the heading at the midpoint (theta_a + theta_dot dt / 2) and the
// average speed the speed at the midpoint (v_a + a dt / 2). data_limited (optional): set to
// whether the answer could change if steps were appended after the last one (a scan ran into the
// end of the steps rather than out of its window): the Tracker decides a start only once it is
// false (or at the end of the drive), so that it decides what run_track decides on the whole.
// resume (optional, the Tracker's retries): where the anchor search goes on (find_anchor in
// track_init.cc); with stop_when_limited a limited search returns Start{} at once.
struct SearchResume {
  Eigen::Index candidate = 0;  // the first anchor candidate to try
  bool stop_when_limited = false;
};
[[nodiscard]] Start initialise(const TrackInputs& in, Eigen::Index from, const TrackConfig& c,
                               bool* data_limited = nullptr, SearchResume* resume = nullptr);

// The constant-velocity line z_j = p + (t_j - t_ref) vel + e_j through the fixes idx (at least
// two), t_ref the time of the last: generalised least squares with each fix's condensed noise
// R_j (inertial, rotated with the chord's heading), so the estimate's covariance is exactly the
// inverse of the normal matrix. chi2 is the residual sum_j r_j^T R_j^-1 r_j with dof = 2 k - 4
// degrees of freedom (chi2-distributed when the fixes lie on one line with noise R_j); start is
// the filter's start at idx.back() from that line (as the start from the fixes builds it), p and
// cpp the fitted position at t_ref and its covariance.
struct RunFit {
  Start start;
  double chi2 = 0.0;
  int dof = 0;
  Vec2 p = Vec2::Zero();
  Mat2 cpp = Mat2::Zero();
};
[[nodiscard]] RunFit fit_run(const TrackInputs& in, const std::vector<Eigen::Index>& idx,
                             const TrackConfig& c);

}  // namespace kse::detail
