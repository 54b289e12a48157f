"""Token mode's login and session cookie, the CSRF Origin check in both modes, and the
debugger proxied under ``/debugger/`` behind the same gate (HTTP and its WebSocket)."""

from __future__ import annotations

import time

import pytest
from starlette.websockets import WebSocketDisconnect

from app.security import COOKIE, SessionSigner, same_origin
from tests.app.helpers import free_port, running_app

TOKEN = "correct-horse-battery"
HTML = {"accept": "text/html,application/xhtml+xml"}
SAME = {"origin": "http://testserver"}
EVIL = {"origin": "https://evil.example"}


@pytest.fixture(scope="module")
def env(tmp_path_factory, media):
    tmp = tmp_path_factory.mktemp("login")
    with running_app(tmp, token=TOKEN, viser_port=free_port()) as client:
        auth = {"Authorization": f"Bearer {TOKEN}"}
        r = client.post(
            "/api/videos?wait=true", files={"file": ("clip.mp4", media["v12"])}, headers=auth
        )
        assert r.status_code == 201, r.text
        video = r.json()
        run = client.post(
            "/api/runs",
            json={"video_id": video["id"], "box": media["box12"], "max_frames": 2},
            headers=auth,
        ).json()
        deadline = time.monotonic() + 300  # a loaded machine
        while client.get(f"/api/runs/{run['id']}", headers=auth).json()["status"] != "done":
            assert time.monotonic() < deadline
            time.sleep(0.1)
        yield client, video, run


def _login(client) -> str:
    client.cookies.clear()
    r = client.post(
        "/login", data={"token": TOKEN, "next": "/"}, headers=SAME, follow_redirects=False
    )
    assert r.status_code == 303 and r.headers["location"] == "/"
    return client.cookies[COOKIE]


def test_same_origin():
    assert same_origin("http://127.0.0.1:8000", "127.0.0.1:8000")
    assert same_origin("http://example.org", "example.org:80")
    assert same_origin("https://example.org", "EXAMPLE.org:443")
    assert not same_origin("http://127.0.0.1:3000", "127.0.0.1:8000")
    assert not same_origin("https://evil.example", "127.0.0.1:8000")
    assert not same_origin("null", "127.0.0.1:8000")


def test_signer_checks_signature_expiry_and_revocation():
    signer = SessionSigner(TOKEN, b"s" * 32, 3600)
    value = signer.issue(now=1000.0)
    assert signer.valid(value, now=2000.0)
    assert not signer.valid(value, now=4601.0)  # expired
    expiry, nonce, sig = value.split(".")
    assert not signer.valid(f"{int(expiry) + 10**6}.{nonce}.{sig}", now=2000.0)  # tampered
    assert not signer.valid(f"{expiry}.{nonce}.{'0' * len(sig)}", now=2000.0)
    assert not signer.valid("garbage", now=2000.0) and not signer.valid(None)
    other_token = SessionSigner("another-token!", b"s" * 32, 3600)
    assert not other_token.valid(value, now=2000.0)  # a new token logs everyone out
    fresh = signer.issue()
    signer.revoke(fresh)
    assert not signer.valid(fresh)


def test_pages_redirect_to_login_and_the_rest_is_refused(env):
    client, video, run = env
    client.cookies.clear()
    r = client.get("/", headers=HTML, follow_redirects=False)
    assert r.status_code == 303 and r.headers["location"] == "/login?next=/"
    r = client.get("/debugger/", headers=HTML, follow_redirects=False)
    assert r.headers["location"] == "/login?next=/debugger/"
    page = client.get("/login?next=/debugger/")
    assert page.status_code == 200 and 'name="token"' in page.text and "/debugger/" in page.text
    assert client.get("/favicon.ico").headers["content-type"].startswith("image/svg")
    for path in (
        "/api/videos",
        f"/api/videos/{video['id']}/frames/0.jpg",
        f"/api/runs/{run['id']}/events",
        f"/api/runs/{run['id']}/recording.rrd",
        f"/runs/{run['id']}/rerun",
        "/rerun/",
        "/debugger/",
        "/static/app.js",
        "/docs",
    ):
        assert client.get(path).status_code == 401, path


def test_login_sets_a_strict_httponly_expiring_cookie(env):
    client, video, run = env
    client.cookies.clear()
    bad = client.post("/login", data={"token": "wrong-token"}, headers=SAME)
    assert bad.status_code == 401 and "wrong token" in bad.text and COOKIE not in client.cookies
    r = client.post(
        "/login",
        data={"token": TOKEN, "next": "/debugger/"},
        headers=SAME,
        follow_redirects=False,
    )
    assert r.status_code == 303 and r.headers["location"] == "/debugger/"
    cookie = r.headers["set-cookie"].lower()
    for attribute in ("httponly", "samesite=strict", "path=/", "max-age=43200"):
        assert attribute in cookie, cookie
    for path in (
        "/",
        "/api/videos",
        f"/api/videos/{video['id']}/frames/0.jpg",
        f"/api/runs/{run['id']}/recording.rrd",
        f"/runs/{run['id']}/rerun",
        "/debugger/",
        "/static/app.js",
    ):
        assert client.get(path).status_code == 200, path
    with client.stream("GET", f"/api/runs/{run['id']}/events") as events:
        assert events.status_code == 200
    assert client.get("/api/session").json() == {"mode": "token", "cookie": True}


