// SPDX-License-Identifier: Apache-2.0
// kse._core: one bind_<header>() per public header of libkse (kse/torch.h is not bound: the
// extension never links libtorch). Order matters where a binding uses another's types as
// default arguments (enums before the options, options before the filters and the runner).
#include "common.h"

PYBIND11_MODULE(_core, m) {
  m.doc() = "kse._core: the C++ core of kse (libkse) for Python";
  kse::py::bind_version(m);
  kse::py::bind_errors(m);
  kse::py::bind_names(m);
  kse::py::bind_gmm(m);
  kse::py::bind_ctrv(m);
  kse::py::bind_sr_ukf(m);
  kse::py::bind_gsf(m);
  kse::py::bind_track(m);
  kse::py::bind_tracker(m);
  kse::py::bind_semantics(m);
  kse::py::bind_dkpm(m);
}
