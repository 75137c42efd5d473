"""Forward kinematics checked against an independent implementation: Pinocchio.

Each test body is built twice: once with ``kinefuse.model.body.Body`` and once as a ``pinocchio.Model``, the
latter from the conventions in FORMATS.md ("Body model spec") alone:

- the joint placement of segment ``k`` in its parent's frame is the SE3 ``(exp(frame_k), offset_k)``;
- ``ball`` is a ``JointModelSpherical``; ``axis2`` a spherical joint held at ``exp([0, ry, rz])``;
- ``euler`` is a chain of ``JointModelRX/RY/RZ`` joints with identity (zero-length) placements between them;
- ``hinge`` is ``JointModelRY`` for the default axis, else ``JointModelRevoluteUnaligned``;
- ``free`` is a ``JointModelFreeFlyer``; kinefuse translates along the PARENT frame
  (``p = p_l + R_l (offset + t)``) while pinocchio translates along the joint frame, so the pinocchio
  translation is ``exp(frame)^T t``;
- ``fixed`` adds no pinocchio joint: the segment is a placement on its parent's joint.

Everything the translation needs (exp-map -> quaternion, the SO(3) Jacobian relating exp-map rates to
body angular velocity, and its time derivative) is computed here with ``scipy.spatial.transform.Rotation``
and finite differences, independently of ``kinefuse.model.rotations``.

Body-frame angular velocity and acceleration of ``R(t) = exp(r(t))`` with
``r(t) = r + r' t + r'' t^2 / 2``: with ``L(s) = log(R(0)^T R(s))`` one has ``R(s) = R(0) exp(L(s))``, hence
``w_b(s) = Jr(L(s)) L'(s)``; since ``L(0) = 0`` and ``Jr(L) = I - [L]x / 2 + O(|L|^2)``, this gives
``w_b(0) = L'(0)`` (``= Jr(r) r'``) and ``dw_b/dt(0) = L''(0)`` (``= d/dt (Jr(r(t)) r'(t))``). Both are taken
by 5-point central differences of ``L`` (small-angle logs, so no cancellation near ``|r| = pi``).
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

pin = pytest.importorskip("pinocchio", reason="needs the 'peers' extra (pip install kinefuse[peers])")

from kinefuse.model.body import Body, Segment  # noqa: E402
from kinefuse.model.joints import DEFAULT_COORDS, Joint  # noqa: E402
from kinefuse.model.kinematics import forward  # noqa: E402

# --- tolerances (absolute; bodies are ~1 m, rates ~1 rad/s) -------------------------------------------------
TOL_POSITION = 1e-9  # m, segment origins p
TOL_ORIENTATION = 1e-9  # rotation-matrix entries R
TOL_ANGULAR_VELOCITY = 1e-9  # rad/s, w (exp-map joints: 4th-order central difference, error ~1e-12)
TOL_VELOCITY = 1e-9  # m/s, v
# Accelerations of exp-map joints (ball, axis2, free) rest on a 4th-order central SECOND difference in time
# (step FD_STEP_ACCELERATION): rounding ~ eps / step^2 ~ 1e-10 per joint, accumulated down the chain; the
# worst error seen on these cases is ~5e-10 (euler/hinge/fixed rates are passed to pinocchio exactly).
TOL_ANGULAR_ACCELERATION = 1e-8  # rad/s^2, dw
TOL_ACCELERATION = 1e-8  # m/s^2, a
TOL_BATCH = 1e-12  # vectorised (..., n) call vs. single-frame calls (same arithmetic, any summation order)

FD_STEP_VELOCITY = 1e-3  # s, finite-difference step in time along r(t) for the body angular velocity
FD_STEP_ACCELERATION = 2e-3  # s, and for the body angular acceleration

# --- independent SO(3) helpers (scipy only) ------------------------------------------------------------------


def _quat_xyzw(r) -> np.ndarray:
    """Pinocchio's quaternion configuration (x, y, z, w) of a rotation vector."""
    return Rotation.from_rotvec(np.array(r, float)).as_quat()  # scipy is scalar-last too


