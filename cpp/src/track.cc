// SPDX-License-Identifier: Apache-2.0
// Whole-traversal runner: SPF or GSF (through the TrackFilter seam, track_filter.h) over fixes
// and car-frame noise mixtures, with gating (eqs. 12, 15), time-correlated fix errors, lost-track
// restarts and the evaluation of Table I (d_err, cov-credibility, exact levels, NEES, n_r).
#include "kse/track.h"

#include <Eigen/Cholesky>
#include <Eigen/Eigenvalues>
#include <algorithm>
#include <cmath>
#include <limits>

#include "detail/mat2.h"
#include "detail/track_filter.h"
#include "detail/track_internal.h"
#include "kse/errors.h"

namespace kse {

void TrackConfig::check() const {
  KSE_CHECK(std::isfinite(reject_level) && reject_level >= 0.0 && reject_level < 1.0,
            "reject_level: must lie in [0, 1), got " << reject_level);
  process_noise.check("process_noise");
  sigma_points.check(error_share > 0.0 ? 7 : 5, "sigma_points");
  gsf.check("gsf");
  const double sig[4] = {init_sigma_position, init_sigma_heading, init_sigma_speed,
                         init_sigma_yaw_rate};
  const char* names[4] = {"init_sigma_position", "init_sigma_heading", "init_sigma_speed",
                          "init_sigma_yaw_rate"};
  for (int i = 0; i < 4; ++i) {
    KSE_CHECK(std::isfinite(sig[i]) && sig[i] > 0.0, names[i] << ": must be > 0, got " << sig[i]);
  }
  KSE_CHECK(std::isfinite(init_baseline) && init_baseline >= 0.0,
            "init_baseline: must be >= 0, got " << init_baseline);
  KSE_CHECK(init_window > 0.0, "init_window: must be > 0, got " << init_window);
  // A lower bound: each sub-step costs a prediction (1e-300 s would cost 1e5 of them per step).
  KSE_CHECK(max_predict_dt >= 1e-4, "max_predict_dt: must be >= 1e-4 s, got " << max_predict_dt);
  KSE_CHECK(reinit_gap > 0.0, "reinit_gap: must be > 0 (inf = never), got " << reinit_gap);
  KSE_CHECK(std::isfinite(error_share) && error_share >= 0.0 && error_share < 1.0,
            "error_share: must lie in [0, 1), got " << error_share);
  KSE_CHECK(error_tau > 0.0, "error_tau: must be > 0 (inf = a constant bias), got " << error_tau);
  KSE_CHECK(error_max_sigma > 0.0,
            "error_max_sigma: must be > 0 (inf = no bound), got " << error_max_sigma);
  KSE_CHECK(lost_rejections >= 0,
            "lost_rejections: must be >= 0 (0 = never restart), got " << lost_rejections);
  KSE_CHECK(max_speed > 0.0, "max_speed: must be > 0 (inf = no bound), got " << max_speed);
  KSE_CHECK(consistent_fixes == 0 || consistent_fixes >= 3,
            "consistent_fixes: must be 0 (never) or >= 3 (a line through two fixes always "
            "fits), got "
                << consistent_fixes);
  KSE_CHECK(consistent_span >= 0.0,
            "consistent_span: must be >= 0 s (inf = never), got " << consistent_span);
  KSE_CHECK(!initial_cov || initial_state, "initial_cov: given without initial_state");
  if (initial_state) KSE_CHECK(initial_state->allFinite(), "initial_state: must be finite");
  if (initial_cov) KSE_CHECK(initial_cov->allFinite(), "initial_cov: must be finite");
}

namespace {

// The sharpest fix the filters take (see check_inputs).
constexpr double kTrackSigmaMin = 1e-6;

using detail::RowsX2;
using detail::RowsX4;
using detail::StepNoise;
using detail::TrackFilter;
using detail::TrackInputs;

// Validates the inputs of run_track; returns which steps carry a fix and sets k_count.
std::vector<std::uint8_t> check_inputs(const Eigen::Ref<const Eigen::VectorXd>& t,
                                       const Eigen::Ref<const RowsX2>& fixes,
                                       const Eigen::Ref<const RowsX4>& mixtures,
                                       const Eigen::Ref<const RowsX2>& ground_truth,
                                       const Eigen::Ref<const Eigen::VectorXd>& error_sigma,
                                       const TrackConfig& config, int& k_count) {
  const Eigen::Index n = t.size();
  KSE_CHECK(n >= 1, "t: must have at least one time stamp");
  KSE_CHECK(t.allFinite(), "t: must be finite");
  for (Eigen::Index i = 1; i < n; ++i) {
    KSE_CHECK(t(i) > t(i - 1), "t: must be strictly increasing (dt > 0), but t["
                                   << i << "] = " << t(i) << " <= t[" << i - 1
                                   << "] = " << t(i - 1));
  }
  KSE_CHECK(fixes.rows() == n, "fixes: must have shape (N, 2) with N = len(t) = "
                                   << n << ", got " << fixes.rows() << " rows");
  KSE_CHECK(mixtures.rows() >= n && mixtures.rows() % n == 0,
            "mixtures: must have N*K rows (N = " << n << "), got " << mixtures.rows());
  k_count = static_cast<int>(mixtures.rows() / n);
  KSE_CHECK(ground_truth.rows() == 0 || ground_truth.rows() == n,
            "ground_truth: must have shape (N, 2) with N = " << n << ", got " << ground_truth.rows()
                                                             << " rows");
  KSE_CHECK(ground_truth.allFinite(), "ground_truth: must be finite");
  config.check();
  const bool sig = error_sigma.size() > 0;
  KSE_CHECK(!sig || error_sigma.size() == n,
            "error_sigma: must have shape (N,) with N = " << n << ", got " << error_sigma.size());
  KSE_CHECK(!sig || config.error_share == 0.0,
            "error_share: must be 0 with a per-fix error_sigma (one correlated part), got "
                << config.error_share);
  if (sig) config.sigma_points.check(7, "sigma_points");
  std::vector<std::uint8_t> has_fix(n, 0);
  for (Eigen::Index i = 0; i < n; ++i) {
    const bool nx = std::isnan(fixes(i, 0)), ny = std::isnan(fixes(i, 1));
    KSE_CHECK(nx == ny, "fixes[" << i << "]: both coordinates must be NaN (no fix) or finite");
    if (nx) continue;
    KSE_CHECK(std::isfinite(fixes(i, 0)) && std::isfinite(fixes(i, 1)),
              "fixes[" << i << "]: must be finite or NaN, got inf");
    detail::check_mixture_rows(
        k_count, [&](int k) { return mixtures.row(i * k_count + k).data(); }, "mixtures", i);
    // A fix sharper than a micrometre would make the filter's covariance singular next to its
    // heading and speed variances (a condition number beyond 1e30): refuse it here, by name,
    // rather than fail later on a covariance the caller never passed.
    for (int k = 0; k < k_count; ++k) {
      const auto row = mixtures.row(i * k_count + k);
      KSE_CHECK(row(1) >= kTrackSigmaMin && row(2) >= kTrackSigmaMin,
                "mixtures[" << i << "]: sigma_x and sigma_y must be >= " << kTrackSigmaMin
                            << " m for the filters, got component " << k << " (" << row(1) << ", "
                            << row(2) << ")");
    }
    KSE_CHECK(!sig || (std::isfinite(error_sigma(i)) && error_sigma(i) >= kTrackSigmaMin),
              "error_sigma[" << i << "]: must be finite and >= " << kTrackSigmaMin
                             << " m where there is a fix, got " << error_sigma(i));
    has_fix[i] = 1;
  }
  return has_fix;
}

// The mixture rows with each fix's correlated part added, (cov + min(sigma, max_sigma)^2 I): the
// total noise of a fix, which the start from the fixes reads (rows without a fix are copied).
RowsX4 with_correlated_part(const Eigen::Ref<const RowsX4>& mix,
                            const Eigen::Ref<const Eigen::VectorXd>& sigma, int k_count,
                            double max_sigma) {
  RowsX4 out = mix;
  for (Eigen::Index i = 0; i < sigma.size(); ++i) {
    if (!std::isfinite(sigma(i))) continue;
    const double s = std::min(sigma(i), max_sigma);
    for (int k = 0; k < k_count; ++k) {
      auto row = out.row(i * k_count + k);
      if (!row.allFinite()) continue;
      const double vx = row(1) * row(1) + s * s, vy = row(2) * row(2) + s * s;
      const double cxy = row(3) * row(1) * row(2);
      row(1) = std::sqrt(vx);
      row(2) = std::sqrt(vy);
      row(3) = cxy / (row(1) * row(2));
    }
  }
  return out;
}

// chi2_2 quantile at 0.999: -2 ln(0.001).
constexpr double kLostNis = 13.815510557964274;
// The level of the consistency tests of suspect fixes (their own line fit; the fit against the
// filter): 99 %.
constexpr double kConsistentLevel = 0.99;

// The median of v (NaN when empty); v is reordered.
double median_of(std::vector<double>& v) {
  if (v.empty()) return std::numeric_limits<double>::quiet_NaN();
  const std::size_t h = v.size() / 2;
  std::nth_element(v.begin(), v.begin() + static_cast<std::ptrdiff_t>(h), v.end());
  const double hi = v[h];
  if (v.size() % 2 == 1) return hi;
  return 0.5 * (hi + *std::max_element(v.begin(), v.begin() + static_cast<std::ptrdiff_t>(h)));
}

// One run of run_track: the filter behind the seam, the pending (re)start, the result.
class TrackRun {
 public:
  TrackRun(const Eigen::Ref<const Eigen::VectorXd>& t, const Eigen::Ref<const RowsX2>& fixes,
           const Eigen::Ref<const RowsX4>& mix, const Eigen::Ref<const RowsX2>& gt,
           const Eigen::Ref<const Eigen::VectorXd>& sigma, const TrackConfig& c,
           std::vector<std::uint8_t> has_fix, int k_count)
      : t_(t),
        fixes_(fixes),
        mix_(mix),
        gt_(gt),
        sigma_(sigma),
        c_(c),
        k_(k_count),
        n_(t.size()),
        correlated_(c.error_share > 0.0 || sigma.size() > 0),
        total_(sigma.size() > 0 ? with_correlated_part(mix, sigma, k_count, c.error_max_sigma)
                                : RowsX4()),
        start_mix_(sigma.size() > 0 ? Eigen::Ref<const RowsX4>(total_) : mix) {
    res_.has_fix = std::move(has_fix);
    res_.states.resize(n_, 5);
    res_.covs.assign(n_, Mat5::Zero());
    res_.rejected.assign(n_, 0);
    res_.initialized.assign(n_, 0);
    res_.reinit.assign(n_, 0);
    res_.restarted.assign(n_, 0);
    res_.restarted_consistent.assign(n_, 0);
    res_.coasted.assign(n_, 0);
    res_.nis = Eigen::VectorXd::Constant(n_, std::numeric_limits<double>::quiet_NaN());
    res_.has_ground_truth = gt.rows() == n_;
    if (res_.has_ground_truth) {
      res_.error = Eigen::VectorXd::Zero(n_);
      res_.level = Eigen::VectorXd::Zero(n_);
      res_.level_exact = Eigen::VectorXd::Zero(n_);
      res_.nees = Eigen::VectorXd::Zero(n_);
      res_.inside = Eigen::Matrix<bool, Eigen::Dynamic, 3>::Constant(n_, 3, false);
    }
  }

