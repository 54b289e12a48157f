"""Benchmarking trackers on dataset roots: OTB one-pass and VOT supervised evaluation.

The work is cut into **units**, one per (tracker, sequence, seed, protocol), run once each:

- Seeds multiply only stochastic peers (TIMR, and OpenCV's MIL, see
  :mod:`tracker_core.peers`); deterministic ones (CSRT, KCF, Nano) run with seed 0 only,
  since more seeds would repeat the same boxes.
- Tracking starts on the first frame with finite ground truth (initialised there with the
  ground-truth box) and runs to the end, or ``max_frames`` frames from the start (the start
  frame included, as ``timr track --max-frames``). Frames whose ground truth is NaN (absent
  target, not annotated) are tracked but masked out of every metric.
- **OTB one-pass** (``otb``): the result of the start frame is its ground-truth box, and it
  is scored like every other frame, as the OTB toolkit and pysot do (results files have a
  row for frame 1). A sequence with no ground truth after its start frame (GOT-10k's test
  split) is tracked but not scored (its only scored frame would be the given box).
- **VOT supervised** (``vot``): a failure is a frame with ground truth where the IoU is 0;
  the tracker is re-initialised ``vot_skip`` (5) frames later, on the first frame from
  there that has ground truth (:func:`tracker_core.metrics.next_init`). Accuracy leaves out
  ``vot_burnin`` (10) frames after each (re)initialisation.

Each finished unit writes ``results/<tracker>/<seq>_s<seed>.txt`` (``results_vot/`` for
the supervised protocol) in OTB text format (1-based ``x,y,w,h``, one row per frame from
frame 0, ``nan`` rows before the start frame and wherever the tracker was not running)
and a JSON sidecar next to it (fps, mean iterations, seconds, frames, the unit's settings,
and the (re)initialisation and failure frames for ``vot``). Both are written atomically
(temporary file + rename), the sidecar last, so a unit counts as done exactly when its
sidecar exists and its settings match: reruns resume, and a changed setting (e.g.
``max_frames``) reruns the units it affects. Workers only compute; the main process writes
every file, so with Ray the output folder need not be shared with the cluster (the dataset
roots must be readable at the same paths on every node).

Scale-out: ``jobs > 1`` runs units in a local process pool (``spawn``ed workers, torch and
OpenCV threads per worker ``max(1, cores // jobs)``); ``ray_address`` runs them on a Ray
cluster through ``ray.util.multiprocessing.Pool`` (one CPU, one thread per worker; ``auto``
joins a running cluster, ``local`` starts one here). A unit that raises is reported and
left out of the summary; the others go on.

Aggregation (``summary.json``): per sequence, the mean over seeds of AUC, precision@20 and
normalised precision@0.2 (with the std of AUC over seeds); per tracker, the mean over
seeds of the set scores (each sequence weighs the same, :func:`~tracker_core.metrics.
score_set`) and the std of AUC over seeds. fps is tracked frames over tracking seconds
(the initialisation frame and its training excluded), pooled over every run;
``mean_iterations`` (iterative trackers only) likewise per tracked frame. For ``vot``:
accuracy is the mean over seeds per sequence, then the frame-weighted mean over sequences
(vot-toolkit's weighted average); robustness is the number of failures, mean over seeds,
summed over sequences (``failure_rate``: per 100 frames); EAO pools the fragments of every
run of every seed (:func:`~tracker_core.metrics.eao`) over ``eao_interval`` (VOT2017/2018's
100..356). When the longest tracked sequence is shorter than that interval's start, the
interval becomes 1..(longest - 1) for every tracker alike, with a warning, and the interval
used is recorded in the summary's config.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib.util
import json
import logging
import multiprocessing
import os
import platform
import time
from collections.abc import Iterable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
import torch
from tqdm import tqdm

import tracker_core
from tracker_core import datasets, metrics
from tracker_core.datasets import find_sequences, read_otb_boxes, write_otb_boxes
from tracker_core.folds import assign_folds, fold_weights
from tracker_core.params import TrackerParams, resolve_precision
from tracker_core.peers import SingleObjectTracker, make_peer, peer_spec

logger = logging.getLogger(__name__)

Protocol = Literal["otb", "vot"]
PROTOCOLS: dict[str, tuple[Protocol, ...]] = {
    "otb": ("otb",),
    "vot": ("vot",),
    "both": ("otb", "vot"),
}
RESULT_DIRS: dict[Protocol, str] = {"otb": "results", "vot": "results_vot"}
RAY_MISSING = "--ray needs Ray: pip install 'timr-studio[ray]' (or pip install 'ray>=2.9')"


# --------------------------------------------------------------------------- configuration


@dataclass(frozen=True)
class EvalConfig:
    """One ``timr eval`` run (see the module doc for every choice)."""

    roots: tuple[Path, ...]
    trackers: tuple[str, ...]
    out: Path
    seeds: int = 1
    protocol: str = "otb"  # otb | vot | both
    max_frames: int | None = None
    weights: Path | None = None
    nano_dir: Path | None = None
    jobs: int = 1
    ray_address: str | None = None
    vot_skip: int = 5  # re-initialise 5 frames after a failure (VOT2013-2019)
    vot_burnin: int = 10  # frames after a (re)init left out of accuracy
    eao_interval: tuple[int, int] = (100, 356)  # VOT2017/2018
    timr_params: TrackerParams | None = None  # a TIMR variant (None: TrackerParams' defaults)
    backbone: str | None = None  # with weights "random": the trunk (None: VGG-M)
    # torch and OpenCV threads per run (None: cores // jobs). A seed gives other boxes on
    # another thread count (float sums in another order), so it is recorded in every result.
    threads: int | None = None
    progress: bool = True
    # cross-validation: ``weights`` is a template with ``{fold}``, and each sequence is
    # tracked with the weights of the fold (of ``folds``) that held it out
    # (:mod:`tracker_core.folds`)
    folds: int | None = None

    def __post_init__(self) -> None:
        if not self.roots:
            raise ValueError("give at least one dataset root")
        if not self.trackers:
            raise ValueError("give at least one tracker")
        for name in self.trackers:
            peer_spec(name)  # ValueError naming the known trackers
        if len(set(self.trackers)) != len(self.trackers):
            raise ValueError(f"trackers named twice: {', '.join(self.trackers)}")
        if "nano" in self.trackers and self.nano_dir is None:
            raise ValueError("tracker nano needs --nano-dir (the NanoTrack ONNX files)")
        if self.protocol not in PROTOCOLS:
            raise ValueError(f"protocol must be one of {', '.join(PROTOCOLS)}")
        if self.seeds < 1 or self.jobs < 1:
            raise ValueError("seeds and jobs must be at least 1")
        if self.threads is not None and self.threads < 1:
            raise ValueError("threads must be at least 1")
        if self.folds is not None:
            if self.folds < 2:
                raise ValueError("folds must be at least 2")
            fold_weights(str(self.weights or ""), 0)  # ValueError without {fold}
        if self.max_frames is not None and self.max_frames < 1:
            raise ValueError("max_frames must be at least 1")
        if self.vot_skip < 1 or self.vot_burnin < 0:
            raise ValueError("vot_skip must be >= 1 and vot_burnin >= 0")
        if self.ray_address is not None and importlib.util.find_spec("ray") is None:
            raise ValueError(RAY_MISSING)

    @property
    def protocols(self) -> tuple[Protocol, ...]:
        return PROTOCOLS[self.protocol]

    def seeds_for(self, tracker: str) -> tuple[int, ...]:
        return tuple(range(self.seeds)) if peer_spec(tracker).stochastic else (0,)

    @property
    def threads_per_run(self) -> int:
        return self.threads or max(1, _available_cores() // self.jobs)


@dataclass(frozen=True)
class WorkUnit:
    """One tracker on one sequence with one seed under one protocol (picklable)."""

    tracker: str
    root: str  # the dataset root the sequence is found under
    sequence: str
    seed: int
    protocol: Protocol
    max_frames: int | None
    weights: str | None
    nano_dir: str | None
    vot_skip: int
    timr_params: TrackerParams | None = None
    backbone: str | None = None
    threads: int = 1

    @property
    def key(self) -> str:
        return f"{self.protocol}:{self.tracker}/{self.sequence}_s{self.seed}"

    def settings(self) -> dict[str, Any]:
        """What the result depends on: recorded in the sidecar, compared on resume."""
        s: dict[str, Any] = {
            "tracker": self.tracker,
            "sequence": self.sequence,
            "seed": self.seed,
            "protocol": self.protocol,
            "max_frames": self.max_frames,
            "threads": self.threads,
        }
        if self.tracker.startswith("timr"):
            s["weights"] = self.weights
            s["backbone"] = self.backbone
            # the effective parameters (defaults included, "auto" resolved for this CPU), so
            # a change of defaults, or of machine kind, reruns
            params = self.timr_params or TrackerParams(
                mode="st" if self.tracker == "timr-st" else "mt"
            )
            s["timr_params"] = dataclasses.asdict(resolve_precision(params))
        if self.tracker == "nano":
            s["nano_dir"] = self.nano_dir
        if self.protocol == "vot":
            s["vot_skip"] = self.vot_skip
        return s

    def result_path(self, out: Path) -> Path:
        return out / RESULT_DIRS[self.protocol] / self.tracker / f"{self.sequence}_s{self.seed}.txt"


def sidecar_path(result_path: Path) -> Path:
    return result_path.with_suffix(".json")


# --------------------------------------------------------------------------- running a tracker


@dataclass(frozen=True)
class RunRecord:
    """What one run of a tracker over a sequence produced."""

    boxes: np.ndarray  # (end, 4) xywh; NaN before the start and where it was not running
    start: int
    tracked_frames: int  # frames after an initialisation (the init frames excluded)
    track_seconds: float
    init_seconds: float
    iterations: int | None  # total over tracked frames (iterative trackers only)
    inits: tuple[int, ...]
    failures: tuple[int, ...]


def first_frame_with_groundtruth(groundtruth: np.ndarray) -> int | None:
    finite = np.flatnonzero(np.isfinite(groundtruth).all(axis=1))
    return int(finite[0]) if finite.size else None


def frame_window(seq: datasets.Sequence, max_frames: int | None) -> tuple[int, int] | None:
    """``(start, end)`` frames a unit runs over; None when no frame has ground truth."""
    start = first_frame_with_groundtruth(seq.groundtruth)
    if start is None:
        return None
    end = len(seq) if max_frames is None else min(len(seq), start + max_frames)
    return start, end


def run_tracker(
    peer: SingleObjectTracker,
    seq: datasets.Sequence,
    start: int,
    end: int,
    *,
    reinit_after: int | None = None,
) -> RunRecord:
    """Run ``peer`` over frames ``start..end-1``, initialised on ``start``'s ground truth.

    ``reinit_after=None``: one pass (OTB). Otherwise VOT's supervised protocol: a frame
    with ground truth and IoU 0 is a failure, and the peer is re-initialised
    ``reinit_after`` frames later, on the first frame from there with ground truth.
    """
    gt = seq.groundtruth
    has_gt = np.isfinite(gt).all(axis=1)
    boxes = np.full((end, 4), np.nan, dtype=np.float64)
    inits: list[int] = []
    failures: list[int] = []
    due: int | None = start  # the next (re)initialisation is due from this frame on
    tracked, iterations, track_s, init_s = 0, 0, 0.0, 0.0
    for i, frame in seq.iter_frames(start):
        if i >= end or (due is not None and due >= end):
            break
        if due is not None:
            if i < due or not has_gt[i]:
                continue
            t0 = time.perf_counter()
            peer.initialize(frame, gt[i])
            init_s += time.perf_counter() - t0
            boxes[i] = gt[i]
            inits.append(i)
            due = None
            continue
        result = peer.track(frame)
        boxes[i] = result.box_xywh
        tracked += 1
        track_s += result.seconds
        iterations += result.iterations or 0
        if reinit_after is not None and has_gt[i] and _lost(boxes[i], gt[i]):
            failures.append(i)
            due = metrics.next_init(i, end, reinit_after)
            if due is None:
                break
    return RunRecord(
        boxes=boxes,
        start=start,
        tracked_frames=tracked,
        track_seconds=track_s,
        init_seconds=init_s,
        iterations=iterations if peer.iterative else None,
        inits=tuple(inits),
        failures=tuple(failures),
    )


def _lost(box_xywh: np.ndarray, gt_xywh: np.ndarray) -> bool:
    """VOT's failure: no overlap at all with the ground truth."""
    return bool(metrics.iou_xywh(box_xywh.reshape(1, 4), gt_xywh.reshape(1, 4))[0] <= 0.0)


