"""The filter: predict (eqs. 6-8), MAP update by Levenberg-Marquardt (eq. 13), posterior (eq. 14), per frame.

The posterior information uses the measurement Jacobian at the prediction by default, at the optimum
(eq. 14 as written) with ``information_at = "optimum"``; see :class:`.options.EstimationOptions`.
Readings whose normalised innovation exceeds a chi-square gate are rejected and counted. Before that, sensors
with a physical check of their own (:meth:`~kinefuse.sensors.base.Sensor.disturbed`: a magnetometer's norm and
dip tolerances) leave out the readings it finds implausible at the prediction, or, in a frame solved from the
prior, at that frame's solution, which is then solved again without them (:func:`_rescreen`); counted too.

``run_filter(body, sensors, time, readings, options)`` is a function of immutable inputs; the carry
(``X``, ``P``) is explicit in the loop. Readings are one ``(T, dim)`` array per sensor with NaN where missing:
shapes stay fixed, a reading with any non-finite component is masked out of that frame.

Start-up: the parameters are held at their prior (no information, no drift) until the first frame whose
readings determine every coordinate; the unobservable parameter combinations (:mod:`.observability`) are
never updated. While the parameters are held, their prior uncertainty is not dropped: each frame's readings are
weighted by their noise together with the spread that the uncertain placements and sizes give them
(:func:`considered`, a per-frame "consider" covariance), so that a few markers on one segment, whose
placements may be centimetres off, are not fitted to their millimetre noise by moving the coordinates.
Divergence (the normalised innovation far outside its distribution for ``divergence_frames`` frames in a row,
or a covariance that is no longer positive definite) re-initialises the kinematic states from the data, and
is reported.
"""

from __future__ import annotations

import time as _time
from dataclasses import dataclass, field
from typing import Callable, NamedTuple, Sequence

import numpy as np
from scipy.linalg import solve_triangular
from scipy.linalg.blas import dtrsm
from scipy.special import chdtri  # (scipy.stats would add a second to every start-up)
from threadpoolctl import threadpool_limits

from ..model.body import Body
from ..model.kinematics import forward
from ..sensors.base import FrameState, Sensor
from . import compiled, dense
from .assemble import StackPlan, stack, stack_plan
from .layout import StateLayout, build_params
from .observability import (block_bases, coordinate_rank, describe_held, gyroscope_bias_directions,
                            release_by_dynamics, unobservable_basis)
from .options import EstimationOptions
from .reparam import reparameterise, rotation_blocks
from .process import beta_drift_rate, jerk_variances, predict, predict_rows
from .update import map_update, times_P, times_Ht

Progress = Callable[[int, int], None]


@dataclass(frozen=True, eq=False)
class FilterOutput:
    """Per-frame estimates of every reported quantity, with the diagnostics of the run."""

    time: np.ndarray  # (T,)
    names: tuple[str, ...]  # kinematic states then parameters, named as in states.csv
    mean: np.ndarray  # (T, Q)
    std: np.ndarray  # (T, Q)
    layout: StateLayout
    iterations: np.ndarray  # (T,) LM iterations per frame
    status: tuple[str, ...]  # (T,) Status name per frame
    nis: np.ndarray  # (T,) normalised innovation squared at the prediction
    dof: np.ndarray  # (T,) number of residual components in the frame
    residual_sq: dict[str, float]  # sensor -> sum of squared residuals at the estimate (reading units; with
    # information_at = "prediction" those of the last step linearised, see map_update's linearise_last_step;
    # a pose's rotation residuals under '<sensor>.rotation')
    residual_count: dict[str, int]  # sensor -> number of residual components
    innovation_sq: dict[str, float]  # sensor -> sum of r̃² / S_ii (normalised innovations)
    started_frame: int
    seconds: float  # the estimator loop only (not building the layout)
    ball_cov: dict[str, np.ndarray]  # segment -> (T, 3, 3) covariance of its exp-map coordinates
    warnings: tuple[str, ...] = ()
    events: tuple[dict, ...] = field(default_factory=tuple)
    rejected: dict[str, int] = field(default_factory=dict)  # sensor -> readings rejected as outliers
    final: tuple[np.ndarray, np.ndarray] | None = None  # (X, P) at the last frame (state coordinates)
    disturbed: dict[str, int] = field(default_factory=dict)  # sensor -> readings left out by its own check


@dataclass(frozen=True, eq=False)
class FrameTrace:
    """One frame of a filter run, as :func:`run_filter` processed it."""

    used: tuple[int, ...]  # sensors whose readings were used (present and not rejected)
    use_params: bool  # the parameters were estimated (after start-up)
    reset: bool  # the kinematic states were re-initialised from the prior before this frame's update
    flipped: tuple[str, ...]  # segments whose rotation vector was flipped (Grassia) after the update
    X: np.ndarray  # the posterior mean (after any flip)


class Pass(NamedTuple):
    """One frame of a pass over a relinearisation block (the filter's own, or the linear pass over a lag's
    frames), what :func:`.smoother.rts_means` takes: ``X = X̃ + P̃ y`` and ``P = P̃ − Bᵀ B``, ``B = L⁻¹ H P̃``."""

    Xp: np.ndarray  # the predicted mean X̃
    X: np.ndarray  # the posterior mean
    P: np.ndarray  # the posterior covariance
    y: np.ndarray | None  # P̃⁻¹ (X − X̃) (None: no readings, X = X̃)
    gain: tuple[np.ndarray, np.ndarray] | None  # (Bᵀ, L) of the posterior, L in its lower triangle
    H: np.ndarray | None  # the whitened Jacobian the posterior was made with
    D: np.ndarray | None = None  # the posterior's sensitivities to the held combinations (not read by rts_means)


