"""One frame's residuals and Jacobian blocks, stacked over its sensors in state coordinates.

Sensors of one type are evaluated together (``Sensor.evaluate_many``); each sensor's blocks are placed in
the columns of the coordinates ``[θ, θ', θ'']`` and of the estimated parameters ``p`` (joint offsets, then
sensor parameters, as in :class:`.layout.ParamIndex`). Nothing is whitened here.
"""

from __future__ import annotations

import numpy as np

from ..model.body import Body
from ..model.kinematics import Kinematics
from ..sensors.base import FrameState, Sensor
from .layout import ParamIndex


def stack(body: Body, sensors: tuple[Sensor, ...], params: ParamIndex, present: list[tuple[int, np.ndarray]],
          sensor_params: list[np.ndarray], state: FrameState, kin: Kinematics, with_params: bool = True
          ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(r, H_x, H_p)``: residuals (m,), ``∂/∂[θ, θ', θ'']`` (m x 3n) and ``∂/∂p`` (m x m_p) of the readings
    ``present`` (sensor index, reading), in that order."""
    n, m_o = body.ncoords, len(params.offset_flat)
    own_of = {i: (own, pidx) for i, own, pidx in params.sensor_slices}
    groups: dict[type, list] = {}
    start = 0
    for i, z in present:
        d = sensors[i].tangent_dim
        groups.setdefault(type(sensors[i]), []).append((i, z, slice(start, start + d)))
        start += d
    r = np.empty(start)
    Hx = np.zeros((start, 3 * n))
    Hp = np.zeros((start, len(params.names)))
    for cls, members in groups.items():
        idx = [i for i, _, _ in members]
        rows = np.concatenate([np.arange(sl.start, sl.stop) for _, _, sl in members])
        rg, blocks, own = cls.evaluate_many([sensors[i] for i in idx], body, state, kin,
                                            [sensor_params[i] for i in idx], [z for _, z, _ in members])
        r[rows] = rg
        for b, blk in enumerate(("q", "qd", "qdd")):
            if blocks[blk] is not None:
                Hx[rows, b * n : (b + 1) * n] = blocks[blk]
        if with_params and len(params.names):
            if blocks["offset"] is not None and m_o:
                Hp[rows, :m_o] = blocks["offset"][:, params.offset_flat]
            for (i, _, sl), Jp in zip(members, own):
                if i in own_of and Jp is not None:
                    o, pidx = own_of[i]
                    Hp[sl, pidx] = Jp[:, o]
    return r, Hx, Hp
