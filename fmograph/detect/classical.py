"""Classical ball detector (OpenCV, no weights): background difference, blob filters, streak-aware refine.

1. **Background** — a per-pixel temporal median of key frames (every
   ``key_stride``-th frame) within ±``background_window`` frames, *looking
   ahead* as well as back, rebuilt every ``model_stride`` frames.  A ball moving
   more than its diameter every few frames never survives the median, and the first frames work as well as the
   rest (a learning-rate model such as MOG2 needs a warm-up and slowly absorbs
   a ball that hangs at its apex).  The median is computed on a downscaled
   *search image* for the whole frame and at full resolution only inside the
   regions of interest.  Each pixel's threshold is ``threshold_sigmas`` × its
   own median absolute deviation over the key frames (at least
   ``min_contrast`` and the frame-wide noise), so codec flicker on lines and
   lamps stays quiet; where that deviation is huge (a player keeps crossing),
   the frames ``motion_gap`` before and after stand in as the background.
2. **Search** — pixels whose largest channel difference exceeds the threshold
   are grouped into connected blobs on the search image (their outer contours'
   boxes).  Where a player keeps crossing, a ball in front of them merges into
   the player's own change; there a *three-frame* difference (the smallest of the
   changes from the median background and from the frames ``motion_gap`` before
   and after) also searches: a player's moving edge matches one of the three, the
   ball, gone from its place in both neighbours, matches none.  Its strongest
   ``three_frame_blobs`` blobs are refined on that difference alone, cut at half
   their peak.
3. **Refine** at full resolution in a box around each blob, with hysteresis
   (seeded by pixels above the threshold) so a faint streak keeps its ends; the
   pieces of a broken streak rejoin only if each has such a core, so noise specks
   beside a ball of a pixel or two do not widen it.
   Second moments give the axes: a ball of radius R smeared over a length L
   has variances R²/4 + L²/12 along and R²/4 across, so R and L come out of the
   eigenvalues.  The centre of an elongated blob is the midpoint of its extent
   along the major axis (the ball's mid-exposure position), not the centroid,
   which the background texture under the streak would bias.
4. **Filters and confidence** — the radius must match the ball at its depth
   (the depth image's ball cluster when there is one; at least the size it
   would have touching the surface behind it; else the scene's depth range),
   the streak must not be longer than the fastest ball could smear in one
   exposure, and the blob must fill its ellipse.  ``conf`` multiplies a size, a
   shape and a contrast score, each in [0, 1]; over a moving player a blob with
   no depth of its own (a hand, a shoe edge) keeps only ``moving_without_depth`` of it.
5. **Over the whole clip** — blobs that recur at the same place in other
   frames (``static_min_gap`` or more away) are penalised (the ball moves; lamps,
   codec artefacts and a slowly moving player's limbs do not), and each blob's
   colour change is scored
   against the one the ball's colour would cause (learnt from the confident
   blobs unless ``ball_rgb`` is given).
"""

from __future__ import annotations

import functools
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, replace

import cv2
import numpy as np
from scipy import ndimage

from fmograph.camera import apparent_radius_px
from fmograph.depth import DepthBackground, DepthMethod, sample_depth, valid_depth_mask
from fmograph.detect.base import (
    Candidate,
    DetectionBuilder,
    DetectionReport,
    Frame,
    FrameLike,
    iterate_frames,
    penalise_recurring,
    suppress_duplicates,
)
from fmograph.model import Detections, Scene

RADIUS_ALLOWANCE_PX = 0.4
# The median of max(|x₁|, |x₂|, |x₃|) for independent x ~ N(0, σ²) is 1.27σ: turns the
# channel-max differences used throughout into a per-channel σ.
CHANNEL_MAX_MEDIAN = 1.27


@dataclass(frozen=True)
class ClassicalOptions:
    """Knobs of :class:`ClassicalDetector`; the defaults suit a static RGB-D camera at 30-120 fps."""

    search_scale: int | None = None  # downscale factor of the search image; None: from the ball's size
    background_window: int = 20  # frames before and after that feed the median
    key_stride: int = 4  # every n-th frame is a key frame (median sample)
    model_stride: int = 8  # the median background is rebuilt every n frames (a multiple of key_stride)
    threshold_sigmas: float = 5.0
    min_contrast: float = 12.0  # grey levels
    min_depth: float = 0.5  # m, the nearest a ball can be (its largest apparent size)
    max_depth: float = 15.0  # m, the farthest (its smallest apparent size); a court is 12.2 m long
    radius_px_range: tuple[float, float] = (1.0, 60.0)  # used without a scene
    max_speed: float = 80.0  # m/s
    exposure: float | None = None  # s; None: half the frame period
    min_fill: float = 0.35  # the blob must fill this much of its stadium (tiny blobs are ragged)
    max_candidates: int = 5
    max_blobs: int = 40  # search blobs refined per frame, the largest first
    three_frame_blobs: int = 3  # three-frame search blobs refined per frame, the strongest first
    blobs_per_region: int = 3  # full-resolution blobs scored per refined region
    motion_gap: int = 2  # frames before/after that stand in for an unreliable background
    motion_threshold: float = 36.0  # the threshold there (grey levels)
    moving_without_depth: float = 0.5  # conf × this for a blob there with no depth of its own
    min_conf: float = 0.05
    static_penalty: float = 0.5  # conf ÷ (1 + penalty × frames with a blob at the same place)
    static_radius_px: float = 2.0
    static_window: int = 30
    static_min_gap: int = 8  # frames: nearer ones are the same pass of a slowly moving ball
    ball_rgb: tuple[float, float, float] | None = None  # None: learnt from the confident blobs
    colour_weight: float = 0.7  # 0 turns colour scoring off
    colour_min_conf: float = 0.45
    colour_min_blobs: int = 5
    depth_method: DepthMethod = "cluster"


