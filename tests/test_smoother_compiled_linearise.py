"""The batch graph's compiled linearisation and bounce schedule (``fmograph.smoother.compiled.linearise``,
``.motion.motion_into`` and ``.schedule``) against the ``factors`` paths they replace, bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

from factors.bounce import ContactPlane, contact_time
from factors.measurement import PinholeRig, pixel_depth_residual
from factors.motion import BallisticModel
from factors.residuals import bounce_residual, contact_gap_residual, motion_residual
from fmograph.smoother import graph
from fmograph.smoother.compiled import linearise as compiled_linearise
from fmograph.smoother.compiled import motion as compiled_motion
from fmograph.smoother.compiled import schedule as compiled_schedule
from fmograph.smoother.compiled.bounce import plane_parts
from fmograph.smoother.compiled.measurement import rig_array
from fmograph.smoother.filter import Surfaces

MODEL = BallisticModel(gravity=np.array([0.0, 0.0, -9.81]), drag=0.0194, max_step=1 / 120)


def falling_states(rng: np.random.Generator, rows: int) -> np.ndarray:
    """States a few cm to 1 m above a floor at z = 0, mostly falling fast (some rising)."""
    return np.c_[
        rng.normal(0.0, 1.0, (rows, 2)),
        rng.uniform(0.02, 1.0, rows),
        rng.normal(0.0, 5.0, (rows, 2)),
        rng.uniform(-25.0, 4.0, rows),
    ]


@pytest.mark.parametrize("rows", [3, 40])
def test_motion_into_writes_the_factors_motion_residual(rows: int) -> None:
    """Only the listed intervals are written, with ``motion_residual``'s bits (its one-row path
    for a few rows, its batched numpy path for many, substep counts mixed)."""
    rng = np.random.default_rng(1)
    states = np.c_[rng.normal(0.0, 2.0, (rows + 1, 3)), rng.normal(0.0, 15.0, (rows + 1, 3))]
    dt = rng.choice([1 / 60, 1 / 30, 0.004, 0.05], rows)
    listed = np.flatnonzero(rng.random(rows) < 0.7)
    blocks = [
        np.full((rows, 6, 6), 7.0),
        np.full((rows, 6, 6), 7.0),
        np.full((rows, 6), 7.0),
        np.full((rows, 6), 7.0),
    ]
    A_i, A_j, A_drag, b = blocks
    constants = np.array(MODEL._constants)
    compiled_motion.motion_into(
        constants, MODEL.max_step, states[:-1], states[1:], dt, listed, A_i, A_j, A_drag, b
    )
    residual, J_i, J_j, J_drag = motion_residual(MODEL, states[listed], states[listed + 1], dt[listed])
    for ours, expected in ((b, residual), (A_i, J_i), (A_j, J_j), (A_drag, J_drag)):
        np.testing.assert_array_equal(ours[listed], expected)
    others = np.setdiff1d(np.arange(rows), listed)
    assert np.all(b[others] == 7.0) and np.all(A_i[others] == 7.0)


@pytest.mark.parametrize("rows", [4, 30])
def test_bounce_into_writes_the_bounce_residual_and_the_contact_gap(rows: int) -> None:
    """Bounce rows and contact gaps (zero where the path meets the plane, the start's distance
    where the contact lies behind, the unbounced end's where it lies ahead) with the bits of
    ``bounce_residual`` and ``contact_gap_residual``, for few rows and many."""
    rng = np.random.default_rng(2)
    floor = ContactPlane(normal=np.array([0.0, 0.1, 1.0]), offset=0.0285)
    states = falling_states(rng, rows + 1)
    states[:4] = [
        [0.0, 0.0, 0.1, 1.0, 0.0, -10.0],  # meets the floor within the interval
        [0.0, 0.0, 1.0, 1.0, 0.0, -5.0],  # approaching: the contact lies ahead
        [0.0, 0.0, 0.5, 1.0, 0.0, 3.0],  # leaving: the contact lay behind
        [0.0, 0.0, -0.1, 0.0, 0.0, -2.0],  # starts beyond the plane
    ]
    dt = rng.choice([1 / 60, 1 / 30, 0.02], rows)
    dt[:4] = 1 / 60
    listed = np.arange(rows)
    A_i, A_j = np.zeros((rows, 6, 6)), np.zeros((rows, 6, 6))
    A_surface, A_drag, b = np.zeros((rows, 6, 2)), np.zeros((rows, 6)), np.zeros((rows, 6))
    gap, d_gap = np.full(rows, 5.0), np.full((rows, 6), 5.0)
    normal, offset, parts = plane_parts(floor)
    compiled_linearise.bounce_into(
        np.array(MODEL._constants), MODEL.max_step, states, dt, listed, normal, offset, parts, 0.8, 0.15,
        A_i, A_j, A_surface, A_drag, b, gap, d_gap,
    )  # fmt: skip
    residual, J_i, J_j, J_e, J_mu, J_k = bounce_residual(MODEL, states[:-1], states[1:], dt, floor, 0.8, 0.15)
    expected = (residual, J_i, J_j, J_e, J_mu, J_k)
    for ours, theirs in zip(
        (b, A_i, A_j, A_surface[:, :, 0], A_surface[:, :, 1], A_drag), expected, strict=True
    ):
        np.testing.assert_array_equal(ours, theirs)
    expected_gap, expected_d_gap = contact_gap_residual(MODEL, states[:-1], dt, floor)
    np.testing.assert_array_equal(gap, expected_gap[:, 0])
    np.testing.assert_array_equal(d_gap, expected_d_gap[:, 0])
    assert gap[0] == 0.0 and np.all(gap[1:4] != 0.0)  # a contact inside the interval; none in the others


def test_whiten_is_the_block_whitening() -> None:
    rng = np.random.default_rng(3)
    w_pp, w_vp, w_vv = rng.uniform(1, 9, 5), rng.normal(size=5), rng.uniform(1, 9, 5)
    J = rng.normal(size=(5, 6, 4))
    W = np.zeros((5, 6, 6))
    for n in range(5):
        W[n, :3, :3] = w_pp[n] * np.eye(3)
        W[n, 3:, :3] = w_vp[n] * np.eye(3)
        W[n, 3:, 3:] = w_vv[n] * np.eye(3)
    np.testing.assert_allclose(compiled_linearise.whiten(w_pp, w_vp, w_vv, J), W @ J, rtol=1e-14, atol=1e-14)


def test_measurement_rows_are_the_whitened_pixel_depth_residual() -> None:
    rng = np.random.default_rng(4)
    angle = 0.3
    rotation = np.array(
        [[1.0, 0.0, 0.0], [0.0, np.cos(angle), -np.sin(angle)], [0.0, np.sin(angle), np.cos(angle)]]
    )
    rig = PinholeRig(1000.0, 990.0, 640.0, 360.0, rotation, np.array([0.1, -0.2, 0.3]), 0.028575)
    states = np.c_[rng.normal(0.0, 0.5, (9, 2)), rng.uniform(2.0, 8.0, 9), rng.normal(0.0, 10.0, (9, 3))]
    states[:, :3] = states[:, :3] @ rotation.T + rig.translation  # in front of the camera
    meas_state = np.array([0, 2, 3, 3, 5, 8])
    measured = rng.normal(600.0, 50.0, (6, 3))
    sigma = rng.uniform(0.5, 3.0, (6, 3))
    has_depth = np.array([True, False, True, True, False, True])
    r, J = compiled_linearise.measurement_rows(rig_array(rig), states, meas_state, measured, sigma, has_depth)
    expected_r, expected_J = pixel_depth_residual(rig, states[meas_state], measured)
    expected_r, expected_J = expected_r / sigma, expected_J / sigma[:, :, None]
    expected_r[~has_depth, 2] = 0.0
    expected_J[~has_depth, 2] = 0.0
    np.testing.assert_array_equal(r, expected_r)
    np.testing.assert_array_equal(J, expected_J)


def _court_problem(states: np.ndarray) -> graph.SegmentProblem:
    """A floor, a wall and a table with edges; the camera looking along +y from y = −1."""
    planes = (
        ContactPlane(normal=np.array([0.0, 0.0, 1.0]), offset=0.0),
        ContactPlane(normal=np.array([0.0, -1.0, 0.0]), offset=-6.0),
        ContactPlane(
            normal=np.array([0.0, 0.0, 1.0]), offset=0.8, extent=np.array([[-1.0, 1.0, 0.7], [1.0, 3.0, 0.9]])
        ),
    )
    surfaces = Surfaces(planes, np.full(3, 0.8), np.full(3, 0.1), ("floor", "wall", "table"))
    camera_axes = np.array(
        [[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]]
    ).T  # columns: x, y, z (optical)
    rig = PinholeRig(1000.0, 1000.0, 640.0, 360.0, camera_axes, np.array([0.0, -1.0, 1.0]), 0.028575)
    K = states.shape[0]
    min_range = np.full(K, np.nan)
    min_range[[1, 4]] = 3.0
    return graph.SegmentProblem(
        t=np.arange(K) / 60.0,
        meas_state=np.array([0, 1, 2, 4]),
        meas_uvd=np.zeros((4, 3)),
        meas_sigma=np.ones((4, 3)),
        meas_has_depth=np.zeros(4, dtype=bool),
        model=MODEL,
        rig=rig,
        surfaces=surfaces,
        options=graph.SmootherOptions(),
        min_range=min_range,
    )


def test_volume_bounds_hold_the_ball_in_the_court_and_off_the_camera() -> None:
    """Each hinge where the documentation puts it: below the floor; beyond the wall; under the
    table's top only where the state is over the table; nearer than the box allows (weighted);
    in front of the camera's near plane only with a detection; faster than max_speed."""
    options = graph.SmootherOptions()
    states = np.array(
        [
            [0.0, 2.0, 1.5, 0.0, 0.0, 0.0],  # inside: nothing
            [0.0, 0.5, -0.05, 0.0, 0.0, 0.0],  # under the floor; its box says ≥ 3 m away
            [0.0, 6.2, 0.5, 0.0, options.max_speed + 3.0, 0.0],  # beyond the wall, too fast
            [0.0, 2.0, 0.75, 0.0, 0.0, 0.0],  # inside the table's slab, over it
            [2.5, 2.0, 0.75, 0.0, 0.0, 0.0],  # the table's level beside it: no bound; box ≥ 3 m
            [0.0, -0.9, 1.0, 0.0, 0.0, 0.0],  # at the camera, undetected: no near-plane bound
        ]
    )
    problem = _court_problem(states)
    box_weight = np.full(6, 0.5)
    keys, A, b = graph._volume_bounds(problem, states, box_weight)
    depth_1 = 1.5 - 3.0  # camera z of state 1 minus its box's range (state 4 sits at its bound)
    assert sorted(keys.tolist()) == [1, 1, 2, 2, 3]
    # Under the floor by 5 cm: the floor's row, distance/σ along its normal.
    floor_row = np.flatnonzero((keys == 1) & (A[:, 0, 2] > 0))[0]
    assert b[floor_row, 0] == pytest.approx(0.05 / graph.VOLUME_SIGMA)
    # Too near for its box: weighted by its box weight, along the optical axis (+y).
    near_row = np.flatnonzero((keys == 1) & (A[:, 0, 1] > 0))[0]
    assert b[near_row, 0] == pytest.approx(-depth_1 * 0.5 / graph.VOLUME_SIGMA)
    assert A[near_row, 0, 1] == pytest.approx(0.5 / graph.VOLUME_SIGMA)
    wall_row = np.flatnonzero((keys == 2) & (A[:, 0, 1] < 0))[0]
    assert b[wall_row, 0] == pytest.approx(0.2 / graph.VOLUME_SIGMA)
    speed_row = np.flatnonzero((keys == 2) & np.any(A[:, 0, 3:] != 0, axis=1))[0]
    assert b[speed_row, 0] == pytest.approx(-3.0 / graph.SPEED_SIGMA)
    table_row = np.flatnonzero(keys == 3)[0]
    assert b[table_row, 0] == pytest.approx(0.05 / graph.VOLUME_SIGMA)


def test_earliest_contacts_is_the_first_contact_time_over_the_planes() -> None:
    """The schedule's plane per interval against ``factors.bounce.contact_time`` per plane (its
    batched path): the earliest contact within the interval, approached fast enough."""
    rng = np.random.default_rng(5)
    planes = (
        ContactPlane(normal=np.array([0.0, 0.0, 1.0]), offset=0.0),
        ContactPlane(normal=np.array([1.0, 0.0, 0.0]), offset=-0.3),
        ContactPlane(
            normal=np.array([0.0, 0.0, 1.0]),
            offset=0.2,
            extent=np.array([[-0.5, -5.0, 0.1], [0.5, 5.0, 0.3]]),
        ),
    )
    surfaces = Surfaces(planes, np.full(3, 0.8), np.full(3, 0.1), ("floor", "wall", "table"))
    states = falling_states(rng, 200)
    states[:, 0] = rng.uniform(-0.35, 1.0, 200)
    states[:, 3] = rng.normal(-5.0, 8.0, 200)
    dt = rng.choice([1 / 60, 1 / 30], 199)
    free = rng.random(199) < 0.9
    first = compiled_schedule.earliest_contacts(
        np.array(MODEL._constants), MODEL.max_step, states, dt, free, *surfaces.contact_arrays, 9.81, 0.5
    )
    expected = np.full(199, -1)
    best = np.full(199, np.inf)
    for index, plane in enumerate(planes):
        tau = contact_time(MODEL, states[:-1], dt, plane)
        fast = -(states[:-1, 3:] @ plane.normal) >= 0.5
        ok = free & np.isfinite(tau) & (tau >= 0) & (tau <= dt) & (tau < best) & fast
        best[ok] = tau[ok]
        expected[ok] = index
    np.testing.assert_array_equal(first, expected)
    assert set(np.unique(first).tolist()) == {-1, 0, 1, 2}


def test_a_quick_return_to_the_same_plane_is_dropped_unless_a_hit_came_between() -> None:
    t = np.arange(8) / 60.0
    planes = np.array([0, -1, 0, -1, 1, 1, 0, -1])
    kinds = np.array([1, 0, 1, 0, 1, 1, 2, 0])  # interval 6 is a hit
    compiled_schedule.drop_quick_returns(planes, kinds, t, 0.1, 2)
    np.testing.assert_array_equal(planes, [0, -1, -1, -1, 1, -1, 0, -1])
