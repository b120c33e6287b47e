// SPDX-License-Identifier: Apache-2.0
// Bindings of kse/dkpm.h: the D_kpm builders (one pair, a labelled pair, a CSR batch).
#include "kse/dkpm.h"

#include <sstream>

#include "common.h"
#include "image_arrays.h"
#include "kse/errors.h"

namespace kse::py {
namespace {

using I64 = py::array_t<std::int64_t, py::array::c_style | py::array::forcecast>;
using I32 = py::array_t<std::int32_t, py::array::c_style | py::array::forcecast>;

const float* check_1d(const F32& a, py::ssize_t n, const char* name) {
  KSE_CHECK(a.ndim() == 1 && a.shape(0) == n, name << " must have shape (" << n << ",), got ndim "
                                                   << a.ndim() << " size " << a.size());
  return a.data();
}

const std::uint8_t* check_u8(const U8& a, py::ssize_t n, const char* name) {
  KSE_CHECK(a.ndim() == 1 && a.shape(0) == n, name << " must have shape (" << n << ",), got ndim "
                                                   << a.ndim() << " size " << a.size());
  return a.data();
}

ImageSize to_size(const std::array<int, 2>& wh) { return ImageSize{wh[0], wh[1]}; }

std::vector<ImageSize> sizes_for(const I32& a, py::ssize_t b, const char* name) {
  std::vector<ImageSize> out(static_cast<std::size_t>(b));
  if (a.ndim() == 1) {
    KSE_CHECK(a.shape(0) == 2, name << " must have shape (2,) or (B, 2)");
    for (auto& s : out) s = ImageSize{a.data()[0], a.data()[1]};
  } else {
    KSE_CHECK(a.ndim() == 2 && a.shape(0) == b && a.shape(1) == 2,
              name << " must have shape (2,) or (" << b << ", 2)");
    for (py::ssize_t i = 0; i < b; ++i) out[i] = ImageSize{a.data()[2 * i], a.data()[2 * i + 1]};
  }
  return out;
}

py::tuple dkpm_tuple(Dkpm&& d) {
  const int len = static_cast<int>(d.rows.rows());
  py::array_t<float> rows({len, kDkpmCols});
  std::copy(d.rows.data(), d.rows.data() + d.rows.size(), rows.mutable_data());
  py::array_t<bool> mask(len);
  for (int i = 0; i < len; ++i) mask.mutable_data()[i] = d.mask[i] != 0;
  return py::make_tuple(rows, mask, d.n_kpm);
}

}  // namespace

void bind_dkpm(py::module_& m) {
  m.attr("DKPM_COLUMNS") = py::make_tuple("xq", "yq", "xr", "yr", "ms", "class_q", "class_r");
  m.attr("DEFAULT_DKPM_LEN") = kDefaultDkpmLen;

  m.def(
      "_build_dkpm_classes",
      [](const F32& kp_q, const F32& kp_r, const F32& scores, std::array<int, 2> size_q,
         std::array<int, 2> size_r, const U8& class_q, const U8& class_r, int len) {
        const Keypoints q = to_keypoints(kp_q, "kp_q"), r = to_keypoints(kp_r, "kp_r");
        const py::ssize_t n = q.rows();
        const float* s = check_1d(scores, n, "scores");
        const std::uint8_t* cq = check_u8(class_q, n, "class_q");
        const std::uint8_t* cr = check_u8(class_r, n, "class_r");
        return dkpm_tuple(build_dkpm(q, r, Eigen::Map<const Eigen::VectorXf>(s, n), to_size(size_q),
                                     to_size(size_r), std::vector<std::uint8_t>(cq, cq + n),
                                     std::vector<std::uint8_t>(cr, cr + n), len));
      },
      py::arg("kp_q"), py::arg("kp_r"), py::arg("scores"), py::arg("image_size_q"),
      py::arg("image_size_r"), py::arg("class_q"), py::arg("class_r"), py::arg("len"));

  m.def(
      "_build_dkpm_labels",
      [](const F32& kp_q, const F32& kp_r, const F32& scores, std::array<int, 2> size_q,
         std::array<int, 2> size_r, const U8& labels_q, const U8& labels_r, int len,
         const LookupOptions& lookup) {
        const Keypoints q = to_keypoints(kp_q, "kp_q"), r = to_keypoints(kp_r, "kp_r");
        const py::ssize_t n = q.rows();
        const float* s = check_1d(scores, n, "scores");
        return dkpm_tuple(build_dkpm(q, r, Eigen::Map<const Eigen::VectorXf>(s, n), to_size(size_q),
                                     to_size(size_r), to_mat(labels_q, "labels_q"),
                                     to_mat(labels_r, "labels_r"), len, lookup));
      },
      py::arg("kp_q"), py::arg("kp_r"), py::arg("scores"), py::arg("image_size_q"),
      py::arg("image_size_r"), py::arg("labels_q"), py::arg("labels_r"), py::arg("len"),
      py::arg("lookup"));

  m.def(
      "_build_dkpm_batch",
      [](const I64& offsets, const F32& kp_q, const F32& kp_r, const F32& scores, const U8& class_q,
         const U8& class_r, const I32& size_q, const I32& size_r, int len) {
        KSE_CHECK(offsets.ndim() == 1 && offsets.shape(0) >= 1,
                  "match_offsets must have shape (B+1,) with B >= 0");
        const py::ssize_t b = offsets.shape(0) - 1;
        KSE_CHECK(kp_q.ndim() == 2 && kp_q.shape(1) == 2, "kp_q must have shape (m, 2)");
        const py::ssize_t m_rows = kp_q.shape(0);
        KSE_CHECK(kp_r.ndim() == 2 && kp_r.shape(0) == m_rows && kp_r.shape(1) == 2,
                  "kp_r must have shape (" << m_rows << ", 2)");
        MatchesCsr csr;
        csr.offsets = offsets.data();
        csr.num_pairs = b;
        csr.num_matches = m_rows;
        csr.kp_q = kp_q.data();
        csr.kp_r = kp_r.data();
        csr.scores = check_1d(scores, m_rows, "scores");
        csr.class_q = check_u8(class_q, m_rows, "class_q");
        csr.class_r = check_u8(class_r, m_rows, "class_r");
        const auto sq = sizes_for(size_q, b, "image_size_q");
        const auto sr = sizes_for(size_r, b, "image_size_r");
        csr.size_q = sq.data();
        csr.size_r = sr.data();
        KSE_CHECK(len > 0, "len must be > 0, got " << len);
        py::array_t<float> rows({b, static_cast<py::ssize_t>(len), py::ssize_t{kDkpmCols}});
        py::array_t<bool> mask({b, static_cast<py::ssize_t>(len)});
        py::array_t<std::int64_t> n_kpm(b);
        float* rp = rows.mutable_data();
        auto* mp = reinterpret_cast<std::uint8_t*>(mask.mutable_data());
        std::int64_t* np_ = n_kpm.mutable_data();
        {
          py::gil_scoped_release release;
          build_dkpm_batch(csr, len, rp, mp, np_);
        }
        return py::make_tuple(rows, mask, n_kpm);
      },
      py::arg("match_offsets"), py::arg("kp_q"), py::arg("kp_r"), py::arg("scores"),
      py::arg("class_q"), py::arg("class_r"), py::arg("image_size_q"), py::arg("image_size_r"),
      py::arg("len"));
}

}  // namespace kse::py