class ClassicalDetector:
    """Background-difference ball detector (module docstring); a :class:`~fmograph.detect.base.Detector`."""

    def __init__(self, options: ClassicalOptions | None = None) -> None:
        self.options = options or ClassicalOptions()
        self.last_report = DetectionReport()
        self.last_ball_rgb: tuple[float, float, float] | None = None  # the colour used for scoring
        self._colours: dict[tuple[int, float, float], _BlobColour] = {}
        self._depth_background = DepthBackground()
        self._depth_seconds = 0.0

    def detect(self, frames: Iterable[FrameLike], *, scene: Scene | None = None) -> Detections:
        """Detect the ball in each frame; ``scene`` gives the camera (sizes, depth sampling)."""
        started = time.perf_counter()
        report = DetectionReport()
        builder = DetectionBuilder(report)
        self._colours = {}
        self._depth_background = DepthBackground()
        self._depth_seconds = 0.0
        stream: _BackgroundStream | None = None
        for frame in iterate_frames(frames):
            pushed = time.perf_counter()
            self._depth_background.push(frame.depth)
            self._depth_seconds += time.perf_counter() - pushed
            if stream is None:
                stream = _BackgroundStream(self.options, frame.rgb.shape[:2], scene)
            for ready, small, model in stream.push(frame):
                builder.add(ready, self._frame_candidates(ready, small, model, stream, scene, report))
        if stream is not None:
            for ready, small, model in stream.flush():
                builder.add(ready, self._frame_candidates(ready, small, model, stream, scene, report))
        detections = builder.build()
        detections, report.depth_sigma = self._penalise_static(detections, report)
        detections, report.depth_sigma = self._score_colour(detections, report)
        self._colours = {}
        report.seconds = time.perf_counter() - started
        report.depth_seconds = self._depth_seconds
        self.last_report = report
        return detections

    def _frame_candidates(
        self,
        frame: Frame,
        small: np.ndarray,
        model: _BackgroundModel,
        stream: _BackgroundStream,
        scene: Scene | None,
        report: DetectionReport,
    ) -> list[Candidate]:
        options = self.options
        search = stream.small_difference(model, small)
        searches = [(search.difference, search.threshold, 0, 0, False)]
        if search.three_frame is not None:
            moving = search.three_frame
            searches.append((moving.difference, search.threshold[moving.box], moving.left, moving.top, True))
        scale = stream.scale
        candidates: list[Candidate] = []
        for difference, threshold, left, top, three_frame in searches:
            mask = (difference > threshold).astype(np.uint8)
            mask = cv2.dilate(mask, np.ones((3, 3), np.uint8))  # join the fragments of a faint streak
            blobs = _search_boxes(mask)
            limit = options.max_blobs
            if three_frame:
                # The ball in front of a player is among the strongest isolated changes there;
                # the player's own fringes are many, and each region costs a full-resolution median.
                limit = options.three_frame_blobs
                peaks = np.array([float(difference[y : y + h, x : x + w].max()) for x, y, w, h, _ in blobs])
                blobs = blobs[np.argsort(-peaks, kind="stable")]
            elif blobs.shape[0] > limit:
                blobs = blobs[np.argsort(-blobs[:, 4], kind="stable")]
            if blobs.shape[0] > limit:
                report.reject("max_blobs", blobs.shape[0] - limit)
                blobs = blobs[:limit]
            blobs[:, 0] += left
            blobs[:, 1] += top
            for x, y, w, h, _ in blobs * scale:
                if max(w, h) > stream.max_extent_px:
                    report.reject("size")
                    continue
                margin = max(3 * scale, int(0.5 * max(w, h) / scale) * scale)
                box = (x - margin, y - margin, x + w + margin, y + h + margin)
                for candidate, reason in self._refine(frame, box, model, stream, scene, three_frame):
                    if candidate is None:
                        report.reject(reason)
                    else:
                        candidates.append(candidate)
        candidates, duplicates = suppress_duplicates(candidates)
        if duplicates:
            report.reject("duplicate", duplicates)
        confident = [c for c in candidates if c.conf >= options.min_conf]
        if len(confident) < len(candidates):
            report.reject("low_conf", len(candidates) - len(confident))
        if len(confident) > options.max_candidates:
            report.reject("max_candidates", len(confident) - options.max_candidates)
            confident = confident[: options.max_candidates]
        return confident

    def _score_colour(self, detections: Detections, report: DetectionReport) -> tuple[Detections, np.ndarray]:
        """Weigh each blob's colour change against the one the ball would cause.

        A pixel partly covered by the ball shows ``α·ball + (1−α)·background``, so
        its change from the background points along ``ball − background`` whatever
        the coverage α (blur, anti-aliasing).  The cosine between the blob's mean
        change and that direction scores it: a white shoe on a tan floor or a
        player's arm on a white wall points elsewhere than a blue ball does.  The
        ball's colour is ``ball_rgb`` if given, else the median colour of the
        confident blobs, each from its strongest pixel with the streak's mixing
        undone (at least ``colour_min_blobs`` of them; otherwise no colour
        scoring).  conf × (1 − ``colour_weight`` · (1 − score)); rows that fall
        below ``min_conf`` are dropped (counted as ``colour``).
        """
        options = self.options
        self.last_ball_rgb = None
        if len(detections) == 0 or options.colour_weight <= 0:
            return detections, report.depth_sigma
        colours = [
            self._colours.get((int(f), float(u), float(v)))
            for f, u, v in zip(detections.frame, detections.u, detections.v, strict=True)
        ]
        if options.ball_rgb is not None:
            reference = np.asarray(options.ball_rgb, float)
        else:
            # Only blobs seen against the median background: in front of a moving player the
            # neighbours' colours stand in, and the mixing undone there gives no ball colour.
            confident = [
                c.ball
                for c, conf in zip(colours, detections.conf, strict=True)
                if c is not None and c.reliable and c.radius >= 1.5 and conf >= options.colour_min_conf
            ]
            if len(confident) < options.colour_min_blobs:
                return detections, report.depth_sigma
            reference = np.median(np.array(confident), axis=0)
        self.last_ball_rgb = (float(reference[0]), float(reference[1]), float(reference[2]))
        score = np.ones(len(detections))
        for row, colour in enumerate(colours):
            if colour is None:
                continue
            expected = reference - colour.background
            if np.linalg.norm(expected) < options.min_contrast or np.linalg.norm(colour.change) < 1e-6:
                continue  # the ball's colour hardly differs from this background: no evidence
            cosine = float(
                colour.change @ expected / (np.linalg.norm(colour.change) * np.linalg.norm(expected))
            )
            score[row] = float(np.clip((cosine - 0.5) / 0.4, 0.0, 1.0))
        conf = detections.conf * (1.0 - options.colour_weight * (1.0 - score))
        keep = conf >= options.min_conf
        if np.any(~keep):
            report.reject("colour", int(np.count_nonzero(~keep)))
        scored = replace(detections, conf=conf).subset(keep)
        report.candidates = len(scored)
        report.candidates_with_depth = int(np.count_nonzero(np.isfinite(scored.depth)))
        return scored, report.depth_sigma[keep]

    def _penalise_static(
        self, detections: Detections, report: DetectionReport
    ) -> tuple[Detections, np.ndarray]:
        """:func:`~fmograph.detect.base.penalise_recurring` with this detector's options."""
        options = self.options
        return penalise_recurring(
            detections, report, options.static_penalty, options.static_radius_px, options.static_window,
            options.min_conf, options.static_min_gap,
        )  # fmt: skip

    def _sample_depth_near(
        self, depth_image: np.ndarray, u: float, v: float, w: float, h: float, scene: Scene, radius_px: float
    ) -> tuple[float, float]:
        """:func:`~fmograph.depth.sample_depth` of one box, handed only the pixels around it.

        The sampler reads nothing outside the box, so a crop gives the same result,
        while converting and masking the whole 720p image for each blob cost more than
        the sampling itself.  The time goes to the report's ``depth_seconds``.
        """
        started = time.perf_counter()
        height, width = depth_image.shape
        x0, x1 = max(int(np.floor(u - w / 2)) - 1, 0), min(int(np.ceil(u + w / 2)) + 1, width)
        y0, y1 = max(int(np.floor(v - h / 2)) - 1, 0), min(int(np.ceil(v + h / 2)) + 1, height)
        if x1 <= x0 or y1 <= y0:
            return np.nan, np.nan
        sampled, sigma = sample_depth(
            depth_image[y0:y1, x0:x1], u - x0, v - y0, w, h, scene, self.options.depth_method,
            radius_px=radius_px, background=self._depth_background.crop(y0, y1, x0, x1),
        )  # fmt: skip
        self._depth_seconds += time.perf_counter() - started
        return float(sampled[0]), float(sigma[0])

    def _refine(
        self,
        frame: Frame,
        box: tuple[int, int, int, int],
        model: _BackgroundModel,
        stream: _BackgroundStream,
        scene: Scene | None,
        three_frame: bool = False,
    ) -> list[tuple[Candidate | None, str]]:
        """Candidates (or rejection reasons) for the strongest blobs of a full-resolution region.

        ``three_frame``: the region came from the three-frame search (module docstring,
        step 2), and only its three-frame difference is looked at.
        """
        height, width = frame.rgb.shape[:2]
        x0, y0 = max(box[0], 0), max(box[1], 0)
        x1, y1 = min(box[2], width), min(box[3], height)
        if x1 - x0 < 2 or y1 - y0 < 2:
            return [(None, "size")]
        region = stream.full_difference(model, frame.rgb, x0, y0, x1, y1, three_frame)
        background, difference = region.background, region.difference
        high, moving = region.threshold, region.unreliable
        relative_low = 0.25
        if three_frame:
            if region.three_frame is None:
                return [(None, "contrast")]
            difference = region.three_frame.placed(difference.shape)
            # Beside a ball in front of a moving player the three-frame difference keeps a
            # fringe of the player's motion; the ball's half maximum is its own edge.
            relative_low = 0.5
        difference = difference.astype(np.float32)
        # Several blobs per region: the low-resolution search may merge the ball with a
        # nearby player into one region, while at full resolution they are apart.
        blobs = _strongest_blobs(difference, high, self.options.blobs_per_region, relative_low)
        if not blobs:
            return [(None, "contrast")]
        return [
            self._score_blob(frame, rows, cols, (x0, y0), difference, high, background, moving, stream, scene)
            for rows, cols in blobs
        ]

    def _score_blob(
        self,
        frame: Frame,
        rows: np.ndarray,
        cols: np.ndarray,
        origin: tuple[int, int],
        difference: np.ndarray,
        high: np.ndarray,
        background: np.ndarray,
        moving: np.ndarray | None,
        stream: _BackgroundStream,
        scene: Scene | None,
    ) -> tuple[Candidate | None, str]:
        options = self.options
        x0, y0 = origin
        if rows.size < 2:
            return None, "size"
        shape = _blob_shape(cols.astype(float) + 0.5, rows.astype(float) + 0.5)
        u, v = x0 + shape.centre[0], y0 + shape.centre[1]
        box_w = float(cols.max() - cols.min() + 1)
        box_h = float(rows.max() - rows.min() + 1)
        candidate = Candidate(u, v, box_w, box_h, 0.0)
        if shape.fill < options.min_fill:
            return None, "shape"  # before sampling depth: the cheap test rejects most blobs
        depth, depth_sigma = np.nan, np.nan
        expected_radius = np.nan
        radius_range = stream.radius_range
        if frame.depth is not None and scene is not None:
            depth, depth_sigma = self._sample_depth_near(
                frame.depth, u, v, box_w, box_h, scene, max(shape.radius - RADIUS_ALLOWANCE_PX, 0.5)
            )
            if np.isfinite(depth):
                expected_radius = float(apparent_radius_px(scene, depth + scene.ball.radius))
            # The ball is in front of whatever surface lies behind it, so it looks at least
            # as large as it would touching that surface: a lower bound from the depth image.
            surface_started = time.perf_counter()
            behind = _farthest_surface(frame.depth, u, v, 3.0 * max(box_w, box_h, 4.0))
            self._depth_seconds += time.perf_counter() - surface_started
            if np.isfinite(behind):
                smallest = float(apparent_radius_px(scene, behind + scene.ball.radius))
                radius_range = (max(radius_range[0], 0.8 * smallest), radius_range[1])
        size_score = _size_score(shape.radius, expected_radius, radius_range)
        if size_score <= 0.0:
            return None, "size"
        reference_radius = expected_radius if np.isfinite(expected_radius) else shape.radius
        max_streak = stream.max_travel_radii * reference_radius + 2.0
        if shape.length > 1.5 * max_streak:
            return None, "streak_length"
        shape_score = min(1.0, (shape.fill - options.min_fill) / (0.85 - options.min_fill))
        peak = float(np.percentile(difference[rows, cols] / high[rows, cols], 90))
        contrast_score = float(np.clip((peak - 1.0) / 1.5, 0.0, 1.0))
        conf = size_score * (0.4 + 0.6 * shape_score) * (0.3 + 0.7 * contrast_score)
        on_player = moving is not None and bool(np.any(moving[rows, cols]))
        if on_player and not np.isfinite(depth):
            # Over a moving player a ball-sized change is as likely a hand or a shoe edge; the
            # ball in front of the player has its own nearer depth, the player's parts do not
            # (they are the recent depth background there, which the sampler rejects).
            conf *= options.moving_without_depth
        patch = frame.rgb[y0 : y0 + difference.shape[0], x0 : x0 + difference.shape[1]].astype(float)
        core = difference[rows, cols] >= 0.5 * float(difference[rows, cols].max())
        core_rows, core_cols = rows[core], cols[core]
        peak_index = int(np.argmax(difference[rows, cols]))
        peak_rgb = patch[rows[peak_index], cols[peak_index]]
        peak_background = background[rows[peak_index], cols[peak_index]].astype(float)
        # The ball covers at most about 2R / (2R + L) of its streak's brightest pixel during
        # the exposure; undo that mix to estimate the ball's own colour.
        coverage = float(np.clip(2.0 * shape.radius / (2.0 * shape.radius + shape.length), 0.15, 1.0))
        self._colours[(frame.index, float(u), float(v))] = _BlobColour(
            change=(patch[core_rows, core_cols] - background[core_rows, core_cols]).mean(axis=0),
            background=background[core_rows, core_cols].astype(float).mean(axis=0),
            ball=np.clip(peak_background + (peak_rgb - peak_background) / coverage, 0.0, 255.0),
            radius=float(shape.radius),
            reliable=moving is None or not bool(np.any(moving[rows, cols])),
        )
        return (
            Candidate(candidate.u, candidate.v, box_w, box_h, float(conf), depth, depth_sigma),
            "",
        )


