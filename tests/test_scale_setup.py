"""OpenSim scale setups (``--scale-setup FILE``, :func:`kinefuse.io.ik_setup.read_scale_setup`): the static trial
is fitted with the marker placer's tasks, as OpenSim places its markers, and what those tasks determine reaches
the movement trial.

The point of the placer's coordinate tasks: a marker cluster turned about a joint's axis, together with that
joint's angle, leaves every marker reading unchanged, so the markers alone cannot say where the joint's zero is
(kinefuse holds such a combination at its prior). OpenSim's marker placer settles it by a rule for the static
pose (gait2354's ``lumbar_extension = 0``). The synthetic test below is that case on a two-segment leg: the
shank's markers are placed 8 deg about the knee axis from where the model's prior puts them; the movement trial
alone reports the knee 8 deg off, the static trial with the placer's ``knee = 0`` task recovers it.
"""

from __future__ import annotations

import copy
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import tomli_w

from kinefuse.api import estimate
from kinefuse.estimation.filter import build_layout
from kinefuse.estimation.layout import carry_parameters
from kinefuse.estimation.options import EstimationOptions
from kinefuse.io.ik_setup import CoordinateTask, IKSetup, read_scale_setup, static_model
from kinefuse.io.recording import Recording, write_csv
from kinefuse.model.kinematics import forward
from kinefuse.model.spec import SpecError, parse_spec
from kinefuse.sensors.registry import build_model
from kinefuse.sim.simulate import SimOptions, simulate

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
G = "gait2354_walk"
KNEE_TURN = np.radians(8.0)  # where the shank's markers really are: turned by this about the knee axis (y)


def shared(*parts: str) -> Path:
    path = DATA.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"shared data not available: {path}")
    return path


def leg_spec(turn: float = 0.0) -> dict:
    """A thigh (free, three markers known exactly) and a shank on a knee hinge about y with three markers of
    2 cm placement prior; ``turn``: the shank markers' positions turned by this angle about the knee axis."""
    c, s = np.cos(turn), np.sin(turn)
    Ry = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    thigh = [[0.05, 0.0, -0.1], [-0.05, 0.03, -0.2], [0.0, -0.05, -0.35]]
    shank = [[0.04, 0.0, -0.1], [0.0, 0.045, -0.25], [-0.04, -0.01, -0.38]]
    sensors = [{"name": f"T{i}", "type": "marker", "segment": "thigh", "position": p, "position_std": 0.0,
                "noise": 0.002} for i, p in enumerate(thigh)]
    sensors += [{"name": f"S{i}", "type": "marker", "segment": "shank", "position": list(Ry @ p),
                 "position_std": 0.02, "noise": 0.002} for i, p in enumerate(shank)]
    return {
        "model": {"name": "leg"},
        "segments": [
            {"name": "thigh", "parent": "world", "joint": "free", "offset": [0.0, 0.0, 1.0], "offset_std": 0.0,
             "initial": [0.0] * 6, "initial_std": [0.1, 0.1, 0.1, 0.2, 0.2, 0.2],
             "range": [[-0.1, 0.1], [-0.1, 0.1], [-0.1, 0.1], [-0.3, 0.3], [-0.3, 0.3], [-0.3, 0.3]]},
            {"name": "shank", "parent": "thigh", "joint": "hinge", "axis": [0.0, 1.0, 0.0], "coords": ["knee"],
             "offset": [0.0, 0.0, -0.42], "offset_std": 0.0, "initial": 0.3, "initial_std": 0.5,
             "range": [[0.0, 1.2]]},
        ],
        "sensors": sensors,
    }


def leg_model(turn: float = 0.0):
    return build_model(parse_spec(leg_spec(turn), source="leg.toml"))


SCALE_XML = """<?xml version="1.0" encoding="UTF-8"?>
<OpenSimDocument Version="40000">
  <ScaleTool name="subject">
    <GenericModelMaker><model_file>generic.osim</model_file><marker_set_file>markers.xml</marker_set_file>
    </GenericModelMaker>
    <ModelScaler><apply>true</apply><marker_file>static_for_scaling.trc</marker_file></ModelScaler>
    <MarkerPlacer>
      <apply>true</apply>
      <IKTaskSet><objects>
        {markers}
        <IKCoordinateTask name="knee"><apply>true</apply><weight>1000</weight>
          <value_type>manual_value</value_type><value>0</value></IKCoordinateTask>
      </objects></IKTaskSet>
      {marker_file}
      <time_range> {time_range} </time_range>
    </MarkerPlacer>
  </ScaleTool>
</OpenSimDocument>
"""


