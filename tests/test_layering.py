"""The layering contracts (``[tool.importlinter]`` in pyproject.toml, run by ``.ci/run``):
kept by the code as it is, and broken by one deliberately wrong import in a copy of it."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("importlinter", reason="import-linter (dev extra) is not installed")

REPO = Path(__file__).resolve().parents[1]
LINT_IMPORTS = Path(sys.executable).parent / "lint-imports"


def _lint(root: Path) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ, PYTHONPATH=str(root))  # this tree's packages, not the installed ones
    return subprocess.run(
        [str(LINT_IMPORTS), "--no-cache", "--no-logo"],
        cwd=root,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_the_code_keeps_every_contract() -> None:
    result = _lint(REPO)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "0 broken" in result.stdout and "BROKEN" not in result.stdout
    assert _verdict(result.stdout, "tracker_core never imports app") == "KEPT"


@pytest.fixture
def tree_copy(tmp_path: Path) -> Path:
    """The packages' sources and the contracts, copied."""
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc", "weights", "static")
    for package in ("tracker_core", "app"):
        shutil.copytree(REPO / package, tmp_path / package, ignore=ignore)
    shutil.copy(REPO / "pyproject.toml", tmp_path / "pyproject.toml")
    return tmp_path


@pytest.mark.parametrize(
    ("module", "bad_import", "contract", "chain"),
    [
        (
            "tracker_core/boxes.py",
            "import app.server",
            "tracker_core never imports app",
            "tracker_core.boxes -> app.server",
        ),
        (
            "tracker_core/metrics.py",
            "import rerun",
            "tracker_core never imports app",
            "tracker_core.metrics -> rerun",
        ),
        (
            "app/routers/health.py",
            "from app.debugger import model",
            "the API routers don't import the debugger",
            "app.routers.health -> app.debugger.model",
        ),
        (
            "app/recording/viewer.py",
            "import app.debugger.geometry",
            "the recording (Rerun) adapter doesn't import the debugger",
            "app.recording.viewer -> app.debugger.geometry",
        ),
        (
            "app/debugger/geometry.py",
            "from app.recording import runs",
            "the debugger (viser) adapter doesn't import the recording",
            "app.debugger.geometry -> app.recording.runs",
        ),
        (
            "app/debugger/model.py",
            "import app.debugger.session",
            "no import cycles between the app.debugger modules",
            ".model -> .session",
        ),
    ],
)
def test_a_deliberately_broken_import_fails_the_check(
    tree_copy: Path, module: str, bad_import: str, contract: str, chain: str
) -> None:
    path = tree_copy / module
    path.write_text(path.read_text() + f"\n{bad_import}  # deliberately against the layering\n")
    result = _lint(tree_copy)
    out = result.stdout
    assert result.returncode == 1, out + result.stderr
    assert _verdict(out, contract) == "BROKEN", out
    assert chain in out, out  # the report names the offending import


def _verdict(report: str, contract: str) -> str:
    """KEPT or BROKEN for one contract (its name may wrap over lines in the summary)."""
    text = " ".join(report.split())
    tail = text[text.index(contract) :]
    found = {word: tail.find(word) for word in ("KEPT", "BROKEN") if word in tail}
    return min(found, key=lambda word: found[word])
