"""The TOML body-model spec (FORMATS.md): parse, validate, build a :class:`Body`.

Every rejection is a :class:`SpecError` whose message is one line naming the file and the field, e.g.
``arm.toml: segments[3] ('forearm').parent: unknown parent 'uperarm'``. Sensor tables are validated by
``kinefuse.sensors`` (which knows the sensor types); this module keeps them as raw tables.
"""

from __future__ import annotations

import math
import re
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from .body import Body, Segment
from . import functions as fn
from .joints import DEFAULT_COORDS, JOINT_TYPES, Drive, Joint

BUILTIN_MODELS = ("arm7", "fullbody")

_SEGMENT_KEYS = {
    "name", "parent", "joint", "offset", "offset_std", "frame", "initial", "initial_std",
    "sequence", "axis", "coords", "jerk_std", "range", "drives", "scale_std",
}
_MODEL_KEYS = {"name", "gravity", "magnetic_field", "description"}
_TOP_KEYS = {"model", "segments", "sensors", "estimation"}


class SpecError(ValueError):
    """A model spec, recording or option that cannot be used; the message names the file and field."""


@dataclass(frozen=True, eq=False)
class ModelSpec:
    """A parsed spec: the body, and the sensor and estimation tables still raw (validated later)."""

    body: Body
    sensors: tuple[dict[str, Any], ...]
    estimation: dict[str, Any]
    raw: dict[str, Any] = field(repr=False)
    source: str = "<spec>"


def read_toml(path: str | Path, what: str = "file") -> dict[str, Any]:
    """Read a TOML file; a syntax error becomes a one-line :class:`SpecError` with the line number."""
    path = Path(path)
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise SpecError(f"{path}: no such {what}") from None
    except tomllib.TOMLDecodeError as e:
        raise SpecError(f"{path}: invalid TOML: {e}") from None
    except (IsADirectoryError, PermissionError, UnicodeDecodeError) as e:
        raise SpecError(f"{path}: cannot read: {e}") from None


def builtin_path(name: str) -> Path:
    return Path(str(resources.files("kinefuse.model") / "builtin" / f"{name}.toml"))


def load_spec(source: str | Path) -> ModelSpec:
    """Load a spec from a TOML file or a built-in name (``arm7``, ``fullbody``); ``.osim`` models are read one
    layer up, by :func:`kinefuse.api.load_model`."""
    if isinstance(source, str) and source in BUILTIN_MODELS:
        path = builtin_path(source)
        return parse_spec(read_toml(path, "model"), source=f"{source} (built-in)")
    path = Path(source)
    if path.suffix.lower() == ".osim":  # the model layer does not read foreign files; the API does
        raise SpecError(f"{path}: an OpenSim model: load it with kinefuse.load_model (or kinefuse estimate), which "
                        "converts it (kinefuse.io.osim_model)")
    if not path.exists() and not path.suffix:
        raise SpecError(
            f"{source}: no such model file, and not a built-in model ({', '.join(BUILTIN_MODELS)})"
        )
    return parse_spec(read_toml(path, "model file"), source=str(path))


_PLAIN_KEY = re.compile(r"[A-Za-z0-9_\-]+")
_FIELD_PATH = re.compile(r"[A-Za-z0-9_\-]+(\[\d+\])*(\.[A-Za-z0-9_\-]+(\[\d+\])*)*")


def key_text(key: Any) -> str:
    """A key the user wrote, as it appears in a message: verbatim when it is a plain identifier, else its
    ``repr`` (so a quoted TOML key with a newline, a dot or a space stays on one line and unambiguous)."""
    return key if isinstance(key, str) and _PLAIN_KEY.fullmatch(key) else repr(key)


def _one_line(text: str) -> str:
    """Escape what would break a one-line message (newlines, other control characters)."""
    if text.isprintable():
        return text
    return "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)


class _Where:
    """Builds the one-line location prefix of an error."""

    def __init__(self, source: str, path: str):
        self.source, self.path = source, path

    def err(self, key: str | None, msg: str, *, raw: bool = False) -> SpecError:
        """A :class:`SpecError` ``"<source>: <path>.<key>: <msg>"``, always one line.

        ``key`` is a field path built by the code (``"offset"``, ``"coords[0]"``), rendered verbatim when it is
        one; pass ``raw=True`` for a key taken from the user's file (an unknown field), which is rendered with
        :func:`key_text`. Anything else that is not a plain path is rendered with ``repr``.
        """
        if key is not None:
            if raw:
                key = key_text(key)
            elif not (isinstance(key, str) and _FIELD_PATH.fullmatch(key)):
                key = repr(key)
        loc = self.path if key is None else (f"{self.path}.{key}" if self.path else key)
        return SpecError(f"{_one_line(str(self.source))}: {_one_line(loc)}: {_one_line(msg)}")


