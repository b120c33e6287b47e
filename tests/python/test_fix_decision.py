# SPDX-License-Identifier: Apache-2.0
"""The fix decision (kse.frontend.verify.FixRule / decide_fix, issue 27): against a brute-force
oracle written from the definition, closed-form cases, the old count rule kept reachable, the
front end's wiring (kse.frontend.pipeline) and the no-fix diagnosis (kse.app.nofix)."""

from __future__ import annotations

import math
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

from kse.app.nofix import no_fix_diagnosis
from kse.frontend import pipeline
from kse.frontend.features import Features, SiftExtractor
from kse.frontend.matching import Matches, MnnRatioMatcher
from kse.frontend.pipeline import QueryResults
from kse.frontend.semantics import NoLabels
from kse.frontend.verify import FixRule, VerifyConfig, decide_fix

FAR, NEAR = (100.0, 0.0), (5.0, 0.0)  # from a best candidate at the origin: 100 m, 5 m


def _oracle(counts: list[int], xy: list[tuple[float, float]], thr: int, rule: FixRule) -> Any:
    """(ok, k, other) from the definition, by loops: the first of the most; the most inliers
    at another place (farther than separation_m; a NaN position is none); the tests."""
    k = 0
    for i, c in enumerate(counts):
        if c > counts[k]:
            k = i
    other = 0
    for i, c in enumerate(counts):
        d = math.dist(xy[i], xy[k]) if not any(map(math.isnan, (*xy[i], *xy[k]))) else -1.0
        if d > rule.separation_m and c > other:
            other = c
    best = counts[k]
    floor = math.ceil(rule.floor_share * thr - 1e-9)
    ok = best >= thr or (rule.kind == "distinct" and best >= floor and best >= rule.ratio * other)
    return ok, k, other


def test_decide_fix_matches_the_brute_force_oracle() -> None:
    rng = np.random.default_rng(27)
    rules = [FixRule(), FixRule(kind="count"), FixRule(floor_share=0.5, ratio=1.5),
             FixRule(ratio=2.0, separation_m=5.0), FixRule(floor_share=1.0)]  # fmt: skip
    seen = set()
    for _ in range(3000):
        n = int(rng.integers(1, 11))
        counts = [int(v) for v in rng.integers(0, 40, n)]
        xy = [tuple(float(v) for v in rng.uniform(0, 60, 2)) for _ in range(n)]
        if rng.random() < 0.2:  # a padded candidate: no reference, no position
            xy[int(rng.integers(n))] = (math.nan, math.nan)
        thr = int(rng.choice([0, 12, 25, 40]))
        rule = rules[int(rng.integers(len(rules)))]
        d = decide_fix(np.array(counts), np.array(xy), thr, rule)
        ok, k, other = _oracle(counts, xy, thr, rule)
        assert (d.ok, d.k, d.other, d.best) == (ok, k, other, counts[k]), (counts, xy, thr, rule)
        seen.add(d.why)
    assert seen == {"count", "distinct", "few", "ambiguous"}  # every branch was exercised


@pytest.mark.parametrize(
    ("counts", "xy", "ok", "why", "other"),
    [
        ([20, 0, 5], [(0, 0), FAR, FAR], True, "distinct", 5),  # 20 >= 15 and >= 3 x 5
        ([20, 7], [(0, 0), FAR], False, "ambiguous", 7),  # 20 < 3 x 7
        ([20, 7], [(0, 0), NEAR], True, "distinct", 0),  # 7 is the same place
        ([20, 7], [(0, 0), (6, 8)], True, "distinct", 0),  # 10 m exactly: the same place
        ([20, 7], [(0, 0), (6, 8.1)], False, "ambiguous", 7),  # just beyond: another place
        ([7, 20], [FAR, (0, 0)], False, "ambiguous", 7),  # the best need not come first
        ([15, 5], [(0, 0), FAR], True, "distinct", 5),  # both bounds reached exactly
        ([14, 0], [(0, 0), FAR], False, "few", 0),  # below the floor of 15
        ([25, 24], [(0, 0), FAR], True, "count", 24),  # min_inliers is always enough
        ([0, 0], [(0, 0), FAR], False, "few", 0),
    ],
)
def test_closed_form_cases(counts: list[int], xy: Any, ok: bool, why: str, other: int) -> None:
    d = decide_fix(np.array(counts), np.array(xy, float), 25, FixRule())
    assert (d.ok, d.why, d.other) == (ok, why, other)
    old = decide_fix(np.array(counts), np.array(xy, float), 25, FixRule(kind="count"))
    assert old.ok == (max(counts) >= 25)


