"""From a Scene and detections to the objects the factors need: model, camera rig, planes, σs."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, fields, replace
from math import isfinite, nan

import numpy as np

from factors.bounce import ContactPlane
from factors.measurement import PinholeRig
from factors.motion import BallisticModel
from fmograph.camera import background_depth, undistort_pixels
from fmograph.model import Detections, Scene
from fmograph.smoother.options import SmootherOptions


def ballistic_model(scene: Scene, options: SmootherOptions, drag: float | None = None) -> BallisticModel:
    """The one motion model (gravity + quadratic drag) with the options' process noise."""
    return BallisticModel(
        gravity=np.asarray(scene.gravity, dtype=float),
        drag=scene.ball.drag_per_metre if drag is None else drag,
        accel_psd=options.accel_psd,
    )


def pinhole_rig(scene: Scene) -> PinholeRig:
    cam = scene.camera
    return PinholeRig(
        fx=cam.fx,
        fy=cam.fy,
        cx=cam.cx,
        cy=cam.cy,
        rotation=np.asarray(scene.rotation, dtype=float),
        translation=np.asarray(scene.translation, dtype=float),
        radius=scene.ball.radius,
    )


def contact_planes(scene: Scene) -> tuple[ContactPlane, ...]:
    """Scene planes moved inwards by the ball radius: where the centre is at contact (within
    the plane's extent, a box for the centre, where it has one)."""
    return tuple(
        ContactPlane(
            normal=np.asarray(p.normal, dtype=float), offset=p.offset + scene.ball.radius, extent=p.extent
        )
        for p in scene.planes
    )


@dataclass(frozen=True)
class Measurements:
    """Detections prepared for the estimators: undistorted pixels and per-row σs.

    ``row`` indexes the input detections; ``depth`` is NaN where missing.
    """

    row: np.ndarray
    frame: np.ndarray
    t: np.ndarray
    uv: np.ndarray
    depth: np.ndarray
    pixel_sigma: np.ndarray
    depth_sigma: np.ndarray
    conf: np.ndarray
    background: np.ndarray | None = None
    """z-depth of the court surface behind each detection (NaN: none), for depth-bleed tests."""
    box_wh: np.ndarray | None = None
    """(N, 2) the box's width and height (px, NaN unknown): the ball's disc swept over the
    exposure (:mod:`fmograph.smoother.box_size`)."""
    depth_discarded: np.ndarray | None = None
    """Rows whose reported depth lies behind the court surface (``beyond_surface``): NaN in
    ``depth``, counted as a dropped depth (the pixel is kept); None: no such row."""

    def __len__(self) -> int:
        return int(self.row.shape[0])

    @property
    def has_depth(self) -> np.ndarray:
        return np.isfinite(self.depth)

    @property
    def box_min(self) -> np.ndarray | None:
        """The box's smaller side (px, NaN unknown): never smaller than the ball, bar occlusion."""
        return None if self.box_wh is None else np.fmin(self.box_wh[:, 0], self.box_wh[:, 1])

    def subset(self, keep: np.ndarray) -> Measurements:
        """The rows selected by a mask or index array (every per-row field, optional ones too)."""
        return replace(
            self,
            **{
                f.name: getattr(self, f.name)[keep] for f in fields(self) if getattr(self, f.name) is not None
            },
        )


REPORTED_DEPTH_SIGMA_FLOOR = 0.5
"""A sensor-reported depth σ is used down to this fraction of the options' σ(z), never below.

The reported σ comes from a handful of pixels (a 57 mm ball at range covers 3–20 depth
pixels, and the stereo matcher correlates neighbours), so it is itself a noisy estimate: a
cluster that happens to agree with itself reports a σ far smaller than the depth's real error
(which also holds the matcher's bias on a small, blurred target).  Trusting such a σ would let
one lucky sample pull the track.  Half the conservative prior σ(z) still lets a good sensor
tighten depth by 2×, while a *larger* reported σ (a spread-out cluster) is always taken."""


def measurement_depth_sigma(
    detections: Detections, depth: np.ndarray, options: SmootherOptions
) -> np.ndarray:
    """Per-row depth σ: the options' σ(z), or the detections' own σ where given, floored (above)."""
    prior = options.depth_sigma_base + options.depth_sigma_per_m2 * depth**2
    if detections.depth_sigma is None:
        return prior
    reported = np.asarray(detections.depth_sigma, dtype=float)
    with np.errstate(invalid="ignore"):
        usable = np.isfinite(reported) & (reported > 0)
    return np.where(usable, np.fmax(reported, REPORTED_DEPTH_SIGMA_FLOOR * prior), prior)


BEYOND_SURFACE_SIGMAS = 3.0
"""A depth farther than the surface behind its pixel by more than this many σ (the options'
σ(z) at that surface) is no reading of the ball nor of the surface."""


def beyond_surface(depth: np.ndarray, background: np.ndarray, options: SmootherOptions) -> np.ndarray:
    """Which depths lie behind the court surface their ray meets first, beyond its noise.

    The ball is in front of that surface and a sensor that loses the ball reads the surface
    (a bleed), so a reading far behind it is neither: a sensor's "no data" value (65.535 m from
    16-bit millimetres), a match through a glass wall, a reflection.  σ is taken at the surface,
    not at the reading: σ(z) = a + b·z² at a reading of 65 m is 17 m and would let the reading
    through any gate.  No surface behind the pixel (NaN) rules nothing out."""
    sigma = options.depth_sigma_base + options.depth_sigma_per_m2 * background**2
    return np.asarray(depth > background + BEYOND_SURFACE_SIGMAS * sigma)  # False where either is NaN


MIN_DEPTHS_FOR_RANGE = 5
"""A track (the batch) or window (online) with fewer used depths than this measures the range
of its detections without depth by their box size (``size_range``)."""


