"""The ``.osim`` reader and its numpy forward kinematics (kinefuse.io.osim).

Parser tests need only the model files in ``shared/data`` (skipped when absent) or build synthetic models
here. The oracle tests (marked by ``pytest.importorskip("opensim")`` inside them) load the same files in
OpenSim 4.x and compare counts, names, coordinate properties, function values and marker / body positions.

Synthetic models cover what the real files do not: Ball / Free / Gimbal / Universal joints, non-unit and
non-orthogonal CustomJoint axes, nonzero constant rotations, chains of offset frames, markers on offset
frames, a spline coupler with a scale factor, ``NaturalCubicSpline`` and ``PiecewiseLinearFunction``
transform functions, and the OpenSim 3.x layout (joints nested in bodies). OpenSim's own conversion of a
3.x file rounds the joint frames to 6 significant digits, so the synthetic 3.x numbers are rounded to 5
decimals (all below 1) to make that conversion exact.
"""

from __future__ import annotations

import dataclasses
import re
import zlib
from pathlib import Path

import numpy as np
import pytest

from kinefuse.io.osim import (
    OsimFunction,
    OsimModel,
    body_transforms,
    coordinate_values,
    euler_xyz_matrix,
    joint_transform,
    marker_positions,
    read_osim,
)
from kinefuse.model.spec import SpecError
from osim_xml import data as _data, opensim_module as _opensim
from osim_xml import DATA, MODELS
from osim_xml import coord as _coord, joint as _joint, pof as _pof, vec as _vec, vec3 as _vec3

# (bodies without ground, joints, coordinates, markers, couplers, OpenSimDocument Version), as OpenSim 4.6 reports
COUNTS = {
    "gait2354": (12, 12, 23, 0, 0, 40000),
    "gait2354_subject01": (12, 12, 23, 39, 0, 40000),
    "gait10dof": (12, 12, 10, 0, 0, 40000),
    "gait10dof_subject01": (12, 12, 10, 39, 0, 40000),
    "rajagopal_walk": (22, 22, 33, 65, 2, 40500),
    "arm26": (3, 3, 2, 3, 0, 40000),
    "rajagopal_opensense": (22, 22, 39, 0, 2, 40000),
}


# ----------------------------------------------------------------------------------------------------------
# synthetic models
# ----------------------------------------------------------------------------------------------------------


def _body4(name: str, comps: str = "") -> str:
    c = f"<components>{comps}</components>" if comps else ""
    return (f'<Body name="{name}"><mass>1</mass><mass_center>0 0 0</mass_center>'
            f"<inertia>0.1 0.1 0.1 0 0 0</inertia>{c}</Body>")


def _named(fn: str) -> str:
    """An OpenSim 4 transform-axis function: the element carries name="function"."""
    return re.sub(r"^<(\w+)", r'<\1 name="function"', fn, count=1)


def _spatial_transform(axes, legacy: bool) -> str:
    out = []
    for name, coords, axis, fn in axes:
        f = f"<function>{fn}</function>" if legacy else _named(fn)
        out.append(f'<TransformAxis name="{name}"><coordinates>{coords}</coordinates><axis>{_vec(axis)}</axis>{f}'
                   "</TransformAxis>")
    return "<SpatialTransform>" + "".join(out) + "</SpatialTransform>"


def _document(model: str, version: int) -> str:
    return f'<?xml version="1.0" encoding="UTF-8" ?>\n<OpenSimDocument Version="{version}">{model}</OpenSimDocument>\n'


LIN = "<LinearFunction><coefficients>1 0</coefficients></LinearFunction>"


def _const(v: float) -> str:
    return f"<Constant><value>{v}</value></Constant>"


