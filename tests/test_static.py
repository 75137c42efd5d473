"""``--static FILE``: the calibration of a static trial (estimated first, by the smoother) is the movement trial's
starting prior, means and full covariance.

The static trial here is generated independently of the simulator's motion: arm7's true calibration, one pose held
for 3 s, the sensors' noise. Measured (seed 3): parameter error at the movement trial's first frame 25.8 mm RMS
with the static trial against 26.0 mm without (a pose-sensor arm held still tells little: the chain constraint of
one pose), every parameter's std no larger (median 0.88 times), error/std at most 2.96; the filter alone on the
static trial would be overconfident (error/std up to 11 on the hand sensor's placement), which is why the static
trial is smoothed.
"""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from kinefuse.api import estimate
from kinefuse.estimation.filter import build_layout, initial_state
from kinefuse.estimation.options import EstimationOptions
from kinefuse.io.recording import Recording, write_csv
from kinefuse.model.kinematics import forward
from kinefuse.sensors import load_model
from kinefuse.sim.simulate import SimOptions, simulate, write_simulation


@pytest.fixture(scope="module")
def trials():
    model = load_model("arm7")
    sim = simulate(model, SimOptions(duration=10.0, rate=50.0, seed=3))
    body, T = model.body, 150
    q = np.tile(sim.q[0], (T, 1))
    q[:, body.coord_index("forearm.flex")] = -1.2
    z = np.zeros_like(q)
    kin = forward(body, q, z, z, np.broadcast_to(sim.offsets, (T,) + sim.offsets.shape))
    rng = np.random.default_rng(9)
    cols, vals = [], []
    for s in model.sensors:
        pred = s.predict(body, kin, np.broadcast_to(sim.params[s.name][0], (T, len(s.mean))))
        vals.append(s.add_noise(pred, rng.normal(size=(T, s.tangent_dim)) * s.noise))
        cols += list(s.columns)
    static = Recording(np.arange(T) / 50.0, cols, np.concatenate(vals, 1), "static trial")
    return model, sim, static


def test_initial_state_takes_a_parameter_prior():
    model = load_model("arm7")
    layout = build_layout(model.body, model.sensors, EstimationOptions())
    m = layout.nparams
    beta, Pbb = np.linspace(-1, 1, m), np.eye(m) * 0.25 + 0.01
    X, P = initial_state(layout, EstimationOptions(), (beta, Pbb))
    np.testing.assert_array_equal(X[layout.beta], beta)
    np.testing.assert_array_equal(P[layout.beta, layout.beta], Pbb)
    X0, P0 = initial_state(layout, EstimationOptions())
    np.testing.assert_array_equal(X[: 3 * layout.n], X0[: 3 * layout.n])
    assert np.all(P[: 3 * layout.n, layout.beta] == 0)
    with pytest.raises(ValueError, match="shapes"):
        initial_state(layout, EstimationOptions(), (beta[:-1], Pbb))


def test_the_movement_trial_starts_from_the_static_calibration(trials):
    model, sim, static = trials
    plain = estimate(model, sim.recording)
    fused = estimate(model, sim.recording, static=static)
    names = list(plain.output.layout.params.names)
    truth0 = np.array([sim.truth[0, sim.truth_columns.index(n)] for n in names])
    e_p = np.array([plain.value(n)[0] for n in names]) - truth0
    e_f = np.array([fused.value(n)[0] for n in names]) - truth0
    s_p = np.array([plain.std(n)[0] for n in names])
    s_f = np.array([fused.std(n)[0] for n in names])
    # the static trial only adds information (measured: stds 0.59-1.00 times those without, median 0.88; the held
    # combinations stay at their prior, to 2e-4)
    assert np.all(s_f <= s_p * (1 + 1e-3)) and np.median(s_f / s_p) < 0.95
    assert np.sqrt(np.mean(e_f**2)) <= np.sqrt(np.mean(e_p**2))
    assert np.max(np.abs(e_f / s_f)) < 3.5
    assert any("calibration from the static trial static trial (150 frames" in w for w in fused.summary["warnings"])
    # the two trials agree (simulated with the same calibration): no parameter is reported as moved (the largest
    # move is 3.2 of the static's stds, forearm_pose.position.x; api.DISAGREEMENT is 4)
    assert not any("the movement trial moved" in w for w in fused.summary["warnings"])
    # the static trial's own smoothed estimate is where the movement trial starts (before its first update)
    static_only = estimate(model, static, method="smoother")
    moved = [n for n in names if abs(static_only.value(n)[-1] - model_prior(model, n)) > 1e-3]
    assert moved, "the static trial should move some parameters away from the prior"


def model_prior(model, name):
    sensor, _, param = name.partition(".")
    if ".offset." in name:
        seg = model.body.segments[model.body.segment_index(sensor)]
        return float(seg.offset["xyz".index(name[-1])])
    s = model.sensor(sensor)
    return float(s.mean[s.param_names.index(param)])


def test_cli_static(trials, tmp_path):
    model, sim, static = trials
    write_simulation(sim, tmp_path / "move")
    write_csv(tmp_path / "static.csv", static.time, static.columns, static.values)
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    move = str(tmp_path / "move" / "recording.csv")
    proc = subprocess.run([sys.executable, "-m", "kinefuse", "estimate", "arm7", move,
                           "--static", str(tmp_path / "static.csv"), "--out", str(tmp_path / "est")],
                          capture_output=True, text=True, env=env, timeout=600)
    assert proc.returncode == 0, proc.stderr
    assert "calibration from the static trial" in proc.stderr
    bad = subprocess.run([sys.executable, "-m", "kinefuse", "estimate", "arm7", move,
                          "--static", str(tmp_path / "nope.csv"), "--out", str(tmp_path / "e2")],
                         capture_output=True, text=True, env=env, timeout=300)
    assert bad.returncode == 2 and "nope.csv" in bad.stderr and bad.stderr.count("\n") == 1