def build_layout(body: Body, sensors: tuple[Sensor, ...], options: EstimationOptions,
                 seen: Sequence[bool] | None = None) -> StateLayout:
    """The state of a trial of this model: its parameters, and which combinations of them the readings can
    determine. ``seen``: which sensors have a reading somewhere in the trial (default: all). No reading depends
    on the parameters of the others, so those are held with the unobservable combinations (at their prior, or a
    static trial's estimate: :func:`.layout.carry_parameters`), named in one warning; and the analysis of what
    the data can determine leaves those sensors out. Were they in it, a combination they would determine with
    others (a marker cluster's turn about a joint) would be held as a whole, and the estimate of the others
    would move these along with it."""
    seen = None if seen is None or all(seen) else tuple(bool(x) for x in seen)
    params = build_params(body, sensors, options.calibration, options.offset_drift, options.sensor_drift)
    N, G, desc = unobservable_basis(body, sensors, params, seen=seen)
    if options.observability in ("window", "bias"):
        within = gyroscope_bias_directions(sensors, params) if options.observability == "bias" else None
        N2, G2 = release_by_dynamics(body, sensors, params, N, G, within=within, seen=seen)
        if G2.shape[1] < G.shape[1]:
            N, G, desc = N2, G2, describe_held(params, sensors, G2, seen)
    rank = coordinate_rank(body, sensors, params, seen=seen)
    if rank < body.ncoords:
        desc = [f"one frame's readings fix only {rank} of the {body.ncoords} coordinate directions (e.g. inertial "
                "sensors never fix the root's position); the calibration starts at the first frame that fixes "
                "those"] + list(desc)
    if not options.hold_unobservable:
        m = len(params.names)
        desc = [d.replace("; it is held at its prior", "; it is estimated all the same (hold_unobservable = false)")
                for d in desc]
        N, G = np.eye(m), np.zeros((m, 0))
    N, G = block_bases(N, G)
    return StateLayout(body, sensors, params, N, G, tuple(desc), rank)


def seen_in(readings: list[np.ndarray]) -> tuple[bool, ...]:
    """Per sensor, whether it has a whole reading in some frame of ``readings`` (one ``(T, dim)`` array per sensor,
    NaN where missing): the ``seen`` of :func:`build_layout`."""
    return tuple(bool(np.all(np.isfinite(z), axis=1).any()) for z in readings)


