"""``create_app(settings)``: the FastAPI application.

Start-up (the lifespan): runs a dead server left ``queued``/``running`` become
``interrupted``; files no database row owns are removed; on the very first start an empty
library gets a synthetic demo video; the tracker workers start. Shutdown stops running runs
at their next frame boundary (they read ``interrupted`` and can be resumed).
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

import torch
from fastapi import FastAPI
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse, JSONResponse, Response
from fastapi.staticfiles import StaticFiles
from fastapi_offline import FastAPIOffline

from app import __version__
from app.db import Store, VideoRecord
from app.debugger import proxy as debugger_proxy
from app.deps import Services
from app.errors import install_handlers
from app.events import EventHub
from app.groundtruth import save_groundtruth
from app.ingest import Ingest
from app.jobs import RunManager
from app.media import FrameServer, open_video_checked
from app.routers import annotation, health, login, recording, runs, videos
from app.security import GuardMiddleware, SessionSigner, load_secret
from app.settings import Settings, get_settings
from app.storage import DataDir, new_id
from tracker_core.synthetic import SyntheticConfig, make_sequence, write_video

log = logging.getLogger(__name__)

DEMO_NAME = "demo (synthetic)"


def seed_demo(services: Services) -> VideoRecord | None:
    """Once per data dir: a rendered demo video with its first ground-truth box suggested,
    so a new user can start a run at once. Deleting it does not bring it back."""
    store, settings = services.store, services.settings
    if not settings.seed_demo or store.get_meta("demo_seeded") is not None:
        return None
    if store.count_videos() > 0:
        store.set_meta("demo_seeded", "library was not empty")
        return None
    width, height = settings.demo_size
    side = min(width, height)
    config = SyntheticConfig(
        width=width,
        height=height,
        n_frames=settings.demo_frames,
        target_size=(0.1 * side, 0.25 * side),
    )
    synthetic = make_sequence(config)
    video_id = new_id()
    folder = services.data.video_dir(video_id)
    folder.mkdir(parents=True)
    path = folder / "source.mp4"
    write_video(synthetic.frames, path, fps=30.0)
    save_groundtruth(folder, synthetic.groundtruth)  # the debugger shows it, with IoU
    seq = open_video_checked(path, settings)
    record = VideoRecord(
        id=video_id,
        name=DEMO_NAME,
        kind="video",
        filename=path.name,
        frames=len(seq),
        fps=getattr(seq.source, "fps", None),
        width=seq.width,
        height=seq.height,
        rotation=0,
        size_bytes=path.stat().st_size,
        init_box=tuple(float(v) for v in synthetic.groundtruth[0]),  # type: ignore[arg-type]
        created_at=time.time(),
    )
    store.add_video(record)
    store.set_meta("demo_seeded", video_id)
    services.frames.adopt(video_id, seq)
    log.info("seeded the library with %s (%s)", DEMO_NAME, video_id)
    return record


def _recover(services: Services) -> None:
    interrupted = services.store.mark_interrupted()
    if interrupted:
        log.warning("%d run(s) were cut off by a server stop: interrupted", len(interrupted))
    services.data.clean(
        {v.id for v in services.store.list_videos()},
        {r.id for r in services.store.list_runs(limit=10**9)},
    )
    seed_demo(services)


@asynccontextmanager
async def _lifespan(app: FastAPI) -> AsyncIterator[None]:
    services: Services = app.state.services
    settings = services.settings
    services.hub.bind(asyncio.get_running_loop())
    threads_before = torch.get_num_threads()
    if settings.torch_threads:
        torch.set_num_threads(settings.torch_threads)
    await run_in_threadpool(_recover, services)
    services.runs.start()
    services.ingest.start()
    services.ingest.resume()  # uploads a stopped server left processing
    app.state.debugger = None
    if settings.viser_port:
        from app.debugger.server import start_debugger  # imports viser: only when wanted

        app.state.debugger = start_debugger(services, asyncio.get_running_loop())
    try:
        yield
    finally:
        if app.state.debugger is not None:
            await run_in_threadpool(app.state.debugger.stop)
            app.state.debugger, services.viser_url = None, None
        services.hub.end_streams()
        services.ingest.stop()
        # The store stays open: a restarted lifespan (or a late worker) still uses it.
        await run_in_threadpool(services.runs.stop)
        services.frames.close()
        torch.set_num_threads(threads_before)


def create_app(settings: Settings | None = None) -> FastAPI:
    """The app over ``settings`` (default: :func:`get_settings`, from the environment)."""
    settings = settings or get_settings()
    data = DataDir(settings.data_dir)
    data.create()
    store = Store(data.database)
    hub = EventHub()
    frames = FrameServer(data, settings)
    services = Services(
        settings=settings,
        data=data,
        store=store,
        frames=frames,
        hub=hub,
        runs=RunManager(store, data, hub, settings),
        ingest=Ingest(store, data, frames, settings),
    )
    app = FastAPIOffline(  # /docs with its assets served from the package
        redoc_url=None,  # ReDoc's bundle fetches a logo from cdn.redoc.ly: left out
        favicon_url="/favicon.svg",
        static_url="/docs-static",
        swagger_ui_parameters={"validatorUrl": None},  # no call to validator.swagger.io
        title="TIMR Studio",
        version=__version__,
        summary="Upload videos, run the TIMR tracker, watch it live, correct and export.",
        lifespan=_lifespan,
    )
    app.state.services = services
    # Routes read settings through Depends(get_settings): bind this app's own.
    app.dependency_overrides[get_settings] = lambda: settings
    install_handlers(app)
    signer = None
    if settings.token is not None:
        secret = load_secret(data.root / "session.key")
        signer = SessionSigner(settings.token, secret, int(settings.session_hours * 3600))
    app.state.signer = signer
    app.add_middleware(GuardMiddleware, settings=settings, signer=signer)
    app.include_router(login.router)  # token mode: the login page and the session cookie
    app.include_router(debugger_proxy.router)  # /debugger/: viser on this origin
    app.include_router(health.router)
    app.include_router(videos.router)
    app.include_router(runs.router)
    app.include_router(annotation.router)  # the segment workflow (app.annotation)
    app.include_router(recording.router)  # .rrd downloads, /rerun/ viewer, run pages
    _mount_static(app, settings)
    return app


def _mount_static(app: FastAPI, settings: Settings) -> None:
    static = settings.static_dir
    index = static / "index.html"

    @app.get("/", include_in_schema=False, response_model=None)
    def landing() -> Response:
        if not index.is_file():
            return JSONResponse({"detail": "the landing page is not installed"}, 404)
        return FileResponse(index, media_type="text/html")

    favicon = static / "favicon.svg"

    @app.get("/favicon.svg", include_in_schema=False, response_model=None)
    @app.get("/favicon.ico", include_in_schema=False, response_model=None)
    def icon() -> Response:  # browsers ask for /favicon.ico on every page without a link
        if not favicon.is_file():
            return Response(status_code=404)
        cache = {"Cache-Control": "public, max-age=86400"}
        return FileResponse(favicon, media_type="image/svg+xml", headers=cache)

    if static.is_dir():
        app.mount("/static", StaticFiles(directory=static), name="static")
