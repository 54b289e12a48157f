"""Helpers for the web app tests: small synthetic videos, fast tracker settings, clients."""

from __future__ import annotations

import io
import json
import threading
import time
import zipfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import uvicorn
from fastapi.testclient import TestClient

from app.main import create_app
from app.settings import Settings, free_port  # noqa: F401  (the app tests import it from here)
from tests.clips import FAST  # noqa: F401  (the app tests import it from here)
from tracker_core.synthetic import SyntheticConfig, make_sequence, write_video

WIDTH, HEIGHT = 160, 120


def synthetic(n_frames: int, seed: int = 1):
    return make_sequence(
        SyntheticConfig(
            width=WIDTH,
            height=HEIGHT,
            n_frames=n_frames,
            seed=seed,
            target_size=(30.0, 50.0),
            camera_pan=2.0,
            occlusion=False,
        )
    )


def video_bytes(tmp: Path, n_frames: int, seed: int = 1) -> tuple[bytes, list[float]]:
    """An mp4 of a synthetic sequence and its first ground-truth box."""
    seq = synthetic(n_frames, seed)
    path = tmp / f"synthetic_{n_frames}_{seed}.mp4"
    write_video(seq.frames, path, fps=25.0)
    return path.read_bytes(), [float(v) for v in seq.groundtruth[0]]


def images_zip(
    n_frames: int, names: Callable[[int], str] = lambda i: f"img/{i + 1:04d}.png"
) -> bytes:
    seq = synthetic(n_frames)
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for i, frame in enumerate(seq.frames):
            ok, png = cv2.imencode(".png", cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
            assert ok
            zf.writestr(names(i), png.tobytes())
    return buf.getvalue()


def app_settings(data_dir: Path, **overrides: Any) -> Settings:
    base = Settings(
        data_dir=data_dir,
        tracker_params=FAST,
        torch_threads=1,
        seed_demo=False,
        heartbeat_seconds=1.0,
        shutdown_grace_seconds=30.0,
        viser_port=0,  # no debugger unless a test asks for one (its own port)
    )
    return replace(base, **overrides)


@contextmanager
def running_app(data_dir: Path, **overrides: Any) -> Iterator[TestClient]:
    with TestClient(create_app(app_settings(data_dir, **overrides))) as client:
        yield client


def upload(
    client: TestClient, data: bytes, filename: str = "clip.mp4", wait: bool = True, **fields: str
):
    """POST /api/videos; by default ``?wait=true`` (answered once the video is ready)."""
    params = {"wait": "true"} if wait else {}
    return client.post("/api/videos", files={"file": (filename, data)}, data=fields, params=params)


def wait_for(client: TestClient, run_id: str, statuses: set[str], timeout: float = 60.0) -> dict:
    deadline = time.monotonic() + timeout
    while True:
        run = client.get(f"/api/runs/{run_id}").json()
        if run["status"] in statuses:
            return run
        if time.monotonic() > deadline:
            raise AssertionError(f"run {run_id} still {run['status']} after {timeout}s")
        time.sleep(0.05)


def wait_idle(client: TestClient, video_id: str, timeout: float = 300.0) -> dict:
    """The video's segments once no re-track is queued or running (generous: a loaded machine)."""
    deadline = time.monotonic() + timeout
    while True:
        body = client.get(f"/api/videos/{video_id}/segments").json()
        if not body["busy"]:
            return body
        assert time.monotonic() < deadline, body
        time.sleep(0.05)


def wait_for_frames(client: TestClient, run_id: str, n: int, timeout: float = 60.0) -> dict:
    deadline = time.monotonic() + timeout
    while True:
        run = client.get(f"/api/runs/{run_id}").json()
        if run["frames_done"] >= n or run["status"] not in ("queued", "running"):
            return run
        if time.monotonic() > deadline:
            raise AssertionError(f"run {run_id} did only {run['frames_done']} frames")
        time.sleep(0.02)


def finished_run(http: Any, video: bytes, box: list[float], max_frames: int) -> tuple[str, str]:
    """Upload ``video`` and track ``box`` for ``max_frames`` over a live server's HTTP client
    (httpx); -> (video id, run id) once the run has ended."""
    video_id = http.post("/api/videos?wait=true", files={"file": ("clip.mp4", video)}).json()["id"]
    run = http.post(
        "/api/runs", json={"video_id": video_id, "box": box, "max_frames": max_frames}
    ).json()
    deadline = time.monotonic() + 120
    while http.get(f"/api/runs/{run['id']}").json()["status"] in ("queued", "running"):
        assert time.monotonic() < deadline, "the run did not finish"
        time.sleep(0.1)
    return video_id, run["id"]


def parse_sse(lines: Iterator[str]) -> list[dict[str, Any]]:
    """SSE lines -> [{"id": int, "event": str, "data": dict}] (comments and retry skipped)."""
    events, current = [], {}
    for line in lines:
        if line == "":
            if "event" in current:
                events.append(current)
            current = {}
        elif line.startswith(":") or line.startswith("retry:"):
            continue
        else:
            key, _, value = line.partition(": ")
            current[key] = (
                int(value) if key == "id" else json.loads(value) if key == "data" else value
            )
    if "event" in current:
        events.append(current)
    return events


def read_events(client: TestClient, run_id: str, **headers: str) -> list[dict[str, Any]]:
    with client.stream("GET", f"/api/runs/{run_id}/events", headers=headers) as resp:
        assert resp.status_code == 200, resp.read()
        assert resp.headers["content-type"].startswith("text/event-stream")
        return parse_sse(resp.iter_lines())


def frame_array(n: int) -> np.ndarray:
    return synthetic(n).frames


@contextmanager
def chromium_page(url: str, width: int = 1280, height: int = 800) -> Iterator[Any]:
    """Debian's headless Chromium (``tests/browser.py``) on ``url`` in a ``width`` x
    ``height`` viewport: the playwright page, closed with its browser on exit."""
    from playwright import sync_api

    from tests.browser import CHROMIUM, FLAGS

    with sync_api.sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=str(CHROMIUM), args=FLAGS)
        context = browser.new_context(viewport={"width": width, "height": height})
        try:
            page = context.new_page()
            page.goto(url)
            yield page
        finally:
            context.close()
            browser.close()


@contextmanager
def serve(settings: Settings, app: Any = None) -> Iterator[str]:
    """A real uvicorn server on a free loopback port (a thread) for ``app`` (default: a
    new one over ``settings``); -> its base URL."""
    from app.server import WS_OPTIONS

    config = uvicorn.Config(
        app if app is not None else create_app(settings),
        host="127.0.0.1",
        port=0,
        log_level="warning",
        lifespan="on",
        **WS_OPTIONS,  # type: ignore[arg-type]
    )
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not server.started:
        assert thread.is_alive() and time.monotonic() < deadline, "uvicorn did not start"
        time.sleep(0.02)
    port = server.servers[0].sockets[0].getsockname()[1]
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        thread.join(60)
