"""Robust ball depth in a box: the ball's own cluster, never the wall behind it."""

from __future__ import annotations

import numpy as np
import pytest

from fmograph.camera import apparent_radius_px, surface_depth
from fmograph.depth import StereoNoise, nanmedian_first_axis, sample_depth, valid_depth_mask
from fmograph.model import Camera, Detections, Scene

RADIUS = 0.028575


@pytest.fixture
def scene() -> Scene:
    return Scene(camera=Camera(640, 384, 500.0, 500.0, 320.0, 192.0))


def ray_cast_sphere(scene: Scene, centre_cam: np.ndarray, wall_depth: float) -> np.ndarray:
    """Exact z-depth image of a sphere in front of a fronto-parallel wall (pixel centres)."""
    cam = scene.camera
    rows, cols = np.mgrid[0 : cam.height, 0 : cam.width] + 0.5
    rays = np.stack([(cols - cam.cx) / cam.fx, (rows - cam.cy) / cam.fy, np.ones(cols.shape)], -1)
    # |t·d − c|² = r²  →  t²|d|² − 2t(d·c) + |c|² − r² = 0; t is the z-depth because d_z = 1.
    a = np.sum(rays**2, -1)
    b = rays @ centre_cam
    c = centre_cam @ centre_cam - scene.ball.radius**2
    disc = b**2 - a * c
    with np.errstate(invalid="ignore"):
        near = (b - np.sqrt(disc)) / a
    return np.where(disc > 0, near, wall_depth)


def ball_box(scene: Scene, centre_cam: np.ndarray, scale: float = 1.3) -> tuple[float, float, float, float]:
    cam = scene.camera
    u = cam.fx * centre_cam[0] / centre_cam[2] + cam.cx
    v = cam.fy * centre_cam[1] / centre_cam[2] + cam.cy
    radius = float(apparent_radius_px(scene, centre_cam[2]))
    return u, v, 2 * scale * radius, 2 * scale * radius


def test_cluster_gives_surface_depth_not_wall(scene: Scene) -> None:
    centre = np.array([0.3, -0.1, 4.0])
    image = ray_cast_sphere(scene, centre, wall_depth=8.0)
    u, v, w, h = ball_box(scene, centre, scale=1.6)  # a loose box: much of it is wall
    depth, sigma = sample_depth(image, u, v, w, h, scene)
    expected = surface_depth(scene, centre[None])[0]
    assert depth[0] == pytest.approx(expected, abs=0.004)
    assert 0 < sigma[0] < 0.1


def test_wall_behind_rejected_when_ball_missing_from_depth(scene: Scene) -> None:
    # A fast ball the stereo matcher missed: the box holds only the wall 4 m behind.
    image = np.full((384, 640), 8.0)
    u, v, w, h = ball_box(scene, np.array([0.0, 0.0, 4.0]))
    depth, sigma = sample_depth(image, u, v, w, h, scene)
    assert np.isnan(depth[0]) and np.isnan(sigma[0])
    # The paper's centre pixel reads the wall.
    centre, centre_sigma = sample_depth(image, u, v, w, h, scene, method="centre")
    assert centre[0] == pytest.approx(8.0)
    assert centre_sigma[0] == pytest.approx(StereoNoise().sigma(8.0))


def test_nearest_plausible_cluster_wins_over_nearby_wall(scene: Scene) -> None:
    centre = np.array([0.0, 0.0, 4.0])
    image = ray_cast_sphere(scene, centre, wall_depth=4.25)  # the ball 25 cm in front of the wall
    u, v, w, h = ball_box(scene, centre, scale=1.4)
    depth, _ = sample_depth(image, u, v, w, h, scene)
    assert depth[0] == pytest.approx(surface_depth(scene, centre[None])[0], abs=0.005)


