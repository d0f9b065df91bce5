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
* There is no 3D ground truth, and the six calibrations disagree with each other by 50–100 px
  when one camera's detections are triangulated into another, so the recording is scored in
  each camera's own pixels: detections held out and filled (``bench/bench_mcf4ball.py``).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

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
        out.append(CameraRecording(f"camera{camera_id}", camera_id, scene, detections))
    return tuple(out)
