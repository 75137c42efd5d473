"""Read OpenSim model files (``.osim``) without OpenSim, and evaluate their kinematics with numpy.

:func:`read_osim` parses an OpenSim 4 model (``<BodySet>`` + ``<JointSet>``, joints naming
``PhysicalOffsetFrame``\\ s through ``socket_parent_frame`` / ``socket_child_frame``) or an OpenSim 3.x model
(each joint nested in its child ``<Body>`` with ``<parent_body>``, ``<location_in_parent>``,
``<orientation_in_parent>``, ``<location>``, ``<orientation>``) into a plain, immutable
:class:`OsimModel`. Every joint is expressed in OpenSim's ``CustomJoint`` form: six
:class:`OsimTransformAxis` (three rotations, then three translations), each a function of coordinates.

:func:`body_transforms` and :func:`marker_positions` evaluate that representation with OpenSim's semantics
(checked against OpenSim 4.6 in ``tests/test_osim.py``):

* a frame orientation ``(a, b, c)`` is the body-fixed X-Y-Z sequence ``R = Rx(a) @ Ry(b) @ Rz(c)``;
* child body pose = parent body pose . parent offset . joint transform(q) . inverse(child offset);
* the joint transform's rotation is ``R1 @ R2 @ R3`` where ``Ri`` turns by ``f_i(q)`` about ``axis_i``: each
  rotation is about its axis in the frame already turned by the previous ones (body-fixed sequence);
  the translation is ``sum_i f_i(q) * axis_i`` expressed in the parent-side joint frame (before rotating);
  axes are normalised;
* ``PinJoint`` turns about z; ``UniversalJoint`` about x then the new y; ``GimbalJoint``, ``BallJoint`` and
  the rotation of ``FreeJoint`` are body-fixed X-Y-Z Euler angles of their three rotational coordinates
  (OpenSim models run Simbody with Euler angles, not quaternions); ``FreeJoint`` then translates along the
  parent-side joint frame's x, y, z; ``WeldJoint`` is the identity;
* ``SimmSpline`` (and ``NaturalCubicSpline``, which OpenSim 4.6 reads as a ``SimmSpline``) is the
  Forsythe-Malcolm-Moler cubic spline: its end conditions match the third derivative at each end to the
  third divided difference of the four end points (NOT a natural spline), and it extrapolates linearly
  with the end slope (the functions are evaluated by :mod:`kinefuse.model.functions`, the one implementation);
* a ``CoordinateCouplerConstraint`` sets ``q_dependent = scale_factor * f(q_independent)``.

Every rejection is a :class:`~kinefuse.model.spec.SpecError` whose message is one line starting with the
file path. This module never imports OpenSim.
"""

from __future__ import annotations

import math
import posixpath
import xml.etree.ElementTree as ET
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from kinefuse.model import functions as fn
from kinefuse.model.functions import Function
from kinefuse.model.spec import SpecError

__all__ = [
    "FUNCTION_KINDS",
    "JOINT_TYPES",
    "MOTION_TYPES",
    "OsimCoordinate",
    "OsimCoupler",
    "OsimFunction",
    "OsimJoint",
    "OsimMarker",
    "OsimModel",
    "OsimOffset",
    "OsimTransformAxis",
    "body_transforms",
    "coordinate_values",
    "euler_xyz_matrix",
    "joint_transform",
    "marker_positions",
    "read_osim",
]

FUNCTION_KINDS = ("constant", "linear", "spline", "piecewise_linear", "polynomial", "multiplier")
"""The :attr:`OsimFunction.kind` values."""

JOINT_TYPES = ("CustomJoint", "PinJoint", "UniversalJoint", "GimbalJoint", "BallJoint", "FreeJoint", "WeldJoint")
"""The joint element tags that :func:`read_osim` accepts."""

MOTION_TYPES = ("rotational", "translational", "coupled")
"""The :attr:`OsimCoordinate.motion_type` values."""

_FUNCTION_TAGS = {
    "Constant": "constant",
    "LinearFunction": "linear",
    "SimmSpline": "spline",
    "NaturalCubicSpline": "spline",
    "PiecewiseLinearFunction": "piecewise_linear",
    "PolynomialFunction": "polynomial",
    "MultiplierFunction": "multiplier",
}
_AXIS_NAMES = ("rotation1", "rotation2", "rotation3", "translation1", "translation2", "translation3")
_E = np.eye(3)

Transform = tuple[np.ndarray, np.ndarray]
"""A rigid transform ``(R, p)``: ``R`` (..., 3, 3) and ``p`` (..., 3); maps local coordinates to the outer frame."""


def _frozen_array(values: Iterable[float] | np.ndarray, shape: tuple[int, ...] | None = None) -> np.ndarray:
    a = np.array(values, dtype=np.float64)
    if shape is not None:
        a = a.reshape(shape)
    a.flags.writeable = False
    return a


