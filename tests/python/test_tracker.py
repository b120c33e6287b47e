# SPDX-License-Identifier: Apache-2.0
"""kse.Tracker, the online runner (issue 30): a Python loop over it gives kse.run_track's rows bit
for bit (SPF and GSF, every gate, white / share / per-fix error models, sparse drives, gaps,
lost-track and consistent restarts); a copy or a pickle taken mid-drive resumes to the same
rows; predict() changes nothing and is the next step's prior; bad input is a ValueError naming
the argument; kse_track --stream writes run_track's track line by line and survives bad lines."""

from __future__ import annotations

import copy
import os
import pickle
import queue
import subprocess
import threading
from pathlib import Path

import numpy as np
import pytest

import kse
from test_sparse_drives import DRIVES

#: The predicted K = 3 mixture (car frame: w, sigma_x, sigma_y, rho) of test_sparse_drives.
BASE = np.array([[0.6, 1.5, 3.0, 0.1], [0.3, 3.0, 6.0, -0.2], [0.1, 8.0, 15.0, 0.0]])
GATINGS = (("none", 0.0), ("chi2", 0.01), ("gm", 0.01), ("mixture_chi2", 0.01))
ERROR_MODELS = {
    "white": ({}, False),
    "share": ({"error_share": 0.5, "error_tau": 5.0, "error_max_sigma": 3.0}, False),
    "sigma": ({"error_tau": 8.0}, True),
}


def dense_drive(seed: int, n: int = 300, dt: float = 0.1):  # type: ignore[no-untyped-def]
    """A drive at ~8 m/s with turns, fixes from a K = 3 car-frame mixture, 10 % of the frames
    without a fix, a burst of 12 consistent fixes 40-80 m off (a lost track or a consistent
    restart), four wild outliers and an 8 s gap (a restart after the gap)."""
    rng = np.random.default_rng(seed)
    tt = np.arange(n) * dt
    v = 8.0 + 2.0 * np.sin(2 * np.pi * tt / 23 + rng.uniform(0, 6))
    w = 0.15 * np.sin(2 * np.pi * tt / 31 + rng.uniform(0, 6))
    th = rng.uniform(-np.pi, np.pi) + np.cumsum(w) * dt
    truth = np.c_[np.cumsum(v * np.cos(th)) * dt, np.cumsum(v * np.sin(th)) * dt]
    u = np.exp(rng.uniform(np.log(0.6), np.log(1.5), n))
    mix = np.repeat(BASE[None], n, 0)
    mix[:, :, 1:3] *= u[:, None, None]
    comp = rng.choice(3, size=n, p=BASE[:, 0])
    fixes = np.empty((n, 2))
    for i in range(n):
        _, sx, sy, rho = mix[i, comp[i]]
        e = rng.multivariate_normal([0, 0], [[sx * sx, rho * sx * sy], [rho * sx * sy, sy * sy]])
        c, s = np.cos(th[i]), np.sin(th[i])
        fixes[i] = truth[i] + np.array([[s, c], [-c, s]]) @ e
    b = int(rng.integers(80, 140))
    fixes[b : b + 12] += rng.uniform(40, 80) * np.array([np.cos(th[b] + 1.3), np.sin(th[b] + 1.3)])
    wild = rng.choice(n, 4, replace=False)
    fixes[wild] += rng.normal(0, 150, (4, 2))
    fixes[rng.random(n) < 0.1] = np.nan
    t = tt.copy()
    t[int(rng.integers(180, 240)) :] += 8.0
    sigma = np.where(np.isnan(fixes[:, 0]), np.nan, rng.uniform(0.5, 2.5, n))
    return t, fixes, mix, truth, sigma


DENSE = [dense_drive(s) for s in range(3)]


