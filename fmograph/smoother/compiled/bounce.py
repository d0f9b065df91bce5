"""The contact search (where an RK4 path meets a plane) and the bounce map through it."""

from __future__ import annotations

from collections.abc import Callable
from math import sqrt

import numba
import numpy as np

from factors import _single
from factors._batch import single_substep_count
from factors.bounce import _REACH_MARGIN, _REACH_STABILITY, ContactPlane
from factors.motion import BallisticModel
from fmograph.smoother.compiled import JIT
from fmograph.smoother.compiled.motion import DRAG, PLAIN, TIME, dot3, rk4, rk4_tangent, within_reach


@numba.njit(**JIT)
def _solve_in_substep(
    constants: np.ndarray,
    start: np.ndarray,
    substep: float,
    normal: np.ndarray,
    offset: float,
    distance_start: float,
    distance_end: float,
) -> float:
    """Safeguarded Newton for the contact's offset in a substep: ``factors._single.solve_in_substep``."""
    low = 0.0
    high = substep
    step = substep * distance_start / (distance_start - distance_end)
    column = np.zeros((1, 6))
    kinds = np.full(1, TIME)
    state = np.empty(6)
    tangent = np.empty((1, 6))
    for _ in range(_single.NEWTON_MAX_ITERATIONS):
        rk4_tangent(constants, start, step, 1.0, column, kinds, 1, state, tangent)
        distance = dot3(normal, state, 0) - offset
        rate = dot3(normal, tangent[0], 0)
        if distance > 0.0:
            low = step
        if distance < 0.0:
            high = step
        newton = step - distance / rate if rate != 0.0 else np.nan
        if distance == 0.0:
            following = step
        elif np.isfinite(newton) and low <= newton <= high:
            following = newton
        else:
            following = 0.5 * (low + high)
        change = abs(following - step)
        step = following
        if change <= _single.NEWTON_STEP_TOLERANCE:
            break
    return step


@numba.njit(**JIT)
def _locate_contact(
    constants: np.ndarray, x: np.ndarray, substep: float, count: int, normal: np.ndarray, offset: float
) -> tuple[int, float, bool]:
    """(substep index, offset in it, whether a real contact exists): ``factors._single.locate_contact``."""
    nodes = np.empty((count + 1, 6))
    nodes[0] = x
    for index in range(count):
        rk4(constants, nodes[index], substep, nodes[index + 1])
    distance = np.empty(count + 1)
    for index in range(count + 1):
        distance[index] = dot3(normal, nodes[index], 0) - offset
    for slot in range(count):
        if distance[slot] >= 0.0 and distance[slot + 1] < 0.0:
            before = _solve_in_substep(
                constants, nodes[slot], substep, normal, offset, distance[slot], distance[slot + 1]
            )
            return slot, before, True
    if distance[0] >= 0.0 and dot3(normal, nodes[count], 3) < 0.0:
        return count - 1, substep, False
    return 0, 0.0, False


@numba.njit(**JIT)
def _apply(matrix: np.ndarray, column: np.ndarray, start: int, out: np.ndarray) -> None:
    """out[3:6] = matrix @ column[start:start+3] in the order of ``factors._single.mat3_vec``."""
    x, y, z = column[start], column[start + 1], column[start + 2]
    for row in range(3):
        out[3 + row] = (matrix[row, 0] * x + matrix[row, 1] * y) + matrix[row, 2] * z


