"""The online fixed-lag smoother: equals the batch with a full lag, streams, stays bounded, gates."""

from __future__ import annotations

import io
import os
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
from conftest import (
    ball_and_distractor,
    distractor_at_the_start,
    make_exact_detections,
    make_floor_scene,
    make_parabola_truth,
    shot_truth,
    simulated_case,
)

from fmograph import cli
from fmograph.compare import DEFAULT_REAL
from fmograph.errors import InputError
from fmograph.io.detections import write_detections
from fmograph.io.scene import write_scene
from fmograph.io.stream import TrackStreamWriter, read_detection_stream
from fmograph.io.track import TRACK_COLUMNS
from fmograph.metrics import ade
from fmograph.model import Detections, Scene, Track, Truth
from fmograph.smoother import smooth
from fmograph.smoother.batch import smooth_batch
from fmograph.smoother.online import (
    OnlineSmoother,
    fill_frame_gaps,
    replay_frames,
    smooth_online,
    stream_online,
)
from fmograph.smoother.options import SmootherOptions

REPO = Path(__file__).resolve().parents[1]
WITHOUT_REAL = pytest.mark.skipif(not DEFAULT_REAL.is_dir(), reason="../shared/data/real is absent")


def _clean_case(frames: int = 90, seed: int = 0) -> tuple[Scene, Truth, Detections]:
    """One floor bounce seen with small Gaussian noise and no outliers."""
    scene = make_floor_scene()
    truth = make_parabola_truth(scene, np.array([-1.0, -0.5, 5.0]), np.array([4.0, -2.0, 2.0]), frames)
    exact = make_exact_detections(scene, truth)
    rng = np.random.default_rng(seed)
    n = len(exact)
    noisy = Detections(
        exact.frame, exact.t, exact.u + rng.normal(0, 1.0, n), exact.v + rng.normal(0, 1.0, n),
        exact.w, exact.h, exact.conf, exact.depth + rng.normal(0, 0.03, n),
    )  # fmt: skip
    return scene, truth, noisy


def _positions_by_frame(track, frames: np.ndarray) -> np.ndarray:
    rows = track.status != "forecast"
    index = {int(f): i for i, f in zip(track.frame[rows], np.flatnonzero(rows), strict=True)}
    return np.array([track.position[index[int(f)]] for f in frames])


# --- accuracy ----------------------------------------------------------------------------------


def test_a_lag_covering_the_recording_equals_the_batch_smoother() -> None:
    scene, truth, detections = _clean_case()
    # The online window's model: no spin lift and the configured process noise throughout (the
    # batch's final solve models the lift with less process noise; it may only do better).
    batch = smooth_batch(detections, scene, options=SmootherOptions(lift_sigma=None, final_accel_psd=None))
    assert ade(smooth_batch(detections, scene), truth) <= ade(batch, truth)
    online = smooth_online(detections, scene, lag=10.0)
    assert np.array_equal(online.frame, batch.frame)
    difference = np.linalg.norm(_positions_by_frame(online, batch.frame) - batch.position, axis=1)
    assert difference.mean() < 0.02 and difference.max() < 0.05
    assert abs(ade(online, truth) - ade(batch, truth)) <= 0.1 * ade(batch, truth)
    assert [b.plane for b in online.bounces] == ["floor"]
    assert abs(online.bounces[0].t - batch.bounces[0].t) < 1.0 / scene.camera.fps


def test_a_track_confirmed_beside_a_distractor_starts_on_the_ball() -> None:
    # The distractor in frame 0 is seeded first; had its hypothesis taken the ball's next
    # detections, the ball's own would have died and the track begun frames later.
    scene, truth, detections, _ = distractor_at_the_start()
    lagged = smooth_online(detections, scene, lag=0.5)
    assert lagged.frame[0] == 0
    errors = np.linalg.norm(lagged.position - truth.position[lagged.frame], axis=1)
    assert errors[:10].max() < 0.02