def loop(t, fixes, mix, cfg, gt=None, sigma=None, cut=None, how=None):  # type: ignore[no-untyped-def]
    """The rows of a Python loop over kse.Tracker (every row once, in order); with cut, the
    Tracker is replaced at step cut by copy.copy / copy.deepcopy / a pickle round trip."""
    tr = kse.Tracker(cfg, error_sigma=sigma is not None)
    rows = []
    for i in range(len(t)):
        if i == cut:
            tr = how(tr)
        fix = None if np.isnan(fixes[i, 0]) else fixes[i]
        s = None if sigma is None or fix is None else float(sigma[i])
        now = tr.step(t[i], fix, mix[i], s, None if gt is None else gt[i])
        rows += tr.pop_final()
        assert now.index == i and now.final == (len(rows) == i + 1)
    tr.finish()
    rows += tr.pop_final()
    assert [r.index for r in rows] == list(range(len(t)))
    return rows, tr


def assert_rows_are_the_result(rows, res, tr) -> None:  # type: ignore[no-untyped-def]
    """Every number of every row bit for bit as run_track's (NaN where run_track has NaN)."""
    np.testing.assert_array_equal(np.array([r.state for r in rows]), res.states, strict=True)
    np.testing.assert_array_equal(np.array([r.cov for r in rows]), res.covs, strict=True)
    np.testing.assert_array_equal(np.array([r.nis for r in rows]), res.nis, strict=True)
    for name in ("rejected", "initialized", "reinit", "restarted", "restarted_consistent"):
        np.testing.assert_array_equal([getattr(r, name) for r in rows], getattr(res, name))
    np.testing.assert_array_equal([r.coasted for r in rows], res.coasted)
    if res.error is not None:
        ok = np.asarray(res.initialized)
        for name in ("error", "level", "level_exact", "nees"):
            got = np.array([getattr(r, name) for r in rows])
            np.testing.assert_array_equal(got[ok], getattr(res, name)[ok], strict=True)
    c = tr.counters
    assert (c.n_fixes, c.n_rejected, c.merges, c.n_flips) == (
        res.n_fixes,
        res.n_rejected,
        res.merges,
        res.n_flips,
    )
    assert (c.n_reinit, c.n_restarts, c.n_consistent_restarts) == (
        res.n_reinit,
        res.n_restarts,
        res.n_consistent_restarts,
    )


@pytest.mark.parametrize("filt", ["spf", "gsf"])
@pytest.mark.parametrize(("gating", "level"), GATINGS)
def test_loop_over_tracker_is_run_track_on_sparse_drives(filt: str, gating: str, level: float):
    """The 24 sparse drives of issue 32 (fixes 1-5 s apart, sigma 2.5x off): the start waits for
    its line over several seconds, the consistent restarts happen mid-drive."""
    restarts = 0
    for _, t, fixes, mix, s in DRIVES:
        cfg = kse.TrackConfig(filter=filt, gating=gating, reject_level=level)
        res = kse.run_track(t, fixes, mix, cfg, s[:, :2])
        rows, tr = loop(t, fixes, mix, cfg, s[:, :2])
        assert_rows_are_the_result(rows, res, tr)
        restarts += res.n_restarts
    if gating != "none":
        assert restarts > 0


@pytest.mark.parametrize("filt", ["spf", "gsf"])
@pytest.mark.parametrize(("gating", "level"), GATINGS)
@pytest.mark.parametrize("model", list(ERROR_MODELS))
def test_loop_over_tracker_is_run_track_on_dense_drives(
    filt: str, gating: str, level: float, model: str
) -> None:
    """Drives with a lost track, outliers, missing fixes and a gap, each error model (the
    GSF's exact levels, a highest-density region per step, on the first drive only: time)."""
    kw, use_sigma = ERROR_MODELS[model]
    counts = np.zeros(2)
    for d, (t, fixes, mix, gt, sigma) in enumerate(DENSE):
        cfg = kse.TrackConfig(filter=filt, gating=gating, reject_level=level, **kw)
        sig = sigma if use_sigma else None
        g = gt if filt == "spf" or d == 0 else None
        res = kse.run_track(t, fixes, mix, cfg, g, error_sigma=sig)
        rows, tr = loop(t, fixes, mix, cfg, g, sig)
        assert_rows_are_the_result(rows, res, tr)
        counts += [res.n_reinit, res.n_restarts]
    # Restarts after the gap (or a lost track covering it) and, with a gate, lost tracks.
    assert counts[0] > 0 and counts.sum() >= len(DENSE)
    if gating != "none":
        assert counts[1] > 0


