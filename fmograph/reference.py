"""The paper's kinematic tracker ("Physics-Guided Fusion for Robust 3D Tracking of Fast Moving
Small Objects", Algorithms 1 and 2), kept as the baseline every other estimator is compared with.

What it does, frame by frame:

1. **Initialise** at the first detection that has a depth (the highest-confidence one if the
   frame has several): centre depth from the measured surface depth
   (:func:`fmograph.camera.centre_depth_from_surface`), then back-projection
   (:func:`fmograph.camera.unproject`).  Earlier rows cannot be placed in 3D and are skipped
   with reason ``before_first_depth``.  The velocity is unknown until the next accepted
   detection, so that one is not gated.
2. **Predict** from the current state with the kinematic equations
   ``p(τ) = p + v·τ + ½·g·τ²`` (in the world frame, with the scene's gravity vector).  When the
   prediction crosses a scene plane (the ball's centre reaching ``offset + radius``) the normal
   component of the velocity is reversed and the whole velocity scaled by the restitution
   ``e_r`` (0.95 in the paper), and the prediction continues from the contact point.
3. **Gate** (Algorithm 2, outlier detection and correction): the candidate nearest to the
   projected prediction, in pixels, is accepted if it lies within ``gate_threshold_px``; else
   the frame is an outlier and the prediction replaces it.  A frame without detections also
   takes the prediction.  Other candidates are skipped (``other_candidate``, or ``gate`` when
   they are themselves beyond the threshold).
4. **Depth correction**: an accepted detection without a valid depth (NaN, ±inf, ≤ 0) is placed
   on its pixel ray at the prediction's camera z-depth (the "kinematic z").
5. **Velocity** = displacement / time between consecutive accepted positions.  When the
   prediction bounced in between, a difference across the bounce would average the in- and
   out-going velocities, so the bounced prediction's velocity is used instead.

Two things are ours, not the paper's: the paper gives no uncertainty, so every row gets the
constant isotropic covariance ``position_sigma² · I`` (which is what makes the calibrated AMD
of :mod:`fmograph.metrics` computable — it measures whether that constant is the right size,
nothing more); and after ``reinitialise_after`` consecutive outlier frames the tracker
restarts from the current detection (set it to 0 for the paper's never-restart behaviour),
because a kinematic prediction never recovers from a racquet hit on its own.

Pixels are undistorted with the scene's lens model before gating; the Mahalanobis distance in
the verdicts is NaN because the paper gates in pixels.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from fmograph.camera import centre_depth_from_surface, project, undistort_pixels, unproject
from fmograph.errors import InputError
from fmograph.model import BounceEvent, Detections, DetectionVerdicts, Plane, Scene, Track


@dataclass(frozen=True)
class ReferenceParams:
    """Settings of the paper's tracker; the defaults are what a reader of the paper would pick.

    ``gate_threshold_px``: pixel distance from the projected prediction beyond which a detection
    is an outlier.  50 px is about three ball diameters at 5 m with a 530 px focal length: wide
    enough for a prediction that lags a fast ball by a frame, narrow enough to reject a false
    detection elsewhere in the image.
    ``restitution``: the paper's single coefficient of restitution e_r = 0.95, used for every
    plane unless ``use_plane_restitution`` (then each plane's own ``restitution``).
    ``position_sigma``: the constant 1-σ (m) per axis reported as the track's uncertainty (ours:
    the paper has none; 5 cm is the order of its reported 3D errors).
    ``reinitialise_after``: restart from the current detection after this many consecutive
    outlier frames (ours; 0 = never, as in the paper).
    ``max_bounces_per_step``: more bounces than this in one frame interval means the ball is
    resting on a plane; it is then held on the plane instead of bouncing forever.
    """

    gate_threshold_px: float = 50.0
    restitution: float = 0.95
    use_plane_restitution: bool = False
    position_sigma: float = 0.05
    reinitialise_after: int = 5
    max_bounces_per_step: int = 8

    def __post_init__(self) -> None:
        if not self.gate_threshold_px > 0:
            raise ValueError("gate_threshold_px must be positive")
        if not 0.0 <= self.restitution <= 1.0:
            raise ValueError("restitution must lie in [0, 1]")
        if not self.position_sigma > 0:
            raise ValueError("position_sigma must be positive")
        if self.reinitialise_after < 0 or self.max_bounces_per_step < 1:
            raise ValueError("reinitialise_after must be >= 0 and max_bounces_per_step >= 1")


@dataclass(frozen=True)
class Contact:
    """One bounce of the kinematic prediction."""

    t: float
    plane: Plane
    position: np.ndarray
    velocity_before: np.ndarray
    velocity_after: np.ndarray
    restitution: float


@dataclass
class _State:
    position: np.ndarray
    velocity: np.ndarray | None  # None until two positions have been accepted
    t: float


def _first_contact_time(
    signed_distance: float, normal_speed: float, normal_gravity: float, duration: float
) -> float | None:
    """Earliest τ in [0, duration] at which s(τ) = s + ṡ·τ + ½·g_n·τ² reaches 0 moving inward.

    τ = 0 when the ball already touches (or is through) the plane and still moves inward.  A
    ball that has just bounced sits on the surface moving outward, so it is not caught again.
    """
    if signed_distance <= 0.0 and normal_speed < 0.0:
        return 0.0
    half_g = 0.5 * normal_gravity
    if abs(half_g) < 1e-15:
        roots = [-signed_distance / normal_speed] if normal_speed < 0.0 else []
    else:
        discriminant = normal_speed**2 - 4.0 * half_g * signed_distance
        if discriminant < 0.0:
            return None
        # The cancellation-free pair of quadratic roots.
        q = -0.5 * (normal_speed + math.copysign(math.sqrt(discriminant), normal_speed))
        roots = [q / half_g] + ([signed_distance / q] if q != 0.0 else [])
    inward = [tau for tau in roots if normal_speed + normal_gravity * tau < 0.0 and 0.0 <= tau <= duration]
    return min(inward) if inward else None


def _restitution(plane: Plane, params: ReferenceParams) -> float:
    return plane.restitution if params.use_plane_restitution else params.restitution


def propagate_kinematic(
    position: np.ndarray,
    velocity: np.ndarray,
    t0: float,
    duration: float,
    scene: Scene,
    params: ReferenceParams,
) -> tuple[np.ndarray, np.ndarray, list[Contact]]:
    """The paper's prediction: gravity-only flight for ``duration`` seconds with plane bounces.

    Returns the position and velocity at ``t0 + duration`` and the bounces on the way.
    """
    gravity = np.asarray(scene.gravity, float)
    radius = scene.ball.radius
    p = np.array(position, dtype=float)
    v = np.array(velocity, dtype=float)
    elapsed = 0.0
    contacts: list[Contact] = []
    while True:
        remaining = duration - elapsed
        hit: tuple[float, Plane] | None = None
        for plane in scene.planes:
            tau = _first_contact_time(
                float(plane.signed_distance(p)) - radius,
                float(v @ plane.normal),
                float(gravity @ plane.normal),
                remaining,
            )
            # A surface with edges (a table) is struck only inside its extent.
            touches = tau is not None and bool(plane.covers(p + v * tau + 0.5 * gravity * tau**2))
            if touches and (hit is None or tau < hit[0]):
                hit = (tau, plane)
        if hit is None or len(contacts) >= params.max_bounces_per_step:
            p = p + v * remaining + 0.5 * gravity * remaining**2
            v = v + gravity * remaining
            if hit is not None:
                p, v = _hold_on_planes(p, v, scene)
            return p, v, contacts
        tau, plane = hit
        p = p + v * tau + 0.5 * gravity * tau**2
        v_before = v + gravity * tau
        # Put the centre exactly on the contact surface so rounding cannot leave it inside.
        p = p + (plane.offset + radius - float(plane.normal @ p)) * plane.normal
        e = _restitution(plane, params)
        v_after = e * (v_before - 2.0 * float(v_before @ plane.normal) * plane.normal)
        elapsed += tau
        contacts.append(Contact(t0 + elapsed, plane, p.copy(), v_before, v_after, e))
        v = v_after


def _hold_on_planes(p: np.ndarray, v: np.ndarray, scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """A ball bouncing ever lower is resting: keep it on the contact surface with no inward speed."""
    radius = scene.ball.radius
    for plane in scene.planes:
        depth = plane.offset + radius - float(plane.normal @ p)
        if depth > 0.0 and bool(plane.covers(p + depth * plane.normal)):
            p = p + depth * plane.normal
            inward = float(v @ plane.normal)
            if inward < 0.0:
                v = v - inward * plane.normal
    return p, v


def _frame_times(detections: Detections) -> tuple[np.ndarray, np.ndarray]:
    """Unique detection frames and their times (the first row's ``t`` where a frame has several)."""
    frames, first = np.unique(detections.frame, return_index=True)
    times = detections.t[first]
    if frames.size > 1 and np.any(np.diff(times) <= 0):
        bad = int(frames[1:][np.diff(times) <= 0][0])
        raise InputError("detections", None, "t", f"times must increase with the frame number (frame {bad})")
    return frames, times


def _time_of(frame: int, frames: np.ndarray, times: np.ndarray, fps: float) -> float:
    if frame <= frames[-1]:
        return float(np.interp(frame, frames, times))
    return float(times[-1] + (frame - frames[-1]) / fps)


def _contacts_to_events(contacts: list[Contact], track_id: int) -> list[BounceEvent]:
    return [
        BounceEvent(
            t=c.t,
            plane=c.plane.name,
            track=track_id,
            position=c.position,
            speed_before=float(np.linalg.norm(c.velocity_before)),
            speed_after=float(np.linalg.norm(c.velocity_after)),
            restitution=c.restitution,
        )
        for c in contacts
    ]


def _constant_covariance(n: int, params: ReferenceParams) -> np.ndarray:
    return np.broadcast_to(params.position_sigma**2 * np.eye(3), (n, 3, 3)).copy()


def forecast_reference(
    state: np.ndarray,
    t0: float,
    scene: Scene,
    horizon: float,
    params: ReferenceParams | None = None,
    *,
    frame0: int = 0,
    track_id: int = 0,
) -> Track:
    """Forecast rows by the paper's kinematic model from ``state = [x, y, z, vx, vy, vz]`` at ``t0``.

    One row per camera frame for ``horizon`` seconds: frames ``frame0 + 1 …`` at times
    ``t0 + k / fps``; status ``forecast``; bounces included.
    """
    params = params or ReferenceParams()
    state = np.asarray(state, dtype=float)
    if state.shape != (6,):
        raise ValueError("state must be [x, y, z, vx, vy, vz]")
    fps = scene.camera.fps
    count = max(0, math.ceil(horizon * fps - 1e-9))
    positions = np.zeros((count, 3))
    velocities = np.zeros((count, 3))
    p, v, t = state[:3], state[3:], t0
    contacts: list[Contact] = []
    for k in range(count):
        t_next = t0 + (k + 1) / fps
        p, v, new = propagate_kinematic(p, v, t, t_next - t, scene, params)
        contacts.extend(new)
        positions[k], velocities[k], t = p, v, t_next
    return Track(
        frame=frame0 + np.arange(1, count + 1),
        t=t0 + np.arange(1, count + 1) / fps,
        position=positions,
        velocity=velocities,
        covariance=_constant_covariance(count, params),
        status=np.array(["forecast"] * count, dtype=object),
        track_id=np.full(count, track_id),
        bounces=tuple(_contacts_to_events(contacts, track_id)),
    )


class _Verdicts:
    """Per-row decisions, filled in as the tracker goes."""

    def __init__(self, n: int) -> None:
        self.accepted = np.zeros(n, dtype=bool)
        self.depth_accepted = np.zeros(n, dtype=bool)
        self.reason = np.array([""] * n, dtype=object)

    def accept(self, row: int, with_depth: bool) -> None:
        self.accepted[row] = True
        self.depth_accepted[row] = with_depth
        self.reason[row] = ""

    def skip(self, rows: np.ndarray, reason: str) -> None:
        self.reason[rows] = reason

    def build(self) -> DetectionVerdicts:
        return DetectionVerdicts(
            accepted=self.accepted,
            mahalanobis=np.full(self.accepted.shape, np.nan),
            depth_accepted=self.depth_accepted,
            reason=self.reason,
        )


def track_reference(
    detections: Detections,
    scene: Scene,
    *,
    forecast: float = 0.0,
    params: ReferenceParams | None = None,
) -> Track:
    """Track the ball with the paper's kinematic tracker (see the module docstring).

    Rows for every frame from the initialising detection to the last detection (``observed``
    where a detection was accepted, else ``filled`` with the prediction), then ``forecast``
    seconds of ``forecast`` rows.  ``Track.verdicts`` says what happened to every input row.
    """
    params = params or ReferenceParams()
    n = len(detections)
    verdicts = _Verdicts(n)
    usable = detections.has_depth
    if n == 0 or not np.any(usable):
        verdicts.skip(np.arange(n), "before_first_depth")
        return Track.empty(3, verdicts.build())

    u, v = undistort_pixels(scene.camera, detections.u, detections.v)
    u, v = np.asarray(u, float), np.asarray(v, float)
    centre_depth = np.where(usable, centre_depth_from_surface(scene, u, v, detections.depth), np.nan)
    frames, times = _frame_times(detections)
    fps = scene.camera.fps
    # Rows are sorted by frame, so each frame's candidates are one contiguous run.
    _, run_starts, run_lengths = np.unique(detections.frame, return_index=True, return_counts=True)
    rows_of_frame = {
        int(f): np.arange(start, start + length)
        for f, start, length in zip(frames, run_starts, run_lengths, strict=True)
    }

    start_frame = int(detections.frame[np.flatnonzero(usable)[0]])
    verdicts.skip(np.flatnonzero(detections.frame < start_frame), "before_first_depth")
    last_frame = int(frames[-1])
    count = last_frame - start_frame + 1
    out_t = np.array([_time_of(f, frames, times, fps) for f in range(start_frame, last_frame + 1)])
    out_p = np.zeros((count, 3))
    out_v = np.full((count, 3), np.nan)
    out_status = np.array(["filled"] * count, dtype=object)
    contacts: list[Contact] = []

    def place(row: int, predicted: np.ndarray | None) -> tuple[np.ndarray, bool]:
        """3D position of a detection; without a depth, at the prediction's camera z-depth."""
        if usable[row]:
            return unproject(scene, u[row], v[row], centre_depth[row]), True
        assert predicted is not None
        _, _, z_predicted = project(scene, predicted)
        return unproject(scene, u[row], v[row], z_predicted[0]), False

    def start_at(row: int, index: int) -> _State:
        position, _ = place(row, None)
        verdicts.accept(row, True)
        out_p[index], out_status[index] = position, "observed"
        return _State(position=position, velocity=None, t=float(out_t[index]))

    def best_with_depth(rows: np.ndarray) -> int:
        candidates = rows[usable[rows]]
        return int(candidates[np.argmax(detections.conf[candidates])])

    first_rows = rows_of_frame[start_frame]
    first = best_with_depth(first_rows)
    verdicts.skip(first_rows[first_rows != first], "other_candidate")
    state = start_at(first, 0)
    last_accepted = (state.position, state.t, 0)  # position, time, output row
    bounced_since_accept = False
    outliers_in_a_row = 0

    for index in range(1, count):
        frame = start_frame + index
        t = float(out_t[index])
        velocity = np.zeros(3) if state.velocity is None else state.velocity
        predicted, predicted_velocity, new_contacts = propagate_kinematic(
            state.position, velocity, state.t, t - state.t, scene, params
        )
        contacts.extend(new_contacts)
        rows = rows_of_frame.get(frame, np.zeros(0, dtype=np.int64))
        chosen: int | None = None
        if rows.size:
            u_pred, v_pred, _ = project(scene, predicted)
            distance = np.hypot(u[rows] - u_pred[0], v[rows] - v_pred[0])
            nearest = int(np.argmin(distance))
            # No gate before the velocity is known: a prediction from rest says little.
            gated = (distance > params.gate_threshold_px) & (state.velocity is not None)
            if not gated[nearest]:
                chosen = int(rows[nearest])
                others = np.arange(rows.size) != nearest
                verdicts.skip(rows[others & gated], "gate")
                verdicts.skip(rows[others & ~gated], "other_candidate")
            else:
                verdicts.skip(rows, "gate")
                outliers_in_a_row += 1
                restart = 0 < params.reinitialise_after <= outliers_in_a_row
                if restart and np.any(usable[rows]):
                    row = best_with_depth(rows)
                    state = start_at(row, index)  # the frame's other rows stay "gate"
                    last_accepted, bounced_since_accept, outliers_in_a_row = (
                        (state.position, t, index),
                        False,
                        0,
                    )
                    continue
        if chosen is None:
            state = _State(predicted, predicted_velocity if state.velocity is not None else None, t)
            bounced_since_accept = bounced_since_accept or bool(new_contacts)
            out_p[index] = predicted
            if state.velocity is not None:
                out_v[index] = predicted_velocity
            continue
        position, with_depth = place(chosen, predicted)
        verdicts.accept(chosen, with_depth)
        outliers_in_a_row = 0
        previous_position, previous_t, previous_index = last_accepted
        if state.velocity is not None and (bounced_since_accept or new_contacts):
            new_velocity = predicted_velocity
        else:
            new_velocity = (position - previous_position) / (t - previous_t)
            if state.velocity is None:
                out_v[previous_index] = new_velocity  # the starting row gets its first velocity
        state = _State(position, new_velocity, t)
        last_accepted, bounced_since_accept = (position, t, index), False
        out_p[index], out_v[index], out_status[index] = position, new_velocity, "observed"

    track = Track(
        frame=np.arange(start_frame, last_frame + 1),
        t=out_t,
        position=out_p,
        velocity=out_v,
        covariance=_constant_covariance(count, params),
        status=out_status,
        track_id=np.zeros(count, dtype=np.int64),
        bounces=tuple(_contacts_to_events(contacts, 0)),
        plane_restitution={plane.name: _restitution(plane, params) for plane in scene.planes},
        verdicts=verdicts.build(),
    )
    if forecast <= 0.0:
        return track
    final_velocity = state.velocity if state.velocity is not None else np.zeros(3)
    ahead = forecast_reference(
        np.concatenate([state.position, final_velocity]), state.t, scene, forecast, params, frame0=last_frame
    )
    combined = Track.concatenate([track, ahead])
    return replace(combined, plane_restitution=track.plane_restitution, verdicts=track.verdicts)
