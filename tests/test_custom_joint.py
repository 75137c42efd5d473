"""The ``custom`` joint (OpenSim's CustomJoint): rotations about arbitrary axes and translations, each driven by a
function of one coordinate (kinefuse.model.joints, .functions, .kinematics, spec ``joint = "custom"``).

Checked: with slope-1 linear drives about x/y/z it is the euler joint exactly; with skewed axes, nonlinear
functions and coordinate-driven translations every kinematic quantity equals the finite-difference derivative
of the positions and orientations along a trajectory, the Jacobian columns equal finite differences in the
coordinates, the broadcast and single-frame paths agree, and every sensor type's analytic Jacobian matches
finite differences on it; the functions' derivatives; the spec's errors; and a simulated knee with a sliding
centre estimated end to end.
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


@pytest.fixture(scope="module")
def body():
    return parse_spec(SPEC).body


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
def test_every_sensor_jacobian_matches_finite_differences_on_a_custom_joint(seed):
    spec = dict(SPEC, model={"name": "leg", "magnetic_field": [0.2, 0.0, -0.4]}, sensors=SENSORS)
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
])
def test_function_derivatives_are_finite_differences_of_the_values(f):
    x = np.linspace(-2.5, 2.5, 41) + 0.0123  # off the knots (piecewise functions have kinks there)
    h = 1e-5
    for order in (1, 2, 3):
        fd = (f(x + h, order - 1) - f(x - h, order - 1)) / (2 * h)
        np.testing.assert_allclose(f(x, order), fd, atol=2e-5 * max(1.0, float(np.abs(fd).max())))


def test_spline_is_natural_and_continues_along_its_end_tangents():
    f = fn.Spline((0.0, 1.0, 2.0, 3.0), (0.0, 2.0, 1.0, 3.0))
    np.testing.assert_allclose(f(np.array([0.0, 1.0, 2.0, 3.0])), [0.0, 2.0, 1.0, 3.0], atol=1e-14)
    np.testing.assert_allclose(f(np.array([0.0, 3.0]), 2), 0.0, atol=1e-12)
    for xe, out in ((0.0, -0.7), (3.0, 3.9)):
        assert f(out) == pytest.approx(f(xe) + f(xe, 1) * (out - xe), abs=1e-12)


@pytest.mark.parametrize("edit, match", [
    (lambda s: s.update(drives=[]), r"segments\[1\].*drives: a custom joint needs a list of drives"),
    (lambda s: s["drives"][0].update(coord="kne"), r"drives\[0\].coord: must be one of the joint's coords"),
    (lambda s: s["drives"][0].update(axis=[0.0, 0.0, 0.0]), r"drives\[0\].axis: must be a nonzero vector"),
    (lambda s: s["drives"][0].update(kind="twist"), r"drives\[0\].kind: must be rotation or translation"),
    (lambda s: s["drives"][1]["function"].update(kind="sine"), r"drives\[1\].function.kind: unknown function kind"),
    (lambda s: s["drives"][2]["function"].update(x=[0.0, 0.0, 1.0, 2.0, 3.0, 4.0]), r"function.x: must increase"),
    (lambda s: s["drives"][3].update(speed=1), r"drives\[3\].speed: unknown field"),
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