@pytest.mark.parametrize("filt", ["spf", "gsf"])
@pytest.mark.parametrize(
    "kw",
    [
        {"lost_rejections": 3, "gating": "chi2", "reject_level": 0.05},
        {"gap_cross_terms": True, "max_predict_dt": 0.05},
        {"reinit_gap": float("inf"), "init_window": 3.0, "init_baseline": 12.0},
        {"initial_state": [0.0, 0.0, 0.3, 8.0, 0.0], "error_share": 0.4},
        {"canonical_speed": False, "max_speed": float("inf"), "consistent_fixes": 0},
    ],
)
def test_loop_over_tracker_is_run_track_with_other_options(filt: str, kw: dict) -> None:  # type: ignore[type-arg]
    for t, fixes, mix, gt, _ in DENSE[:2]:
        cfg = kse.TrackConfig(filter=filt, **kw)
        res = kse.run_track(t, fixes, mix, cfg, gt)
        rows, tr = loop(t, fixes, mix, cfg, gt)
        assert_rows_are_the_result(rows, res, tr)


def _pickled(tr: kse.Tracker) -> kse.Tracker:
    return pickle.loads(pickle.dumps(tr))


@pytest.mark.parametrize("how", [copy.copy, copy.deepcopy, _pickled])
@pytest.mark.parametrize("cut", [5, 120, 200])
def test_checkpoint_mid_drive_resumes_to_the_same_rows(how, cut: int) -> None:  # type: ignore[no-untyped-def]
    """A copy or a pickle at step 5 (the start still pending), 120 (in the burst of wrong fixes)
    or 200 (around the gap) gives the uninterrupted run's rows."""
    t, fixes, mix, gt, sigma = DENSE[1]
    for model in ("share", "sigma"):
        kw, use_sigma = ERROR_MODELS[model]
        cfg = kse.TrackConfig(filter="gsf", gating="mixture_chi2", reject_level=0.01, **kw)
        sig = sigma if use_sigma else None
        res = kse.run_track(t, fixes, mix, cfg, gt, error_sigma=sig)
        rows, tr = loop(t, fixes, mix, cfg, gt, sig, cut=cut, how=how)
        assert_rows_are_the_result(rows, res, tr)


def test_copy_is_independent_and_pickle_keeps_the_options() -> None:
    t, fixes, mix, gt, sigma = DENSE[0]
    tr = kse.Tracker(kse.TrackConfig(filter="gsf", error_share=0.3), position_mixture=True)
    for i in range(50):
        tr.step(t[i], None if np.isnan(fixes[i, 0]) else fixes[i], mix[i])
    other = copy.deepcopy(tr)
    other.step(t[50], fixes[50], mix[50])
    assert (tr.steps, other.steps) == (50, 51)
    back = _pickled(tr)
    assert back.position_mixture and back.steps == 50 and back.config.error_share == 0.3
    assert back.to_bytes() == tr.to_bytes()


def test_predict_changes_nothing_and_is_the_next_prior() -> None:
    t, fixes, mix, gt, _ = DENSE[0]
    for filt in ("spf", "gsf"):
        tr = kse.Tracker(kse.TrackConfig(filter=filt, error_share=0.4), position_mixture=True)
        for i in range(60):
            tr.step(t[i], None if np.isnan(fixes[i, 0]) else fixes[i], mix[i])
        before = tr.to_bytes()
        p = tr.predict(t[59] + 0.37)
        assert tr.to_bytes() == before and not p.final and p.initialized
        nxt = tr.step(t[59] + 0.37)  # no fix: the step's row is its prior
        assert nxt.final
        np.testing.assert_array_equal(p.state, nxt.state, strict=True)
        np.testing.assert_array_equal(p.cov, nxt.cov, strict=True)
        np.testing.assert_array_equal(p.mixture_weights, nxt.mixture_weights, strict=True)
        # The reported position mixture's moments are the row's position moments.
        w, m, c = nxt.mixture_weights, nxt.mixture_means, nxt.mixture_covs
        mean = w @ m
        np.testing.assert_allclose(mean, nxt.state[:2], rtol=0, atol=1e-9)
        d = m - mean
        cov = np.einsum("k,kij->ij", w, c) + np.einsum("k,ki,kj->ij", w, d, d)
        np.testing.assert_allclose(cov, nxt.cov[:2, :2], rtol=1e-9, atol=1e-12)


