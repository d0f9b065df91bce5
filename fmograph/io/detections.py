"""Detections files: fmograph's CSV, MOTChallenge ``det.txt``, and the annotated output.

fmograph CSV (header required, columns in any order, extra columns ignored)::

    frame,t,u,v,w,h,conf,depth,depth_sigma
    0,0.0,640.5,360.2,18.1,18.3,0.91,4.512,0.061
    1,0.0166667,652.0,351.9,18.0,18.2,0.88,,

Only ``frame, u, v`` are required.  ``t`` defaults to ``frame / fps``; ``w, h`` to NaN;
``conf`` to 1; ``depth`` (metres, z-depth of the ball's visible surface) to missing.  An empty,
NaN, ±inf or non-positive depth is read as missing (NaN): that is what depth cameras write
when they have no depth.  ``depth_sigma`` (optional; metres) is the sensor's 1-σ of each depth:
without the column ``Detections.depth_sigma`` is None and the smoother uses its own σ(z); with
it, every row that has a depth needs a positive finite σ (rows without depth may leave it empty).
Several rows may share a frame (several candidates); an exact
duplicate row is an error, and so are frames out of order.

MOTChallenge ``det.txt`` (no header; ``frame,id,left,top,width,height,conf[,x,y,z]``): the
box centre becomes ``u, v``, there is no depth, and the MOT world coordinates are ignored.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from fmograph.errors import InputError
from fmograph.io.csvtable import (
    CsvTable,
    display_name,
    looks_numeric,
    parse_csv_table,
    read_text,
    write_csv_table,
)
from fmograph.model import Detections, DetectionVerdicts, time_unit_problem

DETECTION_COLUMNS: tuple[str, ...] = ("frame", "t", "u", "v", "w", "h", "conf", "depth")
OPTIONAL_COLUMNS: tuple[str, ...] = ("depth_sigma",)
REQUIRED_COLUMNS: tuple[str, ...] = ("frame", "u", "v")
MOT_COLUMNS: tuple[str, ...] = ("frame", "id", "left", "top", "width", "height", "conf", "x", "y", "z")
MOT_MIN_FIELDS = 6  # frame, id and the box; conf and the 3D columns are often left out
ANNOTATION_COLUMNS: tuple[str, ...] = ("accepted", "mahalanobis", "depth_accepted", "reason")


def _first_fields(text: str) -> list[str]:
    first = next((line for line in text.splitlines() if line.strip()), "")
    return [field.strip().lower() for field in (first.split(",") if "," in first else first.split())]


def _mot_name(name: str) -> str:
    # The MOTChallenge papers name the box columns bb_left, bb_top, bb_width, bb_height.
    return name[3:] if name.startswith("bb_") else name


def _is_mot(fields: list[str], path: str | os.PathLike[str]) -> bool:
    """MOT files have no header (the first line is all numbers) or a header naming the box's left/top."""
    if fields and all(looks_numeric(field) for field in fields):
        return True
    names = {_mot_name(field) for field in fields}
    if "u" in names:
        return False
    return {"left", "top"} <= names or Path(os.fspath(path)).suffix.lower() == ".txt"


def _times(table: CsvTable, frame: np.ndarray, fps: float | None) -> np.ndarray:
    """``t`` from the file where given, else ``frame / fps``."""
    if fps is not None and not fps > 0:
        raise ValueError(f"fps must be positive, got {fps}")
    if table.has("t"):
        # Empty or NaN cells fall back to frame / fps; an infinite time is a broken writer.
        t = table.floats("t", empty=np.nan)
        if np.any(np.isinf(t)):
            raise table.error(int(np.flatnonzero(np.isinf(t))[0]), "t", "must be a finite time in seconds")
    else:
        t = np.full(len(table), np.nan)
    missing = np.isnan(t)
    if np.any(missing):
        if fps is None:
            row = int(np.flatnonzero(missing)[0])
            what = "empty" if table.has("t") else "column missing"
            raise InputError(
                table.path,
                table.lines[row] if table.has("t") else table.header_line,
                "t",
                f"{what} and no fps given to derive t = frame / fps",
            )
        t[missing] = frame[missing] / fps
    return t


