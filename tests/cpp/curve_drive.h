// SPDX-License-Identifier: Apache-2.0
#pragma once
// The test drive of the Tracker's tests (tracker_test.cc, track_components_test.cc).
#include <Eigen/Core>
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <limits>
#include <random>

namespace kse_test {

using RowsX2 = Eigen::Matrix<double, Eigen::Dynamic, 2, Eigen::RowMajor>;
using RowsX4 = Eigen::Matrix<double, Eigen::Dynamic, 4, Eigen::RowMajor>;

struct Drive {
  Eigen::VectorXd t, sigma;
  RowsX2 fixes, truth;
  RowsX4 mix;
};

// 10 m/s on a slow curve at 10 Hz, K = 2 rows, every 7th frame without a fix, a burst of 8 fixes
// 80 m off (a lost track), a wild fix and a 9 s gap (a restart after it).
inline Drive curve_drive(int n, std::uint32_t seed) {
  Drive d;
  d.t.resize(n);
  d.sigma.resize(n);
  d.fixes.resize(n, 2);
  d.truth.resize(n, 2);
  d.mix.resize(2 * n, 4);
  std::mt19937 gen(seed);
  std::normal_distribution<double> nd(0.0, 1.0);
  double x = 0.0, y = 0.0, th = 0.3;
  for (int i = 0; i < n; ++i) {
    d.t(i) = 0.1 * i + (i >= 150 ? 9.0 : 0.0);
    th += 0.01;
    x += std::cos(th);
    y += std::sin(th);
    d.truth.row(i) << x, y;
    const double s = 1.0 + 0.5 * std::abs(nd(gen));
    d.mix.row(2 * i) << 0.8, s, 2.0 * s, 0.1;
    d.mix.row(2 * i + 1) << 0.2, 6.0 * s, 9.0 * s, 0.0;
    d.fixes.row(i) << x + s * nd(gen), y + 1.5 * s * nd(gen);
    d.sigma(i) = 0.5 + std::abs(nd(gen));
    if (i % 7 == 3) d.fixes.row(i).setConstant(std::numeric_limits<double>::quiet_NaN());
  }
  for (int i = 60; i < std::min(68, n); ++i) d.fixes.row(i) += Eigen::RowVector2d(80.0, -40.0);
  if (n > 110) d.fixes.row(110) += Eigen::RowVector2d(-300.0, 200.0);
  return d;
}

}  // namespace kse_test
