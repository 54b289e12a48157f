"""The main workflow through the API: upload, run, live events, downloads, corrections."""

from __future__ import annotations

import csv
import io
import json

import numpy as np
import pytest

from tests.app.helpers import (
    HEIGHT,
    WIDTH,
    images_zip,
    read_events,
    upload,
    wait_for,
    wait_for_frames,
)
from tracker_core.datasets import read_boxes, read_otb_boxes
from tracker_core.models import SHIPPED_BACKBONE
from tracker_core.trace import FrameTrace, TraceHeader

N = 12


@pytest.fixture(scope="module")
def video(client, media):
    r = upload(client, media["v12"], "clip.mp4", name="my clip")
    assert r.status_code == 201, r.text
    return r.json()


@pytest.fixture(scope="module")
def finished(client, video, media):
    """A run followed live over SSE from the moment it is queued, until it ends."""
    r = client.post("/api/runs", json={"video_id": video["id"], "box": media["box12"], "seed": 3})
    assert r.status_code == 201, r.text
    run = r.json()
    assert run["status"] == "queued" and run["frames_total"] == N
    live = read_events(client, run["id"])
    return {"run": wait_for(client, run["id"], {"done"}), "live": live}


def test_health(client):
    body = client.get("/api/health").json()
    assert body["status"] == "ok" and body["viser_url"] is None and body["version"]


def test_upload_reads_metadata(video):
    assert video["kind"] == "video" and video["name"] == "my clip"
    assert (video["frames"], video["width"], video["height"]) == (N, WIDTH, HEIGHT)
    assert video["fps"] == pytest.approx(25.0) and video["rotation"] == 0


def test_video_list_and_get(client, video):
    assert video["id"] in [v["id"] for v in client.get("/api/videos").json()]
    assert client.get(f"/api/videos/{video['id']}").json() == video


def test_frames_are_jpeg_and_cached(client, video):
    first = client.get(f"/api/videos/{video['id']}/frames/5.jpg")
    assert first.status_code == 200 and first.headers["content-type"] == "image/jpeg"
    assert first.content[:2] == b"\xff\xd8"
    assert client.get(f"/api/videos/{video['id']}/frames/5.jpg").content == first.content
    assert client.get(f"/api/videos/{video['id']}/frames/{N}.jpg").status_code == 404


def test_run_finishes_with_progress_and_fps(finished):
    run = finished["run"]
    assert run["frames_done"] == N and run["progress"] == 1.0 and run["last_frame"] == N - 1
    assert run["fps"] > 0 and run["error"] is None and run["seed"] == 3 and run["mode"] == "mt"


def test_live_events_cover_every_frame_in_order(finished):
    events = finished["live"]
    assert [e["id"] for e in events] == list(range(1, len(events) + 1))
    frames = [e["data"] for e in events if e["event"] == "frame"]
    assert [f["index"] for f in frames] == list(range(N))
    assert frames[-1]["progress"] == 1.0
    assert all(len(f["box"]) == 4 and isinstance(f["redetection"], bool) for f in frames)
    updates = [e["data"] for e in events if e["event"] == "update"]
    assert updates[0]["index"] == 0 and updates[0]["reason"] == "first_frame"
    assert events[-1]["event"] == "done" and events[-1]["data"]["frames_done"] == N


def test_late_subscriber_gets_the_same_history(client, finished):
    assert read_events(client, finished["run"]["id"]) == finished["live"]  # kept in memory
    client.app.state.services.hub._finished.clear()
    rebuilt = read_events(client, finished["run"]["id"])  # from the trace file
    assert rebuilt == finished["live"]


def test_resume_events_with_last_event_id(client, finished):
    run_id = finished["run"]["id"]
    tail = read_events(client, run_id, **{"Last-Event-ID": "5"})
    assert [e["id"] for e in tail] == [e["id"] for e in finished["live"] if e["id"] > 5]
    query = client.get(f"/api/runs/{run_id}/events?last_event_id=5")
    assert query.status_code == 200
    last = finished["live"][-1]["id"]
    done = client.get(f"/api/runs/{run_id}/events", headers={"Last-Event-ID": str(last)})
    assert done.status_code == 204  # nothing left: EventSource stops reconnecting


