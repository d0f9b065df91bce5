"""Real detections without depth: mcf4ball's six 120 Hz tennis cameras, each smoothed on its own.

    python bench/bench_mcf4ball.py [--folder ../shared/data/real/mcf4ball_tennis_multicam_2d]
                                   [--cameras 0,1,2,3,4,5] [--gap 0.2] [--workers 2]

The recording (:mod:`fmograph.real2d`; research data beside the repository, never copied into
it) has a YOLO detector's output with its false positives and no 3D truth, so each camera is
scored in its own pixels.  Per camera and mode (batch, online lagged 0.5 s):

* the whole recording: tracks, rows, detections accepted and rejected by reason
  (``not_ballistic``: inside a stretch where the track hovers, :mod:`smoother.plausibility`);
* held out: every second a ``--gap`` s window of detections is removed (two runs, the windows
  at phase 0 and 0.5 s), the rest smoothed, and each held-out detection compared with the row
  the track filled at its frame, projected into the image through the lens distortion: median
  and p90 pixel error, the share within 10 px, and the held-out detections without a filled row;
* range, coarsely: each observed row of the whole recording's track against the point the other
  five cameras triangulate for its detection (:func:`fmograph.real2d.triangulate_others`; their
  rays meet within 0.03–0.7 m, against the metres a depthless track can be off along its ray):
  the rows with such a reference, their median relative range error |r − r_ref| / r_ref from
  this camera's centre and the median of |r − r_ref| in the row's σ along its ray (≈ 0.67 for
  an honest covariance, more here: the reference's own ≈ 0.5 m adds to it); and how many
  ``not_ballistic`` detections the others see as well (the ball's, then, not a still false
  positive).
"""

from __future__ import annotations

import argparse
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from fmograph.api import smooth
from fmograph.camera import image_pixels
from fmograph.model import Detections, Scene, Track
from fmograph.real2d import load_multicam_2d, triangulate_others

DEFAULT_FOLDER = Path(__file__).resolve().parents[1].parent / "shared/data/real/mcf4ball_tennis_multicam_2d"
MODES = ("batch", "online")
PHASES = (0.0, 0.5)
NEAR_PX = 10.0


def held_out_errors(track: Track, scene: Scene, held: Detections) -> tuple[np.ndarray, int]:
    """Pixel error of each held-out detection against the filled row of its frame; and how many
    had no filled row."""
    filled = track.status == "filled"
    row_of_frame = dict(zip(track.frame[filled].tolist(), np.flatnonzero(filled).tolist(), strict=True))
    rows = [row_of_frame.get(int(f), -1) for f in held.frame]
    found = np.array([r >= 0 for r in rows], dtype=bool)
    if not found.any():
        return np.zeros(0), len(rows)
    u, v, _ = image_pixels(scene, track.position[[r for r in rows if r >= 0]])
    points = np.stack([u, v], axis=1)
    seen = np.stack([held.u[found], held.v[found]], axis=1)
    return np.linalg.norm(points - seen, axis=1), int(np.sum(~found))


