"""Live run events, delivered as Server-Sent Events.

A run's events are a pure function of its trace and its final state:
:func:`frame_events` turns each :class:`~tracker_core.trace.FrameTrace` into a ``frame``
event (plus ``update`` after an online update and ``failure`` when the frame stayed below
the confidence threshold after re-detection), and :func:`terminal_event` closes the stream
(``done``, ``error``, ``cancelled`` or ``interrupted``). Event ids are positions in that
list (1, 2, ...), so the history a late subscriber gets, whether kept in memory while the
run is live or rebuilt from the trace file afterwards, has the same ids, and a client
resumes with ``Last-Event-ID``.

Worker threads publish through :meth:`EventHub.publish`, which hops onto the event loop
with ``loop.call_soon_threadsafe``; subscribers are async generators on the loop.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
from collections import OrderedDict
from collections.abc import AsyncIterator, Iterable
from dataclasses import dataclass
from typing import Any

from app.db import RunRecord
from tracker_core.trace import FrameTrace

TERMINAL = frozenset({"done", "error", "cancelled", "interrupted"})


@dataclass(frozen=True, slots=True)
class Event:
    id: int
    type: str
    data: dict[str, Any]

    def encode(self) -> bytes:
        payload = json.dumps(self.data, separators=(",", ":"), allow_nan=False)
        return f"id: {self.id}\nevent: {self.type}\ndata: {payload}\n\n".encode()


def _num(value: float) -> float | None:
    """JSON has no NaN: a non-finite number travels as null."""
    return value if value == value and abs(value) != float("inf") else None


def frame_events(ft: FrameTrace, run: RunRecord) -> list[tuple[str, dict[str, Any]]]:
    """The (type, data) events one traced frame makes."""
    done = abs(ft.index - run.start_frame) + 1  # backward runs count down
    out: list[tuple[str, dict[str, Any]]] = [
        (
            "frame",
            {
                "index": ft.index,
                "box": [_num(v) for v in ft.box_xywh()],
                "confidence": _num(ft.confidence),
                "iterations": ft.n_iterations,
                "redetection": ft.redetection is not None,
                "recheck_moved": ft.recheck is not None and ft.recheck.chosen >= 0,
                "failed": ft.failed,
                "seconds": _num(ft.timings.total),
                "frames_done": done,
                "progress": min(1.0, done / max(1, run.frames_total)),
            },
        )
    ]
    if ft.update is not None:
        u = ft.update
        out.append(
            (
                "update",
                {
                    "index": ft.index,
                    "reason": u.reason,
                    "memory": u.memory,
                    "memory_frames": u.memory_frames,
                    "positives": u.positives,
                    "negatives": u.negatives,
                    "transform_loss": _num(u.transform_losses[-1]) if u.transform_losses else None,
                    "confidence_loss": _num(u.confidence_losses[-1])
                    if u.confidence_losses
                    else None,
                    "seconds": _num(u.seconds),
                    "lag_frames": u.lag_frames,  # trained on frame index - lag_frames's memory
                },
            )
        )
    if ft.failed:
        red = ft.redetection
        out.append(
            (
                "failure",
                {
                    "index": ft.index,
                    "confidence": _num(ft.confidence),
                    "candidates": 0 if red is None else len(red.scores),
                    "best_score": None
                    if red is None or len(red.scores) == 0
                    else _num(float(red.scores.max())),
                },
            )
        )
    return out


def terminal_event(run: RunRecord) -> tuple[str, dict[str, Any]] | None:
    """The event that ends a finished run's stream (None while it is queued or running)."""
    base = {"status": run.status, "frames_done": run.frames_done}
    if run.status == "done":
        return "done", {**base, "fps": run.fps}
    if run.status == "failed":
        return "error", {**base, "detail": run.error or "the run failed"}
    if run.status in ("cancelled", "interrupted"):
        return run.status, base
    return None