  TrackResult run() {
    start();
    for (Eigen::Index i = start_; i < n_; ++i) {
      bool init_step = i == start_ && !update_at_start_;
      if (i > start_) init_step = advance(i);
      if (reinit_at_ >= 0) res_.coasted[i] = 1;
      if (res_.has_fix[i] && !init_step && reinit_at_ < 0) use_fix(i);
      record(i);
    }
    return finish();
  }

 private:
  // What a start from the fixes reads: each fix's total noise (with a per-fix error_sigma, the
  // mixture plus the correlated part; error_share splits the mixture itself).
  [[nodiscard]] TrackInputs inputs() const {
    return TrackInputs{t_, fixes_, start_mix_, k_, res_.has_fix};
  }

  // Step i's noise in the inertial frame of `heading`: the white part (the mixture, less the
  // error_share) and the correlated part (error_share of the dominant component, or the
  // per-fix error_sigma^2 I), bounded by error_max_sigma.
  void fill_noise(Eigen::Index i, double heading, StepNoise& out) const {
    if (sigma_.size() == 0) {
      detail::fill_noise(mix_, static_cast<int>(i), k_, heading, c_.error_share, c_.error_max_sigma,
                         out);
      return;
    }
    detail::fill_noise(mix_, static_cast<int>(i), k_, heading, 0.0, out);
    const double s = std::min(sigma_(i), c_.error_max_sigma);
    out.correlated = s * s * Mat2::Identity();
  }

