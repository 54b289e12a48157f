"""Ground truth that users bring with a video: parsed, checked, stored beside it.

Formats (by ``format``, else by file name):

- ``otb``: OTB ``groundtruth_rect*.txt``, **1-based** ``x,y,w,h`` per frame (commas, tabs
  or spaces);
- ``got10k`` (also VOT): ``groundtruth.txt`` and any other ``.txt``, **0-based**, a box
  ``x,y,w,h`` or a polygon ``x1,y1,...,x4,y4`` (its bounding box) per frame; ``nan`` rows
  for frames without a box;
- ``csv``: our export ``frame,x,y,w,h[,source,run]`` (a header row, only frames with a box);
- ``json``: our export ``{"track": [{"frame", "box": [x, y, w, h]}, ...]}`` (or a bare
  list of such entries).

The line formats need exactly one row per frame of the video. Every box needs ``w, h >
0`` and finite values; at least one frame must have a box. Anything else is a 422 that
says what and where, and changes nothing. Stored as ``groundtruth.txt`` (0-based, ``nan``
rows) in the video's folder, which the debugger reads (:func:`app.debugger.model
.load_groundtruth`) and runs are scored against (:func:`run_scores`, the core's metrics).
"""

from __future__ import annotations

import csv
import io
import json
import logging
import math
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from app.errors import ApiError
from tracker_core.datasets import SequenceError, read_boxes
from tracker_core.metrics import score_sequence

log = logging.getLogger(__name__)
GROUNDTRUTH_FILE = "groundtruth.txt"  # beside a library video: 0-based x,y,w,h per frame
GtFormat = Literal["otb", "got10k", "csv", "json"]
FORMATS: tuple[GtFormat, ...] = ("otb", "got10k", "csv", "json")
MAX_BYTES = 16 * 1024 * 1024
#: Zip members taken as ground truth rather than frames.
PENDING_PREFIX = "groundtruth.upload."  # + format: kept in the folder until the video is ready


def format_of(filename: str) -> GtFormat | None:
    """The format a file name implies (None: not a ground-truth file name)."""
    name = filename.replace("\\", "/").rsplit("/", 1)[-1].lower()
    if name.startswith("groundtruth_rect") and name.endswith(".txt"):
        return "otb"
    if name.endswith(".txt") and name.startswith("groundtruth"):
        return "got10k"
    if name.endswith(".csv"):
        return "csv"
    if name.endswith(".json"):
        return "json"
    return None


def _text(data: bytes) -> str:
    if len(data) > MAX_BYTES:
        raise ApiError(413, f"the ground truth file is over {MAX_BYTES} bytes")
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError:
        raise ApiError(422, "the ground truth file is not UTF-8 text") from None


def _lines_format(data: bytes, fmt: GtFormat) -> np.ndarray:
    text = _text(data)
    fd, name = tempfile.mkstemp(suffix=".txt")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
        try:
            return read_boxes(name, one_based=fmt == "otb", allow_polygon=fmt == "got10k")
        except SequenceError as exc:
            raise ApiError(422, f"ground truth {str(exc).replace(name + ':', 'line ')}") from None
    finally:
        Path(name).unlink(missing_ok=True)


def _entries(pairs: list[tuple[object, object]], n_frames: int | None) -> np.ndarray:
    """(frame, box) pairs -> dense rows (NaN where absent)."""
    frames: dict[int, list[float]] = {}
    for number, (frame, box) in enumerate(pairs, start=1):
        try:
            index = int(str(frame))
            values = [float(v) for v in box]  # type: ignore[attr-defined]
        except (TypeError, ValueError):
            raise ApiError(422, f"ground truth entry {number}: not a frame and a box") from None
        if len(values) != 4:
            raise ApiError(422, f"ground truth entry {number}: a box has 4 values")
        if index < 0 or (n_frames is not None and index >= n_frames):
            raise ApiError(422, f"ground truth entry {number}: frame {index} is not in the video")
        if index in frames:
            raise ApiError(422, f"ground truth entry {number}: frame {index} given twice")
        frames[index] = values
    n = n_frames if n_frames is not None else (max(frames) + 1 if frames else 0)
    out = np.full((n, 4), np.nan)
    for index, values in frames.items():
        out[index] = values
    return out


def _csv(data: bytes, n_frames: int | None) -> np.ndarray:
    rows = list(csv.reader(io.StringIO(_text(data))))
    rows = [r for r in rows if any(cell.strip() for cell in r)]
    if rows and rows[0] and rows[0][0].strip().lower() == "frame":
        rows = rows[1:]
    pairs: list[tuple[object, object]] = []
    for r in rows:
        if len(r) < 5:
            raise ApiError(422, f"ground truth CSV row {r!r}: expected frame,x,y,w,h")
        pairs.append((r[0].strip(), r[1:5]))
    return _entries(pairs, n_frames)


def _json(data: bytes, n_frames: int | None) -> np.ndarray:
    try:
        body = json.loads(_text(data))
    except ValueError as exc:
        raise ApiError(422, f"ground truth JSON: {exc}") from None
    entries = body.get("track") if isinstance(body, dict) else body
    if not isinstance(entries, list):
        raise ApiError(422, 'ground truth JSON: expected {"track": [{"frame", "box"}, ...]}')
    pairs: list[tuple[object, object]] = []
    for e in entries:
        if not isinstance(e, dict) or "frame" not in e or "box" not in e:
            raise ApiError(422, 'ground truth JSON: every entry needs "frame" and "box"')
        pairs.append((e["frame"], e["box"]))
    return _entries(pairs, n_frames)


