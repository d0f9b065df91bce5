"""The batch graph's linearisation, family by family, compiled (the motion rows are
``compiled.motion.motion_into``): each kernel writes one factor
family's unwhitened blocks for the listed intervals straight into the segment's arrays, with the
bits of the ``factors`` paths the batch took before (tested in ``tests/test_smoother_compiled.py``).

A segment solve linearises a few hundred intervals a dozen times, and a track's hypothesis search
runs a hundred solves: in numpy the fixed cost of each small operation, and in ``factors``' one-row
paths the Python floats, cost more than the arithmetic.
"""

from __future__ import annotations

import numba
import numpy as np

from fmograph.smoother.compiled import JIT
from fmograph.smoother.compiled.bounce import _locate_contact, bounce_map_at
from fmograph.smoother.compiled.measurement import camera_residual_into
from fmograph.smoother.compiled.motion import (
    DRAG,
    PLAIN,
    _integrate,
    _state_jacobian,
    dot3,
    substep_count,
    write_pair,
)


@numba.njit(**JIT)
def bounce_into(
    constants: np.ndarray,
    max_step: float,
    states: np.ndarray,
    dt: np.ndarray,
    rows: np.ndarray,
    normal: np.ndarray,
    offset: float,
    parts: np.ndarray,
    restitution: float,
    friction: float,
    A_i: np.ndarray,
    A_j: np.ndarray,
    A_surface: np.ndarray,
    A_drag: np.ndarray,
    b: np.ndarray,
    gap: np.ndarray,
    d_gap: np.ndarray,
) -> None:
    """``factors.residuals.bounce_residual`` of the bounce intervals ``rows`` on one plane (finite
    dt > 0, factors' one-row path) into the segment's blocks, and each interval's contact gap
    (``factors.bounce.contact_gap``) into ``gap`` (K−1,) and ``d_gap`` (K−1, 6): zero where the
    interval's path meets the plane, else the distance from it at the end the contact is
    clipped to (the start state, or the end of the unbounced path while the contact lies ahead)."""
    columns = np.empty((4, 6))
    kinds = np.array([PLAIN, PLAIN, PLAIN, DRAG])
    end_jacobian = np.empty((6, 6))
    end = np.empty(6)
    for row in rows:
        count = substep_count(dt[row], max_step)
        substep = dt[row] / count
        start = states[row].copy()
        # One contact search serves the bounce map and the contact gap.
        slot, before, found = _locate_contact(constants, start, substep, count, normal, offset)
        predicted, jacobian, d_restitution, d_friction, d_k = bounce_map_at(
            constants, start, substep, count, normal, parts, restitution, friction, slot, before, found
        )
        write_pair(row, states[row + 1], predicted, jacobian, A_i, A_j, b)
        for r in range(6):
            A_surface[row, r, 0] = -d_restitution[r]
            A_surface[row, r, 1] = -d_friction[r]
            A_drag[row, r] = -d_k[r]
        for c in range(6):
            d_gap[row, c] = 0.0
        if found:
            gap[row] = 0.0
        elif before > 0.0:  # no contact yet, still approaching: it lies ahead of the interval
            end[:] = start
            _integrate(constants, end, dt[row], count, columns, kinds)
            _state_jacobian(columns, end_jacobian)
            gap[row] = dot3(normal, end, 0) - offset
            for c in range(6):
                along = normal[0] * end_jacobian[0, c] + normal[1] * end_jacobian[1, c]
                d_gap[row, c] = along + normal[2] * end_jacobian[2, c]
        else:
            gap[row] = dot3(normal, start, 0) - offset
            for c in range(3):
                d_gap[row, c] = normal[c]


@numba.njit(**JIT)
def whiten(w_pp: np.ndarray, w_vp: np.ndarray, w_vv: np.ndarray, J: np.ndarray) -> np.ndarray:
    """W @ J for every interval, W = [[w_pp·I, 0], [w_vp·I, w_vv·I]] (``graph._whiten``); J (N, 6, c)."""
    out = np.empty(J.shape)
    for n in range(J.shape[0]):
        for r in range(3):
            for c in range(J.shape[2]):
                out[n, r, c] = w_pp[n] * J[n, r, c]
                out[n, 3 + r, c] = w_vp[n] * J[n, r, c] + w_vv[n] * J[n, 3 + r, c]
    return out


