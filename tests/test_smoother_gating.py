"""fmograph.smoother.gating: the few-candidate closed form against the general numpy path."""

from __future__ import annotations

import numpy as np
import pytest

from factors.measurement import PinholeRig, predict_pixel_depth
from fmograph.smoother import gating
from fmograph.smoother.gating import candidate_innovations, kalman_update
from fmograph.smoother.options import SmootherOptions
from fmograph.smoother.setup import Measurements

FIELDS = ("residual", "jacobian", "pixel_distance2", "depth_distance2", "joint_distance2")


def scene(seed: int) -> tuple[PinholeRig, np.ndarray, np.ndarray, Measurements]:
    """A tilted camera, a state in view with a random covariance and 8 detections around it."""
    rng = np.random.default_rng(seed)
    rotation, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    rotation *= np.sign(np.linalg.det(rotation))
    rig = PinholeRig(1050.0, 1050.0, 640.0, 360.0, rotation, rng.normal(size=3), 0.028575)
    in_camera = np.array([rng.uniform(-1, 1), rng.uniform(-0.6, 0.6), rng.uniform(0.8, 9.0)])
    x = np.concatenate([rotation @ in_camera + rig.translation, rng.normal(scale=10.0, size=3)])
    root = rng.normal(size=(6, 6))
    P = root @ root.T * rng.uniform(1e-4, 0.5)
    count = 8
    uvd = predict_pixel_depth(rig, x[:3]) + rng.normal(size=(count, 3)) * [6.0, 6.0, 0.3]
    depth = np.where(rng.random(count) < 0.3, np.nan, uvd[:, 2])
    meas = Measurements(
        row=np.arange(count),
        frame=np.zeros(count, dtype=int),
        t=np.zeros(count),
        uv=uvd[:, :2],
        depth=depth,
        pixel_sigma=rng.uniform(1.0, 3.0, count),
        depth_sigma=rng.uniform(0.02, 0.3, count),
        conf=np.ones(count),
    )
    return rig, x, P, meas


@pytest.mark.parametrize("seed", range(6))
def test_few_candidates_match_the_general_solve(seed: int, monkeypatch: pytest.MonkeyPatch) -> None:
    rig, x, P, meas = scene(seed)
    for index in (np.array([3]), np.array([5, 0]), np.array([1, 2, 7]), np.arange(8)):
        fast = candidate_innovations(rig, x, P, meas, index)
        with monkeypatch.context() as patch:
            patch.setattr(gating, "_FEW_CANDIDATES", 0)
            general = candidate_innovations(rig, x, P, meas, index)
        np.testing.assert_array_equal(fast.index, index)
        for name in FIELDS:
            np.testing.assert_allclose(getattr(fast, name), getattr(general, name), rtol=1e-12, atol=1e-12)
        assert np.isnan(fast.residual[:, 2]).tolist() == np.isnan(meas.depth[index]).tolist()


def test_a_degenerate_prediction_falls_back_to_the_general_path() -> None:
    rig, x, P, meas = scene(0)
    broken = x.copy()
    broken[0] = np.nan
    innov = candidate_innovations(rig, broken, P, meas, np.array([0, 1]))
    assert innov.residual.shape == (2, 3) and np.all(np.isnan(innov.pixel_distance2))


def test_kalman_update_is_the_joseph_form() -> None:
    rig, x, P, meas = scene(1)
    innov = candidate_innovations(rig, x, P, meas, np.array([0]))
    H = innov.jacobian[0, :2]
    R = np.diag([2.0, 2.0])
    residual = np.nan_to_num(innov.residual[0, :2])
    x_new, P_new = kalman_update(x, P, residual, H, R)
    K = P @ H.T @ np.linalg.inv(H @ P @ H.T + R)
    np.testing.assert_allclose(x_new, x - K @ residual, rtol=1e-9, atol=1e-12)
    I_KH = np.eye(6) - K @ H
    np.testing.assert_allclose(P_new, I_KH @ P @ I_KH.T + K @ R @ K.T, rtol=1e-9, atol=1e-12)
    np.testing.assert_array_equal(P_new, P_new.T)


def test_a_depth_is_a_bleed_where_the_posterior_says_so() -> None:
    """The bleed test is Bayes' rule between the ball's Gaussian reading and a bleed that reads
    something spread uniformly up to the plane behind or that plane itself (each with the bleed
    rate, blurred by the same noise): checked against the posterior computed by hand, and it
    never calls a depth in front of the track a bleed."""
    from math import erf, exp, pi, sqrt

    from fmograph.smoother.gating import bleed_more_likely

    sigma, span, rate = 0.3, 3.0, 0.05
    behind = np.linspace(-1.5, 3.5, 501)
    decided = bleed_more_likely(behind, np.full(behind.shape, sigma**2), np.full(behind.shape, span), rate)

    def gaussian(d: float) -> float:
        return exp(-0.5 * (d / sigma) ** 2) / (sqrt(2 * pi) * sigma)

    def bleed_density(d: float) -> float:
        cdf = lambda x: 0.5 * (1.0 + erf(x / sqrt(2.0)))  # noqa: E731
        between = (cdf(d / sigma) - cdf((d - span) / sigma)) / span
        return rate * (between + gaussian(d - span))

    by_hand = [d > 0 and bleed_density(d) > (1 - 2 * rate) * gaussian(d) for d in behind]
    np.testing.assert_array_equal(decided, by_hand)
    assert not decided[behind < 0].any()
    # For a few metres of span the boundary sits near 3σ behind, inside the 3.9σ χ² gate.
    boundary = behind[np.argmax(decided)] / sigma
    assert 2.7 < boundary < 3.2
    # A depth that reads the plane itself is a bleed sooner: with the ball 2.5σ in front of the
    # wall a reading at the wall is one (a bleed spread uniformly up to the wall would not be:
    # its density there is half the bleed rate over the span), the ball's own reading is not.
    near = 2.5 * sigma
    at_wall = bleed_more_likely(np.array([near, 0.3 * sigma]), sigma**2, near, rate)
    assert at_wall.tolist() == [True, False]
    assert rate * 0.5 / near < (1 - 2 * rate) * gaussian(near)
    # A wider spread of possible bleeds (a far wall) makes any one bleed less likely: the gate widens.
    wide = bleed_more_likely(behind, np.full(behind.shape, sigma**2), np.full(behind.shape, 30.0), rate)
    assert behind[np.argmax(wide)] > behind[np.argmax(decided)]
    # No room behind (the track at or beyond the plane): nothing is a bleed; nor, with a span far
    # under σ (the ball at the wall), is a depth just behind it: the two readings coincide.
    assert not bleed_more_likely(np.array([1.0]), np.array([sigma**2]), np.array([0.0]), rate)[0]
    assert not bleed_more_likely(np.linspace(0.01, 0.9, 90), sigma**2, 0.05, rate).any()


