"""The debugger's pure parts (geometry, trace reading, failures, iterations) and its
start-up wiring, without a browser. ``crafted_frames`` is shared with the browser tests."""

from __future__ import annotations

import dataclasses
import json
import math
import os
from types import SimpleNamespace

import numpy as np
import pytest

from app.db import RunOptions, RunRecord
from app.debugger.geometry import (
    FrameGeometry,
    clip_planes,
    cxcywh_to_xywh_array,
    iou_xywh,
    score_colors,
    segment_colors,
)
from app.debugger.model import (
    FailureCriteria,
    LiveTrace,
    find_failures,
    iteration_view,
    load_groundtruth,
    probability_html,
)
from app.debugger.render import MAX_CANDIDATES_DRAWN, SCORE_BINS, _draw_candidates, frame_text
from app.debugger.session import _run_label
from app.settings import Settings, default_viser_port
from tests.app.helpers import free_port, running_app
from tracker_core.trace import (
    FrameTrace,
    IterationTrace,
    RedetectionTrace,
    TraceHeader,
    TraceWriter,
    write_trace,
)

MT_ACTIONS = (("left", "right", "none"), ("up", "down", "none"), ("enlarge", "reduce", "none"))
HEADER = TraceHeader(
    mode="mt",
    action_names=MT_ACTIONS,
    group_names=("horizontal", "vertical", "scale"),
    params={"confidence_threshold": 0.5},
    model={},
    seed=0,
)


def _cxcywh(x: float, y: float, w: float, h: float) -> np.ndarray:
    return np.array([x + w / 2, y + h / 2, w, h], dtype=np.float64)


def crafted_frames(
    n: int = 12, low: int = 6, jump: int = 9, start: tuple[float, ...] = (20, 20, 30, 40)
) -> list[FrameTrace]:
    """A hand-made MT trace for a 160x120 clip: frame 0 initialises; every other frame has
    3 iterations that each move the box 2 px right and 1 px down; frame ``low`` fails with
    a 16-candidate re-detection; the box jumps 30 px at frame ``jump``."""
    x, y, w, h = start
    probs = np.array([[0.1, 0.8, 0.1], [0.2, 0.7, 0.1], [0.1, 0.1, 0.8]], dtype=np.float32)
    frames = []
    for i in range(n):
        if i == jump:
            x += 30.0
        its = []
        box = _cxcywh(x, y, w, h)
        if i > 0:
            for _ in range(3):
                out = box + np.array([2.0, 1.0, 0.0, 0.0])
                its.append(IterationTrace(box, probs, (1, 1, 2), out, 0.9))
                box = out
        red = None
        conf = 0.9
        if i == low:
            conf = 0.2
            rng = np.random.default_rng(i)
            cands = box[None, :] + rng.normal(0, 6, (16, 4)) * np.array([1, 1, 0.2, 0.2])
            scores = np.linspace(0.05, 0.45, 16).astype(np.float32)
            red = RedetectionTrace(cands, scores, 15, 1.0)
        frames.append(
            FrameTrace(
                index=i,
                start_box=_cxcywh(x, y, w, h),
                iterations=tuple(its),
                box=box,
                confidence=conf,
                failed=i == low,
                redetection=red,
            )
        )
        x, y = float(box[0] - w / 2), float(box[1] - h / 2)
    return frames


# --------------------------------------------------------------------------- geometry


@pytest.mark.parametrize("u, v", [(0, 0), (160, 120), (12.25, 99.5), (80, 60)])
def test_pixel_scene_round_trip(u, v):
    g = FrameGeometry(160, 120)
    assert g.to_pixel(*g.to_scene(u, v)) == pytest.approx((u, v))
    assert g.to_scene(80, 60) == (0.0, 0.0)  # the image node's centre


@pytest.mark.parametrize(
    "p0, p1, expected",
    [
        ((10, 20), (50, 80), (10, 20, 40, 60)),
        ((50, 80), (10, 20), (10, 20, 40, 60)),  # dragged up-left
        ((-10, -5), (30, 40), (0, 0, 30, 40)),  # clipped to the frame
        ((150, 100), (400, 300), (150, 100, 10, 20)),
    ],
)
def test_box_from_drag(p0, p1, expected):
    g = FrameGeometry(160, 120)
    start = (*g.to_scene(*p0), 0.0)
    end = (*g.to_scene(*p1), 0.0)
    assert g.box_from_drag(start, end) == pytest.approx(expected)


