"""The smoother (``--method smoother``): the maximum a posteriori estimate of the whole trial.

The same model as the filter (process model, priors, readings, held combinations) but every frame's estimate
uses every reading of the trial, before and after it. The MAP trajectory is found by Gauss-Newton over the
whole trial, each step an iterated Rauch-Tung-Striebel smoother (Bell 1994): a forward Kalman filter in which
every frame's readings are linearised at the current trajectory (not at the frame's own prediction, as the
filter must), then the backward RTS pass. The first trajectory is the filter's; passes stop when no state moves
by more than ``step_tolerance`` standard deviations (the pass's filtered ones), or after ``smoother_passes``.
These passes take only the smoothed means, in Bierman's form (:func:`rts_means`: products with each frame's
update instead of the ``N x N`` factors and products of the RTS covariances); one more pass at the final
trajectory, with the RTS covariances, gives the reported stds.

Why it matters beyond smoothing: the filter linearises each frame once, at estimates that the frame's own noise
has moved; along combinations that the readings determine only through curvature (a one-marker hand: the
wrist centre against the marker's lever), those linearisations bias the parameters and the filter drifts
(``bench/accuracy_hand_lever.py``). Relinearising every frame at one trajectory removes that bias.

What the filter decided is kept: the readings it rejected as outliers or left out as disturbed stay out, the
parameters are held until its start-up frame, its re-initialisations break the kinematic chain (the parameters
carry through).
Exponential-map coordinates are smoothed in a continuous representation (the filter's Grassia flips undone)
and flipped back for reporting.

Memory: the backward pass needs every frame's filtered covariance ``P`` (N x N, N states) and, in the reporting
pass, its sensitivity to the held combinations ``D`` (N x g), in a Gauss-Newton pass its update (``Bᵀ`` and
``H``, N x m each for m reading rows, and ``L``, m x m): ``T max(N (N + g), (N + m)² + N)`` float64 in all,
1.3 GB for 20 s of ``fullbody`` at 60 Hz (the reporting pass's alone would be 0.6 GB) and 64 GB for 10 minutes
at 100 Hz. Up to ``STORE_BYTES`` the forward pass keeps them all. Beyond, it is checkpointed
(Griewank's classic trade of time for memory): it keeps the state after every ``K``-th frame (``K`` about
``sqrt(T)``) and the covariances of one segment of ``K`` frames at a time, and the backward pass, on reaching a
segment, runs the forward pass over it again from its checkpoint. The result is the same to the last bit (the
pass is a function of that state and the trajectory); it costs one more forward pass per Gauss-Newton pass, and
``2 sqrt(T)`` frames' worth: 0.52 GB for those 10 minutes of fullbody. The means, ``(T, N)``, are kept whole.
:func:`run_smoother` refuses a trial that would need more than ``MAX_BYTES`` even so.
"""

from __future__ import annotations

import time as _time
from collections.abc import Callable, Sequence

import numpy as np
from scipy.linalg import solve_triangular
from scipy.linalg.blas import dtrsm
from threadpoolctl import threadpool_limits

from ..model.body import Body
from ..model.spec import SpecError
from ..sensors.base import Sensor
from .filter import FilterOutput, FrameTrace, Pass, _Frame, ball_blocks, build_layout, considered, group_rows, \
    initial_state, report, residual_groups, run_filter, seen_in
from .layout import StateLayout
from .options import EstimationOptions
from .process import beta_drift_rate, jerk_variances, predict, predict_rows, transition_T
from .reparam import flip, reparameterise, rotation_blocks
from .update import _cholesky, times_Ht, times_P, woodbury_posterior

MAX_BYTES = 8e9
"""the most memory the forward pass's covariances and sensitivities may take (bytes)"""

STORE_BYTES = 2e9
"""above this (``T N (N + g)`` float64), the forward pass keeps the covariances at checkpoints only (see the
module docstring)"""

Progress = Callable[[int, int], None]


