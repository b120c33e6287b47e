// SPDX-License-Identifier: Apache-2.0
#pragma once
// The options structs (CtrvNoise, SigmaPointParams, GsfOptions, TrackConfig) are bound from one
// table of fields each: the table gives the Python attributes, the repr (an eval-able call of the
// constructor, nested structs nested), to_dict() and the checked nested overrides of
// TrackConfig.with_overrides, whose errors name the full key path ("track.gsf.merge: ...").
#include <functional>
#include <string>
#include <type_traits>
#include <vector>

#include "common.h"
#include "kse/names.h"

namespace kse::py {

/// One field of an options struct S.
template <class S>
struct Field {
  std::string name;
  std::function<std::string(const S&)> literal;  ///< Python literal of the value (repr)
  std::function<py::object(const S&)> plain;     ///< plain value (to_dict: numbers, str, lists)
  std::function<void(S&, const py::handle&, const std::string&)> assign;  ///< checked; path
  /// The attribute's value; empty = plain. Nested structs return a reference into self.
  std::function<py::object(const py::object& self)> attr;
};
template <class S>
using Fields = std::vector<Field<S>>;

/// repr of a float that evaluates back to the same double (float('inf') for infinities).
std::string float_literal(double x);
/// The value as a double / int / bool, or ValueError "<path>: must be a number, got 'x'".
double number_value(const py::handle& h, const std::string& path);
int int_value(const py::handle& h, const std::string& path);
bool bool_value(const py::handle& h, const std::string& path);
/// ValueError "<path>: must ..." from an InvalidArgument "<name>: must ...".
[[noreturn]] void rethrow_at(const std::string& path, const InvalidArgument& e);

/// FilterKind / GatingMode / MergeCriterion from the enum or its name, errors naming path.
template <class E>
E enum_value(const py::handle& h, const std::string& path);

/// A scalar or enum member field.
template <class S, class T>
Field<S> scalar_field(const char* name, T S::*member) {
  Field<S> f;
  f.name = name;
  f.plain = [member](const S& s) -> py::object {
    if constexpr (std::is_enum_v<T>) {
      return py::str(std::string(to_string(s.*member)));
    } else {
      return py::cast(s.*member);
    }
  };
  f.literal = [member](const S& s) -> std::string {
    if constexpr (std::is_enum_v<T>) {
      return "'" + std::string(to_string(s.*member)) + "'";
    } else if constexpr (std::is_same_v<T, bool>) {
      return s.*member ? "True" : "False";
    } else if constexpr (std::is_same_v<T, double>) {
      return float_literal(s.*member);
    } else {
      return std::to_string(s.*member);
    }
  };
  f.assign = [member](S& s, const py::handle& h, const std::string& path) {
    if constexpr (std::is_enum_v<T>) {
      s.*member = enum_value<T>(h, path);
    } else if constexpr (std::is_same_v<T, bool>) {
      s.*member = bool_value(h, path);
    } else if constexpr (std::is_same_v<T, double>) {
      s.*member = number_value(h, path);
    } else {
      s.*member = int_value(h, path);
    }
  };
  if constexpr (std::is_enum_v<T>) {
    f.attr = [member](const py::object& self) { return py::cast(self.cast<const S&>().*member); };
  }
  return f;
}

/// "CtrvNoise(sigma_accel=2.0, ...)".
template <class S>
std::string fields_repr(const char* type, const S& s, const Fields<S>& fields) {
  std::string out = std::string(type) + "(";
  for (std::size_t i = 0; i < fields.size(); ++i)
    out += (i ? ", " : "") + fields[i].name + "=" + fields[i].literal(s);
  return out + ")";
}

template <class S>
py::dict fields_dict(const S& s, const Fields<S>& fields) {
  py::dict d;
  for (const auto& f : fields) d[py::str(f.name)] = f.plain(s);
  return d;
}

/// Applies a mapping {key: value} to s; an unknown key or a bad value is a ValueError naming
/// prefix.key ("track.sigma_points.alfa: unknown key; expected one of alpha, beta, kappa").
template <class S>
void apply_fields(S& s, const py::handle& mapping, const Fields<S>& fields,
                  const std::string& prefix) {
  KSE_CHECK(py::hasattr(mapping, "items"), (prefix.empty() ? "overrides" : prefix)
                                               << ": must be a mapping of keys to values, got "
                                               << std::string(py::repr(mapping)));
  for (const auto& kv : mapping.attr("items")()) {
    const py::tuple item = py::reinterpret_borrow<py::tuple>(kv);
    const std::string key = py::str(item[0]);
    const Field<S>* f = nullptr;
    for (const auto& cand : fields)
      if (cand.name == key) f = &cand;
    if (!f) {
      std::string names;
      for (std::size_t i = 0; i < fields.size(); ++i) names += (i ? ", " : "") + fields[i].name;
      KSE_CHECK(false, join_path(prefix, key) << ": unknown key; expected one of " << names);
    }
    f->assign(s, item[1], join_path(prefix, key));
  }
}

/// A nested options struct field: accepts the bound type or a dict of its fields (applied on the
/// current value), then checks the result with check(value, path).
template <class S, class T>
Field<S> nested_field(const char* name, T S::*member, const char* type,
                      const Fields<T>& (*fields)(), void (*check)(const T&, const std::string&)) {
  Field<S> f;
  f.name = name;
  f.literal = [member, type, fields](const S& s) { return fields_repr(type, s.*member, fields()); };
  f.plain = [member, fields](const S& s) -> py::object { return fields_dict(s.*member, fields()); };
  f.assign = [member, type, fields, check](S& s, const py::handle& h, const std::string& path) {
    if (py::isinstance<T>(h)) {
      s.*member = h.cast<T>();
    } else {
      KSE_CHECK(py::isinstance<py::dict>(h),
                path << ": must be a " << type << " or a dict, got " << std::string(py::repr(h)));
      T value = s.*member;
      apply_fields(value, h, fields(), path);
      s.*member = value;
    }
    check(s.*member, path);
  };
  f.attr = [member](const py::object& self) {
    S& s = self.cast<S&>();
    return py::cast(&(s.*member), py::return_value_policy::reference_internal, self);
  };
  return f;
}

/// Binds every field as a property (setter checked, errors naming the attribute), __repr__ and
/// to_dict().
template <class S>
void bind_fields(py::class_<S>& cls, const char* type, const Fields<S>& (*fields)()) {
  for (const auto& f : fields()) {
    const Field<S>* fp = &f;  // the table is static
    cls.def_property(
        f.name.c_str(),
        [fp](const py::object& self) {
          return fp->attr ? fp->attr(self) : fp->plain(self.cast<const S&>());
        },
        [fp](S& s, const py::object& v) { fp->assign(s, v, fp->name); });
  }
  cls.def("__repr__", [type, fields](const S& s) { return fields_repr(type, s, fields()); });
  cls.def(
      "to_dict", [fields](const S& s) { return fields_dict(s, fields()); },
      "The fields as a dict of plain values (nested structs as dicts, enums as names).");
}

/// The field tables (defined beside each struct's binding).
const Fields<CtrvNoise>& ctrv_noise_fields();
const Fields<SigmaPointParams>& sigma_point_fields();
const Fields<GsfOptions>& gsf_options_fields();
void check_ctrv_noise(const CtrvNoise& n, const std::string& prefix);
void check_sigma_points(const SigmaPointParams& p, const std::string& prefix);
void check_gsf_options(const GsfOptions& o, const std::string& prefix);

}  // namespace kse::py
