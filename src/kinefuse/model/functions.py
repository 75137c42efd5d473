"""Scalar functions of one coordinate, with derivatives: what drives a ``custom`` joint's axes.

OpenSim's CustomJoint moves each of its rotation and translation axes by a function of a coordinate (the knee's
translations are splines of the knee angle). Each function here is immutable and vectorised:
``f(x, order)`` is the value (``order = 0``) or the first, second or third derivative at ``x`` (any shape).
The third derivative is needed for the exact angular-acceleration Jacobians of inertial sensors.

This module is the only implementation of these functions: :mod:`kinefuse.io.osim` evaluates OpenSim's
functions through it (``OsimFunction.to_function``), and each kind reproduces OpenSim 4's evaluation, knot
search, end handling and extrapolation included.

Kinds (``kind`` in a spec table):

* ``constant`` (``value``);
* ``linear`` (``slope``, ``intercept``);
* ``spline`` (``x``, ``y``): OpenSim's ``SimmSpline`` (which OpenSim 4 also uses for ``NaturalCubicSpline``), the
  Forsythe-Malcolm-Moler cubic spline. Its end conditions are NOT natural: the third derivative on the first
  and on the last interval equals that of the cubic through the four end points (six times their third divided
  difference; zero with three points; a straight line with two). Outside ``[x0, xn]`` it continues linearly
  with the end slope (second and third derivatives zero there); inside, the third derivative is piecewise
  constant;
* ``piecewise_linear`` (``x``, ``y``; linear beyond the ends with the end slopes);
* ``polynomial`` (``coefficients``, highest power first, as OpenSim);
* ``multiplier`` (``scale`` times an inner ``function``);
* ``composite`` (``outer(inner(x))``, ``outer`` and ``inner`` functions; the chain rule to the third derivative).
  What a coordinate coupler turns into: an axis driven by ``g(q_dep)`` with ``q_dep = s f(q_ind)`` is
  ``Composite(g, Multiplier(s, f))`` of ``q_ind``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_TINY_NUMBER = 1e-7  # OpenSim SimmMacros.h: floor on knot spacing
_ROUNDOFF_ERROR = 2e-13  # OpenSim SimmMacros.h: EQUAL_WITHIN_ERROR tolerance


class Function:
    """A function of one variable: ``f(x, order)``, ``order`` 0..3; :meth:`derivatives`: the four at once."""

    kind = ""

    def __call__(self, x, order: int = 0) -> np.ndarray:  # pragma: no cover - interface
        raise NotImplementedError

    def derivatives(self, x) -> tuple:
        """``(f(x, 0), f(x, 1), f(x, 2), f(x, 3))`` with the same values. The kinds below compute them in one
        pass (one knot search), and for one value (``x`` a scalar: the per-frame filter) in plain floats, the
        same operations in the same order; the forward kinematics calls this."""
        return tuple(self(x, o) for o in range(4))


@dataclass(frozen=True)
class Constant(Function):
    value: float
    kind = "constant"

    def __call__(self, x, order: int = 0):
        x = np.asarray(x, dtype=float)
        return np.full(x.shape, self.value if order == 0 else 0.0)

    def derivatives(self, x) -> tuple:
        if np.ndim(x) == 0:
            return float(self.value), 0.0, 0.0, 0.0
        return super().derivatives(x)


@dataclass(frozen=True)
class Linear(Function):
    slope: float = 1.0
    intercept: float = 0.0
    kind = "linear"

    def __call__(self, x, order: int = 0):
        x = np.asarray(x, dtype=float)
        if order == 0:
            return self.slope * x + self.intercept
        return np.full(x.shape, self.slope if order == 1 else 0.0)

    def derivatives(self, x) -> tuple:
        if np.ndim(x) == 0:
            return self.slope * float(x) + self.intercept, float(self.slope), 0.0, 0.0
        return super().derivatives(x)


@dataclass(frozen=True)
class Polynomial(Function):
    coefficients: tuple[float, ...]  # highest power first
    kind = "polynomial"

    def __post_init__(self) -> None:
        c = np.asarray(self.coefficients, dtype=float)
        object.__setattr__(self, "_horner", tuple(
            tuple((np.polyder(c, o) if o else c).tolist()) for o in range(4)))

    def __call__(self, x, order: int = 0):
        c = np.polyder(np.asarray(self.coefficients, dtype=float), order) if order else np.asarray(
            self.coefficients, dtype=float)
        x = np.asarray(x, dtype=float)
        return np.polyval(c, x) + np.zeros(x.shape) if c.size else np.zeros(x.shape)

    def derivatives(self, x) -> tuple:
        if np.ndim(x) != 0:
            return super().derivatives(x)
        v = float(x)
        out = []
        for c in self._horner:  # np.polyval's Horner scheme, step for step
            y = 0.0
            for pv in c:
                y = y * v + pv
            out.append(y + 0.0)
        return tuple(out)


def _knots(x, y, kind: str) -> tuple[np.ndarray, np.ndarray]:
    xs, ys = np.asarray(x, dtype=float).ravel(), np.asarray(y, dtype=float).ravel()
    if len(xs) != len(ys):
        raise ValueError(f"x has {len(xs)} values but y has {len(ys)}")
    if len(xs) < 2:
        raise ValueError(f"a {kind} function needs at least 2 points, got {len(xs)}")
    if not np.all(np.isfinite(xs)) or not np.all(np.isfinite(ys)):
        raise ValueError("x and y must be finite")
    if np.any(np.diff(xs) <= 0):
        raise ValueError("x must be strictly increasing")
    return xs, ys


def _interval(x: np.ndarray, v: np.ndarray) -> np.ndarray:
    """OpenSim's binary search for the knot interval ``k`` with ``x[k] <= v <= x[k+1]`` (same tie-breaking)."""
    n = len(x)
    if n < 3:
        return np.zeros(v.shape, dtype=np.intp)
    if v.ndim == 0:  # one value (a frame of the filter): the same search in plain Python, a tenth of the time
        return np.intp(_interval_one(x.tolist(), float(v)))
    lo = np.zeros(v.shape, dtype=np.intp)
    hi = np.full(v.shape, n, dtype=np.intp)
    k = np.zeros(v.shape, dtype=np.intp)
    todo = np.ones(v.shape, dtype=bool)
    for _ in range(4 * n + 8):
        if not todo.any():
            break
        kk = (lo + hi) // 2
        below = v < x[np.minimum(kk, n - 1)]
        above = ~below & (v > x[np.minimum(kk + 1, n - 1)])
        hit = todo & ~below & ~above
        k = np.where(hit, kk, k)
        hi = np.where(todo & below, kk, hi)
        lo = np.where(todo & above, kk, lo)
        todo &= ~hit
    return np.clip(k, 0, n - 2)


