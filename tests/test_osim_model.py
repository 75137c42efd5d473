"""OpenSim models as kinefuse models (kinefuse.io.osim_model).

The oracle: at 20 random coordinate values inside their ranges (locked coordinates at their default, dependent
ones from their couplers) kinefuse's marker predictions (``forward`` then each marker sensor's ``predict``)
equal OpenSim 4.6's ``Marker.getLocationInGround`` to 1e-6 m, and the kept bodies' origins and orientations
(``body_in_segment`` on each segment) equal ``getTransformInGround`` to 1e-9, on the shared gait2354 (generic,
scaled), gait10dof (generic, scaled), Rajagopal and arm26 models and on a synthetic model with what they lack
(Free / Ball / Universal / Gimbal joints, a locked coordinate between two driven rotations, a nonzero constant
translation, a coupler inside one joint with a scale factor, a joint with every coordinate locked, offset frames
on both sides, markers on a joint frame, on ground and with a dot in their name). Measured: at most 7.1e-15 m
(Rajagopal) on the shared models.

Also: the structure (coordinate names kept, marker counts, priors, ranges, defaults, locked and coupled coordinates
gone, dropped bodies listed), ``load_model`` on a ``.osim`` path, the errors (a coupler across joints, the reader's
errors passing through), and arm26's elbow flexion estimated from its TRC against OpenSim's IK. Real data are read
from ``shared/data`` (skipped when absent); OpenSim only in the oracle test (skipped without its bindings).
"""

from __future__ import annotations

import re
import zlib
from pathlib import Path

import numpy as np
import pytest

import kinefuse
from kinefuse.io.markers import label_to_name
from kinefuse.io.osim import coordinate_values, read_osim
from kinefuse.io.osim_model import (
    body_in_segment,
    kept_bodies,
    model_from_osim,
    osim_spec,
)
from kinefuse.io.sto import read_sto
from kinefuse.model.kinematics import forward
from kinefuse.model.spec import SpecError, load_spec
from kinefuse.api import load_model
from osim_xml import data as _data
from osim_xml import MODELS as ALL_MODELS
from osim_xml import coord as _coord, joint as _joint, vec as _vec, vec3 as _vec3

# Rajagopal's OpenSense model has no markers, so every body is kept and its patella coupler crosses joints
MODELS = {k: v for k, v in ALL_MODELS.items() if k != "rajagopal_opensense"}
ARM26 = "arm26_smoke"


# ----------------------------------------------------------------------------------------------------------
# a synthetic model (OpenSim 4 layout) with what the shared models lack
# ----------------------------------------------------------------------------------------------------------


def _body(name: str) -> str:
    return (f'<Body name="{name}"><mass>1</mass><mass_center>0 0 0</mass_center>'
            "<inertia>0.1 0.1 0.1 0 0 0</inertia></Body>")


def _spatial_transform(axes) -> str:
    out = []
    for name, coords, axis, fn in axes:
        fn = re.sub(r"^<(\w+)", r'<\1 name="function"', fn, count=1)
        out.append(f'<TransformAxis name="{name}"><coordinates>{coords}</coordinates><axis>{_vec(axis)}</axis>{fn}'
                   "</TransformAxis>")
    return "<SpatialTransform>" + "".join(out) + "</SpatialTransform>"


LIN = "<LinearFunction><coefficients>1 0</coefficients></LinearFunction>"


def _const(v: float) -> str:
    return f"<Constant><value>{v}</value></Constant>"


