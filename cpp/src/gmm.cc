// SPDX-License-Identifier: Apache-2.0
// Gaussian mixtures and their marginals (eqs. 4, 8-9, 13): Gmm1, Gmm2 (validation, densities,
// sampling, condensation, transforms), inertial_from_car and the probability levels. The normal
// and chi2 distributions and the tail threshold (eqs. 12, 14): gmm_dist.cc; the gates (eqs. 12,
// 15): gmm_gate.cc; the batched calls over KSE-Net rows: gmm_batch.cc.
#include "kse/gmm.h"

#include <Eigen/Cholesky>
#include <Eigen/LU>
#include <algorithm>
#include <cmath>
#include <cstddef>
#include <random>
#include <string>
#include <utility>

#include "detail/gmm_common.h"
#include "detail/gmm_internal.h"
#include "detail/mat2.h"
#include "kse/errors.h"

namespace kse {
namespace {

using detail::kPi;
using detail::gmm::check_weights;
using detail::gmm::kInf;
using detail::gmm::kLog2Pi;
using detail::gmm::kSqrt1_2;
using detail::gmm::kSqrt2Pi;
using detail::gmm::norm_sf;
using detail::gmm::row_name;
using detail::gmm::symmetrized;

bool finite2(const Mat2& m) { return m.allFinite(); }

// True if the 2x2 matrix is symmetric (relative 1e-9) and positive definite.
bool spd2(const Mat2& c) {
  if (!finite2(c)) return false;
  const double scale = std::max(std::abs(c(0, 0)), std::abs(c(1, 1)));
  if (!(c(0, 0) > 0.0 && c(1, 1) > 0.0)) return false;
  if (std::abs(c(0, 1) - c(1, 0)) > 1e-9 * scale) return false;
  const double off = 0.5 * (c(0, 1) + c(1, 0));
  return c(0, 0) * c(1, 1) - off * off > 0.0;
}

void check_cov(const Mat2& c, const std::string& what) {
  KSE_CHECK(finite2(c), what << ": must be finite, got [[" << c(0, 0) << ", " << c(0, 1) << "], ["
                             << c(1, 0) << ", " << c(1, 1) << "]]");
  KSE_CHECK(spd2(c), what << ": must be symmetric positive definite, got [[" << c(0, 0) << ", "
                          << c(0, 1) << "], [" << c(1, 0) << ", " << c(1, 1) << "]]");
  // Variances beyond kSigmaMax^2 make the determinant overflow (every density would be 0).
  constexpr double kVarMax = detail::kSigmaMax * detail::kSigmaMax;
  KSE_CHECK(c(0, 0) <= kVarMax && c(1, 1) <= kVarMax,
            what << ": variances must be <= " << kVarMax << " m^2, got [[" << c(0, 0) << ", "
                 << c(0, 1) << "], [" << c(1, 0) << ", " << c(1, 1) << "]]");
}

using detail::cov_from_row;
using detail::mahalanobis2;

}  // namespace

namespace detail {

void check_covariance(const Mat2& c, const std::string& what) { check_cov(c, what); }

}  // namespace detail

// ---- Gmm1 ---------------------------------------------------------------------------------------

Gmm1::Gmm1(std::vector<double> weights, std::vector<double> means, std::vector<double> sigmas)
    : weights_(std::move(weights)), means_(std::move(means)), sigmas_(std::move(sigmas)) {
  const int k = static_cast<int>(weights_.size());
  KSE_CHECK(means_.size() == weights_.size() && sigmas_.size() == weights_.size(),
            "weights, means, sigmas: sizes must agree, got "
                << weights_.size() << ", " << means_.size() << ", " << sigmas_.size());
  check_weights(
      k, [&](int i) { return weights_[i]; }, "weights");
  for (int i = 0; i < k; ++i) {
    KSE_CHECK(std::isfinite(means_[i]),
              "means: must be finite, got means[" << i << "] = " << means_[i]);
    KSE_CHECK(std::isfinite(sigmas_[i]) && sigmas_[i] > 0.0,
              "sigmas: must be finite and > 0, got sigmas[" << i << "] = " << sigmas_[i]);
  }
}

double Gmm1::pdf(double x) const {
  KSE_CHECK(!std::isnan(x), "x: must not be NaN");
  double p = 0.0;
  for (int i = 0; i < size(); ++i) {
    const double z = (x - means_[i]) / sigmas_[i];
    p += weights_[i] * std::exp(-0.5 * z * z) / (kSqrt2Pi * sigmas_[i]);
  }
  return p;
}

double Gmm1::cdf(double x) const {
  KSE_CHECK(!std::isnan(x), "x: must not be NaN");
  double c = 0.0;
  for (int i = 0; i < size(); ++i) c += weights_[i] * norm_sf((means_[i] - x) / sigmas_[i]);
  return std::min(c, 1.0);
}

double Gmm1::sf(double x) const {
  KSE_CHECK(!std::isnan(x), "x: must not be NaN");
  double c = 0.0;
  for (int i = 0; i < size(); ++i) c += weights_[i] * norm_sf((x - means_[i]) / sigmas_[i]);
  return std::min(c, 1.0);
}

double Gmm1::mean() const {
  double m = 0.0;
  for (int i = 0; i < size(); ++i) m += weights_[i] * means_[i];
  return m;
}

double Gmm1::variance() const {
  const double mu = mean();
  double v = 0.0;
  for (int i = 0; i < size(); ++i) {
    const double dm = means_[i] - mu;
    v += weights_[i] * (sigmas_[i] * sigmas_[i] + dm * dm);
  }
  return v;
}

// ---- Gmm2 ---------------------------------------------------------------------------------------

Gmm2::Gmm2(std::vector<double> weights, std::vector<Mat2> covs)
    : Gmm2(weights, std::vector<Vec2>(weights.size(), Vec2::Zero()), std::move(covs)) {}

Gmm2::Gmm2(std::vector<double> weights, std::vector<Vec2> means, std::vector<Mat2> covs)
    : weights_(std::move(weights)), means_(std::move(means)), covs_(std::move(covs)) {
  const int k = static_cast<int>(weights_.size());
  KSE_CHECK(means_.size() == weights_.size() && covs_.size() == weights_.size(),
            "weights, means, covs: sizes must agree, got "
                << weights_.size() << ", " << means_.size() << ", " << covs_.size());
  check_weights(
      k, [&](int i) { return weights_[i]; }, "weights");
  for (int i = 0; i < k; ++i) {
    KSE_CHECK(means_[i].allFinite(), "means: must be finite, got means["
                                         << i << "] = (" << means_[i].x() << ", " << means_[i].y()
                                         << ")");
    // The argument's name (a formatted string) is only built for a bad covariance.
    if (!spd2(covs_[i])) check_cov(covs_[i], row_name("covs", i));
    covs_[i] = symmetrized(covs_[i]);
  }
}

Gmm2 Gmm2::from_params(const Eigen::Ref<const Eigen::MatrixXd>& params) {
  KSE_CHECK(params.cols() == 4, "params: must have shape (K, 4) = (w, sigma_x, sigma_y, rho), got ("
                                    << params.rows() << ", " << params.cols() << ")");
  const int k = static_cast<int>(params.rows());
  double row[4];
  detail::check_mixture_rows(
      k,
      [&](int i) {
        for (int j = 0; j < 4; ++j) row[j] = params(i, j);
        return row;
      },
      "params", -1);
  std::vector<double> w(k);
  std::vector<Mat2> covs(k);
  for (int i = 0; i < k; ++i) {
    w[i] = params(i, 0);
    covs[i] = cov_from_row(params(i, 1), params(i, 2), params(i, 3));
  }
  return Gmm2(std::move(w), std::move(covs));
}

Gmm2 Gmm2::from_gaussian(const Gaussian2& g) { return Gmm2({1.0}, {g.mean}, {g.cov}); }

double Gmm2::log_pdf(const Vec2& x) const {
  KSE_CHECK(x.allFinite(), "x: must be finite, got (" << x.x() << ", " << x.y() << ")");
  // log-sum-exp in two passes (no allocation): the largest term, then the sum.
  auto term = [&](int i) {
    const Mat2& c = covs_[i];  // exactly symmetric (the constructor symmetrises)
    const double det = detail::det2_sym(c);
    const double q = mahalanobis2(x - means_[i], c, det);
    return std::log(weights_[i]) - kLog2Pi - 0.5 * std::log(det) - 0.5 * q;
  };
  double tmax = -kInf;
  for (int i = 0; i < size(); ++i)
    if (weights_[i] > 0.0) tmax = std::max(tmax, term(i));
  if (std::isinf(tmax)) return tmax;
  double s = 0.0;
  for (int i = 0; i < size(); ++i)
    if (weights_[i] > 0.0) s += std::exp(term(i) - tmax);
  return tmax + std::log(s);
}

Eigen::VectorXd Gmm2::log_pdf(const Eigen::Ref<const Eigen::MatrixXd>& x) const {
  KSE_CHECK(x.cols() == 2,
            "x: must have shape (N, 2), got (" << x.rows() << ", " << x.cols() << ")");
  KSE_CHECK(x.allFinite(), "x: must be finite");
  const int k = size();
  std::vector<double> lw(k), ldet(k), i00(k), i01(k), i11(k);
  for (int i = 0; i < k; ++i) {
    const Mat2& c = covs_[i];
    const double det = c(0, 0) * c(1, 1) - c(0, 1) * c(1, 0);
    lw[i] = weights_[i] > 0.0 ? std::log(weights_[i]) - kLog2Pi - 0.5 * std::log(det) : -kInf;
    i00[i] = c(1, 1) / det;
    i01[i] = -c(0, 1) / det;
    i11[i] = c(0, 0) / det;
  }
  Eigen::VectorXd out(x.rows());
  std::vector<double> t(k);
  for (Eigen::Index n = 0; n < x.rows(); ++n) {
    double tmax = -kInf;
    for (int i = 0; i < k; ++i) {
      if (std::isinf(lw[i])) {
        t[i] = -kInf;
        continue;
      }
      const double ux = x(n, 0) - means_[i].x(), uy = x(n, 1) - means_[i].y();
      t[i] = lw[i] - 0.5 * detail::safe_quadratic(ux, uy, [&](double a, double b) {
                       return i00[i] * a * a + 2.0 * i01[i] * a * b + i11[i] * b * b;
                     });
      tmax = std::max(tmax, t[i]);
    }
    if (std::isinf(tmax)) {  // every component's density underflows: log p = -inf
      out(n) = tmax;
      continue;
    }
    double s = 0.0;
    for (int i = 0; i < k; ++i) s += std::exp(t[i] - tmax);
    out(n) = tmax + std::log(s);
  }
  return out;
}

Eigen::MatrixXd Gmm2::sample(int n, std::uint64_t seed) const {
  KSE_CHECK(n >= 0, "n: must be >= 0, got " << n);
  // mt19937_64 is fully specified by the standard; the uniform and normal draws below are
  // written out (53-bit uniforms, Box-Muller) so the stream does not depend on the library.
  std::mt19937_64 gen(seed);
  auto uniform = [&]() { return static_cast<double>(gen() >> 11) * 0x1.0p-53; };  // [0, 1)
  const int k = size();
  std::vector<Mat2> chol(k);
  for (int i = 0; i < k; ++i) chol[i] = covs_[i].llt().matrixL();
  std::vector<double> cum(k);
  double acc = 0.0;
  for (int i = 0; i < k; ++i) cum[i] = (acc += weights_[i]);
  Eigen::MatrixXd out(n, 2);
  for (int r = 0; r < n; ++r) {
    const double u = uniform() * acc;
    int c = 0;
    while (c < k - 1 && (u >= cum[c] || weights_[c] == 0.0)) ++c;
    const double u1 = 1.0 - uniform();  // (0, 1]
    const double u2 = uniform();
    const double rad = std::sqrt(-2.0 * std::log(u1));
    const Vec2 z(rad * std::cos(2.0 * kPi * u2), rad * std::sin(2.0 * kPi * u2));
    out.row(r) = (means_[c] + chol[c] * z).transpose();
  }
  return out;
}

Gaussian2 Gmm2::condense() const {
  Gaussian2 g;
  g.mean.setZero();
  for (int i = 0; i < size(); ++i) g.mean += weights_[i] * means_[i];  // eq. (8) generalised
  g.cov.setZero();
  for (int i = 0; i < size(); ++i) {
    const Vec2 dm = means_[i] - g.mean;
    g.cov += weights_[i] * (covs_[i] + dm * dm.transpose());  // eq. (9) when dm = 0
  }
  g.cov = symmetrized(g.cov);
  return g;
}

Gmm2 Gmm2::transformed(const Mat2& R) const {
  KSE_CHECK(R.allFinite(), "R: must be finite");
  KSE_CHECK(R.determinant() != 0.0, "R: must be invertible, got determinant 0");
  std::vector<Vec2> m(size());
  std::vector<Mat2> c(size());
  for (int i = 0; i < size(); ++i) {
    m[i] = R * means_[i];
    c[i] = symmetrized(R * covs_[i] * R.transpose());
  }
  return Gmm2(weights_, std::move(m), std::move(c));
}

Gmm2 Gmm2::car_to_inertial(double heading) const { return transformed(inertial_from_car(heading)); }

Gmm2 Gmm2::shifted(const Vec2& offset) const {
  KSE_CHECK(offset.allFinite(), "offset: must be finite");
  std::vector<Vec2> m(means_);
  for (auto& mi : m) mi += offset;
  return Gmm2(weights_, std::move(m), covs_);
}

Gmm1 Gmm2::marginal(const Vec2& d) const {
  KSE_CHECK(d.allFinite(), "d: must be finite");
  const double norm = d.norm();
  KSE_CHECK(std::abs(norm - 1.0) <= 1e-9,
            "d: must be a unit vector (|d| = 1 within 1e-9), got |d| = " << norm);
  Vec2 mu_bar = Vec2::Zero();
  for (int i = 0; i < size(); ++i) mu_bar += weights_[i] * means_[i];
  std::vector<double> m(size()), s(size());
  for (int i = 0; i < size(); ++i) {
    m[i] = d.dot(means_[i] - mu_bar);  // eq. (13)
    s[i] = std::sqrt(d.dot(covs_[i] * d));
  }
  return Gmm1(weights_, std::move(m), std::move(s));
}

Mat2 inertial_from_car(double heading) {
  KSE_CHECK(std::isfinite(heading), "heading: must be finite, got " << heading);
  return detail::rotation_inertial_from_car(heading);
}

// ---- probability levels -------------------------------------------------------------------------

double probability_level(const Gaussian2& g, const Vec2& e) {
  KSE_CHECK(g.mean.allFinite(), "g.mean: must be finite");
  check_cov(g.cov, "g.cov");
  KSE_CHECK(e.allFinite(), "e: must be finite, got (" << e.x() << ", " << e.y() << ")");
  const Vec2 u = e - g.mean;
  const double d2 = mahalanobis2(u, symmetrized(g.cov));
  return -std::expm1(-0.5 * d2);  // chi2_2 cdf
}

double probability_level(const Gmm2& g, const Vec2& e) {
  KSE_CHECK(e.allFinite(), "e: must be finite, got (" << e.x() << ", " << e.y() << ")");
  Vec2 mu_bar = Vec2::Zero();
  for (int i = 0; i < g.size(); ++i) mu_bar += g.weights()[i] * g.means()[i];
  const Vec2 u = e - mu_bar;
  const double r = detail::safe_norm(u);
  if (r == 0.0) return 0.0;
  if (std::isinf(r)) return 1.0;  // farther than any finite region
  const Gmm1 pd = g.marginal(u / r);
  // 1 - 2 sf(r) = sum_k w_k erf((r - m_k) / (s_k sqrt 2)): no cancellation for small r.
  double level = 0.0;
  for (int i = 0; i < pd.size(); ++i)
    level += pd.weights()[i] * std::erf((r - pd.means()[i]) / pd.sigmas()[i] * kSqrt1_2);
  return std::clamp(level, 0.0, 1.0);
}

}  // namespace kse