def _log_path(r, rd, rdd, s: float) -> np.ndarray:
    """``L(s) = log(exp(r)^T exp(r + rd s + rdd s^2 / 2))``."""
    r, rd, rdd = (np.array(x, float) for x in (r, rd, rdd))  # copies: scipy refuses read-only buffers
    R0 = Rotation.from_rotvec(r)
    Rs = Rotation.from_rotvec(r + rd * s + rdd * (s * s / 2))
    return (R0.inv() * Rs).as_rotvec()


def body_rates(r, rd, rdd) -> tuple[np.ndarray, np.ndarray]:
    """Body-frame angular velocity ``Jr(r) r'`` and acceleration ``d/dt (Jr(r) r')`` of ``exp(r(t))``."""
    h = FD_STEP_VELOCITY
    Lp2, Lp1, Lm1, Lm2 = (_log_path(r, rd, rdd, k * h) for k in (2, 1, -1, -2))
    w = (8 * (Lp1 - Lm1) - (Lp2 - Lm2)) / (12 * h)
    h = FD_STEP_ACCELERATION
    Lp2, Lp1, Lm1, Lm2 = (_log_path(r, rd, rdd, k * h) for k in (2, 1, -1, -2))
    dw = (16 * (Lp1 + Lm1) - (Lp2 + Lm2)) / (12 * h * h)  # L(0) = 0
    return w, dw


def _se3(rotvec, offset) -> "pin.SE3":
    return pin.SE3(Rotation.from_rotvec(np.array(rotvec, float)).as_matrix(), np.asarray(offset, float))


_ELEMENTARY = {"x": "JointModelRX", "y": "JointModelRY", "z": "JointModelRZ"}


# --- the bodies ----------------------------------------------------------------------------------------------


def _joint(kind: str, sequence: str = "", coords=None, axis=None) -> Joint:
    if kind == "euler":
        return Joint("euler", tuple(coords) if coords else tuple(sequence), sequence=sequence)
    if kind == "hinge" and axis is not None:
        a = np.asarray(axis, float)
        return Joint("hinge", DEFAULT_COORDS["hinge"], axis=tuple(a / np.linalg.norm(a)))
    return Joint(kind, DEFAULT_COORDS[kind])


def _make_body(name: str, spec: list[tuple], frame_seed: int) -> Body:
    """``spec``: ``(name, parent name or None, Joint, offset)``; every joint frame gets a random rotation
    (angles up to ~2.5 rad, some beyond pi/2)."""
    rng = np.random.default_rng(frame_seed)
    names: list[str] = []
    segs = []
    for seg_name, parent, joint, offset in spec:
        frame = Rotation.random(random_state=rng.integers(1 << 31)).as_rotvec() * 0.8
        n = joint.ncoords
        segs.append(
            Segment(seg_name, names.index(parent) if parent else -1, joint, offset, np.zeros(3), frame,
                    np.zeros(n), np.ones(n))
        )
        names.append(seg_name)
    return Body(name, tuple(segs))


def body_tree() -> Body:
    """Free root; two branches off the root (and two children of ``thigh``); a chain of depth 7 through
    every joint type; a non-root free joint."""
    return _make_body(
        "tree",
        [
            ("pelvis", None, _joint("free"), [0.1, -0.2, 1.0]),
            ("thigh", "pelvis", _joint("ball"), [0.0, -0.1, -0.05]),
            ("shank", "thigh", _joint("euler", "zxy"), [0.02, 0.0, -0.4]),
            ("foot", "shank", _joint("hinge", axis=[1.0, 2.0, -0.5]), [0.0, 0.03, -0.42]),
            ("toe", "foot", _joint("axis2"), [0.12, 0.0, -0.05]),
            ("toetip", "toe", _joint("fixed"), [0.04, 0.01, 0.0]),
            ("nail", "toetip", _joint("euler", "x"), [0.01, -0.02, 0.005]),
            ("patella", "thigh", _joint("euler", "zxz", coords=("a", "b", "c")), [0.05, 0.0, -0.38]),
            ("trunk", "pelvis", _joint("euler", "yx"), [0.0, 0.0, 0.25]),
            ("head", "trunk", _joint("free"), [0.0, 0.05, 0.5]),
            ("hat", "head", _joint("hinge"), [0.0, 0.0, 0.15]),
        ],
        frame_seed=11,
    )


