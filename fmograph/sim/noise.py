"""A detector-noise model: what a YOLO-style ball detector plus ZED depth would report for a shot.

Per frame, from the true flight (mid-exposure instant t_k = k/fps, exposure ``shot.exposure``):

* **Streak.**  The ball's disc is swept over the exposure; the box is the bounding box of that
  sweep (so a bounce inside the exposure gives a box centre off the path), the streak length is
  the projected path length in pixels.
* **Misses.**  A ball in view is detected with probability
  ``(1 − miss_rate) · blur · size · cover`` where ``blur = 1 / (1 + (streak/blur_half_px)^blur_power)``,
  ``size = 1 / (1 + (small_radius_px/radius_px)^small_power)`` and ``cover = (1 − hidden)^occlusion_power``
  (``hidden`` = share of the disc behind the player; never detected beyond ``full_occlusion``).
* **Occlusion.**  A partly hidden ball is reported at the centroid of its visible part (biased
  towards the uncovered side) with a box shrunk by √(1 − hidden).
* **Pixel noise.**  Student-t (``pixel_dof`` ≈ 3: heavy tails) with scale ``pixel_sigma`` across the
  streak and ``pixel_sigma + pixel_sigma_per_streak_px · streak`` along it.
* **False positives.**  Clutter: Poisson(``clutter_rate``) boxes per frame anywhere in the image;
  distractors: Poisson(``distractor_rate``) per in-view frame within ``distractor_radius_px`` of
  the ball.  Their depth is the court surface at their pixel (plus noise), or missing.
* **Depth.**  Of the true detections, ``depth_missing`` have none (NaN) — with
  ``depth_dropout="sensor"`` instead as many as the renderer's stereo sensor loses
  (:class:`fmograph.sim.sensor.DepthModel`: every ball under ``ball_min_diameter_px``, else
  ``ball_dropout_base + ball_dropout_per_blur · streak / diameter``, at most ``ball_dropout_max``),
  so depth is rare at the far end of the court and on fast shots; of the rest, ``depth_bleed``
  report the court surface behind the ball along its ray (the stereo matcher "sees through" a
  few-pixel ball); the others ``camera.surface_depth`` of the true centre plus Gaussian noise with
  σ_z = depth_sigma_a + depth_sigma_b·z².  With ``report_depth_sigma`` each row with a depth
  reports that σ model evaluated at the depth it measured (``Detections.depth_sigma``), as a
  sensor would: it cannot know that a bled depth is the wall.

Labels per row say whether it is the true ball and whether its depth is a bleed outlier
(``depth_outlier`` is only ever True on true-ball rows: a false positive is flagged by
``is_true = False``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from fmograph.camera import apparent_radius_px, project, surface_depth
from fmograph.model import Detections, Scene
from fmograph.sim.court import background_depth, depth_behind
from fmograph.sim.scenarios import SimulatedShot
from fmograph.sim.sensor import DepthModel

BALL, CLUTTER, DISTRACTOR = "ball", "clutter", "distractor"
_EXPOSURE_SAMPLES = 9
DEPTH_DROPOUTS: tuple[str, ...] = ("uniform", "sensor")


@dataclass(frozen=True)
class NoiseParams:
    """The detector-noise model's knobs (see the module docstring for how each is used)."""

    miss_rate: float = 0.03
    blur_half_px: float = 40.0
    blur_power: float = 2.0
    small_radius_px: float = 1.0
    small_power: float = 4.0
    full_occlusion: float = 0.85
    occlusion_power: float = 1.0
    pixel_sigma: float = 0.8
    pixel_sigma_per_streak_px: float = 0.05
    pixel_dof: float = 3.0
    box_sigma_px: float = 0.5
    clutter_rate: float = 0.05
    distractor_rate: float = 0.03
    distractor_radius_px: tuple[float, float] = (10.0, 60.0)
    false_box_px: tuple[float, float] = (4.0, 14.0)
    false_conf: tuple[float, float] = (0.1, 0.7)
    depth_missing: float = 0.25
    depth_bleed: float = 0.07
    depth_sigma_a: float = 0.01
    depth_sigma_b: float = 0.003
    false_depth_missing: float = 0.25
    depth_dropout: Literal["uniform", "sensor"] = "uniform"
    sensor: DepthModel = field(default_factory=DepthModel)
    """The stereo sensor whose small-ball dropout ``depth_dropout="sensor"`` follows."""
    report_depth_sigma: bool = False
    """Fill ``Detections.depth_sigma`` (σ_z at each measured depth); False: leave it None, so the
    smoother uses its own σ(z).  Off by default: with it ``bench/bench_batch.py --seeds 10`` trades
    scenario 2's wrong-basin runs (median 10.2 → 6.5 cm) for ~1 cm worse medians in 1 and 3."""

    def __post_init__(self) -> None:
        if self.depth_dropout not in DEPTH_DROPOUTS:
            raise ValueError(f"depth_dropout must be one of {', '.join(DEPTH_DROPOUTS)}")
        for name in ("miss_rate", "full_occlusion", "depth_missing", "depth_bleed", "false_depth_missing"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must lie in [0, 1]")
        for name in ("blur_half_px", "small_power", "blur_power", "pixel_dof"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive")
        for name in ("small_radius_px", "pixel_sigma", "pixel_sigma_per_streak_px", "box_sigma_px",
                     "clutter_rate", "distractor_rate", "depth_sigma_a", "depth_sigma_b", "occlusion_power"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be non-negative")


@dataclass(frozen=True)
class DetectionLabels:
    """Ground truth per detection row, and counts of what the detector did not report."""

    is_true: np.ndarray
    depth_outlier: np.ndarray
    source: np.ndarray
    counts: dict[str, int] = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.is_true.shape[0])


def depth_sigma(params: NoiseParams, depth: np.ndarray) -> np.ndarray:
    """1-σ of the depth noise (m) at z-depth ``depth``."""
    depth = np.asarray(depth, dtype=float)
    return params.depth_sigma_a + params.depth_sigma_b * depth**2


def depth_missing_probability(
    params: NoiseParams, streak_px: np.ndarray, radius_px: np.ndarray
) -> np.ndarray:
    """Per frame, the probability that a true detection has no depth (see the module docstring)."""
    streak_px, radius_px = np.broadcast_arrays(np.asarray(streak_px, float), np.asarray(radius_px, float))
    if params.depth_dropout == "uniform":
        return np.full(streak_px.shape, params.depth_missing)
    sensor = params.sensor
    diameter = 2.0 * radius_px
    with np.errstate(invalid="ignore", divide="ignore"):
        blur = streak_px / diameter
        blurred = sensor.ball_dropout_base + sensor.ball_dropout_per_blur * blur
        blurred = np.minimum(blurred, sensor.ball_dropout_max)
        too_small = ~(diameter >= sensor.ball_min_diameter_px)  # NaN (out of view) counts as too small
    return np.where(too_small, 1.0, blurred)


def detection_probability(
    params: NoiseParams, streak_px: np.ndarray, radius_px: np.ndarray, hidden: np.ndarray
) -> np.ndarray:
    """Probability that the detector reports the ball, from blur, apparent size and occlusion."""
    streak_px, radius_px, hidden = np.broadcast_arrays(
        np.asarray(streak_px, float), np.asarray(radius_px, float), np.asarray(hidden, float)
    )
    blur = 1.0 / (1.0 + (streak_px / params.blur_half_px) ** params.blur_power)
    with np.errstate(divide="ignore"):
        size = 1.0 / (1.0 + (params.small_radius_px / np.maximum(radius_px, 1e-12)) ** params.small_power)
    cover = np.clip(1.0 - hidden, 0.0, 1.0) ** params.occlusion_power
    probability = (1.0 - params.miss_rate) * blur * size * cover
    return np.where(hidden >= params.full_occlusion, 0.0, probability)


@dataclass(frozen=True)
class _Sweep:
    """The ball's image over each frame's exposure."""

    box_centre: np.ndarray  # (N, 2)
    box_size: np.ndarray  # (N, 2)
    streak_px: np.ndarray  # (N,)
    streak_direction: np.ndarray  # (N, 2) unit
    radius_px: np.ndarray  # (N,)
    centre_px: np.ndarray  # (N, 2) projection of the centre at mid-exposure


def exposure_sweep(shot: SimulatedShot, samples: int = _EXPOSURE_SAMPLES) -> _Sweep:
    """Bounding box, streak length and direction of the ball's image over each frame's exposure."""
    scene, flight = shot.scene, shot.flight
    swept = flight.exposure_positions(shot.exposure, samples)
    u, v, z = project(scene, swept.reshape(-1, 3))
    shape = (len(flight), samples)
    u, v, z = u.reshape(shape), v.reshape(shape), z.reshape(shape)
    radius = apparent_radius_px(scene, np.where(z > 0, z, np.nan))
    with np.errstate(invalid="ignore"):
        low_u, high_u = np.min(u - radius, axis=1), np.max(u + radius, axis=1)
        low_v, high_v = np.min(v - radius, axis=1), np.max(v + radius, axis=1)
    path = np.sum(np.hypot(np.diff(u, axis=1), np.diff(v, axis=1)), axis=1)
    chord = np.stack([u[:, -1] - u[:, 0], v[:, -1] - v[:, 0]], axis=-1)
    norm = np.linalg.norm(chord, axis=1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        direction = np.where(norm > 1e-9, chord / norm, np.array([1.0, 0.0]))
    cu, cv, cz = project(scene, flight.position)
    return _Sweep(
        box_centre=np.stack([0.5 * (low_u + high_u), 0.5 * (low_v + high_v)], axis=-1),
        box_size=np.stack([high_u - low_u, high_v - low_v], axis=-1),
        streak_px=path,
        streak_direction=direction,
        radius_px=apparent_radius_px(scene, np.where(cz > 0, cz, np.nan)),
        centre_px=np.stack([cu, cv], axis=-1),
    )


def _inside_image(scene: Scene, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    cam = scene.camera
    with np.errstate(invalid="ignore"):
        return (u >= 0) & (u <= cam.width - 1) & (v >= 0) & (v <= cam.height - 1)


def detections_from_truth(
    shot: SimulatedShot, params: NoiseParams | None = None, seed: int = 0
) -> tuple[Detections, DetectionLabels]:
    """Noisy detections of a simulated shot (rows sorted by frame) and their ground-truth labels."""
    params = params or NoiseParams()
    rng = np.random.default_rng([int(seed), 0xD7EC7])
    scene, flight = shot.scene, shot.flight
    n = len(flight)
    sweep = exposure_sweep(shot)
    hidden = shot.occluded_fraction
    in_view = shot.in_view & np.isfinite(sweep.radius_px)

    # Every random draw is made for every frame, so changing one knob does not reshuffle the others.
    detect_draw = rng.random(n)
    noise_along = rng.standard_t(params.pixel_dof, n)
    noise_across = rng.standard_t(params.pixel_dof, n)
    box_noise = rng.normal(0.0, params.box_sigma_px, (n, 2))
    depth_kind_draw = rng.random(n)
    depth_noise = rng.standard_normal(n)
    conf_noise = rng.normal(0.0, 0.05, n)

    probability = detection_probability(params, sweep.streak_px, sweep.radius_px, hidden)
    probability = np.where(in_view, probability, 0.0)
    detected = detect_draw < probability

    # Box centre: the sweep's box, shifted to the visible part's centroid when partly hidden.
    occlusion_shift = np.where((hidden > 0)[:, None], shot.visible_centre - sweep.centre_px, 0.0)
    centre = sweep.box_centre + np.nan_to_num(occlusion_shift)
    along_sigma = params.pixel_sigma + params.pixel_sigma_per_streak_px * sweep.streak_px
    direction = sweep.streak_direction
    across = np.stack([-direction[:, 1], direction[:, 0]], axis=-1)
    centre = (
        centre
        + (along_sigma * noise_along)[:, None] * direction
        + (params.pixel_sigma * noise_across)[:, None] * across
    )
    size = sweep.box_size * np.sqrt(np.clip(1.0 - hidden, 0.0, 1.0))[:, None] + box_noise
    size = np.maximum(size, 1.0)
    left_image = detected & ~_inside_image(scene, centre[:, 0], centre[:, 1])
    detected &= ~left_image

    true_surface = surface_depth(scene, flight.position)
    behind = depth_behind(scene, flight.position)
    missing_probability = depth_missing_probability(params, sweep.streak_px, sweep.radius_px)
    missing = depth_kind_draw < missing_probability
    bleed_threshold = missing_probability + (1.0 - missing_probability) * params.depth_bleed
    bleed = ~missing & (depth_kind_draw < bleed_threshold)
    clean_depth = true_surface + depth_sigma(params, true_surface) * depth_noise
    bleed_depth = behind + depth_sigma(params, behind) * depth_noise
    depth = np.where(missing, np.nan, np.where(bleed, bleed_depth, clean_depth))
    relative = probability / max(1.0 - params.miss_rate, 1e-12)
    conf = np.clip(0.3 + 0.65 * relative + conf_noise, 0.05, 0.99)

    rows = np.flatnonzero(detected)
    columns: dict[str, list[np.ndarray]] = {
        name: [] for name in ("frame", "u", "v", "w", "h", "conf", "depth", "is_true", "outlier", "source")
    }

    def add(frame: np.ndarray, u: np.ndarray, v: np.ndarray, w: np.ndarray, h: np.ndarray, c: np.ndarray,
            d: np.ndarray, is_true: bool, outlier: np.ndarray, source: str) -> None:
        for name, values in (("frame", frame), ("u", u), ("v", v), ("w", w), ("h", h), ("conf", c),
                             ("depth", d), ("outlier", outlier)):
            columns[name].append(np.asarray(values))
        columns["is_true"].append(np.full(len(frame), is_true))
        columns["source"].append(np.full(len(frame), source, dtype=object))

    add(rows, centre[rows, 0], centre[rows, 1], size[rows, 0], size[rows, 1], conf[rows], depth[rows],
        True, bleed[rows], BALL)

    clutter_frames = np.repeat(np.arange(n), rng.poisson(params.clutter_rate, n))
    cam = scene.camera
    cu = rng.uniform(0.0, cam.width - 1, clutter_frames.size)
    cv = rng.uniform(0.0, cam.height - 1, clutter_frames.size)
    add(clutter_frames, cu, cv, *_false_boxes(rng, params, clutter_frames.size),
        _false_depth(rng, params, scene, cu, cv), False, np.zeros(clutter_frames.size, bool), CLUTTER)

    view_frames = np.flatnonzero(in_view)
    distractor_frames = np.repeat(view_frames, rng.poisson(params.distractor_rate, view_frames.size))
    radius = rng.uniform(*params.distractor_radius_px, distractor_frames.size)
    angle = rng.uniform(0.0, 2 * np.pi, distractor_frames.size)
    du = sweep.centre_px[distractor_frames, 0] + radius * np.cos(angle)
    dv = sweep.centre_px[distractor_frames, 1] + radius * np.sin(angle)
    inside = _inside_image(scene, du, dv)
    distractor_frames, du, dv = distractor_frames[inside], du[inside], dv[inside]
    add(distractor_frames, du, dv, *_false_boxes(rng, params, distractor_frames.size),
        _false_depth(rng, params, scene, du, dv), False, np.zeros(distractor_frames.size, bool), DISTRACTOR)

    merged = {name: np.concatenate(values) for name, values in columns.items()}
    # Rows of one frame come in random order, so "the first row" is not a hint.
    order = np.lexsort((rng.random(merged["frame"].size), merged["frame"]))
    merged = {name: values[order] for name, values in merged.items()}
    frame = merged["frame"].astype(np.int64)
    measured = merged["depth"]
    detections = Detections(
        frame=frame,
        t=flight.t[frame],
        u=merged["u"],
        v=merged["v"],
        w=merged["w"],
        h=merged["h"],
        conf=merged["conf"],
        depth=measured,
        depth_sigma=np.where(np.isfinite(measured), depth_sigma(params, measured), np.nan)
        if params.report_depth_sigma
        else None,
    )
    # frames_missed counts every in-view frame without a ball row (fully hidden ones included).
    counts = {
        "frames": n,
        "frames_in_view": int(np.sum(in_view)),
        "frames_out_of_view": int(np.sum(~in_view)),
        "frames_fully_hidden": int(np.sum(in_view & (hidden >= params.full_occlusion))),
        "frames_missed": int(np.sum(in_view & ~detected & ~left_image)),
        "detections_off_image": int(np.sum(left_image)),
        "true_detections": int(rows.size),
        "true_depth_missing": int(np.sum(missing[rows])),
        "true_depth_bleed": int(np.sum(bleed[rows])),
        "clutter": int(np.sum(merged["source"] == CLUTTER)),
        "distractors": int(np.sum(merged["source"] == DISTRACTOR)),
        "distractors_off_image": int(np.sum(~inside)),
    }
    labels = DetectionLabels(
        is_true=_frozen(merged["is_true"].astype(bool)),
        depth_outlier=_frozen(merged["outlier"].astype(bool)),
        source=_frozen(merged["source"].astype(object)),
        counts=counts,
    )
    return detections, labels


def _frozen(array: np.ndarray) -> np.ndarray:
    array.setflags(write=False)
    return array


def _false_boxes(
    rng: np.random.Generator, params: NoiseParams, count: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    w = rng.uniform(*params.false_box_px, count)
    h = w * rng.uniform(0.7, 1.4, count)
    conf = rng.uniform(*params.false_conf, count)
    return w, h, conf


def _false_depth(rng: np.random.Generator, params: NoiseParams, scene: Scene, u: np.ndarray,
                 v: np.ndarray) -> np.ndarray:
    surface = background_depth(scene, u, v)
    noisy = surface + depth_sigma(params, surface) * rng.standard_normal(u.size)
    return np.where(rng.random(u.size) < params.false_depth_missing, np.nan, noisy)
