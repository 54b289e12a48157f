"""A run's trace as a Rerun recording: one ``rr.RecordingStream`` per run, never the global one.

Timelines (all sequences):

- ``frame``: the source frame index;
- ``step``: global and strictly increasing, one tick per refinement iteration (a frame with
  no iteration, the initialisation frame, takes one tick of its own), so scrubbing ``step``
  walks through every iteration of the run in order;
- ``iter``: the iteration within its frame (0-based; frame-level data sits at 0).

Entities (image pixel coordinates, boxes drawn as x, y, w, h):

    /video/image            the frame, JPEG (``media_type="image/jpeg"``)
    /video/start            the box the frame started from (the previous result)
    /video/iteration        the box after each iteration, labelled "<i>: <chosen actions>"
    /video/box              the final box, labelled with its confidence (red on failure)
    /video/groundtruth      the ground truth, where known (CLI datasets)
    /video/keyframe         a user keyframe / correction box on its frame
    /video/candidates       re-detection candidates, coloured by score (a recheck's by the
                            reference model's score); cleared afterwards
    /probabilities/<group>  the probability row of each group at each iteration
                            (MT: horizontal, vertical, scale x 3 actions; ST: action x 11)
    /confidence/final       the frame's final Confidence-Net score
    /confidence/iteration   the score of each iteration's input box
    /iterations             iterations per frame
    /update/<loss>          the last loss of each online update
    /events                 text log: failure, re-detection, model update, user correction,
                            resume

Per-iteration data is buffered and goes out with ``send_columns`` at each flush (every
:attr:`RecordingOptions.flush_seconds`); rerun's batcher is told to form chunks only at those
flushes too. Row-wise ``log`` calls cost ~0.4 ms each here, and every chunk carries ~2.7 KB
of Arrow schema, so a chunk per entity and frame (rerun's default 200 ms tick at this
tracker's speed) cost ~24 KB a frame.
Log time and log tick are disabled, so a recording rebuilt from the trace carries the same
data as the one written live.

Native threads: every ``rr.RecordingStream`` runs two (its batcher and its sender), and
rerun-sdk 0.41 keeps them after the stream is closed and dropped, until
``flush_and_cleanup_orphaned_recordings`` runs (``rr.init`` calls it for this reason; a
server never calls ``rr.init``). ``save(..., default_blueprint=)`` adds a second stream for
the blueprint that nothing ever closes (the in-memory sink it writes to holds it). A long
server had 232 threads after 112 runs. So :func:`save_with_blueprint` writes the blueprint
through a stream it closes at once, and :meth:`TraceRecorder.close` drops its stream and
runs the clean-up: the thread count stays flat across runs.

Everything here is a pure function of the trace, the frame images and a small
:class:`RunContext`; nothing reads the database or the web layer.
"""

from __future__ import annotations

import logging
import time
import uuid
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import rerun as rr
import rerun.blueprint as rrb
from rerun import bindings

from app.media import encode_jpeg
from tracker_core.datasets import FrameSource, Sequence
from tracker_core.trace import FrameTrace, TraceHeader

log = logging.getLogger(__name__)

APPLICATION_ID = "timr-studio"
#: Bumped when the layout changes: recordings written by another version are rebuilt.
RECORDING_VERSION = 1

VIDEO = "video"
EVENTS = "events"

_GREY = (160, 160, 160)
_CYAN = (0, 200, 255)
_GREEN = (40, 220, 80)
_RED = (240, 50, 50)
_YELLOW = (255, 210, 0)
_MAGENTA = (230, 60, 230)


@dataclass(frozen=True, slots=True)
class RecordingOptions:
    """How a recording is written (defaults measured in ``bench/recording_overhead.py``)."""

    jpeg_quality: int = 80  # ~40 KB for a 640x480 frame; 90 is ~60 KB for no visible gain
    flush_seconds: float = 2.0  # a live recording is readable up to at most this far back
    # Chunks form at those flushes only (and past this many bytes): each chunk carries ~2.7 KB
    # of Arrow schema, so rerun's default 200 ms tick cost ~24 KB a frame at 1-2 fps.
    batch_bytes: int = 8 * 1024 * 1024
    confidence_threshold: float = 0.5  # drawn as the failure line (SPEC 1, step 3)


