"""``make demo``: the main job on built-in sample data, end to end, with an accuracy table.

    python -m fmograph.demo [--out out/demo] [--no-render]

1. Smooths the shipped sample (``data/sample``: a simulated 4 s rally's detections with clutter,
   missing and bled depths) with the batch factor graph and with the paper's reference tracker,
   writes the tracks, the annotated detections and a plot, and prints the ADE table.
2. Unless ``--no-render``: simulates and renders a short RGB-D recording, runs the whole
   ``fmograph track`` pipeline on it (detector → depth → smoother) and evaluates it too.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from fmograph.io.detections import read_detections, write_annotated
from fmograph.io.scene import read_scene
from fmograph.io.track import write_track
from fmograph.io.truth import read_truth
from fmograph.metrics import evaluate
from fmograph.smoother import smooth
from fmograph.smoother.parallel import default_workers

SAMPLE = Path(__file__).resolve().parent.parent / "data" / "sample"


def _row(name: str, metrics: dict[str, float], seconds: float) -> str:
    return (
        f"| {name} | {100 * metrics['ade_m']:.1f} | {metrics['ade_px']:.2f} | {100 * metrics['p95_m']:.1f} | "
        f"{metrics['amd_calibrated']:.2f} | {metrics['coverage']:.3f} | {seconds:.2f} |"
    )


def run_sample(out: Path, sample: Path = SAMPLE) -> list[str]:
    """Smooth the shipped sample with batch and reference; return the table rows."""
    scene = read_scene(sample / "scene.json")
    detections = read_detections(sample / "detections.csv", fps=scene.camera.fps)
    truth = read_truth(sample / "truth.csv")
    rows = []
    for mode in ("batch", "reference"):
        # The batch as the CLI runs it: its trial solves on the CPUs (the same track on one).
        start = time.perf_counter()
        track = smooth(detections, scene, mode=mode, forecast=0.3, workers=default_workers())
        seconds = time.perf_counter() - start
        write_track(out / f"track_{mode}.csv", track, scene)
        if track.verdicts is not None:
            write_annotated(out / f"detections_annotated_{mode}.csv", detections, track.verdicts)
        rows.append(_row(f"sample, {mode}", evaluate(track, truth, scene), seconds))
        if mode == "batch":
            _plot(track, truth, scene, out / "track_batch.png")
    return rows


def _plot(track, truth, scene, path: Path) -> None:
    try:
        from fmograph.viz import plot_track
    except ImportError:  # the plotting module is optional for the demo's numbers
        return
    plot_track(track, truth=truth, scene=scene, out=path)


def run_rendered(out: Path) -> list[str]:
    """Simulate + render a short rally, run the full RGB-D pipeline, evaluate."""
    try:
        from fmograph.pipeline import track_recording
    except ImportError:
        return ["| rendered rally, track | (the RGB-D pipeline is not installed) | | | | | |"]
    from fmograph.sim.noise import detections_from_truth
    from fmograph.sim.recording import write_simulation
    from fmograph.sim.render import render_recording
    from fmograph.sim.scenarios import make_scenario

    recording = out / "recording"
    shot = make_scenario("rally", 1, duration=2.0)
    detections, labels = detections_from_truth(shot, seed=1)
    render_recording(shot, recording, seed=1)
    write_simulation(shot, recording, detections, labels)
    truth = read_truth(recording / "truth.csv")
    start = time.perf_counter()
    result = track_recording(recording, out=out / "track_rendered.csv", workers=default_workers())
    seconds = time.perf_counter() - start
    scene = read_scene(recording / "scene.json")
    return [_row("rendered rally, track (classical + batch)", evaluate(result.track, truth, scene), seconds)]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m fmograph.demo", description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="out/demo", type=Path)
    parser.add_argument("--no-render", action="store_true", help="skip the rendered RGB-D recording")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    rows = run_sample(args.out)
    if not args.no_render:
        rows.extend(run_rendered(args.out))
    table = "\n".join(
        [
            "| data, mode | ADE cm | ADE px | p95 cm | AMD calibrated | coverage | seconds |",
            "|---|---|---|---|---|---|---|",
            *rows,
        ]
    )
    print(table)
    (args.out / "table.md").write_text(table + "\n", encoding="utf-8")
    print(f"\nwrote tracks, annotated detections, plots and table.md to {args.out}/", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
