"""The paper's Table 3: every tracker on the same detections, per data set, with the same metrics.

``fmograph compare`` (and ``bench/compare.py``) runs, on each simulated scenario × seed and on each
real trajectory (:mod:`fmograph.real`), the same detections through:

* fmograph's batch smoother, the online smoother at 0.5 s lag (lagged and filtered output; listed
  as not run while ``fmograph.smoother.online`` is absent) and the paper's reference tracker;
* the Kalman baselines of :mod:`fmograph.baselines.kalman`: constant velocity, constant
  acceleration with gravity known, and the 9-state constant acceleration, each filtered and RTS-smoothed;
* the BoxMOT trackers of :mod:`fmograph.baselines.mot` (optional; "not run" with the reason
  when BoxMOT is absent).

Columns, each the mean over the data set's runs (seeds, or real trajectories) of the per-run value:
3D ADE in px (projected) and cm, the paper's AMD and the calibrated AMD (:mod:`fmograph.metrics`;
calibrated ≈ 1.60 means honest covariances), coverage (share of all truth frames with an
estimate), track breaks (places where the estimate, read frame by frame as
:func:`fmograph.metrics.match_by_frame` does, skips a frame or changes track id), and wall-clock ms
per recorded frame of the tracker call (one core).  A run whose tracker raised is counted, and
its message kept, never dropped.

Targets (checked at the end): fmograph batch ADE ≥ 70 % below the best Kalman/MOT baseline, and
below the reference, in every data set.  A baseline counts as a contender only with a mean
coverage of at least :data:`MIN_CONTENDER_COVERAGE` (a tracker that reports three frames of a
flight has an ADE, but it did not track the ball).
"""

from __future__ import annotations

import argparse
import importlib.util
import math
import os
import platform
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from fmograph.baselines.kalman import kalman_track
from fmograph.baselines.mot import (
    DEFAULT_MOT_RUNS,
    NOT_RUNNABLE,
    MotUnavailableError,
    lift_to_3d,
    mot_label,
    run_mot,
)
from fmograph.errors import InputError
from fmograph.metrics import evaluate, match_by_frame
from fmograph.model import Detections, Scene, Track, Truth

DEFAULT_SCENARIOS = ("1", "2", "3", "4", "5", "rally")
DEFAULT_SEEDS = 10
REPO_ROOT = Path(__file__).resolve().parents[1]
DEFAULT_REAL = REPO_ROOT.parent / "shared" / "data" / "real" / "tt3d_table_tennis_3d"
DEFAULT_OUT = REPO_ROOT / "bench" / "results"
MIN_CONTENDER_COVERAGE = 0.5
TARGET_REDUCTION = 0.70
ONLINE_LAG = 0.5
METRICS = ("ade_px", "ade_cm", "amd_paper", "amd_calibrated", "coverage", "breaks", "ms_per_frame")

Runner = Callable[[Detections, Scene], Track]


def _online_present() -> bool:
    return importlib.util.find_spec("fmograph.smoother.online") is not None


def _smooth(mode: str, **options: object) -> Runner:
    def run(detections: Detections, scene: Scene) -> Track:
        from fmograph.smoother import smooth

        return smooth(detections, scene, mode=mode, **options)  # type: ignore[arg-type]

    return run


def _kalman(model: str, smoother: bool) -> Runner:
    def run(detections: Detections, scene: Scene) -> Track:
        return kalman_track(detections, scene, model, smoother)  # type: ignore[arg-type]

    return run


# (key, label, family) of every in-process tracker, in table order.
IN_PROCESS: tuple[tuple[str, str, str], ...] = (
    ("batch", "fmograph batch", "fmograph"),
    ("online", f"fmograph online (lag {ONLINE_LAG} s)", "fmograph"),
    ("online_filtered", "fmograph online (filtered)", "fmograph"),
    ("reference", "reference (paper)", "reference"),
    ("kf_cv", "KF-CV", "baseline"),
    ("kf_cv_rts", "KF-CV + RTS", "baseline"),
    ("kf_gravity", "KF-CA (gravity known)", "baseline"),
    ("kf_gravity_rts", "KF-CA (gravity known) + RTS", "baseline"),
    ("kf_ca", "KF-CA 9-state", "baseline"),
    ("kf_ca_rts", "KF-CA 9-state + RTS", "baseline"),
)


