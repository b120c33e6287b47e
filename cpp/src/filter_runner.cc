// SPDX-License-Identifier: Apache-2.0
// Whole-traversal runner: SPF or GSF over fixes and car-frame noise mixtures, with gating
// (eqs. 12, 15) and the evaluation of Table I (d_err, cov-credibility, n_r).
#include <Eigen/Cholesky>
#include <Eigen/Eigenvalues>
#include <algorithm>
#include <cmath>
#include <limits>
#include <variant>

#include "kse/errors.h"
#include "kse/filter.h"

namespace kse {

namespace {

using RowsX2 = Eigen::Matrix<double, Eigen::Dynamic, 2, Eigen::RowMajor>;
using RowsX4 = Eigen::Matrix<double, Eigen::Dynamic, 4, Eigen::RowMajor>;

void check_config(const TrackConfig& c) {
  KSE_CHECK(std::isfinite(c.reject_level) && c.reject_level >= 0.0 && c.reject_level < 1.0,
            "reject_level: must lie in [0, 1), got " << c.reject_level);
  KSE_CHECK(std::isfinite(c.process_noise.sigma_accel) && c.process_noise.sigma_accel >= 0.0,
            "process_noise.sigma_accel: must be >= 0, got " << c.process_noise.sigma_accel);
  KSE_CHECK(
      std::isfinite(c.process_noise.sigma_yaw_accel) && c.process_noise.sigma_yaw_accel >= 0.0,
      "process_noise.sigma_yaw_accel: must be >= 0, got " << c.process_noise.sigma_yaw_accel);
  const double sig[4] = {c.init_sigma_position, c.init_sigma_heading, c.init_sigma_speed,
                         c.init_sigma_yaw_rate};
  const char* names[4] = {"init_sigma_position", "init_sigma_heading", "init_sigma_speed",
                          "init_sigma_yaw_rate"};
  for (int i = 0; i < 4; ++i) {
    KSE_CHECK(std::isfinite(sig[i]) && sig[i] > 0.0, names[i] << ": must be > 0, got " << sig[i]);
  }
  KSE_CHECK(c.process_noise.yaw_rate_tau > 0.0,
            "yaw_rate_tau: must be > 0 (inf = CTRV), got " << c.process_noise.yaw_rate_tau);
  KSE_CHECK(std::isfinite(c.init_baseline) && c.init_baseline >= 0.0,
            "init_baseline: must be >= 0, got " << c.init_baseline);
  KSE_CHECK(c.init_window > 0.0, "init_window: must be > 0, got " << c.init_window);
  KSE_CHECK(c.max_predict_dt > 0.0, "max_predict_dt: must be > 0, got " << c.max_predict_dt);
  KSE_CHECK(c.reinit_gap > 0.0, "reinit_gap: must be > 0 (inf = never), got " << c.reinit_gap);
  KSE_CHECK(c.gsf.max_components >= 1,
            "gsf.max_components: must be >= 1, got " << c.gsf.max_components);
  KSE_CHECK(!c.initial_cov || c.initial_state, "initial_cov: given without initial_state");
  if (c.initial_state) KSE_CHECK(c.initial_state->allFinite(), "initial_state: must be finite");
  if (c.initial_cov) KSE_CHECK(c.initial_cov->allFinite(), "initial_cov: must be finite");
}

// The noise mixture of step i, validated and renormalised, rotated to inertial with heading.
struct StepNoise {
  std::vector<double> w;
  std::vector<Mat2> cov_inertial;
  Mat2 condensed = Mat2::Zero();  // eq. (9): sum_k w_k R_k (zero means)
};

void check_mixture(const Eigen::Ref<const RowsX4>& mix, int i, int k_count) {
  double sum = 0.0;
  for (int k = 0; k < k_count; ++k) {
    const auto row = mix.row(static_cast<Eigen::Index>(i) * k_count + k);
    KSE_CHECK(row.allFinite(), "mixtures[" << i << "]: must be finite where a fix is given");
    KSE_CHECK(row(0) >= 0.0,
              "mixtures[" << i << "][" << k << "]: weight must be >= 0, got " << row(0));
    KSE_CHECK(row(1) > 0.0 && row(2) > 0.0,
              "mixtures[" << i << "][" << k << "]: sigma_x, sigma_y must be > 0");
    KSE_CHECK(std::abs(row(3)) < 1.0,
              "mixtures[" << i << "][" << k << "]: rho must lie in (-1, 1), got " << row(3));
    sum += row(0);
  }
  KSE_CHECK(std::abs(sum - 1.0) <= 1e-6,
            "mixtures[" << i << "]: weights must sum to 1 (1e-6), got " << sum);
}

void fill_noise(const Eigen::Ref<const RowsX4>& mix, int i, int k_count, double heading,
                StepNoise& out) {
  out.w.clear();
  out.cov_inertial.clear();
  out.condensed.setZero();
  double sum = 0.0;
  for (int k = 0; k < k_count; ++k) sum += mix(static_cast<Eigen::Index>(i) * k_count + k, 0);
  const Mat2 m = inertial_from_car(heading);
  for (int k = 0; k < k_count; ++k) {
    const auto row = mix.row(static_cast<Eigen::Index>(i) * k_count + k);
    if (!(row(0) > 0.0)) continue;
    Mat2 rc;
    const double sx = row(1), sy = row(2), c = row(3) * row(1) * row(2);
    rc << sx * sx, c, c, sy * sy;
    Mat2 ri = m * rc * m.transpose();
    ri(0, 1) = ri(1, 0) = 0.5 * (ri(0, 1) + ri(1, 0));
    const double w = row(0) / sum;
    out.w.push_back(w);
    out.cov_inertial.push_back(ri);
    out.condensed += w * ri;
  }
}

Mat5 default_cov(const TrackConfig& c) {
  Vec5 d;
  d << c.init_sigma_position, c.init_sigma_position, c.init_sigma_heading, c.init_sigma_speed,
      c.init_sigma_yaw_rate;
  return d.array().square().matrix().asDiagonal();
}

// Car-frame condensed covariance of step i (rotation invariant quantities only are used).
Mat2 car_condensed(const Eigen::Ref<const RowsX4>& mix, Eigen::Index i, int k_count) {
  StepNoise nz;
  fill_noise(mix, static_cast<int>(i), k_count, 0.0, nz);
  return nz.condensed;
}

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
  void bridge(double tt, Vec5& s, Mat5& c) const {
    const double tau = tt - t_ref;
    s = state;
    s.head<2>() = p + tau * vel;
    c = cov;
    c.topRows<2>().setZero();
    c.leftCols<2>().setZero();
    Mat2 pc = cpp + tau * (cpv + cpv.transpose()) + tau * tau * cvv;
    pc(0, 1) = pc(1, 0) = 0.5 * (pc(0, 1) + pc(1, 0));
    c.topLeftCorner<2, 2>() = pc;
  }
};

// Initialisation from the fixes at or after `from` (TrackConfig): an anchor a with a partner b
// at least the baseline away within init_window; the covariance of (z_a, heading, speed) is the
// linearised propagation of the two fixes' noise, plus the model's change over t_b - t_a:
// the chord's heading is the heading at the midpoint (theta_a + theta_dot dt / 2) and the
// average speed the speed at the midpoint (v_a + a dt / 2).
Start initialise(const Eigen::Ref<const Eigen::VectorXd>& t, const Eigen::Ref<const RowsX2>& fixes,
                 const Eigen::Ref<const RowsX4>& mix, int k_count,
                 const std::vector<std::uint8_t>& has_fix, Eigen::Index from,
                 const TrackConfig& c) {
  const Eigen::Index n = t.size();
  Eigen::Index a = -1, b = -1, first = -1;
  for (Eigen::Index i = from; i < n && b < 0; ++i) {
    if (!has_fix[i]) continue;
    if (first < 0) first = i;
    // Anchors only within init_window of the first fix: with noisy fixes (a wide predicted
    // mixture) no line may qualify for minutes, and waiting that long (coasting after a gap)
    // is worse than the two-fix start below.
    if (t(i) - t(first) > c.init_window) break;
    // Grow a constant-velocity fit (weights 2 / tr R_j, times from t_i) over the fixes after i;
    // accept b when the fitted displacement reaches init_baseline and the fitted velocity's
    // standard deviation is at most init_sigma_speed and init_sigma_heading * speed (the first
    // depends on the time stamps and noise only, so it does not select lucky fixes); give up on
    // this anchor when the line
    // no longer fits (residual chi2 above its 99.9 % quantile: the car stopped, turned or
    // changed speed) or the window ends.
    double sw = 0.0, swt = 0.0, swtt = 0.0, swzz = 0.0;
    Vec2 swz = Vec2::Zero(), swtz = Vec2::Zero();
    int count = 0;
    for (Eigen::Index j = i; j < n && t(j) - t(i) <= c.init_window; ++j) {
      if (!has_fix[j]) continue;
      const double w = 2.0 / car_condensed(mix, j, k_count).trace();
      const double tau = t(j) - t(i);
      const Vec2 z = fixes.row(j).transpose() - fixes.row(i).transpose();
      sw += w;
      swt += w * tau;
      swtt += w * tau * tau;
      swz += w * z;
      swtz += w * tau * z;
      swzz += w * z.squaredNorm();
      if (++count < 2) continue;
      const double det = sw * swtt - swt * swt;
      if (!(det > 0.0)) continue;
      const Vec2 slope = (sw * swtz - swt * swz) / det;
      const Vec2 icpt = (swtt * swz - swt * swtz) / det;
      if (count >= 3) {
        const double rss = swzz - icpt.dot(swz) - slope.dot(swtz);
        if (rss > chi2_quantile(0.999, 2 * (count - 2))) break;
      }
      const double sd_slope = std::sqrt(sw / det);  // per axis, independent of the fixes
      const double speed = slope.norm();
      if (speed * tau >= c.init_baseline && sd_slope <= c.init_sigma_speed &&
          sd_slope <= c.init_sigma_heading * speed) {
        a = i;
        b = j;
        break;
      }
    }
  }
  Start st;
  if (first < 0) return st;
  const bool fallback = b < 0;
  if (fallback) {
    a = first;
    for (Eigen::Index j = a + 1; j < n && b < 0; ++j) {
      if (has_fix[j]) b = j;
    }
  }
  const Vec2 za = fixes.row(a).transpose();
  StepNoise na;
  const double sy = c.init_sigma_yaw_rate;
  if (b < 0) {  // a single fix: nothing but the prior for heading and speed
    st.index = a;
    fill_noise(mix, static_cast<int>(a), k_count, 0.0, na);
    st.state << za(0), za(1), 0.0, 0.0, 0.0;
    st.cov.setZero();
    st.cov.topLeftCorner<2, 2>() = na.condensed;
    st.cov(2, 2) = c.init_sigma_heading * c.init_sigma_heading;
    st.cov(3, 3) = c.init_sigma_speed * c.init_sigma_speed;
    st.cov(4, 4) = sy * sy;
    return st;
  }
  // The filter starts at b. Constant-velocity weighted least squares over the fixes a..b about
  // t_ref (weights 2 / tr R_j): z_j = p + (t_j - t_b) u + e_j. The estimate is linear in the
  // fixes, sum_j c_j z_j, so its covariance is exactly sum_j c_j c_j^T (x) R_j (R_j rotated with
  // the chord's heading).
  // Fallback (no baseline pair): the filter starts at a, from the line through z_a and z_b.
  const Eigen::Index ref = fallback ? a : b;
  st.index = ref;
  const Vec2 chord = fixes.row(b).transpose() - za;
  const double heading0 = std::atan2(chord(1), chord(0));
  Eigen::Matrix2d m = Eigen::Matrix2d::Zero();
  std::vector<Eigen::Index> used;
  std::vector<double> wts;
  std::vector<Mat2> rs;
  for (Eigen::Index j = a; j <= b; ++j) {
    if (!has_fix[j]) continue;
    StepNoise nj;
    fill_noise(mix, static_cast<int>(j), k_count, heading0, nj);
    const double w = 2.0 / nj.condensed.trace();
    const double tau = t(j) - t(ref);
    m(0, 0) += w;
    m(0, 1) += w * tau;
    m(1, 1) += w * tau * tau;
    used.push_back(j);
    wts.push_back(w);
    rs.push_back(nj.condensed);
  }
  m(1, 0) = m(0, 1);
  const Eigen::Matrix2d mi = m.inverse();
  Vec2 p = Vec2::Zero(), vel = Vec2::Zero();
  Mat2 cpp = Mat2::Zero(), cpv = Mat2::Zero(), cvv = Mat2::Zero();
  double t_mean = 0.0;
  for (size_t q = 0; q < used.size(); ++q) {
    const double tau = t(used[q]) - t(ref);
    const Eigen::Vector2d cj = mi * Eigen::Vector2d(1.0, tau) * wts[q];
    const Vec2 z = fixes.row(used[q]).transpose();
    p += cj(0) * z;
    vel += cj(1) * z;
    cpp += cj(0) * cj(0) * rs[q];
    cpv += cj(0) * cj(1) * rs[q];
    cvv += cj(1) * cj(1) * rs[q];
    t_mean += wts[q] * tau;
  }
  t_mean /= m(0, 0);
  if (!fallback) {
    st.fit_from = a;
    st.t_ref = t(ref);
    st.p = p;
    st.vel = vel;
    st.cpp = cpp;
    st.cpv = cpv;
    st.cvv = cvv;
  }
  const double lag = -t_mean;  // t_ref - weighted mean time: the age of the fit's velocity
  const double speed = vel.norm();
  const double heading = speed > 0.0 ? std::atan2(vel(1), vel(0)) : heading0;
  const Vec2 u(std::cos(heading), std::sin(heading)), nrm(-u(1), u(0));
  // (p, vel) -> (p, heading, speed): heading = atan2(vel), speed = |vel| (linearised).
  Eigen::Matrix<double, 4, 4> j4 = Eigen::Matrix<double, 4, 4>::Zero();
  j4.block<2, 2>(0, 0).setIdentity();
  if (speed > 0.0) j4.block<1, 2>(2, 2) = nrm.transpose() / speed;
  j4.block<1, 2>(3, 2) = u.transpose();
  Eigen::Matrix<double, 4, 4> c4;
  c4 << cpp, cpv, cpv.transpose(), cvv;
  const Eigen::Matrix<double, 4, 4> p4 = j4 * c4 * j4.transpose();
  st.state << p(0), p(1), heading, speed, 0.0;
  st.cov.setZero();
  st.cov.topLeftCorner<4, 4>() = p4;
  // Model terms: over `lag` the speed and heading change (v_b = v_fit + a lag,
  // theta_b = theta_fit + theta_dot lag) and the position leaves the line by 0.5 a lag^2
  // (along) and 0.5 v theta_dot lag^2 (across).
  const double sa = c.process_noise.sigma_accel;
  const double l2 = 0.5 * lag * lag;
  st.cov.topLeftCorner<2, 2>() += (l2 * sa) * (l2 * sa) * u * u.transpose() +
                                  (l2 * speed * sy) * (l2 * speed * sy) * nrm * nrm.transpose();
  st.cov(2, 2) += lag * lag * sy * sy;
  st.cov(2, 4) = st.cov(4, 2) = lag * sy * sy;
  st.cov(3, 3) += lag * lag * sa * sa;
  st.cov(4, 4) = sy * sy;
  constexpr double kPi = 3.14159265358979323846;
  if (!(speed > 0.0) || st.cov(2, 2) > kPi * kPi) {  // no direction: heading uninformative
    st.cov.row(2).setZero();
    st.cov.col(2).setZero();
    st.cov(2, 2) = kPi * kPi;
  }
  if (fallback) {  // too short a baseline: at least the configured prior spread
    st.cov(2, 2) = std::max(st.cov(2, 2), c.init_sigma_heading * c.init_sigma_heading);
    st.cov(3, 3) = std::max(st.cov(3, 3), c.init_sigma_speed * c.init_sigma_speed);
  }
  st.cov = 0.5 * (st.cov + st.cov.transpose()).eval();
  return st;
}

}  // namespace