def write_scale_setup(path: Path, weights: dict[str, float], marker_file: str | None = "static.trc",
                      time_range: str = "1 1.01") -> Path:
    tasks = "".join(f'<IKMarkerTask name="{m}"><apply>true</apply><weight>{w}</weight></IKMarkerTask>'
                    for m, w in weights.items())
    path.write_text(SCALE_XML.format(markers=tasks, marker_file="" if marker_file is None
                                     else f"<marker_file>{marker_file}</marker_file>", time_range=time_range))
    return path


def test_a_scale_setup_reads_with_its_files_beside_it(tmp_path):
    s = read_scale_setup(write_scale_setup(tmp_path / "Setup_Scale.xml", {"R.ASIS": 1000, "T0": 0}))
    assert s.placer.marker_weights == {"R_ASIS": 1000.0, "T0": 0.0}  # OpenSim's labels as kinefuse names
    assert s.placer.coordinate_tasks == {"knee": CoordinateTask(1000.0, "manual_value", 0.0)}
    assert s.static_file == tmp_path / "static.trc"  # the placer's marker_file, relative to the setup's folder
    assert s.marker_set_file == tmp_path / "markers.xml"
    assert s.placer.time_range == (1.0, 1.01) and s.placer_applied
    assert s.model_file == tmp_path / "generic.osim"
    # without the placer's own marker_file, the scaler's
    s2 = read_scale_setup(write_scale_setup(tmp_path / "b.xml", {"T0": 1}, marker_file=None))
    assert s2.static_file == tmp_path / "static_for_scaling.trc"


def test_the_shared_gait2354_scale_setup_reads():
    s = read_scale_setup(shared(G, "subject01_Setup_Scale.xml"))
    assert s.static_file == shared(G, "subject01_static.trc")
    assert s.marker_set_file == shared(G, "gait2354_Scale_MarkerSet.xml")
    w = s.placer.marker_weights
    assert len(w) == 39 and w["R_ASIS"] == 1000 and w["R_Toe_Tip"] == 1000 and w["R_Thigh_Upper"] == 1
    assert s.placer.coordinate_tasks["lumbar_extension"] == CoordinateTask(1000.0, "manual_value", 0.0)
    assert s.placer.coordinate_tasks["subtalar_angle_r"].value_type == "default_value"


def test_files_that_are_not_scale_setups_are_refused_in_one_line(tmp_path):
    ik = tmp_path / "Setup_IK.xml"
    ik.write_text("<OpenSimDocument><InverseKinematicsTool><IKTaskSet><objects/></IKTaskSet>"
                  "</InverseKinematicsTool></OpenSimDocument>")
    with pytest.raises(SpecError, match=r"Setup_IK.xml: no ScaleTool"):
        read_scale_setup(ik)
    nop = tmp_path / "noplacer.xml"
    nop.write_text("<OpenSimDocument><ScaleTool><ModelScaler/></ScaleTool></OpenSimDocument>")
    with pytest.raises(SpecError, match=r"noplacer.xml: the ScaleTool has no MarkerPlacer"):
        read_scale_setup(nop)
    with pytest.raises(SpecError, match=r"missing.xml: no such file"):
        read_scale_setup(tmp_path / "missing.xml")
    # no marker_file anywhere and no static trial given
    bare = write_scale_setup(tmp_path / "bare.xml", {"T0": 1}, marker_file=None)
    bare.write_text(bare.read_text().replace("<marker_file>static_for_scaling.trc</marker_file>", ""))
    with pytest.raises(SpecError, match=r"bare.xml: the marker placer names no marker_file"):
        estimate(leg_model(), Recording(np.zeros(1) + 0.0, ["T0.x"], np.zeros((1, 1))), scale_setup=bare)


def test_the_static_model_keeps_the_movement_models_sensors_in_order():
    model = leg_model()
    placer = IKSetup("placer", {"T0": 1000.0, "T1": 1.0, "S0": 4.0, "S1": 1.0, "S2": 1.0},
                     {"knee": CoordinateTask(100.0, "manual_value", 0.1),
                      "hip": CoordinateTask(1.0, "default_value", 0.0)},
                     None, None, None)
    sm, readings, unused, notes = static_model(model, placer, scale=0.01)
    names = [s.name for s in model.sensors]
    assert [s.name for s in sm.sensors] == names + ["knee_task"]  # the placer's task after the model's sensors
    noise = {s.name: float(s.noise[0]) for s in sm.sensors}
    assert noise["T0"] == pytest.approx(0.01 / np.sqrt(1000)) and noise["S0"] == pytest.approx(0.005)
    assert noise["knee_task"] == pytest.approx(0.001)
    assert readings == {"knee_task.angle": 0.1}
    assert unused == {"T2"}  # no placer task: no reading in the static trial
    assert any("T2" in n for n in notes) and any("hip" in n for n in notes)  # 'hip' is no coordinate of the leg
    # the parameters are the movement model's, in the same order
    opts = EstimationOptions()
    names = build_layout(model.body, model.sensors, opts).params.names
    assert build_layout(sm.body, sm.sensors, opts).params.names == names


