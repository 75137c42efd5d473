"""A filter frame's dense covariance operations in compiled loops (numba).

- With the same floats as their array forms, bit for bit: the prediction ``A P Aᵀ + Q`` and ``A X``, ``A D``
  (:func:`predict_covariance`, :func:`predict_rows`; :mod:`.process`) and the symmetrised posterior
  ``(P̃ − G + (P̃ − G)ᵀ) / 2`` with ``G = Bᵀ B``, made in ``P̃``'s array a panel of ``G`` at a time
  (:func:`posterior_in_place`; :func:`.update.woodbury_posterior`). These are a few passes over an ``N x N``
  matrix, which numpy makes as several whole-matrix temporaries, some over strided (transposed or column)
  views: at ``N = 247`` (the built-in ``fullbody``) they were 0.2 and 0.15 ms of a 2.9 ms frame
  (line-profiled), against 0.05 and 0.07 ms here (timed alone). Every entry is computed by the same
  floating-point operations in the same order (numba does not contract ``a b + c`` into a fused multiply-add
  unless asked; ``tests/test_dense.py``).
- To rounding: a frame's reported values and stds and the ball joints' covariance blocks (:func:`report_rows`),
  whose parameters' ``p̄ + T β``, ``T D_β`` and ``diag(T P_ββ Tᵀ)`` it sums over the nonzeros of the
  block-sparse ``T`` (:func:`.observability.block_bases`: about 80 000 of the dense products' 3.4 million
  multiply-adds on fullbody), and the gate's normalised innovations by a ``d x d`` Cholesky factor per reading
  (:func:`block_nis`).

The array forms stay the reference and the fallback: without numba, where numba cannot cache machine code, and
with ``compiled.ENABLED`` false (``KINEFUSE_COMPILED=0``).
"""

from __future__ import annotations

import math

import numpy as np

from . import compiled

#: (predict, the posterior's panel, report, blocks' NIS, predicted rows) once built; False without numba or a cache
#: locator
_kernels = None


def _get():
    global _kernels, _predict_rows
    if _kernels is None:
        try:
            import numba
        except ImportError:  # numba is a dependency; kept for a broken install
            _kernels = False
            return _kernels
        try:
            # (_predict_rows compiled first: _predict_cov calls it, and numba resolves the call when compiling)
            _predict_rows = numba.njit(cache=True, nogil=True)(_predict_rows)
            _kernels = tuple(numba.njit(cache=True, nogil=True)(f)
                             for f in (_predict_cov, _sub_panel, _report, _block_nis)) + (_predict_rows,)
        except RuntimeError:  # "cannot cache function ...: no locator available"
            _kernels = False
    return _kernels


def available() -> bool:
    """Whether the compiled forms are used (numba there, able to cache, and ``compiled.ENABLED``)."""
    return compiled.ENABLED and bool(_get())


def own_or_copy(P: np.ndarray, overwrite: bool) -> np.ndarray:
    """``P`` itself where ``overwrite`` and it is a writable C-ordered float64 array (what the in-place forms here
    write into), else a C-ordered float64 copy."""
    if overwrite and P.dtype == np.float64 and P.flags.c_contiguous and P.flags.writeable:
        return P
    return np.array(P, dtype=np.float64, order="C")


def predict_covariance(P: np.ndarray, n: int, dt: float, Qj: np.ndarray, b0: int, Qb: np.ndarray | None,
                       overwrite: bool = False) -> np.ndarray:
    """``A P Aᵀ + Q`` in a new array (with ``overwrite``, in ``P`` itself where it is a writable C-ordered
    float64 array): ``A`` the white-jerk transition of the ``n`` coordinates (states ``[θ, θ', θ'']`` first,
    blocks of ``n``), ``Qj`` their ``(3, 3, n)`` noise blocks, and ``Qb`` (or None) the parameters' drift
    ``Q_β / dt``, added times ``dt`` to the block from state ``b0`` on."""
    Qb = np.zeros((0, 0)) if Qb is None else np.ascontiguousarray(Qb, dtype=np.float64)
    if np.ndim(Qj) != 3:
        Qj = np.broadcast_to(np.asarray(Qj)[..., None], (3, 3, n))
    out = own_or_copy(P, overwrite)
    _get()[0](out, n, float(dt), np.ascontiguousarray(Qj, dtype=np.float64), b0, Qb)
    return out


