"""``fmograph track``: an RGB-D recording in, detections with depth and a 3D track out.

read (``io.recording``) → detect (``detect.classical`` / ``detect.learned``, depth sampled in
each box by ``depth.sample_depth``) → smooth (``smoother.smooth``) → write.  The analyst's call
is :func:`track_recording`; the CLI only parses arguments and calls it.

Decoding overlaps detection: the colour video is decoded on one thread and the depth images
(16-bit PNGs, ~21 ms each at 720p: more than the classical detector takes per frame) on a
small pool, a few frames ahead of the detector (OpenCV's decoders release the GIL).
"""

from __future__ import annotations

import os
import sys
import time
from collections import deque
from collections.abc import Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from fmograph.errors import InputError
from fmograph.model import Detections, Scene, Track

DetectorName = Literal["classical", "learned"]


@dataclass(frozen=True)
class TrackResult:
    """What ``track_recording`` produced, with the counts of what each stage skipped."""

    track: Track
    detections: Detections
    scene: Scene
    frames: int
    detector_report: Any
    sync_summary: str
    skipped: dict[str, int] = field(default_factory=dict)
    # Wall seconds per stage: "read" (waiting for decoded frames), "detect" (the detector,
    # depth sampling included), "depth" (of which sampling depth), "smooth", "write", "total".
    seconds: dict[str, float] = field(default_factory=dict)


def make_detector(
    name: DetectorName, weights: str | os.PathLike[str] | None = None, *, flip_average: bool = True
) -> Any:
    """The named detector with its defaults; ``weights`` and ``flip_average`` apply to the learned one
    (``flip_average=False``: half the network's cost, see ``LearnedOptions.flip_average``)."""
    if name == "classical":
        from fmograph.detect.classical import ClassicalDetector

        return ClassicalDetector()
    if name == "learned":
        try:
            from fmograph.detect.learned import LearnedDetector, LearnedOptions
        except ImportError as error:  # pragma: no cover - the module ships with the package
            raise InputError(
                None, None, "detector", f"the learned detector is unavailable: {error}"
            ) from error
        return LearnedDetector.load(weights, LearnedOptions(flip_average=flip_average))
    raise InputError(None, None, "detector", f"unknown detector {name!r}; expected classical or learned")


def _with_progress(frames: Iterator[Any], total: int, enabled: bool) -> Iterator[Any]:
    if not enabled:
        yield from frames
        return
    from tqdm import tqdm

    yield from tqdm(frames, total=total, unit="frame", desc="detect", file=sys.stderr, leave=False)


class _TimedFrames:
    """Iterates frames and adds up the wall time spent waiting for each one."""

    def __init__(self, frames: Iterator[Any]) -> None:
        self._frames = frames
        self.seconds = 0.0

    def __iter__(self) -> Iterator[Any]:
        return self

    def __next__(self) -> Any:
        started = time.perf_counter()
        try:
            return next(self._frames)
        finally:
            self.seconds += time.perf_counter() - started


def prefetched_frames(recording: Any, ahead: int = 6, depth_workers: int = 2) -> Iterator[Any]:
    """``recording.frames()`` decoded ahead of the caller: colour on a thread, depth on a pool.

    Yields the same :class:`~fmograph.io.recording.RGBDFrame` items in the same order; a
    decoding error is raised at the frame it belongs to.  At most ``ahead`` frames wait decoded.
    """
    from fmograph.io.recording import RGBDFrame

    count = len(recording)
    colour = iter(recording.rgb)
    colour_pool = ThreadPoolExecutor(1, thread_name_prefix="fmograph-rgb")
    depth_pool = ThreadPoolExecutor(max(1, depth_workers), thread_name_prefix="fmograph-depth")
    pending: deque[tuple[int, int | None, Future[Any], Future[Any] | None]] = deque()

    def submit(index: int) -> None:
        depth_index = recording.depth_index(index)
        depth = None
        if depth_index is not None and recording.depth is not None:
            depth = depth_pool.submit(recording.depth.read, depth_index)
        # One colour thread: the video decodes in order, each next() after the previous one.
        pending.append((index, depth_index, colour_pool.submit(next, colour), depth))

    try:
        for index in range(min(max(1, ahead), count)):
            submit(index)
        upcoming = len(pending)
        while pending:
            index, depth_index, rgb, depth = pending.popleft()
            frame = RGBDFrame(
                index,
                float(recording.rgb_times[index]),
                rgb.result(),
                None if depth is None else depth.result(),
                depth_index,
            )
            if upcoming < count:
                submit(upcoming)
                upcoming += 1
            yield frame
    finally:
        for _, _, rgb, depth in pending:
            rgb.cancel()
            if depth is not None:
                depth.cancel()
        colour_pool.shutdown(wait=True, cancel_futures=True)
        depth_pool.shutdown(wait=True, cancel_futures=True)
        close = getattr(colour, "close", None)
        if close is not None:
            close()  # release the video decoder now, not at garbage collection


