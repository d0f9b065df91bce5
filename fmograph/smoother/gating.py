"""Measurement prediction, innovation covariances and chi-square gates for candidates.

All functions are pure: a state with its covariance and a set of candidate measurements in,
distances and decisions out.  The same code gates in the filter, the batch smoother (on the
leave-one-out residual) and the online smoother.
"""

from __future__ import annotations

from dataclasses import dataclass
from math import isfinite, nan

import numpy as np
from scipy.special import ndtr

from factors.measurement import PinholeRig, pixel_depth_residual, predict_one
from fmograph.smoother.compiled import measurement as compiled_measurement
from fmograph.smoother.setup import Measurements

# z-depth (m) taken for "the plane behind" where a camera ray meets no plane (an open side).
NO_BACKGROUND_DEPTH = 15.0
# Up to this many candidates the distances are computed in plain floats (closed-form LDLᵀ of the
# 2×2 / 3×3 innovation covariances); numpy's per-call overhead dominates at these sizes.
_FEW_CANDIDATES = 8
# m: a depth this near the plane behind its pixel (or within 2σ of it) may read that plane.
ON_PLANE_MIN = 0.05


@dataclass(frozen=True)
class CandidateInnovations:
    """Innovations of candidates against one predicted state (rows follow ``index``)."""

    index: np.ndarray  # indices into Measurements
    residual: np.ndarray  # (M, 3) predicted − measured (u, v, depth); depth NaN where missing
    jacobian: np.ndarray  # (M, 3, 6)
    pixel_distance2: np.ndarray  # (M,) squared Mahalanobis distance of the pixel part (2 dof)
    depth_distance2: np.ndarray  # (M,) squared distance of the depth part alone (1 dof), NaN when missing
    joint_distance2: np.ndarray  # (M,) pixel + depth jointly (3 dof) or pixel only (2 dof)


def candidate_innovations(
    rig: PinholeRig, x: np.ndarray, P: np.ndarray, meas: Measurements, index: np.ndarray
) -> CandidateInnovations:
    """Mahalanobis distances of the candidates ``index`` from the prediction ``(x, P)``."""
    count = index.shape[0]
    if 0 < count <= _FEW_CANDIDATES:
        few = _few_candidate_innovations(rig, x, P, meas, index)
        if few is not None:
            return few
    measured = np.column_stack([meas.uv[index], np.nan_to_num(meas.depth[index], nan=0.0)])
    residual, jacobian = pixel_depth_residual(rig, np.broadcast_to(x, (count, 6)), measured)
    residual = residual.copy()
    has_depth = np.isfinite(meas.depth[index])
    residual[~has_depth, 2] = np.nan
    HP = jacobian @ P  # (M, 3, 6)
    S = HP @ np.swapaxes(jacobian, 1, 2)  # (M, 3, 3)
    S[:, 0, 0] += meas.pixel_sigma[index] ** 2
    S[:, 1, 1] += meas.pixel_sigma[index] ** 2
    S[:, 2, 2] += np.where(has_depth, meas.depth_sigma[index] ** 2, 1.0)
    pixel_distance2 = _quadratic_form(residual[:, :2], S[:, :2, :2])
    depth_distance2 = np.where(has_depth, residual[:, 2] ** 2 / S[:, 2, 2], np.nan)
    joint = pixel_distance2.copy()
    if np.any(has_depth):
        joint[has_depth] = _quadratic_form(residual[has_depth], S[has_depth])
    return CandidateInnovations(index, residual, jacobian, pixel_distance2, depth_distance2, joint)


