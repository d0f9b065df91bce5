"""Real 2D detections from calibrated cameras (mcf4ball's layout): loading, errors, and the real data."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from fmograph.camera import distort_pixels, project
from fmograph.errors import InputError
from fmograph.real2d import load_multicam_2d, triangulate_others
from fmograph.smoother.batch import smooth_batch
from fmograph.smoother.plausibility import hovering

REAL = Path(__file__).resolve().parents[2] / "shared/data/real/mcf4ball_tennis_multicam_2d"

K = [2600.0, 0.0, 640.0, 0.0, 2610.0, 512.0, 0.0, 0.0, 1.0]
DISTORTION = [0.02, -0.1, 0.001, 0.0, 0.0]


def _pose_looking_at(centre: np.ndarray, target: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World→camera R, t of a camera at ``centre`` looking at ``target`` (z up in the world)."""
    forward = (target - centre) / np.linalg.norm(target - centre)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    R = np.stack([right, down, forward])
    return R, -R @ centre


CENTRES = {0: [-7.0, 11.0, 4.5], 1: [0.0, 11.0, 4.0], 2: [7.0, 11.0, 4.5], 4: [0.0, -24.5, 3.3]}


def _write_folder(
    root: Path, rows: list[tuple[float, int, float, float]], cameras: tuple[int, ...] = (0, 4)
) -> dict[int, tuple]:
    (root / "camera_calibration_data").mkdir(parents=True)
    poses = {}
    for camera_id in cameras:
        centre = CENTRES[camera_id]
        R, t = _pose_looking_at(np.array(centre), np.array([0.0, -6.0, 0.0]))
        poses[camera_id] = (R, t)
        if camera_id >= 3:  # stored in the far half's tag frame, as mcf4ball's files are
            flip = np.diag([-1.0, -1.0, 1.0])
            stored_centre = flip @ (np.array(centre) - [0.0, -12.8, 0.0])
            R_stored = R @ flip
            t = -R_stored @ stored_centre
            R = R_stored
        data = {"K": K, "d": DISTORTION, "R": R.reshape(-1).tolist(), "t": t.tolist()}
        name = f"camera_param{camera_id + 1}_mar13.json"
        (root / "camera_calibration_data" / name).write_text(json.dumps(data))
    (root / "bag.csv").write_text("".join(f"{t!r},{c},{u},{v}\n" for t, c, u, v in rows))
    return poses


def test_calibrations_give_the_cameras_pose_and_frames_follow_the_gaps(tmp_path: Path) -> None:
    t0 = 1678749885.0
    period = 1.0 / 120.0
    # Camera 0: a frame dropped after the second row, ±0.4 ms jitter; camera 4: three rows.
    rows = [
        (t0, 0, 600.0, 500.0),
        (t0 + period + 0.0004, 0, 601.0, 501.0),
        (t0 + 3 * period - 0.0004, 0, 603.0, 503.0),
        (t0 + 4 * period, 0, 604.0, 504.0),
        (t0 + 0.001, 4, 700.0, 400.0),
        (t0 + 0.001 + period, 4, 701.0, 401.0),
        (t0 + 0.001 + 2 * period, 4, 702.0, 402.0),
    ]
    poses = _write_folder(tmp_path, rows)
    first, far = load_multicam_2d(tmp_path, (0, 4))
    assert first.detections.frame.tolist() == [0, 1, 3, 4]
    # (unix times as doubles resolve 0.2 µs)
    assert np.allclose(first.detections.t, [0.0, period + 0.0004, 3 * period - 0.0004, 4 * period], atol=1e-6)
    assert far.detections.frame.tolist() == [0, 1, 2]
    assert np.isnan(first.detections.depth).all()
    # A world point seen through the loaded scene lands where the file's K [R | t] puts it.
    point = np.array([[1.0, -5.0, 1.2]])
    for recording in (first, far):
        R, t = poses[recording.camera_id]
        camera_point = R @ point[0] + t
        expected = np.array(K).reshape(3, 3) @ (camera_point / camera_point[2])
        u, v, _ = project(recording.scene, point)
        assert np.allclose([u[0], v[0]], expected[:2], atol=1e-6)
        assert np.allclose(recording.scene.gravity, [0.0, 0.0, -9.81])
        assert recording.scene.plane("ground").offset == 0.0
        assert np.allclose(recording.scene.camera.distortion, DISTORTION)
        # distort_pixels is what turns the pinhole pixel into the lens' pixel for the detector.
        assert distort_pixels(recording.scene.camera, u, v)[0][0] != pytest.approx(u[0], abs=1e-9)


def _pixel(R: np.ndarray, t: np.ndarray, point: np.ndarray) -> tuple[float, float]:
    """Where a camera with world→camera R, t and the file's K and lens sees a world point."""
    camera_point = R @ point + t
    u, v = (np.array(K).reshape(3, 3) @ (camera_point / camera_point[2]))[:2]
    fx, fy, cx, cy = K[0], K[4], K[2], K[5]
    x, y = (u - cx) / fx, (v - cy) / fy
    k1, k2, p1, p2, k3 = DISTORTION
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2**2 + k3 * r2**3
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return float(fx * xd + cx), float(fy * yd + cy)


