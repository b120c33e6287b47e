# SPDX-License-Identifier: Apache-2.0
"""The scale bank (kse.track.bank, docs/filters.md "Scale bank"; issue 32): a bank of one member
is run_track bit for bit; the weights follow Bayes' rule on the members' predictions (scipy's
normal densities); the bank finds a known noise scale; its estimate is the members' moment
match; on the sparse drives of issue 32 it meets the issue's target with the GSF at every gate;
bad arguments are refused naming them."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy import stats
from scipy.special import logsumexp

import kse
from kse.track.bank import DEFAULT_OUTLIER, OUTLIER_RADIUS, bank_scales, run_track_bank
from test_sparse_drives import DRIVES, GATINGS, LAST_FIX_OFF

#: Where the issue's target is met on the 24 drives (measured, docs/filters.md "Scale bank"):
#: the GSF at every gate; the SPF with chi2 at 2.5 % only (its one Gaussian ends one or two
#: drives beyond 2x their median at the others).
BANK_TARGET_MET = {("gsf", g, lv) for g, lv in GATINGS} | {("spf", "chi2", 0.025)}


@pytest.mark.parametrize("filt", ["spf", "gsf"])
@pytest.mark.parametrize("drive", [0, 7, 15, 21])
def test_one_member_bank_is_run_track(filt: str, drive: int) -> None:
    """scales = [1]: the one member is run_track's Tracker, so states, covariances, rejections,
    restarts and the evaluation equal run_track's (the evaluation recomputed here in Python,
    equal to libkse's to 1e-12)."""
    _, t, fixes, mix, s = DRIVES[drive]
    cfg = kse.TrackConfig(filter=filt, gating="chi2", reject_level=0.01)
    r = kse.run_track(t, fixes, mix, cfg, s[:, :2])
    b = run_track_bank(t, fixes, mix, cfg, scales=[1.0], ground_truth=s[:, :2])
    ok = np.asarray(r.initialized)
    np.testing.assert_array_equal(b.initialized, ok)
    np.testing.assert_array_equal(b.states[ok], np.asarray(r.states)[ok])
    np.testing.assert_array_equal(b.covs[ok], np.asarray(r.covs)[ok])
    np.testing.assert_array_equal(b.rejected, np.asarray(r.rejected))
    np.testing.assert_array_equal(b.weights, 1.0)
    assert (b.n_restarts, b.n_consistent_restarts) == (r.n_restarts, r.n_consistent_restarts)
    assert b.longest_rejected_run == r.longest_rejected_run
    assert (b.n_fixes, b.n_rejected, b.n_r) == (r.n_fixes, r.n_rejected, r.n_r)
    assert b.d_err == pytest.approx(r.d_err, abs=1e-12)
    assert b.anees == pytest.approx(r.anees, rel=1e-12)
    np.testing.assert_array_equal(b.credibility_exact, np.asarray(r.credibility_exact))
    np.testing.assert_array_equal(b.credibility, np.asarray(r.credibility))
    for name in ("fix_error", "track_to_fixes", "fix_to_fix"):
        assert getattr(b, name) == pytest.approx(getattr(r, name), abs=1e-12), name


def _scipy_log_likelihood(row: kse.TrackerRow, fix: np.ndarray, mix: np.ndarray, s: float) -> float:
    """log of (1 - eps) sum_j sum_k a_j w_k N(fix; mu_j, P_j + s^2 A C_k A^T) + eps u, A the
    car-to-inertial rotation of the predicted heading (docs/design.md), with scipy's density."""
    th = row.state[2]
    a = np.array([[np.sin(th), np.cos(th)], [-np.cos(th), np.sin(th)]])
    p = 0.0
    for aj, mu, pj in zip(row.mixture_weights, row.mixture_means, row.mixture_covs, strict=True):
        for w, sx, sy, rho in mix:
            c = np.array([[sx * sx, rho * sx * sy], [rho * sx * sy, sy * sy]])
            p += aj * w * stats.multivariate_normal(mu, pj + s * s * a @ c @ a.T).pdf(fix)
    eps = DEFAULT_OUTLIER
    return float(np.log((1 - eps) * p + eps / (np.pi * OUTLIER_RADIUS**2)))


