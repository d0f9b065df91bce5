"""Read RGB-D recordings: colour and depth frames (lazily), timestamps, scene, and how they pair.

Two layouts:

(a) a folder (what :func:`fmograph.sim.render.render_recording` writes)::

        rgb.mp4  or  rgb/*.png|jpg        colour frames
        depth/*.png  or  depth/*.npy      uint16 millimetres (0 and 65535 invalid)  or
                                          float metres (NaN, ±inf and ≤ 0 invalid)
        timestamps.csv                    frame,t (optional; else t = frame / fps)
        scene.json                        optional (fmograph.io.scene)

    Image files are numbered by the last run of digits in their names (``000012.png`` is
    frame 12); the video's frames are 0, 1, 2, …  RGB and depth pair by frame number.  Depth
    stored at another resolution with the colour frames' aspect ratio is resized to theirs
    (nearest neighbour; ``SyncReport.depth_resized_from``).

(b) TUM RGB-D: ``rgb.txt`` and ``depth.txt`` with ``timestamp filename`` lines (``#``
    comments), depth PNGs scaled 5000 per metre; RGB and depth pair by nearest timestamp
    within a tolerance (default 20 ms), each frame used at most once.

Frames that do not pair, and timestamps without frames, are listed in the :class:`SyncReport`;
nothing is shifted to fill a gap.  Frames are decoded only when iterated or read, so a long
video never sits in memory.  Colour frames are RGB uint8; depth frames float32 metres, NaN
where invalid.  Bad input raises :class:`fmograph.errors.InputError`.
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Protocol

import cv2
import numpy as np

from fmograph.errors import InputError
from fmograph.io.csvtable import read_csv_table
from fmograph.io.scene import read_scene
from fmograph.model import Scene, time_unit_problem

DEFAULT_TOLERANCE = 0.020  # seconds between a TUM RGB and depth timestamp that still pair
TUM_DEPTH_SCALE = 5000.0  # TUM depth PNG units per metre
MILLIMETRE = 0.001
RGB_SUFFIXES = (".png", ".jpg", ".jpeg")
Layout = Literal["folder", "tum"]
DepthEncoding = Literal["png", "npy"]


class FrameSource(Protocol):
    """Frames that are decoded on demand."""

    def __len__(self) -> int: ...

    def __iter__(self) -> Iterator[np.ndarray]: ...

    def read(self, index: int) -> np.ndarray: ...


def _bgr_to_rgb(image: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


@dataclass(frozen=True)
class VideoFrames:
    """The frames of a video file; each iteration decodes from the start."""

    path: str
    count: int
    width: int
    height: int
    fps: float

    @staticmethod
    def open(path: str | os.PathLike[str]) -> VideoFrames:
        capture = cv2.VideoCapture(os.fspath(path))
        try:
            if not capture.isOpened():
                raise InputError(path, None, "rgb", "cannot open the video (not a video, or no decoder)")
            count = int(capture.get(cv2.CAP_PROP_FRAME_COUNT))
            ok, first = capture.read()
            if not ok or first is None:
                raise InputError(path, None, "rgb", "the video has no decodable frame")
            fps = float(capture.get(cv2.CAP_PROP_FPS))
            if count <= 0:
                # The container does not say: count by stepping through (grab decodes no image).
                count = 1
                while capture.grab():
                    count += 1
            return VideoFrames(os.fspath(path), count, first.shape[1], first.shape[0], fps)
        finally:
            capture.release()

    def __len__(self) -> int:
        return self.count

    def __iter__(self) -> Iterator[np.ndarray]:
        capture = cv2.VideoCapture(self.path)
        try:
            for index in range(self.count):
                ok, image = capture.read()
                if not ok or image is None:
                    raise InputError(self.path, None, "rgb", f"video ends at frame {index} of {self.count}")
                yield _bgr_to_rgb(image)
        finally:
            capture.release()

    def read(self, index: int) -> np.ndarray:
        if not 0 <= index < self.count:
            raise IndexError(index)
        capture = cv2.VideoCapture(self.path)
        try:
            capture.set(cv2.CAP_PROP_POS_FRAMES, index)
            ok, image = capture.read()
        finally:
            capture.release()
        if not ok or image is None:
            raise InputError(self.path, None, "rgb", f"cannot decode frame {index}")
        return _bgr_to_rgb(image)


def read_rgb_image(path: str | os.PathLike[str]) -> np.ndarray:
    """A colour image file as RGB uint8 (H, W, 3); unreadable → InputError."""
    image = cv2.imread(os.fspath(path), cv2.IMREAD_COLOR)
    if image is None:
        raise InputError(path, None, "rgb", "cannot read the image (missing, corrupt or not an image)")
    return _bgr_to_rgb(image)


def read_depth_image(path: str | os.PathLike[str], metres_per_unit: float = MILLIMETRE) -> np.ndarray:
    """A depth file as float32 metres, NaN invalid.

    ``.png``: 16-bit single channel, ``metres_per_unit`` per count, 0 and 65535 (the largest
    count, where sensors and exporters saturate or mark "no data") = invalid;
    ``.npy``: a 2-D float array in metres, NaN, ±inf (a ZED's too near / too far) or ≤ 0 = invalid.
    """
    name = os.fspath(path)
    if name.lower().endswith(".npy"):
        try:
            array = np.load(name, allow_pickle=False)
        except (OSError, ValueError) as error:
            raise InputError(path, None, "depth", f"cannot read the .npy file ({error})") from None
        if array.ndim != 2 or not np.issubdtype(array.dtype, np.floating):
            raise InputError(
                path, None, "depth", f"expected a 2-D float array of metres, got {array.dtype} {array.shape}"
            )
        depth = array.astype(np.float32)
        with np.errstate(invalid="ignore"):
            depth[~(np.isfinite(depth) & (depth > 0))] = np.nan
        return depth
    image = cv2.imread(name, cv2.IMREAD_UNCHANGED)
    if image is None:
        raise InputError(
            path, None, "depth", "cannot read the depth image (missing, corrupt or not an image)"
        )
    if image.ndim != 2 or image.dtype != np.uint16:
        raise InputError(
            path,
            None,
            "depth",
            f"depth PNG must be 16-bit single-channel, got {image.dtype} with shape {image.shape}",
        )
    depth = image.astype(np.float32) * np.float32(metres_per_unit)
    depth[(image == 0) | (image == np.iinfo(np.uint16).max)] = np.nan
    return depth


@dataclass(frozen=True)
class ImageFrames:
    """Frames stored one per file (colour, or depth with its scale)."""

    paths: tuple[str, ...]
    kind: Literal["rgb", "depth"]
    metres_per_unit: float = MILLIMETRE
    size: tuple[int, int] | None = None
    """(height, width) every frame must have (the colour frames'); None: not checked."""
    stored_size: tuple[int, int] | None = None
    """Depth only: (height, width) of the files when they are stored at another resolution than the
    colour frames, with the same aspect ratio; each is resized to ``size`` by nearest neighbour (a
    colour pixel reads the depth pixel it lies in)."""

    def __len__(self) -> int:
        return len(self.paths)

    def __iter__(self) -> Iterator[np.ndarray]:
        for index in range(len(self.paths)):
            yield self.read(index)

    def read(self, index: int) -> np.ndarray:
        path = self.paths[index]
        image = read_rgb_image(path) if self.kind == "rgb" else read_depth_image(path, self.metres_per_unit)
        expected = self.stored_size or self.size
        if expected is not None and tuple(image.shape[:2]) != tuple(expected):
            # One odd frame in the middle of a recording, not only the first (checked on opening).
            reference = "the first depth frame is" if self.stored_size else None
            raise _size_error(path, self.kind, image.shape[:2], expected, reference)
        if self.stored_size is not None and self.size is not None:
            image = cv2.resize(image, (self.size[1], self.size[0]), interpolation=cv2.INTER_NEAREST)
        return image


@dataclass(frozen=True)
class SyncReport:
    """How colour frames, depth frames and timestamps line up.

    Indices are positions in ``Recording.rgb`` / ``Recording.depth`` (for the folder layout
    these equal the frame numbers of the video; image files keep their numbers in
    ``Recording.rgb_frames`` / ``depth_frames``).  ``timestamps_without_frame`` lists
    ``timestamps.csv`` frame numbers that match no colour frame.  ``max_offset`` is the
    largest |t_rgb − t_depth| among the pairs (TUM; 0 for pairing by frame number).
    """

    rgb_frames: int
    depth_frames: int
    pairs: int
    rgb_without_depth: tuple[int, ...] = ()
    depth_without_rgb: tuple[int, ...] = ()
    frames_without_timestamp: tuple[int, ...] = ()
    timestamps_without_frame: tuple[int, ...] = ()
    timestamp_source: Literal["file", "fps", "none"] = "file"
    tolerance: float | None = None
    max_offset: float = 0.0
    depth_resized_from: tuple[int, int] | None = None
    """(height, width) of depth files stored at another resolution (resized to the colour frames')."""

    @property
    def complete(self) -> bool:
        """Every colour frame has depth and a timestamp, and nothing is left over."""
        return not (
            self.rgb_without_depth
            or self.depth_without_rgb
            or self.frames_without_timestamp
            or self.timestamps_without_frame
        )

    def summary(self) -> str:
        """One line for logs and the CLI."""
        parts = [f"{self.rgb_frames} rgb, {self.depth_frames} depth, {self.pairs} paired"]
        for label, items in (
            ("rgb without depth", self.rgb_without_depth),
            ("depth without rgb", self.depth_without_rgb),
            ("frames without timestamp", self.frames_without_timestamp),
            ("timestamps without frame", self.timestamps_without_frame),
        ):
            if items:
                shown = ", ".join(str(i) for i in items[:8]) + (", …" if len(items) > 8 else "")
                parts.append(f"{len(items)} {label} ({shown})")
        if self.timestamp_source != "file":
            parts.append("times from fps" if self.timestamp_source == "fps" else "no times")
        if self.depth_resized_from is not None:
            height, width = self.depth_resized_from
            parts.append(f"depth stored at {width}x{height}, resized to the colour frames (nearest)")
        return "; ".join(parts)


@dataclass(frozen=True)
class RGBDFrame:
    """One colour frame with its paired depth (None when it has none)."""

    index: int
    t: float
    rgb: np.ndarray
    depth: np.ndarray | None
    depth_index: int | None


@dataclass(frozen=True)
class Recording:
    """An RGB-D recording: lazy frame sources, times, pairing and the optional scene.

    ``rgb_times`` (per colour frame; NaN where unknown) and ``depth_times`` are in seconds;
    ``rgb_frames``/``depth_frames`` the frame numbers (folder) or line-order indices (TUM);
    ``pairs`` (M, 2) holds (rgb index, depth index) pairs, in colour-frame order.
    """

    path: str
    layout: Layout
    rgb: FrameSource
    depth: FrameSource | None
    rgb_times: np.ndarray
    depth_times: np.ndarray
    rgb_frames: np.ndarray
    depth_frames: np.ndarray
    pairs: np.ndarray
    sync: SyncReport
    scene: Scene | None = None
    depth_encoding: DepthEncoding | None = None
    _depth_of: dict[int, int] = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self) -> None:
        for name in ("rgb_times", "depth_times", "rgb_frames", "depth_frames", "pairs"):
            getattr(self, name).setflags(write=False)
        object.__setattr__(self, "_depth_of", {int(i): int(j) for i, j in self.pairs})

    def __len__(self) -> int:
        return len(self.rgb)

    @property
    def colour_size(self) -> tuple[int, int]:
        """(height, width) of the colour frames."""
        if isinstance(self.rgb, VideoFrames):
            return (self.rgb.height, self.rgb.width)
        if isinstance(self.rgb, ImageFrames) and self.rgb.size is not None:
            return (int(self.rgb.size[0]), int(self.rgb.size[1]))
        height, width = self.rgb.read(0).shape[:2]
        return (int(height), int(width))

    @property
    def timestamps(self) -> np.ndarray:
        """The colour frames' times (the recording's clock)."""
        return self.rgb_times

    def depth_index(self, rgb_index: int) -> int | None:
        """The depth frame paired with colour frame ``rgb_index`` (None: no depth for it)."""
        return self._depth_of.get(int(rgb_index))

    def frames(self) -> Iterator[RGBDFrame]:
        """Every colour frame in order, with its paired depth frame, decoded one at a time."""
        for index, rgb in enumerate(self.rgb):
            depth_index = self.depth_index(index)
            depth = None if depth_index is None or self.depth is None else self.depth.read(depth_index)
            yield RGBDFrame(index, float(self.rgb_times[index]), rgb, depth, depth_index)


# ------------------------------------------------------------------------------------------
# Folder layout

_DIGITS = re.compile(r"(\d+)(?!.*\d)")


def _numbered_files(
    folder: Path, suffixes: tuple[str, ...], field_name: str
) -> tuple[list[Path], np.ndarray]:
    """Files with the given suffixes, ordered and numbered by the last digits in their names.

    Names without digits are numbered by their sorted position (all of them, then).
    """
    files = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in suffixes)
    matches = [_DIGITS.search(p.stem) for p in files]
    if files and all(matches):
        numbers = np.array([int(m.group(1)) for m in matches if m], dtype=np.int64)
        order = np.argsort(numbers, kind="stable")
        files = [files[i] for i in order]
        numbers = numbers[order]
        repeated = np.flatnonzero(np.diff(numbers) == 0)
        if repeated.size:
            clash = files[int(repeated[0]) + 1]
            raise InputError(
                clash, None, field_name, f"frame number {numbers[repeated[0]]} appears twice in {folder}"
            )
        return files, numbers
    return files, np.arange(len(files), dtype=np.int64)


