"""Foreign recordings through a mapping file (``*.map.toml``, FORMATS.md "Foreign recordings").

A mapping lists ``[[sources]]`` (files from other systems) and, in each, ``[[sources.channels]]`` that turn some of
the file's columns into the readings of one sensor, in SI units::

    [[sources]]
    file = "imu_rigid.csv"       # relative to the mapping file (an absolute path is used as is)
    format = "csv"               # csv (default) | xsens | sto
    rate = 40.0                  # for files without a time column; otherwise time = "column name" (seconds)
    time_offset = 0.0            # s, added to this source's times
    comment = "#"                # csv only: lines starting with it are skipped (default: none are)
    [[sources.channels]]
    sensor = "imu1_acc"
    columns = ["seg1_acc_x", "seg1_acc_y", "seg1_acc_z"]
    unit = "m/s^2"
    axes = ["x", "y", "z"]       # optional, 3-column channels only
    # components = ["x", "y", "z"]   # optional (kinefuse extension), see below

:func:`read_mapping` returns one :class:`~kinefuse.io.recording.Recording` whose columns are
``<sensor>.<component>``. Each source keeps its own clock; the sources are fused with
:func:`~kinefuse.io.recording.merge` (the union of their times, NaN where a source has no sample).

**Components.** The mapping does not know the model, so a channel's component names come from its columns and
unit: 3 columns -> ``x, y, z``; 4 columns with unit ``1`` -> ``qw, qx, qy, qz``; 1 column -> ``angle``. Any other
case needs ``components = [...]`` (one name per column), which may also be given always (e.g.
``components = ["flex"]``). A pose sensor (``x y z qw qx qy qz``, two units) is two channels with the same
``sensor``: one of 3 columns in ``m`` and one of 4 in ``1``. Output columns must not repeat.

**Units** (``unit``, required) are converted to SI: ``mm`` / 1000, ``cm`` / 100, ``deg`` and ``deg/s`` times
``pi/180``, ``g`` times 9.80665 m/s², ``uT`` / 1e6 (tesla: the magnetometer's reading is in the unit of the
model's ``magnetic_field``, which the magnetometer's docstring does not name; kinefuse's unit is SI, so a model
read with ``uT`` magnetometers states its field in T); ``m``, ``rad``, ``m/s^2``, ``rad/s``, ``au`` (arbitrary
units, e.g. a field normalised to 1) and ``1`` are unchanged.

**Axes** (3-column channels only): each output axis as a signed input axis; ``["-y", "x", "z"]`` means
``out_x = -in_y, out_y = in_x, out_z = in_z``. It must be a signed permutation of ``x, y, z``.

**Formats.**

* ``csv``: a header row of column names (after any ``comment`` lines; the delimiter is ``,``, or tab or ``;`` when
  the header row has one of them and no comma), then one row per sample. Empty cells and ``nan`` are missing
  (NaN); ``inf`` is taken as missing too. Only the columns a channel or ``time`` names must be numeric. The time
  is ``rate`` based (``row / rate``) or the ``time`` column (s, finite, strictly increasing): exactly one of them.
* ``xsens``: an Xsens MT Manager text export (:mod:`kinefuse.io.xsens`); ``columns`` name its columns
  (``Acc_X``, ``Gyr_X``, ``Mag_X``, ...; ``Quat_q0..Quat_q3`` are available, computed from the orientation matrix
  or the Euler angles, also when the file exports only those). The time is the packet counter over the rate
  (``rate`` if given, else the file header's ``Update Rate``); every ``xsens`` source of one mapping is put on the
  same counter timeline (:func:`~kinefuse.io.xsens.align_xsens`), whose first packet is time 0. ``time`` and
  ``comment`` are not allowed.
* ``sto``: an OpenSim Storage file (:func:`~kinefuse.io.sto.read_sto`), with its own time column (``rate``,
  ``time`` and ``comment`` are not allowed). For quaternion files (``DataType=Quaternion``, e.g. OpenSense
  orientations) a channel's ``columns`` is ONE label (a string or a one-element list) giving the 4 components
  ``qw, qx, qy, qz``, unit ``1``; for ``Vec3`` files one label gives ``x, y, z``; scalar files are read as ``csv``
  columns are.

Every rejection is a :class:`~kinefuse.model.spec.SpecError` with one line that starts with a path: the mapping
file for what the mapping says (``map.toml: sources[0].channels[2].unit: unknown unit 'mph' (expected one of
...)``, an unknown key, a missing file or column with the file's columns and a close match), the data file for
what it holds (``imu.csv: line 17, column 4 ('acc_z'): not a number: 'abc'``, a time that does not increase).
"""

