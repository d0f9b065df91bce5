"""Where a track's ball rolls on the floor: tried as a hypothesis against flight.

A ball settling on the floor bounces lower and lower, faster than a bounce schedule can follow
(a second contact with a plane within 2·v_min/g is not a bounce, ``graph._drop_quick_returns``),
and then rolls.  With depth the volume bound keeps the flight model's track on the floor; without
it (a small, far ball the stereo matcher loses) the track hovers along the pixels' rays, the
white acceleration holding it up against gravity at ≈ g²/q of χ² a second — on a rendered rally
20–42 cm above and in front of the ball for 1.5 s.

Each stretch that may be rolling — from the start of the segment or from a bounce, up to the next
racquet hit or bounce on another plane (or the segment's end), at least ``MIN_ROLL_INTERVALS``
long, whose detected rays meet the floor inside the court, with the track staying within
``SCREEN_HEIGHT`` of the floor or without depth to say where it is (``_may_roll``) — is solved on
a local window as the track has it and, from each candidate start, as rolling on the floor
(``graph.ROLL``: the states held on the plane, :mod:`factors.rolling`), started from the track's
positions carried along their rays onto the floor.  Rolling holds every state of the stretch on
a plane and removes its bounces, so it has fewer free parameters than flight, which fits the
noise better: rolling is kept while its χ² stays within an allowance (``CHI2_ALLOWANCE*``) of
the flight's.  The segment is then solved once more with the accepted stretches.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial

import numpy as np

from factors.bounce import ContactPlane
from fmograph.smoother.filter import NO_PLANE
from fmograph.smoother.graph import (
    BOUNCE,
    FIXED_KINDS,
    HIT,
    MOTION,
    ROLL,
    SegmentProblem,
    SegmentSolution,
    rolling_plane,
    solve_segment,
    window_problem,
)
from fmograph.smoother.parallel import parallel_map

MIN_ROLL_INTERVALS = 20
"""Shortest stretch tried (1/3 s at 60 fps): over fewer frames, without depth, a low flight's
pixels fit a rolled track almost as well as its own."""
SCREEN_HEIGHT = 0.5
"""m: a stretch is tried only where the track's centre stays this close to the floor (a flight
that rises higher with depth is flying)."""
DEPTHLESS_SHARE = 0.2
"""A stretch whose detections have depth less often than this is tried at any height."""
COURT_MARGIN = 0.1
"""m: a rolling ball's centre lies inside every other plane of the court, up to this much."""
LEAD_INTERVALS = 10
"""Intervals before a stretch that its local window includes (the ball's arrival)."""
TRIAL_ITERATIONS = 20
PROBES = 5
"""Rolling starts solved at a time while the best start of a stretch is searched for: its χ²
over the candidate starts (bounces) is smooth enough for a bracketing search, which solves
12 of a settling ball's 27 bounces instead of all of them."""
CHI2_ALLOWANCE_PER_DEPTHLESS = 0.8
CHI2_ALLOWANCE = 12.0
"""Rolling is kept when its χ² exceeds the flight's by less than ``CHI2_ALLOWANCE`` plus this
per detection without depth in the stretch.  Without depth flight leaves each state's height
free along its ray, so it fits the pixels' noise better than a ball held on the floor: by 3–61
of χ² over 0.25–2 s of a rolling ball (pixel-only simulations at 6 m,
``tests/test_smoother_rolling.py``'s setting), while a low flight (0.05–0.4 m up) rolled costs
47–300 more than its own flight over 1/3 s and 470–1800 over 1/2 s: gravity, which a rolled
track cannot follow.  With a depth every frame the rolled track is the cheaper one (by
0.5 of χ² a frame: flight pays for holding the ball up against gravity), and hops of 10–17 cm
the flight missed cost the rolled track 50 over 78 frames (a noise-model rally): no allowance
for frames with depth."""


def _allowance(problem: SegmentProblem, start: int, end: int) -> float:
    """The χ² allowance of a rolling stretch over intervals start..end−1 (its states start+1..end)."""
    inside = (problem.meas_state > start) & (problem.meas_state <= end)
    depthless = int(np.count_nonzero(inside & ~problem.meas_has_depth))
    return CHI2_ALLOWANCE + CHI2_ALLOWANCE_PER_DEPTHLESS * depthless


