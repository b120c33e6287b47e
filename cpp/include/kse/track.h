// SPDX-License-Identifier: Apache-2.0
#pragma once
/// Whole-traversal runner: the SPF or the GSF over fixes and car-frame noise mixtures, with chi2
/// gating (eq. 12), GM gating (eq. 15), time-correlated fix errors, lost-track restarts and the
/// evaluation of Table I (evaluate_track). Units: metres, seconds, radians; positions in the
/// inertial frame; noise mixtures arrive in the car frame.

#include <Eigen/Core>
#include <cstdint>
#include <limits>
#include <optional>
#include <vector>

#include "kse/ctrv.h"
#include "kse/gmm.h"
#include "kse/gsf.h"
#include "kse/sr_ukf.h"

namespace kse {

/// Which filter the runner uses.
enum class FilterKind { kSpf, kGsf };
/// Measurement gating (Table I): none, chi2 on the NIS (eq. 12), GM gating (eq. 15), or the
/// mixture chi2 gate (mixture_chi2_gate: a GM gate whose false-rejection rate is <= the level).
enum class GatingMode { kNone, kChi2, kGm, kMixtureChi2 };

/// Configuration of run_track. Initialisation: with initial_state, the filter starts at t[0]
/// from N(initial_state, initial_cov) and updates with the fix at step 0. Otherwise it starts at
/// an anchor fix a: the first fix whose following fixes within init_window seconds fit a
/// constant-velocity line (weights from each fix's dominant noise component, outliers left out by
/// a 99.9 % residual chi2 test) that covers at least init_baseline metres, with a fitted
/// velocity whose standard deviation is at most init_sigma_speed and init_sigma_heading * speed;
/// position, heading and speed come from that line, theta_dot = 0, covariance from the fit;
/// steps before a copy the state at a (initialized = 0). Without such a line: a and the next fix,
/// variances at least init_sigma_* (a single fix: heading variance pi^2, docs/filters.md).
/// Long predictions are cut into equal sub-steps of at most max_predict_dt; after a gap between
/// time stamps longer than reinit_gap the filter restarts as at the start (see docs/filters.md).
struct TrackConfig {
  FilterKind filter = FilterKind::kSpf;
  GatingMode gating = GatingMode::kNone;
  double reject_level = 0.0;  ///< 1 - alpha in [0, 1): 0 never rejects; 0.01, 0.025 in Table I
  CtrvNoise process_noise;    ///< accelerations and the yaw-rate correlation time
  SigmaPointParams sigma_points;
  GsfOptions gsf;
  std::optional<Vec5> initial_state;  ///< state at t[0]; none = from the first fix(es)
  std::optional<Mat5> initial_cov;    ///< none = diag of init_sigma_* squared
  double init_sigma_position = 10.0;  ///< m, used only with initial_state and no initial_cov
  double init_sigma_heading = 0.5;    ///< rad
  double init_sigma_speed = 2.0;      ///< m/s
  double init_sigma_yaw_rate = 0.1;   ///< rad/s
  double init_baseline = 5.0;         ///< m, least distance between the two initialising fixes
  double init_window = 10.0;          ///< s, most time between the two initialising fixes
  double max_predict_dt = 0.2;        ///< s, >= 1e-4; longer predictions are cut into sub-steps
  double reinit_gap = 5.0;            ///< s, a longer gap restarts the filter; inf = never
  /// A sub-stepped prediction (dt > max_predict_dt) adds the position covariance that sigma
  /// points miss: the second-order cross terms of (theta, v, theta_dot) over dt (docs/filters.md,
  /// "Sparse drives"; off by default: it overshoots for heading spreads beyond ~1 rad and did
  /// not lower the errors on the sparse drives). Shorter steps are unchanged.
  bool gap_cross_terms = false;
  bool canonical_speed = true;  ///< flip (v, theta) -> (-v, theta + pi) when v < 0
  /// Time-correlated fix errors (docs/filters.md): each fix's error is b + w, with b a
  /// first-order Gauss-Markov process of covariance error_share * R_dom (R_dom: the heaviest
  /// noise component, inertial) and correlation exp(-dt / error_tau) between steps, and w white
  /// with the mixture's covariances times (1 - error_share). 0 = the paper's white-noise filter.
  double error_share = 0.0;  ///< in [0, 1)
  double error_tau = 10.0;   ///< s, > 0 (inf: a constant bias)
  /// m, > 0: the correlated part's covariance is scaled down where tr/2 exceeds its square
  /// (a systematic error has a bounded size; an uncertain fix's wide covariance is not all
  /// systematic). inf = no bound.
  double error_max_sigma = std::numeric_limits<double>::infinity();
  /// Lost-track detection and restart (docs/filters.md): the filter restarts from the fixes
  /// after lost_rejections consecutive rejected fixes (0 = never), or when |v| exceeds
  /// max_speed; the initialisation rejects fix pairs that imply more than max_speed.
  int lost_rejections = 10;
  double max_speed = 60.0;  ///< m/s, > 0
  /// Consistent suspect fixes win (docs/filters.md): when at least consistent_fixes suspect
  /// fixes in a row (rejected, or outside the prediction's 99.9 % region under their dominant
  /// component) span at least consistent_span seconds and agree with each other (its fixes of
  /// the last consistent_span seconds, at least the last consistent_fixes: the residual
  /// chi2 of a constant-velocity line fitted through them, with their own noise, below its
  /// 99 % quantile) but not with the filter, the filter restarts at once from that line.
  /// 0 = never (and never with lost_rejections = 0, which turns every lost-track restart off);
  /// otherwise >= 3 (a line through two fixes always fits).
  int consistent_fixes = 3;
  double consistent_span = 2.0;  ///< s, >= 0
  /// Online noise scale (docs/filters.md, "Noise scale"): every fix's noise covariance is
  /// multiplied by s^2, s the maximum a-posteriori scale of the innovations of the last
  /// noise_scale_window fixes under the predicted measurement (a model from another domain whose
  /// sigma is 2-3x too small or too large), bounded to [noise_scale_min, noise_scale_max].
  /// 0 = off: the noise as the model states it (the paper's filters).
  int noise_scale_window = 0;
  double noise_scale_min = 0.25;  ///< in (0, 1]
  double noise_scale_max = 4.0;   ///< in [1, inf)
  /// Throws InvalidArgument naming the field ("reject_level: must lie in [0, 1), got 1") unless
  /// every rule above holds, including process_noise, sigma_points and gsf (their check()).
  /// run_track calls it first.
  void check() const;
};

/// The position distribution of one step, what evaluate_step scores the truth against: one
/// Gaussian (the SPF's vehicle position, or a row bridged by a start's line fit: both levels are
/// its chi2_2 level) or the GSF bank's position mixture (the paper's level probability_level of
/// the mixture, the exact level its hpd_level).
struct PositionDistribution {
  Gaussian2 gaussian;           ///< the Gaussian; with a mixture, the row's moments (unused)
  std::optional<Gmm2> mixture;  ///< the GSF bank's mixture; none: the Gaussian is the distribution
};

/// Output of run_track, one row per time stamp: the track, and what evaluate_track needs to score
/// it (fixes, position); with ground truth also the statistics of evaluate_track.
struct TrackResult {
  Eigen::MatrixXd states;                 ///< (N, 5) posterior mean at every step
  std::vector<Mat5> covs;                 ///< N posterior covariances
  std::vector<std::uint8_t> has_fix;      ///< fix available at the step
  std::vector<std::uint8_t> rejected;     ///< fix available but rejected by the gate
  std::vector<std::uint8_t> initialized;  ///< the filter was running at this step
  std::vector<std::uint8_t> reinit;       ///< the filter restarted here after a gap
  std::vector<std::uint8_t> coasted;      ///< prediction only, awaiting a re-initialisation
  Eigen::VectorXd nis;                    ///< NIS of the fix (NaN where there is none)
  std::int64_t n_fixes = 0;               ///< fixes offered to the filter (after start)
  std::int64_t n_rejected = 0;
  double n_r = 0.0;  ///< n_rejected / n_fixes (0 when n_fixes = 0)
  FilterCounters counters;
  std::int64_t merges = 0;              ///< GSF reduction merges
  std::int64_t n_reinit = 0;            ///< restarts after a gap longer than reinit_gap
  std::int64_t n_flips = 0;             ///< canonical (v, theta) flips (GSF: whole-bank flips)
  std::vector<std::uint8_t> restarted;  ///< the filter restarted here after losing the track
  std::int64_t n_restarts = 0;          ///< lost-track restarts, every cause
  /// The restart at this step came from consistent suspect fixes (consistent_fixes); these are
  /// also flagged in restarted and counted in n_restarts.
  std::vector<std::uint8_t> restarted_consistent;
  std::int64_t n_consistent_restarts = 0;
  /// (N) the noise scale s applied at each step (1 with noise_scale_window = 0).
  Eigen::VectorXd noise_scale;
  /// The guard of the summary: the longest run of consecutive rejected fixes; the median
  /// distance of the track from the fixes (steps with a fix, initialised) and the median
  /// distance of each fix from the time interpolation of its two neighbouring fixes (NaN with
  /// fewer than three fixes): a track further from the fixes than they are from each other
  /// does not follow them.
  std::int64_t longest_rejected_run = 0;
  double track_to_fixes = std::numeric_limits<double>::quiet_NaN();
  double fix_to_fix = std::numeric_limits<double>::quiet_NaN();
  /// (N, 2) the fixes as given (NaN rows: no fix), for evaluate_track's fix_error.
  Eigen::Matrix<double, Eigen::Dynamic, 2, Eigen::RowMajor> fixes;
  /// (N) each initialised step's position distribution (default-constructed at the others), for
  /// evaluate_track's levels.
  std::vector<PositionDistribution> position;
  // With ground truth: the fields of evaluate_track(*this, ground_truth) (TrackEvaluation),
  // which run_track calls; NaN / empty otherwise.
  /// With ground truth: mean |gt - fix| over the steps with a fix (the raw fixes' d_err).
  double fix_error = std::numeric_limits<double>::quiet_NaN();
  // With ground truth (empty otherwise); statistics over initialised steps only:
  bool has_ground_truth = false;
  Eigen::VectorXd error;                                  ///< (N) |gt - estimate|
  Eigen::VectorXd level;                                  ///< (N) probability level of the error
  Eigen::Matrix<bool, Eigen::Dynamic, 3> inside;          ///< level <= 0.683 / 0.954 / 0.997
  double d_err = 0.0;                                     ///< mean error
  Eigen::Vector3d credibility = Eigen::Vector3d::Zero();  ///< fractions inside
  /// Exact level: the mass of the filter's own position distribution that is denser than the
  /// truth (SPF: chi2_2 cdf of the Mahalanobis distance; GSF: the highest-density region of the
  /// position mixture, hpd_level), its fractions inside, the position NEES e^T P^-1 e of the
  /// moment-matched covariance and its mean over initialised steps (ANEES, 2 when consistent).
  Eigen::VectorXd level_exact;
  Eigen::Vector3d credibility_exact = Eigen::Vector3d::Zero();
  Eigen::VectorXd nees;
  double anees = 0.0;
};

/// The online noise scale's estimate (TrackConfig::noise_scale_window; docs/filters.md, "Noise
/// scale"): the maximum a-posteriori s in [lo, hi] of the fixes z_i under their predicted
/// measurements predicted_i (means and covariances, without the fix noise) plus s^2 times their
/// zero-mean noise mixtures noise_i (inertial), with 1 % of fixes taken as outliers uniform over a
/// 1 km disc and a log-normal prior on s (sigma ln 2); 1 without fixes. Throws InvalidArgument
/// unless the sizes agree and 0 < lo <= 1 <= hi < inf.
[[nodiscard]] double noise_scale_estimate(const std::vector<Vec2>& z,
                                          const std::vector<Gmm2>& predicted,
                                          const std::vector<Gmm2>& noise, double lo = 0.25,
                                          double hi = 4.0);

/// The credibility levels of Table I.
inline constexpr double kCredibilityLevels[3] = {0.683, 0.954, 0.997};

/// The position NEES e^T P^-1 e of one step: error e = truth - estimate, P the position
/// covariance (its off-diagonal averaged where the two differ). For a positive-definite P (the
/// smaller eigenvalue above 1e-12 times the larger) e.dot(P.ldlt().solve(e)). Otherwise P is
/// singular and nothing throws: an eigen-direction with eigenvalue <= 1e-12 times the largest
/// (negative ones included) counts as zero variance, and the error component along it
/// contributes 0 when at most 1e-9 times the largest standard deviation (the pseudo-inverse
/// NEES), +inf otherwise. NaN when e or P has a non-finite entry. (kse.eval.nees_position.)
[[nodiscard]] double position_nees(const Vec2& error, const Mat2& cov);

/// One step's evaluation against its true position (TrackEvaluation, TrackerRow).
struct StepEvaluation {
  double error = 0.0;        ///< |truth - estimate|
  double level = 0.0;        ///< the paper's probability level of the truth under position
  double level_exact = 0.0;  ///< the exact (highest-density) level
  double nees = 0.0;         ///< position_nees(truth - estimate, cov)
};

/// The evaluation of one step: estimate and cov the moment-matched position (the row's state and
/// covariance), position its distribution (PositionDistribution: one Gaussian gives
/// probability_level(gaussian, truth) for both levels; a mixture probability_level(mixture,
/// truth) and hpd_level(mixture, truth)). Throws InvalidArgument (from those) on a non-finite
/// truth or an invalid Gaussian.
[[nodiscard]] StepEvaluation evaluate_step(const Vec2& truth, const Vec2& estimate, const Mat2& cov,
                                           const PositionDistribution& position);

/// The statistics of Table I of one track against the ground truth (evaluate_track). Per step
/// (N) values at the initialised steps and 0 at the others; the summaries over the steps from
/// the first initialised one on (the start).
struct TrackEvaluation {
  Eigen::VectorXd error;                                  ///< |gt - estimate|
  Eigen::VectorXd level;                                  ///< the paper's level (StepEvaluation)
  Eigen::VectorXd level_exact;                            ///< the exact level
  Eigen::VectorXd nees;                                   ///< position NEES (position_nees)
  Eigen::Matrix<bool, Eigen::Dynamic, 3> inside;          ///< level <= kCredibilityLevels
  double d_err = 0.0;                                     ///< mean error
  Eigen::Vector3d credibility = Eigen::Vector3d::Zero();  ///< fractions inside (level)
  Eigen::Vector3d credibility_exact = Eigen::Vector3d::Zero();  ///< ... by level_exact
  double anees = 0.0;                                           ///< mean NEES (2 when consistent)
  /// Mean |gt - fix| over the steps with a fix (the raw fixes' d_err; NaN without fixes).
  double fix_error = std::numeric_limits<double>::quiet_NaN();
};

/// Scores a track (run_track's result, with or without ground truth) against the ground truth
/// (N, 2), finite: evaluate_step at every initialised step from the track's states, covs and
/// position, the summaries over the steps from the start on (NaN summaries when no step is
/// initialised), fix_error from the track's fixes. run_track with ground truth fills its fields
/// from this function, so evaluate_track(run_track(..., no ground truth), gt) gives them bit for
/// bit. Throws InvalidArgument naming the argument (track, ground_truth) on sizes that disagree.
[[nodiscard]] TrackEvaluation evaluate_track(
    const TrackResult& track,
    const Eigen::Ref<const Eigen::Matrix<double, Eigen::Dynamic, 2, Eigen::RowMajor>>&
        ground_truth);

/// Filters one traversal: t (N) strictly increasing; fixes (N, 2) with NaN rows = no fix;
/// mixtures (N*K, 4) rows (w, sigma_x, sigma_y, rho) in the car frame, step-major (row i*K + k),
/// rotated to inertial with the predicted heading; ground_truth (N, 2) or empty: with it, the
/// result's statistics are those of evaluate_track(result, ground_truth), which the runner calls
/// after the run (the filter never sees the ground truth). SPF updates
/// with the condensed mixture (eq. 9); GSF with the mixture. Credibility: SPF by Mahalanobis
/// (chi2_2), GSF by the bank's position mixture (kse::probability_level). Sigmas must be at
/// least 1e-6 m (a sharper fix would make the filter's covariance singular). Weights must sum to 1
/// within kWeightSumTol (1e-6: float32 network output) and are renormalised. Throws InvalidArgument
/// naming the argument.
///
/// error_sigma (N) or empty: the time-correlated fix-error part given per fix instead of as
/// error_share of the mixture. Each fix's error is then b + w, with w the mixture as given
/// (white) and b the Gauss-Markov part of covariance error_sigma[i]^2 I (isotropic, the same in
/// every frame; bounded by error_max_sigma) and correlation exp(-dt / error_tau). Entries must be
/// finite and >= 1e-6 m where there is a fix (ignored elsewhere); error_share must be 0 with it.
/// A start from the fixes reads each fix's total noise, the mixture plus error_sigma[i]^2 I.
[[nodiscard]] TrackResult run_track(
    const Eigen::Ref<const Eigen::VectorXd>& t,
    const Eigen::Ref<const Eigen::Matrix<double, Eigen::Dynamic, 2, Eigen::RowMajor>>& fixes,
    const Eigen::Ref<const Eigen::Matrix<double, Eigen::Dynamic, 4, Eigen::RowMajor>>& mixtures,
    const TrackConfig& config,
    const Eigen::Ref<const Eigen::Matrix<double, Eigen::Dynamic, 2, Eigen::RowMajor>>&
        ground_truth = Eigen::Matrix<double, 0, 2, Eigen::RowMajor>(),
    const Eigen::Ref<const Eigen::VectorXd>& error_sigma = Eigen::VectorXd());

}  // namespace kse
