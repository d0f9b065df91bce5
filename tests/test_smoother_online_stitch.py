"""fmograph.smoother.online_stitch: a lost track's held states joined to the next track of the same ball."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import make_exact_detections, make_floor_scene, make_parabola_truth, simulated_case

from fmograph.metrics import ade
from fmograph.sim.noise import NoiseParams
from fmograph.smoother import online
from fmograph.smoother.filter import NO_PLANE
from fmograph.smoother.online import OnlineSmoother, smooth_online
from fmograph.smoother.online_stitch import RANGED_DEPTHS, HeldTrack, joined_history
from fmograph.smoother.online_window import HistoryStep, Observation, StateEstimate

START = np.array([-1.5, -1.0, 6.0])
VELOCITY = np.array([3.0, -1.0, -2.0])
HELD, GAP, NEW = range(0, 10), range(10, 12), range(12, 22)


def _observation(detections, row: int, with_depth: bool) -> Observation:
    return Observation(
        candidate=0,
        uv=np.array([detections.u[row], detections.v[row]]),
        depth=float(detections.depth[row]) if with_depth else float("nan"),
        pixel_sigma=1.0,
        depth_sigma=0.03,
        mahalanobis=float("nan"),
    )


def _case(*, hit: bool = False, held_depths: int = 0):
    """A ball lost after frame 9 by a track that guessed its range 1.5 m long, and a new track from
    frame 12 with depth (after a racquet hit that reversed the ball, with ``hit``)."""
    scene = make_floor_scene()
    smoother = OnlineSmoother(scene)
    truth = make_parabola_truth(scene, START, VELOCITY, 22)
    later = truth
    if hit:
        later = make_parabola_truth(scene, truth.position[12], -truth.velocity[12], 10, first_frame=12)
    detections = make_exact_detections(scene, truth)
    later_detections = make_exact_detections(scene, later)
    ray = truth.position[0] / np.linalg.norm(truth.position[0])
    states = [
        StateEstimate(
            frame=f,
            t=float(truth.t[f]),
            track=0,
            state=np.concatenate([truth.position[f] + 1.5 * ray, truth.velocity[f]]),
            covariance=np.diag([0.01, 0.01, 2.0, 1.0, 1.0, 4.0]),
            candidate=0,
        )
        for f in HELD
    ]
    observations = {f: _observation(detections, f, f < held_depths) for f in HELD}
    held = HeldTrack(track=0, states=states, observations=observations)
    row = {int(f): k for k, f in enumerate(later.frame)}
    new_steps = [
        HistoryStep(
            f,
            float(later.t[row[f]]),
            np.concatenate([later.position[row[f]], later.velocity[row[f]]]),
            np.diag([1e-4] * 3 + [1e-2] * 3),
            NO_PLANE,
            _observation(later_detections, row[f], True),
        )
        for f in NEW
    ]
    gap = [(f, float(truth.t[f])) for f in GAP]
    start = (new_steps[0].state, new_steps[0].covariance)
    return smoother.context, held, gap, new_steps, start, truth


def test_a_lost_depthless_track_joins_the_next_track_of_its_ball() -> None:
    context, held, gap, new_steps, start, truth = _case()
    history = joined_history(context, held, gap, new_steps, start)
    assert history is not None
    assert [step.frame for step in history] == [*HELD, *GAP, *NEW]
    # The held frames start from the reverse filter's states (the new track's range), not the
    # lost track's guess, and keep their detections; the first carries the lost track's covariance.
    errors = [np.linalg.norm(step.state[:3] - truth.position[step.frame]) for step in history[: len(HELD)]]
    assert max(errors) < 0.05
    assert all(history[f].observation is held.observations[f] for f in HELD)
    np.testing.assert_array_equal(history[0].covariance, held.states[0].covariance)
    assert all(step.plane == NO_PLANE for step in history)


def test_no_join_across_a_racquet_hit_or_for_a_track_with_its_own_range() -> None:
    assert joined_history(*_case(hit=True)[:5]) is None
    assert joined_history(*_case(held_depths=RANGED_DEPTHS)[:5]) is None
    # The new track needs depths of its own to lend.
    context, held, gap, new_steps, start, _ = _case()
    depthless = [
        HistoryStep(s.frame, s.t, s.state, s.covariance, s.plane, _without_depth(s.observation))
        for s in new_steps
    ]
    assert joined_history(context, held, gap, depthless, start) is None


def _without_depth(observation: Observation | None) -> Observation | None:
    if observation is None:
        return None
    return Observation(
        observation.candidate, observation.uv, float("nan"), observation.pixel_sigma, observation.depth_sigma,
        observation.mahalanobis,
    )  # fmt: skip


def test_held_states_go_out_at_their_lag_without_their_detections() -> None:
    _, held, *_ = _case()
    t3 = float(held.states[3].t)
    assert [s.frame for s in held.due(t3 + 0.5 - 1e-3, 0.5)] == [0, 1, 2]
    assert [s.frame for s in held.due(t3 + 0.5, 0.5)] == [3]
    assert [s.frame for s in held.states] == list(range(4, 10))
    assert sorted(held.observations) == list(range(4, 10))


@pytest.mark.parametrize("join", [True, False])
def test_a_depthless_track_lost_before_the_depths_came_is_joined_online(join: bool, monkeypatch) -> None:
    """Scenario 2 seed 0 with a stereo camera's dropout: the first track, on pixels alone, confirms
    metres off along its rays and loses the ball; the next one measures depth.  Joined, the
    first track's frames come out from the second's range."""
    shot, detections, _ = simulated_case("2", 0, NoiseParams(depth_dropout="sensor"))
    if not join:
        monkeypatch.setattr(online, "joined_history", lambda *args: None)
    track = smooth_online(detections, shot.scene, lag=0.5)
    error = ade(track, shot.flight.truth())
    early = track.frame < 15
    if join:
        assert error < 0.10, error
        assert early.any() and len(set(track.track_id.tolist())) == 1
    else:
        assert error > 0.30, error
        assert early.any() and len(set(track.track_id.tolist())) == 2
