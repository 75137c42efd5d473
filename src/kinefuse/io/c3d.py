"""Marker trajectories from a C3D file, read with `ezc3d <https://github.com/pyomeca/ezc3d>`_.

:func:`read_c3d` gives a :class:`~kinefuse.io.recording.Recording` with the columns ``<name>.x, .y, .z`` per
point (see :mod:`kinefuse.io.markers` for how a label becomes a sensor name) and a :class:`C3DInfo` with what the
file says about itself (rate, first frame, units, original labels, events, analog rate).

Conventions:

* **Metres.** Coordinates are scaled from ``POINT:UNITS`` (``mm`` when the parameter is absent or empty) to
  metres; an unknown unit is a :class:`~kinefuse.model.spec.SpecError`.
* **Missing is NaN.** A point in a frame is missing (NaN in its three columns, never dropped) when its residual
  is negative (the C3D convention; ezc3d already turns these into NaN), when its coordinates are exactly
  ``0, 0, 0`` (how some writers mark a gap) or when any coordinate is not finite.
* **Time origin: the file's frame 1.** Frame ``i`` of the data (0-based) is at
  ``time = (first_frame - 1 + i) / rate`` seconds, where ``first_frame`` is the 1-based first frame stored in
  the C3D header. A trial cropped to start at frame 101 of a 100 Hz capture therefore starts at 1.0 s. This is
  the time base of the C3D events (``EVENT:TIMES``) and of OpenSim's C3D-to-TRC conversion: against
  ``std_walking2_markers.trc`` (OpenSim's conversion of ``walking2.c3d``, first frame 1) every TRC time equals
  the C3D time of the same frame, starting at 0.0 (see ``tests/test_io_c3d.py``).
* **Lab frame.** Coordinates are those of the file (the lab's axes) unless ``lab_axes`` is given, e.g.
  ``("x", "z", "-y")`` for a Z-up lab and a Y-up model (see :func:`kinefuse.io.markers.lab_rotation`).
  OpenSim's TRC conversion does not rotate: its TRC has the C3D's own axes.
* Every point of the file is kept (markers, virtual joint centres, ...); the binding layer ignores labels that
  the model does not use.

Every rejection is a :class:`~kinefuse.model.spec.SpecError` with a one-line message that starts with the path.
A file that ezc3d cannot read, or that ends before the last frame its header announces (ezc3d silently reads
what is there), is ``"<path>: not a readable C3D file (<reason>)"``. ezc3d 1.7 crashes the process
(segmentation fault) or hangs on some files whose parameter section has corrupted bytes: a parameter with more
dimensions than it has room for, an entry pointing outside the section, analog data without ``ANALOG:SCALE``
or ``ANALOG:OFFSET``. So the parameter section is walked here first (:func:`_parameter_fault`), and a file whose
entries do not hold together is rejected with that one-line error before ezc3d sees it.
"""

from __future__ import annotations

import math
import os
import struct
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..model.spec import SpecError
from .markers import marker_recording, unit_scale
from .recording import Recording

__all__ = ["C3DInfo", "read_c3d"]

#: Unit assumed when ``POINT:UNITS`` is absent or empty.
DEFAULT_UNIT = "mm"


@dataclass(frozen=True)
class C3DInfo:
    """What a C3D file says about its point data.

    ``rate``: point frames per second (``POINT:RATE``, else the header's rate).
    ``first_frame``: the first frame number as the C3D header stores it (1-based).
    ``units``: ``POINT:UNITS`` as written in the file (``"mm"`` when absent).
    ``labels``: the original point labels (``POINT:LABELS``, ``LABELS2``, ...), one per point.
    ``events``: one dict per event with ``label`` (str), ``context`` (str, e.g. ``"Left"``) and ``time`` (s, as
    stored in ``EVENT:TIMES``: minutes * 60 + seconds, on the same time base as the recording).
    ``analog_rate``: analog samples per second, ``None`` when the file has no analog channels.
    """

    rate: float
    first_frame: int
    units: str
    labels: tuple[str, ...]
    events: tuple[dict[str, Any], ...]
    analog_rate: float | None


