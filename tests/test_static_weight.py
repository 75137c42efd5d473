"""``[estimation] static_weight``: how many times its own information the static trial's calibration counts for
in the movement trial's prior.

The case it is for: marker errors that repeat at every step of the movement instead of averaging out (soft
tissue moving with the joint, a rigid model segment that the real body bends). Here a two-segment leg's shank
marker ``S1`` slides 2 cm per radian of knee flexion in the movement trial, and not in the static trial, which
has the knee straight. Without sliding in the model (``sensor_drift = 0``), the movement's frames, taken as
independent, pull ``S1``'s placement towards the mean artefact; weighted 100 times, the static trial keeps it.
Measured (seed 2): ``S1.position.x`` ends 6.68 mm from its true (static-pose) place with weight 1, 2.33 with
10, 0.44 with 100; the knee's RMSE after 1 s is 0.94, 0.79 and 0.75 deg; the placement's std at the movement's
first frame shrinks by the square root of the weight (0.56, 0.18, 0.06 mm for ``S1.position.y``).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from kinefuse.api import estimate
from kinefuse.estimation.options import EstimationOptions, parse_options
from kinefuse.io.recording import Recording
from kinefuse.model.kinematics import forward
from kinefuse.model.spec import SpecError, parse_spec
from kinefuse.sensors.registry import build_model
from kinefuse.sim.simulate import SimOptions, simulate

from test_scale_setup import leg_spec  # (tests/ is on sys.path under pytest)

ARTEFACT = 0.02  # m of S1's sliding along the shank's x per rad of knee flexion, in the movement trial only


def leg():
    """The leg of ``tests/test_scale_setup.py``: a thigh (free, three markers known exactly) and a shank on a knee
    hinge with three markers of 2 cm placement prior, here where the prior puts them."""
    return build_model(parse_spec(leg_spec(), source="leg.toml"))


def _trial(model, q: np.ndarray, artefact: float, seed: int, source: str, axis: int = 0) -> Recording:
    """Readings at the coordinates ``q`` with ``S1`` slid by ``artefact`` per rad of knee along ``axis`` (x)."""
    body = model.body
    knee = q[:, body.coord_index("shank.knee")]
    z = np.zeros_like(q)
    kin = forward(body, q, z, z)
    rng = np.random.default_rng(seed)
    cols, vals = [], []
    for s in model.sensors:
        p = np.tile(s.mean, (len(q), 1))
        if s.name == "S1":
            p[:, axis] += artefact * knee
        vals.append(s.add_noise(s.predict(body, kin, p), rng.normal(size=(len(q), s.tangent_dim)) * s.noise))
        cols += list(s.columns)
    return Recording(np.arange(len(q)) / 50.0, cols, np.concatenate(vals, 1), source)


@pytest.fixture(scope="module")
def runs():
    model = leg()
    sim = simulate(model, SimOptions(duration=6.0, rate=50.0, seed=2, miscalibrate=False))
    q_static = np.tile(sim.q[0], (100, 1))
    q_static[:, model.body.coord_index("shank.knee")] = 0.0
    static = _trial(model, q_static, 0.0, 5, "static trial")
    move = _trial(model, sim.q, ARTEFACT, 6, "movement trial")
    knee = sim.q[:, model.body.coord_index("shank.knee")]
    runs = {w: estimate(model, move, static=static, options=EstimationOptions(sensor_drift=0.0, static_weight=w))
            for w in (1.0, 100.0)}
    # sliding along the shank instead, which the static trial determines to 0.24 mm (across it, 11 mm: a turn of
    # the shank's markers about the knee axis is held at its prior)
    along = _trial(model, sim.q, ARTEFACT, 6, "movement trial", axis=2)
    runs["along"] = estimate(model, along, static=static, options=EstimationOptions(sensor_drift=0.0))
    return model, knee, runs


def test_a_heavier_static_trial_keeps_its_calibration_against_repeating_errors(runs):
    model, knee, res = runs
    true = model.sensor("S1").mean  # where S1 sits in the static pose (and at a straight knee)

    def pulled(r) -> float:  # how far the movement moved S1 along x, the direction it slides (m)
        return abs(r.value("S1.position.x")[-1] - true[0])

    def knee_rmse(r) -> float:
        late = r.time >= 1.0
        return float(np.degrees(np.sqrt(np.mean((r.value("shank.knee") - knee)[late] ** 2))))

    assert pulled(res[1.0]) > 0.005, pulled(res[1.0])  # weighed as independent, the sliding moves the placement
    assert pulled(res[100.0]) < 0.001, pulled(res[100.0])
    assert knee_rmse(res[100.0]) < knee_rmse(res[1.0]) - 0.1, (knee_rmse(res[100.0]), knee_rmse(res[1.0]))
    # the prior's std is the static's over the weight's square root (the movement's first frame adds little to
    # the placements the static determines)
    for c in "yz":
        ratio = res[1.0].std(f"S1.position.{c}")[0] / res[100.0].std(f"S1.position.{c}")[0]
        assert 7.0 < ratio < 14.0, (c, ratio)
    assert any("its information counted 100 times: static_weight" in n for n in res[100.0].notes)
    assert not any("static_weight" in n for n in res[1.0].notes)


@pytest.mark.parametrize("value", [0.0, -1.0, math.inf, math.nan])
def test_static_weight_must_be_a_positive_number(value):
    with pytest.raises(SpecError, match="static_weight"):
        EstimationOptions(static_weight=value)


def test_static_weight_from_a_config_table():
    assert parse_options({"static_weight": 100}, "lab.toml").static_weight == 100.0
    assert EstimationOptions().static_weight == 1.0
    with pytest.raises(SpecError, match=r"lab.toml.*static_weight"):
        parse_options({"static_weight": 0}, "lab.toml")
    with pytest.raises(SpecError, match=r"lab.toml.*static_weight"):
        parse_options({"static_weight": "heavy"}, "lab.toml")


def test_a_movement_that_disagrees_with_the_static_trial_is_reported(runs):
    """The movement moves S1 along the shank by 8 mm, 35 of the static trial's stds: said in the notes (and so in
    summary.json and on stderr), with the parameter named; sliding across the shank, which the static leaves
    open, is not a disagreement, and neither is the weighted run's."""
    _, _, res = runs
    said = [n for n in res["along"].notes if "the movement trial moved" in n]
    assert len(said) == 1 and "S1.position.z +" in said[0] and "static_weight" in said[0], res["along"].notes
    assert said[0] in res["along"].summary["warnings"]
    for w in (1.0, 100.0):
        assert not any("the movement trial moved" in n for n in res[w].notes), res[w].notes