def track_recording(
    recording_path: str | os.PathLike[str],
    *,
    out: str | os.PathLike[str] | None = None,
    detections_out: str | os.PathLike[str] | None = None,
    scene: Scene | None = None,
    detector: DetectorName | Any = "classical",
    weights: str | os.PathLike[str] | None = None,
    mode: Literal["batch", "online", "reference"] = "batch",
    forecast: float = 0.0,
    progress: bool = False,
    decode_ahead: int = 6,
    workers: int = 1,
) -> TrackResult:
    """Detect the ball in every frame of a recording, sample its depth, smooth a 3D track.

    ``scene`` defaults to the recording's ``scene.json`` (make one with ``fmograph scene``).
    Writes the track to ``out`` and the detections to ``detections_out`` (default:
    ``detections.csv`` beside ``out``) when ``out`` is given.  ``decode_ahead`` frames are
    decoded on other threads while the detector works (0: decode in the caller's thread).
    ``TrackResult.seconds`` splits the wall time into stages.  ``workers`` > 1: the batch
    smoother's processes (``fmograph.smooth``'s ``workers``).  ``detector`` is a name for
    ``make_detector`` or a detector of one's own configuring (an object with
    ``detect(frames, scene=...) -> Detections``; ``weights`` is then ignored).

    >>> result = track_recording("rec/", out="rec/track.csv")     # doctest: +SKIP
    >>> result.track.position.shape                                # doctest: +SKIP
    """
    from fmograph.io.recording import read_recording
    from fmograph.smoother import smooth

    recording = read_recording(recording_path)
    scene = scene or recording.scene
    if scene is None:
        raise InputError(
            str(Path(recording_path) / "scene.json"),
            None,
            None,
            "no scene: pass --scene or create one with `fmograph scene RECORDING --out scene.json`",
        )
    camera_size = (scene.camera.height, scene.camera.width)
    if camera_size != recording.colour_size:
        # Intrinsics calibrated at another resolution would place every ray wrong, silently.
        height, width = recording.colour_size
        raise InputError(
            recording.path,
            None,
            "camera",
            f"the scene's camera is {scene.camera.width}x{scene.camera.height} but the colour frames are "
            f"{width}x{height}: its intrinsics belong to another resolution",
        )
    found = make_detector(detector, weights) if isinstance(detector, str) else detector
    started = time.perf_counter()
    source = prefetched_frames(recording, decode_ahead) if decode_ahead > 0 else recording.frames()
    frames = _TimedFrames(source)
    try:
        detections = found.detect(_with_progress(frames, len(recording), progress), scene=scene)
    finally:
        source.close()  # stops the decoding threads if the detector gave up early
    detected = time.perf_counter()
    # A frame that timestamps.csv leaves out has no time (the sync summary lists it): its
    # detections cannot be placed on the track's timeline, so they are dropped and counted.
    timed = np.isfinite(np.asarray(detections.t, dtype=float))
    untimed = int(np.count_nonzero(~timed))
    if untimed:
        detections = detections.subset(timed)
    track = smooth(detections, scene, mode=mode, forecast=forecast, workers=workers)
    smoothed = time.perf_counter()
    if out is not None:
        from fmograph.io.detections import write_detections
        from fmograph.io.track import write_track

        write_track(out, track, scene)
        write_detections(detections_out or Path(out).with_name("detections.csv"), detections)
    finished = time.perf_counter()
    seconds = {
        "read": frames.seconds,
        "detect": detected - started - frames.seconds,
        "depth": float(getattr(found.last_report, "depth_seconds", float("nan"))),
        "smooth": smoothed - detected,
        "write": finished - smoothed,
        "total": finished - started,
    }
    skipped = dict(getattr(found.last_report, "rejected", {}))
    if untimed:
        skipped["no_timestamp"] = untimed
    if track.verdicts is not None:
        skipped.update({f"smoother_{k}": v for k, v in track.verdicts.counts().items() if k != "accepted"})
    return TrackResult(
        track=track,
        detections=detections,
        scene=scene,
        frames=len(recording),
        detector_report=found.last_report,
        sync_summary=recording.sync.summary(),
        skipped=skipped,
        seconds=seconds,
    )
