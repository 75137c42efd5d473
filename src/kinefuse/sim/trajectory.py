"""Smooth random joint trajectories with exact derivatives, for simulation.

Each coordinate ``i`` of the body is a sum of ``K`` sinusoids about the centre ``c_i`` of its range::

    q_i(t)   = c_i + sum_k a_ik sin(w_ik t + phi_ik)
    qd_i(t)  =       sum_k a_ik w_ik cos(w_ik t + phi_ik)
    qdd_i(t) =     - sum_k a_ik w_ik^2 sin(w_ik t + phi_ik)

with ``w_ik = 2 pi f_ik``, frequencies ``f_ik`` uniform in ``freq_range`` (Hz), phases uniform in
``[0, 2 pi)`` and amplitudes ``a_ik > 0`` with ``sum_k a_ik <= FILL_MAX * h_i < h_i``, ``h_i`` the half-width of
the range: the trajectory stays strictly inside the range by construction, for all ``t``.

Ranges: a segment's ``range`` (``(ncoords, 2)``, from the spec) where it has one; otherwise
``initial ± DEFAULT_HALF_WIDTH`` by joint type (free joints: translations ±0.1 m, rotations ±0.2 rad).
Units are SI: metres for the free joint's translations ``tx ty tz`` (in the parent frame), radians for
every rotational coordinate; ``qd`` in m/s or rad/s, ``qdd`` in m/s² or rad/s². Time is axis 0.
"""

from __future__ import annotations

import numpy as np

from kinefuse.model.body import Body
from kinefuse.model.spec import SpecError

__all__ = ["DEFAULT_HALF_WIDTH", "coordinate_ranges", "random_trajectory", "smooth_trajectory"]

#: Half-width of a coordinate's range around ``segment.initial`` when the segment has no ``range``
#: (rad; ``"free_translation"`` in m).
DEFAULT_HALF_WIDTH: dict[str, float] = {
    "free_translation": 0.1,
    "free_rotation": 0.2,
    "ball": 0.5,
    "euler": 0.5,
    "axis2": 0.3,
    "hinge": 0.5,
    "custom": 0.5,
}

#: The sum of a coordinate's amplitudes is drawn uniformly in ``[FILL_MIN, FILL_MAX] * half-width``.
FILL_MIN, FILL_MAX = 0.6, 0.95


def coordinate_ranges(body: Body) -> np.ndarray:
    """``(n, 2)`` array of ``[low, high]`` for every coordinate of ``body`` (in ``body.coord_names`` order).

    The segment's ``range`` where given, else ``initial ± DEFAULT_HALF_WIDTH[joint type]`` (free joints:
    ``"free_translation"`` for ``tx ty tz``, ``"free_rotation"`` for ``rx ry rz``). Metres or radians.
    """
    out = np.zeros((body.ncoords, 2))
    for k, seg in enumerate(body.segments):
        sl = body.coord_slice(k)
        if seg.joint.ncoords == 0:
            continue
        if seg.range is not None:
            out[sl] = seg.range
            continue
        jtype = seg.joint.type
        keys = [
            ("free_translation" if trans else "free_rotation") if jtype == "free"
            else ("free_translation" if trans else jtype)
            for trans in seg.joint.translational
        ]
        h = np.array([DEFAULT_HALF_WIDTH[key] for key in keys])
        out[sl, 0] = seg.initial - h
        out[sl, 1] = seg.initial + h
    return out