def test_tiny_drag_is_no_box():
    g = FrameGeometry(160, 120)
    assert g.box_from_drag((0, 0, 0), (1.0, 30.0, 0)) is None


def test_outline_segments():
    g = FrameGeometry(100, 50)
    seg = g.outline(np.array([[10, 5, 20, 10], [0, 0, 100, 50]]))
    assert seg.shape == (8, 2, 3)
    first = seg[:4]
    xs, ys = first[..., 0] + 50, first[..., 1] + 25
    assert (xs.min(), xs.max(), ys.min(), ys.max()) == (10, 30, 5, 15)
    assert np.all(seg[..., 2] < 0)  # in front of the image, towards the camera
    assert np.allclose(first[:, 1], np.roll(first[:, 0], -1, axis=0))  # a closed loop


def test_camera_distance_fits_both_sides():
    g = FrameGeometry(640, 480)
    fov = math.radians(20)
    tall = g.camera_distance(0.5, fov, margin=1.0)  # a narrow canvas: width decides
    wide = g.camera_distance(3.0, fov, margin=1.0)  # a wide canvas: height decides
    assert wide == pytest.approx(240 / math.tan(fov / 2))
    assert tall == pytest.approx(320 / (math.tan(fov / 2) * 0.5))


@pytest.mark.parametrize("size", [(160, 120), (640, 480), (1920, 1080), (3840, 2160), (1080, 1920)])
@pytest.mark.parametrize("aspect", [0.5, 1.195, 1.4, 3.0])
def test_clip_planes_keep_every_frame_size_visible(size, aspect):
    """The fitted frame lies between the planes, with room to zoom in and out (viser's
    default far plane, 1000, clipped everything taller than ~340 px)."""
    d = FrameGeometry(*size).camera_distance(aspect, math.radians(20))
    near, far = clip_planes(d)
    assert near <= d / 50 and far >= 10 * d
    assert d / near * 2**-24 * d < 0.25  # depth resolution at the frame (px) < overlay gap / 2
    assert clip_planes(d, 30 * d)[1] >= 300 * d  # zoomed out: the far plane follows


def test_iou_and_colours():
    assert iou_xywh((0, 0, 10, 10), (0, 0, 10, 10)) == 1.0
    assert iou_xywh((0, 0, 10, 10), (5, 0, 10, 10)) == pytest.approx(50 / 150)
    assert iou_xywh((0, 0, 10, 10), (20, 0, 10, 10)) == 0.0
    assert iou_xywh((0, 0, 10, 10), (np.nan, 0, 10, 10)) == 0.0
    c = score_colors(np.array([0.0, 0.5, 1.0, np.nan]))
    assert c.dtype == np.uint8 and c.shape == (4, 3)
    assert c[0, 2] > c[0, 0] and c[2, 0] > c[2, 2]  # blue low, red high
    assert segment_colors(c).shape == (16, 2, 3)
    assert np.allclose(cxcywh_to_xywh_array(np.array([[10, 20, 4, 6]])), [[8, 17, 4, 6]])


# --------------------------------------------------------------------------- trace


def test_live_trace_reads_growth_and_rewrites(tmp_path):
    path = tmp_path / "trace.jsonl"
    frames = crafted_frames(6)
    live = LiveTrace(path)
    assert not live.refresh() and live.frames == {}
    writer = TraceWriter(path, HEADER)
    writer.write(frames[0])
    assert live.refresh() and live.indices == [0] and live.threshold == 0.5
    with path.open("a") as fh:  # half a line: left for the next poll
        line = json.dumps(frames[1].to_json())
        fh.write(line[:20])
    assert not live.refresh() and live.indices == [0]
    with path.open("a") as fh:
        fh.write(line[20:] + "\n")
    assert live.refresh() and live.indices == [0, 1]
    writer.close()
    # A resume swaps in a rewritten file: start over.
    tmp = tmp_path / "new.jsonl"
    write_trace(tmp, HEADER, frames[:1] + frames[2:4])
    os.replace(tmp, path)
    assert live.refresh() and live.indices == [0, 2, 3]
    np.testing.assert_array_equal(live.frames[3].box, frames[3].box)


