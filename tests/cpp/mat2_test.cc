// SPDX-License-Identifier: Apache-2.0
// libkse's private 2x2 helpers (cpp/src/detail/mat2.h) against independent closed forms.
#include "detail/mat2.h"

#include <gtest/gtest.h>

#include <Eigen/LU>
#include <cmath>
#include <string>

#include "kse/errors.h"

namespace {

using kse::Mat2;
using kse::Vec2;

TEST(Mat2, PiIsAcosOfMinusOne) { EXPECT_EQ(kse::detail::kPi, std::acos(-1.0)); }

TEST(Mat2, MahalanobisMatchesTheInverse) {
  const Mat2 c = (Mat2() << 4.0, 1.2, 1.2, 0.9).finished();
  for (const Vec2& u : {Vec2(1.0, 0.0), Vec2(-0.3, 2.0), Vec2(5.0, -7.0)}) {
    const double want = u.dot(c.inverse() * u);  // Eigen's LU inverse: another computation
    EXPECT_NEAR(kse::detail::mahalanobis2(u, c), want, 1e-13 * want);
  }
  EXPECT_EQ(kse::detail::det2_sym(c), 4.0 * 0.9 - 1.2 * 1.2);
}

TEST(Mat2, CovarianceFromARow) {
  const Mat2 r = kse::detail::cov_from_row(2.0, 0.5, -0.4);
  EXPECT_EQ(r(0, 0), 4.0);
  EXPECT_EQ(r(1, 1), 0.25);
  EXPECT_EQ(r(0, 1), -0.4 * 2.0 * 0.5);
  EXPECT_EQ(r(1, 0), r(0, 1));
}

TEST(Mat2, CarToInertialRotation) {
  // Heading pi/2 (north): the car's forward axis (0, 1) points north (0, 1), its right axis
  // (1, 0) east (1, 0); heading 0 (east): forward is east and right is south.
  const Mat2 north = kse::detail::rotation_inertial_from_car(kse::detail::kPi / 2);
  EXPECT_NEAR((north * Vec2(0.0, 1.0) - Vec2(0.0, 1.0)).norm(), 0.0, 1e-15);
  EXPECT_NEAR((north * Vec2(1.0, 0.0) - Vec2(1.0, 0.0)).norm(), 0.0, 1e-15);
  const Mat2 east = kse::detail::rotation_inertial_from_car(0.0);
  EXPECT_EQ(east * Vec2(0.0, 1.0), Vec2(1.0, 0.0));
  EXPECT_EQ(east * Vec2(1.0, 0.0), Vec2(0.0, -1.0));
  EXPECT_NEAR((east.transpose() * east - Mat2::Identity()).norm(), 0.0, 1e-15);
}

TEST(Mat2, MixtureRowValidationNamesTheRowAndComponent) {
  const double rows[2][4] = {{0.6, 1.0, 2.0, 0.1}, {0.4, 1.0, -2.0, 0.0}};
  auto row = [&](int i) { return rows[i]; };
  try {
    kse::detail::check_mixture_rows(2, row, "mixtures", 3);
    FAIL() << "no throw";
  } catch (const kse::InvalidArgument& e) {
    EXPECT_EQ(std::string(e.what()),
              "mixtures[3]: sigma_y must lie in [1e-50, 1e+50] m, got component 1 sigma_y = -2");
  }
  const double one[1][4] = {{1.0, 1.0, 1.0, 0.0}};
  EXPECT_NO_THROW(kse::detail::check_mixture_rows(
      1, [&](int i) { return one[i]; }, "params", -1));
}

}  // namespace
