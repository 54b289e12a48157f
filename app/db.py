"""The library's state in SQLite: videos, runs, user keyframes (annotations).

One connection in WAL mode, shared by the server's threads behind a lock: requests and the
tracker workers write a few small rows per second at most, so a pool would buy nothing.
Files (videos, traces) live beside the database under the data dir (:mod:`app.storage`).
"""

from __future__ import annotations

import json
import sqlite3
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

if TYPE_CHECKING:
    from tracker_core.params import ParamValue

RunStatus = Literal["queued", "running", "done", "failed", "cancelled", "interrupted"]
#: A video is ``processing`` from the moment its bytes are on disk until decoded and
#: indexed (then ``ready``), or ``failed`` (with the reason in ``error``).
VideoState = Literal["processing", "ready", "failed"]
ACTIVE: tuple[RunStatus, ...] = ("queued", "running")
#: What a run that stopped early can be resumed from.
RESUMABLE: tuple[RunStatus, ...] = ("interrupted", "cancelled")

SCHEMA_VERSION = 1
_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS videos (
    id TEXT PRIMARY KEY,
    name TEXT NOT NULL,
    kind TEXT NOT NULL CHECK (kind IN ('video', 'images')),
    filename TEXT NOT NULL,
    frames INTEGER NOT NULL,
    fps REAL,
    width INTEGER NOT NULL,
    height INTEGER NOT NULL,
    rotation INTEGER NOT NULL DEFAULT 0,
    size_bytes INTEGER NOT NULL,
    init_box TEXT,
    created_at REAL NOT NULL,
    state TEXT NOT NULL DEFAULT 'ready' CHECK (state IN ('processing', 'ready', 'failed')),
    error TEXT
);
CREATE TABLE IF NOT EXISTS runs (
    id TEXT PRIMARY KEY,
    video_id TEXT NOT NULL REFERENCES videos(id) ON DELETE CASCADE,
    status TEXT NOT NULL,
    mode TEXT NOT NULL,
    seed INTEGER NOT NULL,
    weights TEXT NOT NULL,
    start_frame INTEGER NOT NULL,
    box TEXT NOT NULL,
    frames_total INTEGER NOT NULL,
    frames_done INTEGER NOT NULL DEFAULT 0,
    last_frame INTEGER,
    fps REAL,
    error TEXT,
    parent_id TEXT,
    resumed_at TEXT NOT NULL DEFAULT '[]',
    created_at REAL NOT NULL,
    started_at REAL,
    finished_at REAL
);
CREATE INDEX IF NOT EXISTS runs_by_video ON runs (video_id, created_at);
CREATE TABLE IF NOT EXISTS annotations (
    video_id TEXT NOT NULL REFERENCES videos(id) ON DELETE CASCADE,
    frame INTEGER NOT NULL,
    x REAL NOT NULL, y REAL NOT NULL, w REAL NOT NULL, h REAL NOT NULL,
    created_at REAL NOT NULL,
    rejected TEXT,
    PRIMARY KEY (video_id, frame)
);
"""


@dataclass(frozen=True, slots=True)
class VideoRecord:
    id: str
    name: str
    kind: Literal["video", "images"]
    filename: str  # relative to the video's folder; server-chosen
    frames: int
    fps: float | None
    width: int  # as displayed (rotation applied)
    height: int
    rotation: int
    size_bytes: int
    init_box: tuple[float, float, float, float] | None  # a suggested first box (the demo's)
    created_at: float
    state: VideoState = "ready"  # frames, width, height are 0 until ready
    error: str | None = None  # why processing failed


@dataclass(frozen=True, slots=True)
class RunRecord:
    id: str
    video_id: str
    status: RunStatus
    mode: Literal["mt", "st"]
    seed: int
    weights: str
    start_frame: int
    box: tuple[float, float, float, float]  # xywh on start_frame, 0-based pixels
    frames_total: int  # frames this run will track, the start frame included
    frames_done: int
    last_frame: int | None
    fps: float | None
    error: str | None
    parent_id: str | None  # the run a correction (or re-run) was made from
    resumed_at: tuple[int, ...]  # frames where a resume re-initialised the tracker
    created_at: float
    started_at: float | None
    finished_at: float | None

    @property
    def end_frame(self) -> int:
        """One past the last frame this run covers when complete."""
        return self.start_frame + self.frames_total

    @property
    def progress(self) -> float:
        return min(1.0, self.frames_done / self.frames_total) if self.frames_total else 0.0


@dataclass(frozen=True, slots=True)
class AnnotationRecord:
    video_id: str
    frame: int
    box: tuple[float, float, float, float]  # xywh, 0-based pixels
    created_at: float
    # the box the track showed on this frame before the keyframe replaced it, where the two
    # do not overlap (a wrong box: TIMR runs learn it as a negative); None otherwise
    rejected: tuple[float, float, float, float] | None = None


def _video(row: sqlite3.Row) -> VideoRecord:
    d = dict(row)
    d["init_box"] = tuple(json.loads(d["init_box"])) if d["init_box"] else None
    return VideoRecord(**d)


def _run(row: sqlite3.Row) -> RunRecord:
    d = dict(row)
    d["box"] = tuple(json.loads(d["box"]))
    d["resumed_at"] = tuple(json.loads(d["resumed_at"]))
    return RunRecord(**d)


def _annotation(row: sqlite3.Row) -> AnnotationRecord:
    rejected = row["rejected"]
    return AnnotationRecord(
        row["video_id"],
        row["frame"],
        (row["x"], row["y"], row["w"], row["h"]),
        row["created_at"],
        None if rejected is None else tuple(float(v) for v in json.loads(rejected)),  # type: ignore[arg-type]
    )


_RUN_COLUMNS = {f.name for f in fields(RunRecord)}
_VIDEO_COLUMNS = {f.name for f in fields(VideoRecord)} - {"id"}
#: Columns added to ``videos`` after the first release: an old database gains them.
_VIDEO_MIGRATIONS = {
    "state": "ALTER TABLE videos ADD COLUMN state TEXT NOT NULL DEFAULT 'ready'",
    "error": "ALTER TABLE videos ADD COLUMN error TEXT",
}
#: (table, column) added to the tables below after their first release: an old database
#: gains them.
_ANNOTATION_MIGRATIONS = {
    ("annotations", "rejected"): "ALTER TABLE annotations ADD COLUMN rejected TEXT",
    ("run_options", "rejected"): (
        "ALTER TABLE run_options ADD COLUMN rejected TEXT NOT NULL DEFAULT '[]'"
    ),
    ("run_options", "params"): (
        "ALTER TABLE run_options ADD COLUMN params TEXT NOT NULL DEFAULT '{}'"
    ),
    ("annotation_workflows", "params"): (
        "ALTER TABLE annotation_workflows ADD COLUMN params TEXT NOT NULL DEFAULT '{}'"
    ),
    ("annotation_workflows", "size"): (
        "ALTER TABLE annotation_workflows ADD COLUMN size TEXT NOT NULL DEFAULT 'track'"
    ),
}


# ---------------------------------------------------------------------------- annotation
# The segment workflow (issue 14, :mod:`app.annotation`): tables of their own, so the core
# tables above stay as they were (an old database gains them on its next start).
_ANNOTATION_SCHEMA = """
CREATE TABLE IF NOT EXISTS run_options (
    run_id TEXT PRIMARY KEY REFERENCES runs(id) ON DELETE CASCADE,
    tracker TEXT NOT NULL,
    direction TEXT NOT NULL CHECK (direction IN ('forward', 'backward')),
    rejected TEXT NOT NULL DEFAULT '[]',
    params TEXT NOT NULL DEFAULT '{}'
);
CREATE TABLE IF NOT EXISTS annotation_workflows (
    video_id TEXT PRIMARY KEY REFERENCES videos(id) ON DELETE CASCADE,
    tracker TEXT NOT NULL,
    seed INTEGER NOT NULL,
    weights TEXT NOT NULL,
    revision INTEGER NOT NULL DEFAULT 0,
    created_at REAL NOT NULL,
    method TEXT NOT NULL DEFAULT 'track' CHECK (method IN ('track', 'interpolate')),
    merge TEXT NOT NULL DEFAULT 'crossfade',
    learn_keyframes INTEGER NOT NULL,
    fallback INTEGER NOT NULL DEFAULT 0,
    params TEXT NOT NULL DEFAULT '{}',
    size TEXT NOT NULL DEFAULT 'track'
);
-- the user keyframes a TIMR run learns from besides its start (a JSON list of [frame, x, y,
-- w, h]), chosen when it is queued so that a resume learns the same ones
CREATE TABLE IF NOT EXISTS run_keyframes (
    run_id TEXT PRIMARY KEY REFERENCES runs(id) ON DELETE CASCADE,
    learn INTEGER NOT NULL,
    keyframes TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS annotation_segments (
    id TEXT PRIMARY KEY,
    video_id TEXT NOT NULL REFERENCES videos(id) ON DELETE CASCADE,
    start_frame INTEGER NOT NULL,
    end_frame INTEGER NOT NULL,
    start_box TEXT,
    end_box TEXT,
    method TEXT NOT NULL CHECK (method IN ('track', 'interpolate')),
    tracker TEXT NOT NULL,
    forward_run TEXT,
    backward_run TEXT,
    created_at REAL NOT NULL
);
CREATE INDEX IF NOT EXISTS segments_by_video ON annotation_segments (video_id, start_frame);
"""

Tracker = Literal["timr-mt", "timr-st", "csrt"]
MergeRule = Literal["crossfade", "switch", "nearest", "confidence", "forward"]
#: where a tracked segment's box sizes come from (app.annotation.merge.keyframe_sizes)
BoxSize = Literal["track", "keyframes"]
Direction = Literal["forward", "backward"]
XYWH = tuple[float, float, float, float]
#: How many of the video's other user keyframes a TIMR run learns from when it starts (the
#: nearest ones to its start frame; 0: off). Bounded so a pass starts quickly: each costs a
#: frame's features and samples, and the learning is one update of conv4-fc9 for all. On:
#: fewer corrections in bench/annotation_effort.py (segments, seed 0; docs/results.md).
LEARN_KEYFRAMES = 4
MAX_LEARN_KEYFRAMES = 16
#: A run's TrackerParams overrides (``RunOptions.params``): at most this many, each number
#: at most this large in magnitude (a typo such as n_candidates=10**9 would take the
#: worker's memory instead of failing).
MAX_PARAMS = 64
MAX_PARAM_MAGNITUDE = 1_000_000
#: Whether new workflows interpolate a segment's frames where no pass is to be trusted
#: (:func:`app.annotation.merge.bridge_untrusted`). Off: it saved no correction on
#: data/train and cost some on data/eval (bench/annotation_effort.py; docs/results.md,
#: issue 14, fifth session).
FALLBACK = False


@dataclass(frozen=True, slots=True)
class RunOptions:
    """What a run tracks with and which way (runs without a row: TIMR in the run's mode,
    forward). A backward run starts on ``start_frame`` and tracks ``frames_total`` frames
    down from it."""

    run_id: str
    tracker: Tracker
    direction: Direction
    learn_keyframes: int = 0  # the cap it was queued with (corrections inherit it)
    keyframes: tuple[tuple[int, XYWH], ...] = ()  # (frame, box) it learns from, nearest first
    # (frame, box): the wrong boxes the keyframes on its start frame and on ``keyframes``
    # replaced (AnnotationRecord.rejected), learnt as negatives of those frames
    rejected: tuple[tuple[int, XYWH], ...] = ()
    # (name, value): TrackerParams overrides it tracks with (on the server's defaults), sorted
    params: tuple[tuple[str, ParamValue], ...] = ()


@dataclass(frozen=True, slots=True)
class WorkflowRecord:
    """A video under the segment workflow: the tracker its re-tracks use by default, and a
    revision that every keyframe edit increments."""

    video_id: str
    tracker: Tracker
    seed: int
    weights: str
    revision: int
    created_at: float
    method: Literal["track", "interpolate"] = "track"  # of segments no earlier one covered
    merge: MergeRule = "crossfade"  # how forward and backward passes combine
    learn_keyframes: int = LEARN_KEYFRAMES  # passes learn from this many other keyframes
    fallback: bool = FALLBACK  # untrusted stretches interpolated (app.annotation.merge)
    # (name, value): TrackerParams overrides its TIMR passes track with, as RunOptions.params
    params: tuple[tuple[str, ParamValue], ...] = ()
    size: BoxSize = "track"  # tracked segments' box sizes: the passes' or the keyframes'


@dataclass(frozen=True, slots=True)
class SegmentRecord:
    """The frames strictly between two keyframes (``start_frame``, ``end_frame``); the head
    before the first keyframe has ``start_frame = -1``, the tail after the last one
    ``end_frame = frames``. ``start_box``/``end_box``: the keyframe boxes it was made from
    (None at the video's ends)."""

    id: str
    video_id: str
    start_frame: int
    end_frame: int
    start_box: tuple[float, float, float, float] | None
    end_box: tuple[float, float, float, float] | None
    method: Literal["track", "interpolate"]
    tracker: Tracker
    forward_run: str | None
    backward_run: str | None
    created_at: float


def _json_box(box: tuple[float, ...] | None) -> str | None:
    return None if box is None else json.dumps(list(box))


def _segment(row: sqlite3.Row) -> SegmentRecord:
    d = dict(row)
    for k in ("start_box", "end_box"):
        d[k] = tuple(json.loads(d[k])) if d[k] else None
    return SegmentRecord(**d)


class AnnotationStoreMixin:
    """Store methods of the segment workflow (mixed into :class:`Store`)."""

    _tx: Any
    _query: Any

    def put_run_options(self, options: RunOptions) -> None:
        with self._tx() as c:
            c.execute(
                "INSERT OR REPLACE INTO run_options "
                "(run_id, tracker, direction, rejected, params) VALUES (?, ?, ?, ?, ?)",
                (
                    options.run_id,
                    options.tracker,
                    options.direction,
                    json.dumps([[f, *box] for f, box in options.rejected]),
                    json.dumps(dict(options.params)),
                ),
            )
            c.execute("DELETE FROM run_keyframes WHERE run_id = ?", (options.run_id,))
            if options.learn_keyframes:
                keys = [[f, *box] for f, box in options.keyframes]
                c.execute(
                    "INSERT INTO run_keyframes (run_id, learn, keyframes) VALUES (?, ?, ?)",
                    (options.run_id, options.learn_keyframes, json.dumps(keys)),
                )

    def get_run_options(self, run_id: str) -> RunOptions | None:
        rows = self._query("SELECT * FROM run_options WHERE run_id = ?", (run_id,))
        if not rows:
            return None
        row = dict(rows[0])
        rejected = tuple(
            (int(r[0]), tuple(float(v) for v in r[1:5])) for r in json.loads(row.pop("rejected"))
        )
        params = tuple(sorted(json.loads(row.pop("params")).items()))
        options = RunOptions(**row, rejected=rejected, params=params)  # type: ignore[arg-type]
        keys = self._query("SELECT * FROM run_keyframes WHERE run_id = ?", (run_id,))
        if not keys:
            return options
        frames = tuple(
            (int(k[0]), tuple(float(v) for v in k[1:5])) for k in json.loads(keys[0]["keyframes"])
        )
        return replace(options, learn_keyframes=int(keys[0]["learn"]), keyframes=frames)  # type: ignore[arg-type]

    def get_workflow(self, video_id: str) -> WorkflowRecord | None:
        rows = self._query("SELECT * FROM annotation_workflows WHERE video_id = ?", (video_id,))
        if not rows:
            return None
        row = dict(rows[0])
        params = tuple(sorted(json.loads(row.pop("params")).items()))
        return WorkflowRecord(**{**row, "fallback": bool(row["fallback"]), "params": params})

    def put_workflow(self, wf: WorkflowRecord) -> None:
        with self._tx() as c:
            c.execute(
                "INSERT OR REPLACE INTO annotation_workflows "
                "(video_id, tracker, seed, weights, revision, created_at, method, merge, "
                "learn_keyframes, fallback, params, size) "
                "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (
                    wf.video_id,
                    wf.tracker,
                    wf.seed,
                    wf.weights,
                    wf.revision,
                    wf.created_at,
                    wf.method,
                    wf.merge,
                    wf.learn_keyframes,
                    int(wf.fallback),
                    json.dumps(dict(wf.params)),
                    wf.size,
                ),
            )

    def list_segments(self, video_id: str) -> list[SegmentRecord]:
        sql = "SELECT * FROM annotation_segments WHERE video_id = ? ORDER BY start_frame"
        return [_segment(r) for r in self._query(sql, (video_id,))]

    def replace_segments(self, video_id: str, remove: list[str], add: list[SegmentRecord]) -> None:
        """Delete segments by id and insert others, in one transaction."""
        with self._tx() as c:
            for sid in remove:
                c.execute(
                    "DELETE FROM annotation_segments WHERE id = ? AND video_id = ?",
                    (sid, video_id),
                )
            for s in add:
                c.execute(
                    "INSERT INTO annotation_segments (id, video_id, start_frame, end_frame, "
                    "start_box, end_box, method, tracker, forward_run, backward_run, created_at) "
                    "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                    (
                        s.id,
                        s.video_id,
                        s.start_frame,
                        s.end_frame,
                        _json_box(s.start_box),
                        _json_box(s.end_box),
                        s.method,
                        s.tracker,
                        s.forward_run,
                        s.backward_run,
                        s.created_at,
                    ),
                )


