"""Videos in and frames out: streamed uploads, validation, image-zip unpacking, JPEG frames.

Uploads are parsed from ``request.stream()`` with python-multipart's streaming parser and
written straight to ``DATA/tmp`` (flat memory whatever the size), stopping with 413 the
moment the file passes the limit. A video is then validated by opening it with the core's
reader (:func:`tracker_core.datasets.load_video`), which decodes every frame once with PyAV
to count them exactly: what is accepted is exactly what the tracker can read. A zip of
images is unpacked under server-made names after checks against zip bombs and hostile
names, and every image is decoded once.
"""

from __future__ import annotations

import logging
import os
import re
import shutil
import stat
import threading
import warnings
import zipfile
from collections import OrderedDict
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO, Literal

import av
import cv2
import numpy as np
from python_multipart import MultipartParser
from python_multipart.exceptions import FormParserError
from python_multipart.multipart import parse_options_header
from starlette.requests import ClientDisconnect, Request

from app.db import VideoRecord
from app.errors import ApiError
from app.groundtruth import format_of as gt_format_of
from app.settings import Settings
from app.storage import DataDir
from tracker_core.datasets import (
    IMAGE_SUFFIXES,
    VIDEO_SUFFIXES,
    Sequence,
    SequenceError,
    load_sequences,
    load_video,
    read_image,
)

log = logging.getLogger(__name__)

#: Room for the multipart framing around the file when checking Content-Length up front.
_FRAMING_BYTES = 64 * 1024
_FIELD_BYTES = 1024  # text fields (the display name) are short
_TEXT_FIELDS = frozenset({"name"})
GT_FIELD = "groundtruth"  # an optional second file: the video's annotations
GT_BYTES = 16 * 1024 * 1024
_DIGITS = re.compile(r"(\d+)")
_CONTROL = re.compile(r"[\x00-\x1f\x7f]")


# --------------------------------------------------------------------------- upload stream


@dataclass
class Upload:
    """What a multipart upload carried: the file (already on disk) and its fields."""

    path: Path
    filename: str  # as the client named it: only for display and the suffix
    size: int
    name: str | None  # the optional "name" field
    groundtruth: tuple[str, bytes] | None = None  # the optional "groundtruth" file: name, bytes


class _Receiver:
    """python-multipart callbacks that route the ``file`` part to disk."""

    def __init__(self, path: Path, limit: int) -> None:
        self.path = path
        self.limit = limit
        self.size = 0
        self.filename: str | None = None
        self.fields: dict[str, bytearray] = {}
        self._fh: BinaryIO | None = None
        self._header_field = bytearray()
        self._header_value = bytearray()
        self._headers: dict[str, str] = {}
        self._target: Literal["file", "field", "skip"] = "skip"
        self._field: bytearray | None = None
        self._field_limit = _FIELD_BYTES
        self.gt_filename: str | None = None

    def callbacks(self) -> dict[str, Callable[..., None]]:
        return {
            "on_part_begin": self._part_begin,
            "on_header_field": lambda d, s, e: self._header_field.extend(d[s:e]),
            "on_header_value": lambda d, s, e: self._header_value.extend(d[s:e]),
            "on_header_end": self._header_end,
            "on_headers_finished": self._headers_finished,
            "on_part_data": self._part_data,
            "on_part_end": self._part_end,
        }

    def _part_begin(self) -> None:
        self._headers = {}
        self._target = "skip"

    def _header_end(self) -> None:
        key = self._header_field.decode("latin-1").strip().lower()
        # latin-1 keeps the raw bytes; names are decoded (as UTF-8, what browsers send) below.
        self._headers[key] = self._header_value.decode("latin-1").strip()
        self._header_field.clear()
        self._header_value.clear()

    def _headers_finished(self) -> None:
        disposition = self._headers.get("content-disposition", "")
        _, options = parse_options_header(disposition)
        field_name = options.get(b"name", b"").decode("utf-8", "replace")
        filename = options.get(b"filename")
        if field_name == "file":
            if self._fh is not None:
                raise ApiError(422, "send exactly one file per upload (field 'file')")
            self.filename = filename.decode("utf-8", "replace") if filename else "upload"
            self._fh = self.path.open("wb")
            self._target = "file"
        elif field_name in _TEXT_FIELDS and filename is None and field_name not in self.fields:
            self._field = self.fields[field_name] = bytearray()
            self._field_limit = _FIELD_BYTES
            self._target = "field"  # anything else is skipped unread: nothing to pile up
        elif field_name == GT_FIELD and field_name not in self.fields:
            self.gt_filename = filename.decode("utf-8", "replace") if filename else "groundtruth"
            self._field = self.fields[field_name] = bytearray()
            self._field_limit = GT_BYTES
            self._target = "field"

    def _part_data(self, data: bytes, start: int, end: int) -> None:
        if self._target == "file":
            self.size += end - start
            if self.size > self.limit:
                raise ApiError(413, f"file larger than the upload limit of {self.limit} bytes")
            assert self._fh is not None
            self._fh.write(data[start:end])
        elif self._target == "field" and self._field is not None:
            if len(self._field) + end - start > self._field_limit:
                status = 413 if self._field_limit == GT_BYTES else 422
                raise ApiError(status, f"form fields are limited to {self._field_limit} bytes")
            self._field.extend(data[start:end])

    def _part_end(self) -> None:
        if self._target == "file" and self._fh is not None:
            self._fh.close()
        self._target = "skip"

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()


