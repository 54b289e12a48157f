"""Rerun recordings of runs, read back with rerun-sdk's reader (``rerun.chunk.RrdReader``):
entity paths, timelines, iteration boxes per frame against the trace, probabilities that sum
to 1, candidates exactly on re-detection frames; live prefixes, resume, crash recovery,
deletion, the download endpoint and ``timr track --rrd``."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import warnings
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from rerun.chunk import RrdReader

from app.recording.recorder import (
    APPLICATION_ID,
    RecordingOptions,
    RunContext,
    TraceRecorder,
    action_label,
    matching_images,
    score_colors,
    write_recording,
)
from app.recording.viewer import offline_index
from app.settings import Settings
from tests.app.helpers import FAST, running_app, synthetic, upload, wait_for, wait_for_frames
from tracker_core import actions as act
from tracker_core.trace import (
    FrameTrace,
    IterationTrace,
    RecheckTrace,
    RedetectionTrace,
    TraceHeader,
    UpdateTrace,
    iter_trace,
)

W, H = 64, 48


# --------------------------------------------------------------------------- reading back


class Recording:
    """A recording read back through rerun-sdk's reader, chunk by chunk: every logged row
    (a dataframe query would keep one row per index value)."""

    def __init__(self, path: Path) -> None:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # a live prefix has no footer: "legacy format"
            self.chunks = list(RrdReader(str(path)).stream().to_chunks())
            self.store = RrdReader(str(path)).stream().collect()

    def entity_paths(self) -> set[str]:
        return set(self.store.schema().entity_paths())

    def timelines(self) -> set[str]:
        return {t for c in self.chunks for t in c.timeline_names}

    def rows(self, entity: str, component: str) -> list[dict[str, Any]]:
        """Temporal rows of one component that hold a value (Clear rows are left out), in
        ``step`` order."""
        out = []
        for chunk in self.chunks:
            if str(chunk.entity_path) != entity or chunk.is_static:
                continue
            for row in chunk.to_record_batch().to_pylist():
                value = row.get(component)
                if value is not None and len(value) > 0:
                    keys = ("frame", "step", "iter", "rerun.controls.RowId")
                    out.append({**{k: row.get(k) for k in keys}, "value": value})
        return sorted(out, key=lambda r: (r["step"], r["rerun.controls.RowId"]))


def read_store(path: Path) -> Recording:
    return Recording(path)


def rows(store: Recording, entity: str, component: str, index: str = "step") -> list[dict]:
    return store.rows(entity, component)


def per_frame_counts(entries: list[dict[str, Any]]) -> dict[int, int]:
    counts: dict[int, int] = {}
    for e in entries:
        counts[e["frame"]] = counts.get(e["frame"], 0) + 1
    return counts


def event_texts(store) -> list[tuple[int, str, str]]:
    return [
        (e["frame"], lvl["value"][0], e["value"][0])
        for e, lvl in zip(
            rows(store, "/events", "TextLog:text"),
            rows(store, "/events", "TextLog:level"),
            strict=True,
        )
    ]


def check_against_trace(store, frames: list[FrameTrace], header: TraceHeader) -> None:
    """The properties every recording must have, whatever made it."""
    assert {"frame", "step", "iter"} <= store.timelines()
    iterations = rows(store, "/video/iteration", "Boxes2D:centers")
    expected = {f.index: f.n_iterations for f in frames if f.n_iterations}
    assert per_frame_counts(iterations) == expected
    steps = [e["step"] for e in iterations]
    assert steps == sorted(steps) and len(set(steps)) == len(steps)  # one tick per iteration
    for e in iterations:
        assert e["iter"] < expected[e["frame"]]
    total = sum(f.n_iterations for f in frames)
    for group in header.group_names:
        probs = rows(store, f"/probabilities/{group}", "Scalars:scalars")
        assert len(probs) == total
        for p in probs:
            assert len(p["value"]) == len(header.action_names[header.group_names.index(group)])
            assert sum(p["value"]) == pytest.approx(1.0, abs=1e-5)
    candidates = rows(store, "/video/candidates", "Boxes2D:centers", index="frame")
    # a frame-wide search after a re-detection replaces its candidates (same frame, later)
    searched = {f.index: f.recheck or f.redetection for f in frames if f.redetection or f.recheck}
    assert {c["frame"] for c in candidates} == set(searched)
    for c in candidates:
        assert len(c["value"]) == len(searched[c["frame"]].candidates)
    images = rows(store, "/video/image", "EncodedImage:blob", index="frame")
    assert [i["frame"] for i in images] == [f.index for f in frames]
    finals = rows(store, "/video/box", "Boxes2D:centers", index="frame")
    assert [b["frame"] for b in finals] == [f.index for f in frames]
    for b, f in zip(finals, frames, strict=True):
        assert b["value"][0] == pytest.approx(f.box[:2].tolist(), abs=1e-3)
    confidence = rows(store, "/confidence/final", "Scalars:scalars", index="frame")
    assert [c["value"][0] for c in confidence] == pytest.approx([f.confidence for f in frames])
    n_iter = rows(store, "/iterations", "Scalars:scalars", index="frame")
    assert [int(c["value"][0]) for c in n_iter] == [f.n_iterations for f in frames]


# --------------------------------------------------------------------------- fake traces


def _softmax(x: np.ndarray) -> np.ndarray:
    e = np.exp(x - x.max(axis=-1, keepdims=True))
    return (e / e.sum(axis=-1, keepdims=True)).astype(np.float32)


def fake_run(
    mode: str = "mt", n: int = 8, redetect: tuple[int, ...] = (3, 4), seed: int = 0
) -> tuple[TraceHeader, list[FrameTrace]]:
    """A plausible trace without a tracker: frame 0 initialises (no iteration), re-detection
    on ``redetect`` (the second of them fails), updates on 0 and 5."""
    rng = np.random.default_rng(seed)
    names = act.action_names(mode)  # type: ignore[arg-type]
    groups = act.GROUP_NAMES if mode == "mt" else ("action",)
    header = TraceHeader(mode, names, groups, {}, {}, seed, source="fake")
    box = np.array([32.0, 24.0, 12.0, 16.0])
    frames = []
    for i in range(n):
        start = box.copy()
        its = []
        for _ in range(0 if i == 0 else int(rng.integers(1, 5))):
            p = _softmax(rng.normal(size=(len(groups), len(names[0]))))
            out = box + rng.normal(scale=0.5, size=4) * [1, 1, 0.1, 0.1]
            its.append(IterationTrace(box.copy(), p, tuple(int(a) for a in p.argmax(1)), out, 0.7))
            box = out
        rd = None
        if i in redetect:
            cand = box + rng.normal(scale=3, size=(16, 4)) * [1, 1, 0.1, 0.1]
            scores = rng.random(16).astype(np.float32)
            rd = RedetectionTrace(cand, scores, int(scores.argmax()), 1.5)
        up = None
        if i in (0, 5):
            up = UpdateTrace(
                "first_frame" if i == 0 else "periodic",
                "initial" if i == 0 else "long",
                1 if i == 0 else 5,
                81,
                20,
                50,
                (0.9, 0.5),
                (0.7, 0.3),
                0.1,
                0 if i == 0 else 2,  # later updates trained beside tracking (update_lag)
            )
        failed = i == redetect[-1] if redetect else False
        frames.append(
            FrameTrace(i, start, tuple(its), box.copy(), 0.3 if failed else 0.8, failed, rd, up)
        )
    return header, frames


def fake_images(n: int) -> np.ndarray:
    rng = np.random.default_rng(1)
    return rng.integers(0, 255, size=(n, H, W, 3), dtype=np.uint8)


def _images(frames: np.ndarray):
    return iter(list(enumerate(frames)))


@pytest.mark.parametrize("mode", ["mt", "st"])
def test_recording_of_a_trace_reads_back_frame_by_frame(tmp_path, mode):
    header, frames = fake_run(mode)
    gt = np.full((8, 4), np.nan)
    gt[2] = [10, 10, 20, 20]
    context = RunContext("abcdef012345", "fake", groundtruth=gt, notes={2: ("a note",)})
    path = write_recording(tmp_path / "r.rrd", header, frames, _images(fake_images(8)), context)
    store = read_store(path)
    paths = store.entity_paths()
    expected = {
        "/video/image",
        "/video/start",
        "/video/iteration",
        "/video/box",
        "/video/groundtruth",
        "/video/candidates",
        "/confidence/final",
        "/confidence/iteration",
        "/confidence/threshold",
        "/iterations",
        "/events",
        "/update/transform_loss",
        "/update/confidence_loss",
    } | {f"/probabilities/{g}" for g in header.group_names}
    assert expected <= paths, expected - paths
    check_against_trace(store, frames, header)
    assert [g["frame"] for g in rows(store, "/video/groundtruth", "Boxes2D:centers", "frame")] == [
        2
    ]
    events = event_texts(store)
    assert any(f == 2 and t == "a note" for f, _, t in events)
    assert any(f == 4 and lvl == "ERROR" and "failure" in t for f, lvl, t in events)
    assert {f for f, lvl, t in events if "re-detection" in t} == {3, 4}
    updates = [(f, t) for f, _, t in events if "model update" in t]
    assert [f for f, _ in updates] == [0, 5] and "0.900 -> 0.500" in updates[0][1]
    assert "collected 2 frames earlier" in updates[1][1] and "earlier" not in updates[0][1]
    labels = rows(store, "/video/iteration", "Boxes2D:labels")
    first = next(f for f in frames if f.n_iterations)
    assert labels[0]["value"][0] == f"1: {action_label(header, first.iterations[0].actions)}"


@pytest.mark.parametrize(
    "field, entity", [("tracked_box", "refined"), ("predicted_box", "predicted")]
)
def test_optional_boxes_show_on_their_frames_only(tmp_path, field, entity):
    """The refined box of a regressed frame (``tracked_box``) and the motion prior's search
    start (``predicted_box``) show on the frames that have one; on the frames between,
    they are cleared."""
    header, frames = fake_run(n=6, redetect=())
    having = {1, 2, 4}
    frames = [
        dataclasses.replace(f, **{field: f.box + [1.0, -1.0, 0.5, 0.5]}) if f.index in having else f
        for f in frames
    ]
    context = RunContext("abcdef012345")
    path = write_recording(tmp_path / "r.rrd", header, frames, _images(fake_images(6)), context)
    store = read_store(path)
    check_against_trace(store, frames, header)
    shown = rows(store, f"/video/{entity}", "Boxes2D:centers", "frame")
    assert [r["frame"] for r in shown] == sorted(having)
    for r in shown:
        box = getattr(frames[r["frame"]], field)
        assert box is not None and r["value"][0] == pytest.approx(box[:2].tolist(), abs=1e-3)
    cleared = {e["frame"] for e in rows(store, f"/video/{entity}", "Clear:is_recursive", "frame")}
    assert cleared == {3, 5}  # the plain frames after one that had it


def test_rechecks_show_their_candidates_and_say_what_they_did(tmp_path):
    """A recheck's candidates show on its frame (cleared on the next plain frame), and the
    event log says whether it moved the box, confirmed it or found nothing."""
    header, frames = fake_run(n=7, redetect=())
    cand = np.array([[20.0, 20.0, 10.0, 10.0], [40.0, 24.0, 10.0, 10.0]])

    def rechecked(f, chosen, confirmed, online=(0.9, 0.95), reference=(0.3, 0.92)):
        rc = RecheckTrace(cand, np.float32(online), np.float32(reference), chosen, 2.0, confirmed)
        return dataclasses.replace(f, reference_confidence=0.2, recheck=rc)

    frames[2] = rechecked(frames[2], 1, False)
    frames[4] = rechecked(frames[4], -1, True)
    # the reference accepts nothing: the online model scored nothing (NaN)
    frames[5] = rechecked(frames[5], -1, False, (np.nan, np.nan), (0.3, 0.6))
    frames[6] = dataclasses.replace(
        frames[5], index=6, recheck=dataclasses.replace(frames[5].recheck, sightings=1)
    )
    path = write_recording(
        tmp_path / "r.rrd", header, frames, _images(fake_images(7)), RunContext("abcdef012345")
    )
    store = read_store(path)
    check_against_trace(store, frames, header)
    cleared = {e["frame"] for e in rows(store, "/video/candidates", "Clear:is_recursive", "frame")}
    assert cleared == {3}
    said = {f: (lvl, t) for f, lvl, t in event_texts(store) if "recheck" in t}
    assert set(said) == {2, 4, 5, 6}
    assert "kept the box (sighting 1 in a row elsewhere): a candidate" in said[6][1]
    assert said[2][0] == "WARN" and "moved the box to a candidate at confidence 0.950" in said[2][1]
    assert "confirmed the box" in said[4][1] and "kept the box" in said[5][1]
    assert "confidence not scored, reference 0.600" in said[5][1]
    assert "doubted the box (0.200)" in said[2][1]


def test_a_frame_wide_search_shows_its_candidates_and_says_what_it_found(tmp_path):
    header, frames = fake_run(n=5, redetect=(2, 3))
    cand = np.array([[20.0, 20.0, 10.0, 10.0], [40.0, 24.0, 10.0, 10.0]])
    for f, chosen in ((2, -1), (3, 1)):
        online = np.float32([np.nan, 0.9 if chosen >= 0 else np.nan])
        rc = RecheckTrace(
            cand, online, np.float32([0.3, 0.95 if chosen >= 0 else 0.6]), chosen, np.inf
        )
        frames[f] = dataclasses.replace(frames[f], recheck=rc)
    path = write_recording(
        tmp_path / "r.rrd", header, frames, _images(fake_images(5)), RunContext("abcdef012345")
    )
    store = read_store(path)
    check_against_trace(store, frames, header)
    said = {f: (lvl, t) for f, lvl, t in event_texts(store) if "frame-wide" in t}
    assert set(said) == {2, 3}
    assert (
        said[2] == ("INFO", said[2][1])
        and "found nothing; best a candidate at confidence not scored, reference 0.600"
        in said[2][1]
    )
    assert (
        said[3][0] == "WARN"
        and "found the target at a candidate at confidence 0.900, reference 0.950" in said[3][1]
    )


def test_a_flushed_prefix_of_a_live_recording_is_readable(tmp_path):
    header, frames = fake_run(n=6)
    images = fake_images(6)
    path = tmp_path / "live.rrd"
    recorder = TraceRecorder(
        path, header, RunContext("abcdef012345"), RecordingOptions(flush_seconds=0.0)
    )
    for ft in frames[:4]:
        recorder.log_frame(ft, images[ft.index])
    prefix = tmp_path / "prefix.rrd"
    prefix.write_bytes(path.read_bytes()[: recorder.complete_bytes])
    recorder.log_frame(frames[4], images[4])
    recorder.close()
    check_against_trace(read_store(prefix), frames[:4], header)
    check_against_trace(read_store(path), frames[:5], header)


def _native_threads() -> int:
    return len(os.listdir("/proc/self/task"))


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="counts threads in /proc")
def test_recordings_leave_no_native_threads_behind(tmp_path):
    """rerun-sdk 0.41 kept 2 native threads per closed stream, and 2 more for the blueprint
    stream ``save(default_blueprint=)`` makes: a server had 232 threads after 112 runs. Each
    recording still carries its blueprint."""
    header, frames = fake_run(n=3)

    def record(i: int) -> Path:
        path = tmp_path / f"r{i}.rrd"
        write_recording(path, header, frames, _images(fake_images(3)), RunContext(f"abcdef{i:06d}"))
        return path

    record(0)  # the first one starts rerun's shared runtime
    before = _native_threads()
    paths = [record(i) for i in range(1, 9)]
    assert _native_threads() <= before  # 8 more recordings, not 16 or 32 more threads
    for path in paths:
        (bp,) = RrdReader(str(path)).blueprints()
        assert (bp.kind, bp.application_id) == ("blueprint", APPLICATION_ID)
        check_against_trace(read_store(path), frames, header)


def test_helpers_pair_images_colour_scores_and_name_actions():
    _, frames = fake_run(n=4)
    stream = iter([(0, np.zeros(1)), (2, np.ones(1)), (3, np.ones(1))])
    paired = [
        (ft.index, None if im is None else float(im[0]))
        for ft, im in matching_images(frames, stream)
    ]
    assert paired == [(0, 0.0), (1, None), (2, 1.0), (3, 1.0)]
    colors = score_colors(np.array([0.0, 0.5, 1.0, np.nan], dtype=np.float32))
    assert colors[0].tolist()[:2] == [255, 0] and colors[2].tolist()[:2] == [0, 255]
    assert colors[3].tolist() == colors[0].tolist()  # NaN reads as the worst score
    mt = TraceHeader("mt", act.action_names("mt"), act.GROUP_NAMES, {}, {}, 0)
    assert action_label(mt, (0, 1, 2)) == "left+down"
    assert action_label(mt, (2, 2, 2)) == "none"
    st = TraceHeader("st", act.action_names("st"), ("action",), {}, {}, 0)
    assert action_label(st, (10,)) == "stop"


def test_viewer_index_is_made_offline_and_takes_same_origin_paths():
    html = (
        b'<!doctype html><html><head><link rel="preconnect" href="https://fonts.googleapis.com" '
        b'/>\n<link href="https://fonts.googleapis.com/css2?family=Inter" rel="stylesheet" />'
        b"</head><body></body></html>"
    )
    out = offline_index(html).decode()
    assert "fonts.googleapis" not in out
    assert "window.location.origin + u" in out and out.index("<script>") > out.index("<head>")


def test_tracker_core_does_not_import_rerun():
    code = (
        "import sys, tracker_core.runner, tracker_core.trace, tracker_core.evaluation; "
        "assert 'rerun' not in sys.modules and 'app' not in sys.modules, sorted(sys.modules)"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=Path(__file__).parents[2])


def test_the_cli_imports_rerun_and_the_web_stack_only_when_asked():
    code = (
        "import sys, app.cli; "
        "assert not {'rerun', 'fastapi', 'viser'} & set(sys.modules), sorted(sys.modules)"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=Path(__file__).parents[2])


# --------------------------------------------------------------------------- the app


def _settings_overrides() -> dict[str, Any]:
    names = {f.name for f in dataclasses.fields(Settings)}
    return {"viser_port": 0} if "viser_port" in names else {}


def _trace_frames(client, run_id: str) -> tuple[TraceHeader, list[FrameTrace]]:
    lines = client.get(f"/api/runs/{run_id}/trace").text.splitlines()
    header = TraceHeader.from_json(json.loads(lines[0])["header"])
    return header, [FrameTrace.from_json(json.loads(x)) for x in lines[1:]]


def _download(client, run_id: str, tmp_path: Path, name: str = "dl.rrd"):
    resp = client.get(f"/api/runs/{run_id}/recording.rrd")
    assert resp.status_code == 200, resp.text
    assert resp.headers["content-disposition"] == f'attachment; filename="{run_id}.rrd"'
    path = tmp_path / name
    path.write_bytes(resp.content)
    return resp, read_store(path)


def test_run_recording_follows_the_trace_and_goes_with_the_run(tmp_path, media):
    with running_app(tmp_path / "data", **_settings_overrides()) as client:
        services = client.app.state.services
        services.runs.recordings.options = RecordingOptions(flush_seconds=0.0)
        video = upload(client, media["v12"]).json()
        body = {"video_id": video["id"], "box": media["box12"], "max_frames": 4}
        first = client.post("/api/runs", json=body).json()
        queued = client.post("/api/runs", json={**body, "max_frames": 1}).json()
        waiting = client.get(f"/api/runs/{queued['id']}/recording.rrd")  # behind the first
        assert waiting.status_code == 409 and "no frames" in waiting.json()["detail"]
        page = client.get(f"/runs/{queued['id']}/rerun")
        assert page.status_code == 200 and "no frames yet" in page.text
        wait_for_frames(client, first["id"], 2)
        live = client.get(f"/api/runs/{first['id']}/recording.rrd")
        if live.headers["x-recording-state"] == "live":  # else it ended in between
            (tmp_path / "live.rrd").write_bytes(live.content)
            assert (
                len(
                    rows(
                        read_store(tmp_path / "live.rrd"), "/video/box", "Boxes2D:centers", "frame"
                    )
                )
                >= 2
            )
        wait_for(client, first["id"], {"done"})
        resp, store = _download(client, first["id"], tmp_path)
        assert resp.headers["x-recording-state"] == "complete"
        header, frames = _trace_frames(client, first["id"])
        assert len(frames) == 4
        check_against_trace(store, frames, header)
        run_dir = tmp_path / "data" / "runs" / first["id"]
        assert {"recording.rrd", "recording.json"} <= {p.name for p in run_dir.iterdir()}
        assert not (run_dir / "recording.partial.rrd").exists()
        assert client.get("/api/runs/0123456789abcdef/recording.rrd").status_code == 404
        assert client.get("/api/runs/NOT-AN-ID/recording.rrd").status_code == 422
        wait_for(client, queued["id"], {"done"})
        assert client.delete(f"/api/runs/{first['id']}").status_code == 204
        assert not run_dir.exists()
        gone = client.get(f"/api/runs/{first['id']}/recording.rrd")
        assert gone.status_code == 404 and gone.json()["detail"].endswith("not found")


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="counts threads in /proc")
def test_a_server_keeps_its_thread_count_across_runs(tmp_path, media):
    with running_app(tmp_path / "data", **_settings_overrides()) as client:
        video = upload(client, media["v12"]).json()
        body = {"video_id": video["id"], "box": media["box12"], "max_frames": 2}

        def run() -> None:
            run_id = client.post("/api/runs", json=body).json()["id"]
            wait_for(client, run_id, {"done"}, timeout=300)  # the first one imports torch
            assert _download(client, run_id, tmp_path)[0].status_code == 200

        run()  # the worker, the recorder's runtime
        before = _native_threads()
        for _ in range(6):
            run()
        assert _native_threads() <= before + 1, (before, _native_threads())


def test_resumed_and_crashed_runs_get_a_recording_rebuilt_from_the_trace(tmp_path, media):
    with running_app(tmp_path / "data", **_settings_overrides()) as client:
        video = upload(client, media["v12"]).json()
        body = {"video_id": video["id"], "box": media["box12"], "max_frames": 5}
        run = client.post("/api/runs", json=body).json()
        wait_for_frames(client, run["id"], 2)
        client.post(f"/api/runs/{run['id']}/cancel")
        assert wait_for(client, run["id"], {"cancelled", "done"})["status"] == "cancelled"
        _, store = _download(client, run["id"], tmp_path, "cancelled.rrd")
        header, frames = _trace_frames(client, run["id"])
        check_against_trace(store, frames, header)  # a clean stop finishes the recording
        assert client.post(f"/api/runs/{run['id']}/resume").status_code == 200
        wait_for(client, run["id"], {"done"})
        header, frames = _trace_frames(client, run["id"])
        assert [f.index for f in frames] == list(range(5))
        _, store = _download(client, run["id"], tmp_path, "resumed.rrd")
        check_against_trace(store, frames, header)
        k = client.get(f"/api/runs/{run['id']}").json()["resumed_at"][-1]
        assert any(f == k and "resumed on frame" in t for f, _, t in event_texts(store))
        # A crash mid-run: a torn partial file, no finished recording, no freshness record.
        run_dir = tmp_path / "data" / "runs" / run["id"]
        good = (run_dir / "recording.rrd").read_bytes()
        (run_dir / "recording.rrd").unlink()
        (run_dir / "recording.json").unlink()
        (run_dir / "recording.partial.rrd").write_bytes(good[: len(good) // 2])
        _, store = _download(client, run["id"], tmp_path, "rebuilt.rrd")
        check_against_trace(store, frames, header)
        assert not (run_dir / "recording.partial.rrd").exists()
        # Stale: made from another trace than the one on disk.
        meta = json.loads((run_dir / "recording.json").read_text())
        (run_dir / "recording.json").write_text(json.dumps({**meta, "trace_bytes": 1}))
        (run_dir / "recording.rrd").write_bytes(b"garbage")
        _, store = _download(client, run["id"], tmp_path, "restale.rrd")
        check_against_trace(store, frames, header)


def _otb_folder(root: Path, n: int) -> Path:
    seq = synthetic(n)
    folder = root / "Clip"
    (folder / "img").mkdir(parents=True)
    for i, frame in enumerate(seq.frames):
        cv2.imwrite(
            str(folder / "img" / f"{i + 1:04d}.jpg"), cv2.cvtColor(frame, cv2.COLOR_RGB2BGR)
        )
    lines = [
        ",".join(f"{v + (1 if j < 2 else 0):.2f}" for j, v in enumerate(b)) for b in seq.groundtruth
    ]
    (folder / "groundtruth_rect.txt").write_text("\n".join(lines) + "\n")
    return folder


def test_timr_track_rrd_writes_a_recording(tmp_path, capsys, monkeypatch):
    from app import cli
    from tracker_core.runner import create_tracker

    # The real tracker with the app tests' light settings (the thesis ones take ~50 s here).
    monkeypatch.setattr(
        cli,
        "create_tracker",
        lambda mode, weights, seed, params, backbone: create_tracker(
            mode, weights, seed, FAST, backbone
        ),
    )
    main = cli.main

    folder = _otb_folder(tmp_path, 3)
    rrd = tmp_path / "run.rrd"
    out = tmp_path / "out"
    args = ["track", str(folder), "--max-frames", "3", "--out", str(out), "--rrd", str(rrd)]
    assert main([*args, "--quiet"]) == 0
    assert f"wrote {rrd}" in capsys.readouterr().out
    header, frames = None, []
    for item in iter_trace(out / "trace.jsonl"):
        if isinstance(item, TraceHeader):
            header = item
        else:
            frames.append(item)
    assert header is not None
    store = read_store(rrd)
    check_against_trace(store, frames, header)
    gt = rows(store, "/video/groundtruth", "Boxes2D:centers", "frame")
    assert [g["frame"] for g in gt] == [0, 1, 2]  # the dataset's ground truth
