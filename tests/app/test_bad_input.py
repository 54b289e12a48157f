"""Every bad input gets a clear 4xx JSON error and leaves the library as it was."""

from __future__ import annotations

import io
import os
import stat
import zipfile
from pathlib import Path

import pytest

from tests.app.helpers import images_zip, running_app, upload, wait_for

MB = 1024 * 1024
UNKNOWN = "0123456789abcdef"  # well-formed, never issued


@pytest.fixture(scope="module")
def env(tmp_path_factory, media):
    data = tmp_path_factory.mktemp("data")
    limits = dict(
        max_upload_bytes=300_000,
        max_zip_files=6,
        max_zip_uncompressed_bytes=8 * MB,
    )
    with running_app(data, **limits) as client:
        video = upload(client, media["v12"]).json()
        run = client.post(
            "/api/runs", json={"video_id": video["id"], "box": media["box12"], "max_frames": 2}
        ).json()
        wait_for(client, run["id"], {"done"})
        yield {"client": client, "video": video, "run": run, "data": data}


def _snapshot(env) -> tuple:
    client = env["client"]
    files = sorted(
        str(p.relative_to(env["data"]))
        for p in env["data"].rglob("*")
        if p.is_file() and not p.name.startswith("timr.sqlite3")
    )
    return client.get("/api/videos").json(), client.get("/api/runs").json(), files


def _zip(entries: list[tuple[str | zipfile.ZipInfo, bytes]]) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for name, data in entries:
            zf.writestr(name, data)
    return buf.getvalue()


def _symlink_zip() -> bytes:
    info = zipfile.ZipInfo("frames/0001.png")
    info.external_attr = (stat.S_IFLNK | 0o777) << 16
    return _zip([(info, b"/etc/passwd")])


def _png(width: int = 16, height: int = 16) -> bytes:
    import cv2
    import numpy as np

    ok, buf = cv2.imencode(".png", np.full((height, width, 3), 128, np.uint8))
    assert ok
    return buf.tobytes()


