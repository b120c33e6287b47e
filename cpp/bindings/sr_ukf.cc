// SPDX-License-Identifier: Apache-2.0
// Bindings of the square-root UKF (kse/filter.h; kse/sr_ukf.h after the header split):
// SigmaPointParams, FilterCounters, UpdateInfo, MeasurementPrediction and SquareRootUkf.
#include "kse/sr_ukf.h"

#include <sstream>
#include <string>

#include "common.h"
#include "fields.h"

namespace kse::py {

const Fields<SigmaPointParams>& sigma_point_fields() {
  static const Fields<SigmaPointParams> f = {
      scalar_field("alpha", &SigmaPointParams::alpha),
      scalar_field("beta", &SigmaPointParams::beta),
      scalar_field("kappa", &SigmaPointParams::kappa),
  };
  return f;
}

// The filters check the sigma-point parameters (alpha > 0, n + kappa > 0) where they use them.
void check_sigma_points(const SigmaPointParams&, const std::string&) {}

namespace {

void bind_small_types(py::module_& m) {
  py::class_<SigmaPointParams> sp(m, "SigmaPointParams",
                                  "Scaled sigma points (alpha, beta, kappa).");
  sp.def(py::init([](double a, double b, double k) {
           return SigmaPointParams{a, b, k};
         }),
         py::kw_only(), py::arg("alpha") = SigmaPointParams{}.alpha,
         py::arg("beta") = SigmaPointParams{}.beta, py::arg("kappa") = SigmaPointParams{}.kappa);
  bind_fields(sp, "SigmaPointParams", &sigma_point_fields);

  py::class_<FilterCounters>(m, "FilterCounters", "How often the square-root form was repaired.")
      .def_readonly("posterior_repairs", &FilterCounters::posterior_repairs)
      .def_readonly("predict_recoveries", &FilterCounters::predict_recoveries)
      .def_readonly("numerical_resets", &FilterCounters::numerical_resets)
      .def("__repr__", [](const FilterCounters& c) {
        std::ostringstream os;
        os << "FilterCounters(posterior_repairs=" << c.posterior_repairs
           << ", predict_recoveries=" << c.predict_recoveries
           << ", numerical_resets=" << c.numerical_resets << ")";
        return os.str();
      });

  py::class_<UpdateInfo>(m, "UpdateInfo", "Innovation, its covariance, NIS, log-likelihood.")
      .def_property_readonly("innovation",
                             [](const UpdateInfo& u) { return to_numpy(u.innovation); })
      .def_property_readonly("innovation_cov",
                             [](const UpdateInfo& u) { return to_numpy(u.innovation_cov); })
      .def_readonly("nis", &UpdateInfo::nis)
      .def_readonly("log_likelihood", &UpdateInfo::log_likelihood);

  py::class_<MeasurementPrediction>(m, "MeasurementPrediction",
                                    "Position part of a state distribution: H x, H P H^T.")
      .def_property_readonly("mean",
                             [](const MeasurementPrediction& p) { return to_numpy(p.mean); })
      .def_property_readonly("cov", [](const MeasurementPrediction& p) { return to_numpy(p.cov); });
}

}  // namespace

void bind_sr_ukf(py::module_& m) {
  bind_small_types(m);
  py::class_<SquareRootUkf>(m, "SquareRootUkf", "Square-root UKF on [x, y, theta, v, theta_dot].")
      .def(py::init([](const py::object& s, const py::object& p, const SigmaPointParams& sp) {
             return SquareRootUkf(fixed_arg<5>(s, "state"), fixed_arg<5, 5>(p, "cov"), sp);
           }),
           py::arg("state"), py::arg("cov"), py::arg("params") = SigmaPointParams{})
      .def(
          "predict", [](SquareRootUkf& f, double dt, const CtrvNoise& n) { f.predict(dt, n); },
          py::arg("dt"), py::arg("noise"), "CTRV predict over dt > 0.")
      .def(
          "predict_linear",
          [](SquareRootUkf& f, const py::object& F, const py::object& sqrt_q) {
            const Mat5 fm = fixed_arg<5, 5>(F, "F");
            const Array q = as_array(sqrt_q, "sqrt_q");
            KSE_CHECK(q.ndim() == 2 && q.shape(0) == 5,
                      "sqrt_q: must have shape (5, m), got " << shape_str(q));
            const Eigen::MatrixXd qm = rows_view(q, 5, q.shape(1));
            f.predict([&fm](const Vec5& x) -> Vec5 { return fm * x; }, qm);
          },
          py::arg("F"), py::arg("sqrt_q"),
          "Predict through the linear map F with process noise Q = sqrt_q sqrt_q^T.")
      .def(
          "update",
          [](SquareRootUkf& f, const py::object& z, const py::object& r) {
            return f.update(fixed_arg<2>(z, "z"), fixed_arg<2, 2>(r, "R"));
          },
          py::arg("z"), py::arg("R"), "Update with z = (x, y) + N(0, R).")
      .def(
          "innovation",
          [](const SquareRootUkf& f, const py::object& z, const py::object& r) {
            return f.innovation(fixed_arg<2>(z, "z"), fixed_arg<2, 2>(r, "R"));
          },
          py::arg("z"), py::arg("R"), "The innovation statistics of z under R, no update.")
      .def("predicted_measurement", &SquareRootUkf::predicted_measurement,
           "N(H x, H P H^T), the predicted position (the verb of both filters).")
      .def("predict_measurement", &SquareRootUkf::predicted_measurement,
           "The 0.2 name of predicted_measurement.")
      .def("canonicalize_speed", &SquareRootUkf::canonicalize_speed, py::arg("force") = false,
           "(v, theta) -> (-v, theta + pi) if v < 0 (or always with force); whether it flipped.")
      .def_property_readonly("state", [](const SquareRootUkf& f) { return to_numpy(f.state()); })
      .def_property_readonly("cov", [](const SquareRootUkf& f) { return to_numpy(f.cov()); })
      .def_property_readonly("factor", [](const SquareRootUkf& f) { return to_numpy(f.factor()); })
      .def_property_readonly("params",
                             [](const SquareRootUkf& f) -> SigmaPointParams { return f.params(); })
      .def_property_readonly("counters", &SquareRootUkf::counters);
}

}  // namespace kse::py
