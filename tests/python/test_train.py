# SPDX-License-Identifier: Apache-2.0
"""Training of KSE-Net: learning a D_kpm-dependent error scale, exact resume, DDP, CLI."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from kse.io.dataset import Dataset, Traversal
from kse.net.model import KseNet, ModelConfig, mixture_nll
from kse.net.train import (
    TrainConfig,
    TrainData,
    evaluate_nll,
    load_checkpoint,
    load_training_data,
    train,
)

LEN = 32
SMALL = ModelConfig(k=1, len=LEN, point_widths=(16, 32), head_widths=(32,), sigma_init=1.0)


def toy_rows(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """D_kpm whose true error scale grows with the share of matches on dynamic classes (11..18):
    sigma_x = 0.3 + 2 f, sigma_y = 0.5 + 3 f. Returns dkpm, mask, true sigmas (n, 2)."""
    n_kpm = rng.integers(4, LEN + 1, n)
    mask = np.arange(LEN)[None] < n_kpm[:, None]
    p_dyn = rng.uniform(0, 1, n)
    dyn = rng.uniform(0, 1, (n, LEN)) < p_dyn[:, None]
    cls = np.where(dyn, rng.integers(11, 19, (n, LEN)), rng.integers(0, 11, (n, LEN)))
    x = np.zeros((n, LEN, 7), np.float32)
    x[..., :4] = rng.uniform(0, 1, (n, LEN, 4))
    x[..., 4] = -np.sort(-rng.uniform(0, 1, (n, LEN)), axis=1)
    x[..., 5] = cls
    x[..., 6] = cls
    x[~mask] = 0
    frac = (dyn & mask).sum(1) / n_kpm
    sigma = np.stack([0.3 + 2.0 * frac, 0.5 + 3.0 * frac], 1)
    return x, mask, sigma


def toy_data(n: int, seed: int) -> tuple[TrainData, np.ndarray]:
    rng = np.random.default_rng(seed)
    x, mask, sigma = toy_rows(n, rng)
    err = rng.normal(size=(n, 2)) * sigma
    return TrainData(x, mask, err), sigma


def true_nll(data: TrainData, sigma: np.ndarray) -> float:
    z = data.err / sigma
    return float(np.mean(np.log(2 * np.pi) + np.log(sigma).sum(1) + 0.5 * (z**2).sum(1)))


def test_learns_error_scale_from_dynamic_classes(tmp_path: Path) -> None:
    data, _ = toy_data(3000, 1)
    val, _ = toy_data(500, 2)
    test, sigma = toy_data(3000, 3)
    cfg = TrainConfig(
        model=SMALL, lr=3e-3, batch_size=64, epochs=12, seed=0, progress=False,
        num_threads=1,
    )  # fmt: skip
    res = train(cfg, data, val, out_dir=tmp_path)
    best = load_checkpoint(tmp_path / "best.pt")
    model = res.model
    model.load_state_dict(best["model"])
    nll, ref = evaluate_nll(model, test), true_nll(test, sigma)
    assert abs(nll - ref) <= 0.05 * abs(ref), (nll, ref)
    with torch.no_grad():
        p = model(torch.from_numpy(test.dkpm), torch.from_numpy(test.mask)).numpy()[:, 0]
    sx, sy, rho = p[:, 1], p[:, 2], p[:, 3]
    ex, ey = test.err[:, 0] / sx, test.err[:, 1] / sy
    d2 = (ex**2 - 2 * rho * ex * ey + ey**2) / (1 - rho**2)
    coverage = float(np.mean(d2 <= -2 * np.log(0.05)))  # chi2_2 95 % quantile
    assert abs(coverage - 0.95) <= 0.03, coverage
    # The dependence itself: sigma_y tracks the true one.
    assert np.corrcoef(sy, sigma[:, 1])[0, 1] > 0.9
    for name in ("checkpoint.pt", "best.pt", "history.json", "loss.png"):
        assert (tmp_path / name).is_file(), name


def test_resume_reproduces_the_uninterrupted_run(tmp_path: Path) -> None:
    data, _ = toy_data(400, 4)
    cfg = TrainConfig(model=SMALL, batch_size=16, epochs=4, seed=3, progress=False, num_threads=1)
    full = train(cfg, data, out_dir=tmp_path / "full")
    part = train(cfg, data, out_dir=tmp_path / "cut", stop_after=2)
    assert len(part.history["train"]) == 2
    torch.manual_seed(999)  # whatever happened in between must not matter
    np.random.seed(999)
    resumed = train(cfg, data, out_dir=tmp_path / "cut", resume=True)
    assert resumed.history == full.history
    for (name, a), b in zip(
        full.model.state_dict().items(), resumed.model.state_dict().values(), strict=True
    ):
        assert torch.equal(a, b), name
    other = TrainConfig(model=SMALL, batch_size=8, epochs=4, seed=3, progress=False)
    with pytest.raises(ValueError, match="--resume: setting 'batch_size' differs: checkpoint 16"):
        train(other, data, out_dir=tmp_path / "cut", resume=True)


def test_resume_names_every_differing_setting_and_ignores_progress_and_threads(
    tmp_path: Path,
) -> None:
    data, _ = toy_data(200, 8)
    cfg = TrainConfig(model=SMALL, batch_size=16, epochs=3, seed=1, progress=False, num_threads=1)
    full = train(cfg, data, out_dir=tmp_path / "full")
    train(cfg, data, out_dir=tmp_path / "cut", stop_after=1)
    longer = TrainConfig(model=SMALL, batch_size=16, epochs=5, seed=1, progress=False)
    with pytest.raises(ValueError, match=r"--resume: setting 'epochs' differs: checkpoint 3, "
                       r"now 5 \("):  # fmt: skip
        train(longer, data, out_dir=tmp_path / "cut", resume=True)
    wider = ModelConfig(k=2, len=LEN, point_widths=(16, 32), head_widths=(32,), sigma_init=1.0)
    other = TrainConfig(model=wider, batch_size=16, epochs=3, seed=2, progress=False)
    with pytest.raises(ValueError, match=r"setting 'model.k' differs: checkpoint 1, now 2; "
                       r"setting 'seed' differs: checkpoint 1, now 2"):  # fmt: skip
        train(other, data, out_dir=tmp_path / "cut", resume=True)
    # a resumed run may change the progress bar and the thread count setting (num_threads 0 is
    # kse.net.repro.TRAIN_THREADS, the first call's 1 thread): it ends bit-identical
    shown = TrainConfig(model=SMALL, batch_size=16, epochs=3, seed=1, progress=True, num_threads=0)
    resumed = train(shown, data, out_dir=tmp_path / "cut", resume=True)
    assert resumed.history == full.history
    for a, b in zip(full.model.parameters(), resumed.model.parameters(), strict=True):
        assert torch.equal(a, b)


def test_resume_before_the_first_checkpoint_starts_fresh(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    data, _ = toy_data(120, 9)
    cfg = TrainConfig(model=SMALL, batch_size=16, epochs=2, seed=4, progress=False, num_threads=1)
    fresh = train(cfg, data, out_dir=tmp_path / "fresh")
    capsys.readouterr()
    resumed = train(cfg, data, out_dir=tmp_path / "new", resume=True)
    err = capsys.readouterr().err
    assert f"--resume: no checkpoint in {tmp_path / 'new'} yet; starting fresh" in err
    assert resumed.history == fresh.history and len(resumed.history["train"]) == 2
    assert (tmp_path / "new" / "checkpoint.pt").is_file()


def make_toy_dataset(root: Path, seed: int, frames: int = 120) -> Dataset:
    """A kse.io.dataset folder: one reference traversal, train and val query traversals whose
    car-frame errors follow the toy rule (computed on the matches of each frame)."""
    rng = np.random.default_rng(seed)
    ds = Dataset.create(root, {"generator": "test_train.make_toy_dataset"})
    t = np.arange(frames, dtype=np.float64)
    gt = np.stack([t * 2.0, np.sin(t / 10) * 5], 1)
    heading = np.full(frames, 0.3)
    ds.add(Traversal("ref", "reference", "sunny", "db", t, gt, heading, (200, 100), gps_xy=gt))
    for split in ("train", "val"):
        n_kpm = rng.integers(0, 48, frames)
        m = int(n_kpm.sum())
        frac_of = rng.uniform(0, 1, frames)
        dyn = rng.uniform(0, 1, m) < np.repeat(frac_of, n_kpm)
        cls = np.where(dyn, rng.integers(11, 19, m), rng.integers(0, 11, m)).astype(np.uint8)
        offsets = np.r_[0, np.cumsum(n_kpm)]
        frac = np.array([dyn[a:b].mean() if b > a else 1.0 for a, b in pairwise(offsets)])
        e_car = rng.normal(size=(frames, 2)) * np.stack([0.3 + 2 * frac, 0.5 + 3 * frac], 1)
        s, c = np.sin(heading), np.cos(heading)
        e_in = np.stack([s * e_car[:, 0] + c * e_car[:, 1], -c * e_car[:, 0] + s * e_car[:, 1]], 1)
        fix = gt - e_in
        fix[[3, 7]] = np.nan  # frames without a fix
        size = np.array([199, 99], np.float32)
        ds.add(
            Traversal(
                f"q_{split}", "query", "night", split, t, gt, heading, (200, 100),
                fix_xy=fix,
                ref_traversal=np.zeros(frames, np.int32),
                ref_index=np.arange(frames),
                match_offsets=offsets,
                kp_q=(rng.uniform(0, 1, (m, 2)) * size).astype(np.float32),
                kp_r=(rng.uniform(0, 1, (m, 2)) * size).astype(np.float32),
                scores=rng.uniform(0, 1, m).astype(np.float32),
                class_q=cls,
                class_r=cls,
            )
        )  # fmt: skip
    return ds


def pairwise(o: np.ndarray) -> list[tuple[int, int]]:
    return [(int(a), int(b)) for a, b in zip(o[:-1], o[1:], strict=True)]


def test_dataset_loading_uses_error_car_and_the_cpp_builder(tmp_path: Path) -> None:
    ds = make_toy_dataset(tmp_path / "ds", 5)
    data = load_training_data(tmp_path / "ds", LEN, ["train"])
    tr = ds.load("q_train")
    ok = np.all(np.isfinite(tr.fix_xy), axis=1)
    assert len(data) == int(ok.sum()) == 118
    np.testing.assert_allclose(data.err, tr.error_car()[ok], rtol=1e-6)
    i = int(np.flatnonzero(ok)[10])
    order = np.argsort(-tr.matches(i)["scores"], kind="stable")[:LEN]
    np.testing.assert_array_equal(data.dkpm[10, : order.size, 4], tr.matches(i)["scores"][order])
    assert data.mask[10].sum() == min(LEN, order.size)
    # each fix's reference traversal name, for regimes by reference (kse.net.recalibration)
    assert data.references is not None and set(data.references) == {"ref"}
    assert data.subset(np.arange(5)).references.tolist() == ["ref"] * 5
    tr.ref_traversal = np.where(np.arange(len(tr)) % 3 == 0, -1, 0).astype(np.int32)
    names = tr.fix_references(["ref"])
    assert names.tolist() == ["" if i % 3 == 0 else "ref" for i in range(len(tr))]
    with pytest.raises(ValueError, match="ref_traversal 0 but names has 0 references"):
        tr.fix_references([])


def test_cli_train_and_export(tmp_path: Path) -> None:
    from kse.cli import main
    from kse.net.predictor import load_model

    make_toy_dataset(tmp_path / "ds", 6)
    args = ["--len", str(LEN), "--k", "2", "--point-widths", "8,16", "--head-widths", "16"]
    rc = main(["train", str(tmp_path / "ds"), "--out", str(tmp_path / "run"), "--epochs", "2",
               *args, "--no-progress", "--threads", "1"])  # fmt: skip
    assert rc == 0
    hist = json.loads((tmp_path / "run" / "history.json").read_text())
    assert len(hist["val"]) == 2 and hist["best_epoch"] in (1, 2)
    assert main(["export", str(tmp_path / "run" / "best.pt"), "--out", str(tmp_path / "m.pt")]) == 0
    pred = load_model(tmp_path / "m.pt")
    assert (pred.k, pred.len) == (2, LEN)
    assert main(["export", str(tmp_path / "run" / "history.json"), "--out", "x.pt"]) == 2


def _ragged_batch(n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """D_kpm with masks that are not prefixes, of every density, two pairs without matches and
    the last columns unused by every pair; errors (n, 2)."""
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(n, LEN, 7, generator=g)
    x[..., 5:] = torch.randint(0, 19, (n, LEN, 2), generator=g).float()
    x[: n // 2, :, 6] = 255.0  # unknown class
    mask = torch.rand(n, LEN, generator=g) < torch.rand(n, 1, generator=g)
    mask[[3, 7]] = False
    mask[:, LEN - 5 :] = False
    return x, mask, 2.0 * torch.randn(n, 2, generator=g)


def test_packed_forward_equals_the_padded_forward() -> None:
    """KseNet.forward_packed: forward's mixtures and parameter gradients (up to float
    rounding), whatever the padding rows hold; evaluate_nll's packed path likewise."""
    torch.manual_seed(0)
    model = KseNet(ModelConfig(k=3, len=LEN, point_widths=(16, 32), head_widths=(32,)))
    x, mask, err = _ragged_batch(24, 1)
    ref = model(x, mask)
    grads_ref = torch.autograd.grad(mixture_nll(ref, err), list(model.parameters()))
    junk = x.clone()
    junk[~mask] = 1e3 * torch.randn(int((~mask).sum()), 7)  # padding the packed path must skip
    out = model.forward_packed(junk, mask)
    torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-6)
    grads = torch.autograd.grad(mixture_nll(out, err), list(model.parameters()))
    for (name, _), a, b in zip(model.named_parameters(), grads, grads_ref, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-6 * float(b.abs().max()), msg=name)
    # pairs without matches only: the learned empty embedding, as in forward
    empty = torch.zeros(4, LEN, dtype=torch.bool)
    torch.testing.assert_close(model.forward_packed(x[:4], empty), model(x[:4], empty))
    data = TrainData(x.numpy(), mask.numpy(), err.numpy())
    assert evaluate_nll(model, data, packed=True) == pytest.approx(
        evaluate_nll(model, data), rel=1e-6
    )


