"""Xsens MT Manager text exports (``MT_<master>_<trial>_<device>.txt``): one file per sensor.

Format (as MT Manager 4.x and 2019-2022 write it):

* header lines starting with ``//``, of the form ``// Key: value`` (indented in newer exports), e.g.
  ``// Update Rate: 100.0Hz``, ``// Filter Profile: human (46.1)``, ``//  DeviceId: 00B42D4F``;
* one row of column names separated by tabs (``;`` or ``,`` where the export was set so), e.g.
  ``PacketCounter  SampleTimeFine  Year ... Acc_X Acc_Y Acc_Z  Gyr_X ...  Mag_X ...  Mat[1][1] Mat[2][1] ...``;
* one row per packet. Cells of data the device did not send are empty (older exports) or ``NaN`` (newer ones).

Units are those of the Xsens export: ``Acc_*`` m/s², ``Gyr_*`` rad/s, ``Mag_*`` arbitrary units (normalised to
the earth's field at the device's calibration), ``Roll/Pitch/Yaw`` degrees; this module does not convert them
(:func:`kinefuse.io.mapping.read_mapping` does, from the units its mapping file states).

Conventions (checked against the shared data, see ``tests/test_io_mapping.py``):

* **Packet counter.** ``PacketCounter`` is a 16-bit counter that wraps from 65535 to 0. It is unwrapped: each
  step is taken modulo 65536 (so 65535 -> 0 is one packet, 65534 -> 1 is three), starting from the file's first
  value. A step of 0 (a repeated packet) or of more than 32768 packets (a counter that goes back) is a
  :class:`~kinefuse.model.spec.SpecError`. Dropped packets are not filled in: :attr:`XsensFile.packet_counter`
  has a gap there, and time computed as ``counter / rate`` keeps the gap.
* **Orientation matrix.** The columns ``Mat[i][j]`` (written in column-major order ``Mat[1][1], Mat[2][1],
  Mat[3][1], Mat[1][2], ...``) are the entries ``R[i-1, j-1]`` of the rotation from the sensor frame to the
  Xsens earth frame (``v_earth = R v_sensor``; Z up: at rest ``R @ acc`` is about ``[0, 0, +9.8]``).
  :meth:`XsensFile.quat` converts it to the quaternion ``(w, x, y, z)`` of the same rotation (``w >= 0``). On
  the shared trial ``xsens_raw_trial009`` this equals OpenSim's own conversion (``walking_orientations.sto``,
  made by OpenSense's Xsens reader from those files) to 1e-15.
* **Quaternion columns** ``Quat_q0..Quat_q3`` are ``(w, x, y, z)`` (Xsens' ``q0`` is the scalar part), the same
  rotation sensor -> earth. **Euler columns** ``Roll, Pitch, Yaw`` (degrees) are Xsens' Z-Y-X convention,
  ``R = Rz(yaw) Ry(pitch) Rx(roll)``; no shared file has them (this conversion is tested only against the
  matrix formula, not against an Xsens file).
* **Several files** of one recording (one per device, the same master) share the packet counter, not the row
  count: files may start and stop at different packets and drop different ones. :func:`align_xsens` puts them on
  the **union** of their counters; a device has no row (index -1, NaN values) at the counters it did not send.

Every rejection is a :class:`~kinefuse.model.spec.SpecError` with a one-line message that starts with the path and
names the line (and column) where there is one.
"""

from __future__ import annotations

import io
import re
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..model import rotations as rot
from ..model.spec import SpecError
from .recording import _to_float

__all__ = ["COUNTER_MODULUS", "XsensFile", "align_xsens", "euler_zyx_to_quat", "matrix_to_quat", "read_xsens"]

#: The packet counter is 16 bits: it wraps from ``COUNTER_MODULUS - 1`` to 0.
COUNTER_MODULUS = 65536

