"""K-fold splits of a dataset's sequences, for cross-validated training and evaluation.

With only a few annotated sequences, a fixed held-out set of four ranks nothing: its mean
moves more between tracking seeds than recipes differ. Folds hold every sequence out once:
``timr train --fold I/K`` trains on every fold but I, and ``timr eval --folds K --weights
'run_f{fold}.pt'`` tracks each sequence with the weights of the fold that held it out, so one
table scores a recipe on all the data, none of it trained on.

The split is by **video**, not by target: the targets of one video (OTB's ``Jogging.1`` and
``Jogging.2``, :func:`video_of`) share frames, so they are held out together. Videos are
sorted by name (case folded, then as written) and dealt round-robin, so the split depends
only on the set of names: train and evaluate on the same roots (another video in them moves
the videos after it to other folds).
"""

from __future__ import annotations

import re
from collections.abc import Iterable

_TARGET_SUFFIX = re.compile(r"\.\d+$")
FOLD_PLACEHOLDER = "{fold}"


def video_of(name: str) -> str:
    """The video a sequence name belongs to: ``Jogging.2`` -> ``Jogging``."""
    return _TARGET_SUFFIX.sub("", name)


def parse_fold(text: str) -> tuple[int, int]:
    """``"I/K"`` -> ``(I, K)``, with ``0 <= I < K`` and ``K >= 2``."""
    try:
        index, count = (int(part) for part in text.split("/"))
    except ValueError:
        raise ValueError(f"a fold is I/K, e.g. 0/4 (got {text!r})") from None
    if count < 2 or not 0 <= index < count:
        raise ValueError(f"fold {text!r}: need K >= 2 and 0 <= I < K")
    return index, count


def assign_folds(names: Iterable[str], k: int) -> dict[str, int]:
    """Each sequence name's fold (0..k-1); every fold gets at least one video."""
    if k < 2:
        raise ValueError("need at least 2 folds")
    names = set(names)
    videos = sorted({video_of(n) for n in names}, key=lambda v: (v.casefold(), v))
    if len(videos) < k:
        raise ValueError(f"{k} folds need at least {k} videos, the data has {len(videos)}")
    fold = {video: i % k for i, video in enumerate(videos)}
    return {name: fold[video_of(name)] for name in sorted(names)}


def held_out(names: Iterable[str], index: int, k: int) -> tuple[str, ...]:
    """The sequence names fold ``index`` of ``k`` holds out, sorted."""
    return tuple(n for n, f in assign_folds(names, k).items() if f == index)


def fold_weights(template: str, fold: int) -> str:
    """The checkpoint of one fold from a ``{fold}`` template (``run_f{fold}.pt``)."""
    if FOLD_PLACEHOLDER not in template:
        raise ValueError(
            f"with --folds, --weights must contain {FOLD_PLACEHOLDER} (got {template!r})"
        )
    return template.replace(FOLD_PLACEHOLDER, str(fold))
