// SPDX-License-Identifier: Apache-2.0
// The batched mixture calls over KSE-Net rows params (N, 4K) = (w, sigma_x, sigma_y, rho) per
// component, with their shared validation (detail/gmm_internal.h): probability_level_batch,
// condense_batch (eq. 9), covs_from_params_batch (eq. 4), mahalanobis2_batch (eq. 17),
// log_pdf_batch and car_to_inertial_batch. tail_threshold_batch: gmm_dist.cc; hpd_level_batch:
// hpd.cc.
#include <algorithm>
#include <cmath>
#include <vector>

#include "detail/gmm_common.h"
#include "detail/gmm_internal.h"
#include "detail/mat2.h"
#include "kse/errors.h"
#include "kse/gmm.h"

namespace kse {
namespace {

using detail::cov_from_row;
using detail::mahalanobis2;
using detail::gmm::kInf;
using detail::gmm::kLog2Pi;
using detail::gmm::kSqrt1_2;
using detail::gmm::row_name;
using detail::gmm::symmetrized;

void check_params_row(const Eigen::Ref<const RowMatrixXd>& params, Eigen::Index n, int k) {
  const double* row = params.row(n).data();
  detail::check_mixture_rows(
      k, [row](int i) { return row + 4 * i; }, "params", n);
}

}  // namespace

namespace detail {

// Checks params is (N, 4K) and errors/x (N, 2); returns K.
int check_params_shape(const Eigen::Ref<const RowMatrixXd>& params) {
  KSE_CHECK(params.cols() >= 4 && params.cols() % 4 == 0,
            "params: must have shape (N, K, 4) (or (N, 4K)), got " << params.cols()
                                                                   << " columns per row");
  return static_cast<int>(params.cols() / 4);
}

void check_points(const Eigen::Ref<const RowMatrixXd>& x, Eigen::Index n, const char* name) {
  KSE_CHECK(x.cols() == 2 && x.rows() == n, name << ": must have shape (" << n << ", 2), got ("
                                                 << x.rows() << ", " << x.cols() << ")");
  for (Eigen::Index i = 0; i < n; ++i)
    KSE_CHECK(std::isfinite(x(i, 0)) && std::isfinite(x(i, 1)),
              name << "[" << i << "]: must be finite, got (" << x(i, 0) << ", " << x(i, 1) << ")");
}

void check_all_params(const Eigen::Ref<const RowMatrixXd>& params, int k) {
  for (Eigen::Index n = 0; n < params.rows(); ++n) check_params_row(params, n, k);
}

}  // namespace detail

namespace {

using detail::check_all_params;
using detail::check_params_shape;
using detail::check_points;

// Condensed covariance (eq. 9) of one row: (c00, c01, c11).
inline void condense_row(const double* row, int k, double* c00, double* c01, double* c11) {
  double a = 0.0, b = 0.0, c = 0.0;
  for (int i = 0; i < k; ++i) {
    const double w = row[4 * i], sx = row[4 * i + 1], sy = row[4 * i + 2], rho = row[4 * i + 3];
    a += w * sx * sx;
    b += w * rho * sx * sy;
    c += w * sy * sy;
  }
  *c00 = a;
  *c01 = b;
  *c11 = c;
}

}  // namespace

Eigen::VectorXd probability_level_batch(const Eigen::Ref<const RowMatrixXd>& params,
                                        const Eigen::Ref<const RowMatrixXd>& errors) {
  const int k = check_params_shape(params);
  const Eigen::Index n = params.rows();
  check_points(errors, n, "errors");
  check_all_params(params, k);
  Eigen::VectorXd out(n);
  for (Eigen::Index r = 0; r < n; ++r) {
    const double ex = errors(r, 0), ey = errors(r, 1);
    const double len = std::hypot(ex, ey);
    if (len == 0.0) {
      out(r) = 0.0;
      continue;
    }
    const double dx = ex / len, dy = ey / len;
    const double* row = params.row(r).data();
    double level = 0.0;
    for (int i = 0; i < k; ++i) {
      const double w = row[4 * i], sx = row[4 * i + 1], sy = row[4 * i + 2], rho = row[4 * i + 3];
      // eq. (13) with zero means: sigma_d^2 = d^T R_k d.
      const double var = sx * sx * dx * dx + 2.0 * rho * sx * sy * dx * dy + sy * sy * dy * dy;
      level += w * std::erf(len / std::sqrt(var) * kSqrt1_2);
    }
    out(r) = std::clamp(level, 0.0, 1.0);
  }
  return out;
}

RowMatrixXd condense_batch(const Eigen::Ref<const RowMatrixXd>& params) {
  const int k = check_params_shape(params);
  check_all_params(params, k);
  RowMatrixXd out(params.rows(), 4);
  for (Eigen::Index r = 0; r < params.rows(); ++r) {
    double a, b, c;
    condense_row(params.row(r).data(), k, &a, &b, &c);
    out(r, 0) = a;
    out(r, 1) = b;
    out(r, 2) = b;
    out(r, 3) = c;
  }
  return out;
}

RowMatrixXd covs_from_params_batch(const Eigen::Ref<const RowMatrixXd>& params) {
  const int k = check_params_shape(params);
  check_all_params(params, k);
  RowMatrixXd out(params.rows(), 4 * k);
  for (Eigen::Index r = 0; r < params.rows(); ++r) {
    const double* row = params.row(r).data();
    for (int i = 0; i < k; ++i) {
      const Mat2 c = cov_from_row(row[4 * i + 1], row[4 * i + 2], row[4 * i + 3]);
      out(r, 4 * i) = c(0, 0);
      out(r, 4 * i + 1) = out(r, 4 * i + 2) = c(0, 1);
      out(r, 4 * i + 3) = c(1, 1);
    }
  }
  return out;
}

Eigen::VectorXd mahalanobis2_batch(const Eigen::Ref<const RowMatrixXd>& params,
                                   const Eigen::Ref<const RowMatrixXd>& errors) {
  const int k = check_params_shape(params);
  const Eigen::Index n = params.rows();
  check_points(errors, n, "errors");
  check_all_params(params, k);
  Eigen::VectorXd out(n);
  for (Eigen::Index r = 0; r < n; ++r) {
    double a, b, c;
    condense_row(params.row(r).data(), k, &a, &b, &c);
    Mat2 cov;
    cov << a, b, b, c;
    out(r) = mahalanobis2(Vec2(errors(r, 0), errors(r, 1)), cov);  // eq. (17)
  }
  return out;
}

Eigen::VectorXd log_pdf_batch(const Eigen::Ref<const RowMatrixXd>& params,
                              const Eigen::Ref<const RowMatrixXd>& x) {
  const int k = check_params_shape(params);
  const Eigen::Index n = params.rows();
  check_points(x, n, "x");
  check_all_params(params, k);
  Eigen::VectorXd out(n);
  std::vector<double> t(k);
  for (Eigen::Index r = 0; r < n; ++r) {
    const double* row = params.row(r).data();
    const double ux = x(r, 0), uy = x(r, 1);
    double tmax = -kInf;
    for (int i = 0; i < k; ++i) {
      const double w = row[4 * i], sx = row[4 * i + 1], sy = row[4 * i + 2], rho = row[4 * i + 3];
      if (w == 0.0) {
        t[i] = -kInf;
        continue;
      }
      const double om = (1.0 - rho) * (1.0 + rho);
      const double q = detail::safe_quadratic(ux / sx, uy / sy, [&](double zx, double zy) {
        return (zx * zx - 2.0 * rho * zx * zy + zy * zy) / om;
      });
      t[i] = std::log(w) - kLog2Pi - std::log(sx * sy) - 0.5 * std::log(om) - 0.5 * q;
      tmax = std::max(tmax, t[i]);
    }
    if (std::isinf(tmax)) {  // every component's density underflows: log p = -inf
      out(r) = tmax;
      continue;
    }
    double s = 0.0;
    for (int i = 0; i < k; ++i) s += std::exp(t[i] - tmax);
    out(r) = tmax + std::log(s);
  }
  return out;
}

RowMatrixXd car_to_inertial_batch(const Eigen::Ref<const RowMatrixXd>& covs,
                                  const Eigen::Ref<const Eigen::VectorXd>& headings) {
  const Eigen::Index n = covs.rows();
  KSE_CHECK(covs.cols() == 4,
            "covs: must have shape (N, 2, 2), got " << covs.cols() << " entries per row");
  KSE_CHECK(headings.size() == n,
            "headings: must have shape (" << n << ",), got (" << headings.size() << ",)");
  RowMatrixXd out(n, 4);
  for (Eigen::Index r = 0; r < n; ++r) {
    Mat2 c;
    c << covs(r, 0), covs(r, 1), covs(r, 2), covs(r, 3);
    detail::check_covariance(c, row_name("covs", r));
    KSE_CHECK(std::isfinite(headings(r)),
              "headings[" << r << "]: must be finite, got " << headings(r));
    const Mat2 m = inertial_from_car(headings(r));
    const Mat2 o = symmetrized(m * symmetrized(c) * m.transpose());
    out(r, 0) = o(0, 0);
    out(r, 1) = o(0, 1);
    out(r, 2) = o(1, 0);
    out(r, 3) = o(1, 1);
  }
  return out;
}

}  // namespace kse
