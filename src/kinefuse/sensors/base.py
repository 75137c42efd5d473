"""The sensor interface: every sensor is a forward-kinematics model of its expected reading.

A sensor of a given type knows (FORMATS.md, "sensors" table):

- ``predict(body, kin, params)``: the expected reading ``f(x)`` (``(..., dim)``), for one frame or many;
- ``residual(z, pred)``: the innovation in the sensor's tangent space (``z - f`` for vectors; the rotation
  vector of ``conj(q_pred) ⊗ q_meas`` for orientations, so the sign of a quaternion reading is arbitrary);
- ``jacobian(body, state, kin, params, z)``: the blocks ``H`` of the measurement Jacobian, defined by
  ``residual(z, f(x + δ)) = residual(z, f(x)) - H δ + O(δ²)`` (for vectors ``H = ∂f/∂x``), for the state
  blocks it touches only: coordinates ``q``, their rates ``qd`` and ``qdd``, joint ``offset`` (flattened
  ``(S*3)``, segment-major) and its own ``params`` (ordered as ``param_names``);
- its calibration parameters with prior means and stds, and its noise std per residual component
  (the noise model is kept apart from the prediction: :meth:`whiten`).

A user adds a sensor type by subclassing :class:`Sensor` (``predict`` is all that is required) and
registering it with :func:`kinefuse.sensors.register_sensor_type`; without an analytic ``jacobian``, the
finite-difference one of this base class is used. :func:`check_derivatives` compares a supplied Jacobian
against finite differences and raises with the worst entry.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from ..model.body import Body
from ..model.kinematics import Kinematics, forward
from ..model.spec import _Where, check_name, number, vector

BLOCKS = ("q", "qd", "qdd", "offset", "params")


@dataclass(frozen=True, eq=False)
class FrameState:
    """The kinematic state of one frame: coordinates and rates ``(n,)``, joint offsets ``(S, 3)``."""

    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    offsets: np.ndarray

    def kinematics(self, body: Body, columns: bool = True) -> Kinematics:
        return forward(body, self.q, self.qd, self.qdd, self.offsets, columns=columns)


@dataclass(eq=False)
class Jacobian:
    """Blocks of ``H`` (``tangent_dim`` rows each); ``None`` for a block the sensor does not touch."""

    q: np.ndarray | None = None
    qd: np.ndarray | None = None
    qdd: np.ndarray | None = None
    offset: np.ndarray | None = None
    params: np.ndarray | None = None

    def get(self, block: str) -> np.ndarray | None:
        return getattr(self, block)


class DerivativeError(AssertionError):
    """A supplied Jacobian disagrees with finite differences."""


@dataclass(eq=False)
class Sensor:
    """Base class of all sensor types. Subclasses set the class attributes and implement ``predict``."""

    kind: ClassVar[str] = ""
    components: ClassVar[tuple[str, ...]] = ()
    param_names: ClassVar[tuple[str, ...]] = ()
    #: which state blocks the analytic Jacobian touches
    blocks: ClassVar[tuple[str, ...]] = BLOCKS
    #: spec fields accepted besides the common ones (name, type, segment, noise, drift)
    spec_fields: ClassVar[frozenset[str]] = frozenset()

    name: str
    segment: int  # index of the segment the sensor is attached to (-1: none, e.g. goniometer)
    mean: np.ndarray  # prior mean of the parameters, ordered as param_names
    std: np.ndarray  # prior std of the parameters; 0 = known exactly
    noise: np.ndarray  # reading noise std per residual component
    drift: float | None = None  # per-sensor random-walk override (per unit / sqrt(s))
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def dim(self) -> int:
        """Number of reading components (columns in a recording)."""
        return len(self.components)

    @property
    def tangent_dim(self) -> int:
        """Number of residual components (orientation readings have 4 components, 3 residuals)."""
        return len(self.noise)

    @property
    def columns(self) -> tuple[str, ...]:
        return tuple(f"{self.name}.{c}" for c in self.components)

    def qualified_param_names(self) -> tuple[str, ...]:
        return tuple(f"{self.name}.{p}" for p in self.param_names)

    # -- the model ------------------------------------------------------------------------------------
    def predict(self, body: Body, kin: Kinematics, params: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def residual(self, z: np.ndarray, pred: np.ndarray) -> np.ndarray:
        return np.asarray(z, dtype=float) - pred

    def add_noise(self, pred: np.ndarray, e: np.ndarray) -> np.ndarray:
        """A reading whose residual against ``pred`` is ``e`` (``(..., tangent_dim)``): the simulator's noise."""
        return pred + e

    def whiten(self, r: np.ndarray) -> np.ndarray:
        return r / self.noise

    @property
    def reads_rates(self) -> bool:
        """Whether the model reads the coordinates' rates (a ``qd`` or ``qdd`` block: a gyroscope, an
        accelerometer, or a user type with the default blocks). Frames without such a sensor get the kinematics
        without velocities and accelerations (``forward(..., rates=False)``)."""
        return "qd" in self.blocks or "qdd" in self.blocks

    @property
    def screens_readings(self) -> bool:
        """Whether :meth:`disturbed` can say yes (the filter skips the check otherwise)."""
        return False

    def disturbed(self, body: Body, kin: Kinematics, params: np.ndarray, z: np.ndarray) -> bool:
        """Whether the reading ``z`` is physically implausible at the kinematics ``kin`` and parameters
        ``params``, by a check of the sensor's own that does not use the noise model (a magnetometer inside a
        disturbed field: :class:`~kinefuse.sensors.magnetometer.Magnetometer`). The filter leaves such readings
        out of the frame. By default no reading is."""
        return False

    def jacobian(
        self, body: Body, state: FrameState, kin: Kinematics, params: np.ndarray, z: np.ndarray | None = None
    ) -> Jacobian:
        """Finite-difference Jacobian (the default for user-defined sensor types without an analytic one)."""
        return numerical_jacobian(self, body, state, params, z)

    @classmethod
    def evaluate_many(
        cls, sensors: list["Sensor"], body: Body, state: FrameState, kin: Kinematics, params: list[np.ndarray],
        zs: list[np.ndarray],
    ) -> tuple[np.ndarray, dict[str, np.ndarray | None], list[np.ndarray | None]]:
        """Residuals and Jacobians of several sensors of this type in one frame, stacked in order.

        Returns ``(r, blocks, own)``: ``r`` (sum of tangent dims,), ``blocks[b]`` the stacked rows of block
        ``b`` of q, qd, qdd, offset (None if no sensor touches it), and each sensor's ``params`` block (a list,
        or one array ``(sensors, tangent dim, params)`` when every block has that shape: :class:`Marker`).
        This default loops; a type may override it with a vectorised version (see :class:`Marker`).
        """
        rs, own = [], []
        rows: dict[str, list] = {b: [] for b in ("q", "qd", "qdd", "offset")}
        width = {"q": body.ncoords, "qd": body.ncoords, "qdd": body.ncoords, "offset": 3 * body.nsegments}
        for s, p, z in zip(sensors, params, zs):
            rs.append(s.residual(z, s.predict(body, kin, p)))
            J = s.jacobian(body, state, kin, p, z)
            for b in rows:
                Jb = J.get(b)
                rows[b].append(np.zeros((s.tangent_dim, width[b])) if Jb is None else Jb)
            own.append(J.params)
        blocks = {b: (np.concatenate(v) if any(sensors[i].blocks.count(b) for i in range(len(sensors))) else None)
                  for b, v in rows.items()}
        return np.concatenate(rs), blocks, own

    # -- spec -----------------------------------------------------------------------------------------
    @classmethod
    def from_spec(cls, table: dict[str, Any], body: Body, w: _Where) -> "Sensor":
        """Build the sensor from its ``[[sensors]]`` table. Subclasses parse their own fields."""
        raise NotImplementedError


