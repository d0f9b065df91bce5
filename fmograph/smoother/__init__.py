"""Track estimators: the factor-graph batch smoother, the fixed-lag online smoother, and dispatch.

``smooth(detections, scene, mode=...)`` is the one call an analyst needs; the CLI calls it too.
"""

from __future__ import annotations

from typing import Literal

import numpy as np

from fmograph.errors import InputError
from fmograph.model import Detections, Scene, Track, time_unit_problem

Mode = Literal["batch", "online", "reference"]
MODES: tuple[str, ...] = ("batch", "online", "reference")


def smooth(
    detections: Detections,
    scene: Scene,
    *,
    mode: Mode = "batch",
    forecast: float = 0.0,
    workers: int = 1,
    **options: object,
) -> Track:
    """Estimate the ball's 3D track from detections.

    ``mode``: ``"batch"`` (whole-recording factor graph, the default), ``"online"`` (fixed-lag
    sliding window; ``lag`` and ``online_output`` options), or ``"reference"`` (the paper's
    kinematic tracker).  ``forecast`` seconds of ``forecast`` rows are appended after the last
    frame of each track.  ``workers``: the batch smoother's processes (the online and reference
    estimators run frame by frame in this one).  Other keyword options go to the chosen estimator.
    The returned ``Track.verdicts`` says, per input row, whether it was accepted and its
    Mahalanobis distance.

    >>> track = smooth(detections, scene)            # doctest: +SKIP
    >>> track.position.shape                          # doctest: +SKIP
    (151, 3)
    """
    _check_rows(detections, scene.camera.fps)
    if mode == "reference":
        from fmograph.reference import track_reference

        return track_reference(detections, scene, forecast=forecast, **options)  # type: ignore[arg-type]
    if mode == "batch":
        from fmograph.smoother.batch import smooth_batch

        return smooth_batch(detections, scene, forecast=forecast, workers=workers, **options)  # type: ignore[arg-type]
    if mode == "online":
        from fmograph.smoother.online import smooth_online

        return smooth_online(detections, scene, forecast=forecast, **options)  # type: ignore[arg-type]
    raise ValueError(f"unknown mode {mode!r}; expected one of {', '.join(MODES)}")


def _check_rows(detections: Detections, fps: float) -> None:
    """Every row needs a time (in seconds), a pixel and a confidence, as a file's reader checks on
    reading: arrays built in memory had a NaN time send the batch smoother a negative dt, and a NaN
    confidence make it drop every track."""
    for name in ("t", "u", "v", "conf"):
        column = np.asarray(getattr(detections, name), dtype=float)
        bad = np.flatnonzero(~np.isfinite(column))
        if bad.size:
            row = int(bad[0])
            raise InputError("detections", None, name, f"must be finite (row {row}: {float(column[row])!r})")
    negative = np.flatnonzero(np.asarray(detections.conf, dtype=float) < 0)
    if negative.size:
        raise InputError("detections", None, "conf", f"must not be negative (row {int(negative[0])})")
    problem = time_unit_problem(detections.frame, detections.t, fps)
    if problem is not None:
        raise InputError("detections", None, "t", problem)
