"""Running a tracker over a sequence: the glue between datasets, models and the trace."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from tracker_core import actions as act
from tracker_core.actions import Mode
from tracker_core.boxes import Box
from tracker_core.datasets import Sequence
from tracker_core.models import load_network
from tracker_core.network import Checkpoint
from tracker_core.params import TrackerParams
from tracker_core.trace import FrameTrace, TraceHeader
from tracker_core.tracker import TIMRTracker


@dataclass(frozen=True, slots=True)
class TrackerSetup:
    tracker: TIMRTracker
    checkpoint: Checkpoint
    weights: str  # path, or "default"


def create_tracker(
    mode: Mode = "mt",
    weights: Path | str | None = None,
    seed: int = 0,
    params: TrackerParams | None = None,
    backbone: str | None = None,
) -> TrackerSetup:
    """A fresh tracker; ``weights=None`` uses the shipped/default model (see models.py)."""
    net, ckpt = load_network(weights, mode, backbone)
    params = dataclasses.replace(params, mode=mode) if params else TrackerParams(mode=mode)
    return TrackerSetup(
        TIMRTracker(net, params, seed), ckpt, "default" if weights is None else str(weights)
    )


def trace_header(
    setup: TrackerSetup, source: str = "", start_frame: int = 0, threads: int | None = None
) -> TraceHeader:
    """The run's header; ``threads`` defaults to torch's current thread count."""
    t = setup.tracker
    return TraceHeader(
        mode=t.params.mode,
        action_names=act.action_names(t.params.mode),
        group_names=act.GROUP_NAMES if t.params.mode == "mt" else ("action",),
        params=dataclasses.asdict(t.params),
        model={
            "config": dataclasses.asdict(setup.checkpoint.config),
            "meta": setup.checkpoint.meta,
            "weights": setup.weights,
        },
        seed=t.seed,
        source=source,
        start_frame=start_frame,
        threads=torch.get_num_threads() if threads is None else threads,
    )


def track_sequence(
    tracker: TIMRTracker,
    sequence: Sequence,
    box: Box,
    start_frame: int = 0,
    max_frames: int | None = None,
) -> Iterator[FrameTrace]:
    """Initialise on ``start_frame`` with ``box`` and yield one trace per frame from there."""
    if not 0 <= start_frame < len(sequence):
        raise ValueError(
            f"start frame {start_frame} is outside the sequence (0..{len(sequence) - 1})"
        )
    end = len(sequence) if max_frames is None else min(len(sequence), start_frame + max_frames)
    for index, frame in sequence.iter_frames(start_frame):
        if index >= end:
            break
        if index == start_frame:
            yield tracker.initialize(frame, box, index)
        else:
            yield tracker.track(frame, index)


def boxes_xywh(frames: list[FrameTrace]) -> np.ndarray:
    """(N, 4) xywh of the final boxes of a run."""
    return np.array([f.box_xywh() for f in frames], dtype=np.float64).reshape(-1, 4)