def predict_rows(M: np.ndarray, n: int, dt: float) -> np.ndarray:
    """``A M`` in a new array, for a state vector or a matrix with the state on axis 0 (as
    :func:`.process.predict_rows`)."""
    out = np.array(M, dtype=np.float64, order="C")
    _get()[4](out.reshape(out.shape[0], -1), n, float(dt))
    return out


PANEL = 32
"""columns of ``G = Bᵀ B`` made at a time by :func:`posterior_in_place` (one gemm each, into a buffer of at most
``N x PANEL``); 32 was the fastest of 16-128 at ``N = 247``, ``m = 117``, and about as fast as one ``dsyrk``
followed by a pass over the whole ``G`` (timed alone; the gain is the ``N x N`` buffer it does not need)"""


def posterior_in_place(P: np.ndarray, Bt: np.ndarray) -> np.ndarray:
    """``P ← (P − G + (P − G)ᵀ) / 2`` with ``G = Bᵀ B`` (``Bt`` is ``Bᵀ``, ``N x m``), in ``P``'s own array
    (C-ordered float64, which it returns): ``G`` is made :data:`PANEL` columns at a time, its lower triangle
    only, and each pair of entries of ``P`` is read before either is written, so no ``N x N`` matrix besides
    ``P`` is made. Compiled, or on the array path with the same floats: each pair ``v = ((P_ij − g) + (P_ji −
    g)) / 2`` with ``g = G_ij`` (``i ≥ j``) from the same panel product."""
    N = P.shape[0]
    kernel = _get()[1] if available() else _panel_array
    for j0 in range(0, N, PANEL):
        j1 = min(N, j0 + PANEL)
        kernel(P, Bt[j0:] @ Bt[j0:j1].T, j0, j1)
    return P


def _panel_array(P, Gp, j0, j1):
    """:func:`_sub_panel` with arrays (the reference and the fallback)."""
    i, j = np.broadcast_arrays(np.arange(j0, P.shape[0])[:, None], np.arange(j0, j1)[None, :])
    low = i >= j
    i, j, g = i[low], j[low], Gp[low]
    v = ((P[i, j] - g) + (P[j, i] - g)) / 2
    P[i, j] = v
    P[j, i] = v


def report_rows(rows: tuple[np.ndarray, np.ndarray, np.ndarray], T_alpha: np.ndarray, p_mean: np.ndarray,
                X: np.ndarray, P: np.ndarray, D: np.ndarray, n3: int, mean: np.ndarray, std: np.ndarray,
                balls: np.ndarray) -> np.ndarray:
    """One frame's reported values and stds into ``mean`` and ``std`` (as :func:`.filter.report` has them on the
    array path): the ``n3`` kinematic states' ``X`` and ``√(P_ii + |D_i|²)``, then the parameters'
    ``p̄ + T β`` and ``√(diag(T P_ββ Tᵀ) + |T D_β + T_α|²)``, over ``T``'s nonzeros ``rows``. Returns the
    ``3 x 3`` blocks of ``P + D Dᵀ`` at the state indices ``balls`` ``(B, 3)`` (the ball joints')."""
    indptr, indices, data = rows
    out = np.empty((len(balls), 3, 3))
    _get()[2](indptr, indices, data, np.ascontiguousarray(T_alpha, dtype=np.float64), p_mean, X,
              np.ascontiguousarray(P), np.ascontiguousarray(D), n3, mean, std, balls, out)
    return out


