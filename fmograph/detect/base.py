"""What every ball detector shares: the frame it reads, the candidate it finds, the protocol.

A detector reads frames in order and returns :class:`~fmograph.model.Detections`,
several candidate rows per frame when it is unsure, each with a confidence.
When a frame carries a depth image and the scene is known, each candidate's
depth is the ball's own depth cluster in its box (:func:`fmograph.depth.sample_depth`).
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field, replace
from typing import NamedTuple, Protocol

import numpy as np
from scipy.spatial import cKDTree

from fmograph.depth import DepthBackground, DepthMethod, sample_depth
from fmograph.model import Detections, Scene


class Frame(NamedTuple):
    """One video frame: index, time (s), RGB image (H×W×3 uint8), optional z-depth image (H×W, metres)."""

    index: int
    t: float
    rgb: np.ndarray
    depth: np.ndarray | None = None


FrameLike = Frame | tuple[int, float, np.ndarray] | tuple[int, float, np.ndarray, np.ndarray | None]


def as_frame(item: FrameLike) -> Frame:
    """Accept :class:`Frame`, ``(index, t, rgb[, depth])`` tuples, or any object with ``index``,
    ``t``, ``rgb`` (and ``depth``) attributes, such as :class:`fmograph.io.recording.RGBDFrame`."""
    if isinstance(item, Frame):
        frame = item
    elif hasattr(item, "rgb") and hasattr(item, "index"):
        frame = Frame(int(item.index), float(item.t), item.rgb, getattr(item, "depth", None))
    elif len(item) == 3:
        frame = Frame(int(item[0]), float(item[1]), item[2])
    elif len(item) == 4:
        frame = Frame(int(item[0]), float(item[1]), item[2], item[3])
    else:
        raise ValueError(f"a frame is (index, t, rgb[, depth]); got {len(item)} items")
    rgb = np.asarray(frame.rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"frame {frame.index}: rgb must be H×W×3 uint8, got {rgb.shape} {rgb.dtype}")
    if frame.depth is not None and np.shape(frame.depth) != rgb.shape[:2]:
        raise ValueError(
            f"frame {frame.index}: depth {np.shape(frame.depth)} does not match rgb {rgb.shape[:2]}"
        )
    return frame


def iterate_frames(frames: Iterable[FrameLike]) -> Iterator[Frame]:
    """Frames as :class:`Frame`, checking that indices increase."""
    previous = None
    for item in frames:
        frame = as_frame(item)
        if previous is not None and frame.index <= previous:
            raise ValueError(f"frame indices must increase: {frame.index} after {previous}")
        previous = frame.index
        yield frame


@dataclass(frozen=True)
class Candidate:
    """One possible ball in one frame: box centre and size (pixels) and a confidence in [0, 1]."""

    u: float
    v: float
    w: float
    h: float
    conf: float
    depth: float = float("nan")
    depth_sigma: float = float("nan")
    radius_px: float = float("nan")  # the ball's disc radius where the detector measures it (not the box's)


@dataclass
class DetectionReport:
    """Counts from the last ``detect`` call: nothing a detector skips goes unreported.

    ``rejected`` maps a reason (e.g. ``"size"``, ``"shape"``, ``"low_conf"``,
    ``"max_candidates"``) to how many candidate blobs were dropped for it.
    ``depth_sigma`` is aligned with the returned rows (NaN where no depth).
    """

    frames: int = 0
    frames_with_candidates: int = 0
    candidates: int = 0
    candidates_with_depth: int = 0
    rejected: dict[str, int] = field(default_factory=dict)
    depth_sigma: np.ndarray = field(default_factory=lambda: np.zeros(0))
    seconds: float = 0.0
    depth_seconds: float = 0.0  # of ``seconds``, the time spent sampling depth

    def reject(self, reason: str, count: int = 1) -> None:
        self.rejected[reason] = self.rejected.get(reason, 0) + count

    @property
    def frames_per_second(self) -> float:
        return self.frames / self.seconds if self.seconds > 0 else float("nan")


class Detector(Protocol):
    """A ball detector: frames in, candidate rows out (see the module docstring)."""

    last_report: DetectionReport

    def detect(self, frames: Iterable[FrameLike], *, scene: Scene | None = None) -> Detections: ...


def attach_depth(
    candidates: list[Candidate],
    frame: Frame,
    scene: Scene | None,
    method: DepthMethod = "cluster",
    background: DepthBackground | None = None,
) -> list[Candidate]:
    """Candidates with depth and σ sampled from the frame's depth image (unchanged when it has none)."""
    if not candidates or frame.depth is None or scene is None:
        return candidates
    depth, sigma = sample_depth(
        frame.depth,
        np.array([c.u for c in candidates]),
        np.array([c.v for c in candidates]),
        np.array([c.w for c in candidates]),
        np.array([c.h for c in candidates]),
        scene,
        method,
        radius_px=np.array([c.radius_px for c in candidates]),
        background=background,
    )
    samples = zip(candidates, depth, sigma, strict=True)
    return [replace(c, depth=float(d), depth_sigma=float(s)) for c, d, s in samples]


