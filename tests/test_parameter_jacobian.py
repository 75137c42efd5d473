"""The experimental option ``parameter_jacobian_at_prediction`` (estimation/options.py): the parameters'
Jacobian columns in the filter's LM iterations blended between the prediction's and the iterate's.

The case is bench/models/hand_lever.toml (``bench/accuracy_hand_lever.py``): a forearm seen by four markers, a
hand on a two-axis wrist seen by one marker (FIN), no miscalibration, 5 mm noise, 10 s at 60 Hz. The wrist
centre along the forearm and FIN's lever along the hand are told apart only by the curvature of the wrist's
motion. Measured (seed 1, error/std of FIN.position.x over the second half): 7.91 with the iterate's Jacobian
(the default; +27 mm at 10 s), 0.31 with the weight 0.7.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from kinefuse.api import estimate
from kinefuse.estimation.options import EstimationOptions, parse_options
from kinefuse.model.spec import SpecError
from kinefuse.sensors import load_model
from kinefuse.sim.simulate import SimOptions, simulate

MODEL = Path(__file__).resolve().parents[1] / "bench" / "models" / "hand_lever.toml"


@pytest.fixture(scope="module")
def case():
    model = load_model(MODEL)
    sim = simulate(model, SimOptions(duration=10.0, rate=60.0, seed=1, miscalibrate=False))
    return model, sim


def _ratio(res, sim, name):
    late = sim.time >= sim.time[-1] / 2
    e = res.value(name) - sim.truth[:, sim.truth_columns.index(name)]
    return float(np.sqrt(np.mean((e / res.std(name))[late] ** 2))), float(e[-1])


def test_the_blend_removes_the_hand_lever_drift(case):
    model, sim = case
    plain = estimate(model, sim.recording)
    blended = estimate(model, sim.recording, options=EstimationOptions(parameter_jacobian_at_prediction=0.7))
    for name in ("FIN.position.x", "hand.offset.z"):
        r_plain, e_plain = _ratio(plain, sim, name)
        r_blend, e_blend = _ratio(blended, sim, name)
        assert r_plain > 5.0 and e_plain > 0.015, (name, r_plain, e_plain)  # the drift the option is for
        assert r_blend < 1.5 and abs(e_blend) < 0.005, (name, r_blend, e_blend)


def test_the_option_is_checked():
    assert parse_options({"parameter_jacobian_at_prediction": 0.7}).parameter_jacobian_at_prediction == 0.7
    for bad in (-0.1, 1.5, "half"):
        with pytest.raises(SpecError, match="parameter_jacobian_at_prediction"):
            parse_options({"parameter_jacobian_at_prediction": bad})
    with pytest.raises(SpecError, match="between 0 and 1"):
        EstimationOptions(parameter_jacobian_at_prediction=2.0)
