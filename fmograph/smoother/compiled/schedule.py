"""The batch's bounce schedule: which intervals' ballistic paths meet a plane, and where first."""

from __future__ import annotations

import numba
import numpy as np

from fmograph.smoother.compiled import JIT
from fmograph.smoother.compiled.bounce import contact_time
from fmograph.smoother.compiled.motion import dot3, substep_count


@numba.njit(**JIT)
def earliest_contacts(
    constants: np.ndarray,
    max_step: float,
    states: np.ndarray,
    dt: np.ndarray,
    free: np.ndarray,
    planes: np.ndarray,
    extents: np.ndarray,
    has_extent: np.ndarray,
    gravity_magnitude: float,
    min_bounce_speed: float,
) -> np.ndarray:
    """(K−1,) the plane each ``free`` interval's path from its start state meets first, moving
    towards it at least ``min_bounce_speed`` (slower is rolling or sliding), or −1.

    ``planes`` (P, 4) normal and offset, ``extents`` (P, 2, 3) and ``has_extent`` (P,) as
    ``Surfaces.contact_arrays``.  Only intervals within reach of a plane (nearer than their normal
    speed·dt plus gravity's fall) are integrated; their dt must be finite and positive.
    """
    first = np.full(dt.shape[0], -1)
    best_tau = np.full(dt.shape[0], np.inf)
    fall_scale = 0.5 * gravity_magnitude
    for plane in range(planes.shape[0]):
        normal = planes[plane, :3].copy()
        offset = planes[plane, 3]
        for row in range(dt.shape[0]):
            if not free[row]:
                continue
            x = states[row]
            step = dt[row]
            distance = dot3(normal, x, 0) - offset
            approach = dot3(normal, x, 3)
            if not distance < abs(approach) * step + fall_scale * step**2 + 1e-3:
                continue
            if not (np.isfinite(step) and step > 0.0):
                raise ValueError("a bounce interval dt must be positive")
            tau = contact_time(
                constants,
                max_step,
                x,
                step,
                substep_count(step, max_step),
                normal,
                offset,
                extents[plane],
                has_extent[plane],
            )
            if 0.0 <= tau <= step and tau < best_tau[row] and -approach >= min_bounce_speed:
                best_tau[row] = tau
                first[row] = plane
    return first


@numba.njit(**JIT)
def drop_quick_returns(
    planes: np.ndarray, kinds: np.ndarray, t: np.ndarray, return_time: float, hit_kind: int
) -> None:
    """Clear (to −1, in place) each contact that comes back to the plane the last contact was on
    sooner than ``return_time`` after it, with no hit (``kinds == hit_kind``) in between."""
    last_plane, last_time = -1, -np.inf
    for interval in range(planes.shape[0]):
        if kinds[interval] == hit_kind:
            last_plane = -1
            continue
        plane = planes[interval]
        if plane == -1:
            continue
        if plane == last_plane and t[interval] - last_time < return_time:
            planes[interval] = -1
            continue
        last_plane, last_time = plane, t[interval]