def _interval_one(x: list[float], v: float) -> int:
    """:func:`_interval` for one value, step for step (a NaN, which compares false, stops at the first probe)."""
    n = len(x)
    lo, hi = 0, n
    for _ in range(4 * n + 8):
        kk = (lo + hi) // 2
        if v < x[min(kk, n - 1)]:
            hi = kk
        elif v > x[min(kk + 1, n - 1)]:
            lo = kk
        else:
            return min(max(kk, 0), n - 2)
    return 0


def _ends(v: np.ndarray, x: np.ndarray, out: np.ndarray, at0, at1, out0, out1) -> np.ndarray:
    """OpenSim's end handling: values at the end knots (within round-off), then beyond them."""
    n = len(x)
    out = np.where(np.abs(v - x[n - 1]) <= _ROUNDOFF_ERROR, at1, out)
    out = np.where(np.abs(v - x[0]) <= _ROUNDOFF_ERROR, at0, out)
    out = np.where(v > x[n - 1], out1, out)
    return np.where(v < x[0], out0, out)


def _ends_one(v: float, x0: float, xn: float, out: float, at0: float, at1: float, out0: float, out1: float
              ) -> float:
    """:func:`_ends` for one value, in plain floats (same precedence: below, above, at the first knot, at the
    last, inside)."""
    if v < x0:
        return out0
    if v > xn:
        return out1
    if abs(v - x0) <= _ROUNDOFF_ERROR:
        return at0
    if abs(v - xn) <= _ROUNDOFF_ERROR:
        return at1
    return out


