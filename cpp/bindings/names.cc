// SPDX-License-Identifier: Apache-2.0
// Bindings of kse/names.h: the enums FilterKind, GatingMode and MergeCriterion, their members
// named by the canonical names (FilterKind.gsf, GatingMode.mixture_chi2), constructible from
// and comparing equal to those names, str() = the name; and the conversion used by the other
// binding files (enum_value), which names the argument in its errors.
#include "kse/names.h"

#include <limits>
#include <string>

#include "common.h"
#include "fields.h"

namespace kse::py {
namespace {

// Per enum: its Python name, its names table and its parser.
template <class E>
struct EnumInfo;
template <>
struct EnumInfo<FilterKind> {
  static constexpr const char* type = "FilterKind";
  static constexpr const auto& table = kFilterKindNames;
  static FilterKind parse(std::string_view s) { return parse_filter_kind(s); }
};
template <>
struct EnumInfo<GatingMode> {
  static constexpr const char* type = "GatingMode";
  static constexpr const auto& table = kGatingModeNames;
  static GatingMode parse(std::string_view s) { return parse_gating_mode(s); }
};
template <>
struct EnumInfo<MergeCriterion> {
  static constexpr const char* type = "MergeCriterion";
  static constexpr const auto& table = kMergeCriterionNames;
  static MergeCriterion parse(std::string_view s) { return parse_merge_criterion(s); }
};

template <class E>
void bind_enum(py::module_& m, const char* doc) {
  using Info = EnumInfo<E>;
  py::enum_<E> e(m, Info::type, doc);
  for (const auto& nv : Info::table) e.value(std::string(nv.name).c_str(), nv.value);
  e.def(py::init([](const std::string& name) { return Info::parse(name); }), py::arg("name"),
        "The member of that name; ValueError naming the choices otherwise.");
  py::implicitly_convertible<py::str, E>();
  // Members print as and compare equal to their names (callers pass and compare strings); the
  // hash is the name's, so that equal objects hash alike.
  e.attr("__str__") = py::cpp_function([](E v) { return std::string(to_string(v)); },
                                       py::name("__str__"), py::is_method(e));
  e.attr("__eq__") = py::cpp_function(
      [](E v, const py::object& other) -> py::object {
        if (py::isinstance<py::str>(other))
          return py::bool_(other.cast<std::string>() == to_string(v));
        if (py::isinstance<E>(other)) return py::bool_(other.cast<E>() == v);
        return py::reinterpret_borrow<py::object>(Py_NotImplemented);
      },
      py::name("__eq__"), py::is_method(e), py::arg("other"));
  e.attr("__ne__") = py::cpp_function(
      [](const py::object& self, const py::object& other) -> py::object {
        py::object eq = self.attr("__eq__")(other);
        if (eq.is(py::reinterpret_borrow<py::object>(Py_NotImplemented))) return eq;
        return py::bool_(!eq.cast<bool>());
      },
      py::name("__ne__"), py::is_method(e), py::arg("other"));
  e.attr("__hash__") =
      py::cpp_function([](E v) { return py::hash(py::str(std::string(to_string(v)))); },
                       py::name("__hash__"), py::is_method(e));
}

}  // namespace

template <class E>
E enum_value(const py::handle& h, const std::string& path) {
  using Info = EnumInfo<E>;
  if (py::isinstance<E>(h)) return h.cast<E>();
  KSE_CHECK(py::isinstance<py::str>(h), path << ": must be a " << Info::type << " or one of "
                                             << join_names(Info::table, ", ") << ", got "
                                             << std::string(py::repr(h)));
  try {
    return Info::parse(h.cast<std::string>());
  } catch (const InvalidArgument& e) {
    rethrow_at(path, e);
  }
}
template FilterKind enum_value<FilterKind>(const py::handle&, const std::string&);
template GatingMode enum_value<GatingMode>(const py::handle&, const std::string&);
template MergeCriterion enum_value<MergeCriterion>(const py::handle&, const std::string&);

void rethrow_at(const std::string& path, const InvalidArgument& e) {
  const std::string msg = e.what();
  const auto colon = msg.find(": ");
  throw InvalidArgument(path + (colon == std::string::npos ? ": " + msg : msg.substr(colon)));
}

std::string float_literal(double x) {
  if (std::isnan(x)) return "float('nan')";
  if (std::isinf(x)) return x > 0 ? "float('inf')" : "float('-inf')";
  return py::repr(py::float_(x));
}

double number_value(const py::handle& h, const std::string& path) {
  const bool number =
      !py::isinstance<py::bool_>(h) && !py::isinstance<py::str>(h) &&
      (py::isinstance<py::float_>(h) || py::isinstance<py::int_>(h) || py::hasattr(h, "__float__"));
  KSE_CHECK(number, path << ": must be a number, got " << std::string(py::repr(h)));
  return h.cast<double>();
}

int int_value(const py::handle& h, const std::string& path) {
  return static_cast<int>(
      int_arg(h, path.c_str(), std::numeric_limits<int>::min(), std::numeric_limits<int>::max()));
}

bool bool_value(const py::handle& h, const std::string& path) {
  const bool boolean =
      py::isinstance<py::bool_>(h) || py::isinstance(h, py::module_::import("numpy").attr("bool_"));
  KSE_CHECK(boolean, path << ": must be True or False, got " << std::string(py::repr(h)));
  return h.cast<bool>();
}

void bind_names(py::module_& m) {
  bind_enum<FilterKind>(m, "Which filter run_track uses: spf (square-root UKF) or gsf.");
  bind_enum<GatingMode>(m, "Measurement gating: none, chi2 (eq. 12), gm (eq. 15), mixture_chi2.");
  bind_enum<MergeCriterion>(m, "GSF merge dissimilarity: runnalls (KL bound) or salmond.");
}

}  // namespace kse::py