# --------------------------------------------------------------------------- work units


@functools.lru_cache(maxsize=16)
def sequences_under(root: str) -> dict[str, datasets.Sequence]:
    """The sequences of a dataset root by name (cached per process: workers scan once)."""
    found: dict[str, datasets.Sequence] = {}
    for seq in find_sequences(root):
        if seq.name in found:
            raise ValueError(f"{root}: two sequences are named {seq.name!r}")
        found[seq.name] = seq
    return found


@dataclass(frozen=True)
class UnitOutput:
    """What a worker sends back: the run and its sidecar, or the error that stopped it."""

    unit: WorkUnit
    record: RunRecord | None
    meta: dict[str, Any] = field(default_factory=dict)
    error: str | None = None


def execute_unit(unit: WorkUnit) -> UnitOutput:
    """Run one unit (in any process). Errors come back as :attr:`UnitOutput.error`, so one
    broken sequence does not stop the others."""
    try:
        _use_threads(unit.threads)
        seq = sequences_under(unit.root)[unit.sequence]
        window = frame_window(seq, unit.max_frames)
        if window is None:
            raise ValueError(f"{unit.sequence}: no frame has ground truth to start from")
        peer = make_peer(
            unit.tracker,
            seed=unit.seed,
            weights=Path(unit.weights) if unit.weights else None,
            nano_dir=Path(unit.nano_dir) if unit.nano_dir else None,
            timr_params=unit.timr_params,
            backbone=unit.backbone,
        )
        reinit = unit.vot_skip if unit.protocol == "vot" else None
        record = run_tracker(peer, seq, *window, reinit_after=reinit)
    except Exception as exc:  # reported per unit: the other units go on
        logger.debug("%s failed", unit.key, exc_info=True)
        return UnitOutput(unit, None, error=f"{type(exc).__name__}: {exc}")
    return UnitOutput(unit, record, _meta(unit, record))


