"""The ball's flight run backwards in time: the time-reversed model and a reverse EKF over a track.

Reversing time maps the flight ``ṗ = v, v̇ = g − k|v|v`` onto a flight of the same form with
the velocity negated and the drag coefficient negated (``w = −v`` obeys ``ẇ = g + k|w|w``), and
a bounce ``v⁺ = R v⁻`` onto ``w⁺ = R⁻¹ w⁻``: restitution 1/e and a friction that gives back the
tangential speed it took.  So the filter's own prediction runs a track backwards unchanged.

A forward filter starts a track with a guessed range and can carry a wrong one until depth
pins it; run from the settled end of the track back to its start, the same filter carries the
range the later frames measured into the head (across the bounces in between).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from factors.measurement import PinholeRig
from factors.motion import BallisticModel
from fmograph.smoother.filter import NO_PLANE, Surfaces, predict
from fmograph.smoother.gating import candidate_innovations, kalman_step
from fmograph.smoother.options import SmootherOptions
from fmograph.smoother.setup import Measurements

FLIP = np.array([1.0, 1.0, 1.0, -1.0, -1.0, -1.0])
"""A state's time reversal: position kept, velocity negated (its own inverse)."""


def time_reversed(model: BallisticModel, surfaces: Surfaces) -> tuple[BallisticModel, Surfaces]:
    """The model and surfaces under which a reversed state (``FLIP * x``) flies the flight backwards."""
    restitution = np.maximum(surfaces.restitution, 0.05)
    return replace(model, drag=-model.drag), replace(
        surfaces,
        restitution=1.0 / restitution,
        friction=1.0 - 1.0 / np.maximum(1.0 - surfaces.friction, 0.05),
    )


def propagated_back(
    model: BallisticModel,
    surfaces: Surfaces,
    state: np.ndarray,
    covariance: np.ndarray,
    t_state: float,
    times: np.ndarray,
    options: SmootherOptions,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(state, covariance)`` at ``t_state`` run back in time (no measurements) to each of the
    increasing ``times`` before it: states (K, 6), covariances (K, 6, 6) and, per time, the plane
    entered in the forward interval from it to the next time (or to ``t_state``; NO_PLANE if none).

    Reversed drag speeds the ball up (it blows up in finite time): from the first time where the
    speed passes ``options.max_speed`` back, the rows are NaN (planes NO_PLANE).
    """
    reversed_model, reversed_surfaces = time_reversed(model, surfaces)
    count = len(times)
    states = np.full((count, 6), np.nan)
    covariances = np.full((count, 6, 6), np.nan)
    planes = np.full(count, NO_PLANE)
    x, P = FLIP * state, FLIP[:, None] * covariance * FLIP[None, :]
    following = float(t_state)
    for k in range(count - 1, -1, -1):
        x, P, plane = predict(reversed_model, reversed_surfaces, x, P, following - float(times[k]), options)
        if not np.linalg.norm(x[3:]) < options.max_speed:
            break
        states[k], covariances[k], planes[k] = FLIP * x, FLIP[:, None] * P * FLIP[None, :], plane
        following = float(times[k])
    return states, covariances, planes


def reverse_filter(
    model: BallisticModel,
    surfaces: Surfaces,
    rig: PinholeRig,
    meas: Measurements,
    t: np.ndarray,
    association: np.ndarray,
    end_state: np.ndarray,
    end_covariance: np.ndarray,
    free_intervals: np.ndarray,
    options: SmootherOptions,
) -> np.ndarray:
    """States (K, 6) at the times ``t`` from an EKF run from the last state back to the first.

    ``association[k]`` is the measurement of state k (−1: none); each is gated as the forward
    filter gates (pixel, and the depth on its own gate).  ``free_intervals`` (K−1 booleans) are
    intervals with a racquet hit: the velocity is released there.  Where reversed drag would carry
    the speed past ``options.max_speed`` (it grows without bound backwards) the filter stops and
    earlier states are NaN.
    """
    reversed_model, reversed_surfaces = time_reversed(model, surfaces)
    states = np.full((t.size, 6), np.nan)
    x = FLIP * end_state
    P = FLIP[:, None] * end_covariance * FLIP[None, :]
    states[-1] = end_state
    hit_variance = options.initial_speed_sigma**2
    for k in range(t.size - 2, -1, -1):
        x, P, _ = predict(reversed_model, reversed_surfaces, x, P, float(t[k + 1] - t[k]), options)
        if free_intervals[k]:
            P[3:, 3:] += hit_variance * np.eye(3)
        if not np.linalg.norm(x[3:]) < options.max_speed:
            break
        if association[k] >= 0:
            innovation = candidate_innovations(rig, x, P, meas, np.array([association[k]]))
            if innovation.pixel_distance2[0] <= options.gate_pixel:
                x, P, _ = kalman_step(x, P, meas, innovation, 0, options.gate_depth)
        states[k] = FLIP * x
    return states
