# SPDX-License-Identifier: Apache-2.0
"""D_kpm builder and semantic lookup against plain numpy references."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

import kse
import kse.io.dataset
from kse import _core
from kse.semantics import CLASS_NAMES, DYNAMIC_CLASSES, colorize

SQ, SR = (640, 480), (320, 200)


def random_matches(n: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    return {
        "kp_q": (rng.uniform(0, 1, (n, 2)) * [SQ[0] - 1, SQ[1] - 1]).astype(np.float32),
        "kp_r": (rng.uniform(0, 1, (n, 2)) * [SR[0] - 1, SR[1] - 1]).astype(np.float32),
        "scores": (rng.integers(0, 6, n) / 5).astype(np.float32),  # many ties
        "class_q": rng.choice(np.r_[np.arange(19), 255], n).astype(np.uint8),
        "class_r": rng.choice(np.r_[np.arange(19), 255], n).astype(np.uint8),
    }


def reference_dkpm(m: dict[str, np.ndarray], sq, sr, length: int):
    """The rule of docs/kse-net.md written in numpy: stable sort by -score, normalise, pad."""
    order = np.argsort(-m["scores"], kind="stable")[:length]
    rows = np.zeros((length, 7), np.float32)
    k = order.size
    rows[:k, 0] = m["kp_q"][order, 0] / np.float32(sq[0] - 1)
    rows[:k, 1] = m["kp_q"][order, 1] / np.float32(sq[1] - 1)
    rows[:k, 2] = m["kp_r"][order, 0] / np.float32(sr[0] - 1)
    rows[:k, 3] = m["kp_r"][order, 1] / np.float32(sr[1] - 1)
    rows[:k, 4] = m["scores"][order]
    rows[:k, 5] = m["class_q"][order]
    rows[:k, 6] = m["class_r"][order]
    return rows, np.arange(length) < k


@pytest.mark.parametrize("n", [0, 1, 37, 64, 65, 1000])
def test_build_dkpm_matches_numpy_reference(n: int, rng: np.random.Generator) -> None:
    m = random_matches(n, rng)
    rows, mask, n_kpm = kse.build_dkpm(
        m["kp_q"], m["kp_r"], m["scores"], SQ, SR, class_q=m["class_q"], class_r=m["class_r"],
        len=64,
    )  # fmt: skip
    want_rows, want_mask = reference_dkpm(m, SQ, SR, 64)
    assert n_kpm == n
    assert rows.dtype == np.float32 and rows.shape == (64, 7)
    np.testing.assert_array_equal(rows, want_rows)
    np.testing.assert_array_equal(mask, want_mask)
    assert np.all(rows[:, :4] <= 1) and np.all(rows[:, :4] >= 0)


def test_batch_builder_matches_reference_per_pair(rng: np.random.Generator) -> None:
    ns = [5, 0, 200, 64, 1]
    pairs = [random_matches(n, rng) for n in ns]
    cat = {k: np.concatenate([p[k] for p in pairs]) for k in pairs[0]}
    offsets = np.r_[0, np.cumsum(ns)]
    sizes_r = np.array([SR, SR, SR, SR, SR])
    rows, mask, n_kpm = kse.build_dkpm_batch(
        offsets, cat["kp_q"], cat["kp_r"], cat["scores"], cat["class_q"], cat["class_r"], SQ,
        sizes_r, len=64,
    )  # fmt: skip
    assert rows.shape == (5, 64, 7) and mask.shape == (5, 64)
    np.testing.assert_array_equal(n_kpm, ns)
    for b, p in enumerate(pairs):
        want_rows, want_mask = reference_dkpm(p, SQ, SR, 64)
        np.testing.assert_array_equal(rows[b], want_rows)
        np.testing.assert_array_equal(mask[b], want_mask)


def reference_lookup(labels: np.ndarray, kp: np.ndarray, size, window: int) -> np.ndarray:
    h, w = labels.shape
    u = np.floor(kp[:, 0].astype(np.float64) * ((w - 1) / (size[0] - 1)) + 0.5).astype(int)
    v = np.floor(kp[:, 1].astype(np.float64) * ((h - 1) / (size[1] - 1)) + 0.5).astype(int)
    u, v = np.minimum(u, w - 1), np.minimum(v, h - 1)
    if window == 1:
        return labels[v, u]
    half, out = window // 2, []
    for x, y in zip(u, v, strict=True):
        patch = labels[max(0, y - half) : y + half + 1, max(0, x - half) : x + half + 1].ravel()
        counts = np.bincount(patch[patch != 255], minlength=19)
        if counts.sum() == 0:
            out.append(255)
        elif labels[y, x] != 255 and counts[labels[y, x]] == counts.max():
            out.append(labels[y, x])
        else:
            out.append(int(np.argmax(counts)))
    return np.array(out, np.uint8)


@pytest.mark.parametrize("window", [1, 3, 5])
def test_label_lookup_with_cv2_label_maps(window: int, rng: np.random.Generator) -> None:
    """Label maps drawn and resized by Python's cv2 (its own OpenCV build) are read by the C++
    core (Debian's OpenCV, cv::Mat) in the same process; both agree with numpy."""
    labels = np.full((480, 640), 255, np.uint8)
    for _ in range(40):
        c = (int(rng.integers(0, 640)), int(rng.integers(0, 480)))
        cv2.circle(labels, c, int(rng.integers(5, 80)), int(rng.integers(0, 19)), thickness=-1)
    cv2.rectangle(labels, (0, 300), (639, 479), 0, thickness=-1)  # road
    small = cv2.resize(labels, (161, 121), interpolation=cv2.INTER_NEAREST)
    m = random_matches(500, rng)
    for lab in (labels, small):
        got = kse.lookup_classes(lab, m["kp_q"], SQ, kse.LookupOptions(window=window))
        np.testing.assert_array_equal(got, reference_lookup(lab, m["kp_q"], SQ, window))
    # The label-map mode of build_dkpm equals the class mode fed the looked-up classes.
    ref_map = cv2.resize(labels, SR, interpolation=cv2.INTER_NEAREST)
    opts = kse.LookupOptions(window=window)
    a = kse.build_dkpm(
        m["kp_q"], m["kp_r"], m["scores"], SQ, SR, labels_q=small, labels_r=ref_map, lookup=opts
    )
    cq = reference_lookup(small, m["kp_q"], SQ, window)
    cr = reference_lookup(ref_map, m["kp_r"], SR, window)
    b = reference_dkpm({**m, "class_q": cq, "class_r": cr}, SQ, SR, 256)
    np.testing.assert_array_equal(a[0], b[0])
    assert repr(opts) == f"LookupOptions(window={window})"


def test_bad_input_raises_value_error(rng: np.random.Generator) -> None:
    m = random_matches(10, rng)

    def build(**over: object) -> object:
        kw = {**m, **over}
        return kse.build_dkpm(
            kw["kp_q"], kw["kp_r"], kw["scores"], kw.get("sq", SQ), SR,
            class_q=kw["class_q"], class_r=kw["class_r"], len=kw.get("len", 16),
        )  # fmt: skip

    build()
    bad_scores = m["scores"].copy()
    bad_scores[4] = np.nan
    with pytest.raises(ValueError, match=r"scores\[4\] must lie in \[0, 1\]"):
        build(scores=bad_scores)
    bad_scores[4] = 1.01
    with pytest.raises(ValueError, match="scores"):
        build(scores=bad_scores)
    bad_kp = m["kp_r"].copy()
    bad_kp[2] = (SR[0] - 0.5, 3)
    with pytest.raises(ValueError, match=r"kp_r\[2\].*outside the reference image"):
        build(kp_r=bad_kp)
    with pytest.raises(ValueError, match="outside the query image"):
        build(kp_q=m["kp_q"] - 1000)
    with pytest.raises(ValueError, match="class_q"):
        build(class_q=np.full(10, 19, np.int64))
    with pytest.raises(ValueError, match="class_r"):
        build(class_r=np.full(10, 19, np.uint8))
    with pytest.raises(ValueError, match="scores must have shape"):
        build(scores=m["scores"][:9])
    with pytest.raises(ValueError, match=r"len: must be an integer in \[1, 1048576\]"):
        build(len=0)
    with pytest.raises(ValueError, match="image_size_q"):
        build(sq=(1, 480))
    labels = np.zeros((480, 640), np.uint8)
    labels[10, 10] = 20
    with pytest.raises(ValueError, match="values must be trainIds"):
        kse.lookup_classes(labels, m["kp_q"], SQ)
    with pytest.raises(ValueError, match="uint8"):
        kse.lookup_classes(labels.astype(np.int32), m["kp_q"], SQ)
    with pytest.raises(ValueError, match="either"):
        kse.build_dkpm(m["kp_q"], m["kp_r"], m["scores"], SQ, SR)
    with pytest.raises(ValueError, match="non-decreasing"):
        kse.build_dkpm_batch(
            [0, 6, 4, 10], m["kp_q"], m["kp_r"], m["scores"], m["class_q"], m["class_r"], SQ, SR
        )
    with pytest.raises(ValueError, match="exceeds"):
        kse.build_dkpm_batch(
            [0, 11], m["kp_q"], m["kp_r"], m["scores"], m["class_q"], m["class_r"], SQ, SR
        )


def test_class_table_is_shared_with_cpp() -> None:
    assert len(CLASS_NAMES) == 19 and CLASS_NAMES[0] == "road" and CLASS_NAMES[10] == "sky"
    assert DYNAMIC_CLASSES == tuple(range(11, 19))
    assert all(_core.is_dynamic_class(c) for c in DYNAMIC_CLASSES)
    assert _core.class_encoding_index(255) == 19
    img = colorize(np.array([[13, 255]], np.uint8))
    np.testing.assert_array_equal(img[0, 0], (0, 0, 142))
    np.testing.assert_array_equal(img[0, 1], (0, 0, 0))
    assert kse.io.dataset.CLASS_TABLE == _core.CLASS_TABLE_VERSION


def test_large_batch_is_split_across_threads_consistently(rng: np.random.Generator) -> None:
    ns = rng.integers(0, 120, 150)
    pairs = [random_matches(int(n), rng) for n in ns]
    cat = {k: np.concatenate([p[k] for p in pairs]) for k in pairs[0]}
    offsets = np.r_[0, np.cumsum(ns)]
    args = (cat["kp_q"], cat["kp_r"], cat["scores"], cat["class_q"], cat["class_r"], SQ, SR)
    rows, mask, n_kpm = kse.build_dkpm_batch(offsets, *args, len=50)
    for b in (0, 77, 149):
        want_rows, want_mask = reference_dkpm(pairs[b], SQ, SR, 50)
        np.testing.assert_array_equal(rows[b], want_rows)
        np.testing.assert_array_equal(mask[b], want_mask)
    # A bad match in a late pair is reported with its pair, and nothing is returned.
    bad = cat["scores"].copy()
    j = int(offsets[140]) + 1 if ns[140] > 1 else int(offsets[141])
    bad[j] = -0.5
    owner = int(np.searchsorted(offsets, j, side="right") - 1)
    with pytest.raises(ValueError, match=rf"scores\[{j}\].*\(pair {owner}\)"):
        kse.build_dkpm_batch(offsets, args[0], args[1], bad, *args[3:], len=50)