_ACC = ("Acc_X", "Acc_Y", "Acc_Z")
_GYR = ("Gyr_X", "Gyr_Y", "Gyr_Z")
_MAG = ("Mag_X", "Mag_Y", "Mag_Z")
_QUAT = ("Quat_q0", "Quat_q1", "Quat_q2", "Quat_q3")
_MAT = tuple(f"Mat[{i}][{j}]" for i in (1, 2, 3) for j in (1, 2, 3))  # row-major: R[i-1, j-1]
_EULER = ("Roll", "Pitch", "Yaw")
_RATE_KEYS = ("update rate", "sample rate", "sampling rate", "output rate", "sampling frequency", "frequency")
_RATE = re.compile(r"^\s*([0-9]+(?:\.[0-9]*)?|\.[0-9]+)\s*(?:hz)?\s*$", re.IGNORECASE)
_DEVICE_IN_NAME = re.compile(r"^[0-9A-Fa-f]{8}$")
_SHOWN = 40


@dataclass(frozen=True, eq=False)
class XsensFile:
    """One Xsens MT Manager text export.

    ``packet_counter``: ``(T,)`` int64, unwrapped (see the module docstring), strictly increasing.
    ``rate``: Hz from the header (``Update Rate`` or a similar line), ``None`` when the header states none.
    ``columns``: every column of the file but ``PacketCounter``, name -> ``(T,)`` float64, NaN for empty cells.
    ``device_id``: the device's ID (the ``DeviceId`` header line, else the file name's last ``_`` part when it is
    8 hex digits as in ``MT_012005D6_009-001_00B421E6.txt``, else the part after ``MT_``), ``None`` if none.
    ``header``: the ``// Key: value`` header lines (keys as written, stripped).
    ``source``: the file's path, for messages.
    """

    packet_counter: np.ndarray
    rate: float | None
    columns: dict[str, np.ndarray]
    device_id: str | None
    source: str
    header: dict[str, str] = field(default_factory=dict)

    @property
    def nframes(self) -> int:
        """Number of packets (rows) ``T``."""
        return int(self.packet_counter.shape[0])

    def has(self, names: Sequence[str]) -> bool:
        """Whether the file has every column of ``names``."""
        return all(n in self.columns for n in names)

    def stack(self, names: Sequence[str]) -> np.ndarray:
        """The columns ``names`` side by side, ``(T, len(names))`` float64 (a new array)."""
        missing = [n for n in names if n not in self.columns]
        if missing:
            raise SpecError(f"{self.source}: no column(s) {', '.join(missing)}")
        return np.column_stack([self.columns[n] for n in names]).astype(np.float64)

    def _vec(self, names: Sequence[str]) -> np.ndarray | None:
        return self.stack(names) if self.has(names) else None

    def acc(self) -> np.ndarray | None:
        """``Acc_X, Acc_Y, Acc_Z`` ``(T, 3)`` (m/s², sensor frame), or None when absent."""
        return self._vec(_ACC)

    def gyr(self) -> np.ndarray | None:
        """``Gyr_X, Gyr_Y, Gyr_Z`` ``(T, 3)`` (rad/s, sensor frame), or None when absent."""
        return self._vec(_GYR)

    def mag(self) -> np.ndarray | None:
        """``Mag_X, Mag_Y, Mag_Z`` ``(T, 3)`` (Xsens arbitrary units, sensor frame), or None when absent."""
        return self._vec(_MAG)

    def quat(self) -> np.ndarray | None:
        """Orientation sensor -> earth as quaternions ``(T, 4)`` ``(w, x, y, z)``, or None when the file has none.

        From ``Quat_q0..q3`` as written when present (and not all empty); else from the matrix ``Mat[i][j]``
        (unit norm, ``w >= 0``); else from ``Roll, Pitch, Yaw`` (degrees, ``Rz(yaw) Ry(pitch) Rx(roll)``).
        Rows with a missing cell are NaN.
        """
        if self.has(_QUAT):
            q = self.stack(_QUAT)
            if not np.all(np.isnan(q)) or not (self.has(_MAT) or self.has(_EULER)):
                return q
        if self.has(_MAT):
            return matrix_to_quat(self.stack(_MAT).reshape(-1, 3, 3))
        if self.has(_EULER):
            return euler_zyx_to_quat(np.deg2rad(self.stack(_EULER)))
        return None

    def matrix(self) -> np.ndarray | None:
        """The orientation matrices ``(T, 3, 3)`` (``R[t, i-1, j-1] = Mat[i][j]``), or None when absent."""
        return self.stack(_MAT).reshape(-1, 3, 3) if self.has(_MAT) else None

    def time(self, rate: float | None = None, start: int | None = None) -> np.ndarray:
        """``(packet_counter - start) / rate`` (s), ``start`` the first packet unless given, ``rate`` the header's
        unless given. Raises :class:`SpecError` when there is no rate."""
        r = self.rate if rate is None else float(rate)
        if r is None:
            raise SpecError(f"{self.source}: the header states no update rate; give one")
        c0 = int(self.packet_counter[0]) if start is None else int(start)
        return (self.packet_counter - c0) / r


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """Quaternions ``(T, 4)`` ``(w, x, y, z)``, ``w >= 0``, unit norm, of rotation matrices ``(T, 3, 3)``; rows
    with a non-finite entry give NaN."""
    R = np.asarray(R, dtype=np.float64)
    out = np.full(R.shape[:-2] + (4,), np.nan)
    ok = np.all(np.isfinite(R), axis=(-2, -1))
    if np.any(ok):
        out[ok] = rot.quat_from_matrix(R[ok])
    return out