# ----------------------------------------------------------------------------------------------------------
# functions
# ----------------------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class OsimFunction:
    """An OpenSim function of one variable.

    ``kind`` is one of :data:`FUNCTION_KINDS`; the data it uses:

    * ``constant``: ``coefficients = [value]``;
    * ``linear``: ``coefficients = [slope, intercept]``;
    * ``polynomial``: ``coefficients`` from the highest power down to the constant (OpenSim's order);
    * ``spline`` (``SimmSpline`` / ``NaturalCubicSpline``) and ``piecewise_linear``: knots ``x``, values ``y``;
    * ``multiplier``: ``scale`` times ``inner``.

    ``tag`` is the XML element tag it was read from. :meth:`to_function` gives the same function as a
    :class:`kinefuse.model.functions.Function`, which evaluates it: :meth:`value`, :meth:`d1` and :meth:`d2`
    (vectorised) delegate to it and reproduce OpenSim's evaluation, including its extrapolation outside the knots.
    """

    kind: str
    coefficients: np.ndarray = field(default_factory=lambda: _frozen_array([]))
    x: np.ndarray = field(default_factory=lambda: _frozen_array([]))
    y: np.ndarray = field(default_factory=lambda: _frozen_array([]))
    scale: float = 1.0
    inner: OsimFunction | None = None
    tag: str = ""
    _fn: Function = field(init=False, repr=False)

    def __post_init__(self) -> None:
        if self.kind not in FUNCTION_KINDS:
            raise ValueError(f"unknown function kind {self.kind!r} (expected one of {', '.join(FUNCTION_KINDS)})")
        object.__setattr__(self, "coefficients", _frozen_array(self.coefficients).ravel())
        object.__setattr__(self, "x", _frozen_array(self.x).ravel())
        object.__setattr__(self, "y", _frozen_array(self.y).ravel())
        object.__setattr__(self, "scale", float(self.scale))
        nc = {"constant": 1, "linear": 2}.get(self.kind)
        if nc is not None and len(self.coefficients) != nc:
            raise ValueError(f"a {self.kind} function needs {nc} coefficient(s), got {len(self.coefficients)}")
        if self.kind == "polynomial" and len(self.coefficients) < 1:
            raise ValueError("a polynomial function needs at least one coefficient")
        if self.kind == "multiplier" and self.inner is None:
            raise ValueError("a multiplier function needs an inner function")
        object.__setattr__(self, "_fn", self._build())  # validates spline / piecewise-linear knots

    def _build(self) -> Function:
        kind, c = self.kind, [float(v) for v in self.coefficients]
        if kind == "constant":
            return fn.Constant(c[0])
        if kind == "linear":
            return fn.Linear(c[0], c[1])
        if kind == "polynomial":
            return fn.Polynomial(tuple(c))
        if kind == "multiplier":
            assert self.inner is not None
            return fn.Multiplier(self.scale, self.inner.to_function())
        xs, ys = tuple(float(v) for v in self.x), tuple(float(v) for v in self.y)
        return fn.Spline(xs, ys) if kind == "spline" else fn.PiecewiseLinear(xs, ys)

    def to_function(self) -> Function:
        """The same function as a :class:`kinefuse.model.functions.Function` (which evaluates it)."""
        return self._fn

    @property
    def is_constant(self) -> bool:
        """Whether the value does not depend on the argument."""
        if self.kind == "constant":
            return True
        if self.kind == "multiplier":
            assert self.inner is not None
            return self.scale == 0.0 or self.inner.is_constant
        if self.kind == "polynomial":
            return bool(np.all(self.coefficients[:-1] == 0.0))
        if self.kind == "linear":
            return bool(self.coefficients[0] == 0.0)
        return False

    def value(self, x: float | np.ndarray) -> np.ndarray:
        """f(x), elementwise."""
        return np.asarray(self._fn(x, 0), dtype=np.float64)

    def d1(self, x: float | np.ndarray) -> np.ndarray:
        """df/dx, elementwise."""
        return np.asarray(self._fn(x, 1), dtype=np.float64)

    def d2(self, x: float | np.ndarray) -> np.ndarray:
        """d2f/dx2, elementwise."""
        return np.asarray(self._fn(x, 2), dtype=np.float64)

    def __call__(self, x: float | np.ndarray) -> np.ndarray:
        return self.value(x)


def _linear(slope: float = 1.0, intercept: float = 0.0) -> OsimFunction:
    return OsimFunction("linear", coefficients=[slope, intercept], tag="LinearFunction")


def _constant(value: float = 0.0) -> OsimFunction:
    return OsimFunction("constant", coefficients=[value], tag="Constant")


# ----------------------------------------------------------------------------------------------------------
# the representation
# ----------------------------------------------------------------------------------------------------------


def euler_xyz_matrix(angles: np.ndarray | Iterable[float]) -> np.ndarray:
    """The rotation of a frame with OpenSim orientation ``(a, b, c)``: ``Rx(a) @ Ry(b) @ Rz(c)``; (..., 3, 3)."""
    a = np.asarray(angles, dtype=np.float64)
    R = _axis_rotation(_E[0], a[..., 0])
    R = R @ _axis_rotation(_E[1], a[..., 1])
    return R @ _axis_rotation(_E[2], a[..., 2])


def _matrix_to_euler_xyz(R: np.ndarray) -> np.ndarray:
    b = math.asin(max(-1.0, min(1.0, R[0, 2])))
    if abs(R[0, 2]) < 1.0 - 1e-12:
        a = math.atan2(-R[1, 2], R[2, 2])
        c = math.atan2(-R[0, 1], R[0, 0])
    else:  # gimbal lock: put everything on a
        a = math.atan2(R[2, 1], R[1, 1])
        c = 0.0
    return np.array([a, b, c])


@dataclass(frozen=True, eq=False)
class OsimOffset:
    """A frame fixed in a body: origin ``position`` (3,) in the body, ``orientation`` (3,) = body-fixed X-Y-Z
    Euler angles as OpenSim stores them (rotation ``Rx(a) @ Ry(b) @ Rz(c)``, mapping frame to body)."""

    position: np.ndarray
    orientation: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "position", _frozen_array(self.position, (3,)))
        object.__setattr__(self, "orientation", _frozen_array(self.orientation, (3,)))

    @property
    def rotation(self) -> np.ndarray:
        """The 3x3 rotation matrix of :attr:`orientation`."""
        return euler_xyz_matrix(self.orientation)

    @property
    def is_identity(self) -> bool:
        """Whether the frame coincides with the body frame."""
        return not (np.any(self.position) or np.any(self.orientation))

    @staticmethod
    def identity() -> OsimOffset:
        """The body frame itself."""
        return OsimOffset(np.zeros(3), np.zeros(3))


@dataclass(frozen=True, eq=False)
class OsimTransformAxis:
    """One of a joint's six spatial-transform axes.

    ``name`` is ``rotation1..3`` or ``translation1..3``; ``axis`` (3,) the unit axis in the parent-side joint
    frame (normalised from the file); ``coordinates`` the names of the coordinates ``function`` takes
    (zero or one here); the axis displacement is ``function(q[coordinates[0]])`` (radians or metres).
    """

    name: str
    axis: np.ndarray
    coordinates: tuple[str, ...]
    function: OsimFunction

    def __post_init__(self) -> None:
        object.__setattr__(self, "axis", _frozen_array(self.axis, (3,)))
        object.__setattr__(self, "coordinates", tuple(self.coordinates))

    @property
    def is_rotation(self) -> bool:
        """Whether this is one of the three rotation axes."""
        return self.name.startswith("rotation")


@dataclass(frozen=True, eq=False)
class OsimJoint:
    """A joint, in OpenSim's ``CustomJoint`` form whatever its type.

    ``type`` is the XML tag (one of :data:`JOINT_TYPES`); ``parent`` / ``child`` are body names;
    ``parent_offset`` is the joint frame F fixed in the parent body, ``child_offset`` the joint frame M fixed
    in the child body; ``coordinates`` are the joint's coordinate names in file order; ``axes`` are the six
    transform axes (rotation1..3, translation1..3) giving the transform X_FM(q).
    """

    name: str
    type: str
    parent: str
    child: str
    parent_offset: OsimOffset
    child_offset: OsimOffset
    coordinates: tuple[str, ...]
    axes: tuple[OsimTransformAxis, ...]

    def __post_init__(self) -> None:
        object.__setattr__(self, "coordinates", tuple(self.coordinates))
        object.__setattr__(self, "axes", tuple(self.axes))
        if len(self.axes) != 6:
            raise ValueError(f"joint {self.name!r}: expected 6 transform axes, got {len(self.axes)}")

    @property
    def rotations(self) -> tuple[OsimTransformAxis, ...]:
        """The three rotation axes, in the order they are applied."""
        return self.axes[:3]

    @property
    def translations(self) -> tuple[OsimTransformAxis, ...]:
        """The three translation axes."""
        return self.axes[3:]