def _meta(unit: WorkUnit, record: RunRecord) -> dict[str, Any]:
    tracked = record.tracked_frames
    meta: dict[str, Any] = {
        "tracker": unit.tracker,
        "sequence": unit.sequence,
        "seed": unit.seed,
        "protocol": unit.protocol,
        "start_frame": record.start,
        "n_frames": len(record.boxes) - record.start,
        "tracked_frames": tracked,
        "fps": tracked / record.track_seconds if record.track_seconds > 0 else None,
        "mean_iterations": (
            record.iterations / tracked if record.iterations is not None and tracked else None
        ),
        "iterations": record.iterations,
        "seconds": record.init_seconds + record.track_seconds,
        "init_seconds": record.init_seconds,
        "track_seconds": record.track_seconds,
        "config": unit.settings(),
        "versions": versions(),
    }
    if unit.protocol == "vot":
        meta["inits"] = list(record.inits)
        meta["failures"] = list(record.failures)
    return meta


def versions() -> dict[str, str]:
    return {
        "timr": tracker_core.__version__,
        "torch": torch.__version__,
        "opencv": cv2.__version__,
        "numpy": np.__version__,
        "python": platform.python_version(),
    }


def _worker_init() -> None:
    _die_with_parent()


def _use_threads(threads: int) -> None:
    """Each unit runs on its recorded thread count, in whatever process it lands."""
    torch.set_num_threads(threads)
    cv2.setNumThreads(threads)


