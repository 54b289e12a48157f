"""Uploads answered at once and processed in the background (app.ingest): the states a
client sees, 409 on a video that is not ready, failures with their reason, deletion while
processing, and a server restart in the middle of processing."""

from __future__ import annotations

import io
import threading
import time
import zipfile
from pathlib import Path

import pytest

import app.ingest
from app.media import read_fraction
from tests.app.helpers import images_zip, running_app, upload


@pytest.fixture
def gate(monkeypatch):
    """Hold the background worker before it decodes, until the test opens the gate."""
    opened = threading.Event()
    real = app.ingest.process_pending

    def held(*args, **kwargs):
        assert opened.wait(60), "the test never let processing go on"
        return real(*args, **kwargs)

    monkeypatch.setattr(app.ingest, "process_pending", held)
    return opened


def wait_state(client, video_id: str, state: str, timeout: float = 60.0) -> dict:
    deadline = time.monotonic() + timeout
    while True:
        video = client.get(f"/api/videos/{video_id}").json()
        if video["state"] == state:
            return video
        assert time.monotonic() < deadline, f"still {video['state']}, not {state}"
        time.sleep(0.05)


def test_upload_answers_processing_then_ready(tmp_path, media, gate):
    with running_app(tmp_path) as client:
        t0 = time.perf_counter()
        r = upload(client, media["v12"], wait=False)
        answered = time.perf_counter() - t0
        assert r.status_code == 201, r.text
        video = r.json()
        assert video["state"] == "processing" and video["frames"] == 0
        assert answered < 10  # it did not wait for the (held) decoding
        listed = client.get("/api/videos").json()
        assert [(v["id"], v["state"]) for v in listed] == [(video["id"], "processing")]
        run = {"video_id": video["id"], "box": media["box12"], "max_frames": 2}
        refused = client.post("/api/runs", json=run)
        assert refused.status_code == 409 and "being processed" in refused.json()["detail"]
        assert client.get(f"/api/videos/{video['id']}/frames/0.jpg").status_code == 409
        gate.set()
        ready = wait_state(client, video["id"], "ready")
        assert (ready["frames"], ready["width"], ready["height"]) == (12, 160, 120)
        assert ready["error"] is None and ready["fps"] == pytest.approx(25.0)
        assert client.get(f"/api/videos/{video['id']}/frames/11.jpg").status_code == 200
        started = client.post("/api/runs", json=run)
        assert started.status_code == 201, started.text


def test_a_zip_that_fails_while_processing_says_why(tmp_path):
    names = lambda i: f"img/{i + 1:04d}.png"  # noqa: E731
    good = images_zip(3, names)
    # The listing is fine (checked at once); the third image is garbage (found decoding).
    buf = io.BytesIO()
    with zipfile.ZipFile(io.BytesIO(good)) as src, zipfile.ZipFile(buf, "w") as dst:
        for info in src.infolist():
            data = src.read(info)
            dst.writestr(info.filename, data if info.filename != names(2) else b"not a png")
    with running_app(tmp_path) as client:
        r = upload(client, buf.getvalue(), filename="frames.zip", wait=False)
        assert r.status_code == 201 and r.json()["state"] == "processing"
        failed = wait_state(client, r.json()["id"], "failed")
        assert "not a readable image" in failed["error"]
        assert not (tmp_path / "videos" / failed["id"]).exists()  # its files are gone
        run = {"video_id": failed["id"], "box": [1, 1, 5, 5]}
        assert client.post("/api/runs", json=run).status_code == 409
        assert client.delete(f"/api/videos/{failed['id']}").status_code == 204
        # ?wait=true keeps the all-at-once contract: the error status, nothing kept.
        r = upload(client, buf.getvalue(), filename="frames.zip", wait=True)
        assert r.status_code == 422 and "not a readable image" in r.json()["detail"]
        assert client.get("/api/videos").json() == []


def test_cheap_checks_still_refuse_at_once(tmp_path):
    with running_app(tmp_path) as client:
        r = upload(client, b"certainly not a video", filename="x.mp4", wait=False)
        assert r.status_code == 422
        assert client.get("/api/videos").json() == []


def test_delete_while_processing(tmp_path, media, gate):
    with running_app(tmp_path) as client:
        video = upload(client, media["v12"], wait=False).json()
        assert client.delete(f"/api/videos/{video['id']}").status_code == 204
        gate.set()
        ingest = client.app.state.services.ingest
        ingest.wait(video["id"], timeout=30)
        time.sleep(0.2)
        assert client.get(f"/api/videos/{video['id']}").status_code == 404
        assert not (tmp_path / "videos" / video["id"]).exists()


def test_restart_during_processing_resumes(tmp_path, media, monkeypatch):
    never = threading.Event()
    real = app.ingest.process_pending
    monkeypatch.setattr(app.ingest, "process_pending", lambda *a, **k: never.wait(600) or None)
    with running_app(tmp_path) as client:
        video = upload(client, media["v12"], wait=False).json()
        assert client.get(f"/api/videos/{video['id']}").json()["state"] == "processing"
    # The server stopped mid-processing (the worker is still stuck: a daemon thread).
    monkeypatch.setattr(app.ingest, "process_pending", real)
    with running_app(tmp_path) as client:
        ready = wait_state(client, video["id"], "ready")
        assert ready["frames"] == 12
    never.set()


def test_restart_with_the_upload_lost_fails_cleanly(tmp_path, media, monkeypatch):
    never = threading.Event()
    monkeypatch.setattr(app.ingest, "process_pending", lambda *a, **k: never.wait(600) or None)
    with running_app(tmp_path) as client:
        video = upload(client, media["v12"], wait=False).json()
    for f in (tmp_path / "videos" / video["id"]).iterdir():
        f.unlink()
    with running_app(tmp_path) as client:
        failed = wait_state(client, video["id"], "failed")
        assert "lost" in failed["error"]
    never.set()


def test_read_fraction_follows_a_reader(tmp_path: Path):
    path = tmp_path / "blob.bin"
    path.write_bytes(bytes(10_000))
    assert read_fraction(path) is None  # nobody reads it
    with path.open("rb", buffering=0) as fh:
        fh.read(2_500)
        assert read_fraction(path) == pytest.approx(0.25)
        fh.read(10_000)
        assert read_fraction(path) == 1.0
