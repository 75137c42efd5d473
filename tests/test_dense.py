"""The compiled dense covariance operations (estimation/dense.py) give the array forms' floats, bit for bit: the
prediction ``A P Aᵀ + Q`` and the posterior's symmetrised difference, on the built-in fullbody's layout (the
size they are for) and on a layout whose drift is a full matrix; a frame's report over ``T``'s nonzeros is the
array form's to rounding; and the filter's output is the same both ways."""

from __future__ import annotations

import numpy as np
import pytest

from kinefuse.api import estimate
from kinefuse.estimation import compiled, dense
from kinefuse.estimation.filter import build_layout
from kinefuse.estimation.options import EstimationOptions
from kinefuse.estimation.process import beta_drift_rate, jerk_variances, predict, predict_rows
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
    M = rng.standard_normal((L.size, 5))  # (the held combinations' sensitivity: a matrix with the state on axis 0)
    Ma, Mb = _both(monkeypatch, lambda: predict_rows(L, M, 0.013))
    assert np.array_equal(Ma, Mb) and not np.array_equal(Ma, M)


def test_predict_in_place_is_the_copys_floats(monkeypatch):
    """``overwrite``: the prediction made in ``P``'s own array (the filter's, to keep one ``N x N`` buffer fewer)
    is the copy's, bit for bit, compiled and on the array path; a read-only ``P`` is copied, not written."""
    model = load_model("fullbody")
    L = build_layout(model.body, model.sensors, EstimationOptions())
    rng = np.random.default_rng(5)
    X, P = rng.standard_normal(L.size), _spd(rng, L.size)
    jv, rate = jerk_variances(L, 30.0), beta_drift_rate(L)

    def both_ways():
        ref = predict(L, X, P, 0.01, jv, rate)[1]
        work = P.copy()
        out = predict(L, X, work, 0.01, jv, rate, overwrite=True)[1]
        frozen = P.copy()
        frozen.setflags(write=False)
        kept = predict(L, X, frozen, 0.01, jv, rate, overwrite=True)[1]
        return ref, out, work, kept, frozen

    for ref, out, work, kept, frozen in _both(monkeypatch, both_ways):
        assert out is work and np.array_equal(out, ref)
        assert kept is not frozen and np.array_equal(kept, ref) and np.array_equal(frozen, P)
        assert not np.array_equal(ref, P)


@pytest.mark.parametrize("N, m", [(247, 117), (70, 9), (1, 1)])
def test_posterior_in_place_is_the_symmetrised_difference(monkeypatch, N, m):
    """``posterior_in_place`` (``G = Bᵀ B`` by panels of columns, its lower triangle) gives the same floats
    compiled and on the array path, in ``P``'s own array, exactly symmetric, and ``(P − G + (P − G)ᵀ) / 2`` to
    rounding; the Woodbury posterior made in ``P̃``'s array (``overwrite_prediction``) is the one made in a copy."""
    rng = np.random.default_rng(N + m)
    A, Bt = _spd(rng, N), np.asfortranarray(rng.standard_normal((N, m)) / np.sqrt(m))
    G = Bt @ Bt.T
    works = []

    def f():
        works.append(A.copy())
        return dense.posterior_in_place(works[-1], Bt)

    a, b = _both(monkeypatch, f)
    assert a is works[0] and b is works[1]
    assert np.array_equal(a, b) and np.array_equal(a, a.T)
    np.testing.assert_allclose(a, (A - G + (A - G).T) / 2, rtol=1e-13, atol=1e-14)
    H = rng.standard_normal((m, N))
    HP = H @ A
    L = np.linalg.cholesky(HP @ H.T + np.eye(m))
    A0 = A.copy()
    Bt1, P1 = woodbury_posterior(A, HP, L)
    assert not np.shares_memory(P1, A) and np.array_equal(A, A0)  # (P̃ left as it was)
    work = A.copy()
    Bt2, P2 = woodbury_posterior(work, HP, L, overwrite_prediction=True)
    assert P2 is work and np.array_equal(P2, P1) and np.array_equal(Bt2, Bt1)


