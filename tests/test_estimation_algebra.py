"""The estimation algebra, proved against independent references (DESIGN.md "The estimation problem", paper IV).

Nothing here takes an expected value from the code under test:

1. ``map_update`` (LM in measurement space, ``y``-tracking, Woodbury posterior) minimises the same MAP cost
   (eq. 13) and gives the same posterior (eq. 14) as the plain information form: compared with
   ``information_update``, with an information-form solve written here from the exact ``P̃⁻¹ = U Λ⁻¹ Uᵀ``, and
   with an exact rational-arithmetic (``fractions.Fraction``) Woodbury solution, on linear-Gaussian problems with
   prior condition numbers 1e6, 1e8, 1e10 and on a nonlinear two-link planar arm.
2. On a linear-Gaussian model one (undamped) iteration is the Kalman update, and ``predict`` + ``map_update``
   over a sequence of frames (real ``StateLayout`` and the filter's own ``_Frame.measure`` on goniometers) is a
   Kalman filter whose ``A`` and ``Q`` are written out here from process.py's docstring.
3. ``jerk_blocks`` is the exact discretisation of the white-jerk triple integrator (Van Loan and quadrature),
   ``predict`` equals the dense ``A P Aᵀ + Q``, and the paper's eqs. 3-4 are its ``(θ'', θ'')`` special case.
4. The status and log of ``map_update``.
"""

from __future__ import annotations

from fractions import Fraction

import numpy as np
import pytest
from scipy.integrate import quad_vec
from scipy.linalg import expm

from kinefuse.estimation.filter import _Frame, build_layout
from kinefuse.estimation.options import EstimationOptions
from kinefuse.estimation.process import beta_drift_rate, jerk_blocks, jerk_variances, predict, predict_rows
from kinefuse.estimation.update import COST_ROUNDING, Status, information_update, map_update
from kinefuse.sensors import load_model


# ============================================================================================== helpers

def random_spd(rng: np.random.Generator, n: int, lo: float, hi: float):
    """``P = U diag(ev) Uᵀ`` with eigenvalues log-spaced over ``[10^lo, 10^hi]`` and a random rotation ``U``."""
    U, _ = np.linalg.qr(rng.standard_normal((n, n)))
    ev = np.logspace(lo, hi, n)
    rng.shuffle(ev)
    P = (U * ev) @ U.T
    return (P + P.T) / 2, U, ev


class Linear:
    """``z = C x + v``, ``v ~ N(0, diag(sig²))``, prior ``N(x0, P)``; ``measure`` in the whitened convention."""

    def __init__(self, seed: int, lo: float, n: int = 8, m: int = 5, hi: float = 2.0):
        rng = np.random.default_rng(seed)
        self.P, self.U, self.ev = random_spd(rng, n, lo, hi)
        self.C = rng.standard_normal((m, n))
        self.sig = rng.uniform(0.01, 1.0, m)
        self.x0 = rng.standard_normal(n)
        x_true = self.x0 + (self.U * np.sqrt(self.ev)) @ rng.standard_normal(n)
        self.z = self.C @ x_true + self.sig * rng.standard_normal(m)
        self.V = np.diag(self.sig**2)
        self.Pinv = (self.U / self.ev) @ self.U.T  # exact-form inverse from the construction, not inv(P)

    def measure(self, X):
        return (self.z - self.C @ X) / self.sig, self.C / self.sig[:, None]


def arm(X):
    """Two-link planar arm ``X = [θ1, θ2, l1, l2, bx, by]``: elbow and hand positions (4,) and Jacobian (4, 6)."""
    t1, t2, l1, l2, bx, by = X
    c1, s1, c12, s12 = np.cos(t1), np.sin(t1), np.cos(t1 + t2), np.sin(t1 + t2)
    f = np.array([bx + l1 * c1, by + l1 * s1, bx + l1 * c1 + l2 * c12, by + l1 * s1 + l2 * s12])
    J = np.array([
        [-l1 * s1, 0, c1, 0, 1, 0],
        [l1 * c1, 0, s1, 0, 0, 1],
        [-l1 * s1 - l2 * s12, -l2 * s12, c1, c12, 1, 0],
        [l1 * c1 + l2 * c12, l2 * c12, s1, s12, 0, 1],
    ])
    return f, J


class Arm:
    def __init__(self, seed: int, lo: float = -8.0, hi: float = 2.0):
        rng = np.random.default_rng(seed)
        self.P, self.U, self.ev = random_spd(rng, 6, lo, hi)
        self.Pinv = (self.U / self.ev) @ self.U.T
        x_true = np.array([0.3, 1.2, 0.30, 0.25, 0.0, 0.0])
        self.sig = np.array([0.01, 0.01, 0.005, 0.005])
        self.z = arm(x_true)[0] + self.sig * rng.standard_normal(4)
        self.x0 = x_true + np.array([1.0, -0.8, 0.02, -0.02, 0.01, 0.01])  # about a radian off: nonlinear

    def measure(self, X):
        f, J = arm(X)
        return (self.z - f) / self.sig, J / self.sig[:, None]


