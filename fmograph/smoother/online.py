"""Online fixed-lag smoothing: one call per frame, the filtered estimate now, the smoothed one ``lag`` later.

>>> smoother = OnlineSmoother(scene, lag=0.5)                       # doctest: +SKIP
>>> for frame, t, candidates in stream:                             # doctest: +SKIP
...     estimate = smoother.update(frame, t, candidates)
...     if estimate.filtered is not None:
...         where_next = estimate.forecast(0.2)                     # positions with covariance
...     for row in estimate.lagged_states: log(row)                 # smoothed, lag seconds late
>>> remaining = smoother.finish()                                   # doctest: +SKIP

Per frame, while a track is confirmed: the filter's prediction (:func:`filter.predict`, through a
bounce when the interval meets a plane) from the window's newest estimate gates the candidates
(:func:`gating.candidate_innovations`, the pixel χ² gate; the depth enters only through its own
gate), and the window gets the interval's motion or bounce factor and the chosen detection
(:mod:`fmograph.smoother.online_window`).  Without a track, tentative hypotheses follow the
candidates exactly as the batch smoother's filter does; a confirmed one becomes a track whose
window starts with the hypothesis' frames.  A track ends after ``options.max_gap`` seconds
without an accepted detection.

A track cannot revise its start, so two rules keep a wrong first depth from steering it: a
seed weighs a depth near the plane behind the ball as a possible bleed
(:func:`filter.seed_depth`, a broad prior instead of a sharp wrong one), and a track that keeps
dropping depths clear of the background gets a shadow hypothesis seeded on them, which takes
over once it has used ``SHADOW_TAKEOVER_DEPTHS`` of the depths the track dropped.

Output timing: the filtered estimate of a frame exists at that frame (a track's first frames
at its confirmation, ``Estimate.backfill``).  The lagged estimate of a frame comes with the
first update at least ``lag`` seconds later; a frame after the track's newest accepted
detection waits for the next one and is dropped if the track ends first (the batch smoother
drops those frames too).  Released estimates are final: a later bounce revision only changes
states still inside the window.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field, replace
from math import nan
from typing import Literal

import numpy as np

from fmograph.camera import PixelBackground
from fmograph.errors import InputError
from fmograph.model import BounceEvent, Detections, DetectionVerdicts, Scene, Track
from fmograph.smoother.compiled.warmup import warm_up
from fmograph.smoother.filter import (
    NO_PLANE,
    TAKEOVER_CONFIDENCE_RATIO,
    Surfaces,
    clear_of_background,
    initial_hypothesis,
    mean_confidence,
    predict,
    seed_depth,
)
from fmograph.smoother.forecast import Forecast
from fmograph.smoother.gating import (
    CandidateInnovations,
    assign_nearest,
    candidate_innovations,
    kalman_step,
    reads_background,
)
from fmograph.smoother.online_forecast import FastForecaster
from fmograph.smoother.online_hover import HoverWatch, StillSpots
from fmograph.smoother.online_stitch import HeldTrack, held_chi2, joined_history
from fmograph.smoother.online_window import (
    HistoryStep,
    Observation,
    OnlineContext,
    StateEstimate,
    TrackWindow,
    WindowUpdateError,
)
from fmograph.smoother.options import SmootherOptions
from fmograph.smoother.setup import (
    Measurements,
    ballistic_model,
    contact_planes,
    frame_times,
    pinhole_rig,
    prepare_measurements,
)

OnlineOutput = Literal["lagged", "filtered"]
ONLINE_OUTPUTS: tuple[str, ...] = ("lagged", "filtered")

ACCEPTED, GATED, OTHER_CANDIDATE, DEPTH_ONLY, OUTSIDE_TRACK, NOT_BALLISTIC = (
    "",
    "gate",
    "other_candidate",
    "depth_only",
    "outside_track",
    "not_ballistic",
)
# A tentative hypothesis is dropped this long after its last detection (as in the batch filter).
TENTATIVE_PATIENCE = 0.1
# A track that dropped this many clear depths in a row (depths off the plane behind the ball,
# so not bled) may have started on a wrong depth: a shadow hypothesis then follows the same
# detections with their depths, and takes over once it has used this many clear depths where
# the track dropped them.
SHADOW_AFTER_DROPS = 2
SHADOW_TAKEOVER_DEPTHS = 3
# The window keeps this many frame periods beyond the lag, so the lagged state is still inside it.
WINDOW_MARGIN_FRAMES = 2

__all__ = [
    "ONLINE_OUTPUTS",
    "Estimate",
    "OnlineSmoother",
    "StateEstimate",
    "smooth_online",
    "stream_online",
]


# ---------------------------------------------------------------------------------------------
# What one update returns
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Estimate:
    """Everything one :meth:`OnlineSmoother.update` decided and estimated.

    ``filtered``: the newest frame's state and 6×6 covariance (None without a confirmed track).
    ``lagged_states``: the smoothed estimates that became final with this update, oldest first
    (usually the one frame ``lag`` seconds back; several after a gap, none early in a track);
    :attr:`lagged` is the newest of them.  ``backfill``: when a track is confirmed, the
    estimates of its frames before this one (its hypothesis' detections, smoothed together).
    Per candidate of this frame (aligned with the rows passed in): ``mahalanobis`` (distance
    from the predicted measurement, pixel + depth; NaN without a track), ``accepted`` and
    ``reasons`` ("" accepted, "gate", "other_candidate", "depth_only" = pixel kept and depth
    gated out, "outside_track" = no confirmed track to test it against).
    ``bounces``: bounce decisions inside the window, still revisable; the final ones arrive as
    ``StateEstimate.bounce`` of the lagged states (:attr:`final_bounces`).
    ``withdrawn``: (track, frame, candidate) of detections an earlier update accepted for a track
    found hovering now (:mod:`online_hover`): the track ended, its states not yet output are
    dropped, and those detections count as ``"not_ballistic"``; its filtered estimates at those
    frames, already returned, are to be disregarded.
    """

    frame: int
    t: float
    track: int
    filtered: StateEstimate | None
    lagged_states: tuple[StateEstimate, ...]
    accepted_index: int
    mahalanobis: np.ndarray
    accepted: np.ndarray
    reasons: tuple[str, ...]
    bounces: tuple[BounceEvent, ...] = ()
    backfill: tuple[StateEstimate, ...] = ()
    withdrawn: tuple[tuple[int, int, int], ...] = ()
    _forecaster: _Forecaster | None = field(default=None, repr=False, compare=False)

    @property
    def lagged(self) -> StateEstimate | None:
        """The smoothed estimate ``lag`` seconds back (None until one is available)."""
        return self.lagged_states[-1] if self.lagged_states else None

    @property
    def final_bounces(self) -> tuple[BounceEvent, ...]:
        return tuple(s.bounce for s in self.lagged_states if s.bounce is not None)

    def forecast(self, horizon: float, step: float | None = None) -> Forecast | None:
        """Positions and covariances from the filtered state, ``step`` apart (default: one frame),
        through planes with bounces; None without a confirmed track."""
        if self.filtered is None or self._forecaster is None:
            return None
        return self._forecaster(self.filtered, horizon, step)


@dataclass(frozen=True)
class _Forecaster:
    """``forecast_states`` from an estimate, through the cheap path of :mod:`online_forecast`
    (the same numbers: it is asked for every frame)."""

    forecast: FastForecaster
    frame_period: float

    def __call__(self, start: StateEstimate, horizon: float, step: float | None) -> Forecast:
        step = self.frame_period if step is None else step
        return self.forecast(start.state, start.covariance, start.t, horizon, step)


# ---------------------------------------------------------------------------------------------
# Tentative hypotheses (the batch filter's track management, one frame at a time)
# ---------------------------------------------------------------------------------------------


@dataclass
class _Tentative:
    """A hypothesis not yet confirmed: its EKF state and what it did in each frame."""

    x: np.ndarray
    P: np.ndarray
    t: float
    history: list[HistoryStep] = field(default_factory=list)
    last_hit_time: float = float("-inf")

    def record(self, frame: int, t: float, plane: int, observation: Observation | None) -> None:
        self.history.append(HistoryStep(frame, t, self.x.copy(), self.P.copy(), plane, observation))
        if observation is not None:
            self.last_hit_time = t

    def hits_in_last(self, frames: int) -> int:
        return sum(1 for step in self.history[-frames:] if step.observation is not None)

    def confidence_in_last(self, frames: int) -> float:
        """Mean detector confidence of the detections taken in the last ``frames`` frames."""
        steps = self.history[-frames:]
        return mean_confidence(step.observation.conf for step in steps if step.observation is not None)

    def took_depth(self) -> bool:
        """Whether any of its detections' depths entered."""
        return any(step.observation is not None and step.observation.depth_used for step in self.history)

    def missed_twice(self) -> bool:
        return len(self.history) >= 2 and all(step.observation is None for step in self.history[-2:])

    def confirmable(self, options: SmootherOptions) -> bool:
        return (
            self.hits_in_last(options.confirm_window) >= options.confirm_hits
            and float(np.linalg.norm(self.x[3:])) <= options.max_speed
        )

    def steps_from_first_hit(self) -> list[HistoryStep]:
        first = next(i for i, step in enumerate(self.history) if step.observation is not None)
        return self.history[first:]


@dataclass
class _Shadow:
    """A re-seed of the track on a depth it dropped, scored against it frame by frame."""

    hypothesis: _Tentative
    first_frame: int
    clear_depths: int = 1  # clear depths it used (the seed's included)
    track_drops: int = 1  # clear depths the track dropped over the same frames
    own_drops: int = 0  # depths it dropped itself

    def wins(self, options: SmootherOptions) -> bool:
        return (
            self.hypothesis.confirmable(options)
            and self.clear_depths >= SHADOW_TAKEOVER_DEPTHS
            and self.track_drops >= SHADOW_TAKEOVER_DEPTHS
            and self.own_drops + 2 <= self.track_drops
        )

    def hopeless(self, options: SmootherOptions) -> bool:
        return (
            self.hypothesis.missed_twice()
            or self.own_drops >= 2
            or len(self.hypothesis.history) > 2 * options.confirm_window
        )


def _observation(meas: Measurements, index: int, use_depth: bool, mahalanobis: float) -> Observation:
    discarded = meas.depth_discarded is not None and bool(meas.depth_discarded[index])
    has_depth = discarded or bool(np.isfinite(meas.depth[index]))
    return Observation(
        candidate=index,
        uv=meas.uv[index].copy(),
        depth=float(meas.depth[index]) if use_depth else float("nan"),
        pixel_sigma=float(meas.pixel_sigma[index]),
        depth_sigma=float(meas.depth_sigma[index]),
        mahalanobis=mahalanobis,
        depth_dropped=has_depth and not use_depth,
        conf=float(meas.conf[index]),
        box_min=nan if meas.box_wh is None else float(min(meas.box_wh[index])),
    )


def _depth_gate(
    meas: Measurements, innov: CandidateInnovations, k: int, P: np.ndarray, options: SmootherOptions
) -> float:
    """The χ² gate for candidate k's depth; −1 (no depth passes) where it reads the plane behind."""
    return -1.0 if reads_background(meas, innov, k, P, options.depth_bleed_rate) else options.gate_depth


def _best_inside_gate(innov: CandidateInnovations, options: SmootherOptions) -> int:
    """The candidate with the smallest pixel distance inside the pixel gate, or −1."""
    best, nearest = -1, np.inf
    for index, distance2 in enumerate(innov.pixel_distance2.tolist()):
        if distance2 <= options.gate_pixel and distance2 < nearest:
            best, nearest = index, distance2
    return best


def _follow(
    hypothesis: _Tentative, frame: int, t: float, meas: Measurements, used: np.ndarray, context: OnlineContext
) -> None:
    """Predict a tentative hypothesis to t, take the nearest free candidate inside the gate, record."""
    _follow_all([hypothesis], frame, t, meas, used, context)


def _follow_all(
    hypotheses: list[_Tentative],
    frame: int,
    t: float,
    meas: Measurements,
    used: np.ndarray,
    context: OnlineContext,
) -> None:
    """Predict tentative hypotheses to t, share the free candidates out among them as the batch
    filter does (:func:`gating.assign_nearest`), update and record each; ``used`` marks the taken."""
    options = context.options
    planes = []
    for hypothesis in hypotheses:
        hypothesis.x, hypothesis.P, plane = predict(
            context.model, context.surfaces, hypothesis.x, hypothesis.P, t - hypothesis.t, options
        )
        hypothesis.t = t
        planes.append(plane)
    free = np.flatnonzero(~used)
    innovations = [
        candidate_innovations(context.rig, h.x, h.P, meas, free) if free.size else None for h in hypotheses
    ]
    choice = (
        assign_nearest(
            np.array([innov.pixel_distance2 for innov in innovations]),
            np.array([h.hits_in_last(options.confirm_window) for h in hypotheses]),
            np.array([h.confidence_in_last(options.confirm_window) for h in hypotheses]),
            options.gate_pixel,
        )
        if free.size and hypotheses
        else np.full(len(hypotheses), -1)
    )
    for hypothesis, plane, innov, k in zip(hypotheses, planes, innovations, choice.tolist(), strict=True):
        observation = None
        if k >= 0:
            gate_depth = _depth_gate(meas, innov, k, hypothesis.P, options)
            hypothesis.x, hypothesis.P, use_depth = kalman_step(
                hypothesis.x, hypothesis.P, meas, innov, k, gate_depth
            )
            distance = float(np.sqrt(innov.joint_distance2[k]))
            observation = _observation(meas, int(free[k]), use_depth, distance)
            used[free[k]] = True
        hypothesis.record(frame, t, plane, observation)


def _seed(context: OnlineContext, meas: Measurements, index: int, frame: int, t: float) -> _Tentative:
    rig, surfaces, options = context.rig, context.surfaces, context.options
    seed = seed_depth(rig, surfaces, meas, index, options.depth_bleed_rate)
    start = initial_hypothesis(rig, surfaces, meas, index, options, seed)
    hypothesis = _Tentative(x=start.x, P=start.P, t=t)
    observation = _observation(meas, index, seed.measured, float("nan"))
    hypothesis.record(frame, t, NO_PLANE, observation)
    return hypothesis


@dataclass
class _Gating:
    """This frame's candidates against the confirmed track."""

    mahalanobis: np.ndarray
    accepted: np.ndarray
    reasons: list[str]
    chosen: int = -1
    depth_used: bool = False

    def choose(self, observation: Observation) -> None:
        index = observation.candidate
        self.chosen, self.depth_used = index, observation.depth_used
        self.accepted = np.zeros_like(self.accepted)
        self.accepted[index] = True
        self.reasons[index] = DEPTH_ONLY if observation.depth_dropped else ACCEPTED
        self.mahalanobis = self.mahalanobis.copy()
        self.mahalanobis[index] = observation.mahalanobis

    def withdraw(self, reason: str) -> None:
        """The chosen candidate is not accepted after all (its track ended on it)."""
        if self.chosen >= 0:
            self.accepted = np.zeros_like(self.accepted)
            self.reasons[self.chosen] = reason
            self.chosen, self.depth_used = -1, False

    @staticmethod
    def untested(count: int) -> _Gating:
        return _Gating(np.full(count, np.nan), np.zeros(count, dtype=bool), [OUTSIDE_TRACK] * count)


# ---------------------------------------------------------------------------------------------
# The smoother
# ---------------------------------------------------------------------------------------------


class OnlineSmoother:
    """Fixed-lag smoothing of a live stream of detections: one :meth:`update` per frame.

    ``lag``: seconds between a frame and its smoothed (lagged) estimate.  The window holds
    ``max(lag, options.max_gap)`` seconds of states (plus two frames): the lagged state and the
    frames that wait for a track's next detection are always inside it.  The drag is the
    scene's (``options.estimate_drag`` is a batch option), and each plane's restitution and
    friction are variables of the window, carried from bounce to bounce along a track.
    """

    def __init__(self, scene: Scene, lag: float = 0.5, options: SmootherOptions | None = None) -> None:
        if not (np.isfinite(lag) and lag >= 0):
            raise ValueError(f"lag must be a non-negative number of seconds, got {lag!r}")
        self.scene = scene
        self.lag = float(lag)
        self.options = options or SmootherOptions()
        frame_period = 1.0 / scene.camera.fps
        model = ballistic_model(scene, self.options)
        surfaces = Surfaces(
            planes=contact_planes(scene),
            restitution=np.array([p.restitution for p in scene.planes], dtype=float),
            friction=np.array([p.friction for p in scene.planes], dtype=float),
            names=tuple(p.name for p in scene.planes),
        )
        window = max(self.lag, self.options.max_gap) + WINDOW_MARGIN_FRAMES * frame_period
        # As the batch filter: a new track replaces one that has not seen the ball for this long.
        # After a coast that long, too, a detection re-acquires the ball only once another follows
        # within it (``TrackWindow.confirmed_hit_frame``).
        self._switch_after = self.options.confirm_window * frame_period
        self.context = OnlineContext(
            model, pinhole_rig(scene), surfaces, self.options, window, reacquire_gap=self._switch_after
        )
        self._forecaster = _Forecaster(FastForecaster(model, surfaces, self.options), frame_period)
        warm_up(self.context, self._forecaster.forecast)  # the compiled kernels, before the first frame
        # The surface depth behind each detection serves the batch smoother's depth-bleed test;
        # here only depths are checked against it, in plain floats (prepare_measurements' numpy
        # path is a third of its time per frame).
        self._measurement_scene = replace(scene, planes=())
        self._no_measurements = prepare_measurements(
            Detections.empty(), self._measurement_scene, self.options
        )
        self._background = PixelBackground(scene) if scene.planes else None
        self._window: TrackWindow | None = None
        self._tentatives: list[_Tentative] = []
        # The track's detector confidences over its last frames (None: a frame without one).
        self._recent_confidence: deque[float | None] = deque(maxlen=self.options.confirm_window)
        self._track_count = 0
        self._last: tuple[int, float] | None = None
        self._lost_track = False
        self._lost_to_box = False  # the track ended nearer the camera than its box allows
        self._shadow: _Shadow | None = None
        self._clear_drop_run = 0  # clear depths the track dropped in a row
        self._hover = HoverWatch(float(np.linalg.norm(scene.gravity)), scene.planes, scene.ball.radius)
        self._hovering = False
        self._still_spots = StillSpots()
        self._withdrawn: list[tuple[int, int, int]] = []
        self._held: HeldTrack | None = None  # the lost track's states not yet due
        # (frame, t) of the frames since the oldest state a window may hold: the gap a join fills.
        self._frame_times: deque[tuple[int, float]] = deque(
            maxlen=int(np.ceil(window / frame_period)) + WINDOW_MARGIN_FRAMES
        )
        self.joined_tracks = 0
        """Tracks joined to the lost track before them (``online_stitch``)."""
        self.lost_states = 0
        """States of windows GTSAM failed to update (never output); 0 in every test so far."""
        self.hovering_states = 0
        """States of tracks found hovering (never output as lagged states)."""

    @property
    def track(self) -> int:
        """The confirmed track's id, −1 while there is none."""
        return self._window.track if self._window is not None else -1

    @property
    def window_keys(self) -> int:
        """Variables in the current window's smoother (0 without a track)."""
        return self._window.key_count if self._window is not None else 0

    @property
    def window_factor_slots(self) -> int:
        """Factor slots the current window's ISAM2 holds (used and free)."""
        return self._window.factor_slots if self._window is not None else 0

    @property
    def tentatives(self) -> int:
        """Hypotheses being followed now."""
        return len(self._tentatives)

    @property
    def tracks_started(self) -> int:
        return self._track_count

    @property
    def implausible_states(self) -> int:
        """States never output because they could not be the ball (``TrackWindow._plausible``)."""
        return self.context.implausible[0]

    def update(self, frame: int, t: float, candidates: Detections) -> Estimate:
        """Process one frame's candidates (possibly none); frames and times must increase."""
        frame, t = int(frame), float(t)
        if self._last is not None and (frame <= self._last[0] or not t > self._last[1]):
            raise ValueError(f"frames and times must increase: frame {frame} at t={t} after {self._last}")
        if len(candidates) and np.any(np.asarray(candidates.frame) != frame):
            raise ValueError(f"the candidates passed for frame {frame} belong to other frames")
        self._last = (frame, t)
        self._frame_times.append((frame, t))
        meas = self._measurements(candidates)
        count = len(meas)
        used = np.zeros(count, dtype=bool)
        gating = _Gating.untested(count)
        lagged: list[StateEstimate] = self._held_due(t)
        if self._window is not None and t - self._window.last_hit_time > self.options.max_gap:
            # Frames were skipped past the end of the track (a caller that passes only frames with
            # detections): it ended in one of them, as it would have frame by frame.
            lagged.extend(self._end_track(hold=True))
        window = self._window
        if window is not None:
            try:
                gating = self._follow_track(window, frame, t, meas)
            except WindowUpdateError:
                self._fail_window()
            if gating.chosen >= 0:
                used[gating.chosen] = True
                if gating.depth_used and self._held is not None:
                    self._join_held()  # a depth pins the range that the join test runs back
            if self._window is not None and self._hovering:
                self._drop_hovering_track(t)
                gating.withdraw(NOT_BALLISTIC)
            if self._window is not None:
                self._follow_shadow(frame, t, meas, gating)
                shadow = self._shadow  # a shadow that left the room is already forgotten
                if shadow is not None and shadow.wins(self.options):
                    lagged.extend(self._end_shadowed_track(shadow.first_frame))
                    return self._confirm([shadow.hypothesis], frame, t, gating, lagged)
        # Tentative hypotheses run beside the track on the candidates it did not take: after a
        # racquet hit the track loses the ball, and one of them picks it up.
        _follow_all(self._tentatives, frame, t, meas, used, self.context)
        if self._window is not None and (
            self._lost_track or t - self._window.last_hit_time > self.options.max_gap
        ):
            lagged.extend(self._end_track(hold=True))
        confirmed = [
            h
            for h in self._tentatives
            if h.confirmable(self.options) and self.context.possible(h.x, new=True)
        ]
        window_frames = self.options.confirm_window
        if confirmed and (
            self._window is None
            # A track that has not seen the ball for a confirmation window gives way (a lone
            # detection after a coast does not count: TrackWindow.confirmed_hit_frame).
            or t - self._window.confirmed_hit_time >= self._switch_after
            # The detector is far surer of the tentative's detections (as in the batch filter).
            or max(h.confidence_in_last(window_frames) for h in confirmed)
            >= TAKEOVER_CONFIDENCE_RATIO * self._track_confidence()
        ):
            if self._window is not None:
                lagged.extend(self._end_track(hold=True))
            return self._confirm(confirmed, frame, t, gating, lagged)
        # A hypothesis confirmed beside a healthy track is a second object (a distractor): dropped.
        healthy = self._track_took(frame)
        self._tentatives = [
            h
            for h in self._tentatives
            if not ((healthy or not h.took_depth()) and h.confirmable(self.options))
            and not h.missed_twice()
            and t - h.last_hit_time < TENTATIVE_PATIENCE
            and self.context.possible(h.x, new=True)
        ]
        fresh = ~used
        if self._still_spots and count:
            still = self._still_spots.inside(meas.uv, meas.pixel_sigma, t) & fresh
            for index in np.flatnonzero(still):
                if gating.reasons[index] == OUTSIDE_TRACK:
                    gating.reasons[index] = NOT_BALLISTIC
            fresh &= ~still
        if self._window is not None and gating.chosen >= 0:
            # Beside a track that took a detection: only candidates the detector is far surer of.
            fresh &= meas.conf >= TAKEOVER_CONFIDENCE_RATIO * self._track_confidence()
        self._tentatives.extend(_seed(self.context, meas, int(i), frame, t) for i in np.flatnonzero(fresh))
        if len(self._tentatives) > self.options.max_tentative:
            self._tentatives.sort(
                key=lambda h: (h.hits_in_last(self.options.confirm_window), h.last_hit_time)
            )
            self._tentatives = self._tentatives[-self.options.max_tentative :]
        return self._estimate(frame, t, gating, lagged)

    def finish(self) -> list[StateEstimate]:
        """End of the stream: the lagged estimates still held (the current track ends here)."""
        self._tentatives = []
        held, self._held = self._held, None
        return (held.states if held is not None else []) + self._end_track()

    # --- internals -------------------------------------------------------------------------------

    def _measurements(self, candidates: Detections) -> Measurements:
        if not len(candidates):
            return self._no_measurements
        return prepare_measurements(candidates, self._measurement_scene, self.options, self._background)

    def _track_confidence(self) -> float:
        """Mean detector confidence of the track's detections in its last ``confirm_window`` frames."""
        return mean_confidence(conf for conf in self._recent_confidence if conf is not None)

    def _follow_track(self, window: TrackWindow, frame: int, t: float, meas: Measurements) -> _Gating:
        """Gate the candidates against the track's prediction; extend its window (unless it ends now)."""
        options = self.options
        x_pred, P_pred, plane = window.predict(t)
        count = len(meas)
        gating = _Gating(np.full(count, np.nan), np.zeros(count, dtype=bool), [GATED] * count)
        observation = None
        initial = x_pred
        if count:
            innov = candidate_innovations(self.context.rig, x_pred, P_pred, meas, np.arange(count))
            gating.mahalanobis = np.sqrt(innov.joint_distance2)
            for index in np.flatnonzero(innov.pixel_distance2 <= options.gate_pixel):
                gating.reasons[index] = OTHER_CANDIDATE
            chosen = _best_inside_gate(innov, options)
            if chosen >= 0:
                gate_depth = _depth_gate(meas, innov, chosen, P_pred, options)
                initial, _, use_depth = kalman_step(x_pred, P_pred, meas, innov, chosen, gate_depth)
                observation = _observation(meas, chosen, use_depth, float(gating.mahalanobis[chosen]))
                gating.choose(observation)
        if observation is None and t - window.last_hit_time > options.max_gap:
            return gating  # the track ends in this frame: no state for it
        self._recent_confidence.append(observation.conf if observation is not None else None)
        window.add_frame(frame, t, plane, initial, observation)
        newest = window.newest()[0]
        if not self.context.possible(newest):
            self._lost_track = True  # outside the room or at the camera: not the ball any more
        elif not self.context.possible(newest, min_depth=window.newest_box_depth):
            # Nearer the camera than its box allows: a window without depth sliding into the lens,
            # which the closing iterations would pull further in.
            self._lost_track = self._lost_to_box = True
        if observation is not None:
            u, v = meas.uv[observation.candidate]
            self._hovering = self._hover.note(t, newest, float(u), float(v))
        return gating

    def _fail_window(self) -> None:
        """GTSAM gave up on the window: its unreleased states are lost (counted, never silently)."""
        if self._window is not None:
            self.lost_states += self._window.unreleased
        self._window = None
        self._lost_track = self._lost_to_box = False
        self._forget_shadow()

    def _forget_shadow(self) -> None:
        self._shadow = None
        self._clear_drop_run = 0

    def _drop_hovering_track(self, t: float) -> None:
        """The track hovers: it ends without output, and its blob's pixel becomes a still spot."""
        window = self._window
        assert window is not None
        self._withdrawn.extend((window.track, f, c) for f, c in window.unreleased_detections())
        self.hovering_states += window.unreleased
        self._still_spots.add(*self._hover.last_pixel, t)
        self._window = None
        self._lost_track = self._lost_to_box = False
        self._hovering = False
        self._hover.reset()
        self._forget_shadow()

    def _track_took(self, frame: int) -> bool:
        """Whether the track took a detection in this frame.  Beside such a track a confirmed
        tentative that may not take over yet is a second object, and dropped; beside one that
        missed it, a tentative that took a depth is followed on, since the track may have lost the
        ball.  Dropped there too, a tentative that confirmed before the takeover span ran out was
        lost, and its successors, seeded on the ball's later detections, each confirmed too early
        in turn (real flight at 30 frames/s: 15 frames with true depths after a missed bounce, none
        tracked).  A depthless one is still dropped: on real depthless detections (mcf4ball) the
        ones kept took over with wrong ranges.  The batch filter keeps the stricter rule: there it
        cost sensor-dropout runs more than it gained."""
        return self._window is not None and self._window.last_hit_frame == frame

    def _follow_shadow(self, frame: int, t: float, meas: Measurements, gating: _Gating) -> None:
        """Seed, follow and score the shadow hypothesis of a track that keeps dropping depths."""
        chosen = gating.chosen
        clear_drop = (
            chosen >= 0
            and gating.reasons[chosen] == DEPTH_ONLY
            and clear_of_background(self.context.rig, self.context.surfaces, meas, chosen)
        )
        shadow = self._shadow
        if shadow is None:
            if clear_drop:
                self._clear_drop_run += 1
            elif chosen >= 0 and gating.depth_used:
                self._clear_drop_run = 0
            if self._clear_drop_run >= SHADOW_AFTER_DROPS:
                self._shadow = _Shadow(_seed(self.context, meas, chosen, frame, t), frame)
            return
        # The shadow may take the track's own detection: it is the same ball on another depth.
        _follow(shadow.hypothesis, frame, t, meas, np.zeros(len(meas), dtype=bool), self.context)
        taken = shadow.hypothesis.history[-1].observation
        if taken is not None:
            if taken.depth_used and clear_of_background(
                self.context.rig, self.context.surfaces, meas, taken.candidate
            ):
                shadow.clear_depths += 1
            shadow.own_drops += int(taken.depth_dropped)
        shadow.track_drops += int(clear_drop)
        if shadow.hopeless(self.options) or not self.context.possible(shadow.hypothesis.x, new=True):
            self._forget_shadow()

    def _end_track(self, hold: bool = False) -> list[StateEstimate]:
        """The ended track's remaining states.  With ``hold`` (the track lost the ball) those not
        yet due are held for the next track to join (``online_stitch``); a held track before it
        goes out now."""
        window, self._window = self._window, None
        into_camera, self._lost_track, self._lost_to_box = self._lost_to_box, False, False
        self._forget_shadow()
        if window is None:
            return []
        hold = hold and not into_camera
        observations = window.unreleased_observations() if hold else {}  # flush forgets them
        try:
            states = window.flush(iterate=not into_camera)
        except WindowUpdateError:
            self._window = window
            self._fail_window()
            return []
        if not hold or not states:
            return states
        return self._hold(window.track, states, observations)

    def _end_shadowed_track(self, first_frame: int) -> list[StateEstimate]:
        """End the track its shadow replaces.  Its unreleased states over the shadow's frames
        are replaced by the shadow's own; those before are held for the shadow's track to join
        (``online_stitch``) with their pixels alone: the depths the track took led it off the
        range that the shadow's depths have (a held track before it goes out now)."""
        window = self._window
        assert window is not None
        observations = window.unreleased_observations()
        states = [s for s in self._end_track() if s.frame < first_frame]
        if not states:
            return []
        pixels = {frame: replace(observation, depth=nan) for frame, observation in observations.items()}
        return self._hold(window.track, states, pixels)

    def _hold(
        self, track: int, states: list[StateEstimate], observations: dict[int, Observation]
    ) -> list[StateEstimate]:
        """Hold an ended track's states (with the detections of their frames) for the next track
        to join; the held track before it goes out now."""
        kept = {s.frame: observations[s.frame] for s in states if s.frame in observations}
        previous, self._held = self._held, HeldTrack(track, states, kept)
        return previous.states if previous is not None else []

    def _held_due(self, t: float) -> list[StateEstimate]:
        held = self._held
        if held is None:
            return []
        due = held.due(t, self.lag)
        if not held.states:
            self._held = None
        return due

    def _join_held(self) -> None:
        """Join the track to the held track before it where its flight, run back, passes through
        the held detections (``online_stitch.joined_history``): the window then spans both, under
        the held track's id, and the held states are its own now, output at their lag."""
        held, window = self._held, self._window
        if held is None or window is None or window.track == held.track:
            return
        steps = window.history()
        if steps is None:
            return
        first = steps[0]
        last_held = held.states[-1].frame
        gap = [(f, t) for f, t in self._frame_times if last_held < f < first.frame]
        history = joined_history(self.context, held, gap, steps, (first.state, first.covariance))
        if history is None:
            return
        try:
            joined = TrackWindow(self.context, held.track, history)
        except WindowUpdateError:
            return
        # One flight must explain both about as well as each explains its own: the χ² the join
        # adds is that of the 6 continuity constraints it imposes (the racquet-hit test's).
        added = joined.chi2 - window.chi2 - held_chi2(self.context, held)
        if not added <= self.options.hit_test_threshold:
            return
        self._window, self._held = joined, None
        self.joined_tracks += 1

    def _confirm(
        self, confirmed: list[_Tentative], frame: int, t: float, gating: _Gating, lagged: list[StateEstimate]
    ) -> Estimate:
        """Start a track's window from the best confirmed hypothesis (from its first detection on)."""
        options = self.options
        best = max(confirmed, key=lambda h: (h.hits_in_last(options.confirm_window), -np.trace(h.P[:3, :3])))
        self._tentatives = []
        steps = best.steps_from_first_hit()
        try:
            window = TrackWindow(self.context, self._track_count, steps)
        except WindowUpdateError:
            self.lost_states += len(steps)
            return self._estimate(frame, t, gating, lagged)
        self._track_count += 1
        self._window = window
        self._join_held()
        window = self._window
        self._hover.reset()
        self._hovering = False
        self._recent_confidence.clear()
        for step in steps[-self.options.confirm_window :]:
            self._recent_confidence.append(step.observation.conf if step.observation is not None else None)
        newest = steps[-1].observation
        if newest is not None:
            # The hypothesis took this candidate before there was a track to gate it against.
            gating.choose(newest)
        try:
            backfill = tuple(window.estimate_at(step.frame) for step in steps[:-1])
        except WindowUpdateError:
            self._fail_window()
            backfill = ()
        return self._estimate(frame, t, gating, lagged, backfill)

    def _estimate(
        self,
        frame: int,
        t: float,
        gating: _Gating,
        lagged: list[StateEstimate],
        backfill: tuple[StateEstimate, ...] = (),
    ) -> Estimate:
        window = self._window
        filtered = None
        bounces: tuple[BounceEvent, ...] = ()
        if window is not None and window.newest_frame == frame:
            try:
                x, P = window.newest()
                released = window.release(t, self.lag)
            except WindowUpdateError:
                self._fail_window()
                return self._estimate(frame, t, gating, lagged, backfill)
            filtered = StateEstimate(
                frame=frame,
                t=t,
                track=window.track,
                state=x,
                covariance=P,
                candidate=gating.chosen,
                depth_used=gating.depth_used,
                mahalanobis=float(gating.mahalanobis[gating.chosen]) if gating.chosen >= 0 else float("nan"),
                bounce=window.newest_bounce,
            )
            lagged.extend(released)
            bounces = window.pending_bounces
        return Estimate(
            frame=frame,
            t=t,
            track=-1 if window is None else window.track,
            filtered=filtered,
            lagged_states=tuple(lagged),
            accepted_index=gating.chosen,
            mahalanobis=gating.mahalanobis,
            accepted=gating.accepted,
            reasons=tuple(gating.reasons),
            bounces=bounces,
            backfill=backfill,
            withdrawn=self._take_withdrawn(),
            _forecaster=self._forecaster,
        )

    def _take_withdrawn(self) -> tuple[tuple[int, int, int], ...]:
        withdrawn, self._withdrawn = tuple(self._withdrawn), []
        return withdrawn


# ---------------------------------------------------------------------------------------------
# Replaying a recording, and streaming
# ---------------------------------------------------------------------------------------------


def smooth_online(
    detections: Detections,
    scene: Scene,
    *,
    forecast: float = 0.0,
    lag: float = 0.5,
    online_output: OnlineOutput = "lagged",
    options: SmootherOptions | None = None,
) -> Track:
    """Replay a recording through :class:`OnlineSmoother`, frame by frame, as it would run live.

    ``online_output="lagged"`` writes for each frame its estimate ``lag`` seconds later (the
    smoothed one); ``"filtered"`` the zero-latency one.  ``Track.verdicts`` says per detection row
    whether it was accepted and its Mahalanobis distance from the prediction it was gated
    against.  ``forecast`` seconds of forecast rows follow the last row of each track.
    """
    if online_output not in ONLINE_OUTPUTS:
        raise ValueError(f"online_output must be one of {', '.join(ONLINE_OUTPUTS)}, got {online_output!r}")
    smoother = OnlineSmoother(scene, lag, options)
    recorder = _Recorder(np.asarray(detections.has_depth), online_output)
    for frame, t, rows in replay_frames(detections, scene.camera.fps):
        estimate = smoother.update(frame, t, detections.subset(rows))
        recorder.add(estimate, rows)
    recorder.add_final(smoother.finish())
    return recorder.track(smoother, forecast)


def replay_frames(detections: Detections, fps: float) -> Iterator[tuple[int, float, np.ndarray]]:
    """Every frame from the first detection's to the last one's: (frame, t, its detection rows).

    A frame's time is its first row's ``t``; frames without rows get times interpolated between
    their neighbours (the camera's frame period outside).
    """
    if len(detections) == 0:
        return
    frames = np.asarray(detections.frame)
    first_rows = np.flatnonzero(np.r_[True, np.diff(frames) != 0])
    all_frames = np.arange(int(frames[0]), int(frames[-1]) + 1)
    times = frame_times(all_frames, frames[first_rows], np.asarray(detections.t)[first_rows], fps)
    if np.any(np.diff(times) <= 0):
        bad = int(all_frames[1:][np.diff(times) <= 0][0])
        raise InputError("detections", None, "t", f"times must increase with the frame number (frame {bad})")
    bounds = (
        np.searchsorted(frames, all_frames, side="left"),
        np.searchsorted(frames, all_frames, side="right"),
    )
    for frame, t, start, stop in zip(all_frames, times, *bounds, strict=True):
        yield int(frame), float(t), np.arange(start, stop)


class _Recorder:
    """Collects the rows one output mode writes, the final bounces and the per-detection verdicts."""

    def __init__(self, has_depth: np.ndarray, output: OnlineOutput) -> None:
        rows = has_depth.shape[0]
        self.has_depth = has_depth
        self.output = output
        self.states: list[StateEstimate] = []
        self.bounces: list[BounceEvent] = []
        self.row_of: dict[tuple[int, int], int] = {}  # (frame, candidate) → detection row
        self.mahalanobis = np.full(rows, np.nan)
        self.reason = np.full(rows, OUTSIDE_TRACK, dtype=object)
        self.withdrawn: set[tuple[int, int, int]] = set()  # (track, frame, candidate) of hovering tracks

    def add(self, estimate: Estimate, rows: np.ndarray) -> None:
        for candidate, row in enumerate(rows):
            self.row_of[(estimate.frame, candidate)] = int(row)
        self.mahalanobis[rows] = estimate.mahalanobis
        self.reason[rows] = np.array(estimate.reasons, dtype=object)
        if self.output == "filtered":
            self.states.extend(estimate.backfill)
            if estimate.filtered is not None:
                self.states.append(estimate.filtered)
        else:
            self.states.extend(estimate.lagged_states)
        self.bounces.extend(estimate.final_bounces)
        if estimate.withdrawn:
            self.withdrawn.update(estimate.withdrawn)
            # Filtered rows already taken for a track that turned out to hover go (lagged ones
            # never came: the track's unreleased states were dropped).
            gone = {(track, frame) for track, frame, _ in estimate.withdrawn}
            self.states = [s for s in self.states if (s.track, s.frame) not in gone]

    def add_final(self, remaining: list[StateEstimate]) -> None:
        if self.output == "lagged":
            self.states.extend(remaining)
        self.bounces.extend(s.bounce for s in remaining if s.bounce is not None)

    def verdicts(self) -> DetectionVerdicts:
        count = self.reason.shape[0]
        accepted = np.zeros(count, dtype=bool)
        depth_accepted = np.zeros(count, dtype=bool)
        reason = self.reason.copy()
        mahalanobis = self.mahalanobis.copy()
        for state in self.states:
            if state.candidate < 0:
                continue
            row = self.row_of[(state.frame, state.candidate)]
            accepted[row] = True
            depth_accepted[row] = state.depth_used
            mahalanobis[row] = state.mahalanobis
            if reason[row] not in (ACCEPTED, DEPTH_ONLY):
                # A tentative hypothesis' detection, accepted at confirmation.
                reason[row] = DEPTH_ONLY if self.has_depth[row] and not state.depth_used else ACCEPTED
        reason[~accepted & np.isin(reason, [ACCEPTED, DEPTH_ONLY])] = OUTSIDE_TRACK
        for _, frame, candidate in self.withdrawn:
            row = self.row_of[(frame, candidate)]
            if not accepted[row]:
                reason[row] = NOT_BALLISTIC
        return DetectionVerdicts(accepted, mahalanobis, depth_accepted, reason)

    def track(self, smoother: OnlineSmoother, forecast: float) -> Track:
        states = sorted(self.states, key=lambda s: (s.track, s.frame))
        parts = [_rows_track(states)] if states else []
        if forecast > 0:
            for track_id in sorted({s.track for s in states}):
                last = max((s for s in states if s.track == track_id), key=lambda s: s.frame)
                parts.append(_forecast_track(smoother, last, forecast))
        track = Track.concatenate(parts) if parts else _rows_track([])
        restitution = {b.plane: b.restitution for b in self.bounces if np.isfinite(b.restitution)}
        return replace(
            track, bounces=tuple(self.bounces), plane_restitution=restitution, verdicts=self.verdicts()
        )


def _rows_track(states: list[StateEstimate]) -> Track:
    """Estimates as Track rows (status observed / filled)."""
    count = len(states)
    return Track(
        frame=np.array([s.frame for s in states], dtype=np.int64),
        t=np.array([s.t for s in states], dtype=float),
        position=np.array([s.state[:3] for s in states], dtype=float).reshape(count, 3),
        velocity=np.array([s.state[3:] for s in states], dtype=float).reshape(count, 3),
        covariance=np.array([s.covariance for s in states], dtype=float).reshape(count, 6, 6),
        status=np.array(["observed" if s.observed else "filled" for s in states], dtype=object),
        track_id=np.array([s.track for s in states], dtype=np.int64),
    )


def _forecast_track(smoother: OnlineSmoother, last: StateEstimate, horizon: float) -> Track:
    fc = smoother._forecaster(last, horizon, None)
    count = fc.t.shape[0]
    return Track(
        frame=last.frame + np.arange(1, count + 1),
        t=fc.t,
        position=fc.state[:, :3],
        velocity=fc.state[:, 3:],
        covariance=fc.covariance,
        status=np.full(count, "forecast", dtype=object),
        track_id=np.full(count, last.track),
    )


def fill_frame_gaps(chunks: Iterable[Detections]) -> Iterator[tuple[int, float, Detections]]:
    """(frame, t, candidates) for every frame from the first chunk on, as the chunks arrive.

    Frames between two chunks had no detection; their times are interpolated between the two.
    """
    previous: tuple[int, float] | None = None
    for chunk in chunks:
        if len(chunk) == 0:
            continue
        frame, t = int(chunk.frame[0]), float(chunk.t[0])
        if previous is not None:
            gap_frames = np.arange(previous[0] + 1, frame)
            fractions = (gap_frames - previous[0]) / (frame - previous[0])
            for gap_frame, fraction in zip(gap_frames, fractions, strict=True):
                yield int(gap_frame), previous[1] + float(fraction) * (t - previous[1]), Detections.empty()
        yield frame, t, chunk
        previous = (frame, t)


@dataclass
class StreamSummary:
    """What a stream run did: frames processed, rows written, and every candidate's fate.

    ``candidates`` counts as :meth:`DetectionVerdicts.counts` does: ``accepted`` rows, and the
    rows of each rejection reason (``depth_only`` rows are accepted too).
    """

    frames: int = 0
    rows: int = 0
    forecast_rows: int = 0
    tracks: int = 0
    bounces: int = 0
    lost_states: int = 0
    implausible_states: int = 0
    candidates: dict[str, int] = field(default_factory=dict)
    # Frames decided without a track: their candidates count as outside_track unless a track
    # confirmed later takes one of them (then it is accepted).
    _untracked: dict[int, int] = field(default_factory=dict, repr=False)

    def decided(self, estimate: Estimate, horizon_frames: int) -> None:
        for reason in estimate.reasons:
            if reason != ACCEPTED:
                self._add(reason, 1)
        if estimate.track < 0 and estimate.reasons:
            self._untracked[estimate.frame] = len(estimate.reasons)
        for frame in [f for f in self._untracked if f < estimate.frame - horizon_frames]:
            del self._untracked[frame]

    def emitted(self, rows: list[StateEstimate]) -> None:
        for row in rows:
            if not row.observed:
                continue
            self._add("accepted", 1)
            if self._untracked.pop(row.frame, 0):
                self._add(OUTSIDE_TRACK, -1)

    def _add(self, key: str, count: int) -> None:
        self.candidates[key] = self.candidates.get(key, 0) + count
        if self.candidates[key] == 0:
            del self.candidates[key]


def stream_online(
    chunks: Iterable[Detections],
    scene: Scene,
    write: Callable[[Track], None],
    *,
    lag: float = 0.5,
    online_output: OnlineOutput = "lagged",
    forecast: float = 0.0,
    options: SmootherOptions | None = None,
) -> StreamSummary:
    """Run the online smoother over detections as they arrive (one chunk per frame) and ``write``
    each estimate row as soon as it exists (``online_output`` as in :func:`smooth_online`);
    ``forecast`` seconds of forecast rows follow the last row of each track when it ends.

    The candidates' fates are counted per reason in the summary: nothing is dropped silently
    (in ``lagged`` output, a candidate accepted by a hypothesis that never became a track
    counts as ``outside_track``).
    """
    if online_output not in ONLINE_OUTPUTS:
        raise ValueError(f"online_output must be one of {', '.join(ONLINE_OUTPUTS)}, got {online_output!r}")
    smoother = OnlineSmoother(scene, lag, options)
    summary = StreamSummary()
    horizon_frames = int(np.ceil(2 * smoother.context.window * scene.camera.fps))
    last_row: dict[int, StateEstimate] = {}

    def emit(rows: list[StateEstimate], ended: bool) -> None:
        if rows:
            write(_rows_track(rows))
            summary.rows += len(rows)
            summary.emitted(rows)
            for row in rows:
                last_row[row.track] = row
        for track_id in [k for k in last_row if ended or k != smoother.track]:
            row = last_row.pop(track_id)
            if forecast > 0:
                rows_out = _forecast_track(smoother, row, forecast)
                write(rows_out)
                summary.forecast_rows += len(rows_out)

    for frame, t, candidates in fill_frame_gaps(chunks):
        estimate = smoother.update(frame, t, candidates)
        summary.frames += 1
        summary.decided(estimate, horizon_frames)
        summary.bounces += len(estimate.final_bounces)
        if online_output == "filtered":
            rows = [*estimate.backfill, *([estimate.filtered] if estimate.filtered is not None else [])]
        else:
            rows = list(estimate.lagged_states)
        emit(rows, ended=False)
    remaining = smoother.finish()
    summary.bounces += sum(1 for row in remaining if row.bounce is not None)
    emit(remaining if online_output == "lagged" else [], ended=True)
    summary.tracks = smoother.tracks_started
    summary.lost_states = smoother.lost_states
    summary.implausible_states = smoother.implausible_states
    return summary
