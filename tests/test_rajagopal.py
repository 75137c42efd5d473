"""Issue 4, result 5c (calibration off): ``rajagopal_walk`` with its scaled model (33 coordinates, coupled knee),
``--calibration off`` and the IK task set OpenSim 4.6's reference run used (``ik_tasks_walk.xml``: 24 markers
in use, as its ``marker_error_RMS`` shows), against that run (``markers_walk_ik_osim46.mot``).

Measured (2026-12-14, ``python bench/accuracy_opensim.py rajagopal --calibration off --no-static
jerk_std=1000``): pelvis, hips, knees, ankles and lumbar within 0.41 deg RMS of OpenSim; arms within 0.8 deg
except arm_rot_l 1.05 and elbow_flex_l 1.32; mtp 1.36/1.44 (one toe marker); pro_sup 8/18 deg, which no marker
of this set determines (kinefuse's std there: 35-37 deg; OpenSim's value is its optimiser's choice). Marker
RMS 12.30 mm against OpenSim's 12.35. With the default jerk_std (100, tuned on simulated movement) the legs
are within 1.4 deg; walking at 100 Hz with millimetre weights wants less smoothing.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from kinefuse.analysis.markers import marker_error_rms
from kinefuse.api import estimate
from kinefuse.io.ik_setup import read_ik_setup
from kinefuse.io.markers import label_to_name
from kinefuse.io.sto import read_sto

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "rajagopal_walk"
UNOBSERVED = ("pro_sup_r", "pro_sup_l")
LOOSER = {"arm_rot_l": 1.5, "elbow_flex_l": 1.5, "mtp_angle_r": 1.6, "mtp_angle_l": 1.6}


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    if not DATA.is_dir():
        pytest.skip(f"shared data not available: {DATA}")
    cfg = tmp_path_factory.mktemp("raj") / "config.toml"
    cfg.write_text("[estimation]\njerk_std = 1000.0\n")
    res = estimate(DATA / "subject_walk_scaled.osim", DATA / "markers_walk.trc", calibration="off",
                   ik_setup=DATA / "ik_tasks_walk.xml", config=cfg)
    return res, read_sto(DATA / "markers_walk_ik_osim46.mot")


def test_every_determined_coordinate_matches_opensim_ik(run):
    res, ref = run
    assert len(ref.time) == len(res.time) and np.allclose(ref.time, res.time)
    assert res.summary["rejected"] == {} and res.summary["events"] == []  # no gate with an IK setup
    compared = 0
    for c in ref.columns:
        names = [n for n in res.names if n.endswith("." + c) and n.count(".") == 1]
        if not names:
            continue
        trans = c.endswith(("_tx", "_ty", "_tz"))
        want = ref.column(c) if trans else np.radians(ref.column(c))
        rms = np.sqrt(np.mean((res.value(names[0]) - want) ** 2))
        if c in UNOBSERVED:  # kinefuse says it does not know: a std of tens of degrees
            assert np.degrees(np.mean(res.std(names[0]))) > 20, c
            continue
        tol = 0.001 if trans else np.radians(LOOSER.get(c, 1.0))
        assert rms < tol, (c, rms if trans else np.degrees(rms))
        compared += 1
    assert compared == 29


def test_marker_errors_are_no_larger_than_opensims(run):
    res, _ = run
    used = [label_to_name(m) for m, w in read_ik_setup(DATA / "ik_tasks_walk.xml").marker_weights.items() if w > 0]
    names, errors = res.marker_errors(DATA / "markers_walk.trc", used)
    assert len(names) == 24  # those OpenSim used: a task, and in the file
    theirs = read_sto(DATA / "markers_walk_ik_marker_errors.sto").column("marker_error_RMS")
    ours = marker_error_rms(errors)
    assert np.mean(ours) <= np.mean(theirs), (np.mean(ours), np.mean(theirs))
