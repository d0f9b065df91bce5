"""Contact hypotheses: where a pixel-only track could have touched a known plane.

Without depth, a track's range along the pixel rays is pinned only by gravity's curvature,
which over a fraction of a second is a few pixels — a white-acceleration process noise absorbs
it, and a track a few metres short of the truth (or a slow one close to the camera) explains
the pixels about as well.  A bounce does not have that freedom: at the contact the ball's
centre lies on the plane moved in by the radius, so the ray through the detection there meets
it at one 3D point.  Anchored at that point, the flight on either side has only its velocity
free, and with the bounce law ``v⁺ = M v⁻`` (restitution across the normal, friction along it)
the pixels before and after the contact fix it by a linear least-squares fit: a projected
point ``p`` satisfies ``c·(p − t_cam) = 0`` for the two rows ``c`` of the detection's
ray-constraint, and ``p(τ) = p_c + M v τ + ½gτ²`` is linear in ``v``.

Each measured frame is tried against each plane its ray reaches; a hypothesis is kept where the
ball approaches the plane and the fit explains the pixels around it (χ² per degree of
freedom).  The smoother turns the best few into starts (``contact_start`` in ``batch``) and
lets the full graph decide.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from factors.measurement import PinholeRig
from fmograph.smoother.filter import Surfaces

CONTACT_HALF_WINDOW = 8
"""Measurements on each side of a contact that the anchored fit uses (at most)."""
CONTACT_MAX_CHI2_PER_DOF = 4.0
"""A hypothesis whose anchored fit explains its pixels worse than this is not a contact."""
CONTACT_SHORT_HALF_WINDOW = 4
"""…and where the CONTACT_HALF_WINDOW fit fails that, a fit on this many measurements each side
stands in: a rally's contacts come in quick succession (the front wall and then a side wall five
frames later, a bounce and then the racquet), and a window that reaches the next contact fits
no single bounce (rendered rally 1: its front-wall bounce after a depthless hit fitted at 26.6
per degree of freedom, the track 2.4 m short and bouncing on the side wall instead).  Only as a
fallback: preferring whichever fits better changed contacts the long window places well, and
moved 4 of 120 noise-model runs, 3 of them worse."""
CONTACT_WINDOW_SECONDS = 0.2
"""…and no further from the contact in time than this: the bounce law holds for one contact."""
MIN_SIDE_MEASUREMENTS = 3
MIN_APPROACH_SPEED = 0.5
"""m/s towards the plane before the contact: a slower one is a graze, not a bounce."""
MAX_CONTACT_RANGE = 40.0
OUTSIDE_COURT_TOLERANCE = 0.1
"""m a contact may lie beyond another plane (pixel noise at a corner); further out, under the
floor or through a side wall, the ball cannot touch the plane there."""
MIN_CONTACT_RANGE = 0.3
REWEIGHT_ITERATIONS = 3


@dataclass(frozen=True)
class ContactHypothesis:
    """The ball touching ``plane`` at ``time``, at ``position``, between state ``state`` (at or
    before the contact) and the next."""

    state: int
    time: float
    plane: int
    position: np.ndarray
    velocity_in: np.ndarray
    velocity_out: np.ndarray
    chi2_per_dof: float
    short_window: bool = False
    """Fitted on CONTACT_SHORT_HALF_WINDOW measurements each side (the long window failed)."""

    def rank(self) -> tuple[bool, bool, float]:
        """Sort key, best first: the plausible before the rest, long windows before short ones
        (a short window fits more readily, and a spurious one must not crowd out a long one)."""
        return (self.chi2_per_dof > CONTACT_MAX_CHI2_PER_DOF, self.short_window, self.chi2_per_dof)


def bounce_matrix(normal: np.ndarray, restitution: float, friction: float) -> np.ndarray:
    """``M`` with ``v⁺ = M v⁻``: the normal part reversed and scaled by e, the rest by (1 − μ)."""
    n = np.asarray(normal, float)
    across = np.outer(n, n)
    return (1.0 - friction) * (np.eye(3) - across) - restitution * across


def anchored_velocity(
    rig: PinholeRig,
    contact: np.ndarray,
    tau: np.ndarray,
    uv: np.ndarray,
    pixel_sigma: np.ndarray,
    gravity: np.ndarray,
    after: np.ndarray,
    bounce: np.ndarray,
    drag: float = 0.0,
) -> tuple[np.ndarray, float]:
    """(incoming velocity, pixel χ²) of the flight through ``contact`` at τ = 0 that best explains
    the pixels ``uv`` at times ``tau`` (``after``: measured after the contact, where the velocity
    is ``bounce @ v``); see :func:`anchored_fits`."""
    velocity, chi2 = anchored_fits(
        rig,
        contact[None],
        tau[None],
        uv[None],
        pixel_sigma[None],
        np.ones((1, tau.size), bool),
        after[None],
        bounce,
        gravity,
        drag,
    )
    return velocity[0], float(chi2[0])


def anchored_fits(
    rig: PinholeRig,
    contact: np.ndarray,
    tau: np.ndarray,
    uv: np.ndarray,
    pixel_sigma: np.ndarray,
    valid: np.ndarray,
    after: np.ndarray,
    bounce: np.ndarray,
    gravity: np.ndarray,
    drag: float,
) -> tuple[np.ndarray, np.ndarray]:
    """Many anchored fits at once: contacts (C, 3), their measurements padded to W columns (tau,
    pixel σ, ``valid``, ``after``: (C, W); uv (C, W, 2)), one bounce matrix (3, 3) → incoming
    velocities (C, 3) and pixel χ² (C,).

    The ray-constraint rows are weighted by f/(σ·Z) with Z from the previous fit, so the fit
    minimises (nearly) the pixel error; the quadratic drag −k|v|v enters as a constant
    acceleration per side at the previous fit's velocity (a fast ball loses a tenth of its speed
    in a tenth of a second).  χ² is the pixel error itself, infinite where the flight passes
    behind the camera (or too few measurements fix the velocity)."""
    rotation, origin = np.asarray(rig.rotation), np.asarray(rig.translation)
    count, width = tau.shape
    c_u, c_v = _ray_constraints(rig, uv.reshape(-1, 2))
    c_u, c_v = c_u.reshape(count, width, 3), c_v.reshape(count, width, 3)
    maps = np.where(after[..., None, None], bounce, np.eye(3))  # (C, W, 3, 3)
    design = np.concatenate(
        [np.einsum("cwi,cwij->cwj", c, maps) * tau[..., None] for c in (c_u, c_v)], axis=1
    )  # (C, 2W, 3)
    focal = np.concatenate([np.full(width, rig.fx), np.full(width, rig.fy)])
    sigma = np.where(valid, pixel_sigma, np.inf)
    depth = np.ones((count, width))
    acceleration = np.broadcast_to(np.asarray(gravity, float), (count, width, 3))
    velocity = np.zeros((count, 3))
    camera = np.ones((count, width, 3))
    for _ in range(REWEIGHT_ITERATIONS):
        known = contact[:, None] + 0.5 * acceleration * tau[..., None] ** 2 - origin
        target = -np.concatenate([np.sum(c_u * known, axis=2), np.sum(c_v * known, axis=2)], axis=1)
        weight = focal / (np.concatenate([sigma, sigma], axis=1) * np.concatenate([depth, depth], axis=1))
        weighted = design * weight[..., None]
        normal = np.einsum("cri,crj->cij", weighted, weighted) + 1e-12 * np.eye(3)
        velocity = np.linalg.solve(normal, np.einsum("cri,cr->ci", weighted, target * weight)[..., None])[
            ..., 0
        ]
        side_velocity = np.einsum("cwij,cj->cwi", maps, velocity)
        camera = (side_velocity * tau[..., None] + known) @ rotation
        depth = np.maximum(camera[..., 2], MIN_CONTACT_RANGE)
        acceleration = gravity - drag * np.linalg.norm(side_velocity, axis=2)[..., None] * side_velocity
    with np.errstate(divide="ignore", invalid="ignore"):
        predicted = np.stack(
            [
                rig.fx * camera[..., 0] / camera[..., 2] + rig.cx,
                rig.fy * camera[..., 1] / camera[..., 2] + rig.cy,
            ],
            axis=-1,
        )
        misfit = np.where(valid, np.sum(((predicted - uv) / pixel_sigma[..., None]) ** 2, axis=2), 0.0)
    chi2 = np.sum(misfit, axis=1)
    behind = np.any(valid & (camera[..., 2] < MIN_CONTACT_RANGE), axis=1)
    fixed = np.sum(valid & ~after, axis=1) >= MIN_SIDE_MEASUREMENTS
    fixed &= np.sum(valid & after, axis=1) >= MIN_SIDE_MEASUREMENTS
    return velocity, np.where(behind | ~fixed, np.inf, chi2)


def _in_court(surfaces: Surfaces, points: np.ndarray, touched: int) -> np.ndarray:
    """(n,) whether each point is on the court side of every plane but ``touched`` (beside a
    surface with edges, its level does not bound the court)."""
    inside = np.ones(len(points), bool)
    for index, plane in enumerate(surfaces.planes):
        if index != touched:
            beyond = points @ plane.normal < plane.offset - OUTSIDE_COURT_TOLERANCE
            inside &= ~(beyond & plane.over(points))
    return inside


def _ray_constraints(rig: PinholeRig, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World-frame rows (n, 3) ``c_u``, ``c_v`` with ``c·(p − t_cam) = 0`` when p projects to uv."""
    rotation = np.asarray(rig.rotation)
    a_u = (uv[:, 0] - rig.cx) / rig.fx
    a_v = (uv[:, 1] - rig.cy) / rig.fy
    zeros, ones = np.zeros_like(a_u), np.ones_like(a_u)
    c_u = np.column_stack([ones, zeros, -a_u]) @ rotation.T
    c_v = np.column_stack([zeros, ones, -a_v]) @ rotation.T
    return c_u, c_v