  // The correlated part's covariance of the first fix at or after `from`, rotated with heading.
  Mat2 error_cov_at(Eigen::Index from, double heading) const {
    if (!correlated_) return Mat2::Zero();
    for (Eigen::Index i = from; i < n_; ++i) {
      if (!res_.has_fix[i]) continue;
      StepNoise nz;
      fill_noise(i, heading, nz);
      return nz.correlated;
    }
    return (sigma_.size() > 0 ? 1.0 : c_.error_share) * Mat2::Identity();
  }

  void make_filter(const Vec5& s0, const Mat5& p0, Eigen::Index at) {
    last_b_ = error_cov_at(at, s0(2));
    try {
      filter_ = detail::make_track_filter(c_, s0, p0, last_b_, correlated_);
    } catch (const InvalidArgument& e) {
      throw InvalidArgument(std::string(c_.initial_state ? "initial_cov/config: " : "") + e.what());
    }
    if (c_.canonical_speed && filter_->canonicalize()) ++res_.n_flips;
    rejections_ = 0;
    run_.clear();
  }

  // Start: the given state at t[0], or the first fix(es).
  void start() {
    Vec5 s0;
    Mat5 p0;
    if (c_.initial_state) {
      s0 = *c_.initial_state;
      p0 = c_.initial_cov ? *c_.initial_cov : detail::default_cov(c_);
    } else {
      first_ = detail::initialise(inputs(), 0, c_);
      KSE_CHECK(first_.index >= 0,
                "fixes: at least one fix is needed when no initial_state is given");
      start_ = first_.index;
      update_at_start_ = false;
      s0 = first_.state;
      p0 = first_.cov;
    }
    KSE_CHECK((p0 - p0.transpose()).cwiseAbs().maxCoeff() <= 1e-9 * p0.cwiseAbs().maxCoeff(),
              "initial_cov: must be symmetric");
    make_filter(s0, p0, start_);
  }

