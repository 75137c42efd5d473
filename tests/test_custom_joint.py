"""The ``custom`` joint (OpenSim's CustomJoint): rotations about arbitrary axes and translations, each driven by a
function of one coordinate (kinefuse.model.joints, .functions, .kinematics, spec ``joint = "custom"``).

Checked: with slope-1 linear drives about x/y/z it is the euler joint exactly; with skewed axes, nonlinear
functions and coordinate-driven translations every kinematic quantity equals the finite-difference derivative
of the positions and orientations along a trajectory, the Jacobian columns equal finite differences in the
coordinates, the broadcast and single-frame paths agree, and every sensor type's analytic Jacobian matches
finite differences on it (also with constant drives: fixed turns and shifts without a coordinate); the functions'
derivatives (composites included) and the spline's OpenSim (FMM) end conditions; the spec's errors; and a simulated
knee with a sliding centre estimated end to end.
"""

from __future__ import annotations

import numpy as np
import pytest

from kinefuse.api import estimate
from kinefuse.model import functions as fn
from kinefuse.model.kinematics import forward, point_jacobian
from kinefuse.model.spec import SpecError, parse_spec
from kinefuse.sensors import FrameState, check_derivatives, load_model
from kinefuse.sim.simulate import SimOptions, simulate

KNEE_X = [-2.0, -1.5, -1.0, -0.5, 0.0, 0.3]
KNEE = {"name": "shank", "parent": "thigh", "joint": "custom", "offset": [0.0, 0.0, -0.4], "coords": ["knee", "abd"],
        "drives": [
            {"kind": "rotation", "axis": [0.0, 1.0, 0.0], "coord": "knee"},
            {"kind": "rotation", "axis": [0.3, 0.1, 1.0], "coord": "abd",
             "function": {"kind": "polynomial", "coefficients": [0.2, 0.5, 0.0]}},
            {"kind": "rotation", "axis": [1.0, 0.0, 0.0], "coord": "knee",
             "function": {"kind": "spline", "x": KNEE_X, "y": [0.1, 0.05, 0.0, 0.02, 0.05, -0.1]}},
            {"kind": "translation", "axis": [1.0, 0.0, 0.0], "coord": "knee",
             "function": {"kind": "spline", "x": KNEE_X, "y": [-0.01, -0.005, 0.0, 0.003, 0.004, 0.02]}},
            {"kind": "translation", "axis": [0.0, 0.2, 1.0], "coord": "knee",
             "function": {"kind": "multiplier", "scale": 0.5,
                          "function": {"kind": "piecewise_linear", "x": [-2.0, 0.0, 1.0], "y": [0.0, 0.01, -0.02]}}},
        ], "range": [[-1.8, 0.0], [-0.2, 0.2]]}
SPEC = {"model": {"name": "leg"}, "segments": [
    {"name": "thigh", "parent": "world", "joint": "free", "offset": [0.0, 0.0, 1.0]}, KNEE,
    {"name": "foot", "parent": "shank", "joint": "hinge", "offset": [0.0, 0.0, -0.42]}]}


# the knee with fixed parts (OpenSim's Constant transform axes, locked coordinates): a constant turn between the
# driven rotations and a constant shift beside the driven translations
KNEE_CONST = dict(KNEE, drives=KNEE["drives"][:1] + [
    {"kind": "rotation", "axis": [0.2, -1.0, 0.4], "function": {"kind": "constant", "value": 0.35}}]
    + KNEE["drives"][1:2] + KNEE["drives"][3:] + [
    {"kind": "translation", "axis": [0.0, 1.0, 0.0], "function": {"kind": "constant", "value": -0.03}}])
SPEC_CONST = dict(SPEC, segments=[SPEC["segments"][0], KNEE_CONST, SPEC["segments"][2]])


@pytest.fixture(scope="module", params=["knee", "knee_with_constants"])
def body(request):
    return parse_spec(SPEC if request.param == "knee" else SPEC_CONST).body


def _state(body, seed):
    rng = np.random.default_rng(seed)
    q = rng.normal(size=body.ncoords) * 0.4
    q[body.coord_index("shank.knee")] = rng.uniform(-1.7, -0.1)
    return q, rng.normal(size=body.ncoords), rng.normal(size=body.ncoords)