def _search_boxes(mask: np.ndarray) -> np.ndarray:
    """(N, 5) ``x, y, w, h, pixels`` of the 8-connected blobs of a 0/1 mask.

    Each 8-connected blob has one outer border, so the external contours give the
    blobs' boxes at a fifth of the cost of ``connectedComponentsWithStats`` on a
    whole search image (which computes the statistics of every pixel).
    """
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    boxes = np.zeros((len(contours), 5), np.int64)
    for row, contour in enumerate(contours):
        x, y, w, h = cv2.boundingRect(contour)
        boxes[row, :4] = x, y, w, h
        boxes[row, 4] = cv2.countNonZero(mask[y : y + h, x : x + w])  # a neighbour's pixels may count too
    return boxes


def _strongest_blobs(
    difference: np.ndarray, high: np.ndarray, limit: int, relative_low: float = 0.25
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Rows and columns of up to ``limit`` hysteresis blobs, strongest first, fragments rejoined.

    Seeds are the connected groups above ``high``; each grows over the pixels
    above the low threshold: half of ``high``, but at least ``relative_low`` (a
    quarter by default) of its own peak, because video compression rings around a
    contrasty ball and those ripples would otherwise join and shapelessly widen it.
    A streak that crosses background of the ball's own colour breaks into pieces;
    closing the mask with a disc about the ball's width rejoins them (labels only:
    the moments still use the pixels that actually differ).
    """
    core = (difference > high).astype(np.uint8)
    count, labels = cv2.connectedComponents(core, connectivity=8)
    if count <= 1:
        return []
    excess = np.clip(difference - high, 0.0, None)
    strength = np.bincount(labels.ravel(), weights=excess.ravel(), minlength=count)
    strength[0] = 0.0
    taken = np.zeros(difference.shape, bool)
    blobs: list[tuple[np.ndarray, np.ndarray]] = []
    order = [int(label) for label in np.argsort(-strength) if strength[label] > 0.0]
    # Each group's peak (inside any threshold) seeds its blob: one pass over the labels for all.
    peaks = ndimage.maximum_position(difference, labels, order) if order else []
    for peak in peaks:
        if len(blobs) >= limit:
            break
        seed = (int(peak[0]), int(peak[1]))
        if taken[seed]:
            continue  # a fragment of a blob already grown
        low = np.maximum(0.5 * high, relative_low * float(difference[seed]))
        mask = (difference > low).astype(np.uint8)
        _, grown = cv2.connectedComponents(mask, connectivity=8)
        rows, cols = np.nonzero(grown == grown[seed])
        across = _blob_shape(cols + 0.5, rows + 0.5).radius if rows.size >= 2 else 1.0
        size = 2 * max(1, int(np.ceil(across))) + 1
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (size, size))
        _, joined = cv2.connectedComponents(cv2.morphologyEx(mask, cv2.MORPH_CLOSE, kernel), connectivity=8)
        # Only pieces with a core of their own rejoin: a streak's fragments each keep pixels
        # above ``high``, while the noise specks just over ``low`` near a tiny ball do not,
        # and would otherwise double its apparent size and halve its fill.
        pieces = np.unique(grown[(joined == joined[seed]) & (core > 0)])
        member = np.isin(grown, pieces[pieces > 0])
        taken |= member
        blobs.append(np.nonzero(member))
    return blobs


@dataclass(frozen=True)
class _BlobColour:
    change: np.ndarray  # mean (frame − background) RGB over the blob's core
    background: np.ndarray  # mean background RGB there
    ball: np.ndarray  # the ball's colour implied by the strongest pixel, streak mixing undone
    radius: float
    reliable: bool  # seen against the median background (not a moving player's neighbours)


@dataclass(frozen=True)
class _BlobShape:
    centre: tuple[float, float]
    radius: float  # ball radius implied by the width across the blob
    length: float  # smear length along the major axis
    fill: float  # pixels / area of the stadium (disc swept over the length)


def _blob_shape(x: np.ndarray, y: np.ndarray) -> _BlobShape:
    """Centre, radius, streak length and fill of a blob's pixels (module docstring, step 3)."""
    mean_x, mean_y = float(x.mean()), float(y.mean())
    dx, dy = x - mean_x, y - mean_y
    # + 1/12: each pixel is a unit square, not a point.
    covariance = np.array([[dx @ dx, dx @ dy], [dx @ dy, dy @ dy]]) / x.size + np.eye(2) / 12.0
    eigenvalues, eigenvectors = np.linalg.eigh(covariance)
    across, along = float(eigenvalues[0]), float(eigenvalues[1])
    radius = 2.0 * np.sqrt(across)
    length = float(np.sqrt(max(12.0 * (along - across), 0.0)))
    centre_x, centre_y = mean_x, mean_y
    if length > radius:
        axis = eigenvectors[:, 1]
        projection = dx * axis[0] + dy * axis[1]
        middle = 0.5 * (float(projection.min()) + float(projection.max()))
        centre_x, centre_y = mean_x + middle * axis[0], mean_y + middle * axis[1]
    stadium_area = np.pi * radius**2 + 2.0 * radius * length
    fill = float(x.size / stadium_area) if stadium_area > 0 else 0.0
    return _BlobShape((centre_x, centre_y), radius, length, min(fill, 1.0))