def rich_v4_model() -> str:
    """Every supported joint type, offset-frame chains, markers on frames, a spline coupler (OpenSim 4 layout)."""
    rng = np.random.default_rng(3)

    def r(s: float = 1.0):
        return rng.uniform(-1, 1, 3) * s

    names = [f"b{i}" for i in range(1, 10)]
    bodies = [_body4(n) for n in names]
    bodies[2] = _body4("b3", _pof("b3_frame", "..", r(0.1), r()))
    st6 = [
        ("rotation1", "c6a", [0.3, 0.2, 1.0], LIN),
        ("rotation2", "c6b", [1.0, 0.4, -0.2],
         "<PolynomialFunction><coefficients>0.3 -0.2 0.9 0.05</coefficients></PolynomialFunction>"),
        ("rotation3", "", [0.1, 1.0, 0.3], _const(0.4)),
        ("translation1", "c6a", [2.0, 0.0, 0.1],
         "<NaturalCubicSpline><x>-2 -1 0 0.5 1 2</x><y>0.01 0.03 -0.02 0.0 0.05 0.02</y></NaturalCubicSpline>"),
        ("translation2", "c6b", [0.0, 1.0, 0.2],
         "<MultiplierFunction><function><SimmSpline><x>-2 -0.5 0.7 2</x><y>-0.4 -0.41 -0.39 -0.42</y>"
         + "</SimmSpline></function><scale>1.1</scale></MultiplierFunction>"),
        ("translation3", "c6b", [0.1, 0.0, 1.0],
         "<PiecewiseLinearFunction><x>-2 -0.3 0.4 2</x><y>0.0 0.02 -0.01 0.03</y></PiecewiseLinearFunction>"),
    ]
    st8 = [  # coordinates listed in the other order than the transform axes use them
        ("rotation1", "c8b", [0, 0, 1], LIN),
        ("rotation2", "c8a", [1, 0, 0], LIN),
        ("rotation3", "", [0, 1, 0], _const(0)),
        ("translation1", "c8a", [1, 0, 0], "<LinearFunction><coefficients>0.1 0.02</coefficients></LinearFunction>"),
        ("translation2", "", [0, 1, 0], _const(0)),
        ("translation3", "", [0, 0, 1], _const(0)),
    ]

    def joint(tag, name, parent, child, coords, extra="", parent_path=None):
        return _joint(tag, name, parent, child, coords, r, extra, parent_path)

    joints = [
        joint("FreeJoint", "j1", "ground", "b1", [_coord(n, 0.1, (-1, 1)) for n in ("rx", "ry", "rz")]
              + [_coord(n, 0.2, (-1, 1)) for n in ("tx", "ty", "tz")]),
        joint("BallJoint", "j2", "b1", "b2", [_coord(n) for n in ("b_x", "b_y", "b_z")]),
        joint("GimbalJoint", "j3", "b2", "b3", [_coord(n) for n in ("g_x", "g_y", "g_z")]),
        joint("UniversalJoint", "j4", "b3", "b4", [_coord(n) for n in ("u_x", "u_y")],
              parent_path="/bodyset/b3/b3_frame"),
        joint("PinJoint", "j5", "b4", "b5", [_coord("pin", 0.3, (-2, 2))]),
        joint("CustomJoint", "j6", "b5", "b6", [_coord("c6a", 0.0, (-1.9, 1.9)), _coord("c6b", 0.0, (-1.9, 1.9))],
              _spatial_transform(st6, legacy=False)),
        joint("WeldJoint", "j7", "b6", "b7", []),
        joint("CustomJoint", "j8", "b7", "b8", [_coord("c8a"), _coord("c8b", 0.0, (-1, 1), locked=True)],
              _spatial_transform(st8, legacy=False)),
        joint("PinJoint", "j9", "b2", "b9", [_coord("dep", 0.0, (-3, 3))]),
    ]

    def marker(name, frame):
        return (f'<Marker name="{name}"><socket_parent_frame>{frame}</socket_parent_frame>'
                f"<location>{_vec(r(0.2))}</location><fixed>false</fixed></Marker>")

    markers = "".join(marker(f"m{i}", f"/bodyset/{n}") for i, n in enumerate(names))
    markers += marker("m_frame", "/bodyset/b3/b3_frame") + marker("m_joint_frame", "/jointset/j5/j5_p")
    markers += marker("m_ground", "/ground")
    coupler = ('<CoordinateCouplerConstraint name="cc"><isEnforced>true</isEnforced><coupled_coordinates_function>'
               "<SimmSpline><x>-1.5 -0.5 0 0.6 1.5</x><y>-1 -0.2 0.1 0.5 0.8</y></SimmSpline>"
               "</coupled_coordinates_function><independent_coordinate_names>pin</independent_coordinate_names>"
               "<dependent_coordinate_name>dep</dependent_coordinate_name><scale_factor>1.3</scale_factor>"
               "</CoordinateCouplerConstraint>")
    model = (f'<Model name="rich"><Ground name="ground"/><gravity>0 -9.80665 0</gravity>'
             f'<BodySet name="bodyset"><objects>{"".join(bodies)}</objects></BodySet>'
             f'<JointSet name="jointset"><objects>{"".join(joints)}</objects></JointSet>'
             f'<ConstraintSet name="constraintset"><objects>{coupler}</objects></ConstraintSet>'
             f'<MarkerSet name="markerset"><objects>{markers}</objects></MarkerSet></Model>')
    return _document(model, 40000)


