// SPDX-License-Identifier: Apache-2.0
// Bindings of kse/ctrv.h: wrap_angle, the CTRV transition, CtrvNoise and the process noise.
#include "kse/ctrv.h"

#include <limits>
#include <string>

#include "common.h"
#include "fields.h"

namespace kse::py {

const Fields<CtrvNoise>& ctrv_noise_fields() {
  static const Fields<CtrvNoise> f = {
      scalar_field("sigma_accel", &CtrvNoise::sigma_accel),
      scalar_field("sigma_yaw_accel", &CtrvNoise::sigma_yaw_accel),
      scalar_field("yaw_rate_tau", &CtrvNoise::yaw_rate_tau),
  };
  return f;
}

void check_ctrv_noise(const CtrvNoise& n, const std::string& prefix) { n.check(prefix.c_str()); }

void bind_ctrv(py::module_& m) {
  m.def("wrap_angle", &wrap_angle, py::arg("theta"), "theta wrapped to (-pi, pi].");
  m.def(
      "ctrv_transition",
      [](const py::object& s, double dt, double tau) -> Vec5 {
        KSE_CHECK(std::isfinite(dt), "dt: must be finite, got " << dt);
        KSE_CHECK(tau > 0.0, "yaw_rate_tau: must be > 0 (inf = CTRV), got " << tau);
        const Vec5 out = ctrv_transition(fixed_arg<5>(s, "state"), dt, tau);
        // |v dt| near the largest double overflows the position: refuse, never return NaN.
        KSE_CHECK(out.allFinite(),
                  "dt: too long for a finite prediction of this state, got " << dt << " s");
        return out;
      },
      py::arg("state"), py::arg("dt"), py::kw_only(),
      py::arg("yaw_rate_tau") = std::numeric_limits<double>::infinity(),
      "CTRV transition of [x, y, theta, v, theta_dot] over dt (OU yaw rate if tau is finite).");

  py::class_<CtrvNoise> cls(m, "CtrvNoise",
                            "Process noise: white accelerations in v and theta_dot.");
  cls.def(py::init([](double sa, double sw, double tau) {
            const CtrvNoise n{sa, sw, tau};
            check_ctrv_noise(n, "");
            return n;
          }),
          py::kw_only(), py::arg("sigma_accel") = CtrvNoise{}.sigma_accel,
          py::arg("sigma_yaw_accel") = CtrvNoise{}.sigma_yaw_accel,
          py::arg("yaw_rate_tau") = CtrvNoise{}.yaw_rate_tau);
  bind_fields(cls, "CtrvNoise", &ctrv_noise_fields);
  m.def(
      "ctrv_process_noise",
      [](double heading, double dt, const CtrvNoise& noise) {
        return to_numpy(ctrv_process_noise(heading, dt, noise));
      },
      py::arg("heading"), py::arg("dt"), py::arg("noise"), "Q = G G^T of the CTRV model.");
}

}  // namespace kse::py