def test_rows_before_the_start_are_revised_once_it_is_decided() -> None:
    """Provisional rows (NaN) until the line reaches init_baseline, then the final rows of every
    step so far come out at once, the start's own row initialised."""
    t, fixes, mix, gt, _ = DENSE[0]
    tr = kse.Tracker(kse.TrackConfig())
    out = []
    i = 0
    while tr.start_index < 0:
        now = tr.step(t[i], None if np.isnan(fixes[i, 0]) else fixes[i], mix[i])
        out = tr.pop_final()
        assert now.final == bool(out)
        if not out:
            assert np.all(np.isnan(now.state)) and not now.initialized
        i += 1
    assert len(out) == i and out[-1].initialized and not any(r.initialized for r in out[:-1])
    assert tr.start_index == i - 1 and t[i - 1] < 2.0


@pytest.mark.parametrize(
    ("call", "name"),
    [
        (lambda tr: tr.step(0.5, [0.0, 0.0], BASE), "t"),
        (lambda tr: tr.step(float("nan")), "t"),
        (lambda tr: tr.step("soon"), "t"),
        (lambda tr: tr.step(2.0, [1.0, float("nan")], BASE), "fix"),
        (lambda tr: tr.step(2.0, [1.0, 2.0, 3.0], BASE), "fix"),
        (lambda tr: tr.step(2.0, [1.0, 2.0], BASE[:2]), "mixture"),
        (lambda tr: tr.step(2.0, [1.0, 2.0], BASE * [2, 1, 1, 1]), "mixture"),
        (lambda tr: tr.step(2.0, [1.0, 2.0], np.ones((3, 3))), "mixture"),
        (lambda tr: tr.step(2.0, [1.0, 2.0], BASE, 1.0), "error_sigma"),
        (lambda tr: tr.step(2.0, [1.0, 2.0], BASE, None, [np.inf, 0.0]), "ground_truth"),
        (lambda tr: tr.predict(0.5), "t"),
        (lambda tr: kse.Tracker.from_bytes(b"KSETRK"), "bytes"),
        (lambda tr: kse.Tracker.from_bytes(tr.to_bytes()[:-2]), "bytes"),
        (lambda tr: kse.Tracker(kse.TrackConfig(error_share=0.2), error_sigma=True), "error_share"),
        (lambda tr: kse.Tracker(kse.TrackConfig(reject_level=1.0)), "reject_level"),
    ],
)
def test_bad_input_is_a_value_error_naming_it(call, name: str) -> None:  # type: ignore[no-untyped-def]
    tr = kse.Tracker()
    tr.step(1.0, [0.0, 0.0], BASE)
    before = tr.to_bytes()
    with pytest.raises(ValueError, match=rf"^{name}:"):
        call(tr)
    assert tr.to_bytes() == before


def test_finish_ends_the_drive() -> None:
    tr = kse.Tracker()
    tr.step(0.0)
    tr.finish()
    rows = tr.pop_final()
    assert len(rows) == 1 and rows[0].final and not rows[0].initialized
    with pytest.raises(ValueError, match="^t: the drive is finished"):
        tr.step(1.0)
    tr.reset()
    assert tr.steps == 0 and not tr.finished


# ---- kse_track --stream ------------------------------------------------------------------------


def _kse_track() -> Path:
    build = os.environ.get("KSE_BUILD_DIR")
    if not build:
        pytest.fail("KSE_BUILD_DIR is not set: point it at the CMake build folder (ctest sets it)")
    exe = Path(build) / "kse_track"
    if not exe.exists():
        pytest.fail(f"{exe} does not exist: build the apps (KSE_BUILD_APPS=ON)")
    return exe


