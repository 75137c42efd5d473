"""Goniometer: reading ``angle`` = ``gain · θ + bias``, ``θ`` the named coordinate of a joint."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .base import Jacobian, Sensor, check_fields, common, scalar_noise, scalar_param


@dataclass(eq=False)
class Goniometer(Sensor):
    kind = "goniometer"
    components = ("angle",)
    param_names = ("gain", "bias")
    blocks = ("q", "params")
    spec_fields = frozenset({"joint", "coord", "gain", "gain_std", "bias", "bias_std"})

    @property
    def coord(self) -> int:
        return self.extra["coord"]

    def predict(self, body, kin, params):
        return params[..., 0:1] * kin.q[..., self.coord : self.coord + 1] + params[..., 1:2]

    def jacobian(self, body, state, kin, params, z=None):
        Hq = np.zeros((1, body.ncoords))
        Hq[0, self.coord] = params[0]
        return Jacobian(q=Hq, params=np.array([[state.q[self.coord], 1.0]]))

    @classmethod
    def evaluate_many(cls, sensors, body, state, kin, params, zs):
        """All goniometers of a frame at once (one row each): the values of :meth:`predict` and
        :meth:`jacobian`, without a Python loop over the sensors."""
        coord = np.array([s.coord for s in sensors], dtype=np.intp)
        gb = np.array(params)  # (M, 2): gain, bias
        q = state.q[coord]
        r = np.array(zs).reshape(-1) - (gb[:, 0] * q + gb[:, 1])
        Hq = np.zeros((len(sensors), body.ncoords))
        Hq[np.arange(len(sensors)), coord] = gb[:, 0]
        own = np.stack([q, np.ones_like(q)], -1)[:, None, :]  # (M, 1, 2)
        return r, {"q": Hq, "qd": None, "qdd": None, "offset": None}, own

    @classmethod
    def from_spec(cls, table, body, w):
        check_fields(cls, table, w, segment_required=False)
        joint = table.get("joint")
        coord = table.get("coord")
        if not isinstance(joint, str):
            raise w.err("joint", "is required (the segment whose joint the goniometer spans)")
        if not isinstance(coord, str):
            raise w.err("coord", "is required (the name of the coordinate it reads)")
        try:
            k = body.segment_index(joint)
        except KeyError:
            raise w.err("joint", f"unknown segment {joint!r}") from None
        coords = body.segments[k].joint.coords
        if coord not in coords:
            raise w.err("coord", f"segment {joint!r} has no coordinate {coord!r} (it has {', '.join(coords) or 'none'})")
        gm, gs = scalar_param(table, w, "gain", 1.0)
        bm, bs = scalar_param(table, w, "bias", 0.0)
        return cls(segment=k, mean=np.concatenate([gm, bm]), std=np.concatenate([gs, bs]),
                   noise=scalar_noise(table, w, 1), extra={"coord": body.coord_index(f"{joint}.{coord}")},
                   **common(table, w))
