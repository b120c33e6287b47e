# SPDX-License-Identifier: Apache-2.0
"""track.png's error panel: the level-p bound is the ellipse's semi-major axis, and the frames
whose error leaves it are marked (issue 29 item 4)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from scipy.stats import chi2  # noqa: E402

from kse.io.plotting import _error_panel, error_bound, plot_track  # noqa: E402


def test_error_bound_is_the_semi_major_axis(rng: np.random.Generator) -> None:
    a = rng.normal(size=(20, 2, 2))
    covs = a @ np.swapaxes(a, 1, 2) + 0.1 * np.eye(2)
    got = error_bound(covs, 0.954)
    want = [np.sqrt(chi2.ppf(0.954, 2) * np.linalg.eigvalsh(c).max()) for c in covs]
    np.testing.assert_allclose(got, want, rtol=1e-12)
    # a point at that distance along the major axis lies on the ellipse: Mahalanobis^2 = chi2
    c = covs[0]
    w, v = np.linalg.eigh(c)
    x = got[0] * v[:, -1]
    assert x @ np.linalg.solve(c, x) == pytest.approx(chi2.ppf(0.954, 2))
    with pytest.raises(ValueError, match="level: must lie in"):
        error_bound(covs, 1.0)


def test_error_panel_marks_the_frames_outside_the_bound(tmp_path: Path) -> None:
    n = 50
    t = np.arange(n) * 0.1
    gt = np.zeros((n, 2))
    s = np.zeros((n, 5))
    s[:, 0] = np.where(np.arange(n) < 40, 0.5, 5.0)  # 1 m bound: the last 10 frames leave it
    covs = np.tile(np.eye(5) * (1.0 / chi2.ppf(0.954, 2)), (n, 1, 1))
    fig, ax = plt.subplots()
    _error_panel(ax, t, s, gt, None, error_bound(covs), 0.954)
    marked = [ln for ln in ax.lines if ln.get_label().startswith("outside the bound")]
    assert len(marked) == 1 and marked[0].get_label() == "outside the bound (20% of frames)"
    np.testing.assert_allclose(marked[0].get_xdata(), t[40:])
    plt.close(fig)
    out = plot_track(tmp_path / "track.png", t, s, covs, gt=gt)
    assert out.is_file() and out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