def body_arm() -> Body:
    """Fixed root off the world origin; a chain of depth 6 (euler zxz, hinge about x, ball, euler with a
    repeated, non-adjacent axis, axis2, free) and a fixed branch next to it."""
    return _make_body(
        "arm",
        [
            ("base", None, _joint("fixed"), [0.3, 0.2, 0.9]),
            ("shoulder", "base", _joint("euler", "zxz", coords=("prec", "nut", "spin")), [0.0, -0.15, 0.1]),
            ("upper", "shoulder", _joint("hinge", axis=[1.0, 0.0, 0.0]), [0.01, 0.0, -0.02]),
            ("lower", "upper", _joint("ball"), [0.0, 0.0, -0.3]),
            ("wrist", "lower", _joint("euler", "yzy", coords=("p", "q", "r")), [0.0, 0.01, -0.27]),
            ("hand", "wrist", _joint("axis2"), [0.02, 0.0, -0.03]),
            ("tool", "hand", _joint("free"), [0.0, 0.0, -0.08]),
            ("badge", "shoulder", _joint("fixed"), [0.05, 0.05, 0.0]),
        ],
        frame_seed=23,
    )


BODIES = {"tree": body_tree, "arm": body_arm}


# --- the same body in pinocchio -------------------------------------------------------------------------------