def in_process_runners() -> dict[str, Runner | str]:
    """Each in-process tracker's runner, or the reason it cannot run here."""
    online: dict[str, Runner | str]
    if _online_present():
        online = {"online": _smooth("online", lag=ONLINE_LAG),
                  "online_filtered": _smooth("online", lag=ONLINE_LAG, online_output="filtered")}
    else:
        reason = "not run: fmograph.smoother.online is not in this tree yet"
        online = {"online": reason, "online_filtered": reason}
    return {
        "batch": _smooth("batch"),
        **online,
        "reference": _smooth("reference"),
        "kf_cv": _kalman("cv", False),
        "kf_cv_rts": _kalman("cv", True),
        "kf_gravity": _kalman("gravity", False),
        "kf_gravity_rts": _kalman("gravity", True),
        "kf_ca": _kalman("ca", False),
        "kf_ca_rts": _kalman("ca", True),
    }


# --------------------------------------------------------------------------------------------
# Runs and scores


@dataclass(frozen=True)
class Recording:
    """One input of the comparison: detections, the scene they were seen in, and the truth."""

    dataset: str
    name: str
    scene: Scene
    detections: Detections
    truth: Truth


def scenario_recordings(scenario: str, seeds: int) -> list[Recording]:
    from fmograph.sim.noise import detections_from_truth
    from fmograph.sim.scenarios import make_scenario

    out = []
    for seed in range(seeds):
        shot = make_scenario(scenario, seed)
        detections, _ = detections_from_truth(shot, seed=seed)
        out.append(Recording(scenario, f"seed {seed}", shot.scene, detections, shot.truth))
    return out


def real_recordings(folder: str | os.PathLike[str], limit: int | None = None) -> tuple[list[Recording], str]:
    """The real trajectories (the first ``limit``) as recordings, and a note on how they were made."""
    from fmograph.real import load_real

    dataset = load_real(folder, limit=limit)
    recordings = [Recording("real", r.name, r.scene, r.detections, r.truth) for r in dataset.recordings]
    resampled = sum(r.resampled for r in dataset.recordings)
    rate = np.median([r.source_rate_hz for r in dataset.recordings]) if dataset.recordings else math.nan
    dropped = sum(r.dropped_truth_frames for r in dataset.recordings)
    counts = ", ".join(f"{k} {v}" for k, v in dataset.counts.items())
    note = (f"{len(recordings)} trajectories from {folder} (median {rate:.0f} Hz, {resampled} resampled to "
            f"the camera's fps by PCHIP interpolation); table plane z = {dataset.table_offset:+.4f} m from "
            f"{dataset.table_offset_source} ({dataset.bounce_points} bounces); truth frames left out in data "
            f"gaps: {dropped}; {counts}")
    return recordings, note


def track_breaks(track: Track, truth: Truth) -> int:
    """Frame skips and track-id changes in the estimate as the metrics read it (one row per frame)."""
    rows, _ = match_by_frame(track, truth)
    if rows.size < 2:
        return 0
    frames, ids = track.frame[rows], track.track_id[rows]
    return int(np.sum((np.diff(frames) > 1) | (np.diff(ids) != 0)))


def score(track: Track, recording: Recording, ms_per_frame: float) -> dict[str, float]:
    metrics = evaluate(track, recording.truth, recording.scene)
    return {
        "ade_px": metrics["ade_px"],
        "ade_cm": 100.0 * metrics["ade_m"],
        "amd_paper": metrics["amd_paper"],
        "amd_calibrated": metrics["amd_calibrated"],
        "coverage": metrics["coverage"],
        "breaks": float(track_breaks(track, recording.truth)),
        "ms_per_frame": ms_per_frame,
    }