def test_carrying_parameters_into_a_layout_that_holds_more_keeps_every_value():
    """The static layout (with the knee task) estimates the knee-axis turn of the shank markers; the movement
    layout (markers only) holds it. Carried over, the parameters are the static's to the last bit of rounding:
    the held part sits in the movement layout's prior mean, the rest in its β."""
    model = leg_model()
    placer = IKSetup("placer", {n: 1.0 for n in ("T0", "T1", "T2", "S0", "S1", "S2")},
                     {"knee": CoordinateTask(1000.0, "manual_value", 0.0)}, None, None, None)
    sm, *_ = static_model(model, placer)
    opts = EstimationOptions()
    src, dst = build_layout(sm.body, sm.sensors, opts), build_layout(model.body, model.sensors, opts)
    assert dst.G.shape[1] == src.G.shape[1] + 1  # the knee task determines one combination more
    rng = np.random.default_rng(4)
    beta = rng.normal(size=src.nparams)
    A = rng.normal(size=(src.nparams, src.nparams))
    P = A @ A.T / src.nparams
    moved, b2, P2 = carry_parameters(src, beta, P, dst)
    np.testing.assert_allclose(moved.parameters(b2), src.parameters(beta), atol=1e-13)
    np.testing.assert_allclose(dst.parameters(b2) - dst.params.mean, dst.T @ b2, atol=1e-15)  # dst itself unchanged
    # the covariance, whitened Σ = N P Nᵀ + G Gᵀ in src: its blocks on dst's estimated and held directions
    # (the correlation between the two is what is left out)
    L = dst.params.whiten(np.eye(len(dst.params.names)))  # whitened -> parameters
    S = src.N @ P @ src.N.T + src.G @ src.G.T
    Pn, Pg = dst.N @ dst.N.T, dst.G @ dst.G.T
    np.testing.assert_allclose(moved.T @ P2 @ moved.T.T, L @ Pn @ S @ Pn @ L.T, atol=1e-15)
    np.testing.assert_allclose(moved.T_alpha @ moved.T_alpha.T, L @ Pg @ S @ Pg @ L.T, atol=1e-15)
    # the same layout: nothing moves
    same, b3, P3 = carry_parameters(dst, b2, P2, dst)
    assert same is dst and b3 is b2 and P3 is P2
    with pytest.raises(ValueError, match="different parameters"):
        carry_parameters(build_layout(leg_model(0.1).body, leg_model(0.1).sensors, opts), b2, P2, dst)


@pytest.fixture(scope="module")
def leg_trials(tmp_path_factory):
    """The movement trial (6 s at 50 Hz) and a static trial (2 s, knee straight), both of the leg whose shank
    markers are turned by KNEE_TURN from the model's prior; a scale setup whose placer says knee = 0."""
    true = leg_model(KNEE_TURN)
    sim = simulate(true, SimOptions(duration=6.0, rate=50.0, seed=2, miscalibrate=False))
    body, T = true.body, 100
    q = np.tile(sim.q[0], (T, 1))
    q[:, body.coord_index("shank.knee")] = 0.0
    z = np.zeros_like(q)
    kin = forward(body, q, z, z)
    rng = np.random.default_rng(5)
    cols, vals = [], []
    for s in true.sensors:
        pred = s.predict(body, kin, np.broadcast_to(s.mean, (T, len(s.mean))))
        vals.append(s.add_noise(pred, rng.normal(size=(T, s.tangent_dim)) * s.noise))
        cols += list(s.columns)
    static = Recording(np.arange(T) / 50.0, cols, np.concatenate(vals, 1), "static trial")
    setup = write_scale_setup(tmp_path_factory.mktemp("scale") / "Setup_Scale.xml",
                              {n: 1.0 for n in ("T0", "T1", "T2", "S0", "S1", "S2")})
    knee = sim.truth[:, sim.truth_columns.index("shank.knee")]
    return sim, static, setup, knee


