"""The paper's arm experiment as tests: accuracy after calibration, honest error bars, a sliding sensor,
start-up, divergence handling and ball joints through a full turn. Fixed seeds; truth from the simulator."""

import copy

import numpy as np
import pytest

from kinefuse.api import estimate
from kinefuse.estimation.filter import run_filter
from kinefuse.estimation.options import EstimationOptions
from kinefuse.io.recording import Recording
from kinefuse.model import rotations as rot
from kinefuse.model.kinematics import forward
from kinefuse.model.spec import load_spec
from kinefuse.sensors import load_model
from kinefuse.sim.simulate import SimOptions, simulate

SLIDING = "forearm_pose"


def truth(sim, name):
    return sim.truth[:, sim.truth_columns.index(name)]


@pytest.fixture(scope="module")
def arm_run():
    model = load_model("arm7")
    sim = simulate(model, SimOptions(duration=60.0, rate=100.0, seed=1, slide=0.03, slide_sensors=(SLIDING,)))
    return model, sim, estimate(model, sim.recording)


def test_joint_angles_within_one_degree_after_calibration(arm_run):
    model, sim, res = arm_run
    late = sim.time >= 10.0
    for c in model.body.coord_names:
        if model.body.coord_translational[model.body.coord_index(c)]:
            continue
        rmse = np.degrees(np.sqrt(np.mean((res.value(c) - truth(sim, c))[late] ** 2)))
        assert rmse <= 1.0, f"{c}: {rmse:.2f} deg after 10 s"


def test_placements_and_joint_centres_converge(arm_run):
    model, sim, res = arm_run
    names = [n for n in res.output.layout.params.names if ".position." in n or ".offset." in n]
    start = np.array([res.value(n)[0] - truth(sim, n)[0] for n in names])
    end = np.array([res.value(n)[-1] - truth(sim, n)[-1] for n in names])
    # the priors are 3 cm off: the estimate starts there and ends within 6 mm on every component
    assert np.sqrt(np.mean(start**2)) > 0.015
    assert np.max(np.abs(end)) <= 0.006, dict(zip(names, np.round(end * 1000, 1)))


def _z_rms(sim, res, half):
    out = {}
    for name in res.names:
        if name in sim.truth_columns:
            z = (res.value(name) - truth(sim, name)) / res.std(name)
            out[name] = float(np.sqrt(np.mean(z[half] ** 2)))
    return out


def test_error_bars_are_honest_over_the_second_half(arm_run):
    """error / reported std (RMS over the second half): never above 2 (overconfident) for any quantity;
    between 0.5 and 2 for the coordinates (joint angles and the root pose)."""
    model, sim, res = arm_run
    zr = _z_rms(sim, res, sim.time >= sim.time[-1] / 2)
    over = {k: round(v, 2) for k, v in zr.items() if v > 2.0}
    assert not over, over
    coords = [n for n in zr if n in model.body.coord_names]
    outside = {k: round(zr[k], 2) for k in coords if not 0.5 <= zr[k] <= 2.0}
    assert not outside, outside
    # Conservative but of the right order elsewhere: the random walk that lets a sensor slide widens the
    # error bars of the sensors that do not, and the one white-jerk intensity for every coordinate widens
    # the slow coordinates' acceleration error bars (both about 2x here; see the issue notes).
    low = {k: round(v, 2) for k, v in zr.items() if v < 0.3}
    assert not low, low


def test_sliding_sensor_is_tracked(arm_run):
    model, sim, res = arm_run
    pos = [f"{SLIDING}.position.{c}" for c in "xyz"]
    moved = np.linalg.norm([truth(sim, n)[-1] - truth(sim, n)[0] for n in pos])
    assert moved == pytest.approx(0.03, rel=1e-6)
    late = sim.time >= 20.0
    err = np.sqrt(np.mean(np.sum([(res.value(n) - truth(sim, n))[late] ** 2 for n in pos], 0)))
    assert err < 0.005, f"sliding sensor tracked to {err * 1000:.1f} mm"