@dataclass(frozen=True)
class RunContext:
    """What a recording says besides the trace: names, boxes the user or a dataset gave,
    and notes to log on given frames (a correction, a resume)."""

    run_id: str
    name: str = ""
    groundtruth: np.ndarray | None = None  # (N, 4) xywh by source frame index, NaN unknown
    keyframes: dict[int, tuple[float, float, float, float]] = field(default_factory=dict)
    notes: dict[int, tuple[str, ...]] = field(default_factory=dict)  # frame -> INFO lines


def blueprint(header: TraceHeader) -> rrb.Blueprint:
    """Image with boxes on the left; probabilities, confidence and iterations on the right;
    the event log below. Opens paused on the ``frame`` timeline."""
    groups = [
        rrb.TimeSeriesView(origin=f"/probabilities/{g}", name=f"p({g})") for g in header.group_names
    ]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial2DView(origin=f"/{VIDEO}", name="frame and boxes"),
                rrb.TextLogView(origin=f"/{EVENTS}", name="events"),
                row_shares=[3, 1],
            ),
            rrb.Vertical(
                rrb.Vertical(*groups, name="probabilities"),
                rrb.TimeSeriesView(origin="/confidence", name="confidence"),
                rrb.TimeSeriesView(origin="/iterations", name="iterations per frame"),
                row_shares=[len(groups), 1, 1] if len(groups) > 1 else [2, 1, 1],
            ),
            column_shares=[3, 2],
        ),
        rrb.TimePanel(timeline="frame", play_state="paused"),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
    )


def save_with_blueprint(rec: rr.RecordingStream, path: Path, bp: rrb.Blueprint) -> None:
    """``rec.save(path, default_blueprint=bp)`` without its two leaked threads (see the
    module doc): the same steps as rerun-sdk 0.41's ``create_in_memory_blueprint`` and
    ``save``, keeping the blueprint stream to close it once ``save`` has taken its data."""
    application_id = rec.get_application_id()
    assert application_id is not None
    stream = rr.RecordingStream._from_native(
        bindings.new_blueprint(
            application_id=application_id,
            make_default=False,
            make_thread_default=False,
            default_enabled=True,
        )
    )
    stream.set_time("blueprint", sequence=0)
    bp._log_to_stream(stream)
    storage = stream.memory_recording()
    bindings.save(path=str(path), default_blueprint=storage.storage, recording=rec.to_native())
    stream.disconnect()


def release_closed_streams() -> None:
    """Free the native threads of the recording streams closed and dropped so far."""
    bindings.flush_and_cleanup_orphaned_recordings()


def _xywh(box: np.ndarray) -> np.ndarray:
    """(..., 4) cxcywh -> (..., 4) xywh."""
    b = np.asarray(box, dtype=np.float64)
    return np.concatenate([b[..., :2] - b[..., 2:] / 2, b[..., 2:]], axis=-1)


def score_colors(scores: np.ndarray) -> np.ndarray:
    """(K,) scores in [0, 1] -> (K, 3) uint8, red (0) through yellow to green (1)."""
    s = np.clip(np.nan_to_num(np.asarray(scores, dtype=np.float64)), 0.0, 1.0)
    red = np.where(s < 0.5, 1.0, 2.0 * (1.0 - s))
    green = np.where(s < 0.5, 2.0 * s, 1.0)
    rgb = np.stack([red, green, np.full_like(s, 0.15)], axis=-1)
    return np.asarray(np.round(rgb * 255), dtype=np.uint8)


def action_label(header: TraceHeader, actions: tuple[int, ...]) -> str:
    """Chosen actions by name, ``none`` left out: ``left+down``, or ``none`` / ``stop``."""
    names = [header.action_names[g][a] for g, a in enumerate(actions)]
    moves = [n for n in names if n != "none"]
    return "+".join(moves) if moves else names[0] if len(names) == 1 else "none"


@dataclass
class _Pending:
    """Iterations logged since the last flush, one entry per iteration."""

    frame: list[int] = field(default_factory=list)
    step: list[int] = field(default_factory=list)
    iter: list[int] = field(default_factory=list)
    box_out: list[np.ndarray] = field(default_factory=list)
    labels: list[str] = field(default_factory=list)
    probabilities: list[np.ndarray] = field(default_factory=list)
    confidence: list[float] = field(default_factory=list)


