"""Magnetometer readings inside a disturbed field are left out (``norm_tolerance``, ``dip_tolerance``).

The check (``Magnetometer.disturbed``) takes the reading to the world frame at the given orientation and
compares its norm and its angle to the vertical with the model field's; the heading is free. In the filter a
reading is judged at the prediction, or, for a frame solved from the prior (the first frame, after a
divergence), at that frame's solution, after which the frame is solved again without it.

The check is only as good as the orientation and the calibration it is judged at: with a magnetometer's
rotation, bias or gain uncertain by more than the tolerances (or the tilt of the whole body, which accelerometers
alone cannot tell from a constant acceleration of the base, wrong), good readings fail it and stay out. So the
filter tests use the ring_chain model's IMUs (``ring_chain`` of test_imu_estimation) with its magnetometers'
tolerances (0.3 relative, 0.15 rad) but calibration priors below them (rotation 0.02 rad, bias 0.02, gain 0.05),
the simulator's default smooth motion, readings with a white noise of 0.02 (against a field of norm 0.67) and a
disturbance of the field that one magnetometer sees: for IMU 4 during the first 1.5 s
(the first frame included), 0.5 upwards in the world (its norm and its angle to the vertical change); for IMU 5
during 3-4 s, the field turned by 0.4 rad towards the horizontal (the norm stays, the angle changes).
"""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
import pytest

from kinefuse.api import estimate
from kinefuse.model import rotations as rot
from kinefuse.model.kinematics import forward
from kinefuse.model.spec import SpecError
from kinefuse.sensors import load_model
from kinefuse.sim.simulate import SimOptions, simulate

from test_imu_estimation import ring_chain  # (tests/ is on sys.path under pytest)

WINDOWS = {"imu4_mag": (0.0, 1.5), "imu5_mag": (3.0, 4.0)}


def _tilt_axis(body):
    """The horizontal axis about which turning the field by a positive angle adds as much to its angle to the
    up direction (161.6 deg here; a negative one turns it towards the horizontal)."""
    a = np.cross(body.up, body.magnetic_field)
    return a / np.linalg.norm(a)


def _angle_to_up(body, v):
    return float(np.arccos(v @ body.up / np.linalg.norm(v)))


def _bumps(body):
    """Per disturbed magnetometer, what is added to the world field it sees."""
    m = body.magnetic_field
    return {"imu4_mag": np.array([0.0, 0.0, 0.5]), "imu5_mag": rot.exp(-0.4 * _tilt_axis(body)) @ m - m}


def _model(tolerances: bool = True):
    spec = copy.deepcopy(ring_chain(("acc", "gyr", "mag")).raw)
    for s in spec["sensors"]:
        if s["type"] == "magnetometer":
            assert s["norm_tolerance"] == 0.3 and s["dip_tolerance"] == 0.15  # (docs/models/ring_chain.toml)
            s["noise"] = 0.02  # (the model file's 0.3 is for the real trial's field)
            s["rotation_std"], s["bias_std"], s["gain_std"] = 0.02, 0.02, 0.05
            if not tolerances:
                del s["norm_tolerance"], s["dip_tolerance"]
    return load_model(spec)


def _disturbed_recording(model, sim):
    """The simulated recording with the world-frame field disturbed (:func:`_bumps`) in the magnetometers and
    times of ``WINDOWS``, and the number of readings disturbed per sensor."""
    kin = forward(model.body, sim.q, sim.qd, sim.qdd, sim.offsets)
    values = np.array(sim.recording.values)
    counts = {}
    bumps = _bumps(model.body)
    for name, (a, b) in WINDOWS.items():
        s = model.sensor(name)
        p = sim.params[name]
        inside = (sim.time >= a) & (sim.time < b)
        M = np.einsum("tji,tkj->tik", rot.exp(p[:, 0:3]), kin.R[:, s.segment])  # R_sᵀ R_kᵀ, per frame
        extra = p[:, 6:7] * np.einsum("tij,j->ti", M, bumps[name])
        cols = [sim.recording.columns.index(c) for c in s.columns]
        values[np.ix_(inside, cols)] += extra[inside]
        counts[name] = int(inside.sum())
    return dataclasses.replace(sim.recording, values=values, source="disturbed"), counts


@pytest.fixture(scope="module")
def runs():
    model = _model()
    sim = simulate(model, SimOptions(duration=6.0, rate=40.0, seed=2))
    rec, counts = _disturbed_recording(model, sim)
    return {"sim": sim, "counts": counts, "clean": estimate(model, sim.recording), "screened": estimate(model, rec)}