# -- helpers for subclasses ----------------------------------------------------------------------------
COMMON_FIELDS = frozenset({"name", "type", "segment", "noise", "drift"})


def check_fields(cls: type[Sensor], table: dict, w: _Where, segment_required: bool = True) -> None:
    allowed = COMMON_FIELDS | cls.spec_fields
    for key in table:
        if key not in allowed:
            raise w.err(key, f"unknown field for a {cls.kind} sensor (expected one of {', '.join(sorted(allowed))})",
                        raw=True)
    if not segment_required and "segment" in table:
        raise w.err("segment", f"a {cls.kind} sensor is not attached to a segment")


def segment_of(table: dict, body: Body, w: _Where) -> int:
    name = table.get("segment")
    if not isinstance(name, str):
        raise w.err("segment", "is required (the name of the segment the sensor is attached to)")
    try:
        return body.segment_index(name)
    except KeyError:
        raise w.err("segment", f"unknown segment {name!r}") from None


def scalar_noise(table: dict, w: _Where, n: int) -> np.ndarray:
    value = table.get("noise")
    if value is None:
        raise w.err("noise", "is required (the reading noise std)")
    if isinstance(value, list):
        arr = vector(w, table, "noise", n)
    else:
        arr = np.full(n, number(w, table, "noise"))
    if np.any(arr <= 0):
        raise w.err("noise", f"must be > 0, got {value!r}")
    return arr


