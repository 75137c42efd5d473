"""The ``[priors]`` table of a ``--config`` file: placement and offset prior stds by name pattern, for any model
(the way to say which markers of an imported OpenSim model are trusted landmarks)."""

from __future__ import annotations

import numpy as np
import pytest

from kinefuse.api import estimate, load_model
from kinefuse.model.spec import SpecError
from kinefuse.sensors.registry import with_prior_stds
from kinefuse.sim.simulate import SimOptions, simulate


def _std(model, sensor: str) -> np.ndarray:
    s = model.sensor(sensor)
    return s.std[[s.param_names.index(f"position.{c}") for c in "xyz"]]


def test_patterns_set_the_placement_and_offset_stds_later_ones_winning():
    base = load_model("arm7")
    markers = [s.name for s in base.sensors if "position.x" in s.param_names]
    assert len(markers) >= 2
    first = markers[0]
    new = with_prior_stds(base, {"*": 0.05, first: 0.004}, {"*": 0.0, base.body.segment_names[-1]: 0.01})
    np.testing.assert_array_equal(_std(new, first), 0.004)
    for name in markers[1:]:
        np.testing.assert_array_equal(_std(new, name), 0.05)
    offs = {seg.name: seg.offset_std for seg in new.body.segments}
    assert np.all(offs[base.body.segment_names[-1]] == 0.01)
    assert all(np.all(v == 0.0) for k, v in offs.items() if k != base.body.segment_names[-1])
    # the original is untouched (a new model)
    assert not np.all(_std(base, first) == 0.004)


@pytest.mark.parametrize("positions, offsets, message", [
    ({"no_such_*": 0.01}, None, "'no_such_*' matches no sensor"),
    (None, {"nope": 0.01}, "'nope' matches no segment"),
    ({"*": -1.0}, None, "must be a number >= 0"),
    ({"*": "big"}, None, "must be a number >= 0"),
    ({"*": float("nan")}, None, "must be a number >= 0"),
])
def test_bad_patterns_and_values_are_one_line_errors(positions, offsets, message):
    with pytest.raises(SpecError) as e:
        with_prior_stds(load_model("arm7"), positions, offsets, "cfg.toml: priors")
    assert message in str(e.value)
    assert "\n" not in str(e.value) and str(e.value).startswith("cfg.toml: priors.")


def test_a_sensor_without_a_placement_is_refused():
    spec = {"model": {"name": "g"},
            "segments": [{"name": "a", "parent": "world", "joint": "hinge", "axis": [0, 0, 1], "coords": ["q"]}],
            "sensors": [{"name": "gon", "type": "goniometer", "joint": "a", "coord": "q", "noise": 0.01}]}
    with pytest.raises(SpecError, match="'gon', which has no placement"):
        with_prior_stds(load_model(spec), {"g*": 0.01})


@pytest.fixture(scope="module")
def arm_recording():
    return simulate(load_model("arm7"), SimOptions(duration=1.0, rate=50.0, seed=3)).recording


def test_estimate_reads_the_priors_table_of_the_config(arm_recording, tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text('[estimation]\nmax_iterations = 5\n[priors.position_std]\n"*" = 0.001\n')
    model = load_model("arm7")
    res = estimate(model, arm_recording, config=cfg)
    name = next(s.name for s in model.sensors if "position.x" in s.param_names and np.all(_std(model, s.name) > 0.01))
    np.testing.assert_array_equal(_std(res.model, name), 0.001)
    # the estimate starts from that prior: the first frame's std cannot exceed it
    assert res.std(f"{name}.position.x")[0] <= 0.001 + 1e-12
    plain = estimate(model, arm_recording)
    assert plain.std(f"{name}.position.x")[0] > 0.002


@pytest.mark.parametrize("text, message", [
    ("priors = 3\n", "priors: must be a table"),
    ("[priors]\nmarker_std = 0.01\n", "unknown key(s) marker_std"),
    ("[priors]\nposition_std = 0.01\n", "priors.position_std: must be a table"),
])
def test_a_bad_priors_table_is_a_one_line_error(arm_recording, tmp_path, text, message):
    cfg = tmp_path / "c.toml"
    cfg.write_text(text)
    with pytest.raises(SpecError) as e:
        estimate("arm7", arm_recording, config=cfg)
    assert message in str(e.value)
    assert str(e.value).startswith(str(cfg)) and "\n" not in str(e.value)


@pytest.mark.parametrize("value, ok", [(0, True), (1e-300, True), (0.5, True), (1, False), (-1e-3, False)])
def test_outlier_probability_zero_is_no_gate_and_one_is_refused(value, ok):
    from kinefuse.estimation.options import parse_options

    if ok:
        assert parse_options({"outlier_probability": value}, "c.toml").outlier_probability == value
    else:
        with pytest.raises(SpecError, match="c.toml: estimation.outlier_probability"):
            parse_options({"outlier_probability": value}, "c.toml")

