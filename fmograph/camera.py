"""Pinhole projection between the world frame and the image, with the scene's pose.

Pure functions over arrays.  ``depth`` always means z-depth in the camera
frame (what an RGB-D camera such as the ZED reports per pixel).
"""

from __future__ import annotations

from collections.abc import Sequence
from math import inf, nan

import cv2
import numpy as np

from fmograph.model import Camera, Scene, in_box


def project(scene: Scene, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World points (N, 3) → pixel u, v (undistorted pinhole) and camera z-depth."""
    cam = scene.camera
    p = scene.world_to_camera(np.atleast_2d(points_world))
    z = p[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = cam.fx * p[:, 0] / z + cam.cx
        v = cam.fy * p[:, 1] / z + cam.cy
    return u, v, z


def surface_depth(scene: Scene, points_world: np.ndarray) -> np.ndarray:
    """z-depth of the ball's near surface on the ray through its centre: Z·(1 − r/|p_cam|)."""
    p = scene.world_to_camera(np.atleast_2d(points_world))
    distance = np.linalg.norm(p, axis=1)
    return p[:, 2] * (1.0 - scene.ball.radius / distance)


def unproject(scene: Scene, u: np.ndarray, v: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """Pixels with camera z-depth of the *centre* → world points (N, 3)."""
    cam = scene.camera
    u, v, depth = np.broadcast_arrays(np.asarray(u, float), np.asarray(v, float), np.asarray(depth, float))
    x = (u - cam.cx) / cam.fx * depth
    y = (v - cam.cy) / cam.fy * depth
    return scene.camera_to_world(np.stack([x, y, depth], axis=-1))


def centre_depth_from_surface(scene: Scene, u: np.ndarray, v: np.ndarray, surface: np.ndarray) -> np.ndarray:
    """Invert :func:`surface_depth`: the centre's z-depth from a measured surface z-depth."""
    cam = scene.camera
    ray_x = (np.asarray(u, float) - cam.cx) / cam.fx
    ray_y = (np.asarray(v, float) - cam.cy) / cam.fy
    ray_length = np.sqrt(1.0 + ray_x**2 + ray_y**2)  # |p_cam| / Z along this ray
    return np.asarray(surface, float) + scene.ball.radius / ray_length


def apparent_radius_px(scene: Scene, depth: np.ndarray) -> np.ndarray:
    """Radius of the ball in pixels at a z-depth (small-angle approximation)."""
    focal = 0.5 * (scene.camera.fx + scene.camera.fy)
    with np.errstate(divide="ignore"):
        return focal * scene.ball.radius / np.asarray(depth, float)


def distort_pixels(camera: Camera, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Undistorted (pinhole) pixels → the distorted pixels a real lens would show."""
    if not camera.has_distortion:
        return np.asarray(u, float), np.asarray(v, float)
    normalised = np.stack(
        [
            (np.asarray(u) - camera.cx) / camera.fx,
            (np.asarray(v) - camera.cy) / camera.fy,
            np.ones(np.shape(u)),
        ],
        axis=-1,
    )
    image, _ = cv2.projectPoints(
        normalised.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), camera.matrix, np.asarray(camera.distortion)
    )
    image = image.reshape(-1, 2)
    return image[:, 0], image[:, 1]


def image_pixels(scene: Scene, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World points (N, 3) → the pixels u, v a real (distorted) frame shows them at, and camera z-depth."""
    u, v, z = project(scene, points_world)
    u, v = distort_pixels(scene.camera, u, v)
    return np.asarray(u, float), np.asarray(v, float), np.asarray(z, float)


def undistort_pixels(camera: Camera, u: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distorted image pixels → pinhole pixels (what every estimator in fmograph uses)."""
    if not camera.has_distortion:
        return np.asarray(u, float), np.asarray(v, float)
    points = np.stack([np.asarray(u, float), np.asarray(v, float)], axis=-1).reshape(-1, 1, 2)
    undistorted = cv2.undistortPoints(points, camera.matrix, np.asarray(camera.distortion), P=camera.matrix)
    undistorted = undistorted.reshape(-1, 2)
    return undistorted[:, 0], undistorted[:, 1]


def background_depth(scene: Scene, u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """z-depth of the first scene plane behind each pixel (NaN where the ray meets none).

    This is what a stereo matcher reports when it "sees through" a ball a few pixels wide:
    the court surface along the same ray.
    """
    cam = scene.camera
    rays_cam = np.stack(
        [
            (np.asarray(u, float) - cam.cx) / cam.fx,
            (np.asarray(v, float) - cam.cy) / cam.fy,
            np.ones(np.shape(u)),
        ],
        axis=-1,
    )
    normals = np.array([plane.normal for plane in scene.planes]).reshape(-1, 3)
    offsets = np.array([plane.offset for plane in scene.planes], dtype=float)
    # An extent bounds the ball's centre at contact; the surface itself lies a radius below it.
    radius = scene.ball.radius
    extents = [None if p.extent is None else p.extent - radius * p.normal for p in scene.planes]
    return first_plane_depth(rays_cam, scene.rotation, scene.translation, normals, offsets, extents)


class PixelBackground:
    """``background_depth`` one pixel at a time, in plain floats: the online smoother asks it for
    the one or two detections with a depth in each frame, where numpy's cost per call (~40 µs
    for one pixel) is most of the time.  The same planes, extents and order; agrees to rounding."""

    def __init__(self, scene: Scene) -> None:
        cam = scene.camera
        self._intrinsics = (cam.fx, cam.fy, cam.cx, cam.cy)
        self._rotation = tuple(tuple(row) for row in np.asarray(scene.rotation, dtype=float).tolist())
        self._translation = tuple(np.asarray(scene.translation, dtype=float).tolist())
        radius = scene.ball.radius
        self._planes = tuple(
            (
                *np.asarray(plane.normal, dtype=float).tolist(),
                plane.offset - float(np.asarray(plane.normal, dtype=float) @ scene.translation),
                None if plane.extent is None else np.asarray(plane.extent - radius * plane.normal).tolist(),
            )
            for plane in scene.planes
        )

    def __call__(self, u: float, v: float) -> float:
        """z-depth of the first plane behind the (undistorted) pixel, NaN if none."""
        fx, fy, cx, cy = self._intrinsics
        x, y = (u - cx) / fx, (v - cy) / fy
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = self._rotation
        rx, ry, rz = r00 * x + r01 * y + r02, r10 * x + r11 * y + r12, r20 * x + r21 * y + r22
        best = inf
        for nx, ny, nz, gap, extent in self._planes:
            approach = rx * nx + ry * ny + rz * nz
            if not approach < 0.0:
                continue
            reach = gap / approach
            if not 0.0 < reach < best:
                continue
            if extent is not None:
                tx, ty, tz = self._translation
                point = (tx + reach * rx, ty + reach * ry, tz + reach * rz)
                lower, upper = extent
                if not all(a <= value <= b for a, value, b in zip(lower, point, upper, strict=True)):
                    continue
            best = reach
        return best if best < inf else nan


def first_plane_depth(
    rays_cam: np.ndarray,
    rotation: np.ndarray,
    translation: np.ndarray,
    normals: np.ndarray,
    offsets: np.ndarray,
    extents: Sequence[np.ndarray | None] | None = None,
) -> np.ndarray:
    """z-depth at which each camera ray (…, 3), scaled to z-depth 1, first meets one of the planes
    ``normals·p = offsets`` from their inside (the camera at ``translation`` with orientation
    ``rotation``); NaN where it meets none.  ``extents`` (per plane, None for none): a plane with
    one is met only where the meeting point lies in that (2, 3) world box."""
    rays = rays_cam @ rotation.T  # z-depth 1 along each ray, in the world frame
    normals = np.asarray(normals, dtype=float).reshape(-1, 3)
    # Every plane at once (one product, not a loop of small ones: the online smoother asks this
    # for one or two rays a frame); the same numbers as plane by plane.
    approach = rays @ normals.T  # (…, P)
    gap = np.asarray(offsets, dtype=float) - normals @ translation
    with np.errstate(divide="ignore", invalid="ignore"):
        reach = gap / approach
    hit = (approach < 0) & (reach > 0)
    for plane, extent in enumerate(extents or ()):
        if extent is not None:
            point = translation + np.where(hit[..., plane], reach[..., plane], 0.0)[..., None] * rays
            hit[..., plane] &= in_box(point, extent)
    depth = np.where(hit, reach, np.inf).min(axis=-1, initial=np.inf)
    return np.where(np.isfinite(depth), depth, np.nan)