def synthetic_model(cross_coupler: bool = False) -> str:
    """b1 Free (ground), b2 Ball, b3 Custom (ka; kb = 1.3 spline(ka) coupled; lk locked between the driven
    rotations; a constant translation), b4 Universal, b5 Pin, b6 Custom with every coordinate locked, b7 Weld,
    b8 Pin without markers (dropped), b9 Gimbal. ``cross_coupler``: kb's coupler follows b5's pin instead."""
    rng = np.random.default_rng(11)

    def r(s: float = 1.0):
        return rng.uniform(-1, 1, 3) * s

    st3 = [
        ("rotation1", "ka", [0.3, 0.2, 1.0], LIN),
        ("rotation2", "lk", [1.0, 0.4, -0.2], LIN),
        ("rotation3", "kb", [0.1, 1.0, 0.3],
         "<PolynomialFunction><coefficients>0.3 -0.2 0.9 0.05</coefficients></PolynomialFunction>"),
        ("translation1", "", [1.0, 0.0, 0.1], _const(0.02)),
        ("translation2", "kb", [0.0, 1.0, 0.2],
         ("<MultiplierFunction><function><SimmSpline><x>-2 -0.5 0.7 2</x><y>-0.04 -0.041 -0.039 -0.042</y>"
          "</SimmSpline></function><scale>1.1</scale></MultiplierFunction>")),
        ("translation3", "ka", [0.1, 0.0, 1.0],
         "<PiecewiseLinearFunction><x>-2 -0.3 0.4 2</x><y>0.0 0.02 -0.01 0.03</y></PiecewiseLinearFunction>"),
    ]
    st6 = [
        ("rotation1", "c6", [0.0, 0.0, 1.0], LIN),
        ("rotation2", "", [1.0, 0.0, 0.0], _const(0.2)),
        ("rotation3", "", [0.0, 1.0, 0.0], _const(0.0)),
        ("translation1", "", [1.0, 0.0, 0.0], _const(0.05)),
        ("translation2", "c6", [0.0, 1.0, 0.0], "<LinearFunction><coefficients>0.1 0.01</coefficients></LinearFunction>"),
        ("translation3", "", [0.0, 0.0, 1.0], _const(0.0)),
    ]

    def joint(tag, name, parent, child, coords, extra=""):
        return _joint(tag, name, parent, child, coords, r, extra)

    joints = [
        joint("FreeJoint", "j1", "ground", "b1", [_coord(n, 0.1, (-1, 1)) for n in ("rx", "ry", "rz")]
              + [_coord(n, 0.2, (-1, 1)) for n in ("tx", "ty", "tz")]),
        joint("BallJoint", "j2", "b1", "b2", [_coord(n) for n in ("b_x", "b_y", "b_z")]),
        joint("CustomJoint", "j3", "b2", "b3", [_coord("ka", 0.1, (-1.9, 1.9)), _coord("kb", 0.0, (-3, 3)),
                                                _coord("lk", 0.25, (-1, 1), locked=True)], _spatial_transform(st3)),
        joint("UniversalJoint", "j4", "b3", "b4", [_coord(n) for n in ("u_x", "u_y")]),
        joint("PinJoint", "j5", "b4", "b5", [_coord("pin", 0.3, (-2, 2))]),
        joint("CustomJoint", "j6", "b5", "b6", [_coord("c6", 0.3, (-1, 1), locked=True)], _spatial_transform(st6)),
        joint("WeldJoint", "j7", "b6", "b7", []),
        joint("PinJoint", "j8", "b7", "b8", [_coord("hidden")]),
        joint("GimbalJoint", "j9", "b2", "b9", [_coord(n) for n in ("g_x", "g_y", "g_z")]),
    ]

    def marker(name, frame):
        return (f'<Marker name="{name}"><socket_parent_frame>{frame}</socket_parent_frame>'
                f"<location>{_vec(r(0.2))}</location><fixed>false</fixed></Marker>")

    markers = "".join(marker(f"m{i}", f"/bodyset/b{i}") for i in (1, 2, 3, 4, 5, 6, 7))
    markers += marker("R.ASIS", "/bodyset/b9") + marker("m_joint_frame", "/jointset/j5/j5_p")
    markers += marker("m_ground", "/ground")
    coupler = ('<CoordinateCouplerConstraint name="cc"><isEnforced>true</isEnforced><coupled_coordinates_function>'
               "<SimmSpline><x>-1.5 -0.5 0 0.6 1.5</x><y>-1 -0.2 0.1 0.5 0.8</y></SimmSpline>"
               "</coupled_coordinates_function>"
               f"<independent_coordinate_names>{'pin' if cross_coupler else 'ka'}</independent_coordinate_names>"
               "<dependent_coordinate_name>kb</dependent_coordinate_name><scale_factor>1.3</scale_factor>"
               "</CoordinateCouplerConstraint>")
    bodies = "".join(_body(f"b{i}") for i in range(1, 10))
    model = (f'<Model name="synthetic"><Ground name="ground"/><gravity>0 -9.80665 0</gravity>'
             f'<BodySet name="bodyset"><objects>{bodies}</objects></BodySet>'
             f'<JointSet name="jointset"><objects>{"".join(joints)}</objects></JointSet>'
             f'<ConstraintSet name="constraintset"><objects>{coupler}</objects></ConstraintSet>'
             f'<MarkerSet name="markerset"><objects>{markers}</objects></MarkerSet></Model>')
    return f'<?xml version="1.0" encoding="UTF-8" ?>\n<OpenSimDocument Version="40000">{model}</OpenSimDocument>\n'


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("osim_model") / "synthetic.osim"
    path.write_text(synthetic_model())
    return path


