"""OpenSim IK setup files (``--ik-setup``, kinefuse.io.ik_setup) and issue 4's result 5a: on ``gait2354_walk`` with the
scaled model, ``--calibration off`` and OpenSim's own IK setup, every coordinate kinefuse estimates is within 1 deg
RMS of OpenSim 4.6's IK, and the marker errors are no larger than OpenSim's.

Measured (2026-12-14): every coordinate within 0.50 deg (knee 0.50/0.44, ankle 0.46/0.40, hips <= 0.32, pelvis and
lumbar <= 0.21 deg, pelvis translations <= 0.27 mm); per-frame 3D marker RMS as OpenSim computes it, averaged
over the frames: 21.97 mm against OpenSim's 21.94 mm (``marker_error_RMS``): the same problem, the same answer.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from kinefuse.api import estimate, load_model
from kinefuse.io.ik_setup import apply_ik_setup, read_ik_setup
from kinefuse.io.sto import read_sto
from kinefuse.io.trc import read_trc
from kinefuse.model.kinematics import forward
from kinefuse.model.spec import SpecError

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
G = "gait2354_walk"


def shared(*parts: str) -> Path:
    path = DATA.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"shared data not available: {path}")
    return path


def test_the_shared_setups_read():
    s = read_ik_setup(shared(G, "subject01_Setup_IK.xml"))
    assert s.marker_weights["R_ASIS"] == 10 and s.marker_weights["R_Acromium"] == 0.5
    assert s.marker_weights["Top_Head"] == 0.1
    assert set(s.coordinate_tasks) == {"subtalar_angle_r", "mtp_angle_r", "subtalar_angle_l", "mtp_angle_l"}
    assert all(t.weight == 1000 and t.value_type == "default_value" for t in s.coordinate_tasks.values())
    assert s.model_file == "subject01_simbody.osim"
    r = read_ik_setup(shared("rajagopal_walk", "ik_setup_walk.xml"))
    assert r.marker_weights["R_Shoulder"] == 5 and r.marker_weights["R_Biceps"] == 0.0  # apply = false
    assert r.time_range == (0.0, 2.37)


def test_weights_become_noise_and_coordinate_tasks_pseudo_readings():
    model = load_model(shared(G, "subject01_simbody.osim"))
    setup = read_ik_setup(shared(G, "subject01_Setup_IK.xml"))
    m2, tasks, notes = apply_ik_setup(model, setup, scale=0.01)
    noise = {s.name: float(s.noise[0]) for s in m2.sensors if s.kind == "marker"}
    assert noise["R_ASIS"] == pytest.approx(0.01 / np.sqrt(10))
    assert noise["Top_Head"] == pytest.approx(0.01 / np.sqrt(0.1))
    assert "R_Knee_Lat" not in noise and any("R_Knee_Lat" in n for n in notes)  # no task: not used, as in OpenSim
    gon = {s.name: s for s in m2.sensors if s.kind == "goniometer"}
    assert set(gon) == {"subtalar_angle_r_task", "subtalar_angle_l_task"}  # mtp is locked in this model
    assert float(gon["subtalar_angle_r_task"].noise[0]) == pytest.approx(0.01 / np.sqrt(1000))
    assert tasks == {"subtalar_angle_r_task.angle": 0.0, "subtalar_angle_l_task.angle": 0.0}
    assert any("mtp_angle_r" in n for n in notes)


def _marker_rms_per_frame(res, trc_path, frames):
    """OpenSim's marker_error_RMS: per frame, sqrt(mean over the used markers of |model - measured|²)."""
    model = res.model
    rec, _ = read_trc(trc_path)
    body = model.body
    q = np.stack([res.value(c) for c in body.coord_names], 1)[frames]
    kin = forward(body, q)
    out = []
    for s in [s for s in model.sensors if s.kind == "marker"]:
        pred = s.predict(body, kin, np.broadcast_to(s.mean, (len(frames), len(s.mean))))
        meas = rec.select(s.name, ("x", "y", "z"))[frames]
        out.append(np.sum((pred - meas) ** 2, 1))
    return np.sqrt(np.mean(np.stack(out, 1), 1))


@pytest.fixture(scope="module")
def g2354():
    trc = shared(G, "subject01_walk1.trc")
    res = estimate(shared(G, "subject01_simbody.osim"), trc, calibration="off",
                   ik_setup=shared(G, "subject01_Setup_IK.xml"))
    return res, trc