def _few_candidate_innovations(
    rig: PinholeRig, x: np.ndarray, P: np.ndarray, meas: Measurements, index: np.ndarray
) -> CandidateInnovations | None:
    """``candidate_innovations`` for a few candidates in plain floats; None where S is not positive.

    Every candidate shares the prediction h(x) and H, so H·P·Hᵀ (only the position block of P
    enters: H has zero velocity columns) is formed once and each candidate adds its own R.  The
    distances come from S = L·D·Lᵀ: the pixel part is the leading 2×2 block's share, the joint
    3-dof distance adds the depth row's.  They equal ``np.linalg.solve``'s to rounding.
    """
    prediction, d_position = predict_one(rig, x[:3].tolist(), with_jacobian=True)
    p0, p1, p2 = P[:3, :3].tolist()
    HP = [[(h0 * p0[j] + h1 * p1[j]) + h2 * p2[j] for j in range(3)] for h0, h1, h2 in d_position]
    HPHt = [[(a[0] * b[0] + a[1] * b[1]) + a[2] * b[2] for b in d_position] for a in HP]
    s01, s02, s12 = HPHt[0][1], HPHt[0][2], HPHt[1][2]
    uv = meas.uv[index].tolist()
    depths = meas.depth[index].tolist()
    pixel_sigmas = meas.pixel_sigma[index].tolist()
    depth_sigmas = meas.depth_sigma[index].tolist()
    residuals, pixel, depth, joint = [], [], [], []
    for (u, v), measured_depth, pixel_sigma, depth_sigma in zip(
        uv, depths, pixel_sigmas, depth_sigmas, strict=True
    ):
        r0, r1 = prediction[0] - u, prediction[1] - v
        pixel_variance = pixel_sigma * pixel_sigma
        d0 = HPHt[0][0] + pixel_variance
        l10 = s01 / d0
        d1 = (HPHt[1][1] + pixel_variance) - l10 * s01
        if not (d0 > 0.0 and d1 > 0.0):
            return None
        y1 = r1 - l10 * r0
        pixel_distance2 = r0 * r0 / d0 + y1 * y1 / d1
        if isfinite(measured_depth):
            r2 = prediction[2] - measured_depth
            s22 = HPHt[2][2] + depth_sigma * depth_sigma
            l20 = s02 / d0
            l21 = (s12 - l20 * s01) / d1
            d2 = s22 - l20 * s02 - l21 * l21 * d1
            if not d2 > 0.0:
                return None
            y2 = r2 - l20 * r0 - l21 * y1
            depth.append(r2 * r2 / s22)
            joint.append(pixel_distance2 + y2 * y2 / d2)
        else:
            r2 = nan
            depth.append(nan)
            joint.append(pixel_distance2)
        residuals.append([r0, r1, r2])
        pixel.append(pixel_distance2)
    jacobian = np.zeros((len(residuals), 3, 6))
    jacobian[:, :, :3] = d_position
    return CandidateInnovations(
        index, np.array(residuals), jacobian, np.array(pixel), np.array(depth), np.array(joint)
    )


def _quadratic_form(residual: np.ndarray, covariance: np.ndarray) -> np.ndarray:
    solved = np.linalg.solve(covariance, residual[..., None])[..., 0]
    return np.einsum("ni,ni->n", residual, solved)


def leave_one_out_distance2(
    residual: np.ndarray,
    jacobian: np.ndarray,
    state_covariance: np.ndarray,
    measurement_covariance: np.ndarray,
) -> np.ndarray:
    """Squared distance of included measurements from the estimate *without* them.

    For a measurement that is part of the solution, the innovation of the solution that omits
    it has distance ``rᵀ (R − H P Hᵀ)⁻¹ r``, where r is its residual against the full solution
    and P the full solution's covariance: one formula scores accepted and rejected candidates on
    the same scale, without re-solving once per measurement.
    """
    HPHt = jacobian @ state_covariance @ np.swapaxes(jacobian, -1, -2)
    residual_covariance = measurement_covariance - HPHt
    # Guard the rare case of a measurement that determines the state alone (R − HPHᵀ ≈ 0).
    dim = residual.shape[-1]
    floor = 1e-9 * np.einsum("nii->n", measurement_covariance)[:, None, None] * np.eye(dim)
    residual_covariance = residual_covariance + floor
    return _quadratic_form(residual, residual_covariance)


