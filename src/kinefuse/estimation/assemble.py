"""One frame's residuals and Jacobian blocks, stacked over its sensors in state coordinates.

Sensors of one type are evaluated together (``Sensor.evaluate_many``); each sensor's blocks are placed in
the columns of the coordinates ``[θ, θ', θ'']`` and of the estimated parameters ``p`` (joint offsets, then
sensor parameters, as in :class:`.layout.ParamIndex`). Nothing is whitened here.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..model.body import Body
from ..model.kinematics import Kinematics
from ..sensors.base import FrameState, Sensor
from .layout import ParamIndex


@dataclass(frozen=True, eq=False)
class StackPlan:
    """Where one frame's readings go in ``(r, H_x, H_p)``: what :func:`stack` needs of ``present`` that does not
    change with the state (built once per frame, used by every evaluation of its LM)."""

    present: tuple[int, ...]  # the sensors, in row order
    m: int  # residual rows
    # per sensor type: (type, its sensors' indices, their rows, ((member, rows, own idx, p idx) of those with
    # estimated parameters), the same flattened: one entry per element of H_p they set, as index arrays
    # (row of r, column of H_p, member, row within the member's block, column of its own block))
    groups: tuple[tuple[type, tuple[int, ...], np.ndarray, tuple[tuple[int, slice, np.ndarray, np.ndarray], ...],
                        tuple[np.ndarray, ...]], ...]


def stack_plan(sensors: tuple[Sensor, ...], params: ParamIndex, present: list[int]) -> StackPlan:
    own_of = {i: (own, pidx) for i, own, pidx in params.sensor_slices}
    groups: dict[type, list] = {}
    start = 0
    for i in present:
        d = sensors[i].tangent_dim
        groups.setdefault(type(sensors[i]), []).append((i, slice(start, start + d)))
        start += d
    out = []
    for cls, members in groups.items():
        rows = np.concatenate([np.arange(sl.start, sl.stop) for _, sl in members])
        owned = tuple((b, sl) + own_of[i] for b, (i, sl) in enumerate(members) if i in own_of)
        flat = [(sl.start + j, pc, b, j, oc) for b, sl, o, pidx in owned for j in range(sl.stop - sl.start)
                for oc, pc in zip(o, pidx)]
        out.append((cls, tuple(i for i, _ in members), rows, owned,
                    tuple(np.array(c, dtype=np.intp) for c in zip(*flat)) if flat else ()))
    return StackPlan(tuple(present), start, tuple(out))


def stack(body: Body, sensors: tuple[Sensor, ...], params: ParamIndex, present: list[tuple[int, np.ndarray]],
          sensor_params: list[np.ndarray], state: FrameState, kin: Kinematics, with_params: bool = True,
          plan: StackPlan | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(r, H_x, H_p)``: residuals (m,), ``∂/∂[θ, θ', θ'']`` (m x 3n) and ``∂/∂p`` (m x m_p) of the readings
    ``present`` (sensor index, reading), in that order. ``plan``: :func:`stack_plan` of ``present``'s sensors
    (built here if not given)."""
    if plan is None:
        plan = stack_plan(sensors, params, [i for i, _ in present])
    n, m_o = body.ncoords, len(params.offset_flat)
    zs = dict(present) if len(plan.groups) > 1 else None
    r = np.empty(plan.m)
    Hx = np.zeros((plan.m, 3 * n))
    Hp = np.zeros((plan.m, len(params.names)))
    for cls, idx, rows, owned, flat in plan.groups:
        z = [zs[i] for i in idx] if zs is not None else [z for _, z in present]
        rg, blocks, own = cls.evaluate_many([sensors[i] for i in idx], body, state, kin,
                                            [sensor_params[i] for i in idx], z)
        r[rows] = rg
        for b, blk in enumerate(("q", "qd", "qdd")):
            if blocks[blk] is not None:
                Hx[rows, b * n : (b + 1) * n] = blocks[blk]
        if with_params and len(params.names):
            if blocks["offset"] is not None and m_o:
                Hp[rows, :m_o] = blocks["offset"][:, params.offset_flat]
            if isinstance(own, np.ndarray):  # every member's own block, of one shape: one gather
                if flat:
                    rr, cc, bb, jj, oo = flat
                    Hp[rr, cc] = own[bb, jj, oo]
            else:
                for b, sl, o, pidx in owned:
                    if own[b] is not None:
                        Hp[sl, pidx] = own[b][:, o]
    return r, Hx, Hp
