"""OpenSim Storage files (``.sto``, ``.mot``): IK results, OpenSense orientations, marker errors.

The format
----------
A header of free lines up to a line ``endheader`` (any case, surrounding blanks allowed), then one line of
column labels whose first label is ``time``, then one row of numbers per line::

    Coordinates                       <- name (OpenSim 3); OpenSim 4 may write name=... instead, or nothing
    version=1
    nRows=73                          <- data rows
    nColumns=24                       <- columns including time
    inDegrees=yes

    Units are S.I. units (second, meters, Newtons, ...)
    Angles are in degrees.

    endheader
    time<TAB>pelvis_tilt<TAB>...
          0.40000000<TAB>      4.84455933<TAB>...

Header lines of the form ``key=value`` are kept, stripped, in :attr:`Storage.header` (later ones win); other
header lines are free text. Old ``.mot`` files may give the counts as ``datarows N`` / ``datacolumns N``; those
are kept under their own keys and checked like ``nRows`` / ``nColumns``. The name is the first header line when
that line is not ``key=value`` (OpenSim 3), otherwise the ``name=`` value (OpenSim 4), otherwise ``""``.

Rows are tab-separated (cells may be padded with blanks) or, in a line without a tab, whitespace-separated. An
empty cell or ``nan`` is NaN; time must be finite and strictly increasing. With ``DataType=Quaternion`` (OpenSense
orientation files) every cell after time is one quaternion ``w,x,y,z``: four comma-separated numbers, read into
``values[t, c, :]`` in that order (``Vec3``/``UnitVec3``/``Vec6`` cells likewise give 3 or 6 numbers); an empty
or ``nan`` cell is an all-NaN vector.

Conventions
-----------
Values are returned exactly as written: angles stay in the file's unit. ``in_degrees`` reports the header's
``inDegrees`` (``None`` when it has none) and converting to radians is the caller's job. Translations are in
metres, as OpenSim writes them. Every unreadable input raises a one-line
:class:`~kinefuse.model.spec.SpecError` naming the file and, where there is one, the line; header counts that
disagree with the data only warn (OpenSim itself ignores them).
"""

from __future__ import annotations

import difflib
import io
import re
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..model.spec import SpecError

__all__ = ["Storage", "read_sto", "write_mot"]

#: Numbers per cell for each ``DataType`` (keys lower case); a file without ``DataType`` is scalar.
DATA_TYPE_WIDTH = {"double": 1, "float": 1, "quaternion": 4, "vec3": 3, "unitvec3": 3, "vec6": 6}

_KEY_VALUE = re.compile(r"^\s*([A-Za-z_][\w.]*)\s*=(.*)$")
_LEGACY_COUNT = re.compile(r"^\s*(datarows|datacolumns)\s+(\S+)\s*$", re.IGNORECASE)
_NAN_WORDS = {"", "nan", "-nan", "+nan"}
_SHOWN = 40  # characters of a bad cell quoted in a message


@dataclass(frozen=True, eq=False)
class Storage:
    """One Storage file: ``values`` is ``(T, C)`` float64, or ``(T, C, k)`` for vector cells (``k = 4``,
    ``w,x,y,z``, for ``DataType=Quaternion``); ``columns`` are the labels after ``time``."""

    name: str
    time: np.ndarray
    columns: tuple[str, ...]
    values: np.ndarray
    in_degrees: bool | None
    header: dict[str, str] = field(default_factory=dict)
    source: str = "<storage>"

    def __post_init__(self) -> None:
        if self.time.ndim != 1:
            raise ValueError(f"time must be 1-D, got shape {self.time.shape}")
        if self.values.ndim not in (2, 3) or self.values.shape[:2] != (len(self.time), len(self.columns)):
            raise ValueError(f"values shape {self.values.shape} does not match {len(self.time)} rows and "
                             f"{len(self.columns)} columns")

    def column(self, name: str) -> np.ndarray:
        """The values of column ``name``: ``(T,)``, or ``(T, k)`` for vector cells. An unknown name raises
        :class:`SpecError` naming the file and suggesting close labels."""
        try:
            return self.values[:, self.columns.index(name)]
        except ValueError:
            pass
        # Path-like labels (OpenSim 4: "/jointset/hip_r/hip_flexion_r/value") contain the short name as a part.
        close = [c for c in self.columns if name in c.split("/")]
        close += [c for c in difflib.get_close_matches(name, self.columns, n=3) if c not in close]
        if close:
            hint = "did you mean " + ", ".join(repr(c) for c in close[:3]) + "?"
        else:
            shown = ", ".join(repr(c) for c in self.columns[:5])
            hint = f"columns are {shown}" + (", ..." if len(self.columns) > 5 else "")
        raise SpecError(f"{self.source}: no column {name!r}; {hint}")