def cost(prob, X):
    """Eq. 13 with the exact-form ``P̃⁻¹``."""
    r, _ = prob.measure(X)
    w = (prob.U.T @ (X - prob.x0)) / np.sqrt(prob.ev)  # whitened: no cancellation in a κ = 1e10 quadratic form
    return float(w @ w + r @ r)


def whitened_gradient(prob, X):
    """``½ Sᵀ ∇E`` with ``P̃ = S Sᵀ``, ``S = U Λ^½``: zero at the MAP, in prior-std units."""
    r, H = prob.measure(X)
    S = prob.U * np.sqrt(prob.ev)
    return (prob.U.T @ (X - prob.x0)) / np.sqrt(prob.ev) - S.T @ (H.T @ r)


def information_form(prob, iterations=100):
    """Gauss-Newton on eq. 13 in the plain information form, written here (exact-form ``P̃⁻¹``)."""
    x = prob.x0.copy()
    for _ in range(iterations):
        r, H = prob.measure(x)
        dx = np.linalg.solve(prob.Pinv + H.T @ H, -prob.Pinv @ (x - prob.x0) + H.T @ r)
        x = x + dx
        if np.max(np.abs(dx)) < 1e-15 * max(1.0, np.max(np.abs(x))):
            break
    _, H = prob.measure(x)
    return x, np.linalg.inv(prob.Pinv + H.T @ H)


def _fr(M):
    return [[Fraction(float(v)) for v in row] for row in np.atleast_2d(M)]


def _mm(A, B):
    Bt = list(zip(*B))
    return [[sum(a * b for a, b in zip(row, col)) for col in Bt] for row in A]


def _solve(A, B):
    """Exact Gauss-Jordan ``A⁻¹ B`` on Fractions."""
    n = len(A)
    M = [A[i][:] + B[i][:] for i in range(n)]
    for i in range(n):
        p = next(k for k in range(i, n) if M[k][i] != 0)
        M[i], M[p] = M[p], M[i]
        piv = M[i][i]
        M[i] = [v / piv for v in M[i]]
        for k in range(n):
            if k != i and M[k][i] != 0:
                f = M[k][i]
                M[k] = [a - f * b for a, b in zip(M[k], M[i])]
    return [row[n:] for row in M]


def exact_woodbury(x0, P, H, r):
    """Exact (rational) ``x0 + P Hᵀ S⁻¹ r`` and ``P − P Hᵀ S⁻¹ H P``, ``S = H P Hᵀ + I``, of the float inputs;
    in exact arithmetic this *is* the information form ``(P⁻¹ + HᵀH)⁻¹``."""
    Pf, Hf, rf = _fr(P), _fr(H), _fr(np.asarray(r)[:, None])
    HP = _mm(Hf, Pf)
    S = _mm(HP, [list(c) for c in zip(*Hf)])
    for i in range(len(S)):
        S[i][i] += 1
    Sinv_HP = _solve(S, HP)  # S⁻¹ H P (m x n)
    PHt = [list(c) for c in zip(*HP)]
    dx = _mm(PHt, _solve(S, rf))
    x = np.array([float(v[0]) for v in dx]) + x0
    KHP = _mm(PHt, Sinv_HP)
    Pp = np.array([[float(a - b) for a, b in zip(r1, r2)] for r1, r2 in zip(Pf, KHP)])
    return x, Pp


def rel(a, b):
    return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


def kalman_update(x, P, C, V, z, d=0.0):
    """The textbook Kalman update for ``z = C x + d + v``, ``v ~ N(0, V)``."""
    S = C @ P @ C.T + V
    K = P @ C.T @ np.linalg.inv(S)
    nu = z - C @ x - d
    return x + K @ nu, (np.eye(len(x)) - K @ C) @ P, float(nu @ np.linalg.solve(S, nu))


# ================================================================ 1. measurement-space LM == information form

CASES = [(lo, seed) for lo in (-4.0, -6.0, -8.0) for seed in (0, 1, 2)]  # κ(P̃) = 1e6, 1e8, 1e10


