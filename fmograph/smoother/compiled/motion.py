"""The ballistic motion map: RK4 steps of a = g − k|v|v with their Jacobians, the rolling step
(the same motion held on a plane) and its residual, and the reach test of a plane."""

from __future__ import annotations

from collections.abc import Callable
from math import ceil, sqrt

import numba
import numpy as np

from factors import _single
from factors._batch import _SUBSTEP_SLACK, single_substep_count
from factors.bounce import ContactPlane
from factors.motion import BallisticModel
from factors.rolling import plane_basis, rolling_model
from fmograph.smoother.compiled import JIT

PLAIN, DRAG, TIME = _single.PLAIN, _single.DRAG, _single.TIME  # tangent column kinds


@numba.njit(**JIT)
def rk4_tangent(
    constants: np.ndarray,
    s: np.ndarray,
    h: float,
    w: float,
    columns: np.ndarray,
    kinds: np.ndarray,
    count: int,
    state_out: np.ndarray,
    columns_out: np.ndarray,
) -> None:
    """One RK4 step of a = g − k|v|v from s into state_out, with the first ``count`` compact
    tangent columns (``columns`` (≥count, 6), their ``kinds``) carried into columns_out:
    ``factors._single.rk4_tangent``'s arithmetic, operation for operation (columns_out may be columns).
    """
    gx, gy, gz, k = constants[0], constants[1], constants[2], constants[3]
    hh = 0.5 * h
    q0, q1, q2 = s[3], s[4], s[5]
    sp1 = sqrt(q0 * q0 + q1 * q1 + q2 * q2)
    ds = k * sp1
    a10, a11, a12 = gx - ds * q0, gy - ds * q1, gz - ds * q2
    r0, r1, r2 = q0 + hh * a10, q1 + hh * a11, q2 + hh * a12
    sp2 = sqrt(r0 * r0 + r1 * r1 + r2 * r2)
    ds = k * sp2
    a20, a21, a22 = gx - ds * r0, gy - ds * r1, gz - ds * r2
    t0, t1, t2 = q0 + hh * a20, q1 + hh * a21, q2 + hh * a22
    sp3 = sqrt(t0 * t0 + t1 * t1 + t2 * t2)
    ds = k * sp3
    a30, a31, a32 = gx - ds * t0, gy - ds * t1, gz - ds * t2
    z0, z1, z2 = q0 + h * a30, q1 + h * a31, q2 + h * a32
    sp4 = sqrt(z0 * z0 + z1 * z1 + z2 * z2)
    ds = k * sp4
    a40, a41, a42 = gx - ds * z0, gy - ds * z1, gz - ds * z2
    i0 = ((q0 + 2.0 * r0) + 2.0 * t0) + z0
    i1 = ((q1 + 2.0 * r1) + 2.0 * t1) + z1
    i2 = ((q2 + 2.0 * r2) + 2.0 * t2) + z2
    i3 = ((a10 + 2.0 * a20) + 2.0 * a30) + a40
    i4 = ((a11 + 2.0 * a21) + 2.0 * a31) + a41
    i5 = ((a12 + 2.0 * a22) + 2.0 * a32) + a42
    h6 = h / 6.0
    p0, p1, p2, p3, p4, p5 = s[0], s[1], s[2], s[3], s[4], s[5]
    state_out[0] = p0 + h6 * i0
    state_out[1] = p1 + h6 * i1
    state_out[2] = p2 + h6 * i2
    state_out[3] = p3 + h6 * i3
    state_out[4] = p4 + h6 * i4
    state_out[5] = p5 + h6 * i5
    if count == 0:
        return
    with_drag = k != 0.0
    nk = -k
    d = sp1 if sp1 > 0 else 1.0
    u10, u11, u12, n1 = q0 / d, q1 / d, q2 / d, nk * sp1
    d = sp2 if sp2 > 0 else 1.0
    u20, u21, u22, n2 = r0 / d, r1 / d, r2 / d, nk * sp2
    d = sp3 if sp3 > 0 else 1.0
    u30, u31, u32, n3 = t0 / d, t1 / d, t2 / d, nk * sp3
    d = sp4 if sp4 > 0 else 1.0
    u40, u41, u42, n4 = z0 / d, z1 / d, z2 / d, nk * sp4
    hw = 0.5 * w
    for index in range(count):
        kind = kinds[index]
        c0, c1, c2 = columns[index, 0], columns[index, 1], columns[index, 2]
        c3, c4, c5 = columns[index, 3], columns[index, 4], columns[index, 5]
        if with_drag:
            al = (u10 * c3 + u11 * c4) + u12 * c5
            e3, e4, e5 = (u10 * al + c3) * n1, (u11 * al + c4) * n1, (u12 * al + c5) * n1
        else:
            e3 = e4 = e5 = 0.0
        if kind == DRAG:
            e3, e4, e5 = e3 - sp1 * q0, e4 - sp1 * q1, e5 - sp1 * q2
        b3, b4, b5 = e3 * hh + c3, e4 * hh + c4, e5 * hh + c5
        if kind == TIME:
            b3, b4, b5 = b3 + hw * a10, b4 + hw * a11, b5 + hw * a12
        if with_drag:
            al = (u20 * b3 + u21 * b4) + u22 * b5
            f3, f4, f5 = (u20 * al + b3) * n2, (u21 * al + b4) * n2, (u22 * al + b5) * n2
        else:
            f3 = f4 = f5 = 0.0
        if kind == DRAG:
            f3, f4, f5 = f3 - sp2 * r0, f4 - sp2 * r1, f5 - sp2 * r2
        s0, s1, s2 = c3 + 2.0 * b3, c4 + 2.0 * b4, c5 + 2.0 * b5
        s3, s4, s5 = e3 + 2.0 * f3, e4 + 2.0 * f4, e5 + 2.0 * f5
        b3, b4, b5 = f3 * hh + c3, f4 * hh + c4, f5 * hh + c5
        if kind == TIME:
            b3, b4, b5 = b3 + hw * a20, b4 + hw * a21, b5 + hw * a22
        if with_drag:
            al = (u30 * b3 + u31 * b4) + u32 * b5
            e3, e4, e5 = (u30 * al + b3) * n3, (u31 * al + b4) * n3, (u32 * al + b5) * n3
        else:
            e3 = e4 = e5 = 0.0
        if kind == DRAG:
            e3, e4, e5 = e3 - sp3 * t0, e4 - sp3 * t1, e5 - sp3 * t2
        s0, s1, s2 = s0 + 2.0 * b3, s1 + 2.0 * b4, s2 + 2.0 * b5
        s3, s4, s5 = s3 + 2.0 * e3, s4 + 2.0 * e4, s5 + 2.0 * e5
        b3, b4, b5 = e3 * h + c3, e4 * h + c4, e5 * h + c5
        if kind == TIME:
            b3, b4, b5 = b3 + w * a30, b4 + w * a31, b5 + w * a32
        if with_drag:
            al = (u40 * b3 + u41 * b4) + u42 * b5
            f3, f4, f5 = (u40 * al + b3) * n4, (u41 * al + b4) * n4, (u42 * al + b5) * n4
        else:
            f3 = f4 = f5 = 0.0
        if kind == DRAG:
            f3, f4, f5 = f3 - sp4 * z0, f4 - sp4 * z1, f5 - sp4 * z2
        out = columns_out[index]
        if kind == TIME:
            w6 = w / 6.0
            out[0] = ((s0 + b3) * h6 + c0) + w6 * i0
            out[1] = ((s1 + b4) * h6 + c1) + w6 * i1
            out[2] = ((s2 + b5) * h6 + c2) + w6 * i2
            out[3] = ((s3 + f3) * h6 + c3) + w6 * i3
            out[4] = ((s4 + f4) * h6 + c4) + w6 * i4
            out[5] = ((s5 + f5) * h6 + c5) + w6 * i5
        else:
            out[0] = (s0 + b3) * h6 + c0
            out[1] = (s1 + b4) * h6 + c1
            out[2] = (s2 + b5) * h6 + c2
            out[3] = (s3 + f3) * h6 + c3
            out[4] = (s4 + f4) * h6 + c4
            out[5] = (s5 + f5) * h6 + c5


