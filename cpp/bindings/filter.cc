// SPDX-License-Identifier: Apache-2.0
// Python bindings of kse/ctrv.h and kse/filter.h: CTRV model, SquareRootUkf, options and the
// whole-traversal runner run_track (GIL released).
#include "kse/filter.h"

#include <cmath>
#include <limits>
#include <sstream>
#include <string>

#include "common.h"
#include "kse/errors.h"

namespace kse::py {
namespace {

using RowsX2 = Eigen::Matrix<double, Eigen::Dynamic, 2, Eigen::RowMajor>;
using RowsX4 = Eigen::Matrix<double, Eigen::Dynamic, 4, Eigen::RowMajor>;

template <int R, int C>
Eigen::Matrix<double, R, C> to_fixed(const py::handle& h, const char* name) {
  const Array a = as_array(h, name);
  if constexpr (C == 1) {
    KSE_CHECK(a.ndim() == 1 && a.shape(0) == R,
              name << ": must have shape (" << R << ",), got " << shape_str(a));
  } else {
    KSE_CHECK(a.ndim() == 2 && a.shape(0) == R && a.shape(1) == C,
              name << ": must have shape (" << R << ", " << C << "), got " << shape_str(a));
  }
  Eigen::Matrix<double, R, C> m;
  for (int i = 0; i < R; ++i)
    for (int j = 0; j < C; ++j) m(i, j) = a.data()[i * C + j];
  KSE_CHECK(m.allFinite(), name << ": must be finite");
  return m;
}

std::string merge_name(MergeCriterion m) {
  return m == MergeCriterion::kSalmond ? "salmond" : "runnalls";
}
MergeCriterion parse_merge(const std::string& s) {
  if (s == "runnalls") return MergeCriterion::kRunnalls;
  if (s == "salmond") return MergeCriterion::kSalmond;
  KSE_CHECK(false, "merge: must be 'runnalls' or 'salmond', got '" << s << "'");
}

std::string filter_name(FilterKind k) { return k == FilterKind::kGsf ? "gsf" : "spf"; }
FilterKind parse_filter(const std::string& s) {
  if (s == "spf") return FilterKind::kSpf;
  if (s == "gsf") return FilterKind::kGsf;
  KSE_CHECK(false, "filter: must be 'spf' or 'gsf', got '" << s << "'");
}
std::string gating_name(GatingMode g) {
  return g == GatingMode::kChi2          ? "chi2"
         : g == GatingMode::kGm          ? "gm"
         : g == GatingMode::kMixtureChi2 ? "mixture_chi2"
                                         : "none";
}
GatingMode parse_gating(const std::string& s) {
  if (s == "none") return GatingMode::kNone;
  if (s == "chi2") return GatingMode::kChi2;
  if (s == "gm") return GatingMode::kGm;
  if (s == "mixture_chi2") return GatingMode::kMixtureChi2;
  KSE_CHECK(false, "gating: must be 'none', 'chi2', 'gm' or 'mixture_chi2', got '" << s << "'");
}

py::array_t<double> mat_to_array(const Eigen::Ref<const Eigen::MatrixXd>& m) {
  py::array_t<double> a({m.rows(), m.cols()});
  auto r = a.mutable_unchecked<2>();
  for (Eigen::Index i = 0; i < m.rows(); ++i)
    for (Eigen::Index j = 0; j < m.cols(); ++j) r(i, j) = m(i, j);
  return a;
}

py::array_t<bool> flags_to_array(const std::vector<std::uint8_t>& f) {
  py::array_t<bool> a(static_cast<py::ssize_t>(f.size()));
  auto r = a.mutable_unchecked<1>();
  for (size_t i = 0; i < f.size(); ++i) r(static_cast<py::ssize_t>(i)) = f[i] != 0;
  return a;
}

/// The Python view of a TrackResult: numpy arrays built once.
struct PyTrackResult {
  py::object states, covs, has_fix, rejected, initialized, reinit, restarted, coasted, nis, error,
      level, inside, level_exact, nees;
  py::object d_err, credibility, credibility_exact, anees;
  std::int64_t n_fixes = 0, n_rejected = 0, merges = 0, n_reinit = 0, n_flips = 0, n_restarts = 0;
  double n_r = 0.0;
  FilterCounters counters;
};

PyTrackResult to_python(const TrackResult& r) {
  PyTrackResult p;
  const auto n = static_cast<py::ssize_t>(r.states.rows());
  p.states = mat_to_array(r.states);
  py::array_t<double> covs({n, py::ssize_t{5}, py::ssize_t{5}});
  double* c = covs.mutable_data();
  for (py::ssize_t i = 0; i < n; ++i)
    for (int a = 0; a < 5; ++a)
      for (int b = 0; b < 5; ++b) c[i * 25 + a * 5 + b] = r.covs[i](a, b);
  p.covs = covs;
  p.has_fix = flags_to_array(r.has_fix);
  p.rejected = flags_to_array(r.rejected);
  p.initialized = flags_to_array(r.initialized);
  p.reinit = flags_to_array(r.reinit);
  p.coasted = flags_to_array(r.coasted);
  p.restarted = flags_to_array(r.restarted);
  p.n_restarts = r.n_restarts;
  p.n_reinit = r.n_reinit;
  p.n_flips = r.n_flips;
  p.nis = mat_to_array(r.nis).attr("reshape")(n);
  p.n_fixes = r.n_fixes;
  p.n_rejected = r.n_rejected;
  p.n_r = r.n_r;
  p.merges = r.merges;
  p.counters = r.counters;
  if (r.has_ground_truth) {
    p.error = mat_to_array(r.error).attr("reshape")(n);
    p.level = mat_to_array(r.level).attr("reshape")(n);
    py::array_t<bool> inside({n, py::ssize_t{3}});
    auto in = inside.mutable_unchecked<2>();
    for (py::ssize_t i = 0; i < n; ++i)
      for (int k = 0; k < 3; ++k) in(i, k) = r.inside(i, k);
    p.inside = inside;
    p.d_err = py::float_(r.d_err);
    p.credibility = mat_to_array(r.credibility).attr("reshape")(3);
    p.level_exact = mat_to_array(r.level_exact).attr("reshape")(n);
    p.nees = mat_to_array(r.nees).attr("reshape")(n);
    p.credibility_exact = mat_to_array(r.credibility_exact).attr("reshape")(3);
    p.anees = py::float_(r.anees);
  } else {
    p.error = p.level = p.inside = p.d_err = p.credibility = py::none();
    p.level_exact = p.nees = p.credibility_exact = p.anees = py::none();
  }
  return p;
}

PyTrackResult run_track_py(const py::object& t_obj, const py::object& fixes_obj,
                           const py::object& mix_obj, const TrackConfig& config,
                           const py::object& gt_obj) {
  const Array t = as_array(t_obj, "t");
  KSE_CHECK(t.ndim() == 1, "t: must have shape (N,), got " << shape_str(t));
  const py::ssize_t n = t.shape(0);
  KSE_CHECK(n >= 1, "t: must have at least one time stamp");
  const Array fixes = as_array(fixes_obj, "fixes");
  KSE_CHECK(fixes.ndim() == 2 && fixes.shape(0) == n && fixes.shape(1) == 2,
            "fixes: must have shape (N, 2) = (" << n << ", 2), got " << shape_str(fixes));
  const Array mix = as_array(mix_obj, "mixtures");
  py::ssize_t k = 0;
  if (mix.ndim() == 3) {
    KSE_CHECK(mix.shape(0) == n && mix.shape(1) >= 1 && mix.shape(2) == 4,
              "mixtures: must have shape (N, K, 4) with N = " << n << ", got " << shape_str(mix));
    k = mix.shape(1);
  } else {
    KSE_CHECK(mix.ndim() == 2 && mix.shape(0) == n && mix.shape(1) == 4,
              "mixtures: must have shape (N, K, 4) or (N, 4) with N = " << n << ", got "
                                                                        << shape_str(mix));
    k = 1;
  }
  Array gt;
  py::ssize_t gt_rows = 0;
  if (!gt_obj.is_none()) {
    gt = as_array(gt_obj, "ground_truth");
    KSE_CHECK(gt.ndim() == 2 && gt.shape(0) == n && gt.shape(1) == 2,
              "ground_truth: must have shape (N, 2) = (" << n << ", 2), got " << shape_str(gt));
    gt_rows = n;
  }
  const Eigen::Map<const Eigen::VectorXd> tm(t.data(), n);
  const Eigen::Map<const RowsX2> fm(fixes.data(), n, 2);
  const Eigen::Map<const RowsX4> mm(mix.data(), n * k, 4);
  const Eigen::Map<const RowsX2> gm(gt_rows ? gt.data() : nullptr, gt_rows, 2);
  TrackResult r;
  {
    py::gil_scoped_release release;
    r = run_track(tm, fm, mm, config, gm);
  }
  return to_python(r);
}

std::string repr_config(const TrackConfig& c) {
  std::ostringstream os;
  os << "TrackConfig(filter='" << filter_name(c.filter) << "', gating='" << gating_name(c.gating)
     << "', reject_level=" << c.reject_level << ", sigma_accel=" << c.process_noise.sigma_accel
     << ", sigma_yaw_accel=" << c.process_noise.sigma_yaw_accel
     << ", yaw_rate_tau=" << c.process_noise.yaw_rate_tau << ", alpha=" << c.sigma_points.alpha
     << ", beta=" << c.sigma_points.beta << ", kappa=" << c.sigma_points.kappa
     << ", max_components=" << c.gsf.max_components << ", prune_weight=" << c.gsf.prune_weight
     << ", merge='" << merge_name(c.gsf.merge) << "'"
     << ", initial_state=" << (c.initial_state ? "given" : "None (from fixes)")
     << ", init_baseline=" << c.init_baseline << ", init_window=" << c.init_window
     << ", max_predict_dt=" << c.max_predict_dt << ", reinit_gap=" << c.reinit_gap
     << ", canonical_speed=" << (c.canonical_speed ? "True" : "False")
     << ", error_share=" << c.error_share << ", error_tau=" << c.error_tau
     << ", error_max_sigma=" << c.error_max_sigma << ", lost_rejections=" << c.lost_rejections
     << ", max_speed=" << c.max_speed << ")";
  return os.str();
}

}  // namespace

void bind_filter(py::module_& m) {
  m.def("wrap_angle", &wrap_angle, py::arg("theta"), "theta wrapped to (-pi, pi].");
  m.def(
      "ctrv_transition",
      [](const py::object& s, double dt, double tau) {
        KSE_CHECK(std::isfinite(dt), "dt: must be finite, got " << dt);
        KSE_CHECK(tau > 0.0, "yaw_rate_tau: must be > 0 (inf = CTRV), got " << tau);
        const Vec5 out = ctrv_transition(to_fixed<5, 1>(s, "state"), dt, tau);
        return mat_to_array(out).attr("reshape")(5);
      },
      py::arg("state"), py::arg("dt"), py::kw_only(),
      py::arg("yaw_rate_tau") = std::numeric_limits<double>::infinity(),
      "CTRV transition of [x, y, theta, v, theta_dot] over dt (OU yaw rate if tau is finite).");

  py::class_<CtrvNoise>(m, "CtrvNoise", "Process noise: white accelerations in v and theta_dot.")
      .def(py::init([](double sa, double sw, double tau) {
             KSE_CHECK(std::isfinite(sa) && sa >= 0.0, "sigma_accel: must be >= 0, got " << sa);
             KSE_CHECK(std::isfinite(sw) && sw >= 0.0, "sigma_yaw_accel: must be >= 0, got " << sw);
             KSE_CHECK(tau > 0.0, "yaw_rate_tau: must be > 0 (inf = CTRV), got " << tau);
             return CtrvNoise{sa, sw, tau};
           }),
           py::kw_only(), py::arg("sigma_accel") = CtrvNoise{}.sigma_accel,
           py::arg("sigma_yaw_accel") = CtrvNoise{}.sigma_yaw_accel,
           py::arg("yaw_rate_tau") = CtrvNoise{}.yaw_rate_tau)
      .def_readwrite("sigma_accel", &CtrvNoise::sigma_accel)
      .def_readwrite("sigma_yaw_accel", &CtrvNoise::sigma_yaw_accel)
      .def_readwrite("yaw_rate_tau", &CtrvNoise::yaw_rate_tau)
      .def("__repr__", [](const CtrvNoise& n) {
        std::ostringstream os;
        os << "CtrvNoise(sigma_accel=" << n.sigma_accel << ", sigma_yaw_accel=" << n.sigma_yaw_accel
           << ", yaw_rate_tau=" << n.yaw_rate_tau << ")";
        return os.str();
      });
  m.def(
      "ctrv_process_noise",
      [](double heading, double dt, const CtrvNoise& noise) {
        return mat_to_array(ctrv_process_noise(heading, dt, noise));
      },
      py::arg("heading"), py::arg("dt"), py::arg("noise"), "Q = G G^T of the CTRV model.");

  py::class_<SigmaPointParams>(m, "SigmaPointParams", "Scaled sigma points (alpha, beta, kappa).")
      .def(py::init([](double a, double b, double k) {
             return SigmaPointParams{a, b, k};
           }),
           py::kw_only(), py::arg("alpha") = SigmaPointParams{}.alpha,
           py::arg("beta") = SigmaPointParams{}.beta, py::arg("kappa") = SigmaPointParams{}.kappa)
      .def_readwrite("alpha", &SigmaPointParams::alpha)
      .def_readwrite("beta", &SigmaPointParams::beta)
      .def_readwrite("kappa", &SigmaPointParams::kappa)
      .def("__repr__", [](const SigmaPointParams& p) {
        std::ostringstream os;
        os << "SigmaPointParams(alpha=" << p.alpha << ", beta=" << p.beta << ", kappa=" << p.kappa
           << ")";
        return os.str();
      });

  py::class_<GsfOptions>(m, "GsfOptions", "Mixture reduction of the GSF: prune, merge, cap.")
      .def(py::init([](int cap, double prune, const std::string& merge) {
             GsfOptions o{cap, prune, parse_merge(merge)};
             KSE_CHECK(cap >= 1, "max_components: must be >= 1, got " << cap);
             KSE_CHECK(prune >= 0.0 && prune < 1.0, "prune_weight: must lie in [0, 1)");
             return o;
           }),
           py::kw_only(), py::arg("max_components") = GsfOptions{}.max_components,
           py::arg("prune_weight") = GsfOptions{}.prune_weight, py::arg("merge") = "runnalls")
      .def_property(
          "merge", [](const GsfOptions& o) { return merge_name(o.merge); },
          [](GsfOptions& o, const std::string& name) { o.merge = parse_merge(name); })
      .def_readwrite("max_components", &GsfOptions::max_components)
      .def_readwrite("prune_weight", &GsfOptions::prune_weight)
      .def("__repr__", [](const GsfOptions& o) {
        std::ostringstream os;
        os << "GsfOptions(max_components=" << o.max_components
           << ", prune_weight=" << o.prune_weight << ", merge='" << merge_name(o.merge) << "')";
        return os.str();
      });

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
      .def_property_readonly(
          "innovation",
          [](const UpdateInfo& u) { return mat_to_array(u.innovation).attr("reshape")(2); })
      .def_property_readonly("innovation_cov",
                             [](const UpdateInfo& u) { return mat_to_array(u.innovation_cov); })
      .def_readonly("nis", &UpdateInfo::nis)
      .def_readonly("log_likelihood", &UpdateInfo::log_likelihood);

  py::class_<SquareRootUkf>(m, "SquareRootUkf", "Square-root UKF on [x, y, theta, v, theta_dot].")
      .def(py::init([](const py::object& s, const py::object& p, const SigmaPointParams& sp) {
             return SquareRootUkf(to_fixed<5, 1>(s, "state"), to_fixed<5, 5>(p, "cov"), sp);
           }),
           py::arg("state"), py::arg("cov"), py::arg("params") = SigmaPointParams{})
      .def(
          "predict", [](SquareRootUkf& f, double dt, const CtrvNoise& n) { f.predict(dt, n); },
          py::arg("dt"), py::arg("noise"), "CTRV predict over dt > 0.")
      .def(
          "predict_linear",
          [](SquareRootUkf& f, const py::object& F, const py::object& sqrt_q) {
            const Mat5 fm = to_fixed<5, 5>(F, "F");
            const Array q = as_array(sqrt_q, "sqrt_q");
            KSE_CHECK(q.ndim() == 2 && q.shape(0) == 5,
                      "sqrt_q: must have shape (5, m), got " << shape_str(q));
            Eigen::MatrixXd qm(5, q.shape(1));
            for (int i = 0; i < 5; ++i)
              for (py::ssize_t j = 0; j < q.shape(1); ++j) qm(i, j) = q.data()[i * q.shape(1) + j];
            f.predict([&fm](const Vec5& x) -> Vec5 { return fm * x; }, qm);
          },
          py::arg("F"), py::arg("sqrt_q"),
          "Predict through the linear map F with process noise Q = sqrt_q sqrt_q^T.")
      .def(
          "update",
          [](SquareRootUkf& f, const py::object& z, const py::object& r) {
            return f.update(to_fixed<2, 1>(z, "z"), to_fixed<2, 2>(r, "R"));
          },
          py::arg("z"), py::arg("R"), "Update with z = (x, y) + N(0, R).")
      .def_property_readonly(
          "state",
          [](const SquareRootUkf& f) { return mat_to_array(f.state()).attr("reshape")(5); })
      .def_property_readonly("cov", [](const SquareRootUkf& f) { return mat_to_array(f.cov()); })
      .def_property_readonly("factor",
                             [](const SquareRootUkf& f) { return mat_to_array(f.factor()); })
      .def_property_readonly("counters", &SquareRootUkf::counters);

  py::class_<TrackConfig>(m, "TrackConfig", "Configuration of run_track (see kse/filter.h).")
      .def(py::init([](const std::string& filter, const std::string& gating, double level,
                       double sa, double sw, double alpha, double beta, double kappa, int cap,
                       double prune, const std::string& merge, const py::object& s0,
                       const py::object& p0, double sp, double sh, double sv, double sy, double tau,
                       double baseline, double window, double max_dt, double gap, bool canonical,
                       double share, double etau, double esig, int lost, double vmax) {
             TrackConfig c;
             c.filter = parse_filter(filter);
             c.gating = parse_gating(gating);
             c.reject_level = level;
             c.process_noise = CtrvNoise{sa, sw, tau};
             c.sigma_points = SigmaPointParams{alpha, beta, kappa};
             c.gsf = GsfOptions{cap, prune, parse_merge(merge)};
             if (!s0.is_none()) c.initial_state = to_fixed<5, 1>(s0, "initial_state");
             if (!p0.is_none()) c.initial_cov = to_fixed<5, 5>(p0, "initial_cov");
             c.init_sigma_position = sp;
             c.init_sigma_heading = sh;
             c.init_sigma_speed = sv;
             c.init_sigma_yaw_rate = sy;
             c.init_baseline = baseline;
             c.init_window = window;
             c.max_predict_dt = max_dt;
             c.reinit_gap = gap;
             c.canonical_speed = canonical;
             c.error_share = share;
             c.error_tau = etau;
             c.error_max_sigma = esig;
             c.lost_rejections = lost;
             c.max_speed = vmax;
             return c;
           }),
           py::kw_only(), py::arg("filter") = "spf", py::arg("gating") = "none",
           py::arg("reject_level") = 0.0, py::arg("sigma_accel") = CtrvNoise{}.sigma_accel,
           py::arg("sigma_yaw_accel") = CtrvNoise{}.sigma_yaw_accel,
           py::arg("alpha") = SigmaPointParams{}.alpha, py::arg("beta") = SigmaPointParams{}.beta,
           py::arg("kappa") = SigmaPointParams{}.kappa,
           py::arg("max_components") = GsfOptions{}.max_components,
           py::arg("prune_weight") = GsfOptions{}.prune_weight, py::arg("merge") = "runnalls",
           py::arg("initial_state") = py::none(), py::arg("initial_cov") = py::none(),
           py::arg("init_sigma_position") = TrackConfig{}.init_sigma_position,
           py::arg("init_sigma_heading") = TrackConfig{}.init_sigma_heading,
           py::arg("init_sigma_speed") = TrackConfig{}.init_sigma_speed,
           py::arg("init_sigma_yaw_rate") = TrackConfig{}.init_sigma_yaw_rate,
           py::arg("yaw_rate_tau") = CtrvNoise{}.yaw_rate_tau,
           py::arg("init_baseline") = TrackConfig{}.init_baseline,
           py::arg("init_window") = TrackConfig{}.init_window,
           py::arg("max_predict_dt") = TrackConfig{}.max_predict_dt,
           py::arg("reinit_gap") = TrackConfig{}.reinit_gap,
           py::arg("canonical_speed") = TrackConfig{}.canonical_speed,
           py::arg("error_share") = TrackConfig{}.error_share,
           py::arg("error_tau") = TrackConfig{}.error_tau,
           py::arg("error_max_sigma") = TrackConfig{}.error_max_sigma,
           py::arg("lost_rejections") = TrackConfig{}.lost_rejections,
           py::arg("max_speed") = TrackConfig{}.max_speed)
      .def_property(
          "filter", [](const TrackConfig& c) { return filter_name(c.filter); },
          [](TrackConfig& c, const std::string& s) { c.filter = parse_filter(s); })
      .def_property(
          "gating", [](const TrackConfig& c) { return gating_name(c.gating); },
          [](TrackConfig& c, const std::string& s) { c.gating = parse_gating(s); })
      .def_readwrite("reject_level", &TrackConfig::reject_level)
      .def_readwrite("process_noise", &TrackConfig::process_noise)
      .def_readwrite("sigma_points", &TrackConfig::sigma_points)
      .def_readwrite("gsf", &TrackConfig::gsf)
      .def_readwrite("init_sigma_position", &TrackConfig::init_sigma_position)
      .def_readwrite("init_sigma_heading", &TrackConfig::init_sigma_heading)
      .def_readwrite("init_sigma_speed", &TrackConfig::init_sigma_speed)
      .def_readwrite("init_sigma_yaw_rate", &TrackConfig::init_sigma_yaw_rate)
      .def_readwrite("init_baseline", &TrackConfig::init_baseline)
      .def_readwrite("init_window", &TrackConfig::init_window)
      .def_readwrite("max_predict_dt", &TrackConfig::max_predict_dt)
      .def_readwrite("reinit_gap", &TrackConfig::reinit_gap)
      .def_readwrite("canonical_speed", &TrackConfig::canonical_speed)
      .def_readwrite("error_share", &TrackConfig::error_share)
      .def_readwrite("error_tau", &TrackConfig::error_tau)
      .def_readwrite("error_max_sigma", &TrackConfig::error_max_sigma)
      .def_readwrite("lost_rejections", &TrackConfig::lost_rejections)
      .def_readwrite("max_speed", &TrackConfig::max_speed)
      .def("__repr__", &repr_config);

  py::class_<PyTrackResult>(m, "TrackResult", "Output of run_track, one row per time stamp.")
      .def_readonly("states", &PyTrackResult::states)
      .def_readonly("covs", &PyTrackResult::covs)
      .def_readonly("has_fix", &PyTrackResult::has_fix)
      .def_readonly("rejected", &PyTrackResult::rejected)
      .def_readonly("initialized", &PyTrackResult::initialized)
      .def_readonly("reinit", &PyTrackResult::reinit)
      .def_readonly("coasted", &PyTrackResult::coasted)
      .def_readonly("restarted", &PyTrackResult::restarted)
      .def_readonly("n_restarts", &PyTrackResult::n_restarts)
      .def_readonly("level_exact", &PyTrackResult::level_exact)
      .def_readonly("credibility_exact", &PyTrackResult::credibility_exact)
      .def_readonly("nees", &PyTrackResult::nees)
      .def_readonly("anees", &PyTrackResult::anees)
      .def_readonly("n_reinit", &PyTrackResult::n_reinit)
      .def_readonly("n_flips", &PyTrackResult::n_flips)
      .def_readonly("nis", &PyTrackResult::nis)
      .def_readonly("error", &PyTrackResult::error)
      .def_readonly("level", &PyTrackResult::level)
      .def_readonly("inside", &PyTrackResult::inside)
      .def_readonly("d_err", &PyTrackResult::d_err)
      .def_readonly("credibility", &PyTrackResult::credibility)
      .def_readonly("n_fixes", &PyTrackResult::n_fixes)
      .def_readonly("n_rejected", &PyTrackResult::n_rejected)
      .def_readonly("n_r", &PyTrackResult::n_r)
      .def_readonly("merges", &PyTrackResult::merges)
      .def_readonly("counters", &PyTrackResult::counters)
      .def("__repr__", [](const PyTrackResult& r) {
        std::ostringstream os;
        os << "TrackResult(N=" << py::len(r.states) << ", n_fixes=" << r.n_fixes
           << ", n_r=" << r.n_r << ", n_reinit=" << r.n_reinit << ", n_restarts=" << r.n_restarts;
        if (!r.d_err.is_none()) os << ", d_err=" << r.d_err.cast<double>();
        os << ")";
        return os.str();
      });

  m.def("run_track", &run_track_py, py::arg("t"), py::arg("fixes"), py::arg("mixtures"),
        py::arg("config") = TrackConfig{}, py::arg("ground_truth") = py::none(),
        "Filter a traversal: t (N), fixes (N, 2) NaN = no fix, mixtures (N, K, 4) car frame.");
}

}  // namespace kse::py
