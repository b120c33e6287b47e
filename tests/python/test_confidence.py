# SPDX-License-Identifier: Apache-2.0
"""kse.eval.confidence: every score and measure against a direct numpy computation on small
hand-built cases, AUC-PR against a brute-force oracle of its definition (and scikit-learn where
it is installed), the mixture's mass within tau against Monte Carlo, and the dataset's optional
retrieval fields."""

from __future__ import annotations

import json
import math
from pathlib import Path

import h5py
import numpy as np
import pytest

from kse.eval.confidence import (
    ConfidenceInputs,
    average_precision,
    choose_primary,
    evaluate_confidence,
    expected_calibration_error,
    fit_sue_slope,
    format_confidence_table,
    l2_score,
    mass_log_odds,
    mass_within,
    min_max_confidence,
    mixture_trace,
    pa_score,
    plot_pr_curves,
    precision_recall_curve,
    recall_at_full_precision,
    sue_variance,
)
from kse.io.dataset import RETRIEVAL_VERSION, Traversal, read_traversal, write_traversal


def _oracle_ap(s: np.ndarray, y: np.ndarray) -> float:
    """Average precision by its definition: every distinct score as a threshold (predict right
    for score >= t), thresholds from high to low, sum of (R_i - R_{i-1}) P_i, R_0 = 0."""
    prev_r, ap = 0.0, 0.0
    for t in sorted(set(s.tolist()), reverse=True):
        pred = s >= t
        tp = float(np.sum(pred & y))
        p, r = tp / pred.sum(), tp / y.sum()
        ap += (r - prev_r) * p
        prev_r = r
    return ap


def _oracle_r100p(s: np.ndarray, y: np.ndarray) -> float:
    best = 0.0
    for t in set(s.tolist()):
        pred = s >= t
        if np.all(y[pred]):
            best = max(best, float(np.sum(pred & y) / y.sum()))
    return best