def test_bank_weights_follow_bayes_rule() -> None:
    """The weights replayed with scipy: members as kse.Trackers fed the scaled mixtures, the
    log-normal prior, the likelihood of every fix from each member's prediction, the switch's
    mixing towards uniform; equal to the bank's weights at every step (1e-9)."""
    _, t, fixes, mix, _ = DRIVES[3]
    cfg = kse.TrackConfig(filter="gsf", gating="mixture_chi2", reject_level=0.01)
    scales = np.array([0.5, 1.0, 2.0])
    b = run_track_bank(t, fixes, mix, cfg, scales=scales, switch=0.05)
    members = [kse.Tracker(cfg, position_mixture=True) for _ in scales]
    logw = -(np.log(scales) ** 2) / (2 * np.log(2.0) ** 2)
    w = np.exp(logw - logsumexp(logw))
    updated = 0
    for i in range(len(t)):
        pred = [m.predict(float(t[i])) for m in members]
        if all(np.all(np.isfinite(p.state)) for p in pred):
            ll = np.array([_scipy_log_likelihood(p, fixes[i], mix[i], s)
                           for p, s in zip(pred, scales, strict=True)])  # fmt: skip
            post = w * np.exp(ll - ll.max())
            w = 0.95 * post / post.sum() + 0.05 / 3
            updated += 1
        for m, s in zip(members, scales, strict=True):
            m.step(float(t[i]), fixes[i], mix[i] * [1, s, s, 1])
        np.testing.assert_allclose(b.weights[i], w, rtol=1e-9, atol=1e-12)
    assert updated > len(t) // 2


@pytest.mark.parametrize("truth", [0.5, 2.0])
@pytest.mark.parametrize("filt", ["spf", "gsf"])
def test_bank_finds_a_known_scale(filt: str, truth: float) -> None:
    """A car at 10 m/s on a gentle curve, a fix every 0.5 s whose true error is the stated
    mixture's times `truth` (a member of the default bank): after 100 fixes the heaviest member
    is the true one, and over the second half the scale in force is within 20 % of it."""
    rng = np.random.default_rng(7 + int(10 * truth))
    n, dt = 240, 0.5
    th = 0.4 + 0.01 * np.arange(n)
    truth_xy = np.cumsum(10.0 * dt * np.c_[np.cos(th), np.sin(th)], axis=0)
    base = np.array([[0.7, 1.0, 2.0, 0.1], [0.3, 2.5, 4.0, -0.2]])
    mix = np.repeat(base[None], n, 0)
    comp = rng.choice(2, size=n, p=base[:, 0])
    fixes = np.empty((n, 2))
    for i in range(n):
        _, sx, sy, rho = base[comp[i]]
        c = truth**2 * np.array([[sx * sx, rho * sx * sy], [rho * sx * sy, sy * sy]])
        a = np.array([[np.sin(th[i]), np.cos(th[i])], [-np.cos(th[i]), np.sin(th[i])]])
        fixes[i] = truth_xy[i] - a @ rng.multivariate_normal([0, 0], c)
    cfg = kse.TrackConfig(filter=filt, gating="none")
    b = run_track_bank(np.arange(n) * dt, fixes, mix, cfg)
    assert b.scales[int(np.argmax(b.weights[100]))] == pytest.approx(truth)
    late = b.noise_scale[n // 2 :]
    assert np.median(late) == pytest.approx(truth, rel=0.05)
    assert np.mean(np.abs(np.log(late / truth)) < np.log(2) / 2) >= 0.9, np.sort(late)


def test_bank_estimate_is_the_members_moment_match() -> None:
    """At every initialised step the estimate's position is the weighted mean of the members'
    (the weights renormalised over the initialised members) and its position covariance their
    mixture's second moment, against numpy."""
    _, t, fixes, mix, s = DRIVES[12]
    cfg = kse.TrackConfig(filter="gsf", gating="gm", reject_level=0.01)
    b = run_track_bank(t, fixes, mix, cfg, ground_truth=s[:, :2])
    m = b.member_states  # (M, N, 5)
    rows = [kse.run_track(t, fixes, mix * [1, sc, sc, 1], cfg) for sc in b.scales]
    np.testing.assert_array_equal(m, np.array([np.asarray(r.states) for r in rows]))
    for i in np.flatnonzero(b.initialized)[::7]:
        ok = np.array([bool(np.asarray(r.initialized)[i]) for r in rows])
        w = b.weights[i] * ok / (b.weights[i] * ok).sum()
        xy = w @ m[:, i, :2]
        np.testing.assert_allclose(b.states[i, :2], xy, atol=1e-9)
        cov = sum(w[k] * (np.asarray(rows[k].covs)[i][:2, :2] + np.outer(m[k, i, :2] - xy,
                  m[k, i, :2] - xy)) for k in range(len(w)) if ok[k])  # fmt: skip
        np.testing.assert_allclose(b.covs[i, :2, :2], cov, rtol=1e-9, atol=1e-9)
    assert b.error is not None
    np.testing.assert_allclose(b.error[b.initialized],
                               np.linalg.norm(b.states[b.initialized, :2] - s[b.initialized, :2],
                                              axis=1))  # fmt: skip


@pytest.mark.parametrize("filt", ["spf", "gsf"])
@pytest.mark.parametrize(("gating", "level"), GATINGS)
def test_scale_bank_meets_the_issue_target(
    request: pytest.FixtureRequest, filt: str, gating: str, level: float
) -> None:
    """Issue 32's target with the default bank (9 members, 0.25 ... 4): over the 24 sparse
    drives the track's mean error <= 1.1x the raw fixes', no drive's final error beyond 2x its
    raw median (LAST_FIX_OFF aside). Strict xfail where BANK_TARGET_MET says it is not met."""
    if (filt, gating, level) not in BANK_TARGET_MET:
        request.applymarker(pytest.mark.xfail(strict=True, reason="open: the SPF's one Gaussian"))
    means, raws, bad = [], [], []
    for name, t, fixes, mix, s in DRIVES:
        cfg = kse.TrackConfig(filter=filt, gating=gating, reject_level=level)
        b = run_track_bank(t, fixes, mix, cfg)  # no ground truth: no (slow) exact HPD levels
        raw = np.linalg.norm(fixes - s[:, :2], axis=1)
        err = np.linalg.norm(b.states[:, :2] - s[:, :2], axis=1)
        means.append(err[b.initialized].mean())
        raws.append(raw.mean())
        if err[-1] > 2.0 * np.median(raw) and name not in LAST_FIX_OFF:
            bad.append((name, err[-1], np.median(raw)))
    assert np.mean(means) <= 1.1 * np.mean(raws), (np.mean(means), np.mean(raws))
    assert not bad, bad


def test_bank_scales_default_grid() -> None:
    cfg = kse.TrackConfig()
    sc = bank_scales(cfg)
    np.testing.assert_allclose(sc, 2.0 ** (np.arange(-4, 5) / 2), rtol=1e-12)
    np.testing.assert_array_equal(bank_scales(cfg, 1), [1.0])
    with pytest.raises(ValueError, match="members: must be >= 1"):
        bank_scales(cfg, 0)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"scales": [1.0, 0.5]}, "scales: must be strictly increasing"),
        ({"scales": [0.0, 1.0]}, "scales: must be a non-empty 1-D array of finite values > 0"),
        ({"scales": []}, "scales: must be a non-empty"),
        ({"switch": 1.0}, "switch: must be in"),
        ({"outlier": -0.1}, "outlier: must be in"),
        ({"prior_tau": 0.0}, "prior_tau: must be finite and > 0"),
        ({"config": kse.TrackConfig(noise_scale_window=20)}, "config.noise_scale_window: must"),
        ({"config": kse.TrackConfig(error_share=0.5, error_tau=10.0)}, "config.error_share: must"),
        ({"ground_truth": np.zeros((3, 2))}, "ground_truth: must be finite with shape"),
    ],
)  # fmt: skip
def test_bank_refuses_bad_arguments(kwargs: dict, match: str) -> None:
    _, t, fixes, mix, _ = DRIVES[0]
    with pytest.raises(ValueError, match=match):
        run_track_bank(t, fixes, mix, **kwargs)
    with pytest.raises(ValueError, match="fixes: must have shape"):
        run_track_bank(t, fixes[:-1], mix)
    with pytest.raises(ValueError, match="mixtures: must have shape"):
        run_track_bank(t, fixes, mix[:-1])