@numba.njit(**JIT)
def measurement_rows(
    camera: np.ndarray,
    states: np.ndarray,
    meas_state: np.ndarray,
    measured: np.ndarray,
    sigma: np.ndarray,
    has_depth: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """``factors.measurement.pixel_depth_residual`` of each measurement's state, divided by its σ,
    the depth row zeroed where it has none: (r (M, 3), J (M, 3, 6)).  ``camera``: ``rig_array``."""
    rows = meas_state.shape[0]
    residual = np.zeros((rows, 3))
    jacobian = np.zeros((rows, 3, 6))
    for m in range(rows):
        width = 3 if has_depth[m] else 2
        camera_residual_into(camera, states[meas_state[m]], measured[m], width, residual[m], jacobian[m])
        for row in range(width):
            residual[m, row] /= sigma[m, row]
            for col in range(3):
                jacobian[m, row, col] /= sigma[m, row]
    return residual, jacobian


@numba.njit(**JIT)
def volume_rows(
    states: np.ndarray,
    distance: np.ndarray,
    normals: np.ndarray,
    offsets: np.ndarray,
    extents: np.ndarray,
    has_extent: np.ndarray,
    seen: np.ndarray,
    z: np.ndarray,
    min_range: np.ndarray,
    box_weight: np.ndarray,
    max_speed: float,
    volume_sigma: float,
    speed_sigma: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``graph._volume_bounds``' hinge rows (state index, A (n, 1, 6), b (n, 1)), in its order:
    the states beyond a plane (state by state, plane by plane), those nearer the camera than
    their box allows, those faster than ``max_speed``.

    ``distance`` (K, P+1): each state's signed distance from the P planes and, last, from the
    camera's near plane; ``normals`` (P+1, 3) and ``offsets`` (P+1,) theirs.  A plane with an
    extent only bounds the states over or under it; the near plane only the states with a
    detection (``seen``).
    ``min_range`` (K,) NaN where a state has no box bound; ``box_weight`` (K,) that bound's weight.
    """
    K, columns = distance.shape
    planes = columns - 1
    index = np.empty(K * (columns + 1), dtype=np.int64)
    A = np.zeros((K * (columns + 1), 1, 6))
    b = np.empty((K * (columns + 1), 1))
    count = 0
    for k in range(K):
        for p in range(columns):
            value = distance[k, p]
            if not value < 0.0:
                continue
            if p == planes and not seen[k]:
                continue
            if p < planes and has_extent[p] and not _over(states[k], normals[p], offsets[p], extents[p]):
                continue
            index[count] = k
            for axis in range(3):
                A[count, 0, axis] = normals[p, axis] / volume_sigma
            b[count, 0] = -(value / volume_sigma)
            count += 1
    axis_normal = normals[planes]
    for k in range(K):
        if not (np.isfinite(min_range[k]) and z[k] < min_range[k]):
            continue
        weight = box_weight[k]
        index[count] = k
        for axis in range(3):
            A[count, 0, axis] = axis_normal[axis] * (weight / volume_sigma)
        b[count, 0] = -((z[k] - min_range[k]) * weight / volume_sigma)
        count += 1
    for k in range(K):
        v = states[k, 3:]
        speed = np.sqrt((v[0] * v[0] + v[1] * v[1]) + v[2] * v[2])
        if not speed > max_speed:
            continue
        index[count] = k
        for axis in range(3):
            A[count, 0, 3 + axis] = states[k, 3 + axis] / speed / speed_sigma
        b[count, 0] = -((speed - max_speed) / speed_sigma)
        count += 1
    return index[:count].copy(), A[:count].copy(), b[:count].copy()


@numba.njit(**JIT)
def _over(x: np.ndarray, normal: np.ndarray, offset: float, extent: np.ndarray) -> bool:
    """``ContactPlane.over``: whether the foot of x on the plane lies inside its extent."""
    signed_distance = dot3(normal, x, 0) - offset
    for axis in range(3):
        foot = x[axis] - signed_distance * normal[axis]
        if not (extent[0, axis] <= foot <= extent[1, axis]):
            return False
    return True
