// SPDX-License-Identifier: Apache-2.0
// Whole-traversal runner: a loop over kse::Tracker (tracker.cc: SPF or GSF over fixes and
// car-frame noise mixtures, with gating (eqs. 12, 15), time-correlated fix errors, lost-track
// restarts) into a TrackResult (n_r, guard), then, with ground truth, evaluate_track over it
// (track_eval.cc: d_err, credibility, NEES).
#include "kse/track.h"

#include <Eigen/Cholesky>
#include <Eigen/Eigenvalues>
#include <algorithm>
#include <cmath>
#include <deque>
#include <limits>

#include "detail/mat2.h"
#include "detail/noise_scale.h"
#include "detail/track_internal.h"
#include "kse/errors.h"
#include "kse/tracker.h"

namespace kse {

double noise_scale_estimate(const std::vector<Vec2>& z, const std::vector<Gmm2>& predicted,
                            const std::vector<Gmm2>& noise, double lo, double hi) {
  KSE_CHECK(predicted.size() == z.size(), "predicted: must have one mixture per fix ("
                                              << z.size() << "), got " << predicted.size());
  KSE_CHECK(noise.size() == z.size(),
            "noise: must have one mixture per fix (" << z.size() << "), got " << noise.size());
  KSE_CHECK(lo > 0.0 && lo <= 1.0, "lo: must lie in (0, 1], got " << lo);
  KSE_CHECK(hi >= 1.0 && std::isfinite(hi), "hi: must be finite and >= 1, got " << hi);
  std::deque<detail::ScaleSample> win;
  for (std::size_t i = 0; i < z.size(); ++i) {
    KSE_CHECK(z[i].allFinite(), "z[" << i << "]: must be finite");
    detail::ScaleSample q;
    q.z = z[i];
    q.a = predicted[i].weights();
    q.mu = predicted[i].means();
    q.p = predicted[i].covs();
    q.w = noise[i].weights();
    q.r = noise[i].covs();
    win.push_back(std::move(q));
  }
  return detail::estimate_noise_scale(win, lo, hi);
}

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
  KSE_CHECK(noise_scale_window >= 0,
            "noise_scale_window: must be >= 0 (0 = off), got " << noise_scale_window);
  KSE_CHECK(noise_scale_min > 0.0 && noise_scale_min <= 1.0,
            "noise_scale_min: must lie in (0, 1], got " << noise_scale_min);
  KSE_CHECK(noise_scale_max >= 1.0 && std::isfinite(noise_scale_max),
            "noise_scale_max: must be finite and >= 1, got " << noise_scale_max);
  KSE_CHECK(!initial_cov || initial_state, "initial_cov: given without initial_state");
  if (initial_state) KSE_CHECK(initial_state->allFinite(), "initial_state: must be finite");
  if (initial_cov) KSE_CHECK(initial_cov->allFinite(), "initial_cov: must be finite");
}

