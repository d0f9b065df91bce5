"""Ball detectors on rendered scenarios: precision, recall, F1, AP@0.5, AP@0.5:0.95, CPU frames/s.

Like the paper's Tables 1 and 2 (detector accuracy and speed at 640×384 and 1248×704), for
the classical detector and the learned one (when ``data/detector_tracknet.pt`` exists).  Each
scenario's shot (seed ``--seed``; the shipped weights were trained on seeds 1-3 and 5-8) is rendered
with the 720p ZED camera's field of view at each image size, written as a recording (mp4 +
depth PNGs + YOLO labels) and read back, so frames carry the video codec's artefacts.

* P, R, F1: detections with conf ≥ ``--conf`` whose centre lies within ``3 px × width/640``
  of a label box centre (one-to-one per frame).
* AP@0.5, AP@0.5:0.95: box AP over all rows, COCO-style greedy IoU matching against the
  label boxes (the ball's visible streak).
* frames/s: ``detect`` wall time over the decoded frames in memory (decoding excluded), on
  ``--threads`` CPU threads.

    .venv/bin/python bench/bench_detect.py [--scenarios 1,2,3,4,5] [--sizes 640x384,1248x704]
                                           [--seed 0] [--detectors classical,learned] [--no-one-ball]
                                           [--no-flip-average]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import torch

from fmograph.detect.classical import ClassicalDetector
from fmograph.detect.labels import BoxLabels, read_box_labels
from fmograph.detect.learned import DEFAULT_WEIGHTS, LearnedDetector, LearnedOptions, load_weights
from fmograph.io.recording import read_recording
from fmograph.metrics import COCO_IOU_THRESHOLDS, ap_at_iou, precision_recall_f1
from fmograph.model import Camera, Detections
from fmograph.sim.court import zed_camera
from fmograph.sim.render import render_recording
from fmograph.sim.scenarios import make_scenario

DEFAULT_SIZES = "640x384,1248x704"


def camera_at(width: int, height: int, fps: float) -> Camera:
    """The 720p ZED camera's horizontal field of view at another image size."""
    base = zed_camera("720p", fps)
    focal = base.fx * width / base.width
    return Camera(width, height, focal, focal, width / 2, height / 2, fps=fps)


def render(folder: Path, scenario: str, seed: int, width: int, height: int) -> Path:
    target = folder / f"{width}x{height}" / f"scenario_{scenario}"
    if not (target / "ball_render.csv").exists():
        shot = make_scenario(scenario, seed, fps=60.0, resolution="720p")
        scene = replace(shot.scene, camera=camera_at(width, height, shot.scene.camera.fps))
        render_recording(replace(shot, scene=scene), target, seed=seed)
    return target


def evaluate(detections: Detections, labels: BoxLabels, conf: float, radius: float) -> dict[str, float]:
    confident = detections.subset(detections.conf >= conf)
    counts = precision_recall_f1(
        confident.frame, np.column_stack([confident.u, confident.v]), labels.frame,
        np.column_stack([labels.u, labels.v]), radius,
    )  # fmt: skip
    boxes = np.column_stack([detections.u, detections.v, detections.w, detections.h])
    counts["ap50"] = ap_at_iou(detections.frame, boxes, detections.conf, labels.frame, labels.boxes, 0.5)
    counts["ap"] = ap_at_iou(
        detections.frame, boxes, detections.conf, labels.frame, labels.boxes, COCO_IOU_THRESHOLDS
    )
    return counts


