"""Load figures for the web app, on loopback against a real uvicorn server in a subprocess.

    .venv/bin/python bench/api_load.py [--upload-mb 200] [--run-frames 60] [--fast-tracker]
                                       [--frame-requests 400] [--threads 4] [--no-valid-video]

Measures
- upload: a ``--upload-mb`` file of random bytes (streamed to disk, then refused as not a
  video: the pure transfer rate) and a valid H.264 video of about the same size: the
  response time (transfer plus the cheap checks; decoding runs in the background) and the
  time until it is ``ready`` (every frame decoded), with the server's peak RSS (``VmHWM``
  from ``/proc/<pid>/status``) before and after;
- events: SSE events per second while a run is live (bounded by the tracker) and when a
  finished run's history is replayed (the server's own rate), with 1 and 10 subscribers;
- frames: ``GET /api/videos/{id}/frames/{i}.jpg`` latency (median, p95) and throughput with
  ``--threads`` concurrent clients, first on frames never served (decode + JPEG) and then
  on cached ones.

Prints a table. Not part of the tests.
"""

from __future__ import annotations

import argparse
import os
import random
import statistics
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench import _server  # noqa: E402
from tracker_core.synthetic import SyntheticConfig, make_sequence, write_video  # noqa: E402

MB = 1024 * 1024


def memory(pid: int) -> dict[str, float]:
    """VmRSS and VmHWM (peak RSS) of a process, in MB."""
    out: dict[str, float] = {}
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        key, _, value = line.partition(":")
        if key in ("VmRSS", "VmHWM"):
            out[key] = int(value.split()[0]) / 1024
    return out


class Server(_server.Server):
    def __init__(self, data_dir: Path, fast_tracker: bool) -> None:
        # the tracker with far less work per frame (the app tests use the same): for event
        # rates that are not all tracker time
        super().__init__(data_dir, fast_tracker, max_upload_bytes=1024 * MB)

    def memory(self) -> dict[str, float]:
        return memory(self.proc.pid)


# --------------------------------------------------------------------------- inputs


def random_file(path: Path, size: int) -> Path:
    if not path.exists() or path.stat().st_size != size:
        with path.open("wb") as fh:
            left = size
            while left:
                n = min(left, 8 * MB)
                fh.write(os.urandom(n))
                left -= n
    return path


def noise_frames(n: int, width: int, height: int, seed: int = 0) -> Iterator[np.ndarray]:
    rng = np.random.default_rng(seed)
    for _ in range(n):
        yield rng.integers(0, 256, (height, width, 3), dtype=np.uint8)


def valid_video(path: Path, size: int) -> Path:
    """A lossless H.264 video of noise frames, about ``size`` bytes (~0.9 MB a frame)."""
    if not path.exists():
        per_frame = 640 * 480 * 3 * 1.2  # noise does not compress: lossless 4:4:4 grows it
        n = max(2, int(size / per_frame))
        write_video(noise_frames(n, 640, 480), path, fps=30, crf=0, pix_fmt="yuv444p")
    return path


def tracking_video(path: Path, n_frames: int) -> tuple[Path, list[float]]:
    seq = make_sequence(SyntheticConfig(n_frames=n_frames, seed=5))
    write_video(seq.frames, path, fps=30)
    return path, [float(v) for v in seq.groundtruth[0]]


# --------------------------------------------------------------------------- measurements