def legacy_model(layout: str) -> str:
    """The same chain (Free, Ball, Custom with splines, Pin, Weld, coupler) in the OpenSim 3 layout
    (``layout="v3"``, joints nested in bodies) or the OpenSim 4 layout (``"v4"``)."""
    rng = np.random.default_rng(5)

    def r(s: float = 1.0):
        return np.round(rng.uniform(-1, 1, 3) * s, 5)

    st = [
        ("rotation1", "k", [0, 0, 1], LIN),
        ("rotation2", "", [1, 0, 0], _const(0)),
        ("rotation3", "k", [0, 1, 0], "<SimmSpline><x>-2 -1 0 1 2</x><y>0.1 -0.05 0 0.08 0.2</y></SimmSpline>"),
        ("translation1", "k", [1, 0, 0],
         "<MultiplierFunction><function><SimmSpline><x>-2 -1 0 1 2</x><y>0.01 0.02 0 -0.01 0.01</y></SimmSpline>"
         + "</function><scale>1.2</scale></MultiplierFunction>"),
        ("translation2", "k", [0, 1, 0], "<SimmSpline><x>-2 0 2</x><y>-0.4 -0.38 -0.41</y></SimmSpline>"),
        ("translation3", "", [0, 0, 1], _const(0.01)),
    ]
    spec = [  # tag, name, parent, child, coordinates, extra
        ("FreeJoint", "j1", "ground", "b1", [_coord(n, 0.1, (-1, 1)) for n in ("rx", "ry", "rz", "tx", "ty", "tz")]),
        ("BallJoint", "j2", "b1", "b2", [_coord(n) for n in ("b_x", "b_y", "b_z")]),
        ("CustomJoint", "j3", "b2", "b3", [_coord("k", 0.2, (-1.9, 1.9))]),
        ("PinJoint", "j4", "b3", "b4", [_coord("pin", 0.0, (-2, 2))]),
        ("WeldJoint", "j5", "b4", "b5", []),
        ("PinJoint", "j6", "b3", "b6", [_coord("dep", 0.0, (-3, 3))]),
    ]
    offsets = {name: (r(0.2), r(), r(0.1), r()) for _, name, *_ in spec}
    locations = {f"b{i}": r(0.2) for i in range(1, 7)}
    coupler_v3 = ('<CoordinateCouplerConstraint name="cc"><isDisabled>false</isDisabled>'
                  "<coupled_coordinates_function><LinearFunction><coefficients>-0.5 0.1</coefficients>"
                  "</LinearFunction></coupled_coordinates_function>"
                  "<independent_coordinate_names>pin</independent_coordinate_names>"
                  "<dependent_coordinate_name>dep</dependent_coordinate_name><scale_factor>2</scale_factor>"
                  "</CoordinateCouplerConstraint>")
    if layout == "v3":
        def body3(name, joint=""):
            return (f'<Body name="{name}"><mass>1</mass><mass_center>0 0 0</mass_center><inertia_xx>0.1</inertia_xx>'
                    "<inertia_yy>0.1</inertia_yy><inertia_zz>0.1</inertia_zz><inertia_xy>0</inertia_xy>"
                    f"<inertia_xz>0</inertia_xz><inertia_yz>0</inertia_yz><Joint>{joint}</Joint></Body>")

        bodies = [body3("ground")]
        for tag, name, parent, child, coords in spec:
            pt, po, ct, co = offsets[name]
            extra = _spatial_transform(st, legacy=True) if tag == "CustomJoint" else ""
            bodies.append(body3(child, (
                f'<{tag} name="{name}"><parent_body>{parent}</parent_body>'
                f"<location_in_parent>{_vec(pt)}</location_in_parent>"
                f"<orientation_in_parent>{_vec(po)}</orientation_in_parent><location>{_vec(ct)}</location>"
                f"<orientation>{_vec(co)}</orientation><CoordinateSet><objects>{''.join(coords)}</objects>"
                f"</CoordinateSet><reverse>false</reverse>{extra}</{tag}>")))
        markers = "".join(f'<Marker name="m{b}"><body>{b}</body><location>{_vec(loc)}</location>'
                          "<fixed>false</fixed></Marker>" for b, loc in locations.items())
        model = (f'<Model name="legacy"><gravity>0 -9.80665 0</gravity><BodySet><objects>{"".join(bodies)}</objects>'
                 f"</BodySet><ConstraintSet><objects>{coupler_v3}</objects></ConstraintSet>"
                 f"<MarkerSet><objects>{markers}</objects></MarkerSet></Model>")
        return _document(model, 30000)
    bodies = [_body4(child) for _, _, _, child, _ in spec]
    joints = []
    for tag, name, parent, child, coords in spec:
        pt, po, ct, co = offsets[name]
        extra = _spatial_transform(st, legacy=False) if tag == "CustomJoint" else ""
        pp = "/ground" if parent == "ground" else f"/bodyset/{parent}"
        frames = _pof(f"{parent}_offset", pp, pt, po) + _pof(f"{child}_offset", f"/bodyset/{child}", ct, co)
        joints.append(f'<{tag} name="{name}"><socket_parent_frame>{parent}_offset</socket_parent_frame>'
                      f"<socket_child_frame>{child}_offset</socket_child_frame>"
                      f"<coordinates>{''.join(coords)}</coordinates><frames>{frames}</frames>{extra}</{tag}>")
    markers = "".join(f'<Marker name="m{b}"><socket_parent_frame>/bodyset/{b}</socket_parent_frame>'
                      f"<location>{_vec(loc)}</location><fixed>false</fixed></Marker>" for b, loc in locations.items())
    coupler = coupler_v3.replace("<isDisabled>false</isDisabled>", "<isEnforced>true</isEnforced>")
    model = (f'<Model name="legacy"><Ground name="ground"/><gravity>0 -9.80665 0</gravity>'
             f'<BodySet name="bodyset"><objects>{"".join(bodies)}</objects></BodySet>'
             f'<JointSet name="jointset"><objects>{"".join(joints)}</objects></JointSet>'
             f'<ConstraintSet name="constraintset"><objects>{coupler}</objects></ConstraintSet>'
             f'<MarkerSet name="markerset"><objects>{markers}</objects></MarkerSet></Model>')
    return _document(model, 40000)


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("osim")
    out = {"rich_v4": d / "rich_v4.osim", "legacy_v3": d / "legacy_v3.osim", "legacy_v4": d / "legacy_v4.osim"}
    out["rich_v4"].write_text(rich_v4_model())
    out["legacy_v3"].write_text(legacy_model("v3"))
    out["legacy_v4"].write_text(legacy_model("v4"))
    return out


def _model_path(key: str, synthetic: dict[str, Path]) -> Path:
    return synthetic[key] if key in synthetic else _data(MODELS[key])


