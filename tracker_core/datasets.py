"""Readers for tracking sequences on disk: image folders (OTB, UAV123, TC-128, VOT, GOT-10k,
LaSOT) and videos.

A :class:`Sequence` is a name, its ground truth and a :class:`FrameSource` (image files, a
video file or an in-memory array), so the tracker, the trainer and the studio see every
source the same way: ``len(seq)`` frames, ``seq.frame(i)`` for random access and
``seq.iter_frames()`` for a cheap sequential pass.

Conventions (the core's, see :mod:`tracker_core.boxes`):

- Frames are ``H x W x 3`` ``uint8`` **RGB**; grayscale images come back as three equal
  channels, alpha is dropped, 16-bit images are scaled to 8 bits (OpenCV ``IMREAD_COLOR``).
- Boxes are ``(N, 4)`` float64 ``xywh`` in continuous 0-based pixels: pixel ``(i, j)``
  covers ``[i, i + 1) x [j, j + 1)``. A row of NaN means "target absent / not annotated".

On-disk conventions, converted on the way in (and out, for :func:`write_otb_boxes`):

- OTB, UAV123 (``img/`` + ``groundtruth_rect.txt``) and TC-128 (``img/`` + ``groundtruth.txt``
  or ``<Seq>_gt.txt``) boxes are ``x,y,w,h`` with **1-based** pixels (MATLAB heritage):
  1 is subtracted from ``x`` and ``y``. UAV123 and OTB are the same layout on disk.
- VOT (``color/`` or a ``sequence`` file, or images in the folder itself next to a
  ``groundtruth.txt`` and no ``img/``) boxes are **0-based**, either ``x,y,w,h`` or an
  8-value polygon ``x1,y1,...,x4,y4`` that is replaced by its axis-aligned bounding box.
- GOT-10k (``root/{train,val,test}/GOT-10k_Val_000001/00000001.jpg`` + ``groundtruth.txt``,
  recognised by its ``absence.label``, ``cover.label``, ``cut_by_image.label`` or
  ``meta_info.ini``, or by a ``GOT-10k_<Split>_<n>`` folder name) boxes are ``x,y,w,h`` used
  **as they are** (0-based), as the official GOT-10k toolkit does. A frame is absent (NaN
  row) where ``absence.label`` is 1 or ``cover.label`` is 0 (no part visible): the same
  frames the toolkit leaves out of its evaluation (``covers > 0``). The test split only has
  the first frame's box: every sequence has as many frames as images, rows past the given
  boxes are NaN (not annotated). ``list.txt`` is not needed: sequences are found by folder.
- LaSOT (``root/<class>/<class>-<n>/img/00000001.jpg`` + ``groundtruth.txt``, recognised by
  ``full_occlusion.txt``, ``out_of_view.txt`` or ``nlp.txt``) boxes are ``x,y,w,h`` with
  **1-based** pixels. A frame is absent (NaN row) where ``full_occlusion.txt`` or
  ``out_of_view.txt`` is 1 (these files hold one 0/1 flag per frame, separated by commas or
  line breaks). Without those files such a folder reads as TC-128 (also 1-based).
- Values are separated by commas, tabs or spaces (any mix, split on ``[,\\s]+``); CRLF and
  a missing final newline are fine; blank lines at the end are ignored, a blank or malformed
  line before the end raises :class:`SequenceError` naming the file and line. A row whose
  values are all ``nan`` (any case) is an absent target; a row with some NaN counts as absent
  too. ``0,0,0,0`` rows are kept as they are (only explicit NaN means absent).
- OTB multi-target sequences (``groundtruth_rect.1.txt``, ``groundtruth_rect.2.txt``) give
  one sequence per file, named ``Seq.1``, ``Seq.2``; a plain ``groundtruth_rect.txt`` next to
  them is ignored. With fewer boxes than images only the annotated prefix is used; extra
  boxes beyond the last image are dropped.
- Image files are sorted by name in natural order (``2.jpg`` before ``10.jpg``; the same as
  plain order for zero-padded names); hidden files (``.*``, e.g. macOS ``._0001.jpg``) are
  skipped. EXIF orientation is ignored, as the benchmark annotations were made on the stored
  pixel grid. OTB's per-sequence start/end frames (David, Tiger1, ...) are not applied: a
  folder's images are used from the first one.
- Videos have no ground truth (all NaN) unless one is given to :func:`load_video`. Their
  display rotation (the container's display matrix, read through PyAV's ``frame.rotation``,
  av >= 13; with older av it reads as 0) is applied in multiples of 90 degrees; mirroring
  in the display matrix is not applied.
"""

