"""Keeping exponential-map coordinates away from their singularity (Grassia 1998).

A rotation vector ``r`` and ``r' = r (1 − 2π / |r|)`` are the same rotation; the exponential map is
singular at ``|r| = 2π`` (its Jacobian loses rank perpendicular to ``r``), so whenever an estimate of a ball
joint (or a free joint's rotation, or an axis2 joint's in-plane rotation) passes ``|r| > π`` it is replaced by
the equivalent ``r'`` with ``|r'| < π``. Its rates follow the map exactly,
``ṙ' = Dg ṙ`` and ``r̈' = Dg r̈ + D²g[ṙ, ṙ]`` with ``Dg = (1 − 2π/θ) I + 2π r rᵀ / θ³``, and the covariance
by the Jacobian of that map (central differences of the closed form: it is smooth away from 0).
"""

from __future__ import annotations

import numpy as np

from .layout import StateLayout

TWO_PI = 2 * np.pi


class RotationBlocks(list):
    """:func:`rotation_blocks`' list, with every block's indices concatenated (``index``) and each block's start
    in them (``starts``), for :func:`reparameterise`'s check of them all in one gather."""

    def __init__(self, blocks: list[tuple[str, np.ndarray, bool]]):
        super().__init__(blocks)
        sizes = [len(idx) for _, idx, _ in blocks]
        self.index = np.concatenate([idx for _, idx, _ in blocks]) if blocks else np.zeros(0, np.intp)
        self.starts = np.r_[0, np.cumsum(sizes)[:-1]].astype(np.intp) if blocks else np.zeros(0, np.intp)


def rotation_blocks(layout: StateLayout) -> RotationBlocks:
    """``(segment, coordinate indices, is_axis2)`` of every exponential-map block of the body."""
    body = layout.body
    out = []
    for k, seg in enumerate(body.segments):
        sl = body.coord_slice(k)
        if seg.joint.type in ("ball", "free"):
            out.append((seg.name, np.arange(sl.stop - 3, sl.stop), False))
        elif seg.joint.type == "axis2":
            out.append((seg.name, np.arange(sl.start, sl.stop), True))
    return RotationBlocks(out)


def flip(r: np.ndarray, rd: np.ndarray, rdd: np.ndarray) -> np.ndarray:
    """``(r', ṙ', r̈')`` (9,) of ``(r, ṙ, r̈)`` under ``r' = r (1 − 2π/|r|)``."""
    th = float(np.linalg.norm(r))
    c = float(r @ rd)
    thd = c / th
    Dg = (1 - TWO_PI / th) * np.eye(3) + TWO_PI * np.outer(r, r) / th**3
    d2 = (TWO_PI * thd / th**2) * rd + TWO_PI * (c * rd + float(rd @ rd) * r) / th**3 \
        - 3 * TWO_PI * c * thd * r / th**4
    return np.concatenate([r * (1 - TWO_PI / th), Dg @ rd, Dg @ rdd + d2])


def reparameterise(layout: StateLayout, X: np.ndarray, P: np.ndarray, D: np.ndarray,
                   blocks: list[tuple[str, np.ndarray, bool]]) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[str]]:
    """Flip every block with ``|r| > π``; returns the new state, covariance, sensitivity and the flipped names."""
    n = layout.n
    flipped = []
    if isinstance(blocks, RotationBlocks) and blocks:  # (most frames: every block well inside |r| < π, in one gather)
        v = X[blocks.index]
        if float(np.add.reduceat(v * v, blocks.starts).max()) < np.pi**2 * (1 - 1e-9):
            return X, P, D, flipped
    for name, idx, axis2 in blocks:
        r = X[idx]
        if float(r @ r) <= np.pi**2:
            continue
        cols = np.concatenate([idx, idx + n, idx + 2 * n])
        pad = (lambda x: np.concatenate([[0.0], x])) if axis2 else (lambda x: x)
        keep = np.array([1, 2]) if axis2 else np.arange(3)
        sel = np.concatenate([keep, keep + 3, keep + 6])

        def F(v):
            m = len(idx)
            return flip(pad(v[:m]), pad(v[m : 2 * m]), pad(v[2 * m :]))[sel]

        v0 = X[cols]
        J = np.empty((len(cols), len(cols)))
        h = 1e-7 * max(1.0, float(np.abs(v0).max()))
        for j in range(len(cols)):
            e = np.zeros(len(cols))
            e[j] = h
            J[:, j] = (F(v0 + e) - F(v0 - e)) / (2 * h)
        X = X.copy()
        X[cols] = F(v0)
        T = np.eye(len(X))
        T[np.ix_(cols, cols)] = J
        P = T @ P @ T.T
        D = T @ D
        flipped.append(name)
    # (the update's P is exactly symmetric already; the turned one is made so)
    return X, ((P + P.T) / 2 if flipped else P), D, flipped
