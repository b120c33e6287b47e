// SPDX-License-Identifier: Apache-2.0
// Whole-traversal runner: SPF or GSF (through the TrackFilter seam, track_filter.h) over fixes
// and car-frame noise mixtures, with gating (eqs. 12, 15), time-correlated fix errors, lost-track
// restarts and the evaluation of Table I (d_err, cov-credibility, exact levels, NEES, n_r).
#include <Eigen/Cholesky>
#include <Eigen/Eigenvalues>
#include <algorithm>
#include <cmath>
#include <limits>

#include "kse/errors.h"
#include "kse/filter.h"
#include "track_filter.h"

namespace kse {

namespace {

using RowsX2 = Eigen::Matrix<double, Eigen::Dynamic, 2, Eigen::RowMajor>;
using RowsX4 = Eigen::Matrix<double, Eigen::Dynamic, 4, Eigen::RowMajor>;
using detail::StepNoise;
using detail::TrackFilter;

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
  KSE_CHECK(std::isfinite(c.error_share) && c.error_share >= 0.0 && c.error_share < 1.0,
            "error_share: must lie in [0, 1), got " << c.error_share);
  KSE_CHECK(c.error_tau > 0.0,
            "error_tau: must be > 0 (inf = a constant bias), got " << c.error_tau);
  KSE_CHECK(c.error_max_sigma > 0.0,
            "error_max_sigma: must be > 0 (inf = no bound), got " << c.error_max_sigma);
  KSE_CHECK(c.lost_rejections >= 0,
            "lost_rejections: must be >= 0 (0 = never restart), got " << c.lost_rejections);
  KSE_CHECK(c.max_speed > 0.0, "max_speed: must be > 0 (inf = no bound), got " << c.max_speed);
  KSE_CHECK(!c.initial_cov || c.initial_state, "initial_cov: given without initial_state");
  if (c.initial_state) KSE_CHECK(c.initial_state->allFinite(), "initial_state: must be finite");
  if (c.initial_cov) KSE_CHECK(c.initial_cov->allFinite(), "initial_cov: must be finite");
}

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

// The noise mixture of step i, renormalised and rotated to inertial with heading; share of the
// dominant component's covariance goes to the correlated part, the rest stays white.
void fill_noise(const Eigen::Ref<const RowsX4>& mix, int i, int k_count, double heading,
                double share, StepNoise& out) {
  out.w.clear();
  out.cov_inertial.clear();
  out.condensed.setZero();
  double sum = 0.0, w_dom = -1.0;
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
    if (w > w_dom) {
      w_dom = w;
      out.dominant = ri;
    }
    out.w.push_back(w);
    out.cov_inertial.push_back((1.0 - share) * ri);
    out.condensed += w * (1.0 - share) * ri;
  }
  out.correlated = share * out.dominant;
}

// fill_noise with the correlated part's size bounded by max_sigma (per axis, m).
void fill_noise(const Eigen::Ref<const RowsX4>& mix, int i, int k_count, double heading,
                double share, double max_sigma, StepNoise& out) {
  fill_noise(mix, i, k_count, heading, share, out);
  const double var = 0.5 * out.correlated.trace();
  if (var > max_sigma * max_sigma) out.correlated *= max_sigma * max_sigma / var;
}

Mat5 default_cov(const TrackConfig& c) {
  Vec5 d;
  d << c.init_sigma_position, c.init_sigma_position, c.init_sigma_heading, c.init_sigma_speed,
      c.init_sigma_yaw_rate;
  return d.array().square().matrix().asDiagonal();
}

// Car-frame covariance of step i's dominant component (only its trace is used).
Mat2 car_dominant(const Eigen::Ref<const RowsX4>& mix, Eigen::Index i, int k_count) {
  StepNoise nz;
  fill_noise(mix, static_cast<int>(i), k_count, 0.0, 0.0, nz);
  return nz.dominant;
}