@numba.njit(**JIT)
def bounce_map(
    constants: np.ndarray,
    x: np.ndarray,
    substep: float,
    count: int,
    normal: np.ndarray,
    offset: float,
    parts: np.ndarray,
    restitution: float,
    friction: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The bounce map over ``count`` substeps on a plane: (next state, d next/d x, d next/d e,
    d next/d μ, d next/d drag).  ``factors._single.bounce``'s arithmetic operation for operation (the bits of
    ``factors.bounce.propagate_bounce_with_jacobians`` for one row).

    ``parts`` (4, 3, 3): n̂n̂ᵀ, I − n̂n̂ᵀ, d R/d e and d R/d μ (``factors._single.PlaneData``).
    """
    slot, before, found = _locate_contact(constants, x, substep, count, normal, offset)
    return bounce_map_at(
        constants, x, substep, count, normal, parts, restitution, friction, slot, before, found
    )


@numba.njit(**JIT)
def bounce_map_at(
    constants: np.ndarray,
    x: np.ndarray,
    substep: float,
    count: int,
    normal: np.ndarray,
    parts: np.ndarray,
    restitution: float,
    friction: float,
    slot: int,
    before: float,
    found: bool,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``bounce_map`` through the contact ``_locate_contact`` found for x: (slot, offset in it,
    whether it is real), for a caller that needs the contact itself too."""
    keep = 1.0 - friction
    reflection = np.empty((3, 3))
    for row in range(3):
        for col in range(3):
            reflection[row, col] = -restitution * parts[0, row, col] + keep * parts[1, row, col]
    state = x.copy()
    columns = np.zeros((7, 6))  # d v/d v0 (3), drag, time; then restitution and friction
    columns[0, 3] = columns[1, 4] = columns[2, 5] = 1.0
    kinds = np.array([PLAIN, PLAIN, PLAIN, DRAG, TIME, PLAIN, PLAIN])
    carried = 5
    contact_columns = np.zeros((5, 6))
    velocity = np.empty(6)
    for index in range(count + 1):
        if index == slot:
            step, weight = before, 1.0
        elif index == slot + 1:
            step, weight = substep - before, -1.0
        else:
            step, weight = substep, 0.0
        rk4_tangent(constants, state, step, weight, columns, kinds, carried, state, columns)
        if index != slot:
            continue
        velocity[:] = state
        _apply(reflection, velocity, 3, state)
        contact_columns[:] = columns[:5]
        for column in range(5):
            _apply(reflection, contact_columns[column], 3, columns[column])
        # Before the reflection nothing depends on restitution or friction (zero columns).
        _apply(parts[2], velocity, 3, columns[5])
        _apply(parts[3], velocity, 3, columns[6])
        carried = 7
    # Implicit function theorem on c(x, τ) = n·p(x, τ) − offset = 0 at the contact.
    approach_rate = dot3(normal, contact_columns[4], 0)
    inverse_rate = -1.0 / approach_rate if found and approach_rate != 0.0 else 0.0
    d_tau = np.empty(6)
    for col in range(3):
        d_tau[col] = inverse_rate * normal[col]
        d_tau[3 + col] = inverse_rate * dot3(normal, contact_columns[col], 0)
    jacobian = np.empty((6, 6))
    for row in range(6):
        for col in range(6):
            plain = (1.0 if row == col else 0.0) if col < 3 else columns[col - 3, row]
            jacobian[row, col] = plain + columns[4, row] * d_tau[col]
    d_tau_d_drag = inverse_rate * dot3(normal, contact_columns[3], 0)
    d_drag = np.empty(6)
    for row in range(6):
        d_drag[row] = columns[3, row] + columns[4, row] * d_tau_d_drag
    return state, jacobian, columns[5].copy(), columns[6].copy(), d_drag


