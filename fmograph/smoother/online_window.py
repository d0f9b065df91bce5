"""One confirmed track's sliding window: a GTSAM ``IncrementalFixedLagSmoother`` over ballistic states.

Variables: one state ``[p, v]`` per frame (key = frame number, timestamp = frame time) and one
``[restitution, friction]`` per plane the track bounces on (timestamp = its latest bounce).
Factors: those of :mod:`factors.gtsam_adapters`, memoised (their linearisation is re-used while
their variables stay put) — a motion factor per interval, or a bounce factor where the filter's
prediction meets a plane, and a pixel(+depth) factor per accepted detection.
No robust kernels: candidates are gated before they enter (:mod:`fmograph.smoother.gating`).

Bounce decisions are revised while they are young: after each update the last few intervals are
re-tested from the smoothed states (as the batch smoother re-schedules them), and a changed
decision swaps the factor.  Nothing that has been output is ever changed; a revision only moves
the estimates that are still inside the window.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from math import sqrt

import gtsam
import numpy as np

from factors.gtsam_adapters import (
    bounce_factor,
    motion_factor,
    pixel_depth_factor,
    pixel_factor,
    rolling_factor,
    state_prior,
)
from factors.motion import BallisticModel
from fmograph.model import BounceEvent
from fmograph.smoother.compiled import motion as compiled_motion
from fmograph.smoother.compiled.bounce import bounce_map_of
from fmograph.smoother.compiled.measurement import camera_residual_of
from fmograph.smoother.filter import (
    NO_PLANE,
    Surfaces,
    bounce_noise,
    first_contact,
    plane_contact_time,
    predict,
)
from fmograph.smoother.forecast import resting_on, rolling_transition
from fmograph.smoother.graph import ROLL_ACCEL_PSD, ROLL_CONTACT_SIGMA, ROLL_NORMAL_SPEED_SIGMA, rolling_plane
from fmograph.smoother.options import SmootherOptions
from fmograph.smoother.setup import PinholeRig, box_min_depth

# Intervals whose bounce decision is re-tested after each update (the newest ones: later data
# barely moves older states, and a revision must stay well inside the window).
REVISED_INTERVALS = 3
# A state this far beyond a plane, or this close to the camera plane, cannot be the ball: the track
# following it is lost (and its projection would make the linear system degenerate).
ROOM_TOLERANCE = 0.3  # m; a missed bounce is re-decided long before the estimate gets this far
MIN_CAMERA_DEPTH = 0.2  # m
# Gauss–Newton passes when a window is built and when it is flushed (ISAM2 does one per update).
EXTRA_ITERATIONS = 3
RELINEARIZE_THRESHOLD = 1.2
RELINEARIZE_SKIP = 1


@dataclass(frozen=True)
class Observation:
    """An accepted detection, ready for a measurement factor (depth NaN when not used)."""

    candidate: int  # row among that frame's candidates
    uv: np.ndarray  # (2,) undistorted pixels
    depth: float
    pixel_sigma: float
    depth_sigma: float
    mahalanobis: float  # distance from the prediction it was gated against (NaN for a seed)
    depth_dropped: bool = False  # it had a depth that failed the depth gate
    conf: float = 1.0  # the detector's confidence in it
    box_min: float = float("nan")  # its box's smaller side (px)

    @property
    def depth_used(self) -> bool:
        return bool(np.isfinite(self.depth))


@dataclass(frozen=True)
class HistoryStep:
    """One frame of a hypothesis before its track was confirmed."""

    frame: int
    t: float
    state: np.ndarray  # the hypothesis' filtered state
    covariance: np.ndarray
    plane: int  # bounce plane of the interval ending here (NO_PLANE if none)
    observation: Observation | None


@dataclass(frozen=True)
class StateEstimate:
    """The estimate of one frame of one track.

    ``observed``: a detection was accepted in this frame (``candidate`` is its row among the
    frame's candidates, ``depth_used`` whether its depth entered, ``mahalanobis`` its distance
    from the prediction).  ``bounce`` is the bounce in the interval that ends at this frame.
    """

    frame: int
    t: float
    track: int
    state: np.ndarray  # (6,)
    covariance: np.ndarray  # (6, 6)
    candidate: int = -1
    depth_used: bool = False
    mahalanobis: float = float("nan")
    bounce: BounceEvent | None = None

    @property
    def observed(self) -> bool:
        return self.candidate >= 0


@dataclass(frozen=True)
class OnlineContext:
    """What every window of a stream shares."""

    model: BallisticModel
    rig: PinholeRig
    surfaces: Surfaces
    options: SmootherOptions
    window: float  # seconds of states the smoother keeps
    reacquire_gap: float = float("inf")
    """Seconds without a detection after which the track's next one re-acquires the ball only
    once another follows within this long (``TrackWindow.confirmed_hit_frame``)."""
    implausible: list[int] = field(default_factory=lambda: [0], repr=False)
    """States not output because they cannot be the ball (``TrackWindow._plausible``): one count."""
    normals: np.ndarray = field(init=False, repr=False)
    offsets: np.ndarray = field(init=False, repr=False)
    # The same planes, gravity and camera axis as plain floats: the tests below run every frame
    # on one to three states, where numpy's cost per call is most of the time.
    _planes: tuple[tuple[float, float, float, float], ...] = field(init=False, repr=False)
    gravity_magnitude: float = field(init=False, repr=False)
    _optical_axis: tuple[float, float, float, float, float, float] = field(init=False, repr=False)
    floor: int = field(init=False, repr=False)
    """The plane a ball may roll on (``graph.rolling_plane``), or NO_PLANE."""
    rolling_model: BallisticModel = field(init=False, repr=False)
    """``model`` with the white acceleration of a rolling ball (``graph.ROLL_ACCEL_PSD``)."""
    camera_residual: Callable[..., tuple[np.ndarray, np.ndarray]] = field(init=False, repr=False)
    """The rig's camera residual for one state, compiled (``compiled.measurement.camera_residual_of``)."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "normals", self.surfaces.normals)
        object.__setattr__(self, "offsets", self.surfaces.offsets)
        planes = tuple(
            (*normal, offset)
            for normal, offset in zip(self.normals.tolist(), self.offsets.tolist(), strict=True)
        )
        object.__setattr__(self, "_planes", planes)
        object.__setattr__(self, "gravity_magnitude", float(np.linalg.norm(self.model.gravity)))
        axis = self.rig.rotation[:, 2].tolist()  # p_cam_z = (p − t)·R[:, 2]
        object.__setattr__(self, "_optical_axis", (*axis, *self.rig.translation.tolist()))
        object.__setattr__(self, "floor", rolling_plane(self.surfaces, self.model.gravity))
        object.__setattr__(self, "rolling_model", replace(self.model, accel_psd=ROLL_ACCEL_PSD))
        object.__setattr__(self, "camera_residual", camera_residual_of(self.rig))

    def rests(self, x: np.ndarray) -> bool:
        """Whether state x rests on the floor (``forecast.resting_on``): its next interval rolls."""
        return self.floor != NO_PLANE and resting_on(self.surfaces.planes[self.floor], x)

    def possible(self, x: np.ndarray, *, new: bool = False, min_depth: float = 0.0) -> bool:
        """Whether a state can be the ball: inside the room (give or take) and in front of the
        camera, by ``MIN_CAMERA_DEPTH`` or ``min_depth`` (its box's ``setup.box_min_depth``).

        A track may follow the ball past a table's edge and below its level; a ``new`` hypothesis
        there is far likelier a depth bled to the floor or wall behind (the camera looks down on
        the table), so for one a surface with edges bounds the room as if it had none.
        """
        px, py, pz = x[:3].tolist()
        for index, (nx, ny, nz, offset) in enumerate(self._planes):
            outside = nx * px + ny * py + nz * pz - offset < -ROOM_TOLERANCE
            if outside and (new or self.over_surface(index, x)):
                return False
        return self.camera_depth(x) > max(MIN_CAMERA_DEPTH, min_depth)

    def camera_depth(self, x: np.ndarray) -> float:
        """The state's depth along the camera's optical axis (m)."""
        px, py, pz = x[:3].tolist()
        ax, ay, az, tx, ty, tz = self._optical_axis
        return ((px - tx) * ax + (py - ty) * ay) + (pz - tz) * az

    def box_min_depth(self, observation: Observation | None) -> float:
        """The least camera depth the observation's box allows (0 without one)."""
        if observation is None:
            return 0.0
        focal = 0.5 * (self.rig.fx + self.rig.fy)
        return box_min_depth(observation.box_min, focal, self.rig.radius)

    def over_surface(self, plane: int, x: np.ndarray) -> bool:
        """Whether the state lies over (or under) the plane's surface: inside its extent, if it has one."""
        surface = self.surfaces.planes[plane]
        return surface.extent is None or bool(surface.over(x[None, :3])[0])

    def near_plane(self, states: np.ndarray, dt: np.ndarray) -> np.ndarray:
        """(N,) whether each state might reach a plane within its dt (first_contact's reach test)."""
        planes = self.surfaces.contact_arrays[0]  # the same planes as (planes, 4) normal, offset
        return compiled_motion.near_planes(planes, states, dt, self.gravity_magnitude)

    def far_from_planes(self, x: np.ndarray, reach: float) -> bool:
        """Whether the position of state x is more than ``reach`` from every plane."""
        px, py, pz = x[:3].tolist()
        return all(nx * px + ny * py + nz * pz - offset > reach for nx, ny, nz, offset in self._planes)