def read_c3d(path: str | os.PathLike[str], lab_axes: Sequence[str] | None = None) -> tuple[Recording, C3DInfo]:
    """The marker trajectories of the C3D file ``path`` (metres, NaN where missing, time 0 at the file's frame 1)
    and what the file says about them; rotated from the lab to the model frame by ``lab_axes`` when given.

    Needs the optional dependency ezc3d (``pip install 'kinefuse[c3d]'``).
    """
    where = str(path)
    try:
        import ezc3d
    except ImportError:
        raise SpecError(f"{where}: reading C3D needs ezc3d: pip install 'kinefuse[c3d]'") from None
    p = Path(path)
    if not p.exists():
        raise SpecError(f"{where}: no such file")
    if p.is_dir():
        raise SpecError(f"{where}: is a directory, not a C3D file")
    try:
        size = p.stat().st_size
    except OSError as e:
        raise SpecError(f"{where}: cannot read: {e.strerror}") from None
    if size == 0:
        raise _unreadable(where, "empty file")
    try:
        fault = _parameter_fault(p, size)
    except OSError as e:
        raise SpecError(f"{where}: cannot read: {e.strerror}") from None
    if fault is not None:
        raise _unreadable(where, fault)
    try:
        c3d = ezc3d.c3d(str(p))
    except Exception as e:  # noqa: BLE001  ezc3d raises RuntimeError, OSError, ValueError, ... on bad files
        raise _unreadable(where, _reason(e)) from None
    try:
        return _extract(c3d, p, where, lab_axes)
    except SpecError:
        raise
    except Exception as e:  # noqa: BLE001  ezc3d handed back a structure that does not hold together
        raise _unreadable(where, f"malformed content: {_reason(e)}") from None


# --------------------------------------------------------------------------------------------- helpers


def _unreadable(where: str, reason: str) -> SpecError:
    return SpecError(f"{where}: not a readable C3D file ({reason})")


def _reason(e: BaseException) -> str:
    """A short one-line reason from an exception (ezc3d's messages carry ": iostream error" and advice)."""
    text = " ".join(str(e).split())
    text = text.removesuffix(": iostream error")
    text = text.split(". ", 1)[0].rstrip(".")
    if len(text) > 120:
        text = text[:117] + "..."
    return text or type(e).__name__


def _param(params: Any, group: str, name: str) -> Any:
    """The value of ``group:name``, or ``None`` when the file does not have it."""
    if group not in params or name not in params[group]:
        return None
    return params[group][name]["value"]


def _strings(value: Any) -> list[str]:
    if value is None:
        return []
    if isinstance(value, str):
        return [value]
    return [str(v) for v in value]


def _number(value: Any) -> float | None:
    """The first entry of a numeric parameter, ``None`` when absent or empty."""
    if value is None:
        return None
    a = np.asarray(value, dtype=np.float64).ravel()
    return float(a[0]) if a.size else None