# ----------------------------------------------------------------------------------------------------------
# parser tests (no OpenSim)
# ----------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("key", list(MODELS))
def test_reads_every_model(key):
    model = read_osim(_data(MODELS[key]))
    nb, nj, nc, nm, ncc, version = COUNTS[key]
    assert (len(model.bodies) - 1, len(model.joints), len(model.coordinates), len(model.markers),
            len(model.constraints), model.version) == (nb, nj, nc, nm, ncc, version)
    assert model.bodies[0] == "ground"
    assert model.source == str(_data(MODELS[key]))
    np.testing.assert_allclose(model.gravity, [0, -9.80665, 0], atol=1e-4)
    placed = {"ground"}
    for j in model.joints:  # parent before child; every body the child of exactly one joint
        assert j.parent in placed and j.child not in placed
        placed.add(j.child)
        assert [a.name for a in j.axes] == ["rotation1", "rotation2", "rotation3",
                                           "translation1", "translation2", "translation3"]
        for a in j.axes:
            assert abs(np.linalg.norm(a.axis) - 1.0) < 1e-12
            assert set(a.coordinates) <= set(j.coordinates)
    assert placed == set(model.bodies)
    assert {m.body for m in model.markers} <= set(model.bodies)
    assert len(set(model.coordinate_names)) == len(model.coordinates)
    for c in model.coordinates:
        assert c.range[0] <= c.default_value <= c.range[1] or c.locked
        assert c.motion_type in ("rotational", "translational", "coupled")


def test_representation_is_immutable():
    model = read_osim(_data(MODELS["gait2354_subject01"]))
    with pytest.raises(dataclasses.FrozenInstanceError):
        model.name = "x"  # type: ignore[misc]
    with pytest.raises(ValueError):
        model.markers[0].location[0] = 1.0
    with pytest.raises(ValueError):
        model.joints[0].parent_offset.position[0] = 1.0
    assert model.markers[0].location.dtype == np.float64


def test_gait2354_content():
    model = read_osim(_data(MODELS["gait2354_subject01"]))
    knee = model.joint("knee_r")
    assert (knee.type, knee.parent, knee.child, knee.coordinates) == ("CustomJoint", "femur_r", "tibia_r",
                                                                      ("knee_angle_r",))
    t1 = knee.axes[3]
    assert t1.name == "translation1" and t1.coordinates == ("knee_angle_r",)
    assert t1.function.kind == "multiplier" and t1.function.inner.kind == "spline"
    assert t1.function.scale == pytest.approx(1.14724)
    np.testing.assert_allclose(model.joint("ankle_r").parent_offset.position, [0, -0.425065, 0])
    ty = model.coordinate("pelvis_ty")
    assert ty.default_value == pytest.approx(1.015) and ty.motion_type == "translational"
    np.testing.assert_allclose(ty.range, [-1, 2])
    assert model.coordinate("knee_angle_r").motion_type == "rotational"


def test_pin_joint_by_hand(tmp_path):
    """A single PinJoint with offsets: the marker where the formula X_GP X_PF Rz(q) X_CM^-1 puts it."""
    pt, po, ct, co = [0.1, 0.2, 0.3], [0.3, -0.2, 0.5], [0.05, -0.1, 0.02], [-0.4, 0.1, 0.2]
    frames = _pof("g_off", "/ground", pt, po) + _pof("b_off", "/bodyset/b", ct, co)
    model = (f'<Model name="pin"><Ground name="ground"/><BodySet name="bodyset"><objects>{_body4("b")}</objects>'
             '</BodySet><JointSet name="jointset"><objects><PinJoint name="pin"><socket_parent_frame>g_off'
             "</socket_parent_frame><socket_child_frame>b_off</socket_child_frame>"
             f'<coordinates>{_coord("q")}</coordinates><frames>{frames}</frames></PinJoint></objects></JointSet>'
             '<MarkerSet name="markerset"><objects><Marker name="m"><socket_parent_frame>/bodyset/b'
             "</socket_parent_frame><location>0.3 0 0</location></Marker></objects></MarkerSet></Model>")
    path = tmp_path / "pin.osim"
    path.write_text(_document(model, 40000))
    m = read_osim(path)
    q = 0.7

    def Rx(a):
        return np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])

    def Ry(a):
        return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])

    def Rz(a):
        return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])

    Rp, Rc = Rx(po[0]) @ Ry(po[1]) @ Rz(po[2]), Rx(co[0]) @ Ry(co[1]) @ Rz(co[2])
    np.testing.assert_allclose(euler_xyz_matrix(po), Rp, atol=1e-15)
    R = Rp @ Rz(q) @ Rc.T
    p = np.array(pt) - R @ np.array(ct)
    X = body_transforms(m, {"q": q})["b"]
    np.testing.assert_allclose(X[0], R, atol=1e-14)
    np.testing.assert_allclose(X[1], p, atol=1e-14)
    np.testing.assert_allclose(marker_positions(m, {"q": q})["m"], p + R @ [0.3, 0, 0], atol=1e-14)
    Rj, pj = joint_transform(m.joint("pin"), {"q": q})
    np.testing.assert_allclose(Rj, Rz(q), atol=1e-15)
    np.testing.assert_allclose(pj, 0.0)


def test_legacy_layout_equals_v4_layout(synthetic):
    """The OpenSim 3 layout (joints nested in bodies) and the OpenSim 4 layout of one model agree exactly."""
    m3, m4 = read_osim(synthetic["legacy_v3"]), read_osim(synthetic["legacy_v4"])
    assert m3.version == 30000 and m4.version == 40000
    assert m3.bodies == m4.bodies and m3.coordinate_names == m4.coordinate_names
    assert [j.name for j in m3.joints] == [j.name for j in m4.joints]
    assert [j.type for j in m3.joints] == ["FreeJoint", "BallJoint", "CustomJoint", "PinJoint", "WeldJoint", "PinJoint"]
    assert m3.constraints[0].scale_factor == 2.0 and m3.constraints[0].enforced
    rng = np.random.default_rng(0)
    q = {c.name: rng.uniform(*c.range, size=7) for c in m3.coordinates}
    p3, p4 = marker_positions(m3, q), marker_positions(m4, q)
    assert set(p3) == set(p4) == {f"mb{i}" for i in range(1, 7)}
    for k in p3:
        assert p3[k].shape == (7, 3)
        np.testing.assert_array_equal(p3[k], p4[k])
    lower = synthetic["legacy_v3"].with_name("legacy_v3_lowercase.osim")  # <joint> as well as <Joint>
    lower.write_text(legacy_model("v3").replace("<Joint>", "<joint>").replace("</Joint>", "</joint>"))
    pl = marker_positions(read_osim(lower), q)
    for k in p3:
        np.testing.assert_array_equal(pl[k], p3[k])


