"""TIMR's TraX server driven by the real TraX client of the ``vot-trax`` package.

The server runs as the VOT toolkit runs it: a separate process, ``python -m
tracker_core.integrations.vot``, talking TraX over its standard input and output. The
sequence is synthetic and written in VOT's layout (``color/00000001.jpg``, 0-based
polygon ground truth); the boxes must be those of the same tracker run in-process.
"""

from __future__ import annotations

import dataclasses
import os
import re
import subprocess
import sys
import textwrap
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest

pytest.importorskip("trax", reason="vot-trax (dev extra) is not installed")

from trax import TraxException  # noqa: E402
from trax.client import Client  # noqa: E402
from trax.image import FileImage, MemoryImage  # noqa: E402
from trax.region import Polygon, Rectangle  # noqa: E402

from tests.clips import FAST  # noqa: E402
from tracker_core.boxes import Box  # noqa: E402
from tracker_core.datasets import load_sequences, read_image  # noqa: E402
from tracker_core.integrations.vot import main, region_to_xywh  # noqa: E402
from tracker_core.runner import create_tracker  # noqa: E402
from tracker_core.synthetic import SyntheticConfig, make_sequence  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
N_FRAMES = 8
REINIT = 4  # the client re-initialises here (as the toolkit does after a failure)
SEED = 3
# TraX carries boxes as float32: the server's boxes differ from the in-process run's by
# ~3e-5 px without box regression. The regression turns that into up to ~5e-3 px (at the
# 1e-5 px scale its output moves ~40x its input, measured on data/train Dog1) on the first
# frame tracked after an initialisation, far below what any plumbing error (a frame out of
# order, another image, a misread region) gives there. Later frames can flip one refinement
# step (3 % of the box) on that difference: the tracker is chaotic (the round-14 weights
# do within 3-7 frames on most seeds; the round-13 weights did not on seed 3), so there the
# boxes are compared by overlap (TRAX_MIN_IOU).
TRAX_ATOL = 1e-2
TRAX_MIN_IOU = 0.9
# The trunk in float32: with its stages 4-5 in bfloat16 (trunk_bfloat16, "auto" here) the
# ~3e-5 px of a float32 box already flip bfloat16 roundings and grow to ~1 px in 8 frames,
# and the comparison could no longer tell the plumbing's errors from that.
PARAMS = dataclasses.replace(FAST, trunk_bfloat16="off")
FAST_ARGS = [
    a
    for f in dataclasses.fields(PARAMS)
    if f.name != "mode"
    for a in ("--set", f"{f.name}={getattr(PARAMS, f.name)}")
]