def test_boxes_and_trace_agree(client, finished):
    run_id = finished["run"]["id"]
    boxes = client.get(f"/api/runs/{run_id}/boxes").json()
    assert boxes["start_frame"] == 0 and len(boxes["boxes"]) == N
    r = client.get(f"/api/runs/{run_id}/trace")
    assert r.headers["content-type"].startswith("application/x-ndjson")
    lines = [json.loads(line) for line in r.text.splitlines()]
    header = TraceHeader.from_json(lines[0]["header"])
    assert header.seed == 3 and header.mode == "mt" and header.start_frame == 0
    frames = [FrameTrace.from_json(d) for d in lines[1:]]
    assert [f.index for f in frames] == list(range(N))
    np.testing.assert_allclose([f.box_xywh() for f in frames], boxes["boxes"])
    events = [e["data"]["box"] for e in finished["live"] if e["event"] == "frame"]
    np.testing.assert_allclose(events, boxes["boxes"])
    otb = client.get(f"/api/runs/{run_id}/boxes?format=otb")
    assert otb.headers["content-disposition"].startswith("attachment")
    rows = np.array([[float(v) for v in line.split(",")] for line in otb.text.splitlines()])
    np.testing.assert_allclose(rows - [1, 1, 0, 0], boxes["boxes"])


def test_run_listing_filters(client, video, finished):
    runs = client.get(f"/api/runs?video_id={video['id']}").json()
    assert finished["run"]["id"] in [r["id"] for r in runs]
    assert client.get("/api/runs?status=failed").json() == []


def _track(client, video_id: str, fmt: str, tmp_path):
    r = client.get(f"/api/videos/{video_id}/track?format={fmt}")
    assert r.status_code == 200, r.text
    assert "attachment" in r.headers["content-disposition"]
    path = tmp_path / f"track.{fmt}"
    path.write_bytes(r.content)
    return r, path


def test_track_exports_parse_back(client, video, finished, tmp_path):
    boxes = np.array(client.get(f"/api/runs/{finished['run']['id']}/boxes").json()["boxes"])
    key = [10.5, 20.25, 30.0, 40.0]
    assert (
        client.post(
            f"/api/videos/{video['id']}/annotations", json={"frame": 4, "box": key}
        ).status_code
        == 201
    )
    expected = boxes.copy()
    expected[4] = key

    _, otb = _track(client, video["id"], "otb", tmp_path)
    np.testing.assert_allclose(read_otb_boxes(otb), expected)  # 1-based on disk
    _, got = _track(client, video["id"], "got10k", tmp_path)
    np.testing.assert_allclose(read_boxes(got, one_based=False), expected)
    r, _ = _track(client, video["id"], "csv", tmp_path)
    rows = list(csv.DictReader(io.StringIO(r.text)))
    assert list(rows[0]) == ["frame", "x", "y", "w", "h", "source", "run"]
    assert [int(row["frame"]) for row in rows] == list(range(N))
    np.testing.assert_allclose([[float(row[k]) for k in "xywh"] for row in rows], expected)
    assert rows[4]["source"] == "user" and rows[3]["source"] == "forward"
    assert rows[3]["run"] == finished["run"]["id"] and rows[4]["run"] == ""
    r, _ = _track(client, video["id"], "json", tmp_path)
    body = r.json()
    assert body["frames"] == N and len(body["track"]) == N
    np.testing.assert_allclose([e["box"] for e in body["track"]], expected)
    assert client.delete(f"/api/videos/{video['id']}/annotations/4").status_code == 204


def test_correction_stores_keyframe_and_reruns_from_there(client, video, finished):
    run_id = finished["run"]["id"]
    key = [60.0, 40.0, 35.0, 30.0]
    r = client.post(f"/api/runs/{run_id}/correct", json={"frame": 8, "box": key})
    assert r.status_code == 201, r.text
    new = r.json()
    assert new["parent_id"] == run_id and new["start_frame"] == 8 and new["box"] == key
    assert new["frames_total"] == N - 8
    done = wait_for(client, new["id"], {"done"})
    assert done["frames_done"] == N - 8
    anns = client.get(f"/api/videos/{video['id']}/annotations").json()
    assert [(a["frame"], a["box"]) for a in anns] == [(8, key)]
    track = client.get(f"/api/videos/{video['id']}/track?format=json").json()["track"]
    sources = [(e["source"], e["run"]) for e in track]
    assert sources[:8] == [("forward", run_id)] * 8
    assert sources[8] == ("user", None) and sources[9:] == [("forward", new["id"])] * 3
    new_boxes = client.get(f"/api/runs/{new['id']}/boxes").json()
    assert new_boxes["start_frame"] == 8 and new_boxes["boxes"][0] == key
    assert client.delete(f"/api/videos/{video['id']}/annotations/8").status_code == 204


