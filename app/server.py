"""``timr serve``: run the web app with uvicorn.

    timr serve [--host 127.0.0.1] [--port 8000] [--data-dir DIR] [--token TOKEN]
               [--max-upload-mb 500] [--concurrency 1] [--torch-threads N] [--no-demo]
               [--set KEY=VALUE ...]

The ``timr`` CLI (app.cli, the composition root) imports this module only when ``serve`` is
asked for, so ``timr track/eval/train`` start without the web stack: it calls
:func:`add_arguments` on its subparser and :func:`run` with the parsed namespace.
``python -m app`` is the same command.

Binding to anything but a loopback address needs a token (``--token`` or ``$TIMR_TOKEN``,
which keeps it out of the process list); the server refuses to start without one.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from collections.abc import Sequence
from pathlib import Path

from app.settings import MB, Settings, auto_torch_threads, default_data_dir, is_loopback

log = logging.getLogger("timr.serve")
#: uvicorn's WebSocket settings for the proxied debugger: viser's message limit, and no
#: per-message deflate (it costs CPU on every frame and viser turns it off itself).
WS_OPTIONS = {"ws_max_size": 50 * MB, "ws_per_message_deflate": False}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--host", default="127.0.0.1", help="bind address (default: loopback)")
    parser.add_argument("--port", type=int, default=8000)
    parser.add_argument(
        "--data-dir",
        type=Path,
        default=None,
        help=f"library folder (default: $TIMR_DATA_DIR or {default_data_dir()})",
    )
    parser.add_argument(
        "--token",
        default=None,
        help="API token every request must send (Authorization: Bearer ...); "
        "required off loopback; default $TIMR_TOKEN",
    )
    parser.add_argument("--max-upload-mb", type=float, default=500.0)
    parser.add_argument("--concurrency", type=int, default=1, help="runs tracked at once")
    parser.add_argument(
        "--torch-threads",
        type=int,
        default=None,
        help="torch threads (default: (cores - 1) / concurrency, at least 1)",
    )
    parser.add_argument("--no-demo", action="store_true", help="do not seed the demo video")
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a TIMR tracker parameter (tracker_core.params.TrackerParams) for every run of "
        "this server; a run's own params override it; repeatable",
    )
    parser.add_argument("--log-level", default="info", choices=["debug", "info", "warning"])


def settings_from_args(args: argparse.Namespace) -> Settings:
    """The settings the arguments ask for; ValueError for any it refuses."""
    from tracker_core.params import FIXED_FIELDS, TrackerParams, parse_overrides, with_changes

    params = None
    if args.set:
        params = with_changes(TrackerParams(), parse_overrides(args.set), FIXED_FIELDS)
    token = args.token or os.environ.get("TIMR_TOKEN") or None
    return Settings(
        data_dir=args.data_dir or default_data_dir(),
        host=args.host,
        port=args.port,
        token=token,
        max_upload_bytes=int(args.max_upload_mb * MB),
        concurrency=args.concurrency,
        torch_threads=args.torch_threads or auto_torch_threads(args.concurrency),
        seed_demo=not args.no_demo,
        tracker_params=params,
    )


def run(args: argparse.Namespace) -> int:
    """Start uvicorn; returns the exit status (2 for settings it refuses)."""
    logging.basicConfig(
        level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s"
    )
    try:
        settings = settings_from_args(args)
    except ValueError as exc:
        print(f"timr serve: {exc}", file=sys.stderr)
        return 2
    if not is_loopback(settings.host) and settings.token is None:
        print(
            f"timr serve: refusing to bind {settings.host} without --token: anyone on the "
            "network could upload files and run jobs. Pass --token (or set TIMR_TOKEN), "
            "or bind 127.0.0.1.",
            file=sys.stderr,
        )
        return 2

    import uvicorn

    from app.main import create_app

    app = create_app(settings)
    hub = app.state.services.hub

    class Server(uvicorn.Server):
        def handle_exit(self, sig: int, frame: object) -> None:
            # Open event streams would hold a graceful shutdown up: end them first (clients
            # reconnect with Last-Event-ID once the server is back).
            hub.end_streams()
            super().handle_exit(sig, frame)  # type: ignore[arg-type]

    config = uvicorn.Config(
        app,
        host=settings.host,
        port=settings.port,
        log_level=args.log_level,
        timeout_graceful_shutdown=int(settings.shutdown_grace_seconds) + 5,
        **WS_OPTIONS,
    )
    shown = f"[{settings.host}]" if ":" in settings.host else settings.host
    log.info("TIMR Studio on http://%s:%d/ (data: %s)", shown, settings.port, settings.data_dir)
    Server(config).run()
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="timr serve", description=__doc__.split("\n\n")[0])
    add_arguments(parser)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