def test_offset_frames_and_coordinate_order(synthetic):
    m = read_osim(synthetic["rich_v4"])
    assert m.joint("j4").parent == "b3"  # through /bodyset/b3/b3_frame
    assert m.marker("m_frame").body == "b3" and m.marker("m_joint_frame").body == "b4"
    assert m.marker("m_ground").body == "ground"
    assert m.joint("j8").coordinates == ("c8b", "c8a")  # OpenSim's order: as the transform axes use them
    assert [j.type for j in m.joints][:5] == ["FreeJoint", "BallJoint", "GimbalJoint", "UniversalJoint", "PinJoint"]
    assert m.joint("j6").axes[3].function.tag == "NaturalCubicSpline"
    assert m.coordinate("c6b").motion_type == "coupled"


def test_coordinate_values_and_couplers(synthetic):
    m = read_osim(synthetic["rich_v4"])
    cc = m.constraints[0]
    assert (cc.dependent, cc.independent, cc.scale_factor) == ("dep", ("pin",), 1.3)
    v = coordinate_values(m, {"pin": 0.4, "dep": 99.0})
    assert v["dep"] == pytest.approx(1.3 * cc.function.value(0.4))  # the given dependent value is overridden
    assert v["rx"] == pytest.approx(0.1)  # default
    with pytest.raises(KeyError, match="nope"):
        coordinate_values(m, {"nope": 1.0})
    batch = marker_positions(m, {"pin": np.linspace(-1, 1, 5)})
    single = marker_positions(m, {"pin": 0.5})
    np.testing.assert_allclose(batch["m8"][3], single["m8"], atol=1e-14)
    assert batch["m0"].shape == (5, 3) and single["m0"].shape == (3,)


# --- functions ----------------------------------------------------------------------------------------------


def _fd(f, x, h=1e-6):
    return (f(x + h) - f(x - h)) / (2 * h)


def test_spline_interpolates_and_is_c2():
    x = np.array([-2.0944, -1.74533, -1.39626, -1.0472, -0.698132, -0.349066, -0.174533, 0.197344, 0.337395])
    y = np.sin(2 * x) * 0.01
    f = OsimFunction("spline", x=x, y=y, tag="SimmSpline")
    np.testing.assert_allclose(f.value(x), y, atol=1e-15)
    for xi in x[1:-1]:  # value, slope and curvature continuous at the knots
        for g in (f.value, f.d1, f.d2):
            assert abs(g(xi - 1e-10) - g(xi + 1e-10)) < 1e-7
    t = np.linspace(-2.5, 0.8, 301)
    np.testing.assert_allclose(f.d1(t), _fd(f.value, t), atol=1e-7)
    inside = (t > x[0] + 1e-5) & (t < x[-1] - 1e-5)
    np.testing.assert_allclose(f.d2(t)[inside], _fd(f.d1, t)[inside], atol=1e-6)
    # linear extrapolation with the end slopes
    np.testing.assert_allclose(f.value(-3.0), y[0] + (-3.0 - x[0]) * f.d1(x[0]), atol=1e-15)
    assert f.d2(5.0) == 0.0
    # not a natural spline: end curvature is not zero (FMM end conditions)
    assert abs(f.d2(x[0])) > 1e-4


def test_spline_with_two_and_three_points():
    f2 = OsimFunction("spline", x=[0, 1], y=[1, 3])
    np.testing.assert_allclose(f2.value([0.25, 2.0]), [1.5, 5.0])
    f3 = OsimFunction("spline", x=[0, 1, 3], y=[1, 3, 0])
    np.testing.assert_allclose(f3.value([0, 1, 3]), [1, 3, 0], atol=1e-15)


def test_other_functions():
    lin = OsimFunction("linear", coefficients=[2.0, -1.0])
    np.testing.assert_allclose(lin.value([0, 1.5]), [-1, 2])
    np.testing.assert_allclose(lin.d1([0, 3]), [2, 2])
    assert lin.d2(1.0) == 0.0
    poly = OsimFunction("polynomial", coefficients=[1.0, 2.0, 3.0])  # x^2 + 2x + 3
    assert poly.value(2.0) == pytest.approx(11.0) and poly.d1(2.0) == pytest.approx(6.0)
    assert poly.d2(-4.0) == pytest.approx(2.0)
    inner = OsimFunction("spline", x=[-1, 0, 1, 2], y=[0, 1, 0, 2])
    mult = OsimFunction("multiplier", scale=-1.5, inner=inner)
    t = np.linspace(-2, 3, 41)
    for g, h in ((mult.value, inner.value), (mult.d1, inner.d1), (mult.d2, inner.d2)):
        np.testing.assert_allclose(g(t), -1.5 * h(t))
    pwl = OsimFunction("piecewise_linear", x=[0, 1, 3], y=[0, 2, 1])
    np.testing.assert_allclose(pwl.value([-1, 0.5, 2, 4]), [-2, 1, 1.5, 0.5])
    np.testing.assert_allclose(pwl.d1([-1, 0.5, 2, 4]), [2, 2, -0.5, -0.5])
    np.testing.assert_allclose(pwl.d1(np.linspace(0.1, 2.9, 9)), _fd(pwl.value, np.linspace(0.1, 2.9, 9)))
    const = OsimFunction("constant", coefficients=[0.25])
    assert const.value(np.zeros((2, 3))).shape == (2, 3) and const.d1(1.0) == 0.0
    with pytest.raises(ValueError, match="increasing"):
        OsimFunction("spline", x=[0, 0], y=[1, 2])


