"""Pictures of a track: a 3D plot (matplotlib, PNG) and the track drawn on a recording's frames (OpenCV, mp4).

* :func:`plot_track` — the trajectory in the world frame, one colour per track id: observed and
  filled rows as a line (dots where a detection was accepted), forecast rows dashed, the bounces
  marked with their plane and estimated restitution, covariance ellipses (the three principal
  sections of the n-σ ellipsoid) along the way, the truth in black and the scene's planes as
  faint patches.  Millimetre-sized ellipses would vanish in a court-sized plot, so they are
  magnified by a round factor that the legend states (``ellipse_scale``).
* :func:`annotate_video` — each frame of a recording with the estimate of that frame (circle,
  2σ radius), a trail, the track's forecast rows, and with 6×6 covariances a forecast from every
  frame: its path and growing 2σ circles ("cone").

>>> ax = plot_track(track, truth=shot.truth, scene=shot.scene, out="track.png")   # doctest: +SKIP
>>> annotate_video("rec", track, "rec/annotated.mp4")                              # doctest: +SKIP
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import TYPE_CHECKING

import matplotlib

if "inline" not in os.environ.get("MPLBACKEND", ""):
    matplotlib.use("Agg")  # files only, never a window (a notebook keeps its inline backend)
import matplotlib.pyplot as plt
import numpy as np

from fmograph.camera import image_pixels
from fmograph.errors import InputError
from fmograph.io.atomic import atomic_path
from fmograph.model import BounceEvent, Scene, Track, Truth

if TYPE_CHECKING:
    from matplotlib.axes import Axes

# Every ellipse row is drawn with this many points per principal section.
_ELLIPSE_POINTS = 48
# Auto magnification makes the median ellipse about this share of the plot's extent.
_ELLIPSE_TARGET_SHARE = 0.025
_MAX_BOUNCE_LABELS = 14
_MIN_AXIS_SHARE = 0.3
_COLOURS = plt.get_cmap("tab10").colors


# --------------------------------------------------------------------------------------------
# 3D plot


def nice_factor(value: float) -> float:
    """The smallest of 1, 2, 5 × 10^k that is at least ``value`` (and at least 1)."""
    if not math.isfinite(value) or value <= 1.0:
        return 1.0
    exponent = math.floor(math.log10(value))
    for mantissa in (1.0, 2.0, 5.0, 10.0):
        candidate = mantissa * 10.0**exponent
        if candidate >= value * (1 - 1e-12):
            return candidate
    return 10.0 ** (exponent + 1)


def ellipse_sections(centre: np.ndarray, covariance: np.ndarray, sigmas: float) -> np.ndarray:
    """The three principal sections of the ``sigmas``-σ ellipsoid: (3, points, 3) curves."""
    values, vectors = np.linalg.eigh(0.5 * (covariance + covariance.T))
    radii = sigmas * np.sqrt(np.maximum(values, 0.0))
    angle = np.linspace(0.0, 2.0 * np.pi, _ELLIPSE_POINTS)
    curves = []
    for a, b in ((0, 1), (0, 2), (1, 2)):
        first, second = radii[a] * vectors[:, a], radii[b] * vectors[:, b]
        curves.append(centre + np.outer(np.cos(angle), first) + np.outer(np.sin(angle), second))
    return np.array(curves)


def _ellipse_rows(track: Track, per_track: int) -> np.ndarray:
    """About ``per_track`` evenly spaced rows of each track id with a finite position covariance."""
    finite = np.all(np.isfinite(track.position_covariance), axis=(1, 2))
    chosen = []
    for track_id in np.unique(track.track_id):
        rows = np.flatnonzero((track.track_id == track_id) & finite)
        if rows.size:
            step = max(1, math.ceil(rows.size / per_track))
            chosen.append(rows[::step])
    return np.concatenate(chosen) if chosen else np.zeros(0, dtype=np.int64)


def plane_patch(normal: np.ndarray, offset: float, low: np.ndarray, high: np.ndarray) -> np.ndarray | None:
    """The polygon (K, 3) where the plane ``normal · p = offset`` cuts the box [low, high], or None."""
    bounds = np.stack([low, high])
    # Corner c has bit 2 / 1 / 0 set where its x / y / z is the upper bound; edges flip one bit.
    corners = np.array([[bounds[c >> 2 & 1, 0], bounds[c >> 1 & 1, 1], bounds[c & 1, 2]] for c in range(8)])
    edges = [(i, j) for i in range(8) for j in range(i + 1, 8) if bin(i ^ j).count("1") == 1]
    distance = corners @ normal - offset
    points = []
    for i, j in edges:
        if distance[i] == 0.0:
            points.append(corners[i])
        if distance[i] * distance[j] < 0.0:
            share = distance[i] / (distance[i] - distance[j])
            points.append(corners[i] + share * (corners[j] - corners[i]))
    if len(points) < 3:
        return None
    polygon = np.unique(np.round(np.array(points), 12), axis=0)
    if polygon.shape[0] < 3:
        return None
    centre = polygon.mean(axis=0)
    # Order the points around the centre within the plane.
    u = polygon[0] - centre
    u /= np.linalg.norm(u)
    w = np.cross(normal, u)
    angles = np.arctan2((polygon - centre) @ w, (polygon - centre) @ u)
    return polygon[np.argsort(angles)]


def _up_axis(scene: Scene | None) -> tuple[int, bool]:
    """Which world axis points up (against gravity) and whether it points down the axis."""
    if scene is None:
        return 2, False
    up = -np.asarray(scene.gravity, float)
    axis = int(np.argmax(np.abs(up)))
    return axis, bool(up[axis] < 0)


def _extent(points: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    stacked = np.concatenate([np.zeros((0, 3)), *(p.reshape(-1, 3) for p in points)])
    stacked = stacked[np.all(np.isfinite(stacked), axis=1)]
    if stacked.size == 0:
        return np.zeros(3), np.ones(3)
    low, high = stacked.min(axis=0), stacked.max(axis=0)
    pad = 0.08 * np.maximum(high - low, 0.0) + 0.05 * max(float(np.max(high - low)), 0.2)
    low, high = low - pad, high + pad
    # Widen thin axes (a flight seen along one axis) so the plot keeps a readable, equal-scale box.
    shortfall = np.maximum(_MIN_AXIS_SHARE * float(np.max(high - low)) - (high - low), 0.0)
    return low - shortfall / 2, high + shortfall / 2


def plot_track(
    track: Track,
    truth: Truth | None = None,
    scene: Scene | None = None,
    ax: Axes | None = None,
    out: str | os.PathLike[str] | None = None,
    *,
    ellipse_sigmas: float = 2.0,
    ellipses_per_track: int = 12,
    ellipse_scale: float | None = None,
    title: str | None = None,
) -> Axes:
    """A 3D plot of ``track`` (world frame, metres); returns the matplotlib 3D axes.

    ``truth`` adds the true path (black), ``scene`` the bounce planes (faint patches, cut to the
    plotted box) and puts "up" (against gravity) vertical.  ``ax`` draws into an existing 3D
    axes; ``out`` also saves the figure as PNG (atomically).  Covariance ellipses: the
    ``ellipse_sigmas``-σ ellipsoid's principal sections at about ``ellipses_per_track`` rows per
    track, magnified by ``ellipse_scale`` (default: the smallest round factor that makes them
    visible; the legend says which; 1 = true size).

    >>> ax = plot_track(track, truth=shot.truth, scene=shot.scene, out="track.png")   # doctest: +SKIP
    """
    if ax is None:
        figure = plt.figure(figsize=(8.0, 6.5))
        ax = figure.add_subplot(projection="3d")
    elif getattr(ax, "name", "") != "3d":
        raise ValueError("plot_track needs a 3D axes: figure.add_subplot(projection='3d')")
    estimated = track.status != "forecast"
    low, high = _extent([track.position, truth.position if truth is not None else np.zeros((0, 3))])

    if truth is not None and len(truth):
        ax.plot(*truth.position.T, color="black", lw=1.0, alpha=0.8, label="truth")
    for index, track_id in enumerate(np.unique(track.track_id)):
        colour = _COLOURS[index % len(_COLOURS)]
        own = track.track_id == track_id
        rows = np.flatnonzero(own & estimated)
        rows = rows[np.argsort(track.frame[rows], kind="stable")]
        if rows.size:
            ax.plot(*track.position[rows].T, color=colour, lw=1.4, label=f"track {track_id}")
            seen = rows[track.status[rows] == "observed"]
            ax.scatter(*track.position[seen].T, color=colour, s=5, depthshade=False)
        ahead = np.flatnonzero(own & ~estimated)
        if ahead.size:
            ahead = ahead[np.argsort(track.frame[ahead], kind="stable")]
            path = track.position[np.r_[rows[-1:], ahead]] if rows.size else track.position[ahead]
            ax.plot(*path.T, color=colour, lw=1.2, ls="--", label=f"forecast {track_id}")

    _draw_ellipses(ax, track, low, high, ellipse_sigmas, ellipses_per_track, ellipse_scale)
    _draw_bounces(ax, track)
    if scene is not None:
        for plane in scene.planes:
            polygon = plane_patch(plane.normal, plane.offset, low, high)
            if polygon is not None:
                from mpl_toolkits.mplot3d.art3d import Poly3DCollection

                ax.add_collection3d(Poly3DCollection([polygon], alpha=0.06, facecolor="tab:gray",
                                                     edgecolor="0.6", linewidths=0.5))  # fmt: skip
                ax.text(*polygon.mean(axis=0), plane.name, fontsize=7, color="0.45")

    ax.set_xlim(low[0], high[0])
    ax.set_ylim(low[1], high[1])
    ax.set_zlim(low[2], high[2])
    ax.set_box_aspect(tuple(np.maximum(high - low, 1e-6)))
    up, flipped = _up_axis(scene)
    if up != 2:
        ax.view_init(elev=22, azim=-60, vertical_axis="xyz"[up])
    if flipped:
        getattr(ax, f"invert_{'xyz'[up]}axis")()
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    ax.set_title(title or f"{len(track)} rows, {len(track.bounces)} bounces", fontsize=10)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7, loc="upper left")
    if out is not None:
        save_figure(ax.figure, out)
    return ax


def _draw_ellipses(
    ax: Axes, track: Track, low: np.ndarray, high: np.ndarray, sigmas: float, per_track: int,
    scale: float | None,
) -> None:  # fmt: skip
    rows = _ellipse_rows(track, per_track)
    if rows.size == 0 or sigmas <= 0:
        return
    covariance = track.position_covariance[rows]
    largest = sigmas * np.sqrt(np.maximum(np.linalg.eigvalsh(covariance)[:, -1], 0.0))
    if scale is None:
        typical = float(np.median(largest))
        target = _ELLIPSE_TARGET_SHARE * float(np.max(high - low))
        scale = nice_factor(target / typical) if typical > 0 else 1.0
    label = f"{sigmas:g}σ ellipses" + (f" (×{scale:g})" if scale != 1 else "")
    legend: str | None = label  # on the first curve only
    for count, row in enumerate(rows):
        colour = "tab:orange" if track.status[row] == "forecast" else "tab:purple"
        for curve in ellipse_sections(track.position[row], covariance[count] * scale**2, sigmas):
            ax.plot(*curve.T, color=colour, lw=0.5, alpha=0.6, label=legend)
            legend = None


def _draw_bounces(ax: Axes, track: Track) -> None:
    placed = [b for b in track.bounces if b.position is not None and np.all(np.isfinite(b.position))]
    if not placed:
        return
    points = np.array([b.position for b in placed], dtype=float)
    hits = np.array([b.plane == "hit" for b in placed])
    if np.any(~hits):
        ax.scatter(*points[~hits].T, s=40, facecolors="none", edgecolors="tab:red", linewidths=1.2,
                   depthshade=False, label="bounces")  # fmt: skip
    if np.any(hits):
        ax.scatter(*points[hits].T, s=45, marker="x", color="tab:green", depthshade=False,
                   label="racquet hits")  # fmt: skip
    if len(placed) <= _MAX_BOUNCE_LABELS:
        for bounce, point in zip(placed, points, strict=True):
            ax.text(*point, f" {bounce_label(bounce)}", fontsize=6, color="tab:red")


def bounce_label(bounce: BounceEvent) -> str:
    """``front e=0.84`` (the plane and, when estimated, its coefficient of restitution)."""
    if not math.isfinite(bounce.restitution):
        return bounce.plane
    return f"{bounce.plane} e={bounce.restitution:.2f}"


def save_figure(figure: plt.Figure, out: str | os.PathLike[str], dpi: int = 110) -> None:
    """Save a figure as PNG atomically (the file appears whole or not at all)."""
    with atomic_path(out) as temporary:
        figure.savefig(os.fspath(temporary), format="png", dpi=dpi, bbox_inches="tight")


# --------------------------------------------------------------------------------------------
# Video


@dataclass(frozen=True)
class VideoSummary:
    """What :func:`annotate_video` wrote: frames, how many showed an estimate, a forecast row,
    and a live forecast (these need 6×6 covariances; ``live_forecast_skipped`` says why not)."""

    out_path: str
    frames: int
    frames_with_estimate: int
    frames_with_forecast_rows: int
    frames_with_live_forecast: int
    live_forecast_skipped: str = ""


def _radius_px(scene: Scene, covariance: np.ndarray, depth: np.ndarray, sigmas: float = 2.0) -> np.ndarray:
    """An n-σ circle's radius (px) for position covariances (N, 3, 3) at camera depths (N,)."""
    largest = np.sqrt(np.maximum(np.linalg.eigvalsh(covariance)[:, -1], 0.0))
    focal = 0.5 * (scene.camera.fx + scene.camera.fy)
    with np.errstate(divide="ignore", invalid="ignore"):
        radius = sigmas * focal * largest / depth
    return np.where(np.isfinite(radius), radius, 0.0)