TrackResult run_track(const Eigen::Ref<const Eigen::VectorXd>& t,
                      const Eigen::Ref<const RowsX2>& fixes,
                      const Eigen::Ref<const RowsX4>& mixtures, const TrackConfig& config,
                      const Eigen::Ref<const RowsX2>& ground_truth) {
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
  const int k_count = static_cast<int>(mixtures.rows() / n);
  KSE_CHECK(ground_truth.rows() == 0 || ground_truth.rows() == n,
            "ground_truth: must have shape (N, 2) with N = " << n << ", got " << ground_truth.rows()
                                                             << " rows");
  KSE_CHECK(ground_truth.allFinite(), "ground_truth: must be finite");
  check_config(config);
  std::vector<std::uint8_t> has_fix(n, 0);
  for (Eigen::Index i = 0; i < n; ++i) {
    const bool nx = std::isnan(fixes(i, 0)), ny = std::isnan(fixes(i, 1));
    KSE_CHECK(nx == ny, "fixes[" << i << "]: both coordinates must be NaN (no fix) or finite");
    if (nx) continue;
    KSE_CHECK(std::isfinite(fixes(i, 0)) && std::isfinite(fixes(i, 1)),
              "fixes[" << i << "]: must be finite or NaN, got inf");
    check_mixture(mixtures, static_cast<int>(i), k_count);
    has_fix[i] = 1;
  }

  // Start: given state at t[0], or the first fix(es).
  Start first_start;
  Eigen::Index start = 0;
  Vec5 s0;
  Mat5 p0;
  bool update_at_start = true;
  StepNoise noise;
  if (config.initial_state) {
    s0 = *config.initial_state;
    p0 = config.initial_cov ? *config.initial_cov : default_cov(config);
  } else {
    first_start = initialise(t, fixes, mixtures, k_count, has_fix, 0, config);
    KSE_CHECK(first_start.index >= 0,
              "fixes: at least one fix is needed when no initial_state is given");
    start = first_start.index;
    update_at_start = false;
    s0 = first_start.state;
    p0 = first_start.cov;
  }
  KSE_CHECK((p0 - p0.transpose()).cwiseAbs().maxCoeff() <= 1e-9 * p0.cwiseAbs().maxCoeff(),
            "initial_cov: must be symmetric");

  TrackResult res;
  res.states.resize(n, 5);
  res.covs.assign(n, Mat5::Zero());
  res.has_fix = has_fix;
  res.rejected.assign(n, 0);
  res.initialized.assign(n, 0);
  res.reinit.assign(n, 0);
  res.coasted.assign(n, 0);
  res.nis = Eigen::VectorXd::Constant(n, std::numeric_limits<double>::quiet_NaN());
  const bool gsf = config.filter == FilterKind::kGsf;
  const bool gt = ground_truth.rows() == n;
  res.has_ground_truth = gt;
  if (gt) {
    res.error = Eigen::VectorXd::Zero(n);
    res.level = Eigen::VectorXd::Zero(n);
    res.inside = Eigen::Matrix<bool, Eigen::Dynamic, 3>::Constant(n, 3, false);
  }

  std::optional<SquareRootUkf> spf;
  std::optional<GaussianSumFilter> bank;
  try {
    if (gsf) {
      bank.emplace(s0, p0, config.sigma_points, config.gsf);
    } else {
      spf.emplace(s0, p0, config.sigma_points);
    }
  } catch (const InvalidArgument& e) {
    throw InvalidArgument(std::string(config.initial_state ? "initial_cov/config: " : "") +
                          e.what());
  }
  const bool gating = config.gating != GatingMode::kNone && config.reject_level > 0.0;
  const double chi2_thr = gating ? chi2_quantile(1.0 - config.reject_level, 2) : 0.0;

  const bool flip = config.canonical_speed;
  auto canonicalize = [&]() {
    if (!flip) return;
    res.n_flips += gsf ? bank->canonicalize_speed() : (spf->canonicalize_speed() ? 1 : 0);
  };
  canonicalize();
  Eigen::Index reinit_at = -1;  // >= 0: restart pending at this step (coast until then)
  Start pending;
  FilterCounters retired;  // counters of filters replaced by a re-initialisation
  std::int64_t retired_merges = 0;
  for (Eigen::Index i = start; i < n; ++i) {
    bool init_step = i == start && !update_at_start;
    if (i > start) {
      const double dt = t(i) - t(i - 1);
      if (dt > config.reinit_gap && reinit_at < 0) {
        pending = initialise(t, fixes, mixtures, k_count, has_fix, i, config);
        reinit_at = pending.index;  // -1 when no fix follows: coast to the end
        if (reinit_at < 0) reinit_at = n;
      }
      if (i == reinit_at) {
        retired += gsf ? bank->counters() : spf->counters();
        retired_merges += gsf ? bank->merges() : 0;
        if (gsf) {
          bank.emplace(pending.state, pending.cov, config.sigma_points, config.gsf);
        } else {
          spf.emplace(pending.state, pending.cov, config.sigma_points);
        }
        canonicalize();
        res.reinit[i] = 1;
        ++res.n_reinit;
        reinit_at = -1;
        init_step = true;
      } else {
        // Equal sub-steps of at most max_predict_dt (at most 100000 per interval)
        // (a relative 1e-9 slack: dt = 0.1 from rounded time stamps is one step of 0.1).
        const double steps = std::min(1e5, std::ceil(dt / config.max_predict_dt * (1.0 - 1e-9)));
        const int m = std::max(1, static_cast<int>(steps));
        const double h = dt / m;
        for (int q = 0; q < m; ++q) {
          if (gsf) {
            bank->predict(h, config.process_noise);
          } else {
            spf->predict(h, config.process_noise);
          }
        }
      }
    }
    if (reinit_at >= 0) res.coasted[i] = 1;
    if (has_fix[i] && !init_step && reinit_at < 0) {
      ++res.n_fixes;
      const Vec2 z = fixes.row(i).transpose();
      const Vec5 prior_mean = gsf ? bank->mean() : spf->state();
      fill_noise(mixtures, static_cast<int>(i), k_count, prior_mean(2), noise);
      bool reject = false;
      if (gsf) {
        const Gaussian2 pc = bank->position_condensed();
        const Vec2 nu = z - pc.mean;
        const Mat2 s = pc.cov + noise.condensed;
        res.nis(i) = nu.dot(s.ldlt().solve(nu));
        if (gating && config.gating == GatingMode::kChi2) {
          reject = res.nis(i) > chi2_thr;
        } else if (gating) {
          const Gmm2 meas(noise.w, noise.cov_inertial);
          const Gmm2 pred = bank->predicted_measurement();
          reject = config.gating == GatingMode::kGm
                       ? gm_gate(nu, meas, pred, config.reject_level).reject
                       : mixture_chi2_gate(nu, meas, pred, config.reject_level).reject;
        }
        if (!reject) bank->update(z, noise.w, noise.cov_inertial);
      } else {
        const UpdateInfo info = spf->innovation(z, noise.condensed);
        res.nis(i) = info.nis;
        if (gating && config.gating == GatingMode::kChi2) {
          reject = info.nis > chi2_thr;
        } else if (gating) {
          const MeasurementPrediction mp = spf->predict_measurement();
          const Gmm2 meas(noise.w, noise.cov_inertial);
          const Gaussian2 pred{mp.mean, mp.cov};
          reject = config.gating == GatingMode::kGm
                       ? gm_gate(info.innovation, meas, pred, config.reject_level).reject
                       : mixture_chi2_gate(info.innovation, meas, pred, config.reject_level).reject;
        }
        if (!reject) spf->update(z, noise.condensed);
      }
      if (reject) {
        res.rejected[i] = 1;
        ++res.n_rejected;
      } else {
        canonicalize();
      }
    }
    res.initialized[i] = 1;
    const bool bridged = reinit_at >= 0 && pending.fit_from >= 0 && i >= pending.fit_from;
    if (bridged) {
      Vec5 sb;
      pending.bridge(t(i), sb, res.covs[i]);
      res.states.row(i) = sb.transpose();
    } else if (gsf) {
      Vec5 m;
      bank->moments(m, res.covs[i]);
      res.states.row(i) = m.transpose();
    } else {
      res.states.row(i) = spf->state().transpose();
      res.covs[i] = spf->cov();
    }
    if (gt) {
      const Vec2 g = ground_truth.row(i).transpose();
      const Vec2 est = res.states.row(i).head<2>().transpose();
      res.error(i) = (g - est).norm();
      if (gsf && !bridged) {
        res.level(i) = probability_level(bank->position_mixture(), g);
      } else {
        const Mat2 pc = res.covs[i].topLeftCorner<2, 2>();
        res.level(i) = probability_level(Gaussian2{est, pc}, g);
      }
      for (int k = 0; k < 3; ++k) res.inside(i, k) = res.level(i) <= kCredibilityLevels[k];
    }
  }
  for (Eigen::Index i = 0; i < start; ++i) {
    if (first_start.fit_from >= 0 && i >= first_start.fit_from) {
      Vec5 sb;
      first_start.bridge(t(i), sb, res.covs[i]);
      res.states.row(i) = sb.transpose();
    } else {
      res.states.row(i) = res.states.row(start);
      res.covs[i] = res.covs[start];
    }
  }
  res.n_r = res.n_fixes > 0 ? static_cast<double>(res.n_rejected) / res.n_fixes : 0.0;
  res.counters = retired;
  res.counters += gsf ? bank->counters() : spf->counters();
  res.merges = retired_merges + (gsf ? bank->merges() : 0);
  if (gt) {
    const Eigen::Index m = n - start;
    res.d_err = res.error.tail(m).mean();
    for (int k = 0; k < 3; ++k) {
      res.credibility(k) = static_cast<double>(res.inside.col(k).tail(m).count()) / m;
    }
  }
  return res;
}

}  // namespace kse
