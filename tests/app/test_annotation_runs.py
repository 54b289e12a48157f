"""Runs with a tracker option and a direction: backward passes (the tracker fed reversed
frames, boxes mapped back to their own frame indices) and CSRT through the peer interface."""

from __future__ import annotations

import io
import json
import zipfile

import cv2
import numpy as np
import pytest

from app.jobs import REVERSE_CHUNK, ordered_frames
from tests.app.helpers import running_app, synthetic, upload, wait_for, wait_for_frames
from tracker_core.boxes import iou_cxcywh, xywh_to_cxcywh
from tracker_core.datasets import Sequence
from tracker_core.synthetic import write_video
from tracker_core.trace import FrameTrace


def _trace(client, run_id: str) -> list[FrameTrace]:
    lines = client.get(f"/api/runs/{run_id}/trace").text.splitlines()
    return [FrameTrace.from_json(json.loads(line)) for line in lines[1:]]


def _iou(a, b) -> float:
    return float(iou_cxcywh(xywh_to_cxcywh(np.asarray(a)), xywh_to_cxcywh(np.asarray(b)))[0])


@pytest.mark.parametrize("kind", ["array", "video"])
def test_reversed_frames_keep_their_indices(tmp_path, kind):
    n = REVERSE_CHUNK + 25  # more than one chunk
    frames = synthetic(n).frames
    if kind == "array":
        seq = Sequence.from_frames("clip", frames)
    else:
        from tracker_core.datasets import load_video

        path = tmp_path / "clip.mp4"
        write_video(frames, path, fps=25.0)
        seq = load_video(path)
    forward = dict(ordered_frames(seq, list(range(n))))
    assert sorted(forward) == list(range(n))
    down = list(ordered_frames(seq, list(range(n - 3, 1, -1))))
    assert [i for i, _ in down] == list(range(n - 3, 1, -1))
    for i, frame in down:  # each index carries the very frame the forward decode gives
        assert np.array_equal(frame, forward[i])
    assert [i for i, _ in ordered_frames(seq, [7])] == [7]


def test_backward_run_tracks_down_to_frame_zero(tmp_path):
    seq = synthetic(14, seed=3)
    path = tmp_path / "clip.mp4"
    write_video(seq.frames, path, fps=25.0)
    gt = seq.groundtruth
    with running_app(tmp_path / "data") as client:
        video = upload(client, path.read_bytes()).json()
        last = video["frames"] - 1
        r = client.post(
            "/api/runs",
            json={
                "video_id": video["id"],
                "box": [float(v) for v in gt[last]],
                "start_frame": last,
                "direction": "backward",
            },
        )
        assert r.status_code == 201, r.text
        run = r.json()
        assert run["direction"] == "backward" and run["tracker"] == "timr-mt"
        assert run["frames_total"] == last + 1 and run["end_frame"] == -1
        done = wait_for(client, run["id"], {"done", "failed"})
        assert done["status"] == "done" and done["frames_done"] == last + 1
        frames = _trace(client, run["id"])
        assert [f.index for f in frames] == list(range(last, -1, -1))
        assert frames[0].update is not None and frames[0].update.reason == "first_frame"
        # Each frame starts from the (refined) box of the frame after it.
        for prev, f in zip(frames, frames[1:], strict=False):
            assert np.allclose(f.start_box, prev.next_start)
        boxes = client.get(f"/api/runs/{run['id']}/boxes").json()
        assert boxes["start_frame"] == last and len(boxes["boxes"]) == last + 1
        events = client.get(f"/api/runs/{run['id']}/events")
        assert "frames_done" in events.text