def _path(key: str, synthetic: Path) -> Path:
    return synthetic if key == "synthetic" else _data(MODELS[key])


KEYS = list(MODELS) + ["synthetic"]


# ----------------------------------------------------------------------------------------------------------
# the oracle (OpenSim)
# ----------------------------------------------------------------------------------------------------------


def kinefuse_coordinates(model, values: dict[str, np.ndarray]) -> np.ndarray:
    """kinefuse's coordinate vector from OpenSim coordinate values, by name (``<segment>.<opensim name>``)."""
    return np.array([float(values[n.split(".", 1)[1]]) for n in model.body.coord_names])


@pytest.mark.parametrize("key", KEYS)
def test_markers_and_bodies_match_opensim(key, synthetic):
    """20 random poses within the ranges: markers to 1e-6 m; kept bodies' origins and rotations to 1e-9."""
    opensim = pytest.importorskip("opensim", reason="OpenSim Python bindings not installed (oracle test)")
    opensim.Logger.setLevelString("error")
    path = _path(key, synthetic)
    osim = read_osim(path)
    model = model_from_osim(osim)
    body = model.body
    m = opensim.Model(str(path))
    state = m.initSystem()
    cs, ms, bs = m.getCoordinateSet(), m.getMarkerSet(), m.getBodySet()
    dependent = set(osim.dependent_coordinates())
    rng = np.random.default_rng(zlib.crc32(key.encode()))
    kept = set(kept_bodies(osim))
    compared = [mk for mk in osim.markers if mk.body in kept]
    assert len(compared) == len(model.sensors)
    worst = {"marker": 0.0, "origin": 0.0, "rotation": 0.0}
    for _ in range(20):
        q = {c.name: rng.uniform(*c.range) for c in osim.coordinates if not c.locked and c.name not in dependent}
        values = coordinate_values(osim, q)  # locked at their default, dependent ones from their couplers
        for c in osim.coordinates:
            if not c.locked:
                cs.get(c.name).setValue(state, float(values[c.name]), False)
        m.realizePosition(state)
        kin = forward(body, kinefuse_coordinates(model, values))
        for mk in compared:
            sensor = model.sensor(label_to_name(mk.name))
            err = np.abs(sensor.predict(body, kin, sensor.mean) - _vec3(ms.get(mk.name).getLocationInGround(state)))
            worst["marker"] = max(worst["marker"], err.max())
        for k, seg in enumerate(body.segments):
            R_mb, p_mb = body_in_segment(osim, seg.name)
            b = bs.get(seg.name)
            origin = kin.p[k] + kin.R[k] @ p_mb
            worst["origin"] = max(worst["origin"], np.abs(origin - _vec3(b.getPositionInGround(state))).max())
            Ro = b.getTransformInGround(state).R()
            Ro = np.array([[Ro.get(i, j) for j in range(3)] for i in range(3)])
            worst["rotation"] = max(worst["rotation"], np.abs(kin.R[k] @ R_mb - Ro).max())
    assert worst["marker"] < 1e-6 and worst["origin"] < 1e-9 and worst["rotation"] < 1e-9, worst


