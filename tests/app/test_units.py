"""Pieces of the app on their own: names, zip checks, events, the frame cache, security."""

from __future__ import annotations

import asyncio
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from app.db import RunRecord, VideoRecord
from app.events import EventLog, frame_events, history, stream, terminal_event
from app.media import FrameServer, _unsafe_name, display_name, open_video_checked
from app.security import _hostname
from app.settings import auto_torch_threads
from app.storage import DataDir, check_id, new_id
from tests.app.helpers import app_settings
from tracker_core.trace import FrameTrace, RedetectionTrace, Timings

RUN = RunRecord(
    id="0123456789abcdef",
    video_id="fedcba9876543210",
    status="running",
    mode="mt",
    seed=0,
    weights="default",
    start_frame=2,
    box=(1.0, 2.0, 3.0, 4.0),
    frames_total=4,
    frames_done=0,
    last_frame=None,
    fps=None,
    error=None,
    parent_id=None,
    resumed_at=(),
    created_at=0.0,
    started_at=None,
    finished_at=None,
)


def _frame(index: int, failed: bool = False) -> FrameTrace:
    red = None
    if failed:
        red = RedetectionTrace(np.zeros((3, 4)), np.array([0.1, 0.3, 0.2], np.float32), 1, 1.0)
    return FrameTrace(
        index=index,
        start_box=np.array([10.0, 10.0, 4.0, 4.0]),
        iterations=(),
        box=np.array([10.0, 10.0, 4.0, 4.0]),
        confidence=0.2 if failed else 0.9,
        failed=failed,
        redetection=red,
        timings=Timings(total=0.1),
    )


@pytest.mark.parametrize(
    ("name", "unsafe"),
    [
        ("img/0001.png", False),
        ("a.png", False),
        ("../a.png", True),
        ("img/../../a.png", True),
        ("/etc/a.png", True),
        ("C:/a.png", True),
        ("img\\a.png", True),
        ("a\x00.png", True),
        ("", True),
    ],
)
def test_unsafe_zip_names(name, unsafe):
    assert _unsafe_name(name) is unsafe


def test_display_names_are_plain():
    assert display_name("C:\\videos\\clip.mp4", "x") == "clip.mp4"
    assert display_name("../../a\x07b.mp4", "x") == "ab.mp4"
    assert display_name("", "fallback") == "fallback"
    assert len(display_name("a" * 500, "x")) == 120


def test_ids():
    assert check_id(new_id())
    for bad in ("short", "UPPERCASE1234567", "../../etc/passwd", "a" * 33):
        with pytest.raises(ValueError):
            check_id(bad)
    with pytest.raises(ValueError):
        DataDir(Path("/tmp")).video_dir("../x")


def test_frame_events_and_terminal():
    events = frame_events(_frame(3, failed=True), RUN)
    kinds = [k for k, _ in events]
    assert kinds == ["frame", "failure"]
    frame = events[0][1]
    assert frame["box"] == [8.0, 8.0, 4.0, 4.0] and frame["redetection"] is True
    assert frame["frames_done"] == 2 and frame["progress"] == 0.5
    assert events[1][1]["candidates"] == 3 and events[1][1]["best_score"] == pytest.approx(0.3)
    assert terminal_event(RUN) is None
    assert terminal_event(replace(RUN, status="failed", error="boom"))[1]["detail"] == "boom"


def test_history_ids_and_stream_resume():
    done = replace(RUN, status="done", fps=5.0, frames_done=2)
    log = history([_frame(2), _frame(3)], done)
    assert [e.id for e in log.events] == [1, 2, 3] and log.closed
    assert log.events[-1].encode().startswith(b"id: 3\nevent: done\ndata: {")

    async def collect(after: int) -> list[bytes]:
        return [chunk async for chunk in stream(log, after, heartbeat=0.01)]

    tail = asyncio.run(collect(1))
    assert tail[0].startswith(b"retry:") and [c[:5] for c in tail[1:]] == [b"id: 2", b"id: 3"]


def test_live_log_wakes_subscribers():
    async def scenario() -> list[bytes]:
        log = EventLog()
        chunks: list[bytes] = []

        async def reader() -> None:
            async for chunk in stream(log, 0, heartbeat=0.05):
                chunks.append(chunk)

        task = asyncio.create_task(reader())
        await asyncio.sleep(0.12)  # a keep-alive or two while idle
        log.extend(frame_events(_frame(2), RUN))
        log.extend([("done", {"status": "done"})])
        log.extend([("frame", {})])  # ignored: the log is closed
        await asyncio.wait_for(task, 2)
        return chunks

    chunks = asyncio.run(scenario())
    assert b": keep-alive\n\n" in chunks
    assert [c.split(b"\n")[1] for c in chunks if c.startswith(b"id:")] == [
        b"event: frame",
        b"event: done",
    ]


def test_frame_server_reads_ahead_while_playing(tmp_path, media):
    path = tmp_path / "clip.mp4"
    path.write_bytes(media["v12"])
    settings = app_settings(tmp_path, frame_readahead=4)
    seq = open_video_checked(path, settings)
    video = VideoRecord(
        "0123456789abcdef", "clip", "video", "clip.mp4", 12, 25.0, 160, 120, 0, 1, None, 0.0
    )
    frames = FrameServer(DataDir(tmp_path), settings)
    frames.adopt(video.id, seq)
    assert frames.jpeg(video, 5)[:2] == b"\xff\xd8"
    time.sleep(0.2)
    assert (video.id, 6) not in frames._jpegs  # a jump reads nothing ahead
    frames.jpeg(video, 6)
    deadline = time.monotonic() + 10
    while not all((video.id, i) in frames._jpegs for i in range(7, 11)):
        assert time.monotonic() < deadline, sorted(frames._jpegs)
        time.sleep(0.02)
    assert (video.id, 11) not in frames._jpegs
    frames.forget(video.id)
    assert not frames._jpegs
    frames.close()


def test_hostnames_and_threads():
    assert _hostname("127.0.0.1:8000") == "127.0.0.1"
    assert _hostname("[::1]:8000") == "::1"
    assert _hostname("LocalHost") == "localhost"
    assert auto_torch_threads(1, cpus=2) == 1
    assert auto_torch_threads(1, cpus=16) == 15 and auto_torch_threads(4, cpus=16) == 3