def measure_upload(server: Server, path: Path, label: str) -> dict[str, object]:
    """The upload's response time (the bytes on disk and the cheap checks), then, for an
    accepted video, the time until the background processing made it ``ready``."""
    before = server.memory()
    with httpx.Client(base_url=server.base, timeout=600) as http, path.open("rb") as fh:
        t0 = time.perf_counter()
        r = http.post("/api/videos", files={"file": (path.name, fh, "application/octet-stream")})
        seconds = time.perf_counter() - t0
        ready = None
        state = r.json().get("state") if r.status_code == 201 else None
        progress: list[float] = []
        while state == "processing":
            time.sleep(0.2)
            video = http.get(f"/api/videos/{r.json()['id']}").json()
            state = video["state"]
            if video.get("progress") is not None:
                progress.append(video["progress"])
        if state is not None:
            ready = time.perf_counter() - t0
    after = server.memory()
    size = path.stat().st_size
    return {
        "what": label,
        "status": r.status_code,
        "MB": size / MB,
        "seconds": seconds,
        "MB/s": size / MB / seconds,
        "to_ready_s": ready,
        "final_state": state,
        "progress_seen": f"{min(progress):.2f}..{max(progress):.2f}" if progress else "",
        "rss_before": before["VmRSS"],
        "peak_rss": after["VmHWM"],
        "detail": r.json().get("detail", "") if r.status_code >= 400 else r.json()["id"],
    }


def _read_events(base: str, run_id: str, counts: list[int], stamps: list[float]) -> None:
    n = 0
    with (
        httpx.Client(base_url=base, timeout=600) as http,
        http.stream("GET", f"/api/runs/{run_id}/events") as resp,
    ):
        for line in resp.iter_lines():
            if line.startswith("id: "):
                n += 1
                if n == 1:
                    stamps.append(time.perf_counter())
    stamps.append(time.perf_counter())
    counts.append(n)


def measure_events(server: Server, video_id: str, box: list[float], frames: int) -> list[dict]:
    rows = []
    with httpx.Client(base_url=server.base, timeout=60) as http:
        run = http.post(
            "/api/runs", json={"video_id": video_id, "box": box, "max_frames": frames}
        ).json()
    counts: list[int] = []
    stamps: list[float] = []
    t0 = time.perf_counter()
    _read_events(server.base, run["id"], counts, stamps)
    first, end = stamps
    rows.append(
        {
            "what": "live run (1 subscriber)",
            "events": counts[0],
            "seconds": end - first,
            "events/s": counts[0] / (end - first),
            "note": f"{frames} frames; first event after {first - t0:.1f} s (initialisation)",
        }
    )
    for subscribers in (1, 10):
        counts, threads, per = [], [], []
        t0 = time.perf_counter()
        for _ in range(subscribers):
            stamps_i: list[float] = []
            per.append(stamps_i)
            reader = (server.base, run["id"], counts, stamps_i)
            t = threading.Thread(target=_read_events, args=reader)
            t.start()
            threads.append(t)
        for t in threads:
            t.join()
        seconds = time.perf_counter() - t0
        total = sum(counts)
        rows.append(
            {
                "what": f"replay of the finished run ({subscribers} subscriber(s))",
                "events": total,
                "seconds": seconds,
                "events/s": total / seconds,
                "note": "complete log kept in memory (after a restart: read from the trace)",
            }
        )
    return rows


def _get_frames(base: str, video_id: str, indices: list[int], latencies: list[float]) -> None:
    """One client: fetch frames in order, appending each latency (list.append is atomic)."""
    with httpx.Client(base_url=base, timeout=60) as http:
        for i in indices:
            t0 = time.perf_counter()
            r = http.get(f"/api/videos/{video_id}/frames/{i}.jpg")
            latencies.append(time.perf_counter() - t0)
            assert r.status_code == 200, r.text


def measure_frames(
    server: Server, videos: tuple[str, str], n_frames: int, requests: int, threads: int
):
    """Random jumps on one copy of the clip (cold, then cached), playback on the other."""
    rows = []
    order = list(range(n_frames))
    random.Random(1).shuffle(order)
    phases = [
        ("random jumps, cold (decode + encode)", videos[0], order, threads),
        ("random jumps, warm (cached JPEG)", videos[0], (order * requests)[:requests], threads),
        ("playback 0, 1, 2, ... cold (1 client)", videos[1], list(range(n_frames)), 1),
    ]
    for phase, video_id, work, threads in phases:
        latencies: list[float] = []
        pool = [
            threading.Thread(
                target=_get_frames, args=(server.base, video_id, work[i::threads], latencies)
            )
            for i in range(threads)
        ]
        t0 = time.perf_counter()
        for t in pool:
            t.start()
        for t in pool:
            t.join()
        seconds = time.perf_counter() - t0
        latencies.sort()
        rows.append(
            {
                "what": f"frames, {phase}",
                "requests": len(latencies),
                "median_ms": 1000 * statistics.median(latencies),
                "p95_ms": 1000 * latencies[int(0.95 * (len(latencies) - 1))],
                "req/s": len(latencies) / seconds,
                "note": f"{threads} client thread(s), {n_frames}-frame 640x480 H.264",
            }
        )
    return rows