def _size_score(radius: float, expected: float, radius_range: tuple[float, float]) -> float:
    """1 at the expected radius (or inside the plausible range), falling off by a log-normal, 0 far off.

    A thresholded, anti-aliased, slightly blurred disc measures about
    ``RADIUS_ALLOWANCE_PX`` wider than its geometric radius.
    """
    if np.isfinite(expected):
        log_ratio = np.log(max(radius, 1e-6) / (expected + RADIUS_ALLOWANCE_PX)) / np.log(1.5)
    else:
        low, high = radius_range[0] + RADIUS_ALLOWANCE_PX, radius_range[1] + RADIUS_ALLOWANCE_PX
        if low <= radius <= high:
            return 1.0
        log_ratio = np.log(radius / low if radius < low else radius / high) / np.log(1.5)
    if abs(log_ratio) > 3.0:
        return 0.0
    return float(np.exp(-0.5 * log_ratio**2))


def _farthest_surface(depth: np.ndarray, u: float, v: float, size: float) -> float:
    """The 90th-percentile valid depth in a square of side ``size`` around (u, v) (NaN if none)."""
    height, width = depth.shape
    half = 0.5 * size
    x0, x1 = max(int(u - half), 0), min(int(np.ceil(u + half)), width)
    y0, y1 = max(int(v - half), 0), min(int(np.ceil(v + half)), height)
    patch = depth[y0:y1, x0:x1]
    values = patch[valid_depth_mask(patch)]
    return float(np.percentile(values, 90)) if values.size >= 4 else float("nan")


