from __future__ import annotations

import dataclasses

from fastapi import APIRouter, Request

from app import __version__
from app.deps import ServicesDep
from app.schemas import Health, TrackerParamOut
from tracker_core.params import FIXED_FIELDS, JSON_TYPES, TrackerParams

router = APIRouter(prefix="/api", tags=["health"])


@router.get("/health", response_model=Health)
def health(services: ServicesDep, request: Request) -> Health:
    """``viser_url``: the URL a browser opens for the debugger (on this origin, as the
    request reached it), or null when the debugger is off."""
    url = None
    if services.viser_url is not None:
        url = str(request.base_url).rstrip("/") + services.viser_url
    return Health(status="ok", version=__version__, viser_url=url)


@router.get("/tracker-params", response_model=list[TrackerParamOut])
def tracker_params(services: ServicesDep) -> list[TrackerParamOut]:
    """The TIMR tracker parameters a run's (or a workflow's) ``params`` may change, with
    this server's value (``timr serve --set``, else the core default) and the JSON type."""
    defaults = TrackerParams()
    current = services.settings.tracker_params or defaults
    return [
        TrackerParamOut(
            name=f.name,
            type=JSON_TYPES[type(getattr(defaults, f.name))],
            value=getattr(current, f.name),
            default=getattr(defaults, f.name),
        )
        for f in dataclasses.fields(TrackerParams)
        if f.name not in FIXED_FIELDS
    ]
