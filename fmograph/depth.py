"""Robust depth of the ball inside a detection box, with a per-sample σ.

The paper reads the depth image at the box centre.  For a 57 mm ball a few
pixels wide that pixel is often the wall behind it (the stereo matcher fattens
the background, or the ball moved too fast to be matched at all), which puts
the ball metres too far.  ``method="cluster"`` instead groups the valid depths
in the box into depth clusters and keeps the *nearest cluster whose depth is
consistent with the box's pixel size*: a ball of radius r at z-depth Z looks
``f·r/Z`` pixels wide, so a cluster far behind the ball would need a much
larger ball to fill the box and is rejected.

Both methods return the **surface** z-depth (the same meaning as
``Detections.depth``): the z-depth of the ball's visible near surface on the
ray through the box centre.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Literal

import numpy as np

from fmograph.camera import apparent_radius_px
from fmograph.model import Scene

DepthMethod = Literal["cluster", "centre"]
DEPTH_METHODS: tuple[str, ...] = ("cluster", "centre")


@dataclass(frozen=True)
class StereoNoise:
    """Per-pixel depth noise of a stereo camera: σ(z) = a + b·z² (metres).

    The quadratic term is the stereo disparity error (σ_z ≈ z²·σ_d / (f·B)); the
    defaults are a ZED 2i's at HD720 (f ≈ 530 px, B = 0.12 m, σ_d ≈ 0.16 px), the same
    as the simulator's sensor (:class:`fmograph.sim.sensor.DepthModel`).
    The matcher's window correlates neighbouring pixels, so averaging a cluster does
    not shrink the stereo error by √n: ``correlation_px`` is the correlation's
    (Gaussian) scale, one independent depth per 4π·correlation_px² pixels (≈ 28 px²
    at 1.5 px, i.e. a ball under ~6 px across holds *one* independent depth, however
    many of its pixels are valid), and ``independent_pixels`` caps the count for a
    large ball (the matcher's errors are also correlated across the whole blob).
    """

    a: float = 0.003
    b: float = 0.0025
    independent_pixels: int = 4
    correlation_px: float = 1.5

    def sigma(self, depth: np.ndarray) -> np.ndarray:
        return self.a + self.b * np.asarray(depth, float) ** 2

    def independent_samples(self, valid_pixels: int) -> float:
        """How many independent depth errors ``valid_pixels`` neighbouring pixels hold (≥ 1)."""
        cell = 4.0 * np.pi * self.correlation_px**2
        count = valid_pixels / cell if cell > 0 else float(valid_pixels)
        return float(np.clip(count, 1.0, max(min(valid_pixels, self.independent_pixels), 1)))


@dataclass(frozen=True)
class ClusterOptions:
    """Tuning of the cluster method (see :func:`sample_depth`)."""

    size_tolerance: float = 1.6  # measured / expected image radius must lie in [1/tol, tol]
    min_depth: float = 0.1
    max_depth: float = 40.0
    min_pixels: int = 3
    min_ball_fraction: float = 0.15  # of the ball's expected pixels inside the box
    background_sigmas: float = 2.0  # a cluster this close (in σ) to the static surface behind is that surface


class DepthBackground:
    """The static depth behind a moving ball: the per-pixel median of recent depth frames.

    Every ``every``-th frame pushed is kept, the last ``keep`` of them.  A ball that
    moves never holds a pixel in most of them, so the median shows the wall, floor
    or (slow) player there.  :func:`sample_depth` uses it to reject a depth cluster
    that is just that surface: a ball too small or too fast for the stereo matcher
    leaves the wall's depth on its pixels, and near the far wall its size alone
    cannot tell the two apart.
    """

    def __init__(self, every: int = 2, keep: int = 9) -> None:
        if every < 1 or keep < 1:
            raise ValueError("every and keep must be positive")
        self.every, self.keep = every, keep
        self._frames: list[np.ndarray] = []
        self._pushed = 0

    def push(self, depth: np.ndarray | None) -> None:
        if depth is None:
            return
        if self._pushed % self.every == 0:
            self._frames.append(np.asarray(depth, dtype=np.float32))
            del self._frames[: -self.keep]
        self._pushed += 1

    def crop(self, y0: int, y1: int, x0: int, x1: int) -> np.ndarray | None:
        """Median depth of a region (NaN where never valid); None until three frames are kept."""
        if len(self._frames) < 3:
            return None
        stack = np.stack([frame[y0:y1, x0:x1] for frame in self._frames])
        return nanmedian_first_axis(np.where(valid_depth_mask(stack), stack, np.nan))


def nanmedian_first_axis(stack: np.ndarray) -> np.ndarray:
    """``np.nanmedian(stack, axis=0)`` (NaN where a pixel has no value), the same numbers ~4×
    faster: for the few frames of a small crop numpy takes its masked-array path."""
    ordered = np.sort(stack, axis=0)  # NaN sorts last
    count = np.count_nonzero(~np.isnan(stack), axis=0)
    last = stack.shape[0] - 1
    low = np.take_along_axis(ordered, np.maximum((count - 1) // 2, 0)[None], axis=0)[0]
    high = np.take_along_axis(ordered, np.minimum(count // 2, last)[None], axis=0)[0]
    median = (low + high) / np.asarray(2, dtype=stack.dtype)
    median[count == 0] = np.nan
    return median


def valid_depth_mask(depth: np.ndarray, min_depth: float = 0.1, max_depth: float = 40.0) -> np.ndarray:
    """Pixels holding a usable depth: finite and inside (min_depth, max_depth); 0, NaN and ±inf are holes."""
    with np.errstate(invalid="ignore"):
        return np.isfinite(depth) & (depth > min_depth) & (depth < max_depth)


def sample_depth(
    depth_image: np.ndarray,
    u: np.ndarray,
    v: np.ndarray,
    w: np.ndarray,
    h: np.ndarray,
    scene: Scene,
    method: DepthMethod = "cluster",
    *,
    noise: StereoNoise | None = None,
    options: ClusterOptions | None = None,
    radius_px: np.ndarray | None = None,
    background: DepthBackground | np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Surface z-depth and its 1-σ for each box (u, v = centre, w, h = size, pixels of depth_image).

    ``method="centre"`` is the paper's rule: the depth pixel under the box centre
    (whatever it shows), σ from the stereo model.  ``method="cluster"`` keeps
    the ball's own depth cluster (module docstring) and corrects each of its
    pixels for the sphere's curvature, so the result is the near-surface depth
    at the centre rather than a mean over the cap.  Boxes with no usable depth
    get NaN (depth and σ); the caller counts them.

    ``radius_px`` is the ball's measured image radius when the detector knows it
    (the width across a motion streak); by default, and where it is NaN, half
    the box's short side less half a pixel, which a diagonal streak's box still
    overstates.
    """
    if method not in DEPTH_METHODS:
        raise ValueError(f"unknown depth method {method!r}; expected one of {', '.join(DEPTH_METHODS)}")
    depth_image = np.asarray(depth_image, dtype=float)
    if depth_image.ndim != 2:
        raise ValueError(f"depth image must be 2-D, got shape {depth_image.shape}")
    u, v, w, h = (np.atleast_1d(np.asarray(a, float)) for a in (u, v, w, h))
    u, v, w, h = np.broadcast_arrays(u, v, w, h)
    # A box drawn around an anti-aliased ball spans about its diameter plus one pixel.
    from_box = np.maximum(0.5 * (np.minimum(w, h) - 1.0), 0.5)
    if radius_px is None:
        radius_px = from_box
    radius_px = np.broadcast_to(np.asarray(radius_px, float), u.shape)
    radius_px = np.where(np.isfinite(radius_px) & (radius_px > 0), radius_px, from_box)
    noise = noise or StereoNoise()
    options = options or ClusterOptions()
    if method == "centre":
        return _sample_centre(depth_image, u, v, noise, options)
    depth = np.full(u.shape, np.nan)
    sigma = np.full(u.shape, np.nan)
    for i in range(u.shape[0]):
        depth[i], sigma[i] = _sample_cluster(
            depth_image, u[i], v[i], w[i], h[i], radius_px[i], scene, noise, options, background
        )
    return depth, sigma


def _sample_centre(
    depth_image: np.ndarray, u: np.ndarray, v: np.ndarray, noise: StereoNoise, options: ClusterOptions
) -> tuple[np.ndarray, np.ndarray]:
    height, width = depth_image.shape
    depth = np.full(u.shape, np.nan)
    finite = np.isfinite(u) & np.isfinite(v)
    col = np.full(u.shape, -1, dtype=np.int64)
    row = np.full(u.shape, -1, dtype=np.int64)
    col[finite] = np.floor(u[finite]).astype(np.int64)  # pixel i covers [i, i+1)
    row[finite] = np.floor(v[finite]).astype(np.int64)
    inside = finite & (col >= 0) & (col < width) & (row >= 0) & (row < height)
    values = depth_image[row[inside], col[inside]]
    good = valid_depth_mask(values, options.min_depth, options.max_depth)
    depth[np.flatnonzero(inside)[good]] = values[good]
    return depth, noise.sigma(depth)


def _sample_cluster(
    depth_image: np.ndarray,
    u: float,
    v: float,
    w: float,
    h: float,
    measured_radius: float,
    scene: Scene,
    noise: StereoNoise,
    options: ClusterOptions,
    background: DepthBackground | np.ndarray | None = None,
) -> tuple[float, float]:
    if not all(np.isfinite((u, v, w, h, measured_radius))) or w <= 0 or h <= 0 or measured_radius <= 0:
        return np.nan, np.nan
    height, width = depth_image.shape
    x0, x1 = max(int(np.floor(u - w / 2)), 0), min(int(np.ceil(u + w / 2)), width)
    y0, y1 = max(int(np.floor(v - h / 2)), 0), min(int(np.ceil(v + h / 2)), height)
    if x1 <= x0 or y1 <= y0:
        return np.nan, np.nan
    patch = depth_image[y0:y1, x0:x1]
    rows, cols = np.nonzero(valid_depth_mask(patch, options.min_depth, options.max_depth))
    if rows.size < options.min_pixels:
        return np.nan, np.nan
    values = patch[rows, cols]
    order = np.argsort(values)
    values, rows, cols = values[order], rows[order], cols[order]
    if isinstance(background, DepthBackground):
        behind = background.crop(y0, y1, x0, x1)
    elif background is not None:
        behind = np.asarray(background, float)[y0:y1, x0:x1]
    else:
        behind = None
    ball_radius = scene.ball.radius
    # Within one surface the sorted depths are dense; a jump wider than the ball's own
    # depth extent and the stereo noise marks the next surface behind it.
    gap_limit = np.maximum(2.0 * ball_radius, 2.0 * noise.sigma(values[:-1]))
    starts = np.concatenate([[0], np.flatnonzero(np.diff(values) > gap_limit) + 1, [values.size]])
    box_area = (x1 - x0) * (y1 - y0)
    for start, stop in itertools.pairwise(starts):
        cluster = values[start:stop]
        typical = float(np.median(cluster))
        radius_px = float(apparent_radius_px(scene, typical))
        expected_pixels = min(np.pi * radius_px**2, box_area)
        if cluster.size < max(options.min_pixels, options.min_ball_fraction * expected_pixels):
            continue
        ratio = measured_radius / radius_px
        if not 1.0 / options.size_tolerance <= ratio <= options.size_tolerance:
            continue
        # Pixel centres relative to the ball centre, in ball radii.
        du = (x0 + cols[start:stop] + 0.5) - u
        dv = (y0 + rows[start:stop] + 0.5) - v
        rho_squared = (du**2 + dv**2) / radius_px**2
        on_cap = rho_squared < 1.0
        # The ball's own depth lies on its disc.  A ring of wall around a hole where the
        # stereo matcher lost the ball is not the ball, however plausible its size.
        needed = max(1, min(options.min_pixels, round(options.min_ball_fraction * 2.0 * expected_pixels)))
        if np.count_nonzero(on_cap) < needed:
            continue
        if behind is not None:
            surface_behind = behind[rows[start:stop][on_cap], cols[start:stop][on_cap]]
            if np.any(np.isfinite(surface_behind)):
                static = float(np.median(surface_behind[np.isfinite(surface_behind)]))
                margin = options.background_sigmas * float(noise.sigma(static))
                if np.median(cluster[on_cap]) > static - margin:
                    continue  # the surface behind the ball, seen where the ball left no depth
        # A pixel at ρ ball radii from the centre sees the sphere r·(1 − √(1−ρ²)) deeper.
        corrected = cluster[on_cap] - ball_radius * (1.0 - np.sqrt(1.0 - rho_squared[on_cap]))
        surface = float(np.median(corrected))
        spread = 1.4826 * float(np.median(np.abs(corrected - surface)))
        independent = noise.independent_samples(corrected.size)
        stereo = float(noise.sigma(surface)) / np.sqrt(independent)
        return surface, max(stereo, spread / np.sqrt(independent))
    return np.nan, np.nan
