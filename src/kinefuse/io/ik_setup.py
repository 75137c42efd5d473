"""OpenSim inverse-kinematics setup files (``--ik-setup FILE``): marker weights as noise, coordinate tasks as
priors; and OpenSim scale setups (``--scale-setup FILE``), whose marker placer's task set fits the static trial
the same way (:func:`read_scale_setup`, :func:`static_model`).

OpenSim's InverseKinematicsTool minimises, per frame, ``Σ_i w_i |x_i − x̂_i|² + Σ_c w_c (θ_c − θ̄_c)²`` over the
markers and coordinates of its ``IKTaskSet``. kinefuse's per-frame cost is ``Σ |r|² / σ²`` for every reading, so
the same weighting is ``σ_i = s / √w_i`` for marker ``i`` and, for a coordinate task, a pseudo-reading of the
coordinate, ``θ̄_c`` at every frame, with noise ``σ_c = s / √w_c`` (a goniometer of gain 1 and no bias named
``<coord>_task``). ``s`` is the noise of a marker of weight 1 (``scale``, default 1 cm). Markers whose task is not
applied, has weight 0, or that have no task are not used (as in OpenSim) and are dropped from the model.

Supported: ``IKMarkerTask`` and ``IKCoordinateTask`` (``value_type`` ``default_value`` or ``manual_value``),
inline or in a separate file (``<IKTaskSet file="tasks.xml"/>``, relative to the setup file). ``from_file``
coordinate tasks are refused (one line). Every rejection is a one-line :class:`SpecError` naming the file.
"""

from __future__ import annotations

import copy
import xml.etree.ElementTree as ET
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from ..model.spec import SpecError, parse_spec
from ..sensors.registry import Model, build_model
from .markers import label_to_name
from .recording import Recording

__all__ = ["CoordinateTask", "IKSetup", "ScaleSetup", "apply_ik_setup", "read_ik_setup", "read_scale_setup",
           "static_model", "task_readings"]


@dataclass(frozen=True)
class CoordinateTask:
    weight: float
    value_type: str  # default_value | manual_value
    value: float  # manual_value's value (rad or m, as OpenSim stores it)


@dataclass(frozen=True)
class IKSetup:
    source: str
    marker_weights: dict[str, float]  # sensor name (label_to_name of the task name) -> weight (0: not used)
    coordinate_tasks: dict[str, CoordinateTask]  # OpenSim coordinate name -> task (applied, weight > 0)
    model_file: str | None
    marker_file: str | None
    time_range: tuple[float, float] | None


def _parse(path: Path) -> ET.Element:
    try:
        return ET.parse(path).getroot()
    except FileNotFoundError:
        raise SpecError(f"{path}: no such file") from None
    except ET.ParseError as e:
        raise SpecError(f"{path}: not an XML file ({e})") from None


def _flag(el: ET.Element, path: Path) -> bool:
    text = (el.findtext("apply") or "true").strip().lower()
    if text not in ("true", "false"):
        raise SpecError(f"{path}: task {el.get('name')!r}: apply must be true or false, got {text!r}")
    return text == "true"


def _weight(el: ET.Element, path: Path) -> float:
    text = (el.findtext("weight") or "1").strip()
    try:
        w = float(text)
    except ValueError:
        raise SpecError(f"{path}: task {el.get('name')!r}: weight is not a number: {text!r}") from None
    if not np.isfinite(w) or w < 0:
        raise SpecError(f"{path}: task {el.get('name')!r}: weight must be >= 0, got {text!r}")
    return w


def _task_set(tasks_el: ET.Element, path: Path) -> tuple[dict[str, float], dict[str, CoordinateTask]]:
    """The marker weights and coordinate tasks of an ``IKTaskSet`` element (inline, or in the file its ``file``
    attribute names, relative to ``path``'s folder)."""
    task_path = path
    if tasks_el.get("file"):
        task_path = path.parent / tasks_el.get("file")
        sub = _parse(task_path)
        tasks_el = sub if sub.tag == "IKTaskSet" else sub.find(".//IKTaskSet")
        if tasks_el is None:
            raise SpecError(f"{task_path}: no IKTaskSet")
    markers: dict[str, float] = {}
    coords: dict[str, CoordinateTask] = {}
    for el in tasks_el.iter("IKMarkerTask"):
        markers[label_to_name(el.get("name", ""))] = _weight(el, task_path) if _flag(el, task_path) else 0.0
    for el in tasks_el.iter("IKCoordinateTask"):
        name, w = el.get("name", ""), _weight(el, task_path)
        if not _flag(el, task_path) or w == 0:
            continue
        vt = (el.findtext("value_type") or "default_value").strip()
        if vt not in ("default_value", "manual_value"):
            raise SpecError(f"{task_path}: coordinate task {name!r}: value_type {vt!r} is not supported "
                            "(default_value or manual_value)")
        try:
            value = float((el.findtext("value") or "0").strip())
        except ValueError:
            raise SpecError(f"{task_path}: coordinate task {name!r}: value is not a number") from None
        coords[name] = CoordinateTask(w, vt, value)
    if not markers and not coords:
        raise SpecError(f"{task_path}: the IKTaskSet has no marker or coordinate task")
    return markers, coords