def test_lagged_output_is_close_to_batch_and_better_than_filtered() -> None:
    scene, truth, detections = _clean_case()
    batch_ade = ade(smooth_batch(detections, scene), truth)
    lagged = smooth_online(detections, scene, lag=0.5)
    filtered = smooth_online(detections, scene, lag=0.5, online_output="filtered")
    assert ade(lagged, truth) <= 1.3 * batch_ade
    assert ade(lagged, truth) < ade(filtered, truth)
    assert lagged.covariance.shape[1:] == (6, 6)
    # Honest covariances: no larger errors than the covariance says (this noise is below the model's
    # σ, so the covariance is conservative here; not absurdly so).
    errors = _positions_by_frame(lagged, truth.frame[lagged.frame]) - truth.position[lagged.frame]
    mahalanobis2 = np.einsum("ni,nij,nj->n", errors, np.linalg.inv(lagged.position_covariance), errors)
    assert 0.05 < float(np.mean(mahalanobis2)) / 3.0 < 2.0


def test_simulated_rally_is_tracked_through_bounces_and_hits(rally_shot) -> None:
    shot, detections, _ = rally_shot
    track = smooth(detections, shot.scene, mode="online", lag=0.5)
    truth = shot_truth(shot)
    assert ade(track, truth) < 0.15
    # Every bounce it reports is a true contact (same plane, within 5 frames), and it reports most
    # of them; once the ball rests on the floor it rolls (no bounce every few frames).
    fps = shot.scene.camera.fps
    contacts = [(event.t * fps, event.plane) for event in shot.flight.events if event.plane != "hit"]
    assert len(track.bounces) >= 8
    for bounce in track.bounces:
        assert any(abs(bounce.t * fps - frame) <= 5 and bounce.plane == plane for frame, plane in contacts)
    assert track.verdicts is not None and track.verdicts.accepted.shape == (len(detections),)
    assert track.verdicts.accepted.sum() >= 0.8 * np.sum(np.isfinite(detections.u)) - 40


# --- gating ------------------------------------------------------------------------------------


def test_gating_rejects_an_injected_outlier() -> None:
    scene, truth, detections = _clean_case()
    outlier_frame = 40
    # A second candidate 60 px from the ball in one frame, and the ball's only detection replaced
    # by one 80 px off in another: both must be rejected at the gate.
    extra = Detections.from_arrays(
        np.array([outlier_frame]), detections.u[[outlier_frame]] + 60.0, detections.v[[outlier_frame]],
        fps=60.0, t=detections.t[[outlier_frame]], depth=detections.depth[[outlier_frame]] + 1.0,
    )  # fmt: skip
    rows = [
        detections.subset(np.arange(outlier_frame + 1)),
        extra,
        detections.subset(np.arange(outlier_frame + 1, 90)),
    ]
    merged = Detections(*(np.concatenate([getattr(part, name) for part in rows]) for name in (
        "frame", "t", "u", "v", "w", "h", "conf", "depth")))  # fmt: skip
    replaced_frame = 60
    u = np.array(merged.u)
    u[merged.frame == replaced_frame] += 80.0
    merged = Detections(merged.frame, merged.t, u, merged.v, merged.w, merged.h, merged.conf, merged.depth)

    track = smooth_online(merged, scene, lag=0.5)
    verdicts = track.verdicts
    injected = outlier_frame + 1  # its row index
    assert not verdicts.accepted[injected] and verdicts.reason[injected] == "gate"
    assert verdicts.mahalanobis[injected] > 10.0
    assert verdicts.accepted[outlier_frame]
    replaced = int(np.flatnonzero(merged.frame == replaced_frame)[0])
    assert not verdicts.accepted[replaced] and verdicts.reason[replaced] == "gate"
    assert track.status[track.frame == replaced_frame][0] == "filled"
    assert ade(track, truth) < 0.03