  // A (re)start from the fixes at or after `from`; the filter coasts until it happens.
  void schedule(Eigen::Index from, bool lost) {
    pending_ = detail::initialise(inputs(), from, c_);
    reinit_at_ = pending_.index >= 0 ? pending_.index : n_;  // none: coast to the end
    pending_lost_ = lost;
  }

  // Moves the filter to step i: a pending restart, or the prediction over dt. Returns whether
  // the filter (re)started here (then the fix at i is already in its state).
  bool advance(Eigen::Index i) {
    const double dt = t_(i) - t_(i - 1);
    if (dt > c_.reinit_gap && reinit_at_ < 0) schedule(i, false);
    if (i == reinit_at_) {
      retired_ += filter_->counters();
      retired_merges_ += filter_->merges();
      make_filter(pending_.state, pending_.cov, i);
      (pending_lost_ ? res_.restarted : res_.reinit)[i] = 1;
      ++(pending_lost_ ? res_.n_restarts : res_.n_reinit);
      reinit_at_ = -1;
      return true;
    }
    // Equal sub-steps of at most max_predict_dt (at most 100000 per interval)
    // (a relative 1e-9 slack: dt = 0.1 from rounded time stamps is one step of 0.1).
    const double steps = std::min(1e5, std::ceil(dt / c_.max_predict_dt * (1.0 - 1e-9)));
    const int m = std::max(1, static_cast<int>(steps));
    const double h = dt / m;
    // The fix error's covariance at step i (the fix's dominant component, rotated with the
    // heading before the prediction), or the last one where there is no fix; m sub-steps of
    // correlation exp(-h / tau) with one covariance are exactly one step of exp(-dt / tau).
    if (correlated_ && res_.has_fix[i]) {
      fill_noise(i, filter_->heading(), noise_);
      last_b_ = noise_.correlated;
    }
    const double phi = std::exp(-h / c_.error_tau);
    const bool cross = c_.gap_cross_terms && m > 1;
    if (cross) filter_->prepare_cross_terms(dt, c_.process_noise.yaw_rate_tau);
    for (int q = 0; q < m; ++q) filter_->predict(h, c_.process_noise, phi, last_b_);
    if (cross) filter_->apply_cross_terms();
    return false;
  }

