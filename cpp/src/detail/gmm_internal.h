// SPDX-License-Identifier: Apache-2.0
#pragma once
/// Internal helpers shared by the batched mixture calls of gmm.cc and hpd.cc (not part of the
/// stable API): validation of covariances, of KSE-Net rows `params` (N, 4K) and of point arrays
/// (N, 2).

#include <string>

#include "kse/gmm.h"

namespace kse::detail {

/// Throws InvalidArgument naming `what` unless c is finite, symmetric and positive definite.
void check_covariance(const Mat2& c, const std::string& what);

/// Checks params is (N, 4K) with K >= 1; returns K.
[[nodiscard]] int check_params_shape(const Eigen::Ref<const RowMatrixXd>& params);
/// Checks x is (n, 2) and finite; errors name `name` and the row ("errors[3]: ...").
void check_points(const Eigen::Ref<const RowMatrixXd>& x, Eigen::Index n, const char* name);
/// Validates every row like Gmm2::from_params; errors name the row ("params[i]: ...").
void check_all_params(const Eigen::Ref<const RowMatrixXd>& params, int k);

}  // namespace kse::detail
