"""The filter's prediction and a whole forecast in one call each: the ballistic path through
bounces, or a ball rolling on the floor."""

from __future__ import annotations

from math import sqrt

import numba
import numpy as np

from fmograph.smoother.compiled import JIT
from fmograph.smoother.compiled.bounce import bounce_step, first_contact
from fmograph.smoother.compiled.motion import dot3, motion_step, mul6, rk4, rk4_jacobian, roll_step_into


@numba.njit(**JIT)
def forecast_path(
    constants: np.ndarray,
    max_step: float,
    planes: np.ndarray,
    extents: np.ndarray,
    has_extent: np.ndarray,
    parts: np.ndarray,
    restitution: np.ndarray,
    friction: np.ndarray,
    noise: np.ndarray,
    bounce_sigmas: np.ndarray,
    start: np.ndarray,
    covariance: np.ndarray,
    step: float,
    substeps: int,
    steps: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``steps`` forecast steps of ``step`` seconds (``substeps`` RK4 substeps each) from
    (start, covariance), through bounces: (states (steps, 6), covariances (steps, 6, 6), the plane
    entered in each step or −1).  ``forecast.forecast_states``' numbers: the same RK4 and bounce
    arithmetic (the same state bits), the covariances to rounding.

    A step whose substeps take the path through a plane from in front to behind is a bounce on it
    (``contact_time`` finds a contact only at such a sign change); where the plane has edges, or at
    a corner, ``first_contact`` decides.  ``planes``/``extents``/``has_extent`` are
    ``filter.Surfaces.contact_arrays``, ``parts`` (planes, 4, 3, 3) its ``bounce_geometry`` parts;
    ``noise`` the motion's Q(step); ``bounce_sigmas`` the options' bounce velocity σ (absolute,
    relative to the speed), restitution σ² and friction σ².
    """
    count = planes.shape[0]
    h = step / substeps
    states = np.empty((steps, 6))
    covariances = np.empty((steps, 6, 6))
    entered = np.full(steps, -1, dtype=np.int64)
    node = start.copy()
    following = np.empty(6)
    step_start = np.empty(6)
    F = np.empty((6, 6))
    substep_jacobian = np.empty((6, 6))
    product = np.empty((6, 6))
    scratch = np.empty((11, 3, 3))
    P = covariance.copy()
    step_noise = np.empty((6, 6))
    before = np.empty(count)
    crossed = np.zeros(count, dtype=np.bool_)
    for plane in range(count):
        before[plane] = dot3(planes[plane], node, 0) - planes[plane, 3]
    for index in range(steps):
        step_start[:] = node
        crossed[:] = False
        for substep in range(substeps):
            if substep == 0:
                rk4_jacobian(constants, node, h, F, scratch)
            else:
                rk4_jacobian(constants, node, h, substep_jacobian, scratch)
                mul6(substep_jacobian, F, product)
                F[:] = product
            rk4(constants, node, h, following)
            node[:] = following
            for plane in range(count):
                after = dot3(planes[plane], node, 0) - planes[plane, 3]
                if before[plane] >= 0.0 and after < 0.0:
                    crossed[plane] = True
                before[plane] = after
        hits, single = 0, -1
        for plane in range(count):
            if crossed[plane]:
                hits += 1
                single = plane
        bounce = -1
        if hits == 1 and not has_extent[single]:
            bounce = single
        elif hits:
            bounce, _ = first_contact(
                constants, max_step, planes, extents, has_extent, step_start, step, substeps
            )
        if bounce >= 0:
            bounced, jacobian, total = _bounce_on(
                bounce, constants, planes, parts, restitution, friction, noise, bounce_sigmas, step_start, h,
                substeps,
            )  # fmt: skip
            node[:] = bounced
            F[:] = jacobian
            step_noise[:] = total
            entered[index] = bounce
            for plane in range(count):
                before[plane] = dot3(planes[plane], node, 0) - planes[plane, 3]
        else:
            step_noise[:] = noise
        states[index] = node
        _carry(F, P, step_noise, product, covariances[index])
        P[:] = covariances[index]
    for index in range(steps):  # predict symmetrises every step; once at the end agrees to rounding
        _symmetrise(covariances[index])
    return states, covariances, entered


@numba.njit(**JIT)
def rolling_path(
    constants: np.ndarray,
    normal: np.ndarray,
    offset: float,
    noise: np.ndarray,
    start: np.ndarray,
    covariance: np.ndarray,
    step: float,
    substeps: int,
    steps: int,
) -> tuple[np.ndarray, np.ndarray]:
    """``steps`` rolling steps from (start, covariance): states and covariances (each P
    symmetrised before it is carried on), ``noise`` the rolling process noise of one step."""
    states = np.empty((steps, 6))
    covariances = np.empty((steps, 6, 6))
    F = np.empty((6, 6))
    product = np.empty((6, 6))
    P = covariance.copy()
    node = start.copy()
    for index in range(steps):
        node = roll_step_into(constants, normal, offset, node, step, substeps, F)
        states[index] = node
        _carry(F, P, noise, product, covariances[index])
        _symmetrise(covariances[index])
        P[:] = covariances[index]
    return states, covariances


@numba.njit(**JIT)
def _carry(F: np.ndarray, P: np.ndarray, noise: np.ndarray, scratch: np.ndarray, out: np.ndarray) -> None:
    """out = F P Fᵀ + noise (6×6; ``scratch`` receives F P)."""
    mul6(F, P, scratch)
    for row in range(6):
        for col in range(6):
            total = 0.0
            for inner in range(6):
                total += scratch[row, inner] * F[col, inner]
            out[row, col] = total + noise[row, col]


@numba.njit(**JIT)
def _symmetrise(matrix: np.ndarray) -> None:
    """matrix = ½(matrix + matrixᵀ), in place (6×6)."""
    for row in range(6):
        for col in range(row + 1, 6):
            matrix[row, col] = matrix[col, row] = 0.5 * (matrix[row, col] + matrix[col, row])


@numba.njit(**JIT)
def predict_step(
    constants: np.ndarray,
    max_step: float,
    planes: np.ndarray,
    extents: np.ndarray,
    has_extent: np.ndarray,
    parts: np.ndarray,
    restitution: np.ndarray,
    friction: np.ndarray,
    noise: np.ndarray,
    bounce_sigmas: np.ndarray,
    x: np.ndarray,
    P: np.ndarray,
    dt: float,
    count: int,
) -> tuple[np.ndarray, np.ndarray, int]:
    """``filter.predict`` for a finite dt (``count`` RK4 substeps): the first plane met within dt
    (none for dt ≤ 0), the motion or bounce step, and F P Fᵀ + Q symmetrised; arguments as
    ``forecast_path``'s.  Returns (next state, its covariance, the plane or −1)."""
    plane = -1
    if dt > 0.0:
        plane, _ = first_contact(constants, max_step, planes, extents, has_extent, x, dt, count)
    if plane < 0:
        x_new, F = motion_step(constants, x, dt, count)
        step_noise = noise
    else:
        x_new, F, step_noise = _bounce_on(
            plane, constants, planes, parts, restitution, friction, noise, bounce_sigmas, x, dt / count, count
        )
    covariance = np.empty((6, 6))
    _carry(F, P, step_noise, np.empty((6, 6)), covariance)
    _symmetrise(covariance)
    return x_new, covariance, plane


@numba.njit(**JIT)
def _bounce_on(
    plane: int,
    constants: np.ndarray,
    planes: np.ndarray,
    parts: np.ndarray,
    restitution: np.ndarray,
    friction: np.ndarray,
    noise: np.ndarray,
    bounce_sigmas: np.ndarray,
    x: np.ndarray,
    substep: float,
    count: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``bounce_step`` on ``plane`` from x, with the bounce's velocity variance at x's speed
    (``filter.bounce_noise``); arguments as ``forecast_path``'s."""
    sigma = bounce_sigmas[0] + bounce_sigmas[1] * sqrt(x[3] * x[3] + x[4] * x[4] + x[5] * x[5])
    return bounce_step(
        constants,
        x,
        substep,
        count,
        planes[plane, :3].copy(),
        planes[plane, 3],
        parts[plane],
        restitution[plane],
        friction[plane],
        noise,
        sigma * sigma,
        bounce_sigmas[2],
        bounce_sigmas[3],
    )
