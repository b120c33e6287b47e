# SPDX-License-Identifier: Apache-2.0
"""The location prior (kse.frontend.prior) on a synthetic straight drive: a wrong, far-away
candidate with more inliers wins without the prior and is skipped with it."""

from __future__ import annotations

import numpy as np
import pytest

import kse
from kse.frontend.prior import choose_with_prior


def _drive() -> tuple[np.ndarray, ...]:
    n = 60
    t = np.arange(n) * 0.1
    truth = np.c_[10.0 * t, np.zeros(n)]  # 10 m/s along x
    ref_xy = np.r_[np.c_[np.arange(0.0, 70.0), np.zeros(70)], [[300.0, 250.0]]]
    wrong = len(ref_xy) - 1
    near = np.rint(truth[:, 0]).astype(np.int64)
    cand_ref = np.c_[near, np.full(n, wrong)]
    cand_inl = np.c_[np.full(n, 40), np.full(n, -1)]
    cand_inl[30:36, 1] = 60  # frames 30-35: the look-alike has more inliers
    ref = np.where(cand_inl[:, 1] > cand_inl[:, 0], wrong, near)
    mix = np.tile([1.0, 2.0, 2.0, 0.0], (n, 1, 1))
    return t, truth, ref_xy, cand_ref, cand_inl, ref, mix


def test_prior_skips_the_far_candidate() -> None:
    t, truth, ref_xy, cand_ref, cand_inl, ref, mix = _drive()
    cfg = kse.TrackConfig(filter="gsf", gating="none")
    calls: list[tuple[int, int]] = []

    def mixture_for(i: int, j: int) -> np.ndarray:
        calls.append((i, j))
        return mix[i]

    pc = choose_with_prior(t, ref_xy, cand_ref, cand_inl, ref, mix, mixture_for, cfg, 25)
    # the oracle: the true positions; every fix ends within 1 m of them
    err = np.hypot(*(pc.fix_xy - truth).T)
    assert np.all(err < 1.0), err
    assert set(np.flatnonzero(pc.changed)) == set(range(30, 36))
    assert sorted(calls) == [(i, int(cand_ref[i, 0])) for i in range(30, 36)]
    # without the prior those frames are 300 m off; the track follows the truth with it
    assert np.all(np.hypot(*(ref_xy[ref[30:36]] - truth[30:36]).T) > 200)
    assert np.max(np.hypot(*(np.asarray(pc.track.states)[:, :2] - truth).T)) < 2.0


def test_prior_gives_no_fix_when_nothing_is_inside() -> None:
    t, truth, ref_xy, cand_ref, cand_inl, ref, mix = _drive()
    cand_inl[30:36, 0] = 10  # the right candidate below min_inliers: nothing left
    ref[30:36] = len(ref_xy) - 1
    cfg = kse.TrackConfig(filter="spf", gating="none")
    pc = choose_with_prior(t, ref_xy, cand_ref, cand_inl, ref, mix, lambda i, j: mix[i], cfg, 25)
    assert np.all(pc.ref[30:36] == -1) and np.all(np.isnan(pc.fix_xy[30:36]))
    assert np.all(pc.ref[:30] == ref[:30]) and np.all(pc.ref[36:] == ref[36:])
    with pytest.raises(ValueError, match="level must lie in"):
        choose_with_prior(
            t, ref_xy, cand_ref, cand_inl, ref, mix, lambda i, j: mix[i], cfg, 25, 1.0
        )
