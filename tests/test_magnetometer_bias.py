"""A magnetometer's hard-iron offset (``bias``) and scale (``gain``), kinefuse extensions, are estimated like a
gyroscope's bias.

The model is docs/models/ring_chain.toml cut to its IMUs (``ring_chain`` of test_imu_estimation), its
magnetometers given a bias prior of 0.2 (and a gain prior of 0.2) and a noise of 0.1 (readings of norm about
0.65); the simulator draws the true values from those priors. No shared data is needed. The filter holds at
their prior the parameters that one frame's readings cannot fix (the default observability analysis releases
only the gyroscope biases), which here includes those of the IMUs on seg1-seg3 (the free base, the spherical
joint, the hinge on the play joint): only the magnetometers of seg4 and seg5 must learn theirs; every
magnetometer's estimate must stay within 3 std of the truth.
"""

from __future__ import annotations

import copy

import numpy as np

from kinefuse.api import estimate
from kinefuse.sensors import load_model
from kinefuse.sim.simulate import SimOptions, simulate

from test_imu_estimation import ring_chain  # (tests/ is on sys.path under pytest)

BIAS_STD = 0.2


def _white_noise_magnetometers(spec: dict) -> list[dict]:
    """The spec's magnetometers with the model file's settings for the real trial's disturbed field taken off:
    its noise of 0.3 (here 0.1), its screening tolerances (this field is undisturbed) and its bias and gain
    priors (each test sets its own)."""
    mags = [s for s in spec["sensors"] if s["type"] == "magnetometer"]
    for s in mags:
        for key in ("norm_tolerance", "dip_tolerance", "bias_std", "gain_std"):
            s.pop(key, None)
        s["noise"] = 0.1
    return mags


def test_magnetometer_hard_iron_bias_is_estimated():
    spec = copy.deepcopy(ring_chain(("acc", "gyr", "mag")).raw)
    mags = _white_noise_magnetometers(spec)
    assert len(mags) == 5
    for s in mags:
        s["bias_std"] = BIAS_STD
    model = load_model(spec)
    sim = simulate(model, SimOptions(duration=8.0, rate=40.0, seed=5, motion="random"))
    res = estimate(model, sim.recording)
    for s in mags:
        cols = [f"{s['name']}.bias.{c}" for c in "xyz"]
        true = np.array([sim.truth[-1, sim.truth_columns.index(c)] for c in cols])
        assert np.all(np.abs(true) > 0)  # drawn from the prior (SimOptions miscalibrate=True)
        est = np.array([res.value(c)[-1] for c in cols])
        std = np.array([res.std(c)[-1] for c in cols])
        if s["segment"] in ("seg4", "seg5"):
            assert np.all(std < 0.25 * BIAS_STD), (s["name"], std)
        assert np.all(np.abs(est - true) < 3 * std), (s["name"], est, true, std)


def test_magnetometer_gain_is_estimated():
    spec = copy.deepcopy(ring_chain(("acc", "gyr", "mag")).raw)
    mags = _white_noise_magnetometers(spec)
    for s in mags:
        s["bias_std"] = BIAS_STD
        s["gain_std"] = 0.2
    model = load_model(spec)
    sim = simulate(model, SimOptions(duration=8.0, rate=40.0, seed=5, motion="random"))
    res = estimate(model, sim.recording)
    for s in mags:
        name = f"{s['name']}.gain"
        true = sim.truth[-1, sim.truth_columns.index(name)]
        assert true != 1.0  # drawn from the prior
        est, std = res.value(name)[-1], res.std(name)[-1]
        if s["segment"] in ("seg4", "seg5"):
            assert std < 0.25 * 0.2, (name, std)
        assert abs(est - true) < 3 * std, (name, est, true, std)
