# SPDX-License-Identifier: Apache-2.0
"""Trust after the filter: time-correlated fix errors, lost-track recovery, exact levels and the
whole-bank speed flip (docs/filters.md)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

import kse

FILTERS = ("spf", "gsf")
GATINGS = (("none", 0.0), ("chi2", 0.01), ("gm", 0.01), ("mixture_chi2", 0.01), ("chi2", 0.025))


def _ar1_drive(rng: np.random.Generator, n: int, share: float, tau: float, sigma: float = 2.0):
    """10 m/s along a gentle curve at 10 Hz; fix error = AR(1) part (variance share*sigma^2,
    correlation exp(-dt/tau)) + white part ((1 - share) sigma^2)."""
    t = np.arange(n) * 0.1
    heading = 0.002 * t
    gt = np.cumsum(np.stack([10 * np.cos(heading), 10 * np.sin(heading)], 1) * 0.1, axis=0)
    phi = np.exp(-0.1 / tau)
    b = np.zeros((n, 2))
    b[0] = rng.normal(0, sigma * np.sqrt(share), 2)
    for i in range(1, n):
        b[i] = phi * b[i - 1] + rng.normal(0, sigma * np.sqrt(share * (1 - phi**2)), 2)
    fixes = gt + b + rng.normal(0, sigma * np.sqrt(1 - share), (n, 2))
    mix = np.tile(np.array([[1.0, sigma, sigma, 0.0]]), (n, 1))
    return t, fixes, mix, gt


@pytest.mark.parametrize("filt", FILTERS)
def test_correlated_filter_is_consistent_where_the_white_one_is_not(filt: str) -> None:
    rng = np.random.default_rng(2024)
    share, tau, runs = 0.7, 10.0, 60
    nees = {"white": [], "correlated": []}
    for _ in range(runs):
        t, fixes, mix, gt = _ar1_drive(rng, 400, share, tau)
        for name, sh in (("white", 0.0), ("correlated", share)):
            cfg = kse.TrackConfig(filter=filt, error_share=sh, error_tau=tau)
            r = kse.run_track(t, fixes, mix, cfg, ground_truth=gt)
            assert r.nees is not None
            nees[name].append(r.nees[-150::50])  # steps 5 s apart, long after the start
    # Oracle: the mean of R independent chi2_2 draws lies in chi2_{2R}/R's 95 % band.
    for name, vals in nees.items():
        v = np.concatenate(vals)
        lo, hi = stats.chi2.ppf([0.025, 0.975], 2 * v.size) / v.size
        anees = float(v.mean())
        if name == "correlated":
            assert lo <= anees <= hi, (name, anees, lo, hi)
        else:
            assert anees > hi, (name, anees, hi)


@pytest.mark.parametrize("filt", FILTERS)
def test_per_fix_error_sigma_is_the_share_model_where_they_agree(filt: str) -> None:
    """An isotropic mixture sigma with error_share c is the same filter as the white part
    sqrt(1 - c) sigma with error_sigma = sqrt(c) sigma per fix (two code paths, one model; the
    same start, as the start from the fixes reads the mixture given)."""
    rng = np.random.default_rng(5)
    share, tau = 0.6, 8.0
    t, fixes, mix, gt = _ar1_drive(rng, 300, share, tau)
    mix3 = mix[:, None, :]  # (N, 1, 4)
    white = mix3.copy()
    white[..., 1:3] *= np.sqrt(1 - share)
    sig = np.full(len(t), np.sqrt(share) * 2.0)
    start = np.array([gt[0, 0], gt[0, 1], 0.0, 10.0, 0.0])
    for gating, level in (("none", 0.0), ("chi2", 0.01), ("mixture_chi2", 0.01)):
        base = dict(filter=filt, gating=gating, reject_level=level, error_tau=tau,
                    initial_state=start)  # fmt: skip
        a = kse.run_track(t, fixes, mix3, kse.TrackConfig(**base, error_share=share), gt)
        b = kse.run_track(t, fixes, white, kse.TrackConfig(**base), gt, error_sigma=sig)
        np.testing.assert_allclose(a.states, b.states, rtol=0, atol=1e-8)
        np.testing.assert_allclose(a.covs, b.covs, rtol=1e-8, atol=1e-10)
        np.testing.assert_array_equal(a.rejected, b.rejected)


@pytest.mark.parametrize("filt", FILTERS)
def test_per_fix_error_sigma_is_consistent_where_a_share_is_not(filt: str) -> None:
    """Fix errors whose correlated part has its own size per fix (two regimes of 1 and 4 m
    alternating every 20 s, white part 1 m, tau 10 s): the filter given error_sigma per fix has
    its ANEES in the chi2 band in both regimes; one share of each fix's covariance cannot say
    both sizes."""
    rng = np.random.default_rng(7)
    n, tau, runs = 600, 10.0, 40
    t = np.arange(n) * 0.1
    big = (t // 20).astype(int) % 2 == 1
    sb = np.where(big, 4.0, 1.0)
    phi = np.exp(-0.1 / tau)
    mix = np.tile(np.array([[[1.0, 1.0, 1.0, 0.0]]]), (n, 1, 1))
    total = mix.copy()
    total[:, 0, 1] = total[:, 0, 2] = np.sqrt(1.0 + sb**2)
    # one step late in each 20 s block (the regime has held for 17 s), after the first block
    late = np.flatnonzero((np.round(t * 10).astype(int) % 200 == 170) & (t > 20))
    nees: dict[tuple[str, bool], list[float]] = {}
    share = float(np.mean(sb**2 / (1 + sb**2)))
    for _ in range(runs):
        heading = 0.002 * t
        gt = np.cumsum(np.stack([10 * np.cos(heading), 10 * np.sin(heading)], 1) * 0.1, axis=0)
        b = np.zeros((n, 2))  # the filters' Gauss-Markov model with the regime's size
        b[0] = rng.normal(0, sb[0], 2)
        for i in range(1, n):
            b[i] = phi * b[i - 1] + rng.normal(0, sb[i] * np.sqrt(1 - phi**2), 2)
        fixes = gt + b + rng.normal(0, 1.0, (n, 2))
        r = kse.run_track(t, fixes, mix, kse.TrackConfig(filter=filt, error_tau=tau), gt,
                          error_sigma=sb)  # fmt: skip
        cfg_s = kse.TrackConfig(filter=filt, error_tau=tau, error_share=share)
        rs = kse.run_track(t, fixes, total, cfg_s, gt)
        assert r.nees is not None and rs.nees is not None
        for name, res in (("sigma", r), ("share", rs)):
            for i in late:
                nees.setdefault((name, bool(big[i])), []).append(float(res.nees[i]))
    # Oracle: the mean of R independent chi2_2 draws lies in chi2_{2R}/R's 95 % band.
    outside = []
    for (name, regime), vals in nees.items():
        v = np.asarray(vals)
        lo, hi = stats.chi2.ppf([0.025, 0.975], 2 * v.size) / v.size
        inside = lo <= v.mean() <= hi
        if name == "sigma":
            assert inside, (name, regime, v.mean(), lo, hi)
        elif not inside:
            outside.append((regime, v.mean()))
    assert outside, "one share fits both regimes"


def test_error_sigma_errors_name_the_argument() -> None:
    t, fixes, mix, gt = _ar1_drive(np.random.default_rng(1), 50, 0.0, 1.0)
    ok = np.ones(len(t))
    with pytest.raises(ValueError, match=r"error_sigma: must have shape \(N,\) = \(50,\)"):
        kse.run_track(t, fixes, mix, error_sigma=ok[:-1])
    bad = ok.copy()
    bad[7] = np.nan
    with pytest.raises(ValueError, match=r"error_sigma\[7\]: must be finite and >= 1e-06"):
        kse.run_track(t, fixes, mix, error_sigma=bad)
    bad[7] = 0.0
    with pytest.raises(ValueError, match=r"error_sigma\[7\]"):
        kse.run_track(t, fixes, mix, error_sigma=bad)
    fixes[7] = np.nan  # no fix there: the entry is not used
    assert kse.run_track(t, fixes, mix, error_sigma=bad).n_fixes > 0
    with pytest.raises(ValueError, match="error_share: must be 0 with a per-fix error_sigma"):
        kse.run_track(t, fixes, mix, kse.TrackConfig(error_share=0.5), error_sigma=ok)


@pytest.mark.parametrize("share", [0.0, 0.6])
def test_gsf_with_one_component_equals_the_spf(share: float) -> None:
    rng = np.random.default_rng(3)
    t, fixes, mix, gt = _ar1_drive(rng, 300, 0.6, 5.0)
    out = [
        kse.run_track(
            t,
            fixes,
            mix,
            kse.TrackConfig(filter=f, gsf={"max_components": 1}, error_share=share, error_tau=5.0),
            ground_truth=gt,
        )
        for f in FILTERS
    ]
    np.testing.assert_allclose(out[0].states, out[1].states, rtol=0, atol=1e-8)
    np.testing.assert_allclose(out[0].covs, out[1].covs, rtol=1e-8, atol=1e-10)
    assert out[0].level_exact is not None and out[1].level_exact is not None
    np.testing.assert_allclose(out[0].level_exact, out[1].level_exact, atol=1e-9)


def test_spf_exact_level_is_the_chi2_cdf_of_the_mahalanobis_distance() -> None:
    rng = np.random.default_rng(4)
    t, fixes, mix, gt = _ar1_drive(rng, 200, 0.0, 1.0)
    r = kse.run_track(t, fixes, mix, kse.TrackConfig(), ground_truth=gt)
    assert r.nees is not None and r.level_exact is not None
    on = r.initialized  # steps before the start carry no evaluation
    e = (gt - r.states[:, :2])[on]
    d2 = np.einsum("ni,nij,nj->n", e, np.linalg.inv(r.covs[on, :2, :2]), e)
    np.testing.assert_allclose(r.nees[on], d2, rtol=1e-9)
    np.testing.assert_allclose(r.level_exact[on], stats.chi2.cdf(d2, 2), atol=1e-12)
    assert r.anees == pytest.approx(float(d2.mean()))


def _issue_drive(outliers: list[int], n: int = 400, seed: int = 0):
    """The issue's new-user case: 10 Hz straight road, 1.5 m noise, K = 3 rows for every fix."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) * 0.1
    gt = np.stack([10 * t, np.zeros(n)], 1)
    fixes = gt + rng.normal(0, 1.5, (n, 2))
    fixes[outliers] += [1000.0, 0.0]
    mix = np.tile(np.array([[0.7, 1, 2, 0], [0.25, 3, 5, 0], [0.05, 400, 400, 0]]), (n, 1, 1))
    return t, fixes, mix, gt


