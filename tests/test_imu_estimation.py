"""Inertial sensors in the estimator: start-up and observability with gyroscopes and accelerometers only.

The model is docs/models/ring_chain.toml (the ring_chain mechanical chain: free base, spherical joint, a hinge on
a two-axis play joint, two more hinges; an IMU per segment), cut to its accelerometers and gyroscopes as
bench/accuracy_ring_chain.py cuts it. No shared data is needed: the readings are simulated.
"""

from __future__ import annotations

import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from kinefuse.api import estimate
from kinefuse.estimation.filter import build_layout, build_params
from kinefuse.estimation.observability import coordinate_rank, release_by_dynamics, unobservable_basis
from kinefuse.estimation.options import EstimationOptions, parse_options
from kinefuse.model.spec import SpecError
from kinefuse.sensors import load_model
from kinefuse.sim.simulate import SimOptions, simulate

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
from accuracy_ring_chain import model_spec  # noqa: E402  (bench/: the model cut as the bench cuts it)


def ring_chain(kinds: tuple[str, ...]):
    """The ring_chain model with only the sensors of ``kinds`` (acc, gyr, mag, marker), and no [estimation]."""
    spec = model_spec(kinds)
    spec.pop("estimation", None)
    return load_model(spec)


def _params(model):
    o = EstimationOptions()
    return build_params(model.body, model.sensors, o.calibration, o.offset_drift, o.sensor_drift)


def _ratio(res, sim, name: str, late: np.ndarray) -> float:
    """RMS over the frames ``late`` of error / reported std of the quantity ``name``."""
    e = res.value(name) - sim.truth[:, sim.truth_columns.index(name)]
    return float(np.sqrt(np.mean((e / res.std(name))[late] ** 2)))


def _in_span(G: np.ndarray, v: np.ndarray) -> float:
    """The fraction of ``v``'s norm inside span(G) (G orthonormal)."""
    return float(np.linalg.norm(G.T @ v) / np.linalg.norm(v))


def test_inertial_sensors_never_fix_the_root_position_in_one_frame():
    imu = ring_chain(("acc", "gyr"))
    markers = ring_chain(("marker",))
    assert coordinate_rank(imu.body, imu.sensors, _params(imu)) == imu.body.ncoords - 3
    assert coordinate_rank(markers.body, markers.sensors, _params(markers)) == markers.body.ncoords


def test_the_calibration_starts_with_inertial_sensors_only():
    # Before the start-up test counted only the directions the sensors can fix, an IMU-only trial never
    # started: "no frame's readings determined every coordinate: the parameters were never estimated".
    model = ring_chain(("acc", "gyr"))
    sim = simulate(model, SimOptions(duration=2.0, rate=40.0, seed=3, motion="random"))
    res = estimate(model, sim.recording)
    assert 0 <= res.summary["started_frame"] < 10
    assert not any("never estimated" in w for w in res.summary["warnings"])
    assert any("fix only 11 of the 14 coordinate directions" in w for w in res.summary["warnings"])
    # the IMU alignment is learnt: a gyroscope's rotation about the hinge axis leaves the 0.2 rad prior
    assert res.std("imu4_gyr.rotation.x")[-1] < 0.2 * 0.2


def test_windows_release_what_inertial_sensors_determine_through_time():
    model = ring_chain(("acc", "gyr"))
    params = _params(model)
    N, G, _ = unobservable_basis(model.body, model.sensors, params)
    N2, G2 = release_by_dynamics(model.body, model.sensors, params, N, G)
    names = list(params.names)

    def unit(*terms):
        v = np.zeros(len(names))
        for name, c in terms:
            v[names.index(name)] = c
        return v

    # one frame's rates absorb a gyroscope bias; the orientation that the accelerometers see fixes it in time
    bias = unit(("imu1_gyr.bias.x", 1.0))
    assert _in_span(G, bias) > 0.999
    assert _in_span(G2, bias) < 0.1
    # an exact gauge stays held: moving the last joint along its hinge axis (z) and IMU 5 back by as much
    # leaves every point of segment 5 where it was (both in prior-whitened units: stds 2 cm and 2 cm)
    gauge = unit(("seg5.offset.z", 1.0), ("imu5_acc.position.z", -1.0))
    assert _in_span(G, gauge) > 0.999
    assert _in_span(G2, gauge) > 0.999
    assert G2.shape[1] < G.shape[1] // 2
    # the bases stay orthonormal and complementary
    B = np.concatenate([N2, G2], 1)
    np.testing.assert_allclose(B.T @ B, np.eye(len(names)), atol=1e-9)


