"""What routes share, as FastAPI dependencies."""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from typing import Annotated, Any

from fastapi import Depends, Request

from app.annotation.state import AnnotationManager
from app.db import Store
from app.errors import ApiError
from app.events import EventHub
from app.jobs import RunManager
from app.media import FrameServer
from app.settings import Settings
from app.storage import DataDir


@dataclass
class Services:
    """The app's long-lived parts (one set per :func:`app.main.create_app`)."""

    settings: Settings
    data: DataDir
    store: Store
    frames: FrameServer
    hub: EventHub
    runs: RunManager
    ingest: Any = None  # app.ingest.Ingest: uploads processed in the background
    viser_url: str | None = None  # set by the viser integration when it runs
    annotation: AnnotationManager = field(default_factory=AnnotationManager)  # app.annotation
    _uploads: int = 0
    _upload_lock: threading.Lock = field(default_factory=threading.Lock)

    def begin_upload(self) -> None:
        with self._upload_lock:
            if self._uploads >= self.settings.max_concurrent_uploads:
                raise ApiError(429, "too many uploads in progress; try again shortly")
            self._uploads += 1

    def end_upload(self) -> None:
        with self._upload_lock:
            self._uploads -= 1


def get_services(request: Request) -> Services:
    services: Services = request.app.state.services
    return services


ServicesDep = Annotated[Services, Depends(get_services)]