@pytest.mark.parametrize("lo,seed", CASES)
def test_map_update_equals_information_form_linear(lo, seed):
    prob = Linear(seed, lo)
    assert np.linalg.cond(prob.P) > 0.5 * 10 ** (2 - lo)
    res = map_update(prob.x0, prob.P, prob.measure, max_iterations=200, step_tolerance=1e-12)
    x_ref, P_ref = information_update(prob.x0, prob.P, prob.measure)
    x_own, P_own = information_form(prob)
    r0, H = prob.measure(prob.x0)
    x_ex, P_ex = exact_woodbury(prob.x0, prob.P, H, r0)
    # The plain information form inverts P̃ and loses about log10 κ digits itself: at κ = 1e10 it is only good
    # to a few 1e-9 (the exact reference shows whose error that is), hence 1e-8 against it there.
    tol_ref = 1e-9 if lo > -8 else 1e-8
    for x, P, tol in ((x_ref, P_ref, tol_ref), (x_own, P_own, tol_ref), (x_ex, P_ex, 1e-9)):
        assert rel(res.X, x) < tol
        assert rel(res.P, P) < tol
    # against the exact solution map_update's Woodbury posterior is far better than 1e-9 ...
    assert rel(res.P, P_ex) < 1e-11
    # ... and its optimum is the MAP: zero gradient of eq. 13 (prior-std units) and the exact cost
    assert np.max(np.abs(whitened_gradient(prob, res.X))) < 1e-6
    assert abs(cost(prob, res.X) - cost(prob, x_ex)) <= 1e-12 * cost(prob, x_ex)
    assert np.allclose(res.P, res.P.T, rtol=0, atol=0)
    assert np.all(np.linalg.eigvalsh(P_ex) > 0)


def test_arm_jacobian_matches_finite_differences():
    """The nonlinear fixture's Jacobian is right (else both solvers would share a wrong fixed point)."""
    X = np.array([0.7, -0.4, 0.31, 0.22, 0.05, -0.02])
    _, J = arm(X)
    h = 1e-6
    Jfd = np.column_stack([(arm(X + h * e)[0] - arm(X - h * e)[0]) / (2 * h) for e in np.eye(6)])
    np.testing.assert_allclose(J, Jfd, rtol=0, atol=1e-9)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_map_update_equals_information_form_nonlinear(seed):
    prob = Arm(seed)
    res = map_update(prob.x0, prob.P, prob.measure, max_iterations=300, step_tolerance=1e-12, keep_log=True)
    accepted = sum(e["candidate_cost"] <= e["cost"] for e in res.log)
    assert accepted >= 5, "the problem must need several LM steps"
    assert cost(prob, res.X) < 0.05 * cost(prob, prob.x0)
    x_ref, P_ref = information_update(prob.x0, prob.P, prob.measure, iterations=300)
    x_own, P_own = information_form(prob, iterations=300)
    for x, P in ((x_ref, P_ref), (x_own, P_own)):
        assert rel(res.X, x) < 1e-9
        assert rel(res.P, P) < 1e-9
    assert np.max(np.abs(whitened_gradient(prob, res.X))) < 1e-6
    # posterior = eq. 14 with J at map_update's own optimum, exactly
    r, H = prob.measure(res.X)
    _, P_ex = exact_woodbury(res.X, prob.P, H, r)
    assert rel(res.P, P_ex) < 1e-9  # P̃ − BᵀB cancels: the posterior is 1e-5 of the prior along the data


def test_lm_converges_below_cost_rounding_on_linear_problem():
    prob = Linear(28, -4.0)  # κ(P̃) = 1e6, the same generator as above (seeds 4, 16, 20 behave alike)
    res = map_update(prob.x0, prob.P, prob.measure, max_iterations=200, step_tolerance=1e-12)
    r0, H = prob.measure(prob.x0)
    x_ex, _ = exact_woodbury(prob.x0, prob.P, H, r0)
    err = (prob.U.T @ (res.X - x_ex)) / np.sqrt(prob.ev)  # prior-std units (it stalled ~2.7e-8 short before steps within E's rounding were accepted)
    assert res.status is Status.CONVERGED
    assert rel(res.X, x_ex) < 1e-9 and np.max(np.abs(err)) < 1e-10


# ================================================================ 2. reduction to the Kalman filter

@pytest.mark.parametrize("lo", [-4.0, -8.0])
def test_one_iteration_is_the_kalman_update(lo):
    """With ``λ0 = 1e-12`` the first LM step solves ``((1+λ)P̃⁻¹ + HᵀH) δ = Hᵀr``. In prior-whitened
    coordinates ``u = L⁻¹δ`` it is ``((1+λ)I + M) u = b`` with ``M = LᵀHᵀHL ⪰ 0``, so
    ``‖u_λ − u_0‖ ≤ λ/(1+λ) ‖u_0‖``: damping moves the step by at most 1e-12 of itself (in prior stds),
    three decades under the 1e-9 asserted; the bound is checked below at a λ where it is visible."""
    prob = Linear(7, lo)
    res = map_update(prob.x0, prob.P, prob.measure, max_iterations=1, lambda0=1e-12)
    x_kf, P_kf, nis = kalman_update(prob.x0, prob.P, prob.C, prob.V, prob.z)
    assert res.iterations == 1 and res.status is Status.MAX_ITERATIONS
    assert rel(res.X - prob.x0, x_kf - prob.x0) < 1e-9
    assert rel(res.P, P_kf) < 1e-9
    assert res.nis == pytest.approx(nis, rel=1e-9)

    def whiten(d):
        return (prob.U.T @ d) / np.sqrt(prob.ev)

    u0 = whiten(x_kf - prob.x0)
    for lam in (1e-4, 1e-2):
        res_l = map_update(prob.x0, prob.P, prob.measure, max_iterations=1, lambda0=lam)
        dev = np.linalg.norm(whiten(res_l.X - x_kf))
        assert dev <= lam / (1 + lam) * np.linalg.norm(u0) * (1 + 1e-6) + 1e-9
        assert dev >= 1e-3 * lam * np.linalg.norm(u0)  # the damping is really there (the bound is not vacuous)