def test_functions_are_evaluated_by_kinefuse_model_functions():
    """One implementation: each OsimFunction is a kinefuse.model.functions.Function (SimmSpline -> Spline,
    the multiplier's inner function included), and value / d1 / d2 are its orders 0, 1, 2."""
    from kinefuse.model import functions as fn

    x, y = [-1.0, 0.0, 0.5, 2.0, 2.5], [0.0, 1.0, 0.2, 2.0, 1.0]
    cases = [(OsimFunction("spline", x=x, y=y), fn.Spline), (OsimFunction("piecewise_linear", x=x, y=y),
             fn.PiecewiseLinear), (OsimFunction("polynomial", coefficients=[1.0, 2.0, 3.0]), fn.Polynomial),
             (OsimFunction("linear", coefficients=[2.0, -1.0]), fn.Linear),
             (OsimFunction("constant", coefficients=[0.25]), fn.Constant),
             (OsimFunction("multiplier", scale=-1.5, inner=OsimFunction("spline", x=x, y=y)), fn.Multiplier)]
    t = np.linspace(-2.0, 3.0, 37)
    for f, cls in cases:
        g = f.to_function()
        assert isinstance(g, cls) and g.kind == f.kind
        for order, ours in enumerate((f.value, f.d1, f.d2)):
            np.testing.assert_array_equal(ours(t), g(t, order))
    assert cases[-1][0].to_function().function == fn.Spline(tuple(x), tuple(y))


# --- bad input ----------------------------------------------------------------------------------------------


def _one_line_error(path: Path, *fragments: str) -> None:
    with pytest.raises(SpecError) as e:
        read_osim(path)
    msg = str(e.value)
    assert "\n" not in msg and msg.startswith(str(path)), msg
    for f in fragments:
        assert f in msg, msg


def _edited(tmp_path: Path, name: str, edit, key: str = "gait2354") -> Path:
    text = _data(MODELS[key]).read_text()
    out = tmp_path / name
    out.write_text(edit(text))
    return out


def _knee_span(text: str) -> tuple[int, int]:
    start = text.index('<CustomJoint name="knee_r">')
    return start, text.index("</CustomJoint>", start) + len("</CustomJoint>")


