"""From a Scene and detections to the objects the factors need: model, camera rig, planes, σs."""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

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
    box_min: np.ndarray | None = None
    """The box's smaller side (px, NaN unknown): ≈ the ball's diameter even when blurred."""
    depth_discarded: np.ndarray | None = None
    """Rows whose reported depth lies behind the court surface (``beyond_surface``): NaN in
    ``depth``, counted as a dropped depth (the pixel is kept); None: no such row."""

    def __len__(self) -> int:
        return int(self.row.shape[0])

    @property
    def has_depth(self) -> np.ndarray:
        return np.isfinite(self.depth)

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


def prepare_measurements(detections: Detections, scene: Scene, options: SmootherOptions) -> Measurements:
    """Undistorted pixels, σs, the court surface behind each detection, and the depths the
    smoothers may use (those behind that surface dropped: ``without_depths_beyond``)."""
    u, v = undistort_pixels(scene.camera, detections.u, detections.v)
    box = np.fmax(detections.w, detections.h)
    box = np.where(np.isfinite(box), box, 0.0)
    pixel_sigma = np.hypot(options.pixel_sigma, options.pixel_sigma_per_box_px * box)
    depth = np.where(detections.has_depth, detections.depth, np.nan)
    depth_sigma = measurement_depth_sigma(detections, depth, options)
    background = background_depth(scene, u, v) if scene.planes else np.full(len(detections), np.nan)
    meas = Measurements(
        row=np.arange(len(detections)),
        frame=np.asarray(detections.frame),
        t=np.asarray(detections.t, dtype=float),
        uv=np.stack([u, v], axis=1),
        depth=depth,
        pixel_sigma=pixel_sigma,
        depth_sigma=depth_sigma,
        conf=np.asarray(detections.conf, dtype=float),
        background=background,
        box_min=np.fmin(np.asarray(detections.w, float), np.asarray(detections.h, float)),
    )
    return without_depths_beyond(meas, background, options) if scene.planes else meas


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
