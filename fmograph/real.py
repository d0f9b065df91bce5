"""Real 3D ball flights as test recordings: a virtual RGB-D camera films them with the simulator's noise.

``load_real(folder)`` reads a folder of real trajectories, measured by multi-camera systems in
table-tennis research (e.g. ``../shared/data/real/tt3d_table_tennis_3d``; nothing of them is
copied into this repository), and turns each into a recording a tracker can be scored on:

* **Files.**  CSV with a header naming ``t``/``time``/``timestamp`` and ``x, y, z`` (any case; TT3D's
  ``Timestamp,X,Y,Z``), or without a header as ``t, x, y, z`` separated by ``,`` or ``;``
  (SpinDOE).  Seconds and metres, in the dataset's table frame (x across the table, y along it,
  z up, origin at the centre of the table surface).  A folder with a ``3D_gt/`` subfolder (TT3D)
  is read from there; other CSV files whose header has no position columns (an index file) are
  skipped and counted.
* **The table** becomes the scene's ``table`` plane, z = offset, with the table's extent
  (2.74 × 1.525 m, centred; a ball's radius of margin at the edges): the offset is estimated
  from the trajectories' bounce points (local minima of z with the ball falling before and
  rising after: centre at contact = offset + ball radius; median over all bounces), or taken
  from the documented frame (offset 0) when no bounce is found.  A ``floor`` plane lies 0.76 m
  below it, so a ball that falls past the table's end flies on down to the floor.
* **The camera** is a ZED 2i-like 720p RGB-D camera at ``camera_fps``, 3 m behind one end of the
  table and 1.5 m above it, pitched down at the table centre.  For the depth noise it also sees a
  room (walls, ceiling and the floor), so bleeding depths and clutter have a background (past the
  table's edges, the floor behind).
* **Detections** come from :func:`fmograph.sim.noise.detections_from_truth` on the real positions
  — the same misses, heavy-tailed pixel noise, streaks, false positives and depth model as the
  simulated scenarios.  The positions between samples (exposure sweep, frame times) come from a
  shape-preserving cubic (PCHIP) interpolant of the samples.  The data's rate (≈180 Hz for TT3D,
  ≈140 Hz for SpinDOE) differs from the camera's, so frames are taken at k/fps by this
  interpolation (``resampled`` says so; at an equal rate the samples are used as they are).
* **Truth** is the interpolated real position at each frame time; frames inside a gap of the
  data longer than three sample periods are left out of the truth (``dropped_truth_frames``):
  there the "truth" would be the interpolant, not a measurement.

Ball: a 40 mm, 2.7 g table-tennis ball with Cd ≈ 0.5; table restitution 0.87 (ITTF: a ball dropped
from 30.5 cm rebounds to about 23 cm).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.interpolate import PchipInterpolator

from fmograph.camera import project
from fmograph.errors import InputError
from fmograph.io.csvtable import display_name, looks_numeric, parse_csv_table, read_text
from fmograph.model import STANDARD_GRAVITY, Ball, Detections, Plane, Scene, Truth
from fmograph.sim.court import camera_rotation, in_image, zed_camera
from fmograph.sim.noise import DetectionLabels, NoiseParams, detections_from_truth
from fmograph.sim.physics import Flight, _Piece
from fmograph.sim.scenarios import SimulatedShot

TABLE_TENNIS_BALL = Ball(radius=0.020, mass=0.0027, drag_coefficient=0.5)
TABLE_RESTITUTION = 0.87
TABLE_FRICTION = 0.1
TABLE_LENGTH = 2.74
TABLE_WIDTH = 1.525
TABLE_HEIGHT = 0.76  # the playing surface above the floor (ITTF)
FLOOR_RESTITUTION = 0.8
CAMERA_BEHIND = 3.0  # metres behind the table's end
CAMERA_ABOVE = 1.5  # metres above the table surface
MIN_SAMPLES = 10
_TIME_NAMES = ("t", "time", "timestamp")
_GAP_PERIODS = 3.0
_ROOM = {"left": ((1.0, 0.0, 0.0), -5.0), "right": ((-1.0, 0.0, 0.0), -5.0),
         "back": ((0.0, 1.0, 0.0), -8.0), "front": ((0.0, -1.0, 0.0), -8.0),
         "ceiling": ((0.0, 0.0, -1.0), -3.5)}


@dataclass(frozen=True)
class RealTrajectory:
    """One measured flight: times re-zeroed to its first sample (s), ball-centre positions (m)."""

    name: str
    path: str
    t: np.ndarray
    position: np.ndarray
    repeated_times: int = 0
    """Samples dropped because their time repeated the previous one."""

    @property
    def median_period(self) -> float:
        return float(np.median(np.diff(self.t)))


@dataclass(frozen=True)
class RealRecording:
    """A real flight filmed by the virtual camera: what a tracker gets and what it is scored on."""

    name: str
    scene: Scene
    truth: Truth
    detections: Detections
    labels: DetectionLabels
    source_rate_hz: float
    resampled: bool
    dropped_truth_frames: int


@dataclass(frozen=True)
class RealDataset:
    folder: str
    recordings: tuple[RealRecording, ...]
    table_offset: float
    table_offset_source: str
    bounce_points: int
    counts: dict[str, int] = field(default_factory=dict)
    """Files that were not trajectories, trajectories too short to film, and repeated time samples."""


def trajectory_files(folder: str | os.PathLike[str]) -> list[Path]:
    """The CSV files of a real-data folder (its ``3D_gt/`` subfolder when there is one), sorted."""
    root = Path(folder)
    if not root.is_dir():
        raise InputError(display_name(folder), None, None, "not a folder of trajectory CSV files")
    if (root / "3D_gt").is_dir():
        root = root / "3D_gt"
    return sorted(root.glob("*.csv"))


def read_trajectory(path: str | os.PathLike[str]) -> RealTrajectory | None:
    """One trajectory file; ``None`` when its header names no position columns (not a trajectory).

    Malformed numbers, fewer than two samples or decreasing times raise :class:`InputError`.
    """
    name = display_name(path)
    text = read_text(path)
    first = next((line for line in text.splitlines() if line.strip()), "")
    if ";" in first and "," not in first:
        text = text.replace(";", ",")
        first = first.replace(";", ",")
    if all(looks_numeric(cell) for cell in first.split(",") if cell.strip()):
        table = parse_csv_table(text, name, column_names=("t", "x", "y", "z"), min_fields=4)
        time_column = "t"
    else:
        table = parse_csv_table(text, name)
        time_column = next((c for c in _TIME_NAMES if table.has(c)), "")
        if not time_column or not all(table.has(c) for c in ("x", "y", "z")):
            return None
    t = table.floats(time_column, finite=True)
    position = np.stack([table.floats(c, finite=True) for c in ("x", "y", "z")], axis=1)
    if len(t) < 2:
        raise InputError(name, None, None, "a trajectory needs at least two samples")
    steps = np.flatnonzero(np.diff(t) < 0)
    if steps.size:
        row = int(steps[0]) + 1
        raise table.error(row, time_column, f"times must not decrease: {t[row]} after {t[row - 1]}")
    # Timestamps rounded to milliseconds (SpinDOE) repeat now and then: keep the first sample.
    fresh = np.concatenate([[True], np.diff(t) > 0])
    if fresh.sum() < 2:
        raise InputError(name, None, None, "a trajectory needs at least two distinct times")
    return RealTrajectory(Path(path).stem, os.fspath(path), t[fresh] - t[0], position[fresh],
                          int(np.sum(~fresh)))


def bounce_heights(trajectory: RealTrajectory) -> np.ndarray:
    """Centre heights at the bounces: local minima of z, falling before and rising after."""
    z = trajectory.position[:, 2]
    if z.size < 5:
        return np.zeros(0)
    interior = np.arange(2, z.size - 2)
    minimum = (z[interior] <= z[interior - 1]) & (z[interior] < z[interior + 1])
    falling = z[interior - 2] > z[interior]
    rising = z[interior + 2] > z[interior]
    return z[interior[minimum & falling & rising]]


def estimate_table_offset(trajectories: list[RealTrajectory], radius: float) -> tuple[float, str, int]:
    """(offset of the table plane z = offset, where it came from, number of bounce points used)."""
    heights = np.concatenate([bounce_heights(t) for t in trajectories]) if trajectories else np.zeros(0)
    if heights.size == 0:
        return 0.0, "documented frame (no bounce found)", 0
    # Each dataset's frame puts the table at z = 0; bounces far from it are a dropped ball, not the table.
    near = heights[np.abs(heights - radius) < 0.1]
    if near.size == 0:
        return 0.0, "documented frame (no bounce near z = 0)", int(heights.size)
    return float(np.median(near) - radius), "bounce points", int(near.size)


def table_scene(offset: float, fps: float = 60.0, resolution: str = "720p") -> Scene:
    """The tracker's scene: the virtual camera behind the table's end, the table (a plane with
    edges) and the floor below it."""
    position = np.array([0.0, -(TABLE_LENGTH / 2 + CAMERA_BEHIND), offset + CAMERA_ABOVE])
    target = np.array([0.0, 0.0, offset])
    pitch = np.degrees(np.arctan2(position[2] - target[2], target[1] - position[1]))
    up = np.array([0.0, 0.0, 1.0])
    edge = np.array([TABLE_WIDTH / 2, TABLE_LENGTH / 2, 0.0]) + TABLE_TENNIS_BALL.radius
    # The box the ball's centre lies in when it touches the table (its level ± half a metre).
    extent = np.array([[-edge[0], -edge[1], offset - 0.5], [edge[0], edge[1], offset + 0.5]])
    table = Plane("table", up, offset, restitution=TABLE_RESTITUTION, friction=TABLE_FRICTION, extent=extent)
    floor = Plane("floor", up, offset - TABLE_HEIGHT, restitution=FLOOR_RESTITUTION, friction=TABLE_FRICTION)
    return Scene(
        camera=zed_camera(resolution, fps),
        rotation=camera_rotation(pitch),
        translation=position,
        gravity=np.array([0.0, 0.0, -STANDARD_GRAVITY]),
        ball=TABLE_TENNIS_BALL,
        planes=(table, floor),
    )


def _room_scene(scene: Scene) -> Scene:
    walls = tuple(Plane(name, np.array(normal), offset) for name, (normal, offset) in _ROOM.items())
    return scene.with_planes((*scene.planes, *walls))


class _Interpolant:
    """Dense output shaped like the simulator's ODE solutions: (9, M) = position, velocity, spin."""

    def __init__(self, t: np.ndarray, position: np.ndarray) -> None:
        self._position = PchipInterpolator(t, position, axis=0, extrapolate=True)
        self._velocity = self._position.derivative()

    def __call__(self, times: np.ndarray) -> np.ndarray:
        times = np.atleast_1d(times)
        spin = np.zeros((times.size, 3))
        return np.concatenate([self._position(times), self._velocity(times), spin], axis=1).T


