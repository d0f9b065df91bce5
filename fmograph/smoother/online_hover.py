"""The online smoother's watch for a track that hovers, and the still spots it leaves behind.

The batch drops a track's hovering stretches after its solve (:mod:`plausibility`); online, the
newest ``HOVER_SECONDS`` of a track's filtered positions at its detections are tested each frame,
and a track found hovering ends without output (its states still in the window are dropped, its
detections there withdrawn).  The blob's pixel then becomes a still spot: no tentative is seeded
on a detection inside it while detections keep coming there, or the next tentative would confirm
on the same blob and hover again.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from fmograph.model import Plane
from fmograph.smoother.plausibility import HOVER_SECONDS, hover_span, hovering

SPOT_PATIENCE = 1.0
"""s: a still spot is forgotten this long after the last detection inside it."""

SPOT_SIGMAS = 3.0
"""A detection lies inside a spot within this many of its pixel σ (plus SPOT_MARGIN_PX)."""

SPOT_MARGIN_PX = 2.0


@dataclass
class HoverWatch:
    """A track's recent filtered positions at its detections, enough to span ``HOVER_SECONDS``."""

    gravity: float
    planes: Sequence[Plane]
    radius: float
    last_pixel: tuple[float, float] = (float("nan"), float("nan"))
    """The pixel of the detection noted last (where a hovering track leaves its still spot)."""
    _trace: deque[tuple[float, np.ndarray]] = field(default_factory=deque)

    def reset(self) -> None:
        self._trace.clear()

    def note(self, t: float, position: np.ndarray, u: float, v: float) -> bool:
        """Add the track's position at a detection (pixel u, v); whether the track now hovers."""
        self.last_pixel = (u, v)
        trace = self._trace
        trace.append((t, np.asarray(position, dtype=float)[:3].copy()))
        while len(trace) > 2 and t - trace[1][0] >= HOVER_SECONDS:
            trace.popleft()
        if t - trace[0][0] < HOVER_SECONDS:
            return False
        # A flying ball moves further than the whole box allows between the window's ends: the
        # common case, decided without building the arrays.
        if float(np.linalg.norm(trace[-1][1] - trace[0][1])) >= hover_span(self.gravity):
            return False
        times = np.array([entry[0] for entry in trace])
        positions = np.array([entry[1] for entry in trace])
        return bool(hovering(times, positions, self.gravity, self.planes, self.radius)[-1])


@dataclass
class StillSpots:
    """Pixels where a track hovered, each with the time of the last detection seen inside it."""

    _spots: list[list[float]] = field(default_factory=list)  # [u, v, last seen]

    def add(self, u: float, v: float, t: float) -> None:
        self._spots.append([u, v, t])

    def inside(self, uv: np.ndarray, pixel_sigma: np.ndarray, t: float) -> np.ndarray:
        """(N,) bool: the candidates (pixels (N, 2), their σ) inside a live spot; the spots they
        fall in are refreshed, spots unseen for ``SPOT_PATIENCE`` forgotten."""
        self._spots = [spot for spot in self._spots if t - spot[2] <= SPOT_PATIENCE]
        out = np.zeros(uv.shape[0], dtype=bool)
        reach = SPOT_SIGMAS * pixel_sigma + SPOT_MARGIN_PX
        for spot in self._spots:
            near = np.hypot(uv[:, 0] - spot[0], uv[:, 1] - spot[1]) <= reach
            if near.any():
                spot[2] = t
                out |= near
        return out

    def __bool__(self) -> bool:
        return bool(self._spots)