def table(rows: list[dict], columns: list[str]) -> str:
    def fmt(v: object) -> str:
        return f"{v:.2f}" if isinstance(v, float) else str(v)

    cells = [[fmt(r.get(c, "")) for c in columns] for r in rows]
    widths = [max(len(c), *(len(row[i]) for row in cells)) for i, c in enumerate(columns)]
    lines = ["| " + " | ".join(c.ljust(w) for c, w in zip(columns, widths, strict=True)) + " |"]
    lines.append("|" + "|".join("-" * (w + 2) for w in widths) + "|")
    for row in cells:
        lines.append("| " + " | ".join(v.ljust(w) for v, w in zip(row, widths, strict=True)) + " |")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--upload-mb", type=float, default=200.0)
    ap.add_argument("--no-valid-video", action="store_true", help="skip the valid-video upload")
    ap.add_argument("--run-frames", type=int, default=60)
    ap.add_argument("--fast-tracker", action="store_true", help="reduced tracker work per frame")
    ap.add_argument("--frame-requests", type=int, default=400)
    ap.add_argument("--threads", type=int, default=4)
    ap.add_argument("--work-dir", type=Path, default=Path(tempfile.gettempdir()) / "timr-bench")
    args = ap.parse_args()

    work = args.work_dir
    work.mkdir(parents=True, exist_ok=True)
    size = int(args.upload_mb * MB)
    data_dir = Path(tempfile.mkdtemp(prefix="data-", dir=work))
    print(f"preparing inputs in {work} ...", flush=True)
    blob = random_file(work / f"random_{size}.bin", size)
    video = None if args.no_valid_video else valid_video(work / f"noise_{size}.mp4", size)
    clip, box = tracking_video(work / "clip.mp4", 150)

    server = Server(data_dir, args.fast_tracker)
    try:
        print(f"server pid {server.proc.pid} on {server.base}", flush=True)
        uploads = [measure_upload(server, blob, "random bytes (refused: not a video)")]
        if video is not None:
            uploads.append(measure_upload(server, video, "valid H.264 video (decoded once)"))
        small = measure_upload(server, clip, "150-frame 640x480 clip")
        uploads.append(small)
        clip_id = str(small["detail"])
        copy_id = str(measure_upload(server, clip, "the clip again")["detail"])
        videos = (clip_id, copy_id)
        frames = measure_frames(server, videos, 150, args.frame_requests, args.threads)
        events = measure_events(server, clip_id, box, args.run_frames)
        final = server.memory()
    finally:
        server.stop()

    print()
    columns = ["what", "status", "MB", "seconds", "MB/s", "to_ready_s", "final_state"]
    print(table(uploads, [*columns, "progress_seen", "rss_before", "peak_rss"]))
    print("(RSS in MB; peak_rss is the server's VmHWM after the upload)")
    print()
    print(table(events, ["what", "events", "seconds", "events/s", "note"]))
    print()
    print(table(frames, ["what", "requests", "median_ms", "p95_ms", "req/s", "note"]))
    print(f"\nserver RSS at the end: {final['VmRSS']:.0f} MB (peak {final['VmHWM']:.0f} MB)")
    tracker = "reduced (--fast-tracker)" if args.fast_tracker else "TrackerParams() defaults"
    print(f"tracker: {tracker}, 1 torch thread; cpus: {os.cpu_count()}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
