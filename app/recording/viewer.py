"""Rerun's web viewer, served by our own backend at ``/rerun/`` (same origin, offline).

The rerun-sdk wheel embeds the viewer (``index.html``, ``re_viewer.js``, the ~43 MB
``re_viewer_bg.wasm``, icons, ``sw.js``) in its binaries and ships no archive of them
(``rerun/web_viewer.zip`` is absent from the Linux wheel). The SDK's own ways of serving
them, ``rr.serve_web_viewer`` / ``start_web_viewer_server``, bind 0.0.0.0 with no host
option, so they are never called. Instead, once per rerun version, :func:`extract` runs the
wheel's ``rerun`` CLI binary for a few seconds as ``rerun --serve-web --bind 127.0.0.1
--web-viewer-port P <dummy url>`` (loopback only; with a URL argument it starts no gRPC
server), downloads the known files from it, checks them (the wasm magic number, the
``rerun-final-length`` header) and stops it. The files land in a cache folder under the
data dir (``DATA/cache/rerun-web-<version>/``), written to a temporary folder and renamed
into place, so a crash mid-extraction leaves nothing half-done behind.

``index.html`` is served with the Google Fonts links removed (the viewer needs no web
font; offline they only cost a failed request) and with a small script that turns a
same-origin path in ``?url=`` into an absolute URL (the viewer reads ``url=/api/...`` as
``http://api/...``); every viewer file goes out with a
``Content-Security-Policy`` that allows same-origin requests only. That policy is needed,
not decoration: left alone, the viewer's wasm calls ``https://tel.rerun.io/api/pog`` (usage
analytics) and ``https://api.github.com/repos/rerun-io/rerun/releases/latest`` (an update
check) from the user's browser; with it Chromium blocks both (seen in the browser test).
"""

from __future__ import annotations

import logging
import os
import re
import shutil
import subprocess
import tempfile
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path

import rerun

from app.settings import free_port

log = logging.getLogger(__name__)

RERUN_VERSION: str = rerun.__version__

#: The viewer's files and how they are served.
FILES: dict[str, str] = {
    "index.html": "text/html; charset=utf-8",
    "re_viewer.js": "text/javascript; charset=utf-8",
    "re_viewer_bg.wasm": "application/wasm",
    "sw.js": "text/javascript; charset=utf-8",
    "favicon.ico": "image/x-icon",
    "apple-touch-icon.png": "image/png",
}
WASM_MAGIC = b"\x00asm"

#: Same origin only; inline scripts and wasm compilation are how the viewer starts.
CSP = (
    "default-src 'self'; script-src 'self' 'unsafe-inline' 'wasm-unsafe-eval'; "
    "style-src 'self' 'unsafe-inline'; img-src 'self' data: blob:; font-src 'self' data:; "
    "connect-src 'self'; worker-src 'self' blob:; frame-ancestors 'self'"
)

_FONT_LINK = re.compile(
    r"<link\b[^>]*https://fonts\.(?:googleapis|gstatic)\.com[^>]*/>\s*", re.IGNORECASE | re.DOTALL
)


class ViewerUnavailable(RuntimeError):
    """The viewer's files could not be extracted (the message says why)."""


def rerun_binary() -> Path:
    """The real ``rerun`` executable inside the wheel (not the ``bin/rerun`` wrapper, which
    orphans the binary when killed)."""
    import rerun_cli

    return Path(rerun_cli.__file__).parent / "rerun"


def _fetch(url: str, timeout: float) -> tuple[bytes, dict[str, str]]:
    req = urllib.request.Request(url, headers={"Accept-Encoding": "identity"})
    with urllib.request.urlopen(req, timeout=timeout) as resp:  # noqa: S310 (loopback URL)
        return resp.read(), {k.lower(): v for k, v in resp.headers.items()}


def _wait_ready(base: str, proc: subprocess.Popen[bytes], deadline: float) -> None:
    while True:
        if proc.poll() is not None:
            raise ViewerUnavailable(f"the rerun binary exited with status {proc.returncode}")
        try:
            _fetch(base + "favicon.ico", timeout=2.0)
            return
        except (urllib.error.URLError, ConnectionError, TimeoutError, OSError):
            if time.monotonic() > deadline:
                raise ViewerUnavailable("the rerun binary did not start serving in time") from None
            time.sleep(0.2)


