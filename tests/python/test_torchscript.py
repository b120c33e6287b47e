# SPDX-License-Identifier: Apache-2.0
"""TorchScript export, kse.load_model, and parity of the C++ libtorch inference (kse_net_infer)."""

from __future__ import annotations

import os
import subprocess
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

import kse
from kse.net.model import KseNet, ModelConfig
from kse.net.predictor import export_model, load_model

LEN = 48
SQ, SR = (640, 480), (512, 384)


@pytest.fixture
def exported(tmp_path: Path) -> tuple[KseNet, Path]:
    torch.manual_seed(0)
    net = KseNet(ModelConfig(k=3, len=LEN, point_widths=(16, 32), head_widths=(16,))).eval()
    with torch.no_grad():  # move away from the initial weights so that the rows differ
        for p in net.parameters():
            p.add_(0.3 * torch.randn_like(p))
    return net, export_model(net, tmp_path / "model.pt")


def random_pair(n: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    return {
        "kp_q": (rng.uniform(0, 1, (n, 2)) * [SQ[0] - 1, SQ[1] - 1]).astype(np.float32),
        "kp_r": (rng.uniform(0, 1, (n, 2)) * [SR[0] - 1, SR[1] - 1]).astype(np.float32),
        "scores": rng.uniform(0, 1, n).astype(np.float32),
        "class_q": rng.choice(np.r_[np.arange(19), 255], n).astype(np.uint8),
        "class_r": rng.choice(np.r_[np.arange(19), 255], n).astype(np.uint8),
    }


def test_export_roundtrip_and_metadata(exported, rng: np.random.Generator) -> None:
    net, path = exported
    pred = load_model(path)
    assert (pred.k, pred.len) == (3, LEN)
    meta = pred.metadata
    assert meta["format"] == "kse-net" and meta["kse_version"] == kse.__version__
    assert meta["class_table"] == "cityscapes-19" and "x/(W-1)" in meta["normalisation"]
    p = random_pair(70, rng)
    rows, mask, _ = kse.build_dkpm(
        p["kp_q"], p["kp_r"], p["scores"], SQ, SR, class_q=p["class_q"], class_r=p["class_r"],
        len=LEN,
    )  # fmt: skip
    got = pred.predict(rows, mask)
    with torch.no_grad():
        want = net(torch.from_numpy(rows[None]), torch.from_numpy(mask[None]))[0].numpy()
    assert got.shape == (3, 4) and got.dtype == np.float64
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-7)
    conv = pred.predict_matches(
        p["kp_q"], p["kp_r"], p["scores"], SQ, SR, class_q=p["class_q"], class_r=p["class_r"]
    )
    np.testing.assert_array_equal(conv, got)
    with pytest.raises(ValueError, match="dkpm must have shape"):
        pred.predict(rows[:10], mask[:10])


def test_wrong_or_corrupt_files_give_value_error(exported, tmp_path: Path) -> None:
    _, path = exported
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"\x00not a model" * 10)
    with pytest.raises(ValueError, match="not a readable TorchScript"):
        load_model(junk)
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(path.read_bytes()[:2000])
    with pytest.raises(ValueError):
        load_model(truncated)
    plain = tmp_path / "plain.pt"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.jit.save(torch.jit.script(torch.nn.Linear(2, 2)), str(plain))
    with pytest.raises(ValueError, match="not a kse-net export"):
        load_model(plain)
    with pytest.raises(FileNotFoundError):
        load_model(tmp_path / "missing.pt")


def infer_app() -> Path:
    build = os.environ.get("KSE_BUILD_DIR")
    if not build:
        pytest.fail(
            "KSE_BUILD_DIR is not set: point it at a build configured with -DKSE_WITH_TORCH=ON "
            "(ctest sets it) so that the C++ inference program kse_net_infer can be found"
        )
    app = Path(build) / "kse_net_infer"
    if not app.is_file():
        pytest.fail(f"{app} not found: configure {build} with -DKSE_WITH_TORCH=ON and build it")
    return app


def test_cpp_inference_matches_python_predictor(
    exported, tmp_path: Path, rng: np.random.Generator
) -> None:
    app = infer_app()
    _, path = exported
    pred = load_model(path)
    pairs = [random_pair(n, rng) for n in (0, 1, 20, LEN, 300)]
    lines = [f"pairs {len(pairs)}"]
    for p in pairs:
        lines.append(f"pair {SQ[0]} {SQ[1]} {SR[0]} {SR[1]} {p['scores'].size}")
        for i in range(p["scores"].size):
            vals = [*p["kp_q"][i], *p["kp_r"][i], p["scores"][i]]
            lines.append(" ".join(f"{float(v):.9g}" for v in vals) +
                         f" {p['class_q'][i]} {p['class_r'][i]}")  # fmt: skip
    (tmp_path / "matches.txt").write_text("\n".join(lines) + "\n")
    res = subprocess.run(
        [str(app), str(path), str(tmp_path / "matches.txt")], capture_output=True, text=True,
        timeout=120,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    out = res.stdout.split("\n")
    pos = 0
    for b, p in enumerate(pairs):
        head = out[pos].split()
        assert head[:2] == ["pair", str(b)] and int(head[2]) == p["scores"].size
        cpp = np.array([[float(v) for v in out[pos + 1 + j].split()] for j in range(pred.k)])
        pos += 1 + pred.k
        py = pred.predict_matches(
            p["kp_q"], p["kp_r"], p["scores"], SQ, SR, class_q=p["class_q"], class_r=p["class_r"]
        )
        np.testing.assert_allclose(cpp[:, :4], py, rtol=0, atol=1e-5)
        sx, sy, rho = py[:, 1], py[:, 2], py[:, 3]
        cov = np.stack([sx**2, rho * sx * sy, sy**2], 1)
        np.testing.assert_allclose(cpp[:, 4:], cov, rtol=1e-5, atol=1e-6)
    bad = subprocess.run([str(app), str(tmp_path / "matches.txt"), str(tmp_path / "matches.txt")],
                         capture_output=True, text=True, timeout=60)  # fmt: skip
    assert bad.returncode == 1 and "not a readable TorchScript" in bad.stderr
    # --device: cpu prints the same mixtures; a device that is not there is refused by name
    same = subprocess.run([str(app), str(path), str(tmp_path / "matches.txt"), "--device", "cpu"],
                          capture_output=True, text=True, timeout=120)  # fmt: skip
    assert same.returncode == 0 and same.stdout == res.stdout, same.stderr
    dev = "cuda:99" if torch.cuda.is_available() else "cuda"
    gone = subprocess.run([str(app), str(path), str(tmp_path / "matches.txt"), "--device", dev],
                          capture_output=True, text=True, timeout=120)  # fmt: skip
    assert gone.returncode == 1 and f"device: '{dev}' requested" in gone.stderr, gone.stderr
