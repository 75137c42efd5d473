"""An OpenSim model (read by :func:`kinefuse.io.osim.read_osim`) as a kinefuse :class:`~kinefuse.sensors.Model`.

:func:`osim_spec` writes the model spec dict (FORMATS.md) and :func:`model_from_osim` builds it through the same
path as a TOML model (``parse_spec`` and the sensor tables), so every check of a spec applies. ``load_model`` and
``load_spec`` accept ``.osim`` files through it (default priors).

The mapping:

* **Segments.** One segment per OpenSim body that has a marker on it or on a body below it, named as the body
  (bodies without markers anywhere below them are dropped: nothing observes them; the model's
  ``[model] description`` lists them). Sensors added with the model (``sensors``: e.g. the IMUs of a
  ``--config`` file's ``[[sensors]]``) count as markers here. A model without any marker or added sensor keeps
  every body (its bodies are what there is to estimate).
* **Frames.** A segment's frame is its OpenSim joint's child-side frame M (``child_offset`` = X_BM, rotation
  ``R_BM`` and origin ``p_BM`` in the body B), so its origin is the joint centre as kinefuse's segments want. A
  point ``x_B`` of the body has segment coordinates ``R_BMᵀ (x_B − p_BM)``; markers are re-expressed so, and so
  is the parent-side joint frame F of each child joint: with ``X_PF`` the joint's parent offset in its parent
  body P, ``A = X_PMᵀ⁻¹ X_PF`` = ``(R_PMᵀ R_PF, R_PMᵀ (p_PF − p_PM))`` (for ground, ``A = X_PF``: kinefuse's
  world is OpenSim's ground) gives ``offset`` (the position of A) and ``frame`` (the rotation vector of its
  rotation). kinefuse's ``R_k = R_l F_k J(θ)``, ``p_k = p_l + R_l o_k + R_l F_k t(θ)`` is then exactly OpenSim's
  ``X_GM = X_GP X_PF X_FM(q)``, with ``J`` and ``t`` the rotation and translation of ``X_FM``.
* **Joints.** Every joint becomes ``joint = "custom"``, its drives the joint's transform axes (rotations in
  order, then translations; a Pin, Ball, Free, ... joint is already six transform axes in the reader's form).
  Zero constants are left out; other constants become drives without a coordinate. Coordinates keep their
  OpenSim names (``<segment>.<coordinate>`` in kinefuse). A locked coordinate (locked in the file, or named in
  ``locked``: e.g. a ``--config`` file's ``[model] locked``) is held at its default value: the axes it drives
  become constant drives and it is not a kinefuse coordinate. A coupled (dependent) coordinate
  ``q_dep = s f(q_ind)`` is replaced, in each axis it drives through ``g``, by its independent coordinate with
  the function ``Composite(g, Multiplier(s, f))``; this needs the independent coordinate to belong to the same
  joint (else :class:`SpecError` naming the coupler and both joints, unless the dependent joint's body is
  dropped). A joint left without coordinates is a ``fixed`` joint (its constant turn and shift folded into
  ``frame`` and ``offset``).
* **Priors.** The root joints (parent ground) keep ``offset_std = 0`` (where the model stands in the world is
  a coordinate, not a segment size); every other joint gets ``offset_std`` (segment sizes are estimated).
  ``initial`` = the coordinates' default values, ``initial_std`` 0.5 rad (0.1 m for translational coordinates)
  unless given, ``range`` = OpenSim's range (the simulator samples within it).
* **Markers** become marker sensors named ``label_to_name(marker name)`` (``R.ASIS`` -> ``R_ASIS``), with
  ``position_std = marker_std`` and ``noise = marker_noise``. OpenSim's ``fixed`` flag is not used. Markers on
  ground are dropped (listed in the description).
* **Gravity** is the model's (OpenSim's ground is Y-up: ``[0, -9.81, 0]``).

The reader's one-line :class:`SpecError` (unsupported joints, functions, constraints) passes through.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Sequence
from dataclasses import replace

import numpy as np

from ..model import functions as fn
from ..model import rotations as rot
from ..model.spec import SpecError, parse_spec
from ..sensors.registry import Model, build_model, with_sensors
from .markers import label_to_name
from .osim import OsimCoupler, OsimJoint, OsimModel

__all__ = ["body_in_segment", "function_table", "kept_bodies", "lock_coordinates", "model_from_osim",
           "osim_spec"]

_IDENTITY = fn.Linear(1.0, 0.0)


def kept_bodies(osim: OsimModel, keep: Iterable[str] = ()) -> tuple[str, ...]:
    """The bodies that become segments: those with a marker, or a body of ``keep``, on them or below them
    (all, if there is neither)."""
    bodies = [b for b in osim.bodies if b != "ground"]
    marked = {m.body for m in osim.markers if m.body != "ground"} | (set(keep) - {"ground"})
    if not marked:
        return tuple(bodies)
    parent = {j.child: j.parent for j in osim.joints}
    keep: set[str] = set()
    for b in marked:
        while b != "ground" and b not in keep:
            keep.add(b)
            b = parent[b]
    return tuple(b for b in bodies if b in keep)


def body_in_segment(osim: OsimModel, body: str) -> tuple[np.ndarray, np.ndarray]:
    """The body frame B in its segment's frame M: ``(R_MB, p)``, a point ``x_B`` is at ``R_MB x_B + p``."""
    off = _joint_of(osim)[body].child_offset
    R = off.rotation.T
    return R, -R @ off.position


