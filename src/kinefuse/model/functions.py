"""Scalar functions of one coordinate, with derivatives: what drives a ``custom`` joint's axes.

OpenSim's CustomJoint moves each of its rotation and translation axes by a function of a coordinate (the knee's
translations are splines of the knee angle). Each function here is immutable and vectorised:
``f(x, order)`` is the value (``order = 0``) or the first, second or third derivative at ``x`` (any shape).
The third derivative is needed for the exact angular-acceleration Jacobians of inertial sensors.

Kinds (``kind`` in a spec table): ``constant`` (``value``), ``linear`` (``slope``, ``intercept``), ``spline``
(natural cubic spline through ``x``, ``y``: second derivative zero at both ends, as OpenSim's
NaturalCubicSpline; outside ``[x0, xn]`` it continues linearly), ``piecewise_linear`` (``x``, ``y``; linear
beyond the ends), ``polynomial`` (``coefficients``, highest power first, as OpenSim), ``multiplier``
(``scale`` times an inner ``function``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


class Function:
    """A function of one variable: ``f(x, order)``, ``order`` 0..3."""

    kind = ""

    def __call__(self, x, order: int = 0) -> np.ndarray:  # pragma: no cover - interface
        raise NotImplementedError


@dataclass(frozen=True)
class Constant(Function):
    value: float
    kind = "constant"

    def __call__(self, x, order: int = 0):
        x = np.asarray(x, dtype=float)
        return np.full(x.shape, self.value if order == 0 else 0.0)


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


@dataclass(frozen=True)
class Polynomial(Function):
    coefficients: tuple[float, ...]  # highest power first
    kind = "polynomial"

    def __call__(self, x, order: int = 0):
        c = np.polyder(np.asarray(self.coefficients, dtype=float), order) if order else np.asarray(
            self.coefficients, dtype=float)
        return np.polyval(c, np.asarray(x, dtype=float)) if c.size else np.zeros(np.shape(x))


@dataclass(frozen=True)
class PiecewiseLinear(Function):
    x: tuple[float, ...]
    y: tuple[float, ...]
    kind = "piecewise_linear"

    def __call__(self, x, order: int = 0):
        xs, ys = np.asarray(self.x), np.asarray(self.y)
        x = np.asarray(x, dtype=float)
        i = np.clip(np.searchsorted(xs, x, side="right") - 1, 0, len(xs) - 2)
        slope = (ys[i + 1] - ys[i]) / (xs[i + 1] - xs[i])
        if order == 0:
            return ys[i] + slope * (x - xs[i])
        return slope if order == 1 else np.zeros(x.shape)


@dataclass(frozen=True)
class Spline(Function):
    """Natural cubic spline through ``(x, y)``; linear continuation outside the knots."""

    x: tuple[float, ...]
    y: tuple[float, ...]
    kind = "spline"

    def __post_init__(self) -> None:
        from scipy.interpolate import CubicSpline

        xs, ys = np.asarray(self.x, dtype=float), np.asarray(self.y, dtype=float)
        object.__setattr__(self, "_cs", CubicSpline(xs, ys, bc_type="natural", extrapolate=True))

    def __call__(self, x, order: int = 0):
        x = np.asarray(x, dtype=float)
        x0, x1 = self.x[0], self.x[-1]
        inside = np.clip(x, x0, x1)
        out = self._cs(inside, order) if order <= 3 else np.zeros(x.shape)
        lo, hi = x < x0, x > x1
        if np.any(lo) or np.any(hi):  # natural ends: continue along the end tangents
            out = np.array(out, dtype=float)
            for mask, xe in ((lo, x0), (hi, x1)):
                if np.any(mask):
                    if order == 0:
                        out[mask] = self._cs(xe) + self._cs(xe, 1) * (x[mask] - xe)
                    elif order == 1:
                        out[mask] = self._cs(xe, 1)
                    else:
                        out[mask] = 0.0
        return out


@dataclass(frozen=True)
class Multiplier(Function):
    scale: float
    function: Function
    kind = "multiplier"

    def __call__(self, x, order: int = 0):
        return self.scale * self.function(x, order)
