"""Anatomical angles of ball joints: an Euler sequence of the user's choice from the estimated exponential
map, with error bars by the delta method (``Σ_e = J Σ_r Jᵀ``, ``J = ∂e/∂r`` by central differences of the
smooth decomposition)."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def euler_angles(r: np.ndarray, sequence: str) -> np.ndarray:
    """Intrinsic Euler angles (``sequence`` of 3 letters of ``xyz``, e.g. ``"zxy"``: ``R = Rz Rx Ry``) of
    rotation vectors ``(..., 3)``."""
    if len(sequence) != 3 or any(c not in "xyz" for c in sequence):
        raise ValueError(f"an Euler sequence is 3 letters of xyz, got {sequence!r}")
    r = np.asarray(r, dtype=float)
    return Rotation.from_rotvec(r.reshape(-1, 3)).as_euler(sequence.upper()).reshape(r.shape)


def euler_with_std(r: np.ndarray, cov: np.ndarray, sequence: str, step: float = 1e-6
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Angles ``(T, 3)``, their stds ``(T, 3)`` and covariances ``(T, 3, 3)`` from exp-map coordinates ``r``
    ``(T, 3)`` with covariances ``(T, 3, 3)``."""
    r = np.atleast_2d(np.asarray(r, dtype=float))
    e = euler_angles(r, sequence)
    J = np.empty(r.shape[:-1] + (3, 3))
    for i in range(3):
        d = np.zeros(3)
        d[i] = step
        diff = euler_angles(r + d, sequence) - euler_angles(r - d, sequence)
        diff = (diff + np.pi) % (2 * np.pi) - np.pi  # across the ±π cut
        J[..., :, i] = diff / (2 * step)
    C = J @ cov @ np.swapaxes(J, -1, -2)
    return e, np.sqrt(np.maximum(np.einsum("...ii->...i", C), 0.0)), C
