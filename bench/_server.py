"""What the benchmarks that drive a real server share: a TIMR Studio server (uvicorn) in a
subprocess on a free loopback port, with the reduced tracker settings of the tests
(``tests/clips.py`` ``FAST_PARAMS``) when asked.

The dependency is one-way: the benchmarks use the tests' fixtures (``tests/clips.py``,
``tests/browser.py``), the tests import nothing from ``bench/`` (they load a benchmark
script by path only to test it); ``free_port`` is the app's (``app.settings``).

Not a benchmark itself. The bench scripts put the repository root on ``sys.path`` and
``from bench._server import Server`` (``bench/`` is a plain folder, found as a namespace
package), so a script loaded by path (the tests use ``spec_from_file_location``) finds it
too.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path
from types import TracebackType
from typing import IO, Any

import httpx

from app.settings import free_port  # noqa: F401  (debugger_latency imports it from here)
from tests.clips import FAST_PARAMS  # the tests' fast tracker settings, as JSON-able kwargs

ROOT = Path(__file__).resolve().parents[1]

# Run by ``python -c`` with the settings as JSON in argv[1].
_SCRIPT = """
import json, sys
from pathlib import Path
import uvicorn
from app.main import create_app
from app.settings import Settings
from tracker_core.params import TrackerParams
cfg = json.loads(sys.argv[1])
params = cfg.pop("tracker_params")
settings = Settings(
    data_dir=Path(cfg.pop("data_dir")),
    tracker_params=TrackerParams(**params) if params else None,
    **cfg,
)
uvicorn.run(create_app(settings), host="127.0.0.1", port=settings.port, log_level="warning")
"""


class Server:
    """``Server(data_dir, fast_tracker, **settings)``: started and answering
    ``/api/health`` when the constructor returns; ``stop()`` (or ``with``) ends it.

    One torch thread (``OMP_NUM_THREADS=1``), no demo video; ``settings`` are further
    :class:`app.settings.Settings` fields (JSON-able). ``log``: where its output goes
    (default: inherited)."""

    def __init__(
        self,
        data_dir: Path,
        fast_tracker: bool = False,
        *,
        log: IO[str] | None = None,
        startup_seconds: float = 600.0,  # a loaded machine starts slowly
        **settings: Any,
    ) -> None:
        self.port = free_port()
        cfg = {
            "data_dir": str(data_dir),
            "port": self.port,
            "seed_demo": False,
            "torch_threads": 1,
            "tracker_params": FAST_PARAMS if fast_tracker else None,
            **settings,
        }
        self.proc = subprocess.Popen(
            [sys.executable, "-c", _SCRIPT, json.dumps(cfg)],
            cwd=ROOT,
            env={**os.environ, "OMP_NUM_THREADS": "1"},
            stdout=log,
            stderr=subprocess.STDOUT if log is not None else None,
        )
        self.base = f"http://127.0.0.1:{self.port}"
        deadline = time.monotonic() + startup_seconds
        while True:
            if self.proc.poll() is not None:
                raise RuntimeError(f"the server exited ({self.proc.returncode}) while starting")
            try:
                if httpx.get(self.base + "/api/health", timeout=2).status_code == 200:
                    return
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline:
                self.stop()
                raise RuntimeError(f"the server did not start in {startup_seconds:.0f} s")
            time.sleep(0.2)

    def stop(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(60)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()

    def __enter__(self) -> Server:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()