@numba.njit(**JIT)
def rk4(constants: np.ndarray, s: np.ndarray, h: float, out: np.ndarray) -> None:
    """One RK4 step without tangent (``factors._single.rk4``)."""
    none = np.empty((0, 6))
    rk4_tangent(constants, s, h, 0.0, none, np.empty(0, dtype=np.int64), 0, out, none)


@numba.njit(**JIT)
def mul3(a: np.ndarray, b: np.ndarray, out: np.ndarray) -> None:
    """out = a @ b for 3×3 (no allocation: these run a dozen times a forecast step)."""
    for row in range(3):
        for col in range(3):
            out[row, col] = (a[row, 0] * b[0, col] + a[row, 1] * b[1, col]) + a[row, 2] * b[2, col]


@numba.njit(**JIT)
def rk4_jacobian(
    constants: np.ndarray, s: np.ndarray, h: float, out: np.ndarray, scratch: np.ndarray
) -> None:
    """d x_next/d x of one RK4 step into out (6, 6); ``scratch`` (11, 3, 3) is overwritten.

    The rates depend on the velocity alone, so d p_next/d p = I and d v_next/d p = 0; with
    D = ∂a/∂v = −k(|v|I + u uᵀ) at each stage velocity (u its direction, 0 at rest), the stage
    tangents are those of ``factors._single.rk4_tangent``.
    """
    gx, gy, gz, k = constants[0], constants[1], constants[2], constants[3]
    hh = 0.5 * h
    w0, w1, w2 = s[3], s[4], s[5]
    for index in range(4):  # scratch[0:4]: the stages' D
        if index > 0:
            scale = h if index == 3 else hh
            ds = k * sqrt(w0 * w0 + w1 * w1 + w2 * w2)
            w0, w1, w2 = (
                s[3] + scale * (gx - ds * w0),
                s[4] + scale * (gy - ds * w1),
                s[5] + scale * (gz - ds * w2),
            )
        speed = sqrt(w0 * w0 + w1 * w1 + w2 * w2)
        u0, u1, u2 = (w0 / speed, w1 / speed, w2 / speed) if speed > 0.0 else (0.0, 0.0, 0.0)
        scale = -k * speed
        drag = scratch[index]
        drag[0, 0], drag[0, 1], drag[0, 2] = scale * (1.0 + u0 * u0), scale * (u0 * u1), scale * (u0 * u2)
        drag[1, 0], drag[1, 1], drag[1, 2] = scale * (u1 * u0), scale * (1.0 + u1 * u1), scale * (u1 * u2)
        drag[2, 0], drag[2, 1], drag[2, 2] = scale * (u2 * u0), scale * (u2 * u1), scale * (1.0 + u2 * u2)
    # Stage-velocity tangents d w_i/d v0 (R, T, Z) and stage-acceleration tangents D_i · d w_i/d v0.
    d_r, d_a2, d_t, d_a3, d_z, d_a4 = scratch[4], scratch[5], scratch[6], scratch[7], scratch[8], scratch[9]
    for row in range(3):
        for col in range(3):
            d_r[row, col] = (1.0 if row == col else 0.0) + hh * scratch[0, row, col]
    mul3(scratch[1], d_r, d_a2)
    for row in range(3):
        for col in range(3):
            d_t[row, col] = (1.0 if row == col else 0.0) + hh * d_a2[row, col]
    mul3(scratch[2], d_t, d_a3)
    for row in range(3):
        for col in range(3):
            d_z[row, col] = (1.0 if row == col else 0.0) + h * d_a3[row, col]
    mul3(scratch[3], d_z, d_a4)
    h6 = h / 6.0
    out[:] = 0.0
    for row in range(3):
        out[row, row] = 1.0
        for col in range(3):
            eye = 1.0 if row == col else 0.0
            out[row, 3 + col] = h6 * (eye + 2.0 * d_r[row, col] + 2.0 * d_t[row, col] + d_z[row, col])
            out[3 + row, 3 + col] = eye + h6 * (
                scratch[0, row, col] + 2.0 * d_a2[row, col] + 2.0 * d_a3[row, col] + d_a4[row, col]
            )


