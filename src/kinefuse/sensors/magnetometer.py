"""Magnetometer: reading ``x y z`` = ``gain · R_sᵀ R_kᵀ m + bias``, ``m`` the model's magnetic field (world frame).

``R_s = exp(rotation)``. ``bias`` (default 0, ``bias_std`` 0: not estimated) is a hard-iron offset in the
sensor frame, in the unit of ``m``; ``gain`` (default 1, ``gain_std`` 0: not estimated) scales the field the
sensor sees (an isotropic soft-iron and scale error: uncalibrated magnetometers read one field with norms that
differ by tens of percent). Both are kinefuse extensions (FORMATS names ``bias`` for the gyroscope and the
accelerometer, ``gain`` for the goniometer); their states are ``<sensor>.bias.x|y|z`` and ``<sensor>.gain``.

Magnetic disturbances (iron nearby, a table, a motor) bend the field a magnetometer sees for seconds at a
time. Their errors are neither white nor small, and fused they turn the segment's heading and spoil its
calibration for good (ring_chain's first seconds, docs/imu.md). Two optional tolerances (kinefuse extensions,
off by default) leave such readings out. The reading is taken to the world frame at the predicted orientation,
``w = R_k R_s (z - bias) / gain``, and it is disturbed when

- ``norm_tolerance`` (relative) is set and ``| |w| - |m| | > norm_tolerance · |m|``, or
- ``dip_tolerance`` (rad) is set and the angle between ``w`` and the vertical differs from that between ``m``
  and the vertical by more than ``dip_tolerance``.

Neither test depends on the heading, which is what the magnetometer is there to tell. The tolerances are
absolute, not scaled by the noise: set them well above the noise's effect (a reading's dip scatters by about
``noise / |m|`` rad) and above the error of the prior ``rotation`` about horizontal axes, which tilts ``w``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..model import rotations as rot
from ..model.spec import number
from .base import (Jacobian, Sensor, check_fields, common, param_block, reject_position_std, scalar_noise,
                   scalar_param, segment_of)


@dataclass(eq=False)
class Magnetometer(Sensor):
    kind = "magnetometer"
    components = ("x", "y", "z")
    param_names = ("rotation.x", "rotation.y", "rotation.z", "bias.x", "bias.y", "bias.z", "gain")
    blocks = ("q", "params")
    spec_fields = frozenset({"position", "position_std", "rotation", "rotation_std", "bias", "bias_std", "gain",
                             "gain_std", "norm_tolerance", "dip_tolerance"})
    norm_tolerance: float | None = None
    dip_tolerance: float | None = None

    @property
    def screens_readings(self) -> bool:
        return self.norm_tolerance is not None or self.dip_tolerance is not None

    def disturbed(self, body, kin, params, z):
        if not self.screens_readings or params[6] <= 0:
            return False
        m = body.magnetic_field
        w = kin.R[self.segment] @ (rot.exp(params[0:3]) @ ((np.asarray(z, float) - params[3:6]) / params[6]))
        nm, nw = float(np.linalg.norm(m)), float(np.linalg.norm(w))
        if self.norm_tolerance is not None and abs(nw - nm) > self.norm_tolerance * nm:
            return True
        if self.dip_tolerance is not None and nw > 0:
            dip_w = np.arccos(np.clip(w @ body.up / nw, -1.0, 1.0))
            dip_m = np.arccos(np.clip(m @ body.up / nm, -1.0, 1.0))
            return bool(abs(dip_w - dip_m) > self.dip_tolerance)
        return False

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
        if gm[0] <= 0:
            raise w.err("gain", f"must be > 0, got {gm[0]!r}")
        return cls(segment=segment_of(table, body, w), mean=np.concatenate([rm, bm, gm]),
                   std=np.concatenate([rs, bs, gs]), noise=scalar_noise(table, w, 3),
                   norm_tolerance=number(table=table, w=w, key="norm_tolerance", positive=True),
                   dip_tolerance=number(table=table, w=w, key="dip_tolerance", positive=True), **common(table, w))
