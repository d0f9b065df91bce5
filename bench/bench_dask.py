"""Throughput of ``fmograph batch`` with 1 and 2 local Dask workers on simulated games.

    python bench/bench_dask.py [--games 20] [--duration 3] [--mode batch] [--workers 1,2]

Makes ``--games`` rallies (``make_scenario("rally", seed)`` + ``detections_from_truth`` +
``write_simulation``) in a temporary folder, then runs :func:`fmograph.batchjobs.run_batch` over
them once per worker count, each into a fresh output folder on a fresh ``LocalCluster``.
Throughput is recordings per second of the run itself, after the cluster has started and each
worker has imported the smoothers (both times are shown); the ratio to one worker is the speed-up.
Target: 2 workers ≥ 1.7× one worker — a machine with 2 cores runs the scheduler and this client
beside the workers, so the ideal 2× is out of reach.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

from fmograph.batchjobs import run_batch
from fmograph.sim.noise import detections_from_truth
from fmograph.sim.recording import write_simulation
from fmograph.sim.scenarios import make_scenario

TARGET_SPEEDUP = 1.7


def make_games(folder: Path, games: int, duration: float) -> float:
    """Write ``games`` simulated rallies into ``folder``; returns the seconds of play."""
    played = 0.0
    for seed in range(games):
        shot = make_scenario("rally", seed, duration=duration)
        detections, labels = detections_from_truth(shot, seed=seed)
        write_simulation(shot, folder / f"game_{seed:02d}", detections, labels)
        played += shot.flight.duration
    return played


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--games", type=int, default=20)
    parser.add_argument("--duration", type=float, default=3.0, help="seconds per rally (default 3)")
    parser.add_argument("--mode", choices=("batch", "reference", "online"), default="batch")
    parser.add_argument("--workers", default="1,2", help="worker counts to compare (default 1,2)")
    args = parser.parse_args(argv)
    counts = [int(part) for part in args.workers.split(",")]

    with tempfile.TemporaryDirectory(prefix="bench_dask_") as scratch:
        root = Path(scratch)
        started = time.perf_counter()
        played = make_games(root / "games", args.games, args.duration)
        simulated = time.perf_counter() - started
        print(f"{args.games} rallies ({played:.0f} s of play) simulated in {simulated:.1f} s; "
              f"mode {args.mode}; {os.cpu_count()} cores, Python {platform.python_version()}",
              flush=True)  # fmt: skip
        results = []
        for workers in counts:
            load = os.getloadavg()[0]
            result = run_batch(root / "games", root / f"out_{workers}", mode=args.mode, workers=workers,
                               progress=False)  # fmt: skip
            if result.counts.get("ok", 0) != args.games:
                print(f"{workers} workers: only {result.counts} — see {result.summary_path}", file=sys.stderr)
                return 1
            results.append((workers, result, load))

    base = args.games / results[0][1].run_seconds
    # "busy": the recordings' own smoothing seconds over the run's wall time — how many workers were
    # effectively computing (below the worker count: waiting for a core other programs held).
    print()
    print("| workers | load before | start + warm-up (s) | run (s) | recordings/s | speed-up | busy |")
    print("|---:|---:|---:|---:|---:|---:|---:|")
    for workers, result, load in results:
        throughput = args.games / result.run_seconds
        busy = sum(row["seconds"] for row in result.rows) / result.run_seconds
        print(f"| {workers} | {load:.1f} | {result.startup_seconds:.1f} | {result.run_seconds:.1f} | "
              f"{throughput:.2f} | {throughput / base:.2f}× | {busy:.2f} |")  # fmt: skip
    if len(results) > 1 and results[0][0] == 1:
        speedup = (args.games / results[-1][1].run_seconds) / base
        verdict = "met" if speedup >= TARGET_SPEEDUP else "NOT met"
        print(
            f"\n{results[-1][0]} workers: {speedup:.2f}× one worker "
            f"(target ≥ {TARGET_SPEEDUP}×: {verdict}; 'load before' counts other programs on the cores)"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
