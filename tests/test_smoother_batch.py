"""The batch smoother end to end on the simulator: accuracy, bounces, outliers, depthless, hits."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from conftest import shot_truth, simulated_case

from fmograph.camera import surface_depth
from fmograph.metrics import amd_calibrated, position_errors
from fmograph.model import Detections
from fmograph.reference import track_reference
from fmograph.sim.noise import NoiseParams, depth_sigma
from fmograph.smoother import parallel, smooth
from fmograph.smoother.batch import Oracle, one_ball_per_frame, smooth_batch
from fmograph.smoother.filter import FilteredSegment
from fmograph.smoother.parallel import Pending, fork_available


def _ade(track, shot) -> float:
    return float(np.mean(position_errors(track, shot_truth(shot))))


@pytest.mark.parametrize("scenario,seed", [("1", 0), ("2", 0), ("4", 1), ("5", 0)])
def test_batch_is_accurate_and_beats_reference(scenario: str, seed: int) -> None:
    shot, detections, _ = simulated_case(scenario, seed)
    track = smooth_batch(detections, shot.scene)
    reference = track_reference(detections, shot.scene)
    batch_ade = _ade(track, shot)
    assert batch_ade < 0.12
    assert batch_ade < 0.4 * _ade(reference, shot)


def test_every_frame_of_a_track_has_one_row_with_status(corner_shot) -> None:
    shot, detections, _ = corner_shot
    track = smooth_batch(detections, shot.scene)
    for track_id in np.unique(track.track_id):
        frames = track.frame[track.track_id == track_id]
        assert np.array_equal(frames, np.arange(frames[0], frames[-1] + 1))
    observed = track.status == "observed"
    accepted_frames = np.unique(detections.frame[track.verdicts.accepted])
    assert set(track.frame[observed].tolist()) == set(accepted_frames.tolist())
    assert set(track.status.tolist()) <= {"observed", "filled"}
    assert track.covariance.shape == (len(track), 6, 6)
    eigen = np.linalg.eigvalsh(track.covariance)
    assert np.all(eigen > 0)


def test_bounce_times_recovered_within_one_frame() -> None:
    shot, detections, _ = simulated_case("2", 0)
    track = smooth_batch(detections, shot.scene)
    period = 1.0 / shot.scene.camera.fps
    covered = (track.t.min(), track.t.max())
    events = [e for e in shot.flight.events if e.plane != "hit" and covered[0] < e.t < covered[1]]
    # Two contacts inside one frame interval (a corner) are one interval of the graph: a known
    # limit (one bounce per interval), so only separate bounces are held to the one-frame claim.
    single = [e for e in events if all(o is e or abs(o.t - e.t) > 1.5 * period for o in events)]
    assert len(single) >= 2
    for event in single:
        assert any(b.plane == event.plane and abs(b.t - event.t) <= period for b in track.bounces), event


def test_outlier_heavy_case_keeps_the_ball() -> None:
    params = NoiseParams(clutter_rate=2.0, distractor_rate=0.5, depth_bleed=0.25)
    shot, detections, labels = simulated_case("5", 1, params)
    track = smooth_batch(detections, shot.scene)
    verdicts = track.verdicts
    false_accepted = np.sum(verdicts.accepted & ~labels.is_true)
    assert false_accepted <= 0.02 * np.sum(~labels.is_true)
    assert np.sum(verdicts.accepted & labels.is_true) >= 0.85 * np.sum(labels.is_true)
    # Bled depths more than 3 σ_z from the truth are detectable; most of them must be dropped.
    true_depth = surface_depth(shot.scene, shot.flight.position[detections.frame])
    far = np.abs(detections.depth - true_depth) > 3.0 * depth_sigma(params, true_depth)
    bled = labels.is_true & labels.depth_outlier & np.asarray(detections.has_depth) & far
    assert bled.sum() >= 10
    assert np.mean(~verdicts.depth_accepted[bled]) > 0.6
    assert _ade(track, shot) < 0.25


def test_depths_read_behind_the_ball_are_dropped_sooner_than_depths_in_front() -> None:
    """A depth the matcher read through the ball (a player behind it, not a court plane) lies
    behind the track: 4.2 σ behind (≈ 3.5 σ of its leave-one-out residual, whose σ is ≈ 1.2 σ
    here), with 1–4 m to the plane behind the ball, the bleed posterior drops it (its boundary
    is near 3 σ there), while the same offset in front of the ball (no bleed can be there) is
    left to the symmetric 3.9 σ gate, which keeps most of them.  The rows are where depths are
    dense (nearer than 8 m), so the leave-one-out σ stays close to σ."""
    from fmograph.smoother.options import SmootherOptions
    from fmograph.smoother.setup import prepare_measurements

    shot, detections, labels = simulated_case("4", 0, NoiseParams(depth_bleed=0.0))
    options = SmootherOptions()
    true_depth = surface_depth(shot.scene, shot.flight.position[detections.frame])
    sigma = options.depth_sigma_base + options.depth_sigma_per_m2 * true_depth**2
    span = prepare_measurements(detections, shot.scene, options).background - true_depth
    candidates = labels.is_true & np.asarray(detections.has_depth) & (true_depth < 8.0)
    with_depth = np.flatnonzero(candidates & (span > 1.0) & (span < 4.0))
    chosen = with_depth[2:-2:3]  # one in three, clear of the stretch's ends
    assert chosen.size >= 5
    kept = {}
    for side, sign in (("behind", +1.0), ("in front", -1.0)):
        depth = np.array(detections.depth, copy=True)
        depth[chosen] = true_depth[chosen] + sign * 4.2 * sigma[chosen]
        track = smooth_batch(replace(detections, depth=depth), shot.scene, options=options)
        assert track.verdicts.accepted[chosen].all()  # the pixels stay either way
        kept[side] = float(np.mean(track.verdicts.depth_accepted[chosen]))
    # With the symmetric gate alone all seven depths behind were kept.
    assert kept["behind"] <= 0.2
    assert kept["in front"] >= kept["behind"] + 0.4


def test_verdict_reasons_agree_with_acceptance() -> None:
    """An empty reason means accepted, and every accepted row has one (or depth_only): in
    scenario 1 seed 2 the final scoring takes a detection the track then leaves out (taking it
    made the track worse), once reported with an empty reason but not accepted."""
    shot, detections, _ = simulated_case("1", 2)
    verdicts = smooth_batch(detections, shot.scene).verdicts
    reason = np.asarray(verdicts.reason)
    np.testing.assert_array_equal(reason == "", verdicts.accepted & ~(reason == "depth_only"))
    assert set(reason[verdicts.accepted]) <= {"", "depth_only"}
    assert np.any(reason == "undone")


def test_pixels_only_track_follows_the_image() -> None:
    """No depth at all: the track still follows the ball in the image, every frame.

    The 3D range of a pixel-only track is NOT solved in every case (looking down the court the
    range along the rays is weakly observed; a plane contact pins it where the contact search
    finds one, see the test below and the README's limits): this asserts the 2D part, which an
    analyst overlaying the track on video relies on — typically within 3 px, and never lost (a
    wrong start can still cost a few frames at one end).
    """
    from fmograph.metrics import ade_pixels

    errors = []
    for seed in range(4):
        shot, detections, labels = simulated_case("1", seed, NoiseParams(depth_missing=1.0))
        assert not np.any(detections.has_depth[labels.is_true])  # only clutter boxes carry a depth
        track = smooth_batch(detections, shot.scene)
        errors.append(ade_pixels(track, shot_truth(shot), shot.scene))
    assert np.median(errors) < 3.0
    assert max(errors) < 10.0
    assert np.sum(track.verdicts.accepted & labels.is_true) >= 0.85 * np.sum(labels.is_true)


@pytest.mark.parametrize(("scenario", "seed"), [("1", 3), ("3", 2), ("4", 3)])
def test_a_pixel_only_track_takes_its_range_from_a_plane_contact(scenario: str, seed: int) -> None:
    """No depth at all: every whole-track start flies the ball metres from the truth (a slow flight
    close to the camera, or short of the wall) and explains the pixels with process noise — 450,
    461 and 112 cm ADE before the contact search.  A flight anchored where a pixel's ray meets a
    plane, with the bounce law across it, must put the track in range."""
    from fmograph.metrics import ade

    shot, detections, _ = simulated_case(scenario, seed, NoiseParams(depth_missing=1.0))
    track = smooth_batch(detections, shot.scene)
    assert ade(track, shot_truth(shot)) < 0.15


@pytest.mark.parametrize(("scenario", "seed", "limit"), [("3", 0, 0.08), ("4", 1, 0.12), ("5", 2, 0.35)])
def test_a_pixel_only_track_is_ranged_by_its_destreaked_boxes(scenario: str, seed: int, limit: float) -> None:
    """No depth at all: the range its boxes imply, with their motion streaks taken out
    (:mod:`fmograph.smoother.box_size`), puts the track in range.  The boxes' smaller side as it
    is overstates the ball (a streak across both image axes) and pulled these tracks towards the
    camera: 15, 349 and 530 cm ADE."""
    from fmograph.metrics import ade

    shot, detections, _ = simulated_case(scenario, seed, NoiseParams(depth_missing=1.0))
    track = smooth_batch(detections, shot.scene)
    assert ade(track, shot_truth(shot)) < limit


def test_racquet_hits_are_found(rally_shot) -> None:
    shot, detections, _ = rally_shot
    track = smooth_batch(detections, shot.scene)
    assert _ade(track, shot) < 0.25
    hits = [e.t for e in shot.flight.events if e.plane == "hit" and track.t.min() < e.t < track.t.max()]
    found = [b for b in track.bounces if b.plane in ("hit", "unknown")]
    assert hits and found
    near = sum(any(abs(b.t - h) < 0.1 for b in found) for h in hits)
    assert near >= 0.5 * len(hits)


def test_a_far_wall_bounce_is_placed_where_the_pixels_meet_the_wall(rally_shot) -> None:
    """The rally's front-wall bounce after the first hit (frame 41.3, 12 m from the camera, where a
    depth's σ is 0.6 m and two bled depths read the wall): the settled track bounced two frames
    early, 53 cm off over frames 35–56, in a basin its bounce shifts do not leave.  The contact the
    pixels place there is tried although depths surround it (the track bounces on that plane two
    frames away), and must put the bounce within a frame and the track within 10 cm."""
    shot, detections, _ = rally_shot
    track = smooth_batch(detections, shot.scene)
    fps = shot.scene.camera.fps
    wall = [e.t * fps for e in shot.flight.events if e.plane == "front" and 35 < e.t * fps < 50]
    found = [b.t * fps for b in track.bounces if b.plane == "front" and 35 < b.t * fps < 50]
    assert len(wall) == 1 and len(found) == 1
    assert abs(found[0] - wall[0]) < 1.0
    truth = shot_truth(shot)
    rows = np.flatnonzero((track.status != "forecast") & (track.frame >= 35) & (track.frame <= 56))
    at = np.searchsorted(truth.frame, track.frame[rows])
    assert rows.size == 22 and np.array_equal(truth.frame[at], track.frame[rows])
    assert np.linalg.norm(track.position[rows] - truth.position[at], axis=1).max() < 0.10


@pytest.mark.skipif(not fork_available(), reason="workers are forked on Linux only")
def test_a_ball_rolling_without_depth_is_tracked_on_the_floor(rally_shot) -> None:
    """The end of the rally, the ball settling and rolling on the floor, with every depth gone:
    flight would hold the ball up along the rays (7.3 cm mean, 9 cm above the floor); rolled, it
    stays on it."""
    shot, detections, _ = rally_shot
    settling = detections.subset(np.asarray(detections.frame) >= 240)
    pixels_only = replace(settling, depth=np.full(len(settling.frame), np.nan))
    track = smooth_batch(pixels_only, shot.scene)
    rows = np.flatnonzero(track.status != "forecast")
    truth = shot.flight.position[track.frame[rows]]
    assert np.all(truth[:, 2] < shot.scene.ball.radius + 0.005)  # the truth rolls throughout
    error = np.linalg.norm(track.position[rows] - truth, axis=1)
    assert error.mean() < 0.03
    assert np.max(track.position[rows, 2]) < shot.scene.ball.radius + 0.03


def test_workers_give_the_same_track_bit_for_bit(rally_shot, monkeypatch) -> None:
    """The trial solves spread over processes change nothing: the same rows, states, covariances,
    bounces and verdicts as in one process, and the worker really ran some of them."""
    shot, detections, _ = rally_shot
    serial = smooth_batch(detections, shot.scene)
    received = []
    receive = parallel._Worker.receive

    def counted(worker: parallel._Worker) -> tuple[bool, object]:
        received.append(worker)
        return receive(worker)

    monkeypatch.setattr(parallel._Worker, "receive", counted)
    spread = smooth_batch(detections, shot.scene, workers=2)
    assert len(received) > 10
    for name in ("frame", "t", "position", "velocity", "covariance", "status", "track_id"):
        np.testing.assert_array_equal(getattr(spread, name), getattr(serial, name))
    assert len(spread.bounces) == len(serial.bounces)
    for ours, theirs in zip(spread.bounces, serial.bounces, strict=True):
        assert (ours.t, ours.plane, ours.restitution) == (theirs.t, theirs.plane, theirs.restitution)
        np.testing.assert_array_equal(ours.position, theirs.position)
    for name in ("accepted", "depth_accepted", "mahalanobis", "reason"):
        np.testing.assert_array_equal(getattr(spread.verdicts, name), getattr(serial.verdicts, name))


def test_forecast_rows_grow_uncertain(corner_shot) -> None:
    shot, detections, _ = corner_shot
    track = smooth(detections, shot.scene, forecast=0.3)
    rows = np.flatnonzero(track.status == "forecast")
    assert rows.size == pytest.approx(0.3 * shot.scene.camera.fps, abs=1)
    sigma = track.position_sigma[rows].max(axis=1)
    assert np.all(np.diff(sigma) > -1e-9)
    assert np.all(np.diff(track.frame[rows]) == 1)


def test_oracle_is_at_least_as_good_as_batch(corner_shot) -> None:
    shot, detections, labels = corner_shot
    events = tuple((float(e.t), str(e.plane)) for e in shot.flight.events)
    oracle = smooth_batch(
        detections, shot.scene, oracle=Oracle(labels.is_true, ~labels.depth_outlier, events)
    )
    batch = smooth_batch(detections, shot.scene)
    assert _ade(oracle, shot) < 1.25 * _ade(batch, shot)


def test_covariances_are_honest_over_seeds() -> None:
    values = []
    for seed in range(4):
        shot, detections, _ = simulated_case("4", seed)
        values.append(amd_calibrated(smooth_batch(detections, shot.scene), shot_truth(shot)))
    assert 0.9 < np.median(values) < 2.2


def test_empty_detections_give_an_empty_track(corner_shot) -> None:
    shot, _, _ = corner_shot
    track = smooth_batch(Detections.empty(), shot.scene)
    assert len(track) == 0
    assert track.verdicts is not None and track.verdicts.accepted.size == 0


def _segment(first: int, last: int) -> FilteredSegment:
    frames = np.arange(first, last + 1)
    k = frames.size
    return FilteredSegment(
        frame=frames,
        t=frames / 60.0,
        state=np.tile(np.arange(6.0), (k, 1)) + frames[:, None],
        covariance=np.repeat(np.eye(6)[None], k, 0),
        association=np.arange(k),
        depth_used=np.zeros(k, bool),
        bounce_plane=np.full(k, -1),
        junctions=((k - 4, k - 3),) if k > 6 else (),
    )


def test_one_ball_per_frame_trims_or_drops_overlapping_tracks() -> None:
    long, overlapping, mostly_inside = _segment(0, 40), _segment(37, 60), _segment(55, 62)
    kept = one_ball_per_frame([overlapping, long, mostly_inside])
    assert [(int(s.frame[0]), int(s.frame[-1])) for s in kept] == [(0, 40), (41, 60)]
    tail = kept[1]
    np.testing.assert_array_equal(tail.state[:, 0], np.arange(41, 61))
    # The tail's junction keeps pointing at the same frames.
    (first, last), = tail.junctions
    assert tail.frame[first] == 57 and tail.frame[last] == 58


def test_one_ball_per_frame_gives_shared_frames_to_the_track_the_detector_believes() -> None:
    """A tentative that took over from a track on a distractor keeps the frames both held when
    its detections there are the surer ones; the earlier track ends where it starts."""
    from dataclasses import replace

    distractor, ball = _segment(35, 42), _segment(38, 80)
    # Measurement rows: the distractor's are 0…7, the ball's 100…142.
    distractor = replace(distractor, association=np.arange(8))
    ball = replace(ball, association=100 + np.arange(43))
    conf = np.full(200, 0.75)
    conf[:8] = [0.55, 0.56, 0.58, 0.3, 0.2, 0.25, 0.24, 0.27]
    kept = one_ball_per_frame([distractor, ball], conf)
    assert [(int(s.frame[0]), int(s.frame[-1])) for s in kept] == [(35, 37), (38, 80)]
    assert kept[0].junctions == ()  # the distractor's junction lay in the frames it gave up
    # Equal belief (a detector without confidences) keeps the earlier track's frames.
    kept = one_ball_per_frame([distractor, ball], np.full(200, 0.5))
    assert [(int(s.frame[0]), int(s.frame[-1])) for s in kept] == [(35, 42), (43, 80)]


def test_one_ball_per_frame_gives_shared_frames_to_the_track_that_took_the_detections_there() -> None:
    """A track coasting through a hit it missed takes one stray detection of the ball's new
    flight while the tentative following that flight waits to confirm: the frames both hold go
    to the tentative, which took several there, with or without the detector's confidences."""
    from dataclasses import replace

    coasting, ball = _segment(20, 47), _segment(40, 80)
    association = np.arange(28)
    association[20:27] = -1  # frames 40–46: nothing; frame 47: the stray detection
    coasting = replace(coasting, association=association)
    ball = replace(ball, association=100 + np.arange(41))
    for conf in (None, np.full(200, 0.5)):
        kept = one_ball_per_frame([coasting, ball], conf)
        assert [(int(s.frame[0]), int(s.frame[-1])) for s in kept] == [(20, 39), (40, 80)]
    # Two detections there each: the earlier track keeps its frames, as before.
    association[22] = 22
    kept = one_ball_per_frame([replace(coasting, association=association), ball], np.full(200, 0.5))
    assert [(int(s.frame[0]), int(s.frame[-1])) for s in kept] == [(20, 47), (48, 80)]


def _settled_problem(scenario: str, seed: int):
    """(shot, context, segment, problem) of the longest track batch smoothing leaves on a
    simulated case, its accepted detections and depths as the problem's measurements."""
    import fmograph.smoother.batch as batch
    from fmograph.smoother.options import SmootherOptions
    from fmograph.smoother.setup import prepare_measurements

    shot, detections, _ = simulated_case(scenario, seed)
    options = SmootherOptions()
    ctx = batch._Context(
        prepare_measurements(detections, shot.scene, options), shot.scene, options,
        batch.scene_surfaces(shot.scene),
    )  # fmt: skip
    track = smooth_batch(detections, shot.scene)
    longest = max(np.unique(track.track_id), key=lambda i: np.sum(track.track_id == i))
    rows = track.track_id == longest
    segment = FilteredSegment(
        frame=track.frame[rows], t=track.t[rows],
        state=np.column_stack([track.position[rows], track.velocity[rows]]),
        covariance=track.covariance[rows],
        association=np.full(int(rows.sum()), -1), depth_used=np.zeros(int(rows.sum()), bool),
        bounce_plane=np.full(int(rows.sum()), -1),
    )  # fmt: skip
    index = np.flatnonzero((ctx.meas.frame >= segment.frame[0]) & (ctx.meas.frame <= segment.frame[-1]))
    accepted = track.verdicts.accepted[ctx.meas.row[index]]
    association = segment.association.copy()
    association[ctx.meas.frame[index[accepted]] - segment.frame[0]] = index[accepted]
    depth = np.zeros(association.shape, bool)
    depth[association >= 0] = np.isfinite(ctx.meas.depth[association[association >= 0]])
    return shot, ctx, segment, batch._problem(ctx, segment, association, depth)


def test_prune_hits_takes_out_a_hit_the_flight_does_not_need_and_keeps_a_real_one() -> None:
    """A spurious hit put into a good solution of a hit-free flight is removed; a rally's true
    racquet hit survives the same test."""
    import fmograph.smoother.batch as batch
    from fmograph.smoother.graph import HIT, solve_segment

    solved = _settled_problem
    shot, ctx, segment, problem = solved("1", 0)
    kinds = np.zeros(len(segment.t) - 1, dtype=int)
    kinds[len(kinds) // 2] = HIT
    with_spurious = solve_segment(problem, segment.state, kinds, with_covariance=False)
    assert np.sum(with_spurious.kinds == HIT) == 1
    assert np.sum(batch._prune_hits(problem, with_spurious, ctx).kinds == HIT) == 0

    shot, ctx, segment, problem = solved("rally", 0)
    true_hits = [e.t for e in shot.flight.events if e.plane == "hit" and segment.t[0] < e.t < segment.t[-1]]
    assert true_hits
    kinds = np.zeros(len(segment.t) - 1, dtype=int)
    for t_hit in true_hits:
        kinds[int(np.searchsorted(segment.t, t_hit)) - 1] = HIT
    solution = solve_segment(problem, segment.state, kinds, with_covariance=False)
    kept = np.sum(batch._prune_hits(problem, solution, ctx).kinds == HIT)
    assert kept == np.sum(solution.kinds == HIT) == len(true_hits)


def test_a_hit_standing_in_for_bounces_across_a_depthless_stretch_is_pruned() -> None:
    """Scenario 5, seed 5 with the sensor's depth dropout: the filter loses the ball three times
    around a front-wall, floor and side-wall sequence it saw without depth, and each loss becomes a
    hit; between them the range is free and the robust pass flies the ball metres short of the
    wall.  Pruning must try the no-hit reading from the settled side carried across (the old test
    from the hit-shaped states kept every hit: 155 cm ADE)."""
    from fmograph.metrics import ade

    shot, detections, _ = simulated_case("5", 5, NoiseParams(depth_dropout="sensor"))
    track = smooth_batch(detections, shot.scene)
    assert ade(track, shot_truth(shot)) < 0.2
    hits = [b for b in track.bounces if b.plane == "hit"]
    assert len(hits) <= 1


def test_a_stretch_that_contradicts_its_depths_is_relaunched_from_them() -> None:
    """Rally 0 with the sensor's depth dropout: after the hit at frame 30 the ball flies to the
    front wall with no depth for 20 frames, and every whole-track start takes it for a lob metres
    short of the wall; the depths on its way back contradict that.  The stretch re-launched from
    its depth points must win (it was 43 cm ADE over the rally without the repair)."""
    from fmograph.metrics import ade

    shot, detections, _ = simulated_case("rally", 0, NoiseParams(depth_dropout="sensor"))
    track = smooth_batch(detections, shot.scene)
    assert ade(track, shot_truth(shot)) < 0.25


def test_depths_dropped_one_by_one_after_a_hit_before_a_wall_are_relaunched_through_it() -> None:
    """Rally 7 with the sensor's depth dropout: a hit 6 frames before a front-wall bounce, seen
    without depth, is fitted as two hits 4-5 m short of the wall; the depths after it sit 2-3σ
    beyond the track, under the gate, and each re-association drops more of them.  Re-checked
    once the track is settled, the run of dropped depths is re-launched from the hit through the
    wall, past the spurious second hit (without: 32.7 cm ADE over the rally)."""
    from fmograph.metrics import ade

    shot, detections, _ = simulated_case("rally", 7, NoiseParams(depth_dropout="sensor"))
    track = smooth_batch(detections, shot.scene)
    assert ade(track, shot_truth(shot)) < 0.1
    front = [b for b in track.bounces if b.plane == "front" and 3.35 < b.t < 3.45]
    assert front  # the bounce at 3.40 s, which two hits stood in for


def test_a_track_that_took_one_stray_detection_gives_the_shared_frames_to_the_next() -> None:
    """Rally 1 with the sensor's depth dropout: the filter track of frames 244-257 took the
    detection of frame 257 while the tentative that took over at 255 had taken 255 and 256.  The
    shared frames go to the tentative and the two tracks, end to end, are joined across a hit
    into one (the later one used to start at 258, on its own: 16.6 cm ADE over the rally).  The
    rest of the rally depends on the online smoother's track, one of the graph's starts: 6.6 cm
    in session 21, 5.2 or 10.3 cm with session 22's online changes (the re-acquisition rule took
    the online rows 244-257, coasted 1-7 m off, out of that start), 7.4 cm since session 23's
    (a tentative with a depth, confirmed beside a coasting online track, is followed on)."""
    from fmograph.metrics import ade

    shot, detections, _ = simulated_case("rally", 1, NoiseParams(depth_dropout="sensor"))
    track = smooth_batch(detections, shot.scene)
    assert np.unique(track.track_id).size == 1
    assert ade(track, shot_truth(shot)) < 0.1


def test_a_head_relaunched_from_its_depths_stops_at_the_next_hit() -> None:
    """Rally 3: the track's head is 2-4 m too far for its first 12 frames against the depths there,
    and a hit follows at frame 45.  The flight fitted to the head's own depth points must run to
    that hit, not through it (carried past it, its start lost to the other starts: 17.8 cm ADE)."""
    from fmograph.metrics import ade

    shot, detections, _ = simulated_case("rally", 3)
    track = smooth_batch(detections, shot.scene)
    assert ade(track, shot_truth(shot)) < 0.1


def test_an_outlying_detection_loses_its_box_range_bound_with_its_pixel() -> None:
    """Scenario 4, seed 0: the ball flies out of view near the camera for 20 frames while a
    small clutter blob is associated in the robust pass.  Its small box bounds the range metres
    beyond the true flight, and a hard bound ruled that flight out, leaving a hit to reach it
    (25 cm ADE); weighted like the blob's pixel, the bound goes with the outlier."""
    from fmograph.metrics import ade

    shot, detections, _ = simulated_case("4", 0)
    track = smooth_batch(detections, shot.scene)
    assert ade(track, shot_truth(shot)) < 0.12
    assert not [b for b in track.bounces if b.plane == "hit"]


def test_a_flight_out_of_view_close_to_the_camera_is_not_pushed_in_front_of_it() -> None:
    """Scenario 4, seed 9: the ball leaves the view for 28 frames near the camera, bouncing off
    the back and side walls there.  Bounding every state in front of the camera (not only the
    detected ones) ruled that flight out and kept a hit to explain the gap: 34 cm ADE."""
    from fmograph.metrics import ade

    shot, detections, _ = simulated_case("4", 9)
    track = smooth_batch(detections, shot.scene)
    assert ade(track, shot_truth(shot)) < 0.1


@pytest.mark.parametrize(("seed", "max_ade"), [(4, 0.2), (6, 0.1)])
def test_every_bounce_touches_its_plane(seed: int, max_ade: float) -> None:
    """Scenario 3: the far front wall, where depth is weakest.  A bounce factor reflects the
    velocity even where its interval's path misses the plane; without the contact-gap residual
    the front-wall bounce converged 0.5-0.8 m short of the wall (seed 6: 19 cm ADE)."""
    from fmograph.metrics import ade

    shot, detections, _ = simulated_case("3", seed)
    track = smooth_batch(detections, shot.scene)
    names = {plane.name for plane in shot.scene.planes}
    bounces = [b for b in track.bounces if b.plane in names]
    assert any(b.plane == "front" for b in bounces)
    for bounce in bounces:
        plane = shot.scene.plane(bounce.plane)
        gap = float(bounce.position @ plane.normal - plane.offset) - shot.scene.ball.radius
        assert abs(gap) < 0.02, (bounce.plane, gap)
    assert ade(track, shot_truth(shot)) < max_ade


def test_lagged_states_put_the_online_solution_on_the_segment_frames() -> None:
    """The online start: online rows replace the filter's states at their frames (forecast rows
    never), the filter's states stay elsewhere, and too little overlap gives no start."""
    import fmograph.smoother.batch as batch
    from fmograph.model import Track

    frames = np.arange(10, 30)
    segment = FilteredSegment(
        frame=frames, t=frames / 60.0, state=np.zeros((20, 6)), covariance=np.repeat(np.eye(6)[None], 20, 0),
        association=np.zeros(20, int), depth_used=np.zeros(20, bool), bounce_plane=np.full(20, -1),
    )
    online_frames = np.arange(14, 40)
    states = np.column_stack([online_frames, np.ones(26), np.zeros(26)])
    status = np.where(online_frames >= 25, "forecast", "filled").astype(object)
    track = Track(
        frame=online_frames, t=online_frames / 60.0, position=states, velocity=np.ones((26, 3)),
        covariance=np.repeat(np.eye(3)[None], 26, 0), status=status, track_id=np.zeros(26, int),
    )
    ctx = batch._Context(None, None, None, None, online=Pending(lambda: track))  # type: ignore[arg-type]
    out = batch._lagged_states(ctx, segment, segment.state)
    assert out is not None
    taken = (frames >= 14) & (frames < 25)
    np.testing.assert_array_equal(out[taken, 0], frames[taken])
    np.testing.assert_array_equal(out[taken, 3:], 1.0)
    np.testing.assert_array_equal(out[~taken], 0.0)
    later = np.arange(27, 53)  # 3 of the segment's 20 frames
    shifted = replace(track, frame=later, t=later / 60.0)
    short = batch._Context(None, None, None, None, online=Pending(lambda: shifted))  # type: ignore[arg-type]
    assert batch._lagged_states(short, segment, segment.state) is None


# --- the gate against the smoothed track ---------------------------------------------------------


def test_a_true_detection_in_the_heavy_tail_is_kept_and_a_far_one_rejected() -> None:
    """Beyond the 4.3σ prediction gate but within the smoothed track's 6.1σ gate: the ball's own
    detection (a detector centre off by 5.5σ) is accepted; one 15σ off is still an outlier."""
    from conftest import make_exact_detections, make_floor_scene, make_parabola_truth

    from fmograph.smoother.options import SmootherOptions
    from fmograph.smoother.setup import prepare_measurements

    scene = make_floor_scene()
    truth = make_parabola_truth(scene, np.array([-1.0, -0.5, 5.0]), np.array([4.0, -2.0, 2.0]), 60)
    exact = make_exact_detections(scene, truth)
    sigma = float(prepare_measurements(exact, scene, SmootherOptions()).pixel_sigma[30])
    u = np.array(exact.u, dtype=float)
    u[30] += 5.5 * sigma  # within the track gate
    u[40] += 15.0 * sigma  # an outlier
    detections = replace(exact, u=u)

    verdicts = smooth_batch(detections, scene).verdicts
    assert verdicts.accepted[30] and not verdicts.accepted[40]
    narrow = smooth_batch(detections, scene, options=SmootherOptions(track_gate_probability=None)).verdicts
    assert not narrow.accepted[30] and not narrow.accepted[40]


def test_the_track_reports_covariances_scaled_by_the_variance_factor(corner_shot) -> None:
    """The factor scales what the track reports, not the estimate or its association."""
    from fmograph.smoother.options import SmootherOptions

    shot, detections, _ = corner_shot
    scaled = smooth_batch(detections, shot.scene)
    raw = smooth_batch(detections, shot.scene, options=SmootherOptions(scale_covariance=False))
    np.testing.assert_array_equal(scaled.position, raw.position)
    np.testing.assert_array_equal(scaled.verdicts.accepted, raw.verdicts.accepted)
    ratio = scaled.covariance[:, 0, 0] / raw.covariance[:, 0, 0]
    assert np.allclose(ratio, ratio[0]) and abs(ratio[0] - 1.0) > 0.05  # one factor, not 1 here


def test_a_hit_placed_an_interval_late_is_moved_to_where_it_happened() -> None:
    """Each of a rally's racquet hits put one interval after the one it happened in (its first
    state after the hit then lies on the old flight) goes back to its own interval."""
    import fmograph.smoother.batch as batch
    from fmograph.smoother.graph import HIT, solve_segment

    shot, _, segment, problem = _settled_problem("rally", 0)
    true_hits = [e.t for e in shot.flight.events if e.plane == "hit" and segment.t[0] < e.t < segment.t[-2]]
    assert true_hits
    intervals = [int(np.searchsorted(segment.t, t_hit)) - 1 for t_hit in true_hits]
    kinds = np.zeros(len(segment.t) - 1, dtype=int)
    kinds[np.array(intervals) + 1] = HIT
    late = solve_segment(problem, segment.state, kinds, with_covariance=False)
    shifted = batch._shift_hits(problem, late)
    assert np.flatnonzero(shifted.kinds == HIT).tolist() == intervals
    # Where the hits already are, nothing moves.
    kinds = np.zeros(len(segment.t) - 1, dtype=int)
    kinds[intervals] = HIT
    placed = solve_segment(problem, segment.state, kinds, with_covariance=False)
    assert np.flatnonzero(batch._shift_hits(problem, placed).kinds == HIT).tolist() == intervals


def test_a_launch_through_a_wall_bounce_finds_the_velocity_that_reaches_the_depths(corner_shot) -> None:
    """The depth points after a wall bounce, seen from a state before it: the gravity-only
    launch aims at them straight (through the wall), the launch through the bounce model finds
    the velocity that bounces there (the drive to the front wall seen without depth)."""
    import fmograph.smoother.batch as batch
    from fmograph.smoother.options import SmootherOptions
    from fmograph.smoother.setup import prepare_measurements

    shot, detections, _ = corner_shot
    options = SmootherOptions()
    ctx = batch._Context(
        prepare_measurements(detections, shot.scene, options), shot.scene, options,
        batch.scene_surfaces(shot.scene),
    )  # fmt: skip
    flight = shot.flight
    fps = shot.scene.camera.fps
    events = flight.events
    # A wall contact with no other contact for 0.1 s before it and 0.2 s after it.
    wall = next(
        e
        for k, e in enumerate(events)
        if e.plane not in ("floor", "hit")
        and (k == 0 or e.t - events[k - 1].t > 0.1)
        and (k + 1 == len(events) or events[k + 1].t - e.t > 0.2)
    )
    contact = int(np.floor(float(wall.t) * fps))
    anchor, end = contact - 6, contact + 11
    point_state = np.arange(contact + 3, end + 1, 2)
    rng = np.random.default_rng(0)
    points = flight.position[point_state] + rng.normal(0.0, 0.05, (point_state.size, 3))
    t = np.asarray(flight.t)
    state = np.r_[flight.position[anchor], 0.0, 0.0, 0.0]  # the track's position, any velocity
    through = batch._launched_through(ctx, t, state, anchor, end, point_state, points)
    assert through is not None
    np.testing.assert_array_equal(through[:3], state[:3])
    truth = flight.velocity[anchor]
    assert np.linalg.norm(through[3:] - truth) < 0.05 * np.linalg.norm(truth)
    # Aimed straight at them under gravity alone (``launch.launch_velocity``'s fit, over all the
    # points): far off, the bounce reversed the normal part.
    dt = (t[point_state] - t[anchor])[:, None]
    straight = np.median((points - state[:3] - 0.5 * np.asarray(shot.scene.gravity) * dt**2) / dt, axis=0)
    assert np.linalg.norm(straight - truth) > 0.3 * np.linalg.norm(truth)
    # Too few depth points beyond the anchor: no launch.
    assert batch._launched_through(ctx, t, state, anchor, end, point_state[:3], points[:3]) is None


def test_detections_the_filter_coasted_past_after_a_hit_before_a_wall_are_taken() -> None:
    """Rally 7 filmed at 30 frames/s: a hit (frame 98.8) three frames before a front-wall bounce
    (102.1).  The filter coasts from frame 97 to 107 past the detections of both flights; without
    them in the graph the track bridged the coast with one hit at 107, 1-3 m from the ball, and
    the re-association against it could not take them back.  Tried as the ball after a hit where
    the coast began (the flight after it carried back through the wall), the run is taken."""
    shot, detections, labels = simulated_case("rally", 7, fps=30.0)
    track = smooth_batch(detections, shot.scene)
    run = np.flatnonzero(np.asarray(labels.is_true) & (detections.frame >= 100) & (detections.frame <= 106))
    assert run.size >= 5
    assert np.all(track.verdicts.accepted[run])
    rows = np.flatnonzero(np.isin(track.frame, detections.frame[run]))
    errors = np.linalg.norm(track.position[rows] - shot.flight.position[track.frame[rows]], axis=1)
    assert np.max(errors) < 0.3
    assert any(b.plane == "front" and 3.35 < b.t < 3.45 for b in track.bounces)
