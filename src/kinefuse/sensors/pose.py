"""Pose tracker (6-DOF): reading ``x y z qw qx qy qz``.

Position as a marker, ``p_k + R_k s``; orientation ``q_k ⊗ exp(ρ)`` (``ρ`` = rotation); the orientation
residual is the rotation vector of ``conj(q_pred) ⊗ q_meas``. Noise: ``{ position = m, rotation = rad }``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..model import rotations as rot
from ..model.kinematics import offset_jacobian, point, point_jacobian
from ..model.spec import number
from . import _orientation_math as om
from .base import Jacobian, Sensor, check_fields, common, param_block, segment_of


@dataclass(eq=False)
class Pose(Sensor):
    kind = "pose"
    components = ("x", "y", "z", "qw", "qx", "qy", "qz")
    param_names = ("position.x", "position.y", "position.z", "rotation.x", "rotation.y", "rotation.z")
    blocks = ("q", "offset", "params")
    spec_fields = frozenset({"position", "position_std", "rotation", "rotation_std"})

    def predict(self, body, kin, params):
        x = point(kin, self.segment, params[..., 0:3])[0]
        q = rot.quat_from_matrix(kin.R[..., self.segment, :, :] @ rot.exp(params[..., 3:6]))
        return np.concatenate([x, q], -1)

    def residual(self, z, pred):
        z = np.asarray(z, dtype=float)
        return np.concatenate([z[..., :3] - pred[..., :3], om.residual(z[..., 3:], pred[..., 3:])], -1)

    def add_noise(self, pred, e):
        return np.concatenate([pred[..., :3] + e[..., :3], om.add_noise(pred[..., 3:], e[..., 3:])], -1)

    def jacobian(self, body, state, kin, params, z=None):
        return self._linearise(body, kin, params, z)[1]

    def _linearise(self, body, kin, params, z):
        """Residual (when ``z`` is given) and Jacobian of one frame, sharing the prediction's work."""
        k, n = self.segment, body.ncoords
        Rk = kin.R[k]
        x = kin.p[k] + Rk @ params[0:3]
        (Jq,) = point_jacobian(body, kin, k, x)
        R_pred = Rk @ rot.exp(params[3:6])
        q_pred = rot.quat_from_matrix(R_pred)
        r = None
        if z is None:
            Jinv = np.eye(3)
        else:
            z = np.asarray(z, dtype=float)
            r_rot = om.residual(z[3:], q_pred)
            r = np.concatenate([z[:3] - x, r_rot])
            Jinv = rot.left_jacobian_inv(r_rot)
        Hq = np.zeros((6, n))
        Hq[:3] = Jq
        chain = body.chain_coords[k]
        Hq[3:, chain] = Jinv @ R_pred.T @ kin.h[chain].T
        Ho = np.zeros((6, body.nsegments * 3))
        Ho[:3] = offset_jacobian(body, kin, k)
        Hp = np.zeros((6, 6))
        Hp[:3, :3] = Rk
        Hp[3:, 3:] = Jinv @ rot.right_jacobian(params[3:6])
        return r, Jacobian(q=Hq, offset=Ho, params=Hp)

    @classmethod
    def evaluate_many(cls, sensors, body, state, kin, params, zs):
        rs, Hq, Ho, own = [], [], [], []
        for s, p, z in zip(sensors, params, zs):
            r, J = s._linearise(body, kin, p, z)
            rs.append(r)
            Hq.append(J.q)
            Ho.append(J.offset)
            own.append(J.params)
        return np.concatenate(rs), {"q": np.concatenate(Hq), "qd": None, "qdd": None,
                                    "offset": np.concatenate(Ho)}, own

    @classmethod
    def from_spec(cls, table, body, w):
        check_fields(cls, table, w)
        pm, ps = param_block(table, w, "position", 3, None)
        rm, rs = param_block(table, w, "rotation", 3, [0.0, 0.0, 0.0])
        noise = table.get("noise")
        if not isinstance(noise, dict):
            raise w.err("noise", "a pose sensor needs noise = { position = <m>, rotation = <rad> }")
        wn = type(w)(w.source, f"{w.path}.noise")
        for key in noise:
            if key not in ("position", "rotation"):
                raise wn.err(key, "unknown field (expected position, rotation)")
        sp = number(wn, noise, "position", positive=True)
        sr = number(wn, noise, "rotation", positive=True)
        if sp is None or sr is None:
            raise w.err("noise", "needs both position and rotation stds")
        return cls(segment=segment_of(table, body, w), mean=np.concatenate([pm, rm]), std=np.concatenate([ps, rs]),
                   noise=np.array([sp] * 3 + [sr] * 3), **common(table, w))
