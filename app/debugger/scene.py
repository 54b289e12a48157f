"""A tab's 3-D scene used as a 2-D frame view: the frame as an image node, box overlays as
its children, and a camera kept facing it (viser cannot lock the camera).

The frame is a viser image node one scene unit per pixel (:mod:`app.debugger.geometry`),
camera on its normal (``-y`` up, 20 degree field of view), clipping planes fitted to the
camera's distance. Orbiting (a drag off the frame, arrow keys) is turned back to face the
frame; zoom and pan are the user's; :meth:`FrameScene.fit_camera` re-fits ("Reset view",
and whenever the canvas changes shape).
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import viser

from app.debugger.geometry import XYWH, FrameGeometry, clip_planes

FOV = math.radians(20)  # a narrow lens: close to an orthographic 2-D view
Colour = tuple[int, int, int]


@dataclass
class _Lines:
    handle: Any | None = None
    style: tuple[int, Colour, float] | None = None  # (boxes, colour, width)


class FrameScene:
    def __init__(self, client: viser.ClientHandle, lock: threading.RLock) -> None:
        self.client = client
        self.lock = lock  # the session's: a camera re-fit must not interleave a render
        self.geom: FrameGeometry | None = None
        self.overlay: dict[str, XYWH | None] = {}  # what is drawn, by layer (tests)
        self._image: Any | None = None
        self._lines: dict[str, _Lines] = {}
        self._aspect = 0.0
        self._fit_distance = 1.0  # the camera distance of the last fit (scene units)
        self.shown: tuple[str, int] | None = None  # (video, frame) in the image node
        client.camera.on_update(self._on_camera)

    @property
    def ready(self) -> bool:
        return self.geom is not None and self._image is not None

    def reset(
        self,
        width: int,
        height: int,
        on_drag: Callable[[str, tuple[float, float, float], tuple[float, float, float]], None],
    ) -> None:
        """A new, blank frame of ``width x height`` (another video): old overlays go."""
        self.geom = FrameGeometry(width, height)
        scene = self.client.scene
        scene.set_up_direction("-y")
        # The last video's overlays are children of the old image node, which a new node
        # of the same name does not take away in the browser: remove them first.
        for lines in self._lines.values():
            if lines.handle is not None:
                lines.handle.remove()
        self._lines = {}
        self.overlay = {}
        blank = np.zeros((height, width, 3), np.uint8)
        self._image = scene.add_image("/frame", blank, width, height, format="jpeg")
        self.shown = None
        image = self._image

        @image.on_drag("left")
        async def _drag(event: viser.SceneNodeDragEvent) -> None:  # ordered on viser's loop
            on_drag(event.phase, event.start_position, event.end_position)

    # ------------------------------------------------------------------ camera
    def fit_camera(self) -> None:
        if self.geom is None:
            return
        cam = self.client.camera
        aspect = cam.aspect if cam.aspect > 0 else 1.5
        self._aspect = aspect
        d = self.geom.camera_distance(aspect, FOV)
        self._fit_distance = d
        near, far = clip_planes(d)
        with self.client.atomic():
            cam.near, cam.far = near, far
            cam.min_orbit_distance = 2 * near  # no zooming through the near plane
            cam.up_direction = (0.0, -1.0, 0.0)
            cam.fov = FOV
            cam.position = (0.0, 0.0, -d)  # the position first: it drags look_at along
            cam.look_at = (0.0, 0.0, 0.0)

    def _on_camera(self, camera: viser.CameraHandle) -> None:
        """Re-fit when the canvas changes shape, and keep the view 2-D: zoom and pan are
        the user's, but a camera that no longer faces the frame (an orbit: a drag off the
        frame, the arrow keys; or a pose from before the first fit) is re-fitted."""
        if self.geom is None:
            return
        view = np.asarray(camera.look_at, dtype=np.float64) - np.asarray(
            camera.position, dtype=np.float64
        )
        dist = float(np.linalg.norm(view))
        up = np.asarray(camera.up_direction, dtype=np.float64)
        facing = dist > 0 and view[2] / dist > math.cos(math.radians(0.5))
        facing = facing and bool(np.allclose(up, (0.0, -1.0, 0.0), atol=1e-3))
        if facing and abs(camera.aspect - self._aspect) <= 1e-3:
            if dist > camera.far / 2:  # zoomed far out: keep the frame inside the far plane
                camera.far = clip_planes(self._fit_distance, dist)[1]
            return
        with self.lock:
            self.fit_camera()

    # ------------------------------------------------------------------ drawing
    def show_jpeg(self, key: tuple[str, int], jpeg: bytes) -> None:
        """The frame server's cached JPEG straight into the image node (the node's own
        ``.image`` setter would decode and re-encode it: ~10 ms a 640x480 frame here)."""
        assert self._image is not None
        if self.shown == key:
            return
        try:
            self._image._format = "jpeg"
            self._image._data = jpeg
        except AttributeError:  # a viser without these props: the public, slower way
            image = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
            self._image.image = image[:, :, ::-1]
        self.shown = key

    def draw(self, layer: str, boxes: list[XYWH], color: Colour, width: float) -> None:
        """Draw ``boxes`` as the overlay ``layer`` (a child of the image node), moving the
        existing line segments when only the boxes changed."""
        if self.geom is None or self._image is None:
            return
        lines = self._lines.setdefault(layer, _Lines())
        self.overlay[layer] = boxes[0] if len(boxes) == 1 else None
        if not boxes:
            if lines.handle is not None and lines.handle.visible:
                lines.handle.visible = False
            return
        points = self.geom.outline(np.asarray(boxes, dtype=np.float64))
        style = (len(boxes), color, width)
        if lines.handle is not None and lines.style == style:
            lines.handle.points = points
            if not lines.handle.visible:
                lines.handle.visible = True
            return
        lines.handle = self.client.scene.add_line_segments(
            f"/frame/{layer}", points, color, thickness=width, thickness_units="screen"
        )
        lines.style = style
