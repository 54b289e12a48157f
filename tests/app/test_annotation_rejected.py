"""A keyframe that replaces a wrong box remembers it (``AnnotationRecord.rejected``), and the
TIMR runs that start on that frame or learn that keyframe learn the wrong box as a negative
of its frame (``RunOptions.rejected``, the trace header's ``model.rejected``)."""

from __future__ import annotations

import json
import sqlite3

import pytest

from app.db import AnnotationRecord, Store, VideoRecord
from app.runs_service import REJECT_IOU, rejected_box
from tests.app.helpers import HEIGHT, WIDTH, running_app, synthetic, upload, wait_for, wait_idle
from tests.app.test_annotation_keyframes import _gt, _header
from tracker_core.synthetic import write_video

N = 24


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    seq = synthetic(N, seed=8)
    path = tmp_path_factory.mktemp("clip") / "clip.mp4"
    write_video(seq.frames, path, fps=25.0)
    return path.read_bytes(), seq.groundtruth


def _far(box: list[float]) -> list[float]:
    """A box of the same size in the opposite corner of the frame from ``box``."""
    x, y, w, h = box
    nx = 1.0 if x + w / 2 > WIDTH / 2 else WIDTH - w - 1.0
    ny = 1.0 if y + h / 2 > HEIGHT / 2 else HEIGHT - h - 1.0
    return [nx, ny, w, h]


def test_what_a_keyframe_rejects():
    box = (10.0, 10.0, 20.0, 20.0)
    apart = (60.0, 10.0, 20.0, 20.0)
    near = (12.0, 10.0, 20.0, 20.0)  # IoU 0.82
    assert rejected_box(apart, box, None) == apart
    assert rejected_box(near, box, None) is None  # a near miss is not something else
    assert rejected_box(None, box, None) is None
    old = AnnotationRecord("v", 3, near, 0.0, apart)
    assert rejected_box(near, box, old) == apart  # an edit keeps what the first one rejected
    assert rejected_box(None, apart, old) is None  # ... unless the new box is on it
    edge = (10.0 + 20.0 * (1 - 2 * REJECT_IOU / (1 + REJECT_IOU)), 10.0, 20.0, 20.0)
    assert rejected_box(edge, box, None) == edge  # IoU exactly REJECT_IOU still rejects


def test_a_correction_rejects_the_wrong_box_and_its_passes_learn_it(tmp_path, clip):
    data, gt = clip
    with running_app(tmp_path) as client:
        vid = upload(client, data).json()["id"]
        r = client.post(f"/api/videos/{vid}/keyframes", json={"frame": 0, "box": _gt(gt, 0)})
        assert r.status_code == 201, r.text
        wait_idle(client, vid)
        track = {e["frame"]: e for e in client.get(f"/api/videos/{vid}/track").json()["track"]}
        shown = track[12]["box"]
        # the annotator moves frame 12's box far from what the track showed: a rejection
        fix = _far(shown)
        r = client.post(f"/api/videos/{vid}/keyframes", json={"frame": 12, "box": fix})
        assert r.status_code == 201, r.text
        keys = {k["frame"]: k for k in r.json()["keyframes"]}
        assert keys[0]["rejected"] is None  # nothing was shown there before
        assert keys[12]["rejected"] == pytest.approx(shown)
        listed = client.get(f"/api/videos/{vid}/keyframes").json()
        assert [k["rejected"] is not None for k in listed] == [False, True]
        segs = {(s["start_frame"], s["end_frame"]): s for s in wait_idle(client, vid)["segments"]}
        # the pass starting on 12 and the backward pass ending there learn the rejection
        assert set(segs) == {(0, 12), (12, N)}, segs
        for run_id in (segs[12, N]["forward_run"], segs[0, 12]["backward_run"]):
            header = _header(client, run_id)
            assert header["model"]["rejected"] == [{"frame": 12, "box": pytest.approx(shown)}], (
                run_id
            )
        # a box near the shown one is a near miss, not a rejection
        near = [shown[0] + 1.0, shown[1], shown[2], shown[3]]
        r = client.post(f"/api/videos/{vid}/keyframes", json={"frame": 6, "box": near})
        assert r.status_code == 201, r.text
        keys = {k["frame"]: k for k in r.json()["keyframes"]}
        assert keys[6]["rejected"] is None
        # moving a keyframe to another frame leaves its rejection behind
        r = client.patch(f"/api/videos/{vid}/keyframes/12", json={"frame": 13})
        assert r.status_code == 200, r.text
        keys = {k["frame"]: k for k in r.json()["keyframes"]}
        assert 12 not in keys and keys[13]["rejected"] is None
        wait_idle(client, vid)