def test_summary_reports_what_the_data_cannot_tell(arm_run):
    model, sim, res = arm_run
    s = res.summary
    assert any("upperarm_pose.rotation.y" in w for w in s["warnings"])
    assert s["frames"] == len(sim.time)
    assert 0.5 < s["consistency"]["mean_nis_per_component"] < 1.5


# ---------------------------------------------------------------------------------------------------------
def _arm_with_free_gauge():
    """arm7 with the upper-arm sensor's rotation about the elbow axis as uncertain as the rest (0.05 rad)."""
    raw = copy.deepcopy(load_spec("arm7").raw)
    for s in raw["sensors"]:
        if s["name"] == "upperarm_pose":
            s["rotation_std"] = 0.05
    return load_model(raw)


def _run(model, sim, **opts):
    rec = sim.recording
    readings = [rec.values[:, [rec.columns.index(c) for c in s.columns]] for s in model.sensors]
    return run_filter(model.body, model.sensors, rec.time, readings, EstimationOptions(**opts))


def _z_second_half(out, sim, name):
    i = out.names.index(name)
    half = sim.time >= sim.time[-1] / 2
    return float(np.sqrt(np.mean(((out.mean[:, i] - truth(sim, name)) / out.std[:, i])[half] ** 2)))


@pytest.fixture(scope="module")
def gauge_runs():
    model = _arm_with_free_gauge()
    runs = []
    for seed in range(6):
        sim = simulate(model, SimOptions(duration=20.0, rate=50.0, seed=seed))
        # the literal transcription: every parameter estimated, information at the optimum (eq. 14)
        runs.append((sim, _run(model, sim), _run(model, sim, hold_unobservable=False, information_at="optimum")))
    return model, runs


def test_unobservable_combination_is_found(gauge_runs):
    model, runs = gauge_runs
    out = runs[0][1]
    assert out.layout.G.shape[1] == 2  # the upper-arm sensor about the elbow axis; forearm/hand roll
    assert any("upperarm_pose.rotation.y" in w for w in out.warnings)


def test_filter_neither_drifts_nor_grows_overconfident_along_it(gauge_runs):
    model, runs = gauge_runs
    g = "upperarm_pose.rotation.y"
    prior_std = 0.05
    for sim, held, literal in runs:
        i = held.names.index(g)
        # the reported uncertainty along the combination stays near the prior's
        assert held.std[-1, i] > 0.8 * prior_std
        # and the estimate is consistent there and in what it moves: the shoulder, the elbow, the forearm offset
        for name in (g, "upperarm.ry", "forearm.flex", "forearm.offset.x"):
            assert _z_second_half(held, sim, name) < 2.0, name
    # a literal transcription (estimating the combination like the rest) gains spurious confidence on every
    # seed and is overconfident (error/std > 2.5) on some: the failure this guards against
    lit_std = [literal.std[-1, literal.names.index(g)] for _, _, literal in runs]
    assert max(lit_std) < 0.6 * prior_std
    assert sum(_z_second_half(lit, sim, "forearm.offset.x") > 2.5 for sim, _, lit in runs) >= 1


# ---------------------------------------------------------------------------------------------------------
def test_parameters_wait_for_a_frame_that_determines_every_coordinate():
    model = load_model("arm7")
    sim = simulate(model, SimOptions(duration=3.0, rate=50.0, seed=4))
    values = np.array(sim.recording.values)
    cols = [i for i, c in enumerate(sim.recording.columns) if c.startswith("trunk_pose.")]
    values[:25, cols] = np.nan  # no trunk sensor for the first half second
    rec = Recording(sim.recording.time, sim.recording.columns, values, "trunk-missing")
    res = estimate(model, rec)
    out = res.output
    assert out.started_frame == 25
    n3 = 3 * model.body.ncoords
    prior = out.layout.params
    np.testing.assert_allclose(out.mean[:25, n3:], np.broadcast_to(prior.mean, (25, len(prior.mean))), atol=1e-12)
    # the parameters' error bars until then are the prior's (plus the held combinations, which are prior too)
    np.testing.assert_allclose(out.std[:25, n3:], np.broadcast_to(prior.std, (25, len(prior.std))), rtol=1e-6)
    assert np.all(out.std[-1, n3:] < prior.std)


