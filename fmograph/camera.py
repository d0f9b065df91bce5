"""Pinhole projection between the world frame and the image, with the scene's pose.

Pure functions over arrays.  ``depth`` always means z-depth in the camera
frame (what an RGB-D camera such as the ZED reports per pixel).
"""

from __future__ import annotations

from collections.abc import Sequence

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
    depth = np.full(rays.shape[:-1], np.inf)
    extents = extents if extents is not None else [None] * len(offsets)
    for normal, offset, extent in zip(normals, offsets, extents, strict=True):
        approach = rays @ normal
        gap = offset - float(normal @ translation)
        with np.errstate(divide="ignore", invalid="ignore"):
            reach = gap / approach
        hit = (approach < 0) & (reach > 0)
        if extent is not None:
            point = translation + np.where(hit, reach, 0.0)[..., None] * rays
            hit &= in_box(point, extent)
        depth = np.where(hit & (reach < depth), reach, depth)
    return np.where(np.isfinite(depth), depth, np.nan)