def test_cli_track_scale_bank(tmp_path: Path) -> None:
    """`kse track --noise-scale bank` writes the bank's track (equal to run_track_bank's) and
    names the bank and its scale; with a correlated share it exits 2 naming the options; a
    window that is neither an integer >= 0 nor `bank` is refused by argparse."""
    name, t, fixes, mix, s = DRIVES[4]
    hdr = "t,x,y," + ",".join(f"w{k},sx{k},sy{k},rho{k}" for k in range(3)) + ",gt_x,gt_y"
    rows = np.hstack([t[:, None], fixes, mix.reshape(len(t), -1), s[:, :2]])
    src = tmp_path / "in.csv"
    np.savetxt(src, rows, delimiter=",", header=hdr, comments="", fmt="%.17g")
    cmd = [sys.executable, "-m", "kse", "track", str(src), str(tmp_path / "out.csv")]
    out = subprocess.run([*cmd, "--noise-scale", "bank"], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert "a bank of 9 filters over the fixes' sigma scale" in out.stdout
    b = run_track_bank(t, fixes, mix, ground_truth=s[:, :2])  # the recommended gsf, mixture chi2
    assert f"noise scale {b.noise_scale[b.has_fix][-1]:.2f}" in out.stdout
    assert f"d_err = {b.d_err:.3f} m" in out.stdout
    track = np.genfromtxt(tmp_path / "out.csv", delimiter=",", names=True)
    ok = b.initialized
    np.testing.assert_allclose(track["x"][ok], b.states[ok, 0], rtol=1e-12, atol=1e-9)
    np.testing.assert_array_equal(track["rejected"].astype(bool), b.rejected)
    bad = subprocess.run([*cmd, "--noise-scale", "bank", "--error-share", "0.4"],
                         capture_output=True, text=True)  # fmt: skip
    assert bad.returncode == 2, bad.stderr
    assert "--noise-scale bank: cannot be combined with --error-correlation" in bad.stderr
    bad = subprocess.run([*cmd, "--noise-scale", "banks"], capture_output=True, text=True)
    assert bad.returncode == 2 and "--noise-scale" in bad.stderr, bad.stderr
