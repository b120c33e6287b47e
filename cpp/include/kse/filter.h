// SPDX-License-Identifier: Apache-2.0
#pragma once
/// Filters of the paper's localisation pipeline (SS III-C): a square-root unscented Kalman filter
/// (SPF) and a Gaussian-sum filter (GSF) on the CTRV state s = [x, y, theta, v, theta_dot]
/// (eq. 11) with position measurements z = (x, y) + noise, chi2 gating (eq. 12) and GM gating
/// (eq. 15), and a runner that filters a whole traversal in one call. Units: metres, seconds,
/// radians; all positions in the inertial frame; noise mixtures arrive in the car frame.

#include <Eigen/Core>
#include <cstdint>
#include <functional>
#include <limits>
#include <optional>
#include <vector>

#include "kse/ctrv.h"
#include "kse/gmm.h"

namespace kse {

/// Scaled sigma points (Van der Merwe): lambda = alpha^2 (n + kappa) - n, points at
/// x +- sqrt(n + lambda) S_i. Requires alpha > 0, n + kappa > 0, all finite.
struct SigmaPointParams {
  double alpha = 0.5;  ///< spread of the points
  double beta = 2.0;   ///< prior knowledge of the distribution (2 = Gaussian)
  double kappa = 0.0;  ///< secondary scaling
};

/// How often the square-root form needed a repair (each repair keeps the filter finite and SPD).
struct FilterCounters {
  std::int64_t posterior_repairs = 0;   ///< update met an exactly singular posterior: pivot lifted
  std::int64_t predict_recoveries = 0;  ///< negative-weight downdate (beta < alpha^2) failed
  std::int64_t numerical_resets = 0;    ///< a non-finite result was discarded (step skipped)
  FilterCounters& operator+=(const FilterCounters& o);
};

/// The position part of a state distribution: H s and H P H^T (without measurement noise).
struct MeasurementPrediction {
  Vec2 mean = Vec2::Zero();
  Mat2 cov = Mat2::Identity();
};

/// Result of a measurement update: innovation nu = z - H x, its covariance S = H P H^T + R, the
/// normalised innovation squared nu^T S^-1 nu and the log predictive likelihood log N(nu; 0, S).
struct UpdateInfo {
  Vec2 innovation = Vec2::Zero();
  Mat2 innovation_cov = Mat2::Identity();
  double nis = 0.0;
  double log_likelihood = 0.0;
};

/// State vectors and matrices of the filters: N = 5 is the CTRV state; N = 7 appends a
/// time-correlated fix error (see BasicSquareRootUkf).
template <int N>
using VecN = Eigen::Matrix<double, N, 1>;
template <int N>
using MatN = Eigen::Matrix<double, N, N>;

/// Square-root UKF: keeps x and a lower-triangular factor S with P = S S^T and positive diagonal
/// (the Cholesky factor). Predict: sigma points through f, then QR of the weighted deviations
/// and the process-noise factor, plus a rank-one update; measurement update: the array form
/// (four plane rotations; no downdate, so it cannot lose positivity). H = [I2 0] always.
///
/// N = 5: s = [x, y, theta, v, theta_dot] (eq. 11). N = 7: s = [m_x, m_y, theta, v, theta_dot,
/// b_x, b_y] with b a first-order Gauss-Markov fix error (inertial frame) and m = (x, y) + b the
/// position the fixes measure, so that the fixes still observe the first two states (H = [I 0])
/// and the whole update and reduction machinery carries over; the vehicle position is m - b.
template <int N>
class BasicSquareRootUkf {
  static_assert(N == 5 || N == 7, "kse filters have 5 (CTRV) or 7 (CTRV + fix error) states");

 public:
  using Vec = VecN<N>;
  using Mat = MatN<N>;
  /// Starts from N(state, cov); cov is factored once here. Throws InvalidArgument unless the
  /// input is finite, cov is SPD and params are valid.
  BasicSquareRootUkf(const Vec& state, const Mat& cov, const SigmaPointParams& params = {});