def test_update_reports_each_candidate_and_the_forecast() -> None:
    scene, _, detections = _clean_case()
    smoother = OnlineSmoother(scene, lag=0.1)
    estimates = [
        smoother.update(f, t, detections.subset(rows)) for f, t, rows in replay_frames(detections, 60.0)
    ]
    first_track = next(i for i, e in enumerate(estimates) if e.filtered is not None)
    options = SmootherOptions()
    assert first_track < options.confirm_window  # confirmed within the filter's window
    assert len(estimates[first_track].backfill) == first_track  # the frames before confirmation
    first_lagged = next(i for i, e in enumerate(estimates) if e.lagged is not None)
    assert estimates[first_lagged].lagged.frame == 0
    assert detections.t[first_lagged] >= 0.1 - 1e-9
    estimate = estimates[50]
    assert estimate.accepted_index == 0 and estimate.accepted.tolist() == [True]
    assert estimate.reasons == ("",) and np.isfinite(estimate.mahalanobis).all()
    forecast = estimate.forecast(0.2)
    assert forecast.state.shape == (12, 6) and forecast.covariance.shape == (12, 6, 6)
    assert np.all(np.diff(np.trace(forecast.covariance[:, :3, :3], axis1=1, axis2=2)) > 0)
    remaining = smoother.finish()
    released = sum(len(e.lagged_states) for e in estimates) + len(remaining)
    assert released == len(detections)  # every frame of the track, once
    with pytest.raises(ValueError):
        smoother.update(10, 10 / 60.0, Detections.empty())  # frames must increase


# --- bounded resources ---------------------------------------------------------------------------


def test_a_long_rally_runs_in_a_bounded_window() -> None:
    shot, detections, _ = simulated_case("rally", 1, duration=12.0)
    lag = 0.5
    smoother = OnlineSmoother(shot.scene, lag=lag)
    keys, slots = [], []
    for frame, t, rows in replay_frames(detections, shot.scene.camera.fps):
        smoother.update(frame, t, detections.subset(rows))
        keys.append(smoother.window_keys)
        slots.append(smoother.window_factor_slots)
    smoother.finish()
    fps = shot.scene.camera.fps
    planes = len(shot.scene.planes)
    assert max(keys) <= lag * fps + 3 + planes  # states of the window, plus a surface per plane
    assert max(keys) >= lag * fps  # and the window does fill
    assert max(slots) <= 4 * (lag * fps + 3 + planes)  # ISAM2 reuses the slots it frees
    assert smoother.lost_states == 0


# --- streaming -----------------------------------------------------------------------------------


def test_stream_reader_yields_each_frame_when_complete() -> None:
    text = "frame,t,u,v,depth\n0,0.0,10,20,4.0\n0,0.0,30,40,\n\n2,,50,60,0\n3,0.05,1,2,3\n"
    chunks = list(read_detection_stream(io.StringIO(text), fps=60.0))
    assert [c.frame.tolist() for c in chunks] == [[0, 0], [2], [3]]
    assert np.isnan(chunks[0].depth[1]) and np.isnan(chunks[1].depth[0])  # empty and 0 are missing
    assert chunks[1].t[0] == pytest.approx(2 / 60.0)
    filled = list(fill_frame_gaps(chunks))
    assert [f for f, _, _ in filled] == [0, 1, 2, 3]
    assert filled[1][1] == pytest.approx(1 / 60.0) and len(filled[1][2]) == 0


@pytest.mark.parametrize(
    ("text", "line", "field"),
    [
        ("frame,u,v\n0,1,2\n1,x,2\n", 3, "u"),
        ("frame,u,v\n2,1,2\n1,1,2\n", 3, "frame"),
        ("frame,u,v\n0,1,2\n0,1,2\n", 3, None),
        ("frame,u\n0,1\n", 1, "v"),
        ("frame,u,v\n0,1\n", 2, None),
        ("frame,t,u,v\n0,0.1,1,2\n1,0.1,1,2\n", 3, "t"),
    ],
)
def test_stream_reader_names_the_bad_line(text: str, line: int, field: str | None) -> None:
    with pytest.raises(InputError) as caught:
        list(read_detection_stream(io.StringIO(text), fps=60.0))
    assert caught.value.line == line and caught.value.field == field


def test_stream_writes_the_same_rows_as_the_replay(tmp_path: Path) -> None:
    scene, _, detections = _clean_case(frames=60)
    out = io.StringIO()
    writer = TrackStreamWriter(out, scene)
    chunks = (detections.subset(rows) for _, _, rows in replay_frames(detections, 60.0))
    summary = stream_online(chunks, scene, writer.write, lag=0.5, forecast=0.1)
    lines = out.getvalue().splitlines()
    assert lines[0] == ",".join(TRACK_COLUMNS)
    replay = smooth_online(detections, scene, lag=0.5, forecast=0.1)
    assert len(lines) - 1 == len(replay) == summary.rows + summary.forecast_rows
    assert summary.candidates == {"accepted": len(detections)}
    first = lines[1].split(",")
    assert int(first[0]) == int(replay.frame[0]) and float(first[2]) == pytest.approx(replay.position[0, 0])


