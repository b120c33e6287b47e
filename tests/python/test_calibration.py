# SPDX-License-Identifier: Apache-2.0
"""Post-hoc recalibration (kse.net.recalibration): recovery of a known mis-scaling, regimes from the
inputs and by reference traversal, export -> load round trip, old files unchanged, bad input."""

from __future__ import annotations

import json
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from kse.net.model import KseNet, ModelConfig
from kse.net.predictor import META_FILE, _write_model_file, export_model, load_model, model_metadata
from kse.net.recalibration import (
    Recalibration,
    cross_validate,
    fit_recalibration,
    input_features,
    raw_params,
    transform_params,
)

LEN = 32
CHI2_2 = {0.683: -2 * np.log(1 - 0.683), 0.954: -2 * np.log(1 - 0.954), 0.997: -2 * np.log(0.003)}


def toy_mixtures(n: int, rng: np.random.Generator, k: int = 2) -> np.ndarray:
    """Predicted mixtures (n, k, 4): per fix sigmas in [0.5, 3] m, component j wider by 4^j,
    weights 0.8 / 0.2 (k = 2), correlations in [-0.5, 0.5]."""
    p = np.empty((n, k, 4))
    base = rng.uniform(0.5, 3.0, (n, 2))
    w = np.array([0.8, 0.2])[:k] if k > 1 else np.ones(1)
    for j in range(k):
        p[:, j, 0] = w[j] / w.sum()
        p[:, j, 1:3] = base * 4.0**j * rng.uniform(0.8, 1.25, (n, 2))
        p[:, j, 3] = rng.uniform(-0.5, 0.5, n)
    return p


def draw_errors(p: np.ndarray, factor: np.ndarray | float, rng: np.random.Generator) -> Any:
    """One error per fix from its mixture with every sigma multiplied by factor."""
    n, k = p.shape[:2]
    comp = np.minimum((rng.uniform(size=(n, 1)) > np.cumsum(p[..., 0], axis=1)).sum(1), k - 1)
    q = p[np.arange(n), comp]
    f = np.broadcast_to(np.asarray(factor, np.float64), (n,))
    sx, sy, rho = q[:, 1] * f, q[:, 2] * f, q[:, 3]
    z = rng.standard_normal((n, 2))
    return np.stack([sx * z[:, 0], sy * (rho * z[:, 0] + np.sqrt(1 - rho**2) * z[:, 1])], 1)


def d2_single(p: np.ndarray, e: np.ndarray) -> np.ndarray:
    """Mahalanobis d^2 of e under one-component mixtures (independent numpy oracle)."""
    sx, sy, rho = p[:, 0, 1], p[:, 0, 2], p[:, 0, 3]
    zx, zy = e[:, 0] / sx, e[:, 1] / sy
    return (zx**2 - 2 * rho * zx * zy + zy**2) / (1 - rho**2)


def toy_inputs(n: int, rng: np.random.Generator, many: np.ndarray) -> tuple[Any, Any]:
    """D_kpm (n, LEN, 7) / mask: `many` fixes have 30 valid rows with high scores and agreeing
    classes, the others 5 rows with low scores and disagreeing classes."""
    x = np.zeros((n, LEN, 7), np.float32)
    nv = np.where(many, 30, 5)
    mask = np.arange(LEN)[None] < nv[:, None]
    x[..., :4] = rng.uniform(0, 1, (n, LEN, 4))
    x[..., 4] = np.where(
        many[:, None], rng.uniform(0.6, 0.9, (n, LEN)), rng.uniform(0.1, 0.4, (n, LEN))
    )
    x[..., 5] = rng.integers(0, 19, (n, LEN))
    x[..., 6] = np.where(many[:, None], x[..., 5], (x[..., 5] + 1) % 19)
    x[~mask] = 0
    return x, mask


# ----------------------------------------------------------------------------------------------
# fitting


