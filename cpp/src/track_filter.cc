// SPDX-License-Identifier: Apache-2.0
// Adapters of the SPF and the GSF (5 states, or 7 with the time-correlated fix error) to the
// runner's TrackFilter seam, and the gates of Table I.
#include "detail/track_filter.h"

#include <Eigen/Cholesky>
#include <Eigen/Eigenvalues>
#include <algorithm>
#include <cmath>
#include <limits>

#include "kse/errors.h"
#include "kse/track_components.h"

namespace kse::detail {

namespace {

// The vehicle part of a filter state: identity for N = 5; for N = 7 ([m, theta, v, theta_dot,
// b], m = p + b) T = [[I2 0 -I2], [0 I3 0]], so p = m - b.
template <int N>
Eigen::Matrix<double, 5, N> vehicle_map() {
  Eigen::Matrix<double, 5, N> t = Eigen::Matrix<double, 5, N>::Zero();
  t.template leftCols<5>().setIdentity();
  if constexpr (N == 7) t(0, 5) = t(1, 6) = -1.0;
  return t;
}

template <int N>
Gaussian2 vehicle_position(const VecN<N>& x, const MatN<N>& s) {
  const Eigen::Matrix<double, 2, N> t = vehicle_map<N>().template topRows<2>();
  const Eigen::Matrix<double, 2, N> ts = t * s;
  Gaussian2 g{t * x, ts * ts.transpose()};
  g.cov(0, 1) = g.cov(1, 0) = 0.5 * (g.cov(0, 1) + g.cov(1, 0));
  return g;
}

double nis_of(const Vec2& nu, const Mat2& s) { return nu.dot(s.ldlt().solve(nu)); }

// A factor's lower triangle with +0 above (what from_factor keeps: a checkpoint of the factor
// then reads back to the same bytes; the upper part may hold -0 from the QR).
template <int N>
Eigen::MatrixXd lower_part(const MatN<N>& s) {
  MatN<N> l = s.template triangularView<Eigen::Lower>();
  return l;
}

// f's position covariance plus q (2 x 2, positive semi-definite): an unscented step through the
// identity (exact: it reproduces the mean and factor) with the additive factor of q on the
// measured position (for N = 7, m = p + b: the vehicle position moves with it).
template <int N>
void add_position_cov(BasicSquareRootUkf<N>& f, const Mat2& q) {
  if (!(q.trace() > 0.0) || !q.allFinite()) return;
  const Eigen::SelfAdjointEigenSolver<Mat2> es(q);
  Eigen::Matrix<double, N, 2> g = Eigen::Matrix<double, N, 2>::Zero();
  g.template topRows<2>() =
      es.eigenvectors() * es.eigenvalues().cwiseMax(0.0).cwiseSqrt().asDiagonal();
  f.predict([](const VecN<N>& v) { return v; }, g);
}

template <int N>
class SpfAdapter final : public TrackFilter {
 public:
  SpfAdapter(const VecN<N>& s0, const MatN<N>& p0, const SigmaPointParams& sp) : f_(s0, p0, sp) {}
  explicit SpfAdapter(const BasicSquareRootUkf<N>& f) : f_(f) {}
  void predict(double dt, const CtrvNoise& noise, double phi, const Mat2& b_cov) override {
    if constexpr (N == 7) {
      f_.predict(dt, noise, phi, b_cov);
    } else {
      f_.predict(dt, noise);
    }
  }
  [[nodiscard]] double heading() const override { return f_.state()(2); }
  void nis(const Vec2& z, const Mat2& r1, const Mat2& r2, double& nis1,
           double& nis2) const override {
    const MeasurementPrediction mp = f_.predicted_measurement();
    nis1 = nis_of(z - mp.mean, mp.cov + r1);
    nis2 = nis_of(z - mp.mean, mp.cov + r2);
  }
  [[nodiscard]] double speed() const override { return f_.state()(3); }
  [[nodiscard]] Vec2 measurement_mean() const override { return f_.state().template head<2>(); }
  [[nodiscard]] MeasurementPrior measurement_prior() const override {
    const MeasurementPrediction mp = f_.predicted_measurement();
    return Gaussian2{mp.mean, mp.cov};
  }
  void update(const Vec2& z, const StepNoise& noise) override { f_.update(z, noise.condensed); }
  void save() override { saved_ = f_; }
  void restore() override { f_ = saved_; }
  bool canonicalize() override { return f_.canonicalize_speed(); }
  void vehicle_moments(Vec5& mean, Mat5& cov) const override {
    if constexpr (N == 5) {
      mean = f_.state();
      cov = f_.cov();
    } else {
      const Eigen::Matrix<double, 5, N> t = vehicle_map<N>();
      mean = t * f_.state();
      const Eigen::Matrix<double, 5, N> ts = t * f_.factor();
      cov = ts * ts.transpose();
      cov = 0.5 * (cov + cov.transpose()).eval();
    }
  }
  [[nodiscard]] PositionDistribution position_distribution() const override {
    return PositionDistribution{vehicle_position<N>(f_.state(), f_.factor()), std::nullopt};
  }
  [[nodiscard]] FilterCounters counters() const override { return f_.counters(); }
  [[nodiscard]] std::int64_t merges() const override { return 0; }
  void prepare_cross_terms(double dt, double tau) override {
    q_ = position_cross_terms<N>(f_.state(), f_.factor(), dt, tau);
  }
  void apply_cross_terms() override { add_position_cov(f_, q_); }
  [[nodiscard]] std::unique_ptr<TrackFilter> clone() const override {
    return std::make_unique<SpfAdapter>(*this);
  }
  [[nodiscard]] FilterBank bank() const override {
    return FilterBank{{1.0}, {f_.state()}, {lower_part<N>(f_.factor())}};
  }
  [[nodiscard]] Gmm2 position_mixture() const override {
    return Gmm2::from_gaussian(vehicle_position<N>(f_.state(), f_.factor()));
  }