class EventLog:
    """One run's events. Appended on the event loop only; read by any number of streams."""

    def __init__(self) -> None:
        self.events: list[Event] = []
        self.closed = False
        self._changed = asyncio.Event()

    def extend(self, items: Iterable[tuple[str, dict[str, Any]]]) -> None:
        for kind, data in items:
            if self.closed:
                return
            self.events.append(Event(len(self.events) + 1, kind, data))
            if kind in TERMINAL:
                self.closed = True
        self._changed.set()
        self._changed = asyncio.Event()

    async def wait(self, seen: int, timeout: float, stop: asyncio.Event | None = None) -> None:
        """Until there are more than ``seen`` events, the log closes, ``stop`` is set, or
        ``timeout``."""
        if len(self.events) > seen or self.closed:
            return
        waits = [asyncio.ensure_future(self._changed.wait())]
        if stop is not None:
            waits.append(asyncio.ensure_future(stop.wait()))
        try:
            await asyncio.wait(waits, timeout=timeout, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for w in waits:
                w.cancel()


def history(frames: Iterable[FrameTrace], run: RunRecord) -> EventLog:
    """A run's events rebuilt from its trace (and its terminal state, if it has one)."""
    log = EventLog()
    for ft in frames:
        log.extend(frame_events(ft, run))
    end = terminal_event(run)
    if end is not None:
        log.extend([end])
    return log


class EventHub:
    """The live logs of queued and running runs, keyed by run id, and the complete logs of
    the most recently watched finished runs (so replays do not re-read their traces).

    Logs are only touched on the event loop; other threads go through :meth:`publish`.
    """

    def __init__(self, keep_finished: int = 8) -> None:
        self._logs: dict[str, EventLog] = {}
        self._finished: OrderedDict[str, EventLog] = OrderedDict()
        self._keep = keep_finished
        self._loop: asyncio.AbstractEventLoop | None = None
        self.stopping = asyncio.Event()  # set at shutdown; replaced at each start-up

    def bind(self, loop: asyncio.AbstractEventLoop) -> None:
        """Attach to the server's event loop (at start-up, on that loop)."""
        self._loop = loop
        self.stopping = asyncio.Event()

    def end_streams(self) -> None:
        """From any thread: make every open event stream return (server shutdown: open
        streams would otherwise hold the server up until its graceful timeout)."""
        loop = self._loop
        if loop is not None and not loop.is_closed():
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(self.stopping.set)

    def get(self, run_id: str) -> EventLog | None:
        """The run's live log, or its complete log if it finished recently."""
        log = self._logs.get(run_id)
        if log is None:
            log = self._finished.get(run_id)
            if log is not None:
                self._finished.move_to_end(run_id)
        return log

    def keep(self, run_id: str, log: EventLog) -> None:
        """Remember a finished run's complete log (one rebuilt from its trace)."""
        if log.closed and run_id not in self._logs:
            self._finished[run_id] = log
            while len(self._finished) > self._keep:
                self._finished.popitem(last=False)

    def open(self, run_id: str, log: EventLog | None = None) -> None:
        """Start a live log (when a run is queued or resumed)."""
        self._finished.pop(run_id, None)
        self._logs[run_id] = log or EventLog()

    def publish(self, run_id: str, items: list[tuple[str, dict[str, Any]]]) -> None:
        """From any thread: append events; a terminal one also retires the live log."""
        loop = self._loop
        if loop is None or loop.is_closed():
            return
        # RuntimeError: the loop shut down between the check and the call.
        with contextlib.suppress(RuntimeError):
            loop.call_soon_threadsafe(self._append, run_id, items)

    def retire(self, run_id: str) -> None:
        """From any thread: forget a deleted run (its open streams get ``cancelled``)."""
        loop = self._loop
        if loop is not None and not loop.is_closed():
            with contextlib.suppress(RuntimeError):
                loop.call_soon_threadsafe(self._retire, run_id)

    def _retire(self, run_id: str) -> None:
        log = self._logs.pop(run_id, None)
        if log is not None:
            log.extend([("cancelled", {"status": "deleted"})])
        self._finished.pop(run_id, None)

    def _append(self, run_id: str, items: list[tuple[str, dict[str, Any]]]) -> None:
        log = self._logs.get(run_id)
        if log is None:
            return
        log.extend(items)
        if log.closed:
            # Streams hold their own reference; later subscribers get the kept copy.
            del self._logs[run_id]
            self.keep(run_id, log)


async def stream(
    log: EventLog, after: int, heartbeat: float, stop: asyncio.Event | None = None
) -> AsyncIterator[bytes]:
    """SSE bytes: every event with id > ``after``, then live ones until the log closes (or
    ``stop`` is set: the client reconnects later with ``Last-Event-ID``)."""
    yield b"retry: 2000\n\n"
    seen = max(0, after)
    while True:
        while seen < len(log.events):
            event = log.events[seen]
            seen += 1
            yield event.encode()
        if log.closed or (stop is not None and stop.is_set()):
            return
        before = len(log.events)
        await log.wait(seen, heartbeat, stop)
        if len(log.events) == before and not log.closed:
            yield b": keep-alive\n\n"
