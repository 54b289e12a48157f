"""Traces: exact JSON-lines round trips, interrupted runs, corrupt files."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

from tracker_core.actions import GROUP_NAMES, action_names
from tracker_core.params import TrackerParams
from tracker_core.trace import (
    TRACE_FORMAT,
    TRACE_VERSION,
    FrameTrace,
    IterationTrace,
    RedetectionTrace,
    Timings,
    TraceHeader,
    TraceWriter,
    UpdateTrace,
    iter_trace,
    read_trace,
    write_trace,
)

# Values that do not survive a careless float formatting: thirds, tiny/huge magnitudes,
# float32 values that are not float64-representable decimals.
AWKWARD64 = [1.0 / 3.0, 2.0 / 3.0, 0.1, 1e-300, 123456789.123456789, -0.0, 5e-324, np.pi]
AWKWARD32 = np.array([1 / 3, 2 / 3, 1e-7, 0.1, 1 - 2**-24, 3.4e38, 1.4e-45, np.e], np.float32)


def _header(mode: str = "mt", **changes: object) -> TraceHeader:
    header = TraceHeader(
        mode=mode,
        action_names=action_names(mode),  # type: ignore[arg-type]
        group_names=GROUP_NAMES if mode == "mt" else ("action",),
        params=dataclasses.asdict(TrackerParams(mode=mode)),  # type: ignore[arg-type]
        model={"mode": mode, "fc_dim": 512, "meta": {"seed": 3, "note": "ünïcode"}},
        seed=1234,
        source="data/seq 01/img",
        start_frame=7,
    )
    return dataclasses.replace(header, **changes)


def _iteration(rng: np.random.Generator, mode: str = "mt") -> IterationTrace:
    shape = (3, 3) if mode == "mt" else (1, 11)
    logits = rng.standard_normal(shape)
    probs = (np.exp(logits) / np.exp(logits).sum(axis=1, keepdims=True)).astype(np.float32)
    box = np.array([rng.uniform(0, 640), rng.uniform(0, 480), 1.0 / 3.0, 10.25])
    return IterationTrace(
        box_in=box,
        probabilities=probs,
        actions=tuple(int(a) for a in probs.argmax(axis=1)),
        box_out=box + [0.1, -0.2, 0.0, 1e-9],
        confidence=float(np.float32(1.0 / 3.0)),
    )


def _frames(seed: int = 0) -> list[FrameTrace]:
    rng = np.random.default_rng(seed)
    plain = FrameTrace(
        index=7,
        start_box=np.array(AWKWARD64[:4]),
        iterations=(
            IterationTrace(
                box_in=np.array(AWKWARD64[4:]),
                probabilities=np.resize(AWKWARD32, (3, 3)),
                actions=(0, 1, 2),
                box_out=np.array(AWKWARD64[:4]),
                confidence=2.0 / 3.0,
            ),
            *(_iteration(rng) for _ in range(4)),
        ),
        box=np.array([100.5, 50.25, 1.0 / 3.0, 0.1]),
        confidence=0.1 + 0.2,
        failed=False,
        timings=Timings(features=0.1, refine=1 / 3, redetect=0.0, memory=1e-6, total=0.75),
    )
    candidates = np.column_stack([rng.uniform(0, 640, (256, 2)), rng.uniform(1, 80, (256, 2))])
    redetect = FrameTrace(
        index=8,
        start_box=np.array([1.0, 2.0, 3.0, 4.0]),
        iterations=(),
        box=candidates[17],
        confidence=0.25,
        failed=True,
        redetection=RedetectionTrace(
            candidates=candidates,
            scores=rng.uniform(0, 1, 256).astype(np.float32),
            chosen=17,
            search_scale=0.6 * 1.1**3,
        ),
        update=_update("failure"),
        timings=Timings(redetect=0.5, total=0.5),
    )
    first = FrameTrace(
        index=9,
        start_box=np.array([10.0, 20.0, 30.0, 40.0]),
        iterations=tuple(_iteration(rng) for _ in range(20)),
        box=np.array([10.0, 20.0, 30.0, 40.0]),
        confidence=1.0,
        failed=False,
        update=_update("periodic"),
    )
    return [plain, redetect, first]


def _update(reason: str) -> UpdateTrace:
    return UpdateTrace(
        reason=reason,  # type: ignore[arg-type]
        memory="short" if reason == "failure" else "long",
        memory_frames=20,
        transform_samples=27 * 20,
        positives=1000,
        negatives=300,
        transform_losses=(1.0 / 3.0, 0.5, 0.1),
        confidence_losses=(2.0 / 3.0, 1e-8, 0.0),
        seconds=0.123456789,
    )


def _assert_array(a: np.ndarray, b: np.ndarray) -> None:
    assert a.dtype == b.dtype, (a.dtype, b.dtype)
    assert a.shape == b.shape
    assert np.array_equal(a, b)
    # Bit for bit (np.array_equal says -0.0 == 0.0).
    assert a.tobytes() == b.tobytes()


def _assert_frames_equal(got: FrameTrace, want: FrameTrace) -> None:
    assert got.index == want.index
    _assert_array(got.start_box, want.start_box)
    _assert_array(got.box, want.box)
    assert got.confidence == want.confidence and got.failed is want.failed
    assert got.n_iterations == want.n_iterations
    for a, b in zip(got.iterations, want.iterations, strict=True):
        _assert_array(a.box_in, b.box_in)
        _assert_array(a.box_out, b.box_out)
        _assert_array(a.probabilities, b.probabilities)
        assert a.actions == b.actions and type(a.actions) is tuple
        assert a.confidence == b.confidence
    if want.redetection is None:
        assert got.redetection is None
    else:
        r, w = got.redetection, want.redetection
        assert r is not None
        _assert_array(r.candidates, w.candidates)
        _assert_array(r.scores, w.scores)
        assert r.chosen == w.chosen and r.search_scale == w.search_scale
    assert got.update == want.update  # plain dataclass of scalars and tuples
    assert got.timings == want.timings


def test_fixtures_have_the_intended_dtypes() -> None:
    frames = _frames()
    assert frames[0].iterations[0].probabilities.dtype == np.float32
    assert frames[0].start_box.dtype == np.float64
    assert frames[1].redetection is not None
    assert frames[1].redetection.candidates.shape == (256, 4)
    assert frames[1].redetection.scores.dtype == np.float32


@pytest.mark.parametrize("mode", ["mt", "st"])
def test_write_read_round_trip_is_exact(tmp_path: Path, mode: str) -> None:
    header = _header(mode)
    frames = _frames()
    if mode == "st":
        rng = np.random.default_rng(1)
        frames = [dataclasses.replace(frames[2], iterations=(_iteration(rng, "st"),) * 3)]
    path = write_trace(tmp_path / "run" / "trace.jsonl", header, frames)
    assert path == tmp_path / "run" / "trace.jsonl"
    got_header, got = read_trace(path)
    assert got_header == header
    assert len(got) == len(frames)
    for g, w in zip(got, frames, strict=True):
        _assert_frames_equal(g, w)
    # One line per record: header + frames.
    assert len(path.read_text(encoding="utf-8").splitlines()) == 1 + len(frames)


def test_frame_json_round_trip_without_a_file() -> None:
    for frame in _frames(3):
        again = FrameTrace.from_json(json.loads(json.dumps(frame.to_json())))
        _assert_frames_equal(again, frame)


def test_awkward_float32_values_survive(tmp_path: Path) -> None:
    probs = AWKWARD32.reshape(1, -1)
    frame = dataclasses.replace(
        _frames()[2],
        iterations=(
            IterationTrace(
                box_in=np.array(AWKWARD64[:4]),
                probabilities=probs,
                actions=(3,),
                box_out=np.array(AWKWARD64[4:]),
                confidence=float(np.float32(1 / 3)),
            ),
        ),
    )
    _, (got,) = read_trace(write_trace(tmp_path / "t.jsonl", _header("st"), [frame]))
    _assert_array(got.iterations[0].probabilities, probs)
    _assert_array(got.iterations[0].box_in, np.array(AWKWARD64[:4]))
    _assert_array(got.iterations[0].box_out, np.array(AWKWARD64[4:]))


def test_non_finite_values_survive(tmp_path: Path) -> None:
    frame = dataclasses.replace(
        _frames()[0],
        start_box=np.array([np.nan, np.inf, -np.inf, 1.0]),
        confidence=float("nan"),
    )
    _, (got,) = read_trace(write_trace(tmp_path / "t.jsonl", _header(), [frame]))
    assert np.isnan(got.start_box[0]) and got.start_box[1] == np.inf
    assert got.start_box[2] == -np.inf and got.start_box[3] == 1.0
    assert np.isnan(got.confidence)


def test_empty_redetection_and_no_frames(tmp_path: Path) -> None:
    frame = dataclasses.replace(
        _frames()[1],
        redetection=RedetectionTrace(
            candidates=np.empty((0, 4)), scores=np.empty(0, np.float32), chosen=0, search_scale=1.0
        ),
    )
    _, (got,) = read_trace(write_trace(tmp_path / "a.jsonl", _header(), [frame]))
    assert got.redetection is not None
    assert got.redetection.candidates.shape == (0, 4)
    assert got.redetection.scores.dtype == np.float32
    header, frames = read_trace(write_trace(tmp_path / "b.jsonl", _header(), []))
    assert header == _header() and frames == []


def test_box_xywh() -> None:
    frame = dataclasses.replace(_frames()[0], box=np.array([10.5, 20.0, 3.0, 8.0]))
    assert frame.box_xywh() == (9.0, 16.0, 3.0, 8.0)


# --------------------------------------------------------------------------- header


def test_header_round_trip() -> None:
    for mode in ("mt", "st"):
        header = _header(mode)
        d = json.loads(json.dumps(header.to_json()))
        assert d["format"] == TRACE_FORMAT and d["version"] == TRACE_VERSION
        again = TraceHeader.from_json(d)
        assert again == header
        assert isinstance(again.action_names, tuple)
        assert all(isinstance(a, tuple) for a in again.action_names)
        assert isinstance(again.group_names, tuple)
    assert _header("st").action_names[0][-1] == "stop"


@pytest.mark.parametrize(
    "change", [{"format": "other"}, {"format": None}], ids=["wrong-format", "no-format"]
)
def test_header_rejects_other_formats(change: dict[str, object]) -> None:
    d = _header().to_json()
    d.update(change)
    if change["format"] is None:
        del d["format"]
    with pytest.raises(ValueError):
        TraceHeader.from_json(d)


# --------------------------------------------------------------------------- damaged files


def _write(tmp_path: Path, n_frames: int = 3) -> tuple[Path, list[str]]:
    frames = _frames()[:n_frames]
    path = write_trace(tmp_path / "t.jsonl", _header(), frames)
    return path, path.read_text(encoding="utf-8").splitlines(keepends=True)


@pytest.mark.parametrize("cut", [1, 10, 0.5, -2], ids=["1-char", "10-chars", "half", "all-but-2"])
def test_truncated_last_line_is_skipped(tmp_path: Path, cut: float) -> None:
    """An interrupted run: the file ends in the middle of the last frame's line."""
    path, lines = _write(tmp_path)
    last = lines[-1]
    keep = int(len(last) * cut) if isinstance(cut, float) else cut % len(last)
    assert 0 < keep < len(last) - 1
    path.write_text("".join(lines[:-1]) + last[:keep], encoding="utf-8")
    header, frames = read_trace(path)
    assert header == _header()
    assert [f.index for f in frames] == [7, 8]
    for g, w in zip(frames, _frames()[:2], strict=True):
        _assert_frames_equal(g, w)
    items = list(iter_trace(path))
    assert isinstance(items[0], TraceHeader) and len(items) == 3


