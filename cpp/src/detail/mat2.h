// SPDX-License-Identifier: Apache-2.0
#pragma once
// The 2x2 helpers of libkse, written once (private to libkse): pi, the Mahalanobis distance
// under a 2x2 covariance, the covariance of a mixture row (w, sigma_x, sigma_y, rho), the
// car-to-inertial rotation, and the validation of a mixture's rows.
#include <Eigen/Core>
#include <algorithm>
#include <cmath>
#include <ostream>

#include "kse/errors.h"
#include "kse/gmm.h"

namespace kse::detail {

inline constexpr double kPi = 3.14159265358979323846;

// det of a symmetric 2x2 c (the upper off-diagonal entry is used).
inline double det2_sym(const Mat2& c) { return c(0, 0) * c(1, 1) - c(0, 1) * c(0, 1); }

// Above this magnitude the squares of a 2-vector's entries may overflow (1e150^2 = 1e300).
inline constexpr double kSquareSafe = 1e150;

// q(x, y) of a quadratic form q (homogeneous of degree 2) without inf - inf: where an entry
// exceeds kSquareSafe, q(x / big, y / big) big^2, which overflows to +-inf at worst. The common
// path is q itself, bit for bit.
template <class Q>
double safe_quadratic(double x, double y, Q q) {
  const double big = std::max(std::abs(x), std::abs(y));
  if (!(big > kSquareSafe)) return q(x, y);
  return q(x / big, y / big) * big * big;
}

// u^T C^-1 u for a symmetric positive definite 2x2 C (closed form) given det C = det2_sym(c);
// a huge u gives a large or infinite distance, never NaN.
inline double mahalanobis2(const Vec2& u, const Mat2& c, double det) {
  return safe_quadratic(u.x(), u.y(), [&](double x, double y) {
    return (c(1, 1) * x * x - 2.0 * c(0, 1) * x * y + c(0, 0) * y * y) / det;
  });
}
// |u| without overflow: the plain norm where the squares are safe, a scaled one beyond.
inline double safe_norm(const Vec2& u) {
  const double big = std::max(std::abs(u.x()), std::abs(u.y()));
  if (!(big > kSquareSafe)) return u.norm();
  return big * (u / big).norm();
}
inline double mahalanobis2(const Vec2& u, const Mat2& c) { return mahalanobis2(u, c, det2_sym(c)); }

// R_k of eq. (4) from a mixture row's (sigma_x, sigma_y, rho): [[sx^2, rho sx sy], [., sy^2]].
inline Mat2 cov_from_row(double sx, double sy, double rho) {
  const double off = rho * sx * sy;
  Mat2 r;
  r << sx * sx, off, off, sy * sy;
  return r;
}

// M(theta) of docs/design.md, p_inertial = M p_car: [[sin, cos], [-cos, sin]] (no validation).
inline Mat2 rotation_inertial_from_car(double heading) {
  const double s = std::sin(heading), c = std::cos(heading);
  Mat2 m;
  m << s, c, -c, s;
  return m;
}

// Validates the k rows (w, sigma_x, sigma_y, rho) of one mixture, row(i) giving a pointer to the
// i-th row's four numbers: all finite, w >= 0 summing to 1 within kWeightSumTol, sigma in
// [kSigmaMin, kSigmaMax], |rho| <= kRhoMax. Errors are "<arg>[<index>]: ..." (index < 0: "<arg>:
// ...") and name the component.
struct RowName {
  const char* arg;
  Eigen::Index index;
};
inline std::ostream& operator<<(std::ostream& os, const RowName& n) {
  os << n.arg;
  if (n.index >= 0) os << "[" << n.index << "]";
  return os;
}

// The range of a mixture row's standard deviations: their squares and the covariance's
// determinant stay normal doubles (1e-50^4 = 1e-200, 1e50^4 = 1e200), so every downstream
// density, distance and level is finite. |rho| <= 1 - 1e-12 keeps 1 - rho^2 >= 2e-12 (a
// covariance that rounding cannot make indefinite).
inline constexpr double kSigmaMin = 1e-50;
inline constexpr double kSigmaMax = 1e50;
inline constexpr double kRhoMax = 1.0 - 1e-12;

template <class Row>
void check_mixture_rows(int k, Row row, const char* arg, Eigen::Index index) {
  const RowName name{arg, index};
  KSE_CHECK(k >= 1, name << ": need at least one component, got " << k);
  double sum = 0.0;
  for (int i = 0; i < k; ++i) {
    const double* r = row(i);
    for (int j = 0; j < 4; ++j) {
      KSE_CHECK(std::isfinite(r[j]),
                name << ": must be finite, got " << r[j] << " in component " << i);
    }
    KSE_CHECK(r[0] >= 0.0, name << ": weights must be >= 0, got w[" << i << "] = " << r[0]);
    KSE_CHECK(r[1] >= kSigmaMin && r[1] <= kSigmaMax,
              name << ": sigma_x must lie in [" << kSigmaMin << ", " << kSigmaMax
                   << "] m, got component " << i << " sigma_x = " << r[1]);
    KSE_CHECK(r[2] >= kSigmaMin && r[2] <= kSigmaMax,
              name << ": sigma_y must lie in [" << kSigmaMin << ", " << kSigmaMax
                   << "] m, got component " << i << " sigma_y = " << r[2]);
    KSE_CHECK(
        std::abs(r[3]) <= kRhoMax,
        name << ": rho must satisfy |rho| <= 1 - 1e-12, got component " << i << " rho = " << r[3]);
    sum += r[0];
  }
  KSE_CHECK(std::abs(sum - 1.0) <= kWeightSumTol,
            name << ": weights must sum to 1 (within " << kWeightSumTol << "), got " << sum);
}

}  // namespace kse::detail
