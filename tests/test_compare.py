"""``fmograph compare`` (one scenario, one seed, a few trackers) and the real-trajectory loader."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fmograph import compare
from fmograph.cli import main
from fmograph.compare import (
    DEFAULT_REAL,
    Comparison,
    DatasetResult,
    markdown,
    parse_scenarios,
    run_comparison,
    target_checks,
    track_breaks,
    write_results,
)
from fmograph.errors import InputError
from fmograph.model import Track, Truth
from fmograph.real import bounce_heights, estimate_table_offset, film, load_real, read_trajectory, table_scene

# --- the comparison ----------------------------------------------------------------------------


def _few_trackers(monkeypatch: pytest.MonkeyPatch) -> None:
    """Only batch, reference and one Kalman smoother, so a test run stays small."""
    every = compare.in_process_runners

    def few() -> dict[str, object]:
        runners = every()
        return {key: runners[key] for key in ("batch", "reference", "kf_gravity_rts")}

    monkeypatch.setattr(compare, "in_process_runners", few)


def test_one_scenario_one_seed_table_and_plots(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    _few_trackers(monkeypatch)
    comparison = run_comparison(("1",), 1, None, mot_runs=("strongsort",), workers=1, command="test")
    (result,) = comparison.datasets
    assert result.runs == 1 and set(result.rows) == {"batch", "reference", "kf_gravity_rts"}
    for row in result.rows.values():
        assert row["scored_runs"] == 1 and 0 < row["coverage"] <= 1 and row["ade_cm"] > 0
        assert row["ms_per_frame"] > 0 and row["breaks"] >= 0
    assert result.failures["strongsort"] == [result.failures["strongsort"][0]]
    assert result.failures["strongsort"][0].startswith("not run:")
    text = markdown(comparison)
    assert "## scenario 1 (corner)" in text and "| fmograph batch |" in text
    assert "| KF-CA (gravity known) + RTS |" in text
    assert "| StrongSORT | not run:" in text and "## Targets" in text
    (check,) = target_checks(comparison)
    assert check.best_key in ("kf_gravity_rts", "")
    written = write_results(comparison, tmp_path)
    assert (tmp_path / "compare.md").read_text(encoding="utf-8") == text
    pngs = sorted(p.name for p in written if p.suffix == ".png")
    assert pngs == ["compare_1_3d.png", "compare_1_image.png"]
    assert all((tmp_path / "plots" / name).stat().st_size > 10_000 for name in pngs)


def test_failing_tracker_is_reported_not_dropped(monkeypatch: pytest.MonkeyPatch) -> None:
    def broken(_detections: object, _scene: object) -> Track:
        raise RuntimeError("boom")

    monkeypatch.setattr(compare, "in_process_runners", lambda: {"batch": broken})
    comparison = run_comparison(("2",), 1, None, mot_runs=(), workers=1)
    (result,) = comparison.datasets
    assert "batch" not in result.rows
    assert result.failures["batch"] == ["failed: RuntimeError: boom"]
    assert "| fmograph batch | failed: RuntimeError: boom |" in markdown(comparison)


def test_targets_need_coverage_and_a_70_percent_cut() -> None:
    rows = {
        "batch": {"ade_cm": 3.0, "coverage": 0.9},
        "reference": {"ade_cm": 50.0, "coverage": 0.9},
        "kf_cv": {"ade_cm": 12.0, "coverage": 0.8},
        "ocsort": {"ade_cm": 1.0, "coverage": 0.05},  # three frames of a flight: not a contender
    }
    result = DatasetResult("x", "x", 1, rows, {}, None, {})
    families = {"batch": "fmograph", "reference": "reference", "kf_cv": "baseline", "ocsort": "baseline"}
    (check,) = target_checks(Comparison([result], dict.fromkeys(rows, "?"), families, [], 0.0, ""))
    assert check.best_key == "kf_cv" and check.reduction == pytest.approx(0.75)
    assert check.beats_baselines and check.beats_reference


def test_track_breaks_count_skips_and_id_changes() -> None:
    frames = np.array([0, 1, 2, 4, 5, 6])
    track = Track(frame=frames, t=frames / 60, position=np.ones((6, 3)), velocity=np.zeros((6, 3)),
                  covariance=np.zeros((6, 3, 3)), status=np.full(6, "observed", dtype=object),
                  track_id=np.array([0, 0, 0, 0, 1, 1]))
    truth = Truth(frame=np.arange(8), t=np.arange(8) / 60, position=np.zeros((8, 3)))
    assert track_breaks(track, truth) == 2


def test_scenario_names_and_cli_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert parse_scenarios("corner, 2,rally") == ("1", "2", "rally")
    assert parse_scenarios("") == ()
    with pytest.raises(InputError, match="unknown scenario"):
        parse_scenarios("7")
    assert main(["compare", "--scenarios", "9", "--out", str(tmp_path)]) == 2
    assert "unknown scenario" in capsys.readouterr().err
    assert main(["compare", "--seeds", "0", "--real", "none", "--out", str(tmp_path)]) == 2
    absent = str(tmp_path / "absent")
    assert main(["compare", "--scenarios", "", "--real", absent, "--out", str(tmp_path)]) == 2


def test_cli_writes_the_table(monkeypatch: pytest.MonkeyPatch, tmp_path: Path,
                              capsys: pytest.CaptureFixture[str]) -> None:
    _few_trackers(monkeypatch)
    code = main(["compare", "--scenarios", "4", "--seeds", "1", "--real", "none", "--no-mot", "--no-plots",
                 "--workers", "1", "--out", str(tmp_path)])
    assert code == 0
    printed = capsys.readouterr().out
    assert "## scenario 4 (far_to_near)" in printed
    assert "`fmograph compare --scenarios 4 --seeds 1 --real none --no-mot --no-plots`" in printed
    assert (tmp_path / "compare.md").exists() and not (tmp_path / "plots").exists()


# --- real trajectories ----------------------------------------------------------------------------


def _bouncing_flight(t: np.ndarray) -> np.ndarray:
    """A table-tennis-like flight along +y: falls onto z = 0 (centre at the 20 mm radius) and rebounds."""
    bounce = 0.25
    falling = 0.02 + 0.28 * (1 - (t / bounce) ** 2)
    rising = 0.02 + 2.0 * (t - bounce) - 4.9 * (t - bounce) ** 2
    z = np.where(t < bounce, falling, rising)
    return np.stack([0.1 * t, -1.2 + 5.0 * t, z], axis=1)


def test_read_trajectory_formats(tmp_path: Path) -> None:
    header = tmp_path / "001.csv"
    header.write_text("Timestamp,X,Y,Z\n12.0,0.1,0.2,0.3\n12.005,0.2,0.3,0.4\n12.005,9,9,9\n12.01,0.3,0.4,0.5\n")
    trajectory = read_trajectory(header)
    assert trajectory is not None and trajectory.repeated_times == 1
    np.testing.assert_allclose(trajectory.t, [0.0, 0.005, 0.01])
    np.testing.assert_allclose(trajectory.position[-1], [0.3, 0.4, 0.5])
    semicolons = tmp_path / "002.csv"
    semicolons.write_text("0.000;0.006;0.946;0.241\n0.007;0.007;0.889;0.233\n")
    assert read_trajectory(semicolons) is not None
    index = tmp_path / "index.csv"
    index.write_text("traj_file,x_spin,y_spin,z_spin\n000.csv,1,2,3\n")
    assert read_trajectory(index) is None
    broken = tmp_path / "003.csv"
    broken.write_text("t,x,y,z\n0,1,2,3\n0.1,1,oops,3\n")
    with pytest.raises(InputError, match=r"003.csv:3: field 'y': not a number"):
        read_trajectory(broken)
    backwards = tmp_path / "004.csv"
    backwards.write_text("t,x,y,z\n0.1,1,2,3\n0.0,1,2,3\n")
    with pytest.raises(InputError, match="must not decrease"):
        read_trajectory(backwards)


def test_film_a_bouncing_flight(tmp_path: Path) -> None:
    t = np.arange(0.0, 0.6, 1 / 180)
    position = _bouncing_flight(t)
    path = tmp_path / "flight.csv"
    np.savetxt(path, np.column_stack([t + 3.0, position]), delimiter=",", header="t,x,y,z", comments="")
    trajectory = read_trajectory(path)
    assert trajectory is not None
    np.testing.assert_allclose(bounce_heights(trajectory), [0.02], atol=1e-3)
    offset, source, count = estimate_table_offset([trajectory], 0.02)
    assert source == "bounce points" and count == 1 and abs(offset) < 1e-3
    scene = table_scene(offset)
    recording = film(trajectory, scene, seed=1)
    assert recording.resampled and recording.dropped_truth_frames == 0
    assert len(recording.truth) == 36  # frames 0 … 35 at 60 fps over 0.594 s
    frame_t = np.arange(36) / 60
    np.testing.assert_allclose(recording.truth.position, _bouncing_flight(frame_t), atol=2e-3)
    assert recording.truth.visible is not None and recording.truth.visible.all()
    true_rows = recording.labels.is_true
    assert true_rows.sum() >= 25  # a few misses at most
    assert scene.plane("table").offset == offset and scene.ball.radius == 0.02
    assert scene.plane("table").extent is not None and scene.plane("floor").offset == offset - 0.76


@pytest.mark.real
@pytest.mark.skipif(not DEFAULT_REAL.is_dir(), reason="../shared/data/real is absent")
def test_real_trajectories_compare(monkeypatch: pytest.MonkeyPatch) -> None:
    dataset = load_real(DEFAULT_REAL, limit=3)
    assert len(dataset.recordings) == 3 and dataset.table_offset_source == "bounce points"
    assert abs(dataset.table_offset) < 0.01 and dataset.bounce_points > 100
    assert all(r.resampled and len(r.truth) > 10 for r in dataset.recordings)
    _few_trackers(monkeypatch)
    comparison = run_comparison((), 1, DEFAULT_REAL, mot_runs=(), real_limit=3, workers=1)
    (result,) = comparison.datasets
    assert result.name == "real" and result.runs == 3
    assert result.rows["batch"]["coverage"] > 0.8
    assert "real table-tennis trajectories" in markdown(comparison)


def _past_the_table_end(scene, seconds: float = 0.55) -> tuple[np.ndarray, np.ndarray]:
    """A drive that clears the far end of the table and falls on below its level (the tracker's own
    gravity + drag, so only the table's edge is under test)."""
    from fmograph.smoother.options import SmootherOptions
    from fmograph.smoother.setup import ballistic_model

    model = ballistic_model(scene, SmootherOptions())
    t = np.arange(0.0, seconds, 1 / 180)
    x = np.array([0.1, 0.3, 0.35, 0.2, 5.0, 0.8])
    states = [x]
    for dt in np.diff(t):
        x = model.propagate(x[None], float(dt))[0]
        states.append(x)
    return t, np.array(states)[:, :3]


@pytest.mark.parametrize("mode", ["batch", "online"])
def test_a_ball_past_the_tables_end_is_not_held_above_its_level(tmp_path: Path, mode: str) -> None:
    """The table has edges: a flight beyond its end drops below the table's level without a bounce.
    With the table as an infinite plane the tracker must keep the ball above it (and fails: the
    online track too, 67 cm against 1.6; since session 23 a tentative picks the ball up below the
    table beside the coasting track and takes over, 4.4 cm, still well off)."""
    from dataclasses import replace

    from fmograph.metrics import position_errors
    from fmograph.real import RealTrajectory
    from fmograph.smoother import smooth

    scene = table_scene(0.0)
    t, position = _past_the_table_end(scene)
    assert position[-1, 2] < -0.3 and position[-1, 1] > 1.6  # ends well below the table, past its end
    trajectory = RealTrajectory("drive", str(tmp_path / "drive.csv"), t, position)
    recording = film(trajectory, scene, seed=3)
    track = smooth(recording.detections, scene, mode=mode)
    errors = position_errors(track, recording.truth)
    assert np.mean(errors) < (0.03 if mode == "batch" else 0.08)
    assert not [b for b in track.bounces if b.plane == "table"]
    endless = replace(scene.plane("table"), extent=None)
    infinite = scene.with_planes((endless, scene.plane("floor")))
    held = position_errors(smooth(recording.detections, infinite, mode=mode), recording.truth)
    assert np.mean(held) > (4 if mode == "batch" else 2) * np.mean(errors)


def test_the_surface_behind_a_ball_past_the_tables_end_is_the_floor() -> None:
    """Seen past the table's end and below its level, the ball has the floor behind it, for the
    tracker's bleed test (``camera.background_depth``) and the simulated sensor's bleed
    (``sim.court.depth_behind``) alike; an endless table would lie in front of it."""
    from dataclasses import replace

    from fmograph.camera import background_depth, project
    from fmograph.sim.court import depth_behind

    scene = table_scene(0.0)
    ball = np.array([[0.2, 3.0, -0.3]])  # its ray clears the table's far edge
    u, v, z = project(scene, ball)
    floor_only = scene.with_planes((scene.plane("floor"),))
    endless = scene.with_planes((replace(scene.plane("table"), extent=None), scene.plane("floor")))
    for surface in (background_depth(scene, u, v)[0], depth_behind(scene, ball)[0]):
        assert surface > z[0]
    np.testing.assert_allclose(background_depth(scene, u, v), background_depth(floor_only, u, v))
    assert background_depth(endless, u, v)[0] < z[0] and depth_behind(endless, ball)[0] < z[0]
    # Over the table it is the table.
    over = np.array([[0.2, -0.5, 0.2]])
    u, v, _ = project(scene, over)
    np.testing.assert_allclose(background_depth(scene, u, v), background_depth(endless, u, v))
