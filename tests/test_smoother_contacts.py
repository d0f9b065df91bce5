"""Contact hypotheses: the flight through a plane contact fitted from pixels alone."""

from __future__ import annotations

from itertools import pairwise
from pathlib import Path

import numpy as np
import pytest

from fmograph.camera import project
from fmograph.sim.scenarios import SimulatedShot, make_scenario
from fmograph.smoother.batch import scene_surfaces
from fmograph.smoother.contacts import (
    CONTACT_MAX_CHI2_PER_DOF,
    ContactHypothesis,
    anchored_velocity,
    bounce_matrix,
    contact_hypotheses,
)
from fmograph.smoother.setup import pinhole_rig

GRAVITY = np.array([0.0, 0.0, -9.81])


def test_bounce_matrix_reverses_the_normal_part_with_restitution_and_slows_the_rest() -> None:
    normal = np.array([0.0, -1.0, 0.0])
    bounce = bounce_matrix(normal, restitution=0.8, friction=0.1)
    np.testing.assert_allclose(bounce @ np.array([2.0, 10.0, -3.0]), [1.8, -8.0, -2.7])


@pytest.mark.parametrize("drag", [0.0, 0.02])
def test_anchored_velocity_recovers_a_bounce_from_exact_pixels(drag: float) -> None:
    """A ball flying into a front wall (normal −y) from a camera looking down the court: from the
    contact point and the pixels before and after, the incoming velocity comes out exactly
    without drag, and within the constant-drag approximation with it."""
    scene = make_scenario("1", 0).scene
    rig = pinhole_rig(scene)
    normal = np.array([0.0, -1.0, 0.0])
    bounce = bounce_matrix(normal, restitution=0.8, friction=0.1)
    contact = np.array([3.0, 11.9, 1.5])
    v_in = np.array([-2.0, 15.0, 1.0])
    tau = np.arange(-8, 9)[np.arange(-8, 9) != 0] / 60.0
    after = tau > 0

    def flight(velocity: np.ndarray, dt: float) -> np.ndarray:
        if drag == 0:
            return contact + velocity * dt + 0.5 * GRAVITY * dt**2
        # Fine Euler integration of gravity + drag from the contact, either way in time.
        p, v = contact.copy(), velocity.copy()
        steps = 2000
        h = dt / steps
        for _ in range(steps):
            v = v + h * (GRAVITY - drag * np.linalg.norm(v) * v)
            p = p + h * v
        return p

    points = np.array([flight(bounce @ v_in if dt > 0 else v_in, dt) for dt in tau])
    u, v, _ = project(scene, points)
    velocity, chi2 = anchored_velocity(
        rig, contact, tau, np.column_stack([u, v]), np.ones(tau.size), GRAVITY, after, bounce, drag
    )
    tolerance = 1e-6 if drag == 0 else 0.3
    np.testing.assert_allclose(velocity, v_in, atol=tolerance)
    assert chi2 < (1e-9 if drag == 0 else 2.0 * tau.size)


def _noise_free_hypotheses(shot: SimulatedShot) -> list[ContactHypothesis]:
    """``contact_hypotheses`` on a shot's exact pixels in every in-view frame (σ 0.5 px, no depth)."""
    scene = shot.scene
    frames = np.flatnonzero(shot.in_view)
    u, v, _ = project(scene, shot.flight.position[frames])
    return contact_hypotheses(
        pinhole_rig(scene),
        scene_surfaces(scene),
        np.asarray(scene.gravity),
        shot.flight.t,
        frames,
        np.column_stack([u, v]),
        np.full(frames.size, 0.5),
        scene.ball.drag_per_metre,
    )