def test_a_run_correction_rejects_the_runs_box(tmp_path, clip):
    data, gt = clip
    with running_app(tmp_path) as client:
        vid = upload(client, data).json()["id"]
        run = client.post("/api/runs", json={"video_id": vid, "box": _gt(gt, 0)}).json()
        assert wait_for(client, run["id"], {"done", "failed"}, 300)["status"] == "done"
        boxes = {
            json.loads(line)["index"]: json.loads(line)["box"]
            for line in client.get(f"/api/runs/{run['id']}/trace").text.splitlines()[1:]
        }
        cx, cy, w, h = boxes[10]  # the trace's boxes are cxcywh
        shown = [cx - w / 2, cy - h / 2, w, h]
        fix = client.post(f"/api/runs/{run['id']}/correct", json={"frame": 10, "box": _far(shown)})
        assert fix.status_code in (200, 201), fix.text
        assert wait_for(client, fix.json()["id"], {"done", "failed"}, 300)["status"] == "done"
        keys = {k["frame"]: k for k in client.get(f"/api/videos/{vid}/keyframes").json()}
        assert keys[10]["rejected"] == pytest.approx(shown)
        header = _header(client, fix.json()["id"])
        assert header["model"]["rejected"] == [{"frame": 10, "box": pytest.approx(shown)}]
        # a re-run learns the same ones, even after the keyframe is gone
        r = client.delete(f"/api/videos/{vid}/annotations/10")
        assert r.status_code in (200, 204), r.text
        again = client.post(f"/api/runs/{fix.json()['id']}/rerun").json()
        assert wait_for(client, again["id"], {"done", "failed"}, 300)["status"] == "done"
        assert _header(client, again["id"])["model"]["rejected"] == header["model"]["rejected"]
        # CSRT ignores rejections
        csrt = client.post(
            "/api/runs",
            json={"video_id": vid, "box": _far(shown), "start_frame": 10, "tracker": "csrt"},
        ).json()
        assert wait_for(client, csrt["id"], {"done", "failed"}, 300)["status"] == "done"
        assert "rejected" not in _header(client, csrt["id"])["model"]


def test_an_old_database_gains_the_rejected_columns(tmp_path):
    path = tmp_path / "timr.db"
    with sqlite3.connect(path) as c:  # the tables as they were before rejections
        c.execute(
            "CREATE TABLE annotations (video_id TEXT NOT NULL, frame INTEGER NOT NULL, "
            "x REAL NOT NULL, y REAL NOT NULL, w REAL NOT NULL, h REAL NOT NULL, "
            "created_at REAL NOT NULL, PRIMARY KEY (video_id, frame))"
        )
        c.execute("INSERT INTO annotations VALUES ('v1', 4, 1.0, 2.0, 3.0, 4.0, 5.0)")
        c.execute(
            "CREATE TABLE run_options (run_id TEXT PRIMARY KEY, tracker TEXT NOT NULL, "
            "direction TEXT NOT NULL CHECK (direction IN ('forward', 'backward')))"
        )
        c.execute("INSERT INTO run_options VALUES ('r1', 'timr-mt', 'forward')")
    store = Store(path)
    assert store.list_annotations("v1") == [
        AnnotationRecord("v1", 4, (1.0, 2.0, 3.0, 4.0), 5.0, None)
    ]
    options = store.get_run_options("r1")
    assert options is not None and options.rejected == () and options.params == ()
    store.close()


def test_the_debuggers_notice_says_when_a_keyframe_rejected_a_box(tmp_path):
    from types import SimpleNamespace

    from app.debugger.control import rejection_note

    store = Store(tmp_path / "timr.db")
    store.add_video(VideoRecord("v1", "v", "video", "v.mp4", 10, 25.0, 64, 48, 0, 1, None, 0.0))
    store.put_annotation(
        AnnotationRecord("v1", 3, (1.0, 2.0, 3.0, 4.0), 0.0, (50.0, 2.0, 3.0, 4.0))
    )
    store.put_annotation(AnnotationRecord("v1", 4, (1.0, 2.0, 3.0, 4.0), 0.0))
    s = SimpleNamespace(video=SimpleNamespace(id="v1"), services=SimpleNamespace(store=store))
    assert "rejected" in rejection_note(s, 3)  # type: ignore[arg-type]
    assert rejection_note(s, 4) == rejection_note(s, 9) == ""  # type: ignore[arg-type]
    assert rejection_note(SimpleNamespace(video=None), 3) == ""  # type: ignore[arg-type]
    store.close()
