"""``track_recording``: decoding ahead on threads gives the same frames and tracks, stage times, errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fmograph.errors import InputError
from fmograph.io.recording import read_recording
from fmograph.pipeline import prefetched_frames, track_recording


@pytest.fixture(scope="module")
def recording_folder(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from fmograph.sim.render import render_recording
    from fmograph.sim.scenarios import make_scenario

    folder = tmp_path_factory.mktemp("pipeline") / "rec"
    render_recording(make_scenario("4", 0, fps=60.0, resolution="vga", duration=0.5), folder, seed=0)
    return folder


def test_prefetched_frames_are_the_recordings_frames(recording_folder: Path) -> None:
    recording = read_recording(recording_folder)
    expected = list(recording.frames())
    for ahead, workers in ((1, 1), (4, 2), (100, 3)):
        got = list(prefetched_frames(recording, ahead=ahead, depth_workers=workers))
        assert [f.index for f in got] == [f.index for f in expected]
        for mine, theirs in zip(got, expected, strict=True):
            assert mine.t == theirs.t and mine.depth_index == theirs.depth_index
            assert np.array_equal(mine.rgb, theirs.rgb)
            assert np.array_equal(mine.depth, theirs.depth, equal_nan=True)


def test_stopping_early_closes_the_decoders(recording_folder: Path) -> None:
    frames = prefetched_frames(read_recording(recording_folder), ahead=3)
    assert next(frames).index == 0
    frames.close()  # must not hang on the threads still decoding ahead
    with pytest.raises(StopIteration):
        next(frames)


def test_track_with_and_without_decoding_ahead_agree(recording_folder: Path, tmp_path: Path) -> None:
    (tmp_path / "a").mkdir()
    ahead = track_recording(recording_folder, out=tmp_path / "a" / "track.csv")
    inline = track_recording(recording_folder, decode_ahead=0)
    assert ahead.frames == inline.frames == len(read_recording(recording_folder))
    assert np.array_equal(ahead.detections.u, inline.detections.u)
    assert np.array_equal(ahead.detections.depth, inline.detections.depth, equal_nan=True)
    assert np.allclose(ahead.track.position, inline.track.position, equal_nan=True)
    assert (tmp_path / "a" / "track.csv").is_file() and (tmp_path / "a" / "detections.csv").is_file()
    seconds = ahead.seconds
    assert set(seconds) == {"read", "detect", "depth", "smooth", "write", "total"}
    assert all(value >= 0.0 for value in seconds.values())
    assert 0.0 < seconds["depth"] <= seconds["detect"]
    parts = seconds["read"] + seconds["detect"] + seconds["smooth"] + seconds["write"]
    assert parts == pytest.approx(seconds["total"], rel=1e-6)


def test_a_broken_depth_image_is_an_input_error(recording_folder: Path, tmp_path: Path) -> None:
    import shutil

    broken = tmp_path / "broken"
    shutil.copytree(recording_folder, broken)
    (broken / "depth" / "000005.png").write_bytes(b"not a png")
    recording = read_recording(broken)
    frames = prefetched_frames(recording, ahead=4)
    indices = []
    with pytest.raises(InputError, match="depth"):
        for frame in frames:
            indices.append(frame.index)
    assert indices == [0, 1, 2, 3, 4]  # the frames before the broken one still arrive
    with pytest.raises(InputError, match="depth"):
        track_recording(broken)


def test_detections_in_frames_without_a_timestamp_are_dropped_and_counted(
    recording_folder: Path, tmp_path: Path
) -> None:
    """A timestamps.csv that stops early: the untimed frames' detections cannot be placed in
    time (they sent the smoother a negative dt, an internal error); they are counted instead."""
    import shutil

    partial = tmp_path / "partial"
    shutil.copytree(recording_folder, partial)
    lines = (partial / "timestamps.csv").read_text().splitlines()
    (partial / "timestamps.csv").write_text("\n".join(lines[:16]) + "\n")  # frames 0–14
    result = track_recording(partial)
    whole = track_recording(recording_folder)
    assert np.all(result.detections.frame <= 14) and np.isfinite(result.detections.t).all()
    dropped = int(np.count_nonzero(whole.detections.frame > 14))
    assert dropped > 0 and result.skipped["no_timestamp"] == dropped
    assert "frames without timestamp" in result.sync_summary
    assert len(result.track) > 0 and np.all(result.track.frame[result.track.status != "forecast"] <= 14)


def test_a_scene_for_another_resolution_is_bad_input(recording_folder: Path) -> None:
    """Intrinsics calibrated at another resolution placed every ray wrong without a word."""
    from dataclasses import replace

    scene = read_recording(recording_folder).scene
    assert scene is not None
    camera = scene.camera
    other = replace(scene, camera=replace(camera, width=2 * camera.width, height=2 * camera.height))
    expected = f"camera is {2 * camera.width}x{2 * camera.height} but the colour frames are {camera.width}x"
    with pytest.raises(InputError, match=expected):
        track_recording(recording_folder, scene=other)


def test_a_configured_detector_is_used_as_given(recording_folder: Path) -> None:
    from fmograph.detect.learned import LearnedDetector
    from fmograph.pipeline import make_detector

    one_pass = make_detector("learned", flip_average=False)
    assert isinstance(one_pass, LearnedDetector) and not one_pass.options.flip_average
    assert make_detector("learned").options.flip_average
    by_name = track_recording(recording_folder, detector="learned")
    given = track_recording(recording_folder, detector=make_detector("learned"))
    plain = track_recording(recording_folder, detector=one_pass)
    assert np.array_equal(by_name.detections.u, given.detections.u)
    assert np.array_equal(by_name.detections.conf, given.detections.conf)
    # one network pass per frame scores the ball differently from the mirror average
    assert not np.array_equal(by_name.detections.conf, plain.detections.conf)


def test_track_cli_runs_the_learned_network_once_on_request(recording_folder: Path, tmp_path: Path) -> None:
    from fmograph.cli import main
    from fmograph.io.detections import read_detections
    from fmograph.pipeline import make_detector

    out = tmp_path / "track.csv"
    command = ["track", str(recording_folder), "--out", str(out), "--detector", "learned", "--no-progress"]
    assert main([*command, "--no-flip-average"]) == 0
    written = read_detections(tmp_path / "detections.csv")
    expected = track_recording(recording_folder, detector=make_detector("learned", flip_average=False))
    assert np.allclose(written.conf, expected.detections.conf, atol=1e-6)