  /// CTRV predict over dt > 0 with process noise Q = ctrv_process_noise(theta, dt, noise). With
  /// N = 7 the fix error b is held (its own dynamics are predict_fix_error) and m = p + b.
  void predict(double dt, const CtrvNoise& noise);
  /// Generic predict: sigma points through f, additive noise with factor sqrt_q (N x m, m <= N,
  /// Q = sqrt_q sqrt_q^T). Index 2 is treated as an angle (wrapped) in every residual.
  void predict(const std::function<Vec(const Vec&)>& f,
               const Eigen::Ref<const Eigen::MatrixXd>& sqrt_q);
  /// N = 7 only: predict() and predict_fix_error(phi, b_cov) in one unscented step (the same
  /// result, one QR).
  void predict(double dt, const CtrvNoise& noise, double phi, const Mat2& b_cov);
  /// N = 7 only: the fix error's Gauss-Markov step b' = phi b + w, w ~ N(0, (1 - phi^2) B), and
  /// m' = m - (1 - phi) b + w (exact: linear, square-root form by one QR). phi in [0, 1], B SPD.
  void predict_fix_error(double phi, const Mat2& b_cov);

  /// Predicted measurement distribution N(H x, H P H^T) with H = [I2 0].
  [[nodiscard]] MeasurementPrediction predict_measurement() const;
  /// The innovation statistics of z under measurement noise R, without updating.
  [[nodiscard]] UpdateInfo innovation(const Vec2& z, const Mat2& R) const;
  /// Kalman update with z = H s + N(0, R). Throws InvalidArgument unless z finite, R SPD.
  UpdateInfo update(const Vec2& z, const Mat2& R);

  /// If v < 0, re-parametrises to the equivalent (-v, theta + pi) (same motion, same position
  /// distribution): x' = J x + pi e_theta, P' = J P J^T with J = diag(1, 1, 1, -1, 1, ...); the
  /// factor stays lower-triangular with positive diagonal (row and column 3 negated). `force`
  /// flips whatever the sign of v. Returns whether it flipped.
  bool canonicalize_speed(bool force = false);

  [[nodiscard]] const Vec& state() const { return x_; }
  /// Lower-triangular factor S (P = S S^T), positive diagonal.
  [[nodiscard]] const Mat& factor() const { return s_; }
  /// P = S S^T, exactly symmetric.
  [[nodiscard]] Mat cov() const;
  [[nodiscard]] const SigmaPointParams& params() const { return params_; }
  [[nodiscard]] const FilterCounters& counters() const { return counters_; }

  /// Builds a filter from a mean and an existing lower-triangular factor (no validation of SPD
  /// beyond a positive diagonal), e.g. a factor kept from another filter or a merge.
  [[nodiscard]] static BasicSquareRootUkf from_factor(const Vec& state, const Mat& factor,
                                                      const SigmaPointParams& params);

 private:
  BasicSquareRootUkf() = default;
  void set_weights();
  template <class F>
  void predict_impl(const F& f, const Eigen::Ref<const Eigen::MatrixXd>& sqrt_q);
  // Takes the new mean and factor if finite; otherwise keeps the old ones (counted).
  void commit(const Vec& x_new, const Mat& s_new);

  Vec x_ = Vec::Zero();
  Mat s_ = Mat::Identity();
  SigmaPointParams params_;
  double gamma_ = 1.0, w0m_ = 0.0, wi_ = 0.0, w0c_extra_ = 0.0;  // extra = beta - alpha^2
  FilterCounters counters_;
};

/// The paper's SPF on the CTRV state.
using SquareRootUkf = BasicSquareRootUkf<5>;
/// SPF on the CTRV state plus a time-correlated fix error (see BasicSquareRootUkf).
using CorrelatedSquareRootUkf = BasicSquareRootUkf<7>;

/// Options of the Gaussian-sum filter's mixture reduction, applied after every update: drop
/// components with weight < prune_weight, then merge (moment matching) the pair with the
/// smallest dissimilarity (MergeCriterion) until at most max_components remain.
/// Dissimilarity used to pick the pair to merge. Runnalls (2007): the upper bound on the KL
/// discrepancy 0.5 [(wi + wj) log det P_ij - wi log det P_i - wj log det P_j], sensitive to
/// covariance differences. Salmond (1990): (wi wj / (wi + wj)) d^T P^-1 d with d the mean
/// difference and P the bank covariance (cheaper; ignores covariance differences).
enum class MergeCriterion { kRunnalls, kSalmond };

struct GsfOptions {
  int max_components = 6;      ///< cap on the bank size after reduction (>= 1)
  double prune_weight = 1e-5;  ///< normalised weight below which a component is dropped
  MergeCriterion merge = MergeCriterion::kRunnalls;  ///< which pair to merge first
};

/// One weighted component of the GSF bank.
template <int N>
struct BasicGsfComponent {
  double weight = 1.0;
  BasicSquareRootUkf<N> filter;
};
using GsfComponent = BasicGsfComponent<5>;

/// Gaussian-sum filter: a weighted bank of square-root UKF components. An update with a
/// K-component noise mixture forms every (component x noise component) pair, weighted by
/// prior weight x mixture weight x predictive likelihood, then reduces the bank.
template <int N>
class BasicGaussianSumFilter {
 public:
  using Vec = VecN<N>;
  using Mat = MatN<N>;
  using Component = BasicGsfComponent<N>;
  /// Starts with one component N(state, cov). Throws InvalidArgument on invalid input/options.
  BasicGaussianSumFilter(const Vec& state, const Mat& cov, const SigmaPointParams& params = {},
                         const GsfOptions& options = {});

