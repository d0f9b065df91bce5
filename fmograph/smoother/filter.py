"""Extended Kalman filter with the ballistic + bounce model, candidate gating and track management.

It gives the batch smoother a robust first association and initial states, the online
smoother its zero-latency estimate, and the forecasts their propagation step.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from functools import cached_property, lru_cache
from math import exp, isfinite, sqrt

import numpy as np

from factors._batch import single_substep_count
from factors.bounce import ContactPlane, contact_time
from factors.measurement import PinholeRig
from factors.motion import BallisticModel
from fmograph.camera import first_plane_depth
from fmograph.smoother.compiled import bounce as compiled_bounce
from fmograph.smoother.compiled import forecast as compiled_forecast
from fmograph.smoother.gating import NO_BACKGROUND_DEPTH, assign_nearest, candidate_innovations, kalman_step
from fmograph.smoother.options import SmootherOptions
from fmograph.smoother.setup import Measurements

NO_PLANE = -1
# A depth this close (in σ) to the plane behind its pixel may have bled to that plane.
BLEED_SIGMAS = 3.0
# A seed's depth enters the track's graph only when it is this unlikely to be a bleed.
SEED_BLEED_DOUBT = 0.1


@dataclass(frozen=True)
class Surfaces:
    """Contact planes with their restitution and friction (arrays aligned with ``planes``)."""

    planes: tuple[ContactPlane, ...]
    restitution: np.ndarray
    friction: np.ndarray
    names: tuple[str, ...]

    # Cached (the planes are fixed); read-only so that no caller can change them for the others.
    @cached_property
    def normals(self) -> np.ndarray:
        normals = np.array([p.normal for p in self.planes]).reshape(-1, 3)
        normals.setflags(write=False)
        return normals

    @cached_property
    def offsets(self) -> np.ndarray:
        offsets = np.array([p.offset for p in self.planes])
        offsets.setflags(write=False)
        return offsets

    @cached_property
    def extents(self) -> tuple[np.ndarray | None, ...]:
        return tuple(p.extent for p in self.planes)

    @cached_property
    def bounce_geometry(self) -> tuple[tuple[np.ndarray, float, np.ndarray], ...]:
        """Per plane (normal, offset, parts) for ``compiled_bounce.bounce_step`` and the batch's
        ``compiled_linearise.bounce_into`` (``plane_parts``)."""
        return tuple(compiled_bounce.plane_parts(plane) for plane in self.planes)

    @cached_property
    def bounce_parts(self) -> np.ndarray:
        """(planes, 4, 3, 3) the parts of ``bounce_geometry``, stacked."""
        return np.array([parts for _, _, parts in self.bounce_geometry]).reshape(-1, 4, 3, 3)

    @cached_property
    def coefficients(self) -> tuple[np.ndarray, np.ndarray]:
        """(restitution, friction) per plane as float arrays."""
        return np.asarray(self.restitution, dtype=float), np.asarray(self.friction, dtype=float)

    @cached_property
    def contact_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """For ``compiled_bounce.first_contact``: (planes, 4) normal and offset, (planes, 2, 3) extents
        (zeros where none) and (planes,) whether each plane has one."""
        planes = np.array([[*p.normal.tolist(), p.offset] for p in self.planes], dtype=float).reshape(-1, 4)
        extents = np.array(
            [np.zeros((2, 3)) if p.extent is None else p.extent for p in self.planes], dtype=float
        ).reshape(-1, 2, 3)
        has_extent = np.array([p.extent is not None for p in self.planes], dtype=bool)
        return planes, extents, has_extent

    @cached_property
    def _plane_floats(self) -> tuple[tuple[float, float, float, float], ...]:
        """(n_x, n_y, n_z, offset) per plane as floats, for the per-frame reach test."""
        return tuple((*p.normal.tolist(), p.offset) for p in self.planes)


def first_contact(model: BallisticModel, surfaces: Surfaces, x: np.ndarray, dt: float) -> tuple[int, float]:
    """The plane the ball meets first within ``dt`` from state ``x`` (NO_PLANE if none) and when."""
    if not surfaces.planes or dt <= 0:
        return NO_PLANE, float("nan")
    if isfinite(dt):
        # The loop below and contact_time's one-row path, compiled (the same bits): the filter, the
        # online window and its forecast ask every frame, ~10 µs a plane within reach in Python.
        planes, extents, has_extent = surfaces.contact_arrays
        plane, tau = compiled_bounce.first_contact(
            np.array(model._constants),
            model.max_step,
            planes,
            extents,
            has_extent,
            np.array(x, dtype=float, order="C"),
            dt,
            single_substep_count(dt, model.max_step),
        )
        return int(plane), float(tau)
    px, py, pz, vx, vy, vz = x.tolist()
    gx, gy, gz = model.gravity.tolist()
    # A plane farther than the ball can travel in dt (with gravity's help) cannot be reached.
    fall = 0.5 * sqrt(gx * gx + gy * gy + gz * gz) * dt * dt + 1e-3
    best_plane, best_tau = NO_PLANE, np.inf
    for index, (nx, ny, nz, offset) in enumerate(surfaces._plane_floats):
        distance = nx * px + ny * py + nz * pz - offset
        if not distance < abs(nx * vx + ny * vy + nz * vz) * dt + fall:
            continue
        tau = contact_time(model, x, dt, surfaces.planes[index])
        if isfinite(tau) and 0.0 <= tau <= dt and tau < best_tau:
            best_plane, best_tau = index, tau
    return best_plane, best_tau


def plane_contact_time(
    model: BallisticModel, surfaces: Surfaces, plane: int, x: np.ndarray, dt: float
) -> float:
    """``factors.bounce.contact_time`` of one state with ``surfaces.planes[plane]`` within a finite
    dt > 0, compiled (the same bits): NaN where the path meets none of it."""
    planes, extents, has_extent = surfaces.contact_arrays
    return float(
        compiled_bounce.contact_time(
            np.array(model._constants),
            model.max_step,
            np.array(x, dtype=float, order="C"),
            dt,
            single_substep_count(dt, model.max_step),
            planes[plane, :3].copy(),
            float(planes[plane, 3]),
            extents[plane],
            bool(has_extent[plane]),
        )
    )


@lru_cache(maxsize=16)
def bounce_sigmas(options: SmootherOptions) -> np.ndarray:
    """The options' bounce velocity σ (absolute, relative to the speed), restitution σ² and
    friction σ², as the compiled steps take them (read-only)."""
    sigmas = np.array(
        [
            options.bounce_velocity_sigma,
            options.bounce_velocity_sigma_relative,
            options.restitution_sigma**2,
            options.friction_sigma**2,
        ]
    )
    sigmas.setflags(write=False)
    return sigmas


def bounce_noise(x_contact_speed: float, options: SmootherOptions) -> float:
    """Velocity variance added at a bounce (spin, deformation)."""
    sigma = options.bounce_velocity_sigma + options.bounce_velocity_sigma_relative * x_contact_speed
    return sigma**2


def predict(
    model: BallisticModel,
    surfaces: Surfaces,
    x: np.ndarray,
    P: np.ndarray,
    dt: float,
    options: SmootherOptions,
) -> tuple[np.ndarray, np.ndarray, int]:
    """Propagate a state and its covariance by ``dt`` through at most one bounce."""
    if isfinite(dt):
        # The steps below in one compiled call, with the same bits but for the covariance's
        # rounding (every frame for the track and each tentative, ~30 µs in Python floats).
        planes, extents, has_extent = surfaces.contact_arrays
        x_new, P_new, plane = compiled_forecast.predict_step(
            np.array(model._constants),
            model.max_step,
            planes,
            extents,
            has_extent,
            surfaces.bounce_parts,
            surfaces.coefficients[0],
            surfaces.coefficients[1],
            model.Q(dt),
            bounce_sigmas(options),
            np.array(x, dtype=float, order="C"),
            np.array(P, dtype=float, order="C"),
            dt,
            single_substep_count(dt, model.max_step),
        )
        return x_new, P_new, int(plane)
    plane, _ = first_contact(model, surfaces, x, dt)
    if plane == NO_PLANE:
        x_new, F, _ = model.propagate_with_jacobians(x, dt)
        Q = model.Q(dt)
    else:
        x_new, F, Q = bounce_transition(model, surfaces, x, dt, plane, options)
    P_new = F @ P @ F.T + Q
    return x_new, 0.5 * (P_new + P_new.T), plane


def bounce_transition(
    model: BallisticModel,
    surfaces: Surfaces,
    x: np.ndarray,
    dt: float,
    plane: int,
    options: SmootherOptions,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One step of ``dt`` through a bounce on ``plane``: (next state, its Jacobian, the step's
    process noise — the motion's, the bounce's velocity noise and the surface parameters' σ).

    The map and its Jacobians are ``factors.bounce.propagate_bounce_with_jacobians``' for one row,
    bit for bit, compiled (``compiled_bounce.bounce_step``): the filter, the online forecast and
    the online predict take it every few frames, ~60 µs a step in Python floats.
    """
    count = single_substep_count(dt, model.max_step)
    normal, offset, parts = surfaces.bounce_geometry[plane]
    return compiled_bounce.bounce_step(
        np.array(model._constants),
        np.array(x, dtype=float, order="C"),
        dt / count,
        count,
        normal,
        offset,
        parts,
        float(surfaces.restitution[plane]),
        float(surfaces.friction[plane]),
        model.Q(dt),
        bounce_noise(float(np.linalg.norm(x[3:])), options),
        options.restitution_sigma**2,
        options.friction_sigma**2,
    )


