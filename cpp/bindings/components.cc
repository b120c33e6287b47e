// SPDX-License-Identifier: Apache-2.0
// Bindings of the Tracker's components (kse/track_components.h): the bases Gate, Initiator and
// RestartPolicy with trampolines (a Python subclass overrides check / start / after_gap and
// after_fix), the built-ins, and the inputs and answers. py::smart_holder with
// trampoline_self_life_support keeps a Python subclass alive while only a Tracker holds it. What
// a Python method returns is checked here: anything else is a ValueError naming the component.
#include <string>
#include <type_traits>

#include "common.h"
#include "kse/track_components.h"

namespace kse::py {
namespace {

std::string repr_of(const py::handle& h) { return std::string(py::repr(h)); }

// The Python override of `name` on self, or none; the GIL is held by the caller.
template <class Base>
py::function override_of(const Base* self, const char* name) {
  return py::get_override(self, name);
}

// NotImplementedError for a base method that a subclass must define.
[[noreturn]] void not_implemented(const char* what) {
  PyErr_SetString(PyExc_NotImplementedError, what);
  throw py::error_already_set();
}

bool bool_result(const py::handle& r, const char* what) {
  static const py::object np_bool = py::module_::import("numpy").attr("bool_");
  KSE_CHECK(py::isinstance<py::bool_>(r) || py::isinstance(r, np_bool),
            what << " must return a bool, got " << repr_of(r));
  return r.cast<bool>();
}

template <class Base>
class PyGate : public Base, public py::trampoline_self_life_support {
 public:
  GateDecision check(const GateInput& in) override {
    py::gil_scoped_acquire gil;
    const py::function f = override_of<Base>(this, "check");
    if (!f) {
      if constexpr (std::is_abstract_v<Base>) {
        not_implemented("Gate.check: a Gate subclass must define check(inp)");
      } else {
        return Base::check(in);
      }
    }
    const py::object r = f(in);
    KSE_CHECK(py::isinstance<GateDecision>(r),
              "gate: check() must return a GateDecision, got " << repr_of(r));
    return r.cast<GateDecision>();
  }
};

template <class Base>
class PyInitiator : public Base, public py::trampoline_self_life_support {
 public:
  std::optional<InitiatorStart> start(const InitiatorInput& in) override {
    py::gil_scoped_acquire gil;
    const py::function f = override_of<Base>(this, "start");
    if (!f) {
      if constexpr (std::is_abstract_v<Base>) {
        not_implemented("Initiator.start: an Initiator subclass must define start(inp)");
      } else {
        return Base::start(in);
      }
    }
    const py::object r = f(in);
    if (r.is_none()) return std::nullopt;
    KSE_CHECK(py::isinstance<InitiatorStart>(r),
              "initiator: start() must return None or an InitiatorStart, got " << repr_of(r));
    return r.cast<InitiatorStart>();
  }
};

template <class Base>
class PyRestartPolicy : public Base, public py::trampoline_self_life_support {
 public:
  bool after_gap(const GapInput& in) override {
    py::gil_scoped_acquire gil;
    const py::function f = override_of<Base>(this, "after_gap");
    if (!f) {
      if constexpr (std::is_abstract_v<Base>) {
        not_implemented("RestartPolicy.after_gap: a RestartPolicy subclass must define it");
      } else {
        return Base::after_gap(in);
      }
    }
    return bool_result(f(in), "restart policy: after_gap()");
  }
  RestartDecision after_fix(const RestartInput& in) override {
    py::gil_scoped_acquire gil;
    const py::function f = override_of<Base>(this, "after_fix");
    if (!f) {
      if constexpr (std::is_abstract_v<Base>) {
        not_implemented("RestartPolicy.after_fix: a RestartPolicy subclass must define it");
      } else {
        return Base::after_fix(in);
      }
    }
    const py::object r = f(in);
    KSE_CHECK(py::isinstance<RestartDecision>(r),
              "restart policy: after_fix() must return a RestartDecision, got " << repr_of(r));
    return r.cast<RestartDecision>();
  }
};

const char* py_bool(bool b) { return b ? "True" : "False"; }

// A (R,) or (R, C) array of numbers (values unchecked: the Tracker checks them), as Eigen.
template <int R, int C = 1>
Eigen::Matrix<double, R, C> shaped(const py::handle& h, const char* name) {
  const Array a = as_array(h, name);
  const bool ok = C == 1 ? a.ndim() == 1 && a.shape(0) == R
                         : a.ndim() == 2 && a.shape(0) == R && a.shape(1) == C;
  KSE_CHECK(ok, name << " must have shape (" << R
                     << (C == 1 ? ",)" : ", " + std::to_string(C) + ")") << ", got "
                     << shape_str(a));
  using RowFixed = Eigen::Matrix<double, R, C, (C == 1 ? Eigen::ColMajor : Eigen::RowMajor)>;
  return Eigen::Map<const RowFixed>(a.data());
}

void bind_gate(py::module_& m) {
  py::class_<GateInput> in(m, "GateInput",
                           "What the Tracker knows of a fix when it asks the gate (inertial).");
  in.def_property_readonly("config", [](const GateInput& x) { return x.config; });
  in.def_readonly("index", &GateInput::index);
  in.def_readonly("t", &GateInput::t);
  in.def_property_readonly("fix", [](const GateInput& x) { return to_numpy(x.fix); });
  in.def_property_readonly("innovation", [](const GateInput& x) { return to_numpy(x.innovation); });
  in.def_readonly("nis", &GateInput::nis);
  in.def_property_readonly("predicted", [](const GateInput& x) {
    return std::visit([](const auto& g) { return py::cast(g); }, x.predicted);
  });
  in.def_readonly("noise", &GateInput::noise);

  py::class_<GateDecision> d(m, "GateDecision",
                             "A gate's answer (statistic, threshold: NaN = none).");
  d.def(py::init([](bool reject, double statistic, double threshold) {
          return GateDecision{reject, statistic, threshold};
        }),
        py::arg("reject") = false, py::arg("statistic") = std::numeric_limits<double>::quiet_NaN(),
        py::arg("threshold") = std::numeric_limits<double>::quiet_NaN());
  d.def_readwrite("reject", &GateDecision::reject);
  d.def_readwrite("statistic", &GateDecision::statistic);
  d.def_readwrite("threshold", &GateDecision::threshold);
  d.def("__repr__", [](const GateDecision& x) {
    std::ostringstream os;
    os << "GateDecision(reject=" << py_bool(x.reject) << ", statistic=" << x.statistic
       << ", threshold=" << x.threshold << ")";
    return os.str();
  });

  py::class_<Gate, PyGate<Gate>, py::smart_holder>(
      m, "Gate", "Decides whether a fix is rejected: subclass and define check(inp).")
      .def(py::init<>())
      .def("check", &Gate::check, py::arg("inp"));
  py::class_<BuiltinGate, Gate, PyGate<BuiltinGate>, py::smart_holder>(
      m, "BuiltinGate", "The gate of the Tracker's TrackConfig (gating, reject_level).")
      .def(py::init<>());
}

void bind_initiator(py::module_& m) {
  py::class_<InitiatorInput> in(m, "InitiatorInput",
                                "The steps a pending start may use (first_index on).");
  in.def_property_readonly("config", [](const InitiatorInput& x) { return x.config; });
  in.def_readonly("first_index", &InitiatorInput::first_index);
  in.def_property_readonly("t", [](const InitiatorInput& x) { return to_numpy(x.t); });
  in.def_property_readonly("fixes", [](const InitiatorInput& x) { return to_numpy(x.fixes); });
  in.def_property_readonly("has_fix", [](const InitiatorInput& x) {
    py::array_t<bool> a(static_cast<py::ssize_t>(x.has_fix.size()));
    for (std::size_t i = 0; i < x.has_fix.size(); ++i) a.mutable_at(i) = x.has_fix[i] != 0;
    return a;
  });
  in.def_readonly("k", &InitiatorInput::k);
  in.def_property_readonly("mixtures", [](const InitiatorInput& x) {
    py::array_t<double> a({x.t.size(), static_cast<Eigen::Index>(x.k), Eigen::Index{4}});
    std::copy(x.mixtures.data(), x.mixtures.data() + x.mixtures.size(), a.mutable_data());
    return a;
  });
  in.def_readonly("end", &InitiatorInput::end);
  in.def_readonly("restart", &InitiatorInput::restart);

  py::class_<InitiatorStart> s(m, "InitiatorStart",
                               "A start: the filter starts at step index from N(state, cov).");
  s.def(py::init([](std::int64_t index, const py::handle& state, const py::handle& cov) {
          return InitiatorStart{index, shaped<5>(state, "initiator: state"),
                                shaped<5, 5>(cov, "initiator: cov")};
        }),
        py::arg("index"), py::arg("state"), py::arg("cov"));
  s.def_readonly("index", &InitiatorStart::index);
  s.def_property_readonly("state", [](const InitiatorStart& x) { return to_numpy(x.state); });
  s.def_property_readonly("cov", [](const InitiatorStart& x) { return to_numpy(x.cov); });
  s.def("__repr__", [](const InitiatorStart& x) {
    return "InitiatorStart(index=" + std::to_string(x.index) + ")";
  });

  py::class_<Initiator, PyInitiator<Initiator>, py::smart_holder>(
      m, "Initiator", "Decides a start from the fixes: subclass and define start(inp).")
      .def(py::init<>())
      .def("start", &Initiator::start, py::arg("inp"));
  py::class_<BuiltinInitiator, Initiator, PyInitiator<BuiltinInitiator>, py::smart_holder>(
      m, "BuiltinInitiator", "The robust start from the fixes of TrackConfig.")
      .def(py::init<>());
}

void bind_restart(py::module_& m) {
  py::class_<GapInput> g(
      m, "GapInput",
      "A step after the start while no restart is pending (dt: since the previous step).");
  g.def_property_readonly("config", [](const GapInput& x) { return x.config; });
  g.def_readonly("index", &GapInput::index);
  g.def_readonly("t", &GapInput::t);
  g.def_readonly("dt", &GapInput::dt);

  py::class_<RestartInput> in(m, "RestartInput", "A fix the filter was offered, after it.");
  in.def_property_readonly("config", [](const RestartInput& x) { return x.config; });
  in.def_readonly("index", &RestartInput::index);
  in.def_readonly("t", &RestartInput::t);
  in.def_readonly("rejected", &RestartInput::rejected);
  in.def_readonly("suspect", &RestartInput::suspect);
  in.def_readonly("nis", &RestartInput::nis);
  in.def_readonly("nis_dominant", &RestartInput::nis_dominant);
  in.def_readonly("suspects", &RestartInput::suspects);
  in.def_readonly("run_span", &RestartInput::run_span);
  in.def_readonly("counters", &RestartInput::counters);

  py::class_<RestartDecision> d(m, "RestartDecision",
                                "After a fix: from_run (restart from the suspect run's line) "
                                "and / or search (a lost-track restart).");
  d.def(py::init([](bool from_run, bool search) {
          return RestartDecision{from_run, search};
        }),
        py::arg("from_run") = false, py::arg("search") = false);
  d.def_readwrite("from_run", &RestartDecision::from_run);
  d.def_readwrite("search", &RestartDecision::search);
  d.def("__repr__", [](const RestartDecision& x) {
    return std::string("RestartDecision(from_run=") + py_bool(x.from_run) +
           ", search=" + py_bool(x.search) + ")";
  });

  py::class_<RestartPolicy, PyRestartPolicy<RestartPolicy>, py::smart_holder>(
      m, "RestartPolicy", "Decides when the filter restarts: define after_gap and after_fix.")
      .def(py::init<>())
      .def("after_gap", &RestartPolicy::after_gap, py::arg("inp"))
      .def("after_fix", &RestartPolicy::after_fix, py::arg("inp"));
  py::class_<BuiltinRestartPolicy, RestartPolicy, PyRestartPolicy<BuiltinRestartPolicy>,
             py::smart_holder>(m, "BuiltinRestartPolicy", "The restarts of TrackConfig.")
      .def(py::init<>());
}

}  // namespace

void bind_components(py::module_& m) {
  bind_gate(m);
  bind_initiator(m);
  bind_restart(m);
}

}  // namespace kse::py
