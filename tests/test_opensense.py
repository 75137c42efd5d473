"""Issue 6, item 5: IMU orientations on an imported OpenSim model, against OpenSense (OpenSim 4.6's IMU IK) on the
shared walking trial (``opensense_imu/``), and the config routes it needs: ``[[sensors]]`` added to a model,
``[model] locked``, ``[priors] initial_std``, ``[recording] lab_axes`` on orientation files, and the placement of
orientation sensors from a calibration frame (:mod:`kinefuse.io.imu_placement`).

Measured (``python bench/accuracy_opensense.py --window``, the OpenSense window 10.5-17 s): every coordinate within
1.4 deg RMS of OpenSense, orientation residuals (RMS) within 0.7 deg of OpenSense's per IMU. The test runs the first
2 s of that window (a subset, for time) with ``docs/configs/opensense_walking.toml``.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

from kinefuse.api import estimate, load_model
from kinefuse.io.bind import read_recording
from kinefuse.io.imu_placement import placement
from kinefuse.io.osim import euler_xyz_matrix, read_osim
from kinefuse.io.osim_model import body_in_segment
from kinefuse.io.recording import Recording
from kinefuse.io.sto import read_sto
from kinefuse.model import rotations as rot
from kinefuse.model.kinematics import forward
from kinefuse.model.spec import SpecError, read_toml
from kinefuse.sensors.registry import with_prior_stds

from osim_xml import data

CONFIG = Path(__file__).resolve().parents[1] / "docs" / "configs" / "opensense_walking.toml"
LAB = ["x", "z", "-y"]
QUAT = ("qw", "qx", "qy", "qz")


def _sto(path: Path, labels, rows) -> Path:
    head = "DataRate=100.000000\nDataType=Quaternion\nversion=3\nOpenSimVersion=4.1\nendheader\n"
    lines = ["time\t" + "\t".join(labels)]
    for t, qs in rows:
        lines.append(f"{t}\t" + "\t".join(",".join(repr(float(v)) for v in q) for q in qs))
    path.write_text(head + "\n".join(lines) + "\n")
    return path


# ---------------------------------------------------------------------------------------------------------------
# the config routes (no shared data needed)
# ---------------------------------------------------------------------------------------------------------------


def test_lab_axes_turn_orientation_readings_into_the_model_frame(tmp_path):
    rng = np.random.default_rng(4)
    q = rng.normal(size=(3, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    path = _sto(tmp_path / "o.sto", ["a_imu"], [(0.01 * k, [q[k]]) for k in range(3)])
    plain = read_recording(path).select("a_imu", QUAT)
    turned = read_recording(path, LAB).select("a_imu", QUAT)
    np.testing.assert_allclose(plain, q, atol=1e-15)
    R_lab = rot.elementary(0, -np.pi / 2)  # OpenSense's sensor_to_opensim_rotations = -pi/2 0 0
    np.testing.assert_allclose(rot.matrix_from_quat(turned), R_lab @ rot.matrix_from_quat(q), atol=1e-12)


def _imu_config(tmp_path, sensor_text: str, extra: str = "") -> Path:
    cfg = tmp_path / "imu.toml"
    cfg.write_text(extra + "[estimation]\nmax_iterations = 5\n\n[[sensors]]\n" + sensor_text)
    return cfg


SPEC = {"model": {"name": "limb"},
        "segments": [{"name": "trunk", "parent": "world", "joint": "ball", "offset": [0.0, 0.0, 1.0]},
                     {"name": "arm", "parent": "trunk", "joint": "hinge", "offset": [0.3, 0.0, 0.0],
                      "offset_std": 0.0}]}


def _quat_recording(names, q, dt=0.02) -> Recording:
    return Recording(np.arange(len(q)) * dt, [f"{n}.{c}" for n in names for c in QUAT], q.reshape(len(q), -1), "imu.csv")


def test_config_sensors_are_added_to_a_model_and_estimated(tmp_path):
    cfg = _imu_config(tmp_path, 'name = "trunk_imu"\ntype = "orientation"\nsegment = "trunk"\n'
                                'rotation = [0.3, 0.0, 0.0]\nrotation_std = 0.0\nheading_std = 0.0\nnoise = 0.01\n'
                                '\n[[sensors]]\nname = "arm_imu"\ntype = "orientation"\nsegment = "arm"\n'
                                'rotation_std = 0.0\nheading_std = 0.0\nnoise = 0.01\n')
    model = load_model(SPEC)
    q0 = np.array([0.2, -0.1, 0.4, 0.5])
    kin = forward(model.body, np.broadcast_to(q0, (4, 4)))
    z = np.stack([rot.quat_from_matrix(kin.R[:, 0] @ rot.exp(np.array([0.3, 0.0, 0.0]))),
                  rot.quat_from_matrix(kin.R[:, 1])], 1)
    rec = _quat_recording(["trunk_imu", "arm_imu"], z)
    for m in (SPEC, model):  # a spec (loaded here) or a loaded Model
        res = estimate(m, rec, config=cfg)
        assert [s.name for s in res.model.sensors] == ["trunk_imu", "arm_imu"]
        assert res.model.sensor("trunk_imu").kind == "orientation"
        np.testing.assert_allclose([res.value(c)[-1] for c in model.body.coord_names], q0, atol=1e-3)
        names, err = res.orientation_errors(rec)
        assert names == ("trunk_imu", "arm_imu") and err.shape == (4, 2) and np.all(err < 1e-3)


@pytest.mark.parametrize("sensor_text, extra, message", [
    ('name = "x_imu"\ntype = "orientation"\nsegment = "nope"\n', "",
     "sensors[0] ('x_imu').segment: unknown segment 'nope'"),
    ('name = "x_imu"\ntype = "orientaton"\nsegment = "trunk"\n', "", "sensors[0] ('x_imu').type: unknown sensor type"),
    ('name = "x_imu"\ntype = "orientation"\nsegment = "trunk"\nrotation = [1, 2]\n', "",
     "sensors[0] ('x_imu').rotation"),
    ('name = "x_imu"\ntype = "orientation"\nsegment = "trunk"\n', '[model]\nlocked = ["trunk.rx"]\n\n',
     "model.locked: locks coordinates of an OpenSim .osim model"),
    ('name = "x_imu"\ntype = "orientation"\nsegment = "trunk"\n', '[model]\nfreeze = 1\n\n',
     "model: unknown key(s) freeze"),
])
def test_bad_config_sensors_and_model_tables_are_one_line_errors(tmp_path, sensor_text, extra, message):
    cfg = _imu_config(tmp_path, sensor_text, extra)
    rec = _quat_recording(["x_imu"], np.array([[1.0, 0, 0, 0]]))
    with pytest.raises(SpecError) as e:
        estimate(SPEC, rec, config=cfg)
    assert message in str(e.value), str(e.value)
    assert str(e.value).startswith(str(cfg)) and "\n" not in str(e.value)


def test_a_config_sensor_named_as_a_model_sensor_is_refused(tmp_path):
    spec = dict(SPEC, sensors=[{"name": "m1", "type": "marker", "segment": "arm", "position": [0.1, 0, 0],
                                      "noise": 0.01}])
    cfg = _imu_config(tmp_path, 'name = "m1"\ntype = "orientation"\nsegment = "trunk"\nnoise = 0.01\n')
    with pytest.raises(SpecError, match=rf"^{cfg}: sensors\[0\] \('m1'\): name: the model .* already has"):
        estimate(spec, _quat_recording(["m1"], np.array([[1.0, 0, 0, 0]])), config=cfg)


def test_initial_std_patterns_set_the_first_frame_prior_of_coordinates():
    model = load_model("arm7")
    names = model.body.coord_names
    new = with_prior_stds(model, initial_std={"*": 0.2, names[0]: 0.01}, where="c.toml: priors")
    assert new.body.initial_std[0] == 0.01 and np.all(new.body.initial_std[1:] == 0.2)
    np.testing.assert_array_equal(model.body.initial_std, load_model("arm7").body.initial_std)  # untouched
    for bad, msg in (({"zz*": 0.1}, "'zz*' matches no coordinate"), ({"*": -1}, "must be a number >= 0")):
        with pytest.raises(SpecError, match=r"^c\.toml: priors\.initial_std: ") as e:
            with_prior_stds(model, initial_std=bad, where="c.toml: priors")
        assert msg in str(e.value)


# ---------------------------------------------------------------------------------------------------------------
# the OpenSense trial (shared data)
# ---------------------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def model():
    """The OpenSense model with the docs config's IMUs and locks (sensors placed from the calibration frame)."""
    osim = data("opensense_imu/Rajagopal2015_opensense.osim")
    cfg = read_toml(CONFIG, "config file")
    return load_model(osim, sensors=cfg["sensors"], locked=cfg["model"]["locked"], where=str(CONFIG))


