"""Frames evaluated by compiled functions (numba): the forward kinematics of the body's joint plan (with the
velocities and accelerations where a sensor reads them), the readings' residuals and their Jacobian in state
coordinates, whitened, in loop nests.

What they compute is what :meth:`.filter._Frame.measure` computes through :func:`..model.kinematics.forward`
(``columns=True``, with the rates where a sensor reads them), :func:`.assemble.stack` (the sensors'
``evaluate_many``) and the products with ``∂p/∂β`` and ``∂p/∂α``, for frames whose readings are all of the
built-in types (markers, pose sensors, fused IMU orientations, gyroscopes, accelerometers, magnetometers and
goniometers; an IK setup's coordinate tasks are goniometers): the same formulas, one segment, coordinate and
reading at a time, instead of a few hundred small array operations, which were most of a frame's time
(``bench/profile_frame.py``). ``∂x/∂p`` has a few nonzero columns per reading (the offsets of its chain, its own
parameters), so ``∂x/∂β = ∂x/∂p T`` is summed over those rows of ``T`` only, and over their nonzeros (``T`` is
block-sparse: :func:`.observability.block_bases`), not formed as a dense product. The results agree with the
array path to rounding (the order of the floating-point operations differs):
``tests/test_compiled.py`` compares the two on OpenSim's and the built-in bodies.

Three functions, compiled apart so that a frame compiles only what it needs: :func:`_evaluate` (the kinematics
without rates; points, rotations, goniometers), :func:`_kin_rates` (the rates' kinematics) and :func:`_inertial`
(gyroscopes, accelerometers, magnetometers). They take the joints of :mod:`..model.jointplan` (hinges, Euler and
custom joints with unit axes, ball, free and two-axis joints); the custom joints' functions are evaluated in
Python first, as the plan does. The array path takes the rest: a body with a joint the plan leaves to
:meth:`..model.joints.Joint.jet`, a frame with a sensor type of the user's own
(:func:`..sensors.registry.register_sensor_type`), a non-finite state, and every frame with
``KINEFUSE_COMPILED=0`` or without numba. numba is imported when a layout first has such a frame
(:func:`prepare`, before the filter's timed loop), not with kinefuse; the machine code is cached next to this file
(``cache=True``): a machine's first run compiles (about 8 s for marker frames, 7.5 s more for inertial ones),
later runs load it (about 0.35 s with the import).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import numpy as np

from ..model.jointplan import _values, plan_of
from ..model.rotations import _HORNER_TABLE, _SERIES_ANGLE
from ..sensors.accel import Accel
from ..sensors.goniometer import Goniometer
from ..sensors.gyro import Gyro
from ..sensors.magnetometer import Magnetometer
from ..sensors.marker import Marker
from ..sensors.orientation import Orientation
from ..sensors.pose import Pose
from .layout import nonzero_rows

#: False: every frame takes the array path (the reference the tests compare with); the environment variable
#: ``KINEFUSE_COMPILED=0`` sets it at import
ENABLED = os.environ.get("KINEFUSE_COMPILED", "1") != "0"

_kernel = None  # :func:`_evaluate` compiled, once built; False when numba is not there (or cannot cache)
_inertial_kernel = None  # the inertial sensors' and magnetometers' rows (:func:`_inertial`), compiled apart
_rates_kernel = None  # the rates' kinematics (:func:`_kin_rates`), compiled apart


def _get_kernel():
    """The compiled kernels, built on first use; False (every frame on the array path) without numba, or where
    numba has nowhere to cache machine code (neither this package's folder nor the user's cache directory is
    writable: ``NUMBA_CACHE_DIR`` names one), since compiling it in every process would cost more than the
    array path saves on most trials."""
    global _kernel, _inertial_kernel, _rates_kernel
    if _kernel is None:
        try:
            import numba
        except ImportError:  # numba is a dependency; kept for a broken install
            _kernel = False
            return _kernel
        # (the helpers compiled first: numba resolves the kernel's calls to them when compiling it)
        global _rodrigues, _three_rows, _cross_into, _accel_rotation, _jet, _hat_into, _sensor_frame
        global _rotation_bias_columns
        try:
            # (_three_rows inlined: vectorised so; _rodrigues inlined: a marker frame's first call then loads one
            # compiled library from the cache, not two, 0.05-0.1 s of the start-up)
            inline = [numba.njit(cache=True, nogil=True, inline="always")(f) for f in (_three_rows, _rodrigues)]
            helpers = inline + [numba.njit(cache=True, nogil=True)(f)
                                for f in (_cross_into, _accel_rotation, _jet, _hat_into, _sensor_frame,
                                          _rotation_bias_columns)]
            kernel = numba.njit(cache=True, nogil=True)(_evaluate)
            inertial = numba.njit(cache=True, nogil=True)(_inertial)
            rates = numba.njit(cache=True, nogil=True)(_kin_rates)
        except RuntimeError:  # "cannot cache function ...: no locator available"
            _kernel = False
            return _kernel
        (_three_rows, _rodrigues, _cross_into, _accel_rotation, _jet, _hat_into, _sensor_frame,
         _rotation_bias_columns) = helpers
        _kernel, _inertial_kernel, _rates_kernel = kernel, inertial, rates
    return _kernel


@dataclass(frozen=True, eq=False)
class _Kind:
    """The readings of one kind in a frame: points (markers, and the positions of pose sensors), rotations (the
    orientations of pose sensors and of fused IMU orientations) or goniometers. ``W`` parameters each: a
    position (3); a rotation vector and a heading (4; a pose sensor's heading is 0 and not estimated); a gain and
    a bias (2)."""

    key: np.ndarray  # (K,) each reading's segment (points, rotations) or coordinate (goniometers)
    rows: np.ndarray  # (K,) its first row in the frame's residual vector
    prior: np.ndarray  # (K, W) its parameters at their prior means: position, rotation vector, or gain and bias
    flat: np.ndarray  # the estimated entries, as indices into prior.reshape(-1) ...
    pidx: np.ndarray  # ... and into the parameter vector p
    cols: np.ndarray  # (K, W) each parameter's index in p, -1 where not estimated
    at: tuple[int, ...]  # (K,) the reading's sensor, as a position in the frame's sensors
    parts: tuple[slice, ...]  # (K,) the part of that sensor's reading it takes
    width: int  # the components of the reading it takes
    zidx: np.ndarray  # (K * width,) those components' indices in the frame's readings concatenated

    def values(self, p: np.ndarray) -> np.ndarray:
        out = self.prior.copy()
        if self.pidx.size:
            out.reshape(-1)[self.flat] = p[self.pidx]
        return out

    def readings(self, z: np.ndarray) -> np.ndarray:
        """``(K, width)``: this kind's part of ``z``, the frame's readings concatenated in sensor order."""
        return z[self.zidx].reshape(-1, self.width)


@dataclass(frozen=True, eq=False)
class FramePlan:
    """What the compiled evaluation needs of a frame: its :func:`frame_statics` and its readings."""

    body: tuple  # the arrays of the body and its joint plan, in the kernel's argument order
    off_cols: np.ndarray  # (S*3,) index in p of each flattened joint offset, -1 where not estimated
    kinds: tuple[_Kind, ...]  # points, rotations, goniometers, gyroscopes, accelerometers
    noise: np.ndarray  # (m,) the readings' noise stds, in row order
    z: tuple[np.ndarray, ...]  # the readings of each kind: (K, 3), (K, 4), (K, 1), (K, 3), (K, 3)
    rates: bool  # a sensor of the frame reads rates (the kinematics' velocities and accelerations are needed)
    gz: np.ndarray  # (K,) the goniometers' readings, contiguous (as the kernel takes them)


#: the sensor types the kernel takes: per type, the kinds of its readings (0 points, 1 rotations, 2 goniometers,
#: 3 gyroscopes, 4 accelerometers, 5 magnetometers), each with its parameters, the part of the reading and its
#: first row among the sensor's rows
_TAKES = {Marker: ((0, slice(0, 3), slice(0, 3), 0),),
          Pose: ((0, slice(0, 3), slice(0, 3), 0), (1, slice(3, 6), slice(3, 7), 3)),
          Orientation: ((1, slice(0, 4), slice(0, 4), 0),),
          Goniometer: ((2, slice(0, 2), slice(0, 1), 0),),
          Gyro: ((3, slice(0, 6), slice(0, 3), 0),),
          Accel: ((4, slice(0, 9), slice(0, 3), 0),),
          Magnetometer: ((5, slice(0, 7), slice(0, 3), 0),)}
_WIDTH = (3, 4, 2, 6, 9, 7)  # each kind's parameters
_READ = (3, 4, 1, 3, 3, 3)  # each kind's reading components


#: the names of :func:`body_arrays`' items, in the kernel's argument order
_BODY_ARGS = ("segs", "nslot", "slot", "axis", "K", "K2", "coord", "tail_of", "tail", "ex_segs", "ex_index",
              "ex_coord", "ex_joint", "ex_comp", "horner", "series_s", "tr_segs", "tr_const", "tr_row", "tr_coord",
              "tr_axis", "free_segs", "free_first", "free_trans", "is_free", "parents", "frame_R", "ident",
              "coord_segment", "chain_coords", "chain_segments")


def body_arrays(body) -> tuple | None:
    """The body's part of the kernel's arguments (cached on the body), or None if a joint is not planned."""
    out = body.__dict__.get("_compiled_arrays")
    if out is None:
        p = plan_of(body)
        if p.general:
            out = ()
        else:
            n, S = body.ncoords, body.nsegments
            m = len(p.segs)
            nslot = np.zeros(m, dtype=np.int64)
            slot = np.full((m, max(len(p.rows), 1)), -1, dtype=np.int64)
            for i, (r, g0) in enumerate(zip(p.rows, p.start)):
                for j in range(r):
                    slot[j, i] = g0 + j
                    nslot[j] = i + 1
            tail_of = np.full(m, -1, dtype=np.int64)
            tail_of[np.asarray(p.tail_rows, dtype=np.int64)] = np.arange(len(p.tail_rows))
            tr_row = np.argmax(p.tr_to_seg, axis=0).astype(np.int64) if p.tr_to_seg.size else np.zeros(0, np.int64)
            free_segs = np.array([k for k, _ in p.free], dtype=np.int64)
            free_first = np.array([c for _, c in p.free], dtype=np.int64)
            free_trans = np.zeros(n, dtype=np.bool_)
            for c in free_first:
                free_trans[c:c + 3] = True
            is_free = np.zeros(S, dtype=np.bool_)
            is_free[free_segs] = True
            ident = np.array([bool(np.array_equal(F, np.eye(3))) for F in body.frame_R], dtype=np.bool_)
            c64 = lambda a, dt=np.float64: np.array(a, dtype=dt, order="C")  # noqa: E731 (writable copies)
            out = (c64(p.segs, np.int64), nslot, slot, c64(p.axis).reshape(-1, 3), c64(p.K).reshape(-1, 3, 3),
                   c64(p.K2).reshape(-1, 3, 3), c64(p.coord, np.int64), tail_of, c64(p.tail).reshape(-1, 3, 3),
                   c64(p.ex_segs, np.int64), c64(p.ex_index, np.int64).reshape(-1, 3), c64(p.ex_coord, np.int64),
                   c64(p.ex_joint, np.int64), c64(p.ex_comp, np.int64), c64(_HORNER_TABLE),
                   float(_SERIES_ANGLE**2),
                   c64(p.tr_segs, np.int64), c64(p.tr_const).reshape(-1, 3), tr_row, c64(p.tr_coord, np.int64),
                   c64(p.tr_axis).reshape(-1, 3), free_segs, free_first, free_trans, is_free,
                   c64(body.parent_index, np.int64), c64(body.frame_R), ident, c64(body.coord_segment, np.int64),
                   c64(body.chain_coords, np.bool_), c64(body.chain_segments, np.bool_))
        object.__setattr__(body, "_compiled_arrays", out)
    return out or None


def frame_statics(layout, sensors: tuple[int, ...]) -> tuple | None:
    """What :func:`frame_plan` needs of a frame of the sensors ``sensors`` (indices into ``layout.sensors``) that
    does not depend on the readings, or None where the frame takes the array path (a sensor that is not a marker,
    a pose sensor or a goniometer, a joint not planned, no numba)."""
    if not ENABLED or not sensors or any(type(layout.sensors[i]) not in _TAKES for i in sensors):
        return None
    arrays = body_arrays(layout.body)
    if arrays is None or not _get_kernel():
        return None
    S = layout.body.nsegments
    params = layout.params
    off_cols = np.full(3 * S, -1, dtype=np.int64)
    off_cols[np.asarray(params.offset_flat, dtype=np.int64)] = np.arange(len(params.offset_flat))
    own_of = {i: dict(zip(own.tolist(), pidx.tolist())) for i, own, pidx in params.sensor_slices}
    fields = ("key", "rows", "prior", "flat", "pidx", "cols", "at", "parts", "zidx")
    parts: list[dict[str, list]] = [{f: [] for f in fields} for _ in range(6)]
    start = zstart = 0
    for j, i in enumerate(sensors):
        s = layout.sensors[i]
        for kind, psl, zsl, row in _TAKES[type(s)]:
            d = parts[kind]
            b, w = len(d["rows"]), _WIDTH[kind]
            d["key"].append(s.coord if kind == 2 else s.segment)
            d["rows"].append(start + row)
            prior = np.zeros(w)  # (a pose sensor's rotation has no heading: 0, not estimated)
            prior[: psl.stop - psl.start] = s.mean[psl]
            d["prior"].append(prior)
            c = [-1] * w
            for o in range(psl.stop - psl.start):
                pc = own_of.get(i, {}).get(psl.start + o)
                if pc is not None:
                    c[o] = pc
                    d["flat"].append(w * b + o)
                    d["pidx"].append(pc)
            d["cols"].append(c)
            d["at"].append(j)
            d["parts"].append(zsl)
            d["zidx"].extend(range(zstart + zsl.start, zstart + zsl.stop))
        start += s.tangent_dim
        zstart += s.dim
    kinds = []
    for kind, d in enumerate(parts):
        w = _WIDTH[kind]
        ints = lambda a: np.array(a, dtype=np.int64)  # noqa: E731
        kinds.append(_Kind(ints(d["key"]), ints(d["rows"]), np.array(d["prior"], dtype=np.float64).reshape(-1, w),
                           ints(d["flat"]), ints(d["pidx"]), ints(d["cols"]).reshape(-1, w), tuple(d["at"]),
                           tuple(d["parts"]), _READ[kind], ints(d["zidx"])))
    # (every array the kernel takes is writable: numba types a read-only array apart, and would compile the
    # kernel again for it)
    noise = np.concatenate([layout.sensors[i].noise for i in sensors]).astype(np.float64)
    return arrays, off_cols, tuple(kinds), noise, any(layout.sensors[i].reads_rates for i in sensors)


def frame_plan(statics: tuple, present: list[tuple[int, np.ndarray]]) -> FramePlan:
    """The compiled evaluation's plan of a frame: its :func:`frame_statics` and readings ``present`` (sensor,
    reading), in the order of the sensors the statics were made for."""
    arrays, off_cols, kinds, noise, rates = statics
    z = np.concatenate([z for _, z in present]).astype(np.float64, copy=False)
    zs = tuple(k.readings(z) for k in kinds)
    return FramePlan(arrays, off_cols, kinds, noise, zs, rates, np.ascontiguousarray(zs[2][:, 0]))


def evaluate(plan: FramePlan, layout, X: np.ndarray, with_params: bool
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """``(r, H, H_α)`` of the frame at the state ``X``, whitened by the readings' noise, as
    :meth:`.filter._Frame.measure` has them before its decorrelation: the residuals ``z − x`` (``3M``), their
    Jacobian in state coordinates (``3M x N``: ``∂x/∂θ``, and ``∂x/∂p ∂p/∂β`` with ``with_params``) and
    ``∂x/∂p ∂p/∂α`` (``3M x g``). None for a non-finite input (the array path handles it)."""
    L = layout
    n = L.n
    q, beta = X[:n], X[3 * n:]
    pm = L.params.mean
    p_vec = pm + L.T @ beta if L.nparams else pm
    offsets = _prior_offsets(L.body).copy()
    offsets[L.params.offset_flat] = p_vec[: len(L.params.offset_flat)]
    if not math.isfinite(q.sum() + offsets.sum()):
        return None
    (pts, rts, gns, gys, acs, mgs), (pz, rz, _, gyz, acz, mgz) = plan.kinds, plan.z
    rates = plan.rates or bool(mgs.key.size)  # (the magnetometers' rows are the inertial kernel's)
    if rates:
        qd, qdd = np.array(X[n:2 * n]), np.array(X[2 * n:3 * n])
        if not math.isfinite(qd.sum() + qdd.sum()):
            return None
    else:
        qd = qdd = np.zeros(n)
    bp = plan_of(L.body)
    f = _values(bp.slope, bp.intercept, bp.nonlinear, q[bp.coord], q, rates)
    tf = (_values(bp.tr_slope, bp.tr_intercept, bp.tr_nonlinear, q[bp.tr_coord], q, rates) if len(bp.tr_coord)
          else (None,) * 4)
    # (the values and first derivatives always, the higher ones only for the rates' kernel)
    f0, f1, tf0, tf1 = (_writable(v, len(c)) for v, c in ((f[0], bp.coord), (f[1], bp.coord),
                                                         (tf[0], bp.tr_coord), (tf[1], bp.tr_coord)))
    TT, rows = _param_map(L)
    out = _kernel(np.array(q, dtype=np.float64), offsets.reshape(-1, 3), f0, f1, tf0, tf1, *plan.body, plan.off_cols,
                  pts.key, pts.rows, pts.values(p_vec), pts.cols, pz,
                  rts.key, rts.rows, rts.values(p_vec), rts.cols, rz, _up(L.body),
                  gns.key, gns.rows, gns.values(p_vec), gns.cols, plan.gz,
                  plan.noise, TT, *rows, L.nparams, L.size, bool(with_params and L.nparams))
    res, H, Ha = out[:3]
    if rates:  # inertial sensors and magnetometers (compiled apart: frames without them do not wait for them)
        R, RP, RL, p, dvec, h, u, sv = out[3:]
        f2, f3, tf2, tf3 = (_writable(v, len(c)) for v, c in ((f[2], bp.coord), (f[3], bp.coord),
                                                             (tf[2], bp.tr_coord), (tf[3], bp.tr_coord)))
        b = dict(zip(_BODY_ARGS, plan.body))
        kin = _rates_kernel(np.array(q, dtype=np.float64), qd, qdd, f1, f2, f3, tf1, tf2, tf3, b["segs"], b["nslot"],
                            b["slot"], b["coord"], b["ex_segs"], b["ex_index"], b["ex_coord"], b["ex_joint"],
                            b["ex_comp"], b["horner"], b["series_s"], b["tr_segs"], b["tr_row"], b["tr_coord"],
                            b["tr_axis"], b["free_segs"], b["free_first"], b["free_trans"], b["is_free"],
                            b["parents"], b["coord_segment"], RP, RL, dvec, h, u, sv)
        w, vel, dw, acc, hd, hdd, ud, udd = kin
        _inertial_kernel(res, H, Ha, R, p, h, hd, hdd, u, ud, udd, w, vel, dw, acc,
                         b["chain_coords"], b["chain_segments"], b["coord_segment"],
                         b["parents"], plan.off_cols, b["horner"], b["series_s"],
                         np.array(L.body.gravity, dtype=np.float64),
                         gys.key, gys.rows, gys.values(p_vec), gys.cols, gyz,
                         acs.key, acs.rows, acs.values(p_vec), acs.cols, acz,
                         mgs.key, mgs.rows, mgs.values(p_vec), mgs.cols, mgz,
                         np.zeros(3) if L.body.magnetic_field is None else np.array(L.body.magnetic_field, float),
                         plan.noise, TT, *rows, L.nparams, bool(with_params and L.nparams))
    return res, H, Ha


def prepare(layout) -> None:
    """Load (or, on a machine's first run, compile) the kernel before a filter's timed loop, if the layout has
    sensors it evaluates: one evaluation of a frame of all of them at the parameters' prior."""
    ids = tuple(i for i, s in enumerate(layout.sensors) if type(s) in _TAKES)
    statics = frame_statics(layout, ids) if ids else None
    if statics is not None:
        present = [(i, {3: np.zeros(3), 7: np.r_[np.zeros(3), 1.0, np.zeros(3)], 4: np.r_[1.0, np.zeros(3)],
                        1: np.zeros(1)}[layout.sensors[i].dim]) for i in ids]
        evaluate(frame_plan(statics, present), layout, np.zeros(layout.size), True)


def _writable(v, size: int) -> np.ndarray:
    """``v`` as the kernels take it, a writable C-ordered float64 array (numba types a read-only array apart and
    would compile the kernel again for it), without a copy where it is one already; zeros ``(size,)`` for None."""
    if v is None:
        return np.zeros(size)
    if type(v) is np.ndarray and v.dtype == np.float64 and v.flags.c_contiguous and v.flags.writeable:
        return v  # (the kernels only read these)
    return np.array(v, dtype=np.float64)


def _cached(owner, key: str, make):
    """``make()``, kept in the immutable ``owner``'s ``__dict__`` under ``key`` (a body or a layout: frozen, so
    what is derived from it once holds for good)."""
    out = owner.__dict__.get(key)
    if out is None:
        out = make()
        object.__setattr__(owner, key, out)
    return out


def _up(body) -> np.ndarray:
    """The body's up direction as a float64 array (cached on the body; the kernel only reads it)."""
    return _cached(body, "_compiled_up", lambda: np.array(body.up, dtype=np.float64))


def _prior_offsets(body) -> np.ndarray:
    """``body.offsets`` flattened (cached on the body: the property builds it from the segments each time)."""
    return _cached(body, "_compiled_offsets", lambda: np.array(body.offsets, dtype=np.float64).reshape(-1))


def _param_map(layout) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """``[T | T_α]`` (``m_p x (r + g)``, C order; cached on the layout): ``∂p/∂β`` and ``∂p/∂α``, and its
    nonzeros by rows ``(indptr, indices, data)``, which the kernels sum over (``T`` is block-sparse:
    :func:`.observability.block_bases`)."""
    def make():
        TT = np.ascontiguousarray(np.hstack([layout.T, layout.T_alpha]), dtype=np.float64)
        return TT, nonzero_rows(TT)

    return _cached(layout, "_compiled_param_map", make)


def _evaluate(q, offsets, f0, f1, tf0, tf1,
              segs, nslot, slot, axis, K, K2, coord, tail_of, tail,
              ex_segs, ex_index, ex_coord, ex_joint, ex_comp, horner, series_s,
              tr_segs, tr_const, tr_row, tr_coord, tr_axis, free_segs, free_first, free_trans, is_free,
              parents, frame_R, ident, coord_segment, chain_coords, chain_segments,
              off_cols, mseg, mrow, mpos, own_cols, z, rseg, rrow, rrho, rown, rq, up,
              gcoord, grow, gpar, gown_cols, gz, noise, TT, tptr, tidx, tval, nbeta, N, with_params):
    """The kernel, compiled by numba (see the module docstring); the formulas and their order are those of
    :mod:`..model.jointplan`, :func:`..model.kinematics._assemble`, :meth:`..sensors.marker.Marker.evaluate_many`,
    :meth:`..sensors.pose.Pose._linearise`, :meth:`..sensors.orientation.Orientation.jacobian`
    and :meth:`..sensors.goniometer.Goniometer.evaluate_many`. Points (``mseg`` ...: markers and the positions of
    pose sensors), rotations (``rseg`` ...: the orientations of pose sensors and fused IMU orientations) and
    goniometers (``gcoord`` ...), each with its rows, parameters, their columns in ``p`` and its readings.
    Besides the rows, returns what :func:`_kin_rates` and :func:`_inertial` take for a frame with rates."""
    n = q.shape[0]
    S = parents.shape[0]
    M = mseg.shape[0]
    J = np.zeros((S, 3, 3))  # each joint's rotation in its joint frame
    for k in range(S):
        for a in range(3):
            J[k, a, a] = 1.0
    t = np.zeros((S, 3))  # each joint's translation (custom: joint frame; free: parent frame)
    Srows = np.zeros((n, 3))  # per coordinate, its joint-frame rotation axis
    Trows = np.zeros((n, 3))  # ... and translation axis
    sv_all = np.empty((axis.shape[0], 3))  # each rotation slot's axis in its joint frame (for _kin_rates)
    sv = np.empty(3)
    E = np.empty((3, 3))
    Jc = np.empty((3, 3))
    row = np.empty(3)
    # the rotation slots of each planned joint: J = E_0 E_1 ... (then its fixed tail), s_i = J_{<i} a_i
    for j in range(segs.shape[0]):
        for a in range(3):
            for b in range(3):
                Jc[a, b] = 1.0 if a == b else 0.0
        for i in range(nslot[j]):
            g = slot[j, i]
            sn = math.sin(f0[g])
            half = math.sin(0.5 * f0[g])
            v = 2.0 * half * half
            for a in range(3):
                for b in range(3):
                    E[a, b] = (1.0 if a == b else 0.0) + sn * K[g, a, b] + v * K2[g, a, b]
            c = coord[g]
            if i == 0:
                for a in range(3):
                    sv[a] = axis[g, a]
            else:
                for a in range(3):
                    sv[a] = Jc[a, 0] * axis[g, 0] + Jc[a, 1] * axis[g, 1] + Jc[a, 2] * axis[g, 2]
            for a in range(3):
                Srows[c, a] += f1[g] * sv[a]
                sv_all[g, a] = sv[a]
            if i == 0:
                for a in range(3):
                    for b in range(3):
                        Jc[a, b] = E[a, b]
            else:
                for a in range(3):
                    for b in range(3):
                        row[b] = Jc[a, 0] * E[0, b] + Jc[a, 1] * E[1, b] + Jc[a, 2] * E[2, b]
                    for b in range(3):
                        Jc[a, b] = row[b]
        ti = tail_of[j]
        if ti >= 0:
            for a in range(3):
                for b in range(3):
                    row[b] = Jc[a, 0] * tail[ti, 0, b] + Jc[a, 1] * tail[ti, 1, b] + Jc[a, 2] * tail[ti, 2, b]
                for b in range(3):
                    Jc[a, b] = row[b]
        k = segs[j]
        for a in range(3):
            for b in range(3):
                J[k, a, b] = Jc[a, b]
    # the exponential-map joints: J = exp(r) = I + A [r]x + B [r]x², S = Jl(r) = I + B [r]x + C [r]x²
    Kr = np.empty((3, 3))
    Q = np.empty((3, 3))
    r = np.empty(3)
    for e in range(ex_segs.shape[0]):
        for a in range(3):
            ci = ex_index[e, a]
            r[a] = q[ci] if ci < n else 0.0
        A, B, C = _rodrigues(r, horner, series_s, Kr, Q)
        k = ex_segs[e]
        for a in range(3):
            for b in range(3):
                J[k, a, b] = (1.0 if a == b else 0.0) + A * Kr[a, b] + B * Q[a, b]
        for d in range(ex_coord.shape[0]):
            if ex_joint[d] == e:
                cm = ex_comp[d]
                for a in range(3):
                    Srows[ex_coord[d], a] = (1.0 if a == cm else 0.0) + B * Kr[a, cm] + C * Q[a, cm]
    # translations: custom t = const + Σ f_i(θ) b_i (joint frame), free t = (tx, ty, tz) (parent frame)
    for i in range(tr_segs.shape[0]):
        for a in range(3):
            t[tr_segs[i], a] = tr_const[i, a]
    for d in range(tr_coord.shape[0]):
        k = tr_segs[tr_row[d]]
        c = tr_coord[d]
        for a in range(3):
            t[k, a] += tf0[d] * tr_axis[d, a]
            Trows[c, a] += tf1[d] * tr_axis[d, a]
    for i in range(free_segs.shape[0]):
        cf = free_first[i]
        for a in range(3):
            t[free_segs[i], a] = q[cf + a]
            Trows[cf + a, a] = 1.0
    # the tree: R_k = R_l F_k J_k, R_P = R_l F_k, p_k = p_l + R_l o_k + R_T t_k (R_T: R_l for a free joint)
    R = np.empty((S, 3, 3))
    RP = np.empty((S, 3, 3))
    RL = np.empty((S, 3, 3))
    p = np.empty((S, 3))
    dvec_all = np.empty((S, 3))  # each segment's R_l o + R_T t (for _kin_rates)
    for k in range(S):
        l = parents[k]
        for a in range(3):
            for b in range(3):
                RL[k, a, b] = (1.0 if a == b else 0.0) if l < 0 else R[l, a, b]
        if ident[k]:
            for a in range(3):
                for b in range(3):
                    RP[k, a, b] = RL[k, a, b]
        else:
            for a in range(3):
                for b in range(3):
                    RP[k, a, b] = (RL[k, a, 0] * frame_R[k, 0, b] + RL[k, a, 1] * frame_R[k, 1, b]
                                   + RL[k, a, 2] * frame_R[k, 2, b])
        for a in range(3):
            for b in range(3):
                R[k, a, b] = RP[k, a, 0] * J[k, 0, b] + RP[k, a, 1] * J[k, 1, b] + RP[k, a, 2] * J[k, 2, b]
        for a in range(3):
            d_a = RL[k, a, 0] * offsets[k, 0] + RL[k, a, 1] * offsets[k, 1] + RL[k, a, 2] * offsets[k, 2]
            if is_free[k]:
                d_a += RL[k, a, 0] * t[k, 0] + RL[k, a, 1] * t[k, 1] + RL[k, a, 2] * t[k, 2]
            else:
                d_a += RP[k, a, 0] * t[k, 0] + RP[k, a, 1] * t[k, 1] + RP[k, a, 2] * t[k, 2]
            p[k, a] = d_a if l < 0 else p[l, a] + d_a
            dvec_all[k, a] = d_a
    # the columns: h_c = F_c S_c, u_c = F_c T_c, F_c the joint frame (the parent's for a free translation)
    h = np.empty((n, 3))
    u = np.empty((n, 3))
    for c in range(n):
        k = coord_segment[c]
        for a in range(3):
            if free_trans[c]:
                h[c, a] = RL[k, a, 0] * Srows[c, 0] + RL[k, a, 1] * Srows[c, 1] + RL[k, a, 2] * Srows[c, 2]
                u[c, a] = RL[k, a, 0] * Trows[c, 0] + RL[k, a, 1] * Trows[c, 1] + RL[k, a, 2] * Trows[c, 2]
            else:
                h[c, a] = RP[k, a, 0] * Srows[c, 0] + RP[k, a, 1] * Srows[c, 1] + RP[k, a, 2] * Srows[c, 2]
                u[c, a] = RP[k, a, 0] * Trows[c, 0] + RP[k, a, 1] * Trows[c, 1] + RP[k, a, 2] * Trows[c, 2]
    # the points: x = p_k + R_k s, r = (z − x) / σ; ∂x/∂θ_c = h_c × (x − p_c) + u_c on the chain of k;
    # ∂x/∂o_m = R_parent(m) on the chain; ∂x/∂s = R_k
    m_rows = noise.shape[0]
    res = np.empty(m_rows)
    H = np.zeros((m_rows, N))
    Ha = np.zeros((m_rows, TT.shape[1] - nbeta))
    x = np.empty(3)
    rel = np.empty(3)
    width = TT.shape[1]
    c0 = 3 * n
    acc0, acc1, acc2 = np.empty(width), np.empty(width), np.empty(width)
    ecol = np.empty(3 * S + 3, dtype=np.int64)
    evals = np.empty((3, 3 * S + 3))
    for i in range(M):
        k = mseg[i]
        for a in range(3):
            x[a] = p[k, a] + (R[k, a, 0] * mpos[i, 0] + R[k, a, 1] * mpos[i, 1] + R[k, a, 2] * mpos[i, 2])
        for a in range(3):
            res[mrow[i] + a] = (z[i, a] - x[a]) / noise[mrow[i] + a]
        for c in range(n):
            if not chain_coords[k, c]:
                continue
            kc = coord_segment[c]
            for a in range(3):
                rel[a] = x[a] - p[kc, a]
            i0 = mrow[i]
            H[i0, c] = (h[c, 1] * rel[2] - h[c, 2] * rel[1] + u[c, 0]) * (1.0 / noise[i0])
            H[i0 + 1, c] = (h[c, 2] * rel[0] - h[c, 0] * rel[2] + u[c, 1]) * (1.0 / noise[i0 + 1])
            H[i0 + 2, c] = (h[c, 0] * rel[1] - h[c, 1] * rel[0] + u[c, 2]) * (1.0 / noise[i0 + 2])
        if not with_params:
            continue
        # ∂x/∂p has a few nonzero columns per point (the offsets of its chain, its placement): their values and
        # columns, summed over the rows of [T | T_α] by _three_rows
        ne = 0
        for m in range(S):
            if not chain_segments[k, m]:
                continue
            l = parents[m]
            for b in range(3):
                col = off_cols[3 * m + b]
                if col < 0:
                    continue
                ecol[ne] = col
                for a in range(3):
                    evals[a, ne] = ((1.0 if a == b else 0.0) if l < 0 else R[l, a, b]) * (1.0 / noise[mrow[i] + a])
                ne += 1
        for o in range(3):
            col = own_cols[i, o]
            if col < 0:
                continue
            ecol[ne] = col
            for a in range(3):
                evals[a, ne] = R[k, a, o] * (1.0 / noise[mrow[i] + a])
            ne += 1
        _three_rows(H, Ha, mrow[i], ecol, evals, ne, TT, tptr, tidx, tval, nbeta, c0, acc0, acc1, acc2)
    # the rotations: R_pred = Rv(ψ) R_k exp(ρ) (Rv a turn by the heading ψ about the vertical; a pose sensor's
    # ψ is 0), r = log(conj(q_pred) ⊗ q_meas) / σ; ∂/∂θ_c = Jl(r)⁻¹ R_predᵀ Rv h_c on the chain of k;
    # ∂/∂ρ = Jl(r)⁻¹ Jr(ρ), ∂/∂ψ = Jl(r)⁻¹ R_predᵀ up
    Rp = np.empty((3, 3))
    Rv = np.empty((3, 3))
    RvR = np.empty((3, 3))
    Jr = np.empty((3, 3))
    Ji = np.empty((3, 3))
    Mt = np.empty((3, 3))
    qp = np.empty(4)
    for i in range(rseg.shape[0]):
        k = rseg[i]
        i0 = rrow[i]
        # Rv = exp(ψ up), by the same Rodrigues coefficients as the rotation vectors
        psi = rrho[i, 3]
        for a in range(3):
            r[a] = psi * up[a]
        A, B, _ = _rodrigues(r, horner, series_s, Kr, Q)
        for a in range(3):
            for b in range(3):
                Rv[a, b] = (1.0 if a == b else 0.0) + A * Kr[a, b] + B * Q[a, b]
        for a in range(3):
            for b in range(3):
                RvR[a, b] = Rv[a, 0] * R[k, 0, b] + Rv[a, 1] * R[k, 1, b] + Rv[a, 2] * R[k, 2, b]
        for a in range(3):
            r[a] = rrho[i, a]
        A, B, C = _rodrigues(r, horner, series_s, Kr, Q)
        for a in range(3):
            for b in range(3):
                E[a, b] = (1.0 if a == b else 0.0) + A * Kr[a, b] + B * Q[a, b]
                Jr[a, b] = (1.0 if a == b else 0.0) - B * Kr[a, b] + C * Q[a, b]  # Jr(ρ) = Jl(−ρ)
        for a in range(3):
            for b in range(3):
                Rp[a, b] = RvR[a, 0] * E[0, b] + RvR[a, 1] * E[1, b] + RvR[a, 2] * E[2, b]
        # q_pred (Shepperd's method, w >= 0, normalised)
        tr = Rp[0, 0] + Rp[1, 1] + Rp[2, 2]
        best, kk = tr, 0
        for d in range(3):
            if Rp[d, d] > best:
                best, kk = Rp[d, d], d + 1
        if kk == 0:
            sq = 2 * math.sqrt(1 + tr)
            qp[0], qp[1] = sq / 4, (Rp[2, 1] - Rp[1, 2]) / sq
            qp[2], qp[3] = (Rp[0, 2] - Rp[2, 0]) / sq, (Rp[1, 0] - Rp[0, 1]) / sq
        else:
            d0 = kk - 1
            d1, d2 = (d0 + 1) % 3, (d0 + 2) % 3
            sq = 2 * math.sqrt(1 + Rp[d0, d0] - Rp[d1, d1] - Rp[d2, d2])
            qp[0] = (Rp[d2, d1] - Rp[d1, d2]) / sq
            qp[1 + d0] = sq / 4
            qp[1 + d1] = (Rp[d1, d0] + Rp[d0, d1]) / sq
            qp[1 + d2] = (Rp[d2, d0] + Rp[d0, d2]) / sq
        if qp[0] < 0:
            for d in range(4):
                qp[d] = -qp[d]
        nq = math.sqrt(qp[0] * qp[0] + qp[1] * qp[1] + qp[2] * qp[2] + qp[3] * qp[3])
        for d in range(4):
            qp[d] = qp[d] / nq
        # conj(q_pred) ⊗ q_meas, and its rotation vector
        aw, ax, ay, az = qp[0], -qp[1], -qp[2], -qp[3]
        bw, bx, by, bz = rq[i, 0], rq[i, 1], rq[i, 2], rq[i, 3]
        qw = aw * bw - ax * bx - ay * by - az * bz
        vx = aw * bx + ax * bw + ay * bz - az * by
        vy = aw * by - ax * bz + ay * bw + az * bx
        vz = aw * bz + ax * by - ay * bx + az * bw
        if qw < 0:
            qw, vx, vy, vz = -qw, -vx, -vy, -vz
        nv = math.sqrt(vx * vx + vy * vy + vz * vz)
        if nv > 1e-9:
            fq = 2 * math.atan2(nv, qw) / nv
        else:
            ww = qw if qw > 0 else 1.0
            fq = 2 / ww * (1 - nv * nv / (3 * ww * ww))
        rx, ry, rz = fq * vx, fq * vy, fq * vz
        res[i0] = rx / noise[i0]
        res[i0 + 1] = ry / noise[i0 + 1]
        res[i0 + 2] = rz / noise[i0 + 2]
        # Jl(r)⁻¹ = I − [r]x / 2 + D [r]x²
        sr = rx * rx + ry * ry + rz * rz
        if sr > 0.25:
            tt = math.sqrt(sr)
            Dc = 1 / tt**2 - (1 + math.cos(tt)) / (2 * tt * math.sin(tt))
        else:
            Dc = 1.0 / 12 + sr / 720 + sr**2 / 30240 + sr**3 / 1209600
        Kr[0, 0], Kr[0, 1], Kr[0, 2] = 0.0, -rz, ry
        Kr[1, 0], Kr[1, 1], Kr[1, 2] = rz, 0.0, -rx
        Kr[2, 0], Kr[2, 1], Kr[2, 2] = -ry, rx, 0.0
        for a in range(3):
            for b in range(3):
                Q[a, b] = Kr[a, 0] * Kr[0, b] + Kr[a, 1] * Kr[1, b] + Kr[a, 2] * Kr[2, b]
        for a in range(3):
            for b in range(3):
                Ji[a, b] = (1.0 if a == b else 0.0) - 0.5 * Kr[a, b] + Dc * Q[a, b]
        for a in range(3):  # Jl(r)⁻¹ R_predᵀ
            for b in range(3):
                Mt[a, b] = Ji[a, 0] * Rp[b, 0] + Ji[a, 1] * Rp[b, 1] + Ji[a, 2] * Rp[b, 2]
        for a in range(3):  # the heading's column, Jl(r)⁻¹ R_predᵀ up, kept in Jr's place until it is needed
            E[a, 0] = Mt[a, 0] * up[0] + Mt[a, 1] * up[1] + Mt[a, 2] * up[2]
        for a in range(3):  # ... then Jl(r)⁻¹ R_predᵀ Rv
            for b in range(3):
                row[b] = Mt[a, 0] * Rv[0, b] + Mt[a, 1] * Rv[1, b] + Mt[a, 2] * Rv[2, b]
            for b in range(3):
                Mt[a, b] = row[b]
        for c in range(n):
            if not chain_coords[k, c]:
                continue
            for a in range(3):
                H[i0 + a, c] = (Mt[a, 0] * h[c, 0] + Mt[a, 1] * h[c, 1] + Mt[a, 2] * h[c, 2]) * (1.0 / noise[i0 + a])
        if not with_params:
            continue
        ne = 0
        for o in range(4):
            col = rown[i, o]
            if col < 0:
                continue
            ecol[ne] = col
            for a in range(3):  # (Jl(r)⁻¹ Jr(ρ))[a, o]; the heading's Jl(r)⁻¹ R_predᵀ up
                v = (Ji[a, 0] * Jr[0, o] + Ji[a, 1] * Jr[1, o] + Ji[a, 2] * Jr[2, o]) if o < 3 else E[a, 0]
                evals[a, ne] = v * (1.0 / noise[i0 + a])
            ne += 1
        if ne == 0:
            continue
        _three_rows(H, Ha, i0, ecol, evals, ne, TT, tptr, tidx, tval, nbeta, c0, acc0, acc1, acc2)
    # the goniometers: reading gain θ_c + bias; ∂/∂θ_c = gain, ∂/∂gain = θ_c, ∂/∂bias = 1
    for i in range(grow.shape[0]):
        j = grow[i]
        c = gcoord[i]
        res[j] = (gz[i] - (gpar[i, 0] * q[c] + gpar[i, 1])) / noise[j]
        H[j, c] = gpar[i, 0] * (1.0 / noise[j])
        if not with_params:
            continue
        for jj in range(width):
            acc0[jj] = 0.0
        for o in range(2):
            col = gown_cols[i, o]
            if col >= 0:
                v = (q[c] if o == 0 else 1.0) * (1.0 / noise[j])
                for k in range(tptr[col], tptr[col + 1]):
                    acc0[tidx[k]] += v * tval[k]
        for jj in range(nbeta):
            H[j, c0 + jj] = acc0[jj]
        for jj in range(nbeta, width):
            Ha[j, jj - nbeta] = acc0[jj]
    return res, H, Ha, R, RP, RL, p, dvec_all, h, u, sv_all


def _rodrigues(r, horner, series_s, Kr, Q):
    """The Rodrigues coefficients ``A, B, C`` of ``|r|²`` (:func:`..model.rotations._abc_scalar`: the series
    below ``series_s``, the closed forms beyond), with ``Kr = [r]x`` and ``Q = [r]x²`` filled in."""
    ss = r[0] * r[0] + r[1] * r[1] + r[2] * r[2]
    if ss < series_s:
        A = 0.0
        B = 0.0
        C = 0.0
        for col in range(horner.shape[1]):
            A = A * ss + horner[0, col]
            B = B * ss + horner[1, col]
            C = C * ss + horner[2, col]
    else:
        th = math.sqrt(ss)
        st, ct = math.sin(th), math.cos(th)
        A = st / th
        B = (1 - ct) / th**2
        C = (th - st) / th**3
    Kr[0, 0], Kr[0, 1], Kr[0, 2] = 0.0, -r[2], r[1]
    Kr[1, 0], Kr[1, 1], Kr[1, 2] = r[2], 0.0, -r[0]
    Kr[2, 0], Kr[2, 1], Kr[2, 2] = -r[1], r[0], 0.0
    for a in range(3):
        for b in range(3):
            Q[a, b] = Kr[a, 0] * Kr[0, b] + Kr[a, 1] * Kr[1, b] + Kr[a, 2] * Kr[2, b]
    return A, B, C


def _three_rows(H, Ha, i0, ecol, evals, ne, TT, tptr, tidx, tval, nbeta, c0, acc0, acc1, acc2):
    """Rows ``i0 .. i0 + 2`` of ``H``'s parameter columns (from ``c0``) and of ``H_α``: ``∂r/∂p [T | T_α]`` for a
    reading whose ``∂r/∂p`` has the ``ne`` nonzero columns ``ecol`` with the values ``evals`` (3 x ne), over the
    nonzeros of those rows of ``[T | T_α]`` (``tptr, tidx, tval``, by rows as a CSR matrix has them; ``TT`` gives
    the width). Summed into the local rows ``acc*`` first (inlined; sums into ``H`` itself were 0.21 against 0.065
    ms per gait2354 evaluation when the rows were dense, the compiler not knowing that ``H`` and ``T`` are apart)."""
    width = TT.shape[1]
    for j in range(width):
        acc0[j] = 0.0
        acc1[j] = 0.0
        acc2[j] = 0.0
    for e in range(ne):
        row = ecol[e]
        v0, v1, v2 = evals[0, e], evals[1, e], evals[2, e]
        for k in range(tptr[row], tptr[row + 1]):  # (the row's nonzeros only: T is block-sparse)
            j = tidx[k]
            t_j = tval[k]
            acc0[j] += v0 * t_j
            acc1[j] += v1 * t_j
            acc2[j] += v2 * t_j
    for j in range(nbeta):
        H[i0, c0 + j] = acc0[j]
        H[i0 + 1, c0 + j] = acc1[j]
        H[i0 + 2, c0 + j] = acc2[j]
    for j in range(nbeta, width):
        Ha[i0, j - nbeta] = acc0[j]
        Ha[i0 + 1, j - nbeta] = acc1[j]
        Ha[i0 + 2, j - nbeta] = acc2[j]


def _cross_into(a, b, out):
    """``out = a × b`` (3-vectors)."""
    out[0] = a[1] * b[2] - a[2] * b[1]
    out[1] = a[2] * b[0] - a[0] * b[2]
    out[2] = a[0] * b[1] - a[1] * b[0]


def _accel_rotation(wv, dwv, Rm, Kw, out):
    """``out = ([α]x + [ω]x²) R`` for ``α = dwv``, ``ω = wv`` (``Kw`` scratch)."""
    Kw[0, 0], Kw[0, 1], Kw[0, 2] = 0.0, -wv[2], wv[1]
    Kw[1, 0], Kw[1, 1], Kw[1, 2] = wv[2], 0.0, -wv[0]
    Kw[2, 0], Kw[2, 1], Kw[2, 2] = -wv[1], wv[0], 0.0
    for a in range(3):
        for b in range(3):
            out[a, b] = Kw[a, 0] * Kw[0, b] + Kw[a, 1] * Kw[1, b] + Kw[a, 2] * Kw[2, b]
    out[0, 1] -= dwv[2]
    out[0, 2] += dwv[1]
    out[1, 0] += dwv[2]
    out[1, 2] -= dwv[0]
    out[2, 0] -= dwv[1]
    out[2, 1] += dwv[0]
    for a in range(3):
        r0 = out[a, 0] * Rm[0, 0] + out[a, 1] * Rm[1, 0] + out[a, 2] * Rm[2, 0]
        r1 = out[a, 0] * Rm[0, 1] + out[a, 1] * Rm[1, 1] + out[a, 2] * Rm[2, 1]
        r2 = out[a, 0] * Rm[0, 2] + out[a, 1] * Rm[1, 2] + out[a, 2] * Rm[2, 2]
        out[a, 0], out[a, 1], out[a, 2] = r0, r1, r2


def _jet(r, rd, rdd, B0, C0, horner, series_s, K0, Q0, K1, K2, Q1, Q2, J0, J1, J2):
    """``Jl(r)`` and its two time derivatives along ``r(t)`` (``rotations._left_jacobian_jet``), with ``B0``,
    ``C0``, ``K0 = [r]x`` and ``Q0 = [r]x²`` given (:func:`_rodrigues`); the s-derivatives of B and C from the
    Horner rows 4, 5 (first) and 7, 8 (second) of ``horner``, or their closed forms beyond ``series_s``."""
    ss = r[0] * r[0] + r[1] * r[1] + r[2] * r[2]
    s1 = 2 * (r[0] * rd[0] + r[1] * rd[1] + r[2] * rd[2])
    s2 = 2 * ((rd[0] * rd[0] + rd[1] * rd[1] + rd[2] * rd[2]) + (r[0] * rdd[0] + r[1] * rdd[1] + r[2] * rdd[2]))
    if ss < series_s:
        Bs = 0.0
        Cs = 0.0
        Bss = 0.0
        Css = 0.0
        for col in range(horner.shape[1]):
            Bs = Bs * ss + horner[4, col]
            Cs = Cs * ss + horner[5, col]
            Bss = Bss * ss + horner[7, col]
            Css = Css * ss + horner[8, col]
    else:
        t = math.sqrt(ss)
        sn, cs = math.sin(t), math.cos(t)
        b1 = sn / t**2 - 2 * (1 - cs) / t**3
        c1 = (1 - cs) / t**3 - 3 * (t - sn) / t**4
        b2 = cs / t**2 - 4 * sn / t**3 + 6 * (1 - cs) / t**4
        c2 = sn / t**3 - 6 * (1 - cs) / t**4 + 12 * (t - sn) / t**5
        Bs, Cs = b1 / (2 * t), c1 / (2 * t)
        Bss, Css = (b2 - b1 / t) / (4 * t**2), (c2 - c1 / t) / (4 * t**2)
    B1, C1 = Bs * s1, Cs * s1
    B2, C2 = Bss * s1**2 + Bs * s2, Css * s1**2 + Cs * s2
    K1[0, 0], K1[0, 1], K1[0, 2] = 0.0, -rd[2], rd[1]
    K1[1, 0], K1[1, 1], K1[1, 2] = rd[2], 0.0, -rd[0]
    K1[2, 0], K1[2, 1], K1[2, 2] = -rd[1], rd[0], 0.0
    K2[0, 0], K2[0, 1], K2[0, 2] = 0.0, -rdd[2], rdd[1]
    K2[1, 0], K2[1, 1], K2[1, 2] = rdd[2], 0.0, -rdd[0]
    K2[2, 0], K2[2, 1], K2[2, 2] = -rdd[1], rdd[0], 0.0
    for a in range(3):
        for b in range(3):
            k10 = K1[a, 0] * K0[0, b] + K1[a, 1] * K0[1, b] + K1[a, 2] * K0[2, b]
            k01 = K0[a, 0] * K1[0, b] + K0[a, 1] * K1[1, b] + K0[a, 2] * K1[2, b]
            Q1[a, b] = k10 + k01
            k20 = K2[a, 0] * K0[0, b] + K2[a, 1] * K0[1, b] + K2[a, 2] * K0[2, b]
            k11 = K1[a, 0] * K1[0, b] + K1[a, 1] * K1[1, b] + K1[a, 2] * K1[2, b]
            k02 = K0[a, 0] * K2[0, b] + K0[a, 1] * K2[1, b] + K0[a, 2] * K2[2, b]
            Q2[a, b] = k20 + 2 * k11 + k02
    for a in range(3):
        for b in range(3):
            J0[a, b] = (1.0 if a == b else 0.0) + B0 * K0[a, b] + C0 * Q0[a, b]
            J1[a, b] = B1 * K0[a, b] + B0 * K1[a, b] + C1 * Q0[a, b] + C0 * Q1[a, b]
            J2[a, b] = (B2 * K0[a, b] + 2 * B1 * K1[a, b] + B0 * K2[a, b]
                        + C2 * Q0[a, b] + 2 * C1 * Q1[a, b] + C0 * Q2[a, b])


def _inertial(res, H, Ha, R, p, h, hd, hdd, u, ud, udd, w, vel, dw, acc, chain_coords, chain_segments, coord_segment,
              parents, off_cols, horner, series_s, gravity, ycoord_seg, yrow, ypar, yown, yz,
              aseg, arow, apar, aown, areading, bseg, brow, bpar, bown, breading, field, noise, TT, tptr, tidx, tval,
              nbeta, with_params):
    """The rows of a frame's gyroscopes, accelerometers and magnetometers, into ``res``, ``H`` and ``H_α`` (from
    the kinematics of :func:`_evaluate` and :func:`_kin_rates`): compiled apart, so that frames without them do not
    wait for it."""
    n = h.shape[0]
    S = parents.shape[0]
    c0 = 3 * n
    r = np.empty(3)
    Kr = np.empty((3, 3))
    Q = np.empty((3, 3))
    Jr = np.empty((3, 3))
    x = np.empty(3)
    rel = np.empty(3)
    sv = np.empty(3)
    tmp3 = np.empty(3)
    wlc = np.empty(3)
    dwlc = np.empty(3)
    y0 = np.empty(3)
    z0 = np.empty(3)
    z1 = np.empty(3)
    ecol = np.empty(3 * S + 9, dtype=np.int64)
    evals = np.empty((3, 3 * S + 9))
    width = TT.shape[1]
    acc0, acc1, acc2 = np.empty(width), np.empty(width), np.empty(width)
    # the gyroscopes: reading y + bias, y = M ω_k with M = R_sᵀ R_kᵀ (R_s = exp(ρ)); ∂/∂θ_c = M ḣ_c and
    # ∂/∂θ'_c = M h_c on the chain; ∂/∂ρ = [y]x Jr(ρ), ∂/∂bias = I
    Mk = np.empty((3, 3))
    Rs = np.empty((3, 3))
    yv = np.empty(3)
    for i in range(ycoord_seg.shape[0]):
        k = ycoord_seg[i]
        i0 = yrow[i]
        for a in range(3):
            r[a] = ypar[i, a]
        _sensor_frame(r, R[k], horner, series_s, Kr, Q, Rs, Jr, Mk)
        for a in range(3):
            yv[a] = Mk[a, 0] * w[k, 0] + Mk[a, 1] * w[k, 1] + Mk[a, 2] * w[k, 2]
            res[i0 + a] = (yz[i, a] - (yv[a] + ypar[i, 3 + a])) / noise[i0 + a]
        for c in range(n):
            if not chain_coords[k, c]:
                continue
            for a in range(3):
                inv = 1.0 / noise[i0 + a]
                H[i0 + a, c] = (Mk[a, 0] * hd[c, 0] + Mk[a, 1] * hd[c, 1] + Mk[a, 2] * hd[c, 2]) * inv
                H[i0 + a, n + c] = (Mk[a, 0] * h[c, 0] + Mk[a, 1] * h[c, 1] + Mk[a, 2] * h[c, 2]) * inv
        if not with_params:
            continue
        _hat_into(yv, Kr)  # [y]x
        ne = _rotation_bias_columns(yown[i], 6, 1.0, Kr, Jr, yv, noise, i0, ecol, evals)
        if ne:
            _three_rows(H, Ha, i0, ecol, evals, ne, TT, tptr, tidx, tval, nbeta, c0, acc0, acc1, acc2)
    # the accelerometers: reading M (ẍ − g) + bias, x = p_k + R_k s (kinematics.point and point_jacobian,
    # sensors.accel.Accel.jacobian)
    xdv = np.empty(3)
    xddv = np.empty(3)
    dk = np.empty(3)
    fv = np.empty(3)
    Ok = np.empty((3, 3))
    Jv = np.empty(3)
    Jdv = np.empty(3)
    Jddv = np.empty(3)
    reld = np.empty(3)
    reldd = np.empty(3)
    hc = np.empty(3)
    hdc = np.empty(3)
    hddc = np.empty(3)
    for i in range(aseg.shape[0]):
        k = aseg[i]
        i0 = arow[i]
        for a in range(3):
            dk[a] = R[k, a, 0] * apar[i, 0] + R[k, a, 1] * apar[i, 1] + R[k, a, 2] * apar[i, 2]
        for a in range(3):
            x[a] = p[k, a] + dk[a]
            wlc[a] = w[k, a]
            dwlc[a] = dw[k, a]
        _cross_into(wlc, dk, y0)  # ω × d
        _cross_into(dwlc, dk, z0)  # α × d
        _cross_into(wlc, y0, z1)  # ω × (ω × d)
        for a in range(3):
            xdv[a] = vel[k, a] + y0[a]
            xddv[a] = acc[k, a] + z0[a] + z1[a]
            fv[a] = xddv[a] - gravity[a]
        for a in range(3):
            r[a] = apar[i, 3 + a]
        _sensor_frame(r, R[k], horner, series_s, Kr, Q, Rs, Jr, Mk)
        for a in range(3):
            yv[a] = Mk[a, 0] * fv[0] + Mk[a, 1] * fv[1] + Mk[a, 2] * fv[2]
            res[i0 + a] = (areading[i, a] - (yv[a] + apar[i, 6 + a])) / noise[i0 + a]
        for c in range(n):
            if not chain_coords[k, c]:
                continue
            kc = coord_segment[c]
            for a in range(3):
                rel[a] = x[a] - p[kc, a]
                reld[a] = xdv[a] - vel[kc, a]
                reldd[a] = xddv[a] - acc[kc, a]
                hc[a] = h[c, a]
                hdc[a] = hd[c, a]
                hddc[a] = hdd[c, a]
            # J = h × rel + u, J' = ḣ × rel + h × rel' + u', J'' = ḧ × rel + 2 ḣ × rel' + h × rel'' + u''
            _cross_into(hc, rel, Jv)
            _cross_into(hdc, rel, Jdv)
            _cross_into(hc, reld, tmp3)
            for a in range(3):
                Jv[a] += u[c, a]
                Jdv[a] += tmp3[a] + ud[c, a]
            _cross_into(hddc, rel, Jddv)
            _cross_into(hdc, reld, tmp3)
            _cross_into(hc, reldd, sv)
            for a in range(3):
                Jddv[a] += 2 * tmp3[a] + sv[a] + udd[c, a]
            _cross_into(hc, fv, tmp3)  # ∂(M f)/∂θ_c = M (J'' − h × f): R_kᵀ turns with θ_c too
            for a in range(3):
                Jddv[a] -= tmp3[a]
            for a in range(3):
                inv = 1.0 / noise[i0 + a]
                H[i0 + a, c] = (Mk[a, 0] * Jddv[0] + Mk[a, 1] * Jddv[1] + Mk[a, 2] * Jddv[2]) * inv
                H[i0 + a, n + c] = 2 * (Mk[a, 0] * Jdv[0] + Mk[a, 1] * Jdv[1] + Mk[a, 2] * Jdv[2]) * inv
                H[i0 + a, 2 * n + c] = (Mk[a, 0] * Jv[0] + Mk[a, 1] * Jv[1] + Mk[a, 2] * Jv[2]) * inv
        if not with_params:
            continue
        ne = 0
        # the offsets on the chain: M ([α_l]x + [ω_l]x²) R_l (zero for a root)
        for m in range(S):
            if not chain_segments[k, m]:
                continue
            l = parents[m]
            if l < 0:
                continue
            _accel_rotation(w[l], dw[l], R[l], Kr, Ok)
            for b in range(3):
                col = off_cols[3 * m + b]
                if col < 0:
                    continue
                ecol[ne] = col
                for a in range(3):
                    evals[a, ne] = ((Mk[a, 0] * Ok[0, b] + Mk[a, 1] * Ok[1, b] + Mk[a, 2] * Ok[2, b])
                                    * (1.0 / noise[i0 + a]))
                ne += 1
        # its own: the position M ([α_k]x + [ω_k]x²) R_k, the rotation [M f]x Jr(ρ), the bias I
        _accel_rotation(w[k], dw[k], R[k], Kr, Ok)
        for a in range(3):
            for b in range(3):
                Q[a, b] = Mk[a, 0] * Ok[0, b] + Mk[a, 1] * Ok[1, b] + Mk[a, 2] * Ok[2, b]
        _hat_into(yv, Kr)  # [M f]x
        for o in range(9):
            col = aown[i, o]
            if col < 0:
                continue
            ecol[ne] = col
            for a in range(3):
                if o < 3:
                    val = Q[a, o]
                elif o < 6:
                    val = Kr[a, 0] * Jr[0, o - 3] + Kr[a, 1] * Jr[1, o - 3] + Kr[a, 2] * Jr[2, o - 3]
                else:
                    val = 1.0 if a == o - 6 else 0.0
                evals[a, ne] = val * (1.0 / noise[i0 + a])
            ne += 1
        if ne:
            _three_rows(H, Ha, i0, ecol, evals, ne, TT, tptr, tidx, tval, nbeta, c0, acc0, acc1, acc2)
    # the magnetometers: reading gain y + bias, y = M m (M = R_sᵀ R_kᵀ, m the field); ∂/∂θ_c = −gain M (h_c × m)
    # on the chain; ∂/∂ρ = gain [y]x Jr(ρ), ∂/∂bias = I, ∂/∂gain = y
    for i in range(bseg.shape[0]):
        k = bseg[i]
        i0 = brow[i]
        gain = bpar[i, 6]
        for a in range(3):
            r[a] = bpar[i, a]
        _sensor_frame(r, R[k], horner, series_s, Kr, Q, Rs, Jr, Mk)
        for a in range(3):
            yv[a] = Mk[a, 0] * field[0] + Mk[a, 1] * field[1] + Mk[a, 2] * field[2]
            res[i0 + a] = (breading[i, a] - (gain * yv[a] + bpar[i, 3 + a])) / noise[i0 + a]
        for c in range(n):
            if not chain_coords[k, c]:
                continue
            for a in range(3):
                hc[a] = h[c, a]
            _cross_into(hc, field, tmp3)
            for a in range(3):
                H[i0 + a, c] = (-gain * (Mk[a, 0] * tmp3[0] + Mk[a, 1] * tmp3[1] + Mk[a, 2] * tmp3[2])
                                * (1.0 / noise[i0 + a]))
        if not with_params:
            continue
        _hat_into(yv, Kr)  # [y]x
        ne = _rotation_bias_columns(bown[i], 7, gain, Kr, Jr, yv, noise, i0, ecol, evals)
        if ne:
            _three_rows(H, Ha, i0, ecol, evals, ne, TT, tptr, tidx, tval, nbeta, c0, acc0, acc1, acc2)

def _kin_rates(q, qd, qdd, f1, f2, f3, tf1, tf2, tf3, segs, nslot, slot, coord, ex_segs, ex_index, ex_coord,
               ex_joint, ex_comp, horner, series_s, tr_segs, tr_row, tr_coord, tr_axis, free_segs, free_first,
               free_trans, is_free, parents, coord_segment, RP, RL, dvec_all, h, u, sv_all):
    """The rates' kinematics of a frame whose sensors read them (:func:`..model.kinematics.forward`'s ``v``,
    ``a``, ``w``, ``dw`` and the columns' time derivatives), from what :func:`_evaluate` returns: compiled apart,
    so that frames without rates do not wait for it. Returns ``(ω, v, α, a, ḣ, ḧ, u̇, ü)``."""
    n = q.shape[0]
    S = parents.shape[0]
    Sd = np.zeros((n, 3))  # the rows' time derivatives
    Sdd = np.zeros((n, 3))
    Td = np.zeros((n, 3))
    Tdd = np.zeros((n, 3))
    wj = np.zeros((S, 3))  # each joint's S θ' and S θ'' + S' θ' (its frame)
    dwj = np.zeros((S, 3))
    td = np.zeros((S, 3))  # each joint's translation's rates
    tdd = np.zeros((S, 3))
    sv = np.empty(3)
    wb = np.empty(3)
    dwb = np.empty(3)
    sdv = np.empty(3)
    sddv = np.empty(3)
    tmp3 = np.empty(3)
    # the rotation slots: ω_{<i} (wb) and α_{<i} (dwb) turn the axis: ṡ = ω_{<i} × s, s̈ = α_{<i} × s + ω_{<i} × ṡ
    for j in range(segs.shape[0]):
        for a in range(3):
            wb[a] = 0.0
            dwb[a] = 0.0
        for i in range(nslot[j]):
            g = slot[j, i]
            c = coord[g]
            for a in range(3):
                sv[a] = sv_all[g, a]
            xd, xdd = qd[c], qdd[c]
            phid = f1[g] * xd
            phidd = f2[g] * xd * xd + f1[g] * xdd
            _cross_into(wb, sv, sdv)
            _cross_into(dwb, sv, sddv)
            _cross_into(wb, sdv, tmp3)
            for a in range(3):
                sddv[a] += tmp3[a]
            for a in range(3):
                Sd[c, a] += f2[g] * xd * sv[a] + f1[g] * sdv[a]
                Sdd[c, a] += (f3[g] * xd * xd + f2[g] * xdd) * sv[a] + 2 * f2[g] * xd * sdv[a] + f1[g] * sddv[a]
            for a in range(3):
                wb[a] += sv[a] * phid
                dwb[a] += sv[a] * phidd + sdv[a] * phid
        k = segs[j]
        for a in range(3):
            wj[k, a] = wb[a]
            dwj[k, a] = dwb[a]
    # the exponential-map joints: Jl(r(t)) and its two time derivatives (rotations.exp_left_jacobian_jet)
    Kr = np.empty((3, 3))
    Q = np.empty((3, 3))
    r = np.empty(3)
    rd = np.empty(3)
    rdd = np.empty(3)
    K1 = np.empty((3, 3))
    K2 = np.empty((3, 3))
    Q1 = np.empty((3, 3))
    Q2 = np.empty((3, 3))
    J0 = np.empty((3, 3))
    J1 = np.empty((3, 3))
    J2 = np.empty((3, 3))
    for e in range(ex_segs.shape[0]):
        for a in range(3):
            ci = ex_index[e, a]
            r[a] = q[ci] if ci < n else 0.0
            rd[a] = qd[ci] if ci < n else 0.0
            rdd[a] = qdd[ci] if ci < n else 0.0
        _, B, C = _rodrigues(r, horner, series_s, Kr, Q)
        _jet(r, rd, rdd, B, C, horner, series_s, Kr, Q, K1, K2, Q1, Q2, J0, J1, J2)
        k = ex_segs[e]
        for a in range(3):
            wj[k, a] = J0[a, 0] * rd[0] + J0[a, 1] * rd[1] + J0[a, 2] * rd[2]
            dwj[k, a] = (J0[a, 0] * rdd[0] + J0[a, 1] * rdd[1] + J0[a, 2] * rdd[2]
                         + J1[a, 0] * rd[0] + J1[a, 1] * rd[1] + J1[a, 2] * rd[2])
        for d in range(ex_coord.shape[0]):
            if ex_joint[d] == e:
                cm = ex_comp[d]
                for a in range(3):
                    Sd[ex_coord[d], a] = J1[a, cm]
                    Sdd[ex_coord[d], a] = J2[a, cm]
    # translations: custom t' = Σ f_i' θ' b_i, t'' = Σ (f_i' θ'' + f_i'' θ'²) b_i; free (t', t'') = (θ', θ'')
    for d in range(tr_coord.shape[0]):
        k = tr_segs[tr_row[d]]
        c = tr_coord[d]
        xd, xdd = qd[c], qdd[c]
        for a in range(3):
            td[k, a] += tf1[d] * xd * tr_axis[d, a]
            tdd[k, a] += (tf1[d] * xdd + tf2[d] * xd * xd) * tr_axis[d, a]
            Td[c, a] += tf2[d] * xd * tr_axis[d, a]
            Tdd[c, a] += (tf3[d] * xd * xd + tf2[d] * xdd) * tr_axis[d, a]
    for i in range(free_segs.shape[0]):
        cf = free_first[i]
        for a in range(3):
            td[free_segs[i], a] = qd[cf + a]
            tdd[free_segs[i], a] = qdd[cf + a]
    # ω, v, α, a down the tree (kinematics._assemble)
    w = np.zeros((S, 3))
    vel = np.zeros((S, 3))
    dw = np.zeros((S, 3))
    acc = np.zeros((S, 3))
    WL = np.zeros((S, 3))  # each segment's parent's ω and α
    DWL = np.zeros((S, 3))
    dvec = np.empty(3)
    wl = np.empty(3)
    dwl = np.empty(3)
    wrel = np.empty(3)
    dwrel = np.empty(3)
    tdw = np.empty(3)
    tddw = np.empty(3)
    wl_d = np.empty(3)
    wl_w = np.empty(3)
    wl_td = np.empty(3)
    dwl_d = np.empty(3)
    wwd = np.empty(3)
    for k in range(S):
        l = parents[k]
        for a in range(3):
            dvec[a] = dvec_all[k, a]
        for a in range(3):
            wl[a] = 0.0 if l < 0 else w[l, a]
            dwl[a] = 0.0 if l < 0 else dw[l, a]
            WL[k, a] = wl[a]
            DWL[k, a] = dwl[a]
        for a in range(3):
            wrel[a] = RP[k, a, 0] * wj[k, 0] + RP[k, a, 1] * wj[k, 1] + RP[k, a, 2] * wj[k, 2]
            dwrel[a] = RP[k, a, 0] * dwj[k, 0] + RP[k, a, 1] * dwj[k, 1] + RP[k, a, 2] * dwj[k, 2]
            if is_free[k]:
                tdw[a] = RL[k, a, 0] * td[k, 0] + RL[k, a, 1] * td[k, 1] + RL[k, a, 2] * td[k, 2]
                tddw[a] = RL[k, a, 0] * tdd[k, 0] + RL[k, a, 1] * tdd[k, 1] + RL[k, a, 2] * tdd[k, 2]
            else:
                tdw[a] = RP[k, a, 0] * td[k, 0] + RP[k, a, 1] * td[k, 1] + RP[k, a, 2] * td[k, 2]
                tddw[a] = RP[k, a, 0] * tdd[k, 0] + RP[k, a, 1] * tdd[k, 1] + RP[k, a, 2] * tdd[k, 2]
        _cross_into(wl, dvec, wl_d)
        _cross_into(wl, wrel, wl_w)
        _cross_into(wl, tdw, wl_td)
        _cross_into(dwl, dvec, dwl_d)
        _cross_into(wl, wl_d, wwd)
        for a in range(3):
            w[k, a] = (0.0 if l < 0 else w[l, a]) + wrel[a]
            vel[k, a] = (0.0 if l < 0 else vel[l, a]) + wl_d[a] + tdw[a]
            dw[k, a] = (0.0 if l < 0 else dw[l, a]) + dwrel[a] + wl_w[a]
            acc[k, a] = (0.0 if l < 0 else acc[l, a]) + (dwl_d[a] + wwd[a]) + 2 * wl_td[a] + tddw[a]
    # the columns' time derivatives: ḣ = ω_l × h + R S', ḧ = (α_l × + ω_l × ω_l ×) h + 2 ω_l × R S' + R S'' (u with T)
    hd = np.zeros((n, 3))
    hdd = np.zeros((n, 3))
    ud = np.zeros((n, 3))
    udd = np.zeros((n, 3))
    f1v = np.empty(3)
    f2v = np.empty(3)
    wlc = np.empty(3)
    dwlc = np.empty(3)
    y0 = np.empty(3)
    y1 = np.empty(3)
    z0 = np.empty(3)
    z1 = np.empty(3)
    for c in range(n):
        k = coord_segment[c]
        F = RL[k] if free_trans[c] else RP[k]
        for part in range(2):
            X0 = h[c] if part == 0 else u[c]
            D1 = Sd[c] if part == 0 else Td[c]
            D2 = Sdd[c] if part == 0 else Tdd[c]
            for a in range(3):
                f1v[a] = F[a, 0] * D1[0] + F[a, 1] * D1[1] + F[a, 2] * D1[2]
                f2v[a] = F[a, 0] * D2[0] + F[a, 1] * D2[1] + F[a, 2] * D2[2]
            for a in range(3):
                wlc[a] = WL[k, a]
                dwlc[a] = DWL[k, a]
            _cross_into(wlc, X0, y0)
            _cross_into(wlc, f1v, y1)
            _cross_into(dwlc, X0, z0)
            _cross_into(wlc, y0, z1)
            for a in range(3):
                if part == 0:
                    hd[c, a] = y0[a] + f1v[a]
                    hdd[c, a] = (z0[a] + z1[a]) + 2 * y1[a] + f2v[a]
                else:
                    ud[c, a] = y0[a] + f1v[a]
                    udd[c, a] = (z0[a] + z1[a]) + 2 * y1[a] + f2v[a]
    return w, vel, dw, acc, hd, hdd, ud, udd


def _hat_into(v, K):
    """``K = [v]x``."""
    K[0, 0], K[0, 1], K[0, 2] = 0.0, -v[2], v[1]
    K[1, 0], K[1, 1], K[1, 2] = v[2], 0.0, -v[0]
    K[2, 0], K[2, 1], K[2, 2] = -v[1], v[0], 0.0


def _rotation_bias_columns(own, width, gain, Kr, Jr, yv, noise, i0, ecol, evals):
    """A gyroscope's or magnetometer's ``∂r/∂p`` columns (whitened) into ``ecol``/``evals``; returns how many:
    ``gain [y]x Jr(ρ)`` for its rotation ``ρ`` (own parameters 0-2), ``I`` for its bias (3-5) and, with ``width``
    7 (a magnetometer), ``y`` for its gain (6). ``own``: the parameters' columns in ``p``, -1 where not
    estimated. (A gyroscope's ``gain`` is 1.0: the same floats.)"""
    ne = 0
    for o in range(width):
        col = own[o]
        if col < 0:
            continue
        ecol[ne] = col
        for a in range(3):
            if o < 3:
                val = gain * (Kr[a, 0] * Jr[0, o] + Kr[a, 1] * Jr[1, o] + Kr[a, 2] * Jr[2, o])
            elif o < 6:
                val = 1.0 if a == o - 3 else 0.0
            else:
                val = yv[a]
            evals[a, ne] = val * (1.0 / noise[i0 + a])
        ne += 1
    return ne


def _sensor_frame(rho, Rk, horner, series_s, Kr, Q, Rs, Jr, Mk):
    """An inertial sensor's ``M = R_sᵀ R_kᵀ`` (``R_s = exp(ρ)``, ``Rk`` its segment's rotation) and ``Jr(ρ)``
    into ``Mk`` and ``Jr`` (``Kr``, ``Q``, ``Rs`` scratch)."""
    A, B, C = _rodrigues(rho, horner, series_s, Kr, Q)
    for a in range(3):
        for b in range(3):
            Rs[a, b] = (1.0 if a == b else 0.0) + A * Kr[a, b] + B * Q[a, b]
            Jr[a, b] = (1.0 if a == b else 0.0) - B * Kr[a, b] + C * Q[a, b]
    for a in range(3):
        for b in range(3):
            Mk[a, b] = Rs[0, a] * Rk[b, 0] + Rs[1, a] * Rk[b, 1] + Rs[2, a] * Rk[b, 2]
