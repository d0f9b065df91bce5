"""The command line: bad input is one line on stderr and exit 2, and a failed run writes nothing."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fmograph.cli import main
from fmograph.io.detections import write_detections
from fmograph.io.scene import write_scene
from fmograph.io.track import read_track
from fmograph.io.truth import write_truth
from fmograph.model import Detections, Scene, Truth

REPO = Path(__file__).resolve().parents[1]
START = np.array([-1.0, -0.5, 5.0])
VELOCITY = np.array([4.0, -3.0, 1.0])


@pytest.fixture
def inputs(tmp_path: Path, floor_scene: Scene, parabola_truth, exact_detections) -> dict[str, Path]:
    truth: Truth = parabola_truth(floor_scene, START, VELOCITY, 40)
    detections: Detections = exact_detections(floor_scene, truth)
    paths = {
        "scene": tmp_path / "scene.json",
        "detections": tmp_path / "detections.csv",
        "truth": tmp_path / "truth.csv",
    }
    write_scene(paths["scene"], floor_scene)
    write_detections(paths["detections"], detections.subset(np.arange(40) != 25))
    write_truth(paths["truth"], truth)
    return paths


def run_cli(*args: str | Path, cwd: Path) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    return subprocess.run(
        [sys.executable, "-m", "fmograph", *map(str, args)],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )


def test_smooth_reference_writes_track_annotations_and_events(
    inputs: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out, annotated, events = tmp_path / "track.csv", tmp_path / "annotated.csv", tmp_path / "events.csv"
    code = main([
        "smooth", str(inputs["detections"]), "--scene", str(inputs["scene"]), "--out", str(out),
        "--mode", "reference", "--forecast", "0.25", "--annotate", str(annotated), "--events", str(events),
    ])  # fmt: skip
    assert code == 0
    summary = capsys.readouterr().err.strip().splitlines()
    assert len(summary) == 1
    assert "55 rows (39 observed, 1 filled, 15 forecast)" in summary[0] and "accepted 39" in summary[0]
    track = read_track(out)
    assert len(track) == 55 and (track.status == "forecast").sum() == 15
    assert annotated.read_text().splitlines()[0].endswith("accepted,mahalanobis,depth_accepted,reason")
    assert events.read_text().startswith("t,plane,track,")


def test_evaluate_table_and_json(
    inputs: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "track.parquet"
    assert main(["smooth", str(inputs["detections"]), "--scene", str(inputs["scene"]), "--out", str(out),
                 "--mode", "reference"]) == 0  # fmt: skip
    capsys.readouterr()
    assert main(["evaluate", str(out), "--truth", str(inputs["truth"]), "--scene", str(inputs["scene"])]) == 0
    table = capsys.readouterr().out
    for label in ("ADE (m)", "ADE (px)", "FDE (m)", "AMD, paper", "AMD, calibrated", "coverage", "p95"):
        assert label in table
    assert main(["evaluate", str(out), "--truth", str(inputs["truth"]), "--json"]) == 0
    metrics = json.loads(capsys.readouterr().out)
    assert metrics["ade_px"] is None and metrics["coverage"] == 1.0
    assert metrics["ade_m"] < 0.01  # one filled frame, the rest exact


def test_online_options_need_online_mode(inputs: dict[str, Path], tmp_path: Path) -> None:
    args = [
        "smooth",
        str(inputs["detections"]),
        "--scene",
        str(inputs["scene"]),
        "--out",
        str(tmp_path / "t.csv"),
    ]
    assert main([*args, "--mode", "reference", "--lag", "0.5"]) == 2
    assert not (tmp_path / "t.csv").exists()


BAD_DETECTIONS = {
    "missing_columns": ("frame,t,x\n0,0,1\n", "field 'u': missing required column"),
    "text_in_number": ("frame,u,v\n0,1,1\n1,abc,2\n", "detections.csv:3: field 'u': not a number ('abc')"),
    "unsorted_frames": ("frame,u,v\n1,1,1\n0,1,1\n", "detections.csv:3: field 'frame': frames not sorted"),
    "duplicate_row": ("frame,u,v\n0,1,1\n0,1,1\n", "detections.csv:3: duplicate of the row on line 2"),
}


@pytest.mark.parametrize("case", sorted(BAD_DETECTIONS))
def test_bad_detections_exit_2_with_one_line(case: str, inputs: dict[str, Path], tmp_path: Path) -> None:
    text, expected = BAD_DETECTIONS[case]
    (tmp_path / "detections.csv").write_text(text)
    result = run_cli(
        "smooth", "detections.csv", "--scene", "scene.json", "--out", "track.csv", "--mode", "reference",
        cwd=tmp_path,
    )  # fmt: skip
    assert result.returncode == 2
    assert "Traceback" not in result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("fmograph: ") and expected in lines[0]
    assert not (tmp_path / "track.csv").exists()


def test_bad_json_and_missing_file_exit_2(inputs: dict[str, Path], tmp_path: Path) -> None:
    (tmp_path / "broken.json").write_text('{"camera": {"width": 10,\n "height": }\n}\n')
    result = run_cli("smooth", "detections.csv", "--scene", "broken.json", "--out", "t.csv", cwd=tmp_path)
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert result.stderr.strip().splitlines() == [result.stderr.strip()]
    assert result.stderr.startswith("fmograph: broken.json:2: invalid JSON")
    result = run_cli("evaluate", "no_such_track.csv", "--truth", "truth.csv", cwd=tmp_path)
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert result.stderr.strip() == "fmograph: no_such_track.csv: No such file or directory"


def test_a_broken_video_is_one_line_without_ffmpegs_own_log(inputs: dict[str, Path], tmp_path: Path) -> None:
    (tmp_path / "rec").mkdir()
    (tmp_path / "rec" / "rgb.mp4").write_bytes(b"\x00" * 1000)  # FFmpeg logs "moov atom not found"
    result = run_cli(
        "track", "rec", "--scene", "scene.json", "--out", "track.csv", "--no-progress", cwd=tmp_path
    )  # fmt: skip
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert result.stderr.strip().splitlines() == ["fmograph: rec/rgb.mp4: field 'rgb': cannot open the video "
                                                  "(not a video, or no decoder)"]  # fmt: skip


def test_a_failed_run_leaves_no_partial_output(inputs: dict[str, Path], tmp_path: Path) -> None:
    out = tmp_path / "track.csv"
    out.write_text("previous result\n")
    # The second output's folder is missing: neither output may appear or change.
    code = main([
        "smooth", str(inputs["detections"]), "--scene", str(inputs["scene"]), "--out", str(out),
        "--mode", "reference", "--annotate", str(tmp_path / "missing" / "annotated.csv"),
    ])  # fmt: skip
    assert code == 2
    assert out.read_text() == "previous result\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "detections.csv",
        "scene.json",
        "track.csv",
        "truth.csv",
    ]


def test_usage_errors_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    assert main([]) == 2
    assert main(["smooth"]) == 2
    assert main(["--help"]) == 0
    assert "smooth" in capsys.readouterr().out


def test_batch_workers_write_the_same_track_and_a_bad_count_exits_2(
    inputs: dict[str, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    tracks = []
    for workers in ("1", "2"):
        out = tmp_path / f"track_{workers}.csv"
        base = ["smooth", str(inputs["detections"]), "--scene", str(inputs["scene"]), "--out", str(out)]
        assert main([*base, "--workers", workers]) == 0
        tracks.append(out.read_text())
    assert tracks[0] == tracks[1] and len(tracks[0].splitlines()) > 30
    capsys.readouterr()
    bad = tmp_path / "bad.csv"
    base = ["smooth", str(inputs["detections"]), "--scene", str(inputs["scene"]), "--out", str(bad)]
    assert main([*base, "--workers", "0"]) == 2
    assert "--workers" in capsys.readouterr().err and not bad.exists()
