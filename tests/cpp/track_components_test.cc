// SPDX-License-Identifier: Apache-2.0
// The Tracker's components (kse/track_components.h): the built-ins given as objects give the
// default Tracker's rows and checkpoint bytes bit for bit; a chi2 gate written against the
// public GateInput gives the rows of gating = chi2; a gate that rejects everything and a policy
// that never restarts leave the filter predicting after its start; an initiator's start is the
// first initialised row; a bad start or a custom component's checkpoint throws naming it.
#include "kse/track_components.h"

#include <gtest/gtest.h>

#include <cmath>
#include <cstring>
#include <limits>
#include <memory>
#include <optional>
#include <random>
#include <string>
#include <vector>

#include "curve_drive.h"
#include "kse/errors.h"
#include "kse/tracker.h"

namespace {

using RowsX2 = Eigen::Matrix<double, Eigen::Dynamic, 2, Eigen::RowMajor>;
using RowsX4 = Eigen::Matrix<double, Eigen::Dynamic, 4, Eigen::RowMajor>;
constexpr double kNaN = std::numeric_limits<double>::quiet_NaN();

// 10 m/s on a slow curve at 10 Hz, K = 2, a lost track, a wild fix and a 9 s gap: tracker_test's
// drive (curve_drive.h).
using kse_test::curve_drive;
using kse_test::Drive;

std::vector<kse::TrackerRow> run(kse::Tracker& tr, const Drive& d) {
  std::vector<kse::TrackerRow> rows;
  for (Eigen::Index i = 0; i < d.t.size(); ++i) {
    std::optional<Eigen::Vector2d> fix;
    if (!std::isnan(d.fixes(i, 0))) fix = d.fixes.row(i).transpose();
    tr.step(d.t(i), fix, d.mix.middleRows(2 * i, 2));
  }
  tr.finish();
  kse::TrackerRow row;
  while (tr.pop_final(row)) rows.push_back(row);
  return rows;
}

template <class M>
bool same_bits(const M& a, const M& b) {
  return std::memcmp(a.data(), b.data(), sizeof(double) * a.size()) == 0;
}
bool same_bits(double a, double b) { return std::memcmp(&a, &b, sizeof a) == 0; }

void expect_same_rows(const std::vector<kse::TrackerRow>& a, const std::vector<kse::TrackerRow>& b,
                      const std::string& what) {
  ASSERT_EQ(a.size(), b.size()) << what;
  for (std::size_t i = 0; i < a.size(); ++i) {
    ASSERT_TRUE(same_bits(a[i].state, b[i].state)) << what << " step " << i;
    ASSERT_TRUE(same_bits(a[i].cov, b[i].cov)) << what << " step " << i;
    ASSERT_TRUE(same_bits(a[i].gate_statistic, b[i].gate_statistic)) << what << " step " << i;
    ASSERT_TRUE(same_bits(a[i].gate_threshold, b[i].gate_threshold)) << what << " step " << i;
    ASSERT_EQ(a[i].rejected, b[i].rejected) << what << " step " << i;
    ASSERT_EQ(a[i].restarted, b[i].restarted) << what << " step " << i;
    ASSERT_EQ(a[i].reinit, b[i].reinit) << what << " step " << i;
  }
}

kse::TrackConfig config(kse::FilterKind f, kse::GatingMode g) {
  kse::TrackConfig c;
  c.filter = f;
  c.gating = g;
  c.reject_level = g == kse::GatingMode::kNone ? 0.0 : 0.01;
  c.lost_rejections = 4;
  return c;
}

kse::TrackerOptions builtins() {
  kse::TrackerOptions o;
  o.gate = std::make_shared<kse::BuiltinGate>();
  o.initiator = std::make_shared<kse::BuiltinInitiator>();
  o.restart = std::make_shared<kse::BuiltinRestartPolicy>();
  return o;
}

TEST(TrackComponents, BuiltinObjectsGiveTheDefaultRowsAndCheckpoint) {
  const Drive d = curve_drive(260, 11);
  for (auto f : {kse::FilterKind::kSpf, kse::FilterKind::kGsf}) {
    for (auto g : {kse::GatingMode::kNone, kse::GatingMode::kChi2, kse::GatingMode::kGm,
                   kse::GatingMode::kMixtureChi2}) {
      kse::Tracker plain(config(f, g)), given(config(f, g), builtins());
      const std::vector<kse::TrackerRow> a = run(plain, d), b = run(given, d);
      expect_same_rows(a, b, std::to_string(static_cast<int>(g)));
      EXPECT_GT(plain.counters().n_restarts + plain.counters().n_reinit, 0);
      EXPECT_EQ(plain.to_bytes(), given.to_bytes());
    }
  }
}

// chi2 gating written against the public input: the NIS against the chi2_2 quantile.
class Chi2Gate : public kse::Gate {
 public:
  explicit Chi2Gate(double level) : threshold_(kse::chi2_quantile(1.0 - level, 2)) {}
  kse::GateDecision check(const kse::GateInput& in) override {
    return {!(in.nis <= threshold_), in.nis, threshold_};
  }

