"""Rerun recordings: ``GET /api/runs/{id}/recording.rrd``, the web viewer's files at
``/rerun/``, and ``GET /runs/{id}/rerun``, a page that opens a run's recording in it.

All same-origin: the page iframes ``/rerun/?url=/api/runs/{id}/recording.rrd&...``, the
viewer fetches the ``.rrd`` from us; nothing listens anywhere else (see
:mod:`app.recording.viewer`).
"""

from __future__ import annotations

import html
from collections.abc import Iterator
from typing import IO, Annotated, Any

from fastapi import APIRouter, Path, Request, Response
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse, HTMLResponse, StreamingResponse

from app.deps import ServicesDep
from app.errors import ApiError
from app.recording.runs import Recordings, RecordingUnavailable
from app.recording.viewer import CSP, FILES, RERUN_VERSION, ViewerUnavailable
from app.storage import ID_PATTERN
from app.validation import require_run

router = APIRouter(tags=["recordings"])

RunId = Annotated[str, Path(pattern=ID_PATTERN, description="a run id")]
_ERRORS: dict[int | str, dict[str, Any]] = {
    404: {"description": "no such run"},
    409: {"description": "the run has no frames yet"},
    422: {"description": "invalid input"},
}
RRD_MEDIA_TYPE = "application/octet-stream"


def viewer_url(run_id: str, grant: str | None = None) -> str:
    """The embedded viewer opening a run's recording (same origin)."""
    # Token mode: the viewer's wasm fetches without cookies: a grant for this one path.
    extra = "" if grant is None else f"%3Fgrant%3D{grant}"
    return f"/rerun/?url=/api/runs/{run_id}/recording.rrd{extra}&hide_welcome_screen&renderer=webgl"


def _recordings(services: ServicesDep) -> Recordings:
    return services.runs.recordings


def _prefix(fh: IO[bytes], size: int) -> Iterator[bytes]:
    """The first ``size`` bytes of an open file (a live recording up to its last flush)."""
    try:
        left = size
        while left > 0:
            chunk = fh.read(min(left, 1 << 20))
            if not chunk:
                break
            left -= len(chunk)
            yield chunk
    finally:
        fh.close()


@router.get(
    "/api/runs/{run_id}/recording.rrd",
    response_class=Response,
    responses={200: {"content": {RRD_MEDIA_TYPE: {}}}, **_ERRORS},
)
async def get_recording(run_id: RunId, services: ServicesDep) -> Response:
    """The run's Rerun recording (``.rrd``): the frames traced so far while it runs, the
    whole run once it has stopped. Missing or stale recordings (a crash, a resume) are
    rebuilt from the trace first, which takes a moment (see :mod:`app.recording.runs`).
    409 while the run has no frame yet."""
    run = require_run(services, run_id)
    try:
        download = await run_in_threadpool(_recordings(services).download, run)
    except RecordingUnavailable as exc:
        raise ApiError(exc.status, exc.detail) from None
    headers = {
        "Content-Disposition": f'attachment; filename="{run_id}.rrd"',
        "Cache-Control": "no-cache",
    }
    if download.fh is not None:
        headers["Content-Length"] = str(download.size)
        headers["X-Recording-State"] = "live"
        return StreamingResponse(
            _prefix(download.fh, download.size), media_type=RRD_MEDIA_TYPE, headers=headers
        )
    headers["X-Recording-State"] = "complete"
    return FileResponse(download.path, media_type=RRD_MEDIA_TYPE, headers=headers)


def _asset(request: Request, services: ServicesDep, name: str) -> Response:
    media_type = FILES.get(name)
    if media_type is None:
        raise ApiError(404, f"/rerun/{name} is not part of the Rerun web viewer")
    viewer = _recordings(services).viewer
    headers = {
        "Content-Security-Policy": CSP,
        "X-Content-Type-Options": "nosniff",
        "Cache-Control": "no-cache",
    }
    try:
        if name == "index.html":
            return Response(viewer.index_html(), media_type=media_type, headers=headers)
        path = viewer.ensure() / name
    except ViewerUnavailable as exc:
        raise ApiError(503, str(exc)) from None
    stat = path.stat()
    etag = f'"rerun-{RERUN_VERSION}-{stat.st_size:x}-{int(stat.st_mtime_ns):x}"'
    if request.headers.get("if-none-match") == etag:
        return Response(status_code=304, headers={"ETag": etag, **headers})
    return FileResponse(path, media_type=media_type, headers={"ETag": etag, **headers})


@router.api_route("/rerun/", methods=["GET", "HEAD"], include_in_schema=False)
async def viewer_index(request: Request, services: ServicesDep) -> Response:
    return await run_in_threadpool(_asset, request, services, "index.html")


@router.api_route("/rerun/{name}", methods=["GET", "HEAD"], include_in_schema=False)
async def viewer_file(name: str, request: Request, services: ServicesDep) -> Response:
    """Rerun's web viewer (extracted from the rerun-sdk wheel on first use)."""
    return await run_in_threadpool(_asset, request, services, name)


_PAGE = """<!doctype html>
<html lang="en">
<head>
<meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>{title}</title>
{refresh}
<style>
  html, body {{ margin: 0; height: 100%; background: #0d1011; color: #cad8de;
               font: 14px system-ui, sans-serif; }}
  body {{ display: flex; flex-direction: column; }}
  header {{ display: flex; gap: 1.2em; align-items: baseline; padding: 6px 12px;
           background: #141414; border-bottom: 1px solid #2a2f31; }}
  header b {{ color: #fff; }}
  a {{ color: #7fb8ff; }}
  iframe {{ flex: 1; width: 100%; border: 0; }}
  .message {{ margin: auto; max-width: 40em; text-align: center; }}
</style>
</head>
<body>
<header>
  <b>TIMR Studio</b><span>run <code>{run_id}</code> ({status}, {frames} frame(s))</span>
  <a href="/api/runs/{run_id}/recording.rrd" download>download .rrd</a>
  <a href="/api/runs/{run_id}">run JSON</a>
  <span>{live_note}</span>
</header>
{body}
</body>
</html>
"""


@router.get(
    "/runs/{run_id}/rerun",
    response_class=HTMLResponse,
    responses={404: {"description": "no such run"}, 422: {"description": "invalid input"}},
)
def recording_page(run_id: RunId, services: ServicesDep, request: Request) -> HTMLResponse:
    """A page that shows the run's recording in the embedded Rerun viewer (a run with no
    frames yet gets a message that reloads until it has some)."""
    run = require_run(services, run_id)
    active = run.status in ("queued", "running")
    if run.frames_done == 0 and run.last_frame is None:
        refresh = '<meta http-equiv="refresh" content="2">' if active else ""
        what = "reloads by itself" if active else "has nothing to show"
        body = (
            f'<div class="message"><p>Run <code>{run_id}</code> has no frames yet '
            f"({html.escape(run.status)}). This page {what}.</p></div>"
        )
    else:
        refresh = ""
        signer = getattr(request.app.state, "signer", None)
        grant = None if signer is None else signer.grant(f"/api/runs/{run_id}/recording.rrd")
        src = html.escape(viewer_url(run_id, grant), quote=True)
        body = f'<iframe id="rerun" title="Rerun viewer" src="{src}"></iframe>'
    note = "in progress: reload to see later frames" if active else ""
    page = _PAGE.format(
        title=f"run {run_id} - Rerun",
        refresh=refresh,
        run_id=run_id,
        status=html.escape(run.status),
        frames=run.frames_done,
        live_note=note,
        body=body,
    )
    return HTMLResponse(page, headers={"Cache-Control": "no-cache"})
