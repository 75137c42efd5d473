"""The per-frame measurement update: MAP by Levenberg-Marquardt (paper eq. 13) and the posterior (eq. 14).

Given the prediction ``X̃, P̃`` and the frame's readings ``z`` (only those present: missing readings are
masked out before this point), minimise

    E(X) = (X − X̃)ᵀ P̃⁻¹ (X − X̃) + r(X)ᵀ V⁻¹ r(X)

then ``P⁻¹ = P̃⁻¹ + Hᵀ V⁻¹ H`` with ``H`` at the optimum (eq. 14) or, by choice, at the prediction.
The step is taken in measurement space: with the LM damping
on the prior term, ``((1 + λ) P̃⁻¹ + Hᵀ V⁻¹ H) δ = −P̃⁻¹ (X − X̃) + Hᵀ V⁻¹ r``, and since every iterate keeps
``X − X̃ = P̃ y`` the step needs no inverse of ``P̃`` (whose eigenvalues span many decades) and only
``m x m`` solves (``m`` residuals). The posterior is ``P = P̃ − B ᵀ B`` with ``B = L_S⁻¹ H P̃`` and
``L_S L_Sᵀ = H P̃ Hᵀ + V`` (Woodbury: the same matrix as eq. 14). :func:`information_update` is the plain
information form, kept as the reference the tests compare against. With the posterior at the prediction, the
evaluation that would only confirm a step already below the tolerance can be skipped (``linearise_last_step``).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from scipy.linalg.blas import dtrsm
from scipy.linalg.lapack import dpotrf, dpotrs

from . import dense

COST_ROUNDING = 1e-13
"""a step is accepted when ``E_new <= E + COST_ROUNDING * max(E, 1)`` (E's own rounding)"""
LINEARISATION_TOLERANCE = 1e-2
"""``linearise_last_step``: a step is taken unevaluated only when the error of its linearised cost ``E_lin``,
extrapolated from the last evaluated step (``e' = e (s'/s)²``, ``e = |r(x + δ) − (r − H δ)|`` of that step of
length ``s``; cost error ``2 |r − H δ'| e' + e'²``), is below this (chi-square units) and below half the
decrease ``E − E_lin`` that the linearisation promises (so that the evaluation would have accepted the step)"""

REJECTION_DAMPING = 1e-3
"""the damping ``λ`` after a rejected step when it was 0 (``lambda0 = 0``, the default: the first step is
Gauss-Newton's, from the prediction the Kalman filter's update, and so are the steps after it until one is
rejected); a ``λ > 0`` is multiplied by 10 on a rejection and divided by 10 (down to 1e-9) on an acceptance"""

CONTRACTION = 0.5
"""``stop_on_contraction``: a step may also be the last when it is below this fraction of the step before it and
the step after it, extrapolated by their ratio (``s² / s_last``), is below ``step_tolerance``"""

CHORD_NONLINEARITY = 0.05
"""``chord``: the step matrix is kept only while the last evaluated step's linearisation error, relative to its
length, ``|r(x + δ) − (r − H δ)| / s``, is below this: H then moved by about twice that over the step (relative to
the step), and a chord step is nearly the exact one. The first steps' errors over 5-8 s trials, roughly (10-90 %
of frames, against a typical first step): fullbody 0.02-0.04, arm7 0.01-0.03, the IMU chain of
test_magnetometer_bias 0.15-0.7 (where the chord would cost steps)"""

Measure = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]
"""``X -> (r_w, H_w)``: whitened residuals ``V^{-1/2} r`` (m,) and Jacobian ``V^{-1/2} H`` (m, N)."""


