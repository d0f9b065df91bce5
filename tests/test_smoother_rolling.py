"""The rolling hypothesis: a depthless ball on the floor is rolled, a low flight is not."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from factors.bounce import ContactPlane
from factors.measurement import PinholeRig, predict_pixel_depth
from factors.motion import BallisticModel
from factors.rolling import rolling_model
from fmograph.smoother import rolling
from fmograph.smoother.filter import Surfaces
from fmograph.smoother.graph import MOTION, ROLL, SegmentProblem, rolling_plane, solve_segment
from fmograph.smoother.options import SmootherOptions
from fmograph.smoother.rolling import _allowance, with_rolling

RADIUS = 0.028575
# Camera frame = world (y down): the camera 1.5 m above the floor, looking along +z.
RIG = PinholeRig(
    fx=1050.0, fy=1050.0, cx=640.0, cy=360.0, rotation=np.eye(3), translation=np.zeros(3), radius=RADIUS
)
GRAVITY = np.array([0.0, 9.81, 0.0])
FLOOR = ContactPlane(normal=np.array([0.0, -1.0, 0.0]), offset=-1.5 + RADIUS)
WALL = ContactPlane(normal=np.array([1.0, 0.0, 0.0]), offset=-3.0 + RADIUS)
SURFACES = Surfaces(
    planes=(WALL, FLOOR),
    restitution=np.array([0.8, 0.75]),
    friction=np.array([0.1, 0.1]),
    names=("left", "floor"),
)
MODEL = BallisticModel(GRAVITY, drag=0.0195, accel_psd=4.0)
DT = 1.0 / 60.0


def _pixel_problem(states: np.ndarray, seed: int) -> SegmentProblem:
    """Pixel-only detections of every state (σ 1.5 px)."""
    rng = np.random.default_rng(seed)
    truth = predict_pixel_depth(RIG, states[:, :3])
    sigma = np.column_stack([np.full(len(states), 1.5), np.full(len(states), 1.5), np.ones(len(states))])
    measured = truth + rng.normal(size=truth.shape) * sigma
    measured[:, 2] = 0.0
    return SegmentProblem(
        t=DT * np.arange(len(states)),
        meas_state=np.arange(len(states)),
        meas_uvd=measured,
        meas_sigma=sigma,
        meas_has_depth=np.zeros(len(states), dtype=bool),
        model=MODEL,
        rig=RIG,
        surfaces=SURFACES,
        options=SmootherOptions(),
    )


def _rolling_states(count: int) -> np.ndarray:
    start = np.array([-0.5, 1.5 - RADIUS, 6.0, 0.6, 0.0, 1.5])
    model = rolling_model(MODEL, FLOOR)
    states = [start]
    for _ in range(count - 1):
        states.append(model.propagate(states[-1], DT))
    return np.array(states)


def _hovering_start(states: np.ndarray, lift: float) -> np.ndarray:
    """The states moved along their rays towards the camera until they float ``lift`` m up."""
    scale = (1.5 - RADIUS - lift) / states[:, 1]
    out = states.copy()
    out[:, :3] *= scale[:, None]
    out[:, 3:] *= scale[:, None]
    return out


def test_the_floor_is_the_plane_gravity_pushes_into() -> None:
    assert rolling_plane(SURFACES, GRAVITY) == 1
    assert rolling_plane(SURFACES, np.array([9.81, 0.0, 0.0])) == -1  # nothing faces that gravity


def test_a_rolling_interval_holds_a_depthless_ball_on_the_floor() -> None:
    states = _rolling_states(60)
    problem = _pixel_problem(states, seed=3)
    start = _hovering_start(states, 0.2)
    flight = solve_segment(problem, start, np.full(59, MOTION))
    rolled = solve_segment(problem, start, np.full(59, ROLL))
    flight_error = np.linalg.norm(flight.states[:, :3] - states[:, :3], axis=1).mean()
    rolled_error = np.linalg.norm(rolled.states[:, :3] - states[:, :3], axis=1).mean()
    assert rolled_error < 0.02 < flight_error
    # Flight fits the pixels' noise with each state's free height, but not by much.
    assert rolled.chi2 < flight.chi2 + _allowance(problem, 0, 59)
    assert np.abs(FLOOR.signed_distance(rolled.states[:, :3])).max() < 3 * 0.01


@pytest.mark.parametrize("seed", [0, 1])
def test_with_rolling_rolls_a_ball_that_hovers_as_flight(seed: int) -> None:
    states = _rolling_states(90)
    problem = _pixel_problem(states, seed=seed)
    flight = solve_segment(problem, _hovering_start(states, 0.15), np.full(89, MOTION))
    chosen = with_rolling(problem, flight)
    assert np.all(chosen.kinds == ROLL)
    assert chosen.chi2 < flight.chi2 + _allowance(problem, 0, 89)
    error = np.linalg.norm(chosen.states[:, :3] - states[:, :3], axis=1)
    assert (
        error.mean() < 0.02
        and error.mean() < 0.5 * np.linalg.norm(flight.states[:, :3] - states[:, :3], axis=1).mean()
    )
    assert chosen.covariances is not None


def test_with_rolling_keeps_a_low_flight_in_the_air() -> None:
    """A ball flying 0.2–0.4 m over the floor (a low drive) is not rolled: rolling misses its pixels."""
    start = np.array([-0.5, 1.5 - RADIUS - 0.2, 5.0, 1.0, -2.0, 6.0])
    states = [start]
    for _ in range(24):
        states.append(MODEL.propagate(states[-1], DT))
    states = np.array(states)
    assert np.all(FLOOR.signed_distance(states[:, :3]) > 0.15)
    problem = _pixel_problem(states, seed=4)
    flight = solve_segment(problem, states, np.full(24, MOTION))
    chosen = with_rolling(problem, flight)
    assert not np.any(chosen.kinds == ROLL)
    assert chosen is flight


@pytest.mark.parametrize("best", [0, 3, 11, 20, 26])
def test_the_search_over_starts_finds_the_best_of_a_smooth_profile_solving_fewer(
    monkeypatch: pytest.MonkeyPatch, best: int
) -> None:
    """A χ² profile over 27 candidate starts with one minimum (a settling ball's bounces): the
    bracketing search returns the minimum and the flight's solve, having solved under half."""
    starts = list(range(100, 127))
    solved: list[int] = []

    def fake_solve(start: int, *_: object) -> SimpleNamespace:
        solved.append(start)
        return SimpleNamespace(start=start, chi2=1000.0 if start < 0 else 500.0 + (start - starts[best]) ** 2)

    monkeypatch.setattr(rolling, "_solve_trial", fake_solve)
    base, trials = rolling._search_starts(starts, lambda start: (start,), (-1,), lambda start: 0.0)
    assert base.chi2 == 1000.0
    found = min(trials, key=lambda pair: pair[0].chi2)[0].start
    assert found == starts[best]
    assert len(trials) == len(set(solved)) - 1 < len(starts) / 2
    assert [trial.start for trial, _ in trials] == sorted(trial.start for trial, _ in trials)
    assert all(allowance == 0.0 for _, allowance in trials)


def test_the_search_solves_every_start_when_there_are_few(monkeypatch: pytest.MonkeyPatch) -> None:
    starts = list(range(rolling.PROBES))
    monkeypatch.setattr(
        rolling, "_solve_trial", lambda start, *_: SimpleNamespace(start=start, chi2=float(start))
    )
    base, trials = rolling._search_starts(starts, lambda start: (start,), (-1,), lambda start: 0.5 * start)
    assert base.chi2 == -1.0
    assert [trial.start for trial, _ in trials] == starts
    assert [allowance for _, allowance in trials] == [0.5 * start for start in starts]