  void use_fix(Eigen::Index i) {
    ++res_.n_fixes;
    const Vec2 z = fixes_.row(i).transpose();
    fill_noise(i, filter_->heading(), noise_);
    // NIS under the step's noise, and under its dominant component alone (lost track below).
    double nis_dom = 0.0;
    filter_->nis(z, noise_.condensed, (1.0 - c_.error_share) * noise_.dominant, res_.nis(i),
                 nis_dom);
    bool reject =
        detail::gate_rejects(c_, res_.nis(i), z - filter_->measurement_mean(), noise_, *filter_);
    if (!reject) {  // the speed gate: an update that implies more than max_speed is undone
      const bool bounded = std::isfinite(c_.max_speed);
      if (bounded) filter_->save();
      filter_->update(z, noise_);
      reject = bounded && !(std::abs(filter_->speed()) <= c_.max_speed);
      if (reject) filter_->restore();
    }
    // Lost track: lost_rejections fixes in a row rejected, or far outside the prediction under
    // their dominant component alone (NIS above its 99.9 % quantile: a mixture's wide component
    // can keep every fix "plausible" while the filter sits far from all of them).
    const bool suspect = reject || !(nis_dom <= kLostNis);
    rejections_ = suspect ? rejections_ + 1 : 0;
    if (suspect) {
      run_.push_back(i);
    } else {
      run_.clear();
    }
    if (reject) {
      res_.rejected[i] = 1;
      ++res_.n_rejected;
    } else if (c_.canonical_speed && filter_->canonicalize()) {
      ++res_.n_flips;
    }
    if (restart_from_consistent_fixes(i)) return;
    if (c_.lost_rejections > 0 && rejections_ >= c_.lost_rejections) schedule(i + 1, true);
  }

  // Consistent suspect fixes win: a run of at least consistent_fixes suspects in a row spanning
  // at least consistent_span, whose fixes of the last consistent_span seconds (at least the last
  // consistent_fixes) lie on one constant-velocity line within their own noise (residual chi2 below
  // its 99 % quantile, a speed up to max_speed), and that line's position at t_i outside the
  // filter's 99 % region (the prediction is what is wrong): the filter restarts at i from the
  // line (lost_rejections = 0: never, as for every lost-track restart). Returns whether it
  // restarted.
  bool restart_from_consistent_fixes(Eigen::Index i) {
    const int k = c_.consistent_fixes;
    if (k <= 0 || c_.lost_rejections <= 0 || static_cast<int>(run_.size()) < k) return false;
    if (!(t_(i) - t_(run_.front()) >= c_.consistent_span)) return false;
    // The run's fixes of the last consistent_span seconds, at least its last k.
    auto first = run_.end() - k;
    while (first != run_.begin() && t_(i) - t_(*(first - 1)) <= c_.consistent_span) --first;
    const std::vector<Eigen::Index> win(first, run_.end());
    const detail::RunFit f = detail::fit_run(inputs(), win, c_);
    if (!(f.chi2 <= chi2_quantile(kConsistentLevel, f.dof))) return false;
    if (!(f.start.state(3) <= c_.max_speed) || !f.start.cov.allFinite()) return false;
    double d2 = 0.0, unused = 0.0;
    filter_->nis(f.p, f.cpp, f.cpp, d2, unused);
    if (!(d2 > chi2_quantile(kConsistentLevel, 2))) return false;
    retired_ += filter_->counters();
    retired_merges_ += filter_->merges();
    make_filter(f.start.state, f.start.cov, i);
    res_.restarted[i] = 1;
    res_.restarted_consistent[i] = 1;
    ++res_.n_restarts;
    ++res_.n_consistent_restarts;
    return true;
  }

  // The summary's guard (TrackResult): the longest run of rejected fixes, the track's median
  // distance from the fixes and the fixes' median distance from their neighbours' interpolation.
  void guard() {
    std::int64_t run = 0;
    std::vector<double> to_track, to_fix, raw;
    Eigen::Index prev = -1, prev2 = -1;
    for (Eigen::Index i = 0; i < n_; ++i) {
      if (!res_.has_fix[i]) continue;
      run = res_.rejected[i] ? run + 1 : 0;
      res_.longest_rejected_run = std::max(res_.longest_rejected_run, run);
      const Vec2 z = fixes_.row(i).transpose();
      if (res_.initialized[i])
        to_track.push_back((res_.states.row(i).head<2>().transpose() - z).norm());
      if (res_.has_ground_truth) raw.push_back((gt_.row(i).transpose() - z).norm());
      if (prev2 >= 0) {  // the middle fix prev against the interpolation of prev2 and i
        const double w = (t_(prev) - t_(prev2)) / (t_(i) - t_(prev2));
        const Vec2 a = fixes_.row(prev2).transpose(), m = fixes_.row(prev).transpose();
        to_fix.push_back((m - (a + w * (z - a))).norm());
      }
      prev2 = prev;
      prev = i;
    }
    res_.track_to_fixes = median_of(to_track);
    res_.fix_to_fix = median_of(to_fix);
    if (!raw.empty()) {
      double sum = 0.0;
      for (const double r : raw) sum += r;
      res_.fix_error = sum / static_cast<double>(raw.size());
    }
  }