def suppress_duplicates(candidates: list[Candidate]) -> tuple[list[Candidate], int]:
    """Greedy non-maximum suppression: drop a candidate whose centre lies in a stronger one's box."""
    kept: list[Candidate] = []
    dropped = 0
    for candidate in sorted(candidates, key=lambda c: -c.conf):
        inside = any(
            abs(candidate.u - k.u) <= max(k.w, candidate.w) / 2
            and abs(candidate.v - k.v) <= max(k.h, candidate.h) / 2
            for k in kept
        )
        if inside:
            dropped += 1
        else:
            kept.append(candidate)
    return kept, dropped


class DetectionBuilder:
    """Collects per-frame candidates into one :class:`Detections` and fills the report."""

    def __init__(self, report: DetectionReport) -> None:
        self._report = report
        self._rows: list[tuple[int, float, Candidate]] = []

    def add(self, frame: Frame, candidates: list[Candidate]) -> None:
        self._report.frames += 1
        if candidates:
            self._report.frames_with_candidates += 1
        for candidate in candidates:
            self._rows.append((frame.index, frame.t, candidate))

    def build(self) -> Detections:
        rows = self._rows
        self._report.candidates = len(rows)
        if not rows:
            self._report.depth_sigma = np.zeros(0)
            return Detections.empty()
        depth = np.array([c.depth for _, _, c in rows])
        self._report.candidates_with_depth = int(np.count_nonzero(np.isfinite(depth)))
        self._report.depth_sigma = np.array([c.depth_sigma for _, _, c in rows])
        return Detections(
            frame=np.array([index for index, _, _ in rows], dtype=np.int64),
            t=np.array([t for _, t, _ in rows]),
            u=np.array([c.u for _, _, c in rows]),
            v=np.array([c.v for _, _, c in rows]),
            w=np.array([c.w for _, _, c in rows]),
            h=np.array([c.h for _, _, c in rows]),
            conf=np.array([c.conf for _, _, c in rows]),
            depth=depth,
            depth_sigma=self._report.depth_sigma,
        )


def penalise_recurring(
    detections: Detections,
    report: DetectionReport,
    penalty: float = 0.5,
    radius_px: float = 2.0,
    window: int = 30,
    min_conf: float = 0.05,
    min_gap: int = 3,
) -> tuple[Detections, np.ndarray]:
    """Lower the confidence of candidates that recur on the same pixels in other frames.

    The ball moves; a blob that keeps appearing at one place (a flickering light,
    a compression artefact on a line, a ghost, a slowly moving player's limb) is
    not the ball.  conf is divided by 1 + ``penalty`` × the number of other
    frames, 3 to ``window`` frames away, with a candidate within the candidate's
    half-width (at least ``radius_px``): the ball moves farther than its radius in
    three frames, a large slow object does not.  Rows that then fall below
    ``min_conf`` are dropped (counted as ``static`` in the report).  Returns the
    detections and the report's ``depth_sigma`` for the rows kept.
    """
    if len(detections) < 2 or penalty <= 0:
        return detections, report.depth_sigma
    points = np.column_stack([detections.u, detections.v])
    radius = np.maximum(radius_px, 0.5 * np.nan_to_num(np.minimum(detections.w, detections.h)))
    neighbours = cKDTree(points).query_ball_point(points, r=radius)
    recurrences = np.zeros(len(detections))
    for row, others in enumerate(neighbours):
        gaps = np.abs(detections.frame[others] - detections.frame[row])
        recent = (gaps >= min_gap) & (gaps <= window)
        recurrences[row] = np.unique(detections.frame[others][recent]).size
    conf = detections.conf / (1.0 + penalty * recurrences)
    keep = conf >= min_conf
    if np.any(~keep):
        report.reject("static", int(np.count_nonzero(~keep)))
    penalised = replace(detections, conf=conf).subset(keep)
    report.candidates = len(penalised)
    report.candidates_with_depth = int(np.count_nonzero(np.isfinite(penalised.depth)))
    return penalised, report.depth_sigma[keep]


def one_ball_confidence(frame: np.ndarray, conf: np.ndarray, ceiling: float = 1.0 - 1e-6) -> np.ndarray:
    """Each candidate's probability of being *the* ball, given that a frame holds at most one.

    A heat-map peak's confidence ``c`` is the network's belief that a ball lies
    there, scored as if no other peak existed.  A racquetball court holds one
    ball, so the peaks of a frame are rival explanations: with odds ``c/(1 − c)``
    for each peak and odds 1 for "no ball here", the posterior of peak ``i`` is
    ``odds_i / (1 + Σ_j odds_j)`` over the frame's peaks (the single-target
    association probability of a PDA filter with a flat clutter prior).  A lone
    peak keeps its confidence; a weak peak beside a strong one (a hand beside the
    ball) falls, and two equal peaks share.  ``ceiling`` keeps a saturated peak's
    odds finite.
    """
    frame = np.asarray(frame, dtype=np.int64)
    conf = np.asarray(conf, dtype=float)
    if conf.size == 0:
        return conf.copy()
    clipped = np.clip(conf, 0.0, ceiling)
    odds = clipped / (1.0 - clipped)
    frames, slot = np.unique(frame, return_inverse=True)
    total = np.zeros(len(frames))
    np.add.at(total, slot, odds)
    return odds / (1.0 + total[slot])
