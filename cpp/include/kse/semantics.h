// SPDX-License-Identifier: Apache-2.0
#pragma once
/// The Cityscapes class table (trainIds 0..18, 255 = unknown) shared by the C++ core and Python,
/// and the semantic lookup of keypoints in a label map (nearest pixel or a majority vote).
///
/// Pixel convention (docs/design.md): x right, y down, origin at the centre of the top-left pixel,
/// x in [0, W-1], y in [0, H-1]. A label map is a cv::Mat of type CV_8UC1 holding trainIds.

#include <Eigen/Core>
#include <array>
#include <cstdint>
#include <opencv2/core.hpp>
#include <string>
#include <vector>

namespace kse {

/// Number of known classes (trainIds 0..18) and the "unknown / ignore" label.
inline constexpr int kNumClasses = 19;
inline constexpr std::uint8_t kUnknownClass = 255;
/// Size of the learnable encoding table se[] of KSE-Net: 19 classes + unknown.
inline constexpr int kNumClassEncodings = kNumClasses + 1;
/// Version tag of the class table; stored in datasets and exported models.
inline constexpr const char* kClassTableVersion = "cityscapes-19";

/// One row of the class table: trainId, name, RGB colour, dynamic flag (trainIds 11..18).
struct SemanticClass {
  int train_id = 0;
  std::string name;
  std::array<std::uint8_t, 3> color{};
  bool dynamic = false;
};

/// The 19 Cityscapes classes in trainId order.
[[nodiscard]] const std::vector<SemanticClass>& cityscapes_classes();
/// True for 0..18 and 255.
[[nodiscard]] constexpr bool is_valid_label(int label) {
  return (label >= 0 && label < kNumClasses) || label == kUnknownClass;
}
/// True for the dynamic classes (person .. bicycle, trainIds 11..18); false for 255.
[[nodiscard]] constexpr bool is_dynamic_class(int label) { return label >= 11 && label <= 18; }
/// Index into se[]: trainId 0..18 -> itself, 255 -> 19. Throws InvalidArgument otherwise.
[[nodiscard]] int class_encoding_index(int label);

/// Keypoints (n, 2) in pixels, one (x, y) per row.
using Keypoints = Eigen::Matrix<float, Eigen::Dynamic, 2, Eigen::RowMajor>;

/// Options of the semantic lookup.
struct LookupOptions {
  /// 1: the nearest pixel. An odd w >= 3: majority vote over the w x w window (clipped to the
  /// map) among known classes; ties go to the centre pixel's class if tied, else to the smallest
  /// trainId; 255 only when the window holds no known class.
  int window = 1;
};

/// Class of each keypoint (n, 2) given in pixels of an image of size (image_w, image_h). The
/// label map may have another resolution: a keypoint maps to u = x (Wl-1)/(W-1), v likewise, and
/// the nearest pixel is (floor(u + 0.5), floor(v + 0.5)). Throws InvalidArgument for a keypoint
/// outside [0, W-1] x [0, H-1], a map that is not CV_8UC1, or a label not in 0..18 / 255.
[[nodiscard]] std::vector<std::uint8_t> lookup_classes(const cv::Mat& labels,
                                                       const Eigen::Ref<const Keypoints>& keypoints,
                                                       int image_w, int image_h,
                                                       const LookupOptions& options = {});

/// Throws InvalidArgument (naming `name`) unless every value of the CV_8UC1 map is 0..18 or 255.
void check_label_map(const cv::Mat& labels, const char* name);

}  // namespace kse
