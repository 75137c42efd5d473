"""The joints of a whole body evaluated at once: what the forward kinematics needs of each joint, in its frame.

:meth:`.joints.Joint.jet` evaluates one joint, one axis and one function at a time; on an OpenSim model (every
joint a CustomJoint, most axes the identity function of a coordinate) that Python-level work was most of the
per-frame filter's time. :func:`plan` resolves, once per :class:`.body.Body`, what does not change from frame to
frame, and :func:`local_jets` then evaluates every joint of the body with a few array operations per rotation
slot (vectorised across the joints):

- a ``custom`` joint's rotations, a ``hinge`` and an ``euler`` joint become up to three *slots* each
  ``(axis, coordinate, function)``; linear functions (OpenSim's identity axes) are inlined as
  ``slope * q + intercept``, other functions are evaluated once per frame with :meth:`.functions.Function
  .derivatives` (all four orders in one pass);
- constant rotations (OpenSim's Constant transform axes, locked coordinates) are folded away: with ``C`` the
  product of the constant turns before a driven axis ``a``, ``C exp(φ a) = exp(φ C a) C``, so the driven axes
  become ``C a`` and one fixed rotation (the product of all the constant turns) follows the driven ones;
  constant translations are summed into one fixed shift;
- the rotation recursion of :meth:`.joints.Joint._custom_jet`: only the axes ``s_i = J_{<i} a_i`` need the
  rotations before them (one matrix product per slot, over all the joints that have that slot;
  ``exp(φ a) = I + sin φ [a]x + 2 sin²(φ/2) [a]x²`` for the unit axis ``a``); the angular velocity before slot
  ``i``, ``ω_{<i} = Σ_{j<i} s_j φ'_j``, and ``ṡ_i = ω_{<i} × s_i`` (likewise ``α_{<i}`` and ``s̈_i``) are then
  computed for all slots at once (sums over the earlier slots of the same joint: a product with a 0/1
  matrix); the joint's ``S θ'`` and ``S θ'' + S' θ'`` are the sums over all its slots;
- translations ``t = Σ f_i(θ_c) b_i`` and their rates are sums over all translation drives (a matrix product).

The 0/1 matrix products would spread a NaN or an infinity to every joint (``0 * nan``); the forward
kinematics sends such input to the general path.

The exponential-map joints (``ball``, ``free``'s rotation, ``axis2``: ``exp(r)`` with ``r = (0, q1, q2)``) are
evaluated together too: their rotation vectors gathered into one ``(..., B, 3)`` array, the rotations and the
left Jacobian with its two time derivatives computed batched (``S = Jl(r)``, the columns that the joint's
coordinates drive).
Joints of the other types (axes that are not unit vectors) are evaluated by :meth:`.joints.Joint.jet` as before;
so is every joint with :func:`local_jets` ``general=True`` (the reference that the tests compare the plan
with). The results agree to rounding (the order of the floating-point
operations differs: about 1e-16).

The motion axes are returned as rows per coordinate (``S.T``): ``Srows[c]`` is the joint-frame axis of
coordinate ``c``, zero for translational coordinates; ``Trows[c]`` its translation axis (custom joints: joint
frame; free joints: the parent frame, the identity rows), zero for rotational ones.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import rotations as rot
from .functions import Function, Linear

_UNIT_TOL = 1e-12  # an axis whose norm differs from 1 by more stays on the general path


@dataclass(frozen=True, eq=False)
class JointPlan:
    """What :func:`local_jets` needs of a body, resolved once (see the module docstring).

    Rotation slots are flattened slot-major: slot ``i`` holds the plan rows ``[:rows[i]]`` (rows sorted by their
    number of slots, most first) at ``[start[i], start[i] + rows[i])`` of the slot arrays (``G`` in all)."""

    segs: np.ndarray  # (m,) segment of each plan row
    rows: tuple[int, ...]  # per slot: how many plan rows have it
    start: tuple[int, ...]  # per slot: its first index in the slot arrays
    axis: np.ndarray  # (G, 3) unit axes in the joint frame, the constant turns before them folded in
    K: np.ndarray  # (G, 3, 3) [axis]x
    K2: np.ndarray  # (G, 3, 3) [axis]x^2
    coord: np.ndarray  # (G,) global coordinate index
    slope: np.ndarray  # (G,) linear functions; 0 for the others (their values are set per frame)
    intercept: np.ndarray  # (G,)
    nonlinear: tuple[tuple[int, int, Function], ...]  # (slot index, coordinate, function)
    scatter: np.ndarray  # (n, G) 0/1: coordinate <- slot
    before: np.ndarray  # (G, G) 0/1: [g, h] h is an earlier slot of g's joint
    joint_sum: np.ndarray  # (m, G) 0/1: [j, g] g is a slot of plan row j
    tail_rows: np.ndarray  # plan rows with a fixed rotation after the driven ones
    tail: np.ndarray  # (len(tail_rows), 3, 3)
    general: tuple[int, ...]  # segments evaluated by Joint.jet (fixed joints are neither: the identity)
    # translation drives of the planned custom joints (the constant ones summed into tr_const)
    tr_segs: np.ndarray  # (mt,) segments with a custom translation
    tr_const: np.ndarray  # (mt, 3)
    tr_coord: np.ndarray  # (ntr,)
    tr_axis: np.ndarray  # (ntr, 3)
    tr_slope: np.ndarray  # (ntr,)
    tr_intercept: np.ndarray  # (ntr,)
    tr_nonlinear: tuple[tuple[int, int, Function], ...]  # (drive, coordinate, function)
    tr_to_seg: np.ndarray  # (mt, ntr) 0/1
    tr_to_coord: np.ndarray  # (n, ntr) 0/1
    free: tuple[tuple[int, int], ...]  # (segment, first coordinate) of each free joint
    # exponential-map joints (ball, free, axis2), batched
    ex_segs: np.ndarray  # (B,) their segments
    ex_index: np.ndarray  # (B, 3) the coordinates of each rotation vector's components (n: a zero component)
    ex_coord: np.ndarray  # (E,) coordinates driven by these rotations ...
    ex_joint: np.ndarray  # (E,) ... the joint (0..B-1) of each
    ex_comp: np.ndarray  # (E,) ... and the rotation-vector component (the column of Jl) it drives


@dataclass(frozen=True, eq=False)
class Local:
    """Every joint's quantities in its joint frame; leading axes as the coordinates'. Quantities that the forward
    kinematics turns by the same matrices are stacked on one axis (one matrix product each).

    A free joint's translation ``(tx, ty, tz)`` is in ``tv`` too, along its parent's frame (``T = I``)."""

    J: np.ndarray  # (..., S, 3, 3) joint rotation
    wv: np.ndarray  # (..., 2, S, 3): S θ', S θ'' + S' θ'
    tv: np.ndarray  # (..., 3, S, 3): translation t(θ) (zero for joints without), T θ', T θ'' + T' θ'
    rows: np.ndarray | None = None  # columns=True only: (..., 6, n, 3) per coordinate: S, S', S'', T, T', T''


def _unit(a) -> bool:
    return abs(float(np.linalg.norm(a)) - 1.0) <= _UNIT_TOL


def _rotation_slots(joint, start: int):
    """``[(axis, coord, function)]`` and the fixed rotation after them, or None where the joint stays general."""
    if joint.type == "hinge":
        a = np.asarray(joint.axis, dtype=float)
        return ([(a, start, Linear())], None) if _unit(a) else None
    if joint.type == "euler":
        out = []
        for i, letter in enumerate(joint.sequence):
            e = np.zeros(3)
            e["xyz".index(letter)] = 1.0
            out.append((e, start + i, Linear()))
        return out, None
    if joint.type != "custom":
        return None
    C = None
    out = []
    for d in joint.drives:
        if d.kind != "rotation":
            continue
        a = np.asarray(d.axis, dtype=float)
        if not _unit(a):
            return None
        if d.coord < 0:
            E = rot.exp(float(d.function(np.zeros(()), 0)) * a)
            C = E if C is None else C @ E
            continue
        out.append((a if C is None else C @ a, start + d.coord, d.function))
    return out, C


def plan(body) -> JointPlan:
    """Resolve ``body``'s joints for :func:`local_jets` (cached on the body: :func:`plan_of`)."""
    n = body.ncoords
    rows, general = [], []
    ex_segs, ex_index, ex_drive = [], [], []  # exponential-map joints: segment, components, (coord, joint, comp)
    for k, seg in enumerate(body.segments):
        joint = seg.joint
        if joint.type == "fixed":
            continue
        if joint.type in ("ball", "free", "axis2") and (joint.type == "free" or not joint.has_translation):
            c = body.coord_start[k] + (3 if joint.type == "free" else 0)
            comps = [n, c, c + 1] if joint.type == "axis2" else [c, c + 1, c + 2]
            ex_drive += [(cc, len(ex_segs), i) for i, cc in enumerate(comps) if cc < n]
            ex_segs.append(k)
            ex_index.append(comps)
            continue
        r = _rotation_slots(joint, body.coord_start[k])
        if r is None:
            general.append(k)
        else:
            rows.append((k, r[0], r[1]))
    rows.sort(key=lambda r: -len(r[1]))  # stable: segment order within the same number of slots
    nslots = max((len(r[1]) for r in rows), default=0)
    counts, starts, flat = [], [], []
    for i in range(nslots):
        have = [r[1][i] for r in rows if len(r[1]) > i]
        starts.append(len(flat))
        counts.append(len(have))
        flat += have
    G = len(flat)
    axis = np.array([f[0] for f in flat], dtype=float).reshape(G, 3)
    coord = np.array([f[1] for f in flat], dtype=np.intp)
    slope, intercept, nonlinear = np.zeros(G), np.zeros(G), []
    scatter = np.zeros((n, G))
    for g, (_, c, f) in enumerate(flat):
        if type(f) is Linear:
            slope[g], intercept[g] = f.slope, f.intercept
        else:
            nonlinear.append((g, c, f))
        scatter[c, g] = 1.0
    K = rot.hat(axis).reshape(G, 3, 3)
    m = len(rows)
    before, joint_sum = np.zeros((G, G)), np.zeros((m, G))
    for i, (r, g0) in enumerate(zip(counts, starts)):
        for j in range(r):
            joint_sum[j, g0 + j] = 1.0
            for h0 in starts[:i]:
                before[g0 + j, h0 + j] = 1.0
    tails = [(j, r[2]) for j, r in enumerate(rows) if r[2] is not None]
    # translations
    tr_segs, tr_const, drives, free = [], [], [], []
    for k, seg in enumerate(body.segments):
        joint = seg.joint
        if joint.type == "free":
            free.append((k, body.coord_start[k]))
        if joint.type == "free" or not joint.has_translation or k in general:
            continue
        const = np.zeros(3)
        for d in joint.drives:
            if d.kind != "translation":
                continue
            b = np.asarray(d.axis, dtype=float)
            if d.coord < 0:
                const = const + float(d.function(np.zeros(()), 0)) * b
            else:
                drives.append((len(tr_segs), body.coord_start[k] + d.coord, b, d.function))
        tr_segs.append(k)
        tr_const.append(const)
    ntr, mt = len(drives), len(tr_segs)
    tr_to_seg, tr_to_coord = np.zeros((mt, ntr)), np.zeros((n, ntr))
    tr_slope, tr_intercept, tr_nonlinear = np.zeros(ntr), np.zeros(ntr), []
    for i, (row, c, _, f) in enumerate(drives):
        tr_to_seg[row, i] = 1.0
        tr_to_coord[c, i] = 1.0
        if type(f) is Linear:
            tr_slope[i], tr_intercept[i] = f.slope, f.intercept
        else:
            tr_nonlinear.append((i, c, f))
    out = JointPlan(
        segs=np.array([r[0] for r in rows], dtype=np.intp), rows=tuple(counts), start=tuple(starts), axis=axis,
        K=K, K2=K @ K, coord=coord, slope=slope, intercept=intercept, nonlinear=tuple(nonlinear),
        scatter=scatter, before=before, joint_sum=joint_sum, tail_rows=np.array([t[0] for t in tails], dtype=np.intp),
        tail=np.array([t[1] for t in tails]).reshape(-1, 3, 3), general=tuple(general),
        tr_segs=np.array(tr_segs, dtype=np.intp), tr_const=np.array(tr_const).reshape(mt, 3),
        tr_coord=np.array([d[1] for d in drives], dtype=np.intp),
        tr_axis=np.array([d[2] for d in drives]).reshape(ntr, 3), tr_slope=tr_slope, tr_intercept=tr_intercept,
        tr_nonlinear=tuple(tr_nonlinear), tr_to_seg=tr_to_seg, tr_to_coord=tr_to_coord, free=tuple(free),
        ex_segs=np.array(ex_segs, dtype=np.intp), ex_index=np.array(ex_index, dtype=np.intp).reshape(-1, 3),
        ex_coord=np.array([d[0] for d in ex_drive], dtype=np.intp),
        ex_joint=np.array([d[1] for d in ex_drive], dtype=np.intp),
        ex_comp=np.array([d[2] for d in ex_drive], dtype=np.intp))
    for v in vars(out).values():
        if isinstance(v, np.ndarray):
            v.setflags(write=False)
    return out


