"""One router per resource: health, videos (with frames, annotations, tracks), runs."""
