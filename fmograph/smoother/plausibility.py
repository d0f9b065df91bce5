"""Stretches of a track that no ball in free flight could have flown: it hovers.

Under gravity a ball that touches no surface cannot stay put: over any T seconds its height
spans at least g·T²/8 (the tightest case is a window centred on the apex of a vertical throw;
horizontal motion and drag only add to it).  A detector's static false positive (a lamp, a
logo, a ball lying on a ledge) followed for a second becomes such a track: the white-noise
acceleration of the motion model absorbs gravity frame by frame (its cost grows only as
g²·T/q), and without depth the ray lets the track sit anywhere, so it looks like a ball at rest
in mid-air.  Real YOLO detections (mcf4ball's tennis recording, ``bench/bench_mcf4ball.py``)
made several such tracks, up to 5 s long, though of the ball itself: without depth or boxes its
solve had drawn it to the lens, where a flight's velocity changes cost the process noise little
(the other cameras see it 25–33 m away).  A ball resting on or rolling along a scene plane is
physical and is not flagged.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from fmograph.model import Plane

HOVER_SECONDS = 0.5
"""Window length T (s): a real flight spans ≥ 0.31 m of height in any 0.5 s."""

HOVER_SPAN_FRACTION = 1.0 / 3.0
"""A window is hovering when all its positions lie in a box whose diagonal is less than this
fraction of the free-flight minimum g·T²/8 (the margin covers spin lift, which can hold up a
ball against part of gravity, and the estimate's own noise)."""

REST_MARGIN = 0.05
"""m: a ball whose surface is this close to a scene plane may be resting or rolling on it."""


def hover_span(gravity: float, seconds: float = HOVER_SECONDS) -> float:
    """The diagonal (m) under which a window's positions hover: a third of g·T²/8."""
    return HOVER_SPAN_FRACTION * abs(gravity) * seconds**2 / 8.0


def hovering(
    t: np.ndarray,
    position: np.ndarray,
    gravity: float,
    planes: Sequence[Plane],
    radius: float,
    *,
    seconds: float = HOVER_SECONDS,
) -> np.ndarray:
    """(N,) bool: the rows inside some window of ``seconds`` whose positions (N, 3) stay within
    a box a free-flying ball could not stay in (see the module docstring), and that touch no
    plane.  ``t`` must increase; windows span rows by time, so dropped frames are fine."""
    t = np.asarray(t, dtype=float)
    position = np.asarray(position, dtype=float)
    count = t.shape[0]
    out = np.zeros(count, dtype=bool)
    if count < 2 or not t[-1] - t[0] >= seconds:
        return out
    span = hover_span(gravity, seconds)
    resting = np.zeros(count, dtype=bool)
    for plane in planes:
        gap = plane.signed_distance(position) - radius
        resting |= (np.abs(gap) < REST_MARGIN) & plane.covers(position)
    ends = np.searchsorted(t, t + seconds - 1e-9)  # window [i, ends[i]] covers ≥ seconds
    starts = np.flatnonzero(ends < count)
    # Necessary for a hovering window: its two ends lie within the span (the cheap test first).
    close = np.linalg.norm(position[ends[starts]] - position[starts], axis=1) < span
    for start in starts[close]:
        stop = ends[start] + 1
        if resting[start:stop].any():
            continue
        window = position[start:stop]
        if np.linalg.norm(window.max(axis=0) - window.min(axis=0)) < span:
            out[start:stop] = True
    return out
