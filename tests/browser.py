"""Headless Chromium for the browser tests and benchmarks: Debian's ``chromium`` driven by
playwright (never ``playwright install``, which downloads a browser). NOTES-viz lists the
flags that work on these machines."""

from __future__ import annotations

from pathlib import Path

CHROMIUM = Path("/usr/bin/chromium")
FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]
MISSING = f"no Chromium at {CHROMIUM} (apt-get install chromium)"
