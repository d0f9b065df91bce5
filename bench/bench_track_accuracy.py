"""Issue 6's accuracy gap: ``fmograph track`` on rendered frames vs ``smooth`` on the noise model.

    python bench/bench_track_accuracy.py [--seeds 0,1] [--scenarios 1,2,3,4,5] [--detector classical]
                                         [--workers 2] [--out bench/results/bench_track_accuracy.txt]
                                         [--no-flip-average]

Per scenario and seed, at 1280×720: the shot is rendered to an RGB-D recording
(``sim.render.render_recording``) and run through the whole pipeline
(``pipeline.track_recording``: detector → depth sampling → batch smoother); the same shot's
noise-model detections (``sim.noise.detections_from_truth``) are smoothed directly.  Printed:
3D ADE of each (cm), their ratio (issue target ≤ 1.5), the smoother on the rendered detections
with their per-detection depth σ dropped (the options' σ(z) instead), the smoother on the same
noise-model detections with the sensor's depth dropout (``NoiseParams(depth_dropout="sensor")``:
depth lost on small and blurred balls as the renderer loses it), and for each source the
share of true-ball rows that carry a depth, the in-view frames with a true-ball row, and the
median |depth error| of true rows (cm).  A "true-ball row" is one within 6 px of the true
centre's projection (rendered) or labelled true (noise model).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from fmograph.camera import project, surface_depth
from fmograph.metrics import ade
from fmograph.model import Detections
from fmograph.pipeline import make_detector, track_recording
from fmograph.sim.noise import NoiseParams, detections_from_truth
from fmograph.sim.render import render_recording
from fmograph.sim.scenarios import SimulatedShot, make_scenario
from fmograph.smoother import smooth

TRUE_ROW_RADIUS_PX = 6.0
DEFAULT_OUT = Path(__file__).resolve().parent / "results" / "bench_track_accuracy.txt"


@dataclass(frozen=True)
class DetectionStats:
    depth_share: float  # true-ball rows with a depth / true-ball rows
    frame_share: float  # in-view frames with a true-ball row / in-view frames
    depth_error_cm: float  # median |measured − true surface depth| over true rows with depth


@dataclass(frozen=True)
class Row:
    scenario: str
    seed: int
    ade_track_cm: float
    ade_noise_cm: float
    ade_track_prior_sigma_cm: float
    ade_noise_sensor_dropout_cm: float
    ade_track_pixels_cm: float
    rendered: DetectionStats
    noise: DetectionStats
    seconds: float

    @property
    def ratio(self) -> float:
        return self.ade_track_cm / self.ade_noise_cm


def detection_stats(detections: Detections, shot: SimulatedShot, is_true: np.ndarray) -> DetectionStats:
    frames = np.clip(detections.frame, 0, len(shot.flight) - 1)
    true_depth = surface_depth(shot.scene, shot.flight.position)[frames]
    with_depth = is_true & detections.has_depth
    in_view = int(np.sum(shot.in_view))
    found = np.unique(detections.frame[is_true & shot.in_view[frames]]).size
    return DetectionStats(
        depth_share=float(np.sum(with_depth) / max(np.sum(is_true), 1)),
        frame_share=found / max(in_view, 1),
        depth_error_cm=100.0 * float(np.median(np.abs(detections.depth - true_depth)[with_depth]))
        if np.any(with_depth)
        else float("nan"),
    )


def near_truth(detections: Detections, shot: SimulatedShot) -> np.ndarray:
    """Rows within TRUE_ROW_RADIUS_PX of the true centre's projection in their frame."""
    u, v, _ = project(shot.scene, shot.flight.position)
    frames = np.clip(detections.frame, 0, len(shot.flight) - 1)
    return np.hypot(detections.u - u[frames], detections.v - v[frames]) < TRUE_ROW_RADIUS_PX