def test_the_woodbury_posterior_with_bt_in_hps_array():
    """``overwrite_hp``: ``Bᵀ`` solved in ``H P̃``'s own array gives the same ``Bᵀ`` and ``P``."""
    rng = np.random.default_rng(6)
    A = _spd(rng, 40)
    H = rng.standard_normal((9, 40))
    HP = H @ A
    L = np.linalg.cholesky(HP @ H.T + np.eye(9))
    Bt, P = woodbury_posterior(A, HP, L)
    work = HP.copy()
    Bt2, P2 = woodbury_posterior(A, work, L, overwrite_hp=True)
    assert np.shares_memory(Bt2, work) and np.array_equal(Bt2, Bt) and np.array_equal(P2, P)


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
    both times): the estimates of the states are identical, and the reported parameters and every std the same
    but for rounding (:func:`dense.report_rows` sums in another order)."""
    model = load_model("fullbody")
    sim = simulate(model, SimOptions(duration=0.3, rate=100, seed=2))
    a = estimate(model, sim.recording).output
    monkeypatch.setattr(dense, "available", lambda: False)
    b = estimate(model, sim.recording).output
    n3 = 3 * a.layout.n
    assert np.array_equal(a.mean[:, :n3], b.mean[:, :n3])
    np.testing.assert_allclose(a.mean, b.mean, rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(a.std, b.std, rtol=1e-12, atol=0)


@pytest.mark.parametrize("name", ["fullbody", "arm7"])
def test_report_rows_is_the_array_form(monkeypatch, name):
    """One frame's reported values and stds (and the ball joints' covariances) both ways, at a random state,
    covariance and held-combination sensitivity."""
    from kinefuse.estimation.filter import ball_blocks, report

    model = load_model(name)
    L = build_layout(model.body, model.sensors, EstimationOptions())
    rng = np.random.default_rng(8)
    X, P = rng.standard_normal(L.size), _spd(rng, L.size)
    D = rng.standard_normal((L.size, L.G.shape[1])) * 0.1
    balls = ball_blocks(L.body)

    def run():
        Q = len(L.kinematic_names()) + len(L.params.names)
        mean, std = np.zeros((2, Q)), np.zeros((2, Q))
        cov = {b: np.zeros((2, 3, 3)) for b in balls}
        report(L, X, P, D, mean[1], std[1], balls, cov, 1)
        return mean, std, cov

    (ma, sa, ca), (mb, sb, cb) = _both(monkeypatch, run)
    assert np.all(sa[1] > 0) and not ma[0].any()
    np.testing.assert_allclose(ma, mb, rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(sa, sb, rtol=1e-12, atol=0)
    assert balls
    for b in balls:
        np.testing.assert_allclose(ca[b], cb[b], rtol=1e-12, atol=1e-15)
        assert ca[b][1].any() and not ca[b][0].any()


@pytest.mark.parametrize("d, g", [(3, 26), (6, 0), (1, 4)])
def test_block_nis_is_the_array_forms(d, g):
    """The gate's normalised innovations, each reading's ``r_kᵀ (M_kk + A_k A_kᵀ + I)⁻¹ r_k``, compiled and by
    numpy's batched solve, on readings whose rows are interleaved with another dimension's."""
    rng = np.random.default_rng(d + g)
    K = 9
    m = K * d + 5
    H = rng.standard_normal((m, 40))
    M = H @ H.T
    A = rng.standard_normal((m, g)) if g else None
    r = rng.standard_normal(m) * 3
    starts = np.sort(rng.choice(np.arange(0, m - d + 1, d), K, replace=False))
    idx = starts[:, None] + np.arange(d)
    S = M[idx[:, :, None], idx[:, None, :]] + np.eye(d)
    if A is not None:
        S += np.einsum("kia,kja->kij", A[idx], A[idx])
    ref = np.sum(r[idx] * np.linalg.solve(S, r[idx][..., None])[..., 0], axis=1)
    np.testing.assert_allclose(dense.block_nis(M, A, r, idx), ref, rtol=1e-10, atol=0)
