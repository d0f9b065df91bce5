"""Render simulated shots to RGB-D: one frame (:func:`render_frame`) or a recording folder.

A recording (:func:`render_recording`) is the layout :func:`fmograph.io.recording.read_recording`
reads::

    rgb.mp4               the colour video (OpenCV VideoWriter, mp4v)
    depth/NNNNNN.png      uint16 depth in millimetres, 0 = invalid
    timestamps.csv        frame,t (seconds; the middle of each frame's exposure)
    labels/NNNNNN.txt     YOLO: "0 cx cy w h" (normalised) of the visible ball's streak box;
                          an empty file when the ball is not visible
    scene.json            the scene (camera, pose, planes)
    ball_render.csv       per frame: the true centre (world) and its pixel and surface depth,
                          whether the ball was in view / labelled, its visible coverage and
                          hidden share, valid ball depth pixels, sub-frames rendered

Other files in the folder (e.g. ``truth.csv`` and ``detections.csv`` from
:func:`fmograph.sim.recording.write_simulation`) are left alone.

How a frame is drawn is in :mod:`fmograph.sim.frame`; the sensor's settings in
:mod:`fmograph.sim.sensor`.
"""

from __future__ import annotations

import os
import shutil
import tempfile
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from fmograph.camera import image_pixels, surface_depth
from fmograph.errors import InputError
from fmograph.io.csvtable import write_csv_table
from fmograph.io.scene import write_scene
from fmograph.model import Scene
from fmograph.sim.body import PlayerPose, player_pose
from fmograph.sim.frame import NEAR_PLANE, BallFootprint, FrameRenderer, RenderedFrame
from fmograph.sim.sensor import RenderSettings

__all__ = [
    "BallFootprint",
    "FrameRenderer",
    "RenderSummary",
    "RenderedFrame",
    "dense_sampler",
    "exposure_times",
    "player_poses",
    "render_frame",
    "render_recording",
    "renderer_for",
    "subframe_count",
    "yolo_label",
]

PositionAt = Callable[[np.ndarray], np.ndarray]
DEFAULT_EXPOSURE = 1.0 / 240.0  # when neither the settings nor the shot say
# Noisy depth barely LZ-compresses: Huffman coding alone is as small and ~40 % faster to write.
DEPTH_PNG_PARAMS = [
    cv2.IMWRITE_PNG_COMPRESSION,
    1,
    cv2.IMWRITE_PNG_STRATEGY,
    cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY,
]
_STEP_LENGTH = 0.75  # metres walked per step of the player's gait
_WRITE_BACKLOG = 6  # frames waiting to be written before rendering waits (bounds memory)
_FILE_WRITERS = 2  # threads encoding depth PNGs (OpenCV releases the GIL while encoding)

_CACHE: dict[tuple[int, RenderSettings], tuple[Scene, FrameRenderer]] = {}
_CACHE_SIZE = 2


def renderer_for(scene: Scene, settings: RenderSettings | None = None) -> FrameRenderer:
    """The (cached) renderer of a scene: its static court is rendered on first use only."""
    settings = settings or RenderSettings()
    key = (id(scene), settings)
    cached = _CACHE.get(key)
    if cached is not None and cached[0] is scene:
        return cached[1]
    renderer = FrameRenderer.prepare(scene, settings)
    while len(_CACHE) >= _CACHE_SIZE:
        _CACHE.pop(next(iter(_CACHE)))
    _CACHE[key] = (scene, renderer)
    return renderer


