"""Sensor types by name, and the model (body + sensors) built from a spec."""

from __future__ import annotations

import copy
import fnmatch
import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from ..model.body import Body
from ..model.spec import ModelSpec, SpecError, _Where, load_spec, parse_spec
from .accel import Accel
from .base import Sensor
from .goniometer import Goniometer
from .gyro import Gyro
from .magnetometer import Magnetometer
from .marker import Marker
from .orientation import Orientation
from .pose import Pose

SENSOR_TYPES: dict[str, type[Sensor]] = {
    cls.kind: cls for cls in (Marker, Pose, Gyro, Accel, Magnetometer, Orientation, Goniometer)
}


def register_sensor_type(cls: type[Sensor]) -> type[Sensor]:
    """Make a user-defined sensor type usable in specs as ``type = cls.kind`` (usable as a decorator)."""
    if not cls.kind or not cls.components:
        raise ValueError("a sensor type needs a kind and its reading components")
    SENSOR_TYPES[cls.kind] = cls
    return cls


@dataclass(frozen=True, eq=False)
class Model:
    """A body with its sensors and the raw ``[estimation]`` options, as loaded from a spec."""

    body: Body
    sensors: tuple[Sensor, ...]
    estimation: dict[str, Any] = field(default_factory=dict)
    raw: dict[str, Any] = field(default_factory=dict, repr=False)
    source: str = "<spec>"
    marker_set: str | None = None  # an OpenSim marker set file whose markers an .osim model took (api.load_model)

    def sensor(self, name: str) -> Sensor:
        for s in self.sensors:
            if s.name == name:
                return s
        raise KeyError(f"no sensor named {name!r}")

    @property
    def columns(self) -> tuple[str, ...]:
        """Every recording column the model's sensors read, in sensor order."""
        return tuple(c for s in self.sensors for c in s.columns)


def build_sensors(body: Body, tables: tuple[dict, ...], source: str) -> tuple[Sensor, ...]:
    sensors: list[Sensor] = []
    seen: set[str] = set()
    for i, t in enumerate(tables):
        label = f"sensors[{i}]" + (f" ({t['name']!r})" if isinstance(t.get("name"), str) else "")
        w = _Where(source, label)
        kind = t.get("type")
        if kind not in SENSOR_TYPES:
            raise w.err("type", f"unknown sensor type {kind!r} (one of {', '.join(SENSOR_TYPES)})")
        sensor = SENSOR_TYPES[kind].from_spec(t, body, w)
        if sensor.name in seen:
            raise w.err("name", f"duplicate sensor name {sensor.name!r}")
        seen.add(sensor.name)
        sensors.append(sensor)
    return tuple(sensors)


def build_model(spec: ModelSpec) -> Model:
    return Model(spec.body, build_sensors(spec.body, spec.sensors, spec.source), spec.estimation, spec.raw,
                 spec.source)


def load_model(source: str | Path | dict) -> Model:
    """Load a model from a TOML file, a built-in name (``arm7``, ``fullbody``) or an already-parsed dict
    (``.osim`` files: :func:`kinefuse.api.load_model`, one layer up).

    Raises :class:`~kinefuse.model.spec.SpecError` (one line naming the file and field) for a bad spec.
    """
    if isinstance(source, dict):
        return build_model(parse_spec(source))
    return build_model(load_spec(source))




def with_sensors(model: Model, tables: list[dict], where: str = "sensors") -> Model:
    """``model`` with the sensors of ``tables`` (FORMATS.md ``[[sensors]]`` tables, e.g. a ``--config`` file's)
    appended to its own: the way to put IMUs on an imported ``.osim`` model. Each table is checked as a model
    spec's would be; an error is one line naming ``where`` (the file), ``sensors[i]`` and the field."""
    if not isinstance(tables, list) or not all(isinstance(t, dict) for t in tables):
        raise SpecError(f"{where}: sensors: must be a list of [[sensors]] tables")
    added = build_sensors(model.body, tuple(tables), str(where))
    have = {s.name for s in model.sensors}
    for i, s in enumerate(added):
        if s.name in have:
            raise SpecError(f"{where}: sensors[{i}] ({s.name!r}): name: the model {model.source} already has a "
                            f"sensor named {s.name!r}")
    raw = copy.deepcopy(model.raw)
    raw["sensors"] = list(raw.get("sensors", [])) + copy.deepcopy(tables)
    return replace(model, sensors=model.sensors + added, raw=raw)