def test_failures_of_crafted_trace():
    frames = {f.index: f for f in crafted_frames()}
    failures = find_failures(frames, 0.5)
    by_frame = {f.frame: f.reasons for f in failures}
    assert by_frame[6] == ("low confidence", "re-detection")
    assert "box jump" in by_frame[9]
    assert set(by_frame) == {6, 9}
    assert failures[0].label == "frame 6: low confidence, re-detection (q=0.20)"
    from tracker_core.trace import RecheckTrace

    cand = np.array([[20.0, 20.0, 10.0, 10.0]])
    for chosen, listed in ((0, True), (-1, False)):
        rc = RecheckTrace(cand, np.float32([0.9]), np.float32([0.9]), chosen, 2.0, chosen < 0)
        moved = {**frames, 3: dataclasses.replace(frames[3], recheck=rc)}
        reasons = {f.frame: f.reasons for f in find_failures(moved, 0.5)}
        assert (reasons.get(3) == ("recheck move",)) == listed
    wide = RecheckTrace(cand, np.float32([0.9]), np.float32([0.9]), 0, np.inf)
    found = {**frames, 3: dataclasses.replace(frames[3], recheck=wide)}
    assert {f.frame: f.reasons for f in find_failures(found, 0.5)}[3] == ("frame-wide find",)


def test_a_tracker_without_confidence_lists_no_low_confidence():
    """A peer's trace (CSRT: every confidence NaN) lists its jumps, not every frame; one
    NaN among scored frames still counts as low."""
    frames = {f.index: f for f in crafted_frames()}
    unscored = {i: dataclasses.replace(f, confidence=math.nan) for i, f in frames.items()}
    by_frame = {f.frame: f.reasons for f in find_failures(unscored, 0.5)}
    assert by_frame == {6: ("re-detection",), 9: ("box jump",)}
    # the app's peer traces give their start frame (the given box) a confidence of 1.0; a
    # backward pass starts on its last frame
    last = max(unscored)
    unscored[last] = dataclasses.replace(unscored[last], confidence=1.0)
    listed = {f.frame: f.reasons for f in find_failures(unscored, 0.5, start_frame=last)}
    assert listed == by_frame
    one = {**frames, 2: dataclasses.replace(frames[2], confidence=math.nan)}
    assert {f.frame: f.reasons for f in find_failures(one, 0.5)}[2] == ("low confidence",)


def test_iou_collapse_needs_ground_truth():
    frames = {f.index: f for f in crafted_frames(jump=99)}
    gt = np.array([list(f.box_xywh()) for f in frames.values()])
    gt[8:] += [60, 0, 0, 0]  # the tracker "stays behind" from frame 8 on
    failures = find_failures(frames, 0.5, gt)
    collapses = [f.frame for f in failures if "IoU collapse" in f.reasons]
    assert collapses == [8]  # the onset only
    assert find_failures(frames, 0.5, gt, FailureCriteria(iou_floor=0.0)) == [
        f for f in failures if f.frame == 6
    ]


def test_iteration_view_and_table():
    ft = crafted_frames()[2]
    view = iteration_view(HEADER, ft, 1)
    assert view is not None and view.count == 3 and view.index == 1
    assert view.box_out == pytest.approx(tuple(ft.iterations[1].box_out[:2] - (15, 20)) + (30, 40))
    assert view.chosen_names == ("right", "down", "none")
    assert iteration_view(HEADER, ft, 99).index == 2  # clamped
    assert iteration_view(HEADER, crafted_frames()[0], 0) is None  # initialisation frame
    html = probability_html(view)
    assert "data-iteration='1'" in html and html.count("font-weight:700") == 3 * 2
    assert "0.80" in html and "none" in probability_html(None)


def test_frame_text_names_the_refined_box_of_a_regressed_frame():
    ft = crafted_frames()[2]
    s = SimpleNamespace(trace=object(), iteration_shown=None)
    assert "regressed" not in frame_text(s, ft, None, None, None)  # type: ignore[arg-type]
    refined = ft.box + np.array([2.0, 0.0, 4.0, 0.0])
    text = frame_text(s, dataclasses.replace(ft, tracked_box=refined), None, None, None)  # type: ignore[arg-type]
    x, y, w, h = cxcywh_to_xywh_array(refined[None])[0]
    assert f"regressed from refined box {x:.1f}, {y:.1f}, {w:.1f}, {h:.1f}" in text