def check_name(w: _Where, key: str, value: Any) -> str:
    if not isinstance(value, str) or not value:
        raise w.err(key, f"must be a non-empty string, got {value!r}")
    if "." in value:
        raise w.err(key, f"{value!r} must not contain dots (dots separate names in column headers)")
    if not re.fullmatch(r"[A-Za-z0-9_\-]+", value):
        raise w.err(key, f"{value!r} may contain only letters, digits, '_' and '-'")
    return value


def vector(w: _Where, table: dict, key: str, n: int, default=None, nonneg: bool = False,
           scalar_ok: bool = False) -> np.ndarray:
    """A length-``n`` vector of finite numbers (a scalar is broadcast when ``scalar_ok``)."""
    if key not in table:
        if default is None:
            raise w.err(key, "is required")
        return np.broadcast_to(np.asarray(default, dtype=float), (n,)).copy()
    value = table[key]
    if scalar_ok and isinstance(value, (int, float)) and not isinstance(value, bool):
        value = [value] * n
    if not isinstance(value, list) or not all(
        isinstance(x, (int, float)) and not isinstance(x, bool) for x in value
    ):
        kind = "a number or a list" if scalar_ok else "a list"
        raise w.err(key, f"must be {kind} of {n} numbers, got {value!r}")
    if len(value) != n:
        raise w.err(key, f"must have {n} values, got {len(value)}")
    arr = np.asarray(value, dtype=float)
    if not np.all(np.isfinite(arr)):
        raise w.err(key, f"must be finite, got {value!r}")
    if nonneg and np.any(arr < 0):
        raise w.err(key, f"must be >= 0, got {value!r}")
    return arr


def number(w: _Where, table: dict, key: str, default=None, positive: bool = False,
           nonneg: bool = False) -> float | None:
    if key not in table:
        if default is None and not (positive or nonneg):
            raise w.err(key, "is required")
        return default
    value = table[key]
    if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
        raise w.err(key, f"must be a finite number, got {value!r}")
    if positive and value <= 0:
        raise w.err(key, f"must be > 0, got {value!r}")
    if nonneg and value < 0:
        raise w.err(key, f"must be >= 0, got {value!r}")
    return float(value)


def _joint(w: _Where, t: dict) -> Joint:
    jtype = t.get("joint")
    if jtype not in JOINT_TYPES:
        raise w.err("joint", f"unknown joint type {jtype!r} (one of {', '.join(JOINT_TYPES)})")
    sequence, axis = "", (0.0, 1.0, 0.0)
    if jtype == "custom":
        return _custom_joint(w, t)
    if "drives" in t:
        raise w.err("drives", f"only custom joints have drives (this is a {jtype} joint)")
    if jtype == "euler":
        sequence = t.get("sequence")
        if not isinstance(sequence, str) or not re.fullmatch(r"[xyz]{1,3}", sequence):
            raise w.err("sequence", f"euler joints need 1 to 3 axes of 'xyz', got {sequence!r}")
        default = tuple(sequence)
    else:
        if "sequence" in t:
            raise w.err("sequence", f"only euler joints have a sequence (this is a {jtype} joint)")
        default = DEFAULT_COORDS[jtype]
    if jtype == "hinge":
        a = vector(w, t, "axis", 3, default=[0.0, 1.0, 0.0])
        scale = float(np.max(np.abs(a)))
        if scale == 0.0:
            raise w.err("axis", "must be a nonzero vector")
        a = a / scale  # largest component +-1: the norm neither overflows (1e200) nor underflows (1e-200)
        axis = tuple(float(x) for x in a / np.linalg.norm(a))
    elif "axis" in t:
        raise w.err("axis", f"only hinge joints have an axis (this is a {jtype} joint)")
    if "coords" in t:
        coords = t["coords"]
        if not isinstance(coords, list) or len(coords) != len(default):
            raise w.err("coords", f"must list {len(default)} coordinate names for a {jtype} joint, got {coords!r}")
        for i, c in enumerate(coords):
            check_name(w, f"coords[{i}]", c)
        coords = tuple(coords)
    else:
        coords = default
    if len(set(coords)) != len(coords):
        raise w.err("coords", f"coordinate names repeat {list(coords)}; give distinct names with coords = [...]")
    return Joint(jtype, coords, sequence, axis)


_FUNCTION_KEYS = {"constant": {"value"}, "linear": {"slope", "intercept"}, "spline": {"x", "y"},
                  "piecewise_linear": {"x", "y"}, "polynomial": {"coefficients"}, "multiplier": {"scale", "function"},
                  "composite": {"outer", "inner"}}