def annotate_video(
    recording_dir: str | os.PathLike[str],
    track: Track,
    out_path: str | os.PathLike[str],
    scene: Scene | None = None,
    *,
    forecast_horizon: float = 0.25,
    trail_seconds: float = 0.5,
) -> VideoSummary:
    """Draw ``track`` on every colour frame of a recording and write an mp4 (atomically).

    Per frame: the estimate of that frame (green circle of the ball's size, and its 2σ radius
    in yellow), the last ``trail_seconds`` of the track, its forecast rows (orange, with 2σ
    circles) once the frame reaches them, and — when the track has 6×6 covariances — the
    ``forecast_horizon`` seconds forecast from that frame's estimate (dashed orange "cone").
    Track rows are matched to frames by frame number.  ``scene`` defaults to the recording's
    ``scene.json``.

    >>> annotate_video("rec", fmograph.smooth(detections, scene), "annotated.mp4")   # doctest: +SKIP
    """
    import cv2

    from fmograph.io.recording import read_recording

    recording = read_recording(recording_dir)
    scene = scene or recording.scene
    if scene is None:
        raise InputError(recording_dir, None, "scene", "no scene.json in the recording: pass a scene")
    width, height = scene.camera.width, scene.camera.height
    fps = float(scene.camera.fps)
    live = forecast_horizon > 0 and track.covariance.shape[1] == 6
    skipped = "" if live or forecast_horizon <= 0 else "track has 3×3 covariances (read from a file)"
    trail_frames = max(1, round(trail_seconds * fps))
    estimated = track.status != "forecast"
    with_estimate = with_forecast = with_live = frames = 0

    with atomic_path(out_path) as temporary:
        video = cv2.VideoWriter(os.fspath(temporary), cv2.VideoWriter_fourcc(*"mp4v"), fps, (width, height))
        if not video.isOpened():
            raise OSError(f"OpenCV could not open an mp4v video writer for {out_path}")
        try:
            for frame in recording.frames():
                number = int(recording.rgb_frames[frame.index])
                image = cv2.cvtColor(np.ascontiguousarray(frame.rgb), cv2.COLOR_RGB2BGR)
                if image.shape[:2] != (height, width):
                    size = f"{image.shape[1]}×{image.shape[0]}"
                    message = f"frames are {size}, the scene's camera {width}×{height}"
                    raise InputError(recording_dir, None, "rgb", message)
                current = np.flatnonzero(estimated & (track.frame == number))
                with_estimate += int(current.size > 0)
                _draw_trail(image, scene, track, estimated, number, trail_frames)
                recent = (track.frame <= number) & (track.frame > number - trail_frames)
                ahead = np.flatnonzero(~estimated & recent)
                if ahead.size:
                    with_forecast += 1
                    _draw_points(image, scene, track, ahead, (0, 140, 255))
                for row in current:
                    _draw_points(image, scene, track, np.array([row]), (0, 220, 0))
                    if live:
                        from fmograph.smoother.forecast import forecast_track

                        cone = forecast_track(track.subset(np.array([row])), scene, forecast_horizon)
                        with_live += int(_draw_cone(image, scene, track, row, cone))
                _draw_caption(image, track, number, frame.t, current)
                video.write(image)
                frames += 1
        finally:
            video.release()
    return VideoSummary(os.fspath(out_path), frames, with_estimate, with_forecast, with_live, skipped)


