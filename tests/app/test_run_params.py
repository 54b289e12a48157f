"""Tracker parameters per run (``params`` on ``POST /api/runs``, inherited by corrections,
kept or replaced by a re-run, kept across a restart) and per server (``timr serve --set``):
checked by name, type and range before a run is queued, recorded in the trace header."""

from __future__ import annotations

import pytest

from app.server import add_arguments, settings_from_args
from tests.app.helpers import FAST, running_app, upload, wait_for, wait_for_frames, wait_idle
from tests.app.test_annotation_keyframes import _header


@pytest.fixture(scope="module")
def video(client, media):
    return upload(client, media["v12"]).json()


def test_a_runs_params_reach_its_tracker_and_its_trace(client, video, media):
    changes = {"lost_follow": 0.3, "proposals": 16, "bbox_regression_feedback": True}
    body = {"video_id": video["id"], "box": media["box12"], "max_frames": 4, "params": changes}
    r = client.post("/api/runs", json=body)
    assert r.status_code == 201, r.text
    run = r.json()
    assert run["params"] == {"bbox_regression_feedback": True, "lost_follow": 0.3, "proposals": 16}
    wait_for(client, run["id"], {"done"})
    header = _header(client, run["id"])
    assert header["model"]["overrides"] == run["params"]
    params = header["params"]
    assert (params["lost_follow"], params["proposals"], params["bbox_regression_feedback"]) == (
        0.3,
        16,
        True,
    )
    # the rest are the server's own (the tests' fast settings), not the core defaults
    assert params["init_iterations"] == FAST.init_iterations != 60
    plain = client.post("/api/runs", json={**body, "params": None}).json()
    assert plain["params"] == {}
    wait_for(client, plain["id"], {"done"})
    header = _header(client, plain["id"])
    assert "overrides" not in header["model"]
    assert header["params"]["proposals"] == FAST.proposals and header["params"]["lost_follow"] == 1


def test_the_parameters_are_listed_with_the_servers_values(client):
    listed = {p["name"]: p for p in client.get("/api/tracker-params").json()}
    assert "mode" not in listed and len(listed) > 50
    assert listed["lost_follow"] == {
        "name": "lost_follow",
        "type": "number",
        "value": 1.0,
        "default": 1.0,
    }
    assert listed["init_iterations"]["value"] == FAST.init_iterations != 60
    assert listed["init_iterations"]["default"] == 60
    assert listed["init_iterations"]["type"] == "integer"
    assert listed["bbox_regression_feedback"]["type"] == "boolean"
    assert listed["bfloat16"] == {
        "name": "bfloat16",
        "type": "string",
        "value": "auto",
        "default": "auto",
    }


@pytest.mark.parametrize(
    ("params", "message"),
    [
        ({"lost_folow": 0.3}, "did you mean lost_follow"),
        ({"proposals": 1.5}, "proposals takes an integer"),
        ({"proposals": "16"}, "proposals takes an integer"),
        ({"lost_follow": True}, "lost_follow takes a number"),
        ({"confidence_threshold": 1.5}, "confidence_threshold must be in"),
        ({"proposals": 4, "proposal_top": 9}, "proposal_top"),
        ({"mode": "st"}, "mode is the run's own setting"),
        ({"n_candidates": 10**9}, "beyond"),
    ],
)
def test_bad_params_are_refused_before_anything_is_queued(client, video, media, params, message):
    before = len(client.get("/api/runs").json())
    r = client.post(
        "/api/runs", json={"video_id": video["id"], "box": media["box12"], "params": params}
    )
    assert r.status_code == 422 and message in r.text, r.text
    assert len(client.get("/api/runs").json()) == before


def test_csrt_and_too_many_params_are_refused(client, video, media):
    body = {"video_id": video["id"], "box": media["box12"]}
    r = client.post("/api/runs", json={**body, "tracker": "csrt", "params": {"proposals": 8}})
    assert r.status_code == 422 and "CSRT takes no TIMR parameters" in r.text
    many = {f"k{i}": 1 for i in range(65)}
    assert client.post("/api/runs", json={**body, "params": many}).status_code == 422
    r = client.post("/api/runs", json={**body, "params": {"proposals": [1]}})
    assert r.status_code == 422


