// SPDX-License-Identifier: Apache-2.0
// kse::Tracker: a hand loop over it equals run_track row for row, bit for bit (run_track is such
// a loop; this one takes the rows as they come, with a copy and a checkpoint taken mid-drive);
// the rows come out once each, in order; predict() leaves the Tracker unchanged; bad input
// throws naming the argument and leaves the Tracker as it was.
#include "kse/tracker.h"

#include <gtest/gtest.h>

#include <algorithm>
#include <cmath>
#include <cstring>
#include <functional>
#include <limits>
#include <optional>
#include <random>
#include <string>
#include <vector>

#include "curve_drive.h"
#include "kse/errors.h"
#include "kse/names.h"
#include "kse/track.h"

namespace {

using RowsX2 = Eigen::Matrix<double, Eigen::Dynamic, 2, Eigen::RowMajor>;
using RowsX4 = Eigen::Matrix<double, Eigen::Dynamic, 4, Eigen::RowMajor>;
constexpr double kNaN = std::numeric_limits<double>::quiet_NaN();

using kse_test::curve_drive;
using kse_test::Drive;

std::vector<kse::TrackConfig> configs() {
  std::vector<kse::TrackConfig> out;
  for (auto filter : {kse::FilterKind::kSpf, kse::FilterKind::kGsf}) {
    for (auto gating : {kse::GatingMode::kNone, kse::GatingMode::kChi2, kse::GatingMode::kGm,
                        kse::GatingMode::kMixtureChi2}) {
      for (double share : {0.0, 0.5}) {
        kse::TrackConfig c;
        c.filter = filter;
        c.gating = gating;
        c.reject_level = gating == kse::GatingMode::kNone ? 0.0 : 0.01;
        c.error_share = share;
        c.lost_rejections = 4;
        out.push_back(c);
      }
    }
  }
  return out;
}

bool same_bits(double a, double b) { return std::memcmp(&a, &b, sizeof a) == 0; }

template <class M>
bool same_bits(const M& a, const M& b) {
  return a.size() == b.size() && std::memcmp(a.data(), b.data(), sizeof(double) * a.size()) == 0;
}

// Steps i0..i1-1 of d into tr, the rows that come out appended to rows.
void feed(kse::Tracker& tr, const Drive& d, int i0, int i1, bool gt, bool sigma,
          std::vector<kse::TrackerRow>& rows) {
  for (int i = i0; i < i1; ++i) {
    std::optional<Eigen::Vector2d> fix, g;
    if (!std::isnan(d.fixes(i, 0))) fix = d.fixes.row(i).transpose();
    if (gt) g = d.truth.row(i).transpose();
    const double s = sigma && fix ? d.sigma(i) : kNaN;
    const kse::TrackerRow now = tr.step(d.t(i), fix, d.mix.middleRows(2 * i, 2), s, g);
    EXPECT_EQ(now.index, i);
    kse::TrackerRow row;
    while (tr.pop_final(row)) rows.push_back(row);
    // The step's own row is final exactly when every step so far has its final row out.
    EXPECT_EQ(now.final, rows.size() == static_cast<std::size_t>(i + 1));
  }
}

// The rows against run_track's result, every number bit for bit.
void expect_rows_equal(const std::vector<kse::TrackerRow>& rows, const kse::TrackResult& r,
                       const std::string& what) {
  ASSERT_EQ(rows.size(), static_cast<std::size_t>(r.states.rows())) << what;
  for (std::size_t i = 0; i < rows.size(); ++i) {
    const kse::TrackerRow& x = rows[i];
    ASSERT_EQ(x.index, static_cast<std::int64_t>(i)) << what;
    ASSERT_TRUE(x.final) << what;
    const kse::Vec5 s = r.states.row(static_cast<Eigen::Index>(i)).transpose();
    ASSERT_TRUE(same_bits(x.state, s)) << what << " step " << i;
    ASSERT_TRUE(same_bits(x.cov, r.covs[i])) << what << " step " << i;
    ASSERT_EQ(x.rejected, r.rejected[i] != 0) << what << " step " << i;
    ASSERT_EQ(x.initialized, r.initialized[i] != 0) << what << " step " << i;
    ASSERT_EQ(x.reinit, r.reinit[i] != 0) << what;
    ASSERT_EQ(x.restarted, r.restarted[i] != 0) << what;
    ASSERT_EQ(x.coasted, r.coasted[i] != 0) << what;
    ASSERT_TRUE(same_bits(x.nis, r.nis(static_cast<Eigen::Index>(i))) ||
                (std::isnan(x.nis) && std::isnan(r.nis(static_cast<Eigen::Index>(i)))))
        << what;
    if (r.has_ground_truth && x.initialized) {
      ASSERT_TRUE(same_bits(x.level_exact, r.level_exact(static_cast<Eigen::Index>(i)))) << what;
      ASSERT_TRUE(same_bits(x.nees, r.nees(static_cast<Eigen::Index>(i)))) << what;
    }
  }
}

TEST(Tracker, HandLoopWithCopyAndCheckpointEqualsRunTrack) {
  const Drive d = curve_drive(260, 11);
  int restarts = 0, reinits = 0;
  for (const kse::TrackConfig& c : configs()) {
    for (bool sigma : {false, true}) {
      if (sigma && c.error_share > 0.0) continue;
      const std::string what = std::string(kse::to_string(c.filter)) + "/" +
                               std::string(kse::to_string(c.gating)) + "/" +
                               std::to_string(c.error_share) + (sigma ? "/sigma" : "");
      // The GSF's exact levels (a highest-density region per step) only on the SPF: time.
      const bool gt = c.filter == kse::FilterKind::kSpf;
      const kse::TrackResult r =
          kse::run_track(d.t, d.fixes, d.mix, c, gt ? RowsX2(d.truth) : RowsX2(0, 2),
                         sigma ? d.sigma : Eigen::VectorXd());
      restarts += static_cast<int>(r.n_restarts);
      reinits += static_cast<int>(r.n_reinit);
      kse::Tracker tr(c, kse::TrackerOptions{sigma, false});
      std::vector<kse::TrackerRow> rows;
      feed(tr, d, 0, 100, gt, sigma, rows);
      // A copy and a checkpoint taken here resume as the original does.
      kse::Tracker copy = tr;
      kse::Tracker restored = kse::Tracker::from_bytes(tr.to_bytes());
      std::vector<kse::TrackerRow> rows_copy = rows, rows_restored = rows;
      for (auto* p : {&tr, &copy, &restored}) {
        auto& out = p == &tr ? rows : (p == &copy ? rows_copy : rows_restored);
        feed(*p, d, 100, 260, gt, sigma, out);
        p->finish();
        kse::TrackerRow row;
        while (p->pop_final(row)) out.push_back(row);
      }
      expect_rows_equal(rows, r, what);
      expect_rows_equal(rows_copy, r, what + " (copy)");
      expect_rows_equal(rows_restored, r, what + " (from_bytes)");
      const kse::TrackerCounters n = restored.counters();
      EXPECT_EQ(n.n_fixes, r.n_fixes) << what;
      EXPECT_EQ(n.n_rejected, r.n_rejected) << what;
      EXPECT_EQ(n.merges, r.merges) << what;
      EXPECT_EQ(n.n_flips, r.n_flips) << what;
      EXPECT_EQ(n.n_restarts, r.n_restarts) << what;
    }
  }
  // The drive exercises the restarts (not only the steady state).
  EXPECT_GT(restarts, 0);
  EXPECT_GT(reinits, 0);
}

TEST(Tracker, StartIsDecidedAtTheFixThatCompletesTheLine) {
  const Drive d = curve_drive(60, 5);
  kse::TrackConfig c;
  kse::Tracker tr(c);
  std::vector<kse::TrackerRow> rows;
  feed(tr, d, 0, 60, false, false, rows);
  tr.finish();
  kse::TrackerRow row;
  while (tr.pop_final(row)) rows.push_back(row);
  const std::int64_t start = tr.start_index();
  ASSERT_GT(start, 0);
  // 10 m/s and a 5 m baseline: the line is complete within two seconds, the rows before it are
  // not initialised, and every row from the start on was final when its step was taken.
  EXPECT_LT(d.t(start), 2.0);
  for (std::int64_t i = 0; i < 60; ++i) EXPECT_EQ(rows[i].initialized, i >= start);
}

TEST(Tracker, PredictLeavesTheTrackerUnchanged) {
  const Drive d = curve_drive(40, 7);
  kse::TrackConfig c;
  c.filter = kse::FilterKind::kGsf;
  c.error_share = 0.4;
  kse::Tracker tr(c);
  std::vector<kse::TrackerRow> rows;
  feed(tr, d, 0, 30, false, false, rows);
  const std::vector<std::uint8_t> before = tr.to_bytes();
  const kse::TrackerRow p = tr.predict(d.t(29) + 0.35);
  EXPECT_EQ(tr.to_bytes(), before);
  // The next step without a fix at that time gives the same state.
  const kse::TrackerRow next = tr.step(d.t(29) + 0.35, std::nullopt, RowsX4(0, 4));
  EXPECT_TRUE(next.final);
  EXPECT_TRUE(same_bits(p.state, next.state));
  EXPECT_TRUE(same_bits(p.cov, next.cov));
}

TEST(Tracker, BadInputNamesTheArgumentAndChangesNothing) {
  kse::Tracker tr(kse::TrackConfig{});
  RowsX4 mix(1, 4);
  mix << 1.0, 1.0, 1.0, 0.0;
  (void)tr.step(0.0, Eigen::Vector2d(0.0, 0.0), mix);
  const std::vector<std::uint8_t> before = tr.to_bytes();
  const auto expect_throw = [&](const std::function<void()>& f, const std::string& name) {
    try {
      f();
      ADD_FAILURE() << "no throw for " << name;
    } catch (const kse::InvalidArgument& e) {
      EXPECT_EQ(std::string(e.what()).rfind(name + ":", 0), 0u) << e.what();
    }
    EXPECT_EQ(tr.to_bytes(), before) << name;
  };
  expect_throw([&] { (void)tr.step(0.0, std::nullopt, mix); }, "t");
  expect_throw([&] { (void)tr.step(kNaN, std::nullopt, mix); }, "t");
  expect_throw([&] { (void)tr.step(1.0, Eigen::Vector2d(kNaN, 0.0), mix); }, "fix");
  RowsX4 bad = mix;
  bad(0, 0) = 0.5;
  expect_throw([&] { (void)tr.step(1.0, Eigen::Vector2d(1.0, 0.0), bad); }, "mixture");
  RowsX4 two(2, 4);
  two << 0.5, 1.0, 1.0, 0.0, 0.5, 2.0, 2.0, 0.0;
  expect_throw([&] { (void)tr.step(1.0, Eigen::Vector2d(1.0, 0.0), two); }, "mixture");
  expect_throw([&] { (void)tr.step(1.0, Eigen::Vector2d(1.0, 0.0), mix, 1.0); }, "error_sigma");
  expect_throw(
      [&] { (void)tr.step(1.0, Eigen::Vector2d(1.0, 0.0), mix, kNaN, Eigen::Vector2d(kNaN, 0.0)); },
      "ground_truth");
  expect_throw([&] { (void)kse::Tracker::from_bytes(std::vector<std::uint8_t>(5, 0)); }, "bytes");
  std::vector<std::uint8_t> cut = before;
  cut.resize(cut.size() - 3);
  expect_throw([&] { (void)kse::Tracker::from_bytes(cut); }, "bytes");
  kse::TrackConfig c;
  c.error_share = 0.3;
  EXPECT_THROW(kse::Tracker(c, kse::TrackerOptions{true, false}), kse::InvalidArgument);
}

}  // namespace