def test_cli_stream_reports_bad_input_in_one_line(tmp_path: Path, monkeypatch, capsys) -> None:
    scene_path = tmp_path / "scene.json"
    write_scene(scene_path, make_floor_scene())
    monkeypatch.setattr(sys, "stdin", io.StringIO("frame,u,v\n0,1,2\n1,oops,2\n"))
    status = cli.main(["smooth", "-", "--scene", str(scene_path), "--mode", "online", "--out", "-"])
    assert status == cli.EXIT_BAD_INPUT
    message = capsys.readouterr().err.strip().splitlines()
    assert message == ["fmograph: <stdin>:3: field 'u': not a number ('oops')"]


def test_cli_stream_answers_before_the_input_ends(tmp_path: Path) -> None:
    scene, _, detections = _clean_case(frames=40)
    scene_path, detections_path = tmp_path / "scene.json", tmp_path / "detections.csv"
    write_scene(scene_path, scene)
    write_detections(detections_path, detections)
    header, *rows = detections_path.read_text().splitlines()
    command = [sys.executable, "-m", "fmograph", "smooth", "-", "--scene", str(scene_path),
               "--mode", "online", "--lag", "0.05", "--out", "-"]  # fmt: skip
    environment = {**os.environ, "PYTHONPATH": str(REPO)}
    process = subprocess.Popen(command, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                               text=True, cwd=REPO, env=environment)  # fmt: skip
    try:
        assert process.stdin is not None and process.stdout is not None
        process.stdin.write(header + "\n")
        for row in rows[:12]:  # a blank line after each frame: the frame is complete, process it now
            process.stdin.write(row + "\n\n")
        process.stdin.flush()
        received: list[str] = []
        reader = threading.Thread(
            target=lambda: received.extend([process.stdout.readline(), process.stdout.readline()])
        )
        reader.start()
        reader.join(timeout=30)
        assert not reader.is_alive(), "no estimate line came while the input was still open"
        assert process.poll() is None  # still running: the input has not ended
        assert received[0].strip() == ",".join(TRACK_COLUMNS)
        assert received[1].split(",")[0] == "0" and received[1].split(",")[11] == "observed"
        for row in rows[12:]:
            process.stdin.write(row + "\n")
        process.stdin.close()
        rest = process.stdout.read()
        assert process.wait(timeout=30) == 0
    finally:
        if process.poll() is None:
            process.kill()
    assert len(rest.splitlines()) + 1 == len(detections)


# --- the per-frame fast paths ------------------------------------------------------------------


def _states_towards_planes(scene: Scene, count: int, seed: int) -> np.ndarray:
    """States 0–1.5 m in front of a plane (some near a corner), moving at 3–40 m/s, mostly at it."""
    from fmograph.smoother.setup import contact_planes

    planes = contact_planes(scene)
    rng = np.random.default_rng(seed)
    camera_point = scene.camera_to_world(np.array([0.0, 0.0, 5.0]))
    states = np.empty((count, 6))
    for row in range(count):
        plane = planes[row % len(planes)]
        # A point in front of this plane, slid towards the camera's view and, every third state,
        # towards a second plane (a corner).
        point = camera_point - (float(plane.normal @ camera_point) - plane.offset) * plane.normal
        if row % 3 == 0 and len(planes) > 1:
            other = planes[(row + 1) % len(planes)]
            point = point - 0.7 * (float(other.normal @ point) - other.offset) * other.normal
        position = point + rng.uniform(0.0, 1.5) * plane.normal + rng.normal(0.0, 0.3, 3)
        direction = -plane.normal + rng.normal(0.0, 0.6, 3)
        velocity = rng.uniform(3.0, 40.0) * direction / np.linalg.norm(direction)
        states[row] = np.r_[position, velocity]
    return states


