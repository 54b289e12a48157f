"""The login page of token mode: the token is typed once, the server answers with the
signed session cookie (:class:`app.security.SessionSigner`), and every page, frame, event
stream, viewer file and the debugger's WebSocket then carry it. Header auth keeps working
for scripts. In loopback mode (no token) the page says there is nothing to log in to.
"""

from __future__ import annotations

import asyncio
import html
import secrets
from typing import Annotated

from fastapi import APIRouter, Form, Request
from fastapi.responses import HTMLResponse, JSONResponse, RedirectResponse, Response

from app.security import COOKIE, SessionSigner, cookie_value

router = APIRouter(tags=["login"])
FAILED_LOGIN_DELAY = 0.5  # seconds: slows token guessing

_PAGE = """<!doctype html>
<html lang="en"><head><meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>TIMR Studio · log in</title>
<link rel="icon" href="/favicon.svg" type="image/svg+xml">
<style>
body {{ font: 16px system-ui, sans-serif; display: grid; place-items: center;
       min-height: 90vh; background: #f4f5f7; color: #222; }}
form {{ background: #fff; padding: 2em; border-radius: 8px; box-shadow: 0 1px 4px #0002;
       display: grid; gap: .8em; min-width: 20em; }}
input, button {{ font: inherit; padding: .45em .6em; }}
.error {{ color: #c92a2a; }}
</style></head>
<body><form method="post" action="/login">
<h1>TIMR Studio</h1>
<label for="token">API token</label>
<input id="token" name="token" type="password" autocomplete="current-password" required autofocus>
<input type="hidden" name="next" value="{next}">
<button type="submit">Log in</button>
<p class="error" role="alert">{error}</p>
<p>{note}</p>
</form></body></html>
"""


def _local(target: str | None) -> str:
    """Only same-site paths as the place to go after logging in (no open redirect)."""
    if not target or not target.startswith("/") or target.startswith("//") or "\\" in target:
        return "/"
    return target


def _page(next_url: str, error: str = "", note: str = "", status: int = 200) -> HTMLResponse:
    body = _PAGE.format(next=html.escape(next_url), error=html.escape(error), note=note)
    return HTMLResponse(body, status_code=status, headers={"Cache-Control": "no-store"})


def _signer(request: Request) -> SessionSigner | None:
    signer: SessionSigner | None = request.app.state.signer
    return signer


@router.get("/login", response_class=HTMLResponse, include_in_schema=False)
def login_page(request: Request, next: str = "/") -> HTMLResponse:
    if _signer(request) is None:
        return _page(
            "/",
            note="This server runs on loopback without a token: "
            "nothing to log in to. <a href='/'>Open the library</a>.",
        )
    return _page(_local(next))


@router.post("/login", include_in_schema=False, response_model=None)
async def login(
    request: Request,
    token: Annotated[str, Form(max_length=4096)],
    next: Annotated[str, Form(max_length=2048)] = "/",
) -> Response:
    signer = _signer(request)
    expected = request.app.state.services.settings.token
    if signer is None or expected is None:
        return RedirectResponse("/", status_code=303)
    if not secrets.compare_digest(token.encode(), expected.encode()):
        await asyncio.sleep(FAILED_LOGIN_DELAY)
        return _page(_local(next), error="wrong token", status=401)
    response = RedirectResponse(_local(next), status_code=303)
    response.set_cookie(
        COOKIE,
        signer.issue(),
        max_age=signer.max_age,
        path="/",
        httponly=True,
        samesite="strict",
        secure=request.url.scheme == "https" or request.headers.get("x-forwarded-proto") == "https",
    )
    return response


@router.post("/logout", include_in_schema=False, response_model=None)
def logout(request: Request) -> Response:
    signer = _signer(request)
    if signer is not None:
        signer.revoke(cookie_value(request.headers))
    response = RedirectResponse("/login", status_code=303)
    response.delete_cookie(COOKIE, path="/", httponly=True, samesite="strict")
    return response


@router.get("/api/session")
def session_info(request: Request) -> JSONResponse:
    """``{"mode": "token"|"loopback", "cookie": bool}``: whether this browser holds a
    session cookie (the landing page shows "Log out" then)."""
    signer = _signer(request)
    has_cookie = signer is not None and signer.valid(cookie_value(request.headers))
    return JSONResponse({"mode": "loopback" if signer is None else "token", "cookie": has_cookie})
