"""Forecasts: propagate a state and its covariance through the motion and bounce model.

A state resting on the floor (on it within the rolling σ, not moving off it) rolls on: the
floor's reaction cancels gravity, so the forecast follows :mod:`factors.rolling`'s motion instead
of dropping into the floor and bouncing every step.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from factors._batch import single_substep_count
from factors.bounce import ContactPlane
from factors.motion import BallisticModel
from fmograph.model import Scene, Track
from fmograph.smoother.compiled import motion as compiled_motion
from fmograph.smoother.filter import NO_PLANE, Surfaces, predict
from fmograph.smoother.graph import ROLL_ACCEL_PSD, ROLL_CONTACT_SIGMA, ROLL_NORMAL_SPEED_SIGMA, rolling_plane
from fmograph.smoother.options import SmootherOptions


@dataclass(frozen=True)
class Forecast:
    """Predicted states after ``t0``: one row per step, with covariance and bounce plane."""

    t: np.ndarray  # (H,)
    state: np.ndarray  # (H, 6)
    covariance: np.ndarray  # (H, 6, 6)
    bounce_plane: np.ndarray  # (H,) plane entered in the step ending at this row, −1 none


def forecast_states(
    model: BallisticModel,
    surfaces: Surfaces,
    state: np.ndarray,
    covariance: np.ndarray,
    t0: float,
    horizon: float,
    step: float,
    options: SmootherOptions,
) -> Forecast:
    """Propagate ``(state, covariance)`` from ``t0`` in steps of ``step`` seconds up to ``horizon``."""
    steps = int(np.floor(horizon / step + 1e-9))
    t = t0 + step * np.arange(1, steps + 1)
    states = np.empty((steps, 6))
    covs = np.empty((steps, 6, 6))
    planes = np.full(steps, NO_PLANE)
    x, P = np.asarray(state, float), np.asarray(covariance, float)
    floor = rolling_floor(model, surfaces, x)
    for i in range(steps):
        if floor == NO_PLANE:
            x, P, planes[i] = predict(model, surfaces, x, P, step, options)
        else:
            x, F, Q = rolling_transition(model, surfaces, floor, x, step)
            P = F @ P @ F.T + Q
            P = 0.5 * (P + P.T)
        states[i], covs[i] = x, P
    return Forecast(t=t, state=states, covariance=covs, bounce_plane=planes)


def rolling_floor(model: BallisticModel, surfaces: Surfaces, state: np.ndarray) -> int:
    """The plane ``state`` rolls on (the floor, :func:`graph.rolling_plane`), or NO_PLANE."""
    index = rolling_plane(surfaces, model.gravity)
    return index if index != NO_PLANE and resting_on(surfaces.planes[index], state) else NO_PLANE


def resting_on(plane: ContactPlane, state: np.ndarray) -> bool:
    """Whether the ball of ``state`` rests on ``plane``: its centre within 3 σ of the contact
    height and its normal speed within 3 σ of 0 (the rolling σ of :mod:`graph`), over the plane."""
    x, y, z, vx, vy, vz = np.asarray(state, dtype=float).tolist()
    nx, ny, nz = plane.normal.tolist()
    gap = x * nx + y * ny + z * nz - plane.offset
    normal_speed = vx * nx + vy * ny + vz * nz
    if abs(gap) >= 3.0 * ROLL_CONTACT_SIGMA or abs(normal_speed) >= 3.0 * ROLL_NORMAL_SPEED_SIGMA:
        return False
    return plane.extent is None or bool(plane.over(np.array([x, y, z])))


def rolling_transition(
    model: BallisticModel, surfaces: Surfaces, floor: int, state: np.ndarray, dt: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One step of ``dt`` rolling on plane ``floor``: (next state, its Jacobian, process noise)."""
    plane = surfaces.planes[floor]
    # The rolling model's motion step, then the state held on the plane, compiled (every frame of
    # a ball rolling on the floor, online).
    x_new, F = compiled_motion.rolling_step(
        compiled_motion.rolling_constants(model, plane),
        plane.normal,
        plane.offset,
        np.array(state, dtype=float, order="C"),
        dt,
        single_substep_count(dt, model.max_step),
    )
    return x_new, F, rolling_noise(model, plane, dt)


_ROLLING_NOISES: dict[tuple[float, ...], np.ndarray] = {}
_REMEMBERED = 256  # entries (emptied when full): a stream asks for the same few dt every frame


def along_plane(plane: ContactPlane) -> np.ndarray:
    """(6, 6) projection of a state's position and velocity onto the plane's directions."""
    along = np.eye(3) - np.outer(plane.normal, plane.normal)
    keep = np.zeros((6, 6))
    keep[:3, :3] = along
    keep[3:, 3:] = along
    return keep


def rolling_noise(model: BallisticModel, plane: ContactPlane, dt: float) -> np.ndarray:
    """(6, 6) process noise of one rolling step of ``dt``: the rolling white acceleration along
    the plane, the contact and normal-speed σ² across it (read-only: remembered)."""
    key = (float(model.accel_psd), float(dt), *plane.normal.tolist())
    noise = _ROLLING_NOISES.get(key)
    if noise is None:
        normal = plane.normal
        keep = along_plane(plane)
        noise = keep @ (model.Q(dt) * (ROLL_ACCEL_PSD / model.accel_psd)) @ keep
        noise[:3, :3] += ROLL_CONTACT_SIGMA**2 * np.outer(normal, normal)
        noise[3:, 3:] += ROLL_NORMAL_SPEED_SIGMA**2 * np.outer(normal, normal)
        noise.setflags(write=False)
        if len(_ROLLING_NOISES) >= _REMEMBERED:
            _ROLLING_NOISES.clear()
        _ROLLING_NOISES[key] = noise
    return noise


def forecast_track(
    track: Track,
    scene: Scene,
    horizon: float,
    options: SmootherOptions | None = None,
) -> Track:
    """Forecast rows (status ``forecast``) after the last estimated row of every track in ``track``.

    Needs the full 6×6 covariance; rows keep the frame numbering of the camera (``scene.camera.fps``).
    """
    from fmograph.smoother.setup import ballistic_model, contact_planes

    options = options or SmootherOptions()
    if track.covariance.shape[1] != 6:
        raise ValueError("forecasting needs a track with full 6×6 state covariances")
    model = ballistic_model(scene, options)
    surfaces = Surfaces(
        planes=contact_planes(scene),
        restitution=np.array([track.plane_restitution.get(p.name, p.restitution) for p in scene.planes]),
        friction=np.array([p.friction for p in scene.planes]),
        names=tuple(p.name for p in scene.planes),
    )
    step = 1.0 / scene.camera.fps
    parts = []
    for track_id in np.unique(track.track_id):
        rows = np.flatnonzero((track.track_id == track_id) & (track.status != "forecast"))
        last = rows[np.argmax(track.frame[rows])]
        state = np.concatenate([track.position[last], track.velocity[last]])
        fc = forecast_states(
            model, surfaces, state, track.covariance[last], float(track.t[last]), horizon, step, options
        )
        count = fc.t.shape[0]
        parts.append(
            Track(
                frame=track.frame[last] + np.arange(1, count + 1),
                t=fc.t,
                position=fc.state[:, :3],
                velocity=fc.state[:, 3:],
                covariance=fc.covariance,
                status=np.full(count, "forecast", dtype=object),
                track_id=np.full(count, track_id),
            )
        )
    return Track.concatenate(parts) if parts else track.subset(np.zeros(len(track), dtype=bool))