@dataclass
class _Hypothesis:
    """A track being followed: its last state and the per-frame history."""

    x: np.ndarray
    P: np.ndarray
    t: float
    frames: list[int] = field(default_factory=list)
    times: list[float] = field(default_factory=list)
    states: list[np.ndarray] = field(default_factory=list)
    covariances: list[np.ndarray] = field(default_factory=list)
    association: list[int] = field(default_factory=list)
    depth_used: list[bool] = field(default_factory=list)
    bounce_plane: list[int] = field(default_factory=list)
    last_hit_time: float = 0.0

    def record(self, frame: int, t: float, measurement: int, depth_used: bool, plane: int) -> None:
        self.frames.append(frame)
        self.times.append(t)
        self.states.append(self.x.copy())
        self.covariances.append(self.P.copy())
        self.association.append(measurement)
        self.depth_used.append(depth_used)
        self.bounce_plane.append(plane)
        if measurement >= 0:
            self.last_hit_time = t

    def hits_in_last(self, frames: int) -> int:
        return sum(1 for m in self.association[-frames:] if m >= 0)

    def confidence_in_last(self, frames: int, conf: np.ndarray) -> float:
        """Mean detector confidence of the measurements taken in the last ``frames`` frames."""
        return mean_confidence(float(conf[m]) for m in self.association[-frames:] if m >= 0)