def read_sto(path: str | Path) -> Storage:
    """Read an OpenSim ``.sto`` / ``.mot`` file (see the module docstring for the format).

    Raises :class:`SpecError` (one line, starting with the path, with the line number where there is one) for: a
    missing or unreadable file, an empty file, no ``endheader``, no column-label line, a first label other than
    ``time``, a row with the wrong number of cells, a cell that is not a number, a vector (quaternion) cell without
    the right count of numbers, and time not finite or not strictly increasing. ``nRows`` / ``nColumns`` (or
    ``datarows`` / ``datacolumns``) disagreeing with the data is only a :func:`warnings.warn` (``UserWarning``):
    OpenSim itself is lenient about them. ``nColumns`` counts time and one per cell (a quaternion is one column).
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except FileNotFoundError:
        raise SpecError(f"{path}: no such file") from None
    except OSError as e:  # a directory, no permission, ...
        raise SpecError(f"{path}: cannot read: {e}") from None
    if not text.strip():
        raise SpecError(f"{path}: empty file")
    lines = [line.rstrip("\r") for line in text.split("\n")]

    end = next((i for i, line in enumerate(lines) if line.strip().lower() == "endheader"), None)
    if end is None:
        raise SpecError(f"{path}: no 'endheader' line in {len(lines)} lines (the header must end with one)")
    header, header_lines, name = _parse_header(lines[:end])

    label_index = next((i for i in range(end + 1, len(lines)) if lines[i].strip()), None)
    if label_index is None:
        raise SpecError(f"{path}: line {end + 1}: no column-label line after 'endheader'")
    label_line = lines[label_index].strip()
    labels = [s.strip() for s in (label_line.split("\t") if "\t" in label_line else label_line.split())]
    at_labels = f"{path}: line {label_index + 1}"
    if labels[0].lower() != "time":
        raise SpecError(f"{at_labels}: first column label is {labels[0][:_SHOWN]!r}, expected 'time'")
    if "" in labels:
        raise SpecError(f"{at_labels}: column {labels.index('') + 1} has an empty label")
    columns = tuple(labels[1:])

    in_degrees = _in_degrees(path, header, header_lines)
    data_type = _lookup(header, "DataType")
    width = 1
    if data_type is not None:
        if data_type.lower() not in DATA_TYPE_WIDTH:
            raise SpecError(f"{path}: line {_line_of(header, header_lines, 'DataType')}: unsupported "
                            f"DataType={data_type!r} (expected one of {', '.join(sorted(DATA_TYPE_WIDTH))})")
        width = DATA_TYPE_WIDTH[data_type.lower()]

    rows = [(i + 1, lines[i]) for i in range(label_index + 1, len(lines)) if lines[i].strip()]
    data = _parse_fast(rows, len(columns), width, tabbed="\t" in label_line)
    if data is None:
        data = _parse_slow(path, rows, labels, width)
    time = data[:, 0].copy()
    values = data[:, 1:].reshape((len(rows), len(columns)) + ((width,) if width > 1 else ()))
    _check_time(path, time, rows)
    _check_counts(path, header, header_lines, len(rows), 1 + len(columns))
    return Storage(name=name, time=time, columns=columns, values=np.ascontiguousarray(values),
                   in_degrees=in_degrees, header=header, source=str(path))


def write_mot(path: str | Path, time: np.ndarray, columns: Sequence[str], values: np.ndarray,
              name: str = "Coordinates", in_degrees: bool = True) -> None:
    """Write a ``.mot`` file as OpenSim's IK tool does (OpenSim 3 layout, read by OpenSim 4): the header
    ``name``, ``version=1``, ``nRows``, ``nColumns`` (with time), ``inDegrees``, a blank line, the units line,
    ``Angles are in degrees.`` when ``in_degrees``, a blank line and ``endheader``; then the tab-separated labels
    (``time`` first) and rows of ``%16.8f`` cells (so values round to 1e-8; NaN is written ``nan``).

    ``values`` is ``(T, C)`` and is written as given (no unit conversion). Bad shapes, labels or times raise
    :class:`ValueError` (programmer errors).
    """
    time = np.asarray(time, dtype=np.float64)
    values = np.asarray(values, dtype=np.float64)
    columns = tuple(columns)
    if time.ndim != 1:
        raise ValueError(f"time must be 1-D, got shape {time.shape}")
    if values.shape != (len(time), len(columns)):
        raise ValueError(f"values must have shape (len(time), len(columns)) = {(len(time), len(columns))}, "
                         f"got {values.shape}")
    for c in columns:
        if not isinstance(c, str) or not c.strip() or c != c.strip() or any(ch in c for ch in "\t\r\n"):
            raise ValueError(f"column label {c!r} must be a non-empty string without surrounding blanks, tabs "
                             "or newlines")
    if any(c.lower() == "time" for c in columns):
        raise ValueError("'time' is written first by write_mot; do not list it among the columns")
    if not np.all(np.isfinite(time)) or np.any(np.diff(time) <= 0):
        raise ValueError("time must be finite and strictly increasing")
    if "\n" in name or "\r" in name or _KEY_VALUE.match(name) or name.strip().lower() == "endheader":
        raise ValueError(f"name {name!r} must be one line, not key=value, not 'endheader'")

    head = [name, "version=1", f"nRows={len(time)}", f"nColumns={len(columns) + 1}",
            f"inDegrees={'yes' if in_degrees else 'no'}", "", "Units are S.I. units (second, meters, Newtons, ...)"]
    if in_degrees:
        head.append("Angles are in degrees.")
    head += ["", "endheader", "\t".join(("time",) + columns)]
    with open(path, "w", encoding="utf-8", newline="\n") as f:
        f.write("\n".join(head) + "\n")
        if len(time):
            np.savetxt(f, np.column_stack([time, values]), fmt="%16.8f", delimiter="\t", newline="\n")


# --- header -----------------------------------------------------------------------------------------------------


def _parse_header(lines: list[str]) -> tuple[dict[str, str], dict[str, int], str]:
    """``key=value`` pairs, the line number of each key, and the name."""
    header: dict[str, str] = {}
    where: dict[str, int] = {}
    for i, line in enumerate(lines):
        m = _KEY_VALUE.match(line) or _LEGACY_COUNT.match(line)
        if m:
            header[m.group(1)] = m.group(2).strip()
            where[m.group(1)] = i + 1
    first = lines[0].strip() if lines else ""
    if first and not (_KEY_VALUE.match(first) or _LEGACY_COUNT.match(first)):
        name = first
    else:
        name = header.get(_key(header, "name") or "name", "")
    return header, where, name


def _key(header: dict[str, str], key: str) -> str | None:
    """The header's spelling of ``key`` (case-insensitive), or None."""
    return next((k for k in header if k.lower() == key.lower()), None)