def _depth(table: CsvTable) -> np.ndarray:
    if not table.has("depth"):
        return np.full(len(table), np.nan)
    depth = table.floats("depth", empty=np.nan)
    # Depth cameras write 0, NaN or ±inf for "no depth here"; all of them mean missing.
    depth[~(np.isfinite(depth) & (depth > 0))] = np.nan
    return depth


def _depth_sigma(table: CsvTable, depth: np.ndarray) -> np.ndarray | None:
    """The optional per-row depth σ: None without the column; NaN on rows without depth."""
    if not table.has("depth_sigma"):
        return None
    sigma = table.floats("depth_sigma", empty=np.nan)
    with np.errstate(invalid="ignore"):
        negative = np.flatnonzero((sigma < 0) | np.isinf(sigma))
    if negative.size:
        row = int(negative[0])
        message = f"must be a non-negative finite σ in metres, got {sigma[row]!r}"
        raise table.error(row, "depth_sigma", message)
    has_depth = np.isfinite(depth)
    unusable = np.flatnonzero(has_depth & ~(sigma > 0))
    if unusable.size:
        row = int(unusable[0])
        raise table.error(row, "depth_sigma", "a row with a depth needs a positive σ (or drop the column)")
    sigma[~has_depth] = np.nan  # a σ of a missing depth means nothing
    return sigma


def _check_order_and_duplicates(table: CsvTable, frame: np.ndarray, values: np.ndarray) -> None:
    """Frames must not decrease; two identical rows are a writer's bug, not two candidates."""
    backwards = np.flatnonzero(np.diff(frame) < 0)
    if backwards.size:
        row = int(backwards[0]) + 1
        raise table.error(row, "frame", f"frames not sorted: {frame[row]} after {frame[row - 1]}")
    seen: dict[tuple[object, ...], int] = {}
    for row in range(len(table)):
        # NaN != NaN, so key rows on their text form, where two missing cells are equal.
        key = (int(frame[row]), *(repr(float(value)) for value in values[row]))
        if key in seen:
            raise table.error(row, None, f"duplicate of the row on line {table.lines[seen[key]]}")
        seen[key] = row


def _check_times(table: CsvTable, frame: np.ndarray, t: np.ndarray) -> None:
    """Time must increase from one frame to the next (and agree within a frame)."""
    new_frame = np.diff(frame) > 0
    bad = np.flatnonzero((new_frame & (np.diff(t) <= 0)) | (~new_frame & (np.diff(t) != 0)))
    if bad.size:
        row = int(bad[0]) + 1
        what = "must increase with frame" if frame[row] != frame[row - 1] else "differs within one frame"
        raise table.error(row, "t", f"{what}: {float(t[row])!r} after {float(t[row - 1])!r}")


def _from_fmograph_table(table: CsvTable, fps: float | None) -> Detections:
    table.require(*REQUIRED_COLUMNS)
    frame = table.integers("frame")
    u = table.floats("u", finite=True)
    v = table.floats("v", finite=True)
    nan = np.full(len(table), np.nan)
    w = table.floats("w", empty=np.nan) if table.has("w") else nan
    h = table.floats("h", empty=np.nan) if table.has("h") else nan
    conf = confidence_column(table) if table.has("conf") else np.ones(len(table))
    depth = _depth(table)
    depth_sigma = _depth_sigma(table, depth)
    t = _times(table, frame, fps)
    _check_order_and_duplicates(table, frame, np.column_stack([t, u, v, w, h, conf, depth]))
    _check_times(table, frame, t)
    problem = time_unit_problem(frame, t, fps) if fps is not None else None
    if problem is not None:
        raise InputError(table.path, None, "t", problem)
    return Detections(frame=frame, t=t, u=u, v=v, w=w, h=h, conf=conf, depth=depth, depth_sigma=depth_sigma)