@dataclass(frozen=True)
class FilteredSegment:
    """One track from the filter: per frame, the filtered state and the associated measurement."""

    frame: np.ndarray
    t: np.ndarray
    state: np.ndarray  # (K, 6)
    covariance: np.ndarray  # (K, 6, 6)
    association: np.ndarray  # (K,) index into Measurements, −1 where none
    depth_used: np.ndarray  # (K,) bool
    bounce_plane: np.ndarray  # (K,) plane index entered in the interval ending at this frame, −1 none
    junctions: tuple[tuple[int, int], ...] = ()
    """Interval ranges [first, last] where two filter tracks were joined: a hit lies in each."""
    bounce_fill: tuple[np.ndarray, np.ndarray] | None = None
    """For joined tracks: (states, bounce_plane) with every gap filled by propagating the earlier
    piece through the bounce model instead — the other explanation of a lost ball (a bounce
    the filter missed rather than a hit)."""


def _ray(rig: PinholeRig, uv: np.ndarray) -> np.ndarray:
    """The camera-frame ray through a pixel, scaled to z-depth 1."""
    return np.array([(uv[0] - rig.cx) / rig.fx, (uv[1] - rig.cy) / rig.fy, 1.0])


def _depth_behind(rig: PinholeRig, surfaces: Surfaces, ray_cam: np.ndarray) -> float:
    """z-depth of the first plane along a camera ray (NO_BACKGROUND_DEPTH where it meets none)."""
    planes = (surfaces.normals, surfaces.offsets, surfaces.extents)
    depth = float(first_plane_depth(ray_cam, rig.rotation, rig.translation, *planes))
    return depth if isfinite(depth) else NO_BACKGROUND_DEPTH