  /// CTRV predict of every component.
  void predict(double dt, const CtrvNoise& noise);
  /// N = 7 only: the combined CTRV and fix-error predict of every component.
  void predict(double dt, const CtrvNoise& noise, double phi, const Mat2& b_cov);
  /// N = 7 only: BasicSquareRootUkf::predict_fix_error of every component.
  void predict_fix_error(double phi, const Mat2& b_cov);
  /// The predicted measurement mixture sum_j w_j N(H x_j, H P_j H^T).
  [[nodiscard]] Gmm2 predicted_measurement() const;
  /// Update with z = H s + v, v ~ noise (an inertial-frame mixture; its means are used).
  /// Returns the log predictive likelihood of z.
  double update(const Vec2& z, const Gmm2& noise);
  /// The same for a zero-mean noise mixture given as weights (> 0 or skipped) and inertial
  /// covariances, without building a Gmm2 (the runner's hot path).
  double update(const Vec2& z, const std::vector<double>& weights, const std::vector<Mat2>& covs);

  /// Flips the whole bank, (v, theta) -> (-v, theta + pi) in every component, when the bank's
  /// moment-matched speed is negative. Each component's flip is an exact re-parametrisation and
  /// the bank's moment-matched heading moves by exactly pi, so the car-frame noise rotated with
  /// it is unchanged (R(theta + pi) = -R(theta)): the flip changes no later result. Returns
  /// whether it flipped.
  bool canonicalize_speed();

  /// Moment-matched mean and covariance over the bank (eq. 9); theta averaged as residuals
  /// about the heaviest component and wrapped.
  [[nodiscard]] Vec mean() const;
  [[nodiscard]] Mat cov() const;
  /// mean() and cov() in one pass.
  void moments(Vec& mean, Mat& cov) const;
  /// Moment-matched (x, y) mean and covariance of the bank (the measured position H s):
  /// eq. (9) applied to position_mixture(), without building the mixture.
  [[nodiscard]] Gaussian2 position_condensed() const;
  /// The bank's position mixture sum_j w_j N(H x_j, H P_j H^T) (same as predicted_measurement).
  [[nodiscard]] Gmm2 position_mixture() const { return predicted_measurement(); }
  [[nodiscard]] const std::vector<Component>& components() const { return bank_; }
  /// Puts back a bank taken from components() of this filter (e.g. to undo an update); the
  /// counters keep counting. Throws InvalidArgument on an empty bank.
  void restore_components(const std::vector<Component>& bank);
  [[nodiscard]] int size() const { return static_cast<int>(bank_.size()); }
  /// Repairs summed over all components, plus merges and prunes done by the reduction.
  [[nodiscard]] FilterCounters counters() const;
  [[nodiscard]] std::int64_t merges() const { return merges_; }
  [[nodiscard]] std::int64_t prunes() const { return prunes_; }

