"""Launch states from depth points: exact on a clean gravity flight, unmoved by a bled depth."""

from __future__ import annotations

import numpy as np
import pytest

from fmograph.smoother.launch import LAUNCH_STATES, fitted_state, launch_velocity

GRAVITY = np.array([0.0, 0.0, -9.81])


def _flight(n: int = 30, fps: float = 60.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    t = np.arange(n) / fps
    p0, v0 = np.array([1.0, 2.0, 1.5]), np.array([3.0, 18.0, 4.0])
    positions = p0 + v0 * t[:, None] + 0.5 * GRAVITY * t[:, None] ** 2
    return t, positions, np.column_stack([positions, v0 + GRAVITY * t[:, None]])


@pytest.mark.parametrize("direction", [1, -1])
def test_launch_velocity_is_the_flights_velocity_despite_a_bled_depth(direction: int) -> None:
    t, positions, states = _flight()
    anchor = 15
    point_state = np.arange(t.size)
    points = positions.copy()
    # A depth that read the wall 3 m behind, one state beside the anchor.
    points[anchor + direction] += np.array([0.0, 3.0, 0.0])
    launched = launch_velocity(GRAVITY, t, positions[anchor], anchor, point_state, points, direction)
    assert launched is not None
    np.testing.assert_allclose(launched[:3], positions[anchor])
    np.testing.assert_allclose(launched[3:], states[anchor, 3:], atol=1e-9)


def test_launch_velocity_needs_three_points_on_its_side() -> None:
    t, positions, _ = _flight()
    point_state = np.array([3, 4, 20, 21])  # two after state 2, two beyond LAUNCH_STATES of it
    assert LAUNCH_STATES < 20 - 2
    assert launch_velocity(GRAVITY, t, positions[2], 2, point_state, positions[point_state], 1) is None


def test_fitted_state_recovers_the_state_and_drops_a_bled_depth() -> None:
    t, positions, states = _flight()
    noise = np.random.default_rng(0).normal(0.0, 0.01, positions.shape)
    points = positions + noise
    points[12] += np.array([0.0, 2.5, 0.0])
    fitted = fitted_state(GRAVITY, t, 14, np.arange(t.size), points)
    assert fitted is not None
    assert np.linalg.norm(fitted[:3] - states[14, :3]) < 0.02
    assert np.linalg.norm(fitted[3:] - states[14, 3:]) < 0.5
    # Three points cannot both fit a state and show which of them bled.
    assert fitted_state(GRAVITY, t, 14, np.arange(12, 15), points[12:15]) is None
