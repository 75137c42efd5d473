"""Three of a filter frame's dense covariance operations in compiled loops (numba). Two with the same floats as
their array forms: the prediction ``A P Aᵀ + Q`` (:func:`.process.predict`) and the symmetrised posterior
``(P̃ − G + (P̃ − G)ᵀ) / 2`` with ``G = Bᵀ B`` (:func:`.update.woodbury_posterior`); and the reported
parameters' variances ``diag(T P_ββ Tᵀ)`` over the nonzeros of the block-sparse ``T``
(:func:`quadratic_diag`).

The first two are a few passes over an ``N x N`` matrix, which numpy makes as several whole-matrix temporaries,
some of them over strided (transposed or column) views: at ``N = 247`` (the built-in ``fullbody``) they were 0.2
and 0.15 ms of a 2.9 ms frame (``bench/profile_frame.py``), against about 0.03 ms each here. Every entry is
computed by the same floating-point operations, in the same order, as the array form (numba does not contract
``a b + c`` into a fused multiply-add unless asked), so the results are identical, bit for bit
(``tests/test_dense.py``). The third takes about 35 000 of the dense product's 2.8 million multiply-adds there.

The array forms stay the reference and the fallback: without numba, where numba cannot cache machine code, and
with ``compiled.ENABLED`` false (``KINEFUSE_COMPILED=0``).
"""

from __future__ import annotations

import numpy as np

from . import compiled

#: (predict, symmetrised difference, quadratic diagonal) once built; False without numba or a cache locator
_kernels = None


def _get():
    global _kernels
    if _kernels is None:
        try:
            import numba
        except ImportError:  # numba is a dependency; kept for a broken install
            _kernels = False
            return _kernels
        try:
            _kernels = tuple(numba.njit(cache=True, nogil=True)(f) for f in (_predict_cov, _sym_sub, _quad_diag))
        except RuntimeError:  # "cannot cache function ...: no locator available"
            _kernels = False
    return _kernels


def available() -> bool:
    """Whether the compiled forms are used (numba there, able to cache, and ``compiled.ENABLED``)."""
    return compiled.ENABLED and bool(_get())


def predict_covariance(P: np.ndarray, n: int, dt: float, Qj: np.ndarray, b0: int, Qb: np.ndarray | None
                       ) -> np.ndarray:
    """``A P Aᵀ + Q`` in a new array: ``A`` the white-jerk transition of the ``n`` coordinates (states ``[θ, θ',
    θ'']`` first, blocks of ``n``), ``Qj`` their ``(3, 3, n)`` noise blocks, and ``Qb`` (or None) the
    parameters' drift ``Q_β / dt``, added times ``dt`` to the block from state ``b0`` on."""
    Qb = np.zeros((0, 0)) if Qb is None else np.ascontiguousarray(Qb, dtype=np.float64)
    Qj = np.broadcast_to(Qj if np.ndim(Qj) == 3 else np.asarray(Qj)[..., None], (3, 3, n))
    out = np.array(P, dtype=np.float64, order="C")
    _get()[0](out, n, float(dt), np.ascontiguousarray(Qj, dtype=np.float64), b0, Qb)
    return out


def symmetrised_difference(A: np.ndarray, G: np.ndarray) -> np.ndarray:
    """``(A − G + (A − G)ᵀ) / 2`` in a new array."""
    out = np.empty(A.shape)
    _get()[1](np.ascontiguousarray(A), np.ascontiguousarray(G), out)
    return out


def quadratic_diag(rows: tuple[np.ndarray, np.ndarray, np.ndarray], P: np.ndarray, b0: int) -> np.ndarray:
    """``diag(T P_ββ Tᵀ)`` (the reported parameters' variances less the held combinations'), ``T`` given by its
    nonzeros ``rows`` (:attr:`.layout.StateLayout.T_rows`) and ``P_ββ`` the block of ``P`` from state ``b0``
    on: ``Σ_a Σ_b T_ia P_ab T_ib`` over row ``i``'s nonzeros only (rounding apart from the dense product's)."""
    indptr, indices, data = rows
    out = np.empty(len(indptr) - 1)
    _get()[2](indptr, indices, data, np.ascontiguousarray(P), b0, out)
    return out


def _predict_cov(M, n, dt, Qj, b0, Qb):
    """In place on ``M`` (a copy of ``P``): ``A`` on the rows (the first block first: it reads the others' old
    values), then on the columns, then ``Q`` (as :func:`.process.predict` does it with slices)."""
    N = M.shape[0]
    c = dt * dt / 2
    for i in range(n):  # rows: θ += dt θ' + dt²/2 θ''
        for j in range(N):
            M[i, j] += dt * M[n + i, j] + c * M[2 * n + i, j]
    for i in range(n, 2 * n):  # θ' += dt θ''
        for j in range(N):
            M[i, j] += dt * M[n + i, j]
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


def _sym_sub(A, G, out):
    """``out = (A − G + (A − G)ᵀ) / 2``, each pair of entries from the same two differences."""
    N = A.shape[0]
    for i in range(N):
        for j in range(i + 1):
            v = ((A[i, j] - G[i, j]) + (A[j, i] - G[j, i])) / 2
            out[i, j] = v
            out[j, i] = v


def _quad_diag(indptr, indices, data, P, b0, out):
    for i in range(len(indptr) - 1):
        s = 0.0
        for a in range(indptr[i], indptr[i + 1]):
            ja = b0 + indices[a]
            t = 0.0
            for b in range(indptr[i], indptr[i + 1]):
                t += P[ja, b0 + indices[b]] * data[b]
            s += data[a] * t
        out[i] = s
