"""TIMR runs learn from the video's other user keyframes (``learn_keyframes``): which ones
(the nearest to the start, capped), where that shows (the run, its trace header), and what
corrections, re-runs, segment passes and CSRT do with it."""

from __future__ import annotations

import json
import sqlite3

import pytest

from app.db import LEARN_KEYFRAMES, AnnotationRecord, Store
from app.runs_service import nearest_keyframes
from tests.app.helpers import running_app, synthetic, upload, wait_for, wait_idle
from tests.app.test_recording import event_texts, read_store
from tracker_core.synthetic import write_video

N = 30
KEYS = (0, 5, 20, 25, 29)


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    seq = synthetic(N, seed=6)
    path = tmp_path_factory.mktemp("clip") / "clip.mp4"
    write_video(seq.frames, path, fps=25.0)
    return path.read_bytes(), seq.groundtruth


def _gt(gt, f) -> list[float]:
    return [round(float(v), 3) for v in gt[f]]


def _header(client, run_id: str) -> dict:
    return json.loads(client.get(f"/api/runs/{run_id}/trace").text.splitlines()[0])["header"]


def test_nearest_keyframes_are_capped_nearest_first():
    ann = [AnnotationRecord("v", f, (f, 1.0, 2.0, 3.0), 0.0) for f in (29, 0, 5, 10, 20, 25)]
    assert [f for f, _ in nearest_keyframes(ann, 10, 4)] == [5, 0, 20, 25]  # 10: the start
    assert nearest_keyframes(ann, 10, 1) == ((5, (5, 1.0, 2.0, 3.0)),)
    assert nearest_keyframes(ann, 10, 0) == ()
    assert [f for f, _ in nearest_keyframes(ann, 27, 3)] == [25, 29, 20]


def test_runs_learn_the_nearest_keyframes_and_say_which(tmp_path, clip):
    data, gt = clip
    with running_app(tmp_path) as client:
        vid = upload(client, data).json()["id"]
        for f in KEYS:
            r = client.post(f"/api/videos/{vid}/annotations", json={"frame": f, "box": _gt(gt, f)})
            assert r.status_code == 201, r.text
        base = {"video_id": vid, "box": _gt(gt, 10), "start_frame": 10, "max_frames": 3}
        default = client.post("/api/runs", json=base).json()
        two = client.post("/api/runs", json={**base, "learn_keyframes": 2}).json()
        off = client.post("/api/runs", json={**base, "learn_keyframes": 0}).json()
        csrt = client.post("/api/runs", json={**base, "tracker": "csrt"}).json()
        assert default["learn_keyframes"] == LEARN_KEYFRAMES
        assert default["learnt_keyframes"] == [5, 0, 20, 25][:LEARN_KEYFRAMES]
        assert two["learnt_keyframes"] == [5, 0] and two["learn_keyframes"] == 2
        assert off["learnt_keyframes"] == [] and off["learn_keyframes"] == 0
        assert csrt["learnt_keyframes"] == []  # the peers ignore it
        for run in (default, two, off, csrt):
            assert wait_for(client, run["id"], {"done", "failed"}, 300)["status"] == "done"
        header = _header(client, two["id"])
        assert header["model"]["keyframes"] == [
            {"frame": 5, "box": _gt(gt, 5)},
            {"frame": 0, "box": _gt(gt, 0)},
        ]
        assert "keyframes" not in _header(client, off["id"])["model"]
        rrd = tmp_path / "two.rrd"  # the recording says it too, on the first frame
        rrd.write_bytes(client.get(f"/api/runs/{two['id']}/recording.rrd").content)
        assert (10, "INFO", "learnt the user keyframes on frames 5, 0") in event_texts(
            read_store(rrd)
        )
        assert "keyframes" not in _header(client, csrt["id"])["model"]
        first = json.loads(client.get(f"/api/runs/{two['id']}/trace").text.splitlines()[1])
        assert first["index"] == 10 and first["update"]["reason"] == "first_frame"
        # the learning's time is in the first frame's: more than its own first-frame update
        assert first["timings"]["update"] > first["update"]["seconds"]

        # a correction inherits the cap and learns the keyframes as they are now
        fixed = client.post(
            f"/api/runs/{two['id']}/correct", json={"frame": 12, "box": _gt(gt, 12)}
        )
        assert fixed.status_code == 201, fixed.text
        assert fixed.json()["learn_keyframes"] == 2
        assert fixed.json()["learnt_keyframes"] == [5, 20]  # 12 is where it starts
        # a re-run learns the very same keyframes, whatever was edited since
        assert client.delete(f"/api/videos/{vid}/annotations/5").status_code == 204
        again = client.post(f"/api/runs/{two['id']}/rerun").json()
        assert again["learnt_keyframes"] == [5, 0]
        for run in (fixed.json(), again):
            assert wait_for(client, run["id"], {"done", "failed"}, 300)["status"] == "done"
        assert _header(client, again["id"])["model"]["keyframes"] == header["model"]["keyframes"]


