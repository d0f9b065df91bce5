"""Measurement preparation: which depths the smoothers may use."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from conftest import simulated_case

from fmograph.camera import PixelBackground, background_depth
from fmograph.model import Plane
from fmograph.smoother import smooth
from fmograph.smoother.options import SmootherOptions
from fmograph.smoother.setup import BEYOND_SURFACE_SIGMAS, beyond_surface, prepare_measurements

SENSOR_NO_DATA = 65.535  # a 16-bit millimetre depth image's largest value


def test_a_depth_behind_the_surface_is_no_reading_of_the_ball_or_the_surface() -> None:
    options = SmootherOptions()
    surface = np.array([12.0, 12.0, 12.0, 12.0, np.nan])
    sigma = options.depth_sigma_base + options.depth_sigma_per_m2 * 12.0**2
    depth = np.array([
        11.0,  # the ball in front of the wall
        12.0 + 0.9 * BEYOND_SURFACE_SIGMAS * sigma,  # a bleed to the wall, within its noise
        12.0 + 1.1 * BEYOND_SURFACE_SIGMAS * sigma,  # behind the wall
        np.nan,
        SENSOR_NO_DATA,  # no surface behind the pixel: nothing is ruled out
    ])  # fmt: skip
    np.testing.assert_array_equal(beyond_surface(depth, surface, options), [False, False, True, False, False])


def test_only_depths_behind_the_court_are_dropped() -> None:
    shot, detections, _ = simulated_case("1", 0)
    behind = background_depth(shot.scene, detections.u, detections.v)
    rows = np.flatnonzero(detections.has_depth & np.isfinite(behind))[::3]
    depth = np.asarray(detections.depth, dtype=float).copy()
    depth[rows] = SENSOR_NO_DATA
    meas = prepare_measurements(replace(detections, depth=depth), shot.scene, SmootherOptions())
    assert meas.depth_discarded is not None
    np.testing.assert_array_equal(np.flatnonzero(meas.depth_discarded), rows)
    assert not np.isfinite(meas.depth[rows]).any() and not np.isfinite(meas.depth_sigma[rows]).any()
    kept = np.setdiff1d(np.flatnonzero(detections.has_depth), rows)
    np.testing.assert_array_equal(meas.depth[kept], np.asarray(detections.depth)[kept])
    assert prepare_measurements(detections, shot.scene, SmootherOptions()).depth_discarded is None


def test_the_online_smoothers_pixel_background_is_background_depth() -> None:
    shot, _, _ = simulated_case("1", 0)
    box = np.array([[1.0, 3.0, 0.7], [5.0, 8.0, 0.8]])
    table = Plane("table", np.array([0.0, 0.0, 1.0]), 0.76, extent=box)
    rng = np.random.default_rng(1)
    u, v = rng.uniform(-50, 1330, 2000), rng.uniform(-50, 770, 2000)
    for scene in (shot.scene, replace(shot.scene, planes=(*shot.scene.planes, table))):
        expected = background_depth(scene, u, v)
        pixel = PixelBackground(scene)
        np.testing.assert_allclose([pixel(a, b) for a, b in zip(u, v, strict=True)], expected, rtol=1e-12)
    on_table = background_depth(replace(scene, planes=(table,)), u, v)
    assert np.any(np.isclose(expected, on_table))  # some pixels meet the table, with its edges


@pytest.mark.parametrize("mode", ["batch", "online"])
def test_a_sensors_no_data_depth_leaves_the_track_of_the_pixels(mode: str) -> None:
    """Every depth at the sensor's "no data" value: the track is the one of the same detections
    without depth (before, the online smoother seeded behind the front wall and found no track),
    and every accepted detection says its depth was dropped.  The online smoother without depth
    outputs only the states its boxes allow (its windows' ranges slide into the camera:
    ``TrackWindow._plausible``), the batch smoother nearly every frame."""
    shot, detections, _ = simulated_case("1", 0)
    no_data = replace(detections, depth=np.full(len(detections), SENSOR_NO_DATA))
    pixels = replace(detections, depth=np.full(len(detections), np.nan))
    with_no_data = smooth(no_data, shot.scene, mode=mode)
    without = smooth(pixels, shot.scene, mode=mode)
    coverage = 0.8 if mode == "batch" else 0.1
    assert len(with_no_data) == len(without) > coverage * shot.in_view.sum()
    np.testing.assert_allclose(with_no_data.position, without.position, atol=1e-9)
    verdicts = with_no_data.verdicts
    assert verdicts is not None and verdicts.accepted.sum() > coverage * shot.in_view.sum()
    assert not verdicts.depth_accepted.any()
    assert set(verdicts.reason[verdicts.accepted]) == {"depth_only"}
