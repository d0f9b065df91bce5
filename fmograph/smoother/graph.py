"""The whole-track factor graph of one segment, solved by Levenberg–Marquardt over GTSAM linear solves.

Variables: one state ``[p, v]`` per frame, one ``[restitution, friction]`` per plane that the
track bounces on, and optionally the drag factor k.  Factors: pixel(+depth) measurements,
ballistic motion, restitution bounces, rolling along the floor and velocity-free "hit"
intervals, plus priors.

Why not ``gtsam.LevenbergMarquardtOptimizer`` over ``CustomFactor``s: it costs O(N²) here and
one Python callback per factor.  Instead every factor family is linearised at once by the
vectorised numpy residuals in ``factors/`` (the same functions the GTSAM adapters wrap), the
whitened Jacobians go into a ``gtsam.GaussianFactorGraph`` of ``JacobianFactor``s, and GTSAM's
multifrontal solver does the sparse elimination in C++ — linear in the track length.  Marginal
covariances come from ``gtsam.Marginals`` on the final linearisation.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import gtsam
import numpy as np

from factors.magnus import magnus_increment
from factors.measurement import PinholeRig
from factors.motion import BallisticModel, process_noise_blocks
from factors.residuals import (
    bounce_residual,
    contact_gap_residual,
    hit_residual,
    motion_residual,
    rolling_residual,
)
from factors.rolling import NORMAL_ROWS
from fmograph.smoother import banded
from fmograph.smoother.compiled import linearise as compiled_linearise
from fmograph.smoother.compiled import motion as compiled_motion
from fmograph.smoother.compiled import schedule as compiled_schedule
from fmograph.smoother.compiled.measurement import rig_array
from fmograph.smoother.filter import NO_PLANE, Surfaces, bounce_noise
from fmograph.smoother.options import SmootherOptions

MOTION, BOUNCE, HIT, ROLL = 0, 1, 2, 3
FIXED_KINDS = (HIT, ROLL)
"""Interval kinds a solve keeps as given (bounces are re-scheduled from the states)."""
_TRACE = False
MAX_REJECTIONS = 8
INITIAL_DAMPING = 1e-4
"""LM's first damping, relative to the mean diagonal of JᵀJ (whitened motion factors make that
diagonal ~1e5 at 60 fps, so an absolute λ would start orders of magnitude too small)."""
MAX_POSITION_STEP = 3.0
"""Metres: the largest position change one LM step may make (else the damping grows)."""
SCHEDULE_COST_GROWTH = 1.5
"""A step whose new bounce schedule raises the cost more than this factor is taken under the old
schedule instead: such a rise is a step into another basin, not progress."""


@dataclass(frozen=True)
class SegmentProblem:
    """Everything fixed while one segment is solved."""

    t: np.ndarray  # (K,)
    meas_state: np.ndarray  # (M,) state index of each used measurement
    meas_uvd: np.ndarray  # (M, 3) pixel u, v and surface depth (0 where unused)
    meas_sigma: np.ndarray  # (M, 3) σ of u, v, depth
    meas_has_depth: np.ndarray  # (M,) bool
    model: BallisticModel
    rig: PinholeRig
    surfaces: Surfaces
    options: SmootherOptions
    first_state_prior: tuple[np.ndarray, np.ndarray] | None = None  # (mean, covariance)
    robust_scale: float | None = None
    """Cauchy scale (in σ) for iteratively reweighted measurements; None = plain Gaussian."""
    min_range: np.ndarray | None = None
    """(K,) nearest z-depth each state may have (NaN: no bound), from its detection's box size."""
    lift_sigma: float | None = None
    """Prior σ (1/s) of each flight piece's lift vector (:func:`flight_pieces`); None: no lift
    variables.  The batch sets it for a track's final solve (``options.lift_sigma``)."""
    hit_timing: bool = False
    """Hit intervals' position σ covers the hit's unknown moment (:func:`hit_sigma`); the batch
    sets it for a track's final solve only: while hits are searched and pruned a σ that grows
    with the velocity jump would make large jumps cheap (a depthless stretch then keeps hits
    standing in for bounces)."""


@dataclass
class SegmentSolution:
    states: np.ndarray  # (K, 6)
    kinds: np.ndarray  # (K−1,) MOTION / BOUNCE / HIT / ROLL
    planes: np.ndarray  # (K−1,) plane index for BOUNCE intervals else −1
    surface: np.ndarray  # (P, 2) restitution, friction per plane
    drag: float
    chi2: float
    lift: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    """(K−1, 3) lift vector s (1/s) of each interval's flight piece (0 outside pieces)."""
    covariances: np.ndarray | None = None  # (K, 6, 6)
    surface_covariance: np.ndarray | None = None  # (P, 2, 2)
    iterations: int = 0
    converged: bool = False
    motion_chi2: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (K−1,) per interval
    variance_factor: float = 1.0
    """σ₀² of the solve (:func:`variance_factor`): what the track reports is σ₀²·covariances.
    ``covariances`` stay at the configured σ, for which the batch's χ² gates are set."""


# ---------------------------------------------------------------------------------------------
# Linearisation: each family gives whitened blocks (A_i, A_j, A_surface, A_drag, b).
# ---------------------------------------------------------------------------------------------


@dataclass
class _Linearised:
    """Whitened Jacobian blocks of all factors; cost = Σ‖b‖² at the linearisation point."""

    unary_keys: np.ndarray
    unary_A: np.ndarray  # (M, m, 6)
    unary_b: np.ndarray  # (M, m)
    unary_rows: np.ndarray  # (M,) rows actually used (2 or 3)
    pair_i: np.ndarray
    pair_A_i: np.ndarray  # (N, r, 6)
    pair_A_j: np.ndarray
    pair_b: np.ndarray  # (N, r)
    pair_rows: np.ndarray  # (N,) 6 for motion / bounce, 3 for hit
    pair_surface: np.ndarray  # (N,) plane index or −1
    pair_A_surface: np.ndarray  # (N, r, 2)
    pair_A_drag: np.ndarray  # (N, r)
    interval_chi2: np.ndarray  # (K−1,)
    cost: float
    bound_keys: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    bound_A: np.ndarray = field(default_factory=lambda: np.zeros((0, 1, 6)))
    bound_b: np.ndarray = field(default_factory=lambda: np.zeros((0, 1)))
    pair_piece: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))
    """(N,) flight piece of each interval whose motion carries a lift variable, else −1."""
    pair_A_lift: np.ndarray = field(default_factory=lambda: np.zeros((0, 6, 3)))  # (N, 6, 3)
    normal_equations: tuple[banded.NormalEquations, _Layout] | None = None
    """The undamped normal equations at this point, kept for the damped retries of a rejected step."""


def _whiten_cholesky(cov: np.ndarray) -> np.ndarray:
    """W with Wᵀ W = cov⁻¹ (batched)."""
    L = np.linalg.cholesky(cov)
    return np.linalg.inv(L)