def test_recovers_a_known_scale_factor() -> None:
    rng = np.random.default_rng(11)
    p = toy_mixtures(4000, rng)
    e = draw_errors(p, 1.4, rng)  # the truth is 1.4 x wider than predicted
    rc = fit_recalibration(p, e, floors=(0.0,), samples=300)
    assert rc.n_regimes == 1 and rc.floor == [0.0]
    assert abs(rc.scale[0] / 1.4 - 1) < 0.04, rc.scale
    # The Monte Carlo levels (the earlier method) land close, on every fix and on a seeded
    # subset of max_fixes fixes (bounded memory); the exact fit ignores max_fixes.
    mc = fit_recalibration(p, e, floors=(0.0,), samples=300, method="monte_carlo")
    assert abs(mc.scale[0] / rc.scale[0] - 1) < 0.03, (mc, rc)
    sub = fit_recalibration(p, e, floors=(0.0,), samples=300, max_fixes=1500,
                            method="monte_carlo")  # fmt: skip
    assert abs(sub.scale[0] / 1.4 - 1) < 0.06 and sub.n_fit == [4000], sub
    assert fit_recalibration(p, e, floors=(0.0,), max_fixes=1500) == rc
    # Given floor candidates, the map stays (nearly) a pure scale.
    rc2 = fit_recalibration(p[:2000], e[:2000], floors=(0.0, 0.25, 0.5), samples=200)
    assert abs(rc2.scale[0] / 1.4 - 1) < 0.06 and rc2.floor[0] < 0.3, rc2


def test_recalibrated_coverage_on_fresh_data_matches_chi2() -> None:
    """K = 1: the HPD region is the chi2_2 ellipse, so a numpy Mahalanobis oracle checks it."""
    rng = np.random.default_rng(12)
    p_fit, p_test = toy_mixtures(1500, rng, k=1), toy_mixtures(4000, rng, k=1)
    e_fit, e_test = draw_errors(p_fit, 0.6, rng), draw_errors(p_test, 0.6, rng)  # over-wide
    raw = d2_single(p_test, e_test)
    assert np.mean(raw <= CHI2_2[0.683]) > 0.9  # far from calibrated before
    rc = fit_recalibration(p_fit, e_fit, samples=500)
    d2 = d2_single(rc.apply(p_test), e_test)
    for level, q in CHI2_2.items():
        assert abs(np.mean(d2 <= q) - level) < 0.02, (level, np.mean(d2 <= q), rc)


def test_regimes_from_the_inputs_recover_opposite_mis_scalings() -> None:
    rng = np.random.default_rng(13)
    n = 6000
    many = rng.uniform(size=n) < 0.5
    p = toy_mixtures(n, rng)
    x, m = toy_inputs(n, rng, many)
    e = draw_errors(p, np.where(many, 1.5, 0.7), rng)  # one group too sharp, one too wide
    rc = fit_recalibration(p, e, x, m, regimes=2, floors=(0.0,), samples=200)
    assert rc.n_regimes == 2
    r = rc.regimes(x, m)
    # Each group maps to one regime, and the two regimes recover their own factors.
    assert len(set(r[many])) == 1 and len(set(r[~many])) == 1 and r[many][0] != r[~many][0]
    assert abs(rc.scale[r[many][0]] / 1.5 - 1) < 0.05, rc.scale
    assert abs(rc.scale[r[~many][0]] / 0.7 - 1) < 0.05, rc.scale
    # A global map cannot: it lands in between.
    one = fit_recalibration(p, e, floors=(0.0,), samples=200)
    assert 0.75 < one.scale[0] < 1.4
    # Fresh data of the same groups: apply picks the regime from the inputs.
    many2 = rng.uniform(size=400) < 0.5
    x2, m2 = toy_inputs(400, rng, many2)
    p2 = toy_mixtures(400, rng)
    out = rc.apply(p2, x2, m2)
    np.testing.assert_allclose(out[many2, :, 1] / p2[many2, :, 1], rc.scale[r[many][0]])
    np.testing.assert_allclose(out[~many2, :, 2] / p2[~many2, :, 2], rc.scale[r[~many][0]])


