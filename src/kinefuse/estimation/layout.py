"""The state layout: names <-> indices of the state vector ``X = [θ, θ', θ'', β]``.

``θ`` are the body's ``n`` coordinates, ``θ'`` and ``θ''`` their rates. The parameters ``p`` (estimated joint
offset components and sensor parameters: those with a nonzero prior std, subject to ``calibration``) are
not stored directly: in prior-whitened coordinates ``w = diag(σ_p)⁻¹ (p − p̄)`` they are split into an
observable part ``β`` (the state) and the unobservable combinations ``α`` (held at the prior, ``α = 0``):
``p = p̄ + diag(σ_p) (N β + G α)`` with ``[N G]`` orthonormal (see :mod:`.observability`). Without
unobservable combinations ``N`` is a rotation and ``β`` the whitened parameters in that basis.

Names follow FORMATS.md ``states.csv``: ``<segment>.<coord>``, ``.vel``, ``.acc``, ``<segment>.offset.x``,
``<sensor>.position.x``, ``<sensor>.gain``, ...
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from functools import cached_property

import numpy as np

from ..model.body import Body
from ..model.kinematics import forward
from ..sensors.base import Sensor


@dataclass(frozen=True, eq=False)
class ParamIndex:
    """Where the estimated parameters come from."""

    names: tuple[str, ...]  # qualified names, e.g. 'forearm.offset.z', 'hand_pose.position.x'
    mean: np.ndarray  # (m_p,) prior means
    std: np.ndarray  # (m_p,) prior stds (> 0)
    drift: np.ndarray  # (m_p,) random-walk std per sqrt(s)
    offset_flat: np.ndarray  # (m_o,) index into the flattened (S*3) offsets of each estimated offset
    sensor_slices: tuple[tuple[int, np.ndarray, np.ndarray], ...]  # (sensor idx, own param idx, p idx)
    # lower Cholesky factor of the prior covariance when it is not diagonal (segment scale priors), else None
    factor: np.ndarray | None = None

    def whiten(self, M: np.ndarray) -> np.ndarray:
        """``L M``, ``L`` the prior covariance's Cholesky factor (``diag(std)`` unless correlated): the map from
        whitened parameters (prior ``N(0, I)``) to parameters, applied to rows of ``M`` (m_p x k)."""
        return self.std[:, None] * M if self.factor is None else self.factor @ M

    def whiten_columns(self, H: np.ndarray) -> np.ndarray:
        """``H L``: a Jacobian with respect to the parameters (k x m_p) made one with respect to the whitened
        parameters."""
        return H * self.std if self.factor is None else H @ self.factor

    @property
    def prior_std(self) -> np.ndarray:
        """The marginal prior std of each parameter (``std`` unless a scale prior adds to it)."""
        return self.std if self.factor is None else np.sqrt(np.sum(self.factor**2, axis=1))


@dataclass(frozen=True, eq=False)
class StateLayout:
    body: Body
    sensors: tuple[Sensor, ...]
    params: ParamIndex
    N: np.ndarray  # (m_p, r) observable basis, whitened coordinates
    G: np.ndarray  # (m_p, g) unobservable basis
    warnings: tuple[str, ...] = ()
    # how many coordinate directions the sensors can fix in one frame when all are present, at a generic state
    # (None: all n). Below n when some coordinates are never fixed by one frame's readings: with inertial
    # sensors only, the root's position.
    coordinate_rank: int | None = None
    # (g, g) factor ``C`` (``C Cᵀ``) of the held combinations' covariance when it is not the prior's (``α ~ N(0,
    # I)``, None): after a static trial that determined them (:func:`carry_parameters`), ``α ~ N(0, C Cᵀ)`` about
    # the prior mean that carries the static's estimate
    alpha_factor: np.ndarray | None = None

    # (cached: the layout and its body are immutable, and a frame reads these a few dozen times)
    @cached_property
    def n(self) -> int:
        return self.body.ncoords

    @cached_property
    def nparams(self) -> int:
        return self.N.shape[1]

    @cached_property
    def size(self) -> int:
        return 3 * self.n + self.nparams

    @cached_property
    def beta(self) -> slice:
        return slice(3 * self.n, self.size)

    @cached_property
    def T(self) -> np.ndarray:
        """``∂p/∂β = diag(σ_p) N`` (``m_p × r``)."""
        return self.params.whiten(self.N)

    @cached_property
    def T_rows(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:attr:`T`'s nonzeros by rows (:func:`nonzero_rows`)."""
        return nonzero_rows(self.T)

    @cached_property
    def T_alpha(self) -> np.ndarray:
        """``∂p/∂α = diag(σ_p) G`` (``m_p × g``): how the held combinations would move the parameters, per
        standard deviation of theirs (``diag(σ_p) G C`` with an :attr:`alpha_factor` ``C``)."""
        return self.params.whiten(self.G if self.alpha_factor is None else self.G @ self.alpha_factor)

    def kinematic_names(self) -> list[str]:
        c = list(self.body.coord_names)
        return c + [f"{x}.vel" for x in c] + [f"{x}.acc" for x in c]

    def split(self, X: np.ndarray):
        """``(q, qd, qdd, β)`` views of a state vector (or of the rows of ``(T, N)`` arrays)."""
        n = self.n
        return X[..., :n], X[..., n : 2 * n], X[..., 2 * n : 3 * n], X[..., 3 * n :]

    def parameters(self, beta: np.ndarray) -> np.ndarray:
        """The parameter vector ``p`` of ``β`` (unobservable part at the prior)."""
        return self.params.mean + self.T @ beta if self.nparams else self.params.mean.copy()

    def offsets(self, p: np.ndarray) -> np.ndarray:
        o = self.body.offsets.reshape(-1).copy()
        o[self.params.offset_flat] = p[: len(self.params.offset_flat)]
        return o.reshape(-1, 3)

    def sensor_params(self, p: np.ndarray) -> list[np.ndarray]:
        """Each sensor's full parameter vector, estimated entries from ``p``, the rest at the prior."""
        out = [s.mean.copy() for s in self.sensors]
        for i, own, pidx in self.params.sensor_slices:
            out[i][own] = p[pidx]
        return out