def block_nis(M: np.ndarray, A: np.ndarray | None, r: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """Each reading's normalised innovation ``r_kᵀ S_k⁻¹ r_k`` (the filter's gate), ``S_k = M_kk + A_k A_kᵀ + I``
    its block of ``M = H P̃ Hᵀ`` and of the held combinations' ``A`` (or None), ``idx`` ``(K, d)`` the readings'
    rows; by a ``d x d`` Cholesky factor each."""
    out = np.empty(idx.shape[0])
    _get()[3](np.ascontiguousarray(M), np.zeros((len(r), 0)) if A is None else np.ascontiguousarray(A),
              np.ascontiguousarray(r, dtype=np.float64), np.ascontiguousarray(idx, dtype=np.int64), out)
    return out


def _predict_cov(M, n, dt, Qj, b0, Qb):
    """In place on ``M`` (a copy of ``P``): ``A`` on the rows (the first block first: it reads the others' old
    values), then on the columns, then ``Q`` (as :func:`.process.predict` does it with slices)."""
    N = M.shape[0]
    c = dt * dt / 2
    _predict_rows(M, n, dt)  # rows: θ += dt θ' + dt²/2 θ'', then θ' += dt θ''
    for i in range(N):  # columns, the same two steps
        for j in range(n):
            M[i, j] += dt * M[i, n + j] + c * M[i, 2 * n + j]
        for j in range(n, 2 * n):
            M[i, j] += dt * M[i, n + j]
    for a in range(3):  # each coordinate's 3 x 3 block of Q
        for b in range(3):
            for j in range(n):
                M[a * n + j, b * n + j] += Qj[a, b, j]
    r = Qb.shape[0]
    for i in range(r):
        for j in range(r):
            M[b0 + i, b0 + j] += Qb[i, j] * dt


def _sub_panel(P, Gp, j0, j1):
    """In place on ``P``: each pair ``(i, j)``, ``(j, i)`` with ``j0 ≤ j < j1``, ``i ≥ j`` becomes ``((P_ij − g) +
    (P_ji − g)) / 2``, ``g = Gp[i − j0, j − j0]`` (the panel ``G[j0:, j0:j1]``); both read before either is
    written, and no other panel reads them."""
    N = P.shape[0]
    for i in range(j0, N):
        for j in range(j0, min(i + 1, j1)):
            g = Gp[i - j0, j - j0]
            v = ((P[i, j] - g) + (P[j, i] - g)) / 2
            P[i, j] = v
            P[j, i] = v


def _report(indptr, indices, data, Ta, pm, X, P, D, n3, mean, std, balls, out):
    g = D.shape[1]
    for b in range(balls.shape[0]):
        for u in range(3):
            iu = balls[b, u]
            for v in range(3):
                iv = balls[b, v]
                w = 0.0
                for a in range(g):
                    w += D[iu, a] * D[iv, a]
                out[b, u, v] = P[iu, iv] + w
    for i in range(n3):
        mean[i] = X[i]
        v = P[i, i]
        for a in range(g):
            v += D[i, a] * D[i, a]
        std[i] = math.sqrt(v)
    e = np.empty(g)
    for i in range(len(indptr) - 1):
        v = pm[i]
        for a in range(g):
            e[a] = Ta[i, a]
        quad = 0.0
        for k in range(indptr[i], indptr[i + 1]):
            j = n3 + indices[k]
            t = data[k]
            v += t * X[j]
            for a in range(g):
                e[a] += t * D[j, a]
            u = 0.0
            for b in range(indptr[i], indptr[i + 1]):
                u += P[j, n3 + indices[b]] * data[b]
            quad += t * u
        mean[n3 + i] = v
        for a in range(g):
            quad += e[a] * e[a]
        std[n3 + i] = math.sqrt(quad)


def _block_nis(M, A, r, idx, out):
    K, d = idx.shape
    g = A.shape[1]
    L = np.empty((d, d))
    y = np.empty(d)
    for k in range(K):
        for a in range(d):
            ia = idx[k, a]
            for b in range(a + 1):
                ib = idx[k, b]
                v = M[ia, ib]
                for c in range(g):
                    v += A[ia, c] * A[ib, c]
                L[a, b] = v + (1.0 if a == b else 0.0)
        # L L^T = S in place (lower), then L y = r_k: the NIS is |y|^2
        nis = 0.0
        for a in range(d):
            for b in range(a + 1):
                v = L[a, b]
                for c in range(b):
                    v -= L[a, c] * L[b, c]
                L[a, b] = math.sqrt(v) if a == b else v / L[b, b]
            v = r[idx[k, a]]
            for c in range(a):
                v -= L[a, c] * y[c]
            y[a] = v / L[a, a]
            nis += y[a] * y[a]
        out[k] = nis


def _predict_rows(M, n, dt):
    """In place: ``A`` on the rows of ``M`` (the first block first: it reads the others' old values)."""
    c = dt * dt / 2
    for i in range(n):
        for j in range(M.shape[1]):
            M[i, j] += dt * M[n + i, j] + c * M[2 * n + i, j]
    for i in range(n, 2 * n):
        for j in range(M.shape[1]):
            M[i, j] += dt * M[n + i, j]