def _time_range(el: ET.Element | None) -> tuple[float, float] | None:
    text = el.findtext("time_range") if el is not None else None
    if text and len(text.split()) == 2:
        try:
            a, b = (float(x) for x in text.split())
            return a, b
        except ValueError:
            pass
    return None


def read_ik_setup(path: str | Path) -> IKSetup:
    """Read an OpenSim IK setup (or a bare IKTaskSet) file."""
    path = Path(path)
    root = _parse(path)
    tool = root.find(".//InverseKinematicsTool")
    tasks_el = (tool if tool is not None else root).find(".//IKTaskSet")
    if tasks_el is None and root.tag == "IKTaskSet":
        tasks_el = root
    if tasks_el is None:
        raise SpecError(f"{path}: no IKTaskSet (not an OpenSim inverse-kinematics setup file)")
    markers, coords = _task_set(tasks_el, path)
    get = (lambda tag: (tool.findtext(tag) or "").strip() or None) if tool is not None else (lambda tag: None)
    return IKSetup(str(path), markers, coords, get("model_file"), get("marker_file"), _time_range(tool))


@dataclass(frozen=True)
class ScaleSetup:
    """What kinefuse takes from an OpenSim scale setup (``--scale-setup FILE``): the marker placer's task set,
    which fits the static trial as OpenSim's marker placer fits it, the static trial, and the generic model's
    marker set. File names are resolved against the setup file's folder, as OpenSim does."""

    source: str
    placer: IKSetup  # the MarkerPlacer's IKTaskSet (marker weights, coordinate tasks) and its time range
    static_file: Path | None  # the MarkerPlacer's marker_file (else the ModelScaler's)
    marker_set_file: Path | None  # the GenericModelMaker's marker_set_file
    placer_applied: bool  # the MarkerPlacer's apply flag
    model_file: Path | None = None  # the GenericModelMaker's model_file (the generic model the setup is for)


def read_scale_setup(path: str | Path) -> ScaleSetup:
    """Read an OpenSim ScaleTool setup file (e.g. ``subject01_Setup_Scale.xml``). Its ``MeasurementSet`` (the
    scale factors OpenSim computes from marker distances) is not read: kinefuse estimates the segment sizes
    from the trials themselves."""
    path = Path(path)
    root = _parse(path)
    tool = root if root.tag == "ScaleTool" else root.find(".//ScaleTool")
    if tool is None:
        raise SpecError(f"{path}: no ScaleTool (not an OpenSim scale setup file)")
    placer = tool.find("MarkerPlacer")
    tasks_el = placer.find("IKTaskSet") if placer is not None else None
    if tasks_el is None:
        raise SpecError(f"{path}: the ScaleTool has no MarkerPlacer with an IKTaskSet (the tasks the static trial "
                        "is fitted with)")
    markers, coords = _task_set(tasks_el, path)
    scaler = tool.find("ModelScaler")

    def file_of(el: ET.Element | None, tag: str) -> Path | None:
        text = (el.findtext(tag) or "").strip() if el is not None else ""
        return None if not text or text == "Unassigned" else path.parent / text

    static = file_of(placer, "marker_file") or file_of(scaler, "marker_file")
    applied = (placer.findtext("apply") or "true").strip().lower() != "false"
    setup = IKSetup(str(path), markers, coords, None, None if static is None else str(static), _time_range(placer))
    maker = tool.find("GenericModelMaker")
    return ScaleSetup(str(path), setup, static, file_of(maker, "marker_set_file"), applied,
                      file_of(maker, "model_file"))


def apply_ik_setup(model: Model, setup: IKSetup, scale: float = 0.01, keep_unused: bool = False
                   ) -> tuple[Model, dict[str, float], list[str]]:
    """The model with marker noise ``scale / √w`` (unused markers dropped) and a ``<coord>_task`` goniometer per
    coordinate task; returns it, the task readings (column -> constant value) and notes for the summary.

    ``keep_unused``: keep the markers without a task in the model (with their own noise), for a static trial
    that uses them; the caller then ignores their readings in the trial the setup is for
    (:func:`unused_markers` names them)."""
    raw = copy.deepcopy(model.raw)
    if not raw.get("segments"):
        raise SpecError(f"{setup.source}: --ik-setup needs a model built from a spec (TOML or .osim)")
    notes: list[str] = []
    kept, dropped = [], []
    for s in raw.get("sensors", []):
        if s.get("type") != "marker":
            kept.append(s)
            continue
        w = setup.marker_weights.get(s["name"], 0.0)
        if w > 0:
            s["noise"] = scale / float(np.sqrt(w))
            kept.append(s)
        else:
            dropped.append(s["name"])
            if keep_unused:
                kept.append(s)
    if dropped:
        notes.append(f"{setup.source}: {len(dropped)} marker(s) without an applied task of weight > 0 are not used"
                     + (" (but in the static trial)" if keep_unused else "") + ": " + ", ".join(dropped))
    unknown = sorted(set(setup.marker_weights) - {s["name"] for s in raw.get("sensors", [])})
    if unknown:
        notes.append(f"{setup.source}: marker task(s) for markers the model does not have: {', '.join(unknown)}")
    owner = _coordinate_owners(raw)
    readings: dict[str, float] = {}
    skipped = []
    for c, task in setup.coordinate_tasks.items():
        if c not in owner:
            skipped.append(c)  # locked (a constant in the model) or not in the model
            continue
        spec, readings[f"{c}_task.angle"] = _task_goniometer(c, task, owner, scale)
        kept.append(spec)
    if skipped:
        notes.append(f"{setup.source}: coordinate task(s) for coordinates the model does not estimate (locked or "
                     f"absent): {', '.join(skipped)}")
    raw["sensors"] = kept
    new = replace(build_model(parse_spec(raw, source=model.source)), marker_set=model.marker_set)
    return new, readings, notes


