"""TIMR Studio's web app: a FastAPI server over :mod:`tracker_core` (SPEC section 5).

``create_app`` is in :mod:`app.main`; ``timr serve`` (:mod:`app.server`) starts it.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("timr-studio")
except PackageNotFoundError:  # running from a checkout that was never installed
    __version__ = "0.0.0+unknown"
