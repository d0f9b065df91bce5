"""A regulation racquetball court seen by a ZED 2i-like RGB-D camera behind the back wall.

World frame (metres), chosen so the numbers read like a court plan:

* ``x`` across the court, from the left wall (x = 0) to the right wall (x = 6.10), "left" and
  "right" as seen by the camera looking at the front wall;
* ``y`` along the court, from the back wall (y = 0) to the front wall (y = 12.19);
* ``z`` up, from the floor (z = 0) to the ceiling (z = 6.10); gravity is [0, 0, −9.81].

The camera stands behind the (glass) back wall, centred, high, and pitched down towards the
front wall, so it sees the front wall, both side walls, most of the floor and the front of
the ceiling.  Its camera frame is OpenCV's (x right, y down, z forward).
"""

from __future__ import annotations

import numpy as np

from fmograph.camera import project
from fmograph.model import STANDARD_GRAVITY, Ball, Camera, Plane, Scene

COURT_LENGTH = 12.19
COURT_WIDTH = 6.10
COURT_HEIGHT = 6.10

FLOOR, CEILING, FRONT, BACK, LEFT, RIGHT = "floor", "ceiling", "front", "back", "left", "right"
SIDE_WALLS = (LEFT, RIGHT)
WALLS = (FRONT, BACK, LEFT, RIGHT)

# (normal into the court, offset, restitution, friction).  Hardwood floor and plaster walls
# return a racquetball at ~0.8-0.85 of its normal speed; the glass back wall a little less.
_PLANES: dict[str, tuple[tuple[float, float, float], float, float, float]] = {
    FLOOR: ((0.0, 0.0, 1.0), 0.0, 0.80, 0.15),
    CEILING: ((0.0, 0.0, -1.0), -COURT_HEIGHT, 0.80, 0.12),
    FRONT: ((0.0, -1.0, 0.0), -COURT_LENGTH, 0.85, 0.12),
    BACK: ((0.0, 1.0, 0.0), 0.0, 0.82, 0.10),
    LEFT: ((1.0, 0.0, 0.0), 0.0, 0.85, 0.12),
    RIGHT: ((-1.0, 0.0, 0.0), -COURT_WIDTH, 0.85, 0.12),
}

# ZED 2i rectified intrinsics per resolution (approximate factory values).  HD1080 is left out:
# it is a crop (fx ≈ 1060 over 1920 px, a narrower view) that loses the back court's shots.
_RESOLUTIONS: dict[str, tuple[int, int, float]] = {
    "720p": (1280, 720, 530.0),
    "vga": (672, 376, 265.0),
}
RESOLUTIONS: tuple[str, ...] = tuple(_RESOLUTIONS)

DEFAULT_CAMERA_POSITION = (COURT_WIDTH / 2, -0.3, 3.5)
DEFAULT_PITCH_DOWN_DEG = 12.0


def court_planes() -> tuple[Plane, ...]:
    """Floor, ceiling and the four walls as scene planes (names: floor, ceiling, front, back, left, right)."""
    return tuple(
        Plane(name=name, normal=np.array(normal), offset=offset, restitution=restitution, friction=friction)
        for name, (normal, offset, restitution, friction) in _PLANES.items()
    )


def zed_camera(resolution: str = "720p", fps: float = 60.0) -> Camera:
    """A ZED 2i-like rectified pinhole camera (no distortion: the SDK rectifies)."""
    if resolution not in _RESOLUTIONS:
        raise ValueError(f"unknown resolution {resolution!r}; expected one of {', '.join(RESOLUTIONS)}")
    width, height, focal = _RESOLUTIONS[resolution]
    return Camera(width=width, height=height, fx=focal, fy=focal, cx=width / 2, cy=height / 2, fps=fps)