@pytest.mark.parametrize("step", [1 / 60, 1 / 30, 0.007])
def test_fast_forecast_equals_forecast_states(corner_shot, step: float) -> None:
    from fmograph.smoother.forecast import forecast_states

    scene = corner_shot[0].scene
    smoother = OnlineSmoother(scene, 0.5)
    fast = smoother._forecaster.forecast
    covariance = np.diag([0.01, 0.02, 0.03, 0.5, 0.4, 0.3]) + 0.001
    bounces = corners = 0
    for state in _states_towards_planes(scene, 60, seed=3):
        slow = forecast_states(fast.model, fast.surfaces, state, covariance, 1.0, 0.2, step, fast.options)
        quick = fast(state, covariance, 1.0, 0.2, step)
        np.testing.assert_array_equal(quick.t, slow.t)
        np.testing.assert_array_equal(quick.state, slow.state)  # the same RK4 and bounce arithmetic
        np.testing.assert_array_equal(quick.bounce_plane, slow.bounce_plane)
        scale = np.abs(slow.covariance).max()
        np.testing.assert_allclose(quick.covariance, slow.covariance, rtol=0, atol=1e-12 * scale)
        bounces += int(np.any(slow.bounce_plane >= 0))
        corners += int(np.sum(slow.bounce_plane >= 0) >= 2)
    assert bounces >= 20 and corners >= 1  # the bounce branch and repeated bounces were exercised


def _linearised(factor, values) -> tuple[np.ndarray, np.ndarray]:
    linear = factor.linearize(values)
    return linear.getA(), linear.getb()