def plan_of(body) -> JointPlan:
    """The body's :class:`JointPlan`, built on first use and kept on the (immutable) body."""
    p = body.__dict__.get("_joint_plan")
    if p is None:
        p = plan(body)
        object.__setattr__(body, "_joint_plan", p)
    return p


def _values(slope, intercept, nonlinear, x, q, with_higher: bool):
    """The functions' values and three derivatives at ``x`` (``(..., G)``); the last two are None when every
    function is linear."""
    f0 = slope * x + intercept
    if not nonlinear:
        return f0, slope, None, None
    shape = f0.shape
    f1 = slope.copy() if shape == slope.shape else np.array(np.broadcast_to(slope, shape))
    f2, f3 = np.zeros(shape), np.zeros(shape)
    for j, c, f in nonlinear:
        v0, v1, v2, v3 = f.derivatives(q[..., c])
        f0[..., j], f1[..., j], f2[..., j] = v0, v1, v2
        if with_higher:
            f3[..., j] = v3
    return f0, f1, f2, f3


_I3 = np.eye(3)
_I3.setflags(write=False)
_EPS = np.zeros((3, 3, 3))
_EPS[0, 1, 2] = _EPS[1, 2, 0] = _EPS[2, 0, 1] = 1.0
_EPS[0, 2, 1] = _EPS[2, 1, 0] = _EPS[1, 0, 2] = -1.0
_EPS.setflags(write=False)


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """:func:`.rotations.cross` for small stacks of vectors in one einsum (the same values for finite input:
    each component is the difference of its two products plus exact zeros)."""
    if a.size > 96 or b.size > 96:
        return rot.cross(a, b)
    return np.einsum("ijk,...j,...k->...i", _EPS, a, b)


