# SPDX-License-Identifier: Apache-2.0
"""kse.io.rerun: the Rerun recording of a localize run, read back through the SDK's own reader
(rerun.chunk.RrdReader) and checked against the arrays that were logged."""

from __future__ import annotations

import sys
from collections import defaultdict
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from kse.io.rerun import check_target, write_rerun

pytestmark = pytest.mark.filterwarnings("error")  # the SDK warns (and drops data) on misuse

N, K = 6, 2
NO_FIX, REJECTED, NO_GT, NOT_STARTED = 3, 4, 5, 0
QW, QH, RW, RH = 40, 30, 36, 34  # query and reference image sizes (px)


def _inputs(tmp_path: Path) -> dict[str, Any]:
    rng = np.random.default_rng(7)
    t = 100.0 + 0.1 * np.arange(N)
    states = np.column_stack([2.0 * np.arange(N), np.arange(N) - 3.0, 0.3 + 0.2 * np.arange(N),
                              np.full(N, 5.0), np.zeros(N)])  # fmt: skip
    a = rng.normal(size=(N, 5, 5))
    covs = a @ a.transpose(0, 2, 1) + 0.5 * np.eye(5)
    fix_xy = states[:, :2] + rng.normal(size=(N, 2))
    fix_xy[NO_FIX] = np.nan
    w = rng.uniform(0.2, 1.0, (N, K))
    sig = rng.uniform(0.5, 3.0, (2, N, K))
    mix = np.stack([w / w.sum(1, keepdims=True), *sig, rng.uniform(-0.6, 0.6, (N, K))], axis=2)
    mix[NO_FIX] = np.nan  # the mixture of a frame without a fix is not a mixture
    rejected = np.zeros(N, bool)
    rejected[REJECTED] = True
    gt = states[:, :2] + 0.3
    gt[NO_GT] = np.nan
    initialized = np.arange(N) != NOT_STARTED
    counts = np.array([3, 1, 2, 0, 4, 2])  # matches per frame (none without a fix)
    offsets = np.concatenate([[0], np.cumsum(counts)])
    kp_q = rng.uniform(0, [QW - 1, QH - 1], (offsets[-1], 2)).astype(np.float32)
    kp_r = rng.uniform(0, [RW - 1, RH - 1], (offsets[-1], 2)).astype(np.float32)
    query = []
    for i in range(N):  # PNG files of one grey level each
        p = tmp_path / f"q{i}.png"
        cv2.imwrite(str(p), np.full((QH, QW, 3), 20 * i + 10, np.uint8))
        query.append(str(p))
    ref_img = np.zeros((RH, RW, 3), np.uint8)
    ref_img[..., 0] = 250  # red in RGB
    refs: list[Any] = [ref_img] * N
    refs[1] = None  # a reference image that is not reachable: the query side only
    return dict(t=t, states=states, covs=covs, fix_xy=fix_xy, mixtures=mix, rejected=rejected,
                initialized=initialized, gt=gt, query_images=query, reference_images=refs,
                offsets=offsets, kp_q=kp_q, kp_r=kp_r)  # fmt: skip


def _write(tmp_path: Path, **over: Any) -> tuple[Path, dict[str, Any]]:
    d = {**_inputs(tmp_path), **over}
    path = tmp_path / "run.rrd"
    a = [d.pop(k) for k in ("t", "states", "covs", "fix_xy", "mixtures", "rejected")]
    write_rerun(path, *a, **d)
    return path, {**_inputs(tmp_path), **over}


def read_rrd(path: Path) -> dict[str, list[dict[str, Any]]]:
    """Entity path -> its rows (column -> value), temporal rows in frame order, through the
    SDK's reader of .rrd files."""
    from rerun.chunk import RrdReader

    rows: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for chunk in RrdReader(path).store().stream():
        cols = chunk.to_record_batch().to_pydict()
        for r in range(chunk.num_rows):
            rows[chunk.entity_path].append({k: v[r] for k, v in cols.items()})
    return {e: sorted(v, key=lambda row: row.get("frame", -1)) for e, v in rows.items()}


def _at(rows: list[dict[str, Any]], frame: int) -> dict[str, Any]:
    got = [r for r in rows if r.get("frame") == frame]
    assert len(got) == 1, f"one row at frame {frame}, got {len(got)}"
    return got[0]


def cleared(row: dict[str, Any]) -> bool:
    return any(k.startswith("Clear:") for k in row) and not any(
        k.startswith(("Points", "LineStrips", "Image:", "EncodedImage:")) for k in row
    )


