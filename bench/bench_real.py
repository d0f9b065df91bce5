"""Real ball flights, however the camera loses depth: the batch smoother's 3D error per data set.

    python bench/bench_real.py [--datasets tt3d_table_tennis_3d,spindoe_table_tennis_3d_spin]
                               [--real-root ../shared/data/real] [--fps 60,30]
                               [--depth uniform,sensor,pixels] [--modes batch] [--workers 2]

The measured table-tennis flights of ``../shared/data/real`` (research data, not copied here; a data set
whose folder is absent is listed as skipped) are filmed by :mod:`fmograph.real`'s virtual camera behind
the table at each ``--fps``, with the noise model's detections and depth lost as ``--depth`` says: the
uniform dropout, the stereo sensor's (none for a small or blurred ball), or all of it ("pixels": an RGB
camera).  Per data set, rate, depth and mode (``batch``, or the online smoother's ``lagged`` /
``filtered`` output) it prints the mean, median, p90 and largest per-flight 3D ADE (cm) and how many
flights are above ``--fail-cm``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np

from fmograph.metrics import ade
from fmograph.real import RealRecording, load_real
from fmograph.sim.noise import NoiseParams
from fmograph.smoother.batch import smooth_batch
from fmograph.smoother.online import smooth_online

DEFAULT_ROOT = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "real"
DATASETS = ("tt3d_table_tennis_3d", "spindoe_table_tennis_3d_spin")
DEPTHS = ("uniform", "sensor", "pixels")
MODES = ("batch", "lagged", "filtered")
LAG = 0.5


def noise_params(depth: str) -> NoiseParams:
    return NoiseParams(depth_missing=1.0) if depth == "pixels" else NoiseParams(depth_dropout=depth)


def flight_ade(job: tuple[RealRecording, str]) -> float:
    recording, mode = job
    if mode == "batch":
        track = smooth_batch(recording.detections, recording.scene)
    else:
        track = smooth_online(recording.detections, recording.scene, lag=LAG, online_output=mode)
    return 100.0 * ade(track, recording.truth) if len(track) else float("nan")


def _summary(errors: np.ndarray, fail_cm: float) -> tuple[str, ...]:
    """Mean, median, p90, max and the count above ``fail_cm`` (a flight without a track counts too)."""
    failures = int(np.sum(errors > fail_cm)) + int(np.sum(np.isnan(errors)))
    return (
        f"{np.nanmean(errors):.2f}", f"{np.nanmedian(errors):.2f}", f"{np.nanpercentile(errors, 90):.2f}",
        f"{np.nanmax(errors):.1f}", str(failures),
    )  # fmt: skip


def _split(text: str, allowed: tuple[str, ...] | None = None) -> list[str]:
    items = [item.strip() for item in text.split(",") if item.strip()]
    bad = [item for item in items if allowed is not None and item not in allowed]
    if bad:
        raise SystemExit(f"bench_real.py: unknown {', '.join(bad)} (choose from {', '.join(allowed or ())})")
    return items


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--datasets", default=",".join(DATASETS))
    parser.add_argument("--real-root", type=Path, default=DEFAULT_ROOT)
    parser.add_argument("--fps", default="60,30")
    parser.add_argument("--depth", default=",".join(DEPTHS))
    parser.add_argument("--modes", default="batch")
    parser.add_argument("--fail-cm", type=float, default=10.0)
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args(argv)
    depths, modes = _split(args.depth, DEPTHS), _split(args.modes, MODES)
    rates = [float(rate) for rate in _split(args.fps)]
    command = "python bench/bench_real.py " + " ".join(argv if argv is not None else sys.argv[1:])
    print(f"Per-flight 3D ADE (cm) on real flights ({command.strip()})\n")
    columns = ("data set", "fps", "depth", "mode", "flights", "mean", "median", "p90", "max")
    columns += (f"> {args.fail_cm:g} cm", "s")
    print("| " + " | ".join(columns) + " |")
    print("|" + "---|" * len(columns))
    with ProcessPoolExecutor(args.workers) as pool:
        for dataset in _split(args.datasets):
            folder = args.real_root / dataset
            if not folder.is_dir():
                print(f"| {dataset} | skipped: {folder} not found |")
                continue
            for rate in rates:
                for depth in depths:
                    recordings = load_real(folder, camera_fps=rate, params=noise_params(depth)).recordings
                    for mode in modes:
                        started = time.perf_counter()
                        jobs = [(recording, mode) for recording in recordings]
                        errors = np.array(list(pool.map(flight_ade, jobs, chunksize=4)))
                        row = (dataset, f"{rate:g}", depth, mode, str(errors.size))
                        row += (*_summary(errors, args.fail_cm), f"{time.perf_counter() - started:.0f}")
                        print("| " + " | ".join(row) + " |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