def kalman_update(
    x: np.ndarray, P: np.ndarray, residual: np.ndarray, H: np.ndarray, R: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """EKF update with residual = predicted − measured (Joseph form, for a symmetric PSD result)."""
    return compiled_measurement.kalman_update(
        np.ascontiguousarray(x, dtype=float),
        np.ascontiguousarray(P, dtype=float),
        np.ascontiguousarray(residual, dtype=float),
        np.ascontiguousarray(H, dtype=float),
        np.ascontiguousarray(R, dtype=float),
    )


def kalman_step(
    x: np.ndarray, P: np.ndarray, meas: Measurements, innov: CandidateInnovations, k: int, gate_depth: float
) -> tuple[np.ndarray, np.ndarray, bool]:
    """EKF update with candidate k of ``innov``: its pixel, and its depth only when the depth's
    own distance passes ``gate_depth``.  Returns the updated (x, P) and whether the depth was used."""
    index = int(innov.index[k])
    depth_distance2 = float(innov.depth_distance2[k])
    use_depth = isfinite(depth_distance2) and depth_distance2 <= gate_depth
    x_new, P_new = compiled_measurement.candidate_update(
        np.ascontiguousarray(x, dtype=float),
        np.ascontiguousarray(P, dtype=float),
        innov.residual[k],
        innov.jacobian[k],
        float(meas.pixel_sigma[index]),
        float(meas.depth_sigma[index]),
        use_depth,
    )
    return x_new, P_new, use_depth


def bleed_more_likely(
    behind: np.ndarray | float, variance: np.ndarray | float, span: np.ndarray | float, bleed_rate: float
) -> np.ndarray:
    """Whether each depth is more likely a bleed than the ball's own reading.

    A stereo matcher that loses a small ball reads what lies behind it, never in front, so a
    depth ``behind`` the predicted surface (m, > 0 when farther) is either the ball's reading
    (Gaussian with the predictive ``variance``) or a reading of what lies behind, each kind with
    prior rate ``bleed_rate``: something anywhere on the ``span`` (m) between the ball and the
    plane behind it (a player: uniform on the span), or that plane itself (the wall seen through
    the ball), both blurred by the same Gaussian.  True where a bleed's posterior is the larger; a
    depth in front of the track is never a bleed.  For a few metres of span the boundary sits near
    3σ behind (the symmetric χ² gate's is 3.9σ), and nearer where the depth reads the plane; as
    the span shrinks below σ (a ball at the wall) the readings coincide and the prior keeps the
    ball's.
    """
    behind, variance, span = (np.asarray(a, dtype=float) for a in (behind, variance, span))
    with np.errstate(invalid="ignore", divide="ignore"):
        sd = np.sqrt(variance)
        normal = 1.0 / (np.sqrt(2.0 * np.pi) * sd)
        ball = (1.0 - 2.0 * bleed_rate) * np.exp(-0.5 * (behind / sd) ** 2) * normal
        between = (ndtr(behind / sd) - ndtr((behind - span) / sd)) / span
        at_plane = np.exp(-0.5 * ((behind - span) / sd) ** 2) * normal
        bleed = bleed_rate * (between + at_plane)
        return (behind > 0.0) & (span > 0.0) & (bleed > ball)


def reads_background(
    meas: Measurements, innov: CandidateInnovations, k: int, P: np.ndarray, bleed_rate: float
) -> bool:
    """Whether candidate k's depth reads the plane behind its pixel (``meas.background``) rather
    than the ball predicted by ``innov`` with state covariance ``P``.

    Only a depth within 2σ (at least ``ON_PLANE_MIN``) of that plane, where the prediction puts
    the ball more than 3σ (predictive, depth noise included) in front of the plane, and where a
    bleed is the likelier reading (:func:`bleed_more_likely`).  The χ² gate alone kept such
    depths up to 3.9σ, and a few of them pulled a short track's range half a metre towards the
    wall, after which it lost the ball.  A reading at the plane that the
    prediction also allows (the ball at the wall, or a broad prediction) is kept.
    """
    index = int(innov.index[k])
    depth = float(meas.depth[index])
    if meas.background is None or not isfinite(depth):
        return False
    behind = float(meas.background[index])
    depth_sigma = float(meas.depth_sigma[index])
    if not (isfinite(behind) and abs(depth - behind) < max(2.0 * depth_sigma, ON_PLANE_MIN)):
        return False
    row = innov.jacobian[k, 2]
    predicted_depth = depth + float(innov.residual[k, 2])
    variance = float(row @ P @ row) + depth_sigma**2
    span = behind - predicted_depth
    return span > 3.0 * variance**0.5 and bool(
        bleed_more_likely(depth - predicted_depth, variance, span, bleed_rate)
    )


def assign_nearest(
    distance2: np.ndarray, seniority: np.ndarray, confidence: np.ndarray, gate: float
) -> np.ndarray:
    """Each hypothesis' candidate (−1: none) from their (H, C) squared distances: hypotheses of
    higher ``seniority`` (H,: the detections each has taken lately) first, among equals the one
    whose detections the detector believes more (``confidence``, H,: their mean), then the
    closest pairs inside the gate; each candidate to one hypothesis at most.

    Hypotheses that each took the nearest free candidate in list order let the first take the
    ball's detection: a tentative seeded on a distractor listed before the ball took the ball's
    next detections, and the one seeded on the ball, left without them, died — the track began
    at the distractor with a velocity that bridged the two.  Distance alone cannot rank seeds
    (their velocity is unknown: a blob just ahead of the ball is nearer its next position than
    the ball itself), and by distance a seed one frame old, broad, would take every detection
    from the hypothesis that has followed the ball for frames.
    """
    distance2 = np.asarray(distance2, dtype=float)
    chosen = np.full(distance2.shape[0], -1, dtype=int)
    if distance2.size == 0:
        return chosen
    rows, cols = np.nonzero(distance2 <= gate)
    order = np.lexsort(
        (
            distance2[rows, cols],
            -np.asarray(confidence, dtype=float)[rows],
            -np.asarray(seniority, dtype=float)[rows],
        )
    )
    taken = np.zeros(distance2.shape[1], dtype=bool)
    for row, col in zip(rows[order].tolist(), cols[order].tolist(), strict=True):
        if chosen[row] < 0 and not taken[col]:
            chosen[row] = col
            taken[col] = True
    return chosen
