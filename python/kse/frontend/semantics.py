# SPDX-License-Identifier: Apache-2.0
"""Semantic label maps for keypoints: Cityscapes trainIds (0..18, 255 unknown).

Sources: a TorchScript segmenter given by path (image -> 19 Cityscapes logits), precomputed
trainId PNGs beside the images, or none (every class 255 "unknown"; the user is warned once).
Keypoint classes are looked up by the C++ core (``kse.lookup_classes``: nearest pixel; the map
may have another resolution than the image).
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import cv2
import numpy as np

from kse.frontend.imagefile import decode_checked

__all__ = [
    "LabelSource",
    "TorchScriptSegmenter",
    "PngLabels",
    "NoLabels",
    "keypoint_classes",
    "make_label_source",
]

_IMAGENET_MEAN = (0.485, 0.456, 0.406)
_IMAGENET_STD = (0.229, 0.224, 0.225)


@runtime_checkable
class LabelSource(Protocol):
    """Gives the (H, W) uint8 trainId map of an image, or None when it has none."""

    name: str

    def labels(self, image: np.ndarray, rel_path: str) -> np.ndarray | None: ...


class NoLabels:
    """No semantics: classes are 255 (unknown). Warns once, so the user knows."""

    name = "none"

    def __init__(self) -> None:
        self._warned = False

    def labels(self, image: np.ndarray, rel_path: str) -> np.ndarray | None:
        if not self._warned:
            warnings.warn(
                "no semantic labels (give --segmenter MODEL.pt or --labels DIR): keypoint "
                "classes are 255 'unknown'",
                UserWarning,
                stacklevel=2,
            )
            self._warned = True
        return None


class PngLabels:
    """Precomputed trainId PNGs: ``root / rel_path`` with the suffix replaced by ``suffix``.
    Each must be single-channel uint8 with values 0..18 or 255 (Cityscapes *trainIds*, not
    labelIds) and the size of its image."""

    name = "png"

    def __init__(self, root: str | os.PathLike[str], suffix: str = ".png") -> None:
        self.root = Path(root)
        if not self.root.is_dir():
            raise FileNotFoundError(f"label folder not found: {self.root}")
        self.suffix = suffix

    def path_for(self, rel_path: str) -> Path:
        return (self.root / rel_path).with_suffix(self.suffix)

    def labels(self, image: np.ndarray, rel_path: str) -> np.ndarray:
        p = self.path_for(rel_path)
        if not p.is_file():
            raise FileNotFoundError(f"label map not found for {rel_path}: {p}")
        lab = decode_checked(p, cv2.IMREAD_UNCHANGED, "label map: ", "unreadable label map")
        if lab.ndim != 2 or lab.dtype != np.uint8:
            raise ValueError(
                f"label map {p} must be a single-channel 8-bit PNG of trainIds, got "
                f"{lab.dtype} with shape {lab.shape}"
            )
        if lab.shape != image.shape[:2]:
            raise ValueError(
                f"label map {p} has size {lab.shape[1]}x{lab.shape[0]}, its image "
                f"{image.shape[1]}x{image.shape[0]}: sizes must match"
            )
        bad = (lab > 18) & (lab != 255)
        if bad.any():
            raise ValueError(
                f"label map {p} holds value {int(lab[bad][0])}: expected Cityscapes trainIds "
                "0..18 or 255 (convert labelIds to trainIds first)"
            )
        return lab


class TorchScriptSegmenter:
    """Any TorchScript model mapping a (1, 3, H, W) float image to 19 Cityscapes logits
    ((1, 19, h, w), (19, h, w), or a dict with key ``out`` as torchvision's DeepLab returns).
    Input: RGB in [0, 1], normalised by ``mean``/``std`` (ImageNet by default), optionally
    resized to ``input_size`` (W, H) first; logits are resized to the image bilinearly and the
    arg-max is the label."""

    name = "torchscript"

    def __init__(
        self,
        path: str | os.PathLike[str],
        device: str = "cpu",
        mean: tuple[float, float, float] = _IMAGENET_MEAN,
        std: tuple[float, float, float] = _IMAGENET_STD,
        input_size: tuple[int, int] | None = None,
    ) -> None:
        import torch

        p = Path(path)
        if not p.is_file():
            raise FileNotFoundError(f"segmenter not found: {p}")
        self.path = str(p)
        self.device = device
        self.mean = torch.tensor(mean, dtype=torch.float32).view(1, 3, 1, 1)
        self.std = torch.tensor(std, dtype=torch.float32).view(1, 3, 1, 1)
        self.input_size = input_size
        try:
            self._model = _jit_load(self.path, device)
        except RuntimeError as exc:
            raise ValueError(f"{p}: not a TorchScript model ({exc})") from None

    def labels(self, image: np.ndarray, rel_path: str = "") -> np.ndarray:
        import torch
        import torch.nn.functional as F

        if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
            raise ValueError(f"segmenter input must be (H, W, 3) uint8 BGR, got {image.shape}")
        h, w = image.shape[:2]
        rgb = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
        if self.input_size is not None:
            rgb = cv2.resize(rgb, tuple(self.input_size), interpolation=cv2.INTER_LINEAR)
        x = torch.from_numpy(rgb.astype(np.float32) / 255.0).permute(2, 0, 1)[None]
        x = ((x - self.mean) / self.std).to(self.device)
        with torch.no_grad():
            out: Any = self._model(x)
            if isinstance(out, dict):
                out = out["out"]
            if out.dim() == 3:
                out = out[None]
            if out.dim() != 4 or out.shape[1] != 19:
                raise ValueError(
                    f"{self.path}: segmenter must return 19 Cityscapes logits (1, 19, h, w), "
                    f"got shape {tuple(out.shape)}"
                )
            out = F.interpolate(out.float(), size=(h, w), mode="bilinear", align_corners=False)
            lab = out[0].argmax(0).to(torch.uint8).cpu().numpy()
        return np.ascontiguousarray(lab)


def keypoint_classes(
    label_map: np.ndarray | None, keypoints: np.ndarray, image_size: tuple[int, int]
) -> np.ndarray:
    """Class of each keypoint (N,) uint8: nearest pixel of the label map (C++ lookup), 255
    for every keypoint when there is no map."""
    kp = np.ascontiguousarray(np.asarray(keypoints, np.float32).reshape(-1, 2))
    if label_map is None:
        return np.full(len(kp), 255, np.uint8)
    from kse.dkpm import lookup_classes

    lab = np.ascontiguousarray(label_map, np.uint8)
    return np.asarray(lookup_classes(lab, kp, [int(image_size[0]), int(image_size[1])]), np.uint8)


def make_label_source(
    segmenter: str | os.PathLike[str] | None = None,
    labels_dir: str | os.PathLike[str] | None = None,
    device: str = "cpu",
) -> LabelSource:
    """The label source a command line asks for (segmenter or PNG folder; at most one)."""
    if segmenter is not None and labels_dir is not None:
        raise ValueError("give either a segmenter or a label folder, not both")
    if segmenter is not None:
        return TorchScriptSegmenter(segmenter, device=device)
    if labels_dir is not None:
        return PngLabels(labels_dir)
    return NoLabels()


def _jit_load(path: str, device: str) -> Any:
    """torch.jit.load without its deprecation warning (TorchScript is the exchange format)."""
    import warnings

    import torch

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        return torch.jit.load(path, map_location=device).eval()
