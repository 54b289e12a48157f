"""Shared fixtures for the web app tests."""

from __future__ import annotations

from typing import Any

import pytest

from tests.app.helpers import running_app, video_bytes


@pytest.fixture(scope="session")
def media(tmp_path_factory) -> dict[str, Any]:
    tmp = tmp_path_factory.mktemp("media")
    v12, box12 = video_bytes(tmp, 12)
    return {"v12": v12, "box12": box12}


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    """A test app of its own per module (fresh data dir, the fast tracker settings)."""
    with running_app(tmp_path_factory.mktemp("data")) as c:
        yield c
