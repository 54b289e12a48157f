"""TIMR as a VOT toolkit tracker: a TraX server (``pip install vot-trax``).

    python -m tracker_core.integrations.vot [--mode mt|st] [--weights FILE|random]
        [--seed S] [--backbone NAME] [--set KEY=VALUE ...] [--threads N]

The VOT toolkit (``vot evaluate``) starts this process and talks TraX to it over its
standard input and output (or the socket in ``$TRAX_SOCKET``). The ``trackers.ini``
stanza in the workspace (see the README, "VOT toolkit"):

    [TIMR_MT]
    label = TIMR-MT
    protocol = trax
    command = /path/to/venv/bin/python -m tracker_core.integrations.vot --mode mt --seed 0

Regions come in as rectangles or polygons (a polygon is replaced by its axis-aligned
bounding box, as ``timr eval`` reads VOT ground truth) in VOT's 0-based pixels; frames as
image paths (what the toolkit sends) or in-memory RGB arrays. Every ``initialize``, the
first and each re-initialisation after a failure, starts a fresh tracker from the same
seed and weights (:func:`tracker_core.runner.create_tracker`, as ``timr eval --protocol
vot`` does), so a run is reproducible. Each reply is a rectangle with the tracker's
``confidence`` and refinement ``iterations`` as properties; the session's metadata names
the mode, seed, weights and backbone. ``--backbone`` and ``--set`` (a
:class:`~tracker_core.params.TrackerParams` field; default: the thesis values) are those of
``timr track``/``eval``.

Standard output is the protocol channel: everything Python would print goes to standard
error instead.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from trax import TraxStatus
from trax.image import Image as TraxImage
from trax.region import Rectangle, Region
from trax.server import Server

from tracker_core.boxes import Box
from tracker_core.datasets import SequenceError, read_image
from tracker_core.params import TrackerParams, add_variant_arguments, with_overrides
from tracker_core.runner import create_tracker
from tracker_core.tracker import TIMRTracker


class VOTError(RuntimeError):
    """A request this server cannot answer (the toolkit shows the message)."""


def region_to_xywh(region: Any) -> np.ndarray:
    """A TraX rectangle, or a polygon's axis-aligned bounding box, as 0-based ``xywh``."""
    if region.type == Region.RECTANGLE:
        box = np.array(region.bounds(), dtype=np.float64)
    elif region.type == Region.POLYGON:
        points = np.array([region[i] for i in range(region.size())], dtype=np.float64)
        (x1, y1), (x2, y2) = points.min(axis=0), points.max(axis=0)
        box = np.array([x1, y1, x2 - x1, y2 - y1])
    else:
        raise VOTError(f"region type {region.type!r} not supported: give a rectangle or polygon")
    if not np.isfinite(box).all() or box[2] <= 0 or box[3] <= 0:
        raise VOTError(f"the initial region needs a positive size, got x,y,w,h {box.tolist()}")
    return box


def read_frame(images: dict[str, Any]) -> np.ndarray:
    """The ``color`` channel of a request as ``H x W x 3`` uint8 RGB."""
    image = images.get("color")
    if image is None:
        raise VOTError(f"no color image in the request (channels: {sorted(images)})")
    if image.type() == TraxImage.PATH:
        try:
            return read_image(Path(image.path()))
        except SequenceError as exc:
            raise VOTError(str(exc)) from None
    if image.type() == TraxImage.MEMORY:
        array = np.asarray(image.array())
        if array.ndim == 3 and array.shape[2] == 1:
            array = np.repeat(array, 3, axis=2)
        if array.ndim != 3 or array.shape[2] != 3:
            raise VOTError(f"unsupported in-memory image of shape {array.shape}")
        if array.dtype == np.uint16:
            array = (array >> 8).astype(np.uint8)
        return np.ascontiguousarray(array, dtype=np.uint8)
    raise VOTError(f"image type {image.type()!r} not supported: send paths or memory images")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m tracker_core.integrations.vot",
        description="TIMR as a TraX server for the VOT toolkit.",
    )
    parser.add_argument("--mode", choices=("mt", "st"), default="mt")
    parser.add_argument(
        "--weights",
        default=None,
        help="checkpoint (.pt), or 'random'; default: the shipped model",
    )
    parser.add_argument("--seed", type=int, default=0)
    add_variant_arguments(parser)
    return parser


class Session:
    """The tracker side of one TraX session: (re)initialise, track, reply."""

    def __init__(
        self, weights: str | None, seed: int, params: TrackerParams, backbone: str | None
    ) -> None:
        self.weights = weights
        self.seed = seed
        self.params = params
        self.backbone = backbone
        self.tracker: TIMRTracker | None = None
        self.initializations = 0

    def initialize(self, frame: np.ndarray, region: Any) -> tuple[np.ndarray, dict[str, str]]:
        box = region_to_xywh(region)
        setup = create_tracker(
            self.params.mode, self.weights, self.seed, self.params, self.backbone
        )
        self.tracker = setup.tracker
        ft = self.tracker.initialize(frame, Box.from_xywh(*box))
        self.initializations += 1
        return np.asarray(ft.box_xywh()), {"confidence": f"{ft.confidence:.6f}"}

    def track(self, frame: np.ndarray) -> tuple[np.ndarray, dict[str, str]]:
        if self.tracker is None:
            raise VOTError("a frame came before the tracker was initialised")
        ft = self.tracker.track(frame)
        properties = {"confidence": f"{ft.confidence:.6f}", "iterations": str(ft.n_iterations)}
        return np.asarray(ft.box_xywh()), properties


def _single_object(objects: list[Any] | None) -> Any:
    if not objects:
        raise VOTError("initialisation without a region")
    if len(objects) > 1:
        raise VOTError(f"TIMR tracks one object; the request holds {len(objects)}")
    return objects[0][0]


def serve(options: argparse.Namespace, params: TrackerParams) -> int:
    session = Session(options.weights, options.seed, params, options.backbone)
    metadata = {
        "mode": options.mode,
        "seed": str(options.seed),
        "weights": options.weights or "default",
        "backbone": options.backbone or "",
    }
    with Server(
        [Region.RECTANGLE, Region.POLYGON],
        [TraxImage.PATH, TraxImage.MEMORY],
        tracker_name=f"TIMR-{options.mode.upper()}",
        tracker_description="TIMR: Tracking by Iterative Multi-Refinements",
        tracker_family="TIMR",
        metadata=metadata,
    ) as server:
        while True:
            request = server.wait()
            if request.type == TraxStatus.QUIT:
                break
            frame = read_frame(request.image)
            if request.type == TraxStatus.INITIALIZE or request.objects:
                box, properties = session.initialize(frame, _single_object(request.objects))
            else:
                box, properties = session.track(frame)
            server.status([(Rectangle.create(*(float(v) for v in box)), properties)])
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    options = parser.parse_args(argv)
    try:
        params = with_overrides(TrackerParams(mode=options.mode), options.set)
    except ValueError as exc:
        parser.error(str(exc))
    if options.threads is not None:
        if options.threads < 1:
            parser.error("--threads must be at least 1")
        torch.set_num_threads(options.threads)
    protocol_out = sys.stdout
    sys.stdout = sys.stderr  # a stray print must not land in the protocol channel
    try:
        return serve(options, params)
    finally:
        sys.stdout = protocol_out


if __name__ == "__main__":
    sys.exit(main())
