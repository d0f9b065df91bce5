"""How often the batch smoother lands in a wrong basin: medians and failure counts over many seeds.

    python bench/bench_robustness.py [--scenarios 1,2,3,4,5,rally] [--seeds 20] [--fail-cm 30] [--workers 2]
                                     [--dropouts uniform,sensor,pixels]

Medians hide the runs that go wrong, and those are what a user remembers.  For each scenario and each way
of losing depth (the noise model's uniform dropout, the rendered stereo sensor's dropout of small and
blurred balls, and no depth at all: "pixels"), this prints the median 3D ADE, how many runs exceed
``--fail-cm``, and over all runs the median, the mean and the mean log-ADE (one number that moves with both
the typical error and the failures).
"""

from __future__ import annotations

import argparse
import os
from concurrent.futures import ProcessPoolExecutor

import numpy as np

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from fmograph.sim.noise import NoiseParams, detections_from_truth
from fmograph.sim.scenarios import make_scenario
from fmograph.smoother.batch import smooth_batch

DROPOUTS = ("uniform", "sensor", "pixels")
"""How depth is lost: the noise model's uniform dropout, the rendered sensor's, or all of it (pixels only)."""


def noise_params(dropout: str) -> NoiseParams:
    if dropout == "pixels":
        return NoiseParams(depth_missing=1.0)
    return NoiseParams(depth_dropout=dropout)


def run_one(job: tuple[str, int, str]) -> tuple[str, int, str, float]:
    scenario, seed, dropout = job
    shot = make_scenario(scenario, seed)
    detections, _ = detections_from_truth(shot, noise_params(dropout), seed=seed)
    track = smooth_batch(detections, shot.scene)
    errors = np.linalg.norm(track.position - shot.flight.position[track.frame], axis=1)
    return scenario, seed, dropout, 100.0 * float(np.mean(errors)) if errors.size else float("nan")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenarios", default="1,2,3,4,5,rally")
    parser.add_argument("--seeds", type=int, default=20)
    parser.add_argument("--fail-cm", type=float, default=30.0)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--dropouts", default=",".join(DROPOUTS), help=f"any of {', '.join(DROPOUTS)}")
    args = parser.parse_args(argv)
    scenarios = args.scenarios.split(",")
    dropouts = args.dropouts.split(",")
    if not set(dropouts) <= set(DROPOUTS):
        parser.error(f"--dropouts: expected some of {', '.join(DROPOUTS)}")
    jobs = [(s, seed, d) for d in dropouts for s in scenarios for seed in range(args.seeds)]
    with ProcessPoolExecutor(args.workers) as pool:
        results = list(pool.map(run_one, jobs))
    print(
        f"Batch ADE (cm) over {args.seeds} seeds: median, runs above {args.fail_cm:g} cm "
        f"(python bench/bench_robustness.py --seeds {args.seeds})\n"
    )
    columns = " | ".join(scenarios)
    print(f"| depth dropout | {columns} | all: median | all: mean | all: failures | all: mean log-ADE |")
    print("|---" * (len(scenarios) + 5) + "|")
    for dropout in dropouts:
        cells, pooled = [], []
        for scenario in scenarios:
            ade = np.array([r[3] for r in results if r[0] == scenario and r[2] == dropout])
            pooled.extend(ade.tolist())
            cells.append(f"{np.median(ade):.1f} ({int(np.sum(ade > args.fail_cm))})")
        values = np.array(pooled)
        print(
            f"| {dropout} | "
            + " | ".join(cells)
            + f" | {np.median(values):.1f} | {np.mean(values):.2f}"
            + f" | {int(np.sum(values > args.fail_cm))}/{values.size}"
            + f" | {np.mean(np.log(values)):.3f} |"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