async def receive_upload(request: Request, dest: Path, limit: int) -> Upload:
    """Stream a ``multipart/form-data`` body's ``file`` field to ``dest``.

    Raises :class:`ApiError` 415 (not multipart), 413 (over ``limit``: the partial file is
    deleted), 422 (no file, malformed body). The caller owns ``dest`` afterwards.
    """
    ctype, options = parse_options_header(request.headers.get("content-type", ""))
    boundary = options.get(b"boundary")
    if ctype != b"multipart/form-data" or not boundary:
        raise ApiError(415, "upload as multipart/form-data with the file in field 'file'")
    declared = request.headers.get("content-length")
    if declared and declared.isdigit() and int(declared) > limit + _FRAMING_BYTES:
        raise ApiError(413, f"upload of {declared} bytes exceeds the limit of {limit} bytes")
    receiver = _Receiver(dest, limit)
    try:
        parser = MultipartParser(boundary, receiver.callbacks())  # type: ignore[arg-type]
        async for chunk in request.stream():
            parser.write(chunk)
        parser.finalize()
        if receiver.filename is None:
            raise ApiError(422, "no file in the upload (send it in field 'file')")
    except FormParserError as exc:
        receiver.close()
        dest.unlink(missing_ok=True)
        raise ApiError(422, f"malformed multipart body: {exc}") from None
    except ClientDisconnect:
        receiver.close()
        dest.unlink(missing_ok=True)
        raise ApiError(400, "the client went away during the upload") from None
    except BaseException:
        receiver.close()
        dest.unlink(missing_ok=True)
        raise
    receiver.close()
    name = receiver.fields.get("name")
    gt = receiver.fields.get(GT_FIELD)
    return Upload(
        dest,
        receiver.filename,
        receiver.size,
        name.decode("utf-8", "replace") if name else None,
        None if gt is None else (receiver.gt_filename or "groundtruth", bytes(gt)),
    )


def display_name(text: str | None, fallback: str) -> str:
    """A name safe to show: the last path part, no control characters, at most 120 chars."""
    text = (text or "").replace("\\", "/").rsplit("/", 1)[-1]
    text = _CONTROL.sub("", text).strip()[:120]
    return text or fallback


# --------------------------------------------------------------------------- validation


@dataclass(frozen=True)
class Media:
    """A validated video or image sequence, moved to its final place."""

    kind: Literal["video", "images"]
    filename: str  # relative to the video folder
    sequence: Sequence
    fps: float | None
    rotation: int
    size_bytes: int


def _check_pixels(width: int, height: int, limit: int, what: str) -> None:
    if width * height > limit:
        raise ApiError(413, f"{what} is {width}x{height}: more than {limit} pixels per frame")


def _probe_video(path: Path, settings: Settings) -> None:
    """The cheap checks (headers only): 422 when PyAV cannot open it as a video, 413 for
    giant frames."""
    try:
        with av.open(str(path), mode="r") as container:
            if not container.streams.video:
                raise ApiError(422, "not a video: the file has no video stream")
            stream = container.streams.video[0]
            _check_pixels(stream.width, stream.height, settings.max_frame_pixels, "the video")
    except (av.FFmpegError, OSError, UnicodeDecodeError) as exc:
        reason = getattr(exc, "strerror", None) or type(exc).__name__
        raise ApiError(422, f"not a readable video or zip of images ({reason})") from None


