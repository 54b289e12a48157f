"""Shared fixtures: where ../shared/data is (absent on a user's machine)."""

from __future__ import annotations

from pathlib import Path

import pytest

DATA_ROOT = Path(__file__).resolve().parents[1].parent / "shared" / "data"


@pytest.fixture(scope="session")
def data_root() -> Path:
    if not DATA_ROOT.is_dir():
        pytest.skip(f"real sequences not found at {DATA_ROOT} (only on the team's machines)")
    return DATA_ROOT