class Store(AnnotationStoreMixin):
    """Thread-safe access to the database; every method is one short transaction."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._lock = threading.RLock()
        self._conn = sqlite3.connect(path, check_same_thread=False, isolation_level=None)
        self._conn.row_factory = sqlite3.Row
        self._conn.execute("PRAGMA journal_mode=WAL")
        self._conn.execute("PRAGMA synchronous=NORMAL")
        self._conn.execute("PRAGMA foreign_keys=ON")
        self._conn.execute("PRAGMA busy_timeout=5000")
        with self._lock:
            self._conn.executescript(_SCHEMA)  # idempotent; commits on its own
            self._conn.executescript(_ANNOTATION_SCHEMA)
            have = {r["name"] for r in self._conn.execute("PRAGMA table_info(videos)")}
            for column, sql in _VIDEO_MIGRATIONS.items():
                if column not in have:
                    self._conn.execute(sql)
            cols = {
                r["name"] for r in self._conn.execute("PRAGMA table_info(annotation_workflows)")
            }
            for col, default in (("method", "track"), ("merge", "crossfade")):
                if col not in cols:  # a database from before the column
                    self._conn.execute(
                        f"ALTER TABLE annotation_workflows ADD COLUMN {col} TEXT NOT NULL "
                        f"DEFAULT '{default}'"
                    )
            if "learn_keyframes" not in cols:
                self._conn.execute(
                    "ALTER TABLE annotation_workflows ADD COLUMN learn_keyframes INTEGER NOT NULL "
                    f"DEFAULT {LEARN_KEYFRAMES}"
                )
            if "fallback" not in cols:  # a database from before the column
                self._conn.execute(
                    "ALTER TABLE annotation_workflows ADD COLUMN fallback INTEGER NOT NULL "
                    "DEFAULT 0"
                )
            for (table, col), sql in _ANNOTATION_MIGRATIONS.items():
                have = {r["name"] for r in self._conn.execute(f"PRAGMA table_info({table})")}
                if col not in have:
                    self._conn.execute(sql)
            self._conn.execute(f"PRAGMA user_version={SCHEMA_VERSION}")

    def close(self) -> None:
        with self._lock:
            self._conn.close()

    @contextmanager
    def _tx(self) -> Iterator[sqlite3.Connection]:
        with self._lock:
            self._conn.execute("BEGIN IMMEDIATE")
            try:
                yield self._conn
            except BaseException:
                self._conn.execute("ROLLBACK")
                raise
            self._conn.execute("COMMIT")

    def _query(self, sql: str, args: tuple[Any, ...] = ()) -> list[sqlite3.Row]:
        with self._lock:
            return list(self._conn.execute(sql, args))

    # ---------------------------------------------------------------- meta
    def get_meta(self, key: str) -> str | None:
        rows = self._query("SELECT value FROM meta WHERE key = ?", (key,))
        return rows[0]["value"] if rows else None

    def set_meta(self, key: str, value: str) -> None:
        with self._tx() as c:
            c.execute("INSERT OR REPLACE INTO meta (key, value) VALUES (?, ?)", (key, value))

    def _insert(self, table: str, row: dict[str, object]) -> None:
        """One row; column names come from our record dataclasses, never from a request."""
        cols = ", ".join(row)
        marks = ", ".join("?" for _ in row)
        with self._tx() as c:
            c.execute(f"INSERT INTO {table} ({cols}) VALUES ({marks})", tuple(row.values()))

    # ---------------------------------------------------------------- videos
    def add_video(self, video: VideoRecord) -> None:
        d = {f.name: getattr(video, f.name) for f in fields(VideoRecord)}
        d["init_box"] = json.dumps(list(video.init_box)) if video.init_box else None
        self._insert("videos", d)

    def get_video(self, video_id: str) -> VideoRecord | None:
        rows = self._query("SELECT * FROM videos WHERE id = ?", (video_id,))
        return _video(rows[0]) if rows else None

    def list_videos(self) -> list[VideoRecord]:
        return [_video(r) for r in self._query("SELECT * FROM videos ORDER BY created_at, id")]

    def update_video(self, video_id: str, **changes: Any) -> VideoRecord | None:
        """Set columns of a video; returns it updated (None when it is gone)."""
        unknown = set(changes) - _VIDEO_COLUMNS
        if unknown:
            raise ValueError(f"unknown video columns {sorted(unknown)}")
        if "init_box" in changes and changes["init_box"] is not None:
            changes["init_box"] = json.dumps(list(changes["init_box"]))
        sets = ", ".join(f"{k} = ?" for k in changes)
        with self._tx() as c:
            c.execute(f"UPDATE videos SET {sets} WHERE id = ?", (*changes.values(), video_id))
        return self.get_video(video_id)

    def videos_in_state(self, state: VideoState) -> list[VideoRecord]:
        rows = self._query("SELECT * FROM videos WHERE state = ? ORDER BY created_at", (state,))
        return [_video(r) for r in rows]

    def count_videos(self) -> int:
        return int(self._query("SELECT COUNT(*) AS n FROM videos")[0]["n"])

    def delete_video(self, video_id: str) -> list[str]:
        """Delete a video with its runs and annotations; returns the ids of the runs."""
        with self._tx() as c:
            found = c.execute("SELECT id FROM runs WHERE video_id = ?", (video_id,))
            runs = [r["id"] for r in found]
            c.execute("DELETE FROM videos WHERE id = ?", (video_id,))
        return runs

    # ---------------------------------------------------------------- runs
    def add_run(self, run: RunRecord) -> None:
        d = {f.name: getattr(run, f.name) for f in fields(RunRecord)}
        d["box"] = json.dumps(list(run.box))
        d["resumed_at"] = json.dumps(list(run.resumed_at))
        self._insert("runs", d)

    def get_run(self, run_id: str) -> RunRecord | None:
        rows = self._query("SELECT * FROM runs WHERE id = ?", (run_id,))
        return _run(rows[0]) if rows else None

    def list_runs(
        self, video_id: str | None = None, status: str | None = None, limit: int = 1000
    ) -> list[RunRecord]:
        """Newest first."""
        where, args = [], []
        if video_id is not None:
            where.append("video_id = ?")
            args.append(video_id)
        if status is not None:
            where.append("status = ?")
            args.append(status)
        sql = "SELECT * FROM runs"
        if where:
            sql += " WHERE " + " AND ".join(where)
        sql += " ORDER BY created_at DESC, rowid DESC LIMIT ?"
        return [_run(r) for r in self._query(sql, (*args, limit))]

    def delete_run(self, run_id: str) -> bool:
        with self._tx() as c:
            cur = c.execute("DELETE FROM runs WHERE id = ?", (run_id,))
        return cur.rowcount > 0

    def count_runs(self, status: str) -> int:
        rows = self._query("SELECT COUNT(*) AS n FROM runs WHERE status = ?", (status,))
        return int(rows[0]["n"])

    def update_run(self, run_id: str, **changes: Any) -> RunRecord | None:
        """Set columns of a run; returns it updated (None when it is gone)."""
        unknown = set(changes) - _RUN_COLUMNS
        if unknown:
            raise KeyError(f"unknown run columns {sorted(unknown)}")
        if "box" in changes:
            changes["box"] = json.dumps(list(changes["box"]))
        if "resumed_at" in changes:
            changes["resumed_at"] = json.dumps(list(changes["resumed_at"]))
        sets = ", ".join(f"{k} = ?" for k in changes)
        with self._tx() as c:
            c.execute(f"UPDATE runs SET {sets} WHERE id = ?", (*changes.values(), run_id))
            rows = list(c.execute("SELECT * FROM runs WHERE id = ?", (run_id,)))
        return _run(rows[0]) if rows else None

    def mark_interrupted(self) -> list[str]:
        """Runs a dead server left queued or running become ``interrupted``; their ids."""
        with self._tx() as c:
            ids = [r["id"] for r in c.execute("SELECT id FROM runs WHERE status IN (?, ?)", ACTIVE)]
            c.execute(
                "UPDATE runs SET status = 'interrupted', finished_at = ? WHERE status IN (?, ?)",
                (time.time(), *ACTIVE),
            )
        return ids

    # ---------------------------------------------------------------- annotations
    def put_annotation(self, ann: AnnotationRecord) -> None:
        with self._tx() as c:
            c.execute(
                "INSERT OR REPLACE INTO annotations (video_id, frame, x, y, w, h, created_at, "
                "rejected) VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                (
                    ann.video_id,
                    ann.frame,
                    *ann.box,
                    ann.created_at,
                    None if ann.rejected is None else json.dumps(list(ann.rejected)),
                ),
            )

    def get_annotation(self, video_id: str, frame: int) -> AnnotationRecord | None:
        rows = self._query(
            "SELECT * FROM annotations WHERE video_id = ? AND frame = ?", (video_id, frame)
        )
        return _annotation(rows[0]) if rows else None

    def list_annotations(self, video_id: str) -> list[AnnotationRecord]:
        sql = "SELECT * FROM annotations WHERE video_id = ? ORDER BY frame"
        rows = self._query(sql, (video_id,))
        return [_annotation(r) for r in rows]

    def delete_annotation(self, video_id: str, frame: int) -> bool:
        with self._tx() as c:
            cur = c.execute(
                "DELETE FROM annotations WHERE video_id = ? AND frame = ?", (video_id, frame)
            )
        return cur.rowcount > 0