def _recorded_frames(recording: Recording) -> int:
    return int(recording.truth.frame[-1]) + 1 if len(recording.truth) else 1


@dataclass
class RunOutcome:
    """Per tracker: the scores of one recording, or the reason it has none; tracks kept for plots."""

    scores: dict[str, dict[str, float] | str]
    tracks: dict[str, Track] = field(default_factory=dict)


def run_in_process(job: tuple[Recording, bool]) -> RunOutcome:
    """Every in-process tracker on one recording (a process-pool job)."""
    recording, keep_tracks = job
    outcome = RunOutcome({})
    for key, runner in in_process_runners().items():
        if isinstance(runner, str):
            outcome.scores[key] = runner
            continue
        began = time.perf_counter()
        try:
            track = runner(recording.detections, recording.scene)
        except Exception as error:  # one tracker's failure is reported in its row, never hidden
            outcome.scores[key] = f"failed: {type(error).__name__}: {error}"
            continue
        elapsed_ms = 1000.0 * (time.perf_counter() - began)
        outcome.scores[key] = score(track, recording, elapsed_ms / _recorded_frames(recording))
        if keep_tracks:
            outcome.tracks[key] = track
    return outcome


def _mot_chunk(chunk: list[Recording], runs: tuple[str, ...]) -> list[dict[str, object]]:
    return run_mot([(r.detections, r.scene) for r in chunk], runs)  # type: ignore[return-value]


def run_mot_all(recordings: list[Recording], runs: tuple[str, ...], workers: int,
                keep: set[int]) -> tuple[list[RunOutcome], str]:
    """BoxMOT runs on every recording (``workers`` subprocesses side by side), and a status note."""
    if not runs:
        return [RunOutcome({}) for _ in recordings], "BoxMOT trackers not requested"
    try:
        chunks = [recordings[i::workers] for i in range(workers)]
        with ThreadPoolExecutor(workers) as pool:
            parts = list(pool.map(lambda c: _mot_chunk(c, runs) if c else [], chunks))
    except MotUnavailableError as error:
        reason = f"not run: {error}"
        return [RunOutcome(dict.fromkeys(runs, reason)) for _ in recordings], str(error)
    raw: list[dict[str, object]] = [{} for _ in recordings]
    for i in range(workers):
        for j, result in enumerate(parts[i]):
            raw[i + j * workers] = result
    outcomes = []
    for index, (recording, results) in enumerate(zip(recordings, raw, strict=True)):
        outcome = RunOutcome({})
        for run in runs:
            result = results[run]
            if isinstance(result, str):
                outcome.scores[run] = result
                continue
            track = lift_to_3d(result, recording.detections, recording.scene)  # type: ignore[arg-type]
            outcome.scores[run] = score(track, recording, result.ms_per_frame)  # type: ignore[attr-defined]
            if index in keep:
                outcome.tracks[run] = track
        outcomes.append(outcome)
    return outcomes, "BoxMOT run in .venv-compare"


# --------------------------------------------------------------------------------------------
# The comparison


@dataclass
class DatasetResult:
    name: str
    title: str
    runs: int
    rows: dict[str, dict[str, float]]  # tracker key → mean metric
    failures: dict[str, list[str]]  # tracker key → reasons (one per run without a score)
    example: Recording | None
    example_tracks: dict[str, Track]
    note: str = ""


@dataclass
class Comparison:
    datasets: list[DatasetResult]
    labels: dict[str, str]
    families: dict[str, str]
    notes: list[str]
    seconds: float
    command: str