#: fullbody markers kept in the first second of :func:`test_error_bars_are_honest_before_the_calibration_starts`
FEW_MARKERS = ("LASI", "RASI", "RTHI", "RKNE", "LTHI", "LKNE", "C7", "CLAV")


def few_markers_first(model, sim) -> Recording:
    """``sim``'s recording with only :data:`FEW_MARKERS` in its first second (every other reading missing)."""
    rec = sim.recording
    values = np.array(rec.values)
    early = rec.time < 1.0
    for s in model.sensors:
        if s.name not in FEW_MARKERS:
            values[np.ix_(early, [rec.columns.index(c) for c in s.columns])] = np.nan
    return Recording(rec.time, rec.columns, values, "few markers first")


@pytest.mark.parametrize("seed", [1, 2])
def test_error_bars_are_honest_before_the_calibration_starts(seed):
    """Simulated fullbody (60 Hz, 2 s, placements and segment sizes drawn from their 1-2 cm priors, 5 mm
    marker noise) with only eight markers on the pelvis, thighs and torso in the first second: no frame
    determines every coordinate, so the parameters wait at their prior until t = 1 s. Until then each frame's
    readings are weighted with the placements' prior uncertainty considered (``filter.considered``). The
    coordinates those markers see are estimated with honest error bars.

    Measured (seeds 1, 2; RMS of error/std over the first second, over the pelvis, torso and thigh
    coordinates): 1.08 and 1.30; with the placements' uncertainty dropped, as before, 2.64 and 2.67 (the
    markers fitted to their 5 mm noise by moving the coordinates). 0.5 s after the calibration starts, every
    coordinate: 1.51 and 1.80 (1.91 and 2.14 before). Normalised innovations per component before the start:
    0.33 on average (seed 1)."""
    model = load_model("fullbody")
    sim = simulate(model, SimOptions(duration=2.0, rate=60.0, seed=seed))
    rec = few_markers_first(model, sim)
    readings = [rec.values[:, [rec.columns.index(c) for c in s.columns]] for s in model.sensors]
    out = run_filter(model.body, model.sensors, rec.time, readings, EstimationOptions())
    k0 = int(np.sum(rec.time < 1.0))
    assert out.started_frame == k0 and out.events == ()
    n = model.body.ncoords
    seen = [i for i, name in enumerate(out.names[:n]) if name.startswith(("pelvis", "thigh", "torso"))]
    z = (out.mean[:k0, seen] - sim.q[:k0, seen]) / out.std[:k0, seen]
    assert np.sqrt(np.mean(z**2)) < 1.6
    assert 0.1 < np.mean(out.nis[:k0] / out.dof[:k0]) < 1.5
    z_after = (out.mean[k0 + 30:, :n] - sim.q[k0 + 30:]) / out.std[k0 + 30:, :n]
    assert np.sqrt(np.mean(z_after**2)) < 2.0


def _corrupt(sim, sensors, frames, shift=np.zeros(3), turn=np.zeros(3)):
    values = np.array(sim.recording.values)
    for s in sensors:
        c = [sim.recording.columns.index(x) for x in s.columns]
        values[frames, c[0] : c[0] + 3] += shift
        if s.kind == "pose":
            values[frames, c[3] : c[3] + 4] = rot.quat_mul(values[frames][:, c[3] : c[3] + 4], rot.quat_from_rotvec(turn))
    return Recording(sim.recording.time, sim.recording.columns, values, "corrupted")


