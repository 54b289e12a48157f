"""The viser server of the debugger, started and stopped by the backend's lifespan.

It runs in the backend's process (viser serves its own HTTP + WebSocket from a thread) and
uses the backend's services directly: the store, the frame server, the runs manager, the
data dir. Actions that the API also offers (start a run, correct) call the very functions
the routers call, hopped onto the backend's event loop with
``asyncio.run_coroutine_threadsafe`` (they open event logs that live there).

**Binding and the token.** viser has no authentication of its own: whoever reaches its port
can start runs and see every video. So it binds like the backend only while the backend is
on loopback; with a token (the backend on a public address) it binds 127.0.0.1 anyway and
``/api/health`` reports that loopback URL: reach it on the server itself or through an SSH
tunnel (``ssh -L 8080:127.0.0.1:8080 host``). Left open: viser does not check the
WebSocket's ``Origin``, so a page in the same browser could talk to a loopback debugger
(the same exposure as any local viser or Jupyter without a token).
"""

from __future__ import annotations

import asyncio
import contextlib
import io
import logging
import threading
from collections.abc import Callable
from typing import Any, TypeVar

import viser

from app.debugger.session import Session
from app.deps import Services
from app.settings import is_loopback

log = logging.getLogger(__name__)

T = TypeVar("T")
TICK_SECONDS = 0.4  # live following: how often each tab polls its run's trace


def _url_host(host: str) -> str:
    return f"[{host}]" if ":" in host else host


class Debugger:
    def __init__(self, services: Services, loop: asyncio.AbstractEventLoop) -> None:
        self.services = services
        self.loop = loop
        settings = services.settings
        self.host = settings.host if is_loopback(settings.host) else "127.0.0.1"
        self.backend_url = f"http://{_url_host(settings.host)}:{settings.port}"
        self.sessions: dict[int, Session] = {}
        self._sessions_lock = threading.Lock()
        self.stopping = threading.Event()
        # viser prints a banner with rich: keep it out of the server's stdout.
        with contextlib.redirect_stdout(io.StringIO()):
            self.server = viser.ViserServer(
                host=self.host, port=settings.viser_port, label="TIMR debugger", verbose=False
            )
        self.port = self.server.get_port()
        self.url = f"http://{_url_host(self.host)}:{self.port}/"
        self.server.on_client_connect(self._connect)
        self.server.on_client_disconnect(self._disconnect)
        self._ticker = threading.Thread(target=self._tick, name="timr-debugger", daemon=True)
        self._ticker.start()
        log.info("viser debugger on %s", self.url)

    def _connect(self, client: viser.ClientHandle) -> None:
        session = Session(self, client)  # the debugger is the session's Host
        with self._sessions_lock:
            self.sessions[client.client_id] = session

    def _disconnect(self, client: viser.ClientHandle) -> None:
        with self._sessions_lock:
            session = self.sessions.pop(client.client_id, None)
        if session is not None:
            session.playing = False

    def _tick(self) -> None:
        while not self.stopping.wait(TICK_SECONDS):
            with self._sessions_lock:
                sessions = list(self.sessions.values())
            for session in sessions:
                try:
                    session.tick()
                except Exception:  # a closed tab mid-update, a deleted run...
                    log.debug("debugger tick failed", exc_info=True)

    def call(self, fn: Callable[..., T], *args: Any, timeout: float = 30.0) -> T:
        """Run ``fn(*args)`` on the backend's event loop (from a viser thread) and return
        its result (exceptions travel back)."""

        async def on_loop() -> T:
            return fn(*args)

        return asyncio.run_coroutine_threadsafe(on_loop(), self.loop).result(timeout)

    def session_list(self) -> list[Session]:
        with self._sessions_lock:
            return list(self.sessions.values())

    def stop(self) -> None:
        self.stopping.set()
        for session in self.session_list():
            session.playing = False
        self._ticker.join(timeout=5.0)
        self.server.stop()


def start_debugger(services: Services, loop: asyncio.AbstractEventLoop) -> Debugger | None:
    """Start the debugger unless ``settings.viser_port`` is 0; fills ``services.viser_url``."""
    if services.settings.viser_port == 0:
        return None
    try:
        debugger = Debugger(services, loop)
    except Exception:  # the API works without it: say so and go on
        log.exception("the viser debugger did not start")
        return None
    services.viser_url = debugger.url
    return debugger