def concatenate(parts: list[tuple[Detections, BoxLabels]]) -> tuple[Detections, BoxLabels]:
    """All scenarios as one sequence (frame numbers offset so they never collide)."""
    offset, detections, labels = 0, [], []
    for found, truth in parts:
        detections.append(replace(found, frame=found.frame + offset))
        labels.append(replace(truth, frame=truth.frame + offset))
        offset += truth.frames_read
    joined = Detections(
        *(
            np.concatenate([getattr(d, name) for d in detections])
            for name in ("frame", "t", "u", "v", "w", "h", "conf", "depth")
        )
    )
    truth = BoxLabels(
        *(np.concatenate([getattr(t, name) for t in labels]) for name in ("frame", "u", "v", "w", "h")),
        frames_read=offset,
    )
    return joined, truth


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenarios", default="1,2,3,4,5")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--sizes", default=DEFAULT_SIZES, help="comma-separated WIDTHxHEIGHT")
    parser.add_argument("--detectors", default="classical,learned")
    parser.add_argument("--weights", default=str(DEFAULT_WEIGHTS))
    parser.add_argument("--conf", type=float, default=0.3, help="confidence threshold for P, R, F1")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument(
        "--no-one-ball", action="store_true",
        help="learned: report each peak's own heat, not its one-ball posterior (LearnedOptions.one_ball)",
    )  # fmt: skip
    parser.add_argument(
        "--no-flip-average", action="store_true",
        help="learned: the network's maps of each frame alone, not averaged with its mirror image",
    )  # fmt: skip
    parser.add_argument("--workdir", type=Path, help="keep the rendered recordings here (default: temporary)")
    args = parser.parse_args(argv)
    cv2.setNumThreads(args.threads)
    torch.set_num_threads(args.threads)
    scenarios = [name.strip() for name in args.scenarios.split(",") if name.strip()]
    sizes = [tuple(int(value) for value in size.lower().split("x")) for size in args.sizes.split(",")]
    detectors: dict[str, object] = {}
    for name in (name.strip() for name in args.detectors.split(",")):
        if name == "classical":
            detectors[name] = ClassicalDetector()
        elif name == "learned":
            if not Path(args.weights).is_file():
                print(f"learned: skipped, no weights at {args.weights}")
                continue
            model, notes = load_weights(args.weights)
            options = LearnedOptions(
                weights=args.weights, one_ball=not args.no_one_ball, flip_average=not args.no_flip_average
            )
            detectors[name] = LearnedDetector(options, model=model)
            trained = f"{notes.get('steps', '?')} steps, {notes.get('seconds', 0):.0f} s training"
            off = ", one-ball posterior off" if args.no_one_ball else ""
            off += ", mirror average off" if args.no_flip_average else ""
            print(f"learned: {args.weights} ({trained}){off}")
        else:
            parser.error(f"unknown detector {name!r}")
    with tempfile.TemporaryDirectory() as temporary:
        folder = args.workdir or Path(temporary)
        for width, height in sizes:
            radius = 3.0 * width / 640.0
            print(
                f"\n{width}×{height}: scenarios {','.join(scenarios)} (seed {args.seed}), P/R/F1 at conf ≥ "
                f"{args.conf:g} within {radius:.1f} px, {args.threads} CPU threads"
            )
            header = (
                f"{'detector':<10} {'scenario':>8} {'P':>6} {'R':>6} {'F1':>6} {'AP50':>6} "
                f"{'AP50:95':>7} {'frames/s':>8}"
            )
            print(header)
            print("-" * len(header))
            results: dict[str, list[tuple[Detections, BoxLabels]]] = {name: [] for name in detectors}
            seconds: dict[str, float] = dict.fromkeys(detectors, 0.0)
            total_frames = 0
            for scenario in scenarios:
                path = render(folder, scenario, args.seed, width, height)
                recording = read_recording(path)
                frames = list(recording.frames())
                total_frames += len(frames)
                labels = read_box_labels(path, len(frames), width, height)
                for name, detector in detectors.items():
                    started = time.perf_counter()
                    found = detector.detect(frames, scene=recording.scene)  # type: ignore[attr-defined]
                    elapsed = time.perf_counter() - started
                    seconds[name] += elapsed
                    results[name].append((found, labels))
                    row = evaluate(found, labels, args.conf, radius)
                    rate = len(frames) / elapsed
                    print(
                        f"{name:<10} {scenario:>8} {row['precision']:>6.3f} {row['recall']:>6.3f} "
                        f"{row['f1']:>6.3f} {row['ap50']:>6.3f} {row['ap']:>7.3f} {rate:>8.1f}"
                    )
            for name in detectors:
                row = evaluate(*concatenate(results[name]), args.conf, radius)
                print(
                    f"{name:<10} {'all':>8} {row['precision']:>6.3f} {row['recall']:>6.3f} {row['f1']:>6.3f} "
                    f"{row['ap50']:>6.3f} {row['ap']:>7.3f} {total_frames / seconds[name]:>8.1f}"
                )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
