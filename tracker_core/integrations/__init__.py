"""TIMR inside the evaluation toolkits researchers already use.

- :mod:`tracker_core.integrations.got10k`: a ``got10k.trackers.Tracker`` subclass for the
  GOT-10k toolkit's experiments (``ExperimentOTB``, ``ExperimentGOT10k``, ...).
- :mod:`tracker_core.integrations.vot`: a TraX server for the VOT toolkit
  (``python -m tracker_core.integrations.vot``, through the ``vot-trax`` package).

Each module imports its toolkit only itself, so the rest of the core never needs them.
Both build the tracker with :func:`tracker_core.runner.create_tracker` (the same call as
``timr track`` and ``timr eval``) and pass the seed and the weights through; every
(re)initialisation starts a fresh tracker from the same seed, as ``timr eval`` does.
"""

from __future__ import annotations

from decimal import Decimal

import numpy as np


def shift_box(box_xywh: object, delta: int) -> np.ndarray:
    """``x, y`` moved by ``delta`` pixels (1-based <-> 0-based), computed in decimal from
    each value's shortest repr, as the dataset readers do, so that a box read from a text
    file by the toolkit lands on exactly the float ``timr eval`` reads from it."""
    box = np.asarray(box_xywh, dtype=np.float64).reshape(4).copy()
    if delta:
        for i in (0, 1):
            box[i] = float(Decimal(repr(float(box[i]))) + delta)
    return box