@pytest.mark.parametrize("seed", range(8))
def test_average_precision_and_r100p_match_the_brute_force_oracle(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = int(rng.integers(1, 60))
    s = np.round(rng.normal(size=n), 1)  # rounding makes ties
    y = rng.random(n) < rng.uniform(0.1, 0.9)
    if not y.any():
        y[0] = True
    assert average_precision(s, y) == pytest.approx(_oracle_ap(s, y), abs=1e-12)
    assert recall_at_full_precision(s, y) == pytest.approx(_oracle_r100p(s, y), abs=1e-12)


def test_average_precision_matches_scikit_learn() -> None:
    from sklearn.metrics import average_precision_score

    rng = np.random.default_rng(3)
    for _ in range(5):
        s = np.round(rng.normal(size=200), 1)
        y = rng.random(200) < 0.6
        assert average_precision(s, y) == pytest.approx(average_precision_score(y, s), abs=1e-12)


def test_precision_recall_hand_case() -> None:
    s = np.array([0.9, 0.8, 0.8, 0.1])
    y = np.array([True, False, True, True])
    p, r, t = precision_recall_curve(s, y)
    np.testing.assert_allclose(p, [1.0, 2 / 3, 3 / 4])
    np.testing.assert_allclose(r, [1 / 3, 2 / 3, 1.0])
    np.testing.assert_allclose(t, [0.9, 0.8, 0.1])
    assert average_precision(s, y) == pytest.approx(1 / 3 + (1 / 3) * (2 / 3) + (1 / 3) * 0.75)
    assert recall_at_full_precision(s, y) == pytest.approx(1 / 3)
    assert recall_at_full_precision([0.9, 0.5], [False, True]) == 0.0  # the top one is wrong
    assert math.isnan(average_precision(s, np.zeros(4, bool)))
    # NaN ranks last
    assert average_precision([np.nan, 1.0], [False, True]) == 1.0


def test_precision_recall_errors_name_the_argument() -> None:
    with pytest.raises(ValueError, match="labels: must have the shape"):
        average_precision([1.0, 2.0], [True])
    with pytest.raises(ValueError, match="labels: must be boolean"):
        average_precision([1.0, 2.0], [0, 2])
    with pytest.raises(ValueError, match="scores: must be 1-D"):
        average_precision([[1.0]], [[True]])
    with pytest.raises(ValueError, match=r"scores: must not be \+inf"):
        average_precision([np.inf], [True])


def _mixture(w: list[float], sx: list[float], sy: list[float], rho: list[float]) -> np.ndarray:
    return np.array([[[a, b, c, d] for a, b, c, d in zip(w, sx, sy, rho, strict=True)]])


def test_mass_within_isotropic_is_the_closed_form() -> None:
    for sigma in (0.1, 1.0, 7.0, 300.0):
        for tau in (0.01, 1.0, 5.0, 25.0):
            got = mass_within(_mixture([1.0], [sigma], [sigma], [0.0]), tau)[0]
            assert got == pytest.approx(-math.expm1(-(tau**2) / (2 * sigma**2)), rel=1e-11)


@pytest.mark.parametrize(
    ("mix", "tau"),
    [
        (([1.0], [2.0], [0.5], [0.0]), 1.5),
        (([1.0], [3.0], [1.0], [0.8]), 2.0),
        (([0.6, 0.3, 0.1], [0.5, 2.0, 12.0], [1.5, 1.0, 4.0], [0.3, -0.5, 0.1]), 3.0),
        (([0.7, 0.3], [20.0, 1.0], [0.2, 0.3], [0.0, 0.9]), 5.0),
    ],
)
def test_mass_within_matches_monte_carlo(mix: tuple[list[float], ...], tau: float) -> None:
    par = _mixture(*mix)
    rng = np.random.default_rng(11)
    n = 400_000
    w = par[0, :, 0]
    k = rng.choice(len(w), size=n, p=w)
    sx, sy, rho = par[0, k, 1], par[0, k, 2], par[0, k, 3]
    z1, z2 = rng.standard_normal(n), rng.standard_normal(n)
    ex = sx * z1
    ey = sy * (rho * z1 + np.sqrt(1 - rho**2) * z2)
    mc = float(np.mean(np.hypot(ex, ey) <= tau))
    se = math.sqrt(mc * (1 - mc) / n)
    assert abs(mass_within(par, tau)[0] - mc) < 5 * se + 1e-12


def test_mass_within_against_a_fine_grid_in_the_extremes() -> None:
    """Strong anisotropy with tau between the two sigmas: the midpoint rule on 2^20 angles of the
    same integral (converged there to ~1e-9)."""
    for s1, s2, tau in ((100.0, 0.001, 0.1), (30.0, 0.3, 1.0), (1.0, 1e-6, 0.5)):
        x = (np.arange(1 << 20) + 0.5) * (np.pi / 2) / (1 << 20)
        ref = np.mean(
            -np.expm1(-(tau**2) / (2 * (s1**2 * np.sin(x) ** 2 + s2**2 * np.cos(x) ** 2)))
        )
        got = mass_within(_mixture([1.0], [s1], [s2], [0.0]), tau)[0]
        assert got == pytest.approx(ref, rel=1e-6)


def test_mass_within_against_adaptive_quadrature() -> None:
    """The documented accuracy: sigma ratios up to 1e8, tau / sigma over many decades, against
    scipy's adaptive quadrature of the same integral with break points at its features."""
    from scipy.integrate import quad

    worst_abs = worst_rel = 0.0
    for s1 in (0.01, 1.0, 30.0, 1000.0):
        for ratio in (1.0, 3.0, 100.0, 1e5, 1e8):
            s2 = s1 / ratio
            for tau in (0.01, 1.0, 5.0, 25.0, 1000.0):

                def f(x: float, s1: float = s1, s2: float = s2, tau: float = tau) -> float:
                    r2 = s1 * s1 * math.sin(x) ** 2 + s2 * s2 * math.cos(x) ** 2
                    return -math.expm1(-tau * tau / (2 * r2))

                pts = sorted(v for v in (10 / ratio, 1 / ratio, tau / s1, tau / s1 / 10)
                             if 0 < v < math.pi / 2)  # fmt: skip
                ref = 2 / math.pi * quad(f, 0, math.pi / 2, points=pts, epsabs=1e-16,
                                         epsrel=1e-13, limit=1000)[0]  # fmt: skip
                got = mass_within(_mixture([1.0], [s1], [s2], [0.0]), tau)[0]
                worst_abs = max(worst_abs, abs(got - ref))
                worst_rel = max(worst_rel, abs(got - ref) / ref)
    assert worst_abs < 1e-14 and worst_rel < 1e-10


def test_mass_log_odds_keeps_the_order_where_the_mass_saturates() -> None:
    a = _mixture([1.0], [0.5], [0.4], [0.0])
    b = _mixture([1.0], [0.5], [0.5], [0.0])
    assert mass_within(a, 5.0)[0] == mass_within(b, 5.0)[0] == 1.0  # float64 saturates
    la, lb = mass_log_odds(a, 5.0)[0], mass_log_odds(b, 5.0)[0]
    assert la > lb  # the tighter mixture is more confident
    assert lb == pytest.approx(25.0 / 0.5**2 / 2, rel=1e-9)  # -log(1 - P) = tau^2 / (2 s^2)
    par = _mixture([0.6, 0.4], [1.0, 9.0], [2.0, 3.0], [0.2, -0.3])
    p = mass_within(par, 3.0)[0]
    assert mass_log_odds(par, 3.0)[0] == pytest.approx(math.log(p / (1 - p)), rel=1e-10)


def test_mixture_errors_name_the_argument() -> None:
    good = _mixture([1.0], [1.0], [1.0], [0.0])
    with pytest.raises(ValueError, match="tau: must be a finite number > 0"):
        mass_within(good, 0.0)
    with pytest.raises(ValueError, match="params: must have shape"):
        mass_within(np.ones((2, 3)), 1.0)
    with pytest.raises(ValueError, match="params: rho must lie in"):
        mass_within(_mixture([1.0], [1.0], [1.0], [1.0]), 1.0)
    with pytest.raises(ValueError, match="params: sigma_x and sigma_y must be > 0"):
        mixture_trace(_mixture([1.0], [0.0], [1.0], [0.0]))
    with pytest.raises(ValueError, match="params: weights"):
        mixture_trace(_mixture([0.5], [1.0], [1.0], [0.0]))


def test_mixture_trace_is_the_weighted_sum_of_traces() -> None:
    par = np.array(
        [
            [[0.6, 1.0, 2.0, 0.3], [0.4, 3.0, 0.5, -0.2]],
            [[0.5, 0.2, 0.2, 0.0], [0.5, 4.0, 1.0, 0.9]],
        ]
    )
    want = []
    for row in par:
        cov = np.zeros((2, 2))
        for w, sx, sy, rho in row:
            cov += w * np.array([[sx * sx, rho * sx * sy], [rho * sx * sy, sy * sy]])
        want.append(np.trace(cov))
    np.testing.assert_allclose(mixture_trace(par), want)


def test_l2_and_pa_scores_are_direct() -> None:
    d = np.array([[0.5, 1.0, 2.0], [0.9, 0.95, 1.0], [0.0, 0.0, 1.0], [np.nan, np.nan, np.nan]])
    np.testing.assert_array_equal(l2_score(d)[:3], [-0.5, -0.9, -0.0])
    pa = pa_score(d)
    np.testing.assert_allclose(pa[:3], [-0.5, -0.9 / 0.95, -1.0])
    assert np.isnan(pa[3])
    with pytest.raises(ValueError, match=r"dist: must have shape \(N, n >= 2\)"):
        pa_score(d[:, :1])
    with pytest.raises(ValueError, match="dist: descriptor distances must be >= 0"):
        l2_score(-d)


def test_sue_is_the_weighted_positional_variance() -> None:
    rng = np.random.default_rng(5)
    d = np.sort(rng.uniform(0.5, 1.2, (4, 12)), axis=1)
    xy = rng.normal(0, 10, (4, 12, 2))
    d[3, 7:] = np.nan  # fewer candidates
    xy[3, 7:] = np.nan
    slope = 6.0
    got = sue_variance(d, xy, slope)
    for i in range(4):
        k = 10 if i < 3 else 7
        w = np.exp(-slope * d[i, :k])
        w /= w.sum()
        mu = (w[:, None] * xy[i, :k]).sum(axis=0)
        var = float(np.sum(w * np.sum((xy[i, :k] - mu) ** 2, axis=1)))
        assert got[i] == pytest.approx(var, rel=1e-12)
    # slope 0: the plain variance; a huge slope: the top-1 alone, no spread
    np.testing.assert_allclose(sue_variance(d[:1], xy[:1], 0.0)[0], xy[0, :10].var(axis=0).sum())
    assert sue_variance(d[:1], xy[:1], 1e6)[0] == pytest.approx(0.0, abs=1e-12)
    with pytest.raises(ValueError, match="slope: must be a finite number >= 0"):
        sue_variance(d, xy, -1.0)
    with pytest.raises(ValueError, match="cand_xy: must have shape"):
        sue_variance(d, xy[:, :3], 1.0)


def _sue_world(scale: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Right fixes: the top-1 candidate is much closer than the rest, which lie far away; wrong
    fixes: all candidates equally close, scattered -- but their near candidates cluster, so a
    slope of 0 (plain variance) cannot tell the two apart and a large one can."""
    rng = np.random.default_rng(seed)
    n, k = 200, 10
    right = rng.random(n) < 0.5
    d = np.sort(rng.uniform(1.0, 1.1, (n, k)), axis=1)
    d[right, 0] = 0.5
    xy = rng.normal(0, 30, (n, k, 2))
    xy[~right, :3] = rng.normal(0, 30, (int((~right).sum()), 1, 2))  # 3 near, clustered
    return d * scale, xy, right


def test_fit_sue_slope_finds_a_separating_slope_and_scales_with_the_descriptor() -> None:
    d, xy, y = _sue_world(1.0)
    s1 = fit_sue_slope([(d, xy, y)])
    assert s1 > 0
    assert average_precision(-sue_variance(d, xy, s1), y) > average_precision(
        -sue_variance(d, xy, 0.0), y
    )
    s10 = fit_sue_slope([(d * 10, xy, y)])
    assert s10 == pytest.approx(s1 / 10, rel=1e-9)
    with pytest.raises(ValueError, match="parts: labels hold no positive"):
        fit_sue_slope([(d, xy, np.zeros(len(y), bool))])


def test_ece_is_the_binned_gap() -> None:
    c = np.array([0.05, 0.15, 0.15, 0.55, 0.95, 1.0, 0.99, 0.0])
    y = np.array([False, True, False, True, True, True, False, False])
    want = 0.0
    for b in range(10):
        lo, hi = b / 10, (b + 1) / 10
        sel = (c >= lo) & ((c < hi) if b < 9 else (c <= hi))
        if sel.any():
            want += sel.sum() / len(c) * abs(y[sel].mean() - c[sel].mean())
    assert expected_calibration_error(c, y) == pytest.approx(want, abs=1e-12)
    with pytest.raises(ValueError, match=r"confidence: must lie in \[0, 1\]"):
        expected_calibration_error(c + 1, y)
    with pytest.raises(ValueError, match="bins: must be >= 1"):
        expected_calibration_error(c, y, bins=0)
    np.testing.assert_allclose(min_max_confidence([2.0, 4.0, 3.0, np.nan]), [0, 1, 0.5, 0])
    np.testing.assert_allclose(min_max_confidence([1.0, 1.0]), [0.5, 0.5])


def _inputs(name: str, seed: int, retrieval: bool = True) -> ConfidenceInputs:
    """A small traversal where a wider predicted mixture goes with a larger fix error."""
    rng = np.random.default_rng(seed)
    n = 120
    sig = rng.uniform(0.5, 8.0, n)
    err = np.abs(rng.normal(0, sig)) * 1.2
    par = np.stack([np.ones(n), sig, sig * 0.7, np.zeros(n)], axis=1)[:, None, :]
    d = np.sort(rng.uniform(0.5, 1.2, (n, 10)), axis=1)
    xy = rng.normal(0, 20, (n, 10, 2))
    err[5] = np.nan  # a frame without a fix
    inl = np.round(rng.uniform(0, 100, n) / (1 + err / 5))
    inl[7] = -1  # nothing verified
    return ConfidenceInputs(
        name=name,
        condition="night",
        error_m=err,
        n_kpm=rng.integers(0, 200, n).astype(float),
        mixtures={"KSE-Net K=1": par},
        retrieval_dist=d if retrieval else None,
        cand_xy=xy if retrieval else None,
        n_inliers=inl if retrieval else None,
        inlier_ratio=inl / 150 if retrieval else None,
        tolerance_m=3.0,
    )


def test_evaluate_confidence_rows_are_the_direct_measures(tmp_path: Path) -> None:
    ev, val = _inputs("eval_night", 1), _inputs("val_night", 2)
    res = evaluate_confidence([ev], [val], taus=(25.0, 5.0))
    taus = sorted({r["tau_m"] for r in res.rows}, reverse=True)
    assert taus == [25.0, 5.0, 3.0]  # the traversal's own tolerance too
    ok = np.isfinite(ev.error_m)
    for r in res.rows:
        y = ev.error_m[ok] <= r["tau_m"]
        assert r["n"] == ok.sum() == 119
        assert r["positive_rate"] == pytest.approx(y.mean())
        if r["score"] == "random":
            assert r["auc_pr"] == pytest.approx(y.mean())
            assert r["r100p"] == pytest.approx(1 / (len(y) - y.sum() + 1))
            continue
        s = {
            "KSE-Net K=1 mass": mass_within(ev.mixtures["KSE-Net K=1"], r["tau_m"]),
            "KSE-Net K=1 -trace": -mixture_trace(ev.mixtures["KSE-Net K=1"]),
            "n_kpm": ev.n_kpm,
            "inliers": np.where(ev.n_inliers >= 0, ev.n_inliers, -np.inf),  # type: ignore[operator, arg-type]
            "inlier ratio": ev.inlier_ratio,
            "L2 (-d1)": -ev.retrieval_dist[:, 0],  # type: ignore[index]
            "PA (-d1/d2)": -ev.retrieval_dist[:, 0] / ev.retrieval_dist[:, 1],  # type: ignore[index]
            "SUE (K=10)": -sue_variance(
                ev.retrieval_dist,  # type: ignore[arg-type]
                ev.cand_xy,  # type: ignore[arg-type]
                res.slopes[f"{r['tau_m']:g}"],  # type: ignore[arg-type]
            ),
        }[r["score"]][ok]
        assert r["auc_pr"] == pytest.approx(_oracle_ap(s, y), abs=1e-9), r["score"]
        if r["score"].endswith("mass"):
            assert r["ece"] == pytest.approx(expected_calibration_error(s, y), abs=1e-9)
    assert {g["tau_m"] for g in res.goal} == {25.0, 5.0, 3.0}
    assert "1 frames without a fix left out" in "; ".join(res.notes)
    md = format_confidence_table(res)
    assert "**Fix within 5 m**" in md and "KSE-Net K=1 mass" in md and "Goal" in md
    files = plot_pr_curves(res, tmp_path)
    assert files == ["pr_night.png"] and (tmp_path / files[0]).stat().st_size > 1000
    assert set(res.to_json()) >= {"rows", "goal", "sue_slope", "notes", "ece_bins"}


def _two_models(name: str, seed: int, informative: str) -> ConfidenceInputs:
    """A traversal with two KSE-Net outputs: the ``informative`` one widens with the fix error,
    the other one is drawn independently of it."""
    inp = _inputs(name, seed)
    rng = np.random.default_rng(seed + 100)
    n = len(inp.error_m)
    good = inp.mixtures["KSE-Net K=1"]
    noise = np.stack([np.ones(n), *(rng.uniform(0.5, 8.0, (2, n))), np.zeros(n)], axis=1)
    bad = noise[:, None, :]
    inp.mixtures = {"KSE-Net K=3": bad if informative == "K=1" else good,
                    "KSE-Net K=1": good if informative == "K=1" else bad}  # fmt: skip
    return inp


def test_choose_primary_is_the_best_mean_held_out_auc_pr() -> None:
    """The primary score is chosen on the held-out drives by the mean of their AUC-PRs, each
    AUC-PR against the brute-force oracle; it follows the held-out drives, not the evaluated
    ones; no held-out mixtures: the first label's mass, with a note."""
    fit = [_two_models("val_a", 4, "K=1"), _two_models("val_b", 5, "K=1")]
    labels = ["KSE-Net K=3", "KSE-Net K=1"]
    name, mean = choose_primary(fit, labels, 5.0)
    want = {}
    for lab in labels:
        for kind, fn in (
            ("mass", lambda p: mass_within(p, 5.0)),
            ("-trace", lambda p: -mixture_trace(p)),
        ):
            aps = []
            for f in fit:
                ok = np.isfinite(f.error_m)
                aps.append(_oracle_ap(fn(f.mixtures[lab])[ok], f.error_m[ok] <= 5.0))
            want[f"{lab} {kind}"] = float(np.mean(aps))
    assert mean == pytest.approx(want, abs=1e-9)
    assert name == max(want, key=lambda k: want[k]) and name.startswith("KSE-Net K=1")
    # the evaluated drive favours K=3; the choice does not look at it
    ev = _two_models("eval_a", 6, "K=3")
    res = evaluate_confidence([ev], fit, taus=(5.0,))
    assert res.primary["5"] == name and res.primary_fit["5"] == pytest.approx(want, abs=1e-9)
    assert {g["kse"] for g in res.goal if g["tau_m"] == 5.0} == {name}
    assert f"chosen on the held-out drives, is {name}" in "; ".join(res.notes)
    assert res.to_json()["primary"]["5"] == name
    # ties keep the first name (the largest K's mass); no held-out mixtures: that mass
    same = _inputs("val_same", 4)
    same.mixtures = {lab: same.mixtures["KSE-Net K=1"] for lab in labels}
    assert choose_primary([same], labels, 5.0)[0] == "KSE-Net K=3 mass"
    bare = _inputs("val_bare", 4)
    bare.mixtures = {}
    assert choose_primary([bare], labels, 5.0) == (None, {})
    res = evaluate_confidence([ev], [bare], taus=(5.0,))
    assert res.primary["5"] == "KSE-Net K=3 mass"
    assert "(no held-out drive with KSE-Net's mixtures, a right and a wrong fix)" in "; ".join(
        res.notes
    )
    # a held-out drive without a wrong fix cannot choose
    allright = _two_models("val_right", 4, "K=1")
    assert choose_primary([allright], labels, 1e6) == (None, {})


def test_evaluate_confidence_skips_missing_fields_with_a_note() -> None:
    ev = _inputs("eval_old", 3, retrieval=False)
    res = evaluate_confidence([ev], [_inputs("val_old", 4, retrieval=False)])
    scores = {r["score"] for r in res.rows}
    assert not scores & {"L2 (-d1)", "PA (-d1/d2)", "SUE (K=10)", "inliers"}
    text = "; ".join(res.notes)
    assert "L2, PA, SUE skipped" in text and "inliers, inlier ratio skipped" in text
    assert "SUE skipped" in text
    with pytest.raises(ValueError, match="eval_inputs: no traversal"):
        evaluate_confidence([], [])
    with pytest.raises(ValueError, match="taus: must be finite numbers > 0"):
        evaluate_confidence([ev], [], taus=(-1.0,))


def _query(n: int = 4, k: int = 3, **extra: object) -> Traversal:
    t = np.arange(n, dtype=float)
    return Traversal(
        "q", "query", "sunny", "eval", t, np.zeros((n, 2)), np.zeros(n),
        fix_xy=np.ones((n, 2)), ref_traversal=np.zeros(n, np.int32),
        ref_index=np.zeros(n, np.int64), match_offsets=np.zeros(n + 1, np.int64),
        kp_q=np.zeros((0, 2), np.float32), kp_r=np.zeros((0, 2), np.float32),
        scores=np.zeros(0, np.float32), class_q=np.zeros(0, np.uint8),
        class_r=np.zeros(0, np.uint8), cand_xy=np.zeros((n, k, 2)), **extra,  # type: ignore[arg-type]
    )  # fmt: skip


def test_retrieval_fields_round_trip_and_older_files_read(tmp_path: Path) -> None:
    d = np.array([[0.1, 0.2, np.nan]] * 4, np.float32)
    write_traversal(tmp_path / "new.h5", _query(retrieval_dist=d))
    back = read_traversal(tmp_path / "new.h5")
    np.testing.assert_array_equal(back.retrieval_dist, d)  # type: ignore[arg-type]
    with h5py.File(tmp_path / "new.h5") as f:
        assert f.attrs["retrieval_version"] == RETRIEVAL_VERSION
        assert f.attrs["version"] == 1  # additive: a kse that does not know it still reads it
    write_traversal(tmp_path / "old.h5", _query())
    old = read_traversal(tmp_path / "old.h5")
    assert old.retrieval_dist is None
    inp = ConfidenceInputs.from_traversal(old)
    assert not inp.has_retrieval() and inp.cand_xy is None
    with pytest.raises(ValueError, match=r"retrieval_dist must have shape \(4, 3\)"):
        _query(retrieval_dist=d[:, :2]).validate()
    with pytest.raises(ValueError, match="retrieval_dist must be >= 0"):
        _query(retrieval_dist=-np.abs(d)).validate()
    with h5py.File(tmp_path / "new.h5", "a") as f:
        f.attrs["retrieval_version"] = RETRIEVAL_VERSION + 1
    with pytest.raises(ValueError, match="attribute 'retrieval_version': must be an integer"):
        read_traversal(tmp_path / "new.h5")


def test_kse_match_writes_the_candidates_positions_and_distances() -> None:
    """kse.frontend.pipeline: the top-n candidates' index rows and cosines become cand_xy and
    retrieval_dist (NaN where fewer); results without candidates (hloc's) write neither."""
    from types import SimpleNamespace

    from kse.frontend.pipeline import QueryResults, _retrieval_fields

    n = 2
    res = QueryResults(
        fix_xy=np.zeros((n, 2)), ref=np.zeros(n, np.int64), n_kpm=np.zeros(n, np.int64),
        similarity=np.ones(n, np.float32), image_size=np.full((n, 2), 8, np.int32),
        offsets=np.zeros(n + 1, np.int64), kp_q=np.zeros((0, 2), np.float32),
        kp_r=np.zeros((0, 2), np.float32), scores=np.zeros(0, np.float32),
        class_q=np.zeros(0, np.uint8), class_r=np.zeros(0, np.uint8),
        cand_ref=np.array([[2, 0, 1], [1, -1, -1]]),
        cand_sim=np.array([[0.9, 0.5, 0.1], [0.7, np.nan, np.nan]], np.float32),
    )  # fmt: skip
    refs = SimpleNamespace(xy=np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 5.0]]))
    got = _retrieval_fields(refs, res)  # type: ignore[arg-type]
    np.testing.assert_array_equal(got["cand_xy"][0], [[0, 5], [0, 0], [10, 0]])
    assert np.all(np.isnan(got["cand_xy"][1, 1:]))
    want = np.sqrt(2 - 2 * np.array([[0.9, 0.5, 0.1], [0.7, np.nan, np.nan]], np.float32))
    np.testing.assert_allclose(got["retrieval_dist"], want, rtol=1e-6)
    both = QueryResults.concat([res.row(0), res.row(1)])
    np.testing.assert_array_equal(both.cand_sim, res.cand_sim)
    res.cand_ref, res.cand_sim = np.zeros((n, 0), np.int64), np.zeros((n, 0), np.float32)
    assert _retrieval_fields(refs, res) == {}  # type: ignore[arg-type]


