"""The compiled dense covariance operations (estimation/dense.py) give the array forms' floats, bit for bit: the
prediction ``A P Aᵀ + Q`` and the posterior's symmetrised difference, on the built-in fullbody's layout (the
size they are for) and on a layout whose drift is a full matrix; the parameters' variances over ``T``'s
nonzeros equal the dense products to rounding; and the filter's output is the same both ways."""

from __future__ import annotations

import numpy as np
import pytest

from kinefuse.api import estimate
from kinefuse.estimation import compiled, dense
from kinefuse.estimation.filter import build_layout
from kinefuse.estimation.options import EstimationOptions
from kinefuse.estimation.process import beta_drift_rate, jerk_variances, predict
from kinefuse.estimation.update import woodbury_posterior
from kinefuse.sensors import load_model
from kinefuse.sim.simulate import SimOptions, simulate

pytestmark = pytest.mark.skipif(not dense.available(), reason="numba is not installed or cannot cache here")


def _both(monkeypatch, f):
    """``f()`` with the compiled forms, then on the array path."""
    a = f()
    with monkeypatch.context() as m:
        m.setattr(compiled, "ENABLED", False)
        assert not dense.available()
        b = f()
    return a, b


def _spd(rng, N):
    A = rng.standard_normal((N, N))
    return A @ A.T / N + np.eye(N)


@pytest.mark.parametrize("name", ["fullbody", "arm7"])
@pytest.mark.parametrize("drift", [True, False])
def test_predict_is_the_array_forms_floats(monkeypatch, name, drift):
    model = load_model(name)
    L = build_layout(model.body, model.sensors, EstimationOptions())
    rng = np.random.default_rng(3)
    X, P = rng.standard_normal(L.size), _spd(rng, L.size)
    P[0, 1] += 1e-3  # (an input a rounding away from symmetric, as the filter's can be: taken as it is)
    jv = jerk_variances(L, 30.0) * rng.uniform(0.5, 2.0, L.n)
    rate = beta_drift_rate(L) if drift else None
    assert not drift or rate.size
    (Xa, Pa), (Xb, Pb) = _both(monkeypatch, lambda: predict(L, X, P, 0.013, jv, rate))
    assert np.array_equal(Xa, Xb) and np.array_equal(Pa, Pb)
    assert not np.array_equal(Pa, P)  # (it did something)


def test_predict_with_a_full_drift_matrix(monkeypatch):
    model = load_model("arm7")
    L = build_layout(model.body, model.sensors, EstimationOptions())
    rng = np.random.default_rng(4)
    r = L.nparams
    R = rng.standard_normal((r, r))
    X, P = rng.standard_normal(L.size), _spd(rng, L.size)
    (_, Pa), (_, Pb) = _both(monkeypatch, lambda: predict(L, X, P, 0.004, jerk_variances(L, 20.0), R @ R.T))
    assert np.array_equal(Pa, Pb)


@pytest.mark.parametrize("N, m", [(247, 117), (31, 40), (1, 1)])
def test_posterior_is_the_array_forms_floats(monkeypatch, N, m):
    rng = np.random.default_rng(N)
    P = _spd(rng, N)
    H = rng.standard_normal((m, N))
    HP = H @ P
    L = np.linalg.cholesky(HP @ H.T + np.eye(m))
    (Ba, Pa), (Bb, Pb) = _both(monkeypatch, lambda: woodbury_posterior(P, HP, L))
    assert np.array_equal(Ba, Bb) and np.array_equal(Pa, Pb)
    assert np.array_equal(Pa, Pa.T)
    np.testing.assert_allclose(Pa, np.linalg.inv(np.linalg.inv(P) + H.T @ H), rtol=1e-9, atol=1e-12)


def test_the_filter_is_the_same_both_ways(monkeypatch):
    """fullbody from markers, 0.3 s, with only these operations switched (the readings' compiled evaluation on
    both times): the estimates are identical, and the stds too but for the rounding of the parameters'
    variances (:func:`dense.quadratic_diag` sums over ``T``'s nonzeros, in another order)."""
    model = load_model("fullbody")
    sim = simulate(model, SimOptions(duration=0.3, rate=100, seed=2))
    a = estimate(model, sim.recording).output
    monkeypatch.setattr(dense, "available", lambda: False)
    b = estimate(model, sim.recording).output
    assert np.array_equal(a.mean, b.mean)
    n3 = 3 * a.layout.n
    assert np.array_equal(a.std[:, :n3], b.std[:, :n3])
    np.testing.assert_allclose(a.std, b.std, rtol=1e-12, atol=0)


@pytest.mark.parametrize("name", ["fullbody", "arm7"])
def test_quadratic_diag_is_the_dense_products(name):
    model = load_model(name)
    L = build_layout(model.body, model.sensors, EstimationOptions())
    P = _spd(np.random.default_rng(7), L.size)
    Pb = P[L.beta, L.beta]
    np.testing.assert_allclose(dense.quadratic_diag(L.T_rows, P, 3 * L.n), np.sum((L.T @ Pb) * L.T, axis=1),
                               rtol=1e-12, atol=0)
