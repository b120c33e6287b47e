// SPDX-License-Identifier: Apache-2.0
#pragma once
/// Gaussian mixtures of the paper: the 2-D error mixture KSE-Net predicts (eqs. 3-5), its
/// condensation to one Gaussian (eqs. 8-9), rotation car -> inertial (docs/design.md), the 1-D
/// marginal along a direction (eq. 13) and its tail threshold (eq. 14).
///
/// Frames: a Gmm2 is frame-agnostic; KSE-Net's output is in the car frame (x lateral right,
/// y forward). Units: metres. Every constructor validates its input and throws
/// kse::InvalidArgument naming the argument and the rule.

#include <Eigen/Core>
#include <cstdint>
#include <vector>

namespace kse {

using Vec2 = Eigen::Vector2d;
using Mat2 = Eigen::Matrix2d;

/// Tolerance on sum(weights) == 1, for every mixture libkse accepts (Gmm1, Gmm2, mixture rows
/// (w, sigma_x, sigma_y, rho) of the batched calls and of run_track): float32 network output
/// sums to 1 within about 1e-7.
inline constexpr double kWeightSumTol = 1e-6;

/// One 2-D Gaussian N(mean, cov).
struct Gaussian2 {
  Vec2 mean = Vec2::Zero();
  Mat2 cov = Mat2::Identity();
};

/// A 1-D Gaussian mixture sum_k w_k N(mean_k, sigma_k^2), e.g. the marginal of eq. (13).
class Gmm1 {
 public:
  /// Throws InvalidArgument unless sizes agree, K >= 1, w >= 0 with sum 1 (within
  /// kWeightSumTol), sigma > 0, all finite.
  Gmm1(std::vector<double> weights, std::vector<double> means, std::vector<double> sigmas);

  [[nodiscard]] int size() const { return static_cast<int>(weights_.size()); }
  [[nodiscard]] const std::vector<double>& weights() const { return weights_; }
  [[nodiscard]] const std::vector<double>& means() const { return means_; }
  [[nodiscard]] const std::vector<double>& sigmas() const { return sigmas_; }

  [[nodiscard]] double pdf(double x) const;
  [[nodiscard]] double cdf(double x) const;
  /// Survival function 1 - cdf(x), accurate in the far upper tail.
  [[nodiscard]] double sf(double x) const;
  [[nodiscard]] double mean() const;
  [[nodiscard]] double variance() const;

 private:
  std::vector<double> weights_, means_, sigmas_;
};

/// Threshold beta with integral_beta^inf p(x) dx = tail (eq. 14), to ~1e-12 relative.
/// Throws InvalidArgument unless 0 < tail < 0.5.
[[nodiscard]] double tail_threshold(const Gmm1& p, double tail);

/// A 2-D Gaussian mixture sum_k w_k N(mean_k, cov_k).
class Gmm2 {
 public:
  /// Zero-mean mixture. Throws unless K >= 1, sizes agree, weights valid, every cov SPD, finite.
  Gmm2(std::vector<double> weights, std::vector<Mat2> covs);
  /// General mixture with means.
  Gmm2(std::vector<double> weights, std::vector<Vec2> means, std::vector<Mat2> covs);

  /// From KSE-Net's output rows (K, 4) = (w, sigma_x, sigma_y, rho) (eq. 4): zero means,
  /// R_k = [[sx^2, rho sx sy], [rho sx sy, sy^2]]. Throws unless sigma > 0, |rho| < 1.
  [[nodiscard]] static Gmm2 from_params(const Eigen::Ref<const Eigen::MatrixXd>& params);
  /// A one-component mixture.
  [[nodiscard]] static Gmm2 from_gaussian(const Gaussian2& g);

  [[nodiscard]] int size() const { return static_cast<int>(weights_.size()); }
  [[nodiscard]] const std::vector<double>& weights() const { return weights_; }
  [[nodiscard]] const std::vector<Vec2>& means() const { return means_; }
  [[nodiscard]] const std::vector<Mat2>& covs() const { return covs_; }