@pytest.mark.parametrize("value", [-1, 17, "many"])
def test_learn_keyframes_out_of_range_is_422(tmp_path, clip, value):
    data, gt = clip
    with running_app(tmp_path) as client:
        vid = upload(client, data).json()["id"]
        body = {"video_id": vid, "box": _gt(gt, 0), "learn_keyframes": value}
        r = client.post("/api/runs", json=body)
        assert r.status_code == 422, r.text
        r = client.put(f"/api/videos/{vid}/workflow", json={"learn_keyframes": value})
        assert r.status_code == 422, r.text


def test_segment_passes_learn_from_the_other_keyframes(tmp_path, clip):
    data, gt = clip
    with running_app(tmp_path) as client:
        vid = upload(client, data).json()["id"]
        wf = client.put(f"/api/videos/{vid}/workflow", json={}).json()
        assert wf["learn_keyframes"] == LEARN_KEYFRAMES
        wf = client.put(f"/api/videos/{vid}/workflow", json={"learn_keyframes": 1}).json()
        assert wf["learn_keyframes"] == 1
        for f in (0, 29, 15):
            r = client.post(f"/api/videos/{vid}/keyframes", json={"frame": f, "box": _gt(gt, f)})
            assert r.status_code == 201, r.text
            if f == 29:
                wait_idle(client, vid)  # its passes are then traced and taken over below
        segs = {
            (s["start_frame"], s["end_frame"]): s
            for s in client.get(f"/api/videos/{vid}/segments").json()["segments"]
        }
        learnt = {
            (a, b, d): client.get(f"/api/runs/{segs[a, b][d + '_run']}").json()["learnt_keyframes"]
            for a, b in ((0, 15), (15, 29))
            for d in ("forward", "backward")
        }
        # The passes queued when 29 was added (over 0..29) learnt the other end; those
        # queued for 15 learn the keyframe nearest to 15: 29 (14 away), not 0 (15 away).
        # The forward pass from 0 and the backward one from 29 are taken over (traced).
        assert learnt == {
            (0, 15, "forward"): [29],
            (0, 15, "backward"): [29],
            (15, 29, "forward"): [29],
            (15, 29, "backward"): [0],
        }
        client.put(f"/api/videos/{vid}/workflow", json={"learn_keyframes": 0})
        r = client.post(f"/api/videos/{vid}/keyframes", json={"frame": 7, "box": _gt(gt, 7)})
        assert r.status_code == 201, r.text
        segs = client.get(f"/api/videos/{vid}/segments").json()["segments"]
        for s in segs:
            if s["start_frame"] == 7:
                run = client.get(f"/api/runs/{s['forward_run']}").json()
                assert run["learnt_keyframes"] == [] and run["learn_keyframes"] == 0


def test_an_old_database_gains_the_workflow_column(tmp_path):
    path = tmp_path / "timr.db"
    with sqlite3.connect(path) as c:  # the table as it was before learn_keyframes
        c.execute(
            "CREATE TABLE annotation_workflows (video_id TEXT PRIMARY KEY, tracker TEXT NOT "
            "NULL, seed INTEGER NOT NULL, weights TEXT NOT NULL, revision INTEGER NOT NULL "
            "DEFAULT 0, created_at REAL NOT NULL, method TEXT NOT NULL DEFAULT 'track', "
            "merge TEXT NOT NULL DEFAULT 'crossfade')"
        )
        c.execute(
            "INSERT INTO annotation_workflows VALUES "
            "('v1', 'timr-mt', 0, 'default', 3, 1.0, 'track', 'crossfade')"
        )
    store = Store(path)
    wf = store.get_workflow("v1")
    assert wf is not None and wf.revision == 3 and wf.learn_keyframes == LEARN_KEYFRAMES
    assert wf.params == ()
    store.close()