def _cholesky(S: np.ndarray, overwrite: bool = False) -> np.ndarray:
    """The lower Cholesky factor of ``S`` in the lower triangle of a copy (the upper triangle is ``S``'s), by
    LAPACK's dpotrf directly: scipy's ``cho_factor`` adds checks and wrapping that cost about as much as the
    factorisation itself at these sizes (m of 20 to 150), and an update makes three or four of them. Raises
    ``LinAlgError`` where ``S`` is not positive definite, as ``cho_factor`` does. ``overwrite``: in ``S`` itself
    where it is Fortran-ordered (no copy)."""
    c, info = dpotrf(S, lower=1, clean=0, overwrite_a=int(overwrite))
    if info != 0:
        raise np.linalg.LinAlgError(f"{info}-th leading minor not positive definite" if info > 0 else
                                    f"dpotrf: illegal value in argument {-info}")
    return c


def times_P(H: np.ndarray, P: np.ndarray, columns: tuple[slice, ...] | None = None) -> np.ndarray:
    """``H P`` with only the column blocks ``columns`` of ``H`` (those that may be nonzero; None: all): a marker
    frame's Jacobian is zero in the rates' and accelerations' columns (a third of ``fullbody``'s), and so is
    the product's share of them."""
    if columns is None:
        return H @ P
    out = H[:, columns[0]] @ P[columns[0]]
    for c in columns[1:]:
        out += H[:, c] @ P[c]
    return out


def times_Ht(A: np.ndarray, H: np.ndarray, columns: tuple[slice, ...] | None = None) -> np.ndarray:
    """``A Hᵀ`` with only the column blocks ``columns`` of ``H`` (:func:`times_P` of ``A`` and ``Hᵀ``)."""
    return times_P(A, H.T, columns)


