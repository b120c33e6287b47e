// SPDX-License-Identifier: Apache-2.0
// Bindings of kse/semantics.h: the Cityscapes class table and the semantic keypoint lookup.
#include "kse/semantics.h"

#include <array>
#include <sstream>
#include <string>

#include "common.h"
#include "image_arrays.h"

namespace kse::py {

void bind_semantics(py::module_& m) {
  m.attr("NUM_CLASSES") = kNumClasses;
  m.attr("UNKNOWN_CLASS") = int(kUnknownClass);
  m.attr("NUM_CLASS_ENCODINGS") = kNumClassEncodings;
  m.attr("CLASS_TABLE_VERSION") = kClassTableVersion;

  py::class_<SemanticClass>(m, "SemanticClass", "One Cityscapes class: trainId, name, colour.")
      .def_readonly("train_id", &SemanticClass::train_id)
      .def_readonly("name", &SemanticClass::name)
      .def_property_readonly(
          "color",
          [](const SemanticClass& c) { return py::make_tuple(c.color[0], c.color[1], c.color[2]); })
      .def_readonly("dynamic", &SemanticClass::dynamic)
      .def("__repr__", [](const SemanticClass& c) {
        std::ostringstream os;
        os << "SemanticClass(train_id=" << c.train_id << ", name='" << c.name << "', color=("
           << int(c.color[0]) << ", " << int(c.color[1]) << ", " << int(c.color[2])
           << "), dynamic=" << (c.dynamic ? "True" : "False") << ")";
        return os.str();
      });
  m.def("cityscapes_classes", &cityscapes_classes,
        "The 19 Cityscapes classes (trainIds 0..18) in order; 255 is unknown.");
  m.def(
      "is_dynamic_class",
      [](const py::object& label) {
        return is_dynamic_class(
            static_cast<int>(int_arg(label, "label", -(1LL << 31), (1LL << 31) - 1)));
      },
      py::arg("label"), "True for the dynamic classes, trainIds 11..18.");
  m.def(
      "class_encoding_index",
      [](const py::object& label) {
        return class_encoding_index(
            static_cast<int>(int_arg(label, "label", -(1LL << 31), (1LL << 31) - 1)));
      },
      py::arg("label"), "Index into the encoding table se[]: 0..18 -> itself, 255 -> 19.");

  py::class_<LookupOptions>(m, "LookupOptions", "Options of the semantic lookup.")
      .def(py::init([](const py::object& window) {
             return LookupOptions{static_cast<int>(int_arg(window, "window", 1, 1'000'001))};
           }),
           py::kw_only(), py::arg("window") = 1)
      .def_readwrite("window", &LookupOptions::window)
      .def("__repr__", [](const LookupOptions& o) {
        return "LookupOptions(window=" + std::to_string(o.window) + ")";
      });

  m.def(
      "lookup_classes",
      [](const U8& labels, const F32& keypoints, std::array<int, 2> image_size,
         const LookupOptions& lookup) {
        const cv::Mat mat = to_mat(labels, "labels");
        const Keypoints k = to_keypoints(keypoints, "keypoints");
        const auto c = lookup_classes(mat, k, image_size[0], image_size[1], lookup);
        py::array_t<std::uint8_t> out(static_cast<py::ssize_t>(c.size()));
        std::copy(c.begin(), c.end(), out.mutable_data());
        return out;
      },
      py::arg("labels"), py::arg("keypoints"), py::arg("image_size"),
      py::arg("lookup") = LookupOptions{},
      "Class (uint8 trainId, 255 unknown) of each keypoint (n, 2) in an image of size (W, H).");
}

}  // namespace kse::py
