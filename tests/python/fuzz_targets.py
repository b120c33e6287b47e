# SPDX-License-Identifier: Apache-2.0
"""Hostile-input targets over kse's public bindings, shared by the property tests
(tests/python/test_properties.py, driven by hypothesis) and the fuzz counter
(scripts/fuzz_bindings.py, driven by a seeded numpy generator).

Every target draws finite arguments of the right Python type but of any magnitude (0, denormals,
1e-300 … 1e300, negative, huge integers, wrong shapes) through a ``Draw`` and calls one binding.
The contract checked: the call raises ValueError, or returns a result in which no float is NaN
(infinities are allowed only where a target says so, e.g. a log-density of -inf). Anything else
(TypeError, OverflowError, MemoryError, kse.NumericalError, a NaN) is a finding.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol

import numpy as np

import kse


class Draw(Protocol):
    def real(self) -> float: ...  # any finite float, hostile magnitudes included
    def small(self) -> float: ...  # a plausible physical value in [-50, 50]
    def positive(self) -> float: ...  # a plausible positive value in (0, 50]
    def integer(self) -> int: ...  # any int, including negatives and >= 2**31
    def choice(self, n: int) -> int: ...  # 0 .. n-1
    def prob(self) -> float: ...  # a probability-like value, edges and outside [0, 1] included


def _reals(d: Draw, shape: tuple[int, ...], hostile: bool) -> np.ndarray:
    n = int(np.prod(shape)) if shape else 1
    vals = [d.real() if hostile else d.small() for _ in range(n)]
    return np.asarray(vals, dtype=float).reshape(shape)


def _shape(d: Draw, good: tuple[int, ...]) -> tuple[int, ...]:
    """The right shape most of the time, otherwise a wrong one (extra axis, wrong length)."""
    r = d.choice(10)
    if r < 7:
        return good
    if r == 7:
        return (*good, 1)
    if r == 8 and good:
        return (good[0] + 1, *good[1:])
    return good[:-1] if good else (2,)


def _params_rows(d: Draw, k: int, hostile: bool) -> np.ndarray:
    """Mixture rows (w, sigma_x, sigma_y, rho): valid-looking or hostile."""
    w = np.asarray([abs(d.small()) + 1e-3 for _ in range(k)])
    w = w / w.sum()
    rows = np.c_[w, [d.positive() for _ in range(k)], [d.positive() for _ in range(k)], np.zeros(k)]
    rows[:, 3] = [min(0.99, max(-0.99, d.small() / 50)) for _ in range(k)]
    if hostile:
        i, j = d.choice(k), d.choice(4)
        rows[i, j] = d.real() if d.choice(2) else d.prob()
    return rows


def _unit(d: Draw, hostile: bool) -> np.ndarray:
    a = d.small()
    u = np.array([np.cos(a), np.sin(a)])
    return _reals(d, _shape(d, (2,)), True) if hostile and d.choice(3) == 0 else u


def _gmm2(d: Draw, hostile: bool) -> kse.Gmm2:
    return kse.Gmm2.from_params(_params_rows(d, 1 + d.choice(3), hostile))


def _cov(d: Draw, hostile: bool) -> np.ndarray:
    a, b = (d.real(), d.real()) if hostile else (d.positive(), d.positive())
    rho = d.prob() if hostile else min(0.99, max(-0.99, d.small() / 50))
    c = rho * np.sqrt(abs(a) * abs(b)) if np.isfinite(np.sqrt(abs(a) * abs(b))) else 0.0
    return np.array([[a, c], [c, b]])


# Each target: (name, call, allow_inf). call(d, hostile) performs one binding call.
Target = tuple[str, Callable[[Draw, bool], Any], bool]


def _gmm_targets() -> list[Target]:
    def gaussian(d: Draw, h: bool) -> Any:
        g = kse.Gaussian2(mean=_reals(d, _shape(d, (2,)), h), cov=_cov(d, h))
        return g.mean, g.cov

    def gmm2_log_pdf(d: Draw, h: bool) -> Any:
        return _gmm2(d, h).log_pdf(_reals(d, _shape(d, (2,)), True))

    def gmm2_sample(d: Draw, h: bool) -> Any:
        return _gmm2(d, h).sample(d.integer() % 100 if not h else d.integer(), seed=d.integer())

    def gmm2_ops(d: Draw, h: bool) -> Any:
        g = _gmm2(d, h)
        return (
            g.condense().cov,
            g.car_to_inertial(d.real()).covs,
            g.shifted(_reals(d, (2,), h)).means,
            g.marginal(_unit(d, h)).sigmas,
        )

    def gmm1(d: Draw, h: bool) -> Any:
        k = 1 + d.choice(3)
        w = np.full(k, 1.0 / k)
        if h:
            w[d.choice(k)] = d.prob()
        g = kse.Gmm1(weights=w, means=_reals(d, (k,), h), sigmas=np.abs(_reals(d, (k,), h)) + 1e-3)
        x = d.real()
        return g.pdf(x), g.cdf(x), g.sf(x), g.mean(), g.variance()

    def tail(d: Draw, h: bool) -> Any:
        g = kse.Gmm1(weights=[0.6, 0.4], means=[0.0, 0.0], sigmas=[d.positive(), d.positive()])
        return kse.tail_threshold(g, d.prob() if h else d.prob() / 2)

    def quantiles(d: Draw, h: bool) -> Any:
        p = d.prob()
        return kse.normal_quantile(p), kse.chi2_quantile(p), kse.chi2_cdf(d.real())

    def levels(d: Draw, h: bool) -> Any:
        g = _gmm2(d, h)
        e = _reals(d, _shape(d, (2,)), True)
        return kse.probability_level(g, e), kse.hpd_level(g, e)

    def chi2_gate(d: Draw, h: bool) -> Any:
        r = kse.chi2_gate(_reals(d, _shape(d, (2,)), True), _cov(d, h), d.prob())
        return r.d2, r.threshold, r.reject

    def gm_gates(d: Draw, h: bool) -> Any:
        nu = _reals(d, _shape(d, (2,)), True)
        a = kse.gm_gate(nu, _gmm2(d, h), _gmm2(d, False), d.prob())
        b = kse.mixture_chi2_gate(nu, _gmm2(d, h), kse.Gaussian2(cov=_cov(d, h)), d.prob())
        return a.distance, a.beta_meas, a.beta_pred, a.reject, b.d2, b.reject

    def batches(d: Draw, h: bool) -> Any:
        n, k = 1 + d.choice(4), 1 + d.choice(3)
        p = np.stack([_params_rows(d, k, h) for _ in range(n)])
        e = _reals(d, _shape(d, (n, 2)), True)
        return (
            kse.probability_level_batch(p, e),
            kse.hpd_level_batch(p, e),
            kse.condense_batch(p),
            kse.covs_from_params_batch(p),
            kse.mahalanobis2_batch(p, e),
            kse.log_pdf_batch(p, e),
        )

    def rotations(d: Draw, h: bool) -> Any:
        n = 1 + d.choice(4)
        covs = np.stack([_cov(d, h) for _ in range(n)])
        return kse.inertial_from_car(d.real()), kse.car_to_inertial_batch(covs, _reals(d, (n,), h))

    return [
        ("Gaussian2", gaussian, False),
        ("Gmm2.log_pdf", gmm2_log_pdf, True),
        ("Gmm2.sample", gmm2_sample, False),
        ("Gmm2 ops", gmm2_ops, False),
        ("Gmm1", gmm1, True),  # variance() overflows to +inf for |means| ~ 1e154 (documented)
        ("tail_threshold", tail, False),
        ("quantiles", quantiles, True),
        ("levels", levels, False),
        ("chi2_gate", chi2_gate, True),
        ("gm/mixture_chi2 gate", gm_gates, True),
        ("batch functions", batches, True),
        ("rotations", rotations, False),
    ]


def _filter_targets() -> list[Target]:
    def ctrv(d: Draw, h: bool) -> Any:
        s = _reals(d, _shape(d, (5,)), h)
        noise = kse.CtrvNoise(
            sigma_accel=d.positive() if not h else d.real(),
            sigma_yaw_accel=d.positive(),
            yaw_rate_tau=d.positive() if d.choice(2) else float("inf"),
        )
        dt = d.real() if h else abs(d.small()) * d.choice(2)
        return (
            kse.wrap_angle(d.real()),
            kse.ctrv_transition(s, dt, yaw_rate_tau=noise.yaw_rate_tau),
            kse.ctrv_process_noise(d.small(), dt, noise),
        )

    def options(d: Draw, h: bool) -> Any:
        sp = kse.SigmaPointParams(alpha=d.real() if h else 0.5, beta=2.0, kappa=0.0)
        go = kse.GsfOptions(max_components=d.integer(), prune_weight=d.prob())
        return repr(sp), repr(go)

    def ukf(d: Draw, h: bool) -> Any:
        f = kse.SquareRootUkf(_reals(d, (5,), h), np.diag(np.abs(_reals(d, (5,), h)) + 1e-6))
        f.predict(abs(d.real()) if h else d.positive() / 50, kse.CtrvNoise())
        info = f.update(_reals(d, _shape(d, (2,)), h), _cov(d, h))
        return f.state, f.cov, info.nis

    def config(d: Draw, h: bool) -> Any:
        c = kse.TrackConfig(
            filter=["spf", "gsf"][d.choice(2)],
            gating=["none", "chi2", "gm", "mixture_chi2"][d.choice(4)],
            reject_level=d.prob(),
            gsf={"max_components": d.integer() if h else 3},
            max_predict_dt=d.real() if h else 0.2,
            error_share=d.prob() if h else 0.0,
            error_tau=d.real() if h else 10.0,
            lost_rejections=d.integer() if h else 10,
            max_speed=d.real() if h else 60.0,
        )
        return repr(c)

    def run_track(d: Draw, h: bool) -> Any:
        n = 2 + d.choice(30)
        t = np.cumsum(np.abs(_reals(d, (n,), h)) + 1e-3) if h else np.arange(n) * 0.1
        fixes = _reals(d, _shape(d, (n, 2)), h) + np.c_[np.arange(n), np.zeros(n)]
        mix = np.stack([_params_rows(d, 3, h) for _ in range(n)])
        cfg = kse.TrackConfig(
            filter=["spf", "gsf"][d.choice(2)],
            gating=["none", "chi2", "gm", "mixture_chi2"][d.choice(4)],
            reject_level=0.01,
            error_share=0.5 * d.choice(2),
        )
        res = kse.run_track(t, fixes, mix, cfg)
        return res.states, res.covs

    return [
        ("ctrv", ctrv, False),
        ("options", options, False),
        ("SquareRootUkf", ukf, True),
        ("TrackConfig", config, False),
        ("run_track", run_track, False),
    ]


def _dkpm_targets() -> list[Target]:
    def build(d: Draw, h: bool) -> Any:
        n = d.choice(6)
        w, hh = (d.integer(), d.integer()) if h else (64, 48)
        kq = np.abs(_reals(d, _shape(d, (n, 2)), h)) % 40
        kr = np.abs(_reals(d, (n, 2), h)) % 40
        sc = _reals(d, (n,), h)
        labels = np.zeros((48, 64), dtype=np.uint8)
        rows, mask, _ = kse.build_dkpm(
            kq, kr, sc, (w, hh), (64, 48), labels_q=labels, labels_r=labels, len=8
        )
        return rows, mask

    def lookup(d: Draw, h: bool) -> Any:
        labels = np.full((8, 8), d.choice(20), dtype=np.uint8)
        kp = np.abs(_reals(d, _shape(d, (3, 2)), h))
        kp = kp if h else kp % 7.0
        return kse.lookup_classes(labels, kp, image_size=(8, 8))

    def classes(d: Draw, h: bool) -> Any:
        lab = d.integer()
        return kse._core.is_dynamic_class(lab), kse._core.class_encoding_index(lab)

    return [
        ("build_dkpm", build, False),
        ("lookup_classes", lookup, False),
        ("classes", classes, False),
    ]


def targets() -> list[Target]:
    return _gmm_targets() + _filter_targets() + _dkpm_targets()


def _floats(x: Any, out: list[float]) -> None:
    if isinstance(x, (bool, int, str)) or x is None:
        return
    if isinstance(x, float):
        out.append(x)
    elif isinstance(x, (tuple, list)):
        for v in x:
            _floats(v, out)
    elif isinstance(x, np.ndarray) and x.dtype.kind == "f":
        out.extend(x.ravel().tolist())


def outcome(call: Callable[[Draw, bool], Any], d: Draw, hostile: bool, allow_inf: bool) -> str:
    """'ok', 'ValueError', or a finding: 'nan', 'inf' or the exception type's name."""
    try:
        with np.errstate(all="ignore"):  # the targets' own arithmetic on hostile values
            result = call(d, hostile)
    except ValueError:
        return "ValueError"
    except Exception as exc:  # noqa: BLE001 - the point is to classify every exception
        return type(exc).__name__
    vals: list[float] = []
    _floats(result, vals)
    a = np.asarray(vals, dtype=float)
    if np.isnan(a).any():
        return "nan"
    if not allow_inf and np.isinf(a).any():
        return "inf"
    return "ok"