# ----------------------------------------------------------------------------------------------------------
# structure
# ----------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("key", KEYS)
def test_structure_priors_ranges_and_defaults(key, synthetic):
    osim = read_osim(_path(key, synthetic))
    model = model_from_osim(osim)
    body = model.body
    kept = kept_bodies(osim)
    dependent = set(osim.dependent_coordinates())
    assert body.segment_names == tuple(j.child for j in osim.joints if j.child in kept)
    free = [(j.child, osim.coordinate(c)) for j in osim.joints if j.child in kept for c in j.coordinates
            if not osim.coordinate(c).locked and c not in dependent]
    assert body.coord_names == tuple(f"{b}.{c.name}" for b, c in free)  # OpenSim's names, locked / coupled gone
    np.testing.assert_array_equal(body.initial, [c.default_value for _, c in free])
    np.testing.assert_array_equal(body.initial_std, [0.1 if c.motion_type == "translational" else 0.5 for _, c in free])
    for seg in body.segments:
        sl = body.coord_slice(body.segment_index(seg.name))
        if seg.joint.ncoords:
            np.testing.assert_array_equal(seg.range, [c.range for _, c in free[sl]])
        parent = next(j.parent for j in osim.joints if j.child == seg.name)
        assert np.all(seg.offset_std == (0.0 if parent == "ground" else 0.02)), seg.name
        assert (seg.parent < 0) == (parent == "ground")
    markers = [mk for mk in osim.markers if mk.body in kept]
    assert [s.name for s in model.sensors] == [label_to_name(mk.name) for mk in markers]
    for s in model.sensors:
        assert s.kind == "marker" and np.all(s.std == 0.02) and np.all(s.noise == 0.01)
    np.testing.assert_array_equal(body.gravity, osim.gravity)
    dropped = [b for b in osim.bodies[1:] if b not in kept]
    for b in dropped:
        assert b in model.raw["model"]["description"]
    if osim.markers:
        assert all(any(mk.body == b for mk in osim.markers) or b in {j.parent for j in osim.joints} for b in kept)
    else:
        assert kept == osim.bodies[1:]  # no markers: every body kept


def test_synthetic_mapping_details(synthetic):
    """Locked and coupled coordinates gone; the coupled one's drives follow ka through composites; the constant
    turn of the locked coordinate sits between the driven rotations; a joint with every coordinate locked and a
    weld are fixed joints; the body without markers (b8) and the marker on ground are dropped; ``R.ASIS``."""
    model = model_from_osim(read_osim(synthetic))
    body = model.body
    assert "b3.kb" not in body.coord_names and "b3.lk" not in body.coord_names and "b6.c6" not in body.coord_names
    assert "b8" not in body.segment_names
    j3 = body.segments[body.segment_index("b3")].joint
    assert j3.type == "custom" and j3.coords == ("ka",)
    assert [(d.kind, d.coord, d.function.kind) for d in j3.drives] == [
        ("rotation", 0, "linear"), ("rotation", -1, "constant"), ("rotation", 0, "composite"),
        ("translation", -1, "constant"), ("translation", 0, "composite"), ("translation", 0, "piecewise_linear")]
    assert j3.drives[1].function.value == 0.25 and j3.drives[3].function.value == 0.02
    assert [body.segments[body.segment_index(b)].joint.type for b in ("b6", "b7")] == ["fixed", "fixed"]
    assert {"R_ASIS", "m_joint_frame"} <= {s.name for s in model.sensors} and "m_ground" not in model.columns
    desc = model.raw["model"]["description"]
    for part in ("b8", "m_ground", "lk", "c6", "kb (coupler cc)"):
        assert part in desc, part