def _zip(frames: np.ndarray) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for i, frame in enumerate(frames):
            ok, png = cv2.imencode(".png", cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
            assert ok
            zf.writestr(f"{i:04d}.png", png.tobytes())
    return buf.getvalue()


def test_backward_boxes_equal_a_forward_run_on_the_reversed_video(tmp_path):
    """CSRT is deterministic: tracking frames n-1..0 of a clip backward must give, frame
    for frame, what a forward run gives on the clip with its frames reversed."""
    seq = synthetic(16, seed=2)
    n, gt = len(seq.frames), seq.groundtruth
    with running_app(tmp_path) as client:
        plain = upload(client, _zip(seq.frames), "plain.zip").json()
        rev = upload(client, _zip(seq.frames[::-1]), "reversed.zip").json()
        box = [float(v) for v in gt[n - 1]]
        back = client.post(
            "/api/runs",
            json={
                "video_id": plain["id"],
                "box": box,
                "start_frame": n - 1,
                "direction": "backward",
                "tracker": "csrt",
            },
        ).json()
        fwd = client.post(
            "/api/runs", json={"video_id": rev["id"], "box": box, "tracker": "csrt"}
        ).json()
        wait_for(client, back["id"], {"done"})
        wait_for(client, fwd["id"], {"done"})
        b = {f.index: f.box_xywh() for f in _trace(client, back["id"])}
        f = {n - 1 - x.index: x.box_xywh() for x in _trace(client, fwd["id"])}
        assert sorted(b) == list(range(n)) and b == f
        # and they follow the ground truth of their own index
        assert np.median([_iou(b[i], gt[i]) for i in range(n)]) > 0.5
        track = client.get(f"/api/videos/{plain['id']}/track?format=json").json()["track"]
        assert [e["frame"] for e in track] == list(range(n))
        assert all(e["box"] == list(b[e["frame"]]) for e in track)


def test_csrt_run_through_the_peer_interface(tmp_path, media):
    with running_app(tmp_path) as client:
        video = upload(client, media["v12"]).json()
        r = client.post(
            "/api/runs",
            json={"video_id": video["id"], "box": media["box12"], "tracker": "csrt"},
        )
        assert r.status_code == 201, r.text
        run = wait_for(client, r.json()["id"], {"done", "failed"})
        assert run["status"] == "done" and run["tracker"] == "csrt"
        header = json.loads(client.get(f"/api/runs/{run['id']}/trace").text.splitlines()[0])
        assert header["header"]["mode"] == "csrt"
        frames = _trace(client, run["id"])
        assert [f.index for f in frames] == list(range(12))
        assert all(f.n_iterations == 0 and not f.failed for f in frames)
        gt = synthetic(12).groundtruth
        assert np.median([_iou(f.box_xywh(), gt[f.index]) for f in frames]) > 0.5
        # A correction of a CSRT run goes on with CSRT.
        fix = client.post(f"/api/runs/{run['id']}/correct", json={"frame": 6, "box": list(gt[6])})
        assert fix.status_code == 201 and fix.json()["tracker"] == "csrt"
        wait_for(client, fix.json()["id"], {"done"})
        bad = client.post(
            "/api/runs", json={"video_id": video["id"], "box": media["box12"], "tracker": "kcf"}
        )
        assert bad.status_code == 422


def test_backward_run_resumes_after_a_restart(tmp_path, media):
    with running_app(tmp_path) as client:
        video = upload(client, media["v12"]).json()
        gt = synthetic(12).groundtruth
        body = {
            "video_id": video["id"],
            "box": [float(v) for v in gt[11]],
            "start_frame": 11,
            "direction": "backward",
        }
        run_id = client.post("/api/runs", json=body).json()["id"]
        wait_for_frames(client, run_id, 3)
    with running_app(tmp_path) as client:
        stopped = client.get(f"/api/runs/{run_id}").json()
        assert stopped["status"] == "interrupted" and 3 <= stopped["frames_done"] < 12
        k = stopped["last_frame"]
        assert client.post(f"/api/runs/{run_id}/resume").status_code == 200
        done = wait_for(client, run_id, {"done"})
        assert done["resumed_at"] == [k] and done["frames_done"] == 12
        frames = _trace(client, run_id)
        assert [f.index for f in frames] == list(range(11, -1, -1))  # no frame twice
        at_k = next(f for f in frames if f.index == k)
        assert at_k.update is not None and at_k.update.reason == "first_frame"
