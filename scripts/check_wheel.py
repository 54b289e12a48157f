"""CI (``.ci/run``): the installable package, checked the way a user gets it.

Builds the sdist and the wheel with the standard build frontend (``python -m build``),
installs the wheel into a fresh virtualenv in a temporary folder outside the checkout, and
from that folder (no ``static/``, no sources around) starts ``timr serve`` and fetches the
landing page, a frame of the demo video, the viser debugger's page and the Rerun viewer's
files; then runs ``timr track demo`` with the shipped model and ``timr eval/train --help``.

    .venv/bin/python scripts/check_wheel.py [--keep]

torch is installed into the new virtualenv as the bootstrap does (a local CPU wheel when
pip finds one, else PyTorch's CPU index); the rest comes from the wheel's requirements.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TORCH = "torch==2.13.0"
START_TIMEOUT = 180.0


def log(message: str) -> None:
    print(f"[wheel] {message}", flush=True)


def run(cmd: list[str], **kwargs: object) -> subprocess.CompletedProcess[str]:
    return subprocess.run(cmd, check=True, text=True, **kwargs)  # type: ignore[call-overload]


def build(dist: Path) -> Path:
    t0 = time.monotonic()
    run(
        [sys.executable, "-m", "build", "--outdir", str(dist), str(ROOT)], stdout=subprocess.DEVNULL
    )
    wheels = sorted(dist.glob("timr_studio-*.whl"))
    sdists = sorted(dist.glob("timr_studio-*.tar.gz"))
    if len(wheels) != 1 or len(sdists) != 1:
        raise SystemExit(f"expected one wheel and one sdist in {dist}, got {os.listdir(dist)}")
    names = set(zipfile.ZipFile(wheels[0]).namelist())
    for needed in (
        "app/static/index.html",
        "app/static/app.js",
        "tracker_core/weights/timr_default.pt",
    ):
        if needed not in names:
            raise SystemExit(f"{wheels[0].name} lacks {needed}")
    size = wheels[0].stat().st_size / 1e6
    seconds = time.monotonic() - t0
    log(f"built {wheels[0].name} ({size:.1f} MB) and {sdists[0].name} in {seconds:.0f} s")
    return wheels[0]


def install(wheel: Path, venv: Path) -> Path:
    t0 = time.monotonic()
    run([sys.executable, "-m", "venv", str(venv)])
    pip = [str(venv / "bin" / "python"), "-m", "pip", "install", "-q"]
    local = subprocess.run([*pip, "--no-index", "--no-deps", TORCH], capture_output=True)
    if local.returncode == 0:
        run([*pip, TORCH])  # its own dependencies, from the package index
    else:
        run([*pip, TORCH, "--extra-index-url", "https://download.pytorch.org/whl/cpu"])
    run([*pip, str(wheel)])
    log(f"installed into {venv} in {time.monotonic() - t0:.0f} s")
    return venv / "bin"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def fetch(url: str, timeout: float = 120.0) -> tuple[bytes, str]:
    with urllib.request.urlopen(url, timeout=timeout) as response:
        return response.read(), response.headers.get("content-type", "")


def wait_ready(base: str, server: subprocess.Popen[bytes], log_file: Path) -> dict:
    deadline = time.monotonic() + START_TIMEOUT
    while time.monotonic() < deadline:
        if server.poll() is not None:
            raise SystemExit(f"timr serve exited ({server.returncode}):\n{log_file.read_text()}")
        try:
            body, _ = fetch(f"{base}/api/health", timeout=5)
            return json.loads(body)
        except (urllib.error.URLError, ConnectionError, TimeoutError):
            time.sleep(0.5)
    raise SystemExit(f"timr serve did not answer in {START_TIMEOUT:.0f} s:\n{log_file.read_text()}")


def check(condition: bool, what: str) -> None:
    if not condition:
        raise SystemExit(f"[wheel] FAILED: {what}")
    log(f"ok: {what}")


def check_installed(bin_dir: Path, cwd: Path, env: dict[str, str]) -> None:
    code = "import app, tracker_core; print(app.__file__); print(tracker_core.__file__)"
    out = run([str(bin_dir / "python"), "-c", code], cwd=cwd, env=env, capture_output=True).stdout
    site = bin_dir.parent.resolve()
    check(
        all(Path(p).resolve().is_relative_to(site) for p in out.split()),
        f"the packages import from the virtualenv, not the checkout ({out.split()[0]})",
    )


def check_server(bin_dir: Path, work: Path, env: dict[str, str]) -> None:
    port, viser_port = free_port(), free_port()
    base = f"http://127.0.0.1:{port}"
    log_file = work / "serve.log"
    with log_file.open("wb") as out:
        server = subprocess.Popen(
            [str(bin_dir / "timr"), "serve", "--port", str(port), "--data-dir", str(work / "data")],
            cwd=work,
            env={**env, "TIMR_VISER_PORT": str(viser_port)},
            stdout=out,
            stderr=subprocess.STDOUT,
        )
    try:
        health = wait_ready(base, server, log_file)
        check(
            health["status"] == "ok",
            f"timr serve answers from {work} (version {health['version']})",
        )
        page, kind = fetch(f"{base}/")
        check(
            kind.startswith("text/html") and b"/static/app.js" in page, "GET / is the landing page"
        )
        script, _ = fetch(f"{base}/static/app.js")
        check(len(script) > 1000, f"GET /static/app.js ({len(script)} bytes)")
        videos = json.loads(fetch(f"{base}/api/videos")[0])
        deadline = time.monotonic() + START_TIMEOUT
        while videos and videos[0].get("state") == "processing" and time.monotonic() < deadline:
            time.sleep(1.0)  # decoded in the background
            videos = json.loads(fetch(f"{base}/api/videos")[0])
        check(
            len(videos) >= 1,
            f"the demo video is in the library ({videos[0]['width']}x{videos[0]['height']})",
        )
        frame, kind = fetch(f"{base}/api/videos/{videos[0]['id']}/frames/0.jpg")
        check(
            kind == "image/jpeg" and frame[:2] == b"\xff\xd8",
            f"a frame as JPEG ({len(frame)} bytes)",
        )
        if health.get("viser_url"):
            debugger, kind = fetch(health["viser_url"])
            check(
                kind.startswith("text/html") and len(debugger) > 200,
                f"the debugger at {health['viser_url']}",
            )
        else:
            raise SystemExit(f"[wheel] FAILED: no debugger (viser_url) in {health}")
        index, kind = fetch(f"{base}/rerun/", timeout=300)  # first use extracts the viewer
        check(
            kind.startswith("text/html") and b"re_viewer" in index,
            "GET /rerun/ (Rerun viewer page)",
        )
        js, _ = fetch(f"{base}/rerun/re_viewer.js")
        check(len(js) > 10_000, f"GET /rerun/re_viewer.js ({len(js)} bytes)")
        wasm, kind = fetch(f"{base}/rerun/re_viewer_bg.wasm")
        check(
            wasm[:4] == b"\0asm", f"GET /rerun/re_viewer_bg.wasm ({len(wasm) / 1e6:.1f} MB, {kind})"
        )
    finally:
        server.terminate()
        try:
            server.wait(timeout=30)
        except subprocess.TimeoutExpired:
            server.kill()


def check_cli(bin_dir: Path, work: Path, env: dict[str, str]) -> None:
    timr = str(bin_dir / "timr")
    out = work / "track"
    t0 = time.monotonic()
    track = [timr, "track", "demo", "--max-frames", "3", "--out", str(out), "--quiet"]
    run(track, cwd=work, env=env, stdout=subprocess.DEVNULL)
    summary = json.loads((out / "summary.json").read_text())
    check(
        summary["frames"] == 3 and summary["weights"] == "default",
        f"timr track demo with the shipped model ({time.monotonic() - t0:.0f} s)",
    )
    for command in ("eval", "train", "fasttrain"):
        run([timr, command, "--help"], cwd=work, env=env, stdout=subprocess.DEVNULL)
    check(True, "timr eval/train/fasttrain --help")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--keep", action="store_true", help="keep the temporary folder")
    args = parser.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix="timr-wheel-"))
    if tmp.resolve().is_relative_to(ROOT):
        raise SystemExit(f"{tmp} is inside the checkout")
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env.update(OMP_NUM_THREADS="1", OMP_WAIT_POLICY="PASSIVE", TIMR_DATA_DIR=str(tmp / "data"))
    try:
        wheel = build(tmp / "dist")
        bin_dir = install(wheel, tmp / "venv")
        work = tmp / "work"  # the server's working directory: nothing of the checkout there
        work.mkdir()
        check_installed(bin_dir, work, env)
        check_server(bin_dir, work, env)
        check_cli(bin_dir, work, env)
    finally:
        if args.keep:
            log(f"kept {tmp}")
        else:
            shutil.rmtree(tmp, ignore_errors=True)
    log("the wheel works")
    return 0


if __name__ == "__main__":
    sys.exit(main())