def _interval_whitening(
    problem: SegmentProblem, states: np.ndarray, dt: np.ndarray, kinds: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Whitening W (Wᵀ W = Q⁻¹) of every interval's process noise, as three (N,) factors.

    The white-acceleration Q(dt) is a 2×2 matrix ⊗ I₃, and a bounce only adds to the velocity
    block's diagonal, so its Cholesky factor and inverse are too:
    ``W = [[w_pp·I, 0], [w_vp·I, w_vv·I]]``.  Three numbers per interval instead of a batched 6×6
    Cholesky and inverse (the same lower-triangular W, to round-off).
    """
    position, coupling, velocity = process_noise_blocks(
        float(problem.model.accel_psd), np.asarray(dt, dtype=np.float64)
    )
    bounce = np.flatnonzero(kinds == BOUNCE)
    if bounce.size:
        speed = np.linalg.norm(states[bounce, 3:], axis=1)
        velocity[bounce] += bounce_noise(speed, problem.options)  # type: ignore[arg-type]
    rolls = kinds == ROLL
    if np.any(rolls):
        # A rolling ball's acceleration is drag and rolling resistance: no spin lift, no wobble.
        scale = ROLL_ACCEL_PSD / problem.model.accel_psd
        position[rolls] *= scale
        coupling[rolls] *= scale
        velocity[rolls] *= scale
    # Keep Q positive definite for tiny dt (timestamps that repeat).
    position += 1e-12
    velocity += 1e-12
    l_pp = np.sqrt(position)
    l_vp = coupling / l_pp
    l_vv = np.sqrt(velocity - l_vp**2)
    w_pp = 1.0 / l_pp
    w_vv = 1.0 / l_vv
    return w_pp, -l_vp * w_pp * w_vv, w_vv


def hit_sigma(
    velocity_before: np.ndarray, velocity_after: np.ndarray, dt: np.ndarray, options: SmootherOptions
) -> np.ndarray:
    """(N,) position σ of hit intervals: the configured σ and the hit's unknown moment.

    ``hit_residual`` puts the velocity change at the interval's middle; a change Δv at a moment
    uniform in the interval leaves a residual uniform within ±½·dt·|Δv|, whose σ is
    dt·|Δv|/√12 (a 40 m/s racquet hit at 60 fps: 19 cm).  Evaluated at the linearisation point,
    as the bounce's velocity noise is.
    """
    jump = np.linalg.norm(np.asarray(velocity_after) - np.asarray(velocity_before), axis=-1)
    return np.sqrt(options.hit_position_sigma**2 + (np.asarray(dt) * jump) ** 2 / 12.0)


def linearise(
    problem: SegmentProblem,
    states: np.ndarray,
    kinds: np.ndarray,
    planes: np.ndarray,
    surface: np.ndarray,
    drag: float,
    lift: np.ndarray | None = None,
) -> _Linearised:
    """Every factor's whitened blocks at ``states``; ``lift`` (K−1, 3) is each interval's lift
    vector (one value per flight piece, :func:`flight_pieces`; None: zero)."""
    model = BallisticModel(problem.model.gravity, drag, problem.model.accel_psd, problem.model.max_step)
    K = states.shape[0]
    dt = np.diff(problem.t)
    pieces = flight_pieces(kinds, problem.lift_sigma, problem.options.lift_min_intervals)
    lift = np.zeros((K - 1, 3)) if lift is None else _piecewise(pieces, lift)

    # Measurements: pixel + depth, whitened by their σ; unused depth rows are zeroed.
    m_idx = problem.meas_state
    r, J = compiled_linearise.measurement_rows(
        rig_array(problem.rig), states, m_idx, problem.meas_uvd, problem.meas_sigma, problem.meas_has_depth
    )
    unary_rows = np.where(problem.meas_has_depth, 3, 2)
    box_weight = None
    if problem.robust_scale is not None:
        # Cauchy IRLS, pixel pair and depth as separate terms, so a depth that bled to the wall
        # is down-weighted without losing its pixel.  Cost uses ρ(s) = c²·log(1 + s/c²).
        c2 = problem.robust_scale**2
        pixel_s = r[:, 0] ** 2 + r[:, 1] ** 2
        depth_s = r[:, 2] ** 2
        root_w = np.empty(r.shape)
        root_w[:, 0] = np.sqrt(1.0 / (1.0 + pixel_s / c2))
        root_w[:, 1] = root_w[:, 0]
        root_w[:, 2] = np.sqrt(1.0 / (1.0 + depth_s / c2))
        measurement_cost = float(np.sum(c2 * np.log1p(pixel_s / c2)) + np.sum(c2 * np.log1p(depth_s / c2)))
        # A box's range bound is that detection's: an outlying detection loses it with its pixel.
        box_weight = np.ones(K)
        box_weight[m_idx] = root_w[:, 0]
        r = r * root_w
        J = J * root_w[:, :, None]
    else:
        measurement_cost = float(np.sum(r**2))

    N = K - 1
    pair_A_i = np.zeros((N, 6, 6))
    pair_A_j = np.zeros((N, 6, 6))
    pair_b = np.zeros((N, 6))
    pair_A_surface = np.zeros((N, 6, 2))
    pair_A_drag = np.zeros((N, 6))
    pair_rows = np.where(kinds == HIT, 3, 6)

    # Residuals and Jacobians of every family first, unwhitened, then one whitening of all rows
    # (hit rows keep W = I: their σ is applied here and their velocity rows stay zero).
    motion = np.flatnonzero(kinds == MOTION)
    constants = np.array(model._constants)
    # The compiled maps take finite dt > 0 (the numpy paths the rest: repeated timestamps).
    compiled_dt = np.isfinite(dt) & (dt > 0)
    if motion.size and bool(np.all(compiled_dt[motion])):
        # Row by row through the compiled motion map (the same bits as factors' batched path).
        compiled_motion.motion_into(
            constants,
            model.max_step,
            states[:-1],
            states[1:],
            dt,
            motion,
            pair_A_i,
            pair_A_j,
            pair_A_drag,
            pair_b,
        )
    elif motion.size:
        res, J_i, J_j, J_k = motion_residual(model, states[motion], states[motion + 1], dt[motion])
        pair_A_i[motion] = J_i
        pair_A_j[motion] = J_j
        pair_A_drag[motion] = J_k
        pair_b[motion] = res
    # A piece's motion intervals are lifted motion (residuals.lifted_motion_residual): the same
    # residual minus the lift's increment.
    pair_A_lift = np.zeros((N, 6, 3))
    lifted = np.flatnonzero(pieces >= 0)
    if lifted.size:
        increment, d_start, d_end, d_lift = magnus_increment(
            states[lifted], states[lifted + 1], dt[lifted], lift[lifted]
        )
        pair_b[lifted] -= increment
        pair_A_i[lifted] -= d_start
        pair_A_j[lifted] -= d_end
        pair_A_lift[lifted] = -d_lift
    # A bounce must touch its plane: each bounce interval's contact gap (zero where its path meets
    # the plane) becomes a one-row residual on its first state (gathered by _contact_gaps).
    gap = np.zeros(N)
    d_gap = np.zeros((N, 6))
    bounce_planes = planes[kinds == BOUNCE]
    for plane in np.unique(bounce_planes) if bounce_planes.size else ():
        sel = np.flatnonzero((kinds == BOUNCE) & (planes == plane))
        contact_plane = problem.surfaces.planes[plane]
        # Row by row through factors' one-row path, compiled (the bits of its batched path).
        if bool(np.all(compiled_dt[sel])):
            normal, offset, parts = problem.surfaces.bounce_geometry[plane]
            compiled_linearise.bounce_into(
                constants,
                model.max_step,
                states,
                dt,
                sel,
                normal,
                offset,
                parts,
                float(surface[plane, 0]),
                float(surface[plane, 1]),
                pair_A_i,
                pair_A_j,
                pair_A_surface,
                pair_A_drag,
                pair_b,
                gap,
                d_gap,
            )
            continue
        res, J_i, J_j, J_e, J_mu, J_k = bounce_residual(
            model, states[sel], states[sel + 1], dt[sel], contact_plane, surface[plane, 0], surface[plane, 1]
        )
        pair_A_i[sel] = J_i
        pair_A_j[sel] = J_j
        pair_A_surface[sel, :, 0] = J_e
        pair_A_surface[sel, :, 1] = J_mu
        pair_A_drag[sel] = J_k
        pair_b[sel] = res
        plane_gap, plane_d_gap = contact_gap_residual(model, states[sel], dt[sel], contact_plane)
        gap[sel] = plane_gap[:, 0]
        d_gap[sel] = plane_d_gap[:, 0]
    rolls = np.flatnonzero(kinds == ROLL)
    if rolls.size:
        floor = problem.surfaces.planes[rolling_plane(problem.surfaces, model.gravity)]
        finite = bool(np.all(compiled_dt[rolls]))
        res, J_i, J_j, J_k = rolling_residual(
            model,
            states[rolls],
            states[rolls + 1],
            dt[rolls],
            floor,
            motion=compiled_motion.motion_residual if finite else None,
        )
        pair_A_i[rolls] = J_i
        pair_A_j[rolls] = J_j
        pair_A_drag[rolls] = J_k
        pair_b[rolls] = res
        # The contact rows have σ of their own (factors.rolling.rolling_covariance), not Q's.
        contact_scale = np.array([ROLL_CONTACT_SIGMA, ROLL_NORMAL_SPEED_SIGMA])
        contact_rows = (
            J_i[:, NORMAL_ROWS] / contact_scale[:, None],
            J_j[:, NORMAL_ROWS] / contact_scale[:, None],
            res[:, NORMAL_ROWS] / contact_scale,
        )
    hits = np.flatnonzero(kinds == HIT)
    if hits.size:
        res, J_i, J_j = hit_residual(states[hits], states[hits + 1], dt[hits])
        sigma = np.full((hits.size, 1, 1), problem.options.hit_position_sigma)
        if problem.hit_timing:
            sigma[:, 0, 0] = hit_sigma(states[hits, 3:], states[hits + 1, 3:], dt[hits], problem.options)
        pair_A_i[hits, :3] = J_i / sigma
        pair_A_j[hits, :3] = J_j / sigma
        pair_b[hits, :3] = res / sigma[:, :, 0]
    w_pp, w_vp, w_vv = _interval_whitening(problem, states, dt, kinds)
    w_pp[hits], w_vp[hits], w_vv[hits] = 1.0, 0.0, 1.0
    pair_A_i = compiled_linearise.whiten(w_pp, w_vp, w_vv, pair_A_i)
    pair_A_j = compiled_linearise.whiten(w_pp, w_vp, w_vv, pair_A_j)
    pair_A_surface = compiled_linearise.whiten(w_pp, w_vp, w_vv, pair_A_surface)
    pair_A_drag = compiled_linearise.whiten(w_pp, w_vp, w_vv, pair_A_drag[:, :, None])[:, :, 0]
    pair_A_lift = compiled_linearise.whiten(w_pp, w_vp, w_vv, pair_A_lift)
    pair_b = -compiled_linearise.whiten(w_pp, w_vp, w_vv, pair_b[:, :, None])[:, :, 0]
    if rolls.size:
        rows = list(NORMAL_ROWS)
        pair_A_i[rolls[:, None], rows] = contact_rows[0]
        pair_A_j[rolls[:, None], rows] = contact_rows[1]
        pair_b[rolls[:, None], rows] = -contact_rows[2]
        for block in (pair_A_surface, pair_A_drag, pair_A_lift):
            block[rolls[:, None], rows] = 0.0
    interval_chi2 = np.einsum("ni,ni->n", pair_b, pair_b)
    bound_keys, bound_A, bound_b = _volume_bounds(problem, states, box_weight)
    if kinds.size and kinds[0] == ROLL:
        # A segment that starts rolling: its first state is on the plane too (no factor before
        # it would hold its normal velocity, which the rolling motion ignores).
        start_A, start_b = _rolling_start_rows(problem, states[0])
        bound_keys = np.concatenate([bound_keys, [0, 0]])
        bound_A = np.concatenate([bound_A, start_A])
        bound_b = np.concatenate([bound_b, start_b])
    cost = measurement_cost + float(np.sum(interval_chi2)) + float(np.sum(bound_b**2))
    # The contact gaps are solved with the bounds and reported in the interval's χ² (how hits and
    # starts are judged).
    gap_keys, gap_A, gap_b = _contact_gaps(kinds, planes, gap, d_gap)
    if gap_keys.size:
        cost += float(np.sum(gap_b**2))
        interval_chi2 = interval_chi2.copy()
        np.add.at(interval_chi2, gap_keys, gap_b[:, 0] ** 2)
        bound_keys = np.concatenate([bound_keys, gap_keys])
        bound_A = np.concatenate([bound_A, gap_A])
        bound_b = np.concatenate([bound_b, gap_b])
    cost += _prior_cost(problem, states, surface, drag, planes, kinds)
    cost += _lift_prior_cost(problem, pieces, lift)
    return _Linearised(
        unary_keys=m_idx,
        unary_A=J,
        unary_b=-r,
        unary_rows=unary_rows,
        pair_i=np.arange(N),
        pair_A_i=pair_A_i,
        pair_A_j=pair_A_j,
        pair_b=pair_b,
        pair_rows=pair_rows,
        pair_surface=np.where(kinds == BOUNCE, planes, NO_PLANE),
        pair_A_surface=pair_A_surface,
        pair_A_drag=pair_A_drag,
        interval_chi2=interval_chi2,
        cost=cost,
        bound_keys=bound_keys,
        bound_A=bound_A,
        bound_b=bound_b,
        pair_piece=pieces,
        pair_A_lift=pair_A_lift,
    )


def flight_pieces(kinds: np.ndarray, lift_sigma: float | None, min_intervals: int) -> np.ndarray:
    """(K−1,) index of the flight piece each motion interval belongs to, −1 for the rest.

    A piece is a run of motion intervals between contacts and hits: the ball's spin, so its
    lift, stays nearly constant there and changes at a contact.  Pieces of fewer than
    ``min_intervals`` intervals (too short to tell a lift from the noise) and every interval
    when ``lift_sigma`` is None get −1: no lift variable.
    """
    pieces = np.full(kinds.shape, -1)
    if lift_sigma is None or kinds.size == 0:
        return pieces
    motion = kinds == MOTION
    starts = np.flatnonzero(motion & ~np.concatenate([[False], motion[:-1]]))
    ends = np.flatnonzero(motion & ~np.concatenate([motion[1:], [False]])) + 1
    index = 0
    for start, end in zip(starts, ends, strict=True):
        if end - start >= min_intervals:
            pieces[start:end] = index
            index += 1
    return pieces


def piece_lifts(pieces: np.ndarray, lift: np.ndarray) -> np.ndarray:
    """(pieces, 3): each piece's lift, the mean over its intervals (they agree within a solve;
    after the bounce schedule changes a new piece starts from the mean of what it covers)."""
    count = int(pieces.max()) + 1 if pieces.size else 0
    out = np.zeros((count, 3))
    if count:
        inside = pieces >= 0
        np.add.at(out, pieces[inside], lift[inside])
        out /= np.bincount(pieces[inside], minlength=count)[:, None]
    return out


def _piecewise(pieces: np.ndarray, lift: np.ndarray) -> np.ndarray:
    """(K−1, 3) lifts with every piece's intervals at the piece's value and 0 outside pieces."""
    out = np.zeros((pieces.size, 3))
    inside = pieces >= 0
    if np.any(inside):
        out[inside] = piece_lifts(pieces, lift)[pieces[inside]]
    return out


def _lift_prior_cost(problem: SegmentProblem, pieces: np.ndarray, lift: np.ndarray) -> float:
    if not np.any(pieces >= 0):
        return 0.0
    values = piece_lifts(pieces, lift)
    return float(np.sum((values / problem.lift_sigma) ** 2))


CONTACT_SIGMA = 0.02
"""σ (m) of a bounce interval's contact gap (``factors.bounce.contact_gap``)."""