  /// log p(x).
  [[nodiscard]] double log_pdf(const Vec2& x) const;
  /// log p for each row of x (N, 2).
  [[nodiscard]] Eigen::VectorXd log_pdf(const Eigen::Ref<const Eigen::MatrixXd>& x) const;
  /// n samples (n, 2), reproducible for a given seed.
  [[nodiscard]] Eigen::MatrixXd sample(int n, std::uint64_t seed) const;
  /// One Gaussian with the same first two moments: mean sum w mu, cov sum w (S + (mu-m)(mu-m)^T)
  /// (eq. 9 when all means coincide).
  [[nodiscard]] Gaussian2 condense() const;
  /// The mixture of R x: means R mu_k, covariances R S_k R^T.
  [[nodiscard]] Gmm2 transformed(const Mat2& R) const;
  /// Car frame -> inertial frame with heading theta (docs/design.md: M = [[s, c], [-c, s]]).
  [[nodiscard]] Gmm2 car_to_inertial(double heading) const;
  /// The same mixture shifted by offset (means + offset).
  [[nodiscard]] Gmm2 shifted(const Vec2& offset) const;
  /// Marginal along the unit direction d (eq. 13): means d^T (mu_k - mu_bar), sigmas
  /// sqrt(d^T S_k d). Throws unless |d| = 1 within 1e-9 (a zero direction is an error).
  [[nodiscard]] Gmm1 marginal(const Vec2& d) const;

