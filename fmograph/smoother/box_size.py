"""The ball's apparent diameter from its detector boxes, with the motion streak taken out.

A box around a moving ball bounds the disc swept over the exposure: ``w = d + |u̇|·T`` and
``h = d + |v̇|·T`` for a ball of apparent diameter d (px) moving at (u̇, v̇) px/s while the shutter
is open for T seconds.  The box's smaller side alone overstates d wherever the ball moves across
both image axes, and a range taken from it (Z ≈ f·2r/d) comes out short: on the simulator's
shots 0.53 of the truth (median; 0.32 at the 10th percentile), which pulls a track without depth
towards the camera.  T belongs to the camera, and the boxes themselves show it: their elongation
``w − h = (|u̇| − |v̇|)·T`` against the pixel track's own velocity, fitted by least squares
(:func:`streak_exposure`); each box's d then follows (:func:`destreaked_diameter`).  A detector
whose boxes do not grow with the streak fits T ≈ 0 and its boxes are taken as they are.
"""

from __future__ import annotations

import numpy as np

MIN_EXPOSURE_ROWS = 10
"""Fewer usable rows than this fit no exposure (T = 0: the boxes taken as they are)."""
MIN_SPEED_DIFFERENCE = 60.0
"""px/s: a row whose | |u̇| − |v̇| | is smaller says little about T (its box is as long as wide)."""
MIN_DIAMETER_PX = 1.0
"""The smallest apparent diameter a box is taken to show (a noisy box, an overfitted T)."""
MAX_VELOCITY_GAP = 0.05
"""s: a neighbouring detection farther away in time gives no velocity (it may be past a bounce)."""


def pixel_velocity(t: np.ndarray, uv: np.ndarray, max_gap: float = MAX_VELOCITY_GAP) -> np.ndarray:
    """(N, 2) px/s of a track's detections (rows in time order): the central difference of the
    previous and next rows where both lie within ``max_gap``, else the one-sided one, else NaN."""
    t = np.asarray(t, dtype=float)
    uv = np.asarray(uv, dtype=float)
    out = np.full(uv.shape, np.nan)
    if t.size < 2:
        return out
    dt = np.diff(t)
    with np.errstate(divide="ignore", invalid="ignore"):
        step = np.diff(uv, axis=0) / dt[:, None]
    near = (dt > 0) & (dt <= max_gap)
    before = np.full(t.size, False)
    after = np.full(t.size, False)
    before[1:] = near
    after[:-1] = near
    both = before & after
    central_rows = np.flatnonzero(both)
    out[central_rows] = (uv[central_rows + 1] - uv[central_rows - 1]) / (
        t[central_rows + 1] - t[central_rows - 1]
    )[:, None]
    only_before = np.flatnonzero(before & ~both)
    out[only_before] = step[only_before - 1]
    only_after = np.flatnonzero(after & ~both)
    out[only_after] = step[only_after]
    return out


def streak_exposure(box_wh: np.ndarray, velocity: np.ndarray, max_exposure: float) -> float:
    """The exposure T (s, in [0, max_exposure]) that best explains the boxes' elongation (least
    squares); 0 with fewer than ``MIN_EXPOSURE_ROWS`` usable rows."""
    box_wh = np.atleast_2d(np.asarray(box_wh, dtype=float))
    velocity = np.atleast_2d(np.asarray(velocity, dtype=float))
    elongation = box_wh[:, 0] - box_wh[:, 1]
    speed_difference = np.abs(velocity[:, 0]) - np.abs(velocity[:, 1])
    usable = (
        np.isfinite(elongation)
        & np.isfinite(speed_difference)
        & (np.abs(speed_difference) >= MIN_SPEED_DIFFERENCE)
    )
    if np.count_nonzero(usable) < MIN_EXPOSURE_ROWS:
        return 0.0
    cross = float(np.sum(elongation[usable] * speed_difference[usable]))
    square = float(np.sum(speed_difference[usable] ** 2))
    return float(np.clip(cross / square, 0.0, max_exposure))


def destreaked_diameter(box_wh: np.ndarray, velocity: np.ndarray, exposure: float) -> np.ndarray:
    """(N,) apparent diameters (px): each side less its streak, averaged; the box's smaller side
    where the velocity is unknown; NaN where the box is."""
    box_wh = np.asarray(box_wh, dtype=float)
    streak = np.abs(np.asarray(velocity, dtype=float)) * exposure
    known = np.all(np.isfinite(streak), axis=1)
    side = np.min(box_wh, axis=1)
    diameter = np.where(known, np.mean(box_wh - np.where(known[:, None], streak, 0.0), axis=1), side)
    return np.where(np.isfinite(side) & (side > 0), np.fmax(diameter, MIN_DIAMETER_PX), np.nan)
