"""The joint plan (kinefuse.model.jointplan): every joint of a body evaluated at once, linear axis functions
inlined, constant axes folded into fixed turns and shifts, the rotation recursion vectorised across joints; and the
forward kinematics that sums the per-segment terms down the tree.

Checked: on OpenSim's gait2354, Rajagopal (coupled knee: polynomial rotations, multiplier-of-spline translations)
and arm26 models, on the built-in arm7 and fullbody bodies and on custom joints with constant turns (before and
between driven axes) and shifts, a composite (coupler) function, a translation-only joint, the exponential-map joints (ball, free,
axis2: batched) and an axis that is not a unit vector, the forward kinematics through the plan equals the joint-by-joint reference
(``USE_JOINT_PLAN = False``: ``Joint.jet``) to 1e-12 at random coordinates, rates and accelerations: rotations,
positions, velocities, accelerations, angular velocities and accelerations, and every Jacobian column with its two
time derivatives, one frame and many; the joints' local quantities equal ``Joint.jet``'s; OpenSim's joints are all
planned; bodies without any driven rotation; ``Function.derivatives`` is ``f(x, order)`` for every kind, at knots,
beyond the ends and at NaN; a NaN coordinate reaches only the segments it moves (and a NaN frame no other frame).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from kinefuse.model import functions as fn
from kinefuse.model import kinematics
from kinefuse.model.jointplan import local_jets, plan_of
from kinefuse.model.kinematics import forward
from kinefuse.model.spec import load_spec, parse_spec

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
OSIM = {
    "gait2354": DATA / "gait2354_walk" / "subject01_simbody.osim",
    "rajagopal": DATA / "rajagopal_walk" / "subject_walk_scaled.osim",
    "arm26": DATA / "arm26_smoke" / "arm26.osim",
}
FIELDS = ("R", "p", "v", "a", "w", "dw", "h", "hd", "hdd", "u", "ud", "udd")

SPLINE = {"kind": "spline", "x": [-2.0, -1.5, -1.0, -0.5, 0.0, 0.3], "y": [0.1, 0.05, 0.0, 0.02, 0.05, -0.1]}
COUPLED = {"kind": "composite", "outer": SPLINE,
           "inner": {"kind": "multiplier", "scale": 0.7, "function": {"kind": "polynomial",
                                                                      "coefficients": [0.1, -0.3, 1.0, 0.05]}}}
SPEC = {"model": {"name": "mixed"}, "segments": [
    {"name": "root", "parent": "world", "joint": "free", "offset": [0.0, 0.0, 1.0]},
    {"name": "thigh", "parent": "root", "joint": "custom", "offset": [0.1, 0.0, -0.1], "frame": [0.2, -0.1, 0.3],
     "coords": ["flex", "add"], "drives": [
         {"kind": "rotation", "axis": [0.0, 0.0, 1.0], "coord": "flex",
          "function": {"kind": "linear", "slope": -1.3, "intercept": 0.2}},
         {"kind": "rotation", "axis": [1.0, 0.0, 0.0], "function": {"kind": "constant", "value": -0.2}},
         {"kind": "rotation", "axis": [0.3, 0.1, 1.0], "coord": "add", "function": COUPLED},
         {"kind": "translation", "axis": [1.0, 0.0, 0.0], "coord": "flex", "function": SPLINE},
         {"kind": "translation", "axis": [0.0, 1.0, 0.0], "function": {"kind": "constant", "value": -0.03}}]},
    {"name": "shank", "parent": "thigh", "joint": "custom", "offset": [0.0, 0.0, -0.4], "coords": ["knee"],
     "drives": [
         {"kind": "rotation", "axis": [0.2, -1.0, 0.4], "function": {"kind": "constant", "value": 0.35}},
         {"kind": "rotation", "axis": [0.0, 1.0, 0.0], "coord": "knee"},
         {"kind": "rotation", "axis": [1.0, 0.0, 0.0], "coord": "knee", "function": SPLINE},
         {"kind": "translation", "axis": [0.0, 0.2, 1.0], "coord": "knee",
          "function": {"kind": "multiplier", "scale": 0.5, "function": {
              "kind": "piecewise_linear", "x": [-2.0, 0.0, 1.0], "y": [0.0, 0.01, -0.02]}}}]},
    {"name": "slider", "parent": "shank", "joint": "custom", "offset": [0.0, 0.05, -0.3], "coords": ["s"],
     "drives": [{"kind": "translation", "axis": [0.0, 0.0, 1.0], "coord": "s"},
                {"kind": "translation", "axis": [1.0, 0.0, 0.0], "function": {"kind": "constant", "value": 0.01}}]},
    {"name": "foot", "parent": "shank", "joint": "euler", "sequence": "zx", "offset": [0.0, 0.0, -0.42]},
    {"name": "toe", "parent": "foot", "joint": "hinge", "axis": [0.3, 0.0, 1.0], "offset": [0.1, 0.0, -0.05]},
    {"name": "arm", "parent": "root", "joint": "ball", "offset": [0.0, 0.2, 0.4]},
    {"name": "hand", "parent": "arm", "joint": "axis2", "offset": [0.0, 0.0, -0.3]},
    {"name": "marker_plate", "parent": "arm", "joint": "fixed", "offset": [0.02, 0.0, -0.1]},
]}


def _osim_body(name):
    path = OSIM[name]
    if not path.is_file():
        pytest.skip(f"shared data not available: {path}")
    from kinefuse.io.osim import read_osim
    from kinefuse.io.osim_model import model_from_osim
    return model_from_osim(read_osim(path)).body


def _body(name):
    if name in OSIM:
        return _osim_body(name)
    if name == "mixed":
        return parse_spec(SPEC).body
    return load_spec(name).body


BODIES = ["gait2354", "rajagopal", "arm26", "arm7", "fullbody", "mixed"]


def _general(monkeypatch, *args, **kw):
    with monkeypatch.context() as m:
        m.setattr(kinematics, "USE_JOINT_PLAN", False)
        return forward(*args, **kw)


def _compare(fast, ref, fields=FIELDS):
    for f in fields:
        a, b = getattr(fast, f), getattr(ref, f)
        assert a.shape == b.shape, f
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-12, err_msg=f)


@pytest.mark.parametrize("name", BODIES)
@pytest.mark.parametrize("seed", range(3))
def test_planned_kinematics_equal_the_joint_by_joint_reference(monkeypatch, name, seed):
    body = _body(name)
    rng = np.random.default_rng(seed)
    n = body.ncoords
    for scale in (0.3, 1.5):  # moderate and large angles
        q, qd, qdd = rng.normal(size=(3, n)) * scale
        offsets = body.offsets + rng.normal(size=body.offsets.shape) * 0.02
        fast = forward(body, q, qd, qdd, offsets, columns=True)
        _compare(fast, _general(monkeypatch, body, q, qd, qdd, offsets, columns=True))
        _compare(forward(body, q, qd, qdd, offsets), _general(monkeypatch, body, q, qd, qdd, offsets), FIELDS[:6])
    # many frames (the simulator's and the smoother's path), with per-frame offsets
    Q, Qd, Qdd = rng.normal(size=(3, 5, n))
    offsets = body.offsets + rng.normal(size=(5,) + body.offsets.shape) * 0.02
    fast = forward(body, Q, Qd, Qdd, offsets, columns=True)
    _compare(fast, _general(monkeypatch, body, Q, Qd, Qdd, offsets, columns=True))
    one = forward(body, Q[2], Qd[2], Qdd[2], offsets[2], columns=True)
    for f in FIELDS:
        np.testing.assert_allclose(getattr(fast, f)[2], getattr(one, f), rtol=0, atol=1e-12, err_msg=f)


@pytest.mark.parametrize("name", BODIES)
def test_kinematics_without_rates_equal_those_of_the_full_call(monkeypatch, name):
    """``forward(..., rates=False)`` (the filter's path for frames whose sensors read no rate: markers, poses,
    orientations, magnetometers, goniometers) gives the full call's rotations, positions and columns h and u, to
    1e-12, one frame and many, through the plan and joint by joint (NaN input takes that path); the rates are
    None, and the rate-free columns do not depend on the rates."""
    body = _body(name)
    rng = np.random.default_rng(11)
    n = body.ncoords
    for shape in ((), (4,)):
        q, qd, qdd = rng.normal(size=(3,) + shape + (n,))
        offsets = body.offsets + rng.normal(size=shape + body.offsets.shape) * 0.02
        full = forward(body, q, qd, qdd, offsets, columns=True)
        for lean in (forward(body, q, None, None, offsets, columns=True, rates=False),
                     forward(body, q, -qd, 3 * qdd, offsets, columns=True, rates=False),
                     _general(monkeypatch, body, q, None, None, offsets, columns=True, rates=False)):
            _compare(lean, full, ("R", "p", "h", "u"))
            assert all(getattr(lean, f) is None for f in ("v", "a", "w", "dw", "hd", "hdd", "ud", "udd"))
        bare = forward(body, q, None, None, offsets, rates=False)
        _compare(bare, full, ("R", "p"))
        assert bare.h is None and bare.u is None


@pytest.mark.parametrize("name", BODIES)
def test_local_jets_equal_joint_jet(name):
    body = _body(name)
    rng = np.random.default_rng(7)
    q, qd, qdd = rng.normal(size=(3, body.ncoords))
    fast, ref = local_jets(body, q, qd, qdd, columns=True), local_jets(body, q, qd, qdd, columns=True, general=True)
    for f in ("J", "wv", "tv", "rows"):
        np.testing.assert_allclose(getattr(fast, f), getattr(ref, f), rtol=0, atol=1e-12, err_msg=f)


@pytest.mark.parametrize("name", ["gait2354", "rajagopal", "arm26"])
def test_every_opensim_joint_is_planned(name):
    body = _osim_body(name)
    p = plan_of(body)
    assert p.general == ()
    assert plan_of(body) is p  # built once, kept on the body
    planned = set(p.segs.tolist())
    assert planned == {k for k, s in enumerate(body.segments) if s.joint.type != "fixed"}


def test_constant_axes_fold_into_one_fixed_turn_and_the_exp_map_joints_are_batched():
    body = parse_spec(SPEC).body
    p = plan_of(body)
    assert p.general == ()
    assert [body.segments[k].joint.type for k in p.ex_segs] == ["free", "ball", "axis2"]
    rows = p.segs.tolist()
    assert body.segment_index("toe") in rows  # the hinge's axis was normalised by the spec
    for name in ("thigh", "shank"):  # a constant turn between or before two driven ones: 2 slots and a tail
        row = rows.index(body.segment_index(name))
        assert row in p.tail_rows.tolist()
        assert sum(row < r for r in p.rows) == 2
    slider = rows.index(body.segment_index("slider"))
    assert sum(slider < r for r in p.rows) == 0 and slider not in p.tail_rows.tolist()


def test_a_joint_whose_axis_is_not_a_unit_vector_is_evaluated_by_joint_jet(monkeypatch):
    from kinefuse.model.body import Body, Segment
    from kinefuse.model.joints import Joint
    seg = Segment("a", -1, Joint("hinge", ("angle",), axis=(0.0, 0.0, 2.0)), np.zeros(3), np.zeros(3), np.zeros(3),
                  np.zeros(1), np.ones(1))
    body = Body("b", (seg,))
    assert plan_of(body).general == (0,)
    q, qd, qdd = np.array([0.3]), np.array([0.5]), np.array([-0.2])
    _compare(forward(body, q, qd, qdd, columns=True), _general(monkeypatch, body, q, qd, qdd, columns=True))


@pytest.mark.parametrize("segments", [
    [{"name": "plate", "parent": "world", "joint": "fixed", "offset": [0.0, 0.0, 1.0]}],
    [{"name": "slide", "parent": "world", "joint": "custom", "coords": ["s"], "drives": [
        {"kind": "rotation", "axis": [0.0, 1.0, 1.0], "function": {"kind": "constant", "value": 0.3}},
        {"kind": "translation", "axis": [1.0, 0.0, 0.0], "coord": "s"}]},
     {"name": "arm", "parent": "slide", "joint": "fixed", "offset": [0.0, 0.0, 0.5]}],
], ids=["fixed_only", "no_driven_rotation"])
def test_bodies_without_rotation_slots(monkeypatch, segments):
    body = parse_spec({"model": {"name": "b"}, "segments": segments}).body
    rng = np.random.default_rng(0)
    q, qd, qdd = rng.normal(size=(3, body.ncoords))
    _compare(forward(body, q, qd, qdd, columns=True), _general(monkeypatch, body, q, qd, qdd, columns=True))
    Q = rng.normal(size=(4, body.ncoords))
    _compare(forward(body, Q, Q, Q, columns=True), _general(monkeypatch, body, Q, Q, Q, columns=True))


def test_a_nan_coordinate_reaches_only_the_segments_it_moves(monkeypatch):
    body = _body("mixed")
    rng = np.random.default_rng(3)
    q, qd, qdd = rng.normal(size=(3, body.ncoords)) * 0.5
    q[body.coord_index("shank.knee")] = np.nan
    fast = forward(body, q, qd, qdd, columns=True)
    ref = _general(monkeypatch, body, q, qd, qdd, columns=True)
    moved = body.chain_coords[:, body.coord_index("shank.knee")]
    for f in FIELDS[:6]:
        bad = ~np.isfinite(getattr(fast, f)).reshape(body.nsegments, -1).all(-1)
        np.testing.assert_array_equal(bad, ~np.isfinite(getattr(ref, f)).reshape(body.nsegments, -1).all(-1))
        assert not bad[~moved].any(), f
        np.testing.assert_allclose(getattr(fast, f)[~moved], getattr(ref, f)[~moved], rtol=0, atol=1e-12)
    # many frames, one of them NaN: the others as without it
    Q, Qd, Qdd = rng.normal(size=(3, 4, body.ncoords)) * 0.5
    good = forward(body, Q, Qd, Qdd, columns=True)
    Q[2] = q
    bad = forward(body, Q, Qd, Qdd, columns=True)
    for f in FIELDS:
        np.testing.assert_allclose(getattr(bad, f)[[0, 1, 3]], getattr(good, f)[[0, 1, 3]], rtol=0, atol=1e-12)
        assert np.isfinite(getattr(bad, f)[2]).any()


FUNCTIONS = [
    fn.Constant(0.4), fn.Linear(-1.3, 0.2), fn.Polynomial((0.1, -0.3, 1.0, 0.05)), fn.Polynomial((2.0,)),
    fn.Spline(tuple(SPLINE["x"]), tuple(SPLINE["y"])), fn.Spline((0.0, 1.0), (0.5, -0.5)),
    fn.Spline((0.0, 0.5, 1.0), (0.0, 0.3, -0.1)), fn.PiecewiseLinear((-2.0, 0.0, 1.0), (0.0, 0.01, -0.02)),
    fn.PiecewiseLinear((0.0, 1.0), (1.0, 3.0)),
    fn.Multiplier(0.5, fn.Spline(tuple(SPLINE["x"]), tuple(SPLINE["y"]))),
    fn.Composite(fn.Spline(tuple(SPLINE["x"]), tuple(SPLINE["y"])),
                 fn.Multiplier(0.7, fn.Polynomial((0.1, -0.3, 1.0, 0.05)))),
]


@pytest.mark.parametrize("f", FUNCTIONS, ids=lambda f: f.kind)
def test_derivatives_are_the_function_orders(f):
    knots = list(getattr(f, "x", ())) or list(getattr(getattr(f, "function", None), "x", ()))
    xs = [-3.0, -2.0, -1.7, -1.0, -0.25, 0.0, 1e-14, 0.3, 0.3 + 1e-13, 0.7, 1.0, 2.5, float("nan")]
    xs += knots + [k + 1e-13 for k in knots] + [k - 3e-13 for k in knots]
    for x in xs:
        got = f.derivatives(np.float64(x))
        want = [f(np.float64(x), o) for o in range(4)]
        np.testing.assert_allclose(np.array(got, dtype=float), np.array(want, dtype=float), rtol=1e-15, atol=0,
                                   equal_nan=True, err_msg=f"x={x}")
    arr = np.array(xs)
    for o, v in enumerate(f.derivatives(arr)):
        np.testing.assert_array_equal(np.broadcast_to(v, arr.shape), f(arr, o))


def test_rodrigues_coefficients_in_one_pass_equal_abc():
    """``rotations._abc_jet`` (all nine coefficients of the exp-map joints in one Horner pass) and ``_abc0``
    (the three values, for the kinematics without rates) give exactly ``_abc``'s values, in the series range,
    beyond it and at its edge."""
    from kinefuse.model import rotations as rot
    rng = np.random.default_rng(3)
    s = np.concatenate([rng.uniform(0, 1, 40) ** 4, rng.uniform(0, 40, 40), [0.0, 1.0, np.nextafter(1.0, 0), 1e-30]])
    for ss in (s, s[s < 1], s[s >= 1], s.reshape(4, -1)):
        table = rot._abc_jet(ss)
        for d in range(3):
            for c, ref in enumerate(rot._abc(ss, d)):
                np.testing.assert_array_equal(table[d, c], ref)
        for c, ref in enumerate(rot._abc(ss)):
            np.testing.assert_array_equal(rot._abc0(ss)[c], ref)
