"""A restart keeps everything; runs cut off by a stop or a crash read ``interrupted`` and
resume from the last traced frame."""

from __future__ import annotations

import json
import time
from dataclasses import replace

from app.db import Store
from tests.app.helpers import read_events, running_app, upload, wait_for, wait_for_frames
from tests.app.test_units import RUN
from tracker_core.trace import FrameTrace


def _trace_frames(client, run_id: str) -> list[FrameTrace]:
    lines = client.get(f"/api/runs/{run_id}/trace").text.splitlines()
    return [FrameTrace.from_json(json.loads(line)) for line in lines[1:]]


def test_shutdown_mid_run_then_resume_after_restart(tmp_path, media):
    with running_app(tmp_path) as client:
        video = upload(client, media["v12"]).json()
        run = client.post("/api/runs", json={"video_id": video["id"], "box": media["box12"]})
        run_id = run.json()["id"]
        wait_for_frames(client, run_id, 3)
    # The server stopped mid-run: the run stopped at a frame boundary.
    with running_app(tmp_path) as client:
        assert [v["id"] for v in client.get("/api/videos").json()] == [video["id"]]
        stopped = client.get(f"/api/runs/{run_id}").json()
        assert stopped["status"] == "interrupted"
        assert 3 <= stopped["frames_done"] < 12
        events = read_events(client, run_id)
        assert events[-1]["event"] == "interrupted"
        assert events[-1]["data"]["frames_done"] == stopped["frames_done"]
        r = client.post(f"/api/runs/{run_id}/resume")
        assert r.status_code == 200 and r.json()["status"] == "queued"
        done = wait_for(client, run_id, {"done"})
        k = stopped["last_frame"]
        assert done["resumed_at"] == [k] and done["frames_done"] == 12
        frames = _trace_frames(client, run_id)
        assert [f.index for f in frames] == list(range(12))  # no frame twice
        assert frames[k].update is not None and frames[k].update.reason == "first_frame"
        events = read_events(client, run_id)
        assert [e["id"] for e in events] == list(range(1, len(events) + 1))
        assert [e["data"]["index"] for e in events if e["event"] == "frame"] == list(range(12))


def test_crash_leaves_running_rows_that_start_up_interrupts(tmp_path, media):
    with running_app(tmp_path) as client:
        video = upload(client, media["v12"]).json()
        run_id = client.post(
            "/api/runs", json={"video_id": video["id"], "box": media["box12"]}
        ).json()["id"]
        wait_for(client, run_id, {"done"})
        trace = client.app.state.services.data.trace_path(run_id)
    # Simulate a crash after frame 5: the row still says running, the trace ends in half a
    # line, as a process killed mid-write leaves it.
    lines = trace.read_text().splitlines(keepends=True)
    trace.write_text("".join(lines[:7]) + lines[7][:40])
    store = Store(tmp_path / "timr.sqlite3")
    store.update_run(run_id, status="running", frames_done=6, finished_at=None)
    store.close()
    with running_app(tmp_path) as client:
        run = client.get(f"/api/runs/{run_id}").json()
        assert run["status"] == "interrupted"
        assert client.post(f"/api/runs/{run_id}/resume").status_code == 200
        done = wait_for(client, run_id, {"done"})
        assert done["resumed_at"] == [5]
        frames = _trace_frames(client, run_id)
        assert [f.index for f in frames] == list(range(12))
        assert len(client.get(f"/api/runs/{run_id}/boxes").json()["boxes"]) == 12


def test_queued_run_at_crash_restarts_from_scratch(tmp_path, media):
    with running_app(tmp_path) as client:
        video = upload(client, media["v12"]).json()
    store = Store(tmp_path / "timr.sqlite3")
    run = replace(
        RUN,
        id="00000000c0ffee00",
        video_id=video["id"],
        status="queued",
        mode="st",
        box=tuple(media["box12"]),
        frames_total=3,
        created_at=time.time(),
    )
    store.add_run(run)
    store.close()
    with running_app(tmp_path) as client:
        assert client.get(f"/api/runs/{run.id}").json()["status"] == "interrupted"
        assert client.post(f"/api/runs/{run.id}/resume").status_code == 200
        done = wait_for(client, run.id, {"done"})
        assert done["resumed_at"] == [] and done["frames_done"] == 3
        assert [f.index for f in _trace_frames(client, run.id)] == [2, 3, 4]


def test_demo_is_seeded_once(tmp_path):
    small = dict(seed_demo=True, demo_frames=6, demo_size=(160, 120))
    with running_app(tmp_path, **small) as client:
        videos = client.get("/api/videos").json()
        assert len(videos) == 1 and videos[0]["frames"] == 6 and videos[0]["init_box"]
        assert client.delete(f"/api/videos/{videos[0]['id']}").status_code == 204
    with running_app(tmp_path, **small) as client:
        assert client.get("/api/videos").json() == []  # deleting it is respected


def test_orphaned_files_are_cleaned(tmp_path):
    with running_app(tmp_path):
        pass
    (tmp_path / "videos" / "0123456789abcdef").mkdir()
    (tmp_path / "tmp" / "0123456789abcdef.part").write_bytes(b"partial upload")
    with running_app(tmp_path):
        assert not (tmp_path / "videos" / "0123456789abcdef").exists()
        assert not any((tmp_path / "tmp").iterdir())