@dataclass(frozen=True, eq=False)
class OsimCoordinate:
    """A generalized coordinate: radians for rotational ones, metres for translational ones.

    ``motion_type`` is one of :data:`MOTION_TYPES`, computed as OpenSim does (``coupled`` when the coordinate
    drives no axis through a unit-slope linear function).
    """

    name: str
    joint: str
    default_value: float
    range: np.ndarray
    locked: bool
    clamped: bool
    motion_type: str

    def __post_init__(self) -> None:
        object.__setattr__(self, "default_value", float(self.default_value))
        object.__setattr__(self, "range", _frozen_array(self.range, (2,)))


@dataclass(frozen=True, eq=False)
class OsimMarker:
    """A marker: ``location`` (3,) in the frame of ``body`` (offset frames already resolved)."""

    name: str
    body: str
    location: np.ndarray
    fixed: bool

    def __post_init__(self) -> None:
        object.__setattr__(self, "location", _frozen_array(self.location, (3,)))


@dataclass(frozen=True, eq=False)
class OsimCoupler:
    """A ``CoordinateCouplerConstraint``: ``dependent = scale_factor * function(independent[0])``.

    ``enforced`` is false for a disabled constraint (``<isEnforced>false`` / ``<isDisabled>true``), which
    :func:`coordinate_values` then ignores.
    """

    name: str
    dependent: str
    independent: tuple[str, ...]
    function: OsimFunction
    scale_factor: float = 1.0
    enforced: bool = True

    def __post_init__(self) -> None:
        object.__setattr__(self, "independent", tuple(self.independent))
        object.__setattr__(self, "scale_factor", float(self.scale_factor))

    def value(self, x: float | np.ndarray) -> np.ndarray:
        """The dependent coordinate's value for independent value(s) ``x``."""
        return self.scale_factor * self.function.value(x)


@dataclass(frozen=True, eq=False)
class OsimModel:
    """An OpenSim model's kinematic content.

    ``bodies`` starts with ``"ground"`` then lists the bodies in file order; ``joints`` are in
    parent-before-child order; ``coordinates`` follow the file's joint order (OpenSim's coordinate-set order);
    ``constraints`` are the coordinate couplers; ``source`` the file read; ``version`` its
    ``OpenSimDocument Version``.
    """

    name: str
    gravity: np.ndarray
    bodies: tuple[str, ...]
    joints: tuple[OsimJoint, ...]
    coordinates: tuple[OsimCoordinate, ...]
    markers: tuple[OsimMarker, ...]
    constraints: tuple[OsimCoupler, ...]
    source: str
    version: int
    _coords: dict[str, OsimCoordinate] = field(init=False, repr=False)
    _joints: dict[str, OsimJoint] = field(init=False, repr=False)
    _markers: dict[str, OsimMarker] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "gravity", _frozen_array(self.gravity, (3,)))
        for name in ("bodies", "joints", "coordinates", "markers", "constraints"):
            object.__setattr__(self, name, tuple(getattr(self, name)))
        object.__setattr__(self, "_coords", {c.name: c for c in self.coordinates})
        object.__setattr__(self, "_joints", {j.name: j for j in self.joints})
        object.__setattr__(self, "_markers", {m.name: m for m in self.markers})

    @property
    def coordinate_names(self) -> tuple[str, ...]:
        """The coordinate names, in :attr:`coordinates` order."""
        return tuple(c.name for c in self.coordinates)

    @property
    def marker_names(self) -> tuple[str, ...]:
        """The marker names, in file order."""
        return tuple(m.name for m in self.markers)

    def coordinate(self, name: str) -> OsimCoordinate:
        """The coordinate called ``name`` (KeyError if none)."""
        return self._coords[name]

    def joint(self, name: str) -> OsimJoint:
        """The joint called ``name`` (KeyError if none)."""
        return self._joints[name]

    def marker(self, name: str) -> OsimMarker:
        """The marker called ``name`` (KeyError if none)."""
        return self._markers[name]

    def dependent_coordinates(self) -> tuple[str, ...]:
        """The coordinates set by an enforced coupler constraint."""
        return tuple(c.dependent for c in self.constraints if c.enforced)


# ----------------------------------------------------------------------------------------------------------
# evaluation
# ----------------------------------------------------------------------------------------------------------


def _axis_rotation(u: np.ndarray, angle: np.ndarray | float) -> np.ndarray:
    """Rotation by ``angle`` (...,) about the unit axis ``u`` (3,): Rodrigues; (..., 3, 3)."""
    t = np.asarray(angle, dtype=np.float64)[..., None, None]
    K = np.array([[0.0, -u[2], u[1]], [u[2], 0.0, -u[0]], [-u[1], u[0], 0.0]])
    return np.cos(t) * _E + np.sin(t) * K + (1.0 - np.cos(t)) * np.outer(u, u)


def _compose(a: Transform, b: Transform) -> Transform:
    Ra, pa = a
    Rb, pb = b
    return Ra @ Rb, pa + np.einsum("...ij,...j->...i", Ra, pb)


def _inverse(a: Transform) -> Transform:
    R, p = a
    Rt = np.swapaxes(R, -1, -2)
    return Rt, -np.einsum("...ij,...j->...i", Rt, p)


def _offset_transform(o: OsimOffset) -> Transform:
    return o.rotation, np.array(o.position)


def _axis_value(ax: OsimTransformAxis, q: Mapping[str, np.ndarray], shape: tuple[int, ...]) -> np.ndarray:
    if ax.coordinates:
        return ax.function.value(q[ax.coordinates[0]]) + np.zeros(shape)
    return ax.function.value(np.zeros(shape))


def joint_transform(joint: OsimJoint, q: Mapping[str, float | np.ndarray]) -> Transform:
    """X_FM(q): the child-side joint frame M in the parent-side joint frame F.

    ``q`` must hold every coordinate the joint's axes use (scalars or broadcastable arrays).
    """
    qq = {c: np.asarray(q[c], dtype=np.float64) for ax in joint.axes for c in ax.coordinates}
    used = list(qq.values())
    shape = np.broadcast_shapes(*(u.shape for u in used)) if used else ()
    R = np.broadcast_to(_E, shape + (3, 3))
    for ax in joint.rotations:
        if ax.function.is_constant and not np.any(ax.function.value(0.0)):
            continue
        R = R @ _axis_rotation(ax.axis, _axis_value(ax, qq, shape))
    p = np.zeros(shape + (3,))
    for ax in joint.translations:
        if ax.function.is_constant and not np.any(ax.function.value(0.0)):
            continue
        p = p + _axis_value(ax, qq, shape)[..., None] * ax.axis
    return R, p


