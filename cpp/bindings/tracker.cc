// SPDX-License-Identifier: Apache-2.0
// Bindings of the online runner (kse/tracker.h): Tracker (step / pop_final / finish / predict /
// reset, copy and pickle through its checkpoint bytes), TrackerRow and TrackerCounters; the
// components (components.cc) are bound here, before the Tracker that takes them.
#include "kse/tracker.h"

#include <memory>
#include <optional>
#include <string>
#include <vector>

#include "common.h"

namespace kse::py {

// components.cc: the Tracker's components (kse/track_components.h), bound before the Tracker so
// that its signatures name them.
void bind_components(py::module_& m);

namespace {

using MixtureRows = Tracker::MixtureRows;

// None, or a (2,) array (NaN, NaN = none): a fix or a ground-truth position.
std::optional<Vec2> optional_position(const py::handle& h, const char* name) {
  if (h.is_none()) return std::nullopt;
  const Array a = as_array(h, name);
  KSE_CHECK(a.ndim() == 1 && a.shape(0) == 2,
            name << ": must be None or have shape (2,), got " << shape_str(a));
  return Vec2(a.data()[0], a.data()[1]);
}

// The mixture rows (K, 4) or one row (4,); None = no rows (a step without a fix).
MixtureRows mixture_rows(const py::handle& h) {
  if (h.is_none()) return MixtureRows(0, 4);
  const Array a = as_array(h, "mixture");
  const bool one = a.ndim() == 1 && a.shape(0) == 4;
  KSE_CHECK(one || (a.ndim() == 2 && a.shape(1) == 4),
            "mixture: must have shape (K, 4) or (4,), got " << shape_str(a));
  const Eigen::Index k = one ? 1 : a.shape(0);
  return Eigen::Map<const MixtureRows>(a.data(), k, 4);
}

double number(const py::handle& h, const char* name) {
  KSE_CHECK(!py::isinstance<py::bool_>(h) && PyNumber_Check(h.ptr()),
            name << ": must be a number, got " << std::string(py::repr(h)));
  return py::cast<double>(h);
}

TrackerRow step_py(Tracker& tr, const py::handle& t, const py::handle& fix, const py::handle& mix,
                   const py::handle& sigma, const py::handle& gt) {
  const std::optional<Vec2> z = optional_position(fix, "fix");
  const MixtureRows m = mixture_rows(mix);
  const double s =
      sigma.is_none() ? std::numeric_limits<double>::quiet_NaN() : number(sigma, "error_sigma");
  return tr.step(number(t, "t"), z, m, s, optional_position(gt, "ground_truth"));
}

py::list pop_final_py(Tracker& tr) {
  py::list out;
  TrackerRow row;
  while (tr.pop_final(row)) out.append(py::cast(std::move(row)));
  return out;
}

py::object mixture_array(const TrackerRow& r, int which) {
  if (r.mixture_weights.empty()) return py::none();
  if (which == 0) return to_numpy(r.mixture_weights);
  if (which == 1) return stack_numpy(r.mixture_means);
  return stack_numpy(r.mixture_covs);
}

void bind_counters(py::module_& m) {
  py::class_<TrackerCounters> c(m, "TrackerCounters",
                                "The cumulative counters of a Tracker, as of a step.");
  c.def_readonly("n_fixes", &TrackerCounters::n_fixes);
  c.def_readonly("n_rejected", &TrackerCounters::n_rejected);
  c.def_readonly("n_reinit", &TrackerCounters::n_reinit);
  c.def_readonly("n_restarts", &TrackerCounters::n_restarts);
  c.def_readonly("n_consistent_restarts", &TrackerCounters::n_consistent_restarts);
  c.def_readonly("n_flips", &TrackerCounters::n_flips);
  c.def_readonly("merges", &TrackerCounters::merges);
  c.def_readonly("filter", &TrackerCounters::filter);
}

void bind_row(py::module_& m) {
  py::class_<TrackerRow> r(m, "TrackerRow",
                           "One step's output of a Tracker (one row of TrackResult); final = "
                           "False: provisional (a start is pending, or predict()).");
  r.def_readonly("index", &TrackerRow::index);
  r.def_readonly("t", &TrackerRow::t);
  r.def_readonly("final", &TrackerRow::final);
  r.def_property_readonly("state", [](const TrackerRow& x) { return to_numpy(x.state); });
  r.def_property_readonly("cov", [](const TrackerRow& x) { return to_numpy(x.cov); });
  const std::pair<const char*, bool TrackerRow::*> flags[] = {
      {"has_fix", &TrackerRow::has_fix},
      {"rejected", &TrackerRow::rejected},
      {"initialized", &TrackerRow::initialized},
      {"reinit", &TrackerRow::reinit},
      {"restarted", &TrackerRow::restarted},
      {"restarted_consistent", &TrackerRow::restarted_consistent},
      {"coasted", &TrackerRow::coasted},
      {"has_ground_truth", &TrackerRow::has_ground_truth},
  };
  for (const auto& [name, member] : flags) r.def_readonly(name, member);
  const std::pair<const char*, double TrackerRow::*> values[] = {
      {"nis", &TrackerRow::nis},
      {"noise_scale", &TrackerRow::noise_scale},
      {"gate_statistic", &TrackerRow::gate_statistic},
      {"gate_threshold", &TrackerRow::gate_threshold},
      {"error", &TrackerRow::error},
      {"level", &TrackerRow::level},
      {"level_exact", &TrackerRow::level_exact},
      {"nees", &TrackerRow::nees},
  };
  for (const auto& [name, member] : values) r.def_readonly(name, member);
  r.def_property_readonly("mixture_weights",
                          [](const TrackerRow& x) { return mixture_array(x, 0); });
  r.def_property_readonly("mixture_means", [](const TrackerRow& x) { return mixture_array(x, 1); });
  r.def_property_readonly("mixture_covs", [](const TrackerRow& x) { return mixture_array(x, 2); });
  r.def_readonly("counters", &TrackerRow::counters);
  r.def("__repr__", [](const TrackerRow& x) {
    std::ostringstream os;
    os << "TrackerRow(index=" << x.index << ", t=" << x.t
       << ", final=" << (x.final ? "True" : "False")
       << ", initialized=" << (x.initialized ? "True" : "False")
       << ", rejected=" << (x.rejected ? "True" : "False") << ")";
    return os.str();
  });
}

py::bytes to_bytes_py(const Tracker& tr) {
  const std::vector<std::uint8_t> b = tr.to_bytes();
  return py::bytes(reinterpret_cast<const char*>(b.data()), b.size());
}

Tracker from_bytes_py(const py::handle& data) {
  KSE_CHECK(py::isinstance<py::bytes>(data) || py::isinstance<py::bytearray>(data) ||
                py::isinstance<py::memoryview>(data),
            "bytes: must be bytes (Tracker.to_bytes()), got " << std::string(py::repr(data)));
  const std::string s =
      py::isinstance<py::bytes>(data)
          ? data.cast<std::string>()
          : py::bytes(py::reinterpret_borrow<py::object>(data)).cast<std::string>();
  return Tracker::from_bytes(reinterpret_cast<const std::uint8_t*>(s.data()), s.size());
}

// A component argument: None (the built-in) or an instance of the base T (its Python name).
template <class T>
std::shared_ptr<T> component(const py::handle& h, const char* name, const char* base) {
  if (h.is_none()) return nullptr;
  KSE_CHECK(py::isinstance<T>(h), name << ": must be None or a kse.track.components." << base
                                       << ", got " << std::string(py::repr(h)));
  return h.cast<std::shared_ptr<T>>();
}

Tracker make_tracker(const TrackConfig& c, bool sigma, bool mixture, const py::handle& gate,
                     const py::handle& initiator, const py::handle& restart) {
  TrackerOptions o{sigma, mixture};
  o.gate = component<Gate>(gate, "gate", "Gate");
  o.initiator = component<Initiator>(initiator, "initiator", "Initiator");
  o.restart = component<RestartPolicy>(restart, "restart", "RestartPolicy");
  return Tracker(c, o);
}

}  // namespace

void bind_tracker(py::module_& m) {
  bind_counters(m);
  bind_row(m);
  bind_components(m);
  py::class_<Tracker> cls(
      m, "Tracker",
      "The online runner: run_track's logic one step at a time (docs/filters.md, \"Online\"). "
      "step(t, fix, mixture) returns the step's row (final, or provisional while a start is "
      "pending); pop_final() returns the rows made final since the last call, every step once, "
      "in order; finish() ends the drive. Copyable and picklable (its checkpoint bytes).");
  cls.def(py::init(&make_tracker), py::arg("config") = TrackConfig{}, py::kw_only(),
          py::arg("error_sigma") = false, py::arg("position_mixture") = false,
          py::arg("gate") = py::none(), py::arg("initiator") = py::none(),
          py::arg("restart") = py::none());
  cls.def("step", &step_py, py::arg("t"), py::arg("fix") = py::none(),
          py::arg("mixture") = py::none(), py::arg("error_sigma") = py::none(),
          py::arg("ground_truth") = py::none(),
          "One step: t (s), fix (2,) inertial or None, mixture (K, 4) car frame (w, sigma_x, "
          "sigma_y, rho), error_sigma (m) with error_sigma=True, ground_truth (2,) or None.");
  cls.def("pop_final", &pop_final_py, "The rows made final since the last call, in step order.");
  cls.def("finish", &Tracker::finish, "The end of the drive: every row final.");
  cls.def(
      "predict", [](const Tracker& tr, const py::handle& t) { return tr.predict(number(t, "t")); },
      py::arg("t"), "The prior at t of a step without a fix; the Tracker is unchanged.");
  cls.def("reset", &Tracker::reset);
  cls.def_property_readonly("config", &Tracker::config);
  cls.def_property_readonly("error_sigma",
                            [](const Tracker& tr) { return tr.options().error_sigma; });
  cls.def_property_readonly("position_mixture",
                            [](const Tracker& tr) { return tr.options().position_mixture; });
  cls.def_property_readonly("gate", [](const Tracker& tr) { return tr.options().gate; });
  cls.def_property_readonly("initiator", [](const Tracker& tr) { return tr.options().initiator; });
  cls.def_property_readonly("restart", [](const Tracker& tr) { return tr.options().restart; });
  cls.def_property_readonly("counters", &Tracker::counters);
  cls.def_property_readonly("steps", &Tracker::steps);
  cls.def_property_readonly("pending_steps", &Tracker::pending_steps);
  cls.def_property_readonly("start_index", &Tracker::start_index);
  cls.def_property_readonly("finished", &Tracker::finished);
  cls.def("to_bytes", &to_bytes_py, "A checkpoint (this build's format).");
  cls.def_static("from_bytes", &from_bytes_py, py::arg("data"));
  cls.def("__copy__", [](const Tracker& tr) { return Tracker(tr); });
  cls.def(
      "__deepcopy__", [](const Tracker& tr, const py::handle&) { return Tracker(tr); },
      py::arg("memo"));
  cls.def(py::pickle([](const Tracker& tr) { return to_bytes_py(tr); },
                     [](const py::bytes& b) { return from_bytes_py(b); }));
}

}  // namespace kse::py
