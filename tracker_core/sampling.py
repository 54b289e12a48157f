"""Training-sample generation (thesis 3.5.4, SPEC section 1).

* Transformation-Net batches: grid samples around a reference box, each displaced by a
  random whole number of refinement steps per dimension, so that the labels are known by
  construction; labels are then recomputed by IoU (actions.mt_labels) and samples whose
  label disagrees are redrawn. MT batches hold the 27 composite labels equally often; ST
  batches the 11 ADNet labels equally often (same budget, 81 samples, for a fair
  comparison).
* Confidence-Net samples: py-MDNet's Gaussian and uniform samplers filtered by IoU.

All functions take a ``numpy.random.Generator``; nothing reads a global RNG.
"""

from __future__ import annotations

from functools import partial

import numpy as np

from tracker_core.actions import (
    GROUPS,
    N_COMPOSITE,
    NULL_ACTION,
    SIGMA,
    Mode,
    STAction,
    composite_actions,
    composite_index,
    mt_labels,
    st_labels,
)
from tracker_core.boxes import MIN_SIZE, iou_cxcywh

#: Largest displacement of a grid sample, in refinement steps per dimension (ours).
MAX_GRID_STEPS = 6
# Sub-step jitter so grid samples are not all exactly on the lattice (ours).
_JITTER = 0.3


def gaussian_samples(
    rng: np.random.Generator, box: np.ndarray, n: int, trans: float, scale: float
) -> np.ndarray:
    """py-MDNet's 'gaussian' sampler: (n, 4) cxcywh around ``box``."""
    b = np.asarray(box, dtype=np.float64).reshape(4)
    out = np.tile(b, (n, 1))
    mean_size = b[2:].mean()
    out[:, :2] += trans * mean_size * np.clip(0.5 * rng.standard_normal((n, 2)), -1, 1)
    out[:, 2:] *= scale ** np.clip(0.5 * rng.standard_normal((n, 1)), -1, 1)
    out[:, 2:] = np.maximum(out[:, 2:], MIN_SIZE)
    return out


def uniform_samples(
    rng: np.random.Generator,
    box: np.ndarray,
    n: int,
    trans: float,
    scale: float,
    aspect: float = 1.0,
) -> np.ndarray:
    """py-MDNet's 'uniform' sampler: (n, 4) cxcywh around ``box``; ``aspect`` > 1 also
    scales width and height on their own, each by ``aspect ** U(-1, 1)``."""
    b = np.asarray(box, dtype=np.float64).reshape(4)
    out = np.tile(b, (n, 1))
    mean_size = b[2:].mean()
    out[:, :2] += trans * mean_size * rng.uniform(-1, 1, (n, 2))
    out[:, 2:] *= scale ** rng.uniform(-1, 1, (n, 1))
    if aspect != 1.0:  # no draw otherwise: the other samplers' streams stay as they were
        out[:, 2:] *= aspect ** rng.uniform(-1, 1, (n, 2))
    out[:, 2:] = np.maximum(out[:, 2:], MIN_SIZE)
    return out


def iou_filtered(
    rng: np.random.Generator,
    box: np.ndarray,
    n: int,
    iou_min: float,
    iou_max: float,
    kind: str,
    trans: float,
    scale: float,
    max_rounds: int = 20,
    aspect: float = 1.0,
) -> np.ndarray:
    """Up to ``n`` samples with ``iou_min <= IoU(sample, box) <= iou_max``.

    Draws in rounds of ``2n`` and stops after ``max_rounds``: near the frame's corner cases
    (huge boxes, tight ranges) it may return fewer than ``n`` rather than loop forever.
    """
    sampler = gaussian_samples if kind == "gaussian" else partial(uniform_samples, aspect=aspect)
    ref = np.asarray(box, dtype=np.float64).reshape(1, 4)
    kept: list[np.ndarray] = []
    count = 0
    for _ in range(max_rounds):
        cand = sampler(rng, box, max(2 * n, 16), trans, scale)
        iou = iou_cxcywh(cand, ref)
        good = cand[(iou >= iou_min) & (iou <= iou_max)]
        kept.append(good)
        count += len(good)
        if count >= n:
            break
    allk = np.concatenate(kept) if kept else np.empty((0, 4))
    return allk[:n]


def positive_samples(
    rng: np.random.Generator, box: np.ndarray, n: int, iou_min: float = 0.7
) -> np.ndarray:
    """MDNet positives: gaussian (trans 0.1, scale 1.3), IoU >= ``iou_min``."""
    return iou_filtered(rng, box, n, iou_min, 1.0, "gaussian", 0.1, 1.3)


def negative_samples(
    rng: np.random.Generator,
    box: np.ndarray,
    n: int,
    iou_max: float,
    trans: float = 1.0,
    scale: float = 1.6,
) -> np.ndarray:
    """MDNet negatives: uniform (trans 1, scale 1.6 at the first frame), IoU <= ``iou_max``."""
    return iou_filtered(rng, box, n, 0.0, iou_max, "uniform", trans, scale)


