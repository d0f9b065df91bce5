"""Batch smoothing of a whole recording: filter → segments → factor graph → re-gating → hits → Track."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from factors.bounce import ContactPlane, contact_time
from factors.measurement import pixel_depth_residual
from fmograph.camera import centre_depth_from_surface, unproject
from fmograph.model import BounceEvent, Detections, DetectionVerdicts, Scene, Track
from fmograph.smoother.box_size import destreaked_diameter, pixel_velocity, streak_exposure
from fmograph.smoother.contacts import (
    CONTACT_HALF_WINDOW,
    CONTACT_MAX_CHI2_PER_DOF,
    ContactHypothesis,
    contact_hypotheses,
)
from fmograph.smoother.continuation import attach_unranged_heads
from fmograph.smoother.filter import (
    NO_PLANE,
    TAKEOVER_CONFIDENCE_RATIO,
    FilteredSegment,
    Surfaces,
    predict,
    run_filter,
)
from fmograph.smoother.forecast import forecast_states
from fmograph.smoother.gating import NO_BACKGROUND_DEPTH, bleed_more_likely, candidate_innovations
from fmograph.smoother.graph import (
    BOUNCE,
    FIXED_KINDS,
    HIT,
    MOTION,
    SegmentProblem,
    SegmentSolution,
    flight_pieces,
    solve_segment,
    window_problem,
)
from fmograph.smoother.launch import LAUNCH_STATES, fitted_state, launch_velocity
from fmograph.smoother.options import SmootherOptions
from fmograph.smoother.parallel import Pending, parallel_map, worker_count, worker_pool
from fmograph.smoother.plausibility import hovering
from fmograph.smoother.reverse import propagated_back, reverse_filter
from fmograph.smoother.rolling import with_rolling
from fmograph.smoother.setup import (
    MIN_DEPTHS_FOR_RANGE,
    MIN_RANGE_FRACTION,
    Measurements,
    ballistic_model,
    contact_planes,
    pinhole_rig,
    prepare_measurements,
    size_range,
)

HIT_WINDOW_FRAMES = 30


@dataclass(frozen=True)
class Oracle:
    """What a benchmark's oracle knows: which rows are the ball, which depths are good, and
    the true bounce and hit events as ``(time, plane name or "hit")``."""

    inliers: np.ndarray
    depth_inliers: np.ndarray
    events: tuple[tuple[float, str], ...]


@dataclass(frozen=True)
class _Context:
    meas: Measurements
    scene: Scene
    options: SmootherOptions
    surfaces: Surfaces
    online: Pending[Track] | None = None
    """The fixed-lag online smoother's output on the same detections (a start for each track),
    run beside the filter and the first passes when there is a worker pool."""


def scene_surfaces(scene: Scene) -> Surfaces:
    return Surfaces(
        planes=contact_planes(scene),
        restitution=np.array([p.restitution for p in scene.planes], dtype=float),
        friction=np.array([p.friction for p in scene.planes], dtype=float),
        names=tuple(p.name for p in scene.planes),
    )


def smooth_batch(
    detections: Detections,
    scene: Scene,
    *,
    forecast: float = 0.0,
    options: SmootherOptions | None = None,
    oracle: Oracle | None = None,
    workers: int = 1,
) -> Track:
    """Smooth every track in a recording with the ballistic + bounce factor graph.

    Stages: an EKF with χ² gating confirms tracks and associates candidates; tracks that follow
    each other closely are joined across a racquet hit; each track's graph is solved first with
    Cauchy-weighted measurements (so outliers cannot steer it) while racquet hits are searched
    by BIC, then re-associated with χ² gates on the leave-one-out residuals and solved again
    with Gaussian noise for honest covariances.  ``oracle`` (benchmarks only) replaces the
    decisions by the truth: the inlier rows, good depths and the true bounce and hit times.
    ``workers`` > 1 spreads the independent trial solves over that many processes
    (:mod:`fmograph.smoother.parallel`, Linux): the same track, sooner.

    >>> track = smooth_batch(detections, scene, forecast=0.5)   # doctest: +SKIP
    """
    with worker_pool(workers):
        return _smooth_batch(detections, scene, forecast, options or SmootherOptions(), oracle)


def _smooth_batch(
    detections: Detections,
    scene: Scene,
    forecast: float,
    options: SmootherOptions,
    oracle: Oracle | None,
) -> Track:
    ctx = _Context(prepare_measurements(detections, scene, options), scene, options, scene_surfaces(scene))
    meas = ctx.meas
    if oracle is not None:
        meas = meas.subset(np.asarray(oracle.inliers, dtype=bool))
        meas = replace(meas, depth=np.where(np.asarray(oracle.depth_inliers)[meas.row], meas.depth, np.nan))
        ctx = replace(ctx, meas=meas)
    if oracle is None and options.online_start:
        from fmograph.smoother.online import smooth_online  # the online smoother's own imports

        ctx = replace(
            ctx, online=Pending(smooth_online, detections, scene, lag=ONLINE_START_LAG, options=options)
        )
    model = ballistic_model(scene, options)
    rig = pinhole_rig(scene)
    segments = run_filter(meas, model, rig, ctx.surfaces, options, scene.camera.fps)
    max_gap_frames = options.max_join_gap * scene.camera.fps

    def joined(segments: list[FilteredSegment]) -> list[FilteredSegment]:
        return join_segments(
            segments,
            max_gap_frames,
            lambda x, P, dt: predict(model, ctx.surfaces, x, P, dt, options),
            ctx.surfaces.planes,
        )

    segments = joined(likely_tracks(segments, meas.conf))
    # Tracks left end to end once their overlap is resolved follow one ball: joined again (on
    # sensor-dropout rallies a split there left each piece's depthless stretch to its own graph).
    segments = joined(one_ball_per_frame(segments, meas.conf))
    # A depthless track that the next one continues, once their overlap is trimmed, is joined to
    # it on that track's flight (:mod:`continuation`).  Started from the propagated flight where
    # join_segments joins (a gap, no overlap), the head did worse: there a hit often lies between.
    segments = attach_unranged_heads(
        segments, meas, rig, model, ctx.surfaces, options, max_gap_frames, join=joined
    )

    n_rows = len(detections)
    accepted = np.zeros(n_rows, dtype=bool)
    depth_accepted = np.zeros(n_rows, dtype=bool)
    distance = np.full(n_rows, np.nan)
    reason = np.full(n_rows, "outside_track", dtype=object)
    if oracle is not None:
        reason[~np.asarray(oracle.inliers, dtype=bool)] = "oracle_outlier"

    gravity = float(np.linalg.norm(scene.gravity))
    parts: list[Track] = []
    bounces: list[BounceEvent] = []
    restitution: dict[str, float] = {}
    for track_id, segment in enumerate(segments):
        result = (
            _smooth_segment(ctx, segment) if oracle is None else _smooth_segment_oracle(ctx, segment, oracle)
        )
        sol, association, depth_used = result.solution, result.association, result.depth_used
        rows = meas.row[result.candidate_index]
        distance[rows] = np.sqrt(result.candidate_distance2)
        reason[rows] = result.candidate_reason
        chosen = association >= 0
        # Where the track hovers it followed something that is not a flying ball: those frames go.
        kept = ~hovering(segment.t, sol.states[:, :3], gravity, scene.planes, scene.ball.radius)
        if np.count_nonzero(chosen & kept) < options.confirm_hits:
            kept[:] = False
        reason[meas.row[association[chosen & ~kept]]] = "not_ballistic"
        chosen &= kept
        accepted[meas.row[association[chosen]]] = True
        depth_accepted[meas.row[association[chosen & depth_used]]] = True
        if not kept.any():
            continue
        frames = segment.frame[kept]
        status = np.where(chosen[kept], "observed", "filled").astype(object)
        parts.append(
            Track(
                frame=frames,
                t=segment.t[kept],
                position=sol.states[kept, :3],
                velocity=sol.states[kept, 3:],
                covariance=sol.variance_factor * sol.covariances[kept],
                status=status,
                track_id=np.full(frames.shape, track_id),
            )
        )
        events = _bounce_events(ctx, sol, segment.t, track_id)
        frame_of_event = np.clip(np.searchsorted(segment.t, [e.t for e in events]), 0, kept.size - 1)
        bounces.extend(e for e, row in zip(events, frame_of_event, strict=True) if kept[row])
        for plane in np.unique(sol.planes[sol.kinds == BOUNCE]):
            restitution[ctx.surfaces.names[plane]] = float(sol.surface[plane, 0])
        if forecast > 0 and kept[-1]:
            fc = forecast_states(
                replace(model, drag=sol.drag),
                replace(ctx.surfaces, restitution=sol.surface[:, 0], friction=sol.surface[:, 1]),
                sol.states[-1],
                sol.variance_factor * sol.covariances[-1],
                float(segment.t[-1]),
                forecast,
                1.0 / scene.camera.fps,
                options,
            )
            count = fc.t.shape[0]
            parts.append(
                Track(
                    frame=frames[-1] + np.arange(1, count + 1),
                    t=fc.t,
                    position=fc.state[:, :3],
                    velocity=fc.state[:, 3:],
                    covariance=fc.covariance,
                    status=np.full(count, "forecast", dtype=object),
                    track_id=np.full(count, track_id),
                )
            )
    reason[accepted] = ""
    reason[accepted & ~depth_accepted & np.asarray(detections.has_depth)] = "depth_only"
    verdicts = DetectionVerdicts(
        accepted=accepted, mahalanobis=distance, depth_accepted=depth_accepted, reason=reason
    )
    if not parts:
        return Track.empty(6, verdicts)
    track = Track.concatenate(parts)
    return replace(track, bounces=tuple(bounces), plane_restitution=restitution, verdicts=verdicts)


GapPredictor = Callable[[np.ndarray, np.ndarray, float], tuple[np.ndarray, np.ndarray, int]]
"""``(state, covariance, dt) -> (state, covariance, bounce plane)``: one step of the filter's model."""


def likely_tracks(segments: list[FilteredSegment], conf: np.ndarray) -> list[FilteredSegment]:
    """The filter tracks whose detections the detector believes in, relative to the best track.

    A track whose mean detector confidence is under 1/TAKEOVER_CONFIDENCE_RATIO of the most
    believed track's is a distractor the filter followed while the ball was hidden or gone (a
    player's hand, a shoe): the ball is at most one object, and the detector says it is not
    this one.  Its detections stay in the verdicts as outside every track.  Detectors that report
    no confidence (all equal) keep every track.
    """
    if len(segments) < 2:
        return segments
    means = [float(np.mean(conf[s.association[s.association >= 0]])) for s in segments]
    floor = max(means) / TAKEOVER_CONFIDENCE_RATIO
    return [s for s, mean in zip(segments, means, strict=True) if mean >= floor]


def join_segments(
    segments: list[FilteredSegment],
    max_gap_frames: float,
    predict_step: GapPredictor | None = None,
    planes: tuple[ContactPlane, ...] = (),
) -> list[FilteredSegment]:
    """Join filter tracks that follow each other closely: the ball was hit in between.

    The filter loses the ball at a racquet hit and confirms it again a few frames later; one
    graph with a velocity-free interval in the gap explains both pieces (and the frames in the
    gap) better than two tracks.  Gap states start on the straight line between the pieces.
    The filter also loses the ball at a hard bounce it predicted badly, so with ``predict_step``
    the joined track also carries the other start (``bounce_fill``): each gap filled by the
    earlier piece propagated through the bounce model, for the graph to compare.
    """
    if not segments:
        return []

    def inside(position: np.ndarray) -> bool:
        return all(
            float(position @ plane.normal) >= plane.offset or not plane.over(position) for plane in planes
        )

    joined = [segments[0]]
    for nxt in segments[1:]:
        prev = joined[-1]
        gap = int(nxt.frame[0] - prev.frame[-1])
        if gap < 1 or gap > max_gap_frames:
            joined.append(nxt)
            continue
        fill = np.arange(prev.frame[-1] + 1, nxt.frame[0])
        alpha = ((fill - prev.frame[-1]) / gap)[:, None]
        t_fill = prev.t[-1] + alpha[:, 0] * (nxt.t[0] - prev.t[-1])
        position = prev.state[-1, :3] + alpha * (nxt.state[0, :3] - prev.state[-1, :3])
        velocity = np.repeat(
            ((nxt.state[0, :3] - prev.state[-1, :3]) / (nxt.t[0] - prev.t[-1]))[None], fill.size, 0
        )
        fill_cov = np.repeat(np.diag([1.0, 1.0, 1.0, 100.0, 100.0, 100.0])[None], fill.size, 0)
        first_interval = len(prev.frame) - 1
        bounce_fill = None
        if predict_step is not None:
            bounce_fill = _bounce_filled(prev, nxt, fill, t_fill, predict_step, inside)
        joined[-1] = FilteredSegment(
            frame=np.concatenate([prev.frame, fill, nxt.frame]),
            t=np.concatenate([prev.t, t_fill, nxt.t]),
            state=np.concatenate([prev.state, np.column_stack([position, velocity]), nxt.state]),
            covariance=np.concatenate([prev.covariance, fill_cov, nxt.covariance]),
            association=np.concatenate([prev.association, np.full(fill.size, -1), nxt.association]),
            depth_used=np.concatenate([prev.depth_used, np.zeros(fill.size, bool), nxt.depth_used]),
            bounce_plane=np.concatenate(
                [prev.bounce_plane, np.full(fill.size + 1, NO_PLANE), nxt.bounce_plane[1:]]
            ),
            junctions=(
                *prev.junctions,
                (first_interval, first_interval + gap - 1),
                *((a + first_interval + gap, b + first_interval + gap) for a, b in nxt.junctions),
            ),
            bounce_fill=bounce_fill,
        )
    return joined


