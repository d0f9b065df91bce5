"""Launch states from depth points: where a flight through a stretch should start.

A depth turns a detection into a 3D point of the ball's centre; a few of them next to a state
pin its velocity (or the whole state) well enough to start a solve in the right basin, however
wrong the track there is.  Both fits are robust to the odd depth that bled to the wall behind.
"""

from __future__ import annotations

import numpy as np

LAUNCH_STATES = 12
"""States after (before) an anchor whose depth points set its velocity; twice the half-width of
the points a state is fitted to."""


def launch_velocity(
    gravity: np.ndarray,
    t: np.ndarray,
    position: np.ndarray,
    anchor: int,
    point_state: np.ndarray,
    points: np.ndarray,
    direction: int,
) -> np.ndarray | None:
    """The state at ``anchor`` with ``position`` and the velocity that carries it, under gravity,
    to the depth points (``points`` at states ``point_state``) of the next (``direction`` 1) or
    previous (−1) LAUNCH_STATES states: a per-axis median, so a bled depth does not steer it;
    None with fewer than 3 points."""
    offset = (np.asarray(point_state) - anchor) * direction
    side = (offset > 0) & (offset <= LAUNCH_STATES)
    if np.sum(side) < 3:
        return None
    dt = (t[point_state[side]] - t[anchor])[:, None]
    velocity = np.median((points[side] - position - 0.5 * gravity * dt**2) / dt, axis=0)
    return np.concatenate([position, velocity])


def fitted_state(
    gravity: np.ndarray, t: np.ndarray, anchor: int, point_state: np.ndarray, points: np.ndarray
) -> np.ndarray | None:
    """The state at ``anchor`` whose gravity flight fits the depth points within LAUNCH_STATES/2
    of it by least squares, refitted without the points beyond 3 median misfits (bled depths);
    None with fewer than 4 points left."""
    near = np.abs(np.asarray(point_state) - anchor) <= LAUNCH_STATES // 2
    if np.sum(near) < 4:
        return None
    dt = t[point_state[near]] - t[anchor]
    target = points[near] - 0.5 * gravity * dt[:, None] ** 2
    design = np.column_stack([np.ones_like(dt), dt])
    keep = np.ones(dt.size, dtype=bool)
    for _ in range(2):
        coef, *_ = np.linalg.lstsq(design[keep], target[keep], rcond=None)
        misfit = np.linalg.norm(design @ coef - target, axis=1)
        keep = misfit <= 3.0 * max(float(np.median(misfit)), 1e-3)
        if np.sum(keep) < 4:
            return None
    return np.concatenate([coef[0], coef[1]])