 private:
  BasicSquareRootUkf<N> f_, saved_ = f_;
  Mat2 q_ = Mat2::Zero();
};

template <int N>
class GsfAdapter final : public TrackFilter {
 public:
  GsfAdapter(const VecN<N>& s0, const MatN<N>& p0, const SigmaPointParams& sp, const GsfOptions& o)
      : f_(s0, p0, sp, o) {}
  GsfAdapter(const std::vector<BasicGsfComponent<N>>& bank, const SigmaPointParams& sp,
             const GsfOptions& o)
      : f_(VecN<N>::Zero(), MatN<N>::Identity(), sp, o) {
    f_.restore_components(bank);
  }
  void predict(double dt, const CtrvNoise& noise, double phi, const Mat2& b_cov) override {
    if constexpr (N == 7) {
      f_.predict(dt, noise, phi, b_cov);
    } else {
      f_.predict(dt, noise);
    }
  }
  [[nodiscard]] double heading() const override { return f_.mean()(2); }
  void nis(const Vec2& z, const Mat2& r1, const Mat2& r2, double& nis1,
           double& nis2) const override {
    const Gaussian2 pc = f_.position_condensed();
    nis1 = nis_of(z - pc.mean, pc.cov + r1);
    nis2 = nis_of(z - pc.mean, pc.cov + r2);
  }
  [[nodiscard]] double speed() const override {
    return f_.size() == 1 ? f_.components()[0].filter.state()(3) : f_.mean()(3);
  }
  [[nodiscard]] Vec2 measurement_mean() const override { return f_.position_condensed().mean; }
  [[nodiscard]] MeasurementPrior measurement_prior() const override {
    return f_.predicted_measurement();
  }
  void update(const Vec2& z, const StepNoise& noise) override {
    f_.update(z, noise.w, noise.cov_inertial);
  }
  void save() override { saved_ = f_.components(); }
  void restore() override { f_.restore_components(saved_); }
  bool canonicalize() override { return f_.canonicalize_speed(); }
  void vehicle_moments(Vec5& mean, Mat5& cov) const override {
    VecN<N> m;
    MatN<N> p;
    f_.moments(m, p);
    const Eigen::Matrix<double, 5, N> t = vehicle_map<N>();
    mean = t * m;
    cov = t * p * t.transpose();
    cov = 0.5 * (cov + cov.transpose()).eval();
  }
  [[nodiscard]] PositionDistribution position_distribution() const override {
    return PositionDistribution{Gaussian2{}, position_mixture()};
  }
  [[nodiscard]] FilterCounters counters() const override { return f_.counters(); }
  [[nodiscard]] std::int64_t merges() const override { return f_.merges(); }
  void prepare_cross_terms(double dt, double tau) override {
    qs_.clear();
    for (const auto& c : f_.components()) {
      qs_.push_back(position_cross_terms<N>(c.filter.state(), c.filter.factor(), dt, tau));
    }
  }
  void apply_cross_terms() override {
    std::vector<BasicGsfComponent<N>> bank = f_.components();
    if (bank.size() != qs_.size()) return;
    for (std::size_t k = 0; k < bank.size(); ++k) add_position_cov(bank[k].filter, qs_[k]);
    f_.restore_components(bank);
  }
  [[nodiscard]] std::unique_ptr<TrackFilter> clone() const override {
    return std::make_unique<GsfAdapter>(*this);
  }
  [[nodiscard]] FilterBank bank() const override {
    FilterBank b;
    for (const auto& c : f_.components()) {
      b.weight.push_back(c.weight);
      b.mean.emplace_back(c.filter.state());
      b.factor.emplace_back(lower_part<N>(c.filter.factor()));
    }
    return b;
  }
  // The mixture of the vehicle position over the bank (the measured position for N = 5).
  [[nodiscard]] Gmm2 position_mixture() const override {
    if constexpr (N == 5) {
      return f_.position_mixture();
    } else {
      std::vector<double> w;
      std::vector<Vec2> means;
      std::vector<Mat2> covs;
      for (const auto& c : f_.components()) {
        const Gaussian2 g = vehicle_position<N>(c.filter.state(), c.filter.factor());
        w.push_back(c.weight);
        means.push_back(g.mean);
        covs.push_back(g.cov);
      }
      return Gmm2(std::move(w), std::move(means), std::move(covs));
    }
  }