SENSOR_DRIFT = 0.004
SEG_JERK = 3.0


def tiny_model():
    """One hinge segment read by two linear goniometers; the second one's bias is the only state parameter."""
    return load_model({
        "segments": [{"name": "arm", "joint": "hinge", "jerk_std": SEG_JERK}],
        "sensors": [
            {"name": "g1", "type": "goniometer", "joint": "arm", "coord": "angle", "gain": 1.3, "bias": 0.1,
             "noise": 0.02},
            {"name": "g2", "type": "goniometer", "joint": "arm", "coord": "angle", "gain": 0.8, "bias": -0.2,
             "bias_std": 0.05, "noise": 0.03},
        ],
    })


def test_predict_then_map_update_is_a_kalman_filter():
    model = tiny_model()
    options = EstimationOptions(jerk_std=100.0, sensor_drift=SENSOR_DRIFT)  # the segment overrides jerk_std
    L = build_layout(model.body, model.sensors, options)
    assert (L.n, L.nparams, L.size, L.G.shape[1]) == (1, 1, 4, 0)
    assert L.params.names == ("g2.bias",)
    nb = float(L.N[0, 0])
    assert abs(nb) == pytest.approx(1.0)
    # readings z_i = C_i X + d_i + v_i (bias = -0.2 + 0.05·N·β), written from the goniometer model
    C = np.array([[1.3, 0.0, 0.0, 0.0], [0.8, 0.0, 0.0, 0.05 * nb]])
    d = np.array([0.1, -0.2])
    noise = np.array([0.02, 0.03])

    def A_Q(dt):
        A = np.eye(4)
        A[0, 1], A[0, 2], A[1, 2] = dt, dt * dt / 2, dt
        Q = np.zeros((4, 4))
        Q[:3, :3] = SEG_JERK**2 * np.array([[dt**5 / 20, dt**4 / 8, dt**3 / 6],
                                            [dt**4 / 8, dt**3 / 3, dt**2 / 2],
                                            [dt**3 / 6, dt**2 / 2, dt]])
        Q[3, 3] = nb * (SENSOR_DRIFT / 0.05) ** 2 * nb * dt
        return A, Q

    rng = np.random.default_rng(3)
    T = 30
    t = np.cumsum(np.r_[0.0, rng.uniform(0.005, 0.03, T - 1)])
    theta = 0.6 * np.sin(3 * t) + 0.2
    bias2 = -0.2 + 0.04
    z = np.column_stack([1.3 * theta + 0.1, 0.8 * theta + bias2]) + noise * rng.standard_normal((T, 2))
    present = np.ones((T, 2), bool)
    present[5:9, 1] = False
    present[12] = False
    present[18, 0] = False

    jerk_var = jerk_variances(L, options.jerk_std)
    beta_rate = beta_drift_rate(L)
    X = np.array([0.1, 0.0, 0.0, 0.0])
    P = np.diag([0.3**2, 1.0, 10.0**2, 1.0])
    x_kf, P_kf = X.copy(), P.copy()
    statuses = set()
    for k in range(T):
        if k:
            dt = t[k] - t[k - 1]
            X, P = predict(L, X, P, dt, jerk_var, beta_rate)
            A, Q = A_Q(dt)
            x_kf, P_kf = A @ x_kf, A @ P_kf @ A.T + Q
            assert rel(X, x_kf) < 1e-12 and rel(P, P_kf) < 1e-12
        rows = np.flatnonzero(present[k])
        frame = _Frame(L, [(i, z[k, i : i + 1]) for i in rows], True)
        if rows.size:  # the filter's measure is the linear model above, whitened
            r_f, H_f = frame.measure(X)
            np.testing.assert_allclose(H_f, C[rows] / noise[rows, None], rtol=1e-14, atol=1e-14)
            np.testing.assert_allclose(r_f, (z[k, rows] - C[rows] @ X - d[rows]) / noise[rows], rtol=1e-12,
                                       atol=1e-12)
        res = map_update(X, P, frame.measure, max_iterations=10, step_tolerance=0.1, lambda0=1e-12)
        statuses.add(res.status)
        if rows.size:
            x_kf, P_kf, nis = kalman_update(x_kf, P_kf, C[rows], np.diag(noise[rows] ** 2), z[k, rows], d[rows])
            assert res.nis == pytest.approx(nis, rel=1e-9)
        else:
            assert res.status is Status.NO_READINGS
        X, P = res.X, res.P
        assert rel(X, x_kf) < 1e-9, k
        assert rel(P, P_kf) < 1e-9, k
    assert Status.NO_READINGS in statuses and Status.CONVERGED in statuses
    assert abs(X[0] - theta[-1]) < 0.05  # and it tracks