def render_frame(
    scene: Scene,
    ball_positions_in_exposure: np.ndarray | None,
    player_state: PlayerPose | None,
    rng: np.random.Generator,
    *,
    settings: RenderSettings | None = None,
    renderer: FrameRenderer | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """One RGB-D frame: ``rgb`` uint8 (H, W, 3) and ``depth`` float32 metres (NaN invalid).

    ``ball_positions_in_exposure`` (K, 3) are world ball centres spread over the exposure
    (one row: no motion blur; None: no ball); ``player_state`` is the occluding player (or
    None).  The static court is rendered once per scene and kept; pass ``renderer`` (from
    :meth:`FrameRenderer.prepare`) to control that, or use ``renderer.render`` for the
    ball's footprint (label box, visibility) too.
    """
    renderer = renderer or renderer_for(scene, settings)
    frame = renderer.render(ball_positions_in_exposure, player_state, rng)
    return frame.rgb, frame.depth


def exposure_times(t: float, exposure: float, count: int) -> np.ndarray:
    """``count`` sub-frame instants at the centres of equal slices of the exposure centred on ``t``."""
    return t + ((np.arange(count) + 0.5) / count - 0.5) * exposure


def subframe_count(scene: Scene, positions: np.ndarray, settings: RenderSettings) -> int:
    """Sub-frames for a smooth streak: the centre path's image length / spacing, capped."""
    centres = scene.world_to_camera(np.atleast_2d(positions))
    centres = centres[centres[:, 2] > NEAR_PLANE + scene.ball.radius]
    if centres.shape[0] < 2:
        return 1
    camera = scene.camera
    u = camera.fx * centres[:, 0] / centres[:, 2] + camera.cx
    v = camera.fy * centres[:, 1] / centres[:, 2] + camera.cy
    length = float(np.sum(np.hypot(np.diff(u), np.diff(v))))
    return int(np.clip(np.ceil(length / settings.subframe_spacing_px) + 1, 1, settings.max_subframes))


def dense_sampler(times: np.ndarray, positions: np.ndarray) -> PositionAt:
    """A ``position_at(times) -> (N, 3)`` from dense samples (linear between them, held at the ends)."""
    sample_times = np.asarray(times, dtype=float)
    samples = np.asarray(positions, dtype=float)
    if sample_times.ndim != 1 or samples.shape != (sample_times.size, 3) or sample_times.size < 1:
        raise ValueError("dense samples need times (N,) and positions (N, 3)")
    if np.any(np.diff(sample_times) <= 0):
        raise ValueError("dense sample times must increase")

    def position_at(query: np.ndarray) -> np.ndarray:
        query = np.atleast_1d(np.asarray(query, dtype=float))
        return np.stack([np.interp(query, sample_times, samples[:, axis]) for axis in range(3)], axis=-1)

    return position_at


def yolo_label(footprint: BallFootprint, width: int, height: int) -> str:
    """The YOLO line (class 0, normalised cx cy w h) of a visible ball's box; "" when not visible."""
    if not footprint.visible:
        return ""
    x0, y0, x1, y1 = footprint.box
    return (
        f"0 {(x0 + x1) / 2 / width:.6f} {(y0 + y1) / 2 / height:.6f} "
        f"{(x1 - x0) / width:.6f} {(y1 - y0) / height:.6f}\n"
    )


# ------------------------------------------------------------------------------------------
# What a shot provides


def _ball_source(shot: Any) -> tuple[PositionAt, float, float, np.ndarray, float]:
    """(position_at, earliest, latest sample time, frame times, fps) of a shot.

    A simulated shot has ``flight`` (``sample``, ``start``, ``end``, ``t``, ``fps``); any object
    with ``position_at`` and ``t`` (frame times) works too.
    """
    flight = getattr(shot, "flight", None)
    if flight is not None:
        return flight.sample, float(flight.start), float(flight.end), np.asarray(flight.t), float(flight.fps)
    position_at = getattr(shot, "position_at", None)
    times = getattr(shot, "t", None)
    if not callable(position_at) or times is None:
        raise TypeError("a shot needs .flight (a simulated Flight) or .position_at(times) and .t")
    times = np.asarray(times, dtype=float)
    fps = float(getattr(shot, "fps", shot.scene.camera.fps))
    return position_at, -np.inf, np.inf, times, fps


def player_poses(player: Any, times: np.ndarray, scene: Scene) -> list[PlayerPose | None]:
    """The player's articulated pose at each time.

    ``player`` is None (no player), a callable ``t -> PlayerPose``, or a track with
    ``position_at(times)`` (feet centre on the floor) and optionally ``height``: the body
    faces where it walks (or away from the camera when standing) with a gait in step.
    """
    times = np.asarray(times, dtype=float)
    if player is None:
        return [None] * times.size
    if not hasattr(player, "position_at") and callable(player):
        return [player(float(t)) for t in times]
    feet = np.asarray(player.position_at(times), dtype=float).reshape(times.size, 3)
    gravity = np.asarray(scene.gravity, dtype=float)
    up = -gravity / np.linalg.norm(gravity) if np.linalg.norm(gravity) > 0 else np.array([0.0, 0.0, 1.0])
    forward = scene.rotation[:, 2] - (scene.rotation[:, 2] @ up) * up
    if np.linalg.norm(forward) < 1e-6:
        forward = np.cross(up, [1.0, 0.0, 0.0])
    dt = 0.05
    velocity = (np.asarray(player.position_at(times + dt)) - np.asarray(player.position_at(times - dt))) / (
        2 * dt
    )
    velocity -= np.outer(velocity @ up, up)
    speed = np.linalg.norm(velocity, axis=1)
    walked = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(feet, axis=0), axis=1))])
    height = float(getattr(player, "height", 1.78))
    poses: list[PlayerPose | None] = []
    for index in range(times.size):
        walking = speed[index] > 0.3
        facing = velocity[index] if walking else forward
        poses.append(
            player_pose(
                feet[index],
                facing,
                up,
                stride_phase=np.pi * walked[index] / _STEP_LENGTH,
                stride=min(0.3, 0.2 * speed[index]) if walking else 0.0,
                swing=-0.3,
                height=height,
            )
        )
    return poses