 private:
  double threshold_;
};

TEST(TrackComponents, AChi2GateOfTheUserIsGatingChi2) {
  const Drive d = curve_drive(260, 12);
  for (auto f : {kse::FilterKind::kSpf, kse::FilterKind::kGsf}) {
    kse::Tracker plain(config(f, kse::GatingMode::kChi2));
    kse::TrackerOptions o;
    o.gate = std::make_shared<Chi2Gate>(0.01);
    kse::Tracker user(config(f, kse::GatingMode::kNone), o);
    const std::vector<kse::TrackerRow> a = run(plain, d);
    expect_same_rows(a, run(user, d), "chi2");
    EXPECT_GT(plain.counters().n_rejected, 0);
  }
}

class RejectAll : public kse::Gate {
 public:
  kse::GateDecision check(const kse::GateInput&) override { return {true, 1.0, 0.0}; }
};

class NeverRestart : public kse::RestartPolicy {
 public:
  bool after_gap(const kse::GapInput&) override { return false; }
  kse::RestartDecision after_fix(const kse::RestartInput&) override { return {}; }
};

TEST(TrackComponents, RejectingEverythingLeavesThePrediction) {
  const Drive d = curve_drive(260, 13);
  kse::TrackerOptions o;
  o.gate = std::make_shared<RejectAll>();
  o.restart = std::make_shared<NeverRestart>();
  kse::Tracker tr(config(kse::FilterKind::kSpf, kse::GatingMode::kNone), o);
  const std::vector<kse::TrackerRow> rows = run(tr, d);
  const kse::TrackerCounters n = tr.counters();
  EXPECT_GT(n.n_fixes, 100);
  EXPECT_EQ(n.n_rejected, n.n_fixes);
  EXPECT_EQ(n.n_restarts + n.n_reinit, 0);
  for (std::size_t i = static_cast<std::size_t>(tr.start_index()) + 1; i < rows.size(); ++i)
    EXPECT_EQ(rows[i].rejected, rows[i].has_fix) << i;
  EXPECT_THROW(
      {
        try {
          (void)tr.to_bytes();
        } catch (const kse::InvalidArgument& e) {
          EXPECT_STREQ(e.what(), "to_bytes: a Tracker with a custom gate cannot be checkpointed");
          throw;
        }
      },
      kse::InvalidArgument);
}

// Starts at the first fix from a fixed state (or a bad one).
class FixedStart : public kse::Initiator {
 public:
  explicit FixedStart(kse::Vec5 s) : s_(std::move(s)) {}
  std::optional<kse::InitiatorStart> start(const kse::InitiatorInput& in) override {
    for (std::size_t i = 0; i < in.has_fix.size(); ++i) {
      if (in.has_fix[i])
        return kse::InitiatorStart{in.first_index + static_cast<std::int64_t>(i), s_,
                                   kse::Mat5::Identity()};
    }
    return std::nullopt;
  }

 private:
  kse::Vec5 s_;
};

TEST(TrackComponents, TheInitiatorsStartIsTheFirstRow) {
  const Drive d = curve_drive(60, 14);
  kse::Vec5 s0;
  s0 << 1.0, 2.0, 0.3, 9.0, 0.01;
  kse::TrackerOptions o;
  o.initiator = std::make_shared<FixedStart>(s0);
  kse::Tracker tr(config(kse::FilterKind::kSpf, kse::GatingMode::kNone), o);
  const std::vector<kse::TrackerRow> rows = run(tr, d);
  ASSERT_EQ(tr.start_index(), 0);
  EXPECT_TRUE(same_bits(rows[0].state, s0));
  o.initiator = std::make_shared<FixedStart>(kse::Vec5::Constant(kNaN));
  kse::Tracker bad(config(kse::FilterKind::kSpf, kse::GatingMode::kNone), o);
  try {
    (void)run(bad, d);
    FAIL() << "no throw";
  } catch (const kse::InvalidArgument& e) {
    EXPECT_NE(std::string(e.what()).find("initiator: the start's state must be finite"),
              std::string::npos)
        << e.what();
  }
}

}  // namespace
