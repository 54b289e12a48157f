"""Bounding-box regression on the trunk's cell features (ours, issue 12 round 6; MDNet's).

The refinement groups move a box in steps of 3 % and scale it uniformly, so a box keeps
the first frame's aspect ratio for the whole sequence and lands on the step lattice.
MDNet fits a ridge regression from a box's conv3 features to the offsets of the target
(its centre shift in box sizes and the log ratios of width and height) on samples around
the first frame's box, and applies it to the frame's result. Here the features are the
box's ``C x 3 x 3`` cells of the frame's dense maps, the same cells the heads read.

:func:`fit` solves the ridge problem in the primal (``D x D``) or the dual (``N x N``)
form, whichever is smaller; both give the same weights.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch


def offsets(boxes: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(N, 4) regression targets of cxcywh ``boxes`` towards ``target``: (dx / w, dy / h,
    log(W / w), log(H / h))."""
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    t = np.asarray(target, dtype=np.float64).reshape(4)
    return np.column_stack(
        [
            (t[0] - b[:, 0]) / b[:, 2],
            (t[1] - b[:, 1]) / b[:, 3],
            np.log(t[2] / b[:, 2]),
            np.log(t[3] / b[:, 3]),
        ]
    )


def apply_offsets(boxes: np.ndarray, deltas: np.ndarray) -> np.ndarray:
    """Inverse of :func:`offsets`: the (N, 4) cxcywh boxes ``deltas`` lead to."""
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    d = np.asarray(deltas, dtype=np.float64).reshape(-1, 4)
    return np.column_stack(
        [
            b[:, 0] + d[:, 0] * b[:, 2],
            b[:, 1] + d[:, 1] * b[:, 3],
            b[:, 2] * np.exp(d[:, 2]),
            b[:, 3] * np.exp(d[:, 3]),
        ]
    )


@dataclass(frozen=True, slots=True)
class BoxRegressor:
    """Linear map from flattened cell features to box offsets."""

    weights: torch.Tensor  # (D, 4) float32
    bias: torch.Tensor  # (4,) float32
    max_offset: float  # predicted offsets are clipped to +- this (per component)

    def predict(self, features: torch.Tensor, boxes: np.ndarray) -> np.ndarray:
        """The regressed cxcywh boxes for ``boxes`` with (N, C, 3, 3) ``features``."""
        x = features.reshape(len(features), -1).float()
        deltas = (x @ self.weights + self.bias).double().numpy()
        return apply_offsets(boxes, np.clip(deltas, -self.max_offset, self.max_offset))


def fit(
    features: torch.Tensor, targets: np.ndarray, alpha: float, max_offset: float
) -> BoxRegressor:
    """Ridge regression (L2 weight ``alpha``, unpenalised bias) of (N, 4) ``targets``
    (see :func:`offsets`) on (N, ...) ``features``."""
    if len(features) < 2:
        raise ValueError("box regression needs at least 2 samples")
    x = features.reshape(len(features), -1).double()
    y = torch.from_numpy(np.asarray(targets, dtype=np.float64)).reshape(-1, 4)
    x_mean, y_mean = x.mean(dim=0), y.mean(dim=0)
    xc, yc = x - x_mean, y - y_mean
    n, d = xc.shape
    if d <= n:  # (X'X + aI) W = X'Y
        gram = xc.T @ xc
        gram.diagonal().add_(alpha)
        w = torch.linalg.solve(gram, xc.T @ yc)
    else:  # W = X' (XX' + aI)^-1 Y
        gram = xc @ xc.T
        gram.diagonal().add_(alpha)
        w = xc.T @ torch.linalg.solve(gram, yc)
    bias = y_mean - x_mean @ w
    return BoxRegressor(weights=w.float(), bias=bias.float(), max_offset=max_offset)
