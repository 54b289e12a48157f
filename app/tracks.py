"""A video's annotation track: user keyframes merged with tracked boxes, and its exports.

A video in the segment workflow (``/api/videos/{id}/keyframes``) gets its track from
:mod:`app.annotation` (forward and backward passes merged per segment, or interpolated).
Otherwise the older rule applies, per frame: a user keyframe
(``POST /api/videos/{id}/annotations`` or a correction) wins; otherwise the box of the
most recently *created* run that traced that frame (a run covers the frames its trace
holds, so a cancelled or still running run counts for the frames it reached); otherwise
the frame has no box. A correction creates a run from the corrected frame on, so it takes
over from there, while earlier frames keep the earlier run's boxes.

Formats (boxes are the core's continuous 0-based pixels unless said otherwise):

- ``otb``: one line per video frame, ``x,y,w,h`` **1-based** (OTB's MATLAB heritage, as
  written by :func:`tracker_core.datasets.write_otb_boxes`); ``nan,nan,nan,nan`` where a
  frame has no box.
- ``got10k``: one line per frame, ``x,y,w,h`` 0-based, comma-separated; ``nan`` rows too.
- ``csv``: header ``frame,x,y,w,h,source,run``, one row per frame that has a box
  (0-based); ``source`` is where the box came from: ``user`` (a keyframe), ``forward`` /
  ``backward`` (one tracker pass, its id in ``run``), ``merged`` (the forward and backward
  passes cross-faded) or ``interpolated``; ``run`` is empty when no single run made it.
- ``json``: ``{"video_id", "frames", "width", "height", "track": [{"frame", "box",
  "source", "run"}]}`` for the frames that have a box (``run`` null as above).
"""

from __future__ import annotations

import csv
import io
import json
import logging
import os
import tempfile
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from app.db import AnnotationRecord, RunRecord, VideoRecord
from app.storage import DataDir
from tracker_core.datasets import write_otb_boxes
from tracker_core.trace import FrameTrace, TraceHeader, iter_trace

log = logging.getLogger(__name__)

TrackFormat = Literal["otb", "got10k", "csv", "json"]
XYWH = tuple[float, float, float, float]

MEDIA_TYPES: dict[str, str] = {
    "otb": "text/plain; charset=utf-8",
    "got10k": "text/plain; charset=utf-8",
    "csv": "text/csv; charset=utf-8",
    "json": "application/json",
}
SUFFIXES = {"otb": "otb.txt", "got10k": "got10k.txt", "csv": "csv", "json": "json"}


@dataclass(frozen=True, slots=True)
class TrackEntry:
    frame: int
    box: XYWH
    source: str  # user | forward | backward | merged | interpolated
    run: str | None = None  # the run a forward/backward box came from


def read_run_trace(path: Path) -> tuple[TraceHeader | None, list[FrameTrace]]:
    """Header and frames of a run's trace, as far as it can be read: (None, []) when there
    is none; a trace cut short (a crash mid-write) or damaged ends where it stops parsing."""
    header: TraceHeader | None = None
    frames: list[FrameTrace] = []
    try:
        for item in iter_trace(path):
            if isinstance(item, TraceHeader):
                header = item
            else:
                frames.append(item)
    except FileNotFoundError:
        pass
    except (ValueError, KeyError, TypeError) as exc:
        log.warning("%s: unreadable after %d frames (%s)", path, len(frames), exc)
    return header, frames


def traced_boxes(trace: Path) -> dict[int, XYWH]:
    """Frame index -> final xywh box of every frame a trace holds (none if it is missing)."""
    return {f.index: f.box_xywh() for f in read_run_trace(trace)[1]}


def merge_track(
    video: VideoRecord,
    annotations: Iterable[AnnotationRecord],
    runs: Iterable[RunRecord],
    data: DataDir,
    directions: Mapping[str, str] | None = None,
) -> list[TrackEntry]:
    """The merged track (see the module doc), one entry per frame that has a box.
    ``directions``: run id -> ``forward``/``backward`` (the source label; default forward)."""
    track: dict[int, TrackEntry] = {}
    directions = directions or {}
    for run in sorted(runs, key=lambda r: (r.created_at, r.id)):
        source = directions.get(run.id, "forward")
        for frame, box in traced_boxes(data.trace_path(run.id)).items():
            if 0 <= frame < video.frames:
                track[frame] = TrackEntry(frame, box, source, run.id)
    for ann in annotations:
        if 0 <= ann.frame < video.frames:
            track[ann.frame] = TrackEntry(ann.frame, ann.box, "user")
    return [track[f] for f in sorted(track)]


def dense(track: list[TrackEntry], n_frames: int) -> np.ndarray:
    """(n_frames, 4) xywh with NaN rows where there is no box."""
    out = np.full((n_frames, 4), np.nan, dtype=np.float64)
    for entry in track:
        out[entry.frame] = entry.box
    return out


def otb_text(boxes_xywh: np.ndarray | list[list[float]], tmp: Path) -> bytes:
    """0-based xywh rows as OTB text, via the core's writer (it writes files; ``tmp`` is a
    folder for that file)."""
    fd, name = tempfile.mkstemp(dir=tmp, suffix=".txt")
    os.close(fd)
    try:
        write_otb_boxes(name, np.asarray(boxes_xywh, dtype=np.float64).reshape(-1, 4))
        return Path(name).read_bytes()
    finally:
        Path(name).unlink(missing_ok=True)


def export(track: list[TrackEntry], video: VideoRecord, fmt: TrackFormat, tmp: Path) -> bytes:
    """The track as a file in ``fmt`` (``tmp``: a folder for the OTB writer's file)."""
    if fmt == "otb":
        return otb_text(dense(track, video.frames), tmp)
    if fmt == "got10k":
        lines = []
        for row in dense(track, video.frames):
            if np.isnan(row).any():
                lines.append("nan,nan,nan,nan")
            else:
                lines.append(",".join(repr(float(v)) for v in row))
        return "".join(line + "\n" for line in lines).encode()
    if fmt == "csv":
        buf = io.StringIO()
        writer = csv.writer(buf, lineterminator="\n")
        writer.writerow(["frame", "x", "y", "w", "h", "source", "run"])
        for e in track:
            writer.writerow([e.frame, *(repr(float(v)) for v in e.box), e.source, e.run or ""])
        return buf.getvalue().encode()
    body = {
        "video_id": video.id,
        "frames": video.frames,
        "width": video.width,
        "height": video.height,
        "box_format": "xywh, 0-based continuous pixels",
        "track": [
            {"frame": e.frame, "box": list(e.box), "source": e.source, "run": e.run} for e in track
        ],
    }
    return json.dumps(body, allow_nan=False).encode()