@dataclass(frozen=True)
class _ThreeFrame:
    """The three-frame difference over the unreliable pixels' bounding box (its corner at left, top)."""

    difference: np.ndarray  # the smallest change in the unreliable pixels, 0 elsewhere (uint8)
    left: int
    top: int

    @property
    def box(self) -> tuple[slice, slice]:
        height, width = self.difference.shape
        return np.s_[self.top : self.top + height, self.left : self.left + width]

    def placed(self, shape: tuple[int, int]) -> np.ndarray:
        """The difference over a whole image of ``shape`` (0 outside the box)."""
        placed = np.zeros(shape, self.difference.dtype)
        placed[self.box] = self.difference
        return placed


@dataclass(frozen=True)
class _Difference:
    """What :meth:`_BackgroundStream._local` finds in an image (the search image or a region)."""

    background: np.ndarray  # the median background; the neighbours' median where unreliable
    threshold: np.ndarray  # per-pixel threshold, capped where unreliable (float32)
    difference: np.ndarray  # channel-max |image − background| (uint8)
    unreliable: np.ndarray | None  # where a player keeps crossing (None: nowhere, or no neighbours)
    three_frame: _ThreeFrame | None  # the three-frame difference there (None: not asked for, or nowhere)


def _three_frame_difference(
    image: np.ndarray,
    difference: np.ndarray,
    neighbours: list[np.ndarray],
    unreliable: np.ndarray,
    box: tuple[slice, slice],
) -> _ThreeFrame:
    """Per unreliable pixel (all in ``box``), the smallest of its changes from background and neighbours.

    A player's edge that moved since one neighbour still matches the other (an
    edge sweeps one way), and the median background matches wherever the player
    has left; a ball that has left its place in both neighbours matches none.
    """
    smallest = difference[box].copy()
    for neighbour in neighbours:
        smallest = cv2.min(smallest, _channel_max_difference(image[box], neighbour[box]))
    smallest[~unreliable[box]] = 0
    return _ThreeFrame(smallest, box[1].start, box[0].start)


