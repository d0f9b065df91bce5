"""Batch smoothing throughput and memory on long 60 fps recordings (issue 4's speed target).

    python bench/bench_speed.py [--minutes 1] [--repeats 3] [--workers 2]

Builds a recording of back-to-back simulated rallies (30 s each, renumbered into one frame
sequence), then times ``smooth_batch`` on the first half and on the whole (process start-up and
simulation excluded; median of ``--repeats``), and traces Python memory peaks to show whether
memory grows linearly with frames.  Target: ≥ 10,000 frames/s on one core with the defaults.
``--workers N`` (N > 1) adds the whole recording timed with the batch smoother's trial solves on N
processes (the CLI's default; the same tracks), in the same run.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
import tracemalloc

import numpy as np
from machine import parallel_capacity

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from fmograph.model import Detections
from fmograph.sim.noise import detections_from_truth
from fmograph.sim.scenarios import make_scenario
from fmograph.smoother.batch import smooth_batch

RALLY_SECONDS = 30.0


def long_recording(minutes: float) -> tuple[Detections, object, int]:
    parts, offset, scene = [], 0, None
    count = max(1, round(minutes * 60 / RALLY_SECONDS))
    for seed in range(count):
        shot = make_scenario("rally", seed, duration=RALLY_SECONDS)
        scene = shot.scene
        detections, _ = detections_from_truth(shot, seed=seed)
        parts.append((detections, offset))
        offset += len(shot.flight)
    fps = scene.camera.fps
    frame = np.concatenate([d.frame + o for d, o in parts])
    merged = Detections(
        frame=frame,
        t=frame / fps,
        u=np.concatenate([d.u for d, _ in parts]),
        v=np.concatenate([d.v for d, _ in parts]),
        w=np.concatenate([d.w for d, _ in parts]),
        h=np.concatenate([d.h for d, _ in parts]),
        conf=np.concatenate([d.conf for d, _ in parts]),
        depth=np.concatenate([d.depth for d, _ in parts]),
    )
    return merged, scene, offset


def timed(detections: Detections, scene: object, repeats: int, workers: int = 1) -> tuple[float, int]:
    times = []
    rows = 0
    for _ in range(repeats):
        start = time.perf_counter()
        track = smooth_batch(detections, scene, workers=workers)
        times.append(time.perf_counter() - start)
        rows = len(track)
    return statistics.median(times), rows


def peak_memory(detections: Detections, scene: object) -> float:
    tracemalloc.start()
    smooth_batch(detections, scene)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return peak / 2**20


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=1.0)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--workers", type=int, default=1, help="also time the whole on this many processes")
    args = parser.parse_args(argv)
    detections, scene, frames = long_recording(args.minutes)
    half = detections.subset(detections.frame < frames // 2)
    smooth_batch(half.subset(np.arange(min(200, len(half)))), scene)  # imports and caches warm
    rows = ["| recording | frames | seconds (median) | frames/s | peak traced MiB |", "|---|---|---|---|---|"]
    results = []
    for name, dets, count in (("first half", half, frames // 2), ("whole", detections, frames)):
        seconds, _ = timed(dets, scene, args.repeats)
        memory = peak_memory(dets, scene)
        results.append((count, seconds, memory))
        rows.append(f"| {name} | {count} | {seconds:.2f} | {count / seconds:.0f} | {memory:.1f} |")
    (n1, s1, m1), (n2, s2, m2) = results
    spread, capacity = None, None
    if args.workers > 1:
        capacity = parallel_capacity(args.workers)
        spread, _ = timed(detections, scene, args.repeats, args.workers)
        name = f"whole, {args.workers} processes"
        rows.append(f"| {name} | {frames} | {spread:.2f} | {frames / spread:.0f} | |")
    print(
        f"Batch smoothing, {args.minutes:g} min of 60 fps rallies, one process unless said "
        f"(python bench/bench_speed.py --minutes {args.minutes:g} --workers {args.workers})\n"
    )
    print("\n".join(rows))
    print(
        f"\ntime ratio whole/half {s2 / s1:.2f} (linear: {n2 / n1:.2f}); memory ratio {m2 / m1:.2f}; "
        f"target ≥ 10,000 frames/s: {'met' if n2 / s2 >= 10_000 else 'NOT met'} ({n2 / s2:.0f})"
    )
    if spread is not None:
        print(
            f"{args.workers} processes: {s2 / spread:.2f}× one; the machine gave {args.workers} processes "
            f"{capacity:.2f} cores' worth of work just before (bench/machine.py)"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
