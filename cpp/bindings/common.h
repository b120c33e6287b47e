// SPDX-License-Identifier: Apache-2.0
#pragma once
// Shared declarations of the binding files: one bind_<header>() per public header (module.cc
// calls them), the one checked input conversion (array_arg / fixed_arg) and the output helpers.
// Inputs arrive as py::object and are checked here, so that bad input is a ValueError naming
// the argument and the rule (pybind11's own Eigen casters would raise TypeError during overload
// resolution); outputs are Eigen types returned through pybind11/eigen.h.
#include <pybind11/eigen.h>
#include <pybind11/numpy.h>
#include <pybind11/pybind11.h>
#include <pybind11/stl.h>

#include <cmath>
#include <cstdint>
#include <sstream>
#include <string>
#include <vector>

#include "kse/errors.h"
#include "kse/gmm.h"

namespace kse::py {
namespace py = pybind11;

/// A C-contiguous float64 view of what Python passed (converted when needed).
using Array = py::array_t<double, py::array::c_style | py::array::forcecast>;

/// "(3, 4)" / "(5,)": an array's shape for error messages.
inline std::string shape_str(const Array& a) {
  std::ostringstream os;
  os << "(";
  for (py::ssize_t i = 0; i < a.ndim(); ++i) os << (i ? ", " : "") << a.shape(i);
  os << (a.ndim() == 1 ? ",)" : ")");
  return os.str();
}

/// Any array-like as a C-contiguous float64 array; non-numeric input is a ValueError naming it.
inline Array as_array(const py::handle& h, const char* name) {
  Array a = Array::ensure(h);
  KSE_CHECK(a, name << ": must be an array of numbers");
  return a;
}

/// ValueError "<name>: must be finite, got <x> at flat index i" unless every element is finite.
inline void check_finite(const Array& a, const char* name) {
  const double* p = a.data();
  for (py::ssize_t i = 0; i < a.size(); ++i)
    KSE_CHECK(std::isfinite(p[i]),
              name << ": must be finite, got " << p[i] << " at flat index " << i);
}

/// A row-major (rows, cols) view of a checked array's data (no copy).
inline Eigen::Map<const RowMatrixXd> rows_view(const Array& a, Eigen::Index rows,
                                               Eigen::Index cols) {
  return Eigen::Map<const RowMatrixXd>(a.data(), rows, cols);
}

/// A Python integer (or anything with __index__, not bool) in [lo, hi]; out of range or not an
/// integer is a ValueError naming the argument (pybind11's int casters raise TypeError or
/// OverflowError instead).
inline long long int_arg(const py::handle& h, const char* name, long long lo, long long hi) {
  KSE_CHECK(!py::isinstance<py::bool_>(h) && PyIndex_Check(h.ptr()),
            name << ": must be an integer, got " << std::string(py::repr(h)));
  const py::int_ i = py::reinterpret_steal<py::int_>(PyNumber_Index(h.ptr()));
  int overflow = 0;
  const long long v = PyLong_AsLongLongAndOverflow(i.ptr(), &overflow);
  KSE_CHECK(overflow == 0 && v >= lo && v <= hi, name << ": must be an integer in [" << lo << ", "
                                                      << hi << "], got "
                                                      << std::string(py::repr(h)));
  return v;
}

/// A seed: any integer in [0, 2^64 - 1].
inline std::uint64_t seed_arg(const py::handle& h, const char* name) {
  KSE_CHECK(!py::isinstance<py::bool_>(h) && PyIndex_Check(h.ptr()),
            name << ": must be an integer, got " << std::string(py::repr(h)));
  const py::int_ i = py::reinterpret_steal<py::int_>(PyNumber_Index(h.ptr()));
  const bool negative = PyObject_RichCompareBool(i.ptr(), py::int_(0).ptr(), Py_LT) == 1;
  const unsigned long long v = negative ? 0ULL : PyLong_AsUnsignedLongLong(i.ptr());
  const bool bad = negative || (v == static_cast<unsigned long long>(-1) && PyErr_Occurred());
  if (bad) PyErr_Clear();
  KSE_CHECK(!bad,
            name << ": must be an integer in [0, 2**64 - 1], got " << std::string(py::repr(h)));
  return v;
}

/// The generic checked input: a finite array of shape (R,) (C = 1) or (R, C), copied into the
/// fixed-size Eigen type; otherwise ValueError naming the argument and the rule.
template <int R, int C = 1>
Eigen::Matrix<double, R, C> fixed_arg(const py::handle& h, const char* name) {
  const Array a = as_array(h, name);
  if constexpr (C == 1) {
    KSE_CHECK(a.ndim() == 1 && a.shape(0) == R,
              name << ": must have shape (" << R << ",), got " << shape_str(a));
  } else {
    KSE_CHECK(a.ndim() == 2 && a.shape(0) == R && a.shape(1) == C,
              name << ": must have shape (" << R << ", " << C << "), got " << shape_str(a));
  }
  check_finite(a, name);
  using RowFixed = Eigen::Matrix<double, R, C, (C == 1 ? Eigen::ColMajor : Eigen::RowMajor)>;
  return Eigen::Map<const RowFixed>(a.data());
}

/// A 1-D array of numbers (K,) as a std::vector (values unchecked: the callee checks them).
inline std::vector<double> vector_arg(const py::handle& h, const char* name) {
  const Array a = as_array(h, name);
  KSE_CHECK(a.ndim() == 1, name << ": must have shape (K,), got " << shape_str(a));
  return std::vector<double>(a.data(), a.data() + a.size());
}

/// A numpy array (C order, float64) of an Eigen matrix or vector, through pybind11's caster.
template <class Derived>
py::object to_numpy(const Eigen::MatrixBase<Derived>& m) {
  using Scalar = typename Derived::Scalar;
  if constexpr (Derived::ColsAtCompileTime == 1) {
    return py::cast(Eigen::Matrix<Scalar, Eigen::Dynamic, 1>(m));
  } else {
    return py::cast(Eigen::Matrix<Scalar, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>(m));
  }
}

/// A std::vector<double> as a 1-D float64 array.
inline py::object to_numpy(const std::vector<double>& v) {
  return to_numpy(Eigen::Map<const Eigen::VectorXd>(v.data(), static_cast<Eigen::Index>(v.size())));
}

/// A row-major matrix's data as an array of the given shape (same number of elements).
inline py::object reshaped(const RowMatrixXd& m, const std::vector<py::ssize_t>& shape) {
  return to_numpy(m).attr("reshape")(py::tuple(py::cast(shape)));
}

/// Flags (0 / 1 bytes) as a 1-D bool array.
inline py::object flags_to_numpy(const std::vector<std::uint8_t>& f) {
  using Bytes = Eigen::Matrix<std::uint8_t, Eigen::Dynamic, 1>;
  const Eigen::Map<const Bytes> b(f.data(), static_cast<Eigen::Index>(f.size()));
  return to_numpy(b.cast<bool>());
}

/// n fixed-size matrices (R, C) (or vectors, C = 1) stacked into one array (n, R, C) / (n, R).
template <int R, int C>
py::object stack_numpy(const std::vector<Eigen::Matrix<double, R, C>>& ms) {
  const auto n = static_cast<Eigen::Index>(ms.size());
  RowMatrixXd flat(n, R * C);
  for (Eigen::Index i = 0; i < n; ++i)
    Eigen::Map<Eigen::Matrix<double, R, C, (C == 1 ? Eigen::ColMajor : Eigen::RowMajor)>>(
        flat.row(i).data()) = ms[static_cast<std::size_t>(i)];
  py::object out = to_numpy(flat);
  if constexpr (C == 1) return out.attr("reshape")(n, R);
  return out.attr("reshape")(n, R, C);
}

/// "a.b" (or "b" when prefix is empty): the key path that an options error names.
inline std::string join_path(const std::string& prefix, const std::string& key) {
  return prefix.empty() ? key : prefix + "." + key;
}

void bind_version(py::module_& m);
void bind_errors(py::module_& m);
void bind_names(py::module_& m);
void bind_gmm(py::module_& m);
void bind_ctrv(py::module_& m);
void bind_sr_ukf(py::module_& m);
void bind_gsf(py::module_& m);
void bind_track(py::module_& m);
void bind_tracker(py::module_& m);
void bind_semantics(py::module_& m);
void bind_dkpm(py::module_& m);
}  // namespace kse::py