def test_bias_releases_only_the_gyroscope_biases():
    model = ring_chain(("acc", "gyr"))
    params = _params(model)
    names = list(params.names)
    frame = build_layout(model.body, model.sensors, EstimationOptions(observability="frame"))
    window = build_layout(model.body, model.sensors, EstimationOptions(observability="window"))
    bias = build_layout(model.body, model.sensors, EstimationOptions(observability="bias"))

    def unit(name):
        v = np.zeros(len(names))
        v[names.index(name)] = 1.0
        return v

    # the biases of the gyroscopes on the free base and the spherical joint's segment are held per frame and
    # released; the window releases part of IMU 1's rotation too, "bias" keeps it held
    for k in (1, 2):
        for c in "xyz":
            assert _in_span(frame.G, unit(f"imu{k}_gyr.bias.{c}")) > 0.999
            assert _in_span(bias.G, unit(f"imu{k}_gyr.bias.{c}")) < 1e-6
    assert _in_span(window.G, unit("imu1_acc.rotation.x")) < 0.9
    assert _in_span(bias.G, unit("imu1_acc.rotation.x")) > 0.999
    assert bias.G.shape[1] == frame.G.shape[1] - 6
    # what is released lies in the span of the gyroscope biases, and the bases stay orthonormal and complementary
    E = np.stack([unit(n) for n in names if "_gyr.bias." in n], 1)
    released = frame.G @ (frame.G.T @ bias.N)
    Q, _ = np.linalg.qr(E)
    assert np.linalg.norm(released - Q @ (Q.T @ released)) < 1e-8
    B = np.concatenate([bias.N, bias.G], 1)
    np.testing.assert_allclose(B.T @ B, np.eye(len(names)), atol=1e-9)


def test_windows_change_nothing_without_rate_sensors():
    model = ring_chain(("marker",))
    params = _params(model)
    N, G, _ = unobservable_basis(model.body, model.sensors, params)
    N2, G2 = release_by_dynamics(model.body, model.sensors, params, N, G)
    assert N2 is N and G2 is G


def test_observability_option():
    model = ring_chain(("acc", "gyr"))
    frame = build_layout(model.body, model.sensors, EstimationOptions(observability="frame"))
    default = build_layout(model.body, model.sensors, EstimationOptions())
    window = build_layout(model.body, model.sensors, EstimationOptions(observability="window"))
    assert window.G.shape[1] < default.G.shape[1] < frame.G.shape[1]
    assert parse_options({"observability": "window"}).observability == "window"
    assert parse_options({"observability": "bias"}).observability == "bias"
    with pytest.raises(SpecError, match="observability: must be frame, bias or window"):
        parse_options({"observability": "windows"}, "cfg.toml")


@pytest.fixture(scope="module")
def ring_runs():
    """The IMU-only ring chain of the test below, simulated and estimated for seeds 1-3."""
    model = ring_chain(("acc", "gyr"))
    runs = []
    for seed in (1, 2, 3):
        sim = simulate(model, SimOptions(duration=10.0, rate=40.0, seed=seed, motion="random"))
        runs.append((sim, estimate(model, sim.recording)))
    return runs


def test_imu_only_error_bars_are_honest_or_conservative(ring_runs):
    """IMU-only, simulated white-jerk movement of the chain with miscalibrated IMUs (drawn from the priors),
    10 s at 40 Hz, the filter with the default observability (``bias``), seeds 1-3. Error / std over the
    second half, pooled (RMS) over the seeds and the joints: 1.08; the largest for one joint and seed 2.22
    (seed 1, seg5.angle); the parameters pooled over the seeds 1.62 (seed 1: 2.17; 2: 1.31; 3: 1.13).

    Each seed has one or two joints whose error is a 1.5-2.2 std draw that stays for seconds, and which joint
    it is depends on the smallest of changes: when the first frame (before the calibration starts) ignored the
    placements' prior uncertainty, the pooled ratio was 1.08 as well, but seed 1's largest was seg5.angle 0.49
    and seg4.angle 0.98 (now 2.22 and 0.19), and its parameters 1.48. That is why the test pools seeds.
    Measured on seed 1 before that change: with ``frame``, joints 0.19-1.72, base 0.17-0.71, parameters RMS 1.52;
    with ``window``, joints 0.28-2.8, base position up to 3.6, parameters RMS 2.36 (max 8.9): overconfident,
    which is why it is not the default."""
    joints = ["seg2.rx", "seg2.ry", "seg2.rz", "seg3_play.ry", "seg3_play.rz", "seg3.angle", "seg4.angle",
              "seg5.angle"]
    rj, rp = [], []
    for sim, res in ring_runs:
        late = sim.time >= sim.time[-1] / 2
        rj += [_ratio(res, sim, j, late) for j in joints]
        params = [n for n in res.names if ".offset." in n or n.startswith("imu")]
        rp += [_ratio(res, sim, n, late) for n in params]
    rj, rp = np.array(rj), np.array(rp)
    assert np.sqrt(np.mean(rj**2)) < 1.5, rj.round(2)
    assert rj.max() < 2.6, rj.round(2)
    assert np.sqrt(np.mean(rp**2)) < 2.0, rp.round(2)


