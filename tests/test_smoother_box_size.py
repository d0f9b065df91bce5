"""The ball's apparent diameter from streaked boxes, and the range bound a box gives."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import simulated_case

from fmograph.camera import apparent_radius_px, project
from fmograph.smoother.box_size import (
    MIN_DIAMETER_PX,
    MIN_EXPOSURE_ROWS,
    destreaked_diameter,
    pixel_velocity,
    streak_exposure,
)
from fmograph.smoother.setup import BOX_SIDE_SLACK_PX, MIN_RANGE_FRACTION, box_min_depth

FPS = 60.0


def _streaked_boxes(
    seed: int, exposure: float, count: int = 60
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(t, uv, box_wh, true diameter) of a ball crossing the image on a curve, boxes streaked."""
    rng = np.random.default_rng(seed)
    t = np.arange(count) / FPS
    uv = np.column_stack([200 + 900 * t - 300 * t**2, 100 + 150 * t + 400 * t**2])
    velocity = np.column_stack([900 - 600 * t, 150 + 800 * t])
    diameter = np.linspace(14.0, 6.0, count)
    box = diameter[:, None] + np.abs(velocity) * exposure + rng.normal(0.0, 0.3, (count, 2))
    return t, uv, box, diameter


def test_pixel_velocity_is_the_central_difference_one_sided_at_ends_and_gaps() -> None:
    t = np.array([0.0, 1.0, 2.0, 3.0, 10.0]) / FPS
    uv = np.column_stack([10.0 * np.arange(5), 5.0 * np.arange(5) ** 2])
    velocity = pixel_velocity(t, uv)
    np.testing.assert_allclose(velocity[1], [10 * FPS, (20 - 0) / 2 * FPS])
    np.testing.assert_allclose(velocity[0], [10 * FPS, 5 * FPS])  # forward only
    np.testing.assert_allclose(velocity[3], [10 * FPS, (45 - 20) * FPS])  # the next row is 7 frames on
    assert np.all(np.isnan(velocity[4]))  # no neighbour within MAX_VELOCITY_GAP
    assert np.all(np.isnan(pixel_velocity(t[:1], uv[:1])))


@pytest.mark.parametrize("exposure", [0.0, 0.25 / FPS, 0.5 / FPS, 0.9 / FPS])
def test_the_exposure_is_read_from_the_boxes_elongation(exposure: float) -> None:
    t, uv, box, diameter = _streaked_boxes(0, exposure)
    velocity = pixel_velocity(t, uv)
    fitted = streak_exposure(box, velocity, 1.0 / FPS)
    assert fitted == pytest.approx(exposure, abs=0.03 / FPS)
    recovered = destreaked_diameter(box, velocity, fitted)
    assert np.median(np.abs(recovered / diameter - 1.0)) < 0.05
    if exposure > 0:
        # The smaller side alone overstates the diameter by the streak.
        assert np.median(np.min(box, axis=1) / diameter) > 1.0 + 0.5 * np.median(
            np.min(np.abs(velocity), axis=1) * exposure / diameter
        )


def test_too_few_elongation_rows_fit_no_exposure_and_unknown_boxes_stay_unknown() -> None:
    t, uv, box, _ = _streaked_boxes(1, 0.5 / FPS, count=MIN_EXPOSURE_ROWS - 1)
    assert streak_exposure(box, pixel_velocity(t, uv), 1.0 / FPS) == 0.0
    box = np.array([[np.nan, 5.0], [8.0, 6.0], [3.0, 3.0]])
    velocity = np.array([[100.0, 0.0], [np.nan, np.nan], [2000.0, 2000.0]])
    diameter = destreaked_diameter(box, velocity, 0.5 / FPS)
    assert np.isnan(diameter[0])
    assert diameter[1] == 6.0  # no velocity: the smaller side
    assert diameter[2] == MIN_DIAMETER_PX  # a streak longer than the box: floored


def test_the_exposure_is_capped_at_the_frame_period() -> None:
    t, uv, box, _ = _streaked_boxes(2, 2.0 / FPS)
    assert streak_exposure(box, pixel_velocity(t, uv), 1.0 / FPS) == pytest.approx(1.0 / FPS)


@pytest.mark.parametrize("scenario", ["1", "2", "rally"])
def test_destreaked_boxes_measure_the_simulated_balls_diameter(scenario: str) -> None:
    """The simulator's boxes bound the disc swept over the exposure: their smaller side
    overstates the diameter (by 12–90 %, median), the streak taken out it is within 10 %."""
    shot, detections, labels = simulated_case(scenario, 0)
    rows = np.flatnonzero(labels.is_true)
    frames = np.asarray(detections.frame)[rows]
    z = project(shot.scene, shot.flight.position[frames])[2]
    diameter = 2.0 * apparent_radius_px(shot.scene, z)
    box = np.column_stack([np.asarray(detections.w)[rows], np.asarray(detections.h)[rows]])
    uv = np.column_stack([np.asarray(detections.u)[rows], np.asarray(detections.v)[rows]])
    velocity = pixel_velocity(frames / FPS, uv)
    exposure = streak_exposure(box, velocity, 1.0 / FPS)
    assert exposure == pytest.approx(0.5 / FPS, rel=0.2)  # the simulator's shutter
    raw = np.median(np.min(box, axis=1) / diameter)
    destreaked = np.median(destreaked_diameter(box, velocity, exposure) / diameter)
    assert raw > 1.1
    assert abs(destreaked - 1.0) < min(0.1, 0.5 * (raw - 1.0))


def test_a_box_bounds_the_range_from_below_with_slack_for_a_few_pixels() -> None:
    focal, radius = 500.0, 0.03
    assert box_min_depth(float("nan"), focal, radius) == 0.0
    assert box_min_depth(0.0, focal, radius) == 0.0
    expected = MIN_RANGE_FRACTION * focal * 2 * radius / (10.0 + BOX_SIDE_SLACK_PX)
    assert box_min_depth(10.0, focal, radius) == pytest.approx(expected)
    # A one-pixel box of a far ball (noise) does not claim the ball is farther than it can be seen.
    assert box_min_depth(1.0, focal, radius) == pytest.approx(0.5 * MIN_RANGE_FRACTION * focal * 2 * radius)
