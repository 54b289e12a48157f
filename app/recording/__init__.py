"""Rerun recordings of runs (issue 6).

- :mod:`app.recording.recorder`: a trace (+ frame images) -> one ``rr.RecordingStream``
  per run, written to an ``.rrd`` (also used by ``timr track --rrd``);
- :mod:`app.recording.runs`: each run's recording on disk (live, finished, rebuilt from
  the trace when missing or stale, removed with the run);
- :mod:`app.recording.viewer`: Rerun's web viewer files, served by our backend at
  ``/rerun/`` (routes in :mod:`app.routers.recording`).
"""
