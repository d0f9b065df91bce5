"""The filter's track management by detector confidence (fmograph.smoother.filter, batch.likely_tracks)."""

from __future__ import annotations

import numpy as np
from conftest import make_exact_detections, simulated_case

from fmograph.model import Detections
from fmograph.smoother.batch import likely_tracks, scene_surfaces
from fmograph.smoother.filter import FilteredSegment, run_filter
from fmograph.smoother.options import SmootherOptions
from fmograph.smoother.setup import ballistic_model, pinhole_rig, prepare_measurements


def _ball_and_distractor(ball_conf: float, distractor_conf: float) -> tuple[Detections, object, np.ndarray]:
    """A ball seen from frame 30 on, and a second ball-like flight (another shot's) seen all along."""
    shot, _, _ = simulated_case("1", 0)
    other, _, _ = simulated_case("1", 1)
    scene = shot.scene
    ball = make_exact_detections(scene, shot.flight.truth(visible=shot.in_view))
    ball = ball.subset(ball.frame >= 30)
    distractor = make_exact_detections(scene, other.flight.truth(visible=other.in_view))
    distractor = distractor.subset(distractor.frame <= 70)
    frame = np.concatenate([ball.frame, distractor.frame])
    order = np.argsort(frame, kind="stable")

    def joined(name: str) -> np.ndarray:
        return np.concatenate([getattr(ball, name), getattr(distractor, name)])[order]

    conf = np.concatenate([np.full(len(ball), ball_conf), np.full(len(distractor), distractor_conf)])[order]
    is_ball = np.concatenate([np.ones(len(ball), bool), np.zeros(len(distractor), bool)])[order]
    detections = Detections.from_arrays(
        frame[order], joined("u"), joined("v"), fps=scene.camera.fps, t=joined("t"), w=joined("w"),
        h=joined("h"), conf=conf, depth=joined("depth"),
    )
    return detections, scene, is_ball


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
    detections, scene, is_ball = _ball_and_distractor(ball_conf=0.9, distractor_conf=0.1)
    segments = _segments(detections, scene)
    # While the distractor is still seen (to frame 70), the ball is followed from shortly after
    # it appears at frame 30.
    assert _ball_frames_before(segments, is_ball, 70) >= 30


def test_equal_confidences_leave_a_healthy_track_alone() -> None:
    detections, scene, is_ball = _ball_and_distractor(ball_conf=1.0, distractor_conf=1.0)
    segments = _segments(detections, scene)
    assert _ball_frames_before(segments, is_ball, 70) <= 5


def test_likely_tracks_drops_the_tracks_the_detector_does_not_believe() -> None:
    detections, scene, is_ball = _ball_and_distractor(ball_conf=0.9, distractor_conf=0.1)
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