def regression_samples(
    rng: np.random.Generator, box: np.ndarray, n: int, iou_min: float = 0.6
) -> np.ndarray:
    """MDNet's box-regression samples: uniform (trans 0.3, scale 1.6, aspect 1.1),
    IoU >= ``iou_min``."""
    return iou_filtered(rng, box, n, iou_min, 1.0, "uniform", 0.3, 1.6, aspect=1.1)


def grid_samples(
    rng: np.random.Generator,
    reference: np.ndarray,
    composites: np.ndarray,
    sigma: float = SIGMA,
    max_steps: int = MAX_GRID_STEPS,
) -> np.ndarray:
    """One grid sample per requested composite label (N,) -> (N, 4) cxcywh.

    For a label "right" the sample sits k steps *left* of the reference (the action that
    repairs it is "right"), k uniform in [1, max_steps]; a null label means no offset.
    """
    ref = np.asarray(reference, dtype=np.float64).reshape(4)
    acts = composite_actions(composites)
    n = len(acts)
    steps = rng.integers(1, max_steps + 1, size=(n, len(GROUPS))).astype(np.float64)
    steps += rng.uniform(-_JITTER, _JITTER, size=steps.shape)
    # action 0 (left/up/enlarge) repairs a sample displaced in the positive direction.
    sign = np.where(acts == 0, 1.0, np.where(acts == 1, -1.0, 0.0))
    offset = sign * steps
    out = np.tile(ref, (n, 1))
    out[:, 0] += offset[:, 0] * sigma * ref[2]
    out[:, 1] += offset[:, 1] * sigma * ref[3]
    # enlarge repairs a sample that is too small: size / (1 + sigma)^k
    factor = (1.0 + sigma) ** (-offset[:, 2])
    out[:, 2:] = np.maximum(ref[2:] * factor[:, None], MIN_SIZE)
    return out


def first_of_each(classes: np.ndarray, need: np.ndarray) -> np.ndarray:
    """Indices of the first ``need[c]`` entries of each class ``c`` in ``classes``, class by
    class in ascending order, each class's in the order drawn (one pass: no loop over the
    classes, which cost ~0.1 ms a frame in the memory stage)."""
    by_class = np.argsort(classes, kind="stable")
    ordered = classes[by_class]
    rank = np.arange(len(ordered)) - np.searchsorted(ordered, ordered)
    return by_class[rank < need[ordered]]


def transform_batch(
    rng: np.random.Generator,
    reference: np.ndarray,
    n: int,
    mode: Mode,
    sigma: float = SIGMA,
    max_steps: int = MAX_GRID_STEPS,
    max_rounds: int = 8,
) -> tuple[np.ndarray, np.ndarray]:
    """A balanced Transformation-Net batch: (samples (n, 4), labels).

    Labels are (n, 3) per-group actions in MT mode and (n, 1) ADNet actions in ST mode.
    Classes are filled round-robin so every class appears ``n // n_classes`` or one more
    times; a class that cannot be produced (tiny boxes) is topped up by the others.
    """
    n_classes = N_COMPOSITE if mode == "mt" else len(STAction)
    quota = np.full(n_classes, n // n_classes)
    quota[rng.permutation(n_classes)[: n % n_classes]] += 1
    picked_s: list[np.ndarray] = []
    picked_l: list[np.ndarray] = []
    need = quota.copy()
    for _ in range(max_rounds):
        if need.sum() == 0:
            break
        if mode == "mt":
            request = np.repeat(np.arange(N_COMPOSITE), need * 2)
        else:  # ST labels are not known by construction: draw broadly, then sort.
            # one-step ADNet classes come from ~2 % of draws: draw plenty (cheap numpy).
            request = rng.integers(0, N_COMPOSITE, size=max(int(need.sum()) * 40, 512))
            request[:8] = composite_index(np.full((1, 3), NULL_ACTION))[0]
        cand = grid_samples(rng, reference, request, sigma, max_steps)
        if mode == "mt":
            labels = mt_labels(cand, reference, sigma)
            cls = composite_index(labels)
        else:
            labels = st_labels(cand, reference, sigma)[:, None]
            cls = labels[:, 0]
        idx = first_of_each(cls, need)
        picked_s.append(cand[idx])
        picked_l.append(labels[idx])
        need -= np.bincount(cls[idx], minlength=n_classes)
    samples = np.concatenate(picked_s) if picked_s else np.empty((0, 4))
    labels = np.concatenate(picked_l) if picked_l else np.empty((0, 1), dtype=np.int64)
    short = n - len(samples)
    if short > 0 and len(samples) > 0:  # top up from what we have rather than fail
        extra = rng.integers(0, len(samples), size=short)
        samples = np.concatenate([samples, samples[extra]])
        labels = np.concatenate([labels, labels[extra]])
    order = rng.permutation(len(samples))
    return samples[order], labels[order].astype(np.int64)
