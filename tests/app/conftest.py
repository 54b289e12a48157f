"""Shared fixtures for the web app tests."""

from __future__ import annotations

from typing import Any

import pytest

from tests.app.helpers import video_bytes


@pytest.fixture(scope="session")
def media(tmp_path_factory) -> dict[str, Any]:
    tmp = tmp_path_factory.mktemp("media")
    v12, box12 = video_bytes(tmp, 12)
    return {"v12": v12, "box12": box12}
