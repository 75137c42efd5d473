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

JointType = Literal["free", "ball", "euler", "axis2", "hinge", "fixed"]
JOINT_TYPES: tuple[str, ...] = ("free", "ball", "euler", "axis2", "hinge", "fixed")

DEFAULT_COORDS: dict[str, tuple[str, ...]] = {
    "free": ("tx", "ty", "tz", "rx", "ry", "rz"),
    "ball": ("rx", "ry", "rz"),
    "axis2": ("ry", "rz"),
    "hinge": ("angle",),
    "fixed": (),
}
_AXIS = {"x": 0, "y": 1, "z": 2}


@dataclass(frozen=True)
class Joint:
    """A joint type with its coordinate names.

    ``sequence``: euler only, 1 to 3 letters of ``xyz`` (intrinsic: ``"zxy"`` is ``Rz(a) Rx(b) Ry(c)``).
    ``axis``: hinge only, unit vector in the joint frame.
    """

    type: JointType
    coords: tuple[str, ...]
    sequence: str = ""
    axis: tuple[float, float, float] = (0.0, 1.0, 0.0)
    translational: tuple[bool, ...] = field(init=False)

    def __post_init__(self) -> None:
        object.__setattr__(
            self, "translational", tuple(self.type == "free" and i < 3 for i in range(len(self.coords)))
        )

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

    def rotation(self, q: np.ndarray) -> np.ndarray:
        """``J(θ)`` alone."""
        if self.type == "euler":
            J = np.broadcast_to(np.eye(3), q.shape[:-1] + (3, 3))
            for i, letter in enumerate(self.sequence):
                J = J @ rot.elementary(_AXIS[letter], q[..., i])
            return J
        z = np.zeros_like(q)
        return self.jet(q, z, z)[0]