class PinBody:
    """A pinocchio model of a kinefuse ``Body`` and the map of its coordinates and rates.

    ``where[k] = (joint id, SE3)``: segment ``k``'s frame is ``oMi[joint id] * SE3``.
    """

    def __init__(self, body: Body):
        self.body = body
        self.model = pin.Model()
        self.where: list[tuple[int, object]] = []
        # per segment: ("sph", idx_q, idx_v) | ("free", idx_q, idx_v, F) | ("rev", [(idx_q, idx_v), ...])
        self.maps: list[tuple] = []
        for k, seg in enumerate(body.segments):
            if seg.parent < 0:
                pj, pM = 0, pin.SE3.Identity()
            else:
                pj, pM = self.where[seg.parent]
            place = pM * _se3(seg.frame, seg.offset)
            jt = seg.joint
            if jt.type == "fixed":
                self.where.append((pj, place))
                self.maps.append(("fixed",))
                continue
            if jt.type == "euler":
                ids = []
                parent, M = pj, place
                for i, letter in enumerate(jt.sequence):
                    jid = self.model.addJoint(parent, getattr(pin, _ELEMENTARY[letter])(), M, f"{seg.name}_{i}")
                    ids.append(jid)
                    parent, M = jid, pin.SE3.Identity()
                self.maps.append(("rev", [(self.model.joints[j].idx_q, self.model.joints[j].idx_v) for j in ids]))
                self.where.append((ids[-1], pin.SE3.Identity()))
                continue
            if jt.type == "hinge":
                axis = np.asarray(jt.axis, float)
                jm = pin.JointModelRY() if np.allclose(axis, [0, 1, 0]) else pin.JointModelRevoluteUnaligned(axis)
            elif jt.type == "free":
                jm = pin.JointModelFreeFlyer()
            else:  # ball, axis2
                jm = pin.JointModelSpherical()
            jid = self.model.addJoint(pj, jm, place, seg.name)
            iq, iv = self.model.joints[jid].idx_q, self.model.joints[jid].idx_v
            if jt.type == "hinge":
                self.maps.append(("rev", [(iq, iv)]))
            elif jt.type == "free":
                self.maps.append(("free", iq, iv, Rotation.from_rotvec(np.array(seg.frame, float)).as_matrix()))
            else:
                self.maps.append(("sph", iq, iv))
            self.where.append((jid, pin.SE3.Identity()))
        self.data = self.model.createData()

    def convert(self, q, qd, qdd):
        """kinefuse coordinates and their time derivatives -> pinocchio ``(q, v, a)``."""
        body, model = self.body, self.model
        Q, V, A = np.zeros(model.nq), np.zeros(model.nv), np.zeros(model.nv)
        for k, seg in enumerate(body.segments):
            sl = body.coord_slice(k)
            qk, qdk, qddk = q[sl], qd[sl], qdd[sl]
            m = self.maps[k]
            if m[0] == "fixed":
                continue
            if m[0] == "rev":
                for i, (iq, iv) in enumerate(m[1]):
                    Q[iq], V[iv], A[iv] = qk[i], qdk[i], qddk[i]
                continue
            if m[0] == "sph":
                pad = (lambda x: np.r_[0.0, x]) if seg.joint.type == "axis2" else (lambda x: x)
                r, rd, rdd = pad(qk), pad(qdk), pad(qddk)
                wb, dwb = body_rates(r, rd, rdd)
                _, iq, iv = m
                Q[iq:iq + 4], V[iv:iv + 3], A[iv:iv + 3] = _quat_xyzw(r), wb, dwb
                continue
            # free flyer: pinocchio's translation is along the joint frame F, kinefuse's along the parent's
            _, iq, iv, F = m
            t, td, tdd = F.T @ qk[:3], F.T @ qdk[:3], F.T @ qddk[:3]
            r, rd, rdd = qk[3:], qdk[3:], qddk[3:]
            wb, dwb = body_rates(r, rd, rdd)
            Rq = Rotation.from_rotvec(np.array(r, float)).as_matrix()
            vb = Rq.T @ td  # body twist (linear, angular) of M(q) = (Rq, t)
            ab = Rq.T @ tdd - np.cross(wb, vb)  # its time derivative: the joint's spatial acceleration
            Q[iq:iq + 3], Q[iq + 3:iq + 7] = t, _quat_xyzw(r)
            V[iv:iv + 3], V[iv + 3:iv + 6] = vb, wb
            A[iv:iv + 3], A[iv + 3:iv + 6] = ab, dwb
        return Q, V, A

    def kinematics(self, q, qd, qdd):
        """World ``R, p, w, v, dw, a`` of every segment, each ``(S, ...)``."""
        model, data = self.model, self.data
        Q, V, A = self.convert(q, qd, qdd)
        pin.forwardKinematics(model, data, Q, V, A)
        world = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        out = {key: [] for key in ("R", "p", "w", "v", "dw", "a")}
        for jid, M in self.where:
            oM = data.oMi[jid] * M
            vel = pin.getFrameVelocity(model, data, jid, M, world)
            acc = pin.getFrameClassicalAcceleration(model, data, jid, M, world)
            out["R"].append(oM.rotation)
            out["p"].append(oM.translation)
            out["w"].append(vel.angular)
            out["v"].append(vel.linear)
            out["dw"].append(acc.angular)
            out["a"].append(acc.linear)
        return {key: np.array(val) for key, val in out.items()}


# --- configurations ---------------------------------------------------------------------------------------


def _angle(rng, regime: str) -> float:
    if regime == "random":
        return rng.uniform(0.0, 3.0)
    if regime == "near_zero":
        return 0.0 if rng.random() < 0.25 else 10 ** rng.uniform(-10, -4)
    # large: |r| close to pi (both sides) and one well beyond it
    return float(rng.choice([np.pi - 10 ** rng.uniform(-9, -3), np.pi + 10 ** rng.uniform(-9, -3),
                             np.pi - 1e-12, 4.0]))


