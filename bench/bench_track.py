"""Speed of the whole ``fmograph track`` pipeline on rendered 720p recordings, stage by stage.

Each scenario's shot (seed ``--seed``) is rendered at 1280×720, 60 frames/s (mp4 colour +
16-bit depth PNGs, as a ZED recording would be stored) and run through
:func:`fmograph.pipeline.track_recording` with the classical detector and the batch smoother,
writing the track and detections like the CLI does, ``--repeats`` times on ``--threads``
OpenCV threads (run it under ``taskset -c 0,1`` for a 2-core figure), once per ``--workers``
count of batch-smoother processes (the CLI's default is the CPUs, at most 4; the track is the
same for every count).  The table gives the median run's frames/s and the wall time per frame
of each stage:

* read: waiting for decoded frames (colour video + depth PNGs, decoded ahead on other threads
  unless ``--decode-ahead 0``);
* detect: the detector's own work, depth sampling included; depth: of which sampling depth;
* smooth: the batch smoother; write: the track and detections files;
* CPU: the process's CPU time per frame, all threads together (on a busy machine the wall
  times grow, the CPU time much less).

The header and the last line say how many cores' worth of work two processes get done on the
machine at that moment (``bench/machine.py``): the batch smoother's workers gain what it gives.

A second table times decoding alone (every frame read in order, nothing else), the cost the
read stage hides behind detection.

    .venv/bin/python bench/bench_track.py [--scenarios rally,3] [--repeats 3] [--workers 1,2]
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

import cv2
from machine import parallel_capacity

from fmograph.io.recording import read_recording
from fmograph.pipeline import TrackResult, track_recording
from fmograph.sim.render import render_recording
from fmograph.sim.scenarios import make_scenario
from fmograph.smoother.parallel import default_workers

STAGES = ("read", "detect", "depth", "smooth", "write")
TARGET_FPS = 30.0


def render(folder: Path, scenario: str, seed: int) -> Path:
    target = folder / f"720p_scenario_{scenario}_seed_{seed}"
    if not (target / "scene.json").exists():
        shot = make_scenario(scenario, seed, fps=60.0, resolution="720p")
        render_recording(shot, target, seed=seed)
    return target


def decode_seconds(path: Path) -> tuple[int, float]:
    """Frames and wall seconds to decode every colour and depth frame in order, nothing else."""
    recording = read_recording(path)
    started = time.perf_counter()
    count = sum(1 for _ in recording.frames())
    return count, time.perf_counter() - started


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenarios", default="rally,3")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--decode-ahead", type=int, default=6, help="frames decoded ahead (0: inline)")
    parser.add_argument("--workdir", type=Path, help="keep the rendered recordings here (default: temporary)")
    parser.add_argument(
        "--workers",
        default=f"1,{default_workers()}" if default_workers() > 1 else "1",
        help="batch-smoother process counts to time, comma-separated (default: 1 and the CLI's default)",
    )
    args = parser.parse_args(argv)
    worker_counts = sorted({int(value) for value in args.workers.split(",") if value.strip()})
    cv2.setNumThreads(args.threads)
    scenarios = [name.strip() for name in args.scenarios.split(",") if name.strip()]
    with tempfile.TemporaryDirectory() as temporary:
        folder = args.workdir or Path(temporary)
        paths = {scenario: render(folder, scenario, args.seed) for scenario in scenarios}
        print(
            f"fmograph track, 1280×720 @ 60 frames/s, classical detector + batch smoother, seed {args.seed}, "
            f"{args.threads} OpenCV threads, decode ahead {args.decode_ahead}, median of {args.repeats} runs"
        )
        load = os.getloadavg()[0]
        print(
            f"{os.cpu_count()} CPUs, load average {load:.1f} at the start (other work slows it); "
            f"two processes get {parallel_capacity():.2f} cores' worth of work done (bench/machine.py)"
        )
        header = (
            f"{'scenario':>8} {'workers':>7} {'frames':>6} {'frames/s':>8}  {'ms/frame:':<9}"
            + "".join(f"{stage:>8}" for stage in STAGES)
            + f"{'total':>8}{'CPU':>8}  target ≥ {TARGET_FPS:.0f}"
        )
        print(header)
        print("-" * len(header))
        medians: dict[tuple[str, int], dict[str, float]] = {}
        for scenario, path in paths.items():
            # Worker counts alternate within each repeat, so machine load drifts over them alike.
            runs: dict[int, list[tuple[TrackResult, float]]] = {count: [] for count in worker_counts}
            for _ in range(args.repeats):
                for count in worker_counts:
                    with tempfile.TemporaryDirectory() as out:
                        # The process's CPU time, all threads; worker processes' is not counted.
                        cpu = time.process_time()
                        target = Path(out) / "track.csv"
                        result = track_recording(
                            path, out=target, decode_ahead=args.decode_ahead, workers=count
                        )
                        runs[count].append((result, time.process_time() - cpu))
            for count in worker_counts:
                ordered = sorted(runs[count], key=lambda pair: pair[0].seconds["total"])
                run, cpu_seconds = ordered[len(ordered) // 2]
                frames = run.frames
                per_frame = {name: 1000.0 * value / frames for name, value in run.seconds.items()}
                per_frame["cpu"] = 1000.0 * cpu_seconds / frames
                medians[scenario, count] = per_frame
                rate = frames / run.seconds["total"]
                print(
                    f"{scenario:>8} {count:>7} {frames:>6} {rate:>8.1f}  {'':<9}"
                    + "".join(f"{per_frame[stage]:>8.2f}" for stage in STAGES)
                    + f"{per_frame['total']:>8.2f}{per_frame['cpu']:>8.2f}"
                    + f"  {'ok' if rate >= TARGET_FPS else 'below'}"
                )
        print("\nstage shares of the median run's wall time")
        print(f"{'scenario':>8} {'workers':>7} " + "".join(f"{stage:>8}" for stage in STAGES))
        for (scenario, count), per_frame in medians.items():
            print(
                f"{scenario:>8} {count:>7} "
                + "".join(f"{100.0 * per_frame[stage] / per_frame['total']:>7.1f}%" for stage in STAGES)
            )
        print("\ndecoding alone (colour video + depth PNGs, in order, one thread), median of the repeats")
        print(f"{'scenario':>8} {'frames':>6} {'frames/s':>8} {'ms/frame':>8}")
        for scenario, path in paths.items():
            timings = [decode_seconds(path) for _ in range(args.repeats)]
            count = timings[0][0]
            seconds = statistics.median(seconds for _, seconds in timings)
            print(f"{scenario:>8} {count:>6} {count / seconds:>8.1f} {1000.0 * seconds / count:>8.2f}")
        capacity = parallel_capacity()
        print(f"load average {os.getloadavg()[0]:.1f} at the end; two processes: {capacity:.2f} cores' worth")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