def run_smoother(body: Body, sensors: tuple[Sensor, ...], time: np.ndarray, readings: list[np.ndarray],
                 options: EstimationOptions = EstimationOptions(), progress: Progress | None = None,
                 layout: StateLayout | None = None,
                 params_prior: tuple[np.ndarray, np.ndarray] | None = None) -> FilterOutput:
    time = np.asarray(time, dtype=float)
    T = len(time)
    with threadpool_limits(1):
        layout = layout or build_layout(body, sensors, options, seen_in(readings))
        N = layout.size
        segment, need = _segment(T, N, layout.G.shape[1], sum(s.tangent_dim for s in layout.sensors))
        if need > MAX_BYTES:
            raise SpecError(f"--method smoother: {T} frames of {N} states need {need / 1e9:.1f} GB for the "
                            f"covariances (the limit is {MAX_BYTES / 1e9:.0f} GB); use --method filter or a shorter "
                            "trial")
        passes = options.smoother_passes
        # the filter, up to `passes` forward and backward passes (each backward pass of a checkpointed trial
        # with the forward pass again), the residuals
        total = T * (2 + (3 if segment else 2) * passes)
        done = [0]

        def tick(k: int = 1) -> None:
            done[0] += k
            if progress is not None:
                progress(min(done[0], total), total)

        trace: list[FrameTrace] = []
        flt = run_filter(body, sensors, time, readings, options, (lambda d, t: tick()) if progress else None,
                         layout, trace, params_prior)
        t_start = _time.perf_counter()
        rblocks = rotation_blocks(layout)
        nominal = _unwrap(layout, trace, rblocks)
        # before the calibration started, the filter weighted the readings with the parameters' prior
        # uncertainty considered (filter.considered); the smoother keeps that weighting, fixed at the
        # filter's estimate of those frames (the parameters' covariance is their prior's until the start)
        P_beta = initial_state(layout, options, params_prior)[1][layout.beta, layout.beta]
        frames = []
        for k, tr in enumerate(trace):
            frame = _Frame(layout, [(i, readings[i][k]) for i in tr.used], tr.use_params)
            frames.append(frame if tr.use_params else considered(frame, tr.X, P_beta)[0])
        ctx = _Context(layout, time, trace, frames, options, params_prior)
        changes: list[float] = []
        # the Gauss-Newton passes: the means only (the sensitivities D and the innovations feed only the report),
        # in Bierman's form, without the smoothed covariances (_Context.means)
        for _ in range(passes):
            fwd = ctx.forward(nominal, tick, innovations=False, segment=segment, sensitivities=False, gains=True)
            smoothed, change = ctx.means(fwd, nominal, tick)
            del fwd  # (its covariances: never two passes' at once)
            changes.append(change)
            nominal = smoothed
            if change < options.step_tolerance:
                break
        # the reported estimate: one more forward-backward pass at the converged trajectory gives its
        # covariance (and, were it to move, a last Gauss-Newton step)
        fwd = ctx.forward(nominal, tick, segment=segment)
        names = tuple(layout.kinematic_names()) + layout.params.names
        mean = np.empty((T, len(names)))
        std = np.empty((T, len(names)))
        balls = ball_blocks(body)
        ball_cov = {name: np.empty((T, 3, 3)) for name in balls}
        out = (mean, std, balls, ball_cov, rblocks)
        smoothed, change = ctx.backward(fwd, nominal, tick, out=out)
        changes.append(change)
        res_sq, res_n = ctx.residuals(smoothed)
        if progress is not None:
            progress(total, total)
        seconds = flt.seconds + _time.perf_counter() - t_start
    warnings = list(flt.warnings)
    if changes[-1] >= options.step_tolerance:
        warnings.append(f"smoother: the trajectory still moved by {changes[-1]:.2g} posterior stds in its last "
                        f"pass ({len(changes)} passes); raise smoother_passes or check the model")
    events = tuple(flt.events) + ({"event": "smoother", "passes": len(changes),
                                   "max_change_per_pass": [float(c) for c in changes]},)
    status = tuple("SMOOTHED" if fr.m else "NO_READINGS" for fr in frames)
    # iterations: the filter's LM iterations per frame (the smoother's passes are in `events`)
    return FilterOutput(time, names, mean, std, layout, flt.iterations, status, fwd.nis, fwd.dof,
                        res_sq, res_n, fwd.innovation_sq, flt.started_frame, seconds, ball_cov,
                        tuple(warnings), events, dict(flt.rejected), (fwd.last[0].copy(), fwd.last[1].copy()),
                        dict(flt.disturbed))