def clear_of_background(rig: PinholeRig, surfaces: Surfaces, meas: Measurements, index: int) -> bool:
    """A measured depth farther than ``BLEED_SIGMAS`` σ in front of the plane behind its pixel:
    not one that may have bled to that plane."""
    depth = float(meas.depth[index])
    if not isfinite(depth):
        return False
    behind = _depth_behind(rig, surfaces, _ray(rig, meas.uv[index]))
    return depth < behind - BLEED_SIGMAS * float(meas.depth_sigma[index])


@dataclass(frozen=True)
class SeedDepth:
    """Where a seed puts the ball along its ray: z-depth of the centre, its σ, and whether the
    detection's depth counts as measured (a bleed is unlikely: under ``SEED_BLEED_DOUBT``)."""

    z: float
    sigma: float
    measured: bool


def seed_depth(
    rig: PinholeRig, surfaces: Surfaces, meas: Measurements, index: int, bleed_rate: float = 0.0
) -> SeedDepth:
    """The seed's depth from one detection.

    Without a depth the centre lies somewhere on the ray between the camera and the first plane
    it meets: a uniform prior on that stretch, expressed as a Gaussian.  With ``bleed_rate`` > 0
    a measured depth is either the ball's (Gaussian, σ of the depth) or, with that prior rate, a
    reading of the plane behind (the ball then anywhere on the stretch): the two-component
    posterior, moment-matched.  A depth near the plane behind thus seeds a broad prior, and the
    true depths that follow are not gated out by a seed that took a bled one (an online track
    cannot revise its start).
    """
    ray_cam = _ray(rig, meas.uv[index])
    z_far = _depth_behind(rig, surfaces, ray_cam)
    z_near = min(0.5, 0.5 * z_far)
    span_mean, span_var = 0.5 * (z_near + z_far), (z_far - z_near) ** 2 / 12.0
    depth = float(meas.depth[index])
    if not isfinite(depth):
        return SeedDepth(span_mean, sqrt(span_var), False)
    z = depth + rig.radius / float(np.linalg.norm(ray_cam))
    sigma = float(meas.depth_sigma[index])
    if bleed_rate <= 0.0:
        return SeedDepth(z, sigma, True)
    bleed = bleed_rate * exp(-0.5 * ((depth - z_far) / sigma) ** 2) / (sqrt(2.0 * np.pi) * sigma)
    ball = (1.0 - bleed_rate) / max(z_far - z_near, 1e-6)
    w = bleed / (bleed + ball)
    mean = (1.0 - w) * z + w * span_mean
    var = (1.0 - w) * sigma**2 + w * span_var + w * (1.0 - w) * (z - span_mean) ** 2
    return SeedDepth(mean, sqrt(var), w < SEED_BLEED_DOUBT)


def initial_hypothesis(
    rig: PinholeRig,
    surfaces: Surfaces,
    meas: Measurements,
    index: int,
    options: SmootherOptions,
    seed: SeedDepth | None = None,
) -> _Hypothesis:
    """A tentative track from one detection: the ray through it at ``seed``
    (:func:`seed_depth`; by default the detection's depth as measured)."""
    ray_cam = _ray(rig, meas.uv[index])
    if seed is None:
        seed = seed_depth(rig, surfaces, meas, index)
    z, z_sigma = seed.z, seed.sigma
    position = rig.rotation @ (ray_cam * z) + rig.translation
    pixel_sigma = float(meas.pixel_sigma[index])
    # d p_cam / d(u, v, z): columns scale the pixel σ and the depth σ into space.
    J = np.array(
        [[z / rig.fx, 0.0, ray_cam[0]], [0.0, z / rig.fy, ray_cam[1]], [0.0, 0.0, 1.0]],
    )
    position_cov_cam = J @ np.diag([pixel_sigma**2, pixel_sigma**2, z_sigma**2]) @ J.T
    P = np.zeros((6, 6))
    P[:3, :3] = rig.rotation @ position_cov_cam @ rig.rotation.T
    P[3:, 3:] = options.initial_speed_sigma**2 * np.eye(3)
    x = np.concatenate([position, np.zeros(3)])
    return _Hypothesis(x=x, P=P, t=float(meas.t[index]))


