"""factors.rolling and residuals.rolling_residual: a ball held on a plane while it moves along it."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from factors import (
    BallisticModel,
    ContactPlane,
    central_difference,
    plane_basis,
    rolling_covariance,
    rolling_model,
    rolling_residual,
)

RADIUS = 0.028575
GRAVITY = np.array([0.0, 0.0, -9.81])
FLOOR = ContactPlane(np.array([0.0, 0.0, 1.0]), RADIUS)
# A ramp tilted 20° about x: gravity keeps a part along it.
RAMP = ContactPlane(np.array([0.0, np.sin(np.radians(20.0)), np.cos(np.radians(20.0))]), 0.4)


def rolling_pairs(plane: ContactPlane, rows: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    basis = plane_basis(plane)
    along = rng.normal(scale=1.0, size=(rows, 2)) @ basis[:2]
    position = along + plane.offset * plane.normal + rng.normal(scale=0.01, size=(rows, 1)) * plane.normal
    velocity = (
        rng.normal(scale=3.0, size=(rows, 2)) @ basis[:2]
        + rng.normal(scale=0.1, size=(rows, 1)) * plane.normal
    )
    x_i = np.hstack([position, velocity])
    return x_i, x_i + rng.normal(scale=0.05, size=(rows, 6))


@pytest.mark.parametrize("plane", [FLOOR, RAMP], ids=["floor", "ramp"])
def test_plane_basis_is_orthonormal_with_the_normal_last(plane: ContactPlane) -> None:
    basis = plane_basis(plane)
    np.testing.assert_allclose(basis @ basis.T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(basis[2], plane.normal)


@pytest.mark.parametrize("plane", [FLOOR, RAMP], ids=["floor", "ramp"])
@pytest.mark.parametrize("dt", [1 / 60, 0.1])
def test_rolling_jacobians_match_a_numerical_derivative(plane: ContactPlane, dt: float) -> None:
    model = BallisticModel(GRAVITY, drag=0.0195, accel_psd=4.0)
    x_i, x_j = rolling_pairs(plane, 5, seed=1)
    residual, d_i, d_j, d_drag = rolling_residual(model, x_i, x_j, dt, plane)
    assert residual.shape == (5, 6)
    for derivative, function, at in (
        (d_i, lambda x: rolling_residual(model, x, x_j, dt, plane)[0], x_i),
        (d_j, lambda x: rolling_residual(model, x_i, x, dt, plane)[0], x_j),
    ):
        np.testing.assert_allclose(derivative, central_difference(function, at), rtol=1e-6, atol=1e-7)
    step = 1e-6
    numeric_drag = (
        rolling_residual(replace(model, drag=0.0195 + step), x_i, x_j, dt, plane)[0]
        - rolling_residual(replace(model, drag=0.0195 - step), x_i, x_j, dt, plane)[0]
    ) / (2 * step)
    np.testing.assert_allclose(d_drag, numeric_drag, rtol=1e-6, atol=1e-7)
    # The normal rows are the end state's contact and normal speed.
    np.testing.assert_allclose(residual[:, 2], plane.signed_distance(x_j[:, :3]))
    np.testing.assert_allclose(residual[:, 5], x_j[:, 3:] @ plane.normal)


@pytest.mark.parametrize("plane", [FLOOR, RAMP], ids=["floor", "ramp"])
def test_a_ball_rolling_on_the_plane_has_zero_residual(plane: ContactPlane) -> None:
    """The plane's reaction cancels gravity's normal part: a ball on the plane stays on it."""
    model = BallisticModel(GRAVITY, drag=0.0195)
    basis = plane_basis(plane)
    start = np.concatenate([plane.offset * plane.normal + 0.3 * basis[0], 4.0 * basis[1] - 1.0 * basis[0]])
    end = rolling_model(model, plane).propagate(start, 0.05)
    assert abs(plane.signed_distance(end[:3])) < 1e-12 and abs(end[3:] @ plane.normal) < 1e-12
    np.testing.assert_allclose(rolling_residual(model, start, end, 0.05, plane)[0], 0.0, atol=1e-12)
    # The same ball under free flight falls through the floor: its residual is far from zero.
    free_end = model.propagate(start, 0.05)
    assert abs(rolling_residual(model, start, free_end, 0.05, plane)[0][5]) > 0.1
    if plane is RAMP:  # along a slope gravity still accelerates the ball downhill
        assert float((end[3:] - start[3:]) @ GRAVITY) > 0.0


def test_rolling_covariance_separates_the_contact_rows() -> None:
    model = BallisticModel(GRAVITY, accel_psd=4.0)
    covariance = rolling_covariance(model, 1 / 60, 0.02, 0.1)
    assert covariance[2, 2] == pytest.approx(0.02**2) and covariance[5, 5] == pytest.approx(0.1**2)
    for row in (2, 5):
        assert np.count_nonzero(covariance[row]) == 1
    Q = model.Q(1 / 60)
    keep = [0, 1, 3, 4]
    np.testing.assert_allclose(covariance[np.ix_(keep, keep)], Q[np.ix_(keep, keep)])
    np.linalg.cholesky(covariance)  # positive definite