def test_the_check_ignores_the_heading_and_catches_norm_and_dip():
    model = _model()
    s = model.sensor("imu4_mag")
    body = model.body
    q = np.random.default_rng(0).normal(scale=0.5, size=body.ncoords)
    kin = forward(body, q)
    params = s.mean.copy()
    params[0:3] = [0.05, -0.1, 0.08]  # a sensor rotation, a hard-iron offset and a gain
    params[3:6] = [0.02, -0.03, 0.01]
    params[6] = 1.2
    m = body.magnetic_field
    R = kin.R[s.segment] @ rot.exp(params[0:3])  # sensor frame -> world

    def reading(w):  # the reading of the world-frame field w
        return params[6] * R.T @ w + params[3:6]

    assert not s.disturbed(body, kin, params, s.predict(body, kin, params))
    assert np.allclose(reading(m), s.predict(body, kin, params))
    for heading in (0.5, 2.0, -2.5):  # any heading: the same norm and dip
        assert not s.disturbed(body, kin, params, reading(rot.exp(heading * body.up) @ m))
    assert not s.disturbed(body, kin, params, reading(1.25 * m))
    assert s.disturbed(body, kin, params, reading(1.35 * m))
    assert s.disturbed(body, kin, params, reading(0.65 * m))
    tilt = _tilt_axis(body)
    assert np.isclose(_angle_to_up(body, rot.exp(0.3 * tilt) @ m), _angle_to_up(body, m) + 0.3)
    assert not s.disturbed(body, kin, params, reading(rot.exp(0.13 * tilt) @ m))
    assert s.disturbed(body, kin, params, reading(rot.exp(0.17 * tilt) @ m))
    assert s.disturbed(body, kin, params, reading(rot.exp(-0.17 * tilt) @ m))
    # without tolerances nothing is screened
    plain = _model(tolerances=False).sensor("imu4_mag")
    assert not plain.screens_readings and not plain.disturbed(body, kin, params, reading(3.0 * m))


def test_disturbed_readings_are_left_out_and_counted(runs):
    counts = runs["counts"]
    left_out = runs["screened"].summary["disturbed"]
    assert set(left_out) == set(counts), left_out
    for name, n in counts.items():  # every disturbed reading, and at most a few more (the window's edges)
        assert n <= left_out[name] <= n + 3, (name, left_out[name], n)
    assert any("imu4_mag: " in w and "left out as disturbed" in w for w in runs["screened"].summary["warnings"])
    # readings of an undisturbed field with honest noise pass, nearly all (the dip's noise is 0.03 rad, and the
    # predicted tilt is not exact either)
    readings = 5 * len(runs["sim"].time)
    assert sum(runs["clean"].summary["disturbed"].values()) <= 0.005 * readings, runs["clean"].summary["disturbed"]


def _joint_errors(res, sim, late):
    """RMS error and RMS error/std over ``late`` of the hinges and the spherical joint's coordinates."""
    names = ["seg2.rx", "seg2.ry", "seg2.rz", "seg3.angle", "seg4.angle", "seg5.angle"]
    err = np.stack([res.value(n) - sim.truth[:, sim.truth_columns.index(n)] for n in names], 1)[late]
    std = np.stack([res.std(n) for n in names], 1)[late]
    err = np.angle(np.exp(1j * err))  # (whole turns of a hinge are the same pose)
    return np.sqrt(np.mean(err**2)), np.sqrt(np.mean((err / std) ** 2))


def test_leaving_them_out_keeps_the_estimate_and_its_error_bars(runs):
    sim = runs["sim"]
    late = sim.time >= 3.0
    rms_clean, ratio_clean = _joint_errors(runs["clean"], sim, late)
    rms, ratio = _joint_errors(runs["screened"], sim, late)
    # with the disturbed readings left out, the estimate is as good as without the disturbance, and its error
    # bars as good (the harm of fusing them shows on the real trial, where the noise of 0.3 hides them from
    # the outlier gate: docs/imu.md; with this noise the gate drops all but the first frame's)
    assert rms < 1.1 * rms_clean, (rms, rms_clean)
    assert ratio < 1.1 * ratio_clean, (ratio, ratio_clean)


def test_bad_tolerances_and_gains_are_spec_errors():
    spec = copy.deepcopy(ring_chain(("acc", "gyr", "mag")).raw)
    mag = next(s for s in spec["sensors"] if s["type"] == "magnetometer")
    for key, bad in (("norm_tolerance", -0.1), ("dip_tolerance", 0.0), ("dip_tolerance", "wide"), ("gain", 0.0)):
        broken = copy.deepcopy(spec)
        next(s for s in broken["sensors"] if s["name"] == mag["name"])[key] = bad
        with pytest.raises(SpecError, match=key):
            load_model(broken)