@pytest.fixture(scope="module")
def vot_sequence(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A VOT-layout folder: 640x480 JPEG frames, 8-value 0-based polygons."""
    folder = tmp_path_factory.mktemp("vot") / "square"
    clip = make_sequence(
        SyntheticConfig(
            n_frames=N_FRAMES,
            seed=5,
            width=640,
            height=480,
            target_size=(70.0, 90.0),
            speed=3.0,
            camera_pan=0.0,
            occlusion=False,
            blur=False,
            illumination=False,
        )
    )
    (folder / "color").mkdir(parents=True)
    for i, frame in enumerate(clip.frames):
        cv2.imwrite(str(folder / "color" / f"{i + 1:08d}.jpg"), frame[:, :, ::-1])
    rows = [
        ",".join(repr(float(v)) for v in (x, y, x + w, y, x + w, y + h, x, y + h))
        for x, y, w, h in clip.groundtruth
    ]
    (folder / "groundtruth.txt").write_text("\n".join(rows) + "\n")
    (folder / "sequence").write_text("channels.color=color/%08d.jpg\nfps=30\nformat=default\n")
    return folder


@pytest.fixture
def server(tmp_path: Path) -> Iterator[tuple[subprocess.Popen[bytes], Path]]:
    log = tmp_path / "server.log"
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(REPO))
    command = [sys.executable, "-m", "tracker_core.integrations.vot", "--seed", str(SEED)]
    with log.open("wb") as err:
        process = subprocess.Popen(
            [*command, *FAST_ARGS],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=err,
            cwd=tmp_path,  # as the toolkit does: a scratch folder, not the checkout
            env=env,
        )
    yield process, log
    if process.poll() is None:
        process.kill()
    process.wait(timeout=30)


def _connect(process: subprocess.Popen[bytes]) -> Client:
    assert process.stdin is not None and process.stdout is not None
    # vot-trax 4.0.2's client needs a logger (log=False hands ctypes a None): a callback,
    # as the VOT toolkit passes, here one that drops the protocol log
    return Client(
        stream=(process.stdin.fileno(), process.stdout.fileno()), timeout=120, log=lambda _: None
    )


def _box(objects: list) -> np.ndarray:  # type: ignore[type-arg]
    (region, properties), *rest = objects
    assert not rest
    return np.array(region.bounds(), dtype=np.float64), properties


def _polygon(row: np.ndarray) -> Polygon:
    return Polygon.create([(float(row[i]), float(row[i + 1])) for i in range(0, 8, 2)])


def _sent(box: np.ndarray) -> np.ndarray:
    """A box as the server gets it: TraX carries single-precision floats."""
    return np.asarray(box, dtype=np.float32).astype(np.float64)


def _polygon_bbox_sent(row: np.ndarray) -> np.ndarray:
    """A polygon's bounding box as the server computes it from the points TraX carries."""
    points = _sent(row).reshape(4, 2)
    (x1, y1), (x2, y2) = points.min(axis=0), points.max(axis=0)
    return np.array([x1, y1, x2 - x1, y2 - y1])


def _reference(folder: Path, inits: dict[int, np.ndarray], seed: int = SEED) -> np.ndarray:
    """The same run in-process: one tracker per (re)initialisation (frame -> the box the
    server got), the same seed. Exact boxes matter: the tracker is chaotic enough that a
    1e-5 px change of the first box can flip a refinement a few frames later."""
    boxes = []
    for frame_index in range(N_FRAMES):
        frame = read_image(folder / "color" / f"{frame_index + 1:08d}.jpg")
        if frame_index in inits:
            tracker = create_tracker("mt", None, seed, PARAMS).tracker
            boxes.append(tracker.initialize(frame, Box.from_xywh(*inits[frame_index])).box_xywh())
        else:
            boxes.append(tracker.track(frame).box_xywh())
    return np.array(boxes)


@pytest.mark.usefixtures("one_torch_thread")
def test_trax_session_with_polygon_rectangle_reinit_and_memory_images(
    vot_sequence: Path, server: tuple[subprocess.Popen[bytes], Path]
) -> None:
    process, log = server
    seq = load_sequences(vot_sequence)[0]  # timr eval's reading: polygons -> bounding boxes
    polygons = np.loadtxt(vot_sequence / "groundtruth.txt", delimiter=",")
    frames = [vot_sequence / "color" / f"{i + 1:08d}.jpg" for i in range(N_FRAMES)]
    try:
        client = _connect(process)
        assert client.tracker_name == "TIMR-MT"
        assert client.get("seed") == str(SEED) and client.get("weights") == "default"
        replies = []
        # Frames 0-3: image paths (what the VOT toolkit sends), initialised with a polygon.
        objects, _ = client.initialize(
            {"color": FileImage.create(str(frames[0]))}, [(_polygon(polygons[0]), {})], {}
        )
        replies.append(_box(objects))
        for path in frames[1:REINIT]:
            objects, _ = client.frame({"color": FileImage.create(str(path))}, {}, [])
            replies.append(_box(objects))
        # Frames 4-7: in-memory RGB images, re-initialised with a rectangle.
        images = [np.ascontiguousarray(read_image(p)) for p in frames[REINIT:]]
        x, y, w, h = seq.groundtruth[REINIT]
        objects, _ = client.initialize(
            {"color": MemoryImage.create(images[0])}, [(Rectangle.create(x, y, w, h), {})], {}
        )
        replies.append(_box(objects))
        for image in images[1:]:
            objects, _ = client.frame({"color": MemoryImage.create(image)}, {}, [])
            replies.append(_box(objects))
        client.quit()
    except TraxException:
        pytest.fail(f"TraX session failed; server log:\n{log.read_text()}")
    assert process.wait(timeout=60) == 0, log.read_text()

    boxes = np.array([b for b, _ in replies])
    # TraX carries single-precision floats
    inits = {0: _polygon_bbox_sent(polygons[0]), REINIT: _sent(seq.groundtruth[REINIT])}
    _assert_matches_reference(boxes, _reference(vot_sequence, inits), inits)
    np.testing.assert_allclose(boxes[0], seq.groundtruth[0], atol=1e-3)  # polygon's bbox
    np.testing.assert_allclose(boxes[REINIT], seq.groundtruth[REINIT], atol=1e-3)
    tracked = [p for i, (_, p) in enumerate(replies) if i not in (0, REINIT)]
    assert all(1 <= int(p["iterations"]) <= FAST.max_iter for p in tracked)
    assert all(0.0 <= float(p["confidence"]) <= 1.0 for _, p in replies)
    ious = [_iou(b, g) for b, g in zip(boxes, seq.groundtruth, strict=True)]
    assert np.mean(ious) > 0.5  # it tracked


def _assert_matches_reference(
    boxes: np.ndarray, reference: np.ndarray, inits: dict[int, np.ndarray]
) -> None:
    """The server's boxes against the in-process run's: to TRAX_ATOL on each initialisation
    and the first frame tracked after it, by IoU >= TRAX_MIN_IOU on the others."""
    exact = sorted({i for f in inits for i in (f, f + 1) if i < len(boxes)})
    np.testing.assert_allclose(boxes[exact], reference[exact], atol=TRAX_ATOL)
    ious = [_iou(b, r) for b, r in zip(boxes, reference, strict=True)]
    assert min(ious) >= TRAX_MIN_IOU, ious


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    w = min(a[0] + a[2], b[0] + b[2]) - max(a[0], b[0])
    h = min(a[1] + a[3], b[1] + b[3]) - max(a[1], b[1])
    inter = max(w, 0.0) * max(h, 0.0)
    return float(inter / (a[2] * a[3] + b[2] * b[3] - inter))


def test_a_degenerate_region_ends_the_session_with_a_reason(
    vot_sequence: Path, server: tuple[subprocess.Popen[bytes], Path]
) -> None:
    process, log = server
    client = _connect(process)
    image = FileImage.create(str(vot_sequence / "color" / "00000001.jpg"))
    with pytest.raises(TraxException, match="positive size"):
        client.initialize({"color": image}, [(Rectangle.create(10, 10, 0, 30), {})], {})
    assert process.wait(timeout=60) == 1 and "VOTError" in log.read_text()


def _readme_stanza() -> str:
    readme = (REPO / "README.md").read_text()
    match = re.search(r"```ini\n(.*?\[TIMR_MT\].*?\n) *```", readme, re.DOTALL)
    assert match, "README: the VOT toolkit's trackers.ini stanza is missing"
    return textwrap.dedent(match.group(1))


@pytest.mark.usefixtures("one_torch_thread")
def test_the_vot_toolkit_runs_the_readme_stanza(vot_sequence: Path, tmp_path: Path) -> None:
    """vot-toolkit's own tracker registry and TraX runtime (what ``vot evaluate`` uses)."""
    pytest.importorskip("vot.tracker.trax", reason="vot-toolkit (dev tooling) is not installed")
    from vot.dataset import load_sequence
    from vot.tracker import Registry

    stanza = _readme_stanza()
    # the README's `python` is the virtualenv's; lighter settings keep the test short
    stanza = re.sub(r"command = python ", f"command = {sys.executable} ", stanza)
    stanza = stanza.rstrip("\n") + " --threads 1 " + " ".join(FAST_ARGS) + "\n"
    workspace = tmp_path / "workspace"
    workspace.mkdir()
    (workspace / "trackers.ini").write_text(stanza)
    tracker = Registry([str(workspace)])["TIMR_MT"]
    assert tracker.label == "TIMR-MT"
    sequence = load_sequence(str(vot_sequence))
    runtime = tracker.runtime(log=False)
    try:
        status, _ = runtime.initialize(sequence.frame(0), [sequence.groundtruth(0)])
        boxes = [status[0].region]
        for i in range(1, N_FRAMES):
            status, _ = runtime.update(sequence.frame(i), [])
            boxes.append(status[0].region)
            assert 1 <= int(status[0].properties["iterations"]) <= FAST.max_iter
    finally:
        runtime.stop()
    xywh = np.array([[b.x, b.y, b.width, b.height] for b in boxes])
    polygons = np.loadtxt(vot_sequence / "groundtruth.txt", delimiter=",")
    # the stanza's seed (0), one initialisation
    inits = {0: _polygon_bbox_sent(polygons[0])}
    _assert_matches_reference(xywh, _reference(vot_sequence, inits, seed=0), inits)


def test_region_conversion_and_params() -> None:
    rotated = Polygon.create([(10.5, 20.0), (60.0, 25.0), (55.0, 80.0), (5.0, 75.0)])
    np.testing.assert_allclose(region_to_xywh(rotated), [5.0, 20.0, 55.0, 60.0])
    np.testing.assert_allclose(
        region_to_xywh(Rectangle.create(1.5, 2.5, 30.25, 40.0)), [1.5, 2.5, 30.25, 40.0]
    )
    for bad in (["--set", "nonsense=1"], ["--set", "max_iter=seven"], ["--threads", "0"]):
        with pytest.raises(SystemExit) as exc:
            main(bad)  # refused before any TraX session starts
        assert exc.value.code == 2
