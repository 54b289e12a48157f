"""Where files live under the data dir. Every name is built from a server-made id.

    DATA/timr.sqlite3             the database (app.db)
    DATA/videos/<id>/source.<ext> an uploaded video (ext from a fixed list)
    DATA/videos/<id>/frames/      an uploaded image sequence, renamed 000000.<ext>, ...
    DATA/runs/<id>/trace.jsonl    a run's trace (tracker_core.trace)
    DATA/runs/<id>/boxes.txt      its boxes, OTB text format (written when it ends)
    DATA/runs/<id>/recording.rrd  its Rerun recording (+ .partial.rrd live, .json freshness;
                                  app.recording.runs)
    DATA/cache/                   derived files, e.g. Rerun's web viewer (app.recording.viewer)
    DATA/tmp/                     uploads in progress (emptied at start-up)
    DATA/weights/<name>           checkpoints a run may name in ``weights``

No path from a request reaches the filesystem: ids are checked against :data:`ID_RE` at the
API boundary, and these helpers refuse anything else too.
"""

from __future__ import annotations

import logging
import re
import secrets
import shutil
from dataclasses import dataclass
from pathlib import Path

log = logging.getLogger(__name__)

ID_PATTERN = r"^[a-z0-9]{12,32}$"
ID_RE = re.compile(ID_PATTERN)
WEIGHTS_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")


def new_id() -> str:
    """16 lowercase hex characters (64 random bits)."""
    return secrets.token_hex(8)


def check_id(value: str) -> str:
    if not ID_RE.fullmatch(value):
        raise ValueError(f"malformed id {value!r}")
    return value


@dataclass(frozen=True)
class DataDir:
    root: Path

    @property
    def database(self) -> Path:
        return self.root / "timr.sqlite3"

    @property
    def tmp(self) -> Path:
        return self.root / "tmp"

    @property
    def weights(self) -> Path:
        return self.root / "weights"

    def create(self) -> None:
        for folder in (self.root, self.root / "videos", self.root / "runs", self.tmp, self.weights):
            folder.mkdir(parents=True, exist_ok=True)

    def video_dir(self, video_id: str) -> Path:
        return self.root / "videos" / check_id(video_id)

    def run_dir(self, run_id: str) -> Path:
        return self.root / "runs" / check_id(run_id)

    def trace_path(self, run_id: str) -> Path:
        return self.run_dir(run_id) / "trace.jsonl"

    def boxes_path(self, run_id: str) -> Path:
        return self.run_dir(run_id) / "boxes.txt"

    def recording_path(self, run_id: str) -> Path:
        """The run's Rerun recording (removed with the run's folder)."""
        return self.run_dir(run_id) / "recording.rrd"

    def upload_path(self, upload_id: str) -> Path:
        return self.tmp / f"{check_id(upload_id)}.part"

    def weights_path(self, name: str) -> Path | None:
        """A checkpoint in ``DATA/weights`` by bare file name; None if absent or malformed."""
        if not WEIGHTS_RE.fullmatch(name) or ".." in name:
            return None
        path = self.weights / name
        return path if path.is_file() else None

    def remove_video(self, video_id: str) -> None:
        shutil.rmtree(self.video_dir(video_id), ignore_errors=True)

    def remove_run(self, run_id: str) -> None:
        shutil.rmtree(self.run_dir(run_id), ignore_errors=True)

    def clean(self, video_ids: set[str], run_ids: set[str]) -> None:
        """Start-up: empty tmp/ and drop folders no database row owns (a crash mid-upload
        or mid-delete leaves them)."""
        shutil.rmtree(self.tmp, ignore_errors=True)
        self.tmp.mkdir(parents=True, exist_ok=True)
        for kind, keep in (("videos", video_ids), ("runs", run_ids)):
            for child in (self.root / kind).iterdir():
                if child.name not in keep:
                    log.info("removing orphaned %s", child)
                    if child.is_dir():
                        shutil.rmtree(child, ignore_errors=True)
                    else:
                        child.unlink(missing_ok=True)
