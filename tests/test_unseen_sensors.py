"""A sensor of the model with no reading in the whole trial (a marker of the model that the lab did not record, or
one only a static trial has) changes nothing it should not.

The analysis of what the data can determine (estimation.observability) used to assume every sensor of the model
present. With one never seen, a combination it would have determined with others was held as a whole, and as
the filter estimated the others it moved the unseen sensor's parameters along with them, with an error bar above
their prior's; and the start-up rule waited for a frame that fixes coordinates only that sensor could fix, so the
calibration never started. The layout is now built from the sensors that have a reading somewhere
(``build_layout(..., seen)``): the unseen sensor's parameters stay at their prior mean and std, and one warning
names it.

The arm of ``test_filter_accuracy`` with its free gauge (two held combinations), 6 s at 50 Hz, with one pose
sensor's readings removed from the whole trial.
"""

from __future__ import annotations

import numpy as np
import pytest
from test_filter_accuracy import _arm_with_free_gauge

from kinefuse.estimation.filter import build_layout, run_filter, seen_in
from kinefuse.estimation.options import EstimationOptions
from kinefuse.sim.simulate import SimOptions, simulate


@pytest.fixture(scope="module")
def arm():
    model = _arm_with_free_gauge()
    return model, simulate(model, SimOptions(duration=6.0, rate=50.0, seed=1))


def _readings(model, sim, blank):
    rec = sim.recording
    out = [np.array(rec.values[:, [rec.columns.index(c) for c in s.columns]]) for s in model.sensors]
    out[[s.name for s in model.sensors].index(blank)][:] = np.nan
    return out


def _own(out, name):
    """(mean, std, prior mean, prior std) of the sensor ``name``'s parameters at the last frame."""
    n3 = 3 * out.layout.n
    pr = out.layout.params
    idx = [k for k, p in enumerate(pr.names) if p.startswith(name + ".")]
    assert idx
    return out.mean[-1, n3:][idx], out.std[-1, n3:][idx], pr.mean[idx], pr.prior_std[idx]


@pytest.mark.parametrize("blank", ["upperarm_pose", "forearm_pose", "hand_pose"])
def test_a_sensor_never_seen_keeps_its_prior_and_is_named(arm, blank):
    model, sim = arm
    readings = _readings(model, sim, blank)
    assert seen_in(readings) == tuple(s.name != blank for s in model.sensors)
    out = run_filter(model.body, model.sensors, sim.time, readings, EstimationOptions())
    mean, std, prior, prior_std = _own(out, blank)
    assert np.all(np.abs(mean - prior) <= 1e-12 * prior_std)  # (the basis's rounding: measured 1e-15 stds)
    assert np.allclose(std, prior_std, rtol=1e-12, atol=0)
    assert any(blank in w and "no reading in this trial" in w for w in out.layout.warnings)
    # the calibration starts at once (every coordinate the seen sensors can fix is fixed in the first frame)
    # and the parameters of the seen sensors are estimated
    assert out.started_frame == 0
    seen_params = [k for k, p in enumerate(out.layout.params.names) if not p.startswith(blank + ".")]
    n3 = 3 * out.layout.n
    moved = np.abs(out.mean[-1, n3:][seen_params] - out.layout.params.mean[seen_params])
    assert moved.max() > 0.2 * out.layout.params.prior_std[seen_params].max()


def test_the_analysis_with_every_sensor_assumed_present_moved_them(arm):
    """What the test above guards against, with the old analysis (``seen`` left out: every sensor present)."""
    model, sim = arm
    opts = EstimationOptions()
    readings = _readings(model, sim, "upperarm_pose")
    old = run_filter(model.body, model.sensors, sim.time, readings, opts,
                     layout=build_layout(model.body, model.sensors, opts))
    mean, std, prior, prior_std = _own(old, "upperarm_pose")
    assert np.max(np.abs(mean - prior) / prior_std) > 0.2  # measured 0.41
    assert np.max(std / prior_std) > 1.05  # measured 1.09: an error bar wider than the prior, with no data
    readings = _readings(model, sim, "hand_pose")
    old = run_filter(model.body, model.sensors, sim.time, readings, opts,
                     layout=build_layout(model.body, model.sensors, opts))
    assert old.started_frame == -1  # waited for the hand, which never came: no parameter was estimated