def test_packed_training_follows_the_padded_run(tmp_path: Path) -> None:
    """TrainConfig.packed: the same training (same seed, order, optimiser, loss) as the padded
    path, losses and parameters equal within float tolerance after 40 steps, and a padded run
    may resume packed."""
    data, _ = toy_data(320, 11)
    data.mask[:6] = False  # a few fixes without matches
    data.dkpm[:6] = 0.0
    val, _ = toy_data(120, 12)
    small = ModelConfig(k=2, len=LEN, point_widths=(16, 32), head_widths=(32,), sigma_init=1.0)
    cfg = TrainConfig(model=small, batch_size=16, epochs=2, seed=5, grad_clip=5.0,
                      progress=False, num_threads=1)  # fmt: skip
    ref = train(cfg, data, val, out_dir=tmp_path / "ref")
    fast = train(replace(cfg, packed=True), data, val, out_dir=tmp_path / "fast")
    for key in ("train", "val"):
        np.testing.assert_allclose(fast.history[key], ref.history[key], rtol=1e-5)
    for (name, a), b in zip(ref.model.named_parameters(), fast.model.parameters(), strict=True):
        torch.testing.assert_close(b, a, rtol=0.0, atol=1e-5, msg=name)
    train(cfg, data, val, out_dir=tmp_path / "cut", stop_after=1)
    resumed = train(replace(cfg, packed=True), data, val, out_dir=tmp_path / "cut", resume=True)
    assert resumed.history["train"][0] == ref.history["train"][0]
    np.testing.assert_allclose(resumed.history["val"], ref.history["val"], rtol=1e-5)


