"""Small synthetic RGB-D clips for detector and depth tests (no renderer needed).

A textured background (smooth noise, court-like lines, blocks), a ball drawn as
a motion-blurred disc (the disc averaged over sub-positions of the exposure),
sensor noise, and a depth image of two planes with the ball nearer.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from fmograph.model import Camera, Scene


def small_scene(width: int = 640, height: int = 384, focal: float = 420.0, fps: float = 60.0) -> Scene:
    return Scene(camera=Camera(width, height, focal, focal, width / 2, height / 2, fps=fps))


def textured_background(height: int, width: int, rng: np.random.Generator) -> np.ndarray:
    """An RGB uint8 court-ish background with texture at several scales."""
    base = np.zeros((height, width, 3), np.float32)
    for scale, amplitude in ((64, 40.0), (16, 20.0), (4, 8.0)):
        coarse = rng.normal(size=(height // scale + 2, width // scale + 2, 3)).astype(np.float32)
        base += amplitude * cv2.resize(coarse, (width, height), interpolation=cv2.INTER_CUBIC)
    base += np.array([120.0, 110.0, 95.0], np.float32)
    for _ in range(6):  # painted lines
        if rng.random() < 0.5:
            y = int(rng.integers(0, height))
            cv2.line(base, (0, y), (width - 1, y + int(rng.integers(-40, 40))), (200, 40, 40), 2)
        else:
            x = int(rng.integers(0, width))
            cv2.line(base, (x, 0), (x + int(rng.integers(-40, 40)), height - 1), (230, 230, 230), 2)
    for _ in range(4):  # blocks (a door, a glass edge)
        x, y = int(rng.integers(0, width - 60)), int(rng.integers(0, height - 60))
        colour = tuple(float(c) for c in rng.uniform(30, 220, 3))
        cv2.rectangle(
            base, (x, y), (x + int(rng.integers(20, 60)), y + int(rng.integers(20, 60))), colour, -1
        )
    return np.clip(base, 0, 255).astype(np.uint8)


@dataclass(frozen=True)
class Clip:
    frames: list[np.ndarray]  # RGB uint8
    depths: list[np.ndarray]  # float32 metres
    u: np.ndarray  # true ball centre per frame (mid-exposure), pixels
    v: np.ndarray
    radius_px: np.ndarray
    ball_depth: np.ndarray  # true centre z-depth
    scene: Scene


def ball_clip(
    n_frames: int = 40,
    *,
    scene: Scene | None = None,
    seed: int = 0,
    colour: tuple[float, float, float] = (30.0, 60.0, 230.0),
    speed_px: float = 12.0,
    blur_fraction: float = 0.5,
    ball_depth: float = 4.0,
    wall_depth: float = 8.0,
    noise: float = 2.0,
    depth_noise: float = 0.01,
) -> Clip:
    """A ball crossing a textured background on a parabola, blurred over ``blur_fraction`` of the frame."""
    scene = scene or small_scene()
    cam = scene.camera
    rng = np.random.default_rng(seed)
    background = textured_background(cam.height, cam.width, rng).astype(np.float32)
    frames_t = np.arange(n_frames, dtype=float)
    start = np.array([0.1 * cam.width, 0.25 * cam.height])
    velocity = np.array([speed_px, 0.0])
    curvature = 0.6 * cam.height / max(n_frames, 1) ** 2

    def centre(t: np.ndarray) -> np.ndarray:
        return np.stack(
            [start[0] + velocity[0] * t, start[1] + curvature * (t - n_frames / 2) ** 2 * 0.8], -1
        )

    depth_along = ball_depth + 0.02 * frames_t
    focal = 0.5 * (cam.fx + cam.fy)
    radius = focal * scene.ball.radius / depth_along
    rows, cols = np.mgrid[0 : cam.height, 0 : cam.width].astype(np.float32) + 0.5
    frames, depths = [], []
    truth = centre(frames_t)
    for i in range(n_frames):
        sub_times = frames_t[i] + blur_fraction * (np.linspace(0, 1, 9) - 0.5)
        positions = centre(sub_times)
        alpha = np.zeros((cam.height, cam.width), np.float32)
        reach = radius[i] + 2.0
        x0 = int(np.clip(positions[:, 0].min() - reach, 0, cam.width))
        x1 = int(np.clip(positions[:, 0].max() + reach + 1, 0, cam.width))
        y0 = int(np.clip(positions[:, 1].min() - reach, 0, cam.height))
        y1 = int(np.clip(positions[:, 1].max() + reach + 1, 0, cam.height))
        for px, py in positions:  # only the streak's neighbourhood: the rest stays 0
            distance = np.hypot(cols[y0:y1, x0:x1] - px, rows[y0:y1, x0:x1] - py)
            alpha[y0:y1, x0:x1] += np.clip(radius[i] + 0.5 - distance, 0.0, 1.0)
        alpha /= len(positions)
        shade = np.array(colour, np.float32)
        image = background * (1 - alpha[..., None]) + shade * alpha[..., None]
        image += rng.normal(0, noise, image.shape).astype(np.float32)
        frames.append(np.clip(image, 0, 255).astype(np.uint8))
        depths.append(plane_depth(scene, wall_depth, truth[i], radius[i], depth_along[i], rng, depth_noise))
    return Clip(frames, depths, truth[:, 0], truth[:, 1], radius, depth_along, scene)


def plane_depth(
    scene: Scene,
    wall_depth: float,
    ball_uv: np.ndarray | None,
    ball_radius_px: float,
    ball_centre_depth: float,
    rng: np.random.Generator,
    depth_noise: float,
    holes: float = 0.02,
) -> np.ndarray:
    """A wall at ``wall_depth`` above a floor plane rising to the camera, the ball (a sphere) in front."""
    cam = scene.camera
    rows, cols = np.mgrid[0 : cam.height, 0 : cam.width].astype(np.float32) + 0.5
    depth = np.full((cam.height, cam.width), wall_depth, np.float32)
    floor_rows = rows > 0.7 * cam.height
    # A floor 1.5 m below the camera: z = 1.5·f / (v − cy), capped by the wall.
    with np.errstate(divide="ignore"):
        floor = 1.5 * cam.fy / (rows - cam.cy)
    depth = np.where(floor_rows & (floor < wall_depth), floor, depth).astype(np.float32)
    if ball_uv is not None:
        rho2 = ((cols - ball_uv[0]) ** 2 + (rows - ball_uv[1]) ** 2) / ball_radius_px**2
        on_ball = rho2 < 1.0
        sphere = ball_centre_depth - scene.ball.radius * np.sqrt(np.clip(1.0 - rho2, 0.0, 1.0))
        depth = np.where(on_ball, np.minimum(depth, sphere), depth)
    depth = depth + rng.normal(0.0, depth_noise, depth.shape).astype(np.float32) * depth**2 / 16.0
    depth[rng.random(depth.shape) < holes] = np.nan
    return depth.astype(np.float32)


def ball_before_player_clip(
    n_frames: int = 60,
    *,
    seed: int = 0,
    colour: tuple[float, float, float] = (40.0, 40.0, 200.0),
    speed_px: float = 2.5,
    radius_px: float = 2.5,
    sway_px: float = 40.0,
    noise: float = 2.0,
) -> Clip:
    """A slow ball (flying away from the camera) in front of a player who sways across the same pixels.

    The player, a textured block with a swinging forearm, sways left and right over ``sway_px``
    every 24 frames, so the pixels it covers keep changing within the background's
    key-frame window (its median there is part player, part wall).  No depth: a
    ball this small and far gets none from a stereo camera.
    """
    scene = small_scene()
    cam = scene.camera
    rng = np.random.default_rng(seed)
    background = textured_background(cam.height, cam.width, rng).astype(np.float32)
    player = np.zeros((200, 90, 3), np.float32)
    player[:] = (160.0, 70.0, 50.0)
    player[::12] = (120.0, 50.0, 40.0)  # folds of the shirt
    player += 12.0 * cv2.resize(rng.normal(size=(25, 12, 3)).astype(np.float32), (90, 200))
    player_top, player_left = 100, 260
    frames_t = np.arange(n_frames, dtype=float)
    ball_u = 280.0 + speed_px * frames_t * 0.8
    ball_v = 150.0 + speed_px * frames_t * 0.6
    rows, cols = np.mgrid[0 : cam.height, 0 : cam.width].astype(np.float32) + 0.5
    frames, depths = [], []
    for i in range(n_frames):
        image = background.copy()
        shift = round(sway_px * 0.5 * (1.0 - np.cos(2.0 * np.pi * i / 24.0)))
        left = player_left + shift
        image[player_top : player_top + 200, left : left + 90] = player
        arm = 30 + round(25 * np.sin(2.0 * np.pi * i / 24.0))  # a swinging forearm
        cv2.line(image, (left + 90, player_top + 60), (left + 90 + arm, player_top + 110), (150, 170, 190), 7)
        distance = np.hypot(cols - ball_u[i], rows - ball_v[i])
        alpha = np.clip(radius_px + 0.5 - distance, 0.0, 1.0)[..., None]
        image = image * (1 - alpha) + np.array(colour, np.float32) * alpha
        image += rng.normal(0, noise, image.shape).astype(np.float32)
        frames.append(np.clip(image, 0, 255).astype(np.uint8))
        depths.append(np.full((cam.height, cam.width), np.nan, np.float32))
    radius = np.full(n_frames, radius_px)
    return Clip(frames, depths, ball_u, ball_v, radius, np.full(n_frames, 9.0), scene)