def test_orientation_sensors_keep_their_bodies_and_locked_coordinates_are_gone(model):
    body = model.body
    assert {s.segment for s in model.sensors} <= set(range(body.nsegments))
    assert {body.segment_names[s.segment] for s in model.sensors} == {
        "torso", "pelvis", "femur_r", "femur_l", "tibia_r", "tibia_l", "calcn_r", "calcn_l"}
    assert "patella_r" not in body.segment_names  # (its coupler follows the knee of another joint: dropped)
    coords = {c.split(".")[1] for c in body.coord_names}
    assert not coords & {"pelvis_tx", "pelvis_ty", "pelvis_tz", "lumbar_extension", "subtalar_angle_r"}
    assert {"knee_angle_r", "ankle_angle_l", "pelvis_tilt", "hip_rotation_r"} <= coords and len(coords) == 13


def test_placement_is_opensense_imuplacer_up_to_its_heading_formula(model):
    """Our sensor frames against the ``<body>_imu`` frames OpenSense's IMUPlacer wrote: one common turn about
    the vertical, 1.40 deg (OpenSense takes acos of the unprojected torso z axis' x component as the heading)."""
    calibrated = data("opensense_imu/Rajagopal2015_opensense_calibrated_osim46.osim")
    osim = read_osim(data("opensense_imu/Rajagopal2015_opensense.osim"))
    theirs = {f.get("name"): euler_xyz_matrix(np.array(f.findtext("orientation").split(), float))
              for f in ET.parse(calibrated).getroot().iter("PhysicalOffsetFrame") if f.get("name", "").endswith("_imu")}
    calib = read_recording(data("opensense_imu/placement_orientations.sto"), LAB)
    rotations, heading = placement(model, calib, "torso_imu", "z")
    assert np.degrees(heading) == pytest.approx(-116.21, abs=0.01)
    angles = []
    for name, r in rotations.items():
        R_MB, _ = body_in_segment(osim, name.removesuffix("_imu"))
        angles.append(np.degrees(np.linalg.norm(rot.log((R_MB @ theirs[name]).T @ rot.exp(r)))))
    assert len(angles) == 8
    np.testing.assert_allclose(angles, 1.404, atol=0.01)
    # the config's rotations are that placement
    for s in model.sensors:
        np.testing.assert_allclose(s.mean[:3], rotations[s.name], atol=1e-9)