def _aggregate(
    outcomes: list[RunOutcome], keys: list[str]
) -> tuple[dict[str, dict[str, float]], dict[str, list[str]]]:
    rows: dict[str, dict[str, float]] = {}
    failures: dict[str, list[str]] = {}
    for key in keys:
        scored = [o.scores[key] for o in outcomes if isinstance(o.scores.get(key), dict)]
        failures[key] = [str(o.scores[key]) for o in outcomes if isinstance(o.scores.get(key), str)]
        if scored:
            rows[key] = {m: _nanmean([s[m] for s in scored]) for m in METRICS}  # type: ignore[index]
            rows[key]["scored_runs"] = float(len(scored))
    return rows, failures


def _nanmean(values: list[float]) -> float:
    finite = [v for v in values if math.isfinite(v)]
    return float(np.mean(finite)) if finite else math.nan


def _title(dataset: str) -> str:
    from fmograph.sim.scenarios import SCENARIOS

    if dataset == "real":
        return "real table-tennis trajectories"
    return f"scenario {dataset} ({SCENARIOS[dataset]})"


def run_comparison(
    scenarios: tuple[str, ...] = DEFAULT_SCENARIOS,
    seeds: int = DEFAULT_SEEDS,
    real: str | os.PathLike[str] | None = None,
    *,
    mot_runs: tuple[str, ...] = DEFAULT_MOT_RUNS,
    real_limit: int | None = None,
    workers: int | None = None,
    command: str = "",
    progress: Callable[[str], None] | None = None,
) -> Comparison:
    """Run every tracker on every recording; see the module docstring."""
    began = time.perf_counter()
    workers = max(1, workers or os.cpu_count() or 1)
    say = progress or (lambda _text: None)
    notes: list[str] = []
    groups: list[tuple[str, list[Recording], str]] = []
    for scenario in scenarios:
        groups.append((scenario, scenario_recordings(scenario, seeds), f"{seeds} seeds"))
    if real is not None:
        recordings, note = real_recordings(real, real_limit)
        groups.append(("real", recordings, note))
    everything = [r for _, recs, _ in groups for r in recs]
    first_of_group = {sum(len(g[1]) for g in groups[:i]) for i in range(len(groups)) if groups[i][1]}
    say(f"{len(everything)} recordings; running the in-process trackers on {workers} processes")
    jobs = [(r, i in first_of_group) for i, r in enumerate(everything)]
    if workers == 1:
        local = [run_in_process(job) for job in jobs]
    else:
        with ProcessPoolExecutor(workers) as pool:
            local = list(pool.map(run_in_process, jobs, chunksize=4))
    say("running the BoxMOT trackers")
    remote, mot_note = run_mot_all(everything, mot_runs, workers, first_of_group)
    notes.append(mot_note)
    labels = {key: label for key, label, _ in IN_PROCESS} | {run: mot_label(run) for run in mot_runs}
    families = {key: family for key, _, family in IN_PROCESS} | dict.fromkeys(mot_runs, "baseline")
    keys = list(labels)
    results = []
    start = 0
    for name, recordings, note in groups:
        merged = [RunOutcome(local[i].scores | remote[i].scores, local[i].tracks | remote[i].tracks)
                  for i in range(start, start + len(recordings))]
        rows, failures = _aggregate(merged, keys)
        example = recordings[0] if recordings else None
        results.append(DatasetResult(name, _title(name), len(recordings), rows, failures, example,
                                     merged[0].tracks if merged else {}, note))
        start += len(recordings)
    return Comparison(results, labels, families, notes, time.perf_counter() - began, command)


# --------------------------------------------------------------------------------------------
# Tables


def _cell(value: float, digits: int) -> str:
    return "—" if not math.isfinite(value) else f"{value:.{digits}f}"