def test_the_setups_static_file_is_read_within_its_time_range(leg_trials, tmp_path):
    sim, static, _, _ = leg_trials
    write_csv(tmp_path / "static.csv", static.time, static.columns, static.values)  # 0 to 1.98 s
    weights = {n: 1.0 for n in ("T0", "T1", "T2", "S0", "S1", "S2")}
    setup = write_scale_setup(tmp_path / "Setup_Scale.xml", weights, "static.csv", time_range="0.5 1.0")
    res = estimate(leg_model(), sim.recording, scale_setup=setup)
    assert any("static.csv" in n and "(26 frames" in n for n in res.notes), res.notes  # 0.50, 0.52, ..., 1.00 s
    late = write_scale_setup(tmp_path / "late.xml", weights, "static.csv", time_range="5 6")
    with pytest.raises(SpecError, match=r"late.xml: time_range 5 6 holds no frame of .*static.csv"):
        estimate(leg_model(), sim.recording, scale_setup=late)


def _knee_error(res, knee) -> float:
    late = res.time >= 1.0
    return float(np.degrees(np.sqrt(np.mean((res.value("shank.knee") - knee)[late] ** 2))))


def test_the_placers_coordinate_task_settles_what_the_markers_cannot(leg_trials):
    sim, static, setup, knee = leg_trials
    model = leg_model()  # the prior: the shank markers where they are not
    without = _knee_error(estimate(model, sim.recording, static=static), knee)
    res = estimate(model, sim.recording, static=static, scale_setup=setup)
    with_placer = _knee_error(res, knee)
    assert abs(without - np.degrees(KNEE_TURN)) < 1.5, without  # held at the prior: the turn shows in the knee
    assert with_placer < 1.0, with_placer
    late = res.time >= 1.0
    z = (res.value("shank.knee") - knee)[late] / res.std("shank.knee")[late]
    assert 0.5 < np.sqrt(np.mean(z**2)) < 1.5  # the static's uncertainty of the turn in the knee's error bars
    # the shank markers' turn is the static's estimate: S2 sits where the true (turned) model has it
    true = {s.name: s.mean for s in leg_model(KNEE_TURN).sensors}
    est = np.array([res.value(f"S2.position.{c}")[-1] for c in "xyz"])
    assert np.linalg.norm(est - true["S2"]) < 0.004, est - true["S2"]
    assert any("calibration from the static trial" in n for n in res.notes)
    assert not any("the setup is for the generic model" in n for n in res.notes)  # (a loaded Model: no name)
    assert any("the static trial determines 1 (their std" in w for w in res.summary["warnings"])


def _against_opensim(res) -> tuple[dict[str, float], float, float]:
    """RMS difference from OpenSim's IK of every coordinate OpenSim solved (deg), kinefuse's mean marker error
    over the markers OpenSim's IK used, and OpenSim's own (m), as ``bench/accuracy_opensim.py`` has them."""
    from kinefuse.analysis.markers import marker_error_rms
    from kinefuse.io.ik_setup import read_ik_setup
    from kinefuse.io.markers import label_to_name
    from kinefuse.io.sto import read_sto

    ref = read_sto(shared(G, "subject01_walk1_ik_osim46.mot"))
    win = (res.time >= ref.time[0] - 1e-9) & (res.time <= ref.time[-1] + 1e-9)
    diff = {}
    for col in ref.columns:
        names = [n for n in res.names if n.endswith("." + col) and n.count(".") == 1]
        if names and not col.endswith(("_tx", "_ty", "_tz")):
            d = res.value(names[0])[win] - np.radians(ref.column(col))
            diff[col] = float(np.degrees(np.sqrt(np.mean(d**2))))
    used = [label_to_name(m) for m, w in read_ik_setup(shared(G, "subject01_Setup_IK.xml")).marker_weights.items()
            if w > 0]
    _, errors = res.marker_errors(shared(G, "subject01_walk1.trc"), used)
    theirs = read_sto(shared(G, "subject01_walk1_ik_marker_errors.sto")).column("marker_error_RMS")
    return diff, float(np.mean(marker_error_rms(errors[win]))), float(np.mean(theirs))


FLEXIONS = ("hip_flexion_r", "hip_flexion_l", "knee_angle_r", "knee_angle_l", "ankle_angle_r", "ankle_angle_l")
CONFIG = Path(__file__).resolve().parents[1] / "docs" / "configs" / "gait2354_generic.toml"


