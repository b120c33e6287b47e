# SPDX-License-Identifier: Apache-2.0
"""The online noise scale of the fixes (TrackConfig.noise_scale_window; docs/filters.md, "Noise
scale", issue 32): the estimator against a scipy maximisation of the same posterior written
independently, its consistency on fixes drawn at a known scale, its robustness to far outliers,
and the runner's scale on drives whose model states sigma 2.5x too small or too large."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import optimize, special, stats

import kse

#: The noise mixture of every fix (inertial): K = 3, the weights and shapes of a KSE-Net output.
W = np.array([0.6, 0.3, 0.1])
R = np.array([[[2.0, 0.3], [0.3, 4.0]], [[8.0, -1.0], [-1.0, 12.0]], [[60.0, 5.0], [5.0, 90.0]]])
OUTLIER_SHARE, OUTLIER_RADIUS, PRIOR_SIGMA = 0.01, 1000.0, math.log(2.0)


def draw(rng: np.random.Generator, n: int, scale: float, p: float = 1.0) -> dict[str, np.ndarray]:
    """n fixes: predicted mean 0 with covariance p I, the fix = prediction error + scale x noise
    drawn from the mixture."""
    comp = rng.choice(3, size=n, p=W)
    noise = np.array([rng.multivariate_normal([0, 0], R[c]) for c in comp])
    z = rng.normal(0, math.sqrt(p), (n, 2)) + scale * noise
    return {
        "z": z,
        "prior_mean": np.zeros((n, 2)),
        "prior_cov": np.repeat(p * np.eye(2)[None], n, 0),
        "noise_weights": np.repeat(W[None], n, 0),
        "noise_covs": np.repeat(R[None], n, 0),
    }


def scipy_map(s: dict[str, np.ndarray], lo: float = 0.25, hi: float = 4.0) -> float:
    """The same posterior with scipy.stats and scipy.special.logsumexp, maximised by a dense grid
    and fminbound."""
    log_u = math.log(OUTLIER_SHARE) - math.log(math.pi * OUTLIER_RADIUS**2)

    def neg(x: float) -> float:
        s2 = math.exp(2 * x)
        f = 0.5 * (x / PRIOR_SIGMA) ** 2
        keys = ("z", "prior_mean", "prior_cov", "noise_weights", "noise_covs")
        for z, m, p, w, r in zip(*(s[k] for k in keys), strict=True):
            terms = [
                math.log(w[k] * (1 - OUTLIER_SHARE))
                + stats.multivariate_normal(m, p + s2 * r[k]).logpdf(z)
                for k in range(3)
            ]
            f -= special.logsumexp([*terms, log_u])
        return f

    xs = np.linspace(math.log(lo), math.log(hi), 401)
    best = xs[int(np.argmin([neg(x) for x in xs]))]
    step = xs[1] - xs[0]
    x = optimize.fminbound(neg, max(best - step, xs[0]), min(best + step, xs[-1]), xtol=1e-10)
    return math.exp(x)


@pytest.mark.parametrize(("seed", "scale", "n"), [(0, 1.0, 12), (1, 2.5, 20), (2, 0.4, 20),
                                                  (3, 3.9, 5), (4, 0.3, 3)])  # fmt: skip
def test_the_estimate_is_the_posterior_maximum(seed: int, scale: float, n: int) -> None:
    """libkse's grid + golden-section maximum equals scipy's to 1e-6 (relative)."""
    s = draw(np.random.default_rng(seed), n, scale)
    got = kse.noise_scale_estimate(**s)
    assert got == pytest.approx(scipy_map(s), rel=1e-6)


@pytest.mark.parametrize("scale", [0.4, 1.0, 2.5])
def test_the_estimate_is_consistent(scale: float) -> None:
    """400 fixes drawn at a known scale: the estimate within 8 % of it (the maximum likelihood
    estimate's standard error here is about 2.5 %)."""
    s = draw(np.random.default_rng(7), 400, scale)
    assert kse.noise_scale_estimate(**s) == pytest.approx(scale, rel=0.08)


def test_far_outliers_do_not_inflate_the_scale() -> None:
    """Replacing 5 % of 200 fixes with wrong fixes 300-800 m off changes the estimate by < 5 %
    (without the outlier term it would reach the upper bound)."""
    rng = np.random.default_rng(11)
    s = draw(rng, 200, 1.0)
    clean = kse.noise_scale_estimate(**s)
    bad = rng.choice(200, 10, replace=False)
    ang = rng.uniform(0, 2 * np.pi, 10)
    s["z"][bad] = rng.uniform(300, 800, (10, 1)) * np.c_[np.cos(ang), np.sin(ang)]
    assert kse.noise_scale_estimate(**s) == pytest.approx(clean, rel=0.05)


def test_no_fix_is_scale_one_and_bounds_hold() -> None:
    empty = {k: v[:0] for k, v in draw(np.random.default_rng(0), 1, 1.0).items()}
    assert kse.noise_scale_estimate(**empty) == 1.0
    s = draw(np.random.default_rng(5), 100, 20.0)
    assert kse.noise_scale_estimate(**s, hi=4.0) == pytest.approx(4.0)
    assert kse.noise_scale_estimate(**draw(np.random.default_rng(5), 100, 0.01), lo=0.25) == \
        pytest.approx(0.25)  # fmt: skip


@pytest.mark.parametrize(("kw", "key"), [
    ({"lo": 0.0}, "lo"), ({"lo": 1.5}, "lo"), ({"hi": 0.5}, "hi"), ({"hi": math.inf}, "hi"),
])  # fmt: skip
def test_bad_bounds_name_the_argument(kw: dict[str, float], key: str) -> None:
    s = draw(np.random.default_rng(0), 3, 1.0)
    with pytest.raises(ValueError, match=f"^{key}:"):
        kse.noise_scale_estimate(**s, **kw)


def test_bad_shapes_name_the_argument() -> None:
    s = draw(np.random.default_rng(0), 3, 1.0)
    with pytest.raises(ValueError, match="^prior_cov:"):
        kse.noise_scale_estimate(**{**s, "prior_cov": s["prior_cov"][:2]})
    s["noise_covs"][0, 0] = -np.eye(2)
    with pytest.raises(ValueError):
        kse.noise_scale_estimate(**s)
    s = draw(np.random.default_rng(0), 3, 1.0)
    s["z"][1, 0] = np.nan
    with pytest.raises(ValueError, match="finite"):
        kse.noise_scale_estimate(**s)


@pytest.mark.parametrize(
    ("key", "value"),
    [("noise_scale_window", -1), ("noise_scale_min", 0.0), ("noise_scale_min", 1.5),
     ("noise_scale_min", math.nan), ("noise_scale_max", 0.9), ("noise_scale_max", math.inf)],
)  # fmt: skip
def test_bad_config_names_the_field(key: str, value: float) -> None:
    t = np.arange(3.0)
    with pytest.raises(ValueError, match=f"{key}:"):
        kse.run_track(t, np.zeros((3, 2)), np.tile([1.0, 1.0, 1.0, 0.0], (3, 1)),
                      kse.TrackConfig(**{key: value}))  # fmt: skip


def straight_drive(seed: int, factor: float, n: int = 400) -> tuple[np.ndarray, ...]:
    """A car at 10 m/s on a gentle curve, a fix every 0.5 s whose error is drawn from the
    stated mixture (car frame) with its sigmas times factor."""
    rng = np.random.default_rng(seed)
    t = 0.5 * np.arange(n)
    th = 0.3 + 0.01 * t
    truth = np.cumsum(np.c_[10 * np.cos(th), 10 * np.sin(th)] * 0.5, axis=0)
    base = np.array([[0.6, 1.5, 3.0, 0.1], [0.3, 3.0, 6.0, -0.2], [0.1, 8.0, 15.0, 0.0]])
    mix = np.repeat(base[None], n, 0)
    comp = rng.choice(3, size=n, p=base[:, 0])
    err = np.empty((n, 2))
    for i in range(n):
        _, sx, sy, rho = base[comp[i]] * [1, factor, factor, 1]
        e = rng.multivariate_normal([0, 0], [[sx * sx, rho * sx * sy], [rho * sx * sy, sy * sy]])
        c, s = math.cos(th[i]), math.sin(th[i])
        err[i] = np.array([[s, c], [-c, s]]) @ e
    return t, truth - err, mix, truth


@pytest.mark.parametrize("filt", ["spf", "gsf"])
@pytest.mark.parametrize("factor", [0.4, 1.0, 2.5])
def test_the_runner_finds_the_scale_of_a_model_from_another_domain(
    filt: str, factor: float
) -> None:
    """400 fixes whose true errors are the stated mixture times factor: the scale the runner
    applies over the last half of the drive has its median within 20 % of factor; without the
    option it stays 1."""
    t, fixes, mix, truth = straight_drive(3, factor)
    cfg = kse.TrackConfig(filter=filt, noise_scale_window=20)
    r = kse.run_track(t, fixes, mix, cfg, truth)
    assert np.median(r.noise_scale[200:]) == pytest.approx(factor, rel=0.2)
    off = kse.run_track(t, fixes, mix, kse.TrackConfig(filter=filt), truth)
    assert np.all(off.noise_scale == 1.0)


def test_the_scale_makes_the_gsf_credible_again() -> None:
    """sigma 2.5x too small: without the scale the GSF's position ANEES is above 4 and its 68.3 %
    region holds about a third of the steps; with it the ANEES is within a factor 1.6 of 2, the
    exact credibility within 8 points of 68.3 / 95.4 and the mean error lower (measured: ANEES
    5.0 -> 1.7, 34.5/75.3 -> 73.8/97.7 %, d_err 6.03 -> 4.97 m)."""
    t, fixes, mix, truth = straight_drive(4, 2.5)
    off = kse.run_track(t, fixes, mix, kse.TrackConfig(filter="gsf"), truth)
    on = kse.run_track(t, fixes, mix, kse.TrackConfig(filter="gsf", noise_scale_window=20), truth)
    assert off.anees > 4.0
    assert off.credibility_exact[0] < 0.5
    assert 2 / 1.6 <= on.anees <= 2 * 1.6
    np.testing.assert_allclose(on.credibility_exact[:2], [0.683, 0.954], atol=0.08)
    assert on.d_err < off.d_err


def test_the_tracker_keeps_the_scale_across_checkpoints() -> None:
    """Tracker.step with the noise scale gives run_track's rows, also through to_bytes /
    from_bytes in the middle of the drive."""
    t, fixes, mix, truth = straight_drive(5, 2.5, n=120)
    cfg = kse.TrackConfig(filter="gsf", gating="mixture_chi2", reject_level=0.01,
                          noise_scale_window=20)  # fmt: skip
    ref = kse.run_track(t, fixes, mix, cfg, truth)
    tr = kse.Tracker(cfg)
    rows = []
    for i in range(len(t)):
        if i == 60:
            tr = kse.Tracker.from_bytes(tr.to_bytes())
        tr.step(t[i], fixes[i], mix[i], ground_truth=truth[i])
        rows += tr.pop_final()
    tr.finish()
    rows += tr.pop_final()
    assert [row.noise_scale for row in rows] == list(ref.noise_scale)
    np.testing.assert_array_equal(np.array([row.state for row in rows]), ref.states)