def film(
    trajectory: RealTrajectory, scene: Scene, *, params: NoiseParams | None = None, seed: int = 0
) -> RealRecording:
    """Detections of one real trajectory by the scene's camera, and the truth to score them on."""
    fps = scene.camera.fps
    period = trajectory.median_period
    interpolant = _Interpolant(trajectory.t, trajectory.position)
    duration = float(trajectory.t[-1])
    frame_t = np.arange(int(np.floor(duration * fps + 1e-9)) + 1) / fps
    exposure = 0.5 / fps
    margin = 0.5 * exposure
    states = interpolant(frame_t).T
    position, velocity = states[:, :3], states[:, 3:6]
    for array in (frame_t, position, velocity):
        array.setflags(write=False)
    flight = Flight(t=frame_t, position=position, velocity=velocity, spin=np.zeros_like(position), events=(),
                    fps=fps, start=-margin, end=duration + margin,
                    _pieces=(_Piece(-margin, duration + margin, interpolant),))  # type: ignore[arg-type]
    noise_scene = _room_scene(scene)
    in_view = in_image(noise_scene, position)
    u, v, _ = project(noise_scene, position)
    shot = SimulatedShot(
        name=trajectory.name, seed=seed, scene=noise_scene, flight=flight, exposure=exposure, hits=(),
        in_view=in_view, occluded_fraction=np.zeros(len(frame_t)), visible_centre=np.stack([u, v], axis=1),
        player=None, occlusion_interval=None, description=f"real trajectory {trajectory.name}",
    )
    detections, labels = detections_from_truth(shot, params, seed=seed)
    # A frame is scored only where real samples lie close on both sides of it.
    after = np.clip(np.searchsorted(trajectory.t, frame_t), 1, len(trajectory.t) - 1)
    bracket = trajectory.t[after] - trajectory.t[after - 1]
    supported = bracket <= _GAP_PERIODS * period
    frames = np.arange(len(frame_t))
    truth = Truth(frame=frames[supported], t=frame_t[supported], position=position[supported],
                  velocity=velocity[supported], visible=in_view[supported])
    resampled = abs(1.0 / period - fps) > 0.01 * fps
    return RealRecording(trajectory.name, scene, truth, detections, labels, 1.0 / period, resampled,
                         int(np.sum(~supported)))


