// SPDX-License-Identifier: Apache-2.0
// Bindings of the Gaussian-sum filter (kse/filter.h; kse/gsf.h after the header split):
// GsfOptions, GsfComponent and the 5-state GaussianSumFilter.
#include "kse/gsf.h"

#include <sstream>
#include <string>
#include <vector>

#include "common.h"
#include "fields.h"

namespace kse::py {

const Fields<GsfOptions>& gsf_options_fields() {
  static const Fields<GsfOptions> f = {
      scalar_field("max_components", &GsfOptions::max_components),
      scalar_field("prune_weight", &GsfOptions::prune_weight),
      scalar_field("merge", &GsfOptions::merge),
  };
  return f;
}

void check_gsf_options(const GsfOptions& o, const std::string& prefix) { o.check(prefix.c_str()); }

namespace {

void bind_options(py::module_& m) {
  py::class_<GsfOptions> cls(m, "GsfOptions", "Mixture reduction of the GSF: prune, merge, cap.");
  cls.def(py::init([](const py::object& cap_obj, double prune, const py::object& merge) {
            const int cap =
                static_cast<int>(int_arg(cap_obj, "max_components", 1, GsfOptions::kMaxComponents));
            const GsfOptions o{cap, prune, enum_value<MergeCriterion>(merge, "merge")};
            check_gsf_options(o, "");
            return o;
          }),
          py::kw_only(), py::arg("max_components") = GsfOptions{}.max_components,
          py::arg("prune_weight") = GsfOptions{}.prune_weight,
          py::arg("merge") = std::string(to_string(GsfOptions{}.merge)));
  bind_fields(cls, "GsfOptions", &gsf_options_fields);

  py::class_<GsfComponent>(m, "GsfComponent", "One weighted component of the GSF bank.")
      .def_readonly("weight", &GsfComponent::weight)
      .def_property_readonly("filter",
                             [](const GsfComponent& c) -> SquareRootUkf { return c.filter; })
      .def("__repr__", [](const GsfComponent& c) {
        std::ostringstream os;
        os << "GsfComponent(weight=" << c.weight << ")";
        return os.str();
      });
}

double update_mixture(GaussianSumFilter& f, const py::object& z, const Gmm2& noise) {
  return f.update(fixed_arg<2>(z, "z"), noise);
}

py::tuple moments(const GaussianSumFilter& f) {
  Vec5 mean;
  Mat5 cov;
  f.moments(mean, cov);
  return py::make_tuple(to_numpy(mean), to_numpy(cov));
}

}  // namespace

void bind_gsf(py::module_& m) {
  bind_options(m);
  py::class_<GaussianSumFilter>(m, "GaussianSumFilter",
                                "Gaussian-sum filter: a weighted bank of square-root UKFs on "
                                "[x, y, theta, v, theta_dot], reduced after every update.")
      .def(py::init([](const py::object& s, const py::object& p, const SigmaPointParams& sp,
                       const GsfOptions& o) {
             return GaussianSumFilter(fixed_arg<5>(s, "state"), fixed_arg<5, 5>(p, "cov"), sp, o);
           }),
           py::arg("state"), py::arg("cov"), py::arg("params") = SigmaPointParams{},
           py::arg("options") = GsfOptions{}, "Starts with one component N(state, cov).")
      .def(
          "predict", [](GaussianSumFilter& f, double dt, const CtrvNoise& n) { f.predict(dt, n); },
          py::arg("dt"), py::arg("noise"), "CTRV predict of every component over dt > 0.")
      .def("update", &update_mixture, py::arg("z"), py::arg("noise"),
           "Update with z = (x, y) + v, v ~ noise (inertial-frame mixture); returns log p(z).")
      .def("predicted_measurement", &GaussianSumFilter::predicted_measurement,
           "The predicted measurement mixture sum_j w_j N(H x_j, H P_j H^T).")
      .def("position_mixture", &GaussianSumFilter::position_mixture,
           "The bank's position mixture (same as predicted_measurement).")
      .def("position_condensed", &GaussianSumFilter::position_condensed,
           "Moment-matched (x, y) mean and covariance of the bank.")
      .def("canonicalize_speed", &GaussianSumFilter::canonicalize_speed,
           "Flips the whole bank to v >= 0 when its moment-matched speed is negative.")
      .def("moments", &moments, "(mean (5,), cov (5, 5)) moment-matched over the bank (eq. 9).")
      .def_property_readonly(
          "state", [](const GaussianSumFilter& f) { return to_numpy(f.mean()); },
          "Moment-matched state (5,) of the bank (eq. 9): the name of both filters.")
      .def_property_readonly(
          "mean", [](const GaussianSumFilter& f) { return to_numpy(f.mean()); },
          "The same as state.")
      .def_property_readonly("cov", [](const GaussianSumFilter& f) { return to_numpy(f.cov()); })
      .def_property_readonly("components", &GaussianSumFilter::components,
                             py::return_value_policy::copy)
      .def("restore_components", &GaussianSumFilter::restore_components, py::arg("bank"),
           "Puts back a bank taken from components of this filter.")
      .def_property_readonly("size", &GaussianSumFilter::size)
      .def("__len__", &GaussianSumFilter::size)
      .def_property_readonly("counters", &GaussianSumFilter::counters)
      .def_property_readonly("merges", &GaussianSumFilter::merges)
      .def_property_readonly("prunes", &GaussianSumFilter::prunes);
}

}  // namespace kse::py
