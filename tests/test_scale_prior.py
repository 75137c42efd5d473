"""Segment scale priors (``scale_std``, a kinefuse extension; ``[priors] scale_std`` in a ``--config`` file): a
segment's children's joint offsets and its sensors' positions change size together, so the parameter prior is a
full covariance ``diag(std²) + Σ_k scale_std_k² v_k v_kᵀ`` (estimation.layout._scale_factor)."""

from __future__ import annotations

import numpy as np
import pytest

from kinefuse.api import estimate, load_model
from kinefuse.estimation.filter import build_layout
from kinefuse.estimation.layout import build_params
from kinefuse.estimation.options import EstimationOptions
from kinefuse.model.spec import SpecError
from kinefuse.sensors.registry import with_prior_stds
from kinefuse.sim.simulate import SimOptions, simulate


def _params(model):
    o = EstimationOptions()
    return build_params(model.body, model.sensors, o.calibration, o.offset_drift, o.sensor_drift)


def test_the_prior_covariance_ties_a_segments_offsets_and_placements():
    base = load_model("arm7")
    model = with_prior_stds(base, scale_std={"upperarm": 0.1})
    p0, p = _params(base), _params(model)
    assert p0.factor is None and p.factor is not None
    assert p.names == p0.names
    k = model.body.segment_index("upperarm")
    v = np.zeros(len(p.names))
    for i, name in enumerate(p.names):
        owner, _, what = name.partition(".")
        child = owner in model.body.segment_names and model.body.segments[
            model.body.segment_index(owner)].parent == k and what.startswith("offset.")
        placed = owner in {s.name for s in model.sensors if s.segment == k} and what.startswith("position.")
        if child or placed:
            v[i] = p.mean[i]
    assert np.count_nonzero(v) >= 2  # the forearm's offset and the upper-arm sensor's position
    np.testing.assert_allclose(p.factor @ p.factor.T, np.diag(p.std**2) + 0.01 * np.outer(v, v), atol=1e-15)
    np.testing.assert_allclose(p.prior_std, np.sqrt(p.std**2 + 0.01 * v**2), rtol=1e-12)
    # the whitened map is the factor: parameters = mean + L beta
    layout = build_layout(model.body, model.sensors, EstimationOptions())
    np.testing.assert_allclose(layout.T @ layout.T.T + layout.T_alpha @ layout.T_alpha.T, p.factor @ p.factor.T,
                               atol=1e-14)


def test_estimation_with_a_scale_prior_reports_its_prior_and_stays_honest():
    """arm7 simulated with the calibration drawn from the independent priors, estimated with scale priors on
    every segment added: the reported prior std is the marginal one, and the errors stay within their error
    bars (the scale prior only adds prior freedom)."""
    base = load_model("arm7")
    sim = simulate(base, SimOptions(duration=10.0, rate=50.0, seed=2))
    model = with_prior_stds(base, scale_std={"*": 0.05})
    res = estimate(model, sim.recording)
    params = res.summary["parameters"]
    p = _params(model)
    for i, name in enumerate(p.names):
        assert params[name]["prior_std"] == pytest.approx(p.prior_std[i])
    assert any(params[n]["prior_std"] > s * 1.01 for n, s in zip(p.names, p.std))
    late = sim.time >= 5.0
    ratios = []
    for name in p.names:
        e = res.value(name) - sim.truth[:, sim.truth_columns.index(name)]
        ratios.append(np.sqrt(np.mean((e / res.std(name))[late] ** 2)))
    assert np.sqrt(np.mean(np.square(ratios))) < 2.0, dict(zip(p.names, np.round(ratios, 2)))


def test_scale_std_in_a_spec_and_in_a_config(tmp_path):
    base = load_model("arm7")
    raw = dict(base.raw)
    raw["segments"] = [dict(s, scale_std=0.2) if s["name"] == "forearm" else s for s in raw["segments"]]
    assert load_model(raw).body.segments[base.body.segment_index("forearm")].scale_std == 0.2
    bad = dict(raw, segments=[dict(s, scale_std=-1) for s in raw["segments"]])
    with pytest.raises(SpecError, match="scale_std: must be >= 0"):
        load_model(bad)
    with pytest.raises(SpecError, match="'nope' matches no segment"):
        with_prior_stds(base, scale_std={"nope": 0.1})
    with pytest.raises(SpecError, match=r"must be a number >= 0 \(relative\)"):
        with_prior_stds(base, scale_std={"*": "big"})


def test_a_knee_placed_by_its_joints_translation_scales_with_the_femur():
    """OpenSim's gait2354 knee has a zero offset in the femur: its spline translation puts the tibia's origin
    0.4 m down the femur. Scaling the femur must move the knee as OpenSim's scaling does (that translation, not
    the zero offset, is what the scale multiplies); the talus offset (0, -0.43, 0) scales with the tibia."""
    from pathlib import Path

    osim = Path(__file__).resolve().parents[2] / "shared" / "data" / "gait2354_walk" / "gait2354_simbody.osim"
    if not osim.is_file():
        pytest.skip(f"shared test data not available: {osim}")
    from kinefuse.model.kinematics import forward

    base = load_model(str(osim))
    model = with_prior_stds(base, scale_std={"femur_r": 0.1, "tibia_r": 0.1})
    p = _params(model)
    body = model.body
    zero = np.zeros(body.ncoords)
    kin = forward(body, zero, zero, zero)
    cov = p.factor @ p.factor.T
    for child, parent in (("tibia_r", "femur_r"), ("talus_r", "tibia_r")):
        j, k = body.segment_index(child), body.segment_index(parent)
        centre = kin.R[k].T @ (kin.p[j] - kin.p[k])
        idx = [p.names.index(f"{child}.offset.{c}") for c in "xyz"]
        np.testing.assert_allclose(cov[np.ix_(idx, idx)], np.diag(p.std[idx] ** 2) + 0.01 * np.outer(centre, centre),
                                   atol=1e-15)
    knee = kin.R[body.segment_index("femur_r")].T @ (kin.p[body.segment_index("tibia_r")]
                                                     - kin.p[body.segment_index("femur_r")])
    assert np.allclose(body.segments[body.segment_index("tibia_r")].offset, 0.0) and knee[1] < -0.35
    # the femur's length in the generic model, 395.8 mm hip to knee (OpenSim's own kinematics agree with
    # kinefuse's to 1e-14 m, tests/test_osim_model.py), is what a 10 % scale moves the knee by
    i = p.names.index("tibia_r.offset.y")
    assert np.sqrt(cov[i, i] - p.std[i] ** 2) == pytest.approx(0.1 * 0.3958, abs=2e-4)
