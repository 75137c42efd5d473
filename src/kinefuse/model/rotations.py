"""Rotations: exponential map, quaternions and the SO(3) Jacobians, broadcast over leading axes.

Conventions (FORMATS.md): a rotation vector ``r`` is axis times angle; quaternions are ``(w, x, y, z)``,
Hamilton product; ``R = exp(r)`` maps vectors of the rotated frame to the reference frame.

These are small closed forms written for arrays of any leading shape (``(..., 3)``) so that the per-frame
filter (one frame, no leading axis) and the simulator (``(T, ...)``) share one code path without the
per-call overhead of building ``scipy.spatial.transform.Rotation`` objects; the test suite checks each of
them against scipy.

Jacobians: ``left_jacobian(r)`` is ``Jl(r)`` with ``exp(r + d) = exp(Jl(r) d) exp(r) + O(d^2)``; the right
Jacobian is ``Jr(r) = Jl(-r) = Jl(r)^T`` with ``exp(r + d) = exp(r) exp(Jr(r) d)``.
"""

from __future__ import annotations

import math

import numpy as np

_I3 = np.eye(3)
_I3.setflags(write=False)

# Below this angle (rad) the closed forms lose digits to cancellation and the Taylor series take over.
_SERIES_ANGLE = 1.0
_SERIES_TERMS = 12


def hat(v: np.ndarray) -> np.ndarray:
    """Skew-symmetric matrix ``[v]x`` with ``hat(v) @ u == cross(v, u)``; ``(..., 3) -> (..., 3, 3)``."""
    v = np.asarray(v, dtype=float)
    if v.ndim == 1:
        x, y, w = v.tolist()
        return np.array([[0.0, -w, y], [w, 0.0, -x], [-y, x, 0.0]])
    z = np.zeros(v.shape[:-1])
    x, y, w = v[..., 0], v[..., 1], v[..., 2]
    return np.stack(
        [np.stack([z, -w, y], -1), np.stack([w, z, -x], -1), np.stack([-y, x, z], -1)], -2
    )


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Cross product over the last axis, broadcast (faster than ``np.cross`` for small arrays)."""
    if a.ndim == 1:
        if b.ndim == 1:
            a0, a1, a2 = a.tolist()
            b0, b1, b2 = b.tolist()
            return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])
        if b.ndim == 2:
            return b @ hat(a).T
    elif b.ndim == 1 and a.ndim == 2:
        return a @ hat(b)
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], -1)


def matvec(R: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``R @ v`` over leading axes: ``(..., 3, 3), (..., 3) -> (..., 3)``."""
    if R.ndim == 2 and v.ndim == 1:
        return R @ v
    return np.einsum("...ij,...j->...i", R, v)


def tmatvec(R: np.ndarray, v: np.ndarray) -> np.ndarray:
    """``R.T @ v`` over leading axes."""
    if R.ndim == 2 and v.ndim == 1:
        return v @ R
    return np.einsum("...ji,...j->...i", R, v)


def _series(s: np.ndarray, coeffs: list[float], deriv: int) -> np.ndarray:
    """``sum_n c_n s^n`` differentiated ``deriv`` times with respect to ``s``."""
    out = np.zeros_like(s)
    for n in range(len(coeffs) - 1, deriv - 1, -1):
        f = coeffs[n]
        for m in range(deriv):
            f *= n - m
        out = out * s + f
    return out


def _fact(n: int) -> float:
    out = 1.0
    for i in range(2, n + 1):
        out *= i
    return out


# A(s) = sin(t)/t, B(s) = (1 - cos t)/t^2, C(s) = (t - sin t)/t^3, with s = t^2.
_A_COEF = [(-1) ** n / _fact(2 * n + 1) for n in range(_SERIES_TERMS)]
_B_COEF = [(-1) ** n / _fact(2 * n + 2) for n in range(_SERIES_TERMS)]
_C_COEF = [(-1) ** n / _fact(2 * n + 3) for n in range(_SERIES_TERMS)]


