"""Joint types: how many coordinates each has, its rotation ``J(θ)`` and its motion axes with their time
derivatives (FORMATS.md, "Body model spec").

For a joint with coordinates ``θ`` the *motion axes* ``S`` (3 x ncoords, in the joint frame) are defined by
``∂J/∂θ_i = [S_i]x J``: the joint's angular velocity in the joint frame is ``S θ'``. ``S`` depends on ``θ`` for
ball, axis2 and euler joints; :meth:`Joint.jet` returns it with its first two time derivatives along
``θ(t)``, which the forward kinematics needs for angular accelerations and for the exact Jacobians of
gyroscope and accelerometer readings. Translational coordinates (the free joint's ``tx ty tz``) have zero
motion axes; they act along the parent frame's axes.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from . import rotations as rot
from .functions import Function

JointType = Literal["free", "ball", "euler", "axis2", "hinge", "fixed", "custom"]
JOINT_TYPES: tuple[str, ...] = ("free", "ball", "euler", "axis2", "hinge", "fixed", "custom")

DEFAULT_COORDS: dict[str, tuple[str, ...]] = {
    "free": ("tx", "ty", "tz", "rx", "ry", "rz"),
    "ball": ("rx", "ry", "rz"),
    "axis2": ("ry", "rz"),
    "hinge": ("angle",),
    "fixed": (),
}
_AXIS = {"x": 0, "y": 1, "z": 2}


@dataclass(frozen=True)
class Drive:
    """One axis of a ``custom`` joint: a rotation about, or a translation along, ``axis`` (unit, joint frame) by
    ``function(θ[coord])`` (rad or m).

    ``coord = -1``: no coordinate, a fixed rotation or translation by the function's (constant) value
    ``function(0)`` (OpenSim's Constant transform axes and locked coordinates): it is part of ``J`` (or ``t``)
    but adds nothing to the motion axes ``S`` (or ``T``)."""

    kind: Literal["rotation", "translation"]
    axis: tuple[float, float, float]
    coord: int  # index into the joint's coordinates; -1: none (a constant)
    function: Function


@dataclass(frozen=True)
class Joint:
    """A joint type with its coordinate names.

    ``sequence``: euler only, 1 to 3 letters of ``xyz`` (intrinsic: ``"zxy"`` is ``Rz(a) Rx(b) Ry(c)``).
    ``axis``: hinge only, unit vector in the joint frame.
    ``drives``: custom only (OpenSim's CustomJoint): rotations applied in order, each about its axis in the frame
    the earlier ones turned (intrinsic, as the euler joint), by a function of one coordinate; translations
    along axes of the joint frame, summed, each a function of one coordinate, applied before the rotations
    (the child's origin moves; the rotations turn about it). A drive with ``coord = -1`` is a constant (see
    :class:`Drive`).
    """

    type: JointType
    coords: tuple[str, ...]
    sequence: str = ""
    axis: tuple[float, float, float] = (0.0, 1.0, 0.0)
    drives: tuple[Drive, ...] = ()
    translational: tuple[bool, ...] = field(init=False)

    def __post_init__(self) -> None:
        if self.type == "custom":
            rot_c = {d.coord for d in self.drives if d.kind == "rotation"}
            tr_c = {d.coord for d in self.drives if d.kind == "translation"}
            flags = tuple(i in tr_c and i not in rot_c for i in range(len(self.coords)))
        else:
            flags = tuple(self.type == "free" and i < 3 for i in range(len(self.coords)))
        object.__setattr__(self, "translational", flags)

    @property
    def has_translation(self) -> bool:
        """Whether the joint moves the child's origin (free translations, custom translation drives)."""
        return self.type == "free" or any(d.kind == "translation" for d in self.drives)

    def translation_jet(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Custom joints: the translation ``t(θ)`` (..., 3) in the joint frame and ``T = ∂t/∂θ`` (..., 3, nc)
        with its two time derivatives along ``θ(t)``: ``ṫ = T θ'``, ``ẗ = T θ'' + T' θ'``."""
        shape = q.shape[:-1]
        n = self.ncoords
        t = np.zeros(shape + (3,))
        T, Td, Tdd = (np.zeros(shape + (3, n)) for _ in range(3))
        for d in self.drives:
            if d.kind != "translation":
                continue
            b = np.asarray(d.axis)
            if d.coord < 0:
                t = t + d.function(np.zeros(shape), 0)[..., None] * b
                continue
            x, xd, xdd = q[..., d.coord], qd[..., d.coord], qdd[..., d.coord]
            f0, f1, f2, f3 = (d.function(x, o) for o in range(4))
            t = t + f0[..., None] * b
            T[..., :, d.coord] += f1[..., None] * b
            Td[..., :, d.coord] += (f2 * xd)[..., None] * b
            Tdd[..., :, d.coord] += (f3 * xd * xd + f2 * xdd)[..., None] * b
        return t, T, Td, Tdd

    @property
    def ncoords(self) -> int:
        return len(self.coords)

    def jet(
        self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Joint rotation and motion axes with time derivatives.

        ``q, qd, qdd``: ``(..., ncoords)``. Returns ``J (..., 3, 3)`` and ``S, S', S'' (..., 3, ncoords)``.
        """
        shape = q.shape[:-1]
        n = self.ncoords
        if self.type == "fixed":
            z = np.zeros(shape + (3, 0))
            return np.broadcast_to(np.eye(3), shape + (3, 3)), z, z, z
        if self.type == "hinge":
            a = np.asarray(self.axis)
            J = rot.exp(q[..., 0:1] * a)
            S = np.broadcast_to(a[:, None], shape + (3, 1))
            z = np.zeros(shape + (3, 1))
            return J, S, z, z
        if self.type in ("ball", "free", "axis2"):
            if self.type == "ball":
                r, rd, rdd = q, qd, qdd
            elif self.type == "free":
                r, rd, rdd = q[..., 3:], qd[..., 3:], qdd[..., 3:]
            else:
                pad = lambda x: np.concatenate([np.zeros(shape + (1,)), x], -1)  # noqa: E731
                r, rd, rdd = pad(q), pad(qd), pad(qdd)
            J = rot.exp(r)
            S0, S1, S2 = rot.left_jacobian_jet(r, rd, rdd)
            if self.type == "axis2":
                S0, S1, S2 = S0[..., 1:], S1[..., 1:], S2[..., 1:]
            elif self.type == "free":
                z = np.zeros(shape + (3, 3))
                S0, S1, S2 = (np.concatenate([z, s], -1) for s in (S0, S1, S2))
            return J, S0, S1, S2
        if self.type == "custom":
            return self._custom_jet(q, qd, qdd)
        # euler: a chain of elementary rotations; axis i is fixed in the frame after axes < i, which turns
        # with angular velocity w (and acceleration dw) in the joint frame.
        J = np.broadcast_to(np.eye(3), shape + (3, 3))
        w = np.zeros(shape + (3,))
        dw = np.zeros(shape + (3,))
        S, Sd, Sdd = (np.zeros(shape + (3, n)) for _ in range(3))
        for i, letter in enumerate(self.sequence):
            e = np.zeros(3)
            e[_AXIS[letter]] = 1.0
            s = J @ e
            sd = rot.cross(w, s)
            sdd = rot.cross(dw, s) + rot.cross(w, sd)
            S[..., i], Sd[..., i], Sdd[..., i] = s, sd, sdd
            dw = dw + s * qdd[..., i : i + 1] + sd * qd[..., i : i + 1]
            w = w + s * qd[..., i : i + 1]
            J = J @ rot.elementary(_AXIS[letter], q[..., i])
        return J, S, Sd, Sdd

    def _custom_jet(self, q, qd, qdd):
        """The euler recursion with arbitrary axes and angles ``φ_i = f_i(θ_c)``; the motion axis of coordinate
        ``c`` is ``S_c = Σ_{i: c_i = c} f_i'(θ_c) s_i`` (``s_i`` the i-th axis in the joint frame); a constant
        drive (``c_i = -1``) turns ``J`` by its fixed angle and contributes to no ``S_c``."""
        shape = q.shape[:-1]
        n = self.ncoords
        J = np.broadcast_to(np.eye(3), shape + (3, 3))
        w = np.zeros(shape + (3,))
        dw = np.zeros(shape + (3,))
        S, Sd, Sdd = (np.zeros(shape + (3, n)) for _ in range(3))
        for d in self.drives:
            if d.kind != "rotation":
                continue
            a = np.asarray(d.axis)
            if d.coord < 0:  # a fixed turn: changes J (and the later axes), not w
                J = J @ rot.exp(d.function(np.zeros(shape), 0)[..., None] * a)
                continue
            x, xd, xdd = q[..., d.coord], qd[..., d.coord], qdd[..., d.coord]
            f0, f1, f2, f3 = (d.function(x, o) for o in range(4))
            phid = f1 * xd
            phidd = f2 * xd * xd + f1 * xdd
            s = J @ a
            sd = rot.cross(w, s)
            sdd = rot.cross(dw, s) + rot.cross(w, sd)
            c = d.coord
            S[..., :, c] += f1[..., None] * s
            Sd[..., :, c] += (f2 * xd)[..., None] * s + f1[..., None] * sd
            Sdd[..., :, c] += ((f3 * xd * xd + f2 * xdd)[..., None] * s + (2 * f2 * xd)[..., None] * sd
                               + f1[..., None] * sdd)
            dw = dw + s * phidd[..., None] + sd * phid[..., None]
            w = w + s * phid[..., None]
            J = J @ rot.exp(f0[..., None] * a)
        return J, S, Sd, Sdd

    def rotation(self, q: np.ndarray) -> np.ndarray:
        """``J(θ)`` alone."""
        if self.type == "euler":
            J = np.broadcast_to(np.eye(3), q.shape[:-1] + (3, 3))
            for i, letter in enumerate(self.sequence):
                J = J @ rot.elementary(_AXIS[letter], q[..., i])
            return J
        z = np.zeros_like(q)
        return self.jet(q, z, z)[0]
