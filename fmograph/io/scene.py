"""Scene files (JSON): camera intrinsics, camera pose in the world, gravity, ball and bounce planes.

Only ``camera`` is required; within it only ``width, height, fx, fy`` (``cx, cy`` default to
the image centre, ``fps`` to 60, ``distortion`` to none)::

    {"camera": {"width": 1280, "height": 720, "fx": 530.0, "fy": 530.0, "cx": 640.0, "cy": 360.0,
                "fps": 60, "distortion": [0, 0, 0, 0, 0]},
     "world_from_camera": {"R": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "t": [0, 0, 0]},
     "gravity": [0, 0, -9.81],
     "ball": {"radius": 0.028575, "mass": 0.0397, "drag_coefficient": 0.5},
     "planes": [{"name": "floor", "normal": [0, 0, 1], "offset": 0.0, "restitution": 0.8, "friction": 0.1}]}

A plane may have an ``"extent": [[x, y, z], [x, y, z]]`` (lower and upper corner of a world box):
a surface with edges, such as a table, that the ball's centre touches only inside that box.

Unknown keys are errors (a misspelt ``"gravty"`` must not silently mean default gravity),
except the free-text top-level keys ``name``, ``description`` and ``notes``.
"""

from __future__ import annotations

import json
import math
import os
import re
from collections.abc import Mapping
from typing import Any

import numpy as np

from fmograph.errors import InputError
from fmograph.io.atomic import atomic_write
from fmograph.io.csvtable import display_name, read_text
from fmograph.model import Ball, Camera, Plane, Scene

TOP_LEVEL_KEYS = frozenset({"camera", "world_from_camera", "gravity", "ball", "planes"})
FREE_TEXT_KEYS = frozenset({"name", "description", "notes"})
CAMERA_KEYS = frozenset({"width", "height", "fx", "fy", "cx", "cy", "fps", "distortion"})
POSE_KEYS = frozenset({"R", "t"})
BALL_KEYS = frozenset({"radius", "mass", "drag_coefficient"})
PLANE_KEYS = frozenset({"name", "normal", "offset", "restitution", "friction", "extent"})
_REQUIRED = object()


class _Fields:
    """Typed access to one JSON object, raising InputError that names the dotted field."""

    def __init__(self, path: str, where: str, value: object, allowed: frozenset[str]) -> None:
        self.path = path
        self.where = where
        if not isinstance(value, Mapping):
            raise InputError(path, None, where or None, f"must be a JSON object, got {_kind(value)}")
        unknown = sorted(set(value) - allowed)
        if unknown:
            raise InputError(
                path,
                None,
                self._name(unknown[0]),
                f"unknown key (expected one of {', '.join(sorted(allowed))})",
            )
        self.value: Mapping[str, Any] = value

    def _name(self, key: str) -> str:
        return f"{self.where}.{key}" if self.where else key

    def error(self, key: str, message: str) -> InputError:
        return InputError(self.path, None, self._name(key), message)

    def raw(self, key: str, default: object = _REQUIRED) -> Any:
        if key not in self.value or self.value[key] is None:
            if default is _REQUIRED:
                raise self.error(key, "required")
            return default
        return self.value[key]

    def number(self, key: str, default: object = _REQUIRED) -> float:
        value = self.raw(key, default)
        if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
            raise self.error(key, f"must be a finite number, got {_shown(value)}")
        return float(value)

    def integer(self, key: str) -> int:
        value = self.raw(key)
        whole = isinstance(value, int) or (isinstance(value, float) and value.is_integer())
        if isinstance(value, bool) or not whole:
            raise self.error(key, f"must be an integer, got {_shown(value)}")
        return int(value)

    def array(self, key: str, shape: tuple[int, ...], default: object = _REQUIRED) -> Any:
        """Numbers of a fixed shape; an absent key gives ``default`` unchanged."""
        if default is not _REQUIRED and self.value.get(key) is None:
            return default
        value = self.raw(key)
        try:
            array = np.array(value, dtype=float)
        except (TypeError, ValueError):
            raise self.error(key, f"must be numbers of shape {list(shape)}, got {_shown(value)}") from None
        if array.shape != shape:
            raise self.error(key, f"must have shape {list(shape)}, got {list(array.shape)}")
        if not np.all(np.isfinite(array)):
            raise self.error(key, "must hold finite numbers")
        return array


def _kind(value: object) -> str:
    return {dict: "an object", list: "a list", str: "a string", bool: "a boolean"}.get(
        type(value), repr(value)
    )


def _shown(value: object) -> str:
    text = json.dumps(value) if not isinstance(value, float) or math.isfinite(value) else repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def _camera(path: str, value: object) -> Camera:
    fields = _Fields(path, "camera", value, CAMERA_KEYS)
    width, height = fields.integer("width"), fields.integer("height")
    distortion = fields.raw("distortion", None)
    if distortion is not None:
        # OpenCV's 4-term (k1, k2, p1, p2) is the 5-term model with k3 = 0.
        four = isinstance(distortion, list) and len(distortion) == 4
        distortion = fields.array("distortion", (4,) if four else (5,))
        distortion = np.concatenate([distortion, np.zeros(5 - distortion.size)])
    try:
        return Camera(
            width=width,
            height=height,
            fx=fields.number("fx"),
            fy=fields.number("fy"),
            cx=fields.number("cx", width / 2.0),
            cy=fields.number("cy", height / 2.0),
            fps=fields.number("fps", 60.0),
            distortion=distortion,
        )
    except ValueError as error:
        raise InputError(path, None, "camera", str(error)) from None


