"""factors.residuals: motion, bounce and hit residuals and their Jacobians."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from factors import (
    BallisticModel,
    ContactPlane,
    bounce_residual,
    central_difference,
    contact_gap_residual,
    contact_time,
    hit_residual,
    lifted_motion_residual,
    magnus_increment,
    motion_residual,
    propagate_bounce,
)

GRAVITY = np.array([0.0, 0.0, -9.81])
FLOOR = ContactPlane(np.array([0.0, 0.0, 1.0]), 0.028575)


def random_pairs(seed: int, rows: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    x_i = np.concatenate([rng.uniform(-1, 1, (rows, 3)), rng.normal(scale=10, size=(rows, 3))], axis=1)
    x_j = x_i + rng.normal(scale=0.3, size=(rows, 6))
    return x_i, x_j


@pytest.mark.parametrize("dt", [1 / 60, 0.2, -0.05])
def test_motion_residual_and_jacobians(dt: float) -> None:
    model = BallisticModel(GRAVITY, drag=0.0195)
    x_i, x_j = random_pairs(0, 5)
    residual, d_i, d_j, d_drag = motion_residual(model, x_i, x_j, dt)
    np.testing.assert_allclose(residual, x_j - model.propagate(x_i, dt))
    np.testing.assert_allclose(d_i, central_difference(lambda x: motion_residual(model, x, x_j, dt)[0], x_i),
                               rtol=1e-6, atol=1e-7)
    np.testing.assert_array_equal(d_j, np.broadcast_to(np.eye(6), (5, 6, 6)))
    step = 1e-6
    numeric_drag = (motion_residual(replace(model, drag=0.0195 + step), x_i, x_j, dt)[0]
                    - motion_residual(replace(model, drag=0.0195 - step), x_i, x_j, dt)[0]) / (2 * step)
    np.testing.assert_allclose(d_drag, numeric_drag, rtol=1e-6, atol=1e-7)
    truth = model.propagate(x_i, dt)
    assert np.abs(motion_residual(model, x_i, truth, dt)[0]).max() == 0.0


def test_bounce_residual_and_jacobians() -> None:
    model = BallisticModel(GRAVITY, drag=0.0195)
    x_i = np.array([[0.0, 0.0, 0.3, 2.0, 1.0, -8.0], [0.5, 0.1, 0.2, -3.0, 0.0, -5.0]])
    x_j = propagate_bounce(model, x_i, 1 / 30, FLOOR, 0.8, 0.1) + 0.01
    residual, d_i, d_j, d_e, d_mu, d_drag = bounce_residual(model, x_i, x_j, 1 / 30, FLOOR, 0.8, 0.1)
    np.testing.assert_allclose(residual, 0.01, atol=1e-12)
    numeric = central_difference(lambda x: bounce_residual(model, x, x_j, 1 / 30, FLOOR, 0.8, 0.1)[0], x_i)
    np.testing.assert_allclose(d_i, numeric, rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(d_j, np.broadcast_to(np.eye(6), (2, 6, 6)))
    step = 1e-6
    numeric_e = (bounce_residual(model, x_i, x_j, 1 / 30, FLOOR, 0.8 + step, 0.1)[0]
                 - bounce_residual(model, x_i, x_j, 1 / 30, FLOOR, 0.8 - step, 0.1)[0]) / (2 * step)
    np.testing.assert_allclose(d_e, numeric_e, rtol=1e-5, atol=1e-6)
    assert np.abs(d_mu).max() > 0 and np.abs(d_drag).max() > 0


def test_hit_residual_is_exact_for_constant_acceleration_and_its_jacobians() -> None:
    rng = np.random.default_rng(1)
    x_i, _ = random_pairs(1, 6)
    acceleration = rng.normal(scale=50.0, size=(6, 3))
    dt = np.full(6, 0.05)
    x_j = np.concatenate([x_i[:, :3] + x_i[:, 3:] * 0.05 + 0.5 * acceleration * 0.05**2,
                          x_i[:, 3:] + acceleration * 0.05], axis=1)
    residual, d_i, d_j = hit_residual(x_i, x_j, dt)
    np.testing.assert_allclose(residual, 0.0, atol=1e-12)
    shifted = x_j + 0.1
    numeric_i = central_difference(lambda x: hit_residual(x, shifted, dt)[0], x_i)
    numeric_j = central_difference(lambda x: hit_residual(x_i, x, dt)[0], shifted)
    np.testing.assert_allclose(d_i, numeric_i, atol=1e-8)
    np.testing.assert_allclose(d_j, numeric_j, atol=1e-8)
    single = hit_residual(x_i[0], x_j[0], 0.05)
    assert single[0].shape == (3,) and single[1].shape == (3, 6)


def test_contact_gap_is_zero_at_a_contact_and_the_clipped_distance_elsewhere() -> None:
    """The gap of a bounce interval: 0 where its path meets the floor; the distance at the end of
    the unbounced path while the floor still lies ahead; the start's distance when the ball
    moves away or starts beyond it.  Its Jacobian matches a numerical derivative off contact."""
    model = BallisticModel(GRAVITY, drag=0.0195)
    dt = 1 / 60
    states = np.array([
        [0.0, 0.0, 0.10, 1.0, 0.0, -8.0],  # meets the floor within dt
        [0.0, 0.0, 0.60, 1.0, 0.0, -8.0],  # falling, still above the floor at the end
        [0.0, 0.0, 0.60, 1.0, 0.0, 8.0],   # rising away from it
        [0.0, 0.0, -0.05, 1.0, 0.0, -2.0],  # already beyond the plane
    ])
    residual, d_i = contact_gap_residual(model, states, np.full(4, dt), FLOOR)
    assert residual.shape == (4, 1) and d_i.shape == (4, 1, 6)
    assert np.isfinite(contact_time(model, states[0], dt, FLOOR))
    assert residual[0, 0] == 0.0 and not np.any(d_i[0])
    end = model.propagate(states[1], dt)
    assert residual[1, 0] == pytest.approx(end[2] - FLOOR.offset)
    assert residual[2, 0] == pytest.approx(0.60 - FLOOR.offset)
    assert residual[3, 0] == pytest.approx(-0.05 - FLOOR.offset)
    off_contact = states[1:]
    numerical = central_difference(
        lambda x: contact_gap_residual(model, x, np.full(3, dt), FLOOR)[0], off_contact
    )
    np.testing.assert_allclose(d_i[1:], numerical, rtol=1e-6, atol=1e-8)
    single, d_single = contact_gap_residual(model, states[1], dt, FLOOR)
    assert single.shape == (1,) and d_single.shape == (1, 6)
    np.testing.assert_allclose(single, residual[1])


def test_mismatched_pairs_raise() -> None:
    with pytest.raises(ValueError):
        hit_residual(np.zeros((2, 6)), np.zeros((3, 6)), 0.1)


@pytest.mark.parametrize("dt", [1 / 60, 0.1, -0.05])
def test_lifted_motion_residual_and_jacobians(dt: float) -> None:
    model = BallisticModel(GRAVITY, drag=0.0195)
    x_i, x_j = random_pairs(3, 4)
    lift = np.random.default_rng(4).normal(scale=0.3, size=(4, 3))
    residual, d_i, d_j, d_drag, d_lift = lifted_motion_residual(model, x_i, x_j, dt, lift)
    plain, _, _, plain_drag = motion_residual(model, x_i, x_j, dt)
    mean_velocity = 0.5 * (x_i[:, 3:] + x_j[:, 3:])
    acceleration = np.cross(lift, mean_velocity)
    np.testing.assert_allclose(residual[:, :3], plain[:, :3] - 0.5 * dt**2 * acceleration, atol=1e-12)
    np.testing.assert_allclose(residual[:, 3:], plain[:, 3:] - dt * acceleration, atol=1e-12)
    np.testing.assert_array_equal(d_drag, plain_drag)
    for derivative, function, at in (
        (d_i, lambda x: lifted_motion_residual(model, x, x_j, dt, lift)[0], x_i),
        (d_j, lambda x: lifted_motion_residual(model, x_i, x, dt, lift)[0], x_j),
        (d_lift, lambda s: lifted_motion_residual(model, x_i, x_j, dt, s)[0], lift),
    ):
        np.testing.assert_allclose(derivative, central_difference(function, at), rtol=1e-6, atol=1e-7)
    # With no lift it is the plain motion residual.
    np.testing.assert_allclose(lifted_motion_residual(model, x_i, x_j, dt, np.zeros((4, 3)))[0], plain)


def test_a_lift_along_the_velocity_does_nothing() -> None:
    x_i = np.array([0.0, 0.0, 1.0, 10.0, 0.0, 2.0])
    x_j = x_i + np.array([0.1, 0.0, 0.03, 0.0, 0.0, -0.1])
    along = 0.4 * (x_i[3:] + x_j[3:]) / np.linalg.norm(x_i[3:] + x_j[3:])
    increment = magnus_increment(x_i, x_j, 1 / 60, along)[0]
    np.testing.assert_allclose(increment, 0.0, atol=1e-15)
    across = magnus_increment(x_i, x_j, 1 / 60, np.array([0.0, 0.2, 0.0]))[0]
    # Topspin about +y on a ball flying along +x pushes it down (−z): s × v = 0.2·ŷ × 10·x̂.
    assert across[5] < -0.03 and abs(across[4]) < 1e-12
