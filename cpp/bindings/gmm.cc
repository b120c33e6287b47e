// SPDX-License-Identifier: Apache-2.0
// Python bindings of kse/gmm.h: Gaussian2, Gmm1, Gmm2, thresholds, gates and the batched calls.
#include "kse/gmm.h"

#include <cmath>
#include <sstream>
#include <string>
#include <vector>

#include "common.h"
#include "kse/errors.h"

namespace kse::py {
namespace {

Vec2 to_vec2(const py::handle& h, const char* name) { return fixed_arg<2>(h, name); }
Mat2 to_mat2(const py::handle& h, const char* name) { return fixed_arg<2, 2>(h, name); }

// params (N, K, 4) -> array viewed as (N, 4K).
Array params_array(const py::handle& h, Eigen::Index* n, Eigen::Index* k) {
  Array a = as_array(h, "params");
  KSE_CHECK(
      a.ndim() == 3 && a.shape(2) == 4 && a.shape(1) >= 1,
      "params: must have shape (N, K, 4) rows (w, sigma_x, sigma_y, rho), got " << shape_str(a));
  *n = a.shape(0);
  *k = a.shape(1);
  return a;
}

Array points_array(const py::handle& h, const char* name, Eigen::Index n) {
  Array a = as_array(h, name);
  KSE_CHECK(a.ndim() == 2 && a.shape(0) == n && a.shape(1) == 2,
            name << ": must have shape (" << n << ", 2), got " << shape_str(a));
  return a;
}

// f applied to a float (-> float) or to every element of an array (-> array of its shape).
template <typename F>
py::object elementwise(const py::object& x, F f) {
  const Array a = as_array(x, "x");
  if (a.ndim() == 0) return py::float_(f(a.data()[0]));
  py::array_t<double> out(std::vector<py::ssize_t>(a.shape(), a.shape() + a.ndim()));
  double* o = out.mutable_data();
  for (py::ssize_t i = 0; i < a.size(); ++i) o[i] = f(a.data()[i]);
  return std::move(out);
}

std::string fmt(double x) {
  std::ostringstream os;
  os.precision(6);
  os << x;
  return os.str();
}

std::string list_str(const std::vector<double>& v) {
  std::string s = "[";
  for (size_t i = 0; i < v.size(); ++i) s += (i ? ", " : "") + fmt(v[i]);
  return s + "]";
}

std::string vec2_str(const Vec2& v) { return "[" + fmt(v.x()) + ", " + fmt(v.y()) + "]"; }

std::string mat2_str(const Mat2& m) {
  return "[[" + fmt(m(0, 0)) + ", " + fmt(m(0, 1)) + "], [" + fmt(m(1, 0)) + ", " + fmt(m(1, 1)) +
         "]]";
}

Gaussian2 make_gaussian(const py::handle& mean, const py::handle& cov) {
  Gaussian2 g;
  if (!mean.is_none()) g.mean = to_vec2(mean, "mean");
  if (!cov.is_none()) g.cov = to_mat2(cov, "cov");
  // Validate the covariance through the mixture constructor, but name the argument "cov".
  try {
    (void)Gmm2::from_gaussian(g);
  } catch (const InvalidArgument& e) {
    std::string msg = e.what();
    if (msg.rfind("covs[0]", 0) == 0) msg = "cov" + msg.substr(7);
    throw InvalidArgument(msg);
  }
  return g;
}

Gmm2 make_gmm2(const py::handle& weights, const py::handle& covs, const py::handle& means) {
  std::vector<double> w = vector_arg(weights, "weights");
  const Array c = as_array(covs, "covs");
  KSE_CHECK(c.ndim() == 3 && c.shape(1) == 2 && c.shape(2) == 2,
            "covs: must have shape (K, 2, 2), got " << shape_str(c));
  KSE_CHECK(c.shape(0) == static_cast<py::ssize_t>(w.size()),
            "covs: must have one matrix per weight (" << w.size() << "), got " << c.shape(0));
  std::vector<Mat2> cv(w.size());
  using RowMat2 = Eigen::Matrix<double, 2, 2, Eigen::RowMajor>;
  for (size_t i = 0; i < w.size(); ++i) cv[i] = Eigen::Map<const RowMat2>(c.data() + 4 * i);
  if (means.is_none()) return Gmm2(std::move(w), std::move(cv));
  const Array m = as_array(means, "means");
  KSE_CHECK(m.ndim() == 2 && m.shape(0) == static_cast<py::ssize_t>(w.size()) && m.shape(1) == 2,
            "means: must have shape (" << w.size() << ", 2), got " << shape_str(m));
  std::vector<Vec2> mv(w.size());
  const auto mm = rows_view(m, m.shape(0), 2);
  for (size_t i = 0; i < w.size(); ++i) mv[i] = mm.row(static_cast<Eigen::Index>(i)).transpose();
  return Gmm2(std::move(w), std::move(mv), std::move(cv));
}

std::string gmm1_repr(const Gmm1& g) {
  return "Gmm1(weights=" + list_str(g.weights()) + ", means=" + list_str(g.means()) +
         ", sigmas=" + list_str(g.sigmas()) + ")";
}

std::string gmm2_repr(const Gmm2& g) {
  std::string means = "[", covs = "[";
  bool zero = true;
  for (int i = 0; i < g.size(); ++i) {
    means += (i ? ", " : "") + vec2_str(g.means()[i]);
    covs += (i ? ", " : "") + mat2_str(g.covs()[i]);
    zero = zero && g.means()[i].isZero();
  }
  return "Gmm2(weights=" + list_str(g.weights()) + ", covs=" + covs + "]" +
         (zero ? std::string() : ", means=" + means + "]") + ")";
}

void bind_gaussian_and_gmm1(py::module_& m) {
  // ---- Gaussian2 --------------------------------------------------------------------------------
  py::class_<Gaussian2>(m, "Gaussian2", "One 2-D Gaussian N(mean, cov).")
      .def(py::init([](const py::object& mean, const py::object& cov) {
             return make_gaussian(mean, cov);
           }),
           py::kw_only(), py::arg("mean") = py::none(), py::arg("cov") = py::none(),
           "Defaults: mean 0, cov identity. Raises ValueError unless cov is SPD and all finite.")
      .def_property_readonly("mean", [](const Gaussian2& g) { return to_numpy(g.mean); })
      .def_property_readonly("cov", [](const Gaussian2& g) { return to_numpy(g.cov); })
      .def("__repr__", [](const Gaussian2& g) {
        return "Gaussian2(mean=" + vec2_str(g.mean) + ", cov=" + mat2_str(g.cov) + ")";
      });

  // ---- Gmm1 -------------------------------------------------------------------------------------
  py::class_<Gmm1>(m, "Gmm1", "1-D Gaussian mixture sum_k w_k N(mean_k, sigma_k^2) (eq. 13).")
      .def(py::init([](const py::object& w, const py::object& mu, const py::object& s) {
             std::vector<double> wv = vector_arg(w, "weights");
             std::vector<double> sv = vector_arg(s, "sigmas");
             std::vector<double> mv =
                 mu.is_none() ? std::vector<double>(wv.size(), 0.0) : vector_arg(mu, "means");
             return Gmm1(std::move(wv), std::move(mv), std::move(sv));
           }),
           py::kw_only(), py::arg("weights"), py::arg("means") = py::none(), py::arg("sigmas"),
           "Means default to 0. Raises ValueError on invalid weights, sigmas or sizes.")
      .def_property_readonly("size", &Gmm1::size)
      .def("__len__", &Gmm1::size)
      .def_property_readonly("weights", [](const Gmm1& g) { return to_numpy(g.weights()); })
      .def_property_readonly("means", [](const Gmm1& g) { return to_numpy(g.means()); })
      .def_property_readonly("sigmas", [](const Gmm1& g) { return to_numpy(g.sigmas()); })
      .def(
          "pdf",
          [](const Gmm1& g, const py::object& x) {
            return elementwise(x, [&g](double v) { return g.pdf(v); });
          },
          py::arg("x"), "Density at x (float or array).")
      .def(
          "cdf",
          [](const Gmm1& g, const py::object& x) {
            return elementwise(x, [&g](double v) { return g.cdf(v); });
          },
          py::arg("x"), "P(X <= x), accurate in the lower tail.")
      .def(
          "sf",
          [](const Gmm1& g, const py::object& x) {
            return elementwise(x, [&g](double v) { return g.sf(v); });
          },
          py::arg("x"), "P(X > x), accurate in the upper tail.")
      .def("mean", &Gmm1::mean)
      .def("variance", &Gmm1::variance)
      .def("__repr__", &gmm1_repr);
}

void bind_gmm2(py::module_& m) {
  // ---- Gmm2 -------------------------------------------------------------------------------------
  py::class_<Gmm2>(m, "Gmm2", "2-D Gaussian mixture sum_k w_k N(mean_k, cov_k) (eqs. 3-5).")
      .def(py::init([](const py::object& w, const py::object& c, const py::object& mu) {
             return make_gmm2(w, c, mu);
           }),
           py::kw_only(), py::arg("weights"), py::arg("covs"), py::arg("means") = py::none(),
           "weights (K,), covs (K, 2, 2), means (K, 2) or None for zero means.")
      .def_static(
          "from_params",
          [](const py::object& params) {
            const Array a = as_array(params, "params");
            KSE_CHECK(a.ndim() == 2 && a.shape(1) == 4,
                      "params: must have shape (K, 4) rows (w, sigma_x, sigma_y, rho), got "
                          << shape_str(a));
            const Eigen::MatrixXd p = rows_view(a, a.shape(0), 4);
            return Gmm2::from_params(p);
          },
          py::arg("params"), "From KSE-Net rows (K, 4) = (w, sigma_x, sigma_y, rho) (eq. 4).")
      .def_static("from_gaussian", &Gmm2::from_gaussian, py::arg("g"))
      .def_property_readonly("size", &Gmm2::size)
      .def("__len__", &Gmm2::size)
      .def_property_readonly("weights", [](const Gmm2& g) { return to_numpy(g.weights()); })
      .def_property_readonly("means", [](const Gmm2& g) { return stack_numpy(g.means()); })
      .def_property_readonly("covs", [](const Gmm2& g) { return stack_numpy(g.covs()); })
      .def(
          "log_pdf",
          [](const Gmm2& g, const py::object& x) -> py::object {
            const Array a = as_array(x, "x");
            if (a.ndim() == 1) return py::float_(g.log_pdf(to_vec2(a, "x")));
            KSE_CHECK(a.ndim() == 2 && a.shape(1) == 2,
                      "x: must have shape (2,) or (N, 2), got " << shape_str(a));
            check_finite(a, "x");
            const auto xm = rows_view(a, a.shape(0), 2);
            Eigen::VectorXd out;
            {
              py::gil_scoped_release release;
              const Eigen::MatrixXd xmat = xm;
              out = g.log_pdf(Eigen::Ref<const Eigen::MatrixXd>(xmat));
            }
            return to_numpy(out);
          },
          py::arg("x"), "log p(x) for one point (2,) -> float or rows (N, 2) -> (N,).")
      .def(
          "sample",
          [](const Gmm2& g, const py::object& n_obj, const py::object& seed_obj) {
            const int n = static_cast<int>(int_arg(n_obj, "n", 0, 100'000'000));
            const std::uint64_t seed = seed_arg(seed_obj, "seed");
            Eigen::MatrixXd s;
            {
              py::gil_scoped_release release;
              s = g.sample(n, seed);
            }
            const RowMatrixXd r = s;
            return reshaped(r, {static_cast<py::ssize_t>(n), 2});
          },
          py::arg("n"), py::arg("seed") = 0, "n samples (n, 2), reproducible for a given seed.")
      .def("condense", &Gmm2::condense,
           "One Gaussian with the same first two moments (eq. 9; with means, the general form).")
      .def(
          "transformed",
          [](const Gmm2& g, const py::object& R) { return g.transformed(to_mat2(R, "R")); },
          py::arg("R"), "The mixture of R x: means R mu_k, covariances R S_k R^T.")
      .def("car_to_inertial", &Gmm2::car_to_inertial, py::arg("heading"),
           "Car frame -> inertial frame with heading theta (rad, CCW from east).")
      .def(
          "shifted",
          [](const Gmm2& g, const py::object& off) { return g.shifted(to_vec2(off, "offset")); },
          py::arg("offset"), "The same mixture with means + offset.")
      .def(
          "marginal",
          [](const Gmm2& g, const py::object& d) { return g.marginal(to_vec2(d, "d")); },
          py::arg("d"), "1-D marginal along the unit direction d (eq. 13), centred on the mean.")
      .def("__repr__", &gmm2_repr);
}

void bind_functions(py::module_& m) {
  // ---- functions ---------------------------------------------------------------------------
  m.def("tail_threshold", &tail_threshold, py::arg("p"), py::arg("tail"),
        "beta with integral_beta^inf p(x) dx = tail (eq. 14), 0 < tail < 0.5.");
  m.def("normal_quantile", &normal_quantile, py::arg("p"),
        "Standard normal quantile Phi^-1(p) (like scipy.special.ndtri), 0 < p < 1.");
  m.def(
      "inertial_from_car", [](double h) { return to_numpy(inertial_from_car(h)); },
      py::arg("heading"), "M(theta) = [[sin, cos], [-cos, sin]]: p_inertial = M p_car.");
  m.def(
      "probability_level",
      [](const Gaussian2& g, const py::object& e) { return probability_level(g, to_vec2(e, "e")); },
      py::arg("g"), py::arg("e"), "chi2_2 cdf of the Mahalanobis distance of e under g.");
  m.def(
      "probability_level",
      [](const Gmm2& g, const py::object& e) { return probability_level(g, to_vec2(e, "e")); },
      py::arg("g"), py::arg("e"),
      "Mass of the marginal along e - mean within +-|e - mean| (GM marginalised).");
  m.def(
      "hpd_level",
      [](const Gaussian2& g, const py::object& x) { return hpd_level(g, to_vec2(x, "x")); },
      py::arg("g"), py::arg("x"),
      "HPD level of x under one Gaussian: 1 - exp(-d^2 / 2), d^2 the Mahalanobis distance.");
  m.def(
      "hpd_level", [](const Gmm2& g, const py::object& x) { return hpd_level(g, to_vec2(x, "x")); },
      py::arg("g"), py::arg("x"),
      "Exact HPD level of x: the mass P[p(Y) >= p(x)] of the highest-density region whose boundary "
      "passes through x (deterministic quadrature, uniform on [0, 1] for x drawn from g).");
  m.def(
      "chi2_quantile",
      [](double p, const py::object& nu) {
        return chi2_quantile(p, static_cast<int>(int_arg(nu, "nu", 1, 1'000'000)));
      },
      py::arg("p"), py::arg("nu") = 2, "x with P(chi2_nu <= x) = p, 0 <= p < 1.");
  m.def(
      "chi2_cdf",
      [](double x, const py::object& nu) {
        return chi2_cdf(x, static_cast<int>(int_arg(nu, "nu", 1, 1'000'000)));
      },
      py::arg("x"), py::arg("nu") = 2, "P(chi2_nu <= x).");
}

void bind_gates(py::module_& m) {
  py::class_<Chi2GateResult>(m, "Chi2GateResult", "Result of chi2 gating (eq. 12).")
      .def_readonly("d2", &Chi2GateResult::d2)
      .def_readonly("threshold", &Chi2GateResult::threshold)
      .def_readonly("reject", &Chi2GateResult::reject)
      .def("__repr__", [](const Chi2GateResult& r) {
        return "Chi2GateResult(d2=" + fmt(r.d2) + ", threshold=" + fmt(r.threshold) +
               ", reject=" + (r.reject ? "True" : "False") + ")";
      });
  py::class_<GmGateResult>(m, "GmGateResult", "Result of GM gating (eq. 15).")
      .def_readonly("distance", &GmGateResult::distance)
      .def_readonly("beta_meas", &GmGateResult::beta_meas)
      .def_readonly("beta_pred", &GmGateResult::beta_pred)
      .def_readonly("reject", &GmGateResult::reject)
      .def("__repr__", [](const GmGateResult& r) {
        return "GmGateResult(distance=" + fmt(r.distance) + ", beta_meas=" + fmt(r.beta_meas) +
               ", beta_pred=" + fmt(r.beta_pred) + ", reject=" + (r.reject ? "True" : "False") +
               ")";
      });
  m.def(
      "chi2_gate",
      [](const py::object& nu, const py::object& S, double level) {
        return chi2_gate(to_vec2(nu, "innovation"), to_mat2(S, "S"), level);
      },
      py::arg("innovation"), py::arg("S"), py::arg("reject_level"),
      "chi2 gate (eq. 12) of the innovation with covariance S at rejection level 1 - alpha.");
  m.def(
      "gm_gate",
      [](const py::object& nu, const Gmm2& meas, const Gmm2& pred, double level) {
        return gm_gate(to_vec2(nu, "innovation"), meas, pred, level);
      },
      py::arg("innovation"), py::arg("measurement"), py::arg("predicted"), py::arg("reject_level"),
      "GM gate (eq. 15): reject when |innovation| > beta_meas + beta_pred.");
  m.def(
      "gm_gate",
      [](const py::object& nu, const Gmm2& meas, const Gaussian2& pred, double level) {
        return gm_gate(to_vec2(nu, "innovation"), meas, pred, level);
      },
      py::arg("innovation"), py::arg("measurement"), py::arg("predicted"), py::arg("reject_level"));
  m.def(
      "mixture_chi2_gate",
      [](const py::object& nu, const Gmm2& meas, const Gmm2& pred, double level) {
        return mixture_chi2_gate(to_vec2(nu, "innovation"), meas, pred, level);
      },
      py::arg("innovation"), py::arg("measurement"), py::arg("predicted"), py::arg("reject_level"),
      "Mixture chi2 gate: reject when the innovation lies outside the (1 - level) chi2 region of "
      "every (prediction x measurement) pair component; false-rejection rate <= level on data from "
      "the mixture (d2 = the smallest pair distance).");
  m.def(
      "mixture_chi2_gate",
      [](const py::object& nu, const Gmm2& meas, const Gaussian2& pred, double level) {
        return mixture_chi2_gate(to_vec2(nu, "innovation"), meas, pred, level);
      },
      py::arg("innovation"), py::arg("measurement"), py::arg("predicted"), py::arg("reject_level"));
}

void bind_batched_levels(py::module_& m) {
  // ---- batched (GIL released) ----------------------------------------------------------------
  m.def(
      "tail_threshold_batch",
      [](const py::object& w, const py::object& mu, const py::object& s, double tail) {
        const Array wa = as_array(w, "weights");
        KSE_CHECK(wa.ndim() == 2, "weights: must have shape (N, K), got " << shape_str(wa));
        const Array sa = as_array(s, "sigmas");
        KSE_CHECK(sa.ndim() == 2 && sa.shape(0) == wa.shape(0) && sa.shape(1) == wa.shape(1),
                  "sigmas: must have the shape of weights " << shape_str(wa) << ", got "
                                                            << shape_str(sa));
        Array ma = mu.is_none() ? Array({wa.shape(0), wa.shape(1)}) : as_array(mu, "means");
        if (mu.is_none()) std::fill(ma.mutable_data(), ma.mutable_data() + ma.size(), 0.0);
        KSE_CHECK(
            ma.ndim() == 2 && ma.shape(0) == wa.shape(0) && ma.shape(1) == wa.shape(1),
            "means: must have the shape of weights " << shape_str(wa) << ", got " << shape_str(ma));
        const Eigen::Index n = wa.shape(0), k = wa.shape(1);
        Eigen::VectorXd out;
        {
          py::gil_scoped_release release;
          out = tail_threshold_batch(rows_view(wa, n, k), rows_view(ma, n, k), rows_view(sa, n, k),
                                     tail);
        }
        return to_numpy(out);
      },
      py::arg("weights"), py::arg("means"), py::arg("sigmas"), py::arg("tail"),
      "beta of eq. (14) per row of (N, K) weights, means (None = 0) and sigmas -> (N,).");

  m.def(
      "probability_level_batch",
      [](const py::object& params, const py::object& errors) {
        Eigen::Index n, k;
        const Array p = params_array(params, &n, &k);
        const Array e = points_array(errors, "errors", n);
        Eigen::VectorXd out;
        {
          py::gil_scoped_release release;
          out = probability_level_batch(rows_view(p, n, 4 * k), rows_view(e, n, 2));
        }
        return to_numpy(out);
      },
      py::arg("params"), py::arg("errors"),
      "GM-marginalised probability level of errors (N, 2) under KSE-Net params (N, K, 4).");
  m.def(
      "hpd_level_batch",
      [](const py::object& params, const py::object& errors) {
        Eigen::Index n, k;
        const Array p = params_array(params, &n, &k);
        const Array e = points_array(errors, "errors", n);
        Eigen::VectorXd out;
        {
          py::gil_scoped_release release;
          out = hpd_level_batch(rows_view(p, n, 4 * k), rows_view(e, n, 2));
        }
        return to_numpy(out);
      },
      py::arg("params"), py::arg("errors"),
      "Exact HPD level of errors (N, 2) under KSE-Net params (N, K, 4) -> (N,).");
}

void bind_batched_covs(py::module_& m) {
  m.def(
      "condense_batch",
      [](const py::object& params) {
        Eigen::Index n, k;
        const Array p = params_array(params, &n, &k);
        RowMatrixXd out;
        {
          py::gil_scoped_release release;
          out = condense_batch(rows_view(p, n, 4 * k));
        }
        return reshaped(out, {static_cast<py::ssize_t>(n), 2, 2});
      },
      py::arg("params"), "Condensed covariances (eq. 9) of KSE-Net params (N, K, 4) -> (N, 2, 2).");
  m.def(
      "mahalanobis2_batch",
      [](const py::object& params, const py::object& errors) {
        Eigen::Index n, k;
        const Array p = params_array(params, &n, &k);
        const Array e = points_array(errors, "errors", n);
        Eigen::VectorXd out;
        {
          py::gil_scoped_release release;
          out = mahalanobis2_batch(rows_view(p, n, 4 * k), rows_view(e, n, 2));
        }
        return to_numpy(out);
      },
      py::arg("params"), py::arg("errors"),
      "d^2 of errors (N, 2) under the condensed covariances of params (N, K, 4) (eq. 17).");
  m.def(
      "log_pdf_batch",
      [](const py::object& params, const py::object& x) {
        Eigen::Index n, k;
        const Array p = params_array(params, &n, &k);
        const Array xa = points_array(x, "x", n);
        Eigen::VectorXd out;
        {
          py::gil_scoped_release release;
          out = log_pdf_batch(rows_view(p, n, 4 * k), rows_view(xa, n, 2));
        }
        return to_numpy(out);
      },
      py::arg("params"), py::arg("x"), "log p_i(x_i) for params (N, K, 4), x (N, 2) -> (N,).");
  m.def(
      "covs_from_params_batch",
      [](const py::object& params) {
        Eigen::Index n, k;
        const Array p = params_array(params, &n, &k);
        RowMatrixXd out;
        {
          py::gil_scoped_release release;
          out = covs_from_params_batch(rows_view(p, n, 4 * k));
        }
        return reshaped(out, {static_cast<py::ssize_t>(n), static_cast<py::ssize_t>(k), 2, 2});
      },
      py::arg("params"), "R_k of eq. (4) for params (N, K, 4) -> (N, K, 2, 2).");
}

void bind_car_to_inertial(py::module_& m) {
  m.def(
      "car_to_inertial_batch",
      [](const py::object& covs, const py::object& headings) {
        Array c = as_array(covs, "covs");
        if (c.ndim() == 3 && c.shape(2) == 4) {  // KSE-Net params (N, K, 4)
          Eigen::Index n, k;
          const Array p = params_array(c, &n, &k);
          const RowMatrixXd cv = covs_from_params_batch(rows_view(p, n, 4 * k));
          c = as_array(
              reshaped(cv, {static_cast<py::ssize_t>(n), static_cast<py::ssize_t>(k), 2, 2}),
              "covs");
        }
        KSE_CHECK(c.ndim() >= 3 && c.ndim() <= 4 && c.shape(c.ndim() - 1) == 2 &&
                      c.shape(c.ndim() - 2) == 2,
                  "covs: must have shape (N, 2, 2), (N, K, 2, 2) or params (N, K, 4), got "
                      << shape_str(c));
        const Array h = as_array(headings, "headings");
        const Eigen::Index n = c.shape(0), k = c.ndim() == 4 ? c.shape(1) : 1;
        KSE_CHECK(h.ndim() == 1 && h.shape(0) == n,
                  "headings: must have shape (" << n << ",), got " << shape_str(h));
        Eigen::VectorXd hv(n * k);
        for (Eigen::Index i = 0; i < n; ++i) hv.segment(i * k, k).setConstant(h.data()[i]);
        RowMatrixXd out;
        {
          py::gil_scoped_release release;
          out = car_to_inertial_batch(rows_view(c, n * k, 4), hv);
        }
        std::vector<py::ssize_t> shape(c.shape(), c.shape() + c.ndim());
        return reshaped(out, shape);
      },
      py::arg("covs"), py::arg("headings"),
      "Inertial covariances M(theta_i) C M(theta_i)^T for covs (N, 2, 2) or (N, K, 2, 2), or for "
      "KSE-Net params (N, K, 4) (-> (N, K, 2, 2)), with headings (N,). Row errors name the "
      "flattened index i * K + k.");
}

}  // namespace

void bind_gmm(py::module_& m) {
  bind_gaussian_and_gmm1(m);
  bind_gmm2(m);
  bind_functions(m);
  bind_gates(m);
  bind_batched_levels(m);
  bind_batched_covs(m);
  bind_car_to_inertial(m);
}

}  // namespace kse::py