# ------------------------------------------------------------------------------------------
# The recording


@dataclass(frozen=True)
class RenderSummary:
    """What :func:`render_recording` wrote and how the ball showed.

    ``labelled_frames``: the ball was visible (non-empty label); ``hidden_frames``: in the
    image but fully hidden; ``partly_hidden_frames``: visible, with part hidden;
    ``out_of_view_frames``: not in the image (or behind the camera);
    ``ball_depth_frames``: at least one valid depth pixel on the ball;
    ``clipped_exposure_frames``: the exposure reached past the flight's simulated span and was
    cut there.  Times in seconds; ``frames_per_second`` is the rendering rate alone.
    """

    out_dir: str
    frames: int
    fps: float
    width: int
    height: int
    exposure: float
    labelled_frames: int
    hidden_frames: int
    partly_hidden_frames: int
    out_of_view_frames: int
    ball_depth_frames: int
    clipped_exposure_frames: int
    court_seconds: float
    render_seconds: float
    write_seconds: float

    @property
    def frames_per_second(self) -> float:
        return self.frames / self.render_seconds if self.render_seconds > 0 else float("inf")


def _depth_millimetres(depth: np.ndarray) -> np.ndarray:
    with np.errstate(invalid="ignore"):
        millimetres = np.rint(depth * 1000.0)
        valid = np.isfinite(millimetres) & (millimetres > 0) & (millimetres <= 65535)
    return np.where(valid, millimetres, 0).astype(np.uint16)


def _write_video_frame(video: cv2.VideoWriter, rgb: np.ndarray) -> None:
    video.write(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))


def _write_frame_files(directory: Path, index: int, depth: np.ndarray, label: str) -> None:
    name = f"{index:06d}"
    depth_path = directory / "depth" / f"{name}.png"
    if not cv2.imwrite(str(depth_path), _depth_millimetres(depth), DEPTH_PNG_PARAMS):
        raise OSError(f"could not write {depth_path}")
    (directory / "labels" / f"{name}.txt").write_text(label, encoding="utf-8")


