"""TRC marker files (the OpenSim / Motion Analysis text format) as a :class:`Recording`.

Layout: line 1 ``PathFileType 4 (X/Y/Z) <name>``; line 2 the header keys (``DataRate CameraRate NumFrames
NumMarkers Units OrigDataRate OrigDataStartFrame OrigNumFrames``) and line 3 their values; line 4 ``Frame#
Time`` and the marker labels; line 5 the coordinate names ``X1 Y1 Z1 X2 ...``; then one row per frame, tab
separated: frame number, time (s), then x, y, z per marker. An empty cell is a missing coordinate (the marker is
missing in that frame); a row may stop early when its last markers are missing.

Positions are converted from the header's ``Units`` to metres; the time column is used as it is (it must
increase). Labels become sensor names by :func:`.markers.label_to_name` (``R.ASIS`` -> ``R_ASIS``). Every
rejection is a one-line :class:`SpecError` naming the file and line.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from ..model.spec import SpecError
from .markers import marker_recording, unit_scale
from .recording import Recording

__all__ = ["TRCInfo", "read_trc"]


@dataclass(frozen=True)
class TRCInfo:
    """The header of a TRC file: rate (Hz), units as written, labels as written, header key -> value."""

    rate: float
    units: str
    labels: tuple[str, ...]
    header: dict[str, str]


def _cells(line: str) -> list[str]:
    return line.rstrip("\r\n").split("\t")


def read_trc(path: str | Path, lab_axes: Sequence[str] | None = None) -> tuple[Recording, TRCInfo]:
    """Read a TRC file: the markers as a :class:`Recording` (metres, NaN where missing) and its header."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except FileNotFoundError:
        raise SpecError(f"{path}: no such file") from None
    except OSError as e:
        raise SpecError(f"{path}: cannot read ({e.strerror})") from None
    lines = text.splitlines()
    if not lines or not lines[0].strip():
        raise SpecError(f"{path}: empty file")
    if not lines[0].split() or lines[0].split()[0] != "PathFileType":
        raise SpecError(f"{path}: line 1: not a TRC file (expected 'PathFileType', got {lines[0][:40]!r})")
    if len(lines) < 5:
        raise SpecError(f"{path}: truncated header ({len(lines)} lines; a TRC header has 5)")
    keys, vals = lines[1].split(), lines[2].split()
    if len(keys) != len(vals):
        raise SpecError(f"{path}: line 3: {len(vals)} header values for the {len(keys)} keys of line 2")
    header = dict(zip(keys, vals))
    for key in ("DataRate", "NumMarkers", "Units"):
        if key not in header:
            raise SpecError(f"{path}: line 2: header key {key!r} missing")
    try:
        rate = float(header["DataRate"])
        nmark = int(float(header["NumMarkers"]))
    except ValueError:
        raise SpecError(f"{path}: line 3: DataRate {header['DataRate']!r} or NumMarkers "
                        f"{header['NumMarkers']!r} is not a number") from None
    scale = unit_scale(header["Units"], f"{path}: line 3: Units")
    label_cells = _cells(lines[3])
    if len(label_cells) < 2 or label_cells[0].strip() != "Frame#" or label_cells[1].strip() != "Time":
        raise SpecError(f"{path}: line 4: expected 'Frame#' and 'Time' before the marker labels")
    labels = [c.strip() for c in label_cells[2:] if c.strip()]
    if len(labels) != nmark:
        raise SpecError(f"{path}: line 4: {len(labels)} marker labels, but NumMarkers is {nmark}")
    ncol = 2 + 3 * nmark
    rows: list[np.ndarray] = []
    row_lines: list[int] = []
    for ln in range(5, len(lines)):
        line = lines[ln]
        if not line.strip():
            continue
        cells = _cells(line)
        while len(cells) > ncol and not cells[-1].strip():
            cells.pop()  # trailing tabs
        if len(cells) > ncol:
            raise SpecError(f"{path}: line {ln + 1}: {len(cells)} cells, expected at most {ncol} "
                            f"(frame, time and 3 x {nmark} markers)")
        cells = [c.strip() or "nan" for c in cells] + ["nan"] * (ncol - len(cells))
        try:
            rows.append(np.array(cells, dtype=np.float64))
        except ValueError:
            j = next(j for j, c in enumerate(cells) if not _is_float(c))
            what = "frame" if j == 0 else "time" if j == 1 else f"{labels[(j - 2) // 3]}.{'xyz'[(j - 2) % 3]}"
            raise SpecError(f"{path}: line {ln + 1}, column {j + 1} ({what}): not a number: {cells[j]!r}") from None
        row_lines.append(ln + 1)
    if not rows:
        raise SpecError(f"{path}: no data rows after the header")
    data = np.vstack(rows)
    time = data[:, 1]
    bad = np.flatnonzero(~np.isfinite(time))
    if bad.size:
        raise SpecError(f"{path}: line {row_lines[bad[0]]}: the time cell is empty or not finite")
    dec = np.flatnonzero(np.diff(time) <= 0)
    if dec.size:
        i = int(dec[0]) + 1
        raise SpecError(f"{path}: line {row_lines[i]}: time {float(time[i])!r} does not increase "
                        f"(previous {float(time[i - 1])!r})")
    xyz = data[:, 2:].reshape(len(rows), nmark, 3) * scale
    rec = marker_recording(time, labels, xyz, str(path), lab_axes)
    return rec, TRCInfo(rate, header["Units"], tuple(labels), header)


def _is_float(s: str) -> bool:
    try:
        float(s)
    except ValueError:
        return False
    return True
