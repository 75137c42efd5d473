"""Orientation-sensor placements from a calibration frame: what OpenSense's ``IMUPlacer`` does, as priors.

The subject stands in the model's initial pose (``[[segments]] initial``; for an ``.osim`` model its default
pose) in one frame of a recording of fused IMU orientations (OpenSense's ``placement_orientations.sto``, or the
first frame of the trial). An orientation sensor reads ``Rv(heading) ⊗ q_k ⊗ exp(rotation)`` (FORMATS.md), so
in that frame ``exp(rotation) = R_kᵀ Rv(heading)ᵀ Q``, ``R_k`` the segment's orientation in the initial pose and
``Q`` the reading (in the model's axes: read the file with ``lab_axes``). One heading, common to the sensors
(they share one earth frame), is taken from a base IMU as OpenSense does: the heading that turns the base IMU's
``base_heading_axis`` (its horizontal part) onto the model's forward direction (``forward``, default the world's
x axis, OpenSim's). Without a base IMU the heading is 0 (the earth frame's heading is the world's).

These are prior means: the estimator refines them (``rotation_std``, ``heading_std``), and the calibration's
assumption (the subject exactly in the model's pose) is only as good as the subject's stance.

OpenSense differs in one detail: it takes the heading angle as ``acos`` of the dot product of the base axis
(unit, not projected onto the horizontal plane) with the forward axis, which is larger than the horizontal
angle when the base axis is tilted (1.4 deg on the tutorial's torso IMU); here it is the horizontal angle.
"""

from __future__ import annotations

import copy
from typing import Sequence

import numpy as np

from ..model import rotations as rot
from ..model.kinematics import forward as forward_kinematics
from ..model.spec import SpecError, parse_spec
from ..sensors.registry import Model, build_model
from .recording import Recording

__all__ = ["placed_sensor_tables", "placement", "with_placement"]

_AXES = {"x": 0, "y": 1, "z": 2}
_QUAT = ("qw", "qx", "qy", "qz")


def _axis(text: str, where: str) -> np.ndarray:
    s = str(text).strip().lower()
    sign = -1.0 if s.startswith("-") else 1.0
    s = s.lstrip("+-")
    if s not in _AXES:
        raise SpecError(f"{where}: must be x, -x, y, -y, z or -z, got {text!r}")
    a = np.zeros(3)
    a[_AXES[s]] = sign
    return a


def placement(model: Model, recording: Recording, base_imu: str | None = None, base_heading_axis: str = "z",
              frame: int = 0, forward: Sequence[float] = (1.0, 0.0, 0.0)) -> tuple[dict[str, np.ndarray], float]:
    """``(rotations, heading)``: each orientation sensor's rotation (rotation vector, its frame in its segment's)
    and the common heading (rad, about the vertical) that make the model in its initial pose read exactly
    ``recording``'s frame ``frame`` (see the module docstring). Raises :class:`SpecError` (one line) when the
    recording lacks a sensor's reading in that frame, or ``base_imu`` is not one of its orientation sensors."""
    body = model.body
    sensors = [s for s in model.sensors if s.kind == "orientation"]
    if not sensors:
        raise SpecError(f"{model.source}: the model has no orientation sensor to place")
    if not -len(recording.time) <= frame < len(recording.time):
        raise SpecError(f"{recording.source}: frame {frame} is not in the recording ({len(recording.time)} frames)")
    have = set(recording.columns)
    Q = {}
    for s in sensors:
        if not all(f"{s.name}.{c}" in have for c in _QUAT):
            raise SpecError(f"{recording.source}: no orientation reading of sensor {s.name!r} to place it from")
        q = recording.select(s.name, _QUAT)[frame]
        if not np.all(np.isfinite(q)) or np.linalg.norm(q) == 0:
            raise SpecError(f"{recording.source}: sensor {s.name!r} has no reading at frame {frame} "
                            f"(t = {recording.time[frame]!r} s) to place it from")
        Q[s.name] = rot.matrix_from_quat(q / np.linalg.norm(q))
    up = np.asarray(body.up, dtype=float)
    heading = 0.0
    if base_imu is not None:
        if base_imu not in Q:
            raise SpecError(f"base_imu: {base_imu!r} is not an orientation sensor of {model.source} "
                            f"(sensors: {', '.join(Q)})")
        d = Q[base_imu] @ _axis(base_heading_axis, "base_heading_axis")
        f = np.asarray(forward, dtype=float)
        d_h, f_h = d - (d @ up) * up, f - (f @ up) * up
        if np.linalg.norm(d_h) < 1e-6 or np.linalg.norm(f_h) < 1e-6:
            raise SpecError(f"base_heading_axis: the axis {base_heading_axis!r} of {base_imu!r} (or the forward "
                            "direction) is vertical in the calibration frame: it gives no heading")
        heading = float(np.arctan2(up @ np.cross(f_h, d_h), f_h @ d_h))
    kin = forward_kinematics(body, body.initial)
    Rv_t = rot.exp(heading * up).T
    rotations = {s.name: rot.log(kin.R[s.segment].T @ Rv_t @ Q[s.name]) for s in sensors}
    return rotations, heading


def placed_sensor_tables(model: Model, recording: Recording, base_imu: str | None = None,
                         base_heading_axis: str = "z", frame: int = 0, rotation_std: float = 0.1,
                         heading_std: float = 0.1, forward: Sequence[float] = (1.0, 0.0, 0.0),
                         world: str = "earth") -> list[dict]:
    """The model's orientation-sensor tables (FORMATS.md ``[[sensors]]``, as in its spec) with ``rotation`` and
    ``heading`` set from :func:`placement` and the prior stds ``rotation_std`` and ``heading_std`` (rad): what a
    ``--config`` file's ``[[sensors]]`` lists to start the estimator from the calibration frame.

    ``world``: ``"earth"`` (default) keeps the IMUs' earth frame (in the model's axes) as the world: the heading
    priors are 0 and the model, in the calibration frame, faces where the base IMU says (as in OpenSense's IK,
    whose heading correction only places the sensors); ``"forward"`` turns the world so that the model faces
    ``forward`` there: the heading priors are :func:`placement`'s heading."""
    if world not in ("earth", "forward"):
        raise SpecError(f"world: must be earth or forward, got {world!r}")
    rotations, heading = placement(model, recording, base_imu, base_heading_axis, frame, forward)
    heading = heading if world == "forward" else 0.0
    tables = []
    for t in model.raw.get("sensors", []):
        if t.get("name") in rotations:
            t = copy.deepcopy(t)
            t.update(rotation=[float(v) for v in rotations[t["name"]]], rotation_std=float(rotation_std),
                     heading=heading, heading_std=float(heading_std))
            tables.append(t)
    return tables


def with_placement(model: Model, recording: Recording, base_imu: str | None = None, base_heading_axis: str = "z",
                   frame: int = 0, rotation_std: float = 0.1, heading_std: float = 0.1,
                   forward: Sequence[float] = (1.0, 0.0, 0.0), world: str = "earth") -> Model:
    """``model`` rebuilt with its orientation sensors placed from ``recording``'s frame ``frame``
    (:func:`placed_sensor_tables`)."""
    placed = {t["name"]: t for t in placed_sensor_tables(model, recording, base_imu, base_heading_axis, frame,
                                                         rotation_std, heading_std, forward, world)}
    raw = copy.deepcopy(model.raw)
    raw["sensors"] = [placed.get(t.get("name"), t) for t in raw.get("sensors", [])]
    from dataclasses import replace

    return replace(build_model(parse_spec(raw, source=model.source)), marker_set=model.marker_set)
