"""The merged track's options through the API. The fallback: where the target is hidden,
both passes of a segment fail and the merged track interpolates those frames
(``interpolated``) between the trusted boxes around them; ``PUT .../workflow {"fallback":
false}`` gives the passes' merge back, and frames where a pass is sure are the same either
way. Sizes from the keyframes (``{"size": "keyframes"}``)."""

from __future__ import annotations

import json
import sqlite3

import numpy as np
import pytest

from app.annotation.merge import PassBox, doubtful
from app.db import FALLBACK, Store
from tests.app.helpers import running_app, synthetic, upload, wait_idle
from tracker_core.synthetic import write_video

N = 30
HIDDEN = range(12, 19)  # frames where the whole picture is grey: the target is gone


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    seq = synthetic(N, seed=5)
    frames = np.array(seq.frames)
    frames[HIDDEN.start : HIDDEN.stop] = 128
    path = tmp_path_factory.mktemp("clip") / "hidden.mp4"
    write_video(frames, path, fps=25.0)
    return path.read_bytes(), seq.groundtruth


def _passes(client, run_id: str) -> dict[int, PassBox]:
    out = {}
    for line in client.get(f"/api/runs/{run_id}/trace").text.splitlines()[1:]:
        d = json.loads(line)
        cx, cy, w, h = d["box"]  # the trace's boxes are centred
        out[d["index"]] = PassBox(
            (cx - w / 2, cy - h / 2, w, h),
            d["confidence"],
            d["failed"],
            d["redetection"] is not None,
        )
    return out


def _track(client, video_id: str) -> dict[int, dict]:
    body = client.get(f"/api/videos/{video_id}/track", params={"format": "json"}).json()
    return {e["frame"]: e for e in body["track"]}


def test_hidden_frames_are_interpolated_and_the_switch_turns_it_off(tmp_path, clip):
    data, gt = clip
    a, b = 8, 22
    with running_app(tmp_path) as client:
        vid = upload(client, data).json()["id"]
        wf = client.put(f"/api/videos/{vid}/workflow", json={"seed": 0}).json()
        assert wf["fallback"] is FALLBACK is False  # off by default
        wf = client.put(f"/api/videos/{vid}/workflow", json={"fallback": True}).json()
        assert wf["fallback"] is True
        for f in (a, b):
            box = [float(v) for v in gt[f]]
            client.post(f"/api/videos/{vid}/keyframes", json={"frame": f, "box": box})
        seg = next(s for s in wait_idle(client, vid)["segments"] if s["start_frame"] == a)
        fwd, bwd = _passes(client, seg["forward_run"]), _passes(client, seg["backward_run"])
        untrusted = [f for f in range(a + 1, b) if doubtful(fwd[f], 0.5) and doubtful(bwd[f], 0.5)]
        assert untrusted == list(HIDDEN), untrusted  # the grey frames, and only they
        on = _track(client, vid)
        wf = client.put(f"/api/videos/{vid}/workflow", json={"fallback": False}).json()
        assert wf["fallback"] is False
        assert client.get(f"/api/videos/{vid}/workflow").json()["fallback"] is False
        off = _track(client, vid)
        assert sorted(on) == sorted(off) == list(range(N))
        for f in range(N):
            if f in untrusted:
                assert on[f]["source"] == "interpolated" and on[f]["run"] is None
                assert off[f]["source"] in ("forward", "backward", "merged")
            else:
                assert on[f] == off[f]
        # the stretch lies on the line between the boxes around it (frames 11 and 19)
        lo, hi = np.array(on[11]["box"]), np.array(on[19]["box"])
        for f in HIDDEN:
            assert np.allclose(on[f]["box"], lo + (f - 11) / 8 * (hi - lo), atol=1e-3)
        assert client.put(f"/api/videos/{vid}/workflow", json={"fallback": "x"}).status_code == 422


@pytest.mark.parametrize(
    ("columns", "values"),
    [
        ("", ""),  # before the fallback
        (", fallback INTEGER NOT NULL DEFAULT 0, params TEXT NOT NULL DEFAULT '{}'", ", 0, '{}'"),
    ],
)
def test_an_old_database_keeps_its_workflows_and_gains_the_new_columns(tmp_path, columns, values):
    path = tmp_path / "timr.db"
    with sqlite3.connect(path) as c:  # the table as it was before the later columns
        c.execute(
            "CREATE TABLE annotation_workflows (video_id TEXT PRIMARY KEY, tracker TEXT NOT "
            "NULL, seed INTEGER NOT NULL, weights TEXT NOT NULL, revision INTEGER NOT NULL "
            "DEFAULT 0, created_at REAL NOT NULL, method TEXT NOT NULL DEFAULT 'track', "
            f"merge TEXT NOT NULL DEFAULT 'crossfade', learn_keyframes INTEGER NOT NULL{columns})"
        )
        c.execute(
            "INSERT INTO annotation_workflows VALUES "
            f"('v1', 'timr-mt', 0, 'default', 3, 1.0, 'track', 'crossfade', 2{values})"
        )
    store = Store(path)
    wf = store.get_workflow("v1")
    assert wf is not None and wf.fallback is False and wf.learn_keyframes == 2
    assert wf.params == () and wf.size == "track"
    store.close()


def test_sizes_from_the_keyframes_keep_the_centres(tmp_path, clip):
    """``PUT .../workflow {"size": "keyframes"}``: every tracked frame keeps its centre and
    takes the keyframes' size (linear between two, the nearest one's in the head and the
    tail), the sources stay; "track" gives the passes' boxes back."""
    data, gt = clip
    a, b = 2, 8
    box_a, box_b = [float(v) for v in gt[a]], [float(v) for v in gt[b]]
    box_b[2:] = [box_a[2] + 8.0, box_a[3] - 6.0]  # a different size at b
    with running_app(tmp_path) as client:
        vid = upload(client, data).json()["id"]
        assert client.put(f"/api/videos/{vid}/workflow", json={}).json()["size"] == "track"
        for f, box in ((a, box_a), (b, box_b)):
            client.post(f"/api/videos/{vid}/keyframes", json={"frame": f, "box": box})
        wait_idle(client, vid)
        tracked = _track(client, vid)
        wf = client.put(f"/api/videos/{vid}/workflow", json={"size": "keyframes"}).json()
        assert wf["size"] == "keyframes"
        sized = _track(client, vid)
        assert sorted(sized) == sorted(tracked)
        for f, e in sized.items():
            t = tracked[f]
            assert e["source"] == t["source"] and e["run"] == t["run"]
            if f in (a, b):
                assert e == t
                continue
            if f < a:  # the head: the first keyframe's size
                w, h = box_a[2:]
            elif f < b:
                w, h = np.array(box_a[2:]) + (f - a) / (b - a) * (np.subtract(box_b, box_a)[2:])
            else:  # the tail: the last one's
                w, h = box_b[2:]
            assert np.allclose(e["box"][2:], [w, h], atol=1e-3), f
            centre = np.array(e["box"][:2]) + np.array(e["box"][2:]) / 2
            assert np.allclose(centre, np.array(t["box"][:2]) + np.array(t["box"][2:]) / 2)
        client.put(f"/api/videos/{vid}/workflow", json={"size": "track"})
        assert _track(client, vid) == tracked
        assert client.put(f"/api/videos/{vid}/workflow", json={"size": "x"}).status_code == 422