def test_implausible_near_specks_skipped(scene: Scene) -> None:
    centre = np.array([0.0, 0.0, 5.0])
    image = ray_cast_sphere(scene, centre, wall_depth=9.0)
    u, v, w, h = ball_box(scene, centre, scale=1.5)
    image[int(v), int(u - w / 2) + 1] = 1.0  # a single flying-pixel artefact near the camera
    image[int(v) + 1, int(u - w / 2) + 1] = 1.02
    depth, _ = sample_depth(image, u, v, w, h, scene)
    assert depth[0] == pytest.approx(surface_depth(scene, centre[None])[0], abs=0.006)


@pytest.mark.parametrize("hole", [np.nan, 0.0, np.inf, -np.inf, -1.0])
def test_holes_are_ignored(scene: Scene, hole: float) -> None:
    centre = np.array([-0.2, 0.1, 3.0])
    image = ray_cast_sphere(scene, centre, wall_depth=7.0)
    u, v, w, h = ball_box(scene, centre)
    rng = np.random.default_rng(3)
    holes = rng.random(image.shape) < 0.4
    image[holes] = hole
    depth, _ = sample_depth(image, u, v, w, h, scene)
    assert depth[0] == pytest.approx(surface_depth(scene, centre[None])[0], abs=0.006)
    image[:] = hole
    depth, sigma = sample_depth(image, u, v, w, h, scene)
    assert np.isnan(depth[0]) and np.isnan(sigma[0])
    centre_depth, _ = sample_depth(image, u, v, w, h, scene, method="centre")
    assert np.isnan(centre_depth[0])


def test_boxes_outside_or_degenerate_give_nan(scene: Scene) -> None:
    image = np.full((384, 640), 5.0)
    depth, sigma = sample_depth(
        image,
        np.array([-50.0, 700.0, 100.0, np.nan, 100.0]),
        np.array([10.0, 10.0, 10.0, 10.0, 10.0]),
        np.array([8.0, 8.0, 0.0, 8.0, 8.0]),
        np.array([8.0, 8.0, 8.0, 8.0, np.nan]),
        scene,
    )
    assert np.all(np.isnan(depth)) and np.all(np.isnan(sigma))
    centre, _ = sample_depth(
        image, np.array([-50.0, 700.0]), np.array([10.0, 10.0]), 8.0, 8.0, scene, "centre"
    )
    assert np.all(np.isnan(centre))


def test_sigma_follows_stereo_model_and_spread(scene: Scene) -> None:
    rng = np.random.default_rng(0)
    sigmas, depths = [], []
    for z in (2.0, 6.0):
        centre = np.array([0.0, 0.0, z])
        image = ray_cast_sphere(scene, centre, wall_depth=z + 4.0)
        image = image + rng.normal(0.0, 0.01, image.shape)
        u, v, w, h = ball_box(scene, centre)
        depth, sigma = sample_depth(image, u, v, w, h, scene)
        assert depth[0] == pytest.approx(surface_depth(scene, centre[None])[0], abs=0.02)
        sigmas.append(sigma[0])
        depths.append(depth[0])
    noise = StereoNoise()
    assert sigmas[1] > sigmas[0]
    # Neighbouring stereo pixels are correlated: σ never drops below σ(z)/√independent_pixels.
    assert sigmas[1] >= noise.sigma(depths[1]) / np.sqrt(noise.independent_pixels) - 1e-12


def test_measured_radius_overrides_box_for_streaks(scene: Scene) -> None:
    # A diagonal streak's box is far wider than the ball; its measured radius is not.
    centre = np.array([0.0, 0.0, 4.0])
    image = ray_cast_sphere(scene, centre, wall_depth=6.0)
    u, v, _, _ = ball_box(scene, centre)
    radius = float(apparent_radius_px(scene, 4.0))
    box_side = 8 * radius
    assert np.isnan(sample_depth(image, u, v, box_side, box_side, scene)[0][0])
    depth, _ = sample_depth(image, u, v, box_side, box_side, scene, radius_px=radius)
    assert depth[0] == pytest.approx(surface_depth(scene, centre[None])[0], abs=0.005)
    # Where the detector has no measured radius (NaN), the box's short side stands in for it.
    both, _ = sample_depth(
        image, np.array([u, u]), np.array([v, v]), box_side, box_side, scene,
        radius_px=np.array([radius, np.nan]),
    )  # fmt: skip
    assert both[0] == depth[0] and np.isnan(both[1])


