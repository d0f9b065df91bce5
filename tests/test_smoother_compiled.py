"""The compiled per-frame kernels (``fmograph.smoother.compiled``) against the code they mirror."""

from __future__ import annotations

import numpy as np
import pytest

from factors import _single
from factors._batch import single_substep_count
from factors.bounce import ContactPlane, propagate_bounce_with_jacobians
from factors.motion import BallisticModel
from fmograph.smoother.compiled import motion as compiled_motion
from fmograph.smoother.filter import Surfaces, bounce_noise, bounce_transition
from fmograph.smoother.options import SmootherOptions


@pytest.mark.parametrize("substeps", [1, 3])
def test_the_compiled_rk4_step_and_jacobian_are_the_motion_models(substeps: int) -> None:
    model = BallisticModel(gravity=np.array([0.0, 9.81, 0.0]), drag=0.0194, max_step=1 / (60 * substeps))
    rng = np.random.default_rng(0)
    states = np.c_[rng.normal(0, 2, (7, 3)), rng.normal(0, 25, (7, 3))]
    states[0, 3:] = 0.0  # at rest: the drag's derivative at |v| = 0
    step = 1 / 60
    h = step / substeps
    constants = np.array([*model.gravity.tolist(), model.drag])
    scratch, substep_jacobian = np.empty((11, 3, 3)), np.empty((6, 6))
    for state in states:
        node, following, jacobian = state.copy(), np.empty(6), np.eye(6)
        for _ in range(substeps):
            compiled_motion.rk4_jacobian(constants, node, h, substep_jacobian, scratch)
            jacobian = substep_jacobian @ jacobian
            compiled_motion.rk4(constants, node, h, following)
            node = following.copy()
        # The compiled RK4 is factors._single's, operation for operation: the same bits.
        expected_end = _single.propagate(tuple(constants.tolist()), state.tolist(), step, substeps)
        np.testing.assert_array_equal(node, expected_end)
        expected = model.propagate_with_jacobians(state[None, :], step)[1][0]
        np.testing.assert_allclose(jacobian, expected, rtol=1e-13, atol=1e-15)


