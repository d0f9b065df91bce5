"""The filter's track management by detector confidence (fmograph.smoother.filter, batch.likely_tracks)."""

from __future__ import annotations

import numpy as np
from conftest import ball_and_distractor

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
