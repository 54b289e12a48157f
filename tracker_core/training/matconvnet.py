"""conv1-conv3 from MatConvNet's ``imagenet-vgg-m.mat`` (the file MDNet/ADNet users have).

The file is a MATLAB v5 struct: ``layers`` is a cell array of layer structs with ``name``,
``type`` and, for convolutions, ``weights = {filters (h, w, in, out), biases (out,)}``.
Only the first three ``conv`` layers are read; shapes must match VGG-M's (96x3x7x7,
256x96x5x5, 512x256x3x3). MatConvNet's filters are cross-correlation kernels in
(row, column) order, as torch's: only the axis order changes. The model's own mean image
is not used: TIMR subtracts 128 from every channel, as py-MDNet does with these weights.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from tracker_core.network import Backbone

VGG_M_SHAPES = ((96, 3, 7, 7), (256, 96, 5, 5), (512, 256, 3, 3))


def _text(value: Any) -> str:
    arr = np.asarray(value)
    while arr.dtype == object and arr.size == 1:
        arr = np.asarray(arr.item())
    return str(arr.item()) if arr.size == 1 else "".join(str(c) for c in arr.ravel())


def _field(layer: Any, name: str) -> Any:
    """A field of a loadmat struct element (a 1x1 structured array or a void record)."""
    if name not in (layer.dtype.names or ()):
        raise KeyError(name)
    value = layer[name]
    while isinstance(value, np.ndarray) and value.dtype == object and value.size == 1:
        value = value.item()
    return value


def _layers(mat: dict[str, Any]) -> list[Any]:
    if "layers" not in mat:
        raise ValueError("no 'layers' variable: not a MatConvNet SimpleNN model")
    cells = np.asarray(mat["layers"]).ravel()
    out = []
    for cell in cells:
        layer = cell
        while isinstance(layer, np.ndarray) and layer.dtype == object:
            layer = layer.ravel()[0]
        out.append(np.asarray(layer).ravel()[0] if isinstance(layer, np.ndarray) else layer)
    return out


def read_vgg_m_convs(path: Path | str) -> list[tuple[np.ndarray, np.ndarray]]:
    """[(weight (out, in, h, w), bias (out,))] of the first three conv layers."""
    try:
        from scipy.io import loadmat
    except ImportError as exc:  # pragma: no cover - scipy is a declared dependency
        raise RuntimeError("reading .mat files needs scipy: pip install scipy") from exc
    try:
        mat = loadmat(str(path))
    except (OSError, ValueError, NotImplementedError) as exc:
        raise ValueError(f"{path}: not a readable MATLAB v5 file ({exc})") from exc
    convs = []
    for layer in _layers(mat):
        try:
            kind = _text(_field(layer, "type"))
        except KeyError:
            continue
        if kind != "conv":
            continue
        weights = np.asarray(_field(layer, "weights")).ravel()
        if len(weights) < 2:
            raise ValueError(f"{path}: conv layer {_text(_field(layer, 'name'))} lacks weights")
        filters = np.asarray(weights[0], dtype=np.float32)
        biases = np.asarray(weights[1], dtype=np.float32).ravel()
        if filters.ndim == 3:  # MATLAB drops a trailing singleton axis
            filters = filters[..., None]
        convs.append((np.ascontiguousarray(filters.transpose(3, 2, 0, 1)), biases))
        if len(convs) == 3:
            break
    if len(convs) < 3:
        raise ValueError(f"{path}: found {len(convs)} conv layers, VGG-M needs 3")
    for i, ((weight, bias), shape) in enumerate(zip(convs, VGG_M_SHAPES, strict=True)):
        if weight.shape != shape or bias.shape != (shape[0],):
            raise ValueError(
                f"{path}: conv{i + 1} is {weight.shape} (+{bias.shape} bias), VGG-M's is {shape}"
            )
    return convs


@torch.no_grad()
def load_vgg_m(backbone: Backbone, path: Path | str) -> None:
    """Copy imagenet-vgg-m.mat's conv1-conv3 into ``backbone``."""
    convs = read_vgg_m_convs(path)
    for layer, (weight, bias) in zip(
        (backbone.conv1, backbone.conv2, backbone.conv3), convs, strict=True
    ):
        layer.weight.copy_(torch.from_numpy(weight))
        assert layer.bias is not None  # VGG-M's convs all have biases
        layer.bias.copy_(torch.from_numpy(bias))