def one_ball_per_frame(
    segments: list[FilteredSegment], conf: np.ndarray | None = None
) -> list[FilteredSegment]:
    """Resolve tracks that overlap in time: at most one of them is the ball in any frame.

    Overlaps come from a tentative's history when it takes over (its first frames precede the
    switch).  The later track gives up the frames the earlier one holds; a track left with
    fewer than half of its frames is dropped whole (its detections stay rejected).  The frames
    both hold go to the later track instead where it took two detections or more there and the
    earlier one at most one, or, with the detector's confidence ``conf`` (per measurement),
    where the detector believes its detections there more: a tentative that took over from a
    track following a distractor (a player's hand) followed the ball over those frames, and
    the earlier track then ends where the later one starts.
    """
    kept: list[FilteredSegment] = []
    for segment in sorted(segments, key=lambda s: int(s.frame[0])):
        if kept and segment.frame[0] <= kept[-1].frame[-1]:
            previous = kept[-1]
            if _later_holds_overlap(segment, previous, conf):
                stop = int(np.searchsorted(previous.frame, segment.frame[0]))
                if stop >= 2:
                    kept[-1] = _slice(previous, 0, stop)
                else:
                    kept.pop()
                kept.append(segment)
                continue
            start = int(np.searchsorted(segment.frame, previous.frame[-1], side="right"))
            if start >= 0.5 * len(segment.frame) or len(segment.frame) - start < 2:
                continue
            segment = _slice(segment, start, len(segment.frame))
        kept.append(segment)
    return kept


def _later_holds_overlap(later: FilteredSegment, earlier: FilteredSegment, conf: np.ndarray | None) -> bool:
    """Whether ``later`` holds the frames both tracks hold: it took two detections or more there
    and ``earlier`` one at most (a track coasting on after a hit it missed takes a stray detection
    of the ball's new flight while the tentative following that flight waits to confirm), or the
    detector is surer of its detections there (each needs two; equal confidences keep the earlier)."""
    first, last = int(later.frame[0]), int(earlier.frame[-1])

    def taken(segment: FilteredSegment) -> np.ndarray:
        inside = (segment.frame >= first) & (segment.frame <= last) & (segment.association >= 0)
        return segment.association[inside]

    mine, theirs = taken(later), taken(earlier)
    if mine.size < 2:
        return False
    if theirs.size < 2:
        return True
    return conf is not None and float(np.mean(conf[mine])) > float(np.mean(conf[theirs]))


def _slice(segment: FilteredSegment, start: int, stop: int) -> FilteredSegment:
    """The segment's states ``start`` … ``stop − 1``, with the junctions that lie inside them."""
    junctions = tuple((a - start, b - start) for a, b in segment.junctions if a >= start and b < stop - 1)
    bounce_fill = None
    if segment.bounce_fill is not None:
        bounce_fill = (segment.bounce_fill[0][start:stop], segment.bounce_fill[1][start:stop])
    return FilteredSegment(
        frame=segment.frame[start:stop],
        t=segment.t[start:stop],
        state=segment.state[start:stop],
        covariance=segment.covariance[start:stop],
        association=segment.association[start:stop],
        depth_used=segment.depth_used[start:stop],
        bounce_plane=segment.bounce_plane[start:stop],
        junctions=junctions,
        bounce_fill=bounce_fill,
    )


def _bounce_filled(
    prev: FilteredSegment,
    nxt: FilteredSegment,
    fill: np.ndarray,
    t_fill: np.ndarray,
    predict_step: GapPredictor,
    inside: Callable[[np.ndarray], bool],
) -> tuple[np.ndarray, np.ndarray]:
    states, planes = prev.bounce_fill if prev.bounce_fill is not None else (prev.state, prev.bounce_plane)
    states, planes = states.copy(), planes.copy()
    # A filter that missed the bounce carried its last states through the surface: propagate
    # from the last state still inside the court.
    start = len(prev.frame) - 1
    while start > 0 and not inside(prev.state[start, :3]):
        start -= 1
    x, P, t = prev.state[start], prev.covariance[start], prev.t[start]
    gap_t = np.concatenate([prev.t[start + 1 :], t_fill, nxt.t[:1]])
    gap_states, gap_planes = np.empty((gap_t.size, 6)), np.full(gap_t.size, NO_PLANE)
    for i, t_next in enumerate(gap_t):
        x, P, gap_planes[i] = predict_step(x, P, float(t_next - t))
        gap_states[i], t = x, t_next
    next_states, next_planes = (nxt.state, nxt.bounce_plane) if nxt.bounce_fill is None else nxt.bounce_fill
    redone = len(prev.frame) - start - 1  # the earlier piece's own states past the surface
    states[start + 1 :], planes[start + 1 :] = gap_states[:redone], gap_planes[:redone]
    gap_states, gap_planes = gap_states[redone:-1], gap_planes[redone:]
    return (
        np.concatenate([states, gap_states, next_states]),
        np.concatenate([planes, gap_planes, next_planes[1:]]),
    )


@dataclass(frozen=True)
class _SegmentResult:
    solution: SegmentSolution
    association: np.ndarray
    depth_used: np.ndarray
    candidate_index: np.ndarray  # measurements inside the segment's span
    candidate_distance2: np.ndarray
    candidate_reason: np.ndarray


