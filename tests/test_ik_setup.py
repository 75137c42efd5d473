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

from osim_xml import trc_subset

from kinefuse.analysis.markers import marker_error_rms
from kinefuse.api import estimate, load_model
from kinefuse.io.ik_setup import apply_ik_setup, read_ik_setup
from kinefuse.io.sto import read_sto
from kinefuse.io.trc import read_trc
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
    used = [s.name for s in res.model.sensors if s.kind == "marker"]  # (the IK setup's, with a task)
    names, errors = res.marker_errors(trc_path, used)
    assert len(names) == len(used)
    return marker_error_rms(errors[frames])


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


def test_with_an_ik_setup_there_is_no_outlier_gate_unless_the_config_sets_one(tmp_path):
    """OpenSim's problem has no outlier gate; with 1 cm/sqrt(w) noise, misplaced markers would look like
    outliers (rajagopal_walk loses whole legs that way). An explicit outlier_probability still applies."""
    trc = trc_subset(shared(G, "subject01_walk1.trc"), tmp_path / "walk40.trc", 40)
    model, setup = shared(G, "subject01_simbody.osim"), shared(G, "subject01_Setup_IK.xml")
    plain = estimate(model, trc, calibration="off", ik_setup=setup)
    assert plain.summary["rejected"] == {}
    cfg = tmp_path / "gate.toml"
    cfg.write_text("[estimation]\noutlier_probability = 0.3\n")  # a gate that must reject something
    gated = estimate(model, trc, calibration="off", ik_setup=setup, config=cfg)
    assert sum(gated.summary["rejected"].values()) > 0


def test_the_static_trial_uses_the_markers_the_ik_setup_leaves_out(tmp_path):
    """A marker without an IK task is not used in the movement trial, as in OpenSim, but the static trial (the
    calibration) uses it; without a static trial it is not in the model at all."""
    walk = trc_subset(shared(G, "subject01_walk1.trc"), tmp_path / "walk30.trc", 30)
    static = trc_subset(shared(G, "subject01_static.trc"), tmp_path / "static30.trc", 30)
    text = shared(G, "subject01_Setup_IK.xml").read_text()
    start = text.index('<IKMarkerTask name="R.ASIS">')
    end = text.index("</IKMarkerTask>", start)
    task = text[start:end]
    setup = tmp_path / "setup.xml"
    setup.write_text(text[:start] + task.replace("<apply>true</apply>", "<apply>false</apply>") + text[end:])
    assert read_ik_setup(setup).marker_weights.get("R_ASIS", 0.0) == 0.0
    model = shared(G, "subject01_simbody.osim")
    alone = estimate(model, walk, ik_setup=setup)
    assert "R_ASIS" not in [s.name for s in alone.model.sensors]
    res = estimate(model, walk, ik_setup=setup, static=static)
    assert "R_ASIS" in [s.name for s in res.model.sensors]
    assert any("(but in the static trial)" in n and "R_ASIS" in n for n in res.notes)
    assert res.output.residual_count["R_ASIS"] == 0  # no reading of it entered the movement trial
    # the walk has R_ASIS readings, and the fit did not use them: moving them by a metre changes nothing
    assert "R_ASIS.x" in read_trc(walk)[0].columns
    lines = walk.read_text().splitlines()
    col = 2 + 3 * lines[3].split("\t")[2:].index("R.ASIS")  # x column of R.ASIS in the data rows
    rows = [r.split("\t") for r in lines[5:]]
    for r in rows:
        r[col] = repr(float(r[col]) + 1000.0)  # mm
    moved = tmp_path / "walk30_moved.trc"
    moved.write_text("\n".join(lines[:5] + ["\t".join(r) for r in rows]) + "\n")
    again = estimate(model, moved, ik_setup=setup, static=static)
    np.testing.assert_array_equal(again.output.mean, res.output.mean)
