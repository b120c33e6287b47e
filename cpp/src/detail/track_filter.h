// SPDX-License-Identifier: Apache-2.0
#pragma once
// The runner's filter seam (private to libkse): one small interface that the SPF and the GSF,
// each with or without the time-correlated fix-error state, implement. run_track talks only to
// this interface, so a new filter is one new adapter here.
#include <memory>
#include <variant>
#include <vector>

#include "kse/gmm.h"
#include "kse/track.h"

namespace kse::detail {

// The noise of one step's fix, in the inertial frame: the white part's mixture (weights and
// covariances, (1 - share) R_k), its condensed covariance (eq. 9), and the covariance of the
// correlated part (share * R_dom, R_dom the heaviest component; zero when share = 0).
struct StepNoise {
  std::vector<double> w;
  std::vector<Mat2> cov_inertial;
  Mat2 condensed = Mat2::Zero();
  Mat2 correlated = Mat2::Zero();
  Mat2 dominant = Mat2::Zero();  // R_dom itself (before the share is split off)
};

// The predicted measurement a gate compares the fix with: one Gaussian (SPF) or a mixture (GSF).
using MeasurementPrior = std::variant<Gaussian2, Gmm2>;

// What a checkpoint keeps of a filter (the Tracker's to_bytes): per component its weight, mean
// and lower-triangular factor (one component for the SPF). A filter rebuilt from it predicts and
// updates bit for bit as the original (its repair counters and merges start again at zero).
struct FilterBank {
  std::vector<double> weight;
  std::vector<Eigen::VectorXd> mean;
  std::vector<Eigen::MatrixXd> factor;
};

class TrackFilter {
 public:
  virtual ~TrackFilter() = default;
  // CTRV predict over dt and, with the fix-error state, its Gauss-Markov step (correlation phi
  // over dt, covariance b_cov); phi and b_cov are ignored without that state.
  virtual void predict(double dt, const CtrvNoise& noise, double phi, const Mat2& b_cov) = 0;
  // Moment-matched heading of the prior (the car-to-inertial rotation of the noise).
  [[nodiscard]] virtual double heading() const = 0;
  // NIS of z under the condensed prediction plus the measurement noise r1, and plus r2.
  virtual void nis(const Vec2& z, const Mat2& r1, const Mat2& r2, double& nis1,
                   double& nis2) const = 0;
  // Moment-matched speed (the speed gate).
  [[nodiscard]] virtual double speed() const = 0;
  // The centre of the predicted measurement and the prediction the GM gates use.
  [[nodiscard]] virtual Vec2 measurement_mean() const = 0;
  [[nodiscard]] virtual MeasurementPrior measurement_prior() const = 0;
  virtual void update(const Vec2& z, const StepNoise& noise) = 0;
  // Keeps a copy of the filter's state / goes back to it (an update that is undone).
  virtual void save() = 0;
  virtual void restore() = 0;
  // The canonical (v, theta) flip; returns whether it flipped.
  virtual bool canonicalize() = 0;
  // Moments of the vehicle state [x, y, theta, v, theta_dot] (the fix error marginalised out).
  virtual void vehicle_moments(Vec5& mean, Mat5& cov) const = 0;
  // The distribution evaluate_step scores the true position against: the SPF's one Gaussian of
  // the vehicle position, the GSF's position mixture (its gaussian left to the caller).
  [[nodiscard]] virtual PositionDistribution position_distribution() const = 0;
  [[nodiscard]] virtual FilterCounters counters() const = 0;
  [[nodiscard]] virtual std::int64_t merges() const = 0;
  // The position covariance that sigma points miss over a long prediction (docs/filters.md,
  // "Sparse drives"): prepare from the state before the prediction over dt (OU time constant
  // tau), add after it (per GSF component).
  virtual void prepare_cross_terms(double dt, double tau) = 0;
  virtual void apply_cross_terms() = 0;
  // A copy (the Tracker's value semantics), the checkpoint of the bank, and the mixture of the
  // vehicle position (the SPF: its one Gaussian).
  [[nodiscard]] virtual std::unique_ptr<TrackFilter> clone() const = 0;
  [[nodiscard]] virtual FilterBank bank() const = 0;
  [[nodiscard]] virtual Gmm2 position_mixture() const = 0;
};

// The second-order cross terms of the position displacement over dt that the unscented
// transform misses: with u = (theta, v, theta_dot) = u0 + S_u xi, xi ~ N(0, I), the displacement
// d(u) has, to second order, the covariance J J^T + 1/2 sum_i H_ii H_ii^T + sum_{i<j} H_ij H_ij^T
// (H_ij = s_i^T (d^2 d) s_j, Gaussian fourth moments); sigma points along the columns s_i of the
// factor capture the first two terms (beta = 2), not the third. H_ij is the central mixed
// difference along s_i and s_j (exact for a quadratic d). Returns sum_{i<j} H_ij H_ij^T.
template <int N>
Mat2 position_cross_terms(const VecN<N>& x, const MatN<N>& s, double dt, double tau);

// The filter TrackConfig asks for, started at N(s0, p0); with `correlated` (error_share > 0 or a
// per-fix error_sigma) the fix error b ~ N(0, b0) is appended (independent of the vehicle
// state), m = p + b.
[[nodiscard]] std::unique_ptr<TrackFilter> make_track_filter(const TrackConfig& config,
                                                             const Vec5& s0, const Mat5& p0,
                                                             const Mat2& b0, bool correlated);

// The filter of make_track_filter rebuilt from a checkpoint of its bank (bank()).
[[nodiscard]] std::unique_ptr<TrackFilter> make_track_filter(const TrackConfig& config,
                                                             const FilterBank& bank,
                                                             bool correlated);

// The gate of TrackConfig::gating at reject_level: true = reject the fix. nis is the
// filter's NIS of z (chi2 gate); nu is z minus the predicted measurement's centre. statistic
// (optional): the gate's statistic, rejected when above 1 (GM gate: the distance over the sum
// of the two thresholds) or above the chi2 quantile (chi2 gate: the NIS; mixture chi2 gate: the
// least pair d2); NaN without a gate, inf for a non-finite innovation.
[[nodiscard]] bool gate_rejects(const TrackConfig& config, double nis, const Vec2& nu,
                                const StepNoise& noise, const TrackFilter& filter,
                                double* statistic = nullptr);

// The value above which the gate of TrackConfig rejects its statistic (TrackerRow's
// gate_threshold): 1 for gm, the chi2_2 quantile at 1 - reject_level for chi2 and mixture_chi2;
// NaN without a gate (gating none or reject_level 0).
[[nodiscard]] double gate_threshold(const TrackConfig& config);

}  // namespace kse::detail