def test_contact_hypotheses_find_the_front_wall_contact_from_pixels_alone() -> None:
    """Scenario 2 (a drive into the front wall), noise-free pixels, no depth: among the five best
    hypotheses is the front-wall contact, within one frame of the true time and 25 cm of the
    true point — a range no pixel-only smoother start had."""
    shot = make_scenario("2", 1)
    scene = shot.scene
    front = next(e for e in shot.flight.events if e.plane == "front")
    surfaces = scene_surfaces(scene)
    hypotheses = _noise_free_hypotheses(shot)
    front_index = surfaces.names.index("front")
    matches = [
        h
        for h in hypotheses[:5]
        if h.plane == front_index
        and abs(h.time - front.t) <= 1 / scene.camera.fps
        and np.linalg.norm(h.position - front.position) < 0.25
    ]
    assert matches, [(h.state, surfaces.names[h.plane], round(h.chi2_per_dof, 2)) for h in hypotheses[:5]]
    # The velocity into the wall is the flight's (the speed to 10 %).
    speed_in = np.linalg.norm(front.velocity_before)
    assert abs(np.linalg.norm(matches[0].velocity_in) - speed_in) < 0.1 * speed_in


def test_a_contact_followed_closely_by_another_is_found_on_the_short_window() -> None:
    """Rally 1: the ball hits the front wall and the left wall 5 frames later.  An anchored fit
    over eight measurements after the front-wall contact reaches past the side-wall bounce and
    fits no single bounce; the short window finds it (noise-free pixels, no depth), ranked after
    every contact the long window explains."""
    shot = make_scenario("rally", 1)
    scene = shot.scene
    surfaces = scene_surfaces(scene)
    front_index = surfaces.names.index("front")
    events = shot.flight.events
    close = 6 / scene.camera.fps
    front = next(
        e for e, following in pairwise(events)
        if e.plane == "front" and following.plane == "left" and following.t - e.t < close
    )  # fmt: skip
    hypotheses = _noise_free_hypotheses(shot)
    matches = [
        h
        for h in hypotheses
        if h.plane == front_index
        and h.chi2_per_dof <= CONTACT_MAX_CHI2_PER_DOF
        and abs(h.time - front.t) <= 1 / scene.camera.fps
        and np.linalg.norm(h.position - front.position) < 0.25
    ]
    assert matches and all(h.short_window for h in matches)
    ranks = [h.rank() for h in hypotheses]
    assert ranks == sorted(ranks)
    first_short = next(i for i, h in enumerate(hypotheses) if h.short_window)
    assert not any(h.short_window for h in hypotheses[:first_short])
    assert all(h.short_window or h.chi2_per_dof > CONTACT_MAX_CHI2_PER_DOF for h in hypotheses[first_short:])


def test_a_hit_standing_in_for_a_wall_bounce_is_re_solved_through_the_contact(tmp_path: Path) -> None:
    """Rendered scenario 2 seed 1 (a drive into the front wall, the classical detector's boxes, a
    quarter of the ball's rows with a depth): the track passed within 30 cm of the wall with a
    free velocity change 0.7 m short of it instead of the bounce, and the contact hypothesis there
    counted as met.  With the hit beside it, the contact is tried: the track bounces on the wall."""
    from fmograph.pipeline import track_recording
    from fmograph.sim.render import render_recording

    shot = make_scenario("2", 1, resolution="720p")
    render_recording(shot, tmp_path / "rec", seed=1)
    track = track_recording(tmp_path / "rec", scene=shot.scene).track
    true_front = next(e.t for e in shot.flight.events if e.plane == "front")
    frame = 1 / shot.scene.camera.fps
    near = [b for b in track.bounces if abs(b.t - true_front) < 4 * frame]
    assert [b.plane for b in near] == ["front"], near
    assert abs(near[0].t - true_front) < frame


def _table_tennis_flight(
    start: np.ndarray, velocity: np.ndarray, rate: float = 180.0, duration: float = 0.7
) -> tuple[np.ndarray, np.ndarray, list[float]]:
    """Samples (t, positions) of a table-tennis ball served down the table (gravity, drag, bounces
    on the table with its restitution and a 10 % tangential loss) and its bounce times."""
    from fmograph.real import TABLE_LENGTH, TABLE_RESTITUTION, TABLE_TENNIS_BALL, TABLE_WIDTH

    radius, drag, step = TABLE_TENNIS_BALL.radius, 0.1, 1e-4
    p, v = start.astype(float), velocity.astype(float)
    samples, bounces = [], []
    for index in range(round(duration / step) + 1):
        t = index * step
        if index % round(1.0 / (rate * step)) == 0:
            samples.append((t, *p))
        v = v + step * (GRAVITY - drag * np.linalg.norm(v) * v)
        p = p + step * v
        on_table = abs(p[0]) < TABLE_WIDTH / 2 and abs(p[1]) < TABLE_LENGTH / 2
        if p[2] < radius and v[2] < 0 and on_table:
            v[2] *= -TABLE_RESTITUTION
            v[:2] *= 0.9
            bounces.append(t)
    table = np.array(samples)
    return table[:, 0], table[:, 1:], bounces