def test_gait2354_generic_with_the_scale_setup():
    """Issue 4, item 5b, with OpenSim's own scale setup: its marker set, static trial (the one frame of the
    placer's time range) and placer tasks come from the setup file; the static's lumbar_extension = 0 reaches the
    walk, and the config's ``static_weight = 100`` keeps the static's calibration against the walk's repeating
    errors. Measured (2026-12-15, filter, docs/configs/gait2354_generic.toml), RMS difference from OpenSim's IK on
    its scaled model: hip flexion 1.21 / 1.96 deg, knee 1.80 / 1.87, ankle 2.61 / 2.43 (with ``static_weight =
    1``: 1.82 / 2.03, 2.72 / 3.81, 2.94 / 3.28), lumbar extension, bending 1.64, 3.15 deg; marker errors 15.52 mm
    (6.99 with weight 1), OpenSim's 21.94 mm."""
    res = estimate(shared(G, "gait2354_simbody.osim"), shared(G, "subject01_walk1.trc"),
                   ik_setup=shared(G, "subject01_Setup_IK.xml"), scale_setup=shared(G, "subject01_Setup_Scale.xml"),
                   config=CONFIG)
    assert len([s for s in res.model.sensors if s.kind == "marker"]) == 39  # the setup's marker set was added
    assert any("subject01_static.trc" in n and "(1 frame," in n for n in res.notes)  # 1.00-1.01 s of it
    assert any("its information counted 100 times" in n for n in res.notes)
    assert not any("the setup is for the generic model" in n for n in res.notes)  # gait2354_simbody.osim itself
    diff, ours, theirs = _against_opensim(res)
    assert max(diff[c] for c in FLEXIONS) < 3.0, {c: diff[c] for c in FLEXIONS}
    assert diff["lumbar_extension"] < 2.5 and diff["lumbar_bending"] < 4.0
    assert ours < theirs, (ours, theirs)


def test_gait2354_generic_with_the_static_trial():
    """Issue 4, item 5b, as the issue words it: the generic model, ``--static`` (the whole static trial, every
    marker, by the smoother) and ``--marker-set``, no scale setup. Measured (2026-12-15, filter): hip flexion 2.27
    / 1.53 deg, knee 2.04 / 1.81, ankle 2.57 / 2.45 (with ``static_weight = 1``: 3.05 / 3.43, 2.79 / 3.45, 2.59 /
    3.33); marker errors 16.13 mm (10.98), OpenSim's 21.94. The lumbar extension is 7.2 deg off: without the scale
    setup's ``lumbar_extension = 0`` rule for the static pose, the markers cannot tell the torso markers' turn
    about the lumbar joint from the lumbar angle."""
    res = estimate(shared(G, "gait2354_simbody.osim"), shared(G, "subject01_walk1.trc"),
                   ik_setup=shared(G, "subject01_Setup_IK.xml"), static=shared(G, "subject01_static.trc"),
                   marker_set=shared(G, "gait2354_Scale_MarkerSet.xml"), config=CONFIG)
    diff, ours, theirs = _against_opensim(res)
    assert max(diff[c] for c in FLEXIONS) < 3.0, {c: diff[c] for c in FLEXIONS}
    assert ours < theirs, (ours, theirs)


def test_cli_scale_setup_errors_in_one_line(tmp_path):
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1")
    bad = tmp_path / "scale.xml"
    bad.write_text("<OpenSimDocument><ScaleTool/></OpenSimDocument>")
    rec = tmp_path / "rec.csv"
    rec.write_text("time,T0.x,T0.y,T0.z\n0,0,0,1\n")
    spec = tmp_path / "leg.toml"
    spec.write_text(tomli_w.dumps(copy.deepcopy(leg_spec())))
    p = subprocess.run([sys.executable, "-m", "kinefuse", "estimate", str(spec), str(rec), "--scale-setup", str(bad),
                        "--out", str(tmp_path / "out")], capture_output=True, text=True, env=env)
    assert p.returncode == 2, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "scale.xml: the ScaleTool has no MarkerPlacer" in lines[0], p.stderr


def test_a_setup_for_another_model_is_noted(leg_trials, tmp_path):
    sim, static, setup, _ = leg_trials
    spec = tmp_path / "my_leg.toml"
    spec.write_text(tomli_w.dumps(leg_spec()))
    res = estimate(spec, sim.recording, static=static, scale_setup=setup)
    assert any("the setup is for the generic model generic.osim, not my_leg.toml" in n for n in res.notes), res.notes