@dataclass
class _Frame:
    """A state in the window, waiting for its lagged output."""

    frame: int
    t: float
    observation: Observation | None
    min_depth: float = 0.0  # the least camera depth its (or the last) detection's box allows


@dataclass
class _Interval:
    """The motion or bounce factor from state ``previous`` to the state after it."""

    previous: int
    key: int
    dt: float
    plane: int
    slot: int = -1  # its ISAM2 factor slot
    event: BounceEvent | None = None
    rolling: bool = False  # a rolling factor on the context's floor (plane is then NO_PLANE)


ROLL_ENTRY_SIGMA = 0.05
"""m: a track starts rolling on the floor only where its height above it is known this well
(after a bounce, a few cm; a depthless estimate that wanders near the floor, tens of cm)."""
ROLL_CONFIRM_FRAMES = 4
"""… and only once the states of this many frames before the newest rest on it too, and those
frames and the newest all have an accepted detection, ``ROLL_ENTRY_DEPTHS`` of them with depth."""
ROLL_ENTRY_DEPTHS = 3


class WindowUpdateError(RuntimeError):
    """GTSAM could not update the window (a degenerate linear system): the track cannot go on."""


class TrackWindow:
    """The fixed-lag smoother of one confirmed track (a new one per track)."""

    def __init__(self, context: OnlineContext, track: int, history: Sequence[HistoryStep]) -> None:
        """Start from a confirmed hypothesis' frames (from its first accepted detection on).

        The hypothesis' frames are smoothed together, as the batch smoother smooths a segment's
        first frames (with the seed's own broad prior on the first state).
        """
        self.context = context
        self.track = track
        params = gtsam.ISAM2Params()
        # Reuse the slots of marginalised factors: the factor list must not grow over a long rally.
        params.findUnusedFactorSlots = True
        # Re-linearise a variable once its estimate has moved by more than RELINEARIZE_THRESHOLD
        # (norm of its [m, m/s] delta), checked at every update.  GTSAM's default (0.1, every
        # 10th update) re-linearised much of the window at once, a batch step of 2–3 ms, while
        # the camera and motion factors barely change at a centimetre's scale.  bench_online's
        # accuracy table was no worse anywhere from 0.5 to 1.5 (lagged ADE a little better; one
        # filtered run, scenario 3 seed 1, swings between 19 and 32 cm with the exact value),
        # 2.0 was worse; 1.0–1.2 were the fastest.
        params.setRelinearizeThreshold(RELINEARIZE_THRESHOLD)
        params.relinearizeSkip = RELINEARIZE_SKIP
        self._smoother = gtsam.IncrementalFixedLagSmoother(context.window, params)
        self._pending: deque[_Frame] = deque()
        self._early: list[StateEstimate] = []  # output before a jump in time marginalised them
        self._deferred = _Batch()  # bounce revisions waiting for the next update
        self._times: dict[int, float] = {}
        # Per recent frame: None without a detection, else whether its depth was used.
        self._recent: deque[bool | None] = deque(maxlen=ROLL_CONFIRM_FRAMES + 1)
        self._box_depth = (0.0, 0.0)  # (t, box_min_depth) of the newest detection
        self._detected_plausible = True  # whether the last detected state output could be the ball
        self._intervals: dict[int, _Interval] = {}  # by the key of the later state
        self._surface_key: dict[int, int] = {}
        self._surface_used: dict[int, float] = {}
        self._surface_belief: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._surface_count = 0
        self._surfaces_in_smoother: set[int] = set()  # surface keys a finished update holds
        self._released: tuple[int, np.ndarray] | None = None  # the last output (frame, state)
        self._newest: tuple[np.ndarray, np.ndarray] | None = None
        self._estimates: dict[int, np.ndarray] = {}  # this update's, by key (``_estimate``)
        self.last_hit_frame = -1
        self.last_hit_time = float("-inf")
        # The last detection that followed another within ``context.reacquire_gap``: after a long
        # coast a lone detection inside the grown gate may be clutter, and the states coasted up
        # to it are output only once the next detection confirms it (M of N, as a track starts).
        self.confirmed_hit_frame = -1
        self.confirmed_hit_time = float("-inf")
        self.newest_frame = -1
        self.newest_t = float("nan")

        batch = _Batch()
        # The first step is the hypothesis' seed: its state and covariance come from its detection
        # alone (the ray, the depth or the room's extent along the ray, a broad velocity), so they
        # are that detection's factor and a weak physical prior at once.
        first = history[0]
        batch.graph.add(state_prior(first.frame, first.state, first.covariance))
        for previous, step in zip([None, *history[:-1]], history, strict=True):
            batch.values.insert(step.frame, np.asarray(step.state, dtype=float))
            batch.timestamps[step.frame] = step.t
            if previous is not None:
                interval = _Interval(previous.frame, step.frame, step.t - previous.t, step.plane)
                self._add_interval(batch, interval, previous.state, step.t)
                self._add_observation(batch, step.frame, step.observation)
            self._note_frame(step.frame, step.t, step.observation)
        self._update(batch)
        for _ in range(EXTRA_ITERATIONS):
            self._update(_Batch())
        for interval in self._intervals.values():
            self._set_event(interval, self._estimate(interval.previous), self._estimate(interval.key))

    # ------------------------------------------------------------------------------------------
    # Per frame
    # ------------------------------------------------------------------------------------------

    def newest(self) -> tuple[np.ndarray, np.ndarray]:
        """The newest state's estimate and marginal covariance: the filtered (zero-latency) estimate."""
        if self._newest is None:
            P = self._marginal(self.newest_frame)
            self._newest = (self._estimate(self.newest_frame).copy(), 0.5 * (P + P.T))
        return self._newest

    def predict(self, t: float) -> tuple[np.ndarray, np.ndarray, int]:
        """The filter's prediction from the newest estimate to time t (through at most one bounce;
        rolling on, from a state resting on the floor)."""
        x, P = self.newest()
        if self.context.rests(x):
            context = self.context
            x_new, F, Q = rolling_transition(
                context.model, context.surfaces, context.floor, x, t - self.newest_t
            )
            P_new = F @ P @ F.T + Q
            return x_new, 0.5 * (P_new + P_new.T), NO_PLANE
        return predict(
            self.context.model, self.context.surfaces, x, P, t - self.newest_t, self.context.options
        )

    def add_frame(
        self, frame: int, t: float, plane: int, initial: np.ndarray, observation: Observation | None
    ) -> None:
        """Append the state of ``frame``: a bounce factor on ``plane`` (or a motion factor) and the detection.

        ``initial`` is where the new state's linearisation starts (the filter's updated state).
        """
        previous_state, _ = self.newest()
        batch, self._deferred = self._deferred, _Batch()
        batch.values.insert(frame, np.asarray(initial, dtype=float))
        batch.timestamps[frame] = t
        rolling = plane == NO_PLANE and self._starts_rolling(previous_state)
        interval = _Interval(self.newest_frame, frame, t - self.newest_t, plane, rolling=rolling)
        self._add_interval(batch, interval, previous_state, t)
        self._add_observation(batch, frame, observation)
        # A state this update will marginalise (after a jump in time) is output now, while it can be.
        while self._pending and self._pending[0].t < t - self.context.window:
            self._early.append(self._output(self._pending.popleft()))
        self._note_frame(frame, t, observation)
        self._retire_surfaces(t)
        self._update(batch)
        self._set_event(interval, previous_state, initial)
        self._revise_bounces()
        self._forget_old_intervals()

    def _starts_rolling(self, state: np.ndarray) -> bool:
        """Whether the interval after the newest state rolls: it already rolls, or the state rests
        on the floor, the window knows its height, and the frames before confirm it (module
        constants ``ROLL_*``; an estimate that merely passes near the floor would stay held on it)."""
        if not self.context.rests(state):
            return False
        newest = self._intervals.get(self.newest_frame)
        if newest is not None and newest.rolling:
            return True
        # Detected, with depth: without it a ball flying along the rays explains the pixels as
        # well (real depthless detections of a tennis court made tracks land there and roll).
        recent = list(self._recent)
        if len(recent) < self._recent.maxlen or None in recent or sum(recent) < ROLL_ENTRY_DEPTHS:
            return False
        normal = self.context.surfaces.planes[self.context.floor].normal
        covariance = self.newest()[1]
        if not float(normal @ covariance[:3, :3] @ normal) < ROLL_ENTRY_SIGMA**2:
            return False
        # The frames before rest too, as smoothed now: a filtered state at a bounce averages the
        # ball's fall and rise, so it may seem to rest at the contact of a hop.
        earlier = sorted(key for key in self._times if key < self.newest_frame)[-ROLL_CONFIRM_FRAMES:]
        return len(earlier) == ROLL_CONFIRM_FRAMES and all(
            self.context.rests(self._estimate(key)) for key in earlier
        )

    def release(self, t: float, lag: float) -> list[StateEstimate]:
        """The states at least ``lag`` old, up to the newest accepted detection (later ones wait)."""
        out, self._early = self._early, []
        while (
            self._pending
            and self._pending[0].t <= t - lag + 1e-9
            and self._pending[0].frame <= self.confirmed_hit_frame
        ):
            record = self._pending.popleft()
            if self._plausible(record):
                out.append(self._output(record))
        return out

    def flush(self, iterate: bool = True) -> list[StateEstimate]:
        """The track is over: iterate (unless it ended nearer the camera than its box allows:
        iterations then pull a window without depth further into the lens), then output every
        state up to the last accepted detection.

        The states after it are dropped, as the batch smoother drops them.
        """
        if self._pending and iterate:
            batch, self._deferred = self._deferred, _Batch()
            self._update(batch)
            for _ in range(EXTRA_ITERATIONS - 1):
                self._update(_Batch())
        out, self._early = self._early, []
        out += [
            self._output(record)
            for record in self._pending
            if record.frame <= self.confirmed_hit_frame and self._plausible(record)
        ]
        self._pending.clear()
        return out

    def estimate_at(self, frame: int) -> StateEstimate:
        """The current estimate of a state still in the window (not an output: it may change)."""
        P = self._marginal(frame)
        record = next(r for r in self._pending if r.frame == frame)
        interval = self._intervals.get(frame)
        return _estimate_row(
            record, self.track, self._estimate(frame).copy(), P, None if interval is None else interval.event
        )

    @property
    def newest_bounce(self) -> BounceEvent | None:
        """The bounce decided for the newest interval (None: a motion interval)."""
        interval = self._intervals.get(self.newest_frame)
        return None if interval is None else interval.event

    @property
    def pending_bounces(self) -> tuple[BounceEvent, ...]:
        """Bounce decisions not yet output (they may still be revised)."""
        first = self._pending[0].frame if self._pending else self.newest_frame + 1
        decided = [(key, i.event) for key, i in self._intervals.items() if i.event is not None]
        return tuple(event for key, event in sorted(decided, key=lambda pair: pair[0]) if key >= first)

    def _plausible(self, record: _Frame) -> bool:
        """Whether a state may be output: not nearer the camera than its detection's box allows
        (``OnlineContext.box_min_depth``; a frame without a detection is bounded by the last
        one, and is not output when that one was not: a filled state is the graph's path between
        detections).  A window without depth whose range slid into the camera, where any pixel
        track costs the motion model nothing, is not output there; counted in
        ``context.implausible``."""
        depth = self.context.camera_depth(self._estimate(record.frame))
        plausible = record.min_depth <= 0.0 or depth > record.min_depth
        if record.observation is not None:
            self._detected_plausible = plausible
        elif not self._detected_plausible:
            plausible = False
        if not plausible:
            self.context.implausible[0] += 1
        return plausible

    @property
    def unreleased(self) -> int:
        """States not output yet (lost if the window fails)."""
        return len(self._pending) + len(self._early)

    def unreleased_detections(self) -> list[tuple[int, int]]:
        """(frame, candidate) of the detections taken by states not output yet."""
        early = [(s.frame, s.candidate) for s in self._early if s.candidate >= 0]
        pending = [(r.frame, r.observation.candidate) for r in self._pending if r.observation is not None]
        return early + pending

    def history(self) -> list[HistoryStep] | None:
        """The window's states as a confirmed hypothesis' history, to build a window over more
        frames from (only the first step's covariance is filled in); None once it has output any."""
        if self._released is not None or self._early or not self._pending:
            return None
        steps = []
        empty = np.zeros((6, 6))
        for record in self._pending:
            interval = self._intervals.get(record.frame)
            plane = NO_PLANE if interval is None else interval.plane
            covariance = self._marginal(record.frame) if not steps else empty
            state = self._estimate(record.frame).copy()
            steps.append(HistoryStep(record.frame, record.t, state, covariance, plane, record.observation))
        return steps

    @property
    def chi2(self) -> float:
        """The window's χ² (twice the error of its factors at the current estimate)."""
        return 2.0 * float(self._smoother.getFactors().error(self._smoother.calculateEstimate()))

    def unreleased_observations(self) -> dict[int, Observation]:
        """The accepted detections of the states not output yet, by frame."""
        return {r.frame: r.observation for r in self._pending if r.observation is not None}

    @property
    def key_count(self) -> int:
        """Variables in the smoother now (states and surfaces)."""
        return len(self._smoother.timestamps())

    @property
    def factor_slots(self) -> int:
        """Factor slots held by ISAM2 (used and free): stays bounded over a long stream."""
        return int(self._smoother.getFactors().size())

    # ------------------------------------------------------------------------------------------
    # Internals
    # ------------------------------------------------------------------------------------------

    @property
    def newest_box_depth(self) -> float:
        """The newest frame's ``OnlineContext.box_min_depth`` (0 without a detection there)."""
        box_t, box_depth = self._box_depth
        return box_depth if box_t == self.newest_t else 0.0

    def _note_frame(self, frame: int, t: float, observation: Observation | None) -> None:
        if observation is not None:
            self._box_depth = (t, self.context.box_min_depth(observation))
        # A frame without a detection is bounded by the last detection's box, less the way the
        # fastest ball could have come nearer since.
        box_t, box_depth = self._box_depth
        min_depth = max(0.0, box_depth - self.context.options.max_speed * (t - box_t))
        self._pending.append(_Frame(frame, t, observation, min_depth))
        self._recent.append(None if observation is None else observation.depth_used)
        self._times[frame] = t
        self.newest_frame, self.newest_t = frame, t
        self._newest = None
        if observation is not None:
            if t - self.last_hit_time <= self.context.reacquire_gap + 1e-9:
                self.confirmed_hit_frame, self.confirmed_hit_time = frame, t
            self.last_hit_frame, self.last_hit_time = frame, t

    def _update(self, batch: _Batch) -> None:
        try:
            self._smoother.update(batch.graph, batch.values, batch.timestamps, batch.remove)
        except RuntimeError as error:  # GTSAM's IndeterminantLinearSystemException and kin
            raise WindowUpdateError(
                str(error).strip().splitlines()[0] if str(error).strip() else "update failed"
            ) from error
        self._newest = None
        self._estimates.clear()
        surfaces = self._surface_key.values()
        self._surfaces_in_smoother.update(key for key in batch.timestamps if key in surfaces)
        if batch.slots:
            indices = list(self._smoother.getISAM2Result().getNewFactorsIndices())
            for interval, position in batch.slots:
                interval.slot = int(indices[position])

    def _add_interval(self, batch: _Batch, interval: _Interval, previous_state: np.ndarray, t: float) -> None:
        """The interval's motion factor, or its bounce factor (with the plane's surface variable)."""
        context = self.context
        self._intervals[interval.key] = interval
        if interval.rolling:
            batch.slots.append((interval, batch.graph.size()))
            floor = context.surfaces.planes[context.floor]
            batch.graph.add(
                rolling_factor(
                    interval.previous,
                    interval.key,
                    context.rolling_model,
                    interval.dt,
                    floor,
                    ROLL_CONTACT_SIGMA,
                    ROLL_NORMAL_SPEED_SIGMA,
                    memoise=True,
                    residual_of=compiled_motion.rolling_residual_of(
                        context.rolling_model, interval.dt, floor
                    ),
                )
            )
            return
        if interval.plane == NO_PLANE:
            batch.slots.append((interval, batch.graph.size()))
            batch.graph.add(
                motion_factor(
                    interval.previous,
                    interval.key,
                    context.model,
                    interval.dt,
                    memoise=True,
                    propagate=compiled_motion.motion_map(context.model, interval.dt),
                )
            )
            return
        surface = self._surface(batch, interval.plane, t)  # may add the surface's prior to the graph
        noise = context.model.Q(interval.dt).copy()
        speed = float(np.linalg.norm(previous_state[3:]))
        noise[3:, 3:] += bounce_noise(speed, context.options) * np.eye(3)
        noise += 1e-12 * np.eye(6)  # as the batch graph: positive definite for tiny dt
        factor = bounce_factor(
            interval.previous,
            interval.key,
            surface,
            context.model,
            interval.dt,
            context.surfaces.planes[interval.plane],
            gtsam.noiseModel.Gaussian.Covariance(noise),
            memoise=True,
            propagate=bounce_map_of(context.model, interval.dt, context.surfaces.planes[interval.plane]),
        )
        batch.slots.append((interval, batch.graph.size()))
        batch.graph.add(factor)

    def _surface(self, batch: _Batch, plane: int, t: float) -> int:
        """The plane's surface variable (new ones start from the belief so far, as their prior)."""
        key = self._surface_key.get(plane)
        if key is None:
            mean, covariance = self._surface_belief.get(plane) or self._scene_surface(plane)
            key = gtsam.symbol("s", self._surface_count)
            self._surface_count += 1
            self._surface_key[plane] = key
            batch.values.insert(key, mean)
            batch.graph.add(
                gtsam.PriorFactorVector(key, mean, gtsam.noiseModel.Gaussian.Covariance(covariance))
            )
        self._surface_used[plane] = t
        batch.timestamps[key] = t
        return key

    def _scene_surface(self, plane: int) -> tuple[np.ndarray, np.ndarray]:
        surfaces, options = self.context.surfaces, self.context.options
        mean = np.array([surfaces.restitution[plane], surfaces.friction[plane]], dtype=float)
        return mean, np.diag([options.restitution_sigma**2, options.friction_sigma**2])

    def _retire_surfaces(self, t: float) -> None:
        """Remember what the window learnt about a surface before the smoother marginalises it."""
        for plane, used in list(self._surface_used.items()):
            if used < t - self.context.window:
                key = self._surface_key.pop(plane)
                self._surfaces_in_smoother.discard(key)
                covariance = self._marginal(key)
                self._surface_belief[plane] = (self._estimate(key).copy(), 0.5 * (covariance + covariance.T))
                del self._surface_used[plane]

    def _add_observation(self, batch: _Batch, frame: int, observation: Observation | None) -> None:
        if observation is None:
            return
        rig = self.context.rig
        residual_of = self.context.camera_residual
        if observation.depth_used:
            measured = np.array([observation.uv[0], observation.uv[1], observation.depth])
            sigmas = np.array([observation.pixel_sigma, observation.pixel_sigma, observation.depth_sigma])
            factor = pixel_depth_factor(frame, rig, measured, sigmas, memoise=True, residual_of=residual_of)
        else:
            sigmas = np.array([observation.pixel_sigma, observation.pixel_sigma])
            uv = np.asarray(observation.uv, dtype=float)
            factor = pixel_factor(frame, rig, uv, sigmas, memoise=True, residual_of=residual_of)
        batch.graph.add(factor)

    def _revise_bounces(self) -> None:
        """Re-decide the last few intervals from the smoothed states, as the batch schedule does.

        A bounce is sticky: it moves to the neighbouring interval where the path of its last
        pre-bounce state now meets the plane, and is dropped only when the ball is far from the
        plane; a motion interval gets a bounce where the smoothed path meets a plane the
        prediction missed, or where a state already lies beyond a plane, moving into it.
        """
        keys = sorted(self._intervals)[-REVISED_INTERVALS - 1 : -1]  # the newest was decided just now
        # Only intervals whose states are both still in the smoother (a long dt may have moved the
        # window past the earlier one).
        keys = [
            key
            for key in keys
            if self._times.get(self._intervals[key].previous, -np.inf) >= self._oldest_kept()
        ]
        if not keys:
            return
        intervals = [self._intervals[key] for key in keys]
        if all(interval.plane == NO_PLANE for interval in intervals) and self._far_from_planes(
            sum(interval.dt for interval in intervals)
        ):
            return  # the common case: no bounce decided lately and no plane within reach
        starts = np.array([self._estimate(interval.previous) for interval in intervals])
        near = self.context.near_plane(starts, np.array([interval.dt for interval in intervals]))
        if not np.any(near) and all(interval.plane == NO_PLANE for interval in intervals):
            return  # the common case: nothing near a plane, nothing to re-decide
        states = {interval.previous: start for interval, start in zip(intervals, starts, strict=True)}
        states[keys[-1]] = self._estimate(keys[-1])
        changes: dict[int, int] = {}  # interval key → its new plane
        for key in keys:
            interval = self._intervals[key]
            if key in changes or interval.rolling:
                continue
            if interval.plane == NO_PLANE:
                if not near[keys.index(key)]:
                    continue
                plane = self._missed_contact(interval, states[interval.previous])
                if plane != NO_PLANE and not self._bounces_nearby(key, plane):
                    changes[key] = plane
                continue
            target = self._contact_interval(interval, states)
            if target is None:
                changes[key] = NO_PLANE
            elif target != key and self._intervals[target].plane == NO_PLANE and target not in changes:
                changes[key] = NO_PLANE
                changes[target] = interval.plane
        if not changes:
            return
        # The swap rides with the next update (one ISAM2 update a frame): the filtered estimate
        # sees it a frame later, every output after that.
        batch = self._deferred
        for key, plane in changes.items():
            old = self._intervals[key]
            batch.remove.append(old.slot)
            start = states.get(old.previous)
            start = self._estimate(old.previous) if start is None else start
            revised = _Interval(old.previous, key, old.dt, plane)
            self._add_interval(batch, revised, start, self._times[key])
            self._set_event(revised, start, states.get(key, self._estimate(key)))

    def _far_from_planes(self, span: float) -> bool:
        """Whether the newest state is farther from every plane than the ball can travel in ``span``
        (and back): then none of the last intervals can have met one."""
        context = self.context
        if not context.surfaces.planes:
            return True
        x, _ = self.newest()
        vx, vy, vz = x[3:].tolist()
        speed = sqrt(vx * vx + vy * vy + vz * vz)
        reach = 2.0 * (speed * span + 0.5 * context.gravity_magnitude * span**2) + ROOM_TOLERANCE
        return context.far_from_planes(x, reach)

    def _missed_contact(self, interval: _Interval, start: np.ndarray) -> int:
        """The plane the smoothed path from ``start`` meets within the interval, or one it is beyond."""
        context = self.context
        plane, _ = first_contact(context.model, context.surfaces, start, interval.dt)
        if plane != NO_PLANE:
            return plane
        # Beyond a plane and moving deeper: the contact was missed (the bounce factor puts it at τ = 0).
        distance = context.normals @ start[:3] - context.offsets
        approach = context.normals @ start[3:]
        beyond = np.flatnonzero((distance < 0.0) & (approach < 0.0))
        beyond = np.array([index for index in beyond if context.over_surface(int(index), start)], dtype=int)
        return int(beyond[np.argmin(distance[beyond])]) if beyond.size else NO_PLANE

    def _bounces_nearby(self, key: int, plane: int) -> bool:
        keys = sorted(self._intervals)
        at = keys.index(key)
        return any(self._intervals[k].plane == plane for k in keys[max(0, at - 2) : at + 3] if k != key)

    def _contact_interval(self, interval: _Interval, states: dict[int, np.ndarray]) -> int | None:
        """Where a decided bounce belongs now: its own interval, a neighbour's key, or None (far away).

        The last pre-bounce state's continued path says when it meets the plane: within this
        interval, or in the next one (the contact comes later); if it meets nothing, the earlier
        state's path may meet it in the interval before (the contact came earlier).
        """
        context = self.context
        plane = context.surfaces.planes[interval.plane]
        start = states.get(interval.previous)
        start = self._estimate(interval.previous) if start is None else start
        following = self._intervals.get(self._next_key(interval.key))
        span = interval.dt + (following.dt if following is not None else 0.0)
        tau = plane_contact_time(context.model, context.surfaces, interval.plane, start, span)
        if np.isfinite(tau):
            return interval.key if tau <= interval.dt or following is None else following.key
        before = self._intervals.get(interval.previous)
        if before is not None and self._times.get(before.previous, -np.inf) >= self._oldest_kept():
            earlier = states.get(before.previous)
            earlier = self._estimate(before.previous) if earlier is None else earlier
            tau = plane_contact_time(
                context.model, context.surfaces, interval.plane, earlier, before.dt + interval.dt
            )
            if np.isfinite(tau) and tau < before.dt:
                return before.key
        speed = float(np.linalg.norm(start[3:]))
        if abs(float(plane.signed_distance(start[:3]))) > 0.3 + speed * interval.dt:
            return None  # as the batch schedule: a bounce is dropped only far from its plane
        return interval.key

    def _oldest_kept(self) -> float:
        """The time of the oldest state the smoother still holds."""
        return self.newest_t - self.context.window - 1e-9

    def _next_key(self, key: int) -> int:
        later = [k for k in self._intervals if k > key]
        return min(later) if later else -1

    def _forget_old_intervals(self) -> None:
        """Drop the bookkeeping of states the smoother has marginalised (and that have been output)."""
        horizon = self.newest_t - self.context.window - 1e-9
        first_pending = self._pending[0].frame if self._pending else self.newest_frame
        for key in [key for key, t in self._times.items() if t < horizon and key < first_pending]:
            del self._times[key]
            self._intervals.pop(key, None)

    def _marginal(self, key: int) -> np.ndarray:
        try:
            return np.asarray(self._smoother.marginalCovariance(key), dtype=float)
        except RuntimeError as error:
            raise WindowUpdateError(f"no marginal covariance for {key}: {str(error).strip()[:80]}") from error

    def _estimate(self, key: int) -> np.ndarray:
        """The key's current estimate, read-only: remembered until the next update (a frame asks
        for the same few states several times)."""
        estimate = self._estimates.get(key)
        if estimate is None:
            estimate = np.asarray(self._smoother.calculateEstimateVector(key), dtype=float).reshape(-1)
            estimate.setflags(write=False)
            self._estimates[key] = estimate
        return estimate

    def _set_event(self, interval: _Interval, start: np.ndarray, end: np.ndarray) -> None:
        interval.event = None if interval.plane == NO_PLANE else self._bounce_event(interval, start, end)

    def _bounce_event(self, interval: _Interval, start: np.ndarray, end: np.ndarray) -> BounceEvent:
        context = self.context
        tau = plane_contact_time(context.model, context.surfaces, interval.plane, start, interval.dt)
        tau = tau if np.isfinite(tau) else 0.5 * interval.dt  # a contact clipped to an interval end
        contact = context.model.propagate(start, tau)
        key = self._surface_key.get(interval.plane)
        # (Tracked here: calculateEstimate() would solve for every variable of the window.)
        if key is not None and key in self._surfaces_in_smoother:
            restitution = float(self._estimate(key)[0])
        else:  # not in the smoother yet (it comes with the next update): what it starts from
            restitution = float(
                self._surface_belief.get(interval.plane, self._scene_surface(interval.plane))[0][0]
            )
        return BounceEvent(
            t=float(self._times[interval.key] - interval.dt + tau),
            plane=context.surfaces.names[interval.plane],
            track=self.track,
            position=contact[:3].copy(),
            speed_before=float(np.linalg.norm(contact[3:])),
            speed_after=float(np.linalg.norm(np.asarray(end)[3:])),
            restitution=restitution,
        )

    def _output(self, record: _Frame) -> StateEstimate:
        x = self._estimate(record.frame).copy()
        P = self._marginal(record.frame)
        interval = self._intervals.get(record.frame)
        bounce = None if interval is None else interval.event
        if bounce is not None and self._released is not None and self._released[0] == interval.previous:
            # Final now: the bounce as the two output states describe it.
            bounce = self._bounce_event(interval, self._released[1], x)
        self._released = (record.frame, x)
        return _estimate_row(record, self.track, x, P, bounce)


def _estimate_row(
    record: _Frame, track: int, x: np.ndarray, P: np.ndarray, bounce: BounceEvent | None
) -> StateEstimate:
    observation = record.observation
    return StateEstimate(
        frame=record.frame,
        t=record.t,
        track=track,
        state=x,
        covariance=0.5 * (P + P.T),
        candidate=-1 if observation is None else observation.candidate,
        depth_used=False if observation is None else observation.depth_used,
        mahalanobis=float("nan") if observation is None else observation.mahalanobis,
        bounce=bounce,
    )


@dataclass
class _Batch:
    """New factors, values and timestamps for one smoother update."""

    graph: gtsam.NonlinearFactorGraph = field(default_factory=gtsam.NonlinearFactorGraph)
    values: gtsam.Values = field(default_factory=gtsam.Values)
    timestamps: dict[int, float] = field(default_factory=dict)
    remove: list[int] = field(default_factory=list)
    slots: list[tuple[_Interval, int]] = field(default_factory=list)  # (interval, position in graph)