@pytest.mark.parametrize("filt", FILTERS)
@pytest.mark.parametrize(("gating", "level"), GATINGS)
@pytest.mark.parametrize(
    "outliers", [[0], [1], list(range(100, 130))], ids=["first", "second", "burst"]
)
def test_no_combination_loses_the_track(
    filt: str, gating: str, level: float, outliers: list[int]
) -> None:
    t, fixes, mix, gt = _issue_drive(outliers)
    for share in (0.0, 0.5):
        cfg = kse.TrackConfig(filter=filt, gating=gating, reject_level=level, error_share=share)
        r = kse.run_track(t, fixes, mix, cfg, ground_truth=gt)
        assert r.error is not None
        assert np.abs(r.states[:, 3]).max() < 60.0
        assert r.error[-1] < 5.0
        # back within 10 s of the last outlier: below 10 m from then on
        after = t > t[max(outliers)] + 10.0
        assert r.error[after].max() < 10.0, (filt, gating, share, r.error[after].max())


def test_a_permanently_rejected_start_restarts() -> None:
    t, fixes, mix, gt = _issue_drive([])
    mix1 = np.tile(np.array([[1.0, 1.5, 1.5, 0.0]]), (len(t), 1))
    cfg = kse.TrackConfig(
        gating="chi2",
        reject_level=0.01,
        initial_state=[5000.0, 0, 0, 10, 0],
        initial_cov=np.eye(5),
    )
    r = kse.run_track(t, fixes, mix1, cfg, ground_truth=gt)
    assert r.n_restarts == 1 and r.restarted.sum() == 1
    assert r.error is not None and r.error[-1] < 5.0
    cfg.lost_rejections = 0
    lost = kse.run_track(t, fixes, mix1, cfg, ground_truth=gt)
    assert lost.n_restarts == 0 and lost.error is not None and lost.error[-1] > 4000