def _function(w: _Where, key: str, t: Any) -> fn.Function:
    """A drive's function table: ``{kind = "linear", slope = 1.0}`` etc. (see :mod:`.functions`)."""
    if not isinstance(t, dict):
        raise w.err(key, f"must be a table with a kind, got {t!r}")
    kind = t.get("kind")
    if kind not in _FUNCTION_KEYS:
        raise w.err(f"{key}.kind", f"unknown function kind {kind!r} (one of {', '.join(_FUNCTION_KEYS)})")
    extra = sorted(set(t) - _FUNCTION_KEYS[kind] - {"kind"})
    if extra:
        raise w.err(f"{key}.{extra[0]}", f"unknown field for a {kind} function", raw=False)
    sub = _Where(w.source, f"{w.path}.{key}" if w.path else key)
    if kind == "constant":
        return fn.Constant(number(sub, t, "value"))
    if kind == "linear":
        return fn.Linear(number(sub, t, "slope", default=1.0), number(sub, t, "intercept", default=0.0))
    if kind == "polynomial":
        c = t.get("coefficients")
        if not isinstance(c, list) or not c or not all(_real(x) for x in c):
            raise sub.err("coefficients", f"must be a non-empty list of numbers, got {c!r}")
        return fn.Polynomial(tuple(float(x) for x in c))
    if kind == "multiplier":
        return fn.Multiplier(number(sub, t, "scale"), _function(sub, "function", t.get("function")))
    if kind == "composite":
        return fn.Composite(_function(sub, "outer", t.get("outer")), _function(sub, "inner", t.get("inner")))
    xs, ys = t.get("x"), t.get("y")
    ok = (isinstance(xs, list) and isinstance(ys, list) and len(xs) == len(ys) >= 2
          and all(_real(v) for v in xs + ys))
    if not ok:
        raise sub.err("x", f"x and y must be lists of the same length (at least 2) of numbers, got {xs!r}, {ys!r}")
    if not all(b > a for a, b in zip(xs, xs[1:])):
        raise sub.err("x", "must increase strictly")
    xs_t, ys_t = tuple(float(v) for v in xs), tuple(float(v) for v in ys)
    return fn.Spline(xs_t, ys_t) if kind == "spline" else fn.PiecewiseLinear(xs_t, ys_t)


def _custom_joint(w: _Where, t: dict) -> Joint:
    """``joint = "custom"``: ``coords`` and ``drives`` (OpenSim's CustomJoint; see :class:`.joints.Joint`).

    A drive without ``coord`` is a constant turn or shift (its function must be ``kind = "constant"``)."""
    for key in ("sequence", "axis"):
        if key in t:
            raise w.err(key, f"a custom joint has drives, not {'a sequence' if key == 'sequence' else 'an axis'}")
    coords = t.get("coords")
    if not isinstance(coords, list) or not coords:
        raise w.err("coords", f"a custom joint must name its coordinates, got {coords!r}")
    for i, c in enumerate(coords):
        check_name(w, f"coords[{i}]", c)
    if len(set(coords)) != len(coords):
        raise w.err("coords", f"coordinate names repeat {list(coords)}")
    drives_raw = t.get("drives")
    if not isinstance(drives_raw, list) or not drives_raw:
        raise w.err("drives", "a custom joint needs a list of drives (tables with kind, axis, coord)")
    drives, used = [], set()
    for i, d in enumerate(drives_raw):
        key = f"drives[{i}]"
        if not isinstance(d, dict):
            raise w.err(key, f"must be a table, got {d!r}")
        extra = sorted(set(d) - {"kind", "axis", "coord", "function"})
        if extra:
            raise w.err(f"{key}.{extra[0]}", "unknown field (a drive has kind, axis, coord, function)")
        kind = d.get("kind")
        if kind not in ("rotation", "translation"):
            raise w.err(f"{key}.kind", f"must be rotation or translation, got {kind!r}")
        sub = _Where(w.source, f"{w.path}.{key}" if w.path else key)
        a = vector(sub, d, "axis", 3)
        scale = float(np.max(np.abs(a)))
        if scale == 0.0:
            raise sub.err("axis", "must be a nonzero vector")
        a = a / scale
        a = a / np.linalg.norm(a)
        f = _function(sub, "function", d["function"]) if "function" in d else fn.Linear()
        if "coord" not in d:  # a fixed turn or shift: only a constant function has a value without a coordinate
            if f.kind != "constant":
                raise sub.err("coord", "is required unless the function is a constant (kind = \"constant\")")
            drives.append(Drive(kind, tuple(float(x) for x in a), -1, f))
            continue
        c = d.get("coord")
        if c not in coords:
            raise sub.err("coord", f"must be one of the joint's coords {list(coords)}, got {c!r}")
        used.add(c)
        drives.append(Drive(kind, tuple(float(x) for x in a), coords.index(c), f))
    if sum(d.kind == "rotation" for d in drives) > 3:
        raise w.err("drives", "a custom joint has at most 3 rotation drives")
    unused = [c for c in coords if c not in used]
    if unused:
        raise w.err("coords", f"coordinate(s) {', '.join(unused)} drive nothing")
    return Joint("custom", tuple(coords), drives=tuple(drives))