// Weighted sums of a constant-velocity line fit z = icpt + tau slope (per axis).
struct LineSums {
  double sw = 0.0, swt = 0.0, swtt = 0.0, swzz = 0.0;
  Vec2 swz = Vec2::Zero(), swtz = Vec2::Zero();
  void add(double w, double tau, const Vec2& z) {
    sw += w;
    swt += w * tau;
    swtt += w * tau * tau;
    swz += w * z;
    swtz += w * tau * z;
    swzz += w * z.squaredNorm();
  }
  [[nodiscard]] double det() const { return sw * swtt - swt * swt; }
  [[nodiscard]] Vec2 slope() const { return (sw * swtz - swt * swz) / det(); }
  [[nodiscard]] Vec2 intercept() const { return (swtt * swz - swt * swtz) / det(); }
};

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
  bool used_fit = false;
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
    // Robust to outliers: a fix that makes the residual exceed the 99.9 % quantile is left out
    // of the fit; three such fixes in a row end this anchor (the anchor itself may be the
    // outlier). Weights come from the dominant (heaviest) noise component, not the condensed
    // mixture, whose outlier component would make every fix look uninformative.
    LineSums ls;
    int count = 0, misses = 0;
    for (Eigen::Index j = i; j < n && t(j) - t(i) <= c.init_window; ++j) {
      if (!has_fix[j]) continue;
      const double w = 2.0 / car_dominant(mix, j, k_count).trace();
      const double tau = t(j) - t(i);
      const Vec2 z = fixes.row(j).transpose() - fixes.row(i).transpose();
      const LineSums before = ls;
      ls.add(w, tau, z);
      if (++count < 2) continue;
      const double det = ls.det();
      if (!(det > 0.0)) continue;
      const Vec2 slope = ls.slope(), icpt = ls.intercept();
      if (count >= 3) {
        const double rss = ls.swzz - icpt.dot(ls.swz) - slope.dot(ls.swtz);
        if (rss > chi2_quantile(0.999, 2 * (count - 2))) {
          ls = before;
          --count;
          if (++misses >= 3) break;
          continue;
        }
      }
      misses = 0;
      const double sd_slope = std::sqrt(ls.sw / det);  // per axis, independent of the fixes
      const double speed = slope.norm();
      if (speed * tau >= c.init_baseline && sd_slope <= c.init_sigma_speed &&
          sd_slope <= c.init_sigma_heading * speed && speed <= c.max_speed) {
        a = i;
        b = j;
        used_fit = true;
        break;
      }
    }
  }
  Start st;
  if (first < 0) return st;
  const bool fallback = b < 0;
  if (fallback) {  // the first fix and the next one that implies a possible speed
    a = first;
    const Vec2 z0 = fixes.row(a).transpose();
    for (Eigen::Index j = a + 1; j < n && b < 0 && t(j) - t(a) <= c.init_window; ++j) {
      if (!has_fix[j]) continue;
      if ((fixes.row(j).transpose() - z0).norm() <= c.max_speed * (t(j) - t(a))) b = j;
    }
  }
  const Vec2 za = fixes.row(a).transpose();
  StepNoise na;
  const double sy = c.init_sigma_yaw_rate;
  if (b < 0) {  // a single fix: nothing but the prior for heading and speed
    st.index = a;
    fill_noise(mix, static_cast<int>(a), k_count, 0.0, 0.0, na);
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
  const Vec2 zb = fixes.row(b).transpose();
  for (Eigen::Index j = a; j <= b; ++j) {
    if (!has_fix[j]) continue;
    StepNoise nj;
    fill_noise(mix, static_cast<int>(j), k_count, heading0, 0.0, nj);
    // With the line fit, the fixes the fit left out stay out (off the chord by more than the
    // 99.9 % radius of the dominant component plus the speed bound's slack).
    const Vec2 zj = fixes.row(j).transpose();
    if (used_fit && j != a && j != b) {
      const double tau_ab = (t(j) - t(a)) / (t(b) - t(a));
      const Vec2 on_chord = za + tau_ab * (zb - za);
      if ((zj - on_chord).squaredNorm() > chi2_quantile(0.999, 2) * nj.dominant.trace()) continue;
    }
    const double w = 2.0 / (used_fit ? nj.dominant.trace() : nj.condensed.trace());
    const double tau = t(j) - t(ref);
    m(0, 0) += w;
    m(0, 1) += w * tau;
    m(1, 1) += w * tau * tau;
    used.push_back(j);
    wts.push_back(w);
    rs.push_back(used_fit ? nj.dominant : nj.condensed);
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

// Validates the inputs of run_track; returns which steps carry a fix and sets k_count.
std::vector<std::uint8_t> check_inputs(const Eigen::Ref<const Eigen::VectorXd>& t,
                                       const Eigen::Ref<const RowsX2>& fixes,
                                       const Eigen::Ref<const RowsX4>& mixtures,
                                       const Eigen::Ref<const RowsX2>& ground_truth,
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
  return has_fix;
}

// chi2_2 quantile at 0.999: -2 ln(0.001).
constexpr double kLostNis = 13.815510557964274;

// One run of run_track: the filter behind the seam, the pending (re)start, the result.
class TrackRun {
 public:
  TrackRun(const Eigen::Ref<const Eigen::VectorXd>& t, const Eigen::Ref<const RowsX2>& fixes,
           const Eigen::Ref<const RowsX4>& mix, const Eigen::Ref<const RowsX2>& gt,
           const TrackConfig& c, std::vector<std::uint8_t> has_fix, int k_count)
      : t_(t), fixes_(fixes), mix_(mix), gt_(gt), c_(c), k_(k_count), n_(t.size()) {
    res_.has_fix = std::move(has_fix);
    res_.states.resize(n_, 5);
    res_.covs.assign(n_, Mat5::Zero());
    res_.rejected.assign(n_, 0);
    res_.initialized.assign(n_, 0);
    res_.reinit.assign(n_, 0);
    res_.restarted.assign(n_, 0);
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
  // The correlated part's covariance of the first fix at or after `from`, rotated with heading.
  Mat2 error_cov_at(Eigen::Index from, double heading) const {
    if (!(c_.error_share > 0.0)) return Mat2::Zero();
    for (Eigen::Index i = from; i < n_; ++i) {
      if (!res_.has_fix[i]) continue;
      StepNoise nz;
      fill_noise(mix_, static_cast<int>(i), k_, heading, c_.error_share, c_.error_max_sigma, nz);
      return nz.correlated;
    }
    return c_.error_share * Mat2::Identity();
  }

  void make_filter(const Vec5& s0, const Mat5& p0, Eigen::Index at) {
    last_b_ = error_cov_at(at, s0(2));
    try {
      filter_ = detail::make_track_filter(c_, s0, p0, last_b_);
    } catch (const InvalidArgument& e) {
      throw InvalidArgument(std::string(c_.initial_state ? "initial_cov/config: " : "") + e.what());
    }
    if (c_.canonical_speed && filter_->canonicalize()) ++res_.n_flips;
    rejections_ = 0;
  }

  // Start: the given state at t[0], or the first fix(es).
  void start() {
    Vec5 s0;
    Mat5 p0;
    if (c_.initial_state) {
      s0 = *c_.initial_state;
      p0 = c_.initial_cov ? *c_.initial_cov : default_cov(c_);
    } else {
      first_ = initialise(t_, fixes_, mix_, k_, res_.has_fix, 0, c_);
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
    pending_ = initialise(t_, fixes_, mix_, k_, res_.has_fix, from, c_);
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
    if (c_.error_share > 0.0 && res_.has_fix[i]) {
      fill_noise(mix_, static_cast<int>(i), k_, filter_->heading(), c_.error_share,
                 c_.error_max_sigma, noise_);
      last_b_ = noise_.correlated;
    }
    const double phi = std::exp(-h / c_.error_tau);
    for (int q = 0; q < m; ++q) filter_->predict(h, c_.process_noise, phi, last_b_);
    return false;
  }

  void use_fix(Eigen::Index i) {
    ++res_.n_fixes;
    const Vec2 z = fixes_.row(i).transpose();
    fill_noise(mix_, static_cast<int>(i), k_, filter_->heading(), c_.error_share,
               c_.error_max_sigma, noise_);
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
    if (c_.lost_rejections > 0 && rejections_ >= c_.lost_rejections) schedule(i + 1, true);
    if (reject) {
      res_.rejected[i] = 1;
      ++res_.n_rejected;
      return;
    }
    if (c_.canonical_speed && filter_->canonicalize()) ++res_.n_flips;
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
    res_.error(i) = (g - est).norm();
    if (bridged) {
      res_.level(i) = res_.level_exact(i) = probability_level(Gaussian2{est, pc}, g);
    } else {
      res_.level(i) = filter_->level(g);
      res_.level_exact(i) = filter_->level_exact(g);
    }
    const Vec2 e = g - est;
    res_.nees(i) = e.dot(pc.ldlt().solve(e));
    for (int k = 0; k < 3; ++k) res_.inside(i, k) = res_.level(i) <= kCredibilityLevels[k];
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
    if (res_.has_ground_truth) {
      const Eigen::Index m = n_ - start_;
      res_.d_err = res_.error.tail(m).mean();
      res_.anees = res_.nees.tail(m).mean();
      for (int k = 0; k < 3; ++k) {
        res_.credibility(k) = static_cast<double>(res_.inside.col(k).tail(m).count()) / m;
        res_.credibility_exact(k) =
            static_cast<double>(
                (res_.level_exact.tail(m).array() <= kCredibilityLevels[k]).count()) /
            m;
      }
    }
    return std::move(res_);
  }

  const Eigen::Ref<const Eigen::VectorXd>& t_;
  const Eigen::Ref<const RowsX2>& fixes_;
  const Eigen::Ref<const RowsX4>& mix_;
  const Eigen::Ref<const RowsX2>& gt_;
  const TrackConfig& c_;
  const int k_;
  const Eigen::Index n_;
  TrackResult res_;
  std::unique_ptr<TrackFilter> filter_;
  Start first_, pending_;
  Eigen::Index start_ = 0, reinit_at_ = -1;  // reinit_at_ >= 0: restart pending (coasting)
  bool update_at_start_ = true, pending_lost_ = false;
  int rejections_ = 0;  // consecutive rejected fixes
  Mat2 last_b_ = Mat2::Zero();
  StepNoise noise_;
  FilterCounters retired_;  // counters of filters replaced by a restart
  std::int64_t retired_merges_ = 0;
};

}  // namespace

TrackResult run_track(const Eigen::Ref<const Eigen::VectorXd>& t,
                      const Eigen::Ref<const RowsX2>& fixes,
                      const Eigen::Ref<const RowsX4>& mixtures, const TrackConfig& config,
                      const Eigen::Ref<const RowsX2>& ground_truth) {
  int k_count = 0;
  std::vector<std::uint8_t> has_fix =
      check_inputs(t, fixes, mixtures, ground_truth, config, k_count);
  return TrackRun(t, fixes, mixtures, ground_truth, config, std::move(has_fix), k_count).run();
}

}  // namespace kse