# ================================================================ 3. the process model

F3 = np.diag([1.0, 1.0], 1)  # (θ, θ', θ'')' = F (θ, θ', θ'') + L·jerk
L3 = np.array([[0.0], [0.0], [1.0]])


@pytest.mark.parametrize("dt", [1e-3, 1e-2, 0.1, 1.0, 2.5])
@pytest.mark.parametrize("var", [1.0, 37.5])
def test_jerk_blocks_is_the_exact_discretisation(dt, var):
    A, Q = jerk_blocks(dt, var)
    np.testing.assert_allclose(A, expm(F3 * dt), rtol=1e-14, atol=0)
    # Van Loan: expm([[-F, L Lᵀσ²], [0, Fᵀ]] dt) = [[·, Φ⁻¹Q], [0, Φᵀ]]
    M = np.zeros((6, 6))
    M[:3, :3], M[:3, 3:], M[3:, 3:] = -F3, var * L3 @ L3.T, F3.T
    E = expm(M * dt)
    Phi = E[3:, 3:].T
    np.testing.assert_allclose(Phi, A, rtol=1e-14, atol=1e-14)
    np.testing.assert_allclose(Q, Phi @ E[:3, 3:], rtol=1e-12, atol=0)
    # direct quadrature of ∫₀^dt e^{Fs} L Lᵀ e^{Fᵀs} ds σ²
    Qq, _ = quad_vec(lambda s: expm(F3 * s) @ L3 @ L3.T @ expm(F3 * s).T, 0.0, dt, epsabs=0, epsrel=1e-14)
    np.testing.assert_allclose(Q, var * Qq, rtol=1e-12, atol=0)
    # the paper's eqs. 3-4: acceleration-noise variance σ² dt in the (θ'', θ'') entry
    assert Q[2, 2] == pytest.approx(var * dt, rel=1e-15)


def test_jerk_blocks_vector_of_variances():
    var = np.array([0.5, 2.0, 9.0])
    A, Q = jerk_blocks(0.02, var)
    assert Q.shape == (3, 3, 3)
    for j, v in enumerate(var):
        np.testing.assert_allclose(Q[:, :, j], jerk_blocks(0.02, float(v))[1], rtol=1e-15, atol=0)


def layered_model():
    return load_model({
        "segments": [{"name": "a", "joint": "hinge"},
                     {"name": "b", "parent": "a", "joint": "euler", "sequence": "xy", "jerk_std": 7.0}],
        "sensors": [
            {"name": "ga", "type": "goniometer", "joint": "a", "coord": "angle", "noise": 0.02},
            {"name": "gbx", "type": "goniometer", "joint": "b", "coord": "x", "noise": 0.02},
            {"name": "gby", "type": "goniometer", "joint": "b", "coord": "y", "noise": 0.02},
            {"name": "ga2", "type": "goniometer", "joint": "a", "coord": "angle", "gain": 0.9, "gain_std": 0.1,
             "bias": 0.3, "bias_std": 0.05, "noise": 0.03, "drift": 0.01},
            {"name": "gb2", "type": "goniometer", "joint": "b", "coord": "y", "bias": 0.1, "bias_std": 0.05,
             "noise": 0.03},
        ],
    })


def dense_A(n, r, dt):
    blk = np.array([[1.0, dt, dt * dt / 2], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])
    A = np.eye(3 * n + r)
    A[: 3 * n, : 3 * n] = np.kron(blk, np.eye(n))
    return A


