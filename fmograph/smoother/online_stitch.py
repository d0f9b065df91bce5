"""A lost track's last states, held until their lag runs out, and joined to the next track when
that track's flight, run back in time, passes through their detections.

The online smoother ends a track that has not seen the ball for a while, and a new one starts
when a hypothesis seeded on later detections confirms.  A track followed on pixels alone, or one
that mispredicted a bounce, can lose the ball it was following; the next track is then the same
ball, and its depths pin the range that the lost track guessed metres off.  The lost track's
states have not all reached their lag yet: those are held (not output) until they do.  While they
wait, each time the next track takes a depth (from its second on), a reverse EKF runs its
smoothed first state back over the gap and the held frames (:mod:`fmograph.smoother.reverse`,
the batch's ``continuation`` test done online), gating each held detection (its pixel, and its
depth where the lost track used one).  If every one passes and their innovations are jointly
consistent (χ² over their degrees of freedom), a window is built over the held frames, the gap
and the new track's frames, from the reverse filter's states, under the lost track's id; it
replaces the new track's window if its χ² exceeds the two tracks' own by no more than the
racquet-hit test allows for the 6 continuity constraints (``OnlineSmoother._join_held``).  The
held states are then the joined window's, output at their lag as any other; otherwise they go
out unchanged.  A lost track that used ``RANGED_DEPTHS`` depths had a range of its own and is
not joined.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from itertools import pairwise

import numpy as np
from scipy.special import chdtri

from factors.measurement import pixel_depth_residual
from fmograph.smoother.filter import NO_PLANE, predict
from fmograph.smoother.gating import candidate_innovations, kalman_step
from fmograph.smoother.online_window import HistoryStep, Observation, OnlineContext, StateEstimate
from fmograph.smoother.reverse import FLIP, time_reversed
from fmograph.smoother.setup import Measurements

STITCH_PROBABILITY = 0.999
"""The held detections' innovations, summed, pass a χ² test at this probability (over their
degrees of freedom: 2 per pixel, 1 per depth) for the join to stand."""
MIN_HELD_DETECTIONS = 2
"""A join needs at least this many held detections to test it."""
RANGED_DEPTHS = 5
"""A held track that used this many depths measured its own range: it is not joined (it lost the
ball to a racquet hit or a bounce, not to a guessed range; as the batch's ``continuation``)."""
LENDING_DEPTHS = 2
"""The new track joins once it has used this many depths: a range of its own to lend (one may be
a bleed that the gates let through).  Waiting for 5, as the batch's ``continuation`` does, let
the held states' lag run out first in most of the cases a join fixes."""


@dataclass
class HeldTrack:
    """The states of a lost track that were not output yet, with the detections they took."""

    track: int
    states: list[StateEstimate]  # in frame order
    observations: dict[int, Observation]  # by frame, for the frames of ``states`` that had one

    def due(self, t: float, lag: float) -> list[StateEstimate]:
        """Pop the states whose lag has run out at time ``t``."""
        count = 0
        while count < len(self.states) and self.states[count].t <= t - lag + 1e-9:
            count += 1
        due, self.states = self.states[:count], self.states[count:]
        for state in due:
            self.observations.pop(state.frame, None)
        return due


def held_chi2(context: OnlineContext, held: HeldTrack) -> float:
    """χ² of the held detections against the lost track's own states (its fit of them)."""
    frames = [s for s in held.states if s.frame in held.observations]
    if not frames:
        return 0.0
    observations = [held.observations[s.frame] for s in frames]
    measured = np.array([[*o.uv, o.depth if o.depth_used else 0.0] for o in observations])
    residual, _ = pixel_depth_residual(context.rig, np.array([s.state for s in frames]), measured)
    pixel_sigma = np.array([o.pixel_sigma for o in observations])
    chi2 = np.sum(residual[:, :2] ** 2, axis=1) / pixel_sigma**2
    depth = np.array([o.depth_used for o in observations])
    depth_sigma = np.array([o.depth_sigma for o in observations])
    chi2[depth] += (residual[depth, 2] / depth_sigma[depth]) ** 2
    return float(np.sum(chi2))


def _measurement(observation: Observation) -> Measurements:
    """One accepted detection as a one-row ``Measurements`` (its depth only where it was used)."""
    return Measurements(
        row=np.zeros(1, dtype=int),
        frame=np.zeros(1, dtype=int),
        t=np.zeros(1),
        uv=np.asarray(observation.uv, dtype=float).reshape(1, 2),
        depth=np.array([observation.depth]),
        pixel_sigma=np.array([observation.pixel_sigma]),
        depth_sigma=np.array([observation.depth_sigma]),
        conf=np.array([observation.conf]),
    )


def joined_history(
    context: OnlineContext,
    held: HeldTrack,
    gap: Sequence[tuple[int, float]],
    new_steps: Sequence[HistoryStep],
    start: tuple[np.ndarray, np.ndarray],
) -> list[HistoryStep] | None:
    """The history of one track over the held frames, the ``gap`` frames (frame, t) between them
    and the new track, and the new track's steps; None where the held detections do not fit.

    ``start`` is the new track's smoothed state and covariance at its first step, run back in time
    from there.  The joined history's first step carries the lost track's own covariance there
    (its belief from its detections, not the new track's) about the reverse filter's state.
    """
    options = context.options
    held_states = held.states
    if len(held.observations) < MIN_HELD_DETECTIONS or not held_states or not new_steps:
        return None
    if sum(o.depth_used for o in held.observations.values()) >= RANGED_DEPTHS:
        return None
    if sum(s.observation is not None and s.observation.depth_used for s in new_steps) < LENDING_DEPTHS:
        return None
    first_new = new_steps[0]
    frames = [(s.frame, s.t) for s in held_states] + [(f, t) for f, t in gap]
    if any(f >= first_new.frame for f, _ in frames) or any(b[0] <= a[0] for a, b in pairwise(frames)):
        return None
    model, surfaces = time_reversed(context.model, context.surfaces)
    x, P = FLIP * start[0], FLIP[:, None] * start[1] * FLIP[None, :]
    following_t = first_new.t
    planes_after: list[int] = []  # plane of the forward interval from each frame to the next
    reversed_states: list[tuple[np.ndarray, np.ndarray]] = []
    chi2, dof = 0.0, 0
    for frame, t in reversed(frames):
        x, P, plane = predict(model, surfaces, x, P, following_t - t, options)
        if not float(np.linalg.norm(x[3:])) < options.max_speed:
            return None
        observation = held.observations.get(frame)
        if observation is not None:
            meas = _measurement(observation)
            innov = candidate_innovations(context.rig, x, P, meas, np.zeros(1, dtype=int))
            if not innov.pixel_distance2[0] <= options.gate_pixel:
                return None
            x, P, depth_used = kalman_step(x, P, meas, innov, 0, options.gate_depth)
            if observation.depth_used and not depth_used:
                return None  # a depth the lost track measured, off the joined flight
            chi2 += float(innov.joint_distance2[0] if depth_used else innov.pixel_distance2[0])
            dof += 3 if depth_used else 2
        planes_after.append(plane)
        reversed_states.append((FLIP * x, FLIP[:, None] * P * FLIP[None, :]))
        following_t = t
    if chi2 > float(chdtri(dof, 1.0 - STITCH_PROBABILITY)):
        return None
    planes_after.reverse()
    reversed_states.reverse()
    steps: list[HistoryStep] = []
    for k, ((frame, t), (state, covariance)) in enumerate(zip(frames, reversed_states, strict=True)):
        if k == 0:
            covariance = held_states[0].covariance
        plane = planes_after[k - 1] if k > 0 else NO_PLANE
        steps.append(HistoryStep(frame, t, state, covariance, plane, held.observations.get(frame)))
    steps.append(replace(first_new, plane=planes_after[-1]))
    return steps + list(new_steps[1:])
