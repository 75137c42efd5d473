"""Accelerometer: reading ``x y z`` = ``R_sᵀ R_kᵀ (a − g) + bias`` (m/s²).

``a`` is the second time derivative of the sensor's world position ``p_k + R_k s``, ``g`` the model's
gravity, ``R_s = exp(rotation)``. Its Jacobian uses ``∂ẍ/∂θ = d²/dt² ∂x/∂θ``, ``∂ẍ/∂θ' = 2 d/dt ∂x/∂θ`` and
``∂ẍ/∂θ'' = ∂x/∂θ`` (see ``kinefuse.model.kinematics``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..model import rotations as rot
from ..model.kinematics import offset_jacobian, point, point_jacobian
from .base import Jacobian, Sensor, check_fields, common, param_block, scalar_noise, segment_of


@dataclass(eq=False)
class Accel(Sensor):
    kind = "accel"
    components = ("x", "y", "z")
    param_names = ("position.x", "position.y", "position.z", "rotation.x", "rotation.y", "rotation.z",
                   "bias.x", "bias.y", "bias.z")
    blocks = ("q", "qd", "qdd", "offset", "params")
    spec_fields = frozenset({"position", "position_std", "rotation", "rotation_std", "bias", "bias_std"})

    def predict(self, body, kin, params):
        k = self.segment
        acc = point(kin, k, params[..., 0:3])[2] - body.gravity
        return rot.tmatvec(rot.exp(params[..., 3:6]), rot.tmatvec(kin.R[..., k, :, :], acc)) + params[..., 6:9]

    def jacobian(self, body, state, kin, params, z=None):
        k = self.segment
        s = params[0:3]
        x, xd, xdd = point(kin, k, s)
        J, Jd, Jdd = point_jacobian(body, kin, k, x, xd, xdd)
        M = rot.exp(params[3:6]).T @ kin.R[k].T
        f = xdd - body.gravity
        chain = body.chain_coords[k]
        Hq = M @ Jdd
        Hq[:, chain] -= M @ rot.cross(kin.h[chain], f).T
        W = rot.hat(kin.w[k])
        Hp = np.concatenate(
            [M @ (rot.hat(kin.dw[k]) + W @ W) @ kin.R[k], rot.hat(M @ f) @ rot.right_jacobian(params[3:6]),
             np.eye(3)], 1)
        return Jacobian(q=Hq, qd=2 * M @ Jd, qdd=M @ J, offset=M @ offset_jacobian(body, kin, k, order=2), params=Hp)

    @classmethod
    def from_spec(cls, table, body, w):
        check_fields(cls, table, w)
        pm, ps = param_block(table, w, "position", 3, [0.0, 0.0, 0.0])
        rm, rs = param_block(table, w, "rotation", 3, [0.0, 0.0, 0.0])
        bm, bs = param_block(table, w, "bias", 3, [0.0, 0.0, 0.0])
        return cls(segment=segment_of(table, body, w), mean=np.concatenate([pm, rm, bm]),
                   std=np.concatenate([ps, rs, bs]), noise=scalar_noise(table, w, 3), **common(table, w))
