# SPDX-License-Identifier: Apache-2.0
"""kse.evaluate_track (issue 25): the statistics of Table I computed from a track and its ground
truth equal run_track's with that ground truth bit for bit (SPF and GSF, every gate, the white,
share and per-fix error models); kse._core.position_nees_batch, the one position NEES (the
C++ kse::position_nees behind kse.eval.nees_position), against the numpy closed form and the
singular-P rule; bad input is a ValueError naming the argument."""

from __future__ import annotations

import numpy as np
import pytest

import kse
from kse import _core
from kse.eval import metrics
from test_tracker import DENSE, ERROR_MODELS, GATINGS

FIELDS = ("error", "level", "level_exact", "nees", "inside", "credibility", "credibility_exact")
SCALARS = ("d_err", "anees", "fix_error")


def _same_bits(a: object, b: object) -> bool:
    x, y = np.asarray(a), np.asarray(b)
    return x.dtype == y.dtype and x.shape == y.shape and x.tobytes() == y.tobytes()


@pytest.mark.parametrize("filt", ["spf", "gsf"])
@pytest.mark.parametrize(("gating", "level"), GATINGS)
@pytest.mark.parametrize("model", sorted(ERROR_MODELS))
def test_evaluate_track_is_run_tracks_statistics_bitwise(
    filt: str, gating: str, level: float, model: str
) -> None:
    t, fixes, mix, truth, sigma = DENSE[0]
    kw, use_sigma = ERROR_MODELS[model]
    cfg = kse.TrackConfig(filter=filt, gating=gating, reject_level=level, **kw)
    s = sigma if use_sigma else None
    with_gt = kse.run_track(t, fixes, mix, cfg, ground_truth=truth, error_sigma=s)
    track = kse.run_track(t, fixes, mix, cfg, error_sigma=s)
    assert track.d_err is None and track.nees is None
    assert _same_bits(track.states, with_gt.states)  # the filter never sees the ground truth
    for res in (track, with_gt):
        ev = kse.evaluate_track(res, truth)
        assert isinstance(ev, kse.TrackEvaluation)
        for name in FIELDS:
            assert _same_bits(getattr(ev, name), getattr(with_gt, name)), name
        for name in SCALARS:
            assert _same_bits(float(getattr(ev, name)), float(getattr(with_gt, name))), name


def test_evaluate_track_checks_its_arguments() -> None:
    t, fixes, mix, truth, _ = DENSE[1]
    res = kse.run_track(t, fixes, mix, kse.TrackConfig())
    with pytest.raises(ValueError, match=r"ground_truth: must have shape \(N, 2\) = \(300, 2\)"):
        kse.evaluate_track(res, truth[:-1])
    bad = truth.copy()
    bad[5, 0] = np.nan
    with pytest.raises(ValueError, match="ground_truth: must be finite"):
        kse.evaluate_track(res, bad)
    ev = kse.evaluate_track(res, truth)
    assert "TrackEvaluation(N=300" in repr(ev)
    on = np.asarray(res.initialized)
    assert np.all(ev.error[~on] == 0.0) and np.all(ev.error[on] > 0.0)


def _random_covs(rng: np.random.Generator, n: int) -> np.ndarray:
    a = rng.normal(size=(n, 2, 2))
    return np.einsum("nij,nkj->nik", a, a) + 0.05 * np.eye(2)


def test_position_nees_batch_is_the_closed_form() -> None:
    rng = np.random.default_rng(3)
    covs = _random_covs(rng, 300)
    e = rng.normal(size=(300, 2)) * 2
    want = np.einsum("ni,nij,nj->n", e, np.linalg.inv(covs), e)
    got = _core.position_nees_batch(e, covs)
    np.testing.assert_allclose(got, want, rtol=1e-12)
    # (N, d, d): the leading 2x2 block; metrics.nees_position delegates to it
    big = np.zeros((300, 5, 5))
    big[:, :2, :2] = covs
    big[:, 2:, 2:] = np.eye(3)
    assert _same_bits(_core.position_nees_batch(e, big), got)
    assert _same_bits(metrics.nees_position(e, covs), got)
    # an asymmetric P counts as its symmetric part
    asym = covs.copy()
    asym[:, 0, 1] += 0.01
    asym[:, 1, 0] -= 0.01
    np.testing.assert_allclose(_core.position_nees_batch(e, asym), got, rtol=1e-12)


def test_position_nees_batch_singular_rule_and_nan_rows() -> None:
    covs = np.array(
        [np.diag([4.0, 0.0]), np.diag([4.0, 0.0]), np.zeros((2, 2)), -np.eye(2), np.eye(2)] * 2
    )
    e = np.array([[2.0, 0.0], [2.0, 0.5], [0.0, 0.0], [1.0, 0.0], [1.0, 1.0]] * 2)
    e[5 + 4] = np.nan
    covs[5 + 3, 1, 0] = np.inf
    got = _core.position_nees_batch(e, covs)
    assert got[0] == pytest.approx(1.0)  # the error lies in the range of P
    assert got[1] == np.inf  # an error where P claims zero variance
    assert got[2] == 0.0 and got[3] == np.inf and got[4] == 2.0
    assert np.isnan(got[8]) and np.isnan(got[9])
    assert got.shape == (10,) and got.dtype == np.float64
    assert _core.position_nees_batch(np.zeros((0, 2)), np.zeros((0, 2, 2))).shape == (0,)


@pytest.mark.parametrize(
    ("errors", "covs", "match"),
    [
        (np.zeros((3, 3)), np.zeros((3, 2, 2)), r"errors: must have shape \(N, 2\)"),
        (np.zeros((3, 2)), np.zeros((2, 2, 2)), r"covs: must have shape \(3, 2, 2\)"),
        (np.zeros((3, 2)), np.zeros((3, 2, 3)), "covs: must have shape"),
        (np.zeros((3, 2)), np.zeros((3, 1, 1)), "covs: must have shape"),
        ("x", np.zeros((3, 2, 2)), "errors: must be an array of numbers"),
    ],
)
def test_position_nees_batch_bad_shapes_name_the_argument(
    errors: object, covs: object, match: str
) -> None:
    with pytest.raises(ValueError, match=match):
        _core.position_nees_batch(errors, covs)
    with pytest.raises(ValueError, match=match):
        metrics.nees_position(errors, covs)  # type: ignore[arg-type]