@pytest.mark.parametrize("packed", [False, True], ids=["padded", "packed"])
def test_ddp_two_processes_match_one_process(tmp_path: Path, packed: bool) -> None:
    """Two processes follow one process's path; the packed path too (against the padded one)."""
    make_toy_dataset(tmp_path / "ds", 7, frames=200)
    common = [str(tmp_path / "ds"), "--epochs", "3", "--batch-size", "16", "--len", str(LEN),
              "--k", "2", "--point-widths", "8,16", "--head-widths", "16",
              "--no-progress"]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    one = subprocess.run(
        [sys.executable, "-m", "kse", "train", *common, "--out", str(tmp_path / "one"),
         "--threads", "1"],
        env=env, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert one.returncode == 0, one.stderr
    two = subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
         "-m", "kse", "train", *common, "--out", str(tmp_path / "two"),
         *(["--packed"] if packed else [])],
        env=env, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert two.returncode == 0, two.stderr[-3000:]
    h1 = json.loads((tmp_path / "one" / "history.json").read_text())
    h2 = json.loads((tmp_path / "two" / "history.json").read_text())
    np.testing.assert_allclose(h2["train"], h1["train"], rtol=1e-4)
    np.testing.assert_allclose(h2["val"], h1["val"], rtol=1e-4)