def nonzero_rows(M: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A matrix's nonzeros by rows, ``(indptr, indices, data)`` as a CSR matrix has them (int64 and float64, for
    the compiled loops that sum over them)."""
    nz = M != 0
    rows, cols = np.nonzero(nz)
    return (np.r_[0, np.cumsum(nz.sum(1))].astype(np.int64), cols.astype(np.int64),
            np.ascontiguousarray(M[rows, cols], dtype=np.float64))


def carry_parameters(src: StateLayout, beta: np.ndarray, P_bb: np.ndarray, dst: StateLayout
                     ) -> tuple[StateLayout, np.ndarray, np.ndarray]:
    """The posterior ``β ~ N(beta, P_bb)`` of ``src``'s parameters (a static trial's) as the prior of ``dst``'s (a
    movement trial's, of the same parameters, whose readings may leave more combinations undetermined): returns
    ``dst`` with its held combinations at ``src``'s estimate (its prior mean moved along ``G``) and their
    covariance ``src``'s (:attr:`StateLayout.alpha_factor`), and ``dst``'s ``(β, P_ββ)``. With the same bases
    this is ``(dst, beta, P_bb)``. The correlations between the held combinations and the rest are left out."""
    a, b = src.params, dst.params
    same_factor = (a.factor is None and b.factor is None) or (
        a.factor is not None and b.factor is not None and np.array_equal(a.factor, b.factor))
    if a.names != b.names or not np.array_equal(a.std, b.std) or not np.array_equal(a.mean, b.mean) \
            or not same_factor:
        raise ValueError("carry_parameters: the two layouts estimate different parameters or priors")
    if src.N.shape == dst.N.shape and np.array_equal(src.N, dst.N):
        return dst, beta, P_bb
    if src.alpha_factor is not None:
        raise ValueError("carry_parameters: the source layout's held combinations are not at their prior")
    A = dst.N.T @ src.N
    # the whitened parameters w = N β + G α (src's held α ~ N(0, I)) split along dst's bases: dst's β is the part
    # along dst.N, dst's held α the part along dst.G (their mean and covariance)
    Ga = dst.G.T @ src.N
    alpha = Ga @ beta
    S = Ga @ P_bb @ Ga.T + dst.G.T @ src.G @ src.G.T @ dst.G
    params = replace(b, mean=b.mean + b.whiten((dst.G @ alpha)[:, None])[:, 0]) if alpha.size else b
    lam, V = np.linalg.eigh(S) if alpha.size else (np.zeros(0), None)
    sd = np.sqrt(np.clip(lam, 0.0, None))
    factor = V * sd if alpha.size else None  # (C Cᵀ = S, also where S is singular to rounding)
    warnings = dst.warnings
    settled = sd[sd < 0.5]
    if settled.size:
        warnings = warnings + (f"of the {sd.size} combinations the movement trial cannot determine, the static trial "
                               f"determines {settled.size} (their std {settled.min():.2g} to {settled.max():.2g} "
                               "of the prior's): all of them are held at the static trial's estimate and "
                               "uncertainty, not at the prior",)
    Ag = dst.N.T @ src.G  # src's held directions that dst estimates: their prior
    return (replace(dst, params=params, alpha_factor=factor, warnings=warnings), A @ beta,
            A @ P_bb @ A.T + Ag @ Ag.T)


def build_params(body: Body, sensors: tuple[Sensor, ...], calibration: str, offset_drift: float,
                 sensor_drift: float) -> ParamIndex:
    names: list[str] = []
    mean: list[float] = []
    std: list[float] = []
    drift: list[float] = []
    offset_flat: list[int] = []
    if calibration == "all":
        for k, seg in enumerate(body.segments):
            for j, c in enumerate("xyz"):
                if seg.offset_std[j] > 0:
                    names.append(f"{seg.name}.offset.{c}")
                    mean.append(seg.offset[j])
                    std.append(seg.offset_std[j])
                    drift.append(offset_drift)
                    offset_flat.append(3 * k + j)
    slices = []
    if calibration in ("all", "sensors"):
        for i, s in enumerate(sensors):
            own = np.flatnonzero(s.std > 0)
            if not own.size:
                continue
            pidx = np.arange(len(names), len(names) + own.size)
            d = sensor_drift if s.drift is None else s.drift
            for j in own:
                names.append(f"{s.name}.{s.param_names[j]}")
                mean.append(s.mean[j])
                std.append(s.std[j])
                drift.append(d)
            slices.append((i, own, pidx))
    mean_a, std_a = np.array(mean, float), np.array(std, float)
    return ParamIndex(tuple(names), mean_a, std_a, np.array(drift, float), np.array(offset_flat, int),
                      tuple(slices), _scale_factor(body, sensors, tuple(names), mean_a, std_a))


def _scale_factor(body: Body, sensors: tuple[Sensor, ...], names: tuple[str, ...], mean: np.ndarray,
                  std: np.ndarray) -> np.ndarray | None:
    """The prior covariance's Cholesky factor when segments have a ``scale_std``, else None.

    A segment of relative size ``1 + s``, ``s ~ N(0, scale_std²)``, moves what is fixed in its frame with it:
    its children's joint centres and its sensors' positions, each by ``s`` times where it is in the segment's
    frame: a sensor's prior mean position; a child's joint centre at the zero pose, which is its offset's prior
    mean plus any translation of its joint at zero coordinates (an OpenSim knee's spline puts the knee 0.4 m
    down the femur with a zero offset; OpenSim's scaling scales that translation too). So the prior covariance
    is ``diag(std²) + Σ_k scale_std_k² v_k v_kᵀ``, ``v_k`` those positions in the offsets' and positions'
    entries (zero elsewhere): a marker and the joint centre near it move together when the segment is longer,
    as a scaling moves them. Only estimated parameters take part."""
    scaled = [(k, seg.scale_std) for k, seg in enumerate(body.segments) if seg.scale_std > 0]
    if not scaled or not names:
        return None
    index = {name: i for i, name in enumerate(names)}
    cov = np.diag(std**2)
    zero = np.zeros(body.ncoords)
    kin = forward(body, zero, zero, zero)  # the zero pose, offsets at their prior means
    for k, s in scaled:
        v = np.zeros(len(names))
        for j, child in enumerate(body.segments):
            if child.parent == k:
                centre = kin.R[k].T @ (kin.p[j] - kin.p[k])  # the child's joint centre in segment k's frame
                for c, x in zip("xyz", centre):
                    i = index.get(f"{child.name}.offset.{c}")
                    if i is not None:
                        v[i] = x
        for sensor in sensors:
            if sensor.segment == k:
                for c in "xyz":
                    i = index.get(f"{sensor.name}.position.{c}")
                    if i is not None:
                        v[i] = mean[i]
        cov += s**2 * np.outer(v, v)
    return np.linalg.cholesky(cov)
