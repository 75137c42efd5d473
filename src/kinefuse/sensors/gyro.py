"""Gyroscope: reading ``x y z`` = ``R_sᵀ R_kᵀ ω_k + bias`` (rad/s), ``R_s = exp(rotation)``."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..model import rotations as rot
from .base import (Jacobian, Sensor, check_fields, common, param_block, reject_position_std, scalar_noise,
                   segment_of)


@dataclass(eq=False)
class Gyro(Sensor):
    kind = "gyro"
    components = ("x", "y", "z")
    param_names = ("rotation.x", "rotation.y", "rotation.z", "bias.x", "bias.y", "bias.z")
    blocks = ("q", "qd", "params")
    spec_fields = frozenset({"position", "position_std", "rotation", "rotation_std", "bias", "bias_std"})

    def predict(self, body, kin, params):
        k = self.segment
        w_seg = rot.tmatvec(kin.R[..., k, :, :], kin.w[..., k, :])
        return rot.tmatvec(rot.exp(params[..., 0:3]), w_seg) + params[..., 3:6]

    def jacobian(self, body, state, kin, params, z=None):
        # ∂ω_k/∂θ_j = h'_j + h_j × ω_k and ∂(R_kᵀ v)/∂θ_j = -R_kᵀ (h_j × v) give R_sᵀ R_kᵀ h'_j.
        k, n = self.segment, body.ncoords
        Rs = rot.exp(params[0:3])
        M = Rs.T @ kin.R[k].T
        chain = body.chain_coords[k]
        Hq, Hqd = np.zeros((3, n)), np.zeros((3, n))
        Hq[:, chain] = M @ kin.hd[chain].T
        Hqd[:, chain] = M @ kin.h[chain].T
        y = M @ kin.w[k]
        Hp = np.concatenate([rot.hat(y) @ rot.right_jacobian(params[0:3]), np.eye(3)], 1)
        return Jacobian(q=Hq, qd=Hqd, params=Hp)

    @classmethod
    def from_spec(cls, table, body, w):
        check_fields(cls, table, w)
        reject_position_std(cls, table, w)
        rm, rs = param_block(table, w, "rotation", 3, [0.0, 0.0, 0.0])
        bm, bs = param_block(table, w, "bias", 3, [0.0, 0.0, 0.0])
        return cls(segment=segment_of(table, body, w), mean=np.concatenate([rm, bm]),
                   std=np.concatenate([rs, bs]), noise=scalar_noise(table, w, 3), **common(table, w))
