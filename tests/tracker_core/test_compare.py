"""``timr compare``: two evaluations paired run by run, on crafted summaries."""

from __future__ import annotations

import json

import pytest

from app.cli import main
from tracker_core.compare import CompareError, compare, load_summary


def _summary(aucs: dict[str, list[float]], tracker: str = "timr-mt", first_seed: int = 0):
    """What `timr eval` writes, as far as the comparison reads it."""
    return {
        "trackers": {
            tracker: {
                "sequences": {
                    name: {"seeds": [{"seed": first_seed + i, "auc": v} for i, v in enumerate(vs)]}
                    for name, vs in aucs.items()
                }
            }
        }
    }


A = {"s1": [0.5, 0.6, 0.7], "s2": [0.2, 0.3, 0.4], "s3": [0.8, 0.8, 0.8]}


def test_a_uniform_gain_is_exact_and_its_interval_is_a_point():
    b = {k: [v + 0.05 for v in vs] for k, vs in A.items()}
    c = compare(_summary(A), _summary(b))
    assert c.diff == pytest.approx(0.05)
    assert c.ci == pytest.approx((0.05, 0.05))
    assert c.seeds_ahead == 3 and c.gains == c.losses == 0 and c.unpaired == 0
    assert c.verdict.startswith("B ahead")
    assert [q.key for q in c.sequences] == ["s1", "s2", "s3"]
    assert c.mean_a == pytest.approx((0.6 + 0.3 + 0.8) / 3)


def test_one_flip_makes_the_mean_move_but_not_the_verdict():
    b = {k: list(vs) for k, vs in A.items()}
    b["s2"][1] = 0.9  # one run held instead of lost: +0.6
    c = compare(_summary(A), _summary(b))
    assert c.diff == pytest.approx(0.6 / 9)
    assert c.gains == 1 and c.losses == 0
    assert c.seeds_ahead == 1
    lo, hi = c.ci
    assert lo <= 0.0 < c.diff < hi  # a single run: no difference shown
    assert c.verdict.startswith("no difference")


def test_a_uniform_loss_is_behind():
    b = {k: [v - 0.1 for v in vs] for k, vs in A.items()}
    assert compare(_summary(A), _summary(b)).verdict.startswith("B behind")


def test_pairs_only_shared_runs_and_filters_seeds():
    more = {k: vs + [0.0, 0.0, 0.0] for k, vs in A.items()}  # seeds 3-5 as well
    c = compare(_summary(more), _summary(A))
    assert [s.key for s in c.seeds] == [0, 1, 2] and c.unpaired == 9
    assert c.diff == pytest.approx(0.0)
    later = compare(_summary(more), _summary(A), seeds=(1, 2))
    assert [s.key for s in later.seeds] == [1, 2] and later.unpaired == 0


def test_a_deterministic_trackers_single_runs_pair_with_every_seed():
    csrt = {"s1": [0.55], "s2": [0.35], "s3": [0.75]}  # seed 0 only
    c = compare(_summary(A), _summary(csrt, "csrt"))
    assert c.repeated == "B" and c.unpaired == 0 and c.tracker_b == "csrt"
    assert [s.key for s in c.seeds] == [0, 1, 2]
    assert c.diff == pytest.approx(-0.05 / 3)
    assert [round(q.diff, 3) for q in c.sequences] == [-0.05, 0.05, -0.05]
    assert compare(_summary(csrt, "csrt"), _summary(A)).repeated == "A"
    assert compare(_summary(csrt), _summary(csrt)).repeated is None  # both single: as they are


@pytest.mark.parametrize(
    "a, b, kwargs, message",
    [
        (_summary(A), _summary(A, first_seed=10), {}, "share no"),
        (_summary(A), _summary({"s1": [0.5, 0.6, 0.7], "s2": [0.2]}), {}, "missing"),
        (_summary(A), _summary(A, "csrt"), {"tracker_b": "timr-mt"}, "no tracker 'timr-mt'"),
        ({"config": {}}, _summary(A), {}, "not a `timr eval` summary"),
        ([1, 2], _summary(A), {}, "not a `timr eval` summary"),
        ({"trackers": {"timr-mt": {"sequences": {"s1": {}}}}}, _summary(A), {}, "malformed"),
        (
            {"trackers": {**_summary(A)["trackers"], **_summary(A, "csrt")["trackers"]}},
            _summary(A),
            {},
            "name one with --tracker",
        ),
    ],
)
def test_summaries_that_cannot_be_paired_are_clear_errors(a, b, kwargs, message):
    with pytest.raises(CompareError, match=message):
        compare(a, b, **kwargs)


def test_the_cli_reads_eval_folders_and_prints_the_verdict(tmp_path, capsys):
    for name, aucs in (("a", A), ("b", {k: [v + 0.05 for v in vs] for k, vs in A.items()})):
        (tmp_path / name).mkdir()
        (tmp_path / name / "summary.json").write_text(json.dumps(_summary(aucs)))
    assert main(["compare", str(tmp_path / "a"), str(tmp_path / "b"), "--seeds", "0,2"]) == 0
    out = capsys.readouterr().out
    assert "B - A = +0.050" in out and "B ahead on 2 of 2 seeds" in out
    assert "verdict: B ahead" in out and "\ns2 " in out
    assert main(["compare", str(tmp_path / "a"), str(tmp_path / "nowhere")]) == 2
    assert "no such file" in capsys.readouterr().err


def test_load_summary_rejects_a_file_that_is_not_json(tmp_path):
    bad = tmp_path / "summary.json"
    bad.write_text("{ not json")
    with pytest.raises(CompareError, match="not JSON"):
        load_summary(tmp_path)