def test_priors_can_be_chosen(synthetic):
    model = model_from_osim(read_osim(synthetic), marker_std=0.005, offset_std=0.03, marker_noise=0.002,
                            initial_std=(0.2, 0.05))
    assert all(np.all(s.std == 0.005) and np.all(s.noise == 0.002) for s in model.sensors)
    assert np.all(model.body.offset_stds[1:] == 0.03) and np.all(model.body.offset_stds[0] == 0.0)
    trans = np.array([n.split(".")[1] in ("tx", "ty", "tz") for n in model.body.coord_names])
    np.testing.assert_array_equal(model.body.initial_std, np.where(trans, 0.05, 0.2))
    assert np.all(model_from_osim(read_osim(synthetic), initial_std=0.3).body.initial_std == 0.3)


def test_locked_coordinates_of_a_shared_model_are_held(tmp_path):
    """arm26 with its elbow locked at 1 rad: no elbow coordinate; the forearm marker where the lock puts it."""
    src = _data(f"{ARM26}/arm26.osim")
    text = src.read_text()
    start = text.index('<Coordinate name="r_elbow_flex">')
    end = text.index("</Coordinate>", start)
    block = re.sub(r"<default_value>[^<]*</default_value>", "<default_value>1</default_value>", text[start:end])
    block = re.sub(r"<locked>[^<]*</locked>", "<locked>true</locked>", block)
    path = tmp_path / "arm26_locked.osim"
    path.write_text(text[:start] + block + text[end:])
    osim = read_osim(path)
    assert osim.coordinate("r_elbow_flex").locked
    model = model_from_osim(osim)
    assert model.body.coord_names == ("r_humerus.r_shoulder_elev",)
    from kinefuse.io.osim import marker_positions

    kin = forward(model.body, np.array([0.4]))
    s = model.sensor("r_radius_styloid")
    np.testing.assert_allclose(s.predict(model.body, kin, s.mean),
                               marker_positions(osim, {"r_shoulder_elev": 0.4})["r_radius_styloid"], atol=1e-14)


@pytest.mark.parametrize("key", ["synthetic", "rajagopal_walk"])
def test_sensor_jacobians_of_converted_models_match_finite_differences(key, synthetic):
    """Composite (coupled) and constant drives through the whole pipeline: every marker's analytic Jacobian,
    rates and accelerations included, equals finite differences (with gyros added on two segments)."""
    from kinefuse.sensors import FrameState, check_derivatives

    spec = osim_spec(read_osim(_path(key, synthetic)))
    segs = [spec["segments"][2]["name"], spec["segments"][-1]["name"]]
    spec["sensors"] += [{"name": f"gyro_{s}", "type": "gyro", "segment": s, "rotation": [0.1, 0.2, -0.1],
                         "rotation_std": 0.05, "noise": 0.01} for s in segs]
    model = load_model(spec)
    body = model.body
    rng = np.random.default_rng(4)
    lo, hi = (np.concatenate([s.range[:, i] for s in body.segments if s.range is not None]) for i in (0, 1))
    q = rng.uniform(np.maximum(lo, -1.0), np.minimum(hi, 1.0))
    state = FrameState(q=q, qd=rng.normal(size=body.ncoords), qdd=rng.normal(size=body.ncoords),
                       offsets=np.array(body.offsets))
    for sensor in model.sensors:
        check_derivatives(sensor, body, state, sensor.mean)


def test_load_model_and_load_spec_read_osim_files():
    path = _data(MODELS["gait2354_subject01"])
    a, b = load_model(path), model_from_osim(read_osim(path))
    assert a.body.coord_names == b.body.coord_names and [s.name for s in a.sensors] == [s.name for s in b.sensors]
    np.testing.assert_array_equal(a.body.offsets, b.body.offsets)
    assert load_model(str(path)).source == str(path)
    with pytest.raises(SpecError, match="load it with kinefuse.load_model"):  # the model layer reads no .osim
        load_spec(path)
    assert osim_spec(read_osim(path))["model"]["gravity"] == [0.0, -9.80665, 0.0]