def _ball(path: str, value: object) -> Ball:
    fields = _Fields(path, "ball", value, BALL_KEYS)
    default = Ball()
    try:
        return Ball(
            radius=fields.number("radius", default.radius),
            mass=fields.number("mass", default.mass),
            drag_coefficient=fields.number("drag_coefficient", default.drag_coefficient),
        )
    except ValueError as error:
        raise InputError(path, None, "ball", str(error)) from None


def _planes(path: str, value: object) -> tuple[Plane, ...]:
    if not isinstance(value, list):
        raise InputError(path, None, "planes", f"must be a list of planes, got {_kind(value)}")
    planes = []
    for index, item in enumerate(value):
        where = f"planes[{index}]"
        fields = _Fields(path, where, item, PLANE_KEYS)
        name = fields.raw("name", f"plane{index}")
        if not isinstance(name, str) or not name:
            raise fields.error("name", "must be a non-empty string")
        try:
            planes.append(
                Plane(
                    name=name,
                    normal=fields.array("normal", (3,)),
                    offset=fields.number("offset", 0.0),
                    restitution=fields.number("restitution", 0.8),
                    friction=fields.number("friction", 0.0),
                    extent=fields.array("extent", (2, 3), None),
                )
            )
        except ValueError as error:
            raise InputError(path, None, where, str(error)) from None
    names = [plane.name for plane in planes]
    repeated = sorted({name for name in names if names.count(name) > 1})
    if repeated:
        raise InputError(path, None, "planes", f"plane name {repeated[0]!r} is used twice")
    return tuple(planes)


def scene_from_dict(data: object, path: str = "<scene>") -> Scene:
    """Build a :class:`Scene` from parsed JSON; ``path`` only labels error messages."""
    top = _Fields(path, "", data, TOP_LEVEL_KEYS | FREE_TEXT_KEYS)
    camera = _camera(path, top.raw("camera"))
    rotation, translation = np.eye(3), np.zeros(3)
    if top.raw("world_from_camera", None) is not None:
        pose = _Fields(path, "world_from_camera", top.raw("world_from_camera"), POSE_KEYS)
        rotation = pose.array("R", (3, 3), np.eye(3))
        translation = pose.array("t", (3,), np.zeros(3))
    gravity = top.array("gravity", (3,), None)
    ball = _ball(path, top.raw("ball", {}))
    planes = _planes(path, top.raw("planes", []))
    try:
        return Scene(
            camera=camera,
            rotation=rotation,
            translation=translation,
            gravity=gravity,
            ball=ball,
            planes=planes,
        )
    except ValueError as error:
        raise InputError(path, None, "world_from_camera.R", str(error)) from None


def scene_to_dict(scene: Scene) -> dict[str, Any]:
    """The JSON-ready form of a scene; :func:`scene_from_dict` reads it back exactly."""
    camera = scene.camera
    return {
        "camera": {
            "width": camera.width,
            "height": camera.height,
            "fx": camera.fx,
            "fy": camera.fy,
            "cx": camera.cx,
            "cy": camera.cy,
            "fps": camera.fps,
            "distortion": None if camera.distortion is None else camera.distortion.tolist(),
        },
        "world_from_camera": {"R": scene.rotation.tolist(), "t": scene.translation.tolist()},
        "gravity": np.asarray(scene.gravity).tolist(),
        "ball": {
            "radius": scene.ball.radius,
            "mass": scene.ball.mass,
            "drag_coefficient": scene.ball.drag_coefficient,
        },
        "planes": [
            {
                "name": plane.name,
                "normal": plane.normal.tolist(),
                "offset": plane.offset,
                "restitution": plane.restitution,
                "friction": plane.friction,
                **({} if plane.extent is None else {"extent": plane.extent.tolist()}),
            }
            for plane in scene.planes
        ],
    }


def read_scene(path: str | os.PathLike[str]) -> Scene:
    """Read a scene JSON file (``-`` = standard input); bad JSON → InputError with its line."""
    name = display_name(path)
    text = read_text(path)
    try:
        data = json.loads(text)
    except json.JSONDecodeError as error:
        raise InputError(
            name, error.lineno, None, f"invalid JSON: {error.msg} (column {error.colno})"
        ) from None
    return scene_from_dict(data, name)


_NUMBER_LIST = re.compile(r"\[([-+0-9.eE,\s]*?)\]")


def scene_to_json(scene: Scene) -> str:
    """Indented JSON with each list of numbers on one line (a rotation is three short lines)."""
    text = json.dumps(scene_to_dict(scene), indent=2)

    def one_line(match: re.Match[str]) -> str:
        return "[" + ", ".join(part.strip() for part in match.group(1).split(",")) + "]"

    return _NUMBER_LIST.sub(one_line, text)


def write_scene(path: str | os.PathLike[str], scene: Scene) -> None:
    """Write a scene as indented JSON, atomically."""
    with atomic_write(path, "w") as handle:
        handle.write(scene_to_json(scene) + "\n")
