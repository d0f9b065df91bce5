"""Shared test fixtures.  Each block says whose it is; add yours in a block of your own."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest

from fmograph.camera import apparent_radius_px, project, surface_depth
from fmograph.model import Camera, Detections, Plane, Scene, Truth

# --- io / reference / metrics fixtures --------------------------------------------------------
# A scene in the camera frame (no world_from_camera, so gravity is +9.81 along camera +y, "down")
# with a floor 1.2 m below the camera, and an exact analytic parabola generator with floor bounces.

FLOOR_BELOW_CAMERA = 1.2  # m


def make_floor_scene(fps: float = 60.0) -> Scene:
    """1280×720 pinhole camera, world = camera frame, floor plane y = 1.2 m (normal up = −y)."""
    camera = Camera(width=1280, height=720, fx=530.0, fy=530.0, cx=640.0, cy=360.0, fps=fps)
    floor = Plane(
        name="floor", normal=np.array([0.0, -1.0, 0.0]), offset=-FLOOR_BELOW_CAMERA, restitution=0.95
    )
    return Scene(camera=camera, planes=(floor,))


def make_parabola_truth(
    scene: Scene,
    start: np.ndarray,
    velocity: np.ndarray,
    frames: int,
    *,
    restitution: float = 0.95,
    first_frame: int = 0,
) -> Truth:
    """Exact ballistic flight under the scene's gravity, bouncing off the plane named ``floor``
    (if any) with normal velocity reversed and the whole velocity scaled by ``restitution``.

    Written independently of fmograph's propagators: the contact time is the closed-form root
    of the floor height, and gravity must be perpendicular to the floor.
    """
    gravity = np.asarray(scene.gravity, float)
    g = float(np.linalg.norm(gravity))
    floor = next((plane for plane in scene.planes if plane.name == "floor"), None)
    if floor is not None and not np.allclose(np.cross(floor.normal, gravity), 0.0):
        raise ValueError("make_parabola_truth needs gravity perpendicular to the floor")
    fps = scene.camera.fps
    times = (first_frame + np.arange(frames)) / fps
    positions, velocities = np.zeros((frames, 3)), np.zeros((frames, 3))
    p, v, t = np.asarray(start, float).copy(), np.asarray(velocity, float).copy(), times[0]
    for k, t_next in enumerate(times):
        while True:
            remaining = t_next - t
            if floor is None:
                break
            height = float(floor.signed_distance(p)) - scene.ball.radius
            rise = float(v @ floor.normal)
            # height(τ) = h + rise·τ − ½gτ²: the positive root is the landing time.
            landing = (rise + math.sqrt(rise**2 + 2.0 * g * max(height, 0.0))) / g
            if landing > remaining or landing <= 1e-12:
                break
            p = p + v * landing + 0.5 * gravity * landing**2
            v = v + gravity * landing
            v = restitution * (v - 2.0 * float(v @ floor.normal) * floor.normal)
            t += landing
        remaining = t_next - t
        p = p + v * remaining + 0.5 * gravity * remaining**2
        v = v + gravity * remaining
        t = t_next
        positions[k], velocities[k] = p, v
    return Truth(frame=first_frame + np.arange(frames), t=times, position=positions, velocity=velocities)


def make_exact_detections(scene: Scene, truth: Truth) -> Detections:
    """Noise-free detections of the truth: projected centre, exact surface depth, box = ball."""
    u, v, z = project(scene, truth.position)
    size = 2.0 * apparent_radius_px(scene, z)
    return Detections.from_arrays(
        truth.frame,
        u,
        v,
        fps=scene.camera.fps,
        t=truth.t,
        w=size,
        h=size,
        depth=surface_depth(scene, truth.position),
    )


@pytest.fixture
def floor_scene() -> Scene:
    return make_floor_scene()


@pytest.fixture
def parabola_truth() -> Callable[..., Truth]:
    """The :func:`make_parabola_truth` generator."""
    return make_parabola_truth


@pytest.fixture
def exact_detections() -> Callable[[Scene, Truth], Detections]:
    """The :func:`make_exact_detections` generator."""
    return make_exact_detections


# --- end of io / reference / metrics fixtures -------------------------------------------------


# --- simulator-backed fixtures for the estimators (batch / online / reference) -----------------
# Cached per session: each is one seeded shot of the simulator with its detector-noise draw.

from functools import lru_cache  # noqa: E402

from fmograph.sim.noise import DetectionLabels, NoiseParams, detections_from_truth  # noqa: E402
from fmograph.sim.scenarios import SimulatedShot, make_scenario  # noqa: E402


@lru_cache(maxsize=32)
def simulated_case(
    scenario: str,
    seed: int,
    params: NoiseParams | None = None,
    duration: float | None = None,
    fps: float = 60.0,
) -> tuple[SimulatedShot, Detections, DetectionLabels]:
    """A simulated shot and its noisy detections (cached: treat the result as read-only)."""
    shot = make_scenario(scenario, seed, duration=duration, fps=fps)
    detections, labels = detections_from_truth(shot, params or NoiseParams(), seed=seed)
    return shot, detections, labels


def shot_truth(shot: SimulatedShot) -> Truth:
    return shot.flight.truth(visible=shot.in_view)


@pytest.fixture(scope="session")
def corner_shot() -> tuple[SimulatedShot, Detections, DetectionLabels]:
    return simulated_case("1", 0)


@pytest.fixture(scope="session")
def rally_shot() -> tuple[SimulatedShot, Detections, DetectionLabels]:
    return simulated_case("rally", 0)


def ball_and_distractor(ball_conf: float, distractor_conf: float) -> tuple[Detections, object, np.ndarray]:
    """A ball seen from frame 30 on, and a second ball-like flight (another shot's) seen all along."""
    shot, _, _ = simulated_case("1", 0)
    other, _, _ = simulated_case("1", 1)
    scene = shot.scene
    ball = make_exact_detections(scene, shot.flight.truth(visible=shot.in_view))
    ball = ball.subset(ball.frame >= 30)
    distractor = make_exact_detections(scene, other.flight.truth(visible=other.in_view))
    distractor = distractor.subset(distractor.frame <= 70)
    frame = np.concatenate([ball.frame, distractor.frame])
    order = np.argsort(frame, kind="stable")

    def joined(name: str) -> np.ndarray:
        return np.concatenate([getattr(ball, name), getattr(distractor, name)])[order]

    conf = np.concatenate([np.full(len(ball), ball_conf), np.full(len(distractor), distractor_conf)])[order]
    is_ball = np.concatenate([np.ones(len(ball), bool), np.zeros(len(distractor), bool)])[order]
    detections = Detections.from_arrays(
        frame[order], joined("u"), joined("v"), fps=scene.camera.fps, t=joined("t"), w=joined("w"),
        h=joined("h"), conf=conf, depth=joined("depth"),
    )
    return detections, scene, is_ball


def distractor_at_the_start() -> tuple[Scene, Truth, Detections, np.ndarray]:
    """A ball flying away from the camera, its first depth at frame 3, and in frame 0 (listed
    first, so seeded first) a faint distractor 35 px beside it: (scene, truth, detections, is_ball)."""
    scene = make_floor_scene()
    truth = make_parabola_truth(scene, np.array([-0.5, -0.3, 3.0]), np.array([1.0, -1.0, 6.0]), 30)
    ball = make_exact_detections(scene, truth)
    depth = np.where(np.isin(ball.frame, [0, 1, 2, 4]), np.nan, ball.depth)
    u = np.r_[ball.u[0] - 20.0, ball.u]
    v = np.r_[ball.v[0] + 28.0, ball.v]
    detections = Detections.from_arrays(
        np.r_[0, ball.frame], u, v, fps=scene.camera.fps, t=np.r_[0.0, ball.t], w=np.r_[5.0, ball.w],
        h=np.r_[5.0, ball.h], conf=np.r_[0.15, np.full(len(ball), 0.9)], depth=np.r_[4.5, depth],
    )  # fmt: skip
    return scene, truth, detections, np.r_[False, np.ones(len(ball), bool)]
