// SPDX-License-Identifier: Apache-2.0
#pragma once
// Private to the mixture sources gmm.cc, gmm_dist.cc, gmm_gate.cc and gmm_batch.cc (not
// installed): their constants, the validation of a weight vector, the normal upper tail, the
// symmetrised 2x2 matrix and the name of one row of an argument ("covs[3]").

#include <cmath>
#include <limits>
#include <sstream>
#include <string>

#include "kse/errors.h"
#include "kse/gmm.h"

namespace kse::detail::gmm {

inline constexpr double kInf = std::numeric_limits<double>::infinity();
inline constexpr double kSqrt1_2 = 0.70710678118654752440;  // 1/sqrt(2)
inline constexpr double kSqrt2Pi = 2.50662827463100050242;  // sqrt(2 pi)
inline constexpr double kLog2Pi = 1.83787706640934548356;   // ln(2 pi)

// Validates a weight vector given as a pointer + stride; `what` prefixes the message.
template <typename Get>
void check_weights(int k, Get w, const std::string& what) {
  KSE_CHECK(k >= 1, what << ": need at least one component, got " << k);
  double sum = 0.0;
  for (int i = 0; i < k; ++i) {
    const double wi = w(i);
    KSE_CHECK(std::isfinite(wi), what << ": weights must be finite, got w[" << i << "] = " << wi);
    KSE_CHECK(wi >= 0.0, what << ": weights must be >= 0, got w[" << i << "] = " << wi);
    sum += wi;
  }
  KSE_CHECK(std::abs(sum - 1.0) <= kWeightSumTol,
            what << ": weights must sum to 1 (within " << kWeightSumTol << "), got " << sum);
}

// Upper tail Q(z) = P(Z > z) of the standard normal, accurate far into the tail.
inline double norm_sf(double z) { return 0.5 * std::erfc(z * kSqrt1_2); }

inline Mat2 symmetrized(const Mat2& c) {
  Mat2 s = c;
  s(0, 1) = s(1, 0) = 0.5 * (c(0, 1) + c(1, 0));
  return s;
}

inline std::string row_name(const char* arg, Eigen::Index i) {
  std::ostringstream os;
  os << arg << "[" << i << "]";
  return os.str();
}

}  // namespace kse::detail::gmm