def stack(xs: list[np.ndarray], axis: int) -> np.ndarray:
    """``np.stack(xs, axis)`` (``axis`` counted from the end: the stacked axis goes before the last ``-axis - 1``
    axes); arrays of one shape without leading axes are stacked by ``np.array``, which is quicker."""
    s0 = xs[0].shape
    if len(s0) == -axis - 1:
        for x in xs:
            if x.shape != s0:
                break
        else:
            return np.array(xs)
    return np.stack(np.broadcast_arrays(*xs), axis)


def mv(M: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``M @ v`` over leading axes: ``(..., 3, 3), (..., 3) -> (..., 3)``."""
    return np.einsum("...ij,...j->...i", M, v)


def local_jets(body, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray, columns: bool = False,
               general: bool = False, rates: bool = True) -> Local:
    """Every joint of ``body`` at ``q, qd, qdd`` (``(..., n)``), in its joint frame (see :class:`Local`).

    ``general``: every joint by :meth:`.joints.Joint.jet`, no plan (the reference). ``rates=False``: the
    rotations, translations and (with ``columns``) the rows ``S`` and ``T`` only; ``wv`` is None, ``tv`` holds
    ``t`` alone and the rate rows of ``rows`` stay zero (``qd``, ``qdd`` are not read by the plan)."""
    batch = q.shape[:-1]
    S, n = body.nsegments, body.ncoords
    J = np.empty(batch + (S, 3, 3))
    J[...] = _I3
    wv = np.zeros(batch + (2, S, 3)) if rates else None
    tv = np.zeros(batch + ((3 if rates else 1), S, 3))
    w, dw = (wv[..., 0, :, :], wv[..., 1, :, :]) if rates else (None, None)
    t = tv[..., 0, :, :]
    td, tdd = (tv[..., 1, :, :], tv[..., 2, :, :]) if rates else (None, None)
    if columns:
        rows = np.zeros(batch + (6, n, 3))
        Sr, Sdr, Sddr, Tr, Tdr, Tddr = (rows[..., i, :, :] for i in range(6))
    else:
        rows = Sr = Sdr = Sddr = Tr = Tdr = Tddr = None
    if general:
        todo = [k for k, seg in enumerate(body.segments) if seg.joint.type != "fixed"]
        free = [(k, body.coord_start[k]) for k, seg in enumerate(body.segments) if seg.joint.type == "free"]
    else:
        p = plan_of(body)
        todo, free = p.general, p.free
        if len(p.segs):
            _rotations(p, q, qd, qdd, J, wv, None if rows is None else rows[..., :3, :, :])
        if len(p.tr_segs):
            _translations(p, q, qd, qdd, tv, None if rows is None else rows[..., 3:, :, :])
        if len(p.ex_segs):
            _exp_map(p, q, qd, qdd, J, wv, None if rows is None else rows[..., :3, :, :])
    for k in todo:
        joint = body.segments[k].joint
        sl = body.coord_slice(k)
        qk, qdk, qddk = q[..., sl], qd[..., sl], qdd[..., sl]
        Jk, Sk, Sdk, Sddk = joint.jet(qk, qdk, qddk)
        J[..., k, :, :] = Jk
        if rates:
            w[..., k, :] = rot.matvec(Sk, qdk)
            dw[..., k, :] = rot.matvec(Sk, qddk) + rot.matvec(Sdk, qdk)
        if columns:
            Sr[..., sl, :] = np.swapaxes(Sk, -1, -2)
            Sdr[..., sl, :] = np.swapaxes(Sdk, -1, -2)
            Sddr[..., sl, :] = np.swapaxes(Sddk, -1, -2)
        if joint.type != "free" and joint.has_translation:
            tq, Tq, Tdq, Tddq = joint.translation_jet(qk, qdk, qddk)
            t[..., k, :] = tq
            if rates:
                td[..., k, :] = rot.matvec(Tq, qdk)
                tdd[..., k, :] = rot.matvec(Tq, qddk) + rot.matvec(Tdq, qdk)
            if columns:
                Tr[..., sl, :] = np.swapaxes(Tq, -1, -2)
                Tdr[..., sl, :] = np.swapaxes(Tdq, -1, -2)
                Tddr[..., sl, :] = np.swapaxes(Tddq, -1, -2)
    for k, c in free:  # the translation along the parent frame's axes: t = (tx, ty, tz), T = I
        t[..., k, :] = q[..., c:c + 3]
        if rates:
            td[..., k, :], tdd[..., k, :] = qd[..., c:c + 3], qdd[..., c:c + 3]
        if columns:
            Tr[..., c:c + 3, :] = _I3
    return Local(J, wv, tv, rows)


def _rotations(p: JointPlan, q, qd, qdd, J_out, wv_out, rows) -> None:
    """The rotation slots of every planned joint (see the module docstring); ``rows``: ``(..., 3, n, 3)``, S, S',
    S'' rows to add to, or None. ``wv_out`` None: the rotations and the S rows only (no rates)."""
    batch = q.shape[:-1]
    if not p.rows:  # no driven rotation: the fixed turns alone (the rates stay zero)
        if len(p.tail_rows):
            J_out[..., p.segs[p.tail_rows], :, :] = p.tail
        return
    columns = rows is not None
    rates = wv_out is not None
    x = q[..., p.coord]
    f0, f1, f2, f3 = _values(p.slope, p.intercept, p.nonlinear, x, q, columns and rates)
    half = np.sin(0.5 * f0)
    E = _I3 + np.sin(f0)[..., None, None] * p.K + (2.0 * half * half)[..., None, None] * p.K2
    # the axes, slot by slot: s_i = J_{<i} a_i, J_{<i+1} = J_{<i} E_i
    m, r0 = len(p.segs), p.rows[0]
    if r0 == m:
        J = E[..., :m, :, :].copy()
    else:
        J = np.empty(batch + (m, 3, 3))
        J[..., :r0, :, :] = E[..., :r0, :, :]
        J[..., r0:, :, :] = _I3
    axes = [np.broadcast_to(p.axis[:r0], batch + (r0, 3)) if batch else p.axis[:r0]]
    for i in range(1, len(p.rows)):
        r, g0 = p.rows[i], p.start[i]
        Jr = J[..., :r, :, :]
        axes.append(mv(Jr, p.axis[g0:g0 + r]))
        J[..., :r, :, :] = Jr @ E[..., g0:g0 + r, :, :]
    if len(p.tail_rows):
        J[..., p.tail_rows, :, :] = J[..., p.tail_rows, :, :] @ p.tail
    J_out[..., p.segs, :, :] = J
    s = np.concatenate(axes, -2) if len(axes) > 1 else axes[0]  # (..., G, 3)
    if not rates:
        if columns:
            rows[..., 0, :, :] += p.scatter @ (f1[..., None] * s)
        return
    xd, xdd = qd[..., p.coord], qdd[..., p.coord]
    phid = (f1 * xd)[..., None]
    phidd = (f1 * xdd if f2 is None else f2 * xd * xd + f1 * xdd)[..., None]
    # ω_{<i} and α_{<i} (the turning of slot i's axis), all slots at once
    ws = s * phid
    w_before = p.before @ ws
    sd = cross(w_before, s)
    dws = s * phidd + sd * phid
    wv_out[..., p.segs, :] = p.joint_sum @ stack([ws, dws], -3)
    if columns:
        dw_before = p.before @ dws
        sdd = cross(dw_before, s) + cross(w_before, sd)
        c1 = f1[..., None]
        if f2 is None:
            parts = [c1 * s, c1 * sd, c1 * sdd]
        else:
            parts = [c1 * s, (f2 * xd)[..., None] * s + c1 * sd,
                     (f3 * xd * xd + f2 * xdd)[..., None] * s + (2 * f2 * xd)[..., None] * sd + c1 * sdd]
        rows += p.scatter @ stack(parts, -3)


def _exp_map(p: JointPlan, q, qd, qdd, J_out, wv_out, rows) -> None:
    """The exponential-map joints, batched: ``J = exp(r)``, ``S = Jl(r)`` (with ``S'``, ``S''``), ``ω = S r'``,
    ``α = S r'' + S' r'``; ``rows``: ``(..., 3, n, 3)``, S, S', S'' rows to set, or None. ``wv_out`` None:
    ``J`` and the S rows only."""
    pad = lambda x: np.concatenate([x, np.zeros(x.shape[:-1] + (1,))], -1)[..., p.ex_index]  # noqa: E731
    r = pad(q)  # (..., B, 3)
    if wv_out is None:
        J_out[..., p.ex_segs, :, :], S0 = rot.exp_left_jacobian(r)
        if rows is not None:
            rows[..., 0, p.ex_coord, :] = np.swapaxes(S0, -1, -2)[..., p.ex_joint, p.ex_comp, :]
        return
    rd, rdd = pad(qd), pad(qdd)
    J_out[..., p.ex_segs, :, :], S0, S1, S2 = rot.exp_left_jacobian_jet(r, rd, rdd)
    wv_out[..., 0, p.ex_segs, :] = mv(S0, rd)
    wv_out[..., 1, p.ex_segs, :] = mv(S0, rdd) + mv(S1, rd)
    if rows is not None:
        for i, Sx in enumerate((S0, S1, S2)):  # row c of S.T: column p.ex_comp of the joint's Jl
            rows[..., i, p.ex_coord, :] = np.swapaxes(Sx, -1, -2)[..., p.ex_joint, p.ex_comp, :]


def _translations(p: JointPlan, q, qd, qdd, tv_out, rows) -> None:
    """``t = Σ f_i(θ_c) b_i`` of every planned custom joint and its rates into ``tv_out`` (``(..., 3, S, 3)``);
    ``rows``: ``(..., 3, n, 3)``, T, T', T'' rows to add to, or None. ``tv_out`` with one slot (``(..., 1, S,
    3)``): ``t`` and the T rows only (no rates)."""
    tv_out[..., 0, p.tr_segs, :] = p.tr_const
    if not len(p.tr_coord):
        return
    x = q[..., p.tr_coord]
    rates = tv_out.shape[-3] == 3
    f0, f1, f2, f3 = _values(p.tr_slope, p.tr_intercept, p.tr_nonlinear, x, q, rows is not None and rates)
    b = p.tr_axis
    if not rates:
        tv_out[..., 0, p.tr_segs, :] += p.tr_to_seg @ (f0[..., None] * b)
        if rows is not None:
            rows[..., 0, :, :] += p.tr_to_coord @ (f1[..., None] * b)
        return
    xd, xdd = qd[..., p.tr_coord], qdd[..., p.tr_coord]
    acc = f1 * xdd if f2 is None else f1 * xdd + f2 * xd * xd
    tv_out[..., p.tr_segs, :] += p.tr_to_seg @ (stack([f0, f1 * xd, acc], -2)[..., None] * b)
    if rows is not None:
        if f2 is None:
            rows[..., 0, :, :] += p.tr_to_coord @ (f1[..., None] * b)
        else:
            coef = stack([f1, f2 * xd, f3 * xd * xd + f2 * xdd], -2)
            rows += p.tr_to_coord @ (coef[..., None] * b)