def test_regimes_by_reference_recover_each_references_mis_scaling() -> None:
    """Fixes from three references, each truth wider than predicted by its own factor; the
    fourth reference has too few fixes for a regime of its own, so it falls in "*" (fitted on
    all fixes), as does a reference never seen in the fit."""
    rng = np.random.default_rng(21)
    n = 6000
    names = rng.choice(["ref_a", "ref_b", "ref_c"], size=n).astype(object)
    names[:60] = "ref_tiny"
    factor = {"ref_a": 1.6, "ref_b": 0.7, "ref_c": 1.0, "ref_tiny": 1.0}
    p = toy_mixtures(n, rng)
    e = draw_errors(p, np.array([factor[v] for v in names]), rng)
    rc = fit_recalibration(p, e, references=names, floors=(0.0,))
    assert rc.by == "reference" and rc.references == ["ref_a", "ref_b", "ref_c", "*"]
    for j, ref in enumerate(rc.references[:3]):
        assert abs(rc.scale[j] / factor[ref] - 1) < 0.05, (ref, rc.scale)
        assert rc.n_fit[j] == int(np.sum(names == ref))
    # "*": one global map over (a seeded subset of) all fixes, between the extremes.
    one = fit_recalibration(p, e, floors=(0.0,))
    assert abs(rc.scale[3] / one.scale[0] - 1) < 0.05 and rc.n_fit[3] == n, (rc, one)
    r = rc.regimes(references=["ref_b", "ref_tiny", "elsewhere", "ref_a"])
    np.testing.assert_array_equal(r, [1, 3, 3, 0])
    q = toy_mixtures(4, rng)
    out = rc.apply(q, references=["ref_b", "ref_tiny", "elsewhere", "ref_a"])
    np.testing.assert_allclose(out[:, :, 1], q[:, :, 1] * np.asarray(rc.scale)[r][:, None])
    np.testing.assert_allclose(rc.apply(q, references="ref_a")[..., 2], rc.scale[0] * q[..., 2])
    back = Recalibration.from_json(rc.to_json())
    assert back == rc
    # The inputs are not needed (nor read) with regimes by reference; the references are.
    with pytest.raises(ValueError, match="references are needed"):
        rc.apply(q)
    with pytest.raises(ValueError, match="references must be one name or 4"):
        rc.apply(q, references=["ref_a"])


