"""The public Python surface: names, lazy imports, help text, Track.to_pandas, bounce_table, wrappers."""

from __future__ import annotations

import inspect
import pydoc
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

import fmograph
from fmograph.errors import InputError
from fmograph.io.track import TRACK_COLUMNS
from fmograph.model import BounceEvent, Track
from fmograph.reference import ReferenceParams
from fmograph.sim.noise import detections_from_truth
from fmograph.sim.recording import write_simulation
from fmograph.sim.scenarios import SimulatedShot, make_scenario
from fmograph.smoother import smooth as smoother_smooth
from fmograph.smoother.options import SmootherOptions

PUBLIC_FUNCTIONS = (
    "read_detections", "read_scene", "read_recording", "read_track", "smooth", "forecast", "evaluate",
    "bounce_table",
)  # fmt: skip


Smoothed = tuple[fmograph.Detections, Track]


@pytest.fixture(scope="module")
def shot() -> SimulatedShot:
    return make_scenario("1", 0)


@pytest.fixture(scope="module")
def smoothed(shot: SimulatedShot) -> Smoothed:
    detections, _ = detections_from_truth(shot, seed=0)
    return detections, fmograph.smooth(detections, shot.scene, forecast=0.2)


def test_public_names_exist_and_are_exported() -> None:
    for name in (*PUBLIC_FUNCTIONS, "OnlineSmoother", "Track", "Scene", "Detections", "BounceEvent"):
        assert name in fmograph.__all__, name
        assert hasattr(fmograph, name), name
        assert name in dir(fmograph)
    from fmograph.smoother.online import OnlineSmoother

    assert fmograph.OnlineSmoother is OnlineSmoother
    with pytest.raises(AttributeError):
        _ = fmograph.no_such_name  # type: ignore[attr-defined]


def test_import_fmograph_stays_light() -> None:
    code = (
        "import sys, fmograph; heavy = [m for m in ('gtsam', 'cv2', 'pandas', 'matplotlib', 'scipy') "
        "if m in sys.modules]; print(','.join(heavy))"
    )
    heavy = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert heavy.strip() == ""


@pytest.mark.parametrize("name", PUBLIC_FUNCTIONS)
def test_every_function_is_typed_and_documented_with_an_example(name: str) -> None:
    function = getattr(fmograph, name)
    doc = inspect.getdoc(function) or ""
    assert len(doc.splitlines()) >= 3 and ">>>" in doc, name
    signature = inspect.signature(function)
    assert signature.return_annotation is not inspect.Signature.empty, name
    for parameter in signature.parameters.values():
        assert parameter.annotation is not inspect.Parameter.empty, f"{name}({parameter.name})"


def test_help_of_smooth_is_enough_to_use_it() -> None:
    text = pydoc.render_doc(fmograph.smooth, renderer=pydoc.plaintext)
    for needed in ('"batch"', '"online"', '"reference"', "forecast", "lag", "SmootherOptions", "verdicts",
                   "bounces", "restitution", ">>>"):  # fmt: skip
        assert needed in text, needed
    for method in (Track.to_pandas, Track.plot):
        assert ">>>" in (method.__doc__ or "")


def test_smooth_is_the_smoother_with_checked_options(shot: SimulatedShot) -> None:
    detections, _ = detections_from_truth(shot, seed=0)
    ours = fmograph.smooth(detections, shot.scene, mode="reference", options=ReferenceParams())
    theirs = smoother_smooth(detections, shot.scene, mode="reference")
    np.testing.assert_array_equal(ours.position, theirs.position)
    with pytest.raises(ValueError, match="online"):
        fmograph.smooth(detections, shot.scene, lag=0.3)
    with pytest.raises(TypeError, match="ReferenceParams"):
        fmograph.smooth(detections, shot.scene, mode="reference", options=SmootherOptions())
    with pytest.raises(TypeError, match="SmootherOptions"):
        fmograph.smooth(detections, shot.scene, options=ReferenceParams())


def test_to_pandas_columns_and_values(smoothed: Smoothed, shot: SimulatedShot) -> None:
    _, track = smoothed
    table = track.to_pandas()
    assert list(table.columns) == [c for c in TRACK_COLUMNS if c not in ("u", "v")]
    assert len(table) == len(track)
    np.testing.assert_array_equal(table["frame"], track.frame)
    np.testing.assert_allclose(table[["x", "y", "z"]], track.position)
    np.testing.assert_allclose(table[["vx", "vy", "vz"]], track.velocity)
    np.testing.assert_allclose(table[["sx", "sy", "sz"]], track.position_sigma)
    np.testing.assert_allclose(table["cyz"], track.covariance[:, 1, 2])
    assert set(table["status"]) == {"observed", "filled", "forecast"}
    assert table["status"].map(type).eq(str).all()

    with_pixels = track.to_pandas(shot.scene)
    assert list(with_pixels.columns) == list(TRACK_COLUMNS)
    np.testing.assert_allclose(with_pixels.drop(columns=["u", "v", "status"]), table.drop(columns=["status"]))
    assert np.isfinite(with_pixels["u"]).all()


