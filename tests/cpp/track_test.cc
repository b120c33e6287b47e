// SPDX-License-Identifier: Apache-2.0
// run_track end to end (so that the sanitizer build covers the runner, its filter seam and the
// gates): outliers at the start and mid-drive, every filter x gating x fix-error model.
#include "kse/track.h"

#include <gtest/gtest.h>

#include <cmath>
#include <random>
#include <string>
#include <vector>

#include "kse/errors.h"

namespace {

using RowsX2 = Eigen::Matrix<double, Eigen::Dynamic, 2, Eigen::RowMajor>;
using RowsX4 = Eigen::Matrix<double, Eigen::Dynamic, 4, Eigen::RowMajor>;

struct Drive {
  Eigen::VectorXd t;
  RowsX2 fixes, truth;
  RowsX4 mix;
};

// 10 m/s along x at 10 Hz, 1.5 m fix noise, the given fixes moved 500 m off, K = 3 rows.
Drive straight_drive(int n, const std::vector<int>& outliers, std::uint32_t seed) {
  Drive d;
  d.t.resize(n);
  d.fixes.resize(n, 2);
  d.truth.resize(n, 2);
  d.mix.resize(3 * n, 4);
  std::mt19937 gen(seed);
  std::normal_distribution<double> nd(0.0, 1.5);
  for (int i = 0; i < n; ++i) {
    d.t(i) = 0.1 * i;
    d.truth.row(i) << 1.0 * i, 0.0;
    d.fixes.row(i) << d.truth(i, 0) + nd(gen), nd(gen);
    d.mix.row(3 * i) << 0.7, 1.0, 2.0, 0.0;
    d.mix.row(3 * i + 1) << 0.25, 3.0, 5.0, 0.0;
    d.mix.row(3 * i + 2) << 0.05, 400.0, 400.0, 0.0;
  }
  for (int i : outliers) d.fixes.row(i) += Eigen::RowVector2d(300.0, -400.0);
  return d;
}

TEST(TrackRun, NoCombinationEndsLostAfterOutliers) {
  const std::vector<std::vector<int>> cases = {{0}, {1}, {200, 201, 202, 203, 204, 205}};
  for (const auto& outliers : cases) {
    const Drive d = straight_drive(400, outliers, 3);
    for (auto filter : {kse::FilterKind::kSpf, kse::FilterKind::kGsf}) {
      for (auto gating : {kse::GatingMode::kNone, kse::GatingMode::kChi2, kse::GatingMode::kGm,
                          kse::GatingMode::kMixtureChi2}) {
        for (double share : {0.0, 0.5}) {
          kse::TrackConfig c;
          c.filter = filter;
          c.gating = gating;
          c.reject_level = gating == kse::GatingMode::kNone ? 0.0 : 0.01;
          c.error_share = share;
          // Without ground truth (the exact levels are evaluation, tested elsewhere): the
          // final error from the states.
          const kse::TrackResult r = kse::run_track(d.t, d.fixes, d.mix, c);
          ASSERT_TRUE(r.states.allFinite());
          const Eigen::Index last = r.states.rows() - 1;
          const double err = (r.states.row(last).head<2>() - d.truth.row(last)).norm();
          EXPECT_LT(err, 5.0) << "outliers at " << outliers[0];
          EXPECT_LT(r.states.col(3).cwiseAbs().maxCoeff(), 60.0);
          EXPECT_LT(r.n_r, 0.1);
        }
      }
    }
  }
}

TEST(TrackRun, ExactCredibilityIsAFraction) {
  const Drive d = straight_drive(60, {1}, 4);
  for (auto filter : {kse::FilterKind::kSpf, kse::FilterKind::kGsf}) {
    kse::TrackConfig c;
    c.filter = filter;
    c.error_share = 0.5;
    const kse::TrackResult r = kse::run_track(d.t, d.fixes, d.mix, c, d.truth);
    for (int k = 0; k < 3; ++k) {
      EXPECT_GE(r.credibility_exact(k), 0.0);
      EXPECT_LE(r.credibility_exact(k), 1.0);
    }
    EXPECT_TRUE(std::isfinite(r.anees) && r.anees > 0.0);
  }
}

TEST(TrackRun, AbsurdFixIsRejectedNotFatal) {
  Drive d = straight_drive(100, {}, 5);
  d.fixes.row(50) << 1e154, -1e154;
  for (auto gating :
       {kse::GatingMode::kChi2, kse::GatingMode::kGm, kse::GatingMode::kMixtureChi2}) {
    kse::TrackConfig c;
    c.filter = kse::FilterKind::kGsf;
    c.gating = gating;
    c.reject_level = 0.01;
    const kse::TrackResult r = kse::run_track(d.t, d.fixes, d.mix, c, d.truth);
    EXPECT_TRUE(r.rejected[50]);
    EXPECT_TRUE(r.states.allFinite());
  }
}

TEST(TrackRun, LongRejectionRunRestartsFromTheFixes) {
  // The filter is told it starts 2 km away with a tight covariance: chi2 gating rejects every
  // fix, so only the lost-track restart can bring it back.
  const Drive d = straight_drive(300, {}, 9);
  kse::TrackConfig c;
  c.gating = kse::GatingMode::kChi2;
  c.reject_level = 0.01;
  kse::Vec5 s0;
  s0 << 2000.0, 0.0, 0.0, 10.0, 0.0;
  c.initial_state = s0;
  c.initial_cov = kse::Mat5::Identity();
  const kse::TrackResult r = kse::run_track(d.t, d.fixes, d.mix, c, d.truth);
  EXPECT_EQ(r.n_restarts, 1);
  EXPECT_LT(r.error(r.error.size() - 1), 5.0);
  c.lost_rejections = 0;  // never restart: the track stays lost
  const kse::TrackResult lost = kse::run_track(d.t, d.fixes, d.mix, c, d.truth);
  EXPECT_EQ(lost.n_restarts, 0);
  EXPECT_GT(lost.error(lost.error.size() - 1), 1000.0);
}

TEST(TrackRun, ConsistentRejectedFixesRestartTheFilterAtOnce) {
  // Sparse fixes (every 3 s, a walker at 1.4 m/s, 1.5 m noise) and a filter told it starts 2 km
  // away: chi2 gating rejects every fix. With the lost-track counter out of reach, the third
  // rejected fix completes a consistent run spanning 6 s, and the filter restarts there from
  // the line through the three; without the consistency trigger the track stays lost.
  const int n = 20;
  Drive d;
  d.t.resize(n);
  d.fixes.resize(n, 2);
  d.truth.resize(n, 2);
  d.mix.resize(n, 4);
  std::mt19937 gen(4);
  std::normal_distribution<double> nd(0.0, 1.5);
  for (int i = 0; i < n; ++i) {
    d.t(i) = 3.0 * i;
    d.truth.row(i) << 1.4 * d.t(i), 0.0;
    d.fixes.row(i) << d.truth(i, 0) + nd(gen), nd(gen);
    d.mix.row(i) << 1.0, 1.5, 1.5, 0.0;
  }
  kse::TrackConfig c;
  c.gating = kse::GatingMode::kChi2;
  c.reject_level = 0.01;
  c.lost_rejections = 1000;  // the counter never reaches it on 20 fixes
  kse::Vec5 s0;
  s0 << 2000.0, 0.0, 0.0, 1.4, 0.0;
  c.initial_state = s0;
  c.initial_cov = kse::Mat5::Identity();
  const kse::TrackResult r = kse::run_track(d.t, d.fixes, d.mix, c, d.truth);
  EXPECT_EQ(r.n_consistent_restarts, 1);
  EXPECT_EQ(r.n_restarts, 1);
  EXPECT_TRUE(r.restarted_consistent[2] && r.restarted[2]);
  EXPECT_EQ(r.longest_rejected_run, 3);
  EXPECT_LT(r.error(n - 1), 5.0);
  c.consistent_fixes = 0;
  const kse::TrackResult lost = kse::run_track(d.t, d.fixes, d.mix, c, d.truth);
  EXPECT_EQ(lost.n_restarts, 0);
  EXPECT_GT(lost.error(n - 1), 1000.0);
  c.consistent_fixes = 2;  // a line through two fixes always fits: refused by name
  try {
    (void)kse::run_track(d.t, d.fixes, d.mix, c);
    ADD_FAILURE() << "consistent_fixes = 2 accepted";
  } catch (const kse::InvalidArgument& e) {
    EXPECT_NE(std::string(e.what()).find("consistent_fixes"), std::string::npos);
  }
}

TEST(TrackRun, BadCorrelationSettingsThrow) {
  const Drive d = straight_drive(20, {}, 1);
  kse::TrackConfig c;
  c.error_share = 1.0;
  EXPECT_THROW((void)kse::run_track(d.t, d.fixes, d.mix, c), kse::InvalidArgument);
  c.error_share = 0.5;
  c.error_tau = 0.0;
  EXPECT_THROW((void)kse::run_track(d.t, d.fixes, d.mix, c), kse::InvalidArgument);
  c.error_tau = 1.0;
  c.max_speed = -1.0;
  EXPECT_THROW((void)kse::run_track(d.t, d.fixes, d.mix, c), kse::InvalidArgument);
}

TEST(TrackRun, PerFixErrorSigmaIsTheShareModelForIsotropicNoise) {
  // One isotropic component of 2 m with error_share 0.6 against its white part sqrt(0.4) * 2 m
  // with error_sigma = sqrt(0.6) * 2 m per fix: the same filter (two code paths), every gate.
  const int n = 200;
  Drive d = straight_drive(n, {50}, 3);
  RowsX4 mix(n, 4), white(n, 4);
  for (int i = 0; i < n; ++i) {
    mix.row(i) << 1.0, 2.0, 2.0, 0.0;
    white.row(i) << 1.0, 2.0 * std::sqrt(0.4), 2.0 * std::sqrt(0.4), 0.0;
  }
  const Eigen::VectorXd sigma = Eigen::VectorXd::Constant(n, 2.0 * std::sqrt(0.6));
  for (auto filter : {kse::FilterKind::kSpf, kse::FilterKind::kGsf}) {
    for (auto gating :
         {kse::GatingMode::kNone, kse::GatingMode::kChi2, kse::GatingMode::kMixtureChi2}) {
      kse::TrackConfig c;
      c.filter = filter;
      c.gating = gating;
      c.reject_level = gating == kse::GatingMode::kNone ? 0.0 : 0.01;
      c.error_tau = 5.0;
      kse::Vec5 s0;
      s0 << 0.0, 0.0, 0.0, 10.0, 0.0;
      c.initial_state = s0;
      kse::TrackConfig cs = c;
      cs.error_share = 0.6;
      const kse::TrackResult a = kse::run_track(d.t, d.fixes, mix, cs, d.truth);
      const kse::TrackResult b = kse::run_track(d.t, d.fixes, white, c, d.truth, sigma);
      EXPECT_LT((a.states - b.states).cwiseAbs().maxCoeff(), 1e-8);
      EXPECT_EQ(a.rejected, b.rejected);
      EXPECT_NEAR(a.anees, b.anees, 1e-8);
    }
  }
}

TEST(TrackRun, BadErrorSigmaThrowsNamingIt) {
  const Drive d = straight_drive(20, {}, 1);
  kse::TrackConfig c;
  const auto message = [&](const Eigen::VectorXd& s, const kse::TrackConfig& cc) {
    try {
      (void)kse::run_track(d.t, d.fixes, d.mix, cc, RowsX2(0, 2), s);
    } catch (const kse::InvalidArgument& e) {
      return std::string(e.what());
    }
    return std::string();
  };
  EXPECT_NE(message(Eigen::VectorXd::Ones(19), c).find("error_sigma: must have shape (N,)"),
            std::string::npos);
  Eigen::VectorXd s = Eigen::VectorXd::Ones(20);
  s(4) = -1.0;
  EXPECT_NE(message(s, c).find("error_sigma[4]: must be finite and >= 1e-06"), std::string::npos);
  s(4) = 1.0;
  c.error_share = 0.5;
  EXPECT_NE(message(s, c).find("error_share: must be 0 with a per-fix error_sigma"),
            std::string::npos);
}

TEST(FilterCorrelated, FixErrorStepIsTheExactLinearPrediction) {
  std::mt19937 gen(11);
  std::normal_distribution<double> nd;
  Eigen::Matrix<double, 7, 7> a;
  for (int i = 0; i < 7; ++i)
    for (int j = 0; j < 7; ++j) a(i, j) = nd(gen);
  const Eigen::Matrix<double, 7, 7> p = a * a.transpose() + Eigen::Matrix<double, 7, 7>::Identity();
  Eigen::Matrix<double, 7, 1> x;
  for (int i = 0; i < 7; ++i) x(i) = nd(gen);
  x(2) = 0.3;
  kse::CorrelatedSquareRootUkf f(x, p);
  kse::Mat2 b;
  b << 2.0, 0.3, 0.3, 1.0;
  const double phi = 0.8;
  f.predict_fix_error(phi, b);
  Eigen::Matrix<double, 7, 7> t = Eigen::Matrix<double, 7, 7>::Identity();
  t(0, 5) = t(1, 6) = -(1.0 - phi);
  t(5, 5) = t(6, 6) = phi;
  Eigen::Matrix<double, 7, 2> g = Eigen::Matrix<double, 7, 2>::Zero();
  g.topRows<2>().setIdentity();
  g.bottomRows<2>().setIdentity();
  const Eigen::Matrix<double, 7, 7> ref =
      t * p * t.transpose() + (1.0 - phi * phi) * g * b * g.transpose();
  EXPECT_LT((f.cov() - ref).cwiseAbs().maxCoeff(), 1e-10);
  EXPECT_LT((f.state() - t * x).cwiseAbs().maxCoeff(), 1e-12);
  // The combined step (one unscented transform) equals the CTRV predict followed by the linear
  // step: the transform's statistics are linear in the propagated points.
  kse::CorrelatedSquareRootUkf seq(x, p), one(x, p);
  const kse::CtrvNoise noise;
  seq.predict(0.1, noise);
  seq.predict_fix_error(phi, b);
  one.predict(0.1, noise, phi, b);
  EXPECT_LT((seq.cov() - one.cov()).cwiseAbs().maxCoeff(), 1e-9);
  EXPECT_LT((seq.state() - one.state()).cwiseAbs().maxCoeff(), 1e-12);
  kse::SquareRootUkf white(x.head<5>(), p.topLeftCorner<5, 5>());
  EXPECT_THROW(white.predict_fix_error(phi, b), kse::InvalidArgument);
}

}  // namespace