def _line_of(header: dict[str, str], where: dict[str, int], key: str) -> int:
    return where[_key(header, key) or key]


def _lookup(header: dict[str, str], key: str) -> str | None:
    k = _key(header, key)
    return None if k is None else header[k]


def _in_degrees(path: Path, header: dict[str, str], where: dict[str, int]) -> bool | None:
    value = _lookup(header, "inDegrees")
    if value is None:
        return None
    v = value.lower()
    if v in ("yes", "true", "1"):
        return True
    if v in ("no", "false", "0"):
        return False
    raise SpecError(f"{path}: line {_line_of(header, where, 'inDegrees')}: inDegrees={value!r}, expected yes or no")


def _check_counts(path: Path, header: dict[str, str], where: dict[str, int], n_rows: int, n_cols: int) -> None:
    for keys, actual, what in ((("nRows", "datarows"), n_rows, "data rows"),
                               (("nColumns", "datacolumns"), n_cols, "columns including time")):
        for key in keys:
            k = _key(header, key)
            if k is None:
                continue
            stated = header[k]
            if not stated.isdigit() or int(stated) != actual:
                warnings.warn(f"{path}: line {where[k]}: {k}={stated} but the file has {actual} {what}",
                              UserWarning, stacklevel=3)


# --- body -------------------------------------------------------------------------------------------------------


