"""The between-state residuals, each with its Jacobians, in one place.

All take states (N, 6) (or one (6,) state each, which drops the batch axis from the outputs)
and return residual and Jacobians; the smoother whitens them with the factor's noise.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from factors._batch import as_batch, per_row
from factors.bounce import ContactPlane, contact_gap, propagate_bounce_with_jacobians
from factors.magnus import magnus_increment
from factors.motion import STATE_DIM, BallisticModel
from factors.rolling import NORMAL_ROWS, plane_basis, rolling_model

MotionResidual = Callable[
    [BallisticModel, np.ndarray, np.ndarray, np.ndarray],
    tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
]
"""(model, x_i (N, 6), x_j (N, 6), dt (N,)) → :func:`motion_residual`'s (r, J_i, J_j, J_drag)."""


def motion_residual(
    model: BallisticModel, x_i: np.ndarray, x_j: np.ndarray, dt: float | np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """r = x_j − propagate(x_i, dt), with (J_i (N,6,6), J_j (N,6,6), J_drag (N,6)). Noise: model.Q(dt)."""
    start, single = _pair(x_i, x_j)
    end = np.asarray(x_j, dtype=np.float64).reshape(start.shape)
    predicted, d_start, d_drag = model.propagate_with_jacobians(start, dt)
    outputs = (end - predicted, -d_start, _identities(start.shape[0]), -d_drag)
    return _squeeze(outputs, single)


def lifted_motion_residual(
    model: BallisticModel, x_i: np.ndarray, x_j: np.ndarray, dt: float | np.ndarray, lift: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Motion with a spin lift: r = x_j − propagate(x_i, dt) − Δ_lift (:mod:`factors.magnus`).

    Returns (r, J_i, J_j (N,6,6), J_drag (N,6), J_lift (N,6,3)). Noise: model.Q(dt).
    """
    start, single = _pair(x_i, x_j)
    end = np.asarray(x_j, dtype=np.float64).reshape(start.shape)
    lift_rows = np.asarray(lift, dtype=np.float64).reshape(start.shape[0], 3)
    residual, d_start, d_end, d_drag = motion_residual(model, start, end, dt)
    increment, d_inc_start, d_inc_end, d_inc_lift = magnus_increment(start, end, dt, lift_rows)
    outputs = (residual - increment, d_start - d_inc_start, d_end - d_inc_end, d_drag, -d_inc_lift)
    return _squeeze(outputs, single)


def bounce_residual(
    model: BallisticModel,
    x_i: np.ndarray,
    x_j: np.ndarray,
    dt: float | np.ndarray,
    plane: ContactPlane,
    restitution: float | np.ndarray,
    friction: float | np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """r = x_j − propagate_bounce(x_i, dt), with (J_i, J_j, J_restitution (N,6), J_friction, J_drag)."""
    start, single = _pair(x_i, x_j)
    end = np.asarray(x_j, dtype=np.float64).reshape(start.shape)
    predicted, d_start, d_e, d_mu, d_drag = propagate_bounce_with_jacobians(
        model, start, dt, plane, restitution, friction
    )
    outputs = (end - predicted, -d_start, _identities(start.shape[0]), -d_e, -d_mu, -d_drag)
    return _squeeze(outputs, single)


def contact_gap_residual(
    model: BallisticModel, x_i: np.ndarray, dt: float | np.ndarray, plane: ContactPlane
) -> tuple[np.ndarray, np.ndarray]:
    """r = the bounce interval's contact gap (:func:`factors.bounce.contact_gap`), (N, 1), with
    J_i (N, 1, 6): zero where the interval's path meets the plane.  Noise: a σ in metres."""
    gap, d_gap = contact_gap(model, x_i, dt, plane)
    return np.asarray(gap, dtype=np.float64)[..., None], np.asarray(d_gap, dtype=np.float64)[..., None, :]


def rolling_residual(
    model: BallisticModel,
    x_i: np.ndarray,
    x_j: np.ndarray,
    dt: float | np.ndarray,
    plane: ContactPlane,
    motion: MotionResidual | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Rolling along ``plane`` (:mod:`factors.rolling`): the residual (N, 6) in the plane's frame
    ``[t₁, t₂, n]`` with (J_i, J_j (N, 6, 6), J_drag (N, 6)).

    Noise: :func:`factors.rolling.rolling_covariance`.  One (6,) state each gives unbatched outputs.
    ``motion`` replaces :func:`motion_residual` for the (N, 6) pairs (a compiled one, say).
    """
    start, single = _pair(x_i, x_j)
    end = np.asarray(x_j, dtype=np.float64).reshape(start.shape)
    motion_of = motion or motion_residual
    residual, d_start, d_end, d_drag = motion_of(rolling_model(model, plane), start, end, dt)
    basis = plane_basis(plane)
    rotation = np.zeros((6, 6))
    rotation[:3, :3] = basis
    rotation[3:, 3:] = basis
    residual = residual @ rotation.T
    d_start = rotation @ d_start
    d_end = rotation @ d_end
    d_drag = d_drag @ rotation.T
    normal = plane.normal
    residual[:, 2] = end[:, :3] @ normal - plane.offset
    residual[:, 5] = end[:, 3:] @ normal
    for row in NORMAL_ROWS:
        d_start[:, row] = 0.0
        d_drag[:, row] = 0.0
        d_end[:, row] = 0.0
    d_end[:, 2, :3] = normal
    d_end[:, 5, 3:] = normal
    return _squeeze((residual, d_start, d_end, d_drag), single)


def hit_residual(
    x_i: np.ndarray, x_j: np.ndarray, dt: float | np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A racquet hit (or any unexplained velocity change): velocity free, position continuous.

    ``r = p_j − p_i − ½·dt·(v_i + v_j)`` (N, 3) with J_i, J_j (N, 3, 6).  It is exact for any
    constant acceleration; its σ must cover a velocity jump at an unknown time inside the interval
    (up to ½·dt·|Δv|).
    """
    start, single = _pair(x_i, x_j)
    end = np.asarray(x_j, dtype=np.float64).reshape(start.shape)
    rows = start.shape[0]
    half = 0.5 * per_row(dt, rows, "dt")
    residual = end[:, :3] - start[:, :3] - half[:, None] * (start[:, 3:] + end[:, 3:])
    identity = np.eye(3)
    velocity_block = -half[:, None, None] * identity
    d_start = np.concatenate([np.broadcast_to(-identity, (rows, 3, 3)), velocity_block], axis=2)
    d_end = np.concatenate([np.broadcast_to(identity, (rows, 3, 3)), velocity_block], axis=2)
    return _squeeze((residual, d_start, d_end), single)


def _pair(x_i: np.ndarray, x_j: np.ndarray) -> tuple[np.ndarray, bool]:
    start, single = as_batch(x_i, STATE_DIM, "x_i")
    end, _ = as_batch(x_j, STATE_DIM, "x_j")
    if end.shape != start.shape:
        raise ValueError(f"x_i and x_j must have the same shape, got {start.shape} and {end.shape}")
    return start, single


def _identities(rows: int) -> np.ndarray:
    return np.broadcast_to(np.eye(STATE_DIM), (rows, STATE_DIM, STATE_DIM)).copy()


def _squeeze(outputs: tuple[np.ndarray, ...], single: bool) -> tuple[np.ndarray, ...]:
    return tuple(o[0] for o in outputs) if single else outputs