def _cho_solve(c: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``S⁻¹ b`` from :func:`_cholesky`'s factor (LAPACK dpotrs)."""
    return dpotrs(c, b, lower=1)[0]


class Status(enum.Enum):
    CONVERGED = ("the step, undamped, fell below step_tolerance prior standard deviations (or was predicted to "
                 "by the contraction of the last two)")
    MAX_ITERATIONS = "max_iterations reached before the step fell below step_tolerance"
    NO_READINGS = "no readings in this frame: the prediction is the estimate"
    STALLED = "no step reduced the cost (damping exhausted); the best point is kept"

    @property
    def message(self) -> str:
        return self.value


@dataclass(frozen=True, eq=False)
class UpdateResult:
    X: np.ndarray
    P: np.ndarray
    status: Status
    iterations: int
    cost: float  # E at the optimum
    nis: float  # normalised innovation squared at the prediction, r̃ᵀ S⁻¹ r̃
    innovation: np.ndarray  # whitened residuals at the prediction
    S_diag: np.ndarray  # diag of the whitened innovation covariance H P̃ Hᵀ + I at the prediction
    log: list[dict] = field(default_factory=list)
    H: np.ndarray | None = None  # whitened Jacobian the posterior was computed with
    r: np.ndarray | None = None  # whitened residuals at the optimum
    # (Bᵀ, L) of the posterior (:func:`woodbury_posterior`, L in its lower triangle): with them the posterior's
    # P Hᵀ, which is the gain P̃ Hᵀ S⁻¹, is Bᵀ L⁻¹, an N x m product instead of one with the N x N P
    gain: tuple[np.ndarray, np.ndarray] | None = None
    # P̃⁻¹ (X − X̃): every accepted step moves X by P̃ dy and this by dy (the filter's relinearisation reads it:
    # the Rauch-Tung-Striebel means from it without factoring P̃, see smoother.rts_means); None with no readings
    y: np.ndarray | None = None


def map_update(
    X_pred: np.ndarray, P_pred: np.ndarray, measure: Measure, max_iterations: int = 10,
    step_tolerance: float = 0.1, lambda0: float = 0.0, keep_log: bool = False,
    initial: tuple[np.ndarray, ...] | None = None, covariance_at_prediction: bool = False,
    linearise_last_step: bool = False, stop_on_contraction: bool = False, chord: bool = False,
    columns: tuple[slice, ...] | None = None, overwrite_initial: bool = False, overwrite_prediction: bool = False,
) -> UpdateResult:
    """``initial``: ``measure(X_pred)`` if the caller has it already, optionally with ``H P̃`` as a third item and
    ``H P̃ Hᵀ`` as a fourth. ``columns``: the column blocks in which ``measure``'s Jacobians may be nonzero (the
    products with them take only those, :func:`times_P`; None: all). ``overwrite_initial``: ``initial``'s
    ``H P̃`` may be overwritten (by the posterior's ``Bᵀ``; the filter does not use it again), as the products
    made here are; ``overwrite_prediction``: ``P_pred``'s array may become the posterior's (the caller does not
    use ``P̃`` after the update). ``covariance_at_prediction``: evaluate
    the Jacobian of the posterior information at ``X_pred`` instead of the optimum (see
    ``EstimationOptions.information_at``).

    ``chord``: a step after the first may keep the ``H P̃`` and ``H P̃ Hᵀ`` of an earlier Jacobian (at first
    the prediction's) and take only the gradient ``−P̃⁻¹ (x − x̃) + Hᵀ r`` at the current point: a chord
    (frozen-matrix) Gauss-Newton step, ``(P̃⁻¹ + Hₛᵀ Hₛ)⁻¹ g``, whose fixed point ``g = 0`` is the same MAP. It
    saves the products with ``P̃`` (``m N²``) of that step. The matrix is kept only while the last evaluated step
    was near-linear (:data:`CHORD_NONLINEARITY`), where the chord step is nearly the exact one; after a rejected
    step every later step uses the current Jacobian, as without it.

    ``linearise_last_step`` (only with ``covariance_at_prediction``, whose posterior needs no Jacobian at the
    optimum): a proposed step that would be the last is taken without evaluating ``measure`` at its end, and the
    update stops there. A step is the last when it is below ``step_tolerance``, or, with
    ``stop_on_contraction``, when the step after it, extrapolated from the contraction of this step against the
    last accepted one (``s² / s_last``, for ``s < CONTRACTION · s_last``), would be: the iterations converge
    linearly, by that ratio, so the estimate is then within about ``s² / s_last`` prior stds of where the
    evaluated iterations would stop (which is within about the last step of the optimum). It is so taken when no
    step of this update has been rejected and an earlier step was evaluated and accepted whose
    linearisation error, extrapolated to the new step (quadratically in the step length), puts the error of the
    linearised cost below :data:`LINEARISATION_TOLERANCE` and below half the decrease it promises. A step small in prior stds is not enough on its own:
    after a gap in the readings the prior can be so wide that a 0.07-std step triples the cost that its
    linearisation predicts to vanish. The residuals and cost of a step so taken are those of the
    linearisation, ``r − H δ`` (whitened). The step itself, and so ``X`` and ``P``, are those that the
    confirming evaluation would have accepted; only if it would have rejected the step do the answers differ
    (by less than the step). ``iterations`` counts the steps proposed either way; ``measure`` is then called
    ``iterations`` times (with ``initial``, ``iterations − 1``) instead of once more; the log entry of the
    linearised step has ``"measured": False``. ``r`` and ``cost`` of the result are the linearised ones."""
    if linearise_last_step and not covariance_at_prediction:
        raise ValueError("linearise_last_step needs covariance_at_prediction (the posterior at the optimum needs "
                         "the Jacobian there)")
    if stop_on_contraction and not linearise_last_step:
        raise ValueError("stop_on_contraction needs linearise_last_step (the last step is taken unevaluated)")
    r, H = measure(X_pred) if initial is None else initial[:2]
    if r.size == 0:  # (P symmetrised as after an update: the filter relies on an exactly symmetric P)
        return UpdateResult(X_pred, (P_pred + P_pred.T) / 2, Status.NO_READINGS, 0, 0.0, 0.0, r, r, [], H, r)
    x = X_pred.copy()
    y = np.zeros_like(X_pred)
    H0 = H
    given = initial is not None and len(initial) > 2
    HP = initial[2] if given else times_P(H, P_pred, columns)
    HP0 = HP
    # H P̃ Hᵀ of the current H (kept through rejected steps, which change only the damping)
    M = initial[3] if initial is not None and len(initial) > 3 else times_Ht(HP, H, columns)
    S0 = np.array(M, order="F")  # (a copy in LAPACK's order: factored in place)
    S0.flat[:: r.size + 1] += 1.0  # (+ I)
    if not np.isfinite(S0).all():  # (checked once: every later matrix is built from this one's input)
        raise ValueError("array must not contain infs or NaNs")
    S_diag = np.diag(S0).copy()
    c0 = _cholesky(S0, overwrite=True)
    M0 = M  # (a step with λ = 0 and the prediction's step matrix takes c0 itself: S = M0 + I)
    nis = float(r @ _cho_solve(c0, r))
    innovation = r.copy()
    cost = float(r @ r)
    lam = lambda0
    status = Status.MAX_ITERATIONS
    log: list[dict] = []
    it = 0
    Hs = H  # the Jacobian whose H P̃ and H P̃ Hᵀ the steps use (the current one, or with chord an earlier one)
    rejected = False  # a step of this update has been rejected: every later step is evaluated
    curvature = None  # |r(x + δ) − (r − H δ)| / s² of the last evaluated accepted step (s its length)
    last_step = None  # the length of the last accepted step
    while it < max_iterations:
        it += 1
        g = -y + H.T @ r
        a = 1.0 + lam
        # chord: keep the step matrix while the last evaluated step was near-linear (H moved little over it)
        keep = chord and not rejected and curvature is not None and curvature * last_step < CHORD_NONLINEARITY
        if Hs is not H and not keep:
            HP = times_P(H, P_pred, columns)
            M = times_Ht(HP, H, columns)
            Hs = H
        if lam == 0.0 and M is M0:
            cS = c0
        else:
            S = M / a
            S.flat[:: r.size + 1] += 1.0  # (+ I)
            try:
                cS = _cholesky(S)
            except np.linalg.LinAlgError:
                status = Status.STALLED
                break
        HPg = HP @ g
        t = _cho_solve(cS, HPg)
        if a != 1.0:  # (damped; the usual step is not, and x / 1 is x exactly)
            t /= a
        dy = g - Hs.T @ t
        if a != 1.0:
            dy /= a
        dx = P_pred @ dy
        x_new, y_new = x + dx, y + dy
        step = float(np.sqrt(max(dy @ dx, 0.0)))
        measured = True
        r_lin = r - H @ dx if linearise_last_step or chord else None  # the residuals linearised at x
        # the last step: below the tolerance, or (CONTRACTION) the one after it predicted to be, from the ratio of
        # this step to the last: s (s / s_last) < tolerance, for a clear contraction s < s_last / 2
        last = step * (1.0 + lam) < step_tolerance or (
            stop_on_contraction and last_step is not None and step < CONTRACTION * last_step
            and step * step / last_step * (1.0 + lam) < step_tolerance)
        if linearise_last_step and last and not rejected and curvature is not None:
            e = curvature * step * step  # the linearisation's error extrapolated from the last evaluated step
            cost_lin = float(y_new @ (x_new - X_pred) + r_lin @ r_lin)
            err = 2 * float(np.sqrt(r_lin @ r_lin)) * e + e * e  # bound on |E(x + δ) − E_lin|
            if err <= min(LINEARISATION_TOLERANCE, 0.5 * (cost - cost_lin)):  # (so the evaluation would accept)
                r_new, H_new, cost_new = r_lin, H, cost_lin  # (H_new is not used again: the loop ends)
                measured = False
        if measured:
            r_new, H_new = measure(x_new)
            cost_new = float(y_new @ (x_new - X_pred) + r_new @ r_new)
            if r_lin is not None and step > 0:
                d = r_new - r_lin
                curv_new = float(np.sqrt(d @ d)) / (step * step)
        # accept a step whose cost change is within the rounding of E itself: near the optimum the true
        # decrease falls below it and a strict test would reject every step (and stall short of it)
        accept = cost_new <= cost + COST_ROUNDING * max(cost, 1.0)
        if keep_log:
            log.append({"iteration": it, "lambda": lam, "cost": cost, "candidate_cost": cost_new, "step": step,
                        "accepted": accept, "measured": measured})
        if accept:
            if measured and r_lin is not None and step > 0:
                curvature = curv_new
            x, y, r, H, cost = x_new, y_new, r_new, H_new, cost_new
            last_step = step
            # converged when the undamped step would be small too: the damping (1 + λ on the prior term)
            # shrinks a step by at most 1 + λ in the prior's metric, so a step small only because it was
            # damped after rejections (under a wide prior, by a factor of up to 1e8) does not count; a step
            # taken unevaluated was the last (its H is not the Jacobian at its end)
            if step * (1.0 + lam) < step_tolerance or not measured:
                status = Status.CONVERGED
                break
            lam = max(lam / 10, 1e-9) if lam > 0 else 0.0
        else:
            lam = lam * 10 if lam > 0 else REJECTION_DAMPING
            rejected = True
            if lam > 1e8:
                status = Status.STALLED
                break
    # posterior at the optimum (eq. 14 in Woodbury form), or with the Jacobian at the prediction
    if covariance_at_prediction:
        H, HP = H0, HP0
        L = c0  # the factor of S = H P̃ Hᵀ + I at the prediction, computed above (its lower triangle)
        mine = overwrite_initial or not given
    else:
        HP = times_P(H, P_pred, columns)
        L = np.linalg.cholesky(times_Ht(HP, H, columns) + np.eye(r.size))
        mine = True
    Bt, P = woodbury_posterior(P_pred, HP, L, overwrite_hp=mine, overwrite_prediction=overwrite_prediction)
    return UpdateResult(x, P, status, it, cost, nis, innovation, S_diag, log, H, r, (Bt, L), y)


def woodbury_posterior(P_pred: np.ndarray, HP: np.ndarray, L: np.ndarray, overwrite_hp: bool = False,
                       overwrite_prediction: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """``(Bᵀ, P)``: the posterior ``P = P̃ − Bᵀ B`` (symmetrised) with ``B = L⁻¹ H P̃``, ``L`` the lower factor of
    ``H P̃ Hᵀ + I`` (in its lower triangle; the upper one is not read) and ``HP = H P̃`` (whitened ``H``). ``Bᵀ`` is
    solved from the right on ``(H P̃)ᵀ``: that transpose of the C-ordered ``H P̃`` is Fortran-ordered, so BLAS
    takes it without the copy that ``solve_triangular(L, H P̃)`` makes (half the time at N = 247). ``Bᵀ L⁻¹`` is
    the gain ``P̃ Hᵀ S⁻¹``. ``P`` is made by :func:`.dense.posterior_in_place` (``Bᵀ B`` a panel of columns at a
    time), in a copy of ``P̃`` or, with ``overwrite_prediction``, in ``P̃``'s own array (where it is a writable
    C-ordered float64 array); ``overwrite_hp``: ``Bᵀ`` is solved in ``HP``'s own array (where it is C-ordered).
    Each saves an ``N x N`` (``m x N``) buffer and copy."""
    Bt = dtrsm(1.0, L, HP.T, side=1, lower=1, trans_a=1, overwrite_b=int(overwrite_hp))
    return Bt, dense.posterior_in_place(dense.own_or_copy(P_pred, overwrite_prediction), Bt)


def information_update(X_pred: np.ndarray, P_pred: np.ndarray, measure: Measure, iterations: int = 50,
                       tol: float = 1e-12) -> tuple[np.ndarray, np.ndarray]:
    """Reference: Gauss-Newton on ``E`` in the plain information form, then ``P = (P̃⁻¹ + HᵀH)⁻¹``."""
    Pinv = np.linalg.inv(P_pred)
    x = X_pred.copy()
    for _ in range(iterations):
        r, H = measure(x)
        A = Pinv + H.T @ H
        g = -Pinv @ (x - X_pred) + H.T @ r
        dx = np.linalg.solve(A, g)
        x = x + dx
        if np.linalg.norm(dx) < tol:
            break
    r, H = measure(x)
    return x, np.linalg.inv(Pinv + H.T @ H)
