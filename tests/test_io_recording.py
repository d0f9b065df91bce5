"""Reading RGB-D recordings: rendered folders round trip, TUM pairing and gaps, bad input."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from fmograph.errors import InputError
from fmograph.io.recording import (
    TUM_DEPTH_SCALE,
    pair_by_time,
    read_depth_image,
    read_recording,
)
from fmograph.io.scene import scene_to_dict
from fmograph.sim.render import render_recording
from fmograph.sim.scenarios import make_scenario
from fmograph.sim.sensor import RenderSettings

WIDTH, HEIGHT = 48, 32


@pytest.fixture(scope="module")
def rendered(tmp_path_factory) -> tuple[Path, object]:
    shot = make_scenario("4", 1, resolution="vga", duration=0.15)
    out = tmp_path_factory.mktemp("render") / "rec"
    summary = render_recording(shot, out, seed=2, settings=RenderSettings(supersample=1))
    return out, (shot, summary)


def _colour(index: int) -> np.ndarray:
    image = np.zeros((HEIGHT, WIDTH, 3), np.uint8)
    image[..., 0] = 10 * index  # R
    image[..., 2] = 200  # B: tells RGB from BGR
    return image


def _write_rgb(path: Path, index: int) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), cv2.cvtColor(_colour(index), cv2.COLOR_RGB2BGR))


def _write_depth_png(path: Path, metres: float, scale: float) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    image = np.full((HEIGHT, WIDTH), round(metres * scale), np.uint16)
    image[0, 0] = 0  # one invalid pixel
    assert cv2.imwrite(str(path), image)


def test_rendered_recording_round_trips(rendered) -> None:
    folder, (shot, summary) = rendered
    recording = read_recording(folder)
    assert recording.layout == "folder"
    assert len(recording) == summary.frames == len(shot.flight.t)
    assert recording.sync.complete and recording.sync.pairs == summary.frames
    np.testing.assert_array_equal(recording.timestamps, shot.flight.t)
    assert recording.scene is not None
    assert scene_to_dict(recording.scene) == scene_to_dict(shot.scene)
    frames = list(recording.frames())
    assert [f.index for f in frames] == list(range(summary.frames))
    for frame in frames:
        assert frame.rgb.shape == (shot.scene.camera.height, shot.scene.camera.width, 3)
        assert frame.rgb.dtype == np.uint8
        raw = cv2.imread(str(folder / "depth" / f"{frame.index:06d}.png"), cv2.IMREAD_UNCHANGED)
        np.testing.assert_allclose(frame.depth[raw > 0], raw[raw > 0] * 1e-3, rtol=1e-6)
        assert np.all(np.isnan(frame.depth[raw == 0]))
    # Random access gives the frame iteration gave; the court (wood, white walls) is not blue-tinted.
    np.testing.assert_array_equal(recording.rgb.read(2), frames[2].rgb)
    floor = frames[0].rgb[-20:, frames[0].rgb.shape[1] // 2]
    assert np.all(floor[:, 0].astype(int) > floor[:, 2].astype(int))


def test_folder_gaps_are_reported_not_shifted(tmp_path: Path) -> None:
    for index in range(6):
        _write_rgb(tmp_path / "rgb" / f"frame_{index:04d}.png", index)
        if index != 3:
            (tmp_path / "depth").mkdir(exist_ok=True)
            np.save(
                tmp_path / "depth" / f"{index:06d}.npy", np.full((HEIGHT, WIDTH), 1.5 + index, np.float32)
            )
    np.save(tmp_path / "depth" / "000009.npy", np.full((HEIGHT, WIDTH), 9.0, np.float32))  # no colour frame
    (tmp_path / "timestamps.csv").write_text("frame,t\n0,0.0\n1,0.1\n2,0.2\n4,0.4\n5,0.5\n7,0.7\n")
    recording = read_recording(tmp_path)
    sync = recording.sync
    assert sync.rgb_frames == 6 and sync.depth_frames == 6 and sync.pairs == 5
    assert sync.rgb_without_depth == (3,)
    assert sync.depth_without_rgb == (5,)  # the sixth depth file, frame 9
    assert sync.frames_without_timestamp == (3,)
    assert sync.timestamps_without_frame == (7,)
    assert not sync.complete
    assert "1 rgb without depth (3)" in sync.summary()
    np.testing.assert_array_equal(recording.timestamps[[0, 4]], [0.0, 0.4])
    assert np.isnan(recording.timestamps[3])
    frames = list(recording.frames())
    assert frames[3].depth is None
    assert frames[4].depth_index == 3 and float(frames[4].depth[0, 0]) == pytest.approx(5.5)
    np.testing.assert_array_equal(frames[2].rgb, _colour(2))


def test_folder_without_timestamps_uses_scene_fps(tmp_path: Path) -> None:
    for index in range(3):
        _write_rgb(tmp_path / "rgb" / f"{index:06d}.jpg", index)
        _write_depth_png(tmp_path / "depth" / f"{index:06d}.png", 2.0, 1000)
    (tmp_path / "scene.json").write_text(
        '{"camera": {"width": 48, "height": 32, "fx": 40, "fy": 40, "fps": 25}}'
    )
    recording = read_recording(tmp_path)
    assert recording.sync.timestamp_source == "fps" and recording.sync.complete
    np.testing.assert_allclose(recording.timestamps, [0.0, 0.04, 0.08])
    depth = recording.depth.read(1)
    assert np.isnan(depth[0, 0]) and depth[5, 5] == pytest.approx(2.0)


def _tum(tmp_path: Path, rgb_times: list[float], depth_times: list[float]) -> None:
    lines = ["# color images", "# timestamp filename"]
    for index, stamp in enumerate(rgb_times):
        _write_rgb(tmp_path / "rgb" / f"{stamp:.6f}.png", index)
        lines.append(f"{stamp:.6f} rgb/{stamp:.6f}.png")
    (tmp_path / "rgb.txt").write_text("\n".join(lines) + "\n")
    lines = ["# depth maps"]
    for index, stamp in enumerate(depth_times):
        _write_depth_png(tmp_path / "depth" / f"{stamp:.6f}.png", 1.0 + 0.1 * index, TUM_DEPTH_SCALE)
        lines.append(f"{stamp:.6f} depth/{stamp:.6f}.png")
    (tmp_path / "depth.txt").write_text("\n".join(lines) + "\n")


def test_tum_pairs_by_nearest_time_and_reports_a_dropped_depth_frame(tmp_path: Path) -> None:
    base = 1305031102.0
    rgb_times = [base + k / 30 for k in range(8)]
    # Depth lags by 5 ms; frame 4's depth was dropped, frame 6's arrives 25 ms late (beyond 20 ms,
    # and farther from frame 7 than frame 7's own depth).
    depth_times = [t + 0.005 for k, t in enumerate(rgb_times) if k not in (4, 6)] + [rgb_times[6] + 0.025]
    depth_times.sort()
    _tum(tmp_path, rgb_times, depth_times)
    recording = read_recording(tmp_path)
    sync = recording.sync
    assert recording.layout == "tum"
    assert sync.rgb_frames == 8 and sync.depth_frames == 7 and sync.pairs == 6
    assert sync.rgb_without_depth == (4, 6)
    assert sync.depth_without_rgb == (5,)  # the late one
    assert sync.max_offset == pytest.approx(0.005, abs=1e-5)
    assert recording.depth_index(5) == 4  # not shifted onto the gap
    frames = list(recording.frames())
    assert frames[4].depth is None
    assert float(frames[5].depth[3, 3]) == pytest.approx(1.4, abs=1e-3)  # 5000 units per metre
    assert np.isnan(frames[5].depth[0, 0])
    np.testing.assert_array_equal(frames[7].rgb, _colour(7))
    loose = read_recording(tmp_path, tolerance=0.05)
    assert loose.sync.rgb_without_depth == (4,) and loose.sync.depth_without_rgb == ()


def test_pair_by_time_uses_each_frame_once() -> None:
    pairs = pair_by_time(np.array([0.0, 0.01, 0.02]), np.array([0.012]), tolerance=0.02)
    assert pairs.tolist() == [[1, 0]]
    assert pair_by_time(np.array([0.0]), np.array([0.5]), 0.02).shape == (0, 2)


def test_missing_folder_or_colour_frames_raise_input_error(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="not found"):
        read_recording(tmp_path / "nope")
    (tmp_path / "file.txt").write_text("x")
    with pytest.raises(InputError, match="not a folder"):
        read_recording(tmp_path / "file.txt")
    empty = tmp_path / "empty"
    (empty / "depth").mkdir(parents=True)
    with pytest.raises(InputError) as caught:
        read_recording(empty)
    assert caught.value.field == "rgb"


def test_unreadable_images_raise_input_error(tmp_path: Path) -> None:
    _write_rgb(tmp_path / "a" / "rgb" / "000000.png", 0)
    (tmp_path / "a" / "rgb" / "000001.png").write_bytes(b"not a png at all")
    recording = read_recording(tmp_path / "a")
    with pytest.raises(InputError) as caught:
        list(recording.frames())
    assert caught.value.path.endswith("000001.png") and caught.value.field == "rgb"

    (tmp_path / "b" / "rgb").mkdir(parents=True)
    (tmp_path / "b" / "rgb" / "000000.png").write_bytes(b"\x89PNG broken")
    with pytest.raises(InputError):
        read_recording(tmp_path / "b")
    (tmp_path / "c").mkdir()
    (tmp_path / "c" / "rgb.mp4").write_bytes(b"no video here")
    with pytest.raises(InputError, match="video"):
        read_recording(tmp_path / "c")

    eight_bit = tmp_path / "d.png"
    cv2.imwrite(str(eight_bit), np.zeros((4, 4), np.uint8))
    with pytest.raises(InputError, match="16-bit"):
        read_depth_image(eight_bit)
    wrong_size = tmp_path / "e"
    _write_rgb(wrong_size / "rgb" / "000000.png", 0)
    (wrong_size / "depth").mkdir()
    cv2.imwrite(str(wrong_size / "depth" / "000000.png"), np.ones((5, 5), np.uint16))
    with pytest.raises(InputError, match="48x32"):
        read_recording(wrong_size)


def test_a_frame_of_another_size_in_the_middle_names_its_file(tmp_path: Path) -> None:
    """The sizes are checked on every frame, not only the first (a 100x100 depth frame among
    48x32 ones was an internal error in the detector)."""
    for index in range(3):
        _write_rgb(tmp_path / "rec" / "rgb" / f"{index:06d}.png", index)
        _write_depth_png(tmp_path / "rec" / "depth" / f"{index:06d}.png", 3.0, 1000.0)
    cv2.imwrite(str(tmp_path / "rec" / "depth" / "000001.png"), np.ones((100, 100), np.uint16))
    with pytest.raises(InputError, match="depth is 100x100 but the colour frames are 48x32") as caught:
        list(read_recording(tmp_path / "rec").frames())
    assert caught.value.path.endswith("000001.png") and caught.value.field == "depth"
    cv2.imwrite(str(tmp_path / "rec" / "depth" / "000001.png"), np.ones((32, 48), np.uint16))
    cv2.imwrite(str(tmp_path / "rec" / "rgb" / "000002.png"), np.zeros((40, 40, 3), np.uint8))
    with pytest.raises(InputError, match="colour frame is 40x40 but the first is 48x32") as caught:
        list(read_recording(tmp_path / "rec").frames())
    assert caught.value.path.endswith("000002.png") and caught.value.field == "rgb"


@pytest.mark.parametrize(
    ("line", "field", "message"),
    [
        ("1305031102.175304", None, "got 1 field$"),
        ("1305031102.1 rgb/x.png extra", None, "got 3 fields"),
        ("abc rgb/x.png", "timestamp", "not a number"),
        ("1305031102.5 rgb/missing.png", "filename", "not found"),
        ("1305031101.0 rgb/x.png", "timestamp", "increase"),
    ],
)
def test_malformed_tum_lines_name_their_line(
    tmp_path: Path, line: str, field: str | None, message: str
) -> None:
    _write_rgb(tmp_path / "rgb" / "x.png", 0)
    (tmp_path / "rgb.txt").write_text(f"# header\n1305031102.0 rgb/x.png\n{line}\n")
    with pytest.raises(InputError, match=message) as caught:
        read_recording(tmp_path)
    assert caught.value.line == 3 and caught.value.field == field
    assert caught.value.path.endswith("rgb.txt")


def test_bad_timestamps_csv_raises_input_error_with_its_line(tmp_path: Path) -> None:
    _write_rgb(tmp_path / "rgb" / "000000.png", 0)
    (tmp_path / "timestamps.csv").write_text("frame,t\n0,0.0\n1,soon\n")
    with pytest.raises(InputError) as caught:
        read_recording(tmp_path)
    assert caught.value.line == 3 and caught.value.field == "t"


def test_depth_files_mark_no_data_as_missing(tmp_path: Path) -> None:
    """0 and the largest 16-bit count in a PNG, NaN, ±inf and ≤ 0 in a .npy are no data (a ZED's
    float depth writes +inf where the scene is too far; 65535 mm would put the ball 65 m away)."""
    png = tmp_path / "d.png"
    cv2.imwrite(str(png), np.array([[0, 1500, 65535, 65534]], np.uint16))
    np.testing.assert_allclose(read_depth_image(png), [[np.nan, 1.5, np.nan, 65.534]], rtol=1e-6)
    npy = tmp_path / "d.npy"
    np.save(npy, np.array([[np.nan, np.inf, -np.inf, 0.0, -1.0, 2.5]]))
    np.testing.assert_allclose(read_depth_image(npy), [[np.nan] * 5 + [2.5]])


def test_depth_at_a_lower_resolution_is_resized_to_the_colour_frames(tmp_path: Path) -> None:
    """A camera that computes depth at half resolution: the same aspect ratio is resized (nearest,
    reported); another aspect ratio, or one frame of a third size, is an error naming its file."""
    (tmp_path / "rec" / "depth").mkdir(parents=True)
    for index in range(2):
        _write_rgb(tmp_path / "rec" / "rgb" / f"{index:06d}.png", index)
        half = np.full((HEIGHT // 2, WIDTH // 2), 3000 + index, np.uint16)
        half[0, 0] = 0  # no data stays no data
        cv2.imwrite(str(tmp_path / "rec" / "depth" / f"{index:06d}.png"), half)
    recording = read_recording(tmp_path / "rec")
    depth = [frame.depth for frame in recording.frames()]
    assert depth[1].shape == (HEIGHT, WIDTH) and np.all(depth[1][2:, 2:] == pytest.approx(3.001))
    assert np.isnan(depth[0][:2, :2]).all() and not np.isnan(depth[0][2:, 2:]).any()
    assert f"depth stored at {WIDTH // 2}x{HEIGHT // 2}, resized" in recording.sync.summary()
    cv2.imwrite(str(tmp_path / "rec" / "depth" / "000001.png"), np.ones((8, 8), np.uint16))
    stored = f"{WIDTH // 2}x{HEIGHT // 2}"
    with pytest.raises(InputError, match=f"depth is 8x8 but the first depth frame is {stored}"):
        list(read_recording(tmp_path / "rec").frames())


def test_timestamps_in_nanoseconds_are_named(tmp_path: Path) -> None:
    for index in range(3):
        _write_rgb(tmp_path / "rec" / "rgb" / f"{index:06d}.png", index)
    (tmp_path / "rec" / "timestamps.csv").write_text("frame,t\n0,0\n1,16666667\n2,33333333\n")
    (tmp_path / "rec" / "scene.json").write_text(json.dumps(scene_to_dict(make_scenario("1", 0).scene)))
    with pytest.raises(InputError, match="t must be seconds") as caught:
        read_recording(tmp_path / "rec")
    assert caught.value.path.endswith("timestamps.csv") and caught.value.field == "t"