def _die_with_parent() -> None:
    """Linux: a worker gets SIGTERM when the eval process dies, even by SIGKILL.

    Without it a killed `timr eval` left its workers tracking on as orphans (seen here).
    """
    try:
        import ctypes
        import signal

        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):  # not Linux / no glibc: best effort only
        pass


def _available_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def _run_local_pool(units: Sequence[WorkUnit], jobs: int) -> Iterator[UnitOutput]:
    # Spinning OpenMP waits make workers fight over the cores (docs/tracker.md: a region pass
    # 962 ms -> 182 ms at load 18); torch reads this when a spawned worker imports it.
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    pool = ProcessPoolExecutor(
        max_workers=min(jobs, len(units)),
        mp_context=multiprocessing.get_context("spawn"),  # no fork after torch threads
        initializer=_worker_init,
    )
    try:
        futures = [pool.submit(execute_unit, u) for u in units]
        for future in as_completed(futures):
            yield future.result()
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _run_ray_pool(units: Sequence[WorkUnit], address: str, jobs: int) -> Iterator[UnitOutput]:
    try:
        import ray
        from ray.util.multiprocessing import Pool
    except ImportError as exc:
        raise RuntimeError(RAY_MISSING) from exc
    started_here = not ray.is_initialized()
    processes = min(jobs, len(units)) if jobs > 1 else None
    try:
        with Pool(processes=processes, initializer=_worker_init, ray_address=address) as pool:
            yield from pool.imap_unordered(execute_unit, units)
    finally:
        if started_here and ray.is_initialized():
            ray.shutdown()


def run_units(
    units: Sequence[WorkUnit], jobs: int = 1, ray_address: str | None = None
) -> Iterator[UnitOutput]:
    """Outputs of ``units`` as they finish: here, in a process pool, or on Ray."""
    if not units:
        return iter(())
    if ray_address is not None:
        return _run_ray_pool(units, ray_address, jobs)
    if jobs > 1:
        return _run_local_pool(units, jobs)
    return (execute_unit(u) for u in units)


# --------------------------------------------------------------------------- result files


