"""The debugger's "Review list" folder (the segment workflow, :mod:`app.annotation`): the
frames to check, ranked, one button each (a click jumps there); "Accept this frame" makes
the current frame's merged box a keyframe; "Keyframe here" stores the dragged box as a
keyframe, re-tracking only its neighbouring segments; "Box size" sets the workflow's
``size`` (the merged track's box sizes, as "Accept this frame" and the track download
take them: the passes' or the keyframes'). The widgets are built by
:func:`app.debugger.panel.build_panel`; the session makes one :class:`ReviewPanel` and
calls :meth:`ReviewPanel.tick` from its poll."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from app.annotation import manager as m
from app.debugger.control import rejection_note, require_selection
from app.errors import ApiError

if TYPE_CHECKING:
    from app.db import BoxSize, VideoRecord
    from app.debugger.session import Session
    from app.deps import Services

MAX_ITEMS = 20
EVERY_TICKS = 5  # the session ticks every 0.4 s: about every 2 s


class ReviewPanel:
    def __init__(self, session: Session) -> None:
        self.s = session
        self.buttons: list[Any] = []
        self.shown: tuple[Any, ...] | None = None
        self._ticks = 0
        p, g = session.panel, session._guarded
        p.review_keyframe.on_click(g(self.keyframe_here))
        p.review_accept.on_click(g(self.accept_here))
        p.review_size.on_update(g(self.set_size))

    def _in_workflow(self) -> bool:
        video = self.s.video
        return video is not None and self.s.services.store.get_workflow(video.id) is not None

    def keyframe_here(self) -> None:
        s = self.s
        if s.video is None:
            raise ApiError(422, "no video selected")
        box = require_selection(s)
        wf, new = s.host.call(m.put_keyframe, s.services, s.video, s.frame, box, None)
        s.notify(
            f"keyframe on frame {s.frame}: {len(new)} segment(s) re-tracking"
            + rejection_note(s, s.frame)
        )
        self.refresh(force=True)

    def accept_here(self) -> None:
        s = self.s
        if s.video is None:
            raise ApiError(422, "no video selected")
        if not self._in_workflow():
            raise ApiError(422, "this video is not in the segment workflow: add a keyframe first")
        entry = m.merged(s.services, s.video).boxes.get(s.frame)
        if entry is None:
            raise ApiError(409, f"frame {s.frame} has no box yet to accept")
        s.host.call(m.put_keyframe, s.services, s.video, s.frame, entry.box, None)
        s.notify(f"frame {s.frame} accepted as a keyframe")
        self.refresh(force=True)

    def set_size(self) -> None:
        """Put the video in the workflow if it is not yet (as ``PUT .../workflow`` does) with
        the chosen box size; the merged track reads it, so nothing is re-tracked."""
        s = self.s
        if s.video is None:
            raise ApiError(422, "no video selected")
        size = s.panel.review_size.value
        s.host.call(_put_size, s.services, s.video, size)
        s.notify(f"box sizes from the {'keyframes' if size == 'keyframes' else 'passes'}")
        self.refresh(force=True)

    def items(self) -> list[m.ReviewItem]:
        if not self._in_workflow():
            return []
        assert self.s.video is not None
        return m.review(self.s.services, self.s.video)[:MAX_ITEMS]

    def tick(self) -> None:
        self._ticks += 1
        if self._ticks % EVERY_TICKS == 1:
            self.refresh()

    def refresh(self, force: bool = False) -> None:
        s = self.s
        wf = None if s.video is None else m.get_workflow(s.services, s.video)
        size = "track" if wf is None else wf.size
        if s.panel.review_size.value != size:  # another client, or another video
            with s.quiet():
                s.panel.review_size.value = size
        items = self.items()
        key = (s.video.id if s.video else None, tuple((i.frame, i.score) for i in items))
        if key == self.shown and not force:
            return
        self.shown = key
        for button in self.buttons:
            button.remove()
        self.buttons = []
        if wf is None:
            s.panel.review_info.content = "no video in the segment workflow (add a keyframe)"
            return
        s.panel.review_info.content = (
            f"{len(items)} frame(s) to check, most suspicious first"
            if items
            else "nothing to check"
        )
        with s.panel.review_folder:
            for item in items:
                label = f"{item.frame}: {item.score:.2f} · {', '.join(item.reasons)}"
                button = s.client.gui.add_button(label)
                button.on_click(s._guarded(lambda f=item.frame: s.set_frame(f)))
                self.buttons.append(button)


def _put_size(services: Services, video: VideoRecord, size: BoxSize) -> None:
    with services.annotation.editing(video.id):
        m.sync(services, video, m.ensure_workflow(services, video, size=size))