def euler_zyx_to_quat(rpy: np.ndarray) -> np.ndarray:
    """Quaternions ``(T, 4)`` of ``R = Rz(yaw) Ry(pitch) Rx(roll)``, ``rpy`` ``(T, 3)`` = roll, pitch, yaw (rad)."""
    rpy = np.asarray(rpy, dtype=np.float64)
    half = rpy / 2.0
    c, s = np.cos(half), np.sin(half)
    qx = np.stack([c[:, 0], s[:, 0], 0 * s[:, 0], 0 * s[:, 0]], -1)
    qy = np.stack([c[:, 1], 0 * s[:, 1], s[:, 1], 0 * s[:, 1]], -1)
    qz = np.stack([c[:, 2], 0 * s[:, 2], 0 * s[:, 2], s[:, 2]], -1)
    q = rot.quat_mul(rot.quat_mul(qz, qy), qx)
    return q * np.where(q[:, :1] < 0, -1.0, 1.0)


# --------------------------------------------------------------------------------------------- reading


def _device_from_name(path: Path) -> str | None:
    stem = path.stem
    parts = stem.split("_")
    if len(parts) >= 2 and _DEVICE_IN_NAME.fullmatch(parts[-1]):
        return parts[-1]
    if stem.startswith("MT_") and len(parts) >= 2 and parts[1]:
        return parts[1]
    return None


def _header_rate(path: Path, header: dict[str, str], where: dict[str, int]) -> float | None:
    for key, value in header.items():
        if key.lower() in _RATE_KEYS:
            m = _RATE.match(value)
            if not m or float(m.group(1)) <= 0:
                raise SpecError(f"{path}: line {where[key]}: {key}: {value[:_SHOWN]!r} is not a rate in Hz "
                                "(e.g. '100.0Hz')")
            return float(m.group(1))
    return None


