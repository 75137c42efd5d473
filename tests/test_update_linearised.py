"""``map_update(..., linearise_last_step=True)``: a converged step taken without the evaluation that confirms it.

With the posterior at the prediction (``information_at = "prediction"``, the default) the last ``measure`` of a
frame serves only the acceptance test of a step already below ``step_tolerance``; skipping it must leave the
estimate and its covariance as they were (the step is the same; the test would have accepted it), save one
evaluation on most converged updates, and report the linearised residuals ``r − H δ`` and cost (exact on a
linear model); a step that is small in prior stds but far from linear (a wide prior) must still be evaluated. Expected values come from the same update with the evaluation done, or from the linear model itself.
"""

from __future__ import annotations

import numpy as np
import pytest

from kinefuse.estimation import filter as kf_filter
from kinefuse.estimation.filter import _Frame, run_filter
from kinefuse.estimation.update import LINEARISATION_TOLERANCE, Status, map_update
from kinefuse.sensors import load_model
from kinefuse.sim.simulate import SimOptions, simulate

from test_estimation_algebra import Arm, Linear, cost


def counted(measure):
    calls = [0]

    def wrapped(X):
        calls[0] += 1
        return measure(X)

    return wrapped, calls


def filter_runs(monkeypatch, model, rec, *overrides):
    """``run_filter`` on ``rec`` once per dict of ``map_update`` keywords that override the filter's own:
    ``[(output, number of measure calls)]``."""
    readings = [rec.values[:, [rec.columns.index(c) for c in s.columns]] for s in model.sensors]
    calls = [0]
    measure, update = _Frame.measure, kf_filter.map_update

    def counting(self, X):
        calls[0] += 1
        return measure(self, X)

    monkeypatch.setattr(_Frame, "measure", counting)
    out = []
    for kw_over in overrides:
        monkeypatch.setattr(kf_filter, "map_update", lambda *a, _o=kw_over, **kw: update(*a, **{**kw, **_o}))
        calls[0] = 0
        out.append((run_filter(model.body, model.sensors, rec.time, readings), calls[0]))
    return out