def _derived(coeffs: list[float], deriv: int) -> list[float]:
    """Coefficients of the ``deriv``-th derivative of ``sum c_n s^n``, highest power first (Horner)."""
    out = []
    for n in range(deriv, len(coeffs)):
        f = coeffs[n]
        for m in range(deriv):
            f *= n - m
        out.append(f)
    return out[::-1]


_HORNER = [[_derived(c, d) for c in (_A_COEF, _B_COEF, _C_COEF)] for d in range(3)]


def _abc(s: np.ndarray, deriv: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The Rodrigues coefficients A, B, C of ``s = angle^2`` (or their ``deriv``-th s-derivative, 0..2)."""
    s = np.asarray(s, dtype=float)
    if s.ndim == 0:
        return _abc_scalar(float(s), deriv)
    shape = s.shape
    A, B, C = _abc_flat(s.reshape(-1), deriv)
    return A.reshape(shape), B.reshape(shape), C.reshape(shape)


def _abc_scalar(s: float, deriv: int) -> tuple[float, float, float]:
    """:func:`_abc` for one angle, in plain floats (the per-frame filter's path)."""
    if s < _SERIES_ANGLE**2:
        out = []
        for coef in _HORNER[deriv]:
            acc = 0.0
            for f in coef:
                acc = acc * s + f
            out.append(acc)
        return out[0], out[1], out[2]
    t = math.sqrt(s)
    sn, cs = math.sin(t), math.cos(t)
    if deriv == 0:
        return sn / t, (1 - cs) / t**2, (t - sn) / t**3
    a1 = cs / t - sn / t**2
    b1 = sn / t**2 - 2 * (1 - cs) / t**3
    c1 = (1 - cs) / t**3 - 3 * (t - sn) / t**4
    if deriv == 1:
        return a1 / (2 * t), b1 / (2 * t), c1 / (2 * t)
    a2 = -sn / t - 2 * cs / t**2 + 2 * sn / t**3
    b2 = cs / t**2 - 4 * sn / t**3 + 6 * (1 - cs) / t**4
    c2 = sn / t**3 - 6 * (1 - cs) / t**4 + 12 * (t - sn) / t**5
    d = 4 * t**2
    return (a2 - a1 / t) / d, (b2 - b1 / t) / d, (c2 - c1 / t) / d


def _abc_flat(s: np.ndarray, deriv: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    small = s < _SERIES_ANGLE**2
    A = _series(s, _A_COEF, deriv)
    B = _series(s, _B_COEF, deriv)
    C = _series(s, _C_COEF, deriv)
    if np.all(small):
        return A, B, C
    big = ~small
    t = np.sqrt(s[big])
    sn, cs = np.sin(t), np.cos(t)
    a0, b0, c0 = sn / t, (1 - cs) / t**2, (t - sn) / t**3
    if deriv == 0:
        A[big], B[big], C[big] = a0, b0, c0
        return A, B, C
    # derivatives with respect to t
    a1 = cs / t - sn / t**2
    b1 = sn / t**2 - 2 * (1 - cs) / t**3
    c1 = (1 - cs) / t**3 - 3 * (t - sn) / t**4
    if deriv == 1:
        A[big], B[big], C[big] = a1 / (2 * t), b1 / (2 * t), c1 / (2 * t)
        return A, B, C
    a2 = -sn / t - 2 * cs / t**2 + 2 * sn / t**3
    b2 = cs / t**2 - 4 * sn / t**3 + 6 * (1 - cs) / t**4
    c2 = sn / t**3 - 6 * (1 - cs) / t**4 + 12 * (t - sn) / t**5
    # d2f/ds2 = (f'' - f'/t) / (4 t^2)
    A[big] = (a2 - a1 / t) / (4 * t**2)
    B[big] = (b2 - b1 / t) / (4 * t**2)
    C[big] = (c2 - c1 / t) / (4 * t**2)
    return A, B, C


_HORNER_TABLE = np.array([[0.0] * d + _HORNER[d][c] for d in range(3) for c in range(3)])
"""(9, terms): row ``3 d + c`` the Horner coefficients of the ``d``-th derivative of A, B, C (c = 0, 1, 2),
highest power first, led by zeros to one length (``0 · s + 0`` keeps them exact)"""
_HORNER_TABLE.setflags(write=False)


def _horner_or_closed(s: np.ndarray, table: np.ndarray, closed) -> np.ndarray:
    """``(len(table), s.size)`` for a flat ``s``: the series of ``table``'s rows (Horner coefficients, highest
    power first) where ``s`` is in the series range, ``closed(t)`` (rows of closed forms of ``t = √s``) beyond."""
    small = s < _SERIES_ANGLE**2
    every = bool(np.all(small))
    out = np.empty((len(table), s.size))
    ss = s if every else s[small]
    if ss.size:
        acc = np.zeros((len(table), ss.size))
        for col in table.T:
            acc = acc * ss + col[:, None]
        if every:
            return acc
        out[:, small] = acc
    if not every:
        out[:, ~small] = closed(np.sqrt(s[~small]))
    return out


def _closed_jet(t: np.ndarray) -> list[np.ndarray]:
    """The nine coefficients of :func:`_abc_jet` in closed form, beyond the series range."""
    sn, cs = np.sin(t), np.cos(t)
    a1 = cs / t - sn / t**2
    b1 = sn / t**2 - 2 * (1 - cs) / t**3
    c1 = (1 - cs) / t**3 - 3 * (t - sn) / t**4
    a2 = -sn / t - 2 * cs / t**2 + 2 * sn / t**3
    b2 = cs / t**2 - 4 * sn / t**3 + 6 * (1 - cs) / t**4
    c2 = sn / t**3 - 6 * (1 - cs) / t**4 + 12 * (t - sn) / t**5
    return [sn / t, (1 - cs) / t**2, (t - sn) / t**3,
            a1 / (2 * t), b1 / (2 * t), c1 / (2 * t),
            (a2 - a1 / t) / (4 * t**2), (b2 - b1 / t) / (4 * t**2), (c2 - c1 / t) / (4 * t**2)]


def _closed(t: np.ndarray) -> list[np.ndarray]:
    """A, B, C in closed form, beyond the series range."""
    sn, cs = np.sin(t), np.cos(t)
    return [sn / t, (1 - cs) / t**2, (t - sn) / t**3]


def _abc_jet(s: np.ndarray) -> np.ndarray:
    """``(3, 3, *s.shape)``: ``[d, c]`` the ``d``-th s-derivative (0..2) of A, B, C (c = 0, 1, 2), the same
    values as :func:`_abc` (the same series and closed forms), all nine in one Horner pass."""
    return _horner_or_closed(s.reshape(-1), _HORNER_TABLE, _closed_jet).reshape((3, 3) + s.shape)


def exp(r: np.ndarray) -> np.ndarray:
    """Rotation matrix of a rotation vector (Rodrigues): ``(..., 3) -> (..., 3, 3)``."""
    r = np.asarray(r, dtype=float)
    if r.ndim == 1:
        A, B, _ = _abc_scalar(float(r @ r), 0)
        K = hat(r)
        return _I3 + A * K + B * (K @ K)
    A, B, _ = _abc(np.einsum("...i,...i->...", r, r))
    K = hat(r)
    return np.eye(3) + A[..., None, None] * K + B[..., None, None] * (K @ K)


def left_jacobian(r: np.ndarray) -> np.ndarray:
    """``Jl(r) = I + B(|r|^2) [r]x + C(|r|^2) [r]x^2``: ``exp(r + d) ~ exp(Jl d) exp(r)``."""
    r = np.asarray(r, dtype=float)
    _, B, C = _abc(np.einsum("...i,...i->...", r, r))
    K = hat(r)
    if r.ndim == 1:
        return _I3 + B * K + C * (K @ K)
    return np.eye(3) + B[..., None, None] * K + C[..., None, None] * (K @ K)


def right_jacobian(r: np.ndarray) -> np.ndarray:
    """``Jr(r) = Jl(-r)``: ``exp(r + d) ~ exp(r) exp(Jr d)``."""
    return left_jacobian(-np.asarray(r, dtype=float))


def left_jacobian_inv(r: np.ndarray) -> np.ndarray:
    """``Jl(r)^-1 = I - [r]x / 2 + D [r]x^2``, ``D = 1/t^2 - (1 + cos t) / (2 t sin t)`` (singular at 2 pi)."""
    r = np.asarray(r, dtype=float)
    s = np.einsum("...i,...i->...", r, r)
    D = 1.0 / 12 + s / 720 + s**2 / 30240 + s**3 / 1209600
    big = s > 0.5**2
    t = np.sqrt(np.where(big, s, 1.0))
    D = np.where(big, 1 / t**2 - (1 + np.cos(t)) / (2 * t * np.sin(t)), D)
    K = hat(r)
    if r.ndim == 1:
        return _I3 - 0.5 * K + float(D) * (K @ K)
    return np.eye(3) - 0.5 * K + D[..., None, None] * (K @ K)


def left_jacobian_jet(
    r: np.ndarray, rd: np.ndarray, rdd: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``Jl(r(t))`` and its first two time derivatives along ``r(t)`` with ``r' = rd``, ``r'' = rdd``."""
    if r.ndim == 1:
        s0 = float(r @ r)
        s1 = 2 * float(r @ rd)
        s2 = 2 * (float(rd @ rd) + float(r @ rdd))
        _, B0, C0 = _abc_scalar(s0, 0)
        _, Bs, Cs = _abc_scalar(s0, 1)
        _, Bss, Css = _abc_scalar(s0, 2)
        B1, C1 = Bs * s1, Cs * s1
        B2, C2 = Bss * s1 * s1 + Bs * s2, Css * s1 * s1 + Cs * s2
        K0, K1, K2 = hat(r), hat(rd), hat(rdd)
        Q0 = K0 @ K0
        K10 = K1 @ K0
        K01 = K0 @ K1
        Q1 = K10 + K01
        Q2 = K2 @ K0 + 2 * (K1 @ K1) + K0 @ K2
        J0 = _I3 + B0 * K0 + C0 * Q0
        J1 = B1 * K0 + B0 * K1 + C1 * Q0 + C0 * Q1
        J2 = B2 * K0 + 2 * B1 * K1 + B0 * K2 + C2 * Q0 + 2 * C1 * Q1 + C0 * Q2
        return J0, J1, J2
    return _left_jacobian_jet(r, rd, rdd)[1:]


def exp_left_jacobian_jet(
    r: np.ndarray, rd: np.ndarray, rdd: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``exp(r)`` and :func:`left_jacobian_jet` of stacks of rotation vectors (``(..., 3)``, at least 2-d),
    sharing ``[r]x`` and the Rodrigues coefficients: the same values as the two functions."""
    return _left_jacobian_jet(r, rd, rdd)


def _abc0(s: np.ndarray) -> np.ndarray:
    """``(3, *s.shape)``: A, B, C of ``s``, the values of :func:`_abc` (the same series, in one Horner pass
    for the three, and closed forms)."""
    return _horner_or_closed(s.reshape(-1), _HORNER_TABLE[:3], _closed).reshape((3,) + s.shape)


def exp_left_jacobian(r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``exp(r)`` and ``Jl(r)`` of a stack of rotation vectors (``(..., 3)``, at least 2-d), sharing ``[r]x``
    and the Rodrigues coefficients: what :func:`exp_left_jacobian_jet` gives first, without the rates."""
    A, B, C = _abc0(np.einsum("...i,...i->...", r, r))
    K = hat(r)
    Q = K @ K
    A, B, C = A[..., None, None], B[..., None, None], C[..., None, None]
    return _I3 + A * K + B * Q, _I3 + B * K + C * Q


def _left_jacobian_jet(r, rd, rdd):
    s0 = np.einsum("...i,...i->...", r, r)
    s1 = 2 * np.einsum("...i,...i->...", r, rd)
    s2 = 2 * (np.einsum("...i,...i->...", rd, rd) + np.einsum("...i,...i->...", r, rdd))
    (A0, B0, C0), (_, Bs, Cs), (_, Bss, Css) = _abc_jet(np.asarray(s0, dtype=float))
    B1, C1 = Bs * s1, Cs * s1
    B2, C2 = Bss * s1**2 + Bs * s2, Css * s1**2 + Cs * s2
    K0, K1, K2 = hat(np.stack(np.broadcast_arrays(r, rd, rdd)))
    Q0 = K0 @ K0
    Q1 = K1 @ K0 + K0 @ K1
    Q2 = K2 @ K0 + 2 * (K1 @ K1) + K0 @ K2
    e = (lambda x: x) if np.ndim(r) == 1 else (lambda x: x[..., None, None])  # noqa: E731
    J0 = np.eye(3) + e(B0) * K0 + e(C0) * Q0
    J1 = e(B1) * K0 + e(B0) * K1 + e(C1) * Q0 + e(C0) * Q1
    J2 = (
        e(B2) * K0 + 2 * e(B1) * K1 + e(B0) * K2
        + e(C2) * Q0 + 2 * e(C1) * Q1 + e(C0) * Q2
    )
    R = np.eye(3) + e(A0) * K0 + e(B0) * Q0
    return R, J0, J1, J2


def quat_from_rotvec(r: np.ndarray) -> np.ndarray:
    """Unit quaternion ``(w, x, y, z)`` of a rotation vector."""
    r = np.asarray(r, dtype=float)
    if r.ndim == 1:
        x, y, z = r.tolist()
        t = math.sqrt(x * x + y * y + z * z)
        k = 0.5 - t * t / 48 + t**4 / 3840 if t < 1e-3 else math.sin(t / 2) / t
        return np.array([math.cos(t / 2), k * x, k * y, k * z])
    s = np.einsum("...i,...i->...", r, r)
    t = np.sqrt(s)
    # sin(t/2)/t as a series below 1e-3
    k = np.where(t < 1e-3, 0.5 - s / 48 + s**2 / 3840, np.sin(t / 2) / np.where(t < 1e-3, 1.0, t))
    return np.concatenate([np.cos(t / 2)[..., None], k[..., None] * r], -1)


def rotvec_from_quat(q: np.ndarray) -> np.ndarray:
    """Rotation vector (angle in [0, pi]) of a quaternion of either sign; it need not be normalised."""
    q = np.asarray(q, dtype=float)
    if q.ndim == 1:
        w, x, y, z = q.tolist()
        if w < 0:
            w, x, y, z = -w, -x, -y, -z
        n = math.sqrt(x * x + y * y + z * z)
        if n > 1e-9:
            f = 2 * math.atan2(n, w) / n
        else:
            ww = w if w > 0 else 1.0
            f = 2 / ww * (1 - n * n / (3 * ww * ww))
        return np.array([f * x, f * y, f * z])
    q = q * np.where(q[..., :1] < 0, -1.0, 1.0)
    w = q[..., 0]
    v = q[..., 1:]
    n = np.sqrt(np.einsum("...i,...i->...", v, v))
    safe = n > 1e-9
    nn = np.where(safe, n, 1.0)
    ww = np.where(w > 0, w, 1.0)
    f = np.where(safe, 2 * np.arctan2(n, w) / nn, 2 / ww * (1 - n**2 / (3 * ww**2)))
    return f[..., None] * v


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a ⊗ b``."""
    if a.ndim == 1 and b.ndim == 1:
        aw, ax, ay, az = a.tolist()
        bw, bx, by, bz = b.tolist()
        return np.array([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                         aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw])
    aw, ax, ay, az = (a[..., i] for i in range(4))
    bw, bx, by, bz = (b[..., i] for i in range(4))
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        -1,
    )


def quat_conj(q: np.ndarray) -> np.ndarray:
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def matrix_from_quat(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a quaternion (normalised first)."""
    q = np.asarray(q, dtype=float)
    if q.ndim == 1:
        w, x, y, z = (q / math.sqrt(float(q @ q))).tolist()
        return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                         [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                         [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = (q[..., i] for i in range(4))
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def quat_from_matrix(R: np.ndarray) -> np.ndarray:
    """Quaternion with ``w >= 0`` of a rotation matrix (Shepperd's method, stable for every angle)."""
    R = np.asarray(R, dtype=float)
    if R.ndim == 2:
        return _quat_from_matrix_one(R.tolist())
    tr = R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2]
    cand = np.stack([tr, R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]], -1)
    k = np.argmax(cand, -1)
    q = np.empty(R.shape[:-2] + (4,))
    m = k == 0
    if np.any(m):
        Rm = R[m]
        s = 2 * np.sqrt(1 + tr[m])
        q[m] = np.stack(
            [s / 4, (Rm[:, 2, 1] - Rm[:, 1, 2]) / s, (Rm[:, 0, 2] - Rm[:, 2, 0]) / s,
             (Rm[:, 1, 0] - Rm[:, 0, 1]) / s], -1)
    for i in range(3):
        m = k == i + 1
        if not np.any(m):
            continue
        j, l = (i + 1) % 3, (i + 2) % 3
        Rm = R[m]
        s = 2 * np.sqrt(1 + Rm[:, i, i] - Rm[:, j, j] - Rm[:, l, l])
        out = np.empty((Rm.shape[0], 4))
        out[:, 0] = (Rm[:, l, j] - Rm[:, j, l]) / s
        out[:, 1 + i] = s / 4
        out[:, 1 + j] = (Rm[:, j, i] + Rm[:, i, j]) / s
        out[:, 1 + l] = (Rm[:, l, i] + Rm[:, i, l]) / s
        q[m] = out
    q *= np.where(q[..., :1] < 0, -1.0, 1.0)
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def _quat_from_matrix_one(m: list[list[float]]) -> np.ndarray:
    tr = m[0][0] + m[1][1] + m[2][2]
    cand = [tr, m[0][0], m[1][1], m[2][2]]
    k = cand.index(max(cand))
    q = [0.0, 0.0, 0.0, 0.0]
    if k == 0:
        s = 2 * math.sqrt(1 + tr)
        q = [s / 4, (m[2][1] - m[1][2]) / s, (m[0][2] - m[2][0]) / s, (m[1][0] - m[0][1]) / s]
    else:
        i = k - 1
        j, l = (i + 1) % 3, (i + 2) % 3
        s = 2 * math.sqrt(1 + m[i][i] - m[j][j] - m[l][l])
        q[0] = (m[l][j] - m[j][l]) / s
        q[1 + i] = s / 4
        q[1 + j] = (m[j][i] + m[i][j]) / s
        q[1 + l] = (m[l][i] + m[i][l]) / s
    if q[0] < 0:
        q = [-x for x in q]
    nrm = math.sqrt(sum(x * x for x in q))
    return np.array(q) / nrm


def log(R: np.ndarray) -> np.ndarray:
    """Rotation vector (angle in [0, pi]) of a rotation matrix."""
    return rotvec_from_quat(quat_from_matrix(R))


def elementary(axis: int, angle: np.ndarray) -> np.ndarray:
    """Rotation by ``angle`` about coordinate axis 0, 1 or 2: ``(...,) -> (..., 3, 3)``."""
    angle = np.asarray(angle, dtype=float)
    if angle.ndim == 0:
        c, s = math.cos(float(angle)), math.sin(float(angle))
        if axis == 0:
            return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])
        if axis == 1:
            return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    c, s = np.cos(angle), np.sin(angle)
    o, z = np.ones_like(c), np.zeros_like(c)
    if axis == 0:
        rows = [[o, z, z], [z, c, -s], [z, s, c]]
    elif axis == 1:
        rows = [[c, z, s], [z, o, z], [-s, z, c]]
    else:
        rows = [[c, -s, z], [s, c, z], [z, z, o]]
    return np.stack([np.stack(r, -1) for r in rows], -2)
