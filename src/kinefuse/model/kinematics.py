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

from dataclasses import dataclass

import numpy as np

from . import rotations as rot
from .body import Body


@dataclass(frozen=True, eq=False)
class Kinematics:
    """World-frame kinematics of every segment; leading axes as the input coordinates'."""

    R: np.ndarray  # (..., S, 3, 3) R_world_segment
    p: np.ndarray  # (..., S, 3) segment origin (joint centre)
    v: np.ndarray  # (..., S, 3) velocity of the origin
    a: np.ndarray  # (..., S, 3) acceleration of the origin
    w: np.ndarray  # (..., S, 3) angular velocity
    dw: np.ndarray  # (..., S, 3) angular acceleration
    q: np.ndarray  # (..., n) the coordinates, rates and accelerations it was computed from
    qd: np.ndarray
    qdd: np.ndarray
    # Jacobian columns, or None when not requested: (..., n, 3) each
    h: np.ndarray | None = None
    hd: np.ndarray | None = None
    hdd: np.ndarray | None = None
    u: np.ndarray | None = None
    ud: np.ndarray | None = None
    udd: np.ndarray | None = None


def forward(
    body: Body,
    q: np.ndarray,
    qd: np.ndarray | None = None,
    qdd: np.ndarray | None = None,
    offsets: np.ndarray | None = None,
    columns: bool = False,
) -> Kinematics:
    """Forward kinematics of ``body`` at coordinates ``q`` (``(..., n)``), rates ``qd`` and ``qdd``.

    ``offsets``: joint offsets ``(..., S, 3)`` (default: the body's prior means).
    """
    q = np.asarray(q, dtype=float)
    batch = q.shape[:-1]
    qd = np.zeros_like(q) if qd is None else np.asarray(qd, dtype=float)
    qdd = np.zeros_like(q) if qdd is None else np.asarray(qdd, dtype=float)
    offsets = body.offsets if offsets is None else np.asarray(offsets, dtype=float)
    if not batch and offsets.ndim == 2:
        return _forward_one(body, q, qd, qdd, offsets, columns)
    S, n = body.nsegments, body.ncoords
    R = np.empty(batch + (S, 3, 3))
    p, v, a, w, dw = (np.empty(batch + (S, 3)) for _ in range(5))
    if columns:
        h, hd, hdd, u, ud, udd = (np.zeros(batch + (n, 3)) for _ in range(6))
    I3 = np.broadcast_to(np.eye(3), batch + (3, 3))
    z3 = np.zeros(batch + (3,))
    for k, seg in enumerate(body.segments):
        if seg.parent < 0:
            Rl, pl, vl, al, wl, dwl = I3, z3, z3, z3, z3, z3
        else:
            l = seg.parent
            Rl, pl, vl, al, wl, dwl = R[..., l, :, :], p[..., l, :], v[..., l, :], a[..., l, :], w[..., l, :], dw[..., l, :]
        sl = body.coord_slice(k)
        qk, qdk, qddk = q[..., sl], qd[..., sl], qdd[..., sl]
        RP = Rl @ body.frame_R[k]
        J, Sk, Sdk, Sddk = seg.joint.jet(qk, qdk, qddk)
        R[..., k, :, :] = RP @ J
        o = offsets[..., k, :]
        custom_t = seg.joint.type != "free" and seg.joint.has_translation
        if seg.joint.type == "free":
            o = o + qk[..., :3]
            td_w, tdd_w = rot.matvec(Rl, qdk[..., :3]), rot.matvec(Rl, qddk[..., :3])
        elif custom_t:
            tq, Tq, Tdq, Tddq = seg.joint.translation_jet(qk, qdk, qddk)
            td_w = rot.matvec(RP, np.einsum("...ij,...j->...i", Tq, qdk))
            tdd_w = rot.matvec(RP, np.einsum("...ij,...j->...i", Tq, qddk) + np.einsum("...ij,...j->...i", Tdq, qdk))
        else:
            td_w = tdd_w = z3
        d = rot.matvec(Rl, np.broadcast_to(o, batch + (3,)))
        if custom_t:
            d = d + rot.matvec(RP, tq)
        p[..., k, :] = pl + d
        wl_d = rot.cross(wl, d)
        v[..., k, :] = vl + wl_d + td_w
        a[..., k, :] = al + rot.cross(dwl, d) + rot.cross(wl, wl_d) + 2 * rot.cross(wl, td_w) + tdd_w
        w_loc = np.einsum("...ij,...j->...i", Sk, qdk)
        w_rel = rot.matvec(RP, w_loc)
        w[..., k, :] = wl + w_rel
        dw_loc = np.einsum("...ij,...j->...i", Sk, qddk) + np.einsum("...ij,...j->...i", Sdk, qdk)
        dw[..., k, :] = dwl + rot.matvec(RP, dw_loc) + rot.cross(wl, w_rel)
        if columns and seg.joint.ncoords:
            H = np.swapaxes(RP @ Sk, -1, -2)  # (..., nc, 3)
            Hd_rel = np.swapaxes(RP @ Sdk, -1, -2)
            wl_ = wl[..., None, :] if batch else wl
            dwl_ = dwl[..., None, :] if batch else dwl
            Hd = rot.cross(wl_, H) + Hd_rel
            Hdd = (
                rot.cross(dwl_, H) + rot.cross(wl_, rot.cross(wl_, H))
                + 2 * rot.cross(wl_, Hd_rel) + np.swapaxes(RP @ Sddk, -1, -2)
            )
            h[..., sl, :], hd[..., sl, :], hdd[..., sl, :] = H, Hd, Hdd
            if seg.joint.type == "free":
                U = np.swapaxes(Rl, -1, -2)  # columns of R_l as rows
                Ud = rot.cross(wl_, U)
                Udd = rot.cross(dwl_, U) + rot.cross(wl_, Ud)
                tsl = slice(sl.start, sl.start + 3)
                u[..., tsl, :], ud[..., tsl, :], udd[..., tsl, :] = U, Ud, Udd
            elif custom_t:
                U = np.swapaxes(RP @ Tq, -1, -2)  # (..., nc, 3)
                Ud_rel = np.swapaxes(RP @ Tdq, -1, -2)
                Ud = rot.cross(wl_, U) + Ud_rel
                Udd = (rot.cross(dwl_, U) + rot.cross(wl_, rot.cross(wl_, U)) + 2 * rot.cross(wl_, Ud_rel)
                       + np.swapaxes(RP @ Tddq, -1, -2))
                u[..., sl, :], ud[..., sl, :], udd[..., sl, :] = U, Ud, Udd
    if columns:
        return Kinematics(R, p, v, a, w, dw, q, qd, qdd, h, hd, hdd, u, ud, udd)
    return Kinematics(R, p, v, a, w, dw, q, qd, qdd)


