"""A track that hovers is no ball in flight: the pure test, and the batch and online smoothers' use of it."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import make_floor_scene, make_parabola_truth, simulated_case

from fmograph.camera import project, surface_depth
from fmograph.model import Detections, Plane
from fmograph.smoother.batch import smooth_batch
from fmograph.smoother.online import OnlineSmoother, smooth_online
from fmograph.smoother.plausibility import HOVER_SECONDS, hovering

G = 9.81
FLOOR = (Plane("floor", np.array([0.0, 0.0, 1.0]), 0.0),)
RADIUS = 0.03


def _times(seconds: float, fps: float = 60.0) -> np.ndarray:
    return np.arange(round(seconds * fps)) / fps


def test_a_vertical_throw_through_its_apex_is_not_hovering() -> None:
    # The slowest free flight there is: straight up and down, 1 s centred on the apex.
    t = _times(1.0)
    height = 2.0 + 0.5 * G * 0.25 - 0.5 * G * (t - 0.5) ** 2
    position = np.stack([np.zeros_like(t), np.zeros_like(t), height], axis=1)
    assert not hovering(t, position, G, FLOOR, RADIUS).any()


def test_a_point_held_in_mid_air_hovers_and_only_where_it_stays() -> None:
    t = _times(2.0)
    position = np.tile([1.0, 2.0, 1.5], (t.size, 1))
    # It sits still for the first 1.2 s, then falls freely.
    falling = t > 1.2
    position[falling, 2] -= 0.5 * G * (t[falling] - 1.2) ** 2
    flagged = hovering(t, position, G, FLOOR, RADIUS)
    assert flagged[t < 1.1].all()
    assert not flagged[t > 1.5].any()


def test_drifting_slowly_hovers_too_but_a_short_stay_does_not() -> None:
    t = _times(1.0)
    drifting = np.stack([0.05 * t, np.zeros_like(t), np.full_like(t, 1.0)], axis=1)  # 5 cm/s
    assert hovering(t, drifting, G, FLOOR, RADIUS).all()
    short = _times(0.8 * HOVER_SECONDS)
    assert not hovering(short, np.tile([0.0, 0.0, 1.0], (short.size, 1)), G, FLOOR, RADIUS).any()


def test_a_ball_resting_on_a_plane_is_not_hovering() -> None:
    t = _times(1.0)
    resting = np.tile([0.0, 0.0, RADIUS + 0.01], (t.size, 1))
    assert not hovering(t, resting, G, FLOOR, RADIUS).any()
    # The same height over a table's edge, where there is no surface to rest on.
    extent = np.array([[1.0, 1.0, -1.0], [2.0, 2.0, 1.0]])
    table = (Plane("table", np.array([0.0, 0.0, 1.0]), 0.0, extent=extent),)
    assert hovering(t, resting, G, table, RADIUS).all()


def test_windows_are_by_time_so_dropped_frames_do_not_shorten_them() -> None:
    t = _times(1.0)[::7]  # a detection every 7th frame
    position = np.tile([0.0, 0.0, 1.0], (t.size, 1))
    assert hovering(t, position, G, FLOOR, RADIUS).all()


def _flight_then_lamp() -> tuple[object, object, Detections, np.ndarray]:
    """A 1.5 s flight, then a lamp-like blob at a fixed pixel, 4 m away, for 1.5 s (with depths)."""
    scene = make_floor_scene()
    truth = make_parabola_truth(scene, np.array([-1.0, -0.5, 4.0]), np.array([2.0, -2.0, 0.5]), 90)
    u, v, _ = project(scene, truth.position)
    lamp_frames = np.arange(100, 190)
    lamp_u = 900.0 + 0.3 * np.sin(lamp_frames)  # detector jitter
    lamp_v = 200.0 + 0.3 * np.cos(lamp_frames)
    frame = np.concatenate([truth.frame, lamp_frames])
    depth = np.concatenate([surface_depth(scene, truth.position), np.full(lamp_frames.size, 4.0)])
    detections = Detections.from_arrays(
        frame, np.concatenate([u, lamp_u]), np.concatenate([v, lamp_v]), fps=scene.camera.fps, depth=depth
    )
    return scene, truth, detections, lamp_frames


@pytest.mark.parametrize("mode", ["batch", "online lagged", "online filtered"])
def test_a_static_false_positive_is_dropped_and_the_ball_kept(mode: str) -> None:
    # With depth the blob sits still.  (Without depth the smoother explains a still pixel as a
    # ball flying straight away along its ray, which does not hover: not this test's case.)
    scene, truth, detections, lamp_frames = _flight_then_lamp()
    if mode == "batch":
        track = smooth_batch(detections, scene)
        lamp_rows_allowed = 0
    else:
        track = smooth_online(detections, scene, online_output=mode.split()[1])
        # Online, the hypothesis' first frames are output before 0.5 s of hovering can be seen.
        lamp_rows_allowed = 8
    lamp_rows = np.arange(truth.frame.size, len(detections))
    assert np.isin(track.frame, lamp_frames).sum() <= lamp_rows_allowed
    assert (track.verdicts.reason[lamp_rows] == "not_ballistic").mean() > 0.9
    assert track.verdicts.accepted[: truth.frame.size].mean() > 0.95
    rows = np.isin(track.frame, truth.frame)
    truth_rows = np.searchsorted(truth.frame, track.frame[rows])
    assert np.median(np.linalg.norm(track.position[rows] - truth.position[truth_rows], axis=1)) < 0.05


def test_online_seeds_no_tentative_on_the_still_spot() -> None:
    # After the hovering track ends, the blob keeps being detected: no second track starts on it.
    scene, _, detections, lamp_frames = _flight_then_lamp()
    smoother = OnlineSmoother(scene)
    tracks_on_lamp = set()
    for frame in range(int(detections.frame[-1]) + 1):
        rows = np.flatnonzero(detections.frame == frame)
        estimate = smoother.update(frame, frame / scene.camera.fps, detections.subset(rows))
        if frame in lamp_frames and estimate.track >= 0 and estimate.accepted_index >= 0:
            tracks_on_lamp.add(estimate.track)
    assert smoother.hovering_states > 0
    assert len(tracks_on_lamp) == 1


@pytest.mark.parametrize("mode", ["batch", "online"])
def test_simulated_flights_never_hover(mode: str) -> None:
    # Rallies stop, turn and bounce: none of it may read as hovering.
    for scenario, seed in (("rally", 0), ("1", 1), ("5", 0)):
        shot, detections, _ = simulated_case(scenario, seed)
        track = (
            smooth_batch(detections, shot.scene) if mode == "batch" else smooth_online(detections, shot.scene)
        )
        assert "not_ballistic" not in track.verdicts.counts(), (scenario, seed)
