"""Combinations of parameters that no data can determine, found from the model before the first frame.

Some parameter combinations are absorbed exactly by the coordinates: on the paper's arm, turning the
upper-arm sensor about the elbow's first axis is undone by the shoulder coordinates, the elbow flexion, that
sensor's position and the forearm offset, whatever the movement. The readings of any frame then do not
change along that combination once the frame's kinematic states ``(θ, θ', θ'')`` adjust, so the
information about the prior-whitened parameters ``w`` left after eliminating them,

    I = Σ_t H_wᵀ (I − Π_t) H_w,    Π_t the projector onto the range of the frame's H_x,

is exactly singular there, however many frames are stacked. We stack frames at random configurations,
rates and accelerations (generic movement, every sensor present that has a reading somewhere in the trial:
``seen``) with the parameters at their prior means,
and take the eigenvectors of ``I`` with eigenvalues below ``tol · max`` as the unobservable basis ``G``;
``N`` is its orthonormal complement. A filter that relinearises every frame would otherwise gain spurious
confidence along ``G`` and drift; we keep ``w_G = 0`` (the prior) with the prior's uncertainty.
"""

from __future__ import annotations

import numpy as np

from ..model.body import Body
from ..model.kinematics import forward
from ..sensors.base import FrameState, Sensor
from .assemble import stack
from .layout import ParamIndex


