"""Reproduce the shipped learned-detector weights ``data/detector_tracknet.pt`` (CPU, ~25 min).

Renders the training recordings with the simulator — scenarios 1-5 and a 2.5 s rally, each
at 720p and at VGA, with seeds 1, 2 and 5-8, and scenarios 1, 3, 4, 5 at VGA with seed 3
(benchmarks and tests use seeds 0, 4 and 11) — then trains
:func:`fmograph.detect.learned.train_detector` for 40 epochs of 40 steps of 24 crops (128 px)
on two CPU threads, 30 % of the crops centred on the network's own false positives, mined
after epochs 10, 20 and 30; then fits the disc map (:func:`fmograph.detect.learned.fit_disc_head`,
400 steps, the rest of the network frozen).  Both resolutions matter: the network sees 720p frames
downscaled and VGA frames nearly at their own size, and each carries its own blur and codec
artefacts.  Not part of ``make bench``.

    .venv/bin/python bench/train_detector.py [--workdir DIR] [--out data/detector_tracknet.pt]
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from fmograph.detect.learned import DEFAULT_WEIGHTS, add_disc_head, train_detector
from fmograph.sim.render import render_recording
from fmograph.sim.scenarios import make_scenario

SHOTS = ("1", "2", "3", "4", "5", "rally")
TRAINING_SET: list[tuple[str, int, str]] = [
    *((name, seed, size) for size in ("720p", "vga") for seed in (1, 2, 5, 6, 7, 8) for name in SHOTS),
    *((name, 3, "vga") for name in ("1", "3", "4", "5")),
]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workdir", type=Path, help="keep the rendered recordings here (default: temporary)")
    parser.add_argument("--out", type=Path, default=DEFAULT_WEIGHTS)
    parser.add_argument("--minutes", type=float, default=50.0, help="training wall-time limit")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as temporary:
        folder = args.workdir or Path(temporary)
        recordings = []
        for name, seed, resolution in TRAINING_SET:
            target = folder / f"{resolution}_{name}_s{seed}"
            if not (target / "ball_render.csv").exists():
                started = time.perf_counter()
                shot = make_scenario(name, seed, fps=60.0, resolution=resolution,
                                     duration=2.5 if name == "rally" else None)  # fmt: skip
                summary = render_recording(shot, target, seed=100 + seed)
                spent = time.perf_counter() - started
                print(f"rendered {target.name}: {summary.frames} frames in {spent:.0f} s")
            recordings.append(target)
        report = train_detector(
            recordings, args.out, epochs=40, steps_per_epoch=40, batch_size=24, crop=128,
            learning_rate=3e-3, seed=0, threads=args.threads, time_limit=60.0 * args.minutes,
            hard_share=0.3, mining_epochs=(10, 20, 30),
        )  # fmt: skip
        # Second stage: the disc map (the ball's diameter, streak taken out) on the frozen network.
        disc_error = add_disc_head(args.out, recordings, steps=400, seed=0, threads=args.threads)
    loss = f"loss {report.first_loss:.3f} → {report.last_loss:.3f}"
    disc = f"disc |log error| {disc_error:.3f}"
    print(f"{report.steps} steps in {report.seconds:.0f} s, {loss}, {disc} → {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