def camera_rotation(pitch_down_deg: float, yaw_deg: float = 0.0) -> np.ndarray:
    """world_from_camera R for a level camera looking along +y, yawed left (+) and pitched down.

    The columns of R are the camera's x (right), y (down) and z (forward) axes in the world.
    """
    pitch, yaw = np.radians(pitch_down_deg), np.radians(yaw_deg)
    forward = np.array([-np.sin(yaw) * np.cos(pitch), np.cos(yaw) * np.cos(pitch), -np.sin(pitch)])
    right = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    down = np.cross(forward, right)  # right-handed: x × y = z  ⇔  y = z × x
    return np.column_stack([right, down, forward])


def racquetball_scene(
    fps: float = 60.0,
    resolution: str = "720p",
    *,
    camera_position: tuple[float, float, float] = DEFAULT_CAMERA_POSITION,
    pitch_down_deg: float = DEFAULT_PITCH_DOWN_DEG,
) -> Scene:
    """The court, a racquetball and the camera behind the back wall (see the module docstring)."""
    return Scene(
        camera=zed_camera(resolution, fps),
        rotation=camera_rotation(pitch_down_deg),
        translation=np.array(camera_position, dtype=float),
        gravity=np.array([0.0, 0.0, -STANDARD_GRAVITY]),
        ball=Ball(),
        planes=court_planes(),
    )


def in_image(scene: Scene, points: np.ndarray, margin_px: float = 0.0) -> np.ndarray:
    """Whether each world point projects in front of the camera and inside the image (less a margin)."""
    u, v, z = project(scene, np.atleast_2d(points))
    cam = scene.camera
    with np.errstate(invalid="ignore"):
        return (
            (z > 0)
            & (u >= margin_px)
            & (u <= cam.width - 1 - margin_px)
            & (v >= margin_px)
            & (v <= cam.height - 1 - margin_px)
        )


def exit_points(scene: Scene, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """Where rays leave the convex volume bounded by the scene planes (N, 3); NaN if they never do.

    A ray from outside (the camera behind the back wall) passes the near wall first; the
    exit point is the surface seen *behind* anything inside the court along that ray.
    """
    origins, directions = np.broadcast_arrays(np.atleast_2d(origins), np.atleast_2d(directions))
    normals = np.array([plane.normal for plane in scene.planes])
    offsets = np.array([plane.offset for plane in scene.planes])
    along = directions @ normals.T  # (N, P): < 0 where the ray heads out through that plane
    with np.errstate(divide="ignore", invalid="ignore"):
        distance = (offsets[None, :] - origins @ normals.T) / along
    distance = np.where(along < 0, distance, np.inf)
    # A surface with edges (a table) is seen only where the ray meets it inside its extent (a box
    # for the ball's centre at contact: the surface lies a radius below it).
    for index, plane in enumerate(scene.planes):
        if plane.extent is not None:
            reach = np.where(np.isfinite(distance[:, index]), distance[:, index], 0.0)
            seen = plane.covers(origins + reach[:, None] * directions + scene.ball.radius * plane.normal)
            distance[~seen, index] = np.inf
    nearest_exit = np.min(distance, axis=1)
    nearest_exit = np.where(np.isfinite(nearest_exit), nearest_exit, np.nan)
    return origins + nearest_exit[:, None] * directions


def background_depth(scene: Scene, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Camera z-depth of the court surface (wall, floor, ceiling) seen at pinhole pixels (u, v)."""
    cam = scene.camera
    u, v = np.broadcast_arrays(np.asarray(u, float), np.asarray(v, float))
    rays_cam = np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones(u.shape)], axis=-1)
    rays_cam = rays_cam.reshape(-1, 3)
    rays_world = rays_cam @ scene.rotation.T
    points = exit_points(scene, np.broadcast_to(scene.translation, rays_world.shape), rays_world)
    return scene.world_to_camera(points)[:, 2].reshape(u.shape)


def depth_behind(scene: Scene, ball_positions: np.ndarray) -> np.ndarray:
    """Camera z-depth of the court surface right behind each ball along the ray through its centre.

    This is the depth a stereo matcher reports when the ball's few pixels "bleed" into the
    background.
    """
    positions = np.atleast_2d(ball_positions)
    rays_world = positions - scene.translation
    points = exit_points(scene, positions, rays_world)
    return scene.world_to_camera(points)[:, 2]
