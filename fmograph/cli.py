"""The ``fmograph`` command: a thin argparse layer over the library.

Each subcommand reads its inputs with :mod:`fmograph.io`, calls the same public function an
analyst would call from Python, and writes its outputs with :mod:`fmograph.io` (atomically).
No estimation logic lives here.

Bad input (:class:`fmograph.errors.InputError`, or an ``OSError`` such as a missing file) is
reported as one line on stderr with exit status 2, never as a traceback.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
from collections.abc import Callable, Iterator
from contextlib import ExitStack, contextmanager

from fmograph.errors import InputError

# How to add a subcommand
# -----------------------
# 1. Write ``_add_<name>(subparsers)``: it creates the parser with ``subparsers.add_parser(...)``,
#    adds the arguments, and ends with ``parser.set_defaults(handler=_run_<name>)``.
# 2. Write ``_run_<name>(args) -> int``: read inputs (fmograph.io), call the library, write outputs
#    (fmograph.io, or inside ``_committed_outputs`` so a failed run leaves none), return 0.
#    Raise InputError for bad input; ``main`` prints it as one line and exits 2.
# 3. Append ``_add_<name>`` to ``SUBCOMMANDS`` at the bottom of this file.
# Planned: simulate, track, scene, plot, batch, compare, train-detector.
# Import heavy modules inside the handler, so ``fmograph --help`` stays fast.

EXIT_OK = 0
EXIT_BAD_INPUT = 2
EXIT_INTERRUPTED = 130
EXIT_INTERNAL_ERROR = 1


def _error_line(error: BaseException) -> str:
    if isinstance(error, OSError) and error.strerror:
        where = error.filename if error.filename is not None else ""
        return f"{where}: {error.strerror}" if where else error.strerror
    return str(error)


@contextmanager
def _committed_outputs(*paths: str | None) -> Iterator[list[str | None]]:
    """Temporary paths for several outputs that are renamed into place only if the block succeeds.

    ``None`` passes through (output not requested); ``-`` (standard output) passes through too.
    """
    from fmograph.io.atomic import STDOUT, atomic_path

    with ExitStack() as stack:
        yield [
            path if path is None or path == STDOUT else os.fspath(stack.enter_context(atomic_path(path)))
            for path in paths
        ]


def _positive_seconds(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number of seconds: {text!r}") from None
    if not (math.isfinite(value) and value >= 0):
        raise argparse.ArgumentTypeError(f"must be zero or more seconds: {text!r}")
    return value


def _integer_at_least(minimum: int) -> Callable[[str], int]:
    """An argparse type: an integer ≥ ``minimum``."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be {minimum} or more: {text!r}")
        return value

    return parse


_positive_int = _integer_at_least(1)


# --- smooth -----------------------------------------------------------------------------------