def _bad_uploads(media) -> dict[str, tuple[int, dict]]:
    v12 = media["v12"]
    return {
        "corrupt video": (422, {"files": {"file": ("x.mp4", os.urandom(50_000))}}),
        "truncated video": (422, {"files": {"file": ("x.mp4", v12[: len(v12) // 3])}}),
        "text file": (422, {"files": {"file": ("notes.txt", b"hello\n" * 100)}}),
        "empty file": (422, {"files": {"file": ("x.mp4", b"")}}),
        "too big": (413, {"files": {"file": ("big.mp4", os.urandom(400_000))}}),
        "no file field": (422, {"files": {"other": ("x.mp4", v12)}}),
        "two files": (422, {"files": [("file", ("a.mp4", v12)), ("file", ("b.mp4", v12))]}),
        "not multipart": (415, {"json": {"file": "x"}}),
        "zip traversal": (422, {"files": {"file": ("x.zip", _zip([("../evil.png", _png())]))}}),
        "zip absolute": (422, {"files": {"file": ("x.zip", _zip([("/tmp/evil.png", _png())]))}}),
        "zip backslash": (422, {"files": {"file": ("x.zip", _zip([("..\\evil.png", _png())]))}}),
        "zip symlink": (422, {"files": {"file": ("x.zip", _symlink_zip())}}),
        "zip non-image": (
            422,
            {"files": {"file": ("x.zip", _zip([("a.png", _png()), ("run.sh", b"rm -rf /")]))}},
        ),
        "zip corrupt image": (422, {"files": {"file": ("x.zip", _zip([("a.png", b"x" * 100)]))}}),
        "zip empty": (422, {"files": {"file": ("x.zip", _zip([]))}}),
        "zip bomb": (413, {"files": {"file": ("x.zip", _zip([("a.png", bytes(7 * MB))]))}}),
        "zip too big unpacked": (
            413,
            {
                "files": {
                    "file": ("x.zip", _zip([(f"{i}.png", os.urandom(3 * MB)) for i in range(3)]))
                }
            },
        ),
        "zip too many files": (413, {"files": {"file": ("x.zip", images_zip(7))}}),
        "zip mixed sizes": (
            422,
            {"files": {"file": ("x.zip", _zip([("1.png", _png()), ("2.png", _png(20, 16))]))}},
        ),
    }


UPLOAD_CASES = [
    "corrupt video",
    "truncated video",
    "text file",
    "empty file",
    "too big",
    "no file field",
    "two files",
    "not multipart",
    "zip traversal",
    "zip absolute",
    "zip backslash",
    "zip symlink",
    "zip non-image",
    "zip corrupt image",
    "zip empty",
    "zip bomb",
    "zip too big unpacked",
    "zip too many files",
    "zip mixed sizes",
]


@pytest.fixture(scope="module")
def bad_uploads(media):
    cases = _bad_uploads(media)
    assert list(cases) == UPLOAD_CASES
    return cases


@pytest.mark.parametrize("case", UPLOAD_CASES)
def test_bad_upload(env, bad_uploads, case):
    status, kwargs = bad_uploads[case]
    before = _snapshot(env)
    r = env["client"].post("/api/videos", params={"wait": "true"}, **kwargs)
    assert r.status_code == status, (case, r.status_code, r.text)
    assert isinstance(r.json()["detail"], str) and r.json()["detail"]
    assert _snapshot(env) == before
    assert not any((env["data"] / "tmp").iterdir())  # the partial upload is gone


def _run_body(env, **changes):
    body = {"video_id": env["video"]["id"], "box": [40.0, 30.0, 20.0, 20.0]}
    body.update(changes)
    return body


BAD_RUNS = {
    "unknown video": (404, {"video_id": UNKNOWN}),
    "malformed video id": (422, {"video_id": "../../etc"}),
    "uppercase video id": (422, {"video_id": "ABCDEF0123456789"}),
    "box out of frame": (422, {"box": [500.0, 500.0, 20.0, 20.0]}),
    "box left of frame": (422, {"box": [-30.0, 10.0, 20.0, 20.0]}),
    "zero-size box": (422, {"box": [10.0, 10.0, 0.0, 20.0]}),
    "negative box": (422, {"box": [10.0, 10.0, -5.0, 20.0]}),
    "three numbers": (422, {"box": [10.0, 10.0, 5.0]}),
    "string box": (422, {"box": "10,10,5,5"}),
    "huge box": (422, {"box": [0.0, 0.0, 1e300, 1e300]}),
    "start frame out of range": (422, {"start_frame": 12}),
    "negative start frame": (422, {"start_frame": -1}),
    "bad mode": (422, {"mode": "xt"}),
    "negative seed": (422, {"seed": -1}),
    "huge seed": (422, {"seed": 2**40}),
    "unknown weights": (422, {"weights": "nope.pt"}),
    "weights path": (422, {"weights": "../../etc/passwd"}),
    "zero max_frames": (422, {"max_frames": 0}),
    "unknown field": (422, {"colour": "red"}),
}


@pytest.mark.parametrize("case", list(BAD_RUNS))
def test_bad_run(env, case):
    status, changes = BAD_RUNS[case]
    before = _snapshot(env)
    r = env["client"].post("/api/runs", json=_run_body(env, **changes))
    assert r.status_code == status, (case, r.text)
    assert isinstance(r.json()["detail"], str)
    assert _snapshot(env) == before


def test_nan_box_and_non_json_bodies(env):
    client = env["client"]
    before = _snapshot(env)
    nan = '{"video_id": "VID", "box": [NaN, 1, 2, 3]}'.replace("VID", env["video"]["id"])
    for content in (nan, "not json", ""):
        r = client.post("/api/runs", content=content, headers={"content-type": "application/json"})
        assert r.status_code == 422, (content, r.text)
        assert isinstance(r.json()["detail"], str)
    assert _snapshot(env) == before


def _requests(env):
    v, run = env["video"]["id"], env["run"]["id"]
    return [
        ("GET", f"/api/videos/{UNKNOWN}", None, 404),
        ("GET", "/api/videos/NOT-AN-ID", None, 422),
        ("GET", "/api/videos/abc", None, 422),
        ("DELETE", f"/api/videos/{UNKNOWN}", None, 404),
        ("GET", f"/api/videos/{UNKNOWN}/frames/0.jpg", None, 404),
        ("GET", f"/api/videos/{v}/frames/12.jpg", None, 404),
        ("GET", f"/api/videos/{v}/frames/-1.jpg", None, 404),
        ("GET", f"/api/videos/{v}/frames/one.jpg", None, 422),
        ("GET", f"/api/videos/{v}/frames/0.png", None, 404),
        ("GET", f"/api/videos/{v}/track?format=xml", None, 422),
        ("GET", f"/api/videos/{UNKNOWN}/track", None, 404),
        ("POST", f"/api/videos/{v}/annotations", {"frame": 12, "box": [1, 1, 5, 5]}, 422),
        ("POST", f"/api/videos/{v}/annotations", {"frame": 0, "box": [1, 1, 0, 5]}, 422),
        ("POST", f"/api/videos/{v}/annotations", {"frame": 0, "box": [900, 1, 5, 5]}, 422),
        ("POST", f"/api/videos/{UNKNOWN}/annotations", {"frame": 0, "box": [1, 1, 5, 5]}, 404),
        ("DELETE", f"/api/videos/{v}/annotations/3", None, 404),
        ("GET", f"/api/runs/{UNKNOWN}", None, 404),
        ("GET", "/api/runs/..%2F..%2Fetc", None, 404),  # decoded: no such route
        ("GET", f"/api/runs/{UNKNOWN}/events", None, 404),
        ("GET", f"/api/runs/{run}/events?last_event_id=-3", None, 422),
        ("GET", f"/api/runs/{UNKNOWN}/trace", None, 404),
        ("GET", f"/api/runs/{UNKNOWN}/boxes", None, 404),
        ("GET", f"/api/runs/{run}/boxes?format=xml", None, 422),
        ("GET", "/api/runs?status=bogus", None, 422),
        ("GET", "/api/runs?limit=0", None, 422),
        ("GET", "/api/runs?video_id=x", None, 422),
        ("POST", f"/api/runs/{UNKNOWN}/cancel", None, 404),
        ("POST", f"/api/runs/{run}/cancel", None, 409),
        ("POST", f"/api/runs/{run}/resume", None, 409),
        ("POST", f"/api/runs/{UNKNOWN}/rerun", None, 404),
        ("POST", f"/api/runs/{run}/correct", {"frame": 99, "box": [1, 1, 5, 5]}, 422),
        ("POST", f"/api/runs/{run}/correct", {"frame": 1, "box": [1, 1, 5]}, 422),
        ("POST", f"/api/runs/{UNKNOWN}/correct", {"frame": 1, "box": [1, 1, 5, 5]}, 404),
        ("DELETE", f"/api/runs/{UNKNOWN}", None, 404),
        ("GET", "/api/nothing-here", None, 404),
        ("PUT", "/api/videos", None, 405),
    ]


def test_bad_requests(env):
    client = env["client"]
    before = _snapshot(env)
    for method, path, body, status in _requests(env):
        r = client.request(method, path, json=body)
        assert r.status_code == status, (method, path, r.status_code, r.text)
        detail = r.json()["detail"]
        assert isinstance(detail, str) and detail, (method, path)
    assert _snapshot(env) == before


def test_library_limit(tmp_path, media):
    with running_app(tmp_path, max_videos=1) as client:
        assert upload(client, media["v12"]).status_code == 201
        r = upload(client, media["v12"])
        assert r.status_code == 409 and "full" in r.json()["detail"]


def test_host_and_origin_guard(env):
    client = env["client"]
    r = client.get("/api/health", headers={"host": "evil.example"})
    assert r.status_code == 400 and "Host" in r.json()["detail"]
    r = client.post("/api/runs", json=_run_body(env), headers={"origin": "https://evil.example"})
    assert r.status_code == 403
    assert client.get("/api/health", headers={"origin": "https://evil.example"}).status_code == 200


def test_weights_by_name_only(env, tmp_path):
    data: Path = env["data"]
    assert env["client"].app.state.services.data.weights_path("../timr.sqlite3") is None
    assert env["client"].app.state.services.data.weights_path("timr.sqlite3") is None
    assert (data / "timr.sqlite3").exists()