def blob(row: dict[str, Any]) -> bytes:
    """The bytes of an EncodedImage row (a batch of one blob)."""
    (data,) = row["EncodedImage:blob"]
    return bytes(data)


def _xy(row: dict[str, Any], col: str) -> np.ndarray:
    return np.asarray(row[col], np.float64)


def _enu(params: np.ndarray, theta: float) -> np.ndarray:
    """A car-frame component (w, sx, sy, rho) rotated to east-north, written out here:
    M C M^T with M = [[sin, cos], [-cos, sin]] (kse.io.outputs' module doc)."""
    _, sx, sy, rho = params
    c = np.array([[sx * sx, rho * sx * sy], [rho * sx * sy, sy * sy]])
    m = np.array([[np.sin(theta), np.cos(theta)], [-np.cos(theta), np.sin(theta)]])
    return m @ c @ m.T


def _mahalanobis2(pts: np.ndarray, center: np.ndarray, cov: np.ndarray) -> np.ndarray:
    e = pts - center
    return np.einsum("ni,ij,nj->n", e, np.linalg.inv(cov), e)


def test_rerun_has_the_entities_and_one_row_per_frame(tmp_path: Path) -> None:
    path, d = _write(tmp_path)
    rows = read_rrd(path)
    for e in ("/world", "/world/track/path", "/world/ground_truth/path", "/world/fixes/used",
              "/world/fixes/rejected", "/world/fix", "/world/fix/ellipses", "/world/track/pose",
              "/world/track/ellipses", "/world/ground_truth/position", "/camera/query",
              "/camera/query/keypoints", "/camera/reference", "/camera/reference/keypoints",
              "/camera/matches", "/camera/matches/lines"):  # fmt: skip
        assert e in rows, f"{e} missing; have {sorted(rows)}"
    for e in ("/world/fix", "/world/track/pose", "/camera/query"):  # every frame, once
        assert [r["frame"] for r in rows[e]] == list(range(N))
    got_t = [r["time"].total_seconds() for r in rows["/world/track/pose"]]
    np.testing.assert_allclose(got_t, d["t"], atol=1e-6)
    assert all("frame" not in r for r in rows["/world/track/path"])  # static: the whole run
    assert not (tmp_path / "run.rrd.tmp").exists() and len(list(tmp_path.glob("*.tmp"))) == 0


def test_rerun_fixes_are_the_inputs_and_rejected_ones_are_marked(tmp_path: Path) -> None:
    path, d = _write(tmp_path)
    rows = read_rrd(path)
    fix = rows["/world/fix"]
    for i in range(N):
        row = _at(fix, i)
        if i == NO_FIX:
            assert cleared(row)  # no stale fix shown
            continue
        np.testing.assert_allclose(_xy(row, "Points3D:positions"), [[*d["fix_xy"][i], 0.0]])
        assert row["Points3D:labels"] == (["rejected"] if i == REJECTED else ["fix"])
    (rej,) = rows["/world/fixes/rejected"]
    np.testing.assert_allclose(_xy(rej, "Points3D:positions")[:, :2], d["fix_xy"][[REJECTED]])
    (used,) = rows["/world/fixes/used"]
    want = [i for i in range(N) if i not in (NO_FIX, REJECTED)]
    np.testing.assert_allclose(_xy(used, "Points3D:positions")[:, :2], d["fix_xy"][want])
    assert _at(rows["/world/fix"], REJECTED)["Points3D:colors"] != _at(fix, 1)["Points3D:colors"]