def open_video_checked(path: Path, settings: Settings) -> Sequence:
    """The video as a sequence; 422 when PyAV cannot decode it, 413 for giant frames."""
    _probe_video(path, settings)
    try:
        seq = load_video(path, name="upload")
        _ = seq.width  # decodes frame 0 (kept by the reader for the first frame request)
    except (SequenceError, IndexError) as exc:
        # The core names the file; the client should not learn where it lives.
        detail = str(exc).replace(str(path), "the video")
        raise ApiError(422, f"the video cannot be decoded: {detail}") from None
    return seq


@dataclass(frozen=True)
class Pending:
    """An upload in its video folder that passed the cheap checks, not yet decoded."""

    kind: Literal["video", "images"]
    source: Path  # the uploaded file: ``source<.ext>`` (a video) or ``upload.zip``
    filename: str  # the library item's file, relative to the folder (``frames`` for zips)
    size_bytes: int


ZIP_NAME = "upload.zip"


def precheck_upload(upload: Upload, folder: Path, settings: Settings) -> Pending:
    """Move an uploaded file into ``folder`` (created here) after the checks that need no
    decoding: empty files, zip names/types/sizes/ratios (before any decompression), a
    video's container and stream headers. Milliseconds, whatever the size. On any error
    ``folder`` is removed and :class:`ApiError` raised; the upload file is consumed."""
    folder.mkdir(parents=True)
    try:
        if upload.size == 0:
            raise ApiError(422, "the uploaded file is empty")
        if zipfile.is_zipfile(upload.path):
            try:
                with zipfile.ZipFile(upload.path) as zf:
                    _image_entries(zf, settings)
            except (zipfile.BadZipFile, zipfile.LargeZipFile, NotImplementedError) as exc:
                raise ApiError(422, f"corrupt zip: {exc}") from None
            dest = folder / ZIP_NAME
            os.replace(upload.path, dest)
            return Pending("images", dest, "frames", upload.size)
        suffix = Path(upload.filename).suffix.lower()
        filename = "source" + (suffix if suffix in VIDEO_SUFFIXES else "")
        final = folder / filename
        os.replace(upload.path, final)
        _probe_video(final, settings)
        return Pending("video", final, filename, upload.size)
    except BaseException:
        shutil.rmtree(folder, ignore_errors=True)
        raise
    finally:
        upload.path.unlink(missing_ok=True)


def process_pending(
    pending: Pending,
    folder: Path,
    settings: Settings,
    progress: Callable[[float], None] | None = None,
) -> Media:
    """The slow part: decode every frame once (a video: counts and timestamps; a zip: the
    images unpacked under server-made names and each decoded). Raises :class:`ApiError`;
    the caller removes the folder on failure. ``progress(0..1)`` for zips."""
    if pending.kind == "images":
        frames = folder / pending.filename
        shutil.rmtree(frames, ignore_errors=True)  # a resumed job starts over
        _unpack_images(pending.source, frames, settings, progress)
        seq = load_sequences(frames)[0]
        pending.source.unlink(missing_ok=True)
        return Media("images", pending.filename, seq, None, 0, _folder_bytes(frames))
    seq = open_video_checked(pending.source, settings)
    source = seq.source
    fps = getattr(source, "fps", None)
    rotation = int(getattr(source, "rotation", 0))
    return Media("video", pending.filename, seq, fps, rotation, pending.source.stat().st_size)


def validate_upload(upload: Upload, folder: Path, settings: Settings) -> Media:
    """Turn an uploaded file into a library item in ``folder`` (created here), all at once.

    On any error ``folder`` is removed again and :class:`ApiError` raised; the upload file
    is always consumed.
    """
    pending = precheck_upload(upload, folder, settings)
    try:
        return process_pending(pending, folder, settings)
    except BaseException:
        shutil.rmtree(folder, ignore_errors=True)
        raise