def test_opensense_coordinates_reproduce_its_orientation_errors(model):
    """OpenSense's joint angles on our model, with our placement, give OpenSense's own orientation errors
    (within the 1.4 deg of the heading formula): the model import, the lab axes and the sensor model agree."""
    ref = read_sto(data("opensense_imu/walking_IK_osim46.mot"))
    theirs = read_sto(data("opensense_imu/walking_IK_osim46.mot_orientationErrors.sto"))
    rec = read_recording(data("opensense_imu/walking_orientations.sto"), LAB)
    rows = [int(np.argmin(abs(rec.time - t))) for t in ref.time]
    assert np.allclose(rec.time[rows], ref.time, atol=1e-6)
    body = model.body
    kin = forward(body, np.radians(np.stack([ref.column(c.split(".")[1]) for c in body.coord_names], 1)))
    for s in model.sensors:
        pred = s.predict(body, kin, np.broadcast_to(s.mean, (len(rows), len(s.mean))))
        z = rec.select(s.name, QUAT)[rows]
        ours = np.linalg.norm(rot.rotvec_from_quat(rot.quat_mul(rot.quat_conj(pred), z)), axis=1)
        assert np.max(np.abs(np.degrees(ours - theirs.column(s.name)))) < 1.45, s.name


@pytest.fixture(scope="module")
def run(model):
    rec = read_recording(data("opensense_imu/walking_orientations.sto"), LAB)
    keep = (rec.time >= 10.5 - 1e-9) & (rec.time <= 12.5 + 1e-9)  # the first 2 s of OpenSense's window
    rec = Recording(rec.time[keep], rec.columns, rec.values[keep], rec.source)
    res = estimate(data("opensense_imu/Rajagopal2015_opensense.osim"), rec, config=CONFIG)
    return res, rec


