"""Issue 4's accuracy benchmark: batch smoother vs reference, CA-RTS and an oracle, per scenario.

    python bench/bench_batch.py [--seeds 10] [--scenarios 1,2,3,4,5,rally] [--workers 2] [--out FILE]
                                [--depth-dropout uniform|sensor] [--fps 60]

Prints, per scenario and tracker, medians over seeds of: 3D ADE (cm), p95 error (cm), AMD (paper and
calibrated), coverage, outlier precision / recall, and forecast error at 0.1, 0.2 and 0.5 s (detections
cut at random frames, forecast, compared with truth).  Then the target checks.
"""

from __future__ import annotations

import argparse
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass

import numpy as np

from fmograph.baselines.kalman import kalman_track
from fmograph.camera import surface_depth
from fmograph.metrics import amd_calibrated, amd_paper, coverage, position_errors
from fmograph.model import Detections, Track, Truth
from fmograph.reference import track_reference
from fmograph.sim.noise import DetectionLabels, NoiseParams, detections_from_truth
from fmograph.sim.noise import depth_sigma as noise_depth_sigma
from fmograph.sim.scenarios import SimulatedShot, make_scenario
from fmograph.smoother.batch import Oracle, smooth_batch

HORIZONS = (0.1, 0.2, 0.5)
TRACKERS = ("batch", "reference", "ca_rts", "oracle")
CUTS_PER_RUN = 3


def shot_truth(shot: SimulatedShot) -> Truth:
    """The flight as truth, visible wherever the ball is in the camera's view."""
    return shot.flight.truth(visible=shot.in_view)


def oracle_for(shot: SimulatedShot, labels: DetectionLabels) -> Oracle:
    events = tuple((float(e.t), str(e.plane)) for e in shot.flight.events)
    return Oracle(inliers=labels.is_true, depth_inliers=~labels.depth_outlier, events=events)


def run_tracker(
    name: str, detections: Detections, shot: SimulatedShot, labels: DetectionLabels, forecast: float = 0.0
) -> Track:
    scene = shot.scene
    if name == "batch":
        return smooth_batch(detections, scene, forecast=forecast)
    if name == "reference":
        return track_reference(detections, scene, forecast=forecast)
    if name == "ca_rts":
        return kalman_track(detections, scene, model="ca", smoother=True)
    if name == "oracle":
        keep = np.asarray(labels.is_true)
        return (
            smooth_batch(detections, scene, forecast=forecast, oracle=oracle_for(shot, labels))
            if keep.any()
            else None
        )
    raise ValueError(name)


def outlier_scores(
    track: Track, detections: Detections, labels: DetectionLabels, shot: SimulatedShot
) -> tuple[float, float]:
    """Precision and recall of rejecting outliers, rows and depths pooled.

    Outliers are what the noise model labels so: every false-positive row, and every depth that
    bled to the surface behind the ball — unless that depth lies within 3 σ_z of the true one
    (the ball is about to touch that surface: no estimator can tell it from a good depth).  The
    heavy-tailed pixel noise of true rows is the detector's normal noise, not an outlier.
    """
    v = track.verdicts
    if v is None:
        return float("nan"), float("nan")
    params = NoiseParams()
    is_true = np.asarray(labels.is_true)
    truth_outlier = ~is_true
    predicted = ~v.accepted
    truth_position = shot.flight.position[np.clip(detections.frame, 0, len(shot.flight) - 1)]
    with_depth = is_true & np.asarray(detections.has_depth)
    true_depth = surface_depth(shot.scene, truth_position)
    depth_error = np.abs(np.asarray(detections.depth) - true_depth)
    detectable = depth_error > 3.0 * noise_depth_sigma(params, true_depth)
    truth_depth = (np.asarray(labels.depth_outlier) & detectable)[with_depth]
    predicted_depth = (~v.depth_accepted)[with_depth]
    tp = np.sum(truth_outlier & predicted) + np.sum(truth_depth & predicted_depth)
    n_pred = np.sum(predicted) + np.sum(predicted_depth)
    n_true = np.sum(truth_outlier) + np.sum(truth_depth)
    return (tp / n_pred if n_pred else 1.0), (tp / n_true if n_true else 1.0)


