from __future__ import annotations

from fastapi import APIRouter

from app import __version__
from app.deps import ServicesDep
from app.schemas import Health

router = APIRouter(prefix="/api", tags=["health"])


@router.get("/health", response_model=Health)
def health(services: ServicesDep) -> Health:
    return Health(status="ok", version=__version__, viser_url=services.viser_url)