def _real(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _range(w: _Where, t: dict, n: int) -> np.ndarray:
    """``range``: one ``[low, high]`` pair of finite numbers with ``low < high`` per coordinate."""
    r = t["range"]
    ok = isinstance(r, list) and len(r) == n and all(
        isinstance(p, list) and len(p) == 2 and _real(p[0]) and _real(p[1]) and p[0] < p[1] for p in r)
    if not ok:
        raise w.err("range", f"must list {n} [low, high] pairs of finite numbers with low < high, got {r!r}")
    return np.asarray(r, dtype=float)


def parse_spec(data: dict[str, Any], source: str = "<spec>") -> ModelSpec:
    """Validate a spec already read from TOML and build the body."""
    top = _Where(source, "")
    for key in data:
        if key not in _TOP_KEYS:
            raise top.err(key, f"unknown table (expected {', '.join(sorted(_TOP_KEYS))})", raw=True)
    model = data.get("model", {})
    if not isinstance(model, dict):
        raise top.err("model", "must be a table")
    wm = _Where(source, "model")
    for key in model:
        if key not in _MODEL_KEYS:
            raise wm.err(key, f"unknown field (expected {', '.join(sorted(_MODEL_KEYS))})", raw=True)
    default_name = re.sub(r"[^A-Za-z0-9_\-]", "_", Path(source).stem).strip("_") or "model"
    name = check_name(wm, "name", model.get("name", default_name))
    gravity = vector(wm, model, "gravity", 3, default=[0.0, 0.0, -9.81])
    mag = vector(wm, model, "magnetic_field", 3) if "magnetic_field" in model else None

    tables = data.get("segments")
    if not isinstance(tables, list) or not tables:
        raise top.err("segments", "at least one [[segments]] table is required")
    segments: list[Segment] = []
    index: dict[str, int] = {}
    # only string names can be parents; anything else is rejected below by check_name / the parent check
    all_names = {t["name"] for t in tables if isinstance(t, dict) and isinstance(t.get("name"), str)}
    for i, t in enumerate(tables):
        label = f"segments[{i}]"
        if isinstance(t, dict) and isinstance(t.get("name"), str):
            label += f" ({t['name']!r})"
        w = _Where(source, label)
        if not isinstance(t, dict):
            raise w.err(None, "must be a table")
        for key in t:
            if key not in _SEGMENT_KEYS:
                raise w.err(key, f"unknown field (expected one of {', '.join(sorted(_SEGMENT_KEYS))})", raw=True)
        sname = check_name(w, "name", t.get("name"))
        if sname == "world":
            raise w.err("name", "'world' is reserved for the parent of a root segment")
        if sname in index:
            raise w.err("name", f"duplicate segment name {sname!r}")
        parent = t.get("parent", "world")
        if not isinstance(parent, str):
            raise w.err("parent", f"must be the name of an earlier segment or 'world', got {parent!r}")
        if parent == "world":
            pidx = -1
        elif parent in index:
            pidx = index[parent]
        elif parent == sname:
            raise w.err("parent", f"segment {sname!r} cannot be its own parent")
        elif parent in all_names:
            raise w.err("parent", f"parent {parent!r} is listed after its child; list parents first")
        else:
            raise w.err("parent", f"unknown parent {parent!r}")
        joint = _joint(w, t)
        n = joint.ncoords
        rng = _range(w, t, n) if "range" in t else None
        segments.append(
            Segment(
                name=sname,
                parent=pidx,
                joint=joint,
                offset=vector(w, t, "offset", 3, default=[0.0, 0.0, 0.0]),
                offset_std=vector(w, t, "offset_std", 3, default=0.0, nonneg=True, scalar_ok=True),
                frame=vector(w, t, "frame", 3, default=[0.0, 0.0, 0.0]),
                initial=vector(w, t, "initial", n, default=0.0, scalar_ok=n == 1),
                initial_std=vector(w, t, "initial_std", n, default=1.0, nonneg=True, scalar_ok=True),
                jerk_std=number(w, t, "jerk_std", positive=True),
                range=rng,
                scale_std=number(w, t, "scale_std", default=0.0, nonneg=True),
            )
        )
        index[sname] = i
    body = Body(name, tuple(segments), gravity, mag)

    sensors = data.get("sensors", [])
    if not isinstance(sensors, list) or not all(isinstance(s, dict) for s in sensors):
        raise top.err("sensors", "must be a list of [[sensors]] tables")
    estimation = data.get("estimation", {})
    if not isinstance(estimation, dict):
        raise top.err("estimation", "must be a table")
    return ModelSpec(body, tuple(sensors), estimation, data, source)