def function_table(f: fn.Function) -> dict:
    """A :mod:`kinefuse.model.functions` function as a spec table (``{kind = ..., ...}``)."""
    if isinstance(f, fn.Constant):
        return {"kind": "constant", "value": float(f.value)}
    if isinstance(f, fn.Linear):
        return {"kind": "linear", "slope": float(f.slope), "intercept": float(f.intercept)}
    if isinstance(f, fn.Polynomial):
        return {"kind": "polynomial", "coefficients": [float(c) for c in f.coefficients]}
    if isinstance(f, (fn.Spline, fn.PiecewiseLinear)):
        return {"kind": f.kind, "x": [float(v) for v in f.x], "y": [float(v) for v in f.y]}
    if isinstance(f, fn.Multiplier):
        return {"kind": "multiplier", "scale": float(f.scale), "function": function_table(f.function)}
    if isinstance(f, fn.Composite):
        return {"kind": "composite", "outer": function_table(f.outer), "inner": function_table(f.inner)}
    raise TypeError(f"no spec table for a {type(f).__name__} function")


def _joint_of(osim: OsimModel) -> dict[str, OsimJoint]:
    return {j.child: j for j in osim.joints}


def _compose(outer: fn.Function, inner: fn.Function) -> fn.Function:
    if inner == _IDENTITY:
        return outer
    if outer == _IDENTITY:
        return inner
    return fn.Composite(outer, inner)


class _Coordinates:
    """Each OpenSim coordinate as ``(free coordinate or None, h)``: its value is ``h(q_free)`` (``h(0)``, a
    constant, for ``None``); ``via`` the first coupler on the way (for the error message)."""

    def __init__(self, osim: OsimModel) -> None:
        self.osim = osim
        self.couplers: dict[str, OsimCoupler] = {c.dependent: c for c in osim.constraints if c.enforced}

    def resolve(self, name: str) -> tuple[str | None, fn.Function, OsimCoupler | None]:
        cp = self.couplers.get(name)
        if cp is not None:  # the coupler sets it, locked or not (as coordinate_values does)
            ind, h, _ = self.resolve(cp.independent[0])
            g = cp.function.to_function()
            if cp.scale_factor != 1.0:
                g = fn.Multiplier(cp.scale_factor, g)
            if ind is None:
                return None, fn.Constant(float(g(h(0.0)))), cp
            return ind, _compose(g, h), cp
        c = self.osim.coordinate(name)
        if c.locked:
            return None, fn.Constant(c.default_value), None
        return name, _IDENTITY, None