def test_no_open_redirect_after_login(env):
    client, _, _ = env
    for target in ("//evil.example/", "https://evil.example/", "\\\\evil"):
        client.cookies.clear()
        r = client.post(
            "/login", data={"token": TOKEN, "next": target}, headers=SAME, follow_redirects=False
        )
        assert r.headers["location"] == "/", target


def test_tampered_expired_and_logged_out_cookies_are_refused(env):
    client, _, _ = env
    value = _login(client)
    expiry, nonce, sig = value.split(".")
    signer: SessionSigner = client.app.state.signer
    for bad in (
        f"{int(expiry) + 3600}.{nonce}.{sig}",  # a longer life, same signature
        f"{expiry}.{nonce}x.{sig}",
        signer.issue(now=time.time() - signer.max_age - 1),  # expired an instant ago
    ):
        client.cookies.clear()
        client.cookies.set(COOKIE, bad)
        assert client.get("/api/videos").status_code == 401, bad
    client.cookies.clear()
    client.cookies.set(COOKIE, value)
    assert client.get("/api/videos").status_code == 200
    out = client.post("/logout", headers=SAME, follow_redirects=False)
    assert out.status_code == 303 and out.headers["location"] == "/login"
    assert f"{COOKIE}=" in out.headers["set-cookie"] and "max-age=0" in out.headers[
        "set-cookie"
    ].lower().replace('"', "")
    client.cookies.clear()
    client.cookies.set(COOKIE, value)  # a copy kept from before the logout
    assert client.get("/api/videos").status_code == 401


def test_csrf_foreign_origin_refused_with_cookie_and_on_login(env, media):
    client, video, _ = env
    _login(client)
    body = {"video_id": video["id"], "box": media["box12"], "max_frames": 1}
    r = client.post("/api/runs", json=body, headers=EVIL)
    assert r.status_code == 403 and "cross-site" in r.json()["detail"]
    r = client.delete(f"/api/videos/{video['id']}", headers={"sec-fetch-site": "cross-site"})
    assert r.status_code == 403
    assert client.get(f"/api/videos/{video['id']}").status_code == 200  # still there
    assert client.post("/login", data={"token": TOKEN}, headers=EVIL).status_code == 403
    assert client.get("/api/videos", headers=EVIL).status_code == 200  # reads are fine
    ok = client.post("/api/runs", json=body, headers=SAME)
    assert ok.status_code == 201, ok.text
    client.post(f"/api/runs/{ok.json()['id']}/cancel", headers=SAME)


def test_loopback_mode_refuses_foreign_origins_including_other_local_ports(tmp_path):
    with running_app(tmp_path) as client:
        r = client.post("/api/videos", files={"file": ("x.mp4", b"x")}, headers=EVIL)
        assert r.status_code == 403
        other_port = {"origin": "http://testserver:3000"}  # another local web app
        r = client.post("/api/videos", files={"file": ("x.mp4", b"x")}, headers=other_port)
        assert r.status_code == 403
        r = client.post("/api/videos", files={"file": ("x.mp4", b"x")}, headers=SAME)
        assert r.status_code == 422  # let through (and refused as a bad video)
        assert client.get("/login").status_code == 200  # "nothing to log in to"


def _ws_first_message(client, headers: dict[str, str]) -> bytes:
    with client.websocket_connect(
        "/debugger", headers=headers, subprotocols=["viser-v1.1.1"]
    ) as ws:
        return ws.receive_bytes()


def test_debugger_websocket_needs_the_login_and_our_origin(env):
    client, _, _ = env
    client.cookies.clear()
    with pytest.raises(WebSocketDisconnect):
        _ws_first_message(client, SAME)  # no cookie
    _login(client)
    with pytest.raises(WebSocketDisconnect):
        _ws_first_message(client, EVIL)  # a page on another site, in the user's browser
    with pytest.raises(WebSocketDisconnect):
        _ws_first_message(client, {"origin": "http://testserver:9999"})
    assert len(_ws_first_message(client, SAME)) > 0  # viser's first message, relayed
    client.cookies.clear()
    auth = {"Authorization": f"Bearer {TOKEN}"}
    assert len(_ws_first_message(client, auth)) > 0  # scripts: the header, no Origin


def test_viewer_grant_opens_one_recording_without_a_cookie(env):
    """The Rerun viewer's wasm fetches the .rrd without cookies: the page signs a grant."""
    client, _, run = env
    _login(client)
    page = client.get(f"/runs/{run['id']}/rerun")
    assert page.status_code == 200
    grant = page.text.split("%3Fgrant%3D", 1)[1].split("&", 1)[0]
    client.cookies.clear()
    rrd = f"/api/runs/{run['id']}/recording.rrd"
    assert client.get(rrd).status_code == 401
    assert client.get(rrd, params={"grant": grant}).status_code == 200
    assert client.get(f"/api/runs/{run['id']}", params={"grant": grant}).status_code == 401
    assert client.get("/api/videos", params={"grant": grant}).status_code == 401
    assert client.delete(rrd, params={"grant": grant}).status_code == 401  # GET only
    expiry, sig = grant.split(".")
    assert client.get(rrd, params={"grant": f"{int(expiry) + 1}.{sig}"}).status_code == 401
    signer: SessionSigner = client.app.state.signer
    old = signer.grant(rrd, ttl_seconds=-1)
    assert client.get(rrd, params={"grant": old}).status_code == 401