def test_missing_final_newline_is_a_complete_line(tmp_path: Path) -> None:
    path, lines = _write(tmp_path)
    path.write_text("".join(lines).rstrip("\n"), encoding="utf-8")
    assert [f.index for f in read_trace(path)[1]] == [7, 8, 9]


def test_trailing_blank_lines_are_ignored(tmp_path: Path) -> None:
    path, lines = _write(tmp_path)
    path.write_text("".join(lines) + "\n\n", encoding="utf-8")
    assert len(read_trace(path)[1]) == 3


@pytest.mark.parametrize("which", [1, 2], ids=["first-frame", "middle-frame"])
def test_corrupt_middle_line_raises(tmp_path: Path, which: int) -> None:
    path, lines = _write(tmp_path)
    lines[which] = lines[which][: len(lines[which]) // 2] + "\n"
    path.write_text("".join(lines), encoding="utf-8")
    with pytest.raises(ValueError, match=rf":{which + 1}: corrupt"):
        read_trace(path)
    with pytest.raises(ValueError):
        list(iter_trace(path))


def test_iter_trace_yields_before_the_corrupt_line(tmp_path: Path) -> None:
    path, lines = _write(tmp_path)
    lines[2] = "{not json\n"
    path.write_text("".join(lines), encoding="utf-8")
    it = iter_trace(path)
    assert isinstance(next(it), TraceHeader)
    assert next(it).index == 7  # type: ignore[union-attr]
    with pytest.raises(ValueError):
        next(it)


def test_file_without_header_raises(tmp_path: Path) -> None:
    path, lines = _write(tmp_path)
    path.write_text("".join(lines[1:]), encoding="utf-8")
    with pytest.raises(ValueError, match="no header"):
        read_trace(path)


def test_empty_file_raises(tmp_path: Path) -> None:
    path = tmp_path / "empty.jsonl"
    path.write_text("", encoding="utf-8")
    with pytest.raises(ValueError, match="no header"):
        read_trace(path)


def test_truncated_header_raises(tmp_path: Path) -> None:
    path, lines = _write(tmp_path, n_frames=0)
    path.write_text(lines[0][:40], encoding="utf-8")
    with pytest.raises(ValueError, match="no header"):
        read_trace(path)


def test_header_of_another_format_raises(tmp_path: Path) -> None:
    path, lines = _write(tmp_path)
    d = json.loads(lines[0])
    d["header"]["format"] = "not-timr"
    lines[0] = json.dumps(d) + "\n"
    path.write_text("".join(lines), encoding="utf-8")
    with pytest.raises(ValueError):
        read_trace(path)


def test_writer_flushes_each_frame(tmp_path: Path) -> None:
    """A reader sees every written frame while the run is still going."""
    path = tmp_path / "live.jsonl"
    frames = _frames()
    with TraceWriter(path, _header()) as writer:
        for i, frame in enumerate(frames, 1):
            writer.write(frame)
            header, got = read_trace(path)
            assert header == _header() and len(got) == i
    assert len(read_trace(path)[1]) == 3