def forecast_errors(
    name: str,
    detections: Detections,
    shot: SimulatedShot,
    labels: DetectionLabels,
    truth: Truth,
    rng: np.random.Generator,
) -> np.ndarray:
    """(cuts, horizons) forecast errors in metres; NaN where a forecast row is missing."""
    fps = shot.scene.camera.fps
    frames = np.unique(detections.frame[np.asarray(labels.is_true)])
    out = np.full((CUTS_PER_RUN, len(HORIZONS)), np.nan)
    if frames.size < 20:
        return out
    cuts = (
        rng.choice(frames[10 : -int(0.5 * fps) or None], size=CUTS_PER_RUN, replace=True)
        if frames.size > 10 + 0.5 * fps
        else []
    )
    for i, cut in enumerate(cuts):
        keep = detections.frame <= cut
        sub = detections.subset(keep)
        sub_labels = DetectionLabels(
            is_true=labels.is_true[keep], depth_outlier=labels.depth_outlier[keep], source=labels.source[keep]
        )
        track = run_tracker(name, sub, shot, sub_labels, forecast=max(HORIZONS) + 1e-6)
        if track is None or len(track) == 0:
            continue
        rows = np.flatnonzero(track.status == "forecast")
        if rows.size == 0:
            continue
        last_track = track.track_id[rows[-1]]
        rows = rows[track.track_id[rows] == last_track]
        t_last = track.t[rows[0]] - 1.0 / fps
        for j, horizon in enumerate(HORIZONS):
            k = rows[np.argmin(np.abs(track.t[rows] - (t_last + horizon)))]
            frame = int(track.frame[k])
            if frame < len(truth):
                out[i, j] = np.linalg.norm(track.position[k] - truth.position[frame])
    return out


@dataclass
class RunResult:
    scenario: str
    seed: int
    tracker: str
    ade_cm: float
    p95_cm: float
    amd_paper: float
    amd_calibrated: float
    coverage: float
    precision: float
    recall: float
    forecast_cm: np.ndarray
    seconds_per_frame: float


