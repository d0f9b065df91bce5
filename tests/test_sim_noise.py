"""The detector-noise model's empirical rates match its parameters."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from fmograph.camera import project, surface_depth
from fmograph.model import Ball
from fmograph.sim.court import depth_behind, racquetball_scene
from fmograph.sim.noise import (
    BALL,
    CLUTTER,
    DISTRACTOR,
    NoiseParams,
    depth_missing_probability,
    depth_sigma,
    detection_probability,
    detections_from_truth,
    exposure_sweep,
)
from fmograph.sim.physics import Launch
from fmograph.sim.scenarios import make_scenario, simulate_shot

T3_MEDIAN_ABS = 0.7648923284  # median of |t| for Student-t with 3 degrees of freedom


def _tolerance(rate: float, trials: int) -> float:
    """Five binomial standard deviations."""
    return 5.0 * np.sqrt(max(rate * (1 - rate), 1e-6) / trials) + 1e-9


@pytest.fixture(scope="module")
def still_shot():
    """A ball hanging still 6 m from the camera for 40 s: no blur, constant size, 2401 frames."""
    scene = racquetball_scene()
    still = replace(scene, gravity=np.zeros(3), ball=Ball(drag_coefficient=0.0))
    return simulate_shot(still, Launch([3.0, 5.5, 1.5], [0.0, 0.0, 0.0]), 40.0, exposure=0.0)


@pytest.fixture(scope="module")
def still_detections(still_shot):
    params = NoiseParams(clutter_rate=0.3, distractor_rate=0.2, depth_bleed=0.1)
    detections, labels = detections_from_truth(still_shot, params, seed=11)
    return params, detections, labels


def test_miss_rate_matches_the_detection_probability(still_shot, still_detections) -> None:
    params, _, labels = still_detections
    sweep = exposure_sweep(still_shot)
    expected = detection_probability(params, sweep.streak_px, sweep.radius_px, still_shot.occluded_fraction)
    assert np.allclose(expected, expected[0]) and 0.9 < expected[0] < 0.97
    frames = len(still_shot.flight)
    detected = labels.counts["true_detections"] / frames
    assert abs(detected - expected[0]) < _tolerance(expected[0], frames)
    assert labels.counts["frames_missed"] + labels.counts["true_detections"] == frames


def test_false_positive_rates_match(still_shot, still_detections) -> None:
    params, _, labels = still_detections
    frames = len(still_shot.flight)
    clutter = np.sum(labels.source == CLUTTER) / frames
    distractors = np.sum(labels.source == DISTRACTOR) / frames
    for observed, rate in ((clutter, params.clutter_rate), (distractors, params.distractor_rate)):
        assert observed == pytest.approx(rate, abs=5 * np.sqrt(rate / frames))  # Poisson: var = rate
    assert np.all(labels.is_true == (labels.source == BALL))
    assert not np.any(labels.depth_outlier[~labels.is_true])


def test_depth_missing_and_bleed_rates_match(still_shot, still_detections) -> None:
    params, detections, labels = still_detections
    true_rows = labels.is_true
    n = int(true_rows.sum())
    missing = np.mean(~np.isfinite(detections.depth[true_rows]))
    assert abs(missing - params.depth_missing) < _tolerance(params.depth_missing, n)
    with_depth = true_rows & np.isfinite(detections.depth)
    bleed = np.mean(labels.depth_outlier[with_depth])
    assert abs(bleed - params.depth_bleed) < _tolerance(params.depth_bleed, int(with_depth.sum()))
    # Bled depths report the wall behind the ball, metres beyond it.
    position = still_shot.flight.position[0]
    behind = depth_behind(still_shot.scene, position[None])[0]
    bled = detections.depth[labels.depth_outlier]
    assert np.allclose(bled, behind, atol=5 * depth_sigma(params, behind))
    assert behind > surface_depth(still_shot.scene, position[None])[0] + 3.0


def test_depth_noise_sigma_matches(still_shot, still_detections) -> None:
    params, detections, labels = still_detections
    clean = labels.is_true & ~labels.depth_outlier & np.isfinite(detections.depth)
    truth = surface_depth(still_shot.scene, still_shot.flight.position[:1])[0]
    errors = detections.depth[clean] - truth
    expected = float(depth_sigma(params, truth))
    assert np.std(errors) == pytest.approx(expected, rel=0.12)
    assert abs(np.mean(errors)) < 5 * expected / np.sqrt(errors.size)


def test_pixel_noise_is_student_t_with_its_scale(still_shot, still_detections) -> None:
    params, detections, labels = still_detections
    u, v, _ = project(still_shot.scene, still_shot.flight.position[:1])
    du = detections.u[labels.is_true] - u[0]
    dv = detections.v[labels.is_true] - v[0]
    for error in (du, dv):
        assert np.median(np.abs(error)) / T3_MEDIAN_ABS == pytest.approx(params.pixel_sigma, rel=0.12)
    # Heavy tails: far more 5σ errors than a Gaussian would give (≈ 6e-7).
    assert np.mean(np.abs(du) > 5 * params.pixel_sigma) > 0.003


def test_blur_small_size_and_occlusion_lower_detection_probability() -> None:
    params = NoiseParams()
    streak = np.array([0.0, 20.0, 40.0, 120.0])
    p_blur = detection_probability(params, streak, 5.0, 0.0)
    assert np.all(np.diff(p_blur) < 0)
    assert p_blur[2] == pytest.approx(0.5 * p_blur[0], rel=0.01)
    p_size = detection_probability(params, 0.0, np.array([4.0, 1.0, 0.5]), 0.0)
    assert np.all(np.diff(p_size) < 0) and p_size[1] == pytest.approx(0.5 * (1 - params.miss_rate))
    p_hidden = detection_probability(params, 0.0, 5.0, np.array([0.0, 0.5, 0.9]))
    assert p_hidden[1] == pytest.approx(0.5 * p_hidden[0]) and p_hidden[2] == 0.0


def test_hidden_frames_are_missed_and_partly_hidden_ones_biased() -> None:
    shot = make_scenario("3", 1)
    detections, labels = detections_from_truth(shot, seed=3)
    true_frames = detections.frame[labels.is_true]
    hidden = np.flatnonzero(shot.occluded_fraction >= NoiseParams().full_occlusion)
    assert hidden.size and not np.isin(hidden, true_frames).any()
    assert labels.counts["frames_fully_hidden"] == int(np.sum(shot.in_view[hidden]))
    # With no pixel noise the partly hidden ball is reported at its visible part's centroid.
    exact = NoiseParams(pixel_sigma=0.0, pixel_sigma_per_streak_px=0.0, miss_rate=0.0, occlusion_power=0.0,
                        small_radius_px=0.0, blur_half_px=1e9)
    detections, labels = detections_from_truth(shot, exact, seed=3)
    rows = labels.is_true & np.isin(detections.frame, np.flatnonzero(shot.occluded_fraction > 0.1))
    sweep = exposure_sweep(shot)
    frames = detections.frame[rows]
    expected = sweep.box_centre[frames] + shot.visible_centre[frames] - sweep.centre_px[frames]
    assert rows.any()
    assert np.allclose(detections.u[rows], expected[:, 0]) and np.allclose(detections.v[rows], expected[:, 1])


def test_same_seed_same_detections_and_sorted_rows() -> None:
    shot = make_scenario("2", 0)
    first, first_labels = detections_from_truth(shot, seed=4)
    second, _ = detections_from_truth(shot, seed=4)
    other, _ = detections_from_truth(shot, seed=5)
    assert np.array_equal(first.u, second.u) and np.array_equal(first.frame, second.frame)
    assert not (len(first) == len(other) and np.array_equal(first.u, other.u))
    assert np.all(np.diff(first.frame) >= 0)
    assert len(first_labels) == len(first)
    assert np.all(first.w > 0) and np.all(first.h > 0)
    assert np.allclose(first.t, first.frame / shot.fps)


def test_invalid_noise_parameters_are_refused() -> None:
    with pytest.raises(ValueError):
        NoiseParams(depth_missing=1.5)
    with pytest.raises(ValueError):
        NoiseParams(blur_half_px=0.0)


def test_rows_with_depth_report_the_sigma_of_the_depth_they_measured() -> None:
    shot = make_scenario("2", 0)
    assert detections_from_truth(shot, seed=1)[0].depth_sigma is None  # off by default
    params = NoiseParams(report_depth_sigma=True, clutter_rate=0.5)
    detections, labels = detections_from_truth(shot, params, seed=1)
    assert detections.depth_sigma is not None
    has = np.isfinite(detections.depth)
    assert np.any(has & labels.is_true) and np.any(has & ~labels.is_true)
    np.testing.assert_allclose(detections.depth_sigma[has], depth_sigma(params, detections.depth[has]))
    assert np.all(np.isnan(detections.depth_sigma[~has]))
    # Only the σ column is new: the depths themselves are those drawn without it.
    plain, _ = detections_from_truth(shot, replace(params, report_depth_sigma=False), seed=1)
    np.testing.assert_array_equal(plain.depth, detections.depth)


def test_sensor_dropout_loses_small_and_blurred_balls_like_the_renderer() -> None:
    params = NoiseParams(depth_dropout="sensor")
    sensor = params.sensor
    # (streak px, radius px): a sharp large ball, a blurred one, a streak past the cap, one too small.
    streak, radius = np.array([0.0, 10.0, 400.0, 0.0]), np.array([5.0, 5.0, 5.0, 1.4])
    probability = depth_missing_probability(params, streak, radius)
    blurred = sensor.ball_dropout_base + sensor.ball_dropout_per_blur * 1.0
    np.testing.assert_allclose(probability, [sensor.ball_dropout_base, blurred, sensor.ball_dropout_max, 1.0])
    np.testing.assert_allclose(depth_missing_probability(NoiseParams(), streak, radius), 0.25)

    shot = make_scenario("1", 0)
    uniform, uniform_labels = detections_from_truth(shot, seed=3)
    dropped, labels = detections_from_truth(shot, params, seed=3)
    # Only depth changes: the same rows, fewer depths, none on a ball under the minimum diameter.
    np.testing.assert_array_equal(dropped.u, uniform.u)
    true_rows = labels.is_true
    kept = np.sum(np.isfinite(dropped.depth[true_rows]))
    assert kept < np.sum(np.isfinite(uniform.depth[uniform_labels.is_true]))
    diameter = 2.0 * exposure_sweep(shot).radius_px[dropped.frame]
    assert not np.any(np.isfinite(dropped.depth) & true_rows & (diameter < sensor.ball_min_diameter_px))
    with pytest.raises(ValueError, match="depth_dropout"):
        NoiseParams(depth_dropout="random")  # type: ignore[arg-type]
