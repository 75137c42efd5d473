"""The smoother (``--method smoother``, kinefuse.estimation.smoother).

1. On a linear-Gaussian model (a hinge read by two goniometers, one with an unknown bias) the smoother is the
   exact posterior of the whole trial: its means and stds equal those of the dense normal equations of the batch
   problem, written out here independently from FORMATS.md's process model, to 1e-8.
2. On the one-marker hand of ``bench/models/hand_lever.toml`` (a combination the readings determine only through
   curvature) the filter drifts far outside its error bars; the smoother does not.
3. On the simulated arm its joint angles are more accurate than the filter's and its error bars honest, and
   ``kinefuse estimate --method smoother`` writes the same files with the method recorded.
4. It refuses, with one line, a trial whose covariances would not fit in memory; beyond ``STORE_BYTES`` it keeps
   them at checkpoints only, with the same floats as when it keeps them all, in memory that grows as sqrt(T).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from kinefuse.api import estimate
from kinefuse.estimation import smoother as smoother_mod
from kinefuse.estimation.options import EstimationOptions
from kinefuse.model.spec import SpecError
from kinefuse.sensors import load_model
from kinefuse.sim.simulate import SimOptions, simulate

ROOT = Path(__file__).resolve().parents[1]
_ENV = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")


def truth(sim, name):
    return sim.truth[:, sim.truth_columns.index(name)]


# ------------------------------------------------------------------------------ 1. linear-Gaussian: exact

LINEAR = {
    "model": {"name": "hinge"},
    "segments": [{"name": "arm", "parent": "world", "joint": "hinge", "offset": [0.0, 0.0, 1.0],
                  "initial": [0.2], "initial_std": [0.5], "range": [[-1.0, 1.0]]}],
    "sensors": [
        {"name": "g_ref", "type": "goniometer", "joint": "arm", "coord": "angle", "noise": 0.02},
        {"name": "g_b", "type": "goniometer", "joint": "arm", "coord": "angle", "bias": 0.1, "bias_std": 0.05,
         "noise": 0.01},
    ],
}


def _batch_posterior(time, z_ref, z_b, opts, model):
    """Mean and covariance of [x_0 .. x_{T-1}, b] (x = angle, rate, acceleration) from the normal equations."""
    T = len(time)
    nx = 3 * T + 1
    A_info = np.zeros((nx, nx))
    rhs = np.zeros(nx)

    def add(rows_J, resid0, w):  # a Gaussian factor  w * (J u - resid0)^2 summed over rows
        nonlocal A_info, rhs
        J = np.atleast_2d(rows_J)
        A_info += J.T @ (w[:, None] * J)
        rhs += J.T @ (w * resid0)

    seg = model.body.segments[0]
    m0 = np.array([seg.initial[0], 0.0, 0.0])
    v0 = np.array([seg.initial_std[0] ** 2, opts.initial_rate_std**2, opts.initial_acc_std**2])
    J = np.zeros((3, nx))
    J[:, :3] = np.eye(3)
    add(J, m0, 1 / v0)
    q = opts.jerk_std**2
    for k in range(T - 1):
        dt = time[k + 1] - time[k]
        A = np.array([[1, dt, dt * dt / 2], [0, 1, dt], [0, 0, 1]])
        Q = q * np.array([[dt**5 / 20, dt**4 / 8, dt**3 / 6], [dt**4 / 8, dt**3 / 3, dt**2 / 2],
                          [dt**3 / 6, dt**2 / 2, dt]])
        W = np.linalg.inv(Q)
        J = np.zeros((3, nx))
        J[:, 3 * k : 3 * k + 3] = -A
        J[:, 3 * k + 3 : 3 * k + 6] = np.eye(3)
        A_info += J.T @ W @ J
    b_mean, b_std = 0.1, 0.05
    J = np.zeros((1, nx))
    J[0, -1] = 1
    add(J, np.array([b_mean]), np.array([1 / b_std**2]))
    for k in range(T):
        if np.isfinite(z_ref[k]):
            J = np.zeros((1, nx))
            J[0, 3 * k] = 1
            add(J, np.array([z_ref[k]]), np.array([1 / 0.02**2]))
        if np.isfinite(z_b[k]):
            J = np.zeros((1, nx))
            J[0, 3 * k] = 1
            J[0, -1] = 1
            add(J, np.array([z_b[k]]), np.array([1 / 0.01**2]))
    C = np.linalg.inv(A_info)
    return C @ rhs, C


def test_linear_gaussian_smoother_is_the_exact_batch_posterior():
    model = load_model(LINEAR)
    sim = simulate(model, SimOptions(duration=1.0, rate=40.0, seed=4, miscalibrate=True))
    rec = sim.recording
    z_ref = rec.select("g_ref", ("angle",))[:, 0].copy()
    z_b = rec.select("g_b", ("angle",))[:, 0].copy()
    # missing readings on both sensors, at different frames
    z_ref[5:9] = np.nan
    z_b[20:23] = np.nan
    from kinefuse.io.recording import Recording

    rec = Recording(rec.time, ("g_ref.angle", "g_b.angle"), np.stack([z_ref, z_b], 1))
    opts = EstimationOptions(sensor_drift=0.0)
    res = estimate(model, rec, method="smoother", options=opts)
    mean, C = _batch_posterior(rec.time, z_ref, z_b, opts, model)
    sd = np.sqrt(np.diag(C))
    for j, suffix in enumerate(("", ".vel", ".acc")):
        np.testing.assert_allclose(res.value("arm.angle" + suffix), mean[j:-1:3], rtol=0, atol=1e-8)
        np.testing.assert_allclose(res.std("arm.angle" + suffix), sd[j:-1:3], rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(res.value("g_b.bias"), mean[-1], atol=1e-10)
    np.testing.assert_allclose(res.std("g_b.bias"), sd[-1], rtol=1e-8)
    # the filter differs from the batch (it is causal) except at the last frame, where it agrees to its LM
    # stopping rule (the damped step stops within step_tolerance of the exact one)
    flt = estimate(model, rec, options=opts)
    assert abs(flt.value("arm.angle")[0] - mean[0]) > 1e-4
    np.testing.assert_allclose(flt.value("arm.angle")[-1], mean[-4], atol=1e-5)


# -------------------------------------------------------------------------- 2. the one-marker hand


def test_smoother_removes_the_hand_lever_drift_of_the_filter():
    model = load_model(ROOT / "bench" / "models" / "hand_lever.toml")
    sim = simulate(model, SimOptions(duration=20.0, rate=60.0, seed=2, miscalibrate=False))
    late = sim.time >= 10.0
    flt = estimate(model, sim.recording)
    smo = estimate(model, sim.recording, method="smoother")
    for name in ("FIN.position.x", "hand.offset.z"):
        ef = flt.value(name) - truth(sim, name)
        es = smo.value(name) - truth(sim, name)
        zf = np.sqrt(np.mean((ef / flt.std(name))[late] ** 2))
        zs = np.sqrt(np.mean((es / smo.std(name))[late] ** 2))
        # measured (seed 2): filter |error| ~ 2-4 cm at 6-17 stds; smoother ~3 mm at ~1 std
        assert np.max(np.abs(ef[late])) > 0.015 and zf > 5, (name, zf)
        assert np.max(np.abs(es)) < 0.006 and zs < 2, (name, zs)
    ev = [e for e in smo.summary["events"] if e.get("event") == "smoother"]
    assert ev and ev[0]["max_change_per_pass"][-1] < 0.1  # converged


# ---------------------------------------------------------------------------------- 3. the arm, CLI


@pytest.fixture(scope="module")
def arm_sim():
    model = load_model("arm7")
    # 20 s at 25 Hz: long enough for the calibration to settle (the filter needs about 10 s), 500 frames
    return model, simulate(model, SimOptions(duration=20.0, rate=25.0, seed=3))


def test_arm_smoother_is_more_accurate_and_honest(arm_sim):
    model, sim = arm_sim
    flt = estimate(model, sim.recording)
    smo = estimate(model, sim.recording, method="smoother")
    late = sim.time >= 10.0
    coords = [c for c in model.body.coord_names if not c.startswith("trunk.t")]
    rmse_f, rmse_s = [], []
    for c in coords:
        ef, es = flt.value(c) - truth(sim, c), smo.value(c) - truth(sim, c)
        rmse_f.append(np.sqrt(np.mean(ef[late] ** 2)))
        rmse_s.append(np.sqrt(np.mean(es[late] ** 2)))
        z = np.sqrt(np.mean((es / smo.std(c))[late] ** 2))
        assert 0.4 < z < 1.5, (c, z)  # measured 0.54-1.21
    # every frame uses every reading: clearly better overall, and at the start far better
    assert np.mean(rmse_s) < 0.8 * np.mean(rmse_f)
    early = sim.time < 1.0
    e0f = np.mean([np.sqrt(np.mean((flt.value(c) - truth(sim, c))[early] ** 2)) for c in coords])
    e0s = np.mean([np.sqrt(np.mean((smo.value(c) - truth(sim, c))[early] ** 2)) for c in coords])
    assert e0s < 0.5 * e0f
    # the sensor placements: at every frame the smoothed ones are nearer the truth on average than the filter's
    pos = [n for n in smo.names if ".position." in n]
    err = lambda r: np.mean([np.abs(r.value(n) - truth(sim, n)) for n in pos], 0)  # noqa: E731
    assert np.mean(err(smo)) < np.mean(err(flt))
    assert smo.summary["method"] == "smoother"


def test_cli_method_smoother_writes_the_files(arm_sim, tmp_path):
    from kinefuse.sim.simulate import write_simulation

    model, sim = arm_sim
    write_simulation(sim, tmp_path / "sim")
    proc = subprocess.run([sys.executable, "-m", "kinefuse", "estimate", "arm7", str(tmp_path / "sim" /
                           "recording.csv"), "--method", "smoother", "--out", str(tmp_path / "est")],
                          capture_output=True, text=True, env=_ENV, timeout=600)
    assert proc.returncode == 0, proc.stderr
    summary = json.loads((tmp_path / "est" / "summary.json").read_text())
    assert summary["method"] == "smoother" and summary["frames"] == len(sim.time)
    assert any(e.get("event") == "smoother" for e in summary["events"])
    header = (tmp_path / "est" / "states.csv").read_text().splitlines()[0].split(",")
    assert "forearm.flex.std" in header
    bad = subprocess.run([sys.executable, "-m", "kinefuse", "estimate", "arm7", str(tmp_path / "sim" /
                          "recording.csv"), "--method", "smooth", "--out", str(tmp_path / "e2")],
                         capture_output=True, text=True, env=_ENV, timeout=300)
    assert bad.returncode == 2 and "--method: must be filter or smoother" in bad.stderr


# --------------------------------------------------------------------------------------- 4. memory


def test_a_trial_too_big_for_memory_is_refused(arm_sim, monkeypatch):
    model, sim = arm_sim
    monkeypatch.setattr(smoother_mod, "MAX_BYTES", 1e6)
    with pytest.raises(SpecError, match=r"--method smoother: 500 frames of \d+ states need .* GB") as e:
        estimate(model, sim.recording, method="smoother")
    assert "\n" not in str(e.value)


def test_a_checkpointed_smoother_gives_the_same_floats_in_bounded_memory(monkeypatch):
    """Beyond STORE_BYTES the forward pass keeps its covariances only at every K-th frame and the backward pass runs
    each segment again from its checkpoint: every reported value and std, the ball covariances, the consistency
    figures and the final state are those of the pass that keeps every frame's covariance, to the last bit (the
    arm with its held combinations, a two-second dropout of one sensor, 200 frames in segments of 15)."""
    from kinefuse.io.recording import Recording

    model = load_model("arm7")
    sim = simulate(model, SimOptions(duration=8.0, rate=25.0, seed=5))
    values = np.array(sim.recording.values)
    gap = (sim.time > 3.0) & (sim.time < 5.0)
    values[np.ix_(gap, [i for i, c in enumerate(sim.recording.columns) if c.startswith("forearm_pose.")])] = np.nan
    rec = Recording(sim.recording.time, sim.recording.columns, values)
    ref = estimate(model, rec, method="smoother")
    used = []
    segment = smoother_mod._segment
    monkeypatch.setattr(smoother_mod, "STORE_BYTES", 1e5)
    monkeypatch.setattr(smoother_mod, "_segment", lambda *a: used.append(segment(*a)) or used[-1])
    res = estimate(model, rec, method="smoother")
    assert used and used[0][0] == 15  # ceil(sqrt(200)): checkpointed
    a, b = ref.output, res.output
    assert a.layout.G.shape[1] == 2 and a.events[-1]["passes"] == b.events[-1]["passes"] >= 2
    for x, y in ((a.mean, b.mean), (a.std, b.std), (a.nis, b.nis), (a.final[0], b.final[0]), (a.final[1], b.final[1])):
        assert np.array_equal(x, y)
    assert all(np.array_equal(a.ball_cov[k], b.ball_cov[k]) for k in a.ball_cov)
    assert a.innovation_sq == b.innovation_sq and a.residual_sq == b.residual_sq
    # the memory the covariances take: every frame's below the limit, checkpoints and one segment beyond it, a
    # frame's the larger of the reporting pass's P and D and a Gauss-Newton pass's P and update (Bᵀ, H, L); a
    # 10-minute fullbody trial at 100 Hz (247 states, 26 held combinations, 117 reading rows) in 0.52 GB instead
    # of 64
    N, g, m = a.layout.size, 2, sum(s.tangent_dim for s in model.sensors)
    assert used[0][1] == (14 + 15) * max(N * (N + g), (N + m) ** 2 + N) * 8
    K, need = segment(60_000, 247, 26, 117)
    assert K == 245 and need < 0.53e9 and 60_000 * (364**2 + 247) * 8 > 63e9


def test_smoother_keeps_the_considered_weighting_before_the_calibration_starts():
    """The fullbody case of test_filter_accuracy's start-up test (eight markers in the first second, so the
    calibration starts at t = 1 s), smoothed: the frames before the start keep the filter's weighting of the
    placements' prior uncertainty, and the error bars stay honest there and after. Measured (seed 1; seed 2 in
    brackets): error / std RMS over the pelvis, torso and thigh coordinates of the first second 1.39 (1.70);
    every coordinate from 0.5 s after the start 1.15 (1.14). About 8 s."""
    from test_filter_accuracy import few_markers_first

    from kinefuse.sensors import load_model
    from kinefuse.sim.simulate import SimOptions, simulate

    model = load_model("fullbody")
    sim = simulate(model, SimOptions(duration=2.0, rate=60.0, seed=1))
    res = estimate(model, few_markers_first(model, sim), method="smoother")
    k0 = int(np.sum(sim.time < 1.0))
    assert res.output.started_frame == k0
    names = list(model.body.coord_names)

    def z(name, frames):
        i = names.index(name)
        return (res.value(name)[frames] - sim.q[frames, i]) / res.std(name)[frames]

    seen = [c for c in names if c.startswith(("pelvis", "thigh", "torso"))]
    before = np.concatenate([z(c, slice(0, k0)) for c in seen])
    after = np.concatenate([z(c, slice(k0 + 30, None)) for c in names])
    assert np.sqrt(np.mean(before**2)) < 1.8
    assert np.sqrt(np.mean(after**2)) < 1.6
