"""Real 2D detections from calibrated cameras, each camera a depthless recording of its own.

``load_multicam_2d(folder)`` reads mcf4ball's tennis recording (``../shared/data/real/
mcf4ball_tennis_multicam_2d``: a YOLO detector's output on six 120 Hz cameras around a court,
false positives included; nothing of it is copied into this repository) and gives, per camera,
the :class:`Scene` (its calibration, the court's ground plane, gravity, a tennis ball) and its
:class:`Detections` without depth: the pixel-only case a single RGB camera gives.

* ``bag.csv``: no header, ``unix_time [s], camera_id, u [px], v [px]``; one row per image
  (no two of a camera's rows share a timestamp).  A camera's frames are numbered by the rounded
  gap to its previous row in median periods, and ``t`` keeps the real timestamps (the smoother
  sees the ±0.5 ms jitter).
* ``camera_calibration_data/camera_param{i+1}_mar13.json``: ``K`` (row-major), OpenCV
  distortion ``d`` (k1, k2, p1, p2, k3), and ``R``, ``t`` mapping world points into the camera.
  Cameras 3–5 were calibrated against a tag on the other half of the court; as in mcf4ball's own
  ``test_estimate_bag.py`` they are brought into cameras 0–2's frame by a half turn about z and
  12.8 m along y.  The world's z is up, the ground z = 0.
* There is no 3D ground truth.  The six calibrations disagree with each other by 30–80 px
  (median) when the other cameras' detections are triangulated into one, so each camera is
  scored in its own pixels (detections held out and filled, ``bench/bench_mcf4ball.py``), and
  its range only coarsely: :func:`triangulate_others` puts a camera's detection where the other
  cameras' rays of the same moment meet (their rays pass within 0.03–0.7 m of each other, median
  per pair, against the metres a depthless track can be off along its ray).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from fmograph.camera import undistort_pixels, unproject
from fmograph.errors import InputError
from fmograph.io.csvtable import display_name, parse_csv_table, read_text
from fmograph.model import Ball, Camera, Detections, Plane, Scene

TENNIS_BALL = Ball(radius=0.0335, mass=0.0577, drag_coefficient=0.55)
COURT_RESTITUTION = 0.79  # mcf4ball's own value for the hard court
COURT_FRICTION = 0.2
CAMERA_COUNT = 6
FAR_SIDE_CAMERAS = (3, 4, 5)
FAR_SIDE_SHIFT = np.array([0.0, -12.8, 0.0])
HALF_TURN = np.diag([-1.0, -1.0, 1.0])
IMAGE_SIZE = (1280, 1024)


@dataclass(frozen=True)
class CameraRecording:
    """One camera's detections (no depth) and scene."""

    name: str
    camera_id: int
    scene: Scene
    detections: Detections
    start_time: float = 0.0
    """Unix time (s) of the recording's t = 0, its first row: the clock the cameras share."""


def read_calibration(path: str | os.PathLike[str], camera_id: int, fps: float) -> Scene:
    """A camera's scene: intrinsics, distortion and pose from its JSON, the court's ground."""
    name = display_name(path)
    try:
        data = json.loads(read_text(path))
    except json.JSONDecodeError as error:
        raise InputError(name, error.lineno, None, f"malformed JSON ({error.msg})") from None
    arrays = {}
    for key, size in (("K", 9), ("d", 5), ("R", 9), ("t", 3)):
        try:
            value = np.asarray(data[key], dtype=float).reshape(-1)
        except (KeyError, TypeError, ValueError):
            raise InputError(name, None, key, f"missing or not a list of {size} numbers") from None
        if value.size != size or not np.all(np.isfinite(value)):
            raise InputError(name, None, key, f"must hold {size} finite numbers")
        arrays[key] = value
    K, rotation = arrays["K"].reshape(3, 3), arrays["R"].reshape(3, 3)
    if not np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-4) or np.linalg.det(rotation) <= 0:
        raise InputError(name, None, "R", "not a rotation matrix")
    centre = -rotation.T @ arrays["t"]
    if camera_id in FAR_SIDE_CAMERAS:
        rotation, centre = rotation @ HALF_TURN.T, HALF_TURN @ centre + FAR_SIDE_SHIFT
    try:
        camera = Camera(IMAGE_SIZE[0], IMAGE_SIZE[1], K[0, 0], K[1, 1], K[0, 2], K[1, 2], fps,
                        distortion=arrays["d"])  # fmt: skip
    except ValueError as error:
        raise InputError(name, None, "K", str(error)) from None
    ground = Plane("ground", np.array([0.0, 0.0, 1.0]), 0.0, COURT_RESTITUTION, COURT_FRICTION)
    return Scene(camera=camera, rotation=rotation.T, translation=centre,
                 gravity=np.array([0.0, 0.0, -9.81]), ball=TENNIS_BALL, planes=(ground,))  # fmt: skip