def initial_state(layout: StateLayout, options: EstimationOptions,
                  params_prior: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The first frame's prior: coordinates from the model, rates and accelerations from the options, the
    parameters ``β ~ N(0, I)`` (their whitened prior) or ``params_prior = (β, P_ββ)`` (e.g. the posterior of a
    static trial with the same layout)."""
    body, n = layout.body, layout.n
    X = np.zeros(layout.size)
    X[:n] = body.initial
    var = np.concatenate([
        np.maximum(body.initial_std, 1e-6) ** 2,
        np.full(n, options.initial_rate_std**2),
        np.full(n, options.initial_acc_std**2),
        np.ones(layout.nparams),
    ])
    P = np.diag(var)
    if params_prior is not None and layout.nparams:
        beta, Pbb = params_prior
        if beta.shape != (layout.nparams,) or Pbb.shape != (layout.nparams, layout.nparams):
            raise ValueError("params_prior: shapes do not match the layout")
        X[layout.beta] = beta
        P[layout.beta, layout.beta] = Pbb
    return X, P


class _Frame:
    """The readings of one frame bound to the state: ``measure(X) -> (r_w, H_w)``, whitened by the readings'
    noise and, with ``whiten`` (a lower-triangular ``W``, ``W Wᵀ`` the frame's whitened noise covariance, see
    :func:`considered`), decorrelated by ``W⁻¹`` as well."""

    def __init__(self, layout: StateLayout, present: list[tuple[int, np.ndarray]], use_params: bool,
                 whiten: np.ndarray | None = None):
        self.layout, self.present, self.use_params, self.whiten = layout, present, use_params, whiten
        st = _frame_statics(layout, tuple(i for i, _ in present))
        self.plan, self.noise, self.rates, self.rows, self.by_dim = st.plan, st.noise, st.rates, st.rows, st.by_dim
        self.statics = st  # (the same object for every frame of these sensors: what callers may key a cache by)
        self.compiled = None if st.compiled is None else compiled.frame_plan(st.compiled, present)
        self.m = len(st.noise)
        # the column blocks in which the Jacobian may be nonzero: the coordinates (with the rates and accelerations
        # where a sensor reads them) and the parameters where they are estimated
        n = layout.n
        self.columns = (slice(0, 3 * n if self.rates else n),) + ((layout.beta,) if use_params and layout.nparams
                                                                 else ())
        self._alpha: dict[bytes, np.ndarray] = {}
        # the gate's A = H D + ∂r/∂α of these readings at the prediction, for the D update when its Jacobian is
        # the prediction's (set by _gate; None until then)
        self.gate_held: np.ndarray | None = None
        self._anchor: tuple[float, np.ndarray] | None = None  # (w, w times the parameters' columns at the prediction)

    def anchor(self, weight: float, H_prediction: np.ndarray) -> None:
        """From now on ``measure`` gives the parameters' columns as ``weight`` times those of
        ``H_prediction`` (this frame's whitened Jacobian at the prediction) plus ``1 − weight`` times the
        iterate's (the option ``parameter_jacobian_at_prediction``)."""
        if weight > 0 and self.use_params and self.layout.nparams:
            self._anchor = (weight, weight * H_prediction[:, self.layout.beta])

    def alpha_jacobian(self, X: np.ndarray) -> np.ndarray:
        """Whitened ``∂r/∂α`` (m x g): the Jacobian of the unobservable combinations (cached by ``measure``)."""
        key = X.tobytes()
        if key not in self._alpha:
            self.measure(X)
        return self._alpha[key]

    def forget(self) -> None:
        """Drop the ``∂r/∂α`` kept from earlier evaluations (the smoother's frames live for the whole trial and
        are evaluated once per pass: what ``measure`` kept for one pass is not needed in the next)."""
        self._alpha.clear()

    def without(self, drop: set[int]) -> "_Frame":
        """The frame without the readings of the sensors ``drop`` (and without ``whiten``, which was the
        covariance of all of them)."""
        return _Frame(self.layout, [(i, z) for i, z in self.present if i not in drop], self.use_params)

    def unwhiten(self, v: np.ndarray) -> np.ndarray:
        """Residuals of ``measure`` back in noise-whitened units, reading by reading: ``W v``."""
        return v if self.whiten is None else self.whiten @ v

    def unwhiten_diag(self, S: np.ndarray) -> np.ndarray:
        """The diagonal of ``W S Wᵀ``: a covariance of ``measure``'s residuals in noise-whitened units."""
        return np.diag(S).copy() if self.whiten is None else np.sum((self.whiten @ S) * self.whiten, axis=1)

    def measure(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        L = self.layout
        out = None
        if self.compiled is not None:  # every reading one the kernel takes: one compiled evaluation, whitened
            out = compiled.evaluate(self.compiled, L, X, self.use_params)
        if out is not None:
            r, H, Ha = out
            return self._finish(X, r, H, Ha)
        q, qd, qdd, beta = L.split(X)
        if L.nparams:
            p = L.parameters(beta)
            offsets, own = L.offsets(p), L.sensor_params(p)
        else:  # nothing estimated (or all held): every parameter at its prior mean, the same in every evaluation
            offsets, own = _at_prior(L)
        kin = forward(L.body, q, qd, qdd, offsets, columns=True, rates=self.rates)
        state = FrameState(q, qd, qdd, offsets)
        r, Hx, Hp = stack(L.body, L.sensors, L.params, self.present, own, state, kin, self.use_params, self.plan)
        H = np.zeros((self.m, L.size))
        inv = 1.0 / self.noise[:, None]
        np.multiply(Hx, inv, out=H[:, : 3 * L.n])
        r /= self.noise
        Ha = np.zeros((self.m, L.G.shape[1]))
        if self.use_params and L.nparams:
            Hp *= inv
            H[:, L.beta] = Hp @ L.T
            Ha = Hp @ L.T_alpha
        return self._finish(X, r, H, Ha)

    def _finish(self, X: np.ndarray, r: np.ndarray, H: np.ndarray, Ha: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The whitened ``(r, H)`` decorrelated by ``whiten``, ``H_α`` kept for :meth:`alpha_jacobian`, the
        parameters' columns blended with the anchor's."""
        L = self.layout
        if self.whiten is not None:
            r = solve_triangular(self.whiten, r, lower=True)
            H = solve_triangular(self.whiten, H, lower=True)
        if len(self._alpha) >= 256:  # a frame's LM makes at most max_iterations + 1 evaluations
            self._alpha.pop(next(iter(self._alpha)))
        self._alpha[X.tobytes()] = Ha
        if self._anchor is not None:
            w, wH = self._anchor
            H[:, L.beta] = wH + (1.0 - w) * H[:, L.beta]
        return r, H


@dataclass(frozen=True, eq=False)
class _FrameStatics:
    """What a frame of given sensors needs that does not depend on the readings (:func:`_frame_statics`)."""

    plan: StackPlan
    noise: np.ndarray  # (m,) the readings' noise stds
    rates: bool  # whether the kinematics need rates
    rows: tuple[tuple[int, slice], ...]  # (sensor, its rows of the frame's residual vector)
    by_dim: dict[int, tuple[list[int], np.ndarray]]  # reading dimension d -> (sensors, their (k, d) rows)
    compiled: tuple | None = None  # every reading one the kernel takes (markers, poses, orientations,
    # goniometers): the compiled evaluation's statics (:func:`.compiled.frame_statics`)


def _at_prior(layout: StateLayout) -> tuple[np.ndarray, list[np.ndarray]]:
    """The joint offsets and each sensor's parameters with every parameter at its prior mean (read-only; cached
    on the layout)."""
    out = layout.__dict__.get("_at_prior")
    if out is None:
        p = layout.parameters(np.zeros(0))
        offsets, own = layout.offsets(p), layout.sensor_params(p)
        for a in [offsets] + own:
            a.setflags(write=False)
        out = layout.__dict__["_at_prior"] = (offsets, own)
    return out


def _frame_statics(layout: StateLayout, ids: tuple[int, ...]) -> _FrameStatics:
    """:class:`_FrameStatics` of a frame of the sensors ``ids`` (cached on the layout: most frames of a trial
    have the same sensors)."""
    cache = layout.__dict__.setdefault("_frame_statics", {})
    out = cache.get(ids)
    if out is None:
        if len(cache) >= 256:
            cache.pop(next(iter(cache)))
        noise = np.concatenate([layout.sensors[i].noise for i in ids]) if ids else np.zeros(0)
        noise.setflags(write=False)
        rows, start = [], 0
        groups: dict[int, tuple[list[int], list[int]]] = {}
        for i in ids:
            d = layout.sensors[i].tangent_dim
            rows.append((i, slice(start, start + d)))
            sensors, starts = groups.setdefault(d, ([], []))
            sensors.append(i)
            starts.append(start)
            start += d
        by_dim = {d: (sensors, np.array(starts, dtype=np.intp)[:, None] + np.arange(d))
                  for d, (sensors, starts) in groups.items()}
        for _, idx in by_dim.values():
            idx.setflags(write=False)
        out = cache[ids] = _FrameStatics(stack_plan(layout.sensors, layout.params, list(ids)), noise,
                                         any(layout.sensors[i].reads_rates for i in ids), tuple(rows), by_dim,
                                         compiled.frame_statics(layout, ids))
    return out


def residual_groups(sensor: Sensor) -> list[tuple[str, slice]]:
    """Residual components reported together: a pose's position (m) and rotation (rad) apart."""
    if sensor.kind == "pose":
        return [(sensor.name, slice(0, 3)), (f"{sensor.name}.rotation", slice(3, 6))]
    return [(sensor.name, slice(0, sensor.tangent_dim))]


def group_rows(frame: _Frame, groups: list[list[tuple[str, slice]]]):
    """``(key, rows)`` of every residual group (:func:`residual_groups`, one list per sensor) in the frame:
    ``rows`` index the frame's residual vector."""
    for i, rows in frame.rows:
        for key, part in groups[i]:
            yield key, np.arange(rows.start, rows.stop)[part]


def determines_coordinates(layout: StateLayout, frame: _Frame, X: np.ndarray) -> bool:
    """Whether the frame's readings alone fix every coordinate direction that the model's sensors can fix in one
    frame (the column rank of ``∂r/∂θ`` reaches :attr:`StateLayout.coordinate_rank`, which is ``n`` unless, as
    with inertial sensors alone, some directions are never fixed by one frame)."""
    need = layout.n if layout.coordinate_rank is None else layout.coordinate_rank
    if need == 0 or frame.m < need:
        return False
    _, H = frame.measure(X)
    sv = np.linalg.svd(H[:, : layout.n], compute_uv=False)
    return bool(sv.size and sv.max() > 0 and np.sum(sv > 1e-6 * sv.max()) >= need)


def run_filter(
    body: Body, sensors: tuple[Sensor, ...], time: np.ndarray, readings: list[np.ndarray],
    options: EstimationOptions = EstimationOptions(), progress: Progress | None = None,
    layout: StateLayout | None = None, trace: list | None = None,
    params_prior: tuple[np.ndarray, np.ndarray] | None = None,
) -> FilterOutput:
    """The filter over ``time`` (T,) and ``readings`` (one ``(T, dim)`` array per sensor, NaN where missing).

    ``trace``: if a list, one :class:`FrameTrace` per frame is appended (what the smoother needs to re-run the
    frame: the readings used after gating, whether the parameters were estimated, a re-initialisation, the
    Grassia flips, and the posterior mean). ``params_prior``: see :func:`initial_state`.
    """
    time = np.asarray(time, dtype=float)
    T = len(time)
    if len(readings) != len(sensors):
        raise ValueError("one readings array per sensor")
    present_mask = [np.all(np.isfinite(z), axis=1) for z in readings]
    with threadpool_limits(1):
        layout = layout or build_layout(body, sensors, options, seen_in(readings))
        compiled.prepare(layout)  # (numba's import and the kernel's load, outside the timed loop)
        t_start = _time.perf_counter()  # the estimator loop (not the model analysis above)
        warnings = list(layout.warnings)
        events: list[dict] = []
        n, names_kin = layout.n, layout.kinematic_names()
        names = tuple(names_kin) + layout.params.names
        Q = len(names)
        mean = np.empty((T, Q))
        std = np.empty((T, Q))
        iterations = np.zeros(T, int)
        status: list[str] = []
        nis = np.zeros(T)
        dof = np.zeros(T, int)
        groups = [residual_groups(s) for s in sensors]
        keys = list(dict.fromkeys(key for g in groups for key, _ in g))
        # per sensor, the residual group (index into keys) of each of its components
        group_of = [np.concatenate([np.full(sl.stop - sl.start, keys.index(key)) for key, sl in g]).astype(np.intp)
                    for g in groups]
        acc_res, acc_inn = np.zeros(len(keys)), np.zeros(len(keys))
        acc_n = np.zeros(len(keys), dtype=np.int64)
        ids_of: dict = {}  # a frame's statics -> the residual group of each of its rows
        balls = ball_blocks(body)
        ball_cov = {name: np.empty((T, 3, 3)) for name in balls}
        ball_idx = ball_index(balls)
        rblocks = rotation_blocks(layout)
        jerk_var = jerk_variances(layout, options.jerk_std)
        beta_rate = beta_drift_rate(layout)
        X0, P0 = initial_state(layout, options, params_prior)
        X, P = X0, P0
        started = layout.nparams == 0
        started_frame = 0 if started else -1
        bad_run = 0
        recovered, misfit = True, False  # consistent since the last re-initialisation; model misfit reported
        last_reinit = -(10**9)
        all_rejected = 0  # consecutive frames with at least half of their readings rejected
        rejected = {s.name: 0 for s in sensors}
        screened = frozenset(i for i, s in enumerate(sensors) if s.screens_readings)  # with a physical check
        disturbed = {s.name: 0 for s in sensors}
        # the chi-square quantile 1 - p, computed as the survival quantile: exact for tiny p, infinite for p = 0
        gates = {d: float(chdtri(d, options.outlier_probability)) for d in {s.tangent_dim for s in sensors}}
        # the last consistent estimate: X and the parameters' block of P, copied (the prediction is made in the
        # posterior's array and the posterior in the prediction's: nothing else keeps them, unless the
        # relinearisation's blocks keep the posteriors, or a decorrelated frame's report reads P̃ after the update)
        k3 = 3 * n
        good = (X0, P0[k3:, k3:].copy())
        in_place = not options.relinearise  # the prediction in the posterior's array (a block keeps the posterior)
        reinit = True  # the first frame (and after a divergence) solves from the prior: more iterations
        # D = ∂X̂/∂α: how the estimate would move if the held combinations α (whitened, prior N(0, I))
        # moved; the reported covariance adds D Dᵀ, so the error bars include what the data cannot tell.
        D = np.zeros((layout.size, layout.G.shape[1]))
        block: tuple | None = None  # relinearise: (start (X, P, D) after the frame before, frames, their passes)
        for k in range(T):
            if options.relinearise and k > 0 and block is None:
                block = ((X.copy(), P.copy(), D.copy()), [], [])
            if k > 0:
                dt = time[k] - time[k - 1]
                X, P = predict(layout, X, P, dt, jerk_var, beta_rate if started else None,
                               overwrite=in_place and P is not P0)
                D = predict_rows(layout, D, dt)
            every = present = [(i, readings[i][k]) for i in range(len(sensors)) if present_mask[i][k]]
            left_out: list[int] = []  # sensors whose reading this frame failed its physical check
            if screened and not reinit:  # judged at the prediction (a solve from the prior is judged after it)
                present, left_out = _screen(layout, X, present, screened)
            frame = _Frame(layout, present, started)
            if not started and present and determines_coordinates(layout, frame, X):
                started, started_frame = True, k
                frame = _Frame(layout, present, True)
            reinit_now = reinit  # solving from the prior: more iterations, information at the optimum
            iters = max(options.max_iterations, 50) if reinit else options.max_iterations
            initial = with_params = None
            if frame.m and not reinit and k > 0:
                m_all = frame.m
                frame, initial, dropped, with_params = _gate(frame, X, P, gates, D)
                for i in dropped:
                    rejected[sensors[i].name] += 1
                # most of a frame's readings rejected: evidence that the state, not the readings, is wrong
                all_rejected = all_rejected + 1 if frame.m <= m_all / 2 else 0
            if not started:
                frame, at_x = considered(frame, X, P[layout.beta, layout.beta], D, with_params)
                if at_x is not None:  # (the gate's residuals are not decorrelated; these are)
                    initial = at_x
            X_lin = X  # where the posterior information is evaluated (the prediction, by default)
            if options.parameter_jacobian_at_prediction > 0 and frame.use_params and frame.m and not reinit_now:
                frame.anchor(options.parameter_jacobian_at_prediction,
                             initial[1] if initial is not None else frame.measure(X)[1])
            X_pred, P_pred = X, P
            at_prediction = options.information_at == "prediction" and not reinit
            try:
                res = map_update(X, P, frame.measure, iters, options.step_tolerance, initial=initial,
                                 covariance_at_prediction=at_prediction, linearise_last_step=at_prediction,
                                 stop_on_contraction=at_prediction, chord=at_prediction, columns=frame.columns,
                                 overwrite_initial=True, overwrite_prediction=not reinit_now
                                 and frame.whiten is None and P is not P0)
                ok = _healthy(res)
                if ok and reinit_now and screened:
                    res, frame, left_out = _rescreen(layout, X, P, D, res, frame, started, screened, iters,
                                                     options.step_tolerance)
                    ok = _healthy(res)
            except np.linalg.LinAlgError:
                res, ok = None, False
            if res is not None and frame.m:
                reinit = False
                per = res.nis / frame.m
                bad_run = bad_run + 1 if per > options.divergence_nis else 0
                if not bad_run:
                    recovered = True
                    # the last consistent estimate: parameters not yet corrupted
                    np.copyto(good[1], res.P[k3:, k3:])
                    good = (res.X, good[1])
            diverged = not ok or bad_run >= options.divergence_frames or all_rejected >= options.divergence_frames
            if diverged and ok and not recovered and k - last_reinit < 5 * options.divergence_frames:
                # inconsistent again right after a re-initialisation: the model does not fit these readings;
                # re-initialising again would not help, so say so once and go on
                if not misfit:
                    misfit = True
                    msg = (f"from frame {k} (t = {time[k]:.3f} s) the readings stay far outside their predicted "
                           "distribution even after re-initialising: the model (noise, calibration, sensor "
                           "placement) does not fit the data")
                    warnings.append(msg)
                    events.append({"frame": k, "time": float(time[k]), "event": "misfit"})
                bad_run = 0
                diverged = False
            if diverged:
                why = ("the covariance is no longer positive definite" if not ok else
                       f"most readings were rejected as outliers for {all_rejected} frames" if all_rejected
                       else f"the readings were far outside their predicted distribution for {bad_run} frames")
                msg = f"divergence at frame {k} (t = {time[k]:.3f} s): {why}; re-initialised the coordinates from the data"
                warnings.append(msg)
                events.append({"frame": k, "time": float(time[k]), "event": "divergence", "reason": why})
                X, P = _reinitialise(layout, good[0], good[1], X0, P0)
                D[: 3 * n] = 0.0
                # every reading: the gate and the screening judged them by the lost state
                frame, at_x = _from_prior(layout, every, started, X, P, D)
                P_pred = P
                iters = max(options.max_iterations, 50)
                res = map_update(X, P, frame.measure, iters, options.step_tolerance, initial=at_x)
                left_out = []
                if screened:
                    res, frame, left_out = _rescreen(layout, X, P, D, res, frame, started, screened, iters,
                                                     options.step_tolerance)
                X_lin = res.X
                bad_run, reinit, recovered, last_reinit, all_rejected = 0, False, False, k, 0
            if options.information_at == "optimum" or reinit_now or frame.m == 0:
                X_lin = res.X
            X, P = res.X, res.P
            if D.shape[1] and frame.m and frame.use_params:  # D − P Hᵀ (H D + ∂r/∂α); P Hᵀ = Bᵀ L⁻¹
                Bt, Lc = res.gain
                if X_lin is X_pred and at_prediction and frame.gate_held is not None:  # (the gate made it)
                    A = frame.gate_held
                else:
                    A = times_P(res.H, D, frame.columns) + frame.alpha_jacobian(X_lin)
                D = D - Bt @ dtrsm(1.0, Lc, A, lower=1)
            X, P, D, flipped = reparameterise(layout, X, P, D, rblocks)
            if block is not None:
                start, frames, passes = block
                if not frame.use_params or reinit_now or diverged or flipped:
                    block = None  # (a block with this frame is left as the filter has it)
                else:
                    frames.append(frame)
                    passes.append(Pass(X_pred, X, P, res.y, res.gain, res.H if frame.m else None, D))
                    if len(frames) == options.relinearise + options.relinearise_lag:
                        from .smoother import relinearise_block  # (the smoother's step, on this block)

                        out = relinearise_block(layout, time[k - len(frames) : k + 1], frames, passes, start,
                                                options, options.relinearise if options.relinearise_lag else None)
                        if options.relinearise_lag:
                            (X, P, D), at, rest = out
                            block = (at, frames[options.relinearise:], rest)
                        else:
                            X, P, D = out
                            block = None
                        X, P, D, more = reparameterise(layout, X, P, D, rblocks)
                        if more:
                            block = None
                        flipped = list(flipped) + list(more)
            if trace is not None:
                trace.append(FrameTrace(tuple(i for i, _ in frame.present), frame.use_params, diverged,
                                        tuple(flipped), X.copy()))
            for i in left_out:
                disturbed[sensors[i].name] += 1
            iterations[k] = res.iterations
            status.append(res.status.name)
            nis[k], dof[k] = res.nis, frame.m
            if frame.m:
                ids = ids_of.get(frame.statics)  # (most frames have the same sensors)
                if ids is None:
                    if len(ids_of) >= 256:  # (bounded, as the statics' own cache: it keeps them alive)
                        ids_of.pop(next(iter(ids_of)))
                    ids = ids_of[frame.statics] = np.concatenate([group_of[i] for i, _ in frame.present])
                r_w, inn, S_diag = frame.unwhiten(res.r), frame.unwhiten(res.innovation), res.S_diag
                if frame.whiten is not None:  # each reading's own residuals and innovation variance
                    S_diag = frame.unwhiten_diag(res.H @ P_pred @ res.H.T + np.eye(frame.m))
                acc_res += np.bincount(ids, (r_w * frame.noise) ** 2, len(keys))
                acc_n += np.bincount(ids, minlength=len(keys))
                acc_inn += np.bincount(ids, inn ** 2 / S_diag, len(keys))
            report(layout, X, P, D, mean[k], std[k], balls, ball_cov, k, ball_idx)
            if progress is not None:
                progress(k + 1, T)
        seconds = _time.perf_counter() - t_start
    res_sq = {key: float(v) for key, v in zip(keys, acc_res)}
    res_n = {key: int(v) for key, v in zip(keys, acc_n)}
    inn_sq = {key: float(v) for key, v in zip(keys, acc_inn)}
    for name, count in disturbed.items():
        if count:
            warnings.append(f"{name}: {count} reading(s) left out as disturbed (beyond the sensor's norm or dip "
                            "tolerance at the predicted orientation)")
    for name, count in rejected.items():
        if count:
            warnings.append(f"{name}: {count} reading(s) rejected as outliers (normalised innovation beyond the "
                            f"chi-square gate at p = {options.outlier_probability:g})")
    if started_frame < 0 and layout.nparams:
        warnings.append("no frame's readings determined every coordinate: the parameters were never estimated")
    return FilterOutput(time, names, mean, std, layout, iterations, tuple(status), nis, dof, res_sq, res_n,
                        inn_sq, started_frame, seconds, ball_cov, tuple(warnings), tuple(events), rejected,
                        (X, P), disturbed)


def ball_blocks(body: Body) -> dict[str, np.ndarray]:
    """Segment -> state indices of its exponential-map coordinates (ball and free joints)."""
    return {seg.name: np.arange(body.coord_slice(k).stop - 3, body.coord_slice(k).stop)
            for k, seg in enumerate(body.segments) if seg.joint.type in ("ball", "free")}


def ball_index(balls: dict[str, np.ndarray]) -> np.ndarray:
    """:func:`ball_blocks`' state indices as one ``(B, 3)`` int64 array, in its order."""
    return np.array(list(balls.values()), dtype=np.int64).reshape(-1, 3)


def report(layout: StateLayout, X: np.ndarray, P: np.ndarray, D: np.ndarray, mean: np.ndarray, std: np.ndarray,
           balls: dict[str, np.ndarray], ball_cov: dict[str, np.ndarray], k: int,
           ball_idx: np.ndarray | None = None) -> None:
    """Fill one frame's reported values and stds (and ball-joint covariances): the kinematic states, then the
    parameters ``p = p̄ + diag(σ) (N β + G·0)``; every variance includes ``D Dᵀ`` (the held combinations).
    ``ball_idx``: ``balls``' indices as one ``(B, 3)`` array, if the caller keeps it (made here otherwise)."""
    n3 = 3 * layout.n
    idx = ball_index(balls) if ball_idx is None else ball_idx  # (B, 3)
    if dense.available():  # (the same, over T's nonzeros: it is block-sparse, observability.block_bases)
        blocks = dense.report_rows(layout.T_rows, layout.T_alpha, layout.params.mean, X, P, D, n3, mean, std, idx)
    else:
        mean[:n3] = X[:n3]
        std[:n3] = np.sqrt(np.diag(P)[:n3] + np.sum(D[:n3] ** 2, 1))
        if len(layout.params.names):
            Tm = layout.T
            beta = X[layout.beta]
            mean[n3:] = layout.parameters(beta)
            E = Tm @ D[layout.beta] + layout.T_alpha
            Pb = P[layout.beta, layout.beta]
            std[n3:] = np.sqrt(np.sum((Tm @ Pb) * Tm, axis=1) + np.sum(E**2, 1))
        Di = D[idx]  # (B, 3, g): every ball's 3 x 3 block in one gather
        blocks = P[idx[:, :, None], idx[:, None, :]] + Di @ np.swapaxes(Di, 1, 2)
    for name, block in zip(balls, blocks):
        ball_cov[name][k] = block


def _gate(frame: _Frame, X: np.ndarray, P: np.ndarray, gates: dict[int, float], D: np.ndarray | None = None
          ) -> tuple[_Frame, tuple[np.ndarray, np.ndarray, np.ndarray], list[int], tuple[np.ndarray, ...] | None]:
    """Drop the readings whose normalised innovation ``r̃ᵀ S⁻¹ r̃`` exceeds the gate for their dimension, ``S``
    their block of the predictive covariance ``H P̃ Hᵀ + A Aᵀ + I`` at the prediction, with the parameters'
    uncertainty in it even before they are estimated (``H`` then taken with their columns) and that of the
    combinations held at their prior (``A = H D + ∂r/∂α``, ``D`` their effect on the state). Returns the frame
    kept, ``measure`` at the prediction for it (with ``H P̃`` and, once the parameters are estimated, ``H P̃ Hᵀ``:
    :func:`~.update.map_update`'s ``initial``), the sensors dropped, and, for a frame whose parameters are held
    (before the calibration starts), ``(r, H, ∂r/∂α)`` of the kept readings with the parameters' columns, which
    :func:`considered` takes instead of evaluating them again (else None).

    Such a frame is evaluated once, with the parameters' columns: its own Jacobian is that one with them zeroed
    (the same floats; a frame without parameters has zero columns there)."""
    L = frame.layout
    if frame.use_params or not L.nparams:
        full = frame
        r, H = frame.measure(X)
        Hg = H
    else:
        full = _Frame(L, frame.present, True)
        r, Hg = full.measure(X)
        H = Hg.copy()
        H[:, L.beta] = 0.0
    with_params = None if full is frame else (r, Hg, full.alpha_jacobian(X))
    HP = times_P(H, P, frame.columns)
    gated = {d: g for d, g in frame.by_dim.items() if np.isfinite(gates[d])}  # (all or none: p = 0 is no gate)
    if not gated:  # no gate (outlier_probability = 0)
        return frame, (r, H, HP), [], with_params
    # the blocks of H P Hᵀ: of the whole product, which the update takes over, once the parameters are estimated
    M = times_Ht(HP, H, frame.columns) if full is frame else None
    HgP = HP if full is frame else times_P(Hg, P, full.columns)
    A = None
    if frame.layout.G.shape[1]:
        A = full.alpha_jacobian(X) + (times_P(Hg, D, full.columns) if D is not None and D.shape[1] else 0.0)
    if full is frame and D is not None:  # (the same A, that of the readings kept, serves the D update)
        frame.gate_held = A
    dropped: list[int] = []
    for d, (sensors, idx) in gated.items():  # every sensor of one dimension in one batch; idx: (k, d) rows
        if M is not None and dense.available():  # (the same, by a d x d Cholesky factor each, compiled)
            nis = dense.block_nis(M, A, r, idx)
            dropped += [sensors[j] for j in np.flatnonzero(nis > gates[d])]
            continue
        if M is not None:
            S = M[idx[:, :, None], idx[:, None, :]] + np.eye(d)
        else:
            S = np.einsum("kin,kjn->kij", HgP[idx], Hg[idx]) + np.eye(d)
        if A is not None:
            S += np.einsum("kia,kja->kij", A[idx], A[idx])
        rk = r[idx]  # S is positive definite (H P Hᵀ + A Aᵀ + I): the solve cannot fail
        nis = np.sum(rk * np.linalg.solve(S, rk[..., None])[..., 0], axis=1)
        dropped += [sensors[j] for j in np.flatnonzero(nis > gates[d])]
    if not dropped:
        return frame, (r, H, HP) if M is None else (r, H, HP, M), [], with_params
    kept = frame.without(set(dropped))
    keep = np.concatenate([np.arange(rows.start, rows.stop) for i, rows in frame.rows if i not in dropped] + [[]])
    keep = keep.astype(int)
    if frame.gate_held is not None:
        kept.gate_held = A[keep]
    at_x = (r[keep], H[keep], HP[keep]) if M is None else (r[keep], H[keep], HP[keep], M[np.ix_(keep, keep)])
    return kept, at_x, dropped, None if with_params is None else tuple(a[keep] for a in with_params)


def considered(frame: _Frame, X: np.ndarray, P_beta: np.ndarray, D: np.ndarray | None = None,
               with_params: tuple[np.ndarray, ...] | None = None
               ) -> tuple[_Frame, tuple[np.ndarray, np.ndarray] | None]:
    """The frame, while the parameters are held at their prior, with their uncertainty considered: its
    readings' whitened noise covariance becomes ``C = I + H_β P_ββ H_βᵀ + A Aᵀ`` (``H_β`` the readings'
    Jacobian in the parameters and ``A = ∂r/∂α + H D`` that of the held combinations, both at ``X``), and
    ``measure`` is decorrelated by the Cholesky factor of ``C``. This is each frame's marginal likelihood
    with the parameters integrated out at their prior, as a Schmidt ("consider") filter has it, except that
    the placements' errors, which are the same in every frame, are taken as independent between frames: the
    state does not carry its correlation with them while they are held. Also returns the new frame's
    ``measure(X)``, from the same evaluation (``None``, and the frame as it is, for a frame without readings or
    a model without parameters). ``with_params``: ``(r, H, ∂r/∂α)`` of the frame's readings at ``X`` with the
    parameters' columns, if the caller has them (:func:`_gate`)."""
    L = frame.layout
    if not frame.m or not L.nparams:
        return frame, None
    if with_params is None:
        full = _Frame(L, frame.present, True)
        r, H = full.measure(X)
        Ha = full.alpha_jacobian(X)
    else:
        r, H, Ha = with_params
    Hb = H[:, L.beta]
    C = Hb @ P_beta @ Hb.T + np.eye(frame.m)
    if L.G.shape[1]:
        A = Ha + (H @ D if D is not None and D.shape[1] else 0.0)
        C += A @ A.T
    W = np.linalg.cholesky(C)
    Hx = H.copy()
    Hx[:, L.beta] = 0.0  # the held parameters take no step
    return _Frame(L, frame.present, False, W), (solve_triangular(W, r, lower=True),
                                               solve_triangular(W, Hx, lower=True))


def _screen(layout: StateLayout, X: np.ndarray, present: list[tuple[int, np.ndarray]], screened: frozenset[int]
            ) -> tuple[list[tuple[int, np.ndarray]], list[int]]:
    """``present`` without the readings that their sensor's physical check (:meth:`Sensor.disturbed`) finds
    implausible at the state ``X``, and the sensors of those left out."""
    if not any(i in screened for i, _ in present):
        return present, []
    q, qd, qdd, beta = layout.split(X)
    p = layout.parameters(beta)
    rates = any(layout.sensors[i].reads_rates for i, _ in present if i in screened)
    kin = forward(layout.body, q, qd, qdd, layout.offsets(p), rates=rates)
    own = layout.sensor_params(p)
    kept, out = [], []
    for i, z in present:
        if i in screened and layout.sensors[i].disturbed(layout.body, kin, own[i], z):
            out.append(i)
        else:
            kept.append((i, z))
    return kept, out


def _rescreen(layout: StateLayout, X: np.ndarray, P: np.ndarray, D: np.ndarray, res, frame: _Frame,
              started: bool, screened: frozenset[int], iters: int, tolerance: float):
    """A frame solved from the prior (``res``, from ``X, P``), whose readings could not be screened before
    (:func:`_screen` needs an orientation): they are judged at its solution, and if any is implausible the frame
    is solved again without them. Returns ``(res, frame, sensors left out)``."""
    kept, out = _screen(layout, res.X, frame.present, screened)
    if not out:
        return res, frame, out
    frame, initial = _from_prior(layout, kept, started, X, P, D)
    return map_update(X, P, frame.measure, iters, tolerance, initial=initial), frame, out


def _from_prior(layout: StateLayout, present: list[tuple[int, np.ndarray]], started: bool, X: np.ndarray,
                P: np.ndarray, D: np.ndarray) -> tuple[_Frame, tuple[np.ndarray, np.ndarray] | None]:
    """The frame of ``present`` to be solved from ``X, P`` without a gate, :func:`considered` before the
    calibration starts, and its ``measure(X)`` where that already made it (else None)."""
    frame = _Frame(layout, present, started)
    return (frame, None) if started else considered(frame, X, P[layout.beta, layout.beta], D)


def _healthy(res) -> bool:
    """An LM result whose covariance diagonal is positive and whose estimate is finite."""
    return bool((res.P.size == 0 or res.P.diagonal().min() > 0) and np.isfinite(res.X).all())


def _reinitialise(layout: StateLayout, X: np.ndarray, P_params: np.ndarray, X0: np.ndarray, P0: np.ndarray):
    """Kinematic states back to the first-frame prior; parameters as in ``X`` and ``P_params`` (their block of the
    covariance: the last frame before the inconsistent readings began, so that they did not absorb them),
    uncorrelated with the kinematics."""
    k = 3 * layout.n
    Xn = X.copy()
    Xn[:k] = X0[:k]
    Pn = np.zeros_like(P0)
    Pn[:k, :k] = P0[:k, :k]
    Pn[k:, k:] = P_params
    return Xn, Pn