def test_gait2354_calibration_off_matches_opensim_ik(g2354):
    res, trc = g2354
    ref = read_sto(shared(G, "subject01_walk1_ik_osim46.mot"))
    assert ref.in_degrees
    win = np.flatnonzero((res.time >= ref.time[0] - 1e-9) & (res.time <= ref.time[-1] + 1e-9))
    assert len(win) == len(ref.time)
    compared = 0
    for c in ref.columns:
        names = [n for n in res.names if n.endswith("." + c)]
        if not names:  # locked in the model (mtp): a constant, not estimated
            assert c.startswith("mtp_angle")
            continue
        trans = c.endswith(("_tx", "_ty", "_tz"))
        want = ref.column(c) if trans else np.radians(ref.column(c))
        err = res.value(names[0])[win] - want
        tol = 0.001 if trans else np.radians(1.0)
        assert np.sqrt(np.mean(err**2)) < tol, (c, np.degrees(np.sqrt(np.mean(err**2))))
        compared += 1
    assert compared == 21
    ours = _marker_rms_per_frame(res, trc, win)
    theirs = read_sto(shared(G, "subject01_walk1_ik_marker_errors.sto")).column("marker_error_RMS")
    assert np.mean(ours) <= 1.01 * np.mean(theirs), (np.mean(ours), np.mean(theirs))


def test_the_ik_mot_has_every_opensim_coordinate_in_degrees(g2354, tmp_path):
    res, _ = g2354
    written = res.write(tmp_path)
    mot = tmp_path / "subject01_walk1_ik.mot"
    assert mot in written
    assert not any(p.suffix == ".osim" for p in written)  # nothing calibrated: no model to write back
    sto = read_sto(mot)
    ref = read_sto(shared(G, "subject01_walk1_ik_osim46.mot"))
    assert sto.columns == ref.columns and sto.in_degrees  # OpenSim's names and order, all 23
    np.testing.assert_allclose(sto.column("knee_angle_r"), np.degrees(res.value("tibia_r.knee_angle_r")), atol=1e-7)
    np.testing.assert_allclose(sto.column("pelvis_ty"), res.value("pelvis.pelvis_ty"), atol=1e-8)  # metres
    np.testing.assert_allclose(sto.column("mtp_angle_r"), 0.0)  # locked: its default
    opensim = pytest.importorskip("opensim")
    table = opensim.TimeSeriesTable(str(mot))
    assert table.getNumRows() == len(res.time) and table.getNumColumns() == 23


def test_a_calibrated_osim_model_is_written_back(tmp_path):
    res = estimate(shared("arm26_smoke", "arm26.osim"), shared("arm26_smoke", "arm26_elbow_flex.trc"))
    written = res.write(tmp_path)
    assert tmp_path / "arm26_kinefuse.osim" in written and tmp_path / "arm26_elbow_flex_ik.mot" in written
    back = load_model(tmp_path / "arm26_kinefuse.osim")
    for s in back.sensors:  # its marker placements are the estimate's last frame
        est = [res.value(f"{s.name}.position.{c}")[-1] for c in "xyz"]
        np.testing.assert_allclose(s.mean[:3], est, atol=1e-12)


def test_cli_ik_setup_and_its_errors(tmp_path):
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    bad = tmp_path / "setup.xml"
    bad.write_text('<OpenSimDocument><InverseKinematicsTool><IKTaskSet><objects><IKCoordinateTask name="knee_angle_r">'
                   "<apply>true</apply><weight>1</weight><value_type>from_file</value_type></IKCoordinateTask>"
                   "</objects></IKTaskSet></InverseKinematicsTool></OpenSimDocument>")
    with pytest.raises(SpecError, match="value_type 'from_file' is not supported"):
        read_ik_setup(bad)
    (tmp_path / "junk.xml").write_text("<a><b></a>")
    with pytest.raises(SpecError, match="not an XML file"):
        read_ik_setup(tmp_path / "junk.xml")
    (tmp_path / "empty.xml").write_text("<OpenSimDocument/>")
    with pytest.raises(SpecError, match="no IKTaskSet"):
        read_ik_setup(tmp_path / "empty.xml")
    model, trc = shared(G, "subject01_simbody.osim"), shared(G, "subject01_walk1.trc")
    proc = subprocess.run([sys.executable, "-m", "kinefuse", "estimate", str(model), str(trc), "--calibration", "off",
                           "--ik-setup", str(bad), "--out", str(tmp_path / "est")], capture_output=True, text=True,
                          env=env, timeout=300)
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1 and "from_file" in proc.stderr
