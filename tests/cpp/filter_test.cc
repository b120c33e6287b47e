// SPDX-License-Identifier: Apache-2.0
#include <gtest/gtest.h>

#include <Eigen/Cholesky>
#include <Eigen/LU>
#include <algorithm>
#include <cmath>
#include <limits>
#include <random>

#include "detail/filter_internal.h"
#include "kse/errors.h"
#include "kse/gsf.h"
#include "kse/sr_ukf.h"
#include "kse/track.h"

namespace {

using kse::Mat5;
using kse::Vec5;

Mat5 random_spd(std::mt19937& gen, double scale = 1.0) {
  std::normal_distribution<double> nd;
  Mat5 a;
  for (int i = 0; i < 5; ++i)
    for (int j = 0; j < 5; ++j) a(i, j) = nd(gen);
  return scale * (a * a.transpose() + 0.5 * Mat5::Identity());
}

TEST(FilterSqrt, RankOneUpdateAndDowndateMatchCholesky) {
  std::mt19937 gen(7);
  std::normal_distribution<double> nd;
  for (int trial = 0; trial < 50; ++trial) {
    const Mat5 p = random_spd(gen);
    Vec5 v;
    for (int i = 0; i < 5; ++i) v(i) = 0.3 * nd(gen);
    Mat5 l = p.llt().matrixL();
    ASSERT_TRUE(kse::detail::chol_rank1(l, v, 1.0));
    Mat5 ref = Eigen::LLT<Mat5>(p + v * v.transpose()).matrixL();
    EXPECT_LT((l - ref).cwiseAbs().maxCoeff(), 1e-10);
    ASSERT_TRUE(kse::detail::chol_rank1(l, v, -1.0));
    ref = p.llt().matrixL();
    EXPECT_LT((l - ref).cwiseAbs().maxCoeff(), 1e-10);
  }
  // A downdate that makes the matrix indefinite fails and leaves L untouched.
  Mat5 l = Mat5::Identity();
  Vec5 v = Vec5::Zero();
  v(2) = 1.5;
  EXPECT_FALSE(kse::detail::chol_rank1(l, v, -1.0));
  EXPECT_EQ(l, Mat5::Identity());
}

// Textbook UKF predict (all weights, direct sums) as an independent oracle.
void reference_predict(Vec5& x, Mat5& p, double dt, const kse::CtrvNoise& n,
                       const kse::SigmaPointParams& sp) {
  const int k = 5;
  const double lambda = sp.alpha * sp.alpha * (k + sp.kappa) - k;
  const Mat5 l = ((k + lambda) * p).llt().matrixL();
  Eigen::Matrix<double, 5, 11> y;
  y.col(0) = kse::ctrv_transition(x, dt);
  for (int i = 0; i < k; ++i) {
    y.col(1 + i) = kse::ctrv_transition(x + l.col(i), dt);
    y.col(1 + k + i) = kse::ctrv_transition(x - l.col(i), dt);
  }
  double wm[11], wc[11];
  wm[0] = lambda / (k + lambda);
  wc[0] = wm[0] + 1 - sp.alpha * sp.alpha + sp.beta;
  for (int i = 1; i < 11; ++i) wm[i] = wc[i] = 1.0 / (2 * (k + lambda));
  Vec5 m = Vec5::Zero();
  for (int i = 0; i < 11; ++i) {
    Vec5 d = y.col(i) - y.col(0);
    d(2) = kse::wrap_angle(d(2));
    m += wm[i] * d;
  }
  m += y.col(0);
  Mat5 pn = kse::ctrv_process_noise(x(2), dt, n);
  for (int i = 0; i < 11; ++i) {
    Vec5 d = y.col(i) - m;
    d(2) = kse::wrap_angle(d(2));
    pn += wc[i] * d * d.transpose();
  }
  m(2) = kse::wrap_angle(m(2));
  x = m;
  p = pn;
}

TEST(FilterSpf, PredictMatchesTextbookUkfForAnyBeta) {
  // beta >= alpha^2 uses a rank-one update, beta < alpha^2 a downdate (negative weight).
  for (const auto sp : {kse::SigmaPointParams{0.5, 2.0, 0.0}, kse::SigmaPointParams{1.0, 0.0, 0.0},
                        kse::SigmaPointParams{0.9, 0.2, 1.0}, kse::SigmaPointParams{1e-3, 2, 0}}) {
    Vec5 x;
    x << 1.0, 2.0, 3.0, 8.0, 0.4;
    Mat5 p = Mat5::Identity() * 0.1;
    p(0, 1) = p(1, 0) = 0.03;
    kse::SquareRootUkf f(x, p, sp);
    const kse::CtrvNoise n{0.7, 0.2};
    for (int step = 0; step < 20; ++step) {
      f.predict(0.1, n);
      reference_predict(x, p, 0.1, n, sp);
      // alpha = 1e-3: both forms lose ~ulp(|x|) / alpha^2 in the mean (points 2e-3 sigma apart).
      const double tol = sp.alpha < 0.01 ? 1e-7 : 1e-9;
      EXPECT_LT((f.state() - x).cwiseAbs().maxCoeff(), tol) << "alpha " << sp.alpha;
      EXPECT_LT((f.cov() - p).cwiseAbs().maxCoeff(), tol * (1 + p.cwiseAbs().maxCoeff()))
          << "alpha " << sp.alpha << " beta " << sp.beta;
      EXPECT_TRUE(
          (f.factor().triangularView<Eigen::StrictlyUpper>().toDenseMatrix().array() == 0).all());
    }
  }
}

TEST(FilterSpf, ArrayFormUpdateHandlesRMuchSmallerThanP) {
  // R << P: two rank-one downdates would lose positivity in floating point; the array form gives
  // the Kalman posterior without any repair.
  Mat5 p = Mat5::Identity() * 1e12;
  p(2, 2) = 1.0;
  kse::SquareRootUkf f(Vec5::Zero(), p);
  const kse::Mat2 r = kse::Mat2::Identity() * 1e-12;
  f.update(kse::Vec2(1.0, 2.0), r);
  const Mat5 post = f.cov();
  // Exact in information form (diagonal P): 1 / (1/p + 1/r); the covariance form
  // P - P H^T (H P H^T + R)^-1 H P is useless here (it even turns negative in double).
  EXPECT_NEAR(post(0, 0), 1.0 / (1e-12 + 1e12), 1e-4 * 1e-12);
  EXPECT_NEAR(post(1, 1), 1.0 / (1e-12 + 1e12), 1e-4 * 1e-12);
  EXPECT_DOUBLE_EQ(post(3, 3), 1e12);  // unobserved: untouched
  EXPECT_DOUBLE_EQ(post(2, 2), 1.0);
  EXPECT_NEAR(f.state()(0), 1.0, 1e-9);
  EXPECT_TRUE(f.factor().allFinite());
  EXPECT_GT(f.factor().diagonal().minCoeff(), 0.0);
  EXPECT_EQ(f.counters().posterior_repairs, 0);
  EXPECT_EQ(f.counters().numerical_resets, 0);
}

TEST(FilterSpf, SingularPosteriorPivotIsLiftedAndCounted) {
  // A prior factor with no spread in x (S00 = 0): the posterior variance of x is exactly 0, the
  // zero pivot is lifted to keep the factor SPD, and the repair is counted.
  Mat5 s = Mat5::Identity();
  s(0, 0) = 0.0;
  auto f = kse::SquareRootUkf::from_factor(Vec5::Zero(), s, {});
  f.update(kse::Vec2(0.5, 2.0), kse::Mat2::Identity());
  EXPECT_EQ(f.counters().posterior_repairs, 1);
  EXPECT_EQ(f.counters().numerical_resets, 0);
  EXPECT_GT(f.factor().diagonal().minCoeff(), 0.0);
  EXPECT_TRUE(f.factor().allFinite());
  EXPECT_DOUBLE_EQ(f.state()(0), 0.0);    // x is known exactly: the fix does not move it
  EXPECT_NEAR(f.state()(1), 1.0, 1e-15);  // y: prior var 1, R 1 -> halfway
  EXPECT_NEAR(f.cov()(1, 1), 0.5, 1e-15);
}

TEST(FilterSpf, UnobservedYawRateKeepsLowerTriangularSpdFactor) {
  Mat5 p = Mat5::Identity();
  p(0, 0) = p(1, 1) = 1e4;
  Vec5 x;
  x << 0, 0, 0, 10, 0;
  kse::SquareRootUkf f(x, p);
  for (int i = 1; i <= 3000; ++i) {
    f.predict(0.1, kse::CtrvNoise{0.01, 1e-5});
    f.update(kse::Vec2(i * 1.0, 0.0), kse::Mat2::Identity() * 1e-6);
    const Mat5 s = f.factor();
    ASSERT_TRUE((s.triangularView<Eigen::StrictlyUpper>().toDenseMatrix().array() == 0).all());
    ASSERT_GT(s.diagonal().minCoeff(), 0.0);
  }
  Eigen::LLT<Mat5> llt(f.cov());
  EXPECT_EQ(llt.info(), Eigen::Success);
  EXPECT_NEAR(f.state()(4), 0.0, 1e-3);
}

TEST(FilterSpf, InvalidInputThrowsNamingTheArgument) {
  EXPECT_THROW(kse::SquareRootUkf(Vec5::Zero(), -Mat5::Identity()), kse::InvalidArgument);
  kse::SquareRootUkf f(Vec5::Zero(), Mat5::Identity());
  EXPECT_THROW(f.predict(0.0, kse::CtrvNoise{}), kse::InvalidArgument);
  try {
    f.update(kse::Vec2(0, 0), -kse::Mat2::Identity());
    FAIL();
  } catch (const kse::InvalidArgument& e) {
    EXPECT_NE(std::string(e.what()).find("R:"), std::string::npos);
  }
}

TEST(FilterSpf, CanonicalSpeedFlipIsTheLinearMapJ) {
  std::mt19937 gen(3);
  const Mat5 p = random_spd(gen);
  Vec5 x;
  x << 1.0, 2.0, 0.5, -4.0, 0.1;
  kse::SquareRootUkf f(x, p);
  ASSERT_TRUE(f.canonicalize_speed());
  Mat5 j = Mat5::Identity();
  j(3, 3) = -1.0;
  EXPECT_NEAR(f.state()(3), 4.0, 1e-15);
  EXPECT_NEAR(f.state()(2), 0.5 + 3.14159265358979323846 - 2.0 * 3.14159265358979323846, 1e-15);
  EXPECT_LT((f.cov() - j * p * j).cwiseAbs().maxCoeff(), 1e-12);
  const Mat5 s = f.factor();
  EXPECT_EQ(s.triangularView<Eigen::StrictlyUpper>().toDenseMatrix().cwiseAbs().maxCoeff(), 0.0);
  EXPECT_GT(s.diagonal().minCoeff(), 0.0);
  EXPECT_FALSE(f.canonicalize_speed());  // v > 0 now: nothing to do
}

TEST(FilterGsf, ReductionHonoursTheCapAndPreservesTheMean) {
  Vec5 x;
  x << 0, 0, 0.3, 5, 0.1;
  kse::GaussianSumFilter g(x, Mat5::Identity(), {}, kse::GsfOptions{2, 0.0});
  std::vector<double> w{0.5, 0.3, 0.2};
  std::vector<kse::Mat2> covs{kse::Mat2::Identity() * 0.5, kse::Mat2::Identity() * 4.0,
                              kse::Mat2::Identity() * 25.0};
  const kse::Gmm2 noise(w, covs);
  g.predict(0.1, kse::CtrvNoise{});
  g.update(kse::Vec2(1.0, 0.5), noise);
  EXPECT_EQ(g.size(), 2);
  EXPECT_EQ(g.merges(), 1);
  double total = 0;
  for (const auto& c : g.components()) total += c.weight;
  EXPECT_NEAR(total, 1.0, 1e-12);
  // Merging preserves the first two moments: compare with no reduction.
  kse::GaussianSumFilter full(x, Mat5::Identity(), {}, kse::GsfOptions{10, 0.0});
  full.predict(0.1, kse::CtrvNoise{});
  full.update(kse::Vec2(1.0, 0.5), noise);
  EXPECT_LT((g.mean() - full.mean()).cwiseAbs().maxCoeff(), 1e-12);
  EXPECT_LT((g.cov() - full.cov()).cwiseAbs().maxCoeff(), 1e-12);
}

// ---- reduction against a brute-force greedy merge ----------------------------------------------

struct PlainComponent {
  double w;
  Vec5 x;
  Mat5 p;
};

Vec5 wrapped_diff(const Vec5& a, const Vec5& b) {
  Vec5 d = a - b;
  d(2) = kse::wrap_angle(d(2));
  return d;
}

// Oracle: every pair cost from scratch with Eigen's determinant, the cheapest pair (first in
// (i, j) order on ties) merged by moment matching into the lower slot, until the cap holds.
std::vector<PlainComponent> brute_force_reduce(std::vector<PlainComponent> c, int cap,
                                               bool salmond) {
  Mat5 bank_cov = Mat5::Zero();
  if (salmond) {
    const Vec5 ref = std::max_element(c.begin(), c.end(), [](const auto& a, const auto& b) {
                       return a.w < b.w;
                     })->x;
    Vec5 m = Vec5::Zero();
    for (const auto& k : c) m += k.w * wrapped_diff(k.x, ref);
    m += ref;
    for (const auto& k : c) {
      const Vec5 d = wrapped_diff(k.x, m);
      bank_cov += k.w * (k.p + d * d.transpose());
    }
  }
  while (static_cast<int>(c.size()) > cap) {
    size_t bi = 0, bj = 1;
    double best = std::numeric_limits<double>::infinity();
    for (size_t i = 0; i < c.size(); ++i) {
      for (size_t j = i + 1; j < c.size(); ++j) {
        const double w = c[i].w + c[j].w;
        const Vec5 d = wrapped_diff(c[i].x, c[j].x);
        double cost;
        if (salmond) {
          cost = c[i].w * c[j].w / w * d.dot(bank_cov.inverse() * d);
        } else {
          const Mat5 pij = (c[i].w * c[i].p + c[j].w * c[j].p) / w +
                           c[i].w * c[j].w / (w * w) * d * d.transpose();
          cost = 0.5 * (w * std::log(pij.determinant()) - c[i].w * std::log(c[i].p.determinant()) -
                        c[j].w * std::log(c[j].p.determinant()));
        }
        if (cost < best) {
          best = cost;
          bi = i;
          bj = j;
        }
      }
    }
    const double wi = c[bi].w, wj = c[bj].w, w = wi + wj;
    const Vec5 d = wrapped_diff(c[bi].x, c[bj].x);
    PlainComponent m{w, c[bi].x - wj / w * d,
                     (wi * c[bi].p + wj * c[bj].p) / w + wi * wj / (w * w) * d * d.transpose()};
    m.x(2) = kse::wrap_angle(m.x(2));
    c[bi] = m;
    c.erase(c.begin() + static_cast<std::ptrdiff_t>(bj));
  }
  return c;
}

std::vector<PlainComponent> plain(const kse::GaussianSumFilter& g) {
  std::vector<PlainComponent> out;
  for (const auto& c : g.components()) out.push_back({c.weight, c.filter.state(), c.filter.cov()});
  return out;
}

TEST(FilterGsf, ReductionEqualsBruteForceGreedyMerging) {
  // cap prior components x three noise components, reduced to cap (2..4);
  // the filter (lazy lower bounds, sibling shortcut) must pick the same pairs as evaluating every
  // cost from scratch, for both criteria, over random problems.
  std::mt19937 gen(7);
  std::normal_distribution<double> nd;
  std::uniform_real_distribution<double> ud(0.3, 6.0);
  for (int trial = 0; trial < 60; ++trial) {
    const bool salmond = trial % 3 == 2;
    const int cap = 2 + trial % 3;
    Vec5 x;
    x << nd(gen), nd(gen), nd(gen), 5.0 + nd(gen), 0.2 * nd(gen);
    const Mat5 p0 = random_spd(gen, 0.5);
    // First update: cap noise components (a bank of cap, nothing merged); second: three, so
    // 3 cap candidates are reduced back to cap.
    const std::vector<double> w1 = cap == 2   ? std::vector<double>{0.6, 0.4}
                                   : cap == 3 ? std::vector<double>{0.5, 0.3, 0.2}
                                              : std::vector<double>{0.4, 0.3, 0.2, 0.1};
    const std::vector<double> w2{0.5, 0.3, 0.2};
    auto noise = [&](int kn) {
      std::vector<kse::Mat2> covs;
      for (int k = 0; k < kn; ++k) {
        const double sx = ud(gen), sy = ud(gen), rho = 0.8 * (2 * ud(gen) / 6.0 - 1.0);
        kse::Mat2 r;
        r << sx * sx, rho * sx * sy, rho * sx * sy, sy * sy;
        covs.push_back(r);
      }
      return covs;
    };
    const auto r1 = noise(cap), r2 = noise(3);
    const kse::Vec2 z1(x(0) + 2 * nd(gen), x(1) + 2 * nd(gen));
    const kse::Vec2 z2(x(0) + 2 * nd(gen), x(1) + 2 * nd(gen));
    const kse::MergeCriterion crit =
        salmond ? kse::MergeCriterion::kSalmond : kse::MergeCriterion::kRunnalls;
    kse::GaussianSumFilter full(x, p0, {}, kse::GsfOptions{100, 0.0, crit});
    kse::GaussianSumFilter red(x, p0, {}, kse::GsfOptions{cap, 0.0, crit});
    for (auto* g : {&full, &red}) {
      g->predict(0.1, kse::CtrvNoise{});
      g->update(z1, w1, r1);
    }
    ASSERT_EQ(red.size(), cap);
    for (auto* g : {&full, &red}) {
      g->predict(0.1, kse::CtrvNoise{});
      g->update(z2, w2, r2);
    }
    ASSERT_EQ(full.size(), 3 * cap);
    const auto want = brute_force_reduce(plain(full), cap, salmond);
    const auto got = plain(red);
    ASSERT_EQ(got.size(), want.size());
    for (size_t i = 0; i < got.size(); ++i) {
      EXPECT_NEAR(got[i].w, want[i].w, 1e-12) << "trial " << trial << " component " << i;
      EXPECT_LT(wrapped_diff(got[i].x, want[i].x).cwiseAbs().maxCoeff(), 1e-9) << "trial " << trial;
      EXPECT_LT((got[i].p - want[i].p).cwiseAbs().maxCoeff(), 1e-9 * (1 + want[i].p.norm()))
          << "trial " << trial;
    }
  }
}

TEST(FilterGsf, PositionRunnallsCostIsALowerBoundOfTheFullCost) {
  // The reduction evaluates 5-D costs lazily behind the (x, y)-block cost; that is only exact if
  // the block cost never exceeds the full one (Schur-complement concavity). Check on random pairs
  // with Eigen's determinant.
  std::mt19937 gen(11);
  std::normal_distribution<double> nd;
  std::uniform_real_distribution<double> uw(0.01, 1.0);
  auto runnalls = [](double wi, double wj, const Eigen::MatrixXd& pi, const Eigen::MatrixXd& pj,
                     const Eigen::VectorXd& d) {
    const double w = wi + wj;
    const Eigen::MatrixXd pij = (wi * pi + wj * pj) / w + wi * wj / (w * w) * d * d.transpose();
    return 0.5 * (w * std::log(pij.determinant()) - wi * std::log(pi.determinant()) -
                  wj * std::log(pj.determinant()));
  };
  for (int trial = 0; trial < 5000; ++trial) {
    const Mat5 pi = random_spd(gen, std::exp(nd(gen))), pj = random_spd(gen, std::exp(nd(gen)));
    Vec5 d;
    for (int k = 0; k < 5; ++k) d(k) = 2.0 * nd(gen);
    const double wi = uw(gen), wj = uw(gen);
    const double full = runnalls(wi, wj, pi, pj, d);
    const double pos =
        runnalls(wi, wj, pi.topLeftCorner<2, 2>(), pj.topLeftCorner<2, 2>(), d.head<2>());
    ASSERT_LE(pos, full + 1e-9 * (1 + std::abs(full))) << "trial " << trial;
  }
}

}  // namespace