def run_one(job: tuple[str, int, str, float]) -> list[RunResult]:
    scenario, seed, depth_dropout, fps = job
    shot = make_scenario(scenario, seed, fps=fps)
    detections, labels = detections_from_truth(shot, NoiseParams(depth_dropout=depth_dropout), seed=seed)
    truth = shot_truth(shot)
    results = []
    for name in TRACKERS:
        start = time.perf_counter()
        track = run_tracker(name, detections, shot, labels)
        elapsed = time.perf_counter() - start
        if track is None or len(track) == 0:
            continue
        errors = position_errors(track, truth)
        precision, recall = (
            outlier_scores(track, detections, labels, shot) if name != "oracle" else (1.0, 1.0)
        )
        rng = np.random.default_rng([seed, 7])
        fc = (
            forecast_errors(name, detections, shot, labels, truth, rng)
            if name != "ca_rts"
            else np.full((CUTS_PER_RUN, len(HORIZONS)), np.nan)
        )
        results.append(
            RunResult(
                scenario,
                seed,
                name,
                ade_cm=100 * float(np.mean(errors)),
                p95_cm=100 * float(np.percentile(errors, 95)),
                amd_paper=amd_paper(track, truth),
                amd_calibrated=amd_calibrated(track, truth),
                coverage=coverage(track, truth, visible_only=True),
                precision=precision,
                recall=recall,
                forecast_cm=100 * np.nanmean(fc, axis=0)
                if np.isfinite(fc).any()
                else np.full(len(HORIZONS), np.nan),
                seconds_per_frame=elapsed / max(len(track), 1),
            )
        )
    return results


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--scenarios", default="1,2,3,4,5,rally")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", help="also write the Markdown table here")
    parser.add_argument(
        "--depth-dropout",
        choices=("uniform", "sensor"),
        default="uniform",
        help="how true detections lose their depth: uniformly (default) or as the rendered stereo "
        "sensor loses a small, blurred ball (far and fast balls mostly have none)",
    )
    parser.add_argument(
        "--fps",
        type=float,
        default=60.0,
        help="the simulated camera's frame rate (a ZED 2i films 720p at 60, 1080p at 30); the "
        "exposure stays half a frame period, so a slower camera also blurs a fast ball more",
    )
    args = parser.parse_args(argv)
    scenarios = args.scenarios.split(",")
    jobs = [(s, seed, args.depth_dropout, args.fps) for s in scenarios for seed in range(args.seeds)]
    with ProcessPoolExecutor(args.workers) as pool:
        results = [r for rs in pool.map(run_one, jobs) for r in rs]

    header = (
        "| scenario | tracker | ADE cm | p95 cm | AMD paper | AMD cal. | coverage | outlier P | outlier R | "
        + " | ".join(f"fc {h:.1f}s cm" for h in HORIZONS)
        + " |"
    )
    lines = [header, "|" + "---|" * (header.count("|") - 1)]
    medians: dict[tuple[str, str], dict[str, float]] = {}
    for scenario in scenarios:
        for name in TRACKERS:
            rows = [r for r in results if r.scenario == scenario and r.tracker == name]
            if not rows:
                continue

            def med(attr: str, rows: list[RunResult] = rows) -> float:
                return float(np.nanmedian([getattr(r, attr) for r in rows]))

            forecasts = np.array([r.forecast_cm for r in rows])
            # ca_rts makes no forecasts: its columns stay NaN (without numpy's all-NaN warning).
            fc = (
                np.nanmedian(forecasts, axis=0)
                if np.isfinite(forecasts).any()
                else np.full(forecasts.shape[1], np.nan)
            )
            m = {
                k: med(k)
                for k in (
                    "ade_cm",
                    "p95_cm",
                    "amd_paper",
                    "amd_calibrated",
                    "coverage",
                    "precision",
                    "recall",
                )
            }
            m.update({f"fc{h}": v for h, v in zip(HORIZONS, fc, strict=True)})
            medians[(scenario, name)] = m
            lines.append(
                f"| {scenario} | {name} | {m['ade_cm']:.1f} | {m['p95_cm']:.1f} | {m['amd_paper']:.2f} | "
                f"{m['amd_calibrated']:.2f} | {m['coverage']:.3f} | {m['precision']:.3f} | "
                f"{m['recall']:.3f} | " + " | ".join(f"{v:.1f}" for v in fc) + " |"
            )
    table = "\n".join(lines)
    print(
        f"Medians over {args.seeds} seeds per scenario (python bench/bench_batch.py --seeds {args.seeds}"
        + (f" --depth-dropout {args.depth_dropout}" if args.depth_dropout != "uniform" else "")
        + (f" --fps {args.fps:g}" if args.fps != 60.0 else "")
        + ")\n"
    )
    print(table)
    checks = [
        "",
        "| scenario | batch/reference ADE (≤0.4) | batch/oracle ADE (≤1.25) | outlier P,R (≥0.95) | "
        "forecast batch/ref (≤0.5 each) | AMD cal. (1.3–2.0) |",
        "|---|---|---|---|---|---|",
    ]
    for scenario in scenarios:
        b, r, o = (medians.get((scenario, n)) for n in ("batch", "reference", "oracle"))
        if not (b and r and o):
            continue
        ratios = [b[f"fc{h}"] / r[f"fc{h}"] for h in HORIZONS]
        checks.append(
            f"| {scenario} | {b['ade_cm'] / r['ade_cm']:.2f} | {b['ade_cm'] / o['ade_cm']:.2f} | "
            f"{b['precision']:.3f}, {b['recall']:.3f} | "
            + ", ".join(f"{x:.2f}" for x in ratios)
            + f" | {b['amd_calibrated']:.2f} |"
        )
    print("\n".join(checks))
    if args.out:
        with open(args.out, "w", encoding="utf-8") as handle:
            handle.write(table + "\n" + "\n".join(checks) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