def _size_range(
    ctx: _Context, box_wh: np.ndarray, uv: np.ndarray, t: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """(depth, σ) per detection of a track that its boxes imply, their streaks taken out with
    the exposure the track's own boxes show (:mod:`fmograph.smoother.box_size`)."""
    velocity = pixel_velocity(t, uv)
    exposure = streak_exposure(box_wh, velocity, 1.0 / ctx.scene.camera.fps)
    diameter = destreaked_diameter(box_wh, velocity, exposure)
    focal = 0.5 * (ctx.scene.camera.fx + ctx.scene.camera.fy)
    return size_range(diameter, focal, ctx.scene.ball.radius, ctx.options)


def _problem(
    ctx: _Context,
    segment: FilteredSegment,
    association: np.ndarray,
    depth_used: np.ndarray,
    robust_scale: float | None = None,
) -> SegmentProblem:
    meas = ctx.meas
    state_index = np.flatnonzero(association >= 0)
    m = association[state_index]
    used = depth_used[state_index]
    depth = np.where(used, meas.depth[m], 0.0)
    depth_sigma = np.where(used, meas.depth_sigma[m], 1.0)
    has_depth = used.copy()
    if meas.box_wh is not None and np.sum(used) < MIN_DEPTHS_FOR_RANGE:
        # A track with (almost) no usable depth: its boxes' size still measures the range.
        size_depth, size_depth_sigma = _size_range(ctx, meas.box_wh[m], meas.uv[m], segment.t[state_index])
        by_size = ~used & np.isfinite(size_depth)
        depth = np.where(by_size, size_depth, depth)
        depth_sigma = np.where(by_size, size_depth_sigma, depth_sigma)
        has_depth |= by_size
    uvd = np.column_stack([meas.uv[m], depth])
    sigma = np.column_stack([meas.pixel_sigma[m], meas.pixel_sigma[m], depth_sigma])
    min_range = None
    if meas.box_min is not None:
        focal = 0.5 * (ctx.scene.camera.fx + ctx.scene.camera.fy)
        box = meas.box_min[m]
        min_range = np.full(len(segment.t), np.nan)
        # Without setup.box_min_depth's 1 px slack (which keeps the online rule from ending a far
        # ball's track on a 1 px box): here the bound is a soft factor, and with the slack 120
        # runs (scenarios 1–5 and rallies, seeds 0–9, both dropouts) moved both ways, means
        # 4.19 → 4.22 cm (default dropout) and 6.03 → 5.86 (sensor's), session 18.
        with np.errstate(divide="ignore", invalid="ignore"):
            min_range[state_index] = np.where(
                box > 0, MIN_RANGE_FRACTION * focal * 2.0 * ctx.scene.ball.radius / box, np.nan
            )
    return SegmentProblem(
        t=segment.t,
        meas_state=state_index,
        meas_uvd=uvd,
        meas_sigma=sigma,
        meas_has_depth=has_depth,
        model=ballistic_model(ctx.scene, ctx.options),
        rig=pinhole_rig(ctx.scene),
        surfaces=ctx.surfaces,
        options=ctx.options,
        first_state_prior=_weak_prior(segment),
        robust_scale=robust_scale,
        min_range=min_range,
    )


def _weak_prior(segment: FilteredSegment) -> tuple[np.ndarray, np.ndarray]:
    """A prior so broad it only keeps a pixel-only track's first state from being singular."""
    return segment.state[0], np.diag([100.0**2] * 3 + [100.0**2] * 3)


def _smooth_segment(ctx: _Context, segment: FilteredSegment, *, search_hits: bool = True) -> _SegmentResult:
    """Robust pass → racquet-hit search → hard χ² re-association on Gaussian solves → the
    depth-run repair once more on the settled track → the final solve."""
    association = segment.association.copy()
    kinds = np.zeros(len(segment.t) - 1, dtype=int)
    # The filter's bounce decisions seed the schedule (its interval k−1→k is ours k−1).
    filter_planes = segment.bounce_plane[1:].copy()
    for first, last in segment.junctions:
        kinds[(first + last) // 2] = HIT
        filter_planes[first : last + 1] = NO_PLANE
    # Plane contacts the pixels suggest: starts for a depth-poor segment, repairs for depthless stretches.
    contacts = _segment_contacts(ctx, segment, association)
    robust, robust_problem, all_depth, _ = _robust_pass(
        ctx, segment, association, segment.state.copy(), kinds, filter_planes, contacts
    )
    if segment.junctions:
        robust = _with_hits(
            robust_problem,
            robust,
            _place_junction_hits(robust_problem, robust, segment.junctions, segment.bounce_fill, ctx),
        )
    if search_hits:
        plan = _search_hits(robust_problem, robust)
        if np.any(plan.kinds == HIT):
            robust = _with_hits(robust_problem, robust, plan)
        robust, robust_problem, association, all_depth = _take_coasted_runs(
            ctx, segment, robust_problem, robust, association, all_depth
        )
    robust = _pruned(ctx, robust_problem, robust)
    if np.any(robust.kinds == HIT):
        robust = _with_hits(robust_problem, robust, _shift_hits(robust_problem, robust))
    repaired = _repair_depth_runs(ctx, robust_problem, segment, robust, association)
    repaired = _repair_by_contacts(ctx, robust_problem, repaired, contacts)
    if repaired is not robust:
        robust = _pruned(ctx, robust_problem, repaired)
    association, depth_used, *_ = _reassociate(ctx, segment, robust, association, all_depth)
    association, depth_used = _verify_ends(ctx, segment, association, depth_used, robust)
    solution, association, depth_used = _settled(ctx, segment, robust, association, depth_used)
    # The re-association judges each depth alone: a run of depths that all read beyond the
    # track (leave-one-out, or as bleeds) is dropped piece by piece, each re-solve moving the
    # track further from the rest.  Re-solved from those depths once the run stands out.
    repaired = _repair_depth_runs(ctx, robust_problem, segment, solution, association)
    if repaired is not solution:
        repaired = _pruned(ctx, robust_problem, repaired)
        association, depth_used, *_ = _reassociate(ctx, segment, repaired, association, all_depth)
        solution, association, depth_used = _settled(ctx, segment, repaired, association, depth_used)
    settled = _problem(ctx, segment, association, depth_used)
    solution = _final_solve(settled, with_rolling(settled, solution))
    _, _, index, distance2, reason = _reassociate(ctx, segment, solution, association, depth_used)
    # A candidate the last scoring would take but the track does not use: taking it made the
    # track worse (``_regressed``) or the re-association ran out of iterations.
    kept = association[ctx.meas.frame[index] - int(segment.frame[0])] == index
    reason = np.where((reason == "") & ~kept, UNDONE, reason)
    return _SegmentResult(solution, association, depth_used, index, distance2, reason)


def _settled(
    ctx: _Context,
    segment: FilteredSegment,
    start: SegmentSolution,
    association: np.ndarray,
    depth_used: np.ndarray,
) -> tuple[SegmentSolution, np.ndarray, np.ndarray]:
    """Gaussian solves alternated with re-associations from ``start`` until the association
    stops changing (or a re-association makes the track worse): (solution, association, depths)."""
    kinds = np.where(start.kinds == HIT, HIT, 0)
    planes, states = start.planes, start.states
    solution, previous = start, None
    for _ in range(ctx.options.max_outer_iterations):
        problem = _problem(ctx, segment, association, depth_used)
        solution = solve_segment(problem, states, kinds, initial_planes=planes)
        if previous is not None and _regressed(ctx, segment, previous, (solution, association, depth_used)):
            solution, association, depth_used = previous
            break
        states, planes = solution.states, solution.planes
        new_association, new_depth, *_ = _reassociate(ctx, segment, solution, association, depth_used)
        if np.array_equal(new_association, association) and np.array_equal(new_depth, depth_used):
            break
        previous = (solution, association, depth_used)
        association, depth_used = new_association, new_depth
    return solution, association, depth_used


def _final_solve(problem: SegmentProblem, solution: SegmentSolution) -> SegmentSolution:
    """The track re-solved once its detections, hits and contacts are settled, with each flight
    piece's spin lift a variable (``options.lift_sigma``), the process noise of a flight
    whose spin is modelled (``options.final_accel_psd``) and each hit's σ covering its unknown
    moment (``SegmentProblem.hit_timing``); the bounce schedule may still follow.

    The settling passes keep the configured ``accel_psd``, which covers the spin as noise: the
    gates and the basin a track converges to need the looser model (with the lift in every pass,
    20 seeds of sparse-depth runs fell into wrong basins more often, mean 7.39 → 7.61 cm; with the
    lower noise in every pass, 4 of 120 default runs went above 20 cm).  The final solve starts
    at the settled track, where both are safe.
    """
    options = problem.options
    if options.lift_sigma is None and options.final_accel_psd is None and not np.any(solution.kinds == HIT):
        return solution
    model = problem.model
    if options.final_accel_psd is not None:
        model = replace(model, accel_psd=options.final_accel_psd)
    lift_sigma = options.lift_sigma
    pieces = flight_pieces(solution.kinds, lift_sigma, options.lift_min_intervals)
    if pieces.size and int(pieces.max()) + 1 > options.lift_max_pieces:
        lift_sigma = None  # the lifts are dense border columns: O(K·pieces) memory
    final = replace(problem, model=model, lift_sigma=lift_sigma, hit_timing=True)
    kinds = np.where(np.isin(solution.kinds, FIXED_KINDS), solution.kinds, 0)
    return solve_segment(final, solution.states, kinds, initial_planes=solution.planes)


def _regressed(
    ctx: _Context,
    segment: FilteredSegment,
    before: tuple[SegmentSolution, np.ndarray, np.ndarray],
    after: tuple[SegmentSolution, np.ndarray, np.ndarray],
) -> bool:
    """Whether a re-association made the track worse: both solutions scored on the union of their
    measurements by the truncated χ² (a measurement one of them leaves out costs it the gate).

    The gates are linearised at the smoothed state; where that state is far off and uncertain
    (a ball close to the camera, a long gap) they can admit a candidate the re-solve then
    chases into another basin.
    """
    (old, old_association, old_depth), (new, new_association, new_depth) = before, after
    union = np.where(new_association >= 0, new_association, old_association)
    union_depth = np.where(new_association >= 0, new_depth, old_depth) | ((new_association < 0) & old_depth)
    problem = _problem(ctx, segment, union, union_depth.astype(bool))
    return _scored(problem, new)[0] > _scored(problem, old)[0]


UNDONE = "undone"
"""Verdict reason of a detection inside the gates of the final track that the track leaves out:
re-associating it made the track's truncated χ² worse, or the re-association ran out of rounds."""

HEAD_WINDOW_FRAMES = 40
HEAD_ANCHORS = (10, 20, 30)


PROPAGATION_FRAMES = 90
"""How far (frames) a start is carried from one state: beyond, spin and drag error dominate."""


def _propagated(ctx: _Context, states: np.ndarray, t: np.ndarray, anchor: int) -> np.ndarray:
    """``states`` replaced by the state at ``anchor`` (an index, −1 the last) propagated to every
    other time through the motion and bounce model: forwards as the model runs, backwards by
    running it time-reversed (velocity negated, drag negated, restitution 1/e and friction
    undone), so the result is one physically consistent flight through that state."""
    anchor = anchor % len(t)
    model = ballistic_model(ctx.scene, ctx.options)
    surfaces = ctx.surfaces
    result = states.copy()
    identity = np.eye(6)
    max_speed = ctx.options.max_speed
    x = states[anchor]
    for k in range(anchor + 1, min(len(t), anchor + 1 + PROPAGATION_FRAMES)):
        x, _, _ = predict(model, surfaces, x, identity, float(t[k] - t[k - 1]), ctx.options)
        if not np.linalg.norm(x[3:]) < max_speed:
            break
        result[k] = x
    first = max(0, anchor - PROPAGATION_FRAMES)
    back, _, _ = propagated_back(
        model, surfaces, states[anchor], identity, float(t[anchor]), t[first:anchor], ctx.options
    )
    reached = ~np.isnan(back[:, 0])  # up to where reversed drag passes the speed bound
    result[first:anchor][reached] = back[reached]
    return result


SETTLE_FRAMES = 5
"""States into a filter piece before its state is taken as settled (the first are tentative)."""
MIN_ANCHOR_DEPTHS = 4


def _back_filled(ctx: _Context, segment: FilteredSegment, states: np.ndarray) -> np.ndarray:
    states = states.copy()
    piece_start = 0
    ends = [*(first for first, _ in segment.junctions[1:]), len(segment.t) - 1]
    for (_, last), end in zip(segment.junctions, ends, strict=True):
        anchor = min(last + 1 + SETTLE_FRAMES, end)
        lo = max(piece_start, anchor - PROPAGATION_FRAMES)
        states[lo : anchor + 1] = _propagated(ctx, states[lo : anchor + 1], segment.t[lo : anchor + 1], -1)
        piece_start = last + 1
    return states


def _best_supported_state(ctx: _Context, association: np.ndarray, half_window: int = 6) -> int | None:
    """The state with the most associated depths around it (the best-pinned range), or None
    where no state has ``MIN_ANCHOR_DEPTHS`` depths around it."""
    has_depth = np.zeros(association.shape, dtype=float)
    chosen = association >= 0
    has_depth[chosen] = np.isfinite(ctx.meas.depth[association[chosen]])
    support = np.convolve(has_depth, np.ones(2 * half_window + 1), mode="same")
    best = int(np.argmax(support))
    return best if support[best] >= MIN_ANCHOR_DEPTHS else None


def _repair_heads(
    ctx: _Context, problem: SegmentProblem, segment: FilteredSegment, states: np.ndarray
) -> np.ndarray:
    """Replace the start of each filter piece by what its later, settled states imply, where
    that explains the detections better.

    A filter track starts tentative: its range comes from a guess until depth and motion pin
    it down, and the first states can be metres off (under a confidently small covariance)
    while the later ones are right.  The graph, started there, can settle in that wrong basin.
    So each piece's head is also started from later states propagated backwards in time
    (``_propagated``), each start is solved on the head's window alone, and the best by
    truncated χ² is spliced in.
    """
    states = states.copy()
    starts = [0, *(last + 1 for _, last in segment.junctions)]
    stops = [*(first for first, _ in segment.junctions), len(segment.t) - 1]
    for start, stop in zip(starts, stops, strict=True):
        end = min(stop, start + HEAD_WINDOW_FRAMES)
        local = window_problem(problem, start, end)
        if local is None:
            continue
        kinds = np.zeros(end - start, dtype=int)
        trials = [states[start : end + 1]]
        for offset in HEAD_ANCHORS:
            anchor = start + offset
            if anchor > end - 5:
                break
            trials.append(_propagated(ctx, states[start : anchor + 1], segment.t[start : anchor + 1], -1))
            trials[-1] = np.concatenate([trials[-1], states[anchor + 1 : end + 1]])
        if len(trials) == 1:
            continue
        solved = _solve_all([_job(local, trial, kinds) for trial in trials])
        scores = [_truncated_cost(local, solution) for solution in solved]
        best = int(np.argmin(scores))
        if best > 0:
            states[start : end + 1] = solved[best].states
    return states


REPAIR_MIN_DEPTHS = 4
"""Depths the track leaves outside their gate, close together, that make a stretch worth
re-solving from the depths themselves."""
REPAIR_JOIN_STATES = 15
REPAIR_MARGIN_STATES = 10
REPAIR_REACH_STATES = 40


def _repair_depth_runs(
    ctx: _Context,
    problem: SegmentProblem,
    segment: FilteredSegment,
    solution: SegmentSolution,
    association: np.ndarray,
) -> SegmentSolution:
    """Re-solve each stretch where the track contradicts several measured depths from flights
    launched by those depths (``_launch_starts``); keep a re-solve where the whole track then
    explains the data better (truncated χ², hits charged).

    The starts of the robust pass are whole-track: one can be right in one stretch and wrong in
    the next, and a pixel-only start that went the wrong way along the rays (a lob instead of a
    drive to the front wall) is consistent in the image, so only the depths it throws away tell.
    """
    residual, _ = pixel_depth_residual(problem.rig, solution.states[problem.meas_state], problem.meas_uvd)
    whitened2 = (residual[:, 2] / problem.meas_sigma[:, 2]) ** 2
    has_depth = problem.meas_has_depth
    contradicted = problem.meas_state[has_depth & (whitened2 > ctx.options.gate_depth)]
    agreeing = problem.meas_state[has_depth & (whitened2 <= ctx.options.gate_depth)]
    if contradicted.size < REPAIR_MIN_DEPTHS:
        return solution
    point_state, points = _depth_points(ctx, association)
    groups = np.split(contradicted, np.flatnonzero(np.diff(contradicted) > REPAIR_JOIN_STATES) + 1)
    for group in groups:
        if group.size < REPAIR_MIN_DEPTHS:
            continue
        # The track may have gone wrong anywhere since the last depth it agrees with: the window
        # reaches back to it and on to the next (at most REPAIR_REACH_STATES further).
        first, last = int(group[0]), int(group[-1])
        before = agreeing[(agreeing < first) & (agreeing >= first - REPAIR_REACH_STATES)]
        after = agreeing[(agreeing > last) & (agreeing <= last + REPAIR_REACH_STATES)]
        a = max(0, int(before[-1] if before.size else first) - REPAIR_MARGIN_STATES)
        b = min(len(problem.t) - 1, int(after[0] if after.size else last) + REPAIR_MARGIN_STATES)
        windowed = _current_window(problem, solution, a, b)
        if windowed is None:
            continue
        local, kinds, current_job = windowed
        stretch = (max(a, first - REPAIR_MARGIN_STATES), min(b, last + REPAIR_MARGIN_STATES))
        starts = _launch_starts(
            ctx, problem.t, solution, (a, b), stretch, (before, after), (point_state, points)
        )
        current, *trials = _solve_all(
            [current_job, *(_job(local, start, np.where(dropped, 0, kinds)) for start, dropped in starts)]
        )
        # Scored with the hits charged: a start may drop one.
        best, best_cost = None, _scored(local, current)[0]
        for trial in trials:
            cost = _scored(local, trial)[0]
            if cost < best_cost:
                best, best_cost = trial, cost
        if best is None:
            continue
        plan = _HitPlan.start(solution)
        plan.splice(a, best)
        solution = _with_hits(problem, solution, plan)
    return solution


def _current_window(
    problem: SegmentProblem, solution: SegmentSolution, a: int, b: int
) -> tuple[SegmentProblem, np.ndarray, _SolveJob] | None:
    """The window a..b of the problem, its hits, and the job re-solving the track on it (the
    baseline a window re-solve from another start must beat); None if too few measurements fall
    in it."""
    local = window_problem(problem, a, b)
    if local is None:
        return None
    kinds = np.where(solution.kinds[a:b] == HIT, HIT, 0)
    return local, kinds, _job(local, solution.states[a : b + 1], kinds, initial_planes=solution.planes[a:b])


def _depth_points(ctx: _Context, association: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The state index and ball-centre 3D point of every associated detection with a depth."""
    meas = ctx.meas
    rows = np.flatnonzero(association >= 0)
    rows = rows[np.isfinite(meas.depth[association[rows]])]
    m = association[rows]
    centre = centre_depth_from_surface(ctx.scene, meas.uv[m, 0], meas.uv[m, 1], meas.depth[m])
    return rows, unproject(ctx.scene, meas.uv[m, 0], meas.uv[m, 1], centre)


def _launch_starts(
    ctx: _Context,
    t: np.ndarray,
    solution: SegmentSolution,
    window: tuple[int, int],
    stretch: tuple[int, int],
    agreeing: tuple[np.ndarray, np.ndarray],
    depth_points: tuple[np.ndarray, np.ndarray],
) -> list[tuple[np.ndarray, np.ndarray]]:
    """Starts for the window's states (a..b), each one flight through the motion and bounce model
    from a launch state: the last state before the stretch that agrees with its depths (or the
    far side of a hit in the window: its position is the track's, its velocity the stretch's)
    carried forwards with the velocity of the depth points after it; the first after the stretch
    (or the near side of a hit) carried backwards likewise; the last agreeing state and the far
    side of each hit launched through the bounce model to the depth points up to the next hit,
    and past it with that hit dropped (``_launched_through``: a hit the pixels put where a bounce
    was — without depth between two free velocity changes a flight can take any range along its
    rays); and the state the stretch's own depth points fit best, carried both ways to the
    window's edges or the nearest hits.  Each start comes with the window's intervals whose hit it
    drops (a mask over ``solution.kinds[a:b]``)."""
    a, b = window
    before, after = agreeing
    point_state, points = depth_points
    gravity = np.asarray(ctx.scene.gravity)
    states = solution.states
    hits = np.flatnonzero(solution.kinds[a:b] == HIT) + a
    # (anchor, launch state or None, the states its flight replaces).  One-sided flights run
    # through the stretch only: beyond it the track agrees with its depths, and a long flight
    # drifts off it.
    kept = np.zeros(b - a, dtype=bool)
    launches: list[tuple[int, np.ndarray | None, tuple[int, int], np.ndarray]] = []
    for anchor in map(int, (*before[-1:], *hits)):
        launched = launch_velocity(gravity, t, states[anchor, :3], anchor, point_state, points, 1)
        launches.append((anchor, launched, (anchor, max(anchor, stretch[1])), kept))
        # Through the bounce model to the depth points up to the next hit: a wall between the
        # anchor and the points (the drive to the front wall seen without depth).
        later = hits[hits > anchor]
        end = int(later[0]) if later.size else b
        through = _launched_through(ctx, t, states[anchor], anchor, end, point_state, points)
        if through is not None:
            launches.append((anchor, through, (anchor, end), kept))
        if later.size:
            # ... or past the next hit, dropped: a hit the pixels put where the bounce was.
            dropped = kept.copy()
            dropped[int(later[0]) - a] = True
            beyond = int(later[1]) if later.size > 1 else b
            through = _launched_through(ctx, t, states[anchor], anchor, beyond, point_state, points)
            if through is not None:
                launches.append((anchor, through, (anchor, beyond), dropped))
    for anchor in map(int, (*after[:1], *(hits + 1))):
        launched = launch_velocity(gravity, t, states[anchor, :3], anchor, point_state, points, -1)
        launches.append((anchor, launched, (min(anchor, stretch[0]), anchor), kept))
    inside = point_state[(point_state >= a) & (point_state <= b)]
    if inside.size:
        support = np.array([np.sum(np.abs(inside - k) <= LAUNCH_STATES // 2) for k in inside])
        anchor = int(inside[int(np.argmax(support))])
        # A fitted state's flight runs both ways, to the window's edges or its hits, whichever first.
        around = (int(max(hits[hits < anchor] + 1, default=a)), int(min(hits[hits >= anchor], default=b)))
        launches.append((anchor, fitted_state(gravity, t, anchor, point_state, points), around, kept))
    starts = []
    for anchor, launched, (lo, hi), dropped in launches:
        if launched is None:
            continue
        start = states[a : b + 1].copy()
        flight = np.repeat(launched[None], hi - lo + 1, axis=0)
        start[lo - a : hi + 1 - a] = _propagated(ctx, flight, t[lo : hi + 1], anchor - lo)
        starts.append((start, dropped))
    return starts


THROUGH_MIN_POINTS = 4
"""Depth points a launch through the bounce model needs (3 velocity components to fit)."""
THROUGH_ITERATIONS = 8
"""Gauss–Newton iterations from the best of the first guesses (each first refined twice)."""


def _launched_through(
    ctx: _Context,
    t: np.ndarray,
    state: np.ndarray,
    anchor: int,
    end: int,
    point_state: np.ndarray,
    points: np.ndarray,
) -> np.ndarray | None:
    """The state at ``anchor`` (its position kept) whose flight through the motion and bounce
    model passes nearest the depth points of states anchor+1..end: Gauss–Newton on the velocity
    from the gravity-only fit and from that fit to the points mirrored in each plane (a bounce
    between), the points beyond 3 median misfits left out (bleeds); None with too few points."""
    inside = (point_state > anchor) & (point_state <= end)
    if np.sum(inside) < THROUGH_MIN_POINTS:
        return None
    offsets = point_state[inside] - anchor
    targets = points[inside]
    times = t[anchor : end + 1]
    position = np.asarray(state[:3], dtype=float)
    gravity = np.asarray(ctx.scene.gravity, dtype=float)
    dt = (t[point_state[inside]] - t[anchor])[:, None]

    def misfit(velocity: np.ndarray) -> np.ndarray:
        flight = np.repeat(np.r_[position, velocity][None], len(times), axis=0)
        path = _propagated(ctx, flight, times, 0)[offsets, :3]
        return (path - targets).ravel()

    def refined(velocity: np.ndarray, iterations: int) -> tuple[np.ndarray, float]:
        keep = np.ones(offsets.size, dtype=bool)
        r = misfit(velocity)
        for _ in range(iterations):
            jacobian = np.column_stack([(misfit(velocity + 1e-3 * e) - r) / 1e-3 for e in np.eye(3)])
            rows = np.repeat(keep, 3)
            step, *_ = np.linalg.lstsq(jacobian[rows], -r[rows], rcond=None)
            velocity = velocity + step
            r = misfit(velocity)  # the next iteration's residual too
            distance = np.linalg.norm(r.reshape(-1, 3), axis=1)
            keep = distance <= 3.0 * max(float(np.median(distance)), 1e-3)
            if np.linalg.norm(step) < 1e-3:
                break
        return velocity, float(np.median(np.linalg.norm(r.reshape(-1, 3), axis=1)))

    guesses = []
    for plane in (None, *ctx.surfaces.planes):
        aimed = targets
        if plane is not None:
            aimed = targets - 2.0 * np.asarray(plane.signed_distance(targets))[:, None] * plane.normal
        guesses.append(np.median((aimed - position - 0.5 * gravity * dt**2) / dt, axis=0))
    tried = sorted((refined(guess, 2) for guess in guesses), key=lambda pair: pair[1])
    velocity, _ = refined(tried[0][0], THROUGH_ITERATIONS)
    if not np.all(np.isfinite(velocity)) or np.linalg.norm(velocity) >= ctx.options.max_speed:
        return None
    return np.r_[position, velocity]


def _with_hits(problem: SegmentProblem, solution: SegmentSolution, plan: _HitPlan) -> SegmentSolution:
    """The whole track re-solved from ``plan`` (its hits and spliced windows), if that explains
    it better than ``solution`` once each hit is charged its BIC penalty (the local tests found
    the hits; this keeps a re-solve that lands elsewhere from replacing a better track)."""
    trial = solve_segment(
        problem,
        plan.states,
        plan.kinds,
        initial_planes=plan.planes,
        keep_initial_planes=True,
        with_covariance=False,
    )
    return trial if _scored(problem, trial)[0] <= _scored(problem, solution)[0] else solution


def _hit_penalty(problem: SegmentProblem) -> float:
    """A hit frees three velocity parameters: the BIC charge."""
    return 3.0 * np.log(max(int(problem.meas_state.size), 2))


def _scored(problem: SegmentProblem, solution: SegmentSolution) -> tuple[float, float]:
    """(truncated χ² with each hit charged its BIC penalty, the truncated χ² alone): how starts and
    hit schedules are compared."""
    cost = _truncated_cost(problem, solution)
    return cost + _hit_penalty(problem) * float(np.sum(solution.kinds == HIT)), cost


CONSISTENT_COST = 1.0
"""A robust solution whose truncated χ² is at most this many times its measurement count is
consistent with the noise model: the other starts are not tried."""


def _consistent(problem: SegmentProblem, truncated_cost: float) -> bool:
    expected = 2 * problem.meas_state.size + int(np.sum(problem.meas_has_depth))
    return truncated_cost <= CONSISTENT_COST * expected


def _robust_pass(
    ctx: _Context,
    segment: FilteredSegment,
    association: np.ndarray,
    states: np.ndarray,
    kinds: np.ndarray,
    seed_planes: np.ndarray,
    contacts: list[ContactHypothesis],
) -> tuple[SegmentSolution, SegmentProblem, np.ndarray, float]:
    """Every associated candidate and depth, Cauchy-weighted, solved from several starts.

    Cauchy weights keep a wrong association or a bled depth from steering the track, and leave
    the misfit after an unmodelled hit visible (hard gating would silently drop those
    detections instead).  Several starts, because the graph is not convex (bounces switch,
    ranges along pixel rays trade against contacts): the given states with their bounces kept
    through the first solve, states from the measured depths (or from the box sizes), with and
    without those bounces, the junctions read as missed bounces, and for depthless tracks the
    best scaled along the rays.  They are compared by a truncated χ² — the Gaussian cost with
    every outlier charged the gate — so the Cauchy scale does not decide which basin wins.
    """
    all_depth = np.zeros(association.shape, dtype=bool)
    chosen = association >= 0
    all_depth[chosen] = np.isfinite(ctx.meas.depth[association[chosen]])
    problem = _problem(ctx, segment, association, all_depth, ctx.options.robust_scale)
    states = _repair_heads(ctx, problem, segment, states)
    # The filter run backwards from the track's settled end carries the range the later frames
    # measured into a head the forward filter started with a guessed one; both are always tried.
    backwards = reverse_filter(
        ballistic_model(ctx.scene, ctx.options),
        ctx.surfaces,
        pinhole_rig(ctx.scene),
        ctx.meas,
        segment.t,
        association,
        segment.state[-1],
        segment.covariance[-1],
        kinds == HIT,
        ctx.options,
    )
    backwards = np.where(np.isfinite(backwards), backwards, states)
    starts = [(states, kinds, seed_planes, True), (backwards, kinds, None, False)]
    # The fixed-lag smoother's track: each of its states was solved on a window around it, so
    # a wrong range or schedule in one stretch does not carry into the next.
    lagged = _lagged_states(ctx, segment, states)
    if lagged is not None:
        starts.append((lagged, kinds, None, False))
    always_tried = len(starts)
    depth_start = _depth_initial_states(ctx, segment, association)
    if depth_start is None:
        depth_start = _size_initial_states(ctx, segment, association)
    if depth_start is not None:
        starts += [(depth_start, kinds, seed_planes, True), (depth_start, kinds, None, False)]
    if segment.junctions:
        # A junction is where the filter lost the ball, not proof of a hit: the filter's own
        # states with no hit, the schedule free (a front-wall bounce seen nearly head-on looks
        # like a loss to the filter, and two hits would otherwise stand in for it).
        starts.append((states, np.zeros_like(kinds), None, False))
        # Each junction read the other way round: the later piece's settled states carried
        # back through the gap, as a bounce the filter missed, into the piece before it.
        starts.append((_back_filled(ctx, segment, states), np.zeros_like(kinds), None, False))
    # One flight through the best-pinned state: when the filter's range was wrong where depth
    # was missing, physics carries the range from where it was measured (across a junction too,
    # which may hide a missed bounce rather than a hit).
    anchor = _best_supported_state(ctx, association)
    if anchor is not None:
        starts.append((_propagated(ctx, states, segment.t, anchor), np.zeros_like(kinds), None, False))
    if segment.bounce_fill is not None:
        # The other reading of each junction: a bounce the filter missed, no hit.
        fill_states, fill_planes = segment.bounce_fill
        starts.append((fill_states, np.zeros_like(kinds), fill_planes[1:], True))
    robust, score, robust_cost = None, np.inf, np.inf
    first, consistent = 0, False
    while first < len(starts) and not consistent:
        # The starts always tried go together (with the next ones, up to a multiple of the pool's
        # width), the others a pool's width at a time: those solved past the first consistent one
        # are discarded, so the answer is the sequential one.
        width = worker_count()
        count = -(-always_tried // width) * width if first == 0 else width
        batch = starts[first : first + count]
        solved = _solve_all(
            [
                _job(problem, x, k, initial_planes=planes, keep_initial_planes=keep)
                for x, k, planes, keep in batch
            ]
        )
        for number, candidate in enumerate(solved, start=first):
            candidate_score, candidate_cost = _scored(problem, candidate)
            if candidate_score < score:
                robust, score, robust_cost = candidate, candidate_score, candidate_cost
            if number >= always_tried - 1 and _consistent(problem, robust_cost):
                consistent = True
                break
        first += count
    if np.sum(all_depth) < 5:
        origin = np.asarray(ctx.scene.translation)
        hits = np.where(robust.kinds == HIT, HIT, 0)
        jobs = []
        for scale in (0.6, 1.6):
            scaled = robust.states.copy()
            scaled[:, :3] = origin + scale * (scaled[:, :3] - origin)
            scaled[:, 3:] *= scale
            jobs.append(_job(problem, scaled, hits))
        for alternative in _solve_all(jobs):
            alternative_score, _ = _scored(problem, alternative)
            if alternative_score < score:
                robust, score = alternative, alternative_score
        robust, score = _contact_searched(ctx, segment, problem, contacts, robust, score)
    return robust, problem, all_depth, score


CONTACT_STARTS = 4
"""Contact hypotheses a depth-poor segment is solved from (the best, CONTACT_SEPARATION apart)."""
CONTACT_SEPARATION = 4
CONTACT_REFINED = 4
"""Of those solutions, how many best-scoring ones get their bounces shifted (``_shifted_bounces``)."""
CONTACT_MIN_GAIN = 4.0
"""χ² a contact reading must gain to replace the track: where a far wall's contact time is weakly
observed, two readings tie within a unit or two and the tie is no evidence."""


def _contact_searched(
    ctx: _Context,
    segment: FilteredSegment,
    problem: SegmentProblem,
    hypotheses: list[ContactHypothesis],
    robust: SegmentSolution,
    score: float,
) -> tuple[SegmentSolution, float]:
    """A depth-poor segment re-solved from flights through its likeliest plane contacts
    (``contacts.contact_hypotheses``, best first): a contact pins the range that the pixels leave
    free, and a track in the wrong basin (short of the wall, or slow and close to the camera)
    touches none."""
    chosen: list[ContactHypothesis] = []
    for hypothesis in hypotheses:
        if hypothesis.chi2_per_dof > CONTACT_MAX_CHI2_PER_DOF or len(chosen) == CONTACT_STARTS:
            break
        if all(
            c.plane != hypothesis.plane or abs(hypothesis.state - c.state) >= CONTACT_SEPARATION
            for c in chosen
        ):
            chosen.append(hypothesis)
    whole = (0, len(segment.t) - 1)
    trials = []
    for hypothesis in chosen:
        # The track's hits may be real (a rally) or stand-ins for missed bounces: both readings.
        pieces = {whole, _contact_piece(robust.kinds, hypothesis.state)}
        for piece in sorted(pieces):
            kinds = _contact_kinds(robust.kinds, piece)
            trials.append((_contact_flight(ctx, segment.t, robust.states, hypothesis, piece), kinds))
    candidates = _solve_all([_job(problem, start, kinds, continued=True) for start, kinds in trials])
    solved = [
        (_scored(problem, candidate)[0], candidate, kinds)
        for candidate, (_, kinds) in zip(candidates, trials, strict=True)
    ]
    solved.sort(key=lambda entry: entry[0])
    for _, candidate, kinds in solved[:CONTACT_REFINED]:
        candidate, candidate_score = _shifted_bounces(problem, candidate, kinds)
        if candidate_score < score - CONTACT_MIN_GAIN:
            robust, score = candidate, candidate_score
    return robust, score


CONTACT_MISS = 0.3
"""m: a track this far from a hypothesised contact's plane at its state does not touch it there."""
CONTACT_REACH_STATES = 20
CONTACT_REPAIRS = 8
"""Contacts a segment's track is re-solved through, of each kind (in depthless stretches; misplaced).
With the sensor's dropout, 4 left two of 40 rallies (seeds 0–19) without the lower-ranked contact
that repairs them (28.8 and 12.4 cm; 24.9 and 7.4 with 8), for 2 % more solved states."""
CONTACT_MAX_NEAR_DEPTHS = 3
"""A contact with this many depths within CONTACT_HALF_WINDOW states is not tried inside a segment:
the repair is for depthless stretches, and where depth pins the range a re-solve only costs time
(unless the track bounces on the same plane a few frames away: ``_bounce_misplaced``)."""


def _repair_by_contacts(
    ctx: _Context,
    problem: SegmentProblem,
    solution: SegmentSolution,
    hypotheses: list[ContactHypothesis],
) -> SegmentSolution:
    """Each likely plane contact (best first) the track misses in a depthless stretch, tried on a
    window around it: the window re-solved from the flight through the contact (no hit in its
    flight piece), its bounces shifted, and kept where the window and then the whole track score
    better.  A depthless stretch inside a segment with depth elsewhere has the same free range as
    a depth-poor segment.

    Where depths surround the contact it is tried only if the track bounces on the same plane a
    few frames away (``_bounce_misplaced``; CONTACT_REPAIRS of each kind): a far wall's depths are
    too loose to place its bounce (σ ≈ 0.6 m at 12 m), and a track that bounces two frames early
    sits tens of centimetres off on both sides of the wall, in a basin that shifting the bounce
    alone does not leave."""
    depth_state = problem.meas_state[problem.meas_has_depth]
    tried: list[int] = []
    tried_misplaced: list[int] = []
    touched: list[tuple[int, int]] = []  # (state, plane) of likelier contacts the track meets
    last = len(problem.t) - 1
    for hypothesis in hypotheses:
        if hypothesis.chi2_per_dof > CONTACT_MAX_CHI2_PER_DOF:
            break
        if len(tried) == CONTACT_REPAIRS and len(tried_misplaced) == CONTACT_REPAIRS:
            break
        k = hypothesis.state
        plane = ctx.surfaces.planes[hypothesis.plane]
        # Near the plane with a hit beside is not touching it: the hit may stand in for the bounce
        # (rendered scenario 2 seed 1: a hit 0.7 m short of the front wall, 22.3 → 9.6 cm).  Without
        # a hit, retrying a contact the track bounces a frame off helped the noise model (sensor
        # dropout: 8 of 120 runs better, 3 worse) but took two of 22 rendered clips into worse basins
        # (scenario 1 seed 0: 6.9 → 20.1 cm) for two better.
        beside = solution.kinds[max(0, k - CONTACT_SEPARATION) : k + CONTACT_SEPARATION + 1]
        hit_beside = bool(np.any(beside == HIT))
        if abs(float(solution.states[k, :3] @ plane.normal) - plane.offset) < CONTACT_MISS and not hit_beside:
            touched.append((k, hypothesis.plane))
            continue
        ranged = np.count_nonzero(np.abs(depth_state - k) <= CONTACT_HALF_WINDOW) >= CONTACT_MAX_NEAR_DEPTHS
        budget = tried_misplaced if ranged else tried
        if len(budget) == CONTACT_REPAIRS:
            continue
        agreeing = any(p == hypothesis.plane and abs(j - k) <= CONTACT_SEPARATION for j, p in touched)
        if ranged and (agreeing or not _bounce_misplaced(solution, k, hypothesis.plane)):
            continue  # depths around it pin the range, or a likelier contact agrees with the track
        if any(abs(k - other) < CONTACT_SEPARATION for other in (*tried, *tried_misplaced)):
            continue
        budget.append(k)
        a, b = max(0, k - CONTACT_REACH_STATES), min(last, k + CONTACT_REACH_STATES)
        windowed = _current_window(problem, solution, a, b)
        if windowed is None:
            continue
        local, _, current_job = windowed
        piece = _contact_piece(solution.kinds, k)
        trial_kinds = _contact_kinds(solution.kinds, piece)[a:b]
        start = _contact_flight(ctx, problem.t, solution.states, hypothesis, piece)[a : b + 1]
        current, trial = _solve_all([current_job, _job(local, start, trial_kinds, continued=True)])
        # Around a misplaced bounce only the bounces beside it are shifted: shifting every bounce in
        # the window cost scenario 3 about 40 % more time and repaired no more of 240 runs.
        trial, trial_score = _shifted_bounces(local, trial, trial_kinds, near=k - a if ranged else None)
        if trial_score > _scored(local, current)[0] - CONTACT_MIN_GAIN:
            continue
        plan = _HitPlan.start(solution)
        plan.splice(a, trial)
        plan.kinds[a:b] = trial.kinds
        solution = _with_hits(problem, solution, plan)
    return solution


def _bounce_misplaced(solution: SegmentSolution, k: int, plane: int) -> bool:
    """Whether the track bounces on ``plane`` 2 to CONTACT_SEPARATION intervals from interval k
    and not in k or next to it (there the two contacts agree within a frame)."""
    bounces = np.flatnonzero((solution.kinds == BOUNCE) & (solution.planes == plane))
    apart = np.abs(bounces - k)
    return bool(np.any(apart <= CONTACT_SEPARATION) and not np.any(apart <= 1))


def _segment_contacts(
    ctx: _Context, segment: FilteredSegment, association: np.ndarray
) -> list[ContactHypothesis]:
    rows = np.flatnonzero(association >= 0)
    m = association[rows]
    # The detections of the track's frames it did not take (the filter may have gated out those
    # beside a bounce it mispredicted) anchor contacts too.
    first = int(segment.frame[0])
    state = ctx.meas.frame - first
    inside = (state >= 0) & (state < len(segment.t))
    inside[inside] &= association[state[inside]] < 0
    spare = np.flatnonzero(inside)
    return contact_hypotheses(
        pinhole_rig(ctx.scene),
        ctx.surfaces,
        np.asarray(ctx.scene.gravity),
        segment.t,
        rows,
        ctx.meas.uv[m],
        ctx.meas.pixel_sigma[m],
        ballistic_model(ctx.scene, ctx.options).drag,
        unassociated_state=state[spare],
        unassociated_uv=ctx.meas.uv[spare],
    )


def _contact_piece(kinds: np.ndarray, k: int) -> tuple[int, int]:
    """The states (first, last) of the flight piece around the contact after state k: up to the
    nearest racquet hit on either side.  A hit within CONTACT_SEPARATION intervals of the contact
    gives way to it (a filter that lost the ball at a wall leaves a hit standing in for the
    bounce)."""
    hits = np.flatnonzero(kinds == HIT)
    hits = hits[np.abs(hits - k) >= CONTACT_SEPARATION]
    return int(max(hits[hits < k] + 1, default=0)), int(min(hits[hits > k], default=kinds.size))


def _contact_kinds(kinds: np.ndarray, piece: tuple[int, int]) -> np.ndarray:
    """The hits outside the contact's piece kept, none inside it."""
    kept = np.where(kinds == HIT, HIT, 0)
    kept[piece[0] : piece[1]] = 0
    return kept


def _contact_flight(
    ctx: _Context,
    t: np.ndarray,
    states: np.ndarray,
    hypothesis: ContactHypothesis,
    piece: tuple[int, int],
) -> np.ndarray:
    """``states`` with the piece (first, last state) replaced by one flight through the contact:
    arriving with its incoming velocity at the state before it, leaving with the bounced one from
    the state after, carried on through the motion and bounce model (gravity alone over the
    fraction of a frame to the contact)."""
    k = hypothesis.state
    first, last = piece
    gravity = np.asarray(ctx.scene.gravity)

    def from_contact(velocity: np.ndarray, dt: float) -> np.ndarray:
        return np.concatenate(
            [hypothesis.position + velocity * dt + 0.5 * gravity * dt**2, velocity + gravity * dt]
        )

    through = states.copy()
    flight = states.copy()
    if k + 1 <= last:
        through[k + 1] = from_contact(hypothesis.velocity_out, float(t[k + 1] - hypothesis.time))
        flight[k + 1 : last + 1] = _propagated(ctx, through, t, k + 1)[k + 1 : last + 1]
    through[k] = from_contact(hypothesis.velocity_in, float(t[k] - hypothesis.time))
    flight[first : k + 1] = _propagated(ctx, through, t, k)[first : k + 1]
    return flight


BOUNCE_SHIFTS = (-2, -1, 1, 2)


def _shifted_bounces(
    problem: SegmentProblem, solution: SegmentSolution, kinds: np.ndarray, near: int | None = None
) -> tuple[SegmentSolution, float]:
    """Each bounce (with ``near``: each within CONTACT_SEPARATION intervals of interval ``near``)
    moved up to two intervals either way, kept where the track then scores better.

    The solver moves a bounce to a neighbouring interval only while the contact drifts there; a
    start far from the track can leave a wall contact a few frames off with the flight bent
    around it, which no single step undoes."""
    best, best_score = solution, _scored(problem, solution)[0]
    for interval in np.flatnonzero(solution.planes != NO_PLANE):
        if best.planes[interval] == NO_PLANE:
            continue
        if near is not None and abs(interval - near) > CONTACT_SEPARATION:
            continue
        moved, moved_score = None, best_score
        jobs = []
        for shift in BOUNCE_SHIFTS:
            target = interval + shift
            if not 0 <= target < best.planes.size or best.planes[target] != NO_PLANE or kinds[target] == HIT:
                continue
            planes = best.planes.copy()
            planes[target], planes[interval] = planes[interval], NO_PLANE
            jobs.append(_job(problem, best.states, kinds, initial_planes=planes, keep_initial_planes=True))
        for trial in _solve_all(jobs):
            trial_score = _scored(problem, trial)[0]
            if trial_score < moved_score:
                moved, moved_score = trial, trial_score
        if moved is not None:
            best, best_score = moved, moved_score
    return best, best_score


ONLINE_START_LAG = 0.5


def _lagged_states(ctx: _Context, segment: FilteredSegment, states: np.ndarray) -> np.ndarray | None:
    """The online smoother's states at the segment's frames (the filter's where it has none)."""
    lagged = ctx.online.result() if ctx.online is not None else None
    if lagged is None or not len(lagged):
        return None
    rows = lagged.status != "forecast"
    frames = lagged.frame[rows]
    order = np.argsort(frames, kind="stable")
    frames = frames[order]
    found = np.searchsorted(frames, segment.frame)
    found = np.clip(found, 0, frames.size - 1)
    hit = frames[found] == segment.frame
    if np.mean(hit) < 0.5:
        return None
    online = np.column_stack([lagged.position[rows][order], lagged.velocity[rows][order]])
    out = states.copy()
    out[hit] = online[found[hit]]
    return out


def _truncated_cost(problem: SegmentProblem, solution: SegmentSolution) -> float:
    """Gaussian cost with each measurement term capped at its gate (an outlier costs the gate)."""
    options = problem.options
    residual, _ = pixel_depth_residual(problem.rig, solution.states[problem.meas_state], problem.meas_uvd)
    whitened = residual / problem.meas_sigma
    pixel = np.minimum(whitened[:, 0] ** 2 + whitened[:, 1] ** 2, options.gate_pixel)
    depth = np.where(problem.meas_has_depth, np.minimum(whitened[:, 2] ** 2, options.gate_depth), 0.0)
    return float(np.sum(pixel) + np.sum(depth) + np.sum(solution.motion_chi2))


def _depth_initial_states(
    ctx: _Context, segment: FilteredSegment, association: np.ndarray
) -> np.ndarray | None:
    """States from the associated detections' own 3D points: a running median over 7 frames
    (robust to bled depths), gaps interpolated, velocity by central differences."""
    rows, points = _depth_points(ctx, association)
    if rows.size < 5:
        return None
    half = 3
    smoothed = np.array(
        [np.median(points[max(0, i - half) : i + half + 1], axis=0) for i in range(rows.size)]
    )
    t = segment.t
    position = np.column_stack([np.interp(t, t[rows], smoothed[:, k]) for k in range(3)])
    velocity = np.gradient(position, t, axis=0) if t.size > 1 else np.zeros_like(position)
    return np.column_stack([position, velocity])


def _size_initial_states(
    ctx: _Context, segment: FilteredSegment, association: np.ndarray
) -> np.ndarray | None:
    """States from the ranges the boxes' sizes imply (Z ≈ f·2r / smaller side), smoothed."""
    meas = ctx.meas
    if meas.box_min is None:
        return None
    rows = np.flatnonzero(association >= 0)
    rows = rows[np.isfinite(meas.box_min[association[rows]]) & (meas.box_min[association[rows]] > 0)]
    if rows.size < 5:
        return None
    m = association[rows]
    focal = 0.5 * (ctx.scene.camera.fx + ctx.scene.camera.fy)
    z = focal * 2.0 * ctx.scene.ball.radius / meas.box_min[m]
    half = 3
    z = np.array([np.median(z[max(0, i - half) : i + half + 1]) for i in range(rows.size)])
    points = unproject(ctx.scene, meas.uv[m, 0], meas.uv[m, 1], z)
    t = segment.t
    position = np.column_stack([np.interp(t, t[rows], points[:, k]) for k in range(3)])
    velocity = np.gradient(position, t, axis=0) if t.size > 1 else np.zeros_like(position)
    return np.column_stack([position, velocity])


END_CHECK_MEASUREMENTS = 2
END_WINDOW_MEASUREMENTS = 14


def _verify_ends(
    ctx: _Context,
    segment: FilteredSegment,
    association: np.ndarray,
    depth_used: np.ndarray,
    solution: SegmentSolution,
) -> tuple[np.ndarray, np.ndarray]:
    """Re-test the outermost detections of a track against the track *without* them.

    At a track's ends a wrong detection (clutter confirmed with the ball) has the state to
    itself: the solution passes through it and even its leave-one-out residual looks small,
    because the range of a lone pixel is free.  So each end is solved again on a window
    without its outermost detections, and those are gated against that prediction.
    """
    association, depth_used = association.copy(), depth_used.copy()
    rig = pinhole_rig(ctx.scene)
    for side in (0, 1):
        measured = np.flatnonzero(association >= 0)
        if measured.size < END_CHECK_MEASUREMENTS + 5:
            continue
        span = min(measured.size, END_WINDOW_MEASUREMENTS)
        if side == 0:
            ends = measured[:END_CHECK_MEASUREMENTS]
            a, b = 0, int(measured[span - 1])
        else:
            ends = measured[-END_CHECK_MEASUREMENTS:]
            a, b = int(measured[-span]), len(segment.t) - 1
        trial = association.copy()
        trial[ends] = -1
        local = window_problem(_problem(ctx, segment, trial, depth_used), a, b)
        if local is None:
            continue
        # Start the window from the track as the remaining detections see it: the states beyond
        # the kept detections are the kept end state propagated outwards (no bounce), since the
        # solution there was shaped by the detections under test.
        states = solution.states[a : b + 1].copy()
        planes = solution.planes[a:b].copy()
        model = ballistic_model(ctx.scene, ctx.options, drag=solution.drag)
        keep = measured[END_CHECK_MEASUREMENTS] if side == 0 else measured[-END_CHECK_MEASUREMENTS - 1]
        outer = np.arange(a, keep) if side == 0 else np.arange(keep + 1, b + 1)
        if outer.size:
            dt = segment.t[outer] - segment.t[keep]
            states[outer - a] = model.propagate(np.repeat(solution.states[keep][None], outer.size, 0), dt)
            # Intervals leaving the outer states (start side) or entering them (end side).
            intervals = outer - a - (1 if side == 1 else 0)
            planes[np.clip(intervals, 0, planes.size - 1)] = NO_PLANE
        check = solve_segment(local, states, solution.kinds[a:b], initial_planes=planes)
        for state in ends:
            innov = candidate_innovations(
                rig,
                check.states[state - a],
                check.covariances[state - a],
                ctx.meas,
                np.array([association[state]]),
            )
            if innov.pixel_distance2[0] > ctx.options.gate_pixel:
                association[state], depth_used[state] = -1, False
    return association, depth_used


def _smooth_segment_oracle(ctx: _Context, segment: FilteredSegment, oracle: Oracle) -> _SegmentResult:
    """The graph with the true events fixed and only true detections: the floor we measure against."""
    kinds = np.zeros(len(segment.t) - 1, dtype=int)
    planes = np.full(kinds.shape, NO_PLANE)
    for time, name in oracle.events:
        interval = int(np.searchsorted(segment.t, time)) - 1
        if not 0 <= interval < kinds.size:
            continue
        if name in ctx.surfaces.names:
            kinds[interval], planes[interval] = BOUNCE, ctx.surfaces.names.index(name)
        else:
            kinds[interval], planes[interval] = HIT, NO_PLANE
    association = segment.association.copy()
    depth_used = np.zeros(association.shape, dtype=bool)
    chosen = association >= 0
    depth_used[chosen] = np.isfinite(ctx.meas.depth[association[chosen]])
    # Every true detection in the span is used, also those the filter missed.
    index = np.flatnonzero((ctx.meas.frame >= segment.frame[0]) & (ctx.meas.frame <= segment.frame[-1]))
    state = ctx.meas.frame[index] - segment.frame[0]
    association[state] = index
    depth_used[state] = np.isfinite(ctx.meas.depth[index])
    problem = _problem(ctx, segment, association, depth_used)
    # True bounces seed the schedule, which stays free to follow the contact (two contacts in
    # one frame interval are one interval here); true hits are fixed.
    solution = _final_solve(problem, solve_segment(problem, segment.state, kinds, initial_planes=planes))
    _, _, index, distance2, _ = _reassociate(ctx, segment, solution, association, depth_used)
    # The oracle's verdicts are the truth's: every row it was given is accepted.
    return _SegmentResult(
        solution, association, depth_used, index, distance2, np.full(index.size, "", dtype=object)
    )


def _reassociate(
    ctx: _Context,
    segment: FilteredSegment,
    solution: SegmentSolution,
    association: np.ndarray,
    depth_used: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Score every candidate in the span against the smoothed track; keep the best one per frame.

    A candidate that is part of the solution is scored by its leave-one-out distance, the others
    by their innovation against the smoothed state: both are χ² under the model.
    """
    meas, options = ctx.meas, ctx.options
    first, last = int(segment.frame[0]), int(segment.frame[-1])
    index = np.flatnonzero((meas.frame >= first) & (meas.frame <= last))
    state = meas.frame[index] - first
    x = solution.states[state]
    # Without covariances (the robust pass) candidates are scored by their measurement noise alone.
    P = solution.covariances[state] if solution.covariances is not None else np.zeros((index.size, 6, 6))
    has_depth = np.isfinite(meas.depth[index])
    measured = np.column_stack([meas.uv[index], np.nan_to_num(meas.depth[index], nan=0.0)])
    residual, H = pixel_depth_residual(pinhole_rig(ctx.scene), x, measured)
    R = np.zeros((index.size, 3, 3))
    R[:, 0, 0] = R[:, 1, 1] = meas.pixel_sigma[index] ** 2
    R[:, 2, 2] = np.where(has_depth, meas.depth_sigma[index] ** 2, 1.0)
    HPHt = H @ P @ np.swapaxes(H, 1, 2)
    included = association[state] == index
    included_depth = included & depth_used[state]
    # Innovation covariance for candidates outside the solution, residual covariance inside it.
    S = R + HPHt
    pixel_cov = np.where(
        included[:, None, None], _positive(R[:, :2, :2] - HPHt[:, :2, :2], R[:, :2, :2]), S[:, :2, :2]
    )
    pixel_d2 = _quad(residual[:, :2], pixel_cov)
    depth_var = np.where(
        included_depth, np.maximum(R[:, 2, 2] - HPHt[:, 2, 2], 1e-3 * R[:, 2, 2]), S[:, 2, 2]
    )
    depth_d2 = np.where(has_depth, residual[:, 2] ** 2 / depth_var, np.nan)
    # A depth that sits on the court surface behind the ball while the track is clearly in front
    # of that surface is the stereo matcher seeing through the ball: drop it whatever its χ².
    predicted_depth = measured[:, 2] + residual[:, 2]
    background = meas.background[index] if meas.background is not None else np.full(index.size, np.nan)
    depth_sigma = np.sqrt(R[:, 2, 2])
    on_background = np.abs(measured[:, 2] - background) < np.maximum(2.0 * depth_sigma, 0.05)
    in_front = (background - predicted_depth) > 3.0 * np.sqrt(np.maximum(S[:, 2, 2], 1e-12))
    bleed_like = has_depth & on_background & in_front
    # Elsewhere (a player's body, a ball too small for the matcher) the bleed lies between the ball
    # and the plane behind: the two-component test on the leave-one-out residual.
    loo_scale = np.where(included_depth, R[:, 2, 2] / depth_var, 1.0)
    behind_plane = np.where(np.isfinite(background), background, NO_BACKGROUND_DEPTH) - predicted_depth
    bleed_like |= has_depth & bleed_more_likely(
        -residual[:, 2] * loo_scale, depth_var * loo_scale**2, behind_plane, options.depth_bleed_rate
    )
    joint_d2 = pixel_d2.copy()
    both = has_depth
    if np.any(both):
        joint_cov = np.where(
            included_depth[both, None, None], _positive(R[both] - HPHt[both], R[both]), S[both]
        )
        joint_d2[both] = _quad(residual[both], joint_cov)

    new_association = np.full_like(association, -1)
    new_depth = np.zeros_like(depth_used)
    reason = np.full(index.size, "gate", dtype=object)
    inside = pixel_d2 <= options.gate_pixel_track
    order = np.lexsort((pixel_d2, state))
    taken = np.zeros(state.max() + 1 if state.size else 0, dtype=bool)
    for k in order:
        if not inside[k]:
            continue
        s = state[k]
        if taken[s]:
            reason[k] = "other_candidate"
            continue
        taken[s] = True
        new_association[s] = index[k]
        new_depth[s] = bool(has_depth[k] and depth_d2[k] <= options.gate_depth and not bleed_like[k])
        reason[k] = ""
    return new_association, new_depth, index, joint_d2, reason


def _positive(covariance: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Clamp the eigenvalues of R − HPHᵀ from below (a measurement that fixes its state alone
    leaves ≈0 there, and round-off can make it slightly negative)."""
    values, vectors = np.linalg.eigh(covariance)
    floor = 1e-3 * np.einsum("nii->n", reference)[:, None] / reference.shape[-1]
    values = np.maximum(values, floor)
    return vectors @ (values[..., None] * np.swapaxes(vectors, -1, -2))


def _quad(residual: np.ndarray, cov: np.ndarray) -> np.ndarray:
    return np.einsum("ni,ni->n", residual, np.linalg.solve(cov, residual[..., None])[..., 0])


JUNCTION_COARSE_TRIALS = 4


def _best_hit_interval(
    local: SegmentProblem,
    states: np.ndarray,
    kinds: np.ndarray,
    planes: np.ndarray,
    first: int,
    last: int,
    carried_back: Callable[[int], np.ndarray],
) -> tuple[int, SegmentSolution]:
    """The interval in [first, last] where one hit explains the window best, and that window's
    solution: coarse to fine, since the cost varies smoothly with the hit's place across a gap.

    ``carried_back(interval)`` is a second start for each place: the states after
    the hit replaced by the later piece carried back to it through the bounce model (a hit just
    before a wall bounce leaves a gap the straight fill cannot explain).
    """
    solved: dict[int, SegmentSolution] = {}

    def solve(intervals: range) -> None:
        """Each interval's window solved from both starts (in parallel), the better one kept."""
        new = [interval for interval in intervals if interval not in solved]
        jobs = []
        for interval in new:
            trial_kinds, trial_planes = kinds.copy(), planes.copy()
            trial_kinds[interval], trial_planes[interval] = HIT, NO_PLANE
            jobs.append(_job(local, states, trial_kinds, initial_planes=trial_planes))
            jobs.append(_job(local, carried_back(interval), trial_kinds))
        results = _solve_all(jobs)
        for index, interval in enumerate(new):
            own, other = results[2 * index], results[2 * index + 1]
            solved[interval] = other if other.chi2 < own.chi2 else own

    def cost(interval: int) -> float:
        return solved[interval].chi2

    stride = max(1, (last - first + 1) // JUNCTION_COARSE_TRIALS)
    coarse_range = range(first, last + 1, stride)
    solve(coarse_range)
    coarse = min(coarse_range, key=cost)
    fine_range = range(max(first, coarse - stride + 1), min(last, coarse + stride - 1) + 1)
    solve(fine_range)
    fine = min(fine_range, key=cost)
    return fine, solved[fine]


@dataclass
class _HitPlan:
    """Hits decided by local window solves, with those windows' solutions spliced into the track
    (a whole-track re-solve from the old states would start far from the new optimum)."""

    kinds: np.ndarray
    states: np.ndarray
    planes: np.ndarray

    @classmethod
    def start(cls, solution: SegmentSolution) -> _HitPlan:
        return cls(solution.kinds.copy(), solution.states.copy(), solution.planes.copy())

    def splice(self, a: int, window: SegmentSolution) -> None:
        self.states[a : a + window.states.shape[0]] = window.states
        self.planes[a : a + window.planes.shape[0]] = window.planes
        hits = np.flatnonzero(window.kinds == HIT) + a
        self.kinds[hits], self.planes[hits] = HIT, NO_PLANE


def _place_junction_hits(
    problem: SegmentProblem,
    solution: SegmentSolution,
    junctions: tuple[tuple[int, int], ...],
    bounce_fill: tuple[np.ndarray, np.ndarray] | None,
    ctx: _Context,
) -> _HitPlan:
    """Move each junction's hit to the interval of the gap that explains the data best
    (local window solves); drop it where no hit beats the BIC penalty.

    The no-hit reading is also solved from ``bounce_fill`` (the earlier piece carried through
    the gap with the bounce the filter missed): from the hit's own states a window rarely finds
    a contact many frames away, and a whole-track start cannot decide each junction alone.
    """
    plan = _HitPlan.start(solution)
    kinds = plan.kinds
    penalty = _hit_penalty(problem)
    for first, last in junctions:
        kinds[first : last + 1] = np.where(kinds[first : last + 1] == HIT, 0, kinds[first : last + 1])
        a, b, local = _trial_window(problem, first, last)
        if local is None:
            continue
        planes = plan.planes[a:b].copy()
        window_states = plan.states[a : b + 1].copy()
        readings = [_job(local, window_states, kinds[a:b], initial_planes=planes)]
        if bounce_fill is not None:
            fill_states, fill_planes = bounce_fill
            readings.append(
                _job(
                    local,
                    fill_states[a : b + 1],
                    kinds[a:b],
                    initial_planes=fill_planes[a + 1 : b + 1],
                    keep_initial_planes=True,
                )
            )
        base, *filled = _solve_all(readings)
        if filled and filled[0].chi2 < base.chi2:
            base = filled[0]
        settled = min(last + 1 + SETTLE_FRAMES, b)

        def carried_back(interval: int, a: int = a, b: int = b, settled: int = settled) -> np.ndarray:
            trial = plan.states[a : b + 1].copy()
            start = a + interval + 1
            if start < settled:
                span = slice(start, settled + 1)
                trial[start - a : settled + 1 - a] = _propagated(ctx, plan.states[span], problem.t[span], -1)
            return trial

        _, best = _best_hit_interval(
            local, window_states, kinds[a:b], planes, first - a, last - a, carried_back
        )
        plan.splice(a, best if best.chi2 < base.chi2 - penalty else base)
    return plan


COAST_RUN_MIN = 4
"""Candidates (none more than a frame apart) inside a stretch the filter coasted through that are
tried as the ball (``_take_coasted_runs``): a velocity kick and a free bounce schedule thread
nearly any three detections, clutter among them too (scratch, seeds 10-19 at 60 frames/s with the
sensor's dropout: 3 took rally 19 from 6.2 to 17.3 cm with two false positives of three)."""
COAST_RUN_DEPTHS = 2
"""Depths a coasted run needs among its candidates to be tried: without range evidence of its own
a depthless run can be put anywhere along its rays (mcf4ball's real depthless camera 5: 289 fewer
detections kept, 279 more of them that other cameras saw rejected as not ballistic)."""
COAST_SETTLED = 2 * SETTLE_FRAMES
"""Associated states a track has before a coast for its run to be tried: a hit needs the flight
before it settled (a young track's coast is its start still converging)."""


def _coasted_runs(
    ctx: _Context, segment: FilteredSegment, association: np.ndarray
) -> list[tuple[int, int, int, int, np.ndarray]]:
    """(first state of the coast, the first state after it, first and last state of the run, the
    run's candidates (−1 where a frame has none)) of each run of ≥ COAST_RUN_MIN candidates, none
    more than one frame apart and ≥ COAST_RUN_DEPTHS of them with a depth, inside a coast of the
    track (a stretch without an associated candidate between two with one); each frame's most
    confident candidate stands for it."""
    meas = ctx.meas
    first = int(segment.frame[0])
    states = len(segment.t)
    index = np.flatnonzero((meas.frame >= first) & (meas.frame <= int(segment.frame[-1])))
    best = np.full(states, -1)
    for row in index[np.argsort(-meas.conf[index], kind="stable")]:
        if best[meas.frame[row] - first] < 0:
            best[meas.frame[row] - first] = row
    runs = []
    coasting = association < 0
    starts = np.flatnonzero(coasting & ~np.r_[True, coasting[:-1]])
    for start in starts:
        stop = start + int(np.argmin(np.r_[coasting[start:], False]))
        if stop >= states or np.sum(~coasting[:start]) < COAST_SETTLED:
            continue  # the track's end, or its head (not yet settled: no flight to change)
        state = start
        while state < stop:
            if best[state] < 0:
                state += 1
                continue
            run_start = run_end = state
            # A frame without a candidate does not end the run (a detector misses the odd frame).
            while state < stop and (best[state] >= 0 or (state + 1 < stop and best[state + 1] >= 0)):
                run_end = state if best[state] >= 0 else run_end
                state += 1
            run = best[run_start : run_end + 1]
            depths = np.sum(np.isfinite(meas.depth[run[run >= 0]]))
            if np.sum(run >= 0) >= COAST_RUN_MIN and depths >= COAST_RUN_DEPTHS:
                runs.append((int(start), int(stop), run_start, run_end, best[run_start : run_end + 1].copy()))
    return runs


def _take_coasted_runs(
    ctx: _Context,
    segment: FilteredSegment,
    problem: SegmentProblem,
    solution: SegmentSolution,
    association: np.ndarray,
    depth_used: np.ndarray,
) -> tuple[SegmentSolution, SegmentProblem, np.ndarray, np.ndarray]:
    """Try each coasted run of candidates as the ball, after a hit where the coast began.

    The filter coasts where it lost the ball to a velocity change it could not predict (a
    racquet hit a frame or two before a wall bounce, at 30 frames/s), and the detections it
    coasted past are never in the graph: no residual points at the hit, and the smoothed track
    through the coast is too far from them for the re-association to take them.  Each run is
    tried on a local window with a hit in each interval from the coast's start to the run's, and
    with none, from the flight after the coast carried back through the bounce model; it is taken
    when the window's truncated χ² with the run's candidates (each left out costs its gate, so
    both readings are scored on the same candidates) and the hit's BIC penalty falls, and the
    whole track re-solved from it keeps the gain (``_with_hits``).
    """
    for coast, coast_end, run_start, run_end, candidates in _coasted_runs(ctx, segment, association):
        trial_association, trial_depth = association.copy(), depth_used.copy()
        trial_association[run_start : run_end + 1] = candidates
        trial_depth[run_start : run_end + 1] = (candidates >= 0) & np.isfinite(ctx.meas.depth[candidates])
        trial_problem = _problem(ctx, segment, trial_association, trial_depth, problem.robust_scale)
        first = max(coast - 1, 0)
        a, b, local = _trial_window(trial_problem, first, run_end)
        _, _, base_local = _trial_window(problem, first, run_end)
        if local is None or base_local is None:
            continue
        jobs = [
            _job(
                base_local,
                solution.states[a : b + 1],
                solution.kinds[a:b],
                initial_planes=solution.planes[a:b],
            )
        ]
        settled = min(coast_end + SETTLE_FRAMES, b)
        # The hit tried replaces any the track put inside the coast (two kicks a few frames apart
        # are a free position jump, HIT_SEPARATION).
        cleared = solution.kinds.copy()
        inside = cleared[first:coast_end]
        inside[inside == HIT] = MOTION
        # The flight after the coast carried back through the bounce model to each interval the
        # hit may lie in (the run may hold a contact, a wall just after the hit, that no line
        # through it has), and to the coast's start with no hit: contacts the filter missed.
        for interval in [None, *range(first, run_start)]:
            kinds = cleared[a:b].copy()
            if interval is not None:
                kinds[interval - a] = HIT
            carried = solution.states[a : b + 1].copy()
            span = slice((first if interval is None else interval) + 1, settled + 1)
            carried[span.start - a : span.stop - a] = _propagated(
                ctx, solution.states[span], segment.t[span], -1
            )
            jobs.append(_job(local, carried, kinds))
        base, *trials = _solve_all(jobs)
        best = min(trials, key=lambda trial: _scored(local, trial)[0])
        if _scored(local, best)[0] >= _scored(local, base)[0]:
            continue
        plan = _HitPlan(cleared, solution.states.copy(), solution.planes.copy())
        plan.splice(a, best)
        taken = _with_hits(trial_problem, solution, plan)
        if taken is not solution:
            solution, problem, association, depth_used = taken, trial_problem, trial_association, trial_depth
    return solution, problem, association, depth_used


def _hit_candidates(problem: SegmentProblem, solution: SegmentSolution) -> list[int]:
    """Intervals where a velocity change may hide, most suspicious first.

    Two symptoms: a whitened motion residual beyond the χ²(6) quantile, and the start of a run
    of measurements the (robust) solution no longer explains.
    """
    options = problem.options
    chi2_interval = solution.motion_chi2
    peaks = [int(i) for i in np.argsort(-chi2_interval) if chi2_interval[i] >= options.hit_test_threshold]
    residual, _ = pixel_depth_residual(problem.rig, solution.states[problem.meas_state], problem.meas_uvd)
    pixel_d2 = (residual[:, 0] ** 2 + residual[:, 1] ** 2) / problem.meas_sigma[:, 0] ** 2
    outlying = pixel_d2 > options.gate_pixel
    run_starts = np.flatnonzero(outlying & ~np.r_[False, outlying[:-1]])
    run_peaks = []
    for start in run_starts:
        length = int(np.argmin(np.r_[outlying[start:], False]))
        if length >= 2 and start > 0:
            # The change happened between the last explained measurement and this one.
            run_peaks.append((length, int(problem.meas_state[start]) - 1))
    run_peaks.sort(reverse=True)
    ordered = [interval for _, interval in run_peaks] + peaks
    seen: set[int] = set()
    return [i for i in ordered if not (i in seen or seen.add(i)) and 0 <= i < chi2_interval.size]


HIT_SEPARATION = 3
"""Intervals either side of a hit where the search places no other."""


def _search_hits(problem: SegmentProblem, solution: SegmentSolution) -> _HitPlan:
    """Insert velocity-free intervals where the data demand it (BIC on the local cost drop).

    Each candidate is tested on a local window around it (with a hit at it or a neighbour),
    and accepted when the drop in cost beats the BIC penalty of 3 extra velocity parameters.
    """
    plan = _HitPlan.start(solution)
    kinds = plan.kinds
    kinds[kinds == BOUNCE] = 0
    penalty = _hit_penalty(problem)
    blocked = np.zeros(kinds.shape, dtype=bool)
    for hit in np.flatnonzero(kinds == HIT):
        # Two velocity kicks a few frames apart are a free position jump, not two hits.
        blocked[max(0, hit - HIT_SEPARATION) : hit + HIT_SEPARATION + 1] = True
    for tested, peak in enumerate(_hit_candidates(problem, solution)):
        if tested >= 40:
            break
        if blocked[peak]:
            continue
        a, b, local = _trial_window(problem, peak, peak)
        if local is None:
            continue
        base = solve_segment(
            local, plan.states[a : b + 1], kinds[a:b], initial_planes=plan.planes[a:b], with_covariance=False
        )
        best: SegmentSolution | None = None
        intervals = [i for i in range(peak - 2, peak + 2) if a <= i < b and kinds[i] != HIT]
        for trial in _solve_all([_hit_job(local, base, kinds[a:b], i - a) for i in intervals]):
            if best is None or trial.chi2 < best.chi2:
                best = trial
        if best is not None and base.chi2 - best.chi2 > penalty:
            interval = int(np.flatnonzero((best.kinds == HIT) & (kinds[a:b] != HIT))[0]) + a
            plan.splice(a, best)
            blocked[max(0, interval - HIT_SEPARATION) : interval + HIT_SEPARATION + 1] = True
        else:
            blocked[peak] = True
    return plan


def _shift_hits(problem: SegmentProblem, solution: SegmentSolution) -> _HitPlan:
    """Move each hit to the neighbouring interval where the local window explains the data
    better (same parameter count, so the lower cost decides; no penalty).

    A hit is placed by its candidate's peak, by a junction's gap or by the search before the
    hits around it settled; one interval late, the ball's first detections after it lie on the
    wrong flight, and the re-association drops them.
    """
    plan = _HitPlan.start(solution)
    kinds = plan.kinds
    kinds[kinds == BOUNCE] = 0
    for hit in np.flatnonzero(kinds == HIT):
        a, b, local = _trial_window(problem, hit, hit)
        if local is None:
            continue
        current = solve_segment(
            local, plan.states[a : b + 1], kinds[a:b], initial_planes=plan.planes[a:b], with_covariance=False
        )
        best, best_interval = current, hit
        without = kinds[a:b].copy()
        without[hit - a] = 0
        intervals = [i for i in (hit - 1, hit + 1) if a <= i < b and kinds[i] != HIT]
        trials = _solve_all([_hit_job(local, current, without, i - a) for i in intervals])
        for interval, trial in zip(intervals, trials, strict=True):
            if trial.chi2 < best.chi2:
                best, best_interval = trial, interval
        if best_interval != hit:
            kinds[hit] = 0
            plan.splice(a, best)
    return plan


_SolveJob = tuple[SegmentProblem, np.ndarray, "np.ndarray | None", dict[str, object]]


def _job(
    problem: SegmentProblem, states: np.ndarray, kinds: np.ndarray | None, **options: object
) -> _SolveJob:
    """One ``solve_segment`` call as data (without covariances unless asked), for ``_solve_all``."""
    return problem, states, kinds, {"with_covariance": False, **options}


def _solve_job(
    problem: SegmentProblem, states: np.ndarray, kinds: np.ndarray | None, options: dict[str, object]
) -> SegmentSolution:
    """``solve_segment``; with ``continued`` (a start metres from the track, which needs more
    iterations than one solve allows) continued once from where it stopped."""
    options = dict(options)
    continued = bool(options.pop("continued", False))
    solution = solve_segment(problem, states, kinds, **options)  # type: ignore[arg-type]
    if continued:
        solution = solve_segment(
            problem, solution.states, kinds, initial_planes=solution.planes, with_covariance=False
        )
    return solution


def _solve_all(jobs: list[_SolveJob]) -> list[SegmentSolution]:
    """Independent solves, in job order, on the worker pool's processes (:mod:`parallel`)."""
    return parallel_map(_solve_job, jobs)


def _hit_job(local: SegmentProblem, start: SegmentSolution, kinds: np.ndarray, interval: int) -> _SolveJob:
    """The window ``local`` solved from ``start`` with its interval kinds ``kinds`` and a hit at
    ``interval`` (window-relative)."""
    trial_kinds = kinds.copy()
    trial_kinds[interval] = HIT
    trial_planes = start.planes.copy()
    trial_planes[interval] = NO_PLANE
    return _job(local, start.states, trial_kinds, initial_planes=trial_planes)


def _prune_hits(problem: SegmentProblem, solution: SegmentSolution, ctx: _Context) -> _HitPlan:
    """Take out the hits the data no longer need (backward elimination, BIC on a local window).

    Hits come from filter junctions and from a greedy search, each decided before the others'
    neighbours settled; once the track has, a hit whose window explains the data within the BIC
    penalty without it was standing in for a bounce or a range the track now has right.
    """
    plan = _HitPlan.start(solution)
    kinds = plan.kinds
    kinds[kinds == BOUNCE] = 0
    penalty = _hit_penalty(problem)
    residual, _ = pixel_depth_residual(problem.rig, solution.states[problem.meas_state], problem.meas_uvd)
    pixel_d2 = np.sum((residual[:, :2] / problem.meas_sigma[:, :2]) ** 2, axis=1)
    explained = problem.meas_state[pixel_d2 <= problem.options.gate_pixel]
    for hit in np.flatnonzero(kinds == HIT):
        a, b, local = _trial_window(problem, hit, hit)
        if local is None:
            continue
        states, planes = plan.states[a : b + 1], plan.planes[a:b]
        trial_kinds = kinds[a:b].copy()
        trial_kinds[hit - a] = 0
        window_solves = [
            _job(local, states, kinds[a:b], initial_planes=planes),
            _job(local, states, trial_kinds, initial_planes=planes),
        ]
        # The states around a hit were shaped by it: where it stands in for a bounce (or a range)
        # the track got wrong, the no-hit reading is only found from one side carried across.
        # A flight carried across starts further from its optimum than the hit's own states: it
        # gets the full iteration count.
        converged = window_problem(problem, a, b)
        tried: list[np.ndarray] = []
        for forward, bounded in ((True, False), (False, False), (True, True), (False, True)):
            carried = _carried_across(
                ctx, problem.t, plan.states, kinds, (a, b), hit, (forward, bounded), explained
            )
            if any(np.array_equal(carried, earlier) for earlier in tried):
                continue  # no other hit on that side: bounded carries the same flight
            tried.append(carried)
            window_solves.append(_job(converged, carried, trial_kinds))
        with_hit, without, *others = _solve_all(window_solves)
        # Truncated costs: a clutter blob the hit's flight passes through costs the other reading
        # its gate, not the unbounded robust cost.
        without_cost = _truncated_cost(local, without)
        for other in others:
            other_cost = _truncated_cost(local, other)
            if other_cost < without_cost:
                without, without_cost = other, other_cost
        if without_cost <= _truncated_cost(local, with_hit) + penalty:
            kinds[hit] = 0
            plan.splice(a, without)
    return plan


def _pruned(ctx: _Context, problem: SegmentProblem, solution: SegmentSolution) -> SegmentSolution:
    """``solution`` re-solved without the hits ``_prune_hits`` takes out, if that explains it better."""
    if not np.any(solution.kinds == HIT):
        return solution
    plan = _prune_hits(problem, solution, ctx)
    if np.sum(plan.kinds == HIT) < np.sum(solution.kinds == HIT):
        return _with_hits(problem, solution, plan)
    return solution


def _carried_across(
    ctx: _Context,
    t: np.ndarray,
    states: np.ndarray,
    kinds: np.ndarray,
    window: tuple[int, int],
    hit: int,
    sides: tuple[bool, bool],
    explained: np.ndarray,
) -> np.ndarray:
    """The window's states (``window`` = states a..b) with the side before the hit interval
    carried forwards through it, or the side after it carried backwards (``sides`` = (forward,
    bounded)), by the motion and bounce model, from the nearest state on that side whose
    detection the track explains (a hit in a gap of the ball's detections, clutter or nothing,
    may sit anywhere in it); ``bounded`` stops at the window's other hits, else the flight runs
    to the window's edge (those hits may be standing in for bounces too)."""
    forward, bounded = sides
    a, b = window
    carried = states[a : b + 1].copy()
    others = np.flatnonzero(kinds[a:b] == HIT) + a
    others = others[(others != hit) & bounded]
    if forward:
        start = int(max(explained[(explained <= hit) & (explained >= a)], default=hit))
        first, last, anchor = start, int(min(others[others > hit], default=b)), 0
    else:
        end = int(min(explained[(explained > hit) & (explained <= b)], default=hit + 1))
        first, last, anchor = int(max(others[others < hit] + 1, default=a)), end, -1
    span = slice(first, last + 1)
    carried[first - a : last + 1 - a] = _propagated(ctx, states[span], t[span], anchor)
    return carried


TRIAL_ITERATIONS = 6
"""LM iterations of a local hit trial: it starts next to its answer and is only compared."""


def _trial_window(problem: SegmentProblem, first: int, last: int) -> tuple[int, int, SegmentProblem | None]:
    """The local problem a hit trial on intervals [first, last] is solved on: HIT_WINDOW_FRAMES
    either side (intervals a..b−1, states a..b), TRIAL_ITERATIONS of LM; None with too few
    measurements in it."""
    a = max(0, first - HIT_WINDOW_FRAMES)
    b = min(len(problem.t) - 1, last + HIT_WINDOW_FRAMES + 1)
    return a, b, window_problem(problem, a, b, TRIAL_ITERATIONS)


def _bounce_events(ctx: _Context, sol: SegmentSolution, t: np.ndarray, track_id: int) -> list[BounceEvent]:
    model = ballistic_model(ctx.scene, ctx.options, drag=sol.drag)
    events: list[BounceEvent] = []
    for interval in np.flatnonzero(sol.kinds != 0):
        before, after = sol.states[interval], sol.states[interval + 1]
        dt = float(t[interval + 1] - t[interval])
        if sol.kinds[interval] == BOUNCE:
            plane = int(sol.planes[interval])
            surface = ctx.surfaces.planes[plane]
            tau = float(contact_time(model, before[None], np.array([dt]), surface)[0])
            if not np.isfinite(tau):
                # The path misses the plane by its (small, penalised) contact gap: the bounce map
                # reflects at whichever end of the interval lies nearer the plane.
                end = model.propagate(before, dt)
                nearer_end = abs(surface.signed_distance(end[:3])) < abs(surface.signed_distance(before[:3]))
                tau = dt if nearer_end else 0.0
            contact = model.propagate(before[None], np.array([tau]))[0]
            events.append(
                BounceEvent(
                    t=float(t[interval] + tau),
                    plane=ctx.surfaces.names[plane],
                    track=track_id,
                    position=contact[:3],
                    speed_before=float(np.linalg.norm(contact[3:])),
                    speed_after=float(np.linalg.norm(after[3:])),
                    restitution=float(sol.surface[plane, 0]),
                )
            )
        elif sol.kinds[interval] == HIT:
            position = 0.5 * (before[:3] + after[:3])
            label = _label_velocity_change(ctx, position, before, after)
            events.append(
                BounceEvent(
                    t=float(0.5 * (t[interval] + t[interval + 1])),
                    plane=label,
                    track=track_id,
                    position=position,
                    speed_before=float(np.linalg.norm(before[3:])),
                    speed_after=float(np.linalg.norm(after[3:])),
                )
            )
    return events


def _label_velocity_change(ctx: _Context, position: np.ndarray, before: np.ndarray, after: np.ndarray) -> str:
    """A velocity change near a plane whose normal component flips is that plane's bounce;
    a speed-up away from every plane is a racquet hit; anything else is ``unknown``."""
    for plane, name in zip(ctx.surfaces.planes, ctx.surfaces.names, strict=True):
        distance = float(position @ plane.normal - plane.offset)
        over = bool(plane.over(position))
        if over and distance < 0.25 and before[3:] @ plane.normal < 0 < after[3:] @ plane.normal:
            return name
    if np.linalg.norm(after[3:]) > np.linalg.norm(before[3:]):
        return "hit"
    return "unknown"


__all__ = ["NO_PLANE", "smooth_batch"]