ROLL_CONTACT_SIGMA = 0.01
"""σ (m) of a rolling state's distance from its plane (the scene's plane is known to ~1 cm)."""
ROLL_NORMAL_SPEED_SIGMA = 0.1
"""σ (m/s) of a rolling state's normal speed: a settling ball's last hops, a few mm high."""
ROLL_ACCEL_PSD = 1.0
"""White-acceleration density (m²/s³) along the plane while rolling: rolling resistance
(≈ 0.1–0.5 m/s², constant, which this absorbs at a²·T/q of χ²) and drag errors."""
ROLL_MAX_TILT_COS = 0.9
"""A plane the ball can roll on faces up within ≈ 25° of the vertical."""


def _rolling_start_rows(problem: SegmentProblem, state: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Whitened rows (A (2, 1, 6), b (2, 1)) holding a state on the rolling plane."""
    plane = problem.surfaces.planes[rolling_plane(problem.surfaces, problem.model.gravity)]
    A = np.zeros((2, 1, 6))
    A[0, 0, :3] = plane.normal / ROLL_CONTACT_SIGMA
    A[1, 0, 3:] = plane.normal / ROLL_NORMAL_SPEED_SIGMA
    gap = float(plane.signed_distance(state[:3])) / ROLL_CONTACT_SIGMA
    normal_speed = float(state[3:] @ plane.normal) / ROLL_NORMAL_SPEED_SIGMA
    b = -np.array([[gap], [normal_speed]])
    return A, b


def rolling_plane(surfaces: Surfaces, gravity: np.ndarray) -> int:
    """Index of the plane a ball rolls on (the floor: the edgeless plane gravity pushes into most
    squarely, within ``ROLL_MAX_TILT_COS``), or NO_PLANE.  A table's top is not rolled on."""
    g = float(np.linalg.norm(gravity))
    if not surfaces.planes or g == 0.0:
        return NO_PLANE
    facing = surfaces.normals @ (-np.asarray(gravity, dtype=float) / g)
    facing = np.where([extent is None for extent in surfaces.extents], facing, -np.inf)
    best = int(np.argmax(facing))
    return best if facing[best] >= ROLL_MAX_TILT_COS else NO_PLANE


def _contact_gaps(
    kinds: np.ndarray, planes: np.ndarray, gap: np.ndarray, d_gap: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(state index, A (n,1,6), b (n,1)) of the whitened contact-gap rows of the bounce intervals
    whose path misses their plane (a bounce factor reflects the velocity there all the same);
    ``gap`` (K−1,) and ``d_gap`` (K−1, 6) are each interval's (``factors.bounce.contact_gap``)."""
    keys = np.flatnonzero((kinds == BOUNCE) & (gap != 0.0))
    keys = keys[np.argsort(planes[keys], kind="stable")]  # plane by plane: the rows' order in the sums
    return keys, d_gap[keys, None, :] / CONTACT_SIGMA, -gap[keys, None] / CONTACT_SIGMA


MIN_BOUNCE_SPEED = 0.5
"""Normal approach speed (m/s) below which a contact is not a bounce but rolling/sliding."""
SPEED_SIGMA = 5.0
"""σ (m/s) of the one-sided bound on the speed."""
VOLUME_SIGMA = 0.01
"""σ (m) of the one-sided bound that keeps the ball's centre inside the planes."""
MIN_RANGE = 0.3
"""Nearest z-depth (m) a tracked ball can have in front of the camera."""


def _volume_bounds(
    problem: SegmentProblem, states: np.ndarray, box_weight: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Hinge terms for states outside the playing volume or behind/at the camera.

    Without depth the range along each ray is only weakly observed, and a track can slide
    through a wall or collapse onto the camera centre (where every pixel residual vanishes).
    The ball is physically inside the court: each violated plane (or the minimum range) adds
    a one-row residual ``distance/σ`` — zero, and absent, wherever the state is feasible.
    A surface with edges (a table) only bounds the states above or below it.

    A detected box never shows the ball much smaller than it is (blur only enlarges it): the
    ball cannot be nearer than its box allows, which rules out the range collapsing onto the
    camera.  And no hand-hit ball is faster than max_speed: a hinge on |v| (a free velocity
    across a hit interval could otherwise take any value the pixels allow).
    """
    # The camera's optical axis as a plane: z_cam ≥ MIN_RANGE, for a state with a detection (a
    # ball out of view may pass beside or behind a camera standing inside the court).
    axis = problem.rig.rotation[:, 2]
    near_offset = float(axis @ problem.rig.translation)
    normals = np.vstack([problem.surfaces.normals, axis])
    plane_rows, extents, has_extent = problem.surfaces.contact_arrays
    offsets = np.append(plane_rows[:, 3], near_offset + MIN_RANGE)
    distance = states[:, :3] @ normals.T - offsets  # (K, planes + 1)
    seen = np.zeros(states.shape[0], dtype=bool)
    seen[problem.meas_state] = True
    K = states.shape[0]
    no_bound = problem.min_range is None
    return compiled_linearise.volume_rows(
        states,
        distance,
        normals,
        offsets,
        extents,
        has_extent,
        seen,
        states[:, :3] @ axis - near_offset,
        np.full(K, np.nan) if no_bound else problem.min_range,
        np.ones(K) if box_weight is None else box_weight,
        problem.options.max_speed,
        VOLUME_SIGMA,
        SPEED_SIGMA,
    )


def _surface_prior(problem: SegmentProblem) -> tuple[np.ndarray, np.ndarray]:
    mean = np.column_stack([problem.surfaces.restitution, problem.surfaces.friction])
    sigma = np.array([problem.options.restitution_sigma, problem.options.friction_sigma])
    return mean, sigma


def _drag_prior(problem: SegmentProblem) -> tuple[float, float]:
    k0 = problem.model.drag
    return k0, max(0.5 * k0, 1e-4)


def _prior_cost(
    problem: SegmentProblem,
    states: np.ndarray,
    surface: np.ndarray,
    drag: float,
    planes: np.ndarray,
    kinds: np.ndarray,
) -> float:
    cost = 0.0
    used = np.unique(planes[kinds == BOUNCE])
    if used.size:
        mean, sigma = _surface_prior(problem)
        cost += float(np.sum(((surface[used] - mean[used]) / sigma) ** 2))
    if problem.options.estimate_drag:
        k0, k_sigma = _drag_prior(problem)
        cost += ((drag - k0) / k_sigma) ** 2
    if problem.first_state_prior is not None:
        mean, cov = problem.first_state_prior
        d = states[0] - mean
        cost += float(d @ np.linalg.solve(cov, d))
    return cost


# ---------------------------------------------------------------------------------------------
# GTSAM linear system
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Layout:
    """Columns of the shared variables: two per bounced plane, the drag, three per lift piece."""

    surface_col: dict[int, int]
    drag_col: int | None
    lift_col: int
    pieces: int
    size: int


def _layout(problem: SegmentProblem, lin: _Linearised, planes: np.ndarray, kinds: np.ndarray) -> _Layout:
    used_planes = [int(p) for p in np.unique(planes[kinds == BOUNCE])]
    surface_col = {p: 2 * i for i, p in enumerate(used_planes)}
    drag_col = 2 * len(used_planes) if problem.options.estimate_drag else None
    lift_col = 2 * len(used_planes) + (drag_col is not None)
    pieces = int(lin.pair_piece.max()) + 1 if lin.pair_piece.size else 0
    return _Layout(surface_col, drag_col, lift_col, pieces, lift_col + 3 * pieces)


def _pair_extra_rows(lin: _Linearised, layout: _Layout, *, with_lift: bool = True) -> np.ndarray:
    """(K−1, 6, E) every pair factor's columns on the shared variables; without the lifts, only
    the first ``layout.lift_col`` columns (the surfaces and the drag)."""
    A_extra = np.zeros((lin.pair_b.shape[0], 6, layout.size if with_lift else layout.lift_col))
    for plane, col in layout.surface_col.items():
        rows = np.flatnonzero(lin.pair_surface == plane)
        A_extra[rows, :, col : col + 2] = lin.pair_A_surface[rows]
    if layout.drag_col is not None:
        A_extra[:, :, layout.drag_col] = lin.pair_A_drag
    if not with_lift:
        return A_extra
    lifted = np.flatnonzero(lin.pair_piece >= 0)
    first_column = layout.lift_col + 3 * lin.pair_piece[lifted]
    for offset in range(3):
        A_extra[lifted, :, first_column + offset] = lin.pair_A_lift[lifted, :, offset]
    return A_extra


def _extra_priors(
    problem: SegmentProblem,
    lin: _Linearised,
    layout: _Layout,
    surface: np.ndarray,
    drag: float,
    lift: np.ndarray,
) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(columns, A, b) of the whitened priors on the shared variables."""
    priors = []
    if layout.surface_col:
        mean, sigma = _surface_prior(problem)
        for p, col in layout.surface_col.items():
            priors.append((np.array([col, col + 1]), np.diag(1.0 / sigma), -(surface[p] - mean[p]) / sigma))
    if layout.drag_col is not None:
        k0, k_sigma = _drag_prior(problem)
        priors.append(
            (np.array([layout.drag_col]), np.array([[1.0 / k_sigma]]), np.array([-(drag - k0) / k_sigma]))
        )
    if layout.pieces:
        sigma = problem.lift_sigma
        for piece, value in enumerate(piece_lifts(lin.pair_piece, lift)):
            columns = layout.lift_col + 3 * piece + np.arange(3)
            priors.append((columns, np.eye(3) / sigma, -value / sigma))
    return priors


def _gaussian_graph(
    problem: SegmentProblem,
    lin: _Linearised,
    states: np.ndarray,
    surface: np.ndarray,
    drag: float,
    lift: np.ndarray,
    planes: np.ndarray,
    kinds: np.ndarray,
    damping: float,
) -> tuple[gtsam.GaussianFactorGraph, _Layout, int | None]:
    """The whitened factors as a ``gtsam.GaussianFactorGraph``.

    States are keys 0…K−1; the shared variables (``_Layout``) form one vector variable under
    key K, so every factor has at most three keys.  Returns the graph, the layout of the shared
    vector and its key (None when there are no shared variables).
    """
    K = states.shape[0]
    graph = gtsam.GaussianFactorGraph()
    unit = {dim: gtsam.noiseModel.Unit.Create(dim) for dim in range(1, 7)}
    layout = _layout(problem, lin, planes, kinds)
    n_extra = layout.size
    extra_key = K if n_extra else None

    for key, A, b, rows in zip(lin.unary_keys, lin.unary_A, lin.unary_b, lin.unary_rows, strict=True):
        graph.add(gtsam.JacobianFactor(int(key), A[:rows], b[:rows], unit[int(rows)]))
    for key, A, b in zip(lin.bound_keys, lin.bound_A, lin.bound_b, strict=True):
        graph.add(gtsam.JacobianFactor(int(key), A, b, unit[1]))
    A_extra_all = _pair_extra_rows(lin, layout) if n_extra else None
    for i in range(K - 1):
        rows = int(lin.pair_rows[i])
        A_i, A_j, b = lin.pair_A_i[i, :rows], lin.pair_A_j[i, :rows], lin.pair_b[i, :rows]
        if A_extra_all is not None and np.any(A_extra_all[i, :rows] != 0.0):
            graph.add(
                gtsam.JacobianFactor(i, A_i, i + 1, A_j, extra_key, A_extra_all[i, :rows], b, unit[rows])
            )
        else:
            graph.add(gtsam.JacobianFactor(i, A_i, i + 1, A_j, b, unit[rows]))
    for columns, A_prior, b_prior in _extra_priors(problem, lin, layout, surface, drag, lift):
        A = np.zeros((A_prior.shape[0], n_extra))
        A[:, columns] = A_prior
        graph.add(gtsam.JacobianFactor(extra_key, A, b_prior, gtsam.noiseModel.Unit.Create(A.shape[0])))
    if problem.first_state_prior is not None:
        mean, cov = problem.first_state_prior
        Wp = _whiten_cholesky(cov[None])[0]
        graph.add(gtsam.JacobianFactor(0, Wp, -Wp @ (states[0] - mean), unit[6]))
    if damping > 0:
        root = np.sqrt(damping)
        for key in range(K):
            graph.add(gtsam.JacobianFactor(key, root * np.eye(6), np.zeros(6), unit[6]))
        if extra_key is not None:
            graph.add(
                gtsam.JacobianFactor(
                    extra_key,
                    root * np.eye(n_extra),
                    np.zeros(n_extra),
                    gtsam.noiseModel.Unit.Create(n_extra),
                )
            )
    return graph, layout, extra_key


def _normal_equations(
    problem: SegmentProblem,
    lin: _Linearised,
    states: np.ndarray,
    surface: np.ndarray,
    drag: float,
    lift: np.ndarray,
    planes: np.ndarray,
    kinds: np.ndarray,
    damping: float,
) -> tuple[banded.NormalEquations, _Layout]:
    """The same whitened factors as ``_gaussian_graph``, summed into banded normal equations."""
    K = states.shape[0]
    layout = _layout(problem, lin, planes, kinds)
    unary = [
        (lin.unary_keys, lin.unary_A, lin.unary_b),  # unused depth rows are zero
        (lin.bound_keys, lin.bound_A, lin.bound_b),
    ]
    if problem.first_state_prior is not None:
        mean, cov = problem.first_state_prior
        Wp = _whiten_cholesky(cov[None])[0]
        unary.append((np.array([0]), Wp[None], (-Wp @ (states[0] - mean))[None]))
    pairs = (lin.pair_i, lin.pair_A_i, lin.pair_A_j, lin.pair_b)  # hit rows 3..5 are zero
    pair_extra = []
    if layout.size:
        # One block of shared columns per pair factor, so that the cross terms of its shared
        # variables (a bounce's surface and the drag, a piece's lift and the drag) land in the
        # corner too; a piece's factors only touch its own lift columns.
        # The pieces' blocks are built on their own rows, not cut from a (K−1, 6, E) array.
        A_base = _pair_extra_rows(lin, layout, with_lift=False)
        outside = np.flatnonzero((lin.pair_piece < 0) & np.any(A_base != 0.0, axis=(1, 2)))
        pair_extra.append((outside, np.arange(layout.lift_col), A_base[outside]))
        for piece in range(layout.pieces):
            rows = np.flatnonzero(lin.pair_piece == piece)
            columns = layout.lift_col + 3 * piece + np.arange(3)
            A_piece = lin.pair_A_lift[rows]
            if layout.drag_col is not None:
                columns = np.concatenate([[layout.drag_col], columns])
                A_piece = np.concatenate([lin.pair_A_drag[rows][:, :, None], A_piece], axis=2)
            pair_extra.append((rows, columns, A_piece))
    extra_priors = _extra_priors(problem, lin, layout, surface, drag, lift)
    eq = banded.assemble(K, layout.size, unary, pairs, pair_extra, extra_priors, damping=max(damping, 0.0))
    return eq, layout


@dataclass(frozen=True)
class _Step:
    states: np.ndarray  # (K, 6)
    surface: dict[int, np.ndarray]  # plane → [Δe, Δμ]
    drag: float
    lift: np.ndarray  # (pieces, 3)


def _split_extra(layout: _Layout, extra_step: np.ndarray) -> tuple[dict[int, np.ndarray], float, np.ndarray]:
    surface_step = {plane: extra_step[col : col + 2] for plane, col in layout.surface_col.items()}
    drag_step = float(extra_step[layout.drag_col]) if layout.drag_col is not None else 0.0
    lift_step = extra_step[layout.lift_col : layout.size].reshape(layout.pieces, 3)
    return surface_step, drag_step, lift_step


def _solve_step(
    problem: SegmentProblem,
    lin: _Linearised,
    states: np.ndarray,
    surface: np.ndarray,
    drag: float,
    lift: np.ndarray,
    planes: np.ndarray,
    kinds: np.ndarray,
    damping: float,
) -> _Step:
    """One (damped) Gauss–Newton step of the states and the shared variables."""
    K = states.shape[0]
    if problem.options.linear_solver == "gtsam":
        graph, layout, extra_key = _gaussian_graph(
            problem, lin, states, surface, drag, lift, planes, kinds, damping
        )
        delta = graph.optimize(_chain_ordering(K, int(extra_key is not None)))
        step = np.array([delta.at(k) for k in range(K)])
        extra_step = delta.at(extra_key) if extra_key is not None else np.zeros(0)
        return _Step(step, *_split_extra(layout, extra_step))
    if lin.normal_equations is None:
        lin.normal_equations = _normal_equations(
            problem, lin, states, surface, drag, lift, planes, kinds, 0.0
        )
    undamped, layout = lin.normal_equations
    eq = banded.with_damping(undamped, damping)
    try:
        step, extra_step, _ = banded.solve(eq)
    except np.linalg.LinAlgError as error:
        raise RuntimeError("indeterminate linear system") from error
    return _Step(step, *_split_extra(layout, extra_step))


def _chain_ordering(K: int, extra: int) -> gtsam.Ordering:
    """States in time order, then the few shared variables: fill-in stays O(K)."""
    ordering = gtsam.Ordering()
    for key in range(K + extra):
        ordering.push_back(key)
    return ordering


# ---------------------------------------------------------------------------------------------
# Bounce scheduling and the solver loop
# ---------------------------------------------------------------------------------------------


def _mean_information(lin: _Linearised, K: int) -> float:
    """The mean diagonal entry of JᵀJ over the state variables: the scale LM damping is relative to."""
    total = sum(float(np.sum(blocks**2)) for blocks in (lin.unary_A, lin.pair_A_i, lin.pair_A_j, lin.bound_A))
    return max(total / (6.0 * K), 1e-12)


def _drop_quick_returns(planes: np.ndarray, kinds: np.ndarray, model: BallisticModel, t: np.ndarray) -> None:
    """Remove contacts that return to the plane just bounced off sooner than physics allows.

    Leaving the floor at the least bounce speed v, the ball needs 2·v/g to come back; a wall or
    the ceiling needs another contact or a racquet hit in between, which may not be in the
    schedule yet, so the same bound serves for every plane.  A quicker return is a kept contact
    that has moved, or the solver absorbing misfit with a free velocity kick.
    """
    return_time = 2.0 * MIN_BOUNCE_SPEED / max(float(np.linalg.norm(model.gravity)), 1e-9)
    compiled_schedule.drop_quick_returns(planes, kinds, np.asarray(t, dtype=np.float64), return_time, HIT)


def schedule_bounces(
    model: BallisticModel,
    surfaces: Surfaces,
    states: np.ndarray,
    t: np.ndarray,
    kinds: np.ndarray,
    previous_planes: np.ndarray | None = None,
    keep_previous: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """Decide which intervals hold a bounce on which plane (hit intervals stay hits).

    An interval bounces when the ballistic path from its start state meets a plane.  A bounce
    decided before (``previous_planes``) is *kept* while the ball stays near that plane — it may
    move to the neighbouring interval where the contact now falls — because while the solver
    converges, dropping a bounce lets the track slide into a bounce-free local minimum that
    trades the contact for a wrong depth.
    """
    dt = np.diff(t)
    new_kinds = np.where(np.isin(kinds, FIXED_KINDS), kinds, MOTION)
    planes = np.full(dt.shape, NO_PLANE)
    if not surfaces.planes or dt.size == 0:
        return new_kinds, planes
    # A grazing contact is rolling or sliding, which the volume bound handles; as a bounce it
    # would let a track hug a wall with a free velocity kick every frame.
    planes = compiled_schedule.earliest_contacts(
        np.array(model._constants),
        model.max_step,
        states,
        dt,
        new_kinds == MOTION,
        *surfaces.contact_arrays,
        float(np.linalg.norm(model.gravity)),
        MIN_BOUNCE_SPEED,
    )
    if previous_planes is not None:
        for interval in np.flatnonzero(previous_planes != NO_PLANE):
            plane_index = int(previous_planes[interval])
            window = slice(max(0, interval - 1), min(dt.size, interval + 2))
            if np.any(planes[window] == plane_index) or kinds[interval] in FIXED_KINDS:
                continue  # the contact moved to a neighbour, or a hit (or a roll) replaced it
            plane = surfaces.planes[plane_index]
            distance = states[interval : interval + 2, :3] @ plane.normal - plane.offset
            speed = float(np.linalg.norm(states[interval, 3:]))
            approach = -float(states[interval, 3:] @ plane.normal)
            near = (
                np.min(np.abs(distance)) < 0.3 + speed * dt[interval]
                and approach >= MIN_BOUNCE_SPEED
                and bool(np.any(plane.over(states[interval : interval + 2, :3])))
            )
            if near or keep_previous:
                planes[interval] = plane_index
    _drop_quick_returns(planes, new_kinds, model, t)
    new_kinds[planes != NO_PLANE] = BOUNCE
    return new_kinds, planes


def solve_segment(
    problem: SegmentProblem,
    initial_states: np.ndarray,
    kinds: np.ndarray | None = None,
    *,
    initial_planes: np.ndarray | None = None,
    reschedule: bool = True,
    keep_initial_planes: bool = False,
    with_covariance: bool = True,
) -> SegmentSolution:
    """Levenberg–Marquardt on the segment graph, re-deciding bounce intervals while it converges."""
    options = problem.options
    states = np.array(initial_states, dtype=float, copy=True)
    K = states.shape[0]
    base_kinds = np.full(K - 1, MOTION) if kinds is None else np.array(kinds, copy=True)
    surface = np.column_stack([problem.surfaces.restitution, problem.surfaces.friction]).reshape(-1, 2)
    surface = surface.astype(float, copy=True)
    drag = float(problem.model.drag)
    lift = np.zeros((K - 1, 3))
    if reschedule:
        kinds_now, planes = schedule_bounces(
            problem.model,
            problem.surfaces,
            states,
            problem.t,
            base_kinds,
            initial_planes,
            keep_initial_planes,
        )
    else:
        kinds_now = base_kinds
        planes = np.full(K - 1, NO_PLANE) if initial_planes is None else np.array(initial_planes, copy=True)
    lin = linearise(problem, states, kinds_now, planes, surface, drag, lift)
    if reschedule and initial_planes is not None and not np.array_equal(planes, initial_planes):
        # States solved under a schedule may sit where the rule would no longer place a contact
        # (the rule reads the path from each state; the solve froze it after a few iterations):
        # start from whichever schedule explains them better.
        fixed = np.isin(base_kinds, FIXED_KINDS)
        given_planes = np.where(fixed, NO_PLANE, initial_planes)
        given_kinds = np.where(fixed, base_kinds, np.where(given_planes != NO_PLANE, BOUNCE, MOTION))
        given = linearise(problem, states, given_kinds, given_planes, surface, drag, lift)
        if given.cost < lin.cost:
            kinds_now, planes, lin = given_kinds, given_planes, given
    damping = INITIAL_DAMPING * _mean_information(lin, K)
    converged = False
    iteration = 0
    rejections = 0
    # Schedule changes are accepted even when they raise the cost (to leave a wrong contact), so
    # the iterate kept at the end is the cheapest one seen, not merely the last.
    best = (states, surface, drag, lift, kinds_now, planes, lin)
    for iteration in range(1, options.max_iterations + 1):
        try:
            step = _solve_step(problem, lin, states, surface, drag, lift, planes, kinds_now, damping)
        except RuntimeError:
            # GTSAM's IndeterminateSystemException: too little damping for a poorly observed
            # state (a pixel-only start); more damping is the standard LM answer.
            damping *= 100.0
            if damping > 1e8:
                break
            continue
        # A linearisation far from its validity (a contact switching, a pixel-only range): a
        # Gauss–Newton step of tens of metres lands in another basin.  Shorten it (a re-solve
        # with more damping costs little next to a linearisation).
        while step.states.size and np.max(np.abs(step.states[:, :3])) > MAX_POSITION_STEP and damping < 1e8:
            damping *= 10.0
            try:
                step = _solve_step(problem, lin, states, surface, drag, lift, planes, kinds_now, damping)
            except RuntimeError:
                break
        new_states = states + step.states
        new_surface = surface.copy()
        for plane, plane_step in step.surface.items():
            new_surface[plane] += plane_step
        new_surface[:, 0] = np.clip(new_surface[:, 0], 0.05, 1.0)
        new_surface[:, 1] = np.clip(new_surface[:, 1], 0.0, 0.95)
        new_drag = max(drag + step.drag, 0.0)
        new_lift = lift.copy()
        inside = lin.pair_piece >= 0
        new_lift[inside] += step.lift[lin.pair_piece[inside]]
        new_kinds, new_planes = kinds_now, planes
        if reschedule and iteration <= 6:
            new_kinds, new_planes = schedule_bounces(
                problem.model,
                problem.surfaces,
                new_states,
                problem.t,
                base_kinds,
                planes,
                keep_initial_planes,
            )
        new_lin = linearise(problem, new_states, new_kinds, new_planes, new_surface, new_drag, new_lift)
        schedule_changed = not (np.array_equal(new_kinds, kinds_now) and np.array_equal(new_planes, planes))
        if schedule_changed and new_lin.cost > SCHEDULE_COST_GROWTH * lin.cost:
            # The new schedule does not fit this step yet: take the step under the old one.
            new_kinds, new_planes, schedule_changed = kinds_now, planes, False
            new_lin = linearise(problem, new_states, new_kinds, new_planes, new_surface, new_drag, new_lift)
        if _TRACE:
            print(
                f"it {iteration} K {K} cost {lin.cost:.4f} -> {new_lin.cost:.4f} damping {damping:.1e} "
                f"changed {schedule_changed} step {np.max(np.abs(step.states)):.2e}"
            )
        # A changed bounce schedule changes the cost function itself, so a higher cost may still
        # be progress (the fallback above has already refused a multiple of it).
        if new_lin.cost <= lin.cost or schedule_changed:
            relative = (lin.cost - new_lin.cost) / max(lin.cost, 1e-12)
            step_size = float(np.max(np.abs(step.states))) if step.states.size else 0.0
            states, surface, drag, kinds_now, planes, lin = (
                new_states,
                new_surface,
                new_drag,
                new_kinds,
                new_planes,
                new_lin,
            )
            lift = _piecewise(new_lin.pair_piece, new_lift)
            damping = max(damping / 10.0, 1e-6)
            rejections = 0
            if lin.cost < best[-1].cost:
                best = (states, surface, drag, lift, kinds_now, planes, lin)
            if not schedule_changed and (relative < options.convergence_tolerance or step_size < 1e-7):
                converged = True
                break
        else:
            # A rejected step whose cost change is at round-off level: we are at the minimum.
            if (new_lin.cost - lin.cost) / max(lin.cost, 1e-12) < options.convergence_tolerance:
                converged = True
                break
            rejections += 1
            if rejections >= MAX_REJECTIONS:
                # The cost is not smooth here (a contact or a volume bound switching): the last
                # accepted point is as good as the local model can tell.
                break
            damping *= 10.0
            if damping > 1e8:
                break
    if best[-1].cost < lin.cost:
        states, surface, drag, lift, kinds_now, planes, lin = best
        converged = False
    solution = SegmentSolution(
        states=states,
        kinds=kinds_now,
        planes=planes,
        surface=surface,
        drag=drag,
        chi2=lin.cost,
        lift=lift,
        iterations=iteration,
        converged=converged,
        motion_chi2=lin.interval_chi2,
    )
    if with_covariance:
        _attach_covariances(problem, solution, lin)
    return solution


def window_problem(
    problem: SegmentProblem, a: int, b: int, max_iterations: int | None = None
) -> SegmentProblem | None:
    """The part of ``problem`` over states a..b (its first state free), or None with fewer than
    4 measurements there; ``max_iterations`` caps its LM iterations."""
    keep = (problem.meas_state >= a) & (problem.meas_state <= b)
    if np.sum(keep) < 4:
        return None
    options = problem.options
    if max_iterations is not None:
        options = replace(options, max_iterations=max_iterations)
    return replace(
        problem,
        options=options,
        t=problem.t[a : b + 1],
        meas_state=problem.meas_state[keep] - a,
        meas_uvd=problem.meas_uvd[keep],
        meas_sigma=problem.meas_sigma[keep],
        meas_has_depth=problem.meas_has_depth[keep],
        first_state_prior=None,
        min_range=None if problem.min_range is None else problem.min_range[a : b + 1],
    )


def _attach_covariances(problem: SegmentProblem, solution: SegmentSolution, lin: _Linearised) -> None:
    K = solution.states.shape[0]
    # A regulariser of σ = 1 km (position) / 1 km/s (velocity) on every variable: it changes no
    # covariance that the data determine, but keeps a velocity that nothing observes (a state
    # between a hit and the track's end) finite instead of aborting the elimination.
    for regulariser in (1e-6, 1e-4, 1e-2, 1.0):
        try:
            if problem.options.linear_solver == "gtsam":
                graph, layout, extra_key = _gaussian_graph(
                    problem,
                    lin,
                    solution.states,
                    solution.surface,
                    solution.drag,
                    solution.lift,
                    solution.planes,
                    solution.kinds,
                    regulariser,
                )
                bayes_tree = graph.eliminateMultifrontal(_chain_ordering(K, int(extra_key is not None)))
                covariances = np.array([bayes_tree.marginalCovariance(key) for key in range(K)])
                extra_cov = bayes_tree.marginalCovariance(extra_key) if extra_key is not None else None
            else:
                eq, layout = _normal_equations(
                    problem,
                    lin,
                    solution.states,
                    solution.surface,
                    solution.drag,
                    solution.lift,
                    solution.planes,
                    solution.kinds,
                    regulariser,
                )
                covariances, extra_cov = banded.marginal_covariances(eq)
            surface_cov = {
                plane: extra_cov[col : col + 2, col : col + 2] for plane, col in layout.surface_col.items()
            }
            break
        except (RuntimeError, np.linalg.LinAlgError):
            # Nearly unobservable state (GTSAM's IndeterminateSystemException): regularise more.
            continue
    else:
        raise RuntimeError("the track's information matrix is singular even with regularisation")
    shared = 0 if extra_cov is None else int(extra_cov.shape[0])
    if problem.options.scale_covariance and problem.robust_scale is None:
        # IRLS weights are not noise levels: a robust solve keeps the factor at 1.
        solution.variance_factor = variance_factor(lin, K, shared)
    solution.covariances = covariances
    surface_covariance = np.full((solution.surface.shape[0], 2, 2), np.nan)
    for plane, cov in surface_cov.items():
        surface_covariance[plane] = cov
    solution.surface_covariance = surface_covariance


VARIANCE_FACTOR_PRIOR_DOF = 30.0
"""Degrees of freedom the configured noise levels are worth in :func:`variance_factor`."""
VARIANCE_FACTOR_RANGE = (0.1, 10.0)


def variance_factor(lin: _Linearised, states: int, shared: int) -> float:
    """A posteriori variance factor of a Gaussian solve: χ² over its redundancy.

    Least squares gives the estimate's covariance as σ₀²·H⁻¹ with σ₀² = Ω/(n − u) when the noise
    levels are known only up to a common factor (Ω the whitened cost at the solution, n rows,
    u = 6·K + shared unknowns); the estimate itself does not depend on that factor.  Short
    tracks estimate it poorly, so it is shrunk towards 1 as if the configured σ were
    ``VARIANCE_FACTOR_PRIOR_DOF`` earlier degrees of freedom (the conjugate inverse-gamma
    prior's posterior mean).  A camera noisier than configured widens the covariances, a
    cleaner one narrows them.
    """
    rows = float(np.sum(lin.unary_rows) + np.sum(lin.pair_rows) + lin.bound_b.size)
    redundancy = max(rows - 6.0 * states - shared, 0.0)
    factor = (lin.cost + VARIANCE_FACTOR_PRIOR_DOF) / (redundancy + VARIANCE_FACTOR_PRIOR_DOF)
    return float(np.clip(factor, *VARIANCE_FACTOR_RANGE))
