"""factors.gtsam_adapters: the numpy factors inside GTSAM graphs."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from factors import (
    BallisticModel,
    ContactPlane,
    PinholeRig,
    bounce_residual,
    contact_gap_residual,
    contact_time,
    hit_residual,
    lifted_motion_residual,
    motion_residual,
    pixel_depth_residual,
    pixel_residual,
    predict_pixel_depth,
    propagate_bounce,
    rolling_covariance,
    rolling_residual,
)
from factors.gtsam_adapters import (
    bounce_factor,
    contact_gap_factor,
    hit_factor,
    lifted_motion_factor,
    motion_factor,
    pixel_depth_factor,
    pixel_factor,
    rolling_factor,
    state_prior,
    surface_prior,
)

RADIUS = 0.028575
FPS = 60.0
DT = 1 / FPS
# World = camera frame (OpenCV: y down), so gravity is +y and the floor's normal is −y.
MODEL = BallisticModel(np.array([0.0, 9.81, 0.0]), drag=0.0195, accel_psd=1.0)
RIG = PinholeRig(1050.0, 1050.0, 640.0, 360.0, np.eye(3), np.zeros(3), RADIUS)
FLOOR_Y = 1.0
FLOOR = ContactPlane(np.array([0.0, -1.0, 0.0]), -FLOOR_Y + RADIUS)
MEASUREMENT_SIGMAS = np.array([1.0, 1.0, 0.01])


def state_key(index: int) -> int:
    return gtsam.symbol("x", index)


SURFACE = gtsam.symbol("s", 0)
DRAG = gtsam.symbol("k", 0)
LIFT = gtsam.symbol("l", 0)


def simulate(start: np.ndarray, frames: int, restitution: float = 0.8, friction: float = 0.1):
    """States at each frame and the index of the interval that holds the floor bounce (or None)."""
    states = [start]
    bounce_interval = None
    for frame in range(frames - 1):
        tau = contact_time(MODEL, states[-1], DT, FLOOR)
        if np.isfinite(tau):
            bounce_interval = frame
            states.append(propagate_bounce(MODEL, states[-1], DT, FLOOR, restitution, friction))
        else:
            states.append(MODEL.propagate(states[-1], DT))
    return np.array(states), bounce_interval


def add_detections(graph: gtsam.NonlinearFactorGraph, truth: np.ndarray) -> None:
    measured = predict_pixel_depth(RIG, truth[:, :3])
    for index, row in enumerate(measured):
        graph.add(pixel_depth_factor(state_key(index), RIG, row, MEASUREMENT_SIGMAS))


def perturbed_initial(truth: np.ndarray, seed: int) -> gtsam.Values:
    rng = np.random.default_rng(seed)
    values = gtsam.Values()
    for index, row in enumerate(truth):
        noise = np.concatenate([rng.normal(scale=0.03, size=3), rng.normal(scale=0.3, size=3)])
        values.insert(state_key(index), row + noise)
    return values


def optimise(graph: gtsam.NonlinearFactorGraph, initial: gtsam.Values) -> gtsam.Values:
    parameters = gtsam.LevenbergMarquardtParams()
    parameters.setRelativeErrorTol(1e-12)
    parameters.setAbsoluteErrorTol(1e-12)
    parameters.setMaxIterations(50)
    return gtsam.LevenbergMarquardtOptimizer(graph, initial, parameters).optimize()


def test_parabola_graph_recovers_the_truth_to_a_millimetre() -> None:
    truth, bounce_interval = simulate(np.array([-1.0, -0.5, 4.0, 6.0, -2.0, 1.0]), 31)
    assert bounce_interval is None
    graph = gtsam.NonlinearFactorGraph()
    initial = perturbed_initial(truth, seed=0)
    graph.add(state_prior(state_key(0), initial.atVector(state_key(0)), np.diag([1.0] * 3 + [100.0] * 3)))
    for index in range(30):
        graph.add(motion_factor(state_key(index), state_key(index + 1), MODEL, DT))
    add_detections(graph, truth)
    result = optimise(graph, initial)
    estimate = np.array([result.atVector(state_key(index)) for index in range(31)])
    assert np.abs(estimate[:, :3] - truth[:, :3]).max() < 1e-3
    assert np.abs(estimate[:, 3:] - truth[:, 3:]).max() < 1e-2
    at_truth = gtsam.Values()
    for index, row in enumerate(truth):
        at_truth.insert(state_key(index), row)
    assert graph.error(result) <= graph.error(at_truth)  # the optimum; only the weak prior separates them


def test_bounce_graph_recovers_the_restitution() -> None:
    truth, bounce_interval = simulate(np.array([-0.5, 0.3, 4.0, 3.0, 2.0, 0.5]), 30)
    assert bounce_interval is not None and 3 < bounce_interval < 26
    graph = gtsam.NonlinearFactorGraph()
    initial = perturbed_initial(truth, seed=1)
    initial.insert(SURFACE, np.array([0.6, 0.05]))
    graph.add(state_prior(state_key(0), initial.atVector(state_key(0)), np.diag([1.0] * 3 + [100.0] * 3)))
    # One bounce pins e to about ±0.05 against the process noise, so the prior must be weaker than that
    # not to pull the estimate by more than the 1e-3 asked of it.
    graph.add(surface_prior(SURFACE, 0.6, 0.05, np.array([3.0, 3.0])))
    bounce_noise = gtsam.noiseModel.Gaussian.Covariance(MODEL.Q(DT))
    for index in range(len(truth) - 1):
        if index == bounce_interval:
            factor = bounce_factor(
                state_key(index), state_key(index + 1), SURFACE, MODEL, DT, FLOOR, bounce_noise
            )
            graph.add(factor)
        else:
            graph.add(motion_factor(state_key(index), state_key(index + 1), MODEL, DT))
    add_detections(graph, truth)
    result = optimise(graph, initial)
    restitution, friction = result.atVector(SURFACE)
    assert restitution == pytest.approx(0.8, abs=1e-3)
    assert friction == pytest.approx(0.1, abs=1e-2)


def whitened(noise: gtsam.noiseModel.Base, residual: np.ndarray, jacobian: np.ndarray):
    sqrt_information = noise.R()
    return sqrt_information @ jacobian, -sqrt_information @ residual


def assert_linearisation_matches(
    factor: gtsam.CustomFactor, values: gtsam.Values, residual: np.ndarray, jacobian: np.ndarray
) -> None:
    linear = factor.linearize(values)
    A, b = linear.jacobian()
    expected_A, expected_b = whitened(factor.noiseModel(), residual, jacobian)
    np.testing.assert_allclose(A, expected_A, rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(b, expected_b, rtol=1e-12, atol=1e-9)
    assert factor.error(values) == pytest.approx(0.5 * float(expected_b @ expected_b), rel=1e-12)


def test_linearised_adapters_equal_the_numpy_jacobians() -> None:
    x_i = np.array([0.1, 0.2, 3.0, 4.0, 3.0, -1.0])
    x_j = MODEL.propagate(x_i, DT) + 0.01
    values = gtsam.Values()
    values.insert(state_key(0), x_i)
    values.insert(state_key(1), x_j)
    values.insert(SURFACE, np.array([0.75, 0.15]))
    values.insert(DRAG, np.array([0.03]))

    r, d_i, d_j, _ = motion_residual(MODEL, x_i, x_j, DT)
    factor = motion_factor(state_key(0), state_key(1), MODEL, DT)
    assert_linearisation_matches(factor, values, r, np.hstack([d_i, d_j]))

    heavier = BallisticModel(MODEL.gravity, drag=0.03)
    r, d_i, d_j, d_k = motion_residual(heavier, x_i, x_j, DT)
    factor = motion_factor(state_key(0), state_key(1), MODEL, DT, key_drag=DRAG)
    assert_linearisation_matches(factor, values, r, np.hstack([d_i, d_j, d_k[:, None]]))

    lift = np.array([0.1, -0.2, 0.05])
    values.insert(LIFT, lift)
    r, d_i, d_j, _, d_s = lifted_motion_residual(MODEL, x_i, x_j, DT, lift)
    factor = lifted_motion_factor(state_key(0), state_key(1), LIFT, MODEL, DT)
    assert_linearisation_matches(factor, values, r, np.hstack([d_i, d_j, d_s]))

    falling = np.array([0.1, FLOOR_Y - RADIUS - 0.05, 3.0, 2.0, 6.0, 0.5])
    after = values.atVector(state_key(1))
    values.update(state_key(0), falling)
    noise = gtsam.noiseModel.Isotropic.Sigma(6, 0.01)
    r, d_i, d_j, d_e, d_mu, _ = bounce_residual(MODEL, falling, after, DT, FLOOR, 0.75, 0.15)
    factor = bounce_factor(state_key(0), state_key(1), SURFACE, MODEL, DT, FLOOR, noise)
    assert_linearisation_matches(factor, values, r, np.hstack([d_i, d_j, d_e[:, None], d_mu[:, None]]))

    r, d_i, d_j = hit_residual(falling, after, DT)
    factor = hit_factor(state_key(0), state_key(1), DT, 0.02)
    assert_linearisation_matches(factor, values, r, np.hstack([d_i, d_j]))

    r, d_i, d_j, _ = rolling_residual(MODEL, falling, after, DT, FLOOR)
    factor = rolling_factor(state_key(0), state_key(1), MODEL, DT, FLOOR, 0.02, 0.1)
    assert_linearisation_matches(factor, values, r, np.hstack([d_i, d_j]))
    information = np.linalg.inv(rolling_covariance(MODEL, DT, 0.02, 0.1))
    assert factor.error(values) == pytest.approx(0.5 * float(r @ information @ r), rel=1e-9)

    short = falling.copy()
    short[1] -= 0.5  # half a metre above the floor: falling, the interval's path does not reach it
    values.update(state_key(0), short)
    r, d_i = contact_gap_residual(MODEL, short, DT, FLOOR)
    assert abs(r[0]) > 0.1
    factor = contact_gap_factor(state_key(0), MODEL, DT, FLOOR, 0.01)
    assert_linearisation_matches(factor, values, r, d_i)
    values.update(state_key(0), falling)

    measured = np.array([700.0, 500.0, 3.0])
    r, jacobian = pixel_depth_residual(RIG, falling, measured)
    factor = pixel_depth_factor(state_key(0), RIG, measured, MEASUREMENT_SIGMAS)
    assert_linearisation_matches(factor, values, r, jacobian)
    r, jacobian = pixel_residual(RIG, falling, measured[:2])
    factor = pixel_factor(state_key(0), RIG, measured[:2], np.array([2.0, 2.0]))
    assert_linearisation_matches(factor, values, r, jacobian)


def test_robust_measurements_down_weight_outliers() -> None:
    state = np.array([0.1, 0.2, 3.0, 0.0, 0.0, 0.0])
    values = gtsam.Values()
    values.insert(state_key(0), state)
    outlier = predict_pixel_depth(RIG, state[:3]) + np.array([80.0, 0.0, 0.0])
    plain = pixel_depth_factor(state_key(0), RIG, outlier, MEASUREMENT_SIGMAS)
    huber = pixel_depth_factor(state_key(0), RIG, outlier, MEASUREMENT_SIGMAS, robust="huber")
    cauchy = pixel_depth_factor(state_key(0), RIG, outlier, MEASUREMENT_SIGMAS, robust="cauchy", robust_k=1.0)
    assert plain.error(values) == pytest.approx(0.5 * 80.0**2)
    assert cauchy.error(values) < huber.error(values) < 0.1 * plain.error(values)
    with pytest.raises(ValueError):
        pixel_factor(state_key(0), RIG, outlier[:2], np.ones(2), robust="tukey")


def test_priors_are_built_in_factors() -> None:
    prior = state_prior(state_key(0), np.arange(6.0), np.eye(6) * 4.0)
    assert isinstance(prior, gtsam.PriorFactorVector)
    values = gtsam.Values()
    values.insert(state_key(0), np.arange(6.0) + 2.0)
    assert prior.error(values) == pytest.approx(0.5 * 6 * (2.0 / 2.0) ** 2)
    surface = surface_prior(SURFACE, 0.8, 0.1, np.array([0.1, 0.05]))
    values.insert(SURFACE, np.array([0.9, 0.1]))
    assert surface.error(values) == pytest.approx(0.5)


def test_motion_factor_over_zero_dt_needs_explicit_noise() -> None:
    with pytest.raises(ValueError):
        motion_factor(state_key(0), state_key(1), MODEL, 0.0)
    factor = motion_factor(state_key(0), state_key(1), MODEL, 0.0, gtsam.noiseModel.Isotropic.Sigma(6, 1e-3))
    values = gtsam.Values()
    values.insert(state_key(0), np.ones(6))
    values.insert(state_key(1), np.ones(6))
    assert factor.error(values) == 0.0
