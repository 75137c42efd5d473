"""Honest error bars on the estimator's own footing: arm7 moving as its process model assumes.

With the simulator's default smooth motion (sums of sinusoids) the rates' and accelerations' error bars are
conservative by construction (error/std about 0.75 and 0.45): a white-jerk prior is broader than a smooth truth.
Here the truth's jerk is white (``SimOptions(motion="random")``, the estimator's default intensity), so
error/std should be about 1 for every estimated quantity over the second half (after calibration). Measured
(seed 1, 30 s at 50 Hz): smoother coordinates 0.80-1.75, rates 0.91-1.03, accelerations 0.93-1.03, parameters
RMS 0.96 (max 1.95); filter coordinates 0.88-2.83, rates 0.87-0.95, accelerations 0.80-0.89, parameters RMS
1.59 (max 3.3: the filter's known overconfidence on weakly determined sensor rotations, which the smoother
does not share).
"""

from __future__ import annotations

import numpy as np
import pytest

from kinefuse.api import estimate
from kinefuse.sensors import load_model
from kinefuse.sim.simulate import SimOptions, simulate


@pytest.fixture(scope="module")
def runs():
    model = load_model("arm7")
    sim = simulate(model, SimOptions(duration=30.0, rate=50.0, seed=1, motion="random"))
    late = sim.time >= 15.0

    def ratios(res):
        out = {}
        for n in res.names:
            e = res.value(n) - sim.truth[:, sim.truth_columns.index(n)]
            out[n] = float(np.sqrt(np.mean((e / res.std(n))[late] ** 2)))
        return out

    coords = list(model.body.coord_names)
    flt = estimate(model, sim.recording)
    smo = estimate(model, sim.recording, method="smoother")
    params = list(flt.output.layout.params.names)
    return coords, params, ratios(flt), ratios(smo)


def _groups(coords, params, z):
    return {"coordinates": np.array([z[c] for c in coords]),
            "rates": np.array([z[c + ".vel"] for c in coords]),
            "accelerations": np.array([z[c + ".acc"] for c in coords]),
            "parameters": np.array([z[p] for p in params])}


def test_smoother_error_bars_are_honest_for_every_quantity(runs):
    coords, params, _, z = runs
    g = _groups(coords, params, z)
    for name in ("coordinates", "rates", "accelerations"):
        assert np.all((g[name] > 0.5) & (g[name] < 2.0)), (name, g[name])
    # a parameter is one draw per trial (constant over the second half): judged together
    rms = np.sqrt(np.mean(g["parameters"] ** 2))
    assert 0.6 < rms < 1.4 and g["parameters"].max() < 2.5, g["parameters"]


def test_filter_rates_and_accelerations_are_honest_and_its_worst_cases_bounded(runs):
    coords, params, z, zs = runs
    g = _groups(coords, params, z)
    for name in ("rates", "accelerations"):
        assert np.all((g[name] > 0.5) & (g[name] < 2.0)), (name, g[name])
    assert 0.7 < np.median(g["coordinates"]) < 1.3
    # the filter's known limit (see the module docstring): a few weakly determined quantities are
    # overconfident, by at most about 3; the smoother's worst is smaller
    assert g["coordinates"].max() < 3.5 and g["parameters"].max() < 4.0
    worst_f = max(z[n] for n in params)
    worst_s = max(zs[n] for n in params)
    assert worst_s < worst_f
