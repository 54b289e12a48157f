"""Per-process state of the annotation workflow (kept by :class:`app.deps.Services`)."""

from __future__ import annotations

import json
import logging
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass

from app.annotation.merge import PassBox
from app.storage import DataDir

log = logging.getLogger(__name__)


def _xywh(cxcywh: list[float]) -> tuple[float, float, float, float]:
    cx, cy, w, h = (float(v) for v in cxcywh)
    return (cx - w / 2, cy - h / 2, w, h)


@dataclass(frozen=True, slots=True)
class _Parsed:
    inode: int
    offset: int  # bytes of the trace parsed so far (complete lines)
    boxes: dict[int, PassBox]


class AnnotationManager:
    """Per-process helpers: per-video locks and a cache of parsed pass traces."""

    def __init__(self) -> None:
        self._locks: dict[str, threading.RLock] = {}
        self._guard = threading.Lock()
        self._cache: dict[str, _Parsed] = {}

    @contextmanager
    def editing(self, video_id: str) -> Iterator[None]:
        with self._guard:
            lock = self._locks.setdefault(video_id, threading.RLock())
        with lock:
            yield

    def passes(self, data: DataDir, run_id: str | None) -> dict[int, PassBox]:
        """Frame -> box of a run's trace. Traces only grow while a run is live (a resume
        swaps in a new file), so the cache keeps where it stopped reading and parses only
        the complete lines appended since: a poll of a live track costs the new frames,
        not the whole trace."""
        if run_id is None:
            return {}
        path = data.trace_path(run_id)
        try:
            st = path.stat()
        except FileNotFoundError:
            return {}
        with self._guard:
            hit = self._cache.get(run_id)
        if hit is not None and hit.inode == st.st_ino and hit.offset == st.st_size:
            return dict(hit.boxes)
        if hit is None or hit.inode != st.st_ino or st.st_size < hit.offset:
            hit = _Parsed(st.st_ino, 0, {})
        try:
            with path.open("rb") as fh:
                if fh.seek(hit.offset) != hit.offset:
                    return dict(hit.boxes)
                chunk = fh.read(max(0, st.st_size - hit.offset))
        except FileNotFoundError:
            return {}
        cut = chunk.rfind(b"\n") + 1  # a live writer may be mid-line
        boxes = dict(hit.boxes)
        for line in chunk[:cut].splitlines():
            if not line.strip():
                continue
            try:
                d = json.loads(line)
            except json.JSONDecodeError:
                log.warning("%s: unreadable line after %d frames", path, len(boxes))
                break
            if "header" in d:
                continue
            cx, cy, w, h = (float(v) for v in d["box"])
            tracked = d.get("tracked_box")
            boxes[int(d["index"])] = PassBox(
                (cx - w / 2, cy - h / 2, w, h),  # as FrameTrace.box_xywh
                float(d["confidence"]),
                bool(d["failed"]),
                # a recheck that moved the box jumped to a searched place, as re-detection
                d.get("redetection") is not None or (d.get("recheck") or {}).get("chosen", -1) >= 0,
                None if tracked is None else _xywh(tracked),
            )
        with self._guard:
            self._cache[run_id] = _Parsed(st.st_ino, hit.offset + cut, boxes)
        return dict(boxes)

    def forget(self, run_id: str) -> None:
        with self._guard:
            self._cache.pop(run_id, None)