def _forward_one(body: Body, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray, offsets: np.ndarray,
                 columns: bool) -> Kinematics:
    """:func:`forward` for one frame: the same recursion with 3x3 matrix products (the filter's hot path)."""
    S, n = body.nsegments, body.ncoords
    R = np.empty((S, 3, 3))
    p, v, a, w, dw = (np.empty((S, 3)) for _ in range(5))
    if columns:
        h, hd, hdd, u, ud, udd = (np.zeros((n, 3)) for _ in range(6))
    Wd: list[np.ndarray] = []  # per segment: [ω]x, [α]x + [ω]x²
    I3, Z33, z3 = np.eye(3), np.zeros((3, 3)), np.zeros(3)
    for k, seg in enumerate(body.segments):
        l = seg.parent
        if l < 0:
            Rl, pl, vl, al, wl, dwl, Wl, Al = I3, z3, z3, z3, z3, z3, Z33, Z33
        else:
            Rl, pl, vl, al, wl, dwl = R[l], p[l], v[l], a[l], w[l], dw[l]
            Wl, Al = Wd[l]
        sl = body.coord_slice(k)
        qk, qdk, qddk = q[sl], qd[sl], qdd[sl]
        RP = Rl @ body.frame_R[k]
        J, Sk, Sdk, Sddk = seg.joint.jet(qk, qdk, qddk)
        R[k] = RP @ J
        o = offsets[k]
        free = seg.joint.type == "free"
        custom_t = not free and seg.joint.has_translation
        if free:
            o = o + qk[:3]
        d = Rl @ o
        if custom_t:
            tq, Tq, Tdq, Tddq = seg.joint.translation_jet(qk, qdk, qddk)
            d = d + RP @ tq
        p[k] = pl + d
        vk = vl + Wl @ d
        ak = al + Al @ d
        if free or custom_t:
            if free:
                td, tdd = Rl @ qdk[:3], Rl @ qddk[:3]
            else:
                td, tdd = RP @ (Tq @ qdk), RP @ (Tq @ qddk + Tdq @ qdk)
            vk = vk + td
            ak = ak + 2 * (Wl @ td) + tdd
        v[k], a[k] = vk, ak
        w_rel = RP @ (Sk @ qdk)
        wk = wl + w_rel
        w[k] = wk
        dwk = dwl + RP @ (Sk @ qddk + Sdk @ qdk) + Wl @ w_rel
        dw[k] = dwk
        Wk = rot.hat(wk)
        Wd.append((Wk, rot.hat(dwk) + Wk @ Wk))
        if columns and seg.joint.ncoords:
            H = RP @ Sk  # (3, nc) world axes as columns
            Hd_rel = RP @ Sdk
            h[sl] = H.T
            hd[sl] = (Wl @ H + Hd_rel).T
            hdd[sl] = (Al @ H + 2 * (Wl @ Hd_rel) + RP @ Sddk).T
            if free:
                tsl = slice(sl.start, sl.start + 3)
                u[tsl] = Rl.T
                ud[tsl] = (Wl @ Rl).T
                udd[tsl] = (Al @ Rl).T
            elif custom_t:
                U, Ud_rel = RP @ Tq, RP @ Tdq
                u[sl] = U.T
                ud[sl] = (Wl @ U + Ud_rel).T
                udd[sl] = (Al @ U + 2 * (Wl @ Ud_rel) + RP @ Tddq).T
    if columns:
        return Kinematics(R, p, v, a, w, dw, q, qd, qdd, h, hd, hdd, u, ud, udd)
    return Kinematics(R, p, v, a, w, dw, q, qd, qdd)


def point(kin: Kinematics, k: int, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World position, velocity and acceleration of the point ``s`` (``(..., 3)``, segment frame) on ``k``."""
    d = rot.matvec(kin.R[..., k, :, :], s)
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