@numba.njit(**JIT)
def mul6(a: np.ndarray, b: np.ndarray, out: np.ndarray) -> None:
    """out = a @ b for 6×6 (no allocation, no BLAS call: tiny products cost their call overhead)."""
    for row in range(6):
        for col in range(6):
            total = 0.0
            for inner in range(6):
                total += a[row, inner] * b[inner, col]
            out[row, col] = total


@numba.njit(**JIT)
def dot3(normal: np.ndarray, column: np.ndarray, start: int) -> float:
    """``factors._single.dot3``: normal·column[start:start+3] in its order."""
    return (column[start] * normal[0] + column[start + 1] * normal[1]) + column[start + 2] * normal[2]


@numba.njit(**JIT)
def motion_step(constants: np.ndarray, x: np.ndarray, dt: float, count: int) -> tuple[np.ndarray, np.ndarray]:
    """``count`` uniform RK4 substeps over dt: (next state, d next/d x), the bits of
    ``factors.motion.BallisticModel.propagate_with_jacobians`` for one row (its velocity columns
    of ``factors._single.propagate_with_tangent``; the drag column feeds none of them)."""
    columns = np.empty((3, 6))
    state = x.copy()
    _integrate(constants, state, dt, count, columns, np.full(3, PLAIN))
    jacobian = np.empty((6, 6))
    _state_jacobian(columns, jacobian)
    return state, jacobian


