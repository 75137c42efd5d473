"""The process model ``X_{t+1} = A X_t + w``, ``w ~ N(0, Q)`` (paper eqs. 1-4, 6-7).

Every coordinate is a triple integrator driven by white jerk of intensity ``σ_j²`` (exact discretisation):

    A_j = [[1, dt, dt²/2],        Q_j = σ_j² [[dt⁵/20, dt⁴/8, dt³/6],
           [0,  1,    dt],                     [dt⁴/8,  dt³/3, dt²/2],
           [0,  0,     1]]                     [dt³/6,  dt²/2, dt   ]]

for ``(θ_j, θ'_j, θ''_j)``. The paper's A and Q (eqs. 3-4: acceleration noise only) are the special case that
keeps only the ``dt`` entry. The parameters ``β`` follow random walks: ``Q_β = Nᵀ diag(d² / σ_p²) N dt`` for
drifts ``d`` (per √s) and prior stds ``σ_p`` (see :mod:`.layout`).

>>> import numpy as np
>>> Aj, Qj = jerk_blocks(0.1, 1.0)
>>> np.allclose(Qj[2], [1e-3 / 6, 1e-2 / 2, 0.1])
True
"""

from __future__ import annotations

import functools

import numpy as np

from . import dense
from .layout import StateLayout


def jerk_blocks(dt: float, var: float | np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``A_j`` (3x3) and ``Q_j`` (3x3, or (3, 3, n) for a vector of jerk variances)."""
    A = np.array([[1.0, dt, dt * dt / 2], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])
    Q = np.array([[dt**5 / 20, dt**4 / 8, dt**3 / 6], [dt**4 / 8, dt**3 / 3, dt**2 / 2], [dt**3 / 6, dt**2 / 2, dt]])
    return A, (Q[..., None] * np.asarray(var) if np.ndim(var) else Q * var)


def jerk_variances(layout: StateLayout, jerk_std: float) -> np.ndarray:
    """Per-coordinate jerk variance: the segment's ``jerk_std`` if set, else the option."""
    body = layout.body
    out = np.full(body.ncoords, jerk_std**2)
    for k, seg in enumerate(body.segments):
        if seg.jerk_std is not None:
            out[body.coord_slice(k)] = seg.jerk_std**2
    return out


def beta_drift_rate(layout: StateLayout) -> np.ndarray:
    """``Q_β / dt`` (r x r)."""
    if not layout.nparams:
        return np.zeros((0, 0))
    p = layout.params
    if p.factor is None:
        d = p.drift / p.std
        return layout.N.T @ (d[:, None] ** 2 * layout.N)
    # the random walk is in the parameters (diag(drift²) per second); in whitened ones it is L⁻¹ diag(drift²) L⁻ᵀ
    W = np.linalg.solve(p.factor, np.diag(p.drift))
    return layout.N.T @ W @ W.T @ layout.N


def predict_rows(layout: StateLayout, M: np.ndarray, dt: float) -> np.ndarray:
    """``A M`` for a state vector or a matrix with the state on axis 0, using A's block structure."""
    n = layout.n
    if dense.available() and M.dtype == np.float64:  # (the same floats, compiled)
        return dense.predict_rows(M, n, dt)
    out = M.copy()
    out[:n] += dt * M[n : 2 * n] + (dt * dt / 2) * M[2 * n : 3 * n]
    out[n : 2 * n] += dt * M[2 * n : 3 * n]
    return out


def transition_T(layout: StateLayout, v: np.ndarray, dt: float) -> np.ndarray:
    """``Aᵀ v`` for a state vector ``v`` (a new array): the transpose of :func:`predict_rows`'s ``A``, by its
    blocks (``θ'`` gains ``dt v_θ``, ``θ''`` gains ``dt²/2 v_θ + dt v_θ'``; the parameters' rows are the
    identity's)."""
    n = layout.n
    out = np.array(v, dtype=np.float64)
    out[n : 2 * n] += dt * v[:n]
    out[2 * n : 3 * n] += (dt * dt / 2) * v[:n] + dt * v[n : 2 * n]
    return out


@functools.cache
def _jerk_entries(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Row and column indices of ``Q``'s nonzero entries among the kinematic states, in ``Qj.reshape(-1)``'s
    order (``(a, b, j)``: block row, block column, coordinate); read-only (cached per ``n``)."""
    a, b, j = np.meshgrid(np.arange(3), np.arange(3), np.arange(n), indexing="ij")
    rows, cols = (a * n + j).reshape(-1), (b * n + j).reshape(-1)
    rows.setflags(write=False)
    cols.setflags(write=False)
    return rows, cols


@functools.lru_cache(maxsize=16)
def _jerk_noise_of(dt: float, jerk_var: bytes) -> np.ndarray:
    _, Qj = jerk_blocks(dt, np.frombuffer(jerk_var))
    Qj.setflags(write=False)
    return Qj


def _jerk_noise(dt: float, jerk_var: np.ndarray) -> np.ndarray:
    """:func:`jerk_blocks`'s ``Q_j`` (read-only), kept for the last few ``(dt, jerk_var)`` (a trial's ``dt`` is
    mostly the same)."""
    if np.ndim(jerk_var) == 0:
        return jerk_blocks(dt, jerk_var)[1]
    return _jerk_noise_of(float(dt), np.ascontiguousarray(jerk_var, dtype=np.float64).tobytes())


def predict(layout: StateLayout, X: np.ndarray, P: np.ndarray, dt: float, jerk_var: np.ndarray,
            beta_rate: np.ndarray | None, overwrite: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """``X̃ = A X``, ``P̃ = A P Aᵀ + Q`` (eqs. 6-7), using A's block structure (O(N²), not O(N³)).

    ``beta_rate``: ``Q_β / dt``, or None to hold the parameters (no drift before start-up). ``overwrite``: ``P̃``
    may be made in ``P``'s own array (the caller keeps no other use of ``P``): one ``N x N`` copy and buffer fewer.
    """
    n = layout.n
    s0, s1, s2 = slice(0, n), slice(n, 2 * n), slice(2 * n, 3 * n)
    Xp = predict_rows(layout, X, dt)
    Qj = _jerk_noise(dt, jerk_var)
    drift = beta_rate if beta_rate is not None and beta_rate.size else None
    if dense.available():  # (the same floats, in compiled loops)
        return Xp, dense.predict_covariance(P, n, dt, Qj, 3 * n, drift, overwrite)
    # A P Aᵀ in place on one copy: A on the rows (the first block first: it reads the others' old values), then
    # on the columns (the same floats as predict_rows twice)
    Pp = dense.own_or_copy(P, overwrite)
    for M in (Pp, Pp.T):
        M[s0] += dt * M[s1] + (dt * dt / 2) * M[s2]
        M[s1] += dt * M[s2]
    rows, cols = _jerk_entries(n)
    Pp[rows, cols] += Qj.reshape(-1)  # each coordinate's 3 x 3 block (Qj[a, b, j] at (a n + j, b n + j))
    if drift is not None:
        Pp[layout.beta, layout.beta] += drift * dt
    return Xp, Pp