namespace {

// The sharpest fix the filters take (see check_inputs).
constexpr double kTrackSigmaMin = 1e-6;

using detail::RowsX2;
using detail::RowsX4;

constexpr double kNaN = std::numeric_limits<double>::quiet_NaN();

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

// The median of v (NaN when empty); v is reordered.
double median_of(std::vector<double>& v) {
  if (v.empty()) return std::numeric_limits<double>::quiet_NaN();
  const std::size_t h = v.size() / 2;
  std::nth_element(v.begin(), v.begin() + static_cast<std::ptrdiff_t>(h), v.end());
  const double hi = v[h];
  if (v.size() % 2 == 1) return hi;
  return 0.5 * (hi + *std::max_element(v.begin(), v.begin() + static_cast<std::ptrdiff_t>(h)));
}

// The summary's guard (TrackResult): the longest run of rejected fixes, the track's median
// distance from the fixes and the fixes' median distance from their neighbours' interpolation.
void guard(TrackResult& res, const Eigen::Ref<const Eigen::VectorXd>& t,
           const Eigen::Ref<const RowsX2>& fixes) {
  std::int64_t run = 0;
  std::vector<double> to_track, to_fix;
  Eigen::Index prev = -1, prev2 = -1;
  for (Eigen::Index i = 0; i < t.size(); ++i) {
    if (!res.has_fix[i]) continue;
    run = res.rejected[i] ? run + 1 : 0;
    res.longest_rejected_run = std::max(res.longest_rejected_run, run);
    const Vec2 z = fixes.row(i).transpose();
    if (res.initialized[i])
      to_track.push_back((res.states.row(i).head<2>().transpose() - z).norm());
    if (prev2 >= 0) {  // the middle fix prev against the interpolation of prev2 and i
      const double w = (t(prev) - t(prev2)) / (t(i) - t(prev2));
      const Vec2 a = fixes.row(prev2).transpose(), m = fixes.row(prev).transpose();
      to_fix.push_back((m - (a + w * (z - a))).norm());
    }
    prev2 = prev;
    prev = i;
  }
  res.track_to_fixes = median_of(to_track);
  res.fix_to_fix = median_of(to_fix);
}

// The result's arrays for n steps, before any row is in.
void allocate(TrackResult& res, Eigen::Index n) {
  res.states.resize(n, 5);
  res.covs.assign(n, Mat5::Zero());
  res.rejected.assign(n, 0);
  res.initialized.assign(n, 0);
  res.reinit.assign(n, 0);
  res.restarted.assign(n, 0);
  res.restarted_consistent.assign(n, 0);
  res.coasted.assign(n, 0);
  res.nis = Eigen::VectorXd::Constant(n, std::numeric_limits<double>::quiet_NaN());
  res.noise_scale = Eigen::VectorXd::Ones(n);
  res.position.assign(n, PositionDistribution{});
}

// One final row of the Tracker into the result (its position distribution on initialised rows).
void store(TrackResult& res, TrackerRow& row) {
  const Eigen::Index i = row.index;
  res.states.row(i) = row.state.transpose();
  res.covs[i] = row.cov;
  res.rejected[i] = row.rejected;
  res.initialized[i] = row.initialized;
  res.reinit[i] = row.reinit;
  res.restarted[i] = row.restarted;
  res.restarted_consistent[i] = row.restarted_consistent;
  res.coasted[i] = row.coasted;
  res.nis(i) = row.nis;
  res.noise_scale(i) = row.noise_scale;
  if (row.initialized && row.position) res.position[i] = std::move(*row.position);
}

// The statistics of evaluate_track into the result's ground-truth fields.
void set_statistics(TrackResult& res, TrackEvaluation&& ev) {
  res.has_ground_truth = true;
  res.error = std::move(ev.error);
  res.level = std::move(ev.level);
  res.level_exact = std::move(ev.level_exact);
  res.nees = std::move(ev.nees);
  res.inside = std::move(ev.inside);
  res.d_err = ev.d_err;
  res.credibility = ev.credibility;
  res.credibility_exact = ev.credibility_exact;
  res.anees = ev.anees;
  res.fix_error = ev.fix_error;
}

}  // namespace

TrackResult run_track(const Eigen::Ref<const Eigen::VectorXd>& t,
                      const Eigen::Ref<const RowsX2>& fixes,
                      const Eigen::Ref<const RowsX4>& mixtures, const TrackConfig& config,
                      const Eigen::Ref<const RowsX2>& ground_truth,
                      const Eigen::Ref<const Eigen::VectorXd>& error_sigma) {
  int k = 0;
  std::vector<std::uint8_t> has_fix =
      check_inputs(t, fixes, mixtures, ground_truth, error_sigma, config, k);
  const Eigen::Index n = t.size();
  const bool sig = error_sigma.size() > 0;
  TrackResult res;
  allocate(res, n);
  res.has_fix = std::move(has_fix);
  res.fixes = fixes;
  TrackerOptions options;
  options.error_sigma = sig;
  options.provisional = false;
  options.position_distribution = true;
  Tracker tracker(config, options);
  TrackerRow row;
  for (Eigen::Index i = 0; i < n; ++i) {
    std::optional<Vec2> fix;
    if (res.has_fix[i]) fix = fixes.row(i).transpose();
    (void)tracker.step(t(i), fix, mixtures.middleRows(i * k, k),
                       sig && res.has_fix[i] ? error_sigma(i) : kNaN);
    while (tracker.pop_final(row)) store(res, row);
  }
  tracker.finish();
  while (tracker.pop_final(row)) store(res, row);
  const std::int64_t start = tracker.start_index();
  KSE_CHECK(start >= 0, "fixes: at least one fix is needed when no initial_state is given");
  const TrackerCounters c = tracker.counters();
  res.n_fixes = c.n_fixes;
  res.n_rejected = c.n_rejected;
  res.n_r = res.n_fixes > 0 ? static_cast<double>(res.n_rejected) / res.n_fixes : 0.0;
  res.counters = c.filter;
  res.merges = c.merges;
  res.n_reinit = c.n_reinit;
  res.n_flips = c.n_flips;
  res.n_restarts = c.n_restarts;
  res.n_consistent_restarts = c.n_consistent_restarts;
  guard(res, t, fixes);
  if (ground_truth.rows() == n) set_statistics(res, evaluate_track(res, ground_truth));
  return res;
}

}  // namespace kse
