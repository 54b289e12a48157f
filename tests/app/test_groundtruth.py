"""Ground truth with an upload (a second file, inside an image zip) or attached later
(``PUT /api/videos/{id}/groundtruth``): the formats, the checks (422, nothing changed), and
runs scored against it with the core's metrics."""

from __future__ import annotations

import io
import json
import time
import zipfile

import numpy as np
import pytest

from app import groundtruth
from app.errors import ApiError
from tests.app.helpers import images_zip, running_app, synthetic, upload, wait_for
from tracker_core.metrics import score_sequence

N = 12


def _otb(boxes: np.ndarray) -> bytes:
    return "".join(f"{x + 1},{y + 1},{w},{h}\n" for x, y, w, h in boxes).encode()


def _got(boxes: np.ndarray) -> bytes:
    return "".join(",".join(repr(float(v)) for v in row) + "\n" for row in boxes).encode()


@pytest.fixture(scope="module")
def truth() -> np.ndarray:
    return synthetic(N).groundtruth.astype(np.float64)


def test_formats_parse_to_the_same_zero_based_boxes(truth):
    assert groundtruth.parse(_otb(truth), "otb", N) == pytest.approx(truth)
    assert groundtruth.parse(_got(truth), "got10k", N) == pytest.approx(truth)
    x, y, w, h = truth[0]
    poly = f"{x},{y},{x + w},{y},{x + w},{y + h},{x},{y + h}\n".encode() + _got(truth[1:])
    assert groundtruth.parse(poly, "got10k", N)[0] == pytest.approx(truth[0])
    rows = ["frame,x,y,w,h,source,run"] + [
        f"{i},{x},{y},{w},{h},keyframe," for i, (x, y, w, h) in enumerate(truth) if i % 2 == 0
    ]
    csv_boxes = groundtruth.parse("\n".join(rows).encode(), "csv", N)
    assert csv_boxes[::2] == pytest.approx(truth[::2]) and np.isnan(csv_boxes[1::2]).all()
    body = {"track": [{"frame": 3, "box": list(truth[3]), "source": "run"}]}
    js = groundtruth.parse(json.dumps(body).encode(), "json", N)
    assert js[3] == pytest.approx(truth[3]) and np.isnan(js[np.arange(N) != 3]).all()
    with_nan = _got(truth[:5]) + b"nan,nan,nan,nan\n" + _got(truth[6:])
    assert np.isnan(groundtruth.parse(with_nan, "got10k", N)[5]).all()


@pytest.mark.parametrize(
    ("data", "fmt", "words"),
    [
        (b"1,2,3,4\n" * (N - 1), "otb", "11 rows, the video 12 frames"),
        (b"1,2,3,4\n" * (N + 1), "got10k", "13 rows"),
        (b"hello world\n" * N, "got10k", "line 1"),
        (b"1,2,-3,4\n" * N, "got10k", "w and h must be > 0"),
        (b"1,2,3,0\n" * N, "otb", "w and h must be > 0"),
        (b"nan,nan,nan,nan\n" * N, "got10k", "no box"),
        (b"1,2,3\n" * N, "got10k", "expected"),
        (b"\xff\xfe\x00garbage", "otb", "UTF-8"),
        (b"frame,x,y,w,h\n99,1,1,5,5\n", "csv", "frame 99 is not in the video"),
        (b"frame,x,y,w,h\n1,1,1,5\n", "csv", "expected frame,x,y,w,h"),
        (b'{"track": [{"frame": 0}]}', "json", '"frame" and "box"'),
        (b"{not json", "json", "JSON"),
    ],
)
def test_bad_files_are_422_with_the_reason(data, fmt, words):
    with pytest.raises(ApiError) as info:
        groundtruth.parse(data, fmt, N)
    assert info.value.status == 422 and words in str(info.value.detail), info.value.detail


def test_format_from_the_name():
    assert groundtruth.format_of("Basketball/groundtruth_rect.txt") == "otb"
    assert groundtruth.format_of("groundtruth.txt") == "got10k"
    assert groundtruth.format_of("track.csv") == "csv"
    assert groundtruth.format_of("frame_0001.png") is None
    with pytest.raises(ApiError):
        groundtruth.resolve_format("boxes.dat", None)