def _frame_groups(meas: Measurements) -> dict[int, np.ndarray]:
    order = np.argsort(meas.frame, kind="stable")
    frames = meas.frame[order]
    starts = np.flatnonzero(np.r_[True, np.diff(frames) != 0])
    ends = np.r_[starts[1:], frames.size]
    return {int(frames[s]): order[s:e] for s, e in zip(starts, ends, strict=True)}


def mean_confidence(confidences: Iterable[float]) -> float:
    """The mean of a track's detector confidences; 0 without any (it then believes in nothing)."""
    values = list(confidences)
    return sum(values) / len(values) if values else 0.0


TAKEOVER_CONFIDENCE_RATIO = 2.0
"""A confirmed tentative whose recent detections carry this many times the track's mean detector
confidence is the ball and the track is not: the confidence read as the detector's probability
that a box is the ball, twice as likely.  Equal confidences (a detector that reports none) never
trigger it."""


def run_filter(
    meas: Measurements,
    model: BallisticModel,
    rig: PinholeRig,
    surfaces: Surfaces,
    options: SmootherOptions,
    fps: float,
) -> list[FilteredSegment]:
    """Follow the ball through all frames: confirm tracks from candidates, gate, predict, end.

    A track ends after ``max_gap`` seconds without an accepted detection; a new one is then
    confirmed from fresh candidates (``confirm_hits`` in ``confirm_window`` frames).
    """
    if len(meas) == 0:
        return []
    groups = _frame_groups(meas)
    first_frame, last_frame = min(groups), max(groups)
    segments: list[FilteredSegment] = []
    track: _Hypothesis | None = None
    tentatives: list[_Hypothesis] = []
    t_prev: float | None = None
    switch_after = options.confirm_window / fps
    for frame in range(first_frame, last_frame + 1):
        candidates = groups.get(frame, np.zeros(0, dtype=int))
        t = (
            float(meas.t[candidates[0]])
            if candidates.size
            else ((t_prev + 1.0 / fps) if t_prev is not None else frame / fps)
        )
        t_prev = t
        used = np.zeros(candidates.size, dtype=bool)
        if track is not None:
            _follow_all([track], candidates, used, frame, t, meas, model, rig, surfaces, options)
        # Tentative hypotheses run beside the track on the candidates it did not take: after a
        # racquet hit the track loses the ball, and one of them picks it up.
        _follow_all(tentatives, candidates, used, frame, t, meas, model, rig, surfaces, options)
        if track is not None and t - track.last_hit_time > options.max_gap:
            segments.append(_finish(track))
            track = None
        confirmed = [
            h
            for h in tentatives
            if h.hits_in_last(options.confirm_window) >= options.confirm_hits
            and np.linalg.norm(h.x[3:]) <= options.max_speed
        ]
        best = (
            max(confirmed, key=lambda h: (h.hits_in_last(options.confirm_window), -np.trace(h.P[:3, :3])))
            if confirmed
            else None
        )
        # The tentative takes over when the track has lost the ball for a while, or when the
        # track is missing now and the tentative explains more of the recent frames than it does
        # (a track kept alive by a stray association now and then is not healthy), or when the
        # detector is far surer of the tentative's detections (a track that hopped onto a
        # player's hand while the ball was hidden keeps finding it, frame after frame).
        window = options.confirm_window
        if best is not None and (
            track is None
            or t - track.last_hit_time >= switch_after
            or (track.association[-2:] == [-1, -1] and best.hits_in_last(window) > track.hits_in_last(window))
            or best.confidence_in_last(window, meas.conf)
            >= TAKEOVER_CONFIDENCE_RATIO * track.confidence_in_last(window, meas.conf)
        ):
            if track is not None:
                segments.append(_finish(track))
            track = best
            _trim_leading_misses(track)
            tentatives = []
            continue
        # A hypothesis confirmed beside a healthy track is a second object (a distractor): drop it.
        confirmed_ids = {id(h) for h in confirmed}
        # Hypotheses that missed twice in a row are dropped; new candidates start new ones.
        tentatives = [
            h
            for h in tentatives
            if id(h) not in confirmed_ids and h.association[-2:] != [-1, -1] and t - h.last_hit_time < 0.1
        ]
        if track is None or track.association[-1] < 0:
            fresh = np.flatnonzero(~used)
        else:
            # Beside a track that took a detection: only candidates the detector is far surer of.
            floor = TAKEOVER_CONFIDENCE_RATIO * track.confidence_in_last(options.confirm_window, meas.conf)
            fresh = np.flatnonzero(~used & (meas.conf[candidates] >= floor))
        for local in fresh:
            index = int(candidates[local])
            hyp = initial_hypothesis(rig, surfaces, meas, index, options)
            hyp.record(frame, t, index, bool(np.isfinite(meas.depth[index])), -1)
            tentatives.append(hyp)
        if len(tentatives) > options.max_tentative:
            tentatives.sort(key=lambda h: (h.hits_in_last(options.confirm_window), h.last_hit_time))
            tentatives = tentatives[-options.max_tentative :]
    if track is not None:
        segments.append(_finish(track))
    return [s for s in segments if np.sum(s.association >= 0) >= 2]