def test_rerun_ellipses_are_the_rotated_mixture_and_the_track_covariance(tmp_path: Path) -> None:
    path, d = _write(tmp_path)
    rows = read_rrd(path)
    for i in (1, 2, REJECTED):
        row = _at(rows["/world/fix/ellipses"], i)
        strips = [np.asarray(s)[:, :2] for s in row["LineStrips3D:strips"]]
        assert len(strips) == 2 * K and row["LineStrips3D:labels"][:2] == ["k0 1σ", "k0 2σ"]
        for j, s in enumerate(strips):
            c = _enu(d["mixtures"][i, j // 2], d["states"][i, 2])
            np.testing.assert_allclose(_mahalanobis2(s, d["fix_xy"][i], c), (1 + j % 2) ** 2,
                                       rtol=1e-4)  # fmt: skip
        row = _at(rows["/world/track/ellipses"], i)
        for k, s in enumerate(row["LineStrips3D:strips"]):
            m2 = _mahalanobis2(np.asarray(s)[:, :2], d["states"][i, :2], d["covs"][i, :2, :2])
            np.testing.assert_allclose(m2, (k + 1) ** 2, rtol=1e-4)
        pose = _at(rows["/world/track/pose"], i)
        np.testing.assert_allclose(_xy(pose, "Points3D:positions")[0, :2], d["states"][i, :2])
    assert cleared(_at(rows["/world/track/pose"], NOT_STARTED))
    assert cleared(_at(rows["/world/ground_truth/position"], NO_GT))
    gt = _at(rows["/world/ground_truth/position"], 2)
    np.testing.assert_allclose(_xy(gt, "Points3D:positions")[0, :2], d["gt"][2])
    (gt_path,) = rows["/world/ground_truth/path"]
    assert [len(s) for s in gt_path["LineStrips3D:strips"]] == [N - 1]  # the finite run


def test_rerun_images_keypoints_and_match_lines(tmp_path: Path) -> None:
    path, d = _write(tmp_path)
    rows = read_rrd(path)
    off = d["offsets"]
    for i in (0, 2, REJECTED):
        a, b = off[i], off[i + 1]
        kq = _xy(_at(rows["/camera/query/keypoints"], i), "Points2D:positions")
        kr = _xy(_at(rows["/camera/reference/keypoints"], i), "Points2D:positions")
        np.testing.assert_allclose(kq, d["kp_q"][a:b], atol=1e-5)
        np.testing.assert_allclose(kr, d["kp_r"][a:b], atol=1e-5)
        lines = np.asarray(_at(rows["/camera/matches/lines"], i)["LineStrips2D:strips"])
        np.testing.assert_allclose(lines[:, 0], d["kp_q"][a:b], atol=1e-5)
        np.testing.assert_allclose(lines[:, 1], d["kp_r"][a:b] + [QW, 0], atol=1e-5)
        jpg = np.frombuffer(blob(_at(rows["/camera/matches"], i)), np.uint8)
        img = cv2.imdecode(jpg, cv2.IMREAD_COLOR)
        assert img.shape == (max(QH, RH), QW + RW, 3)
        assert abs(int(img[5, 5, 0]) - (20 * i + 10)) <= 3  # the query on the left
        assert img[5, QW + 5, 2] > 200 and img[5, QW + 5, 0] < 40  # the red reference right
        png = Path(d["query_images"][i]).read_bytes()
        assert blob(_at(rows["/camera/query"], i)) == png  # the file, as it is
    for i in (1, NO_FIX):  # reference unreachable / no fix: the query side only
        assert cleared(_at(rows["/camera/reference"], i))
        assert cleared(_at(rows["/camera/matches"], i))
        assert not cleared(_at(rows["/camera/query"], i))


def test_rerun_bad_input_names_the_argument_and_leaves_no_file(tmp_path: Path) -> None:
    d = _inputs(tmp_path)
    with pytest.raises(ValueError, match="mixtures"):
        _write(tmp_path, mixtures=d["mixtures"][:, :, :3])
    with pytest.raises(ValueError, match="offsets"):
        _write(tmp_path, offsets=d["offsets"][::-1])
    with pytest.raises(ValueError, match="rejected"):
        _write(tmp_path, rejected=d["rejected"][1:])
    bad = list(d["query_images"])
    bad[2] = str(tmp_path / "missing.png")
    with pytest.raises(ValueError, match=r"query_images\[2\]"):
        _write(tmp_path, query_images=bad)
    assert not (tmp_path / "run.rrd").exists() and not list(tmp_path.glob("*.tmp"))
    with pytest.raises(ValueError, match="path"):
        write_rerun(tmp_path, d["t"], d["states"], d["covs"], d["fix_xy"], d["mixtures"],
                    d["rejected"])  # fmt: skip


def test_rerun_missing_sdk_says_how_to_install(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    d = _inputs(tmp_path)
    with pytest.raises(ValueError, match="--rerun .* is a folder"):
        check_target(tmp_path)
    check_target(tmp_path / "x.rrd")  # the SDK is there: nothing to say
    monkeypatch.setitem(sys.modules, "rerun", None)  # import rerun now raises ImportError
    with pytest.raises(ImportError, match=r"pip install 'kse\[rerun\]'"):
        write_rerun(tmp_path / "x.rrd", d["t"], d["states"], d["covs"], d["fix_xy"],
                    d["mixtures"], d["rejected"])  # fmt: skip
    with pytest.raises(ValueError, match=r"--rerun .*x.rrd: .*pip install 'kse\[rerun\]'"):
        check_target(tmp_path / "x.rrd")  # kse localize says so before its run
    assert not (tmp_path / "x.rrd").exists()