def _parameter_fault(path: Path, size: int) -> str | None:
    """Why the parameter section of the C3D file does not hold together, or ``None`` if it does.

    The section (C3D format: it starts at the 512-byte block named by the header's first byte; its own 4-byte
    header gives its length in blocks and the processor type, which sets the byte order) is a chain of group
    and parameter entries, each ``name length, group id, name, offset to the next entry, content``. A
    parameter's content is its data type (-1 char, 1 byte, 2 int16, 4 float), at most 7 dimensions, the data,
    and a description. Every entry must lie inside the section, a parameter's content must end before the next
    entry, each parameter must belong to a group the section defines, and analog samples (header word 3) need
    ``ANALOG:SCALE`` and ``ANALOG:OFFSET``."""
    with open(path, "rb") as f:
        head = f.read(512)
        if len(head) < 512:
            return "shorter than the 512-byte C3D header"
        if head[1] != 0x50:
            return "no C3D key (0x50) in the second byte of the header"
        if head[0] < 2:
            return f"its header puts the parameter section at block {head[0]}"
        start = (head[0] - 1) * 512
        f.seek(start)
        section = f.read(4)
        if len(section) < 4:
            return "its parameter section starts past the end of the file"
        nblocks, proc = section[2], section[3]
        if proc not in (84, 85, 86):  # Intel, DEC, MIPS
            return f"unknown processor type {proc} in the parameter section"
        if start + 512 * nblocks > size:
            return "its parameter section runs past the end of the file"
        section += f.read(512 * nblocks - 4)
    order = ">" if proc == 86 else "<"
    end = len(section)
    pos = 4
    groups: dict[int, str] = {}
    params: list[tuple[int, str]] = []
    while pos + 2 <= end:
        nlen, gid = struct.unpack_from("bb", section, pos)
        if nlen == 0:
            break
        at = start + pos
        off_pos = pos + 2 + abs(nlen)
        if off_pos + 2 > end:
            return f"the entry at byte {at} runs past the parameter section"
        name = section[pos + 2 : off_pos].decode("latin-1").upper()
        (offset,) = struct.unpack_from(order + "h", section, off_pos)
        body = off_pos + 2
        stop = min(end, end if offset == 0 else off_pos + offset)  # where the entry's content must end
        if gid == -128:  # (a group's id is 1-127, stored negated)
            return f"the entry at byte {at} has group id -128"
        if gid < 0:
            if body + 1 > stop or body + 1 + section[body] > stop:
                return f"the group entry at byte {at} runs past the next entry or the parameter section"
            if -gid in groups:
                return f"group {-gid} is defined twice (byte {at})"
            groups[-gid] = name
        elif gid > 0:
            if body + 2 > end:
                return f"the parameter entry at byte {at} runs past the parameter section"
            (dtype,) = struct.unpack_from("b", section, body)
            ndims = section[body + 1]
            if dtype not in (-1, 1, 2, 4):
                return f"the parameter entry at byte {at} has data type {dtype}"
            if ndims > 7:
                return f"the parameter entry at byte {at} has {ndims} dimensions (at most 7)"
            count = math.prod(section[body + 2 : body + 2 + ndims])
            desc = body + 2 + ndims + count * abs(dtype)  # the description's length byte
            if desc + 1 > stop or desc + 1 + section[desc] > stop:
                return f"the parameter entry at byte {at} runs past the next entry or the parameter section"
            params.append((gid, name))
        else:
            return f"the entry at byte {at} belongs to group 0"
        if offset == 0:
            break
        if not pos < off_pos + offset <= end:
            return f"the entry at byte {at} points outside the parameter section"
        pos = off_pos + offset
    orphans = sorted({g for g, _ in params} - set(groups))
    if orphans:
        return f"parameters of undefined group(s) {', '.join(map(str, orphans))}"
    (analog,) = struct.unpack_from(order + "H", head, 4)
    if analog:
        ids = [g for g, n in groups.items() if n == "ANALOG"]
        have = {n for g, n in params if g in ids}
        missing = [n for n in ("SCALE", "OFFSET") if n not in have]
        if missing:
            return f"analog samples but no {' or '.join('ANALOG:' + m for m in missing)}"
    return None


def _declared_frames(path: Path, params: Any) -> int | None:
    """Number of frames the file announces, ``None`` when it cannot say.

    ezc3d reads the frames that are there and rewrites its copy of the header and ``POINT:FRAMES`` to match, so
    a file cut short reads without complaint. The announced count is the header's first and last frame (words
    4 and 5 of the 512-byte header, byte order from the processor type in the parameter section) or, when a
    long trial overflows those 16-bit words, ``TRIAL:ACTUAL_START_FIELD`` / ``ACTUAL_END_FIELD``.
    """
    with open(path, "rb") as f:
        head = f.read(10)
        if len(head) < 10 or head[1] != 0x50 or head[0] < 2:
            return None
        f.seek((head[0] - 1) * 512 + 3)
        proc = f.read(1)
    order = "big" if proc == b"\x56" else "little"  # 84 Intel, 85 DEC: little-endian; 86 MIPS: big-endian
    first = int.from_bytes(head[6:8], order)
    last = int.from_bytes(head[8:10], order)
    if first <= last < 0xFFFF:  # (some writers count from 0)
        return last - first + 1
    start, end = _param(params, "TRIAL", "ACTUAL_START_FIELD"), _param(params, "TRIAL", "ACTUAL_END_FIELD")
    if start is None or end is None or np.size(start) < 2 or np.size(end) < 2:
        return None

    def field(v: Any) -> int:  # two 16-bit words, low first, stored as signed integers
        w = np.asarray(v).ravel().astype(np.int64)
        return int(w[0] & 0xFFFF) + (int(w[1] & 0xFFFF) << 16)

    n = field(end) - field(start) + 1
    return n if n > 0 else None