def test_linear_unit_drives_about_xyz_are_the_euler_joint():
    seq = "zxy"
    spec_c = {"segments": [{"name": "a", "parent": "world", "joint": "custom", "coords": list("abc"),
                            "drives": [{"kind": "rotation", "axis": [float(ax == l) for ax in "xyz"], "coord": c}
                                       for l, c in zip(seq, "abc")]}]}
    spec_e = {"segments": [{"name": "a", "parent": "world", "joint": "euler", "sequence": seq,
                            "coords": list("abc")}]}
    bc, be = parse_spec(spec_c).body, parse_spec(spec_e).body
    rng = np.random.default_rng(0)
    q, qd, qdd = rng.normal(size=(3, 10, 3))
    kc, ke = forward(bc, q, qd, qdd, columns=True), forward(be, q, qd, qdd, columns=True)
    for f in ("R", "w", "dw", "h", "hd", "hdd"):
        np.testing.assert_allclose(getattr(kc, f), getattr(ke, f), atol=1e-13)


@pytest.mark.parametrize("seed", range(4))
def test_kinematics_are_the_derivatives_of_the_motion(body, seed):
    q, qd, qdd = _state(body, seed)
    k1 = forward(body, q, qd, qdd, columns=True)
    kb = forward(body, q[None], qd[None], qdd[None], columns=True)
    for f in ("R", "p", "v", "a", "w", "dw", "h", "hd", "hdd", "u", "ud", "udd"):
        np.testing.assert_allclose(getattr(k1, f), getattr(kb, f)[0], atol=1e-13, err_msg=f)

    def at(t):
        return forward(body, q + qd * t + qdd * t * t / 2, qd + qdd * t, qdd, columns=True)

    h = 1e-5
    kp, km = at(h), at(-h)
    d = lambda f: (getattr(kp, f) - getattr(km, f)) / (2 * h)  # noqa: E731
    np.testing.assert_allclose(d("p"), k1.v, atol=1e-8)
    np.testing.assert_allclose(d("v"), k1.a, atol=1e-8)
    np.testing.assert_allclose(d("w"), k1.dw, atol=1e-8)
    for f, g in (("h", "hd"), ("hd", "hdd"), ("u", "ud"), ("ud", "udd")):
        np.testing.assert_allclose(d(f), getattr(k1, g), atol=1e-8, err_msg=g)
    W = d("R") @ np.swapaxes(k1.R, -1, -2)
    np.testing.assert_allclose(np.stack([W[:, 2, 1], W[:, 0, 2], W[:, 1, 0]], -1), k1.w, atol=1e-8)
    # Jacobian columns: a point on the foot, moved coordinate by coordinate
    s = np.array([0.12, 0.02, -0.05])
    foot = body.segment_index("foot")
    x = k1.p[foot] + k1.R[foot] @ s
    (J,) = point_jacobian(body, k1, foot, x)
    for j in range(body.ncoords):
        e = np.zeros(body.ncoords)
        e[j] = 1e-6
        kp_, km_ = forward(body, q + e), forward(body, q - e)
        fd = ((kp_.p[foot] + kp_.R[foot] @ s) - (km_.p[foot] + km_.R[foot] @ s)) / 2e-6
        np.testing.assert_allclose(J[:, j], fd, atol=1e-8, err_msg=body.coord_names[j])


SENSORS = [
    {"name": "m", "type": "marker", "segment": "shank", "position": [0.03, -0.05, -0.2], "position_std": 0.01,
     "noise": 0.002},
    {"name": "p", "type": "pose", "segment": "foot", "position": [0.05, 0.0, -0.02], "position_std": 0.01,
     "rotation": [0.1, -0.2, 0.05], "rotation_std": 0.05, "noise": {"position": 0.002, "rotation": 0.01}},
    {"name": "g", "type": "gyro", "segment": "shank", "rotation": [0.2, 0.1, -0.3], "rotation_std": 0.05,
     "noise": 0.01},
    {"name": "acc", "type": "accel", "segment": "shank", "position": [0.02, 0.04, -0.15], "position_std": 0.01,
     "rotation": [0.1, 0.0, 0.2], "rotation_std": 0.05, "noise": 0.05},
    {"name": "mag", "type": "magnetometer", "segment": "foot", "rotation": [0.0, 0.1, 0.0], "rotation_std": 0.05,
     "noise": 0.01},
    {"name": "o", "type": "orientation", "segment": "shank", "rotation": [0.1, 0.1, 0.0], "rotation_std": 0.05,
     "noise": 0.01},
    {"name": "gon", "type": "goniometer", "joint": "shank", "coord": "knee", "gain": 1.0, "gain_std": 0.05,
     "noise": 0.01},
]