def confidence_column(table: CsvTable) -> np.ndarray:
    """The ``conf`` column (1 where empty): a detector's score in [0, 1], so a finite number and not
    negative (a raw score such as an SVM margin needs rescaling first)."""
    conf = table.floats("conf", empty=1.0, finite=True)
    negative = np.flatnonzero(conf < 0)
    if negative.size:
        row = int(negative[0])
        message = f"a detector score must not be negative ({float(conf[row])!r}); rescale it to [0, 1]"
        raise table.error(row, "conf", message)
    return conf


def _from_mot_table(table: CsvTable, fps: float | None) -> Detections:
    frame = table.integers("frame")
    left = table.floats("left", finite=True)
    top = table.floats("top", finite=True)
    width = table.floats("width", finite=True)
    height = table.floats("height", finite=True)
    conf = confidence_column(table)
    ids = table.floats("id", empty=-1.0)
    u = left + width / 2.0
    v = top + height / 2.0
    _check_order_and_duplicates(table, frame, np.column_stack([ids, left, top, width, height, conf]))
    if fps is None:
        raise InputError(table.path, None, "t", "MOT files have no times: give fps to derive t = frame / fps")
    return Detections.from_arrays(frame, u, v, fps=fps, w=width, h=height, conf=conf)


def read_detections(path: str | os.PathLike[str], fps: float | None = None) -> Detections:
    """Read detections from an fmograph CSV or a MOTChallenge det.txt (``-`` = standard input).

    The format is recognised from the first line: numbers or MOT box columns (``left, top``)
    mean MOT, as does a ``.txt`` name whose header has no ``u`` column; otherwise fmograph CSV.
    ``fps`` is needed when ``t`` is absent.  Raises :class:`InputError` with file, line and
    column for anything malformed.
    """
    text = read_text(path)
    name = display_name(path)
    fields = _first_fields(text)
    if not _is_mot(fields, path):
        return _from_fmograph_table(parse_csv_table(text, name), fps)
    if all(looks_numeric(field) for field in fields):
        table = parse_csv_table(text, name, column_names=MOT_COLUMNS, min_fields=MOT_MIN_FIELDS)
    else:
        table = parse_csv_table(text, name)
        table = CsvTable(
            table.path,
            tuple(_mot_name(c) for c in table.columns),
            table.header_line,
            table.cells,
            table.lines,
        )
        table.require("frame", "left", "top", "width", "height")
        for optional in ("conf", "id"):
            if not table.has(optional):
                table = _with_column(table, optional)
    return _from_mot_table(table, fps)


def _with_column(table: CsvTable, column: str) -> CsvTable:
    """The table with an extra all-empty column (optional MOT columns left out of a header)."""
    cells = tuple((*row, "") for row in table.cells)
    return CsvTable(table.path, (*table.columns, column), table.header_line, cells, table.lines)


def _detection_columns(detections: Detections) -> dict[str, np.ndarray]:
    columns = {name: getattr(detections, name) for name in DETECTION_COLUMNS}
    if detections.depth_sigma is not None:
        columns["depth_sigma"] = detections.depth_sigma
    return columns


def write_detections(path: str | os.PathLike[str], detections: Detections) -> None:
    """Write detections as fmograph CSV (missing depth, σ and sizes as empty cells), atomically.

    The ``depth_sigma`` column is written only when the detections carry one."""
    write_csv_table(path, _detection_columns(detections))


def write_annotated(
    path: str | os.PathLike[str], detections: Detections, verdicts: DetectionVerdicts
) -> None:
    """Detections with what the tracker decided: ``accepted`` 0/1, ``mahalanobis`` (empty where
    not computed), ``depth_accepted`` 0/1 and ``reason`` (empty when accepted)."""
    if len(verdicts.accepted) != len(detections):
        raise ValueError(f"{len(verdicts.accepted)} verdicts for {len(detections)} detections")
    columns = _detection_columns(detections)
    columns.update(
        accepted=verdicts.accepted,
        mahalanobis=verdicts.mahalanobis,
        depth_accepted=verdicts.depth_accepted,
        reason=verdicts.reason,
    )
    write_csv_table(path, columns)
