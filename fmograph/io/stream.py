"""Line-by-line detections in, track rows out: the streaming side of ``fmograph smooth -``.

The input is fmograph's detections CSV (:mod:`fmograph.io.detections`: a header, then
``frame, t, u, v, w, h, conf, depth`` rows; only ``frame, u, v`` required) arriving as a live
stream.  A frame's candidates are complete when a row of a later frame arrives, when a blank
line arrives (a detector may write one after each frame so that the frame is processed at
once), or at the end of the input.  Rows are validated as the file reader validates them; a
bad row raises :class:`~fmograph.errors.InputError` with its line number.

The output is the track CSV of :mod:`fmograph.io.track` (same header and columns), one line per
estimate, flushed as soon as it is written.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Iterator
from typing import TextIO

import numpy as np

from fmograph.errors import InputError
from fmograph.io.csvtable import CsvTable, format_column, normalise_name
from fmograph.io.detections import REQUIRED_COLUMNS, confidence_column
from fmograph.io.track import TRACK_COLUMNS, track_columns
from fmograph.model import Detections, Scene, Track

STREAM_NAME = "<stdin>"


def read_detection_stream(handle: TextIO, fps: float, path: str = STREAM_NAME) -> Iterator[Detections]:
    """Yield each frame's detections (one :class:`Detections` per frame) as soon as it is complete.

    Frames without a row yield nothing; frames must not decrease; ``t`` defaults to frame/fps.
    """
    if not fps > 0:
        raise ValueError(f"fps must be positive, got {fps}")
    header: tuple[str, ...] | None = None
    header_line = 0
    rows: list[tuple[float, ...]] = []
    seen: set[tuple[str, ...]] = set()
    done_frame, done_t = -1, -math.inf  # the last frame yielded
    line_number = 0
    while True:
        line = handle.readline()
        if not line:
            break
        line_number += 1
        text = line.strip()
        if header is None:
            if text:
                header, header_line = _header(next(csv.reader([text])), path, line_number), line_number
            continue
        if rows and (not text or _frame_of(text, header.index("frame")) != int(rows[-1][0])):
            done_frame, done_t = int(rows[-1][0]), rows[-1][1]
            yield _frame_detections(rows)
            rows, seen = [], set()
        if not text:
            continue
        fields = next(csv.reader([text]))
        if len(fields) != len(header):
            raise InputError(path, line_number, None, f"expected {len(header)} fields, got {len(fields)}")
        table = CsvTable(path, header, header_line, (tuple(fields),), (line_number,))
        row = _parse_row(table, fps)
        frame, t = int(row[0]), row[1]
        if rows and t != rows[-1][1]:
            raise table.error(0, "t", f"differs within one frame: {float(t)!r} after {float(rows[-1][1])!r}")
        if not rows and frame <= done_frame:
            raise table.error(0, "frame", f"frames not sorted: {frame} after {done_frame} was complete")
        if not rows and t <= done_t:
            raise table.error(0, "t", f"must increase with frame: {float(t)!r} after {float(done_t)!r}")
        key = tuple(cell.strip() for cell in fields)
        if key in seen:
            raise table.error(0, None, "duplicate of an earlier row of the same frame")
        seen.add(key)
        rows.append(row)
    if header is None:
        raise InputError(path, None, None, "empty input: no header line")
    if rows:
        yield _frame_detections(rows)


def _frame_of(text: str, column: int) -> int | None:
    """The frame number a row names, without validating the rest (None if it is not readable)."""
    try:
        return int(float(next(csv.reader([text]))[column]))
    except (ValueError, IndexError, StopIteration):
        return None


def _header(fields: list[str], path: str, line: int) -> tuple[str, ...]:
    header = tuple(normalise_name(field) for field in fields)
    missing = [name for name in REQUIRED_COLUMNS if name not in header]
    if missing:
        have = ",".join(header) or "nothing"
        raise InputError(
            path, line, missing[0], f"missing required column(s) {', '.join(missing)} (header has {have})"
        )
    duplicates = sorted({name for name in header if header.count(name) > 1 and name})
    if duplicates:
        raise InputError(path, line, duplicates[0], "column appears more than once in the header")
    return header


def _parse_row(table: CsvTable, fps: float) -> tuple[float, ...]:
    """(frame, t, u, v, w, h, conf, depth) with the file reader's defaults and checks."""
    frame = int(table.integers("frame")[0])
    if frame < 0:
        raise table.error(0, "frame", f"must not be negative ({frame})")
    u = float(table.floats("u", finite=True)[0])
    v = float(table.floats("v", finite=True)[0])

    def optional(name: str, default: float) -> float:
        return float(table.floats(name, empty=default)[0]) if table.has(name) else default

    t = optional("t", math.nan)
    if math.isinf(t):
        raise table.error(0, "t", "must be a finite time in seconds")
    if math.isnan(t):
        t = frame / fps
    depth = optional("depth", math.nan)
    # Depth cameras write 0, NaN or ±inf for "no depth here"; all of them mean missing.
    depth = depth if math.isfinite(depth) and depth > 0 else math.nan
    return (
        float(frame),
        t,
        u,
        v,
        optional("w", math.nan),
        optional("h", math.nan),
        float(confidence_column(table)[0]) if table.has("conf") else 1.0,
        depth,
    )


def _frame_detections(rows: list[tuple[float, ...]]) -> Detections:
    columns = np.array(rows, dtype=float).T
    return Detections(
        frame=columns[0].astype(np.int64),
        t=columns[1],
        u=columns[2],
        v=columns[3],
        w=columns[4],
        h=columns[5],
        conf=columns[6],
        depth=columns[7],
    )


class TrackStreamWriter:
    """Writes track rows (the track CSV columns) to a text stream, flushing after every write."""

    def __init__(self, handle: TextIO, scene: Scene) -> None:
        self._handle = handle
        self._scene = scene
        self._writer = csv.writer(handle, lineterminator="\n")
        self._writer.writerow(TRACK_COLUMNS)
        handle.flush()
        self.rows = 0

    def write(self, track: Track) -> None:
        if len(track) == 0:
            return
        columns = track_columns(track, self._scene)
        cells = [format_column(columns[name]) for name in TRACK_COLUMNS]
        self._writer.writerows(zip(*cells, strict=True))
        self._handle.flush()
        self.rows += len(track)