@pytest.mark.parametrize("seed", range(3))
@pytest.mark.parametrize("base", [SPEC, SPEC_CONST], ids=["knee", "knee_with_constants"])
def test_every_sensor_jacobian_matches_finite_differences_on_a_custom_joint(seed, base):
    spec = dict(base, model={"name": "leg", "magnetic_field": [0.2, 0.0, -0.4]}, sensors=SENSORS)
    model = load_model(spec)
    body = model.body
    q, qd, qdd = _state(body, seed)
    state = FrameState(q=q, qd=qd, qdd=qdd, offsets=np.array(body.offsets))
    for sensor in model.sensors:
        check_derivatives(sensor, body, state, sensor.mean)  # raises naming the worst entry


@pytest.mark.parametrize("f", [
    fn.Constant(0.3), fn.Linear(-1.5, 0.2), fn.Polynomial((0.3, -0.2, 1.0, 0.1)),
    fn.PiecewiseLinear((-1.0, 0.0, 2.0), (0.0, 1.0, -1.0)), fn.Spline(tuple(KNEE_X), (0.1, 0.05, 0.0, 0.02, 0.05, -0.1)),
    fn.Multiplier(2.0, fn.Spline((0.0, 1.0, 2.0), (0.0, 1.0, 0.0))),
    fn.Composite(fn.Polynomial((0.3, -0.2, 1.0, 0.1)), fn.Polynomial((0.1, 0.5, -0.2))),
    fn.Composite(fn.Spline(tuple(KNEE_X), (0.1, 0.05, 0.0, 0.02, 0.05, -0.1)),
                 fn.Multiplier(0.8, fn.Polynomial((0.2, 1.0, 0.1)))),
    fn.Composite(fn.Polynomial((0.5, 0.0, -1.0, 0.0)), fn.Composite(fn.Linear(-0.7, 0.1), fn.Polynomial((0.3, 0.0, 0.2)))),
], ids=["constant", "linear", "polynomial", "piecewise_linear", "spline", "multiplier", "composite_poly",
        "composite_spline", "composite_nested"])
def test_function_derivatives_are_finite_differences_of_the_values(f):
    x = np.linspace(-2.5, 2.5, 41) + 0.0123  # off the knots (piecewise functions have kinks there)
    h = 1e-5
    for order in (1, 2, 3):
        fd = (f(x + h, order - 1) - f(x - h, order - 1)) / (2 * h)
        np.testing.assert_allclose(f(x, order), fd, atol=2e-5 * max(1.0, float(np.abs(fd).max())))


def _divided_difference(x, y) -> float:
    """The highest divided difference f[x0, ..., xk]."""
    d = list(map(float, y))
    for j in range(1, len(x)):
        d = [(d[i + 1] - d[i]) / (x[i + j] - x[i]) for i in range(len(d) - 1)]
    return d[0]


def test_spline_is_opensims_simmspline_and_continues_along_its_end_tangents():
    """The Forsythe-Malcolm-Moler end conditions (not natural): on the first and last intervals the third
    derivative is that of the cubic through the four end points; with four points the spline IS that cubic;
    interpolation at the knots; C2 inside; linear continuation with zero second and third derivative outside;
    and, when OpenSim's bindings are installed, equal to ``opensim.SimmSpline`` (value, d1, d2) to 1e-12."""
    x = np.array([-2.0, -1.3, -1.0, -0.2, 0.0, 0.35, 1.1])
    y = np.array([0.1, 0.05, -0.02, 0.02, 0.06, -0.1, 0.3])
    f = fn.Spline(tuple(x), tuple(y))
    np.testing.assert_allclose(f(x), y, atol=1e-15)
    assert f(x[0] + 1e-3, 3) == pytest.approx(6 * _divided_difference(x[:4], y[:4]), rel=1e-10)
    assert f(x[-1] - 1e-3, 3) == pytest.approx(6 * _divided_difference(x[-4:], y[-4:]), rel=1e-10)
    assert abs(f(x[0], 2)) > 1e-3 and abs(f(x[-1], 2)) > 1e-3  # not natural
    for xi in x[1:-1]:  # value, slope and curvature continuous at the inner knots
        for order in (0, 1, 2):
            assert f(xi - 1e-11, order) == pytest.approx(f(xi + 1e-11, order), abs=1e-8)
    for xe, out in ((x[0], -2.7), (x[-1], 1.9)):
        assert f(out) == pytest.approx(f(xe) + f(xe, 1) * (out - xe), abs=1e-14)
        assert f(out, 1) == f(xe, 1) and f(out, 2) == 0.0 and f(out, 3) == 0.0
    x4, y4 = (0.0, 1.0, 2.5, 3.0), (0.0, 2.0, 1.0, 3.0)  # four points: the interpolating cubic itself
    cubic = np.polyfit(x4, y4, 3)
    t = np.linspace(0.0, 3.0, 31)
    for order in range(4):
        np.testing.assert_allclose(fn.Spline(x4, y4)(t, order), np.polyval(np.polyder(cubic, order), t), atol=1e-11)
    assert fn.Spline((0.0, 1.0), (1.0, 3.0))(np.array([-1.0, 0.25, 2.0])).tolist() == [-1.0, 1.5, 5.0]
    try:
        import opensim
    except ImportError:
        return  # the OpenSim comparison needs its bindings; the checks above are independent of them
    g = opensim.SimmSpline()
    for xi, yi in zip(x, y):
        g.addPoint(float(xi), float(yi))
    xs = np.concatenate([np.linspace(-2.6, 1.7, 173), x])
    for order in range(3):
        comps = opensim.StdVectorInt()
        for _ in range(order):
            comps.append(0)
        theirs = [g.calcValue(opensim.Vector(1, float(v))) if order == 0 else
                  g.calcDerivative(comps, opensim.Vector(1, float(v))) for v in xs]
        np.testing.assert_allclose(f(xs, order), theirs, rtol=0, atol=1e-12, err_msg=f"order {order}")


