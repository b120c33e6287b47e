# SPDX-License-Identifier: Apache-2.0
"""Sparse drives without photos (issue 32): fixes 1-5 s apart, a pedestrian at ~1.4 m/s turning a
corner or a car slowing for a 90-degree turn at a junction, and fix errors drawn from the mixture
of a model "from another domain" (its predicted sigma 2.5x too small or too large against the
true error). Every filter x gate against the raw fixes; the consistency restart, the guard of
the summary and the predicted covariance over long gaps against closed forms (docs/filters.md)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

import kse
from kse.track.guard import track_guard

FILTERS = ("spf", "gsf")
GATINGS = (("none", 0.0), ("chi2", 0.01), ("gm", 0.01), ("mixture_chi2", 0.01), ("chi2", 0.025))
#: The predicted K = 3 mixture (car frame: w, sigma_x lateral, sigma_y forward, rho), scaled per
#: fix by a factor in [0.7, 1.4] (the network's relative sizes are right, its scale is not).
BASE = np.array([[0.6, 1.5, 3.0, 0.1], [0.3, 3.0, 6.0, -0.2], [0.1, 8.0, 15.0, 0.0]])


def _wrap(a: np.ndarray) -> np.ndarray:
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def _integrate(v: np.ndarray, w: np.ndarray, th0: float, dt: float) -> np.ndarray:
    th = th0 + np.cumsum(w) * dt
    x, y = np.cumsum(v * np.cos(th)) * dt, np.cumsum(v * np.sin(th)) * dt
    return np.c_[x, y, _wrap(th), v, w]


def pedestrian(rng: np.random.Generator, duration: float = 80.0) -> tuple[np.ndarray, np.ndarray]:
    """1.4 m/s (+-0.15, slowly varying), a 90-degree corner taken in 3 s somewhere mid-walk."""
    dt = 0.01
    tt = np.arange(int(duration / dt)) * dt
    v = 1.4 + 0.15 * np.sin(2 * np.pi * tt / 17 + rng.uniform(0, 2 * np.pi))
    w = np.zeros_like(tt)
    tc = rng.uniform(25, 45)
    w[(tt > tc) & (tt < tc + 3)] = rng.choice([-1, 1]) * np.pi / 6
    return tt, _integrate(v, w, rng.uniform(-np.pi, np.pi), dt)


def junction(rng: np.random.Generator, duration: float = 45.0) -> tuple[np.ndarray, np.ndarray]:
    """9 m/s, braking to 4 m/s over 4 s, a 90-degree turn in 5 s (radius 12.7 m), back to
    9 m/s over 6 s."""
    dt = 0.01
    tt = np.arange(int(duration / dt)) * dt
    tb = rng.uniform(10, 15)
    v = np.interp(tt, [0, tb, tb + 4, tb + 9, tb + 15, duration], [9, 9, 4, 4, 9, 9])
    w = np.zeros_like(tt)
    w[(tt > tb + 4) & (tt < tb + 9)] = rng.choice([-1, 1]) * np.pi / 10
    return tt, _integrate(v, w, rng.uniform(-np.pi, np.pi), dt)


def sparse_fixes(rng, tt, truth, gap, factor):  # type: ignore[no-untyped-def]
    """Frames gap[0]..gap[1] s apart; per frame the predicted mixture BASE with sigmas times a
    random size u, and a true error drawn from one of its components (by weight) with sigmas
    times u * factor, in the car frame of the true heading (docs/design.md: e = r_gt - fix)."""
    ts = [0.0]
    while ts[-1] + gap[1] < tt[-1]:
        ts.append(ts[-1] + rng.uniform(*gap))
    idx = np.minimum(np.searchsorted(tt, ts), len(tt) - 1)
    t, s = tt[idx], truth[idx]
    n = len(t)
    u = np.exp(rng.uniform(np.log(0.7), np.log(1.4), n))
    mix = np.repeat(BASE[None], n, 0)
    mix[:, :, 1:3] *= u[:, None, None]
    comp = rng.choice(3, size=n, p=BASE[:, 0])
    err = np.empty((n, 2))
    for i in range(n):
        _, sx, sy, rho = mix[i, comp[i]] * [1, factor, factor, 1]
        e = rng.multivariate_normal([0, 0], [[sx * sx, rho * sx * sy], [rho * sx * sy, sy * sy]])
        th = s[i, 2]
        err[i] = np.array([[np.sin(th), np.cos(th)], [-np.cos(th), np.sin(th)]]) @ e
    return t, s[:, :2] - err, mix, s


def sparse_drives():  # type: ignore[no-untyped-def]
    """24 drives: pedestrians (fixes 1-5 s apart) and junctions (1-3 s), each with the model's
    sigma 2.5x too small and 2.5x too large, seeds fixed."""
    out = []
    for kind, make, gap in (("walk", pedestrian, (1.0, 5.0)), ("junction", junction, (1.0, 3.0))):
        for factor in (2.5, 0.4):
            for seed in range(6):
                rng = np.random.default_rng(1000 * (kind == "walk") + 100 * (factor > 1) + seed)
                tt, truth = make(rng)
                out.append((f"{kind}-x{factor}-{seed}", *sparse_fixes(rng, tt, truth, gap, factor)))
    return out


DRIVES = sparse_drives()


def run_drives(filt: str, gating: str, level: float, **kw):  # type: ignore[no-untyped-def]
    """Per drive: (name, the track's mean error over its initialised steps, the raw fixes' mean
    error, the final error, the raw fixes' median error, the result)."""
    rows = []
    for name, t, fixes, mix, s in DRIVES:
        cfg = kse.TrackConfig(filter=filt, gating=gating, reject_level=level, **kw)
        r = kse.run_track(t, fixes, mix, cfg, s[:, :2])
        raw = np.linalg.norm(fixes - s[:, :2], axis=1)
        err = np.linalg.norm(r.states[:, :2] - s[:, :2], axis=1)
        ok = np.asarray(r.initialized)
        rows.append((name, err[ok].mean(), raw.mean(), err[-1], np.median(raw), r))
    return rows


#: Where the target of issue 32 is met on these drives (measured, docs/filters.md "Sparse
#: drives"), by noise_scale_window: 0 = the model's noise as stated, 20 = the online noise scale
#: (docs/filters.md "Noise scale"). The SPF's Gaussian condensation of the mixture does not meet
#: it with any gate even at the true scale (the open part).
TARGET_MET = {
    0: {("spf", "none", 0.0), ("gsf", "none", 0.0), ("gsf", "mixture_chi2", 0.01)},
    20: {("gsf", "none", 0.0), ("gsf", "chi2", 0.01), ("gsf", "mixture_chi2", 0.01),
         ("gsf", "chi2", 0.025)},
}  # fmt: skip


@pytest.mark.parametrize(("filt", "window"), [("spf", 0), ("gsf", 0), ("gsf", 20)])
@pytest.mark.parametrize(("gating", "level"), GATINGS)
def test_sparse_drives_never_end_lost(filt: str, gating: str, level: float, window: int) -> None:
    """No combination coasts away: every drive ends within 6x its fixes' median error or no
    further off than its own last fix (before this change up to 35x: the last fixes rejected in
    a row while consistent with each other; walk-x0.4-2's last fix is 8x its median off, and a
    tight scale follows it part of the way),
    and over the drives the track's mean error is within 1.7x the raw fixes' (before: up to
    2.6x); also the GSF with the online noise scale (the SPF with it: not, its chi2 gate ends
    one drive 9.9x off, docs/filters.md "Noise scale")."""
    rows = run_drives(filt, gating, level, noise_scale_window=window)
    for (name, _, _, final, med, _), (_, _, fixes, _, s) in zip(rows, DRIVES, strict=True):
        last = float(np.linalg.norm(fixes[-1] - s[-1, :2]))
        assert final <= max(6.0 * med, last), (name, final, med, last)
    track = np.mean([r[1] for r in rows])
    raw = np.mean([r[2] for r in rows])
    assert track <= 1.7 * raw, (track, raw)


@pytest.mark.parametrize("window", sorted(TARGET_MET))
@pytest.mark.parametrize("filt", FILTERS)
@pytest.mark.parametrize(("gating", "level"), GATINGS)
def test_sparse_drives_meet_the_issue_target(
    request: pytest.FixtureRequest, filt: str, gating: str, level: float, window: int
) -> None:
    """Issue 32's target: over the drives the track's mean error <= 1.1x the raw fixes', and no
    drive's final error beyond 2x its raw median (LAST_FIX_OFF aside). Met where TARGET_MET
    says; expected to fail elsewhere (strict: a combination that starts to meet it must move
    into TARGET_MET)."""
    if (filt, gating, level) not in TARGET_MET[window]:
        request.applymarker(pytest.mark.xfail(strict=True, reason="open: sigma 2.5x off"))
    rows = run_drives(filt, gating, level, noise_scale_window=window)
    track = np.mean([r[1] for r in rows])
    raw = np.mean([r[2] for r in rows])
    assert track <= 1.1 * raw, (track, raw)
    bad = [(r[0], r[3], r[4]) for r in rows if r[3] > 2.0 * r[4] and r[0] not in LAST_FIX_OFF]
    assert not bad, bad


def _last_fix_off() -> set[str]:
    """Drives whose last fix is itself beyond 2x their median error: a filter that accepts it
    (every gate does, where the stated noise is 2.5x too wide) cannot be asked to end within 2x
    the median there, so the final-error target leaves them out."""
    out = set()
    for name, _, fixes, _, s in DRIVES:
        raw = np.linalg.norm(fixes - s[:, :2], axis=1)
        if raw[-1] > 2.0 * np.median(raw):
            out.add(name)
    return out


LAST_FIX_OFF = _last_fix_off()


def _numpy_line_chi2(t: np.ndarray, z: np.ndarray, r: np.ndarray) -> float:
    """GLS constant-velocity line through fixes z (k, 2) with covariances r (k, 2, 2): the
    residual chi2 (numpy, independent of libkse)."""
    a = np.zeros((4, 4))
    b = np.zeros(4)
    for tj, zj, rj in zip(t, z, r, strict=True):
        h = np.c_[np.eye(2), (tj - t[-1]) * np.eye(2)]
        ri = np.linalg.inv(rj)
        a += h.T @ ri @ h
        b += h.T @ ri @ zj
    th = np.linalg.solve(a, b)
    res = [
        zj - np.c_[np.eye(2), (tj - t[-1]) * np.eye(2)] @ th for tj, zj in zip(t, z, strict=True)
    ]
    return float(sum(e @ np.linalg.inv(rj) @ e for e, rj in zip(res, r, strict=True)))


@pytest.mark.parametrize("filt", FILTERS)
@pytest.mark.parametrize("spread", [0.0, 3.0, 30.0])
def test_consistent_rejected_fixes_restart_iff_their_line_fits(filt: str, spread: float) -> None:
    """A filter started 2 km off (tight covariance, chi2 gate: every fix rejected, the
    lost-track counter out of reach). Fixes every 3 s along a walk, the first three moved off
    the walk by +-spread m across it: the filter restarts at the third fix exactly when the
    numpy chi2 of the line through those three is below chi2_2's 99 % quantile, and ends near
    the truth; a later run of three good fixes restarts it otherwise."""
    rng = np.random.default_rng(21)
    n, sig = 15, 1.5
    t = 3.0 * np.arange(n)
    truth = np.c_[1.4 * t, np.zeros(n)]
    fixes = truth + rng.normal(0, sig, (n, 2))
    fixes[:3, 1] += np.array([1.0, -1.0, 1.0]) * spread
    mix = np.tile([1.0, sig, sig, 0.0], (n, 1))
    cfg = kse.TrackConfig(filter=filt, gating="chi2", reject_level=0.01, lost_rejections=10**6,
                          initial_state=[2000.0, 0, 0, 1.4, 0], initial_cov=np.eye(5))  # fmt: skip
    r = kse.run_track(t, fixes, mix, cfg, truth)
    chi2 = _numpy_line_chi2(t[:3], fixes[:3], np.tile(np.eye(2) * sig**2, (3, 1, 1)))
    fits = chi2 <= stats.chi2.ppf(0.99, 2)
    assert bool(r.restarted_consistent[2]) == fits, (chi2, np.flatnonzero(r.restarted))
    assert r.n_restarts == r.n_consistent_restarts >= 1
    np.testing.assert_array_equal(r.restarted_consistent, r.restarted)
    assert r.error is not None and r.error[-1] < 3 * sig
    off = kse.run_track(t, fixes, mix, kse.TrackConfig(**{**cfg.to_dict(), "consistent_fixes": 0}))
    assert off.n_restarts == 0


def test_consistent_restart_waits_for_the_span() -> None:
    """The trigger is time as well as consistency: at 10 Hz three rejected fixes span 0.2 s; a
    filter started off (every fix rejected, the counter out of reach) restarts once its run spans
    consistent_span = 2 s, from the line through the run's last 2 s of fixes."""
    n = 60
    t = 0.1 * np.arange(n)
    truth = np.c_[10 * t, np.zeros(n)]
    fixes = truth + np.random.default_rng(3).normal(0, 1.0, (n, 2))
    mix = np.tile([1.0, 1.0, 1.0, 0.0], (n, 1))
    cfg = kse.TrackConfig(gating="chi2", reject_level=0.01, lost_rejections=10**6,
                          initial_state=[500.0, 0, 0, 10, 0], initial_cov=np.eye(5))  # fmt: skip
    r = kse.run_track(t, fixes, mix, cfg, truth)
    k = int(np.flatnonzero(r.restarted_consistent)[0])
    assert k == int(np.flatnonzero(t >= 2.0 - 1e-9)[0])  # the run began at step 0
    assert r.n_consistent_restarts == 1 and r.error is not None and r.error[-1] < 3.0


def test_guard_fields_against_numpy() -> None:
    name, t, fixes, mix, s = DRIVES[1]
    r = kse.run_track(t, fixes, mix, kse.TrackConfig(gating="chi2", reject_level=0.01), s[:, :2])
    rej = np.asarray(r.rejected)[np.asarray(r.has_fix)]
    runs = "".join("1" if q else "0" for q in rej).split("0")
    assert r.longest_rejected_run == max(len(q) for q in runs)
    assert r.fix_error == pytest.approx(np.linalg.norm(fixes - s[:, :2], axis=1).mean())
    ok = np.asarray(r.initialized)
    assert r.track_to_fixes == pytest.approx(
        np.median(np.linalg.norm(r.states[ok, :2] - fixes[ok], axis=1))
    )
    w = (t[1:-1] - t[:-2]) / (t[2:] - t[:-2])
    interp = fixes[:-2] + w[:, None] * (fixes[2:] - fixes[:-2])
    assert r.fix_to_fix == pytest.approx(np.median(np.linalg.norm(fixes[1:-1] - interp, axis=1)))
    g = track_guard(r)
    assert g["rejected_share"] == pytest.approx(r.n_rejected / r.n_fixes)
    assert g["longest_rejection_run"] == r.longest_rejected_run
    assert ("warning" in g) == (r.track_to_fixes > r.fix_to_fix)
    # a track held far from its fixes warns
    far = kse.run_track(t, fixes, mix, kse.TrackConfig(gating="chi2", reject_level=0.01,
                        lost_rejections=0, consistent_fixes=0,
                        initial_state=[5e3, 0, 0, 0, 0], initial_cov=np.eye(5)))  # fmt: skip
    assert "further from the fixes" in track_guard(far)["warning"]
    assert far.fix_error is None and math.isnan(kse.run_track(t[:2], fixes[:2], mix[:2]).fix_to_fix)


@pytest.mark.parametrize("dt", [0.15, 1.0, 4.0])
def test_predicted_covariance_grows_as_the_process_noise_says(dt: float) -> None:
    """A prediction over dt without a fix, against the closed form of the sub-stepped model
    (m = ceil(dt / max_predict_dt) steps of h, each F_h P F_h^T + G_h G_h^T; numpy): the
    (theta, theta_dot) block is linear in CTRV, so exact; the along-track (x, v) block is exact
    for heading east with no heading or yaw spread (sigma_yaw_accel = 0). The velocity variance
    grows by sigma_a^2 h dt (linear in dt), the yaw rate's by sigma_w^2 h dt."""
    sa, sw = 2.0, 0.2
    m = math.ceil(dt / 0.2 * (1 - 1e-9))
    h = dt / m
    f = np.array([[1.0, h], [0.0, 1.0]])
    g = np.array([[0.5 * h * h], [h]])

    def closed(p0: np.ndarray, sigma: float) -> np.ndarray:
        p = p0.copy()
        for _ in range(m):
            p = f @ p @ f.T + sigma**2 * (g @ g.T)
        return p

    t = np.array([0.0, dt])
    fixes = np.full((2, 2), np.nan)
    mix = np.tile([1.0, 1.0, 1.0, 0.0], (2, 1))
    p0 = np.diag([4.0, 9.0, 0.09, 1.0, 0.04])
    r = kse.run_track(t, fixes, mix, kse.TrackConfig(process_noise={"sigma_accel": sa,
                      "sigma_yaw_accel": sw}, initial_state=[0, 0, 0.3, 1.4, 0.1],
                      initial_cov=p0))  # fmt: skip
    blk = r.covs[1][np.ix_([2, 4], [2, 4])]
    np.testing.assert_allclose(blk, closed(p0[np.ix_([2, 4], [2, 4])], sw), rtol=1e-9)
    assert r.covs[1][4, 4] - p0[4, 4] == pytest.approx(sw**2 * h * dt, rel=1e-9)
    p1 = np.diag([4.0, 9.0, 1e-14, 1.0, 1e-14])
    r = kse.run_track(t, fixes, mix, kse.TrackConfig(process_noise={"sigma_accel": sa,
                      "sigma_yaw_accel": 0.0}, initial_state=[0, 0, 0.0, 1.4, 0.0],
                      initial_cov=p1))  # fmt: skip
    blk = r.covs[1][np.ix_([0, 3], [0, 3])]
    np.testing.assert_allclose(blk, closed(p1[np.ix_([0, 3], [0, 3])], sa), rtol=1e-6)
    assert r.covs[1][3, 3] - 1.0 == pytest.approx(sa**2 * h * dt, rel=1e-9)


def test_gap_cross_terms_give_the_cross_track_spread_sigma_points_miss() -> None:
    """4 s from v = 1.4 +- 2 m/s, heading +- 0.5 rad (a walker whose speed is barely known):
    Monte Carlo of the sub-stepped model (numpy, 200,000 draws) against the runner's predicted
    position covariance. The sigma points give the cross-track variance less than half of it;
    gap_cross_terms adds the second-order cross terms and lands within 10 %."""
    dt, sa, sw = 4.0, 2.0, 0.2
    p0 = np.diag([1.0, 1.0, 0.25, 4.0, 0.01])
    rng = np.random.default_rng(9)
    s = rng.multivariate_normal([0, 0, 0, 1.4, 0], p0, 200_000)
    h = 0.2
    for _ in range(20):
        a = rng.normal(size=(len(s), 2)) * [sa, sw]
        th, v, w = s[:, 2].copy(), s[:, 3], s[:, 4]
        half = 0.5 * w * h
        sinc = np.sinc(half / np.pi)
        s[:, 0] += v * h * np.cos(th + half) * sinc + 0.5 * h * h * np.cos(th) * a[:, 0]
        s[:, 1] += v * h * np.sin(th + half) * sinc + 0.5 * h * h * np.sin(th) * a[:, 0]
        s[:, 2] += w * h + 0.5 * h * h * a[:, 1]
        s[:, 3] += h * a[:, 0]
        s[:, 4] += h * a[:, 1]
    cross = np.var(s[:, 1])
    got = {}
    for on in (False, True):
        cfg = kse.TrackConfig(initial_state=[0, 0, 0, 1.4, 0], initial_cov=p0, gap_cross_terms=on)
        r = kse.run_track([0.0, dt], np.full((2, 2), np.nan), np.tile([1.0, 1, 1, 0], (2, 1)), cfg)
        got[on] = r.covs[1][1, 1]
    assert got[False] < 0.5 * cross
    assert got[True] == pytest.approx(cross, rel=0.1)


def test_a_single_fix_start_says_the_heading_is_unknown() -> None:
    t = np.array([0.0, 1.0])
    fixes = np.array([[3.0, 4.0], [np.nan, np.nan]])
    mix = np.tile([1.0, 2.0, 2.0, 0.0], (2, 1))
    r = kse.run_track(t, fixes, mix)
    assert r.covs[0][2, 2] >= np.pi**2
    assert r.covs[0][3, 3] == pytest.approx(kse.TrackConfig().init_sigma_speed ** 2)


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [({"consistent_fixes": 2}, "consistent_fixes"), ({"consistent_fixes": -1}, "consistent_fixes"),
     ({"consistent_span": -1.0}, "consistent_span"), ({"consistent_span": math.nan},
     "consistent_span")],
)  # fmt: skip
def test_bad_consistency_settings_name_the_argument(kwargs: dict, name: str) -> None:  # type: ignore[type-arg]
    t = np.arange(5.0)
    fixes = np.c_[t, t]
    with pytest.raises(ValueError, match=name):
        kse.run_track(t, fixes, np.tile([1.0, 1, 1, 0], (5, 1)), kse.TrackConfig(**kwargs))