def _move_into(staging: Path, target: Path) -> None:
    """Move each finished output from ``staging`` into ``target``, replacing only those entries.

    A folder entry (``depth/``, ``labels/``) is swapped whole, so no frame of an earlier
    recording survives next to the new ones; files not written here are kept.
    """
    target.mkdir(parents=True, exist_ok=True)
    retired = staging / ".retired"
    retired.mkdir()
    for entry in sorted(staging.iterdir()):
        if entry == retired:
            continue
        destination = target / entry.name
        if destination.is_dir() and not destination.is_symlink():
            os.replace(destination, retired / entry.name)
        os.replace(entry, destination)
    shutil.rmtree(staging, ignore_errors=True)


def render_recording(
    shot: Any,
    out_dir: str | os.PathLike[str],
    seed: int,
    fps: float | None = None,
    *,
    settings: RenderSettings | None = None,
) -> RenderSummary:
    """Render a simulated shot into a recording folder (layout in the module docstring).

    ``shot`` is a :class:`fmograph.sim.scenarios.SimulatedShot` (scene, flight, exposure,
    player) or any object with ``scene``, ``position_at`` and ``t``.  ``fps`` (default: the
    shot's) resamples the frame times; ``seed`` drives every random choice of the sensor, so
    the same seed writes identical files.  The exposure is ``settings.exposure``, else the
    shot's, else 1/240 s.  Everything is rendered into a staging folder beside ``out_dir`` and
    moved in at the end, so a failed run leaves no partial frames.
    """
    settings = settings or RenderSettings()
    scene: Scene = shot.scene
    position_at, earliest, latest, shot_times, shot_fps = _ball_source(shot)
    if fps is None:
        times, fps = shot_times, shot_fps
    else:
        if not np.isfinite(fps) or fps <= 0:
            raise ValueError("fps must be positive")
        span = float(shot_times[-1] - shot_times[0]) if shot_times.size else 0.0
        times = shot_times[0] + np.arange(int(np.floor(span * fps + 1e-9)) + 1) / fps
    if scene.camera.fps != fps:
        scene = replace(scene, camera=replace(scene.camera, fps=float(fps)))
    exposure = settings.exposure if settings.exposure is not None else getattr(shot, "exposure", None)
    exposure = DEFAULT_EXPOSURE if exposure is None else float(exposure)
    settings = replace(settings, exposure=exposure)
    target = Path(out_dir)
    if target.exists() and not target.is_dir():
        raise InputError(target, None, None, "output exists and is not a directory")
    target.parent.mkdir(parents=True, exist_ok=True)

    started = time.perf_counter()
    renderer = FrameRenderer.prepare(scene, settings, seed=seed)
    court_seconds = time.perf_counter() - started
    poses = player_poses(getattr(shot, "player", None), times, scene)
    rng = np.random.default_rng([seed, 2])
    camera = scene.camera
    temporary = Path(tempfile.mkdtemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp"))
    try:
        (temporary / "depth").mkdir()
        (temporary / "labels").mkdir()
        video = cv2.VideoWriter(
            str(temporary / "rgb.mp4"),
            cv2.VideoWriter_fourcc(*"mp4v"),
            float(fps),
            (camera.width, camera.height),
        )
        if not video.isOpened():
            raise OSError("OpenCV could not open an mp4v video writer (is FFmpeg support built in?)")
        try:
            rows: list[dict[str, Any]] = []
            clipped = 0
            render_seconds = 0.0
            pending: list[Future[None]] = []
            write_started = time.perf_counter()
            # The video is encoded in order on its own thread; depth PNGs and labels on others.
            with (
                ThreadPoolExecutor(max_workers=1) as encoder,
                ThreadPoolExecutor(max_workers=_FILE_WRITERS) as writer,
            ):
                for index, t in enumerate(times):
                    tick = time.perf_counter()
                    sample_times, was_clipped = _exposure_samples(
                        scene, position_at, float(t), settings, earliest, latest
                    )
                    clipped += was_clipped
                    frame = renderer.render(position_at(sample_times), poses[index], rng)
                    render_seconds += time.perf_counter() - tick
                    label = yolo_label(frame.ball, camera.width, camera.height)
                    pending.append(encoder.submit(_write_video_frame, video, frame.rgb))
                    pending.append(writer.submit(_write_frame_files, temporary, index, frame.depth, label))
                    while len(pending) > 2 * _WRITE_BACKLOG:
                        pending.pop(0).result()
                    rows.append(
                        _render_row(
                            scene, index, float(t), position_at(np.array([t]))[0], frame, sample_times.size
                        )
                    )
                for future in pending:
                    future.result()
        finally:
            video.release()
        write_csv_table(
            temporary / "timestamps.csv", {"frame": np.arange(times.size), "t": np.asarray(times, float)}
        )
        write_scene(temporary / "scene.json", scene)
        columns = {key: np.array([row[key] for row in rows]) for key in rows[0]} if rows else {"frame": []}
        write_csv_table(temporary / "ball_render.csv", columns)
        write_seconds = time.perf_counter() - write_started - render_seconds
        _move_into(temporary, target)
    except BaseException:
        shutil.rmtree(temporary, ignore_errors=True)
        raise
    labelled = np.array([row["labelled"] for row in rows], dtype=bool)
    in_view = np.array([row["in_view"] for row in rows], dtype=bool)
    hidden_share = np.array([row["occluded_fraction"] for row in rows], dtype=float)
    depth_pixels = np.array([row["ball_depth_pixels"] for row in rows], dtype=int)
    with np.errstate(invalid="ignore"):
        partly = labelled & (hidden_share > 0.02)
    return RenderSummary(
        out_dir=str(target),
        frames=int(times.size),
        fps=float(fps),
        width=camera.width,
        height=camera.height,
        exposure=exposure,
        labelled_frames=int(labelled.sum()),
        hidden_frames=int(np.sum(in_view & ~labelled)),
        partly_hidden_frames=int(partly.sum()),
        out_of_view_frames=int(np.sum(~in_view)),
        ball_depth_frames=int(np.sum(depth_pixels > 0)),
        clipped_exposure_frames=int(clipped),
        court_seconds=court_seconds,
        render_seconds=render_seconds,
        write_seconds=max(write_seconds, 0.0),
    )


def _exposure_samples(
    scene: Scene, position_at: PositionAt, t: float, settings: RenderSettings, earliest: float, latest: float
) -> tuple[np.ndarray, bool]:
    """Sub-frame times over the exposure around ``t`` (cut to the simulated span), and whether cut."""
    exposure = float(settings.exposure or 0.0)
    if exposure <= 0:
        return np.array([t]), False
    probe = np.clip(exposure_times(t, exposure, 5), earliest, latest)
    count = subframe_count(scene, position_at(probe), settings)
    wanted = exposure_times(t, exposure, count)
    sample_times = np.clip(wanted, earliest, latest)
    return sample_times, bool(np.any(sample_times != wanted))


def _render_row(
    scene: Scene, index: int, t: float, centre: np.ndarray, frame: RenderedFrame, subframes: int
) -> dict[str, Any]:
    u, v, z = image_pixels(scene, centre[None, :])
    ahead = bool(z[0] > NEAR_PLANE)
    ball = frame.ball
    return {
        "frame": index,
        "t": t,
        "x": float(centre[0]),
        "y": float(centre[1]),
        "z": float(centre[2]),
        "u": float(u[0]) if ahead else float("nan"),
        "v": float(v[0]) if ahead else float("nan"),
        "surface_depth": float(surface_depth(scene, centre[None, :])[0]) if ahead else float("nan"),
        "in_view": ball.in_view,
        "labelled": ball.visible,
        "visible_area_px": ball.visible_area_px,
        "occluded_fraction": ball.occluded_fraction,
        "ball_depth_pixels": ball.depth_pixels,
        "subframes": subframes,
    }
