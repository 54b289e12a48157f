"""The debugger's control panel: every widget of one tab, built once, wired by the session.

Widgets only: what they do is in :mod:`app.debugger.session` (callbacks),
:mod:`app.debugger.control` (runs, exports) and :mod:`app.debugger.render` (what a frame
shows). A new panel section (another helper's feature) is a new ``add_folder`` here and a
handler in its own module.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, get_args

import numpy as np
import viser
import viser.uplot

from app.db import BoxSize
from app.debugger.model import probability_html

NO_RUN = "(no run)"
NO_COMPARE = "(none)"
BOX_SIZES: tuple[str, ...] = get_args(BoxSize)


@dataclass
class Panel:
    video_dd: Any
    frame_slider: Any
    play: Any
    iter_slider: Any
    status: Any  # "frame i / n": written last by every render
    message: Any  # what the last action did
    frame_info: Any
    probabilities: Any
    curve: Any
    reset_view: Any
    box_x: Any
    box_y: Any
    box_w: Any
    box_h: Any
    mode: Any
    seed: Any
    weights: Any
    max_frames: Any
    params: Any  # TrackerParams overrides, "KEY=VALUE, ..." (app.debugger.control.run_params)
    start: Any
    correct_btn: Any
    run_dd: Any
    follow: Any
    compare_dd: Any
    run_info: Any
    cancel: Any
    failure_info: Any
    failure_folder: Any
    track_format: Any
    dl_track: Any
    dl_trace: Any
    links: Any
    review_info: Any  # the segment workflow's review list (app.debugger.review_panel)
    review_keyframe: Any
    review_accept: Any
    review_size: Any
    review_folder: Any

    @property
    def box_fields(self) -> tuple[Any, Any, Any, Any]:
        return self.box_x, self.box_y, self.box_w, self.box_h


def build_panel(gui: viser.GuiApi, backend_url: str) -> Panel:
    gui.main_panel.dock_right()
    gui.add_markdown(
        f"**TIMR debugger** — drag on the frame to draw a box · [library]({backend_url}/)"
    )
    w: dict[str, Any] = {}
    w["video_dd"] = gui.add_dropdown("Video", ("(no videos)",))
    w["frame_slider"] = gui.add_slider("Frame", 0, 1, 1, 0)
    w["play"] = gui.add_button_group("Playback", ("◀", "Play", "Pause", "▶"))
    w["iter_slider"] = gui.add_slider("Iteration", 0, 1, 1, 0, disabled=True)
    w["status"] = gui.add_markdown("")
    w["message"] = gui.add_markdown("")
    w["frame_info"] = gui.add_markdown("")
    w["probabilities"] = gui.add_html(probability_html(None))
    w["curve"] = gui.add_uplot(
        (np.zeros(2), *(np.full(2, np.nan) for _ in range(4))),
        (
            viser.uplot.Series(label="frame"),
            viser.uplot.Series(label="confidence", stroke="#1c7ed6", width=1.5),
            viser.uplot.Series(label="compared", stroke="#f59f00", width=1.0),
            viser.uplot.Series(label="IoU (truth)", stroke="#2f9e44", width=1.0),
            viser.uplot.Series(
                label="current",
                stroke="#e03131",
                width=0,
                points={"show": True, "size": 9, "fill": "#e03131"},
            ),
        ),
        scales={
            "x": viser.uplot.Scale(time=False, auto=True),
            "y": viser.uplot.Scale(range=(0.0, 1.0)),
        },
        title="confidence per frame",
        aspect=2.0,
    )
    w["reset_view"] = gui.add_button("Reset view")

    with gui.add_folder("Target & run"):
        w["box_x"] = gui.add_number("x", 0.0, step=0.5)
        w["box_y"] = gui.add_number("y", 0.0, step=0.5)
        w["box_w"] = gui.add_number("w", 0.0, min=0.0, step=0.5)
        w["box_h"] = gui.add_number("h", 0.0, min=0.0, step=0.5)
        w["mode"] = gui.add_dropdown("Mode", ("mt", "st"), initial_value="mt")
        w["seed"] = gui.add_number("Seed", 0, min=0, step=1)
        w["weights"] = gui.add_dropdown("Weights", ("default",))
        w["max_frames"] = gui.add_number(
            "Max frames", 0, min=0, step=1, hint="0: to the end of the video"
        )
        w["params"] = gui.add_text(
            "Parameters",
            "",
            hint="tracker parameters for the run, KEY=VALUE, comma-separated "
            "(e.g. lost_follow=0.3, proposals=32; the list: /api/tracker-params); empty: the "
            "server's",
        )
        w["start"] = gui.add_button("Start run from this frame")
        w["correct_btn"] = gui.add_button(
            "Correct run here", hint="keyframe this box and re-run the run from this frame"
        )

    with gui.add_folder("Run"):
        w["run_dd"] = gui.add_dropdown("Run", (NO_RUN,))
        w["follow"] = gui.add_checkbox("Follow live", True)
        w["compare_dd"] = gui.add_dropdown("Compare with", (NO_COMPARE,))
        w["run_info"] = gui.add_markdown("")
        w["cancel"] = gui.add_button("Cancel run")

    with gui.add_folder("Failures"):
        w["failure_info"] = gui.add_markdown("no run selected")
        w["failure_folder"] = gui.add_folder("Jump to", expand_by_default=True)

    with gui.add_folder("Export"):
        w["track_format"] = gui.add_dropdown(
            "Track format", ("otb", "got10k", "csv", "json"), initial_value="otb"
        )
        w["dl_track"] = gui.add_button("Download track")
        w["dl_trace"] = gui.add_button("Download trace")
        w["links"] = gui.add_html("")

    with gui.add_folder("Review list"):
        w["review_info"] = gui.add_markdown("no video in the segment workflow")
        w["review_keyframe"] = gui.add_button("Keyframe here (re-track segments)")
        w["review_accept"] = gui.add_button("Accept this frame")
        w["review_size"] = gui.add_dropdown(
            "Box size",
            BOX_SIZES,
            initial_value="track",
            hint="the merged track's box sizes: 'track' (the passes') or 'keyframes' (each "
            "box keeps its centre and takes the keyframes' width and height, linear between "
            "a segment's two); nothing is re-tracked",
        )
        w["review_folder"] = gui.add_folder("Frames to check", expand_by_default=True)
    return Panel(**w)