def coordinate_values(
    model: OsimModel, q: Mapping[str, float | np.ndarray] | None = None
) -> dict[str, np.ndarray]:
    """Every coordinate's value: those in ``q``; the others at their default; coupled ones from their coupler.

    The dependent coordinate of an enforced :class:`OsimCoupler` is always computed from its constraint (a
    value given for it in ``q`` is ignored). A name in ``q`` that is not a coordinate raises ``KeyError``.
    """
    q = {} if q is None else q
    unknown = [k for k in q if k not in model._coords]
    if unknown:
        raise KeyError(f"{model.source}: unknown coordinate(s) {', '.join(map(repr, unknown))}")
    out: dict[str, np.ndarray] = {}
    for c in model.coordinates:
        out[c.name] = np.asarray(q.get(c.name, c.default_value), dtype=np.float64)
    for c in _coupler_order(model.constraints):
        out[c.dependent] = np.asarray(c.value(out[c.independent[0]]), dtype=np.float64)
    return out


def _coupler_order(couplers: Iterable[OsimCoupler]) -> list[OsimCoupler]:
    """The enforced couplers, each after any coupler that sets its independent coordinate (ValueError on a
    cycle)."""
    pending = [c for c in couplers if c.enforced]
    dependents = {c.dependent for c in pending}
    done: set[str] = set()
    ordered: list[OsimCoupler] = []
    while pending:
        ready = [c for c in pending if c.independent[0] not in dependents or c.independent[0] in done]
        if not ready:
            raise ValueError(f"coupler constraints {', '.join(repr(c.name) for c in pending)} form a cycle")
        for c in ready:
            ordered.append(c)
            done.add(c.dependent)
            pending.remove(c)
    return ordered


def body_transforms(
    model: OsimModel, q: Mapping[str, float | np.ndarray] | None = None
) -> dict[str, Transform]:
    """Each body's pose in ground, ``{name: (R, p)}``: ``R`` (..., 3, 3) maps body to ground coordinates and
    ``p`` (..., 3) is the body origin in ground. Coordinates as in :func:`coordinate_values`; arrays in ``q``
    broadcast (the leading shape ``...``)."""
    values = coordinate_values(model, q)
    shape = np.broadcast_shapes(*(v.shape for v in values.values())) if values else ()
    poses: dict[str, Transform] = {"ground": (np.broadcast_to(_E, shape + (3, 3)).copy(), np.zeros(shape + (3,)))}
    for j in model.joints:
        X = _compose(poses[j.parent], _offset_transform(j.parent_offset))
        X = _compose(X, joint_transform(j, values))
        if not j.child_offset.is_identity:
            X = _compose(X, _inverse(_offset_transform(j.child_offset)))
        R, p = X
        poses[j.child] = (np.broadcast_to(R, shape + (3, 3)).copy(), np.broadcast_to(p, shape + (3,)).copy())
    return poses


def marker_positions(
    model: OsimModel, q: Mapping[str, float | np.ndarray] | None = None
) -> dict[str, np.ndarray]:
    """Each marker's position in ground, ``{name: (..., 3)}``, for coordinate values ``q`` (see
    :func:`coordinate_values`: missing coordinates at their default, coupled ones from their constraint)."""
    poses = body_transforms(model, q)
    out: dict[str, np.ndarray] = {}
    for m in model.markers:
        R, p = poses[m.body]
        out[m.name] = p + np.einsum("...ij,j->...i", R, m.location)
    return out


# ----------------------------------------------------------------------------------------------------------
# reading
# ----------------------------------------------------------------------------------------------------------


def _children(el: ET.Element | None) -> list[ET.Element]:
    return [] if el is None else [c for c in el if isinstance(c.tag, str)]


def _set_objects(el: ET.Element | None) -> list[ET.Element]:
    """The elements listed in a ``<XSet><objects>...</objects></XSet>``."""
    return _children(None if el is None else el.find("objects"))