def _random_state(body: Body, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    q = np.empty(body.ncoords)
    for k, seg in enumerate(body.segments):
        sl = body.coord_slice(k)
        if seg.range is not None:
            q[sl] = rng.uniform(seg.range[:, 0], seg.range[:, 1])
        else:
            width = np.where(np.array(seg.joint.translational), 0.2, 1.0)
            q[sl] = seg.initial + rng.uniform(-1, 1, seg.joint.ncoords) * width
    return q, rng.normal(0, 1.0, body.ncoords), rng.normal(0, 5.0, body.ncoords)


def parameter_jacobians(body: Body, sensors: tuple[Sensor, ...], params: ParamIndex, state: FrameState,
                        seen: tuple[bool, ...] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Noise-whitened ``H_x`` (m x 3n) and prior-whitened ``H_w`` (m x m_p) of every sensor at ``state`` (of
    those with ``seen`` true, when given: the sensors with a reading in the trial)."""
    kin = forward(body, state.q, state.qd, state.qdd, state.offsets, columns=True)
    means = [s.mean for s in sensors]
    ids = [i for i in range(len(sensors)) if seen is None or seen[i]]
    present = [(i, sensors[i].predict(body, kin, sensors[i].mean)) for i in ids]
    _, Hx, Hp = stack(body, sensors, params, present, means, state, kin)
    noise = np.concatenate([sensors[i].noise for i in ids] + [np.zeros(0)])[:, None]
    return Hx / noise, params.whiten_columns(Hp) / noise


def _left_unexplained(Hc: np.ndarray, Hw: np.ndarray) -> np.ndarray:
    """``Hw`` less its projection onto the range of ``Hc``: the readings' change under the parameters that no
    change of the states behind ``Hc`` can produce."""
    U, sv, _ = np.linalg.svd(Hc, full_matrices=False)
    U = U[:, sv > sv.max() * 1e-10] if sv.size and sv.max() > 0 else U[:, :0]
    return Hw - U @ (U.T @ Hw)


def unobservable_basis(body: Body, sensors: tuple[Sensor, ...], params: ParamIndex, frames: int = 30,
                       seed: int = 0, tol: float = 1e-9, seen: tuple[bool, ...] | None = None
                       ) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """``(N, G, descriptions)``: orthonormal bases of the observable and unobservable whitened parameters.
    ``seen``: which sensors have a reading in the trial (default all); the parameters of the others, which no
    reading depends on, are then in ``G`` (in the whitened coordinates of their prior)."""
    m_p = len(params.names)
    if m_p == 0 or not sensors:
        return np.eye(m_p), np.zeros((m_p, 0)), []
    if seen is not None and not any(seen):  # no reading at all: nothing is observable
        return np.zeros((m_p, 0)), np.eye(m_p), describe_held(params, sensors, np.eye(m_p), seen)
    rng = np.random.default_rng(seed)
    info = np.zeros((m_p, m_p))
    for _ in range(frames):
        q, qd, qdd = _random_state(body, rng)
        Hx, Hw = parameter_jacobians(body, sensors, params, FrameState(q, qd, qdd, body.offsets), seen)
        Hperp = _left_unexplained(Hx, Hw)
        info += Hperp.T @ Hperp
    evals, evecs = np.linalg.eigh(info)
    null = evals <= tol * max(evals.max(), 1e-300)
    G, N = evecs[:, null], evecs[:, ~null]
    return N, G, describe_held(params, sensors, G, seen)


def block_bases(N: np.ndarray, G: np.ndarray, tol: float = 1e-9) -> tuple[np.ndarray, np.ndarray]:
    """Orthonormal bases of the same two complementary subspaces as ``(N, G)``, block-sparse: the parameters fall
    into groups that no held combination crosses (the connected components of the projector ``G Gᵀ``'s entries
    above ``tol``: on ``fullbody`` 65 groups of its 159 parameters, the largest 30, a segment's offsets and its
    markers), and each group gets its own basis of the held and the estimated combinations within it (a
    parameter no held combination touches is its own group: a unit vector). The eigenvectors of
    :func:`unobservable_basis` mix every parameter; these leave the filter's estimate the same (``β`` turns by
    an orthogonal matrix, under which the update, the prior ``N(0, I)`` and the drift ``Nᵀ Q N`` are
    equivariant) and make ``∂p/∂β`` about 8 % nonzero there, which the reported stds use
    (:func:`.dense.report_rows`). Returns ``(N, G)`` unchanged where the projector's groups do not split
    cleanly (a group's eigenvalues not within ``1e-6`` of 0 or 1)."""
    from scipy.sparse.csgraph import connected_components

    m, g = G.shape
    Pi = G @ G.T
    count, label = connected_components(np.abs(Pi) > tol, directed=False)
    Nb, Gb = np.zeros((m, m - g)), np.zeros((m, g))
    a = b = 0
    for c in range(count):  # (components in the order of their first parameter)
        idx = np.flatnonzero(label == c)
        w, V = np.linalg.eigh(Pi[np.ix_(idx, idx)])
        held = w > 0.5
        if np.any(np.minimum(np.abs(w), np.abs(w - 1.0)) > 1e-6) or a + np.sum(~held) > m - g \
                or b + np.sum(held) > g:
            return N, G
        Nb[idx, a:a + np.sum(~held)] = V[:, ~held]
        Gb[idx, b:b + np.sum(held)] = V[:, held]
        a, b = a + int(np.sum(~held)), b + int(np.sum(held))
    if a != m - g or b != g:
        return N, G
    return Nb, Gb


def _poly(tau: np.ndarray, degree: int, half: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Monomials ``tau**d`` (d = 0..degree) at ``tau = t / half`` and their first and second time derivatives."""
    d = np.arange(degree + 1)
    p0 = tau[:, None] ** d
    p1 = np.where(d >= 1, d * tau[:, None] ** np.maximum(d - 1, 0), 0.0) / half
    p2 = np.where(d >= 2, d * (d - 1) * tau[:, None] ** np.maximum(d - 2, 0), 0.0) / half**2
    return p0, p1, p2


def release_by_dynamics(body: Body, sensors: tuple[Sensor, ...], params: ParamIndex, N: np.ndarray, G: np.ndarray,
                        windows: int = 12, frames: int = 9, span: float = 0.4, degree: int = 5, seed: int = 2,
                        tol: float = 1e-6, within: np.ndarray | None = None, seen: tuple[bool, ...] | None = None
                        ) -> tuple[np.ndarray, np.ndarray]:
    """Release the combinations of ``G`` that inertial sensors determine through time.

    :func:`unobservable_basis` lets every frame's ``θ, θ', θ''`` move independently. For markers that is exact
    (their readings do not depend on rates), but gyroscopes and accelerometers read rates and accelerations,
    which must be the derivatives of the coordinates: a gyroscope's rotation or bias that one frame's rates
    absorb is fixed over a few frames by the orientation the accelerometers see. Here the coordinates of a
    window of ``frames`` frames over ``span`` seconds follow a random cubic trajectory, and the change that may
    absorb a parameter is a polynomial of ``degree`` in time per coordinate, with its derivatives; the
    combinations of ``G`` whose information so stacked exceeds ``tol`` times the largest are moved to ``N``.
    A combination absorbed exactly (no coordinate change, or a constant one) stays in ``G``. Models without
    rate-dependent sensors are returned unchanged.

    ``within`` (whitened directions, ``m_p x k``): only the combinations of ``G`` that lie in their span may be
    released (e.g. :func:`gyroscope_bias_directions`); the rest of ``G`` stays held. ``seen``: as in
    :func:`unobservable_basis`."""
    if G.shape[1] == 0 or not any({"qd", "qdd"} & set(s.blocks) for i, s in enumerate(sensors)
                                  if seen is None or seen[i]):
        return N, G
    if within is not None and within.shape[1] == 0:
        return N, G
    G_rest = G[:, :0]
    if within is not None:
        G, G_rest = _split_along(G, within)
        if G.shape[1] == 0:
            return N, G_rest
    n, m_p = body.ncoords, len(params.names)
    rng = np.random.default_rng(seed)
    half = span / 2
    tau = np.linspace(-1.0, 1.0, frames)
    p0, p1, p2 = _poly(tau, degree, half)
    info = np.zeros((m_p, m_p))
    eye = np.eye(n)
    for _ in range(windows):
        q0, qd0, qdd0 = _random_state(body, rng)
        jerk = rng.normal(0, 20.0, n)
        Hc, Hw = [], []
        for i, s in enumerate(tau * half):
            state = FrameState(q0 + qd0 * s + qdd0 * s**2 / 2 + jerk * s**3 / 6, qd0 + qdd0 * s + jerk * s**2 / 2,
                               qdd0 + jerk * s, body.offsets)
            Hx, Hp = parameter_jacobians(body, sensors, params, state, seen)
            Hc.append(Hx[:, :n] @ np.kron(eye, p0[i]) + Hx[:, n:2 * n] @ np.kron(eye, p1[i])
                      + Hx[:, 2 * n:] @ np.kron(eye, p2[i]))
            Hw.append(Hp)
        Hperp = _left_unexplained(np.concatenate(Hc), np.concatenate(Hw))
        info += Hperp.T @ Hperp
    top = max(float(np.linalg.eigvalsh(info).max()), 1e-300)
    evals, V = np.linalg.eigh(G.T @ info @ G)
    free = evals > tol * top
    return np.concatenate([N, G @ V[:, free]], 1), np.concatenate([G @ V[:, ~free], G_rest], 1)


def _split_along(G: np.ndarray, E: np.ndarray, tol: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
    """``(G_in, G_out)``: orthonormal bases of span(G) ∩ span(E) and of its complement within span(G) (the
    principal directions of G at angle zero to span(E), and the others)."""
    Q, _ = np.linalg.qr(E)
    U, sv, _ = np.linalg.svd(G.T @ Q, full_matrices=True)
    inside = np.zeros(G.shape[1], bool)
    inside[: sv.size] = sv > 1.0 - tol
    B = G @ U
    return B[:, inside], B[:, ~inside]


def gyroscope_bias_directions(sensors: tuple[Sensor, ...], params: ParamIndex) -> np.ndarray:
    """The whitened directions (``m_p x k``) that move one estimated gyroscope bias component and nothing else:
    ``L⁻¹ e_k`` for each such parameter ``k`` (``L`` the prior's factor, :meth:`ParamIndex.whiten`)."""
    idx = [k for i, own, pidx in params.sensor_slices if sensors[i].kind == "gyro"
           for j, k in zip(own, pidx) if sensors[i].param_names[j].startswith("bias.")]
    E = np.eye(len(params.names))[:, idx]
    return E / params.std[:, None] if params.factor is None else np.linalg.solve(params.factor, E)


def coordinate_rank(body: Body, sensors: tuple[Sensor, ...], params: ParamIndex, frames: int = 5, seed: int = 1,
                    tol: float = 1e-6, seen: tuple[bool, ...] | None = None) -> int:
    """How many directions of the coordinates ``θ`` one frame's readings fix when every sensor is present (every
    sensor with ``seen`` true, when given), at generic states (the largest rank of the whitened ``∂r/∂θ`` over
    ``frames`` random configurations, rates and accelerations; the relative tolerance is the filter's start-up
    test). It is ``n`` for markers and pose sensors that see every segment; inertial sensors never fix the root's
    position (``n - 3``: with the rates and accelerations held, the accelerometers do fix the root's heading in
    this test, through the direction of the world-frame acceleration)."""
    n = body.ncoords
    if not sensors or (seen is not None and not any(seen)):
        return 0
    rng = np.random.default_rng(seed)
    best = 0
    for _ in range(frames):
        q, qd, qdd = _random_state(body, rng)
        Hx, _ = parameter_jacobians(body, sensors, params, FrameState(q, qd, qdd, body.offsets), seen)
        sv = np.linalg.svd(Hx[:, :n], compute_uv=False)
        if sv.size and sv.max() > 0:
            best = max(best, int(np.sum(sv > tol * sv.max())))
        if best == n:
            break
    return best


def readable_combinations(G: np.ndarray) -> list[np.ndarray]:
    """A basis of span(G) in reduced row-echelon form: each combination led by one parameter (pivoted QR),
    which reads better than the arbitrary eigenvectors. Used only to describe the combinations."""
    if G.shape[1] == 0:
        return []
    from scipy.linalg import qr, solve

    _, R, piv = qr(G.T, pivoting=True)
    g = G.shape[1]
    M = solve(R[:, :g], R)  # g x m_p in pivoted order, identity in the leading block
    out = np.zeros((g, G.shape[0]))
    out[:, piv] = M
    return list(out)


def describe_held(params: ParamIndex, sensors: tuple[Sensor, ...], G: np.ndarray,
                  seen: tuple[bool, ...] | None = None) -> list[str]:
    """One line per held combination of ``G`` (:func:`readable_combinations`). With ``seen``, those of only the
    parameters of sensors without a reading are left out, and one line names those sensors instead."""
    unseen = set() if seen is None else {int(k) for i, _, pidx in params.sensor_slices if not seen[i] for k in pidx}
    out = []
    for c in readable_combinations(G):
        if not unseen or not set(np.flatnonzero(np.abs(c) >= 0.1 * np.abs(c).max()).tolist()) <= unseen:
            out.append(describe(params, c))
    names = [] if seen is None else [sensors[i].name for i, _, pidx in params.sensor_slices
                                     if not seen[i] and len(pidx)]
    if names:
        shown = ", ".join(names[:10]) + (f" and {len(names) - 10} more" if len(names) > 10 else "")
        out.append(f"{len(names)} sensor(s) with estimated parameters have no reading in this trial ({shown}): "
                   "their parameters are held at their prior (or at a static trial's estimate)")
    return out


def describe(params: ParamIndex, g: np.ndarray, threshold: float = 0.1) -> str:
    g = g / np.abs(g).max()
    order = np.argsort(-np.abs(g))
    terms = [f"{g[i]:+.2f} {params.names[i]}" for i in order if abs(g[i]) >= threshold]
    return ("the data cannot determine the combination " + " ".join(terms)
            + " (in prior standard deviations); it is held at its prior")
