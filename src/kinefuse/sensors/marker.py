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
    def evaluate_many(cls, sensors, body, state, kin, params, zs):
        """All markers of a frame at once with index arrays (no Python loop over markers)."""
        seg = np.array([s.segment for s in sensors])
        pos = np.array(params)[:, 0:3]
        Rk = kin.R[seg]  # (M, 3, 3)
        x = kin.p[seg] + np.einsum("mij,mj->mi", Rk, pos)
        r = (np.array(zs) - x).reshape(-1)
        # ∂x/∂θ_j = h_j × (x − c_j) + u_j on the marker's chain, as (M, 3, n): component by component
        rel = x[:, :, None] - kin.p[body.coord_segment].T[None]  # (M, 3, n)
        h, u = kin.h.T, kin.u.T  # (3, n)
        J = np.empty_like(rel)
        J[:, 0] = h[1] * rel[:, 2] - h[2] * rel[:, 1] + u[0]
        J[:, 1] = h[2] * rel[:, 0] - h[0] * rel[:, 2] + u[1]
        J[:, 2] = h[0] * rel[:, 1] - h[1] * rel[:, 0] + u[2]
        J *= body.chain_coords[seg][:, None, :]
        Hq = J.reshape(-1, body.ncoords)
        S = body.nsegments
        parents = body.parent_index
        Rpar = kin.R[np.maximum(parents, 0)]  # (S, 3, 3), the identity for the roots
        Rpar[parents < 0] = np.eye(3)
        Ho = body.chain_segments[seg][:, None, :, None] * np.swapaxes(Rpar, 0, 1)[None]  # (M, 3, S, 3)
        return r, {"q": Hq, "qd": None, "qdd": None, "offset": Ho.reshape(-1, 3 * S)}, Rk

    @classmethod
    def from_spec(cls, table, body, w):
        check_fields(cls, table, w)
        mean, std = param_block(table, w, "position", 3, None)
        return cls(segment=segment_of(table, body, w), mean=mean, std=std, noise=scalar_noise(table, w, 3),
                   **common(table, w))
