"""The debugger on the backend's own origin: ``/debugger/`` (its page and files) and the
``/debugger`` WebSocket, proxied to the viser server, which binds 127.0.0.1 only.

So the debugger sits behind the backend's gate (:mod:`app.security`) like every other
route: the token or the session cookie, the Host check, and an Origin check on the
WebSocket handshake (a page on another site cannot drive it from the user's browser). The
viser client connects to the WebSocket at its page's URL without the trailing slash,
``ws(s)://<host>/debugger``, with a ``viser-v<version>`` subprotocol that is passed on.

Messages are relayed as they are, both ways (binary msgpack frames; up to
:data:`MAX_MESSAGE` bytes, viser's own limit). Closing either side closes the other.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from typing import Any

import httpx
import websockets
import websockets.asyncio.client
from fastapi import APIRouter, Request, WebSocket
from fastapi.responses import RedirectResponse, Response
from starlette.websockets import WebSocketDisconnect

from app.errors import ApiError

log = logging.getLogger(__name__)
router = APIRouter(include_in_schema=False)
MAX_MESSAGE = 50 * 1024 * 1024  # viser's websocket limit
PREFIX = "/debugger"
_PASSED_HEADERS = ("content-type", "content-encoding", "content-length", "cache-control")


def _port(app: Any) -> int:
    debugger = getattr(app.state, "debugger", None)
    if debugger is None:
        raise ApiError(404, "the debugger is not running (TIMR_VISER_PORT=0, or it failed)")
    return int(debugger.port)


@router.get(PREFIX, response_model=None)
def debugger_root() -> Response:
    return RedirectResponse(PREFIX + "/", status_code=307)


@router.get(PREFIX + "/{path:path}", response_model=None)
async def debugger_http(request: Request, path: str) -> Response:
    """viser's page and files (GET only: it serves nothing else)."""
    port = _port(request.app)
    headers = {}
    if accept := request.headers.get("accept-encoding"):
        headers["accept-encoding"] = accept
    async with httpx.AsyncClient(timeout=30.0) as client:
        url = f"http://127.0.0.1:{port}/{path}"
        try:
            async with client.stream("GET", url, headers=headers) as upstream:
                body = b"".join([chunk async for chunk in upstream.aiter_raw()])  # as sent
        except httpx.HTTPError as exc:
            raise ApiError(502, f"the debugger did not answer: {exc}") from exc
    passed = {k: v for k, v in upstream.headers.items() if k.lower() in _PASSED_HEADERS}
    passed.setdefault("cache-control", "no-cache")
    return Response(body, status_code=upstream.status_code, headers=passed)


@router.websocket(PREFIX)
@router.websocket(PREFIX + "/")
async def debugger_ws(websocket: WebSocket) -> None:
    port = _port(websocket.app)
    offered = websocket.scope.get("subprotocols") or []
    subprotocols = [p for p in offered if p.startswith("viser-v")]
    try:
        upstream = await websockets.asyncio.client.connect(
            f"ws://127.0.0.1:{port}",
            subprotocols=subprotocols or None,  # type: ignore[arg-type]
            max_size=MAX_MESSAGE,
            compression=None,
            open_timeout=10,
        )
    except (OSError, websockets.exceptions.WebSocketException) as exc:
        log.warning("debugger proxy: viser refused the connection: %s", exc)
        await websocket.close(code=1011)
        return
    try:
        await websocket.accept(subprotocol=upstream.subprotocol)
        down = asyncio.create_task(_to_browser(upstream, websocket))
        up = asyncio.create_task(_to_viser(websocket, upstream))
        done, pending = await asyncio.wait({down, up}, return_when=asyncio.FIRST_COMPLETED)
        for task in pending:
            task.cancel()
        for task in pending:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task
    finally:
        await upstream.close()
        with contextlib.suppress(Exception):
            await websocket.close()


async def _to_browser(upstream: Any, websocket: WebSocket) -> None:
    with contextlib.suppress(websockets.exceptions.ConnectionClosed):
        async for message in upstream:
            if isinstance(message, bytes):
                await websocket.send_bytes(message)
            else:
                await websocket.send_text(message)


async def _to_viser(websocket: WebSocket, upstream: Any) -> None:
    with contextlib.suppress(WebSocketDisconnect, websockets.exceptions.ConnectionClosed):
        while True:
            message = await websocket.receive()
            if message["type"] == "websocket.disconnect":
                return
            if message.get("bytes") is not None:
                await upstream.send(message["bytes"])
            elif message.get("text") is not None:
                await upstream.send(message["text"])