def with_rolling(problem: SegmentProblem, solution: SegmentSolution) -> SegmentSolution:
    """``solution`` with its rolling stretches (module docstring), or ``solution`` itself."""
    floor_index = rolling_plane(problem.surfaces, problem.model.gravity)
    if floor_index == NO_PLANE or solution.kinds.size < MIN_ROLL_INTERVALS:
        return solution
    floor = problem.surfaces.planes[floor_index]
    states = solution.states.copy()
    kinds = solution.kinds.copy()
    planes = solution.planes.copy()
    total_allowance = 0.0
    for end, starts in _candidate_stretches(kinds, planes, floor_index).items():
        starts = [s for s in starts if _may_roll(problem, floor, states, s, end)]
        if not starts:
            continue
        a = max(0, min(starts) - LEAD_INTERVALS)
        local = window_problem(problem, a, end, TRIAL_ITERATIONS)
        if local is None:
            continue
        base_kinds = np.where(np.isin(kinds[a:end], FIXED_KINDS), kinds[a:end], MOTION)
        base_job = (local, states[a : end + 1], base_kinds, planes[a:end])
        trial_job = partial(_rolling_job, problem, floor, *base_job, a)
        base, trials = _search_starts(starts, trial_job, base_job, partial(_allowance, problem, end=end))
        best, best_score, best_allowance = base, base.chi2, 0.0
        for trial, allowance in trials:
            if trial.chi2 - allowance < best_score:
                best, best_score, best_allowance = trial, trial.chi2 - allowance, allowance
        if best is not base:
            states[a : end + 1] = best.states
            kinds[a:end] = best.kinds
            planes[a:end] = best.planes
            total_allowance += best_allowance
    if total_allowance == 0.0:
        return solution
    fixed_kinds = np.where(np.isin(kinds, FIXED_KINDS), kinds, MOTION)
    rolled = solve_segment(problem, states, fixed_kinds, initial_planes=planes)
    return rolled if rolled.chi2 - total_allowance < solution.chi2 else solution


def _rolling_job(
    problem: SegmentProblem,
    floor: ContactPlane,
    local: SegmentProblem,
    states: np.ndarray,
    kinds: np.ndarray,
    planes: np.ndarray,
    first: int,
    start: int,
) -> tuple[SegmentProblem, np.ndarray, np.ndarray, np.ndarray]:
    """The trial solve's arguments for the window from interval ``first`` rolling from ``start``."""
    rolling_kinds = kinds.copy()
    rolling_kinds[start - first :] = ROLL
    rolling_planes = planes.copy()
    rolling_planes[start - first :] = NO_PLANE
    rolled = states.copy()
    rolled[start - first + 1 :] = _onto_plane(problem, floor, rolled[start - first + 1 :])
    return local, rolled, rolling_kinds, rolling_planes


def _search_starts(
    starts: list[int],
    job_of: Callable[[int], tuple],
    base_job: tuple,
    allowance_of: Callable[[int], float],
) -> tuple[SegmentSolution, list[tuple[SegmentSolution, float]]]:
    """The flight's solve and (rolling trial, its allowance) for the starts the search solves
    (in the starts' order): all of
    them up to ``PROBES``; beyond, ``PROBES`` evenly spaced ones, then again inside the bracket
    of the best one's neighbours, until it holds ``PROBES`` unsolved starts or fewer, which are
    solved.  A round's solves run together (on the worker pool when there is one)."""
    solved: dict[int, SegmentSolution] = {}
    allowance: dict[int, float] = {}
    score: dict[int, float] = {}
    base: list[SegmentSolution] = []

    def solve(indices: list[int]) -> None:
        jobs = [job_of(starts[i]) for i in indices] + ([] if base else [base_job])
        trials = parallel_map(_solve_trial, jobs)
        if not base:
            base.append(trials.pop())
        for i, trial in zip(indices, trials, strict=True):
            solved[i] = trial
            allowance[i] = allowance_of(starts[i])
            score[i] = trial.chi2 - allowance[i]

    lo, hi = 0, len(starts) - 1
    while True:
        unsolved = [i for i in range(lo, hi + 1) if i not in solved]
        spaced = np.linspace(lo, hi, PROBES).round().astype(int).tolist()
        probes = [i for i in dict.fromkeys(spaced) if i not in solved]
        if len(unsolved) <= PROBES or not probes:
            solve(unsolved)
            break
        solve(probes)
        inside = sorted(i for i in solved if lo <= i <= hi)
        at = inside.index(min(inside, key=score.__getitem__))
        lo, hi = inside[max(at - 1, 0)], inside[min(at + 1, len(inside) - 1)]
    return base[0], [(solved[i], allowance[i]) for i in sorted(solved)]