def test_frame_text_names_the_motion_prior_s_search_start():
    ft = crafted_frames()[2]
    s = SimpleNamespace(trace=object(), iteration_shown=None)
    assert "motion" not in frame_text(s, ft, None, None, None)  # type: ignore[arg-type]
    moved = dataclasses.replace(ft, predicted_box=ft.start_box + np.array([3.25, -1.5, 0, 0]))
    text = frame_text(s, moved, None, None, None)  # type: ignore[arg-type]
    assert "search started +3.2, -1.5 px from the last box (motion)" in text


def test_frame_text_says_where_a_lost_frame_s_box_went():
    ft = crafted_frames()[2]
    s = SimpleNamespace(trace=object(), iteration_shown=None)
    held = dataclasses.replace(ft, failed=True, box=ft.start_box.copy())
    assert "lost:" not in frame_text(s, held, None, None, None)  # type: ignore[arg-type]
    followed = dataclasses.replace(held, box=ft.start_box + np.array([4.0, -2.5, 0, 0]))
    text = frame_text(s, followed, None, None, None)  # type: ignore[arg-type]
    assert "lost: the box moved +4.0, -2.5 px from the last one" in text


def test_frame_text_says_what_the_reference_model_and_its_recheck_did():
    from tracker_core.trace import RecheckTrace

    ft = crafted_frames()[2]
    s = SimpleNamespace(trace=object(), iteration_shown=None)
    assert "reference" not in frame_text(s, ft, None, None, None)  # type: ignore[arg-type]
    cand = np.array([[20.0, 20.0, 10.0, 10.0], [40.0, 24.0, 10.0, 10.0]])

    def text(chosen: int, confirmed: bool) -> str:
        rc = RecheckTrace(
            cand, np.float32([0.9, 0.97]), np.float32([0.3, 0.91]), chosen, 2.0, confirmed
        )
        shown = dataclasses.replace(ft, reference_confidence=0.12, recheck=rc)
        return frame_text(s, shown, None, None, None)  # type: ignore[arg-type]

    assert "reference model: 0.12" in text(1, False)
    assert "recheck over 2 candidates (±2 sides): **moved** to #1, q=0.97, reference 0.91" in text(
        1, False
    )
    assert "the reference finds the target at the box (0.91)" in text(-1, True)
    assert "nothing both accept (best reference 0.91)" in text(-1, False)
    rc = RecheckTrace(cand, np.float32([0.9, 0.97]), np.float32([0.3, 0.91]), -1, 2.0, False, 1)
    seen = dataclasses.replace(ft, reference_confidence=0.12, recheck=rc)
    said = frame_text(s, seen, None, None, None)  # type: ignore[arg-type]
    assert "the reference sees the target elsewhere (0.91; 1 recheck(s) in a row)" in said
    plain = dataclasses.replace(ft, reference_confidence=0.8)
    assert "recheck" not in frame_text(s, plain, None, None, None)  # type: ignore[arg-type]
    # a failed frame's frame-wide search (no reference score of its own box)
    for chosen, said in ((1, "**found the target** at #1, q=0.97"), (-1, "nothing both accept")):
        wide = RecheckTrace(
            cand, np.float32([np.nan, 0.97]), np.float32([0.3, 0.91]), chosen, np.inf
        )
        shown = dataclasses.replace(ft, reference_confidence=None, recheck=wide)
        got = frame_text(s, shown, None, None, None)  # type: ignore[arg-type]
        assert "frame-wide search over 2 candidates: " + said in got
        assert "reference model:" not in got


def test_groundtruth_file(tmp_path):
    assert load_groundtruth(tmp_path, 3) is None
    (tmp_path / "groundtruth.txt").write_text("1,2,3,4\nnan,nan,nan,nan\n5\t6 7 8\n9,9,9\n")
    gt = load_groundtruth(tmp_path, 5)
    assert gt.shape == (5, 4)
    assert gt[0].tolist() == [1, 2, 3, 4] and gt[2].tolist() == [5, 6, 7, 8]
    assert np.isnan(gt[1]).all() and np.isnan(gt[3]).all() and np.isnan(gt[4]).all()


# --------------------------------------------------------------------------- wiring