def test_kse_evaluate_on_a_tiny_simulated_world(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The simulator writes the retrieval fields; ``kse evaluate`` prints the table and writes
    the JSON and one PR figure per condition, with an (untrained) exported model."""
    import torch

    from kse.cli import main
    from kse.io.dataset import Dataset
    from kse.net.model import KseNet, ModelConfig
    from kse.net.predictor import export_model
    from kse.sim import SimConfig, simulate
    from test_sim import tiny_raw

    raw = tiny_raw()  # test_sim's tiny world, with a val drive for SUE's slope
    raw["profiles"]["tiny"]["traversals"]["val_conditions"] = ["night"]
    ds = simulate(SimConfig.from_dict(raw, profile="tiny", seed=2), tmp_path / "ds", progress=False)
    tr = next(ds.queries(split="eval"))
    assert tr.retrieval_dist is not None and tr.cand_xy is not None
    assert tr.retrieval_dist.shape == tr.cand_xy.shape[:2]
    assert np.all(np.diff(tr.retrieval_dist, axis=1) >= 0)  # ranked by similarity
    torch.manual_seed(0)
    model = KseNet(ModelConfig(k=2, len=32, point_widths=(8, 16), head_widths=(16,))).eval()
    m = export_model(model, tmp_path / "m.pt")
    assert main(["evaluate", str(ds.root), "--model", str(m), "--out", str(tmp_path / "o")]) == 0
    text = capsys.readouterr().out
    assert "**Fix within 25 m**" in text and "SUE (K=10)" in text and "KSE-Net K=2 mass" in text
    out = json.loads((tmp_path / "o" / "confidence.json").read_text())
    assert out["figures"] == ["pr_night.png"] and (tmp_path / "o" / "pr_night.png").is_file()
    assert {r["score"] for r in out["rows"]} >= {"n_kpm", "L2 (-d1)", "PA (-d1/d2)", "random"}
    assert Dataset.open(ds.root).manifest["meta"]["generator"] == "kse.sim"
    assert main(["evaluate", str(ds.root), "--model", str(m), "--split", "train",
                 "--tau", "-1", "--out", str(tmp_path / "p")]) == 2  # fmt: skip
    assert "taus: must be finite numbers > 0" in capsys.readouterr().err


def test_the_experiments_confidence_section(tmp_path: Path) -> None:
    """kse.experiment.report.confidence_section: the largest K's mass first (the primary
    score), the files beside Table I, SUE fitted on the drives it is given."""
    from types import SimpleNamespace

    from kse.experiment.report import confidence_section

    rng = np.random.default_rng(8)
    n = 60

    def query(name: str) -> SimpleNamespace:
        tr = _query(n=n, k=10, retrieval_dist=np.sort(rng.uniform(0.5, 1, (n, 10)), axis=1))
        tr.name, tr.condition = name, "snowy"
        tr.fix_xy = rng.normal(0, 4, (n, 2))
        tr.cand_xy = rng.normal(0, 9, (n, 10, 2))
        return SimpleNamespace(tr=tr)

    def mixtures(q: SimpleNamespace, key: str) -> np.ndarray:
        k = int(key[1:])
        par = np.zeros((n, k, 4))
        par[..., 0], par[..., 1], par[..., 2] = 1 / k, 3.0, 4.0
        return par

    cfg = SimpleNamespace(components=[1, 3])
    got = confidence_section([query("eval_snowy")], [query("val_snowy")], mixtures, cfg, tmp_path)  # type: ignore[arg-type, list-item]
    assert got["goal"][0]["kse"] == "KSE-Net K=3 mass"
    assert got["figures"] == ["pr_snowy.png"] and (tmp_path / "pr_snowy.png").is_file()
    assert (tmp_path / "confidence.md").read_text() == got["markdown"]
    saved = json.loads((tmp_path / "confidence.json").read_text())
    assert "SUE (K=10)" in {r["score"] for r in saved["rows"]}