def _events(params: Any, where: str) -> tuple[dict[str, Any], ...]:
    times = _param(params, "EVENT", "TIMES")
    if times is None or np.size(times) == 0:
        return ()
    t = np.asarray(times, dtype=np.float64)
    if t.ndim == 1 and t.size % 2 == 0:
        t = t.reshape((2, -1), order="F")
    if t.ndim != 2 or t.shape[0] != 2:
        raise SpecError(f"{where}: EVENT:TIMES must be 2 x N (minutes, seconds), got shape {t.shape}")
    n = t.shape[1]
    used = _number(_param(params, "EVENT", "USED"))
    if used is not None and 0 <= used < n:
        n = int(used)
    labels = _strings(_param(params, "EVENT", "LABELS"))
    contexts = _strings(_param(params, "EVENT", "CONTEXTS"))
    return tuple(
        {
            "label": labels[i] if i < len(labels) else "",
            "context": contexts[i] if i < len(contexts) else "",
            "time": float(t[0, i] * 60.0 + t[1, i]),
        }
        for i in range(n)
    )


def _extract(c3d: Any, path: Path, where: str, lab_axes: Sequence[str] | None) -> tuple[Recording, C3DInfo]:
    params = c3d["parameters"]
    header = c3d["header"]

    points = np.asarray(c3d["data"]["points"], dtype=np.float64)
    if points.ndim != 3 or points.shape[0] < 3:
        raise _unreadable(where, f"point data of shape {points.shape}")
    n_points, n_frames = points.shape[1], points.shape[2]
    if n_points == 0:
        raise SpecError(f"{where}: no marker trajectories (POINT:USED = 0)")

    declared = _declared_frames(path, params)
    if declared is not None and n_frames < declared:
        raise _unreadable(where, f"truncated: {n_frames} of the {declared} frames its header announces")

    rate = _number(_param(params, "POINT", "RATE"))
    if rate is None or rate <= 0:
        rate = float(header["points"]["frame_rate"])
    if not (math.isfinite(rate) and rate > 0):
        raise SpecError(f"{where}: point rate {rate!r} is not a positive number of frames per second")
    # ezc3d counts from 0, the file from 1 (a non-standard file whose header says frame 0 reads as frame 1)
    first_frame = int(header["points"]["first_frame"]) + 1

    labels: list[str] = []
    key, k = "LABELS", 1
    while key in params["POINT"]:
        labels += _strings(params["POINT"][key]["value"])
        k += 1
        key = f"LABELS{k}"
    if len(labels) < n_points:
        raise SpecError(f"{where}: POINT:LABELS names {len(labels)} points but the file has {n_points}")
    labels = labels[:n_points]

    units = next((u.strip() for u in _strings(_param(params, "POINT", "UNITS")) if u.strip()), DEFAULT_UNIT)
    scale = unit_scale(units, where)

    xyz = np.ascontiguousarray(points[:3].transpose(2, 1, 0))  # (T, M, 3)
    missing = ~np.all(np.isfinite(xyz), axis=2) | np.all(xyz == 0.0, axis=2)
    residuals = c3d["data"]["meta_points"]["residuals"] if "meta_points" in c3d["data"] else None
    if residuals is not None and np.shape(residuals) == (1, n_points, n_frames):
        missing |= np.asarray(residuals, dtype=np.float64)[0].T < 0
    xyz[missing] = np.nan
    xyz *= scale

    analog_rate: float | None = None
    if int(header["analogs"]["size"]) > 0:
        analog_rate = _number(_param(params, "ANALOG", "RATE"))
        if analog_rate is None or analog_rate <= 0:
            analog_rate = float(header["analogs"]["frame_rate"])

    info = C3DInfo(
        rate=float(rate),
        first_frame=first_frame,
        units=units,
        labels=tuple(labels),
        events=_events(params, where),
        analog_rate=analog_rate,
    )
    time = (first_frame - 1 + np.arange(n_frames, dtype=np.float64)) / float(rate)
    return marker_recording(time, labels, xyz, where, lab_axes), info
