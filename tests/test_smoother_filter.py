"""The filter's track management by detector confidence (fmograph.smoother.filter, batch.likely_tracks)."""

from __future__ import annotations

import numpy as np
from conftest import ball_and_distractor, distractor_at_the_start

from fmograph.model import Detections
from fmograph.smoother.batch import likely_tracks, scene_surfaces
from fmograph.smoother.filter import FilteredSegment, run_filter
from fmograph.smoother.options import SmootherOptions
from fmograph.smoother.setup import ballistic_model, pinhole_rig, prepare_measurements


def _segments(detections: Detections, scene: object) -> list[FilteredSegment]:
    options = SmootherOptions()
    meas = prepare_measurements(detections, scene, options)  # type: ignore[arg-type]
    model, surfaces, rig = ballistic_model(scene, options), scene_surfaces(scene), pinhole_rig(scene)  # type: ignore[arg-type]
    return run_filter(meas, model, rig, surfaces, options, scene.camera.fps)  # type: ignore[attr-defined]


def _ball_frames_before(segments: list[FilteredSegment], is_ball: np.ndarray, frame: int) -> int:
    """Frames before ``frame`` in which some track took the ball's detection."""
    taken = 0
    for segment in segments:
        rows = segment.association >= 0
        taken += int(np.sum(is_ball[segment.association[rows]] & (segment.frame[rows] < frame)))
    return taken


def test_a_believed_ball_takes_over_from_a_distractor_track() -> None:
    detections, scene, is_ball = ball_and_distractor(ball_conf=0.9, distractor_conf=0.1)
    segments = _segments(detections, scene)
    # While the distractor is still seen (to frame 70), the ball is followed from shortly after
    # it appears at frame 30.
    assert _ball_frames_before(segments, is_ball, 70) >= 30


def test_equal_confidences_leave_a_healthy_track_alone() -> None:
    detections, scene, is_ball = ball_and_distractor(ball_conf=1.0, distractor_conf=1.0)
    segments = _segments(detections, scene)
    assert _ball_frames_before(segments, is_ball, 70) <= 5


def test_likely_tracks_drops_the_tracks_the_detector_does_not_believe() -> None:
    detections, scene, is_ball = ball_and_distractor(ball_conf=0.9, distractor_conf=0.1)
    options = SmootherOptions()
    meas = prepare_measurements(detections, scene, options)  # type: ignore[arg-type]
    segments = _segments(detections, scene)
    kept = likely_tracks(segments, meas.conf)
    assert 0 < len(kept) < len(segments)
    for segment in kept:
        rows = segment.association[segment.association >= 0]
        assert np.mean(is_ball[rows]) > 0.9
    even = np.ones_like(meas.conf)
    assert len(likely_tracks(segments, even)) == len(segments)


# --- seeds next to the plane behind the ball --------------------------------------------------


def _one_detection_at(scene: object, depth: float) -> tuple[object, float]:
    """Measurements of one detection low in the image (the floor a few metres away) with the
    given depth, and the z-depth of the plane behind that pixel."""
    from fmograph.camera import background_depth

    cam = scene.camera  # type: ignore[attr-defined]
    u, v = np.array([cam.cx]), np.array([cam.height - 40.0])
    detections = Detections.from_arrays(
        np.array([0]), u, v, fps=cam.fps, w=np.array([8.0]), h=np.array([8.0]), depth=np.array([depth]),
    )  # fmt: skip
    behind = float(background_depth(scene, u, v)[0])  # type: ignore[arg-type]
    return prepare_measurements(detections, scene, SmootherOptions()), behind  # type: ignore[arg-type]


def test_a_seed_depth_at_the_plane_behind_is_weighed_as_a_possible_bleed() -> None:
    from fmograph.sim.scenarios import make_scenario
    from fmograph.smoother.filter import seed_depth

    scene = make_scenario("1", 0).scene
    rig, surfaces = pinhole_rig(scene), scene_surfaces(scene)
    _, behind = _one_detection_at(scene, 1.0)
    assert 2.0 < behind < 8.0
    at_wall, _ = _one_detection_at(scene, behind)
    in_front, _ = _one_detection_at(scene, behind / 2.0)
    depth_sigma = float(at_wall.depth_sigma[0])  # type: ignore[attr-defined]

    bled = seed_depth(rig, surfaces, at_wall, 0, bleed_rate=0.05)
    assert not bled.measured and bled.sigma > 5.0 * depth_sigma and bled.z < behind - depth_sigma
    clear = seed_depth(rig, surfaces, in_front, 0, bleed_rate=0.05)
    assert clear.measured and abs(clear.sigma - float(in_front.depth_sigma[0])) < 1e-6  # type: ignore[attr-defined]
    assert abs(clear.z - behind / 2.0) < 0.1  # the surface depth plus the ball's radius
    trusted = seed_depth(rig, surfaces, at_wall, 0, bleed_rate=0.0)
    assert trusted.measured and trusted.sigma == depth_sigma and trusted.z > behind


def test_a_track_starts_on_the_ball_not_on_a_distractor_seeded_beside_it() -> None:
    # Seeded first, the distractor's hypothesis would take the ball's next detections from the
    # ball's own (both broad, one frame old): the frame's candidates go to the one the detector
    # believes.
    _, _, detections, is_ball = distractor_at_the_start()
    segments = _segments(detections, distractor_at_the_start()[0])
    first = segments[0]
    assert first.frame[0] == 0 and bool(is_ball[first.association[0]])
    assert np.all(is_ball[first.association[first.association >= 0]])