def load_real(
    folder: str | os.PathLike[str],
    *,
    camera_fps: float = 60.0,
    seed: int = 0,
    params: NoiseParams | None = None,
    limit: int | None = None,
) -> RealDataset:
    """Every trajectory of a folder as a recording (see the module docstring); ``limit`` keeps the first."""
    counts = {"not_a_trajectory": 0, "too_short": 0, "repeated_time_samples": 0}
    trajectories: list[RealTrajectory] = []
    for path in trajectory_files(folder):
        trajectory = read_trajectory(path)
        if trajectory is None:
            counts["not_a_trajectory"] += 1
            continue
        counts["repeated_time_samples"] += trajectory.repeated_times
        trajectories.append(trajectory)
    if not trajectories:
        raise InputError(display_name(folder), None, None, "no trajectory CSV files (t, x, y, z) found")
    radius = TABLE_TENNIS_BALL.radius
    offset, source, bounces = estimate_table_offset(trajectories, radius)
    if limit is not None:
        trajectories = trajectories[:limit]
    scene = table_scene(offset, camera_fps)
    recordings: list[RealRecording] = []
    for index, trajectory in enumerate(trajectories):
        if len(trajectory.t) < MIN_SAMPLES or trajectory.t[-1] * camera_fps < MIN_SAMPLES:
            counts["too_short"] += 1
            continue
        recordings.append(film(trajectory, scene, params=params, seed=seed * 100003 + index))
    return RealDataset(os.fspath(folder), tuple(recordings), offset, source, bounces, counts)