def test_coordinates_agree_with_opensense(run):
    res, _ = run
    ref = read_sto(data("opensense_imu/walking_IK_osim46.mot"))
    win = np.flatnonzero(res.time >= ref.time[0] - 1e-6)
    assert len(win) == 200
    compared = 0
    for col in ref.columns:
        names = [n for n in res.names if n.endswith("." + col) and n.count(".") == 1]
        if not names:
            continue
        d = np.degrees(res.value(names[0])[win]) - np.interp(res.time[win], ref.time, ref.column(col))
        rms = np.sqrt(np.mean(d**2))
        # measured 0.06-1.65 deg on these 2 s (knee_angle_r 1.65; pelvis_rotation 1.41: the common heading, see
        # the placement test)
        assert rms < 2.5, (col, rms)
        std = np.degrees(res.std(names[0])[win])
        assert np.all(np.isfinite(std)) and 0.5 < np.mean(std) < 10, (col, np.mean(std))  # an error bar
        compared += 1
    assert compared == 13


def test_orientation_residuals_match_opensenses(run):
    res, rec = run
    names, err = res.orientation_errors(rec)
    assert len(names) == 8
    theirs = read_sto(data("opensense_imu/walking_IK_osim46.mot_orientationErrors.sto"))
    inside = theirs.time <= 12.5 + 1e-6
    win = res.time >= theirs.time[0] - 1e-6
    for i, n in enumerate(names):
        ours = np.sqrt(np.mean(np.degrees(err[win, i]) ** 2))
        ref = np.sqrt(np.mean(np.degrees(theirs.column(n)[inside]) ** 2))
        assert ours < 10.0 and abs(ours - ref) < 1.0, (n, ours, ref)  # measured: within 0.37 deg (3.7-7.4 deg)


def test_the_mot_has_opensenses_locked_and_coupled_columns(run, tmp_path):
    """The ``.mot`` as OpenSim writes it: the locked pelvis translations at their default, the coupled
    ``knee_angle_*_beta`` as its coupler gives it (OpenSim leaves coupled coordinates unconverted)."""
    res, _ = run
    ours = read_sto(res.write_mot(tmp_path / "walking_ik.mot"))
    ref = read_sto(data("opensense_imu/walking_IK_osim46.mot"))
    assert set(ref.columns) <= set(ours.columns)
    rows = ref.time <= 12.5 + 1e-6
    for col in ("pelvis_tx", "pelvis_ty", "pelvis_tz", "lumbar_extension", "subtalar_angle_r"):
        v = np.interp(ref.time[rows], ours.time, ours.column(col))
        assert np.max(np.abs(v - ref.column(col)[rows])) < 1e-9, col
    for col in ("knee_angle_r_beta", "knee_angle_l_beta"):  # radians, following the knee (within 2 deg RMS)
        v = np.interp(ref.time[rows], ours.time, ours.column(col))
        assert np.sqrt(np.mean((v - ref.column(col)[rows]) ** 2)) < 0.03, col
        assert np.max(np.abs(ref.column(col))) < 1.5  # (OpenSense's are radians too: the knee reaches 70 deg)