def test_the_other_cameras_triangulate_each_detection_of_one(tmp_path: Path) -> None:
    """Four cameras film a flight at 120 Hz, their clocks' first rows apart; camera 4 is scored
    against the point cameras 0–2 see at its moments.  A second detection in a camera's frame (a
    false positive) takes that camera out of the moment; one camera left is not enough."""
    t0, period = 1678749885.0, 1.0 / 120.0
    flight = [np.array([-2.0 + 0.5 * k, -8.0 + 0.4 * k, 1.5 + 0.1 * k - 0.02 * k * k]) for k in range(6)]
    poses = {c: _pose_looking_at(np.array(CENTRES[c]), np.array([0.0, -6.0, 0.0])) for c in (0, 1, 2, 4)}
    rows = []
    for camera_id in (0, 1, 2, 4):
        R, t = poses[camera_id]
        lag = 0.0007 * camera_id  # within half a period: the same moment
        first = 1 if camera_id == 2 else 0  # camera 2's clock starts a frame later
        for k in range(first, 6):
            if camera_id == 1 and k >= 4:
                continue  # camera 1 loses the ball: from frame 4 only camera 0 and 2 see it
            rows.append((t0 + k * period + lag, camera_id, *_pixel(R, t, flight[k])))
    rows.append((t0 + 3 * period + 0.003, 2, 50.0, 60.0))  # a false positive beside the ball
    rows.append((t0 + 5 * period + 0.002, 0, 50.0, 60.0))
    _write_folder(tmp_path, rows, cameras=(0, 1, 2, 4))
    recordings = load_multicam_2d(tmp_path, (0, 1, 2, 4))
    assert recordings[2].start_time == pytest.approx(t0 + period + 0.0014)
    reference = triangulate_others(recordings, 4)
    # frame 0: cameras 0 and 1 (camera 2 not yet); 1, 2, 4: 0–2; 3: 0 and 1 (camera 2 sees two)
    for k in (0, 1, 2, 3, 4):
        assert np.allclose(reference[k], flight[k], atol=1e-6), k
    assert np.isnan(reference[5]).all()  # camera 0 sees two things, camera 1 nothing: only camera 2


def test_a_ray_that_misses_the_others_point_voids_the_moment(tmp_path: Path) -> None:
    t0 = 1678749885.0
    point, elsewhere = np.array([1.0, -6.0, 1.0]), np.array([1.0, -6.0, 3.0])
    rows = []
    for camera_id in (0, 1, 2, 4):
        R, t = _pose_looking_at(np.array(CENTRES[camera_id]), np.array([0.0, -6.0, 0.0]))
        rows.append((t0, camera_id, *_pixel(R, t, elsewhere if camera_id == 2 else point)))
        rows.append((t0 + 0.01, camera_id, *_pixel(R, t, point)))
    _write_folder(tmp_path, rows, cameras=(0, 1, 2, 4))
    recordings = load_multicam_2d(tmp_path, (0, 1, 2, 4))
    reference = triangulate_others(recordings, 4)
    assert np.isnan(reference[0]).all()  # camera 2 saw something 2 m above what 0 and 1 saw
    assert np.allclose(reference[1], point, atol=1e-6)
    assert np.allclose(triangulate_others(recordings, 4, max_miss=5.0)[0], point, atol=1.5)


def test_bad_files_name_the_file_line_and_field(tmp_path: Path) -> None:
    _write_folder(tmp_path, [(1.0, 0, 1.0, 2.0), (1.01, 0, "x", 2.0)])
    with pytest.raises(InputError) as error:
        load_multicam_2d(tmp_path, (0,))
    assert "bag.csv:2" in str(error.value) and "'u'" in str(error.value)
    (tmp_path / "bag.csv").write_text("1.0,0,1.0,2.0\n1.01,0,1.5,2.5\n")
    calibration = tmp_path / "camera_calibration_data" / "camera_param1_mar13.json"
    calibration.write_text(json.dumps({"K": K, "d": DISTORTION, "R": [1.0, 0.0], "t": [0.0, 0.0, 0.0]}))
    with pytest.raises(InputError) as error:
        load_multicam_2d(tmp_path, (0,))
    assert "camera_param1_mar13.json" in str(error.value) and "'R'" in str(error.value)


@pytest.mark.real
@pytest.mark.skipif(not (REAL / "bag.csv").is_file(), reason="../shared/data/real/mcf4ball… is absent")
def test_the_real_recording_loads_and_no_track_hovers() -> None:
    recordings = load_multicam_2d(REAL)
    assert [len(r.detections) for r in recordings] == [1819, 1815, 1651, 4075, 4426, 3701]
    for recording in recordings:
        assert 3.0 < recording.scene.translation[2] < 5.0  # cameras on poles above the court
        assert recording.scene.camera.fps == pytest.approx(120.0, abs=0.5)
    # Camera 2 from 24 s to 28 s: the ball flying towards the camera.  The other cameras' rays meet
    # at most of its detections, 26 → 13 m away (it was once taken for a still false positive: the
    # depthless solve put it by the lens, where it hovered).
    detections, scene = recordings[2].detections, recordings[2].scene
    inside = (detections.t > 24.0) & (detections.t < 28.0)
    reference = triangulate_others(recordings, 2)[inside]
    seen = np.isfinite(reference[:, 0])
    assert np.mean(seen) > 0.8
    distance = np.linalg.norm(reference[seen] - scene.translation, axis=1)
    assert distance.min() > 10.0 and distance.max() < 30.0
    track = smooth_batch(detections.subset(np.flatnonzero(inside)), scene)
    for track_id in np.unique(track.track_id):
        rows = track.track_id == track_id
        assert not hovering(track.t[rows], track.position[rows], 9.81, scene.planes, scene.ball.radius).any()