def test_missing_truncated_and_non_xml(tmp_path):
    _one_line_error(tmp_path / "absent.osim", "no such file")
    truncated = _edited(tmp_path, "truncated.osim", lambda t: t[: len(t) // 3])
    _one_line_error(truncated, "not valid XML", "line")
    junk = tmp_path / "junk.osim"
    junk.write_bytes(b"this is not xml\n\x00\x01")
    _one_line_error(junk, "not valid XML (line 1")
    other = tmp_path / "other.osim"
    other.write_text('<?xml version="1.0"?>\n<Document><Model name="x"/></Document>\n')
    _one_line_error(other, "not an OpenSim model", "<Document>")
    no_model = tmp_path / "no_model.osim"
    no_model.write_text('<OpenSimDocument Version="40000"><InverseKinematicsTool/></OpenSimDocument>')
    _one_line_error(no_model, "no <Model>")


def test_unsupported_joint_type(tmp_path):
    def edit(t):
        a, b = _knee_span(t)
        block = t[a:b].replace("<CustomJoint ", "<EllipsoidJoint ").replace("</CustomJoint>", "</EllipsoidJoint>")
        return t[:a] + block + t[b:]

    path = _edited(tmp_path, "ellipsoid.osim", edit)
    with pytest.raises(SpecError) as e:
        read_osim(path)
    assert str(e.value) == f"{path}: joint 'knee_r' (body 'tibia_r'): unsupported joint type EllipsoidJoint"


def test_unsupported_function(tmp_path):
    def edit(t):  # the first SimmSpline of the knee becomes a Sine
        a, b = _knee_span(t)
        block = re.sub(r"<SimmSpline\b", "<Sine", t[a:b], count=1).replace("</SimmSpline>", "</Sine>", 1)
        return t[:a] + block + t[b:]

    path = _edited(tmp_path, "sine.osim", edit)
    _one_line_error(path, "joint 'knee_r' (body 'tibia_r')", "transform axis 'translation1'",
                    "unsupported function type Sine")
    nested = _edited(tmp_path, "sine_in_multiplier.osim", edit, key="gait2354_subject01")  # MultiplierFunction(Sine)
    with pytest.raises(SpecError) as e:
        read_osim(nested)
    assert str(e.value) == (f"{nested}: joint 'knee_r' (body 'tibia_r'): transform axis 'translation1': "
                            "unsupported function type Sine")


def test_unknown_frames_and_bodies(tmp_path):
    def edit(t):
        a, b = _knee_span(t)
        block = t[a:b].replace("<socket_parent_frame>femur_r_offset<", "<socket_parent_frame>femur_x_offset<")
        return t[:a] + block + t[b:]

    _one_line_error(_edited(tmp_path, "frame.osim", edit), "joint 'knee_r' (body 'tibia_r')",
                    "unknown parent frame 'femur_x_offset'")

    def edit_pof(t):
        a, b = _knee_span(t)
        block = t[a:b].replace("<socket_parent>/bodyset/femur_r<", "<socket_parent>/bodyset/femur_x<")
        return t[:a] + block + t[b:]

    _one_line_error(_edited(tmp_path, "pof.osim", edit_pof), "unknown parent frame '/bodyset/femur_x'")
    legacy = tmp_path / "legacy_bad.osim"
    legacy.write_text(legacy_model("v3").replace("<parent_body>b2</parent_body>", "<parent_body>b9</parent_body>"))
    _one_line_error(legacy, "joint 'j3' (body 'b3')", "unknown parent body 'b9'")
    bad_coupler = tmp_path / "coupler_bad.osim"
    bad_coupler.write_text(legacy_model("v4").replace("<dependent_coordinate_name>dep<",
                                                      "<dependent_coordinate_name>depp<"))
    _one_line_error(bad_coupler, "constraint 'cc'", "unknown coordinate 'depp'")
    cycle = tmp_path / "coupler_cycle.osim"
    text = legacy_model("v4")
    second = re.search(r"<CoordinateCouplerConstraint.*?</CoordinateCouplerConstraint>", text).group(0)
    second = (second.replace('name="cc"', 'name="cc2"').replace(">pin<", ">tmp<").replace(">dep<", ">pin<")
              .replace(">tmp<", ">dep<"))
    cycle.write_text(text.replace("</CoordinateCouplerConstraint>", "</CoordinateCouplerConstraint>" + second, 1))
    _one_line_error(cycle, "'cc'", "'cc2'", "cycle")
    bad_number = tmp_path / "number_bad.osim"
    bad_number.write_text(legacy_model("v4").replace("<range>-2 2</range>", "<range>-2 two</range>"))
    _one_line_error(bad_number, "coordinate 'pin'", "<range>")


# ----------------------------------------------------------------------------------------------------------
# oracle tests (OpenSim)
# ----------------------------------------------------------------------------------------------------------


def _both(key, synthetic):
    """``(opensim, my reading, OpenSim's model, its initial state)`` of one model."""
    opensim = _opensim()
    path = _model_path(key, synthetic)
    m = opensim.Model(str(path))
    return opensim, read_osim(path), m, m.initSystem()


def _names(s) -> list[str]:
    return [s.get(i).getName() for i in range(s.getSize())]


@pytest.mark.parametrize("key", list(MODELS) + ["rich_v4", "legacy_v3"])
def test_structure_matches_opensim(key, synthetic):
    opensim, mine, m, _ = _both(key, synthetic)
    assert m.getNumBodies() == len(mine.bodies) - 1
    assert m.getNumJoints() == len(mine.joints)
    assert m.getNumCoordinates() == len(mine.coordinates)
    assert m.getMarkerSet().getSize() == len(mine.markers)
    assert _names(m.getBodySet()) == list(mine.bodies[1:])
    assert sorted(_names(m.getJointSet())) == sorted(j.name for j in mine.joints)
    assert _names(m.getCoordinateSet()) == list(mine.coordinate_names)
    assert _names(m.getMarkerSet()) == list(mine.marker_names)
    js = m.getJointSet()
    for i in range(js.getSize()):
        j = js.get(i)
        mj = mine.joint(j.getName())
        assert j.getConcreteClassName() == mj.type
        assert j.getParentFrame().findBaseFrame().getName() == mj.parent
        assert j.getChildFrame().findBaseFrame().getName() == mj.child
        assert [j.get_coordinates(k).getName() for k in range(j.numCoordinates())] == list(mj.coordinates)


@pytest.mark.parametrize("key", list(MODELS) + ["rich_v4", "legacy_v3"])
def test_coordinates_match_opensim(key, synthetic):
    opensim, mine, m, _ = _both(key, synthetic)
    types = {1: "rotational", 2: "translational", 3: "coupled"}
    cs = m.getCoordinateSet()
    for i in range(cs.getSize()):
        c = cs.get(i)
        mc = mine.coordinate(c.getName())
        assert mc.default_value == c.getDefaultValue()
        assert tuple(mc.range) == (c.getRangeMin(), c.getRangeMax())
        assert mc.locked == c.getDefaultLocked()
        assert mc.clamped == c.getDefaultClamped()
        assert mc.motion_type == types[c.getMotionType()]
        assert mc.joint == c.getJoint().getName()



@pytest.mark.parametrize("key", list(MODELS) + ["rich_v4", "legacy_v3"])
def test_kinematics_match_opensim(key, synthetic):
    """20 random poses within the ranges: markers to 1e-6 m, body origins to 1e-9 m, body rotations to 1e-9."""
    opensim, mine, m, state = _both(key, synthetic)
    rng = np.random.default_rng(zlib.crc32(key.encode()))
    dependent = set(mine.dependent_coordinates())
    cs, ms, bs = m.getCoordinateSet(), m.getMarkerSet(), m.getBodySet()
    worst = {"marker": 0.0, "origin": 0.0, "rotation": 0.0}
    for _ in range(20):
        q = {c.name: rng.uniform(*c.range) for c in mine.coordinates if not c.locked and c.name not in dependent}
        values = coordinate_values(mine, q)
        for c in mine.coordinates:  # dependent coordinates from the coupler, set by hand (no assemble)
            if not c.locked:
                cs.get(c.name).setValue(state, float(values[c.name]), False)
        m.realizePosition(state)
        markers = marker_positions(mine, q)
        poses = body_transforms(mine, q)
        for i in range(ms.getSize()):
            mk = ms.get(i)
            err = np.abs(_vec3(mk.getLocationInGround(state)) - markers[mk.getName()]).max()
            worst["marker"] = max(worst["marker"], err)
        for i in range(bs.getSize()):
            b = bs.get(i)
            R, p = poses[b.getName()]
            worst["origin"] = max(worst["origin"], np.abs(_vec3(b.getPositionInGround(state)) - p).max())
            Ro = b.getTransformInGround(state).R()
            Ro = np.array([[Ro.get(r, c) for c in range(3)] for r in range(3)])
            worst["rotation"] = max(worst["rotation"], np.abs(Ro - R).max())
    assert worst["marker"] < 1e-6 and worst["origin"] < 1e-9 and worst["rotation"] < 1e-9, worst


def _opensim_eval(opensim, g, xs: np.ndarray, order: int) -> np.ndarray:
    comps = opensim.StdVectorInt()
    for _ in range(order):
        comps.append(0)
    out = []
    for x in xs:
        v = opensim.Vector(1, float(x))
        out.append(g.calcValue(v) if order == 0 else g.calcDerivative(comps, v))
    return np.array(out)


def _function_pairs(opensim, m, mine: OsimModel):
    """(where, my function, OpenSim's function as OpenSim parsed it from the same file)."""
    js = m.getJointSet()
    for i in range(js.getSize()):
        cj = opensim.CustomJoint.safeDownCast(js.get(i))
        if cj is None:
            continue
        st = cj.getSpatialTransform()
        for k, ax in enumerate(mine.joint(cj.getName()).axes):
            yield f"{cj.getName()}.{ax.name}", ax.function, st.getTransformAxis(k).getFunction()
    cs = m.getConstraintSet()
    for i in range(cs.getSize()):
        cc = opensim.CoordinateCouplerConstraint.safeDownCast(cs.get(i))
        yield cc.getName(), next(c for c in mine.constraints if c.name == cc.getName()).function, cc.getFunction()


def _sample_points(f: OsimFunction, n: int = 200) -> np.ndarray:
    leaf = f.inner if f.kind == "multiplier" else f
    lo, hi = (leaf.x[0], leaf.x[-1]) if len(leaf.x) else (-2.0, 2.0)
    return np.concatenate([np.linspace(lo - 0.5, hi + 0.5, n - len(leaf.x)), leaf.x])  # inside, outside, knots


@pytest.mark.parametrize("key", list(MODELS) + ["rich_v4", "legacy_v3"])
def test_functions_match_opensim(key, synthetic):
    """Every CustomJoint transform-axis function and every coupler function, against the function OpenSim read from the
    same file: value, first and second derivative at 200 points (inside, at the knots, outside) to 1e-9."""
    opensim, mine, m, _ = _both(key, synthetic)
    seen: set[tuple] = set()
    for where, f, g in _function_pairs(opensim, m, mine):
        leaf = f.inner if f.kind == "multiplier" else f
        sig = (f.kind, leaf.kind, f.scale, tuple(leaf.x), tuple(leaf.y), tuple(leaf.coefficients))
        if sig in seen:
            continue
        seen.add(sig)
        xs = _sample_points(f)
        for order, ours in enumerate((f.value, f.d1, f.d2)):
            np.testing.assert_allclose(ours(xs), _opensim_eval(opensim, g, xs, order), rtol=0, atol=1e-9,
                                       err_msg=f"{key}: {where} ({f.kind}/{leaf.kind}) derivative {order}")


def test_function_kinds_covered_by_the_oracle(synthetic):
    """The oracle above sees every function kind (and NaturalCubicSpline, which OpenSim reads as SimmSpline)."""
    opensim = _opensim()
    assert opensim.OpenSimObject.newInstanceOfType("NaturalCubicSpline").getConcreteClassName() == "SimmSpline"
    kinds, tags = set(), set()
    for path in [DATA / rel for rel in MODELS.values() if (DATA / rel).exists()] + list(synthetic.values()):
        mine = read_osim(path)
        for f in [a.function for j in mine.joints if j.type == "CustomJoint" for a in j.axes] + [
                c.function for c in mine.constraints]:
            for g in (f, f.inner) if f.inner is not None else (f,):
                kinds.add(g.kind)
                tags.add(g.tag)
    assert kinds == {"spline", "multiplier", "linear", "polynomial", "piecewise_linear", "constant"}
    assert {"SimmSpline", "NaturalCubicSpline", "PiecewiseLinearFunction", "PolynomialFunction"} <= tags


def test_spline_against_opensim_simmspline():
    """opensim.SimmSpline through random knots (2 to 12 points) at 200 points: value, d1, d2 to 1e-9."""
    opensim = _opensim()
    rng = np.random.default_rng(7)
    for n in (2, 3, 4, 5, 12):
        x = np.cumsum(rng.uniform(0.1, 1.0, n)) - 2.0
        y = rng.normal(0, 1, n)
        f = OsimFunction("spline", x=x, y=y)
        g = opensim.SimmSpline()
        for xi, yi in zip(x, y):
            g.addPoint(float(xi), float(yi))
        xs = np.concatenate([np.linspace(x[0] - 1, x[-1] + 1, 200 - n), x])
        for order, mine in enumerate((f.value, f.d1, f.d2)):
            np.testing.assert_allclose(mine(xs), _opensim_eval(opensim, g, xs, order), rtol=0, atol=1e-9,
                                       err_msg=f"n={n} order={order}")