 private:
  void reduce();
  void merge_to_cap(int n, int cap);
  double update_impl(const Vec2& z, const std::vector<double>& weights,
                     const std::vector<Vec2>* means, const std::vector<Mat2>& covs);
  std::vector<Component> bank_;
  std::vector<double> logw_, log_noise_w_;
  std::vector<Component> scratch_;
  // Reduction workspace (kept to avoid allocations per step): covariances, log-dets (N-D and of
  // the position block), pair costs and whether each is exact, each candidate's prior component
  // (-1 once merged across families), and the components still in the bank.
  std::vector<Mat> p_;
  std::vector<double> ld_, ld2_, cost_;
  std::vector<char> exact_;
  std::vector<int> parent_, live_;
  SigmaPointParams params_;
  GsfOptions options_;
  FilterCounters retired_;  // counters of components that were merged away
  std::int64_t merges_ = 0, prunes_ = 0;
};

/// The paper's GSF on the CTRV state.
using GaussianSumFilter = BasicGaussianSumFilter<5>;
/// GSF on the CTRV state plus a time-correlated fix error.
using CorrelatedGaussianSumFilter = BasicGaussianSumFilter<7>;

extern template class BasicSquareRootUkf<5>;
extern template class BasicSquareRootUkf<7>;
extern template class BasicGaussianSumFilter<5>;
extern template class BasicGaussianSumFilter<7>;

/// Which filter the runner uses.
enum class FilterKind { kSpf, kGsf };
/// Measurement gating (Table I): none, chi2 on the NIS (eq. 12), GM gating (eq. 15), or the
/// mixture chi2 gate (mixture_chi2_gate: a GM gate whose false-rejection rate is <= the level).
enum class GatingMode { kNone, kChi2, kGm, kMixtureChi2 };

/// Configuration of run_track. Initialisation: with initial_state, the filter starts at t[0]
/// from N(initial_state, initial_cov) and updates with the fix at step 0. Otherwise it starts at
/// an anchor fix a: the first fix that has a later fix b within init_window seconds at least
/// max(init_baseline, init_baseline_sigmas * sigma_a) metres away (sigma_a: the largest
/// standard deviation of a's condensed noise); position = z_a, heading = atan2(z_b - z_a),
/// speed = |z_b - z_a| / (t_b - t_a), theta_dot = 0, covariance propagated from the two fixes'
/// noise (plus the speed / heading change over t_b - t_a); steps before a copy the state at a
/// (initialized = 0). Without such a pair: a and the next fix, variances at least init_sigma_*.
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
  double max_predict_dt = 0.2;        ///< s, longer predictions are cut into equal sub-steps
  double reinit_gap = 5.0;            ///< s, a longer gap restarts the filter; inf = never
  bool canonical_speed = true;        ///< flip (v, theta) -> (-v, theta + pi) when v < 0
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
};

/// Output of run_track, one row per time stamp.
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
  std::int64_t n_restarts = 0;          ///< restarts after lost_rejections or a speed above max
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

/// The credibility levels of Table I.
inline constexpr double kCredibilityLevels[3] = {0.683, 0.954, 0.997};

/// Filters one traversal: t (N) strictly increasing; fixes (N, 2) with NaN rows = no fix;
/// mixtures (N*K, 4) rows (w, sigma_x, sigma_y, rho) in the car frame, step-major (row i*K + k),
/// rotated to inertial with the predicted heading; ground_truth (N, 2) or empty. SPF updates
/// with the condensed mixture (eq. 9); GSF with the mixture. Credibility: SPF by Mahalanobis
/// (chi2_2), GSF by the bank's position mixture (kse::probability_level). Weights must sum to 1
/// within 1e-6 (float32 network output) and are renormalised. Throws InvalidArgument naming the
/// argument.
[[nodiscard]] TrackResult run_track(
    const Eigen::Ref<const Eigen::VectorXd>& t,
    const Eigen::Ref<const Eigen::Matrix<double, Eigen::Dynamic, 2, Eigen::RowMajor>>& fixes,
    const Eigen::Ref<const Eigen::Matrix<double, Eigen::Dynamic, 4, Eigen::RowMajor>>& mixtures,
    const TrackConfig& config,
    const Eigen::Ref<const Eigen::Matrix<double, Eigen::Dynamic, 2, Eigen::RowMajor>>&
        ground_truth = Eigen::Matrix<double, 0, 2, Eigen::RowMajor>());

}  // namespace kse
