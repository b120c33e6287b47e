// SPDX-License-Identifier: Apache-2.0
// run_track's (re)initialisation from the fixes (TrackConfig): an anchor found by a growing
// constant-velocity line fit, the weighted least-squares start at its end and the start's
// covariance; and the step noise in the inertial frame that the runner and the start use.
#include <Eigen/Core>
#include <Eigen/LU>
#include <algorithm>
#include <cmath>
#include <optional>
#include <vector>

#include "detail/mat2.h"
#include "detail/track_internal.h"
#include "kse/errors.h"
#include "kse/gmm.h"
#include "kse/track_components.h"

namespace kse::detail {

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
    const Mat2 rc = cov_from_row(row(1), row(2), row(3));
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

void Start::bridge(double tt, Vec5& s, Mat5& c) const {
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

namespace {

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

// The anchor search: the fix pair (a, b) of a line fit that reaches the baseline (a, b = -1:
// none); first = the first fix at or after from (-1: none).
struct Anchor {
  Eigen::Index a = -1, b = -1, first = -1;
};

// Grows a constant-velocity fit (weights 2 / tr R_j, times from t_i) over the fixes after the
// anchor candidate i; returns the fix b that completes it (-1: none). Accepts b when the fitted
// displacement reaches init_baseline and the fitted velocity's standard deviation is at most
// init_sigma_speed and init_sigma_heading * speed (the first depends on the time stamps and
// noise only, so it does not select lucky fixes); gives up on this anchor when the line no
// longer fits (residual chi2 above its 99.9 % quantile: the car stopped, turned or changed
// speed) or the window ends.
// Robust to outliers: a fix that makes the residual exceed the 99.9 % quantile is left out of
// the fit; three such fixes in a row end this anchor (the anchor itself may be the outlier).
// Weights come from the dominant (heaviest) noise component, not the condensed mixture, whose
// outlier component would make every fix look uninformative.
Eigen::Index grow_line_fit(const TrackInputs& in, Eigen::Index i, const TrackConfig& c,
                           bool& limited) {
  const Eigen::Index n = in.t.size();
  LineSums ls;
  int count = 0, misses = 0;
  Eigen::Index j = i;
  for (; j < n && in.t(j) - in.t(i) <= c.init_window; ++j) {
    if (!in.has_fix[j]) continue;
    const double w = 2.0 / car_dominant(in.mix, j, in.k_count).trace();
    const double tau = in.t(j) - in.t(i);
    const Vec2 z = in.fixes.row(j).transpose() - in.fixes.row(i).transpose();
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
      return j;
    }
  }
  if (j == n) limited = true;  // the window reaches past the last step: more steps may decide
  return -1;
}

// limited: set when the answer may change with steps after the last one (the Tracker waits).
// resume (optional): the candidates before resume->candidate are skipped (they failed before:
// a failure that was not limited stays one); with stop_when_limited the search ends at the first
// candidate whose fit is limited (the answer is then limited whatever follows) and
// resume->candidate becomes that candidate (n when every candidate so far failed).
Anchor find_anchor(const TrackInputs& in, Eigen::Index from, const TrackConfig& c, bool& limited,
                   SearchResume* resume) {
  const Eigen::Index n = in.t.size();
  Anchor an;
  for (Eigen::Index j = from; j < n && an.first < 0; ++j)
    if (in.has_fix[j]) an.first = j;
  Eigen::Index i = std::max(from, resume ? resume->candidate : from);
  for (; i < n && an.b < 0; ++i) {
    if (!in.has_fix[i]) continue;
    // Anchors only within init_window of the first fix: with noisy fixes (a wide predicted
    // mixture) no line may qualify for minutes, and waiting that long (coasting after a gap)
    // is worse than the two-fix start below.
    if (in.t(i) - in.t(an.first) > c.init_window) break;
    bool grow_limited = false;
    const Eigen::Index b = grow_line_fit(in, i, c, grow_limited);
    if (grow_limited && resume && resume->stop_when_limited) {
      limited = true;
      resume->candidate = i;
      return Anchor{-1, -1, an.first};
    }
    limited = limited || grow_limited;
    if (b >= 0) {
      an.a = i;
      an.b = b;
    }
  }
  if (i >= n && an.b < 0) limited = true;
  if (resume && limited) resume->candidate = i;
  return an;
}

// The weighted least-squares line z_j = p + (t_j - t_ref) vel + e_j over the fixes a..b
// (weights 2 / tr R_j). The estimate is linear in the fixes, sum_j c_j z_j, so its covariance is
// exactly sum_j c_j c_j^T (x) R_j (R_j rotated with the chord's heading).
struct LineFit {
  Vec2 p = Vec2::Zero(), vel = Vec2::Zero();
  Mat2 cpp = Mat2::Zero(), cpv = Mat2::Zero(), cvv = Mat2::Zero();
  double t_mean = 0.0;  // weighted mean of t_j - t_ref
};

LineFit fit_line(const TrackInputs& in, Eigen::Index a, Eigen::Index b, Eigen::Index ref,
                 double heading0, bool used_fit) {
  const auto& t = in.t;
  const auto& fixes = in.fixes;
  const Vec2 za = fixes.row(a).transpose();
  Eigen::Matrix2d m = Eigen::Matrix2d::Zero();
  std::vector<Eigen::Index> used;
  std::vector<double> wts;
  std::vector<Mat2> rs;
  const Vec2 zb = fixes.row(b).transpose();
  for (Eigen::Index j = a; j <= b; ++j) {
    if (!in.has_fix[j]) continue;
    StepNoise nj;
    fill_noise(in.mix, static_cast<int>(j), in.k_count, heading0, 0.0, nj);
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
  LineFit f;
  for (size_t q = 0; q < used.size(); ++q) {
    const double tau = t(used[q]) - t(ref);
    const Eigen::Vector2d cj = mi * Eigen::Vector2d(1.0, tau) * wts[q];
    const Vec2 z = fixes.row(used[q]).transpose();
    f.p += cj(0) * z;
    f.vel += cj(1) * z;
    f.cpp += cj(0) * cj(0) * rs[q];
    f.cpv += cj(0) * cj(1) * rs[q];
    f.cvv += cj(1) * cj(1) * rs[q];
    f.t_mean += wts[q] * tau;
  }
  f.t_mean /= m(0, 0);
  return f;
}

// The start from a line fit: state (p, heading, speed, 0) and its covariance, the fit's
// propagated through (p, vel) -> (p, heading, speed) plus the model terms over the fit's lag.
void start_from_fit(const LineFit& f, double heading0, bool fallback, const TrackConfig& c,
                    Start& st) {
  const double sy = c.init_sigma_yaw_rate;
  const double lag = -f.t_mean;  // t_ref - weighted mean time: the age of the fit's velocity
  const double speed = f.vel.norm();
  const double heading = speed > 0.0 ? std::atan2(f.vel(1), f.vel(0)) : heading0;
  const Vec2 u(std::cos(heading), std::sin(heading)), nrm(-u(1), u(0));
  // (p, vel) -> (p, heading, speed): heading = atan2(vel), speed = |vel| (linearised).
  Eigen::Matrix<double, 4, 4> j4 = Eigen::Matrix<double, 4, 4>::Zero();
  j4.block<2, 2>(0, 0).setIdentity();
  if (speed > 0.0) j4.block<1, 2>(2, 2) = nrm.transpose() / speed;
  j4.block<1, 2>(3, 2) = u.transpose();
  Eigen::Matrix<double, 4, 4> c4;
  c4 << f.cpp, f.cpv, f.cpv.transpose(), f.cvv;
  const Eigen::Matrix<double, 4, 4> p4 = j4 * c4 * j4.transpose();
  st.state << f.p(0), f.p(1), heading, speed, 0.0;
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
}

// A single fix a: nothing but the prior for speed and yaw rate; the heading unknown.
Start single_fix_start(const TrackInputs& in, Eigen::Index a, const TrackConfig& c) {
  Start st;
  const Vec2 za = in.fixes.row(a).transpose();
  const double sy = c.init_sigma_yaw_rate;
  StepNoise na;
  st.index = a;
  fill_noise(in.mix, static_cast<int>(a), in.k_count, 0.0, 0.0, na);
  st.state << za(0), za(1), 0.0, 0.0, 0.0;
  st.cov.setZero();
  st.cov.topLeftCorner<2, 2>() = na.condensed;
  // One fix says nothing about the direction of travel: the heading's prior is uninformative
  // (variance pi^2, as for a line fit without direction), not init_sigma_heading about 0.
  st.cov(2, 2) = std::max(kPi * kPi, c.init_sigma_heading * c.init_sigma_heading);
  st.cov(3, 3) = c.init_sigma_speed * c.init_sigma_speed;
  st.cov(4, 4) = sy * sy;
  return st;
}

}  // namespace

RunFit fit_run(const TrackInputs& in, const std::vector<Eigen::Index>& idx, const TrackConfig& c) {
  KSE_CHECK(idx.size() >= 2, "fit_run: needs at least two fixes, got " << idx.size());
  const Eigen::Index last = idx.back();
  const double t_ref = in.t(last);
  const Vec2 z_ref = in.fixes.row(last).transpose();
  const Vec2 chord = z_ref - in.fixes.row(idx.front()).transpose();
  const double heading0 = std::atan2(chord(1), chord(0));
  // Normal equations of theta = (p - z_ref, vel) with H_j = [I, tau_j I].
  Eigen::Matrix4d a = Eigen::Matrix4d::Zero();
  Eigen::Vector4d b = Eigen::Vector4d::Zero();
  std::vector<Mat2> rinv;
  double sw = 0.0, swt = 0.0;
  for (const Eigen::Index j : idx) {
    StepNoise nj;
    fill_noise(in.mix, static_cast<int>(j), in.k_count, heading0, 0.0, nj);
    const Mat2 ri = nj.condensed.inverse();
    const double tau = in.t(j) - t_ref;
    const Vec2 z = in.fixes.row(j).transpose() - z_ref;
    a.topLeftCorner<2, 2>() += ri;
    a.topRightCorner<2, 2>() += tau * ri;
    a.bottomRightCorner<2, 2>() += tau * tau * ri;
    b.head<2>() += ri * z;
    b.tail<2>() += tau * ri * z;
    rinv.push_back(ri);
    sw += ri.trace();
    swt += ri.trace() * tau;
  }
  a.bottomLeftCorner<2, 2>() = a.topRightCorner<2, 2>().transpose();
  const Eigen::Matrix4d ai = a.inverse();
  const Eigen::Vector4d th = ai * b;
  RunFit out;
  for (std::size_t q = 0; q < idx.size(); ++q) {
    const double tau = in.t(idx[q]) - t_ref;
    const Vec2 r = in.fixes.row(idx[q]).transpose() - z_ref - th.head<2>() - tau * th.tail<2>();
    out.chi2 += r.dot(rinv[q] * r);
  }
  out.dof = 2 * static_cast<int>(idx.size()) - 4;
  LineFit f;
  f.p = z_ref + th.head<2>();
  f.vel = th.tail<2>();
  f.cpp = 0.5 * (ai.topLeftCorner<2, 2>() + ai.topLeftCorner<2, 2>().transpose());
  f.cpv = ai.topRightCorner<2, 2>();
  f.cvv = 0.5 * (ai.bottomRightCorner<2, 2>() + ai.bottomRightCorner<2, 2>().transpose());
  f.t_mean = swt / sw;
  out.p = f.p;
  out.cpp = f.cpp;
  out.start.index = last;
  start_from_fit(f, heading0, false, c, out.start);
  return out;
}

Start initialise(const TrackInputs& in, Eigen::Index from, const TrackConfig& c, bool* data_limited,
                 SearchResume* resume) {
  const auto& t = in.t;
  const Eigen::Index n = t.size();
  bool limited = false;
  const Anchor an = find_anchor(in, from, c, limited, resume);
  if (data_limited) *data_limited = limited;
  if (limited && resume && resume->stop_when_limited) return Start{};
  Eigen::Index a = an.a, b = an.b;
  const bool used_fit = b >= 0;
  if (an.first < 0) return Start{};
  const bool fallback = b < 0;
  if (fallback) {  // the first fix and the next one that implies a possible speed
    a = an.first;
    const Vec2 z0 = in.fixes.row(a).transpose();
    Eigen::Index j = a + 1;
    for (; j < n && b < 0 && t(j) - t(a) <= c.init_window; ++j) {
      if (!in.has_fix[j]) continue;
      if ((in.fixes.row(j).transpose() - z0).norm() <= c.max_speed * (t(j) - t(a))) b = j;
    }
    if (j >= n && b < 0 && data_limited) *data_limited = true;
  }
  if (b < 0) return single_fix_start(in, a, c);
  // The filter starts at b, from the line fit over a..b about t_ref = t_b. Fallback (no
  // baseline pair): the filter starts at a, from the line through z_a and z_b.
  const Eigen::Index ref = fallback ? a : b;
  Start st;
  st.index = ref;
  const Vec2 chord = in.fixes.row(b).transpose() - in.fixes.row(a).transpose();
  const double heading0 = std::atan2(chord(1), chord(0));
  const LineFit f = fit_line(in, a, b, ref, heading0, used_fit);
  if (!fallback) {
    st.fit_from = a;
    st.t_ref = t(ref);
    st.p = f.p;
    st.vel = f.vel;
    st.cpp = f.cpp;
    st.cpv = f.cpv;
    st.cvv = f.cvv;
  }
  start_from_fit(f, heading0, fallback, c, st);
  return st;
}

}  // namespace kse::detail

namespace kse {

std::optional<InitiatorStart> BuiltinInitiator::start(const InitiatorInput& in) {
  const auto n = static_cast<std::size_t>(in.t.size());
  KSE_CHECK(in.fixes.rows() == in.t.size() && in.has_fix.size() == n && in.k >= 1 &&
                in.mixtures.rows() == in.t.size() * in.k,
            "initiator: the input's t, fixes, has_fix and mixtures must have n, n, n and n k rows");
  const Eigen::Ref<const Eigen::VectorXd> t(in.t);
  const Eigen::Ref<const detail::RowsX2> fixes(in.fixes);
  const Eigen::Ref<const detail::RowsX4> mix(in.mixtures);
  bool limited = false;
  const detail::Start s = detail::initialise(detail::TrackInputs{t, fixes, mix, in.k, in.has_fix},
                                             0, in.config, &limited);
  if ((limited && !in.end) || s.index < 0) return std::nullopt;
  return InitiatorStart{in.first_index + s.index, s.state, s.cov};
}

}  // namespace kse