  void record(Eigen::Index i) {
    res_.initialized[i] = 1;
    const bool bridged = reinit_at_ >= 0 && pending_.fit_from >= 0 && i >= pending_.fit_from;
    Vec5 s;
    if (bridged) {
      pending_.bridge(t_(i), s, res_.covs[i]);
    } else {
      filter_->vehicle_moments(s, res_.covs[i]);
    }
    res_.states.row(i) = s.transpose();
    if (!res_.has_ground_truth) return;
    const Vec2 g = gt_.row(i).transpose();
    const Vec2 est = s.head<2>();
    const Mat2 pc = res_.covs[i].topLeftCorner<2, 2>();
    if (bridged) {
      const double level = probability_level(Gaussian2{est, pc}, g);
      detail::evaluate_step(res_, i, g, est, pc, level, level);
    } else {
      detail::evaluate_step(res_, i, g, est, pc, filter_->level(g), filter_->level_exact(g));
    }
  }

  TrackResult finish() {
    for (Eigen::Index i = 0; i < start_; ++i) {
      if (first_.fit_from >= 0 && i >= first_.fit_from) {
        Vec5 sb;
        first_.bridge(t_(i), sb, res_.covs[i]);
        res_.states.row(i) = sb.transpose();
      } else {
        res_.states.row(i) = res_.states.row(start_);
        res_.covs[i] = res_.covs[start_];
      }
    }
    res_.n_r = res_.n_fixes > 0 ? static_cast<double>(res_.n_rejected) / res_.n_fixes : 0.0;
    res_.counters = retired_;
    res_.counters += filter_->counters();
    res_.merges = retired_merges_ + filter_->merges();
    if (res_.has_ground_truth) detail::summarise(res_, start_);
    guard();
    return std::move(res_);
  }

  const Eigen::Ref<const Eigen::VectorXd>& t_;
  const Eigen::Ref<const RowsX2>& fixes_;
  const Eigen::Ref<const RowsX4>& mix_;
  const Eigen::Ref<const RowsX2>& gt_;
  const Eigen::Ref<const Eigen::VectorXd>& sigma_;
  const TrackConfig& c_;
  const int k_;
  const Eigen::Index n_;
  const bool correlated_;  // the filter carries the fix-error state
  const RowsX4 total_;     // with error_sigma: the mixture plus each fix's correlated part
  const Eigen::Ref<const RowsX4> start_mix_;
  TrackResult res_;
  std::unique_ptr<TrackFilter> filter_;
  detail::Start first_, pending_;
  Eigen::Index start_ = 0, reinit_at_ = -1;  // reinit_at_ >= 0: restart pending (coasting)
  bool update_at_start_ = true, pending_lost_ = false;
  int rejections_ = 0;             // consecutive suspect fixes
  std::vector<Eigen::Index> run_;  // the steps of the current run of suspect fixes
  Mat2 last_b_ = Mat2::Zero();
  StepNoise noise_;
  FilterCounters retired_;  // counters of filters replaced by a restart
  std::int64_t retired_merges_ = 0;
};

}  // namespace

TrackResult run_track(const Eigen::Ref<const Eigen::VectorXd>& t,
                      const Eigen::Ref<const RowsX2>& fixes,
                      const Eigen::Ref<const RowsX4>& mixtures, const TrackConfig& config,
                      const Eigen::Ref<const RowsX2>& ground_truth,
                      const Eigen::Ref<const Eigen::VectorXd>& error_sigma) {
  int k_count = 0;
  std::vector<std::uint8_t> has_fix =
      check_inputs(t, fixes, mixtures, ground_truth, error_sigma, config, k_count);
  return TrackRun(t, fixes, mixtures, ground_truth, error_sigma, config, std::move(has_fix),
                  k_count)
      .run();
}

}  // namespace kse
