"""Issue 5's benchmark: the online fixed-lag smoother's latency, memory and accuracy.

    python bench/bench_online.py [--seeds 3] [--scenarios 1,2,3,4,5,rally] [--minutes 30]
                                 [--latency-seconds 60] [--workers 2] [--skip accuracy,memory,latency]
                                 [--depth-dropout uniform|sensor]

* Latency: one process on one core (BLAS threads pinned to 1), 60 fps, lag 0.5 s: the time of each
  ``OnlineSmoother.update`` (gating, window update, lagged release) plus ``Estimate.forecast(0.2)``
  on simulated rallies; wall clock and this thread's CPU time, median / p90 / p99 / max.
* Memory: a ``--minutes`` long stream (simulated rallies, one after another, renumbered), RSS and
  the count of live Python objects (and, with ``--tracemalloc``, traced memory) sampled every
  simulated minute; growth from minute 1 to the end, and the largest window (keys in the
  smoother) and factor-slot count seen.
* Accuracy: per scenario and seed, 3D ADE (cm) of the batch smoother, of the online lagged output
  (0.5 s) and of the zero-latency filtered output, each on its own rows against the truth, and
  the rows each output has; ``--depth-dropout sensor`` loses depth as a stereo camera does for a
  small fast ball (``fmograph.sim.noise``: none beyond ≈10 m or under blur).

Then the target checks: median ≤ 0.5 ms, p99 ≤ 2 ms, flat memory, lagged ADE ≤ 1.3 × batch ADE.
"""

from __future__ import annotations

import os

# One core: BLAS must not spread the tiny matrix products over threads.
for _variable in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")

import argparse  # noqa: E402
import gc  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import tracemalloc  # noqa: E402
from collections.abc import Iterator  # noqa: E402
from concurrent.futures import ProcessPoolExecutor  # noqa: E402
from functools import lru_cache  # noqa: E402

import numpy as np  # noqa: E402

from fmograph.metrics import ade  # noqa: E402
from fmograph.model import Detections, Truth  # noqa: E402
from fmograph.sim.noise import NoiseParams, detections_from_truth  # noqa: E402
from fmograph.sim.scenarios import SimulatedShot, make_scenario  # noqa: E402
from fmograph.smoother.batch import smooth_batch  # noqa: E402
from fmograph.smoother.online import OnlineSmoother, smooth_online  # noqa: E402

LAG = 0.5
FORECAST = 0.2
TARGET_MEDIAN_MS = 0.5
TARGET_P99_MS = 2.0
TARGET_ADE_RATIO = 1.3
RALLY_SECONDS = 6.0
DISTINCT_RALLIES = 12  # a long stream cycles through this many simulated rallies


@lru_cache(maxsize=DISTINCT_RALLIES)
def rally_detections(seed: int) -> Detections:
    shot = make_scenario("rally", seed, duration=RALLY_SECONDS)
    return detections_from_truth(shot, seed=seed)[0]


def shot_truth(shot: SimulatedShot) -> Truth:
    return shot.flight.truth()


def rally_stream(seconds: float, first_seed: int = 0) -> Iterator[tuple[int, float, Detections]]:
    """(frame, t, candidates) for every frame of simulated rallies played one after another,
    with a second without the ball between two rallies (a camera's continuous stream)."""
    fps = 60.0
    total = int(seconds * fps)
    offset = 0
    seed = first_seed
    while True:
        detections = rally_detections(first_seed + (seed - first_seed) % DISTINCT_RALLIES)
        frames = np.asarray(detections.frame)
        length = (int(frames[-1]) + 1 if frames.size else int(RALLY_SECONDS * fps)) + int(fps)
        for frame in range(length):
            if offset + frame >= total:
                return
            rows = np.arange(np.searchsorted(frames, frame), np.searchsorted(frames, frame, side="right"))
            chunk = detections.subset(rows)
            t = (offset + frame) / fps
            yield offset + frame, t, Detections(
                chunk.frame + offset, np.full(len(chunk), t), chunk.u, chunk.v, chunk.w, chunk.h, chunk.conf,
                chunk.depth,
            )  # fmt: skip
        offset += length
        seed += 1


def scene_of_rally():
    return make_scenario("rally", 0, duration=1.0).scene


# ---------------------------------------------------------------------------------------------