def load_multicam_2d(
    folder: str | os.PathLike[str], cameras: tuple[int, ...] = tuple(range(CAMERA_COUNT))
) -> tuple[CameraRecording, ...]:
    """Each requested camera's recording (see the module docstring); bad files raise InputError."""
    root = Path(folder)
    bag = root / "bag.csv"
    table = parse_csv_table(read_text(bag), display_name(bag), column_names=("t", "camera", "u", "v"))
    unix_time = table.floats("t", finite=True)
    camera_column = table.integers("camera")
    u, v = table.floats("u", finite=True), table.floats("v", finite=True)
    out = []
    for camera_id in cameras:
        rows = np.flatnonzero(camera_column == camera_id)
        if rows.size < 2:
            raise InputError(display_name(bag), None, "camera", f"camera {camera_id} has fewer than 2 rows")
        rows = rows[np.argsort(unix_time[rows], kind="stable")]
        t = unix_time[rows] - unix_time[rows[0]]
        period = float(np.median(np.diff(t)))
        if not period > 0:
            raise InputError(display_name(bag), None, "t", f"camera {camera_id}: timestamps do not advance")
        # Frame numbers step by the rounded gap to the previous row (≥ 1): numbered from t alone,
        # the clocks' drift and ±0.5 ms jitter would give two rows one number now and then.
        steps = np.maximum(1, np.round(np.diff(t) / period)).astype(np.int64)
        frame = np.concatenate([[0], np.cumsum(steps)])
        calibration = root / "camera_calibration_data" / f"camera_param{camera_id + 1}_mar13.json"
        scene = read_calibration(calibration, camera_id, 1.0 / period)
        detections = Detections.from_arrays(frame, u[rows], v[rows], fps=1.0 / period, t=t)
        start = float(unix_time[rows[0]])
        out.append(CameraRecording(f"camera{camera_id}", camera_id, scene, detections, start_time=start))
    return tuple(out)


TRIANGULATION_MISS = 0.5
"""m: the farthest any ray may pass from the point triangulated from it, or the moment's
detections are taken to be of different things (a false positive in one of the cameras)."""


def world_rays(recording: CameraRecording) -> np.ndarray:
    """(N, 3) unit world directions from the camera centre through each detection (lens undone)."""
    scene, detections = recording.scene, recording.detections
    u, v = undistort_pixels(scene.camera, detections.u, detections.v)
    direction = unproject(scene, u, v, np.ones(len(detections))) - scene.translation
    return direction / np.linalg.norm(direction, axis=1, keepdims=True)


def triangulate_others(
    recordings: tuple[CameraRecording, ...], camera_id: int, max_miss: float = TRIANGULATION_MISS
) -> np.ndarray:
    """(N, 3): for each detection of camera ``camera_id``, the point where the *other* cameras'
    rays of that moment meet (least squares): each camera with exactly one detection within half
    its frame period of the detection's unix time counts, at least two must, and none of their
    rays may pass farther than ``max_miss`` from the point; NaN rows elsewhere.  A reference for
    the camera's range that owes nothing to its own detections."""
    (target,) = [r for r in recordings if r.camera_id == camera_id]
    when = target.start_time + np.asarray(target.detections.t, float)
    count = when.size
    normal = np.zeros((count, 3, 3))
    rhs = np.zeros((count, 3))
    seen = np.zeros(count, dtype=int)
    used: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    for other in recordings:
        if other.camera_id == camera_id or len(other.detections) == 0:
            continue
        times = other.start_time + np.asarray(other.detections.t, float)
        order = np.argsort(times, kind="stable")
        times = times[order]
        half = 0.5 / other.scene.camera.fps
        first = np.searchsorted(times, when - half, side="left")
        last = np.searchsorted(times, when + half, side="right")
        single = (last - first) == 1
        direction = world_rays(other)[order[np.minimum(first, times.size - 1)]]
        projector = np.eye(3) - direction[:, :, None] * direction[:, None, :]
        normal[single] += projector[single]
        rhs[single] += projector[single] @ other.scene.translation
        seen += single
        used.append((single, direction, other.scene.translation))
    point = np.full((count, 3), np.nan)
    solvable = seen >= 2
    solvable[solvable] = np.abs(np.linalg.det(normal[solvable])) > 1e-12
    point[solvable] = np.linalg.solve(normal[solvable], rhs[solvable][:, :, None])[:, :, 0]
    for single, direction, centre in used:
        offset = point - centre
        along = np.sum(offset * direction, axis=1, keepdims=True)
        miss = np.linalg.norm(offset - along * direction, axis=1)
        point[single & solvable & ~(miss <= max_miss)] = np.nan
    return point