def dataset_table(result: DatasetResult, comparison: Comparison) -> str:
    header = ("| tracker | ADE px | ADE cm | AMD paper | AMD calibrated | coverage | track breaks | "
              "ms/frame | runs |")
    lines = [header, "|---|---:|---:|---:|---:|---:|---:|---:|---|"]
    for key, label in comparison.labels.items():
        row = result.rows.get(key)
        failures = result.failures.get(key, [])
        if row is None:
            reason = failures[0] if failures else "no runs"
            lines.append(f"| {label} | {reason} | | | | | | | 0/{result.runs} |")
            continue
        runs = f"{int(row['scored_runs'])}/{result.runs}"
        if failures:
            runs += f" ({failures[0]})"
        lines.append(
            f"| {label} | {_cell(row['ade_px'], 1)} | {_cell(row['ade_cm'], 1)} | "
            f"{_cell(row['amd_paper'], 3)} | {_cell(row['amd_calibrated'], 2)} | "
            f"{_cell(row['coverage'], 3)} | {_cell(row['breaks'], 1)} | "
            f"{_cell(row['ms_per_frame'], 2)} | {runs} |"
        )
    return "\n".join(lines)


@dataclass(frozen=True)
class TargetCheck:
    dataset: str
    batch_cm: float
    best_key: str
    best_cm: float
    reference_cm: float

    @property
    def reduction(self) -> float:
        return 1.0 - self.batch_cm / self.best_cm if self.best_cm > 0 else math.nan

    @property
    def beats_baselines(self) -> bool:
        return self.reduction >= TARGET_REDUCTION

    @property
    def beats_reference(self) -> bool:
        return self.batch_cm < self.reference_cm


def target_checks(comparison: Comparison) -> list[TargetCheck]:
    checks = []
    for result in comparison.datasets:
        batch = result.rows.get("batch")
        if batch is None:
            continue
        contenders = {k: r["ade_cm"] for k, r in result.rows.items() if comparison.families[k] == "baseline"
                      and r["coverage"] >= MIN_CONTENDER_COVERAGE and math.isfinite(r["ade_cm"])}
        best = min(contenders, key=contenders.__getitem__) if contenders else ""
        reference = result.rows.get("reference", {}).get("ade_cm", math.nan)
        best_cm = contenders.get(best, math.nan)
        checks.append(TargetCheck(result.name, batch["ade_cm"], best, best_cm, reference))
    return checks


def targets_table(comparison: Comparison) -> str:
    lines = ["| data set | batch ADE cm | best baseline (coverage ≥ 0.5) | its ADE cm | "
             "reduction (≥ 70 %) | reference ADE cm | batch < reference |",
             "|---|---:|---|---:|---:|---:|---|"]
    for check in target_checks(comparison):
        best = comparison.labels.get(check.best_key, "none")
        lines.append(
            f"| {check.dataset} | {_cell(check.batch_cm, 1)} | {best} | {_cell(check.best_cm, 1)} | "
            f"{_cell(100 * check.reduction, 1)} % {'pass' if check.beats_baselines else 'MISS'} | "
            f"{_cell(check.reference_cm, 1)} | {'pass' if check.beats_reference else 'MISS'} |"
        )
    return "\n".join(lines)


def markdown(comparison: Comparison) -> str:
    parts = [
        "# Tracker comparison (the paper's Table 3)",
        "",
        f"`{comparison.command}` — {comparison.seconds:.0f} s on {os.cpu_count()} cores, "
        f"Python {platform.python_version()}.  Means over each data set's runs; ADE over the frames a "
        "tracker reports, coverage over all truth frames; ms/frame is the tracker call's wall time per "
        "recorded frame.",
        "",
    ]
    parts += [f"- {note}" for note in comparison.notes]
    parts += [f"- {mot_label(run)}: {reason}" for run, reason in NOT_RUNNABLE.items()]
    for result in comparison.datasets:
        parts += ["", f"## {result.title}", ""]
        if result.note:
            parts += [result.note, ""]
        parts.append(dataset_table(result, comparison))
    parts += ["", "## Targets", "", targets_table(comparison), ""]
    return "\n".join(parts)