def _parse_fast(rows: list[tuple[int, str]], n_columns: int, width: int, tabbed: bool) -> np.ndarray | None:
    """The body as ``(T, 1 + C * width)`` via numpy, or None when anything is off (the slow parse then says
    what). Only well-formed files pass: tab-separated, no empty cells, the exact cell counts."""
    if not rows:
        return None
    n = 1 + n_columns * width
    body = "\n".join(line for _, line in rows)
    if not tabbed and "\t" in body:  # tabs after a blank-separated label line: the slow parse splits them
        return None
    if width > 1:
        if not tabbed:
            return None
        cell = r"[^\t,]+" + r",[^\t,]+" * (width - 1)
        shape = re.compile(r"[^\t,]+" + rf"(?:\t{cell}){{{n_columns}}}")
        if not all(shape.fullmatch(line) for _, line in rows):
            return None
        body = body.replace(",", "\t")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            data = np.loadtxt(io.StringIO(body), dtype=np.float64, delimiter="\t" if tabbed else None,
                              comments=None, ndmin=2)
    except ValueError:
        return None
    return data if data.shape == (len(rows), n) else None


def _parse_slow(path: Path, rows: list[tuple[int, str]], labels: list[str], width: int) -> np.ndarray:
    """Line by line, raising :class:`SpecError` at the first bad line."""
    n_cells = len(labels)
    data = np.empty((len(rows), 1 + (n_cells - 1) * width), dtype=np.float64)
    for r, (lineno, line) in enumerate(rows):
        where = f"{path}: line {lineno}"
        cells = [c.strip() for c in line.split("\t")] if "\t" in line else line.split()
        while len(cells) > n_cells and cells[-1] == "":  # trailing tabs
            cells.pop()
        if len(cells) != n_cells:
            raise SpecError(f"{where}: {len(cells)} values, expected {n_cells}")
        data[r, 0] = _number(cells[0], where, "time")
        for c in range(1, n_cells):
            cols = slice(1 + (c - 1) * width, 1 + c * width)
            cell = cells[c]
            if width == 1:
                data[r, cols] = _number(cell, where, labels[c])
            elif cell.lower() in _NAN_WORDS:
                data[r, cols] = np.nan
            else:
                parts = cell.split(",")
                if len(parts) != width:
                    raise SpecError(f"{where}: column {labels[c]!r}: {cell[:_SHOWN]!r} has {len(parts)} "
                                    f"comma-separated numbers, expected {width}"
                                    + (" (w,x,y,z)" if width == 4 else ""))
                data[r, cols] = [_number(p.strip(), where, labels[c], allow_empty=False) for p in parts]
    return data


def _number(cell: str, where: str, column: str, allow_empty: bool = True) -> float:
    if cell == "" and allow_empty:
        return float("nan")
    try:
        if "_" in cell:  # float() accepts "1_000"; numpy and OpenSim do not
            raise ValueError
        return float(cell)
    except ValueError:
        raise SpecError(f"{where}: column {column!r}: {cell[:_SHOWN]!r} is not a number") from None


def _check_time(path: Path, time: np.ndarray, rows: list[tuple[int, str]]) -> None:
    bad = np.flatnonzero(~np.isfinite(time))
    if bad.size:
        raise SpecError(f"{path}: line {rows[bad[0]][0]}: time is {time[bad[0]]}, expected a finite number")
    bad = np.flatnonzero(np.diff(time) <= 0)
    if bad.size:
        i = bad[0] + 1
        raise SpecError(f"{path}: line {rows[i][0]}: time {time[i]!r} is not after the previous row's "
                        f"{time[i - 1]!r} (time must be strictly increasing)")
