"""The time-reversed model and the reverse EKF (fmograph.smoother.reverse)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
from conftest import make_exact_detections, simulated_case

from fmograph.smoother.batch import scene_surfaces
from fmograph.smoother.filter import predict
from fmograph.smoother.options import SmootherOptions
from fmograph.smoother.reverse import FLIP, reverse_filter, time_reversed
from fmograph.smoother.setup import ballistic_model, pinhole_rig, prepare_measurements


def test_reversed_model_flies_a_bounce_back_to_its_start() -> None:
    shot, _, _ = simulated_case("1", 0)
    options = SmootherOptions()
    model, surfaces = ballistic_model(shot.scene, options), scene_surfaces(shot.scene)
    floor = surfaces.names.index("floor")
    # 5 cm above the floor's contact height, falling fast: it bounces within the 1/60 s step.
    start = np.array([2.0, 5.0, surfaces.planes[floor].offset + 0.05, 3.0, 1.0, -6.0])
    after, _, plane = predict(model, surfaces, start, np.eye(6), 1 / 60, options)
    assert plane == floor and after[5] > 0
    back_model, back_surfaces = time_reversed(model, surfaces)
    returned, _, back_plane = predict(back_model, back_surfaces, FLIP * after, np.eye(6), 1 / 60, options)
    assert back_plane == floor
    np.testing.assert_allclose(FLIP * returned, start, atol=1e-6)


def test_reverse_filter_follows_a_flight_back_through_its_bounces() -> None:
    """Exact detections, depth only on the last 30 frames: run from the last state back to the
    first, the filter keeps to the true flight through the bounces before them (the simulator's
    ball spins, so not exactly), while its pixels stay on the detections."""
    shot, _, _ = simulated_case("1", 0)
    scene = shot.scene
    truth = shot.flight.truth(visible=shot.in_view)
    exact = make_exact_detections(scene, truth)
    last = int(exact.frame.max())
    blind = replace(exact, depth=np.where(exact.frame < last - 30, np.nan, exact.depth))
    options = SmootherOptions()
    meas = prepare_measurements(blind, scene, options)
    model, surfaces, rig = ballistic_model(scene, options), scene_surfaces(scene), pinhole_rig(scene)
    frames = np.arange(int(exact.frame.min()), last + 1)
    association = np.full(frames.size, -1)
    association[meas.frame - frames[0]] = np.arange(len(meas.frame))
    t = frames / scene.camera.fps
    end = np.concatenate([shot.flight.position[last], shot.flight.velocity[last]])
    backwards = reverse_filter(
        model, surfaces, rig, meas, t, association, end, np.diag([1e-4] * 3 + [1e-2] * 3),
        np.zeros(frames.size - 1, dtype=bool), options,
    )
    error = np.linalg.norm(backwards[:, :3] - shot.flight.position[frames], axis=1)
    bounces = [e for e in shot.flight.events if e.t < t[-1]]
    assert len(bounces) >= 4
    assert np.all(np.isfinite(error))
    np.testing.assert_array_equal(backwards[-1], end)
    assert np.median(error) < 0.03
    assert np.max(error) < 0.2
