"""Server settings: one frozen dataclass, read from the environment by :func:`get_settings`.

Routes take settings through ``Depends(get_settings)``. :func:`app.main.create_app` binds the
settings it was given to that dependency, so several apps in one process (tests) each see
their own; tests may still override it the FastAPI way.
"""

from __future__ import annotations

import ipaddress
import os
import socket
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Annotated

from fastapi import Depends

from tracker_core.params import TrackerParams

MB = 1024 * 1024

#: Hosts a loopback-bound server answers to (the Host header, port stripped). Anything else
#: is a DNS-rebinding attempt: a web page whose own name resolves to 127.0.0.1.
LOOPBACK_NAMES = ("127.0.0.1", "localhost", "::1", "testserver")


def default_data_dir() -> Path:
    """``$TIMR_DATA_DIR``, else ``$XDG_DATA_HOME/timr``, else ``~/.local/share/timr``."""
    if env := os.environ.get("TIMR_DATA_DIR"):
        return Path(env)
    base = os.environ.get("XDG_DATA_HOME") or Path.home() / ".local" / "share"
    return Path(base) / "timr"


def default_static_dir() -> Path:
    """``$TIMR_STATIC_DIR``, else the landing page shipped inside the package (``app/static``,
    in a checkout and in an installed wheel alike, whatever the working directory)."""
    if env := os.environ.get("TIMR_STATIC_DIR"):
        return Path(env)
    return Path(__file__).resolve().parent / "static"


def default_viser_port() -> int:
    """``$TIMR_VISER_PORT``, else 8080: the viser debugger's port (0 turns it off; a busy
    port makes viser take the next free one, reported by ``/api/health``)."""
    value = os.environ.get("TIMR_VISER_PORT", "").strip()
    if not value:
        return 8080
    if not value.isdigit() or int(value) > 65535:
        raise ValueError(f"TIMR_VISER_PORT must be a port number (0 = off), got {value!r}")
    return int(value)


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port free on ``host`` now (the OS picks it; another process may take it before
    it is bound again): the Rerun viewer's extraction, the benchmarks' servers, the tests."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def auto_torch_threads(concurrency: int, cpus: int | None = None) -> int:
    """Intra-op threads per run: the cores left after one for the web server, shared by the
    concurrent runs. On 2 cores with one run that is 1 thread: measured here, a second torch
    thread slowed tracking ~5x once the other core was busy (serving frames, other work)."""
    cpus = cpus or os.cpu_count() or 1
    return max(1, (cpus - 1) // max(1, concurrency))


@dataclass(frozen=True)
class Settings:
    data_dir: Path = field(default_factory=default_data_dir)
    host: str = "127.0.0.1"
    port: int = 8000
    token: str | None = None  # required when host is not loopback
    max_upload_bytes: int = 500 * MB
    max_zip_uncompressed_bytes: int = 2048 * MB
    max_zip_files: int = 20_000
    max_zip_ratio: float = 100.0  # total uncompressed / compressed; images barely compress
    max_frame_pixels: int = 8192 * 8192  # per frame, checked from headers before decoding
    max_videos: int = 1000
    max_concurrent_uploads: int = 4
    concurrency: int = 1  # runs tracked at once (the tracker is CPU heavy)
    torch_threads: int | None = None  # None: leave torch's setting alone
    tracker_params: TrackerParams | None = None  # None: TrackerParams(), the core defaults
    frame_cache_bytes: int = 128 * MB  # LRU of encoded JPEG frames
    open_videos: int = 8  # decoders kept open for the frame endpoint
    frame_readahead: int = 8  # frames decoded ahead after a frame-endpoint miss
    jpeg_quality: int = 90
    seed_demo: bool = True  # put a synthetic demo video in an empty library on first start
    demo_frames: int = 150
    demo_size: tuple[int, int] = (640, 480)
    heartbeat_seconds: float = 15.0  # SSE comment lines that keep idle streams open
    shutdown_grace_seconds: float = 10.0
    static_dir: Path = field(default_factory=default_static_dir)
    allowed_hosts: tuple[str, ...] = LOOPBACK_NAMES
    viser_port: int = field(default_factory=default_viser_port)  # the debugger; 0: off
    session_hours: float = 12.0  # token mode: how long a login (the session cookie) lasts

    def __post_init__(self) -> None:
        if self.concurrency < 1:
            raise ValueError("concurrency must be >= 1")
        if self.max_upload_bytes < 1:
            raise ValueError("max_upload_bytes must be >= 1")
        if self.token is not None and len(self.token) < 8:
            raise ValueError("the API token must be at least 8 characters")
        if not 0 < self.session_hours <= 24 * 366:
            raise ValueError("session_hours must be in (0, 8784]")

    @property
    def public(self) -> bool:
        """Bound to a non-loopback address: every request must carry the token."""
        return not is_loopback(self.host)

    @classmethod
    def from_env(cls) -> Settings:
        """Defaults, overridden by ``TIMR_*`` environment variables."""
        env = os.environ
        kw: dict[str, object] = {}
        if v := env.get("TIMR_HOST"):
            kw["host"] = v
        if v := env.get("TIMR_PORT"):
            kw["port"] = int(v)
        if v := env.get("TIMR_TOKEN"):
            kw["token"] = v
        if v := env.get("TIMR_MAX_UPLOAD_MB"):
            kw["max_upload_bytes"] = int(float(v) * MB)
        if v := env.get("TIMR_CONCURRENCY"):
            kw["concurrency"] = int(v)
        if v := env.get("TIMR_SESSION_HOURS"):
            kw["session_hours"] = float(v)
        return cls(**kw)  # type: ignore[arg-type]


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    """The process's settings (a FastAPI dependency; create_app binds its own)."""
    return Settings.from_env()


SettingsDep = Annotated[Settings, Depends(get_settings)]