def read_xsens(path: str | Path) -> XsensFile:
    """Read an Xsens MT Manager text export (see the module docstring).

    Raises :class:`SpecError` (one line, starting with the path, naming the line and column) for: a missing or
    unreadable file, no column-name row, no ``PacketCounter`` column, a duplicate column name, no data rows, a row
    with the wrong number of cells, a non-numeric cell, a packet counter that is empty, not an integer in
    ``0..65535``, repeated or going back, and an ``Update Rate`` header line that is not a rate.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig", errors="replace")
    except FileNotFoundError:
        raise SpecError(f"{path}: no such Xsens file") from None
    except OSError as e:  # a directory, no permission, ...
        raise SpecError(f"{path}: cannot read: {e.strerror or e}") from None
    lines = [line.rstrip("\r") for line in text.split("\n")]

    header: dict[str, str] = {}
    where: dict[str, int] = {}
    i = 0
    while i < len(lines) and (lines[i].startswith("//") or not lines[i].strip()):
        key, colon, value = lines[i][2:].partition(":")
        if colon and key.strip():
            header.setdefault(key.strip(), value.strip())
            where.setdefault(key.strip(), i + 1)
        i += 1
    if i >= len(lines):
        raise SpecError(f"{path}: no column-name row after the '//' header (not an MT Manager text export?)")
    hline = i + 1
    names_line = lines[i]
    delim = "\t" if "\t" in names_line else (";" if ";" in names_line else ",")
    names = [c.strip() for c in names_line.split(delim)]
    while len(names) > 1 and names[-1] == "":  # a trailing delimiter
        names.pop()
    if "PacketCounter" not in names:
        shown = ", ".join(repr(n[:_SHOWN]) for n in names[:6]) + (", ..." if len(names) > 6 else "")
        raise SpecError(f"{path}: line {hline}: no 'PacketCounter' column (columns: {shown}); export the packet "
                        "counter from MT Manager")
    seen: dict[str, int] = {}
    for j, n in enumerate(names, start=1):
        if n == "":
            raise SpecError(f"{path}: line {hline}, column {j}: empty column name")
        if n in seen:
            raise SpecError(f"{path}: line {hline}, column {j}: duplicate column name {n!r} (also column {seen[n]})")
        seen[n] = j

    ncols = len(names)
    data = _fast_body(lines[i + 1 :], delim, ncols)
    if data is not None:
        line_no = [k + 1 for k in range(i + 1, len(lines)) if lines[k].strip()]
        return _build(path, header, where, names, data, line_no)
    rows: list[list[str]] = []
    line_no: list[int] = []
    for k in range(i + 1, len(lines)):
        line = lines[k]
        if not line.strip() or line.startswith("//"):
            continue
        cells = line.split(delim)
        if len(cells) > ncols and all(c.strip() == "" for c in cells[ncols:]):
            cells = cells[:ncols]
        if len(cells) != ncols:
            raise SpecError(f"{path}: line {k + 1}: {len(cells)} cells, expected {ncols} (as in the column names, "
                            f"line {hline})")
        rows.append(cells)
        line_no.append(k + 1)
    if not rows:
        raise SpecError(f"{path}: no data rows after the column names (line {hline})")

    table = np.char.strip(np.array(rows, dtype=str))
    data = _to_float(path, table, line_no, names, digit_separators=False, shown=_SHOWN)
    return _build(path, header, where, names, data, line_no)


def _build(path: Path, header: dict[str, str], where: dict[str, int], names: list[str], data: np.ndarray,
           line_no: list[int]) -> XsensFile:
    pc_j = names.index("PacketCounter")
    counter = _unwrap(path, data[:, pc_j], line_no)
    columns = {n: np.ascontiguousarray(data[:, j]) for j, n in enumerate(names) if j != pc_j}
    device = header.get("DeviceId") or header.get("Device ID") or _device_from_name(path)
    return XsensFile(packet_counter=counter, rate=_header_rate(path, header, where), columns=columns,
                     device_id=device, source=str(path), header=header)


def _fast_body(lines: list[str], delim: str, ncols: int) -> np.ndarray | None:
    """The data rows parsed by numpy's C reader, or None where anything is unusual (comment or blank lines in
    the body, quotes, digit separators, a wrong cell count...): the careful path then names any error."""
    body = "\n".join(line for line in lines if line.strip())
    if not body or "//" in body or '"' in body or "_" in body:
        return None
    d = delim
    body = d + body.replace("\n", d + "\n" + d) + d  # every cell between two delimiters
    body = body.replace(d + d, d + "nan" + d)
    body = body.replace(d + d, d + "nan" + d)  # replace() does not overlap matches: a second pass
    body = "\n".join(line[1:-1] for line in body.split("\n"))
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            data = np.loadtxt(io.StringIO(body), delimiter=d, comments=None, dtype=np.float64, ndmin=2)
    except Exception:  # noqa: BLE001 - any rejection: the careful path explains it
        return None
    return data if data.shape[1] == ncols else None


def _unwrap(path: Path, raw: np.ndarray, line_no: list[int]) -> np.ndarray:
    bad = np.flatnonzero(~np.isfinite(raw) | (raw != np.round(raw)) | (raw < 0) | (raw >= COUNTER_MODULUS))
    if bad.size:
        r = int(bad[0])
        what = "empty" if np.isnan(raw[r]) else f"{float(raw[r])!r}"
        raise SpecError(f"{path}: line {line_no[r]}, column 'PacketCounter': {what} is not a packet counter "
                        f"(an integer 0..{COUNTER_MODULUS - 1})")
    c = raw.astype(np.int64)
    step = np.diff(c) % COUNTER_MODULUS
    bad = np.flatnonzero((step == 0) | (step > COUNTER_MODULUS // 2))
    if bad.size:
        r = int(bad[0]) + 1
        what = "repeats" if step[r - 1] == 0 else "goes back from"
        raise SpecError(f"{path}: line {line_no[r]}, column 'PacketCounter': packet {int(c[r])} {what}"
                        + (f" {int(c[r - 1])}" if step[r - 1] != 0 else f" (line {line_no[r - 1]})")
                        + " (packets must follow each other; a gap of more than "
                        f"{COUNTER_MODULUS // 2} packets is taken as going back)")
    return np.concatenate([[c[0]], c[0] + np.cumsum(step)]).astype(np.int64)


# --------------------------------------------------------------------------------------------- aligning


def align_xsens(files: Sequence[XsensFile]) -> tuple[np.ndarray, list[np.ndarray]]:
    """Put several Xsens files of one recording on a common packet-counter timeline.

    Returns ``(counter, rows)``: ``counter`` ``(T,)`` int64 is the sorted **union** of the files' packet counters;
    ``rows[i]`` ``(T,)`` int64 is, for each entry of ``counter``, the row of ``files[i]`` with that packet, or -1
    where the device sent none (so ``np.where(rows[i] >= 0, col[rows[i]], nan)`` is a column on the common
    timeline). A packet that no file has is absent from ``counter`` (the gap shows in the counter).

    Each file's counter is unwrapped on its own, from its first packet; files whose first packets lie on either
    side of a wrap (e.g. 65530 and 3) are brought to the same epoch by shifting each file by the multiple of 65536
    that puts its first packet within half the counter range of the first file's.
    """
    files = list(files)
    if not files:
        raise ValueError("align_xsens: no files")
    ref = int(files[0].packet_counter[0])
    half = COUNTER_MODULUS // 2
    shifted = []
    for f in files:
        c = f.packet_counter
        k = np.floor((ref - int(c[0]) + half) / COUNTER_MODULUS)
        shifted.append(c + int(k) * COUNTER_MODULUS)
    counter = np.unique(np.concatenate(shifted)).astype(np.int64)
    base = int(counter[0])
    if base < 0:  # keep the counter non-negative: shift the whole timeline up by whole wraps
        lift = (-base + COUNTER_MODULUS - 1) // COUNTER_MODULUS * COUNTER_MODULUS
        counter = counter + lift
        shifted = [s + lift for s in shifted]
    rows = []
    for s in shifted:
        r = np.full(counter.shape[0], -1, dtype=np.int64)
        r[np.searchsorted(counter, s)] = np.arange(s.shape[0])
        rows.append(r)
    return counter, rows