def _csv_lines(t, fixes, mix, gt) -> list[str]:  # type: ignore[no-untyped-def]
    k = mix.shape[1]
    head = ["t", "x", "y"] + [f"{c}{j}" for j in range(k) for c in ("w", "sx", "sy", "rho")]
    lines = [",".join([*head, "gt_x", "gt_y"])]
    for i in range(len(t)):
        fx = ["", ""] if np.isnan(fixes[i, 0]) else [repr(float(v)) for v in fixes[i]]
        cells = [repr(float(t[i])), *fx, *(repr(float(v)) for v in mix[i].ravel())]
        lines.append(",".join([*cells, *(repr(float(v)) for v in gt[i])]))
    return lines


def test_stream_mode_writes_run_tracks_rows_and_survives_bad_lines(tmp_path: Path) -> None:
    t, fixes, mix, gt, _ = DENSE[2]
    lines = _csv_lines(t, fixes, mix, gt)
    # Bad lines among the good ones: too few columns, not a number, a time stamp going back.
    bad = ["1.0,2.0", lines[5].replace(",", ",x", 1), lines[3]]
    stdin = "\n".join([*lines[:10], *bad, *lines[10:]]) + "\n"
    args = ["--filter", "gsf", "--gating", "mixture_chi2", "--level", "0.01"]
    out = subprocess.run(
        [str(_kse_track()), "--stream", *args],
        input=stdin,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 1, out.stderr
    errors = [e for e in out.stderr.splitlines() if "error:" in e]
    assert len(errors) == 3 and all("line skipped" in e for e in errors), out.stderr
    assert "line 11:" in errors[0] and "line 13:" in errors[2] and "t: must be" in errors[2]
    got = np.loadtxt(out.stdout.splitlines()[1:], delimiter=",")
    cfg = kse.TrackConfig(filter="gsf", gating="mixture_chi2", reject_level=0.01)
    res = kse.run_track(t, fixes, mix, cfg, gt)
    assert got.shape == (len(t), 13)
    np.testing.assert_array_equal(got[:, 0], t)
    np.testing.assert_array_equal(got[:, 1:6], res.states)  # %.17g round-trips every double
    np.testing.assert_array_equal(got[:, 6], res.covs[:, 0, 0])
    np.testing.assert_array_equal(got[:, 9:11], np.c_[res.rejected, res.initialized])
    np.testing.assert_array_equal(got[:, 11], res.error)
    # The file mode writes the same track.
    (tmp_path / "in.csv").write_text("\n".join(lines) + "\n")
    subprocess.run(
        [str(_kse_track()), str(tmp_path / "in.csv"), str(tmp_path / "out.csv"), *args],
        check=True,
        capture_output=True,
        timeout=120,
    )
    assert (tmp_path / "out.csv").read_text() == out.stdout


def test_stream_mode_writes_each_row_as_soon_as_it_is_final() -> None:
    """Line by line through a pipe: once the filter runs (t[40] = 4 s: long after its start,
    before the burst of wrong fixes), each step's row is out before the next line is sent; the
    rows before that all by then."""
    t, fixes, mix, gt, _ = DENSE[0]
    n = 75
    lines = _csv_lines(t[:n], fixes[:n], mix[:n], gt[:n])
    proc = subprocess.Popen(
        [str(_kse_track()), "--stream"],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    assert proc.stdin is not None and proc.stdout is not None
    rows: queue.Queue[str] = queue.Queue()
    reader = threading.Thread(target=lambda: [rows.put(r) for r in proc.stdout], daemon=True)  # type: ignore[union-attr]
    reader.start()
    try:
        proc.stdin.write(lines[0] + "\n")
        proc.stdin.flush()
        assert rows.get(timeout=30).startswith("t,x,y,theta")
        got = 0
        for i, line in enumerate(lines[1:]):
            proc.stdin.write(line + "\n")
            proc.stdin.flush()
            if i < 40:
                continue
            while got <= i:  # every row up to this step, without sending another line
                assert float(rows.get(timeout=30).split(",")[0]) == t[got]
                got += 1
            assert rows.empty()
        proc.stdin.close()
        assert proc.wait(timeout=60) == 0
        assert got == n and rows.empty()
    finally:
        proc.kill()
