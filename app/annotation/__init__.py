"""The annotation workflow (issue 14): keyframes split a video into segments; each segment
is tracked forward from its first keyframe and backward from its last one and the two
passes are merged (:mod:`.merge`), or interpolated; a ranked review list says where to look
(:mod:`.review`); :mod:`.manager` keeps segments, keyframes and re-track jobs in step."""