from __future__ import annotations

import csv
import difflib
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..model.spec import SpecError, read_toml
from .recording import Recording, _to_float, merge
from .sto import read_sto
from .xsens import _SHOWN, XsensFile, align_xsens, read_xsens

__all__ = ["FORMATS", "UNITS", "read_mapping"]

#: Units a channel may state, and how each becomes SI: ``value * factor / divisor``.
_CONVERSION: dict[str, tuple[float, float]] = {
    "m": (1.0, 1.0), "mm": (1.0, 1000.0), "cm": (1.0, 100.0),
    "rad": (1.0, 1.0), "deg": (math.pi / 180.0, 1.0),
    "m/s^2": (1.0, 1.0), "g": (9.80665, 1.0),
    "rad/s": (1.0, 1.0), "deg/s": (math.pi / 180.0, 1.0),
    "uT": (1.0, 1e6), "au": (1.0, 1.0), "1": (1.0, 1.0),
}
UNITS: tuple[str, ...] = tuple(_CONVERSION)
FORMATS: tuple[str, ...] = ("csv", "xsens", "sto")

_TOP_KEYS = ("sources",)
_SOURCE_KEYS = ("file", "format", "rate", "time", "time_offset", "comment", "channels")
_CHANNEL_KEYS = ("sensor", "columns", "unit", "axes", "components")
_NAME = re.compile(r"[A-Za-z0-9_\-]+")
_AXIS = re.compile(r"([+-]?)([xyz])")
_SHOWN_COLUMNS = 60
_QUAT = ("qw", "qx", "qy", "qz")
_XYZ = ("x", "y", "z")
_XSENS_QUAT = ("Quat_q0", "Quat_q1", "Quat_q2", "Quat_q3")


def _one_line(text: str) -> str:
    return text if text.isprintable() else "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)


def _show(value: Any) -> str:
    return _one_line(repr(value))[:80]


class _At:
    """A field of the mapping file: builds its one-line errors ``"<mapping>: <field>: <message>"``."""

    def __init__(self, source: Path, field: str = ""):
        self.source, self.field = source, field

    def at(self, key: str | int) -> _At:
        if isinstance(key, int):
            return _At(self.source, f"{self.field}[{key}]")
        k = key if _NAME.fullmatch(key) else _show(key)
        return _At(self.source, f"{self.field}.{k}" if self.field else k)

    def err(self, msg: str) -> SpecError:
        where = f"{self.field}: " if self.field else ""
        return SpecError(_one_line(f"{self.source}: {where}{msg}"))


@dataclass(frozen=True, eq=False)
class _Channel:
    at: _At
    sensor: str
    columns: tuple[str, ...]  # input column names (for a vector-cell sto: one label)
    raw_columns: Any  # as written (a string or a list), for messages
    unit: str
    components: tuple[str, ...] | None  # as given; None: inferred
    axes: tuple[tuple[int, float], ...] | None  # per output axis: (input index, sign)


@dataclass(frozen=True, eq=False)
class _Source:
    at: _At
    file: Path
    format: str
    rate: float | None
    time: str | None
    time_offset: float
    comment: str | None
    channels: tuple[_Channel, ...]


#: A source read: its recording, and the output columns of each of its channels.
_Done = tuple[Recording, list[tuple[_Channel, tuple[str, ...]]]]


