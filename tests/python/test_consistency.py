# SPDX-License-Identifier: Apache-2.0
"""kse.track.consistency: NEES, its windowed mean and band, the radius for a probability level, the
consistency plot and summary. Oracles: Monte Carlo with fixed seeds, scipy.stats.chi2,
scipy.integrate.quad of the polar form of the cdf, closed forms."""

from pathlib import Path

import numpy as np
import pytest
from scipy import integrate, stats

from kse.track import consistency as kc

LEVELS = (0.683, 0.954, 0.997)


def _random_covs(rng: np.random.Generator, n: int) -> np.ndarray:
    a = rng.normal(size=(n, 2, 2))
    return a @ a.transpose(0, 2, 1) + 0.05 * np.eye(2)


def _cov(sx: float, sy: float, theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    r = np.array([[c, -s], [s, c]])
    return r @ np.diag([sx * sx, sy * sy]) @ r.T


# --- radius_for_level ---------------------------------------------------------------------


@pytest.mark.parametrize(
    "cov",
    [_cov(3.0, 1.0, 0.4), _cov(2.0, 0.05, -1.1), _cov(1.0, 0.9, 2.0)],
    ids=["3:1", "40:1", "near-isotropic"],
)
def test_radius_matches_monte_carlo(cov: np.ndarray) -> None:
    rng = np.random.default_rng(20240611)
    e = rng.multivariate_normal([0.0, 0.0], cov, size=1_000_000)
    norms = np.hypot(e[:, 0], e[:, 1])
    for level in (0.5, *LEVELS):
        r = kc.radius_for_level(cov[None], level)[0]
        # The MC quantile itself scatters: relative sd ~1e-3 (2e-3 at 99.7 % for 40:1; measured
        # over 20 seeds), so 0.3 % is a coarse check; test_radius_inverts_the_exact_cdf is the
        # tight one. The fraction of draws inside r is binomial: 4 sd.
        assert r == pytest.approx(np.quantile(norms, level), rel=3e-3), level
        sd = np.sqrt(level * (1 - level) / norms.size)
        assert np.mean(norms <= r) == pytest.approx(level, abs=4 * sd), level


def test_radius_isotropic_closed_form(rng: np.random.Generator) -> None:
    lam = rng.uniform(1e-4, 1e4, 50)
    th = rng.uniform(0, np.pi, 50)
    covs = np.stack([_cov(np.sqrt(v), np.sqrt(v), t) for v, t in zip(lam, th, strict=True)])
    for level in (1e-6, 0.1, *LEVELS, 0.99999):
        want = np.sqrt(-2.0 * lam * np.log1p(-level))
        np.testing.assert_allclose(kc.radius_for_level(covs, level), want, rtol=1e-9)


def _polar_cdf(r: float, l1: float, l2: float) -> float:
    """P(|e| <= r) = (2 / pi) int_0^{pi/2} (1 - exp(-r^2 / (2 (l1 cos^2 + l2 sin^2)))) dθ: an
    independent representation (a different integral from the one kse uses)."""

    def f(t: float) -> float:
        return -np.expm1(-r * r / (2.0 * (l1 * np.cos(t) ** 2 + l2 * np.sin(t) ** 2)))

    val, _ = integrate.quad(f, 0.0, np.pi / 2, epsabs=1e-15, epsrel=1e-13, limit=200)
    return 2.0 / np.pi * val


@pytest.mark.parametrize("ratio", [0.9, 0.3, 1e-2, 1e-4])
def test_radius_inverts_the_exact_cdf(ratio: float) -> None:
    l1 = 2.5
    cov = np.diag([l1, l1 * ratio])[None]
    for level in (0.01, 0.5, *LEVELS):
        r = kc.radius_for_level(cov, level)[0]
        assert _polar_cdf(r, l1, l1 * ratio) == pytest.approx(level, abs=1e-10)


def test_radius_degenerate_covariances() -> None:
    level = 0.954
    covs = np.array(
        [
            np.diag([4.0, 0.0]),  # a line: |e| = 2 |z1|
            np.zeros((2, 2)),
            np.full((2, 2), np.nan),
            np.diag([1.0, -1.0]),  # not a covariance
            np.diag([1.0, -1e-14]),  # round-off below zero
        ]
    )
    r = kc.radius_for_level(covs, level)
    assert r[0] == pytest.approx(2.0 * stats.norm.ppf(0.5 + level / 2), rel=1e-12)
    assert r[1] == 0.0
    assert np.isnan(r[2]) and np.isnan(r[3])
    assert r[4] == pytest.approx(stats.norm.ppf(0.5 + level / 2), rel=1e-9)
    # the leading 2x2 block of a 5x5 state covariance is used
    big = np.zeros((1, 5, 5))
    big[0, :2, :2] = _cov(2.0, 1.0, 0.3)
    big[0, 2:, 2:] = np.eye(3) * 100
    assert kc.radius_for_level(big, level)[0] == kc.radius_for_level(big[:, :2, :2], level)[0]
    assert kc.radius_for_level(np.zeros((0, 2, 2)), level).shape == (0,)


def test_radius_is_continuous_across_the_closed_form_switches() -> None:
    level = 0.683
    # l2 / l1 just below and above 1e-15 (line) and 1 - 1e-12 (isotropic)
    for a, b in ((0.9e-15, 1.1e-15), (1.0 - 1.1e-12, 1.0 - 0.9e-12)):
        lo = kc.radius_for_level(np.diag([1.0, a])[None], level)[0]
        hi = kc.radius_for_level(np.diag([1.0, b])[None], level)[0]
        assert lo == pytest.approx(hi, rel=1e-12)


# --- NEES ------------------------------------------------------------------------------------


def test_nees_matches_explicit_inverse_and_nan_rows(rng: np.random.Generator) -> None:
    covs = _random_covs(rng, 200)
    e = rng.normal(size=(200, 2)) * 2
    want = np.einsum("ni,nij,nj->n", e, np.linalg.inv(covs), e)
    e[3] = np.nan
    covs[7, 0, 1] = np.nan
    got = kc.nees_position(e, covs)
    assert np.isnan(got[3]) and np.isnan(got[7])
    ok = np.ones(200, bool)
    ok[[3, 7]] = False
    np.testing.assert_allclose(got[ok], want[ok], rtol=1e-9)


def test_nees_of_draws_from_the_covariances_is_chi2_2(rng: np.random.Generator) -> None:
    n = 4000
    covs = _random_covs(rng, n)
    e = np.einsum("nij,nj->ni", np.linalg.cholesky(covs), rng.standard_normal((n, 2)))
    nees = kc.nees_position(e, covs)
    lo, hi = kc.nees_band(n, 0.99)
    assert lo < nees.mean() < hi
    assert stats.kstest(nees, stats.chi2(2).cdf).pvalue > 1e-3
    # windows of independent steps: about 95 % of disjoint windows fall in the 95 % band
    w = 20
    means = kc.windowed_mean_nees(nees, w)[w // 2 :: w]
    means = means[np.isfinite(means)]
    lo, hi = kc.nees_band(w)
    frac = np.mean((means >= lo) & (means <= hi))
    assert frac == pytest.approx(0.95, abs=3 * np.sqrt(0.95 * 0.05 / means.size))


def test_nees_singular_covariances_do_not_raise() -> None:
    covs = np.array([np.diag([4.0, 0.0]), np.diag([4.0, 0.0]), np.zeros((2, 2)), -np.eye(2)])
    e = np.array([[2.0, 0.0], [2.0, 0.5], [0.0, 0.0], [1.0, 0.0]])
    got = kc.nees_position(e, covs)
    assert got[0] == pytest.approx(1.0)  # pseudo-inverse: the error lies in the range of P
    assert got[1] == np.inf  # error where P claims zero variance
    assert got[2] == 0.0
    assert got[3] == np.inf


# --- windowed mean and band ------------------------------------------------------------------


def test_windowed_mean_skips_gaps_and_is_nan_at_the_edges(rng: np.random.Generator) -> None:
    x = rng.chisquare(2, 60)
    x[[5, 6, 30]] = np.nan
    for w in (1, 4, 7):
        got = kc.windowed_mean_nees(x, w)
        idx = np.flatnonzero(~np.isnan(x))
        want = np.full(60, np.nan)
        for k, i in enumerate(idx):
            a = k - w // 2
            if a >= 0 and a + w <= idx.size:
                want[i] = x[idx[a : a + w]].mean()
        np.testing.assert_allclose(got, want, rtol=1e-12)
    x[40] = np.inf
    got = kc.windowed_mean_nees(x, 3)
    assert np.all(np.isinf(got[[39, 40, 41]])) and np.isfinite(got[43])
    assert np.all(np.isnan(kc.windowed_mean_nees(x[:2], 3)))


def test_band_against_scipy_chi2() -> None:
    for w in (1, 2, 10, 50, 1000):
        for prob in (0.9, 0.95, 0.99):
            lo, hi = kc.nees_band(w, prob)
            # the mean of W chi2_2 values is chi2_2W / W
            assert stats.chi2.cdf(lo * w, 2 * w) == pytest.approx((1 - prob) / 2, abs=1e-12)
            assert stats.chi2.sf(hi * w, 2 * w) == pytest.approx((1 - prob) / 2, abs=1e-12)
    # W = 1: chi2_2 quantiles in closed form, -2 ln(1 - q)
    lo, hi = kc.nees_band(1, 0.95)
    assert lo == pytest.approx(-2 * np.log(1 - 0.025), rel=1e-12)
    assert hi == pytest.approx(-2 * np.log(0.025), rel=1e-12)


def test_band_by_simulation() -> None:
    rng = np.random.default_rng(7)
    w = 25
    means = rng.chisquare(2, size=(200_000, w)).mean(axis=1)
    lo, hi = kc.nees_band(w, 0.95)
    assert np.mean((means >= lo) & (means <= hi)) == pytest.approx(0.95, abs=0.003)


# --- plot and summary ------------------------------------------------------------------------


def _panel(rng: np.random.Generator, n: int, scale: float, label: str) -> kc.ConsistencyPanel:
    t = np.arange(n) * 0.1
    covs = np.stack([_cov(2.0 + np.sin(i / 30), 0.8, i / 50) for i in range(n)])
    e = scale * np.einsum("nij,nj->ni", np.linalg.cholesky(covs), rng.standard_normal((n, 2)))
    e[n // 2] = [60.0, 0.0]  # one spike: zoom must not flatten the rest
    rejected = rng.random(n) < 0.05
    restarts = np.zeros(n, bool)
    restarts[n // 3] = True
    return kc.ConsistencyPanel(
        label, "day", t, covs, error_xy=e, rejected=rejected, restarts=restarts
    )


def _assert_png(path: Path) -> np.ndarray:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    img = plt.imread(path)
    assert img.ndim == 3 and img.shape[0] > 100 and img.shape[1] > 100
    return img


def test_plot_one_and_three_panels(tmp_path: Path, rng: np.random.Generator) -> None:
    one = kc.plot_consistency([_panel(rng, 400, 1.0, "SPF")], tmp_path / "one.png")
    assert one == tmp_path / "one.png"
    img1 = _assert_png(one)
    panels = [_panel(rng, 400, s, f"f{s}") for s in (0.5, 1.0, 2.0)]
    as_dict = {k: getattr(panels[2], k) for k in ("label", "condition", "t", "covs")}
    as_dict.update(error=np.hypot(*panels[2].error_xy.T), nees=np.full(400, 2.0))  # type: ignore[union-attr]
    three = kc.plot_consistency(
        [panels[0], panels[1], as_dict], tmp_path / "three.png", title="t", window=20
    )
    img3 = _assert_png(three)
    assert img3.shape[1] > 2 * img1.shape[1]
    assert not list(tmp_path.glob("*.tmp"))


def test_plot_degenerate_inputs(tmp_path: Path) -> None:
    n = 30
    nan_panel = {
        "label": "none",
        "condition": "night",
        "t": np.arange(n, dtype=float),
        "covs": np.full((n, 2, 2), np.nan),
        "error": np.full(n, np.nan),
        "nees": np.full(n, np.nan),
    }
    one_step = {
        "label": "one",
        "condition": "night",
        "t": np.array([0.0]),
        "covs": np.eye(2)[None],
        "error_xy": np.array([[0.3, 0.1]]),
        "rejected": np.array([True]),
        "restarts": np.array([True]),
    }
    zero = {
        "label": "zero",
        "condition": "night",
        "t": np.arange(n, dtype=float),
        "covs": np.zeros((n, 2, 2)),
        "error_xy": np.zeros((n, 2)),
    }
    with np.errstate(all="raise"):
        for k, panels in enumerate([[nan_panel], [one_step], [nan_panel, one_step, zero]]):
            _assert_png(kc.plot_consistency(panels, tmp_path / f"d{k}.png"))
    rows = kc.consistency_summary([nan_panel, one_step])
    assert rows[0]["steps"] == 0 and np.isnan(rows[0]["anees"])
    assert np.isnan(rows[0]["inside_68.3"])
    assert rows[1]["steps"] == 1 and rows[1]["inside_99.7"] == 1.0
    assert rows[1]["anees"] == pytest.approx(0.1)


def test_summary_of_a_consistent_filter(rng: np.random.Generator) -> None:
    n = 20_000
    covs = _random_covs(rng, n)
    e = np.einsum("nij,nj->ni", np.linalg.cholesky(covs), rng.standard_normal((n, 2)))
    e[:10] = np.nan
    row = kc.consistency_summary(
        [{"label": "a", "condition": "c", "t": np.arange(n), "covs": covs, "error_xy": e}]
    )[0]
    assert row["steps"] == n - 10 and row["nees_steps"] == n - 10
    for lv in LEVELS:
        assert row[f"inside_{100 * lv:.1f}"] == pytest.approx(lv, abs=4 * np.sqrt(lv / n))
    lo, hi = kc.nees_band(n - 10, 0.999)
    assert lo < row["anees"] < hi


def test_bad_input_names_the_argument(tmp_path: Path) -> None:
    eye = np.tile(np.eye(2), (4, 1, 1))
    with pytest.raises(ValueError, match="errors"):
        kc.nees_position(np.zeros((4, 3)), eye)
    with pytest.raises(ValueError, match="covs"):
        kc.nees_position(np.zeros((4, 2)), eye[:3])
    with pytest.raises(ValueError, match="covs"):
        kc.radius_for_level(np.zeros((4, 2)), 0.5)
    for bad in (0.0, 1.0, -0.1, float("nan")):
        with pytest.raises(ValueError, match="level"):
            kc.radius_for_level(eye, bad)
    for w in (0, -3, 2.5, True):
        with pytest.raises(ValueError, match="window"):
            kc.windowed_mean_nees(np.ones(4), w)  # type: ignore[arg-type]
        with pytest.raises(ValueError, match="window"):
            kc.nees_band(w)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="nees"):
        kc.windowed_mean_nees(np.ones((4, 1)), 2)
    with pytest.raises(ValueError, match="nees"):
        kc.windowed_mean_nees(-np.ones(4), 2)
    with pytest.raises(ValueError, match="prob"):
        kc.nees_band(5, 1.5)
    good = {
        "label": "a",
        "condition": "c",
        "t": np.arange(4.0),
        "covs": eye,
        "error_xy": np.ones((4, 2)),
    }
    cases = [
        ({"t": np.zeros((4, 1))}, r"panels\[0\]\.t"),
        ({"covs": eye[:3]}, r"panels\[0\]\.covs"),
        ({"error_xy": np.ones((3, 2))}, r"panels\[0\]\.error_xy"),
        ({"error_xy": None}, r"panels\[0\]\.error"),
        ({"error_xy": None, "error": np.ones(4)}, r"panels\[0\]\.nees"),
        ({"rejected": np.ones(3, bool)}, r"panels\[0\]\.rejected"),
        ({"restarts": np.ones(5, bool)}, r"panels\[0\]\.restarts"),
        ({"colour": "red"}, r"panels\[0\].*colour"),
    ]
    for change, msg in cases:
        with pytest.raises(ValueError, match=msg):
            kc.plot_consistency([{**good, **change}], tmp_path / "x.png")
    with pytest.raises(ValueError, match="panels"):
        kc.plot_consistency([], tmp_path / "x.png")
    with pytest.raises(ValueError, match=r"panels\[1\]"):
        kc.consistency_summary([good, {"label": "b"}])
    with pytest.raises(ValueError, match="window"):
        kc.plot_consistency([good], tmp_path / "x.png", window=0)
    assert not (tmp_path / "x.png").exists()
