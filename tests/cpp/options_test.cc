// SPDX-License-Identifier: Apache-2.0
// The options' check(): a field made invalid after construction is rejected, by check() and by
// the algorithm that uses the options, with an InvalidArgument of the form
// "<field>: must ..., got <value>"; the defaults pass.
#include <gtest/gtest.h>

#include <cmath>
#include <functional>
#include <limits>
#include <string>

#include "kse/ctrv.h"
#include "kse/errors.h"
#include "kse/gsf.h"
#include "kse/sr_ukf.h"
#include "kse/track.h"

namespace {

using kse::Mat5;
using kse::Vec5;
using RowsX2 = Eigen::Matrix<double, Eigen::Dynamic, 2, Eigen::RowMajor>;
using RowsX4 = Eigen::Matrix<double, Eigen::Dynamic, 4, Eigen::RowMajor>;

// The message of the InvalidArgument that f throws ("" if it throws none).
std::string message_of(const std::function<void()>& f) {
  try {
    f();
  } catch (const kse::InvalidArgument& e) {
    return e.what();
  }
  return "";
}

void expect_rejects(const std::function<void()>& f, const std::string& field,
                    const std::string& got) {
  const std::string m = message_of(f);
  EXPECT_EQ(m.rfind(field + ": must", 0), 0u) << "message: '" << m << "', field " << field;
  EXPECT_NE(m.find("got " + got), std::string::npos) << "message: '" << m << "'";
}

constexpr double kNan = std::numeric_limits<double>::quiet_NaN();

TEST(Options, DefaultsPass) {
  EXPECT_NO_THROW(kse::CtrvNoise{}.check());
  EXPECT_NO_THROW(kse::SigmaPointParams{}.check());
  EXPECT_NO_THROW(kse::GsfOptions{}.check());
  EXPECT_NO_THROW(kse::TrackConfig{}.check());
}

TEST(Options, CtrvNoiseChecksItselfAndPredictChecksIt) {
  const Vec5 s0 = (Vec5() << 1.0, 2.0, 0.3, 5.0, 0.01).finished();
  struct Case {
    const char* field;
    double kse::CtrvNoise::*member;
    double value;
    const char* got;
  };
  const Case cases[] = {
      {"yaw_rate_tau", &kse::CtrvNoise::yaw_rate_tau, -1.0, "-1"},
      {"yaw_rate_tau", &kse::CtrvNoise::yaw_rate_tau, 0.0, "0"},
      {"yaw_rate_tau", &kse::CtrvNoise::yaw_rate_tau, kNan, "nan"},
      {"sigma_accel", &kse::CtrvNoise::sigma_accel, -1.0, "-1"},
      {"sigma_accel", &kse::CtrvNoise::sigma_accel, INFINITY, "inf"},
      {"sigma_yaw_accel", &kse::CtrvNoise::sigma_yaw_accel, -0.5, "-0.5"},
  };
  for (const Case& c : cases) {
    kse::CtrvNoise noise;
    noise.*c.member = c.value;
    const std::string field = std::string("noise.") + c.field;
    expect_rejects([&] { noise.check(); }, field, c.got);
    expect_rejects([&] { noise.check("process_noise"); }, std::string("process_noise.") + c.field,
                   c.got);
    kse::SquareRootUkf f(s0, Mat5::Identity());
    expect_rejects([&] { f.predict(0.1, noise); }, field, c.got);
    EXPECT_EQ(f.state(), s0) << "a rejected predict leaves the filter as it was";
    kse::CorrelatedSquareRootUkf f7(Eigen::Matrix<double, 7, 1>::Zero(),
                                    Eigen::Matrix<double, 7, 7>::Identity());
    expect_rejects([&] { f7.predict(0.1, noise, 0.9, kse::Mat2::Identity()); }, field, c.got);
    kse::GaussianSumFilter g(s0, Mat5::Identity());
    expect_rejects([&] { g.predict(0.1, noise); }, field, c.got);
  }
}

TEST(Options, SigmaPointParamsCheckItselfAndTheFilterChecksThem) {
  kse::SigmaPointParams p;
  p.alpha = 0.0;
  expect_rejects([&] { p.check(); }, "sigma_points.alpha", "0");
  expect_rejects([&] { kse::SquareRootUkf(Vec5::Zero(), Mat5::Identity(), p); },
                 "sigma_points.alpha", "0");
  p = {};
  p.beta = kNan;
  expect_rejects([&] { p.check(); }, "sigma_points.beta", "nan");
  p = {};
  // n + kappa > 0: kappa = -6 is valid for the 7-state filter only.
  p.kappa = -6.0;
  expect_rejects([&] { p.check(5); }, "sigma_points.kappa", "kappa = -6");
  EXPECT_NO_THROW(p.check(7));
  expect_rejects([&] { kse::SquareRootUkf(Vec5::Zero(), Mat5::Identity(), p); },
                 "sigma_points.kappa", "kappa = -6");
  EXPECT_NO_THROW(kse::CorrelatedSquareRootUkf(Eigen::Matrix<double, 7, 1>::Zero(),
                                               Eigen::Matrix<double, 7, 7>::Identity(), p));
}

TEST(Options, GsfOptionsCheckThemselvesAndTheGsfChecksThem) {
  kse::GsfOptions o;
  o.max_components = 0;
  expect_rejects([&] { o.check(); }, "gsf.max_components", "0");
  expect_rejects([&] { kse::GaussianSumFilter(Vec5::Zero(), Mat5::Identity(), {}, o); },
                 "gsf.max_components", "0");
  o = {};
  o.prune_weight = 1.0;
  expect_rejects([&] { o.check(); }, "gsf.prune_weight", "1");
  expect_rejects(
      [&] {
        kse::CorrelatedGaussianSumFilter(Eigen::Matrix<double, 7, 1>::Zero(),
                                         Eigen::Matrix<double, 7, 7>::Identity(), {}, o);
      },
      "gsf.prune_weight", "1");
  o = {};
  o.merge = static_cast<kse::MergeCriterion>(7);
  expect_rejects([&] { o.check(); }, "gsf.merge", "7");
}

// A short valid input for run_track: a straight drive with one-component mixtures.
struct Input {
  Eigen::VectorXd t;
  RowsX2 fixes;
  RowsX4 mix;
};

Input short_drive() {
  Input in;
  const int n = 20;
  in.t.resize(n);
  in.fixes.resize(n, 2);
  in.mix.resize(n, 4);
  for (int i = 0; i < n; ++i) {
    in.t(i) = 0.1 * i;
    in.fixes.row(i) << 1.0 * i, 0.1 * (i % 3);
    in.mix.row(i) << 1.0, 1.0, 1.0, 0.0;
  }
  return in;
}

TEST(Options, TrackConfigChecksItselfAndRunTrackChecksIt) {
  const Input in = short_drive();
  struct Case {
    std::function<void(kse::TrackConfig&)> set;
    const char* field;
    const char* got;
  };
  const Case cases[] = {
      {[](kse::TrackConfig& c) { c.reject_level = 1.0; }, "reject_level", "1"},
      {[](kse::TrackConfig& c) { c.process_noise.yaw_rate_tau = -1.0; },
       "process_noise.yaw_rate_tau", "-1"},
      {[](kse::TrackConfig& c) { c.process_noise.sigma_accel = -1.0; }, "process_noise.sigma_accel",
       "-1"},
      {[](kse::TrackConfig& c) { c.sigma_points.alpha = -1.0; }, "sigma_points.alpha", "-1"},
      {[](kse::TrackConfig& c) { c.gsf.max_components = 0; }, "gsf.max_components", "0"},
      {[](kse::TrackConfig& c) { c.gsf.prune_weight = -0.1; }, "gsf.prune_weight", "-0.1"},
      {[](kse::TrackConfig& c) { c.init_sigma_speed = 0.0; }, "init_sigma_speed", "0"},
      {[](kse::TrackConfig& c) { c.init_baseline = kNan; }, "init_baseline", "nan"},
      {[](kse::TrackConfig& c) { c.init_window = 0.0; }, "init_window", "0"},
      {[](kse::TrackConfig& c) { c.max_predict_dt = -1.0; }, "max_predict_dt", "-1"},
      {[](kse::TrackConfig& c) { c.reinit_gap = 0.0; }, "reinit_gap", "0"},
      {[](kse::TrackConfig& c) { c.error_share = 1.0; }, "error_share", "1"},
      {[](kse::TrackConfig& c) { c.error_tau = 0.0; }, "error_tau", "0"},
      {[](kse::TrackConfig& c) { c.error_max_sigma = 0.0; }, "error_max_sigma", "0"},
      {[](kse::TrackConfig& c) { c.lost_rejections = -1; }, "lost_rejections", "-1"},
      {[](kse::TrackConfig& c) { c.max_speed = 0.0; }, "max_speed", "0"},
  };
  for (const Case& k : cases) {
    kse::TrackConfig c;
    k.set(c);
    expect_rejects([&] { c.check(); }, k.field, k.got);
    expect_rejects([&] { (void)kse::run_track(in.t, in.fixes, in.mix, c); }, k.field, k.got);
  }
  // kappa = -6 is valid with the fix-error state (n = 7), not without (n = 5).
  kse::TrackConfig c;
  c.sigma_points.kappa = -6.0;
  expect_rejects([&] { c.check(); }, "sigma_points.kappa", "kappa = -6");
  c.error_share = 0.5;
  EXPECT_NO_THROW(c.check());
}

TEST(Options, MixtureRowsShareOneWeightTolerance) {
  // kWeightSumTol = 1e-6 for the mixture rows of run_track and of Gmm2::from_params alike.
  Input in = short_drive();
  const kse::TrackConfig c;
  in.mix(3, 0) = 1.0 + 0.5e-6;
  EXPECT_NO_THROW((void)kse::run_track(in.t, in.fixes, in.mix, c));
  Eigen::MatrixXd p(1, 4);
  p << 1.0 + 0.5e-6, 1.0, 1.0, 0.0;
  EXPECT_NO_THROW((void)kse::Gmm2::from_params(p));
  in.mix(3, 0) = 1.0 + 2e-6;
  const std::string m = message_of([&] { (void)kse::run_track(in.t, in.fixes, in.mix, c); });
  EXPECT_EQ(m.rfind("mixtures[3]: weights must sum to 1", 0), 0u) << m;
  p(0, 0) = 1.0 + 2e-6;
  const std::string m2 = message_of([&] { (void)kse::Gmm2::from_params(p); });
  EXPECT_EQ(m2.rfind("params: weights must sum to 1", 0), 0u) << m2;
}

}  // namespace
