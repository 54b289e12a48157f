"""A real uvicorn server on loopback (a random free port, in a thread), the token guard and
the ``timr serve`` command line."""

from __future__ import annotations

import argparse

import httpx
import pytest

from app.server import add_arguments, run, settings_from_args
from tests.app.helpers import app_settings, parse_sse, serve


def test_real_server_upload_run_and_live_events(tmp_path, media):
    settings = app_settings(tmp_path, max_upload_bytes=1_000_000)
    with serve(settings) as base, httpx.Client(base_url=base, timeout=60) as http:
        assert http.get("/api/health").json()["status"] == "ok"
        video = http.post("/api/videos?wait=true", files={"file": ("clip.mp4", media["v12"])})
        video = video.json()
        r = http.post(
            "/api/runs", json={"video_id": video["id"], "box": media["box12"], "max_frames": 4}
        )
        run_id = r.json()["id"]
        with http.stream("GET", f"/api/runs/{run_id}/events") as resp:
            assert resp.headers["content-type"].startswith("text/event-stream")
            events = parse_sse(resp.iter_lines())
        assert [e["data"]["index"] for e in events if e["event"] == "frame"] == [0, 1, 2, 3]
        assert events[-1]["event"] == "done"
        assert http.get(f"/api/runs/{run_id}").json()["status"] == "done"
        frame = http.get(f"/api/videos/{video['id']}/frames/3.jpg")
        assert frame.status_code == 200 and frame.content[:2] == b"\xff\xd8"
        big = http.post("/api/videos", files={"file": ("big.mp4", bytes(3_000_000))})
        assert big.status_code == 413 and "limit" in big.json()["detail"]
        assert len(http.get("/api/videos").json()) == 1
        assert not any((tmp_path / "tmp").iterdir())


def test_token_guards_every_route(tmp_path):
    settings = app_settings(tmp_path, token="correct-horse-battery")
    with serve(settings) as base, httpx.Client(base_url=base, timeout=30) as http:
        for path in ("/api/health", "/", "/docs", "/openapi.json", "/static/app.js"):
            r = http.get(path)
            assert r.status_code == 401, path
            assert r.json()["detail"] and r.headers["www-authenticate"] == "Bearer"
        assert http.get("/api/health", headers={"Authorization": "Bearer wrong"}).status_code == 401
        ok = {"Authorization": "Bearer correct-horse-battery"}
        assert http.get("/api/health", headers=ok).status_code == 200
        assert http.get("/", headers=ok).status_code == 200
        other = {"X-API-Token": "correct-horse-battery"}
        assert http.get("/api/videos", headers=other).json() == []


def _args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    return parser.parse_args(list(argv))


def test_cli_refuses_public_bind_without_token(tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("TIMR_TOKEN", raising=False)
    assert run(_args("--host", "0.0.0.0", "--data-dir", str(tmp_path))) == 2
    assert "--token" in capsys.readouterr().err
    assert run(_args("--host", "::", "--data-dir", str(tmp_path))) == 2


def test_cli_settings(tmp_path, monkeypatch):
    monkeypatch.setenv("TIMR_TOKEN", "from-the-environment")
    s = settings_from_args(
        _args("--data-dir", str(tmp_path), "--max-upload-mb", "2", "--concurrency", "2")
    )
    assert s.token == "from-the-environment" and s.max_upload_bytes == 2 * 1024 * 1024
    assert s.concurrency == 2 and s.torch_threads >= 1 and s.host == "127.0.0.1"
    assert s.data_dir == tmp_path and s.port == 8000


@pytest.mark.parametrize("host", ["127.0.0.1", "localhost", "::1", "127.0.0.5"])
def test_loopback_hosts_need_no_token(host):
    from app.settings import is_loopback

    assert is_loopback(host)
    assert not is_loopback("0.0.0.0") and not is_loopback("192.168.1.4")
