"""Depthless filter tracks that the next track continues: one ball whose range the filter lost.

A track the filter follows on pixels alone has its range from a guess (the seed) and from
gravity's slight curvature; a far or partly hidden ball can be followed for a while metres off
along its ray.  When depths come back they fall outside its gate, a new hypothesis seeded on them
takes over (its first frames overlap the old track's last ones, which ``one_ball_per_frame``
trims), and the recording gets two tracks: a short, wrong, depthless one and the right one right
after it.  Smoothed on their own, the first stays wrong (its pixels fit any range).

If the later track's flight, propagated back through the motion and bounce model, passes through
most of the earlier track's detections (inside the pixel gate), the earlier track is joined to
the later one as a racquet-hit junction would join them (``join``): the graph's hit search then
decides whether a hit lies between them, and the earlier states start from the propagated flight
(the range of the later track's depths) instead of the guess.  A filter state far from the ball's
pixels would not pass; a state whose covariance is loose passes the gate easily, which is why the
graph, not this test, decides about the hit.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace

import numpy as np

from factors.measurement import PinholeRig
from factors.motion import BallisticModel
from fmograph.smoother.filter import NO_PLANE, FilteredSegment, Surfaces
from fmograph.smoother.gating import candidate_innovations
from fmograph.smoother.options import SmootherOptions
from fmograph.smoother.reverse import propagated_back
from fmograph.smoother.setup import Measurements

RANGED_DEPTHS = 5
"""A track with fewer used depths than this has no measured range of its own (and one with at
least this many has one to lend)."""
MIN_SHARED_DETECTIONS = 2
"""The later track's flight must pass through at least this many of the earlier track's
detections, and through at least half of them."""
SETTLED_STATES = 5
"""The later track's state this far in is propagated back (its first states are tentative)."""


Join = Callable[[list[FilteredSegment]], list[FilteredSegment]]
"""Joins two consecutive tracks across a gap (``batch.join_segments`` with its settings)."""


def attach_unranged_heads(
    segments: list[FilteredSegment],
    meas: Measurements,
    rig: PinholeRig,
    model: BallisticModel,
    surfaces: Surfaces,
    options: SmootherOptions,
    max_gap_frames: float,
    join: Join,
) -> list[FilteredSegment]:
    """Segments (sorted by start, not overlapping) with each depthless track that the next
    ranged track continues within ``max_gap_frames`` joined to it."""
    out: list[FilteredSegment] = []
    for segment in segments:
        if out and _unranged_head_of(out[-1], segment, max_gap_frames):
            head = _restarted_head(out[-1], segment, meas, rig, model, surfaces, options)
            joined = join([head, segment]) if head is not None else []
            if len(joined) == 1:
                out[-1] = joined[0]
                continue
        out.append(segment)
    return out


def _unranged_head_of(earlier: FilteredSegment, later: FilteredSegment, max_gap_frames: float) -> bool:
    gap = int(later.frame[0] - earlier.frame[-1])
    return (
        1 <= gap <= max_gap_frames
        and not earlier.junctions
        and int(np.sum(earlier.depth_used)) < RANGED_DEPTHS
        and int(np.sum(later.depth_used)) >= RANGED_DEPTHS
    )


def _restarted_head(
    earlier: FilteredSegment,
    later: FilteredSegment,
    meas: Measurements,
    rig: PinholeRig,
    model: BallisticModel,
    surfaces: Surfaces,
    options: SmootherOptions,
) -> FilteredSegment | None:
    """The earlier track on the later track's flight run back in time, or None where that
    flight misses most of the earlier track's detections."""
    anchor = min(SETTLED_STATES, len(later.frame) - 1)
    times = np.concatenate([earlier.t, later.t[:anchor]])
    states, covariances, planes = propagated_back(
        model, surfaces, later.state[anchor], later.covariance[anchor], float(later.t[anchor]), times, options
    )
    if np.isnan(states[0, 0]):
        return None  # reversed drag runs away: no flight to compare with
    association = earlier.association.copy()
    taken = np.flatnonzero(association >= 0)
    distance2 = np.array([
        candidate_innovations(rig, states[k], covariances[k], meas, association[k : k + 1]).pixel_distance2[0]
        for k in taken
    ])  # fmt: skip
    inside = distance2 <= options.gate_pixel
    if int(np.sum(inside)) < max(MIN_SHARED_DETECTIONS, 0.5 * taken.size):
        return None
    # The earlier track's stray detections (it may have wandered onto a distractor) are left for
    # the graph's re-association to choose again.
    association[taken[~inside]] = -1
    size = len(earlier.frame)
    return replace(
        earlier,
        state=states[:size],
        covariance=covariances[:size],
        association=association,
        # Its depths were gated against a wrong range: the graph decides them anew.
        depth_used=np.zeros(size, dtype=bool),
        # bounce_plane[k]: the plane entered in the interval ending at state k.
        bounce_plane=np.concatenate([[NO_PLANE], planes[: size - 1]]),
    )
