// SPDX-License-Identifier: Apache-2.0
// Closed forms and reference values for kse/gmm.h (the scipy oracles live in test_gmm.py).
#include "kse/gmm.h"

#include <gtest/gtest.h>

#include <Eigen/LU>
#include <cmath>
#include <limits>
#include <random>

#include "kse/errors.h"

namespace {

constexpr double kPi = 3.14159265358979323846;

using kse::Gaussian2;
using kse::Gmm1;
using kse::Gmm2;
using kse::Mat2;
using kse::Vec2;

Mat2 cov(double a, double b, double c) {
  Mat2 m;
  m << a, b, b, c;
  return m;
}

TEST(Gmm, TailThresholdReference) {
  // docs/design.md reference: w = (0.6, 0.3, 0.1), sigma = (0.2, 0.5, 1.5), tail (1 - 0.99) / 2.
  const Gmm1 g({0.6, 0.3, 0.1}, {0.0, 0.0, 0.0}, {0.2, 0.5, 1.5});
  const double beta = kse::tail_threshold(g, 0.005);
  EXPECT_NEAR(beta, 2.4672979624672196, 1e-12 * 2.4672979624672196);
  EXPECT_NEAR(g.sf(beta), 0.005, 1e-15);
}

TEST(Gmm, TailThresholdSingleGaussianIsQuantile) {
  // One component: beta = mu + sigma z with Phi(z) = 1 - tail; Phi(2.3263478740408408) = 0.99.
  const Gmm1 g({1.0}, {0.5}, {2.0});
  EXPECT_NEAR(kse::tail_threshold(g, 0.01), 0.5 + 2.0 * 2.3263478740408408, 1e-13);
}

TEST(Gmm, TailThresholdFarTail) {
  const Gmm1 g({0.5, 0.5}, {0.0, 0.0}, {1.0, 3.0});
  for (double tail : {1e-3, 1e-8, 1e-30, 1e-200}) {
    const double beta = kse::tail_threshold(g, tail);
    // ln sf has slope ~ beta / sigma^2 at beta: allow a few ulps of beta in the residual.
    EXPECT_NEAR(std::log(g.sf(beta) / tail), 0.0, 1e-15 * beta * beta + 1e-14) << "tail " << tail;
  }
}

TEST(Gmm, TailThresholdPlateauBetweenNarrowComponents) {
  // sf is flat between narrow, separated components; the answer lies inside the middle one:
  // sf(beta) = w2 + w3 sf_3 -> beta = m3 + s3 Phi^-1(1 - (tail - w2) / w3) with w2's mass all
  // to the right and w1's all to the left (their overlap with m3 is below 1e-300).
  const Gmm1 g({0.7, 0.1, 0.2}, {-1.0, 1.75, 0.2}, {0.01, 0.008, 0.004});
  const double tail = 0.25;
  const double expected = 0.2 - 0.004 * kse::normal_quantile((tail - 0.1) / 0.2);
  EXPECT_NEAR(kse::tail_threshold(g, tail), expected, 1e-14);
}

TEST(Gmm, NormalQuantileClosedForms) {
  EXPECT_EQ(kse::normal_quantile(0.5), 0.0);
  // Phi(-x) = erfc(x / sqrt 2) / 2 inverted at known points.
  for (double x : {0.1, 1.0, 2.5, 5.0, 10.0, 30.0}) {
    const double p = 0.5 * std::erfc(x / std::sqrt(2.0));
    EXPECT_NEAR(kse::normal_quantile(p), -x, 1e-14 * x) << "x " << x;
    if (x <= 5.0) {
      EXPECT_NEAR(kse::normal_quantile(1.0 - p), x, 1e-9 * x) << "x " << x;
    }
  }
  EXPECT_THROW((void)kse::normal_quantile(0.0), kse::InvalidArgument);
  EXPECT_THROW((void)kse::normal_quantile(1.0), kse::InvalidArgument);
}

TEST(Gmm, Chi2ClosedForms) {
  EXPECT_DOUBLE_EQ(kse::chi2_quantile(0.99, 2), -2.0 * std::log(0.01));
  EXPECT_DOUBLE_EQ(kse::chi2_cdf(3.0, 2), 1.0 - std::exp(-1.5));
  // nu = 1: P(X <= x) = erf(sqrt(x / 2)); nu = 4: 1 - e^{-x/2} (1 + x/2).
  EXPECT_NEAR(kse::chi2_cdf(2.0, 1), std::erf(1.0), 1e-15);
  EXPECT_NEAR(kse::chi2_cdf(5.0, 4), 1.0 - std::exp(-2.5) * 3.5, 1e-15);
  EXPECT_NEAR(kse::chi2_quantile(std::erf(1.0), 1), 2.0, 1e-13);
  EXPECT_NEAR(kse::chi2_quantile(1.0 - std::exp(-2.5) * 3.5, 4), 5.0, 1e-13);
  EXPECT_THROW((void)kse::chi2_quantile(1.0, 2), kse::InvalidArgument);
  EXPECT_THROW((void)kse::chi2_quantile(0.5, 0), kse::InvalidArgument);
}

TEST(Gmm, CondenseMatchesEq9AndIsIdentityForK1) {
  const Gmm2 g({0.25, 0.75}, {cov(1.0, 0.2, 2.0), cov(4.0, -1.0, 3.0)});
  const Gaussian2 c = g.condense();
  EXPECT_TRUE(c.mean.isZero());
  EXPECT_TRUE(c.cov.isApprox(0.25 * cov(1.0, 0.2, 2.0) + 0.75 * cov(4.0, -1.0, 3.0), 1e-15));
  const Gaussian2 one{Vec2(1.0, -2.0), cov(2.0, 0.5, 1.0)};
  const Gaussian2 back = Gmm2::from_gaussian(one).condense();
  EXPECT_TRUE(back.mean.isApprox(one.mean));
  EXPECT_TRUE(back.cov.isApprox(one.cov));
}

TEST(Gmm, FromParamsBuildsEq4) {
  Eigen::MatrixXd p(1, 4);
  p << 1.0, 2.0, 3.0, -0.5;
  const Gmm2 g = Gmm2::from_params(p);
  EXPECT_TRUE(g.covs()[0].isApprox(cov(4.0, -3.0, 9.0)));
}

TEST(Gmm, CarToInertialFollowsDesign) {
  // Heading 0 (driving east): car forward y -> inertial +x, car lateral right x -> inertial -y.
  const Mat2 m = kse::inertial_from_car(0.0);
  EXPECT_TRUE((m * Vec2(0, 1)).isApprox(Vec2(1, 0)));
  EXPECT_TRUE((m * Vec2(1, 0)).isApprox(Vec2(0, -1)));
  const Gmm2 g({1.0}, {cov(1.0, 0.0, 9.0)});
  const Gmm2 r = g.car_to_inertial(0.3);
  EXPECT_NEAR(r.covs()[0].determinant(), 9.0, 1e-12);
  EXPECT_NEAR(r.covs()[0].trace(), 10.0, 1e-12);
}

TEST(Gmm, LogPdfOfOneGaussian) {
  const Gmm2 g({1.0}, {cov(2.0, 0.0, 0.5)});
  // N(0; 0, diag(2, 0.5)) = 1 / (2 pi sqrt(det)) with det = 1.
  EXPECT_NEAR(g.log_pdf(Vec2(0, 0)), -std::log(2.0 * kPi), 1e-14);
  EXPECT_NEAR(g.log_pdf(Vec2(2, 1)), -std::log(2.0 * kPi) - 0.5 * (4.0 / 2.0 + 1.0 / 0.5), 1e-14);
}

TEST(Gmm, ProbabilityLevelOfGaussianAndMixtureAgreeForK1Isotropic) {
  // For an isotropic Gaussian both definitions give P(|X_d| <= r) vs chi2_2(r^2): different
  // regions, so compare each with its own closed form.
  const Gaussian2 g{Vec2::Zero(), Mat2::Identity()};
  EXPECT_NEAR(kse::probability_level(g, Vec2(1.0, 1.0)), 1.0 - std::exp(-1.0), 1e-15);
  const Gmm2 m = Gmm2::from_gaussian(g);
  EXPECT_NEAR(kse::probability_level(m, Vec2(0.0, 2.0)), std::erf(2.0 / std::sqrt(2.0)), 1e-15);
  EXPECT_EQ(kse::probability_level(m, Vec2(0.0, 0.0)), 0.0);
}

TEST(Gmm, GatesFollowEq12AndEq15) {
  const auto c = kse::chi2_gate(Vec2(3.0, 0.0), Mat2::Identity(), 0.01);
  EXPECT_DOUBLE_EQ(c.d2, 9.0);
  EXPECT_DOUBLE_EQ(c.threshold, -2.0 * std::log(0.01));
  EXPECT_FALSE(c.reject);
  EXPECT_FALSE(kse::chi2_gate(Vec2(100.0, 0.0), Mat2::Identity(), 0.0).reject);

  // Unit Gaussians both sides: beta = z_{0.995} each, reject iff |nu| > 2 z.
  const Gmm2 meas = Gmm2::from_gaussian({Vec2::Zero(), Mat2::Identity()});
  const Gaussian2 pred{Vec2::Zero(), Mat2::Identity()};
  const double z = -kse::normal_quantile(0.005);
  const auto a = kse::gm_gate(Vec2(0.0, 2.0 * z - 1e-9), meas, pred, 0.01);
  EXPECT_NEAR(a.beta_meas, z, 1e-13);
  EXPECT_NEAR(a.beta_pred, z, 1e-13);
  EXPECT_FALSE(a.reject);
  EXPECT_TRUE(kse::gm_gate(Vec2(0.0, 2.0 * z + 1e-9), meas, pred, 0.01).reject);
  const auto zero = kse::gm_gate(Vec2::Zero(), meas, pred, 0.01);
  EXPECT_FALSE(zero.reject);
  EXPECT_EQ(zero.distance, 0.0);
}

TEST(Gmm, BadInputThrows) {
  EXPECT_THROW(Gmm1({0.5, 0.6}, {0, 0}, {1, 1}), kse::InvalidArgument);
  EXPECT_THROW(Gmm1({1.0}, {0}, {0.0}), kse::InvalidArgument);
  EXPECT_THROW(Gmm1({1.0}, {std::nan("")}, {1.0}), kse::InvalidArgument);
  EXPECT_THROW(Gmm2({1.0}, {cov(1.0, 2.0, 1.0)}), kse::InvalidArgument);
  const Gmm1 g({1.0}, {0.0}, {1.0});
  EXPECT_THROW((void)kse::tail_threshold(g, 0.5), kse::InvalidArgument);
  EXPECT_THROW((void)kse::tail_threshold(g, 0.0), kse::InvalidArgument);
  const Gmm2 m({1.0}, {Mat2::Identity()});
  EXPECT_THROW((void)m.marginal(Vec2::Zero()), kse::InvalidArgument);
  EXPECT_THROW((void)m.marginal(Vec2(1.0, 1.0)), kse::InvalidArgument);
  Eigen::MatrixXd p(1, 4);
  p << 1.0, 1.0, 1.0, 1.0;
  EXPECT_THROW((void)Gmm2::from_params(p), kse::InvalidArgument);
}

TEST(Gmm, BatchMatchesScalar) {
  std::mt19937_64 gen(7);
  std::uniform_real_distribution<double> u(0.05, 2.0), r(-0.9, 0.9);
  const int n = 50, k = 3;
  kse::RowMatrixXd params(n, 4 * k), w(n, k), m(n, k), s(n, k), e(n, 2);
  for (int i = 0; i < n; ++i) {
    double sum = 0.0;
    for (int j = 0; j < k; ++j) sum += (w(i, j) = u(gen));
    for (int j = 0; j < k; ++j) {
      w(i, j) /= sum;
      params.row(i).segment<4>(4 * j) << w(i, j), u(gen), u(gen), r(gen);
      m(i, j) = r(gen);
      s(i, j) = u(gen);
    }
    e.row(i) << r(gen), r(gen);
  }
  const Eigen::VectorXd beta = kse::tail_threshold_batch(w, m, s, 0.01);
  const Eigen::VectorXd lvl = kse::probability_level_batch(params, e);
  const Eigen::VectorXd lp = kse::log_pdf_batch(params, e);
  for (int i = 0; i < n; ++i) {
    const Gmm1 g1({w(i, 0), w(i, 1), w(i, 2)}, {m(i, 0), m(i, 1), m(i, 2)},
                  {s(i, 0), s(i, 1), s(i, 2)});
    EXPECT_DOUBLE_EQ(beta(i), kse::tail_threshold(g1, 0.01));
    Eigen::MatrixXd pi = Eigen::Map<const kse::RowMatrixXd>(params.row(i).data(), k, 4);
    const Gmm2 g2 = Gmm2::from_params(pi);
    const Vec2 ei = e.row(i).transpose();
    EXPECT_NEAR(lvl(i), kse::probability_level(g2, ei), 1e-14);
    EXPECT_NEAR(lp(i), g2.log_pdf(ei), 1e-12);
  }
  params(3, 5) = -1.0;
  try {
    (void)kse::condense_batch(params);
    FAIL() << "no throw";
  } catch (const kse::InvalidArgument& ex) {
    EXPECT_NE(std::string(ex.what()).find("params[3]"), std::string::npos) << ex.what();
  }
}

// ---- exact HPD level ----------------------------------------------------------------------------

double mahalanobis2(const Vec2& u, const Mat2& s) { return u.dot(s.inverse() * u); }

TEST(Hpd, OneGaussianIsChi2CdfOfMahalanobis) {
  const Gaussian2 g{Vec2(0.5, -1.0), cov(4.0, 1.5, 1.0)};
  for (const Vec2& x : {Vec2(0.5, -1.0), Vec2(1.0, 0.0), Vec2(-3.0, 2.0), Vec2(10.0, -20.0)}) {
    const double want = -std::expm1(-0.5 * mahalanobis2(x - g.mean, g.cov));
    EXPECT_NEAR(kse::hpd_level(g, x), want, 1e-13);
    EXPECT_NEAR(kse::hpd_level(Gmm2::from_gaussian(g), x), want, 1e-13);
  }
  kse::RowMatrixXd params(1, 4), e(1, 2);
  params << 1.0, 2.0, 0.5, 0.7;
  e << 1.0, -0.3;
  const double d2 = mahalanobis2(Vec2(1.0, -0.3), cov(4.0, 0.7, 0.25));
  EXPECT_NEAR(kse::hpd_level_batch(params, e)(0), -std::expm1(-0.5 * d2), 1e-13);
}

TEST(Hpd, IdenticalComponentsAreOneGaussian) {
  const Mat2 s = cov(2.0, -1.2, 1.0);  // rho = -0.85
  const Vec2 mu(1.0, -2.0);
  const Gmm2 g({0.2, 0.3, 0.5}, {mu, mu, mu}, {s, s, s});
  // The same mixture with means 1e-9 apart takes the general (slicing) path.
  const Gmm2 gen({0.2, 0.3, 0.5}, {mu, mu + Vec2(1e-9, 0.0), mu - Vec2(0.0, 1e-9)}, {s, s, s});
  for (const Vec2& x : {mu, Vec2(1.01, -2.0), Vec2(2.0, -2.5), Vec2(-1.0, 0.0), Vec2(6.0, 1.0)}) {
    const double want = -std::expm1(-0.5 * mahalanobis2(x - mu, s));
    EXPECT_NEAR(kse::hpd_level(g, x), want, 1e-9) << x.transpose();
    EXPECT_NEAR(kse::hpd_level(gen, x), want, 1e-7) << x.transpose();
  }
}

TEST(Hpd, ConcentricProportionalCovariancesHaveEllipticRegions) {
  // S_k = c_k S: p depends on y only through d^2 = y^T S^-1 y, so {p >= p(x)} is the ellipse
  // d^2 <= d^2(x) and the level is sum_k w_k (1 - exp(-d^2 / (2 c_k))). S is elongated 20:1
  // (the shadow terms of the quadrature are active).
  const Mat2 s = cov(400.0, 0.0, 1.0);
  const double c[3] = {0.01, 1.0, 50.0}, w[3] = {0.5, 0.3, 0.2};
  const Mat2 r = kse::inertial_from_car(0.4);
  const Mat2 sr = r * s * r.transpose();
  const Gmm2 g({w[0], w[1], w[2]}, {c[0] * sr, c[1] * sr, c[2] * sr});
  for (const Vec2& x :
       {Vec2(0.3, 0.0), Vec2(0.0, 0.3), Vec2(5.0, 2.0), Vec2(-40.0, 1.0), Vec2(100.0, -50.0)}) {
    const double d2 = mahalanobis2(x, sr);
    double want = 0.0;
    for (int k = 0; k < 3; ++k) want -= w[k] * std::expm1(-0.5 * d2 / c[k]);
    EXPECT_NEAR(kse::hpd_level(g, x), want, 1e-9) << x.transpose();
  }
}

TEST(Hpd, SeparatedComponentsAddTheirOwnRegions) {
  // Components 40 sigma apart: near either, the other's density is below exp(-700) of it, so
  // {p >= c} is the union of the ellipses {w_k N_k >= c} and the level adds their masses.
  const std::vector<double> w = {0.7, 0.3};
  const std::vector<Vec2> mu = {Vec2(0.0, 0.0), Vec2(40.0, 5.0)};
  const std::vector<Mat2> s = {cov(1.0, 0.3, 0.5), cov(0.25, -0.2, 0.4)};
  const Gmm2 g(w, mu, s);
  for (const Vec2& x : {Vec2(0.5, 0.2), Vec2(-1.0, 1.0), Vec2(40.3, 5.1), Vec2(39.0, 4.0)}) {
    const double log_c = g.log_pdf(x);
    double want = 0.0;
    for (int k = 0; k < 2; ++k) {
      const double d2 =
          2.0 * (std::log(w[k]) - std::log(2.0 * kPi) - 0.5 * std::log(s[k].determinant()) - log_c);
      if (d2 > 0.0) want -= w[k] * std::expm1(-0.5 * d2);
    }
    EXPECT_NEAR(kse::hpd_level(g, x), want, 1e-7) << x.transpose();
  }
}

TEST(Hpd, ModeFarAndHugePoints) {
  Eigen::MatrixXd p(3, 4);
  p << 0.5, 0.2, 1.5, 0.3, 0.3, 2.0, 0.5, -0.8, 0.2, 5.0, 4.0, 0.0;
  const Gmm2 g = Gmm2::from_params(p);
  const Gmm2 gen(g.weights(), {Vec2(0.0, 0.0), Vec2(1.0, -1.0), Vec2(-3.0, 2.0)}, g.covs());
  EXPECT_LT(kse::hpd_level(g, Vec2::Zero()), 1e-12);  // the common centre is the mode
  EXPECT_GT(kse::hpd_level(g, Vec2(0.0, 1e-6)), 0.0);
  EXPECT_NEAR(kse::hpd_level(g, Vec2(200.0, -100.0)), 1.0, 1e-15);
  EXPECT_NEAR(kse::hpd_level(gen, Vec2(200.0, -100.0)), 1.0, 1e-12);
  for (const Vec2& x : {Vec2(1e300, 0.0), Vec2(1e300, -1e300), Vec2(-1e300, 1e300),
                        Vec2(0.0, 1.7e308), Vec2(1e300, 1e300)}) {
    EXPECT_EQ(kse::hpd_level(g, x), 1.0) << x.transpose();
    EXPECT_EQ(kse::hpd_level(gen, x), 1.0) << x.transpose();
    EXPECT_EQ(kse::hpd_level(Gaussian2{Vec2::Zero(), cov(1.0, 0.9, 1.0)}, x), 1.0);
  }
}

TEST(Hpd, NeverNanOnExtremeMixtures) {
  std::mt19937_64 gen(11);
  std::uniform_real_distribution<double> u(0.0, 1.0);
  const int n = 40, k = 3;
  kse::RowMatrixXd params(n, 4 * k), e(n, 2);
  for (int i = 0; i < n; ++i) {
    double sum = 0.0, w[k];
    for (int j = 0; j < k; ++j) sum += (w[j] = u(gen) + 1e-3);
    for (int j = 0; j < k; ++j)
      params.row(i).segment<4>(4 * j) << w[j] / sum, std::pow(10.0, 8.0 * u(gen) - 4.0),
          std::pow(10.0, 8.0 * u(gen) - 4.0), 0.999 * (2.0 * u(gen) - 1.0);
    const double scale = std::pow(10.0, 12.0 * u(gen) - 6.0);
    e.row(i) << scale * (2.0 * u(gen) - 1.0), scale * (2.0 * u(gen) - 1.0);
  }
  e.row(0) << 0.0, 0.0;
  e.row(1) << 1e300, -1e300;
  const Eigen::VectorXd lv = kse::hpd_level_batch(params, e);
  for (int i = 0; i < n; ++i) {
    EXPECT_TRUE(lv(i) >= 0.0 && lv(i) <= 1.0) << i << ": " << lv(i);
  }
  EXPECT_EQ(lv(1), 1.0);
}

TEST(Hpd, BadInputNamesTheArgument) {
  const Gmm2 g({1.0}, {Mat2::Identity()});
  const double nan = std::numeric_limits<double>::quiet_NaN();
  const double inf = std::numeric_limits<double>::infinity();
  for (const Vec2& x : {Vec2(nan, 0.0), Vec2(0.0, inf), Vec2(-inf, 1.0)}) {
    try {
      (void)kse::hpd_level(g, x);
      FAIL() << "no throw";
    } catch (const kse::InvalidArgument& ex) {
      EXPECT_NE(std::string(ex.what()).find("x: must be finite"), std::string::npos) << ex.what();
    }
    EXPECT_THROW((void)kse::hpd_level(Gaussian2{}, x), kse::InvalidArgument);
  }
  EXPECT_THROW((void)kse::hpd_level(Gaussian2{Vec2(nan, 0.0), Mat2::Identity()}, Vec2::Zero()),
               kse::InvalidArgument);
  EXPECT_THROW((void)kse::hpd_level(Gaussian2{Vec2::Zero(), cov(1.0, 2.0, 1.0)}, Vec2::Zero()),
               kse::InvalidArgument);
  kse::RowMatrixXd params(2, 4), e(2, 2);
  params << 1.0, 1.0, 1.0, 0.0, 1.0, 1.0, 1.0, 0.0;
  e << 0.0, 0.0, nan, 0.0;
  try {
    (void)kse::hpd_level_batch(params, e);
    FAIL() << "no throw";
  } catch (const kse::InvalidArgument& ex) {
    EXPECT_NE(std::string(ex.what()).find("errors[1]"), std::string::npos) << ex.what();
  }
}

TEST(Hpd, BatchMatchesSingleCallDeterministicallySymmetricAndMonotone) {
  std::mt19937_64 gen(3);
  std::uniform_real_distribution<double> u(0.1, 5.0), r(-0.95, 0.95);
  const int n = 30, k = 3;
  kse::RowMatrixXd params(n, 4 * k), e(n, 2);
  for (int i = 0; i < n; ++i) {
    double sum = 0.0, w[k];
    for (int j = 0; j < k; ++j) sum += (w[j] = u(gen));
    for (int j = 0; j < k; ++j)
      params.row(i).segment<4>(4 * j) << w[j] / sum, u(gen), u(gen), r(gen);
    e.row(i) << 2.0 * r(gen), 2.0 * r(gen);
  }
  const Eigen::VectorXd lv = kse::hpd_level_batch(params, e);
  const Eigen::VectorXd again = kse::hpd_level_batch(params, e);
  for (int i = 0; i < n; ++i) {
    EXPECT_EQ(lv(i), again(i));  // deterministic, bit for bit
    Eigen::MatrixXd pi = Eigen::Map<const kse::RowMatrixXd>(params.row(i).data(), k, 4);
    const Gmm2 g = Gmm2::from_params(pi);
    const Vec2 x = e.row(i).transpose();
    EXPECT_NEAR(kse::hpd_level(g, x), lv(i), 1e-9);
    EXPECT_NEAR(kse::hpd_level(g, -x), lv(i), 1e-9);  // zero means: p(-y) = p(y)
    if (i < 5) {  // p decreases along rays from the centre: the level increases
      double last = 0.0;
      for (double t = 0.25; t <= 4.0; t += 0.25) {
        const double l = kse::hpd_level(g, t * x);
        EXPECT_GE(l, last - 1e-9) << i << " t " << t;
        last = l;
      }
    }
  }
}

}  // namespace