def test_predict_equals_dense_propagation():
    model = layered_model()
    options = EstimationOptions(jerk_std=20.0, sensor_drift=0.002)
    L = build_layout(model.body, model.sensors, options)
    n, r = L.n, L.nparams
    assert n == 3 and r == 3 and L.size == 12
    rng = np.random.default_rng(5)
    X = rng.standard_normal(L.size)
    M = rng.standard_normal((L.size, L.size))
    P = M @ M.T + 0.1 * np.eye(L.size)
    dt = 0.017
    A = dense_A(n, r, dt)
    unit = np.array([[dt**5 / 20, dt**4 / 8, dt**3 / 6], [dt**4 / 8, dt**3 / 3, dt**2 / 2],
                     [dt**3 / 6, dt**2 / 2, dt]])
    jv = np.array([20.0**2, 7.0**2, 7.0**2])  # option, then the segment override for b's two coordinates
    np.testing.assert_allclose(jerk_variances(L, options.jerk_std), jv, rtol=1e-15)
    drift = np.array([0.01, 0.01, 0.002]) / np.array([0.1, 0.05, 0.05])  # per prior std
    Qb = L.N.T @ np.diag(drift**2) @ L.N  # Nᵀ diag(d²/σ_p²) N
    np.testing.assert_allclose(beta_drift_rate(L), Qb, rtol=1e-12, atol=1e-15)
    R = rng.standard_normal((r, r))
    for beta_rate, Qbeta in ((beta_drift_rate(L), Qb * dt), (R @ R.T, R @ R.T * dt), (None, np.zeros((r, r)))):
        Q = np.zeros((L.size, L.size))
        Q[: 3 * n, : 3 * n] = np.kron(unit, np.diag(jv))
        Q[3 * n :, 3 * n :] = Qbeta
        Xp, Pp = predict(L, X, P, dt, jerk_variances(L, options.jerk_std), beta_rate)
        np.testing.assert_allclose(Xp, A @ X, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(Pp, A @ P @ A.T + Q, rtol=1e-12, atol=1e-13)
    np.testing.assert_allclose(predict_rows(L, M, dt), A @ M, rtol=1e-12, atol=1e-14)
    # the inputs are not modified
    X0, P0 = X.copy(), P.copy()
    predict(L, X, P, dt, jv, beta_drift_rate(L))
    assert np.array_equal(X, X0) and np.array_equal(P, P0)


def test_paper_special_case_acceleration_noise():
    """From P = 0 the predicted θ'' variance is σ² dt (paper eq. 4's Ω_θ) and the paper's A (eq. 3) is the
    first-order part of A (the dt²/2 term is second order)."""
    model = tiny_model()
    L = build_layout(model.body, model.sensors, EstimationOptions())
    for dt in (0.004, 0.01, 0.033):
        _, Pp = predict(L, np.zeros(4), np.zeros((4, 4)), dt, np.array([SEG_JERK**2]), None)
        assert Pp[2, 2] == pytest.approx(SEG_JERK**2 * dt, rel=1e-14)
        assert Pp[3, 3] == 0.0  # parameters held when beta_rate is None
        A_paper = np.eye(4)
        A_paper[0, 1] = A_paper[1, 2] = dt
        A = predict_rows(L, np.eye(4), dt)
        diff = np.zeros((4, 4))
        diff[0, 2] = dt * dt / 2
        np.testing.assert_allclose(A - A_paper, diff, rtol=0, atol=1e-17)


# ================================================================ 4. status and log

def test_status_members_have_readable_messages():
    names = {s.name for s in Status}
    assert {"CONVERGED", "MAX_ITERATIONS", "NO_READINGS", "STALLED"} <= names
    msgs = [s.message for s in Status]
    for s in Status:
        assert isinstance(s.message, str) and len(s.message) > 15 and " " in s.message
    assert len(set(msgs)) == len(msgs)


def test_log_costs_never_increase_and_are_the_map_cost():
    prob = Arm(3)  # a start from which LM both accepts and rejects steps
    res = map_update(prob.x0, prob.P, prob.measure, max_iterations=300, step_tolerance=1e-10, keep_log=True,
                     lambda0=1e-6)
    log = res.log
    assert len(log) == res.iterations > 3
    r0, _ = prob.measure(prob.x0)
    assert log[0]["cost"] == pytest.approx(float(r0 @ r0), rel=1e-12)  # E at the prediction
    tol = lambda c: COST_ROUNDING * max(c, 1.0)  # noqa: E731  (the documented acceptance rule)
    accepted = [e["accepted"] for e in log]
    assert accepted == [e["candidate_cost"] <= e["cost"] + tol(e["cost"]) for e in log]
    assert any(accepted) and not all(accepted), "the problem must exercise both accepted and rejected steps"
    for a, b, ok in zip(log, log[1:], accepted):
        assert b["cost"] <= a["cost"] + tol(a["cost"])
        assert b["cost"] == (a["candidate_cost"] if ok else a["cost"])
        assert (b["lambda"] <= a["lambda"]) if ok else (b["lambda"] > a["lambda"])
    final = log[-1]["candidate_cost"] if accepted[-1] else log[-1]["cost"]
    assert res.cost == final
    assert res.cost == pytest.approx(cost(prob, res.X), rel=1e-9)  # the logged cost is eq. 13
    assert [e["iteration"] for e in log] == list(range(1, len(log) + 1))


def undamped_bound(e):
    """A bound on the logged step's length without the damping: ``1 + λ`` times the damped one."""
    return e["step"] * (1.0 + e["lambda"])


def test_converged_when_step_below_tolerance():
    prob = Linear(4, -6.0)
    res = map_update(prob.x0, prob.P, prob.measure, max_iterations=50, step_tolerance=0.1, keep_log=True)
    assert res.status is Status.CONVERGED
    assert undamped_bound(res.log[-1]) < 0.1 and res.log[-1]["candidate_cost"] <= res.log[-1]["cost"]
    # it stopped at the first accepted step under the tolerance
    for e in res.log[:-1]:
        assert undamped_bound(e) >= 0.1 or e["candidate_cost"] > e["cost"]
    x_kf, _, _ = kalman_update(prob.x0, prob.P, prob.C, prob.V, prob.z)
    assert np.max(np.abs((prob.U.T @ (res.X - x_kf)) / np.sqrt(prob.ev))) < 0.1  # within the tolerance


def test_a_step_small_only_because_it_was_damped_is_not_convergence():
    """One reading z = exp(x) of e² (noise 0.1) under a prior N(0, 300²): from x = 0 the Gauss-Newton step
    overshoots far uphill, and after the rejections the damping (1 + λ up to 1e8 on the prior term) shrinks the
    step to thousandths of a prior std. Taken as convergence, that stopped at x = 0.53 with cost 3242; the
    optimum is x = 2 (the prior's pull is ~1e-5 there)."""
    def measure(x):
        e = np.exp(x[0])
        return np.array([(np.e**2 - e) / 0.1]), np.array([[e / 0.1]])

    res = map_update(np.zeros(1), np.array([[300.0**2]]), measure, max_iterations=50, step_tolerance=0.1,
                     keep_log=True)
    assert res.status is Status.CONVERGED
    assert res.X[0] == pytest.approx(2.0, abs=1e-4) and res.cost < 1e-3
    # the case is the one described: an accepted step below the tolerance, but only because of the damping
    early = [e for e in res.log[:-1] if e["accepted"] and e["step"] < 0.1]
    assert early and all(undamped_bound(e) >= 0.1 for e in early)
    assert max(e["lambda"] for e in early) >= 1e6


def test_max_iterations_far_from_optimum():
    prob = Arm(1)
    res = map_update(prob.x0, prob.P, prob.measure, max_iterations=1, step_tolerance=0.1, keep_log=True)
    assert res.status is Status.MAX_ITERATIONS and res.iterations == 1 and len(res.log) == 1
    assert res.log[0]["step"] >= 0.1
    assert np.max(np.abs(whitened_gradient(prob, res.X))) > 1.0  # genuinely not at the optimum


def test_no_readings_returns_the_prediction():
    prob = Linear(0, -6.0)
    empty = lambda X: (np.zeros(0), np.zeros((0, X.size)))  # noqa: E731
    res = map_update(prob.x0, prob.P, empty, keep_log=True)
    assert res.status is Status.NO_READINGS and res.iterations == 0 and res.log == []
    assert np.array_equal(res.X, prob.x0) and np.array_equal(res.P, prob.P)
    # and through the filter's own frame with nothing present
    model = tiny_model()
    L = build_layout(model.body, model.sensors, EstimationOptions())
    X, P = np.array([0.2, 0.1, 0.0, 0.3]), np.diag([0.1, 1.0, 4.0, 1.0])
    res = map_update(X, P, _Frame(L, [], True).measure)
    assert res.status is Status.NO_READINGS
    assert np.array_equal(res.X, X) and np.array_equal(res.P, P)


def test_stalled_keeps_the_best_point():
    """A Jacobian of the wrong sign makes every step go uphill: all are rejected and the prediction is kept."""
    prob = Linear(2, -4.0)

    def wrong(X):
        r, H = prob.measure(X)
        return r, -H

    res = map_update(prob.x0, prob.P, wrong, max_iterations=100, keep_log=True)
    assert res.status is Status.STALLED
    assert all(e["candidate_cost"] > e["cost"] for e in res.log)
    assert np.array_equal(res.X, prob.x0)


def test_the_updates_cholesky_is_scipys_and_refuses_an_indefinite_matrix():
    """map_update factors its m x m matrices with LAPACK directly (update._cholesky, _cho_solve): the same floats
    as scipy's cho_factor / cho_solve, and LinAlgError for a matrix that is not positive definite, as theirs."""
    from scipy.linalg import cho_factor, cho_solve

    from kinefuse.estimation.update import _cho_solve, _cholesky

    rng = np.random.default_rng(3)
    for m in (1, 7, 117):
        A = rng.standard_normal((m, m))
        S = A @ A.T + np.eye(m)
        b, B = rng.standard_normal(m), rng.standard_normal((m, 4))
        c, ref = _cholesky(S), cho_factor(S, lower=True)
        assert np.array_equal(np.tril(c), np.tril(ref[0]))
        assert np.array_equal(_cho_solve(c, b), cho_solve(ref, b))
        assert np.array_equal(_cho_solve(c, B), cho_solve(ref, B))
        assert np.allclose(np.tril(c) @ np.tril(c).T, S, rtol=1e-12, atol=1e-12 * m)
    S = np.diag([1.0, -1.0, 2.0])
    with pytest.raises(np.linalg.LinAlgError):
        _cholesky(S)
    with pytest.raises(np.linalg.LinAlgError):
        cho_factor(S, lower=True)


@pytest.mark.parametrize("seed", range(3))
def test_map_update_takes_the_callers_products(seed):
    """``initial`` may carry ``H P̃`` and ``H P̃ Hᵀ`` (the filter's gate has both): the update is the same floats as
    when it computes them itself, on the nonlinear arm, with the posterior at the optimum and at the prediction."""
    prob = Arm(seed)
    r, H = prob.measure(prob.x0)
    HP = H @ prob.P
    for at_prediction in (False, True):
        kw = dict(covariance_at_prediction=at_prediction, linearise_last_step=at_prediction, keep_log=True)
        own = map_update(prob.x0, prob.P, prob.measure, **kw)
        for initial in ((r, H), (r, H, HP), (r, H, HP, HP @ H.T)):
            given = map_update(prob.x0, prob.P, prob.measure, initial=initial, **kw)
            np.testing.assert_array_equal(given.X, own.X)
            np.testing.assert_array_equal(given.P, own.P)
            assert given.nis == own.nis and given.iterations == own.iterations


@pytest.mark.parametrize("seed", [0, 1])
def test_the_results_gain_factors_give_the_posteriors_P_Ht(seed):
    """``UpdateResult.gain = (Bᵀ, L)``: ``Bᵀ L⁻¹`` is the posterior's ``P Hᵀ`` (with ``H`` the Jacobian it was
    computed with), which the filter's held-combination update takes instead of a product with ``P``; on the
    nonlinear arm, with the posterior at the optimum and at the prediction."""
    from scipy.linalg import solve_triangular

    prob = Arm(seed)
    for at_prediction in (False, True):
        res = map_update(prob.x0, prob.P, prob.measure, covariance_at_prediction=at_prediction,
                         linearise_last_step=at_prediction)
        Bt, L = res.gain
        K = Bt @ solve_triangular(L, np.eye(L.shape[0]), lower=True)
        # (to the rounding of P = P̃ − BᵀB, whose cancellation P Hᵀ carries: about 1e-9 of the largest entry)
        np.testing.assert_allclose(K, res.P @ res.H.T, rtol=0, atol=1e-8 * np.abs(K).max())


def test_the_d_update_from_the_gates_held_jacobian_is_the_recomputed_one(monkeypatch):
    """The filter's D update (``D − Bᵀ L⁻¹ (H D + ∂r/∂α)``) takes the gate's ``H D + ∂r/∂α`` when its Jacobian is
    the prediction's: fullbody from markers, 0.5 s, with an outlier dropped by the gate in some frames, gives the
    estimates and stds of every frame's product made again (the gate's kept from no frame), to rounding."""
    import kinefuse.estimation.filter as kf
    from kinefuse.api import estimate
    from kinefuse.io.recording import Recording
    from kinefuse.sensors import load_model
    from kinefuse.sim.simulate import SimOptions, simulate

    model = load_model("fullbody")
    sim = simulate(model, SimOptions(duration=0.5, rate=100, seed=3))
    rec = sim.recording
    name = next(s.name for s in model.sensors if s.kind == "marker")
    values = rec.values.copy()
    values[20::9, rec.columns.index(f"{name}.x")] += 0.3  # (30 cm off: far outside the gate, dropped)
    rec = Recording(rec.time, rec.columns, values)
    a = estimate(model, rec)
    assert a.summary["rejected"].get(name, 0) >= 3
    gate, used = kf._gate, []

    def without_held(*args, **kwargs):
        out = gate(*args, **kwargs)
        used.append(out[0].gate_held is not None)
        out[0].gate_held = None
        return out

    monkeypatch.setattr(kf, "_gate", without_held)
    b = estimate(model, rec)
    assert sum(used) > 40  # (the gate had made it for most frames)
    # (where the gate dropped readings, the kept rows of the whole product against the product of the kept rows:
    # BLAS may round a row differently within a product of fewer rows)
    np.testing.assert_allclose(a.output.mean, b.output.mean, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(a.output.std, b.output.std, rtol=1e-12, atol=1e-15)