def test_whole_bank_flip_is_an_exact_reparametrisation() -> None:
    # The issue's case: 4 fixes 0.2 s apart near standstill, K = 3 rows, a large uncapped bank.
    rng = np.random.default_rng(8)
    n = 4
    t = np.arange(n) * 0.2
    fixes = rng.normal(0, 0.3, (n, 2))
    mix = np.tile(np.array([[0.6, 0.5, 1.0, 0.2], [0.3, 2, 1, -0.3], [0.1, 8, 8, 0]]), (n, 1, 1))
    out = {}
    for flip in (True, False):
        cfg = kse.TrackConfig(
            filter="gsf",
            gsf={"max_components": 81, "prune_weight": 0.0},
            canonical_speed=flip,
        )
        out[flip] = kse.run_track(t, fixes, mix, cfg)
    a, b = out[True], out[False]
    np.testing.assert_allclose(a.states[:, :2], b.states[:, :2], atol=1e-9)
    np.testing.assert_allclose(a.covs[:, :2, :2], b.covs[:, :2, :2], rtol=1e-8, atol=1e-12)
    va = a.states[:, 3:4] * np.stack([np.cos(a.states[:, 2]), np.sin(a.states[:, 2])], 1)
    vb = b.states[:, 3:4] * np.stack([np.cos(b.states[:, 2]), np.sin(b.states[:, 2])], 1)
    np.testing.assert_allclose(va, vb, atol=1e-9)


def test_bad_correlation_settings_raise() -> None:
    t, fixes, mix, _ = _issue_drive([], n=20)
    for kw, name in (
        ({"error_share": 1.0}, "error_share"),
        ({"error_share": -0.1}, "error_share"),
        ({"error_share": 0.5, "error_tau": 0.0}, "error_tau"),
        ({"max_speed": 0.0}, "max_speed"),
        ({"lost_rejections": -1}, "lost_rejections"),
    ):
        with pytest.raises(ValueError, match=name):
            kse.run_track(t, fixes, mix, kse.TrackConfig(**kw))
