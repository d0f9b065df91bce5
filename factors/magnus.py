"""The Magnus (spin) lift on a ball over one motion interval, as an increment to the ballistic map.

A spinning ball feels ``a = c·(ω × v)`` across its velocity.  The smoother does not know ω or
the ball's lift coefficient c, only their product: the *lift vector* ``s = c·ω`` (1/s), so that
``a = s × v``.  A flight between two contacts keeps nearly the same spin (it decays over
seconds), so one s per flight piece is a graph variable with a prior around zero.

Over one frame interval the lift changes the state by a small amount next to gravity and drag
(|s| ≲ 0.5 1/s, dt = 1/60 s: a few mm/s and tens of µm), so it is applied as an increment to the
gravity + drag RK4 map with the acceleration held at the interval's mean velocity:
``Δ = [½·dt²·a, dt·a]`` with ``a = s × (v_i + v_j)/2``.  The mean of both ends keeps the map
symmetric in time (the reverse smoother propagates backwards through the same factors), and the
neglected coupling of the lift with drag over one interval is O(dt³).
"""

from __future__ import annotations

import numpy as np

from factors._batch import as_batch, per_row
from factors.motion import STATE_DIM


def cross_matrix(vectors: np.ndarray) -> np.ndarray:
    """[a]× per row: (N, 3) → (N, 3, 3) with [a]× b = a × b."""
    a = np.asarray(vectors, dtype=np.float64)
    out = np.zeros((*a.shape[:-1], 3, 3))
    out[..., 0, 1], out[..., 0, 2] = -a[..., 2], a[..., 1]
    out[..., 1, 0], out[..., 1, 2] = a[..., 2], -a[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -a[..., 1], a[..., 0]
    return out


def magnus_increment(
    x_i: np.ndarray, x_j: np.ndarray, dt: float | np.ndarray, lift: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The lift's state increment over an interval and its Jacobians.

    States (N, 6), lift vectors s (N, 3) (or one (6,), (6,), (3,)).  Returns Δ (N, 6) and
    dΔ/dx_i, dΔ/dx_j (N, 6, 6) and dΔ/ds (N, 6, 3); the batch axis is dropped for one row.
    """
    start, single = as_batch(x_i, STATE_DIM, "x_i")
    end, _ = as_batch(x_j, STATE_DIM, "x_j")
    lift_rows, _ = as_batch(lift, 3, "lift")
    rows = start.shape[0]
    if end.shape != start.shape or lift_rows.shape[0] != rows:
        raise ValueError("x_i, x_j and lift must have the same number of rows")
    times = per_row(dt, rows, "dt")
    mean_velocity = 0.5 * (start[:, 3:] + end[:, 3:])
    acceleration = np.cross(lift_rows, mean_velocity)
    # Position and velocity gain per unit of acceleration over the interval.
    gain = np.stack([0.5 * times**2, times], axis=1)  # (N, 2)
    increment = np.concatenate([gain[:, :1] * acceleration, gain[:, 1:] * acceleration], axis=1)
    # d a/d v_i = d a/d v_j = ½[s]×;  d a/d s = −[v̄]×.
    d_velocity = 0.5 * cross_matrix(lift_rows)
    d_lift = -cross_matrix(mean_velocity)
    d_end = np.zeros((rows, STATE_DIM, STATE_DIM))
    d_end[:, :3, 3:] = gain[:, 0, None, None] * d_velocity
    d_end[:, 3:, 3:] = gain[:, 1, None, None] * d_velocity
    d_start = d_end.copy()
    d_s = np.concatenate([gain[:, 0, None, None] * d_lift, gain[:, 1, None, None] * d_lift], axis=1)
    outputs = (increment, d_start, d_end, d_s)
    return tuple(o[0] for o in outputs) if single else outputs  # type: ignore[return-value]