def read_fraction(path: Path) -> float | None:
    """How far this process has read into ``path`` (0..1), from the offset of a file
    descriptor open on it (Linux ``/proc/self/fdinfo``); None when it cannot tell. The
    decoder reads a video front to back while indexing: its progress."""
    try:
        size = path.stat().st_size
        target = str(path.resolve())
        for fd in os.listdir("/proc/self/fd"):
            try:
                if os.readlink(f"/proc/self/fd/{fd}") != target:
                    continue
                with open(f"/proc/self/fdinfo/{fd}") as fh:
                    pos = int(fh.readline().split()[1])
                return min(1.0, pos / size) if size else None
            except (OSError, ValueError, IndexError):
                continue
    except OSError:
        return None
    return None


def _folder_bytes(folder: Path) -> int:
    return sum(p.stat().st_size for p in folder.iterdir())


def _natural_key(name: str) -> tuple[tuple[int, int | str], ...]:
    return tuple((1, int(p)) if p.isdigit() else (0, p.lower()) for p in _DIGITS.split(name))


def _unsafe_name(name: str) -> bool:
    """Absolute, drive-lettered, backslashed, NUL-carrying or ``..``-climbing names."""
    if not name or "\x00" in name or "\\" in name or name.startswith("/"):
        return True
    if re.match(r"^[A-Za-z]:", name):
        return True
    return any(part == ".." for part in name.split("/"))


def _image_entries(zf: zipfile.ZipFile, settings: Settings) -> list[zipfile.ZipInfo]:
    """The zip's image members in natural name order, after every check that needs no
    decompression (names, types, counts, declared sizes, compression ratio)."""
    images: list[zipfile.ZipInfo] = []
    total = packed = 0
    for info in zf.infolist():
        if _unsafe_name(info.filename):
            raise ApiError(422, f"zip member {info.filename!r} has an unsafe path")
        mode = info.external_attr >> 16
        if stat.S_ISLNK(mode):
            raise ApiError(422, f"zip member {info.filename!r} is a symbolic link")
        if info.flag_bits & 0x1:
            raise ApiError(422, f"zip member {info.filename!r} is encrypted")
        if info.is_dir():
            continue
        base = info.filename.rsplit("/", 1)[-1]
        if base.startswith(".") or info.filename.startswith("__MACOSX/"):
            continue  # Finder and editor droppings
        if Path(base).suffix.lower() not in IMAGE_SUFFIXES:
            if gt_format_of(base) is not None:
                continue  # ground truth travelling with the frames (zip_groundtruth)
            raise ApiError(422, f"zip member {info.filename!r} is not an image")
        images.append(info)
        if len(images) > settings.max_zip_files:
            raise ApiError(413, f"the zip holds more than {settings.max_zip_files} images")
        total += info.file_size
        packed += info.compress_size
    if not images:
        raise ApiError(422, "the zip holds no images")
    if total > settings.max_zip_uncompressed_bytes:
        raise ApiError(
            413, f"the zip unpacks to {total} bytes, over {settings.max_zip_uncompressed_bytes}"
        )
    if total > 1024 * 1024 and total > settings.max_zip_ratio * max(packed, 1):
        raise ApiError(
            413, f"the zip's compression ratio {total / max(packed, 1):.0f}:1 looks like a zip bomb"
        )
    return sorted(images, key=lambda i: _natural_key(i.filename))


def zip_groundtruth(zip_path: Path) -> tuple[str, bytes] | None:
    """A ground-truth member of an image zip (``groundtruth_rect.txt``, ``groundtruth.txt``,
    a ``.csv`` or ``.json``): its name and bytes; 422 when there are several."""
    with zipfile.ZipFile(zip_path) as zf:
        found = [
            i
            for i in zf.infolist()
            if not i.is_dir()
            and not i.filename.startswith("__MACOSX/")
            and not i.filename.rsplit("/", 1)[-1].startswith(".")
            and gt_format_of(i.filename) is not None
        ]
        if not found:
            return None
        if len(found) > 1:
            names = ", ".join(repr(i.filename) for i in found)
            raise ApiError(422, f"the zip holds several ground truth files: {names}")
        info = found[0]
        if info.file_size > GT_BYTES:
            raise ApiError(413, f"{info.filename!r} is over {GT_BYTES} bytes")
        with zf.open(info) as src:
            data = src.read(GT_BYTES + 1)
        if len(data) > GT_BYTES:
            raise ApiError(413, f"{info.filename!r} is over {GT_BYTES} bytes")
        return info.filename, data