def _draw_trail(image: np.ndarray, scene: Scene, track: Track, estimated: np.ndarray, number: int,
                trail_frames: int) -> None:  # fmt: skip
    import cv2

    for track_id in np.unique(track.track_id):
        rows = np.flatnonzero(estimated & (track.track_id == track_id) & (track.frame <= number)
                              & (track.frame > number - trail_frames))  # fmt: skip
        if rows.size < 2:
            continue
        rows = rows[np.argsort(track.frame[rows])]
        u, v, z = image_pixels(scene, track.position[rows])
        ok = np.isfinite(u) & np.isfinite(v) & (z > 0)
        points = np.round(np.column_stack([u[ok], v[ok]])).astype(np.int32)
        if points.shape[0] >= 2:
            cv2.polylines(image, [points.reshape(-1, 1, 2)], False, (255, 200, 0), 2, cv2.LINE_AA)


def _pixel(value: float) -> int:
    return int(np.round(value))


def _draw_points(
    image: np.ndarray, scene: Scene, track: Track, rows: np.ndarray, colour: tuple[int, int, int]
) -> None:
    import cv2

    from fmograph.camera import apparent_radius_px

    u, v, z = image_pixels(scene, track.position[rows])
    sigma_px = _radius_px(scene, track.position_covariance[rows], z)
    ball_px = np.asarray(apparent_radius_px(scene, z), float)
    for i in range(rows.size):
        if not (np.isfinite(u[i]) and np.isfinite(v[i]) and z[i] > 0):
            continue
        centre = (_pixel(u[i]), _pixel(v[i]))
        cv2.circle(image, centre, max(2, _pixel(ball_px[i])), colour, 2, cv2.LINE_AA)
        if sigma_px[i] > ball_px[i] + 1:
            radius = _pixel(min(sigma_px[i], 4 * image.shape[1]))
            cv2.circle(image, centre, radius, (0, 230, 255), 1, cv2.LINE_AA)


