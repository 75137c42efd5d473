"""The plain :class:`Recording` (a time column and named reading channels) and its native CSV format.

FORMATS.md, "Recording (CSV)": the first column is ``time`` (s), then one column per reading component named
``<sensor>.<component>``, e.g. ``hand_pose.x, hand_pose.qw, wrist_gonio.angle``. An empty cell or ``nan`` is a
missing reading; sensors at different rates share the time column by leaving cells empty.

Conventions: SI units, time is axis 0 of every array (``time (T,)``, ``values (T, C)``), missing readings are
NaN, never dropped: the shape of a recording does not depend on which readings are present.

Every rejection of a file is a :class:`~kinefuse.model.spec.SpecError` with a one-line message naming the file
and the line and/or column, e.g. ``trial.csv: line 17, column 4 ('hand_pose.z'): not a number: 'abc'``.
"""

from __future__ import annotations

import csv
import io
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from kinefuse.model.spec import SpecError

__all__ = ["Recording", "merge", "read_csv", "write_csv"]

#: Times closer than this (s) in different recordings are taken as the same instant by :func:`merge`.
MERGE_TOLERANCE = 1e-9
_WRITE_BLOCK = 1000  # rows per write in write_csv


def _ro(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class Recording:
    """Readings of several sensors on one time axis.

    ``time``: ``(T,)`` float64, seconds, finite and strictly increasing.
    ``columns``: ``C`` distinct names ``<sensor>.<component>`` (e.g. ``"hand_pose.x"``).
    ``values``: ``(T, C)`` float64 in SI units; NaN where a reading is missing.
    ``source``: where the readings came from (a file name), used in error messages.
    ``ignorable``: columns from marker files (TRC, C3D); when binding to a model, those that match no sensor
    are listed and ignored rather than refused (a lab's marker set rarely equals the model's).

    The arrays are read-only copies; a recording is never modified after it is built.
    """

    time: np.ndarray
    columns: tuple[str, ...]
    values: np.ndarray
    source: str = "<recording>"
    ignorable: frozenset[str] = frozenset()

    def __post_init__(self) -> None:
        src = self.source
        time = np.array(self.time, dtype=np.float64)
        values = np.array(self.values, dtype=np.float64)
        columns = tuple(self.columns)
        if time.ndim != 1:
            raise SpecError(f"{src}: time must be one-dimensional, got shape {time.shape}")
        if values.ndim == 1 and len(columns) == 0 and values.size == 0:
            values = values.reshape(time.shape[0], 0)
        if values.shape != (time.shape[0], len(columns)):
            raise SpecError(
                f"{src}: values must have shape (T, C) = ({time.shape[0]}, {len(columns)}), got {values.shape}"
            )
        for j, name in enumerate(columns):
            if not isinstance(name, str) or "." not in name:
                raise SpecError(f"{src}: column {j + 1}: name {name!r} is not '<sensor>.<component>'")
        if len(set(columns)) != len(columns):
            dup = next(c for i, c in enumerate(columns) if c in columns[:i])
            raise SpecError(f"{src}: duplicate column name {dup!r}")
        if not np.all(np.isfinite(time)):
            i = int(np.flatnonzero(~np.isfinite(time))[0])
            raise SpecError(f"{src}: row {i}: time is not finite ({float(time[i])!r})")
        bad = np.flatnonzero(np.diff(time) <= 0)
        if bad.size:
            i = int(bad[0]) + 1
            raise SpecError(f"{src}: row {i}: time {float(time[i])!r} does not increase (previous {float(time[i - 1])!r})")
        object.__setattr__(self, "time", _ro(time))
        object.__setattr__(self, "values", _ro(values))
        object.__setattr__(self, "columns", columns)
        object.__setattr__(self, "ignorable", frozenset(self.ignorable) & frozenset(columns))

    @property
    def nframes(self) -> int:
        """Number of rows ``T``."""
        return self.time.shape[0]

    def column_index(self, name: str) -> int:
        """Index in ``columns`` (and ``values`` axis 1) of the column ``name``.

        Raises :class:`SpecError` (naming the source) when the recording has no such column.
        """
        try:
            return self.columns.index(name)
        except ValueError:
            raise SpecError(f"{self.source}: no column {name!r}") from None

    def sensor_names(self) -> tuple[str, ...]:
        """The sensors in the recording: the unique prefixes of the column names before the first ``.``, in
        the order of their first column."""
        return tuple(dict.fromkeys(c.split(".", 1)[0] for c in self.columns))

    def select(self, sensor: str, components: Sequence[str]) -> np.ndarray:
        """The readings of one sensor: a new ``(T, k)`` array whose column ``i`` is ``<sensor>.<components[i]>``.

        Raises :class:`SpecError` naming the source and the missing columns when any is absent.
        """
        if isinstance(components, str):
            components = (components,)
        names = [f"{sensor}.{c}" for c in components]
        lookup = {c: j for j, c in enumerate(self.columns)}
        missing = [n for n in names if n not in lookup]
        if missing:
            have = [c for c in self.columns if c.split(".", 1)[0] == sensor]
            hint = f" (it has {', '.join(have)})" if have else " (no columns for this sensor)"
            raise SpecError(f"{self.source}: sensor {sensor!r} needs column(s) {', '.join(missing)}{hint}")
        return self.values[:, [lookup[n] for n in names]].copy()


# --------------------------------------------------------------------------------------------- reading


def _read_text(path: Path) -> str:
    try:
        with open(path, encoding="utf-8-sig", newline="") as f:
            return f.read()
    except FileNotFoundError:
        raise SpecError(f"{path}: no such recording file") from None
    except IsADirectoryError:
        raise SpecError(f"{path}: is a directory, not a recording file") from None
    except PermissionError as e:
        raise SpecError(f"{path}: cannot read: {e.strerror}") from None
    except UnicodeDecodeError as e:
        raise SpecError(f"{path}: not a UTF-8 text file (byte {e.start}: {e.reason})") from None


def _parse_rows(path: Path, text: str) -> tuple[list[list[str]], list[int]]:
    """All non-blank rows with the line number (1-based) each ends on."""
    rows: list[list[str]] = []
    lines: list[int] = []
    if '"' not in text and "\x00" not in text:
        # no quoting: one split per line
        for n, line in enumerate(text.split("\n"), start=1):
            if line.endswith("\r"):
                line = line[:-1]
            if line and not line.isspace():
                rows.append(line.split(","))
                lines.append(n)
        return rows, lines
    reader = csv.reader(io.StringIO(text, newline=""), strict=True)
    try:
        for row in reader:
            if row and not (len(row) == 1 and row[0].strip() == ""):
                rows.append(row)
                lines.append(reader.line_num)
    except csv.Error as e:
        raise SpecError(f"{path}: line {reader.line_num}: malformed CSV: {e}") from None
    return rows, lines


def _to_float(path: Path, cells: np.ndarray, lines: Sequence[int], names: Sequence[str],
              numbers: Sequence[int] | None = None, digit_separators: bool = True,
              shown: int | None = None) -> np.ndarray:
    """Vectorised string -> float64; blank cells become NaN; the first non-numeric cell in file order is a
    one-line error naming its line, its column number (``numbers[j]``, default ``j + 1``) and ``names[j]``.

    ``digit_separators=False`` refuses Python's ``1_000`` (which numpy reads as 1000); ``shown`` cuts the
    quoted cell in the message to that many characters. Shared by the CSV, mapping and Xsens readers."""
    stripped = np.char.strip(np.asarray(cells, dtype=str))
    if stripped.dtype.itemsize < 3 * np.dtype("U1").itemsize:
        stripped = stripped.astype("U3")
    stripped[stripped == ""] = "nan"
    if digit_separators or not np.any(np.char.find(stripped, "_") >= 0):
        try:
            return stripped.astype(np.float64)
        except ValueError:
            pass
    for i in range(stripped.shape[0]):  # error path only: find the first bad cell in file order
        for j, cell in enumerate(stripped[i]):
            cell = str(cell)
            try:
                if not digit_separators and "_" in cell:
                    raise ValueError
                np.array(cell).astype(np.float64)
            except ValueError:
                col = numbers[j] if numbers is not None else j + 1
                text = cell if shown is None else cell[:shown]
                raise SpecError(f"{path}: line {lines[i]}, column {col} ({names[j]!r}): not a number: {text!r}"
                                ) from None
    raise AssertionError("unreachable")  # pragma: no cover


def _check_header(path: Path, header: list[str], hline: int) -> None:
    if header[0] != "time":
        raise SpecError(f"{path}: line {hline}, column 1: first column must be 'time', got {header[0]!r}")
    seen: dict[str, int] = {}
    for j, name in enumerate(header[1:], start=2):
        if name in seen:
            raise SpecError(
                f"{path}: line {hline}, column {j}: duplicate column name {name!r} (also column {seen[name]})"
            )
        seen[name] = j
        sensor, dot, component = name.partition(".")
        if not dot or not sensor or not component:
            what = "empty column name" if not name else f"column name {name!r}"
            raise SpecError(
                f"{path}: line {hline}, column {j}: {what} is not '<sensor>.<component>' (e.g. 'hand_pose.x')"
            )


def _fast_table(text: str, ncols: int) -> np.ndarray | None:
    """The data rows of a plain file (no quotes, no blank cells other than empty ones) parsed by numpy's C
    reader, or None where anything is unusual; the careful path then parses the file and names any error."""
    if '"' in text:
        return None
    start = text.find("\n")
    if start < 0:
        return None
    body = text[start + 1 :]
    if "\r" in body:
        body = body.replace("\r\n", "\n")
    if not body.endswith("\n"):
        body += "\n"
    # empty cells -> "nan" (",,," needs two passes: replace() does not overlap matches)
    body = body.replace(",,", ",nan,")
    if ",," in body:
        body = body.replace(",,", ",nan,")
    body = body.replace(",\n", ",nan\n")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # e.g. "input contained no data"
            data = np.loadtxt(io.StringIO(body), delimiter=",", comments=None, dtype=np.float64, ndmin=2)
    except Exception:  # noqa: BLE001 - any rejection: the careful path explains it
        return None
    if data.shape[0] == 0 or data.shape[1] != ncols:
        return None
    return data


def _time_ok(time: np.ndarray) -> bool:
    return bool(np.all(np.isfinite(time)) and np.all(np.diff(time) > 0))


def read_csv(path: str | Path) -> Recording:
    """Read a native kinefuse recording (FORMATS.md, "Recording (CSV)").

    The header's first column must be ``time`` (s); every other column is named ``<sensor>.<component>``
    (surrounding spaces are ignored). A cell that is empty, blank or ``nan`` is a missing reading (NaN); a
    non-finite reading (``inf``, ``-inf``) is treated as missing too. Blank lines are skipped. Cells may be
    quoted as the ``csv`` module writes them.

    Errors (each a one-line :class:`SpecError` naming the file and the line and/or column): missing or
    unreadable file, empty file, header without data rows, first column not ``time``, a duplicate column name,
    a column name without a dot, a row with the wrong number of cells, a non-numeric cell, a missing or
    non-finite time, a time that does not increase strictly from the previous row.

    A plain file is parsed by numpy's C reader; anything it rejects is parsed again by a careful reader that
    accepts what the format allows (quotes, blank cells) and names the line and column of what it does not.
    """
    path = Path(path)
    text = _read_text(path)
    first = text.split("\n", 1)[0]
    if '"' not in first and first.strip():
        header = [c.strip() for c in first.rstrip("\r").split(",")]
        _check_header(path, header, 1)
        data = _fast_table(text, len(header))
        if data is not None and _time_ok(data[:, 0]):
            values = data[:, 1:]
            values[~np.isfinite(values)] = np.nan
            return Recording(data[:, 0], tuple(header[1:]), values, str(path))

    rows, lines = _parse_rows(path, text)
    if not rows:
        raise SpecError(f"{path}: empty file (expected a header line starting with 'time')")
    header, hline = [c.strip() for c in rows[0]], lines[0]
    _check_header(path, header, hline)
    rows, lines = rows[1:], lines[1:]
    if not rows:
        raise SpecError(f"{path}: no data rows after the header (line {hline})")
    ncols = len(header)
    for row, n in zip(rows, lines):
        if len(row) != ncols:
            raise SpecError(f"{path}: line {n}: {len(row)} cells, expected {ncols} (as in the header)")

    data = _to_float(path, np.array(rows, dtype=str), lines, header)
    time = data[:, 0]
    bad = np.flatnonzero(~np.isfinite(time))
    if bad.size:
        i = int(bad[0])
        what = "missing time" if np.isnan(time[i]) else f"time is not finite ({rows[i][0].strip()!r})"
        raise SpecError(f"{path}: line {lines[i]}, column 1 ('time'): {what}")
    bad = np.flatnonzero(np.diff(time) <= 0)
    if bad.size:
        i = int(bad[0]) + 1
        raise SpecError(
            f"{path}: line {lines[i]}, column 1 ('time'): time {float(time[i])!r} is not after {float(time[i - 1])!r} "
            f"(line {lines[i - 1]}); times must increase strictly"
        )
    values = data[:, 1:]
    values[~np.isfinite(values)] = np.nan
    return Recording(time, tuple(header[1:]), values, str(path))


# --------------------------------------------------------------------------------------------- writing


def write_csv(path: str | Path, time: np.ndarray, columns: Sequence[str], values: np.ndarray) -> None:
    """Write a recording (or any ``time`` + named columns table, e.g. ``states.csv``) as CSV.

    ``time`` ``(T,)`` s, ``columns`` ``C`` names, ``values`` ``(T, C)``. The header is ``time,<columns>``;
    numbers are written in Python's shortest round-trip form (reading the file back gives the same float64
    bits); NaN is written as an empty cell (``inf`` is written as ``inf``, which :func:`read_csv` reads as
    missing).
    """
    time = np.asarray(time, dtype=np.float64)
    values = np.asarray(values, dtype=np.float64)
    columns = list(columns)
    if time.ndim != 1:
        raise ValueError(f"write_csv({path}): time must be one-dimensional, got shape {time.shape}")
    if values.ndim == 1 and not columns and values.size == 0:
        values = values.reshape(time.shape[0], 0)
    if values.shape != (time.shape[0], len(columns)):
        raise ValueError(
            f"write_csv({path}): values must have shape ({time.shape[0]}, {len(columns)}), got {values.shape}"
        )
    for name in columns:
        if not isinstance(name, str) or not name or name == "time" or any(ch in name for ch in ',"\r\n'):
            raise ValueError(f"write_csv({path}): bad column name {name!r}")
    if len(set(columns)) != len(columns):
        raise ValueError(f"write_csv({path}): duplicate column names")
    if not np.all(np.isfinite(time)):
        raise ValueError(f"write_csv({path}): time must be finite")
    # repr(float) is the shortest string that reads back to the same float; "nan" tokens become empty cells
    # (the time column is finite, so every nan follows a comma and no other token starts with "nan"). Rows go
    # out in blocks, so that a long trial's text is never all in memory at once.
    with open(path, "w", encoding="utf-8", newline="\n") as f:
        f.write(",".join(["time", *columns]) + "\n")
        for start in range(0, time.shape[0], _WRITE_BLOCK):
            block = np.column_stack([time[start:start + _WRITE_BLOCK], values[start:start + _WRITE_BLOCK]])
            f.write("".join(",".join(map(repr, row)).replace(",nan", ",") + "\n" for row in block.tolist()))


# --------------------------------------------------------------------------------------------- merging


def merge(recordings: Iterable[Recording], tolerance: float = MERGE_TOLERANCE) -> Recording:
    """Fuse several recordings on one timeline.

    The merged time axis is the sorted union of all times; times of different recordings less than
    ``tolerance`` seconds apart are one instant (the earliest of them is kept), so that clocks computed in
    slightly different ways (``k / 100`` and ``k * 0.01``) share rows. Columns are concatenated in the order
    of the recordings; a cell is NaN where its recording has no reading at that time. A column name that
    appears in two recordings is a :class:`SpecError` naming both sources.
    """
    recs = list(recordings)
    if not recs:
        raise ValueError("merge: no recordings")
    if len(recs) == 1:
        return recs[0]
    owner: dict[str, str] = {}
    for r in recs:
        for c in r.columns:
            if c in owner:
                raise SpecError(
                    f"{r.source}: column {c!r} is also in {owner[c]}; each reading must come from one file"
                )
            owner[c] = r.source
    all_t = np.concatenate([r.time for r in recs])
    order = np.argsort(all_t, kind="stable")
    sorted_t = all_t[order]
    new = np.concatenate([[True], np.diff(sorted_t) > tolerance])
    cluster_sorted = np.cumsum(new) - 1
    cluster = np.empty_like(cluster_sorted)
    cluster[order] = cluster_sorted
    time = sorted_t[new]
    ncols = sum(len(r.columns) for r in recs)
    values = np.full((time.shape[0], ncols), np.nan)
    start = col = 0
    for r in recs:
        rows = cluster[start : start + r.nframes]
        if rows.size > 1 and np.any(np.diff(rows) == 0):
            i = int(np.flatnonzero(np.diff(rows) == 0)[0])
            raise SpecError(
                f"{r.source}: rows {i} and {i + 1} (times {float(r.time[i])!r}, {float(r.time[i + 1])!r}) are closer than the "
                f"merge tolerance {tolerance} s"
            )
        values[rows, col : col + len(r.columns)] = r.values
        start += r.nframes
        col += len(r.columns)
    columns = tuple(c for r in recs for c in r.columns)
    return Recording(time, columns, values, " + ".join(r.source for r in recs),
                     frozenset().union(*(r.ignorable for r in recs)))