def test_upload_with_groundtruth_scores_runs(tmp_path, media, truth):
    with running_app(tmp_path) as client:
        r = client.post(
            "/api/videos?wait=true",
            files={
                "file": ("clip.mp4", media["v12"]),
                "groundtruth": ("groundtruth_rect.txt", _otb(truth)),
            },
        )
        assert r.status_code == 201, r.text
        video = r.json()
        assert video["has_groundtruth"] is True
        got = client.get(f"/api/videos/{video['id']}/groundtruth").json()
        assert got["frames_with_box"] == N
        assert np.array(got["boxes"]) == pytest.approx(truth)
        run = client.post(
            "/api/runs", json={"video_id": video["id"], "box": list(truth[0]), "max_frames": 4}
        ).json()
        assert wait_for(client, run["id"], {"done", "failed"}, timeout=300)["status"] == "done"
        scored = client.get(f"/api/runs/{run['id']}").json()["scores"]
        boxes = np.array(client.get(f"/api/runs/{run['id']}/boxes").json()["boxes"])
        expected = score_sequence(boxes, truth[:4])
        assert scored["frames_scored"] == 4
        assert scored["auc"] == pytest.approx(expected.auc)
        assert scored["prec20"] == pytest.approx(expected.prec20)
        assert 0.0 <= scored["auc"] <= 1.0

        # Attached later, replaced, refused when bad (and then unchanged), removed.
        shifted = truth + np.array([5.0, 0.0, 0.0, 0.0])
        put = client.put(
            f"/api/videos/{video['id']}/groundtruth",
            files={"file": ("groundtruth.txt", _got(shifted))},
        )
        assert put.status_code == 200 and put.json()["format"] == "got10k"
        rescored = client.get(f"/api/runs/{run['id']}").json()["scores"]
        assert rescored["auc"] != pytest.approx(scored["auc"])
        bad = client.put(
            f"/api/videos/{video['id']}/groundtruth",
            files={"file": ("groundtruth.txt", _got(shifted[:-1]))},
        )
        assert bad.status_code == 422 and "11 rows" in bad.json()["detail"]
        still = client.get(f"/api/videos/{video['id']}/groundtruth").json()
        assert np.array(still["boxes"]) == pytest.approx(shifted)
        assert client.delete(f"/api/videos/{video['id']}/groundtruth").status_code == 204
        assert client.get(f"/api/videos/{video['id']}/groundtruth").status_code == 404
        assert client.get(f"/api/runs/{run['id']}").json()["scores"] is None


def test_groundtruth_inside_an_image_zip(tmp_path, truth):
    buf = io.BytesIO()
    with zipfile.ZipFile(io.BytesIO(images_zip(N))) as src, zipfile.ZipFile(buf, "w") as dst:
        for info in src.infolist():
            dst.writestr(info.filename, src.read(info))
        dst.writestr("groundtruth_rect.txt", _otb(truth))
    with running_app(tmp_path) as client:
        r = upload(client, buf.getvalue(), filename="seq.zip")
        assert r.status_code == 201, r.text
        video = r.json()
        assert video["frames"] == N and video["has_groundtruth"] is True
        got = np.array(client.get(f"/api/videos/{video['id']}/groundtruth").json()["boxes"])
        assert got == pytest.approx(truth)


def test_upload_with_misfitting_groundtruth(tmp_path, media, truth):
    with running_app(tmp_path) as client:
        files = {
            "file": ("clip.mp4", media["v12"]),
            "groundtruth": ("groundtruth.txt", _got(truth[:5])),
        }
        # The frame count is known only once decoded: the video fails, saying why.
        r = client.post("/api/videos", files=files)
        assert r.status_code == 201
        deadline = time.monotonic() + 120
        while (video := client.get(f"/api/videos/{r.json()['id']}").json())["state"] != "failed":
            assert video["state"] == "processing" and time.monotonic() < deadline
            time.sleep(0.05)
        assert "5 rows, the video 12 frames" in video["error"]
        # With ?wait=true: a 422 and nothing kept; garbage is refused before any decoding.
        r = client.post("/api/videos?wait=true", files=files)
        assert r.status_code == 422 and "5 rows" in r.json()["detail"]
        files["groundtruth"] = ("groundtruth.txt", b"1,2,-3,4\n" * N)
        r = client.post("/api/videos", files=files)
        assert r.status_code == 422 and "w and h must be > 0" in r.json()["detail"]
        assert [v["state"] for v in client.get("/api/videos").json()] == ["failed"]
