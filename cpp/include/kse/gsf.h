// SPDX-License-Identifier: Apache-2.0
#pragma once
/// The paper's GSF (SS III-C): a weighted bank of square-root UKF components updated with a
/// Gaussian-mixture measurement noise, and the bank's mixture reduction (prune, then merge by
/// Runnalls' or Salmond's criterion up to a cap).

#include <cstdint>
#include <vector>

#include "kse/ctrv.h"
#include "kse/gmm.h"
#include "kse/sr_ukf.h"

namespace kse {

/// Dissimilarity used to pick the pair to merge. Runnalls (2007): the upper bound on the KL
/// discrepancy 0.5 [(wi + wj) log det P_ij - wi log det P_i - wj log det P_j], sensitive to
/// covariance differences. Salmond (1990): (wi wj / (wi + wj)) d^T P^-1 d with d the mean
/// difference and P the bank covariance (cheaper; ignores covariance differences).
enum class MergeCriterion { kRunnalls, kSalmond };

/// Options of the Gaussian-sum filter's mixture reduction, applied after every update: drop
/// components with weight < prune_weight, then merge (moment matching) the pair with the
/// smallest dissimilarity (MergeCriterion) until at most max_components remain.
struct GsfOptions {
  static constexpr int kMaxComponents = 1000;  ///< the largest cap check() accepts
  int max_components = 6;      ///< cap on the bank size after reduction, in [1, kMaxComponents]
  double prune_weight = 1e-5;  ///< normalised weight below which a component is dropped, [0, 1)
  MergeCriterion merge = MergeCriterion::kRunnalls;  ///< which pair to merge first
  /// Throws InvalidArgument naming the field ("<name>.max_components: must be >= 1, got 0")
  /// unless the rules above hold. BasicGaussianSumFilter calls it on the options it is given.
  void check(const char* name = "gsf") const;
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
  /// The same as mean(): the state's name in both filters (SquareRootUkf::state()).
  [[nodiscard]] Vec state() const { return mean(); }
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
  // The steps of the greedy merge (gsf.cc): the cached moments of component i, the exact and
  // the position-block pair costs, the cost table entry, the cheapest live pair, one merge.
  void merge_to_cap(int n, int cap);
  void cache_moments(int i, const Mat& p);
  [[nodiscard]] double full_cost(int i, int j) const;
  bool position_cost(int i, int j, double& out) const;
  void set_cost(int i, int j);
  void cheapest_pair(int& bi, int& bj);
  bool merge_pair(int bi, int bj, Mat& pm);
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
  int stride_ = 0;               // row length of cost_ / exact_ (the bank size when merging began)
  bool salmond_ = false;         // options_.merge == kSalmond
  Mat l_tot_ = Mat::Identity();  // Cholesky factor of the bank covariance (Salmond)
  SigmaPointParams params_;
  GsfOptions options_;
  FilterCounters retired_;  // counters of components that were merged away
  std::int64_t merges_ = 0, prunes_ = 0;
};

/// The paper's GSF on the CTRV state.
using GaussianSumFilter = BasicGaussianSumFilter<5>;
/// GSF on the CTRV state plus a time-correlated fix error.
using CorrelatedGaussianSumFilter = BasicGaussianSumFilter<7>;

extern template class BasicGaussianSumFilter<5>;
extern template class BasicGaussianSumFilter<7>;

}  // namespace kse
