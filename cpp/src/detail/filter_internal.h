// SPDX-License-Identifier: Apache-2.0
#pragma once
// Internal square-root helpers of the filters (private to libkse; the gtests see them through
// their private include path): rank-one Cholesky update/downdate, triangular factor from a QR,
// PSD repair, and the residual and fixed-size QR that the SR-UKF and the GSF's merge share.

#include <Eigen/Core>
#include <Eigen/QR>
#include <cmath>

#include "kse/ctrv.h"
#include "kse/sr_ukf.h"

namespace kse::detail {

/// L <- chol(L L^T + sign x x^T) in place (sign = +1 update, -1 downdate); false (L unchanged)
/// when the downdated matrix is not positive definite.
bool chol_rank1(Mat5& L, Vec5 x, double sign);

/// Lower-triangular L with positive diagonal and L L^T = rows^T rows, by Householder QR.
[[nodiscard]] Mat5 lower_from_qr(
    const Eigen::Ref<const Eigen::Matrix<double, Eigen::Dynamic, 5>>& rows);

/// Factor of the nearest SPD matrix to p (Cholesky, else eigenvalues clamped to a small floor).
[[nodiscard]] Mat5 factor_psd(const Mat5& p);

template <int N>
inline bool all_finite(const VecN<N>& x, const MatN<N>& s) {
  return x.allFinite() && s.allFinite();
}

// Residual a - b with the angle (index 2) wrapped.
template <int N>
VecN<N> residual(const VecN<N>& a, const VecN<N>& b) {
  VecN<N> d = a - b;
  d(2) = wrap_angle(d(2));
  return d;
}

// Lower-triangular L (diag >= 0) with L L^T = rows^T rows: Householder QR written out for a
// fixed row count (Eigen's HouseholderQR works on dynamic blocks, which dominate at this size);
// Golub & Van Loan, Matrix Computations, alg. 5.1.1 and 5.2.1. Non-finite input falls back to
// Eigen's implementation.
template <int Rows, int kN>
MatN<kN> lower_from_qr_fixed(const Eigen::Matrix<double, Rows, kN>& rows) {
  Eigen::Matrix<double, Rows, kN> a = rows;
  for (int k = 0; k < kN; ++k) {
    double sigma = 0.0;
    for (int i = k + 1; i < Rows; ++i) sigma += a(i, k) * a(i, k);
    const double x0 = a(k, k);
    if (sigma == 0.0) continue;  // column already reduced (its sign is fixed below)
    const double norm = std::sqrt(x0 * x0 + sigma);
    if (!std::isfinite(norm)) {
      Eigen::HouseholderQR<Eigen::Matrix<double, Rows, kN>> qr(rows);
      MatN<kN> r = qr.matrixQR().template topRows<kN>().template triangularView<Eigen::Upper>();
      for (int j = 0; j < kN; ++j) {
        if (r(j, j) < 0.0) r.row(j) = -r.row(j);
      }
      return r.transpose();
    }
    // H = I - tau v v^T with v = [1, x_1 / (x0 - beta), ...] maps x to beta e_1.
    const double beta = x0 > 0.0 ? -norm : norm;
    const double tau = (beta - x0) / beta;
    const double inv = 1.0 / (x0 - beta);
    for (int i = k + 1; i < Rows; ++i) a(i, k) *= inv;
    for (int j = k + 1; j < kN; ++j) {
      double t = a(k, j);
      for (int i = k + 1; i < Rows; ++i) t += a(i, k) * a(i, j);
      t *= tau;
      a(k, j) -= t;
      for (int i = k + 1; i < Rows; ++i) a(i, j) -= t * a(i, k);
    }
    a(k, k) = beta;
  }
  MatN<kN> r = a.template topRows<kN>().template triangularView<Eigen::Upper>();
  for (int k = 0; k < kN; ++k) {
    if (r(k, k) < 0.0) r.row(k) = -r.row(k);
  }
  return r.transpose();
}

}  // namespace kse::detail