def test_a_glitching_sensor_is_rejected_and_reported():
    model = load_model("arm7")
    sim = simulate(model, SimOptions(duration=6.0, rate=50.0, seed=5))
    rec = _corrupt(sim, [model.sensor("hand_pose")], slice(100, 125), shift=np.array([0.3, 0.0, 0.0]),
                   turn=np.array([0.0, 0.0, 1.0]))
    res = estimate(model, rec)
    clean = estimate(model, sim.recording)
    assert not clean.summary["rejected"]
    assert res.summary["rejected"].get("hand_pose", 0) >= 25
    assert set(res.summary["rejected"]) == {"hand_pose"}
    assert any("hand_pose" in w and "outlier" in w for w in res.summary["warnings"])
    assert not res.summary["events"], "a single glitching sensor is no divergence"
    for c in ("upperarm.rx", "upperarm.ry", "forearm.flex"):
        err = np.degrees(np.abs(res.value(c) - truth(sim, c)))
        assert err[90:].max() < 5.0, c  # the rest of the arm is not disturbed
    # the wrist, seen by the hand sensor alone, coasts on the prediction (with growing error bars) and
    # recovers once the sensor is sane again
    err = np.abs(res.value("hand.rz") - truth(sim, "hand.rz"))
    assert np.all(res.std("hand.rz")[110:125] > 3 * res.std("hand.rz")[90])
    # three seconds after the glitch the estimate is within 2 deg of the clean recording's, and converging
    gap = np.degrees(np.abs(res.value("hand.rz") - clean.value("hand.rz")))
    assert gap[275:].max() < 2.0 and gap[-25:].mean() < gap[150:175].mean()


def test_the_gates_products_serve_the_update(monkeypatch):
    """The gate's ``H P̃ Hᵀ``, whose blocks it tests each reading by, is the update's too (with the rows of
    rejected readings taken out): the same estimates and rejections as when the update forms its own, to
    rounding, on the glitching hand sensor above (25 frames with a reading rejected)."""
    from kinefuse.estimation import filter as kf_filter

    model = load_model("arm7")
    sim = simulate(model, SimOptions(duration=4.0, rate=50.0, seed=5))
    rec = _corrupt(sim, [model.sensor("hand_pose")], slice(100, 125), shift=np.array([0.3, 0.0, 0.0]),
                   turn=np.array([0.0, 0.0, 1.0]))
    readings = [rec.values[:, [rec.columns.index(c) for c in s.columns]] for s in model.sensors]
    shared = run_filter(model.body, model.sensors, rec.time, readings)
    gate, seen = kf_filter._gate, []

    def own_products(*a, **kw):  # the gate's answer without H P̃ Hᵀ: the update computes it
        frame, initial, dropped, with_params = gate(*a, **kw)
        seen.append(len(initial))
        return frame, initial[:3], dropped, with_params

    monkeypatch.setattr(kf_filter, "_gate", own_products)
    own = run_filter(model.body, model.sensors, rec.time, readings)
    assert 4 in seen and shared.rejected == own.rejected and shared.rejected["hand_pose"] >= 25
    # (rounding: the two sum H P̃ Hᵀ's entries in another order; the filter carries that on, in the accelerations
    # most: 1e-8 of a std here)
    assert np.max(np.abs(shared.mean - own.mean) / own.std) < 1e-6
    np.testing.assert_allclose(shared.std, own.std, rtol=1e-6, atol=0)


def test_divergence_is_detected_reported_and_recovered_from():
    """From t = 2 s every reading is 1 m away (the capture volume was re-zeroed): every reading is rejected,
    then the filter reports a divergence, re-initialises from the data and tracks again: from 1 s after the
    re-initialisation each coordinate's RMS error is below 5 deg and none is lost (all within 10 deg). A bound
    on the largest error alone is no test of tracking here: the hand's rotation is off by up to 3-6 of its stds
    in the first seconds of arm7 trials even on clean data (the calibration still converging: seeds 1, 5, 6 at
    2 s: 3.3, 3.0, -5.1), and over seeds 1-8 its largest late error here is 2.4-9.0 deg (RMS 0.9-5.9) with
    either LM stopping rule (measured 2026-12-14); this seed's is 6.1 deg (RMS 4.3)."""
    model = load_model("arm7")
    sim = simulate(model, SimOptions(duration=8.0, rate=50.0, seed=5))
    rec = _corrupt(sim, model.sensors, slice(100, None), shift=np.array([1.0, 0.0, 0.0]))
    res = estimate(model, rec)
    ev = res.summary["events"]
    assert ev and all(e["event"] == "divergence" and e["frame"] > 100 for e in ev)
    assert any("divergence" in w for w in res.summary["warnings"])
    late = sim.time >= ev[-1]["time"] + 1.0
    for c in ("upperarm.rx", "forearm.flex", "hand.rz"):
        err = np.degrees(np.abs(res.value(c) - truth(sim, c)))[late]
        assert np.sqrt(np.mean(err**2)) < 5.0 and err.max() < 10.0, c
    np.testing.assert_allclose(res.value("trunk.tx")[late], truth(sim, "trunk.tx")[late] + 1.0, atol=0.02)