def _follow_all(
    hypotheses: list[_Hypothesis],
    candidates: np.ndarray,
    used: np.ndarray,
    frame: int,
    t: float,
    meas: Measurements,
    model: BallisticModel,
    rig: PinholeRig,
    surfaces: Surfaces,
    options: SmootherOptions,
) -> list[int]:
    """Predict hypotheses to ``t``, share the free candidates out among them inside the gate
    (:func:`gating.assign_nearest`; one hypothesis takes its nearest), update and record each:
    the local index each took (−1: none); ``used`` marks them."""
    planes = []
    for hyp in hypotheses:
        hyp.x, hyp.P, plane = predict(model, surfaces, hyp.x, hyp.P, t - hyp.t, options)
        hyp.t = t
        planes.append(plane)
    free = np.flatnonzero(~used)
    innovations = [
        candidate_innovations(rig, hyp.x, hyp.P, meas, candidates[free]) if free.size else None
        for hyp in hypotheses
    ]
    choice = (
        assign_nearest(
            np.array([innov.pixel_distance2 for innov in innovations]),
            np.array([hyp.hits_in_last(options.confirm_window) for hyp in hypotheses]),
            np.array([hyp.confidence_in_last(options.confirm_window, meas.conf) for hyp in hypotheses]),
            options.gate_pixel,
        )
        if free.size and hypotheses
        else np.full(len(hypotheses), -1)
    )
    taken_all = []
    for hyp, plane, innov, k in zip(hypotheses, planes, innovations, choice.tolist(), strict=True):
        taken, used_depth = -1, False
        if k >= 0:
            hyp.x, hyp.P, used_depth = kalman_step(hyp.x, hyp.P, meas, innov, k, options.gate_depth)
            taken = int(free[k])
            used[taken] = True
        hyp.record(frame, t, int(candidates[taken]) if taken >= 0 else -1, used_depth, plane)
        taken_all.append(taken)
    return taken_all


def _trim_leading_misses(hyp: _Hypothesis) -> None:
    first = next(i for i, m in enumerate(hyp.association) if m >= 0)
    for name in ("frames", "times", "states", "covariances", "association", "depth_used", "bounce_plane"):
        setattr(hyp, name, getattr(hyp, name)[first:])


def _finish(hyp: _Hypothesis) -> FilteredSegment:
    association = np.array(hyp.association, dtype=int)
    last = int(np.flatnonzero(association >= 0)[-1]) + 1
    return FilteredSegment(
        frame=np.array(hyp.frames[:last], dtype=np.int64),
        t=np.array(hyp.times[:last]),
        state=np.array(hyp.states[:last]),
        covariance=np.array(hyp.covariances[:last]),
        association=association[:last],
        depth_used=np.array(hyp.depth_used[:last], dtype=bool),
        bounce_plane=np.array(hyp.bounce_plane[:last], dtype=int),
    )
