"""Per-process state of the annotation workflow (kept by :class:`app.deps.Services`)."""

from __future__ import annotations

import threading
from collections.abc import Iterator
from contextlib import contextmanager

from app.annotation.merge import PassBox
from app.storage import DataDir
from app.tracks import read_run_trace


class AnnotationManager:
    """Per-process helpers: per-video locks and a cache of parsed pass traces."""

    def __init__(self) -> None:
        self._locks: dict[str, threading.RLock] = {}
        self._guard = threading.Lock()
        self._cache: dict[str, tuple[tuple[int, int], dict[int, PassBox]]] = {}

    @contextmanager
    def editing(self, video_id: str) -> Iterator[None]:
        with self._guard:
            lock = self._locks.setdefault(video_id, threading.RLock())
        with lock:
            yield

    def passes(self, data: DataDir, run_id: str | None) -> dict[int, PassBox]:
        """Frame -> box of a run's trace (cached by the trace file's size and mtime)."""
        if run_id is None:
            return {}
        path = data.trace_path(run_id)
        try:
            st = path.stat()
        except FileNotFoundError:
            return {}
        key = (st.st_size, st.st_mtime_ns)
        with self._guard:
            hit = self._cache.get(run_id)
        if hit is not None and hit[0] == key:
            return hit[1]
        _, frames = read_run_trace(path)
        out = {
            f.index: PassBox(
                f.box_xywh(), float(f.confidence), bool(f.failed), f.redetection is not None
            )
            for f in frames
        }
        with self._guard:
            self._cache[run_id] = (key, out)
        return out

    def forget(self, run_id: str) -> None:
        with self._guard:
            self._cache.pop(run_id, None)