def lock_coordinates(osim: OsimModel, names: Sequence[str], where: str = "locked") -> OsimModel:
    """``osim`` with the coordinates ``names`` locked (held at their default value, as OpenSim's ``<locked>``):
    e.g. the pelvis translations of a model observed by orientation sensors only, which nothing determines.
    An unknown name is a one-line :class:`SpecError` naming ``where``."""
    if isinstance(names, str) or not all(isinstance(n, str) for n in names):
        raise SpecError(f"{where}: must be a list of coordinate names, got {names!r}")
    known = set(osim.coordinate_names)
    for n in names:
        if n not in known:
            raise SpecError(f"{where}: {n!r} is not a coordinate of {osim.source} (coordinates: "
                            f"{', '.join(osim.coordinate_names)})")
    lock = set(names)
    return replace(osim, coordinates=tuple(replace(c, locked=True) if c.name in lock else c
                                           for c in osim.coordinates))


def _fmt(v: Iterable[float]) -> list[float]:
    return [float(x) for x in v]


def osim_spec(osim: OsimModel, *, marker_std: float = 0.02, offset_std: float = 0.02, marker_noise: float = 0.01,
              initial_std: float | tuple[float, float] | None = None, keep: Iterable[str] = ()) -> dict:
    """The kinefuse model spec dict of ``osim`` (see the module docstring for the mapping).

    ``initial_std``: the prior std of every coordinate at the first frame (one number), or ``(rotational,
    translational)``; default ``(0.5, 0.1)`` (rad, m). ``keep``: bodies kept as if they had a marker (those that
    sensors added later sit on). Raises :class:`SpecError` (one line, naming the file) for a coupler this
    mapping cannot express.
    """
    if initial_std is None:
        std_rot, std_tr = 0.5, 0.1
    elif isinstance(initial_std, (int, float)):
        std_rot = std_tr = float(initial_std)
    else:
        std_rot, std_tr = (float(v) for v in initial_std)
    keep = tuple(keep)
    kept = set(kept_bodies(osim, keep))
    joint_of = _joint_of(osim)
    coords = _Coordinates(osim)
    notes: list[str] = []
    dropped = [b for b in osim.bodies if b != "ground" and b not in kept]
    if dropped:
        notes.append(f"bodies without markers{' or sensors' if keep else ''} dropped: {', '.join(dropped)}")
    if not osim.markers and not keep:
        notes.append("no markers: every body kept")
    segments = []
    for j in osim.joints:  # parents first
        if j.child not in kept:
            continue
        locked = [c for c in j.coordinates if osim.coordinate(c).locked and c not in coords.couplers]
        if locked:
            notes.append(f"locked coordinate(s) held at their default: {', '.join(locked)}")
        coupled = [f"{c} (coupler {coords.couplers[c].name})" for c in j.coordinates if c in coords.couplers]
        if coupled:
            notes.append(f"coupled coordinate(s) replaced by their independent coordinate: {', '.join(coupled)}")
        segments.append(_segment(osim, j, coords, joint_of, offset_std, std_rot, std_tr, notes))
    sensors = []
    for m in osim.markers:
        if m.body == "ground":
            notes.append(f"marker {m.name} on ground dropped")
            continue
        off = joint_of[m.body].child_offset
        pos = off.rotation.T @ (m.location - off.position)
        sensors.append({"name": label_to_name(m.name), "type": "marker", "segment": m.body, "position": _fmt(pos),
                        "position_std": float(marker_std), "noise": float(marker_noise)})
    name = re.sub(r"[^A-Za-z0-9_\-]", "_", osim.name).strip("_") or "model"
    desc = f"OpenSim model {osim.name!r} ({osim.source})" + (f"; {'; '.join(notes)}" if notes else "")
    return {"model": {"name": name, "gravity": _fmt(osim.gravity), "description": desc},
            "segments": segments, "sensors": sensors}