def test_cancel_then_resume_same_run(client, media):
    video = upload(client, media["v12"], "again.mp4").json()
    run = client.post(
        "/api/runs", json={"video_id": video["id"], "box": media["box12"], "mode": "st"}
    ).json()
    wait_for_frames(client, run["id"], 2)
    cancel = client.post(f"/api/runs/{run['id']}/cancel")
    assert cancel.status_code == 200, cancel.text
    stopped = wait_for(client, run["id"], {"cancelled"})
    assert 1 <= stopped["frames_done"] < N
    again = client.post(f"/api/runs/{run['id']}/cancel")  # idempotent on a stopped run
    assert again.status_code == 200 and again.json()["status"] == "cancelled"
    events = read_events(client, run["id"])
    assert events[-1]["event"] == "cancelled"
    assert client.post(f"/api/runs/{run['id']}/resume").status_code == 200
    done = wait_for(client, run["id"], {"done"})
    assert done["frames_done"] == N and done["resumed_at"] == [stopped["last_frame"]]
    boxes = client.get(f"/api/runs/{run['id']}/boxes").json()["boxes"]
    assert len(boxes) == N
    assert client.post(f"/api/runs/{run['id']}/cancel").status_code == 409


def test_cancel_queued_run_is_immediate(client, video, media):
    body = {"video_id": video["id"], "box": media["box12"]}
    first = client.post("/api/runs", json=body).json()
    second = client.post("/api/runs", json=body).json()
    r = client.post(f"/api/runs/{second['id']}/cancel")
    assert r.json()["status"] == "cancelled"  # never started: stops at once
    client.post(f"/api/runs/{first['id']}/cancel")
    wait_for(client, first["id"], {"cancelled", "done"})
    assert client.get(f"/api/runs/{second['id']}").json()["frames_done"] == 0


def test_rerun_copies_the_inputs(client, finished):
    r = client.post(f"/api/runs/{finished['run']['id']}/rerun", json={})
    assert r.status_code == 201
    new = r.json()
    for key in ("video_id", "start_frame", "box", "mode", "seed", "frames_total"):
        assert new[key] == finished["run"][key]
    client.post(f"/api/runs/{new['id']}/cancel")
    wait_for(client, new["id"], {"cancelled", "done"})


def test_image_zip_upload_becomes_a_sequence(client):
    r = upload(client, images_zip(5, lambda i: f"seq/img/{i + 1}.png"), "frames.zip")
    assert r.status_code == 201, r.text
    video = r.json()
    assert video["kind"] == "images" and video["frames"] == 5
    assert (video["width"], video["height"]) == (WIDTH, HEIGHT)
    assert client.get(f"/api/videos/{video['id']}/frames/4.jpg").status_code == 200


def test_delete_video_removes_files_and_runs(client, media, tmp_path):
    video = upload(client, media["v12"]).json()
    run = client.post(
        "/api/runs", json={"video_id": video["id"], "box": media["box12"], "max_frames": 2}
    ).json()
    wait_for(client, run["id"], {"done"})
    data_dir = client.app.state.services.data
    assert data_dir.video_dir(video["id"]).is_dir() and data_dir.run_dir(run["id"]).is_dir()
    assert client.delete(f"/api/videos/{video['id']}").status_code == 204
    assert client.get(f"/api/videos/{video['id']}").status_code == 404
    assert client.get(f"/api/runs/{run['id']}").status_code == 404
    assert not data_dir.video_dir(video["id"]).exists() and not data_dir.run_dir(run["id"]).exists()


def test_landing_page_and_docs(client):
    page = client.get("/")
    assert page.status_code == 200 and "TIMR Studio" in page.text
    assert "http" not in page.text.replace("http-equiv", "")  # nothing external
    assert client.get("/static/app.js").status_code == 200
    assert client.get("/docs").status_code == 200
    paths = client.get("/openapi.json").json()["paths"]
    assert "/api/runs/{run_id}/events" in paths and "/api/videos" in paths


def test_random_weights_run_has_no_offline_training(client, video, media):
    body = {"video_id": video["id"], "box": media["box12"], "weights": "random", "max_frames": 2}
    r = client.post("/api/runs", json=body)
    assert r.status_code == 201, r.text
    run = wait_for(client, r.json()["id"], {"done"}, timeout=300.0)
    assert run["weights"] == "random"
    first = json.loads(client.get(f"/api/runs/{run['id']}/trace").text.splitlines()[0])
    model = first["header"]["model"]
    assert model["meta"]["kind"] == "random-head"  # seeded conv4-fc5 over the shipped trunk
    assert model["config"]["backbone"] == SHIPPED_BACKBONE == "lite1"