def _copy_limited(zf: zipfile.ZipFile, info: zipfile.ZipInfo, dest: Path, budget: int) -> int:
    """Extract one member, trusting no declared size: stop past ``budget`` bytes."""
    written = 0
    with zf.open(info) as src, dest.open("wb") as out:
        while chunk := src.read(1024 * 1024):
            written += len(chunk)
            if written > budget or written > info.file_size:
                raise ApiError(413, f"zip member {info.filename!r} unpacks past its size")
            out.write(chunk)
    return written


def _image_size(path: Path, limit: int, label: str) -> tuple[int, int]:
    """Width and height from the image header, before anything decodes the pixels."""
    from PIL import Image  # a dependency of matplotlib; reads headers only

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            with Image.open(path) as image:
                width, height = image.size
    except Image.DecompressionBombError:
        raise ApiError(413, f"zip member {label!r}: image too large") from None
    except (OSError, ValueError, SyntaxError):
        raise ApiError(422, f"zip member {label!r} is not a readable image") from None
    _check_pixels(width, height, limit, "an image")
    return width, height


def _unpack_images(
    zip_path: Path,
    dest: Path,
    settings: Settings,
    progress: Callable[[float], None] | None = None,
) -> None:
    dest.mkdir()
    try:
        with zipfile.ZipFile(zip_path) as zf:
            entries = _image_entries(zf, settings)
            budget = settings.max_zip_uncompressed_bytes
            size: tuple[int, int] | None = None
            for i, info in enumerate(entries):
                original = info.filename
                target = dest / f"{i:06d}{Path(original).suffix.lower()}"
                budget -= _copy_limited(zf, info, target, budget)
                this = _image_size(target, settings.max_frame_pixels, original)
                if size is None:
                    size = this
                elif this != size:
                    raise ApiError(
                        422,
                        f"{original!r} is {this[0]}x{this[1]}, the first image {size[0]}x"
                        f"{size[1]}: all frames need one size",
                    )
                try:
                    read_image(target)
                except SequenceError:
                    detail = f"zip member {original!r} is not a readable image"
                    raise ApiError(422, detail) from None
                if progress is not None:
                    progress((i + 1) / len(entries))
    except (zipfile.BadZipFile, zipfile.LargeZipFile, NotImplementedError, EOFError) as exc:
        raise ApiError(422, f"corrupt zip: {exc}") from None
    except RuntimeError as exc:  # zipfile: bad password / unsupported features
        raise ApiError(422, f"unreadable zip: {exc}") from None


# --------------------------------------------------------------------------- sequences


def open_sequence(data: DataDir, video: VideoRecord) -> Sequence:
    """A library item as the core's :class:`Sequence` (each call opens its own decoder)."""
    path = data.video_dir(video.id) / video.filename
    if video.kind == "images":
        return load_sequences(path)[0]
    return load_video(path, name=video.id)


def encode_jpeg(frame: np.ndarray, quality: int) -> bytes:
    ok, buf = cv2.imencode(
        ".jpg", cv2.cvtColor(frame, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality]
    )
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes()


