"""The segment workflow through the API: keyframe edits re-track only their neighbouring
segments, interpolation, review and accept, restarts mid re-track, concurrent editors."""

from __future__ import annotations

import csv
import io
import threading
import time

import httpx
import numpy as np
import pytest

from app.annotation.review import REASON_NAMES
from tests.app.helpers import app_settings, running_app, serve, synthetic, upload, wait_idle
from tracker_core.synthetic import write_video

N = 30


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    seq = synthetic(N, seed=4)
    path = tmp_path_factory.mktemp("clip") / "clip.mp4"
    write_video(seq.frames, path, fps=25.0)
    return path.read_bytes(), seq.groundtruth


def _gt(gt, f) -> list[float]:
    return [float(v) for v in gt[f]]


def _csv_rows(client, video_id: str) -> dict[int, str]:
    text = client.get(f"/api/videos/{video_id}/track?format=csv").text
    lines = text.splitlines()
    assert lines[0] == "frame,x,y,w,h,source,run"
    return {int(line.split(",")[0]): line for line in lines[1:]}


def test_keyframe_edits_retrack_only_their_neighbouring_segments(tmp_path, clip):
    data, gt = clip
    with running_app(tmp_path) as client:
        video = upload(client, data).json()
        vid = video["id"]
        assert client.get(f"/api/videos/{vid}/workflow").status_code == 404
        assert client.get(f"/api/videos/{vid}/segments").json()["workflow"] is False
        wf = client.put(f"/api/videos/{vid}/workflow", json={"tracker": "csrt"})
        assert wf.status_code == 200 and wf.json()["revision"] == 0
        assert client.get(f"/api/videos/{vid}/segments").json()["workflow"] is True
        r = client.post(f"/api/videos/{vid}/keyframes", json={"frame": 0, "box": _gt(gt, 0)})
        assert r.status_code == 201, r.text
        assert r.json()["revision"] == 1
        assert [(s["start_frame"], s["end_frame"]) for s in r.json()["retracked"]] == [(0, N)]
        r = client.post(f"/api/videos/{vid}/keyframes", json={"frame": 20, "box": _gt(gt, 20)})
        assert [(s["start_frame"], s["end_frame"]) for s in r.json()["retracked"]] == [
            (0, 20),
            (20, N),
        ]
        segs = wait_idle(client, vid)["segments"]
        assert [(s["start_frame"], s["end_frame"], s["state"]) for s in segs] == [
            (0, 20, "done"),
            (20, N, "done"),
        ]
        first = segs[0]
        assert first["forward_run"] and first["backward_run"] and first["tracker"] == "csrt"
        assert first["frames_done"] == first["frames_total"] == 40
        assert segs[1]["backward_run"] is None  # the tail: forward only
        before = _csv_rows(client, vid)
        assert sorted(before) == list(range(N))
        sources = {f: line.split(",")[5] for f, line in before.items()}
        assert sources[0] == sources[20] == "user"
        assert set(sources[f] for f in range(1, 20)) <= {"merged", "forward", "backward"}
        assert {sources[f] for f in range(21, N)} == {"forward"}
        # Add a keyframe at 10: only the segment 0-20 is re-tracked; 20.. is unchanged.
        r = client.post(f"/api/videos/{vid}/keyframes", json={"frame": 10, "box": _gt(gt, 10)})
        split = r.json()["retracked"]
        assert [(s["start_frame"], s["end_frame"]) for s in split] == [(0, 10), (10, 20)]
        # One new pass per side: 0-10 keeps the forward pass from 0 and 10-20 the backward
        # pass from 20 (they already traced those frames); the other two are new.
        assert split[0]["forward_run"] == first["forward_run"]
        assert split[1]["backward_run"] == first["backward_run"]
        assert split[0]["frames_total"] == split[1]["frames_total"] == 20  # 10 + 10 frames
        assert split[0]["backward_run"] not in (first["forward_run"], first["backward_run"])
        assert split[1]["forward_run"] not in (first["forward_run"], first["backward_run"])
        segs2 = wait_idle(client, vid)["segments"]
        assert segs2[-1]["id"] == segs[1]["id"]  # the tail segment is the same one
        assert [(s["state"], s["frames_done"], s["frames_total"]) for s in segs2[:2]] == [
            ("done", 20, 20),
            ("done", 20, 20),
        ]
        after = _csv_rows(client, vid)
        assert all(after[f] == before[f] for f in range(20, N))  # byte for byte
        # The forward boxes before frame 10 are the very ones the annotator saw.
        fwd = client.get(f"/api/runs/{first['forward_run']}/boxes").json()["boxes"]
        assert len(fwd) == 20  # the whole run is kept, 0-10 reads its first 10 frames
        # Replaced segments' runs that no new segment took over are gone.
        old_ids = {s["forward_run"] for s in segs2} | {s["backward_run"] for s in segs2}
        for run in client.get("/api/runs", params={"video_id": vid}).json():
            assert run["id"] in old_ids
        # Correct keyframe 20's box (a correction of a keyframe): 10-20 and the tail
        # re-track, 0-10 does not.
        moved_box = [v + 2.0 for v in _gt(gt, 20)]
        r = client.post(f"/api/videos/{vid}/keyframes", json={"frame": 20, "box": moved_box})
        assert [(s["start_frame"], s["end_frame"]) for s in r.json()["retracked"]] == [
            (10, 20),
            (20, N),
        ]
        wait_idle(client, vid)
        again = _csv_rows(client, vid)
        assert all(again[f] == after[f] for f in range(0, 11))
        assert again[20].split(",")[1:5] == [repr(v) for v in moved_box]
        # Move keyframe 10 to 5, then delete it: its segments re-track, others stay.
        r = client.patch(f"/api/videos/{vid}/keyframes/10", json={"frame": 5})
        assert r.status_code == 200, r.text
        assert [(s["start_frame"], s["end_frame"]) for s in r.json()["retracked"]] == [
            (0, 5),
            (5, 20),
        ]
        assert [k["frame"] for k in r.json()["keyframes"]] == [0, 5, 20]
        wait_idle(client, vid)
        moved = _csv_rows(client, vid)
        assert all(moved[f] == again[f] for f in range(20, N))
        r = client.delete(f"/api/videos/{vid}/keyframes/5")
        assert r.status_code == 200
        assert [(s["start_frame"], s["end_frame"]) for s in r.json()["retracked"]] == [(0, 20)]
        assert client.delete(f"/api/videos/{vid}/keyframes/5").status_code == 404
        wait_idle(client, vid)
        # the tracked boxes follow the target
        track = client.get(f"/api/videos/{vid}/track?format=json").json()["track"]
        ious = [_iou(e["box"], gt[e["frame"]]) for e in track]
        assert np.median(ious) > 0.5


