# SPDX-License-Identifier: Apache-2.0
"""hloc interop: files written here with raw h5py in hloc's documented layout are read back, and
files kse writes have that layout (checked with raw h5py, not with kse's reader)."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pytest

from kse.frontend import Features, ManifestTraversal, Matches, ReferenceTable
from kse.frontend.hloc import (
    list_h5_names,
    names_to_pair,
    read_features,
    read_global_descriptors,
    read_matches,
    read_pairs,
    read_pairs_with_scores,
    write_features,
    write_global_descriptors,
    write_matches,
    write_pairs,
)
from kse.frontend.pipeline import results_from_hloc, to_traversal


def _hloc_features(path: Path, items: dict[str, tuple[np.ndarray, np.ndarray, tuple[int, int]]]):  # type: ignore[no-untyped-def]
    """What hloc's extract_features writes (here all float16: keypoints, scores and
    descriptors (D, N)), image_size (W, H); nested groups from "/" in names."""
    with h5py.File(path, "w") as f:
        for name, (kp, desc, size) in items.items():
            g = f.create_group(name)
            g.create_dataset("keypoints", data=kp.astype(np.float16))
            g.create_dataset("descriptors", data=desc.T.astype(np.float16))
            g.create_dataset("scores", data=np.linspace(1, 0.5, len(kp)).astype(np.float16))
            g.create_dataset("image_size", data=np.array(size))


def test_read_hloc_features_nested_float16(tmp_path: Path, rng: np.random.Generator) -> None:
    items = {
        "seq1/db/img0.jpg": (rng.uniform(0, 99, (7, 2)), rng.normal(size=(7, 32)), (100, 60)),
        "q.jpg": (rng.uniform(0, 59, (3, 2)), rng.normal(size=(3, 32)), (60, 40)),
    }
    p = tmp_path / "features.h5"
    _hloc_features(p, items)
    assert list_h5_names(p) == ["q.jpg", "seq1/db/img0.jpg"]
    got = read_features(p)
    for name, (kp, desc, size) in items.items():
        f = got[name]
        np.testing.assert_allclose(f.keypoints, kp.astype(np.float16), rtol=0)
        np.testing.assert_allclose(f.descriptors, desc.astype(np.float16), rtol=0)
        assert f.image_size == size and f.descriptors.shape == (len(kp), 32)
    with pytest.raises(ValueError, match="no features for image"):
        read_features(p, ["missing.jpg"])


def test_written_features_have_hloc_layout(tmp_path: Path, rng: np.random.Generator) -> None:
    kp = rng.uniform(0, 50, (5, 2)).astype(np.float32)
    desc = rng.normal(size=(5, 16)).astype(np.float32)
    feat = Features(kp, np.arange(5) / 5, desc, (64, 48), classes=np.array([0, 1, 2, 13, 255]))
    p = tmp_path / "ours.h5"
    write_features(p, {"a/b/c.png": feat})
    with h5py.File(p, "r") as f:
        g = f["a"]["b"]["c.png"]
        assert g["keypoints"].shape == (5, 2)
        assert g["descriptors"].shape == (16, 5) and g["descriptors"].dtype == np.float16
        np.testing.assert_array_equal(g["image_size"][()], [64, 48])
        np.testing.assert_allclose(g["descriptors"][()].T, desc.astype(np.float16))
        np.testing.assert_array_equal(g["semantic_class"][()], [0, 1, 2, 13, 255])
    back = read_features(p)["a/b/c.png"]
    np.testing.assert_array_equal(back.classes, feat.classes)


def test_read_matches_both_orders_and_old_names(tmp_path: Path) -> None:
    p = tmp_path / "matches.h5"
    m0 = np.array([2, -1, 0, 4], np.int32)  # image A (4 kps) -> image B
    s0 = np.array([0.9, 0.0, 0.5, 0.7], np.float16)
    with h5py.File(p, "w") as f:
        # stored as (B, A): matches0 indexes A's keypoints from B's
        g = f.create_group(names_to_pair("db/B.jpg", "q/A.jpg"))
        g.create_dataset("matches0", data=np.array([2, -1, 0, -1, 3], np.int32))
        g.create_dataset("matching_scores0", data=np.array([0.5, 0, 0.9, 0, 0.7], np.float16))
        # an old-style pair name ('_' separator, '/' replaced by '-')
        h = f.create_group("q-A.jpg_db-C.jpg")
        h.create_dataset("matches0", data=m0)
        h.create_dataset("matching_scores0", data=s0)
    assert names_to_pair("db/B.jpg", "q/A.jpg") == "db-B.jpg/q-A.jpg"
    ab = read_matches(p, "q/A.jpg", "db/B.jpg")
    assert ab is not None
    # B0<->A2, B2<->A0, B4<->A3, sorted by A's index
    np.testing.assert_array_equal(ab.idx_q, [0, 2, 3])
    np.testing.assert_array_equal(ab.idx_r, [2, 0, 4])
    np.testing.assert_allclose(ab.scores, np.array([0.9, 0.5, 0.7], np.float16))
    ac = read_matches(p, "q/A.jpg", "db/C.jpg")
    assert ac is not None
    np.testing.assert_array_equal(ac.idx_q, [0, 2, 3])
    np.testing.assert_array_equal(ac.idx_r, [2, 0, 4])
    assert read_matches(p, "q/A.jpg", "db/D.jpg") is None
    with pytest.raises(ValueError, match="indexes past"):
        read_matches(p, "q/A.jpg", "db/C.jpg", n0=3)


def test_written_matches_have_hloc_layout(tmp_path: Path) -> None:
    p = tmp_path / "m.h5"
    m = Matches(np.array([1, 3]), np.array([0, 2]), np.array([0.25, 0.75], np.float32))
    write_matches(p, {("q/x.png", "r/y.png"): (m, 5)})
    with h5py.File(p, "r") as f:
        g = f["q-x.png"]["r-y.png"]
        np.testing.assert_array_equal(g["matches0"][()], [-1, 0, -1, 2, -1])
        np.testing.assert_allclose(g["matching_scores0"][()], [0, 0.25, 0, 0.75, 0])
    back = read_matches(p, "r/y.png", "q/x.png")  # the other order
    assert back is not None
    np.testing.assert_array_equal(back.idx_q, [0, 2])
    np.testing.assert_array_equal(back.idx_r, [1, 3])


def test_pairs_and_global_descriptors_round_trip(tmp_path: Path, rng: np.random.Generator) -> None:
    pairs = [("q/1.jpg", "db/5.jpg"), ("q/1.jpg", "db/6.jpg")]
    write_pairs(tmp_path / "pairs.txt", pairs)
    assert (tmp_path / "pairs.txt").read_text() == "q/1.jpg db/5.jpg\nq/1.jpg db/6.jpg\n"
    (tmp_path / "p2.txt").write_text("# hloc pairs\n\nq/1.jpg db/5.jpg\n")
    assert read_pairs(tmp_path / "p2.txt") == pairs[:1]
    (tmp_path / "bad.txt").write_text("just-one\n")
    with pytest.raises(ValueError, match=r"bad.txt:1"):
        read_pairs(tmp_path / "bad.txt")
    g = rng.normal(size=(3, 8))
    with h5py.File(tmp_path / "global.h5", "w") as f:  # as hloc writes them
        for i in range(3):
            f.create_group(f"db/{i}.jpg").create_dataset(
                "global_descriptor", data=g[i].astype(np.float16)
            )
    names, got = read_global_descriptors(tmp_path / "global.h5")
    assert names == ["db/0.jpg", "db/1.jpg", "db/2.jpg"]
    np.testing.assert_allclose(got, g.astype(np.float16))
    write_global_descriptors(tmp_path / "g2.h5", names, got, float16=False)
    np.testing.assert_array_equal(read_global_descriptors(tmp_path / "g2.h5")[1], got)


def test_hloc_outputs_to_query_traversal(tmp_path: Path, rng: np.random.Generator) -> None:
    """Closest reference = the pair with the most matches; classes from semantic_class."""

    def feat(n: int, cls: int) -> Features:
        return Features(
            rng.uniform(0, 39, (n, 2)),
            np.ones(n),
            rng.normal(size=(n, 8)),
            (40, 30),
            classes=np.full(n, cls),
        )

    fq, fr0, fr1 = feat(6, 13), feat(5, 8), feat(7, 2)
    write_features(tmp_path / "f.h5", {"q/0.png": fq, "r/0.png": fr0, "r/1.png": fr1})
    few = Matches(np.array([0]), np.array([4]), np.array([0.9], np.float32))
    many = Matches(np.array([1, 2, 5]), np.array([6, 0, 3]), np.array([0.2, 0.4, 0.6], np.float32))
    write_matches(tmp_path / "m.h5", {("q/0.png", "r/0.png"): (few, 6)})
    write_matches(
        tmp_path / "m.h5",
        {("r/1.png", "q/0.png"): (Matches(many.idx_r, many.idx_q, many.scores), 7)},
    )
    refs = ReferenceTable.from_manifest(
        [
            ManifestTraversal(
                "ref",
                "sunny",
                "reference",
                ["r/0.png", "r/1.png"],
                np.array([0.0, 1.0]),
                np.array([[0.0, 0.0], [5.0, 1.0]]),
                np.zeros(2),
                "manifest",
            )
        ],
        {"ref": (40, 30)},
    )
    pairs = [("q/0.png", "r/0.png"), ("q/0.png", "r/1.png")]
    res = results_from_hloc(["q/0.png"], refs, pairs, tmp_path / "f.h5", tmp_path / "m.h5")
    q = ManifestTraversal(
        "qt",
        "night",
        "query",
        ["q/0.png"],
        np.array([3.0]),
        np.array([[4.0, 1.0]]),
        np.zeros(1),
        "manifest",
    )
    tr = to_traversal(refs, q, res)
    tr.validate()
    np.testing.assert_array_equal(tr.fix_xy, [[5.0, 1.0]])
    assert tr.ref_index.tolist() == [1] and tr.ref_traversal.tolist() == [0]
    np.testing.assert_allclose(tr.kp_q, fq.keypoints[[1, 2, 5]].astype(np.float32))
    np.testing.assert_allclose(tr.kp_r, fr1.keypoints[[6, 0, 3]].astype(np.float32))
    np.testing.assert_allclose(tr.scores, [0.2, 0.4, 0.6], atol=1e-3)
    assert set(tr.class_q.tolist()) == {13} and set(tr.class_r.tolist()) == {2}
    # a query without pairs has no fix
    res2 = results_from_hloc(["q/0.png"], refs, [], tmp_path / "f.h5", tmp_path / "m.h5")
    assert np.isnan(res2.fix_xy).all() and res2.ref.tolist() == [-1]


def test_pairs_with_a_score_or_distance_column(tmp_path: Path) -> None:
    """hloc pairs-*.txt variants and VPR evaluation outputs carry a third column (a retrieval
    score or descriptor distance): read_pairs ignores it, read_pairs_with_scores returns it."""
    (tmp_path / "p.txt").write_text(
        "q/1.jpg db/5.jpg 0.8125\nq/1.jpg db/6.jpg 1.5e-1\n# c\nq/2.jpg db/7.jpg\n"
    )
    want = [("q/1.jpg", "db/5.jpg"), ("q/1.jpg", "db/6.jpg"), ("q/2.jpg", "db/7.jpg")]
    assert read_pairs(tmp_path / "p.txt") == want
    pairs, scores = read_pairs_with_scores(tmp_path / "p.txt")
    assert pairs == want
    np.testing.assert_array_equal(scores[:2], [0.8125, 0.15])
    assert np.isnan(scores[2])
    (tmp_path / "bad3.txt").write_text("q/1.jpg db/5.jpg\nq/1.jpg db/6.jpg far\n")
    with pytest.raises(ValueError, match=r"bad3.txt:2: the third column .* 'far'"):
        read_pairs(tmp_path / "bad3.txt")
    (tmp_path / "bad4.txt").write_text("q/1.jpg db/5.jpg 0.5 7\n")
    with pytest.raises(ValueError, match=r"bad4.txt:1: expected"):
        read_pairs(tmp_path / "bad4.txt")