def test_viser_port_setting(monkeypatch):
    monkeypatch.delenv("TIMR_VISER_PORT", raising=False)
    assert default_viser_port() == 8080  # on by default for a real server
    monkeypatch.setenv("TIMR_VISER_PORT", "0")
    assert default_viser_port() == 0 and Settings().viser_port == 0
    monkeypatch.setenv("TIMR_VISER_PORT", "8123")
    assert Settings().viser_port == 8123


def test_debugger_off_reports_no_url(tmp_path):
    with running_app(tmp_path, viser_port=0) as client:
        assert client.get("/api/health").json()["viser_url"] is None
        assert client.app.state.debugger is None


def test_debugger_starts_and_stops_with_the_app(tmp_path):
    with running_app(tmp_path, viser_port=free_port()) as client:
        url = client.get("/api/health").json()["viser_url"]
        debugger = client.app.state.debugger
        assert url == "http://testserver/debugger/"  # on the backend's origin, proxied
        page = client.get("/debugger/")
        assert page.status_code == 200 and b"<html" in page.content.lower()
        import urllib.request

        direct = f"http://127.0.0.1:{debugger.port}/"  # viser itself, loopback only
        with urllib.request.urlopen(direct, timeout=10) as resp:
            assert resp.status == 200 and resp.read() == page.content
    assert client.app.state.debugger is None


def test_debugger_binds_loopback_when_the_backend_is_public(tmp_path):
    settings = dict(host="0.0.0.0", token="a-long-test-token", viser_port=free_port())
    with running_app(tmp_path, **settings) as client:
        headers = {"Authorization": "Bearer a-long-test-token"}
        url = client.get("/api/health", headers=headers).json()["viser_url"]
        assert url == "http://testserver/debugger/"
        assert client.app.state.debugger.host == "127.0.0.1"
        assert client.get("/debugger/").status_code == 401  # behind the same gate
        assert client.get("/debugger/", headers=headers).status_code == 200


def test_a_search_with_more_candidates_than_drawn_shows_the_best_and_the_chosen_one():
    drawn: dict[str, list] = {}
    s = SimpleNamespace(
        scene=SimpleNamespace(draw=lambda name, boxes, *a: drawn.__setitem__(name, boxes))
    )
    n = 3 * MAX_CANDIDATES_DRAWN
    cand = np.column_stack([np.arange(n, dtype=float), np.zeros(n), np.ones(n), np.ones(n)])
    scores = np.linspace(0.0, 0.99, n)
    scores[7] = np.nan  # not scored: drawn as 0
    _draw_candidates(s, cand, scores, 5)  # type: ignore[arg-type]
    shown = [b for k in range(SCORE_BINS) for b in drawn[f"candidates{k}"]]
    assert len(shown) == MAX_CANDIDATES_DRAWN + 1  # the best ones and the chosen one
    assert min(b[0] for b in shown) == pytest.approx(5 - 0.5)  # the chosen (cx 5 -> x 4.5)
    assert sorted(b[0] + 0.5 for b in shown)[1] == n - MAX_CANDIDATES_DRAWN
    assert drawn["chosen"] == [(4.5, -0.5, 1.0, 1.0)]


def test_frame_text_names_a_rejected_box():
    ft = crafted_frames()[2]
    s = SimpleNamespace(trace=object(), iteration_shown=None)
    assert "rejected" not in frame_text(s, ft, None, None, None)  # type: ignore[arg-type]
    text = frame_text(s, ft, None, None, None, (50.0, 2.0, 3.5, 4.0))  # type: ignore[arg-type]
    assert "rejected box (red) 50.0, 2.0, 3.5, 4.0" in text
    assert "rejected box" in frame_text(s, None, None, None, None, (1.0, 2.0, 3.0, 4.0))  # type: ignore[arg-type]


def test_the_run_dropdown_names_the_tracker_and_a_backward_pass_runs_down():
    run = RunRecord(
        "ae66971ca1c77bbc", "v", "done", "mt", 0, "default", 23, (1.0, 2.0, 3.0, 4.0),
        23, 23, 1, 27.0, None, None, (), 0.0, None, None,
    )  # fmt: skip
    assert _run_label(run, None) == "ae66971c · mt · done · 23-45"
    backward = RunOptions(run.id, "csrt", "backward")
    assert _run_label(run, backward) == "ae66971c · csrt · done · 23-1"
    st = dataclasses.replace(run, mode="st", start_frame=0)
    assert _run_label(st, RunOptions(run.id, "timr-st", "forward")) == "ae66971c · st · done · 0-22"