class TraceRecorder:
    """Writes one run's frames to ``path`` as they come: ``log_frame`` per frame, then
    ``close`` (writes the footer). ``complete_bytes`` is the length of the file at the last
    flush: a prefix that is itself a valid recording of the first ``complete_frames`` frames,
    for readers of a live run."""

    def __init__(
        self,
        path: Path | str,
        header: TraceHeader,
        context: RunContext,
        options: RecordingOptions | None = None,
    ) -> None:
        self.path = Path(path)
        self.header = header
        self.context = context
        self.options = options or RecordingOptions()
        self.frames = 0
        self.complete_bytes = 0
        self.complete_frames = 0  # frames inside the first complete_bytes
        self._step = 0
        self._candidates_shown = False
        self._shown: set[str] = set()  # optional boxes (refined, predicted) shown now
        self._pending = _Pending()
        self._last_flush = time.monotonic()
        self._closed = False
        self.path.parent.mkdir(parents=True, exist_ok=True)
        batching = rr.ChunkBatcherConfig(
            flush_tick=24 * 3600.0, flush_num_bytes=self.options.batch_bytes
        )
        rec = rr.RecordingStream(
            APPLICATION_ID, recording_id=context.run_id, batcher_config=batching
        )
        rec.set_log_time_enabled(False)
        rec.set_log_tick_enabled(False)
        save_with_blueprint(rec, self.path, blueprint(header))
        self._rec = rec
        self._log_static()
        self.flush()

    # ------------------------------------------------------------------ static
    def _log_static(self) -> None:
        rec, h = self._rec, self.header
        if self.context.name:
            rec.send_recording_name(self.context.name)
        for g, group in enumerate(h.group_names):
            rec.log(
                f"probabilities/{group}",
                rr.SeriesLines(names=list(h.action_names[g])),
                static=True,
            )
        rec.log(
            "confidence/final",
            rr.SeriesLines(colors=[_GREEN], names=["final"], widths=[2.0]),
            static=True,
        )
        rec.log(
            "confidence/iteration",
            rr.SeriesPoints(colors=[_CYAN], names=["iteration input"], marker_sizes=[2.0]),
            static=True,
        )
        rec.log(
            "confidence/threshold",
            rr.SeriesLines(colors=[_RED], names=["failure threshold"], widths=[1.0]),
            static=True,
        )
        rec.log("iterations", rr.SeriesLines(names=["iterations"]), static=True)
        # No static TextLog on /events: static data hides every temporal row of the same
        # component, and the events are temporal (the run's description goes on frame 1).

    # ------------------------------------------------------------------ frames
    def _at(self, frame: int, step: int, it: int) -> None:
        self._rec.set_time("frame", sequence=frame)
        self._rec.set_time("step", sequence=step)
        self._rec.set_time("iter", sequence=it)

    def _event(self, text: str, level: str) -> None:
        self._rec.log(EVENTS, rr.TextLog(text, level=level))

    def log_frame(self, ft: FrameTrace, image: np.ndarray | None) -> None:
        """Everything about one frame; ``image`` is its RGB pixels (None: boxes only)."""
        rec, f = self._rec, ft.index
        n = ft.n_iterations
        first = self._step
        self._at(f, first, 0)
        if image is not None:
            jpeg = encode_jpeg(image, self.options.jpeg_quality)
            rec.log(f"{VIDEO}/image", rr.EncodedImage(contents=jpeg, media_type="image/jpeg"))
        rec.log(f"{VIDEO}/start", _boxes(ft.start_box[None], _GREY, None, radius=0.5))
        self._log_known_boxes(f)
        if self.frames == 0:
            h = self.header
            self._event(
                f"run {self.context.run_id}: mode {h.mode}, seed {h.seed}, source {h.source!r}, "
                f"starts on frame {f}",
                "INFO",
            )
            learnt = h.model.get("keyframes") or []  # app.jobs: TIMR runs with keyframes
            if learnt:
                frames = ", ".join(str(k["frame"]) for k in learnt)
                self._event(f"learnt the user keyframes on frames {frames}", "INFO")
        for note in self.context.notes.get(f, ()):
            self._event(note, "INFO")
        if self._candidates_shown and ft.redetection is None and ft.recheck is None:
            rec.log(f"{VIDEO}/candidates", rr.Clear(recursive=False))
            self._candidates_shown = False
        if n:
            self._log_iterations(ft, first)
        else:
            rec.log(f"{VIDEO}/iteration", rr.Clear(recursive=False))
        last = first + max(n, 1) - 1
        self._at(f, last, max(n - 1, 0))
        self._log_result(ft)
        self._step = last + 1
        self.frames += 1
        if time.monotonic() - self._last_flush >= self.options.flush_seconds:
            self.flush()

    def _log_known_boxes(self, f: int) -> None:
        gt = self.context.groundtruth
        if gt is not None and 0 <= f < len(gt) and np.isfinite(gt[f]).all():
            self._rec.log(
                f"{VIDEO}/groundtruth",
                rr.Boxes2D(
                    array=gt[f][None],
                    array_format=rr.Box2DFormat.XYWH,
                    colors=[_YELLOW],
                    labels=["ground truth"],
                ),
            )
        if f in self.context.keyframes:
            self._rec.log(
                f"{VIDEO}/keyframe",
                rr.Boxes2D(
                    array=[self.context.keyframes[f]],
                    array_format=rr.Box2DFormat.XYWH,
                    colors=[_MAGENTA],
                    labels=["user box"],
                ),
            )

    def _log_iterations(self, ft: FrameTrace, first: int) -> None:
        """Buffers the frame's iterations; :meth:`_send_iterations` sends them in columns."""
        h, pending = self.header, self._pending
        for i, it in enumerate(ft.iterations):
            pending.frame.append(ft.index)
            pending.step.append(first + i)
            pending.iter.append(i)
            pending.box_out.append(it.box_out)
            pending.labels.append(f"{i + 1}: {action_label(h, it.actions)}")
            pending.probabilities.append(it.probabilities)
            pending.confidence.append(it.confidence)

    def _send_iterations(self) -> None:
        """One chunk per entity for every iteration since the last flush: a chunk per frame
        would cost ~2 KB of Arrow schema each (10 KB a frame)."""
        p, n = self._pending, len(self._pending.step)
        if not n:
            return
        rec = self._rec
        indexes = [
            rr.TimeColumn("frame", sequence=np.asarray(p.frame)),
            rr.TimeColumn("step", sequence=np.asarray(p.step)),
            rr.TimeColumn("iter", sequence=np.asarray(p.iter)),
        ]
        out = _xywh(np.stack(p.box_out))  # (n, 4)
        rec.send_columns(
            f"{VIDEO}/iteration",
            indexes=indexes,
            columns=rr.Boxes2D.columns(
                centers=out[:, :2] + out[:, 2:] / 2,
                half_sizes=out[:, 2:] / 2,
                labels=p.labels,
                colors=np.tile(np.array(_CYAN, dtype=np.uint8), (n, 1)),
            ),
        )
        probs = np.stack(p.probabilities)  # (n, groups, actions)
        for g, group in enumerate(self.header.group_names):
            rec.send_columns(
                f"probabilities/{group}",
                indexes=indexes,
                columns=rr.Scalars.columns(scalars=probs[:, g, :].astype(np.float64)),
            )
        rec.send_columns(
            "confidence/iteration",
            indexes=indexes,
            columns=rr.Scalars.columns(scalars=np.asarray(p.confidence, dtype=np.float64)),
        )
        self._pending = _Pending()

    def _log_optional(self, name: str, box: np.ndarray | None) -> None:
        """``video/<name>``: ``box`` on its frames, cleared on the first frame without it."""
        path = f"{VIDEO}/{name}"
        if box is not None:
            self._rec.log(path, _boxes(box[None], _GREY, [name], 0.5))
            self._shown.add(path)
        elif path in self._shown:
            self._rec.log(path, rr.Clear(recursive=False))
            self._shown.discard(path)

    def _log_result(self, ft: FrameTrace) -> None:
        rec, f = self._rec, ft.index
        color = _RED if ft.failed else _GREEN
        rec.log(
            f"{VIDEO}/box",
            _boxes(ft.box[None], color, [f"q={ft.confidence:.2f}"], radius=1.5),
        )
        self._log_optional("refined", ft.tracked_box)  # the box the regression started from
        self._log_optional("predicted", ft.predicted_box)  # the motion prior's search start
        rec.log("confidence/final", rr.Scalars(ft.confidence))
        rec.log("confidence/threshold", rr.Scalars(self.options.confidence_threshold))
        rec.log("iterations", rr.Scalars(ft.n_iterations))
        rd, rc = ft.redetection, ft.recheck
        searched = rc is not None and len(rc.scores) > 0
        if rd is not None:
            if not searched:  # a frame-wide search after it: its candidates are the ones shown
                self._log_candidates(rd.candidates, rd.scores, rd.chosen)
            best = float(rd.scores[rd.chosen]) if len(rd.scores) else float("nan")
            self._event(
                f"frame {f}: re-detection over {len(rd.candidates)} candidates "
                f"(search scale {rd.search_scale:.2f}), best score {best:.3f}",
                "WARN",
            )
        if searched:
            assert rc is not None
            self._log_candidates(rc.candidates, rc.reference_scores, rc.chosen)
            k = rc.chosen if rc.chosen >= 0 else int(np.argmax(rc.reference_scores))
            online = float(rc.scores[k])  # NaN: below the reference's bar, not scored online
            found = (
                f"a candidate at confidence {'not scored' if np.isnan(online) else f'{online:.3f}'}"
            )
            found += f", reference {float(rc.reference_scores[k]):.3f}"
            if rc.frame_wide:
                what = "found the target at" if rc.chosen >= 0 else "found nothing; best"
                text = f"frame-wide search over {len(rc.scores)} candidates {what} {found}"
            else:
                what = (
                    "moved the box to"
                    if rc.chosen >= 0
                    else "confirmed the box with"
                    if rc.confirmed
                    else f"kept the box (sighting {rc.sightings} in a row elsewhere):"
                    if rc.sightings
                    else "kept the box; best"
                )
                ref = "?" if ft.reference_confidence is None else f"{ft.reference_confidence:.3f}"
                text = (
                    f"the reference model doubted the box ({ref}); "
                    f"recheck over {len(rc.scores)} candidates {what} {found}"
                )
            self._event(f"frame {f}: {text}", "WARN" if rc.chosen >= 0 else "INFO")
        if ft.failed:
            self._event(
                f"frame {f}: failure, confidence {ft.confidence:.3f} "
                f"<= {self.options.confidence_threshold}",
                "ERROR",
            )
        up = ft.update
        if up is not None:
            lag = f", collected {up.lag_frames} frames earlier" if up.lag_frames else ""
            self._event(
                f"frame {f}: model update ({up.reason}, {up.memory} memory of "
                f"{up.memory_frames} frames{lag}, {up.positives} pos / {up.negatives} neg, "
                f"{up.transform_samples} transform samples, {len(up.transform_losses)} iterations, "
                f"{up.seconds:.2f} s): transform loss {_losses(up.transform_losses)}, "
                f"confidence loss {_losses(up.confidence_losses)}",
                "INFO",
            )
            if up.transform_losses:
                rec.log("update/transform_loss", rr.Scalars(up.transform_losses[-1]))
            if up.confidence_losses:
                rec.log("update/confidence_loss", rr.Scalars(up.confidence_losses[-1]))

    def _log_candidates(self, boxes: np.ndarray, scores: np.ndarray, chosen: int) -> np.ndarray:
        """``video/candidates`` coloured by ``scores``, ``chosen`` (if >= 0) thicker; -> xywh."""
        xywh = _xywh(boxes)
        radii = np.full(len(xywh), 0.5, dtype=np.float32)
        if 0 <= chosen < len(radii):
            radii[chosen] = 2.0
        self._rec.log(
            f"{VIDEO}/candidates",
            rr.Boxes2D(
                array=xywh,
                array_format=rr.Box2DFormat.XYWH,
                colors=score_colors(scores),
                radii=radii,
            ),
        )
        self._candidates_shown = True
        return xywh

    # ------------------------------------------------------------------ lifetime
    def flush(self) -> None:
        """Push everything logged so far to the file; ``complete_bytes`` then ends on a
        message boundary."""
        self._send_iterations()
        self._rec.flush()
        self._last_flush = time.monotonic()
        try:
            self.complete_bytes = self.path.stat().st_size
        except FileNotFoundError:  # the run's folder was deleted under us
            self.complete_bytes = 0
        self.complete_frames = self.frames

    def close(self) -> None:
        """Flush and finish the file (footer and manifest). Idempotent."""
        if self._closed:
            return
        self._closed = True
        self._send_iterations()
        self._rec.flush()
        self._rec.disconnect()
        del self._rec  # the last reference: the stream is orphaned, its threads can go
        release_closed_streams()

    def __enter__(self) -> TraceRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _boxes(
    cxcywh: np.ndarray, color: tuple[int, int, int], labels: list[str] | None, radius: float
) -> rr.Boxes2D:
    return rr.Boxes2D(
        array=_xywh(cxcywh),
        array_format=rr.Box2DFormat.XYWH,
        colors=[color],
        labels=labels,
        radii=[radius],
    )