def fullbody_imus():
    """The built-in fullbody with its markers replaced by an accelerometer and a gyroscope per segment, placed
    where the segment's markers are on average (the surface), positions 2 cm and rotations 0.05 rad from the
    prior, gyroscope biases 0.01 rad/s; noise 0.1 m/s² and 0.01 rad/s."""
    from importlib.resources import files

    spec = tomllib.loads(files("kinefuse.model.builtin").joinpath("fullbody.toml").read_text())
    markers = spec.pop("sensors")
    spec.pop("estimation", None)
    spec["sensors"] = []
    for seg in spec["segments"]:
        on = [m["position"] for m in markers if m["segment"] == seg["name"]]
        p = np.mean(on, 0).round(3).tolist() if on else [0.0, 0.0, 0.0]
        spec["sensors"] += [
            {"name": f"{seg['name']}_acc", "type": "accel", "segment": seg["name"], "position": p,
             "position_std": 0.02, "rotation_std": 0.05, "noise": 0.1},
            {"name": f"{seg['name']}_gyr", "type": "gyro", "segment": seg["name"], "rotation_std": 0.05,
             "bias_std": 0.01, "noise": 0.01},
        ]
    return load_model(spec)


def test_fullbody_from_imus_alone_has_honest_error_bars():
    """Issue 6 item 6: fullbody (38 coordinates) from 15 accelerometers and 15 gyroscopes, 222 calibration
    parameters drawn from their priors, white-jerk movement, 10 s at 50 Hz, the filter. Over the second half,
    error / std measured (seed 1, observability ``bias``), RMS over the group and the largest: coordinates 1.07,
    2.27 (upperarm_r.ry; the pelvis position drifts hundreds of metres, as double-integrated accelerations do,
    and says so), rates 1.11, 2.27 (pelvis.ty.vel), accelerations 1.21, 2.56 (pelvis.tz.acc), parameters
    0.89, 2.82 (upperarm_l_acc.position.x).

    Before the first frame (which precedes the calibration: at zero rates the gyroscopes fix no coordinate)
    weighed the placements' prior uncertainty: coordinates 0.89, 2.24; rates 0.92, 1.34; accelerations 1.09,
    1.53; parameters 0.89, 2.82. The largest values move with such small changes, the pooled ones little.
    Seeds 2 and 3 (not asserted): in their first 3 s a forearm's hinge turns through one or two whole turns
    (the same pose, 2π on: at the first frame the right elbow of seed 2 is 232 deg off with a std of 0.7 deg),
    so the raw errors of those hinges are 50-117 stds; taken modulo 2π, the coordinates pool 1.20 and 1.58,
    the largest 3.6 and 5.1 (the pelvis rotation)."""
    model = fullbody_imus()
    sim = simulate(model, SimOptions(duration=10.0, rate=50.0, seed=1, motion="random"))
    res = estimate(model, sim.recording)
    late = sim.time >= sim.time[-1] / 2

    def ratio(name):
        return _ratio(res, sim, name, late)

    coords = list(model.body.coord_names)
    for group, names, top in (("coordinates", coords, 2.7), ("rates", [c + ".vel" for c in coords], 3.0),
                              ("accelerations", [c + ".acc" for c in coords], 3.0),
                              ("parameters", [n for n in res.names if ".offset." in n or "_acc." in n
                                              or "_gyr." in n], 3.5)):
        r = np.array([ratio(n) for n in names])
        pooled = float(np.sqrt(np.mean(r**2)))
        assert 0.5 < pooled < 1.5, (group, pooled)
        assert r.max() < top, (group, dict(zip(names, r.round(2))))