def _add_smooth(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    from fmograph.smoother import MODES

    parser = subparsers.add_parser(
        "smooth",
        help="detections + scene → 3D track with covariance, outlier verdicts and forecasts",
        description="Estimate the ball's 3D track from a detections file (fmograph CSV or MOT det.txt).",
    )
    parser.add_argument("detections", help="detections CSV or MOT det.txt ('-' = standard input)")
    parser.add_argument("--scene", required=True, help="scene JSON (camera, pose, gravity, ball, planes)")
    parser.add_argument(
        "--out", required=True, help="track output: .csv, or .parquet ('-' = standard output)"
    )
    parser.add_argument("--mode", choices=MODES, default="batch", help="estimator (default: batch)")
    parser.add_argument(
        "--forecast",
        type=_positive_seconds,
        default=0.0,
        metavar="SECONDS",
        help="forecast after the last frame",
    )
    parser.add_argument(
        "--annotate", metavar="PATH", help="also write the detections with accept/reject verdicts"
    )
    parser.add_argument("--events", metavar="PATH", help="also write the bounce events as CSV")
    parser.add_argument(
        "--lag", type=_positive_seconds, metavar="S", help="fixed lag in seconds (--mode online)"
    )
    parser.add_argument(
        "--online-output",
        choices=("lagged", "filtered"),
        help="which online estimate to write (--mode online)",
    )
    _add_workers(parser)
    parser.set_defaults(handler=_run_smooth, parser=parser)


def _add_workers(parser: argparse.ArgumentParser) -> None:
    from fmograph.smoother.parallel import default_workers

    parser.add_argument(
        "--workers",
        type=_positive_int,
        default=default_workers(),
        metavar="N",
        help="processes for the batch smoother's independent solves (default: the CPUs, at most 4; "
        "the track does not depend on it)",
    )


def _summary(track_rows: int, statuses: dict[str, int], bounces: int, counts: dict[str, int] | None) -> str:
    parts = ", ".join(f"{count} {status}" for status, count in statuses.items() if count)
    line = f"{track_rows} rows ({parts or 'none'}), {bounces} bounce{'s' if bounces != 1 else ''}"
    if counts is not None:
        line += "; detections: " + ", ".join(f"{reason} {count}" for reason, count in counts.items())
    return line


def _run_smooth(args: argparse.Namespace) -> int:
    from fmograph.io.detections import read_detections, write_annotated
    from fmograph.io.scene import read_scene
    from fmograph.io.track import write_events, write_track
    from fmograph.model import TRACK_STATUSES
    from fmograph.smoother import smooth

    online_only = [
        flag for flag, value in (("--lag", args.lag), ("--online-output", args.online_output)) if value
    ]
    if online_only and args.mode != "online":
        args.parser.error(f"{' and '.join(online_only)} only apply to --mode online")
    options: dict[str, object] = {}
    if args.lag is not None:
        options["lag"] = args.lag
    if args.online_output is not None:
        options["online_output"] = args.online_output

    scene = read_scene(args.scene)
    if args.detections == "-" and args.mode == "online":
        return _run_smooth_stream(args, scene, options)
    detections = read_detections(args.detections, fps=scene.camera.fps)
    track = smooth(detections, scene, mode=args.mode, forecast=args.forecast, workers=args.workers, **options)
    if args.annotate is not None and track.verdicts is None:
        raise InputError(args.annotate, None, None, f"--mode {args.mode} gives no per-detection verdicts")

    with _committed_outputs(args.out, args.annotate, args.events) as (out, annotate, events):
        write_track(out, track, scene)
        if annotate is not None:
            write_annotated(annotate, detections, track.verdicts)
        if events is not None:
            write_events(events, track)

    statuses = {status: int((track.status == status).sum()) for status in TRACK_STATUSES}
    counts = track.verdicts.counts() if track.verdicts is not None else None
    print(f"fmograph smooth: {_summary(len(track), statuses, len(track.bounces), counts)} → {args.out}",
          file=sys.stderr)  # fmt: skip
    return EXIT_OK


def _run_smooth_stream(args: argparse.Namespace, scene: object, options: dict[str, object]) -> int:
    """``smooth - --mode online``: rows are written (and flushed) as they exist, so a detector can pipe in."""
    from fmograph.io.atomic import atomic_write
    from fmograph.io.stream import TrackStreamWriter, read_detection_stream
    from fmograph.smoother.online import stream_online

    if args.annotate is not None or args.events is not None:
        args.parser.error("--annotate and --events need a detections file, not a stream ('-')")
    if args.out.lower().endswith(".parquet"):
        args.parser.error("a stream ('-') is written as CSV: give --out - or a .csv path")
    with atomic_write(args.out) as handle:  # '-' is standard output
        writer = TrackStreamWriter(handle, scene)  # type: ignore[arg-type]
        chunks = read_detection_stream(sys.stdin, scene.camera.fps)  # type: ignore[attr-defined]
        summary = stream_online(
            chunks, scene, writer.write, forecast=args.forecast, **options  # type: ignore[arg-type]
        )
    fates = ", ".join(f"{reason} {count}" for reason, count in sorted(summary.candidates.items()))
    rows = f"{summary.rows} rows, {summary.forecast_rows} forecast, {summary.bounces} bounces"
    lost = f", {summary.lost_states} states lost" if summary.lost_states else ""
    if summary.implausible_states:
        lost += f", {summary.implausible_states} states not output (at the camera or outside the room)"
    print(f"fmograph smooth: {rows}, {summary.tracks} tracks over {summary.frames} frames{lost}; "
          f"detections: {fates or 'none'} → {args.out}", file=sys.stderr)  # fmt: skip
    return EXIT_OK


# --- evaluate ---------------------------------------------------------------------------------

_METRIC_LABELS: tuple[tuple[str, str], ...] = (
    ("ade_m", "ADE (m)"),
    ("ade_px", "ADE (px)"),
    ("fde_m", "FDE (m)"),
    ("amd_paper", "AMD, paper (truth-set covariance)"),
    ("amd_calibrated", "AMD, calibrated (own covariance; 1.596 = calibrated)"),
    ("coverage", "coverage (all truth frames)"),
    ("coverage_visible", "coverage (visible truth frames)"),
    ("p95_m", "p95 error (m)"),
    ("matched_frames", "matched frames"),
    ("truth_frames", "truth frames"),
)


def _add_evaluate(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    parser = subparsers.add_parser(
        "evaluate",
        help="compare a track with ground truth (ADE, FDE, AMD, coverage, p95)",
        description="Accuracy of a track against ground truth, matched by frame.",
    )
    parser.add_argument("track", help="track CSV or Parquet written by 'fmograph smooth'")
    parser.add_argument("--truth", required=True, help="truth CSV (frame,t,x,y,z[,vx,vy,vz][,visible])")
    parser.add_argument("--scene", help="scene JSON: needed for the pixel ADE")
    parser.add_argument("--include-forecast", action="store_true", help="also score forecast rows")
    parser.add_argument("--json", action="store_true", help="print the metrics as one JSON object")
    parser.set_defaults(handler=_run_evaluate, parser=parser)


def _format_metric(key: str, value: float) -> str:
    if math.isnan(value):
        return "n/a"
    if key.endswith("frames"):
        return str(int(value))
    return f"{value:.4g}"


def _run_evaluate(args: argparse.Namespace) -> int:
    from fmograph.io.scene import read_scene
    from fmograph.io.track import read_track
    from fmograph.io.truth import read_truth
    from fmograph.metrics import evaluate

    scene = read_scene(args.scene) if args.scene else None
    track = read_track(args.track)
    truth = read_truth(args.truth, fps=scene.camera.fps if scene else None)
    metrics = evaluate(track, truth, scene, include_forecast=args.include_forecast)
    if args.json:
        print(json.dumps({key: None if math.isnan(value) else value for key, value in metrics.items()}))
        return EXIT_OK
    width = max(len(label) for _, label in _METRIC_LABELS)
    print(f"{'metric':<{width}}  value")
    for key, label in _METRIC_LABELS:
        print(f"{label:<{width}}  {_format_metric(key, metrics[key])}")
    return EXIT_OK


# --- simulate ---------------------------------------------------------------------------------

# Kept in step with fmograph.sim.scenarios.SCENARIO_NAMES (a test checks); listed here so that
# ``fmograph --help`` does not import the simulator.
_SIMULATE_SCENARIOS = ("1", "2", "3", "4", "5", "rally")
_SIMULATE_RESOLUTIONS = ("720p", "vga")


def _positive_number(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"must be more than zero: {text!r}")
    return value


_seed = _integer_at_least(0)


def _add_simulate(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    parser = subparsers.add_parser(
        "simulate",
        help="simulate a racquetball shot: truth, bounce events, noisy detections (and frames)",
        description="Simulate one of the paper's scenarios on a racquetball court and write scene.json, "
        "truth.csv, events.csv, detections.csv and labels.csv into a folder.",
    )
    parser.add_argument(
        "--scenario",
        required=True,
        choices=_SIMULATE_SCENARIOS,
        help="1 corner bounces, 2 high-speed front wall, 3 occlusion, 4 far to near, 5 floor + side "
        "wall, rally",
    )
    parser.add_argument("--seed", type=_seed, default=0, help="which shot of that kind (default 0)")
    parser.add_argument("--out", required=True, metavar="DIR", help="output folder (created if needed)")
    parser.add_argument("--render", action="store_true", help="also render the RGB-D frames")
    parser.add_argument("--fps", type=_positive_number, default=60.0, help="camera frame rate (default 60)")
    parser.add_argument(
        "--duration", type=_positive_number, metavar="S", help="seconds filmed (default: the scenario's)"
    )
    parser.add_argument(
        "--resolution", choices=_SIMULATE_RESOLUTIONS, default="720p", help="camera resolution (default 720p)"
    )
    parser.set_defaults(handler=_run_simulate, parser=parser)


def _run_simulate(args: argparse.Namespace) -> int:
    from fmograph.sim.noise import NoiseParams, detections_from_truth
    from fmograph.sim.recording import write_simulation
    from fmograph.sim.scenarios import make_scenario

    shot = make_scenario(
        args.scenario, args.seed, fps=args.fps, duration=args.duration, resolution=args.resolution
    )
    params = NoiseParams()
    detections, labels = detections_from_truth(shot, params, seed=args.seed)
    if args.render:
        from fmograph.sim.render import render_recording

        # First: the renderer puts its folder in place whole, replacing what was there.
        render_recording(shot, args.out, args.seed)
    write_simulation(shot, args.out, detections, labels, noise_params=params)
    counts = labels.counts
    print(
        f"fmograph simulate: scenario {shot.name} seed {shot.seed}: {counts['frames']} frames "
        f"({int(shot.visible.sum())} visible), {len(shot.events)} events, {len(detections)} detections "
        f"({counts['true_detections']} ball, {counts['clutter']} clutter, {counts['distractors']} "
        f"distractors; {counts['frames_missed']} frames missed, {counts['frames_out_of_view']} out of view) "
        f"→ {args.out}",
        file=sys.stderr,
    )
    return EXIT_OK


# --- compare ----------------------------------------------------------------------------------


def _add_compare(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    from fmograph.compare import add_compare_arguments

    parser = subparsers.add_parser(
        "compare",
        help="every tracker on the same detections: the paper's Table 3 per data set",
        description="Run fmograph, the reference, Kalman and BoxMOT baselines on simulated scenarios and "
        "real trajectories; print Markdown tables and write them (and plots) to --out.",
    )
    add_compare_arguments(parser)
    parser.set_defaults(handler=_run_compare, parser=parser)


def _run_compare(args: argparse.Namespace) -> int:
    from fmograph.compare import run_from_args

    return run_from_args(args, "fmograph compare")


# --- track ------------------------------------------------------------------------------------


def _add_track(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    parser = subparsers.add_parser(
        "track",
        help="RGB-D recording → detections with depth → 3D track (the whole pipeline)",
        description="Read a recording folder (rgb.mp4 or rgb/*.png, depth/*.png|npy, timestamps.csv, "
        "scene.json) or a TUM RGB-D folder, detect the ball in every frame, sample its depth, smooth a "
        "3D track; writes the track and detections.csv beside it.",
    )
    parser.add_argument("recording", metavar="RECORDING", help="recording folder")
    parser.add_argument("--out", required=True, metavar="TRACK", help="track CSV (or .parquet)")
    parser.add_argument("--scene", metavar="SCENE", help="scene JSON (default: RECORDING/scene.json)")
    parser.add_argument("--detector", choices=("classical", "learned"), default="classical")
    parser.add_argument("--weights", metavar="PATH", help="learned detector weights (default: shipped)")
    parser.add_argument(
        "--no-flip-average", action="store_true",
        help="learned: one pass of the network per frame, not averaged with its mirror image (half its cost)",
    )  # fmt: skip
    parser.add_argument("--mode", choices=("batch", "online", "reference"), default="batch")
    parser.add_argument("--detections", metavar="PATH", help="detections CSV (default: beside TRACK)")
    parser.add_argument("--forecast", type=_positive_seconds, default=0.0, metavar="SECONDS")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    _add_workers(parser)
    parser.set_defaults(handler=_run_track, parser=parser)


def _run_track(args: argparse.Namespace) -> int:
    from fmograph.io.scene import read_scene
    from fmograph.pipeline import make_detector, track_recording

    scene = read_scene(args.scene) if args.scene else None
    result = track_recording(
        args.recording,
        out=args.out,
        detections_out=args.detections,
        scene=scene,
        detector=make_detector(args.detector, args.weights, flip_average=not args.no_flip_average),
        mode=args.mode,
        forecast=args.forecast,
        progress=not args.no_progress,
        workers=args.workers,
    )
    skipped = ", ".join(f"{k} {v}" for k, v in sorted(result.skipped.items())) or "none"
    print(
        f"fmograph track: {result.frames} frames, {len(result.detections)} detections, "
        f"{len(result.track)} track rows; {result.sync_summary}; skipped: {skipped} → {args.out}",
        file=sys.stderr,
    )
    return EXIT_OK


# --- plot -------------------------------------------------------------------------------------


def _add_plot(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    parser = subparsers.add_parser(
        "plot",
        help="a track as a 3D plot (PNG), or drawn on a recording's frames (mp4)",
        description="Plot a track written by 'fmograph smooth': a 3D PNG with bounces and covariance "
        "ellipses, or with --video the track and its forecast drawn on the recording's frames (mp4).",
    )
    parser.add_argument("track", help="track CSV or Parquet written by 'fmograph smooth'")
    parser.add_argument("--truth", help="truth CSV to draw beside the track")
    parser.add_argument("--scene", help="scene JSON (planes, camera; default with --video: the recording's)")
    parser.add_argument("--events", help="bounce events CSV ('fmograph smooth --events') to mark the bounces")
    parser.add_argument("--video", metavar="RECORDING", help="recording folder: write an annotated mp4")
    parser.add_argument("--out", required=True, help="output file: .png, or .mp4 with --video")
    parser.set_defaults(handler=_run_plot, parser=parser)


def _run_plot(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from fmograph.io.scene import read_scene
    from fmograph.io.track import read_events, read_track
    from fmograph.io.truth import read_truth

    wanted = ".mp4" if args.video else ".png"
    if not args.out.lower().endswith(wanted):
        args.parser.error(f"--out must end in {wanted}{' with --video' if args.video else ''}")
    scene = read_scene(args.scene) if args.scene else None
    track = read_track(args.track)
    if args.events:
        track = replace(track, bounces=read_events(args.events))
    if args.video:
        from fmograph.viz import annotate_video

        if args.truth:
            args.parser.error("--truth is drawn in the 3D plot only, not on --video")
        summary = annotate_video(args.video, track, args.out, scene, forecast_horizon=0.0)
        shown = (f"{summary.frames_with_estimate} with an estimate, "
                 f"{summary.frames_with_forecast_rows} with forecast rows")  # fmt: skip
        print(f"fmograph plot: {summary.frames} frames ({shown}) → {args.out}", file=sys.stderr)
        return EXIT_OK
    import matplotlib.pyplot as plt

    from fmograph.viz import plot_track

    truth = read_truth(args.truth, fps=scene.camera.fps if scene else None) if args.truth else None
    axes = plot_track(track, truth=truth, scene=scene, out=args.out)
    plt.close(axes.figure)
    print(f"fmograph plot: {len(track)} rows, {len(track.bounces)} bounces → {args.out}", file=sys.stderr)
    return EXIT_OK


# --- batch ------------------------------------------------------------------------------------


def _add_batch(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    from fmograph.batchjobs import add_batch_arguments

    parser = subparsers.add_parser(
        "batch",
        help="smooth every recording of a folder in parallel (Dask) into one Parquet dataset",
        description="Smooth every recording folder (detections.csv + scene.json) or detections file of "
        "RECORDINGS_DIR on a Dask cluster; write DIR/tracks/recording=NAME/part.parquet, "
        "DIR/bounces/…, and DIR/summary.csv. Finished recordings are skipped on a rerun. "
        "Exit status 1 when a recording failed (the others are still written).",
    )
    add_batch_arguments(parser)
    parser.set_defaults(handler=_run_batch, parser=parser)


def _run_batch(args: argparse.Namespace) -> int:
    from fmograph.batchjobs import run_from_args

    return run_from_args(args)


# --- scene ------------------------------------------------------------------------------------


def _intrinsics(text: str) -> tuple[float, float, float, float]:
    try:
        values = tuple(float(part) for part in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected FX,FY,CX,CY numbers: {text!r}") from None
    if len(values) != 4 or not all(math.isfinite(v) for v in values) or min(values[:2]) <= 0:
        raise argparse.ArgumentTypeError(f"expected FX,FY,CX,CY with positive focal lengths: {text!r}")
    return values  # type: ignore[return-value]


def _restitutions(text: str) -> dict[str, float]:
    out: dict[str, float] = {}
    for item in filter(None, (part.strip() for part in text.split(","))):
        name, _, value = item.partition("=")
        try:
            out[name.strip()] = float(value)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected NAME=VALUE pairs: {item!r}") from None
    return out


def _add_scene(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    parser = subparsers.add_parser(
        "scene",
        help="RGB-D recording → scene JSON: floor, walls, gravity and world frame from the depth",
        description="Fit the floor and walls (Open3D RANSAC) to depth frames spread over a recording, "
        "set gravity from the floor normal and a world frame with the floor at z = 0, name the planes "
        "(floor, front, left, right, back, ceiling) and write a scene JSON.",
    )
    parser.add_argument("recording", metavar="RECORDING", help="recording folder (depth frames)")
    parser.add_argument("--out", required=True, metavar="SCENE", help="scene JSON to write")
    parser.add_argument("--camera", metavar="SCENE", help="take the camera from this scene JSON")
    parser.add_argument(
        "--intrinsics", type=_intrinsics, metavar="FX,FY,CX,CY", help="camera intrinsics (pixels)"
    )
    parser.add_argument("--frames", type=int, default=30, help="depth frames used (spread over the clip)")
    parser.add_argument(
        "--restitution", type=_restitutions, default={}, metavar="NAME=E,…", help="e.g. floor=0.78,front=0.85"
    )
    parser.set_defaults(handler=_run_scene, parser=parser)


def _run_scene(args: argparse.Namespace) -> int:
    from fmograph.io.recording import read_recording
    from fmograph.io.scene import read_scene, write_scene
    from fmograph.model import Camera
    from fmograph.scene_estimation import estimate_scene_from_recording

    if args.frames < 1:
        args.parser.error("--frames must be at least 1")
    camera = read_scene(args.camera).camera if args.camera else None
    if args.intrinsics is not None:
        first = next(iter(read_recording(args.recording).rgb), None)
        if first is None:
            raise InputError(args.recording, None, None, "recording has no colour frames")
        fx, fy, cx, cy = args.intrinsics
        camera = Camera(first.shape[1], first.shape[0], fx, fy, cx, cy)
    scene, report = estimate_scene_from_recording(
        args.recording, camera=camera, depth_frames=args.frames, restitution=args.restitution
    )
    write_scene(args.out, scene)
    planes = ", ".join(f"{name} ({count} pts, rms {rms * 100:.1f} cm)" for name, count, rms in report.planes)
    print(
        f"fmograph scene: {report.depth_images} depth frames, {report.points_used} points, "
        f"{report.points_unexplained} unexplained; planes: {planes}; camera {report.camera_height:.2f} m "
        f"above the floor → {args.out}",
        file=sys.stderr,
    )
    return EXIT_OK


# --- train-detector ---------------------------------------------------------------------------


def _add_train_detector(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    parser = subparsers.add_parser(
        "train-detector",
        help="train the learned (heat-map) ball detector on rendered recordings with YOLO labels",
        description="Train fmograph's TrackNet-style detector on the CPU from recording folders with "
        "labels/NNNNNN.txt (what 'fmograph simulate --frames' renders) and write its weights.",
    )
    parser.add_argument("recordings", nargs="+", metavar="RECORDING", help="recording folders with labels/")
    parser.add_argument("--out", required=True, metavar="WEIGHTS", help="weights file (.pt) to write")
    parser.add_argument("--epochs", type=int, default=40)
    parser.add_argument("--steps", type=int, default=40, help="steps per epoch")
    parser.add_argument("--batch", type=int, default=24, help="crops per step")
    parser.add_argument("--crop", type=int, default=128, help="crop size (network-input pixels)")
    parser.add_argument("--minutes", type=float, help="stop after this much wall time (weights are saved)")
    parser.add_argument(
        "--hard-share", type=float, default=0.3,
        help="share of crops centred on the network's own false positives, mined during training (0: none)",
    )  # fmt: skip
    parser.add_argument(
        "--mine-at", metavar="EPOCHS",
        help="comma-separated epochs after which false positives are mined (default: each quarter but last)",
    )  # fmt: skip
    parser.add_argument(
        "--disc-steps", type=int, default=400,
        help="steps fitting the disc map (the ball's diameter, for the depth sampler; needs ball_render.csv)",
    )  # fmt: skip
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, help="torch CPU threads")
    parser.set_defaults(handler=_run_train_detector, parser=parser)


def _run_train_detector(args: argparse.Namespace) -> int:
    from fmograph.detect.learned import add_disc_head, train_detector

    if min(args.epochs, args.steps, args.batch) < 1 or args.crop < 16:
        args.parser.error("--epochs, --steps and --batch must be positive, --crop at least 16")
    if args.disc_steps < 0:
        args.parser.error("--disc-steps must not be negative")
    if not 0.0 <= args.hard_share <= 0.3:
        args.parser.error("--hard-share must lie in [0, 0.3] (0.7 of the crops hold a ball)")
    try:
        mine_at = None if args.mine_at is None else [int(part) for part in args.mine_at.split(",") if part]
    except ValueError:
        args.parser.error(f"--mine-at: not comma-separated epochs: {args.mine_at!r}")
    report = train_detector(
        args.recordings,
        args.out,
        args.epochs,
        steps_per_epoch=args.steps,
        batch_size=args.batch,
        crop=args.crop,
        seed=args.seed,
        threads=args.threads,
        time_limit=None if args.minutes is None else 60.0 * args.minutes,
        log=lambda line: print(f"fmograph train-detector: {line}", file=sys.stderr),
        hard_share=args.hard_share,
        mining_epochs=mine_at,
    )
    if args.disc_steps > 0:
        try:
            add_disc_head(
                args.out, args.recordings, args.disc_steps, seed=args.seed, threads=args.threads,
                log=lambda line: print(f"fmograph train-detector: {line}", file=sys.stderr),
            )  # fmt: skip
        except InputError as error:  # recordings without the renderer's truth: the weights stay box-only
            print(f"fmograph train-detector: disc map not fitted: {error}", file=sys.stderr)
    print(
        f"fmograph train-detector: {report.recordings} recordings ({report.labelled_frames} of "
        f"{report.frames} frames labelled), {report.steps} steps in {report.seconds:.0f} s, loss "
        f"{report.first_loss:.3f} → {report.last_loss:.3f} → {args.out}",
        file=sys.stderr,
    )
    return EXIT_OK


# --- entry point ------------------------------------------------------------------------------

SUBCOMMANDS: list[Callable[[argparse._SubParsersAction[argparse.ArgumentParser]], None]] = [
    _add_smooth,
    _add_evaluate,
    _add_simulate,
    _add_compare,
    _add_track,
    _add_plot,
    _add_batch,
    _add_scene,
    _add_train_detector,
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="fmograph",
        description="Physics-guided 3D tracking of fast, small balls from RGB-D detections.",
    )
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for add in SUBCOMMANDS:
        add(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the command line; returns the exit status (0 ok, 2 bad input or usage)."""
    # FFmpeg's own log lines ("moov atom not found") would come before the one line that names
    # the bad video; OpenCV reads this when it opens the first video.
    os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        return int(args.handler(args))
    except SystemExit as exit_request:  # argparse usage errors and --help
        return exit_request.code if isinstance(exit_request.code, int) else EXIT_BAD_INPUT
    except (InputError, OSError) as error:
        print(f"fmograph: {_error_line(error)}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("fmograph: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except Exception as error:  # a bug, not bad input: still one line, never a traceback
        if os.environ.get("FMOGRAPH_DEBUG"):
            raise
        print(
            f"fmograph: internal error ({type(error).__name__}: {error}); rerun with FMOGRAPH_DEBUG=1 "
            "for the traceback",
            file=sys.stderr,
        )
        return EXIT_INTERNAL_ERROR


if __name__ == "__main__":
    raise SystemExit(main())