def param_block(table: dict, w: _Where, key: str, n: int, default) -> tuple[np.ndarray, np.ndarray]:
    mean = vector(w, table, key, n, default=default)
    std = vector(w, table, f"{key}_std", n, default=0.0, nonneg=True, scalar_ok=True)
    return mean, std


def scalar_param(table: dict, w: _Where, key: str, default: float) -> tuple[np.ndarray, np.ndarray]:
    mean = number(w, table, key, default=default)
    std = number(w, table, f"{key}_std", default=0.0, nonneg=True)
    return np.array([mean]), np.array([std])


def common(table: dict, w: _Where) -> dict[str, Any]:
    name = check_name(w, "name", table.get("name"))
    drift = number(w, table, "drift", nonneg=True)
    return {"name": name, "drift": drift}


def reject_position_std(cls: type[Sensor], table: dict, w: _Where) -> None:
    """Position does not enter the reading of rotation-only sensors; it may be given, not estimated."""
    if "position" in table:
        vector(w, table, "position", 3)
    std = table.get("position_std", 0.0)
    if np.any(np.asarray(std, dtype=float) != 0):
        raise w.err("position_std", f"a {cls.kind} reading does not depend on the sensor's position: use 0")


# -- derivatives ----------------------------------------------------------------------------------------
def numerical_jacobian(
    sensor: Sensor, body: Body, state: FrameState, params: np.ndarray, z: np.ndarray | None = None,
    step: float = 1e-6, blocks: tuple[str, ...] = BLOCKS,
) -> Jacobian:
    """Central finite differences of the residual, ``H = -∂r/∂x``, for every block.

    All perturbed states are evaluated in one batched forward-kinematics call.
    """
    params = np.asarray(params, dtype=float)
    if z is None:
        z = sensor.predict(body, state.kinematics(body, columns=False), params)
    base = {"q": state.q, "qd": state.qd, "qdd": state.qdd, "offset": state.offsets.reshape(-1), "params": params}
    sizes = [base[b].size for b in blocks]
    m = sum(sizes)
    batch = {b: np.repeat(np.asarray(v, dtype=float)[None], 2 * m, 0) for b, v in base.items()}
    row = 0
    for b, size in zip(blocks, sizes):
        for i in range(size):
            batch[b][2 * row, i] += step
            batch[b][2 * row + 1, i] -= step
            row += 1
    kin = forward(body, batch["q"], batch["qd"], batch["qdd"], batch["offset"].reshape(2 * m, -1, 3))
    r = sensor.residual(z, sensor.predict(body, kin, batch["params"]))
    H = -(r[0::2] - r[1::2]).T / (2 * step)
    out = Jacobian()
    start = 0
    for b, size in zip(blocks, sizes):
        setattr(out, b, H[:, start : start + size].copy())
        start += size
    return out


def check_derivatives(
    sensor: Sensor, body: Body, state: FrameState, params: np.ndarray, z: np.ndarray | None = None,
    rtol: float = 1e-6, atol: float = 1e-7, step: float = 1e-6,
) -> float:
    """Compare the sensor's Jacobian with central finite differences; raise :class:`DerivativeError` naming
    the worst entry when ``|H - H_fd| > atol + rtol |H_fd|`` anywhere. Returns the worst absolute error."""
    kin = state.kinematics(body, columns=True)
    H = sensor.jacobian(body, state, kin, params, z)
    F = numerical_jacobian(sensor, body, state, params, z, step=step)
    max_err, worst_excess, worst = 0.0, 0.0, None
    for block in BLOCKS:
        f = F.get(block)
        h = H.get(block)
        if h is None:
            h = np.zeros_like(f)
        if h.shape != f.shape:
            raise DerivativeError(f"{sensor.name}: block {block!r} has shape {h.shape}, expected {f.shape}")
        if not f.size:
            continue
        err = np.abs(h - f)
        excess = err - (atol + rtol * np.abs(f))
        i = np.unravel_index(np.argmax(excess), excess.shape)
        max_err = max(max_err, float(err.max()))
        if excess[i] > worst_excess:
            worst_excess, worst = excess[i], (block, i, h[i], f[i])
    if worst is not None:
        block, i, a, f = worst
        raise DerivativeError(
            f"{sensor.name} ({sensor.kind}): d residual[{i[0]}] / d {block}[{i[1]}]: "
            f"analytic {a:.9g}, finite difference {f:.9g}"
        )
    return max_err
