"""The viser debugger (issue 7): select the target, step through frames and refinement
iterations, inspect failures, correct and re-run, export. An adapter over the backend's
in-process services; ``tracker_core`` knows nothing of it.

- :mod:`app.debugger.geometry`, :mod:`app.debugger.model`: pure (no viser), unit-tested.
- :mod:`app.debugger.session`: one browser tab's state and callbacks, over
  :mod:`~app.debugger.panel` (widgets), :mod:`~app.debugger.scene` (frame, overlays,
  camera), :mod:`~app.debugger.render` (what a frame shows), :mod:`~app.debugger.playback`
  and :mod:`~app.debugger.control` (runs, exports).
- :mod:`app.debugger.host`: what a session needs from its debugger (a protocol).
- :mod:`app.debugger.server`: the viser server, started by :func:`app.main.create_app`'s
  lifespan when ``settings.viser_port`` is not 0.

viser is imported only by the session's modules and the server, so the pure modules load
without it.
"""
