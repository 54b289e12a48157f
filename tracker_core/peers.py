"""Single-object trackers behind one small interface, for benchmarking TIMR against peers.

Every peer takes ``H x W x 3`` uint8 **RGB** frames (what :mod:`tracker_core.datasets`
gives) and ``xywh`` boxes in continuous 0-based pixels, and returns a :class:`TrackResult`
per frame. ``initialize`` may be called again at any time (the VOT protocol re-initialises
after a failure): it starts the peer afresh.

Peers (names as :func:`make_peer` knows them):

- ``timr-mt``, ``timr-st``: our tracker (:func:`tracker_core.runner.create_tracker`), MT or
  ST mode. Iterative, and stochastic in its seed (sampling, dropout). Every ``initialize``
  builds a fresh tracker from the same seed (the network's random backbone is cached per
  process, so this is cheap after the first time). ``params`` (a
  :class:`~tracker_core.params.TrackerParams`, mode replaced) runs a variant; default: the
  thesis values.
- ``csrt``, ``kcf``, ``mil``: OpenCV's (``opencv-contrib``) trackers. ``nano``: OpenCV's
  ``TrackerNano`` with the NanoTrack ONNX files from a ``nano_dir`` (not shipped with the
  project). CSRT, KCF and Nano are deterministic: the same frames give the same boxes, so
  the evaluation runs them once (seed 0). MIL is not: its sampler draws from a random
  generator that ``cv2.setRNGSeed`` does not reach (measured: two runs in one process, one
  thread, differ), so it counts as stochastic and is run once per seed, like TIMR, to show
  its spread. ``cv2.setRNGSeed(seed)`` is still set on every ``initialize``. OpenCV wants
  BGR frames and an integer ``Rect``: the box's corners are rounded to whole pixels and
  cut to the frame. When OpenCV reports the target lost (``update`` returns ``ok=False``,
  or raises ``cv2.error`` on a degenerate box) the peer keeps its last box, as TIMR does
  when re-detection fails.

``TrackResult.seconds`` is wall-clock time of the whole ``track`` call (colour conversion
included), measured the same way for every peer.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import cv2
import numpy as np

from tracker_core.actions import Mode
from tracker_core.boxes import Box
from tracker_core.params import TrackerParams
from tracker_core.runner import create_tracker
from tracker_core.tracker import TIMRTracker

logger = logging.getLogger(__name__)

#: The NanoTrack files ``nano_dir`` must hold.
NANO_BACKBONE = "nanotrack_backbone_sim.onnx"
NANO_HEAD = "nanotrack_head_sim.onnx"


@dataclass(frozen=True, slots=True)
class TrackResult:
    """One tracked frame: the box (``(4,)`` float64 xywh) and what the peer can tell."""

    box_xywh: np.ndarray
    iterations: int | None  # refinement iterations (iterative trackers only)
    confidence: float | None  # the tracker's own score, where it has one
    seconds: float  # wall-clock time of the track call


class SingleObjectTracker(Protocol):
    """What the evaluation needs from a tracker."""

    name: str
    iterative: bool  # reports refinement iterations
    stochastic: bool  # results depend on the seed

    def initialize(self, frame: np.ndarray, box_xywh: np.ndarray) -> None: ...

    def track(self, frame: np.ndarray) -> TrackResult: ...


def _xywh(box: Any) -> np.ndarray:
    arr = np.asarray(box, dtype=np.float64).reshape(4)
    if not np.isfinite(arr).all() or arr[2] <= 0 or arr[3] <= 0:
        raise ValueError(f"initial box needs finite values and a positive size, got {arr}")
    return arr


# --------------------------------------------------------------------------- TIMR


class TimrPeer:
    """TIMR (MT or ST mode) as a peer."""

    iterative = True
    stochastic = True

    def __init__(
        self,
        mode: Mode = "mt",
        weights: Path | str | None = None,
        seed: int = 0,
        params: TrackerParams | None = None,
        backbone: str | None = None,
    ) -> None:
        self.mode: Mode = mode
        self.name = f"timr-{mode}"
        self.weights = weights
        self.seed = seed
        self.params = params
        self.backbone = backbone
        self._tracker: TIMRTracker | None = None

    def initialize(self, frame: np.ndarray, box_xywh: np.ndarray) -> None:
        setup = create_tracker(self.mode, self.weights, self.seed, self.params, self.backbone)
        self._tracker = setup.tracker
        self._tracker.initialize(frame, Box.from_xywh(*_xywh(box_xywh)))

    def track(self, frame: np.ndarray) -> TrackResult:
        if self._tracker is None:
            raise RuntimeError(f"{self.name}: call initialize() before track()")
        t0 = time.perf_counter()
        ft = self._tracker.track(frame)
        seconds = time.perf_counter() - t0
        return TrackResult(
            np.asarray(ft.box_xywh(), dtype=np.float64), ft.n_iterations, ft.confidence, seconds
        )


# --------------------------------------------------------------------------- OpenCV


def to_cv_rect(box_xywh: np.ndarray, width: int, height: int) -> tuple[int, int, int, int]:
    """A box as OpenCV's integer ``Rect``: corners rounded, cut to the frame, >= 1 px."""
    x, y, w, h = (float(v) for v in box_xywh)
    x1 = min(max(round(x), 0), width - 1)
    y1 = min(max(round(y), 0), height - 1)
    x2 = min(max(round(x + w), x1 + 1), width)
    y2 = min(max(round(y + h), y1 + 1), height)
    return (x1, y1, x2 - x1, y2 - y1)