MIN_RANGE_FRACTION = 0.4
"""The ball is at least this fraction of the range its box size implies (boxes grow with blur and
halo, shrink only under occlusion)."""


BOX_SIDE_SLACK_PX = 1.0
"""px added to a box's smaller side before it bounds the range: a box of a far ball is a few
pixels, and its noise and rounding (±1 px) can make it smaller than the ball."""


def box_min_depth(box_min: float, focal: float, radius: float) -> float:
    """The least camera depth (m) of a ball whose box's smaller side is ``box_min`` px (0 for an
    unknown box): ``MIN_RANGE_FRACTION`` of the range the box implies, the side taken
    ``BOX_SIDE_SLACK_PX`` larger."""
    if not (isfinite(box_min) and box_min > 0):
        return 0.0
    return MIN_RANGE_FRACTION * focal * 2.0 * radius / (box_min + BOX_SIDE_SLACK_PX)


def size_range(
    diameter_px: np.ndarray | float, focal: float, radius: float, options: SmootherOptions
) -> tuple[np.ndarray, np.ndarray]:
    """The depth of the ball's near surface that its apparent diameter implies (Z ≈ f·2r/d,
    depth Z − r) and its σ (``size_range_sigma_relative`` of Z, plus ``depth_sigma_base``):
    NaN where the diameter is unknown or not positive, or the option is None.  Weak (boxes are
    noisy, halo and occlusion change them), but it removes the along-ray ambiguity that pixels
    and a loose motion model leave a track without depth."""
    diameter = np.asarray(diameter_px, dtype=float)
    relative = options.size_range_sigma_relative
    usable = np.isfinite(diameter) & (diameter > 0) & (relative is not None)
    with np.errstate(divide="ignore", invalid="ignore"):
        z = np.where(usable, focal * 2.0 * radius / np.where(usable, diameter, 1.0), np.nan)
    sigma = (relative or 0.0) * z + options.depth_sigma_base
    return z - radius, sigma


def prepare_measurements(
    detections: Detections,
    scene: Scene,
    options: SmootherOptions,
    surface_behind: Callable[[float, float], float] | None = None,
) -> Measurements:
    """Undistorted pixels, σs, the court surface behind each detection, and the depths the
    smoothers may use (those behind that surface dropped: ``without_depths_beyond``).

    ``surface_behind``: the surface's z-depth behind one undistorted pixel (``camera.PixelBackground``),
    asked only for the detections with a depth, in place of the scene's planes (a stream's
    few detections a frame, where the per-pixel path is the cheaper one).
    """
    u, v = undistort_pixels(scene.camera, detections.u, detections.v)
    box = np.fmax(detections.w, detections.h)
    box = np.where(np.isfinite(box), box, 0.0)
    pixel_sigma = np.hypot(options.pixel_sigma, options.pixel_sigma_per_box_px * box)
    depth = np.where(detections.has_depth, detections.depth, np.nan)
    depth_sigma = measurement_depth_sigma(detections, depth, options)
    if surface_behind is not None:
        background = np.array([
            surface_behind(pixel_u, pixel_v) if isfinite(value) else nan
            for pixel_u, pixel_v, value in zip(u.tolist(), v.tolist(), depth.tolist(), strict=True)
        ], dtype=float)  # fmt: skip
    elif scene.planes:
        background = background_depth(scene, u, v)
    else:
        background = np.full(len(detections), np.nan)
    # (np.stack and np.column_stack cost more than the rest of a frame's few rows together.)
    count = len(detections)
    box_wh = np.empty((count, 2))
    box_wh[:, 0], box_wh[:, 1] = detections.w, detections.h
    uv = np.empty((count, 2))
    uv[:, 0], uv[:, 1] = u, v
    meas = Measurements(
        row=np.arange(count),
        frame=np.asarray(detections.frame),
        t=np.asarray(detections.t, dtype=float),
        uv=uv,
        depth=depth,
        pixel_sigma=pixel_sigma,
        depth_sigma=depth_sigma,
        conf=np.asarray(detections.conf, dtype=float),
        background=background,
        box_wh=box_wh,
    )
    return without_depths_beyond(meas, background, options) if scene.planes or surface_behind else meas


def without_depths_beyond(meas: Measurements, surface: np.ndarray, options: SmootherOptions) -> Measurements:
    """``meas`` with the depths that lie behind ``surface`` (z-depth per row, NaN: none) beyond
    its noise (``beyond_surface``) dropped: NaN, and flagged in ``depth_discarded``."""
    discarded = beyond_surface(meas.depth, surface, options)
    if not discarded.any():
        return meas
    return replace(
        meas,
        depth=np.where(discarded, np.nan, meas.depth),
        depth_sigma=np.where(discarded, np.nan, meas.depth_sigma),
        depth_discarded=discarded,
    )


def frame_times(
    frames: np.ndarray, measured_frames: np.ndarray, measured_t: np.ndarray, fps: float
) -> np.ndarray:
    """A time for every frame: measured timestamps where there are some, else interpolated.

    Outside the measured range the camera's nominal frame period extends the timeline.
    """
    order = np.argsort(measured_frames, kind="stable")
    unique_frames, first = np.unique(measured_frames[order], return_index=True)
    unique_t = measured_t[order][first]
    if unique_frames.size == 0:
        return frames / fps
    if unique_frames.size == 1:
        return unique_t[0] + (frames - unique_frames[0]) / fps
    t = np.interp(frames, unique_frames, unique_t)
    before = frames < unique_frames[0]
    after = frames > unique_frames[-1]
    t[before] = unique_t[0] + (frames[before] - unique_frames[0]) / fps
    t[after] = unique_t[-1] + (frames[after] - unique_frames[-1]) / fps
    return t
