"""Combinations of parameters that no data can determine, found from the model before the first frame.

Some parameter combinations are absorbed exactly by the coordinates: on the paper's arm, turning the
upper-arm sensor about the elbow's first axis is undone by the shoulder coordinates, the elbow flexion, that
sensor's position and the forearm offset, whatever the movement. The readings of any frame then do not
change along that combination once the frame's kinematic states ``(θ, θ', θ'')`` adjust, so the
information about the prior-whitened parameters ``w`` left after eliminating them,

    I = Σ_t H_wᵀ (I − Π_t) H_w,    Π_t the projector onto the range of the frame's H_x,

is exactly singular there, however many frames are stacked. We stack frames at random configurations,
rates and accelerations (generic movement, all sensors present) with the parameters at their prior means,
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


def parameter_jacobians(body: Body, sensors: tuple[Sensor, ...], params: ParamIndex, state: FrameState
                        ) -> tuple[np.ndarray, np.ndarray]:
    """Noise-whitened ``H_x`` (m x 3n) and prior-whitened ``H_w`` (m x m_p) of every sensor at ``state``."""
    kin = forward(body, state.q, state.qd, state.qdd, state.offsets, columns=True)
    means = [s.mean for s in sensors]
    present = [(i, s.predict(body, kin, s.mean)) for i, s in enumerate(sensors)]
    _, Hx, Hp = stack(body, sensors, params, present, means, state, kin)
    noise = np.concatenate([s.noise for s in sensors])[:, None]
    return Hx / noise, Hp * params.std / noise


def unobservable_basis(body: Body, sensors: tuple[Sensor, ...], params: ParamIndex, frames: int = 30,
                       seed: int = 0, tol: float = 1e-9) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """``(N, G, descriptions)``: orthonormal bases of the observable and unobservable whitened parameters."""
    m_p = len(params.names)
    if m_p == 0 or not sensors:
        return np.eye(m_p), np.zeros((m_p, 0)), []
    rng = np.random.default_rng(seed)
    info = np.zeros((m_p, m_p))
    for _ in range(frames):
        q, qd, qdd = _random_state(body, rng)
        Hx, Hw = parameter_jacobians(body, sensors, params, FrameState(q, qd, qdd, body.offsets))
        U, sv, _ = np.linalg.svd(Hx, full_matrices=False)
        U = U[:, sv > sv.max() * 1e-10] if sv.size and sv.max() > 0 else U[:, :0]
        Hperp = Hw - U @ (U.T @ Hw)
        info += Hperp.T @ Hperp
    evals, evecs = np.linalg.eigh(info)
    null = evals <= tol * max(evals.max(), 1e-300)
    G, N = evecs[:, null], evecs[:, ~null]
    return N, G, [describe(params, c) for c in readable_combinations(G)]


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


def describe(params: ParamIndex, g: np.ndarray, threshold: float = 0.1) -> str:
    g = g / np.abs(g).max()
    order = np.argsort(-np.abs(g))
    terms = [f"{g[i]:+.2f} {params.names[i]}" for i in order if abs(g[i]) >= threshold]
    return ("the data cannot determine the combination " + " ".join(terms)
            + " (in prior standard deviations); it is held at its prior")
