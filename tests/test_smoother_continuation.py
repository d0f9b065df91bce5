"""A depthless filter track that the next ranged track continues is joined to it on its flight."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from conftest import make_exact_detections, make_floor_scene, make_parabola_truth

from fmograph.camera import unproject
from fmograph.smoother.batch import join_segments, scene_surfaces
from fmograph.smoother.continuation import attach_unranged_heads
from fmograph.smoother.filter import FilteredSegment
from fmograph.smoother.options import SmootherOptions
from fmograph.smoother.setup import ballistic_model, pinhole_rig, prepare_measurements

EARLIER = (10, 19)  # frames of the depthless track
LATER = (22, 60)  # frames of the ranged one (two frames lost between them)


def _case(pixel_shift: float = 0.0, earlier_depths: int = 0):
    scene = make_floor_scene()
    truth = make_parabola_truth(scene, np.array([-1.5, -0.3, 6.0]), np.array([4.0, -2.0, -3.0]), 70)
    detections = make_exact_detections(scene, truth)
    detections = replace(detections, u=detections.u + pixel_shift * (detections.frame <= EARLIER[1]))
    options = SmootherOptions()
    meas = prepare_measurements(detections, scene, options)
    states = np.column_stack([truth.position, truth.velocity])

    def segment(first: int, last: int, states_there: np.ndarray, depth_used: bool) -> FilteredSegment:
        frames = np.arange(first, last + 1)
        used = np.full(frames.size, depth_used)
        if not depth_used:
            used[:earlier_depths] = True
        return FilteredSegment(
            frame=frames,
            t=truth.t[frames],
            state=states_there,
            covariance=np.repeat(np.diag([1e-4] * 3 + [1e-2] * 3)[None], frames.size, 0),
            association=frames.copy(),  # one detection a frame: row = frame
            depth_used=used,
            bounce_plane=np.full(frames.size, -1),
        )

    # The depthless track follows the right pixels 2 m too far along each ray.
    frames = np.arange(EARLIER[0], EARLIER[1] + 1)
    wrong = states[frames].copy()
    too_far = truth.position[frames, 2] + 2.0
    wrong[:, :3] = unproject(scene, detections.u[frames], detections.v[frames], too_far)
    earlier = segment(*EARLIER, wrong, depth_used=False)
    later = segment(*LATER, states[LATER[0] : LATER[1] + 1], depth_used=True)
    model = ballistic_model(scene, options)
    surfaces = scene_surfaces(scene)
    joined = attach_unranged_heads(
        [earlier, later], meas, pinhole_rig(scene), model, surfaces, options, 15,
        join=lambda pair: join_segments(pair, 15),
    )  # fmt: skip
    return joined, states


def test_the_later_tracks_flight_becomes_the_depthless_tracks_range() -> None:
    joined, states = _case()
    assert len(joined) == 1
    (segment,) = joined
    np.testing.assert_array_equal(segment.frame, np.arange(EARLIER[0], LATER[1] + 1))
    head = segment.frame <= EARLIER[1]
    # The head's states are the later flight run backwards, not the wrong range (2 m off).
    error = np.linalg.norm(segment.state[head, :3] - states[segment.frame[head], :3], axis=1)
    assert error.max() < 0.05
    np.testing.assert_array_equal(segment.association[head], segment.frame[head])
    gap = (segment.frame > EARLIER[1]) & (segment.frame < LATER[0])
    assert np.all(segment.association[gap] == -1)
    assert not segment.depth_used[segment.frame < LATER[0]].any()
    # Joined as join_segments joins across a gap: a hit junction there, for the graph to keep or drop.
    ((first, last),) = segment.junctions
    assert segment.frame[first] == EARLIER[1] and segment.frame[last + 1] == LATER[0]
    np.testing.assert_array_equal(segment.state[segment.frame >= LATER[0]], states[LATER[0] : LATER[1] + 1])


def test_a_track_elsewhere_in_the_image_or_with_its_own_range_is_not_attached() -> None:
    elsewhere, _ = _case(pixel_shift=60.0)
    assert [(int(s.frame[0]), int(s.frame[-1])) for s in elsewhere] == [EARLIER, LATER]
    ranged, _ = _case(earlier_depths=5)
    assert [(int(s.frame[0]), int(s.frame[-1])) for s in ranged] == [EARLIER, LATER]
