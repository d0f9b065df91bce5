"""The measurement side: the EKF update of the gating and the camera factors' residual."""

from __future__ import annotations

from collections.abc import Callable
from math import sqrt

import numba
import numpy as np

from factors.measurement import PinholeRig
from fmograph.smoother.compiled import JIT
from fmograph.smoother.compiled.motion import mul6


@numba.njit(**JIT)
def kalman_update(
    x: np.ndarray, P: np.ndarray, residual: np.ndarray, H: np.ndarray, R: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """EKF update with residual = predicted − measured (Joseph form, for a symmetric PSD result).

    ``gating.kalman_update``'s maths for a few measurement rows, in loops: numpy's calls cost
    ~12 µs for these 6×6 and 3×3 products and solve, these ~1 µs (the results agree to rounding).
    K = P Hᵀ S⁻¹ from S W = H P by elimination with partial pivoting; a singular S raises.
    """
    rows = H.shape[0]
    HP = np.zeros((rows, 6))
    for row in range(rows):
        for col in range(6):
            total = 0.0
            for inner in range(6):
                total += H[row, inner] * P[inner, col]
            HP[row, col] = total
    S = np.empty((rows, rows))
    for row in range(rows):
        for col in range(rows):
            total = 0.0
            for inner in range(6):
                total += HP[row, inner] * H[col, inner]
            S[row, col] = total + R[row, col]
    W = HP.copy()  # becomes S⁻¹ H P = Kᵀ
    for col in range(rows):
        pivot = col
        for row in range(col + 1, rows):
            if abs(S[row, col]) > abs(S[pivot, col]):
                pivot = row
        if S[pivot, col] == 0.0:
            raise np.linalg.LinAlgError("singular innovation covariance")
        if pivot != col:
            for inner in range(rows):
                S[col, inner], S[pivot, inner] = S[pivot, inner], S[col, inner]
            for inner in range(6):
                W[col, inner], W[pivot, inner] = W[pivot, inner], W[col, inner]
        for row in range(col + 1, rows):
            factor = S[row, col] / S[col, col]
            for inner in range(col, rows):
                S[row, inner] -= factor * S[col, inner]
            for inner in range(6):
                W[row, inner] -= factor * W[col, inner]
    for col in range(rows - 1, -1, -1):
        for inner in range(6):
            total = W[col, inner]
            for later in range(col + 1, rows):
                total -= S[col, later] * W[later, inner]
            W[col, inner] = total / S[col, col]
    x_new = x.copy()
    for row in range(rows):
        for inner in range(6):
            x_new[inner] -= W[row, inner] * residual[row]
    I_KH = np.eye(6)
    for row in range(6):
        for col in range(6):
            for inner in range(rows):
                I_KH[row, col] -= W[inner, row] * H[inner, col]
    first = np.empty((6, 6))
    mul6(I_KH, P, first)
    P_new = np.empty((6, 6))
    for row in range(6):
        for col in range(6):
            total = 0.0
            for inner in range(6):
                total += first[row, inner] * I_KH[col, inner]
            noise = 0.0  # (K R Kᵀ)[row, col]
            for a in range(rows):
                for b in range(rows):
                    noise += W[a, row] * R[a, b] * W[b, col]
            P_new[row, col] = total + noise
    for row in range(6):
        for col in range(row + 1, 6):
            P_new[row, col] = P_new[col, row] = 0.5 * (P_new[row, col] + P_new[col, row])
    return x_new, P_new


@numba.njit(**JIT)
def candidate_update(
    x: np.ndarray,
    P: np.ndarray,
    residual: np.ndarray,
    jacobian: np.ndarray,
    pixel_sigma: float,
    depth_sigma: float,
    use_depth: bool,
) -> tuple[np.ndarray, np.ndarray]:
    """``kalman_update`` with one candidate's (u, v[, depth]) rows (``residual`` (3,), ``jacobian``
    (3, 6)): the depth row only with ``use_depth``; R = diag(σ_px², σ_px²[, σ_depth²])."""
    rows = 3 if use_depth else 2
    R = np.zeros((rows, rows))
    R[0, 0] = R[1, 1] = pixel_sigma * pixel_sigma
    if use_depth:
        R[2, 2] = depth_sigma * depth_sigma
    return kalman_update(x, P, residual[:rows].copy(), jacobian[:rows].copy(), R)


@numba.njit(**JIT)
def camera_residual(camera: np.ndarray, x: np.ndarray, measured: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(predicted − measured, d residual/d state (width, 6)) for [u, v(, surface depth)] of one
    state, width = len(measured): ``factors.measurement.predict_one``'s arithmetic, operation for
    operation (the bits of ``pixel_depth_residual`` / ``pixel_residual`` for one row).

    ``camera`` (17,): fx, fy, cx, cy, radius, world_from_camera R row-major (9), t (3) — ``rig_array``.
    """
    width = measured.shape[0]
    residual = np.empty(width)
    jacobian = np.zeros((width, 6))
    camera_residual_into(camera, x, measured, width, residual, jacobian)
    return residual, jacobian


@numba.njit(**JIT)
def camera_residual_into(
    camera: np.ndarray,
    x: np.ndarray,
    measured: np.ndarray,
    width: int,
    residual: np.ndarray,
    jacobian: np.ndarray,
) -> None:
    """``camera_residual``'s first ``width`` rows written into ``residual`` and ``jacobian``'s
    position columns (its velocity columns are left as they are: zero for a camera)."""
    fx, fy, cx, cy, radius = camera[0], camera[1], camera[2], camera[3], camera[4]
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = (
        camera[5],
        camera[6],
        camera[7],
        camera[8],
        camera[9],
        camera[10],
        camera[11],
        camera[12],
        camera[13],
    )
    o0, o1, o2 = x[0] - camera[14], x[1] - camera[15], x[2] - camera[16]
    x_cam = (o0 * r00 + o1 * r10) + o2 * r20
    y_cam = (o0 * r01 + o1 * r11) + o2 * r21
    z_cam = (o0 * r02 + o1 * r12) + o2 * r22
    inverse_z = 1.0 / z_cam
    distance = sqrt((x_cam * x_cam + y_cam * y_cam) + z_cam * z_cam)
    surface_fraction = 1.0 - radius / distance
    prediction = (fx * x_cam * inverse_z + cx, fy * y_cam * inverse_z + cy, z_cam * surface_fraction)
    inverse_z2 = inverse_z * inverse_z
    depth_scale = radius * z_cam / (distance * distance * distance)
    d_camera = (
        (fx * inverse_z, 0.0, -fx * x_cam * inverse_z2),
        (0.0, fy * inverse_z, -fy * y_cam * inverse_z2),
        (depth_scale * x_cam, depth_scale * y_cam, depth_scale * z_cam + surface_fraction),
    )
    rotation = ((r00, r01, r02), (r10, r11, r12), (r20, r21, r22))
    for row in range(width):
        residual[row] = prediction[row] - measured[row]
        d0, d1, d2 = d_camera[row]
        for col in range(3):
            axis = rotation[col]
            jacobian[row, col] = (d0 * axis[0] + d1 * axis[1]) + d2 * axis[2]


def rig_array(rig: PinholeRig) -> np.ndarray:
    """The rig as ``camera_residual``'s (17,) array."""
    return np.array(
        [
            rig.fx,
            rig.fy,
            rig.cx,
            rig.cy,
            rig.radius,
            *rig.rotation.ravel().tolist(),
            *rig.translation.tolist(),
        ]
    )


def camera_residual_of(
    rig: PinholeRig,
) -> Callable[[PinholeRig, np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]:
    """``pixel_depth_residual`` / ``pixel_residual`` of one state for this rig, compiled
    (``camera_residual``), for ``factors.gtsam_adapters``' camera factors' ``residual_of``."""
    camera = rig_array(rig)

    def residual_of(_: PinholeRig, x: np.ndarray, measured: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return camera_residual(camera, x, measured)

    return residual_of
