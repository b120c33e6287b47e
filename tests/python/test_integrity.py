# SPDX-License-Identifier: Apache-2.0
"""Integrity of exported models and training checkpoints (SHA-256 of the payload, checked on
load) and the validation of a model's metadata (issue 11)."""

from __future__ import annotations

import io
import json
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from kse.net.checkpoint import load_checkpoint, model_from_checkpoint, save_checkpoint
from kse.net.model import KseNet, ModelConfig
from kse.net.predictor import DIGEST_KEY, META_FILE, _write_model_file, load_model, model_metadata
from kse.net.train import TrainConfig, TrainData, train

LEN = 64


def net(k: int = 3, seed: int = 0) -> KseNet:
    torch.manual_seed(seed)
    model = KseNet(ModelConfig(k=k, len=LEN)).eval()
    with torch.no_grad():  # away from the initial weights, so that a changed weight shows
        for p in model.parameters():
            p.add_(0.2 * torch.randn_like(p))
    return model


def inputs(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    x = np.zeros((n, LEN, 7), np.float32)
    x[..., :5] = rng.uniform(0, 1, (n, LEN, 5))
    x[..., 5:] = rng.integers(0, 19, (n, LEN, 2))
    mask = np.arange(LEN)[None] < rng.integers(0, LEN + 1, n)[:, None]
    return x, mask


def script(model: torch.nn.Module) -> torch.jit.ScriptModule:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        return torch.jit.script(model)


def flip_byte(src: Path, dst: Path, offset: int) -> None:
    data = bytearray(src.read_bytes())
    data[offset] ^= 0xFF
    dst.write_bytes(bytes(data))


def flip_middle_byte(src: Path, dst: Path) -> None:
    flip_byte(src, dst, src.stat().st_size // 2)


def raw_torchscript_output(path: Path, x: np.ndarray, m: np.ndarray) -> np.ndarray:
    """What torch itself makes of a file, with no kse check in between."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        module = torch.jit.load(str(path), map_location="cpu")
    with torch.no_grad():
        return module(torch.from_numpy(x), torch.from_numpy(m)).numpy()


# ---------------------------------------------------------------------------------------------
# exported models


def test_model_with_a_flipped_byte_is_refused(tmp_path: Path) -> None:
    from kse.net.predictor import export_model

    good = export_model(net(), tmp_path / "model.pt")
    bad = tmp_path / "flipped.pt"
    x, m = inputs(8, 1)
    want = raw_torchscript_output(good, x, m)
    # A single flipped byte near the middle that torch alone loads and that changes what it
    # predicts (a byte in a weight no output depends on would change nothing): only the digest
    # can see it. The first candidate is the middle byte; later ones step through the payload.
    data = good.read_bytes()
    for offset in range(len(data) // 2, len(data) // 2 + 4 * 64, 4):
        flip_byte(good, bad, offset)
        try:
            got = raw_torchscript_output(bad, x, m)
        except RuntimeError:
            continue  # the zip itself broke: torch refuses it, no silent load to test
        if not np.array_equal(got, want):
            break
    else:
        pytest.fail("no single-byte flip near the middle changed torch's output")
    with pytest.raises(ValueError, match=r"flipped\.pt: checksum mismatch \(file corrupted or "
                       r"modified\): expected [0-9a-f]{64}, got [0-9a-f]{64}"):  # fmt: skip
        load_model(bad)


def test_untouched_model_loads_with_identical_predictions(tmp_path: Path) -> None:
    from kse.net.predictor import export_model

    model = net()
    path = export_model(model, tmp_path / "model.pt")
    x, m = inputs(8, 2)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a current file loads without the version-1 warning
        pred = load_model(path)
    assert len(pred.metadata[DIGEST_KEY]) == 64 and pred.metadata["version"] == 2
    with torch.no_grad():
        want = script(model)(torch.from_numpy(x), torch.from_numpy(m)).numpy().astype(np.float64)
    want[..., 0] /= want[..., 0].sum(axis=-1, keepdims=True)
    np.testing.assert_array_equal(pred.predict(x, m), want)
    np.testing.assert_array_equal(load_model(path).predict(x, m), want)


def test_version_1_model_without_digest_loads_with_a_warning(tmp_path: Path) -> None:
    from kse.net.predictor import export_model

    model = net()
    meta = {**model_metadata(model), "version": 1}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.jit.save(script(model), str(tmp_path / "v1.pt"),
                       _extra_files={META_FILE: json.dumps(meta)})  # fmt: skip
    x, m = inputs(4, 3)
    with pytest.warns(UserWarning, match=r"v1\.pt: model format version 1 carries no checksum"):
        old = load_model(tmp_path / "v1.pt")
    new = load_model(export_model(model, tmp_path / "v2.pt"))
    np.testing.assert_array_equal(old.predict(x, m), new.predict(x, m))
    # a version-2 file must carry its digest: removing it is refused, not a silent downgrade
    meta2 = {**model_metadata(model)}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.jit.save(script(model), str(tmp_path / "nodigest.pt"),
                       _extra_files={META_FILE: json.dumps(meta2)})  # fmt: skip
    with pytest.raises(ValueError, match=rf"nodigest\.pt: {DIGEST_KEY}: must be a 64-digit hex"):
        load_model(tmp_path / "nodigest.pt")


def test_edited_metadata_is_refused(tmp_path: Path) -> None:
    """A metadata value changed after export (keeping the stored digest) is caught too."""
    from kse.net.predictor import export_model

    path = export_model(net(), tmp_path / "model.pt")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        extra = {META_FILE: ""}
        module = torch.jit.load(str(path), _extra_files=extra)
        meta = json.loads(extra[META_FILE])
        assert len(meta[DIGEST_KEY]) == 64
        meta["normalisation"] = "something else"
        torch.jit.save(module, str(tmp_path / "edited.pt"),
                       _extra_files={META_FILE: json.dumps(meta)})  # fmt: skip
    with pytest.raises(ValueError, match=r"edited\.pt: checksum mismatch"):
        load_model(tmp_path / "edited.pt")


def write_with_meta(path: Path, module: torch.jit.ScriptModule, **changes: Any) -> Path:
    """A model file whose metadata has ``changes`` (None deletes a key) and a valid digest, so
    that the field checks, not the checksum, have to catch it."""
    meta = model_metadata(net())
    for key, value in changes.items():
        if value is None:
            meta.pop(key, None)
        else:
            meta[key] = value
    _write_model_file(module, path, meta)
    return path


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"k": None}, r"k: must be a positive integer, got nothing \(the key is missing\)"),
        ({"len": -5}, r"len: must be a positive integer, got -5"),
        ({"len": "64"}, r"len: must be a positive integer, got '64'"),
        ({"version": "one"}, r"version: must be a positive integer, got 'one'"),
        ({"version": 3}, r"model format version 3 is newer than this kse"),
        ({"k": 2}, r"k: must equal the module's attribute k = 3, got 2"),
        ({"len": 32}, r"len: must equal the module's attribute len = 64, got 32"),
        ({"class_table": "other"}, r"class_table: must be 'cityscapes-19', got 'other'"),
        ({"recalibration": [1, 2]}, r"recalibration: must be an object, got \[1, 2\]"),
    ],
)
def test_bad_metadata_fields_are_refused(
    tmp_path: Path, changes: dict[str, Any], message: str
) -> None:
    path = write_with_meta(tmp_path / "bad.pt", script(net()), **changes)
    with pytest.raises(ValueError, match=r"bad\.pt: " + message):
        load_model(path)


class TwoComponents(torch.nn.Module):
    """A module without k / len attributes whose output has 2 components."""

    def forward(self, dkpm: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        out = torch.ones(dkpm.shape[0], 2, 4)
        out[..., 0] = 0.5
        out[..., 3] = 0.0
        return out


def test_module_output_disagreeing_with_k_is_refused(tmp_path: Path) -> None:
    path = write_with_meta(tmp_path / "two.pt", script(TwoComponents()), k=3)
    with pytest.raises(ValueError, match=r"two\.pt: output: must have shape \(B, k = 3, 4\), "
                       r"got \(1, 2, 4\)"):  # fmt: skip
        load_model(path)
    ok = load_model(write_with_meta(tmp_path / "ok.pt", script(TwoComponents()), k=2))
    assert ok.k == 2  # the same module with the k it really has loads


def test_metadata_that_is_not_json_is_refused(tmp_path: Path) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.jit.save(script(net()), str(tmp_path / "nojson.pt"),
                       _extra_files={META_FILE: "{not json"})  # fmt: skip
    with pytest.raises(ValueError, match=rf"nojson\.pt: {META_FILE}: must be valid JSON"):
        load_model(tmp_path / "nojson.pt")


# ---------------------------------------------------------------------------------------------
# training checkpoints


def small_run(out: Path) -> TrainConfig:
    rng = np.random.default_rng(5)
    x, m = inputs(64, 6)
    data = TrainData(x, m, rng.normal(size=(64, 2)))
    cfg = TrainConfig(
        model=ModelConfig(k=2, len=LEN), epochs=1, batch_size=16, seed=2, progress=False
    )
    train(cfg, data, out_dir=out)
    return cfg


def test_checkpoint_with_a_flipped_byte_is_refused(tmp_path: Path) -> None:
    small_run(tmp_path / "run")
    good = tmp_path / "run" / "checkpoint.pt"
    bad = tmp_path / "run2" / "checkpoint.pt"
    bad.parent.mkdir()
    flip_middle_byte(good, bad)
    message = (
        r"run2/checkpoint\.pt: checksum mismatch \(file corrupted or modified\): "
        r"expected [0-9a-f]{64}, got [0-9a-f]{64}"
    )
    with pytest.raises(ValueError, match=message):
        load_checkpoint(bad)
    rng = np.random.default_rng(5)
    x, m = inputs(64, 6)
    data = TrainData(x, m, rng.normal(size=(64, 2)))
    cfg = TrainConfig(model=ModelConfig(k=2, len=LEN), epochs=2, batch_size=16, seed=2,
                      progress=False)  # fmt: skip
    with pytest.raises(ValueError, match="checksum mismatch"):  # resume does not go on silently
        train(cfg, data, out_dir=tmp_path / "run2", resume=True)


def test_untouched_checkpoint_round_trips_and_version_1_warns(tmp_path: Path) -> None:
    small_run(tmp_path / "run")
    state = load_checkpoint(tmp_path / "run" / "checkpoint.pt")
    assert state["epoch"] == 1
    x, m = inputs(8, 7)
    model = model_from_checkpoint(state)
    # the same state saved again (a new version-2 file) gives the same model, bit for bit
    save_checkpoint(tmp_path / "again.pt", state)
    again = model_from_checkpoint(load_checkpoint(tmp_path / "again.pt"))
    with torch.no_grad():
        a = model(torch.from_numpy(x), torch.from_numpy(m))
        b = again(torch.from_numpy(x), torch.from_numpy(m))
    assert torch.equal(a, b)
    # a version-1 file (the state itself, as the previous kse wrote it) loads with a warning
    torch.save({**state, "version": 1}, tmp_path / "v1.pt")
    with pytest.warns(UserWarning, match=r"v1\.pt: checkpoint format version 1 carries no"):
        old = load_checkpoint(tmp_path / "v1.pt")
    assert old["epoch"] == 1
    with torch.no_grad():
        assert torch.equal(model_from_checkpoint(old)(torch.from_numpy(x), torch.from_numpy(m)), a)


def test_checkpoint_wrapper_fields_are_checked(tmp_path: Path) -> None:
    buf = io.BytesIO()
    torch.save({"epoch": 1}, buf)
    payload = torch.frombuffer(bytearray(buf.getvalue()), dtype=torch.uint8)
    wrapper = {"format": "kse-checkpoint", "version": 2, "sha256": "0" * 64, "payload": payload}
    torch.save(wrapper, tmp_path / "zero.pt")
    with pytest.raises(ValueError, match=r"zero\.pt: checksum mismatch"):
        load_checkpoint(tmp_path / "zero.pt")
    torch.save({**wrapper, "version": "two"}, tmp_path / "v.pt")
    with pytest.raises(ValueError, match=r"v\.pt: version: must be a positive integer, got 'two'"):
        load_checkpoint(tmp_path / "v.pt")
    torch.save({**wrapper, "version": 7}, tmp_path / "v7.pt")
    with pytest.raises(ValueError, match=r"v7\.pt: version: must be <= 2"):
        load_checkpoint(tmp_path / "v7.pt")
    import hashlib

    ok = {**wrapper, "sha256": hashlib.sha256(buf.getvalue()).hexdigest()}
    torch.save(ok, tmp_path / "partial.pt")
    with pytest.raises(ValueError, match=r"partial\.pt: config: missing from the checkpoint"):
        load_checkpoint(tmp_path / "partial.pt")