def _iou(a, b) -> float:
    from app.annotation.merge import iou

    return iou(tuple(a), tuple(float(v) for v in b))


def test_interpolated_segment_and_stale_revision(tmp_path, clip):
    data, gt = clip
    with running_app(tmp_path) as client:
        vid = upload(client, data).json()["id"]
        client.put(f"/api/videos/{vid}/workflow", json={"tracker": "csrt"})
        a, b = [10.0, 20.0, 30.0, 40.0], [40.0, 30.0, 20.0, 50.0]
        client.post(f"/api/videos/{vid}/keyframes", json={"frame": 4, "box": a})
        r = client.post(f"/api/videos/{vid}/keyframes", json={"frame": 8, "box": b})
        rev = r.json()["revision"]
        segs = wait_idle(client, vid)["segments"]
        assert [(s["start_frame"], s["end_frame"]) for s in segs] == [(-1, 4), (4, 8), (8, N)]
        assert segs[0]["forward_run"] is None and segs[0]["backward_run"]  # the head
        mid = segs[1]
        r = client.patch(f"/api/videos/{vid}/segments/{mid['id']}", json={"method": "interpolate"})
        assert r.status_code == 200 and r.json()["state"] == "interpolated"
        assert r.json()["forward_run"] is None
        rows = list(
            csv.DictReader(io.StringIO(client.get(f"/api/videos/{vid}/track?format=csv").text))
        )
        by = {int(row["frame"]): row for row in rows}
        # hand-computed: frame 6 is half way from a to b
        assert [float(by[6][k]) for k in "xywh"] == [25.0, 25.0, 25.0, 45.0]
        assert [float(by[5][k]) for k in "xywh"] == [17.5, 22.5, 27.5, 42.5]
        assert by[5]["source"] == by[7]["source"] == "interpolated" and by[5]["run"] == ""
        assert by[4]["source"] == "user" and by[2]["source"] == "backward"
        # a split interpolated segment stays interpolated
        r = client.post(
            f"/api/videos/{vid}/keyframes", json={"frame": 6, "box": [25.0, 25.0, 25.0, 45.0]}
        )
        assert {s["state"] for s in r.json()["retracked"]} == {"interpolated"}
        # an edit against an old revision is refused, and changes nothing
        stale = client.post(
            f"/api/videos/{vid}/keyframes",
            json={"frame": 12, "box": a, "expected_revision": rev},
        )
        assert stale.status_code == 409
        assert [k["frame"] for k in client.get(f"/api/videos/{vid}/keyframes").json()] == [4, 6, 8]
        # bad input
        assert client.patch(f"/api/videos/{vid}/keyframes/4", json={}).status_code == 422
        assert client.patch(f"/api/videos/{vid}/keyframes/3", json={"frame": 2}).status_code == 404
        assert client.patch(f"/api/videos/{vid}/keyframes/4", json={"frame": 8}).status_code == 409
        r = client.post(f"/api/videos/{vid}/keyframes", json={"frame": N, "box": a})
        assert r.status_code == 422
        bad_box = {"frame": 3, "box": [1000.0, 0.0, 5.0, 5.0]}
        assert client.post(f"/api/videos/{vid}/keyframes", json=bad_box).status_code == 422
        assert (
            client.patch(
                f"/api/videos/{vid}/segments/{mid['id']}", json={"method": "spline"}
            ).status_code
            == 422
        )
        assert client.get(f"/api/videos/{vid}/segments/0000000000000000").status_code in (404, 405)
        assert client.post(f"/api/videos/{vid}/review/{N + 5}/accept").status_code == 422