def test_corrections_inherit_and_reruns_keep_or_replace_the_params(client, video, media):
    body = {"video_id": video["id"], "box": media["box12"], "max_frames": 6}
    run = client.post("/api/runs", json={**body, "params": {"proposals": 8}}).json()
    wait_for(client, run["id"], {"done"})
    fix = client.post(f"/api/runs/{run['id']}/correct", json={"frame": 3, "box": media["box12"]})
    assert fix.status_code == 201 and fix.json()["params"] == {"proposals": 8}
    wait_for(client, fix.json()["id"], {"done"})
    assert _header(client, fix.json()["id"])["params"]["proposals"] == 8
    same = client.post(f"/api/runs/{run['id']}/rerun").json()
    assert same["params"] == {"proposals": 8}
    other = client.post(f"/api/runs/{run['id']}/rerun", json={"params": {"max_iter": 2}}).json()
    assert other["params"] == {"max_iter": 2}
    none = client.post(f"/api/runs/{run['id']}/rerun", json={"params": {}}).json()
    assert none["params"] == {}
    bad = client.post(f"/api/runs/{run['id']}/rerun", json={"params": {"max_iter": 0}})
    assert bad.status_code == 422 and "max_iter must be >= 1" in bad.text
    for r in (same, other, none):
        wait_for(client, r["id"], {"done"})
    assert _header(client, other["id"])["params"]["max_iter"] == 2


def test_params_survive_a_restart_and_a_resume(tmp_path, media):
    with running_app(tmp_path) as client:
        video = upload(client, media["v12"]).json()
        body = {"video_id": video["id"], "box": media["box12"], "params": {"proposals": 8}}
        run_id = client.post("/api/runs", json=body).json()["id"]
        wait_for_frames(client, run_id, 3)
    with running_app(tmp_path) as client:
        stopped = client.get(f"/api/runs/{run_id}").json()
        assert stopped["params"] == {"proposals": 8}
        if stopped["status"] == "interrupted":  # stopped mid-run (else it had finished)
            assert client.post(f"/api/runs/{run_id}/resume").status_code == 200
            wait_for(client, run_id, {"done"})
        header = _header(client, run_id)
        assert header["params"]["proposals"] == 8
        assert header["model"]["overrides"] == {"proposals": 8}


def _serve_args(*argv: str):
    import argparse

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    return parser.parse_args(list(argv))


def test_serve_set_gives_every_run_of_the_server_its_params(tmp_path):
    settings = settings_from_args(_serve_args("--set", "lost_follow=0.3", "--set", "proposals=8"))
    assert settings.tracker_params is not None
    assert (settings.tracker_params.lost_follow, settings.tracker_params.proposals) == (0.3, 8)
    assert settings_from_args(_serve_args()).tracker_params is None
    for bad, message in [
        ("lost_folow=0.3", "did you mean lost_follow"),
        ("mode=st", "mode is the run's own setting"),
        ("proposals=many", "takes an integer"),
        ("confidence_threshold=2", "must be in"),
    ]:
        with pytest.raises(ValueError, match=message):
            settings_from_args(_serve_args("--set", bad))


def test_serve_refuses_bad_params_with_a_clear_message(capsys):
    from app.server import main

    assert main(["--set", "lost_folow=0.3", "--data-dir", "/nonexistent/never"]) == 2
    assert "did you mean lost_follow" in capsys.readouterr().err


def test_the_debuggers_parameter_field_parses_like_set():
    from app.debugger.control import run_params
    from app.errors import ApiError

    assert run_params("") == {}
    assert run_params(" lost_follow=0.3 , proposals=8,") == {"lost_follow": 0.3, "proposals": 8}
    with pytest.raises(ApiError, match="Parameters: .*did you mean lost_follow"):
        run_params("lost_folow=0.3")
    with pytest.raises(ApiError, match="expected KEY=VALUE"):
        run_params("proposals")


def test_workflow_params_reach_its_passes_and_a_change_retracks_new_segments(tmp_path, media):
    with running_app(tmp_path) as client:
        vid = upload(client, media["v12"]).json()["id"]
        url = f"/api/videos/{vid}/workflow"
        bad = client.put(url, json={"params": {"proposals": 0.5}})
        assert bad.status_code == 422 and "proposals takes an integer" in bad.text
        wf = client.put(url, json={"params": {"proposals": 8}}).json()
        assert wf["params"] == {"proposals": 8}
        assert client.put(url, json={"seed": 1}).json()["params"] == {"proposals": 8}  # kept
        box = media["box12"]
        for f in (0, 11):
            assert client.post(f"/api/videos/{vid}/keyframes", json={"frame": f, "box": box})
        wait_idle(client, vid)
        (seg,) = client.get(f"/api/videos/{vid}/segments").json()["segments"]
        first = seg["forward_run"]
        for d in ("forward_run", "backward_run"):
            run = client.get(f"/api/runs/{seg[d]}").json()
            assert run["params"] == {"proposals": 8}
            assert _header(client, run["id"])["params"]["proposals"] == 8
        # new parameters: the split segment's forward pass is not taken over from the old one
        assert client.put(url, json={"params": {}}).json()["params"] == {}
        client.post(f"/api/videos/{vid}/keyframes", json={"frame": 5, "box": box})
        wait_idle(client, vid)
        segs = client.get(f"/api/videos/{vid}/segments").json()["segments"]
        head = next(s for s in segs if s["start_frame"] == 0)
        assert head["forward_run"] != first
        assert client.get(f"/api/runs/{head['forward_run']}").json()["params"] == {}
