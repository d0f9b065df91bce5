"""Detections files: fmograph CSV, MOT det.txt, validation errors, annotated output."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest

from fmograph.errors import InputError
from fmograph.io.detections import read_detections, write_annotated, write_detections
from fmograph.model import Detections, DetectionVerdicts


def write(tmp_path: Path, text: str, name: str = "detections.csv") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def error_of(path: Path, fps: float | None = 60.0) -> InputError:
    with pytest.raises(InputError) as caught:
        read_detections(path, fps=fps)
    return caught.value


def test_round_trip_is_exact(tmp_path: Path) -> None:
    original = Detections(
        frame=np.array([0, 1, 1, 4]),
        t=np.array([0.0, 1 / 60, 1 / 60, 4 / 60]),
        u=np.array([640.123456789, 1.0 / 3.0, 12.0, 900.5]),
        v=np.array([360.0, 2.0 / 3.0, 13.0, 100.25]),
        w=np.array([10.0, np.nan, 11.0, 9.5]),
        h=np.array([10.0, np.nan, 11.0, 9.5]),
        conf=np.array([0.9, 0.5, 0.25, 1.0]),
        depth=np.array([4.2, np.nan, 5.1, 3.3]),
    )
    path = tmp_path / "out.csv"
    write_detections(path, original)
    back = read_detections(path)
    for name in ("frame", "t", "u", "v", "w", "h", "conf", "depth"):
        np.testing.assert_array_equal(getattr(back, name), getattr(original, name), err_msg=name)


def test_only_frame_u_v_are_required(tmp_path: Path) -> None:
    detections = read_detections(write(tmp_path, "frame,u,v\n3,10,20\n6,11,21\n"), fps=30.0)
    np.testing.assert_allclose(detections.t, [0.1, 0.2])
    np.testing.assert_array_equal(detections.conf, [1.0, 1.0])
    assert np.all(np.isnan(detections.depth)) and np.all(np.isnan(detections.w))


def test_columns_in_any_order_any_case_extra_ignored(tmp_path: Path) -> None:
    text = " V , Frame ,note,U\n20,3,hello,10\n"
    detections = read_detections(write(tmp_path, text), fps=30.0)
    assert detections.u.tolist() == [10.0] and detections.v.tolist() == [20.0]


def test_missing_or_invalid_depth_becomes_nan(tmp_path: Path) -> None:
    text = "frame,u,v,depth\n0,1,1,\n1,1,1,nan\n2,1,1,inf\n3,1,1,-inf\n4,1,1,0\n5,1,1,-2.5\n6,1,1,4.25\n"
    depth = read_detections(write(tmp_path, text), fps=60.0).depth
    assert np.all(np.isnan(depth[:6]))
    assert depth[6] == 4.25


def test_empty_t_cells_fall_back_to_frame_over_fps(tmp_path: Path) -> None:
    detections = read_detections(write(tmp_path, "frame,t,u,v\n0,0.0,1,1\n2,,1,1\n"), fps=10.0)
    np.testing.assert_allclose(detections.t, [0.0, 0.2])


def test_several_candidates_per_frame_are_allowed(tmp_path: Path) -> None:
    detections = read_detections(write(tmp_path, "frame,u,v\n0,1,1\n0,50,60\n1,2,2\n"), fps=60.0)
    assert detections.frame.tolist() == [0, 0, 1]


def test_missing_column_names_line_and_field(tmp_path: Path) -> None:
    path = write(tmp_path, "frame,t,x\n0,0,1\n")
    error = error_of(path)
    assert (error.line, error.field) == (1, "u")
    assert str(error) == f"{path}:1: field 'u': missing required columns u, v (header has frame,t,x)"


def test_text_in_a_number_gives_the_exact_one_line_message(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    write(tmp_path, "frame,u,v\n0,1,1\n1,abc,2\n")
    error = error_of(Path("detections.csv"))
    assert str(error) == "detections.csv:3: field 'u': not a number ('abc')"


def test_non_integer_frame_is_rejected(tmp_path: Path) -> None:
    error = error_of(write(tmp_path, "frame,u,v\n0,1,1\n1.5,1,1\n"))
    assert (error.line, error.field) == (3, "frame")
    assert read_detections(write(tmp_path, "frame,u,v\n0,1,1\n1.0,1,1\n"), fps=60.0).frame.tolist() == [0, 1]


def test_infinite_pixel_is_rejected(tmp_path: Path) -> None:
    error = error_of(write(tmp_path, "frame,u,v\n0,1,inf\n"))
    assert (error.line, error.field) == (2, "v")


def test_unsorted_frames(tmp_path: Path) -> None:
    error = error_of(write(tmp_path, "frame,u,v\n0,1,1\n5,1,1\n\n3,1,1\n"))
    assert (error.line, error.field) == (5, "frame")  # the blank line still counts
    assert "not sorted" in error.message


def test_exact_duplicate_row_is_an_error(tmp_path: Path) -> None:
    error = error_of(write(tmp_path, "frame,u,v,depth\n0,1,1,\n1,2,2,\n1,2,2,\n"))
    assert error.line == 4
    assert "duplicate of the row on line 3" in str(error)


def test_wrong_number_of_fields(tmp_path: Path) -> None:
    error = error_of(write(tmp_path, "frame,u,v\n0,1,1\n1,2\n"))
    assert error.line == 3 and "expected 3 fields, got 2" in error.message


def test_no_t_column_and_no_fps(tmp_path: Path) -> None:
    error = error_of(write(tmp_path, "frame,u,v\n0,1,1\n"), fps=None)
    assert error.field == "t"


def test_time_must_increase_with_frame(tmp_path: Path) -> None:
    error = error_of(write(tmp_path, "frame,t,u,v\n0,0.5,1,1\n1,0.5,1,1\n"))
    assert (error.line, error.field) == (3, "t")
    assert error.message.endswith("must increase with frame: 0.5 after 0.5")  # plain numbers, no numpy reprs


@pytest.mark.parametrize(("cell", "message"), [("-0.5", "must not be negative (-0.5)"), ("nan", "finite")])
@pytest.mark.parametrize("name", ["det.csv", "det.txt"])
def test_a_confidence_must_be_a_score(tmp_path: Path, name: str, cell: str, message: str) -> None:
    """A NaN or negative conf left the batch smoother without any track (its confidence rules
    compare means of them); the file and line are named instead, in both formats."""
    csv = f"frame,u,v,conf\n0,1,1,0.5\n1,2,2,{cell}\n"
    mot = f"0,-1,0,0,4,4,0.5\n1,-1,1,1,4,4,{cell}\n"
    error = error_of(write(tmp_path, csv if name == "det.csv" else mot, name), fps=60.0)
    assert (error.line, error.field) == (3 if name == "det.csv" else 2, "conf") and message in error.message


def test_times_in_milliseconds_are_named_not_smoothed(tmp_path: Path) -> None:
    """t in ms at 60 frames/s made every frame a 16 s gap (a track per detection); without fps
    nothing says which unit t is in, so the file is read."""
    path = write(tmp_path, "frame,t,u,v\n0,0,1,1\n1,16.7,2,2\n3,50.0,3,3\n")
    error = error_of(path, fps=60.0)
    assert (error.line, error.field) == (None, "t") and "t must be seconds" in error.message
    assert len(read_detections(path, fps=None)) == 3
    assert len(read_detections(write(tmp_path, "frame,t,u,v\n0,0,1,1\n1,0.004,2,2\n"), fps=60.0)) == 2


def test_empty_file_and_header_only(tmp_path: Path) -> None:
    assert "empty file" in error_of(write(tmp_path, "\n\n")).message
    assert len(read_detections(write(tmp_path, "frame,u,v\n"), fps=60.0)) == 0


def test_not_utf8(tmp_path: Path) -> None:
    path = tmp_path / "binary.csv"
    path.write_bytes(b"frame,u,v\n\xff\xfe\x00\n")
    assert "not UTF-8" in error_of(path).message


def test_stdin(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr("sys.stdin", io.StringIO("frame,u,v,depth\n0,5,6,3.5\n"))
    detections = read_detections("-", fps=60.0)
    assert detections.u.tolist() == [5.0] and detections.depth.tolist() == [3.5]


def test_stdin_errors_name_stdin(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr("sys.stdin", io.StringIO("frame,u,v\n0,x,6\n"))
    with pytest.raises(InputError, match=r"^<stdin>:2: field 'u'"):
        read_detections("-", fps=60.0)


# --- MOTChallenge det.txt ---------------------------------------------------------------------


def test_mot_headerless_gives_box_centres(tmp_path: Path) -> None:
    text = "1,-1,100,200,20,10,0.9,-1,-1,-1\n1,-1,300,50,8,8,0.4,-1,-1,-1\n3,-1,110,205,20,10,0.8,-1,-1,-1\n"
    detections = read_detections(write(tmp_path, text, "det.txt"), fps=30.0)
    assert detections.frame.tolist() == [1, 1, 3]
    np.testing.assert_allclose(detections.u, [110.0, 304.0, 120.0])
    np.testing.assert_allclose(detections.v, [205.0, 54.0, 210.0])
    np.testing.assert_allclose(detections.w, [20.0, 8.0, 20.0])
    np.testing.assert_allclose(detections.conf, [0.9, 0.4, 0.8])
    np.testing.assert_allclose(detections.t, [1 / 30, 1 / 30, 0.1])
    assert np.all(np.isnan(detections.depth))


def test_mot_seven_columns_and_whitespace(tmp_path: Path) -> None:
    detections = read_detections(
        write(tmp_path, "1 -1 100 200 20 10 0.9\n2 -1 102 202 20 10 0.7\n"), fps=60.0
    )
    np.testing.assert_allclose(detections.u, [110.0, 112.0])


def test_mot_with_header(tmp_path: Path) -> None:
    text = "frame,id,bb_left,bb_top,bb_width,bb_height,conf\n1,-1,0,0,10,20,0.5\n"
    detections = read_detections(write(tmp_path, text, "det.csv"), fps=60.0)
    assert (detections.u[0], detections.v[0]) == (5.0, 10.0)


def test_mot_errors_have_lines(tmp_path: Path) -> None:
    error = error_of(write(tmp_path, "1,-1,100,200,20,10,0.9\n2,-1,1e,200,20,10,0.9\n", "det.txt"))
    assert (error.line, error.field) == (2, "left")
    error = error_of(write(tmp_path, "1,-1,100,200,20\n", "det.txt"))
    assert error.line == 1 and "fields" in error.message


def test_mot_needs_fps(tmp_path: Path) -> None:
    assert error_of(write(tmp_path, "1,-1,100,200,20,10,0.9\n", "det.txt"), fps=None).field == "t"


# --- annotated output -------------------------------------------------------------------------


def test_write_annotated(tmp_path: Path) -> None:
    detections = Detections.from_arrays(np.array([0, 1, 1]), np.array([1.0, 2.0, 3.0]), np.ones(3), fps=60.0)
    verdicts = DetectionVerdicts(
        accepted=np.array([True, True, False]),
        mahalanobis=np.array([0.5, np.nan, 9.0]),
        depth_accepted=np.array([True, False, False]),
        reason=np.array(["", "", "gate"], dtype=object),
    )
    path = tmp_path / "annotated.csv"
    write_annotated(path, detections, verdicts)
    lines = path.read_text().splitlines()
    assert lines[0] == "frame,t,u,v,w,h,conf,depth,accepted,mahalanobis,depth_accepted,reason"
    assert (
        lines[1].endswith(",1,0.5,1,") and lines[2].endswith(",1,,0,") and lines[3].endswith(",0,9.0,0,gate")
    )
    # The annotated file is still a detections file.
    assert len(read_detections(path)) == 3
    with pytest.raises(ValueError):
        write_annotated(path, detections.subset(np.array([0, 1])), verdicts)


# --- the optional per-detection depth σ ------------------------------------------------------


def test_depth_sigma_round_trips_and_absent_column_gives_none(tmp_path: Path) -> None:
    original = Detections(
        frame=np.array([0, 1, 2]),
        t=np.array([0.0, 1 / 60, 2 / 60]),
        u=np.array([1.0, 2.0, 3.0]),
        v=np.array([1.0, 2.0, 3.0]),
        w=np.full(3, 8.0),
        h=np.full(3, 8.0),
        conf=np.ones(3),
        depth=np.array([4.2, np.nan, 5.1]),
        depth_sigma=np.array([0.061, np.nan, 0.0875]),
    )
    path = tmp_path / "with_sigma.csv"
    write_detections(path, original)
    assert path.read_text().splitlines()[0].endswith(",depth_sigma")
    back = read_detections(path)
    assert back.depth_sigma is not None
    np.testing.assert_array_equal(back.depth_sigma, original.depth_sigma)

    plain = tmp_path / "plain.csv"
    write_detections(plain, Detections(**{**original.__dict__, "depth_sigma": None}))
    assert "depth_sigma" not in plain.read_text().splitlines()[0]
    assert read_detections(plain).depth_sigma is None


def test_depth_sigma_of_a_missing_depth_is_dropped(tmp_path: Path) -> None:
    text = "frame,u,v,depth,depth_sigma\n0,1,1,,0.2\n1,1,1,0,\n"
    detections = read_detections(write(tmp_path, text), fps=60.0)
    assert detections.depth_sigma is not None and np.all(np.isnan(detections.depth_sigma))


@pytest.mark.parametrize(
    ("cell", "message"),
    [("-0.1", "non-negative"), ("inf", "non-negative"), ("abc", ""), ("", "positive σ"), ("0", "positive σ")],
)
def test_bad_depth_sigma_names_file_line_and_field(tmp_path: Path, cell: str, message: str) -> None:
    path = write(tmp_path, f"frame,u,v,depth,depth_sigma\n0,1,1,4.0,0.1\n1,2,2,4.1,{cell}\n")
    error = error_of(path)
    assert error.line == 3 and error.field == "depth_sigma"
    assert message in str(error)
    assert "detections.csv" in str(error)


def test_detections_carry_depth_sigma_through_subset_and_check_it() -> None:
    detections = Detections.from_arrays(
        np.array([0, 1, 2]), np.zeros(3), np.zeros(3), fps=60.0,
        depth=np.array([1.0, 2.0, 3.0]), depth_sigma=np.array([0.1, 0.2, 0.3]),
    )  # fmt: skip
    assert detections.subset(np.array([False, True, True])).depth_sigma.tolist() == [0.2, 0.3]
    assert detections.subset(np.array([2])).depth_sigma.tolist() == [0.3]
    assert Detections.from_arrays(np.array([0]), np.zeros(1), np.zeros(1), fps=60.0).depth_sigma is None
    with pytest.raises(ValueError, match="depth_sigma"):
        Detections.from_arrays(np.array([0, 1]), np.zeros(2), np.zeros(2), fps=60.0, depth_sigma=np.ones(3))
    with pytest.raises(ValueError, match="non-negative"):
        Detections.from_arrays(np.array([0]), np.zeros(1), np.zeros(1), fps=60.0, depth_sigma=-np.ones(1))