def _one_reading(
    depth: float, background: float, position_sd: float
) -> tuple[Measurements, gating.CandidateInnovations, np.ndarray]:
    """A camera at the origin looking along +z, the ball predicted 6 m ahead (depth to its near
    surface ≈ 5.97 m), one detection at its pixel reading ``depth`` with a plane ``background``
    behind it."""
    rig = PinholeRig(1000.0, 1000.0, 640.0, 360.0, np.eye(3), np.zeros(3), 0.028575)
    x = np.array([0.0, 0.0, 6.0, 0.0, 0.0, 0.0])
    P = np.diag([position_sd**2] * 3 + [1.0] * 3)
    meas = Measurements(
        row=np.arange(1),
        frame=np.zeros(1, dtype=int),
        t=np.zeros(1),
        uv=np.array([[640.0, 360.0]]),
        depth=np.array([depth]),
        pixel_sigma=np.array([2.0]),
        depth_sigma=np.array([0.16]),
        conf=np.ones(1),
        background=np.array([background]),
    )
    return meas, candidate_innovations(rig, x, P, meas, np.arange(1)), P


def test_a_depth_that_reads_the_plane_behind_a_confident_prediction_is_dropped() -> None:
    rate = 0.05
    # The wall 0.6 m behind a prediction known to 5 cm: a reading at the wall is 3.4σ from the
    # ball's, inside the χ² gate (3.9σ), and far likelier the wall's.
    meas, innov, P = _one_reading(6.55, 6.57, 0.05)
    assert 9.0 < innov.depth_distance2[0] < SmootherOptions().gate_depth
    assert gating.reads_background(meas, innov, 0, P, rate)
    # Nothing is a bleed without its prior, without a plane behind, or read off the plane.
    assert not gating.reads_background(meas, innov, 0, P, 0.0)
    no_plane, innov_no_plane, _ = _one_reading(6.55, np.nan, 0.05)
    assert not gating.reads_background(no_plane, innov_no_plane, 0, P, rate)
    off_plane, innov_off, _ = _one_reading(6.55, 8.0, 0.05)
    assert not gating.reads_background(off_plane, innov_off, 0, P, rate)
    # The ball's own reading at the prediction, with the wall right behind it, is kept.
    at_ball, innov_at_ball, _ = _one_reading(5.99, 6.1, 0.05)
    assert not gating.reads_background(at_ball, innov_at_ball, 0, P, rate)
    # A broad prediction (a new track's range known to 40 cm) keeps the reading at the wall: the
    # plane is not 3σ behind it.
    broad, innov_broad, P_broad = _one_reading(6.55, 6.57, 0.4)
    assert not gating.reads_background(broad, innov_broad, 0, P_broad, rate)


# --- sharing a frame's candidates among hypotheses -----------------------------------------------


def test_assign_nearest_gives_a_candidate_to_the_closest_hypothesis_of_equal_standing() -> None:
    equal = np.array([1, 1]), np.array([0.5, 0.5])
    # One candidate, two hypotheses of one frame each: the second predicted it far better.
    assert gating.assign_nearest(np.array([[3.0], [0.2]]), *equal, 9.0).tolist() == [-1, 0]
    # Each takes its own nearest when they differ; outside the gate nothing is taken.
    distance2 = np.array([[0.5, 4.0, 50.0], [0.1, 3.0, 60.0]])
    assert gating.assign_nearest(distance2, *equal, 9.0).tolist() == [1, 0]
    far = np.array([[20.0, 30.0]])
    assert gating.assign_nearest(far, np.array([1]), np.array([0.5]), 9.0).tolist() == [-1]


def test_assign_nearest_ranks_by_standing_then_the_detectors_belief() -> None:
    # A seed one frame old is broad, so near everything; the one with three detections keeps its own.
    distance2 = np.array([[2.5, 40.0], [0.1, 0.3]])
    assert gating.assign_nearest(distance2, np.array([3, 1]), np.array([0.5, 0.5]), 9.0).tolist() == [0, 1]
    # Two seeds: the one on a box the detector believes is the ball takes the detection, even
    # where a faint blob just ahead of the ball lies nearer its next position.
    ahead = np.array([[1.0], [0.2]])
    assert gating.assign_nearest(ahead, np.array([1, 1]), np.array([0.8, 0.06]), 9.0).tolist() == [0, -1]
    assert gating.assign_nearest(np.zeros((0, 2)), np.zeros(0), np.zeros(0), 9.0).tolist() == []