 private:
  std::vector<double> weights_;
  std::vector<Vec2> means_;
  std::vector<Mat2> covs_;
};

/// M(theta) of docs/design.md: p_inertial = M p_car.
[[nodiscard]] Mat2 inertial_from_car(double heading);

/// Probability level of the error e under one Gaussian: chi2_2 cdf of the Mahalanobis distance
/// of e - mean, i.e. 1 - exp(-d^2 / 2).
[[nodiscard]] double probability_level(const Gaussian2& g, const Vec2& e);
/// Probability level of e under a mixture (Fig. 3 "GM marginalised"): with u = e - mu_bar and
/// p_d the marginal along d = u/|u|, the mass 1 - 2 sf_d(|u|); 0 when u = 0. Consistent with
/// eq. (14): e lies inside the level-p region iff |u| <= tail_threshold(p_d, (1 - p) / 2).
/// Clamped to [0, 1] (an asymmetric marginal can have 1 - 2 sf < 0 near the mean).
[[nodiscard]] double probability_level(const Gmm2& g, const Vec2& e);

/// Highest-density-region (HPD) level of x: the mass P_{Y~g}[p(Y) >= p(x)] of the region of
/// highest density whose boundary passes through x (not in the paper). Uniform on [0, 1] for x
/// drawn from g, for any mixture; for one Gaussian it is the chi2_2 cdf 1 - exp(-d^2 / 2) of the
/// Mahalanobis distance, which the Gaussian2 overload returns in closed form. The mixture
/// overload is a deterministic quadrature (method in hpd.cc, accuracy and speed in docs/gmm.md):
/// absolute error about 1e-6 at most (measured); 0 at a mode shared by all components; 1 once p(x)
/// underflows (e.g. |x| = 1e300). Throws InvalidArgument unless x (and g for the Gaussian2) is
/// finite.
[[nodiscard]] double hpd_level(const Gaussian2& g, const Vec2& x);
[[nodiscard]] double hpd_level(const Gmm2& g, const Vec2& x);

/// chi2 quantile with nu degrees of freedom: x with P(X <= x) = p. nu = 2 in closed form
/// -2 ln(1 - p). Throws unless 0 <= p < 1 and nu >= 1.
[[nodiscard]] double chi2_quantile(double p, int nu = 2);
/// chi2 cdf with nu degrees of freedom.
[[nodiscard]] double chi2_cdf(double x, int nu = 2);

/// Result of chi2 gating (eq. 12).
struct Chi2GateResult {
  double d2 = 0.0;         ///< normalised innovation squared nu^T S^-1 nu
  double threshold = 0.0;  ///< chi2_quantile(1 - reject_level, 2)
  bool reject = false;     ///< d2 > threshold
};
/// chi2 gate of innovation nu with innovation covariance S (= H P H^T + R) at rejection level
/// 1 - alpha (e.g. 0.01). reject_level = 0 never rejects. Throws unless 0 <= level < 1, S SPD.
[[nodiscard]] Chi2GateResult chi2_gate(const Vec2& innovation, const Mat2& S, double reject_level);

/// Result of GM gating (eq. 15).
struct GmGateResult {
  double distance = 0.0;   ///< |z - h(s^-)|
  double beta_meas = 0.0;  ///< eq. (14) on the measurement mixture along d
  double beta_pred = 0.0;  ///< eq. (14) on the predicted-measurement mixture along d
  bool reject = false;     ///< distance > beta_meas + beta_pred
};
/// GM gate (eq. 15) at rejection level 1 - alpha: tail (1 - alpha)/2 for both thresholds.
/// A zero innovation is accepted (distance 0, betas 0). reject_level = 0 never rejects.
[[nodiscard]] GmGateResult gm_gate(const Vec2& innovation, const Gmm2& measurement,
                                   const Gmm2& predicted, double reject_level);
[[nodiscard]] GmGateResult gm_gate(const Vec2& innovation, const Gmm2& measurement,
                                   const Gaussian2& predicted, double reject_level);

/// Mixture chi2 gate, a GM gate with a guaranteed rate (not in the paper): z = h(s) + v with
/// h(s) ~ predicted and v ~ measurement has the predictive mixture of the pairs
/// N(mu_j + m_k, P_j + R_k), weights w_j w_k. Reject when z lies outside the (1 - level) chi2
/// region of every pair: d2 = min over pairs of the pair's Mahalanobis distance squared. On data
/// drawn from that mixture the false-rejection rate is at most reject_level (each pair's region
/// holds 1 - level of its own draws), with equality for a single pair (then it is chi2_gate).
/// innovation: z minus the centre of the predictive mixture (the predicted mixture's mean plus
/// the measurement mixture's mean), as for gm_gate. Returns d2 = that minimum.
[[nodiscard]] Chi2GateResult mixture_chi2_gate(const Vec2& innovation, const Gmm2& measurement,
                                               const Gmm2& predicted, double reject_level);
[[nodiscard]] Chi2GateResult mixture_chi2_gate(const Vec2& innovation, const Gmm2& measurement,
                                               const Gaussian2& predicted, double reject_level);

// ---- Scalar helpers -----------------------------------------------------------------------------

/// Standard normal quantile Phi^-1(p) (scipy.special.ndtri), to ~1 ulp: a rational first guess
/// refined by Halley steps on erfc. Throws unless 0 < p < 1.
[[nodiscard]] double normal_quantile(double p);

// ---- Batched entry points (N mixtures in one call) ------------------------------------------
// KSE-Net rows cross as `params` (N, 4K) row-major: row i holds K blocks (w, sigma_x, sigma_y,
// rho), i.e. the (N, K, 4) array of the network reshaped. Every row is validated like
// Gmm2::from_params; the error names the row ("params[i]: ...").

/// Row-major dynamic matrix, the layout of a C-contiguous numpy array.
using RowMatrixXd = Eigen::Matrix<double, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;

/// beta of eq. (14) for each row: the 1-D mixtures (weights, means, sigmas), each (N, K).
/// Rows are validated like Gmm1's constructor. Throws unless 0 < tail < 0.5.
[[nodiscard]] Eigen::VectorXd tail_threshold_batch(const Eigen::Ref<const RowMatrixXd>& weights,
                                                   const Eigen::Ref<const RowMatrixXd>& means,
                                                   const Eigen::Ref<const RowMatrixXd>& sigmas,
                                                   double tail);
/// probability_level(Gmm2::from_params(params_i), errors_i) for each row; errors (N, 2) in the
/// frame of the params (the car frame for KSE-Net).
[[nodiscard]] Eigen::VectorXd probability_level_batch(const Eigen::Ref<const RowMatrixXd>& params,
                                                      const Eigen::Ref<const RowMatrixXd>& errors);
/// hpd_level(Gmm2::from_params(params_i), errors_i) for each row; errors (N, 2) in the frame of
/// the params. Zero means: the region is star-shaped about 0, the fast path of hpd_level.
[[nodiscard]] Eigen::VectorXd hpd_level_batch(const Eigen::Ref<const RowMatrixXd>& params,
                                              const Eigen::Ref<const RowMatrixXd>& errors);
/// Condensed covariance (eq. 9) of each row, returned (N, 4) as (c00, c01, c10, c11).
[[nodiscard]] RowMatrixXd condense_batch(const Eigen::Ref<const RowMatrixXd>& params);
/// R_k of eq. (4) for every component of every row, returned (N, 4K): row i holds K blocks
/// (c00, c01, c10, c11).
[[nodiscard]] RowMatrixXd covs_from_params_batch(const Eigen::Ref<const RowMatrixXd>& params);
/// Squared Mahalanobis distance e^T R^-1 e of each error under its condensed covariance (eq. 17,
/// "GM condensed"); chi2_2 distributed when the mixtures are calibrated.
[[nodiscard]] Eigen::VectorXd mahalanobis2_batch(const Eigen::Ref<const RowMatrixXd>& params,
                                                 const Eigen::Ref<const RowMatrixXd>& errors);
/// log p_i(x_i) for each row, x (N, 2).
[[nodiscard]] Eigen::VectorXd log_pdf_batch(const Eigen::Ref<const RowMatrixXd>& params,
                                            const Eigen::Ref<const RowMatrixXd>& x);
/// M(theta_i) C_i M(theta_i)^T for covariances covs (N, 4) laid out (c00, c01, c10, c11) and
/// headings (N,). Every C_i must be symmetric positive definite.
[[nodiscard]] RowMatrixXd car_to_inertial_batch(const Eigen::Ref<const RowMatrixXd>& covs,
                                                const Eigen::Ref<const Eigen::VectorXd>& headings);

}  // namespace kse