@pytest.mark.parametrize("seed", [1, 7])
def test_a_depthless_table_bounce_is_not_crowded_out_by_the_floor_beyond(seed: int) -> None:
    """A served table-tennis ball filmed without depth from behind the table (``fmograph.real``'s
    camera): the pixel ray at its bounce meets the table and, beyond it, the floor, and a contact
    on either fits the pixels around it (the far one faster).  With only the better-fitting plane
    hypothesised per time the floor crowded the table out and the track flew on without a bounce,
    metres off (seeds 1 and 7: 157 and 115 cm); with both, the track bounces on the table."""
    from fmograph.metrics import ade
    from fmograph.real import RealTrajectory, film, table_scene
    from fmograph.sim.noise import NoiseParams
    from fmograph.smoother.batch import smooth_batch

    rng = np.random.default_rng(0)
    for _ in range(seed + 1):  # the seed-th serve of the same stream of random serves
        start = np.array([rng.uniform(-0.4, 0.4), -1.3, rng.uniform(0.2, 0.4)])
        velocity = np.array([rng.uniform(-1, 1), rng.uniform(5, 8), rng.uniform(-0.5, 1.0)])
    t, position, bounces = _table_tennis_flight(start, velocity)
    recording = film(
        RealTrajectory(f"serve {seed}", "", t, position),
        table_scene(0.0),
        params=NoiseParams(depth_missing=1.0),
        seed=seed,
    )
    assert not np.any(np.asarray(recording.detections.has_depth) & np.asarray(recording.labels.is_true))
    track = smooth_batch(recording.detections, recording.scene)
    assert 100 * ade(track, recording.truth) < 15.0
    table_bounces = [e.t for e in track.bounces if e.plane == "table"]
    frame = 1.0 / recording.scene.camera.fps
    assert any(abs(found - bounces[0]) < frame for found in table_bounces), (table_bounces, bounces)


def test_detections_the_track_left_out_beside_a_bounce_anchor_contacts_too() -> None:
    """Noise-free pixels of a table serve with the three frames around its bounce left out of the
    track (a filter that mispredicts a bounce gates them out): from the track's own measurements
    no contact lies within a frame of the bounce; offered as unassociated detections, the one at
    the bounce anchors the table contact there."""
    from fmograph.real import table_scene

    serve = (np.array([0.2, -1.3, 0.3]), np.array([0.3, 6.5, 0.5]))
    t, position, bounces = _table_tennis_flight(*serve, rate=60.0)
    scene = table_scene(0.0)
    surfaces = scene_surfaces(scene)
    u, v, _ = project(scene, position)
    uv = np.column_stack([u, v])
    bounce_frame = round(bounces[0] * 60.0)
    left_out = np.arange(bounce_frame - 1, bounce_frame + 2)
    measured = np.setdiff1d(np.arange(len(t)), left_out)

    def hypotheses(extra: bool) -> list:
        return contact_hypotheses(
            pinhole_rig(scene), surfaces, np.asarray(scene.gravity), t, measured, uv[measured],
            np.full(measured.size, 0.5), scene.ball.drag_per_metre,
            unassociated_state=left_out if extra else None, unassociated_uv=uv[left_out] if extra else None,
        )  # fmt: skip

    table = surfaces.names.index("table")

    def at_bounce(found: list) -> list:
        plausible = [h for h in found if h.chi2_per_dof <= CONTACT_MAX_CHI2_PER_DOF]
        return [h for h in plausible if h.plane == table and abs(h.time - bounces[0]) < 1 / 60.0]

    assert not at_bounce(hypotheses(extra=False))
    found = at_bounce(hypotheses(extra=True))
    assert found and any(h.state in left_out for h in found)
    contact = position[bounce_frame]
    assert min(np.linalg.norm(h.position[:2] - contact[:2]) for h in found) < 0.1
