"""Bounding-box regression (tracker_core.regression): targets, the ridge fit, clipping."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from tracker_core import regression, sampling
from tracker_core.boxes import iou_cxcywh


def test_offsets_and_apply_offsets_are_inverse():
    rng = np.random.default_rng(0)
    boxes = np.column_stack([rng.uniform(50, 400, (20, 2)), rng.uniform(10, 90, (20, 2))])
    target = np.array([200.0, 150.0, 40.0, 70.0])
    deltas = regression.offsets(boxes, target)
    np.testing.assert_allclose(regression.apply_offsets(boxes, deltas), np.tile(target, (20, 1)))
    # hand-computed: a box 10 px left of the target, twice as wide, as tall
    d = regression.offsets(np.array([[190.0, 150.0, 80.0, 70.0]]), target)[0]
    np.testing.assert_allclose(d, [10 / 80, 0.0, np.log(0.5), 0.0])


@pytest.mark.parametrize("n", [300, 40])  # primal (D < N) and dual (D > N) forms
def test_fit_recovers_a_linear_map(n):
    gen = torch.Generator().manual_seed(0)
    x = torch.randn(n, 8, 3, 3, generator=gen)  # D = 72
    w = torch.randn(72, 4, generator=gen) * 0.01
    y = (x.reshape(n, -1) @ w + torch.tensor([0.05, -0.02, 0.1, 0.0])).numpy()
    reg = regression.fit(x, y, alpha=1e-6, max_offset=10.0)
    boxes = np.tile([100.0, 100.0, 50.0, 50.0], (n, 1))
    expected = regression.apply_offsets(boxes, y)
    np.testing.assert_allclose(reg.predict(x, boxes), expected, atol=1e-3)


def test_primal_and_dual_forms_agree():
    gen = torch.Generator().manual_seed(1)
    x = torch.randn(60, 70, generator=gen)
    y = torch.randn(60, 4, generator=gen).numpy()
    dual = regression.fit(x, y, alpha=5.0, max_offset=1.0)  # D 70 > N 60
    primal = regression.fit(x[:, :50], y, alpha=5.0, max_offset=1.0)  # D 50 < N 60
    assert dual.weights.shape == (70, 4) and primal.weights.shape == (50, 4)
    # the same problem in both forms: pad the primal one's features with zero columns
    padded = regression.fit(torch.cat([x[:, :50], torch.zeros(60, 20)], 1), y, 5.0, 1.0)
    torch.testing.assert_close(padded.weights[:50], primal.weights, atol=1e-5, rtol=1e-4)


def test_predicted_offsets_are_clipped():
    x = torch.ones(10, 4)
    x[::2] = -1
    y = np.tile([[3.0, -3.0, 3.0, -3.0]], (10, 1))
    y[::2] *= -1
    reg = regression.fit(x, y, alpha=1e-6, max_offset=0.5)
    out = reg.predict(torch.ones(1, 4) * 10, np.array([[100.0, 100.0, 20.0, 20.0]]))[0]
    np.testing.assert_allclose(out, [110.0, 90.0, 20 * np.exp(0.5), 20 * np.exp(-0.5)])
    with pytest.raises(ValueError, match="2 samples"):
        regression.fit(x[:1], y[:1], 1.0, 0.5)


def test_regression_samples_overlap_and_change_the_aspect_ratio():
    rng = np.random.default_rng(0)
    box = np.array([100.0, 100.0, 40.0, 80.0])
    s = sampling.regression_samples(rng, box, 500)
    assert len(s) == 500 and (iou_cxcywh(s, box[None]) >= 0.6).all()
    aspect = s[:, 2] / s[:, 3]
    assert aspect.min() < 0.5 * 0.95 and aspect.max() > 0.5 * 1.05
