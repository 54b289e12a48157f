"""Responsiveness of the viser debugger: time from a slider change to the updated view.

Starts the app in-process (its viser server on a free port) on a temporary data dir, with
the 640x480 synthetic demo video and a short real run on it (the fast test tracker
settings), opens the debugger in headless Chromium (Debian ``/usr/bin/chromium``) and
clicks the frame slider to ``--changes`` random traced frames, then the iteration slider.

Per change, in the page: ``pointerdown`` on the slider -> the status line reads the new
frame (every view update writes it last, after the image, overlays, table and curve) ->
two animation frames later (painted). Also the server-side time of each render. Medians,
with the load average, are printed as JSON (and written to ``out/bench/``).

    .venv/bin/python bench/debugger_latency.py --changes 60
"""

from __future__ import annotations

import argparse
import json
import os
import random
import statistics
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from fastapi.testclient import TestClient  # noqa: E402

from app.main import create_app  # noqa: E402
from app.settings import Settings  # noqa: E402
from bench._server import free_port  # noqa: E402
from tests.app.helpers import FAST  # noqa: E402
from tests.browser import CHROMIUM, FLAGS  # noqa: E402

WATCH = """
() => {
  window.__lat = { down: [], shown: [], painted: [] };
  document.addEventListener("pointerdown", () => window.__lat.down.push(performance.now()), true);
  const re = /^frame (\\d+) \\/ (\\d+)( · iteration \\d+ \\/ \\d+)?$/;
  new MutationObserver((records) => {
    for (const r of records) {
      const node = r.target.nodeType === 3 ? r.target.parentElement : r.target;
      const text = node && node.textContent ? node.textContent.trim() : "";
      const m = text.match(re);
      if (m) {
        const t = performance.now();
        window.__lat.shown.push([Number(m[1]), t]);
        requestAnimationFrame(() => requestAnimationFrame(() =>
          window.__lat.painted.push([Number(m[1]), performance.now()])));
        return;
      }
    }
  }).observe(document.body, { subtree: true, childList: true, characterData: true });
}
"""


def wait(predicate, timeout: float, what: str):
    deadline = time.monotonic() + timeout
    while not (value := predicate()):
        if time.monotonic() > deadline:
            raise SystemExit(f"timed out waiting for {what}")
        time.sleep(0.05)
    return value


def walk(rng: random.Random, lo: int, hi: int, count: int, current: int) -> list[int]:
    """``count`` random values in ``[lo, hi)``, each different from the one before."""
    out = []
    for _ in range(count):
        value = rng.randrange(lo, hi - 1)
        value = value if value < current else value + 1  # skip the current value
        out.append(value)
        current = value
    return out


def click_track(page, index: int, value: int, maximum: int) -> None:
    box = page.locator(".mantine-Slider-track").nth(index).bounding_box()
    page.mouse.click(
        box["x"] + box["width"] * value / max(1, maximum), box["y"] + box["height"] / 2
    )


def measure(page, session, index: int, targets: list[tuple[int, int]], label: str) -> dict:
    """Click slider ``index`` to each (value, maximum); latencies in ms."""
    page.evaluate(
        "() => { window.__lat.down = []; window.__lat.shown = []; window.__lat.painted = []; }"
    )
    shown_ms, painted_ms = [], []
    for value, maximum in targets:
        before = len(page.evaluate("() => window.__lat.shown"))
        click_track(page, index, value, maximum)
        page.wait_for_function(
            f"() => window.__lat.shown.length > {before} && window.__lat.painted.length > {before}",
            timeout=30_000,
        )
        lat = page.evaluate("() => window.__lat")
        down = lat["down"][-1]
        shown_ms.append(lat["shown"][-1][1] - down)
        painted_ms.append(lat["painted"][-1][1] - down)
        page.wait_for_timeout(80)
    return {
        "slider": label,
        "changes": len(shown_ms),
        "median_ms_to_update": round(statistics.median(shown_ms), 1),
        "median_ms_to_paint": round(statistics.median(painted_ms), 1),
        "p90_ms_to_paint": round(sorted(painted_ms)[int(0.9 * (len(painted_ms) - 1))], 1),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--changes", type=int, default=60)
    parser.add_argument("--run-frames", type=int, default=30)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    from playwright.sync_api import sync_playwright

    rng = random.Random(args.seed)
    tmp = Path(tempfile.mkdtemp(prefix="timr-latency-"))
    settings = replace(
        Settings(data_dir=tmp, tracker_params=FAST, torch_threads=1, viser_port=free_port()),
        demo_frames=max(args.run_frames, 40),
        demo_size=(640, 480),
    )
    load_before = os.getloadavg()
    with TestClient(create_app(settings)) as client:
        video = client.get("/api/videos").json()[0]
        assert (video["width"], video["height"]) == (640, 480), video
        run = client.post(
            "/api/runs",
            json={"video_id": video["id"], "box": video["init_box"], "max_frames": args.run_frames},
        ).json()
        wait(
            lambda: client.get(f"/api/runs/{run['id']}").json()["status"] == "done",
            600,
            "the run",
        )
        debugger = client.app.state.debugger
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=str(CHROMIUM), args=FLAGS)
            page = browser.new_page(viewport={"width": 1280, "height": 800})
            page.goto(debugger.url)
            page.get_by_text(f"frame 0 / {video['frames'] - 1}").wait_for(timeout=60_000)
            session = debugger.session_list()[0]
            page.evaluate(WATCH)
            maximum = video["frames"] - 1
            frames = walk(rng, 0, args.run_frames, args.changes, current=0)
            session.render_seconds.clear()
            frame_result = measure(page, session, 0, [(f, maximum) for f in frames], "frame")
            render_ms = [1000 * s for s in session.render_seconds]
            print(json.dumps(frame_result), flush=True)
            # The iteration slider on a frame with several iterations.
            multi = next(
                (
                    i
                    for i in sorted(session.trace.frames)
                    if session.trace.frames[i].n_iterations >= 3
                ),
                None,
            )
            iteration_result = None
            if multi is not None:
                session.set_frame(multi)
                time.sleep(0.5)
                n = session.trace.frames[multi].n_iterations
                ks = walk(rng, 0, n, args.changes // 2, current=n - 1)
                iteration_result = measure(page, session, 1, [(k, n - 1) for k in ks], "iteration")
            browser.close()
    result = {
        "video": "640x480 synthetic demo",
        "run_frames": args.run_frames,
        "frame_slider": frame_result,
        "iteration_slider": iteration_result,
        "server_render_median_ms": round(statistics.median(render_ms), 1),
        "loadavg_before": [round(x, 2) for x in load_before],
        "loadavg_after": [round(x, 2) for x in os.getloadavg()],
        "cpus": os.cpu_count(),
        "renderer": "headless Chromium, software WebGL (SwiftShader)",
    }
    out = ROOT / "out" / "bench"
    out.mkdir(parents=True, exist_ok=True)
    (out / "debugger_latency.json").write_text(json.dumps(result, indent=2))
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