def _losses(values: tuple[float, ...]) -> str:
    if not values:
        return "-"
    if len(values) == 1:
        return f"{values[0]:.3f}"
    return f"{values[0]:.3f} -> {values[-1]:.3f}"


class FrameTap:
    """A frame source that remembers the last frame :meth:`iter_from` handed out, so the
    worker can record the very pixels the tracker saw without decoding them twice."""

    def __init__(self, source: FrameSource) -> None:
        self._source = source
        self.last: tuple[int, np.ndarray] | None = None

    def __len__(self) -> int:
        return len(self._source)

    def read(self, index: int) -> np.ndarray:
        return self._source.read(index)

    def iter_from(self, start: int) -> Iterator[tuple[int, np.ndarray]]:
        inner = self._source.iter_from(start)
        try:
            for item in inner:
                self.last = item
                yield item
        finally:
            close = getattr(inner, "close", None)
            if close is not None:
                close()

    def image(self, index: int) -> np.ndarray | None:
        return self.last[1] if self.last is not None and self.last[0] == index else None

    @staticmethod
    def wrap(sequence: Sequence) -> tuple[Sequence, FrameTap]:
        tap = FrameTap(sequence.source)
        return Sequence(sequence.name, sequence.groundtruth, tap), tap


class SequenceRecording:
    """``timr track --rrd FILE``: a recording of a core sequence as it is tracked. Track
    :attr:`sequence` (it hands the recorder the frames the tracker reads), call :meth:`log`
    per frame and :meth:`close` at the end (also after an interrupt: the file is valid)."""

    def __init__(
        self,
        path: Path | str,
        header: TraceHeader,
        sequence: Sequence,
        options: RecordingOptions | None = None,
    ) -> None:
        self.sequence, self._tap = FrameTap.wrap(sequence)
        context = RunContext(
            run_id=uuid.uuid4().hex,
            name=f"{sequence.name} ({header.mode}, seed {header.seed})",
            groundtruth=np.asarray(sequence.groundtruth),
        )
        self.recorder = TraceRecorder(path, header, context, options)

    def log(self, ft: FrameTrace) -> None:
        self.recorder.log_frame(ft, self._tap.image(ft.index))

    def close(self) -> None:
        self.recorder.close()

    def __enter__(self) -> SequenceRecording:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def matching_images(
    frames: Iterable[FrameTrace], images: Iterator[tuple[int, np.ndarray]]
) -> Iterator[tuple[FrameTrace, np.ndarray | None]]:
    """Pairs each traced frame with its image from an ``(index, image)`` stream in order
    (a sequence's ``iter_frames``); None where the stream has no such frame."""
    pending: tuple[int, np.ndarray] | None = None
    for ft in frames:
        while pending is None or pending[0] < ft.index:
            pending = next(images, None)
            if pending is None:
                break
        if pending is not None and pending[0] == ft.index:
            yield ft, pending[1]
        else:
            yield ft, None


def write_recording(
    path: Path | str,
    header: TraceHeader,
    frames: Iterable[FrameTrace],
    images: Iterator[tuple[int, np.ndarray]] | None,
    context: RunContext,
    options: RecordingOptions | None = None,
) -> Path:
    """A whole recording from a trace (and the frames' images, in order) in one go."""
    with TraceRecorder(path, header, context, options) as recorder:
        if images is None:
            for ft in frames:
                recorder.log_frame(ft, None)
        else:
            for ft, image in matching_images(frames, images):
                recorder.log_frame(ft, image)
    return Path(path)