class FrameServer:
    """JPEG frames for the browser: an LRU of open decoders and an LRU of encoded frames.

    A frame is decoded and encoded once. While a client steps or plays forward, the next
    ``frame_readahead`` frames are read in the background: the decoder is already there
    (reading ``i, i + 1, ...`` never seeks), so playback is served from memory; random jumps
    read ahead nothing. Thread-safe: routes call it from the thread pool.
    """

    def __init__(self, data: DataDir, settings: Settings) -> None:
        self._data = data
        self._quality = settings.jpeg_quality
        self._max_bytes = settings.frame_cache_bytes
        self._max_sources = settings.open_videos
        self._readahead = settings.frame_readahead
        self._lock = threading.Lock()
        self._sources: OrderedDict[str, Sequence] = OrderedDict()
        self._opening: dict[str, threading.Lock] = {}
        self._jpegs: OrderedDict[tuple[str, int], bytes] = OrderedDict()
        self._bytes = 0
        self._pending: set[tuple[str, int]] = set()
        self._last: dict[str, int] = {}  # the last frame asked for, per video
        self._prefetcher: ThreadPoolExecutor | None = None

    def jpeg(self, video: VideoRecord, index: int) -> bytes:
        key = (video.id, index)
        with self._lock:
            last = self._last.get(video.id)
            self._last[video.id] = index
            forward = last is not None and 0 < index - last <= 2  # stepping or playing
            hit = self._jpegs.get(key)
            if hit is not None:
                self._jpegs.move_to_end(key)
        if hit is not None:
            seq_open = self._sources.get(video.id)
            if forward and seq_open is not None:
                self._read_ahead(video, seq_open, index + 1)
            return hit
        seq = self._sequence(video)
        data = encode_jpeg(seq.frame(index), self._quality)
        self._keep(key, data, seq)
        if forward:
            self._read_ahead(video, seq, index + 1)
        return data

    def _keep(self, key: tuple[str, int], data: bytes, seq: Sequence) -> None:
        with self._lock:
            if self._sources.get(key[0]) is not seq:
                return  # the video was forgotten (deleted) meanwhile
            if key not in self._jpegs:
                self._jpegs[key] = data
                self._bytes += len(data)
            while self._bytes > self._max_bytes and self._jpegs:
                _, old = self._jpegs.popitem(last=False)
                self._bytes -= len(old)

    def _read_ahead(self, video: VideoRecord, seq: Sequence, start: int) -> None:
        end = min(video.frames, start + self._readahead)
        with self._lock:
            todo = [
                i
                for i in range(start, end)
                if (video.id, i) not in self._jpegs and (video.id, i) not in self._pending
            ]
            if not todo:
                return
            self._pending.update((video.id, i) for i in todo)
            if self._prefetcher is None:
                self._prefetcher = ThreadPoolExecutor(1, thread_name_prefix="timr-frames")
            self._prefetcher.submit(self._fill, video.id, seq, todo)

    def _fill(self, video_id: str, seq: Sequence, todo: list[int]) -> None:
        try:
            for i in todo:
                with self._lock:
                    if (video_id, i) in self._jpegs or self._sources.get(video_id) is not seq:
                        continue
                self._keep((video_id, i), encode_jpeg(seq.frame(i), self._quality), seq)
        except Exception:  # a prefetch is a guess: the request itself reports errors
            log.debug("read-ahead of %s stopped", video_id, exc_info=True)
        finally:
            with self._lock:
                self._pending.difference_update((video_id, i) for i in todo)

    def adopt(self, video_id: str, sequence: Sequence) -> None:
        """Keep an already-open sequence (the upload's validation opened it)."""
        with self._lock:
            self._sources[video_id] = sequence
            self._trim_sources()

    def forget(self, video_id: str) -> None:
        with self._lock:
            seq = self._sources.pop(video_id, None)
            self._last.pop(video_id, None)
            for key in [k for k in self._jpegs if k[0] == video_id]:
                self._bytes -= len(self._jpegs.pop(key))
        if seq is not None:
            _close(seq)

    def close(self) -> None:
        with self._lock:
            sources = list(self._sources.values())
            self._sources.clear()
            self._jpegs.clear()
            self._bytes = 0
            prefetcher, self._prefetcher = self._prefetcher, None
        if prefetcher is not None:
            prefetcher.shutdown(wait=True, cancel_futures=True)
        for seq in sources:
            _close(seq)

    def _sequence(self, video: VideoRecord) -> Sequence:
        with self._lock:
            seq = self._sources.get(video.id)
            if seq is not None:
                self._sources.move_to_end(video.id)
                return seq
            opening = self._opening.setdefault(video.id, threading.Lock())
        with opening:  # one indexing pass per video, however many requests wait for it
            with self._lock:
                seq = self._sources.get(video.id)
            if seq is None:
                seq = open_sequence(self._data, video)
                with self._lock:
                    self._sources[video.id] = seq
                    self._trim_sources()
        with self._lock:
            self._opening.pop(video.id, None)
        return seq

    def _trim_sources(self) -> None:
        while len(self._sources) > self._max_sources:
            _, old = self._sources.popitem(last=False)
            _close(old)


def _close(seq: Sequence) -> None:
    close = getattr(seq.source, "close", None)
    if close is not None:
        close()