from __future__ import annotations

import bisect
import decimal
import enum
import itertools
import logging
import os
import re
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path
from typing import Protocol

import av
import cv2
import numpy as np

logger = logging.getLogger(__name__)

#: File suffixes (lower case) treated as videos.
VIDEO_SUFFIXES = frozenset(
    {
        ".mp4",
        ".m4v",
        ".mov",
        ".avi",
        ".mkv",
        ".webm",
        ".mpg",
        ".mpeg",
        ".wmv",
        ".flv",
        ".ts",
        ".mts",
        ".m2ts",
        ".3gp",
        ".ogv",
    }
)
#: File suffixes (lower case) treated as frames of an image-folder sequence.
IMAGE_SUFFIXES = frozenset(
    {".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp", ".ppm", ".pgm", ".pnm"}
)

_SPLIT = re.compile(r"[,\s]+")
_NUMBERED_OTB = re.compile(r"^groundtruth_rect\.(\d+)\.txt$")
_DIGITS = re.compile(r"(\d+)")
_GOT10K_NAME = re.compile(r"^GOT-10k_(Train|Val|Test)_\d+$")
#: Files only a GOT-10k sequence folder has (the test split has none of them).
_GOT10K_MARKERS = ("absence.label", "cover.label", "cut_by_image.label", "meta_info.ini")
#: Files only a LaSOT sequence folder has.
_LASOT_MARKERS = ("full_occlusion.txt", "out_of_view.txt", "nlp.txt")
# Enough digits that adding 1 to any float64's shortest repr is exact (|exponent| <= 324).
_DECIMAL_PREC = 400


class SequenceError(ValueError):
    """A sequence on disk is missing, malformed or unreadable (the message names the path)."""


# --------------------------------------------------------------------------- frame sources


class FrameSource(Protocol):
    """Where a :class:`Sequence` gets its frames; each returned frame is a new RGB array."""

    def __len__(self) -> int: ...

    def read(self, index: int) -> np.ndarray: ...

    def iter_from(self, start: int) -> Iterator[tuple[int, np.ndarray]]: ...


class ArrayFrames:
    """Frames held in memory as one ``(N, H, W, 3)`` uint8 array (synthetic data, tests)."""

    __slots__ = ("_frames",)

    def __init__(self, frames: np.ndarray) -> None:
        arr = np.asarray(frames)
        if arr.ndim != 4 or arr.shape[3] != 3 or arr.dtype != np.uint8:
            raise ValueError(f"expected (N, H, W, 3) uint8 frames, got {arr.shape} {arr.dtype}")
        self._frames = arr

    def __len__(self) -> int:
        return int(self._frames.shape[0])

    def __repr__(self) -> str:
        return f"ArrayFrames({self._frames.shape})"

    def read(self, index: int) -> np.ndarray:
        # A copy, so that callers may draw on frames from any source alike.
        return self._frames[index].copy()

    def iter_from(self, start: int) -> Iterator[tuple[int, np.ndarray]]:
        for i in range(start, len(self)):
            yield i, self._frames[i].copy()