 private:
  BasicGaussianSumFilter<N> f_;
  std::vector<BasicGsfComponent<N>> saved_;
  std::vector<Mat2> qs_;
};

}  // namespace

template <int N>
Mat2 position_cross_terms(const VecN<N>& x, const MatN<N>& s, double dt, double tau) {
  const auto disp = [dt, tau](const Eigen::Vector3d& u) -> Vec2 {
    Vec5 st;
    st << 0.0, 0.0, u(0), u(1), u(2);
    return ctrv_transition(st, dt, tau).head<2>();
  };
  const Eigen::Vector3d u0 = x.template segment<3>(2);
  Mat2 q = Mat2::Zero();
  for (int i = 0; i < N; ++i) {
    const Eigen::Vector3d a = s.col(i).template segment<3>(2);
    if (a.isZero(0.0)) continue;
    for (int j = i + 1; j < N; ++j) {
      const Eigen::Vector3d b = s.col(j).template segment<3>(2);
      if (b.isZero(0.0)) continue;
      const Vec2 d =
          0.25 * (disp(u0 + a + b) - disp(u0 + a - b) - disp(u0 - a + b) + disp(u0 - a - b));
      q += d * d.transpose();
    }
  }
  q(0, 1) = q(1, 0) = 0.5 * (q(0, 1) + q(1, 0));
  return q;
}
template Mat2 position_cross_terms<5>(const VecN<5>&, const MatN<5>&, double, double);
template Mat2 position_cross_terms<7>(const VecN<7>&, const MatN<7>&, double, double);

std::unique_ptr<TrackFilter> make_track_filter(const TrackConfig& c, const Vec5& s0, const Mat5& p0,
                                               const Mat2& b0, bool correlated) {
  const bool gsf = c.filter == FilterKind::kGsf;
  if (!correlated) {
    if (gsf) return std::make_unique<GsfAdapter<5>>(s0, p0, c.sigma_points, c.gsf);
    return std::make_unique<SpfAdapter<5>>(s0, p0, c.sigma_points);
  }
  // m = p + b with b ~ N(0, b0) independent of the vehicle state.
  VecN<7> x = VecN<7>::Zero();
  x.head<5>() = s0;
  MatN<7> p = MatN<7>::Zero();
  p.topLeftCorner<5, 5>() = p0;
  p.topLeftCorner<2, 2>() += b0;
  p.block<2, 2>(0, 5) = b0;
  p.block<2, 2>(5, 0) = b0;
  p.block<2, 2>(5, 5) = b0;
  if (gsf) return std::make_unique<GsfAdapter<7>>(x, p, c.sigma_points, c.gsf);
  return std::make_unique<SpfAdapter<7>>(x, p, c.sigma_points);
}

template <int N>
std::unique_ptr<TrackFilter> filter_from_bank(const TrackConfig& c, const FilterBank& b) {
  KSE_CHECK(
      !b.weight.empty() && b.mean.size() == b.weight.size() && b.factor.size() == b.weight.size(),
      "bytes: a filter bank needs at least one component");
  std::vector<BasicGsfComponent<N>> bank;
  for (std::size_t k = 0; k < b.weight.size(); ++k) {
    KSE_CHECK(b.mean[k].size() == N && b.factor[k].rows() == N && b.factor[k].cols() == N,
              "bytes: a filter component must have " << N << " states");
    const VecN<N> x = b.mean[k];
    const MatN<N> s = b.factor[k];
    bank.push_back({b.weight[k], BasicSquareRootUkf<N>::from_factor(x, s, c.sigma_points)});
  }
  if (c.filter == FilterKind::kGsf)
    return std::make_unique<GsfAdapter<N>>(bank, c.sigma_points, c.gsf);
  KSE_CHECK(bank.size() == 1, "bytes: the SPF has one component, got " << bank.size());
  return std::make_unique<SpfAdapter<N>>(bank[0].filter);
}

std::unique_ptr<TrackFilter> make_track_filter(const TrackConfig& c, const FilterBank& bank,
                                               bool correlated) {
  return correlated ? filter_from_bank<7>(c, bank) : filter_from_bank<5>(c, bank);
}

namespace {

// The gate of c (gating, reject_level) on a fix with NIS nis and innovation nu; meas() and
// prior() give the measurement mixture and the predicted measurement, made only when a GM gate
// needs them. stat: the gate's statistic (gate_rejects).
template <class Meas, class Prior>
bool config_gate(const TrackConfig& c, double nis, const Vec2& nu, const Meas& meas,
                 const Prior& prior, double& stat) {
  stat = std::numeric_limits<double>::quiet_NaN();
  if (c.gating == GatingMode::kNone || !(c.reject_level > 0.0)) return false;
  if (c.gating == GatingMode::kChi2) {
    stat = nis;
    // A non-finite NIS (an absurd fix) is rejected, never accepted.
    return !(nis <= chi2_quantile(1.0 - c.reject_level, 2));
  }
  if (!nu.allFinite() || !(nu.squaredNorm() < 1e300)) {
    stat = std::numeric_limits<double>::infinity();
    return true;
  }
  return std::visit(
      [&](const auto& pred) {
        if (c.gating == GatingMode::kGm) {
          const GmGateResult r = gm_gate(nu, meas(), pred, c.reject_level);
          stat = r.distance / (r.beta_meas + r.beta_pred);
          return r.reject;
        }
        const Chi2GateResult r = mixture_chi2_gate(nu, meas(), pred, c.reject_level);
        stat = r.d2;
        return r.reject;
      },
      prior());
}

}  // namespace

bool gate_rejects(const TrackConfig& c, double nis, const Vec2& nu, const StepNoise& noise,
                  const TrackFilter& filter, double* statistic) {
  double unused = 0.0;
  return config_gate(
      c, nis, nu, [&] { return Gmm2(noise.w, noise.cov_inertial); },
      [&] { return filter.measurement_prior(); }, statistic ? *statistic : unused);
}

double gate_threshold(const TrackConfig& c) {
  if (c.gating == GatingMode::kNone || !(c.reject_level > 0.0))
    return std::numeric_limits<double>::quiet_NaN();
  return c.gating == GatingMode::kGm ? 1.0 : chi2_quantile(1.0 - c.reject_level, 2);
}

}  // namespace kse::detail

namespace kse {

GateDecision BuiltinGate::check(const GateInput& in) {
  GateDecision d;
  d.reject = detail::config_gate(
      in.config, in.nis, in.innovation, [&]() -> const Gmm2& { return in.noise; },
      [&]() -> const detail::MeasurementPrior& { return in.predicted; }, d.statistic);
  d.threshold = detail::gate_threshold(in.config);
  return d;
}

}  // namespace kse