def latency(seconds: float) -> dict[str, np.ndarray]:
    frames = list(rally_stream(seconds))  # simulated beforehand: only the smoother is timed
    smoother = OnlineSmoother(scene_of_rally(), LAG)
    wall_update, wall_total, cpu_update, cpu_total = [], [], [], []
    for frame, t, candidates in frames:
        wall0, cpu0 = time.perf_counter_ns(), time.thread_time_ns()
        estimate = smoother.update(frame, t, candidates)
        wall1, cpu1 = time.perf_counter_ns(), time.thread_time_ns()
        estimate.forecast(FORECAST)
        wall2, cpu2 = time.perf_counter_ns(), time.thread_time_ns()
        wall_update.append(wall1 - wall0)
        wall_total.append(wall2 - wall0)
        cpu_update.append(cpu1 - cpu0)
        cpu_total.append(cpu2 - cpu0)
    smoother.finish()
    as_ms = {name: np.array(values) / 1e6 for name, values in (
        ("update (wall)", wall_update), ("update + forecast (wall)", wall_total),
        ("update (cpu)", cpu_update), ("update + forecast (cpu)", cpu_total),
    )}  # fmt: skip
    return as_ms


def rss_bytes() -> int:
    try:
        with open("/proc/self/statm") as handle:
            return int(handle.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except OSError:
        import resource

        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def memory(minutes: float, trace: bool) -> dict[str, object]:
    """Stream ``minutes`` of rallies; sample RSS, live objects and (with ``trace``) traced memory."""
    fps = 60.0
    smoother = OnlineSmoother(scene_of_rally(), LAG)
    if trace:
        tracemalloc.start()  # exact, but makes every allocation slower
    samples: list[tuple[float, int, int, int]] = []
    largest_window, largest_slots, frames = 0, 0, 0
    started = time.perf_counter()
    for frame, t, candidates in rally_stream(minutes * 60.0, first_seed=100):
        smoother.update(frame, t, candidates)
        frames += 1
        largest_window = max(largest_window, smoother.window_keys)
        largest_slots = max(largest_slots, smoother.window_factor_slots)
        if frame % int(60 * fps) == 0:
            traced = tracemalloc.get_traced_memory()[0] if trace else -1
            samples.append((t / 60.0, rss_bytes(), len(gc.get_objects()), traced))
            print(f"  minute {t / 60.0:5.1f}: RSS {samples[-1][1] / 2**20:7.1f} MiB, "
                  f"{samples[-1][2]} objects", flush=True)  # fmt: skip
    smoother.finish()
    if trace:
        tracemalloc.stop()
    return {
        "samples": samples,
        "frames": frames,
        "largest_window": largest_window,
        "largest_slots": largest_slots,
        "seconds": time.perf_counter() - started,
        "lost_states": smoother.lost_states,
    }


def accuracy_one(job: tuple[str, int, str]) -> tuple[str, int, float, float, float, int, int, int]:
    scenario, seed, depth_dropout = job
    shot = make_scenario(scenario, seed)
    detections, _ = detections_from_truth(shot, NoiseParams(depth_dropout=depth_dropout), seed=seed)
    truth = shot_truth(shot)
    batch = smooth_batch(detections, shot.scene)
    lagged = smooth_online(detections, shot.scene, lag=LAG, online_output="lagged")
    filtered = smooth_online(detections, shot.scene, lag=LAG, online_output="filtered")
    return (
        scenario, seed, 100 * ade(batch, truth), 100 * ade(lagged, truth), 100 * ade(filtered, truth),
        len(batch), len(lagged), len(filtered),
    )  # fmt: skip


# ---------------------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--scenarios", default="1,2,3,4,5,rally")
    parser.add_argument("--minutes", type=float, default=30.0)
    parser.add_argument("--latency-seconds", type=float, default=60.0)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--skip", default="", help="comma-separated: latency, memory, accuracy")
    parser.add_argument("--tracemalloc", action="store_true", help="also trace Python memory (slow)")
    parser.add_argument("--depth-dropout", default="uniform", choices=("uniform", "sensor"))
    args = parser.parse_args(argv)
    skip = {s.strip() for s in args.skip.split(",") if s.strip()}
    checks: list[tuple[str, bool]] = []

    if "latency" not in skip:
        results = latency(args.latency_seconds)
        frames = len(next(iter(results.values())))
        print(f"\nLatency per frame, lag {LAG} s, forecast {FORECAST} s, {frames} frames (ms)")
        print(f"{'':28s} {'median':>8s} {'p90':>8s} {'p99':>8s} {'max':>8s}")
        for name, values in results.items():
            p50, p90, p99 = np.percentile(values, [50, 90, 99])
            print(f"{name:28s} {p50:8.3f} {p90:8.3f} {p99:8.3f} {values.max():8.3f}")
        total = results["update + forecast (cpu)"]
        checks.append(
            (f"median update+forecast ≤ {TARGET_MEDIAN_MS} ms (cpu)", np.median(total) <= TARGET_MEDIAN_MS)
        )
        checks.append(
            (f"p99 update+forecast ≤ {TARGET_P99_MS} ms (cpu)", np.percentile(total, 99) <= TARGET_P99_MS)
        )

    if "memory" not in skip:
        print(f"\nMemory over a {args.minutes:g}-minute stream", flush=True)
        report = memory(args.minutes, args.tracemalloc)
        samples = report["samples"]
        print(f"{report['frames']} frames in {report['seconds']:.0f} s")
        print(f"{'minute':>8s} {'RSS (MiB)':>10s} {'objects':>9s} {'traced (MiB)':>13s}")
        for minute, rss, objects, traced in samples:
            shown = f"{traced / 2**20:13.2f}" if traced >= 0 else f"{'-':>13s}"
            print(f"{minute:8.1f} {rss / 2**20:10.1f} {objects:9d} {shown}")
        print(
            f"largest window: {report['largest_window']} keys; factor slots: {report['largest_slots']}; "
            f"lost states: {report['lost_states']}"
        )
        if len(samples) >= 3:
            first, last = samples[1], samples[-1]  # from minute 1: imports and caches are warm by then
            rss_growth = (last[1] - first[1]) / 2**20
            print(f"growth from minute {first[0]:.0f} to {last[0]:.0f}: RSS {rss_growth:+.1f} MiB, "
                  f"objects {last[2] - first[2]:+d}")  # fmt: skip
            checks.append(("memory flat (RSS growth < 5 MiB after minute 1)", rss_growth < 5.0))
        # The window's states (lag plus two frames) and at most one surface variable per plane.
        window_bound = round(LAG * 60) + 3 + len(scene_of_rally().planes)
        checks.append((f"window ≤ {window_bound} keys", report["largest_window"] <= window_bound))

    if "accuracy" not in skip:
        scenarios = [s.strip() for s in args.scenarios.split(",")]
        jobs = [(s, seed, args.depth_dropout) for s in scenarios for seed in range(args.seeds)]
        with ProcessPoolExecutor(max_workers=max(1, args.workers)) as pool:
            rows = list(pool.map(accuracy_one, jobs))
        print(f"\nAccuracy: 3D ADE (cm), lag {LAG} s, depth dropout {args.depth_dropout}; rows of each")
        print(
            f"{'scenario':>9s} {'seed':>5s} {'batch':>8s} {'lagged':>8s} {'filtered':>9s} {'lag/batch':>10s}"
            f" {'rows b/l/f':>14s}"
        )
        for scenario, seed, batch, lagged, filtered, *counts in rows:
            print(
                f"{scenario:>9s} {seed:5d} {batch:8.2f} {lagged:8.2f} {filtered:9.2f} {lagged / batch:10.2f}"
                f" {'/'.join(map(str, counts)):>14s}"
            )
        values = np.array([row[2:5] for row in rows])
        totals = np.sum([row[5:] for row in rows], axis=0)
        medians = np.median(values, axis=0)
        means = values.mean(axis=0)
        ratio = medians[1] / medians[0]
        print(f"{'median':>15s} {medians[0]:8.2f} {medians[1]:8.2f} {medians[2]:9.2f} {ratio:10.2f}")
        print(
            f"{'mean':>15s} {means[0]:8.2f} {means[1]:8.2f} {means[2]:9.2f} {means[1] / means[0]:10.2f}"
            f" {'/'.join(map(str, totals)):>14s}"
        )
        checks.append(
            (f"median lagged ADE ≤ {TARGET_ADE_RATIO} × batch", medians[1] <= TARGET_ADE_RATIO * medians[0])
        )

    print("\nTargets")
    for label, ok in checks:
        print(f"  [{'ok' if ok else 'MISS'}] {label}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
