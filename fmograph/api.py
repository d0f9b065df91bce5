"""The documented Python entry points that ``import fmograph`` exposes (``fmograph.smooth`` …).

Each function is a thin, typed front door to the module that does the work, with a docstring
that is enough to use it (``help(fmograph.smooth)``).  The implementations are imported inside
the functions, so ``import fmograph`` stays quick (no GTSAM, OpenCV or SciPy until needed).

A complete session::

    import fmograph
    scene = fmograph.read_scene("rec/scene.json")
    detections = fmograph.read_detections("rec/detections.csv", fps=scene.camera.fps)
    track = fmograph.smooth(detections, scene, forecast=0.3)
    table = track.to_pandas(scene)              # one row per frame: x, y, z, σ, status …
    bounces = fmograph.bounce_table(track)      # time, plane, speeds, estimated COR
    track.plot(scene=scene, out="track.png")
"""

from __future__ import annotations

import os
from typing import TYPE_CHECKING, Literal

from fmograph.model import Detections, Scene, Track, Truth

if TYPE_CHECKING:
    import pandas

    from fmograph.io.recording import Recording
    from fmograph.reference import ReferenceParams
    from fmograph.smoother.options import SmootherOptions

Mode = Literal["batch", "online", "reference"]

BOUNCE_COLUMNS: tuple[str, ...] = (
    "t", "plane", "track", "x", "y", "z", "speed_before", "speed_after", "restitution",
)  # fmt: skip


def read_detections(path: str | os.PathLike[str], fps: float | None = None) -> Detections:
    """Read ball detections: an fmograph CSV (``frame,t,u,v,w,h,conf,depth``) or a MOT ``det.txt``.

    ``fps`` derives ``t = frame / fps`` where the file has no times (MOT files never do); pass
    ``scene.camera.fps``.  ``depth`` is the measured z-depth (m) of the ball's visible surface at
    the box centre, empty or NaN when missing.  Bad input raises :class:`fmograph.errors.InputError`
    naming the file, line and column.

    >>> detections = fmograph.read_detections("rec/detections.csv", fps=60)   # doctest: +SKIP
    >>> len(detections), detections.u[:3]                                     # doctest: +SKIP
    (312, array([640.2, 652.9, 665.1]))
    """
    from fmograph.io.detections import read_detections as _read

    return _read(path, fps=fps)


def read_scene(path: str | os.PathLike[str]) -> Scene:
    """Read a scene JSON file: camera intrinsics and fps, camera pose in the world, gravity, ball, planes.

    The planes (floor, walls …) are where the ball bounces; each has a restitution prior that the
    smoother refines.  Bad JSON or fields raise :class:`fmograph.errors.InputError`.

    >>> scene = fmograph.read_scene("rec/scene.json")        # doctest: +SKIP
    >>> scene.camera.fps, [plane.name for plane in scene.planes]   # doctest: +SKIP
    (60.0, ['floor', 'ceiling', 'front', 'back', 'left', 'right'])
    """
    from fmograph.io.scene import read_scene as _read

    return _read(path)


def read_recording(path: str | os.PathLike[str], *, tolerance: float = 0.020) -> Recording:
    """Open an RGB-D recording folder: ``rgb.mp4`` or ``rgb/*.png``, ``depth/*.png|npy``,
    ``timestamps.csv`` and ``scene.json`` (what ``fmograph simulate --render`` writes), or a TUM
    RGB-D folder (``rgb.txt``, ``depth.txt``; colour and depth pair within ``tolerance`` seconds).

    Frames are decoded lazily; ``recording.frames()`` yields each colour frame with its depth
    (float metres, NaN invalid), ``recording.sync`` reports what did not pair.

    >>> recording = fmograph.read_recording("rec")                   # doctest: +SKIP
    >>> for frame in recording.frames():                             # doctest: +SKIP
    ...     print(frame.index, frame.t, frame.rgb.shape, frame.depth.shape)
    """
    from fmograph.io.recording import read_recording as _read

    return _read(path, tolerance=tolerance)


def read_track(path: str | os.PathLike[str]) -> Track:
    """Read a track written by ``fmograph smooth`` (CSV or Parquet); covariances are 3×3 (position).

    >>> track = fmograph.read_track("track.csv")     # doctest: +SKIP
    """
    from fmograph.io.track import read_track as _read

    return _read(path)