@numba.njit(**JIT)
def bounce_step(
    constants: np.ndarray,
    x: np.ndarray,
    substep: float,
    count: int,
    normal: np.ndarray,
    offset: float,
    parts: np.ndarray,
    restitution: float,
    friction: float,
    noise: np.ndarray,
    bounce_variance: float,
    restitution_variance: float,
    friction_variance: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One step through a bounce (``bounce_map``): (next state, d next/d x, the step's noise) —
    the noise of ``filter.bounce_transition``: ``noise`` (the motion's Q) + ``bounce_variance`` on
    the velocity + the surface parameters' variances through d next/d e and d next/d μ."""
    state, jacobian, d_restitution, d_friction, _ = bounce_map(
        constants, x, substep, count, normal, offset, parts, restitution, friction
    )
    total = noise.copy()
    for row in range(3, 6):
        total[row, row] += bounce_variance
    for row in range(6):
        for col in range(6):
            total[row, col] += restitution_variance * (d_restitution[row] * d_restitution[col])
    for row in range(6):
        for col in range(6):
            total[row, col] += friction_variance * (d_friction[row] * d_friction[col])
    return state, jacobian, total


def plane_parts(plane: ContactPlane) -> tuple[np.ndarray, float, np.ndarray]:
    """The plane as the bounce kernels take it: (normal, offset, parts), parts (4, 3, 3) the
    n̂n̂ᵀ, I − n̂n̂ᵀ, d R/d e and d R/d μ of ``factors._single.PlaneData``."""
    data = plane._data
    parts = np.array([data.normal_part, data.tangent_part, data.d_restitution, data.d_friction])
    return np.array(data.normal), float(data.offset), parts


def bounce_map_of(
    model: BallisticModel, dt: float, plane: ContactPlane
) -> Callable[[np.ndarray, float, float], tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """(x, e, μ) → ``bounce_map`` over dt on the plane: ``propagate_bounce_with_jacobians``' bits
    for one finite dt (without its drag column), for ``factors.gtsam_adapters.bounce_factor``'s
    ``propagate``."""
    constants = np.array(model._constants)
    count = single_substep_count(dt, model.max_step)
    normal, offset, parts = plane_parts(plane)
    substep = dt / count

    def propagate(
        x: np.ndarray, restitution: float, friction: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        return bounce_map(constants, x, substep, count, normal, offset, parts, restitution, friction)[:4]

    return propagate


@numba.njit(**JIT)
def contact_time(
    constants: np.ndarray,
    max_step: float,
    x: np.ndarray,
    dt: float,
    count: int,
    normal: np.ndarray,
    offset: float,
    extent: np.ndarray,
    has_extent: bool,
) -> float:
    """``factors.bounce.contact_time`` for one state and a finite dt > 0 (``count`` substeps), its
    one-row path operation for operation: the first τ in [0, dt] where the RK4 path reaches the
    plane moving towards it, NaN where none or outside the plane's ``extent`` ((2, 3) box)."""
    gx, gy, gz, drag = constants[0], constants[1], constants[2], constants[3]
    if not drag < 0:  # the reach bound (``bounce._row_out_of_reach``): no contact without integrating
        distance = dot3(normal, x, 0) - offset
        approach = dot3(normal, x, 3)
        gravity = sqrt(gx * gx + gy * gy + gz * gz)
        top_speed = sqrt(x[3] * x[3] + x[4] * x[4] + x[5] * x[5]) + gravity * dt
        top_acceleration = gravity + drag * top_speed * top_speed
        lowest = distance + min(approach * dt, 0.0) - 0.5 * top_acceleration * dt * dt
        stable = drag * top_speed * max_step <= _REACH_STABILITY
        if distance > _REACH_MARGIN and lowest > _REACH_MARGIN and stable:
            return np.nan
    substep = dt / count
    slot, before, found = _locate_contact(constants, x, substep, count, normal, offset)
    if not found:
        return np.nan
    tau = slot * substep + before
    if has_extent:  # ``ContactPlane._covers_row``
        half = 0.5 * tau * tau
        for axis in range(3):
            reached = x[axis] + tau * x[3 + axis] + half * constants[axis]
            if not (extent[0, axis] <= reached <= extent[1, axis]):
                return np.nan
    return tau


@numba.njit(**JIT)
def first_contact(
    constants: np.ndarray,
    max_step: float,
    planes: np.ndarray,
    extents: np.ndarray,
    has_extent: np.ndarray,
    x: np.ndarray,
    dt: float,
    count: int,
) -> tuple[int, float]:
    """``filter.first_contact`` for a finite dt > 0: the plane ((planes, 4): normal, offset) the
    ball meets first within dt (−1 if none) and when; planes beyond the reach test are skipped."""
    gx, gy, gz = constants[0], constants[1], constants[2]
    fall = 0.5 * sqrt(gx * gx + gy * gy + gz * gz) * dt * dt + 1e-3
    best_plane, best_tau = -1, np.inf
    for plane in range(planes.shape[0]):
        if not within_reach(planes, plane, x, dt, fall):
            continue
        tau = contact_time(
            constants,
            max_step,
            x,
            dt,
            count,
            planes[plane, :3],
            planes[plane, 3],
            extents[plane],
            has_extent[plane],
        )
        if np.isfinite(tau) and 0.0 <= tau <= dt and tau < best_tau:
            best_plane, best_tau = plane, tau
    return best_plane, best_tau