# ---------------------------------------------------------------------------------------------------------
TURN_SPEC = {
    "model": {"name": "turn"},
    "segments": [
        {"name": "base", "joint": "fixed", "offset": [0, 0, 1.0]},
        {"name": "link", "parent": "base", "joint": "ball", "initial_std": 0.3},
    ],
    "sensors": [
        {"name": "m1", "type": "marker", "segment": "link", "position": [0.2, 0.0, 0.0], "noise": 0.001},
        {"name": "m2", "type": "marker", "segment": "link", "position": [0.0, 0.2, 0.05], "noise": 0.001},
        {"name": "m3", "type": "marker", "segment": "link", "position": [0.05, 0.0, 0.2], "noise": 0.001},
    ],
}


def test_ball_joint_through_more_than_a_full_turn():
    """|r| grows past π and 2π in the truth; the estimate stays in |r| ≤ π (same rotation) and tracks it."""
    model = load_model(TURN_SPEC)
    body = model.body
    rate, T = 100.0, 600
    t = np.arange(T) / rate
    axis = np.array([1.0, 2.0, 2.0]) / 3.0
    omega = 3 * np.pi / t[-1]  # one and a half turns
    q = np.outer(0.1 + omega * t, axis)
    qd = np.tile(omega * axis, (T, 1))
    kin = forward(body, q, qd, np.zeros_like(q))
    rng = np.random.default_rng(0)
    cols, vals = [], []
    for s in model.sensors:
        z = s.predict(body, kin, s.mean) + rng.normal(0, s.noise, (T, 3))
        cols += s.columns
        vals.append(z)
    rec = Recording(t, tuple(cols), np.concatenate(vals, 1), "turn")
    res = estimate(model, rec)
    r_est = np.stack([res.value(f"link.{c}") for c in ("rx", "ry", "rz")], 1)
    assert np.all(np.linalg.norm(r_est, axis=1) <= np.pi + 0.05)
    err = np.degrees(np.linalg.norm(rot.log(np.swapaxes(rot.exp(r_est), 1, 2) @ rot.exp(q)), axis=1))
    assert err[20:].max() < 1.0, f"rotation error up to {err[20:].max():.2f} deg"
    # the angular velocity (world) is right through the turns: on average, and without a jump where the
    # coordinates are replaced by their equivalent (|r| crossing π)
    kin_est = forward(body, r_est, np.stack([res.value(f"link.{c}.vel") for c in ("rx", "ry", "rz")], 1))
    w_est = kin_est.w[:, 1]
    np.testing.assert_allclose(w_est[50:].mean(0), kin.w[50, 1], atol=0.02 * omega)
    w_err = np.linalg.norm(w_est - kin.w[:, 1], axis=1)
    flips = np.flatnonzero(np.sum(r_est[1:] * r_est[:-1], 1) < 0) + 1  # r -> r (1 - 2π/|r|) turns it round
    assert len(flips) >= 2, "the estimate passed |r| = π at least twice"
    typical = np.percentile(w_err[50:], 90)
    for f in flips:
        assert w_err[f : f + 3].max() < 2 * typical, f"angular velocity jumps at the flip of frame {f}"