def test_constant_drives_are_fixed_turns_and_shifts():
    """A drive without a coordinate (``coord`` omitted, a constant function) is a fixed rotation or translation:
    J is the explicit product with the fixed turn between the driven rotations, it adds nothing to the motion
    axes, and a constant translation shifts t only."""
    from kinefuse.model import rotations as rot

    u = np.array([0.2, -1.0, 0.4]) / np.linalg.norm([0.2, -1.0, 0.4])
    seg = {"name": "a", "parent": "world", "joint": "custom", "coords": ["p", "r"], "drives": [
        {"kind": "rotation", "axis": [1.0, 0.0, 0.0], "coord": "p"},
        {"kind": "rotation", "axis": [0.2, -1.0, 0.4], "function": {"kind": "constant", "value": 0.35}},
        {"kind": "rotation", "axis": [0.0, 0.0, 1.0], "coord": "r", "function": {"kind": "linear", "slope": -2.0}},
        {"kind": "translation", "axis": [0.0, 1.0, 0.0], "function": {"kind": "constant", "value": -0.03}},
        {"kind": "translation", "axis": [1.0, 0.0, 0.0], "coord": "p", "function": {"kind": "linear", "slope": 0.1}}]}
    joint = parse_spec({"segments": [seg]}).body.segments[0].joint
    rng = np.random.default_rng(3)
    q, qd, qdd = rng.normal(size=(3, 7, 2))
    J, S, _, _ = joint.jet(q, qd, qdd)
    want = rot.elementary(0, q[:, 0]) @ rot.exp(0.35 * u) @ rot.elementary(2, -2.0 * q[:, 1])
    np.testing.assert_allclose(J, want, atol=1e-14)
    np.testing.assert_allclose(S[:, :, 0], np.broadcast_to([1.0, 0.0, 0.0], (7, 3)), atol=1e-15)
    np.testing.assert_allclose(S[:, :, 1], -2.0 * (rot.elementary(0, q[:, 0]) @ rot.exp(0.35 * u))[:, :, 2],
                               atol=1e-14)
    t, T, _, _ = joint.translation_jet(q, qd, qdd)
    np.testing.assert_allclose(t, np.stack([0.1 * q[:, 0], np.full(7, -0.03), np.zeros(7)], -1), atol=1e-15)
    np.testing.assert_allclose(T[:, 0, 0], 0.1)
    np.testing.assert_allclose(T[:, 1:, 0], 0.0)
    np.testing.assert_allclose(T[:, :, 1], 0.0)
    assert joint.translational == (False, False)