def test_centre_method_reads_the_pixel_under_the_centre(scene: Scene) -> None:
    image = np.arange(384 * 640, dtype=float).reshape(384, 640) / 10000.0 + 1.0
    depth, _ = sample_depth(
        image, np.array([10.2, 639.9]), np.array([20.7, 383.0]), 4.0, 4.0, scene, "centre"
    )
    assert depth.tolist() == pytest.approx([image[20, 10], image[383, 639]])


def test_bad_arguments_raise() -> None:
    scene = Scene(camera=Camera(10, 10, 5.0, 5.0, 5.0, 5.0))
    with pytest.raises(ValueError, match="method"):
        sample_depth(np.ones((10, 10)), 1.0, 1.0, 1.0, 1.0, scene, method="mean")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="2-D"):
        sample_depth(np.ones((10, 10, 3)), 1.0, 1.0, 1.0, 1.0, scene)


def test_valid_depth_mask() -> None:
    values = np.array([np.nan, 0.0, -1.0, np.inf, 0.05, 3.0, 50.0])
    assert valid_depth_mask(values).tolist() == [False, False, False, False, False, True, False]


def test_wall_showing_through_is_rejected_with_a_depth_background(scene: Scene) -> None:
    from fmograph.depth import DepthBackground

    # The ball (at 10 m, radius ~1.4 px) left no depth: its pixels show the wall 2.5 m behind,
    # whose size is still plausible for the box (ratio 1.25) — only the history can tell.
    wall = np.full((384, 640), 12.5)
    centre = np.array([0.0, 0.0, 10.0])
    u, v, w, h = ball_box(scene, centre, scale=1.25)
    alone, _ = sample_depth(wall, u, v, w, h, scene)
    assert alone[0] == pytest.approx(12.5, abs=0.1)  # size alone cannot reject it
    history = DepthBackground(every=1, keep=5)
    assert history.crop(0, 2, 0, 2) is None
    for _ in range(5):
        history.push(wall)
    depth, sigma = sample_depth(wall, u, v, w, h, scene, background=history)
    assert np.isnan(depth[0]) and np.isnan(sigma[0])
    # A ball that did leave its depth is kept: it is well in front of the surface behind.
    with_ball = ray_cast_sphere(scene, centre, wall_depth=12.5)
    depth, _ = sample_depth(with_ball, u, v, w, h, scene, background=history)
    assert depth[0] == pytest.approx(surface_depth(scene, centre[None])[0], abs=0.01)
    # A static depth image works as the background too.
    assert np.isnan(sample_depth(wall, u, v, w, h, scene, background=wall)[0][0])


# --- the per-detection σ: how many independent depths a ball holds, and its way to the smoother ---


def test_independent_samples_one_for_a_small_ball_capped_for_a_large_one() -> None:
    noise = StereoNoise()
    assert noise.independent_samples(3) == 1.0  # 3 correlated pixels are one stereo error
    assert noise.independent_samples(20) == 1.0
    assert 1.0 < noise.independent_samples(60) < noise.independent_pixels
    assert noise.independent_samples(10_000) == noise.independent_pixels
    assert StereoNoise(correlation_px=0.0).independent_samples(3) == 3.0