def read_image(path: Path) -> np.ndarray:
    """One image file as ``H x W x 3`` uint8 RGB.

    The bytes go through ``np.fromfile`` + ``cv2.imdecode`` rather than ``cv2.imread`` so that
    non-ASCII paths work on Windows too; ``IMREAD_COLOR`` turns grayscale into 3 channels.
    """
    try:
        data = np.fromfile(path, dtype=np.uint8)
        image = cv2.imdecode(data, cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
    except (OSError, cv2.error) as exc:
        raise SequenceError(f"{path}: cannot read image ({exc})") from exc
    if image is None:
        raise SequenceError(f"{path}: not a readable image")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


class ImageFolderFrames:
    """Frames from a list of image files, decoded lazily one at a time."""

    __slots__ = ("paths",)

    def __init__(self, paths: tuple[Path, ...]) -> None:
        self.paths = tuple(p if isinstance(p, Path) else Path(p) for p in paths)

    def __len__(self) -> int:
        return len(self.paths)

    def __repr__(self) -> str:
        first = self.paths[0].parent if self.paths else "-"
        return f"ImageFolderFrames({first}, {len(self.paths)} images)"

    def read(self, index: int) -> np.ndarray:
        return read_image(self.paths[index])

    def iter_from(self, start: int) -> Iterator[tuple[int, np.ndarray]]:
        for i in range(start, len(self.paths)):
            yield i, read_image(self.paths[i])


@dataclass(frozen=True, slots=True)
class _VideoIndex:
    """What one full decoding pass learned about a video.

    ``pts`` are the presentation timestamps in output order; frame ``i`` is the ``i``-th
    decoded frame. ``keyframes`` are frame indices decoding may restart from after a seek.
    """

    pts: tuple[int | None, ...]
    keyframes: tuple[int, ...]
    rotation: int
    fps: float | None

    @property
    def seekable(self) -> bool:
        """Seeking is only trusted with unique, increasing timestamps to match frames by."""
        known = [p for p in self.pts if p is not None]
        if not self.keyframes or self.keyframes[0] != 0 or len(known) != len(self.pts):
            return False
        return all(a < b for a, b in itertools.pairwise(known))

    def keyframe_before(self, index: int) -> int:
        """The last keyframe at or before ``index`` (0 when none is known)."""
        pos = bisect.bisect_right(self.keyframes, index) - 1
        return self.keyframes[pos] if pos >= 0 else 0


class _SeekMiss(Exception):
    """A seek did not land on the wanted frame (timestamps disagree); decode from the start."""


def _open_video(path: Path) -> av.container.InputContainer:
    try:
        container = av.open(str(path), mode="r")
    except (av.FFmpegError, OSError, UnicodeDecodeError) as exc:
        raise SequenceError(f"{path}: cannot open video ({exc})") from exc
    if not container.streams.video:
        container.close()
        raise SequenceError(f"{path}: no video stream")
    container.streams.video[0].thread_type = "AUTO"
    return container


def _index_video(path: Path) -> _VideoIndex:
    """Decode the whole video once: the only exact frame count (headers can be wrong or
    missing, edit lists and decoder drops change it), plus the timestamps that make exact
    seeking possible later."""
    started = time.perf_counter()
    pts: list[int | None] = []
    keyframes: list[int] = []
    rotation = 0
    container = _open_video(path)
    with container:
        stream = container.streams.video[0]
        fps = float(stream.average_rate) if stream.average_rate else None
        try:
            for frame in container.decode(stream):
                if not pts:
                    rotation = int(getattr(frame, "rotation", 0) or 0)
                if frame.key_frame:
                    keyframes.append(len(pts))
                pts.append(frame.pts)
        except (av.FFmpegError, OSError) as exc:
            if not pts:
                raise SequenceError(f"{path}: cannot decode video ({exc})") from exc
            logger.warning("%s: decoding stopped after %d frames (%s)", path, len(pts), exc)
    if not pts:
        raise SequenceError(f"{path}: no decodable video frames")
    logger.debug("%s: %d frames indexed in %.2fs", path, len(pts), time.perf_counter() - started)
    return _VideoIndex(tuple(pts), tuple(keyframes), rotation, fps)


class VideoFrames:
    """Frames of a video file decoded with PyAV.

    Opening decodes the file once to count frames exactly and record timestamps and
    keyframes. :meth:`iter_from` decodes sequentially (seeking once to the keyframe before
    ``start``). :meth:`read` keeps a decoding cursor, so reading ``i, i + 1, ...`` or a short
    jump forward within a GOP does not re-seek; any other jump seeks to the keyframe before
    the wanted frame and decodes forward, matching frames by timestamp (exact), or decodes
    from the start where timestamps cannot be trusted.
    """

    def __init__(self, path: Path | str) -> None:
        self.path = Path(path)
        self._index = _index_video(self.path)
        self._lock = threading.Lock()
        self._cursor: Iterator[tuple[int, np.ndarray]] | None = None
        self._cursor_next = -1
        self._last: tuple[int, np.ndarray] | None = None

    def __len__(self) -> int:
        return len(self._index.pts)

    def __repr__(self) -> str:
        return f"VideoFrames({self.path}, {len(self)} frames)"

    @property
    def fps(self) -> float | None:
        """Average frame rate the container declares (None when it declares none)."""
        return self._index.fps

    @property
    def rotation(self) -> int:
        """Counter-clockwise display rotation in degrees applied to every frame."""
        return self._index.rotation

    def read(self, index: int) -> np.ndarray:
        if not 0 <= index < len(self):
            raise IndexError(f"frame {index} out of range for {len(self)} frames")
        with self._lock:
            if self._last is not None and self._last[0] == index:
                return self._last[1].copy()
            if not self._cursor_reaches(index):
                self._close_cursor()
                self._cursor = self._frames_from(index)
                self._cursor_next = index
            assert self._cursor is not None
            frame = np.empty(0, dtype=np.uint8)
            while self._cursor_next <= index:
                try:
                    i, frame = next(self._cursor)
                except StopIteration:
                    self._close_cursor()
                    raise SequenceError(
                        f"{self.path}: frame {index} could not be decoded"
                    ) from None
                self._cursor_next = i + 1
            self._last = (index, frame)
            return frame.copy()

    def iter_from(self, start: int) -> Iterator[tuple[int, np.ndarray]]:
        return self._frames_from(start)

    def close(self) -> None:
        """Release the open decoder kept for :meth:`read` (it is reopened when needed)."""
        with self._lock:
            self._close_cursor()

    def _cursor_reaches(self, index: int) -> bool:
        """Whether decoding on from the cursor is no slower than seeking."""
        if self._cursor is None or index < self._cursor_next:
            return False
        return self._index.keyframe_before(index) <= self._cursor_next

    def _close_cursor(self) -> None:
        if self._cursor is not None:
            close = getattr(self._cursor, "close", None)
            if close is not None:
                close()
        self._cursor = None
        self._cursor_next = -1

    def _to_rgb(self, frame: av.VideoFrame) -> np.ndarray:
        rgb: np.ndarray = frame.to_ndarray(format="rgb24")
        quarter_turns = round(self._index.rotation / 90) % 4
        if quarter_turns:
            # np.rot90 turns counter-clockwise, as the display matrix angle is defined.
            rgb = np.ascontiguousarray(np.rot90(rgb, k=quarter_turns))
        return rgb

    def _frames_from(self, start: int) -> Iterator[tuple[int, np.ndarray]]:
        if not 0 <= start <= len(self):
            raise IndexError(f"start {start} out of range for {len(self)} frames")
        if start == len(self):
            return
        if start > 0 and self._index.seekable and self._index.keyframe_before(start) > 0:
            try:
                yield from self._decode_seeking(start)
                return
            except _SeekMiss:
                logger.debug(
                    "%s: seek for frame %d missed it; decoding from the start", self.path, start
                )
        yield from self._decode_counting(start)

    def _decode_counting(self, start: int) -> Iterator[tuple[int, np.ndarray]]:
        n = len(self)
        container = _open_video(self.path)
        try:
            index = 0
            for frame in container.decode(container.streams.video[0]):
                if index >= start:
                    yield index, self._to_rgb(frame)
                index += 1
                if index >= n:
                    return
        except (av.FFmpegError, OSError) as exc:
            raise SequenceError(f"{self.path}: decoding failed ({exc})") from exc
        finally:
            container.close()
        raise SequenceError(f"{self.path}: video ended at frame {index}, expected {n}")

    def _decode_seeking(self, start: int) -> Iterator[tuple[int, np.ndarray]]:
        """Seek to the keyframe before ``start`` and decode forward; raises
        :class:`_SeekMiss` (before yielding anything) when the seek went too far."""
        pts = self._index.pts
        n = len(self)
        expected = start
        container = _open_video(self.path)
        try:
            stream = container.streams.video[0]
            target = pts[self._index.keyframe_before(start)]
            assert target is not None
            container.seek(target, backward=True, any_frame=False, stream=stream)
            for frame in container.decode(stream):
                want = pts[expected]
                assert want is not None
                if expected == start and frame.pts is not None and frame.pts < want:
                    continue
                if frame.pts != want:
                    if expected == start:
                        raise _SeekMiss
                    raise SequenceError(
                        f"{self.path}: frame {expected} has timestamp {frame.pts}, expected {want}"
                    )
                yield expected, self._to_rgb(frame)
                expected += 1
                if expected >= n:
                    return
        except (av.FFmpegError, OSError) as exc:
            if expected == start:
                raise _SeekMiss from exc
            raise SequenceError(f"{self.path}: decoding failed ({exc})") from exc
        finally:
            container.close()
        if expected == start:
            raise _SeekMiss
        raise SequenceError(f"{self.path}: video ended at frame {expected}, expected {n}")


# --------------------------------------------------------------------------- the sequence


@dataclass(frozen=True, eq=False)
class Sequence:
    """A named sequence of frames with its ground truth.

    ``len(seq)`` is ``len(groundtruth)``: the number of frames to use, which may be fewer than
    the source has (OTB's annotated prefix). ``groundtruth`` is a read-only copy.
    Equality is identity (sequences hold arrays and open files).
    """

    name: str
    groundtruth: np.ndarray = field(repr=False)
    source: FrameSource = field(repr=False)

    def __post_init__(self) -> None:
        gt = np.array(self.groundtruth, dtype=np.float64)
        if gt.ndim != 2 or gt.shape[1] != 4:
            raise ValueError(f"{self.name}: expected (N, 4) ground truth, got {gt.shape}")
        if len(gt) == 0:
            raise ValueError(f"{self.name}: a sequence needs at least one frame")
        if len(gt) > len(self.source):
            raise ValueError(
                f"{self.name}: {len(gt)} ground-truth rows for {len(self.source)} frames"
            )
        gt.flags.writeable = False
        object.__setattr__(self, "groundtruth", gt)

    @classmethod
    def from_frames(
        cls, name: str, frames: np.ndarray, groundtruth: np.ndarray | None = None
    ) -> Sequence:
        """A sequence backed by an in-memory ``(N, H, W, 3)`` uint8 RGB array."""
        source = ArrayFrames(frames)
        gt = _nan_boxes(len(source)) if groundtruth is None else groundtruth
        return cls(name, gt, source)

    def __len__(self) -> int:
        return int(self.groundtruth.shape[0])

    def __repr__(self) -> str:
        return f"Sequence({self.name!r}, {len(self)} frames, {self.source!r})"

    @property
    def has_groundtruth(self) -> bool:
        """Whether at least one frame has a (finite) box."""
        return bool(np.isfinite(self.groundtruth).all(axis=1).any())

    @cached_property
    def _size(self) -> tuple[int, int]:
        first = self.frame(0)
        return int(first.shape[1]), int(first.shape[0])

    @property
    def width(self) -> int:
        return self._size[0]

    @property
    def height(self) -> int:
        return self._size[1]

    def frame(self, index: int) -> np.ndarray:
        """Frame ``index`` as a new ``H x W x 3`` uint8 RGB array."""
        if not 0 <= index < len(self):
            raise IndexError(f"{self.name}: frame {index} out of range for {len(self)} frames")
        return self.source.read(index)

    def iter_frames(self, start: int = 0) -> Iterator[tuple[int, np.ndarray]]:
        """``(index, frame)`` from ``start`` to the end, decoding each frame once."""
        if not 0 <= start <= len(self):
            raise IndexError(f"{self.name}: start {start} out of range for {len(self)} frames")
        frames = self.source.iter_from(start)
        try:
            for index, frame in frames:
                if index >= len(self):
                    break
                yield index, frame
        finally:
            # Release a video decoder now rather than whenever the generator is collected.
            close = getattr(frames, "close", None)
            if close is not None:
                close()


# --------------------------------------------------------------------------- box files


def _nan_boxes(n: int) -> np.ndarray:
    return np.full((n, 4), np.nan, dtype=np.float64)


def _shift(token: str, delta: int) -> float:
    """``float(token) + delta`` computed in decimal, so 1-based <-> 0-based is lossless."""
    with decimal.localcontext() as ctx:
        ctx.prec = _DECIMAL_PREC
        return float(decimal.Decimal(token) + delta)


def _shift_text(value: float, delta: int) -> str:
    with decimal.localcontext() as ctx:
        ctx.prec = _DECIMAL_PREC
        return format(decimal.Decimal(repr(value)) + delta, "f")


def _parse_row(tokens: list[str], *, one_based: bool, allow_polygon: bool) -> np.ndarray:
    if all(t.lower() == "nan" for t in tokens):
        return np.full(4, np.nan)
    if len(tokens) == 4:
        if one_based:
            x, y = _shift(tokens[0], -1), _shift(tokens[1], -1)
        else:
            x, y = float(tokens[0]), float(tokens[1])
        row = np.array([x, y, float(tokens[2]), float(tokens[3])])
    elif len(tokens) == 8 and allow_polygon:
        corners = np.array([float(t) for t in tokens]).reshape(4, 2)
        if one_based:
            corners -= 1.0
        # Direct min/max rather than via a centre form: keeps integer corners exact.
        lo, hi = corners.min(axis=0), corners.max(axis=0)
        row = np.array([lo[0], lo[1], hi[0] - lo[0], hi[1] - lo[1]])
    else:
        wanted = "4 (x,y,w,h) or 8 (polygon)" if allow_polygon else "4 (x,y,w,h)"
        raise ValueError(f"expected {wanted} values, got {len(tokens)}")
    if np.isnan(row).any():
        return np.full(4, np.nan)
    if not np.isfinite(row).all():
        raise ValueError("infinite value")
    return row


def read_boxes(path: Path | str, *, one_based: bool, allow_polygon: bool = False) -> np.ndarray:
    """Read a box file (one box per line) as ``(N, 4)`` 0-based ``xywh``; see the module doc."""
    path = Path(path)
    try:
        text = path.read_bytes().decode("utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise SequenceError(f"{path}: cannot read boxes ({exc})") from exc
    lines = text.splitlines()
    while lines and not lines[-1].strip():
        lines.pop()
    rows = np.empty((len(lines), 4), dtype=np.float64)
    for number, line in enumerate(lines, start=1):
        stripped = line.strip()
        try:
            if not stripped:
                raise ValueError("empty line")
            tokens = _SPLIT.split(stripped)
            rows[number - 1] = _parse_row(tokens, one_based=one_based, allow_polygon=allow_polygon)
        except (ValueError, ArithmeticError) as exc:
            raise SequenceError(f"{path}:{number}: {exc}: {line!r}") from exc
    return rows


def read_otb_boxes(path: Path | str) -> np.ndarray:
    """An OTB ``groundtruth_rect.txt`` (1-based ``x,y,w,h``) as 0-based ``(N, 4)`` xywh."""
    return read_boxes(path, one_based=True)


def write_otb_boxes(path: Path | str, boxes_xywh: np.ndarray) -> None:
    """Write 0-based ``xywh`` boxes in OTB format (1-based, comma separated).

    Values are written as the shortest repr of each float, with 1 added to ``x`` and ``y``
    in decimal arithmetic, so :func:`read_otb_boxes` gives back the very same floats.
    Rows with a NaN are written as ``nan,nan,nan,nan``.
    """
    boxes = np.asarray(boxes_xywh, dtype=np.float64)
    if boxes.ndim == 1:
        boxes = boxes.reshape(1, -1)
    if boxes.ndim != 2 or boxes.shape[1] != 4:
        raise ValueError(f"expected (N, 4) boxes, got shape {boxes.shape}")
    lines = []
    for row in boxes:
        if np.isnan(row).any():
            lines.append("nan,nan,nan,nan")
            continue
        if not np.isfinite(row).all():
            raise ValueError(f"cannot write an infinite box: {row}")
        x, y, w, h = (float(v) for v in row)
        lines.append(f"{_shift_text(x, 1)},{_shift_text(y, 1)},{w!r},{h!r}")
    Path(path).write_text("".join(line + "\n" for line in lines), encoding="ascii")


# --------------------------------------------------------------------------- layouts


class Layout(enum.Enum):
    """How a sequence is stored (UAV123 is stored like OTB and reads as ``OTB``)."""

    OTB = "otb"
    TC128 = "tc128"
    VOT = "vot"
    GOT10K = "got10k"
    LASOT = "lasot"
    IMAGES = "images"  # an image folder without ground truth
    VIDEO = "video"


@dataclass(frozen=True, slots=True)
class _Plan:
    """How to read one sequence folder: its layout, frames and box file(s)."""

    layout: Layout
    images: tuple[Path, ...]
    targets: tuple[tuple[str, Path | None], ...]  # (sequence name, box file or None)

    @property
    def one_based(self) -> bool:
        return self.layout in (Layout.OTB, Layout.TC128, Layout.LASOT)


def _natural_key(path: Path) -> tuple[tuple[int, int | str], ...]:
    parts = _DIGITS.split(path.name)
    return tuple((1, int(p)) if p.isdigit() else (0, p.lower()) for p in parts) + ((0, path.name),)


def list_images(folder: Path | str) -> tuple[Path, ...]:
    """Image files directly in ``folder``, in natural name order (empty if not a folder)."""
    folder = Path(folder)
    if not folder.is_dir():
        return ()
    # os.scandir knows file types without a stat per entry: folders hold thousands of frames.
    with os.scandir(folder) as entries:
        images = [
            Path(entry.path)
            for entry in entries
            if not entry.name.startswith(".")
            and os.path.splitext(entry.name)[1].lower() in IMAGE_SUFFIXES
            and entry.is_file()
        ]
    return tuple(sorted(images, key=_natural_key))


def _vot_image_dir(folder: Path) -> Path:
    """VOT's ``sequence`` file names the colour channel pattern; else ``color/``, else here."""
    meta = folder / "sequence"
    if meta.is_file():
        for line in meta.read_text(encoding="utf-8", errors="replace").splitlines():
            key, _, value = line.partition("=")
            if key.strip() == "channels.color" and value.strip():
                candidate = (folder / value.strip()).parent
                if candidate.is_dir():
                    return candidate
    color = folder / "color"
    return color if color.is_dir() else folder


def _has_any(folder: Path, names: tuple[str, ...]) -> bool:
    return any((folder / n).is_file() for n in names)


def _plan(folder: Path) -> _Plan | None:
    """Detect a folder's layout (see the module doc); None when it holds no frames."""
    name = folder.name
    img = folder / "img"
    vot_gt = folder / "groundtruth.txt"
    if (folder / "color").is_dir() or (folder / "sequence").is_file():
        images = list_images(_vot_image_dir(folder))
        gt = vot_gt if vot_gt.is_file() else None
        return _Plan(Layout.VOT, images, ((name, gt),)) if images else None
    in_img = img.is_dir()
    images = list_images(img if in_img else folder)
    if not images:
        return None
    numbered = sorted(
        (int(m.group(1)), p)
        for p in folder.iterdir()
        if (m := _NUMBERED_OTB.match(p.name)) and p.is_file()
    )
    if numbered:
        return _Plan(Layout.OTB, images, tuple((f"{name}.{k}", p) for k, p in numbered))
    otb_gt = folder / "groundtruth_rect.txt"
    if otb_gt.is_file():
        return _Plan(Layout.OTB, images, ((name, otb_gt),))
    if in_img and vot_gt.is_file() and _has_any(folder, _LASOT_MARKERS):
        return _Plan(Layout.LASOT, images, ((name, vot_gt),))
    if (
        not in_img
        and vot_gt.is_file()
        and (_GOT10K_NAME.match(name) or _has_any(folder, _GOT10K_MARKERS))
    ):
        return _Plan(Layout.GOT10K, images, ((name, vot_gt),))
    if in_img:
        tc_gt = folder / f"{name}_gt.txt"
        if not tc_gt.is_file():
            others = sorted(folder.glob("*_gt.txt"))
            tc_gt = others[0] if len(others) == 1 else tc_gt
        for candidate in (vot_gt, tc_gt):
            if candidate.is_file():
                return _Plan(Layout.TC128, images, ((name, candidate),))
    elif vot_gt.is_file():
        return _Plan(Layout.VOT, images, ((name, vot_gt),))
    return _Plan(Layout.IMAGES, images, ((name, None),))


def detect_layout(path: Path | str) -> Layout | None:
    """The layout of a sequence folder or video file; None when it is not a sequence."""
    path = Path(path)
    if path.is_file():
        return Layout.VIDEO if path.suffix.lower() in VIDEO_SUFFIXES else None
    if not path.is_dir():
        return None
    plan = _plan(path)
    return plan.layout if plan else None


def _fit(boxes: np.ndarray, n_images: int, where: Path) -> np.ndarray:
    if len(boxes) == 0:
        raise SequenceError(f"{where}: no boxes")
    if len(boxes) < n_images:
        logger.info(
            "%s: %d boxes for %d images; using the annotated prefix", where, len(boxes), n_images
        )
    elif len(boxes) > n_images:
        logger.warning(
            "%s: %d boxes for %d images; extra boxes dropped", where, len(boxes), n_images
        )
        boxes = boxes[:n_images]
    return boxes


def load_video(
    path: Path | str, groundtruth: np.ndarray | None = None, name: str | None = None
) -> Sequence:
    """A video file as one sequence (named after the file's stem).

    Given ground truth is cut to the frame count, or padded with NaN rows when shorter (a
    video is tracked to its end, unlike OTB's annotated prefix).
    """
    path = Path(path)
    if not path.is_file():
        raise SequenceError(f"{path}: no such video file")
    source = VideoFrames(path)
    n = len(source)
    gt = _nan_boxes(n)
    if groundtruth is not None:
        given = np.asarray(groundtruth, dtype=np.float64).reshape(-1, 4)[:n]
        gt[: len(given)] = given
    return Sequence(name or path.stem, gt, source)


def load_sequences(path: Path | str) -> list[Sequence]:
    """The sequence(s) stored in a sequence folder (any layout above) or a video file.

    A folder gives several sequences for a multi-target OTB sequence, else one.
    Raises :class:`SequenceError` when ``path`` is not a sequence or is malformed.
    """
    path = Path(path)
    if path.is_file():
        if path.suffix.lower() not in VIDEO_SUFFIXES:
            raise SequenceError(f"{path}: not a video file (known: {sorted(VIDEO_SUFFIXES)})")
        return [load_video(path)]
    if not path.is_dir():
        raise SequenceError(f"{path}: no such file or folder")
    plan = _plan(path)
    if plan is None:
        raise SequenceError(
            f"{path}: not a sequence folder (no images in img/, color/ or the folder itself)"
        )
    return _load_plan(path, plan)


def read_flags(path: Path, n: int) -> np.ndarray:
    """A per-frame integer label file (GOT-10k ``*.label``, LaSOT ``full_occlusion.txt``) as
    ``(n,)`` int64: values split on commas and whitespace, one per frame. A shorter file is
    padded with 0 and a longer one cut, with a warning."""
    try:
        text = path.read_bytes().decode("utf-8-sig").strip()
        values = np.array([int(float(t)) for t in _SPLIT.split(text) if t], dtype=np.int64)
    except (OSError, UnicodeDecodeError, ValueError, OverflowError) as exc:
        raise SequenceError(f"{path}: cannot read per-frame labels ({exc})") from exc
    if len(values) != n:
        logger.warning("%s: %d labels for %d frames", path, len(values), n)
        values = np.concatenate([values, np.zeros(max(0, n - len(values)), np.int64)])[:n]
    return values


def _absent(folder: Path, layout: Layout, n: int) -> np.ndarray:
    """``(n,)`` bool: frames whose target the layout's label files mark as not visible."""
    absent = np.zeros(n, dtype=bool)
    if layout is Layout.GOT10K:
        flagged = {"absence.label": 1, "cover.label": 0}
    elif layout is Layout.LASOT:
        flagged = {"full_occlusion.txt": 1, "out_of_view.txt": 1}
    else:
        return absent
    for file_name, value in flagged.items():
        path = folder / file_name
        if path.is_file():
            absent |= read_flags(path, n) == value
    return absent


def _load_boxes(path: Path, plan: _Plan, box_file: Path) -> np.ndarray:
    n_images = len(plan.images)
    polygons = plan.layout is Layout.VOT
    boxes = read_boxes(box_file, one_based=plan.one_based, allow_polygon=polygons)
    if plan.layout is Layout.GOT10K:
        # Every image is a frame: the test split gives the first box only.
        if len(boxes) == 0:
            raise SequenceError(f"{box_file}: no boxes")
        padded = _nan_boxes(n_images)
        padded[: min(len(boxes), n_images)] = boxes[:n_images]
        boxes = padded
    else:
        boxes = _fit(boxes, n_images, box_file)
    boxes[_absent(path, plan.layout, len(boxes))] = np.nan
    return boxes


def _load_plan(path: Path, plan: _Plan) -> list[Sequence]:
    source = ImageFolderFrames(plan.images)
    sequences = []
    for name, box_file in plan.targets:
        if box_file is None:
            boxes = _nan_boxes(len(plan.images))
        else:
            boxes = _load_boxes(path, plan, box_file)
        sequences.append(Sequence(name, boxes, source))
    logger.debug("%s: %s layout, %d sequence(s)", path, plan.layout.value, len(sequences))
    return sequences


def find_sequences(root: Path | str, max_depth: int = 3) -> list[Sequence]:
    """All sequences under a dataset root: its sequence folders and video files, by name.

    Folders that are not sequences themselves (no images) are searched in turn, down to
    ``max_depth`` levels below ``root``, so nested layouts are found too: GOT-10k's split
    folders (``root/val/GOT-10k_Val_000001``), LaSOT's class folders
    (``root/airplane/airplane-1``). A sequence folder is never searched inside. Each level
    is in name order; hidden entries are skipped; a folder that is a sequence but malformed
    raises, rather than silently shrinking the dataset.
    """
    root = Path(root)
    if not root.is_dir():
        raise SequenceError(f"{root}: not a folder")
    return _find(root, max_depth)


def _find(folder: Path, depth: int) -> list[Sequence]:
    sequences: list[Sequence] = []
    for child in sorted(folder.iterdir(), key=lambda p: p.name):
        if child.name.startswith("."):
            continue
        if child.is_dir():
            plan = _plan(child)
            if plan is not None:
                sequences.extend(_load_plan(child, plan))
            elif depth > 1:
                sequences.extend(_find(child, depth - 1))
            else:
                logger.debug("%s: not a sequence, skipped", child)
        elif child.suffix.lower() in VIDEO_SUFFIXES:
            sequences.append(load_video(child))
    return sequences