def contact_hypotheses(
    rig: PinholeRig,
    surfaces: Surfaces,
    gravity: np.ndarray,
    t: np.ndarray,
    measured_state: np.ndarray,
    uv: np.ndarray,
    pixel_sigma: np.ndarray,
    drag: float = 0.0,
    unassociated_state: np.ndarray | None = None,
    unassociated_uv: np.ndarray | None = None,
) -> list[ContactHypothesis]:
    """Contacts at each measured state and halfway to the next (``measured_state[i]`` has pixel
    ``uv[i]``, increasing): at each, every plane whose anchored fit explains the pixels around it
    (its ray reaches it, the ball approaches it), or the best-fitting one if none does; sorted
    by :meth:`ContactHypothesis.rank`, best first.  Halfway contacts use the mean of the two
    pixels (a contact falls between frames; at 20 m/s half a frame is 17 cm).

    ``unassociated_state`` / ``unassociated_uv``: detections of the track's frames that it did
    not take, tried as contacts too (their pixel the anchor, the window the measurements around
    them): a filter that mispredicts a bounce gates out the detections next to it."""
    count = measured_state.size
    if count < 2 * MIN_SIDE_MEASUREMENTS + 1 or not surfaces.planes:
        return []
    gravity = np.asarray(gravity, float)
    inner = np.arange(1, count - 1)
    index = np.concatenate([inner, inner[inner + 1 < count - 1]])
    halfway = np.concatenate([np.zeros(inner.size, int), np.ones(index.size - inner.size, int)])
    nxt = index + halfway
    time = 0.5 * (t[measured_state[index]] + t[measured_state[nxt]])
    pixel = 0.5 * (uv[index] + uv[nxt])
    anchor_state = measured_state[index]
    if unassociated_state is not None and unassociated_uv is not None and len(unassociated_state):
        # Between measurements p − 1 and p: the window columns of a halfway contact after p − 1.
        extra_state = np.asarray(unassociated_state, dtype=int)
        before = np.searchsorted(measured_state, extra_state) - 1
        keep = (before >= 0) & (before < count - 1)
        extra_state, before = extra_state[keep], before[keep]
        index = np.concatenate([index, before])
        halfway = np.concatenate([halfway, np.ones(before.size, int)])
        time = np.concatenate([time, t[extra_state]])
        pixel = np.concatenate([pixel, np.asarray(unassociated_uv, dtype=float)[keep]])
        anchor_state = np.concatenate([anchor_state, extra_state])
    # Columns: CONTACT_HALF_WINDOW measurements before the contact, as many after.
    offsets = np.arange(CONTACT_HALF_WINDOW)
    columns = np.concatenate(
        [index[:, None] - CONTACT_HALF_WINDOW + halfway[:, None] + offsets, index[:, None] + 1 + offsets],
        axis=1,
    )
    valid = (columns >= 0) & (columns < count)
    columns = np.clip(columns, 0, count - 1)
    tau = t[measured_state[columns]] - time[:, None]
    valid &= np.abs(tau) <= CONTACT_WINDOW_SECONDS
    after = np.zeros(columns.shape, bool)
    after[:, CONTACT_HALF_WINDOW:] = True
    near = np.abs(np.arange(2 * CONTACT_HALF_WINDOW) - CONTACT_HALF_WINDOW + 0.5) < CONTACT_SHORT_HALF_WINDOW
    origin = np.asarray(rig.translation)
    rays = (
        np.column_stack(
            [(pixel[:, 0] - rig.cx) / rig.fx, (pixel[:, 1] - rig.cy) / rig.fy, np.ones(index.size)]
        )
        @ np.asarray(rig.rotation).T
    )
    found: list[ContactHypothesis] = []
    for plane_index, plane in enumerate(surfaces.planes):
        bounce = bounce_matrix(
            plane.normal, float(surfaces.restitution[plane_index]), float(surfaces.friction[plane_index])
        )
        towards = rays @ plane.normal
        with np.errstate(divide="ignore", invalid="ignore"):
            reach = (plane.offset - float(plane.normal @ origin)) / towards
        # The ray must run into the plane, not away from (or along) it.
        rows = np.flatnonzero((towards < -1e-6) & (reach > MIN_CONTACT_RANGE) & (reach < MAX_CONTACT_RANGE))
        if rows.size == 0:
            continue
        contact = origin + reach[rows, None] * rays[rows]
        # A surface with edges (a table) is touched only inside its extent, and a contact lies on
        # the court side of every other plane.
        inside = plane.covers(contact) & _in_court(surfaces, contact, plane_index)
        rows, contact = rows[inside], contact[inside]
        if rows.size == 0:
            continue
        per_dof, velocity = np.full(rows.size, np.inf), np.zeros((rows.size, 3))
        short = np.zeros(rows.size, bool)
        for window in (valid, valid & near):
            slot = np.flatnonzero(per_dof > CONTACT_MAX_CHI2_PER_DOF)
            refit = rows[slot]
            fitted, chi2 = anchored_fits(
                rig, origin + reach[refit, None] * rays[refit], tau[refit], uv[columns[refit]],
                pixel_sigma[columns[refit]], window[refit], after[refit], bounce, gravity, drag,
            )  # fmt: skip
            dof = 2 * np.sum(window[refit], axis=1) - 3
            fit = np.where(fitted @ plane.normal < -MIN_APPROACH_SPEED, chi2 / np.maximum(dof, 1), np.inf)
            # A short window stands in only where it explains the pixels.
            improved = (fit < per_dof[slot]) & ((window is valid) | (fit <= CONTACT_MAX_CHI2_PER_DOF))
            per_dof[slot[improved]], velocity[slot[improved]] = fit[improved], fitted[improved]
            short[slot[improved]] = window is not valid
        found.extend(
            ContactHypothesis(
                int(anchor_state[c]),
                float(time[c]),
                plane_index,
                contact[j],
                velocity[j],
                bounce @ velocity[j],
                float(per_dof[j]),
                bool(short[j]),
            )
            for j, c in enumerate(rows.tolist())
            if np.isfinite(per_dof[j])
        )
    # At each time the best plane's contact, and every other plane's that explains the pixels too:
    # a pixel ray meets the table and, beyond it, the floor, and a contact on either fits a
    # depthless flight (the far one faster); the whole track decides between them.
    found.sort(key=ContactHypothesis.rank)
    kept, seen = [], set()
    for hypothesis in found:
        if hypothesis.time not in seen or hypothesis.chi2_per_dof <= CONTACT_MAX_CHI2_PER_DOF:
            kept.append(hypothesis)
        seen.add(hypothesis.time)
    return kept