# ----------------------------------------------------------------------------------------------------------
# errors
# ----------------------------------------------------------------------------------------------------------


def _one_line(excinfo, *parts: str) -> None:
    msg = str(excinfo.value)
    assert "\n" not in msg, msg
    for p in parts:
        assert p in msg, msg


def test_a_coupler_across_joints_is_refused_in_one_line(tmp_path):
    path = tmp_path / "cross.osim"
    path.write_text(synthetic_model(cross_coupler=True))
    with pytest.raises(SpecError) as e:
        model_from_osim(read_osim(path))
    _one_line(e, str(path), "coupler 'cc'", "'kb'", "'j3'", "'pin'", "'j5'")
    with pytest.raises(SpecError):
        load_model(path)


def test_a_coupler_across_joints_on_a_shared_model(tmp_path):
    """Rajagopal's patella follows the knee angle through a coupler: fine while the patella (no markers) is
    dropped; a marker on the patella makes the mapping refuse it, naming the coupler and both joints."""
    src = _data(MODELS["rajagopal_walk"])
    assert "patella_r" not in kept_bodies(read_osim(src))
    text = src.read_text()
    at = text.index("<Marker ")
    extra = ('<Marker name="PAT"><socket_parent_frame>/bodyset/patella_r</socket_parent_frame>'
             "<location>0 0 0</location><fixed>false</fixed></Marker>")
    path = tmp_path / "rajagopal_patella_marker.osim"
    path.write_text(text[:at] + extra + text[at:])
    with pytest.raises(SpecError) as e:
        load_model(path)
    _one_line(e, str(path), "coupler 'patellofemoral_knee_angle_r_con'", "'patellofemoral_r'", "'walker_knee_r'")


def test_the_readers_errors_pass_through(tmp_path):
    src = _data(f"{ARM26}/arm26.osim")
    path = tmp_path / "arm26_bad.osim"
    path.write_text(src.read_text().replace("<CustomJoint ", "<EllipsoidJoint ", 1).replace(
        "</CustomJoint>", "</EllipsoidJoint>", 1))
    with pytest.raises(SpecError) as e:
        load_model(path)
    _one_line(e, str(path), "unsupported joint type EllipsoidJoint")
    with pytest.raises(SpecError) as e:
        load_model(tmp_path / "missing.osim")
    _one_line(e, "no such file")


# ----------------------------------------------------------------------------------------------------------
# end to end
# ----------------------------------------------------------------------------------------------------------


def test_arm26_elbow_flexion_matches_opensim_ik():
    """arm26's TRC (mm; OpenSim's lab frame is the model's) estimated with calibration off (the IK problem): the
    elbow flexion within 2 deg RMS of OpenSim's IK (measured: 0.12 deg RMS, 0.40 deg max; shoulder 0.04 deg)."""
    osim = read_osim(_data(f"{ARM26}/arm26.osim"))
    trc = _data(f"{ARM26}/arm26_elbow_flex.trc")
    ref = read_sto(_data(f"{ARM26}/arm26_InverseKinematics.mot"))
    assert ref.in_degrees and set(ref.columns) == {"r_shoulder_elev", "r_elbow_flex"}
    res = kinefuse.estimate(model_from_osim(osim), trc, calibration="off")
    assert len(res.time) == len(ref.time) == 121
    for name, coord, tol in (("r_ulna_radius_hand.r_elbow_flex", "r_elbow_flex", 2.0),
                             ("r_humerus.r_shoulder_elev", "r_shoulder_elev", 2.0)):
        err = np.degrees(res.value(name)) - np.interp(res.time, ref.time, ref.column(coord))
        assert np.sqrt(np.mean(err ** 2)) < tol, (name, np.sqrt(np.mean(err ** 2)))
    assert np.ptp(ref.column("r_elbow_flex")) > 80.0  # the trial does flex the elbow (0 to 90 deg)
