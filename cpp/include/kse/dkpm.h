// SPDX-License-Identifier: Apache-2.0
#pragma once
/// D_kpm (eq. 2): the keypoint-match matrix KSE-Net reads. One row per match,
/// [xq, yq, xr, yr, ms, class_q, class_r], sorted by match score descending (stable: equal scores
/// keep their input order), cropped or zero-padded to Len rows, with a validity mask.
///
/// Normalisation: pixel coordinates (docs/design.md: x in [0, W-1], y in [0, H-1]) become x / (W-1)
/// and y / (H-1), in [0, 1], with each image's own size; scores stay in [0, 1]; classes stay
/// trainIds (0..18, 255 unknown) stored as floats, so that the table se[] lives in the model.

#include <Eigen/Core>
#include <cstdint>
#include <opencv2/core.hpp>
#include <vector>

#include "kse/semantics.h"

namespace kse {

/// Number of columns of a D_kpm row.
inline constexpr int kDkpmCols = 7;
/// Default number of rows (Len).
inline constexpr int kDefaultDkpmLen = 256;

using DkpmRows = Eigen::Matrix<float, Eigen::Dynamic, kDkpmCols, Eigen::RowMajor>;

/// Image size in pixels.
struct ImageSize {
  int width = 0;
  int height = 0;
};

/// One D_kpm: rows (Len, 7), mask (Len,) with mask[i] = 1 for the min(n, Len) real rows, and
/// n_kpm = n, the number of matches before cropping.
struct Dkpm {
  DkpmRows rows;
  Eigen::Matrix<std::uint8_t, Eigen::Dynamic, 1> mask;
  int n_kpm = 0;
};

/// D_kpm from keypoints (n, 2) in pixels of both images, scores (n,) and the classes (n,) of
/// both keypoints. Throws InvalidArgument for scores outside [0, 1] or NaN, keypoints outside an
/// image, classes not in 0..18 / 255, mismatched lengths, an image smaller than 2 x 2, len <= 0.
[[nodiscard]] Dkpm build_dkpm(const Eigen::Ref<const Keypoints>& kp_q,
                              const Eigen::Ref<const Keypoints>& kp_r,
                              const Eigen::Ref<const Eigen::VectorXf>& scores, ImageSize size_q,
                              ImageSize size_r, const std::vector<std::uint8_t>& class_q,
                              const std::vector<std::uint8_t>& class_r, int len);

/// D_kpm with the classes looked up in the two label maps (lookup_classes with `lookup`).
[[nodiscard]] Dkpm build_dkpm(const Eigen::Ref<const Keypoints>& kp_q,
                              const Eigen::Ref<const Keypoints>& kp_r,
                              const Eigen::Ref<const Eigen::VectorXf>& scores, ImageSize size_q,
                              ImageSize size_r, const cv::Mat& labels_q, const cv::Mat& labels_r,
                              int len, const LookupOptions& lookup = {});

/// B pairs of matches in the CSR layout of kse.io.dataset: pair b owns rows
/// [offsets[b], offsets[b+1]) of the concatenated arrays. Sizes are per pair (B entries each).
struct MatchesCsr {
  const std::int64_t* offsets = nullptr;  ///< (B+1,), non-decreasing, 0 <= o[0], o[B] <= m
  std::int64_t num_pairs = 0;             ///< B
  std::int64_t num_matches = 0;           ///< m, the length of the concatenated arrays
  const float* kp_q = nullptr;            ///< (m, 2) row-major
  const float* kp_r = nullptr;            ///< (m, 2) row-major
  const float* scores = nullptr;          ///< (m,)
  const std::uint8_t* class_q = nullptr;  ///< (m,)
  const std::uint8_t* class_r = nullptr;  ///< (m,)
  const ImageSize* size_q = nullptr;      ///< (B,)
  const ImageSize* size_r = nullptr;      ///< (B,)
};

/// Builds B D_kpm straight into caller-owned buffers: rows (B, Len, 7) float32, mask (B, Len)
/// uint8, n_kpm (B,) int64. Throws InvalidArgument naming the pair and the match (the buffers
/// then hold unspecified content). Thread-safe (no shared state), so callers may release the GIL.
void build_dkpm_batch(const MatchesCsr& matches, int len, float* rows_out, std::uint8_t* mask_out,
                      std::int64_t* n_kpm_out);

}  // namespace kse