def smooth_trajectory(
    body: Body,
    duration: float,
    rate: float,
    rng: np.random.Generator,
    n_waves: int = 4,
    *,
    freq_range: tuple[float, float] = (0.05, 1.0),
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A smooth random trajectory of every coordinate of ``body``, sampled at ``rate``.

    ``duration`` s, ``rate`` Hz, ``rng`` a numpy Generator (the only source of randomness: the same generator
    state gives the same trajectory), ``n_waves`` sinusoids per coordinate with frequencies uniform in
    ``freq_range`` (Hz). See the module docstring for the formula and the ranges.

    Returns ``(t, q, qd, qdd)``: ``t = arange(round(duration * rate)) / rate`` ``(T,)`` s; ``q``, ``qd``, ``qdd``
    ``(T, n)`` in ``body.coord_names`` order, the coordinates and their exact first and second time
    derivatives (SI units: m, m/s, m/s² for translations; rad, rad/s, rad/s² for rotations).
    Every ``q[:, i]`` lies strictly inside ``coordinate_ranges(body)[i]``.
    """
    duration, rate = float(duration), float(rate)
    if not np.isfinite(duration) or duration <= 0:
        raise SpecError(f"smooth_trajectory: duration must be a positive number of seconds, got {duration!r}")
    if not np.isfinite(rate) or rate <= 0:
        raise SpecError(f"smooth_trajectory: rate must be a positive number of Hz, got {rate!r}")
    nframes = round(duration * rate)
    if nframes < 1:
        raise SpecError(f"smooth_trajectory: duration {duration} s at {rate} Hz gives no frames")
    if int(n_waves) != n_waves or n_waves < 1:
        raise SpecError(f"smooth_trajectory: n_waves must be a positive integer, got {n_waves!r}")
    f_lo, f_hi = (float(f) for f in freq_range)
    if not (0 < f_lo <= f_hi and np.isfinite(f_hi)):
        raise SpecError(f"smooth_trajectory: freq_range must be 0 < low <= high Hz, got {freq_range!r}")
    n_waves = int(n_waves)

    t = np.arange(nframes) / rate
    ranges = coordinate_ranges(body)
    centre = ranges.mean(axis=1)  # (n,)
    half_width = 0.5 * (ranges[:, 1] - ranges[:, 0])  # (n,)
    n = body.ncoords

    # all draws up front, in a fixed order, so the result depends only on the generator state
    freq = rng.uniform(f_lo, f_hi, size=(n, n_waves))  # Hz
    phase = rng.uniform(0.0, 2.0 * np.pi, size=(n, n_waves))  # rad
    weight = rng.uniform(0.25, 1.0, size=(n, n_waves))
    fill = rng.uniform(FILL_MIN, FILL_MAX, size=n)
    amp = weight / weight.sum(axis=1, keepdims=True) * (fill * half_width)[:, None]  # (n, K), sum = fill * h
    omega = 2.0 * np.pi * freq  # rad/s

    q = np.broadcast_to(centre, (nframes, n)).copy()
    qd = np.zeros((nframes, n))
    qdd = np.zeros((nframes, n))
    for k in range(n_waves):  # one (T, n) block per wave: memory O(T n), not O(T n K)
        arg = t[:, None] * omega[:, k] + phase[:, k]
        s, c = np.sin(arg), np.cos(arg)
        q += amp[:, k] * s
        qd += (amp[:, k] * omega[:, k]) * c
        qdd -= (amp[:, k] * omega[:, k] ** 2) * s
    return t, q, qd, qdd


def random_trajectory(
    body: Body,
    duration: float,
    rate: float,
    rng: np.random.Generator,
    jerk_std: float | np.ndarray = 100.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A random trajectory whose jerk is white noise, as the estimator's process model assumes.

    Each coordinate is a stationary Gaussian process: ``(d/dt + ω)³ (q − c) = w``, ``w`` white jerk of
    intensity ``jerk_std²`` (rad²/s⁵ or m²/s⁵ per Hz; a scalar or one per coordinate), ``c`` the centre of the
    coordinate's range. Above ``ω`` it moves as the estimator's triple integrator driven by white jerk (so the
    estimator's error bars can be checked against the truth on the same footing as its model); the triple pole
    at ``-ω`` keeps it near the centre, with ``ω`` chosen so that the coordinate's std is a third of the
    range's half-width: ``Var q = jerk_std² · 3 / (16 ω⁵)``. Sampled exactly (matrix exponential and Van Loan's
    integral), starting from the stationary distribution. Same returns as :func:`smooth_trajectory`; ``q``
    may leave the range (about 0.3 % of the time).
    """
    from scipy.linalg import expm, solve_continuous_lyapunov

    duration, rate = float(duration), float(rate)
    if not np.isfinite(duration) or duration <= 0 or not np.isfinite(rate) or rate <= 0:
        raise SpecError(f"random_trajectory: duration and rate must be positive, got {duration!r}, {rate!r}")
    nframes = round(duration * rate)
    if nframes < 1:
        raise SpecError(f"random_trajectory: duration {duration} s at {rate} Hz gives no frames")
    n = body.ncoords
    sj = np.broadcast_to(np.asarray(jerk_std, dtype=float), (n,))
    if np.any(~np.isfinite(sj)) or np.any(sj <= 0):
        raise SpecError(f"random_trajectory: jerk_std must be positive, got {jerk_std!r}")
    ranges = coordinate_ranges(body)
    centre = ranges.mean(axis=1)
    sd = (ranges[:, 1] - ranges[:, 0]) / 6.0
    omega = (3.0 * sj**2 / (16.0 * sd**2)) ** 0.2
    dt = 1.0 / rate
    t = np.arange(nframes) / rate
    out = np.empty((nframes, n, 3))
    for i in range(n):
        w = omega[i]
        F = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [-(w**3), -3 * w**2, -3 * w]])
        BBt = np.zeros((3, 3))
        BBt[2, 2] = sj[i] ** 2
        # Van Loan: exp([[-F, BBᵀ], [0, Fᵀ]] dt) gives Ad = exp(F dt) and Qd = Ad · (upper-right block)
        M = expm(np.block([[-F, BBt], [np.zeros((3, 3)), F.T]]) * dt)
        Ad = M[3:, 3:].T
        Qd = Ad @ M[:3, 3:]
        Lq = np.linalg.cholesky((Qd + Qd.T) / 2 + 1e-300 * np.eye(3))
        P0 = solve_continuous_lyapunov(F, -BBt)
        z = np.linalg.cholesky((P0 + P0.T) / 2) @ rng.normal(size=3)
        e = rng.normal(size=(nframes, 3))
        for k in range(nframes):
            if k:
                z = Ad @ z + Lq @ e[k]
            out[k, i] = z
    return t, centre + out[:, :, 0], out[:, :, 1].copy(), out[:, :, 2].copy()
