"""Scene JSON: defaults, round trip, and one-line errors naming the field (or the JSON line)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from fmograph.errors import InputError
from fmograph.io.scene import read_scene, scene_from_dict, scene_to_dict, write_scene
from fmograph.model import Ball, Camera, Plane, Scene

EXAMPLE = {
    "camera": {
        "width": 1280, "height": 720, "fx": 530.0, "fy": 530.0, "cx": 640.0, "cy": 360.0, "fps": 60,
        "distortion": [0, 0, 0, 0, 0],
    },
    "world_from_camera": {"R": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "t": [0, 0, 0]},
    "gravity": [0, 0, -9.81],
    "ball": {"radius": 0.028575, "mass": 0.0397, "drag_coefficient": 0.5},
    "planes": [{"name": "floor", "normal": [0, 0, 1], "offset": 0.0, "restitution": 0.8, "friction": 0.1}],
}  # fmt: skip


def field_error(data: object) -> InputError:
    with pytest.raises(InputError) as caught:
        scene_from_dict(data, "scene.json")
    return caught.value


def test_the_documented_example_reads() -> None:
    scene = scene_from_dict(EXAMPLE)
    assert scene.camera.width == 1280 and scene.camera.fps == 60.0
    np.testing.assert_array_equal(scene.gravity, [0.0, 0.0, -9.81])
    assert scene.plane("floor").friction == 0.1 and scene.plane("floor").restitution == 0.8
    assert scene.ball.radius == 0.028575


def test_only_camera_is_required_and_defaults_apply() -> None:
    scene = scene_from_dict({"camera": {"width": 640, "height": 480, "fx": 500, "fy": 501}})
    assert (scene.camera.cx, scene.camera.cy, scene.camera.fps) == (320.0, 240.0, 60.0)
    assert scene.camera.distortion is None and scene.planes == ()
    np.testing.assert_array_equal(scene.rotation, np.eye(3))
    np.testing.assert_allclose(scene.gravity, [0.0, 9.81, 0.0])  # camera +y is down
    assert scene.ball == Ball()


def test_round_trip_through_a_file(tmp_path: Path) -> None:
    angle = 0.3
    rotation = np.array([[1, 0, 0], [0, np.cos(angle), -np.sin(angle)], [0, np.sin(angle), np.cos(angle)]])
    scene = Scene(
        camera=Camera(
            1280, 720, 531.5, 530.25, 641.0, 359.5, fps=100.0, distortion=np.array([0.1, -0.2, 0, 0, 0.01])
        ),
        rotation=rotation,
        translation=np.array([1.0, 2.0, 3.0]),
        gravity=np.array([0.0, 0.0, -9.8]),
        ball=Ball(radius=0.02, mass=0.0027, drag_coefficient=0.47),
        planes=(
            Plane("floor", np.array([0.0, 0.0, 1.0]), 0.0, 0.9, 0.2),
            Plane("wall", np.array([1.0, 0, 0]), -2.0),
            Plane("table", np.array([0.0, 0, 1]), 0.76, extent=np.array([[-0.8, -1.4, 0.5], [0.8, 1.4, 1]])),
        ),
    )
    path = tmp_path / "scene.json"
    write_scene(path, scene)
    back = read_scene(path)
    assert scene_to_dict(back) == scene_to_dict(scene)
    np.testing.assert_array_equal(back.rotation, scene.rotation)
    assert json.loads(path.read_text())["planes"][1]["name"] == "wall"
    assert back.plane("wall").extent is None and "extent" not in json.loads(path.read_text())["planes"][1]
    np.testing.assert_array_equal(back.plane("table").extent, [[-0.8, -1.4, 0.5], [0.8, 1.4, 1.0]])


def test_four_term_distortion_gets_k3_zero() -> None:
    data = {"camera": {"width": 10, "height": 10, "fx": 5, "fy": 5, "distortion": [0.1, 0.2, 0.0, 0.0]}}
    np.testing.assert_array_equal(scene_from_dict(data).camera.distortion, [0.1, 0.2, 0.0, 0.0, 0.0])


def test_bad_json_reports_its_line(tmp_path: Path) -> None:
    path = tmp_path / "scene.json"
    path.write_text('{\n  "camera": {"width": 10,\n  "height": 10 "fx": 5}\n}\n')
    with pytest.raises(InputError) as caught:
        read_scene(path)
    assert caught.value.line == 3
    assert str(caught.value).startswith(f"{path}:3: invalid JSON")
    assert "\n" not in str(caught.value)


@pytest.mark.parametrize(
    ("data", "field", "words"),
    [
        ({}, "camera", "required"),
        ([], None, "must be a JSON object"),
        ({"camera": {"width": 10, "height": 10, "fx": "five", "fy": 5}}, "camera.fx", "finite number"),
        ({"camera": {"width": 10, "height": 10, "fx": True, "fy": 5}}, "camera.fx", "finite number"),
        ({"camera": {"width": 10.5, "height": 10, "fx": 5, "fy": 5}}, "camera.width", "integer"),
        ({"camera": {"width": 10, "height": 10, "fx": -5, "fy": 5}}, "camera", "positive"),
        ({"camera": {"width": 10, "height": 10, "fx": 5, "fy": 5, "k1": 0}}, "camera.k1", "unknown key"),
        (
            {"gravty": [0, 0, -9.81], "camera": {"width": 1, "height": 1, "fx": 1, "fy": 1}},
            "gravty",
            "unknown",
        ),
    ],
)
def test_field_errors(data: object, field: str | None, words: str) -> None:
    error = field_error(data)
    assert error.field == field and words in error.message
    assert error.line is None and str(error).startswith("scene.json: ")


def test_pose_gravity_and_plane_errors() -> None:
    camera = {"width": 10, "height": 10, "fx": 5, "fy": 5}
    assert field_error(
        {"camera": camera, "world_from_camera": {"R": [[2, 0, 0], [0, 1, 0], [0, 0, 1]]}}
    ).field == ("world_from_camera.R")
    assert (
        field_error({"camera": camera, "world_from_camera": {"R": [[1, 0], [0, 1]]}}).field
        == "world_from_camera.R"
    )
    assert field_error({"camera": camera, "gravity": [0, 0]}).field == "gravity"
    assert field_error({"camera": camera, "planes": {"name": "floor"}}).field == "planes"
    assert field_error({"camera": camera, "planes": [{"name": "floor"}]}).field == "planes[0].normal"
    bad_restitution = [{"name": "floor", "normal": [0, 0, 1], "restitution": 1.5}]
    assert field_error({"camera": camera, "planes": bad_restitution}).field == "planes[0]"
    twice = [{"name": "w", "normal": [1, 0, 0]}, {"name": "w", "normal": [0, 1, 0]}]
    assert "used twice" in field_error({"camera": camera, "planes": twice}).message
    assert field_error({"camera": camera, "ball": {"radius": 0}}).field == "ball"
    flat = [{"name": "table", "normal": [0, 0, 1], "extent": [[0, 0, 0], [1, 1]]}]
    assert field_error({"camera": camera, "planes": flat}).field == "planes[0].extent"
    inverted = [{"name": "table", "normal": [0, 0, 1], "extent": [[1, 0, 0], [0, 1, 1]]}]
    assert "lower <= upper" in field_error({"camera": camera, "planes": inverted}).message


def test_free_text_keys_are_allowed() -> None:
    scene = scene_from_dict({"name": "court 3", "notes": "left camera", "camera": EXAMPLE["camera"]})
    assert scene.camera.fx == 530.0