@dataclass(frozen=True)
class PiecewiseLinear(Function):
    """OpenSim's ``PiecewiseLinearFunction``: straight lines between the knots, and beyond the ends with the end
    segments' slopes (OpenSim's knot search decides which slope a knot takes)."""

    x: tuple[float, ...]
    y: tuple[float, ...]
    kind = "piecewise_linear"

    def __post_init__(self) -> None:
        xs, ys = _knots(self.x, self.y, self.kind)
        slopes = np.diff(ys) / np.maximum(_TINY_NUMBER, np.diff(xs))
        object.__setattr__(self, "_xs", xs)
        object.__setattr__(self, "_ys", ys)
        object.__setattr__(self, "_b", np.append(slopes, slopes[-1]))
        object.__setattr__(self, "_lists", (xs.tolist(), ys.tolist(), self._b.tolist()))

    def __call__(self, x, order: int = 0):
        xs, ys, b = self._xs, self._ys, self._b
        v = np.asarray(x, dtype=float)
        if order >= 2:
            return np.zeros(v.shape)
        n = len(xs)
        k = _interval(xs, v)
        if order == 0:
            out = ys[k] + (v - xs[k]) * b[k]
            return _ends(v, xs, out, ys[0], ys[n - 1], ys[0] + (v - xs[0]) * b[0],
                         ys[n - 1] + (v - xs[n - 1]) * b[n - 1])
        return _ends(v, xs, b[k], b[0], b[n - 1], b[0], b[n - 1])

    def derivatives(self, x) -> tuple:
        if np.ndim(x) != 0:
            return super().derivatives(x)
        xs, ys, b = self._lists
        v = float(x)
        n = len(xs)
        k = _interval_one(xs, v) if n >= 3 else 0
        x0, xn = xs[0], xs[n - 1]
        f0 = _ends_one(v, x0, xn, ys[k] + (v - xs[k]) * b[k], ys[0], ys[n - 1], ys[0] + (v - x0) * b[0],
                       ys[n - 1] + (v - xn) * b[n - 1])
        f1 = _ends_one(v, x0, xn, b[k], b[0], b[n - 1], b[0], b[n - 1])
        return f0, f1, 0.0, 0.0