def _read_timestamps(path: Path) -> tuple[np.ndarray, np.ndarray]:
    table = read_csv_table(path)
    table.require("frame", "t")
    frames = table.integers("frame")
    times = table.floats("t", finite=True)
    order = np.argsort(frames, kind="stable")
    repeated = np.flatnonzero(np.diff(frames[order]) == 0)
    if repeated.size:
        row = int(order[repeated[0] + 1])
        raise table.error(row, "frame", f"frame {frames[row]} appears twice")
    return frames, times


def _scene_if_present(folder: Path) -> Scene | None:
    path = folder / "scene.json"
    return read_scene(path) if path.is_file() else None


def _read_folder(folder: Path) -> Recording:
    video = folder / "rgb.mp4"
    rgb_folder = folder / "rgb"
    has_images = rgb_folder.is_dir() and any(p.suffix.lower() in RGB_SUFFIXES for p in rgb_folder.iterdir())
    if video.is_file() and has_images:
        raise InputError(folder, None, "rgb", "both rgb.mp4 and rgb/ images: keep one")
    scene = _scene_if_present(folder)
    video_fps = math.nan
    if video.is_file():
        rgb_source: FrameSource = VideoFrames.open(video)
        rgb_size = (rgb_source.height, rgb_source.width)
        video_fps = rgb_source.fps
        rgb_frames = np.arange(len(rgb_source), dtype=np.int64)
    elif has_images:
        rgb_files, rgb_frames = _numbered_files(rgb_folder, RGB_SUFFIXES, "rgb")
        rgb_size = read_rgb_image(rgb_files[0]).shape[:2]
        rgb_source = ImageFrames(tuple(str(p) for p in rgb_files), "rgb", size=rgb_size)
    else:
        raise InputError(folder, None, "rgb", "no colour frames: expected rgb.mp4 or rgb/*.png|jpg")

    depth_source, depth_frames, encoding = _folder_depth(folder / "depth", rgb_size)
    stamps = folder / "timestamps.csv"
    lookup: dict[int, float] = {}
    missing_times: tuple[int, ...] = ()
    extra_times: tuple[int, ...] = ()
    fps = scene.camera.fps if scene is not None else video_fps
    if stamps.is_file():
        stamp_frames, stamp_times = _read_timestamps(stamps)
        problem = time_unit_problem(stamp_frames, stamp_times, fps) if np.isfinite(fps) else None
        if problem is not None:
            raise InputError(stamps, None, "t", problem)
        lookup = dict(zip(stamp_frames.tolist(), stamp_times.tolist(), strict=True))
        missing_times = tuple(int(i) for i, f in enumerate(rgb_frames) if int(f) not in lookup)
        extra_times = tuple(int(f) for f in np.setdiff1d(stamp_frames, rgb_frames))
        source: Literal["file", "fps", "none"] = "file"
    else:
        source = "fps" if np.isfinite(fps) and fps > 0 else "none"

    def time_of(frame: int) -> float:
        if source == "file":
            return lookup.get(frame, math.nan)
        return frame / fps if source == "fps" else math.nan

    rgb_times = np.array([time_of(int(f)) for f in rgb_frames], dtype=float)
    depth_times = np.array([time_of(int(f)) for f in depth_frames], dtype=float)
    depth_lookup = {int(f): j for j, f in enumerate(depth_frames)}
    pairs = np.array(
        [(i, depth_lookup[int(f)]) for i, f in enumerate(rgb_frames) if int(f) in depth_lookup],
        dtype=np.int64,
    ).reshape(-1, 2)
    paired_depth = set(pairs[:, 1].tolist())
    sync = SyncReport(
        rgb_frames=len(rgb_source),
        depth_frames=0 if depth_source is None else len(depth_source),
        pairs=int(pairs.shape[0]),
        rgb_without_depth=tuple(int(i) for i in np.setdiff1d(np.arange(len(rgb_source)), pairs[:, 0])),
        depth_without_rgb=tuple(j for j in range(depth_frames.size) if j not in paired_depth),
        frames_without_timestamp=missing_times,
        timestamps_without_frame=extra_times,
        timestamp_source=source,
        depth_resized_from=None if depth_source is None else depth_source.stored_size,
    )
    return Recording(
        path=str(folder),
        layout="folder",
        rgb=rgb_source,
        depth=depth_source,
        rgb_times=np.asarray(rgb_times, dtype=float),
        depth_times=depth_times,
        rgb_frames=rgb_frames,
        depth_frames=depth_frames,
        pairs=pairs,
        sync=sync,
        scene=scene,
        depth_encoding=encoding,
    )