def parse(data: bytes, fmt: GtFormat, n_frames: int | None) -> np.ndarray:
    """``(n_frames, 4)`` 0-based xywh (NaN rows: no box); 422 for anything wrong.
    ``n_frames`` None: every check but the frame count (before the video is decoded)."""
    if fmt in ("otb", "got10k"):
        boxes = _lines_format(data, fmt)
        if n_frames is not None and len(boxes) != n_frames:
            raise ApiError(
                422,
                f"ground truth has {len(boxes)} rows, the video {n_frames} frames "
                "(one row per frame; nan for a frame without a box)",
            )
    elif fmt == "csv":
        boxes = _csv(data, n_frames)
    else:
        boxes = _json(data, n_frames)
    finite = np.isfinite(boxes).all(axis=1)
    if not finite.any():
        raise ApiError(422, "ground truth has no box")
    partial = ~finite & ~np.isnan(boxes).all(axis=1)
    if partial.any():
        raise ApiError(422, f"ground truth frame {int(np.argmax(partial))}: not a full box")
    bad = finite & ~((boxes[:, 2] > 0) & (boxes[:, 3] > 0))
    if bad.any():
        i = int(np.argmax(bad))
        raise ApiError(
            422, f"ground truth frame {i}: w and h must be > 0, got {boxes[i, 2]}, {boxes[i, 3]}"
        )
    return boxes


def resolve_format(filename: str, given: str | None) -> GtFormat:
    if given is not None:
        if given not in FORMATS:
            raise ApiError(422, f"format must be one of {', '.join(FORMATS)}")
        return given  # type: ignore[return-value]
    fmt = format_of(filename) or ("got10k" if filename.lower().endswith(".txt") else None)
    if fmt is None:
        raise ApiError(
            422,
            "cannot tell the ground truth format from the file name: name it "
            "groundtruth_rect.txt (OTB), groundtruth.txt (GOT-10k/VOT), .csv or .json, "
            "or pass format=",
        )
    return fmt


def keep_pending(folder: Path, data: bytes, fmt: GtFormat) -> None:
    """Keep an upload's ground truth until its video is decoded (then :func:`apply_pending`)."""
    (folder / f"{PENDING_PREFIX}{fmt}").write_bytes(data)


def apply_pending(folder: Path, n_frames: int) -> None:
    """The ground truth kept with an upload, checked against the frame count and stored;
    422 when it does not fit (the caller fails the video)."""
    for fmt in FORMATS:
        path = folder / f"{PENDING_PREFIX}{fmt}"
        if path.is_file():
            boxes = parse(path.read_bytes(), fmt, n_frames)
            save_groundtruth(folder, boxes)
            path.unlink()


def load_groundtruth(video_dir: Path, n_frames: int) -> np.ndarray | None:
    """``(n_frames, 4)`` 0-based xywh from ``groundtruth.txt`` beside the video (NaN rows
    where absent), or None when the video has none. Lines: ``x,y,w,h`` (commas, tabs or
    spaces); ``nan`` or a short file for frames without a box."""
    path = video_dir / GROUNDTRUTH_FILE
    if not path.is_file():
        return None
    out = np.full((n_frames, 4), np.nan)
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        log.warning("%s: unreadable ground truth (%s)", path, exc)
        return None
    for i, line in enumerate(lines[:n_frames]):
        parts = line.replace(",", " ").replace("\t", " ").split()
        if len(parts) != 4:
            continue
        try:
            out[i] = [float(p) for p in parts]
        except ValueError:
            continue
    return out if np.isfinite(out).all(axis=1).any() else None


def save_groundtruth(video_dir: Path, boxes_xywh: np.ndarray) -> Path:
    """Write ``groundtruth.txt`` (0-based ``x,y,w,h`` per frame) beside a library video."""
    path = video_dir / GROUNDTRUTH_FILE
    np.savetxt(path, np.asarray(boxes_xywh, dtype=np.float64).reshape(-1, 4), delimiter=",")
    return path


def store(folder: Path, boxes: np.ndarray) -> None:
    save_groundtruth(folder, boxes)


def load(folder: Path, n_frames: int) -> np.ndarray | None:
    return load_groundtruth(folder, n_frames)


def has(folder: Path) -> bool:
    return (folder / GROUNDTRUTH_FILE).is_file()


@dataclass(frozen=True)
class RunScores:
    """A run against the video's ground truth, on the frames both have (got10k/OTB
    one-pass conventions, :func:`tracker_core.metrics.score_sequence`)."""

    auc: float
    prec20: float
    norm_prec20: float
    frames_scored: int


def run_scores(traced: dict[int, tuple[float, ...]], gt: np.ndarray) -> RunScores | None:
    """Scores of a run's boxes (``{frame: [x, y, w, h]}``) on the frames that also have a
    ground-truth box; None when there are none."""
    frames = sorted(i for i in traced if 0 <= i < len(gt) and np.isfinite(gt[i]).all())
    if not frames:
        return None
    pred = np.array([traced[i] for i in frames], dtype=np.float64).reshape(-1, 4)
    s = score_sequence(pred, gt[frames])
    values = (s.auc, s.prec20, s.norm_prec20)
    if not all(math.isfinite(v) for v in values):
        return None
    return RunScores(s.auc, s.prec20, s.norm_prec20, s.n_valid)