def _draw_cone(image: np.ndarray, scene: Scene, track: Track, row: int, cone: Track) -> bool:
    import cv2

    if len(cone) == 0:
        return False
    positions = np.concatenate([track.position[row : row + 1], cone.position])
    u, v, z = image_pixels(scene, positions)
    ok = np.isfinite(u) & np.isfinite(v) & (z > 0)
    if ok.sum() < 2:
        return False
    points = np.round(np.column_stack([u[ok], v[ok]])).astype(np.int32)
    for start, stop in zip(points[:-1:2], points[1::2], strict=False):  # dashed: every other segment
        cv2.line(image, (int(start[0]), int(start[1])), (int(stop[0]), int(stop[1])), (0, 140, 255), 1,
                 cv2.LINE_AA)  # fmt: skip
    radius = _radius_px(scene, cone.position_covariance, z[1:])
    for i in range(0, len(cone), max(1, len(cone) // 4)):
        if ok[i + 1]:
            centre = (_pixel(u[i + 1]), _pixel(v[i + 1]))
            size = max(1, _pixel(min(radius[i], 4 * image.shape[1])))
            cv2.circle(image, centre, size, (0, 140, 255), 1, cv2.LINE_AA)
    return True


def _draw_caption(image: np.ndarray, track: Track, number: int, t: float, current: np.ndarray) -> None:
    import cv2

    status = ", ".join(f"track {track.track_id[r]} {track.status[r]}" for r in current) or "no estimate"
    text = f"frame {number}  t={t:.3f}s  {status}"
    recent = [b for b in track.bounces if 0.0 <= t - b.t < 0.25]
    if recent:
        text += f"  bounce: {bounce_label(recent[-1])}"
    font, scale = cv2.FONT_HERSHEY_SIMPLEX, 0.5
    (width, height), baseline = cv2.getTextSize(text, font, scale, 1)
    cv2.rectangle(image, (4, 4), (16 + width, 14 + height + baseline), (0, 0, 0), cv2.FILLED)
    cv2.putText(image, text, (10, 10 + height), font, scale, (255, 255, 255), 1, cv2.LINE_AA)
