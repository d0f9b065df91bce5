"""Classical detector: background difference, streak-aware centre, depth, filters, reports."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from synthetic_rgbd import ball_before_player_clip, ball_clip, small_scene, textured_background

from fmograph.camera import surface_depth
from fmograph.depth import sample_depth
from fmograph.detect.base import Frame, as_frame
from fmograph.detect.classical import (
    ClassicalDetector,
    ClassicalOptions,
    _median_network,
    _search_boxes,
    _strongest_blobs,
    _three_frame_difference,
    temporal_median,
)
from fmograph.model import Detections


def frames_of(clip, with_depth: bool = True) -> list[tuple]:
    return [
        (i, i / 60.0, rgb, depth if with_depth else None)
        for i, (rgb, depth) in enumerate(zip(clip.frames, clip.depths, strict=True))
    ]


def score(detections: Detections, clip, min_conf: float = 0.3) -> tuple[float, float, float]:
    """Recall, precision (rows with conf ≥ min_conf, matched within max(3 px, r)) and mean error."""
    cam = clip.scene.camera
    inside = (clip.u >= 0) & (clip.u < cam.width) & (clip.v >= 0) & (clip.v < cam.height)
    rows = detections.subset(detections.conf >= min_conf)
    found, errors = 0, []
    for i in np.flatnonzero(inside):
        near = np.flatnonzero(rows.frame == i)
        if near.size == 0:
            continue
        distance = np.hypot(rows.u[near] - clip.u[i], rows.v[near] - clip.v[i])
        if distance.min() <= max(3.0, clip.radius_px[i]):
            found += 1
            errors.append(distance.min())
    true_rows = sum(
        int(np.any(np.hypot(rows.u[rows.frame == i] - clip.u[i], rows.v[rows.frame == i] - clip.v[i]) <= 3.0))
        for i in np.flatnonzero(inside)
    )
    recall = found / max(int(inside.sum()), 1)
    precision = true_rows / max(len(rows), 1)
    return recall, precision, float(np.mean(errors)) if errors else np.inf


@pytest.mark.parametrize("colour", [(30.0, 60.0, 230.0), (15.0, 15.0, 15.0), (250.0, 250.0, 250.0)])
def test_blurred_disc_found_in_every_frame(colour) -> None:
    clip = ball_clip(30, seed=2, colour=colour)
    detector = ClassicalDetector()
    detections = detector.detect(frames_of(clip), scene=clip.scene)
    recall, precision, error = score(detections, clip)
    assert recall >= 0.95 and precision >= 0.95
    assert error < 0.7
    report = detector.last_report
    assert report.frames == 30 and report.candidates == len(detections)
    assert report.depth_sigma.shape == (len(detections),)


def test_streak_centre_is_the_midpoint() -> None:
    # 30 px per frame over 80 % of the frame: a 24 px streak; its centre is the mid-exposure position.
    clip = ball_clip(18, seed=4, colour=(30.0, 60.0, 230.0), speed_px=30.0, blur_fraction=0.8)
    detections = ClassicalDetector().detect(frames_of(clip), scene=clip.scene)
    recall, precision, error = score(detections, clip)
    assert recall >= 0.9 and precision >= 0.9
    assert error < 1.0
    # Streak boxes are long along the motion.
    assert np.median(detections.w) > 2.5 * np.median(detections.h)


def test_depth_is_the_ball_surface_not_the_wall() -> None:
    clip = ball_clip(30, seed=5, ball_depth=4.0, wall_depth=8.0)
    detector = ClassicalDetector()
    detections = detector.detect(frames_of(clip), scene=clip.scene)
    best = detections.subset(detections.conf >= 0.3)
    assert np.mean(best.has_depth) > 0.9
    truth = np.interp(best.frame, np.arange(30), clip.ball_depth) - clip.scene.ball.radius
    assert np.nanmedian(np.abs(best.depth - truth)) < 0.02
    assert np.nanmax(best.depth) < 6.0  # never the wall at 8 m
    assert 0.0 < detector.last_report.depth_seconds < detector.last_report.seconds
    sigma = detector.last_report.depth_sigma[detections.conf >= 0.3]
    assert np.all(np.isfinite(sigma[best.has_depth])) and np.all(sigma[best.has_depth] > 0)


def test_without_depth_or_scene_still_detects() -> None:
    clip = ball_clip(25, seed=6)
    detections = ClassicalDetector().detect(frames_of(clip, with_depth=False))
    recall, precision, _ = score(detections, clip)
    assert recall >= 0.9 and precision >= 0.9
    assert not np.any(detections.has_depth)


def test_static_scene_gives_no_confident_detections() -> None:
    scene = small_scene()
    rng = np.random.default_rng(9)
    background = textured_background(scene.camera.height, scene.camera.width, rng).astype(float)
    frames = [
        (i, i / 60.0, np.clip(background + rng.normal(0, 3.0, background.shape), 0, 255).astype(np.uint8))
        for i in range(30)
    ]
    detections = ClassicalDetector().detect(frames, scene=scene)
    assert np.count_nonzero(detections.conf >= 0.3) <= 1


def test_flickering_spot_is_penalised_as_static() -> None:
    clip = ball_clip(40, seed=7)
    frames = frames_of(clip)
    for i in range(0, 40, 2):  # a ball-sized spot that blinks at one place (a lamp, a codec artefact)
        frames[i][2][300:305, 500:505] = (30, 60, 230)
    detector = ClassicalDetector()
    detections = detector.detect(frames, scene=clip.scene)
    at_spot = (np.abs(detections.u - 502.5) < 4) & (np.abs(detections.v - 302.5) < 4)
    assert np.count_nonzero(at_spot & (detections.conf >= 0.3)) == 0
    assert detector.last_report.rejected.get("static", 0) > 0 or np.all(detections.conf[at_spot] < 0.3)
    recall, _, _ = score(detections, clip)
    assert recall >= 0.9


def test_short_clip_and_frame_types() -> None:
    clip = ball_clip(5, seed=8, speed_px=25.0)
    frames = [Frame(i, i / 60.0, clip.frames[i], clip.depths[i]) for i in range(5)]
    detections = ClassicalDetector().detect(frames, scene=clip.scene)
    assert set(detections.frame.tolist()) >= {1, 2, 3}
    assert as_frame((3, 0.05, clip.frames[0])).depth is None


def test_bad_frames_raise() -> None:
    clip = ball_clip(3, seed=1)
    with pytest.raises(ValueError, match="increase"):
        ClassicalDetector().detect([(1, 0.0, clip.frames[0]), (1, 0.1, clip.frames[1])])
    with pytest.raises(ValueError, match="uint8"):
        ClassicalDetector().detect([(0, 0.0, clip.frames[0].astype(float))])
    with pytest.raises(ValueError, match="depth"):
        ClassicalDetector().detect([(0, 0.0, clip.frames[0], np.ones((3, 3)))])


def test_empty_input_gives_empty_detections() -> None:
    detector = ClassicalDetector()
    assert len(detector.detect([])) == 0
    assert detector.last_report.frames == 0


@pytest.mark.parametrize("count", [1, 3, 5, 7, 9, 11, 13, 21])
def test_temporal_median_matches_numpy(count: int) -> None:
    rng = np.random.default_rng(count)
    for _ in range(5):
        images = [rng.integers(0, 256, (7, 9, 3), dtype=np.uint8) for _ in range(count)]
        expected = np.median(np.stack(images), axis=0).astype(np.uint8)
        assert np.array_equal(temporal_median(images), expected)
    with pytest.raises(ValueError, match="odd"):
        temporal_median([images[0], images[0]])


def test_median_network_is_pruned() -> None:
    # The pruned network does fewer image operations than the full transposition sort.
    operations = sum(int(low) + int(high) for _, low, high in _median_network(11))
    assert operations < 0.8 * 11 * 10


def test_search_boxes_match_connected_components() -> None:
    rng = np.random.default_rng(3)
    mask = cv2.dilate((rng.random((90, 120)) > 0.995).astype(np.uint8), np.ones((3, 3), np.uint8))
    mask[10:14, 50:70] = 1  # one elongated blob
    count, _, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)
    expected = sorted(map(tuple, stats[1:count, :4].tolist()))
    boxes = _search_boxes(mask)
    assert sorted(map(tuple, boxes[:, :4].tolist())) == expected
    assert np.all(boxes[:, 4] >= 1)


def test_noise_specks_do_not_join_a_tiny_ball() -> None:
    # A 2×2 ball well above the threshold, and one noise pixel just over the low
    # hysteresis threshold (10 here) a pixel's gap below it: closing joins them, but the
    # speck has no core of its own and must not widen the ball.
    difference = np.full((12, 12), 2.0, np.float32)
    difference[5:7, 5:7] = 40.0
    difference[8, 6] = 11.0
    high = np.full_like(difference, 12.0)
    blobs = _strongest_blobs(difference, high, 3)
    assert len(blobs) == 1
    rows, cols = blobs[0]
    assert sorted(zip(rows.tolist(), cols.tolist(), strict=True)) == [(5, 5), (5, 6), (6, 5), (6, 6)]
    # A second piece with its own core (a streak crossing the ball's own colour) does rejoin.
    difference[8, 6] = 30.0
    rows, cols = _strongest_blobs(difference, high, 3)[0]
    assert (8, 6) in set(zip(rows.tolist(), cols.tolist(), strict=True))


def test_depth_sampled_on_a_crop_equals_the_whole_image() -> None:
    clip = ball_clip(8, seed=5, ball_depth=4.0, wall_depth=8.0)
    detector = ClassicalDetector()
    for depth in clip.depths:
        detector._depth_background.push(depth)
    depth_image = clip.depths[-1]
    u, v, w, h = float(clip.u[-1]), float(clip.v[-1]), 9.0, 7.0
    expected = sample_depth(
        depth_image, u, v, w, h, clip.scene, "cluster", radius_px=3.0, background=detector._depth_background
    )
    got = detector._sample_depth_near(depth_image, u, v, w, h, clip.scene, 3.0)
    assert np.isfinite(got[0])
    assert got == pytest.approx((float(expected[0][0]), float(expected[1][0])), rel=1e-12)
    height, width = depth_image.shape
    edge = detector._sample_depth_near(depth_image, width - 1.0, height - 1.0, 9.0, 7.0, clip.scene, 3.0)
    full = sample_depth(depth_image, width - 1.0, height - 1.0, 9.0, 7.0, clip.scene, "cluster",
                        radius_px=3.0, background=detector._depth_background)  # fmt: skip
    assert np.array_equal(np.isnan(edge), np.isnan([full[0][0], full[1][0]]))


def test_rendered_court_recording(tmp_path) -> None:
    """On the simulator's rendered frames (mp4-compressed video, noisy depth) at VGA."""
    from fmograph.io.recording import read_recording
    from fmograph.metrics import precision_recall_f1
    from fmograph.sim.render import render_recording
    from fmograph.sim.scenarios import make_scenario

    shot = make_scenario("4", 0, fps=60.0, resolution="vga", duration=1.0)
    render_recording(shot, tmp_path / "rec", seed=0)
    recording = read_recording(tmp_path / "rec")
    detections = ClassicalDetector().detect(recording.frames(), scene=recording.scene)
    labels = [
        (tmp_path / "rec" / "labels" / f"{i:06d}.txt").read_text().split() for i in range(len(recording))
    ]
    cam = recording.scene.camera
    truth_frame = np.array([i for i, label in enumerate(labels) if label])
    truth_uv = np.array([[float(lab[1]) * cam.width, float(lab[2]) * cam.height] for lab in labels if lab])
    confident = detections.subset(detections.conf >= 0.3)
    metrics = precision_recall_f1(
        confident.frame, np.column_stack([confident.u, confident.v]), truth_frame, truth_uv, 5.0
    )
    assert metrics["recall"] >= 0.85 and metrics["precision"] >= 0.9, metrics
    with_depth = confident.subset(confident.has_depth)
    centre = surface_depth(recording.scene, shot.flight.position[with_depth.frame])
    assert np.median(np.abs(with_depth.depth - centre)) < 0.15