@numba.njit(**JIT)
def _integrate(
    constants: np.ndarray, state: np.ndarray, dt: float, count: int, columns: np.ndarray, kinds: np.ndarray
) -> None:
    """``factors._single.propagate_with_tangent`` in place: ``count`` uniform RK4 substeps over dt
    of state, with its compact tangent columns (the first three d v/d v0, then ``kinds``' others)
    started in ``columns`` (len(kinds), 6)."""
    h = dt / count
    w = 1.0 / count
    columns[:] = 0.0
    columns[0, 3] = columns[1, 4] = columns[2, 5] = 1.0
    for _ in range(count):
        rk4_tangent(constants, state, h, w, columns, kinds, kinds.shape[0], state, columns)


@numba.njit(**JIT)
def _state_jacobian(columns: np.ndarray, out: np.ndarray) -> None:
    """d state/d x0 (6, 6) from the three compact velocity columns (``factors._single.state_jacobian``)."""
    for row in range(6):
        for col in range(3):
            out[row, col] = 1.0 if row == col else 0.0
            out[row, 3 + col] = columns[col, row]


def motion_map(model: BallisticModel, dt: float) -> Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]:
    """x → (next state, d next/d x) over dt: ``model.propagate_with_jacobians``' bits for one
    finite dt (``motion_step``), for ``factors.gtsam_adapters.motion_factor``'s ``propagate``."""
    constants = np.array(model._constants)
    count = single_substep_count(dt, model.max_step)

    def propagate(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return motion_step(constants, x, dt, count)

    return propagate


def rolling_constants(model: BallisticModel, plane: ContactPlane) -> np.ndarray:
    """The rolling model's (``factors.rolling.rolling_model``) gravity (3) and drag, as the
    kernels take them (read-only: remembered per model and plane)."""
    key = (*model.gravity.tolist(), float(model.drag), *plane.normal.tolist())
    constants = _ROLLING_CONSTANTS.get(key)
    if constants is None:
        rolling = rolling_model(model, plane)
        constants = np.array([*rolling.gravity.tolist(), float(rolling.drag)])
        constants.setflags(write=False)
        if len(_ROLLING_CONSTANTS) >= 64:
            _ROLLING_CONSTANTS.clear()
        _ROLLING_CONSTANTS[key] = constants
    return constants


_ROLLING_CONSTANTS: dict[tuple[float, ...], np.ndarray] = {}


@numba.njit(**JIT)
def roll_step_into(
    constants: np.ndarray, normal: np.ndarray, offset: float, x: np.ndarray, dt: float, count: int,
    jacobian: np.ndarray,
) -> np.ndarray:  # fmt: skip
    """One step of dt rolling on a plane (``constants``: the rolling model's, gravity along it):
    the motion step, then the state held on the plane; ``jacobian`` (6, 6) receives its
    Jacobian, the motion's projected along the plane (``forecast.along_plane`` @ F)."""
    state, motion = motion_step(constants, x, dt, count)
    gap = dot3(normal, state, 0) - offset
    for axis in range(3):
        state[axis] -= gap * normal[axis]
    normal_speed = dot3(normal, state, 3)
    for axis in range(3):
        state[3 + axis] -= normal_speed * normal[axis]
    for row in range(6):
        block = 0 if row < 3 else 3
        for col in range(6):
            # (I − n nᵀ) on the position and velocity blocks, times F.
            total = 0.0
            for inner in range(3):
                along = (1.0 if row - block == inner else 0.0) - normal[row - block] * normal[inner]
                total += along * motion[block + inner, col]
            jacobian[row, col] = total
    return state


@numba.njit(**JIT)
def rolling_step(
    constants: np.ndarray, normal: np.ndarray, offset: float, x: np.ndarray, dt: float, count: int
) -> tuple[np.ndarray, np.ndarray]:
    """(next state, Jacobian) of one rolling step (``roll_step_into``)."""
    jacobian = np.empty((6, 6))
    return roll_step_into(constants, normal, offset, x, dt, count, jacobian), jacobian


@numba.njit(**JIT)
def rolling_residual(
    constants: np.ndarray,
    basis: np.ndarray,
    offset: float,
    x_i: np.ndarray,
    x_j: np.ndarray,
    dt: float,
    count: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``factors.residuals.rolling_residual`` for one pair (to rounding): (r, d r/d x_i, d r/d x_j).

    ``constants``: the rolling model's; ``basis`` (3, 3) rows t₁, t₂, n (``factors.rolling.plane_basis``).
    The motion residual x_j − f(x_i) in the plane's frame, its normal rows replaced by the
    contact gap n·p_j − offset and the normal speed n·v_j.
    """
    predicted, motion = motion_step(constants, x_i, dt, count)
    residual = np.empty(6)
    d_i = np.zeros((6, 6))
    d_j = np.zeros((6, 6))
    for block in (0, 3):
        for row in range(3):
            total = 0.0
            for inner in range(3):
                total += basis[row, inner] * (x_j[block + inner] - predicted[block + inner])
            residual[block + row] = total
            for col in range(6):
                value = 0.0
                for inner in range(3):
                    value += basis[row, inner] * motion[block + inner, col]
                d_i[block + row, col] = -value
            for inner in range(3):
                d_j[block + row, block + inner] = basis[row, inner]
    normal = basis[2]
    residual[2] = dot3(normal, x_j, 0) - offset
    residual[5] = dot3(normal, x_j, 3)
    for row in (2, 5):
        for col in range(6):
            d_i[row, col] = 0.0
            d_j[row, col] = 0.0
    for axis in range(3):
        d_j[2, axis] = normal[axis]
        d_j[5, 3 + axis] = normal[axis]
    return residual, d_i, d_j


def rolling_residual_of(
    model: BallisticModel, dt: float, plane: ContactPlane
) -> Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(x_i, x_j) → ``rolling_residual`` for the model rolling on the plane over dt, for
    ``factors.gtsam_adapters.rolling_factor``'s ``residual_of``."""
    constants = rolling_constants(model, plane)
    basis = plane_basis(plane)
    count = single_substep_count(dt, model.max_step)

    def residual_of(x_i: np.ndarray, x_j: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return rolling_residual(constants, basis, plane.offset, x_i, x_j, dt, count)

    return residual_of


@numba.njit(**JIT)
def near_planes(
    planes: np.ndarray, states: np.ndarray, dt: np.ndarray, gravity_magnitude: float
) -> np.ndarray:
    """(N,) whether each state might reach a plane ((planes, 4): normal, offset) within its dt:
    ``filter.first_contact``'s reach test (nearer than its normal speed·dt plus gravity's fall)."""
    near = np.zeros(states.shape[0], dtype=np.bool_)
    for row in range(states.shape[0]):
        step = dt[row]
        fall = 0.5 * gravity_magnitude * step * step + 1e-3
        for plane in range(planes.shape[0]):
            if within_reach(planes, plane, states[row], step, fall):
                near[row] = True
                break
    return near


@numba.njit(**JIT)
def within_reach(planes: np.ndarray, plane: int, x: np.ndarray, dt: float, fall: float) -> bool:
    """Whether state x is nearer the plane ((planes, 4): normal, offset) than its normal speed
    covers in dt plus ``fall`` (gravity's share and a margin): else it cannot meet it within dt."""
    nx, ny, nz, offset = planes[plane, 0], planes[plane, 1], planes[plane, 2], planes[plane, 3]
    return nx * x[0] + ny * x[1] + nz * x[2] - offset < abs(nx * x[3] + ny * x[4] + nz * x[5]) * dt + fall


@numba.njit(**JIT)
def substep_count(dt: float, max_step: float) -> int:
    """``factors._batch.single_substep_count``: uniform RK4 substeps of at most max_step over dt."""
    return max(ceil(abs(dt) / max_step - _SUBSTEP_SLACK), 1)


@numba.njit(**JIT)
def write_pair(
    row: int,
    end: np.ndarray,
    predicted: np.ndarray,
    d_start: np.ndarray,
    A_i: np.ndarray,
    A_j: np.ndarray,
    b: np.ndarray,
) -> None:
    """r = x_j − f(x_i), J_i = −∂f/∂x_i, J_j = I into the row's blocks."""
    for r in range(6):
        b[row, r] = end[r] - predicted[r]
        for c in range(6):
            A_i[row, r, c] = -d_start[r, c]
            A_j[row, r, c] = 1.0 if r == c else 0.0


@numba.njit(**JIT)
def motion_into(
    constants: np.ndarray,
    max_step: float,
    starts: np.ndarray,
    ends: np.ndarray,
    dt: np.ndarray,
    rows: np.ndarray,
    A_i: np.ndarray,
    A_j: np.ndarray,
    A_drag: np.ndarray,
    b: np.ndarray,
) -> None:
    """``factors.residuals.motion_residual`` of the pairs ``rows`` (starts[row] → ends[row] over
    dt[row], finite and > 0) written at those rows: (r, J_i, J_j, J_drag) into b, A_i, A_j, A_drag.
    ``BallisticModel.propagate_with_jacobians``' bits (``factors._single.propagate_with_tangent``,
    and so the batched numpy path's) row by row."""
    columns = np.empty((4, 6))
    kinds = np.array([PLAIN, PLAIN, PLAIN, DRAG])
    jacobian = np.empty((6, 6))
    state = np.empty(6)
    for row in rows:
        state[:] = starts[row]
        _integrate(constants, state, dt[row], substep_count(dt[row], max_step), columns, kinds)
        _state_jacobian(columns, jacobian)
        write_pair(row, ends[row], state, jacobian, A_i, A_j, b)
        for r in range(6):
            A_drag[row, r] = -columns[3, r]


def motion_residual(
    model: BallisticModel, x_i: np.ndarray, x_j: np.ndarray, dt: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``factors.residuals.motion_residual`` for (N, 6) pairs with finite dt > 0, compiled
    (``motion_into``): the same bits.  (r, J_i, J_j, J_drag)."""
    rows = np.asarray(x_i).shape[0]
    A_i, A_j = np.empty((rows, 6, 6)), np.empty((rows, 6, 6))
    A_drag, b = np.empty((rows, 6)), np.empty((rows, 6))
    motion_into(
        np.array(model._constants),
        model.max_step,
        np.ascontiguousarray(x_i, dtype=float),
        np.ascontiguousarray(x_j, dtype=float),
        np.ascontiguousarray(dt, dtype=float),
        np.arange(rows),
        A_i,
        A_j,
        A_drag,
        b,
    )
    return b, A_i, A_j, A_drag