# --------------------------------------------------------------------------------------------- the mapping


def _check_keys(at: _At, table: dict, allowed: Sequence[str], what: str) -> None:
    for key in table:
        if key not in allowed:
            close = difflib.get_close_matches(str(key), allowed, n=1)
            hint = f"did you mean {close[0]!r}? " if close else ""
            raise at.at(key).err(f"unknown key in {what} ({hint}allowed: {', '.join(allowed)})")


def _number(at: _At, table: dict, key: str, positive: bool = False) -> float | None:
    if key not in table:
        return None
    v = table[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise at.at(key).err(f"must be a finite number, got {_show(v)}")
    if positive and v <= 0:
        raise at.at(key).err(f"must be > 0, got {_show(v)}")
    return float(v)


def _string(at: _At, table: dict, key: str) -> str | None:
    if key not in table:
        return None
    v = table[key]
    if not isinstance(v, str) or not v:
        raise at.at(key).err(f"must be a non-empty string, got {_show(v)}")
    return v


def _name(at: _At, value: Any, what: str) -> str:
    if not isinstance(value, str) or not value:
        raise at.err(f"must be a non-empty string ({what}), got {_show(value)}")
    if "." in value:
        raise at.err(f"{_show(value)} must not contain dots (dots separate sensor and component in column names)")
    if not _NAME.fullmatch(value):
        raise at.err(f"{_show(value)} may contain only letters, digits, '_' and '-'")
    return value


def _string_list(at: _At, value: Any, what: str) -> tuple[str, ...]:
    if isinstance(value, str):
        value = [value]
    if not isinstance(value, list) or not value:
        raise at.err(f"must be a non-empty list of {what}, got {_show(value)}")
    for i, v in enumerate(value):
        if not isinstance(v, str) or not v:
            raise at.at(i).err(f"must be a non-empty string, got {_show(v)}")
    return tuple(value)


def _parse_axes(at: _At, value: Any) -> tuple[tuple[int, float], ...]:
    if not isinstance(value, list) or len(value) != 3:
        raise at.err(f"must be a list of 3 signed axes such as [\"-y\", \"x\", \"z\"], got {_show(value)}")
    out = []
    for i, v in enumerate(value):
        m = _AXIS.fullmatch(v.strip()) if isinstance(v, str) else None
        if m is None:
            raise at.at(i).err(f"must be one of x, y, z with an optional sign (e.g. \"-y\"), got {_show(v)}")
        out.append(("xyz".index(m.group(2)), -1.0 if m.group(1) == "-" else 1.0))
    if sorted(i for i, _ in out) != [0, 1, 2]:
        raise at.err(f"{_show(value)} is not a permutation of x, y, z (each input axis exactly once)")
    return tuple(out)


def _parse_channel(at: _At, t: Any, fmt: str) -> _Channel:
    if not isinstance(t, dict):
        raise at.err(f"must be a table ([[sources.channels]]), got {_show(t)}")
    _check_keys(at, t, _CHANNEL_KEYS, "a channel")
    for key in ("sensor", "columns", "unit"):
        if key not in t:
            raise at.at(key).err("is required")
    sensor = _name(at.at("sensor"), t["sensor"], "a sensor of the model")
    columns = _string_list(at.at("columns"), t["columns"], "column names")
    unit = t["unit"]
    if not isinstance(unit, str) or unit not in _CONVERSION:
        close = difflib.get_close_matches(unit, UNITS, n=1) if isinstance(unit, str) else []
        hint = f"did you mean {close[0]!r}? " if close else ""
        raise at.at("unit").err(f"unknown unit {_show(unit)} ({hint}expected one of {', '.join(UNITS)})")
    components = None
    if "components" in t:
        components = _string_list(at.at("components"), t["components"], "component names")
        for i, c in enumerate(components):
            _name(at.at("components").at(i), c, "a component name")
        if len(set(components)) != len(components):
            raise at.at("components").err(f"{_show(list(components))} repeats a name")
    axes = _parse_axes(at.at("axes"), t["axes"]) if "axes" in t else None
    if fmt != "sto":  # sto channels are checked against the file's cell width
        _components(at, len(columns), unit, components, axes)
    return _Channel(at, sensor, columns, t["columns"], unit, components, axes)


def _components(at: _At, n: int, unit: str, given: tuple[str, ...] | None,
                axes: tuple | None) -> tuple[str, ...]:
    """The component names of a channel of ``n`` columns (see the module docstring)."""
    if axes is not None and n != 3:
        raise at.at("axes").err(f"axes apply to 3-column (vector) channels only; this channel has {n} column(s)")
    if given is not None:
        if len(given) != n:
            raise at.at("components").err(f"{len(given)} names for {n} column(s)")
        return given
    if n == 3:
        return _XYZ
    if n == 4 and unit == "1":
        return _QUAT
    if n == 1:
        return ("angle",)
    if n == 4:
        raise at.at("unit").err(f"a 4-column channel is a quaternion (qw, qx, qy, qz) only with unit '1', got "
                                f"{unit!r}; or name its components with components = [...]")
    raise at.at("columns").err(f"{n} columns: the component names cannot be inferred (3 -> x, y, z; 4 with unit "
                               "'1' -> qw, qx, qy, qz; 1 -> angle); name them with components = [...]")


def _parse_source(mapping: Path, at: _At, t: Any) -> _Source:
    if not isinstance(t, dict):
        raise at.err(f"must be a table ([[sources]]), got {_show(t)}")
    _check_keys(at, t, _SOURCE_KEYS, "a source")
    fname = _string(at, t, "file")
    if fname is None:
        raise at.at("file").err("is required (the data file, relative to the mapping file)")
    fmt = t.get("format", "csv")
    if fmt not in FORMATS:
        close = difflib.get_close_matches(fmt, FORMATS, n=1) if isinstance(fmt, str) else []
        hint = f"did you mean {close[0]!r}? " if close else ""
        raise at.at("format").err(f"unknown format {_show(fmt)} ({hint}expected one of {', '.join(FORMATS)})")
    rate = _number(at, t, "rate", positive=True)
    time = _string(at, t, "time")
    offset = _number(at, t, "time_offset") or 0.0
    comment = _string(at, t, "comment")
    if fmt == "csv":
        if (rate is None) == (time is None):
            which = "both are given" if time is not None else "neither is given"
            raise at.err(f"give exactly one of rate (Hz, for a file without a time column) and time (the name of "
                         f"its time column, in s): {which}")
    else:
        for key in ("time", "comment") + (("rate",) if fmt == "sto" else ()):
            if key in t:
                why = ("xsens times are the packet counter over the rate" if fmt == "xsens" and key == "time"
                       else "sto files have their own time column" if key in ("time", "rate")
                       else "comment lines exist in csv files only")
                raise at.at(key).err(f"not allowed for format {fmt!r} ({why})")
    if "channels" not in t:
        raise at.at("channels").err("is required: at least one [[sources.channels]] table")
    chans = t["channels"]
    if not isinstance(chans, list) or not chans:
        raise at.at("channels").err(f"must be a non-empty array of tables ([[sources.channels]]), got {_show(chans)}")
    channels = tuple(_parse_channel(at.at("channels").at(i), c, fmt) for i, c in enumerate(chans))
    path = Path(fname).expanduser()
    if not path.is_absolute():
        path = mapping.parent / path
    return _Source(at, path, fmt, rate, time, offset, comment, channels)


# --------------------------------------------------------------------------------------------- the data


def _missing_column(at: _At, name: str, file: Path, available: Sequence[str], hint: str = "") -> SpecError:
    close = difflib.get_close_matches(name, list(available), n=3)
    mean = f"did you mean {', '.join(repr(c) for c in close)}? " if close else ""
    shown = ", ".join(repr(c) for c in available[:_SHOWN_COLUMNS])
    if len(available) > _SHOWN_COLUMNS:
        shown += f", ... ({len(available)} in all)"
    return at.err(f"no column {name!r} in {file} ({mean}its columns: {shown}){hint}")


def _check_file(src: _Source) -> None:
    if not src.file.exists():
        raise src.at.at("file").err(f"no such file {src.file}")
    if not src.file.is_file():
        raise src.at.at("file").err(f"{src.file} is not a file")


def _read_csv_table(src: _Source) -> tuple[list[str], int, list[list[str]], list[int], str]:
    """The header, its line, the data rows (cells as written) and their lines (1-based), and the delimiter."""
    path = src.file
    try:
        with open(path, encoding="utf-8-sig", newline="") as f:
            text = f.read()
    except OSError as e:
        raise src.at.at("file").err(f"cannot read {path}: {e.strerror or e}") from None
    except UnicodeDecodeError as e:
        raise SpecError(f"{path}: not a UTF-8 text file (byte {e.start}: {e.reason})") from None
    kept: list[str] = []
    numbers: list[int] = []
    for n, line in enumerate(text.split("\n"), start=1):
        line = line.rstrip("\r")
        if not line.strip() or (src.comment is not None and line.lstrip().startswith(src.comment)):
            continue
        kept.append(line)
        numbers.append(n)
    if not kept:
        raise SpecError(f"{path}: no header row (the file is empty"
                        + (f" or has only {src.comment!r} comment lines)" if src.comment else ")"))
    first = kept[0]
    delim = "," if "," in first else ("\t" if "\t" in first else (";" if ";" in first else ","))
    if '"' in text:
        reader = csv.reader(kept, delimiter=delim, strict=True)
        rows: list[list[str]] = []
        lines: list[int] = []
        try:
            for row in reader:
                rows.append(row)
                lines.append(numbers[reader.line_num - 1])
        except csv.Error as e:
            raise SpecError(f"{path}: line {numbers[min(reader.line_num, len(numbers)) - 1]}: malformed CSV: {e}"
                            ) from None
    else:
        rows = [line.split(delim) for line in kept]
        lines = numbers
    header = [c.strip() for c in rows[0]]
    return header, lines[0], rows[1:], lines[1:], delim


def _csv_source(src: _Source) -> _Done:
    path = src.file
    header, hline, rows, lines, _ = _read_csv_table(src)
    if not rows:
        raise SpecError(f"{path}: no data rows after the header (line {hline})")
    index: dict[str, int] = {}
    for j, name in enumerate(header):
        index.setdefault(name, j)
    hint = ""
    if header and header[0].startswith("#") and src.comment is None:
        hint = f"; the header (line {hline}) starts with '#': skip comment lines with comment = \"#\""

    def col(at: _At, name: str) -> int:
        if name not in index:
            raise _missing_column(at, name, path, header, hint)
        twice = [j + 1 for j, h in enumerate(header) if h == name]
        if len(twice) > 1:
            raise at.err(f"column {name!r} is in the header of {path} {len(twice)} times (columns "
                         f"{', '.join(map(str, twice))}, line {hline}): which one is meant is ambiguous")
        return index[name]

    wanted: list[int] = []
    time_j = None
    if src.time is not None:
        time_j = col(src.at.at("time"), src.time)
        wanted.append(time_j)
    chan_cols = []
    for ch in src.channels:
        js = [col(ch.at.at("columns").at(i), c) for i, c in enumerate(ch.columns)]
        chan_cols.append(js)
        wanted.extend(js)
    ncols = len(header)
    for row, n in zip(rows, lines):
        if len(row) != ncols:
            raise SpecError(f"{path}: line {n}: {len(row)} cells, expected {ncols} (as in the header, line {hline})")
    used = list(dict.fromkeys(wanted))
    pos = {j: k for k, j in enumerate(used)}
    table = np.char.strip(np.array([[row[j] for j in used] for row in rows], dtype=str))
    data = _to_float(path, table, lines, [header[j] for j in used], [j + 1 for j in used], digit_separators=False,
                     shown=_SHOWN)
    if time_j is not None:
        time = data[:, pos[time_j]].copy()
        _check_time(path, time, lines, time_j + 1, header[time_j])
    else:
        assert src.rate is not None
        time = np.arange(len(rows)) / src.rate
    data[~np.isfinite(data)] = np.nan
    blocks = [(ch, data[:, [pos[j] for j in js]]) for ch, js in zip(src.channels, chan_cols)]
    return _assemble(src, time + src.time_offset, blocks)


def _check_time(path: Path, time: np.ndarray, lines: Sequence[int], column: int, name: str) -> None:
    where = f"column {column} ({name!r}, the time)"
    bad = np.flatnonzero(~np.isfinite(time))
    if bad.size:
        i = int(bad[0])
        what = "missing" if np.isnan(time[i]) else f"not finite ({float(time[i])!r})"
        raise SpecError(f"{path}: line {lines[i]}, {where}: time is {what}")
    bad = np.flatnonzero(np.diff(time) <= 0)
    if bad.size:
        i = int(bad[0]) + 1
        raise SpecError(f"{path}: line {lines[i]}, {where}: time {float(time[i])!r} is not after "
                        f"{float(time[i - 1])!r} (line {lines[i - 1]}); times must increase strictly")


def _sto_source(src: _Source) -> _Done:
    st = read_sto(src.file)
    width = 1 if st.values.ndim == 2 else int(st.values.shape[2])
    index = {c: j for j, c in enumerate(st.columns)}
    blocks = []
    for ch in src.channels:
        cat = ch.at.at("columns")
        for i, c in enumerate(ch.columns):
            if c not in index:
                at = cat.at(i) if isinstance(ch.raw_columns, list) else cat
                raise _missing_column(at, c, src.file, list(st.columns))
        if width == 1:
            _components(ch.at, len(ch.columns), ch.unit, ch.components, ch.axes)
            if st.in_degrees and ch.unit in ("rad", "rad/s"):
                raise ch.at.at("unit").err(f"{src.file} says inDegrees=yes: its angles are in degrees (use unit "
                                           "'deg')")
            block = st.values[:, [index[c] for c in ch.columns]]
        else:
            if len(ch.columns) != 1:
                raise cat.err(f"{src.file} has {width}-number cells: a channel names ONE column label, got "
                              f"{len(ch.columns)}")
            if width not in (3, 4):
                raise cat.err(f"{src.file}: cells of {width} numbers are not supported (quaternions and Vec3 are)")
            if width == 4 and ch.unit != "1":
                raise ch.at.at("unit").err(f"quaternion cells are unitless: unit must be '1', got {ch.unit!r}")
            block = st.values[:, index[ch.columns[0]], :]
        blocks.append((ch, np.array(block, dtype=np.float64)))
    return _assemble(src, st.time + src.time_offset, blocks)


def _xsens_sources(srcs: list[_Source]) -> dict[int, _Done]:
    """Every xsens source, on one packet-counter timeline (keyed by the source's index in ``srcs``)."""
    if not srcs:
        return {}
    files: list[XsensFile] = []
    for src in srcs:
        f = read_xsens(src.file)
        if src.rate is None and f.rate is None:
            raise src.at.at("rate").err(f"{src.file} states no update rate in its header: give rate (Hz)")
        files.append(f)
    counter, rows = align_xsens(files)
    c0 = int(counter[0])
    out = {}
    for k, (src, f, r) in enumerate(zip(srcs, files, rows)):
        rate = src.rate if src.rate is not None else f.rate
        assert rate is not None
        packets = counter[r >= 0]  # this file's counter on the common epoch, in row order
        time = (packets - c0) / rate + src.time_offset
        table = dict(f.columns)
        if not f.has(_XSENS_QUAT):
            q = f.quat()  # from the matrix or the Euler angles, when the file has either
            if q is not None:
                table.update({c: q[:, j] for j, c in enumerate(_XSENS_QUAT)})
        blocks = []
        for ch in src.channels:
            for i, c in enumerate(ch.columns):
                if c not in table:
                    raise _missing_column(ch.at.at("columns").at(i), c, src.file, list(table))
            blocks.append((ch, np.column_stack([table[c] for c in ch.columns])))
        out[k] = _assemble(src, time, blocks)
    return out


def _assemble(src: _Source, time: np.ndarray, blocks: list[tuple[_Channel, np.ndarray]]) -> _Done:
    """Unit conversion, axes, column names: the source's :class:`Recording` (its own clock), and the columns
    each channel produced."""
    names: list[str] = []
    produced: list[tuple[_Channel, tuple[str, ...]]] = []
    values: list[np.ndarray] = []
    for ch, block in blocks:
        block = np.asarray(block, dtype=np.float64)
        comps = _components(ch.at, block.shape[1], ch.unit, ch.components, ch.axes)
        factor, divisor = _CONVERSION[ch.unit]
        if factor != 1.0:
            block = block * factor
        if divisor != 1.0:
            block = block / divisor
        if ch.axes is not None:
            block = np.column_stack([sign * block[:, i] for i, sign in ch.axes])
        block = np.where(np.isfinite(block), block, np.nan)
        mine = tuple(f"{ch.sensor}.{c}" for c in comps)
        produced.append((ch, mine))
        names.extend(mine)
        values.append(block)
    owner: dict[str, _Channel] = {}
    for ch, mine in produced:
        for name in mine:
            if name in owner:
                raise ch.at.err(f"column {name!r} is also produced by {owner[name].at.field}; each reading must "
                                "come from one channel")
            owner[name] = ch
    rec = Recording(np.asarray(time, dtype=np.float64), tuple(names), np.column_stack(values), str(src.file))
    return rec, produced


def _check_outputs(done: list[tuple[Recording, list[tuple[_Channel, tuple[str, ...]]]]]) -> None:
    """No output column twice, across channels and sources (named by the mapping's fields)."""
    owner: dict[str, str] = {}
    for _, produced in done:
        for ch, names in produced:
            for name in names:
                if name in owner:
                    raise ch.at.err(f"column {name!r} is also produced by {owner[name]}; each reading must come "
                                    "from one channel")
                owner[name] = ch.at.field


def read_mapping(path: str | Path) -> Recording:
    """Read a mapping file (``*.map.toml``, see the module docstring) and the files it names.

    Returns one :class:`Recording` (source: the mapping's path) with the columns ``<sensor>.<component>`` of every
    channel, in SI units, on the union of the sources' times (each source keeps its own clock; NaN where a
    source has no sample). Raises a one-line :class:`SpecError` for every bad input (see the module docstring).
    """
    path = Path(path)
    doc = read_toml(path, "mapping file")
    top = _At(path)
    _check_keys(top, doc, _TOP_KEYS, "the mapping (it has [[sources]] tables only)")
    if "sources" not in doc:
        raise top.at("sources").err("is required: at least one [[sources]] table")
    raw = doc["sources"]
    if not isinstance(raw, list) or not raw:
        raise top.at("sources").err(f"must be a non-empty array of tables ([[sources]]), got {_show(raw)}")
    sources = [_parse_source(path, top.at("sources").at(i), t) for i, t in enumerate(raw)]
    for src in sources:
        _check_file(src)

    xs = [i for i, s in enumerate(sources) if s.format == "xsens"]
    xrec = _xsens_sources([sources[i] for i in xs])
    done: list[_Done] = []
    for i, src in enumerate(sources):
        if src.format == "csv":
            done.append(_csv_source(src))
        elif src.format == "sto":
            done.append(_sto_source(src))
        else:
            done.append(xrec[xs.index(i)])
    _check_outputs(done)
    merged = merge([rec for rec, _ in done])
    return Recording(merged.time, merged.columns, merged.values, str(path))