def write_results(
    comparison: Comparison, out_dir: str | os.PathLike[str], *, plots: bool = True
) -> list[Path]:
    """``compare.md`` (and plots under ``plots/``) in ``out_dir``, each written atomically."""
    from fmograph.io.atomic import atomic_write

    folder = Path(out_dir)
    folder.mkdir(parents=True, exist_ok=True)
    written = [folder / "compare.md"]
    with atomic_write(written[0]) as handle:
        handle.write(markdown(comparison))
    if plots:
        from fmograph.compare_plots import plot_dataset

        for result in comparison.datasets:
            if result.example is not None and result.example_tracks:
                written += plot_dataset(result.example, result.example_tracks, comparison.labels,
                                        folder / "plots", f"compare_{result.name}")
    return written


# --------------------------------------------------------------------------------------------
# Command line (``fmograph compare`` and ``bench/compare.py`` share it)


def parse_scenarios(text: str) -> tuple[str, ...]:
    from fmograph.sim.scenarios import scenario_key

    names = [part for part in text.split(",") if part.strip()]
    try:
        keys = tuple(dict.fromkeys(scenario_key(name) for name in names))
    except ValueError as error:
        raise InputError("--scenarios", None, None, str(error)) from None
    if not keys and text.strip():
        raise InputError("--scenarios", None, None, "no scenario named")
    return keys


def add_compare_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenarios", default=",".join(DEFAULT_SCENARIOS),
                        help="comma-separated scenarios: 1-5, rally, or their aliases; '' for none "
                             "(default: 1,2,3,4,5,rally)")
    parser.add_argument("--seeds", type=int, default=DEFAULT_SEEDS, help="seeds per scenario (default: 10)")
    parser.add_argument("--real", default=None, metavar="DIR",
                        help="folder of real trajectories (default: ../shared/data/real/tt3d_table_tennis_3d "
                             "when present; 'none' to skip)")
    parser.add_argument("--out", default=os.fspath(DEFAULT_OUT), metavar="DIR",
                        help="where compare.md and plots/ go (default: bench/results)")
    parser.add_argument("--workers", type=int, default=None, help="processes (default: all cores)")
    parser.add_argument("--no-mot", action="store_true", help="skip the BoxMOT trackers")
    parser.add_argument("--no-plots", action="store_true", help="write the tables only")


def command_line(program: str, args: argparse.Namespace) -> str:
    """The command that reproduces a run (shown in the results' header)."""
    scenarios = args.scenarios or "''"
    parts = [program, f"--scenarios {scenarios}", f"--seeds {args.seeds}"]
    if args.real is not None:
        parts.append(f"--real {args.real}")
    parts += [flag for flag, on in (("--no-mot", args.no_mot), ("--no-plots", args.no_plots)) if on]
    return " ".join(parts)


def run_from_args(args: argparse.Namespace, program: str) -> int:
    """Run a comparison from parsed arguments, print the Markdown and write it; bad input → InputError."""
    import sys

    if args.seeds < 1:
        raise InputError("--seeds", None, None, "must be at least 1")
    scenarios = parse_scenarios(args.scenarios)
    if args.real is None:
        real = DEFAULT_REAL if DEFAULT_REAL.is_dir() else None
        if real is None:
            print(f"real data: {DEFAULT_REAL} not found, skipped", file=sys.stderr)
    elif args.real.lower() == "none":
        real = None
    else:
        real = Path(args.real)
        if not real.is_dir():
            raise InputError(args.real, None, None, "not a folder")
    comparison = run_comparison(
        scenarios, args.seeds, real, mot_runs=() if args.no_mot else DEFAULT_MOT_RUNS, workers=args.workers,
        command=command_line(program, args), progress=lambda text: print(text, file=sys.stderr),
    )
    print(markdown(comparison))
    written = write_results(comparison, args.out, plots=not args.no_plots)
    print(f"wrote {', '.join(os.fspath(p) for p in written[:3])}{' …' if len(written) > 3 else ''}",
          file=sys.stderr)
    return 0