def test_memoised_factors_linearise_as_the_adapters_and_follow_moved_values() -> None:
    import gtsam

    from factors import gtsam_adapters as adapters
    from factors.bounce import ContactPlane
    from fmograph.smoother.setup import ballistic_model, pinhole_rig

    scene = make_floor_scene()
    model = ballistic_model(scene, SmootherOptions())
    rig = pinhole_rig(scene)
    plane = ContactPlane(normal=np.array([0.0, -1.0, 0.0]), offset=-1.2 + scene.ball.radius)
    dt = 1 / 60
    bounce_noise = gtsam.noiseModel.Gaussian.Covariance(model.Q(dt) + 0.01 * np.eye(6))
    pixel_depth, sigmas = np.array([700.0, 380.0, 4.9]), np.array([1.5, 1.5, 0.05])
    surface = gtsam.symbol("s", 0)
    factories = [
        lambda memoise: adapters.motion_factor(1, 2, model, dt, memoise=memoise),
        lambda memoise: adapters.bounce_factor(
            1, 2, surface, model, dt, plane, bounce_noise, memoise=memoise
        ),
        lambda memoise: adapters.pixel_depth_factor(2, rig, pixel_depth, sigmas, memoise=memoise),
        lambda memoise: adapters.pixel_factor(2, rig, pixel_depth[:2], sigmas[:2], memoise=memoise),
    ]
    pairs = [(factory(True), factory(False)) for factory in factories]
    start = np.array([0.3, 1.0, 5.0, 2.0, 6.0, 1.0])  # reaches the floor within dt
    for shift in (0.0, 0.0, 0.02, -0.05):  # repeats (memo hits), then moved values
        values = gtsam.Values()
        values.insert(1, start + shift)
        values.insert(2, model.propagate(start, dt) + 2 * shift)
        values.insert(surface, np.array([0.9, 0.1 + shift]))
        for memoised, reference in pairs:
            assert memoised.error(values) == pytest.approx(reference.error(values), rel=1e-12, abs=1e-12)
            ours, theirs = _linearised(memoised, values), _linearised(reference, values)
            for mine, expected in zip(ours, theirs, strict=True):
                np.testing.assert_allclose(mine, expected, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize(("ball_conf", "expect_takeover"), [(0.9, True), (0.1, False)])
def test_online_track_follows_the_believed_detection(ball_conf: float, expect_takeover: bool) -> None:
    """A ball seen from frame 30 beside a ball-like flight seen all along: the one the detector
    believes (confidence 0.9 against 0.1) holds the track while both are in view."""
    distractor_conf = 0.1 if expect_takeover else 0.9
    detections, scene, is_ball = ball_and_distractor(ball_conf=ball_conf, distractor_conf=distractor_conf)
    track = smooth_online(detections, scene, online_output="filtered")  # type: ignore[arg-type]
    accepted = track.verdicts.accepted
    ball_taken = int(np.sum(accepted & is_ball & (detections.frame < 70)))
    if expect_takeover:
        assert ball_taken >= 30
    else:
        assert ball_taken <= 5


# --- a bled depth at the track's start ---------------------------------------------------------


@pytest.mark.parametrize(("scenario", "seed"), [("1", 2), ("2", 0)])
def test_a_first_depth_bled_to_the_wall_does_not_mislead_the_track(scenario: str, seed: int) -> None:
    """The track's first detection reads the plane behind the ball (stereo saw through it): the
    seed weighs that depth as a possible bleed, so the true depths after it are not gated out."""
    from dataclasses import replace

    from fmograph.camera import background_depth

    shot, detections, labels = simulated_case(scenario, seed)
    first = int(np.flatnonzero(labels.is_true & np.isfinite(detections.depth))[0])
    depth = np.array(detections.depth, dtype=float)
    row = slice(first, first + 1)
    depth[first] = background_depth(shot.scene, detections.u[row], detections.v[row])[0]
    bled = replace(detections, depth=depth)

    def online_ade(d: Detections) -> float:
        track = smooth_online(d, shot.scene, lag=0.5)
        return float(np.mean(np.linalg.norm(track.position - shot.flight.position[track.frame], axis=1)))

    clean, misled = online_ade(detections), online_ade(bled)
    assert misled <= 1.25 * clean + 0.005, (clean, misled)


@pytest.mark.real
@WITHOUT_REAL
def test_online_follows_real_flights_about_as_well_as_batch() -> None:
    """Real table-tennis flights filmed by the virtual camera: depths that bled to the room behind
    at a flight's start once sent the online track along the wrong ray depth (mean 21 cm over
    these 40 flights against batch's 2.2 cm)."""
    from fmograph.compare import real_recordings, score

    recordings, _ = real_recordings(DEFAULT_REAL, limit=40)
    online, batch = [], []
    for recording in recordings:
        for mode, errors in (("online", online), ("batch", batch)):
            track = smooth(recording.detections, recording.scene, mode=mode)  # type: ignore[arg-type]
            errors.append(score(track, recording, 0.0)["ade_cm"])
    assert np.mean(online) <= 2.5 * np.mean(batch), (np.mean(online), np.mean(batch))


@pytest.mark.real
@WITHOUT_REAL
def test_a_shadow_hypothesis_replaces_a_track_that_keeps_dropping_good_depths(monkeypatch) -> None:
    """Real flight 66: its track starts on depths that lead it astray and then drops the true
    ones, clear of the background, frame after frame; the shadow seeded on them takes over."""
    import fmograph.smoother.online as online
    from fmograph.compare import real_recordings, score

    recording = real_recordings(DEFAULT_REAL, limit=67)[0][66]

    def lagged_ade() -> float:
        track = smooth(recording.detections, recording.scene, mode="online")  # type: ignore[arg-type]
        return score(track, recording, 0.0)["ade_cm"]

    with_shadow = lagged_ade()
    monkeypatch.setattr(online, "SHADOW_AFTER_DROPS", 10**9)
    without = lagged_ade()
    assert with_shadow < 0.5 * without, (with_shadow, without)


@pytest.mark.real
@WITHOUT_REAL
def test_the_frames_before_a_shadow_takes_over_are_joined_to_its_track(monkeypatch) -> None:
    """Real flight 48 filmed at 30 frames/s, depth lost as a stereo sensor loses it: its track
    took a depth read 2.3 m behind the ball at its third detection and flew off; the shadow seeded
    on the true depths it then dropped took over at frame 6, and the frames before went out as
    the misled track had them, 1–3 m off.  Held for the shadow's track with their pixels alone,
    they are joined to it (``online_stitch``) and follow its flight."""
    import fmograph.smoother.online as online
    from fmograph.real import load_real
    from fmograph.sim.noise import NoiseParams

    sensor = NoiseParams(depth_dropout="sensor")
    recording = load_real(DEFAULT_REAL, camera_fps=30.0, params=sensor).recordings[48]

    def lagged() -> tuple[float, Track]:
        track = smooth_online(recording.detections, recording.scene, lag=0.5)
        return 100.0 * ade(track, recording.truth), track

    joined, track = lagged()
    monkeypatch.setattr(online, "joined_history", lambda *args: None)
    apart, _ = lagged()
    assert joined < 10.0 and joined < 0.3 * apart, (joined, apart)
    early = track.frame < 6
    assert early.any() and np.unique(track.track_id).size == 1


def test_a_tentative_confirmed_beside_a_coasting_track_is_followed_until_it_takes_over(monkeypatch) -> None:
    """Scenario 2 seed 4 at 30 frames/s, depth lost as a stereo sensor loses it: the track loses
    the ball and coasts.  A tentative on the ball confirmed before the takeover span had run out
    was dropped as a second object, as were the ones after it, each confirming too early in turn
    (lagged ADE 85.5 cm); beside a track that missed the frame it is now followed on."""
    from fmograph.sim.noise import NoiseParams

    shot, detections, _ = simulated_case("2", 4, NoiseParams(depth_dropout="sensor"), fps=30.0)

    def lagged_ade() -> float:
        return ade(smooth_online(detections, shot.scene, lag=0.5), shot.flight.truth())

    followed = lagged_ade()
    monkeypatch.setattr(OnlineSmoother, "_track_took", lambda self, frame: self._window is not None)
    dropped = lagged_ade()
    assert followed < 0.1 and followed < 0.2 * dropped, (followed, dropped)


@pytest.mark.parametrize(("scenario", "seed"), [("1", 5), ("5", 2)])
def test_a_depthless_window_that_slides_into_the_camera_is_not_output_there(scenario: str, seed: int) -> None:
    """Depth as a stereo camera gives it for a small fast ball (none beyond ≈10 m): these shots
    start far away without depth, and the windows' ranges slid into the lens, where a shrunk
    pixel track costs the motion model nothing (the lagged ADE was 4.67 and 3.72 m, 35 and 25
    rows within 1 m of the camera).  Such states are not the ball: the track ends, they are
    counted and not output, and the rest of the shot is tracked."""
    from fmograph.sim.noise import NoiseParams

    shot, detections, _ = simulated_case(scenario, seed, NoiseParams(depth_dropout="sensor"))
    smoother = OnlineSmoother(shot.scene, 0.5)
    rows = []
    for frame, t, index in replay_frames(detections, shot.scene.camera.fps):
        rows += smoother.update(frame, t, detections.subset(index)).lagged_states
    rows += smoother.finish()
    assert smoother.implausible_states > 0
    positions = np.array([row.state[:3] for row in rows])
    assert np.min(np.linalg.norm(positions - shot.scene.translation, axis=1)) > 1.0
    track = smooth_online(detections, shot.scene, lag=0.5)
    assert len(track) == len(rows)
    assert ade(track, shot_truth(shot)) < 0.3


# --- re-acquisition after a coast ------------------------------------------------------------------


@pytest.mark.parametrize("followed", [False, True])
def test_a_lone_detection_after_a_coast_is_output_only_once_another_confirms_it(followed: bool) -> None:
    """The ball is seen for 30 frames, then not for 9 (0.15 s, longer than a track's confirmation
    window of 5 frames); one detection on its path comes back, then nothing.  Alone it may be
    clutter inside the coasting track's grown gate: the coasted states are not output.  With the
    next frame's detection after it they are, as filled rows."""
    scene = make_floor_scene()
    truth = make_parabola_truth(scene, np.array([-1.0, -0.5, 5.0]), np.array([3.0, -1.0, 1.0]), 45)
    exact = make_exact_detections(scene, truth)
    seen = np.r_[np.arange(30), [39, 40] if followed else [39]]
    track = smooth_online(exact.subset(seen), scene, lag=0.5)
    if followed:
        np.testing.assert_array_equal(track.frame, np.arange(41))
        assert set(track.status[30:39]) == {"filled"}
    else:
        np.testing.assert_array_equal(track.frame, np.arange(30))
    assert track.frame[track.status == "observed"].max() == (40 if followed else 29)