def run_one(scenario: str, seed: int, detector: str, flip_average: bool = True) -> Row:
    started = time.perf_counter()
    shot = make_scenario(scenario, seed, resolution="720p")
    truth = shot.flight.truth(visible=shot.in_view)
    noise, labels = detections_from_truth(shot, seed=seed)
    ade_noise = ade(smooth(noise, shot.scene), truth)
    sensor_noise, _ = detections_from_truth(shot, NoiseParams(depth_dropout="sensor"), seed=seed)
    ade_sensor = ade(smooth(sensor_noise, shot.scene), truth)
    with tempfile.TemporaryDirectory(prefix="fmograph_bench_track_") as tmp:
        recording = Path(tmp) / "recording"
        render_recording(shot, recording, seed=seed)
        found = make_detector(detector, flip_average=flip_average)  # type: ignore[arg-type]
        result = track_recording(recording, scene=shot.scene, detector=found)
    rendered = result.detections
    without_sigma = replace(rendered, depth_sigma=None)
    no_depth = np.full(len(rendered), np.nan)
    pixels_only = replace(rendered, depth=no_depth, depth_sigma=no_depth)
    return Row(
        scenario=scenario,
        seed=seed,
        ade_track_cm=100.0 * ade(result.track, truth),
        ade_noise_cm=100.0 * ade_noise,
        ade_track_prior_sigma_cm=100.0 * ade(smooth(without_sigma, shot.scene), truth),
        ade_noise_sensor_dropout_cm=100.0 * ade_sensor,
        ade_track_pixels_cm=100.0 * ade(smooth(pixels_only, shot.scene), truth),
        rendered=detection_stats(rendered, shot, near_truth(rendered, shot)),
        noise=detection_stats(noise, shot, np.asarray(labels.is_true)),
        seconds=time.perf_counter() - started,
    )


def format_table(rows: list[Row], detector: str) -> str:
    lines = [
        f"track on rendered 1280x720 frames ({detector} detector, batch) vs smooth on noise-model detections",
        "ADE in cm; ratio = track / smooth (issue 6 target <= 1.5); 'prior sigma' = the rendered detections",
        "smoothed with the options' sigma(z) instead of their own depth_sigma; 'sensor' = smooth on the",
        "noise model with the renderer's small/blurred-ball depth dropout; depth = share of true-ball rows",
        "with a depth; frames = in-view frames with a true-ball row; |dz| = median depth error (cm);",
        "'pixels' = the rendered detections smoothed with every depth removed (range from physics alone)",
        "",
        f"{'scen':>4} {'seed':>4} {'track':>7} {'smooth':>7} {'ratio':>6} {'prior σ':>8} {'sensor':>7} "
        f"{'pixels':>7} | "
        f"{'depth r':>7} {'depth n':>7} {'frm r':>6} {'frm n':>6} {'|dz| r':>6} {'|dz| n':>6} {'s':>5}",
        "-" * 118,
    ]
    for r in rows:
        lines.append(
            f"{r.scenario:>4} {r.seed:>4} {r.ade_track_cm:7.1f} {r.ade_noise_cm:7.1f} {r.ratio:6.2f} "
            f"{r.ade_track_prior_sigma_cm:8.1f} {r.ade_noise_sensor_dropout_cm:7.1f} "
            f"{r.ade_track_pixels_cm:7.1f} | "
            f"{r.rendered.depth_share:7.2f} {r.noise.depth_share:7.2f} "
            f"{r.rendered.frame_share:6.2f} {r.noise.frame_share:6.2f} {r.rendered.depth_error_cm:6.1f} "
            f"{r.noise.depth_error_cm:6.1f} {r.seconds:5.1f}"
        )
    lines.append("-" * 118)
    for scenario in dict.fromkeys(r.scenario for r in rows):
        group = [r for r in rows if r.scenario == scenario]
        track = float(np.median([r.ade_track_cm for r in group]))
        noise = float(np.median([r.ade_noise_cm for r in group]))
        sensor = float(np.median([r.ade_noise_sensor_dropout_cm for r in group]))
        pixels = float(np.median([r.ade_track_pixels_cm for r in group]))
        verdict = "meets" if track <= 1.5 * noise else "misses"
        lines.append(
            f"scenario {scenario}: median track {track:.1f} cm, smooth {noise:.1f} cm, "
            f"ratio {track / noise:.2f} ({verdict} the 1.5x target); with sensor dropout {sensor:.1f} cm; "
            f"rendered, pixels only {pixels:.1f} cm"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", default="0,1", help="comma-separated seeds")
    parser.add_argument("--scenarios", default="1,2,3,4,5")
    parser.add_argument("--detector", default="classical", choices=("classical", "learned"))
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT, help="also write the table here")
    parser.add_argument(
        "--no-flip-average", action="store_true",
        help="learned: one network pass per frame, not averaged with its mirror image",
    )  # fmt: skip
    args = parser.parse_args(argv)
    seeds = [int(seed) for seed in args.seeds.split(",")]
    flip = not args.no_flip_average
    jobs = [(scenario, seed, args.detector, flip) for scenario in args.scenarios.split(",") for seed in seeds]
    started = time.perf_counter()
    with ProcessPoolExecutor(max(args.workers, 1)) as pool:
        rows = list(pool.map(run_one, *zip(*jobs, strict=True)))
    described = args.detector + (", mirror average off" if args.detector == "learned" and not flip else "")
    table = format_table(rows, described) + f"\n\ntotal {time.perf_counter() - started:.0f} s"
    print(table)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(table + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
