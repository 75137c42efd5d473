"""Marker: a point fixed on a segment. Reading ``x y z`` = ``p_k + R_k s`` (``s`` = position)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..model import rotations as rot
from ..model.kinematics import offset_jacobian, point, point_jacobian
from .base import Jacobian, Sensor, check_fields, common, param_block, scalar_noise, segment_of


@dataclass(eq=False)
class Marker(Sensor):
    kind = "marker"
    components = ("x", "y", "z")
    param_names = ("position.x", "position.y", "position.z")
    blocks = ("q", "offset", "params")
    spec_fields = frozenset({"position", "position_std"})

    def predict(self, body, kin, params):
        return point(kin, self.segment, params[..., 0:3])[0]

    def jacobian(self, body, state, kin, params, z=None):
        k = self.segment
        x = kin.p[k] + rot.matvec(kin.R[k], params[0:3])
        (Jq,) = point_jacobian(body, kin, k, x)
        return Jacobian(q=Jq, offset=offset_jacobian(body, kin, k), params=kin.R[k].copy())

    @classmethod
    def from_spec(cls, table, body, w):
        check_fields(cls, table, w)
        mean, std = param_block(table, w, "position", 3, None)
        return cls(segment=segment_of(table, body, w), mean=mean, std=std, noise=scalar_noise(table, w, 3),
                   **common(table, w))