def test_to_pandas_of_an_empty_track() -> None:
    empty = Track(np.zeros(0, dtype=np.int64), np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3)),
                  np.zeros((0, 6, 6)), np.zeros(0, dtype=object), np.zeros(0, dtype=np.int64))  # fmt: skip
    assert empty.to_pandas().shape == (0, len(TRACK_COLUMNS) - 2)
    assert fmograph.bounce_table(empty).shape == (0, 9)


def test_bounce_table_has_one_row_per_bounce(smoothed: Smoothed) -> None:
    _, track = smoothed
    extra = BounceEvent(t=9.0, plane="hit", track=0)  # no position, no restitution
    track = replace(track, bounces=(*track.bounces, extra))
    table = fmograph.bounce_table(track)
    assert list(table.columns) == ["t", "plane", "track", "x", "y", "z", "speed_before", "speed_after",
                                   "restitution"]  # fmt: skip
    assert len(table) == len(track.bounces) >= 3
    first = track.bounces[0]
    assert table.iloc[0]["plane"] == first.plane
    assert table.iloc[0]["restitution"] == pytest.approx(first.restitution)
    np.testing.assert_allclose(table.iloc[0][["x", "y", "z"]].astype(float), first.position)
    assert np.isnan(table.iloc[-1]["x"]) and np.isnan(table.iloc[-1]["restitution"])


def test_forecast_continues_each_track(smoothed: Smoothed, shot: SimulatedShot) -> None:
    _, track = smoothed
    estimated = track.subset(track.status != "forecast")
    ahead = fmograph.forecast(estimated, shot.scene, 0.25)
    assert set(ahead.status) == {"forecast"}
    assert ahead.frame[0] == estimated.frame.max() + 1
    assert len(ahead) == round(0.25 * shot.scene.camera.fps)
    assert np.all(np.diff(ahead.position_sigma.sum(axis=1)) > 0)  # uncertainty grows
    with pytest.raises(ValueError, match="6×6"):
        fmograph.forecast(replace(estimated, covariance=estimated.position_covariance), shot.scene, 0.1)


def test_readers_and_evaluate_roundtrip(shot: SimulatedShot, tmp_path: Path) -> None:
    detections, labels = detections_from_truth(shot, seed=0)
    paths = write_simulation(shot, tmp_path, detections, labels)
    scene = fmograph.read_scene(paths["scene.json"])
    assert [p.name for p in scene.planes] == [p.name for p in shot.scene.planes]
    read = fmograph.read_detections(paths["detections.csv"], fps=scene.camera.fps)
    np.testing.assert_allclose(read.u, detections.u)
    metrics = fmograph.evaluate(fmograph.smooth(read, scene), shot.truth, scene)
    assert 0 < metrics["ade_m"] < 0.2 and metrics["coverage_visible"] > 0.8
    with pytest.raises(fmograph.errors.InputError):
        fmograph.read_recording(tmp_path / "missing")


@pytest.mark.parametrize("mode", ["batch", "online", "reference"])
@pytest.mark.parametrize(
    ("column", "value", "message"),
    [("t", np.nan, "must be finite"), ("u", np.inf, "must be finite"), ("conf", np.nan, "must be finite"),
     ("conf", -0.5, "must not be negative")],
)  # fmt: skip
def test_rows_without_a_time_pixel_or_confidence_are_bad_input(
    shot: SimulatedShot, mode: str, column: str, value: float, message: str
) -> None:
    """Arrays built in memory are checked as a file's reader checks them: a NaN time was a numpy
    error deep in the batch smoother, a NaN or negative confidence an empty batch track."""
    detections, _ = detections_from_truth(shot, seed=0)
    spoilt = np.asarray(getattr(detections, column), dtype=float).copy()
    spoilt[3] = value
    with pytest.raises(InputError, match=f"field '{column}': {message} \\(row 3"):
        fmograph.smooth(replace(detections, **{column: spoilt}), shot.scene, mode=mode)


def test_times_in_milliseconds_are_bad_input(shot: SimulatedShot) -> None:
    detections, _ = detections_from_truth(shot, seed=0)
    in_ms = replace(detections, t=1000.0 * np.asarray(detections.t))
    with pytest.raises(InputError, match=r"field 't': 16.6+7? s per frame .*t must be seconds"):
        fmograph.smooth(in_ms, shot.scene, mode="reference")