def test_review_list_and_accept(tmp_path, clip):
    data, gt = clip
    with running_app(tmp_path) as client:
        vid = upload(client, data).json()["id"]
        assert client.get(f"/api/videos/{vid}/review").status_code == 404  # no workflow yet
        # TIMR (the tests' fast settings) gives confidences; a wrong keyframe on 25 makes
        # the passes of 0-25 disagree.
        client.post(f"/api/videos/{vid}/keyframes", json={"frame": 0, "box": _gt(gt, 0)})
        client.post(
            f"/api/videos/{vid}/keyframes", json={"frame": 25, "box": [5.0, 60.0, 30.0, 40.0]}
        )
        wait_idle(client, vid, 300)
        body = client.get(f"/api/videos/{vid}/review").json()
        items = body["items"]
        assert not body["busy"] and items
        assert [i["score"] for i in items] == sorted((i["score"] for i in items), reverse=True)
        assert all(
            i["frame"] not in (0, 25) and i["first"] <= i["frame"] <= i["last"] for i in items
        )
        assert set().union(*(i["reasons"] for i in items)) <= REASON_NAMES
        top = items[0]["frame"]
        r = client.post(f"/api/videos/{vid}/review/{top}/accept")
        assert r.status_code == 201, r.text
        keys = {k["frame"]: k["box"] for k in r.json()["keyframes"]}
        assert top in keys and keys[top] == items[0]["box"]
        wait_idle(client, vid, 300)
        after = client.get(f"/api/videos/{vid}/review").json()["items"]
        assert top not in [i["frame"] for i in after]


def _one_segment(client, data: bytes, gt) -> tuple[str, dict]:
    """A new video with keyframes on its first and last frames: (its id, the segment)."""
    vid = upload(client, data).json()["id"]
    client.post(f"/api/videos/{vid}/keyframes", json={"frame": 0, "box": _gt(gt, 0)})
    r = client.post(f"/api/videos/{vid}/keyframes", json={"frame": N - 1, "box": _gt(gt, N - 1)})
    return vid, r.json()["retracked"][0]


