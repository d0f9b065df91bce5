"""smoother.forecast: a resting ball rolls on in a forecast, a flying one falls and bounces."""

from __future__ import annotations

import numpy as np

from fmograph.smoother.filter import NO_PLANE
from fmograph.smoother.forecast import forecast_states, rolling_floor
from fmograph.smoother.online import OnlineSmoother
from fmograph.smoother.options import SmootherOptions
from fmograph.smoother.setup import ballistic_model, contact_planes


def _floor_state(scene, lift: float) -> tuple[np.ndarray, object]:
    planes = contact_planes(scene)
    floor = next(plane for plane in planes if plane.normal @ scene.gravity < 0)
    point = scene.camera_to_world(np.array([0.0, 0.0, 6.0]))
    on_floor = point - (float(floor.normal @ point) - floor.offset - lift) * floor.normal
    along = np.cross(floor.normal, [1.0, 0.0, 0.0])
    return np.r_[on_floor, 2.0 * along / np.linalg.norm(along)], floor


def test_a_ball_resting_on_the_floor_rolls_on_and_one_above_it_falls(corner_shot) -> None:
    scene = corner_shot[0].scene
    smoother = OnlineSmoother(scene, 0.5)
    fast = smoother._forecaster.forecast
    covariance = np.diag([0.01, 0.01, 0.01, 0.1, 0.1, 0.1])
    resting, floor = _floor_state(scene, 0.0)
    assert rolling_floor(fast.model, fast.surfaces, resting) != NO_PLANE
    rolled = forecast_states(
        fast.model, fast.surfaces, resting, covariance, 0.0, 0.5, 1 / 60, SmootherOptions()
    )
    assert np.abs(floor.signed_distance(rolled.state[:, :3])).max() < 1e-9
    assert np.all(rolled.bounce_plane == NO_PLANE)
    speed = np.linalg.norm(rolled.state[:, 3:], axis=1)
    assert 1.9 < speed[-1] < speed[0] <= 2.0  # drag only: still rolling after half a second
    normal_sigma = np.sqrt(np.einsum("i,kij,j->k", floor.normal, rolled.covariance[:, :3, :3], floor.normal))
    assert normal_sigma.max() < 0.05
    # The fast online path gives the same forecast (its Jacobians summed in another order), also
    # with steps of several RK4 substeps.
    for step in (1 / 60, 1 / 20):
        rolled = forecast_states(
            fast.model, fast.surfaces, resting, covariance, 0.0, 0.5, step, SmootherOptions()
        )
        quick = fast(resting, covariance, 0.0, 0.5, step)
        np.testing.assert_allclose(quick.state, rolled.state, rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(quick.covariance, rolled.covariance, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(quick.bounce_plane, rolled.bounce_plane)
    assert fast(resting, covariance, 0.0, 0.01, 1 / 60).state.shape == (0, 6)  # under one step

    flying, _ = _floor_state(scene, 0.3)
    assert rolling_floor(fast.model, fast.surfaces, flying) == NO_PLANE
    model = ballistic_model(scene, SmootherOptions())
    fell = forecast_states(model, fast.surfaces, flying, covariance, 0.0, 0.5, 1 / 60, SmootherOptions())
    assert np.any(fell.bounce_plane != NO_PLANE)