def sample(body: Body, rng, regime: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    q = np.zeros(body.ncoords)
    for k, seg in enumerate(body.segments):
        sl = body.coord_slice(k)
        jt = seg.joint.type
        if jt in ("ball", "free", "axis2"):
            d = rng.normal(size=3)
            if jt == "axis2":
                d[0] = 0.0
            r = d / np.linalg.norm(d) * _angle(rng, regime)
            q[sl] = r[1:] if jt == "axis2" else (np.r_[rng.normal(scale=0.5, size=3), r] if jt == "free" else r)
        elif jt in ("euler", "hinge"):
            n = seg.joint.ncoords
            q[sl] = rng.choice([-1.0, 1.0], n) * np.array([_angle(rng, regime) for _ in range(n)])
            if regime == "random":
                q[sl] = rng.uniform(-np.pi, np.pi, n)
    qd = rng.normal(size=body.ncoords)
    qdd = rng.normal(size=body.ncoords)
    return q, qd, qdd


CASES = [(b, regime, seed) for b in BODIES for regime in ("random", "near_zero", "large") for seed in range(4)]


_CACHE: dict = {}


def _pair(name: str):
    if name not in _CACHE:
        body = BODIES[name]()
        _CACHE[name] = (body, PinBody(body))
    return _CACHE[name]


def _compare(kin, ref, keys_tols, body):
    for key, tol in keys_tols:
        got = getattr(kin, key)
        for k, name in enumerate(body.segment_names):
            np.testing.assert_allclose(got[k], ref[key][k], rtol=0, atol=tol, err_msg=f"{key} of {name!r}")


# --- tests -----------------------------------------------------------------------------------------------------


def test_models_match_in_size():
    """Sanity of the oracle's models: one pinocchio dof per kinefuse coordinate, except that an axis2 joint is
    a 3-dof spherical joint (its x rate held at 0); spherical and free joints carry a 4-number quaternion."""
    for name in BODIES:
        body, pb = _pair(name)
        n_axis2 = sum(s.joint.type == "axis2" for s in body.segments)
        assert pb.model.nv == body.ncoords + n_axis2
        n_sph = sum(s.joint.type in ("ball", "free", "axis2") for s in body.segments)
        assert pb.model.nq == body.ncoords + n_sph + n_axis2


@pytest.mark.parametrize("name,regime,seed", CASES)
def test_pose(name, regime, seed):
    body, pb = _pair(name)
    q, _, _ = sample(body, np.random.default_rng(seed), regime)
    kin = forward(body, q)
    ref = pb.kinematics(q, np.zeros_like(q), np.zeros_like(q))
    _compare(kin, ref, [("p", TOL_POSITION), ("R", TOL_ORIENTATION)], body)
    for key in ("w", "v", "dw", "a"):  # no rates given: everything at rest
        assert np.all(getattr(kin, key) == 0.0), key


@pytest.mark.parametrize("layout", ["single", "batch"])
@pytest.mark.parametrize("name,regime,seed", CASES)
def test_velocity_and_acceleration(name, regime, seed, layout):
    """``layout = "single"``: one frame, ``q`` of shape ``(n,)``; ``"batch"``: the same frame as row 1 of a
    ``(3, n)`` batch (other rows: other configurations), so the vectorised path meets the oracle too."""
    body, pb = _pair(name)
    rng = np.random.default_rng(100 + seed)
    q, qd, qdd = sample(body, rng, regime)
    if layout == "single":
        kin = forward(body, q, qd, qdd)
    else:
        other = [sample(body, rng, "random"), sample(body, rng, "large")]
        Q, QD, QDD = (np.stack([other[0][i], x, other[1][i]]) for i, x in enumerate((q, qd, qdd)))
        full = forward(body, Q, QD, QDD)
        kin = SimpleNamespace(**{key: getattr(full, key)[1] for key in ("R", "p", "w", "v", "dw", "a")})
    ref = pb.kinematics(q, qd, qdd)
    _compare(kin, ref, [
        ("p", TOL_POSITION), ("R", TOL_ORIENTATION),
        ("w", TOL_ANGULAR_VELOCITY), ("v", TOL_VELOCITY),
        ("dw", TOL_ANGULAR_ACCELERATION), ("a", TOL_ACCELERATION),
    ], body)


def test_body_rates_helper_against_closed_form_hinge():
    """The finite-difference helper is exact enough: for ``r(t) = u phi(t)`` (fixed axis) the body angular
    velocity is ``u phi'`` and its acceleration ``u phi''``, whatever ``|r|``."""
    rng = np.random.default_rng(5)
    for phi in (0.0, 1e-7, 1.3, np.pi - 1e-6, 4.0):
        u = rng.normal(size=3)
        u /= np.linalg.norm(u)
        phid, phidd = rng.normal(size=2)
        w, dw = body_rates(u * phi, u * phid, u * phidd)
        np.testing.assert_allclose(w, u * phid, rtol=0, atol=TOL_ANGULAR_VELOCITY)
        np.testing.assert_allclose(dw, u * phidd, rtol=0, atol=TOL_ANGULAR_ACCELERATION)


def test_free_root_translates_along_parent_frame():
    """A free root with a rotated joint frame: ``p = offset + t`` (world = parent frame), unlike pinocchio's
    native free flyer, whose translation is along the joint frame (the oracle converts)."""
    body, pb = _pair("tree")
    q = np.zeros(body.ncoords)
    q[:3] = [0.3, -0.7, 1.1]
    kin = forward(body, q)
    np.testing.assert_allclose(kin.p[0], body.segments[0].offset + q[:3], rtol=0, atol=TOL_POSITION)
    ref = pb.kinematics(q, np.zeros_like(q), np.zeros_like(q))
    np.testing.assert_allclose(kin.p[0], ref["p"][0], rtol=0, atol=TOL_POSITION)


def _batch(body: Body):
    rng = np.random.default_rng(7)
    frames = [sample(body, rng, regime) for regime in ("random", "near_zero", "large") for _ in range(2)]
    return tuple(np.array([f[i] for f in frames]) for i in range(3))  # Q, QD, QDD: (6, n) each


@pytest.mark.parametrize("name", list(BODIES))
def test_vectorised_poses_and_leading_axes(name):
    """``forward(body, Q)`` with ``Q`` of shape ``(T, n)``: poses against the oracle frame by frame; two
    leading axes ``(2, 3, n)`` (the docstring's ``(..., n)``) give the same numbers as ``(6, n)``."""
    body, pb = _pair(name)
    Q, QD, QDD = _batch(body)
    T = Q.shape[0]
    kin0 = forward(body, Q)
    assert kin0.p.shape == (T, body.nsegments, 3) and kin0.R.shape == (T, body.nsegments, 3, 3)
    for t in range(T):
        ref = pb.kinematics(Q[t], np.zeros(body.ncoords), np.zeros(body.ncoords))
        _compare(SimpleNamespace(p=kin0.p[t], R=kin0.R[t]), ref,
                 [("p", TOL_POSITION), ("R", TOL_ORIENTATION)], body)
    kin = forward(body, Q, QD, QDD)
    kin2 = forward(body, Q.reshape(2, 3, -1), QD.reshape(2, 3, -1), QDD.reshape(2, 3, -1))
    for key in ("R", "p", "v", "a", "w", "dw"):
        got = getattr(kin2, key)
        assert got.shape[:2] == (2, 3)
        np.testing.assert_allclose(got.reshape((T,) + got.shape[2:]), getattr(kin, key), rtol=0,
                                   atol=TOL_BATCH, err_msg=key)


@pytest.mark.parametrize("name", list(BODIES))
def test_vectorised_matches_single_frames(name):
    """``forward(body, Q, QD, QDD)`` with ``(T, n)`` inputs equals ``T`` single-frame calls."""
    body, _ = _pair(name)
    Q, QD, QDD = _batch(body)
    kin = forward(body, Q, QD, QDD)
    for t in range(Q.shape[0]):
        one = forward(body, Q[t], QD[t], QDD[t])
        for key in ("R", "p", "v", "a", "w", "dw"):
            np.testing.assert_allclose(getattr(kin, key)[t], getattr(one, key), rtol=0, atol=TOL_BATCH,
                                       err_msg=f"{key}, frame {t}")