# --------------------------------------------------------------------------------------------- internals


def _segment(T: int, N: int, g: int, m: int = 0) -> tuple[int, float]:
    """``(K, bytes)``: the forward pass's segment length (0: every frame kept) and the memory its covariances and
    sensitivities then take: a frame's ``P`` and ``D`` (``N x g``) in the reporting pass, its ``P`` and update
    (``Bᵀ`` and ``H``, ``N x m`` each, ``L`` ``m x m``, ``m`` the frame's readings) in a Gauss-Newton pass."""
    per = float(max(N * (N + g), N * N + 2 * N * m + m * m + N)) * 8
    if T * per <= min(STORE_BYTES, MAX_BYTES):
        return 0, T * per
    K = max(1, int(np.ceil(np.sqrt(T))))
    return K, (-(-T // K) + K) * per


def _block_flip(layout: StateLayout, X: np.ndarray, idx: np.ndarray, axis2: bool) -> np.ndarray:
    """``X`` with one rotation block (and its rates) mapped by the Grassia flip."""
    n = layout.n
    X = X.copy()
    if axis2:
        pad = lambda v: np.concatenate([[0.0], v])  # noqa: E731
        f = flip(pad(X[idx]), pad(X[idx + n]), pad(X[idx + 2 * n]))
        X[idx], X[idx + n], X[idx + 2 * n] = f[1:3], f[4:6], f[7:9]
    else:
        f = flip(X[idx], X[idx + n], X[idx + 2 * n])
        X[idx], X[idx + n], X[idx + 2 * n] = f[0:3], f[3:6], f[6:9]
    return X


def _unwrap(layout: StateLayout, trace: list[FrameTrace], rblocks) -> np.ndarray:
    """The filter's trajectory with its flips undone (continuous rotation vectors). Refuses rotations that come
    near the exponential map's singularity at 2π."""
    nominal = np.stack([tr.X for tr in trace])
    odd = np.zeros(len(rblocks), bool)
    for k, tr in enumerate(trace):
        for b, (name, idx, axis2) in enumerate(rblocks):
            if odd[b]:
                nominal[k] = _block_flip(layout, nominal[k], idx, axis2)
            if name in tr.flipped:
                odd[b] = not odd[b]
    for name, idx, _ in rblocks:
        mag = np.linalg.norm(nominal[:, idx], axis=1)
        if mag.size and mag.max() > 1.8 * np.pi:
            k = int(np.argmax(mag))
            raise SpecError(f"--method smoother: {name} turns by {mag[k]:.2f} rad (frame {k}) from its reference "
                            "orientation, too close to a full turn for the smoother's continuous rotation vectors; "
                            "use --method filter")
    return nominal


class _Forward:
    """What the forward pass keeps: per frame the filtered and predicted means and the consistency figures; the
    filtered covariances ``P`` and sensitivities ``D`` of every frame or, checkpointed (``segment`` = K > 0), of
    the segment of K frames from ``lo``, with the state after the frame before each segment (``starts``), from
    which ``refill`` (set by the pass) runs the pass over a segment again. Read ``P`` and ``D`` through
    :meth:`P_at` and :meth:`D_at`, in descending frames for a checkpointed pass (each segment is then run once).
    ``keep`` (not checkpointed): only the frames from ``keep`` on have their ``P`` and ``D`` kept."""

    def __init__(self, T: int, N: int, g: int, segment: int = 0, keep: int = 0):
        self.X = np.empty((T, N))  # filtered means
        self.Xp = np.empty((T, N))  # predicted means
        self.K = segment if 0 < segment < T else T
        self.keep = 0 if self.K < T else keep
        self.P = np.empty((self.K - self.keep, N, N))  # filtered covariances of frames lo + keep .. lo + K - 1
        self.D = np.empty((self.K - self.keep, N, g))  # filtered sensitivities to the held combinations, the same
        self.lo = 0
        self.starts: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        self.refill: Callable[[int], None] | None = None
        self.last: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # (X, P, D) after the last frame
        self.nis = np.zeros(T)
        self.dof = np.zeros(T, int)
        self.innovation_sq: dict[str, float] = {}
        # ``(y, (Bᵀ, L), H)`` of each kept frame's update (None each with no readings), in the slots of P and D,
        # where the pass is asked for them (:func:`rts_means`); read through :meth:`gains_at`
        self.gains: list | None = None

    def P_at(self, k: int) -> np.ndarray:
        self._hold(k)
        return self.P[k - self.lo - self.keep]

    def D_at(self, k: int) -> np.ndarray:
        self._hold(k)
        return self.D[k - self.lo - self.keep]

    def gains_at(self, k: int) -> tuple:
        self._hold(k)
        return self.gains[k - self.lo - self.keep]

    def passed_at(self, k: int) -> Pass:
        """Frame ``k`` as :func:`rts_means` takes it (a pass made with ``gains``)."""
        return Pass(self.Xp[k], self.X[k], self.P_at(k), *self.gains_at(k), self.D_at(k))

    def _hold(self, k: int) -> None:
        if not self.lo + self.keep <= k < self.lo + self.K:
            self.refill(k - k % self.K)


def relinearise_block(layout: StateLayout, time: np.ndarray, frames: list[_Frame], passed: list[Pass],
                      start: tuple[np.ndarray, np.ndarray, np.ndarray], options: EstimationOptions,
                      commit: int | None = None):
    """The filter's state after the block of frames ``frames`` (at ``time[1:]``; all with the parameters
    estimated, no re-initialisation and no flip among them), relinearised by one Gauss-Newton step of the
    block's MAP problem (the step the smoother takes over a whole trial).

    ``passed``: the filter's own pass over the block, one :class:`.filter.Pass` per frame; ``start``: ``(X, P,
    D)`` after the frame before the block (at ``time[0]``). The Rauch-Tung-Striebel means over the filter's pass
    (:func:`rts_means`) give the block's smoothed trajectory; a forward Kalman pass from ``start`` with every
    frame's readings linearised there gives the returned ``(X, P, D)``.

    ``commit`` (the option ``relinearise_lag``: the block is its first ``commit`` frames and then the lag's):
    returns ``((X, P, D) after the last frame, (X, P, D) after frame ``commit``, the forward pass over the
    frames after it as ``passed`` is)``: where the next block starts and the pass its RTS means are taken
    over."""
    xs = rts_means(passed, lambda j, v: transition_T(layout, v, time[j + 1] - time[j]))
    if options.relinearise_step == "chord":
        out = _chord_step(layout, time, frames, passed, start, xs)
        if out is not None:
            last = (out[-1].X, out[-1].P, out[-1].D)
            if commit is None:
                return last
            return last, (out[commit - 1].X, out[commit - 1].P, out[commit - 1].D), out[commit:]
    # position 0 is the frame before the block: its posterior is the start, and it has no readings here
    trace = [FrameTrace((), True, False, (), start[0])] + [FrameTrace((), True, False, (), x) for x in xs]
    ctx = _Context(layout, time, trace, [_Frame(layout, [], True)] + list(frames), options, start=start)
    fwd = ctx.forward(np.concatenate([start[0][None], xs]), lambda k=1: None, innovations=False,
                      gains=commit is not None, keep=len(frames) + 1 if commit is None else commit)
    last = tuple(a.copy() for a in fwd.last)
    if commit is None:
        return last
    # with a lag: the state after the block's first ``commit`` frames (where the next block starts), and the
    # linear pass over the frames after them, as the filter's pass the next block's RTS means are taken over
    at = (fwd.X[commit].copy(), fwd.P_at(commit).copy(), fwd.D_at(commit).copy())
    rest = [fwd.passed_at(j)._replace(Xp=fwd.Xp[j].copy(), X=fwd.X[j].copy(), P=fwd.P_at(j).copy(),
                                      D=fwd.D_at(j).copy())
            for j in range(commit + 1, len(frames) + 1)]
    return last, at, rest


CHORD_FALLBACK = 3.0
"""``relinearise_step = "chord"``: a block whose chord step moves its last state more than this many of the
filter's stds there takes the Kalman pass instead. Measured on simulated fullbody (25 + 25, 2026-12-15): the
chord steps of the first blocks moved it 7.7 to 127 stds and overshot (``forearm_r.offset.z`` 177 mm off within
5 s), those after the calibration had settled 0.3 to 1.8"""


def _chord_step(layout: StateLayout, time: np.ndarray, frames: list[_Frame], passed: list[Pass],
                start: tuple[np.ndarray, np.ndarray, np.ndarray], xs: np.ndarray) -> list[Pass] | None:
    """The block's means by one chord step of its MAP problem linearised at the smoothed trajectory ``xs``: the
    Hessian the filter's (its gains and covariances, kept), the gradient at ``xs``. Per frame, from the frame
    before, ``x̃ = A x`` and ``x = x̃ + P (Hₛᵀ rₛ − Hᵀ H (x̃ − xₛ))``, with ``rₛ, Hₛ`` the readings' whitened
    residuals and Jacobian at ``xₛ`` and ``H, P`` the filter's: the minimum of the filter's quadratic model of the
    frame (``P⁻¹ = P̃⁻¹ + Hᵀ H``) with its gradient moved to that of the readings at ``xₛ``. Its fixed point is the
    block's MAP. Returns the block's frames as :class:`.filter.Pass` (new means, the filter's covariances, gains
    and sensitivities; ``y = P̃⁻¹ (x − x̃) = (I − K H)ᵀ v`` for the next block's :func:`rts_means`), or None where
    the step moves the last state more than :data:`CHORD_FALLBACK` of its stds."""
    X = start[0]
    out = []
    for j, (frame, p) in enumerate(zip(frames, passed)):
        Xp = predict_rows(layout, X, time[j + 1] - time[j])
        if p.gain is None:  # (no readings: the prediction)
            X, y = Xp, None
        else:
            r, Hs = frame.measure(xs[j])
            frame.forget()
            v = Hs.T @ r - p.H.T @ (p.H @ (Xp - xs[j]))
            X = Xp + p.P @ v
            y = _past_update(p, v)
        out.append(p._replace(Xp=Xp, X=X, y=y))
    return out if _move(X, passed[-1].X, passed[-1].P) <= CHORD_FALLBACK else None


def rts_means(passed: Sequence[Pass], transition: Callable[[int, np.ndarray], np.ndarray],
              visit: Callable[[int, np.ndarray, Pass], None] | None = None) -> np.ndarray:
    """The Rauch-Tung-Striebel smoothed means ``(J, N)`` over a forward pass of ``J`` frames, in Bierman's form
    (the modified Bryson-Frazier smoother), which needs no factor of ``P̃``: with ``λ⁺`` for the last frame zero,
    each frame back

        x̂ₛ = X + P λ⁺,   λ⁻ = y + (I − K H)ᵀ λ⁺ = y + λ⁺ − Hᵀ L⁻ᵀ B λ⁺,   λ⁺ (the frame before) = Aᵀ λ⁻,

    where ``λ⁺ = Aᵀ P̃⁻¹ (x̂ₛ − X̃)`` of the next frame, ``P̃⁻¹ (X − X̃) = y`` and ``P̃⁻¹ P = (I − K H)ᵀ`` (``K = Bᵀ
    L⁻¹``): the RTS gain's ``P Aᵀ P̃⁻¹`` as products with ``B`` and ``H`` (``m N`` each), where the RTS form
    factors every ``P̃`` (``N³ / 3``). ``transition(j, v)``: ``Aᵀ v`` for the transition into frame ``j`` from the
    one before (``A`` with the kinematic rows zero where the kinematic states were re-initialised there). The
    same means to rounding (``tests/test_relinearise.py``). ``passed[j]`` is read once, in descending ``j``
    (a checkpointed pass refills each segment once); ``visit(j, x̂ₛ, passed[j])`` is called then."""
    J = len(passed)
    xs = None
    lam = None  # λ⁺ of frame j (None: zero)
    for j in range(J - 1, -1, -1):
        p = passed[j]
        if xs is None:
            xs = np.empty((J, len(p.X)))
        xs[j] = p.X if lam is None else p.X + p.P @ lam
        if visit is not None:
            visit(j, xs[j], p)
        if j == 0:
            break
        if lam is None:
            lm = np.zeros_like(p.X)
        else:
            lm = lam.copy() if p.gain is None else _past_update(p, lam)
        if p.gain is not None:
            lm += p.y
        lam = transition(j, lm)
    return xs


def _past_update(p: Pass, v: np.ndarray) -> np.ndarray:
    """``(I − K H)ᵀ v = v − Hᵀ L⁻ᵀ B v`` for frame ``p``'s update (``P̃⁻¹ P v``; ``K = Bᵀ L⁻¹``), a new array: what
    :func:`rts_means` carries back through a frame, and a chord step's ``P̃⁻¹ (x − x̃)``."""
    Bt, L = p.gain
    return v - p.H.T @ solve_triangular(L, Bt.T @ v, lower=True, trans=1, check_finite=False)


class _Context:
    def __init__(self, layout: StateLayout, time: np.ndarray, trace: list[FrameTrace], frames: list[_Frame],
                 options: EstimationOptions, params_prior=None,
                 start: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None):
        self.layout, self.time, self.trace, self.frames, self.options = layout, time, trace, frames, options
        self.jerk_var = jerk_variances(layout, options.jerk_std)
        self.beta_rate = beta_drift_rate(layout)
        self.X0, self.P0 = initial_state(layout, options, params_prior) if start is None else start[:2]
        self.D0 = None if start is None else start[2]
        self.groups = [residual_groups(s) for s in layout.sensors]

    # the transition into frame k: X_k = A X_{k-1} + w (or, at a re-initialisation, the kinematic prior)
    def _predict(self, k: int, X: np.ndarray, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        dt = self.time[k] - self.time[k - 1]
        Xp, Pp = predict(self.layout, X, P, dt, self.jerk_var, self.beta_rate if self.trace[k - 1].use_params
                         else None)
        if self.trace[k].reset:
            Xp, Pp = self._reset(Xp, Pp)
        return Xp, Pp

    def _reset(self, X: np.ndarray, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        m = 3 * self.layout.n
        X, P = X.copy(), P.copy()
        X[:m] = self.X0[:m]
        P[:m, :] = 0.0
        P[:, :m] = 0.0
        P[:m, :m] = self.P0[:m, :m]
        return X, P

    def _A_rows(self, k: int, M: np.ndarray) -> np.ndarray:
        """``A_k M`` for the transition into frame ``k`` (kinematic rows zero at a re-initialisation)."""
        out = predict_rows(self.layout, M, self.time[k] - self.time[k - 1])
        if self.trace[k].reset:
            out[: 3 * self.layout.n] = 0.0
        return out

    def forward(self, nominal: np.ndarray, tick, innovations: bool = True, segment: int = 0,
                sensitivities: bool = True, gains: bool = False, keep: int = 0) -> _Forward:
        """The forward Kalman pass with every frame's readings linearised at ``nominal``; ``innovations``: also
        the normalised innovations (the reported consistency figures); ``segment``: checkpointed in segments of
        this many frames (0: every frame's covariance kept; see :class:`_Forward`); ``sensitivities``: also the
        sensitivities ``D`` to the held combinations (which the means and covariances do not depend on);
        ``gains``: also each frame's ``(y, (Bᵀ, L), H)`` (``_Forward.gains``); ``keep``: the ``P`` and ``D`` of
        the frames from this one on only (not checkpointed)."""
        L, T = self.layout, len(self.time)
        g = L.G.shape[1] if sensitivities else 0
        fw = _Forward(T, L.size, g, segment, keep)
        if gains:
            fw.gains = [(None, None, None)] * len(fw.P)
        inn = {key: 0.0 for gr in self.groups for key, _ in gr} if innovations else None
        D = np.zeros((L.size, g)) if self.D0 is None or not sensitivities else self.D0.copy()
        state = (self.X0.copy(), self.P0.copy(), D)
        if fw.K < T:
            fw.starts[0] = tuple(a.copy() for a in state)

            def refill(k0: int) -> None:  # the pass over frames k0 .. k0 + K - 1 again, from its checkpoint
                fw.lo = k0
                self._pass(nominal, k0, min(k0 + fw.K, T), fw.starts[k0], fw, None, tick, again=True)

            fw.refill = refill
        fw.last = self._pass(nominal, 0, T, state, fw, inn, tick)
        fw.innovation_sq = inn or {}
        return fw

    def _pass(self, nominal: np.ndarray, k0: int, k1: int, state: tuple[np.ndarray, np.ndarray, np.ndarray],
              fw: _Forward, inn: dict[str, float] | None, tick, again: bool = False
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Frames ``k0 .. k1 − 1`` of the forward pass from ``state`` = ``(X, P, D)`` after frame ``k0 − 1`` (the
        first frame's prior for ``k0 = 0``); returns the state after frame ``k1 − 1``. The pass itself keeps
        the means and consistency figures and, checkpointed, the segments' starts; ``again``: a segment run again
        for the backward pass, which keeps only its ``P`` and ``D``."""
        g = fw.D.shape[2]
        X, P, D = state
        for k in range(k0, k1):
            gk = (None, None, None)  # (y, (Bᵀ, L), H) of the update, where asked for
            if k > 0:
                X, P = self._predict(k, X, P)
                D = self._A_rows(k, D)
            if not again:
                fw.Xp[k] = X
            frame = self.frames[k]
            if frame.m:
                xn = nominal[k]
                r, H = frame.measure(xn)
                nu = r - H @ (X - xn)  # the innovation of the readings linearised at the trajectory
                HP = times_P(H, P, frame.columns)
                S = times_Ht(HP, H, frame.columns)
                S.flat[:: frame.m + 1] += 1.0  # (+ I)
                Lc = np.linalg.cholesky(S)
                w = solve_triangular(Lc, nu, lower=True)
                # (HP is this frame's; P is too after a prediction, which makes a new array)
                Bt, P = woodbury_posterior(P, HP, Lc, overwrite_hp=True, overwrite_prediction=k > 0)
                X = X + Bt @ w
                if fw.gains is not None:  # X − X̃ = Bᵀ w = P̃ Hᵀ L⁻ᵀ w
                    gk = (H.T @ solve_triangular(Lc, w, lower=True, trans=1), (Bt, Lc), H)
                if g and frame.use_params:
                    D = D - Bt @ solve_triangular(Lc, H @ D + frame.alpha_jacobian(xn), lower=True)
                frame.forget()
                if not again:
                    fw.nis[k], fw.dof[k] = float(w @ w), frame.m
                if inn is not None:
                    Sd, nu_w = frame.unwhiten_diag(S), frame.unwhiten(nu)
                    for key, sub in group_rows(frame, self.groups):
                        inn[key] += float(np.sum(nu_w[sub] ** 2 / Sd[sub]))
            if k - fw.lo >= fw.K:  # (the pass itself, checkpointed: the next segment's slots from here)
                fw.lo = k
            if k >= fw.keep:
                fw.P[k - fw.lo - fw.keep], fw.D[k - fw.lo - fw.keep] = P, D
                if fw.gains is not None:
                    fw.gains[k - fw.lo - fw.keep] = gk
            if not again:
                fw.X[k] = X
                if fw.K < len(self.time) and (k + 1) % fw.K == 0 and k + 1 < len(self.time):
                    fw.starts[k + 1] = (X.copy(), P.copy(), D.copy())
            tick()
        return X, P, D

    def means(self, fw: _Forward, nominal: np.ndarray, tick) -> tuple[np.ndarray, float]:
        """The smoothed means over a forward pass made with ``gains`` (:func:`rts_means`: products with each
        update, ``m N``, where :meth:`backward` factors and multiplies ``N x N`` matrices), and the largest move
        from ``nominal`` in the pass's own filtered stds (which are at least the smoothed ones: :meth:`backward`
        measures the reported pass's move in those)."""
        n3, change = 3 * self.layout.n, [0.0]

        def transition(k: int, v: np.ndarray) -> np.ndarray:  # Aᵀ v for the transition into frame k
            if self.trace[k].reset:  # (A's kinematic rows zero there)
                v[:n3] = 0.0
            return transition_T(self.layout, v, self.time[k] - self.time[k - 1])

        def visit(k: int, x: np.ndarray, p: Pass) -> None:
            change[0] = max(change[0], _move(x, nominal[k], p.P))
            tick()

        xs = rts_means(_Passed(fw, len(self.time)), transition, visit)
        return xs, change[0]

    def backward(self, fw: _Forward, nominal: np.ndarray, tick, out) -> tuple[np.ndarray, float]:
        """The RTS pass: smoothed means (and, with ``out``, the reported values, stds and ball covariances);
        returns them and the largest move from ``nominal`` in posterior stds."""
        T = len(self.time)
        xs = np.empty_like(fw.X)
        # (copies: a checkpointed pass refills the slots these are read from when the next frame is in the
        # segment before)
        xs[-1], Ps, Ds = fw.X[-1], fw.P_at(T - 1).copy(), fw.D_at(T - 1).copy()
        change = _move(xs[-1], nominal[-1], Ps)
        if out is not None:
            self._report(T - 1, xs[-1], Ps, Ds, out)
        tick()
        for k in range(T - 2, -1, -1):
            Pk, Dk = fw.P_at(k), fw.D_at(k)
            AP = self._A_rows(k + 1, Pk)  # A P_k|k
            _, Pp = self._predict(k + 1, fw.X[k], Pk)
            try:  # C = P_k|k Aᵀ P̃⁻¹ = (A P_k|k)ᵀ L⁻ᵀ L⁻¹ (P̃ = L Lᵀ): two triangular solves from the right on the
                # Fortran-ordered (A P)ᵀ, a quarter faster than cho_solve's at N = 247
                Lp = _cholesky(Pp)
                C = dtrsm(1.0, Lp, dtrsm(1.0, Lp, AP.T, side=1, lower=1, trans_a=1), side=1, lower=1, overwrite_b=1)
            except np.linalg.LinAlgError:
                C = np.linalg.lstsq(Pp, AP, rcond=None)[0].T
            xs[k] = fw.X[k] + C @ (xs[k + 1] - fw.Xp[k + 1])
            Ps = Pk + C @ (Ps - Pp) @ C.T
            Ps = (Ps + Ps.T) / 2
            Ds = Dk + C @ (Ds - self._A_rows(k + 1, Dk))
            change = max(change, _move(xs[k], nominal[k], Ps))
            if out is not None:
                self._report(k, xs[k], Ps, Ds, out)
            tick()
        return xs, change

    def _report(self, k: int, X: np.ndarray, P: np.ndarray, D: np.ndarray, out) -> None:
        mean, std, balls, ball_cov, rblocks = out
        X, P, D, _ = reparameterise(self.layout, X, P, D, rblocks)  # |r| <= π, as the filter reports
        report(self.layout, X, P, D, mean[k], std[k], balls, ball_cov, k)

    def residuals(self, xs: np.ndarray) -> tuple[dict[str, float], dict[str, int]]:
        """Sums of squared residuals (reading units) per sensor at the smoothed trajectory."""
        res_sq = {key: 0.0 for gr in self.groups for key, _ in gr}
        res_n = {key: 0 for gr in self.groups for key, _ in gr}
        for k, frame in enumerate(self.frames):
            if not frame.m:
                continue
            r = frame.unwhiten(frame.measure(xs[k])[0])
            frame.forget()
            for key, sub in group_rows(frame, self.groups):
                res_sq[key] += float(np.sum((r[sub] * frame.noise[sub]) ** 2))
                res_n[key] += len(sub)
        return res_sq, res_n


class _Passed(Sequence):
    """A forward pass's frames as :func:`rts_means` reads them (:meth:`_Forward.passed_at`)."""

    def __init__(self, fw: _Forward, T: int):
        self.fw, self.T = fw, T

    def __len__(self) -> int:
        return self.T

    def __getitem__(self, k):
        return self.fw.passed_at(k)


def _move(x: np.ndarray, x0: np.ndarray, P: np.ndarray) -> float:
    """The largest ``|x − x0|`` in units of ``P``'s standard deviations."""
    sd = np.sqrt(np.maximum(np.diag(P), 1e-300))
    return float(np.max(np.abs(x - x0) / sd)) if x.size else 0.0