def _fmm_coefficients(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """OpenSim's ``SimmSpline::calcCoefficients``: y_k + b_k dx + c_k dx^2 + d_k dx^3 on each interval.

    A transcription of the Forsythe-Malcolm-Moler ``spline`` routine that OpenSim uses, end conditions
    included (third derivatives at both ends from third divided differences; with 3 points, zero).
    """
    n = len(x)
    b = np.zeros(n)
    c = np.zeros(n)
    d = np.zeros(n)
    if n == 2:
        t = max(_TINY_NUMBER, x[1] - x[0])
        b[:] = (y[1] - y[0]) / t
        return b, c, d
    nm1, nm2 = n - 1, n - 2
    d[0] = max(_TINY_NUMBER, x[1] - x[0])
    c[1] = (y[1] - y[0]) / d[0]
    for i in range(1, nm1):
        d[i] = max(_TINY_NUMBER, x[i + 1] - x[i])
        b[i] = 2.0 * (d[i - 1] + d[i])
        c[i + 1] = (y[i + 1] - y[i]) / d[i]
        c[i] = c[i + 1] - c[i]
    b[0] = -d[0]
    b[nm1] = -d[nm2]
    c[0] = 0.0
    c[nm1] = 0.0
    if n > 3:
        d31 = max(_TINY_NUMBER, x[3] - x[1])
        d20 = max(_TINY_NUMBER, x[2] - x[0])
        d1 = max(_TINY_NUMBER, x[nm1] - x[n - 3])
        d2 = max(_TINY_NUMBER, x[nm2] - x[n - 4])
        d30 = max(_TINY_NUMBER, x[3] - x[0])
        d3 = max(_TINY_NUMBER, x[nm1] - x[n - 4])
        c[0] = c[2] / d31 - c[1] / d20
        c[nm1] = c[nm2] / d1 - c[n - 3] / d2
        c[0] = c[0] * d[0] * d[0] / d30
        c[nm1] = -c[nm1] * d[nm2] * d[nm2] / d3
    for i in range(1, n):  # forward elimination
        t = d[i - 1] / b[i - 1]
        b[i] -= t * d[i - 1]
        c[i] -= t * c[i - 1]
    c[nm1] /= b[nm1]  # back substitution
    for j in range(nm1):
        i = nm2 - j
        c[i] = (c[i] - d[i] * c[i + 1]) / b[i]
    b[nm1] = (y[nm1] - y[nm2]) / d[nm2] + d[nm2] * (c[nm2] + 2.0 * c[nm1])
    for i in range(nm1):
        b[i] = (y[i + 1] - y[i]) / d[i] - d[i] * (c[i + 1] + 2.0 * c[i])
        d[i] = (c[i + 1] - c[i]) / d[i]
        c[i] *= 3.0
    c[nm1] *= 3.0
    d[nm1] = d[nm2]
    return b, c, d


@dataclass(frozen=True)
class Spline(Function):
    """OpenSim's ``SimmSpline`` through ``(x, y)``: the Forsythe-Malcolm-Moler cubic spline (see the module
    docstring for its end conditions); linear continuation with the end slopes outside the knots."""

    x: tuple[float, ...]
    y: tuple[float, ...]
    kind = "spline"

    def __post_init__(self) -> None:
        xs, ys = _knots(self.x, self.y, self.kind)
        b, c, d = _fmm_coefficients(xs, ys)
        for name, value in (("_xs", xs), ("_ys", ys), ("_b", b), ("_c", c), ("_d", d)):
            value.setflags(write=False)
            object.__setattr__(self, name, value)
        object.__setattr__(self, "_lists", tuple(a.tolist() for a in (xs, ys, b, c, d)))

    def __call__(self, x, order: int = 0):
        xs, ys, b, c, d = self._xs, self._ys, self._b, self._c, self._d
        v = np.asarray(x, dtype=float)
        n = len(xs)
        if order >= 4:
            return np.zeros(v.shape)
        k = _interval(xs, v)
        dx = v - xs[k]
        if order == 0:
            out = ys[k] + dx * (b[k] + dx * (c[k] + dx * d[k]))
            return _ends(v, xs, out, ys[0], ys[n - 1], ys[0] + (v - xs[0]) * b[0],
                         ys[n - 1] + (v - xs[n - 1]) * b[n - 1])
        if order == 1:
            out = b[k] + dx * (2.0 * c[k] + 3.0 * dx * d[k])
            return _ends(v, xs, out, b[0], b[n - 1], b[0], b[n - 1])
        if order == 2:
            out = 2.0 * c[k] + 6.0 * dx * d[k]
            return _ends(v, xs, out, 2.0 * c[0], 2.0 * c[n - 1], 0.0, 0.0)
        return _ends(v, xs, 6.0 * d[k], 6.0 * d[0], 6.0 * d[n - 1], 0.0, 0.0)

    def derivatives(self, x) -> tuple:
        if np.ndim(x) != 0:
            return super().derivatives(x)
        xs, ys, b, c, d = self._lists
        v = float(x)
        n = len(xs)
        k = _interval_one(xs, v) if n >= 3 else 0
        x0, xn = xs[0], xs[n - 1]
        dx = v - xs[k]
        bk, ck, dk = b[k], c[k], d[k]
        f0 = _ends_one(v, x0, xn, ys[k] + dx * (bk + dx * (ck + dx * dk)), ys[0], ys[n - 1],
                       ys[0] + (v - x0) * b[0], ys[n - 1] + (v - xn) * b[n - 1])
        f1 = _ends_one(v, x0, xn, bk + dx * (2.0 * ck + 3.0 * dx * dk), b[0], b[n - 1], b[0], b[n - 1])
        f2 = _ends_one(v, x0, xn, 2.0 * ck + 6.0 * dx * dk, 2.0 * c[0], 2.0 * c[n - 1], 0.0, 0.0)
        f3 = _ends_one(v, x0, xn, 6.0 * dk, 6.0 * d[0], 6.0 * d[n - 1], 0.0, 0.0)
        return f0, f1, f2, f3


@dataclass(frozen=True)
class Multiplier(Function):
    scale: float
    function: Function
    kind = "multiplier"

    def __call__(self, x, order: int = 0):
        return self.scale * self.function(x, order)

    def derivatives(self, x) -> tuple:
        s = self.scale
        f0, f1, f2, f3 = self.function.derivatives(x)
        return s * f0, s * f1, s * f2, s * f3


@dataclass(frozen=True)
class Composite(Function):
    """``outer(inner(x))``; derivatives by the chain rule (Faa di Bruno to the third order)."""

    outer: Function
    inner: Function
    kind = "composite"

    def __call__(self, x, order: int = 0):
        h0 = self.inner(x, 0)
        if order == 0:
            return self.outer(h0, 0)
        h1 = self.inner(x, 1)
        g1 = self.outer(h0, 1)
        if order == 1:
            return g1 * h1
        h2 = self.inner(x, 2)
        g2 = self.outer(h0, 2)
        if order == 2:
            return g2 * h1 * h1 + g1 * h2
        if order == 3:
            return self.outer(h0, 3) * h1 ** 3 + 3.0 * g2 * h1 * h2 + g1 * self.inner(x, 3)
        raise ValueError(f"composite functions have derivatives to order 3, not {order}")

    def derivatives(self, x) -> tuple:
        h0, h1, h2, h3 = self.inner.derivatives(x)
        g0, g1, g2, g3 = self.outer.derivatives(h0)
        return g0, g1 * h1, g2 * h1 * h1 + g1 * h2, g3 * h1 ** 3 + 3.0 * g2 * h1 * h2 + g1 * h3
