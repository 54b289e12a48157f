"""TIMR as a GOT-10k toolkit tracker (``pip install got10k``).

    from got10k.experiments import ExperimentGOT10k, ExperimentOTB
    from tracker_core.integrations.got10k import TIMR

    ExperimentOTB("data/OTB", version=2015).run(TIMR(mode="mt"))
    ExperimentGOT10k("data/GOT-10k", subset="val").run(TIMR(mode="mt", one_based=False))

The toolkit's contract: ``init(image, box)`` on the first frame, then ``update(image) ->
box`` per frame, with PIL images and ``x, y, w, h`` boxes in the dataset's own coordinates;
the toolkit writes the result files (``results/<experiment>/<name>/<sequence>.txt``) and the
report. ``one_based`` says which coordinates those are: ``True`` (the default) for OTB,
UAV123, TC-128 and LaSOT, whose files count pixels from 1 (MATLAB heritage), ``False`` for
GOT-10k (0-based). They are converted to TIMR's 0-based pixels on the way in and back on
the way out, exactly as ``timr eval`` reads the same files, so both give the same boxes
(``tests/tracker_core/test_integrations_got10k.py`` checks it).

``weights`` (a checkpoint, ``"random"``, or ``None`` for the shipped model), ``seed``,
``params`` (a :class:`~tracker_core.params.TrackerParams` variant) and ``backbone`` (the
trunk under ``weights="random"``, as ``timr track --backbone``) go to
:func:`tracker_core.runner.create_tracker`; every ``init`` starts a fresh tracker from
that seed, so a run is reproducible and ``is_deterministic`` is true (the GOT-10k
experiment then runs each sequence once instead of three times). For the spread over
seeds, run several seeds under different ``name``\\ s.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from got10k.trackers import Tracker
from PIL import Image

from tracker_core.actions import Mode
from tracker_core.boxes import Box
from tracker_core.integrations import shift_box
from tracker_core.params import TrackerParams
from tracker_core.runner import create_tracker
from tracker_core.tracker import TIMRTracker


def as_rgb_array(image: Any) -> np.ndarray:
    """A PIL image (any mode) or an ``H x W x 3`` array as ``uint8`` RGB."""
    if isinstance(image, Image.Image):
        if image.mode != "RGB":
            image = image.convert("RGB")
        return np.asarray(image, dtype=np.uint8)
    array = np.asarray(image)
    if array.ndim != 3 or array.shape[2] != 3 or array.dtype != np.uint8:
        raise ValueError(f"expected a PIL image or an H x W x 3 uint8 array, got {array.shape}")
    return array


class TIMR(Tracker):  # got10k ships no types: Tracker is Any here
    """TIMR behind the GOT-10k toolkit's ``Tracker`` interface."""

    def __init__(
        self,
        mode: Mode = "mt",
        weights: Path | str | None = None,
        seed: int = 0,
        *,
        one_based: bool = True,
        params: TrackerParams | None = None,
        backbone: str | None = None,
        name: str | None = None,
    ) -> None:
        if mode not in ("mt", "st"):
            raise ValueError(f"mode must be 'mt' or 'st', got {mode!r}")
        super().__init__(name=name or f"timr-{mode}", is_deterministic=True)
        self.mode: Mode = mode
        self.weights = weights
        self.seed = seed
        self.params = params
        self.backbone = backbone
        self.one_based = one_based
        self._tracker: TIMRTracker | None = None
        self.weights_used: str | None = None  # what create_tracker loaded ("default", a path)

    def init(self, image: Any, box: Any) -> None:
        xywh = shift_box(box, -1 if self.one_based else 0)
        if not np.isfinite(xywh).all() or xywh[2] <= 0 or xywh[3] <= 0:
            raise ValueError(f"initial box needs finite values and a positive size, got {box}")
        setup = create_tracker(self.mode, self.weights, self.seed, self.params, self.backbone)
        self._tracker = setup.tracker
        self.weights_used = setup.weights
        self._tracker.initialize(as_rgb_array(image), Box.from_xywh(*xywh))

    def update(self, image: Any) -> np.ndarray:
        if self._tracker is None:
            raise RuntimeError(f"{self.name}: init() must come before update()")
        ft = self._tracker.track(as_rgb_array(image))
        box = np.asarray(ft.box_xywh(), dtype=np.float64)
        if self.one_based:
            box[:2] += 1.0
        return box