def test_count_rule_is_the_old_threshold_and_distinct_only_adds() -> None:
    rng = np.random.default_rng(7)
    for _ in range(2000):
        n = int(rng.integers(1, 11))
        counts = rng.integers(0, 60, n)
        xy = rng.uniform(0, 100, (n, 2))
        thr = int(rng.integers(0, 50))
        old = decide_fix(counts, xy, thr, FixRule(kind="count"))
        new = decide_fix(counts, xy, thr, FixRule())
        assert old.ok == bool(counts.max() >= thr)
        assert new.k == old.k == int(np.argmax(counts))
        assert new.ok or not old.ok  # every old fix is kept
    assert [FixRule().floor(t) for t in (0, 1, 12, 25, 40)] == [0, 1, 8, 15, 24]


@pytest.mark.parametrize(
    ("kw", "message"),
    [
        ({"kind": "margin"}, "kind must be one of"),
        ({"floor_share": 1.5}, "floor_share must lie in"),
        ({"ratio": 0.5}, "ratio must be >= 1"),
        ({"ratio": math.inf}, "ratio must be >= 1"),
        ({"separation_m": -1.0}, "separation_m must be >= 0"),
    ],
)
def test_fix_rule_checks(kw: dict[str, Any], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        FixRule(**kw)


def _fake_index(xy: np.ndarray) -> Any:
    """An index of len(xy) references at positions xy, each with 50 keypoints, retrieving all
    of them in row order."""
    feats = Features(np.zeros((50, 2)), np.ones(50), np.zeros((50, 4)), (160, 120),
                     np.zeros(50, np.uint8))  # fmt: skip
    sims = np.linspace(0.9, 0.5, len(xy), dtype=np.float32)
    return SimpleNamespace(
        refs=SimpleNamespace(xy=xy),
        features=lambda j: feats,
        global_descriptor=lambda f: np.zeros(4, np.float32),
        retrieve=lambda g, n: (np.arange(len(xy))[None, :n], sims[None, :n]),
    )


def _one(monkeypatch: pytest.MonkeyPatch, xy: np.ndarray, counts: list[int], rule: FixRule) -> Any:
    """The front end's result row for one query whose candidates verify ``counts`` inliers."""
    index = _fake_index(xy)
    fq = index.features(0)
    monkeypatch.setattr(pipeline, "extract_image", lambda *a: (fq, None))
    matches = [Matches(np.arange(c), np.arange(c), np.ones(c, np.float32)) for c in counts]
    monkeypatch.setattr(pipeline, "match_all", lambda m, f, refs: matches)
    monkeypatch.setattr(pipeline, "_verified", lambda fq, fr, m, v: m)
    job = pipeline._Job(index, Path("."), SiftExtractor(), MnnRatioMatcher(), NoLabels(),
                        len(counts), VerifyConfig(), 25, rule)  # type: ignore[arg-type]  # fmt: skip
    return pipeline._one_query(job, "q.png", None)


def test_front_end_applies_the_rule_and_keeps_its_statistic(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    rng = np.random.default_rng(3)
    xy = rng.uniform(0, 80, (6, 2))
    outcomes = set()
    for _ in range(60):
        counts = [int(v) for v in rng.integers(0, 45, 6)]
        if rng.random() < 0.5:  # a weak best (15-24) over weaker others: distinct or rivalled
            counts = [int(v) for v in rng.integers(0, 9, 6)]
            counts[int(rng.integers(6))] = int(rng.integers(15, 25))
        for rule in (FixRule(), FixRule(kind="count")):
            row, _, j, m = _one(monkeypatch, xy, counts, rule)
            ok, k, other = _oracle(counts, [tuple(p) for p in xy], 25, rule)
            outcomes.add((rule.kind, ok, counts[k] >= 25))
            assert (j, int(row.ref[0])) == ((k, k) if ok else (-1, -1))
            assert np.isfinite(row.fix_xy).all() == ok
            assert int(row.n_inliers[0]) == counts[k] and int(row.other_inliers[0]) == other
            assert int(row.n_kpm[0]) == (counts[k] if ok else 0)
    assert {("distinct", True, False), ("distinct", False, False)} <= outcomes  # both exercised
    # the statistic survives concat, row and save / load; older files read -1
    a, b = (_one(monkeypatch, xy, c, FixRule())[0] for c in ([20, 0, 0, 0, 0, 0], [30] * 6))
    res = QueryResults.concat([a, b])
    assert res.other_inliers.tolist() == [a.other_inliers[0], b.other_inliers[0]]
    assert res.row(1).other_inliers.tolist() == [b.other_inliers[0]]
    kept = (
        "fix_xy",
        "ref",
        "n_kpm",
        "similarity",
        "image_size",
        "offsets",
        *pipeline.PER_MATCH_FIELDS,
    )
    assert QueryResults(**{k: getattr(res, k) for k in kept}).other_inliers.tolist() == [-1, -1]


def test_no_fix_diagnosis_says_which_test_failed() -> None:
    xy = np.array([[0.0, 0.0], [5.0, 0.0], [100.0, 0.0]])
    index = _fake_index(xy)
    cand = np.array([[0, 1, 2]] * 4)
    inl = np.array([[10, 0, 0], [20, 0, 9], [20, 9, 0], [0, 0, 0]])  # few, rivalled, fix, few
    ref = np.array([-1, -1, 0, -1])
    res = SimpleNamespace(ref=ref, cand_ref=cand, cand_inliers=inl, n_inliers=inl.max(axis=1),
                          image_size=np.tile([160, 120], (4, 1)))  # fmt: skip
    d = no_fix_diagnosis(index, res, 25, True, [50] * 4)
    assert d is not None and (d["no_fix"], d["below_floor"], d["ambiguous"]) == (3, 2, 1)
    assert d["distinct_floor"] == 15 and d["fix_rule"] == FixRule().config()
    assert d["other_place_inliers_median"] == 0.0  # others of 10, 20, 0: 0, 9, 0
    assert "a distinct place needs >= 15 and 3x the best other place's (> 10 m away" in d["line"]
    assert "2 below that, 1 rivalled by another place;" in d["line"]
    # a query that passed the decision but has no fix (the location prior turned it down)
    later = SimpleNamespace(**{**vars(res), "ref": np.array([-1, -1, -1, -1])})
    dl = no_fix_diagnosis(index, later, 25, True)
    assert dl is not None and "1 rivalled by another place, 1 passing it;" in dl["line"]
    old = no_fix_diagnosis(index, res, 25, True, [50] * 4, fix_rule=FixRule(kind="count"))
    assert old is not None and old["distinct_floor"] is None and old["below_floor"] == 3
    assert "distinct place" not in old["line"]
    # results without candidates (hloc's): no decision statistics
    bare = SimpleNamespace(**{**vars(res), "cand_ref": np.zeros((4, 0), np.int64),
                              "cand_inliers": np.zeros((4, 0), np.int64)})  # fmt: skip
    nd = no_fix_diagnosis(index, bare, 25, True)
    assert nd is not None and nd["below_floor"] is None and "distinct place" not in nd["line"]