def _folder_depth(
    folder: Path, rgb_size: tuple[int, int]
) -> tuple[ImageFrames | None, np.ndarray, DepthEncoding | None]:
    if not folder.is_dir():
        return None, np.zeros(0, dtype=np.int64), None
    png_files, png_frames = _numbered_files(folder, (".png",), "depth")
    npy_files, npy_frames = _numbered_files(folder, (".npy",), "depth")
    if png_files and npy_files:
        raise InputError(folder, None, "depth", "both .png and .npy depth frames: keep one kind")
    files, frames, encoding = (png_files, png_frames, "png") if png_files else (npy_files, npy_frames, "npy")
    if not files:
        return None, np.zeros(0, dtype=np.int64), None
    source = _depth_frames(tuple(str(p) for p in files), MILLIMETRE, tuple(rgb_size))
    return source, frames, encoding  # type: ignore[return-value]


def _depth_frames(paths: tuple[str, ...], metres_per_unit: float, rgb_size: tuple[int, int]) -> ImageFrames:
    """The depth frames, checked against the colour frames' size on opening: the same size, or the
    same aspect ratio at another resolution (a camera that computes depth at a lower one), which
    is resized; any other size is an error naming the first file."""
    first = read_depth_image(paths[0], metres_per_unit).shape[:2]
    rgb_height, rgb_width = rgb_size
    same_aspect = first[0] * rgb_width == first[1] * rgb_height
    if tuple(first) != tuple(rgb_size) and not same_aspect:
        raise _size_error(paths[0], "depth", first, rgb_size)
    stored = None if tuple(first) == tuple(rgb_size) else (int(first[0]), int(first[1]))
    return ImageFrames(paths, "depth", metres_per_unit, size=rgb_size, stored_size=stored)