def _solve_trial(
    problem: SegmentProblem, states: np.ndarray, kinds: np.ndarray, planes: np.ndarray
) -> SegmentSolution:
    return solve_segment(problem, states, kinds, initial_planes=planes, with_covariance=False)


def _may_roll(problem: SegmentProblem, floor: ContactPlane, states: np.ndarray, start: int, end: int) -> bool:
    """Whether states start..end are worth a rolling trial: the track stays low there, or has
    (almost) no depth to say where it is along the rays (then a flight far above the floor can
    draw the same pixels); and every detected state's ray meets the floor inside the court."""
    inside = (problem.meas_state >= start) & (problem.meas_state <= end)
    if not np.any(inside):
        return False
    low = float(np.max(floor.signed_distance(states[start : end + 1, :3]))) < SCREEN_HEIGHT
    if not low and float(np.mean(problem.meas_has_depth[inside])) >= DEPTHLESS_SHARE:
        return False
    measured = states[problem.meas_state[inside]]
    if not np.all(_ray_scale(problem, floor, measured) > 0):
        return False
    feet = _onto_plane(problem, floor, measured)[:, :3]
    return all(
        bool(np.all((plane.signed_distance(feet) >= -COURT_MARGIN) | ~plane.over(feet)))
        for plane in problem.surfaces.planes
        if plane is not floor
    )


def _candidate_stretches(kinds: np.ndarray, planes: np.ndarray, floor_index: int) -> dict[int, list[int]]:
    """{end state: first intervals}: stretches from the segment's start or a bounce to the next
    hit or bounce off another plane, at least ``MIN_ROLL_INTERVALS`` long."""
    intervals = kinds.size
    stoppers = np.flatnonzero(
        (kinds == HIT) | ((kinds == BOUNCE) & (planes != floor_index)) | (kinds == ROLL)
    )
    starts = np.concatenate([[0], np.flatnonzero(kinds == BOUNCE) + 1])
    out: dict[int, list[int]] = {}
    for start in starts:
        if start >= intervals or kinds[start] in FIXED_KINDS:
            continue
        later = stoppers[stoppers >= start]
        end = int(later[0]) if later.size else intervals
        if end - start >= MIN_ROLL_INTERVALS:
            out.setdefault(end, []).append(int(start))
    return out


def _onto_plane(problem: SegmentProblem, plane: ContactPlane, states: np.ndarray) -> np.ndarray:
    """States moved along their camera rays onto the rolling plane (the pixels stay), their
    velocities scaled alike and made tangential."""
    centre = problem.rig.translation
    normal = plane.normal
    ray = states[:, :3] - centre
    scale = _ray_scale(problem, plane, states)
    scale = np.where(scale > 0, scale, 1.0)
    out = states.copy()
    out[:, :3] = centre + scale[:, None] * ray
    out[:, :3] -= (plane.signed_distance(out[:, :3]))[:, None] * normal
    velocity = scale[:, None] * states[:, 3:]
    out[:, 3:] = velocity - (velocity @ normal)[:, None] * normal
    return out


def _ray_scale(problem: SegmentProblem, plane: ContactPlane, states: np.ndarray) -> np.ndarray:
    """(N,) s with camera centre + s·(p − centre) on ``plane`` for each state's position p; 0 where
    the ray does not meet the plane in front of the camera."""
    centre = problem.rig.translation
    with np.errstate(divide="ignore", invalid="ignore"):
        scale = (plane.offset - centre @ plane.normal) / ((states[:, :3] - centre) @ plane.normal)
    return np.where(np.isfinite(scale) & (scale > 0), scale, 0.0)