def test_anatomical_angles_of_the_shoulder(arm_run):
    """Euler angles of the shoulder ball joint from the estimate, with delta-method error bars, against the
    same angles of the true exp-map coordinates."""
    from kinefuse.analysis.angles import euler_angles

    model, sim, res = arm_run
    e, sd = res.anatomical_angles("upperarm", "yxz")
    r_true = np.stack([truth(sim, f"upperarm.{c}") for c in ("rx", "ry", "rz")], 1)
    e_true = euler_angles(r_true, "yxz")
    late = sim.time >= 10.0
    err = e - e_true
    assert np.degrees(np.sqrt(np.mean(err[late] ** 2, 0))).max() < 1.0
    z = np.sqrt(np.mean((err / sd)[sim.time >= sim.time[-1] / 2] ** 2, 0))
    assert np.all((z > 0.5) & (z < 2.0)), z


def test_outlier_probability_zero_is_no_gate_and_a_tiny_one_still_gates(tmp_path):
    """p = 0 uses every reading; p = 1e-300 is the exact chi-square quantile (about 1388 for a 3-component
    reading: 1 - 1e-300 rounds to 1, so the quantile is taken as a survival quantile), a gate that a 30 cm
    glitch on a 2 mm-noise sensor still fails."""
    model = load_model("arm7")
    sim = simulate(model, SimOptions(duration=4.0, rate=50.0, seed=5))
    rec = _corrupt(sim, [model.sensor("hand_pose")], slice(100, 110), shift=np.array([0.3, 0.0, 0.0]),
                   turn=np.array([0.0, 0.0, 1.0]))
    results = {}
    for p in ("0", "1e-300"):
        cfg = tmp_path / f"p{p}.toml"
        cfg.write_text(f"[estimation]\noutlier_probability = {p}\n")
        results[p] = estimate(model, rec, config=cfg).summary["rejected"]
    assert results["0"] == {}
    assert results["1e-300"].get("hand_pose", 0) >= 10



def test_a_frame_before_the_calibration_starts_is_evaluated_once_for_the_gate_and_the_consider_step():
    """Before the calibration starts, the gate evaluates the frame once with the parameters' columns and hands
    ``(r, H, ∂r/∂α)`` of the kept readings to ``considered``: the same frame and ``measure(X)`` as when
    ``considered`` evaluates them itself, and the gate's own ``(r, H)`` are those of the frame without the
    parameters (their columns zero)."""
    from kinefuse.estimation import filter as kf
    from kinefuse.estimation.process import predict

    model = load_model("arm7")
    sim = simulate(model, SimOptions(duration=0.2, rate=100.0, seed=2))
    rec = sim.recording
    layout = kf.build_layout(model.body, model.sensors, EstimationOptions())
    assert layout.nparams and layout.G.shape[1]
    X, P = kf.initial_state(layout, EstimationOptions(), None)
    X, P = predict(layout, X, P, 0.01, kf.jerk_variances(layout, 1000.0), None)
    D = np.random.default_rng(0).normal(size=(layout.size, layout.G.shape[1])) * 0.01
    present = [(i, rec.values[3, [rec.columns.index(c) for c in s.columns]]) for i, s in enumerate(model.sensors)]
    present[1] = (1, present[1][1] + 0.5)  # an outlier: the gate drops it
    frame = kf._Frame(layout, present, False)
    gates = {d: 20.0 for d in {s.tangent_dim for s in model.sensors}}
    kept, (r, H, HP), dropped, with_params = kf._gate(frame, X, P, gates, D)
    assert dropped == [1] and with_params is not None
    r0, H0 = kept.measure(X)
    np.testing.assert_array_equal(r, r0)
    np.testing.assert_array_equal(H, H0)
    P_beta = P[layout.beta, layout.beta]
    a_frame, a_x = kf.considered(kept, X, P_beta, D, with_params)
    b_frame, b_x = kf.considered(kept, X, P_beta, D)
    np.testing.assert_array_equal(a_frame.whiten, b_frame.whiten)
    for u, v in zip(a_x, b_x):
        np.testing.assert_array_equal(u, v)