def _segment(osim: OsimModel, j: OsimJoint, coords: _Coordinates, joint_of: dict[str, OsimJoint],
             offset_std: float, std_rot: float, std_tr: float, notes: list[str]) -> dict:
    R_pf, p_pf = j.parent_offset.rotation, j.parent_offset.position
    if j.parent == "ground":
        R_a, p_a = R_pf, np.array(p_pf)
    else:
        pm = joint_of[j.parent].child_offset
        R_a, p_a = pm.rotation.T @ R_pf, pm.rotation.T @ (p_pf - pm.position)
    drives: list[dict] = []
    used: list[str] = []
    fixed_R, fixed_t = np.eye(3), np.zeros(3)  # the joint's transform when every drive is a constant
    for ax in j.axes:
        kind = "rotation" if ax.is_rotation else "translation"
        g = ax.function.to_function()
        coord, f = None, fn.Constant(float(g(0.0)))
        if ax.coordinates and not ax.function.is_constant:
            ind, h, cp = coords.resolve(ax.coordinates[0])
            if ind is None:
                f = fn.Constant(float(g(h(0.0))))
            else:
                other = osim.coordinate(ind).joint
                if other != j.name:
                    assert cp is not None
                    raise SpecError(
                        f"{osim.source}: coupler {cp.name!r}: coordinate {cp.dependent!r} of joint {j.name!r} follows "
                        f"{ind!r} of joint {other!r}; a kinefuse joint moves by its own coordinates only")
                coord, f = ind, _compose(g, h)
        if coord is None:
            value = float(f.value)
            if value == 0.0:
                continue
            if kind == "rotation":
                fixed_R = fixed_R @ rot.exp(value * np.asarray(ax.axis))
            else:
                fixed_t = fixed_t + value * np.asarray(ax.axis)
        elif coord not in used:
            used.append(coord)
        d = {"kind": kind, "axis": _fmt(ax.axis), "function": function_table(f)}
        if coord is not None:
            d["coord"] = coord
        drives.append(d)
    names = [c for c in j.coordinates if c in used]  # (a drive's coordinate is always the joint's own)
    moving_nothing = [c for c in j.coordinates if c not in used and not osim.coordinate(c).locked
                      and c not in coords.couplers]
    if moving_nothing:
        notes.append(f"coordinate(s) {', '.join(moving_nothing)} of joint {j.name} move nothing: dropped")
    seg: dict = {"name": j.child, "parent": "world" if j.parent == "ground" else j.parent}
    if not names:  # no coordinate left: a fixed joint, its constant turn and shift folded into the frame
        R_a, p_a = R_a @ fixed_R, p_a + R_a @ fixed_t
        seg["joint"] = "fixed"
    else:
        seg.update(joint="custom", coords=names, drives=drives)
    seg.update(offset=_fmt(p_a), offset_std=0.0 if j.parent == "ground" else float(offset_std),
               frame=_fmt(rot.log(R_a)))
    if names:
        cs = [osim.coordinate(c) for c in names]
        seg["initial"] = [c.default_value for c in cs]
        seg["initial_std"] = [std_tr if c.motion_type == "translational" else std_rot for c in cs]
        if all(c.range[0] < c.range[1] for c in cs):
            seg["range"] = [_fmt(c.range) for c in cs]
        else:
            notes.append(f"joint {j.name}: a coordinate range is empty; no ranges given")
    return seg


def model_from_osim(osim: OsimModel, *, marker_std: float = 0.02, offset_std: float = 0.02,
                    marker_noise: float = 0.01, initial_std: float | tuple[float, float] | None = None,
                    sensors: Sequence[dict] = (), where: str = "sensors") -> Model:
    """The kinefuse :class:`Model` of an OpenSim model: :func:`osim_spec` built as a spec dict would be.

    ``sensors``: sensor tables (FORMATS.md ``[[sensors]]``, e.g. the IMUs of a ``--config`` file) added after the
    model's markers; the bodies they sit on are kept (and those above them). Their errors are one line naming
    ``where`` (the config file) and the field. What the mapping dropped (bodies without markers or sensors,
    markers on ground) is listed in ``model.raw["model"]["description"]``.
    """
    sensors = list(sensors)
    keep = []
    bodies = [b for b in osim.bodies if b != "ground"]
    for i, t in enumerate(sensors):
        seg = t.get("segment") if isinstance(t, dict) else None
        if isinstance(seg, str) and seg not in bodies:
            label = f"sensors[{i}]" + (f" ({t['name']!r})" if isinstance(t.get("name"), str) else "")
            raise SpecError(f"{where}: {label}: segment: {seg!r} is not a body of {osim.source} (bodies: "
                            f"{', '.join(bodies)})")
        if isinstance(seg, str):
            keep.append(seg)
    spec = osim_spec(osim, marker_std=marker_std, offset_std=offset_std, marker_noise=marker_noise,
                     initial_std=initial_std, keep=keep)
    model = build_model(parse_spec(spec, source=osim.source))
    return with_sensors(model, sensors, where) if sensors else model
