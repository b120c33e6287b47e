// SPDX-License-Identifier: Apache-2.0
// Bindings of the whole-traversal runner (kse/filter.h; kse/track.h after the header split):
// TrackConfig (nested like the C++ struct, repr = its constructor call, with_overrides for
// nested override dicts), TrackResult and run_track (GIL released), TrackEvaluation and
// evaluate_track, position_nees_batch.
#include "kse/track.h"

#include <memory>
#include <optional>
#include <string>
#include <vector>

#include "common.h"
#include "fields.h"

namespace kse::py {
namespace {

using RowsX2 = Eigen::Matrix<double, Eigen::Dynamic, 2, Eigen::RowMajor>;
using RowsX4 = Eigen::Matrix<double, Eigen::Dynamic, 4, Eigen::RowMajor>;

// "[1.0, 2.0]" / "[[1.0, 0.0], [0.0, 1.0]]": an eval-able literal of a vector or matrix.
template <class M>
std::string matrix_literal(const M& m) {
  const auto seq = [](Eigen::Index n, const auto& item) {
    std::string s = "[";
    for (Eigen::Index i = 0; i < n; ++i) s += (i ? ", " : "") + item(i);
    return s + "]";
  };
  if constexpr (M::ColsAtCompileTime == 1) {
    return seq(m.rows(), [&m](Eigen::Index i) { return float_literal(m(i)); });
  } else {
    return seq(m.rows(), [&](Eigen::Index i) {
      return seq(m.cols(), [&m, i](Eigen::Index j) { return float_literal(m(i, j)); });
    });
  }
}

// initial_state (5,) / initial_cov (5, 5): None or a finite array of that shape.
template <int R, int C, class T>
Field<TrackConfig> optional_matrix_field(const char* name, std::optional<T> TrackConfig::*member) {
  Field<TrackConfig> f;
  f.name = name;
  f.literal = [member](const TrackConfig& c) {
    return (c.*member) ? matrix_literal(*(c.*member)) : std::string("None");
  };
  f.plain = [member](const TrackConfig& c) -> py::object {
    if (!(c.*member)) return py::none();
    return to_numpy(*(c.*member)).attr("tolist")();
  };
  f.attr = [member](const py::object& self) -> py::object {
    const TrackConfig& c = self.cast<const TrackConfig&>();
    return (c.*member) ? to_numpy(*(c.*member)) : py::none();
  };
  f.assign = [member](TrackConfig& c, const py::handle& h, const std::string& path) {
    if (h.is_none()) {
      c.*member = std::nullopt;
    } else {
      c.*member = fixed_arg<R, C>(h, path.c_str());
    }
  };
  return f;
}

const Fields<TrackConfig>& track_config_fields() {
  using C = TrackConfig;
  static const Fields<C> f = {
      scalar_field("filter", &C::filter),
      scalar_field("gating", &C::gating),
      scalar_field("reject_level", &C::reject_level),
      nested_field("process_noise", &C::process_noise, "CtrvNoise", &ctrv_noise_fields,
                   &check_ctrv_noise),
      nested_field("sigma_points", &C::sigma_points, "SigmaPointParams", &sigma_point_fields,
                   &check_sigma_points),
      nested_field("gsf", &C::gsf, "GsfOptions", &gsf_options_fields, &check_gsf_options),
      optional_matrix_field<5, 1>("initial_state", &C::initial_state),
      optional_matrix_field<5, 5>("initial_cov", &C::initial_cov),
      scalar_field("init_sigma_position", &C::init_sigma_position),
      scalar_field("init_sigma_heading", &C::init_sigma_heading),
      scalar_field("init_sigma_speed", &C::init_sigma_speed),
      scalar_field("init_sigma_yaw_rate", &C::init_sigma_yaw_rate),
      scalar_field("init_baseline", &C::init_baseline),
      scalar_field("init_window", &C::init_window),
      scalar_field("max_predict_dt", &C::max_predict_dt),
      scalar_field("reinit_gap", &C::reinit_gap),
      scalar_field("gap_cross_terms", &C::gap_cross_terms),
      scalar_field("canonical_speed", &C::canonical_speed),
      scalar_field("error_share", &C::error_share),
      scalar_field("error_tau", &C::error_tau),
      scalar_field("error_max_sigma", &C::error_max_sigma),
      scalar_field("lost_rejections", &C::lost_rejections),
      scalar_field("max_speed", &C::max_speed),
      scalar_field("consistent_fixes", &C::consistent_fixes),
      scalar_field("consistent_span", &C::consistent_span),
      scalar_field("noise_scale_window", &C::noise_scale_window),
      scalar_field("noise_scale_min", &C::noise_scale_min),
      scalar_field("noise_scale_max", &C::noise_scale_max),
  };
  return f;
}

void bind_track_config(py::module_& m) {
  py::class_<TrackConfig> cls(
      m, "TrackConfig",
      "Configuration of run_track, nested like the C++ struct: TrackConfig(filter='gsf', "
      "process_noise=CtrvNoise(...) or a dict, sigma_points=..., gsf=..., ...). All keyword "
      "arguments; an unknown key or a bad value is a ValueError naming it.");
  cls.def(py::init([](const py::kwargs& kw) {
    TrackConfig c;
    apply_fields(c, kw, track_config_fields(), "");
    return c;
  }));
  bind_fields(cls, "TrackConfig", &track_config_fields);
  cls.def(
      "with_overrides",
      [](const TrackConfig& self, const py::object& overrides, const std::string& prefix) {
        TrackConfig c = self;
        apply_fields(c, overrides, track_config_fields(), prefix);
        return c;
      },
      py::arg("overrides"), py::kw_only(), py::arg("prefix") = "track",
      "A copy with nested overrides applied ({'sigma_points': {'alpha': 0.3}}); an unknown key "
      "or a bad value is a ValueError naming the key path, prefix.key.subkey.");
}

/// The Python view of a TrackResult: numpy arrays built once.
struct PyTrackResult {
  py::object states, covs, has_fix, rejected, initialized, reinit, restarted, coasted, nis, error,
      level, inside, level_exact, nees, restarted_consistent, noise_scale;
  py::object d_err, credibility, credibility_exact, anees, fix_error;
  std::int64_t n_fixes = 0, n_rejected = 0, merges = 0, n_reinit = 0, n_flips = 0, n_restarts = 0;
  std::int64_t n_consistent_restarts = 0, longest_rejected_run = 0;
  double n_r = 0.0, track_to_fixes = 0.0, fix_to_fix = 0.0;
  FilterCounters counters;
  std::shared_ptr<const TrackResult> track;  // the C++ result, for evaluate_track
};

/// The Python view of a TrackEvaluation.
struct PyTrackEvaluation {
  py::object error, level, level_exact, nees, inside, credibility, credibility_exact;
  double d_err = 0.0, anees = 0.0, fix_error = 0.0;
};

PyTrackEvaluation to_python(const TrackEvaluation& e) {
  PyTrackEvaluation p;
  p.error = to_numpy(e.error);
  p.level = to_numpy(e.level);
  p.level_exact = to_numpy(e.level_exact);
  p.nees = to_numpy(e.nees);
  p.inside = to_numpy(e.inside);
  p.credibility = to_numpy(e.credibility);
  p.credibility_exact = to_numpy(e.credibility_exact);
  p.d_err = e.d_err;
  p.anees = e.anees;
  p.fix_error = e.fix_error;
  return p;
}

void ground_truth_fields(const TrackResult& r, PyTrackResult& p) {
  if (!r.has_ground_truth) {
    p.error = p.level = p.inside = p.d_err = p.credibility = py::none();
    p.level_exact = p.nees = p.credibility_exact = p.anees = p.fix_error = py::none();
    return;
  }
  p.error = to_numpy(r.error);
  p.level = to_numpy(r.level);
  p.inside = to_numpy(r.inside);
  p.d_err = py::float_(r.d_err);
  p.credibility = to_numpy(r.credibility);
  p.level_exact = to_numpy(r.level_exact);
  p.nees = to_numpy(r.nees);
  p.credibility_exact = to_numpy(r.credibility_exact);
  p.anees = py::float_(r.anees);
  p.fix_error = py::float_(r.fix_error);
}

PyTrackResult to_python(TrackResult&& result) {
  const auto shared = std::make_shared<const TrackResult>(std::move(result));
  const TrackResult& r = *shared;
  PyTrackResult p;
  p.track = shared;
  p.states = to_numpy(r.states);
  p.covs = stack_numpy(r.covs);
  p.has_fix = flags_to_numpy(r.has_fix);
  p.rejected = flags_to_numpy(r.rejected);
  p.initialized = flags_to_numpy(r.initialized);
  p.reinit = flags_to_numpy(r.reinit);
  p.coasted = flags_to_numpy(r.coasted);
  p.restarted = flags_to_numpy(r.restarted);
  p.n_restarts = r.n_restarts;
  p.restarted_consistent = flags_to_numpy(r.restarted_consistent);
  p.n_consistent_restarts = r.n_consistent_restarts;
  p.longest_rejected_run = r.longest_rejected_run;
  p.track_to_fixes = r.track_to_fixes;
  p.fix_to_fix = r.fix_to_fix;
  p.n_reinit = r.n_reinit;
  p.n_flips = r.n_flips;
  p.nis = to_numpy(r.nis);
  p.noise_scale = to_numpy(r.noise_scale);
  p.n_fixes = r.n_fixes;
  p.n_rejected = r.n_rejected;
  p.n_r = r.n_r;
  p.merges = r.merges;
  p.counters = r.counters;
  ground_truth_fields(r, p);
  return p;
}

// mixtures (N, K, 4) or (N, 4): K.
py::ssize_t mixture_components(const Array& mix, py::ssize_t n) {
  if (mix.ndim() == 3) {
    KSE_CHECK(mix.shape(0) == n && mix.shape(1) >= 1 && mix.shape(2) == 4,
              "mixtures: must have shape (N, K, 4) with N = " << n << ", got " << shape_str(mix));
    return mix.shape(1);
  }
  KSE_CHECK(
      mix.ndim() == 2 && mix.shape(0) == n && mix.shape(1) == 4,
      "mixtures: must have shape (N, K, 4) or (N, 4) with N = " << n << ", got " << shape_str(mix));
  return 1;
}

PyTrackResult run_track_py(const py::object& t_obj, const py::object& fixes_obj,
                           const py::object& mix_obj, const TrackConfig& config,
                           const py::object& gt_obj, const py::object& sigma_obj) {
  const Array t = as_array(t_obj, "t");
  KSE_CHECK(t.ndim() == 1, "t: must have shape (N,), got " << shape_str(t));
  const py::ssize_t n = t.shape(0);
  KSE_CHECK(n >= 1, "t: must have at least one time stamp");
  const Array fixes = as_array(fixes_obj, "fixes");
  KSE_CHECK(fixes.ndim() == 2 && fixes.shape(0) == n && fixes.shape(1) == 2,
            "fixes: must have shape (N, 2) = (" << n << ", 2), got " << shape_str(fixes));
  const Array mix = as_array(mix_obj, "mixtures");
  const py::ssize_t k = mixture_components(mix, n);
  Array gt;
  py::ssize_t gt_rows = 0;
  if (!gt_obj.is_none()) {
    gt = as_array(gt_obj, "ground_truth");
    KSE_CHECK(gt.ndim() == 2 && gt.shape(0) == n && gt.shape(1) == 2,
              "ground_truth: must have shape (N, 2) = (" << n << ", 2), got " << shape_str(gt));
    gt_rows = n;
  }
  Array sig;
  py::ssize_t sig_rows = 0;
  if (!sigma_obj.is_none()) {
    sig = as_array(sigma_obj, "error_sigma");
    KSE_CHECK(sig.ndim() == 1 && sig.shape(0) == n,
              "error_sigma: must have shape (N,) = (" << n << ",), got " << shape_str(sig));
    sig_rows = n;
  }
  const Eigen::Map<const Eigen::VectorXd> tm(t.data(), n);
  const Eigen::Map<const RowsX2> fm(fixes.data(), n, 2);
  const Eigen::Map<const RowsX4> mm(mix.data(), n * k, 4);
  const Eigen::Map<const RowsX2> gm(gt_rows ? gt.data() : nullptr, gt_rows, 2);
  const Eigen::Map<const Eigen::VectorXd> sm(sig_rows ? sig.data() : nullptr, sig_rows);
  TrackResult r;
  {
    py::gil_scoped_release release;
    r = run_track(tm, fm, mm, config, gm, sm);
  }
  return to_python(std::move(r));
}

PyTrackEvaluation evaluate_track_py(const PyTrackResult& result, const py::object& gt_obj) {
  KSE_CHECK(result.track, "result: must be a TrackResult of run_track");
  const TrackResult& r = *result.track;
  const auto n = static_cast<py::ssize_t>(r.states.rows());
  const Array gt = as_array(gt_obj, "ground_truth");
  KSE_CHECK(gt.ndim() == 2 && gt.shape(0) == n && gt.shape(1) == 2,
            "ground_truth: must have shape (N, 2) = (" << n << ", 2), got " << shape_str(gt));
  const Eigen::Map<const RowsX2> gm(gt.data(), n, 2);
  TrackEvaluation e;
  {
    py::gil_scoped_release release;
    e = evaluate_track(r, gm);
  }
  return to_python(e);
}

// position_nees of each row: errors (N, 2), covs (N, d, d), d >= 2 (the leading 2x2 block).
py::object position_nees_py(const py::object& errors_obj, const py::object& covs_obj) {
  const Array e = as_array(errors_obj, "errors");
  KSE_CHECK(e.ndim() == 2 && e.shape(1) == 2,
            "errors: must have shape (N, 2), got " << shape_str(e));
  const py::ssize_t n = e.shape(0);
  const Array p = as_array(covs_obj, "covs");
  KSE_CHECK(
      p.ndim() == 3 && p.shape(0) == n && p.shape(1) >= 2 && p.shape(1) == p.shape(2),
      "covs: must have shape (" << n << ", 2, 2) (or (N, d, d), d >= 2), got " << shape_str(p));
  const py::ssize_t d = n > 0 ? p.shape(1) : 2;
  Eigen::VectorXd out(n);
  {
    py::gil_scoped_release release;
    for (py::ssize_t i = 0; i < n; ++i) {
      const double* c = p.data() + i * d * d;
      const Mat2 cov = (Mat2() << c[0], c[1], c[d], c[d + 1]).finished();
      out(i) = position_nees(Vec2(e.data()[2 * i], e.data()[2 * i + 1]), cov);
    }
  }
  return to_numpy(out);
}

void bind_track_evaluation(py::module_& m) {
  py::class_<PyTrackEvaluation> cls(
      m, "TrackEvaluation",
      "The statistics of Table I of one track against its ground truth (evaluate_track): per "
      "step (N) error, level, level_exact, nees, inside (N, 3) at the initialised steps (0 at "
      "the others); d_err, credibility (3), credibility_exact (3), anees over the steps from the "
      "start on; fix_error (the raw fixes' d_err).");
  const std::pair<const char*, py::object PyTrackEvaluation::*> arrays[] = {
      {"error", &PyTrackEvaluation::error},
      {"level", &PyTrackEvaluation::level},
      {"level_exact", &PyTrackEvaluation::level_exact},
      {"nees", &PyTrackEvaluation::nees},
      {"inside", &PyTrackEvaluation::inside},
      {"credibility", &PyTrackEvaluation::credibility},
      {"credibility_exact", &PyTrackEvaluation::credibility_exact},
  };
  for (const auto& [name, member] : arrays) cls.def_readonly(name, member);
  cls.def_readonly("d_err", &PyTrackEvaluation::d_err);
  cls.def_readonly("anees", &PyTrackEvaluation::anees);
  cls.def_readonly("fix_error", &PyTrackEvaluation::fix_error);
  cls.def("__repr__", [](const PyTrackEvaluation& e) {
    std::ostringstream os;
    os << "TrackEvaluation(N=" << py::len(e.error) << ", d_err=" << e.d_err << ", anees=" << e.anees
       << ")";
    return os.str();
  });
  m.def("evaluate_track", &evaluate_track_py, py::arg("result"), py::arg("ground_truth"),
        "The statistics of Table I of a run_track result (with or without ground truth) against "
        "ground_truth (N, 2): the same numbers, bit for bit, as run_track with that ground truth "
        "(GIL released).");
  m.def("position_nees_batch", &position_nees_py, py::arg("errors"), py::arg("covs"),
        "Position NEES e^T P^-1 e per row of errors (N, 2) and covs (N, 2, 2) (or (N, d, d): "
        "the leading 2x2 block); singular P by the rule of kse.eval.nees_position (0 or +inf "
        "per zero-variance direction), NaN for a non-finite row (GIL released).");
}

void bind_track_result(py::module_& m) {
  py::class_<PyTrackResult> cls(m, "TrackResult", "Output of run_track, one row per time stamp.");
  const std::pair<const char*, py::object PyTrackResult::*> arrays[] = {
      {"states", &PyTrackResult::states},
      {"covs", &PyTrackResult::covs},
      {"has_fix", &PyTrackResult::has_fix},
      {"rejected", &PyTrackResult::rejected},
      {"initialized", &PyTrackResult::initialized},
      {"reinit", &PyTrackResult::reinit},
      {"coasted", &PyTrackResult::coasted},
      {"restarted", &PyTrackResult::restarted},
      {"restarted_consistent", &PyTrackResult::restarted_consistent},
      {"fix_error", &PyTrackResult::fix_error},
      {"level_exact", &PyTrackResult::level_exact},
      {"credibility_exact", &PyTrackResult::credibility_exact},
      {"nees", &PyTrackResult::nees},
      {"anees", &PyTrackResult::anees},
      {"nis", &PyTrackResult::nis},
      {"noise_scale", &PyTrackResult::noise_scale},
      {"error", &PyTrackResult::error},
      {"level", &PyTrackResult::level},
      {"inside", &PyTrackResult::inside},
      {"d_err", &PyTrackResult::d_err},
      {"credibility", &PyTrackResult::credibility},
  };
  for (const auto& [name, member] : arrays) cls.def_readonly(name, member);
  const std::pair<const char*, std::int64_t PyTrackResult::*> counts[] = {
      {"n_restarts", &PyTrackResult::n_restarts},
      {"n_reinit", &PyTrackResult::n_reinit},
      {"n_flips", &PyTrackResult::n_flips},
      {"n_fixes", &PyTrackResult::n_fixes},
      {"n_rejected", &PyTrackResult::n_rejected},
      {"merges", &PyTrackResult::merges},
      {"n_consistent_restarts", &PyTrackResult::n_consistent_restarts},
      {"longest_rejected_run", &PyTrackResult::longest_rejected_run},
  };
  for (const auto& [name, member] : counts) cls.def_readonly(name, member);
  cls.def_readonly("n_r", &PyTrackResult::n_r);
  cls.def_readonly("track_to_fixes", &PyTrackResult::track_to_fixes);
  cls.def_readonly("fix_to_fix", &PyTrackResult::fix_to_fix);
  cls.def_readonly("counters", &PyTrackResult::counters);
  cls.def("__repr__", [](const PyTrackResult& r) {
    std::ostringstream os;
    os << "TrackResult(N=" << py::len(r.states) << ", n_fixes=" << r.n_fixes << ", n_r=" << r.n_r
       << ", n_reinit=" << r.n_reinit << ", n_restarts=" << r.n_restarts;
    if (!r.d_err.is_none()) os << ", d_err=" << r.d_err.cast<double>();
    os << ")";
    return os.str();
  });
}

// detail::estimate_noise_scale over fixes z (N, 2) with one predicted-measurement Gaussian each
// (prior_mean (N, 2), prior_cov (N, 2, 2)) and a noise mixture (noise_weights (N, K),
// noise_covs (N, K, 2, 2), inertial).
double noise_scale_py(const py::object& z_obj, const py::object& mean_obj,
                      const py::object& cov_obj, const py::object& w_obj, const py::object& r_obj,
                      double lo, double hi) {
  const Array z = as_array(z_obj, "z"), mu = as_array(mean_obj, "prior_mean");
  const Array p = as_array(cov_obj, "prior_cov"), w = as_array(w_obj, "noise_weights");
  const Array r = as_array(r_obj, "noise_covs");
  KSE_CHECK(z.ndim() == 2 && z.shape(1) == 2, "z: must have shape (N, 2), got " << shape_str(z));
  const py::ssize_t n = z.shape(0);
  KSE_CHECK(mu.ndim() == 2 && mu.shape(0) == n && mu.shape(1) == 2,
            "prior_mean: must have shape (N, 2) with N = " << n << ", got " << shape_str(mu));
  KSE_CHECK(p.ndim() == 3 && p.shape(0) == n && p.shape(1) == 2 && p.shape(2) == 2,
            "prior_cov: must have shape (N, 2, 2) with N = " << n << ", got " << shape_str(p));
  KSE_CHECK(w.ndim() == 2 && w.shape(0) == n && w.shape(1) >= 1,
            "noise_weights: must have shape (N, K) with N = " << n << ", got " << shape_str(w));
  const py::ssize_t k = w.shape(1);
  KSE_CHECK(
      r.ndim() == 4 && r.shape(0) == n && r.shape(1) == k && r.shape(2) == 2 && r.shape(3) == 2,
      "noise_covs: must have shape (N, K, 2, 2) = (" << n << ", " << k << ", 2, 2), got "
                                                     << shape_str(r));
  for (const auto* a : {&z, &mu, &p, &w, &r}) check_finite(*a, "inputs");
  std::vector<Vec2> zs;
  std::vector<Gmm2> pred, noise;
  const auto mat = [](const double* d) { return (Mat2() << d[0], d[1], d[2], d[3]).finished(); };
  for (py::ssize_t i = 0; i < n; ++i) {
    zs.emplace_back(z.at(i, 0), z.at(i, 1));
    pred.push_back(Gmm2({1.0}, {Vec2(mu.at(i, 0), mu.at(i, 1))}, {mat(p.data(i, 0, 0))}));
    std::vector<double> wk;
    std::vector<Mat2> rk;
    for (py::ssize_t j = 0; j < k; ++j) {
      wk.push_back(w.at(i, j));
      rk.push_back(mat(r.data(i, j, 0, 0)));
    }
    noise.push_back(Gmm2(std::move(wk), std::move(rk)));
  }
  return noise_scale_estimate(zs, pred, noise, lo, hi);
}

}  // namespace

void bind_track(py::module_& m) {
  bind_track_config(m);
  bind_track_result(m);
  bind_track_evaluation(m);
  m.def("run_track", &run_track_py, py::arg("t"), py::arg("fixes"), py::arg("mixtures"),
        py::arg("config") = TrackConfig{}, py::arg("ground_truth") = py::none(),
        py::arg("error_sigma") = py::none(),
        "Filter a traversal: t (N), fixes (N, 2) NaN = no fix, mixtures (N, K, 4) car frame; "
        "error_sigma (N) m: each fix's time-correlated error part (isotropic), the mixture then "
        "being the white part (error_share must be 0).");
  m.def("noise_scale_estimate", &noise_scale_py, py::arg("z"), py::arg("prior_mean"),
        py::arg("prior_cov"), py::arg("noise_weights"), py::arg("noise_covs"), py::arg("lo") = 0.25,
        py::arg("hi") = 4.0,
        "The online noise scale's estimate (TrackConfig.noise_scale_window; docs/filters.md, "
        "'Noise scale'): the MAP s in [lo, hi] of fixes z (N, 2) under N(prior_mean, prior_cov "
        "+ s^2 R_k) mixed by noise_weights (N, K) over noise_covs (N, K, 2, 2), with 1 % uniform "
        "outliers over a 1 km disc and a log-normal prior on s (sigma ln 2).");
}

}  // namespace kse::py
