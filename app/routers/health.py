from __future__ import annotations

from fastapi import APIRouter, Request

from app import __version__
from app.deps import ServicesDep
from app.schemas import Health

router = APIRouter(prefix="/api", tags=["health"])


@router.get("/health", response_model=Health)
def health(services: ServicesDep, request: Request) -> Health:
    """``viser_url``: the URL a browser opens for the debugger (on this origin, as the
    request reached it), or null when the debugger is off."""
    url = None
    if services.viser_url is not None:
        url = str(request.base_url).rstrip("/") + services.viser_url
    return Health(status="ok", version=__version__, viser_url=url)
