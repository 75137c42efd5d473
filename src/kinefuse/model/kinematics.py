"""Forward kinematics (paper eqs. 9-12) with velocities, accelerations and the Jacobian columns.

``forward(body, q, qd, qdd, offsets)`` works on one frame (``q`` of shape ``(n,)``) or on many (``(T, n)``,
time on axis 0), with the same code. For each segment ``k`` with parent ``l`` (world quantities):

- ``R_k = R_l F_k J_k(θ_k)``, ``p_k = p_l + R_l (o_k + t_k)``  (``t_k``: free-joint translation, else 0;
  a custom joint's translation ``t(θ)`` is along its joint frame: ``p_k = p_l + R_l o_k + R_l F_k t(θ)``)
- ``ω_k = ω_l + R_P S_k θ'_k`` with ``R_P = R_l F_k`` the joint frame, ``S_k`` the joint's motion axes
- ``α_k = α_l + R_P (S_k θ''_k + S'_k θ'_k) + ω_l × (R_P S_k θ'_k)``
- ``v_k = v_l + ω_l × d + R_l t'``, ``a_k = a_l + α_l × d + ω_l × (ω_l × d) + 2 ω_l × R_l t' + R_l t''``,
  ``d = R_l (o_k + t_k)``.

With ``columns=True`` it also returns, for every coordinate ``j``, its world rotation axis ``h_j``
(``∂R_k/∂θ_j = [h_j]x R_k`` for every segment ``k`` it moves) and translation column ``u_j`` (free joints),
each with two time derivatives. These give every sensor Jacobian in closed form: a point ``x`` on segment
``k`` has ``∂x/∂θ_j = h_j × (x − c_j) + u_j`` (``c_j`` the joint centre), ``∂ẋ/∂θ_j = d/dt ∂x/∂θ_j``,
``∂ẍ/∂θ_j = d²/dt² ∂x/∂θ_j``, ``∂ẍ/∂θ'_j = 2 d/dt ∂x/∂θ_j`` and ``∂ω_k/∂θ_j = h'_j + h_j × ω_k``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import rotations as rot
from .body import Body
from .jointplan import local_jets, mv, stack

_I3 = np.eye(3)
_I3.setflags(write=False)


@dataclass(frozen=True, eq=False)
class Kinematics:
    """World-frame kinematics of every segment; leading axes as the input coordinates'. From
    ``forward(..., rates=False)`` the rates (``v``, ``a``, ``w``, ``dw``, ``qd``, ``qdd`` and the columns'
    derivatives) are None."""

    R: np.ndarray  # (..., S, 3, 3) R_world_segment
    p: np.ndarray  # (..., S, 3) segment origin (joint centre)
    v: np.ndarray | None  # (..., S, 3) velocity of the origin
    a: np.ndarray | None  # (..., S, 3) acceleration of the origin
    w: np.ndarray | None  # (..., S, 3) angular velocity
    dw: np.ndarray | None  # (..., S, 3) angular acceleration
    q: np.ndarray  # (..., n) the coordinates, rates and accelerations it was computed from
    qd: np.ndarray | None
    qdd: np.ndarray | None
    # Jacobian columns, or None when not requested: (..., n, 3) each
    h: np.ndarray | None = None
    hd: np.ndarray | None = None
    hdd: np.ndarray | None = None
    u: np.ndarray | None = None
    ud: np.ndarray | None = None
    udd: np.ndarray | None = None


#: Evaluate the joints through their :class:`.jointplan.JointPlan` (vectorised across joints); ``False``: one
#: joint at a time with :meth:`.joints.Joint.jet` (the reference the tests compare the plan with).
USE_JOINT_PLAN = True


def forward(
    body: Body,
    q: np.ndarray,
    qd: np.ndarray | None = None,
    qdd: np.ndarray | None = None,
    offsets: np.ndarray | None = None,
    columns: bool = False,
    rates: bool = True,
) -> Kinematics:
    """Forward kinematics of ``body`` at coordinates ``q`` (``(..., n)``), rates ``qd`` and ``qdd``.

    ``offsets``: joint offsets ``(..., S, 3)`` (default: the body's prior means). ``rates=False``: positions
    and rotations only (with ``columns``, ``h`` and ``u`` only); ``v``, ``a``, ``w``, ``dw`` and the columns'
    time derivatives are None, and ``qd``, ``qdd`` are not read. The values computed are those of the full call.

    The joints are evaluated all at once (:func:`.jointplan.local_jets`). Only the rotations ``R_k`` are then
    composed segment by segment; every other quantity is a sum over the chain of per-segment terms
    (``p_k = p_l + d_k``, ``ω_k = ω_l + R_P S θ'``, ...) that are computed for all segments at once and summed
    down the tree by one product with the 0/1 chain matrix (level by level where the input is not finite).
    """
    q = np.asarray(q, dtype=float)
    qd = np.zeros_like(q) if qd is None else np.asarray(qd, dtype=float)
    qdd = np.zeros_like(q) if qdd is None else np.asarray(qdd, dtype=float)
    offsets = body.offsets if offsets is None else np.asarray(offsets, dtype=float)
    if qd.shape != q.shape or qdd.shape != q.shape:
        q, qd, qdd = np.broadcast_arrays(q, qd, qdd)
    # A NaN or an infinity in the input must reach only the segments it moves, as in the recursion; the plan's
    # and the chain's 0/1 matrix products would spread it to every segment (0 * nan), so such input takes the
    # joint-by-joint path and sums down the tree level by level.
    finite = math.isfinite(q.sum() + qd.sum() + qdd.sum() + offsets.sum())
    st = _statics(body)
    L = local_jets(body, q, qd, qdd, columns, general=not (USE_JOINT_PLAN and finite), rates=rates)
    return _assemble(body, st, L, q, qd, qdd, offsets, columns, exact=not finite, rates=rates)


def _assemble(body: Body, st: "_Statics", L, q, qd, qdd, offsets, columns: bool, exact: bool,
              rates: bool = True) -> Kinematics:
    batch = q.shape[:-1]
    # rotations, segment by segment: R_k = R_l F_k J_k, R_P = R_l F_k
    I3 = _I3 if not batch else np.broadcast_to(_I3, batch + (3, 3))
    Rs, RPs, Rls = [], [], []
    frame_R, ident = body.frame_R, st.frame_identity
    LJ = list(L.J) if not batch else [L.J[..., k, :, :] for k in range(len(st.parents))]
    for k, l in enumerate(st.parents):
        Rl = I3 if l < 0 else Rs[l]
        RP = Rl if ident[k] else Rl @ frame_R[k]
        Rs.append(RP @ LJ[k])
        RPs.append(RP)
        Rls.append(Rl)
    R, RP, Rl = stack(Rs, -3), stack(RPs, -3), stack(Rls, -3)
    # the translation's frame: the parent's for a free joint, the joint frame for a custom one
    if st.free:
        RT = RP.copy()
        RT[..., st.free, :, :] = Rl[..., st.free, :, :]
    else:
        RT = RP
    tree = (lambda x: _level_sum(st, x)) if exact else (lambda x: st.chain @ x)
    d = mv(Rl, offsets)
    if not rates:
        if st.any_translation:
            d = d + mv(RT, L.tv[..., 0, :, :])
        p = tree(d)
        if not columns:
            return Kinematics(R, p, None, None, None, None, q, None, None)
        h, u = _split(_mv_stack(_column_frames(body, st, RP, Rl), L.rows[..., [0, 3], :, :]))
        return Kinematics(R, p, None, None, None, None, q, None, None, h=h, u=u)
    if st.any_translation:
        t_w, td, tdd = _split(_mv_stack(RT, L.tv))
        d = d + t_w
    w_rel, dw_rel = _split(_mv_stack(RP, L.wv))
    p = tree(d)
    w = tree(w_rel)
    wl = _parents(st, w)
    Wl = _hat(wl)
    if st.any_translation:
        wl_d, wl_w, wl_td = _split(_mv_stack(Wl, stack([d, w_rel, td], -3)))
        v = tree(wl_d + td)
    else:
        wl_d, wl_w = _split(_mv_stack(Wl, stack([d, w_rel], -3)))
        v = tree(wl_d)
    dw = tree(dw_rel + wl_w)
    dwl = _parents(st, dw)
    Al = _hat(dwl) + Wl @ Wl  # [α_l]x + [ω_l]x²
    ainc = mv(Al, d)
    if st.any_translation:
        ainc = ainc + 2 * wl_td + tdd
    a = tree(ainc)
    if columns:
        return Kinematics(R, p, v, a, w, dw, q, qd, qdd, *_columns(body, st, L, RP, Rl, Wl, Al))
    return Kinematics(R, p, v, a, w, dw, q, qd, qdd)


@dataclass(frozen=True, eq=False)
class _Statics:
    parents: tuple[int, ...]
    parent_ext: np.ndarray  # (S,) parent index, -1 (an appended zero row) for roots
    frame_identity: tuple[bool, ...]  # exp(frame) is exactly the identity
    free: list[int]  # segments with a free joint
    free_coords: np.ndarray  # the translational coordinates of the free joints
    free_coord_segment: np.ndarray  # their segments
    any_translation: bool  # a free joint or a custom joint with translations
    chain: np.ndarray  # (S, S) 0/1: [k, m] m is k or an ancestor of k
    levels: tuple[tuple[np.ndarray, np.ndarray], ...]  # (segments, their parents) at depth 1, 2, ...


def _statics(body: Body) -> _Statics:
    st = body.__dict__.get("_kinematics_statics")
    if st is None:
        parents = tuple(s.parent for s in body.segments)
        depth: list[int] = []
        for l in parents:
            depth.append(0 if l < 0 else depth[l] + 1)
        levels = tuple(
            (np.array([k for k, dk in enumerate(depth) if dk == lev], dtype=np.intp),
             np.array([parents[k] for k, dk in enumerate(depth) if dk == lev], dtype=np.intp))
            for lev in range(1, max(depth, default=0) + 1))
        free = [k for k, s in enumerate(body.segments) if s.joint.type == "free"]
        fc = [body.coord_start[k] + i for k in free for i in range(3)]
        st = _Statics(parents, body.parent_index,
                      tuple(bool(np.array_equal(F, np.eye(3))) for F in body.frame_R), free,
                      np.array(fc, dtype=np.intp), np.array([k for k in free for _ in range(3)], dtype=np.intp),
                      any(s.joint.has_translation for s in body.segments),
                      np.array(body.chain_segments, dtype=float), levels)
        object.__setattr__(body, "_kinematics_statics", st)
    return st


def _level_sum(st: _Statics, x: np.ndarray) -> np.ndarray:
    """``y_k = y_parent + x_k`` down the tree, one level at a time (``x`` ``(..., S, 3)``)."""
    x = x.copy()
    for idx, par in st.levels:
        x[..., idx, :] = x[..., par, :] + x[..., idx, :]
    return x


def _parents(st: _Statics, x: np.ndarray) -> np.ndarray:
    """``x`` of each segment's parent, zero for the roots."""
    ext = np.concatenate([x, np.zeros(x.shape[:-2] + (1, 3))], -2)
    return ext[..., st.parent_ext, :]


_HAT = np.zeros((3, 9))  # hat(v).reshape(9) = v @ _HAT
_HAT[2, 1], _HAT[1, 2], _HAT[2, 3], _HAT[0, 5], _HAT[1, 6], _HAT[0, 7] = -1.0, 1.0, 1.0, -1.0, -1.0, 1.0
_HAT.setflags(write=False)


def _hat(v: np.ndarray) -> np.ndarray:
    """:func:`.rotations.hat` of a stack of vectors (one matrix product; the same values)."""
    return (v @ _HAT).reshape(v.shape[:-1] + (3, 3))


def _mv_stack(M: np.ndarray, X: np.ndarray) -> np.ndarray:
    """``M_s @ X[..., j, s, :]`` for every ``j``: ``(..., S, 3, 3), (..., J, S, 3) -> (..., J, S, 3)`` (one
    matrix product of ``(3, 3)`` by ``(3, J)`` per segment)."""
    if X.size > 3000:  # many frames: nine products of whole arrays are quicker than many tiny matrix products
        Mj = M[..., None, :, :, :]
        x0, x1, x2 = X[..., 0], X[..., 1], X[..., 2]
        out = np.empty(np.broadcast_shapes(Mj.shape[:-1], X.shape))
        for i in range(3):
            out[..., i] = Mj[..., i, 0] * x0 + Mj[..., i, 1] * x1 + Mj[..., i, 2] * x2
        return out
    b = X.ndim - 3
    lead = tuple(range(b))
    return (M @ X.transpose(lead + (b + 1, b + 2, b))).transpose(lead + (b + 2, b, b + 1))


def _split(X: np.ndarray) -> tuple[np.ndarray, ...]:
    """The ``J`` stacked quantities of ``(..., J, S, 3)``."""
    return tuple(X[..., j, :, :] for j in range(X.shape[-3]))


def _columns(body: Body, st: _Statics, L, RP, Rl, Wl, Al):
    """The Jacobian columns of every coordinate at once: ``h = R_P S``, ``u = R_T T`` (``R_T`` the frame the
    translation is along: the parent's for a free joint, the joint frame for a custom one) and their time
    derivatives, ``ḣ = ω_l × h + R_P S'``, ``ḧ = (α_l × + ω_l × ω_l ×) h + 2 ω_l × R_P S' + R_P S''`` (the same
    for ``u``), with ``ω_l``, ``α_l`` those of the coordinate's parent segment."""
    cs = body.coord_segment
    F = _column_frames(body, st, RP, Rl)
    X = _mv_stack(F, L.rows)  # h, R S', R S'', u, R T', R T''
    Wc, Ac = Wl[..., cs, :, :], Al[..., cs, :, :]
    Y = _mv_stack(Wc, X[..., [0, 3, 1, 4], :, :])  # ω_l × (h, u, R S', R T')
    Z = _mv_stack(Ac, X[..., [0, 3], :, :])  # (α_l × + ω_l × ω_l ×) (h, u)
    first = Y[..., :2, :, :] + X[..., [1, 4], :, :]
    second = Z + 2 * Y[..., 2:, :, :] + X[..., [2, 5], :, :]
    return (X[..., 0, :, :], first[..., 0, :, :], second[..., 0, :, :],
            X[..., 3, :, :], first[..., 1, :, :], second[..., 1, :, :])


def _column_frames(body: Body, st: _Statics, RP: np.ndarray, Rl: np.ndarray) -> np.ndarray:
    """The world frame of each coordinate's axis rows: its joint frame ``R_P``, the parent's for a free joint's
    translational coordinates (whose rotation rows are zero)."""
    F = RP[..., body.coord_segment, :, :]
    if len(st.free_coords):
        F[..., st.free_coords, :, :] = Rl[..., st.free_coord_segment, :, :]
    return F


def point(kin: Kinematics, k: int, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World position, velocity and acceleration of the point ``s`` (``(..., 3)``, segment frame) on ``k``
    (the last two None for kinematics without rates)."""
    d = rot.matvec(kin.R[..., k, :, :], s)
    if kin.v is None:
        return kin.p[..., k, :] + d, None, None
    wk = kin.w[..., k, :]
    wd = rot.cross(wk, d)
    return (
        kin.p[..., k, :] + d,
        kin.v[..., k, :] + wd,
        kin.a[..., k, :] + rot.cross(kin.dw[..., k, :], d) + rot.cross(wk, wd),
    )


def point_jacobian(
    body: Body, kin: Kinematics, k: int, x: np.ndarray, xd=None, xdd=None
) -> tuple[np.ndarray, ...]:
    """``∂x/∂θ`` (``(3, n)``, zero off the chain of ``k``) for a point at ``x`` on segment ``k``, one frame.

    With ``xd`` and ``xdd`` (the point's velocity and acceleration) also its first and second time
    derivatives, which are ``∂ẋ/∂θ`` and ``∂ẍ/∂θ`` (and ``∂ẍ/∂θ' = 2 ∂ẋ/∂θ``).
    """
    mask = body.chain_coords[k]
    c = kin.p[body.coord_segment]  # (n, 3) joint centres
    rel = x - c
    J = rot.cross(kin.h, rel) + kin.u
    J[~mask] = 0.0
    if xd is None:
        return (J.T,)
    cd, cdd = kin.v[body.coord_segment], kin.a[body.coord_segment]
    reld, reldd = xd - cd, xdd - cdd
    Jd = rot.cross(kin.hd, rel) + rot.cross(kin.h, reld) + kin.ud
    Jdd = rot.cross(kin.hdd, rel) + 2 * rot.cross(kin.hd, reld) + rot.cross(kin.h, reldd) + kin.udd
    Jd[~mask] = 0.0
    Jdd[~mask] = 0.0
    return J.T, Jd.T, Jdd.T


def offset_jacobian(body: Body, kin: Kinematics, k: int, order: int = 0) -> np.ndarray:
    """``∂x/∂o`` (``(3, S*3)``) of any point on segment ``k`` with respect to all joint offsets, one frame.

    ``order`` 0, 1, 2: the position's, velocity's or acceleration's Jacobian (``R_l``, ``[ω_l] R_l``,
    ``([α_l] + [ω_l]²) R_l`` for each offset ``o_m`` on the chain, ``l`` the parent of ``m``).
    """
    S = body.nsegments
    out = np.zeros((3, S, 3))
    for m in np.flatnonzero(body.chain_segments[k]):
        l = body.segments[m].parent
        if l < 0:
            if order == 0:
                out[:, m, :] = np.eye(3)
            continue
        Rl = kin.R[l]
        if order == 0:
            out[:, m, :] = Rl
        elif order == 1:
            out[:, m, :] = rot.hat(kin.w[l]) @ Rl
        else:
            W = rot.hat(kin.w[l])
            out[:, m, :] = (rot.hat(kin.dw[l]) + W @ W) @ Rl
    return out.reshape(3, S * 3)
