// SPDX-License-Identifier: Apache-2.0
#pragma once
// Inputs shared by the semantics and D_kpm bindings: float32 keypoints and uint8 label maps.
#include <opencv2/core.hpp>

#include "common.h"
#include "kse/semantics.h"

namespace kse::py {

using F32 = py::array_t<float, py::array::c_style | py::array::forcecast>;
using U8 = py::array_t<std::uint8_t, py::array::c_style>;

inline Keypoints to_keypoints(const F32& a, const char* name) {
  KSE_CHECK(a.ndim() == 2 && a.shape(1) == 2,
            name << " must have shape (n, 2), got ndim " << a.ndim());
  Keypoints k(a.shape(0), 2);
  std::copy(a.data(), a.data() + a.size(), k.data());
  return k;
}

inline cv::Mat to_mat(const U8& a, const char* name) {
  KSE_CHECK(a.ndim() == 2, name << " must be a 2-D (H, W) uint8 array, got ndim " << a.ndim());
  // Wraps the numpy buffer (no copy); the Mat never outlives the call.
  return cv::Mat(static_cast<int>(a.shape(0)), static_cast<int>(a.shape(1)), CV_8UC1,
                 const_cast<std::uint8_t*>(a.data()));
}

}  // namespace kse::py
