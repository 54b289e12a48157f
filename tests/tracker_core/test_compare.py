"""``timr compare``: two evaluations paired run by run, on crafted summaries (`timr eval`
summaries and annotation-effort JSONs)."""

from __future__ import annotations

import json

import pytest

from app.cli import main
from tracker_core.compare import (
    CompareError,
    compare,
    compare_effort,
    format_effort_comparison,
    load_summary,
    summary_kind,
)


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


# --------------------------------------------------------------------------- annotation effort

FRAMES = {"s1": 100, "s2": 300}


def _effort(
    counts: dict[str, list[int]],
    workflow: str = "segments",
    frames: dict[str, int] = FRAMES,
    first_seed: int = 1,
):
    """What bench/annotation_effort.py writes, as far as the comparison reads it."""
    return {
        "workflows": {
            workflow: {
                "sequences": {
                    name: {
                        "frames": frames[name],
                        "runs": [
                            {"seed": first_seed + i, "corrections": c} for i, c in enumerate(cs)
                        ],
                    }
                    for name, cs in counts.items()
                }
            }
        },
        "tracker": "TrackerParams()",
    }


EA = {"s1": [4, 6], "s2": [3, 3]}  # seeds 1, 2
EB = {"s1": [2, 2], "s2": [3, 3]}


def test_effort_is_corrections_per_100_frames_weighted_by_frames():
    c = compare_effort(_effort(EA), _effort(EB))
    assert c.workflow_a == c.workflow_b == "segments" and c.frames == (100, 300)
    # per sequence: 100 * mean corrections / frames
    assert [(q.key, q.a, q.b) for q in c.sequences] == [("s1", 5.0, 2.0), ("s2", 1.0, 1.0)]
    # per seed: 100 * (4 + 3) / 400, 100 * (6 + 3) / 400; B 100 * (2 + 3) / 400 on both
    assert [(s.key, s.a, s.b) for s in c.seeds] == [(1, 1.75, 1.25), (2, 2.25, 1.25)]
    # 100 * (5 + 3) / 400 (not the mean of the sequences' rates, 3.0), B 100 * (2 + 3) / 400
    assert c.mean_a == pytest.approx(2.0) and c.mean_b == pytest.approx(1.25)
    assert c.diff == pytest.approx(-0.75) and c.seeds_fewer == 2
    assert c.fewer == 1 and c.more == 0  # s1 seed 2: 6 -> 2; seed 1's 4 -> 2 is under 3
    assert compare_effort(_effort(EA), _effort(EB), flip=2).fewer == 2
    assert c.unpaired == 0


def test_an_effort_cut_in_proportion_to_length_is_exact_and_lower_is_better():
    cut = {"s1": [3, 5], "s2": [0, 0]}  # one correction per 100 frames fewer on every run
    fewer = compare_effort(_effort(EA), _effort(cut))
    assert fewer.diff == pytest.approx(-1.0)
    assert fewer.ci == pytest.approx((-1.0, -1.0))
    assert fewer.verdict.startswith("B needs fewer corrections")
    more = compare_effort(_effort(cut), _effort(EA))
    assert more.ci == pytest.approx((1.0, 1.0)) and more.seeds_fewer == 0
    assert more.verdict.startswith("B needs more corrections")


def test_one_effort_flip_does_not_make_a_verdict():
    b = {"s1": [4, 2], "s2": [3, 3]}  # s1 seed 2 only: 6 -> 2
    c = compare_effort(_effort(EA), _effort(b))
    assert c.diff == pytest.approx(100 * -4 / 2 / 400)
    lo, hi = c.ci
    assert lo < c.diff < hi == pytest.approx(0.0)  # resamples without that run give 0
    assert c.verdict.startswith("no difference") and c.fewer == 1


def test_effort_seeds_filter_and_unpaired_runs():
    more = {"s1": [4, 6, 9], "s2": [3, 3, 9]}  # seed 3 in A only
    c = compare_effort(_effort(more), _effort(EB))
    assert [s.key for s in c.seeds] == [1, 2] and c.unpaired == 2
    assert c.mean_a == pytest.approx(2.0)
    second = compare_effort(_effort(more), _effort(EB), seeds=(2,))
    assert [s.key for s in second.seeds] == [2] and second.unpaired == 0
    assert second.mean_a == pytest.approx(2.25) and second.diff == pytest.approx(-1.0)
    with pytest.raises(CompareError, match="share no"):
        compare_effort(_effort(EA), _effort(EB, first_seed=0), seeds=(0,))


