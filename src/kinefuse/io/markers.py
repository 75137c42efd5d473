"""Marker trajectories (TRC, C3D) as a :class:`~kinefuse.io.recording.Recording`, and the lab frame.

A marker file becomes the columns ``<name>.x, <name>.y, <name>.z`` (metres) per marker, where ``name`` is the
marker's label made a valid sensor name by :func:`label_to_name`: surrounding blanks removed, a Vicon subject
prefix (``"Bob:LASI"`` -> ``"LASI"``) dropped, and dots and blanks inside the label replaced by ``_`` (sensor
names have no dots: OpenSim's ``R.ASIS`` is the sensor ``R_ASIS``). A marker missing in a frame is NaN in all
three columns, never dropped.

The lab frame: marker files are in the lab's axes. ``lab_axes`` says, for each model axis in turn, which lab axis
it is, with a sign: ``("x", "z", "-y")`` turns a Z-up lab into a Y-up (OpenSim) model frame. The default
``("x", "y", "z")`` takes the file's axes as the model's.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from ..model.spec import SpecError
from .recording import Recording

__all__ = ["MARKER_COMPONENTS", "UNIT_SCALE", "lab_rotation", "label_to_name", "marker_recording", "unit_scale"]

MARKER_COMPONENTS = ("x", "y", "z")

#: Length units accepted in marker files, as a factor to metres (keys lower case).
UNIT_SCALE = {"mm": 1e-3, "millimeters": 1e-3, "millimetres": 1e-3, "cm": 1e-2, "m": 1.0, "meters": 1.0,
              "metres": 1.0, "dm": 0.1, "in": 0.0254, "inches": 0.0254}


def unit_scale(unit: str, where: str) -> float:
    """Factor from ``unit`` to metres; :class:`SpecError` naming ``where`` for an unknown unit."""
    key = unit.strip().lower()
    if key not in UNIT_SCALE:
        raise SpecError(f"{where}: unknown length unit {unit!r} (expected one of mm, cm, m, in)")
    return UNIT_SCALE[key]


def label_to_name(label: str) -> str:
    """The sensor name of a marker label (see the module docstring)."""
    name = label.strip()
    if ":" in name:
        name = name.rsplit(":", 1)[1].strip()
    return "_".join(name.replace(".", " ").split())


def lab_rotation(lab_axes: Sequence[str], where: str = "lab_axes") -> np.ndarray:
    """The 3x3 matrix taking lab coordinates to model coordinates: row ``i`` picks (and signs) the lab axis
    named by ``lab_axes[i]``. Rejects anything that is not a proper rotation of the axes."""
    if isinstance(lab_axes, str) or len(lab_axes) != 3:
        raise SpecError(f"{where}: must list three axes, e.g. [\"x\", \"z\", \"-y\"], got {lab_axes!r}")
    R = np.zeros((3, 3))
    for i, a in enumerate(lab_axes):
        s = str(a).strip().lower()
        sign = -1.0 if s.startswith("-") else 1.0
        s = s.lstrip("+-")
        if s not in ("x", "y", "z"):
            raise SpecError(f"{where}: axis {i + 1} must be x, y or z with an optional sign, got {a!r}")
        R[i, "xyz".index(s)] = sign
    if not np.allclose(R @ R.T, np.eye(3)) or np.linalg.det(R) < 0:
        raise SpecError(f"{where}: {list(lab_axes)!r} is not a rotation (each lab axis once, right-handed)")
    return R


def marker_recording(time: np.ndarray, labels: Sequence[str], xyz: np.ndarray, source: str,
                     lab_axes: Sequence[str] | None = None) -> Recording:
    """A :class:`Recording` from marker trajectories ``xyz`` ``(T, M, 3)`` in metres (NaN where missing),
    labelled ``labels`` (``M``), in the lab frame; rotated to the model frame by ``lab_axes``."""
    xyz = np.array(xyz, dtype=np.float64)
    if xyz.ndim != 3 or xyz.shape[1] != len(labels) or xyz.shape[2] != 3:
        raise SpecError(f"{source}: marker data must be (frames, {len(labels)}, 3), got {xyz.shape}")
    names = [label_to_name(lab) for lab in labels]
    seen: dict[str, str] = {}
    for lab, name in zip(labels, names):
        if not name:
            raise SpecError(f"{source}: a marker has an empty label")
        if name in seen:
            raise SpecError(f"{source}: markers {seen[name]!r} and {lab!r} both give the sensor name {name!r}")
        seen[name] = lab
    bad = ~np.all(np.isfinite(xyz), axis=2)
    xyz[bad] = np.nan  # a marker with any non-finite coordinate is missing in that frame
    if lab_axes is not None:
        xyz = xyz @ lab_rotation(lab_axes).T
    columns = [f"{n}.{c}" for n in names for c in MARKER_COMPONENTS]
    return Recording(np.asarray(time, dtype=np.float64), columns, xyz.reshape(xyz.shape[0], -1), source,
                     frozenset(columns))