class _Reader:
    """One file's parse; ``fail`` raises a one-line SpecError prefixed with the path."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def fail(self, where: str, msg: str) -> SpecError:
        text = f"{self.path}: {where}: {msg}" if where else f"{self.path}: {msg}"
        return SpecError(" ".join(text.split()))

    # --- scalar parsing ------------------------------------------------------------------------------------

    def text(self, el: ET.Element, tag: str, where: str, default: str | None = None) -> str:
        sub = el.find(tag)
        if sub is None or sub.text is None or not sub.text.strip():
            if default is not None:
                return default
            raise self.fail(where, f"missing <{tag}>")
        return sub.text.strip()

    def floats(self, el: ET.Element, tag: str, where: str, n: int | None = None,
               default: Iterable[float] | None = None) -> np.ndarray:
        sub = el.find(tag)
        if sub is None or sub.text is None or not sub.text.strip():
            if default is not None:
                return np.array(list(default), dtype=np.float64)
            raise self.fail(where, f"missing <{tag}>")
        try:
            vals = np.array([float(t) for t in sub.text.split()], dtype=np.float64)
        except ValueError:
            raise self.fail(where, f"<{tag}> is not a list of numbers: {sub.text.strip()[:60]!r}") from None
        if n is not None and len(vals) != n:
            raise self.fail(where, f"<{tag}> needs {n} numbers, got {len(vals)}")
        if not np.all(np.isfinite(vals)):
            raise self.fail(where, f"<{tag}> has a non-finite number")
        return vals

    def number(self, el: ET.Element, tag: str, where: str, default: float | None = None) -> float:
        vals = self.floats(el, tag, where, None, None if default is None else [default])
        if len(vals) != 1:
            raise self.fail(where, f"<{tag}> needs 1 number, got {len(vals)}")
        return float(vals[0])

    def flag(self, el: ET.Element, tag: str, where: str, default: bool) -> bool:
        t = self.text(el, tag, where, "true" if default else "false").lower()
        if t in ("true", "1"):
            return True
        if t in ("false", "0"):
            return False
        raise self.fail(where, f"<{tag}> must be true or false, got {t!r}")

    # --- functions ----------------------------------------------------------------------------------------

    def function(self, el: ET.Element, where: str) -> OsimFunction:
        tag = el.tag
        kind = _FUNCTION_TAGS.get(tag)
        if kind is None:
            raise self.fail(where, f"unsupported function type {tag}")
        try:
            if kind == "constant":
                return OsimFunction(kind, coefficients=[self.number(el, "value", where, 0.0)], tag=tag)
            if kind == "linear":
                return OsimFunction(kind, coefficients=self.floats(el, "coefficients", where, 2, [1.0, 0.0]), tag=tag)
            if kind == "polynomial":
                return OsimFunction(kind, coefficients=self.floats(el, "coefficients", where, None, [1.0]), tag=tag)
            if kind in ("spline", "piecewise_linear"):
                return OsimFunction(kind, x=self.floats(el, "x", where), y=self.floats(el, "y", where), tag=tag)
            inner_el = self.function_element(el, where, skip=("scale",))
            if inner_el is None:
                raise self.fail(where, f"{tag} has no inner function")
            inner = self.function(inner_el, where)
            return OsimFunction(kind, scale=self.number(el, "scale", where, 1.0), inner=inner, tag=tag)
        except SpecError:
            raise
        except ValueError as e:
            raise self.fail(where, f"{tag}: {e}") from None

    def function_element(self, el: ET.Element, where: str, skip: tuple[str, ...]) -> ET.Element | None:
        """The function held by ``el``: in a ``<function>`` wrapper (3.x, MultiplierFunction) or as a child
        element named ``function`` / the only other child (4.x)."""
        wrapper = el.find("function")
        if wrapper is not None:
            inner = _children(wrapper)
            if len(inner) != 1:
                return None
            return inner[0]
        named = [c for c in _children(el) if c.get("name") == "function"]
        if named:
            return named[0]
        others = [c for c in _children(el) if c.tag not in skip]
        return others[0] if len(others) == 1 else None

    # --- coordinates --------------------------------------------------------------------------------------

    def coordinate_elements(self, jel: ET.Element) -> list[ET.Element]:
        holder = jel.find("coordinates")
        if holder is not None:
            return [c for c in _children(holder) if c.tag == "Coordinate"]
        return [c for c in _set_objects(jel.find("CoordinateSet")) if c.tag == "Coordinate"]

    # --- joints -------------------------------------------------------------------------------------------

    def transform_axes(self, jel: ET.Element, jtype: str, coords: list[str], where: str) -> list[OsimTransformAxis]:
        """The six axes of a joint of type ``jtype`` (validated; coordinates named in file order)."""
        z3 = _constant(0.0)

        def ax(i: int, axis: np.ndarray, coord: str | None) -> OsimTransformAxis:
            return OsimTransformAxis(_AXIS_NAMES[i], axis, (coord,) if coord else (), _linear() if coord else z3)

        need = {"PinJoint": 1, "UniversalJoint": 2, "GimbalJoint": 3, "BallJoint": 3, "FreeJoint": 6,
                "WeldJoint": 0}
        if jtype != "CustomJoint":
            if len(coords) != need[jtype]:
                raise self.fail(where, f"a {jtype} needs {need[jtype]} coordinate(s), got {len(coords)}")
            c = coords + [None] * (6 - len(coords))
            if jtype == "PinJoint":
                rot = [ax(0, _E[2], c[0]), ax(1, _E[0], None), ax(2, _E[1], None)]
            else:  # Universal: x then y; Gimbal / Ball / Free: body-fixed x, y, z; Weld: nothing
                rot = [ax(i, _E[i], c[i]) for i in range(3)]
            trans = [ax(3 + i, _E[i], c[3 + i] if jtype == "FreeJoint" else None) for i in range(3)]
            return rot + trans
        st = jel.find("SpatialTransform")
        if st is None:
            raise self.fail(where, "CustomJoint has no <SpatialTransform>")
        by_name = {t.get("name"): t for t in _children(st) if t.tag == "TransformAxis"}
        axes: list[OsimTransformAxis] = []
        for i, name in enumerate(_AXIS_NAMES):
            tel = by_name.get(name)
            awhere = f"{where}: transform axis {name!r}"
            if tel is None:
                raise self.fail(where, f"<SpatialTransform> has no TransformAxis {name!r}")
            axis = self.floats(tel, "axis", awhere, 3)
            norm = float(np.linalg.norm(axis))
            if norm < 1e-12:
                raise self.fail(awhere, "zero axis")
            tcoords = (tel.findtext("coordinates") or "").split()
            for tc in tcoords:
                if tc not in coords:
                    raise self.fail(awhere, f"coordinate {tc!r} is not one of the joint's coordinates")
            fel = self.function_element(tel, awhere, skip=("coordinates", "axis"))
            if fel is None:  # OpenSim's default: identity of a single coordinate, else zero
                if len(tcoords) > 1:
                    raise self.fail(awhere, "several coordinates but no function")
                fn = _linear() if tcoords else _constant(0.0)
            else:
                fn = self.function(fel, awhere)
            if len(tcoords) > 1:
                raise self.fail(awhere, f"unsupported: a function of {len(tcoords)} coordinates")
            if not tcoords and not fn.is_constant:
                raise self.fail(awhere, f"{fel.tag if fel is not None else 'function'} of no coordinate")
            axes.append(OsimTransformAxis(name, axis / norm, tuple(tcoords), fn))
        for start in (0, 3):
            a = [axes[start + k].axis for k in range(3)]
            if min(np.linalg.norm(np.cross(a[i], a[k])) for i, k in ((0, 1), (0, 2), (1, 2))) < 1e-5:
                kind = "rotation" if start == 0 else "translation"
                raise self.fail(where, f"collinear {kind} axes")
        used = {c for a in axes for c in a.coordinates}
        unused = [c for c in coords if c not in used]
        if unused:
            raise self.fail(where, f"coordinate(s) {', '.join(map(repr, unused))} drive no transform axis")
        return axes

    def motion_types(self, jtype: str, coords: list[str], axes: list[OsimTransformAxis]) -> list[str]:
        if jtype == "FreeJoint":
            return ["rotational"] * 3 + ["translational"] * 3
        if jtype != "CustomJoint":
            return ["rotational"] * len(coords)
        out = []
        for c in coords:  # OpenSim CustomJoint::constructCoordinates: the last pure (slope +-1) axis decides
            mt = "coupled"
            for i, a in enumerate(axes):
                f = a.function
                if c in a.coordinates and f.kind == "linear" and abs(f.coefficients[0]) == 1.0:
                    mt = "rotational" if i < 3 else "translational"
            out.append(mt)
        return out


def _normpath(base: str, rel: str) -> str:
    """Resolve an OpenSim component path ``rel`` relative to the component at absolute path ``base``."""
    p = rel if rel.startswith("/") else posixpath.join(base, rel)
    p = posixpath.normpath(p)
    return "/" if p in ("", ".") else p.replace("//", "/")


@dataclass
class _Frame:
    """A frame in the component tree: a body (``body`` set) or an offset frame on ``parent`` (a path)."""

    path: str
    body: str | None = None
    parent: str | None = None
    offset: OsimOffset | None = None
    where: str = ""


class _Frames:
    """The physical frames of a 4.x model by absolute component path, resolving to (body, offset)."""

    def __init__(self, reader: _Reader) -> None:
        self.r = reader
        self.frames: dict[str, _Frame] = {}
        self.body_names: set[str] = set()

    def add_body(self, path: str, name: str) -> None:
        self.frames[path] = _Frame(path, body=name)
        self.body_names.add(name)

    def add_offsets(self, owner_path: str, holder: ET.Element | None, where: str) -> None:
        """Register the PhysicalOffsetFrames listed directly under ``holder`` (``<frames>``/``<components>``)."""
        for el in _children(holder):
            if el.tag != "PhysicalOffsetFrame":
                continue
            name = el.get("name", "")
            fwhere = f"{where}: frame {name!r}"
            parent = el.findtext("socket_parent") or el.findtext("socket_parent_connectee_name") or ""
            parent = parent.strip()
            if not parent:
                raise self.r.fail(fwhere, "missing <socket_parent>")
            off = OsimOffset(self.r.floats(el, "translation", fwhere, 3, [0, 0, 0]),
                             self.r.floats(el, "orientation", fwhere, 3, [0, 0, 0]))
            path = _normpath(owner_path, name)
            self.frames[path] = _Frame(path, parent=_normpath(path, parent), offset=off, where=fwhere)
            self.add_offsets(path, el.find("components"), fwhere)

    def lookup(self, base: str, rel: str) -> _Frame | None:
        rel = rel.strip()
        if not rel:
            return None
        found = self.frames.get(_normpath(base, rel))
        if found is None and "/" not in rel:
            found = self.frames.get(_normpath("/", rel))  # a bare body name, as some 4.0 files have
            if found is None and rel in self.body_names:
                found = next(f for f in self.frames.values() if f.body == rel)
        return found

    def resolve(self, frame: _Frame) -> tuple[str, OsimOffset]:
        """(base body, the frame as an offset in that body), following chains of offset frames (one offset
        frame on a body is kept exactly as the file gives it; a chain is composed)."""
        if frame.body is not None:
            return frame.body, OsimOffset.identity()
        assert frame.offset is not None and frame.parent is not None
        parent = self.frames.get(frame.parent)
        if parent is not None and parent.body is not None:
            return parent.body, frame.offset
        R, p = np.eye(3), np.zeros(3)
        seen: set[str] = set()
        f = frame
        while f.body is None:
            if f.path in seen:
                raise self.r.fail(f.where, "offset frames form a cycle")
            seen.add(f.path)
            assert f.offset is not None and f.parent is not None
            R, p = _compose(_offset_transform(f.offset), (R, p))
            parent = self.frames.get(f.parent)
            if parent is None:
                raise self.r.fail(f.where, f"unknown parent frame {f.parent!r}")
            f = parent
        return f.body, _offset_from_transform((R, p))


def _offset_from_transform(X: Transform) -> OsimOffset:
    R, p = X
    return OsimOffset(p, _matrix_to_euler_xyz(R))


def _set_name(el: ET.Element | None, default: str) -> str:
    return default if el is None else (el.get("name") or default)


def _parse(r: _Reader) -> ET.Element:
    """The root element of ``r.path``; a one-line SpecError for a missing, unreadable or malformed file."""
    try:
        tree = ET.parse(r.path)
    except FileNotFoundError:
        raise r.fail("", "no such file") from None
    except ET.ParseError as e:
        line, col = getattr(e, "position", (0, 0))
        msg = str(e).split(":")[0]
        raise r.fail("", f"not valid XML (line {line}, column {col}): {msg}") from None
    except (IsADirectoryError, PermissionError, UnicodeDecodeError, OSError) as e:
        raise r.fail("", f"cannot read: {e}") from None
    return tree.getroot()


def read_osim(path: str | Path) -> OsimModel:
    """Read an OpenSim model file (OpenSim 3.x or 4.x layout) into an :class:`OsimModel`.

    Raises :class:`~kinefuse.model.spec.SpecError` (one line, starting with the path) for a missing or
    unreadable file, malformed XML, a file that is not an OpenSim model, unknown bodies or frames, and joint
    or function types this reader does not support.
    """
    path = Path(path)
    r = _Reader(path)
    root = _parse(r)
    if root.tag != "OpenSimDocument":
        raise r.fail("", f"not an OpenSim model file (root element <{root.tag}>, expected <OpenSimDocument>)")
    try:
        version = int(root.get("Version", ""))
    except ValueError:
        raise r.fail("", f"<OpenSimDocument> has no integer Version (got {root.get('Version')!r})") from None
    mel = root.find("Model")
    if mel is None:
        raise r.fail("", "<OpenSimDocument> holds no <Model>")
    name = mel.get("name", path.stem)
    gravity = r.floats(mel, "gravity", "model", 3, [0.0, -9.80665, 0.0])
    body_set = mel.find("BodySet")
    joint_set = mel.find("JointSet")
    body_els = [b for b in _set_objects(body_set) if b.tag == "Body"]
    if _set_objects(joint_set) or mel.find("Ground") is not None:
        parsed = _read_v4(r, mel, body_set, joint_set, body_els)
    else:
        parsed = _read_v3(r, mel, body_els)
    bodies, joint_list, coords, marker_list = parsed
    joints = _order_joints(r, bodies, joint_list)
    constraints = _read_couplers(r, mel, {c.name for c in coords})
    return OsimModel(name=name, gravity=gravity, bodies=tuple(bodies), joints=tuple(joints),
                     coordinates=tuple(coords), markers=tuple(marker_list), constraints=tuple(constraints),
                     source=str(path), version=version)


def _read_joint(r: _Reader, jel: ET.Element, child: str, parent: str, parent_offset: OsimOffset,
                child_offset: OsimOffset) -> tuple[OsimJoint, list[OsimCoordinate]]:
    jname = jel.get("name", "")
    where = f"joint {jname!r} (body {child!r})"
    jtype = jel.tag
    if jtype not in JOINT_TYPES:
        raise r.fail("", f"joint {jname!r} (body {child!r}): unsupported joint type {jtype}")
    if r.flag(jel, "reverse", where, False):
        raise r.fail(where, "reversed joints are not supported")
    cels = r.coordinate_elements(jel)
    cnames = [c.get("name", "") for c in cels]
    if len(set(cnames)) != len(cnames) or "" in cnames:
        raise r.fail(where, "coordinates need distinct names")
    axes = r.transform_axes(jel, jtype, cnames, where)
    if jtype == "CustomJoint":  # OpenSim orders a CustomJoint's coordinates as its transform axes first use them
        order = list(dict.fromkeys(c for a in axes for c in a.coordinates))
        cels = [cels[cnames.index(c)] for c in order]
        cnames = order
    mtypes = r.motion_types(jtype, cnames, axes)
    coords = []
    for cel, mt in zip(cels, mtypes):
        cwhere = f"{where}: coordinate {cel.get('name')!r}"
        rng = r.floats(cel, "range", cwhere, 2, [-10.0, 10.0])
        coords.append(OsimCoordinate(
            name=cel.get("name", ""), joint=jname, default_value=r.number(cel, "default_value", cwhere, 0.0),
            range=rng, locked=r.flag(cel, "locked", cwhere, False), clamped=r.flag(cel, "clamped", cwhere, False),
            motion_type=mt))
    joint = OsimJoint(name=jname, type=jtype, parent=parent, child=child, parent_offset=parent_offset,
                      child_offset=child_offset, coordinates=tuple(cnames), axes=tuple(axes))
    return joint, coords


def _read_v4(r: _Reader, mel: ET.Element, body_set: ET.Element | None, joint_set: ET.Element | None,
             body_els: list[ET.Element]) -> tuple[list[str], list[OsimJoint], list[OsimCoordinate], list[OsimMarker]]:
    frames = _Frames(r)
    ground_el = mel.find("Ground")
    ground_name = "ground" if ground_el is None else ground_el.get("name", "ground")
    frames.add_body(f"/{ground_name}", "ground")
    if ground_el is not None:
        frames.add_offsets(f"/{ground_name}", ground_el.find("components"), "ground")
    bset = _set_name(body_set, "bodyset")
    bodies = ["ground"]
    for b in body_els:
        bname = b.get("name", "")
        if not bname or bname in bodies:
            raise r.fail("", f"body {bname!r}: bodies need distinct, non-empty names (and none called ground)")
        bodies.append(bname)
        frames.add_body(f"/{bset}/{bname}", bname)
        frames.add_offsets(f"/{bset}/{bname}", b.find("components"), f"body {bname!r}")
    frames.add_offsets("/", mel.find("components"), "model")
    cset = mel.find("ComponentSet")
    frames.add_offsets(f"/{_set_name(cset, 'componentset')}", None if cset is None else cset.find("objects"),
                       "ComponentSet")
    jset = _set_name(joint_set, "jointset")
    jels = _set_objects(joint_set)
    for jel in jels:
        jpath = f"/{jset}/{jel.get('name', '')}"
        frames.add_offsets(jpath, jel.find("frames"), f"joint {jel.get('name', '')!r}")
    joints: list[OsimJoint] = []
    coords: list[OsimCoordinate] = []
    for jel in jels:
        jname = jel.get("name", "")
        jpath = f"/{jset}/{jname}"
        sides = []
        for side in ("parent", "child"):
            ref = (jel.findtext(f"socket_{side}_frame") or jel.findtext(f"socket_{side}_frame_connectee_name")
                   or jel.findtext(f"connector_{side}_frame_connectee_name") or "").strip()
            sides.append((side, ref, frames.lookup(jpath, ref)))
        child_ref, child_frame = sides[1][1], sides[1][2]
        child_body = "?" if child_frame is None else frames.resolve(child_frame)[0]
        where = f"joint {jname!r} (body {child_body!r})"
        if jel.tag not in JOINT_TYPES:
            raise r.fail("", f"{where}: unsupported joint type {jel.tag}")
        if child_frame is None:
            raise r.fail(where, f"unknown child frame {child_ref!r}")
        parent_ref, parent_frame = sides[0][1], sides[0][2]
        if parent_frame is None:
            raise r.fail(where, f"unknown parent frame {parent_ref!r}")
        parent_body, parent_offset = frames.resolve(parent_frame)
        _, child_offset = frames.resolve(child_frame)
        joint, jcoords = _read_joint(r, jel, child_body, parent_body, parent_offset, child_offset)
        joints.append(joint)
        coords.extend(jcoords)
    markers = []
    mset = mel.find("MarkerSet")
    mpath = f"/{_set_name(mset, 'markerset')}"
    for mk in _set_objects(mset):
        if mk.tag != "Marker":
            continue
        mname = mk.get("name", "")
        where = f"marker {mname!r}"
        ref = (mk.findtext("socket_parent_frame") or mk.findtext("socket_parent_frame_connectee_name") or "").strip()
        frame = frames.lookup(f"{mpath}/{mname}", ref)
        if frame is None:
            raise r.fail(where, f"unknown frame {ref!r}")
        body, off = frames.resolve(frame)
        loc = r.floats(mk, "location", where, 3, [0, 0, 0])
        if not off.is_identity:
            loc = off.position + off.rotation @ loc
        markers.append(OsimMarker(mname, body, loc, r.flag(mk, "fixed", where, False)))
    return bodies, joints, coords, markers


def _read_v3(r: _Reader, mel: ET.Element, body_els: list[ET.Element]
             ) -> tuple[list[str], list[OsimJoint], list[OsimCoordinate], list[OsimMarker]]:
    names = [b.get("name", "") for b in body_els]
    if "ground" not in names:
        raise r.fail("", "no <Body name=\"ground\"> (OpenSim 3 layout) and no <Ground> (OpenSim 4 layout)")
    bodies = ["ground"]
    joints: list[OsimJoint] = []
    coords: list[OsimCoordinate] = []
    for b in body_els:
        bname = b.get("name", "")
        if bname == "ground":
            continue
        if not bname or bname in bodies:
            raise r.fail("", f"body {bname!r}: bodies need distinct, non-empty names")
        bodies.append(bname)
    for b in body_els:
        bname = b.get("name", "")
        holder = b.find("Joint")
        jels = _children(holder if holder is not None else b.find("joint"))
        if bname == "ground":
            if jels:
                raise r.fail("", "the ground body has a joint")
            continue
        if not jels:
            raise r.fail("", f"body {bname!r}: no joint connects it to the model")
        if len(jels) > 1:
            raise r.fail("", f"body {bname!r}: more than one joint")
        jel = jels[0]
        where = f"joint {jel.get('name', '')!r} (body {bname!r})"
        if jel.tag not in JOINT_TYPES:
            raise r.fail("", f"{where}: unsupported joint type {jel.tag}")
        parent = r.text(jel, "parent_body", where)
        if parent not in bodies:
            raise r.fail(where, f"unknown parent body {parent!r}")
        p_off = OsimOffset(r.floats(jel, "location_in_parent", where, 3, [0, 0, 0]),
                           r.floats(jel, "orientation_in_parent", where, 3, [0, 0, 0]))
        c_off = OsimOffset(r.floats(jel, "location", where, 3, [0, 0, 0]),
                           r.floats(jel, "orientation", where, 3, [0, 0, 0]))
        joint, jcoords = _read_joint(r, jel, bname, parent, p_off, c_off)
        joints.append(joint)
        coords.extend(jcoords)
    return bodies, joints, coords, _read_v3_markers(r, mel, bodies)


def _read_v3_markers(r: _Reader, mel: ET.Element, bodies: list[str]) -> list[OsimMarker]:
    out = []
    for mk in _set_objects(mel.find("MarkerSet")):
        if mk.tag != "Marker":
            continue
        mname = mk.get("name", "")
        where = f"marker {mname!r}"
        body = r.text(mk, "body", where)
        if body not in bodies:
            raise r.fail(where, f"unknown body {body!r}")
        out.append(OsimMarker(mname, body, r.floats(mk, "location", where, 3, [0, 0, 0]),
                              r.flag(mk, "fixed", where, False)))
    return out


def _order_joints(r: _Reader, bodies: list[str], joints: list[OsimJoint]) -> list[OsimJoint]:
    """Parent-before-child order (file order where that allows); every body the child of exactly one joint."""
    known = set(bodies)
    child_of: dict[str, str] = {}
    for j in joints:
        where = f"joint {j.name!r} (body {j.child!r})"
        if j.parent not in known:
            raise r.fail(where, f"unknown parent body {j.parent!r}")
        if j.child == "ground":
            raise r.fail(where, "ground cannot be a joint's child")
        if j.child == j.parent:
            raise r.fail(where, "parent and child are the same body")
        if j.child in child_of:
            raise r.fail(where, f"body {j.child!r} is already the child of joint {child_of[j.child]!r} "
                                "(closed loops are not supported)")
        child_of[j.child] = j.name
    orphans = [b for b in bodies[1:] if b not in child_of]
    if orphans:
        raise r.fail("", f"body {orphans[0]!r}: no joint connects it to the model")
    placed = {"ground"}
    ordered: list[OsimJoint] = []
    remaining = list(joints)
    while remaining:
        before = len(remaining)
        for j in list(remaining):  # one pass when the file is already in parent-before-child order
            if j.parent in placed:
                ordered.append(j)
                placed.add(j.child)
                remaining.remove(j)
        if len(remaining) == before:
            j = remaining[0]
            raise r.fail(f"joint {j.name!r} (body {j.child!r})", "not connected to ground (a loop of joints)")
    return ordered


def _read_couplers(r: _Reader, mel: ET.Element, coord_names: set[str]) -> list[OsimCoupler]:
    out = []
    for cel in _set_objects(mel.find("ConstraintSet")):
        cname = cel.get("name", "")
        where = f"constraint {cname!r}"
        if cel.tag != "CoordinateCouplerConstraint":
            raise r.fail(where, f"unsupported constraint type {cel.tag}")
        enforced = r.flag(cel, "isEnforced", where, True) and not r.flag(cel, "isDisabled", where, False)
        dep = r.text(cel, "dependent_coordinate_name", where)
        indep = tuple(r.text(cel, "independent_coordinate_names", where).split())
        for c in (dep, *indep):
            if c not in coord_names:
                raise r.fail(where, f"unknown coordinate {c!r}")
        if len(indep) != 1:
            raise r.fail(where, f"unsupported: {len(indep)} independent coordinates (expected 1)")
        holder = cel.find("coupled_coordinates_function")
        fels = _children(holder)
        if len(fels) != 1:
            raise r.fail(where, "<coupled_coordinates_function> must hold one function")
        fn = r.function(fels[0], where)
        if enforced and dep in {c.dependent for c in out if c.enforced}:
            raise r.fail(where, f"coordinate {dep!r} is the dependent coordinate of two couplers")
        out.append(OsimCoupler(cname, dep, indep, fn, r.number(cel, "scale_factor", where, 1.0), enforced))
    try:
        _coupler_order(out)
    except ValueError as e:
        raise r.fail("", str(e)) from None
    return out


def read_marker_set(path: str | Path, osim: OsimModel) -> OsimModel:
    """``osim`` with the markers of an OpenSim marker set file (``<OpenSimDocument><MarkerSet>``, the
    ``marker_set_file`` of a scale setup such as ``gait2354_Scale_MarkerSet.xml``) added, as OpenSim's
    ``Model.updateMarkerSet`` does: a marker of the same name as one of the model's replaces it, the others
    are appended in file order.

    A marker names its body by ``<body>`` (OpenSim 3.x) or ``<socket_parent_frame>`` (4.x: ``/bodyset/NAME``,
    ``NAME`` or ``/ground``). Raises :class:`~kinefuse.model.spec.SpecError` (one line, naming the file and
    the marker) for a file that is not a marker set, a body the model does not have, a marker on an offset
    frame, or a bad ``<location>``.
    """
    path = Path(path)
    r = _Reader(path)
    root = _parse(r)
    mset = root if root.tag == "MarkerSet" else root.find("MarkerSet")
    if mset is None:
        raise r.fail("", f"not an OpenSim marker set file (no <MarkerSet> under <{root.tag}>)")
    bodies = set(osim.bodies)
    added: dict[str, OsimMarker] = {}
    for mk in _set_objects(mset):
        if mk.tag != "Marker":
            continue
        mname = mk.get("name", "")
        where = f"marker {mname!r}"
        if not mname:
            raise r.fail("marker", "a <Marker> without a name")
        ref = (mk.findtext("body") or mk.findtext("socket_parent_frame")
               or mk.findtext("socket_parent_frame_connectee_name") or "").strip()
        if not ref:
            raise r.fail(where, "no <body> or <socket_parent_frame>")
        parts = [p for p in ref.split("/") if p not in ("", "..")]
        body = parts[-1] if parts else ""
        if len(parts) > 2 or (len(parts) == 2 and parts[0] != "bodyset") or body not in bodies:
            raise r.fail(where, f"{ref!r} is not a body of {osim.source} (bodies: "
                                f"{', '.join(b for b in osim.bodies)})")
        if mname in added:
            raise r.fail(where, "listed twice")
        added[mname] = OsimMarker(mname, body, r.floats(mk, "location", where, 3, [0, 0, 0]),
                                  r.flag(mk, "fixed", where, False))
    if not added:
        raise r.fail("", "the marker set holds no <Marker>")
    markers = [added.pop(m.name, m) for m in osim.markers] + list(added.values())
    return replace(osim, markers=tuple(markers))
