// SPDX-License-Identifier: Apache-2.0
// evaluate_track: the statistics of run_track with ground truth, computed from the track alone
// (bit for bit), and position_nees (closed form, singular covariances).
#include <gtest/gtest.h>

#include <Eigen/Cholesky>
#include <Eigen/LU>
#include <cmath>
#include <cstring>
#include <limits>
#include <optional>
#include <random>
#include <string>

#include "curve_drive.h"
#include "kse/errors.h"
#include "kse/track.h"
#include "kse/tracker.h"

namespace {

using kse::Mat2;
using kse::Vec2;
using kse_test::curve_drive;
using kse_test::Drive;
using kse_test::RowsX2;

constexpr double kInf = std::numeric_limits<double>::infinity();
constexpr double kNaN = std::numeric_limits<double>::quiet_NaN();

template <class A, class B>
bool same_bytes(const A& a, const B& b) {
  return a.size() == b.size() &&
         std::memcmp(a.data(), b.data(), sizeof(*a.data()) * static_cast<std::size_t>(a.size())) ==
             0;
}

bool same_bytes(double a, double b) { return std::memcmp(&a, &b, sizeof a) == 0; }

kse::TrackConfig config(kse::FilterKind filter, kse::GatingMode gating, double share) {
  kse::TrackConfig c;
  c.filter = filter;
  c.gating = gating;
  c.reject_level = gating == kse::GatingMode::kNone ? 0.0 : 0.01;
  c.error_share = share;
  c.lost_rejections = 4;
  return c;
}

void expect_same(const kse::TrackEvaluation& e, const kse::TrackResult& r,
                 const std::string& what) {
  SCOPED_TRACE(what);
  EXPECT_TRUE(same_bytes(e.error, r.error));
  EXPECT_TRUE(same_bytes(e.level, r.level));
  EXPECT_TRUE(same_bytes(e.level_exact, r.level_exact));
  EXPECT_TRUE(same_bytes(e.nees, r.nees));
  EXPECT_TRUE(same_bytes(e.inside, r.inside));
  EXPECT_TRUE(same_bytes(e.credibility, r.credibility));
  EXPECT_TRUE(same_bytes(e.credibility_exact, r.credibility_exact));
  EXPECT_TRUE(same_bytes(e.d_err, r.d_err));
  EXPECT_TRUE(same_bytes(e.anees, r.anees));
  EXPECT_TRUE(same_bytes(e.fix_error, r.fix_error));
}

TEST(EvaluateTrack, EqualsRunTrackWithGroundTruthBitForBit) {
  const Drive d = curve_drive(220, 7);
  for (const auto filter : {kse::FilterKind::kSpf, kse::FilterKind::kGsf}) {
    for (const double share : {0.0, 0.5}) {
      for (const auto gating : {kse::GatingMode::kNone, kse::GatingMode::kChi2,
                                kse::GatingMode::kGm, kse::GatingMode::kMixtureChi2}) {
        const kse::TrackConfig c = config(filter, gating, share);
        const std::string what = std::string(filter == kse::FilterKind::kSpf ? "spf" : "gsf") +
                                 " share " + std::to_string(share) + " gating " +
                                 std::to_string(static_cast<int>(gating));
        const kse::TrackResult with = kse::run_track(d.t, d.fixes, d.mix, c, d.truth);
        const kse::TrackResult without = kse::run_track(d.t, d.fixes, d.mix, c);
        ASSERT_TRUE(with.has_ground_truth);
        ASSERT_FALSE(without.has_ground_truth);
        EXPECT_EQ(without.error.size(), 0);
        EXPECT_TRUE(std::isnan(without.fix_error));
        EXPECT_TRUE(same_bytes(with.states, without.states)) << what;  // the filter never sees gt
        expect_same(kse::evaluate_track(without, d.truth), with, what);
        expect_same(kse::evaluate_track(with, d.truth), with, what);
        EXPECT_GT(with.anees, 0.0) << what;
      }
    }
  }
}

TEST(EvaluateTrack, PerFixErrorSigmaTrack) {
  const Drive d = curve_drive(220, 3);
  for (const auto filter : {kse::FilterKind::kSpf, kse::FilterKind::kGsf}) {
    const kse::TrackConfig c = config(filter, kse::GatingMode::kGm, 0.0);
    const kse::TrackResult with = kse::run_track(d.t, d.fixes, d.mix, c, d.truth, d.sigma);
    const kse::TrackResult without = kse::run_track(d.t, d.fixes, d.mix, c, RowsX2(0, 2), d.sigma);
    expect_same(kse::evaluate_track(without, d.truth), with, "error_sigma");
  }
}

// The Tracker's rows evaluate each step with the same function: its levels and NEES are
// run_track's.
TEST(EvaluateTrack, TrackerRowsUseTheSameStepEvaluation) {
  const Drive d = curve_drive(220, 7);
  for (const auto filter : {kse::FilterKind::kSpf, kse::FilterKind::kGsf}) {
    const kse::TrackConfig c = config(filter, kse::GatingMode::kChi2, 0.5);
    const kse::TrackResult r = kse::run_track(d.t, d.fixes, d.mix, c, d.truth);
    kse::Tracker tr(c);
    std::vector<kse::TrackerRow> rows;
    for (Eigen::Index i = 0; i < d.t.size(); ++i) {
      std::optional<Vec2> fix;
      if (!std::isnan(d.fixes(i, 0))) fix = d.fixes.row(i).transpose();
      (void)tr.step(d.t(i), fix, d.mix.middleRows(2 * i, 2), kNaN,
                    Vec2(d.truth.row(i).transpose()));
      for (kse::TrackerRow& row : tr.take_final()) rows.push_back(std::move(row));
    }
    tr.finish();
    for (kse::TrackerRow& row : tr.take_final()) rows.push_back(std::move(row));
    ASSERT_EQ(static_cast<Eigen::Index>(rows.size()), d.t.size());
    for (const kse::TrackerRow& row : rows) {
      if (!row.initialized) continue;
      const Eigen::Index i = row.index;
      EXPECT_TRUE(same_bytes(row.error, r.error(i))) << i;
      EXPECT_TRUE(same_bytes(row.level, r.level(i))) << i;
      EXPECT_TRUE(same_bytes(row.level_exact, r.level_exact(i))) << i;
      EXPECT_TRUE(same_bytes(row.nees, r.nees(i))) << i;
      EXPECT_FALSE(row.position.has_value());  // only with TrackerOptions::position_distribution
    }
  }
}

TEST(EvaluateTrack, PositionDistributionOptionIsNotCheckpointed) {
  kse::TrackerOptions o;
  o.position_distribution = true;
  const kse::Tracker tr(kse::TrackConfig{}, o);
  EXPECT_THROW((void)tr.to_bytes(), kse::InvalidArgument);
}

TEST(EvaluateTrack, ChecksItsArguments) {
  const Drive d = curve_drive(120, 5);
  const kse::TrackResult r = kse::run_track(d.t, d.fixes, d.mix, kse::TrackConfig{});
  const RowsX2 short_gt = d.truth.topRows(100);
  EXPECT_THROW((void)kse::evaluate_track(r, short_gt), kse::InvalidArgument);
  RowsX2 bad = d.truth;
  bad(3, 1) = kNaN;
  EXPECT_THROW((void)kse::evaluate_track(r, bad), kse::InvalidArgument);
  kse::TrackResult cut = r;
  cut.position.pop_back();
  EXPECT_THROW((void)kse::evaluate_track(cut, d.truth), kse::InvalidArgument);
}

TEST(PositionNees, MatchesTheClosedFormForPositiveDefiniteCovariances) {
  std::mt19937 gen(11);
  std::normal_distribution<double> nd(0.0, 1.0);
  for (int k = 0; k < 200; ++k) {
    Eigen::Matrix2d a;
    a << nd(gen), nd(gen), nd(gen), nd(gen);
    const Mat2 p = a * a.transpose() + 0.1 * Mat2::Identity();
    const Vec2 e(2.0 * nd(gen), 2.0 * nd(gen));
    const double want = e.dot(p.inverse() * e);
    EXPECT_NEAR(kse::position_nees(e, p), want, 1e-9 * want);
    // the Tracker's expression, bit for bit
    const double ldlt = e.dot(p.ldlt().solve(e));
    EXPECT_TRUE(same_bytes(kse::position_nees(e, p), ldlt));
  }
  // an asymmetric P counts as its symmetric part
  Mat2 asym;
  asym << 4.0, 1.0, 0.0, 2.0;
  Mat2 sym;
  sym << 4.0, 0.5, 0.5, 2.0;
  const Vec2 e(1.0, -2.0);
  EXPECT_DOUBLE_EQ(kse::position_nees(e, asym), e.dot(sym.inverse() * e));
}

TEST(PositionNees, SingularCovariancesFollowThePseudoInverseRule) {
  const Mat2 line = (Mat2() << 4.0, 0.0, 0.0, 0.0).finished();
  EXPECT_NEAR(kse::position_nees(Vec2(2.0, 0.0), line), 1.0, 1e-15);  // error in the range
  EXPECT_EQ(kse::position_nees(Vec2(2.0, 0.5), line), kInf);          // error where P claims none
  EXPECT_EQ(kse::position_nees(Vec2(2.0, 1e-8), line), kInf);
  EXPECT_NEAR(kse::position_nees(Vec2(2.0, 1e-9), line), 1.0, 1e-15);  // <= 1e-9 * sigma 2
  EXPECT_EQ(kse::position_nees(Vec2(0.0, 0.0), Mat2::Zero()), 0.0);
  EXPECT_EQ(kse::position_nees(Vec2(1.0, 0.0), Mat2::Zero()), kInf);
  EXPECT_EQ(kse::position_nees(Vec2(1.0, 0.0), Mat2(-Mat2::Identity())), kInf);
  // eigenvalue ratio 1e-13: singular; a rotated line
  const double c = std::cos(0.3), s = std::sin(0.3);
  const Eigen::Matrix2d rot = (Eigen::Matrix2d() << c, -s, s, c).finished();
  const Mat2 thin = rot * Eigen::Vector2d(9.0, 9e-13).asDiagonal() * rot.transpose();
  EXPECT_NEAR(kse::position_nees(Vec2(rot * Vec2(3.0, 0.0)), thin), 1.0, 1e-12);
  EXPECT_EQ(kse::position_nees(Vec2(rot * Vec2(3.0, 0.1)), thin), kInf);
}

TEST(PositionNees, NonFiniteInputIsNan) {
  EXPECT_TRUE(std::isnan(kse::position_nees(Vec2(kNaN, 0.0), Mat2::Identity())));
  EXPECT_TRUE(std::isnan(kse::position_nees(Vec2(kInf, 0.0), Mat2::Identity())));
  Mat2 p = Mat2::Identity();
  p(0, 1) = kNaN;
  EXPECT_TRUE(std::isnan(kse::position_nees(Vec2(1.0, 0.0), p)));
}

}  // namespace
