"""Fused IMU orientation: reading ``qw qx qy qz`` = ``Rv(heading) ⊗ q_k ⊗ exp(rotation)``.

``Rv`` is a rotation about the vertical (opposite to gravity; Z by default): the reading is the sensor frame
in the IMU's own earth frame, whose heading differs from the world's. The residual is the rotation vector of
``conj(q_pred) ⊗ q_meas`` (3 components; the sign of the reading is arbitrary).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..model import rotations as rot
from . import _orientation_math as om
from .base import (Jacobian, Sensor, check_fields, common, param_block, reject_position_std, scalar_noise,
                   scalar_param, segment_of)


@dataclass(eq=False)
class Orientation(Sensor):
    kind = "orientation"
    components = ("qw", "qx", "qy", "qz")
    param_names = ("rotation.x", "rotation.y", "rotation.z", "heading")
    blocks = ("q", "params")
    spec_fields = frozenset({"position", "position_std", "rotation", "rotation_std", "heading", "heading_std"})

    def _heading(self, body, params):
        return rot.exp(params[..., 3:4] * body.up)

    def predict(self, body, kin, params):
        R = self._heading(body, params) @ kin.R[..., self.segment, :, :] @ rot.exp(params[..., 0:3])
        return rot.quat_from_matrix(R)

    def residual(self, z, pred):
        return om.residual(np.asarray(z, dtype=float), pred)

    def add_noise(self, pred, e):
        return om.add_noise(pred, e)

    def jacobian(self, body, state, kin, params, z=None):
        k, n = self.segment, body.ncoords
        Rv = self._heading(body, params)
        q_pred = self.predict(body, kin, params)
        Jinv, R_pred = om.tangent_map(q_pred, z)
        chain = body.chain_coords[k]
        Hq = np.zeros((3, n))
        Hq[:, chain] = Jinv @ R_pred.T @ Rv @ kin.h[chain].T
        Hp = np.concatenate([Jinv @ rot.right_jacobian(params[0:3]), (Jinv @ R_pred.T @ body.up)[:, None]], 1)
        return Jacobian(q=Hq, params=Hp)

    @classmethod
    def from_spec(cls, table, body, w):
        check_fields(cls, table, w)
        reject_position_std(cls, table, w)
        rm, rs = param_block(table, w, "rotation", 3, [0.0, 0.0, 0.0])
        hm, hs = scalar_param(table, w, "heading", 0.0)
        return cls(segment=segment_of(table, body, w), mean=np.concatenate([rm, hm]),
                   std=np.concatenate([rs, hs]), noise=scalar_noise(table, w, 3), **common(table, w))