def _size_error(
    path: str, kind: str, shape: tuple[int, ...], expected: tuple[int, int], reference: str | None = None
) -> InputError:
    what = "depth is" if kind == "depth" else "this colour frame is"
    first = reference or ("the colour frames are" if kind == "depth" else "the first is")
    sizes = f"{shape[1]}x{shape[0]} but {first} {expected[1]}x{expected[0]}"
    return InputError(path, None, kind, f"{what} {sizes}")


# ------------------------------------------------------------------------------------------
# TUM RGB-D layout


def read_tum_list(path: str | os.PathLike[str]) -> tuple[np.ndarray, tuple[str, ...]]:
    """A TUM ``rgb.txt``/``depth.txt``: timestamps (s) and file paths (resolved next to the list).

    Lines are ``timestamp filename``; ``#`` starts a comment, blank lines are skipped.
    Timestamps must increase; every file must exist.
    """
    list_path = Path(path)
    try:
        text = list_path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(path, None, None, "file not found") from None
    except UnicodeDecodeError as error:
        raise InputError(path, None, None, f"not UTF-8 text ({error.reason})") from None
    times: list[float] = []
    files: list[str] = []
    for number, line in enumerate(text.splitlines(), start=1):
        content = line.split("#", 1)[0].strip()
        if not content:
            continue
        fields = content.split()
        if len(fields) != 2:
            plural = "" if len(fields) == 1 else "s"
            raise InputError(
                path, number, None, f"expected 'timestamp filename', got {len(fields)} field{plural}"
            )
        try:
            stamp = float(fields[0])
        except ValueError:
            raise InputError(path, number, "timestamp", f"not a number ({fields[0]!r})") from None
        if not math.isfinite(stamp):
            raise InputError(path, number, "timestamp", f"must be finite ({fields[0]!r})")
        if times and stamp <= times[-1]:
            raise InputError(
                path, number, "timestamp", f"timestamps must increase: {fields[0]} after {times[-1]!r}"
            )
        file_path = list_path.parent / fields[1]
        if not file_path.is_file():
            raise InputError(path, number, "filename", f"file not found: {fields[1]}")
        times.append(stamp)
        files.append(str(file_path))
    return np.array(times, dtype=float), tuple(files)