def extract(dest: Path, timeout: float = 120.0) -> Path:
    """Fetch the viewer's files from the wheel's binary into ``dest`` (replaced whole)."""
    binary = rerun_binary()
    if not binary.is_file():
        raise ViewerUnavailable(f"rerun-sdk ships no viewer binary at {binary}")
    port = free_port()
    base = f"http://127.0.0.1:{port}/"
    env = dict(os.environ, CI="1", TELEMETRY_ENABLED="false")  # no usage analytics, no OTEL
    cmd = [
        str(binary),
        "--serve-web",
        "--bind",
        "127.0.0.1",
        "--web-viewer-port",
        str(port),
        # A URL to show makes it host only the viewer (no gRPC proxy); never fetched here.
        "http://127.0.0.1:9/none.rrd",
    ]
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".rerun-web-", dir=dest.parent))
    proc = subprocess.Popen(
        cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env
    )
    try:
        deadline = time.monotonic() + timeout
        _wait_ready(base, proc, deadline)
        for name in FILES:
            body, headers = _fetch(base + name, timeout=max(5.0, deadline - time.monotonic()))
            expected = headers.get("rerun-final-length")
            if expected is not None and int(expected) != len(body):
                raise ViewerUnavailable(f"{name}: got {len(body)} bytes, expected {expected}")
            if name.endswith(".wasm") and not body.startswith(WASM_MAGIC):
                raise ViewerUnavailable(f"{name} is not WebAssembly")
            (tmp / name).write_bytes(body)
        (tmp / "VERSION").write_text(RERUN_VERSION + "\n")
        shutil.rmtree(dest, ignore_errors=True)
        os.replace(tmp, dest)
    except (OSError, ValueError) as exc:
        raise ViewerUnavailable(f"could not extract the Rerun web viewer: {exc}") from exc
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)
        shutil.rmtree(tmp, ignore_errors=True)
    log.info("extracted the Rerun %s web viewer to %s", RERUN_VERSION, dest)
    return dest


#: The viewer takes ``?url=`` literally and prefixes ``http://`` to anything without a
#: scheme, so ``url=/api/runs/<id>/recording.rrd`` would become ``http://api/runs/...``.
#: This runs before the viewer reads the query and makes same-origin paths absolute.
_ABSOLUTE_URLS = """<script>
      (function () {
        var query = new URLSearchParams(window.location.search);
        var urls = query.getAll("url");
        if (!urls.some(function (u) { return u.charAt(0) === "/" && u.charAt(1) !== "/"; })) {
          return;
        }
        query.delete("url");
        urls.forEach(function (u) {
          var local = u.charAt(0) === "/" && u.charAt(1) !== "/";
          query.append("url", local ? window.location.origin + u : u);
        });
        var search = "?" + query.toString();
        history.replaceState(null, "", window.location.pathname + search + window.location.hash);
      })();
    </script>
"""


def offline_index(html: bytes) -> bytes:
    """``index.html`` without its web-font links, taking same-origin paths in ``?url=``."""
    text = _FONT_LINK.sub("", html.decode("utf-8"))
    head = text.find("<head>")
    if head < 0:
        raise ViewerUnavailable("the viewer's index.html has no <head>")
    at = head + len("<head>")
    return (text[:at] + "\n    " + _ABSOLUTE_URLS + text[at:]).encode("utf-8")


class ViewerAssets:
    """The viewer's files under ``folder``, extracted on first use (thread-safe)."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self._lock = threading.Lock()
        self._index: bytes | None = None

    def _complete(self) -> bool:
        version = self.folder / "VERSION"
        return (
            version.is_file()
            and version.read_text().strip() == RERUN_VERSION
            and all((self.folder / name).is_file() for name in FILES)
        )

    def ensure(self) -> Path:
        """The folder, extracting first if needed; :class:`ViewerUnavailable` otherwise."""
        with self._lock:
            if not self._complete():
                extract(self.folder)
            return self.folder

    def index_html(self) -> bytes:
        folder = self.ensure()
        with self._lock:
            if self._index is None:
                self._index = offline_index((folder / "index.html").read_bytes())
            return self._index
