"""``relinearise = L`` (an experimental filter option): every L frames the filter relinearises the block of frames
since the last time, by one Gauss-Newton step of the block's MAP problem (the Rauch-Tung-Striebel means over
its own pass give the block's smoothed trajectory; a forward pass with every frame's readings linearised there
gives the new state), and goes on from there.

Why: each frame's information about the calibration is taken at that frame's prediction, and early in a trial
those predictions are far off; the filter then ends overconfident (the smoother, which relinearises every frame
at one trajectory, is not). Measured (2026-12-14) on clean simulated arm7 (8 s at 50 Hz, seed 6), RMS over the
parameters of error/std at 1 / 2 / 4 / 8 s: 3.38 / 3.67 / 3.30 / 2.46 without, 1.26 / 1.73 / 1.34 / 0.92 with
``relinearise = 10``; ``hand.rz`` error/std -5.70 / -4.48 / -3.75 / -4.48 without, -1.27 / -0.73 / -0.58 / -1.62
with it, at 1.5 times the filter's time.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from kinefuse.estimation.filter import run_filter
from kinefuse.estimation.options import EstimationOptions, parse_options
from kinefuse.model.spec import SpecError, parse_spec
from kinefuse.sensors import load_model
from kinefuse.sensors.registry import build_model
from kinefuse.sim.simulate import SimOptions, simulate


def slider_model():
    """A body whose readings are linear in the whole state: a base that translates (x, y, z), a slider on it along
    (1, 1, 0) at an estimated offset, markers of estimated placement on both (no rotation anywhere)."""
    axes = ([1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0])
    markers = [("B0", "base", [0.05, 0.0, 0.0]), ("B1", "base", [0.0, 0.06, 0.02]), ("B2", "base", [0.0, 0.0, 0.1]),
               ("A0", "arm", [0.03, 0.0, 0.0]), ("A1", "arm", [0.0, 0.04, 0.0])]
    spec = {
        "model": {"name": "sliders"},
        "segments": [
            {"name": "base", "parent": "world", "joint": "custom", "coords": ["x", "y", "z"],
             "drives": [{"kind": "translation", "axis": a, "coord": c} for a, c in zip(axes, "xyz")],
             "offset": [0.0, 0.0, 1.0], "offset_std": 0.0, "initial": [0.0, 0.0, 0.0],
             "initial_std": [0.1, 0.1, 0.1], "range": [[-0.5, 0.5]] * 3},
            {"name": "arm", "parent": "base", "joint": "custom", "coords": ["s"],
             "drives": [{"kind": "translation", "axis": [1.0, 1.0, 0.0], "coord": "s"}],
             "offset": [0.1, 0.0, -0.2], "offset_std": 0.02, "initial": 0.0, "initial_std": 0.1,
             "range": [[-0.3, 0.3]]},
        ],
        "sensors": [{"name": n, "type": "marker", "segment": seg, "position": p, "position_std": 0.01,
                     "noise": 0.003} for n, seg, p in markers],
    }
    return build_model(parse_spec(spec, source="sliders.toml"))


def _run(model, sim, **options):
    rd = [sim.recording.values[:, [sim.recording.columns.index(c) for c in s.columns]] for s in model.sensors]
    return run_filter(model.body, model.sensors, sim.time, rd, EstimationOptions(**options))


def test_on_a_linear_model_relinearising_changes_nothing():
    """With readings linear in the state every linearisation is the same, so the relinearised state is the filter's
    (which is then the Kalman filter): the estimates and stds agree to far below their stds."""
    model = slider_model()
    sim = simulate(model, SimOptions(duration=2.0, rate=50.0, seed=3))
    plain = _run(model, sim, outlier_probability=0.0)
    assert plain.started_frame == 0 and plain.layout.nparams > 0
    # with a lag: the state each block ends at is kept, and the filter's state is the lag's end; a frame dropped
    # or counted twice in that bookkeeping would change the stds. A lag longer than the block too.
    for lag in (0, 3, 11):
        relin = _run(model, sim, outlier_probability=0.0, relinearise=7, relinearise_lag=lag)
        np.testing.assert_allclose(relin.std, plain.std, rtol=1e-6)
        assert np.max(np.abs(relin.mean - plain.mean) / plain.std) < 1e-5
        np.testing.assert_allclose(relin.final[1], plain.final[1], rtol=1e-6, atol=1e-15)


def test_on_a_linear_model_the_chord_step_changes_nothing_and_is_taken(monkeypatch):
    """``relinearise_step = "chord"``: on readings linear in the state the chord step's Hessian is the true one, so
    the step is the block's MAP, which the filter already has: the estimates and stds are the filter's, and every
    block takes the chord step (none falls back to the Kalman pass)."""
    from kinefuse.estimation import smoother

    model = slider_model()
    sim = simulate(model, SimOptions(duration=2.0, rate=50.0, seed=3))
    plain = _run(model, sim, outlier_probability=0.0)
    steps = []
    chord_step = smoother._chord_step
    monkeypatch.setattr(smoother, "_chord_step", lambda *a: steps.append(chord_step(*a)) or steps[-1])
    for lag in (0, 3, 11):
        relin = _run(model, sim, outlier_probability=0.0, relinearise=7, relinearise_lag=lag,
                     relinearise_step="chord")
        np.testing.assert_allclose(relin.std, plain.std, rtol=1e-6)
        assert np.max(np.abs(relin.mean - plain.mean) / plain.std) < 1e-5
        np.testing.assert_allclose(relin.final[1], plain.final[1], rtol=1e-6, atol=1e-15)
    assert len(steps) > 20 and all(step is not None for step in steps)


def test_the_chord_step_falls_back_to_the_kalman_pass_where_it_would_overshoot(monkeypatch):
    """Simulated fullbody, 4 s at 60 Hz, blocks of 25 with a lag of 25 relinearised by chord steps: in the first
    blocks the filter's linearisation is still far off and the chord steps overshoot (without the fallback
    ``forearm_r.offset.z`` ends 224 mm off, measured 2026-12-15); with it (a block whose step moves its last state
    more than CHORD_FALLBACK of the filter's stds takes the Kalman pass) it ends 1.9 mm off."""
    from kinefuse.estimation import smoother

    model = load_model("fullbody")
    sim = simulate(model, SimOptions(duration=4.0, rate=60.0, seed=1))
    name = "forearm_r.offset.z"
    truth = sim.truth[:, sim.truth_columns.index(name)]
    late = sim.time >= 2.0
    err = {}
    for fallback in (np.inf, smoother.CHORD_FALLBACK):
        monkeypatch.setattr(smoother, "CHORD_FALLBACK", fallback)
        out = _run(model, sim, relinearise=25, relinearise_lag=25, relinearise_step="chord")
        err[fallback] = np.max(np.abs(out.mean[:, out.names.index(name)] - truth)[late])
    assert err[np.inf] > 0.1 and err[smoother.CHORD_FALLBACK] < 0.01, err


def test_the_arm_starts_honest_with_relinearising():
    """Clean arm7, seed 6: without it the parameters' error/std is about 3.5 at 1-2 s; with ``relinearise = 10``
    below 2, and no worse at the end."""
    model = load_model("arm7")
    sim = simulate(model, SimOptions(duration=8.0, rate=50.0, seed=6))

    def z_rms(out, t):
        k = min(int(np.searchsorted(sim.time, t - 1e-9)), len(sim.time) - 1)
        idx = [out.names.index(n) for n in names]
        truth = np.array([sim.truth[k, sim.truth_columns.index(n)] for n in names])
        return float(np.sqrt(np.mean(((out.mean[k, idx] - truth) / out.std[k, idx]) ** 2)))

    plain, relin = _run(model, sim), _run(model, sim, relinearise=10)
    names = plain.layout.params.names  # every parameter: offsets, placements, rotations
    assert min(z_rms(plain, 1.0), z_rms(plain, 2.0)) > 3.0  # measured 3.38, 3.67
    assert max(z_rms(relin, 1.0), z_rms(relin, 2.0)) < 2.0  # measured 1.26, 1.73
    assert z_rms(relin, 8.0) < 1.5  # measured 0.92 (without: 2.46)


def test_frames_before_the_calibration_starts_are_not_relinearised():
    """The hand's sensor is missing for the first 30 frames, so no frame determines every coordinate until frame 30
    and the parameters wait; those frames (with the consider step, not the parameters' own) are the plain
    filter's, bit for bit, and relinearising starts after."""
    model = load_model("arm7")
    sim = simulate(model, SimOptions(duration=2.0, rate=50.0, seed=2))
    values = sim.recording.values.copy()
    hand = [i for i, c in enumerate(sim.recording.columns) if c.startswith("hand_pose.")]
    values[:30, hand] = np.nan
    sim = replace(sim, recording=replace(sim.recording, values=values))
    plain, relin = _run(model, sim), _run(model, sim, relinearise=5)
    assert plain.started_frame == relin.started_frame == 30
    np.testing.assert_array_equal(relin.mean[:30], plain.mean[:30])
    np.testing.assert_array_equal(relin.std[:30], plain.std[:30])
    assert np.max(np.abs(relin.mean[40:] - plain.mean[40:])) > 0  # relinearised from the first whole block after


def test_a_lag_brings_the_hand_levers_drift_to_the_smoothers():
    """The one-marker hand of bench/models/hand_lever.toml (20 s at 60 Hz, no miscalibration, 5 mm noise): its
    wrist centre ``hand.offset.z`` is told from the marker's lever only by the curvature of the wrist's motion,
    and drifts. Measured (2026-12-15; seeds 1, 2): ``relinearise = 25`` ends +15.5 / +8.7 mm off, error/std over
    the second half 4.21 / 2.70; with ``relinearise_lag = 25`` too +8.9 / +3.2 mm, 2.28 / 1.30 (the smoother
    +6.8 / +2.6 mm; the plain filter +40 mm)."""
    model = load_model(Path(__file__).resolve().parents[1] / "bench" / "models" / "hand_lever.toml")
    name = "hand.offset.z"
    for seed in (1, 2):
        sim = simulate(model, SimOptions(duration=20.0, rate=60.0, seed=seed, miscalibrate=False))
        late = sim.time >= 10.0
        truth = sim.truth[:, sim.truth_columns.index(name)]
        z, end = {}, {}
        for lag in (0, 25, "chord"):
            step = "chord" if lag == "chord" else "kalman"
            out = _run(model, sim, relinearise=25, relinearise_lag=25 if lag == "chord" else lag,
                       relinearise_step=step)
            e = out.mean[:, out.names.index(name)] - truth
            z[lag] = float(np.sqrt(np.mean((e / out.std[:, out.names.index(name)])[late] ** 2)))
            end[lag] = float(e[-1])
        assert z[0] > 2.4 and end[0] > 0.008, (seed, z, end)  # the drift left without the lag
        assert z[25] < 0.65 * z[0] and z[25] < 2.5 and end[25] < 0.65 * end[0], (seed, z, end)
        # chord steps (25 + 25): the means as the Kalman pass's (+6.2 / +3.6 mm), the stds the filter's (1.7 mm
        # against 3.0: error/std 3.07 / 2.09)
        assert abs(end["chord"]) < 0.65 * end[0] and abs(end["chord"]) < 0.008, (seed, z, end)


def test_the_option_is_checked():
    assert parse_options({"relinearise": 25}).relinearise == 25
    assert parse_options({"relinearise": 25, "relinearise_lag": 10}).relinearise_lag == 10
    with pytest.raises(SpecError, match="relinearise_lag: must be a whole number of frames >= 0"):
        EstimationOptions(relinearise=25, relinearise_lag=-1)
    with pytest.raises(SpecError, match="relinearise_lag: needs relinearise"):
        EstimationOptions(relinearise_lag=10)
    with pytest.raises(SpecError, match="relinearise: must be a whole number of frames >= 0"):
        EstimationOptions(relinearise=-1)
    with pytest.raises(SpecError, match="relinearise"):
        parse_options({"relinearise": 2.5}, "config.toml")
    assert parse_options({"relinearise": 0, "relinearise_lag": 0}, "config.toml").relinearise == 0  # (off)
    with pytest.raises(SpecError, match=r"config.toml: estimation.relinearise_lag: must be a whole number >= 0"):
        parse_options({"relinearise": 25, "relinearise_lag": -1}, "config.toml")
    assert parse_options({"relinearise": 25, "relinearise_step": "chord"}).relinearise_step == "chord"
    assert EstimationOptions().relinearise_step == "kalman"
    with pytest.raises(SpecError, match=r"config.toml.*relinearise_step.*must be kalman or chord, got 'newton'"):
        parse_options({"relinearise": 25, "relinearise_step": "newton"}, "config.toml")
    with pytest.raises(SpecError, match="relinearise_step: must be kalman or chord"):
        EstimationOptions(relinearise=25, relinearise_step="Chord")
    with pytest.raises(SpecError, match="relinearise_step: needs relinearise"):
        EstimationOptions(relinearise_step="chord")
    with pytest.raises(SpecError, match=r"^config.toml: estimation option relinearise_step: needs relinearise"):
        parse_options({"relinearise_step": "chord"}, "config.toml")


def test_the_rts_means_without_factoring_the_predictions_are_the_rts_means():
    """:func:`rts_means` (Bierman's form: products with each update's ``B`` and ``H``) against the textbook
    Rauch-Tung-Striebel means ``x + P Aᵀ P̃⁻¹ (x̂ₛ − x̃)`` over the same pass, which factor every ``P̃``: a Kalman
    pass on the arm's state layout (white-jerk coordinates, parameters) with random Jacobians, readings and
    uneven frame intervals, one frame without readings, updates from the MAP's ``y`` as the filter gives them."""
    from kinefuse.estimation.filter import Pass, build_layout, jerk_variances
    from kinefuse.estimation.process import predict, predict_rows, transition_T
    from kinefuse.estimation.smoother import rts_means
    from kinefuse.estimation.update import map_update

    model = load_model("arm7")
    layout = build_layout(model.body, model.sensors, EstimationOptions())
    N, rng = layout.size, np.random.default_rng(4)
    # Aᵀ v, against A made by predict_rows from the identity
    v = rng.normal(size=N)
    np.testing.assert_allclose(transition_T(layout, v, 0.013), predict_rows(layout, np.eye(N), 0.013).T @ v,
                               rtol=0, atol=1e-14)
    time = np.cumsum(rng.uniform(0.008, 0.03, size=13))
    jerk_var = jerk_variances(layout, 100.0)
    beta_rate = np.eye(N - 3 * layout.n) * 1e-4
    A0 = rng.normal(size=(N, N))
    X, P = rng.normal(size=N), A0 @ A0.T / N + np.eye(N) * 0.1
    passed, P_pred = [], []
    for j in range(1, len(time)):
        Xp, Pp = predict(layout, X, P, time[j] - time[j - 1], jerk_var, beta_rate)
        if j == 6:  # no readings: the prediction is the estimate
            passed.append(Pass(Xp, Xp, Pp, None, None, None))
            X, P = Xp, Pp
        else:
            H, z = rng.normal(size=(9, N)) * 3, rng.normal(size=9)
            res = map_update(Xp, Pp, lambda x, H=H, z=z: (z - H @ x, H), covariance_at_prediction=True)
            passed.append(Pass(Xp, res.X, res.P, res.y, res.gain, res.H))
            X, P = res.X, res.P
        P_pred.append(Pp)
    xs = rts_means(passed, lambda j, v: transition_T(layout, v, time[j + 1] - time[j]))
    ref = _textbook_rts_means([p.X for p in passed], [p.Xp for p in passed], P_pred,
                              lambda j: predict_rows(layout, passed[j].P, time[j + 2] - time[j + 1]))
    assert np.max(np.abs(xs - ref)) < 1e-9 * np.max(np.abs(ref))
    assert np.max(np.abs(xs - np.array([p.X for p in passed]))) > 1e-3  # (the smoothing moved them)


def test_a_forward_pass_keeps_updates_that_reproduce_its_means_and_covariances():
    """What the linearised forward pass keeps for :func:`rts_means` (a lag's frames, the smoother's Gauss-Newton
    passes): per frame ``y = P̃⁻¹ (X − X̃)`` and ``(Bᵀ, L)`` with ``P = P̃ − Bᵀ B``, ``P̃`` the pass's own
    prediction; checked on the arm linearised at a trajectory off its own estimates (the filter's, moved), with a
    dropout of one sensor and a re-initialisation of the kinematic states (as after a divergence), and the
    smoother's means from it (:meth:`_Context.means`) against the textbook RTS means over the same pass."""
    from kinefuse.estimation.filter import FrameTrace, _Frame, build_layout, run_filter
    from kinefuse.estimation.smoother import _Context

    model = load_model("arm7")
    sim = simulate(model, SimOptions(duration=1.0, rate=40.0, seed=3))
    rd = [sim.recording.values[:, [sim.recording.columns.index(c) for c in s.columns]] for s in model.sensors]
    rd[1][10:14] = np.nan  # (one sensor missing for four frames)
    opts = EstimationOptions()
    layout = build_layout(model.body, model.sensors, opts)
    trace: list = []
    run_filter(model.body, model.sensors, sim.time, rd, opts, layout=layout, trace=trace)
    frames = [_Frame(layout, [(i, rd[i][k]) for i in tr.used], True) for k, tr in enumerate(trace)]
    rng = np.random.default_rng(1)
    nominal = np.array([tr.X for tr in trace]) + rng.normal(size=(len(trace), layout.size)) * 1e-3
    reset = 25  # the kinematic states re-initialised from their prior before this frame's update
    trace = [FrameTrace(tr.used, True, k == reset, (), tr.X) for k, tr in enumerate(trace)]
    ctx = _Context(layout, sim.time, trace, frames, opts)
    fw = ctx.forward(nominal, lambda k=1: None, innovations=False, gains=True)
    Pp = [None] + [ctx._predict(k, fw.X[k - 1], fw.P_at(k - 1))[1] for k in range(1, len(trace))]
    for k in range(1, len(trace)):
        y, (Bt, _), _ = fw.gains_at(k)
        np.testing.assert_allclose(fw.Xp[k] + Pp[k] @ y, fw.X[k], rtol=0, atol=1e-10)
        np.testing.assert_allclose(Pp[k] - Bt @ Bt.T, fw.P_at(k), rtol=0, atol=1e-10 * np.max(np.abs(Pp[k])))
    xs, change = ctx.means(fw, nominal, lambda k=1: None)
    # (A with zero kinematic rows at the reset)
    ref = _textbook_rts_means(fw.X, fw.Xp, Pp, lambda k: ctx._A_rows(k + 1, fw.P_at(k)))
    assert np.max(np.abs(xs - ref)) < 1e-8 * np.max(np.abs(ref))
    sd = np.sqrt(np.array([np.diag(fw.P_at(k)) for k in range(len(trace))]))
    assert change == pytest.approx(np.max(np.abs(xs - nominal) / sd), rel=1e-12)


def _textbook_rts_means(X, Xp, Pp, A_P) -> np.ndarray:
    """The Rauch-Tung-Striebel means ``x_k + (A P_k)ᵀ P̃_{k+1}⁻¹ (x̂ₛ_{k+1} − x̃_{k+1})`` from the last frame back,
    each prediction's covariance ``Pp[k]`` solved against: what the Bierman form is checked against. ``A_P(k)``:
    ``A P_k`` for the transition from frame ``k`` to ``k + 1``."""
    ref = [X[-1]]
    for k in range(len(X) - 2, -1, -1):
        ref.insert(0, X[k] + A_P(k).T @ np.linalg.solve(Pp[k + 1], ref[0] - Xp[k + 1]))
    return np.array(ref)