def test_restart_in_the_middle_of_a_retrack(tmp_path, clip):
    data, gt = clip
    with running_app(tmp_path) as client:
        vid, seg = _one_segment(client, data, gt)
        deadline = time.monotonic() + 60
        while client.get(f"/api/runs/{seg['forward_run']}").json()["frames_done"] < 3:
            assert time.monotonic() < deadline
            time.sleep(0.02)
    with running_app(tmp_path) as client:
        segs = client.get(f"/api/videos/{vid}/segments").json()
        assert not segs["busy"]
        state = segs["segments"][0]["state"]
        assert state == "interrupted", segs
        partial = client.get(f"/api/videos/{vid}/track?format=json").json()["track"]
        assert 3 <= len(partial) < N
        r = client.post(f"/api/videos/{vid}/segments/resume")
        assert r.status_code == 200 and r.json()["busy"]
        done = wait_idle(client, vid, 300)
        assert done["segments"][0]["state"] == "done"
        assert done["segments"][0]["id"] == seg["id"]
        fwd = client.get(f"/api/runs/{seg['forward_run']}").json()
        assert fwd["resumed_at"] and fwd["status"] == "done"
        track = client.get(f"/api/videos/{vid}/track?format=json").json()["track"]
        assert [e["frame"] for e in track] == list(range(N))


def test_a_correction_behind_the_running_tail_takes_its_frames_over(tmp_path, clip):
    """The sequential annotator's case: the tail's forward pass (TIMR) is past frame 12 when
    frame 10 is corrected. Frames 1-9 keep that run's boxes (the run is stopped, not
    re-run), only the backward pass from 10 and the new tail are queued, and the stopped
    run is neither a "cancelled" segment nor resumed by a segment resume."""
    data, gt = clip
    with running_app(tmp_path) as client:
        vid = upload(client, data).json()["id"]
        r = client.post(f"/api/videos/{vid}/keyframes", json={"frame": 0, "box": _gt(gt, 0)})
        tail = r.json()["retracked"][0]
        run_url = f"/api/runs/{tail['forward_run']}"
        deadline = time.monotonic() + 120
        while (client.get(run_url).json()["last_frame"] or 0) < 12:
            assert time.monotonic() < deadline
            time.sleep(0.02)
        seen = client.get(f"/api/videos/{vid}/track?format=json").json()["track"][1:10]
        r = client.post(f"/api/videos/{vid}/keyframes", json={"frame": 10, "box": _gt(gt, 10)})
        split = r.json()["retracked"]
        assert [(s["start_frame"], s["end_frame"]) for s in split] == [(0, 10), (10, N)]
        assert split[0]["forward_run"] == tail["forward_run"]
        assert split[1]["forward_run"] != tail["forward_run"]
        done = wait_idle(client, vid, 300)
        assert [s["state"] for s in done["segments"]] == ["done", "done"], done
        old = client.get(run_url).json()
        assert old["status"] in ("cancelled", "done") and old["frames_done"] >= 10
        if old["status"] == "cancelled":  # stopped past frame 10, not tracked to the end
            assert old["frames_done"] < N
        client.post(f"/api/videos/{vid}/segments/resume")
        assert client.get(run_url).json()["status"] == old["status"]  # not resumed
        forward = {e["frame"]: e["box"] for e in seen}
        boxes = client.get(f"{run_url}/boxes").json()["boxes"]
        assert len(boxes) == old["frames_done"]
        track = client.get(f"/api/videos/{vid}/track?format=json").json()["track"]
        assert [e["frame"] for e in track] == list(range(N))
        for e in track[1:10]:  # the same forward pass (cross-faded where the new backward
            assert _iou(e["box"], forward[e["frame"]]) > 0.5  # pass agrees with it)
            assert e["source"] in ("forward", "merged")


