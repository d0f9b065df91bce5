"""The segment graph against an RTS smoother, and its bounce / hit machinery."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from filterpy.kalman import rts_smoother

from factors.bounce import ContactPlane, contact_time, propagate_bounce
from factors.measurement import PinholeRig, pixel_depth_residual, predict_pixel_depth
from factors.motion import BallisticModel
from factors.residuals import hit_residual
from fmograph.smoother.filter import Surfaces
from fmograph.smoother.graph import BOUNCE, HIT, MOTION, SegmentProblem, hit_sigma, solve_segment
from fmograph.smoother.options import SmootherOptions

RIG = PinholeRig(
    fx=530.0, fy=530.0, cx=640.0, cy=360.0, rotation=np.eye(3), translation=np.zeros(3), radius=0.028575
)
GRAVITY = np.array([0.0, 9.81, 0.0])


def _flight(
    model: BallisticModel,
    x0: np.ndarray,
    count: int,
    dt: float,
    plane: ContactPlane | None = None,
    restitution: float = 0.8,
) -> np.ndarray:
    states = [np.asarray(x0, float)]
    for _ in range(count - 1):
        x = states[-1]
        tau = contact_time(model, x[None], np.array([dt]), plane)[0] if plane is not None else np.nan
        if np.isfinite(tau):
            states.append(propagate_bounce(model, x[None], np.array([dt]), plane, restitution, 0.0)[0])
        else:
            states.append(model.propagate(x, dt))
    return np.array(states)


def _problem(
    states: np.ndarray,
    t: np.ndarray,
    model: BallisticModel,
    surfaces: Surfaces,
    rng: np.random.Generator,
    depth_every: int = 1,
    options: SmootherOptions | None = None,
    prior=None,
) -> SegmentProblem:
    options = options or SmootherOptions()
    truth = predict_pixel_depth(RIG, states[:, :3])
    sigma = np.column_stack([np.full(len(t), 1.5), np.full(len(t), 1.5), 0.02 + 0.004 * truth[:, 2] ** 2])
    has_depth = (np.arange(len(t)) % depth_every) == 0
    measured = truth + rng.normal(size=truth.shape) * sigma
    measured[~has_depth, 2] = 0.0
    return SegmentProblem(
        t=t,
        meas_state=np.arange(len(t)),
        meas_uvd=measured,
        meas_sigma=sigma,
        meas_has_depth=has_depth,
        model=model,
        rig=RIG,
        surfaces=surfaces,
        options=options,
        first_state_prior=prior,
    )


NO_SURFACES = Surfaces(planes=(), restitution=np.zeros(0), friction=np.zeros(0), names=())


def test_graph_matches_rts_smoother_on_linear_gaussian_problem() -> None:
    """No drag, no bounce: the motion is linear; at the solution the graph is the RTS smoother
    of the problem linearised there (an iterated extended smoother's fixed point)."""
    rng = np.random.default_rng(4)
    model = BallisticModel(GRAVITY, drag=0.0, accel_psd=2.0)
    dt = 1.0 / 60.0
    t = dt * np.arange(80)
    states = _flight(model, np.array([-1.0, -0.5, 5.0, 6.0, -3.0, 4.0]), 80, dt)
    prior = (states[0] + np.array([0.1, -0.1, 0.2, 1.0, 0.5, -0.5]), np.diag([0.5] * 3 + [5.0] * 3) ** 2)
    problem = _problem(
        states,
        t,
        model,
        NO_SURFACES,
        rng,
        depth_every=2,
        prior=prior,
        # The configured σ as they are: the RTS smoother knows no a posteriori variance factor.
        options=SmootherOptions(convergence_tolerance=1e-13, scale_covariance=False),
    )
    solution = solve_segment(problem, states + rng.normal(0, 0.05, states.shape))
    assert solution.converged

    # RTS on the problem linearised at the solution: z_lin = z − h(x*) + H x*.
    residual, H = pixel_depth_residual(RIG, solution.states, problem.meas_uvd)
    F = np.eye(6)
    F[:3, 3:] = dt * np.eye(3)
    offset = np.concatenate([0.5 * GRAVITY * dt**2, GRAVITY * dt])
    Q = model.Q(dt)
    x, P = prior[0].copy(), prior[1].copy()
    means, covs = [], []
    for k in range(len(t)):
        if k > 0:
            x, P = F @ x + offset, F @ P @ F.T + Q
        rows = [0, 1, 2] if problem.meas_has_depth[k] else [0, 1]
        Hk = H[k, rows]
        z_lin = (problem.meas_uvd[k] - (residual[k] + problem.meas_uvd[k]) + H[k] @ solution.states[k])[rows]
        R = np.diag(problem.meas_sigma[k, rows] ** 2)
        S = Hk @ P @ Hk.T + R
        K = P @ Hk.T @ np.linalg.inv(S)
        x = x + K @ (z_lin - Hk @ x)
        P = (np.eye(6) - K @ Hk) @ P
        means.append(x)
        covs.append(P)
    # filterpy's RTS handles x' = F x; fold the gravity offset in with an augmented constant state.
    Fa = np.eye(7)
    Fa[:6, :6] = F
    Fa[:6, 6] = offset
    Qa = np.zeros((7, 7))
    Qa[:6, :6] = Q
    Xs = np.array([np.r_[m, 1.0] for m in means])
    Ps = np.zeros((len(t), 7, 7))
    Ps[:, :6, :6] = covs
    Ps[:, 6, 6] = 1e-30
    smoothed, smoothed_cov, _, _ = rts_smoother(Xs, Ps, [Fa] * len(t), [Qa] * len(t))
    np.testing.assert_allclose(solution.states, smoothed[:, :6], atol=1e-6)
    np.testing.assert_allclose(solution.covariances, smoothed_cov[:, :6, :6], atol=1e-6, rtol=1e-5)


def test_bounce_interval_is_found_and_restitution_estimated() -> None:
    rng = np.random.default_rng(1)
    model = BallisticModel(GRAVITY, drag=0.019, accel_psd=1.0)
    floor = ContactPlane(normal=np.array([0.0, -1.0, 0.0]), offset=-1.5 + 0.028575)
    surfaces = Surfaces(
        planes=(floor,), restitution=np.array([0.7]), friction=np.array([0.0]), names=("floor",)
    )
    dt = 1.0 / 60.0
    t = dt * np.arange(90)
    states = _flight(model, np.array([-1.0, 0.8, 5.0, 4.0, 3.0, 2.0]), 90, dt, floor, restitution=0.85)
    truth_intervals = np.flatnonzero(np.diff(np.sign(states[:, 4])) < 0).tolist()
    assert len(truth_intervals) >= 1
    problem = _problem(states, t, model, surfaces, rng)
    solution = solve_segment(problem, states + rng.normal(0, 0.02, states.shape))
    bounce_intervals = np.flatnonzero(solution.kinds == BOUNCE)
    assert bounce_intervals.tolist() == truth_intervals
    # The data pull the restitution from its prior (0.7) towards the truth (0.85).
    assert abs(solution.surface[0, 0] - 0.85) < 0.5 * abs(0.7 - 0.85)
    error = np.linalg.norm(solution.states[:, :3] - states[:, :3], axis=1)
    assert error.mean() < 0.1


def test_hit_interval_frees_velocity() -> None:
    rng = np.random.default_rng(2)
    model = BallisticModel(GRAVITY, drag=0.0, accel_psd=1.0)
    dt = 1.0 / 60.0
    first = _flight(model, np.array([-1.0, -0.5, 5.0, 5.0, -2.0, 3.0]), 40, dt)
    hit_state = first[-1].copy()
    hit_state[3:] = np.array([-8.0, -4.0, -2.0])
    second = _flight(model, model.propagate(hit_state, dt), 40, dt)
    states = np.vstack([first, second])
    t = dt * np.arange(80)
    problem = _problem(states, t, model, NO_SURFACES, rng)
    kinds = np.full(79, MOTION)
    without = solve_segment(problem, states, kinds)
    kinds[39] = HIT
    with_hit = solve_segment(problem, states, kinds)
    assert with_hit.chi2 < 0.5 * without.chi2
    err = np.linalg.norm(with_hit.states[:, :3] - states[:, :3], axis=1)
    assert err.mean() < 0.05


@pytest.mark.parametrize("depth_every", [1, 4])
def test_covariance_is_calibrated_over_seeds(depth_every: int) -> None:
    """Normalised estimation error squared of the positions averages ≈3 (χ²(3))."""
    model = BallisticModel(GRAVITY, drag=0.019, accel_psd=1.0)
    dt = 1.0 / 60.0
    t = dt * np.arange(60)
    nees = []
    for seed in range(12):
        rng = np.random.default_rng(100 + seed)
        states = _flight(model, np.array([-1.0, -0.5, 5.0, 6.0, -3.0, 4.0]), 60, dt)
        problem = _problem(states, t, model, NO_SURFACES, rng, depth_every=depth_every)
        sol = solve_segment(problem, states + rng.normal(0, 0.05, states.shape))
        err = sol.states[:, :3] - states[:, :3]
        cov = sol.covariances[:, :3, :3]
        nees.append(np.mean(np.einsum("ni,ni->n", err, np.linalg.solve(cov, err[..., None])[..., 0])))
    assert 2.0 < np.mean(nees) < 4.2


def test_banded_and_gtsam_linear_solvers_agree() -> None:
    """One damped Gauss–Newton step and the marginals, by the vectorised banded solver and by
    GTSAM's multifrontal elimination of the same whitened factors (bounce, hit, drag, surface,
    the flight pieces' lifts)."""
    from fmograph.smoother import graph

    model = BallisticModel(GRAVITY, drag=0.019, accel_psd=1.0)
    floor = ContactPlane(normal=np.array([0.0, -1.0, 0.0]), offset=-1.5 + 0.028575)
    surfaces = Surfaces(
        planes=(floor,), restitution=np.array([0.75]), friction=np.array([0.1]), names=("floor",)
    )
    dt = 1.0 / 60.0
    t = dt * np.arange(70)
    states = _flight(model, np.array([-1.0, 0.8, 5.0, 4.0, 3.0, 2.0]), 70, dt, floor, restitution=0.85)
    kinds = np.full(69, MOTION)
    kinds[50] = HIT
    start = states + np.random.default_rng(3).normal(0, 0.02, states.shape)
    results = {}
    for solver in ("banded", "gtsam"):
        options = SmootherOptions(linear_solver=solver, estimate_drag=True)
        problem = _problem(
            states, t, model, surfaces, np.random.default_rng(5), depth_every=3, options=options
        )
        problem = replace(problem, lift_sigma=0.2)
        kinds_now, planes = graph.schedule_bounces(model, surfaces, start, t, kinds)
        surface = np.array([[0.75, 0.1]])
        lift = np.tile([0.05, -0.1, 0.02], (69, 1))
        lin = graph.linearise(problem, start, kinds_now, planes, surface, 0.019, lift)
        step = graph._solve_step(problem, lin, start, surface, 0.019, lift, planes, kinds_now, 1e-3)
        solution = graph.SegmentSolution(
            states=start,
            kinds=kinds_now,
            planes=planes,
            surface=surface,
            drag=0.019,
            chi2=lin.cost,
            lift=graph._piecewise(lin.pair_piece, lift),
        )
        graph._attach_covariances(problem, solution, lin)
        results[solver] = (step, solution, kinds_now)
    (step_a, sol_a, kinds_a), (step_b, sol_b, _) = results["banded"], results["gtsam"]
    assert np.any(kinds_a == BOUNCE)
    assert step_a.lift.shape == (3, 3)  # before the bounce, between it and the hit, after the hit
    np.testing.assert_allclose(step_a.states, step_b.states, rtol=1e-7, atol=1e-10)
    np.testing.assert_allclose(step_a.surface[0], step_b.surface[0], rtol=1e-7, atol=1e-10)
    assert step_a.drag == pytest.approx(step_b.drag, rel=1e-6, abs=1e-12)
    np.testing.assert_allclose(step_a.lift, step_b.lift, rtol=1e-6, atol=1e-10)
    np.testing.assert_allclose(sol_a.covariances, sol_b.covariances, rtol=1e-6, atol=1e-12)
    np.testing.assert_allclose(sol_a.surface_covariance, sol_b.surface_covariance, rtol=1e-6, atol=1e-12)


def test_banded_marginals_equal_the_dense_inverse() -> None:
    from fmograph.smoother import banded

    rng = np.random.default_rng(0)
    K, E = 7, 3
    J = rng.normal(size=(80, 6 * K + E))
    # Keep the chain structure: zero couplings between non-neighbouring states.
    for r in range(J.shape[0]):
        k = rng.integers(0, K - 1)
        mask = np.zeros(6 * K + E, bool)
        mask[6 * k : 6 * k + 12] = True
        mask[6 * K :] = rng.random() < 0.5
        J[r, ~mask] = 0.0
    H = J.T @ J + 1e-3 * np.eye(6 * K + E)
    g = rng.normal(size=6 * K + E)
    eq = banded.NormalEquations(
        diagonal=np.array([H[6 * k : 6 * k + 6, 6 * k : 6 * k + 6] for k in range(K)]),
        lower=np.array([H[6 * k + 6 : 6 * k + 12, 6 * k : 6 * k + 6] for k in range(K - 1)]),
        border=H[: 6 * K, 6 * K :].reshape(K, 6, E),
        corner=H[6 * K :, 6 * K :],
        gradient=g[: 6 * K].reshape(K, 6),
        gradient_extra=g[6 * K :],
    )
    step, extra_step, _ = banded.solve(eq)
    dense = np.linalg.solve(H, g)
    np.testing.assert_allclose(np.r_[step.ravel(), extra_step], dense, rtol=1e-9, atol=1e-9)
    cov, extra_cov = banded.marginal_covariances(eq)
    inverse = np.linalg.inv(H)
    for k in range(K):
        np.testing.assert_allclose(
            cov[k], inverse[6 * k : 6 * k + 6, 6 * k : 6 * k + 6], rtol=1e-8, atol=1e-10
        )
    np.testing.assert_allclose(extra_cov, inverse[6 * K :, 6 * K :], rtol=1e-8, atol=1e-10)


def _noisy_case(noise_scale: float, seed: int) -> tuple[np.ndarray, SegmentProblem]:
    """A flight whose process and measurement noise are both ``noise_scale`` × the configured σ."""
    model = BallisticModel(GRAVITY, drag=0.0, accel_psd=1.0)
    dt = 1.0 / 60.0
    t = dt * np.arange(90)
    rng = np.random.default_rng(500 + seed)
    Q = model.Q(dt)
    states = [np.array([-1.0, -0.5, 5.0, 6.0, -3.0, 4.0])]
    for _ in range(len(t) - 1):
        states.append(model.propagate(states[-1], dt) + noise_scale * rng.multivariate_normal(np.zeros(6), Q))
    truth_states = np.array(states)
    truth = predict_pixel_depth(RIG, truth_states[:, :3])
    sigma = np.column_stack([np.full(len(t), 1.5), np.full(len(t), 1.5), 0.02 + 0.004 * truth[:, 2] ** 2])
    problem = SegmentProblem(
        t=t,
        meas_state=np.arange(len(t)),
        meas_uvd=truth + noise_scale * rng.normal(size=truth.shape) * sigma,
        meas_sigma=sigma,
        meas_has_depth=np.ones(len(t), dtype=bool),
        model=model,
        rig=RIG,
        surfaces=NO_SURFACES,
        options=SmootherOptions(),
    )
    return truth_states, problem


@pytest.mark.parametrize("noise_scale", [1.0, 2.0])
def test_the_variance_factor_makes_covariances_honest_when_all_noise_is_off(noise_scale: float) -> None:
    """σ₀² = χ²/redundancy recovers a common noise scale: NEES ≈ 3 with it, 3·scale² without."""
    scaled, unscaled, factors = [], [], []
    for seed in range(12):
        truth, problem = _noisy_case(noise_scale, seed)
        solution = solve_segment(problem, truth)
        raw = solve_segment(replace(problem, options=SmootherOptions(scale_covariance=False)), truth)
        np.testing.assert_allclose(solution.states, raw.states)  # the estimate does not move
        err = solution.states[:, :3] - truth[:, :3]
        assert raw.variance_factor == 1.0
        reported = solution.variance_factor * solution.covariances
        for covariances, out in ((reported, scaled), (raw.covariances, unscaled)):
            cov = covariances[:, :3, :3]
            out.append(np.mean(np.einsum("ni,ni->n", err, np.linalg.solve(cov, err[..., None])[..., 0])))
        factors.append(solution.variance_factor)
    assert abs(np.mean(factors) / noise_scale**2 - 1.0) < 0.25
    assert 2.0 < np.mean(scaled) < 4.2
    assert abs(np.mean(unscaled) / (3.0 * noise_scale**2) - 1.0) < 0.4


def test_only_a_detected_state_is_bounded_in_front_of_the_camera() -> None:
    """A ball out of view may pass beside or behind a camera standing inside the court: the
    camera-plane bound holds where a detection says the ball is in view, nowhere else."""
    from fmograph.smoother.graph import MIN_RANGE, VOLUME_SIGMA, _volume_bounds

    model = BallisticModel(GRAVITY, 0.0)
    t = np.arange(6) / 60.0
    states = np.zeros((6, 6))
    states[:, 2] = [3.0, 2.0, -0.5, -0.5, 1.0, 2.0]  # z_cam: the middle two behind the camera
    problem = _problem(
        np.column_stack([np.zeros((6, 2)), np.full(6, 3.0), np.zeros((6, 3))]), t, model, NO_SURFACES,
        np.random.default_rng(0),
    )
    unseen_middle = replace(
        problem, meas_state=np.array([0, 1, 4, 5]), meas_uvd=problem.meas_uvd[[0, 1, 4, 5]],
        meas_sigma=problem.meas_sigma[[0, 1, 4, 5]], meas_has_depth=problem.meas_has_depth[[0, 1, 4, 5]],
    )
    keys, _, _ = _volume_bounds(unseen_middle, states)
    assert keys.size == 0
    keys, _, b = _volume_bounds(replace(unseen_middle, meas_state=np.array([0, 1, 2, 5])), states)
    assert keys.tolist() == [2]
    assert b[0, 0] == pytest.approx((0.5 + MIN_RANGE) / VOLUME_SIGMA)


def _spun_flight(
    model: BallisticModel, x0: np.ndarray, count: int, dt: float, lift: np.ndarray
) -> np.ndarray:
    """A flight with a Magnus lift s × v, integrated in 64 fine RK4 substeps per frame."""

    def rates(x: np.ndarray) -> np.ndarray:
        v = x[3:]
        return np.concatenate([v, model.gravity - model.drag * np.linalg.norm(v) * v + np.cross(lift, v)])

    states, h = [np.asarray(x0, float)], dt / 64
    for _ in range(count - 1):
        x = states[-1]
        for _ in range(64):
            k1 = rates(x)
            k2 = rates(x + 0.5 * h * k1)
            k3 = rates(x + 0.5 * h * k2)
            k4 = rates(x + h * k3)
            x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        states.append(x)
    return np.array(states)


def test_a_spun_flight_gets_its_lift_and_a_closer_track() -> None:
    """Spin on a 15 m/s drive across the view (lift 0.3 1/s: 4.5 m/s² across the flight): the
    lift variable recovers the spin's direction and size across the velocity, and the track is
    closer to the truth than the same graph without it."""
    # A smooth flight (low white acceleration), so that an unmodelled lift shows.
    model = BallisticModel(GRAVITY, drag=0.019, accel_psd=0.1)
    dt = 1.0 / 60.0
    t = dt * np.arange(45)
    lift = np.array([0.0, 0.0, 0.3])  # about the optical axis on a ball flying along +x: a push along +y
    truth = _spun_flight(model, np.array([-3.0, -0.5, 4.0, 15.0, -4.0, 1.0]), 45, dt, lift)
    errors, lifts = {}, {}
    for lift_sigma in (None, 0.5):
        sol_errors = []
        for seed in range(4):
            problem = _problem(truth, t, model, NO_SURFACES, np.random.default_rng(seed))
            problem = replace(problem, lift_sigma=lift_sigma)
            start = truth + np.random.default_rng(10 + seed).normal(0, 0.02, truth.shape)
            sol = solve_segment(problem, start)
            sol_errors.append(np.mean(np.linalg.norm(sol.states[:, :3] - truth[:, :3], axis=1)))
            lifts.setdefault(lift_sigma, []).append(sol.lift)
        errors[lift_sigma] = float(np.mean(sol_errors))
    assert np.all(lifts[None][0] == 0.0)
    estimated = np.mean([value.mean(axis=0) for value in lifts[0.5]], axis=0)
    # Only the part across the velocity acts; along it (mostly +x) the lift stays near the prior's 0.
    assert estimated[2] == pytest.approx(0.3, rel=0.3)
    assert abs(estimated[1]) < 0.1
    assert errors[0.5] < 0.9 * errors[None]  # 2.5 against 2.8 cm


@pytest.mark.parametrize("max_pieces, lifted", [(100, True), (1, False)])
def test_the_final_solve_lifts_each_flight_piece_up_to_a_cap(max_pieces: int, lifted: bool) -> None:
    """The batch's final solve gives each flight piece (here two, either side of a hit) its own
    lift, and none when a track has more pieces than ``lift_max_pieces``."""
    from fmograph.smoother.batch import _final_solve

    model = BallisticModel(GRAVITY, drag=0.019, accel_psd=4.0)
    dt = 1.0 / 60.0
    t = dt * np.arange(45)
    truth = _spun_flight(model, np.array([-3.0, -0.5, 4.0, 15.0, -4.0, 1.0]), 45, dt, np.array([0, 0, 0.3]))
    kinds = np.full(44, MOTION)
    kinds[22] = HIT
    options = SmootherOptions(lift_max_pieces=max_pieces)
    problem = _problem(truth, t, model, NO_SURFACES, np.random.default_rng(0), options=options)
    settled = solve_segment(problem, truth, kinds)
    assert np.all(settled.lift == 0.0)  # the settling passes carry no lift
    final = _final_solve(problem, settled)
    assert final.kinds[22] == HIT
    if lifted:
        before, after = final.lift[:22], final.lift[23:]
        assert np.all(before == before[0]) and np.all(after == after[0])
        assert before[0, 2] > 0.1 and after[0, 2] > 0.1
    else:
        assert np.all(final.lift == 0.0)


def test_hit_sigma_is_the_spread_of_a_hit_at_an_unknown_moment() -> None:
    # A ball at constant velocity is hit at a moment uniform in the interval; hit_residual's
    # spread over those moments is what hit_sigma adds to the configured σ.
    rng = np.random.default_rng(3)
    dt = 1.0 / 60.0
    before, after = np.array([12.0, -3.0, 1.0]), np.array([-25.0, 8.0, 6.0])
    moments = rng.uniform(0.0, dt, 20000)
    start = np.zeros((moments.size, 6))
    start[:, 3:] = before
    end = np.empty_like(start)
    end[:, :3] = moments[:, None] * before + (dt - moments)[:, None] * after
    end[:, 3:] = after
    residual, _, _ = hit_residual(start, end, np.full(moments.size, dt))
    # The residual lies along the jump; its σ there is hit_sigma's (isotropic: looser across).
    jump = (after - before) / np.linalg.norm(after - before)
    assert np.allclose(residual - np.outer(residual @ jump, jump), 0.0, atol=1e-12)
    spread = float(np.std(residual @ jump))
    predicted = float(hit_sigma(before, after, np.array(dt), SmootherOptions(hit_position_sigma=0.0)))
    assert spread == pytest.approx(predicted, rel=0.03)
    # The configured σ adds in quadrature; no jump leaves it alone.
    assert hit_sigma(before, before, np.array(dt), SmootherOptions())[()] == pytest.approx(0.05)