@dataclass
class _BackgroundModel:
    keys: tuple[int, ...]  # ordinals of the key frames behind this model
    small: np.ndarray  # median background of the search image
    small_threshold: np.ndarray  # per-pixel difference threshold there (float32)
    full_noise: float  # frame-wide noise level at full resolution


class _BackgroundStream:
    """Buffers frames with a look-ahead and serves median backgrounds (module docstring, step 1)."""

    def __init__(self, options: ClassicalOptions, shape: tuple[int, int], scene: Scene | None) -> None:
        self.options = options
        height, width = shape
        if scene is not None:
            smallest = float(apparent_radius_px(scene, options.max_depth))
            largest = float(apparent_radius_px(scene, options.min_depth))
            self.radius_range = (0.7 * smallest, 1.3 * largest)
        else:
            self.radius_range = (float(options.radius_px_range[0]), float(options.radius_px_range[1]))
        if options.search_scale is not None:
            self.scale = max(1, int(options.search_scale))
        else:
            # Search near 640 px wide, but keep the smallest ball at least ~½ px in radius there
            # (a smaller blob still shows: area averaging keeps part of its contrast).
            by_width = max(1, width // 640)
            by_ball = max(1, int(np.floor(2.0 * smallest))) if scene is not None else by_width
            self.scale = min(by_width, by_ball)
        fps = scene.camera.fps if scene is not None else 60.0
        exposure = options.exposure if options.exposure is not None else 0.5 / fps
        ball_radius = scene.ball.radius if scene is not None else 0.028575
        # Smear length in ball radii: the travel in one exposure over the radius (f/z cancels).
        self.max_travel_radii = options.max_speed * exposure / ball_radius
        self.max_extent_px = 2.0 * self.radius_range[1] * (1.0 + self.max_travel_radii)
        self._small_size = (max(1, width // self.scale), max(1, height // self.scale))
        self._frames: dict[int, Frame] = {}
        self._smalls: dict[int, np.ndarray] = {}
        self._pending: list[int] = []
        self._received = 0
        self._models: dict[int, _BackgroundModel] = {}
        # A multiple of the key stride, so that each model is centred on a key frame.
        self._model_stride = options.key_stride * max(1, round(options.model_stride / options.key_stride))
        self._current = 0

    def push(self, frame: Frame) -> Iterator[tuple[Frame, np.ndarray, _BackgroundModel]]:
        """Buffer a frame; yield the frames whose look-ahead is complete (process each before the next)."""
        ordinal = self._received
        self._received += 1
        self._frames[ordinal] = frame
        if self.scale == 1:
            self._smalls[ordinal] = frame.rgb
        else:
            self._smalls[ordinal] = cv2.resize(frame.rgb, self._small_size, interpolation=cv2.INTER_AREA)
        self._pending.append(ordinal)
        while self._pending and self._pending[0] + self.options.background_window <= ordinal:
            yield from self._serve(self._pending.pop(0))

    def flush(self) -> Iterator[tuple[Frame, np.ndarray, _BackgroundModel]]:
        """Yield the frames still waiting for look-ahead at the end of the clip."""
        while self._pending:
            yield from self._serve(self._pending.pop(0))

    def _serve(self, ordinal: int) -> Iterator[tuple[Frame, np.ndarray, _BackgroundModel]]:
        block = ordinal // self._model_stride
        if block not in self._models:
            self._models = {block: self._build_model(block * self._model_stride)}
        self._current = ordinal
        yield self._frames[ordinal], self._smalls[ordinal], self._models[block]
        self._evict(ordinal)  # only once the caller has finished with this frame

    def _neighbours(self) -> list[int]:
        gap = self.options.motion_gap
        return [k for k in (self._current - gap, self._current + gap) if k in self._frames]

    def _local(
        self,
        image: np.ndarray,
        background: np.ndarray,
        threshold: np.ndarray,
        neighbours: list[np.ndarray],
        three_frame: bool,
    ) -> _Difference:
        """Background, capped threshold, difference, where the frames ±motion_gap stood in (or None).

        Pixels a player keeps crossing have a huge deviation over the key frames, so
        their median is part player, part wall, and a threshold from that deviation
        would hide a ball flying in front of the player.  There the median of the
        frames a little before and after and the background stands in (the frames
        show the slowly moving player, not the fast ball), with a capped threshold.
        Elsewhere the median background stays: a ball hanging at its apex would be
        its own background in the neighbours.  Only the box around the unreliable
        pixels is recomputed (the player covers a small part of the frame).  With
        ``three_frame``, the three-frame difference there too (module docstring, step 2).
        """
        cap = np.float32(self.options.motion_threshold)
        unreliable = threshold > cap
        threshold = np.minimum(threshold, cap)
        difference = _channel_max_difference(image, background)
        if len(neighbours) < 2:
            return _Difference(background, threshold, difference, None, None)
        left, top, box_width, box_height = cv2.boundingRect(unreliable.view(np.uint8))
        if box_width == 0 or box_height == 0:
            return _Difference(background, threshold, difference, None, None)
        box = np.s_[top : top + box_height, left : left + box_width]
        moving = None
        if three_frame:
            moving = _three_frame_difference(image, difference, neighbours, unreliable, box)
        nearby = temporal_median([neighbours[0][box], neighbours[1][box], background[box]])
        local = background.copy()
        np.copyto(local[box], nearby, where=unreliable[box][..., None])
        difference[box] = _channel_max_difference(image[box], local[box])
        return _Difference(local, threshold, difference, unreliable, moving)

    def small_difference(self, model: _BackgroundModel, small: np.ndarray) -> _Difference:
        """Background, per-pixel threshold and differences of the current frame's search image."""
        neighbours = [self._smalls[k] for k in self._neighbours()]
        return self._local(small, model.small, model.small_threshold, neighbours, three_frame=True)

    def _is_key(self, ordinal: int) -> bool:
        return ordinal % self.options.key_stride == 0

    def _build_model(self, first: int) -> _BackgroundModel:
        window = self.options.background_window
        keys = tuple(k for k in sorted(self._frames) if self._is_key(k) and abs(k - first) <= window)
        if len(keys) < 3:  # short clip: every buffered frame near it
            keys = tuple(k for k in sorted(self._frames) if abs(k - first) <= window)
        if len(keys) % 2 == 0 and len(keys) > 1:  # an odd count keeps the median a true pixel value
            keys = tuple(sorted(keys, key=lambda k: (abs(k - first), k))[:-1])
        smalls = [self._smalls[k] for k in keys]
        small = temporal_median(smalls)
        small_noise = _noise_level(_channel_max_difference(self._smalls[first], small))
        deviation = temporal_median([_channel_max_difference(image, small) for image in smalls])
        small_threshold = self._threshold(deviation, small_noise)
        # Full-resolution noise from a sparse pixel grid (cheap, and the ball covers few of them).
        grid = np.s_[::7, ::7]
        full_background = temporal_median([self._frames[k].rgb[grid] for k in keys])
        full_noise = _noise_level(_channel_max_difference(self._frames[first].rgb[grid], full_background))
        return _BackgroundModel(keys, small, small_threshold, full_noise)

    def _threshold(self, deviation: np.ndarray, noise: float) -> np.ndarray:
        """Per-pixel threshold from the per-pixel median absolute deviation over the key frames.

        Where video compression or a flickering light makes a pixel vary from frame to
        frame (edges, lines, lamps), its own deviation raises its threshold; elsewhere
        the frame-wide noise and ``min_contrast`` set it.  Neighbours share compression
        blocks, so the deviation is spread over 3×3.
        """
        options = self.options
        spread = cv2.dilate(deviation, np.ones((3, 3), np.uint8)).astype(np.float32) / np.float32(
            CHANNEL_MAX_MEDIAN
        )
        floor = max(options.min_contrast, options.threshold_sigmas * noise)
        return np.maximum(np.float32(options.threshold_sigmas) * spread, np.float32(floor))

    def full_difference(
        self,
        model: _BackgroundModel,
        image: np.ndarray,
        x0: int,
        y0: int,
        x1: int,
        y1: int,
        three_frame: bool = False,
    ) -> _Difference:
        """Median background, per-pixel threshold and difference(s) of a full-resolution region."""
        crops = [np.ascontiguousarray(self._frames[k].rgb[y0:y1, x0:x1]) for k in model.keys]
        background = temporal_median(crops)
        deviation = temporal_median([_channel_max_difference(crop, background) for crop in crops])
        neighbours = [np.ascontiguousarray(self._frames[k].rgb[y0:y1, x0:x1]) for k in self._neighbours()]
        threshold = self._threshold(deviation, model.full_noise)
        return self._local(image[y0:y1, x0:x1], background, threshold, neighbours, three_frame)

    def _evict(self, done: int) -> None:
        # Keep key frames a window back (they feed later medians) and everything not yet served.
        oldest_needed = done + 1 - self.options.background_window - self.options.key_stride
        for ordinal in [k for k in self._frames if k <= done - self.options.motion_gap]:
            if not self._is_key(ordinal) or ordinal < oldest_needed:
                if any(ordinal in model.keys for model in self._models.values()):
                    continue
                del self._frames[ordinal]
                del self._smalls[ordinal]


def _noise_level(difference: np.ndarray) -> float:
    """The per-channel noise σ implied by a channel-max difference image's median (at least 1)."""
    return max(float(np.median(difference)) / CHANNEL_MAX_MEDIAN, 1.0)


def _channel_max_difference(image: np.ndarray, background: np.ndarray) -> np.ndarray:
    """Per pixel, the largest absolute difference over the colour channels (uint8)."""
    blue, green, red = cv2.split(cv2.absdiff(np.ascontiguousarray(image), np.ascontiguousarray(background)))
    return cv2.max(cv2.max(blue, green), red)


@functools.cache
def _median_network(count: int) -> tuple[tuple[int, bool, bool], ...]:
    """The comparators of an odd-even transposition sort that the middle output depends on.

    Each is ``(i, keep_low, keep_high)`` on wires i and i + 1, in order.  Walking the
    network backwards from the middle wire keeps only comparators whose outputs are
    still needed, and of those only the outputs needed (a lone ``min`` or ``max``): for
    the 11 key frames of a background that is a quarter fewer image operations than the sort.
    """
    needed = [False] * count
    needed[count // 2] = True
    kept: list[tuple[int, bool, bool]] = []
    for round_index in reversed(range(count)):
        for i in reversed(range(round_index % 2, count - 1, 2)):
            keep_low, keep_high = needed[i], needed[i + 1]
            if keep_low or keep_high:
                kept.append((i, keep_low, keep_high))
                needed[i] = needed[i + 1] = True
    return tuple(reversed(kept))


def temporal_median(images: list[np.ndarray]) -> np.ndarray:
    """Per-pixel median of an odd number of same-shaped uint8 images.

    A sorting network of ``cv2.min``/``cv2.max`` (SIMD over the whole image), pruned
    to what the median needs, is ~10× faster than ``np.median`` along a stacked axis.
    """
    if len(images) % 2 == 0:
        raise ValueError("temporal_median needs an odd number of images")
    shape = images[0].shape
    rows = [np.ascontiguousarray(image).reshape(shape[0], -1) for image in images]
    for i, keep_low, keep_high in _median_network(len(rows)):
        low = cv2.min(rows[i], rows[i + 1]) if keep_low else rows[i]
        high = cv2.max(rows[i], rows[i + 1]) if keep_high else rows[i + 1]
        rows[i], rows[i + 1] = low, high
    return rows[len(rows) // 2].reshape(shape)