def range_errors(
    track: Track, scene: Scene, detections: Detections, reference: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Relative range error from the camera of each observed row whose detection (the accepted
    one of its frame) has a triangulated reference, and that error in the row's own σ along its
    ray (how honest the covariance is about the range)."""
    accepted = np.flatnonzero(track.verdicts.accepted)
    observed = np.flatnonzero(track.status == "observed")
    row_of_frame = dict(zip(track.frame[observed].tolist(), observed.tolist(), strict=True))
    pairs = [(row_of_frame[f], i) for i, f in zip(accepted, detections.frame[accepted].tolist(), strict=True)
             if f in row_of_frame and np.isfinite(reference[i, 0])]  # fmt: skip
    if not pairs:
        return np.zeros(0), np.zeros(0)
    rows, index = (np.array(column) for column in zip(*pairs, strict=True))
    truth = np.linalg.norm(reference[index] - scene.translation, axis=1)
    offset = track.position[rows] - scene.translation
    estimate = np.linalg.norm(offset, axis=1)
    ray = offset / estimate[:, None]
    sigma = np.sqrt(np.einsum("ni,nij,nj->n", ray, track.covariance[rows, :3, :3], ray))
    return np.abs(estimate - truth) / truth, np.abs(estimate - truth) / sigma


def run_camera(job: tuple[str, int, str, float, np.ndarray]) -> dict[str, object]:
    folder, camera_id, mode, gap, reference = job
    (recording,) = load_multicam_2d(folder, (camera_id,))
    scene, detections = recording.scene, recording.detections
    start = time.perf_counter()
    whole = smooth(detections, scene, mode=mode)
    seconds = time.perf_counter() - start
    counts = whole.verdicts.counts() if whole.verdicts is not None else {}
    ranged, range_sigmas = range_errors(whole, scene, detections, reference)
    hovering_seen = int(np.sum((whole.verdicts.reason == "not_ballistic") & np.isfinite(reference[:, 0])))
    errors, unfilled, held_total = [], 0, 0
    for phase in PHASES:
        hidden = ((np.asarray(detections.t) - phase) % 1.0) < gap
        kept = detections.subset(np.flatnonzero(~hidden))
        held = detections.subset(np.flatnonzero(hidden))
        track = smooth(kept, scene, mode=mode)
        error, missing = held_out_errors(track, scene, held)
        errors.append(error)
        unfilled += missing
        held_total += len(held)
    error = np.concatenate(errors)
    return {
        "camera": camera_id,
        "mode": mode,
        "detections": len(detections),
        "tracks": int(np.unique(whole.track_id).size),
        "rows": len(whole),
        "counts": counts,
        "seconds": seconds,
        "held": held_total,
        "unfilled": unfilled,
        "median": float(np.median(error)) if error.size else float("nan"),
        "p90": float(np.percentile(error, 90)) if error.size else float("nan"),
        "near": float(np.mean(error < NEAR_PX)) if error.size else float("nan"),
        "ranged": ranged.size,
        "range_error": float(np.median(ranged)) if ranged.size else float("nan"),
        "range_sigmas": float(np.median(range_sigmas)) if ranged.size else float("nan"),
        "hovering_seen": hovering_seen,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--folder", default=str(DEFAULT_FOLDER))
    parser.add_argument("--cameras", default="0,1,2,3,4,5")
    parser.add_argument("--gap", type=float, default=0.2)
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args(argv)
    if not Path(args.folder, "bag.csv").is_file():
        print(f"skipped: no mcf4ball recording at {args.folder}")
        return 0
    cameras = [int(c) for c in args.cameras.split(",") if c.strip()]
    # The other cameras' points for each camera's detections, once (both modes are scored on them).
    recordings = load_multicam_2d(args.folder)
    references = {camera: triangulate_others(recordings, camera) for camera in cameras}
    jobs = [(args.folder, camera, mode, args.gap, references[camera]) for camera in cameras for mode in MODES]
    with ProcessPoolExecutor(args.workers) as pool:
        results = list(pool.map(run_camera, jobs))
    command = f"python bench/bench_mcf4ball.py --gap {args.gap}"
    print(f"mcf4ball tennis, one camera at a time, no depth ({command})")
    print()
    print(
        "| camera | mode | detections | tracks | rows | accepted | not_ballistic | other rejected "
        f"| held out | unfilled | px median | px p90 | ≤{NEAR_PX:.0f} px | ranged | range err | range err/σ "
        "| not_ballistic seen by others | s (whole) |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in results:
        counts = dict(r["counts"])
        accepted = counts.pop("accepted", 0)
        hovering = counts.pop("not_ballistic", 0)
        print(
            f"| {r['camera']} | {r['mode']} | {r['detections']} | {r['tracks']} | {r['rows']} | {accepted} "
            f"| {hovering} | {sum(counts.values())} | {r['held']} | {r['unfilled']} | {r['median']:.1f} "
            f"| {r['p90']:.1f} | {r['near']:.2f} | {r['ranged']} | {r['range_error']:.2f} "
            f"| {r['range_sigmas']:.1f} | {r['hovering_seen']} | {r['seconds']:.1f} |"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