def test_options_scale_and_penalties_can_be_turned_off() -> None:
    clip = ball_clip(20, seed=3)
    options = ClassicalOptions(search_scale=2, static_penalty=0.0, colour_weight=0.0)
    detections = ClassicalDetector(options).detect(frames_of(clip), scene=clip.scene)
    recall, _, error = score(detections, clip)
    assert recall >= 0.9 and error < 1.0


def test_three_frame_difference_keeps_the_ball_and_drops_a_moving_edge() -> None:
    """A player's edge sweeping right matches the frame after it; a ball new to its place matches nothing."""
    height, width = 40, 60
    wall, shirt = (200, 200, 200), (60, 40, 160)

    def player_at(edge: int) -> np.ndarray:
        image = np.full((height, width, 3), wall, np.uint8)
        image[:, :edge] = shirt
        return image

    before, now, after = player_at(20), player_at(24), player_at(28)
    now[10:13, 10:13] = (30, 30, 220)  # the ball, on the player
    median_background = player_at(10)  # part player, part wall: a player keeps crossing here
    difference = cv2.absdiff(now, median_background).max(axis=2)
    unreliable = np.ones((height, width), bool)
    unreliable[:, 50:] = False
    three_frame = _three_frame_difference(
        now, difference, [before, after], unreliable, np.s_[0:height, 0:50]
    )  # fmt: skip
    placed = three_frame.placed((height, width))
    assert placed[11, 11] == 60  # the ball differs from all three, least from the shirt (220 − 160)
    assert placed[:, 20:24].max() == 0  # the edge's sweep matches the frame after
    assert difference[:, 10:24].min() > 100  # while the median background sees the player there
    assert placed[:, 50:].max() == 0  # reliable pixels are left to the median background


def test_ball_in_front_of_a_moving_player_is_found() -> None:
    """Near a swaying player's edge the ball merges into the player's change; the three-frame search
    finds it."""
    clip = ball_before_player_clip(seed=1)
    on_player = range(2, 41)  # frames with both neighbours, the ball over the player

    def recall_on_player(options: ClassicalOptions) -> tuple[float, float]:
        detections = ClassicalDetector(options).detect(frames_of(clip, with_depth=False), scene=clip.scene)
        confident = detections.subset(detections.conf >= 0.3)
        hits = sum(
            bool(np.any(np.hypot(confident.u[confident.frame == i] - clip.u[i],
                                 confident.v[confident.frame == i] - clip.v[i]) <= 3.0))
            for i in on_player
        )  # fmt: skip
        return hits / len(on_player), score(detections, clip)[1]

    recall, precision = recall_on_player(ClassicalOptions())
    recall_without, precision_without = recall_on_player(ClassicalOptions(three_frame_blobs=0))
    assert recall >= 0.7 and recall >= recall_without + 0.12, (recall, recall_without)
    assert precision >= precision_without - 0.05, (precision, precision_without)