def pair_by_time(
    rgb_times: np.ndarray, depth_times: np.ndarray, tolerance: float = DEFAULT_TOLERANCE
) -> np.ndarray:
    """(rgb index, depth index) pairs, closest first, each frame used once, |Δt| ≤ tolerance.

    Greedy on the smallest time difference (as TUM's associate.py), returned in RGB order.
    """
    rgb_times = np.asarray(rgb_times, dtype=float)
    depth_times = np.asarray(depth_times, dtype=float)
    candidates: list[tuple[float, int, int]] = []
    order = np.argsort(depth_times)
    sorted_depth = depth_times[order]
    for i, t in enumerate(rgb_times):
        low = np.searchsorted(sorted_depth, t - tolerance, side="left")
        high = np.searchsorted(sorted_depth, t + tolerance, side="right")
        for k in range(low, high):
            candidates.append((abs(float(sorted_depth[k]) - float(t)), i, int(order[k])))
    candidates.sort()
    rgb_used: set[int] = set()
    depth_used: set[int] = set()
    pairs: list[tuple[int, int]] = []
    for _, i, j in candidates:
        if i in rgb_used or j in depth_used:
            continue
        rgb_used.add(i)
        depth_used.add(j)
        pairs.append((i, j))
    pairs.sort()
    return np.array(pairs, dtype=np.int64).reshape(-1, 2)