def _atomic(path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    return path.with_name(f".{path.name}.{os.getpid()}.tmp")


def write_json_atomic(path: Path, data: Any) -> None:
    tmp = _atomic(path)
    tmp.write_text(json.dumps(data, indent=2, allow_nan=False) + "\n", encoding="utf-8")
    os.replace(tmp, path)


def save_output(out: Path, output: UnitOutput) -> None:
    """Write a finished unit: boxes first, the sidecar (the 'done' mark) last."""
    assert output.record is not None
    path = output.unit.result_path(out)
    tmp = _atomic(path)
    write_otb_boxes(tmp, output.record.boxes)
    os.replace(tmp, path)
    write_json_atomic(sidecar_path(path), output.meta)


def load_done(out: Path, unit: WorkUnit) -> tuple[np.ndarray, dict[str, Any]] | None:
    """A unit's saved boxes and sidecar, if it is done with the same settings."""
    path = unit.result_path(out)
    meta_path = sidecar_path(path)
    if not (path.is_file() and meta_path.is_file()):
        return None
    try:
        meta = json.loads(meta_path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        logger.warning("%s: unreadable, running the unit again", meta_path)
        return None
    if meta.get("config") != json.loads(json.dumps(unit.settings())):  # as JSON reads back
        logger.info("%s: settings changed, running the unit again", unit.key)
        return None
    return read_otb_boxes(path), meta


# --------------------------------------------------------------------------- planning


@dataclass(frozen=True)
class Dataset:
    """The sequences of every root, by name, and where each came from."""

    sequences: dict[str, datasets.Sequence]
    roots: dict[str, str]  # sequence name -> root
    skipped: tuple[str, ...]  # sequences without any ground truth (nothing to start from)


def discover(roots: Iterable[Path]) -> Dataset:
    """Scan the roots afresh (and fill this process's cache for in-process units)."""
    sequences_under.cache_clear()
    sequences: dict[str, datasets.Sequence] = {}
    where: dict[str, str] = {}
    skipped: list[str] = []
    for root in roots:
        key = str(Path(root).resolve())
        for name, seq in sequences_under(key).items():
            if name in where:
                raise ValueError(
                    f"sequence {name!r} is in both {where[name]} and {key}: "
                    "results are stored by sequence name"
                )
            where[name] = key
            if first_frame_with_groundtruth(seq.groundtruth) is None:
                logger.warning("%s: no ground truth on any frame, skipped", name)
                skipped.append(name)
                continue
            sequences[name] = seq
    return Dataset(sequences, where, tuple(skipped))


def unit_weights(config: EvalConfig, data: Dataset) -> dict[str, str | None]:
    """The checkpoint each sequence is tracked with (per fold with ``folds``)."""
    if config.folds is None:
        weights = str(config.weights) if config.weights else None
        return dict.fromkeys(data.sequences, weights)
    fold = assign_folds(data.sequences, config.folds)
    per_name: dict[str, str | None] = {
        name: fold_weights(str(config.weights), fold[name]) for name in data.sequences
    }
    missing = sorted({w for w in per_name.values() if w and not Path(w).is_file()})
    if missing:
        raise ValueError(f"fold checkpoints not found: {', '.join(missing)}")
    return per_name


def plan_units(config: EvalConfig, data: Dataset) -> list[WorkUnit]:
    """Every unit, the slowest first (TIMR, long sequences) so pools finish together."""
    weights = unit_weights(config, data)
    units = [
        WorkUnit(
            tracker=tracker,
            root=data.roots[name],
            sequence=name,
            seed=seed,
            protocol=protocol,
            max_frames=config.max_frames,
            weights=weights[name],
            nano_dir=str(config.nano_dir) if config.nano_dir else None,
            vot_skip=config.vot_skip,
            timr_params=config.timr_params,
            backbone=config.backbone,
            threads=config.threads_per_run,
        )
        for protocol in config.protocols
        for tracker in config.trackers
        for name in data.sequences
        for seed in config.seeds_for(tracker)
    ]

    def cost(u: WorkUnit) -> tuple[bool, int]:
        return (not peer_spec(u.tracker).iterative, -len(data.sequences[u.sequence]))

    return sorted(units, key=cost)


# --------------------------------------------------------------------------- the whole run


@dataclass(frozen=True)
class EvalResult:
    summary: dict[str, Any]
    computed: int  # units run now
    skipped: int  # units already done (resumed)
    errors: dict[str, str]  # unit key -> error


def run_evaluation(config: EvalConfig) -> EvalResult:
    """Run every unit not done yet, then write ``summary.json`` and the plots."""
    data = discover(config.roots)
    if not data.sequences:
        raise ValueError(
            f"no sequences with ground truth under {', '.join(map(str, config.roots))}"
        )
    units = plan_units(config, data)
    done: dict[WorkUnit, tuple[np.ndarray, dict[str, Any]]] = {}
    todo: list[WorkUnit] = []
    for unit in units:
        saved = load_done(config.out, unit)
        if saved is None:
            todo.append(unit)
        else:
            done[unit] = saved
    logger.info(
        "%d sequences, %d units: %d done already, %d to run",
        len(data.sequences),
        len(units),
        len(done),
        len(todo),
    )
    errors: dict[str, str] = {}
    bar = tqdm(total=len(todo), unit="run", desc="timr eval", disable=not config.progress)
    try:
        for output in run_units(todo, config.jobs, config.ray_address):
            bar.update(1)
            bar.set_postfix_str(output.unit.key, refresh=False)
            if output.error is not None or output.record is None:
                errors[output.unit.key] = output.error or "no result"
                logger.error("%s: %s", output.unit.key, output.error)
                continue
            save_output(config.out, output)
            done[output.unit] = (output.record.boxes, output.meta)
    finally:
        bar.close()
    summary, curves = summarise(config, data, done)
    config.out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(config.out / "summary.json", summary)
    if summary["trackers"]:
        write_json_atomic(config.out / "curves.json", curves)
        plot_curves(summary, curves, config.out)
    return EvalResult(summary, len(todo) - len(errors), len(units) - len(todo), errors)


# --------------------------------------------------------------------------- summary


def _scoreable(seq: datasets.Sequence, start: int, end: int) -> bool:
    """Ground truth on some frame after the start (else only the given box is scored)."""
    return bool(np.isfinite(seq.groundtruth[start + 1 : end]).all(axis=1).any())


def _mean(values: Sequence[float]) -> float:
    return float(np.mean(values))


def _ratio(num: float, den: float) -> float | None:
    return num / den if den > 0 else None


def _scores_entry(
    scores: Sequence[metrics.SequenceScores | metrics.SetScores],
    metas: Sequence[dict[str, Any]],
    iterative: bool,
) -> dict[str, Any]:
    """Means (and AUC spread) over seeds, pooled speed, iterations for iterative trackers."""
    entry: dict[str, Any] = {
        "auc": _mean([s.auc for s in scores]),
        "auc_std": float(np.std([s.auc for s in scores])),
        "prec20": _mean([s.prec20 for s in scores]),
        "norm_prec20": _mean([s.norm_prec20 for s in scores]),
        "fps": _pooled_fps(metas),
    }
    if iterative:
        entry["mean_iterations"] = _pooled_iterations(metas)
    return entry


def _otb_tracker(
    config: EvalConfig,
    tracker: str,
    runs: dict[str, dict[int, tuple[metrics.SequenceScores, dict[str, Any]]]],
) -> tuple[dict[str, Any], np.ndarray, np.ndarray]:
    """The summary of one tracker, and its success and precision curves (mean over seeds)."""
    iterative = peer_spec(tracker).iterative
    seeds = sorted({s for per_seed in runs.values() for s in per_seed})
    per_seed = [
        metrics.score_set([runs[name][s][0] for name in runs if s in runs[name]]) for s in seeds
    ]
    metas = [meta for per in runs.values() for _, meta in per.values()]
    entry = _scores_entry(per_seed, metas, iterative)
    sequences: dict[str, Any] = {}
    for name, by_seed in runs.items():
        scores = [by_seed[s][0] for s in sorted(by_seed)]
        seq_entry = _scores_entry(scores, [by_seed[s][1] for s in sorted(by_seed)], iterative)
        seq_entry["seeds"] = [
            _seed_entry(seed, *by_seed[seed], iterative) for seed in sorted(by_seed)
        ]
        sequences[name] = seq_entry
    entry["sequences"] = sequences
    success = np.mean([p.success for p in per_seed], axis=0)
    precision = np.mean([p.precision for p in per_seed], axis=0)
    return entry, success, precision


def _seed_entry(
    seed: int, scores: metrics.SequenceScores, meta: dict[str, Any], iterative: bool
) -> dict[str, Any]:
    entry: dict[str, Any] = {
        "seed": seed,
        "auc": scores.auc,
        "prec20": scores.prec20,
        "norm_prec20": scores.norm_prec20,
        "fps": meta["fps"],
        "n_frames": meta["n_frames"],
        "n_valid": scores.n_valid,
    }
    if iterative:
        entry["mean_iterations"] = meta["mean_iterations"]
    return entry


def _pooled_fps(metas: Sequence[dict[str, Any]]) -> float | None:
    return _ratio(sum(m["tracked_frames"] for m in metas), sum(m["track_seconds"] for m in metas))


def _pooled_iterations(metas: Sequence[dict[str, Any]]) -> float | None:
    total = sum(m["iterations"] or 0 for m in metas)
    return _ratio(total, sum(m["tracked_frames"] for m in metas))


def _eao_interval(config: EvalConfig, longest: int) -> tuple[int, int]:
    low, high = config.eao_interval
    if longest - 1 < low:
        fitted = (1, max(1, longest - 1))
        logger.warning(
            "EAO interval %d..%d lies past the longest sequence (%d frames): using %d..%d",
            low,
            high,
            longest,
            *fitted,
        )
        return fitted
    return low, high


def _vot_tracker(
    config: EvalConfig,
    data: Dataset,
    runs: dict[str, dict[int, tuple[np.ndarray, dict[str, Any]]]],
    interval: tuple[int, int],
) -> dict[str, Any]:
    all_runs: list[metrics.SupervisedRun] = []
    all_gts: list[np.ndarray] = []
    sequences: dict[str, Any] = {}
    accuracy_sum, weight_sum, failures_sum = 0.0, 0, 0.0
    for name, by_seed in runs.items():
        seq = data.sequences[name]
        accuracies, failures = [], []
        for seed in sorted(by_seed):
            boxes, meta = by_seed[seed]
            run = metrics.SupervisedRun(
                boxes=boxes,
                failures=np.asarray(meta["failures"], dtype=np.int64),
                inits=np.asarray(meta["inits"], dtype=np.int64),
            )
            gt = seq.groundtruth[: len(boxes)]
            accuracies.append(metrics.accuracy(run, gt, burnin=config.vot_burnin))
            failures.append(metrics.robustness(run))
            all_runs.append(run)
            all_gts.append(gt)
        n_frames = int(next(iter(by_seed.values()))[1]["n_frames"])
        accuracy = _mean(accuracies)
        sequences[name] = {
            "accuracy": accuracy,
            "robustness": _mean(failures),
            "seeds": sorted(by_seed),
        }
        accuracy_sum += accuracy * n_frames
        weight_sum += n_frames
        failures_sum += _mean(failures)
    try:
        eao: float | None = metrics.eao(all_runs, all_gts, *interval)
    except ValueError as exc:  # every fragment failed before the interval starts
        logger.warning("EAO not defined here: %s", exc)
        eao = None
    return {
        "accuracy": accuracy_sum / weight_sum if weight_sum else 0.0,
        "robustness": failures_sum,
        "failure_rate": 100.0 * failures_sum / weight_sum if weight_sum else 0.0,
        "eao": eao,
        "sequences": sequences,
    }


def summarise(
    config: EvalConfig,
    data: Dataset,
    done: dict[WorkUnit, tuple[np.ndarray, dict[str, Any]]],
) -> tuple[dict[str, Any], dict[str, Any]]:
    """``summary.json`` from the finished units (see the module doc for the aggregation),
    and each tracker's success and precision curves (``curves.json``, for the plots)."""
    unscored = sorted(
        name
        for name, seq in data.sequences.items()
        if not _scoreable(seq, *_window(seq, config.max_frames))
    )
    otb: dict[str, dict[str, dict[int, tuple[metrics.SequenceScores, dict[str, Any]]]]] = {}
    vot: dict[str, dict[str, dict[int, tuple[np.ndarray, dict[str, Any]]]]] = {}
    for unit, (boxes, meta) in done.items():
        if unit.sequence in unscored:
            continue
        if unit.protocol == "otb":
            gt = data.sequences[unit.sequence].groundtruth[: len(boxes)]
            start = int(meta["start_frame"])
            scores = metrics.score_sequence(boxes[start:], gt[start:])
            otb.setdefault(unit.tracker, {}).setdefault(unit.sequence, {})[unit.seed] = (
                scores,
                meta,
            )
        else:
            vot.setdefault(unit.tracker, {}).setdefault(unit.sequence, {})[unit.seed] = (
                boxes,
                meta,
            )
    trackers: dict[str, Any] = {}
    curves: dict[str, Any] = {}
    for tracker in config.trackers:
        if tracker in otb:
            entry, success, precision = _otb_tracker(config, tracker, otb[tracker])
            trackers[tracker] = entry
            curves[tracker] = {"success": success.tolist(), "precision": precision.tolist()}
    summary: dict[str, Any] = {"trackers": trackers}
    longest = max(
        (int(m["n_frames"]) for per in vot.values() for s in per.values() for _, m in s.values()),
        default=0,
    )
    interval = _eao_interval(config, longest) if vot else config.eao_interval
    if "vot" in config.protocols:
        summary["vot"] = {
            tracker: _vot_tracker(config, data, vot[tracker], interval)
            for tracker in config.trackers
            if tracker in vot
        }
    summary["config"] = _config_entry(config, data, unscored, interval)
    curves["success_thresholds"] = metrics.SUCCESS_THRESHOLDS.tolist()
    curves["precision_thresholds"] = metrics.PRECISION_THRESHOLDS.tolist()
    return _jsonable(summary), _jsonable(curves)


def _window(seq: datasets.Sequence, max_frames: int | None) -> tuple[int, int]:
    window = frame_window(seq, max_frames)
    assert window is not None  # discover() dropped sequences without ground truth
    return window


def _config_entry(
    config: EvalConfig, data: Dataset, unscored: list[str], interval: tuple[int, int]
) -> dict[str, Any]:
    entry: dict[str, Any] = {
        "roots": [str(r) for r in config.roots],
        "trackers": list(config.trackers),
        "seeds": config.seeds,
        "seeds_per_tracker": {t: list(config.seeds_for(t)) for t in config.trackers},
        "protocol": config.protocol,
        "max_frames": config.max_frames,
        "weights": str(config.weights) if config.weights else None,
        "nano_dir": str(config.nano_dir) if config.nano_dir else None,
        "timr_params": dataclasses.asdict(config.timr_params) if config.timr_params else None,
        "backbone": config.backbone,
        "threads": config.threads_per_run,
        "jobs": config.jobs,
        "ray": config.ray_address,
        "sequences": sorted(data.sequences),
        "folds": config.folds,
        "fold_of": assign_folds(data.sequences, config.folds) if config.folds else None,
        "unscored_sequences": unscored,
        "skipped_sequences": list(data.skipped),
        "versions": versions(),
    }
    if "vot" in config.protocols:
        entry["vot"] = {
            "skip": config.vot_skip,
            "burnin": config.vot_burnin,
            "eao_interval": list(interval),
        }
    return entry


def _jsonable(value: Any) -> Any:
    """Plain JSON values: numpy scalars to Python, non-finite floats to None."""
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not np.isfinite(value):
        return None
    return value


# --------------------------------------------------------------------------- reports


def format_table(summary: dict[str, Any]) -> str:
    """The summary as text tables (one-pass, then supervised), best AUC / EAO first."""
    lines: list[str] = []
    trackers = summary.get("trackers", {})
    if trackers:
        lines.append(
            f"{'tracker':<10} {'AUC':>7} {'±std':>6} {'P@20':>6} {'NP@0.2':>7} "
            f"{'fps':>7} {'iters':>6}"
        )
        for name, t in sorted(trackers.items(), key=lambda kv: -kv[1]["auc"]):
            iters = t.get("mean_iterations")
            lines.append(
                f"{name:<10} {t['auc']:>7.3f} {t['auc_std']:>6.3f} {t['prec20']:>6.3f} "
                f"{t['norm_prec20']:>7.3f} {_num(t['fps'], 1):>7} {_num(iters, 2):>6}"
            )
        lines += ["", *_sequence_table(trackers)]
    vot = summary.get("vot", {})
    if vot:
        if lines:
            lines.append("")
        lines.append(f"{'tracker':<10} {'A':>7} {'R':>7} {'R/100f':>7} {'EAO':>7}")
        for name, v in sorted(vot.items(), key=lambda kv: -(kv[1]["eao"] or 0.0)):
            lines.append(
                f"{name:<10} {v['accuracy']:>7.3f} {v['robustness']:>7.2f} "
                f"{v['failure_rate']:>7.2f} {_num(v['eao'], 3):>7}"
            )
    return "\n".join(lines)


def _sequence_table(trackers: dict[str, Any]) -> list[str]:
    """AUC per sequence (rows) and tracker (columns): mean over seeds ± their std."""
    names = sorted(trackers, key=lambda n: -trackers[n]["auc"])
    seqs = sorted({s for t in trackers.values() for s in t["sequences"]})
    width = max([8, *(len(s) for s in seqs)])
    lines = [f"{'AUC':<{width}} " + " ".join(f"{n:>13}" for n in names)]
    for seq in seqs:
        cells = []
        for n in names:
            entry = trackers[n]["sequences"].get(seq)
            cells.append(f"{entry['auc']:>6.3f} ±{entry['auc_std']:.3f}" if entry else f"{'-':>13}")
        lines.append(f"{seq:<{width}} " + " ".join(cells))
    return lines


def _num(value: float | None, digits: int) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def plot_curves(summary: dict[str, Any], curves: dict[str, Any], out: Path) -> tuple[Path, Path]:
    """OTB-style success and precision plots, legends sorted by score with the score:
    AUC for success, precision at 20 px for precision."""
    trackers = summary["trackers"]
    success_path = out / "success.png"
    precision_path = out / "precision.png"
    _plot(
        success_path,
        np.asarray(curves["success_thresholds"]),
        {n: (np.asarray(curves[n]["success"]), trackers[n]["auc"]) for n in trackers},
        title="Success plots of OPE",
        xlabel="Overlap threshold",
        ylabel="Success rate",
    )
    _plot(
        precision_path,
        np.asarray(curves["precision_thresholds"]),
        {n: (np.asarray(curves[n]["precision"]), trackers[n]["prec20"]) for n in trackers},
        title="Precision plots of OPE",
        xlabel="Location error threshold (pixels)",
        ylabel="Precision",
    )
    return success_path, precision_path


def _plot(
    path: Path,
    x: np.ndarray,
    lines: dict[str, tuple[np.ndarray, float]],
    *,
    title: str,
    xlabel: str,
    ylabel: str,
) -> None:
    # Imported here: matplotlib is only needed once the runs are done. A Figure with an Agg
    # canvas needs no pyplot and no global backend.
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.0, 4.5), dpi=120)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    styles = ("-", "--", "-.", ":")
    ranked = sorted(lines.items(), key=lambda kv: -kv[1][1])
    for k, (name, (y, score)) in enumerate(ranked):
        ax.plot(x, y, styles[(k // 10) % len(styles)], linewidth=2, label=f"{name} [{score:.3f}]")
    ax.set(title=title, xlabel=xlabel, ylabel=ylabel, xlim=(x[0], x[-1]), ylim=(0.0, 1.0))
    ax.grid(True, alpha=0.4)
    ax.legend(loc="lower left" if "Success" in title else "lower right", fontsize=8)
    fig.tight_layout()
    tmp = _atomic(path)
    fig.savefig(tmp, format="png")
    os.replace(tmp, path)
