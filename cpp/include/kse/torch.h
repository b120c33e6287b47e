// SPDX-License-Identifier: Apache-2.0
#pragma once
/// TorchScript inference of KSE-Net (optional component kse::torch, built with
/// -DKSE_WITH_TORCH=ON against the torch wheel's libtorch). Loads the file written by
/// `kse export` and maps a D_kpm from the C++ builder to the car-frame mixture Gmm2 (eqs. 3-4).
/// libtorch stays out of this header (pimpl), so including it needs no torch headers.

#include <Eigen/Core>
#include <cstdint>
#include <memory>
#include <string>
#include <vector>

#include "kse/dkpm.h"
#include "kse/gmm.h"

namespace kse {

/// A KSE-Net exported to TorchScript by `kse export` (float32, eval mode).
class KseNetModel {
 public:
  /// Loads `path` onto `device`: "cpu" (the default), "cuda" or "cuda:N" (where libtorch sees
  /// that CUDA device), or "auto" (cuda when available, else cpu), as kse.net.device in Python.
  /// Throws InvalidArgument if the file is missing, corrupt, or not a kse-net export (no
  /// kse_meta.json inside, or no k / len attributes), or for an unknown or absent device.
  /// Inputs are moved to the device and the outputs back; results agree with the CPU within
  /// float tolerance.
  explicit KseNetModel(const std::string& path, const std::string& device = "cpu");
  ~KseNetModel();
  KseNetModel(KseNetModel&&) noexcept;
  KseNetModel& operator=(KseNetModel&&) noexcept;

  /// Number of mixture components K and the D_kpm length Len the model expects.
  [[nodiscard]] int k() const;
  [[nodiscard]] int len() const;
  /// The JSON metadata stored in the file (K, Len, normalisation, class table, kse version).
  [[nodiscard]] const std::string& metadata_json() const;
  /// The device the model runs on, as libtorch spells it ("cpu", "cuda:0").
  [[nodiscard]] std::string device() const;

  /// Mixture rows (K, 4) = (w, sigma_x, sigma_y, rho) for one D_kpm of Len rows.
  [[nodiscard]] Eigen::MatrixXd predict_params(const Dkpm& dkpm) const;
  /// Mixture rows for B D_kpm laid out as build_dkpm_batch writes them: rows (B, Len, 7),
  /// mask (B, Len). Returns (B * K, 4), pair b in rows [b K, (b + 1) K).
  [[nodiscard]] Eigen::MatrixXd predict_params_batch(const float* rows, const std::uint8_t* mask,
                                                     std::int64_t batch) const;
  /// The car-frame mixture of one D_kpm: Gmm2::from_params(predict_params(dkpm)).
  [[nodiscard]] Gmm2 predict(const Dkpm& dkpm) const;

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

}  // namespace kse