def _read_tum(folder: Path, tolerance: float) -> Recording:
    rgb_times, rgb_files = read_tum_list(folder / "rgb.txt")
    if not rgb_files:
        raise InputError(folder / "rgb.txt", None, None, "lists no colour frames")
    depth_list = folder / "depth.txt"
    if depth_list.is_file():
        depth_times, depth_files = read_tum_list(depth_list)
    else:
        depth_times, depth_files = np.zeros(0), ()
    first = read_rgb_image(rgb_files[0]).shape[:2]
    rgb_source = ImageFrames(rgb_files, "rgb", size=first)
    depth_source = None
    if depth_files:
        depth_source = _depth_frames(depth_files, 1.0 / TUM_DEPTH_SCALE, first)
    pairs = pair_by_time(rgb_times, depth_times, tolerance)
    paired_depth = set(pairs[:, 1].tolist())
    offsets = np.abs(rgb_times[pairs[:, 0]] - depth_times[pairs[:, 1]]) if pairs.size else np.zeros(0)
    sync = SyncReport(
        rgb_frames=len(rgb_files),
        depth_frames=len(depth_files),
        pairs=int(pairs.shape[0]),
        rgb_without_depth=tuple(int(i) for i in np.setdiff1d(np.arange(len(rgb_files)), pairs[:, 0])),
        depth_without_rgb=tuple(j for j in range(len(depth_files)) if j not in paired_depth),
        timestamp_source="file",
        tolerance=tolerance,
        max_offset=float(offsets.max()) if offsets.size else 0.0,
        depth_resized_from=None if depth_source is None else depth_source.stored_size,
    )
    return Recording(
        path=str(folder),
        layout="tum",
        rgb=rgb_source,
        depth=depth_source,
        rgb_times=rgb_times,
        depth_times=depth_times,
        rgb_frames=np.arange(len(rgb_files), dtype=np.int64),
        depth_frames=np.arange(len(depth_files), dtype=np.int64),
        pairs=pairs,
        sync=sync,
        scene=_scene_if_present(folder),
        depth_encoding="png" if depth_files else None,
    )


def read_recording(path: str | os.PathLike[str], *, tolerance: float = DEFAULT_TOLERANCE) -> Recording:
    """Open a recording folder (fmograph layout, or TUM RGB-D when it has ``rgb.txt``).

    ``tolerance`` (s) is how far apart a TUM RGB and depth timestamp may be and still pair.
    """
    folder = Path(path)
    if not folder.exists():
        raise InputError(path, None, None, "recording folder not found")
    if not folder.is_dir():
        raise InputError(path, None, None, "not a folder (a recording is a folder of frames)")
    if not (tolerance >= 0 and math.isfinite(tolerance)):
        raise ValueError("tolerance must be a non-negative number of seconds")
    if (folder / "rgb.txt").is_file():
        return _read_tum(folder, tolerance)
    return _read_folder(folder)
