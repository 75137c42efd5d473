"""Bind a recording's columns to a model's sensors: one ``(T, dim)`` array per sensor, NaN where missing.

Recordings: CSV (FORMATS.md), TRC and C3D marker files, OpenSense orientation ``.sto`` files and ``*.map.toml``
mapping files (foreign CSV, Xsens and ``.sto`` exports). Columns of a CSV must match the model's sensors
exactly; marker files are taken as labs write them: labels that match no sensor are listed and ignored, and
marker sensors the files do not have are listed and have no readings (see :func:`bind`).
"""

from __future__ import annotations

import difflib
from pathlib import Path
from typing import Sequence

import numpy as np

from ..model.spec import SpecError
from ..sensors.registry import Model
from .recording import Recording, merge, read_csv
from .trc import read_trc


def read_recording(path: str | Path, lab_axes: Sequence[str] | None = None) -> Recording:
    """Read one recording by its suffix: ``.csv`` (or none), ``.trc``, ``.c3d``, ``.sto`` (OpenSense
    orientations), ``*.map.toml``. ``lab_axes`` turns a marker file's lab axes into the model's
    (:func:`.markers.lab_rotation`), and an OpenSense orientation file's earth frame likewise (each reading
    ``q`` becomes ``q_lab ⊗ q``, ``q_lab`` the rotation of ``lab_axes``: ``["x", "z", "-y"]`` is OpenSense's
    ``sensor_to_opensim_rotations = -pi/2 0 0``, a Z-up IMU earth frame into OpenSim's Y-up ground); CSV
    recordings and mapped sources are in the model frame."""
    p = Path(path)
    suffix = p.suffix.lower()
    if p.name.lower().endswith(".map.toml"):
        from .mapping import read_mapping

        return read_mapping(p)
    if suffix in ("", ".csv", ".txt"):
        return read_csv(p)
    if suffix == ".sto":
        return _orientation_sto(p, lab_axes)
    if suffix == ".trc":
        return read_trc(p, lab_axes)[0]
    if suffix == ".c3d":
        from .c3d import read_c3d

        return read_c3d(p, lab_axes)[0]
    raise SpecError(f"{p}: unsupported recording format {suffix!r} (kinefuse reads .csv, .trc, .c3d, OpenSense "
                    ".sto and *.map.toml mapping files)")


def _orientation_sto(path: Path, lab_axes: Sequence[str] | None = None) -> Recording:
    """An OpenSense orientation file (``DataType=Quaternion``): each column an IMU whose label is the sensor
    name (``label_to_name``), read as ``<imu>.qw, .qx, .qy, .qz``; turned into the model's axes by ``lab_axes``
    (``q_lab ⊗ q``, see :func:`read_recording`). Other ``.sto`` files need a mapping file."""
    from ..model.rotations import quat_from_matrix, quat_mul
    from .markers import lab_rotation, label_to_name
    from .sto import read_sto

    sto = read_sto(path)
    if sto.values.ndim != 3 or sto.values.shape[2] != 4:
        raise SpecError(f"{path}: not an orientation file (DataType=Quaternion); read other .sto files through a "
                        "*.map.toml mapping")
    values = np.array(sto.values, dtype=np.float64)
    if lab_axes is not None:
        q_lab = quat_from_matrix(lab_rotation(lab_axes))
        values = quat_mul(np.broadcast_to(q_lab, values.shape), values)  # (NaN readings stay NaN)
    names = [label_to_name(c) for c in sto.columns]
    columns = [f"{n}.{c}" for n in names for c in ("qw", "qx", "qy", "qz")]
    return Recording(sto.time, columns, values.reshape(len(sto.time), -1), str(path))


def read_recordings(paths: list[str | Path], lab_axes: Sequence[str] | None = None) -> Recording:
    """Read one or more recordings and fuse them on one timeline."""
    recs = [read_recording(p, lab_axes) for p in paths]
    if not recs:
        raise SpecError("no recording given")
    return recs[0] if len(recs) == 1 else merge(recs)


def bind(model: Model, recording: Recording, notes: list[str] | None = None) -> list[np.ndarray]:
    """Each sensor's readings in component order.

    Every model column must be present and every recording column must belong to a sensor; otherwise one line
    lists what is missing and what is extra. Marker-file columns (``recording.ignorable``) are the exception:
    those that match no sensor are ignored, and when the recording has marker-file columns, the model's marker
    sensors absent from it have no readings (NaN); both are described in ``notes`` (appended to), one line each.
    """
    wanted = model.columns
    have = set(recording.columns)
    missing = [c for c in wanted if c not in have]
    extra = [c for c in recording.columns if c not in set(wanted)]
    lenient = [] if notes is None else notes
    if recording.ignorable:
        markers = [s for s in model.sensors if s.kind == "marker"]
        if not any(c in have for s in markers for c in s.columns):
            labels = list(dict.fromkeys(c.rsplit(".", 1)[0] for c in recording.columns if c in recording.ignorable))
            raise SpecError(f"{recording.source}: none of its {len(labels)} marker labels ({', '.join(labels[:8])}"
                            f"{' ...' if len(labels) > 8 else ''}) is a marker of {model.body.name} "
                            f"({', '.join(s.name for s in markers[:8]) or 'it has no markers'}"
                            f"{' ...' if len(markers) > 8 else ''})")
        ignored = [c for c in extra if c in recording.ignorable]
        extra = [c for c in extra if c not in recording.ignorable]
        absent = [s.name for s in model.sensors
                  if s.kind == "marker" and not any(c in have for c in s.columns)]
        absent_set = set(absent)
        missing = [c for c in missing if c.rsplit(".", 1)[0] not in absent_set]
        if ignored:
            labels = list(dict.fromkeys(c.rsplit(".", 1)[0] for c in ignored))
            lenient.append(f"{recording.source}: {len(labels)} marker(s) match no sensor of {model.body.name} "
                           f"and are ignored: {', '.join(labels)}")
        if absent:
            lenient.append(f"{recording.source}: {len(absent)} marker sensor(s) of {model.body.name} are not in "
                           f"the marker file(s) and have no readings: {', '.join(absent)}")
    if missing or extra:
        parts = []
        if missing:
            parts.append(f"missing {len(missing)}: {', '.join(missing[:20])}" + (" ..." if len(missing) > 20 else ""))
        if extra:
            hints = []
            for c in extra[:20]:
                close = difflib.get_close_matches(c, missing or wanted, n=1)
                hints.append(f"{c} (did you mean {close[0]}?)" if close else c)
            parts.append(f"extra {len(extra)}: {', '.join(hints)}" + (" ..." if len(extra) > 20 else ""))
        raise SpecError(f"{recording.source}: columns do not match the sensors of {model.body.name}: "
                        + "; ".join(parts))
    index = {c: i for i, c in enumerate(recording.columns)}
    nan = np.full(recording.nframes, np.nan)
    out = [np.stack([recording.values[:, index[c]] if c in index else nan for c in s.columns], axis=1)
           for s in model.sensors]
    if not any(np.any(np.all(np.isfinite(z), axis=1)) for z in out):
        raise SpecError(f"{recording.source}: no usable reading (every reading is missing or non-finite)")
    return out