@pytest.mark.parametrize("edit, match", [
    (lambda s: s.update(drives=[]), r"segments\[1\].*drives: a custom joint needs a list of drives"),
    (lambda s: s["drives"][0].update(coord="kne"), r"drives\[0\].coord: must be one of the joint's coords"),
    (lambda s: s["drives"][0].update(axis=[0.0, 0.0, 0.0]), r"drives\[0\].axis: must be a nonzero vector"),
    (lambda s: s["drives"][0].update(kind="twist"), r"drives\[0\].kind: must be rotation or translation"),
    (lambda s: s["drives"][1]["function"].update(kind="sine"), r"drives\[1\].function.kind: unknown function kind"),
    (lambda s: s["drives"][2]["function"].update(x=[0.0, 0.0, 1.0, 2.0, 3.0, 4.0]), r"function.x: must increase"),
    (lambda s: s["drives"][3].update(speed=1), r"drives\[3\].speed: unknown field"),
    (lambda s: s["drives"][2].pop("coord"), r"drives\[2\].coord: is required unless the function is a constant"),
    (lambda s: s["drives"][0].pop("coord"), r"drives\[0\].coord: is required unless"),
    (lambda s: s["drives"][1].update(function={"kind": "composite", "inner": {"kind": "linear"}}),
     r"drives\[1\].function.outer: must be a table with a kind"),
    (lambda s: s.update(coords=["knee", "abd", "spare"]), r"coords: coordinate\(s\) spare drive nothing"),
    (lambda s: s["drives"].extend([{"kind": "rotation", "axis": [1.0, 0.0, 0.0], "coord": "abd"}] * 2),
     "at most 3 rotation drives"),
])
def test_bad_custom_joints_are_refused_with_the_field(edit, match):
    import copy

    spec = copy.deepcopy(SPEC)
    edit(spec["segments"][1])
    with pytest.raises(SpecError, match=match) as e:
        parse_spec(spec)
    assert "\n" not in str(e.value)


def test_drives_on_another_joint_type_are_refused():
    spec = {"segments": [{"name": "a", "parent": "world", "joint": "hinge", "drives": []}]}
    with pytest.raises(SpecError, match="only custom joints have drives"):
        parse_spec(spec)


def test_a_knee_with_a_sliding_centre_is_estimated_end_to_end():
    """Markers on a thigh and a shank whose knee centre slides with flexion (spline translations, OpenSim style);
    the filter recovers the knee angle to about half a degree and every coordinate within its error bars
    (measured, seed 2: knee 0.45, abd 1.87 (a twist about the shank's long axis, seen by markers 5 cm from it,
    through a gain of 0.5), foot 0.80 deg; error/std 0.86-1.03)."""
    sensors = [{"name": n, "type": "marker", "segment": seg, "position": pos, "noise": 0.002}
               for n, seg, pos in (("t1", "thigh", [0.05, 0.0, -0.1]), ("t2", "thigh", [0.0, 0.06, -0.25]),
                                   ("t3", "thigh", [-0.04, -0.03, -0.35]), ("s1", "shank", [0.05, 0.0, -0.1]),
                                   ("s2", "shank", [0.0, 0.05, -0.3]), ("s3", "shank", [-0.03, -0.04, -0.38]),
                                   ("f1", "foot", [0.12, 0.0, -0.05]), ("f2", "foot", [-0.04, 0.03, -0.06]))]
    model = load_model(dict(SPEC, sensors=sensors))
    sim = simulate(model, SimOptions(duration=4.0, rate=50.0, seed=2, miscalibrate=False))
    res = estimate(model, sim.recording)
    late = sim.time >= 1.0
    for c, tol in (("shank.knee", 0.7), ("shank.abd", 2.5), ("foot.angle", 1.1)):
        e = res.value(c) - sim.truth[:, sim.truth_columns.index(c)]
        assert np.degrees(np.sqrt(np.mean(e[late] ** 2))) < tol, c
        assert 0.6 < np.sqrt(np.mean((e / res.std(c))[late] ** 2)) < 1.5, c


def test_one_value_knot_search_is_the_vectorised_one_step_for_step():
    """The filter evaluates a spline at one value per frame through a plain-Python search; it must pick the
    interval the vectorised search (OpenSim's tie-breaking) picks, at knots, ends, beyond them and for NaN."""
    rng = np.random.default_rng(7)
    for n in (3, 4, 7, 12, 33):
        xs = np.sort(rng.uniform(-2, 2, n))
        xs[1:] = np.maximum(xs[1:], xs[:-1] + 1e-3)  # strictly increasing
        probes = np.concatenate([xs, (xs[1:] + xs[:-1]) / 2, rng.uniform(-3, 3, 50), [np.nan, -np.inf, np.inf]])
        many = fn._interval(xs, probes)
        one = [fn._interval(xs, np.float64(v)) for v in probes]
        assert all(np.ndim(k) == 0 for k in one)
        np.testing.assert_array_equal(np.array(one), many)
        spline = fn.Spline(tuple(xs), tuple(rng.normal(size=n)))
        for order in range(4):
            np.testing.assert_array_equal(np.array([spline(v, order) for v in probes[:-3]]),
                                          spline(probes[:-3], order))