def test_a_compiled_forecast_bounces_once_where_the_path_crosses_a_plane() -> None:
    """A ball dropped from 0.5 m onto a floor beside a wall it never reaches: a bounce in each
    step it lands in (twice in a second), none on the wall; the covariance grows, symmetric."""
    from fmograph.smoother.compiled.forecast import forecast_path

    model = BallisticModel(gravity=np.array([0.0, 0.0, -9.81]), drag=0.0)
    planes = (
        ContactPlane(normal=np.array([0.0, 0.0, 1.0]), offset=0.0),
        ContactPlane(normal=np.array([1.0, 0.0, 0.0]), offset=-2.0),
    )
    surfaces = Surfaces(planes, np.array([0.8, 0.8]), np.array([0.1, 0.1]), ("floor", "wall"))
    contact, extents, has_extent = surfaces.contact_arrays
    parts = np.array([geometry[2] for geometry in surfaces.bounce_geometry])
    sigmas = np.array([0.1, 0.02, 0.05**2, 0.05**2])
    step, covariance = 0.1, 0.01 * np.eye(6)
    states, covariances, entered = forecast_path(
        np.array(model._constants), model.max_step, contact, extents, has_extent, parts,
        surfaces.restitution, surfaces.friction, model.Q(step), sigmas,
        np.array([0.0, 0.0, 0.5, 0.0, 0.0, 0.0]), covariance, step, 2, 10,
    )  # fmt: skip
    fall = np.sqrt(2 * 0.5 / 9.81)  # s to the floor; up and down again at 0.8 of the speed
    landings = [fall, fall + 2 * 0.8 * 9.81 * fall / 9.81]
    assert entered.tolist() == [
        0 if index in {int(t // step) for t in landings} else -1 for index in range(10)
    ]
    first = int(fall // step)
    assert states[first, 5] > 0.0 > states[first - 1, 5]  # moving up after it, down before
    assert np.all(np.diff(np.trace(covariances[:, :3, :3])) > 0)
    np.testing.assert_array_equal(covariances, covariances.transpose(0, 2, 1))


@pytest.mark.parametrize("max_step", [1 / 60, 1 / 240])
def test_compiled_bounce_step_is_the_bounce_map_bit_for_bit(max_step: float) -> None:
    """``filter.bounce_transition`` (compiled) against ``factors.bounce``'s one-row path: the same
    state and Jacobian bits, the noise as its formula; floors, a tilted wall, rolling-slow balls."""
    model = BallisticModel(gravity=np.array([0.0, 0.0, -9.81]), drag=0.0194, max_step=max_step)
    planes = (
        ContactPlane(normal=np.array([0.0, 0.0, 1.0]), offset=0.0285),
        ContactPlane(normal=np.array([0.6, 0.1, 0.0]), offset=-3.0),
    )
    surfaces = Surfaces(planes, np.array([0.8, 0.6]), np.array([0.1, 0.3]), ("floor", "wall"))
    options = SmootherOptions()
    rng = np.random.default_rng(7)
    checked = 0
    for row in range(80):
        plane = row % 2
        normal, offset = planes[plane].normal, planes[plane].offset
        dt = float(rng.choice([1 / 60, 1 / 30, 0.011]))
        speed = float(rng.choice([0.5, 8.0, 40.0]))
        direction = -normal + rng.normal(0.0, 0.5, 3)
        velocity = speed * direction / np.linalg.norm(direction)
        # A point that meets the plane within the step (or, a few rows, just misses it).
        position = rng.normal(0.0, 1.0, 3)
        position += (offset - float(normal @ position)) * normal
        position -= velocity * rng.uniform(-0.1, 1.0) * dt
        x = np.r_[position, velocity]
        expected = propagate_bounce_with_jacobians(
            model,
            x[None, :],
            np.array([dt]),
            planes[plane],
            surfaces.restitution[plane],
            surfaces.friction[plane],
        )
        x_new, F, Q = bounce_transition(model, surfaces, x, dt, plane, options)
        np.testing.assert_array_equal(x_new, expected[0][0])
        np.testing.assert_array_equal(F, expected[1][0])
        noise = model.Q(dt).copy()
        noise[3:, 3:] += bounce_noise(float(np.linalg.norm(x[3:])), options) * np.eye(3)
        noise += options.restitution_sigma**2 * np.outer(expected[2][0], expected[2][0])
        noise += options.friction_sigma**2 * np.outer(expected[3][0], expected[3][0])
        np.testing.assert_array_equal(Q, noise)
        checked += int(not np.allclose(F[3:, 3:], np.eye(3), atol=0.05))  # a real reflection
    assert checked >= 40


@pytest.mark.parametrize("max_step", [1 / 60, 1 / 240])
def test_compiled_motion_step_is_propagate_with_jacobians_bit_for_bit(max_step: float) -> None:
    from fmograph.smoother.compiled.motion import motion_step

    model = BallisticModel(gravity=np.array([0.0, 9.81, 0.0]), drag=0.0194, max_step=max_step)
    constants = np.array(model._constants)
    rng = np.random.default_rng(1)
    for dt in (1 / 60, 1 / 30, -1 / 60, 0.0, 0.123):  # backwards too (the reverse filter)
        count = single_substep_count(dt, max_step)
        for x in np.c_[rng.normal(0, 2, (5, 3)), rng.normal(0, 25, (5, 3))]:
            state, jacobian, _ = model.propagate_with_jacobians(x, dt)
            mine, mine_jacobian = motion_step(constants, x, dt, count)
            np.testing.assert_array_equal(mine, state)
            np.testing.assert_array_equal(mine_jacobian, jacobian)


def test_a_motion_factor_on_the_compiled_map_linearises_as_the_default_one() -> None:
    import gtsam

    from factors.gtsam_adapters import motion_factor
    from fmograph.smoother.compiled.motion import motion_map

    model = BallisticModel(gravity=np.array([0.0, 9.81, 0.0]), drag=0.0194)
    dt = 1 / 60
    start = np.array([0.3, 1.0, 5.0, 12.0, -6.0, 3.0])
    values = gtsam.Values()
    values.insert(1, start)
    values.insert(2, model.propagate(start, dt) + 0.01)
    for memoise in (False, True):
        default = motion_factor(1, 2, model, dt, memoise=memoise).linearize(values)
        compiled = motion_factor(1, 2, model, dt, memoise=memoise, propagate=motion_map(model, dt))
        linear = compiled.linearize(values)
        np.testing.assert_array_equal(linear.getA(), default.getA())
        np.testing.assert_array_equal(linear.getb(), default.getb())
    with pytest.raises(ValueError, match="key_drag"):
        motion_factor(1, 2, model, dt, key_drag=3, propagate=motion_map(model, dt))


def test_compiled_kalman_update_is_the_joseph_form_update() -> None:
    from fmograph.smoother.gating import kalman_update

    rng = np.random.default_rng(2)
    for rows in (2, 3):
        A = rng.normal(size=(6, 6))
        P = A @ A.T + 0.1 * np.eye(6)
        H = np.zeros((rows, 6))
        H[:, :3] = rng.normal(size=(rows, 3)) * 300.0
        R = np.diag(rng.uniform(0.5, 3.0, rows) ** 2)
        x, residual = rng.normal(size=6), rng.normal(size=rows)
        # The textbook update, in numpy: K = P Hᵀ S⁻¹, P' = (I − KH) P (I − KH)ᵀ + K R Kᵀ.
        S = H @ P @ H.T + R
        K = P @ H.T @ np.linalg.inv(S)
        expected_P = (np.eye(6) - K @ H) @ P @ (np.eye(6) - K @ H).T + K @ R @ K.T
        x_new, P_new = kalman_update(x, P, residual, H, R)
        np.testing.assert_allclose(x_new, x - K @ residual, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(P_new, expected_P, rtol=1e-8, atol=1e-12 * np.abs(P).max())
        np.testing.assert_array_equal(P_new, P_new.T)


def test_camera_factors_on_the_compiled_residual_linearise_as_the_default_ones() -> None:
    import gtsam

    from factors.gtsam_adapters import pixel_depth_factor, pixel_factor
    from factors.measurement import PinholeRig, pixel_depth_residual, pixel_residual
    from fmograph.smoother.compiled.measurement import camera_residual_of

    angle = 0.3
    rotation = np.array(
        [[1.0, 0.0, 0.0], [0.0, np.cos(angle), -np.sin(angle)], [0.0, np.sin(angle), np.cos(angle)]]
    )
    rig = PinholeRig(700.0, 690.0, 640.0, 360.0, rotation, np.array([0.2, -1.0, 1.5]), 0.0285)
    compiled = camera_residual_of(rig)
    rng = np.random.default_rng(4)
    for _ in range(20):
        x = np.r_[rng.normal(0.0, 1.0, 3) + rig.translation + 5.0 * rotation[:, 2], rng.normal(0.0, 9.0, 3)]
        measured = np.array([*rng.uniform(0.0, 1280.0, 2), rng.uniform(2.0, 8.0)])
        for default, width in ((pixel_depth_residual, 3), (pixel_residual, 2)):
            expected = default(rig, x, measured[:width])
            ours = compiled(rig, x, measured[:width])
            np.testing.assert_array_equal(ours[0], expected[0])
            np.testing.assert_array_equal(ours[1], expected[1])
    values = gtsam.Values()
    values.insert(1, x)
    for factory, width in ((pixel_depth_factor, 3), (pixel_factor, 2)):
        sigmas = np.array([1.5, 1.5, 0.05])[:width]
        plain = factory(1, rig, measured[:width], sigmas).linearize(values)
        fast = factory(1, rig, measured[:width], sigmas, memoise=True, residual_of=compiled).linearize(values)
        np.testing.assert_array_equal(fast.getA(), plain.getA())
        np.testing.assert_array_equal(fast.getb(), plain.getb())


def test_compiled_first_contact_and_contact_time_are_the_one_row_paths_bit_for_bit(corner_shot) -> None:
    """Against ``factors.bounce.contact_time`` and the reach loop over the scene's planes (a
    plane with edges among them): the same planes, the same τ bits, NaN alike."""
    from factors.bounce import contact_time
    from fmograph.smoother.filter import first_contact, plane_contact_time
    from fmograph.smoother.setup import ballistic_model, contact_planes

    scene = corner_shot[0].scene
    model = ballistic_model(scene, SmootherOptions())
    planes = contact_planes(scene)
    table = ContactPlane(
        normal=np.array([0.0, 0.0, 1.0]), offset=0.8, extent=np.array([[-1.0, -1.0, 0.7], [1.0, 1.0, 0.9]])
    )
    planes = (*planes, table)
    surfaces = Surfaces(
        planes, np.full(len(planes), 0.8), np.full(len(planes), 0.1), tuple(map(str, range(len(planes))))
    )
    rng = np.random.default_rng(5)
    met = 0
    for row in range(200):
        plane = planes[row % len(planes)]
        dt = float(rng.choice([1 / 60, 1 / 30, 0.2]))
        point = rng.normal(0.0, 1.0, 3)
        point += (plane.offset - float(plane.normal @ point)) * plane.normal  # on the plane
        direction = -plane.normal + rng.normal(0.0, 0.7, 3)
        velocity = rng.uniform(1.0, 30.0) * direction / np.linalg.norm(direction)
        x = np.r_[point - velocity * rng.uniform(-0.2, 1.2) * dt, velocity]
        index = row % len(planes)
        expected = contact_time(model, x, dt, plane)
        ours = plane_contact_time(model, surfaces, index, x, dt)
        assert (np.isnan(ours) and np.isnan(expected)) or ours == expected
        met += int(np.isfinite(expected))
        # The reach loop of filter.first_contact in Python floats (its former body).
        best, best_tau = -1, np.inf
        for other, candidate in enumerate(planes):
            tau = contact_time(model, x, dt, candidate)
            if np.isfinite(tau) and 0.0 <= tau <= dt and tau < best_tau:
                best, best_tau = other, tau
        assert first_contact(model, surfaces, x, dt) == (best, best_tau)
    assert met >= 60


def test_the_compiled_rolling_step_is_the_rolling_models_step_held_on_the_plane() -> None:
    from factors.rolling import rolling_model
    from fmograph.smoother.forecast import along_plane, rolling_transition

    model = BallisticModel(gravity=np.array([0.0, 0.0, -9.81]), drag=0.0194)
    tilted = np.array([0.05, -0.02, 1.0])
    floor = ContactPlane(normal=tilted / np.linalg.norm(tilted), offset=0.0285)
    surfaces = Surfaces((floor,), np.array([0.8]), np.array([0.1]), ("floor",))
    rng = np.random.default_rng(6)
    for dt in (1 / 60, 1 / 20):
        for _ in range(10):
            position = rng.normal(0.0, 2.0, 3)
            position -= (float(floor.normal @ position) - floor.offset) * floor.normal
            velocity = rng.normal(0.0, 3.0, 3)
            velocity -= float(floor.normal @ velocity) * floor.normal
            x = np.r_[position, velocity]
            moved, F, _ = rolling_model(model, floor).propagate_with_jacobians(x[None], dt)
            expected = moved[0].copy()
            expected[:3] -= float(floor.signed_distance(expected[:3])) * floor.normal
            expected[3:] -= float(expected[3:] @ floor.normal) * floor.normal
            x_new, jacobian, _ = rolling_transition(model, surfaces, 0, x, dt)
            np.testing.assert_allclose(x_new, expected, rtol=1e-14, atol=1e-14)
            np.testing.assert_allclose(jacobian, along_plane(floor) @ F[0], rtol=1e-14, atol=1e-14)
            assert abs(float(floor.signed_distance(x_new[:3]))) < 1e-12  # held on the plane


def test_bounce_and_rolling_factors_on_the_compiled_maps_linearise_as_the_default_ones() -> None:
    import gtsam

    from factors.gtsam_adapters import bounce_factor, rolling_factor
    from fmograph.smoother.compiled.bounce import bounce_map_of
    from fmograph.smoother.compiled.motion import rolling_residual_of

    model = BallisticModel(gravity=np.array([0.0, 0.0, -9.81]), drag=0.0194)
    floor = ContactPlane(normal=np.array([0.0, 0.0, 1.0]), offset=0.0285)
    dt = 1 / 60
    surface = gtsam.symbol("s", 0)
    noise = gtsam.noiseModel.Gaussian.Covariance(model.Q(dt) + 0.01 * np.eye(6))
    falling = np.array([0.3, 1.0, 0.1, 2.0, 6.0, -8.0])  # meets the floor within dt
    rolling = np.array([0.3, 1.0, 0.0285, 2.0, 1.0, 0.0])
    for start, exact in ((falling, True), (rolling, False)):
        values = gtsam.Values()
        values.insert(1, start)
        values.insert(2, model.propagate(start, dt) + 0.003)
        values.insert(surface, np.array([0.85, 0.12]))
        pairs = [
            (
                bounce_factor(1, 2, surface, model, dt, floor, noise),
                bounce_factor(
                    1,
                    2,
                    surface,
                    model,
                    dt,
                    floor,
                    noise,
                    memoise=True,
                    propagate=bounce_map_of(model, dt, floor),
                ),
                exact,  # the same bits: factors._single.bounce's arithmetic
            ),
            (
                rolling_factor(1, 2, model, dt, floor, 0.005, 0.05),
                rolling_factor(
                    1,
                    2,
                    model,
                    dt,
                    floor,
                    0.005,
                    0.05,
                    memoise=True,
                    residual_of=rolling_residual_of(model, dt, floor),
                ),
                False,  # its frame rotation summed in another order
            ),
        ]
        for default, compiled, bitwise in pairs:
            expected, ours = default.linearize(values), compiled.linearize(values)
            if bitwise:
                np.testing.assert_array_equal(ours.getA(), expected.getA())
                np.testing.assert_array_equal(ours.getb(), expected.getb())
            else:
                np.testing.assert_allclose(ours.getA(), expected.getA(), rtol=1e-12, atol=1e-9)
                np.testing.assert_allclose(ours.getb(), expected.getb(), rtol=1e-12, atol=1e-12)


def test_a_stream_compiles_nothing_after_the_smoother_is_made(rally_shot) -> None:
    """``OnlineSmoother`` warms every kernel up when it is made (``compiled.warmup``): a rally's
    frames (bounces, rolling, racquet hits, clutter) then find each one ready for their argument
    types, with no compile (~15 s after an install) or cache load in the middle of a stream."""
    from numba.core.registry import CPUDispatcher

    from fmograph.smoother.compiled import bounce, forecast, measurement, motion
    from fmograph.smoother.online import OnlineSmoother, replay_frames

    kernels = {
        f"{module.__name__}.{name}": kernel
        for module in (bounce, forecast, measurement, motion)
        for name, kernel in vars(module).items()
        if isinstance(kernel, CPUDispatcher)
    }
    shot, detections, _ = rally_shot
    smoother = OnlineSmoother(shot.scene, 0.5)
    ready = {name: len(kernel.overloads) for name, kernel in kernels.items()}
    for frame, t, rows in replay_frames(detections, shot.scene.camera.fps):
        smoother.update(frame, t, detections.subset(rows)).forecast(0.2)
    smoother.finish()
    assert len(kernels) >= 20
    assert {name: len(kernel.overloads) for name, kernel in kernels.items()} == ready


@pytest.mark.parametrize("rows", [3, 60])
def test_the_compiled_motion_residual_is_the_factors_one_bit_for_bit(rows: int) -> None:
    """``compiled.motion.motion_residual`` (the batch's motion intervals) against
    ``factors.residuals.motion_residual``: its one-row path (a few rows) and its batched numpy
    path (many, substep counts mixed) give the same bits."""
    from factors.residuals import motion_residual

    model = BallisticModel(gravity=np.array([0.0, 0.0, -9.81]), drag=0.0194, max_step=1 / 120)
    rng = np.random.default_rng(9)
    x_i = np.c_[rng.normal(0.0, 2.0, (rows, 3)), rng.normal(0.0, 15.0, (rows, 3))]
    dt = rng.choice([1 / 60, 1 / 30, 0.004, 0.05], rows)
    x_j = model.propagate(x_i, dt) + rng.normal(0.0, 0.01, (rows, 6))
    expected = motion_residual(model, x_i, x_j, dt)
    ours = compiled_motion.motion_residual(model, x_i, x_j, dt)
    for mine, theirs in zip(ours, expected, strict=True):
        np.testing.assert_array_equal(mine, theirs)