def test_small_far_ball_reports_the_single_pixel_stereo_sigma(scene: Scene) -> None:
    # A 57 mm ball at 8 m is ~3.6 px across: its few depth pixels share one correlated error,
    # so the sample is no better than one pixel's σ(z) (not σ(z)/2, as √4 pixels would claim).
    centre = np.array([0.0, 0.0, 8.0])
    image = ray_cast_sphere(scene, centre, wall_depth=12.0)
    u, v, w, h = ball_box(scene, centre)
    depth, sigma = sample_depth(image, u, v, w, h, scene)
    noise = StereoNoise()
    assert depth[0] == pytest.approx(surface_depth(scene, centre[None])[0], abs=0.02)
    assert sigma[0] == pytest.approx(float(noise.sigma(depth[0])), rel=1e-6)


def test_sampled_sigma_travels_to_the_smoother_with_a_floor(scene: Scene) -> None:
    from fmograph.detect.base import Candidate, DetectionBuilder, DetectionReport, Frame, attach_depth
    from fmograph.smoother.options import SmootherOptions
    from fmograph.smoother.setup import REPORTED_DEPTH_SIGMA_FLOOR, prepare_measurements

    near, far = np.array([0.1, 0.0, 1.5]), np.array([-0.2, 0.0, 6.0])
    image = np.minimum(ray_cast_sphere(scene, near, 9.0), ray_cast_sphere(scene, far, 9.0))
    image[:12, :12] = np.nan  # a stereo hole
    rgb = np.zeros((scene.camera.height, scene.camera.width, 3), dtype=np.uint8)
    frame = Frame(0, 0.0, rgb, image)
    candidates = [Candidate(*ball_box(scene, c), conf=0.9) for c in (near, far)]
    candidates.append(Candidate(5.0, 5.0, 4.0, 4.0, conf=0.2))  # in the hole: no depth
    builder = DetectionBuilder(DetectionReport())
    builder.add(frame, attach_depth(candidates, frame, scene))
    detections = builder.build()
    assert detections.depth_sigma is not None
    assert np.all(np.isfinite(detections.depth_sigma[:2])) and np.isnan(detections.depth_sigma[2])

    options = SmootherOptions()
    meas = prepare_measurements(detections, scene, options)
    prior = options.depth_sigma_base + options.depth_sigma_per_m2 * detections.depth[:2] ** 2
    # The sensor's σ where it is above the floor, the floor where the sensor claims less.
    expected = np.maximum(detections.depth_sigma[:2], REPORTED_DEPTH_SIGMA_FLOOR * prior)
    np.testing.assert_allclose(meas.depth_sigma[:2], expected)
    assert np.any(meas.depth_sigma[:2] != prior)
    assert np.isnan(meas.depth_sigma[2])
    # A σ larger than the prior (a spread-out cluster) is taken as it is.
    loose = Detections(**{**detections.__dict__, "depth_sigma": np.array([5.0, 5.0, np.nan])})
    np.testing.assert_allclose(prepare_measurements(loose, scene, options).depth_sigma[:2], 5.0)
    # Without a σ column the smoother's own σ(z) is used.
    plain = Detections(**{**detections.__dict__, "depth_sigma": None})
    np.testing.assert_allclose(prepare_measurements(plain, scene, options).depth_sigma[:2], prior)


def test_nanmedian_of_a_stack_is_numpys_bit_for_bit() -> None:
    """Odd and even counts of valid frames, ties, and pixels never valid (NaN)."""
    import warnings

    rng = np.random.default_rng(11)
    for trial in range(60):
        frames, rows, cols = int(rng.integers(3, 10)), int(rng.integers(1, 30)), int(rng.integers(1, 30))
        stack = rng.uniform(0.5, 12.0, (frames, rows, cols)).astype(np.float32)
        if trial % 2:
            stack = np.round(stack, 1)  # equal depths in one pixel's frames
        stack[rng.random(stack.shape) < rng.uniform(0.0, 0.8)] = np.nan
        stack[:, 0, 0] = np.nan
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # numpy warns on the all-NaN pixel
            expected = np.nanmedian(stack, axis=0)
        result = nanmedian_first_axis(stack)
        assert result.dtype == expected.dtype
        np.testing.assert_array_equal(result, expected)
        assert np.isnan(result[0, 0])