def with_prior_stds(model: Model, position_std: dict[str, float] | None = None,
                    offset_std: dict[str, float] | None = None, where: str = "priors",
                    initial_std: dict[str, float] | None = None,
                    scale_std: dict[str, float] | None = None) -> Model:
    """``model`` rebuilt with new prior stds: ``position_std`` maps sensor-name patterns (``fnmatch``, e.g.
    ``"*ASIS"``, ``"*"``) to the placement std (m) of the sensors they match, ``offset_std`` segment-name
    patterns to the offset std (m), ``initial_std`` coordinate-name patterns (the names of ``states.csv``,
    ``<segment>.<coord>``, e.g. ``"pelvis.*"``, ``"*.knee_angle_r"``) to the prior std of those coordinates at the
    first frame (rad, or m for translations), ``scale_std`` segment-name patterns to the prior std of the
    segment's relative size (its children's offsets and its sensors' positions scaled together; see
    :func:`kinefuse.estimation.layout.build_params`). Later patterns win over earlier ones. A pattern that matches
    nothing, or a sensor without a placement, is a one-line :class:`SpecError` (``where`` names the table)."""
    raw = copy.deepcopy(model.raw)
    if not raw.get("segments"):
        raise SpecError(f"{where}: needs a model built from a spec (TOML or .osim)")
    body = model.body
    initial: dict[str, list[float]] = {}  # segment -> the initial stds of its coordinates
    for pattern, std in (initial_std or {}).items():
        hits = [c for c in body.coord_names if fnmatch.fnmatchcase(c, str(pattern))]
        if not hits:
            raise SpecError(f"{where}.initial_std: {pattern!r} matches no coordinate of {model.source} "
                            f"(coordinates are named <segment>.<coord>, e.g. {', '.join(body.coord_names[:3])})")
        if isinstance(std, bool) or not isinstance(std, (int, float)) or not math.isfinite(std) or std < 0:
            raise SpecError(f"{where}.initial_std: {pattern!r}: the std must be a number >= 0 (rad or m), "
                            f"got {std!r}")
        for k, seg in enumerate(body.segments):
            sl = body.coord_slice(k)
            for j, c in enumerate(body.coord_names[sl]):
                if c in hits:
                    initial.setdefault(seg.name, [float(v) for v in seg.initial_std])[j] = float(std)
    for t in raw["segments"]:
        if t.get("name") in initial:
            t["initial_std"] = initial[t["name"]]
    for key, patterns, items in (("position_std", position_std, raw.get("sensors", [])),
                                 ("offset_std", offset_std, raw["segments"]),
                                 ("scale_std", scale_std, raw["segments"])):
        for pattern, std in (patterns or {}).items():
            hits = [t for t in items if fnmatch.fnmatchcase(str(t.get("name", "")), pattern)]
            if not hits:
                what = "sensor" if key == "position_std" else "segment"
                raise SpecError(f"{where}.{key}: {pattern!r} matches no {what} of {model.source}")
            if isinstance(std, bool) or not isinstance(std, (int, float)) or not math.isfinite(std) or std < 0:
                unit = "relative" if key == "scale_std" else "m"
                raise SpecError(f"{where}.{key}: {pattern!r}: the std must be a number >= 0 ({unit}), got {std!r}")
            for t in hits:
                if key == "position_std" and "position.x" not in SENSOR_TYPES[t["type"]].param_names:
                    raise SpecError(f"{where}.{key}: {pattern!r} matches sensor {t['name']!r}, which has no "
                                    "placement (position) to estimate")
                t[key] = float(std)
    new = build_model(parse_spec(raw, source=model.source))
    return replace(new, marker_set=model.marker_set)


__all__ = ["Model", "SENSOR_TYPES", "SpecError", "build_model", "load_model", "register_sensor_type",
           "with_prior_stds", "with_sensors"]
