// SPDX-License-Identifier: Apache-2.0
// Gaussian-sum filter (paper SS III-C): a bank of square-root UKF components and its mixture
// reduction (pruning, then greedy pairwise merging by Runnalls' or Salmond's criterion).
#include "kse/gsf.h"

#include <Eigen/Cholesky>
#include <algorithm>
#include <cmath>
#include <limits>

#include "detail/filter_internal.h"
#include "detail/mat2.h"
#include "kse/errors.h"

namespace kse {

using detail::lower_from_qr_fixed;
using detail::residual;

void GsfOptions::check(const char* name) const {
  // The cap bounds the work per step (the reduction is quadratic in the bank size): 1000
  // components at K = 3 is already ~10 ms a step.
  KSE_CHECK(max_components >= 1 && max_components <= kMaxComponents,
            field_path(name, "max_components")
                << ": must lie in [1, " << kMaxComponents << "], got " << max_components);
  KSE_CHECK(std::isfinite(prune_weight) && prune_weight >= 0.0 && prune_weight < 1.0,
            field_path(name, "prune_weight") << ": must lie in [0, 1), got " << prune_weight);
  KSE_CHECK(merge == MergeCriterion::kRunnalls || merge == MergeCriterion::kSalmond,
            field_path(name, "merge")
                << ": must be kRunnalls or kSalmond, got " << static_cast<int>(merge));
}

namespace {

void add_delta(FilterCounters& acc, const FilterCounters& after, const FilterCounters& before) {
  acc.posterior_repairs += after.posterior_repairs - before.posterior_repairs;
  acc.predict_recoveries += after.predict_recoveries - before.predict_recoveries;
  acc.numerical_resets += after.numerical_resets - before.numerical_resets;
}

// log det(S S^T) = 2 log prod diag(S): one log instead of five (the product of five pivots of a
// factor stays far inside double range except in degenerate cases, handled by the fallback).
template <int N>
double log_det_factor(const MatN<N>& s) {
  const double prod = s.diagonal().prod();
  if (prod > 1e-280 && prod < 1e280) return 2.0 * std::log(prod);
  return 2.0 * s.diagonal().array().log().sum();
}

}  // namespace

template <int N>
BasicGaussianSumFilter<N>::BasicGaussianSumFilter(const Vec& state, const Mat& cov,
                                                  const SigmaPointParams& params,
                                                  const GsfOptions& options)
    : params_(params), options_(options) {
  options.check();
  bank_.push_back(Component{1.0, BasicSquareRootUkf<N>(state, cov, params)});
}

namespace {

// Applies one prediction step to every component of the bank, adding the repairs it needed to
// the counters of the retired (merged or pruned) history.
template <class Bank, class Step>
void predict_each(Bank& bank, FilterCounters& retired, Step step) {
  for (auto& c : bank) {
    const FilterCounters before = c.filter.counters();
    step(c.filter);
    add_delta(retired, c.filter.counters(), before);
  }
}

}  // namespace

template <int N>
void BasicGaussianSumFilter<N>::predict(double dt, const CtrvNoise& noise) {
  predict_each(bank_, retired_, [&](auto& f) { f.predict(dt, noise); });
}

template <int N>
void BasicGaussianSumFilter<N>::predict(double dt, const CtrvNoise& noise, double phi,
                                        const Mat2& b_cov) {
  predict_each(bank_, retired_, [&](auto& f) { f.predict(dt, noise, phi, b_cov); });
}

template <int N>
void BasicGaussianSumFilter<N>::predict_fix_error(double phi, const Mat2& b_cov) {
  predict_each(bank_, retired_, [&](auto& f) { f.predict_fix_error(phi, b_cov); });
}

template <int N>
void BasicGaussianSumFilter<N>::restore_components(const std::vector<Component>& bank) {
  KSE_CHECK(!bank.empty(), "bank: must not be empty");
  bank_ = bank;  // same size class as before: no allocation in the runner's undo
}

template <int N>
bool BasicGaussianSumFilter<N>::canonicalize_speed() {
  if (!(mean()(3) < 0.0)) return false;
  for (auto& c : bank_) c.filter.canonicalize_speed(true);
  return true;
}

template <int N>
Gmm2 BasicGaussianSumFilter<N>::predicted_measurement() const {
  std::vector<double> w;
  std::vector<Vec2> means;
  std::vector<Mat2> covs;
  w.reserve(bank_.size());
  means.reserve(bank_.size());
  covs.reserve(bank_.size());
  for (const auto& c : bank_) {
    const MeasurementPrediction mp = c.filter.predicted_measurement();
    w.push_back(c.weight);
    means.push_back(mp.mean);
    covs.push_back(mp.cov);
  }
  return Gmm2(std::move(w), std::move(means), std::move(covs));
}

template <int N>
double BasicGaussianSumFilter<N>::update(const Vec2& z, const Gmm2& noise) {
  return update_impl(z, noise.weights(), &noise.means(), noise.covs());
}

template <int N>
double BasicGaussianSumFilter<N>::update(const Vec2& z, const std::vector<double>& weights,
                                         const std::vector<Mat2>& covs) {
  KSE_CHECK(weights.size() == covs.size() && !weights.empty(),
            "noise: weights and covs must be non-empty and of equal size");
  return update_impl(z, weights, nullptr, covs);
}

template <int N>
double BasicGaussianSumFilter<N>::update_impl(const Vec2& z, const std::vector<double>& weights,
                                              const std::vector<Vec2>* means,
                                              const std::vector<Mat2>& covs) {
  KSE_CHECK(z.allFinite(), "z: must be finite");
  scratch_.clear();
  logw_.clear();
  parent_.clear();
  std::vector<double>& logw = logw_;
  const int kn = static_cast<int>(weights.size());
  log_noise_w_.resize(kn);
  for (int k = 0; k < kn; ++k) log_noise_w_[k] = weights[k] > 0.0 ? std::log(weights[k]) : 0.0;
  for (int ci = 0; ci < static_cast<int>(bank_.size()); ++ci) {
    const Component& c = bank_[ci];
    const double log_wc = std::log(c.weight);
    for (int k = 0; k < kn; ++k) {
      const double wk = weights[k];
      if (!(wk > 0.0)) continue;
      Component cand = c;
      const FilterCounters before = cand.filter.counters();
      const UpdateInfo info = cand.filter.update(means ? Vec2(z - (*means)[k]) : z, covs[k]);
      add_delta(retired_, cand.filter.counters(), before);
      const double lw = log_wc + log_noise_w_[k] + info.log_likelihood;
      if (!std::isfinite(lw)) continue;
      logw.push_back(lw);
      parent_.push_back(ci);
      scratch_.push_back(std::move(cand));
    }
  }
  if (scratch_.empty()) {  // every pair had zero likelihood: keep the prior bank (counted)
    ++retired_.numerical_resets;
    return -std::numeric_limits<double>::infinity();
  }
  const double mx = *std::max_element(logw.begin(), logw.end());
  double sum = 0.0;
  for (double lw : logw) sum += std::exp(lw - mx);
  const double log_total = mx + std::log(sum);
  for (size_t i = 0; i < scratch_.size(); ++i) scratch_[i].weight = std::exp(logw[i] - log_total);
  bank_.swap(scratch_);
  reduce();
  return log_total;
}

namespace {

// log det of a (symmetric positive definite) 5x5 given by its lower triangle, by symmetric
// elimination (the product of the LDL^T pivots: no square roots); NaN when a pivot is not
// positive or the product leaves the safe range.
template <int kN>
double log_det_spd_lower(double a[kN][kN]) {
  double prod = 1.0;
  for (int k = 0; k < kN; ++k) {
    const double piv = a[k][k];
    if (!(piv > 0.0)) return std::numeric_limits<double>::quiet_NaN();
    prod *= piv;
    const double inv = 1.0 / piv;
    for (int j = k + 1; j < kN; ++j) {
      const double f = a[j][k] * inv;
      for (int i = j; i < kN; ++i) a[i][j] -= f * a[i][k];
    }
  }
  if (prod > 1e-280 && prod < 1e280) return std::log(prod);
  return std::numeric_limits<double>::quiet_NaN();
}

}  // namespace

template <int N>
void BasicGaussianSumFilter<N>::reduce() {
  // 1. Prune: drop normalised weights below prune_weight (the heaviest always survives).
  const auto heaviest =
      std::max_element(bank_.begin(), bank_.end(),
                       [](const Component& a, const Component& b) { return a.weight < b.weight; });
  const double wmax = heaviest->weight;
  size_t kept = 0;
  for (size_t i = 0; i < bank_.size(); ++i) {
    if (bank_[i].weight >= options_.prune_weight || bank_[i].weight == wmax) {
      if (kept != i) {
        bank_[kept] = std::move(bank_[i]);
        parent_[kept] = parent_[i];
      }
      ++kept;
    } else {
      ++prunes_;
    }
  }
  bank_.erase(bank_.begin() + static_cast<std::ptrdiff_t>(kept), bank_.end());
  const int cap = options_.max_components;
  const int n = static_cast<int>(bank_.size());
  if (n > cap) merge_to_cap(n, cap);
  double total = 0.0;
  for (const auto& comp : bank_) total += comp.weight;
  for (auto& comp : bank_) comp.weight /= total;
}

// Greedy pairwise merging: the cheapest pair by the dissimilarity below is replaced by its
// moment-matched merge until the cap holds; only the costs of the merged component are
// recomputed after a merge.
//
// Runnalls (2007): B(i,j) = 0.5 [(wi + wj) log det P_ij - wi log det P_i - wj log det P_j],
// P_ij = a P_i + b P_j + a b d d^T (a = wi/w, b = wj/w, d the mean difference). Siblings -
// components updated from the same prior component with different noise components - share
// the factor block of (theta, v, theta_dot) given (x, y) (the update with H = [I 0] leaves it
// untouched), and their mean differences lie in the same conditional direction; the 5-D
// log-dets then differ from the (x, y) log-dets by one common term, which cancels in B
// (w = wi + wj). Their cost is the 2-D formula on the position blocks, exactly; a merge of
// two siblings is again a sibling of the same family.
// Salmond (1990): (wi wj / (wi + wj)) d^T P^-1 d with P the bank covariance.
template <int N>
void BasicGaussianSumFilter<N>::merge_to_cap(int n, int cap) {
  stride_ = n;
  p_.resize(n);
  ld_.resize(n);
  ld2_.resize(n);
  for (int i = 0; i < n; ++i) {
    const Mat& s = bank_[i].filter.factor();
    cache_moments(i, s * s.transpose());
  }
  salmond_ = options_.merge == MergeCriterion::kSalmond;
  l_tot_ = Mat::Identity();
  if (salmond_) {  // the bank covariance is invariant under moment-matching merges
    Eigen::LLT<Mat> llt(cov());
    if (llt.info() == Eigen::Success) l_tot_ = llt.matrixL();
  }
  cost_.assign(static_cast<size_t>(n) * n, 0.0);
  exact_.assign(static_cast<size_t>(n) * n, 0);
  for (int i = 0; i < n; ++i)
    for (int j = i + 1; j < n; ++j) set_cost(i, j);
  live_.resize(n);  // indices of the components still in the bank, ascending
  for (int i = 0; i < n; ++i) live_[i] = i;
  while (static_cast<int>(live_.size()) > cap) {
    int bi = -1, bj = -1;
    cheapest_pair(bi, bj);
    Mat pm;
    const bool pm_exact = merge_pair(bi, bj, pm);
    if (static_cast<int>(live_.size()) <= cap) break;  // the last merge needs no new costs
    const Mat& s = bank_[bi].filter.factor();
    cache_moments(bi, pm_exact ? pm : Mat(s * s.transpose()));
    for (const int j : live_) {
      if (j != bi) set_cost(std::min(bi, j), std::max(bi, j));
    }
  }
  for (size_t out = 0; out < live_.size(); ++out) {
    if (static_cast<int>(out) != live_[out]) bank_[out] = std::move(bank_[live_[out]]);
  }
  bank_.erase(bank_.begin() + static_cast<std::ptrdiff_t>(live_.size()), bank_.end());
}

// Covariance and log-dets (N-D and of the position block) of component i, P = S S^T.
template <int N>
void BasicGaussianSumFilter<N>::cache_moments(int i, const Mat& p) {
  const Mat& s = bank_[i].filter.factor();
  p_[i] = p;
  ld_[i] = log_det_factor(s);
  ld2_[i] = 2.0 * std::log(s(0, 0) * s(1, 1));
}

// Exact cost of the pair (N-D Runnalls, or Salmond).
template <int N>
double BasicGaussianSumFilter<N>::full_cost(int i, int j) const {
  const double wi = bank_[i].weight, wj = bank_[j].weight, w = wi + wj;
  const Vec d = residual<N>(bank_[i].filter.state(), bank_[j].filter.state());
  if (salmond_) {
    return (wi * wj / w) * l_tot_.template triangularView<Eigen::Lower>().solve(d).squaredNorm();
  }
  const double a = wi / w, b = wj / w, ab = a * b;
  const Mat& pi = p_[i];
  const Mat& pj = p_[j];
  double m[N][N];
  for (int col = 0; col < N; ++col) {
    for (int r = col; r < N; ++r) m[r][col] = a * pi(r, col) + b * pj(r, col) + ab * d(r) * d(col);
  }
  const double ldij = log_det_spd_lower<N>(m);
  if (!std::isfinite(ldij)) return 0.0;  // degenerate pair: merge it first
  return 0.5 * (w * ldij - wi * ld_[i] - wj * ld_[j]);
}

// Runnalls on the position blocks only: the exact cost for siblings, and a lower bound for
// any pair: log det P = log det P_aa + log det(P / P_aa) (Schur complement), the Schur
// complement is matrix-concave and monotone in P, and log det is concave, so the
// (theta, v, theta_dot | x, y) part of B(i,j) is >= 0. Returns false when not finite.
template <int N>
bool BasicGaussianSumFilter<N>::position_cost(int i, int j, double& out) const {
  const double wi = bank_[i].weight, wj = bank_[j].weight, w = wi + wj;
  const double a = wi / w, b = wj / w, ab = a * b;
  const Vec& xi = bank_[i].filter.state();
  const Vec& xj = bank_[j].filter.state();
  const double dx = xi(0) - xj(0), dy = xi(1) - xj(1);
  const Mat& pi = p_[i];
  const Mat& pj = p_[j];
  const double m00 = a * pi(0, 0) + b * pj(0, 0) + ab * dx * dx;
  const double m10 = a * pi(1, 0) + b * pj(1, 0) + ab * dy * dx;
  const double m11 = a * pi(1, 1) + b * pj(1, 1) + ab * dy * dy;
  const double det = m00 * m11 - m10 * m10;
  if (!(det > 0.0)) return false;
  out = 0.5 * (w * std::log(det) - wi * ld2_[i] - wj * ld2_[j]);
  return std::isfinite(out);
}

// Pair value: exact cost (exact_ = 1) or a lower bound, evaluated exactly only when it is the
// smallest value left (lazy greedy: the same choice as evaluating every cost).
template <int N>
void BasicGaussianSumFilter<N>::set_cost(int i, int j) {
  const size_t at = static_cast<size_t>(i) * stride_ + j;
  double v = 0.0;
  if (!salmond_ && position_cost(i, j, v)) {
    const double raw_dtheta = bank_[i].filter.state()(2) - bank_[j].filter.state()(2);
    const bool sibling = parent_[i] >= 0 && parent_[i] == parent_[j] && raw_dtheta > -detail::kPi &&
                         raw_dtheta <= detail::kPi;
    cost_[at] = v;
    exact_[at] = sibling ? 1 : 0;
  } else if (!salmond_) {
    cost_[at] = -std::numeric_limits<double>::infinity();
    exact_[at] = 0;
  } else {
    cost_[at] = full_cost(i, j);
    exact_[at] = 1;
  }
}

// The live pair (bi < bj) of least exact cost: the smallest value left, made exact until the
// smallest is exact.
template <int N>
void BasicGaussianSumFilter<N>::cheapest_pair(int& bi, int& bj) {
  const std::vector<double>& c = cost_;
  for (;;) {
    bi = bj = -1;
    double best = std::numeric_limits<double>::infinity();
    const int nl = static_cast<int>(live_.size());
    for (int u = 0; u < nl; ++u) {
      const int i = live_[u];
      const double* row = &c[static_cast<size_t>(i) * stride_];
      for (int v = u + 1; v < nl; ++v) {
        const int j = live_[v];
        if (bi < 0 || row[j] < best) {
          best = row[j];
          bi = i;
          bj = j;
        }
      }
    }
    const size_t at = static_cast<size_t>(bi) * stride_ + bj;
    if (exact_[at]) return;
    cost_[at] = full_cost(bi, bj);
    exact_[at] = 1;
  }
}

// Merges bj into bi by moment matching and takes bj out of live_. pm is the merged covariance;
// returns whether the merged factor is exactly its Cholesky factor (else the caller refactors).
template <int N>
bool BasicGaussianSumFilter<N>::merge_pair(int bi, int bj, Mat& pm) {
  Component& a = bank_[bi];
  const Component& b = bank_[bj];
  const double wi = a.weight, wj = b.weight, w = wi + wj;
  const Vec d = residual<N>(a.filter.state(), b.filter.state());
  Vec mean = a.filter.state() - (wj / w) * d;
  mean(2) = wrap_angle(mean(2));
  // The merged component is new: its factor is the Cholesky factor of its moment-matched
  // covariance (wi P_i + wj P_j) / w + (wi wj / w^2) d d^T; if that fails numerically, a QR
  // of the stacked factors [sqrt(wi/w) S_i, sqrt(wj/w) S_j, sqrt(wi wj)/w d].
  pm = (wi / w) * p_[bi] + (wj / w) * p_[bj] + (wi * wj / (w * w)) * d * d.transpose();
  Eigen::LLT<Mat> llt(pm);
  Mat s = llt.matrixL();
  const bool ok = llt.info() == Eigen::Success && s.allFinite() && s.diagonal().minCoeff() > 0;
  if (!ok) {
    Eigen::Matrix<double, 2 * N + 1, N> rows;
    rows.template topRows<N>() = std::sqrt(wi / w) * a.filter.factor().transpose();
    rows.template middleRows<N>(N) = std::sqrt(wj / w) * b.filter.factor().transpose();
    rows.row(2 * N) = (std::sqrt(wi * wj) / w) * d.transpose();
    s = lower_from_qr_fixed<2 * N + 1, N>(rows);
  }
  const double floor = std::max(s.cwiseAbs().maxCoeff(), 1e-300) * 1e-15;
  bool lifted = false;
  for (int k = 0; k < N; ++k) {
    if (s(k, k) < floor) {
      s(k, k) = floor;
      lifted = true;
    }
  }
  a.filter = BasicSquareRootUkf<N>::from_factor(mean, s, params_);
  a.weight = w;
  if (parent_[bi] != parent_[bj]) parent_[bi] = -1;
  live_.erase(std::find(live_.begin(), live_.end(), bj));
  ++merges_;
  return ok && !lifted;
}

template <int N>
typename BasicGaussianSumFilter<N>::Vec BasicGaussianSumFilter<N>::mean() const {
  if (bank_.size() == 1) return bank_[0].filter.state();
  const auto ref =
      std::max_element(bank_.begin(), bank_.end(),
                       [](const Component& a, const Component& b) { return a.weight < b.weight; });
  const Vec& x0 = ref->filter.state();
  Vec acc = Vec::Zero();
  for (const auto& c : bank_) acc += c.weight * residual<N>(c.filter.state(), x0);
  Vec m = x0 + acc;
  m(2) = wrap_angle(m(2));
  return m;
}

template <int N>
typename BasicGaussianSumFilter<N>::Mat BasicGaussianSumFilter<N>::cov() const {
  Vec m;
  Mat p;
  moments(m, p);
  return p;
}

template <int N>
void BasicGaussianSumFilter<N>::moments(Vec& mean_out, Mat& cov_out) const {
  mean_out = mean();
  if (bank_.size() == 1) {
    cov_out = bank_[0].filter.cov();
    return;
  }
  Mat p = Mat::Zero();
  for (const auto& c : bank_) {
    const Vec d = residual<N>(c.filter.state(), mean_out);
    const Mat& s = c.filter.factor();
    p.noalias() += c.weight * (s * s.transpose());
    p.noalias() += c.weight * (d * d.transpose());
  }
  cov_out = 0.5 * (p + p.transpose());
}

template <int N>
Gaussian2 BasicGaussianSumFilter<N>::position_condensed() const {
  Gaussian2 g;
  g.mean.setZero();
  for (const auto& c : bank_) g.mean += c.weight * c.filter.state().template head<2>();
  double a = 0.0, b = 0.0, e = 0.0;
  for (const auto& c : bank_) {
    const Mat& s = c.filter.factor();  // H P H^T = S00 S00^T
    const double dx = c.filter.state()(0) - g.mean(0), dy = c.filter.state()(1) - g.mean(1);
    a += c.weight * (s(0, 0) * s(0, 0) + dx * dx);
    b += c.weight * (s(1, 0) * s(0, 0) + dx * dy);
    e += c.weight * (s(1, 0) * s(1, 0) + s(1, 1) * s(1, 1) + dy * dy);
  }
  g.cov << a, b, b, e;
  return g;
}

template <int N>
FilterCounters BasicGaussianSumFilter<N>::counters() const {
  return retired_;
}
template class BasicGaussianSumFilter<5>;
template class BasicGaussianSumFilter<7>;

}  // namespace kse
