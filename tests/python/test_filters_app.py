# SPDX-License-Identifier: Apache-2.0
"""The C++ program apps/kse_track and the `kse track` CLI on a small CSV: both must reproduce
kse.run_track on the same data; the plot helper writes a PNG."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import kse
from kse.io.plotting import ellipse_points, plot_track
from kse.io.track_csv import read_track_csv


def _kse_track_binary() -> Path:
    build = os.environ.get("KSE_BUILD_DIR")
    if not build:
        pytest.fail("KSE_BUILD_DIR is not set: point it at the CMake build folder (ctest sets it)")
    exe = Path(build) / "kse_track"
    if not exe.exists():
        pytest.fail(f"{exe} does not exist: build the apps (KSE_BUILD_APPS=ON)")
    return exe


def _write_csv(path: Path, rng: np.random.Generator, n: int = 120, k: int = 2) -> dict:
    t = np.arange(n) * 0.2
    th = 0.3 + 0.05 * t
    gt = np.c_[np.cumsum(2.0 * np.cos(th)), np.cumsum(2.0 * np.sin(th))]
    fixes = gt + rng.normal(size=(n, 2))
    fixes[::9] = np.nan
    w = np.full((n, k), 1.0 / k)
    mix = np.stack(
        [
            w,
            rng.uniform(0.5, 2, (n, k)),
            rng.uniform(0.5, 2, (n, k)),
            rng.uniform(-0.5, 0.5, (n, k)),
        ],
        axis=-1,
    )
    cols = ["t", "x", "y"] + [f"{c}{j}" for j in range(k) for c in ("w", "sx", "sy", "rho")]
    lines = [",".join(cols + ["gt_x", "gt_y"])]
    for i in range(n):
        fx = "" if np.isnan(fixes[i, 0]) else f"{fixes[i, 0]:.17g}"
        fy = "" if np.isnan(fixes[i, 1]) else f"{fixes[i, 1]:.17g}"
        vals = [f"{t[i]:.17g}", fx, fy] + [f"{v:.17g}" for v in mix[i].ravel()]
        lines.append(",".join(vals + [f"{gt[i, 0]:.17g}", f"{gt[i, 1]:.17g}"]))
    path.write_text("\n".join(lines) + "\n")
    return {"t": t, "fixes": fixes, "mixtures": mix, "ground_truth": gt}


@pytest.mark.parametrize(
    "args",
    [
        ["--filter", "spf", "--gating", "none", "--level", "0"],
        ["--filter", "gsf", "--gating", "gm", "--level", "0.01"],
        ["--filter", "gsf", "--gating", "mixture_chi2", "--level", "0.025"],
        [],  # the defaults: the recommended gsf + mixture_chi2 at 1 %
        ["--error-share", "0.4", "--error-tau", "5"],  # ... with the correlated state
    ],
)
def test_cpp_program_matches_python_runner(
    tmp_path: Path, rng: np.random.Generator, args: list[str]
) -> None:
    exe = _kse_track_binary()
    d = _write_csv(tmp_path / "in.csv", rng)
    out = subprocess.run(
        [str(exe), str(tmp_path / "in.csv"), str(tmp_path / "out.csv"), *args],
        capture_output=True,
        text=True,
    )
    assert out.returncode == 0, out.stderr
    assert "d_err" in out.stdout
    track = np.genfromtxt(tmp_path / "out.csv", delimiter=",", names=True)
    opts = dict(zip(args[::2], args[1::2], strict=True))
    cfg = kse.TrackConfig(
        filter=opts.get("--filter", "gsf"),
        gating=opts.get("--gating", "mixture_chi2"),
        reject_level=float(opts.get("--level", 0.01)),
        error_share=float(opts.get("--error-share", 0.0)),
        error_tau=float(opts.get("--error-tau", 10.0)),
    )
    tag = "the recommended configuration"
    if not args:
        assert f"{tag} without its correlated fix-error state" in out.stdout
    elif "--error-share" in opts:
        assert "fix-error correlation share 0.4" in out.stdout and f"-- {tag}\n" in out.stdout
    else:
        assert "not the recommended" in out.stdout
    ref = kse.run_track(d["t"], d["fixes"], d["mixtures"], cfg, d["ground_truth"])
    got = np.c_[[track[c] for c in ("x", "y", "theta", "v", "theta_dot")]].T
    np.testing.assert_allclose(got, ref.states, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(track["p_xy"], ref.covs[:, 0, 1], rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(track["rejected"].astype(bool), ref.rejected)
    np.testing.assert_allclose(track["error"], ref.error, rtol=1e-12, atol=1e-12)


def test_cpp_program_rejects_bad_input(tmp_path: Path) -> None:
    exe = _kse_track_binary()
    (tmp_path / "bad.csv").write_text("t,x,y,w0,sx0,sy0,rho0\n0,1,2,1,1,1,0\n0,1,2,1,1,1,0\n")
    out = subprocess.run(
        [str(exe), str(tmp_path / "bad.csv"), str(tmp_path / "o.csv")],
        capture_output=True,
        text=True,
    )
    assert out.returncode == 2
    assert "t: must be strictly increasing" in out.stderr
    assert not (tmp_path / "o.csv").exists()


# One model's error_correlation.json as kse experiment writes it (models/k*/...): share, tau,
# max_sigma and the per-regime keys, which kse track and kse_track read past.
_CORRELATION = {
    "share": 0.45,
    "tau": 7.5,
    "max_sigma": 1.2,
    "regime_sigma": [2.0, 1.5],
    "regime_scale": 1.0,
    "regime_fit": [{"scale": 1.0, "loss": 3.5}],
    "regime_base": [2.0, 1.5],
    "regime_scales": [1.0, 1.0],
    "regime_refine": [{"scales": [1.0, 1.0], "loss": 3.5}],
    "share_loss": 4.0,
    "regime_loss": 3.5,
    "error_model": "regime",
}


@pytest.mark.parametrize("extra", [[], ["--error-share", "0.2", "--error-tau", "3"]])
def test_cpp_program_reads_error_correlation(
    tmp_path: Path, rng: np.random.Generator, extra: list[str]
) -> None:
    """--error-correlation FILE sets what kse track's --error-correlation sets (share, tau,
    max_sigma; --error-share / --error-tau win over the file), in file mode and --stream."""
    from kse.track.configure import error_settings

    exe = _kse_track_binary()
    d = _write_csv(tmp_path / "in.csv", rng)
    corr = tmp_path / "error_correlation.json"
    corr.write_text(json.dumps(_CORRELATION, indent=2))
    args = ["--error-correlation", str(corr), *extra]
    out = subprocess.run(
        [str(exe), str(tmp_path / "in.csv"), str(tmp_path / "out.csv"), *args],
        capture_output=True,
        text=True,
    )
    assert out.returncode == 0, out.stderr
    cfg = kse.TrackConfig(filter="gsf", gating="mixture_chi2", reject_level=0.01)
    opts = dict(zip(extra[::2], extra[1::2], strict=True))
    share = float(opts["--error-share"]) if extra else None
    tau = float(opts["--error-tau"]) if extra else None
    error_settings(cfg, corr, share, tau)
    assert cfg.error_max_sigma == 1.2
    share_text = f"fix-error correlation share {cfg.error_share:.6f}, tau {cfg.error_tau:.6f} s"
    assert share_text in out.stdout
    assert (f"(from {corr})" in out.stdout) == (not extra)
    ref = kse.run_track(d["t"], d["fixes"], d["mixtures"], cfg, d["ground_truth"])
    track = np.genfromtxt(tmp_path / "out.csv", delimiter=",", names=True)
    got = np.c_[[track[c] for c in ("x", "y", "theta", "v", "theta_dot")]].T
    np.testing.assert_allclose(got, ref.states, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(track["rejected"].astype(bool), ref.rejected)
    streamed = subprocess.run(
        [str(exe), "--stream", *args],
        input=(tmp_path / "in.csv").read_text(),
        capture_output=True,
        text=True,
    )
    assert streamed.returncode == 0, streamed.stderr
    assert streamed.stdout == (tmp_path / "out.csv").read_text()


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (None, "cannot open"),
        ("{not json", "not valid JSON at byte 1"),
        ('{"share": 0.4, "tau": 5} x', "unexpected text after the JSON value"),
        ("[0.4, 5]", "must be a JSON object"),
        ('{"share": 0.4}', "tau is required"),
        ('{"share": 1.5, "tau": 5}', "share must lie in [0, 1), got 1.5"),
        ('{"share": 0.4, "tau": 0}', "tau must be > 0 seconds"),
        ('{"share": "0.4", "tau": 5}', "share must be a number"),
        ('{"share": 0.4, "tau": 5, "error_model": "white"}', "error_model: must be"),
        ('{"share": 0.4, "tau": 5, "regime_sigma": [1, -2]}', "regime_sigma: must be a list"),
        # the experiment's top-level file (one entry per model), not one model's
        ('{"k3": {"share": 0.4, "tau": 5}}', "unknown field 'k3'"),
    ],
)
def test_cpp_program_rejects_bad_error_correlation(
    tmp_path: Path, content: str | None, message: str
) -> None:
    exe = _kse_track_binary()
    (tmp_path / "in.csv").write_text("t,x,y,w0,sx0,sy0,rho0\n0,1,2,1,1,1,0\n1,2,2,1,1,1,0\n")
    corr = tmp_path / "corr.json"
    if content is not None:
        corr.write_text(content)
    out = subprocess.run(
        [
            str(exe),
            str(tmp_path / "in.csv"),
            str(tmp_path / "o.csv"),
            "--error-correlation",
            str(corr),
        ],
        capture_output=True,
        text=True,
    )
    assert out.returncode == 2
    assert f"kse_track: error: --error-correlation {corr}: " in out.stderr
    assert message in out.stderr
    assert not (tmp_path / "o.csv").exists()


def test_cli_track_and_plot(tmp_path: Path, rng: np.random.Generator) -> None:
    d = _write_csv(tmp_path / "in.csv", rng)
    np.testing.assert_allclose(read_track_csv(tmp_path / "in.csv")["mixtures"], d["mixtures"])
    png = tmp_path / "track.png"
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "kse",
            "track",
            str(tmp_path / "in.csv"),
            str(tmp_path / "out.csv"),
            "--filter",
            "gsf",
            "--plot",
            str(png),
        ],
        capture_output=True,
        text=True,
    )
    assert out.returncode == 0, out.stderr
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    track = np.genfromtxt(tmp_path / "out.csv", delimiter=",", names=True)
    # kse track's defaults: the recommended mixture chi2 gate at 1 % (RECOMMENDED)
    cfg = kse.TrackConfig(filter="gsf", gating="mixture_chi2", reject_level=0.01)
    ref = kse.run_track(d["t"], d["fixes"], d["mixtures"], cfg)
    assert "configuration: gsf, mixture_chi2 gate at 1 %, white fix errors" in out.stdout
    assert "the recommended configuration without its correlated fix-error state" in out.stdout
    np.testing.assert_allclose(track["x"], ref.states[:, 0], rtol=1e-12, atol=1e-12)


def test_ellipse_points_lie_on_the_level_set() -> None:
    cov = np.array([[4.0, 1.2], [1.2, 1.0]])
    pts = ellipse_points([1.0, 2.0], cov, level=0.954)
    d2 = np.einsum("ni,ij,nj->n", pts - [1, 2], np.linalg.inv(cov), pts - [1, 2])
    np.testing.assert_allclose(d2, -2 * np.log(1 - 0.954), rtol=1e-10)
    with pytest.raises(ValueError, match="level"):
        ellipse_points([0, 0], cov, level=1.0)


def test_plot_track_into_axes(rng: np.random.Generator) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots()
    s = np.c_[np.arange(20.0), np.zeros((20, 4))]
    covs = np.tile(np.eye(5), (20, 1, 1))
    assert plot_track(ax, np.arange(20.0), s, covs, every=5) is ax
    assert len(ax.lines) >= 4 + 1
    with pytest.raises(ValueError, match="covs"):
        plot_track(ax, np.arange(20.0), s, covs[:3])
    plt.close(fig)
