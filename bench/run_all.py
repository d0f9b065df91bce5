"""Run every benchmark in bench/ once and collect their tables (``make bench``).

    python bench/run_all.py [--quick] [--out bench/results]

Each benchmark prints its own table (medians and ratios measured in one run); this script runs
them one after another in fresh processes, tees each output to ``OUT/<name>.txt`` and prints a
one-line status per benchmark.  ``--quick`` passes smaller seed counts for a smoke run.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent

BENCHES: list[tuple[str, list[str], list[str]]] = [
    # (script, full arguments, quick arguments)
    ("bench_sim.py", ["--runs", "7"], ["--runs", "2"]),
    ("bench_factors.py", [], ["--repeats", "3"]),
    ("bench_rk4_accuracy.py", [], []),
    ("bench_render.py", ["--repeats", "3"], ["--repeats", "1"]),
    ("bench_batch.py", ["--seeds", "10"], ["--seeds", "2", "--scenarios", "1,rally"]),
    ("bench_robustness.py", [], ["--seeds", "2", "--scenarios", "1,rally"]),
    ("bench_speed.py", [], ["--minutes", "0.5"]),
    ("bench_online.py", [], ["--seeds", "1", "--minutes", "1", "--latency-seconds", "10"]),
    ("bench_detect.py", [], []),
    ("bench_track.py", [], ["--repeats", "1", "--scenarios", "rally"]),
    ("bench_track_accuracy.py", [], ["--seeds", "0", "--scenarios", "1"]),
    ("bench_dask.py", [], []),
    ("bench_mcf4ball.py", [], ["--cameras", "2"]),
    ("bench_real.py", [], ["--datasets", "tt3d_table_tennis_3d", "--fps", "60", "--depth", "pixels"]),
    (
        "compare.py",
        ["--out", "bench/results"],
        ["--seeds", "1", "--no-mot", "--no-plots", "--out", "bench/results"],
    ),
]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--out", type=Path, default=HERE / "results")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    failures = 0
    for script, full, quick in BENCHES:
        path = HERE / script
        if not path.exists():
            print(f"{script:24s} missing", flush=True)
            failures += 1
            continue
        start = time.perf_counter()
        result = subprocess.run(
            [sys.executable, str(path), *(quick if args.quick else full)],
            capture_output=True,
            text=True,
            check=False,
        )
        seconds = time.perf_counter() - start
        (args.out / f"{path.stem}.txt").write_text(result.stdout + result.stderr, encoding="utf-8")
        status = "ok" if result.returncode == 0 else f"exit {result.returncode}"
        failures += result.returncode != 0
        print(f"{script:24s} {status:8s} {seconds:7.1f} s → {args.out / (path.stem + '.txt')}", flush=True)
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())