def smooth(
    detections: Detections,
    scene: Scene,
    *,
    mode: Mode = "batch",
    forecast: float = 0.0,
    options: SmootherOptions | ReferenceParams | None = None,
    lag: float | None = None,
    online_output: Literal["lagged", "filtered"] | None = None,
    workers: int = 1,
) -> Track:
    """Estimate the ball's 3D track (position, velocity, 6×6 covariance per frame) from detections.

    ``mode``:

    * ``"batch"`` (default): the whole recording as one physics factor graph (ballistic flight
      with drag, bounces off the scene's planes, racquet hits), outliers rejected by χ² gates.
    * ``"online"``: the fixed-lag smoother replayed frame by frame (``lag`` seconds, default 0.5;
      ``online_output="lagged"`` smoothed rows or ``"filtered"`` zero-latency rows).  For a live
      stream use :class:`fmograph.OnlineSmoother` directly.
    * ``"reference"``: the paper's kinematic tracker (baseline; 3×3 constant covariance).

    ``workers`` (batch mode) > 1 spreads the batch smoother's independent trial solves over
    that many processes (forked, Linux): the same track, sooner.

    ``forecast`` appends that many seconds of ``status == "forecast"`` rows after each track;
    ``options`` sets noise levels, gates and track management:
    :class:`fmograph.smoother.options.SmootherOptions` in batch and online mode,
    :class:`fmograph.reference.ReferenceParams` in reference mode.

    The result (:class:`fmograph.Track`) has one row per frame and track: ``status`` is
    ``observed`` / ``filled`` / ``forecast``; ``track.to_pandas()`` gives the rows as a table;
    ``track.bounces`` lists each bounce (time, plane, speed before/after, estimated coefficient of
    restitution; :func:`fmograph.bounce_table`); ``track.verdicts`` says per input row whether
    it was accepted, its Mahalanobis distance and why it was rejected (``verdicts.counts()``).

    >>> from fmograph.sim.scenarios import make_scenario        # doctest: +SKIP
    >>> from fmograph.sim.noise import detections_from_truth    # doctest: +SKIP
    >>> shot = make_scenario("rally", seed=0)                   # doctest: +SKIP
    >>> detections, _ = detections_from_truth(shot, seed=0)     # doctest: +SKIP
    >>> track = fmograph.smooth(detections, shot.scene, forecast=0.3)   # doctest: +SKIP
    >>> track.to_pandas().head(); track.verdicts.counts()       # doctest: +SKIP
    """
    from fmograph.smoother import smooth as _smooth

    extra: dict[str, object] = {}
    if options is not None:
        from fmograph.reference import ReferenceParams

        if (mode == "reference") != isinstance(options, ReferenceParams):
            wanted = "ReferenceParams" if mode == "reference" else "SmootherOptions"
            raise TypeError(f"mode={mode!r} takes {wanted} options, not {type(options).__name__}")
        extra["params" if mode == "reference" else "options"] = options
    if lag is not None or online_output is not None:
        if mode != "online":
            raise ValueError("lag and online_output only apply to mode='online'")
        if lag is not None:
            extra["lag"] = lag
        if online_output is not None:
            extra["online_output"] = online_output
    if workers != 1 and mode != "batch":
        raise ValueError("workers only applies to mode='batch'")
    return _smooth(detections, scene, mode=mode, forecast=forecast, workers=workers, **extra)


def forecast(
    track: Track, scene: Scene, horizon: float, options: SmootherOptions | None = None
) -> Track:
    """Forecast ``horizon`` seconds after the last estimated row of every track (one row per frame).

    The state and its 6×6 covariance are propagated through the same motion and bounce model the
    smoother uses (bounces off the scene's planes with the track's estimated restitutions), so
    the covariance grows as a forecast should.  Needs a track with 6×6 covariances (``smooth``
    in batch or online mode, not a track read back from a file).  Rows have ``status == "forecast"``.

    >>> ahead = fmograph.forecast(track, scene, 0.25)             # doctest: +SKIP
    >>> ahead.position[-1], ahead.position_sigma[-1]              # doctest: +SKIP
    """
    from fmograph.smoother.forecast import forecast_track

    return forecast_track(track, scene, horizon, options)


def evaluate(
    track: Track, truth: Truth, scene: Scene | None = None, *, include_forecast: bool = False
) -> dict[str, float]:
    """Accuracy against ground truth, matched by frame number: a dict of

    ``ade_m`` (mean 3D error), ``ade_px`` (in the image; needs ``scene``), ``fde_m`` (final),
    ``p95_m``, ``amd_paper`` (the paper's average Mahalanobis distance), ``amd_calibrated``
    (error under the track's own covariance; ≈1.596 when calibrated), ``coverage`` and
    ``coverage_visible`` (share of truth frames with an estimate), ``matched_frames``,
    ``truth_frames``.  Forecast rows are left out unless ``include_forecast``.

    >>> metrics = fmograph.evaluate(track, shot.truth, shot.scene)   # doctest: +SKIP
    >>> round(metrics["ade_m"], 3)                                   # doctest: +SKIP
    0.021
    """
    from fmograph.metrics import evaluate as _evaluate

    return _evaluate(track, truth, scene, include_forecast=include_forecast)


def bounce_table(track: Track) -> pandas.DataFrame:
    """The track's bounces as a pandas DataFrame, one row per bounce (columns :data:`BOUNCE_COLUMNS`).

    ``plane`` is a scene plane's name (``"hit"`` for a racquet hit, ``"unknown"`` for a velocity
    change no plane explains); ``restitution`` is the estimated coefficient of restitution.

    >>> fmograph.bounce_table(track).groupby("plane").restitution.mean()   # doctest: +SKIP
    """
    import numpy as np
    import pandas as pd

    rows = []
    for bounce in track.bounces:
        position = np.full(3, np.nan) if bounce.position is None else np.asarray(bounce.position, float)
        rows.append((bounce.t, bounce.plane, bounce.track, *position.tolist(), bounce.speed_before,
                     bounce.speed_after, bounce.restitution))  # fmt: skip
    table = pd.DataFrame(rows, columns=list(BOUNCE_COLUMNS))
    return table.astype({"t": float, "plane": str, "track": np.int64, "restitution": float})