def test_effort_workflows_are_chosen_like_trackers():
    both = _effort(EA)
    both["workflows"].update(_effort(EB, "review")["workflows"])
    with pytest.raises(CompareError, match=r"A holds 2 workflows \(review, segments\): name one"):
        compare_effort(both, _effort(EB))
    assert compare_effort(both, _effort(EB), "review").diff == pytest.approx(0.0)
    with pytest.raises(CompareError, match=r"B has no workflow 'review' \(segments\)"):
        compare_effort(_effort(EA), _effort(EB), "segments", "review")
    # the bench names a variant's workflow after its override: --workflow-b picks it
    variant = _effort(EB, "segments+rejected_negatives=0")
    assert compare_effort(both, variant, "segments").workflow_b == "segments+rejected_negatives=0"


@pytest.mark.parametrize(
    "a, b, message",
    [
        (
            _effort(EA),
            _effort(EB, frames={"s1": 100, "s2": 299}),
            "s2: A annotated 300 frames, B 299",
        ),
        (_effort(EA), {"workflows": {}}, "B: not an annotation-effort JSON"),
        (_summary(A), _effort(EB), "A: not an annotation-effort JSON"),
        (_effort({"s1": [1, 1], "s2": [1]}), _effort(EB), "missing"),
        (
            {"workflows": {"segments": {"sequences": {"s1": {"runs": []}}}}},
            _effort(EB),
            "malformed",
        ),
    ],
)
def test_effort_results_that_cannot_be_paired_are_clear_errors(a, b, message):
    with pytest.raises(CompareError, match=message):
        compare_effort(a, b)


def test_a_frame_count_differing_on_an_unpaired_sequence_is_left_out():
    b = _effort({**EB, "s3": [1, 1]}, frames={**FRAMES, "s3": 50})
    a = _effort({**EA, "s3": [1]}, frames={**FRAMES, "s3": 60})  # s3 seed 2 missing in A
    c = compare_effort(a, b, seeds=(2,))
    assert [q.key for q in c.sequences] == ["s1", "s2"] and c.unpaired == 1
    with pytest.raises(CompareError, match="s3: A annotated 60 frames, B 50"):
        compare_effort(a, b, seeds=(1,))


def test_summary_kind_tells_the_formats_apart_and_refuses_a_mix():
    assert summary_kind(_summary(A), _summary(A)) == "eval"
    assert summary_kind(_effort(EA), _effort(EB)) == "effort"
    with pytest.raises(CompareError, match="A is a `timr eval` summary, B an annotation-effort"):
        summary_kind(_summary(A), _effort(EB))
    with pytest.raises(CompareError, match="B: neither a `timr eval` summary"):
        summary_kind(_effort(EA), {"config": {}})


def test_the_effort_table_shows_frames_and_rates():
    text = format_effort_comparison(compare_effort(_effort(EA), _effort(EB)), "a.json", "b.json")
    assert text.splitlines()[0] == "A = a.json (segments), B = b.json (segments)"
    assert "\ns1           100   5.000   2.000  -3.000\n" in text
    assert "A 2.000 ± 0.250 (8.0 corrections), B 1.250 ± 0.000 (5.0)" in text


def test_the_cli_compares_effort_jsons(tmp_path, capsys):
    (tmp_path / "a.json").write_text(json.dumps(_effort(EA)))
    (tmp_path / "b.json").write_text(json.dumps(_effort(EB)))
    a, b = str(tmp_path / "a.json"), str(tmp_path / "b.json")
    assert main(["compare", a, b, "--workflow", "segments"]) == 0
    out = capsys.readouterr().out
    assert "B - A = -0.750 per 100 frames" in out and "B needs fewer on 2 of 2 seeds" in out
    assert "flips (|B - A| >= 3 corrections on one sequence and seed): 1 fewer, 0 more" in out
    assert "verdict: no difference shown" in out  # s2 alone, drawn twice, gives 0
    assert main(["compare", a, b, "--flip", "2", "--seeds", "2"]) == 0
    assert "1 fewer, 0 more, of 2 runs" in capsys.readouterr().out
    (tmp_path / "eval").mkdir()
    (tmp_path / "eval" / "summary.json").write_text(json.dumps(_summary(A)))
    assert main(["compare", a, str(tmp_path / "eval")]) == 2
    assert "compare like with like" in capsys.readouterr().err
    assert main(["compare", a, b, "--tracker", "timr-mt"]) == 2
    assert "--tracker is for `timr eval` results" in capsys.readouterr().err
    assert main(["compare", a, b, "--workflow", "review"]) == 2
    assert "A has no workflow 'review' (segments)" in capsys.readouterr().err
    ev = str(tmp_path / "eval")
    assert main(["compare", ev, ev, "--workflow", "segments"]) == 2
    assert "--workflow is for annotation-effort JSONs" in capsys.readouterr().err