class OpenCVPeer:
    """An OpenCV ``cv2.Tracker`` made by ``factory`` (a fresh one on every initialize)."""

    iterative = False

    def __init__(
        self,
        name: str,
        factory: Callable[[], Any],
        seed: int = 0,
        *,
        stochastic: bool = False,
        score: Callable[[Any], float] | None = None,
    ) -> None:
        self.name = name
        self.seed = seed
        self.stochastic = stochastic
        self._factory = factory
        self._score = score
        self._tracker: Any = None
        self._box = np.zeros(4)

    def initialize(self, frame: np.ndarray, box_xywh: np.ndarray) -> None:
        box = _xywh(box_xywh)
        cv2.setRNGSeed(self.seed)
        self._tracker = self._factory()
        h, w = frame.shape[:2]
        self._tracker.init(_bgr(frame), to_cv_rect(box, w, h))
        self._box = box.copy()

    def track(self, frame: np.ndarray) -> TrackResult:
        if self._tracker is None:
            raise RuntimeError(f"{self.name}: call initialize() before track()")
        t0 = time.perf_counter()
        try:
            ok, rect = self._tracker.update(_bgr(frame))
        except cv2.error as exc:
            logger.debug("%s: update failed (%s); keeping the last box", self.name, exc)
            ok, rect = False, None
        if ok and rect is not None and rect[2] > 0 and rect[3] > 0:
            self._box = np.asarray(rect, dtype=np.float64).reshape(4)
        score = self._score(self._tracker) if self._score is not None else None
        seconds = time.perf_counter() - t0
        if score is not None and not math.isfinite(score):
            score = None
        return TrackResult(self._box.copy(), None, score, seconds)


def _bgr(frame: np.ndarray) -> np.ndarray:
    if frame.ndim != 3 or frame.shape[2] != 3:
        raise ValueError(f"expected an H x W x 3 RGB frame, got shape {frame.shape}")
    return cv2.cvtColor(np.ascontiguousarray(frame, dtype=np.uint8), cv2.COLOR_RGB2BGR)


def nano_factory(nano_dir: Path) -> Callable[[], Any]:
    """A factory of ``cv2.TrackerNano`` reading the NanoTrack ONNX files in ``nano_dir``."""
    backbone, head = Path(nano_dir) / NANO_BACKBONE, Path(nano_dir) / NANO_HEAD
    missing = [str(p) for p in (backbone, head) if not p.is_file()]
    if missing:
        raise FileNotFoundError(f"nano: missing NanoTrack file(s): {', '.join(missing)}")

    def make() -> Any:
        params = cv2.TrackerNano_Params()  # type: ignore[attr-defined]  # not in the stubs
        params.backbone = str(backbone)
        params.neckhead = str(head)
        return cv2.TrackerNano.create(params)

    return make


# --------------------------------------------------------------------------- registry


@dataclass(frozen=True, slots=True)
class PeerSpec:
    """What a peer is, known before building one (building TIMR loads a network)."""

    name: str
    iterative: bool
    stochastic: bool
    description: str


PEERS: dict[str, PeerSpec] = {
    spec.name: spec
    for spec in (
        PeerSpec("timr-mt", True, True, "TIMR, multiple refinements (ours)"),
        PeerSpec("timr-st", True, True, "TIMR network, single refinement (ADNet-style)"),
        PeerSpec("csrt", False, False, "OpenCV CSRT"),
        PeerSpec("kcf", False, False, "OpenCV KCF"),
        PeerSpec("mil", False, True, "OpenCV MIL (not reproducible: run per seed)"),
        PeerSpec("nano", False, False, "OpenCV NanoTrack (needs --nano-dir)"),
    )
}


def peer_spec(name: str) -> PeerSpec:
    """The spec of a known peer; ValueError naming the known ones otherwise."""
    try:
        return PEERS[name]
    except KeyError:
        known = ", ".join(PEERS)
        raise ValueError(f"unknown tracker {name!r}; known trackers: {known}") from None


def make_peer(
    name: str,
    *,
    seed: int = 0,
    weights: Path | None = None,
    nano_dir: Path | None = None,
    timr_params: TrackerParams | None = None,
    backbone: str | None = None,
) -> SingleObjectTracker:
    """A fresh peer by name (see :data:`PEERS`); ``weights``, ``timr_params`` and ``backbone``
    are for TIMR, ``nano_dir`` for ``nano``."""
    peer_spec(name)
    if name == "timr-mt":
        return TimrPeer("mt", weights, seed, timr_params, backbone)
    if name == "timr-st":
        return TimrPeer("st", weights, seed, timr_params, backbone)
    if name == "csrt":
        return OpenCVPeer(name, cv2.TrackerCSRT.create, seed)
    if name == "kcf":
        return OpenCVPeer(name, cv2.TrackerKCF.create, seed)
    if name == "mil":
        return OpenCVPeer(name, cv2.TrackerMIL.create, seed, stochastic=True)
    # nano
    if nano_dir is None:
        raise ValueError(f"nano needs the folder holding {NANO_BACKBONE} and {NANO_HEAD}")
    return OpenCVPeer(
        name, nano_factory(nano_dir), seed, score=lambda t: float(t.getTrackingScore())
    )