def both(prob, x0, **kw):
    full_m, full_n = counted(prob.measure)
    lin_m, lin_n = counted(prob.measure)
    full = map_update(x0, prob.P, full_m, covariance_at_prediction=True, keep_log=True, **kw)
    lin = map_update(x0, prob.P, lin_m, covariance_at_prediction=True, keep_log=True, linearise_last_step=True,
                     **kw)
    return full, full_n[0], lin, lin_n[0]


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("shift", [1.0, 0.3, 0.05])
def test_same_answer_one_evaluation_fewer_nonlinear(seed, shift):
    """The nonlinear two-link arm, from a radian off down to a few hundredths: the same X, P, status and
    iterations; one ``measure`` fewer where the last step was taken on its linearisation (only ever the last,
    and only after an evaluated step)."""
    prob = Arm(seed)
    x_true = np.array([0.3, 1.2, 0.30, 0.25, 0.0, 0.0])
    x0 = x_true + shift * np.array([1.0, -0.8, 0.02, -0.02, 0.01, 0.01])
    prob.x0 = x0  # (cost() measures the prior term from prob.x0)
    full, n_full, lin, n_lin = both(prob, x0, max_iterations=20, step_tolerance=0.1)
    np.testing.assert_allclose(lin.X, full.X, rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(lin.P, full.P, rtol=1e-13, atol=1e-18)
    assert lin.status is full.status and lin.iterations == full.iterations
    assert lin.nis == full.nis and np.array_equal(lin.innovation, full.innovation)
    measured = [e["measured"] for e in lin.log]
    skipped = measured.count(False)
    assert measured == [True] * (lin.iterations - skipped) + [False] * skipped and skipped <= 1
    assert n_full == full.iterations + 1 and n_lin == n_full - skipped
    if skipped:
        assert lin.status is Status.CONVERGED and lin.iterations >= 2 and all(e["accepted"] for e in lin.log)
        # the reported cost: eq. 13 at X with the residuals linearised over the last step, within the
        # documented bound of the linearisation's error
        assert abs(lin.cost - cost(prob, lin.X)) <= LINEARISATION_TOLERANCE
        assert abs(lin.cost - full.cost) <= LINEARISATION_TOLERANCE
    else:
        assert lin.cost == full.cost and np.array_equal(lin.r, full.r)


def test_the_linearisation_is_used_on_most_of_these_updates():
    """(that the test above exercises the skipped evaluation at all)"""
    skips = 0
    for seed in range(6):
        prob = Arm(seed)
        x0 = np.array([0.3, 1.2, 0.30, 0.25, 0.0, 0.0]) + 0.3 * np.array([1.0, -0.8, 0.02, -0.02, 0.01, 0.01])
        _, n_full, _, n_lin = both(prob, x0, max_iterations=20, step_tolerance=0.1)
        skips += n_full - n_lin
    assert skips >= 4


def test_a_small_step_under_a_wide_prior_is_evaluated():
    """After a gap in the readings the prior can be so wide that a step of a few hundredths of a prior std is
    a large, nonlinear move: z = sin(x) with a 300 rad prior std, started 1.2 rad from the reading's solution.
    The first step is below the tolerance, its linearisation promises a cost near zero and the evaluation
    rejects it: it must be evaluated (no step of the update has been evaluated before it to vouch for it)."""
    sig, P = 0.01, np.array([[300.0**2]])
    z = np.sin(0.3)

    def measure(X):
        return np.array([(z - np.sin(X[0])) / sig]), np.array([[np.cos(X[0]) / sig]])

    x0 = np.array([1.5])
    kw = dict(max_iterations=50, step_tolerance=0.1, covariance_at_prediction=True, keep_log=True)
    full = map_update(x0, P, measure, **kw)
    lin = map_update(x0, P, measure, linearise_last_step=True, **kw)
    assert full.log[0]["step"] < 0.1 and not full.log[0]["accepted"]  # the trap is there
    assert all(e["measured"] for e in lin.log)
    np.testing.assert_array_equal(lin.X, full.X)
    assert lin.cost == full.cost


def test_linear_model_the_linearisation_is_exact():
    """On ``z = C x + v`` the linearised residuals and cost are those evaluated at the estimate."""
    skips = 0
    for seed in range(6):
        prob = Linear(seed, -6.0)
        full, n_full, lin, n_lin = both(prob, prob.x0, max_iterations=50, step_tolerance=0.1, lambda0=0.5)
        skips += n_full - n_lin
        np.testing.assert_array_equal(lin.X, full.X)
        np.testing.assert_array_equal(lin.P, full.P)
        r_true, _ = prob.measure(lin.X)
        np.testing.assert_allclose(lin.r, r_true, rtol=0, atol=1e-12 * np.max(np.abs(r_true)))
        assert lin.cost == pytest.approx(full.cost, rel=1e-12)
    assert skips >= 3


def test_after_a_rejection_every_step_is_evaluated():
    prob = Arm(3)  # from this start LM rejects its first steps
    _, _, lin, _ = both(prob, prob.x0, max_iterations=300, step_tolerance=0.1, lambda0=1e-6)
    first = next(k for k, e in enumerate(lin.log) if not e["accepted"])
    assert all(e["measured"] for e in lin.log[first:])


def test_needs_the_posterior_at_the_prediction():
    prob = Linear(0, -6.0)
    with pytest.raises(ValueError, match="covariance_at_prediction"):
        map_update(prob.x0, prob.P, prob.measure, linearise_last_step=True)


def test_filter_same_estimates_fewer_evaluations(monkeypatch):
    """The filter on simulated arm7 data (calibration on, outliers gated), without ``stop_on_contraction``:
    estimates and stds as with every step evaluated, residual statistics to second order, and fewer ``measure``
    calls."""
    model = load_model("arm7")
    rec = simulate(model, SimOptions(duration=1.5, rate=100.0, seed=3)).recording
    (lin, n_lin), (full, n_full) = filter_runs(
        monkeypatch, model, rec, {"stop_on_contraction": False},
        {"linearise_last_step": False, "stop_on_contraction": False})
    np.testing.assert_allclose(lin.mean, full.mean, rtol=0, atol=1e-9 * np.max(full.std))
    np.testing.assert_allclose(lin.std, full.std, rtol=1e-9)
    assert np.array_equal(lin.iterations, full.iterations) and lin.status == full.status
    T = len(rec.time)
    assert n_full - n_lin >= 0.75 * T, (n_full, n_lin, T)  # about one evaluation per frame fewer
    for key, v in full.residual_sq.items():
        assert lin.residual_sq[key] == pytest.approx(v, rel=1e-3)


# -------------------------------------------------------------------------------------------------------------
# stop_on_contraction: the step is also the last when the one after it, extrapolated from the contraction of the
# last two (s² / s_last), would be below the tolerance.


def _pair(prob, x0, **kw):
    base = dict(covariance_at_prediction=True, keep_log=True, linearise_last_step=True, **kw)
    m_off, n_off = counted(prob.measure)
    m_on, n_on = counted(prob.measure)
    return (map_update(x0, prob.P, m_off, **base), n_off[0],
            map_update(x0, prob.P, m_on, stop_on_contraction=True, **base), n_on[0])


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("shift", [1.0, 0.6, 0.3, 0.05])
def test_stop_on_contraction_ends_early_within_the_tolerance(seed, shift):
    """The nonlinear two-link arm: where the rule ends the update, it is at a step of at least the tolerance
    that is below CONTRACTION times the one before and whose extrapolated successor is below the tolerance; the
    estimate is then within the tolerance (prior stds) of the update without the rule, with fewer iterations
    and evaluations, the same posterior covariance, NIS and status. Elsewhere the two are the same update."""
    from kinefuse.estimation.update import CONTRACTION
    prob = Arm(seed)
    x_true = np.array([0.3, 1.2, 0.30, 0.25, 0.0, 0.0])
    x0 = x_true + shift * np.array([1.0, -0.8, 0.02, -0.02, 0.01, 0.01])
    prob.x0 = x0
    tol = 0.03  # (at 0.1 these small problems converge before the rule can end any of them)
    off, n_off, on, n_on = _pair(prob, x0, max_iterations=20, step_tolerance=tol)
    np.testing.assert_array_equal(on.P, off.P)
    assert on.nis == off.nis and on.status is off.status
    steps = [e["step"] for e in on.log]
    if on.log[-1]["measured"] is False and steps[-1] >= tol:  # ended by the rule
        assert steps[-1] < CONTRACTION * steps[-2] and steps[-1] ** 2 / steps[-2] < tol
        assert on.iterations < off.iterations and n_on < n_off and on.status is Status.CONVERGED
        d = on.X - off.X
        assert np.sqrt(d @ np.linalg.solve(prob.P, d)) < tol
        assert abs(on.cost - cost(prob, on.X)) <= LINEARISATION_TOLERANCE
    else:
        np.testing.assert_array_equal(on.X, off.X)
        assert on.iterations == off.iterations and n_on == n_off


def test_stop_on_contraction_is_used_on_some_of_these_updates():
    """(that the test above exercises the rule at all: measured on 5 of its 24 updates)"""
    ended = 0
    for seed in range(6):
        for shift in (1.0, 0.6, 0.3, 0.05):
            prob = Arm(seed)
            x0 = np.array([0.3, 1.2, 0.30, 0.25, 0.0, 0.0]) + shift * np.array([1.0, -0.8, 0.02, -0.02, 0.01, 0.01])
            prob.x0 = x0
            _, n_off, _, n_on = _pair(prob, x0, max_iterations=20, step_tolerance=0.03)
            ended += n_on < n_off
    assert ended >= 4


def test_stop_on_contraction_needs_linearise_last_step():
    prob = Linear(0, -6.0)
    with pytest.raises(ValueError, match="linearise_last_step"):
        map_update(prob.x0, prob.P, prob.measure, covariance_at_prediction=True, stop_on_contraction=True)


def test_filter_with_stop_on_contraction(monkeypatch):
    """The filter's default (the rule on) on simulated fullbody data, calibration on, against the same filter
    without it: as accurate (the coordinates' RMS error/std against the truth over the second half within 2 %:
    measured 1.663 and 1.664), estimates close (median difference below 0.05 std: measured 0.015 for the
    parameters, 0.04 for the coordinates; the largest, 0.5 std, in a joint offset), and at least half an
    evaluation per frame fewer (measured 0.72: 2.61 iterations per frame instead of 3.33). Each frame's answer is
    an iterate, not the exact MAP, either way: against the filter with step_tolerance 1e-4 (9.1 iterations per
    frame) the median / 95th percentile / largest difference is 0.009 / 0.15 / 0.72 std without the rule and
    0.020 / 0.23 / 1.18 with it."""
    model = load_model("fullbody")
    sim = simulate(model, SimOptions(duration=1.0, rate=100.0, seed=2))
    rec = sim.recording
    (on, n_on), (off, n_off) = filter_runs(monkeypatch, model, rec, {}, {"stop_on_contraction": False})
    n = model.body.ncoords
    assert np.median(np.abs(on.mean - off.mean) / off.std) < 0.05
    cols = [sim.truth_columns.index(c) for c in model.body.coord_names]
    late = slice(len(rec.time) // 2, None)
    z = [np.sqrt(np.mean(((res.mean[:, :n] - sim.truth[:, cols]) / res.std[:, :n])[late] ** 2)) for res in (on, off)]
    assert z[0] == pytest.approx(z[1], rel=0.02)
    assert n_off - n_on >= 0.5 * len(rec.time)


# -------------------------------------------------------------------------------------------------------------
# chord: a step after a near-linear one keeps the earlier Jacobian's H P̃ and H P̃ Hᵀ (the gradient is the current
# one), so the fixed point, g = -P̃⁻¹ (x − x̃) + Hᵀ r = 0, is the same MAP; after a rejection, or a step far from
# linear, the current Jacobian is used.


@pytest.mark.parametrize("seed", range(6))
def test_chord_reaches_the_same_optimum(seed):
    """The nonlinear arm from a radian off, iterated to a tight tolerance: the same X as the exact Gauss-Newton
    steps (to 1e-7 of a prior std), the same posterior (at the prediction) and both converged."""
    prob = Arm(seed)
    kw = dict(max_iterations=200, step_tolerance=1e-10, covariance_at_prediction=True, keep_log=True)
    exact = map_update(prob.x0, prob.P, prob.measure, **kw)
    chord = map_update(prob.x0, prob.P, prob.measure, chord=True, **kw)
    assert exact.status is Status.CONVERGED and chord.status is Status.CONVERGED
    d = chord.X - exact.X
    assert np.sqrt(d @ np.linalg.solve(prob.P, d)) < 1e-7
    np.testing.assert_array_equal(chord.P, exact.P)


def test_chord_on_a_linear_model_is_the_exact_update():
    """(H does not change: every step is the exact one, the same floats)"""
    for seed in range(4):
        prob = Linear(seed, -6.0)
        kw = dict(max_iterations=50, step_tolerance=0.1, covariance_at_prediction=True, lambda0=0.5)
        exact = map_update(prob.x0, prob.P, prob.measure, **kw)
        chord = map_update(prob.x0, prob.P, prob.measure, chord=True, **kw)
        np.testing.assert_array_equal(chord.X, exact.X)
        assert chord.iterations == exact.iterations


def test_chord_after_a_rejection_uses_the_current_jacobian():
    """From a start where LM rejects its first step, before any step has moved the Jacobian: from the rejection
    on the chord update takes the exact steps, so the whole update is the exact one (the same log, the same X)."""
    prob = Arm(3)
    kw = dict(max_iterations=300, step_tolerance=0.1, covariance_at_prediction=True, lambda0=1e-6, keep_log=True)
    exact = map_update(prob.x0, prob.P, prob.measure, **kw)
    chord = map_update(prob.x0, prob.P, prob.measure, chord=True, **kw)
    assert not exact.log[0]["accepted"] and sum(e["accepted"] for e in exact.log) >= 2  # the case tested
    assert chord.log == exact.log
    np.testing.assert_array_equal(chord.X, exact.X)


def test_filter_with_chord_steps(monkeypatch):
    """The filter's default (chord steps on) on simulated arm7 data against the same filter with the exact steps:
    as accurate (RMS error/std of the coordinates over the second half within 2 %) and close (median
    difference below 0.02 std: measured 0.005 on 5 s of seed 1), with as many iterations per frame within 5 %."""
    model = load_model("arm7")
    sim = simulate(model, SimOptions(duration=3.0, rate=100.0, seed=4))
    rec = sim.recording
    (on, _), (off, _) = filter_runs(monkeypatch, model, rec, {}, {"chord": False})
    assert np.median(np.abs(on.mean - off.mean) / off.std) < 0.02
    n = model.body.ncoords
    cols = [sim.truth_columns.index(c) for c in model.body.coord_names]
    late = slice(len(rec.time) // 2, None)
    z = [np.sqrt(np.mean(((res.mean[:, :n] - sim.truth[:, cols]) / res.std[:, :n])[late] ** 2)) for res in (on, off)]
    assert z[0] == pytest.approx(z[1], rel=0.02)
    assert on.iterations.mean() <= 1.05 * off.iterations.mean()


def test_chord_is_not_kept_over_a_far_from_linear_step():
    """The arm from a radian off: its first step's linearisation error is far above CHORD_NONLINEARITY of its
    length, so the second step is the exact one (the same log entry as without the chord)."""
    from kinefuse.estimation.update import CHORD_NONLINEARITY
    prob = Arm(0)
    kw = dict(max_iterations=50, step_tolerance=1e-6, covariance_at_prediction=True, keep_log=True,
              linearise_last_step=True)
    exact = map_update(prob.x0, prob.P, prob.measure, **kw)
    chord = map_update(prob.x0, prob.P, prob.measure, chord=True, **kw)
    r0, H0 = prob.measure(prob.x0)
    assert exact.log[0] == chord.log[0] and exact.log[0]["accepted"]
    # the first step's relative linearisation error, from the problem itself
    first = map_update(prob.x0, prob.P, prob.measure, max_iterations=1, covariance_at_prediction=True)
    dx = first.X - prob.x0
    d = prob.measure(first.X)[0] - (r0 - H0 @ dx)
    s = np.sqrt(dx @ np.linalg.solve(prob.P, dx))
    assert np.linalg.norm(d) / s > 10 * CHORD_NONLINEARITY
    assert exact.log[1] == chord.log[1]