def test_accepting_a_forward_box_queues_only_the_backward_pass_to_it(tmp_path, clip):
    """Accepting a frame whose box is the forward pass's own: the segments on both sides
    take that run over (it went through the frame with that box), only the backward pass
    to the accepted frame is new, and every frame after it stays byte for byte. Making one
    of the two segments interpolated keeps the run its neighbour still uses."""
    data, gt = clip
    with running_app(tmp_path) as client:
        vid = upload(client, data).json()["id"]
        client.put(f"/api/videos/{vid}/workflow", json={"tracker": "csrt"})
        r = client.post(f"/api/videos/{vid}/keyframes", json={"frame": 0, "box": _gt(gt, 0)})
        tail = r.json()["retracked"][0]
        wait_idle(client, vid)
        before = _csv_rows(client, vid)
        assert before[15].split(",")[5] == "forward"
        r = client.post(f"/api/videos/{vid}/review/15/accept")
        assert r.status_code == 201, r.text
        split = r.json()["retracked"]
        assert [(s["start_frame"], s["end_frame"]) for s in split] == [(0, 15), (15, N)]
        assert split[0]["forward_run"] == split[1]["forward_run"] == tail["forward_run"]
        assert split[0]["backward_run"] not in (None, tail["forward_run"])
        assert split[1]["backward_run"] is None
        done = wait_idle(client, vid)["segments"]
        assert [(s["state"], s["frames_done"], s["frames_total"]) for s in done] == [
            ("done", 30, 30),  # 15 forward + 15 backward
            ("done", N - 15, N - 15),
        ]
        after = _csv_rows(client, vid)
        assert after[15].split(",")[1:5] == before[15].split(",")[1:5]  # now "user"
        assert all(after[f] == before[f] for f in range(16, N))  # byte for byte
        r = client.patch(
            f"/api/videos/{vid}/segments/{done[1]['id']}", json={"method": "interpolate"}
        )
        assert r.status_code == 200, r.text
        assert client.get(f"/api/runs/{tail['forward_run']}").status_code == 200
        track = client.get(f"/api/videos/{vid}/track?format=json").json()["track"]
        assert [e["frame"] for e in track] == list(range(N))
        assert {e["source"] for e in track[16:]} == {"interpolated"}


def test_cancel_and_resume_one_segment(tmp_path, clip):
    data, gt = clip
    with running_app(tmp_path) as client:
        vid, seg = _one_segment(client, data, gt)
        url = f"/api/videos/{vid}/segments/{seg['id']}"
        r = client.post(f"{url}/cancel")
        assert r.status_code == 200, r.text
        deadline = time.monotonic() + 60
        while (state := client.get(f"/api/videos/{vid}/segments").json()["segments"][0])[
            "state"
        ] != "cancelled":
            assert time.monotonic() < deadline, state
            time.sleep(0.02)
        assert state["frames_done"] < state["frames_total"]
        assert client.post(f"{url}/restart").status_code == 422
        assert client.post(f"/api/videos/{vid}/segments/{'0' * 16}/cancel").status_code == 404
        r = client.post(f"{url}/resume")
        assert r.status_code == 200 and r.json()["id"] == seg["id"], r.text
        done = wait_idle(client, vid, 300)
        assert done["segments"][0]["state"] == "done", done
        track = client.get(f"/api/videos/{vid}/track?format=json").json()["track"]
        assert [e["frame"] for e in track] == list(range(N))


def test_two_clients_editing_the_same_video(tmp_path, clip):
    data, gt = clip
    with serve(app_settings(tmp_path)) as url:
        with httpx.Client(base_url=url, timeout=60) as c:
            r = c.post("/api/videos?wait=true", files={"file": ("clip.mp4", data)})
            vid = r.json()["id"]
            c.put(f"/api/videos/{vid}/workflow", json={"tracker": "csrt"})
        errors: list[str] = []

        def editor(frames: list[int]) -> None:
            with httpx.Client(base_url=url, timeout=60) as c:
                for f in frames:
                    r = c.post(f"/api/videos/{vid}/keyframes", json={"frame": f, "box": _gt(gt, f)})
                    if r.status_code != 201:
                        errors.append(r.text)

        threads = [
            threading.Thread(target=editor, args=(list(range(start, N, 4)),)) for start in (0, 2)
        ]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert not errors
        with httpx.Client(base_url=url, timeout=60) as c:
            keys = [k["frame"] for k in c.get(f"/api/videos/{vid}/keyframes").json()]
            assert keys == list(range(0, N, 2))  # every edit of both clients kept
            wf = c.get(f"/api/videos/{vid}/workflow").json()
            assert wf["revision"] == len(keys)
            deadline = time.monotonic() + 120
            while (segs := c.get(f"/api/videos/{vid}/segments").json())["busy"]:
                assert time.monotonic() < deadline
                time.sleep(0.05)
            bounds = [(s["start_frame"], s["end_frame"]) for s in segs["segments"]]
            # exactly the segments the final keyframes imply, each tracked once
            assert bounds == [(k, k + 2) for k in keys[:-1]] + [(keys[-1], N)]
            assert all(s["state"] == "done" for s in segs["segments"])
            runs = c.get("/api/runs", params={"video_id": vid, "limit": 1000}).json()
            live = {r for s in segs["segments"] for r in (s["forward_run"], s["backward_run"]) if r}
            assert {r["id"] for r in runs} == live  # replaced segments left no runs behind