def unused_markers(model: Model, setup: IKSetup) -> set[str]:
    """The model's marker sensors that the setup gives no applied task of weight > 0."""
    return {s.name for s in model.sensors if s.kind == "marker" and setup.marker_weights.get(s.name, 0.0) <= 0}


def static_model(model: Model, placer: IKSetup, scale: float = 0.01
                 ) -> tuple[Model, dict[str, float], set[str], list[str]]:
    """``model`` (the movement trial's, after :func:`apply_ik_setup`) as a static trial fitted by OpenSim's
    marker placer sees it: markers with noise ``scale / √w`` of the placer's weights, a ``<coord>_task``
    goniometer per placer coordinate task (those the movement trial has too take the placer's weight, the others
    are added after the model's sensors, so that every sensor of ``model`` keeps its index). Returns it, the task
    readings (NaN for tasks of the movement trial only), the sensors without a reading in the static trial
    (markers the placer gives no weight, those tasks) and notes."""
    raw = copy.deepcopy(model.raw)
    if not raw.get("segments"):
        raise SpecError(f"{placer.source}: --scale-setup needs a model built from a spec (TOML or .osim)")
    owner = _coordinate_owners(raw)
    sensors, readings, unused, left = raw.get("sensors", []), {}, set(), []
    have = {s["name"] for s in sensors}
    for s in sensors:
        name = s["name"]
        if s.get("type") == "marker":
            w = placer.marker_weights.get(name, 0.0)
            if w > 0:
                s["noise"] = scale / float(np.sqrt(w))
            else:
                unused.add(name)
                left.append(name)
        elif s.get("type") == "goniometer" and name.endswith("_task") and s.get("coord") == name[: -len("_task")]:
            task = placer.coordinate_tasks.get(s["coord"])
            if task is None:
                unused.add(name)
                readings[f"{name}.angle"] = float("nan")
            else:
                spec, readings[f"{name}.angle"] = _task_goniometer(s["coord"], task, owner, scale)
                s["noise"] = spec["noise"]
    absent = []
    for c, task in placer.coordinate_tasks.items():
        name = f"{c}_task"
        if name in have:
            continue
        if c not in owner:
            absent.append(c)
            continue
        spec, readings[f"{name}.angle"] = _task_goniometer(c, task, owner, scale)
        sensors.append(spec)
    raw["sensors"] = sensors
    notes = []
    if left:
        notes.append(f"{placer.source}: {len(left)} marker(s) without a marker-placer task of weight > 0 are not "
                     f"used in the static trial: {', '.join(left)}")
    if absent:
        notes.append(f"{placer.source}: marker-placer coordinate task(s) for coordinates the model does not "
                     f"estimate (locked or absent): {', '.join(absent)}")
    new = replace(build_model(parse_spec(raw, source=model.source)), marker_set=model.marker_set)
    return new, readings, unused, notes


def _task_goniometer(coord: str, task: CoordinateTask, owner: dict[str, tuple[str, float]], scale: float
                     ) -> tuple[dict, float]:
    """The ``<coord>_task`` goniometer of a coordinate task (its spec table, noise ``scale / √w``) and the value
    it reads at every frame (the coordinate's default, or the task's manual value)."""
    seg, default = owner[coord]
    spec = {"name": f"{coord}_task", "type": "goniometer", "joint": seg, "coord": coord,
            "noise": scale / float(np.sqrt(task.weight))}
    return spec, default if task.value_type == "default_value" else task.value


def _coordinate_owners(raw: dict) -> dict[str, tuple[str, float]]:
    """Coordinate name -> (its segment, its default value) of a model spec."""
    owner = {}
    for seg in raw["segments"]:
        for i, c in enumerate(seg.get("coords", []) or []):
            init = seg.get("initial", 0.0)
            owner[c] = (seg["name"], float(init[i] if isinstance(init, list) else init))
    return owner


def task_readings(time: np.ndarray, readings: dict[str, float], source: str = "--ik-setup coordinate tasks"
                  ) -> Recording:
    """The coordinate tasks' pseudo-readings at every time of the trial."""
    cols = list(readings)
    values = np.tile(np.array([readings[c] for c in cols], dtype=float), (len(time), 1))
    return Recording(np.asarray(time, dtype=float), cols, values, source)
