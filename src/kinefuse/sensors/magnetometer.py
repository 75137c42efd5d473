"""Magnetometer: reading ``x y z`` = ``gain · R_sᵀ R_kᵀ m + bias``, ``m`` the model's magnetic field (world frame).

``R_s = exp(rotation)``. ``bias`` (default 0, ``bias_std`` 0: not estimated) is a hard-iron offset in the
sensor frame, in the unit of ``m``; ``gain`` (default 1, ``gain_std`` 0: not estimated) scales the field the
sensor sees (an isotropic soft-iron and scale error: uncalibrated magnetometers read one field with norms that
differ by tens of percent). Both are kinefuse extensions (FORMATS names ``bias`` for the gyroscope and the
accelerometer, ``gain`` for the goniometer); their states are ``<sensor>.bias.x|y|z`` and ``<sensor>.gain``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..model import rotations as rot
from .base import (Jacobian, Sensor, check_fields, common, param_block, reject_position_std, scalar_noise,
                   scalar_param, segment_of)


@dataclass(eq=False)
class Magnetometer(Sensor):
    kind = "magnetometer"
    components = ("x", "y", "z")
    param_names = ("rotation.x", "rotation.y", "rotation.z", "bias.x", "bias.y", "bias.z", "gain")
    blocks = ("q", "params")
    spec_fields = frozenset({"position", "position_std", "rotation", "rotation_std", "bias", "bias_std", "gain",
                             "gain_std"})

    def predict(self, body, kin, params):
        m = rot.tmatvec(kin.R[..., self.segment, :, :], body.magnetic_field)
        return params[..., 6:7] * rot.tmatvec(rot.exp(params[..., 0:3]), m) + params[..., 3:6]

    def jacobian(self, body, state, kin, params, z=None):
        k, n = self.segment, body.ncoords
        g = params[6]
        M = rot.exp(params[0:3]).T @ kin.R[k].T
        chain = body.chain_coords[k]
        Hq = np.zeros((3, n))
        Hq[:, chain] = -g * M @ rot.cross(kin.h[chain], body.magnetic_field).T
        y = M @ body.magnetic_field
        Hp = np.concatenate([g * rot.hat(y) @ rot.right_jacobian(params[0:3]), np.eye(3), y[:, None]], 1)
        return Jacobian(q=Hq, params=Hp)

    @classmethod
    def from_spec(cls, table, body, w):
        check_fields(cls, table, w)
        if body.magnetic_field is None:
            raise w.err("type", "a magnetometer needs the field of the earth: set [model] magnetic_field")
        reject_position_std(cls, table, w)
        rm, rs = param_block(table, w, "rotation", 3, [0.0, 0.0, 0.0])
        bm, bs = param_block(table, w, "bias", 3, [0.0, 0.0, 0.0])
        gm, gs = scalar_param(table, w, "gain", 1.0)
        return cls(segment=segment_of(table, body, w), mean=np.concatenate([rm, bm, gm]),
                   std=np.concatenate([rs, bs, gs]), noise=scalar_noise(table, w, 3), **common(table, w))
