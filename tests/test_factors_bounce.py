"""factors.bounce: contact time, the bounce map and its exact Jacobians."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from factors import (
    BallisticModel,
    ContactPlane,
    central_difference,
    contact_time,
    propagate_bounce,
    propagate_bounce_with_jacobians,
    reflect_matrix,
)

RADIUS = 0.028575
DT = 1 / 30
FLOOR = ContactPlane(np.array([0.0, 0.0, 1.0]), 0.0 + RADIUS)
OBLIQUE_WALL = ContactPlane(np.array([-1.0, 0.4, 0.2]), -3.0 + RADIUS)  # normalised on construction
NO_FORCES = BallisticModel(np.zeros(3))


def hitting_states(plane: ContactPlane, seed: int, rows: int, dt: float = DT) -> np.ndarray:
    """States whose straight-line path meets ``plane`` at a random time inside (0.1·dt, 0.9·dt)."""
    rng = np.random.default_rng(seed)
    normal = plane.normal
    tangent = np.cross(normal, [0.3, 0.5, 0.8])
    tangent /= np.linalg.norm(tangent)
    normal_speed = rng.uniform(4.0, 30.0, rows)
    tangential_speed = rng.uniform(-10.0, 10.0, rows)
    time_to_contact = rng.uniform(0.1, 0.9, rows) * dt
    contact_point = plane.offset * normal + rng.uniform(-1, 1, (rows, 1)) * tangent
    velocity = -normal_speed[:, None] * normal + tangential_speed[:, None] * tangent
    position = contact_point - velocity * time_to_contact[:, None]
    return np.concatenate([position, velocity], axis=1)


@pytest.mark.parametrize("plane", [FLOOR, OBLIQUE_WALL], ids=["floor", "oblique-wall"])
@pytest.mark.parametrize("drag", [0.0, 0.0195])
@pytest.mark.parametrize("dt", [DT, 1 / 60, 0.2])
def test_bounce_jacobians_match_central_differences(plane: ContactPlane, drag: float, dt: float) -> None:
    model = BallisticModel(np.array([0.0, 0.0, -9.81]), drag=drag)
    states = hitting_states(plane, seed=7, rows=6, dt=dt)
    restitution = np.linspace(0.5, 0.95, 6)
    friction = np.linspace(0.0, 0.3, 6)
    assert np.all(np.isfinite(contact_time(model, states, dt, plane)))
    _, d_state, d_e, d_mu, d_drag = propagate_bounce_with_jacobians(
        model, states, dt, plane, restitution, friction
    )

    def bounce(x: np.ndarray, e: np.ndarray = restitution, mu: np.ndarray = friction, k: float = drag):
        return propagate_bounce(replace(model, drag=k), x, dt, plane, e, mu)

    def check(analytic: np.ndarray, numeric: np.ndarray) -> None:
        scale = max(1.0, float(np.abs(numeric).max()))
        np.testing.assert_allclose(analytic, numeric, rtol=1e-5, atol=1e-5 * scale)

    check(d_state, central_difference(bounce, states, step=1e-6))
    step = 1e-6
    check(d_e, (bounce(states, e=restitution + step) - bounce(states, e=restitution - step)) / (2 * step))
    check(d_mu, (bounce(states, mu=friction + step) - bounce(states, mu=friction - step)) / (2 * step))
    check(d_drag, (bounce(states, k=drag + step) - bounce(states, k=drag - step)) / (2 * step))


def test_normal_speed_after_is_restitution_times_before_and_tangential_speed_kept() -> None:
    states = hitting_states(OBLIQUE_WALL, seed=1, rows=10)
    after = propagate_bounce(NO_FORCES, states, DT, OBLIQUE_WALL, 0.8, 0.0)
    normal = OBLIQUE_WALL.normal
    np.testing.assert_allclose(after[:, 3:] @ normal, -0.8 * (states[:, 3:] @ normal), rtol=1e-12)
    tangential_before = states[:, 3:] - np.outer(states[:, 3:] @ normal, normal)
    tangential_after = after[:, 3:] - np.outer(after[:, 3:] @ normal, normal)
    np.testing.assert_allclose(tangential_after, tangential_before, atol=1e-12)
    with_friction = propagate_bounce(NO_FORCES, states, DT, OBLIQUE_WALL, 0.8, 0.25)
    tangential_rough = with_friction[:, 3:] - np.outer(with_friction[:, 3:] @ normal, normal)
    np.testing.assert_allclose(tangential_rough, 0.75 * tangential_before, atol=1e-12)


def test_energy_ratio_is_restitution_squared_at_normal_incidence() -> None:
    state = np.array([0.0, 0.0, 0.5, 0.0, 0.0, -25.0])
    after = propagate_bounce(NO_FORCES, state, DT, FLOOR, 0.7, 0.0)
    energy_ratio = (after[3:] @ after[3:]) / (state[3:] @ state[3:])
    assert energy_ratio == pytest.approx(0.49, rel=1e-12)


def test_contact_time_is_exact_on_a_straight_line_and_the_position_after_follows() -> None:
    states = hitting_states(OBLIQUE_WALL, seed=2, rows=12)
    normal = OBLIQUE_WALL.normal
    expected = OBLIQUE_WALL.signed_distance(states[:, :3]) / -(states[:, 3:] @ normal)
    tau = contact_time(NO_FORCES, states, DT, OBLIQUE_WALL)
    np.testing.assert_allclose(tau, expected, atol=1e-12)
    after = propagate_bounce(NO_FORCES, states, DT, OBLIQUE_WALL, 0.9, 0.1)
    at_contact = states[:, :3] + states[:, 3:] * tau[:, None]
    reflected = np.einsum("ij,nj->ni", reflect_matrix(normal, 0.9, 0.1), states[:, 3:])
    np.testing.assert_allclose(after[:, :3], at_contact + reflected * (DT - tau)[:, None], atol=1e-12)


def test_contact_time_with_gravity_lands_on_the_plane() -> None:
    model = BallisticModel(np.array([0.0, 0.0, -9.81]), drag=0.0195)
    states = hitting_states(FLOOR, seed=3, rows=8, dt=0.2)
    tau = contact_time(model, states, 0.2, FLOOR)
    assert np.all((tau >= 0) & (tau <= 0.2))
    for row in range(8):
        at_contact = model.propagate(states[row], tau[row])
        assert FLOOR.signed_distance(at_contact[:3]) == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize("fraction", [0.0, 1e-9, 0.13, 0.5, 0.77, 1 - 1e-9])
def test_no_tunnelling_at_80_metres_per_second(fraction: float) -> None:
    speed = 80.0
    state = np.array([0.0, 0.0, RADIUS + speed * DT * fraction, 0.0, 0.0, -speed])
    tau = contact_time(NO_FORCES, state, DT, FLOOR)
    assert tau == pytest.approx(DT * fraction, abs=1e-12)
    after = propagate_bounce(NO_FORCES, state, DT, FLOOR, 0.9, 0.0)
    assert after[5] == pytest.approx(0.9 * speed)
    assert FLOOR.signed_distance(after[:3]) == pytest.approx(0.9 * speed * (DT - tau), abs=1e-9)


def test_no_contact_in_the_interval_clips_the_bounce_to_an_end() -> None:
    model = BallisticModel(np.array([0.0, 0.0, -9.81]))
    far_above = np.array([0.0, 0.0, 3.0, 1.0, 0.0, -2.0])  # approaching, contact after dt
    moving_away = np.array([0.0, 0.0, 0.5, 1.0, 0.0, 5.0])  # contact (if any) in the past
    below = np.array([0.0, 0.0, -0.01, 1.0, 0.0, -3.0])  # already beyond the plane
    states = np.stack([far_above, moving_away, below])
    assert np.all(np.isnan(contact_time(model, states, DT, FLOOR)))
    after = propagate_bounce(model, states, DT, FLOOR, 0.8, 0.0)
    reflect = reflect_matrix(FLOOR.normal, 0.8, 0.0)
    free = model.propagate(states, DT)
    np.testing.assert_allclose(after[0, :3], free[0, :3], atol=1e-12)  # reflected at τ = dt
    np.testing.assert_allclose(after[0, 3:], reflect @ free[0, 3:], atol=1e-12)
    for row in (1, 2):  # reflected at τ = 0
        start = states[row].copy()
        start[3:] = reflect @ start[3:]
        np.testing.assert_allclose(after[row], model.propagate(start, DT), atol=1e-12)
    _, d_state, *_ = propagate_bounce_with_jacobians(model, states, DT, FLOOR, 0.8, 0.0)
    np.testing.assert_allclose(d_state, central_difference(
        lambda x: propagate_bounce(model, x, DT, FLOOR, 0.8, 0.0), states), atol=1e-6)


def test_bounce_map_is_continuous_where_the_contact_leaves_the_interval() -> None:
    model = BallisticModel(np.array([0.0, 0.0, -9.81]))
    speed = 10.0
    for height_at_end in (-1e-7, 1e-7):  # contact just inside / just after the interval's end
        state = np.array([0.0, 0.0, RADIUS + speed * DT + height_at_end, 0.0, 0.0, -speed])
        state[2] += 0.5 * 9.81 * DT**2
        after = propagate_bounce(model, state, DT, FLOOR, 0.8, 0.0)
        assert after[5] == pytest.approx(0.8 * (speed + 9.81 * DT), abs=1e-5)


@pytest.mark.parametrize("rows", [1, 40], ids=["one-row", "batched"])
def test_no_contact_beside_a_surface_with_edges(rows: int) -> None:
    """A table-like floor ending at x = 0.5: a path landing beyond the edge passes its level."""
    table = ContactPlane(FLOOR.normal, FLOOR.offset, extent=np.array([[-0.5, -0.5, -1.0], [0.5, 0.5, 1.0]]))
    states = hitting_states(FLOOR, 5, rows)
    landing = states[:, :3] + states[:, 3:] * contact_time(NO_FORCES, states, DT, FLOOR)[:, None]
    over = table.covers(landing)
    assert 0 < over.sum() < rows or rows == 1
    tau = contact_time(NO_FORCES, states, DT, table)
    np.testing.assert_array_equal(np.isfinite(tau), over)
    np.testing.assert_allclose(tau[over], contact_time(NO_FORCES, states, DT, FLOOR)[over])
    beside = states[0].copy()
    beside[0] += 2.0  # far past the edge
    assert np.isnan(contact_time(NO_FORCES, beside, DT, table))
    assert np.isfinite(contact_time(NO_FORCES, beside, DT, FLOOR))
    assert not table.over(beside[None, :3])[0] and FLOOR.over(beside[None, :3])[0]


def test_single_state_and_per_row_parameters() -> None:
    states = hitting_states(FLOOR, seed=4, rows=3)
    batch = propagate_bounce(NO_FORCES, states, DT, FLOOR, np.array([0.5, 0.6, 0.7]), 0.1)
    single = propagate_bounce(NO_FORCES, states[1], DT, FLOOR, 0.6, 0.1)
    assert single.shape == (6,)
    np.testing.assert_array_equal(batch[1], single)
    assert isinstance(contact_time(NO_FORCES, states[0], DT, FLOOR), float)


def test_reflect_matrix_shapes_and_values() -> None:
    normal = np.array([0.0, 0.0, 2.0])
    single = reflect_matrix(normal, 0.8, 0.1)
    np.testing.assert_allclose(single, np.diag([0.9, 0.9, -0.8]))
    batch = reflect_matrix(normal, np.array([0.8, 0.5]), 0.1)
    assert batch.shape == (2, 3, 3)
    np.testing.assert_allclose(batch[1], np.diag([0.9, 0.9, -0.5]))


def test_invalid_bounce_inputs_raise() -> None:
    with pytest.raises(ValueError):
        ContactPlane(np.zeros(3), 0.0)
    with pytest.raises(ValueError):
        propagate_bounce(NO_FORCES, np.zeros(6), 0.0, FLOOR, 0.8, 0.0)
    with pytest.raises(ValueError):
        contact_time(NO_FORCES, np.zeros(6), -0.1, FLOOR)