def test_auto_takes_the_references_only_when_two_hold_enough_fixes() -> None:
    rng = np.random.default_rng(22)
    n = 1200
    p = toy_mixtures(n, rng)
    x, m = toy_inputs(n, rng, rng.uniform(size=n) < 0.5)
    e = draw_errors(p, 1.2, rng)
    one_ref = np.full(n, "ref_a", dtype=object)
    one_ref[:50] = "ref_b"  # < min_fixes: no regime of its own
    rc = fit_recalibration(p, e, x, m, references=one_ref, regimes=2, floors=(0.0,))
    assert rc.by == "inputs" and rc.n_regimes == 2  # one reference: the inputs' regimes
    rc = fit_recalibration(p, e, x, m, references=one_ref, by="reference", floors=(0.0,))
    assert rc.by == "reference" and rc.references == ["ref_a", "*"]
    two = np.where(np.arange(n) < n // 2, "ref_a", "ref_b").astype(object)
    rc = fit_recalibration(p, e, x, m, references=two, floors=(0.0,))
    assert rc.by == "reference" and rc.references == ["ref_a", "ref_b", "*"]
    rc = fit_recalibration(p, e, x, m, references=two, by="inputs", regimes=2, floors=(0.0,))
    assert rc.by == "inputs"
    rc = fit_recalibration(p, e, references=two, regimes=1, floors=(0.0,))
    assert rc.by == "inputs" and rc.n_regimes == 1  # regimes=1: one global map
    with pytest.raises(ValueError, match='by="reference" needs references'):
        fit_recalibration(p, e, by="reference")
    with pytest.raises(ValueError, match="by must be"):
        fit_recalibration(p, e, by="condition")


def test_cross_validation_tells_the_regime_choices_apart() -> None:
    """Three references whose truths are 1.6 / 0.7 / 1.0 x wider than predicted and inputs that
    do not show which: held out by fold, regimes by reference are within 3 points of 68.3 % for
    every reference; the inputs' regimes are not (an independent check: chi2_2 at K = 1)."""
    rng = np.random.default_rng(23)
    n = 4500
    names = np.repeat(["ref_a", "ref_b", "ref_c"], n // 3).astype(object)
    factor = np.select([names == "ref_a", names == "ref_b"], [1.6, 0.7], 1.0)
    p = toy_mixtures(n, rng, k=1)
    e = draw_errors(p, factor, rng)
    x, m = toy_inputs(n, rng, rng.uniform(size=n) < 0.5)
    folds = np.tile(np.repeat([0, 1, 2], 50), n // 150)  # blocks of 50 fixes, three folds
    res = cross_validate(p, e, folds, names, x, m, references=names, floors=(0.0,))
    assert set(res) == {"inputs", "reference"}
    for ref in ("ref_a", "ref_b", "ref_c"):
        assert abs(res["reference"][ref][0] - 68.3) < 3.0, res
    assert res["inputs"]["ref_a"][0] < 58 and res["inputs"]["ref_b"][0] > 80, res
    # the oracle: one held-out fold by hand, its coverage from the Mahalanobis distance
    fit = folds != 0
    rc = fit_recalibration(p[fit], e[fit], references=names[fit], floors=(0.0,))
    held = ~fit & (names == "ref_b")
    d2 = d2_single(rc.apply(p[held], references=names[held]), e[held])
    assert 0.6 < np.mean(d2 <= CHI2_2[0.683]) < 0.77
    with pytest.raises(ValueError, match="folds: need at least two folds"):
        cross_validate(p, e, np.zeros(n), names, references=names)
    with pytest.raises(ValueError, match="must match"):
        cross_validate(p, e, folds[:10], names, references=names)


def test_version_1_files_read_as_regimes_from_the_inputs() -> None:
    old = {"format": "kse-recalibration", "version": 1, "scale": [1.1, 0.9], "floor": [0.1, 0.2],
           "centroids": [[0, 0, 0], [1, 1, 1]], "feature_mean": [0, 0, 0],
           "feature_std": [1, 1, 1]}  # fmt: skip
    rc = Recalibration.from_dict(old)
    assert rc.by == "inputs" and rc.references == []
    assert json.loads(rc.to_json())["version"] == 2


def test_too_small_regimes_are_not_formed() -> None:
    rng = np.random.default_rng(14)
    n = 150
    many = np.arange(n) < 20  # 20 fixes cannot form a regime of min_fixes = 100
    p = toy_mixtures(n, rng)
    x, m = toy_inputs(n, rng, many)
    rc = fit_recalibration(p, draw_errors(p, 1.0, rng), x, m, regimes=3, samples=200)
    assert rc.n_regimes == 1 and rc.n_fit == [n]


def test_transform_is_scaled_covariance_plus_isotropic_floor() -> None:
    rng = np.random.default_rng(15)
    p = toy_mixtures(50, rng)
    q = transform_params(p, 1.7, 0.4)

    def covs(a: np.ndarray) -> np.ndarray:
        sx, sy, r = a[..., 1], a[..., 2], a[..., 3]
        return np.stack(
            [np.stack([sx * sx, r * sx * sy], -1), np.stack([r * sx * sy, sy * sy], -1)], -2
        )

    np.testing.assert_allclose(covs(q), 1.7**2 * covs(p) + 0.4**2 * np.eye(2), rtol=1e-12)
    np.testing.assert_array_equal(q[..., 0], p[..., 0])


def test_split_is_apply_in_two_parts() -> None:
    """split gives scale^2 R and the floor per fix: scale^2 R + floor^2 I is apply's output
    (covariances written out by hand); regimes come from the inputs as in apply."""
    rng = np.random.default_rng(16)
    n = 400
    many = np.arange(n) % 2 == 0
    p = toy_mixtures(n, rng)
    x, m = toy_inputs(n, rng, many)
    rc = Recalibration(
        scale=[1.3, 0.6],
        floor=[0.2, 1.1],
        centroids=[[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]],
        feature_mean=[0.0, 0.0, 0.0],
        feature_std=[1.0, 1.0, 1.0],
    )
    white, floor = rc.split(p, x, m)
    r = rc.regimes(x, m)
    np.testing.assert_array_equal(floor, np.asarray(rc.floor)[r])
    np.testing.assert_allclose(white[..., 1], p[..., 1] * np.asarray(rc.scale)[r][:, None])
    np.testing.assert_allclose(white[..., 3], p[..., 3])  # scaling keeps the correlation
    np.testing.assert_allclose(transform_params(white, 1.0, floor), rc.apply(p, x, m), rtol=1e-12)
    with pytest.raises(ValueError, match="dkpm and mask are needed"):
        rc.split(p)
    one = Recalibration(scale=[2.0], floor=[0.5])
    w1, f1 = one.split(p)
    np.testing.assert_allclose(w1[..., 1:3], 2.0 * p[..., 1:3])
    np.testing.assert_array_equal(f1, np.full(n, 0.5))


def test_input_features() -> None:
    x = np.zeros((2, 4, 7), np.float32)
    m = np.array([[True, True, False, False], [False] * 4])
    x[0, :2, 4] = [0.2, 0.6]
    x[0, :2, 5] = [3, 4]
    x[0, :2, 6] = [3, 5]
    f = input_features(x, m)
    np.testing.assert_allclose(f, [[np.log(3), 0.4, 0.5], [0.0, 0.0, 0.0]], rtol=1e-6)


def test_json_round_trip() -> None:
    rc = Recalibration(
        scale=[0.5, 1.2], floor=[1.0, 1.0], centroids=[[0, 1, 2], [1, 0, -1]],
        feature_mean=[1, 0.5, 0.7], feature_std=[0.3, 0.1, 0.2], n_fit=[120, 130],
    )  # fmt: skip
    back = Recalibration.from_json(rc.to_json())
    assert back == rc
    assert json.loads(rc.to_json())["format"] == "kse-recalibration"


# ----------------------------------------------------------------------------------------------
# export / load


def small_model() -> KseNet:
    torch.manual_seed(0)
    return KseNet(ModelConfig(k=2, len=LEN, point_widths=(8, 16), head_widths=(16,))).eval()


def test_export_load_round_trip_applies_the_recalibration(tmp_path: Path) -> None:
    rng = np.random.default_rng(16)
    model = small_model()
    many = rng.uniform(size=64) < 0.5
    x, m = toy_inputs(64, rng, many)
    raw = raw_params(model, x, m)
    one = Recalibration(scale=[2.0], floor=[0.5])
    pred = load_model(export_model(model, tmp_path / "one.pt", recalibration=one))
    assert pred.recalibration == one
    assert pred.metadata["recalibration"]["scale"] == [2.0]
    np.testing.assert_allclose(pred.predict(x, m, calibrated=False), raw, rtol=1e-6)
    cal = pred.predict(x, m)
    # Closed form of the map for a pure floor + scale: sigma' = sqrt(4 sigma^2 + 0.25).
    np.testing.assert_allclose(cal[..., 1:3], np.sqrt(4 * raw[..., 1:3] ** 2 + 0.25), rtol=1e-5)
    np.testing.assert_allclose(cal[..., 0], raw[..., 0], rtol=1e-6)
    np.testing.assert_allclose(pred.predict(x[0], m[0]), cal[0], rtol=1e-5, atol=1e-8)
    # Regimes chosen from the inputs survive the round trip.
    e = draw_errors(raw, np.where(many, 1.5, 0.7), rng)
    reg = fit_recalibration(raw, e, x, m, regimes=2, floors=(0.0,), min_fixes=20, samples=200)
    pred2 = load_model(export_model(model, tmp_path / "two.pt", recalibration=reg))
    assert pred2.recalibration == reg
    np.testing.assert_allclose(pred2.predict(x, m), reg.apply(raw, x, m), rtol=1e-5)
    # Regimes by reference too: predict takes each fix's reference traversal name.
    refs = np.where(many, "ref_a", "ref_b").astype(object)
    byref = Recalibration(scale=[1.5, 0.7, 1.0], floor=[0.0, 0.2, 0.1], by="reference",
                          references=["ref_a", "ref_b", "*"])  # fmt: skip
    pred3 = load_model(export_model(model, tmp_path / "three.pt", recalibration=byref))
    assert pred3.recalibration == byref
    np.testing.assert_allclose(
        pred3.predict(x, m, references=refs), byref.apply(raw, references=refs), rtol=1e-5
    )
    with pytest.raises(ValueError, match="references are needed"):
        pred3.predict(x, m)


def test_files_without_recalibration_load_unchanged(tmp_path: Path) -> None:
    rng = np.random.default_rng(17)
    model = small_model()
    x, m = toy_inputs(16, rng, rng.uniform(size=16) < 0.5)
    raw = raw_params(model, x, m)
    # A file as the previous kse wrote it: the same metadata without the recalibration key
    # (format version 1: no checksum either, which load_model warns about).
    meta = {**model_metadata(model), "version": 1}
    assert "recalibration" not in meta
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.jit.save(torch.jit.script(model), str(tmp_path / "old.pt"),
                       _extra_files={META_FILE: json.dumps(meta)})  # fmt: skip
    for path in (tmp_path / "old.pt", export_model(model, tmp_path / "new.pt")):
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", ".*model format version 1 carries no checksum")
            pred = load_model(path)
        assert pred.recalibration is None
        np.testing.assert_allclose(pred.predict(x, m), raw, rtol=1e-6)
        np.testing.assert_array_equal(pred.predict(x, m), pred.predict(x, m, calibrated=False))


def test_corrupt_recalibration_in_a_file_is_refused(tmp_path: Path) -> None:
    model = small_model()
    meta = model_metadata(model)
    meta["recalibration"] = {"format": "kse-recalibration", "version": 1, "scale": [-1.0],
                             "floor": [0.0]}  # fmt: skip
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        _write_model_file(torch.jit.script(model), tmp_path / "bad.pt", meta)  # valid digest
    with pytest.raises(ValueError, match="recalibration.*scale"):
        load_model(tmp_path / "bad.pt")


def test_cli_export_calibrate_on(tmp_path: Path) -> None:
    from kse.cli import main
    from test_train import make_toy_dataset

    make_toy_dataset(tmp_path / "ds", 6)
    args = ["--len", str(LEN), "--k", "2", "--point-widths", "8,16", "--head-widths", "16"]
    rc = main(["train", str(tmp_path / "ds"), "--out", str(tmp_path / "run"), "--epochs", "1",
               *args, "--no-progress", "--threads", "1"])  # fmt: skip
    assert rc == 0
    out = tmp_path / "m.pt"
    rc = main(["export", str(tmp_path / "run" / "best.pt"), "--out", str(out),
               "--calibrate-on", str(tmp_path / "ds"), "--regimes", "1"])  # fmt: skip
    assert rc == 0
    pred = load_model(out)
    assert pred.recalibration is not None and pred.recalibration.n_fit == [118]


# ----------------------------------------------------------------------------------------------
# bad input


def test_bad_input_names_the_argument() -> None:
    rng = np.random.default_rng(18)
    p = toy_mixtures(200, rng)
    e = draw_errors(p, 1.0, rng)
    x, m = toy_inputs(200, rng, rng.uniform(size=200) < 0.5)
    with pytest.raises(ValueError, match="params"):
        fit_recalibration(p[:, :, :3], e)
    with pytest.raises(ValueError, match="params"):
        fit_recalibration(np.where(p > 0, -p, p), e)
    with pytest.raises(ValueError, match="errors"):
        fit_recalibration(p, e[:10])
    with pytest.raises(ValueError, match="errors"):
        fit_recalibration(p, np.where(e > 2, np.nan, e))
    with pytest.raises(ValueError, match="levels"):
        fit_recalibration(p, e, levels=(0.5, 1.2))
    with pytest.raises(ValueError, match="regimes"):
        fit_recalibration(p, e, regimes=2)
    with pytest.raises(ValueError, match="regimes"):
        fit_recalibration(p, e, x, m, regimes=0)
    with pytest.raises(ValueError, match="mask"):
        fit_recalibration(p, e, x, m[:, :5])
    with pytest.raises(ValueError, match="dkpm"):
        fit_recalibration(p, e, x[:50], m[:50])
    with pytest.raises(ValueError, match="floors"):
        fit_recalibration(p, e, floors=(-1.0,))
    with pytest.raises(ValueError, match="min_fixes"):
        fit_recalibration(p[:50], e[:50])
    with pytest.raises(ValueError, match="samples"):
        fit_recalibration(p, e, samples=3)
    with pytest.raises(ValueError, match="method must be 'exact' or 'monte_carlo'"):
        fit_recalibration(p, e, method="mc")
    with pytest.raises(ValueError, match="max_fixes"):
        fit_recalibration(p, e, max_fixes=50)
    with pytest.raises(ValueError, match="scale"):
        Recalibration(scale=[0.0], floor=[0.0])
    with pytest.raises(ValueError, match="floor"):
        Recalibration(scale=[1.0, 1.0], floor=[0.0])
    with pytest.raises(ValueError, match="centroids"):
        Recalibration(scale=[1.0, 1.0], floor=[0.0, 0.0])
    with pytest.raises(ValueError, match="kse-recalibration"):
        Recalibration.from_json('{"scale": [1.0]}')
    with pytest.raises(ValueError, match="unknown keys"):
        Recalibration.from_dict({"format": "kse-recalibration", "scale": [1.0], "floor": [0.0],
                                 "colour": 3})  # fmt: skip
    two = Recalibration(
        scale=[1.0, 2.0], floor=[0.0, 0.0], centroids=[[0, 0, 0], [1, 1, 1]],
        feature_mean=[0, 0, 0], feature_std=[1, 1, 1],
    )  # fmt: skip
    with pytest.raises(ValueError, match="dkpm and mask"):
        two.apply(p)
    with pytest.raises(ValueError, match="params"):
        two.apply(p[:, :, :2], x, m)
    for refs in (["ref_a", "ref_b"], ["ref_a", "*", "*"], ["*", "ref_a", "x"]):
        with pytest.raises(ValueError, match="references"):
            Recalibration(scale=[1.0] * len(refs), floor=[0.0] * len(refs), by="reference",
                          references=refs)  # fmt: skip
    with pytest.raises(ValueError, match="by must be one of"):
        Recalibration(scale=[1.0], floor=[0.0], by="condition")
    with pytest.raises(ValueError, match='references are only for by="reference"'):
        Recalibration(scale=[1.0], floor=[0.0], references=["*"])
    with pytest.raises(ValueError, match="centroids must be empty"):
        Recalibration(scale=[1.0, 1.0], floor=[0.0, 0.0], by="reference",
                      references=["a", "*"], centroids=[[0, 0, 0], [1, 1, 1]])  # fmt: skip
    not_a_recalibration: Any = {"scale": [1.0]}
    with pytest.raises(ValueError, match="recalibration"):
        export_model(small_model(), "never-written.pt", recalibration=not_a_recalibration)
